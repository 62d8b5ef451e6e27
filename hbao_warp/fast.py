"""Faster AO passes that compute the same estimator as :mod:`hbao_warp.ao`, and the floors they are
measured against.

The fast path (``HBAOParams(fast_math=True)``) is the lean kernel of :mod:`hbao_warp.lean`,
which :class:`FullResAO` launches on a *packed* depth, the covered depth of every texel (0 where
there is no surface): one 4-byte load per sample instead of a mask load and a depth load. A
G-buffer that promises 0 off the mask (``GBuffer.depth_is_packed``) is read as it is; any other is
packed by :data:`pack_depth_kernel` first.

Kernels compiled per ``(directions, steps)`` with the step loop unrolled through ``wp.static``
were tried and removed: on an H100 they were slower than the generic kernel at every size
(registers and code grow with the unrolled samples), so the generic kernels are the exact path.

Floors. :data:`gather_floor_kernel` reads the texels the generic "horizon" kernel reads for
``Nd x Ns`` (the same addressing, the same per-pixel rotation and jitter draws, the mask first and
the depth only where covered) and sums them, doing no AO math; the lean kernels' floors are in
:mod:`hbao_warp.lean`. :func:`fp32_rate` measures the device's FMA throughput.

:class:`AOPlan` allocates everything one variant needs (full or half resolution, interleaved or
deinterleaved, generic or fast) once, so that :meth:`AOPlan.run` only launches kernels and can be
timed or captured in a CUDA graph; :func:`~hbao_warp.ao.hbao_raw` uses it for every
non-default variant.
"""

from __future__ import annotations

import math

import warp as wp

from ._device import resolve_device, time_gpu
from .ao import (
    TWO_PI,
    _check_gbuffer,
    _gbuffer_arrays,
    covered_depth,
    depth_normals_kernel,
    projected_radius,
    slice_noise,
    horizon_kernel,
    output_array,
    resolve_ao_radius,
    split_kernel,
)
from .lean import depth_inputs, lean_args, lean_gather_floor_kernel, lean_kernels, packed_launch_dim, plan_registers
from .params import ATTENUATION_CODE, HBAOParams, params_or_default
from .raster import GBuffer

wp.set_module_options({"enable_backward": False})


# ---------------------------------------------------------------------------------------------
# Packed depth: covered depth or 0, one load per sample
# ---------------------------------------------------------------------------------------------
@wp.kernel
def pack_depth_kernel(depth: wp.array2d(dtype=float), mask: wp.array2d(dtype=wp.bool), out: wp.array2d(dtype=float)):
    j, i = wp.tid()
    out[j, i] = covered_depth(depth, mask, i, j)


# ---------------------------------------------------------------------------------------------
# Floors: the same reads, no AO math
# ---------------------------------------------------------------------------------------------
@wp.kernel
def gather_floor_kernel(
    depth: wp.array2d(dtype=float),
    normal: wp.array2d(dtype=wp.vec3),
    mask: wp.array2d(dtype=wp.bool),
    intr: wp.vec4,
    radius: float,
    max_radius_px: float,
    directions: int,
    steps: int,
    seed: int,
    jitter: int,
    out: wp.array2d(dtype=float),
):
    """Reads what the generic "horizon" kernel reads (centre mask, depth and normal; per sample the
    mask, and the depth where covered, of texel ``floor(q)``) and writes their sum, so no load can
    be dropped. Background and ``R_px < 1`` pixels stop where the AO kernel stops."""
    j, i = wp.tid()
    z = covered_depth(depth, mask, i, j)
    if z == 0.0:
        out[j, i] = 0.0
        return
    nrm = normal[j, i]
    total = z + nrm[0] + nrm[1] + nrm[2]
    radius_px = projected_radius(radius, z, intr, max_radius_px)
    if radius_px >= 1.0:
        step_px = radius_px / float(steps + 1)
        noise = slice_noise(seed, i, j, depth.shape[1], directions, jitter)
        rotation = noise[0]
        first = noise[1]
        px = float(i) + 0.5
        py = float(j) + 0.5
        w = float(depth.shape[1])
        h = float(depth.shape[0])
        for k in range(directions):
            theta = rotation + float(k) * TWO_PI / float(directions)
            dx = wp.cos(theta)
            dy = wp.sin(theta)
            for s in range(steps):
                offset = (float(s) + first) * step_px
                qx = px + offset * dx
                qy = py + offset * dy
                if qx >= 0.0 and qy >= 0.0 and qx < w and qy < h:
                    ti = int(qx)
                    tj = int(qy)
                    if ti != i or tj != j:
                        total += covered_depth(depth, mask, ti, tj)
    out[j, i] = total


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
# FP32 rate
# ---------------------------------------------------------------------------------------------
FMA_CHAINS = 8  # independent chains per thread, so the FMA pipes never wait on a result


