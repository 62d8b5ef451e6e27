"""Speed/accuracy sweeps of the HBAO knobs, scored against the ray-traced reference.

:func:`sweep` renders every configuration of a parameter grid, times it with
:func:`hbao_warp.pipeline.time_frame`, scores its raw and blurred AO against the reference and
appends one row per configuration to a CSV file. :func:`pareto` picks the configurations that no
other one beats on both time and error, and :func:`decompose_error` splits the error of one
configuration into its sampling part and its screen-space part.

What the columns mean:

* ``ms_total`` is the time of the part of the frame the knobs trade: the AO pass plus the blur
  (``ms_ao + ms_blur``, each the median over ``repeats`` timed frames). Rasterisation and
  compositing do not depend on the knobs; they are reported (``ms_raster``, ``ms_composite``)
  but not included. ``ms_frame`` is the median of the whole frame. ``clock`` says whether the
  times are GPU time from CUDA events (``"cuda-events"``) or CPU wall clock (``"cpu-wall"``).
* ``rmse``, ``rmse_corrected``, ``mae``, ``bias``, ``max_abs``, ``psnr``, ``ssim`` (with
  ``scikit-image``) and ``flip`` (with ``flip-evaluator``) score the raw estimator output; the
  same names with ``_blurred`` score the blurred output. ``rmse_corrected`` is the RMSE with the
  reference's own noise taken out (:func:`hbao_warp.metrics.compare`): what the error against a
  noise-free reference is estimated to be. With ``blur`` off the blurred output is the raw one, so
  ``rmse_blurred`` is always the error of what the configuration delivers, and it is what the
  command line ranks by.
* ``sampling_error`` / ``screen_space_error`` (and ``sampling_error_blurred``) are filled when
  the decomposition is asked for (see :func:`decompose_error`).
* ``guard_band``, ``layers``, ``thickness`` and ``fallback_rays`` are the scene knowledge the
  configuration reads beyond one depth layer (HBAOParams fields; any of them is a grid axis);
  ``ladder_one_layer``, ``ladder_guard_band`` and ``ladder_layers`` are filled with ``ladder``
  (see :func:`sweep`): the RMSE of the ladder's rungs a, b and c against the same reference.
* ``ref_samples`` and ``ref_stderr_mean`` describe the reference (rays per pixel, mean
  per-pixel standard error over covered pixels): an RMSE near ``ref_stderr_mean`` is at the
  reference's noise floor.
* ``key`` identifies a configuration (scene, resolution and every HBAOParams field); it is how
  an interrupted sweep knows what it has already done (also across versions that added or
  removed a parameter: :func:`current_key`).

Failures: a configuration that raises an ``Exception`` is recorded as a row with the message
in the ``error`` column and empty scores, and the sweep goes on; a rerun computes such rows again
(the failure may have been transient) unless ``keep_errors=True``. An ``OSError`` or
``MemoryError`` (a full disk, a read-only folder: no fault of the configuration) stops the sweep,
as do ``KeyboardInterrupt`` and other ``BaseException``\\ s; every finished row is already on disk
by then (each row is flushed and fsync'd as soon as it is computed), so a rerun resumes where the
sweep stopped. Options that no configuration could run with (``converged_directions = 1000``,
``reference_seed = -1``) are refused before anything is computed.

Safety: a CSV is only ever appended to, or replaced whole by rename, and only once its header
shows it is a sweep CSV; a sweep holds ``<csv>.lock`` (naming its process) while it runs, so a
second sweep of the same CSV is refused; lines of a CSV that do not parse are skipped with a
warning naming the file and the line.
"""

from __future__ import annotations

import csv
import io as _stdio
import itertools
import math
import os
import socket
import sys
import warnings
from dataclasses import dataclass, fields, replace
from pathlib import Path

import numpy as np

from . import ao as _ao
from . import metrics, pipeline, reference
# The converged screen-space answer of the error decomposition (the ladder's, which sits below the sweeps).
from .oracles import CONVERGED_DIRECTIONS, CONVERGED_STEPS, converged_ao, converged_params, oracle_ladder
from ._device import check_frame_memory, resolve_device
from .io import atomic_open, atomic_path, remove_stale_temps
from .camera import Camera
from .params import reference_settings
from .params import HBAOParams

# Keys of a grid that are not HBAOParams fields.
GRID_AXES = ("directions", "steps", "radius", "radius_fraction", "formulation", "blur", "resolution")
PARAM_FIELDS = tuple(f.name for f in fields(HBAOParams))
# Order in which grid axes are nested (the last one varies fastest); other axes follow, sorted.
AXIS_ORDER = ("resolution", "estimator", "formulation", "blur", "radius", "radius_fraction", "directions", "steps")

METRIC_NAMES = ("rmse", "rmse_corrected", "mae", "bias", "max_abs", "psnr", "ssim", "flip")
# Columns later versions added: a CSV that lacks only these is migrated (rewritten with them
# empty), so that a sweep begun by an earlier version still resumes.
# The scene knowledge a configuration reads beyond one depth layer (HBAOParams fields); a row of
# a CSV from before they had columns gets them from its key.
KNOWLEDGE_COLUMNS = ("guard_band", "layers", "thickness", "fallback_rays")
# The error of the ladder's rungs against the reference (sweep(ladder=True)): the best any
# estimator that knows one layer, plus a guard band, plus depth layers can do.
LADDER_COLUMNS = ("ladder_one_layer", "ladder_guard_band", "ladder_layers")
ADDED_COLUMNS = ("rmse_corrected", "rmse_corrected_blurred") + KNOWLEDGE_COLUMNS + LADDER_COLUMNS
# The columns of each earlier version, by what it lacked (a CSV with one of them is migrated).
_EARLIER_LACKS = (KNOWLEDGE_COLUMNS + LADDER_COLUMNS, ADDED_COLUMNS)
STAGES = ("raster", "ao", "blur", "composite")

COLUMNS = (
    ["scene", "width", "height", "estimator", "formulation", "directions", "steps", "normal_rays", "radius",
     "radius_fraction", "blur", "blur_radius", "angle_bias", "attenuation"]
    + list(KNOWLEDGE_COLUMNS)
    + ["device", "clock", "repeats"]
    + [f"ms_{s}" for s in STAGES]
    + ["ms_total", "ms_frame"]
    + list(METRIC_NAMES)
    + [f"{m}_blurred" for m in METRIC_NAMES]
    + ["sampling_error", "sampling_error_blurred", "screen_space_error"]
    + list(LADDER_COLUMNS)
    + ["ref_samples", "ref_stderr_mean", "error", "key"]
)
_INT_COLUMNS = {"width", "height", "directions", "steps", "normal_rays", "blur_radius", "repeats", "ref_samples",
                "layers", "fallback_rays"}
