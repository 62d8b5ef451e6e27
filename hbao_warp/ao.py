"""Horizon-based ambient occlusion: the later "horizon" estimator and the seed's 2008 "split" one.

Both estimate the uniform solid-angle obscurance within a world radius ``R`` of every covered
pixel, treating the depth buffer as a height field, and return the ambient visibility
``A = clamp(1 - contrast * occlusion, 0, 1)`` (1 = unoccluded, background = 1).

"horizon" takes ``Nd`` slices around the view axis through evenly spaced screen directions and,
in each, integrates ``W(r) (sin alpha_S - sin h)`` on the piecewise-linear horizon, starting at the
tangent elevation plus the angle bias. "split" takes ``Nd`` slices around the normal: a horizon
component found by stepping along the tangent ray while deflecting it towards the normal, plus
``normal_rays`` ray-marched rays between the horizon and the normal.

Reading the height field. A step lands at a continuous pixel position ``q``; its sample is the
texel ``floor(q)`` (so its depth and its footprint come from one texel). Taken at the texel centre,
the sample lies off the slice by up to half a pixel, and on a slanted plane that alone puts it
above the tangent and makes the plane occlude itself. So the sample keeps the texel's height
above P's tangent plane (measured along the texel's view ray) and is placed at that height on the
exact view ray through ``q``. On any plane this gives exactly the plane's point on the slice
(A = 1 for every open plane, with or without bias); elsewhere it differs from the texel centre by
a sub-pixel, first-order correction. Where the tangent plane is grazing on either ray the texel
centre is used as it is.

Noise: ``state = wp.rand_init(seed, j * W + i)``; the first draw is the rotation of the direction
set (times ``2 pi / Nd``), the second the fraction of the first step, then (split) two draws per
normal ray. With ``jitter=False`` there is no rotation and the fraction is 1, so the steps sit
exactly at ``k * step`` for k = 1..Ns, and normal rays use the stratum midpoints.
"""

from __future__ import annotations

import math
from contextlib import nullcontext
from dataclasses import dataclass

import numpy as np
import warp as wp

from ._device import resolve_device
from .camera import project, unproject, view_ray
from .params import ATTENUATION_CODE, FLOAT32_MAX, HBAOParams, params_or_default
from .raster import GBuffer

# No gradients are taken through these kernels: no backward code (half the compile time).
wp.set_module_options({"enable_backward": False})

TWO_PI = wp.constant(2.0 * math.pi)
HALF_PI = wp.constant(0.5 * math.pi)
# A view ray whose direction makes |cos| < GRAZING with the tangent plane's normal is grazing: the
# plane's depth along it is ill-conditioned and is not used.
GRAZING = wp.constant(1.0e-3)
# Lengths below REL_EPS * depth count as zero (a sample at P itself has no elevation).
REL_EPS = wp.constant(1.0e-6)
# A normal ray's point is under the height field when the surface on its view ray is nearer than
# (1 - HIT_EPS) times its depth; float32 depths carry relative errors near 1e-7.
HIT_EPS = wp.constant(1.0e-4)


# ---------------------------------------------------------------------------------------------
# Shared helpers
# ---------------------------------------------------------------------------------------------
@wp.func
def covered_depth(depth: wp.array2d(dtype=float), mask: wp.array2d(dtype=wp.bool), i: int, j: int) -> float:
    """Depth of texel (column i, row j), or 0 outside the image, on background or on a bad depth.

    The mask is read first, so the depth of a background texel (which may be anything, NaN
    included) is never looked at.
    """
    if i < 0 or j < 0 or i >= depth.shape[1] or j >= depth.shape[0]:
        return 0.0
    if not mask[j, i]:
        return 0.0
    return finite_depth(depth, i, j)


@wp.func
def covered_depth_at(depth: wp.array(dtype=float), mask: wp.array(dtype=wp.bool), k: int) -> float:
    """:func:`covered_depth` of texel ``k`` (in range) of flat buffers: the mask read first, so the
    depth of a background texel (which may be anything, NaN included) is never looked at."""
    z = float(0.0)
    if mask[k]:
        z = depth[k]
        if not (wp.isfinite(z) and z > 0.0):
            z = 0.0
    return z