@wp.kernel
def fma_kernel(iterations: int, m: float, c: float, out: wp.array(dtype=float)):
    """``x <- x * m + c`` on FMA_CHAINS independent chains per thread (2 FLOP per step each)."""
    tid = wp.tid()
    x0 = float(tid) * 1.0e-9
    x1 = x0 + 0.1
    x2 = x0 + 0.2
    x3 = x0 + 0.3
    x4 = x0 + 0.4
    x5 = x0 + 0.5
    x6 = x0 + 0.6
    x7 = x0 + 0.7
    for _ in range(iterations):
        x0 = x0 * m + c
        x1 = x1 * m + c
        x2 = x2 * m + c
        x3 = x3 * m + c
        x4 = x4 * m + c
        x5 = x5 * m + c
        x6 = x6 * m + c
        x7 = x7 * m + c
    out[tid] = x0 + x1 + x2 + x3 + x4 + x5 + x6 + x7


def fp32_rate(device=None, threads: int | None = None, iterations: int | None = None, repeats: int = 10) -> dict:
    """Measured FP32 FMA throughput of ``device``: ``{"gflops", "ms", "threads", "iterations", "clock"}``.

    Each thread runs 8 independent chains of ``x * m + c`` (one FMA, 2 FLOP, on CUDA, where
    contraction is on); the median of ``repeats`` timed launches is used. Defaults: 2^21 threads
    x 2048 iterations on CUDA (about 69 GFLOP), a small load on the CPU.
    """
    dev = resolve_device(device)
    if threads is None:
        threads = (1 << 21) if dev.is_cuda else 1024
    if iterations is None:
        iterations = 2048 if dev.is_cuda else 256
    out = wp.empty(threads, dtype=float, device=dev)
    # m just below 1 and c small keep every chain finite and away from denormals.
    args = [int(iterations), 0.999, 1.0e-3]
    t = time_gpu(lambda: wp.launch(fma_kernel, dim=threads, inputs=args, outputs=[out], device=dev), dev,
                 warmup=2, repeats=repeats)
    flops = 2.0 * FMA_CHAINS * threads * iterations
    return {"gflops": flops / (t["median_ms"] * 1e-3) / 1e9, "ms": t["median_ms"], "threads": threads,
            "iterations": iterations, "clock": t["clock"], "out": out}


# ---------------------------------------------------------------------------------------------
# Plans: every buffer allocated once, run() only launches
# ---------------------------------------------------------------------------------------------
def _estimator_args(params: HBAOParams) -> tuple[list, list]:
    """The generic kernels' arguments after (depth, normal, mask, intr, radius, max_radius_px)."""
    head = [params.directions, params.steps]
    tail = [math.radians(params.angle_bias), ATTENUATION_CODE[params.attenuation], float(params.contrast),
            params.seed, int(params.jitter)]
    return head, tail