# guard_band is pixels ("16") or a fraction of the larger side ("0.25"), as HBAOParams takes it.
_STR_COLUMNS = {"scene", "estimator", "formulation", "attenuation", "device", "clock", "error", "key", "guard_band"}
_BOOL_COLUMNS = {"blur"}

# Timed frames: CUDA events need enough frames for a stable median; CPU wall clock is slow.
MIN_REPEATS_CUDA = 20
MIN_REPEATS_CPU = 3


# ---------------------------------------------------------------------------------- scenes


@dataclass(frozen=True)
class SweepScene:
    """One scene of a sweep: its name (unique in the sweep), geometry, camera and base parameters."""

    name: str
    scene: object
    camera: Camera
    params: HBAOParams


def resolve_scenes(scenes, base_dir=".") -> list[SweepScene]:
    """Turn the ``scenes`` argument of :func:`sweep` into :class:`SweepScene`\\ s.

    Each entry is a :class:`SweepScene`, a tuple ``(name, scene, camera)`` or
    ``(name, scene, camera, params)``, a scene description dict (as
    :func:`hbao_warp.config.load_config` returns; its ``[params]`` become the base parameters), or
    the path of a scene TOML (relative to ``base_dir``).
    """
    from .config import load_config, scene_from_config

    single_tuple = isinstance(scenes, tuple) and len(scenes) in (3, 4) and isinstance(scenes[0], str)
    if single_tuple or isinstance(scenes, (str, Path, dict, SweepScene)):
        scenes = [scenes]
    out = []
    for i, entry in enumerate(scenes):
        if isinstance(entry, SweepScene):
            out.append(entry)
        elif isinstance(entry, tuple) and len(entry) in (3, 4):
            name, scene, camera = entry[:3]
            params = entry[3] if len(entry) == 4 else HBAOParams()
            if not isinstance(name, str) or not name:
                raise ValueError(f"scenes[{i}]: the name must be a non-empty string, got {name!r}")
            if not isinstance(camera, Camera):
                raise ValueError(f"scenes[{i}]: the camera must be a hbao_warp.Camera, got {type(camera).__name__}")
            if not isinstance(params, HBAOParams):
                raise ValueError(f"scenes[{i}]: params must be an HBAOParams, got {type(params).__name__}")
            out.append(SweepScene(name, scene, camera, params))
        elif isinstance(entry, dict):
            scene, camera, params = scene_from_config(entry, base_dir)
            out.append(SweepScene(scene.name, scene, camera, params))
        elif isinstance(entry, (str, Path)):
            path = Path(entry)
            path = path if path.is_absolute() else Path(base_dir) / path
            scene, camera, params = scene_from_config(load_config(path), path.parent)
            out.append(SweepScene(scene.name, scene, camera, params))
        else:
            raise ValueError(
                f"scenes[{i}] must be (name, scene, camera[, params]), a scene description dict or a TOML path; "
                f"got {type(entry).__name__}"
            )
    if not out:
        raise ValueError("scenes must name at least one scene")
    names = [s.name for s in out]
    duplicates = sorted({n for n in names if names.count(n) > 1})
    if duplicates:
        raise ValueError(f"scenes must have unique names (rows are keyed by them); repeated: {', '.join(duplicates)}")
    return out


# ------------------------------------------------------------------------------------ grid


def _as_list(name, value) -> list:
    if name == "resolution":
        # One [w, h] pair or a list of them.
        if isinstance(value, (list, tuple)) and len(value) == 2 and all(isinstance(v, int) for v in value):
            value = [value]
        if not isinstance(value, (list, tuple)) or not value:
            raise ValueError(f"grid resolution must be a non-empty list of [width, height] pairs, got {value!r}")
        pairs = []
        for v in value:
            ok = isinstance(v, (list, tuple)) and len(v) == 2
            ok = ok and all(isinstance(x, int) and not isinstance(x, bool) and x >= 1 for x in v)
            if not ok:
                raise ValueError(f"grid resolution entries must be [width, height] with integers >= 1, got {v!r}")
            pairs.append((int(v[0]), int(v[1])))
        return pairs
    values = list(value) if isinstance(value, (list, tuple)) else [value]
    if not values:
        raise ValueError(f"grid {name} must not be an empty list")
    return values


def parse_grid(grid: dict) -> dict[str, list]:
    """Check a grid and return ``{key: list of values}`` (a scalar becomes a one-value list).

    Keys: ``directions``, ``steps``, ``radius`` (world units) or ``radius_fraction`` (of the
    scene's width), ``formulation``, ``blur`` (True: the base ``blur_radius``, False: 0),
    ``resolution`` (``[w, h]`` pairs), and any other :class:`HBAOParams` field.
    """
    if not isinstance(grid, dict):
        raise ValueError(f"grid must be a dict of parameter lists, got {type(grid).__name__}")
    allowed = set(GRID_AXES) | set(PARAM_FIELDS)
    unknown = sorted(k for k in grid if k not in allowed)
    if unknown:
        raise ValueError(f"unknown grid key{'s' if len(unknown) > 1 else ''} {', '.join(map(repr, unknown))}; "
                         f"allowed: {', '.join(sorted(allowed))}")
    if "radius" in grid and "radius_fraction" in grid:
        raise ValueError("grid takes radius (world units) or radius_fraction (of the scene width), not both")
    axes = {k: _as_list(k, v) for k, v in grid.items()}
    if "blur" in axes:
        if not all(isinstance(b, bool) for b in axes["blur"]):
            raise ValueError(f"grid blur must be true/false values, got {axes['blur']!r}")
        if len(axes.get("blur_radius", [])) > 1:
            raise ValueError("grid takes a list of blur_radius or blur on/off, not both")
    for name in ("radius_fraction",):
        for v in axes.get(name, []):
            if isinstance(v, bool) or not isinstance(v, (int, float)) or not (math.isfinite(v) and v > 0):
                raise ValueError(f"grid radius_fraction values must be finite numbers > 0, got {v!r}")
    return axes


@dataclass(frozen=True)
class Configuration:
    """One point of a sweep: a scene, the camera at the configuration's resolution, and the
    parameters with the radius resolved to world units."""

    scene: SweepScene
    camera: Camera
    params: HBAOParams

    @property
    def key(self) -> str:
        return config_key(self.scene.name, self.camera.width, self.camera.height, self.params)


def config_key(scene_name: str, width: int, height: int, params: HBAOParams) -> str:
    """A stable string naming a configuration: scene, resolution and every parameter (repr'd)."""
    values = ";".join(f"{k}={v!r}" for k, v in sorted(params.to_dict().items()))
    return f"{scene_name}|{width}x{height}|{values}"


