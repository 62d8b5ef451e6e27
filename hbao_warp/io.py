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

from pathlib import Path
from typing import TYPE_CHECKING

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
    folder is created if needed. Raises ``ValueError`` if the arrays do not share one (H, W).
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
    path.parent.mkdir(parents=True, exist_ok=True)
    with OpenEXR.File(header, planes) as exr:
        exr.write(str(path))
    return path


def _open_exr(path) -> "OpenEXR.File":
    path = Path(path)
    if not path.is_file():
        raise ValueError(f"path {str(path)!r} is not an existing EXR file")
    try:
        # separate_channels keeps every channel on its own; we regroup them ourselves so that
        # X/Y/Z vectors come back the same way as R/G/B colours.
        import OpenEXR

        return OpenEXR.File(str(path), separate_channels=True)
    except Exception as exc:  # OpenEXR raises RuntimeError for unreadable files
        raise ValueError(f"path {str(path)!r} is not a readable EXR file: {exc}") from exc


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
    with _open_exr(path) as exr:
        return _channels_of(exr)


# --------------------------------------------------------------------------------------- PNG


def write_png(path, image, vmin=None, vmax=None, cmap=None) -> Path:
    """Write an (H, W) grayscale or (H, W, 3) RGB image as an 8-bit RGB PNG; return its path.

    Values are mapped from [vmin, vmax] (default [0, 1]) to [0, 1] and clipped. ``cmap`` (a
    matplotlib colormap name) colours a grayscale image; without it the image is grey.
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
    path.parent.mkdir(parents=True, exist_ok=True)
    _matplotlib().image.imsave(path, rgb8, format="png")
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
    with _open_exr(path) as exr:
        data = _channels_of(exr)
        header = dict(exr.header())  # the File's own dict is emptied when it closes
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
