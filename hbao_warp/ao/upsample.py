"""Half-resolution AO: downsample depth and normals by 2, estimate there, upsample with depth-aware
weights (the seed's "downscaled ND buffers").

Downsampling. Half-resolution texel (x, y) covers the full-resolution pixels (2x + a, 2y + b),
a, b in {0, 1}, and its centre is the corner they share, full-resolution position (2x + 1, 2y + 1).
With the intrinsics halved, (fx/2, fy/2, cx/2, cy/2), its pixel centre (x + 0.5, y + 0.5)
unprojects along exactly that full-resolution ray, so :func:`~hbao_warp.camera.unproject` keeps
its convention at both resolutions. Each texel takes one real sample of its block, so its depth
and normal belong to one surface: on a checkerboard, the nearest covered sample on even
``x + y`` and the farthest on odd. Taking only the nearest would leave a far-side pixel at a depth
edge with no half-resolution sample of its own surface among its four nearest, and the upsample
would have to bleed the foreground's AO onto it; the checkerboard keeps both sides of every edge
in every 2x2 neighbourhood. The sample is then moved along its tangent plane onto the centre's
ray (exact on planes, so an open plane stays unoccluded at half resolution), the depth clamped
to the block's covered depth range (which holds the plane's value on a full block and bounds the
extrapolation of a grazing one).

Upsampling. A full-resolution pixel blends the four nearest half-resolution texels with bilinear
weights times ``exp(-(sharpness * dz / z)^2)``, where ``dz`` is the pixel's depth minus the depth
the texel's tangent plane predicts on the pixel's ray (0 on a plane, large across an edge). If
every weight vanishes, the texel with the smallest ``|dz|`` is taken. Background pixels are 1.
"""

from __future__ import annotations

import math

import numpy as np
import warp as wp

from .._device import resolve_device
from .._memory import (check_gbuffer, load_word, mask_depth, mask_words_fit, on_device, store_word, word_byte_set,
                       word_depth, words_aligned)
from ..camera import unproject, view_ray
from ..raster import GBuffer
from .device import GRAZING, covered_depth_at, facing_normal, tangent_plane_depth
from .tuning import (DOWNSAMPLE_PAIRS_MIN_PIXELS, FAST_UPSAMPLE_REGISTERS, FAST_UPSAMPLE_WORDS_REGISTERS,
                     UPSAMPLE_LARGE_BLOCK, UPSAMPLE_LARGE_PIXELS)

wp.set_module_options({"enable_backward": False})

# Relative-depth sharpness of the upsample: a 5% depth mismatch weighs exp(-4).
UPSAMPLE_SHARPNESS = 40.0


def half_shape(shape) -> tuple[int, int]:
    """(ceil(H / 2), ceil(W / 2)): every full-resolution pixel lies in one 2x2 block."""
    return (int(shape[0]) + 1) // 2, (int(shape[1]) + 1) // 2


def half_intrinsics(intrinsics) -> tuple[float, float, float, float]:
    fx, fy, cx, cy = (float(v) for v in intrinsics)
    return 0.5 * fx, 0.5 * fy, 0.5 * cx, 0.5 * cy


@wp.func
def prefer(z: float, best_z: float, farthest: bool) -> bool:
    """Whether covered depth ``z`` replaces ``best_z`` (0 = none yet) as the block's sample."""
    return z > 0.0 and (best_z == 0.0 or (farthest and z > best_z) or ((not farthest) and z < best_z))


