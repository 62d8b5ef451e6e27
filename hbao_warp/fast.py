"""Faster AO passes that compute the same estimator as :mod:`hbao_warp.ao`, and the floors they are
measured against.

Specialised kernels (``HBAOParams(specialised=True)``). :func:`specialised_kernel` builds the
"horizon" or "split" kernel for one ``(directions, steps, normal_rays)``: the step loop is unrolled
through ``wp.static`` and every division by ``directions`` or ``steps + 1`` has a constant divisor.
It also reads a *packed* depth, the covered depth of every texel (0 where there is no surface),
made by one pass before the AO, so each sample is one 4-byte load instead of a mask load and a
depth load. Every floating-point operation is the one the generic kernel does, in the same order,
so the output is the same image (bit for bit on the CPU; tests/test_fast.py checks it). Each kernel
lives in its own Warp module (``module="unique"``), so building one does not recompile the others,
and is cached per configuration. Compiling one costs seconds, so the option suits a renderer with
a fixed configuration, not a sweep over many.

Specialised kernels do not pay: on an H100 the unrolled loops raise registers to 95-167 and run
1.2 to 3 times slower than the generic kernels (benchmarks/perf.py, benchmarks/kernel_profile.py);
they stay as that measured comparison. The fast path (``HBAOParams(fast_math=True)``) is the
lean kernel of :mod:`hbao_warp.lean`, which :class:`FullResAO` launches on the packed depth.

Floors. :data:`gather_floor_kernel` reads the texels the generic "horizon" kernel reads for
``Nd x Ns`` (the same addressing, the same per-pixel rotation and jitter draws, the mask first and
the depth only where covered) and sums them, doing no AO math; :data:`packed_gather_floor_kernel`
does the same on the packed depth. :func:`fp32_rate` measures the device's FMA throughput.

:class:`AOPlan` allocates everything one variant needs (full or half resolution, interleaved or
deinterleaved, generic, specialised or fast) once, so that :meth:`AOPlan.run` only launches kernels and
can be timed or captured in a CUDA graph; :func:`~hbao_warp.ao.hbao_raw` uses it for every
non-default variant.
"""

from __future__ import annotations

import math

import numpy as np
import warp as wp

from ._device import resolve_device, time_gpu
from .ao import (
    HALF_PI,
    HIT_EPS,
    REL_EPS,
    TWO_PI,
    _check_gbuffer,
    _check_params,
    _gbuffer_arrays,
    any_perpendicular,
    covered_depth,
    depth_normals_kernel,
    facing_normal,
    falloff,
    projected_radius,
    slice_noise,
    horizon_kernel,
    output_array,
    resolve_ao_radius,
    split_kernel,
    surface_at,
    tangent_plane_depth,
    tangent_sine,
)
from .camera import project, unproject
from .lean import depth_inputs, lean_args, lean_gather_floor_kernel, lean_kernels
from .params import ATTENUATION_CODE, HBAOParams
from .raster import GBuffer

wp.set_module_options({"enable_backward": False})


# ---------------------------------------------------------------------------------------------
# Packed depth: covered depth or 0, one load per sample
# ---------------------------------------------------------------------------------------------
@wp.kernel
def pack_depth_kernel(depth: wp.array2d(dtype=float), mask: wp.array2d(dtype=wp.bool), out: wp.array2d(dtype=float)):
    j, i = wp.tid()
    out[j, i] = covered_depth(depth, mask, i, j)


@wp.func
def packed_surface_at(
    packed: wp.array2d(dtype=float),
    qx: float,
    qy: float,
    own_i: int,
    own_j: int,
    p: wp.vec3,
    n: wp.vec3,
    intr: wp.vec4,
) -> wp.vec3:
    """:func:`hbao_warp.ao.surface_at` reading the packed depth (0 = no surface): the same
    operations in the same order, one load instead of two."""
    if not (qx >= 0.0 and qy >= 0.0 and qx < float(packed.shape[1]) and qy < float(packed.shape[0])):
        return wp.vec3(0.0)
    ti = int(qx)
    tj = int(qy)
    if ti == own_i and tj == own_j:
        return wp.vec3(0.0)
    zt = packed[tj, ti]
    if zt == 0.0:
        return wp.vec3(0.0)
    cx = float(ti) + 0.5
    cy = float(tj) + 0.5
    plane_at_texel = tangent_plane_depth(cx, cy, p, n, intr)
    plane_at_q = tangent_plane_depth(qx, qy, p, n, intr)
    if plane_at_texel > 0.0 and plane_at_q > 0.0:
        zq = zt + (plane_at_q - plane_at_texel)
        if zq > 0.0:
            return unproject(qx, qy, zq, intr)
    return unproject(cx, cy, zt, intr)


