"""Cache-aware deinterleaved "horizon" AO, as in HBAO+ and gl_ssao.

The covered depth (0 where there is no surface) is split into 4 x 4 = 16 quarter-resolution
layers, a (16, Hq, Wq) array with Hq = ceil(H / 4) and Wq = ceil(W / 4): layer ``l = 4 b + a``
holds the pixels (4x + a, 4y + b), and the padding past the image is 0 (no surface).

Every pixel of a layer uses the layer's one rotation of the direction set and one first-step
fraction (:func:`hbao_warp.lean.layer_noise`, stratified over the 16 layers), so the threads of a
warp, 32 neighbours in one layer row, step by nearly the same offsets and read neighbouring layer
texels: the gathers coalesce instead of scattering over the cache as per-pixel noise makes them.
The blur then averages the 16 sets, as it averages per-pixel noise. ``jitter=False`` gives every
layer rotation 0 and fraction 1.

A pixel still computes in full-resolution coordinates (its own depth, normal and tangent, its
projected radius and step length in full-resolution pixels). A step landing at full-resolution
position q reads the layer texel whose centre is nearest, ``floor((q - a - 0.5) / 4 + 0.5)``, and
the sample is reconstructed as in :func:`~hbao_warp.ao.surface_at`: the texel's height above the
tangent plane, placed on the exact view ray through q. Open planes stay at A = 1. The texel can
lie up to 2 pixels from q on each axis, so the height field is read more coarsely than by the
interleaved kernel; on small images that shows as a darker image (the courtyard's view, 8 x 8,
blurred, against a 64-ray reference: a bias 0.009 below the interleaved kernel's at 160 x 120,
0.003 at 320 x 240, 0.001 at 640 x 480, the same RMSE within 0.0012). Results go straight to
their full-resolution pixels (no reinterleave pass).

The kernel is the lean one of :mod:`hbao_warp.lean` (runtime loops, one division per sample),
compiled with fast math when ``HBAOParams.fast_math`` is set and with IEEE arithmetic otherwise.
"""

from __future__ import annotations

import math

import warp as wp

from ._device import resolve_device
from .lean import (LAYERED_BLOCK_DIM, Deinterleave, depth_inputs, layered_launch_dim, lean_args, lean_kernels,
                   lean_layered_gather_floor_kernel, plan_registers)
from .params import ATTENUATION_CODE, HBAOParams, params_or_default

wp.set_module_options({"enable_backward": False})

LAYERS = 4  # per axis: 4 x 4 layers


def layer_shape(shape) -> tuple[int, int]:
    """(Hq, Wq) = (ceil(H / 4), ceil(W / 4))."""
    return (int(shape[0]) + LAYERS - 1) // LAYERS, (int(shape[1]) + LAYERS - 1) // LAYERS


class DeinterleavedAO:
    """Deinterleave, then the layered "horizon" kernel into ``out`` (H, W); buffers allocated once.

    ``max_radius_px`` is the cap in this buffer's pixels (``inf`` for none); the diagonal caps it
    too. ``depth_is_packed`` says ``depth`` already holds the covered depth (0 = no surface), so the
    mask need not be read (:class:`~hbao_warp.lean.Deinterleave` reads it all the same where the
    width is a multiple of 4: one mask word there stands for four depths).
    """

    def __init__(self, depth, normal, mask, intrinsics, params: HBAOParams, radius: float, device,
                 max_radius_px: float = math.inf, out=None, depth_is_packed: bool = False):
        if params.formulation != "horizon":
            raise ValueError(f"deinterleaved AO needs formulation 'horizon', got {params.formulation!r}")
        self.device = dev = resolve_device(device)
        self.params = params
        self.shape = tuple(depth.shape)
        self.depth, self.normal, self.mask = depth, normal, mask
        self.use_mask = 0 if depth_is_packed else 1
        self.layer_h, self.layer_w = layer_shape(self.shape)
        self.layers = wp.zeros((LAYERS * LAYERS, self.layer_h, self.layer_w), dtype=float, device=dev)
        self.out = wp.empty(self.shape, dtype=float, device=dev) if out is None else out
        self.kernel = lean_kernels(params.fast_math, max_registers=plan_registers(params.fast_math, "layered", self.shape))[1]
        self.intr = wp.vec4(*[float(v) for v in intrinsics])
        self.radius = float(radius)
        self.max_radius_px = min(float(max_radius_px), math.hypot(*self.shape))
        h, w = self.shape
        inv_f, inv_radius = lean_args(intrinsics, self.radius)
        # Flat views: the kernel is launched 1-D over the layer texels.
        self.inputs = [*depth_inputs(self.layers), self.layer_w, self.layer_h, normal.flatten(), self.intr, inv_f, w, h,
                       self.radius, inv_radius, self.max_radius_px, params.directions, params.steps,
                       math.radians(params.angle_bias), ATTENUATION_CODE[params.attenuation], float(params.contrast),
                       params.seed, int(params.jitter)]
        self.out_flat = self.out.flatten()
        self._deinterleave = Deinterleave(depth, mask, self.layers, use_mask=bool(self.use_mask))

    def deinterleave(self):
        self._deinterleave.run()

    def run(self) -> wp.array:
        self.deinterleave()
        wp.launch(self.kernel, dim=layered_launch_dim(self.layers), inputs=self.inputs, outputs=[self.out_flat],
                  device=self.device, block_dim=LAYERED_BLOCK_DIM)
        return self.out

    def floor(self, out=None, steps: int | None = None) -> wp.array:
        """The layered gather floor (:data:`~hbao_warp.lean.lean_layered_gather_floor_kernel`: the
        kernel's loop and loads, no AO math) into ``out`` (allocated if None), after the
        deinterleave pass that :meth:`run` also does."""
        p = self.params
        out = wp.empty(self.shape, dtype=float, device=self.device) if out is None else out
        self.deinterleave()
        h, w = self.shape
        wp.launch(lean_layered_gather_floor_kernel, dim=layered_launch_dim(self.layers),
                  inputs=[*depth_inputs(self.layers), self.layer_w, self.layer_h, self.normal.flatten(), self.intr, w, h,
                          self.radius, self.max_radius_px, p.directions, p.steps if steps is None else int(steps),
                          p.seed, int(p.jitter)],
                  outputs=[out.flatten()], device=self.device, block_dim=LAYERED_BLOCK_DIM)
        return out


def hbao_deinterleaved(gbuffer, params: HBAOParams | None = None, radius: float | None = None, device=None,
                       out=None) -> wp.array:
    """Raw "horizon" AO (H, W) float32 computed on 4x4 deinterleaved layers (see the module
    docstring); ``params.deinterleaved`` is taken as True, its other fields apply (half resolution
    included). ``radius`` as in :func:`~hbao_warp.ao.hbao_raw`; ``out`` is written in place if given."""
    from .fast import AOPlan

    params = params_or_default(params)
    return AOPlan(gbuffer, params.replace(deinterleaved=True), radius=radius, device=device, out=out).run()
