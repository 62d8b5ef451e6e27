"""Reading and writing images: multi-channel float EXR files and PNG previews.

EXR layout (one scanline part, ZIP compression, written with the OpenEXR 3.x Python API):

- An (H, W) array becomes one channel with the array's name.
- An (H, W, 3) array becomes three channels. Names in ``VECTOR_CHANNELS`` (``normal``,
  ``position``) get the suffixes ``.X .Y .Z``; every other name is a colour and gets ``.R .G .B``.
  ``read_exr`` regroups any complete ``.X/.Y/.Z`` or ``.R/.G/.B`` triple into one (H, W, 3) array.
- Float arrays are stored as FLOAT (float32; float64 input is rounded to float32).
- Bool arrays are stored as FLOAT 0/1 and read back as float32.
- Integer arrays (values within int32) are stored as UINT channels holding the int32 bit pattern,
  so every id is exact, including values above 2**24 and negative markers such as -1 for
  background; ``read_exr`` returns them as int32. Other EXR tools show -1 as 4294967295.

PNG previews are written with ``matplotlib.image`` only; pyplot is never imported, so no window
can open and the caller's matplotlib backend is left alone. Every preview helper returns an
(H, W, 3) float32 RGB array in [0, 1] that ``write_png`` can save.
"""

from __future__ import annotations

import contextlib
import errno
import os
import re
import tempfile
from pathlib import Path
from typing import TYPE_CHECKING, Iterator

import numpy as np

from .raster import GBuffer


def _matplotlib():
    """matplotlib, imported with its image module on the first PNG written or read, so that
    ``import hbao_warp`` stays light."""
    import matplotlib
    import matplotlib.image

    return matplotlib

if TYPE_CHECKING:
    import OpenEXR

VECTOR_CHANNELS = frozenset({"normal", "position"})
_VECTOR_SUFFIXES = ("X", "Y", "Z")
_COLOUR_SUFFIXES = ("R", "G", "B")

# Background colours of the previews. Depth and AO are grey ramps, so their background is a blue
# that no grey can be mistaken for; normals use black; the error map's diverging colormap is
# white at zero, so its background is a mid grey.
BACKGROUND_RGB = (0.25, 0.35, 0.6)
NORMAL_BACKGROUND_RGB = (0.0, 0.0, 0.0)
ERROR_BACKGROUND_RGB = (0.5, 0.5, 0.5)
ERROR_CMAP = "RdBu_r"
# Default colour range of a signed AO error image: errors beyond it saturate.
ERROR_LIMIT = 0.25


# ------------------------------------------------------------------------------- atomic writes

# A temporary file is named ``.<final name>.<pid>.<random>.tmp`` in the final file's folder, so a
# later writer of the same folder can tell whose it was and remove it once that process is gone.
_TEMP_PATTERN = re.compile(r"^\.(?P<name>.+)\.(?P<pid>\d+)\.[^.]+\.tmp$")
_UMASK = os.umask(0)
os.umask(_UMASK)


def _process_alive(pid: int) -> bool:
    if pid == os.getpid():
        return True
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:  # a live process of another user
        return True
    return True


def remove_stale_temps(folder, name: str | None = None) -> list[Path]:
    """Remove the temporary files that :func:`atomic_path` left in ``folder`` from processes that
    no longer run (killed mid-write); only those of final file ``name`` if given. Returns them."""
    removed = []
    try:
        entries = list(os.scandir(folder))
    except (FileNotFoundError, NotADirectoryError):
        return removed
    for entry in entries:
        m = _TEMP_PATTERN.match(entry.name)
        if m is None or (name is not None and m["name"] != name) or not entry.is_file(follow_symlinks=False):
            continue
        if not _process_alive(int(m["pid"])):
            with contextlib.suppress(FileNotFoundError):
                os.unlink(entry.path)
                removed.append(Path(entry.path))
    return removed


def _fsync_folder(folder: Path) -> None:
    try:
        fd = os.open(folder, os.O_RDONLY)
    except OSError:  # a platform without folder descriptors: the rename is still atomic
        return
    try:
        os.fsync(fd)
    except OSError:
        pass
    finally:
        os.close(fd)