def _key_items(key: str) -> dict:
    """The ``field: repr`` pairs of a :func:`config_key` ({} for a key without them)."""
    _, sep, values = key.rpartition("|")
    return dict(part.split("=", 1) for part in values.split(";") if "=" in part) if sep else {}


def current_key(key: str) -> str:
    """A key read from a CSV written by another version, in this version's terms: parameters that
    HBAOParams no longer has are dropped, and those it has gained get their defaults, so the rows
    of an older sweep still count as done. (A dropped parameter never changed the image: only
    options that give the same estimate, such as an equivalent kernel, are ever removed.)"""
    head, sep, _ = key.rpartition("|")
    if not sep:
        return key
    items = _key_items(key)
    if set(items) == set(PARAM_FIELDS):
        return key
    defaults = HBAOParams().to_dict()
    kept = {k: items.get(k, repr(defaults[k])) for k in PARAM_FIELDS}
    return f"{head}|" + ";".join(f"{k}={v}" for k, v in sorted(kept.items()))


def expand(scenes: list[SweepScene], grid: dict) -> list[Configuration]:
    """Every configuration of ``grid`` for every scene, in a fixed order; raises ValueError for
    a value HBAOParams rejects before anything is computed."""
    axes = parse_grid(grid)
    names = [k for k in AXIS_ORDER if k in axes] + sorted(k for k in axes if k not in AXIS_ORDER)
    configs = []
    for entry in scenes:
        for combo in itertools.product(*(axes[k] for k in names)):
            values = dict(zip(names, combo))
            camera = entry.camera
            if "resolution" in values:
                w, h = values.pop("resolution")
                camera = replace(camera, width=w, height=h)
            if "blur" in values:
                blur = values.pop("blur")
                radius = values.pop("blur_radius", entry.params.blur_radius)
                values["blur_radius"] = radius if blur else 0
            if "radius_fraction" in values:
                values["radius"] = float(values.pop("radius_fraction")) * entry.scene.width
            try:
                params = entry.params.replace(**values)
                params = params.replace(radius=params.resolve_radius(entry.scene.width))
            except ValueError as exc:
                raise ValueError(f"grid value for scene {entry.name!r}: {exc}") from None
            configs.append(Configuration(entry, camera, params))
    return configs


# The speed variants a sweep can trade (HBAOParams fields with no CSV column of their own; a
# row's key names them): field, the repr of its value when on, the tag labels show.
VARIANT_TAGS = (("ao_resolution", "'half'", "half"), ("deinterleaved", "True", "di"), ("fast_math", "True", "fm"))


def variant_tag(row) -> str:
    """The speed variants a row's configuration uses, e.g. ``"half fm"`` ("" for none), read from
    its ``key``."""
    items = _key_items(str(row.get("key") or ""))
    return " ".join(tag for name, on, tag in VARIANT_TAGS if items.get(name) == on)


def config_label(row) -> str:
    """Short name of a configuration, e.g. ``"h 8x8 b"``: formulation initial (or the baseline
    estimator's name), directions x steps, ``b`` when blurred, then its speed variants
    (:func:`variant_tag`: ``half``, ``di`` deinterleaved, ``fm`` fast math) and the scene knowledge it
    reads (:func:`knowledge_tag`: ``gb`` guard band, ``L`` depth layers, ``fb`` fallback rays)."""
    blur = row.get("blur")
    estimator = row.get("estimator") or "hbao"
    name = str(row.get("formulation", "?"))[:1] if estimator == "hbao" else estimator
    tag = " ".join(t for t in (variant_tag(row), knowledge_tag(row)) if t)
    return f"{name} {row.get('directions')}x{row.get('steps')}" + (" b" if blur else "") + (f" {tag}" if tag else "")


# ------------------------------------------------------------------------------------- CSV


def _format_value(value) -> str:
    if value is None:
        return ""
    if isinstance(value, (float, np.floating)):
        return repr(float(value)) if math.isfinite(value) else ""
    if isinstance(value, (bool, np.bool_)):
        return "True" if value else "False"
    return str(value)


def _format_line(values) -> bytes:
    buf = _stdio.StringIO()
    csv.writer(buf, lineterminator="\n").writerow([_format_value(v) for v in values])
    return buf.getvalue().encode("utf-8")


def parse_row(raw: dict) -> dict:
    """A CSV row (strings) with its numbers, booleans and missing values typed: an empty float is
    NaN, an empty integer None. A value that is not a number raises ``ValueError`` naming its column."""
    row = {}
    for name in COLUMNS:
        text = raw.get(name, "")
        text = "" if text is None else text
        if name in _STR_COLUMNS:
            row[name] = text
        elif name in _BOOL_COLUMNS:
            row[name] = text == "True"
        else:
            try:
                if name in _INT_COLUMNS:
                    row[name] = int(text) if text else None
                else:
                    row[name] = float(text) if text else math.nan
            except ValueError:
                raise ValueError(f"column {name} holds {text!r}, not a number") from None
    return row


class SweepCSVWarning(UserWarning):
    """A line of a sweep CSV that does not parse was skipped (its configuration counts as not done)."""


def _parse_rows(path: Path, text: str, header: list) -> list[dict]:
    """The rows of a sweep CSV's ``text`` (its header line included) with ``header`` as columns;
    a line with another number of fields, a value that is not a number or no key is skipped, with
    a :class:`SweepCSVWarning` naming ``path`` and the line."""
    reader = csv.reader(_stdio.StringIO(text))
    next(reader, None)
    rows = []
    for record in reader:
        line = reader.line_num
        if not record:
            continue
        try:
            if len(record) != len(header):
                raise ValueError(f"{len(record)} fields, not {len(header)}")
            row = parse_row(dict(zip(header, record)))
            if not row["key"]:
                raise ValueError("no key")
        except ValueError as exc:
            warnings.warn(f"{path}:{line}: skipped a malformed row ({exc})", SweepCSVWarning, stacklevel=3)
            continue
        rows.append(_knowledge_from_key(row))
    return rows


def _knowledge_from_key(row: dict) -> dict:
    """``row`` with its empty scene-knowledge columns read from its key (a row an earlier version
    wrote; a key without the field means the default, as :func:`current_key` reads it)."""
    if row["layers"] is not None:
        return row
    items = _key_items(current_key(row["key"]))
    defaults = HBAOParams()
    for name in KNOWLEDGE_COLUMNS:
        text = items.get(name)
        value = getattr(defaults, name) if text is None else _literal(text)
        row[name] = _knowledge_value(name, value)
    return row


