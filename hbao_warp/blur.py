"""Smart blur: a separable cross-bilateral filter that removes the estimator's noise without
leaking ambient occlusion across depth edges."""

from __future__ import annotations

import math

import numpy as np
import warp as wp

from ._device import resolve_device
from ._memory import (ao_input, check_gbuffer, load_word, mask_words_fit, on_device, output_array, store_word,
                      word_byte_set, words_aligned)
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
    (``grid_stride=False``, a thread per pixel): an address is one multiply-add, a tap's loads are
    in flight before its tests, and the prologue keeps no loop counter. Against the 2-D kernel,
    on CUDA the values moved by at most 1.8e-7 (at 380 of 8.3M pixels, rounding), on the CPU not
    at all; the grid-stride loop alone does not change them."""
    t = wp.tid()
    out[t] = bilateral_at(src, depth, mask, use_mask, t, width, height, radius, inv_two_sigma_sq, sharpness,
                          horizontal)


# ---------------------------------------------------------------------------------------------
# A mask word a thread: four pixels of a row

@wp.func
def lane_centre(mask_word: int, lane: int, use_mask: int, z: float) -> float:
    """A lane's centre depth as :func:`bilateral_at` takes it; 0 where the pixel is 1 on output."""
    zc = z
    if use_mask != 0 and not word_byte_set(mask_word, lane):
        zc = 0.0
    if not (wp.isfinite(zc) and zc > 0.0):
        zc = 0.0
    return zc


@wp.func
def lane_tap(acc: wp.vec2, zc: float, sharpness_over_zc: float, z: float, a: float, usable: bool, r: float,
             inv_two_sigma_sq: float) -> wp.vec2:
    """One tap of :func:`bilateral_at` for one lane: ``acc = (sum of w a, sum of w)``."""
    if zc > 0.0 and usable:
        dz = (z - zc) * sharpness_over_zc
        w = wp.exp(-LN2 * (r * r * inv_two_sigma_sq + dz * dz))
        return wp.vec2(acc[0] + w * a, acc[1] + w)
    return acc


@wp.func
def lane_value(acc: wp.vec2, zc: float) -> float:
    if zc > 0.0 and acc[1] > 0.0:
        return acc[0] / acc[1]
    return 1.0


@wp.func
def tap_usable(z: float, a: float) -> bool:
    return wp.isfinite(z) and z > 0.0 and wp.isfinite(a)


@wp.struct
class WordCentres:
    """What the four lanes of a word thread share before its taps (:func:`word_centres`)."""

    m: int  # the mask word (every byte set where no mask is read); 0: nothing to blur
    z: wp.vec4  # each lane's centre depth, 0 where its pixel comes out 1
    s: wp.vec4  # sharpness / z, 0 there


@wp.func
def word_centres(mask_ptr: wp.uint64, depth_ptr: wp.uint64, w: int, use_mask: int, sharpness: float) -> WordCentres:
    """Word ``w``'s mask word, then (not for a word of background: its depths are not loaded) its
    four centre depths with one 16-byte load; ``m`` 0 where no lane has a usable centre."""
    c = WordCentres()
    c.m = int(0x01010101)
    if use_mask != 0:
        masks = wp.array(ptr=mask_ptr, shape=(w + 1,), dtype=wp.int32)
        c.m = masks[w]
        if c.m == 0:
            return c
    centre = load_word(depth_ptr, w)
    c.z = wp.vec4(lane_centre(c.m, 0, use_mask, centre[0]), lane_centre(c.m, 1, use_mask, centre[1]),
                  lane_centre(c.m, 2, use_mask, centre[2]), lane_centre(c.m, 3, use_mask, centre[3]))
    if c.z[0] == 0.0 and c.z[1] == 0.0 and c.z[2] == 0.0 and c.z[3] == 0.0:
        c.m = 0
        return c
    c.s = wp.vec4(wp.where(c.z[0] > 0.0, sharpness / c.z[0], 0.0), wp.where(c.z[1] > 0.0, sharpness / c.z[1], 0.0),
                  wp.where(c.z[2] > 0.0, sharpness / c.z[2], 0.0), wp.where(c.z[3] > 0.0, sharpness / c.z[3], 0.0))
    return c


