"""Tuning a view to a time budget or an error target: a multi-objective Optuna study.

Users come with a question: for this scene at this resolution, what is the most accurate AO
within a time budget, or the cheapest AO within an error target, and which knobs does it
need? :func:`tune` answers it with a study over two objectives, the cost and the error of a
configuration, averaged over the training views. Its Pareto set is the answer; the chosen
configuration is the most accurate one within the budget, or the cheapest one within the target.

What is measured:

* The error is the RMSE of the delivered (blurred) image against the ray-traced reference of
  the estimator's own weighting and falloff (:func:`hbao_warp.params.reference_settings`),
  with the reference's noise taken out: ``rmse_corrected_blurred`` of a sweep row. Each view's
  reference is traced once per weighting and kept in ``reference_cache``.
* The cost is ``cost="time"``: the AO pass plus the blur (a sweep's ``ms_total``), the median of
  ``repeats`` frames of :func:`hbao_warp.pipeline.time_frame`; GPU time from CUDA events on CUDA,
  wall clock on the CPU, and every output says which (``clock``). Or ``cost="samples"``: a
  deterministic proxy, the depth-buffer reads a pixel (:func:`samples_per_pixel`), for machines
  where wall clock is too noisy to rank configurations (tests, a shared CPU). The proxy cannot
  see what changes the cost of a sample rather than their number (deinterleaving, fast math).

The space covers only the knobs a configuration uses (:data:`KNOBS`, :func:`suggest`): the
estimator, and for HBAO its formulation; directions and steps; the options the estimator lists
(normal rays for "split", the angle bias for HBAO, the thickness for the bitmask); the scene
knowledge: depth layers (2 or more, for the estimators that read them), the guard band (with the
exact kernels only) and fallback rays where HBAOParams has them; the blur radius and, with the
blur on, its sharpness; half resolution, deinterleaving (full resolution only) and fast math
("horizon" only). A knob a sampled configuration does not use is not sampled and keeps its neutral
value. With ``cost="time"`` the cost of scene knowledge includes what it adds to the rasteriser.

Generalisation: the chosen configuration, the default one (each view's own parameters) and the
other Pareto configurations that meet the goal are scored on held-out views (other cameras from
:func:`hbao_warp.scene.camera_orbit`, other scenes), per view. A chosen configuration that misses
the goal there, or that another candidate beats there by more than :data:`HOLDOUT_TOLERANCE`, is
reported as winning only on its training views.

Workers and storage: the study lives in Optuna storage, a journal file (one machine or a shared
disk) or a database URL (several machines). ``workers=N`` starts N processes on one storage, each
pinned to a device (``cuda:i`` in turn, or the CPU). Two workers that time on one device would
corrupt each other's times, so with ``cost="time"`` that is refused. A worker takes a new trial
only while fewer than ``trials`` are finished or running (under a lock beside a journal file; a
database allows up to ``workers - 1`` extra trials). A trial left running by a process that died
on this host is marked failed and its configuration queued again, so a killed ``tune`` resumes
and keeps every finished trial exactly once. Each evaluation is also appended to
``<journal>.evaluations.jsonl``.
"""

from __future__ import annotations

import contextlib
import csv
import io as _stdio
import json
import math
import os
import socket
import sys
import tempfile
import time
from dataclasses import dataclass, field, fields, replace
from pathlib import Path

import numpy as np

from . import pipeline, reference
from ._device import resolve_device
from .camera import Camera
from .params import (AO_RESOLUTIONS, ESTIMATORS, FORMULATIONS, LAYERED_ESTIMATORS, MAX_LAYERS, HBAOParams,
                     reference_settings)
from .sweep import SweepScene, config_label, pareto, resolve_scenes

TUNE_EXTRA = "pip install 'hbao-warp[tune]'"

_PARAM_FIELDS = {f.name for f in fields(HBAOParams)}
# Every knob the search can turn, and the space it searches when none is given. The scene-knowledge
# knobs (the guard band, depth layers, thickness and fallback rays) count where HBAOParams has them.
KNOBS = tuple(k for k in ("estimator", "formulation", "directions", "steps", "normal_rays", "angle_bias",
                          "thickness", "layers", "guard_band", "fallback_rays", "fallback_slices", "blur_radius",
                          "blur_sharpness",
                          "ao_resolution", "deinterleaved", "fast_math") if k in _PARAM_FIELDS)
_INT_KNOBS = ("directions", "steps", "normal_rays", "layers", "fallback_rays", "blur_radius")
_FLOAT_KNOBS = ("angle_bias", "thickness", "blur_sharpness")
# A range of guard bands is of pixels (integer bounds) or of fractions of the image's larger side.
_MIXED_KNOBS = ("guard_band",)
# Knobs an estimator uses where it lists them in its options (Estimator.options).
_OPTION_KNOBS = ("normal_rays", "angle_bias")
DEFAULT_SPACE = {
    "estimator": list(ESTIMATORS),
    "formulation": list(FORMULATIONS),
    "directions": {"low": 1, "high": 32, "log": True},
    "steps": {"low": 1, "high": 32, "log": True},
    "normal_rays": {"low": 0, "high": 4},
    "angle_bias": {"low": 0.0, "high": 30.0},
    # Layered estimators only; one layer is what every other estimator reads.
    "layers": {"low": 2, "high": 4},
    # A margin in pixels; only the exact kernels read one.
    "guard_band": [0, 16, 64],
    # Rays a flagged slice traces (the hybrid estimator); thickness is left to each view, since it
    # is in world units.
    "fallback_rays": [0, 2, 8],
    "blur_radius": {"low": 0, "high": 8},
    "blur_sharpness": {"low": 0.0, "high": 100.0},
    "ao_resolution": list(AO_RESOLUTIONS),
    "deinterleaved": [False, True],
    "fast_math": [False, True],
}
DEFAULT_SPACE = {k: v for k, v in DEFAULT_SPACE.items() if k in KNOBS}
COSTS = ("time", "samples")
CLOCK_PROXY = "samples-proxy"
# Minimum timed frames, as in the sweeps: CUDA events need enough for a stable median.
MIN_REPEATS_CUDA = 20
MIN_REPEATS_CPU = 3
# Reads of the joint upsampling a half-resolution pixel pays (its 2x2 low-resolution neighbours).
UPSAMPLE_READS = 4
# Relative margin of the held-out comparison: candidates whose held-out errors differ by less are
# equally good there (their estimators' noise differs from view to view by about this much).
HOLDOUT_TOLERANCE = 0.05
# How far from the sides of the scene's bounding box (a fraction of its size) an orbit keeps an
# interior camera.
INTERIOR_MARGIN = 0.02


# ------------------------------------------------------------------------------------ space


@dataclass(frozen=True)
class Knob:
    """One knob of the space: ``choices`` (categorical), ``low``..``high`` (a range), or ``fixed``."""

    name: str
    choices: tuple | None = None
    low: float | None = None
    high: float | None = None
    log: bool = False
    fixed: object = None

    @property
    def is_fixed(self) -> bool:
        return self.choices is None and self.low is None

    def describe(self):
        if self.choices is not None:
            return list(self.choices)
        if self.low is not None:
            return {"low": self.low, "high": self.high, "log": self.log}
        return self.fixed


def _check_knob_value(name, value):
    """``value`` as HBAOParams takes it for knob ``name``; ValueError naming the knob otherwise."""
    # A layered estimator is checked with the layers it needs (suggest gives it 2 or more).
    other = {"layers": 2} if name == "estimator" and value in LAYERED_ESTIMATORS else {}
    HBAOParams(**{name: value}, **other)
    return value


def parse_space(space=None) -> dict[str, Knob]:
    """Check a search space and return ``{knob: Knob}``; None is :data:`DEFAULT_SPACE`.

    Each knob of :data:`KNOBS` maps to a list of values (one is picked), a table
    ``{low, high[, log]}`` (a range; integers for directions, steps, normal_rays and blur_radius)
    or a single value (fixed). Every value must be one :class:`HBAOParams` takes. Knobs left out
    keep each view's own value. An unknown knob, an empty space or one with nothing free is refused.
    """
    if space is None:
        space = DEFAULT_SPACE
    if not isinstance(space, dict):
        raise ValueError(f"space must be a table of knobs ({', '.join(KNOBS)}), got {type(space).__name__}")
    if not space:
        raise ValueError(f"space is empty: name at least one knob to search ({', '.join(KNOBS)})")
    unknown = [k for k in space if k not in KNOBS]
    if unknown:
        raise ValueError(f"space: unknown knob{'s' if len(unknown) > 1 else ''} {', '.join(map(repr, unknown))}; "
                         f"allowed: {', '.join(KNOBS)}")
    knobs = {}
    for name, spec in space.items():
        try:
            knobs[name] = _parse_knob(name, spec)
        except ValueError as exc:
            raise ValueError(f"space {name}: {exc}") from None
    if all(k.is_fixed or (k.choices is not None and len(k.choices) == 1) for k in knobs.values()):
        raise ValueError(f"space leaves no knob free: give one a list of values or a {{low, high}} range "
                         f"(knobs: {', '.join(knobs)})")
    layered = [e for e in _values_of(knobs.get("estimator")) if e in LAYERED_ESTIMATORS]
    if layered and "layers" in knobs and _layer_values(knobs["layers"]) is None:
        raise ValueError(f"space: estimator {layered[0]!r} reads depth layers, so layers must offer a value in "
                         f"[2, {MAX_LAYERS}], got {knobs['layers'].describe()!r}")
    return knobs