@wp.func
def downsample_block(m00: bool, m10: bool, m01: bool, m11: bool, d00: float, d10: float, d01: float, d11: float,
                     x: int, y: int, i0: int, j0: int, k0: int, width: int, normal: wp.array(dtype=wp.vec3),
                     intr: wp.vec4) -> wp.vec4:
    """Half-resolution texel (x, y) from its block's mask bytes and depths (0 0, 1 0, 0 1, 1 1;
    the pixels past the image's edge masked off), whose first pixel (i0, j0) is flat index k0:
    ``(normal, depth)``, depth 0 where the block has no usable covered pixel."""
    # The block's covered depths (0 outside the image too); a background pixel's depth is read
    # and dropped here (it may be anything, NaN included, and never reaches the arithmetic).
    z00 = mask_depth(m00, d00)
    z10 = mask_depth(m10, d10)
    z01 = mask_depth(m01, d01)
    z11 = mask_depth(m11, d11)
    farthest = (x + y) % 2 == 1
    best_z = float(0.0)
    best = int(0)  # a + 2 b of the sample (a, b)
    if prefer(z00, best_z, farthest):
        best_z = z00
    if prefer(z10, best_z, farthest):
        best_z = z10
        best = 1
    if prefer(z01, best_z, farthest):
        best_z = z01
        best = 2
    if prefer(z11, best_z, farthest):
        best_z = z11
        best = 3
    if best_z == 0.0:
        return wp.vec4(0.0)
    # The covered depth range (absent pixels, 0, excluded).
    big = 1.0e30
    z_lo = wp.min(wp.min(wp.where(z00 > 0.0, z00, big), wp.where(z10 > 0.0, z10, big)),
                  wp.min(wp.where(z01 > 0.0, z01, big), wp.where(z11 > 0.0, z11, big)))
    z_hi = wp.max(wp.max(z00, z10), wp.max(z01, z11))
    a = best % 2
    b = best / 2
    p = unproject(float(i0 + a) + 0.5, float(j0 + b) + 0.5, best_z, intr)
    n = facing_normal(normal[k0 + b * width + a], p)
    z_centre = tangent_plane_depth(float(i0 + 1), float(j0 + 1), p, n, intr)
    if z_centre > 0.0:
        z_centre = wp.clamp(z_centre, z_lo, z_hi)
    else:
        z_centre = best_z  # grazing tangent plane: keep the sample's own depth
    return wp.vec4(n[0], n[1], n[2], z_centre)


@wp.func
def write_texel(t: int, texel: wp.vec4, background_normals: int, out_depth: wp.array(dtype=float),
                out_normal: wp.array(dtype=wp.vec3), out_mask: wp.array(dtype=wp.bool)):
    """Texel ``t`` of the half-resolution buffers from :func:`downsample_block`'s result."""
    if texel[3] == 0.0:
        out_depth[t] = 0.0
        out_mask[t] = False
        if background_normals != 0:
            out_normal[t] = wp.vec3(0.0)
    else:
        out_depth[t] = texel[3]
        out_normal[t] = wp.vec3(texel[0], texel[1], texel[2])
        out_mask[t] = True


@wp.kernel(grid_stride=False)
def downsample_kernel(
    depth_ptr: wp.uint64,
    normal_ptr: wp.uint64,
    mask_ptr: wp.uint64,
    width: int,
    height: int,
    intr: wp.vec4,
    half_width: int,
    background_normals: int,
    out_depth: wp.array(dtype=float),
    out_normal: wp.array(dtype=wp.vec3),
    out_mask: wp.array(dtype=wp.bool),
):
    """One half-resolution texel from its 2x2 block; depth 0 (and mask False) where none is covered,
    and the normal 0 there if ``background_normals`` is 1. With 0 a background texel's normal is
    left as it was: the half-resolution AO reads normals only where the depth is covered, and the
    upsample drops a background tap's, so :class:`HalfResAO` skips 12 of a background texel's 17
    bytes (where the Dragon covers 11% of a 4K frame, 22 of the 25 MB of normals).
    Launched 1-D over the half-resolution texels, on flat buffers (:func:`downsample_inputs`): the
    full-resolution ones read through arrays built here from their addresses, whose element stride
    the compiler then knows, as in :data:`upsample_kernel`.

    The four pixels are written out, not looped over: the block's sample is then one of four
    indices, where a loop carried its column and row, and the kernel needs 28 registers, not 80
    (more resident warps to wait on its loads). Their mask bytes, then their depths, are loaded
    together, not one load after the other's test, so that they are in flight at once, the image
    the same bit for bit; it runs without Warp's grid-stride loop (``grid_stride=False``, as the
    lean AO kernels)."""
    t = wp.tid()
    y = t / half_width
    x = t - y * half_width
    n_full = width * height
    depth = wp.array(ptr=depth_ptr, shape=(n_full,), dtype=float)
    normal = wp.array(ptr=normal_ptr, shape=(n_full,), dtype=wp.vec3)
    mask = wp.array(ptr=mask_ptr, shape=(n_full,), dtype=wp.bool)
    i0 = 2 * x
    j0 = 2 * y
    k0 = j0 * width + i0
    right = i0 + 1 < width
    down = j0 + 1 < height
    # The block's four mask bytes are loaded before any test, so that they are in flight together
    # (a test after each load made the next wait on it: four trips to memory, not one). A pixel
    # past the image's edge reads pixel k0 instead and is masked off after the load.
    k10 = k0
    if right:
        k10 = k0 + 1
    k01 = k0
    if down:
        k01 = k0 + width
    k11 = k01
    if right:
        k11 = k01 + 1
    m00 = mask[k0]
    m10 = mask[k10]
    m01 = mask[k01]
    m11 = mask[k11]
    m10 = m10 and right
    m01 = m01 and down
    m11 = m11 and right and down
    if not (m00 or m10 or m01 or m11):
        write_texel(t, wp.vec4(0.0), background_normals, out_depth, out_normal, out_mask)
        return
    # Then the four depths together.
    texel = downsample_block(m00, m10, m01, m11, depth[k0], depth[k10], depth[k01], depth[k11], x, y, i0, j0, k0,
                             width, normal, intr)
    write_texel(t, texel, background_normals, out_depth, out_normal, out_mask)


