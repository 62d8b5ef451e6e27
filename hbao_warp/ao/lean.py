"""Lean "horizon" kernels: the estimator of :data:`hbao_warp.ao.estimators.HORIZON` with the per-sample
arithmetic cut to what it needs, compiled with fast math (``HBAOParams(fast_math=True)``).

Why these exist. The exact kernel rebuilds every sample from scratch: two view rays, two
tangent-plane depths (each a division and a square root for the grazing test), an unprojection
(two divisions), a length and a division for the sine, about ten IEEE divisions and three square
roots per sample. Here a sample costs one approximate division and, only where the horizon
rises, one reciprocal square root:

* the view ray through a step's position ``q = P_px + o (dx, dy)`` is affine in the offset ``o``,
  ``ray(q) = ray(P) + o dray``, and so is ``L(q) = n . ray(q)``, the denominator of the tangent
  plane's depth ``n.p / L``; the texel centre is ``q`` plus a sub-texel offset ``(ex, ey)``, so
  its ray and ``L`` follow by two more multiply-adds each;
* the texel's height above the tangent plane moved onto q's ray, ``plane(q) - plane(c)``, is
  ``n.p (L(c) - L(q)) / (L(q) L(c))``: one division instead of two;
* the grazing tests compare squares, so no square root;
* ``sin_s > sin_h`` is tested as ``h_z |h_z| > sin_h |sin_h| r^2`` (``x |x|`` is monotonic), so
  ``r`` is needed only when the horizon rises, where ``1 / sqrt(r^2)`` gives the sine and the
  linear falloff; the quadratic falloff uses ``r^2``;
* every load is unconditional (clamped indices, then a validity flag), so the compiler can issue
  the loads of a direction's steps ahead of their arithmetic.

The texels read, the step positions and the per-pixel noise are those of the exact kernel, so
the image agrees with it to float32 rounding of sample values (a sample on the edge of a test
can fall the other way; tests/test_fast.py bounds the difference). Fast math
(``module_options={"fast_math": True}``: approximate division, square root, sine and cosine on
CUDA) applies to these kernels only; :func:`lean_kernel` builds them with or without it, each
in a module of its own, so the option does not reach any other kernel.

Two layouts, one body (:func:`lean_kernel`): "full" reads the packed depth with per-pixel noise;
"deinterleaved" reads 16 quarter-resolution layers with one noise draw per layer
(:mod:`hbao_warp.ao.deinterleave`), so the threads of a warp step together through neighbouring
texels. The same body with the AO math switched off is each layout's gather floor.
"""

from __future__ import annotations

import math

import warp as wp

from ..params import ATTENUATION_CODE
from .deinterleave import layer_noise
from .device import REL_EPS, TWO_PI, facing_normal, projected_radius, slice_noise
from .tuning import DEFAULTS, SIZE_REGISTERS

GRAZING_SQ = wp.constant(1.0e-6)  # ao.GRAZING squared


@wp.func
def lean_offset(zt: float, ray_q: wp.vec3, l_q: float, tx: float, ty: float, texel_ray: wp.vec4, l_c: float, n_p: float,
                planar: bool, p: wp.vec3, layered: bool) -> wp.vec3:
    """``h``, the offset from P of the height-field point of :func:`hbao_warp.ao.device.surface_at` for a
    texel of depth ``zt``: its height above the tangent plane moved onto the ray ``ray_q`` through
    the step position, or the texel's own point on its centre ray (``texel_ray`` at the texel's
    coordinates ``(tx, ty)``, see :func:`lean_step`) where the plane faces away, grazes either ray
    or lies behind the camera there. ``l_q = n . ray_q``, ``l_c = n . ray_c``, ``n_p = n . p``.

    The plane's depths along the two rays are ``n_p / l_q`` and ``n_p / l_c``, so the height moved
    over is ``n_p (l_c - l_q) / (l_q l_c)``: one division. ``planar`` (:func:`slice_is_planar`)
    says the facing and grazing tests pass for every ray of the slice, so they are not made. The
    centre ray is built only where it is used, and P is subtracted in each branch (fused
    multiply-adds). ``layered`` (a constant at each call): ``texel_ray`` is the ray at layer
    positions, whose texel centres lie at ``(tx + 0.5, ty + 0.5)`` (:func:`centre_ray`).
    """
    if planar or (n_p < 0.0 and l_q < 0.0 and l_c < 0.0 and l_q * l_q > GRAZING_SQ * wp.dot(ray_q, ray_q)
                  and l_c * l_c > GRAZING_SQ * wp.dot(centre_ray(tx, ty, texel_ray, layered), centre_ray(tx, ty, texel_ray, layered))):
        zq = zt + n_p * (l_c - l_q) / (l_q * l_c)
        if zq > 0.0:
            return zq * ray_q - p
    return zt * centre_ray(tx, ty, texel_ray, layered) - p


