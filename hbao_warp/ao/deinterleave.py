"""Cache-aware deinterleaved "horizon" AO, as in HBAO+ and gl_ssao.

The covered depth (0 where there is no surface) is split into 4 x 4 = 16 quarter-resolution
layers, a (16, Hq, Wq) array with Hq = ceil(H / 4) and Wq = ceil(W / 4): layer ``l = 4 b + a``
holds the pixels (4x + a, 4y + b), and the padding past the image is 0 (no surface).

Every pixel of a layer uses the layer's one rotation of the direction set and one first-step
fraction (:func:`layer_noise`, stratified over the 16 layers), so the threads of a
warp, 32 neighbours in one layer row, step by nearly the same offsets and read neighbouring layer
texels: the gathers coalesce instead of scattering over the cache as per-pixel noise makes them.
The blur then averages the 16 sets, as it averages per-pixel noise. ``jitter=False`` gives every
layer rotation 0 and fraction 1.

A pixel still computes in full-resolution coordinates (its own depth, normal and tangent, its
projected radius and step length in full-resolution pixels). A step landing at full-resolution
position q reads the layer texel whose centre is nearest, ``floor((q - a - 0.5) / 4 + 0.5)``, and
the sample is reconstructed as in :func:`~hbao_warp.ao.device.surface_at`: the texel's height above the
tangent plane, placed on the exact view ray through q. Open planes stay at A = 1. The texel can
lie up to 2 pixels from q on each axis, so the height field is read more coarsely than by the
interleaved kernel; on small images that shows as a darker image (the courtyard's view, 8 x 8,
blurred, against a 64-ray reference: a bias 0.009 below the interleaved kernel's at 160 x 120,
0.003 at 320 x 240, 0.001 at 640 x 480, the same RMSE within 0.0012). Results go straight to
their full-resolution pixels (no reinterleave pass).

The kernel is the lean one of :mod:`hbao_warp.ao.lean` (runtime loops, one division per sample),
compiled with fast math when ``HBAOParams.fast_math`` is set and with IEEE arithmetic otherwise.
"""

from __future__ import annotations

import warp as wp

from .._memory import mask_words_fit, word_depth
from .device import TWO_PI

wp.set_module_options({"enable_backward": False})


LAYERS = 4  # per axis: 4 x 4 layers


def layer_shape(shape) -> tuple[int, int]:
    """(Hq, Wq) = (ceil(H / 4), ceil(W / 4))."""
    return (int(shape[0]) + LAYERS - 1) // LAYERS, (int(shape[1]) + LAYERS - 1) // LAYERS


@wp.func
def layer_noise(seed: int, layer: int, directions: int, jitter: int) -> wp.vec2:
    """(rotation in radians, first-step fraction) of one of the 16 layers, stratified over them:
    rotation ``(l + u) / 16`` of ``2 pi / Nd``, fraction ``((5 l + 3) mod 16 + u') / 16`` (so
    rotation and fraction are not paired alike), ``u, u'`` from ``wp.rand_init(seed, l)``."""
    if jitter == 0:
        return wp.vec2(0.0, 1.0)
    state = wp.rand_init(seed, layer)
    rotation = (float(layer) + wp.randf(state)) / 16.0 * TWO_PI / float(directions)
    first = (float((5 * layer + 3) % 16) + wp.randf(state)) / 16.0
    return wp.vec2(rotation, first)


@wp.kernel(enable_backward=False)
def deinterleave_layers_kernel(depth: wp.array2d(dtype=float), mask: wp.array2d(dtype=wp.bool), use_mask: int,
                               layer_w: int, layer_h: int, layers: wp.array(dtype=float)):
    """Layer ``l = 4 b + a`` texel (x, y) = pixel (4x + a, 4y + b): its covered depth, 0 where
    there is none (past the image included). ``use_mask`` 0 reads ``depth`` alone (already packed).

    One thread per full-resolution row ``j`` and layer column ``x``, launched 1-D over the
    4 Hq Wq of them: it reads the 4 neighbouring pixels 4x .. 4x + 3 of the row (one cache line
    for 8 threads) and writes one texel in each of its 4 layers, neighbouring threads neighbouring
    texels, so reads and writes both coalesce. ``layers`` is the (16, Hq, Wq) array flattened.
    Any width; :data:`deinterleave_words_kernel` is the faster one where the width allows."""
    t = wp.tid()
    j = t / layer_w
    x = t - j * layer_w
    b = j % 4
    y = j / 4
    layer_size = layer_w * layer_h
    texel = (4 * b) * layer_size + y * layer_w + x
    for a in range(4):
        i = 4 * x + a
        z = float(0.0)
        if i < depth.shape[1] and j < depth.shape[0]:
            if use_mask == 0 or mask[j, i]:
                z = depth[j, i]
                if not (wp.isfinite(z) and z > 0.0):
                    z = 0.0
        layers[texel + a * layer_size] = z


