"""Ray-traced ambient obscurance: the ground truth every screen-space estimate is measured against.

For every covered G-buffer pixel the reference shoots hemisphere rays from the SAME surface point
the estimator sees, ``P = unproject(pixel centre, depth)``, around the G-buffer normal, against
the scene's triangles (a :class:`warp.Mesh`). A ray that hits at distance ``r < R`` occludes by
``W(r)`` (the estimator's attenuation), so

    A = 1 - E[W(r) * hit]

with directions drawn uniformly in solid angle (``"uniform"``, what HBAO integrates) or
cosine-weighted (``"cosine"``).

Design choices:

* The work is done in **view space**: the mesh vertices are transformed once with
  :meth:`Camera.to_view`, so ``P`` and the normal come straight from the G-buffer without a
  round trip to world coordinates (and the float32 positions stay small near the camera).
* Self-intersection: the ray starts at ``P + n * eps`` and hits closer than ``eps`` along the
  ray are ignored (the query starts ``eps`` further along the ray), with
  ``eps = 1e-4 * (|P| + min(R, |P|)) + 32 * 2^-24 * max |v|``: a part relative to the distance
  from the camera (float32 positions carry errors relative to it; capping R's share keeps a
  huge radius from pushing the origin off the geometry), and a part for the rounding of the
  view-space vertices ``v`` themselves, which holds when the eye is within 1e-6 of a surface
  and ``|P|`` is tiny. An open plane therefore gives exactly ``A = 1``. Occluders
  nearer than ``eps`` (far below a pixel's footprint) are missed. The normal is taken as
  given: with interpolated (smooth) G-buffer normals, rays below a triangle's own plane see
  the mesh itself, so use geometric normals (the rasteriser's default) for ground truth.
* The estimator is progressive: ``batch`` samples per pixel per launch, accumulated in float64.
  With ``sampler="random"`` the samples are independent and the standard error comes from their
  variance. With ``sampler="stratified"`` each batch is a Hammersley set of ``batch`` points,
  randomly shifted (Cranley-Patterson rotation) per pixel and batch, so batches are independent
  replicates and the standard error comes from the spread of the batch means; this converges
  faster on smooth occluders (about 5x lower error at 512 rays in the corner test) but needs
  several batches for an honest error estimate, so it checks ``target_stderr`` only from the
  8th batch on. Its error estimate is honest on average over pixels; a single pixel whose
  occluder edge lines up with the strata can report 0 while its error is below 1 / batch.
* Random numbers: ``wp.rand_init(batch_seed, pixel_index)`` with ``batch_seed`` derived on the
  host from ``(seed, batch_index)``, so CPU and CUDA draw the same numbers.
"""

from __future__ import annotations

import hashlib
import json
import math
import os
import time
import warnings
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import warp as wp

from ._device import resolve_device
from .camera import Camera, unproject
from .params import ATTENUATION_CODE, ATTENUATIONS
from .scene import check_scene_and_camera

# No gradients are taken through these kernels: no backward code (half the compile time).
wp.set_module_options({"enable_backward": False})

WEIGHTINGS = ("uniform", "cosine")
SAMPLERS = ("random", "stratified")
WEIGHTING_CODE = {"uniform": 0, "cosine": 1}
# How the tracer's BVH is built (warp.Mesh's bvh_constructor; "lbvh" builds on the GPU, and on
# the CPU Warp falls back to "sah") and in which order its threads take the pixels: "rows" (thread
# (j, i) is pixel (i, j)) or "tiles" (consecutive threads in RAY_TILE x RAY_TILE blocks).
BVH_CONSTRUCTORS = ("sah", "median", "lbvh")
RAY_ORDERS = ("rows", "tiles")
RAY_TILE = 8

# Self-intersection offset: eps = EPS_REL * (|P| + min(R, |P|)) + mesh_eps, where mesh_eps is
# EPS_MESH_ULPS float32 rounding steps of the largest view-space vertex coordinate: the triangles'
# own rounding, which does not shrink with |P| when the eye is close to a surface.
EPS_REL = 1e-4
EPS_MESH_ULPS = 32


def mesh_epsilon(view_points) -> float:
    """The absolute part of the self-intersection offset for a mesh with these view-space vertices."""
    return EPS_MESH_ULPS * 2.0**-24 * float(np.max(np.abs(np.asarray(view_points, dtype=np.float32))))
# Batches a stratified run takes before its batch-mean error estimate is trusted for stopping.
MIN_STRATIFIED_BATCHES = 8
# Bump when the estimator or the cache format changes, so entries made by an older version are
# not reused (they are named by another key, and their recorded provenance differs).
CACHE_VERSION = 3
# The bounds on work, the same for the API, sweeps and the command line: rays a pixel, and rays
# of one reference in all (a 1920x1080 frame at 32768 rays a pixel).
REFERENCE_MAX_SAMPLES = 65536
REFERENCE_MAX_RAYS = 2**36


class ReferenceCacheWarning(UserWarning):
    """A reference cache entry failed its checks: it was set aside and the reference traced again."""


@dataclass
class ReferenceResult:
    """A ray-traced visibility image.

    visibility: (H, W) float32 ambient visibility in [0, 1]; 1 on background.
    stderr: (H, W) float32 standard error of each pixel's visibility; 0 on background.
    samples: rays per covered pixel actually taken.
    converged: True when ``target_stderr`` was given and every covered pixel met it.
    mask: (H, W) bool coverage (the G-buffer's).
    radius, weighting, attenuation, sampler, seed: what was estimated.
    elapsed_ms: wall time of the call (mesh build and tracing; the G-buffer if rasterised here).
    cached: True when :func:`reference_ao_cached` read it from its cache instead of tracing it.
    """

    visibility: np.ndarray
    stderr: np.ndarray
    samples: int
    converged: bool
    mask: np.ndarray
    radius: float
    weighting: str
    attenuation: str
    elapsed_ms: float
    sampler: str = "random"
    seed: int = 0
    cached: bool = False

    @property
    def max_stderr(self) -> float:
        """Largest standard error over covered pixels (0 if none are covered)."""
        return float(self.stderr[self.mask].max()) if self.mask.any() else 0.0


