"""The estimators HBAO is compared with: Shanmugam & Okan 2007, GTAO 2016 and the visibility bitmask 2023.

All three read the same G-buffer as HBAO, take the same knobs from :class:`HBAOParams` (``directions``,
``steps``, ``radius``, ``max_radius_pixels``, ``normals``, ``seed``, ``jitter`` and, where it has a
meaning, ``attenuation``) and return the ambient visibility ``A`` in [0, 1] (1 = unoccluded, background
1). They march the depth buffer exactly as HBAO's "horizon" does: ``Ns`` steps of ``R_px / (Ns + 1)``
pixels with the first step jittered, samples read through :func:`hbao_warp.ao.surface_at`, no sample at
or beyond the world radius ``R``, and ``A = 1`` where ``R_px < 1``. ``angle_bias``, ``contrast`` and
``normal_rays`` are HBAO's own and play no part here.

Each estimates a definite integral, and is scored against the ray-traced reference with the same
weighting (:data:`WEIGHTING`, :func:`reference_settings`):

``"gtao"`` (Jimenez et al. 2016), cosine-weighted.
    ``Nd`` slices through the view vector ``V``, evenly spaced in angle around ``V`` over [0, pi) and
    rotated by a per-pixel random angle; each slice marches ``Ns`` steps on both sides along the
    screen line it projects to. (XeGTAO spaces the slices evenly in screen angle, which off the image
    centre, where ``V`` is oblique to the image plane, crowds them and biases the integral over
    slices: at a 40-degree field of view the bent normal of an open plane misses its normal by up
    to 2 to 4 degrees.) In a slice with the projected normal
    ``n_p`` at the signed angle ``gamma`` from ``V`` and the horizons ``h0 <= 0 <= h1`` (angles from
    ``V``, clamped to the hemisphere ``[gamma - pi/2, gamma + pi/2]``) the visible, cosine-weighted
    measure is solved in closed form,

        |n_p| * (arc(h0) + arc(h1)),   arc(h) = (cos gamma + 2 h sin gamma - cos(2 h - gamma)) / 4,

    which is ``|n_p| (cos gamma + gamma sin gamma)`` for an open slice. The result is the sum over the
    slices divided by the same sum for open slices, so an open plane gives exactly 1 for any slice
    count (the published estimator divides by ``Nd``, which gives an open plane 1 within 5e-6 at 8
    slices for normals up to 57 degrees from ``V``, and within 6e-3 at 86 degrees). Falloff, as in XeGTAO: a sample
    at distance ``r`` lowers the horizon cosine it offers towards the tangent's by its weight ``W(r)``,
    ``cos h := cos t + W(r) (cos h_s - cos t)``, with ``W`` from ``params.attenuation`` or, given
    ``falloff_range=f``, XeGTAO's ramp from 1 at ``(1 - f) R`` to 0 at ``R`` (XeGTAO uses f = 0.615).
    Without falloff (``attenuation="none"``) it estimates exactly the cosine-weighted visibility of
    the height field. Optional: the multi-bounce fit of the paper in a constant albedo, and the
    bent normal (the cosine-weighted mean unoccluded direction, also in closed form per slice).
    The published steps are spaced quadratically; here they are spaced like HBAO's, so the two are
    compared at equal sample positions.

``"bitmask"`` (Therrien et al. 2023), cosine-weighted by default.
    GTAO's slices and samples, but each sample occludes only the angles between its front face (the
    depth-buffer point ``S``) and its back face ``S + thickness * S/|S|`` (the same point pushed away
    from the camera along its own view ray), so light passes behind every occluder further than
    ``thickness`` behind its front face: right for thin objects (rails, leaves), a leak behind
    thicker ones (default ``0.25 R``, see :func:`bitmask_thickness`). The hemisphere of a slice is cut into ``sectors`` sectors (at most 32, one bit
    each) of equal measure, and a sector is occluded when its centre lies in some sample's interval;
    the slice's visibility is the fraction of free sectors. The authors' sectors are equal in angle
    and they note that AO then carries no cosine weight, which is neither of the two references;
    here the sectors are equal in the cosine-weighted slice measure (``sector_weighting="cosine"``,
    the default, so that with ``thickness`` -> infinity and many sectors it is GTAO without falloff)
    or in solid angle (``"uniform"``, comparable with HBAO). No falloff (the authors use none): only
    the hard cut at ``R``, so it is scored against the reference with ``attenuation="none"``.

``"ssao_so"`` (Shanmugam & Okan 2007), cosine-weighted.
    Every sample of an ``Nd`` x ``Ns`` polar kernel (HBAO's sample positions) is the eye-space point
    of its texel, taken as a sphere whose cross-section is the world area of the kernel cell it stands
    for at its depth (``rho * step * 2 pi / Nd`` pixels at ``z / f`` world units per pixel). A sphere
    of radius ``r`` at distance ``d`` occludes ``min(r^2 / d^2, 1) * max(n . w, 0) * W(d)`` (its
    cosine-weighted form factor), and the occlusions of all samples are summed without any
    visibility between them: ``A = clamp(1 - sum, 0, 1)``. Where spheres overlap as seen from the
    pixel (a surface seen edge-on from it, or occluders behind occluders) their occlusion counts
    twice, which is the over-occlusion the seed criticises.

``"hbao"`` (or ``"horizon"`` / ``"split"``, which set ``params.formulation``) is
:func:`hbao_warp.ao.hbao_raw`, uniform solid-angle weighting.

Noise: ``state = wp.rand_init(seed, j * W + i)``; the first draw rotates the slices (or kernel
directions), the second is the fraction of the first step. With ``jitter=False`` there is no
rotation and the fraction is 1.
"""

