"""Device functions every AO kernel shares: how the G-buffer is read, the per-pixel noise, the
slice geometry, and the two structs an estimator sees (:class:`AOConstants`, :class:`Pixel`).

Reading the height field. A step lands at a continuous pixel position ``q``; its sample is the
texel ``floor(q)`` (so its depth and its footprint come from one texel). Taken at the texel centre,
the sample lies off the slice by up to half a pixel, and on a slanted plane that alone puts it
above the tangent and makes the plane occlude itself. So :func:`surface_at` keeps the texel's height
above P's tangent plane (measured along the texel's view ray) and places it at that height on the
exact view ray through ``q``. On any plane this gives exactly the plane's point on the slice
(A = 1 for every open plane, with or without bias); elsewhere it differs from the texel centre by
a sub-pixel, first-order correction. Where the tangent plane is grazing on either ray the texel
centre is used as it is. :func:`texel_point` is the plain reading: the texel's centre point.

Noise: ``state = wp.rand_init(seed, j * W + i)``; the first draw is the rotation of the pixel's
direction set (in units of the direction spacing), the second the fraction of the first step; an
estimator that needs more draws continues from :attr:`Pixel.rng`. With ``jitter`` 0 there is no
rotation and the fraction is 1, so the steps sit exactly at ``k * step`` for k = 1..Ns.
"""

from __future__ import annotations

import math

import warp as wp

from ..camera import project, unproject, view_ray

# No gradients are taken through these kernels: no backward code (half the compile time).
wp.set_module_options({"enable_backward": False})

PI = wp.constant(math.pi)
TWO_PI = wp.constant(2.0 * math.pi)
HALF_PI = wp.constant(0.5 * math.pi)
# A view ray whose direction makes |cos| < GRAZING with the tangent plane's normal is grazing: the
# plane's depth along it is ill-conditioned and is not used.
GRAZING = wp.constant(1.0e-3)
# Lengths below REL_EPS * depth count as zero (a sample at P itself has no elevation).
REL_EPS = wp.constant(1.0e-6)
# A ray-marched point is under the height field when the surface on its view ray is nearer than
# (1 - HIT_EPS) times its depth; float32 depths carry relative errors near 1e-7.
HIT_EPS = wp.constant(1.0e-4)


@wp.struct
class GBufferView:
    """The G-buffer arrays an AO kernel reads: view-space depth (> 0), normal and coverage, and
    the depth layers' front and back depths, (k, H, W), for estimators that read them (1 x 1 x 1
    otherwise). With a guard band these are the grown image's (see ``AOConstants.margin``)."""

    depth: wp.array2d(dtype=float)
    normal: wp.array2d(dtype=wp.vec3)
    mask: wp.array2d(dtype=wp.bool)
    front: wp.array3d(dtype=float)
    back: wp.array3d(dtype=float)
    # The hybrid estimator's scene knowledge (hbao_warp.ao.hybrid): the view-space mesh's id (0:
    # none) and, per output pixel, how many of its slices it traced (1 x 1 when off).
    mesh: wp.uint64
    flagged: wp.array2d(dtype=wp.int32)