def _values_of(knob) -> tuple:
    """The categorical values a knob can take (none for a range or an absent knob)."""
    if knob is None:
        return ()
    if knob.choices is not None:
        return knob.choices
    return () if knob.low is not None else (knob.fixed,)


def _layer_values(knob: Knob):
    """``knob`` (of layers) restricted to the 2 or more layers a layered estimator needs, or None
    where it offers none."""
    if knob.choices is not None:
        kept = tuple(v for v in knob.choices if v >= 2)
        return Knob("layers", choices=kept) if kept else None
    if knob.low is not None:
        return Knob("layers", low=max(2, knob.low), high=knob.high, log=knob.log) if knob.high >= 2 else None
    return knob if knob.fixed >= 2 else None


def _parse_knob(name, spec) -> Knob:
    if isinstance(spec, (list, tuple)):
        if not spec:
            raise ValueError("the list of values is empty")
        values = tuple(_check_knob_value(name, v) for v in spec)
        if len(set(values)) != len(values):
            raise ValueError(f"the values repeat: {list(values)}")
        return Knob(name, choices=values)
    if isinstance(spec, dict):
        ranged = [k for k in KNOBS if k in _INT_KNOBS + _FLOAT_KNOBS + _MIXED_KNOBS]
        if name not in ranged:
            raise ValueError(f"takes a list of values, not a range (numeric ranges: {', '.join(ranged)})")
        extra = sorted(set(spec) - {"low", "high", "log"})
        if extra or "low" not in spec or "high" not in spec:
            raise ValueError(f"a range is {{low = ..., high = ...[, log = true]}}, got {spec!r}")
        low, high, log = spec["low"], spec["high"], spec.get("log", False)
        if not isinstance(log, bool):
            raise ValueError(f"log must be true or false, got {log!r}")
        for v in (low, high):
            if name in _INT_KNOBS and (isinstance(v, bool) or not isinstance(v, int)):
                raise ValueError(f"range bounds must be integers, got {v!r}")
            _check_knob_value(name, v)
        if name in _MIXED_KNOBS and type(low) is not type(high):
            raise ValueError(f"range bounds must both be pixel counts (integers) or both fractions (floats), "
                             f"got low={low!r}, high={high!r}")
        if low > high:
            raise ValueError(f"low must be <= high, got low={low!r}, high={high!r}")
        if log and low <= 0:
            raise ValueError(f"a log range needs low > 0, got low={low!r}")
        if name in _FLOAT_KNOBS:
            low, high = float(low), float(high)
        return Knob(name, low=low, high=high, log=log)
    return Knob(name, fixed=_check_knob_value(name, spec))


def _pick(trial, knobs: dict, name, default):
    knob = knobs.get(name)
    if knob is None:
        return default, False
    if knob.is_fixed:
        return knob.fixed, False
    if knob.choices is not None:
        if len(knob.choices) == 1:
            return knob.choices[0], False
        return trial.suggest_categorical(name, list(knob.choices)), True
    if name in _INT_KNOBS or (name in _MIXED_KNOBS and isinstance(knob.low, int)):
        return trial.suggest_int(name, int(knob.low), int(knob.high), log=knob.log), True
    return trial.suggest_float(name, float(knob.low), float(knob.high), log=knob.log), True


def _estimator_object(estimator: str, formulation: str):
    from .ao.estimators import BUILTIN, estimator_named

    return BUILTIN[formulation] if estimator == "hbao" else estimator_named(estimator)


def _traces_fallback(est) -> bool:
    """Whether the hybrid can trace fallback rays for ``est``: it marches screen slices whose
    finish averages them (:mod:`hbao_warp.ao.hybrid`)."""
    from .ao import hybrid

    return est.march == "screen" and est.name not in hybrid.NOT_SLICE_AVERAGING


def suggest(trial, knobs: dict, base: HBAOParams) -> dict:
    """The knob values of one trial, define-by-run: only the knobs the sampled configuration uses
    are asked of ``trial``; the others take their neutral values (HBAOParams' defaults) where a
    base value would not apply (fast math with "split", a guard band with a speed variant, depth
    layers that no estimator reads), else the base's. Returns ``{knob: value}`` for every knob of
    :data:`KNOBS`.

    What a configuration uses: the formulation with HBAO; the options its estimator lists
    (:attr:`hbao_warp.ao.Estimator.options`: normal rays for "split", the angle bias for HBAO and
    the layered horizon); depth layers, 2 or more, with an estimator that reads them
    (:data:`hbao_warp.params.LAYERED_ESTIMATORS`); half resolution with HBAO; deinterleaving (at
    full resolution) and fast math with "horizon"; with the exact kernels only (no speed variant)
    the guard band and the hybrid's fallback rays (for an estimator that marches screen slices),
    and with fallback rays which slices they trace; the thickness where the estimator lists it or
    the hybrid flags slices by it ("auto"); the blur's sharpness with the blur on.
    """
    neutral = HBAOParams()
    values = {}

    def pick(name, default=None, knob_of=None):
        table = knobs if knob_of is None else {**knobs, name: knob_of}
        values[name] = _pick(trial, table, name, getattr(base, name) if default is None else default)[0]
        return values[name]

    estimator = pick("estimator")
    pick("directions")
    pick("steps")
    if estimator == "hbao":
        formulation = pick("formulation")
    else:
        # The baselines have no formulation; keep one that HBAOParams takes with any variant value.
        formulation = values["formulation"] = base.formulation if base.formulation == "horizon" else neutral.formulation
    est = _estimator_object(estimator, formulation)
    for name in _OPTION_KNOBS:
        values[name] = pick(name) if name in est.options else getattr(base, name)
    if est.reads == "layers":
        knob = knobs.get("layers")
        values["layers"] = pick("layers", max(2, base.layers), None if knob is None else _layer_values(knob))
    else:
        values["layers"] = neutral.layers
    if estimator == "hbao":
        resolution = pick("ao_resolution")
        horizon = formulation == "horizon"
        values["deinterleaved"] = pick("deinterleaved") if horizon and resolution == "full" else False
        values["fast_math"] = pick("fast_math") if horizon else False
    else:
        # The speed variants are HBAO's.
        values.update(ao_resolution=neutral.ao_resolution, deinterleaved=False, fast_math=False)
    exact = not (values["fast_math"] or values["deinterleaved"] or values["ao_resolution"] != "full")
    values["guard_band"] = pick("guard_band") if exact else neutral.guard_band
    flags_depth_steps = False
    if "fallback_rays" in KNOBS:
        rays = pick("fallback_rays") if exact and _traces_fallback(est) else neutral.fallback_rays
        values["fallback_rays"] = rays
        values["fallback_slices"] = pick("fallback_slices") if rays > 0 else base.fallback_slices
        # "auto" flags a slice where its depth steps by more than the thickness.
        flags_depth_steps = rays > 0 and values["fallback_slices"] == "auto"
    values["thickness"] = pick("thickness") if "thickness" in est.options or flags_depth_steps else base.thickness
    blur = pick("blur_radius")
    values["blur_sharpness"] = pick("blur_sharpness") if blur > 0 else base.blur_sharpness
    return {k: values[k] for k in KNOBS}


def samples_per_pixel(params: HBAOParams) -> float:
    """The cost proxy: depth-buffer reads a pixel of the AO pass and the blur, at most.

    HBAO "horizon" reads ``directions * steps``; "split" also marches ``normal_rays`` rays of up to
    ``steps`` samples a direction; GTAO and the bitmask read both sides of each slice; S-O reads
    ``directions * steps`` spheres; the layered estimators read every layer of each texel. Half
    resolution does a quarter of that, plus the upsampling's reads; the blur reads
    ``2 * (2 * blur_radius + 1)`` texels (two separable passes). The guard band adds no read a
    pixel (it costs the rasteriser), and the proxy counts no rasterisation. The hybrid's fallback
    rays count as though every slice were flagged, each ray as the march of ``steps`` reads it
    replaces: a bound for ranking, not a measure of a ray's cost.
    """
    d, s = params.directions, params.steps
    est = _estimator_object(params.estimator, params.formulation)
    if params.estimator == "hbao" and params.formulation == "split":
        ao = d * s * (1 + params.normal_rays)
    else:
        ao = est.sides * d * s * (params.layers if est.reads == "layers" else 1)
    rays = getattr(params, "fallback_rays", 0)
    if rays:
        # At most every slice flagged; a traced ray counts as the march it replaces (steps reads).
        ao += d * est.sides * rays * s
    if params.ao_resolution == "half":
        ao = ao / 4.0 + UPSAMPLE_READS
    blur = 2 * (2 * params.blur_radius + 1) if params.blur_radius > 0 else 0
    return float(ao + blur)


# ------------------------------------------------------------------------------------ views


@dataclass(frozen=True)
class TuneView:
    """A view of the study: a sweep scene (name, geometry, camera, base parameters) and the
    ``[scene]`` table that names its geometry in a TOML (None where nothing names it)."""

    scene: SweepScene
    scene_table: dict | None = None

    @property
    def name(self) -> str:
        return self.scene.name