from __future__ import annotations

import math

import numpy as np
import warp as wp

from .ao import (
    HALF_PI,
    REL_EPS,
    TWO_PI,
    _gbuffer_arrays,
    covered_depth,
    depth_normals,
    facing_normal,
    falloff,
    hbao_raw,
    pixel_draws,
    projected_radius,
    resolve_ao_radius,
    slice_noise,
    surface_at,
)
from .camera import unproject
from .params import ATTENUATION_CODE, HBAOParams, params_or_default
from .raster import GBuffer

# No gradients are taken through these kernels: no backward code (half the compile time).
wp.set_module_options({"enable_backward": False})

ESTIMATORS = ("hbao", "gtao", "bitmask", "ssao_so")
# Names that select HBAO with a given formulation.
HBAO_ALIASES = ("horizon", "split")

# The weighting of the reference each estimator is scored against (see the module docstring).
WEIGHTING = {
    "hbao": "uniform",
    "horizon": "uniform",
    "split": "uniform",
    "gtao": "cosine",
    "bitmask": "cosine",  # with sector_weighting="uniform": "uniform"
    "ssao_so": "cosine",
}

SECTOR_WEIGHTINGS = ("cosine", "uniform")
DEFAULT_SECTORS = 32
MAX_SECTORS = 32  # one 32-bit word per slice, as in the paper (held in 64 bits so 1 << 32 is defined)
# Bitmask thickness when none is given, as a fraction of the radius (see bitmask_thickness).
THICKNESS_FRACTION = 0.25

PI = wp.constant(math.pi)


# ---------------------------------------------------------------------------------------------
# Slice geometry shared by GTAO and the bitmask
# ---------------------------------------------------------------------------------------------
@wp.func
def view_basis(view: wp.vec3) -> wp.mat33:
    """Columns: two unit vectors perpendicular to ``view`` and to each other, then ``view``."""
    a = wp.vec3(1.0, 0.0, 0.0)
    if wp.abs(view[0]) > 0.9:
        a = wp.vec3(0.0, 1.0, 0.0)
    e1 = wp.normalize(a - wp.dot(a, view) * view)
    return wp.matrix_from_cols(e1, wp.cross(view, e1), view)