def _literal(text: str):
    """The value of a key's repr'd field (numbers and None only: what the knowledge fields hold)."""
    if text == "None":
        return None
    try:
        return int(text)
    except ValueError:
        return float(text)


def _knowledge_value(name: str, value):
    """A scene-knowledge field as its column holds it (a string for guard_band, NaN for no thickness)."""
    if name == "guard_band":
        return str(value)
    if name == "thickness":
        return math.nan if value is None else float(value)
    return int(value)


def knowledge_tag(row) -> str:
    """The scene knowledge a row's configuration reads beyond one depth layer, e.g. ``"gb16 L2 fb4"``
    ("" for none): its guard band, depth layers and fallback rays (the thickness only changes how
    much of it is trusted, and is not tagged)."""
    tags = []
    guard = str(row.get("guard_band") or "0")
    if guard not in ("0", "0.0", "nan", ""):
        tags.append(f"gb{guard}")
    if (row.get("layers") or 1) > 1:
        tags.append(f"L{row['layers']}")
    if row.get("fallback_rays"):
        tags.append(f"fb{row['fallback_rays']}")
    return " ".join(tags)


def _header_of(path: Path, data: bytes) -> list:
    """The columns named by the first line of ``data``; ValueError naming ``path`` when it is no CSV
    a sweep wrote (it is then left exactly as it is)."""
    first = data.split(b"\n", 1)[0]
    try:
        header = next(csv.reader([first.decode("utf-8")]), [])
    except (UnicodeDecodeError, csv.Error):
        header = None
    if header not in [COLUMNS] + [[c for c in COLUMNS if c not in lacks] for lacks in _EARLIER_LACKS]:
        shown = header if header is not None else "not text"
        raise ValueError(f"out_csv {str(path)!r} has other columns than a sweep writes; give a new file "
                         f"(its columns: {shown})")
    return header


def _prepare_csv(path: Path) -> list[dict]:
    """Rows already in ``path``, after cutting a trailing partial line; a new file gets the header.

    Nothing is written to a file until its header shows it is a sweep CSV. A line without its
    newline is a row whose write was interrupted: it is cut away so the rerun recomputes that
    configuration.
    """
    path.parent.mkdir(parents=True, exist_ok=True)
    data = path.read_bytes() if path.exists() else b""
    if not data:
        with atomic_open(path, "wb") as f:
            f.write(_format_line(COLUMNS))
        return []
    header = _header_of(path, data)
    if not data.endswith(b"\n"):
        keep = data.rfind(b"\n") + 1
        with open(path, "r+b") as f:
            f.truncate(keep)
            os.fsync(f.fileno())
        data = data[:keep]
    rows = _parse_rows(path, data.decode("utf-8", "replace"), header)
    if header != COLUMNS:  # an earlier version's columns: the added scores read as NaN (not computed then)
        _rewrite_without(path, rows)
    return rows


def _rewrite_without(path: Path, rows: list[dict]) -> None:
    """Replace ``path`` by a file holding the header and ``rows`` (atomically, by rename)."""
    with atomic_open(path, "wb") as f:
        f.write(_format_line(COLUMNS))
        for r in rows:
            f.write(_format_line([r[c] for c in COLUMNS]))


class SweepLock:
    """``<csv>.lock`` held (``flock``) while a sweep writes its CSV: a second sweep of the same CSV
    is refused with the process that holds it. The kernel drops the lock when the holder ends,
    however it ends, so a killed sweep never leaves it held; the file is removed on release."""

    def __init__(self, csv_path: Path):
        self.path = csv_path.with_name(csv_path.name + ".lock")
        self._fd = None

    def __enter__(self):
        import fcntl

        while True:
            fd = os.open(self.path, os.O_RDWR | os.O_CREAT, 0o644)
            try:
                fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
            except BlockingIOError:
                holder = os.read(fd, 200).decode("utf-8", "replace").strip() or "another process"
                os.close(fd)
                raise ValueError(f"out_csv {str(self.path.with_suffix(''))!r} is being written by another sweep "
                                 f"({holder}, holding {self.path.name}); wait for it to end or give another "
                                 f"output") from None
            except BaseException:
                os.close(fd)
                raise
            try:
                same = os.path.samestat(os.fstat(fd), os.stat(self.path))
            except FileNotFoundError:
                same = False
            if same:  # not a file a releasing holder removed meanwhile
                break
            os.close(fd)
        os.ftruncate(fd, 0)
        os.write(fd, f"process {os.getpid()} on {socket.gethostname()}\n".encode())
        self._fd = fd
        return self

    def __exit__(self, *exc):
        try:
            os.unlink(self.path)
        except FileNotFoundError:
            pass
        os.close(self._fd)
        self._fd = None
        return False


def _append_row(f, row: dict) -> dict:
    """Write ``row`` as one complete line in a single write, flush it to disk, return it typed as
    it reads back."""
    line = _format_line([row.get(c) for c in COLUMNS])
    f.write(line)
    f.flush()
    os.fsync(f.fileno())
    return parse_row(next(csv.DictReader(_stdio.StringIO(line.decode("utf-8")), fieldnames=COLUMNS)))


def read_csv(path) -> list[dict]:
    """All complete rows of a sweep CSV, typed (see :func:`parse_row`); malformed lines are
    skipped with a :class:`SweepCSVWarning` naming the file and the line."""
    path = Path(path)
    if not path.is_file():
        raise ValueError(f"path {str(path)!r} is not an existing sweep CSV")
    data = path.read_bytes()
    header = _header_of(path, data)
    data = data[: data.rfind(b"\n") + 1]
    return _parse_rows(path, data.decode("utf-8", "replace"), header)


# ------------------------------------------------------------------------------ decomposition


def _rmse(a, b, mask) -> float:
    d = (np.asarray(a, dtype=np.float64) - np.asarray(b, dtype=np.float64))[mask]
    return float(np.sqrt(np.mean(d * d)))