def _scene_table_of(entry, base_dir) -> dict | None:
    from .config import load_config, resolve_mesh_path
    from .scene import BUILTIN_SCENES, builtin_scene

    if isinstance(entry, (str, Path)):
        path = Path(entry)
        path = path if path.is_absolute() else Path(base_dir) / path
        table, base = load_config(path)["scene"], path.parent
    elif isinstance(entry, dict):
        from .config import validate_config

        table, base = validate_config(entry)["scene"], Path(base_dir)
    else:
        scene = entry.scene if isinstance(entry, SweepScene) else entry[1]
        name = getattr(scene, "name", None)
        if name in BUILTIN_SCENES and np.array_equal(scene.vertices, builtin_scene(name).vertices):
            return {"builtin": name}
        return None
    if "mesh" in table:
        text = table["mesh"]
        # A path through the data folder stays portable; any other is made absolute.
        keep = text.startswith("$") or text.startswith("~") or Path(text).is_absolute()
        return {"mesh": text if keep else str(resolve_mesh_path(text, base).resolve())}
    return {"builtin": table["builtin"]}


def resolve_views(views, base_dir=".", what="views") -> list[TuneView]:
    """:class:`TuneView`\\ s of ``views``: TuneViews, or anything :func:`hbao_warp.sweep.resolve_scenes` takes."""
    single = isinstance(views, (str, Path, dict, SweepScene, TuneView)) or (
        isinstance(views, tuple) and len(views) in (3, 4) and isinstance(views[0], str))
    entries = [views] if single else list(views) if isinstance(views, (list, tuple)) else None
    if entries is None:
        raise ValueError(f"{what} must be a scene TOML path, a scene description, a (name, scene, camera[, params]) "
                         f"tuple or a list of them; got {type(views).__name__}")
    if not entries:
        raise ValueError(f"{what} must name at least one view")
    tables = {i: e.scene_table for i, e in enumerate(entries) if isinstance(e, TuneView)}
    entries = [e.scene if isinstance(e, TuneView) else e for e in entries]
    try:
        scenes = resolve_scenes(entries, base_dir)
    except ValueError as exc:
        raise ValueError(f"{what}: {exc}") from None
    # The radius in world units, as a sweep resolves it: every configuration of a view, and its
    # reference, then share one radius.
    scenes = [replace(s, params=s.params.replace(radius=s.params.resolve_radius(s.scene.width))) for s in scenes]
    return [TuneView(s, tables[i] if i in tables else _scene_table_of(e, base_dir))
            for i, (s, e) in enumerate(zip(scenes, entries))]


def orbit_views(views: list[TuneView], count: int, degrees: float) -> list[TuneView]:
    """``count`` other cameras of each view from :func:`hbao_warp.scene.camera_orbit` (turned by
    ``degrees``, ``2 * degrees``, ... about the camera's up axis), named ``<view>@orbit<k>``.

    A view from inside the scene's bounding box (an interior, such as the room) stays inside: an
    orbit that would take the eye through a wall brings it towards the target until it is back
    within the box (:data:`INTERIOR_MARGIN` of its size from the sides), where it would otherwise
    see the back of that wall, which scores every configuration perfect."""
    from .scene import camera_looking_at, camera_orbit

    out = []
    for v in views:
        s = v.scene
        lo, hi = (np.asarray(a, dtype=np.float64) for a in (s.scene.vertices.min(axis=0), s.scene.vertices.max(axis=0)))
        margin = INTERIOR_MARGIN * (hi - lo)
        inside = lambda p: bool(np.all(p > lo + margin) and np.all(p < hi - margin))  # noqa: E731
        interior = inside(np.asarray(s.camera.eye, dtype=np.float64))
        cameras = camera_orbit(s.scene, s.camera, frames=count + 1, degrees=-degrees, dolly=0.0)[:-1]
        for k, cam in enumerate(reversed(cameras), start=1):
            eye, target = np.asarray(cam.eye, dtype=np.float64), np.asarray(cam.target, dtype=np.float64)
            if interior and not inside(eye):
                # The largest fraction of the way from the target to the eye that stays inside.
                d = eye - target
                with np.errstate(divide="ignore", invalid="ignore"):
                    bounds = np.where(d > 0, (hi - margin - target) / d, np.where(d < 0, (lo + margin - target) / d, np.inf))
                eye = target + d * max(0.0, float(np.min(bounds)))
                cam = camera_looking_at(s.scene, tuple(eye), tuple(target), cam.width, cam.height, cam.fov_y, cam.up)
            out.append(TuneView(SweepScene(f"{s.name}@orbit{k}", s.scene, cam, s.params), v.scene_table))
    return out


# ------------------------------------------------------------------------------- evaluation


def corrected_rmse(ao, ref: "reference.ReferenceResult", mask) -> float:
    """The RMSE of ``ao`` against ``ref`` over ``mask`` with the reference's noise taken out:
    ``sqrt(max(0, MSE - mean(stderr^2)))``, the ``rmse_corrected`` of :func:`hbao_warp.metrics.compare`
    without its image metrics (SSIM and FLIP), which a study does not rank by."""
    d = (np.asarray(ao, dtype=np.float64) - np.asarray(ref.visibility, dtype=np.float64))[mask]
    s = np.asarray(ref.stderr, dtype=np.float64)[mask]
    return math.sqrt(max(0.0, float(np.mean(d * d)) - float(np.mean(s * s))))


@dataclass
class Evaluator:
    """Scores configurations on views on one device, with each view's references kept."""

    device: object = None
    cost: str = "time"
    repeats: int | None = None
    warmup: int = 3
    reference_samples: int = 256
    reference_stderr: float | None = None
    reference_seed: int = 0
    reference_cache: Path | None = None
    _references: dict = field(default_factory=dict)
    _evaluations: dict = field(default_factory=dict)
    _plain_raster_ms: dict = field(default_factory=dict)

    def __post_init__(self):
        self.device = resolve_device(self.device)
        least = MIN_REPEATS_CUDA if self.device.is_cuda else MIN_REPEATS_CPU
        if self.repeats is None:
            self.repeats = least
        if isinstance(self.repeats, bool) or not isinstance(self.repeats, int) or self.repeats < least:
            raise ValueError(f"repeats (on {'CUDA' if self.device.is_cuda else 'the CPU'}) must be an integer >= {least}, "
                             f"got {self.repeats!r}")
        if isinstance(self.warmup, bool) or not isinstance(self.warmup, int) or self.warmup < 0:
            raise ValueError(f"warmup must be an integer >= 0, got {self.warmup!r}")
        if isinstance(self.reference_samples, bool) or not isinstance(self.reference_samples, int) \
                or self.reference_samples < 1:
            raise ValueError(f"reference_samples must be an integer >= 1, got {self.reference_samples!r}")

    @property
    def clock(self) -> str:
        if self.cost == "samples":
            return CLOCK_PROXY
        return "cuda-events" if self.device.is_cuda else "cpu-wall"

    def reference_for(self, view: TuneView, params: HBAOParams, radius: float, gbuffer):
        settings = reference_settings(params.estimator, params, params.sector_weighting)
        key = (view.name, view.scene.camera, float(radius), settings["weighting"], settings["attenuation"])
        if key not in self._references:
            kw = dict(weighting=settings["weighting"], attenuation=settings["attenuation"],
                      samples=self.reference_samples, target_stderr=self.reference_stderr, seed=self.reference_seed,
                      gbuffer=gbuffer, device=self.device)
            s = view.scene
            if self.reference_cache is not None:
                self._references[key] = reference.reference_ao_cached(s.scene, s.camera, radius, self.reference_cache, **kw)
            else:
                self._references[key] = reference.reference_ao(s.scene, s.camera, radius, **kw)
        return self._references[key]

    @property
    def settings(self) -> dict:
        """What scores a configuration, as keywords of this class (and of :func:`tune`)."""
        return dict(cost=self.cost, repeats=self.repeats, warmup=self.warmup, reference_samples=self.reference_samples,
                    reference_stderr=self.reference_stderr, reference_seed=self.reference_seed,
                    reference_cache=self.reference_cache)

    def evaluate(self, view: TuneView, params: HBAOParams) -> dict:
        """``{"view", "error", "cost", "clock", "device"}`` of ``params`` on ``view``: the corrected
        RMSE of the blurred image, and the cost: the samples-a-pixel proxy, or the AO + blur time
        (ms) plus what the scene knowledge adds to the rasteriser (its time beyond that of the one
        depth layer without guard band). A configuration scored before on the view is not measured
        again: its error is deterministic and its time was measured."""
        key = (view.name, view.scene.camera, params)
        if key not in self._evaluations:
            self._evaluations[key] = self._measure(view, params)
        return dict(self._evaluations[key])

    def _plain_raster(self, view: TuneView) -> float:
        from ._device import time_gpu
        from .raster import Rasterizer

        key = (view.name, view.scene.camera)
        if key not in self._plain_raster_ms:
            r = Rasterizer(view.scene.scene, view.scene.camera, device=self.device)
            self._plain_raster_ms[key] = time_gpu(r.run, self.device, warmup=self.warmup,
                                                  repeats=self.repeats)["median_ms"]
        return self._plain_raster_ms[key]

    def _time(self, view: TuneView, params: HBAOParams) -> float:
        """The stages of :func:`hbao_warp.pipeline.time_frame` that the cost counts, timed alone:
        the AO pass, the blur where it is on, and the rasteriser where scene knowledge changes it."""
        from ._device import time_gpu

        frame = pipeline.Frame(view.scene.scene, view.scene.camera, params, device=self.device)
        stages = [frame.stage_ao] + ([frame.stage_blur] if params.blur_radius > 0 else [])
        cost = sum(time_gpu(fn, self.device, warmup=self.warmup, repeats=self.repeats)["median_ms"] for fn in stages)
        if params.raster_options() != HBAOParams().raster_options():
            raster = time_gpu(frame.stage_raster, self.device, warmup=self.warmup, repeats=self.repeats)["median_ms"]
            cost += max(0.0, raster - self._plain_raster(view))
        return float(cost)

    def _measure(self, view: TuneView, params: HBAOParams) -> dict:
        s = view.scene
        result = pipeline.render(s.scene, s.camera, params, device=self.device)
        ref = self.reference_for(view, params, result.radius, result.gbuffer)
        mask = result.mask & np.asarray(ref.mask, dtype=bool)
        if not mask.any():
            raise ValueError(f"view {view.name!r} covers no pixels: nothing to score")
        error = corrected_rmse(result.ao, ref, mask)
        if self.cost == "samples":
            cost = samples_per_pixel(params)
        else:
            cost = self._time(view, params)
        return {"view": view.name, "error": error, "cost": cost, "clock": self.clock, "device": str(self.device)}

    def evaluate_all(self, views: list[TuneView], values: dict) -> list[dict]:
        """:meth:`evaluate` of the knob ``values`` applied to each view's own parameters."""
        return [self.evaluate(v, params_for(v, values)) for v in views]


