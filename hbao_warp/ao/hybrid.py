"""The hybrid estimator: where the screen-space march cannot decide what a slice sees, that part
of the hemisphere is traced in the scene's BVH instead, with the reference's rays.

It is a switch of the generated kernels (:func:`hbao_warp.ao.kernels.make_kernel` with
``hybrid=True``), on for ``HBAOParams.fallback_rays > 0``; with it off the kernel is compiled as
it was without it.

Which slices are flagged (``HBAOParams.fallback_slices``): ``"all"``, ``"none"``, or ``"auto"``,
where the march cannot decide what the direction sees:

* the slice leaves the G-buffer (the screen, or the guard band where there is one) before its
  last step;
* with depth layers (``reads="layers"``): a step lands on a texel whose last kept layer has a back
  face, so that surfaces behind it may be missing;
* with one layer: two consecutive samples of a side (the pixel itself before the first) differ in
  depth by more than the thickness (``AOConstants.thickness``: ``HBAOParams.thickness`` or a
  quarter of R), so that the height field may hide open space or a surface behind the step.

The merge, the same for every estimator of the slice protocol (:mod:`hbao_warp.ao.estimators`).
Slice ``k``'s side ``s`` owns the azimuth wedge, in the reference's tangent frame around the
normal, of width ``2 pi / (Nd sides)`` centred at ``phi_0 + sense 2 pi (k + s Nd) / (Nd sides)``,
where ``phi_0`` is the azimuth of slice 0's first side (its screen direction lifted onto the
tangent plane) and ``sense`` the way slice 1 turns from it. The wedges partition the hemisphere,
and each holds exactly ``1 / (Nd sides)`` of it under either weighting (both are symmetric about
the normal). A flagged slice does not go through ``end_slice``: each of its wedges traces
``fallback_rays`` rays from the reference's ray start, stratified within the wedge, weighted as the
estimator's reference (uniform or cosine), occluding by the reference's attenuation within R, and
``V_w`` is its unoccluded fraction. With ``nf`` of the ``Nd`` slices flagged::

    A = (1 - nf / Nd) * finish(acc of the other slices, c with directions = Nd - nf)
        + sum over the flagged wedges of V_w / (Nd sides)

so ``finish`` must return the visibility of the slices that went through ``end_slice`` when
``c.directions`` is their count (every built-in marching screen slices does, except
``ssao_so``, whose finish sums its spheres without averaging them; it is refused). Nothing
flagged leaves the kernel's arithmetic as it is (the screen-space image, bit for bit); everything
flagged is the reference's estimator with ``Nd sides fallback_rays`` rays stratified by azimuth.

Between the two brackets the merge is an approximation: a wedge stands for its slice's directions,
which it matches where the slices are evenly spaced in that azimuth (a normal facing the camera);
for a normal oblique to the view the slices' own spacing (even in screen angle, or around the view
vector) and the estimator's weights per slice differ from the wedges' equal shares.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import warp as wp

from ..reference import EPS_REL, WEIGHTING_CODE, _batch_seed, _view_mesh, falloff, hemisphere_dir, ray_start, \
    stratified_pair
from .device import TWO_PI, AOConstants, GBufferView, covered_depth, tangent_step

wp.set_module_options({"enable_backward": False})

FALLBACK_MODE = {"auto": 0, "all": 1, "none": 2}
# Estimators whose finish does not average its slices (the merge above needs it).
NOT_SLICE_AVERAGING = ("ssao_so",)


@dataclass
class FallbackStats:
    """How much of a hybrid image was traced: ``pixels``, the fraction of covered pixels with at
    least one slice traced; ``slices``, the fraction of all their slices traced; ``rays``, the rays
    traced in all (``flagged slices * sides * fallback_rays``); ``counts``, (H, W) int32 slices
    traced per pixel."""

    pixels: float
    slices: float
    rays: int
    counts: np.ndarray


@wp.struct
class WedgeTrace:
    """A wedge's unoccluded fraction of its rays, and the noise state after them."""

    visible: float
    rng: wp.uint32