def decompose_error(scene, camera, params: HBAOParams, reference, device=None, *,
                    converged_directions: int = CONVERGED_DIRECTIONS, converged_steps: int = CONVERGED_STEPS,
                    gbuffer=None, estimate=None, converged=None) -> dict:
    """Split the error of ``params`` against ``reference`` into sampling and screen-space parts.

    The converged screen-space answer is the same estimator with ``converged_directions`` x
    ``converged_steps``, ``jitter=False`` and the blur off. Then

    * ``screen_space_error`` = RMSE(converged, reference): what the method gets wrong even with
      unlimited samples (the height-field assumption, "within R" of the horizon, the normal rays);
    * ``sampling_error`` = RMSE(estimate, converged): what too few directions and steps add;
    * ``total`` = RMSE(estimate, reference).

    The three are RMSEs, not variances: ``total`` is not in general the root of the sum of the
    other two squares (the parts can correlate). ``*_blurred`` are the same for the blurred
    estimate (equal to the raw ones when ``params.blur_radius`` is 0).

    ``reference`` is a :class:`hbao_warp.reference.ReferenceResult` or an (H, W) visibility
    array. ``gbuffer`` (rasterised if None), ``estimate`` (a ``(raw, blurred)`` pair of (H, W)
    arrays, computed if None) and ``converged`` (an (H, W) array, computed if None) let a caller
    reuse work. Scores are over pixels covered in the G-buffer (and the reference's mask).
    Returns also ``converged_ao`` (the array) and the converged directions and steps.
    """
    if not isinstance(params, HBAOParams):
        raise ValueError(f"params must be an HBAOParams, got {type(params).__name__}")
    for name, value in (("converged_directions", converged_directions), ("converged_steps", converged_steps)):
        if isinstance(value, bool) or not isinstance(value, int) or not 1 <= value <= 256:
            raise ValueError(f"{name} must be an integer in [1, 256], got {value!r}")
    dev = resolve_device(device)
    if gbuffer is None:
        from .raster import rasterize

        # The guard band and the layers change what the estimator reads: the same G-buffer as it renders.
        gbuffer = rasterize(scene, camera, device=dev, **params.raster_options())
    mask = gbuffer.mask.numpy().astype(bool)
    if hasattr(reference, "visibility"):  # a ReferenceResult
        ref_vis = np.asarray(reference.visibility)
        mask = mask & np.asarray(reference.mask, dtype=bool)
    else:
        ref_vis = np.asarray(reference)
    if ref_vis.shape != mask.shape:
        raise ValueError(f"reference has shape {ref_vis.shape}, expected {mask.shape} (the camera's)")
    if not mask.any():
        raise ValueError("the G-buffer has no covered pixels: nothing to decompose")
    if estimate is None:
        result = pipeline.hbao(gbuffer, camera, params, device=dev, scene=scene)
        estimate = (result.raw.numpy(), result.blurred.numpy())
    raw, blurred = (np.asarray(e) for e in estimate)
    if converged is None:
        converged = converged_ao(gbuffer, params, converged_directions, converged_steps, device=dev, scene=scene)
    converged = np.asarray(converged)
    return {
        "total": _rmse(raw, ref_vis, mask),
        "sampling_error": _rmse(raw, converged, mask),
        "screen_space_error": _rmse(converged, ref_vis, mask),
        "total_blurred": _rmse(blurred, ref_vis, mask),
        "sampling_error_blurred": _rmse(blurred, converged, mask),
        "converged_directions": converged_directions,
        "converged_steps": converged_steps,
        "converged_ao": converged,
    }


# ----------------------------------------------------------------------------------- sweep


def _check_int(name, value, lo, hi=None):
    if isinstance(value, bool) or not isinstance(value, int) or value < lo or (hi is not None and value > hi):
        rng = f"in [{lo}, {hi}]" if hi is not None else f">= {lo}"
        raise ValueError(f"{name} must be an integer {rng}, got {value!r}")


def _check_options(configs, dev, repeats, warmup, reference_samples, reference_stderr, reference_seed, decompose,
                   converged_directions, converged_steps, keep_errors) -> None:
    """Refuse, before anything is computed, an option that would fail every configuration."""
    _check_int("warmup", warmup, 0)
    least = MIN_REPEATS_CUDA if dev.is_cuda else MIN_REPEATS_CPU
    _check_int(f"repeats (on {'CUDA' if dev.is_cuda else 'the CPU'})", repeats, least)
    _check_int("reference_seed", reference_seed, 0, 2**31 - 1)
    if reference_stderr is not None and (isinstance(reference_stderr, bool)
                                         or not isinstance(reference_stderr, (int, float))
                                         or not (math.isfinite(reference_stderr) and reference_stderr > 0)):
        raise ValueError(f"reference_stderr must be a finite number > 0 or absent, got {reference_stderr!r}")
    for name, value in (("decompose", decompose), ("keep_errors", keep_errors)):
        if not isinstance(value, bool):
            raise ValueError(f"{name} must be true or false, got {value!r}")
    if decompose:
        _check_int("converged_directions", converged_directions, 1, 256)
        _check_int("converged_steps", converged_steps, 1, 256)
    sizes = sorted({(c.camera.width, c.camera.height) for c in configs})
    _check_int("reference_samples", reference_samples, 1, reference.REFERENCE_MAX_SAMPLES)
    for w, h in sizes:
        reference.check_reference_work(reference_samples, w, h, "reference_samples")
        check_frame_memory(w, h, dev, "a sweep resolution")


def _scores(prefix_suffix: str, scores: dict) -> dict:
    return {f"{m}{prefix_suffix}": scores.get(m, math.nan) for m in METRIC_NAMES}


def _knowledge(params: HBAOParams) -> dict:
    return {name: _knowledge_value(name, getattr(params, name)) for name in KNOWLEDGE_COLUMNS}


def _run_configuration(cfg: Configuration, dev, repeats, warmup, ref_for, decompose, conv_for,
                       ladder_for=None) -> dict:
    scene, camera, params = cfg.scene.scene, cfg.camera, cfg.params
    result = pipeline.render(scene, camera, params, device=dev)
    timing = pipeline.time_frame(scene, camera, params, device=dev, repeats=repeats, warmup=warmup)
    stages = timing.get("stages", {})
    ms = {s: float(stages[s]) if s in stages else math.nan for s in STAGES}
    if params.blur_radius == 0 and "blur" not in stages:
        ms["blur"] = 0.0
    ref = ref_for(cfg, result.gbuffer)
    mask = result.mask & np.asarray(ref.mask, dtype=bool)
    row = {
        "scene": cfg.scene.name,
        "width": camera.width,
        "height": camera.height,
        "estimator": params.estimator,
        "formulation": params.formulation,
        "directions": params.directions,
        "steps": params.steps,
        "normal_rays": params.normal_rays,
        "radius": float(result.radius),
        "radius_fraction": float(result.radius) / float(scene.width),
        "blur": params.blur_radius > 0,
        "blur_radius": params.blur_radius,
        "angle_bias": params.angle_bias,
        "attenuation": params.attenuation,
        **_knowledge(params),
        "device": timing.get("device", str(dev)),
        "clock": timing.get("clock", ""),
        "repeats": timing.get("repeats", repeats),
        **{f"ms_{s}": ms[s] for s in STAGES},
        "ms_total": ms["ao"] + ms["blur"],
        "ms_frame": float(timing.get("total_ms", math.nan)),
        **_scores("", metrics.compare(result.ao_raw, ref.visibility, mask, ref_stderr=ref.stderr)),
        **_scores("_blurred", metrics.compare(result.ao, ref.visibility, mask, ref_stderr=ref.stderr)),
        "ref_samples": int(ref.samples),
        "ref_stderr_mean": float(np.mean(ref.stderr[mask])),
        "error": "",
        "key": cfg.key,
    }
    if decompose:
        parts = decompose_error(scene, camera, params, ref, dev, gbuffer=result.gbuffer,
                                estimate=(result.ao_raw, result.ao), converged=conv_for(cfg, result.gbuffer))
        row.update({k: parts[k] for k in ("sampling_error", "sampling_error_blurred", "screen_space_error")})
    if ladder_for is not None:
        row.update(ladder_for(cfg, ref))
    return row