@wp.kernel(grid_stride=False)
def bilateral_words_horizontal_kernel(
    src_ptr: wp.uint64,
    depth_ptr: wp.uint64,
    mask_ptr: wp.uint64,
    width: int,
    height: int,
    radius: int,
    inv_two_sigma_sq: float,
    sharpness: float,
    use_mask: int,
    out_ptr: wp.uint64,
):
    """The horizontal pass of :data:`bilateral_pass_kernel` a mask word a thread (pixels 4 w ..
    4 w + 3 of a row, ``W`` a multiple of 4, the float buffers 16-byte aligned): a word of
    background writes its four 1s with one store, and each of the 2 r + 4 texels the four pixels
    span is read once, where pixel by pixel 4 (2 r + 1) were. Each lane adds its taps in the
    per-pixel kernel's order, with its arithmetic: the same values bit for bit."""
    w = wp.tid()
    n = width * height
    src = wp.array(ptr=src_ptr, shape=(n,), dtype=float)
    depth = wp.array(ptr=depth_ptr, shape=(n,), dtype=float)
    mask = wp.array(ptr=mask_ptr, shape=(n,), dtype=wp.bool)
    c = word_centres(mask_ptr, depth_ptr, w, use_mask, sharpness)
    if c.m == 0:
        store_word(out_ptr, w, 1.0, 1.0, 1.0, 1.0)
        return
    t0 = 4 * w
    j = t0 / width
    i0 = t0 - j * width
    row = t0 - i0
    acc0 = wp.vec2(0.0)
    acc1 = wp.vec2(0.0)
    acc2 = wp.vec2(0.0)
    acc3 = wp.vec2(0.0)
    # Texel q lies o = q - i0 - lane from a lane's pixel: a tap of it where |o| <= radius.
    for q in range(wp.max(i0 - radius, 0), wp.min(i0 + 3 + radius, width - 1) + 1):
        k = row + q
        z = depth[k]
        a = src[k]
        usable = tap_usable(z, a)
        if use_mask != 0:
            usable = usable and mask[k]
        o = q - i0
        if o <= radius:
            acc0 = lane_tap(acc0, c.z[0], c.s[0], z, a, usable, float(o), inv_two_sigma_sq)
        if o - 1 >= -radius and o - 1 <= radius:
            acc1 = lane_tap(acc1, c.z[1], c.s[1], z, a, usable, float(o - 1), inv_two_sigma_sq)
        if o - 2 >= -radius and o - 2 <= radius:
            acc2 = lane_tap(acc2, c.z[2], c.s[2], z, a, usable, float(o - 2), inv_two_sigma_sq)
        if o - 3 >= -radius:
            acc3 = lane_tap(acc3, c.z[3], c.s[3], z, a, usable, float(o - 3), inv_two_sigma_sq)
    store_word(out_ptr, w, lane_value(acc0, c.z[0]), lane_value(acc1, c.z[1]), lane_value(acc2, c.z[2]),
               lane_value(acc3, c.z[3]))


@wp.kernel(grid_stride=False)
def bilateral_words_vertical_kernel(
    src_ptr: wp.uint64,
    depth_ptr: wp.uint64,
    mask_ptr: wp.uint64,
    width: int,
    height: int,
    radius: int,
    inv_two_sigma_sq: float,
    sharpness: float,
    use_mask: int,
    out_ptr: wp.uint64,
):
    """The vertical pass of :data:`bilateral_pass_kernel` a mask word a thread (as
    :data:`bilateral_words_horizontal_kernel`): the four columns' taps of a row are one 16-byte
    load of the source, one of the depth and one mask word, where pixel by pixel they were
    twelve loads. The same values bit for bit."""
    w = wp.tid()
    row_words = width / 4
    masks = wp.array(ptr=mask_ptr, shape=(row_words * height,), dtype=wp.int32)
    c = word_centres(mask_ptr, depth_ptr, w, use_mask, sharpness)
    if c.m == 0:
        store_word(out_ptr, w, 1.0, 1.0, 1.0, 1.0)
        return
    j = w / row_words
    acc0 = wp.vec2(0.0)
    acc1 = wp.vec2(0.0)
    acc2 = wp.vec2(0.0)
    acc3 = wp.vec2(0.0)
    for o in range(wp.max(-radius, -j), wp.min(radius, height - 1 - j) + 1):
        k = w + o * row_words
        z = load_word(depth_ptr, k)
        a = load_word(src_ptr, k)
        mt = int(0x01010101)  # every byte set: no mask
        if use_mask != 0:
            mt = masks[k]
        r = float(o)
        acc0 = lane_tap(acc0, c.z[0], c.s[0], z[0], a[0], tap_usable(z[0], a[0]) and word_byte_set(mt, 0), r,
                        inv_two_sigma_sq)
        acc1 = lane_tap(acc1, c.z[1], c.s[1], z[1], a[1], tap_usable(z[1], a[1]) and word_byte_set(mt, 1), r,
                        inv_two_sigma_sq)
        acc2 = lane_tap(acc2, c.z[2], c.s[2], z[2], a[2], tap_usable(z[2], a[2]) and word_byte_set(mt, 2), r,
                        inv_two_sigma_sq)
        acc3 = lane_tap(acc3, c.z[3], c.s[3], z[3], a[3], tap_usable(z[3], a[3]) and word_byte_set(mt, 3), r,
                        inv_two_sigma_sq)
    store_word(out_ptr, w, lane_value(acc0, c.z[0]), lane_value(acc1, c.z[1]), lane_value(acc2, c.z[2]),
               lane_value(acc3, c.z[3]))