@contextlib.contextmanager
def atomic_path(path) -> Iterator[Path]:
    """A temporary path in ``path``'s folder to write the whole file to; when the block ends
    without an exception it is flushed to disk and renamed to ``path``, otherwise removed.

    Nothing half-written is ever found at ``path``, whatever stops the write (a full disk, an
    error, a kill: a killed writer's temporary file is removed by the next write of ``path``).
    A symlink at ``path`` is replaced, never followed. The parent folder is created if needed.
    """
    path = Path(path)
    folder = path.parent
    folder.mkdir(parents=True, exist_ok=True)
    if path.is_dir() and not path.is_symlink():
        raise IsADirectoryError(21, "is a folder, not a file", str(path))
    remove_stale_temps(folder, path.name)
    fd, tmp = tempfile.mkstemp(dir=folder, prefix=f".{path.name}.{os.getpid()}.", suffix=".tmp")
    os.close(fd)
    try:
        os.chmod(tmp, 0o666 & ~_UMASK)  # what an ordinary open() would have given
        yield Path(tmp)
        fd = os.open(tmp, os.O_RDONLY)
        try:
            os.fsync(fd)
        finally:
            os.close(fd)
        os.replace(tmp, path)
    except BaseException as exc:
        with contextlib.suppress(OSError):
            os.unlink(tmp)
        if isinstance(exc, OSError) and exc.filename is None and exc.errno is not None:
            # A failed write() names no file (a full disk): name the one that was being written.
            raise OSError(exc.errno, exc.strerror, str(path)) from exc
        raise
    _fsync_folder(folder)


@contextlib.contextmanager
def atomic_open(path, mode: str = "wb", **kw):
    """``open`` of a temporary file that becomes ``path`` when the block ends without an
    exception (see :func:`atomic_path`)."""
    if not mode.startswith("w"):
        raise ValueError(f"mode must be a write mode ('w', 'wb', ...), got {mode!r}")
    with atomic_path(path) as tmp, open(tmp, mode, **kw) as f:
        yield f


@contextlib.contextmanager
def _library_output_captured() -> Iterator[list]:
    """Collect what a library prints during the block, on file descriptor 2 (OpenEXR's C core)
    and on ``sys.stdout`` (its Python binding), so that the caller can put it in its own message
    instead of the reader seeing it loose on the terminal."""
    import io as _stdio
    import sys

    lines: list[str] = []
    printed = _stdio.StringIO()
    try:
        saved = os.dup(2)
    except OSError:
        saved = None
    with tempfile.TemporaryFile() as sink, contextlib.redirect_stdout(printed):
        if saved is not None:
            sys.stderr.flush()
            os.dup2(sink.fileno(), 2)
        try:
            yield lines
        finally:
            if saved is not None:
                os.dup2(saved, 2)
                os.close(saved)
            sink.seek(0)
            text = printed.getvalue() + sink.read().decode("utf-8", "replace")
            lines.extend(line.strip() for line in text.splitlines() if line.strip())


# --------------------------------------------------------------------------------------- EXR


def _suffixes(name: str) -> tuple[str, str, str]:
    return _VECTOR_SUFFIXES if name in VECTOR_CHANNELS else _COLOUR_SUFFIXES


def _exr_plane(name: str, plane: np.ndarray) -> np.ndarray:
    """One (H, W) plane converted to the pixel type it is stored as (float32 or uint32)."""
    if plane.dtype == np.bool_:
        return plane.astype(np.float32)
    if np.issubdtype(plane.dtype, np.integer):
        info = np.iinfo(np.int32)
        if plane.size and (plane.min() < info.min or plane.max() > info.max):
            raise ValueError(f"channel {name!r}: integer values must lie in the int32 range "
                             f"[{info.min}, {info.max}]")
        return np.ascontiguousarray(plane.astype(np.int32).view(np.uint32))
    if np.issubdtype(plane.dtype, np.floating):
        return np.ascontiguousarray(plane, dtype=np.float32)
    raise ValueError(f"channel {name!r}: dtype {plane.dtype} is not supported; allowed: "
                     "float, integer or bool")