def params_for(view: TuneView, values: dict) -> HBAOParams:
    """The view's parameters with the knob ``values`` of a configuration."""
    return view.scene.params.replace(**values)


def _mean(rows, key) -> float:
    return float(np.mean([r[key] for r in rows]))


# ---------------------------------------------------------------------------------- storage


def _optuna():
    try:
        import optuna
    except ImportError:
        raise ImportError(f"tune needs Optuna: {TUNE_EXTRA}") from None
    optuna.logging.set_verbosity(optuna.logging.WARNING)
    return optuna


def _is_url(storage) -> bool:
    return isinstance(storage, str) and "://" in storage


def open_storage(storage):
    """Optuna storage for ``storage``: None (in memory), a journal file path, or a database URL
    (``sqlite:///...``, ``postgresql://...``); ValueError naming it if it cannot be opened."""
    optuna = _optuna()
    if storage is None:
        return None
    if not isinstance(storage, (str, Path)) or not str(storage):
        raise ValueError(f"storage must be a journal file path or a database URL, got {storage!r}")
    try:
        if _is_url(storage):
            return optuna.storages.RDBStorage(str(storage))
        path = Path(storage).expanduser()
        if path.is_dir():
            raise ValueError("it is a folder; give a journal file")
        path.parent.mkdir(parents=True, exist_ok=True)
        from optuna.storages.journal import JournalFileBackend

        return optuna.storages.JournalStorage(JournalFileBackend(str(path)))
    except Exception as exc:  # each backend raises its own types
        first = next((line for line in str(exc).splitlines() if line.strip()), type(exc).__name__)
        raise ValueError(f"storage {str(storage)!r} cannot be opened: {first}") from None


class _AskLock:
    """An exclusive lock beside a journal file while a worker counts trials and asks for one (a
    no-op for databases and memory). Released by the kernel if its holder dies."""

    def __init__(self, storage):
        self.path = None if storage is None or _is_url(storage) else Path(storage).expanduser().with_name(
            Path(storage).name + ".ask.lock")  # not Optuna's own "<journal>.lock"
        self._fd = None

    def __enter__(self):
        if self.path is not None:
            import fcntl

            self._fd = os.open(self.path, os.O_CREAT | os.O_RDWR, 0o644)
            fcntl.flock(self._fd, fcntl.LOCK_EX)
        return self

    def __exit__(self, *exc):
        if self._fd is not None:
            import fcntl

            fcntl.flock(self._fd, fcntl.LOCK_UN)
            os.close(self._fd)
            self._fd = None


def evaluation_log_path(storage) -> Path | None:
    """Where the evaluations of a journal-file study are appended, one JSON line each."""
    if storage is None or _is_url(storage):
        return None
    p = Path(storage).expanduser()
    return p.with_name(p.name + ".evaluations.jsonl")


def repair_cut_line(path: Path | None) -> bool:
    """Drop a last line that a killed writer left without its newline (``path`` a journal or the
    evaluation log); True where one was dropped. Left in place, the next record appended would be
    glued to it and lost with it. Called by :func:`tune` before any worker starts, so that no other
    process of the study is writing."""
    if path is None or not Path(path).is_file():
        return False
    with open(path, "rb+") as f:
        f.seek(0, os.SEEK_END)
        size = f.tell()
        if size == 0:
            return False
        f.seek(size - 1)
        if f.read(1) == b"\n":
            return False
        # The last newline: read back in blocks from the end (a cut line is short).
        end, block = size, 1 << 16
        while end > 0:
            start = max(0, end - block)
            f.seek(start)
            chunk = f.read(end - start)
            k = chunk.rfind(b"\n")
            if k >= 0:
                f.truncate(start + k + 1)
                return True
            end = start
        f.truncate(0)
        return True


def _repair_study_files(journal: Path) -> None:
    """:func:`repair_cut_line` on the journal and its evaluation log, holding the journal's own
    lock, so that a worker of the study still writing elsewhere (a shared disk) is not cut."""
    from optuna.storages.journal import JournalFileBackend

    try:
        from optuna.storages.journal._file import get_lock_file

        lock = get_lock_file(JournalFileBackend(str(journal))._lock)
    except (ImportError, AttributeError):  # another Optuna's internals: repair without the lock
        lock = contextlib.nullcontext()
    with lock:
        for path in (journal, evaluation_log_path(journal)):
            repair_cut_line(path)


def _backfill_log(study, log: Path | None) -> int:
    """Append to the evaluation log the finished trials it lacks (a run killed between a trial's
    tell and its log line); returns how many."""
    if log is None:
        return 0
    logged = set()
    if log.is_file():
        for line in log.read_text().splitlines():
            try:
                logged.add(json.loads(line)["trial"])
            except (ValueError, KeyError, TypeError):
                continue
    added = 0
    for t in study.get_trials(deepcopy=False):
        if t.state.name == "COMPLETE" and t.number not in logged:
            _append_line(log, {"trial": t.number, "values": list(t.values), "pid": t.user_attrs.get("pid"),
                               "host": t.user_attrs.get("host"), "device": t.user_attrs.get("device"),
                               "recovered": True})
            added += 1
    return added


def _append_line(path: Path | None, record: dict) -> None:
    if path is None:
        return
    line = (json.dumps(record, sort_keys=True) + "\n").encode()
    fd = os.open(path, os.O_CREAT | os.O_WRONLY | os.O_APPEND, 0o644)
    try:
        os.write(fd, line)  # one write of a whole line: concurrent appends do not interleave
        os.fsync(fd)
    finally:
        os.close(fd)


def _alive(pid) -> bool:
    try:
        os.kill(int(pid), 0)
    except ProcessLookupError:
        return False
    except (PermissionError, TypeError, ValueError):
        return True
    return True


def _counts(trial) -> bool:
    """Whether a trial counts towards ``trials``: finished, running, or failed by its own error
    (a trial failed because its worker died is retried instead)."""
    state = trial.state.name
    return state in ("COMPLETE", "RUNNING") or (state == "FAIL" and "error" in trial.user_attrs)


def _fail_stale(study, locked: bool) -> int:
    """Mark failed the running trials whose process died on this host (queueing their
    configuration again); returns how many. Under the ask lock a running trial without a pid is
    also stale: the pid is written before the lock is released. So is one of this very process,
    which has no trial in flight when it calls this: its result was lost (a journal line cut
    short by a killed writer can swallow the next one)."""
    host, me = socket.gethostname(), os.getpid()
    stale = 0
    for t in study.get_trials(deepcopy=False):
        if t.state.name != "RUNNING":
            continue
        pid, owner = t.user_attrs.get("pid"), t.user_attrs.get("host")
        dead = (pid is None and locked) or (owner == host and pid is not None and (pid == me or not _alive(pid)))
        if dead:
            study.tell(t.number, state=_optuna().trial.TrialState.FAIL)
            if t.params:
                study.enqueue_trial(dict(t.params))
            stale += 1
    return stale


def _fingerprint(views, knobs, cost, evaluator_settings) -> str:
    spec = {
        "views": [[v.name, repr(v.scene.camera), repr(v.scene.params), int(v.scene.scene.num_triangles)] for v in views],
        "space": {k: knobs[k].describe() for k in sorted(knobs)},
        "cost": cost,
        "reference": evaluator_settings,
    }
    return json.dumps(spec, sort_keys=True, default=str)


def _sampler(seed):
    optuna = _optuna()
    return optuna.samplers.TPESampler(seed=seed, multivariate=True, n_startup_trials=8)


@dataclass
class _WorkerSpec:
    """What a worker process needs (picklable): the study, the views, the space and the settings."""

    study_name: str
    storage: object
    views: list
    knobs: dict
    trials: int
    seed: int
    evaluator: dict
    deadline: float | None = None  # time.time() after which no worker starts a trial


def _run_worker(spec: _WorkerSpec, index: int, device, progress: bool = False) -> int:
    """Take and evaluate trials until ``spec.trials`` count; returns how many this worker evaluated."""
    optuna = _optuna()
    storage = open_storage(spec.storage)
    study = optuna.load_study(study_name=spec.study_name, storage=storage, sampler=_sampler(spec.seed + index))
    return _work(study, spec, index, Evaluator(device=device, **spec.evaluator), progress)