@wp.struct
class AOConstants:
    """Everything an AO kernel needs besides the G-buffer, derived once a frame from
    :class:`~hbao_warp.HBAOParams` by :func:`hbao_warp.ao.ao_constants`.

    Shared: ``intr`` (fx, fy, cx, cy), the world ``radius``, ``max_radius_px`` (the cap on the
    projected radius: the image diagonal, or a smaller ``max_radius_pixels``), ``directions``,
    ``steps``, ``attenuation`` (0 none, 1 linear, 2 quadratic), ``seed``, ``jitter`` (0 or 1),
    ``rotation_shift`` and ``first_shift`` (fractions added to the pixel's two draws; previous-frame
    reuse turns them, 0 otherwise) and ``clamp_output`` (0 keeps the value before the final clamp
    to [0, 1]). ``margin``: the guard band's width, the offset of output pixel (i, j) in the
    G-buffer arrays (0 without one); ``noise_width``: the output's width, which numbers the pixels
    for the noise (so a guard band leaves the noise as it is); ``layer_count``: the depth layers
    in ``GBufferView.front`` and ``back`` (0: none). Estimator options: ``bias`` (HBAO's angle bias, radians), ``contrast`` and
    ``normal_rays`` (HBAO), ``falloff_range`` (GTAO, 0 = off), ``albedo`` (GTAO's multi-bounce, < 0
    = off), ``want_bent`` (GTAO's bent normals), ``thickness`` (world units), ``sectors`` and
    ``cosine`` (the bitmask's sector count and weighting). The hybrid estimator's
    ``fallback_rays``, ``fallback_mode``, ``fallback_seed``, ``eps_rel``, ``eps_abs``,
    ``ray_weighting`` and ``ray_attenuation``: see :mod:`hbao_warp.ao.hybrid`."""

    intr: wp.vec4
    radius: float
    max_radius_px: float
    directions: int
    steps: int
    attenuation: int
    seed: int
    jitter: int
    rotation_shift: float
    first_shift: float
    clamp_output: int
    margin: int
    noise_width: int
    layer_count: int
    bias: float
    contrast: float
    normal_rays: int
    falloff_range: float
    albedo: float
    want_bent: int
    thickness: float
    sectors: int
    cosine: int
    # The hybrid estimator (hbao_warp.ao.hybrid): rays a traced slice's wedge takes (0: off), which
    # slices are traced (FALLBACK_MODE), the rays' seed, the reference's offsets, weighting
    # (0 uniform, 1 cosine) and attenuation code for this estimator.
    fallback_rays: int
    fallback_mode: int
    fallback_seed: int
    eps_rel: float
    eps_abs: float
    ray_weighting: int
    ray_attenuation: int


@wp.struct
class Pixel:
    """One covered pixel as every estimator sees it: texel ``(i, j)``, its centre ``(px, py)``, its
    depth ``z``, view-space point ``p`` and unit normal ``n`` (facing the camera), the projected
    radius ``radius_px`` and the step ``step_px`` (``radius_px / (steps + 1)``) in pixels, its two
    draws ``rotation`` and ``first`` in [0, 1) (see the module docstring), ``angle`` (the rotation
    of a direction set spread over 2 pi, in radians: ``rotation 2 pi / Nd``, made once a pixel) and
    the noise state ``rng`` after the draws (0 without jitter)."""

    i: int
    j: int
    px: float
    py: float
    z: float
    p: wp.vec3
    n: wp.vec3
    radius_px: float
    step_px: float
    rotation: float
    first: float
    angle: float
    rng: wp.uint32


# ---------------------------------------------------------------------------------------------
# Reading the G-buffer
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
def step_texel(depth: wp.array2d(dtype=float), mask: wp.array2d(dtype=wp.bool), qx: float, qy: float, own_i: int,
               own_j: int) -> wp.vec3:
    """``(column, row, covered depth)`` of the texel ``floor(q)`` a step at pixel position
    (qx, qy) lands in; depth 0 outside the image, on background or on the pixel's own texel. The
    loads every reader of the height field makes."""
    if not (qx >= 0.0 and qy >= 0.0 and qx < float(depth.shape[1]) and qy < float(depth.shape[0])):
        return wp.vec3(0.0)
    ti = int(qx)  # non-negative, so truncation is floor
    tj = int(qy)
    if ti == own_i and tj == own_j:
        return wp.vec3(0.0)
    return wp.vec3(float(ti), float(tj), covered_depth(depth, mask, ti, tj))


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
    texel = step_texel(depth, mask, qx, qy, own_i, own_j)
    zt = texel[2]
    if zt == 0.0:
        return wp.vec3(0.0)
    cx = texel[0] + 0.5
    cy = texel[1] + 0.5
    plane_at_texel = tangent_plane_depth(cx, cy, p, n, intr)
    plane_at_q = tangent_plane_depth(qx, qy, p, n, intr)
    if plane_at_texel > 0.0 and plane_at_q > 0.0:
        zq = zt + (plane_at_q - plane_at_texel)
        if zq > 0.0:
            return unproject(qx, qy, zq, intr)
    return unproject(cx, cy, zt, intr)