def write_exr(path, channels: dict[str, np.ndarray], attributes: dict | None = None) -> Path:
    """Write ``channels`` (name -> (H, W) or (H, W, 3) array) as one EXR file; return its path.

    ``attributes`` are extra header entries (str, int, float or a list of floats). The parent
    folder is created if needed; the file is written whole or not at all (:func:`atomic_path`).
    Raises ``ValueError`` if the arrays do not share one (H, W).
    """
    if not channels:
        raise ValueError("channels must hold at least one array")
    planes: dict[str, np.ndarray] = {}
    size = None
    for name, value in channels.items():
        if not isinstance(name, str) or not name:
            raise ValueError(f"channel name {name!r} must be a non-empty string")
        array = np.asarray(value)
        if array.ndim not in (2, 3) or (array.ndim == 3 and array.shape[2] != 3):
            raise ValueError(f"channel {name!r} has shape {array.shape}; allowed: (H, W) or (H, W, 3)")
        if size is None:
            size = array.shape[:2]
        elif array.shape[:2] != size:
            raise ValueError(f"channel {name!r} has size {array.shape[:2]}, but earlier channels "
                             f"have {size}; all channels must share (H, W)")
        if array.ndim == 2:
            named = {name: array}
        else:
            named = {f"{name}.{s}": array[..., k] for k, s in enumerate(_suffixes(name))}
        for full_name, plane in named.items():
            if full_name in planes:
                raise ValueError(f"channel {full_name!r} is given twice")
            planes[full_name] = _exr_plane(name, plane)
    if 0 in size:
        raise ValueError(f"channels have size {size}; height and width must be positive")

    import OpenEXR  # imported where used: a headless GPU box without it can still run the kernels

    header = {"compression": OpenEXR.ZIP_COMPRESSION, "type": OpenEXR.scanlineimage}
    header.update(attributes or {})
    path = Path(path)
    with atomic_path(path) as tmp, OpenEXR.File(header, planes) as exr:
        try:
            exr.write(str(tmp))
        except RuntimeError as exc:  # OpenEXR reports a failed write (a full disk) in words only
            raise _os_error_of(exc, path) from exc
    return path


# The system's words for an error, as OpenEXR quotes them, and its errno.
_ERRNO_WORDS = {os.strerror(code): code for code in (errno.ENOSPC, errno.EDQUOT, errno.EROFS, errno.EACCES,
                                                      errno.EIO, errno.EFBIG)}


def _os_error_of(exc: Exception, path: Path) -> OSError:
    """The OSError (with its errno and the final path) that a library's RuntimeError describes."""
    text = str(exc)
    for words, code in _ERRNO_WORDS.items():
        if words.lower() in text.lower():
            return OSError(code, words, str(path))
    return OSError(errno.EIO, f"could not write the EXR file: {text}", str(path))


def _read_exr_file(path) -> tuple[dict[str, np.ndarray], dict]:
    """The channels (regrouped) and the header of an EXR file; a missing, truncated or damaged
    file is one ``ValueError`` naming the path and OpenEXR's first complaint (which it would
    otherwise print on stderr itself)."""
    path = Path(path)
    if not path.is_file():
        raise ValueError(f"path {str(path)!r} is not an existing EXR file")
    import OpenEXR

    with _library_output_captured() as printed:
        try:
            # separate_channels keeps every channel on its own; we regroup them ourselves so that
            # X/Y/Z vectors come back the same way as R/G/B colours.
            with OpenEXR.File(str(path), separate_channels=True) as exr:
                data = _channels_of(exr)
                header = dict(exr.header())  # the File's own dict is emptied when it closes
            failure = None
        except Exception as exc:  # OpenEXR raises RuntimeError or ValueError for unreadable files
            failure = exc
    if failure is None and printed:  # pixels it could not read come back as zeros, with a warning
        failure = printed[0]
    if failure is not None:
        reason = printed[-1] if printed else str(failure)
        reason = reason.replace(f"{path}: ", "")
        raise ValueError(f"path {str(path)!r} is not a readable EXR file (truncated or damaged?): {reason}")
    return data, header


def _channels_of(exr: "OpenEXR.File") -> dict[str, np.ndarray]:
    planes = {}
    for name, channel in exr.channels().items():
        pixels = np.asarray(channel.pixels)
        if pixels.dtype == np.uint32:
            pixels = pixels.view(np.int32)
        elif pixels.dtype != np.float32:
            pixels = pixels.astype(np.float32)
        planes[name] = pixels

    out: dict[str, np.ndarray] = {}
    grouped: set[str] = set()
    for name in planes:
        base, dot, _ = name.rpartition(".")
        if not dot or base in out:
            continue
        for suffixes in (_VECTOR_SUFFIXES, _COLOUR_SUFFIXES):
            names = [f"{base}.{s}" for s in suffixes]
            if all(n in planes for n in names):
                out[base] = np.stack([planes[n] for n in names], axis=-1)
                grouped.update(names)
                break
    for name, pixels in planes.items():
        if name not in grouped:
            out[name] = pixels
    return out