@wp.func
def tangent_azimuth(px: float, py: float, dx: float, dy: float, p: wp.vec3, n: wp.vec3, frame: wp.mat33,
                    intr: wp.vec4) -> float:
    """Azimuth in ``frame`` (columns t1, t2, n) of the tangent-plane direction that moves P's
    pixel (px, py) along the screen direction (dx, dy)."""
    t = tangent_step(px, py, dx, dy, p, n, intr)
    x = wp.dot(t, wp.vec3(frame[0, 0], frame[1, 0], frame[2, 0]))
    y = wp.dot(t, wp.vec3(frame[0, 1], frame[1, 1], frame[2, 1]))
    return wp.atan2(y, x)


@wp.func
def turn_sense(phi_0: float, phi_1: float) -> float:
    """+1 where ``phi_1`` lies counter-clockwise of ``phi_0`` (by less than pi), else -1."""
    d = phi_1 - phi_0
    d = d - TWO_PI * wp.floor(d / TWO_PI + 0.5)
    if d < 0.0:
        return -1.0
    return 1.0


@wp.func
def trace_wedge(g: GBufferView, c: AOConstants, i: int, j: int, phi_start: float, width: float,
                rng: wp.uint32) -> WedgeTrace:
    """``c.fallback_rays`` reference rays from G-buffer pixel (i, j) with azimuths in
    [phi_start, phi_start + width), stratified (a shifted Hammersley set within the wedge)."""
    ray = ray_start(g.depth, g.normal, c.intr, i, j, c.radius, c.eps_rel, c.eps_abs)
    state = rng
    shift1 = wp.randf(state)
    shift2 = wp.randf(state)
    count = c.fallback_rays
    inv = 1.0 / float(count)
    occluded = float(0.0)
    for m in range(count):
        pair = stratified_pair(m, inv, shift1, shift2)
        phi = phi_start + pair[1] * width
        d = ray.frame * hemisphere_dir(pair[0], phi / TWO_PI, c.ray_weighting)
        start = ray.origin + d * ray.eps
        if c.ray_attenuation == 0:
            if wp.mesh_query_ray_anyhit(g.mesh, start, d, c.radius - ray.eps):
                occluded += 1.0
        else:
            q = wp.mesh_query_ray(g.mesh, start, d, c.radius - ray.eps)
            if q.result:
                occluded += falloff(q.t + ray.eps, c.radius, c.ray_attenuation)
    w = WedgeTrace()
    w.visible = 1.0 - occluded * inv
    w.rng = state
    return w


@wp.func
def trace_slice(g: GBufferView, c: AOConstants, i: int, j: int, k: int, sides: int, phi_0: float, sense: float,
                wedge: float, rng: wp.uint32) -> WedgeTrace:
    """The wedges of slice ``k`` (one a side, ``wedge`` wide, slice 0's centred on ``phi_0``,
    turning by ``sense``) traced from G-buffer pixel (i, j): the sum of their visible fractions."""
    total = WedgeTrace()
    total.visible = float(0.0)
    total.rng = rng
    for side in range(sides):
        centre = phi_0 + sense * wedge * float(k + side * c.directions)
        w = trace_wedge(g, c, i, j, centre - 0.5 * wedge, wedge, total.rng)
        total.rng = w.rng
        total.visible += w.visible
    return total


@wp.func
def undecided_step(depth: wp.array2d(dtype=float), mask: wp.array2d(dtype=wp.bool), qx: float, qy: float, own_i: int,
                   own_j: int, previous: float, thickness: float) -> wp.vec2:
    """``(undecided, depth)`` of a step of a one-layer march at (qx, qy): undecided (1) where it
    lands outside the G-buffer or its texel's depth differs from ``previous`` (the side's last
    sample's) by more than ``thickness``; the depth the next step compares against."""
    if not (qx >= 0.0 and qy >= 0.0 and qx < float(depth.shape[1]) and qy < float(depth.shape[0])):
        return wp.vec2(1.0, previous)
    ti = int(qx)
    tj = int(qy)
    if ti == own_i and tj == own_j:
        return wp.vec2(0.0, previous)
    z = covered_depth(depth, mask, ti, tj)
    if z == 0.0:
        return wp.vec2(0.0, previous)  # background: no surface on that view ray, nothing hidden
    if wp.abs(z - previous) > thickness:
        return wp.vec2(1.0, z)
    return wp.vec2(0.0, z)