# -- kernels --------------------------------------------------------------------------------


@wp.func
def tangent_frame(n: wp.vec3) -> wp.mat33:
    """Orthonormal basis with ``n`` as third column (Duff et al. 2017, branchless up to the sign)."""
    s = 1.0
    if n[2] < 0.0:
        s = -1.0
    a = -1.0 / (s + n[2])
    b = n[0] * n[1] * a
    t1 = wp.vec3(1.0 + s * n[0] * n[0] * a, s * b, -s * n[0])
    t2 = wp.vec3(b, s + n[1] * n[1] * a, -n[1])
    return wp.matrix_from_cols(t1, t2, n)


@wp.func
def radical_inverse2(k: int) -> float:
    """Van der Corput radical inverse of ``k`` in base 2."""
    inv = float(0.0)
    f = float(0.5)
    m = k
    while m > 0:
        if (m & 1) == 1:
            inv += f
        m = m >> 1
        f *= 0.5
    return inv


@wp.func
def hemisphere_dir(u1: float, u2: float, weighting: int) -> wp.vec3:
    """Direction in the local frame (z = normal): uniform solid angle (0) or cosine-weighted (1)."""
    cos_t = u1
    if weighting == 1:
        cos_t = wp.sqrt(wp.max(1.0 - u1, 0.0))
    sin_t = wp.sqrt(wp.max(1.0 - cos_t * cos_t, 0.0))
    phi = 2.0 * wp.pi * u2
    return wp.vec3(sin_t * wp.cos(phi), sin_t * wp.sin(phi), cos_t)


@wp.func
def falloff(r: float, radius: float, attenuation: int) -> float:
    """W(r), the estimator's attenuation: codes as in ``params.ATTENUATION_CODE``."""
    x = r / radius
    if attenuation == 2:
        return wp.max(1.0 - x * x, 0.0)
    if attenuation == 1:
        return wp.max(1.0 - x, 0.0)
    return 1.0


@wp.struct
class RayStart:
    """Where a pixel's hemisphere rays start: the frame around its normal, the self-intersection
    offset ``eps``, and the origin ``P + n eps``."""

    frame: wp.mat33
    eps: float
    origin: wp.vec3


@wp.func
def ray_start(depth: wp.array2d(dtype=wp.float32), normal: wp.array2d(dtype=wp.vec3), intr: wp.vec4, i: int, j: int,
              radius: float, eps_rel: float, eps_abs: float) -> RayStart:
    """The reference's ray origin and frame at pixel (i, j); the screen-space oracles start theirs
    the same way, so that both trace the same rays."""
    p = unproject(float(i) + 0.5, float(j) + 0.5, depth[j, i], intr)
    n = wp.normalize(normal[j, i])
    r = RayStart()
    r.frame = tangent_frame(n)
    r.eps = eps_rel * (wp.length(p) + wp.min(radius, wp.length(p))) + eps_abs
    r.origin = p + n * r.eps
    return r


@wp.func
def stratified_pair(k: int, inv_batch: float, shift1: float, shift2: float) -> wp.vec2:
    """Point k of the batch's stratified set (a Cranley-Patterson-shifted (k + 0.5)/N, radical
    inverse pair), wrapped into [0, 1)."""
    u1 = (float(k) + 0.5) * inv_batch + shift1
    u2 = radical_inverse2(k) + shift2
    return wp.vec2(u1 - wp.floor(u1), u2 - wp.floor(u2))


@wp.struct
class RayBatch:
    """One pixel's batch of hemisphere rays as the reference draws them (:func:`ray_batch`): where
    they start, the noise state, the stratified set's shift, and the last direction drawn."""

    ray: RayStart
    state: wp.uint32
    shift1: float
    shift2: float
    inv_batch: float
    d: wp.vec3


@wp.func
def ray_batch(depth: wp.array2d(dtype=wp.float32), normal: wp.array2d(dtype=wp.vec3), intr: wp.vec4, i: int, j: int,
              radius: float, eps_rel: float, eps_abs: float, batch_seed: int, batch: int) -> RayBatch:
    """The batch of ``batch`` rays at pixel (i, j), noise seeded by ``batch_seed`` and the pixel."""
    b = RayBatch()
    b.ray = ray_start(depth, normal, intr, i, j, radius, eps_rel, eps_abs)
    state = wp.rand_init(batch_seed, j * depth.shape[1] + i)
    # Cranley-Patterson shift of the stratified point set (drawn for random sampling too).
    b.shift1 = wp.randf(state)
    b.shift2 = wp.randf(state)
    b.state = state
    b.inv_batch = 1.0 / float(batch)
    return b


@wp.func
def next_direction(b: RayBatch, k: int, stratified: int, weighting: int) -> RayBatch:
    """``b`` with ray ``k``'s direction in ``b.d``: point k of the stratified set, or (``stratified``
    0) two random draws, which advance ``b.state``."""
    u = wp.vec2(0.0)
    if stratified == 1:
        u = stratified_pair(k, b.inv_batch, b.shift1, b.shift2)
    else:
        state = b.state
        u1 = wp.randf(state)
        u2 = wp.randf(state)
        b.state = state
        u = wp.vec2(u1, u2)
    b.d = b.ray.frame * hemisphere_dir(u[0], u[1], weighting)
    return b