def read_exr(path) -> dict[str, np.ndarray]:
    """Read an EXR file back into name -> array, regrouping X/Y/Z and R/G/B triples to (H, W, 3).

    Float channels come back as float32, UINT channels as int32. Raises ``ValueError`` naming the
    path if the file is missing or unreadable.
    """
    return _read_exr_file(path)[0]


# --------------------------------------------------------------------------------------- PNG


def write_png(path, image, vmin=None, vmax=None, cmap=None) -> Path:
    """Write an (H, W) grayscale or (H, W, 3) RGB image as an 8-bit RGB PNG; return its path.

    Values are mapped from [vmin, vmax] (default [0, 1]) to [0, 1] and clipped. ``cmap`` (a
    matplotlib colormap name) colours a grayscale image; without it the image is grey. The file
    is written whole or not at all (:func:`atomic_path`).
    Raises ``ValueError`` for non-finite values, a bad shape or vmax <= vmin.
    """
    image = np.asarray(image, dtype=np.float64)
    if image.ndim not in (2, 3) or (image.ndim == 3 and image.shape[2] != 3) or 0 in image.shape:
        raise ValueError(f"image has shape {image.shape}; allowed: (H, W) or (H, W, 3), non-empty")
    if not np.all(np.isfinite(image)):
        raise ValueError(f"image holds {np.count_nonzero(~np.isfinite(image))} non-finite values; "
                         "all values must be finite")
    vmin = 0.0 if vmin is None else float(vmin)
    vmax = 1.0 if vmax is None else float(vmax)
    if not (np.isfinite(vmin) and np.isfinite(vmax) and vmax > vmin):
        raise ValueError(f"vmin={vmin}, vmax={vmax}; both must be finite with vmax > vmin")
    if cmap is not None and image.ndim == 3:
        raise ValueError("cmap is only allowed for (H, W) grayscale images")

    unit = np.clip((image - vmin) / (vmax - vmin), 0.0, 1.0)
    if cmap is not None:
        rgb = _matplotlib().colormaps[cmap](unit)[..., :3]
    elif unit.ndim == 2:
        rgb = np.repeat(unit[..., None], 3, axis=-1)
    else:
        rgb = unit
    # Quantise by rounding ourselves, so a round trip is off by at most half a step.
    rgb8 = np.round(rgb * 255.0).astype(np.uint8)
    path = Path(path)
    with atomic_path(path) as tmp:
        _matplotlib().image.imsave(tmp, rgb8, format="png")
    return path


def read_png(path) -> np.ndarray:
    """Read a PNG as float32 in [0, 1]: (H, W, 3) for colour files, (H, W) for grey ones.

    Alpha is dropped. Raises ``ValueError`` naming the path if it is missing or unreadable.
    """
    path = Path(path)
    if not path.is_file():
        raise ValueError(f"path {str(path)!r} is not an existing PNG file")
    try:
        image = _matplotlib().image.imread(path, format="png")
    except Exception as exc:
        raise ValueError(f"path {str(path)!r} is not a readable PNG file: {exc}") from exc
    if image.dtype == np.uint8:
        image = image / 255.0
    if image.ndim == 3 and image.shape[2] == 4:
        image = image[..., :3]
    return np.ascontiguousarray(image, dtype=np.float32)


# ---------------------------------------------------------------------------------- previews


def _check_mask(mask, shape: tuple, name: str) -> np.ndarray:
    mask = np.asarray(mask).astype(bool)
    if mask.shape != shape:
        raise ValueError(f"mask has shape {mask.shape}; it must match {name} shape {shape}")
    return mask


def _check_finite_where(values: np.ndarray, mask: np.ndarray, name: str) -> None:
    bad = np.count_nonzero(~np.isfinite(values[mask]))
    if bad:
        raise ValueError(f"{name} holds {bad} non-finite values on covered pixels; they must be finite")


def _paint(rgb: np.ndarray, mask: np.ndarray, background) -> np.ndarray:
    out = np.empty(mask.shape + (3,), dtype=np.float32)
    out[...] = np.asarray(background, dtype=np.float32)
    out[mask] = rgb[mask]
    return out