@wp.func
def undecided_layers(g: GBufferView, c: AOConstants, qx: float, qy: float) -> int:
    """1 where a step of a layered march at (qx, qy) lands outside the G-buffer, or on a texel
    whose last kept layer has a back face (what lies behind it is not kept)."""
    if not (qx >= 0.0 and qy >= 0.0 and qx < float(g.depth.shape[1]) and qy < float(g.depth.shape[0])):
        return 1
    if c.layer_count < 1:
        return 0
    last = c.layer_count - 1
    zf = g.front[last, int(qy), int(qx)]
    zb = g.back[last, int(qy), int(qx)]
    if zf > 0.0 and wp.isfinite(zf) and zb > 0.0 and wp.isfinite(zb):
        return 1
    return 0


# ---------------------------------------------------------------------------------------------
# Host side
# ---------------------------------------------------------------------------------------------
def check_hybrid(params, estimator, scene) -> None:
    """ValueError naming ``fallback_rays`` where a hybrid request cannot be served: no scene mesh
    to trace (a G-buffer given as arrays), or an estimator the merge does not fit."""
    if not params.fallback_rays:
        return
    if scene is None:
        raise ValueError(f"fallback_rays={params.fallback_rays} traces the scene's mesh, and this G-buffer has none "
                         "(given as arrays): pass the scene (scene=...), or set fallback_rays=0")
    if estimator.march != "screen":
        raise ValueError(f"fallback_rays needs an estimator that marches screen slices; {estimator.name!r} marches "
                         "its own rays (allowed: fallback_rays=0)")
    if estimator.name in NOT_SLICE_AVERAGING:
        raise ValueError(f"fallback_rays needs an estimator whose finish averages its slices; {estimator.name!r} sums "
                         "its samples (allowed: fallback_rays=0)")


def view_mesh(scene, camera, device, bvh=None):
    """The scene's view-space :class:`warp.Mesh` for ``camera`` (its BVH built by ``bvh``, one of
    :data:`hbao_warp.reference.BVH_CONSTRUCTORS`, None: Warp's default) and its absolute
    self-intersection offset, as the reference builds them (and caches them)."""
    return _view_mesh(scene, camera, device, bvh)


def fallback_constants(c: AOConstants, params, weighting: str, attenuation_code: int, eps_abs: float) -> AOConstants:
    """``c`` with the hybrid's fields set for ``params``, the reference's ``weighting`` and
    attenuation code of the estimator, and the mesh's ``eps_abs``."""
    c.fallback_rays = int(params.fallback_rays)
    c.fallback_mode = FALLBACK_MODE[params.fallback_slices]
    c.fallback_seed = _batch_seed(int(params.seed), -1)  # apart from every batch of the reference
    c.eps_rel = EPS_REL
    c.eps_abs = float(eps_abs)
    c.ray_weighting = WEIGHTING_CODE[weighting]
    c.ray_attenuation = int(attenuation_code)
    return c


def fallback_stats(flagged: wp.array, mask: np.ndarray, directions: int, sides: int, rays: int) -> FallbackStats:
    """:class:`FallbackStats` of a hybrid launch's per-pixel flagged-slice counts over ``mask``."""
    image = flagged.numpy()
    counts = image[mask]
    covered = int(counts.size)
    total = int(counts.sum())
    if covered == 0:
        return FallbackStats(0.0, 0.0, 0, image)
    return FallbackStats(pixels=float(np.count_nonzero(counts)) / covered, slices=total / (covered * directions),
                         rays=total * sides * rays, counts=image)