class FullResAO:
    """The interleaved AO pass over given (H, W) buffers: the exact kernel or (``fast_math``) the
    lean fast-math kernel of :mod:`hbao_warp.lean`.

    ``depth_is_packed`` says ``depth`` already holds the covered depth (0 = no surface; the
    half-resolution buffers are made that way), so the lean kernel needs no pack pass.
    ``max_radius_px`` is the cap in this buffer's pixels (``inf`` for none); the buffer's diagonal
    caps it too, as in :func:`~hbao_warp.ao.hbao_raw`. ``out`` (H, W) float32 is written by
    :meth:`run`. ``max_registers`` caps the lean kernel's registers (:func:`~hbao_warp.lean.lean_kernels`;
    "auto": :func:`~hbao_warp.lean.plan_registers` for this buffer's size).
    """

    def __init__(self, depth, normal, mask, intrinsics, params: HBAOParams, radius: float, device,
                 max_radius_px: float = math.inf, out=None, depth_is_packed: bool = False,
                 max_registers: int | None | str = "auto"):
        self.device = resolve_device(device)
        self.params = params
        self.shape = tuple(depth.shape)
        self.depth, self.normal, self.mask = depth, normal, mask
        self.intr = wp.vec4(*[float(x) for x in intrinsics])
        self.radius = float(radius)
        self.max_radius_px = min(float(max_radius_px), math.hypot(*self.shape))
        self.out = wp.empty(self.shape, dtype=float, device=self.device) if out is None else out
        self.lean = bool(params.fast_math)
        self.packed = None
        head, tail = _estimator_args(params)
        if self.lean:
            # The lean fast-math kernel reads the packed depth; the exact one reads depth and mask.
            self.packed = depth if depth_is_packed else wp.empty(self.shape, dtype=float, device=self.device)
            if max_registers == "auto":
                max_registers = plan_registers(True, "interleaved", self.shape)
            self.kernel = lean_kernels(fast_math=True, max_registers=max_registers)[0]
            inv_f, inv_radius = lean_args(intrinsics, self.radius)
            h, w = self.shape
            # Flat views: the lean kernel is launched 1-D over the pixels.
            self.inputs = [*depth_inputs(self.packed), normal.flatten(), self.intr, inv_f, w, h, self.radius, inv_radius,
                           self.max_radius_px, *head, *tail]
        else:
            self.kernel = horizon_kernel if params.formulation == "horizon" else split_kernel
            if params.formulation == "split":
                head = head + [params.normal_rays]
            self.inputs = [depth, normal, mask, self.intr, self.radius, self.max_radius_px, *head, *tail]
        self._needs_pack = self.lean and not depth_is_packed
        self.out_flat = self.out.flatten() if self.lean else None

    def pack(self):
        wp.launch(pack_depth_kernel, dim=self.shape, inputs=[self.depth, self.mask], outputs=[self.packed],
                  device=self.device)

    def run(self) -> wp.array:
        if self._needs_pack:
            self.pack()
        if self.lean:
            wp.launch(self.kernel, dim=packed_launch_dim(self.shape[1], self.shape[0]), inputs=self.inputs,
                      outputs=[self.out_flat], device=self.device)
        else:
            wp.launch(self.kernel, dim=self.shape, inputs=self.inputs, outputs=[self.out], device=self.device)
        return self.out

    def floor(self, out=None, steps: int | None = None) -> wp.array:
        """Launch the gather floor of this pass into ``out`` (allocated if None) and return it:
        the generic pass reads mask + depth, the lean (fast-math) one packs first (as :meth:`run`
        does) and has the lean kernel's own loop and loads
        (:data:`~hbao_warp.lean.lean_gather_floor_kernel`). ``steps`` overrides the samples per
        direction (for "split", whose addresses depend on the horizon found, the benchmark reads
        ``steps * (1 + normal_rays)`` texels per direction along the screen-space directions
        instead)."""
        p = self.params
        out = wp.empty(self.shape, dtype=float, device=self.device) if out is None else out
        steps = p.steps if steps is None else int(steps)
        common = [self.intr, self.radius, self.max_radius_px, p.directions, steps, p.seed, int(p.jitter)]
        if self._needs_pack:
            self.pack()
        if self.lean:
            h, w = self.shape
            wp.launch(lean_gather_floor_kernel, dim=packed_launch_dim(w, h),
                      inputs=[*depth_inputs(self.packed), self.normal.flatten(), self.intr, w, h, self.radius,
                              self.max_radius_px, p.directions, steps, p.seed, int(p.jitter)],
                      outputs=[out.flatten()], device=self.device)
        else:
            wp.launch(gather_floor_kernel, dim=self.shape, inputs=[self.depth, self.normal, self.mask, *common],
                      outputs=[out], device=self.device)
        return out


def uses_ao_plan(params: HBAOParams) -> bool:
    """Whether ``params`` selects a performance variant (which :class:`AOPlan` runs)."""
    return bool(params.fast_math or params.deinterleaved or params.ao_resolution != "full")


class AOPlan:
    """The raw AO of one G-buffer with the variant ``params`` selects, every buffer allocated once.

    ``params.ao_resolution`` "half" runs the AO on a 2x-downsampled G-buffer and upsamples it
    (:mod:`hbao_warp.upsample`); ``params.deinterleaved`` runs it on 4x4 interleaved layers
    (:mod:`hbao_warp.deinterleave`); ``params.fast_math`` uses the lean kernels of
    :mod:`hbao_warp.lean`. ``params.normals == "depth"`` reconstructs the normals on every run.
    :meth:`run` launches only, returns ``out`` ((H, W) float32, written in place), and is safe to
    capture in a CUDA graph.
    """

    def __init__(self, gbuffer: GBuffer, params: HBAOParams | None = None, radius: float | None = None,
                 device=None, out=None):
        self.params = params = params_or_default(params)
        self.shape = _check_gbuffer(gbuffer)
        self.radius = resolve_ao_radius(gbuffer, params, radius)
        self.device, depth, normal, mask = _gbuffer_arrays(gbuffer, device)
        self.intrinsics = tuple(float(x) for x in gbuffer.intrinsics)
        self.out = output_array(out, self.shape, wp.float32, self.device)
        self._normals_from_depth = None
        if params.normals == "depth":
            self._normals_from_depth = (depth, mask, normal)
            normal = wp.empty(self.shape, dtype=wp.vec3, device=self.device)
        self.normal_used = normal
        cap = float(params.max_radius_pixels or math.inf)  # in full-resolution pixels
        if params.ao_resolution == "half":
            from .upsample import HalfResAO

            self.inner = HalfResAO(depth, normal, mask, self.intrinsics, params, self.radius, self.device,
                                   max_radius_px=cap, out=self.out)
        elif params.deinterleaved:
            from .deinterleave import DeinterleavedAO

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