@wp.func
def slice_tangent(basis: wp.mat33, psi: float) -> wp.vec3:
    """Unit vector perpendicular to the view vector at angle ``psi`` around it: the slice's tangent.

    Slices are spaced evenly in this angle, so they sample the directions around ``V`` uniformly
    at every pixel; spacing them evenly in screen angle instead would crowd them off the image
    centre, where ``V`` is oblique to the image plane.
    """
    return wp.cos(psi) * wp.vec3(basis[0, 0], basis[1, 0], basis[2, 0]) + wp.sin(psi) * wp.vec3(
        basis[0, 1], basis[1, 1], basis[2, 1]
    )


@wp.func
def screen_direction(p: wp.vec3, t: wp.vec3, intr: wp.vec4) -> wp.vec2:
    """Unit screen direction in which ``p + eps * t`` moves away from ``p``'s pixel.

    The slice (the plane through the camera, ``p`` and ``p + t``) projects to the line through
    ``p``'s pixel in this direction, so every sample read along it lies in the slice.
    """
    z = -p[2]
    d = wp.vec2(intr[0] * (t[0] * z + p[0] * t[2]), -intr[1] * (t[1] * z + p[1] * t[2]))
    return wp.normalize(d)


@wp.func
def slice_angle(h: wp.vec3, view: wp.vec3, t: wp.vec3) -> float:
    """Signed angle of ``h`` (in the slice) from ``view``, positive towards ``t``, in [-pi, pi]."""
    return wp.atan2(wp.dot(h, t), wp.dot(h, view))


@wp.func
def cos_arc(h: float, gamma: float) -> float:
    """``integral_0^h cos(theta - gamma) sin(theta) d theta``: GTAO's inner integral.

    Non-negative on either side of 0 for ``|h - gamma| <= pi/2``; for h < 0 it is the integral of
    ``cos(theta - gamma) |sin theta|`` over [h, 0].
    """
    return 0.25 * (wp.cos(gamma) + 2.0 * h * wp.sin(gamma) - wp.cos(2.0 * h - gamma))


@wp.func
def slice_measure(theta: float, gamma: float, cosine: int) -> float:
    """Signed measure of the slice's directions between ``view`` (0) and ``theta``.

    Cosine-weighted (``cosine`` 1): ``integral cos(t - gamma) |sin t| dt``; uniform (0):
    ``integral |sin t| dt``. Increasing in ``theta`` on the hemisphere [gamma - pi/2, gamma + pi/2].
    """
    if cosine != 0:
        g = cos_arc(theta, gamma)
        if theta < 0.0:
            return -g
        return g
    g = 1.0 - wp.cos(theta)
    if theta < 0.0:
        return -g
    return g


@wp.func
def bent_sin_moment(h: float, gamma: float) -> float:
    """``integral_0^h cos(theta - gamma) sin^2(theta) d theta``: the bent normal along the slice tangent."""
    c = wp.cos(h)
    s = wp.sin(h)
    return wp.cos(gamma) * s * s * s / 3.0 + wp.sin(gamma) * (2.0 / 3.0 - c + c * c * c / 3.0)


@wp.func
def bent_cos_moment(h: float, gamma: float) -> float:
    """``integral_0^h cos(theta - gamma) sin(theta) cos(theta) d theta``: the bent normal along ``view``."""
    c = wp.cos(h)
    s = wp.sin(h)
    return wp.cos(gamma) * (1.0 - c * c * c) / 3.0 + wp.sin(gamma) * s * s * s / 3.0


@wp.func
def gtao_weight(r: float, radius: float, code: int, falloff_range: float) -> float:
    """GTAO's falloff weight: XeGTAO's linear ramp over the last ``falloff_range * R`` if
    ``falloff_range`` > 0, else the shared attenuation ``W(r)``."""
    if falloff_range > 0.0:
        return wp.clamp((radius - r) / (falloff_range * radius), 0.0, 1.0)
    return falloff(r, radius, code)


