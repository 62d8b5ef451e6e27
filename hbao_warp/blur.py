"""Smart blur: a separable cross-bilateral filter that removes the estimator's noise without
leaking ambient occlusion across depth edges."""

from __future__ import annotations

import math

import numpy as np
import warp as wp

from ._device import resolve_device
from .ao import _check_gbuffer, _on_device, covered_depth, finite_depth, output_array
from .raster import GBuffer

# No gradients are taken through these kernels: no backward code (half the compile time).
wp.set_module_options({"enable_backward": False})

LN2 = wp.constant(math.log(2.0))
MAX_BLUR_RADIUS = 32


@wp.func
def texel_depth(depth: wp.array2d(dtype=float), mask: wp.array2d(dtype=wp.bool), use_mask: int, i: int, j: int) -> float:
    """:func:`~hbao_warp.ao.covered_depth`, or for a packed depth (``use_mask`` 0) the same with
    the mask taken as everywhere True (the packed depth is 0 off it): one load a tap, not two."""
    if use_mask != 0:
        return covered_depth(depth, mask, i, j)
    return finite_depth(depth, i, j)


@wp.func
def bilateral_at(
    src: wp.array2d(dtype=float),
    depth: wp.array2d(dtype=float),
    mask: wp.array2d(dtype=wp.bool),
    use_mask: int,
    i: int,
    j: int,
    radius: int,
    inv_two_sigma_sq: float,
    sharpness: float,
    horizontal: int,
) -> float:
    """One 1-D pass at pixel (i, j): the weighted mean of ``src`` over covered neighbours with
    weights ``exp2(-r^2 / (2 sigma^2) - (sharpness * (z - z_c) / z_c)^2)``; 1 on background."""
    zc = texel_depth(depth, mask, use_mask, i, j)
    if zc == 0.0:
        return 1.0
    di = horizontal
    dj = 1 - horizontal
    sharpness_over_zc = sharpness / zc  # one division per pixel, not per tap
    total = float(0.0)
    weight_sum = float(0.0)
    for o in range(-radius, radius + 1):
        ii = i + o * di
        jj = j + o * dj
        z = texel_depth(depth, mask, use_mask, ii, jj)
        if z == 0.0:
            continue
        a = src[jj, ii]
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


@wp.kernel
def bilateral_pass_kernel(
    src: wp.array2d(dtype=float),
    depth: wp.array2d(dtype=float),
    mask: wp.array2d(dtype=wp.bool),
    radius: int,
    inv_two_sigma_sq: float,
    sharpness: float,
    horizontal: int,
    use_mask: int,
    out: wp.array2d(dtype=float),
):
    """One 1-D pass (:func:`bilateral_at`). ``use_mask`` 0: ``depth`` is packed (0 where there is
    no surface), so the mask is not read."""
    j, i = wp.tid()
    out[j, i] = bilateral_at(src, depth, mask, use_mask, i, j, radius, inv_two_sigma_sq, sharpness, horizontal)


_FAST: list = []


def blur_kernel(fast_math: bool = False) -> wp.Kernel:
    """:data:`bilateral_pass_kernel`, or its copy compiled with fast math (approximate exp and
    division on CUDA; its own module), which ``HBAOParams.fast_math`` selects."""
    if not fast_math:
        return bilateral_pass_kernel
    if not _FAST:
        _FAST.append(wp.kernel(bilateral_pass_kernel.func, module="unique",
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
    if passes == "horizontal":
        wp.launch(kernel, dim=shape, inputs=[ao, *args[:5], 1, args[5]], outputs=[out], device=dev)
        return out
    horizontal = output_array(scratch, shape, wp.float32, dev)
    wp.launch(kernel, dim=shape, inputs=[ao, *args[:5], 1, args[5]], outputs=[horizontal], device=dev)
    wp.launch(kernel, dim=shape, inputs=[horizontal, *args[:5], 0, args[5]], outputs=[out], device=dev)
    return out


def blur_pass_args(gbuffer: GBuffer, radius_px: int, sharpness: float, device) -> list:
    """``(depth, mask, radius, 1 / (2 sigma^2), sharpness, use_mask)``: what a pass takes besides
    its source, its direction and its output (checked by :func:`bilateral_blur`)."""
    sigma = 0.5 * (radius_px + 1)
    return [_on_device(gbuffer.depth, device), _on_device(gbuffer.mask, device), int(radius_px),
            1.0 / (2.0 * sigma * sigma), float(sharpness), 0 if gbuffer.depth_is_packed else 1]


def _check_blur_input(ao, shape, dev) -> wp.array:
    if isinstance(ao, np.ndarray):
        ao = wp.array(np.ascontiguousarray(ao, dtype=np.float32), dtype=wp.float32, device=dev)
    if not isinstance(ao, wp.array) or tuple(ao.shape) != shape or ao.dtype != wp.float32:
        raise ValueError(f"ao must be a float32 array of shape {shape} (the gbuffer's), got {getattr(ao, 'dtype', type(ao))} {getattr(ao, 'shape', '')}")
    return _on_device(ao, dev)
