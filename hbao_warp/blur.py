"""Smart blur: a separable cross-bilateral filter that removes the estimator's noise without
leaking ambient occlusion across depth edges."""

from __future__ import annotations

import math

import numpy as np
import warp as wp

from ._device import resolve_device
from .ao import _check_gbuffer, _on_device, output_array
from .raster import GBuffer

# No gradients are taken through these kernels: no backward code (half the compile time).
wp.set_module_options({"enable_backward": False})

LN2 = wp.constant(math.log(2.0))
MAX_BLUR_RADIUS = 32


@wp.func
def bilateral_at(
    src: wp.array(dtype=float),
    depth: wp.array(dtype=float),
    mask: wp.array(dtype=wp.bool),
    use_mask: int,
    t: int,
    width: int,
    height: int,
    radius: int,
    inv_two_sigma_sq: float,
    sharpness: float,
    horizontal: int,
) -> float:
    """One 1-D pass at pixel ``t`` (row-major) of the flat (H W) buffers: the weighted mean of
    ``src`` over covered neighbours with weights ``exp2(-r^2 / (2 sigma^2) - (sharpness * (z -
    z_c) / z_c)^2)``; 1 on background. ``use_mask`` 0: ``depth`` is packed (0 where there is no
    surface), so the mask is not read.

    Flat buffers, because a 2-D index costs 64-bit address arithmetic a load; the taps' range is
    clipped to the image once, so a tap tests no bounds, and its depth and value are loaded
    before their tests (the next taps' loads need not wait on them)."""
    j = t / width
    i = t - j * width
    zc = float(0.0)
    if use_mask == 0 or mask[t]:
        zc = depth[t]
    if not (wp.isfinite(zc) and zc > 0.0):
        return 1.0
    stride = width
    position = j
    extent = height
    if horizontal != 0:
        stride = 1
        position = i
        extent = width
    first = wp.max(-radius, -position)
    last = wp.min(radius, extent - 1 - position)
    sharpness_over_zc = sharpness / zc  # one division per pixel, not per tap
    total = float(0.0)
    weight_sum = float(0.0)
    for o in range(first, last + 1):
        k = t + o * stride
        z = depth[k]
        a = src[k]
        if use_mask != 0:
            if not mask[k]:
                continue
        if not (wp.isfinite(z) and z > 0.0):
            continue
        if not wp.isfinite(a):
            continue
        dz = (z - zc) * sharpness_over_zc
        r = float(o)
        w = wp.exp(-LN2 * (r * r * inv_two_sigma_sq + dz * dz))
        total += w * a
        weight_sum += w
    if weight_sum > 0.0:
        return total / weight_sum
    return 1.0


@wp.kernel(grid_stride=False)
def bilateral_pass_kernel(
    src: wp.array(dtype=float),
    depth: wp.array(dtype=float),
    mask: wp.array(dtype=wp.bool),
    width: int,
    height: int,
    radius: int,
    inv_two_sigma_sq: float,
    sharpness: float,
    horizontal: int,
    use_mask: int,
    out: wp.array(dtype=float),
):
    """One 1-D pass (:func:`bilateral_at`), launched 1-D over the H W pixels of flat buffers.

    Flat buffers, the taps clipped once, their loads before their tests, and no grid-stride loop
    (``grid_stride=False``, a thread per pixel): on an H100 with the Dragon, both passes 0.1005 ms
    at 4K against 0.158 for the 2-D kernel (IEEE 0.101 against 0.163), 0.0129 against 0.0206 at
    800x600; on CUDA the values moved by at most 1.8e-7 (at 380 of 8.3M pixels, rounding), on the
    CPU not at all; the grid-stride loop alone is worth 0.1066 against 0.1005, the same bits."""
    t = wp.tid()
    out[t] = bilateral_at(src, depth, mask, use_mask, t, width, height, radius, inv_two_sigma_sq, sharpness,
                          horizontal)


_FAST: list = []


def blur_kernel(fast_math: bool = False) -> wp.Kernel:
    """:data:`bilateral_pass_kernel`, or its copy compiled with fast math (approximate exp and
    division on CUDA; its own module), which ``HBAOParams.fast_math`` selects."""
    if not fast_math:
        return bilateral_pass_kernel
    if not _FAST:
        _FAST.append(wp.kernel(bilateral_pass_kernel.func, module="unique", grid_stride=False,
                               module_options={"fast_math": True, "enable_backward": False}))
    return _FAST[0]