@wp.func
def centre_ray(tx: float, ty: float, texel_ray: wp.vec4, layered: bool) -> wp.vec3:
    """The view ray through the centre of texel ``(tx, ty)``: :func:`texel_centre_ray` there, or,
    ``layered``, at the layer position ``(tx + 0.5, ty + 0.5)`` for ``texel_ray`` the ray at layer
    positions (the layered kernel's step ray, so that it keeps two values fewer in its loop)."""
    if layered:
        return texel_centre_ray(tx + 0.5, ty + 0.5, texel_ray)
    return texel_centre_ray(tx, ty, texel_ray)


# 1 / sqrt(x): one approximate reciprocal square root (MUFU.RSQ) where the module is compiled
# with fast math on CUDA, in place of the approximate square root and reciprocal that
# 1 / wp.sqrt(x) compiles to there; the IEEE square root and division otherwise, the CPU's too.
@wp.func_native("""
#if defined(__CUDA_ARCH__) && defined(__USE_FAST_MATH__)
return rsqrtf(x);
#else
return 1.0f / sqrtf(x);
#endif
""")
def reciprocal_sqrt(x: float) -> float:
    ...


FLOOR_SHIFT = wp.constant(12582912.0)  # 1.5 * 2^23: floats in [2^23, 2^24) are the integers


# The texel coordinates of a step without a float-to-int conversion. F2I runs on the same
# quarter-rate unit as the step's reciprocal (one a step) and square roots; a float add rounded
# down runs on the FMA pipe. floor(x) + 1.5 * 2^23 is exact for |x| < 2^22, its float value less
# the shift is floor(x) as a float and its bits less the shift's are floor(x) as an integer. Same
# images bit for bit as int() (a step's position is never negative, bar rounding at the image's
# edge, where its texel is then clamped into the buffer either way).
@wp.func_native("""
#if defined(__CUDA_ARCH__)
return __fadd_rd(x, 12582912.0f);
#else
return wp::floor(x) + 12582912.0f;
#endif
""")
def shifted_floor(x: float) -> float:
    """``floor(x) + FLOOR_SHIFT``, exactly, for ``|x| < 2^22``: one float add rounded down."""
    ...


@wp.func_native("""
#if defined(__CUDA_ARCH__)
return __float_as_int(s) - 0x4B400000;
#else
return (int)(s - 12582912.0f);
#endif
""")
def shifted_floor_int(s: float) -> int:
    """``floor(x)`` as an integer from ``s = shifted_floor(x)``: the bits of ``s`` less those of ``FLOOR_SHIFT``."""
    ...


@wp.func
def texel_centre_ray(tx: float, ty: float, texel_ray: wp.vec4) -> wp.vec3:
    """The view ray through the centre of texel ``(tx, ty)``: ``(sx tx + ox, sy ty + oy, -1)``."""
    return wp.vec3(texel_ray[0] * tx + texel_ray[1], texel_ray[2] * ty + texel_ray[3], -1.0)


@wp.func
def slice_is_planar(n_p: float, l_p: float, l_d: float, radius_px: float, reach: float, grad: wp.vec2,
                    ray_max_sq: float) -> bool:
    """Whether the tangent plane faces, and does not graze, every ray of a slice: those through
    the step positions ``o`` in [0, radius_px] pixels along it and through the texel centres up to
    ``reach`` pixels from them on each axis. ``n . ray`` is affine along the slice (``l_p + o l_d``)
    and changes by ``grad`` per pixel, so its largest value there is bounded at an end;
    ``ray_max_sq`` bounds ``|ray|^2`` over the image. Twice the grazing threshold leaves room for
    rounding, so that every per-sample test of :func:`lean_offset` would pass too. Most slices are
    planar, and their samples skip the tests."""
    l_far = l_p + wp.max(radius_px * l_d, 0.0) + reach * (wp.abs(grad[0]) + wp.abs(grad[1]))
    return n_p < 0.0 and l_far < 0.0 and l_far * l_far > 2.0 * GRAZING_SQ * ray_max_sq


@wp.func
def ray_bound_sq(intr: wp.vec4, inv_f: wp.vec2, width: int, height: int) -> float:
    """A bound on ``|ray|^2`` over the view rays through the image and 4 pixels around it."""
    rx = wp.max(wp.abs(intr[2] + 4.0), wp.abs(float(width) + 4.0 - intr[2])) * inv_f[0]
    ry = wp.max(wp.abs(intr[3] + 4.0), wp.abs(float(height) + 4.0 - intr[3])) * inv_f[1]
    return 1.0 + rx * rx + ry * ry


@wp.func
def exit_offset(e_lo: wp.vec2, e_hi: wp.vec2, ddx: float, ddy: float) -> float:
    """The offset ``o`` at which the ray ``o (ddx, ddy)`` from a point strictly inside a box leaves
    it, given the box's edges relative to the point (``e_lo < 0 < e_hi`` on each axis); +inf on
    an axis the ray does not move along (a positive distance over ``|d| = 0``, on the CPU too).

    The slice leaves a box once, so the steps inside are the first ones: a slice's last step is
    found once (:func:`steps_before`, or the deinterleaved loop's bound directly) instead of four
    tests a sample, and without a branch per axis, so the direction loop's set-up is shorter and
    fewer spilled values are reloaded a direction."""
    o_x = wp.where(ddx > 0.0, e_hi[0], -e_lo[0]) / wp.abs(ddx)
    o_y = wp.where(ddy > 0.0, e_hi[1], -e_lo[1]) / wp.abs(ddy)
    return wp.min(o_x, o_y)