@wp.func
def _trace_pixel(
    mesh: wp.uint64,
    depth: wp.array2d(dtype=wp.float32),
    normal: wp.array2d(dtype=wp.vec3),
    intr: wp.vec4,
    i: int,
    j: int,
    radius: float,
    weighting: int,
    attenuation: int,
    stratified: int,
    batch: int,
    batch_seed: int,
    eps_rel: float,
    eps_abs: float,
    anyhit: int,
) -> wp.vec2:
    """The sum and the sum of squares of one batch's occlusions at covered pixel (i, j).

    ``anyhit`` 1: without attenuation a ray asks only whether anything lies within R, so the
    first hit the BVH finds ends it (the same answer as the closest hit's, found sooner)."""
    b = ray_batch(depth, normal, intr, i, j, radius, eps_rel, eps_abs, batch_seed, batch)
    eps = b.ray.eps
    s = float(0.0)
    s2 = float(0.0)
    for k in range(batch):
        b = next_direction(b, k, stratified, weighting)
        d = b.d
        # Ignore hits closer than eps along the ray: start the query there.
        start = b.ray.origin + d * eps
        occ = float(0.0)
        if attenuation == 0 and anyhit != 0:
            if wp.mesh_query_ray_anyhit(mesh, start, d, radius - eps):
                occ = 1.0
        else:
            q = wp.mesh_query_ray(mesh, start, d, radius - eps)
            if q.result:
                occ = falloff(q.t + eps, radius, attenuation)
        s += occ
        s2 += occ * occ
    return wp.vec2(s, s2)


@wp.func
def _accumulate(j: int, i: int, sums: wp.vec2, acc_sum: wp.array2d(dtype=wp.float64),
                acc_sq: wp.array2d(dtype=wp.float64), acc_batch_sq: wp.array2d(dtype=wp.float64)):
    acc_sum[j, i] = acc_sum[j, i] + wp.float64(sums[0])
    acc_sq[j, i] = acc_sq[j, i] + wp.float64(sums[1])
    acc_batch_sq[j, i] = acc_batch_sq[j, i] + wp.float64(sums[0]) * wp.float64(sums[0])


@wp.kernel
def _trace_batch(
    mesh: wp.uint64,
    depth: wp.array2d(dtype=wp.float32),
    normal: wp.array2d(dtype=wp.vec3),
    mask: wp.array2d(dtype=wp.bool),
    intr: wp.vec4,
    radius: float,
    weighting: int,
    attenuation: int,
    stratified: int,
    batch: int,
    batch_seed: int,
    eps_rel: float,
    eps_abs: float,
    anyhit: int,
    tile: int,
    acc_sum: wp.array2d(dtype=wp.float64),
    acc_sq: wp.array2d(dtype=wp.float64),
    acc_batch_sq: wp.array2d(dtype=wp.float64),
):
    """One batch over the image, launched 1-D: ``tile`` 0 takes the pixels in rows; else
    consecutive threads take ``tile`` x ``tile`` pixel blocks, so that the rays a warp traces
    together start close together and meet the same BVH nodes. Each pixel's rays are the same
    either way."""
    t = wp.tid()
    width = depth.shape[1]
    j = t / width
    i = t - j * width
    if tile > 0:
        per_tile = tile * tile
        tiles_x = (width + tile - 1) / tile
        block = t / per_tile
        within = t - block * per_tile
        j = (block / tiles_x) * tile + within / tile
        i = (block - (block / tiles_x) * tiles_x) * tile + (within - (within / tile) * tile)
    if i >= width or j >= depth.shape[0]:
        return
    if not mask[j, i]:
        return
    sums = _trace_pixel(mesh, depth, normal, intr, i, j, radius, weighting, attenuation, stratified, batch,
                        batch_seed, eps_rel, eps_abs, anyhit)
    _accumulate(j, i, sums, acc_sum, acc_sq, acc_batch_sq)


@wp.kernel
def _batch_stats(
    mask: wp.array2d(dtype=wp.bool),
    acc_sum: wp.array2d(dtype=wp.float64),
    acc_sq: wp.array2d(dtype=wp.float64),
    acc_batch_sq: wp.array2d(dtype=wp.float64),
    batches: int,
    batch: int,
    stratified: int,
    target: float,
    visibility: wp.array2d(dtype=wp.float32),
    stderr: wp.array2d(dtype=wp.float32),
    unconverged: wp.array(dtype=wp.int32),
):
    j, i = wp.tid()
    if not mask[j, i]:
        visibility[j, i] = 1.0
        stderr[j, i] = 0.0
        return
    n = wp.float64(batches * batch)
    mean = acc_sum[j, i] / n
    # With a single replicate the spread is unknown: report the bound for values in [0, 1].
    var_of_mean = wp.float64(0.25)
    if stratified == 1 and batches > 1:
        # Batch means are independent replicates: variance of their mean over `batches`.
        nb = wp.float64(batches)
        m = acc_sum[j, i] / wp.float64(batch)
        m2 = acc_batch_sq[j, i] / (wp.float64(batch) * wp.float64(batch))
        var_of_mean = wp.max((m2 - m * m / nb) / (nb - wp.float64(1.0)), wp.float64(0.0)) / nb
    elif stratified == 0 and batches * batch > 1:
        var = wp.max((acc_sq[j, i] - acc_sum[j, i] * mean) / (n - wp.float64(1.0)), wp.float64(0.0))
        var_of_mean = var / n
    se = wp.sqrt(var_of_mean)
    visibility[j, i] = wp.float32(wp.clamp(wp.float64(1.0) - mean, wp.float64(0.0), wp.float64(1.0)))
    stderr[j, i] = wp.float32(se)
    if se > wp.float64(target):
        wp.atomic_add(unconverged, 0, 1)