def _worker_main(spec: _WorkerSpec, index: int, device) -> None:
    from ._device import init_warp

    init_warp()
    _run_worker(spec, index, device)


def _work(study, spec: _WorkerSpec, index: int, evaluator: Evaluator, progress: bool) -> int:
    from tqdm.auto import tqdm

    optuna = _optuna()
    complete = optuna.trial.TrialState.COMPLETE
    log = evaluation_log_path(spec.storage)
    locked = spec.storage is not None and not _is_url(spec.storage)
    host, pid = socket.gethostname(), os.getpid()
    done = 0
    finished = sum(1 for t in study.get_trials(deepcopy=False) if t.state == complete)
    with tqdm(total=spec.trials, initial=min(finished, spec.trials), disable=not progress, desc="tune", unit="trial",
              file=sys.stderr) as bar:
        while True:
            with _AskLock(spec.storage if locked else None):
                _fail_stale(study, locked)
                if sum(1 for t in study.get_trials(deepcopy=False) if _counts(t)) >= spec.trials:
                    break
                if spec.deadline is not None and time.time() >= spec.deadline and \
                        any(t.state == complete for t in study.get_trials(deepcopy=False)):
                    break
                trial = study.ask()
                trial.set_user_attr("pid", pid)
                trial.set_user_attr("host", host)
                trial.set_user_attr("device", str(evaluator.device))
                trial.set_user_attr("worker", index)
            base = spec.views[0].scene.params
            values = suggest(trial, spec.knobs, base)
            same = next((t for t in study.get_trials(deepcopy=False, states=(complete,))
                         if t.params == trial.params and "views" in t.user_attrs), None)
            record = {"trial": trial.number, "pid": pid, "host": host, "device": str(evaluator.device)}
            try:
                if same is not None:
                    # The same configuration again (a sampler repeats itself in a small space): its
                    # error is deterministic and its cost was measured already.
                    rows, objective = same.user_attrs["views"], list(same.values)
                    trial.set_user_attr("same_as", same.number)
                    record["same_as"] = same.number
                else:
                    rows = evaluator.evaluate_all(spec.views, values)
                    objective = [_mean(rows, "cost"), _mean(rows, "error")]
                trial.set_user_attr("views", rows)
                trial.set_user_attr("knobs", values)
                trial.set_user_attr("clock", evaluator.clock)
                study.tell(trial, objective)
            except Exception as exc:  # recorded, not fatal: one configuration must not stop a study
                trial.set_user_attr("error", f"{type(exc).__name__}: {exc}".replace("\n", " "))
                study.tell(trial, state=optuna.trial.TrialState.FAIL)
                record["error"] = trial.number
                objective = None
            record["values"] = objective
            _append_line(log, record)
            done += 1
            bar.update(1)
    return done


def _worker_devices(device, workers: int, cost: str) -> list[str]:
    import warp as wp

    dev = resolve_device(device)
    if workers == 1:
        return [dev.alias]
    if dev.is_cuda:
        count = wp.get_cuda_device_count()
        if cost == "time" and workers > count:
            raise ValueError(f"workers={workers} would time two workers on one GPU ({count} here), which corrupts "
                             f"the times; give workers <= {count}, or cost='samples'")
        return [f"cuda:{i % count}" for i in range(workers)]
    if cost == "time":
        raise ValueError(f"workers={workers} would time {workers} workers on one CPU, which corrupts the times; "
                         "give workers=1, a CUDA device, or cost='samples'")
    return ["cpu"] * workers


# ------------------------------------------------------------------------------------- tune


@dataclass
class TuneResult:
    """What :func:`tune` found.

    ``trials``: one row per finished trial (``number``, ``cost``, ``error``, the knob values,
    ``views`` with each training view's cost and error, ``pareto`` and ``chosen`` flags).
    ``pareto``: the rows no other beats on both cost and error. ``chosen``: the row the goal picks,
    or None with ``message`` saying why (the fastest, or most accurate, configuration and its
    value). ``chosen_params``: its HBAOParams on the first view, radius resolved. ``default``: each
    view's own parameters, on the training views. ``holdout``: per held-out view and candidate
    (``chosen``, ``default``, ``trial N``) the cost and error; ``generalises`` and ``note`` say
    whether the chosen one still wins there. ``clock`` labels the costs; ``paths`` the files written.
    """

    goal: dict
    cost: str
    clock: str
    trials: list
    pareto: list
    chosen: dict | None
    chosen_params: HBAOParams | None
    default: dict
    holdout: list
    generalises: bool | None
    note: str
    message: str | None
    paths: dict = field(default_factory=dict)


def _goal(budget_ms, target_rmse, budget_samples, cost) -> tuple[str, float]:
    given = {k: v for k, v in (("budget_ms", budget_ms), ("target_rmse", target_rmse),
                               ("budget_samples", budget_samples)) if v is not None}
    if len(given) != 1:
        which = "neither" if not given else " and ".join(given)
        raise ValueError(f"give exactly one goal, budget_ms (a time budget), target_rmse (an error target) or "
                         f"budget_samples (a budget of the samples proxy); got {which}")
    (name, value), = given.items()
    if isinstance(value, bool) or not isinstance(value, (int, float)) or not (math.isfinite(value) and value > 0):
        raise ValueError(f"{name} must be a finite number > 0, got {value!r}")
    if name == "budget_ms" and cost != "time":
        raise ValueError("budget_ms is a time budget: it needs cost='time' (budget_samples goes with cost='samples')")
    if name == "budget_samples" and cost != "samples":
        raise ValueError("budget_samples is a budget of the samples proxy: it needs cost='samples'")
    return name, float(value)


def _choose(rows, goal) -> tuple[dict | None, str | None]:
    name, value = goal
    if not rows:
        return None, "no trial finished: nothing to choose from"
    if name == "target_rmse":
        meeting = [r for r in rows if r["error"] <= value]
        if not meeting:
            best = min(rows, key=lambda r: (r["error"], r["cost"]))
            return None, (f"no configuration reaches target_rmse={value:g}: the most accurate, trial {best['number']} "
                          f"({best['label']}), has error {best['error']:.4g}")
        return min(meeting, key=lambda r: (r["cost"], r["error"], r["number"])), None
    meeting = [r for r in rows if r["cost"] <= value]
    if not meeting:
        fastest = min(rows, key=lambda r: (r["cost"], r["error"]))
        unit = "ms" if name == "budget_ms" else "samples a pixel"
        return None, (f"no configuration meets {name}={value:g}: the fastest, trial {fastest['number']} "
                      f"({fastest['label']}), costs {fastest['cost']:.4g} {unit} ({fastest['clock']})")
    return min(meeting, key=lambda r: (r["error"], r["cost"], r["number"])), None


def _label(values: dict) -> str:
    row = {k: values.get(k) for k in ("estimator", "formulation", "directions", "steps")}
    row["blur"] = values.get("blur_radius", 0) > 0
    neutral = HBAOParams()
    variants = [f"{k}={values[k]!r}" for k in ("ao_resolution", "deinterleaved", "fast_math")
                if k in values and values[k] != getattr(neutral, k)]
    extra = "" if values.get("estimator") != "hbao" else f" bias {values.get('angle_bias', 0):.3g}"
    if values.get("estimator") == "hbao" and values.get("formulation") == "split":
        extra += f" nr{values.get('normal_rays')}"
    if values.get("estimator") == "bitmask" and values.get("thickness") is not None:
        extra += f" thick {values['thickness']:.3g}"
    # The scene knowledge a configuration asks of the rasteriser (and the hybrid's rays).
    knowledge = [f"{k}={values[k]!r}" for k in ("layers", "guard_band", "fallback_rays")
                 if values.get(k) not in (None, getattr(neutral, k, None))]
    return config_label(row) + extra + (f" r{values['blur_radius']}" if row["blur"] else "") + \
        (" " + " ".join(variants + knowledge) if variants or knowledge else "")


def _trial_rows(study) -> list[dict]:
    rows = []
    for t in study.get_trials(deepcopy=False):
        if t.state.name != "COMPLETE" or "knobs" not in t.user_attrs:
            continue
        values = dict(t.user_attrs["knobs"])
        rows.append({"number": t.number, "cost": float(t.values[0]), "error": float(t.values[1]),
                     "clock": t.user_attrs.get("clock", ""), "device": t.user_attrs.get("device", ""),
                     "label": _label(values), "knobs": values, "views": t.user_attrs.get("views", []),
                     "same_as": t.user_attrs.get("same_as"),
                     # Fields the Pareto plot and sweep labels read.
                     "estimator": values["estimator"], "formulation": values["formulation"],
                     "directions": values["directions"], "steps": values["steps"],
                     "blur": values["blur_radius"] > 0})
    return rows


