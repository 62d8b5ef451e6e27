"""Cache-aware deinterleaved "horizon" AO, as in HBAO+ and gl_ssao.

The covered depth (0 where there is no surface) is split into 4 x 4 = 16 quarter-resolution
layers, a (16, Hq, Wq) array with Hq = ceil(H / 4) and Wq = ceil(W / 4): layer ``l = 4 b + a``
holds the pixels (4x + a, 4y + b), and the padding past the image is 0 (no surface).

Every pixel of a layer uses the layer's one rotation of the direction set and one first-step
fraction (:func:`hbao_warp.ao.lean.layer_noise`, stratified over the 16 layers), so the threads of a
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


LAYERS = 4  # per axis: 4 x 4 layers


def layer_shape(shape) -> tuple[int, int]:
    """(Hq, Wq) = (ceil(H / 4), ceil(W / 4))."""
    return (int(shape[0]) + LAYERS - 1) // LAYERS, (int(shape[1]) + LAYERS - 1) // LAYERS




