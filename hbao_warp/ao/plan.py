"""One plan for HBAO's speed variants: full or half resolution, interleaved or deinterleaved,
exact or fast math, composed as steps (downsample -> AO pass -> upsample; deinterleave -> layered
pass), every buffer allocated once so that :meth:`AOPlan.run` only launches kernels and can be
timed or captured in a CUDA graph. :func:`~hbao_warp.ao.hbao_raw` uses it for every variant.

The fast path (``HBAOParams(fast_math=True)``) is the lean kernel of :mod:`hbao_warp.ao.lean`,
which :class:`FullResAO` launches on a *packed* depth, the covered depth of every texel (0 where
there is no surface): one 4-byte load per sample instead of a mask load and a depth load. A
G-buffer that promises 0 off the mask (``GBuffer.depth_is_packed``) is read as it is; any other is
packed by :data:`pack_depth_kernel` first. The exact path is the generated kernel of
:mod:`hbao_warp.ao.kernels`. Each pass has a gather floor: its loads without the AO math.
"""

from __future__ import annotations

import math

import warp as wp

from .._device import resolve_device
from .._memory import check_gbuffer, gbuffer_arrays, output_array
from ..params import ATTENUATION_CODE, HBAOParams, params_or_default
from ..raster import GBuffer
from .deinterleave import LAYERS, layer_shape
from .device import covered_depth, slice_noise
from .estimators import BUILTIN, estimator_of
from .gbuffer import resolve_ao_radius
from .kernels import ao_constants, depth_normals_kernel, gbuffer_view, launch_ao, make_kernel
from .deinterleave import Deinterleave
from .lean import launch_dim, lean_inputs, plan_registers
from .tuning import LAYERED_BLOCK_DIM
from .upsample import UPSAMPLE_SHARPNESS, Downsample, Upsample, _check_sharpness, half_intrinsics, half_shape

wp.set_module_options({"enable_backward": False})


# ---------------------------------------------------------------------------------------------
# Packed depth: covered depth or 0, one load per sample
# ---------------------------------------------------------------------------------------------
@wp.kernel
def pack_depth_kernel(depth: wp.array2d(dtype=float), mask: wp.array2d(dtype=wp.bool), out: wp.array2d(dtype=float)):
    j, i = wp.tid()
    out[j, i] = covered_depth(depth, mask, i, j)




@wp.kernel
def horizon_noise_kernel(
    seed: int, directions: int, jitter: int, rotation: wp.array2d(dtype=float), first: wp.array2d(dtype=float)
):
    """The per-pixel rotation (radians) and first-step fraction the "horizon" kernel draws."""
    j, i = wp.tid()
    noise = slice_noise(seed, i, j, rotation.shape[1], directions, jitter)
    rotation[j, i] = noise[0]
    first[j, i] = noise[1]


def horizon_noise(shape, seed: int = 0, directions: int = 8, jitter: bool = True, device=None):
    """``(rotation, first)``, (H, W) float32 arrays: the draws of the "horizon" kernel per pixel."""
    dev = resolve_device(device)
    rotation = wp.empty(shape, dtype=float, device=dev)
    first = wp.empty(shape, dtype=float, device=dev)
    wp.launch(horizon_noise_kernel, dim=shape, inputs=[int(seed), int(directions), int(bool(jitter))],
              outputs=[rotation, first], device=dev)
    return rotation, first


# ---------------------------------------------------------------------------------------------