@wp.func
def steps_before(o_exit: float, inv_step_px: float, first: float, steps: int) -> int:
    """How many of the steps ``o = (s + first) step_px`` (s = 0 .. steps - 1) lie before
    ``o_exit`` (``inv_step_px = 1 / step_px``). A step within rounding of the edge may be counted
    either way; its texel is then the edge one or the one past it, which the caller clamps into
    the buffer."""
    return int(wp.ceil(wp.clamp(o_exit * inv_step_px - first, 0.0, float(steps))))


@wp.func
def lean_step(
    zt: float, tx: float, ty: float, o: float, ray_p: wp.vec3, d_ray: wp.vec2, l_p: float, l_d: float,
    texel_ray: wp.vec4, texel_l: wp.vec3, n_p: float, planar: bool, p: wp.vec3, radius_sq: float,
    inv_radius: float, near_sq: float, attenuation: int, state: wp.vec3,
) -> wp.vec3:
    """One step of the horizon march at offset ``o`` along the slice, reading a texel of depth
    ``zt`` (0: no sample, as outside, background or the own texel) at integer coordinates
    ``(tx, ty)`` (as floats) of its buffer. ``state = (occlusion, sin_h, sin_h |sin_h|)``.

    Everything is affine: the step's ray ``ray_p + o d_ray`` and ``n . ray = l_p + o l_d``
    (:func:`lean_step_ray` does the rest)."""
    if not (zt > 0.0):  # also refuses NaN
        return state
    ray_q = wp.vec3(ray_p[0] + o * d_ray[0], ray_p[1] + o * d_ray[1], -1.0)
    return lean_step_ray(zt, tx, ty, ray_q, l_p + o * l_d, texel_ray, texel_l, n_p, planar, p, radius_sq,
                         inv_radius, near_sq, attenuation, state, False)


@wp.func
def lean_step_ray(
    zt: float, tx: float, ty: float, ray_q: wp.vec3, l_q: float, texel_ray: wp.vec4, texel_l: wp.vec3, n_p: float,
    planar: bool, p: wp.vec3, radius_sq: float, inv_radius: float, near_sq: float, attenuation: int,
    state: wp.vec3, radius_on_rise: bool,
) -> wp.vec3:
    """:func:`lean_step` given the step's view ray ``ray_q`` and ``l_q = n . ray_q``. The texel
    centre's ray is ``(sx tx + ox, sy ty + oy, -1)`` for ``texel_ray = (sx, ox, sy, oy)`` and its
    ``n . ray = Gx tx + Gy ty + K`` for ``texel_l = (Gx, Gy, K)``.

    The horizon test compares ``h_z |h_z|`` with ``sin_h |sin_h| r^2`` (``x |x|`` is monotonic),
    so ``r`` is needed only where the horizon rises. ``inv_radius`` is ``1 / R``.

    ``radius_on_rise`` (a constant at each call) is the layered kernel's form. It tests the radius
    and the near limit only for a rising sample, by the sign of its falloff weight (``1 - r^2 /
    R^2`` or ``1 - r / R``: positive inside the radius, to rounding), which it needs anyway: a
    sample that does not rise skips three tests, so that most steps are shorter. The same
    samples count either way (the same image bit for bit on the CPU and on CUDA); the
    interleaved kernel, which waits on its loads more, loses by testing later and keeps the
    tests first. In this form ``inv_radius`` is ``1 / R^2`` for the quadratic falloff (squared
    once by the caller) and the rising sample's ``1 / r`` is one reciprocal square root
    (:func:`reciprocal_sqrt`), a shorter branch than a square root and a division, the image
    within 2.4e-7 of the other form. In this form too ``texel_ray`` is the ray at layer
    positions, ``(sx L + ox, sy M + oy, -1)``, whose texel centres lie at ``(tx + 0.5, ty +
    0.5)``, while ``texel_l`` is that of the texel indices as in the other. The callers have
    tested ``zt > 0``."""
    l_c = texel_l[2] + texel_l[1] * ty + texel_l[0] * tx  # two fused multiply-adds
    h = lean_offset(zt, ray_q, l_q, tx, ty, texel_ray, l_c, n_p, planar, p, radius_on_rise)
    r_sq = wp.dot(h, h)
    hz = h[2]
    if not radius_on_rise:
        if r_sq >= radius_sq or r_sq <= near_sq:
            return state
        if hz * wp.abs(hz) <= state[2] * r_sq:
            return state
    elif not (hz * wp.abs(hz) > state[2] * r_sq):  # also refuses NaN
        return state
    inv_r = float(0.0)
    if radius_on_rise:
        inv_r = reciprocal_sqrt(r_sq)
    else:
        inv_r = 1.0 / wp.sqrt(r_sq)
    weight = float(1.0)
    if attenuation == 2 and radius_on_rise:
        weight = 1.0 - r_sq * inv_radius  # inv_radius = 1 / R^2 here
    elif attenuation == 2:
        weight = 1.0 - r_sq * inv_radius * inv_radius
    elif attenuation == 1:
        weight = 1.0 - r_sq * inv_r * inv_radius
    elif radius_on_rise and r_sq >= radius_sq:
        weight = 0.0
    if radius_on_rise and (not (weight > 0.0) or r_sq <= near_sq):
        return state
    sin_s = hz * inv_r
    return wp.vec3(state[0] + weight * (sin_s - state[1]), sin_s, sin_s * wp.abs(sin_s))