@wp.func
def mask_depth(covered: bool, z: float) -> float:
    """Depth ``z`` where ``covered`` and ``z`` is a usable depth (finite, > 0), else 0: the value
    :func:`covered_depth_at` gives, from a mask value and a depth already loaded (for kernels that
    load a block's depths together and drop the background ones after the load)."""
    if covered and wp.isfinite(z) and z > 0.0:
        return z
    return 0.0


@wp.func
def finite_depth(depth: wp.array2d(dtype=float), i: int, j: int) -> float:
    """Depth of texel (column i, row j), or 0 outside the image or where it is not finite and
    positive: :func:`covered_depth` of a packed depth (0 wherever there is no surface)."""
    if i < 0 or j < 0 or i >= depth.shape[1] or j >= depth.shape[0]:
        return 0.0
    z = depth[j, i]
    if wp.isfinite(z) and z > 0.0:
        return z
    return 0.0


@wp.func
def facing_normal(n: wp.vec3, p: wp.vec3) -> wp.vec3:
    """``n`` normalised; the direction back to the camera where ``n`` is zero or not finite."""
    length = wp.length(n)
    if wp.isfinite(length) and length > 1.0e-6:
        return n / length
    return -wp.normalize(p)


@wp.func
def falloff(r: float, radius: float, code: int) -> float:
    """Attenuation ``W(r)`` for ``r < radius``: 2 quadratic, 1 linear, 0 none (ATTENUATION_CODE)."""
    x = r / radius
    if code == 2:
        return 1.0 - x * x
    if code == 1:
        return 1.0 - x
    return 1.0


@wp.func
def projected_radius(radius: float, z: float, intr: wp.vec4, max_radius_px: float) -> float:
    """The world radius projected at depth ``z``, in pixels, capped at ``max_radius_px`` if > 0."""
    radius_px = radius * intr[0] / z
    if max_radius_px > 0.0:
        radius_px = wp.min(radius_px, max_radius_px)
    return radius_px


@wp.func
def slice_noise(seed: int, i: int, j: int, width: int, directions: int, jitter: int) -> wp.vec2:
    """Pixel (i, j)'s rotation of the direction set and first-step fraction (0 and 1 without jitter).

    Drawn from ``wp.rand_init(seed, j * width + i)`` so that CPU and CUDA draw the same noise.
    """
    rotation = float(0.0)
    first = float(1.0)
    if jitter != 0:
        state = wp.rand_init(seed, j * width + i)
        rotation = wp.randf(state) * TWO_PI / float(directions)
        first = wp.randf(state)
    return wp.vec2(rotation, first)


@wp.func
def wrap_unit(x: float) -> float:
    """``x - floor(x)``, in [0, 1): a draw in [0, 1) plus a shift in [0, 1), wrapped (exact for the
    draw alone, so a shift of 0 changes nothing)."""
    return x - wp.floor(x)


@wp.func
def pixel_draws(seed: int, i: int, j: int, width: int, jitter: int, rotation_shift: float, first_shift: float) -> wp.vec2:
    """Pixel (i, j)'s two draws of :func:`slice_noise` as fractions in [0, 1), each plus a shift,
    wrapped (:func:`wrap_unit`): the rotation of its directions in units of their spacing, and its
    first step in units of the step; (0, 1) without jitter. The exact kernels take them in this
    form (previous-frame reuse shifts them, GTAO and the bitmask space their slices over pi);
    the lean kernels keep :func:`slice_noise`, which their register caps were measured with."""
    rotation = float(0.0)
    first = float(1.0)
    if jitter != 0:
        state = wp.rand_init(seed, j * width + i)
        rotation = wrap_unit(wp.randf(state) + rotation_shift)
        first = wrap_unit(wp.randf(state) + first_shift)
    return wp.vec2(rotation, first)


@wp.func
def tangent_plane_depth(px: float, py: float, p: wp.vec3, n: wp.vec3, intr: wp.vec4) -> float:
    """Depth of the plane through ``p`` with normal ``n`` along the view ray through pixel (px, py).

    0 where the ray misses the plane's front side or meets it at a grazing angle.
    """
    ray = view_ray(px, py, intr)
    n_ray = wp.dot(n, ray)
    n_p = wp.dot(n, p)
    if n_p < 0.0 and n_ray < -GRAZING * wp.length(ray):
        return n_p / n_ray  # view_ray has z = -1, so the ray parameter is the depth
    return 0.0


