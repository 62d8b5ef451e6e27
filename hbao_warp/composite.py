"""Final compositing: ambient visibility as the ambient term of a one-light diffuse shading."""

from __future__ import annotations

import math

import numpy as np
import warp as wp

from ._device import resolve_device
from ._memory import ao_input, check_gbuffer, on_device, output_array
from .ao.api import AOResult
from .blur import bilateral_at, blur_pass_args, checked_blur_input, flat, launch_pass
from .raster import GBuffer

# No gradients are taken through these kernels: no backward code (half the compile time).
wp.set_module_options({"enable_backward": False})

DEFAULT_LIGHT_DIR = tuple(np.array([-0.4, 0.7, 0.6]) / np.linalg.norm([-0.4, 0.7, 0.6]))
SKY = (0.62, 0.74, 0.88)


@wp.func
def shade(a: float, covered: bool, n: wp.vec3, light: wp.vec3, albedo: wp.vec3, ambient: float, diffuse: float,
          background: wp.vec3) -> wp.vec3:
    """``albedo * (ambient * A + diffuse * max(0, N.L))`` clipped to [0, 1] for a covered pixel of
    visibility ``a`` (not finite counts as 1) and normal ``n`` (any length); ``background`` if not."""
    if not covered:
        return background
    if not wp.isfinite(a):
        a = 1.0
    n_dot_l = float(0.0)
    length = wp.length(n)
    if wp.isfinite(length) and length > 1.0e-6:
        n_dot_l = wp.max(wp.dot(n, light) / length, 0.0)
    c = albedo * (ambient * wp.clamp(a, 0.0, 1.0) + diffuse * n_dot_l)
    return wp.vec3(wp.clamp(c[0], 0.0, 1.0), wp.clamp(c[1], 0.0, 1.0), wp.clamp(c[2], 0.0, 1.0))


@wp.kernel(grid_stride=False)
def composite_kernel(
    ao: wp.array(dtype=float),
    normal: wp.array(dtype=wp.vec3),
    mask: wp.array(dtype=wp.bool),
    light: wp.vec3,
    albedo: wp.vec3,
    ambient: float,
    diffuse: float,
    background: wp.vec3,
    out: wp.array(dtype=wp.vec3),
):
    """Launched 1-D over the H W pixels of flat buffers (:func:`~hbao_warp.blur.flat`), as the
    blur's passes: a 2-D index costs 64-bit address arithmetic a load."""
    t = wp.tid()
    covered = mask[t]
    a = float(1.0)
    n = wp.vec3(0.0)
    if covered:  # background pixels' AO and normal are never read
        a = ao[t]
        n = normal[t]
    out[t] = shade(a, covered, n, light, albedo, ambient, diffuse, background)


@wp.kernel(grid_stride=False)
def blur_composite_kernel(
    horizontal: wp.array(dtype=float),
    depth: wp.array(dtype=float),
    mask: wp.array(dtype=wp.bool),
    width: int,
    height: int,
    radius: int,
    inv_two_sigma_sq: float,
    sharpness: float,
    use_mask: int,
    normal: wp.array(dtype=wp.vec3),
    light: wp.vec3,
    albedo: wp.vec3,
    ambient: float,
    diffuse: float,
    background: wp.vec3,
    blurred: wp.array(dtype=float),
    out: wp.array(dtype=wp.vec3),
):
    """The blur's vertical pass and the composite in one launch: the blurred visibility is shaded
    while it is in a register (and stored), instead of being written and read back by a second
    pass. The same values as :func:`~hbao_warp.blur.bilateral_blur` then :func:`composite`.
    Launched 1-D over the H W pixels of flat buffers, as the blur's passes."""
    t = wp.tid()
    a = bilateral_at(horizontal, depth, mask, use_mask, t, width, height, radius, inv_two_sigma_sq, sharpness, 0)
    blurred[t] = a
    covered = mask[t]
    n = wp.vec3(0.0)
    if covered:
        n = normal[t]
    out[t] = shade(a, covered, n, light, albedo, ambient, diffuse, background)


def _colour(name: str, value, lo=0.0, hi=math.inf) -> np.ndarray:
    arr = np.asarray(value, dtype=np.float64).reshape(-1)
    if arr.size == 1:
        arr = np.repeat(arr, 3)
    if arr.shape != (3,) or not np.all(np.isfinite(arr)) or np.any(arr < lo) or np.any(arr > hi):
        raise ValueError(f"{name} must be a number or 3 numbers in [{lo}, {hi}], got {value!r}")
    return arr


def _scalar(name: str, value) -> float:
    ok = isinstance(value, (int, float, np.floating)) and not isinstance(value, bool)
    if not (ok and math.isfinite(value) and value >= 0):
        raise ValueError(f"{name} must be a finite number >= 0, got {value!r}")
    return float(value)