@wp.func
def texel_planes(n: wp.vec3, scale_x: float, offset_x: float, scale_y: float, offset_y: float) -> wp.vec3:
    """``(Gx, Gy, K)`` of :func:`lean_step` for the texel rays ``(scale_x tx + offset_x, scale_y ty
    + offset_y, -1)``."""
    return wp.vec3(n[0] * scale_x, n[1] * scale_y, n[0] * offset_x + n[1] * offset_y - n[2])


@wp.func
def lean_start(
    px: float, py: float, dx: float, dy: float, p: wp.vec3, n: wp.vec3, n_p: float, l_p: float, l_d: float,
    ray_p: wp.vec3, d_ray: wp.vec2, cos_bias: float, sin_bias: float,
) -> float:
    """``sin(min(asin(sin t) + bias, pi/2))`` for the tangent elevation ``t`` in direction (dx, dy):
    the tangent plane's point one pixel along the direction (or the orthographic tangent where the
    plane is grazing there), then ``sin(t + b) = sin t cos b + cos t sin b``."""
    ray = wp.vec3(ray_p[0] + d_ray[0], ray_p[1] + d_ray[1], -1.0)
    l = l_p + l_d
    t = wp.vec3(dx, -dy, -(n[0] * dx - n[1] * dy) / wp.max(n[2], 1.0e-4))
    if n_p < 0.0 and l < 0.0 and l * l > GRAZING_SQ * wp.dot(ray, ray):
        t = (n_p / l) * ray - p
    length_sq = wp.dot(t, t)
    sin_t = float(0.0)
    if length_sq > 0.0:
        sin_t = wp.clamp(t[2] / wp.sqrt(length_sq), -1.0, 1.0)
    if sin_t >= cos_bias:
        return 1.0
    return sin_t * cos_bias + wp.sqrt(wp.max(1.0 - sin_t * sin_t, 0.0)) * sin_bias


@wp.func
def small_divide(n: int, d: int) -> wp.vec2i:
    """``(n / d, n % d)`` for ``0 <= n < 2^30`` and ``d > 0``: a float reciprocal's estimate, then
    integer steps to the exact answer (one at most while ``n < 2^24``). Every thread of a tiled
    launch divides before its first load, and a 32-bit signed division by a runtime value is some
    25 instructions, which every thread would wait on before its first load (the images the same
    bit for bit)."""
    q = int(float(n) * (1.0 / float(d)))
    r = n - q * d
    while r < 0:
        q -= 1
        r += d
    while r >= d:
        q += 1
        r -= d
    return wp.vec2i(q, r)


@wp.func
def tiled_pixel(thread: int, width: int, height: int) -> wp.vec2i:
    """``(i, j)``, the pixel (of a ``width`` x ``height`` buffer) that ``thread`` of a tiled launch
    works on: each run of 32 threads (a warp) takes an 8 x 4 tile, tiles row-major; ``(-1, -1)``
    past the edge. One division by a runtime value (the tile's row, :func:`small_divide`): a
    thread that finds only background still pays for every division before its depth test."""
    tile = thread / 32
    k = thread - tile * 32
    row_col = small_divide(tile, (width + 7) / 8)
    i = row_col[1] * 8 + k % 8
    j = row_col[0] * 4 + k / 8
    if i >= width or j >= height:
        return wp.vec2i(-1, -1)
    return wp.vec2i(i, j)


@wp.struct
class LayerWalk:
    """Where a thread of the layered kernels sits and how its steps move (:func:`tiled_layer_walk`)."""

    t: int  # its layer texel (flat index into the (16, Hq, Wq) layers); -1: past a layer's edge
    layer: int  # l = 4 b + a
    a: int
    b: int
    i: int  # its full-resolution pixel (4 x + a, 4 y + b)
    j: int
    base: int  # the flat index of its layer's first texel
    start: wp.vec2  # its own position in layer coordinates (x + 0.5, y + 0.5)
    lo: wp.vec2  # the box of layer positions that are on the image and on the layer
    hi: wp.vec2