@wp.kernel(grid_stride=False)
def downsample_pairs_kernel(
    depth_ptr: wp.uint64,
    normal_ptr: wp.uint64,
    mask_ptr: wp.uint64,
    width: int,
    height: int,
    intr: wp.vec4,
    half_width: int,
    background_normals: int,
    out_depth: wp.array(dtype=float),
    out_normal: wp.array(dtype=wp.vec3),
    out_mask: wp.array(dtype=wp.bool),
):
    """:data:`downsample_kernel` two texels, (2 x', y) and (2 x' + 1, y), a thread, for a width
    that is a multiple of 4 and a mask whose address is a multiple of 4 (:class:`Downsample`
    checks): their two 4-pixel rows are two 32-bit mask words, and a thread whose words are both
    0 writes two background texels without reading a depth. Launched over (H/2) (W/4); the same
    values bit for bit (:func:`downsample_block` for both). It pays on large images only: on a small
    one its fewer, longer threads leave their latency unhidden."""
    tp = wp.tid()
    y = tp / (half_width / 2)
    x = 2 * (tp - y * (half_width / 2))
    t = y * half_width + x
    n_full = width * height
    words = wp.array(ptr=mask_ptr, shape=(n_full / 4,), dtype=wp.int32)
    depth = wp.array(ptr=depth_ptr, shape=(n_full,), dtype=float)
    normal = wp.array(ptr=normal_ptr, shape=(n_full,), dtype=wp.vec3)
    i0 = 2 * x
    j0 = 2 * y
    down = j0 + 1 < height
    k0 = j0 * width + i0
    k1 = k0
    if down:
        k1 = k0 + width
    w0 = words[k0 / 4]
    w1 = words[k1 / 4]
    if not down:
        w1 = 0
    if w0 == 0 and w1 == 0:
        # Written out, not as two write_texel calls: the same stores under one branch on
        # background_normals, where the calls interleave them with two.
        out_depth[t] = 0.0
        out_depth[t + 1] = 0.0
        out_mask[t] = False
        out_mask[t + 1] = False
        if background_normals != 0:
            out_normal[t] = wp.vec3(0.0)
            out_normal[t + 1] = wp.vec3(0.0)
        return
    a0 = depth[k0]
    a1 = depth[k0 + 1]
    a2 = depth[k0 + 2]
    a3 = depth[k0 + 3]
    b0 = depth[k1]
    b1 = depth[k1 + 1]
    b2 = depth[k1 + 2]
    b3 = depth[k1 + 3]
    left = downsample_block(word_byte_set(w0, 0), word_byte_set(w0, 1), word_byte_set(w1, 0), word_byte_set(w1, 1),
                            a0, a1, b0, b1, x, y, i0, j0, k0, width, normal, intr)
    right = downsample_block(word_byte_set(w0, 2), word_byte_set(w0, 3), word_byte_set(w1, 2), word_byte_set(w1, 3),
                             a2, a3, b2, b3, x + 1, y, i0 + 2, j0, k0 + 2, width, normal, intr)
    write_texel(t, left, background_normals, out_depth, out_normal, out_mask)
    write_texel(t + 1, right, background_normals, out_depth, out_normal, out_mask)