def tune(
    views,
    budget_ms: float | None = None,
    target_rmse: float | None = None,
    *,
    budget_samples: float | None = None,
    space: dict | None = None,
    trials: int = 50,
    device=None,
    storage=None,
    workers: int = 1,
    study_name: str = "hbao-warp-tune",
    cost: str = "time",
    holdout=None,
    holdout_orbit: int = 0,
    orbit_degrees: float = 15.0,
    repeats: int | None = None,
    warmup: int = 3,
    reference_samples: int = 256,
    reference_stderr: float | None = None,
    reference_seed: int = 0,
    reference_cache=None,
    seed: int = 0,
    out=None,
    progress: bool = True,
    base_dir=".",
    time_limit_s: float | None = None,
    holdout_rivals: int | None = None,
    evaluator: Evaluator | None = None,
) -> TuneResult:
    """Search the knobs of ``space`` for the configuration that meets one goal on ``views``.

    Parameters
    ----------
    views:
        The training views: scene TOML paths, scene description dicts, ``(name, scene, camera[,
        params])`` tuples (see :func:`hbao_warp.sweep.resolve_scenes`); each view's parameters are
        the base the knobs change, and its default configuration.
    budget_ms, target_rmse, budget_samples:
        Exactly one goal. ``budget_ms``: the most accurate configuration whose AO + blur time,
        averaged over the views, is within it (``cost="time"``). ``target_rmse``: the cheapest
        whose mean error is within it. ``budget_samples``: a budget of the proxy (``cost="samples"``).
    space:
        ``{knob: values}`` (see :func:`parse_space`); None searches :data:`DEFAULT_SPACE`.
    trials:
        Trials of the study in all, counting those already in ``storage`` (a rerun resumes).
    device:
        Warp device of a single worker and of the held-out scoring (default: Warp's default).
    storage:
        None (in memory), a journal file path, or a database URL; the study persists there.
    workers:
        Worker processes, each on its own device (``cuda:i`` in turn, or the CPU); needs a storage.
    study_name:
        The study in ``storage``; one holding other views, space or cost is refused.
    cost:
        ``"time"`` (CUDA events on CUDA, wall clock on the CPU) or ``"samples"`` (the proxy).
    holdout, holdout_orbit, orbit_degrees:
        Held-out views: other scenes (as ``views``), and ``holdout_orbit`` other cameras of each
        training view, ``orbit_degrees`` apart about its up axis.
    repeats, warmup:
        Timed and untimed frames per view (``repeats`` >= 20 on CUDA, >= 3 on the CPU).
    reference_samples, reference_stderr, reference_seed, reference_cache:
        Rays a pixel of each reference (at most), its early-stop standard error, its seed, and the
        folder keeping it (None: in memory only).
    seed:
        Seed of Optuna's sampler (worker ``i`` uses ``seed + i``).
    out:
        Folder for ``tune.json`` (everything), ``trials.csv``, ``holdout.csv``, ``pareto.png`` and
        ``tuned.toml`` (the chosen configuration on the first view, which ``hbao-warp render
        --config`` and ``hbao-warp sweep`` accept); None writes nothing.
    progress:
        A tqdm bar of finished trials on stderr.
    time_limit_s:
        Start no trial after this many seconds of this call (once one trial is finished): a study
        sized to a time rather than a count. A rerun on the same storage goes on from there.
    holdout_rivals:
        How many other Pareto configurations that meet the goal (the most accurate ones) are scored
        on the held-out views beside the chosen one and the default; None scores all of them.
    evaluator:
        An :class:`Evaluator` to score with, so that several calls (several goals of one study)
        share its references and evaluations; its settings then replace ``cost``, ``repeats``,
        ``warmup`` and the ``reference_*`` arguments, and its device ``device``.
    """
    optuna = _optuna()
    if evaluator is not None:
        if not isinstance(evaluator, Evaluator):
            raise ValueError(f"evaluator must be an Evaluator or None, got {type(evaluator).__name__}")
        settings = evaluator.settings
        cost, repeats, warmup = settings["cost"], settings["repeats"], settings["warmup"]
        reference_samples, reference_stderr = settings["reference_samples"], settings["reference_stderr"]
        reference_seed, reference_cache, device = settings["reference_seed"], settings["reference_cache"], evaluator.device
    if cost not in COSTS:
        raise ValueError(f"cost must be one of {', '.join(map(repr, COSTS))}; got {cost!r}")
    goal = _goal(budget_ms, target_rmse, budget_samples, cost)
    for name, value, lo in (("trials", trials, 1), ("workers", workers, 1), ("holdout_orbit", holdout_orbit, 0),
                            ("seed", seed, 0)):
        if isinstance(value, bool) or not isinstance(value, int) or value < lo:
            raise ValueError(f"{name} must be an integer >= {lo}, got {value!r}")
    if isinstance(orbit_degrees, bool) or not isinstance(orbit_degrees, (int, float)) or not (
            math.isfinite(orbit_degrees) and orbit_degrees != 0):
        raise ValueError(f"orbit_degrees must be a finite non-zero number, got {orbit_degrees!r}")
    if not isinstance(study_name, str) or not study_name:
        raise ValueError(f"study_name must be a non-empty string, got {study_name!r}")
    if time_limit_s is not None and (isinstance(time_limit_s, bool) or not isinstance(time_limit_s, (int, float))
                                     or not (math.isfinite(time_limit_s) and time_limit_s > 0)):
        raise ValueError(f"time_limit_s must be a positive number of seconds or None, got {time_limit_s!r}")
    if holdout_rivals is not None and (isinstance(holdout_rivals, bool) or not isinstance(holdout_rivals, int)
                                       or holdout_rivals < 0):
        raise ValueError(f"holdout_rivals must be an integer >= 0 or None, got {holdout_rivals!r}")
    knobs = parse_space(space)
    train = resolve_views(views, base_dir)
    held = (resolve_views(holdout, base_dir, "holdout") if holdout is not None else []) + \
        (orbit_views(train, holdout_orbit, orbit_degrees) if holdout_orbit else [])
    names = [v.name for v in train + held]
    repeated = sorted({n for n in names if names.count(n) > 1})
    if repeated:
        raise ValueError(f"views and holdout must have unique names; repeated: {', '.join(repeated)}")
    if out is not None and train[0].scene_table is None:
        raise ValueError(f"views[0] ({train[0].name!r}) names no scene file or built-in scene, so tuned.toml could "
                         "not name it; give it as a scene TOML or description, or out=None")
    if workers > 1 and storage is None:
        raise ValueError(f"workers={workers} share the study through a storage: give storage (a journal file or a URL)")
    devices = _worker_devices(device, workers, cost)
    cache = Path(reference_cache) if reference_cache is not None else None
    settings = dict(cost=cost, repeats=repeats, warmup=warmup, reference_samples=reference_samples,
                    reference_stderr=reference_stderr, reference_seed=reference_seed, reference_cache=cache)
    if evaluator is None:
        evaluator = Evaluator(device=devices[0], **settings)  # checks repeats and the reference settings

    opened = open_storage(storage)
    if storage is not None and not _is_url(storage):
        _repair_study_files(Path(storage).expanduser())
    fingerprint = _fingerprint(train, knobs, cost, {k: str(settings[k]) for k in
                                                    ("reference_samples", "reference_stderr", "reference_seed")})
    try:
        study = optuna.create_study(storage=opened, study_name=study_name, directions=["minimize", "minimize"],
                                    load_if_exists=True, sampler=_sampler(seed))
    except Exception as exc:
        raise ValueError(f"storage {str(storage)!r} cannot hold study {study_name!r}: {exc}") from None
    held_by = study.user_attrs.get("fingerprint")
    if held_by is None:
        study.set_user_attr("fingerprint", fingerprint)
        default = _default_trial(knobs, train[0].scene.params)
        if default is not None:
            # The default configuration is the first trial: the study then always holds the
            # point that "tuned against default" is measured from.
            study.enqueue_trial(default)
    elif held_by != fingerprint:
        raise ValueError(f"storage {str(storage)!r} already holds study {study_name!r} for other views, space, cost or "
                         "reference settings; give another storage or study_name")
    _backfill_log(study, evaluation_log_path(storage))

    deadline = None if time_limit_s is None else time.time() + float(time_limit_s)
    spec = _WorkerSpec(study_name, None if storage is None else str(storage), train, knobs, trials, seed, settings,
                       deadline)
    if workers == 1:
        _work(study, spec, 0, evaluator, progress)
    else:
        if cache is not None:
            _pretrace(evaluator, train, knobs)  # so that the workers find every reference traced
        _run_workers(spec, devices, study, progress)
        _work(study, spec, 0, evaluator, False)  # what a killed worker left: its stale trial, retried here

    return _report(study, train, held, knobs, goal, cost, evaluator, spec, out, holdout_rivals)


class _BaseTrial:
    """A stand-in for an Optuna trial that answers every question with the base's value and
    records what was asked, so that :func:`suggest` tells which knobs the base configuration uses."""

    def __init__(self, base: HBAOParams):
        self.base, self.params = base, {}

    def _answer(self, name, *args, **kwargs):
        self.params[name] = getattr(self.base, name)
        return self.params[name]

    suggest_categorical = suggest_int = suggest_float = _answer


def _default_trial(knobs: dict, base: HBAOParams) -> dict | None:
    """The values of ``base`` for the knobs its configuration asks of a trial, or None where one
    lies outside the space (the default is then not a point of the study)."""
    probe = _BaseTrial(base)
    suggest(probe, knobs, base)
    for name, value in probe.params.items():
        knob = knobs[name]
        if name == "layers" and base.estimator in LAYERED_ESTIMATORS:
            knob = _layer_values(knob) or knob
        if knob.choices is not None:
            inside = value in knob.choices
        else:
            inside = isinstance(value, (int, float)) and not isinstance(value, bool) and knob.low <= value <= knob.high
        if not inside:
            return None
    return probe.params