def depth_preview(depth, mask) -> np.ndarray:
    """Grey depth ramp normalised over the covered pixels: nearest white, farthest black.

    Background pixels get ``BACKGROUND_RGB``. A constant depth is all white.
    """
    depth = np.asarray(depth, dtype=np.float64)
    if depth.ndim != 2:
        raise ValueError(f"depth has shape {depth.shape}; allowed: (H, W)")
    mask = _check_mask(mask, depth.shape, "depth")
    _check_finite_where(depth, mask, "depth")
    grey = np.ones_like(depth)
    if mask.any():
        near, far = depth[mask].min(), depth[mask].max()
        if far > near:
            grey = 1.0 - (np.where(mask, depth, near) - near) / (far - near)
    return _paint(np.repeat(grey[..., None], 3, axis=-1), mask, BACKGROUND_RGB)


def normal_preview(normal, mask) -> np.ndarray:
    """Normals shown as colours (n + 1) / 2, clipped to [0, 1]; background black."""
    normal = np.asarray(normal, dtype=np.float64)
    if normal.ndim != 3 or normal.shape[2] != 3:
        raise ValueError(f"normal has shape {normal.shape}; allowed: (H, W, 3)")
    mask = _check_mask(mask, normal.shape[:2], "normal")
    _check_finite_where(normal, mask, "normal")
    rgb = np.clip((np.where(mask[..., None], normal, 0.0) + 1.0) * 0.5, 0.0, 1.0)
    return _paint(rgb, mask, NORMAL_BACKGROUND_RGB)


def ao_preview(ao, mask=None) -> np.ndarray:
    """Ambient visibility as grey, 1 = white, 0 = black; background (if masked) ``BACKGROUND_RGB``."""
    ao = np.asarray(ao, dtype=np.float64)
    if ao.ndim != 2:
        raise ValueError(f"ao has shape {ao.shape}; allowed: (H, W)")
    mask = np.ones(ao.shape, dtype=bool) if mask is None else _check_mask(mask, ao.shape, "ao")
    _check_finite_where(ao, mask, "ao")
    grey = np.clip(np.where(mask, ao, 1.0), 0.0, 1.0)
    return _paint(np.repeat(grey[..., None], 3, axis=-1), mask, BACKGROUND_RGB)


def error_preview(err, mask, limit) -> np.ndarray:
    """Signed error in the diverging colormap ``RdBu_r`` over [-limit, limit] (red = positive).

    Errors beyond the limit saturate; background is ``ERROR_BACKGROUND_RGB``.
    """
    err = np.asarray(err, dtype=np.float64)
    if err.ndim != 2:
        raise ValueError(f"err has shape {err.shape}; allowed: (H, W)")
    limit = float(limit)
    if not (np.isfinite(limit) and limit > 0.0):
        raise ValueError(f"limit={limit}; it must be finite and > 0")
    mask = _check_mask(mask, err.shape, "err")
    _check_finite_where(err, mask, "err")
    unit = np.clip((np.where(mask, err, 0.0) + limit) / (2.0 * limit), 0.0, 1.0)
    rgb = _matplotlib().colormaps[ERROR_CMAP](unit)[..., :3]
    return _paint(rgb, mask, ERROR_BACKGROUND_RGB)


# The error image's colour bar: the narrowest image it is drawn under (smaller images are enlarged
# by a whole factor, each pixel a block, so that the scale's labels fit), and its strip's height.
COLORBAR_MIN_WIDTH = 400
COLORBAR_STRIP_PX = 64