# ---------------------------------------------------------------------------------------------
# Specialised kernels
# ---------------------------------------------------------------------------------------------
_KERNELS: dict[tuple, wp.Kernel] = {}


def _check_config(formulation, directions, steps, normal_rays):
    if formulation not in ("horizon", "split"):
        raise ValueError(f"formulation must be 'horizon' or 'split', got {formulation!r}")
    for name, value, lo, hi in (("directions", directions, 1, 256), ("steps", steps, 1, 256), ("normal_rays", normal_rays, 0, 64)):
        if isinstance(value, bool) or not isinstance(value, (int, np.integer)) or not lo <= value <= hi:
            raise ValueError(f"{name} must be an integer in [{lo}, {hi}], got {value!r}")


def specialised_kernel(formulation: str, directions: int, steps: int, normal_rays: int = 0, packed: bool = True) -> wp.Kernel:
    """The "horizon" or "split" kernel with ``directions``, ``steps`` and ``normal_rays`` fixed at
    compile time, cached per configuration in a module of its own.

    The step loop is unrolled (``wp.static``); the direction loop keeps a run-time bound (its
    ``directions`` argument must equal the compiled one), since unrolling it too multiplies the
    code by ``directions`` for little gain. ``packed`` kernels read the packed depth (see
    :data:`pack_depth_kernel`) in place of depth and mask; the mask argument is then unused.
    ``normal_rays`` is ignored for "horizon". Arguments, after ``(depth, normal, mask, intr,
    radius, max_radius_px, directions, steps)``: "split" takes ``normal_rays``, then both take
    ``(bias, attenuation, contrast, seed, jitter, out)``, as the generic kernels do.

    """
    _check_config(formulation, directions, steps, normal_rays)
    if formulation == "horizon":
        normal_rays = 0
    key = (formulation, int(directions), int(steps), int(normal_rays), bool(packed))
    if key not in _KERNELS:
        build = _build_horizon if formulation == "horizon" else _build_split
        _KERNELS[key] = build(*key[1:])
    return _KERNELS[key]


def _build_horizon(directions: int, steps: int, normal_rays: int, packed: bool) -> wp.Kernel:
    # Upper-case names: the kernel's own arguments shadow ``directions`` and ``steps``.
    STEPS = steps
    float_directions = float(directions)
    float_steps_plus_one = float(steps + 1)

    @wp.kernel(enable_backward=False, module="unique")
    def horizon_specialised(
        depth: wp.array2d(dtype=float),
        normal: wp.array2d(dtype=wp.vec3),
        mask: wp.array2d(dtype=wp.bool),
        intr: wp.vec4,
        radius: float,
        max_radius_px: float,
        directions: int,
        steps: int,
        bias: float,
        attenuation: int,
        contrast: float,
        seed: int,
        jitter: int,
        out: wp.array2d(dtype=float),
    ):
        j, i = wp.tid()
        out[j, i] = 1.0
        z = float(0.0)
        if wp.static(packed):
            z = depth[j, i]
        else:
            z = covered_depth(depth, mask, i, j)
        if z == 0.0:
            return
        px = float(i) + 0.5
        py = float(j) + 0.5
        p = unproject(px, py, z, intr)
        n = facing_normal(normal[j, i], p)

        radius_px = projected_radius(radius, z, intr, max_radius_px)
        if radius_px < 1.0:
            return
        step_px = radius_px / wp.static(float_steps_plus_one)

        rotation = float(0.0)
        first = float(1.0)
        if jitter != 0:
            state = wp.rand_init(seed, j * depth.shape[1] + i)
            rotation = wp.randf(state) * TWO_PI / wp.static(float_directions)
            first = wp.randf(state)

        sin_bias = wp.sin(bias)

        total = float(0.0)
        for k in range(directions):
            theta = rotation + float(k) * TWO_PI / wp.static(float_directions)
            dx = wp.cos(theta)
            dy = wp.sin(theta)
            tangent = wp.asin(tangent_sine(px, py, dx, dy, p, n, intr))
            sin_h = wp.sin(wp.min(tangent + bias, HALF_PI))
            occlusion = float(0.0)
            for s in range(wp.static(STEPS)):
                offset = (float(s) + first) * step_px
                sample = wp.vec3(0.0)
                if wp.static(packed):
                    sample = packed_surface_at(depth, px + offset * dx, py + offset * dy, i, j, p, n, intr)
                else:
                    sample = surface_at(depth, mask, px + offset * dx, py + offset * dy, i, j, p, n, intr)
                if sample[2] == 0.0:
                    continue
                h = sample - p
                r = wp.length(h)
                if r >= radius or r <= REL_EPS * z:
                    continue
                sin_s = h[2] / r
                if sin_s > sin_h:
                    occlusion += falloff(r, radius, attenuation) * (sin_s - sin_h)
                    sin_h = sin_s
            total += occlusion

        occlusion_total = total / (wp.static(float_directions) * (1.0 - sin_bias))
        out[j, i] = wp.clamp(1.0 - contrast * occlusion_total, 0.0, 1.0)

    return horizon_specialised