def composite(
    ao,
    gbuffer: GBuffer,
    light_dir_view=DEFAULT_LIGHT_DIR,
    albedo=0.8,
    ambient: float = 0.6,
    diffuse: float = 0.6,
    background=SKY,
    device=None,
    out: wp.array | None = None,
) -> wp.array:
    """Shade every covered pixel as ``albedo * (ambient * A + diffuse * max(0, N.L))``, clipped to [0, 1].

    ``ao`` is an (H, W) float32 Warp or numpy array of ambient visibility, or an :class:`AOResult`
    (its blurred array is used). ``light_dir_view`` is the direction towards the light in view
    space (normalised here); ``albedo`` and ``background`` are a number or an RGB triple in
    [0, 1]; ``ambient`` and ``diffuse`` are >= 0. Background pixels get ``background``.
    Returns an (H, W) ``wp.vec3`` array.
    """
    shape = check_gbuffer(gbuffer)
    dev = gbuffer.device if device is None else resolve_device(device)
    if isinstance(ao, AOResult):
        ao = ao.blurred
    ao = ao_input(ao, gbuffer, dev)
    shading = shading_args(light_dir_view, albedo, ambient, diffuse, background)
    out = output_array(out, shape, wp.vec3, dev)
    out_flat = flat(out, "out")  # checked before anything is launched
    wp.launch(composite_kernel, dim=shape[0] * shape[1],
              inputs=[flat(ao), flat(on_device(gbuffer.normal, dev)), flat(on_device(gbuffer.mask, dev)),
                      *shading],
              outputs=[out_flat], device=dev)
    return out


def shading_args(light_dir_view=DEFAULT_LIGHT_DIR, albedo=0.8, ambient: float = 0.6, diffuse: float = 0.6,
                 background=SKY) -> list:
    """The checked ``(light, albedo, ambient, diffuse, background)`` of :func:`composite` as kernel
    arguments (the light normalised)."""
    light = np.asarray(light_dir_view, dtype=np.float64).reshape(-1)
    if light.shape != (3,) or not np.all(np.isfinite(light)) or np.linalg.norm(light) == 0.0:
        raise ValueError(f"light_dir_view must be 3 finite numbers, not all zero, got {light_dir_view!r}")
    light = light / np.linalg.norm(light)
    return [wp.vec3(*light), wp.vec3(*_colour("albedo", albedo, 0.0, 1.0)), _scalar("ambient", ambient),
            _scalar("diffuse", diffuse), wp.vec3(*_colour("background", background, 0.0, 1.0))]


_FAST: list = []


def fused_kernel(fast_math: bool = False) -> wp.Kernel:
    """:data:`blur_composite_kernel`, or its copy compiled with fast math (its own module), as
    :func:`~hbao_warp.blur.blur_kernel` does for the blur."""
    if not fast_math:
        return blur_composite_kernel
    if not _FAST:
        _FAST.append(wp.kernel(blur_composite_kernel.func, module="unique", grid_stride=False,
                               module_options={"fast_math": True, "enable_backward": False}))
    return _FAST[0]


def blur_composite(ao, gbuffer: GBuffer, radius_px: int, sharpness: float, blurred: wp.array, scratch: wp.array,
                   out: wp.array, device=None, fast_math: bool = False, **shading) -> wp.array:
    """:func:`~hbao_warp.blur.bilateral_blur` of ``ao`` into ``blurred`` (``scratch`` holding the
    horizontal pass), then :func:`composite` into ``out``, with the vertical pass and the shading
    in one launch (:data:`blur_composite_kernel`); the same values as the two calls. ``radius_px``
    >= 1; ``shading`` takes :func:`composite`'s keywords. ``fast_math`` compiles both launches with
    fast math, as the blur's does. Returns ``out``."""
    if isinstance(radius_px, bool) or not isinstance(radius_px, (int, np.integer)) or radius_px < 1:
        raise ValueError(f"radius_px must be an integer >= 1 (0 is a copy: use bilateral_blur, then composite), got {radius_px!r}")
    shape, dev, ao = checked_blur_input(ao, gbuffer, int(radius_px), sharpness, device)
    for name, arr, dtype in (("blurred", blurred, wp.float32), ("scratch", scratch, wp.float32), ("out", out, wp.vec3)):
        if not isinstance(arr, wp.array) or tuple(arr.shape) != shape or arr.dtype != dtype:
            raise ValueError(f"{name} must be a preallocated {shape} array of {dtype.__name__}")
    args = shading_args(**shading)
    horizontal = flat(scratch, "scratch")
    outputs = [flat(blurred, "blurred"), flat(out, "out")]  # checked before anything is launched
    # The horizontal pass, then the vertical one fused with the shading.
    pass_args = blur_pass_args(gbuffer, int(radius_px), sharpness, dev)
    launch_pass(flat(ao), pass_args, True, horizontal, bool(fast_math), "auto", dev)
    wp.launch(fused_kernel(bool(fast_math)), dim=shape[0] * shape[1],
              inputs=[horizontal, *pass_args, flat(on_device(gbuffer.normal, dev)), *args],
              outputs=outputs, device=dev)
    return out


def to_numpy_rgb(image: wp.array, as_uint8: bool = False) -> np.ndarray:
    """Host copy of a composited (H, W) vec3 image: float32 (H, W, 3) in [0, 1], or uint8 if asked."""
    if not isinstance(image, wp.array) or image.ndim != 2 or image.dtype != wp.vec3:
        raise ValueError(f"image must be an (H, W) wp.vec3 array, got {getattr(image, 'dtype', type(image))}")
    rgb = image.numpy().astype(np.float32).reshape(image.shape[0], image.shape[1], 3)
    if as_uint8:
        return np.round(np.clip(rgb, 0.0, 1.0) * 255.0).astype(np.uint8)
    return rgb