@wp.func
def tiled_layer_walk(thread: int, layer_w: int, layer_h: int) -> LayerWalk:
    """The thread of a layered launch: its layer texel (layer-major order, each layer's warps on
    8 x 4 tiles of :func:`tiled_pixel`) and its walk. The layer and the texel's column and row
    come from the tile decomposition itself (two divisions by runtime values, where recovering
    them from the flat index took two more).

    Steps move in layer coordinates: the nearest layer texel to full-resolution position q is
    floor(q / 4 + shift) with shift = 3/8 - a/4 (per axis), and a step is on the image and on the
    layer where q / 4 + shift lies in [lo, hi) (:func:`layer_box` fills these in)."""
    w = LayerWalk()
    layer_inner = small_divide(thread, ((layer_w + 7) / 8) * ((layer_h + 3) / 4) * 32)
    w.layer = layer_inner[0]
    p = tiled_pixel(layer_inner[1], layer_w, layer_h)
    if p[0] < 0:
        w.t = -1
        return w
    x = p[0]
    y = p[1]
    w.base = w.layer * layer_w * layer_h
    w.t = w.base + y * layer_w + x
    w.a = w.layer % 4
    w.b = w.layer / 4
    w.i = 4 * x + w.a
    w.j = 4 * y + w.b
    return w


@wp.func
def layer_box(w: LayerWalk, layer_w: int, layer_h: int, width: int, height: int) -> LayerWalk:
    """``w`` with its start and its box filled in (:func:`tiled_layer_walk`); called after the
    depth test, so that a background thread does none of this arithmetic."""
    shift = wp.vec2(0.375 - 0.25 * float(w.a), 0.375 - 0.25 * float(w.b))
    w.start = wp.vec2(0.25 * (float(w.i) + 0.5) + shift[0], 0.25 * (float(w.j) + 0.5) + shift[1])
    w.lo = wp.vec2(wp.max(0.0, shift[0]), wp.max(0.0, shift[1]))
    w.hi = wp.vec2(wp.min(float(layer_w), 0.25 * float(width) + shift[0]), wp.min(float(layer_h), 0.25 * float(height) + shift[1]))
    return w


@wp.struct
class LeanPixel:
    """What every step of a pixel's march shares (:func:`lean_pixel`)."""

    px: float  # its centre in pixels
    py: float
    ray_p: wp.vec3  # its view ray (z = -1)
    p: wp.vec3  # its point
    n: wp.vec3  # its normal, facing the camera
    n_p: float  # n . p
    l_p: float  # n . ray_p
    grad: wp.vec2  # the change of n . ray per pixel in x and y: (n_x / fx, -n_y / fy)
    near_sq: float  # squared lengths below this count as zero


@wp.func
def lean_pixel(i: int, j: int, z: float, normal: wp.vec3, intr: wp.vec4, inv_f: wp.vec2) -> LeanPixel:
    """The per-pixel set-up of both lean kernels for pixel (i, j) of depth ``z``."""
    q = LeanPixel()
    q.px = float(i) + 0.5
    q.py = float(j) + 0.5
    q.ray_p = wp.vec3((q.px - intr[2]) * inv_f[0], (intr[3] - q.py) * inv_f[1], -1.0)
    q.p = z * q.ray_p
    q.n = facing_normal(normal, q.p)
    q.n_p = wp.dot(q.n, q.p)
    q.l_p = wp.dot(q.n, q.ray_p)
    q.grad = wp.vec2(q.n[0] * inv_f[0], -q.n[1] * inv_f[1])
    q.near_sq = (REL_EPS * z) * (REL_EPS * z)
    return q


@wp.struct
class LeanSlice:
    """One direction of a pixel's march (:func:`lean_slice`)."""

    dx: float  # the direction in pixels (y down)
    dy: float
    d_ray: wp.vec2  # the view ray's change per pixel along it
    l_d: float  # the change of n . ray per pixel along it
    state: wp.vec3  # the march's start: (occlusion 0, sin_h, sin_h |sin_h|), sin_h from the biased tangent


@wp.func
def lean_slice(q: LeanPixel, theta: float, inv_f: wp.vec2, cos_bias: float, sin_bias: float) -> LeanSlice:
    """The per-direction set-up of both lean kernels for direction angle ``theta``."""
    d = LeanSlice()
    d.dx = wp.cos(theta)
    d.dy = wp.sin(theta)
    d.d_ray = wp.vec2(d.dx * inv_f[0], -d.dy * inv_f[1])
    d.l_d = q.grad[0] * d.dx + q.grad[1] * d.dy
    sin_h = lean_start(q.px, q.py, d.dx, d.dy, q.p, q.n, q.n_p, q.l_p, d.l_d, q.ray_p, d.d_ray, cos_bias, sin_bias)
    d.state = wp.vec3(0.0, sin_h, sin_h * wp.abs(sin_h))
    return d


_KERNELS: dict[tuple, wp.Kernel] = {}

# The two layouts of the lean body: "full" reads the packed (H, W) depth with per-pixel noise,
# "deinterleaved" the (16, Hq, Wq) layers of hbao_warp.ao.deinterleave with one noise draw a layer.
LAYOUTS = ("full", "deinterleaved")