class FullResAO:
    """The interleaved AO pass over given (H, W) buffers: the exact kernel or (``fast_math``) the
    lean fast-math kernel of :mod:`hbao_warp.ao.lean`.

    ``depth_is_packed`` says ``depth`` already holds the covered depth (0 = no surface; the
    half-resolution buffers are made that way), so the lean kernel needs no pack pass.
    ``max_radius_px`` is the cap in this buffer's pixels (``inf`` for none); the buffer's diagonal
    caps it too, as in :func:`~hbao_warp.ao.hbao_raw`. ``out`` (H, W) float32 is written by
    :meth:`run`. ``max_registers`` caps the lean kernel's registers (:func:`~hbao_warp.ao.lean.lean_kernel`;
    "auto": :func:`~hbao_warp.ao.lean.plan_registers` for this buffer's size).
    """

    def __init__(self, depth, normal, mask, intrinsics, params: HBAOParams, radius: float, device,
                 max_radius_px: float = math.inf, out=None, depth_is_packed: bool = False,
                 max_registers: int | None | str = "auto"):
        self.device = resolve_device(device)
        self.params = params
        self.shape = tuple(depth.shape)
        self.depth, self.normal, self.mask = depth, normal, mask
        self.intrinsics = tuple(float(x) for x in intrinsics)
        self.intr = wp.vec4(*self.intrinsics)
        self.radius = float(radius)
        self.max_radius_px = min(float(max_radius_px), math.hypot(*self.shape))
        self.out = wp.empty(self.shape, dtype=float, device=self.device) if out is None else out
        self.lean = bool(params.fast_math)
        self.packed = None
        if self.lean:
            # The lean fast-math kernel reads the packed depth; the exact one reads depth and mask.
            self.packed = depth if depth_is_packed else wp.empty(self.shape, dtype=float, device=self.device)
            if max_registers == "auto":
                max_registers = plan_registers(True, "full", self.shape)
            self.max_registers = max_registers
            self.kernel = make_kernel(BUILTIN["horizon"], layout="full", fast_math=True, max_registers=max_registers)
            # Flat views: the lean kernel is launched 1-D over the pixels.
            self.inputs = lean_inputs(self.packed, normal, intrinsics, params, self.radius, self.max_radius_px)
        else:
            self.estimator = estimator_of(params)
            self.kernel = make_kernel(self.estimator, shape=self.shape)
            self.gbuffer_view = gbuffer_view(depth, normal, mask)
            self.constants = ao_constants(params, self.shape, intrinsics, self.radius, self.max_radius_px)
        self._needs_pack = self.lean and not depth_is_packed
        self.out_flat = self.out.flatten() if self.lean else None

    def pack(self):
        wp.launch(pack_depth_kernel, dim=self.shape, inputs=[self.depth, self.mask], outputs=[self.packed],
                  device=self.device)

    def run(self) -> wp.array:
        if self._needs_pack:
            self.pack()
        if self.lean:
            wp.launch(self.kernel, dim=launch_dim("full", self.shape[1], self.shape[0]), inputs=self.inputs,
                      outputs=[self.out_flat], device=self.device)
        else:
            launch_ao(self.kernel, self.gbuffer_view, self.constants, self.out, self.device)
        return self.out

    def floor(self, out=None, steps: int | None = None) -> wp.array:
        """Launch the gather floor of this pass into ``out`` (allocated if None) and return it:
        the kernel's body with the AO math switched off (:func:`~hbao_warp.ao.make_kernel` with
        ``floor=True``), so it reads what the kernel reads; the lean (fast-math) one packs first,
        as :meth:`run` does. ``steps`` overrides the samples per direction (for "split", whose
        addresses depend on the horizon found, the benchmark reads ``steps * (1 + normal_rays)``
        texels per direction along the screen-space directions instead)."""
        p = self.params
        out = wp.empty(self.shape, dtype=float, device=self.device) if out is None else out
        steps = p.steps if steps is None else int(steps)
        if self._needs_pack:
            self.pack()
        if self.lean:
            h, w = self.shape
            floor = make_kernel(BUILTIN["horizon"], floor=True, layout="full", fast_math=True,
                                max_registers=self.max_registers)
            wp.launch(floor, dim=launch_dim("full", w, h),
                      inputs=lean_inputs(self.packed, self.normal, self.intrinsics, p, self.radius, self.max_radius_px,
                                         steps),
                      outputs=[out.flatten()], device=self.device)
        else:
            constants = ao_constants(p, self.shape, self.intrinsics, self.radius, self.max_radius_px)
            constants.steps = steps
            # "split" marches its own rays, whose addresses depend on the horizon found: its floor
            # reads as many texels along the screen directions of "horizon".
            floor_of = self.estimator if self.estimator.march == "screen" else BUILTIN["horizon"]
            launch_ao(make_kernel(floor_of, floor=True), self.gbuffer_view, constants, out, self.device)
        return out




def uses_ao_plan(params: HBAOParams) -> bool:
    """Whether ``params`` selects a speed variant of HBAO (which :class:`AOPlan` runs)."""
    return params.estimator == "hbao" and bool(params.fast_math or params.deinterleaved or params.ao_resolution != "full")