@wp.func
def surface_at(
    depth: wp.array2d(dtype=float),
    mask: wp.array2d(dtype=wp.bool),
    qx: float,
    qy: float,
    own_i: int,
    own_j: int,
    p: wp.vec3,
    n: wp.vec3,
    intr: wp.vec4,
) -> wp.vec3:
    """The height-field point read for a step landing at pixel position (qx, qy).

    Zero vector where there is none: outside the image, background, or the pixel's own texel.
    See the module docstring for why the texel's height above the tangent plane is moved onto the
    exact view ray through (qx, qy).
    """
    if not (qx >= 0.0 and qy >= 0.0 and qx < float(depth.shape[1]) and qy < float(depth.shape[0])):
        return wp.vec3(0.0)
    ti = int(qx)  # non-negative, so truncation is floor
    tj = int(qy)
    if ti == own_i and tj == own_j:
        return wp.vec3(0.0)
    zt = covered_depth(depth, mask, ti, tj)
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


@wp.func
def tangent_sine(px: float, py: float, dx: float, dy: float, p: wp.vec3, n: wp.vec3, intr: wp.vec4) -> float:
    """Sine of the tangent elevation (from the image plane) in screen direction (dx, dy) at P."""
    t = wp.vec3(0.0)
    plane = tangent_plane_depth(px + dx, py + dy, p, n, intr)
    if plane > 0.0:
        t = unproject(px + dx, py + dy, plane, intr) - p
    else:
        # Orthographic tangent: the slice direction in view space (pixel y grows downward).
        t = wp.vec3(dx, -dy, -(n[0] * dx - n[1] * dy) / wp.max(n[2], 1.0e-4))
    length = wp.length(t)
    if length > 0.0:
        return wp.clamp(t[2] / length, -1.0, 1.0)
    return 0.0


@wp.func
def any_perpendicular(n: wp.vec3) -> wp.vec3:
    """A unit vector perpendicular to the unit vector ``n``."""
    a = wp.vec3(1.0, 0.0, 0.0)
    if wp.abs(n[0]) > 0.9:
        a = wp.vec3(0.0, 1.0, 0.0)
    return wp.normalize(wp.cross(a, n))


@wp.func
def smaller_difference(p: wp.vec3, before: wp.vec3, after: wp.vec3) -> wp.vec3:
    """``after - p`` or ``p - before``, whichever is shorter; a missing neighbour is the zero vector."""
    has_before = before[2] != 0.0
    has_after = after[2] != 0.0
    if has_before and has_after:
        d_before = p - before
        d_after = after - p
        if wp.length_sq(d_before) < wp.length_sq(d_after):
            return d_before
        return d_after
    if has_before:
        return p - before
    if has_after:
        return after - p
    return wp.vec3(0.0)


@wp.func
def eye_position(depth: wp.array2d(dtype=float), mask: wp.array2d(dtype=wp.bool), i: int, j: int, intr: wp.vec4) -> wp.vec3:
    """View-space point of texel (i, j), or the zero vector where it is not covered."""
    z = covered_depth(depth, mask, i, j)
    if z == 0.0:
        return wp.vec3(0.0)
    return unproject(float(i) + 0.5, float(j) + 0.5, z, intr)


# ---------------------------------------------------------------------------------------------
# Normals from depth
# ---------------------------------------------------------------------------------------------
@wp.kernel
def depth_normals_kernel(
    depth: wp.array2d(dtype=float),
    mask: wp.array2d(dtype=wp.bool),
    gbuffer_normal: wp.array2d(dtype=wp.vec3),
    intr: wp.vec4,
    out: wp.array2d(dtype=wp.vec3),
):
    j, i = wp.tid()
    p = eye_position(depth, mask, i, j, intr)
    if p[2] == 0.0:
        out[j, i] = wp.vec3(0.0)
        return
    # The shorter difference on each axis stays on this side of a depth edge.
    d_x = smaller_difference(p, eye_position(depth, mask, i - 1, j, intr), eye_position(depth, mask, i + 1, j, intr))
    d_y = smaller_difference(p, eye_position(depth, mask, i, j - 1, intr), eye_position(depth, mask, i, j + 1, intr))
    c = wp.cross(d_x, d_y)
    length = wp.length(c)
    if length > 1.0e-6 * wp.length(d_x) * wp.length(d_y) and length > 0.0:
        n = c / length
        if wp.dot(n, p) > 0.0:
            n = -n
        out[j, i] = n
    else:
        out[j, i] = facing_normal(gbuffer_normal[j, i], p)