# -- host side ------------------------------------------------------------------------------

# View-space meshes of the last few (scene, camera, device) triples: a sweep over radii or
# sample counts reuses the BVH. The scene object itself is kept so its id cannot be recycled.
_MESH_CACHE: dict = {}
_MESH_CACHE_SIZE = 4


def _view_mesh(scene, camera: Camera, device, bvh: str | None = None) -> tuple[wp.Mesh, float]:
    """The scene's view-space mesh for ``camera`` on ``device`` (its BVH built by ``bvh``, one of
    ``BVH_CONSTRUCTORS``; None: Warp's default for the device) and the absolute part of the
    self-intersection offset."""
    if bvh == "lbvh" and not wp.get_device(device).is_cuda:
        bvh = "sah"  # what Warp builds for a CPU tree anyway, without its warning
    key = (id(scene), camera, str(device), bvh)
    hit = _MESH_CACHE.get(key)
    if hit is not None and hit[0] is scene:
        return hit[1], hit[2]
    points = camera.to_view(scene.vertices).astype(np.float32)
    mesh = wp.Mesh(
        points=wp.array(points, dtype=wp.vec3, device=device),
        indices=wp.array(scene.faces.reshape(-1), dtype=wp.int32, device=device),
        bvh_constructor=bvh,
    )
    if len(_MESH_CACHE) >= _MESH_CACHE_SIZE:
        _MESH_CACHE.pop(next(iter(_MESH_CACHE)))
    _MESH_CACHE[key] = (scene, mesh, mesh_epsilon(points))
    return mesh, _MESH_CACHE[key][2]


def _batch_seed(seed: int, batch_index: int) -> int:
    """A 31-bit seed for one batch, a hash of (seed, batch_index), the same on every device."""
    digest = hashlib.blake2b(f"{seed}:{batch_index}".encode(), digest_size=4).digest()
    return int.from_bytes(digest, "little") & 0x7FFFFFFF


def _check_int(name, value, lo, hi=None):
    ok = isinstance(value, (int, np.integer)) and not isinstance(value, bool) and value >= lo
    if ok and hi is not None:
        ok = value <= hi
    if not ok:
        rng = f"[{lo}, {hi}]" if hi is not None else f">= {lo}"
        raise ValueError(f"{name} must be an integer {rng}, got {value!r}")


def check_reference_work(samples, width: int, height: int, name: str = "samples") -> None:
    """ValueError naming ``name`` unless ``samples`` rays a pixel of a ``width`` x ``height`` image
    is within the bounds on work: 1 to ``REFERENCE_MAX_SAMPLES`` a pixel and at most
    ``REFERENCE_MAX_RAYS`` in all."""
    _check_int(f"{name} (rays a pixel of the reference)", samples, 1, REFERENCE_MAX_SAMPLES)
    total = int(samples) * int(width) * int(height)
    if total > REFERENCE_MAX_RAYS:
        raise ValueError(f"{name}={samples} rays a pixel at {width}x{height} is {total:.3g} rays, more than the "
                         f"limit of {REFERENCE_MAX_RAYS:.3g} (hbao_warp.reference.REFERENCE_MAX_RAYS); "
                         f"trace fewer rays a pixel or a smaller image")


def _validate(radius, weighting, attenuation, samples, target_stderr, batch, seed, sampler="random"):
    if not (isinstance(radius, (int, float, np.floating)) and not isinstance(radius, bool)
            and math.isfinite(radius) and radius > 0):
        raise ValueError(f"radius must be a finite number > 0 (world units), got {radius!r}")
    if weighting not in WEIGHTINGS:
        raise ValueError(f"weighting must be one of {', '.join(map(repr, WEIGHTINGS))}; got {weighting!r}")
    if attenuation not in ATTENUATIONS:
        raise ValueError(f"attenuation must be one of {', '.join(map(repr, ATTENUATIONS))}; got {attenuation!r}")
    if sampler not in SAMPLERS:
        raise ValueError(f"sampler must be one of {', '.join(map(repr, SAMPLERS))}; got {sampler!r}")
    _check_int("samples", samples, 1, REFERENCE_MAX_SAMPLES)
    _check_int("batch", batch, 1)
    _check_int("seed", seed, 0, 2**31 - 1)
    if target_stderr is not None and not (
        isinstance(target_stderr, (int, float, np.floating)) and not isinstance(target_stderr, bool)
        and math.isfinite(target_stderr) and target_stderr > 0
    ):
        raise ValueError(f"target_stderr must be None or a finite number > 0, got {target_stderr!r}")


def _gbuffer_for(scene, camera, gbuffer, device):
    """The G-buffer (rasterised if not given) with its arrays on ``device``."""
    if gbuffer is None:
        from .raster import rasterize

        gbuffer = rasterize(scene, camera, device=device)
    if gbuffer.depth.shape != (camera.height, camera.width):
        raise ValueError(
            f"gbuffer is {gbuffer.width}x{gbuffer.height} but the camera is {camera.width}x{camera.height}"
        )
    # The points come from the G-buffer's intrinsics, the mesh from the camera's pose: they must agree.
    if not np.allclose(gbuffer.intrinsics, camera.intrinsics, rtol=1e-6, atol=0.0):
        raise ValueError(f"gbuffer intrinsics {tuple(gbuffer.intrinsics)} differ from the camera's {camera.intrinsics}")
    if gbuffer.camera is not None and gbuffer.camera != camera:
        raise ValueError("gbuffer was made by another camera than the one given")
    arrays = [gbuffer.depth, gbuffer.normal, gbuffer.mask]
    if gbuffer.device != device:
        arrays = [wp.clone(a, device=device) for a in arrays]
    return gbuffer, arrays