def bilateral_blur(
    ao, gbuffer: GBuffer, radius_px: int, sharpness: float, device=None, out: wp.array | None = None,
    scratch: wp.array | None = None, fast_math: bool = False, passes: str = "both",
) -> wp.array:
    """Cross-bilateral blur of ``ao`` ((H, W) float32 Warp or numpy array) guided by the G-buffer depth.

    Two 1-D passes (horizontal, then vertical) of half-width ``radius_px`` in [0, 32] pixels, with a
    Gaussian of sigma ``(radius_px + 1) / 2`` in pixel distance and a depth term whose ``sharpness``
    (>= 0) scales the relative depth difference, so nothing bleeds across a depth edge. Only
    covered pixels contribute; background pixels come out exactly 1. ``radius_px`` 0 copies.
    ``out`` and ``scratch`` (the horizontal pass) may be preallocated (H, W) float32 arrays.
    ``fast_math`` uses the fast-math copy of the kernel (:func:`blur_kernel`). A packed G-buffer
    (``gbuffer.depth_is_packed``) is read without its mask. ``passes="horizontal"`` runs the first
    pass only, into ``out`` (:func:`~hbao_warp.composite.blur_composite` fuses the second).
    """
    shape = _check_gbuffer(gbuffer)
    if isinstance(radius_px, bool) or not isinstance(radius_px, (int, np.integer)) or not 0 <= radius_px <= MAX_BLUR_RADIUS:
        raise ValueError(f"radius_px must be an integer in [0, {MAX_BLUR_RADIUS}], got {radius_px!r}")
    ok = isinstance(sharpness, (int, float, np.floating)) and not isinstance(sharpness, bool)
    if not (ok and math.isfinite(sharpness) and sharpness >= 0):
        raise ValueError(f"sharpness must be a finite number >= 0, got {sharpness!r}")
    dev = gbuffer.device if device is None else resolve_device(device)
    ao = _check_blur_input(ao, shape, dev)
    if radius_px == 0:
        return wp.clone(ao)
    if passes not in ("both", "horizontal"):
        raise ValueError(f"passes must be 'both' or 'horizontal', got {passes!r}")
    args = blur_pass_args(gbuffer, radius_px, sharpness, dev)
    out = output_array(out, shape, wp.float32, dev)
    kernel = blur_kernel(bool(fast_math))
    n = shape[0] * shape[1]
    out_flat = flat(out, "out")  # checked before anything is launched
    if passes == "horizontal":
        wp.launch(kernel, dim=n, inputs=[flat(ao), *args[:7], 1, args[7]], outputs=[out_flat], device=dev)
        return out
    horizontal = flat(output_array(scratch, shape, wp.float32, dev), "scratch")
    wp.launch(kernel, dim=n, inputs=[flat(ao), *args[:7], 1, args[7]], outputs=[horizontal], device=dev)
    wp.launch(kernel, dim=n, inputs=[horizontal, *args[:7], 0, args[7]], outputs=[out_flat], device=dev)
    return out


def blur_pass_args(gbuffer: GBuffer, radius_px: int, sharpness: float, device) -> list:
    """``(depth, mask, width, height, radius, 1 / (2 sigma^2), sharpness, use_mask)``, the first
    two flat: what a pass takes besides its source, its direction and its output (checked by
    :func:`bilateral_blur`)."""
    sigma = 0.5 * (radius_px + 1)
    height, width = gbuffer.depth.shape
    return [flat(_on_device(gbuffer.depth, device)), flat(_on_device(gbuffer.mask, device)), int(width), int(height),
            int(radius_px), 1.0 / (2.0 * sigma * sigma), float(sharpness), 0 if gbuffer.depth_is_packed else 1]


def flat(a: wp.array, output: str | None = None) -> wp.array:
    """The 1-D view of (H, W) array ``a`` that the pass kernels take: of a contiguous copy where an
    input is not contiguous; an output named ``output`` must be contiguous (its view is written)."""
    if a.is_contiguous:
        return a.flatten()
    if output is not None:
        raise ValueError(f"{output} must be a contiguous array")
    return wp.clone(a).flatten()


def _check_blur_input(ao, shape, dev) -> wp.array:
    if isinstance(ao, np.ndarray):
        ao = wp.array(np.ascontiguousarray(ao, dtype=np.float32), dtype=wp.float32, device=dev)
    if not isinstance(ao, wp.array) or tuple(ao.shape) != shape or ao.dtype != wp.float32:
        raise ValueError(f"ao must be a float32 array of shape {shape} (the gbuffer's), got {getattr(ao, 'dtype', type(ao))} {getattr(ao, 'shape', '')}")
    return _on_device(ao, dev)