@wp.kernel(enable_backward=False, grid_stride=False)
def deinterleave_words_kernel(depth_ptr: wp.uint64, mask_ptr: wp.uint64, height: int, layer_w: int, layer_h: int,
                              layers: wp.array(dtype=float)):
    """:data:`deinterleave_layers_kernel` for a width ``W = 4 Wq`` and a mask whose address is a
    multiple of 4, launched the same way (one thread per row ``j`` and layer column ``x``). The
    row's 4 pixels ``4x .. 4x + 3`` are then one 32-bit word of the mask (a ``wp.bool`` is one
    byte, 0 or 1), so a thread reads one word and, where it is 0 (all four pixels background),
    writes its four zeros without reading the depth. Where the Dragon covers 11% of a 4K frame
    nearly 9 in 10 words are 0, so most threads load no depth; a thread per 4x4 block (four
    words, 16 layers written) did not pay."""
    t = wp.tid()
    j = t / layer_w
    x = t - j * layer_w
    layer_size = layer_w * layer_h
    texel = (4 * (j % 4)) * layer_size + (j / 4) * layer_w + x
    z0 = float(0.0)
    z1 = float(0.0)
    z2 = float(0.0)
    z3 = float(0.0)
    if j < height:  # rows past the image (the last layer row's padding) stay 0
        n_words = height * layer_w
        words = wp.array(ptr=mask_ptr, shape=(n_words,), dtype=wp.int32)
        m = words[t]  # thread t's word is word t of the mask: t = j Wq + x
        if m != 0:
            depth = wp.array(ptr=depth_ptr, shape=(4 * n_words,), dtype=float)
            k = 4 * t
            z0 = word_depth(m, 0, depth[k])
            z1 = word_depth(m, 1, depth[k + 1])
            z2 = word_depth(m, 2, depth[k + 2])
            z3 = word_depth(m, 3, depth[k + 3])
    layers[texel] = z0
    layers[texel + layer_size] = z1
    layers[texel + 2 * layer_size] = z2
    layers[texel + 3 * layer_size] = z3


class Deinterleave:
    """The deinterleave pass from the (H, W) ``depth`` and ``mask`` into the (16, Hq, Wq)
    ``layers``, its arguments made once. It takes :data:`deinterleave_words_kernel` where the
    width is a multiple of 4 and both buffers are contiguous with the mask 4-byte aligned (the
    mask is then always read, which is right for any G-buffer: the mask is the coverage), and
    :data:`deinterleave_layers_kernel` otherwise (``use_mask`` False: ``depth`` alone, packed).
    The depth and mask must outlive it (the fast kernel holds their addresses)."""

    def __init__(self, depth, mask, layers, use_mask: bool = True):
        _, layer_h, layer_w = layers.shape
        height, width = depth.shape
        self.device = layers.device
        self.dim = 4 * layer_h * layer_w
        self.words = depth.is_contiguous and mask_words_fit(width, mask)
        if self.words:
            self.kernel = deinterleave_words_kernel
            self.inputs = [wp.uint64(depth.ptr), wp.uint64(mask.ptr), int(height), int(layer_w), int(layer_h),
                           layers.flatten()]
        else:
            self.kernel = deinterleave_layers_kernel
            self.inputs = [depth, mask, int(bool(use_mask)), int(layer_w), int(layer_h), layers.flatten()]

    def run(self) -> None:
        wp.launch(self.kernel, dim=self.dim, inputs=self.inputs, device=self.device)


def deinterleave_depth(depth, mask, layers, use_mask: bool = True) -> None:
    """Fill ``layers`` (16, Hq, Wq) from the (H, W) ``depth`` (and ``mask`` where ``use_mask``,
    always with the fast kernel: see :class:`Deinterleave`)."""
    Deinterleave(depth, mask, layers, use_mask).run()