class RayTracer:
    """The launches of :func:`reference_ao` for one scene, camera, radius and G-buffer, with the
    view-space BVH and the accumulators built once, in the constructor: :meth:`trace` is one
    tracing launch and nothing else (no allocation, no copy to the host), so it can be replayed
    and timed. ``reference_ao`` is a loop over it.

    ``device`` defaults to the G-buffer's device if one is given. ``visibility`` and ``stderr``
    (device arrays, ``(height, width)``) hold the result of the last :meth:`statistics`.

    Ray throughput: ``bvh`` (one of ``BVH_CONSTRUCTORS``, None for Warp's default), ``order``
    (``RAY_ORDERS``) and ``anyhit`` (without attenuation, stop each ray at the first hit within R
    instead of finding the closest; False finds the closest) change how fast the rays are traced,
    not what they find: every choice gives the same image.
    """

    def __init__(self, scene, camera: Camera, radius: float, weighting: str = "uniform",
                 attenuation: str = "quadratic", gbuffer=None, device=None, bvh: str | None = None,
                 order: str = "rows", anyhit: bool = True):
        check_scene_and_camera(scene, camera)
        _validate(radius, weighting, attenuation, 1, None, 1, 0)
        if bvh is not None and bvh not in BVH_CONSTRUCTORS:
            raise ValueError(f"bvh must be None or one of {', '.join(map(repr, BVH_CONSTRUCTORS))}; got {bvh!r}")
        if order not in RAY_ORDERS:
            raise ValueError(f"order must be one of {', '.join(map(repr, RAY_ORDERS))}; got {order!r}")
        if not isinstance(anyhit, bool):
            raise ValueError(f"anyhit must be True or False, got {anyhit!r}")
        self.bvh, self.order, self.anyhit = bvh, order, anyhit
        if device is None and gbuffer is not None:
            device = gbuffer.device
        self.device = resolve_device(device)
        self.radius = float(radius)
        self.weighting, self.attenuation = weighting, attenuation
        self.gbuffer, (self.depth, self.normal, self.mask) = _gbuffer_for(scene, camera, gbuffer, self.device)
        self.mesh, self.eps_abs = _view_mesh(scene, camera, self.device, bvh)
        self.shape = (camera.height, camera.width)
        self.acc = [wp.zeros(self.shape, dtype=wp.float64, device=self.device) for _ in range(3)]
        self.visibility = wp.zeros(self.shape, dtype=wp.float32, device=self.device)
        self.stderr = wp.zeros(self.shape, dtype=wp.float32, device=self.device)
        self._unconverged = wp.zeros(1, dtype=wp.int32, device=self.device)

    def reset(self) -> None:
        """Forget every ray traced so far."""
        for a in self.acc:
            a.zero_()

    def trace(self, rays: int, seed: int = 0, batch_index: int = 0, stratified: bool = True) -> None:
        """One launch of ``rays`` rays per covered pixel, added to the sums. Batch ``batch_index``
        of seed ``seed`` draws the rays of that batch of ``reference_ao(seed=seed)``; stratified,
        they are one Cranley-Patterson-shifted Hammersley set of ``rays`` points."""
        _check_int("rays", rays, 1)
        inputs = [self.mesh.id, self.depth, self.normal, self.mask, wp.vec4(*self.gbuffer.intrinsics), self.radius,
                  WEIGHTING_CODE[self.weighting], ATTENUATION_CODE[self.attenuation], int(stratified), rays,
                  _batch_seed(seed, batch_index), EPS_REL, self.eps_abs, int(self.anyhit)]
        height, width = self.shape
        if self.order == "rows":
            tile, dim = 0, height * width
        else:
            tile, dim = RAY_TILE, -(-height // RAY_TILE) * -(-width // RAY_TILE) * RAY_TILE * RAY_TILE
        wp.launch(_trace_batch, dim=dim, device=self.device, inputs=inputs + [tile] + self.acc)

    def statistics(self, batches: int, batch: int, stratified: bool = True, target_stderr: float | None = None) -> None:
        """``visibility`` and ``stderr`` from the sums of ``batches`` launches of ``batch`` rays, and
        the count of pixels whose standard error exceeds ``target_stderr`` (:meth:`unconverged_pixels`)."""
        self._unconverged.zero_()
        target = float(target_stderr) if target_stderr is not None else -1.0
        wp.launch(_batch_stats, dim=self.shape, device=self.device,
                  inputs=[self.mask, *self.acc, batches, batch, int(stratified), target, self.visibility,
                          self.stderr, self._unconverged])

    def unconverged_pixels(self) -> int:
        """How many pixels the last :meth:`statistics` found above its ``target_stderr``."""
        return int(self._unconverged.numpy()[0])

    def image(self, rays: int, seed: int = 0, stratified: bool = True) -> np.ndarray:
        """The visibility of one fresh launch of ``rays`` rays (a host array): the image of
        ``reference_ao(samples=rays, batch=rays, seed=seed)``."""
        self.reset()
        self.trace(rays, seed, 0, stratified)
        self.statistics(1, rays, stratified)
        return self.visibility.numpy()


def reference_ao(
    scene,
    camera: Camera,
    radius: float,
    weighting: str = "uniform",
    attenuation: str = "quadratic",
    samples: int = 256,
    target_stderr: float | None = None,
    batch: int = 32,
    seed: int = 0,
    gbuffer=None,
    device=None,
    sampler: str = "random",
) -> ReferenceResult:
    """Ray-traced ambient visibility at every covered pixel of ``gbuffer`` (rasterised if None).

    Parameters
    ----------
    scene, camera:
        What is traced and from where. ``gbuffer`` must have the camera's resolution.
    radius:
        ``R`` in world units, > 0: rays hitting beyond it do not occlude.
    weighting:
        ``"uniform"`` (solid angle, what HBAO estimates) or ``"cosine"``.
    attenuation:
        ``"quadratic"`` ``1 - r^2/R^2``, ``"linear"`` ``1 - r/R`` or ``"none"``.
    samples:
        Most rays per pixel, 1 to ``REFERENCE_MAX_SAMPLES``, and at most ``REFERENCE_MAX_RAYS``
        over the image (:func:`check_reference_work`); rounded up to whole batches (``batch`` is
        lowered to ``samples`` if larger).
    target_stderr:
        Stop as soon as every covered pixel's standard error is at most this (> 0), checked
        after every batch from the second on (from the 8th with ``sampler="stratified"``).
    batch:
        Rays per pixel per launch, >= 1.
    seed:
        Seed in [0, 2^31 - 1]; the same seed gives the same image on CPU and CUDA.
    device:
        Warp device; defaults to the G-buffer's device if one is given.
    sampler:
        ``"random"`` (independent rays) or ``"stratified"`` (shifted Hammersley sets per batch).
    """
    t0 = time.perf_counter()
    _validate(radius, weighting, attenuation, samples, target_stderr, batch, seed, sampler)
    check_scene_and_camera(scene, camera)
    check_reference_work(samples, camera.width, camera.height)
    tracer = RayTracer(scene, camera, radius, weighting, attenuation, gbuffer=gbuffer, device=device)
    stratified = sampler == "stratified"
    batch = min(batch, samples)
    max_batches = max(1, -(-samples // batch))
    min_batches = MIN_STRATIFIED_BATCHES if stratified else 2
    converged = False
    batches = 0
    while batches < max_batches:
        tracer.trace(batch, seed, batches, stratified)
        batches += 1
        last = batches == max_batches
        check = target_stderr is not None and batches >= min(min_batches, max_batches)
        if check or last:
            tracer.statistics(batches, batch, stratified, target_stderr)
            if check and tracer.unconverged_pixels() == 0:
                converged = True
                break

    return ReferenceResult(
        visibility=tracer.visibility.numpy(),
        stderr=tracer.stderr.numpy(),
        samples=batches * batch,
        converged=converged,
        mask=tracer.mask.numpy().astype(bool),
        radius=tracer.radius,
        weighting=weighting,
        attenuation=attenuation,
        elapsed_ms=(time.perf_counter() - t0) * 1e3,
        sampler=sampler,
        seed=seed,
    )


# -- disk cache -----------------------------------------------------------------------------


def _scene_digest(scene) -> str:
    h = hashlib.sha256()
    h.update(np.ascontiguousarray(scene.vertices, dtype=np.float32).tobytes())
    h.update(np.ascontiguousarray(scene.faces, dtype=np.int32).tobytes())
    return h.hexdigest()


def reference_provenance(scene, camera: Camera, radius, weighting="uniform", attenuation="quadratic", samples=256,
                         target_stderr=None, batch=32, seed=0, gbuffer=None, sampler="random") -> dict:
    """What a reference image is computed from, as plain JSON values: the cache format version,
    the scene's hash, the camera (pose, field of view, resolution, depth range), the radius,
    attenuation, weighting, samples, target_stderr, batch, seed, sampler, and a given
    G-buffer's hash. A cache entry records it; the loader compares every field."""
    check_scene_and_camera(scene, camera)
    digest = None
    if gbuffer is not None:
        g = gbuffer.numpy()
        h = hashlib.sha256()
        for name in ("depth", "normal", "mask"):
            h.update(np.ascontiguousarray(g[name]).tobytes())
        digest = h.hexdigest()
    return {
        "format_version": CACHE_VERSION,
        "scene_sha256": _scene_digest(scene),
        "camera": {"eye": [float(x) for x in camera.eye], "target": [float(x) for x in camera.target],
                   "up": [float(x) for x in camera.up], "fov_y": float(camera.fov_y), "near": float(camera.near),
                   "far": float(camera.far)},
        "resolution": [int(camera.width), int(camera.height)],
        "radius": float(radius),
        "attenuation": attenuation,
        "weighting": weighting,
        "samples": int(samples),
        "target_stderr": None if target_stderr is None else float(target_stderr),
        "batch": int(batch),
        "seed": int(seed),
        "sampler": sampler,
        "gbuffer_sha256": digest,
    }


def _provenance_text(provenance: dict) -> str:
    return json.dumps(provenance, sort_keys=True, separators=(",", ":"))


def reference_key(scene, camera: Camera, radius, weighting="uniform", attenuation="quadratic", samples=256,
                  target_stderr=None, batch=32, seed=0, gbuffer=None, sampler="random") -> str:
    """Hex digest identifying a reference image: the hash of its :func:`reference_provenance`."""
    provenance = reference_provenance(scene, camera, radius, weighting, attenuation, samples, target_stderr, batch,
                                      seed, gbuffer, sampler)
    return hashlib.sha256(_provenance_text(provenance).encode()).hexdigest()


_KEYED = ("weighting", "attenuation", "samples", "target_stderr", "batch", "seed", "gbuffer", "sampler")


def reference_cache_path(scene, camera: Camera, radius, cache_dir, **kw) -> Path:
    """Where :func:`reference_ao_cached` keeps the reference of these :func:`reference_ao` arguments."""
    keyed = {k: kw[k] for k in _KEYED if k in kw}
    return Path(cache_dir) / f"{reference_key(scene, camera, radius, **keyed)}.npz"


class _BadEntry(Exception):
    """Why a cache entry cannot be used."""


_ENTRY_FIELDS = ("visibility", "stderr", "samples", "converged", "mask", "radius", "weighting", "attenuation",
                 "elapsed_ms", "sampler", "seed", "provenance")


def _read_entry(path: Path, provenance: dict, mask) -> ReferenceResult:
    """The cache entry at ``path``, checked against what it must be; raises ``_BadEntry``."""
    try:
        with np.load(path, allow_pickle=False) as z:
            missing = [k for k in _ENTRY_FIELDS if k not in z.files]
            if missing:
                raise _BadEntry(f"lacks {', '.join(missing)} (written by an older version or damaged)")
            data = {k: z[k] for k in _ENTRY_FIELDS}
    except _BadEntry:
        raise
    except Exception as exc:  # a truncated, zeroed or foreign file: zipfile, zlib and numpy errors alike
        raise _BadEntry(f"is not a readable cache entry ({type(exc).__name__}: {exc})") from None
    try:
        recorded = json.loads(str(data["provenance"]))
    except ValueError:
        raise _BadEntry("has an unreadable provenance record") from None
    if not isinstance(recorded, dict):
        raise _BadEntry("has an unreadable provenance record")
    for name, want in provenance.items():
        if recorded.get(name) != want:
            raise _BadEntry(f"was computed with {name} = {recorded.get(name)!r}, not {want!r}")
    shape = tuple(provenance["resolution"][::-1])
    vis, err, cov = data["visibility"], data["stderr"], data["mask"]
    for name, array, kinds in (("visibility", vis, "f"), ("stderr", err, "f"), ("mask", cov, "b")):
        if array.shape != shape or array.dtype.kind != kinds:
            raise _BadEntry(f"holds {name} of shape {array.shape} and dtype {array.dtype}, not {shape} "
                            f"{'float' if kinds == 'f' else 'bool'}")
    if not (np.all(np.isfinite(vis)) and np.all(np.isfinite(err))):
        raise _BadEntry("holds values that are not finite")
    if vis.size and (vis.min() < 0.0 or vis.max() > 1.0):
        raise _BadEntry(f"holds a visibility outside [0, 1] ({float(vis.min()):.4g} to {float(vis.max()):.4g})")
    if err.size and err.min() < 0.0:
        raise _BadEntry("holds a negative standard error")
    if mask is not None and not np.array_equal(cov, mask):
        raise _BadEntry("covers other pixels than the G-buffer")
    samples = data["samples"]
    if samples.shape != () or samples.dtype.kind not in "iu" or not 1 <= int(samples) <= provenance["samples"] + \
            provenance["batch"]:
        raise _BadEntry(f"says it took {samples!r} rays a pixel")
    for name in ("radius", "weighting", "attenuation", "sampler", "seed"):
        value = data[name].item() if data[name].shape == () else None
        if value != provenance[name]:
            raise _BadEntry(f"holds {name} = {value!r}, not {provenance[name]!r}")
    return ReferenceResult(
        visibility=vis.astype(np.float32, copy=False),
        stderr=err.astype(np.float32, copy=False),
        samples=int(samples),
        converged=bool(data["converged"]),
        mask=cov.astype(bool),
        radius=float(data["radius"]),
        weighting=str(data["weighting"]),
        attenuation=str(data["attenuation"]),
        elapsed_ms=float(data["elapsed_ms"]),
        sampler=str(data["sampler"]),
        seed=int(data["seed"]),
        cached=True,
    )


def _set_aside(path: Path) -> Path:
    """Move a failed entry out of the way (kept for inspection, never read again)."""
    aside = path.with_name(path.name + ".rejected")
    try:
        os.replace(path, aside)
    except FileNotFoundError:  # another process set it aside first
        pass
    return aside


def reference_ao_cached(scene, camera: Camera, radius, cache_dir, path=None, **kw) -> ReferenceResult:
    """:func:`reference_ao`, stored in ``cache_dir`` as ``<key>.npz`` and loaded from there if present.

    The key hashes the :func:`reference_provenance` (vertices, faces, camera, radius, weighting,
    attenuation, samples, target_stderr, batch, seed, sampler, a given G-buffer's contents), not
    the device. ``path``, if given, is :func:`reference_cache_path` of the same arguments (not
    hashed again). An entry is used only if its recorded provenance equals this call's and its
    arrays have the camera's shape, finite values, visibility in [0, 1] and the G-buffer's
    coverage; otherwise it is set aside as ``<key>.npz.rejected``, named in a
    :class:`ReferenceCacheWarning`, and the reference is traced again. Entries are written whole
    or not at all.
    """
    from .io import atomic_open, remove_stale_temps

    keyed = {k: kw[k] for k in _KEYED if k in kw}
    provenance = reference_provenance(scene, camera, radius, **keyed)
    cache_dir = Path(cache_dir)
    path = cache_dir / f"{hashlib.sha256(_provenance_text(provenance).encode()).hexdigest()}.npz" if path is None \
        else Path(path)
    # Made before the trace, so that a file in the way is an error now, not after minutes of tracing.
    path.parent.mkdir(parents=True, exist_ok=True)
    gbuffer = kw.get("gbuffer")
    if path.exists():
        try:
            return _read_entry(path, provenance, None if gbuffer is None else gbuffer.mask.numpy().astype(bool))
        except _BadEntry as bad:
            aside = _set_aside(path)
            warnings.warn(f"reference cache entry {path} {bad}: set aside as {aside.name} and traced again",
                          ReferenceCacheWarning, stacklevel=2)
    result = reference_ao(scene, camera, radius, **kw)
    remove_stale_temps(path.parent)
    with atomic_open(path, "wb") as f:
        np.savez_compressed(
            f, visibility=result.visibility, stderr=result.stderr, samples=result.samples,
            converged=result.converged, mask=result.mask, radius=result.radius, weighting=result.weighting,
            attenuation=result.attenuation, elapsed_ms=result.elapsed_ms, sampler=result.sampler,
            seed=result.seed, provenance=_provenance_text(provenance),
        )
    return result


# -- Embree cross-check ---------------------------------------------------------------------


def _falloff_np(r, radius, attenuation):
    x = r / radius
    if attenuation == "quadratic":
        return np.maximum(1.0 - x * x, 0.0)
    if attenuation == "linear":
        return np.maximum(1.0 - x, 0.0)
    return np.ones_like(r)


def _tangent_frames_np(n):
    """(N, 3, 3) bases with n as third column: the same construction as :func:`tangent_frame`."""
    s = np.where(n[:, 2] < 0.0, -1.0, 1.0)
    a = -1.0 / (s + n[:, 2])
    b = n[:, 0] * n[:, 1] * a
    t1 = np.stack([1.0 + s * n[:, 0] ** 2 * a, s * b, -s * n[:, 0]], axis=-1)
    t2 = np.stack([b, s + n[:, 1] ** 2 * a, -n[:, 1]], axis=-1)
    return np.stack([t1, t2, n], axis=-1)


def reference_ao_embree(
    scene,
    camera: Camera,
    radius: float,
    weighting: str = "uniform",
    attenuation: str = "quadratic",
    samples: int = 256,
    target_stderr: float | None = None,
    batch: int = 32,
    seed: int = 0,
    gbuffer=None,
) -> ReferenceResult:
    """The same estimator as :func:`reference_ao` traced by Embree (through trimesh), in numpy.

    An independent check of the Warp tracer: same surface points (the G-buffer's), same
    distribution of directions, same offsets, independent random numbers (numpy's) and an
    independent BVH and intersector. Random sampling only. Needs ``embreex``.
    """
    try:
        import embreex  # noqa: F401
        import trimesh
        from trimesh.ray.ray_pyembree import RayMeshIntersector
    except ImportError as exc:
        raise ImportError(
            "reference_ao_embree needs embreex: pip install hbao-warp[embree]  (or: pip install embreex)"
        ) from exc
    t0 = time.perf_counter()
    _validate(radius, weighting, attenuation, samples, target_stderr, batch, seed)
    radius = float(radius)
    if gbuffer is None:
        from .raster import rasterize

        gbuffer = rasterize(scene, camera)
    if gbuffer.depth.shape != (camera.height, camera.width):
        raise ValueError(
            f"gbuffer is {gbuffer.width}x{gbuffer.height} but the camera is {camera.width}x{camera.height}"
        )
    g = gbuffer.numpy()
    mask = g["mask"]
    p = gbuffer.view_positions()[mask]
    n = g["normal"][mask].astype(np.float64)
    n /= np.linalg.norm(n, axis=-1, keepdims=True)
    frames = _tangent_frames_np(n)
    view_points = camera.to_view(scene.vertices)
    eps = EPS_REL * (np.linalg.norm(p, axis=-1) + np.minimum(radius, np.linalg.norm(p, axis=-1)))
    eps = eps + mesh_epsilon(view_points)
    origin = p + n * eps[:, None]

    mesh = trimesh.Trimesh(view_points, scene.faces, process=False)
    tracer = RayMeshIntersector(mesh)
    rng = np.random.default_rng(seed)
    count = len(p)
    acc_sum = np.zeros(count)
    acc_sq = np.zeros(count)
    batch = min(batch, samples)
    max_batches = max(1, -(-samples // batch))
    batches = 0
    converged = False
    se = np.zeros(count)
    while batches < max_batches:
        u1, u2 = rng.random((2, count, batch))
        cos_t = u1 if weighting == "uniform" else np.sqrt(np.maximum(1.0 - u1, 0.0))
        sin_t = np.sqrt(np.maximum(1.0 - cos_t**2, 0.0))
        phi = 2.0 * np.pi * u2
        local = np.stack([sin_t * np.cos(phi), sin_t * np.sin(phi), cos_t], axis=-1)  # (count, batch, 3)
        d = np.einsum("pij,pkj->pki", frames, local).reshape(-1, 3)
        e = np.repeat(eps, batch)
        start = np.repeat(origin, batch, axis=0) + d * e[:, None]
        hit_points, ray_index, _ = tracer.intersects_location(start, d, multiple_hits=False)
        occ = np.zeros(len(d))
        r = np.linalg.norm(hit_points - start[ray_index], axis=-1) + e[ray_index]
        inside = r < radius
        occ[ray_index[inside]] = _falloff_np(r[inside], radius, attenuation)
        occ = occ.reshape(count, batch)
        acc_sum += occ.sum(axis=1)
        acc_sq += (occ**2).sum(axis=1)
        batches += 1
        total = batches * batch
        mean = acc_sum / total
        if total > 1:
            se = np.sqrt(np.maximum((acc_sq - acc_sum * mean) / (total - 1), 0.0) / total)
        else:  # one sample: the spread is unknown, report the bound for values in [0, 1]
            se = np.full(count, 0.5)
        if target_stderr is not None and batches >= min(2, max_batches) and np.all(se <= target_stderr):
            converged = True
            break

    visibility = np.ones(mask.shape, dtype=np.float32)
    stderr = np.zeros(mask.shape, dtype=np.float32)
    visibility[mask] = np.clip(1.0 - acc_sum / (batches * batch), 0.0, 1.0)
    stderr[mask] = se
    return ReferenceResult(
        visibility=visibility,
        stderr=stderr,
        samples=batches * batch,
        converged=converged,
        mask=mask,
        radius=radius,
        weighting=weighting,
        attenuation=attenuation,
        elapsed_ms=(time.perf_counter() - t0) * 1e3,
        sampler="random",
        seed=seed,
    )