@wp.func
def multibounce(visibility: float, albedo: float) -> float:
    """Jimenez et al. 2016's cubic fit of multi-bounce visibility in the albedo."""
    a = 2.0404 * albedo - 0.3324
    b = -4.7951 * albedo + 0.6417
    c = 2.7552 * albedo + 0.6903
    x = visibility
    return wp.max(x, ((x * a + b) * x + c) * x)


@wp.func
def sector_bits(first: int, last: int) -> wp.int64:
    """Bits ``first`` to ``last - 1`` set (0 <= first <= last <= 32)."""
    one = wp.int64(1)
    return ((one << wp.int64(last)) - one) ^ ((one << wp.int64(first)) - one)


# ---------------------------------------------------------------------------------------------
# GTAO
# ---------------------------------------------------------------------------------------------
@wp.kernel
def gtao_kernel(
    depth: wp.array2d(dtype=float),
    normal: wp.array2d(dtype=wp.vec3),
    mask: wp.array2d(dtype=wp.bool),
    intr: wp.vec4,
    radius: float,
    max_radius_px: float,
    directions: int,
    steps: int,
    attenuation: int,
    falloff_range: float,
    albedo: float,
    seed: int,
    jitter: int,
    want_bent: int,
    out: wp.array2d(dtype=float),
    bent_out: wp.array2d(dtype=wp.vec3),
):
    # bent_out is read and written only where want_bent is 1 (otherwise it may be a 1 x 1 dummy).
    j, i = wp.tid()
    out[j, i] = 1.0
    if want_bent != 0:
        bent_out[j, i] = wp.vec3(0.0)
    z = covered_depth(depth, mask, i, j)
    if z == 0.0:
        return
    px = float(i) + 0.5
    py = float(j) + 0.5
    p = unproject(px, py, z, intr)
    n = facing_normal(normal[j, i], p)
    view = -wp.normalize(p)
    basis = view_basis(view)
    if want_bent != 0:
        bent_out[j, i] = n

    radius_px = projected_radius(radius, z, intr, max_radius_px)
    if radius_px < 1.0:
        return
    step_px = radius_px / float(steps + 1)

    draws = pixel_draws(seed, i, j, depth.shape[1], jitter, 0.0, 0.0)  # the rotation in units of pi / Nd
    rotation = draws[0]
    first = draws[1]

    visible = float(0.0)
    open_total = float(0.0)
    bent = wp.vec3(0.0)
    for k in range(directions):
        t = slice_tangent(basis, (rotation + float(k)) * PI / float(directions))
        screen = screen_direction(p, t, intr)
        dx = screen[0]
        dy = screen[1]
        axis = wp.cross(view, t)
        n_p = n - wp.dot(n, axis) * axis
        n_len = wp.length(n_p)
        gamma = wp.clamp(slice_angle(n_p, view, t), -HALF_PI, HALF_PI)
        # Horizon cosines start at the tangent on each side: cos(gamma +- pi/2) = -+ sin(gamma).
        low_pos = -wp.sin(gamma)
        low_neg = wp.sin(gamma)
        best_pos = low_pos
        best_neg = low_neg
        for s in range(steps):
            offset = (float(s) + first) * step_px
            for side in range(2):
                sign = 1.0 - 2.0 * float(side)
                sample = surface_at(depth, mask, px + sign * offset * dx, py + sign * offset * dy, i, j, p, n, intr)
                if sample[2] == 0.0:
                    continue  # outside, background or own texel
                h = sample - p
                r = wp.length(h)
                if r >= radius or r <= REL_EPS * z:
                    continue
                w = gtao_weight(r, radius, attenuation, falloff_range)
                c = wp.dot(h, view) / r
                if side == 0:
                    best_pos = wp.max(best_pos, low_pos + w * (c - low_pos))
                else:
                    best_neg = wp.max(best_neg, low_neg + w * (c - low_neg))
        h1 = wp.min(wp.acos(wp.clamp(best_pos, -1.0, 1.0)), gamma + HALF_PI)
        h0 = wp.max(-wp.acos(wp.clamp(best_neg, -1.0, 1.0)), gamma - HALF_PI)
        visible += n_len * (cos_arc(h0, gamma) + cos_arc(h1, gamma))
        open_total += n_len * (wp.cos(gamma) + gamma * wp.sin(gamma))
        if want_bent != 0:
            bent += n_len * (
                (bent_sin_moment(h0, gamma) + bent_sin_moment(h1, gamma)) * t
                + (bent_cos_moment(h0, gamma) + bent_cos_moment(h1, gamma)) * view
            )

    a = float(1.0)
    if open_total > 0.0:
        a = wp.clamp(visible / open_total, 0.0, 1.0)
    if albedo >= 0.0:
        a = wp.clamp(multibounce(a, albedo), 0.0, 1.0)
    out[j, i] = a
    length = wp.length(bent)
    if want_bent != 0 and length > 0.0 and wp.isfinite(length):
        bent_out[j, i] = bent / length