@wp.func
def tangent_step(px: float, py: float, dx: float, dy: float, p: wp.vec3, n: wp.vec3, intr: wp.vec4) -> wp.vec3:
    """The tangent-plane vector from P that moves its pixel (px, py) by the screen direction
    (dx, dy): to the plane's point one pixel along, or the orthographic tangent where the plane
    does not meet that pixel's ray in front of the camera."""
    plane = tangent_plane_depth(px + dx, py + dy, p, n, intr)
    if plane > 0.0:
        return unproject(px + dx, py + dy, plane, intr) - p
    # Orthographic tangent: the slice direction in view space (pixel y grows downward).
    return wp.vec3(dx, -dy, -(n[0] * dx - n[1] * dy) / wp.max(n[2], 1.0e-4))


@wp.func
def tangent_sine(px: float, py: float, dx: float, dy: float, p: wp.vec3, n: wp.vec3, intr: wp.vec4) -> float:
    """Sine of the tangent elevation (from the image plane) in screen direction (dx, dy) at P."""
    t = tangent_step(px, py, dx, dy, p, n, intr)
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
# Slice geometry around the view vector (GTAO, the bitmask)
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

@wp.func
def pixel_at(g: GBufferView, c: AOConstants, i: int, j: int, z: float) -> Pixel:
    """:class:`Pixel` of covered texel ``(i, j)`` of the G-buffer arrays at depth ``z``: the same
    point, normal, radius and draws as :func:`pixel_draws` gives to output pixel
    ``(i - margin, j - margin)``."""
    q = Pixel()
    q.i = i
    q.j = j
    q.px = float(i) + 0.5
    q.py = float(j) + 0.5
    q.z = z
    q.p = unproject(q.px, q.py, z, c.intr)
    q.n = facing_normal(g.normal[j, i], q.p)
    q.radius_px = projected_radius(c.radius, z, c.intr, c.max_radius_px)
    q.step_px = q.radius_px / float(c.steps + 1)
    q.rotation = float(0.0)
    q.first = float(1.0)
    q.rng = wp.uint32(0)
    if c.jitter != 0:
        state = wp.rand_init(c.seed, (j - c.margin) * c.noise_width + (i - c.margin))
        q.rotation = wrap_unit(wp.randf(state) + c.rotation_shift)
        q.first = wrap_unit(wp.randf(state) + c.first_shift)
        q.rng = state
    q.angle = q.rotation * TWO_PI / float(c.directions)
    return q


@wp.func
def texel_point(depth: wp.array2d(dtype=float), mask: wp.array2d(dtype=wp.bool), qx: float, qy: float, own_i: int,
                own_j: int, intr: wp.vec4) -> wp.vec3:
    """The view-space centre point of the texel a step at pixel position (qx, qy) lands in; the
    zero vector outside the image, on background or on the pixel's own texel."""
    texel = step_texel(depth, mask, qx, qy, own_i, own_j)
    if texel[2] == 0.0:
        return wp.vec3(0.0)
    return unproject(texel[0] + 0.5, texel[1] + 0.5, texel[2], intr)


@wp.func
def texel_load(depth: wp.array2d(dtype=float), mask: wp.array2d(dtype=wp.bool), qx: float, qy: float, own_i: int,
               own_j: int) -> float:
    """The loads of :func:`surface_at` and :func:`texel_point` without their arithmetic (gather
    floors sum it, so they read exactly what their kernel reads)."""
    return step_texel(depth, mask, qx, qy, own_i, own_j)[2]