# ---------------------------------------------------------------------------------------------
# "horizon": slices around the view axis
# ---------------------------------------------------------------------------------------------
@wp.func
def horizon_visibility(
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
    rotation_shift: float,
    first_shift: float,
    i: int,
    j: int,
) -> float:
    """Unclamped ``1 - contrast * occlusion`` of pixel (i, j) for :data:`horizon_kernel`; 1 where
    nothing is estimated (background, ``R_px < 1``). The pixel's two draws (:func:`pixel_draws`)
    are shifted by ``rotation_shift`` and ``first_shift`` (fractions, wrapped into [0, 1)); the
    single-frame kernel passes 0 for both, previous-frame reuse (:mod:`hbao_warp.temporal`) turns
    them from frame to frame."""
    z = covered_depth(depth, mask, i, j)
    if z == 0.0:
        return 1.0
    px = float(i) + 0.5
    py = float(j) + 0.5
    p = unproject(px, py, z, intr)
    n = facing_normal(normal[j, i], p)

    radius_px = projected_radius(radius, z, intr, max_radius_px)
    if radius_px < 1.0:
        return 1.0
    step_px = radius_px / float(steps + 1)

    draws = pixel_draws(seed, i, j, depth.shape[1], jitter, rotation_shift, first_shift)
    rotation = draws[0] * TWO_PI / float(directions)
    first = draws[1]

    total = float(0.0)
    for k in range(directions):
        theta = rotation + float(k) * TWO_PI / float(directions)
        dx = wp.cos(theta)
        dy = wp.sin(theta)
        tangent = wp.asin(tangent_sine(px, py, dx, dy, p, n, intr))
        sin_h = wp.sin(wp.min(tangent + bias, HALF_PI))
        occlusion = float(0.0)
        for s in range(steps):
            offset = (float(s) + first) * step_px
            sample = surface_at(depth, mask, px + offset * dx, py + offset * dy, i, j, p, n, intr)
            if sample[2] == 0.0:
                continue  # outside, background or own texel: neither occludes nor stops the march
            h = sample - p
            r = wp.length(h)
            if r >= radius or r <= REL_EPS * z:
                continue
            sin_s = h[2] / r
            if sin_s > sin_h:
                occlusion += falloff(r, radius, attenuation) * (sin_s - sin_h)
                sin_h = sin_s
        total += occlusion

    occlusion_total = total / (float(directions) * (1.0 - wp.sin(bias)))
    return 1.0 - contrast * occlusion_total