# ---------------------------------------------------------------------------------------------
# Visibility bitmask
# ---------------------------------------------------------------------------------------------
@wp.kernel
def bitmask_kernel(
    depth: wp.array2d(dtype=float),
    normal: wp.array2d(dtype=wp.vec3),
    mask: wp.array2d(dtype=wp.bool),
    intr: wp.vec4,
    radius: float,
    max_radius_px: float,
    directions: int,
    steps: int,
    thickness: float,
    sectors: int,
    cosine: int,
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
    view = -wp.normalize(p)
    basis = view_basis(view)

    radius_px = projected_radius(radius, z, intr, max_radius_px)
    if radius_px < 1.0:
        return
    step_px = radius_px / float(steps + 1)

    draws = pixel_draws(seed, i, j, depth.shape[1], jitter, 0.0, 0.0)  # the rotation in units of pi / Nd
    rotation = draws[0]
    first = draws[1]

    count = float(sectors)
    visible = float(0.0)
    open_total = float(0.0)
    for k in range(directions):
        t = slice_tangent(basis, (rotation + float(k)) * PI / float(directions))
        screen = screen_direction(p, t, intr)
        dx = screen[0]
        dy = screen[1]
        axis = wp.cross(view, t)
        n_p = n - wp.dot(n, axis) * axis
        gamma = wp.clamp(slice_angle(n_p, view, t), -HALF_PI, HALF_PI)
        lo = gamma - HALF_PI
        hi = gamma + HALF_PI
        measure_lo = slice_measure(lo, gamma, cosine)
        span = slice_measure(hi, gamma, cosine) - measure_lo
        # The slice's share of the hemisphere: |n_p| times its open measure (cosine), or 2 (uniform).
        weight = span
        if cosine != 0:
            weight = wp.length(n_p) * span
        if span <= 0.0:
            continue
        bits = wp.int64(0)
        for s in range(steps):
            offset = (float(s) + first) * step_px
            for side in range(2):
                sign = 1.0 - 2.0 * float(side)
                sample = surface_at(depth, mask, px + sign * offset * dx, py + sign * offset * dy, i, j, p, n, intr)
                if sample[2] == 0.0:
                    continue
                h = sample - p
                r = wp.length(h)
                if r >= radius or r <= REL_EPS * z:
                    continue
                back = sample + thickness * wp.normalize(sample) - p
                a_front = slice_angle(h, view, t)
                a_back = slice_angle(back, view, t)
                a0 = wp.clamp(wp.min(a_front, a_back), lo, hi)
                a1 = wp.clamp(wp.max(a_front, a_back), lo, hi)
                # Sector k is occluded when its centre (k + 0.5) / N lies in [f0, f1): round both ends.
                f0 = (slice_measure(a0, gamma, cosine) - measure_lo) / span
                f1 = (slice_measure(a1, gamma, cosine) - measure_lo) / span
                first_bit = wp.clamp(int(wp.floor(f0 * count + 0.5)), 0, sectors)
                last_bit = wp.clamp(int(wp.floor(f1 * count + 0.5)), 0, sectors)
                if last_bit > first_bit:
                    bits = bits | sector_bits(first_bit, last_bit)
        visible += weight * (1.0 - float(wp.bit_count(bits)) / count)
        open_total += weight

    if open_total > 0.0:
        out[j, i] = wp.clamp(visible / open_total, 0.0, 1.0)


# ---------------------------------------------------------------------------------------------
# Shanmugam & Okan 2007
# ---------------------------------------------------------------------------------------------
@wp.kernel
def ssao_so_kernel(
    depth: wp.array2d(dtype=float),
    normal: wp.array2d(dtype=wp.vec3),
    mask: wp.array2d(dtype=wp.bool),
    intr: wp.vec4,
    radius: float,
    max_radius_px: float,
    directions: int,
    steps: int,
    attenuation: int,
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

    radius_px = projected_radius(radius, z, intr, max_radius_px)
    if radius_px < 1.0:
        return
    step_px = radius_px / float(steps + 1)
    # World area of one pixel at depth 1.
    pixel_area = 1.0 / (intr[0] * intr[1])

    noise = slice_noise(seed, i, j, depth.shape[1], directions, jitter)
    rotation = noise[0]
    first = noise[1]

    occlusion = float(0.0)
    for k in range(directions):
        theta = rotation + float(k) * TWO_PI / float(directions)
        dx = wp.cos(theta)
        dy = wp.sin(theta)
        for s in range(steps):
            rho = (float(s) + first) * step_px
            qx = px + rho * dx
            qy = py + rho * dy
            if not (qx >= 0.0 and qy >= 0.0 and qx < float(depth.shape[1]) and qy < float(depth.shape[0])):
                continue
            ti = int(qx)
            tj = int(qy)
            if ti == i and tj == j:
                continue
            zt = covered_depth(depth, mask, ti, tj)
            if zt == 0.0:
                continue
            # The eye-space point of the texel is the sphere's centre.
            h = unproject(float(ti) + 0.5, float(tj) + 0.5, zt, intr) - p
            d = wp.length(h)
            if d >= radius or d <= REL_EPS * z:
                continue
            cos_n = wp.dot(n, h) / d
            if cos_n <= 0.0:
                continue
            # The sphere's cross-section pi r^2 is the world area of the kernel cell at its depth.
            cell_px = rho * step_px * TWO_PI / float(directions)
            r2 = cell_px * pixel_area * zt * zt / PI
            occlusion += wp.min(r2 / (d * d), 1.0) * cos_n * falloff(d, radius, attenuation)

    out[j, i] = wp.clamp(1.0 - occlusion, 0.0, 1.0)


# ---------------------------------------------------------------------------------------------
# Python API
# ---------------------------------------------------------------------------------------------
def _is_number(value) -> bool:
    number = isinstance(value, (int, float, np.floating, np.integer)) and not isinstance(value, bool)
    return number and math.isfinite(value)


def _check_estimator(estimator) -> str:
    allowed = ESTIMATORS + HBAO_ALIASES
    if estimator not in allowed:
        raise ValueError(f"estimator must be one of {', '.join(map(repr, allowed))}; got {estimator!r}")
    return estimator


def _check_extras(thickness, sectors, sector_weighting, multibounce_albedo, falloff_range):
    if thickness is not None and not (_is_number(thickness) and thickness > 0):
        raise ValueError(f"thickness must be None or a finite number > 0 (world units), got {thickness!r}")
    if isinstance(sectors, bool) or not isinstance(sectors, (int, np.integer)) or not 1 <= sectors <= MAX_SECTORS:
        raise ValueError(f"sectors must be an integer in [1, {MAX_SECTORS}], got {sectors!r}")
    if sector_weighting not in SECTOR_WEIGHTINGS:
        allowed = ", ".join(map(repr, SECTOR_WEIGHTINGS))
        raise ValueError(f"sector_weighting must be one of {allowed}; got {sector_weighting!r}")
    if multibounce_albedo is not None and not (_is_number(multibounce_albedo) and 0 <= multibounce_albedo <= 1):
        raise ValueError(f"multibounce_albedo must be None (off) or a number in [0, 1], got {multibounce_albedo!r}")
    if falloff_range is not None and not (_is_number(falloff_range) and 0 < falloff_range <= 1):
        raise ValueError(f"falloff_range must be None or a number in (0, 1], got {falloff_range!r}")


def weighting_of(estimator: str, sector_weighting: str = "cosine") -> str:
    """``"uniform"`` or ``"cosine"``: the weighting ``estimator`` integrates (:data:`WEIGHTING`)."""
    _check_estimator(estimator)
    if estimator == "bitmask":
        _check_extras(None, DEFAULT_SECTORS, sector_weighting, None, None)
        return sector_weighting
    return WEIGHTING[estimator]


def reference_settings(estimator: str, params: HBAOParams | None = None, sector_weighting: str = "cosine") -> dict:
    """``weighting`` and ``attenuation`` of the ray-traced reference that ``estimator`` is scored
    against, as keywords for :func:`hbao_warp.reference.reference_ao`.

    The attenuation is ``params.attenuation`` except for the bitmask, which has no falloff
    (``"none"``). GTAO's horizon-blending falloff is not the reference's ``W(r)`` per ray (they agree
    for ``"none"``), nor is S-O's ``W(d)`` per sphere: with a falloff their scores include that
    difference.
    """
    params = params_or_default(params)
    attenuation = "none" if estimator == "bitmask" else params.attenuation
    return {"weighting": weighting_of(estimator, sector_weighting), "attenuation": attenuation}


def bitmask_thickness(radius: float, thickness: float | None = None) -> float:
    """The bitmask's thickness in world units: ``thickness`` if given, else ``THICKNESS_FRACTION * radius``.

    Tied to the radius so that the estimator is scale-invariant, like the radius itself. The
    fraction trades two errors: each sample occludes only the angles between its front and back
    faces, so a thickness below the spacing of the samples leaves gaps on solid occluders
    (under-occlusion), and a thickness above a thin object's puts back the height field's
    over-occlusion behind it. Against the cosine reference (no falloff, 8 x 8 and 8 x 16) the
    error on the solid furniture of "room" and "courtyard" is smallest for 0.2 R to 0.5 R and
    grows fast below 0.1 R; a plate 0.04 R thick floating over a floor still loses three quarters
    of the height field's over-occlusion behind it at 0.25 R.
    """
    return float(thickness) if thickness is not None else THICKNESS_FRACTION * float(radius)


def _prepare(gbuffer, params, radius, device):
    params = params_or_default(params)
    world_radius = resolve_ao_radius(gbuffer, params, radius)  # checks the G-buffer
    dev, depth, normal, mask = _gbuffer_arrays(gbuffer, device)
    if params.normals == "depth":
        normal = depth_normals(gbuffer, device=dev)
    return params, world_radius, dev, depth, normal, mask


def gtao(
    gbuffer: GBuffer,
    params: HBAOParams | None = None,
    radius: float | None = None,
    device=None,
    *,
    multibounce_albedo: float | None = None,
    falloff_range: float | None = None,
) -> tuple[wp.array, wp.array]:
    """GTAO visibility (H, W) float32 and bent normals (H, W) vec3 (unit, view space; 0 on
    background), from one launch.

    ``multibounce_albedo`` in [0, 1] applies the paper's multi-bounce fit (None: off);
    ``falloff_range`` in (0, 1] selects XeGTAO's linear ramp instead of ``params.attenuation``.
    Where nothing is marched (``R_px < 1``) the bent normal is the normal.
    """
    return _gtao(gbuffer, params, radius, device, multibounce_albedo, falloff_range, want_bent=True)


def _gtao(gbuffer, params, radius, device, multibounce_albedo, falloff_range, want_bent):
    _check_extras(None, DEFAULT_SECTORS, "cosine", multibounce_albedo, falloff_range)
    params, world_radius, dev, depth, normal, mask = _prepare(gbuffer, params, radius, device)
    out = wp.empty(depth.shape, dtype=wp.float32, device=dev)
    # Without bent normals the kernel skips their moments and writes nothing to a 1 x 1 stand-in.
    bent = wp.empty(depth.shape if want_bent else (1, 1), dtype=wp.vec3, device=dev)
    wp.launch(
        gtao_kernel,
        dim=depth.shape,
        inputs=[depth, normal, mask, gbuffer.intrinsics_wp, world_radius, float(params.max_radius_pixels or 0.0),
                params.directions, params.steps, ATTENUATION_CODE[params.attenuation],
                float(falloff_range or 0.0), -1.0 if multibounce_albedo is None else float(multibounce_albedo),
                params.seed, int(params.jitter), int(want_bent)],
        outputs=[out, bent],
        device=dev,
    )
    return out, bent


def bent_normals(gbuffer: GBuffer, params: HBAOParams | None = None, radius: float | None = None, device=None, *,
                 falloff_range: float | None = None) -> wp.array:
    """GTAO's bent normals, (H, W) vec3: the cosine-weighted mean unoccluded direction per pixel."""
    return gtao(gbuffer, params, radius, device, falloff_range=falloff_range)[1]


def estimate(
    gbuffer: GBuffer,
    params: HBAOParams | None = None,
    estimator: str = "gtao",
    radius: float | None = None,
    device=None,
    *,
    thickness: float | None = None,
    sectors: int = DEFAULT_SECTORS,
    sector_weighting: str = "cosine",
    multibounce_albedo: float | None = None,
    falloff_range: float | None = None,
) -> wp.array:
    """Raw ambient visibility of ``gbuffer`` by ``estimator``, (H, W) float32 in [0, 1], background 1.

    estimator:
        ``"gtao"``, ``"bitmask"``, ``"ssao_so"``, or ``"hbao"`` (``params.formulation``), ``"horizon"``,
        ``"split"`` (HBAO with that formulation).
    params, radius, device:
        As for :func:`hbao_warp.ao.hbao_raw`; see the module docstring for the fields each estimator uses.
    thickness:
        Bitmask only: constant thickness of every depth sample in world units, > 0. Default
        ``THICKNESS_FRACTION * R`` (0.25 R; see :func:`bitmask_thickness`).
    sectors:
        Bitmask only: sectors per slice, in [1, 32] (default 32, the paper's).
    sector_weighting:
        Bitmask only: ``"cosine"`` (default) or ``"uniform"``, the measure the sectors split equally.
    multibounce_albedo:
        GTAO only: albedo in [0, 1] of the multi-bounce fit, or None (off).
    falloff_range:
        GTAO only: XeGTAO's falloff ramp, a fraction in (0, 1] of R, or None (``params.attenuation``).
    """
    _check_estimator(estimator)
    _check_extras(thickness, sectors, sector_weighting, multibounce_albedo, falloff_range)
    if estimator in ("hbao",) + HBAO_ALIASES:
        params = params_or_default(params)
        if estimator in HBAO_ALIASES:
            params = params.replace(formulation=estimator)
        return hbao_raw(gbuffer, params, radius=radius, device=device)
    if estimator == "gtao":
        visibility, _ = _gtao(gbuffer, params, radius, device, multibounce_albedo, falloff_range, want_bent=False)
        return visibility

    params, world_radius, dev, depth, normal, mask = _prepare(gbuffer, params, radius, device)
    out = wp.empty(depth.shape, dtype=wp.float32, device=dev)
    common = [depth, normal, mask, gbuffer.intrinsics_wp, world_radius, float(params.max_radius_pixels or 0.0),
              params.directions, params.steps]
    noise = [params.seed, int(params.jitter)]
    if estimator == "bitmask":
        inputs = common + [bitmask_thickness(world_radius, thickness), int(sectors),
                           int(sector_weighting == "cosine")] + noise
        wp.launch(bitmask_kernel, dim=depth.shape, inputs=inputs, outputs=[out], device=dev)
    else:
        inputs = common + [ATTENUATION_CODE[params.attenuation]] + noise
        wp.launch(ssao_so_kernel, dim=depth.shape, inputs=inputs, outputs=[out], device=dev)
    return out