def plan_registers(fast_math: bool, layout: str, shape) -> int | str:
    """The register cap of a lean kernel (``layout`` "full" or "deinterleaved") for an (H, W)
    image or buffer: the cap of the size band of :data:`SIZE_REGISTERS` that holds its pixel
    count, else "auto" (:data:`DEFAULTS`)."""
    if layout not in LAYOUTS:
        raise ValueError(f"layout must be one of {LAYOUTS}, got {layout!r}")
    pixels = int(shape[0]) * int(shape[1])
    for fewest, most, cap in SIZE_REGISTERS.get((bool(fast_math), layout), ()):
        if fewest <= pixels <= most:
            return cap
    return "auto"


def lean_kernel(layout: str, fast_math: bool = True, floor: bool = False,
                max_registers: int | None | str = "auto") -> wp.Kernel:
    """The lean "horizon" kernel of ``layout`` ("full" or "deinterleaved"), compiled with fast math
    or not, or (``floor``) its gather floor, cached; :func:`hbao_warp.ao.make_kernel` hands these out.

    One body makes all of them (:func:`_generate`): the layout switches the thread's pixel, its
    noise and its step loop, and ``floor`` switches the AO math off, so that a floor has its
    kernel's threads, loop bounds and loads, summed (the depth, the normal's components and every
    texel the kernel would sample) and written so that no load can be dropped.

    Both layouts are launched 1-D (:func:`launch_dim`) over flat views of their buffers, so that an
    address is one 32-bit multiply-add (2-D Warp indexing costs some twenty integer instructions a
    sample). The depth is read through an array built in the kernel from its address, whose element
    stride the compiler then knows. Each warp takes an 8 x 4 tile of pixels (or of one layer's
    texels): at a silhouette fewer warps are part covered than with 32 pixels of a row, and a
    warp's loads still touch four 32-byte sectors. No grid-stride loop (``grid_stride=False``: a
    thread per launch index, no 64-bit loop counter in the prologue, fewer registers).

    Arguments (:func:`lean_inputs` builds them): ``(depth, depth.ptr, layer_w, layer_h, normal,
    intr, inv_f, width, height, radius, inv_radius, max_radius_px, directions, steps, bias,
    attenuation, contrast, seed, jitter, out)``: ``depth`` the packed (H, W) depth or the (16, Hq,
    Wq) layers flattened (``layer_w``, ``layer_h`` their Wq and Hq; 0 for "full"), ``normal`` and
    ``out`` the (H, W) buffers flattened, ``inv_f = (1/fx, 1/fy)``, ``inv_radius = 1 / radius``,
    from the host (uniform: no reciprocal left in the loop).

    ``max_registers`` caps the registers per thread on CUDA (more resident warps, at the risk of
    spills); None leaves the choice to the compiler, "auto" takes the layout's cap from
    :data:`~hbao_warp.ao.tuning.DEFAULTS`. It does not change the image.
    """
    if layout not in LAYOUTS:
        raise ValueError(f"layout must be one of {LAYOUTS}, got {layout!r}")
    if max_registers == "auto":
        max_registers = DEFAULTS.get((bool(fast_math), layout))
    key = (layout, bool(fast_math), bool(floor), None if max_registers is None else int(max_registers))
    if key not in _KERNELS:
        _KERNELS[key] = _generate(*key)
    return _KERNELS[key]