def _error_row(cfg: Configuration, dev, exc: Exception) -> dict:
    p = cfg.params
    message = f"{type(exc).__name__}: {exc}".replace("\n", " ")
    return {
        "scene": cfg.scene.name, "width": cfg.camera.width, "height": cfg.camera.height,
        "estimator": p.estimator, "formulation": p.formulation, "directions": p.directions, "steps": p.steps,
        "normal_rays": p.normal_rays, "radius": p.radius, "radius_fraction": p.radius / float(cfg.scene.scene.width), "blur": p.blur_radius > 0,
        "blur_radius": p.blur_radius, "angle_bias": p.angle_bias, "attenuation": p.attenuation, **_knowledge(p),
        "device": str(dev), "error": message, "key": cfg.key,
    }


def sweep(
    scenes,
    grid: dict,
    out_csv,
    reference_cache=None,
    device=None,
    repeats: int = 20,
    warmup: int = 3,
    reference_samples: int = 256,
    reference_stderr: float | None = None,
    reference_seed: int = 0,
    decompose: bool = False,
    converged_directions: int = CONVERGED_DIRECTIONS,
    converged_steps: int = CONVERGED_STEPS,
    progress: bool = True,
    keep_errors: bool = False,
    base_dir=".",
    ladder: bool = False,
) -> list[dict]:
    """Render, time and score every configuration of ``grid`` for every scene; append rows to ``out_csv``.

    Parameters
    ----------
    scenes:
        A list of ``(name, scene, camera[, params])`` tuples, scene description dicts or scene
        TOML paths (see :func:`resolve_scenes`); each scene's params are the base that the grid
        changes.
    grid:
        ``{key: list}`` (see :func:`parse_grid`); scalars are fixed parameters.
    out_csv:
        The CSV. Rows already in it (by ``key``) are not recomputed; a trailing partial line is
        cut away first, and malformed lines are skipped (named in a warning). A file that is not
        a sweep CSV is refused untouched; ``<out_csv>.lock`` keeps a second sweep off it.
    reference_cache:
        Folder of cached reference images (default: ``reference_cache/`` beside ``out_csv``). The
        reference is ray traced once per scene, camera, resolution, radius and attenuation.
    device:
        Warp device (default: Warp's default device).
    repeats, warmup:
        Timed and untimed frames per configuration: ``repeats`` >= 20 on CUDA, >= 3 on the CPU.
    reference_samples, reference_stderr, reference_seed:
        Rays per pixel of the reference (at most), its early-stop standard error, its seed.
    decompose:
        Also fill ``sampling_error``, ``sampling_error_blurred`` and ``screen_space_error``
        (see :func:`decompose_error`) with a ``converged_directions`` x ``converged_steps``
        converged answer, computed once per scene, resolution and non-sampling parameters.
    progress:
        Show a tqdm progress bar (on stderr).
    keep_errors:
        Keep the rows of configurations that failed in an earlier run instead of computing them
        again (by default they are removed and recomputed: the failure may have been transient).
    base_dir:
        Folder that relative scene TOML paths are relative to.
    ladder:
        Also fill ``ladder_one_layer``, ``ladder_guard_band`` and ``ladder_layers``: the RMSE
        against the reference of rungs a, b and c of the ladder of oracles
        (:func:`hbao_warp.oracles.oracle_ladder`, with the reference's own rays, a guard band and
        depth layers at the ladder's defaults), traced once per reference: the best any estimator
        knowing that much of the scene can do, beside what each row does.

    Returns the rows of this sweep's configurations (earlier ones read back from the CSV, new
    ones as written), typed, in grid order. See the module docstring for the columns.
    """
    dev = resolve_device(device)
    configs = expand(resolve_scenes(scenes, base_dir), grid)
    _check_options(configs, dev, repeats, warmup, reference_samples, reference_stderr, reference_seed, decompose,
                   converged_directions, converged_steps, keep_errors)
    if not isinstance(ladder, bool):
        raise ValueError(f"ladder must be true or false, got {ladder!r}")
    out_csv = Path(out_csv)
    cache_dir = Path(reference_cache) if reference_cache is not None else out_csv.parent / "reference_cache"
    if out_csv.is_dir():
        raise ValueError(f"out_csv {str(out_csv)!r} is a folder; give the path of a CSV file")
    out_csv.parent.mkdir(parents=True, exist_ok=True)
    with SweepLock(out_csv):
        return _sweep_locked(configs, out_csv, cache_dir, dev, repeats, warmup, reference_samples, reference_stderr,
                             reference_seed, decompose, converged_directions, converged_steps, progress, keep_errors,
                             ladder)