def _pretrace(evaluator: Evaluator, views: list[TuneView], knobs: dict) -> None:
    """Trace (into the cache) each view's reference for every estimator the space can pick."""
    from .raster import rasterize

    knob = knobs.get("estimator")
    for view in views:
        s = view.scene
        estimators = knob.choices if knob is not None and knob.choices else \
            [knob.fixed if knob is not None else s.params.estimator]
        gbuffer = rasterize(s.scene, s.camera, device=evaluator.device)
        radius = s.params.resolve_radius(s.scene.width)
        for e in estimators:
            evaluator.reference_for(view, s.params.replace(estimator=e), radius, gbuffer)


def _run_workers(spec, devices, study, progress) -> None:
    import multiprocessing

    from tqdm.auto import tqdm

    ctx = multiprocessing.get_context("spawn")  # Warp and CUDA do not survive a fork
    procs = [ctx.Process(target=_worker_main, args=(spec, i, d), daemon=False) for i, d in enumerate(devices)]
    for p in procs:
        p.start()
    with tqdm(total=spec.trials, disable=not progress, desc=f"tune ({len(procs)} workers)", unit="trial",
              file=sys.stderr) as bar:
        while any(p.is_alive() for p in procs):
            bar.n = min(spec.trials, sum(1 for t in study.get_trials(deepcopy=False) if t.state.name == "COMPLETE"))
            bar.refresh()
            time.sleep(0.5)
    for p in procs:
        p.join()


def _holdout_rows(evaluator, held, candidates) -> list[dict]:
    rows = []
    for view in held:
        for label, number, values in candidates:
            r = evaluator.evaluate(view, params_for(view, values) if values is not None else view.scene.params)
            rows.append({"view": view.name, "config": label, "number": number, "error": r["error"],
                         "cost": r["cost"], "clock": r["clock"]})
    return rows


def _generalisation(goal, chosen, holdout) -> tuple[bool | None, str]:
    if chosen is None or not holdout:
        return None, "no held-out views" if chosen is not None else "nothing chosen"
    name, value = goal
    by = {}
    for r in holdout:
        by.setdefault(r["config"], []).append(r)
    mean = {c: (_mean(rs, "cost"), _mean(rs, "error")) for c, rs in by.items() if c != "default"}
    c_cost, c_err = mean["chosen"]
    if name == "target_rmse":
        if c_err <= value:
            return True, f"on held-out views the chosen configuration's mean error {c_err:.4g} is within the target"
        meeting = [(cost, c) for c, (cost, err) in mean.items() if err <= value]
        other = f"; the cheapest candidate within it there is {min(meeting)[1]}" if meeting else ""
        return False, (f"wins only on its training views: on held-out views its mean error {c_err:.4g} exceeds "
                       f"target_rmse={value:g}{other}")
    within = {c: v for c, v in mean.items() if v[0] <= value}
    if c_cost > value:
        return False, (f"wins only on its training views: on held-out views its mean cost {c_cost:.4g} exceeds "
                       f"{name}={value:g}")
    best = min(within, key=lambda c: within[c][1])
    if within[best][1] < c_err * (1.0 - HOLDOUT_TOLERANCE):
        return False, (f"wins only on its training views: on held-out views {best} is more accurate within the budget "
                       f"({within[best][1]:.4g} against {c_err:.4g})")
    return True, f"on held-out views it stays the most accurate within the budget (mean error {c_err:.4g})"


def _report(study, train, held, knobs, goal, cost, evaluator, spec, out, rivals=None) -> TuneResult:
    rows = _trial_rows(study)
    # A repeated configuration is one point, not two of the Pareto set.
    front = pareto([r for r in rows if r["same_as"] is None], x="cost", y="error")
    chosen, message = _choose(rows, goal)
    front_numbers = {r["number"] for r in front}
    for r in rows:
        r["pareto"] = r["number"] in front_numbers
        r["chosen"] = chosen is not None and r["number"] == chosen["number"]
    default_views = [evaluator.evaluate(v, v.scene.params) for v in train]
    default = {"cost": _mean(default_views, "cost"), "error": _mean(default_views, "error"), "views": default_views,
               "clock": evaluator.clock}
    holdout, generalises, note = [], None, "nothing chosen" if chosen is None else "no held-out views"
    if chosen is not None and held:
        name, value = goal
        meets = (lambda r: r["error"] <= value) if name == "target_rmse" else (lambda r: r["cost"] <= value)
        candidates = [("chosen", chosen["number"], chosen["knobs"]), ("default", None, None)]
        others = sorted((r for r in front if meets(r) and r["number"] != chosen["number"]),
                        key=lambda r: (r["error"], r["cost"], r["number"]))
        candidates += [(f"trial {r['number']}", r["number"], r["knobs"]) for r in others[:rivals]]
        holdout = _holdout_rows(evaluator, held, candidates)
        generalises, note = _generalisation(goal, chosen, holdout)
    chosen_params = None
    if chosen is not None:
        p = params_for(train[0], chosen["knobs"])
        chosen_params = p.replace(radius=p.resolve_radius(train[0].scene.scene.width))
    result = TuneResult(goal={goal[0]: goal[1]}, cost=cost, clock=evaluator.clock, trials=rows, pareto=front,
                        chosen=chosen, chosen_params=chosen_params, default=default, holdout=holdout,
                        generalises=generalises, note=note, message=message)
    if out is not None:
        result.paths = write_outputs(result, Path(out), train, spec)
    return result


# ---------------------------------------------------------------------------------- outputs