@wp.kernel
def horizon_kernel(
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
    visibility = horizon_visibility(depth, normal, mask, intr, radius, max_radius_px, directions, steps, bias,
                                    attenuation, contrast, seed, jitter, 0.0, 0.0, i, j)
    out[j, i] = wp.clamp(visibility, 0.0, 1.0)


# ---------------------------------------------------------------------------------------------
# "split": slices around the normal, horizon component + normal component
# ---------------------------------------------------------------------------------------------
@wp.kernel
def split_kernel(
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
    z = covered_depth(depth, mask, i, j)
    if z == 0.0:
        return
    px = float(i) + 0.5
    py = float(j) + 0.5
    p = unproject(px, py, z, intr)
    n = facing_normal(normal[j, i], p)

    radius_px = radius * intr[0] / z
    march = radius  # world length of a march; shortened where the projected radius is capped
    if max_radius_px > 0.0 and radius_px > max_radius_px:
        march = max_radius_px * z / intr[0]  # = radius * max_radius_px / radius_px, finite when radius_px is inf
        radius_px = max_radius_px
    if radius_px < 1.0:
        return
    step = march / float(steps + 1)
    near_limit = -REL_EPS * z  # ray points must stay in front of the camera to be projected

    t1 = any_perpendicular(n)
    t2 = wp.cross(n, t1)

    state = wp.rand_init(seed, j * depth.shape[1] + i)
    rotation = float(0.0)
    first = float(1.0)
    if jitter != 0:
        rotation = wp.randf(state) * TWO_PI / float(directions)
        first = wp.randf(state)

    sin_bias = wp.sin(bias)
    total = float(0.0)
    for k in range(directions):
        theta = rotation + float(k) * TWO_PI / float(directions)
        t = wp.cos(theta) * t1 + wp.sin(theta) * t2

        # Horizon component: step along the tangent ray, deflected towards n by the horizon found.
        sin_h = sin_bias
        cos_h = wp.cos(bias)
        occlusion = float(0.0)
        for s in range(steps):
            q = p + ((float(s) + first) * step) * (cos_h * t + sin_h * n)
            if q[2] >= near_limit:
                continue
            q_px = project(q, intr)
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

        # Normal component: rays between the horizon and the normal, sin(beta) uniform in
        # [sin_h, 1] (stratified), marched until the first point under the height field.
        if normal_rays > 0:
            hits = float(0.0)
            for m in range(normal_rays):
                u = 0.5
                ray_first = float(1.0)
                if jitter != 0:
                    u = wp.randf(state)
                    ray_first = wp.randf(state)
                sin_b = sin_h + (float(m) + u) / float(normal_rays) * (1.0 - sin_h)
                cos_b = wp.sqrt(wp.max(1.0 - sin_b * sin_b, 0.0))
                d = cos_b * t + sin_b * n
                for s in range(steps):
                    dist = (float(s) + ray_first) * step
                    q = p + dist * d
                    if q[2] >= near_limit:
                        break  # the ray left the frustum through the camera plane
                    q_px = project(q, intr)
                    sample = surface_at(depth, mask, q_px[0], q_px[1], i, j, p, n, intr)
                    if sample[2] == 0.0:
                        continue
                    # The sample lies on q's view ray, so comparing depths asks whether q is
                    # under the height field.
                    if -sample[2] < -q[2] * (1.0 - HIT_EPS):
                        hits += falloff(dist, radius, attenuation)
                        break
            occlusion += (1.0 - sin_h) * hits / float(normal_rays)
        total += occlusion

    occlusion_total = total / (float(directions) * (1.0 - sin_bias))
    out[j, i] = wp.clamp(1.0 - contrast * occlusion_total, 0.0, 1.0)


# ---------------------------------------------------------------------------------------------
# Python API
# ---------------------------------------------------------------------------------------------
@dataclass
class AOResult:
    """Ambient visibility of one G-buffer: ``raw`` estimator output and ``blurred`` (both (H, W)
    float32 Warp arrays, 1 = unoccluded, background 1), and the world ``radius`` used."""

    raw: wp.array
    blurred: wp.array
    radius: float


def _check_gbuffer(gbuffer) -> tuple[int, int]:
    if not isinstance(gbuffer, GBuffer):
        raise ValueError(f"gbuffer must be a hbao_warp.GBuffer, got {type(gbuffer).__name__}")
    shape = tuple(gbuffer.depth.shape)
    if gbuffer.depth.ndim != 2 or gbuffer.depth.dtype != wp.float32:
        raise ValueError(f"gbuffer.depth must be a 2-D float32 array, got {gbuffer.depth.dtype} {shape}")
    if tuple(gbuffer.normal.shape) != shape or gbuffer.normal.dtype != wp.vec3:
        raise ValueError(f"gbuffer.normal must be a vec3 array of shape {shape}, got {gbuffer.normal.dtype} {gbuffer.normal.shape}")
    if tuple(gbuffer.mask.shape) != shape or gbuffer.mask.dtype != wp.bool:
        raise ValueError(f"gbuffer.mask must be a bool array of shape {shape}, got {gbuffer.mask.dtype} {gbuffer.mask.shape}")
    intr = np.asarray(gbuffer.intrinsics, dtype=np.float64)
    if intr.shape != (4,) or not np.all(np.isfinite(intr)) or intr[0] <= 0 or intr[1] <= 0:
        raise ValueError(f"gbuffer.intrinsics must be (fx, fy, cx, cy) with fx, fy > 0, got {gbuffer.intrinsics!r}")
    return shape


def _on_device(arr: wp.array, device) -> wp.array:
    return arr if arr.device == device else arr.to(device)


def _gbuffer_arrays(gbuffer: GBuffer, device):
    dev = gbuffer.device if device is None else resolve_device(device)
    return dev, _on_device(gbuffer.depth, dev), _on_device(gbuffer.normal, dev), _on_device(gbuffer.mask, dev)


def resolve_ao_radius(gbuffer: GBuffer, params: HBAOParams, radius: float | None = None) -> float:
    """World radius: ``radius`` if given, else ``params.resolve_radius(gbuffer.scene_width)``, else a
    quarter of the largest extent of the covered view-space positions."""
    _check_gbuffer(gbuffer)
    if not isinstance(params, HBAOParams):
        raise ValueError(f"params must be an HBAOParams, got {type(params).__name__}")
    if radius is not None:
        ok = isinstance(radius, (int, float, np.floating)) and not isinstance(radius, bool)
        if not (ok and 0 < radius <= FLOAT32_MAX):  # also refuses nan and inf
            raise ValueError(f"radius must be a number in (0, {FLOAT32_MAX:.8g}] (world units) or None, got {radius!r}")
        return float(radius)
    if params.radius is not None or gbuffer.scene_width is not None:
        return params.resolve_radius(gbuffer.scene_width)
    points = gbuffer.view_positions()[gbuffer.mask.numpy().astype(bool)]
    points = points[np.all(np.isfinite(points), axis=1)]
    extent = float(np.max(np.ptp(points, axis=0))) if len(points) else 0.0
    if extent <= 0.0:
        return 1.0  # fewer than two distinct covered points: nothing can occlude, any radius gives A = 1
    return params.resolve_radius(extent)


def depth_normals(gbuffer: GBuffer, device=None) -> wp.array:
    """View-space normals reconstructed from depth (the 2008 sample's way), (H, W) vec3.

    Each axis takes the shorter of the differences to its two covered neighbours, so a normal
    never mixes the two sides of a depth edge. Where an axis has no covered neighbour the
    G-buffer normal is used (or the direction to the camera if that is unusable). Background: 0.
    """
    _check_gbuffer(gbuffer)
    dev, depth, normal, mask = _gbuffer_arrays(gbuffer, device)
    out = wp.empty(depth.shape, dtype=wp.vec3, device=dev)
    wp.launch(depth_normals_kernel, dim=depth.shape, inputs=[depth, mask, normal, gbuffer.intrinsics_wp], outputs=[out], device=dev)
    return out


def hbao_raw(
    gbuffer: GBuffer, params: HBAOParams | None = None, radius: float | None = None, device=None, out: wp.array | None = None
) -> wp.array:
    """Raw (unblurred) ambient visibility, (H, W) float32 in [0, 1]; background pixels are 1.

    ``radius`` (world units) overrides the one ``params`` and the G-buffer give
    (see :func:`resolve_ao_radius`).
    """
    params = params_or_default(params)
    world_radius = resolve_ao_radius(gbuffer, params, radius)  # checks the G-buffer
    if params.estimator != "hbao":
        from .baselines import estimate  # baselines imports this module

        result = estimate(gbuffer, params, params.estimator, radius=world_radius, device=device,
                          thickness=params.thickness, sectors=params.sectors, sector_weighting=params.sector_weighting,
                          multibounce_albedo=params.multibounce_albedo, falloff_range=params.falloff_range)
        if out is None:
            return result
        wp.copy(out, result)
        return out
    from .fast import AOPlan, uses_ao_plan  # the performance variants; the kernels here are their reference

    if uses_ao_plan(params):
        return AOPlan(gbuffer, params, radius=world_radius, device=device, out=out).run()
    dev, depth, normal, mask = _gbuffer_arrays(gbuffer, device)
    if params.normals == "depth":
        normal = depth_normals(gbuffer, device=dev)
    out = output_array(out, depth.shape, wp.float32, dev)
    common = dict(
        intr=gbuffer.intrinsics_wp,
        radius=world_radius,
        # No sample can land beyond the image diagonal: capping there keeps every step on the
        # image when R_px exceeds it (a huge radius would otherwise step straight off it, A = 1).
        max_radius_px=min(float(params.max_radius_pixels or math.inf), math.hypot(*depth.shape)),
        directions=params.directions,
        steps=params.steps,
    )
    tail = dict(
        bias=math.radians(params.angle_bias),
        attenuation=ATTENUATION_CODE[params.attenuation],
        contrast=float(params.contrast),
        seed=params.seed,
        jitter=int(params.jitter),
    )
    if params.formulation == "horizon":
        inputs = [depth, normal, mask, *common.values(), *tail.values()]
        kernel = horizon_kernel
    else:
        inputs = [depth, normal, mask, *common.values(), params.normal_rays, *tail.values()]
        kernel = split_kernel
    wp.launch(kernel, dim=depth.shape, inputs=inputs, outputs=[out], device=dev)
    return out


def ao_input(ao, gbuffer: GBuffer, device) -> wp.array:
    """``ao``, (H, W) float32 ambient visibility over ``gbuffer`` (numpy or Warp), as a Warp array
    on ``device``; ValueError if it is not one of the G-buffer's shape, or if a numpy array holds
    non-finite values at covered pixels. A Warp array is not read back (that would cost a copy a
    frame): whatever it holds, the blur and the composite write finite values."""
    shape = tuple(gbuffer.depth.shape)
    if isinstance(ao, np.ndarray):
        if ao.shape == shape and np.issubdtype(ao.dtype, np.number):
            covered = gbuffer.mask.numpy().astype(bool)
            bad = int(np.count_nonzero(~np.isfinite(ao[covered])))
            if bad:
                raise ValueError(f"ao has {bad} covered pixels that are not finite (ambient visibility is in [0, 1])")
        ao = wp.array(np.ascontiguousarray(ao, dtype=np.float32), dtype=wp.float32, device=device)
    if not isinstance(ao, wp.array) or tuple(ao.shape) != shape or ao.dtype != wp.float32:
        raise ValueError(f"ao must be a float32 array of shape {shape} (the gbuffer's), "
                         f"got {getattr(ao, 'dtype', type(ao))} {getattr(ao, 'shape', '')}")
    return _on_device(ao, device)


def output_array(out, shape, dtype, device) -> wp.array:
    """``out`` checked against the shape, dtype and device a stage writes, or a new array.

    Preallocated outputs let a frame be repeated (timed, or captured in a CUDA graph) without
    allocating.
    """
    if out is None:
        return wp.empty(shape, dtype=dtype, device=device)
    if not isinstance(out, wp.array) or tuple(out.shape) != tuple(shape) or out.dtype != dtype or out.device != device:
        raise ValueError(f"out must be a {dtype.__name__} Warp array of shape {tuple(shape)} on {device}")
    return out


def hbao(gbuffer: GBuffer, camera=None, params: HBAOParams | None = None, device=None, timer=None) -> AOResult:
    """HBAO of a G-buffer: raw visibility, its cross-bilateral blur and the radius used.

    ``camera`` is optional (the intrinsics come from the G-buffer); if given it must match the
    G-buffer's resolution and intrinsics. ``blur_radius`` 0 makes ``blurred`` a copy of ``raw``.
    ``timer``, a :class:`~hbao_warp._device.StageTimer`, records the stages "ao" (normals from
    depth included) and "blur".
    """
    from .blur import bilateral_blur

    params = params_or_default(params)
    height, width = _check_gbuffer(gbuffer)
    if camera is not None:
        if (getattr(camera, "width", None), getattr(camera, "height", None)) != (width, height) or not np.allclose(
            camera.intrinsics, gbuffer.intrinsics, rtol=1e-5
        ):
            raise ValueError("camera must match the gbuffer's resolution and intrinsics (or be None)")
    world_radius = resolve_ao_radius(gbuffer, params)
    with timer.stage("ao") if timer is not None else nullcontext():
        raw = hbao_raw(gbuffer, params, radius=world_radius, device=device)
    with timer.stage("blur") if timer is not None else nullcontext():
        if params.blur_radius == 0:
            blurred = wp.clone(raw)
        else:
            blurred = bilateral_blur(raw, gbuffer, params.blur_radius, params.blur_sharpness, device=raw.device,
                                     fast_math=params.fast_math)
    return AOResult(raw=raw, blurred=blurred, radius=world_radius)