# The smallest image (in pixels) at which each pass takes a word a thread on CUDA. A word thread
# does four pixels' taps in turn: where a frame has few threads, that latency is not hidden, so
# smaller images take a thread a pixel. On the CPU (one thread) words are faster at any size.
WORD_MIN_PIXELS = {"horizontal": 3840 * 2160, "vertical": 1920 * 1080}

_FAST: dict = {}


def blur_kernel(fast_math: bool = False, layout: str = "pixels", horizontal: bool = True) -> wp.Kernel:
    """:data:`bilateral_pass_kernel` (``layout="pixels"``, either direction) or the word kernel
    of the direction (``"words"``), or its copy compiled with fast math (approximate exp and
    division on CUDA; its own module), which ``HBAOParams.fast_math`` selects."""
    if layout == "pixels":
        kernel = bilateral_pass_kernel
    else:
        kernel = bilateral_words_horizontal_kernel if horizontal else bilateral_words_vertical_kernel
    if not fast_math:
        return kernel
    if kernel.key not in _FAST:
        _FAST[kernel.key] = wp.kernel(kernel.func, module="unique", grid_stride=False,
                                      module_options={"fast_math": True, "enable_backward": False})
    return _FAST[kernel.key]


def words_fit(width: int, buffers, mask, use_mask: bool) -> bool:
    """Whether a pass can take a word a thread: the width a multiple of 4, the float ``buffers``
    contiguous and 16-byte aligned, the mask (if read) contiguous and 4-byte aligned."""
    return width % 4 == 0 and words_aligned(*buffers) and (not use_mask or mask_words_fit(width, mask))


def pass_layout(layout: str, n_pixels: int, device, horizontal: bool) -> str:
    """``"words"`` or ``"pixels"`` for a pass of ``layout`` ("auto": words on the CPU, and on
    CUDA from :data:`WORD_MIN_PIXELS` up)."""
    if layout != "auto":
        return layout
    if not device.is_cuda:
        return "words"
    return "words" if n_pixels >= WORD_MIN_PIXELS["horizontal" if horizontal else "vertical"] else "pixels"


LAYOUTS = ("auto", "pixels", "words")


def launch_pass(src: wp.array, args: list, horizontal: bool, out: wp.array, fast_math: bool, layout: str, device):
    """One pass from flat ``src`` into flat ``out`` (``args`` from :func:`blur_pass_args`), a
    pixel or a word a thread as ``layout`` says ("words" falls back to pixels where the buffers
    do not fit, :func:`words_fit`; "auto" as :func:`pass_layout`)."""
    depth, mask, width, height = args[0], args[1], args[2], args[3]
    n = width * height
    chosen = pass_layout(layout, n, device, horizontal)
    if chosen == "words" and words_fit(width, (src, depth, out), mask, bool(args[7])):
        wp.launch(blur_kernel(fast_math, "words", horizontal), dim=n // 4,
                  inputs=[wp.uint64(src.ptr), wp.uint64(depth.ptr), wp.uint64(mask.ptr), *args[2:8], wp.uint64(out.ptr)],
                  device=device)
        return "words"
    wp.launch(blur_kernel(fast_math), dim=n, inputs=[src, *args[:7], int(horizontal), args[7]], outputs=[out],
              device=device)
    return "pixels"