def launch_dim(layout: str, width: int, height: int, layer_w: int = 0, layer_h: int = 0) -> int:
    """The 1-D launch of a lean kernel: 8 x 4 tiles of pixels, 32 threads a tile (:func:`tiled_pixel`),
    or, deinterleaved, each layer's tiles in turn (:func:`tiled_layer_walk`)."""
    if layout == "deinterleaved":
        return 16 * launch_dim("full", layer_w, layer_h)
    return int(((height + 3) // 4) * ((width + 7) // 8) * 32)


def lean_inputs(depth, normal, intr, params, radius: float, max_radius_px: float, steps: int | None = None) -> list:
    """The inputs of a lean kernel (:func:`lean_kernel`) for ``depth`` (the packed (H, W) depth or
    the (16, Hq, Wq) layers), the (H, W) ``normal``, intrinsics ``intr`` and ``params``; ``steps``
    overrides ``params.steps`` (the floors of other step counts). The caller keeps the arrays alive."""
    flat = depth.flatten()
    height, width = normal.shape
    layer_h, layer_w = (depth.shape[1], depth.shape[2]) if depth.ndim == 3 else (0, 0)
    fx, fy = float(intr[0]), float(intr[1])
    return [flat, wp.uint64(flat.ptr), int(layer_w), int(layer_h), normal.flatten(), wp.vec4(*[float(v) for v in intr]),
            wp.vec2(1.0 / fx, 1.0 / fy), int(width), int(height), float(radius), 1.0 / float(radius),
            float(max_radius_px), int(params.directions), int(params.steps if steps is None else steps),
            math.radians(params.angle_bias), ATTENUATION_CODE[params.attenuation], float(params.contrast),
            int(params.seed), int(params.jitter)]


def _generate(layout: str, fast_math: bool, floor: bool, max_registers: int | None) -> wp.Kernel:
    layered = layout == "deinterleaved"
    options = {"fast_math": fast_math, "enable_backward": False}
    extra = {} if max_registers is None else {"cuda_max_registers": max_registers}

    def horizon_lean(
        depth_flat: wp.array(dtype=float),
        depth_ptr: wp.uint64,
        layer_w: int,
        layer_h: int,
        normal: wp.array(dtype=wp.vec3),
        intr: wp.vec4,
        inv_f: wp.vec2,
        width: int,
        height: int,
        radius: float,
        inv_radius: float,
        max_radius_px: float,
        directions: int,
        steps: int,
        bias: float,
        attenuation: int,
        contrast: float,
        seed: int,
        jitter: int,
        out: wp.array(dtype=float),
    ):
        # t: the thread's texel in depth_flat; pixel: its (H, W) pixel, flat.
        t = int(0)
        i = int(0)
        j = int(0)
        pixel = int(0)
        walk = LayerWalk()
        if wp.static(layered):
            walk = tiled_layer_walk(wp.tid(), layer_w, layer_h)
            if walk.t < 0:
                return
            t = walk.t
            i = walk.i
            j = walk.j
            if i >= width or j >= height:
                return
            pixel = j * width + i
        else:
            pix = tiled_pixel(wp.tid(), width, height)
            if pix[0] < 0:
                return
            i = pix[0]
            j = pix[1]
            t = j * width + i
            pixel = t
        z = depth_flat[t]
        if not (z > 0.0 and wp.isfinite(z)):  # a G-buffer written after it was made may hold anything
            if wp.static(floor):
                out[pixel] = 0.0
            else:
                out[pixel] = 1.0
            return
        radius_px = projected_radius(radius, z, intr, max_radius_px)
        loads = float(0.0)  # the floor's sum
        if wp.static(floor):
            nrm = normal[pixel]
            loads = z + nrm[0] + nrm[1] + nrm[2]
        if radius_px < 1.0:
            if wp.static(floor):
                out[pixel] = loads
            else:
                out[pixel] = 1.0
            return
        if wp.static(layered):
            walk = layer_box(walk, layer_w, layer_h, width, height)
        q = lean_pixel(i, j, z, normal[pixel], intr, inv_f)
        step_px = radius_px / float(steps + 1)
        inv_step_px = float(steps + 1) / radius_px
        noise = wp.vec2(0.0)
        if wp.static(layered):
            noise = layer_noise(seed, walk.layer, directions, jitter)
        else:
            noise = slice_noise(seed, i, j, width, directions, jitter)
        first = noise[1]
        e_lo = wp.vec2(0.0)  # the box the steps stay in, relative to the pixel, for exit_offset
        e_hi = wp.vec2(0.0)
        texel_ray = wp.vec4(0.0)
        if wp.static(layered):
            # Layer texel (tx, ty) is pixel (4 tx + a, 4 ty + b): its centre ray is
            # ((4 tx + a + 0.5 - cx) / fx, (cy - 4 ty - b - 0.5) / fy, -1).
            texel_ray = wp.vec4(4.0 * inv_f[0], (float(walk.a) + 0.5 - intr[2]) * inv_f[0], -4.0 * inv_f[1],
                                (intr[3] - float(walk.b) - 0.5) * inv_f[1])
        else:
            e_lo = wp.vec2(-q.px, -q.py)
            e_hi = wp.vec2(float(width) - q.px, float(height) - q.py)
            # Texel (ti, tj)'s centre ray: ((ti + 0.5 - cx) / fx, (cy - tj - 0.5) / fy, -1).
            texel_ray = wp.vec4(inv_f[0], (0.5 - intr[2]) * inv_f[0], -inv_f[1], (intr[3] - 0.5) * inv_f[1])
        texel_l = texel_planes(q.n, texel_ray[0], texel_ray[1], texel_ray[2], texel_ray[3])
        radius_sq = radius * radius
        cos_bias = wp.cos(bias)
        sin_bias = wp.sin(bias)
        ray_max_sq = ray_bound_sq(intr, inv_f, width, height)
        lx0 = float(0.0)
        ly0 = float(0.0)
        o_first = float(0.0)
        o_max = float(0.0)
        step_ray = wp.vec4(0.0)
        falloff = float(0.0)
        last = int(0)
        if wp.static(layered):
            lx0 = walk.start[0]
            ly0 = walk.start[1]
            e_lo = walk.lo - walk.start  # the box's edges relative to the texel, for exit_offset
            e_hi = walk.hi - walk.start
            o_first = first * step_px
            # Past the last step by half a step: far more margin than the running sum's rounding.
            o_max = (first + float(steps) - 0.5) * step_px
            # The view ray at layer position (lx, ly) is (sx lx + ray_cx, sy ly + ray_cy, -1) (texel
            # centres lie at (tx + 0.5, ty + 0.5)), so a step's ray follows from the position its
            # texel is found from, and the offset is a running sum: the step reuses the position's
            # arithmetic rather than building its ray from the offset (the image moves by float32
            # rounding where a step's texel changes).
            ray_cx = q.ray_p[0] - texel_ray[0] * lx0
            ray_cy = q.ray_p[1] - texel_ray[2] * ly0
            # The same ray serves the texel centres, at layer positions (tx + 0.5, ty + 0.5), in the
            # rare steps that need them (lean_offset), so that the loop keeps two values fewer: fewer
            # reloads of spilled values a direction, a smaller stack, and at 4K a lower register cap
            # pays (SIZE_REGISTERS). The image moves by float32 rounding.
            step_ray = wp.vec4(texel_ray[0], ray_cx, texel_ray[2], ray_cy)
            falloff = inv_radius  # lean_step_ray's inv_radius in this form: 1 / R^2 for the quadratic falloff
            if attenuation == 2:
                falloff = inv_radius * inv_radius
            last = layer_w * layer_h * 16 - 1
        else:
            last = width * height - 1
        depth = wp.array(ptr=depth_ptr, shape=(last + 1,), dtype=float)

        total = float(0.0)
        for k in range(directions):
            d = lean_slice(q, noise[0] + float(k) * TWO_PI / float(directions), inv_f, cos_bias, sin_bias)
            state = d.state
            if wp.static(layered):
                # Texel centres lie up to 2 pixels from their steps on each axis (a little more at the edge).
                planar = slice_is_planar(q.n_p, q.l_p, d.l_d, radius_px, 2.5, q.grad, ray_max_sq)
                ldx = 0.25 * d.dx
                ldy = 0.25 * d.dy
                # The loop runs on the offset (one float test a step, no counter), to the last step
                # or where the slice leaves the box, whichever comes first.
                o = o_first
                o_end = wp.min(o_max, exit_offset(e_lo, e_hi, ldx, ldy))
                while o < o_end:
                    lx = lx0 + o * ldx
                    ly = ly0 + o * ldy
                    sx = shifted_floor(lx)
                    sy = shifted_floor(ly)
                    # Clamped as in the full layout.
                    texel = wp.max(wp.min(walk.base + shifted_floor_int(sy) * layer_w + shifted_floor_int(sx), last), 0)
                    zt = depth[texel]
                    if zt > 0.0 and texel != t:  # one predicate: a sample, not the own texel (one instruction less)
                        if wp.static(floor):
                            loads += zt
                        else:
                            ray_q = wp.vec3(step_ray[0] * lx + step_ray[1], step_ray[2] * ly + step_ray[3], -1.0)
                            state = lean_step_ray(zt, sx - FLOOR_SHIFT, sy - FLOOR_SHIFT, ray_q, q.l_p + o * d.l_d,
                                                  step_ray, texel_l, q.n_p, planar, q.p, radius_sq, falloff, q.near_sq,
                                                  attenuation, state, True)
                    o += step_px
            else:
                planar = slice_is_planar(q.n_p, q.l_p, d.l_d, radius_px, 1.0, q.grad, ray_max_sq)
                count = steps_before(exit_offset(e_lo, e_hi, d.dx, d.dy), inv_step_px, first, steps)
                s_f = float(0.0)  # the step index as a float: the same value as float(s), one add
                for _ in range(count):
                    o = (s_f + first) * step_px
                    s_f += 1.0
                    si = shifted_floor(q.px + o * d.dx)  # the texel's column and row, shifted (no F2I)
                    sj = shifted_floor(q.py + o * d.dy)
                    # Clamped into the buffer: a step within rounding of the image's edge can land
                    # one texel past it. Never negative, which the compiler then knows (no
                    # wrap-around of negative indices, a 32-bit offset).
                    texel = wp.max(wp.min(shifted_floor_int(sj) * width + shifted_floor_int(si), last), 0)
                    zt = depth[texel]  # unconditional: the loads do not wait on the tests
                    if texel == t:
                        zt = 0.0
                    if wp.static(floor):
                        loads += zt
                    else:
                        state = lean_step(zt, si - FLOOR_SHIFT, sj - FLOOR_SHIFT, o, q.ray_p, d.d_ray, q.l_p, d.l_d,
                                          texel_ray, texel_l, q.n_p, planar, q.p, radius_sq, inv_radius, q.near_sq,
                                          attenuation, state)
            total += state[0]

        if wp.static(floor):
            out[pixel] = loads
        else:
            occlusion = total / (float(directions) * (1.0 - sin_bias))
            out[pixel] = wp.clamp(1.0 - contrast * occlusion, 0.0, 1.0)

    # A distinct name per variant, so that each has a module of its own and its SASS can be found.
    name = f"horizon_lean_{layout}{'_fast' if fast_math else ''}{'_floor' if floor else ''}_{max_registers or 'free'}"
    horizon_lean.__name__ = horizon_lean.__qualname__ = name
    return wp.kernel(module_options=options, module="unique", grid_stride=False, **extra)(horizon_lean)