def downsample_inputs(depth, normal, mask, intr, background_normals: bool = True) -> list:
    """The arguments of :data:`downsample_kernel` before its outputs (the half-resolution depth,
    normal and mask, flattened), from the (H, W) buffers (contiguous, kept alive by the caller);
    launch it over the (H/2) (W/2) texels."""
    for name, a in (("depth", depth), ("normal", normal), ("mask", mask)):
        if not a.is_contiguous:
            raise ValueError(f"{name} must be a contiguous array")
    height, width = depth.shape
    return [wp.uint64(depth.ptr), wp.uint64(normal.ptr), wp.uint64(mask.ptr), int(width), int(height), intr,
            half_shape(depth.shape)[1], int(bool(background_normals))]




class Downsample:
    """The downsample from the (H, W) buffers into the half-resolution ones, its launch made once:
    :data:`downsample_pairs_kernel` where the mask can be read a word at a time and the image is
    large enough (:data:`DOWNSAMPLE_PAIRS_MIN_PIXELS`; any size on the CPU), else
    :data:`downsample_kernel`; the same values either way. The buffers must outlive it."""

    def __init__(self, depth, normal, mask, intr, out_depth, out_normal, out_mask, fast_math: bool, device,
                 background_normals: bool = True):
        self.device = device = resolve_device(device)
        height, width = depth.shape
        self.inputs = downsample_inputs(depth, normal, mask, intr, background_normals)
        self.outputs = [out_depth.flatten(), out_normal.flatten(), out_mask.flatten()]
        kernels = half_res_kernels(fast_math)
        half_height, half_width = half_shape(depth.shape)
        self.pairs = mask_words_fit(width, mask) and (not device.is_cuda or height * width >= DOWNSAMPLE_PAIRS_MIN_PIXELS)
        if self.pairs:
            self.kernel, self.dim = kernels[3], half_height * (width // 4)
        else:
            self.kernel, self.dim = kernels[0], half_height * half_width

    def run(self) -> None:
        wp.launch(self.kernel, dim=self.dim, inputs=self.inputs, outputs=self.outputs, device=self.device)


@wp.struct
class HalfTexel:
    """What a tap needs of one half-resolution texel, read once however many pixels use it."""

    zs: float  # depth (0: background)
    value: float  # AO
    n: wp.vec3  # normal
    n_p: float  # zs times n . (the texel's centre ray): its tangent plane is n . q = n_p
    valid: bool  # inside the half-resolution image, covered, with a finite AO


@wp.func
def load_texel(ao_half: wp.array(dtype=float), depth_half: wp.array(dtype=float), normal_half: wp.array(dtype=wp.vec3),
               x: int, y: int, half_width: int, half_height: int, intr_half: wp.vec4, inv_fx_half: float,
               inv_fy_half: float) -> HalfTexel:
    """Texel (x, y) of the flat half-resolution buffers, read from indices clamped into them
    (unconditionally, so that every texel's loads are in flight together; one outside the image
    is marked not valid)."""
    xc = wp.clamp(x, 0, half_width - 1)
    yc = wp.clamp(y, 0, half_height - 1)
    k = yc * half_width + xc
    s = HalfTexel()
    s.zs = depth_half[k]
    s.value = ao_half[k]
    s.n = normal_half[k]
    ray_s = wp.vec3((float(x) + 0.5 - intr_half[2]) * inv_fx_half, (intr_half[3] - float(y) - 0.5) * inv_fy_half, -1.0)
    s.n_p = s.zs * wp.dot(s.n, ray_s)
    s.valid = xc == x and yc == y and s.zs != 0.0 and wp.isfinite(s.value)
    return s


@wp.func
def upsample_tap(acc: wp.vec4, s: HalfTexel, bilinear: float, z: float, ray: wp.vec3, grazing: float,
                 sharpness_over_z: float) -> wp.vec4:
    """One tap of the upsample: texel ``s`` with bilinear weight ``bilinear``, added to ``acc =
    (sum of w AO, sum of w, smallest |error|, the AO at it)`` for the pixel of depth ``z`` on
    ``ray``. A texel that is not valid adds nothing."""
    # The texel's tangent plane along the pixel's ray: depth n_p / n.ray, or the texel's own depth
    # where the plane faces away or grazes.
    n_ray = wp.dot(s.n, ray)
    predicted = s.zs
    if s.n_p < 0.0 and n_ray < -grazing:
        predicted = s.n_p / n_ray
        if not (predicted > 0.0):
            predicted = s.zs
    error = (z - predicted) * sharpness_over_z
    if not s.valid:
        return acc
    w = bilinear * wp.exp(-error * error)
    best_error = acc[2]
    best_ao = acc[3]
    if wp.abs(error) < best_error:
        best_error = wp.abs(error)
        best_ao = s.value
    return wp.vec4(acc[0] + w * s.value, acc[1] + w, best_error, best_ao)


@wp.func
def half_origin(i: int, j: int) -> wp.vec2i:
    """(x0, y0): the half-resolution texel whose centre is left of and above pixel (i, j)'s; the
    pixel blends texels x0, x0 + 1 and y0, y0 + 1."""
    return wp.vec2i(int(wp.floor(0.5 * (float(i) + 0.5) - 0.5)), int(wp.floor(0.5 * (float(j) + 0.5) - 0.5)))


@wp.func
def upsample_pixel(i: int, j: int, z: float, s_aa: HalfTexel, s_ba: HalfTexel, s_ab: HalfTexel, s_bb: HalfTexel,
                   intr: wp.vec4, sharpness: float) -> float:
    """The upsampled AO of covered pixel (column ``i``, row ``j``, depth ``z``) from its four
    texels (x0, y0), (x0 + 1, y0), (x0, y0 + 1), (x0 + 1, y0 + 1) (:func:`half_origin`)."""
    px = float(i) + 0.5
    py = float(j) + 0.5
    # What the taps share: the pixel's view ray and its length (the grazing test of
    # tangent_plane_depth) and the depth error's scale.
    ray = view_ray(px, py, intr)
    grazing = GRAZING * wp.length(ray)
    sharpness_over_z = sharpness / z
    hx = 0.5 * px - 0.5
    hy = 0.5 * py - 0.5
    fx = hx - wp.floor(hx)
    fy = hy - wp.floor(hy)
    acc = wp.vec4(0.0, 0.0, 1.0e30, 1.0)
    acc = upsample_tap(acc, s_aa, (1.0 - fx) * (1.0 - fy), z, ray, grazing, sharpness_over_z)
    acc = upsample_tap(acc, s_ba, fx * (1.0 - fy), z, ray, grazing, sharpness_over_z)
    acc = upsample_tap(acc, s_ab, (1.0 - fx) * fy, z, ray, grazing, sharpness_over_z)
    acc = upsample_tap(acc, s_bb, fx * fy, z, ray, grazing, sharpness_over_z)
    if acc[1] > 1.0e-20:
        return wp.clamp(acc[0] / acc[1], 0.0, 1.0)
    return wp.clamp(acc[3], 0.0, 1.0)


@wp.kernel(grid_stride=False)
def upsample_kernel(
    ao_half_ptr: wp.uint64,
    depth_half_ptr: wp.uint64,
    normal_half_ptr: wp.uint64,
    half_width: int,
    half_height: int,
    intr_half: wp.vec4,
    depth: wp.array(dtype=float),
    mask: wp.array(dtype=wp.bool),
    width: int,
    intr: wp.vec4,
    sharpness: float,
    out: wp.array(dtype=float),
):
    """Launched 1-D over the H W pixels, on flat views of every buffer (:func:`upsample_inputs`),
    the half-resolution ones read through arrays built here from their addresses, whose element
    stride the compiler then knows: a tap's address is one 32-bit multiply-add, where 2-D indexing
    costs a 64-bit one and sign extensions for each load. Any width; :data:`upsample_words_kernel`
    is the faster one where the width allows. The four texels are read before any of their
    arithmetic, not each texel's plane worked out in its tap, so that their loads are in flight
    together."""
    t = wp.tid()
    z = covered_depth_at(depth, mask, t)
    if z == 0.0:
        out[t] = 1.0
        return
    n_half = half_width * half_height
    ao_half = wp.array(ptr=ao_half_ptr, shape=(n_half,), dtype=float)
    depth_half = wp.array(ptr=depth_half_ptr, shape=(n_half,), dtype=float)
    normal_half = wp.array(ptr=normal_half_ptr, shape=(n_half,), dtype=wp.vec3)
    j = t / width
    i = t - j * width
    o = half_origin(i, j)
    ifx = 1.0 / intr_half[0]
    ify = 1.0 / intr_half[1]
    s_aa = load_texel(ao_half, depth_half, normal_half, o[0], o[1], half_width, half_height, intr_half, ifx, ify)
    s_ba = load_texel(ao_half, depth_half, normal_half, o[0] + 1, o[1], half_width, half_height, intr_half, ifx, ify)
    s_ab = load_texel(ao_half, depth_half, normal_half, o[0], o[1] + 1, half_width, half_height, intr_half, ifx, ify)
    s_bb = load_texel(ao_half, depth_half, normal_half, o[0] + 1, o[1] + 1, half_width, half_height, intr_half, ifx, ify)
    out[t] = upsample_pixel(i, j, z, s_aa, s_ba, s_ab, s_bb, intr, sharpness)


# IEEE (this kernel as defined here) capped at 72 registers: more resident warps to wait on its
# loads than uncapped, without the spills of a lower cap.
@wp.kernel(grid_stride=False, cuda_max_registers=72)
def upsample_words_kernel(
    ao_half_ptr: wp.uint64,
    depth_half_ptr: wp.uint64,
    normal_half_ptr: wp.uint64,
    half_width: int,
    half_height: int,
    intr_half: wp.vec4,
    depth: wp.array(dtype=float),
    mask_ptr: wp.uint64,
    width: int,
    intr: wp.vec4,
    sharpness: float,
    out: wp.array(dtype=float),
):
    """:data:`upsample_kernel` for a width ``W`` that is a multiple of 4, a mask whose address
    is a multiple of 4 and 16-byte aligned ``depth`` and ``out`` (:class:`Upsample` checks; a
    word's four depths are one 16-byte load and its four results one store): one thread per 32-bit word of the mask, four
    pixels of a row (a ``wp.bool`` is one byte, 0 or 1), launched over ``H W / 4``. A word of
    four background pixels writes its four 1s and stops, so the background (89% of a 4K frame
    of the Dragon) costs a quarter of the threads. The four pixels of a word blend texels of
    four half-resolution columns and two rows, which the thread reads once (eight texels, where
    pixel by pixel it read sixteen) before any arithmetic; the image is bit for bit the per-pixel
    kernel's. The shared texels are read once for the word, not by a loop over its pixels reading
    their own."""
    w = wp.tid()
    words = wp.array(ptr=mask_ptr, shape=(out.shape[0] / 4,), dtype=wp.int32)
    m = words[w]
    t0 = 4 * w
    out_ptr = wp.uint64(out.ptr)
    if m == 0:
        store_word(out_ptr, w, 1.0, 1.0, 1.0, 1.0)
        return
    # The word's four depths (one 16-byte load), 0 where the pixel is background or its depth unusable.
    d = load_word(wp.uint64(depth.ptr), w)
    z0 = word_depth(m, 0, d[0])
    z1 = word_depth(m, 1, d[1])
    z2 = word_depth(m, 2, d[2])
    z3 = word_depth(m, 3, d[3])
    j = t0 / width  # the four pixels share their row
    i0 = t0 - j * width
    n_half = half_width * half_height
    ao_half = wp.array(ptr=ao_half_ptr, shape=(n_half,), dtype=float)
    depth_half = wp.array(ptr=depth_half_ptr, shape=(n_half,), dtype=float)
    normal_half = wp.array(ptr=normal_half_ptr, shape=(n_half,), dtype=wp.vec3)
    # Pixels i0 .. i0 + 3 blend columns (x - 1, x), (x, x + 1) twice and (x + 1, x + 2), x = i0 / 2,
    # of rows y and y + 1.
    o = half_origin(i0 + 1, j)
    x = o[0]
    y = o[1]
    ifx = 1.0 / intr_half[0]
    ify = 1.0 / intr_half[1]
    a0 = load_texel(ao_half, depth_half, normal_half, x - 1, y, half_width, half_height, intr_half, ifx, ify)
    a1 = load_texel(ao_half, depth_half, normal_half, x, y, half_width, half_height, intr_half, ifx, ify)
    a2 = load_texel(ao_half, depth_half, normal_half, x + 1, y, half_width, half_height, intr_half, ifx, ify)
    a3 = load_texel(ao_half, depth_half, normal_half, x + 2, y, half_width, half_height, intr_half, ifx, ify)
    b0 = load_texel(ao_half, depth_half, normal_half, x - 1, y + 1, half_width, half_height, intr_half, ifx, ify)
    b1 = load_texel(ao_half, depth_half, normal_half, x, y + 1, half_width, half_height, intr_half, ifx, ify)
    b2 = load_texel(ao_half, depth_half, normal_half, x + 1, y + 1, half_width, half_height, intr_half, ifx, ify)
    b3 = load_texel(ao_half, depth_half, normal_half, x + 2, y + 1, half_width, half_height, intr_half, ifx, ify)
    v0 = float(1.0)
    v1 = float(1.0)
    v2 = float(1.0)
    v3 = float(1.0)
    if z0 > 0.0:
        v0 = upsample_pixel(i0, j, z0, a0, a1, b0, b1, intr, sharpness)
    if z1 > 0.0:
        v1 = upsample_pixel(i0 + 1, j, z1, a1, a2, b1, b2, intr, sharpness)
    if z2 > 0.0:
        v2 = upsample_pixel(i0 + 2, j, z2, a1, a2, b1, b2, intr, sharpness)
    if z3 > 0.0:
        v3 = upsample_pixel(i0 + 3, j, z3, a2, a3, b2, b3, intr, sharpness)
    store_word(out_ptr, w, v0, v1, v2, v3)


def upsample_inputs(ao_half, depth_half, normal_half, intr_half, depth, mask, intr, sharpness: float) -> list:
    """The arguments of :data:`upsample_kernel` before ``out`` (``out.flatten()``), from the (H/2,
    W/2) and (H, W) buffers: the addresses of the first three (contiguous, kept alive by the
    caller), flat views of the others, and the sizes; launch it over H W."""
    half_height, half_width = depth_half.shape
    for name, a in (("ao_half", ao_half), ("depth_half", depth_half), ("normal_half", normal_half)):
        if not a.is_contiguous:
            raise ValueError(f"{name} must be a contiguous array")
    return [wp.uint64(ao_half.ptr), wp.uint64(depth_half.ptr), wp.uint64(normal_half.ptr), int(half_width),
            int(half_height), intr_half, depth.flatten(), mask.flatten(), int(depth.shape[1]), intr, float(sharpness)]


class Upsample:
    """The upsample from the half-resolution AO, depth and normals into ``out`` (H, W), its
    launch made once: :data:`upsample_words_kernel` where the width is a multiple of 4 and the
    mask is contiguous with a 4-byte aligned address, :data:`upsample_kernel` otherwise; fast
    math or IEEE as ``fast_math`` says. The buffers must outlive it (it holds addresses)."""

    def __init__(self, ao_half, depth_half, normal_half, intr_half, depth, mask, intr, sharpness: float, out,
                 fast_math: bool, device):
        self.device = device
        height, width = depth.shape
        self.inputs = upsample_inputs(ao_half, depth_half, normal_half, intr_half, depth, mask, intr, sharpness)
        self.outputs = [out.flatten()]
        self.words = mask_words_fit(width, mask) and words_aligned(depth, out)
        kernels = half_res_kernels(fast_math)
        self.block_dim = 256
        if self.words:
            self.kernel, self.dim = kernels[2], height * width // 4
            self.inputs[7] = wp.uint64(mask.ptr)
            if fast_math and height * width >= UPSAMPLE_LARGE_PIXELS:
                self.block_dim = UPSAMPLE_LARGE_BLOCK
        else:
            self.kernel, self.dim = kernels[1], height * width

    def run(self) -> None:
        wp.launch(self.kernel, dim=self.dim, inputs=self.inputs, outputs=self.outputs, device=self.device,
                  block_dim=self.block_dim)


_FAST: dict[str, wp.Kernel] = {}




def fast_math_kernels() -> tuple[wp.Kernel, wp.Kernel, wp.Kernel, wp.Kernel]:
    """``(downsample, upsample, upsample_words, downsample_pairs)`` compiled with fast math (approximate division,
    square root and exp on CUDA), each in a module of its own; used when ``HBAOParams.fast_math``
    is set."""
    if not _FAST:
        options = {"fast_math": True, "enable_backward": False}
        _FAST["downsample"] = wp.kernel(downsample_kernel.func, module="unique", module_options=options,
                                        grid_stride=False)
        _FAST["upsample"] = wp.kernel(upsample_kernel.func, module="unique", module_options=options,
                                      grid_stride=False, cuda_max_registers=FAST_UPSAMPLE_REGISTERS)
        _FAST["upsample_words"] = wp.kernel(upsample_words_kernel.func, module="unique", module_options=options,
                                            grid_stride=False,
                                            cuda_max_registers=FAST_UPSAMPLE_WORDS_REGISTERS)
        _FAST["downsample_pairs"] = wp.kernel(downsample_pairs_kernel.func, module="unique", module_options=options,
                                              grid_stride=False)
    return _FAST["downsample"], _FAST["upsample"], _FAST["upsample_words"], _FAST["downsample_pairs"]


def half_res_kernels(fast_math: bool) -> tuple[wp.Kernel, wp.Kernel, wp.Kernel, wp.Kernel]:
    """``(downsample, upsample, upsample_words, downsample_pairs)``: :func:`fast_math_kernels` or
    the IEEE ones."""
    if fast_math:
        return fast_math_kernels()
    return downsample_kernel, upsample_kernel, upsample_words_kernel, downsample_pairs_kernel


def _check_sharpness(sharpness) -> float:
    ok = isinstance(sharpness, (int, float, np.floating)) and not isinstance(sharpness, bool)
    if not (ok and math.isfinite(sharpness) and sharpness >= 0):
        raise ValueError(f"sharpness must be a finite number >= 0, got {sharpness!r}")
    return float(sharpness)




def downsample_gbuffer(gbuffer: GBuffer, device=None) -> GBuffer:
    """The half-resolution G-buffer the AO runs on: (ceil(H/2), ceil(W/2)), intrinsics halved,
    depth 0 and mask False where a block has no covered pixel (see the module docstring)."""
    shape = check_gbuffer(gbuffer)
    dev = gbuffer.device if device is None else resolve_device(device)
    hshape = half_shape(shape)
    half = GBuffer(
        depth=wp.zeros(hshape, dtype=float, device=dev),
        normal=wp.zeros(hshape, dtype=wp.vec3, device=dev),
        mask=wp.zeros(hshape, dtype=wp.bool, device=dev),
        triangle_id=wp.full(hshape, -2, dtype=wp.int32, device=dev),
        intrinsics=half_intrinsics(gbuffer.intrinsics),
        camera=None,
        scene_width=gbuffer.scene_width,
    )
    # Held here: the kernel gets them by address, so copies made for another device must outlive the launch.
    full = [on_device(gbuffer.depth, dev), on_device(gbuffer.normal, dev), on_device(gbuffer.mask, dev)]
    Downsample(*full, gbuffer.intrinsics_wp, half.depth, half.normal, half.mask, False, dev).run()
    return half


def depth_aware_upsample(ao_half, half: GBuffer, gbuffer: GBuffer, sharpness: float = UPSAMPLE_SHARPNESS,
                         device=None, out=None) -> wp.array:
    """Full-resolution (H, W) float32 AO from ``ao_half`` (the (ceil(H/2), ceil(W/2)) AO of
    ``half = downsample_gbuffer(gbuffer)``; Warp or numpy), weighted as the module docstring says."""
    shape = check_gbuffer(gbuffer)
    hshape = check_gbuffer(half)
    if hshape != half_shape(shape):
        raise ValueError(f"half must be the {half_shape(shape)} downsample of the gbuffer, got {hshape}")
    dev = gbuffer.device if device is None else resolve_device(device)
    if isinstance(ao_half, np.ndarray):
        ao_half = wp.array(np.ascontiguousarray(ao_half, dtype=np.float32), dtype=float, device=dev)
    if not isinstance(ao_half, wp.array) or tuple(ao_half.shape) != hshape or ao_half.dtype != wp.float32:
        raise ValueError(f"ao_half must be a float32 array of shape {hshape}, got {getattr(ao_half, 'dtype', type(ao_half))} "
                         f"{getattr(ao_half, 'shape', '')}")
    out = wp.empty(shape, dtype=float, device=dev) if out is None else out
    # Held here: the kernel gets the first three by address, so copies made for another device
    # must outlive the launch.
    sources = [on_device(a, dev) for a in (ao_half, half.depth, half.normal, gbuffer.depth, gbuffer.mask)]
    Upsample(*sources[:3], half.intrinsics_wp, *sources[3:], gbuffer.intrinsics_wp, _check_sharpness(sharpness), out,
             fast_math=False, device=dev).run()
    return out