def _sweep_locked(configs, out_csv, cache_dir, dev, repeats, warmup, reference_samples, reference_stderr,
                  reference_seed, decompose, converged_directions, converged_steps, progress, keep_errors, ladder):
    # What killed writers left: a temporary CSV rewrite or cache entry of a process that is gone.
    remove_stale_temps(out_csv.parent, out_csv.name)
    remove_stale_temps(cache_dir)
    existing = _prepare_csv(out_csv)
    if not keep_errors and any(r["error"] for r in existing):
        existing = [r for r in existing if not r["error"]]
        _rewrite_without(out_csv, existing)
    done = {current_key(r["key"]): r for r in existing}
    todo = [c for c in configs if c.key not in done]

    references: dict = {}

    def ref_for(cfg: Configuration, gbuffer):
        settings = reference_settings(cfg.params.estimator, cfg.params, cfg.params.sector_weighting)
        key = (cfg.scene.name, cfg.camera, cfg.params.radius, settings["weighting"], settings["attenuation"])
        if key not in references:
            references[key] = reference.reference_ao_cached(
                cfg.scene.scene, cfg.camera, cfg.params.radius, cache_dir, weighting=settings["weighting"],
                attenuation=settings["attenuation"], samples=reference_samples, target_stderr=reference_stderr,
                seed=reference_seed, gbuffer=gbuffer, device=dev,
            )
        return references[key]

    converged: dict = {}

    def conv_for(cfg: Configuration, gbuffer):
        p = converged_params(cfg.params, converged_directions, converged_steps)
        key = (cfg.scene.name, cfg.camera, p)
        if key not in converged:
            converged[key] = converged_ao(gbuffer, cfg.params, converged_directions, converged_steps, device=dev,
                                          scene=cfg.scene.scene)
        return converged[key]

    ladders: dict = {}

    def ladder_for(cfg: Configuration, ref) -> dict:
        settings = reference_settings(cfg.params.estimator, cfg.params, cfg.params.sector_weighting)
        key = (cfg.scene.name, cfg.camera, cfg.params.radius, settings["weighting"], settings["attenuation"])
        if key not in ladders:
            # The reference's own rays (its samples and seed), so that it is rung d of this ladder.
            result = oracle_ladder(cfg.scene.scene, cfg.camera, cfg.params, samples=int(ref.samples),
                                   seed=reference_seed, estimator=False, reference=ref, device=dev)
            errors = result.errors()
            ladders[key] = {f"ladder_{rung}": errors[rung] for rung in ("one_layer", "guard_band", "layers")}
        return ladders[key]

    from tqdm.auto import tqdm

    if not todo:  # nothing to write: the CSV is not even opened for writing
        return [done[c.key] for c in configs]
    new_rows = {}
    with open(out_csv, "ab", buffering=0) as f, tqdm(
        total=len(configs), initial=len(configs) - len(todo), disable=not progress, desc="sweep",
        unit="config", file=sys.stderr,
    ) as bar:
        for cfg in todo:
            bar.set_postfix_str(f"{cfg.scene.name} {cfg.camera.width}x{cfg.camera.height} {config_label(_label_fields(cfg))}")
            try:
                row = _run_configuration(cfg, dev, repeats, warmup, ref_for, decompose, conv_for,
                                         ladder_for if ladder else None)
            except (OSError, MemoryError):  # the machine's fault, not the configuration's: stop, rerun later
                raise
            except Exception as exc:  # recorded, not fatal: one bad configuration must not stop a long sweep
                row = _error_row(cfg, dev, exc)
            new_rows[cfg.key] = _append_row(f, row)
            bar.update(1)
    return [new_rows[c.key] if c.key in new_rows else done[c.key] for c in configs]


def _label_fields(cfg: Configuration) -> dict:
    p = cfg.params
    return {"estimator": p.estimator, "formulation": p.formulation, "directions": p.directions, "steps": p.steps,
            "blur": p.blur_radius > 0, **_knowledge(p)}


# ---------------------------------------------------------------------------------- Pareto


def _finite(value) -> float | None:
    try:
        v = float(value)
    except (TypeError, ValueError):
        return None
    return v if math.isfinite(v) else None


def pareto(rows, x: str = "ms_total", y: str = "rmse") -> list[dict]:
    """The rows no other row beats on both ``x`` and ``y`` (both minimised), sorted by ``x``.

    A row is dominated when another is at most as large in both and smaller in one. Rows with
    exactly the same ``(x, y)`` do not dominate each other, so all of them are kept (in their
    input order). Rows whose ``x`` or ``y`` is missing, not a number or not finite are ignored.
    """
    valid = []
    for index, row in enumerate(rows):
        vx, vy = _finite(row.get(x)), _finite(row.get(y))
        if vx is not None and vy is not None:
            valid.append((vx, vy, index, row))
    valid.sort(key=lambda t: (t[0], t[1], t[2]))
    front = []
    best_y = math.inf
    best_x = None
    for vx, vy, _, row in valid:
        if vy < best_y:
            front.append(row)
            best_y, best_x = vy, vx
        elif vy == best_y and vx == best_x:  # an exact tie with the last frontier point
            front.append(row)
    return front


def format_table(rows, columns=None) -> str:
    """A plain-text table of ``rows``: the configuration label, then ``columns``."""
    columns = columns or ["ms_total", "rmse_blurred", "rmse", "ssim_blurred"]
    header = ["scene", "resolution", "config"] + list(columns)
    body = []
    for r in rows:
        cells = [str(r.get("scene", "")), f"{r.get('width')}x{r.get('height')}", config_label(r)]
        for c in columns:
            v = r.get(c)
            if isinstance(v, float):  # NaN: a score not computed (SSIM without scikit-image, no decomposition)
                cells.append("n/a" if math.isnan(v) else f"{v:.4g}")
            else:
                cells.append("" if v is None else str(v))
        body.append(cells)
    widths = [max(len(h), *(len(b[i]) for b in body)) if body else len(h) for i, h in enumerate(header)]
    lines = ["  ".join(h.ljust(w) for h, w in zip(header, widths)), "  ".join("-" * w for w in widths)]
    lines += ["  ".join(c.ljust(w) for c, w in zip(b, widths)) for b in body]
    return "\n".join(lines)


# ------------------------------------------------------------------------------ TOML sweeps

SWEEP_OPTIONS = ("scenes", "repeats", "warmup", "reference_samples", "reference_stderr", "reference_seed",
                 "reference_cache", "output", "pareto_png", "decompose", "converged_directions",
                 "converged_steps", "keep_errors", "ladder")


@dataclass
class SweepConfig:
    """A sweep TOML, resolved: scenes, grid, options for :func:`sweep`, and the output paths."""

    scenes: list
    grid: dict
    options: dict
    output: Path
    pareto_png: Path


def _confined(path: Path, value: str, name: str, roots: list, allow_outside: bool, follow_last: bool) -> Path:
    """``value`` (a path from the sweep file) resolved, refused unless it lies inside one of
    ``roots``: a ``../`` or an absolute path, or a symlink on the way, must not send a write
    elsewhere. The last component is followed too where the write would follow it (the CSV is
    appended to); a file replaced by rename (the PNG) may itself be a symlink, which is replaced."""
    target = path.resolve() if follow_last else path.parent.resolve() / path.name
    if allow_outside or any(target == r or r in target.parents for r in roots):
        return path
    shown = " or ".join(str(r) for r in roots)
    raise ValueError(f"[sweep] {name} = {value!r} resolves to {target}, outside {shown}; give a path inside, "
                     f"or pass --allow-outside-paths to write there")