class AOPlan:
    """The raw AO of one G-buffer with the variant ``params`` selects, every buffer allocated once.

    ``params.ao_resolution`` "half" runs the AO on a 2x-downsampled G-buffer and upsamples it
    (:mod:`hbao_warp.ao.upsample`); ``params.deinterleaved`` runs it on 4x4 interleaved layers
    (:mod:`hbao_warp.ao.deinterleave`); ``params.fast_math`` uses the lean kernels of
    :mod:`hbao_warp.ao.lean`. ``params.normals == "depth"`` reconstructs the normals on every run.
    :meth:`run` launches only, returns ``out`` ((H, W) float32, written in place), and is safe to
    capture in a CUDA graph.
    """

    def __init__(self, gbuffer: GBuffer, params: HBAOParams | None = None, radius: float | None = None,
                 device=None, out=None):
        self.params = params = params_or_default(params)
        self.shape = check_gbuffer(gbuffer)
        self.radius = resolve_ao_radius(gbuffer, params, radius)
        self.device, depth, normal, mask = gbuffer_arrays(gbuffer, device)
        self.intrinsics = tuple(float(x) for x in gbuffer.intrinsics)
        self.out = output_array(out, self.shape, wp.float32, self.device)
        self._normals_from_depth = None
        if params.normals == "depth":
            self._normals_from_depth = (depth, mask, normal)
            normal = wp.empty(self.shape, dtype=wp.vec3, device=self.device)
        self.normal_used = normal
        cap = float(params.max_radius_pixels or math.inf)  # in full-resolution pixels
        if params.ao_resolution == "half":
            self.inner = HalfResAO(depth, normal, mask, self.intrinsics, params, self.radius, self.device,
                                   max_radius_px=cap, out=self.out)
        elif params.deinterleaved:
            self.inner = DeinterleavedAO(depth, normal, mask, self.intrinsics, params, self.radius, self.device,
                                         max_radius_px=cap, out=self.out, depth_is_packed=gbuffer.depth_is_packed)
        else:
            self.inner = FullResAO(depth, normal, mask, self.intrinsics, params, self.radius, self.device,
                                   max_radius_px=cap, out=self.out, depth_is_packed=gbuffer.depth_is_packed)

    def run(self) -> wp.array:
        if self._normals_from_depth is not None:
            depth, mask, gbuffer_normal = self._normals_from_depth
            wp.launch(depth_normals_kernel, dim=self.shape,
                      inputs=[depth, mask, gbuffer_normal, wp.vec4(*self.intrinsics)], outputs=[self.normal_used],
                      device=self.device)
        return self.inner.run()