def error_image(err, mask, limit, what: str = "HBAO - reference") -> np.ndarray:
    """:func:`error_preview` with a colour bar under it: its scale from ``-limit`` to ``+limit``
    and a caption saying which colour is too dark, as the (H', W', 3) float32 RGB image that
    ``prefix_error.png`` holds.

    The error image fills the top ``k * H`` rows and ``k * W`` columns unchanged, each pixel a
    ``k x k`` block, ``k = ceil(COLORBAR_MIN_WIDTH / W)`` (1 from that width up); the strip of
    ``COLORBAR_STRIP_PX`` rows below holds the bar. ``what`` names the difference shown.
    """
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.cm import ScalarMappable
    from matplotlib.colors import Normalize
    from matplotlib.figure import Figure

    preview = error_preview(err, mask, limit)  # validates err, mask and limit
    limit = float(limit)
    h, w = preview.shape[:2]
    k = max(1, -(-COLORBAR_MIN_WIDTH // w))
    image = np.repeat(np.repeat(preview, k, axis=0), k, axis=1)
    width, height, strip = k * w, k * h + COLORBAR_STRIP_PX, COLORBAR_STRIP_PX
    dpi = 100.0
    fig = Figure(figsize=(width / dpi, height / dpi), dpi=dpi, facecolor="white")
    canvas = FigureCanvasAgg(fig)
    fig.figimage(image, xo=0, yo=strip, origin="upper")  # pixel for pixel, no resampling
    bar = fig.add_axes((0.12, 22 / height, 0.76, 12 / height))
    ticks = [-limit, -limit / 2, 0.0, limit / 2, limit]
    colorbar = fig.colorbar(ScalarMappable(Normalize(-limit, limit), ERROR_CMAP), cax=bar, orientation="horizontal",
                            ticks=ticks)
    colorbar.ax.set_xticklabels([f"{t:+g}" if t else "0" for t in ticks], fontsize=7)
    colorbar.ax.tick_params(length=2, pad=1)
    fig.text(0.5, (strip - 4) / height, f"{what}: blue too dark, red too bright, saturating at \u00b1{limit:g}",
             ha="center", va="top", fontsize=7.5)
    canvas.draw()
    rgb = np.asarray(canvas.buffer_rgba(), dtype=np.float32)[..., :3] / 255.0
    if rgb.shape[:2] != (height, width):  # the canvas rounds inches to pixels; never by more than one
        padded = np.ones((height, width, 3), dtype=np.float32)
        rh, rw = min(height, rgb.shape[0]), min(width, rgb.shape[1])
        padded[:rh, :rw] = rgb[:rh, :rw]
        rgb = padded
    rgb[: k * h] = image  # the error pixels exactly as error_preview gives them
    return rgb


# -------------------------------------------------------------------------------- G-buffers


def save_gbuffer(gbuffer, folder, prefix: str = "gbuffer") -> list[Path]:
    """Write ``prefix.exr`` (depth, normal.X/Y/Z, mask, triangle_id) and depth/normal PNG previews.

    The intrinsics (and the scene width, if known) go into the EXR header. Returns the paths.
    """
    if not isinstance(gbuffer, GBuffer):
        raise ValueError(f"gbuffer must be a hbao_warp.GBuffer (the first argument; the folder is the second), "
                         f"got {type(gbuffer).__name__}")
    data = gbuffer.numpy()
    folder = Path(folder)
    attributes = {"intrinsics": [float(v) for v in gbuffer.intrinsics]}
    if gbuffer.scene_width is not None:
        attributes["sceneWidth"] = float(gbuffer.scene_width)
    channels = {name: data[name] for name in ("depth", "normal", "mask", "triangle_id")}
    return [
        write_exr(folder / f"{prefix}.exr", channels, attributes),
        write_png(folder / f"{prefix}_depth.png", depth_preview(data["depth"], data["mask"])),
        write_png(folder / f"{prefix}_normal.png", normal_preview(data["normal"], data["mask"])),
    ]


def load_gbuffer_exr(path) -> dict[str, np.ndarray]:
    """Read a G-buffer EXR written by ``save_gbuffer``.

    Returns depth (H, W) float32, normal (H, W, 3) float32, mask (H, W) bool, triangle_id (H, W)
    int32, intrinsics (4,) float64 and, if stored, scene_width () float64. Raises ``ValueError``
    if the file is unreadable or lacks one of the G-buffer channels.
    """
    data, header = _read_exr_file(path)
    missing = [n for n in ("depth", "normal", "mask", "triangle_id") if n not in data]
    if missing or "intrinsics" not in header:
        what = ", ".join(missing + ([] if "intrinsics" in header else ["intrinsics attribute"]))
        raise ValueError(f"path {str(path)!r} is not a G-buffer EXR: it lacks {what}")
    out = {
        "depth": data["depth"],
        "normal": data["normal"],
        "mask": data["mask"] > 0.5,
        "triangle_id": data["triangle_id"],
        "intrinsics": np.asarray(header["intrinsics"], dtype=np.float64),
    }
    if "sceneWidth" in header:
        out["scene_width"] = np.float64(header["sceneWidth"])
    return out