def load_sweep_config(path, out_csv=None, allow_outside: bool = False) -> SweepConfig:
    """Read a sweep TOML: a scene description plus a ``[sweep]`` table.

    ``[sweep]`` holds the grid (any key :func:`parse_grid` takes) and the options ``scenes`` (a
    list of scene TOMLs relative to this file; then this file has no [scene] or [camera] and its
    [params] apply to every scene), ``repeats``, ``warmup``, ``reference_samples``,
    ``reference_stderr``, ``reference_seed``, ``reference_cache``, ``decompose``,
    ``converged_directions``, ``converged_steps``, ``keep_errors``, ``ladder``, ``output`` (the CSV) and
    ``pareto_png``; paths are relative to this file. ``out_csv`` overrides ``output``; the PNG then
    goes beside it as ``<stem>_pareto.png``.

    The paths written to (``output``, ``pareto_png``, ``reference_cache``) must resolve inside
    this file's folder, the current folder or the folder of ``out_csv``, symlinks followed,
    unless ``allow_outside`` is true; otherwise ``ValueError`` names the key.
    """
    from .config import load_config, read_toml, scene_from_config, validate_config

    path = Path(path).expanduser()
    raw = read_toml(path)  # raises ValueError for a missing or invalid file
    config = load_config(path, raw)
    table = config.get("sweep")
    if not isinstance(table, dict):
        raise ValueError(f"{path}: a sweep description needs a [sweep] table")
    base = path.parent
    options = {k: v for k, v in table.items() if k in SWEEP_OPTIONS}
    grid = {k: v for k, v in table.items() if k not in SWEEP_OPTIONS}
    try:
        parse_grid(grid)
    except ValueError as exc:
        raise ValueError(f"{path}: [sweep] {exc}") from None

    scene_paths = options.pop("scenes", None)
    if scene_paths is not None:
        if "scene" in raw or "camera" in raw:
            raise ValueError(f"{path}: [sweep] scenes replaces [scene] and [camera]; give one or the other")
        if not isinstance(scene_paths, list) or not scene_paths or not all(isinstance(s, str) for s in scene_paths):
            raise ValueError(f"{path}: [sweep] scenes must be a non-empty list of scene TOML paths")
        overrides = config["params"]
        scenes = []
        for s in scene_paths:
            p = Path(s) if Path(s).is_absolute() else base / s
            sub = load_config(p)
            sub["params"] = {**sub["params"], **overrides}
            if "radius" in overrides:
                sub["params"].pop("radius_fraction", None)
            if "radius_fraction" in overrides:
                sub["params"].pop("radius", None)
            scene, camera, params = scene_from_config(validate_config(sub), p.parent)
            scenes.append((scene.name, scene, camera, params))
    else:
        scene, camera, params = scene_from_config(config, base)
        scenes = [(scene.name, scene, camera, params)]

    roots = [base.resolve(), Path.cwd().resolve()]
    if out_csv is not None:
        roots.append(Path(out_csv).parent.resolve())

    def rel(value, name, follow_last=True):
        if not isinstance(value, str) or not value:
            raise ValueError(f"{path}: [sweep] {name} must be a non-empty path string, got {value!r}")
        p = Path(value).expanduser()
        p = p if p.is_absolute() else base / p
        try:
            return _confined(p, value, name, roots, allow_outside, follow_last)
        except ValueError as exc:
            raise ValueError(f"{path}: {exc}") from None

    if out_csv is not None:
        output = Path(out_csv)
        png = output.with_name(output.stem + "_pareto.png")
    else:
        output = rel(options.pop("output", f"{path.stem}.csv"), "output")
        png = rel(options["pareto_png"], "pareto_png", False) if "pareto_png" in options else output.with_name(
            output.stem + "_pareto.png")
    options.pop("output", None)
    options.pop("pareto_png", None)
    if "reference_cache" in options:
        options["reference_cache"] = rel(options["reference_cache"], "reference_cache")
    for name in ("decompose", "keep_errors", "ladder"):
        if name in options and not isinstance(options[name], bool):
            raise ValueError(f"{path}: [sweep] {name} must be true or false, got {options[name]!r}")
    return SweepConfig(scenes=scenes, grid=grid, options=options, output=output, pareto_png=png)


def run_sweep_config(args, pareto_plot) -> int:
    """The ``hbao-warp sweep CONFIG.toml`` command: run the sweep, print the Pareto frontier (time
    of AO + blur against the error of the delivered image), write the Pareto PNG that
    ``pareto_plot(rows, frontier, x=, y=)`` draws (the figures sit above the sweeps, so the command
    hands their function down). Returns 0."""
    cfg = load_sweep_config(args.config, getattr(args, "out", None), getattr(args, "allow_outside_paths", False))
    if getattr(args, "keep_errors", False):
        cfg.options["keep_errors"] = True
    earlier = _reusable_keys(cfg.output, cfg.options.get("keep_errors", False))
    rows = sweep(cfg.scenes, cfg.grid, cfg.output, device=getattr(args, "device", None), **cfg.options)
    reused = sum(current_key(r["key"]) in earlier for r in rows)
    failed = [r for r in rows if r["error"]]
    frontier = pareto(rows, x="ms_total", y="rmse_blurred")
    clock = ", ".join(sorted({r["clock"] for r in rows if r["clock"]})) or "no clock"
    devices = ", ".join(sorted({r["device"] for r in rows if r["device"]}))
    print(f"\n{len(rows)} configurations ({len(failed)} failed) on {devices}; times: {clock}, "
          "ms_total = AO + blur (median)")
    csv_path = cfg.output.resolve()
    if reused:
        print(f"reused {reused} rows from {csv_path}, computed {len(rows) - reused}"
              + ("; every row came from the CSV: give --out NEW.csv (or delete it) to measure again"
                 if reused == len(rows) else ""))
    for r in failed:
        print(f"  failed: {r['key']}: {r['error']}")
    print("Pareto frontier (ms_total against rmse_blurred, the error of the delivered image):")
    print(format_table(frontier))
    fig = pareto_plot(rows, frontier, x="ms_total", y="rmse_blurred")
    with atomic_path(cfg.pareto_png) as tmp:  # whole or not at all; a symlink there is replaced
        fig.savefig(tmp, dpi=150, format=cfg.pareto_png.suffix.lstrip(".").lower() or "png")
    print(f"rows in {csv_path}")
    print(f"wrote {cfg.pareto_png.resolve()}")
    return 0


def _reusable_keys(path: Path, keep_errors: bool) -> set:
    """The configuration keys that :func:`sweep` will read back from the CSV at ``path`` rather
    than compute (none for a missing or unreadable file: sweep itself says what is wrong with it,
    and warns of its malformed lines)."""
    try:
        with warnings.catch_warnings():
            warnings.simplefilter("ignore", SweepCSVWarning)
            earlier = read_csv(path) if path.is_file() else []
    except (ValueError, KeyError, OSError):
        return set()
    return {current_key(r["key"]) for r in earlier if keep_errors or not r["error"]}