class DeinterleavedAO:
    """Deinterleave, then the layered "horizon" kernel into ``out`` (H, W); buffers allocated once.

    ``max_radius_px`` is the cap in this buffer's pixels (``inf`` for none); the diagonal caps it
    too. ``depth_is_packed`` says ``depth`` already holds the covered depth (0 = no surface), so the
    mask need not be read (:class:`~hbao_warp.ao.lean.Deinterleave` reads it all the same where the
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
        self.max_registers = plan_registers(params.fast_math, "deinterleaved", self.shape)
        self.kernel = make_kernel(BUILTIN["horizon"], layout="deinterleaved", fast_math=params.fast_math,
                                  max_registers=self.max_registers)
        self.intrinsics = tuple(float(v) for v in intrinsics)
        self.radius = float(radius)
        self.max_radius_px = min(float(max_radius_px), math.hypot(*self.shape))
        # Flat views: the kernel is launched 1-D over the layer texels.
        self.inputs = lean_inputs(self.layers, normal, intrinsics, params, self.radius, self.max_radius_px)
        self.dim = launch_dim("deinterleaved", self.shape[1], self.shape[0], self.layer_w, self.layer_h)
        self.out_flat = self.out.flatten()
        self._deinterleave = Deinterleave(depth, mask, self.layers, use_mask=bool(self.use_mask))

    def deinterleave(self):
        self._deinterleave.run()

    def run(self) -> wp.array:
        self.deinterleave()
        wp.launch(self.kernel, dim=self.dim, inputs=self.inputs, outputs=[self.out_flat], device=self.device,
                  block_dim=LAYERED_BLOCK_DIM)
        return self.out

    def floor(self, out=None, steps: int | None = None) -> wp.array:
        """The deinterleaved gather floor (the kernel's body with the AO math switched off: its
        threads, loop and loads) into ``out`` (allocated if None), after the deinterleave pass that
        :meth:`run` also does."""
        p = self.params
        out = wp.empty(self.shape, dtype=float, device=self.device) if out is None else out
        self.deinterleave()
        floor = make_kernel(BUILTIN["horizon"], floor=True, layout="deinterleaved", fast_math=p.fast_math,
                            max_registers=self.max_registers)
        wp.launch(floor, dim=self.dim,
                  inputs=lean_inputs(self.layers, self.normal, self.intrinsics, p, self.radius, self.max_radius_px,
                                     steps),
                  outputs=[out.flatten()], device=self.device, block_dim=LAYERED_BLOCK_DIM)
        return out


def hbao_deinterleaved(gbuffer, params: HBAOParams | None = None, radius: float | None = None, device=None,
                       out=None) -> wp.array:
    """Raw "horizon" AO (H, W) float32 computed on 4x4 deinterleaved layers (see the module
    docstring); ``params.deinterleaved`` is taken as True, its other fields apply (half resolution
    included). ``radius`` as in :func:`~hbao_warp.ao.hbao_raw`; ``out`` is written in place if given."""
    params = params_or_default(params)
    return AOPlan(gbuffer, params.replace(deinterleaved=True), radius=radius, device=device, out=out).run()


class HalfResAO:
    """Downsample, AO at half resolution (interleaved or deinterleaved, exact or fast math,
    as ``params`` says), upsample into ``out``; every buffer allocated once. ``max_radius_px`` is
    the cap in full-resolution pixels (``inf`` for none)."""

    def __init__(self, depth, normal, mask, intrinsics, params: HBAOParams, radius: float, device,
                 max_radius_px: float = math.inf, out=None, sharpness: float = UPSAMPLE_SHARPNESS):
        self.device = dev = resolve_device(device)
        self.shape = tuple(depth.shape)
        self.depth, self.normal, self.mask = depth, normal, mask
        self.intr = wp.vec4(*[float(v) for v in intrinsics])
        hshape = half_shape(self.shape)
        self.half_intrinsics = half_intrinsics(intrinsics)
        self.half_intr = wp.vec4(*self.half_intrinsics)
        self.half_depth = wp.zeros(hshape, dtype=float, device=dev)
        self.half_normal = wp.zeros(hshape, dtype=wp.vec3, device=dev)
        self.half_mask = wp.zeros(hshape, dtype=wp.bool, device=dev)
        self.half_ao = wp.empty(hshape, dtype=float, device=dev)
        self.out = wp.empty(self.shape, dtype=float, device=dev) if out is None else out
        self.sharpness = _check_sharpness(sharpness)
        # Flat views and launches made once, so that a replay only launches.
        self._upsample = Upsample(self.half_ao, self.half_depth, self.half_normal, self.half_intr, depth, mask, self.intr,
                                  self.sharpness, self.out, params.fast_math, dev)
        # Background normals are not written (see downsample_kernel): self.half_normal starts at 0
        # and later holds finite normals only.
        self._downsample = Downsample(depth, normal, mask, self.intr, self.half_depth, self.half_normal, self.half_mask,
                                      params.fast_math, dev, background_normals=False)
        inner_params = params.replace(ao_resolution="full")
        args = (self.half_depth, self.half_normal, self.half_mask, self.half_intrinsics, inner_params, radius, dev)
        if params.deinterleaved:
            self.inner = DeinterleavedAO(*args, max_radius_px=0.5 * max_radius_px, out=self.half_ao, depth_is_packed=True)
        else:
            # The half-resolution depth is 0 wherever nothing is covered: it is already packed.
            self.inner = FullResAO(*args, max_radius_px=0.5 * max_radius_px, out=self.half_ao, depth_is_packed=True)

    def downsample(self):
        self._downsample.run()

    def upsample(self):
        self._upsample.run()

    def run(self) -> wp.array:
        self.downsample()
        self.inner.run()
        self.upsample()
        return self.out


def hbao_half(gbuffer: GBuffer, params: HBAOParams | None = None, radius: float | None = None, device=None,
              out=None) -> wp.array:
    """Full-resolution raw AO (H, W) float32, estimated at half resolution and upsampled.

    ``params.ao_resolution`` is ignored (this is the "half" path); its other fields apply
    (``fast_math`` and ``deinterleaved`` choose the half-resolution kernel). ``radius`` as in
    :func:`~hbao_warp.ao.hbao_raw`; ``out`` is written in place if given.
    """
    params = params_or_default(params)
    return AOPlan(gbuffer, params.replace(ao_resolution="half"), radius=radius, device=device, out=out).run()