def write_atomic(path: Path, data: bytes) -> Path:
    """Write ``data`` to ``path`` through a temporary file in the same folder and a rename; the
    temporary file is removed if anything fails."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(dir=path.parent, prefix=f".{path.name}.", suffix=".tmp")
    try:
        with os.fdopen(fd, "wb") as f:
            f.write(data)
            f.flush()
            os.fsync(f.fileno())
        os.replace(tmp, path)
    except BaseException:
        if os.path.exists(tmp):
            os.unlink(tmp)
        raise
    return path


def tuned_config(view: TuneView, params: HBAOParams, sweep_options: dict) -> dict:
    """The scene description of ``params`` on ``view``: its ``[scene]``, the camera spelled out
    (eye, target, up, field of view, size, depth range) and every set HBAOParams field, plus a
    ``[sweep]`` table with no grid that re-measures it (``hbao-warp sweep``)."""
    cam = view.scene.camera
    camera = {"width": cam.width, "height": cam.height, "eye": [float(x) for x in cam.eye],
              "target": [float(x) for x in cam.target], "up": [float(x) for x in cam.up],
              "fov_y": float(cam.fov_y), "near": float(cam.near), "far": float(cam.far)}
    table = {k: v for k, v in params.to_dict().items() if v is not None}
    return {"scene": dict(view.scene_table), "camera": camera, "params": table, "sweep": dict(sweep_options)}


def _toml_text(config: dict, header: list[str]) -> str:
    try:
        import tomli_w
    except ImportError:
        raise ImportError(f"writing the tuned TOML needs tomli-w: {TUNE_EXTRA}") from None
    return "".join(f"# {line}\n" for line in header) + "\n" + tomli_w.dumps(config)


def write_outputs(result: TuneResult, folder: Path, train: list[TuneView], spec: _WorkerSpec) -> dict:
    """Write ``tune.json``, ``trials.csv``, ``holdout.csv``, ``pareto.png`` and (when something was
    chosen) ``tuned.toml`` into ``folder``, each atomically; returns ``{name: path}``."""
    from . import figures

    folder.mkdir(parents=True, exist_ok=True)
    paths = {}
    x = "ms_total" if result.cost == "time" else "samples_per_pixel"
    summary = {
        "goal": result.goal, "cost": result.cost, "clock": result.clock,
        "cost_column": x, "error": "rmse_corrected of the blurred AO against the reference",
        "views": [v.name for v in train], "space": {k: spec.knobs[k].describe() for k in spec.knobs},
        "chosen": result.chosen, "message": result.message, "default": result.default,
        "pareto": [r["number"] for r in result.pareto], "trials": result.trials, "holdout": result.holdout,
        "generalises": result.generalises, "note": result.note,
    }
    paths["json"] = write_atomic(folder / "tune.json", json.dumps(summary, indent=1, default=str).encode())
    buf = _stdio.StringIO()
    w = csv.writer(buf, lineterminator="\n")
    w.writerow(["number", x, "error", "clock", "pareto", "chosen", "same_as", *KNOBS, "label"])
    for r in result.trials:
        w.writerow([r["number"], repr(r["cost"]), repr(r["error"]), r["clock"], r["pareto"], r["chosen"],
                    "" if r["same_as"] is None else r["same_as"], *(r["knobs"].get(k) for k in KNOBS), r["label"]])
    paths["trials"] = write_atomic(folder / "trials.csv", buf.getvalue().encode())
    buf = _stdio.StringIO()
    w = csv.writer(buf, lineterminator="\n")
    w.writerow(["view", "config", "number", x, "error", "clock"])
    for r in result.holdout:
        w.writerow([r["view"], r["config"], "" if r["number"] is None else r["number"], repr(r["cost"]),
                    repr(r["error"]), r["clock"]])
    paths["holdout"] = write_atomic(folder / "holdout.csv", buf.getvalue().encode())

    plot_rows = [{**r, x: r["cost"], "rmse_corrected_blurred": r["error"], "scene": ", ".join(v.name for v in train),
                  "key": ""} for r in result.trials]
    fig = figures.pareto_plot(plot_rows, [r for r in plot_rows if r["pareto"]], x=x, y="rmse_corrected_blurred",
                              title=f"tuning {', '.join(v.name for v in train)} ({result.clock})", label_frontier=False)
    ax = fig.axes[0]
    if result.chosen is not None:
        ax.scatter([result.chosen["cost"]], [result.chosen["error"]], marker="*", s=220, c="gold", edgecolors="black",
                   zorder=5, label=f"chosen: {result.chosen['label']}")
    ax.scatter([result.default["cost"]], [result.default["error"]], marker="X", s=90, c="grey", edgecolors="black",
               zorder=4, label="default")
    ax.legend(fontsize=7)
    png = _stdio.BytesIO()
    fig.savefig(png, format="png", dpi=120)
    paths["png"] = write_atomic(folder / "pareto.png", png.getvalue())

    if result.chosen is not None:
        ev = spec.evaluator
        # A sweep's own least repeats on CUDA, which the CPU accepts too.
        options = {"repeats": ev["repeats"] if ev["repeats"] is not None else MIN_REPEATS_CUDA,
                   "reference_samples": ev["reference_samples"], "reference_seed": ev["reference_seed"],
                   "output": "tuned.csv"}
        if ev["reference_stderr"] is not None:
            options["reference_stderr"] = ev["reference_stderr"]
        if ev["reference_cache"] is not None:
            options["reference_cache"] = str(Path(ev["reference_cache"]).resolve())
        c = result.chosen
        (goal, value), = result.goal.items()
        header = [f"The configuration `hbao-warp tune` chose for {goal} = {value:g} on {', '.join(v.name for v in train)}",
                  f"(trial {c['number']}: cost {c['cost']:.4g} {'ms' if result.cost == 'time' else 'samples a pixel'}, "
                  f"{result.clock}; error {c['error']:.4g}, rmse_corrected of the blurred AO).",
                  "Render it with `hbao-warp render --config tuned.toml`; re-measure it with `hbao-warp sweep tuned.toml`."]
        text = _toml_text(tuned_config(train[0], result.chosen_params, options), header)
        paths["toml"] = write_atomic(folder / "tuned.toml", text.encode())
    return paths


# ------------------------------------------------------------------------------ TOML studies

TUNE_OPTIONS = ("budget_ms", "target_rmse", "budget_samples", "cost", "trials", "workers", "storage", "study",
                "seed", "space", "scenes", "holdout", "holdout_orbit", "orbit_degrees", "repeats", "warmup",
                "reference_samples", "reference_stderr", "reference_seed", "reference_cache", "output")


def load_tune_config(path) -> dict:
    """Read a tuning TOML: a scene description (the training view) plus a ``[tune]`` table.

    ``[tune]`` holds the goal (``budget_ms``, ``target_rmse`` or ``budget_samples``), ``cost``,
    ``trials``, ``workers``, ``storage``, ``study``, ``seed``, ``space`` (a table, see
    :func:`parse_space`), ``scenes`` (training scene TOMLs replacing this file's [scene] and
    [camera]; this file's [params] then apply to each), ``holdout`` (held-out scene TOMLs),
    ``holdout_orbit``, ``orbit_degrees``, ``repeats``, ``warmup``, ``reference_samples``,
    ``reference_stderr``, ``reference_seed``, ``reference_cache`` and ``output`` (the folder).
    Paths are relative to this file. Returns keyword arguments of :func:`tune` (``views``,
    ``out`` and the rest).
    """
    from .config import load_config, read_toml, validate_config

    path = Path(path).expanduser()
    raw = read_toml(path, "tuning description")
    table = raw.pop("tune", None)
    if not isinstance(table, dict):
        raise ValueError(f"{path}: a tuning description needs a [tune] table")
    unknown = [k for k in table if k not in TUNE_OPTIONS]
    if unknown:
        raise ValueError(f"{path}: unknown key{'s' if len(unknown) > 1 else ''} {', '.join(map(repr, unknown))} in "
                         f"[tune]; allowed keys: {', '.join(TUNE_OPTIONS)}")
    try:
        config = validate_config(raw)
    except ValueError as exc:
        raise ValueError(f"{path}: {exc}") from None
    base = path.parent

    def rel(value, name):
        if not isinstance(value, str) or not value:
            raise ValueError(f"{path}: [tune] {name} must be a non-empty path string, got {value!r}")
        p = Path(value).expanduser()
        return p if p.is_absolute() else base / p

    def scene_list(name, overrides):
        value = table[name]
        if not isinstance(value, list) or not value or not all(isinstance(s, str) for s in value):
            raise ValueError(f"{path}: [tune] {name} must be a non-empty list of scene TOML paths")
        out = []
        for s in value:
            p = rel(s, name)
            sub = load_config(p)
            if overrides:
                sub["params"] = {**sub["params"], **overrides}
                if "radius" in overrides:
                    sub["params"].pop("radius_fraction", None)
                if "radius_fraction" in overrides:
                    sub["params"].pop("radius", None)
            out.append(_with_mesh_base(sub, p.parent))
        return out

    kwargs = {k: v for k, v in table.items() if k not in ("scenes", "holdout", "study", "output", "storage",
                                                          "reference_cache")}
    if "scenes" in table:
        if "scene" in raw or "camera" in raw:
            raise ValueError(f"{path}: [tune] scenes replaces [scene] and [camera]; give one or the other")
        kwargs["views"] = scene_list("scenes", config["params"])
    else:
        kwargs["views"] = [_with_mesh_base(config, base)]
    if "holdout" in table:
        kwargs["holdout"] = scene_list("holdout", None)
    if "study" in table:
        kwargs["study_name"] = table["study"]
    if "storage" in table:
        s = table["storage"]
        kwargs["storage"] = s if _is_url(s) else rel(s, "storage")
    if "reference_cache" in table:
        kwargs["reference_cache"] = rel(table["reference_cache"], "reference_cache")
    kwargs["out"] = rel(table["output"], "output") if "output" in table else None
    return kwargs


def _with_mesh_base(config: dict, base: Path) -> dict:
    """A validated description whose relative mesh path is made absolute, so that it means the
    same file from any folder."""
    from .config import resolve_mesh_path

    config = {k: dict(v) if isinstance(v, dict) else v for k, v in config.items()}
    mesh = config["scene"].get("mesh")
    if mesh is not None and not (mesh.startswith("$") or mesh.startswith("~") or Path(mesh).is_absolute()):
        config["scene"]["mesh"] = str(resolve_mesh_path(mesh, base).resolve())
    return config


def format_report(result: TuneResult) -> str:
    """The summary ``hbao-warp tune`` prints: the Pareto set, the choice, default against tuned,
    and the held-out views."""
    unit = "ms" if result.cost == "time" else "samples/px"
    lines = [f"{len(result.trials)} finished trials; cost: {unit} ({result.clock}), error: rmse_corrected of the "
             "blurred AO against the reference (mean over the training views)",
             "Pareto set:", f"  {'trial':>5}  {'cost':>10}  {'error':>8}  configuration"]
    for r in result.pareto:
        mark = "  <- chosen" if r["chosen"] else ""
        lines.append(f"  {r['number']:>5}  {r['cost']:>10.4g}  {r['error']:>8.4g}  {r['label']}{mark}")
    d = result.default
    lines.append(f"default (each view's own parameters): cost {d['cost']:.4g} {unit}, error {d['error']:.4g}")
    if result.chosen is not None:
        c = result.chosen
        lines.append(f"chosen for {', '.join(f'{k} = {v:g}' for k, v in result.goal.items())}: trial {c['number']}, "
                     f"cost {c['cost']:.4g} {unit}, error {c['error']:.4g}: {c['label']}")
    if result.holdout:
        lines.append("held-out views:")
        lines.append(f"  {'view':<24} {'config':<10} {'cost':>10} {'error':>8}")
        for r in result.holdout:
            lines.append(f"  {r['view']:<24} {r['config']:<10} {r['cost']:>10.4g} {r['error']:>8.4g}")
    lines.append(result.note)
    return "\n".join(lines)


def run_tune_config(args) -> int:
    """The ``hbao-warp tune CONFIG.toml`` command: returns 0, or 2 when no configuration meets the
    goal (the message names the closest one)."""
    kwargs = load_tune_config(args.config)
    goals = {k: getattr(args, k, None) for k in ("budget_ms", "target_rmse", "budget_samples")}
    given = {k: v for k, v in goals.items() if v is not None}
    if len(given) > 1:
        raise ValueError(f"give one goal on the command line, not {' and '.join('--' + k.replace('_', '-') for k in given)}")
    if given:  # a goal on the command line replaces the file's
        for k in goals:
            kwargs.pop(k, None)
        kwargs.update(given)
    for flag in ("trials", "workers", "storage", "cost", "device"):
        if getattr(args, flag, None) is not None:
            kwargs[flag] = getattr(args, flag)
    if getattr(args, "out", None) is not None:
        kwargs["out"] = Path(args.out)
    if kwargs.get("out") is None:
        kwargs["out"] = Path("out") / "tune" / Path(args.config).stem
    kwargs.setdefault("storage", Path(kwargs["out"]) / "study.journal")
    kwargs["base_dir"] = Path(args.config).parent
    kwargs["progress"] = not getattr(args, "no_progress", False)
    result = tune(**kwargs)
    print(format_report(result))
    for name, p in result.paths.items():
        print(f"wrote {p}")
    if result.message:
        print(f"hbao-warp: error: {result.message}", file=sys.stderr)
        return 2
    return 0