def _build_split(directions: int, steps: int, normal_rays: int, packed: bool) -> wp.Kernel:
    # Upper-case names: the kernel's own arguments shadow ``steps`` and ``normal_rays``.
    STEPS = steps
    NORMAL_RAYS = normal_rays
    float_directions = float(directions)
    float_steps_plus_one = float(steps + 1)
    float_normal_rays = float(max(normal_rays, 1))

    @wp.kernel(enable_backward=False, module="unique")
    def split_specialised(
        depth: wp.array2d(dtype=float),
        normal: wp.array2d(dtype=wp.vec3),
        mask: wp.array2d(dtype=wp.bool),
        intr: wp.vec4,
        radius: float,
        max_radius_px: float,
        directions: int,
        steps: int,
        normal_rays: int,
        bias: float,
        attenuation: int,
        contrast: float,
        seed: int,
        jitter: int,
        out: wp.array2d(dtype=float),
    ):
        j, i = wp.tid()
        out[j, i] = 1.0
        z = float(0.0)
        if wp.static(packed):
            z = depth[j, i]
        else:
            z = covered_depth(depth, mask, i, j)
        if z == 0.0:
            return
        px = float(i) + 0.5
        py = float(j) + 0.5
        p = unproject(px, py, z, intr)
        n = facing_normal(normal[j, i], p)

        radius_px = radius * intr[0] / z
        march = radius
        if max_radius_px > 0.0 and radius_px > max_radius_px:
            march = max_radius_px * z / intr[0]
            radius_px = max_radius_px
        if radius_px < 1.0:
            return
        step = march / wp.static(float_steps_plus_one)
        near_limit = -REL_EPS * z

        t1 = any_perpendicular(n)
        t2 = wp.cross(n, t1)

        state = wp.rand_init(seed, j * depth.shape[1] + i)
        rotation = float(0.0)
        first = float(1.0)
        if jitter != 0:
            rotation = wp.randf(state) * TWO_PI / wp.static(float_directions)
            first = wp.randf(state)

        sin_bias = wp.sin(bias)
        total = float(0.0)
        for k in range(directions):
            theta = rotation + float(k) * TWO_PI / wp.static(float_directions)
            t = wp.cos(theta) * t1 + wp.sin(theta) * t2

            sin_h = sin_bias
            cos_h = wp.cos(bias)
            occlusion = float(0.0)
            for s in range(wp.static(STEPS)):
                q = p + ((float(s) + first) * step) * (cos_h * t + sin_h * n)
                if q[2] >= near_limit:
                    continue
                q_px = project(q, intr)
                sample = wp.vec3(0.0)
                if wp.static(packed):
                    sample = packed_surface_at(depth, q_px[0], q_px[1], i, j, p, n, intr)
                else:
                    sample = surface_at(depth, mask, q_px[0], q_px[1], i, j, p, n, intr)
                if sample[2] == 0.0:
                    continue
                h = sample - p
                r = wp.length(h)
                if r >= radius or r <= REL_EPS * z:
                    continue
                sin_s = wp.dot(h, n) / r
                if sin_s > sin_h:
                    occlusion += falloff(r, radius, attenuation) * (sin_s - sin_h)
                    sin_h = sin_s
                    cos_h = wp.sqrt(wp.max(1.0 - sin_s * sin_s, 0.0))

            if wp.static(NORMAL_RAYS > 0):
                hits = float(0.0)
                for m in range(wp.static(NORMAL_RAYS)):
                    u = 0.5
                    ray_first = float(1.0)
                    if jitter != 0:
                        u = wp.randf(state)
                        ray_first = wp.randf(state)
                    sin_b = sin_h + (float(m) + u) / wp.static(float_normal_rays) * (1.0 - sin_h)
                    cos_b = wp.sqrt(wp.max(1.0 - sin_b * sin_b, 0.0))
                    d = cos_b * t + sin_b * n
                    # A run-time loop: the march stops at its first hit (a break cannot be unrolled).
                    for s in range(steps):
                        dist = (float(s) + ray_first) * step
                        q = p + dist * d
                        if q[2] >= near_limit:
                            break
                        q_px = project(q, intr)
                        sample = wp.vec3(0.0)
                        if wp.static(packed):
                            sample = packed_surface_at(depth, q_px[0], q_px[1], i, j, p, n, intr)
                        else:
                            sample = surface_at(depth, mask, q_px[0], q_px[1], i, j, p, n, intr)
                        if sample[2] == 0.0:
                            continue
                        if -sample[2] < -q[2] * (1.0 - HIT_EPS):
                            hits += falloff(dist, radius, attenuation)
                            break
                occlusion += (1.0 - sin_h) * hits / wp.static(float_normal_rays)
            total += occlusion

        occlusion_total = total / (wp.static(float_directions) * (1.0 - sin_bias))
        out[j, i] = wp.clamp(1.0 - contrast * occlusion_total, 0.0, 1.0)

    return split_specialised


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
def packed_gather_floor_kernel(
    packed: wp.array2d(dtype=float),
    normal: wp.array2d(dtype=wp.vec3),
    intr: wp.vec4,
    radius: float,
    max_radius_px: float,
    directions: int,
    steps: int,
    seed: int,
    jitter: int,
    out: wp.array2d(dtype=float),
):
    """:data:`gather_floor_kernel` on the packed depth: one load per sample, as the specialised
    kernels read."""
    j, i = wp.tid()
    z = packed[j, i]
    if z == 0.0:
        out[j, i] = 0.0
        return
    nrm = normal[j, i]
    total = z + nrm[0] + nrm[1] + nrm[2]
    radius_px = projected_radius(radius, z, intr, max_radius_px)
    if radius_px >= 1.0:
        step_px = radius_px / float(steps + 1)
        noise = slice_noise(seed, i, j, packed.shape[1], directions, jitter)
        rotation = noise[0]
        first = noise[1]
        px = float(i) + 0.5
        py = float(j) + 0.5
        w = float(packed.shape[1])
        h = float(packed.shape[0])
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
                        total += packed[tj, ti]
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
    """The interleaved AO pass over given (H, W) buffers: the exact kernel, the specialised one, or
    (``fast_math``) the lean fast-math kernel of :mod:`hbao_warp.lean`.

    ``depth_is_packed`` says ``depth`` already holds the covered depth (0 = no surface; the
    half-resolution buffers are made that way), so no pack pass is needed. ``max_radius_px`` is
    the cap in this buffer's pixels (``inf`` for none); the buffer's diagonal caps it too, as in
    :func:`~hbao_warp.ao.hbao_raw`. ``out`` (H, W) float32 is written by :meth:`run`.
    """

    def __init__(self, depth, normal, mask, intrinsics, params: HBAOParams, radius: float, device,
                 max_radius_px: float = math.inf, out=None, depth_is_packed: bool = False):
        self.device = resolve_device(device)
        self.params = params
        self.shape = tuple(depth.shape)
        self.depth, self.normal, self.mask = depth, normal, mask
        self.intr = wp.vec4(*[float(x) for x in intrinsics])
        self.radius = float(radius)
        self.max_radius_px = min(float(max_radius_px), math.hypot(*self.shape))
        self.out = wp.empty(self.shape, dtype=float, device=self.device) if out is None else out
        # The lean fast-math kernel (fast_math) and the unrolled one read the packed depth.
        self.lean = bool(params.fast_math)
        self.reads_packed = bool(params.specialised or params.fast_math)
        self.packed = None
        if self.reads_packed:
            self.packed = depth if depth_is_packed else wp.empty(self.shape, dtype=float, device=self.device)
        head, tail = _estimator_args(params)
        if self.lean:
            self.kernel = lean_kernels(fast_math=True)[0]
            inv_f, inv_radius = lean_args(intrinsics, self.radius)
            h, w = self.shape
            # Flat views: the lean kernel is launched 1-D over the pixels.
            self.inputs = [*depth_inputs(self.packed), normal.flatten(), self.intr, inv_f, w, h, self.radius, inv_radius,
                           self.max_radius_px, *head, *tail]
        else:
            if self.reads_packed:  # specialised
                normal_rays = params.normal_rays if params.formulation == "split" else 0
                self.kernel = specialised_kernel(params.formulation, params.directions, params.steps, normal_rays)
            else:
                self.kernel = horizon_kernel if params.formulation == "horizon" else split_kernel
            if params.formulation == "split":
                head = head + [params.normal_rays]
            depth_in = self.packed if self.reads_packed else depth
            self.inputs = [depth_in, normal, mask, self.intr, self.radius, self.max_radius_px, *head, *tail]
        self._needs_pack = self.reads_packed and not depth_is_packed
        self.out_flat = self.out.flatten() if self.lean else None

    def pack(self):
        wp.launch(pack_depth_kernel, dim=self.shape, inputs=[self.depth, self.mask], outputs=[self.packed],
                  device=self.device)

    def run(self) -> wp.array:
        if self._needs_pack:
            self.pack()
        if self.lean:
            wp.launch(self.kernel, dim=self.shape[0] * self.shape[1], inputs=self.inputs, outputs=[self.out_flat],
                      device=self.device)
        else:
            wp.launch(self.kernel, dim=self.shape, inputs=self.inputs, outputs=[self.out], device=self.device)
        return self.out

    def floor(self, out=None, steps: int | None = None) -> wp.array:
        """Launch the gather floor of this pass into ``out`` (allocated if None) and return it:
        generic passes read mask + depth, specialised ones pack first (as :meth:`run` does) and
        read the packed depth, the lean (fast-math) one has the lean kernel's own loop and loads
        (:data:`~hbao_warp.lean.lean_gather_floor_kernel`). ``steps`` overrides the samples per direction (for "split", whose
        addresses depend on the horizon found, the benchmark reads ``steps * (1 + normal_rays)``
        texels per direction along the screen-space directions instead)."""
        p = self.params
        out = wp.empty(self.shape, dtype=float, device=self.device) if out is None else out
        steps = p.steps if steps is None else int(steps)
        common = [self.intr, self.radius, self.max_radius_px, p.directions, steps, p.seed, int(p.jitter)]
        if self._needs_pack:
            self.pack()
        if self.lean:
            h, w = self.shape
            wp.launch(lean_gather_floor_kernel, dim=h * w,
                      inputs=[*depth_inputs(self.packed), self.normal.flatten(), self.intr, w, h, self.radius,
                              self.max_radius_px, p.directions, steps, p.seed, int(p.jitter)],
                      outputs=[out.flatten()], device=self.device)
        elif self.reads_packed:
            wp.launch(packed_gather_floor_kernel, dim=self.shape, inputs=[self.packed, self.normal, *common],
                      outputs=[out], device=self.device)
        else:
            wp.launch(gather_floor_kernel, dim=self.shape, inputs=[self.depth, self.normal, self.mask, *common],
                      outputs=[out], device=self.device)
        return out


def uses_ao_plan(params: HBAOParams) -> bool:
    """Whether ``params`` selects a performance variant (which :class:`AOPlan` runs)."""
    return bool(params.specialised or params.fast_math or params.deinterleaved or params.ao_resolution != "full")


class AOPlan:
    """The raw AO of one G-buffer with the variant ``params`` selects, every buffer allocated once.

    ``params.ao_resolution`` "half" runs the AO on a 2x-downsampled G-buffer and upsamples it
    (:mod:`hbao_warp.upsample`); ``params.deinterleaved`` runs it on 4x4 interleaved layers
    (:mod:`hbao_warp.deinterleave`); ``params.specialised`` uses :func:`specialised_kernel`.
    ``params.normals == "depth"`` reconstructs the normals on every run. :meth:`run` launches
    only, returns ``out`` ((H, W) float32, written in place), and is safe to capture in a CUDA graph.
    """

    def __init__(self, gbuffer: GBuffer, params: HBAOParams | None = None, radius: float | None = None,
                 device=None, out=None):
        self.params = params = _check_params(params)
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