def bilateral_blur(
    ao, gbuffer: GBuffer, radius_px: int, sharpness: float, device=None, out: wp.array | None = None,
    scratch: wp.array | None = None, fast_math: bool = False, layout: str = "auto",
) -> wp.array:
    """Cross-bilateral blur of ``ao`` ((H, W) float32 Warp or numpy array) guided by the G-buffer depth.

    Two 1-D passes (horizontal, then vertical) of half-width ``radius_px`` in [0, 32] pixels, with a
    Gaussian of sigma ``(radius_px + 1) / 2`` in pixel distance and a depth term whose ``sharpness``
    (>= 0) scales the relative depth difference, so nothing bleeds across a depth edge. Only
    covered pixels contribute; background pixels come out exactly 1. ``radius_px`` 0 copies.
    ``out`` and ``scratch`` (the horizontal pass) may be preallocated (H, W) float32 arrays.
    ``fast_math`` uses the fast-math copy of the kernel (:func:`blur_kernel`). A packed G-buffer
    (``gbuffer.depth_is_packed``) is read without its mask. ``layout`` picks the kernels:
    "pixels" a thread a pixel, "words" a thread per four pixels of a row (where the width is a
    multiple of 4 and the buffers are aligned, else pixels), "auto" by the image's size
    (:data:`WORD_MIN_PIXELS`); every choice gives the same values.
    """
    shape, dev, ao = checked_blur_input(ao, gbuffer, radius_px, sharpness, device)
    if radius_px == 0:
        return wp.clone(ao)
    if layout not in LAYOUTS:
        raise ValueError(f"layout must be one of {LAYOUTS}, got {layout!r}")
    args = blur_pass_args(gbuffer, radius_px, sharpness, dev)
    out = output_array(out, shape, wp.float32, dev)
    fast_math = bool(fast_math)
    out_flat = flat(out, "out")  # checked before anything is launched
    horizontal = flat(output_array(scratch, shape, wp.float32, dev), "scratch")
    launch_pass(flat(ao), args, True, horizontal, fast_math, layout, dev)
    launch_pass(horizontal, args, False, out_flat, fast_math, layout, dev)
    return out


def checked_blur_input(ao, gbuffer: GBuffer, radius_px: int, sharpness: float, device):
    """``(shape, device, ao)`` for a blur of ``ao`` over ``gbuffer``: the arguments of
    :func:`bilateral_blur` checked (``ao`` a float32 array of the G-buffer's shape, numpy or Warp,
    on the device), so that a bad one raises before anything is launched."""
    shape = check_gbuffer(gbuffer)
    if isinstance(radius_px, bool) or not isinstance(radius_px, (int, np.integer)) or not 0 <= radius_px <= MAX_BLUR_RADIUS:
        raise ValueError(f"radius_px must be an integer in [0, {MAX_BLUR_RADIUS}], got {radius_px!r}")
    ok = isinstance(sharpness, (int, float, np.floating)) and not isinstance(sharpness, bool)
    if not (ok and math.isfinite(sharpness) and sharpness >= 0):
        raise ValueError(f"sharpness must be a finite number >= 0, got {sharpness!r}")
    dev = gbuffer.device if device is None else resolve_device(device)
    return shape, dev, ao_input(ao, gbuffer, dev)


def blur_pass_args(gbuffer: GBuffer, radius_px: int, sharpness: float, device) -> list:
    """``(depth, mask, width, height, radius, 1 / (2 sigma^2), sharpness, use_mask)``, the first
    two flat: what a pass takes besides its source, its direction and its output (checked by
    :func:`bilateral_blur`)."""
    sigma = 0.5 * (radius_px + 1)
    height, width = gbuffer.depth.shape
    return [flat(on_device(gbuffer.depth, device)), flat(on_device(gbuffer.mask, device)), int(width), int(height),
            int(radius_px), 1.0 / (2.0 * sigma * sigma), float(sharpness), 0 if gbuffer.depth_is_packed else 1]


def flat(a: wp.array, output: str | None = None) -> wp.array:
    """The 1-D view of (H, W) array ``a`` that the pass kernels take: of a contiguous copy where an
    input is not contiguous; an output named ``output`` must be contiguous (its view is written)."""
    if a.is_contiguous:
        return a.flatten()
    if output is not None:
        raise ValueError(f"{output} must be a contiguous array")
    return wp.clone(a).flatten()
