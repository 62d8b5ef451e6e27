"""Estimators as values: each is a few documented ``@wp.func``\\ s behind one kernel factory
(:func:`hbao_warp.ao.kernels.make_kernel`), and a user's own goes through the same harness.

The protocol. The generated kernel reads a covered pixel into a :class:`~hbao_warp.ao.device.Pixel`
(its point, normal, projected radius, step and noise) and then, with ``c`` the frame's
:class:`~hbao_warp.ao.device.AOConstants`::

    acc = start(pixel, c)                                  # what the estimator keeps per pixel
    for k in range(c.directions):
        s = begin_slice(acc, pixel, c, k)                  # s.dir: the slice's unit screen direction
        if not active(s): continue                         # optional
        for step in range(c.steps):
            offset = (step + pixel.first) * pixel.step_px  # pixels along s.dir
            for side in range(sides):                      # 1: along s.dir; 2: also against it
                q = read(G-buffer at pixel + offset * (+-s.dir))
                (skip: no surface there, or |q - p| >= R, or q at p)
                s = sample(s, pixel, c, q, q - p, |q - p|, offset, side)
        acc = end_slice(acc, s, pixel, c)
    A = finish(acc, pixel, c)                              # clamped to [0, 1] by the kernel

``read`` is :func:`~hbao_warp.ao.device.surface_at` (``reads="surface"``: the height field on the
exact slice) or :func:`~hbao_warp.ao.device.texel_point` (``reads="texel"``: the texel's centre);
``reads="layers"`` reads every depth layer of the texel and calls ``layer_sample(s, pixel, c,
front, back, front - p, |front - p|, offset, side)`` for each (``back`` 0: solid to the far plane).
An estimator that marches its own rays (``march="custom"``, like the seed's "split") gives
``slice_march(acc, pixel, c, g, k) -> acc`` instead of ``begin_slice``/``sample``/``end_slice``.
``weighting`` says which reference it estimates (``"uniform"`` solid angle or ``"cosine"``), so the
harness scores it against the ray tracer with that weighting. An optional ``bent(acc, pixel, c) ->
vec3`` gives bent normals.

The hybrid estimator (``HBAOParams.fallback_rays``, :mod:`hbao_warp.ao.hybrid`) traces the slices
the march cannot decide in the scene's BVH: a traced slice skips ``end_slice``, its azimuth wedges
(``sides`` of them, each ``1 / (Nd sides)`` of the hemisphere) are replaced by their traced
visibility, and the rest is ``finish(acc, pixel, c)`` with ``c.directions`` the count of slices
that went through ``end_slice``, weighted by their share. So ``finish`` must give the visibility
of the slices accumulated, with ``c.directions`` their count (``ssao_so``'s sum does not, and is
refused); an estimator that marches its own rays cannot be traced slice by slice.

The built-ins:

``horizon`` (HBAO, Bavoil and Sainz 2008's later formulation), uniform.
    ``Nd`` slices through evenly spaced screen directions; each integrates ``W(r) (sin s - sin h)``
    on the piecewise-linear horizon, starting at the tangent elevation plus the angle bias, and
    the sum is renormalised by ``1 / (1 - sin bias)`` so an open plane stays at A = 1.
``split`` (the seed's 2008 formulation), uniform.
    ``Nd`` slices around the normal: a horizon component found by stepping along the tangent ray
    while deflecting it towards the normal, plus ``normal_rays`` ray-marched rays between the
    horizon and the normal (``sin beta`` stratified in ``[sin h, 1]``), each counting ``W(t)`` at
    its first point under the height field.
``gtao`` (Jimenez et al. 2016), cosine.
    ``Nd`` slices through the view vector ``V``, evenly spaced in angle around ``V`` over [0, pi)
    (evenly in screen angle would crowd them off the image centre, where ``V`` is oblique to the
    image plane), marched on both sides. In a slice with the projected normal ``n_p`` at the signed
    angle ``gamma`` from ``V`` and the horizons ``h0 <= 0 <= h1`` (clamped to the hemisphere) the
    visible cosine-weighted measure is ``|n_p| (arc(h0) + arc(h1))`` with ``arc(h) = (cos gamma +
    2 h sin gamma - cos(2 h - gamma)) / 4``; the result is the sum over slices divided by the same
    sum for open slices, so an open plane gives exactly 1. Falloff as in XeGTAO: a sample lowers
    the horizon cosine it offers towards the tangent's by ``W(r)``, with ``W`` the attenuation or
    XeGTAO's ramp over the last ``falloff_range * R``. Optional multi-bounce fit and bent normals.
    The steps are spaced like HBAO's, so the two are compared at equal sample positions.
``bitmask`` (Therrien et al. 2023), cosine or uniform sectors.
    GTAO's slices and samples, but each sample occludes only the angles between its front face
    ``S`` and its back face ``S + thickness * S/|S|``, so light passes behind every occluder further
    than ``thickness`` behind its front face. A slice's hemisphere is cut into ``sectors`` sectors
    of equal measure (cosine-weighted or solid angle), a sector is occluded when its centre lies in
    some sample's interval, and the slice's visibility is the fraction of free sectors. No falloff:
    scored against the reference with ``attenuation="none"``.
``bitmask_layers``, cosine or uniform sectors (Bavoil and Sainz's multi-layer idea on the bitmask).
    The bitmask's slices and sectors, but each step reads every depth layer of its texel with the
    back face the rasteriser found behind it: a sample occludes only the angles between its real
    front and back faces, so light passes behind a thin occluder and the surface beneath it is
    seen. Samples of one surface at consecutive steps (the same side, front depths within
    ``thickness``) are one occluder: the sectors between both samples' front and back faces are
    occluded, so a thin occluder leaves no gaps between its steps. ``HBAOParams.layers`` (2 or
    more) says how many layers the rasteriser peels; beyond the last one nothing is assumed.
``horizon_layers``, uniform (Bavoil and Sainz's multi-layer follow-up, on "horizon").
    "horizon"'s slices and integral, but each step reads every depth layer. A layer above the
    horizon raises it only where the slice's ray at the horizon meets the occluder (its back face,
    if it has one, is not above the horizon); where the ray passes beneath a thin occluder, the
    light under it is seen: the occluder adds ``W(r)`` times the sine band between its back and
    front faces (bands of one surface at consecutive steps, or overlapping ones, joined; counted
    above the final horizon only), and the layers below it may still raise the horizon. With one
    layer and solid surfaces it is "horizon".
``ssao_so`` (Shanmugam and Okan 2007), cosine.
    Every sample of an ``Nd`` x ``Ns`` polar kernel is the eye-space point of its texel, taken as a
    sphere whose cross-section is the world area of the kernel cell it stands for; a sphere of
    radius ``r`` at distance ``d`` occludes ``min(r^2 / d^2, 1) max(n . w, 0) W(d)``, summed without
    visibility between samples (the over-occlusion the seed criticises).
"""

from __future__ import annotations

import inspect
from dataclasses import dataclass, field

import warp as wp

from .. import params as _params
from .device import (
    HALF_PI,
    HIT_EPS,
    PI,
    REL_EPS,
    TWO_PI,
    AOConstants,
    GBufferView,
    Pixel,
    any_perpendicular,
    bent_cos_moment,
    bent_sin_moment,
    cos_arc,
    falloff,
    gtao_weight,
    multibounce,
    screen_direction,
    sector_bits,
    slice_angle,
    slice_measure,
    slice_tangent,
    surface_at,
    tangent_sine,
    view_basis,
)
from ..camera import project

wp.set_module_options({"enable_backward": False})

WEIGHTINGS = ("uniform", "cosine")
READS = ("surface", "texel", "layers")
MARCHES = ("screen", "custom")
_SCREEN_FUNCS = ("start", "begin_slice", "sample", "end_slice", "finish")


@dataclass(frozen=True, eq=False)
class Estimator:
    """An AO estimator for :func:`hbao_warp.ao.kernels.make_kernel` (the module docstring gives the
    protocol). ``name`` is how :class:`~hbao_warp.HBAOParams`, sweeps and descriptions select it
    once :func:`register_estimator` has seen it; ``weighting`` (``"uniform"`` or ``"cosine"``) the
    reference it is scored against; ``sides`` 1 or 2; ``reads`` ``"surface"`` or ``"texel"``;
    ``march`` ``"screen"`` or ``"custom"``; ``attenuation`` ``"params"`` (the reference uses
    ``HBAOParams.attenuation``) or ``"none"`` (the estimator has no falloff); ``doc`` one line for
    listings."""

    name: str
    weighting: str = None
    start: object = None
    finish: object = None
    begin_slice: object = None
    sample: object = None
    end_slice: object = None
    slice_march: object = None
    active: object = None
    bent: object = None
    layer_sample: object = None
    sides: int = 1
    reads: str = "surface"
    march: str = "screen"
    attenuation: str = "params"
    doc: str = ""
    options: tuple = field(default=())

    def __post_init__(self):
        where = f"estimator {self.name!r}"
        if not isinstance(self.name, str) or not self.name.isidentifier():
            raise ValueError(f"estimator name must be an identifier string, got {self.name!r}")
        if self.weighting is None:
            raise ValueError(f"{where} declares no weighting: say weighting='uniform' or 'cosine' (the reference "
                             "it is scored against)")
        if self.weighting not in WEIGHTINGS:
            raise ValueError(f"{where}: weighting must be 'uniform' or 'cosine' (the reference it is scored "
                             f"against), got {self.weighting!r}")
        if self.sides not in (1, 2):
            raise ValueError(f"{where}: sides must be 1 or 2, got {self.sides!r}")
        if self.reads not in READS:
            raise ValueError(f"{where}: reads must be one of {', '.join(map(repr, READS))}, got {self.reads!r}")
        if self.march not in MARCHES:
            raise ValueError(f"{where}: march must be one of {', '.join(map(repr, MARCHES))}, got {self.march!r}")
        if self.attenuation not in ("params", "none"):
            raise ValueError(f"{where}: attenuation must be 'params' or 'none', got {self.attenuation!r}")
        needed = ("start", "slice_march", "finish") if self.march == "custom" else _SCREEN_FUNCS
        if self.reads == "layers":
            needed = tuple(n for n in needed if n != "sample") + ("layer_sample",)
        for name in needed + tuple(n for n in ("active", "bent") if getattr(self, n) is not None):
            if not isinstance(getattr(self, name), wp.Function):
                got = getattr(self, name)
                what = "missing" if got is None else f"a {type(got).__name__}"
                raise ValueError(f"{where}: {name} must be a @wp.func, got {what}")

    def __repr__(self):
        return f"Estimator({self.name!r}, weighting={self.weighting!r})"

    @property
    def builtin(self) -> bool:
        return BUILTIN.get(self.name) is self


# ---------------------------------------------------------------------------------------------
# "horizon": slices around the view axis, the piecewise-linear horizon
# ---------------------------------------------------------------------------------------------
@wp.struct
class HorizonSlice:
    dir: wp.vec2
    sin_h: float
    occlusion: float


@wp.func
def horizon_start(pixel: Pixel, c: AOConstants) -> float:
    return float(0.0)


@wp.func
def horizon_begin(total: float, pixel: Pixel, c: AOConstants, k: int) -> HorizonSlice:
    """Slice k at screen angle ``angle + 2 pi k / Nd``; the horizon starts at the tangent
    elevation plus the bias."""
    theta = pixel.angle + float(k) * TWO_PI / float(c.directions)
    s = HorizonSlice()
    s.dir = wp.vec2(wp.cos(theta), wp.sin(theta))
    tangent = wp.asin(tangent_sine(pixel.px, pixel.py, s.dir[0], s.dir[1], pixel.p, pixel.n, c.intr))
    s.sin_h = wp.sin(wp.min(tangent + c.bias, HALF_PI))
    s.occlusion = float(0.0)
    return s


@wp.func
def horizon_sample(s: HorizonSlice, pixel: Pixel, c: AOConstants, q: wp.vec3, h: wp.vec3, r: float, offset: float,
                   side: int) -> HorizonSlice:
    """A sample above the horizon so far adds ``W(r) (sin s - sin h)`` and raises the horizon."""
    sin_s = h[2] / r
    if sin_s > s.sin_h:
        s.occlusion += falloff(r, c.radius, c.attenuation) * (sin_s - s.sin_h)
        s.sin_h = sin_s
    return s


@wp.func
def horizon_end(total: float, s: HorizonSlice, pixel: Pixel, c: AOConstants) -> float:
    return total + s.occlusion


@wp.func
def horizon_finish(total: float, pixel: Pixel, c: AOConstants) -> float:
    occlusion_total = total / (float(c.directions) * (1.0 - wp.sin(c.bias)))
    return 1.0 - c.contrast * occlusion_total


HORIZON = Estimator("horizon", "uniform", start=horizon_start, begin_slice=horizon_begin, sample=horizon_sample,
                    end_slice=horizon_end, finish=horizon_finish, options=("angle_bias", "contrast"),
                    doc="HBAO, slices around the view vector (Bavoil and Sainz)")


# ---------------------------------------------------------------------------------------------
# "split": slices around the normal, horizon component + normal component (the seed's)
# ---------------------------------------------------------------------------------------------
@wp.struct
class SplitPixel:
    total: float
    rng: wp.uint32
    step: float
    near_limit: float
    t1: wp.vec3
    t2: wp.vec3
    sin_bias: float
    cos_bias: float


@wp.func
def split_start(pixel: Pixel, c: AOConstants) -> SplitPixel:
    """The world step: the march is R, shortened where the projected radius is capped."""
    a = SplitPixel()
    a.total = float(0.0)
    a.rng = pixel.rng
    march = c.radius
    if c.max_radius_px > 0.0 and c.radius * c.intr[0] / pixel.z > c.max_radius_px:
        march = c.max_radius_px * pixel.z / c.intr[0]  # finite when the projected radius is inf
    a.step = march / float(c.steps + 1)
    a.near_limit = -REL_EPS * pixel.z  # ray points must stay in front of the camera to be projected
    a.t1 = any_perpendicular(pixel.n)
    a.t2 = wp.cross(pixel.n, a.t1)
    # Once a pixel, not once a slice: IEEE sine and cosine carry a slow range reduction whose
    # local-memory traffic would land in the direction loop.
    a.sin_bias = wp.sin(c.bias)
    a.cos_bias = wp.cos(c.bias)
    return a


@wp.func
def split_slice(a: SplitPixel, pixel: Pixel, c: AOConstants, g: GBufferView, k: int) -> SplitPixel:
    theta = pixel.angle + float(k) * TWO_PI / float(c.directions)
    t = wp.cos(theta) * a.t1 + wp.sin(theta) * a.t2
    p = pixel.p
    n = pixel.n
    z = pixel.z

    # Horizon component: step along the tangent ray, deflected towards n by the horizon found.
    sin_h = a.sin_bias
    cos_h = a.cos_bias
    occlusion = float(0.0)
    for s in range(c.steps):
        q = p + ((float(s) + pixel.first) * a.step) * (cos_h * t + sin_h * n)
        if q[2] >= a.near_limit:
            continue
        q_px = project(q, c.intr)
        sample = surface_at(g.depth, g.mask, q_px[0], q_px[1], pixel.i, pixel.j, p, n, c.intr)
        if sample[2] == 0.0:
            continue
        h = sample - p
        r = wp.length(h)
        if r >= c.radius or r <= REL_EPS * z:
            continue
        sin_s = wp.dot(h, n) / r
        if sin_s > sin_h:
            occlusion += falloff(r, c.radius, c.attenuation) * (sin_s - sin_h)
            sin_h = sin_s
            cos_h = wp.sqrt(wp.max(1.0 - sin_s * sin_s, 0.0))

    # Normal component: rays between the horizon and the normal, sin(beta) uniform in
    # [sin_h, 1] (stratified), marched until the first point under the height field.
    if c.normal_rays > 0:
        state = a.rng
        hits = float(0.0)
        for m in range(c.normal_rays):
            u = 0.5
            ray_first = float(1.0)
            if c.jitter != 0:
                u = wp.randf(state)
                ray_first = wp.randf(state)
            sin_b = sin_h + (float(m) + u) / float(c.normal_rays) * (1.0 - sin_h)
            cos_b = wp.sqrt(wp.max(1.0 - sin_b * sin_b, 0.0))
            d = cos_b * t + sin_b * n
            for s in range(c.steps):
                dist = (float(s) + ray_first) * a.step
                q = p + dist * d
                if q[2] >= a.near_limit:
                    break  # the ray left the frustum through the camera plane
                q_px = project(q, c.intr)
                sample = surface_at(g.depth, g.mask, q_px[0], q_px[1], pixel.i, pixel.j, p, n, c.intr)
                if sample[2] == 0.0:
                    continue
                # The sample lies on q's view ray, so comparing depths asks whether q is
                # under the height field.
                if -sample[2] < -q[2] * (1.0 - HIT_EPS):
                    hits += falloff(dist, c.radius, c.attenuation)
                    break
        occlusion += (1.0 - sin_h) * hits / float(c.normal_rays)
        a.rng = state
    a.total = a.total + occlusion
    return a


@wp.func
def split_finish(a: SplitPixel, pixel: Pixel, c: AOConstants) -> float:
    occlusion_total = a.total / (float(c.directions) * (1.0 - wp.sin(c.bias)))
    return 1.0 - c.contrast * occlusion_total


SPLIT = Estimator("split", "uniform", start=split_start, slice_march=split_slice, finish=split_finish, march="custom",
                  options=("angle_bias", "contrast", "normal_rays"),
                  doc="HBAO as in the 2008 talk: slices around the normal, horizon plus normal rays")


# ---------------------------------------------------------------------------------------------
# GTAO
# ---------------------------------------------------------------------------------------------
@wp.struct
class ViewSlices:
    """Per-pixel state of the slices around the view vector (GTAO, the bitmask)."""

    visible: float
    open_total: float
    bent: wp.vec3
    view: wp.vec3
    basis: wp.mat33


@wp.struct
class ViewSlice:
    """Slice k of the slices around the view vector: its tangent ``t``, screen direction ``dir``,
    the normal projected into it ``n_p`` and that normal's signed angle ``gamma`` from V."""

    t: wp.vec3
    dir: wp.vec2
    n_p: wp.vec3
    gamma: float


@wp.func
def view_slice(a: ViewSlices, pixel: Pixel, c: AOConstants, k: int) -> ViewSlice:
    """Slice k at angle ``(rotation + k) pi / Nd`` around V (GTAO's and the bitmask's)."""
    v = ViewSlice()
    v.t = slice_tangent(a.basis, (pixel.rotation + float(k)) * PI / float(c.directions))
    v.dir = screen_direction(pixel.p, v.t, c.intr)
    axis = wp.cross(a.view, v.t)
    v.n_p = pixel.n - wp.dot(pixel.n, axis) * axis
    v.gamma = wp.clamp(slice_angle(v.n_p, a.view, v.t), -HALF_PI, HALF_PI)
    return v


@wp.struct
class GTAOSlice:
    dir: wp.vec2
    t: wp.vec3
    view: wp.vec3
    n_len: float
    gamma: float
    low_pos: float
    low_neg: float
    best_pos: float
    best_neg: float


@wp.func
def view_slices_start(pixel: Pixel, c: AOConstants) -> ViewSlices:
    a = ViewSlices()
    a.visible = float(0.0)
    a.open_total = float(0.0)
    a.bent = wp.vec3(0.0)
    a.view = -wp.normalize(pixel.p)
    a.basis = view_basis(a.view)
    return a


@wp.func
def gtao_begin(a: ViewSlices, pixel: Pixel, c: AOConstants, k: int) -> GTAOSlice:
    """Slice k at angle ``(rotation + k) pi / Nd`` around V; the horizon cosines start at the
    tangent on each side: cos(gamma +- pi/2) = -+ sin(gamma)."""
    plane = view_slice(a, pixel, c, k)
    s = GTAOSlice()
    s.view = a.view
    s.t = plane.t
    s.dir = plane.dir
    s.n_len = wp.length(plane.n_p)
    s.gamma = plane.gamma
    s.low_pos = -wp.sin(s.gamma)
    s.low_neg = wp.sin(s.gamma)
    s.best_pos = s.low_pos
    s.best_neg = s.low_neg
    return s


@wp.func
def gtao_sample(s: GTAOSlice, pixel: Pixel, c: AOConstants, q: wp.vec3, h: wp.vec3, r: float, offset: float,
                side: int) -> GTAOSlice:
    w = gtao_weight(r, c.radius, c.attenuation, c.falloff_range)
    cos_s = wp.dot(h, s.view) / r
    if side == 0:
        s.best_pos = wp.max(s.best_pos, s.low_pos + w * (cos_s - s.low_pos))
    else:
        s.best_neg = wp.max(s.best_neg, s.low_neg + w * (cos_s - s.low_neg))
    return s


@wp.func
def gtao_end(a: ViewSlices, s: GTAOSlice, pixel: Pixel, c: AOConstants) -> ViewSlices:
    gamma = s.gamma
    h1 = wp.min(wp.acos(wp.clamp(s.best_pos, -1.0, 1.0)), gamma + HALF_PI)
    h0 = wp.max(-wp.acos(wp.clamp(s.best_neg, -1.0, 1.0)), gamma - HALF_PI)
    a.visible += s.n_len * (cos_arc(h0, gamma) + cos_arc(h1, gamma))
    a.open_total += s.n_len * (wp.cos(gamma) + gamma * wp.sin(gamma))
    if c.want_bent != 0:
        a.bent += s.n_len * (
            (bent_sin_moment(h0, gamma) + bent_sin_moment(h1, gamma)) * s.t
            + (bent_cos_moment(h0, gamma) + bent_cos_moment(h1, gamma)) * a.view
        )
    return a


@wp.func
def gtao_finish(a: ViewSlices, pixel: Pixel, c: AOConstants) -> float:
    v = float(1.0)
    if a.open_total > 0.0:
        v = wp.clamp(a.visible / a.open_total, 0.0, 1.0)
    if c.albedo >= 0.0:
        v = wp.clamp(multibounce(v, c.albedo), 0.0, 1.0)
    return v


@wp.func
def gtao_bent(a: ViewSlices, pixel: Pixel, c: AOConstants) -> wp.vec3:
    return a.bent


GTAO = Estimator("gtao", "cosine", start=view_slices_start, begin_slice=gtao_begin, sample=gtao_sample,
                 end_slice=gtao_end, finish=gtao_finish, bent=gtao_bent, sides=2,
                 options=("multibounce_albedo", "falloff_range"),
                 doc="GTAO, cosine-weighted slices around the view vector (Jimenez et al. 2016)")


# ---------------------------------------------------------------------------------------------
# Visibility bitmask
# ---------------------------------------------------------------------------------------------
@wp.struct
class BitmaskSlice:
    dir: wp.vec2
    t: wp.vec3
    view: wp.vec3
    gamma: float
    lo: float
    hi: float
    measure_lo: float
    span: float
    weight: float
    bits: wp.int64


@wp.func
def bitmask_begin(a: ViewSlices, pixel: Pixel, c: AOConstants, k: int) -> BitmaskSlice:
    plane = view_slice(a, pixel, c, k)
    n_p = plane.n_p
    s = BitmaskSlice()
    s.view = a.view
    s.t = plane.t
    s.dir = plane.dir
    s.gamma = plane.gamma
    s.lo = s.gamma - HALF_PI
    s.hi = s.gamma + HALF_PI
    s.measure_lo = slice_measure(s.lo, s.gamma, c.cosine)
    s.span = slice_measure(s.hi, s.gamma, c.cosine) - s.measure_lo
    # The slice's share of the hemisphere: |n_p| times its open measure (cosine), or 2 (uniform).
    s.weight = s.span
    if c.cosine != 0:
        s.weight = wp.length(n_p) * s.span
    s.bits = wp.int64(0)
    return s


@wp.func
def bitmask_active(s: BitmaskSlice) -> bool:
    return s.span > 0.0


@wp.func
def occlude_sectors(s: BitmaskSlice, c: AOConstants, a_front: float, a_back: float) -> BitmaskSlice:
    """Set the bits of the sectors whose centres lie between the slice angles of an occluder's
    front and back faces."""
    a0 = wp.clamp(wp.min(a_front, a_back), s.lo, s.hi)
    a1 = wp.clamp(wp.max(a_front, a_back), s.lo, s.hi)
    # Sector k is occluded when its centre (k + 0.5) / N lies in [f0, f1): round both ends.
    count = float(c.sectors)
    f0 = (slice_measure(a0, s.gamma, c.cosine) - s.measure_lo) / s.span
    f1 = (slice_measure(a1, s.gamma, c.cosine) - s.measure_lo) / s.span
    first_bit = wp.clamp(int(wp.floor(f0 * count + 0.5)), 0, c.sectors)
    last_bit = wp.clamp(int(wp.floor(f1 * count + 0.5)), 0, c.sectors)
    if last_bit > first_bit:
        s.bits = s.bits | sector_bits(first_bit, last_bit)
    return s


@wp.func
def bitmask_sample(s: BitmaskSlice, pixel: Pixel, c: AOConstants, q: wp.vec3, h: wp.vec3, r: float, offset: float,
                   side: int) -> BitmaskSlice:
    """The sample occludes the sectors between its front face and a back face ``thickness`` behind."""
    back = q + c.thickness * wp.normalize(q) - pixel.p
    return occlude_sectors(s, c, slice_angle(h, s.view, s.t), slice_angle(back, s.view, s.t))


@wp.func
def bitmask_end(a: ViewSlices, s: BitmaskSlice, pixel: Pixel, c: AOConstants) -> ViewSlices:
    a.visible += s.weight * (1.0 - float(wp.bit_count(s.bits)) / float(c.sectors))
    a.open_total += s.weight
    return a


@wp.func
def bitmask_finish(a: ViewSlices, pixel: Pixel, c: AOConstants) -> float:
    v = float(1.0)
    if a.open_total > 0.0:
        v = wp.clamp(a.visible / a.open_total, 0.0, 1.0)
    return v


BITMASK = Estimator("bitmask", "cosine", start=view_slices_start, begin_slice=bitmask_begin, sample=bitmask_sample,
                    end_slice=bitmask_end, finish=bitmask_finish, active=bitmask_active, sides=2, attenuation="none",
                    options=("thickness", "sectors", "sector_weighting"),
                    doc="visibility bitmask with a constant thickness (Therrien et al. 2023)")


# ---------------------------------------------------------------------------------------------
# Over the depth layers: the bitmask and the horizon with real back faces
# ---------------------------------------------------------------------------------------------
# Samples per step and side whose angles a layered bitmask keeps to join with the next step's.
JOINED_LAYERS = wp.constant(4)


@wp.struct
class LayeredBitmaskSlice:
    """A bitmask slice that remembers, per side, the layers read at the previous step and at the
    current one (rows 2 side and 2 side + 1 of the matrices; a row's columns are its samples, front
    to back): each one's front depth and the slice angles of its front and back faces."""

    dir: wp.vec2
    mask: BitmaskSlice
    depth: wp.mat44
    front: wp.mat44
    back: wp.mat44
    count: wp.vec4
    offset: wp.vec4


@wp.func
def layered_bitmask_begin(a: ViewSlices, pixel: Pixel, c: AOConstants, k: int) -> LayeredBitmaskSlice:
    s = LayeredBitmaskSlice()
    s.mask = bitmask_begin(a, pixel, c, k)
    s.dir = s.mask.dir
    s.depth = wp.mat44(0.0)
    s.front = wp.mat44(0.0)
    s.back = wp.mat44(0.0)
    s.count = wp.vec4(0.0)
    s.offset = wp.vec4(-1.0)
    return s


@wp.func
def layered_bitmask_active(s: LayeredBitmaskSlice) -> bool:
    return s.mask.span > 0.0


@wp.func
def bitmask_layer_sample(s: LayeredBitmaskSlice, pixel: Pixel, c: AOConstants, front: wp.vec3, back: wp.vec3,
                         h: wp.vec3, r: float, offset: float, side: int) -> LayeredBitmaskSlice:
    """A depth layer occludes the sectors between its front and back faces as the rasteriser
    found them (one with no back face is solid to the far plane, seen from P towards its own view
    ray's direction). Where the previous step on this side read a layer whose front depth is
    within ``thickness`` of this one's, the two are one surface: the sectors between both samples'
    front and back faces are occluded, so that a thin occluder leaves no gaps between its steps."""
    prev = 2 * side
    cur = prev + 1
    depth = s.depth
    fronts = s.front
    backs = s.back
    count = s.count
    offsets = s.offset
    if offsets[cur] != offset:  # the first layer of a new step on this side
        for k in range(JOINED_LAYERS):
            depth[prev, k] = depth[cur, k]
            fronts[prev, k] = fronts[cur, k]
            backs[prev, k] = backs[cur, k]
        count[prev] = count[cur]
        offsets[prev] = offsets[cur]
        count[cur] = 0.0
        offsets[cur] = offset
    far = wp.normalize(front)
    if back[2] != 0.0:
        far = back - pixel.p
    a_front = slice_angle(h, s.mask.view, s.mask.t)
    a_back = slice_angle(far, s.mask.view, s.mask.t)
    lo = wp.min(a_front, a_back)
    hi = wp.max(a_front, a_back)
    z = -front[2]
    if offsets[prev] >= 0.0 and offset - offsets[prev] < 1.5 * pixel.step_px:
        best = int(-1)
        best_dz = c.thickness
        for k in range(int(count[prev])):
            dz = wp.abs(z - depth[prev, k])
            if dz <= best_dz:
                best = k
                best_dz = dz
        if best >= 0:
            lo = wp.min(lo, wp.min(fronts[prev, best], backs[prev, best]))
            hi = wp.max(hi, wp.max(fronts[prev, best], backs[prev, best]))
    n = int(count[cur])
    if n < JOINED_LAYERS:
        depth[cur, n] = z
        fronts[cur, n] = a_front
        backs[cur, n] = a_back
        count[cur] = float(n + 1)
    s.depth = depth
    s.front = fronts
    s.back = backs
    s.count = count
    s.offset = offsets
    s.mask = occlude_sectors(s.mask, c, lo, hi)
    return s


@wp.func
def layered_bitmask_end(a: ViewSlices, s: LayeredBitmaskSlice, pixel: Pixel, c: AOConstants) -> ViewSlices:
    return bitmask_end(a, s.mask, pixel, c)


@wp.struct
class LayeredHorizonSlice:
    """A horizon slice over the depth layers: the horizon ``sin_h`` and its occlusion as in
    "horizon", and the band ``[band_lo, band_hi]`` (sines of elevation) of the thin occluder the
    horizon passes beneath, with its weight and its last sample's front depth and step offset
    (``band_offset`` < 0: none yet); ``bands`` the occlusion of the bands closed before it."""

    dir: wp.vec2
    sin_h: float
    occlusion: float
    band_lo: float
    band_hi: float
    band_weight: float
    band_depth: float
    band_offset: float
    bands: float


@wp.func
def horizon_layers_begin(total: float, pixel: Pixel, c: AOConstants, k: int) -> LayeredHorizonSlice:
    plain = horizon_begin(total, pixel, c, k)
    s = LayeredHorizonSlice()
    s.dir = plain.dir
    s.sin_h = plain.sin_h
    s.occlusion = float(0.0)
    s.band_lo = float(0.0)
    s.band_hi = float(0.0)
    s.band_weight = float(0.0)
    s.band_depth = float(0.0)
    s.band_offset = float(-1.0)
    s.bands = float(0.0)
    return s


@wp.func
def band_above(s: LayeredHorizonSlice) -> float:
    """The band's weighted measure above the horizon (the part below it the horizon counts)."""
    if s.band_offset < 0.0:
        return 0.0
    return s.band_weight * wp.max(s.band_hi - wp.max(s.band_lo, s.sin_h), 0.0)


@wp.func
def horizon_layer_sample(s: LayeredHorizonSlice, pixel: Pixel, c: AOConstants, front: wp.vec3, back: wp.vec3,
                         h: wp.vec3, r: float, offset: float, side: int) -> LayeredHorizonSlice:
    """A layer above the horizon raises it where the slice's ray at the horizon meets the
    occluder: where its back face (none: solid to the far plane) is not above the horizon. Where
    the ray passes beneath the back face, the light under the occluder is seen: the layer only
    occludes the elevations between its back and front faces (the band), and the layers below it
    may still raise the horizon. Samples of one thin surface at consecutive steps (front depths
    within ``thickness``) join into one band, as do overlapping ones."""
    sin_f = h[2] / r
    if sin_f <= s.sin_h:
        return s
    w = falloff(r, c.radius, c.attenuation)
    sin_b = float(-1.0)
    if back[2] != 0.0:
        hb = back - pixel.p
        length = wp.length(hb)
        if length > 0.0:
            sin_b = hb[2] / length
    if sin_b <= s.sin_h:
        s.occlusion += w * (sin_f - s.sin_h)
        s.sin_h = sin_f
        return s
    z = -front[2]
    joined = False
    if s.band_offset >= 0.0:
        step = offset - s.band_offset
        consecutive = step > 0.0 and step < 1.5 * pixel.step_px and wp.abs(z - s.band_depth) <= c.thickness
        overlapping = sin_b <= s.band_hi and sin_f >= s.band_lo
        joined = consecutive or overlapping
    if joined:
        s.band_lo = wp.min(s.band_lo, sin_b)
        s.band_hi = wp.max(s.band_hi, sin_f)
        s.band_weight = wp.max(s.band_weight, w)
    else:
        s.bands += band_above(s)
        s.band_lo = sin_b
        s.band_hi = sin_f
        s.band_weight = w
    s.band_depth = z
    s.band_offset = offset
    return s


@wp.func
def horizon_layers_end(total: float, s: LayeredHorizonSlice, pixel: Pixel, c: AOConstants) -> float:
    return total + s.occlusion + s.bands + band_above(s)


# ---------------------------------------------------------------------------------------------
# Shanmugam & Okan 2007
# ---------------------------------------------------------------------------------------------
@wp.struct
class Spheres:
    occlusion: float  # one running sum over every sample
    pixel_area: float  # world area of one pixel at depth 1


@wp.struct
class SpheresSlice:
    dir: wp.vec2
    occlusion: float
    pixel_area: float


@wp.func
def spheres_start(pixel: Pixel, c: AOConstants) -> Spheres:
    a = Spheres()
    a.occlusion = float(0.0)
    a.pixel_area = 1.0 / (c.intr[0] * c.intr[1])
    return a


@wp.func
def spheres_begin(a: Spheres, pixel: Pixel, c: AOConstants, k: int) -> SpheresSlice:
    theta = pixel.angle + float(k) * TWO_PI / float(c.directions)
    s = SpheresSlice()
    s.dir = wp.vec2(wp.cos(theta), wp.sin(theta))
    s.occlusion = a.occlusion
    s.pixel_area = a.pixel_area
    return s


@wp.func
def spheres_sample(s: SpheresSlice, pixel: Pixel, c: AOConstants, q: wp.vec3, h: wp.vec3, r: float, offset: float,
                   side: int) -> SpheresSlice:
    """The texel's sphere, of the world area of its kernel cell, occludes its form factor."""
    cos_n = wp.dot(pixel.n, h) / r
    if cos_n > 0.0:
        zt = -q[2]
        cell_px = offset * pixel.step_px * TWO_PI / float(c.directions)
        r2 = cell_px * s.pixel_area * zt * zt / PI
        s.occlusion += wp.min(r2 / (r * r), 1.0) * cos_n * falloff(r, c.radius, c.attenuation)
    return s


@wp.func
def spheres_end(a: Spheres, s: SpheresSlice, pixel: Pixel, c: AOConstants) -> Spheres:
    a.occlusion = s.occlusion
    return a


@wp.func
def spheres_finish(a: Spheres, pixel: Pixel, c: AOConstants) -> float:
    return wp.clamp(1.0 - a.occlusion, 0.0, 1.0)


SSAO_SO = Estimator("ssao_so", "cosine", start=spheres_start, begin_slice=spheres_begin, sample=spheres_sample,
                    end_slice=spheres_end, finish=spheres_finish, reads="texel",
                    doc="eye-space micro-spheres without visibility (Shanmugam and Okan 2007)")


BITMASK_LAYERS = Estimator("bitmask_layers", "cosine", start=view_slices_start, begin_slice=layered_bitmask_begin,
                           layer_sample=bitmask_layer_sample, end_slice=layered_bitmask_end, finish=bitmask_finish,
                           active=layered_bitmask_active, sides=2, reads="layers", attenuation="none",
                           options=("layers", "thickness", "sectors", "sector_weighting"),
                           doc="visibility bitmask over the rasteriser's depth layers and their back faces")

HORIZON_LAYERS = Estimator("horizon_layers", "uniform", start=horizon_start, begin_slice=horizon_layers_begin,
                           layer_sample=horizon_layer_sample, end_slice=horizon_layers_end, finish=horizon_finish,
                           reads="layers", options=("layers", "thickness", "angle_bias", "contrast"),
                           doc="HBAO's horizon over the depth layers: light under thin occluders (Bavoil and Sainz)")


BUILTIN = {e.name: e for e in (HORIZON, SPLIT, GTAO, BITMASK, SSAO_SO, BITMASK_LAYERS, HORIZON_LAYERS)}
_REGISTRY: dict[str, Estimator] = dict(BUILTIN)


def register_estimator(estimator: Estimator) -> Estimator:
    """Make ``estimator`` selectable by name (``HBAOParams(estimator=name)``, sweeps, descriptions)
    and return it. Registering a new value under a user name replaces the old one; a built-in name
    or HBAO's ``"hbao"`` cannot be taken."""
    if not isinstance(estimator, Estimator):
        raise ValueError(f"register_estimator takes an Estimator, got {type(estimator).__name__}")
    if estimator.name in BUILTIN or estimator.name == "hbao":
        if BUILTIN.get(estimator.name) is not estimator:
            raise ValueError(f"estimator name {estimator.name!r} is a built-in's; choose another")
        return estimator
    _REGISTRY[estimator.name] = estimator
    _params.register_estimator_name(estimator.name, estimator.weighting, estimator.attenuation)
    return estimator


def estimator_named(name: str) -> Estimator:
    """The registered estimator called ``name`` (``"hbao"`` is not one: it means horizon or split)."""
    try:
        return _REGISTRY[name]
    except KeyError:
        allowed = ", ".join(map(repr, _REGISTRY))
        raise ValueError(f"estimator must be one of {allowed}; got {name!r}") from None


def estimator_of(params) -> Estimator:
    """The estimator ``params`` selects: HBAO's formulation for ``"hbao"``, else by name."""
    if params.estimator == "hbao":
        return BUILTIN[params.formulation]
    return estimator_named(params.estimator)


def registered_estimators() -> dict[str, Estimator]:
    """Every registered estimator by name, built-ins first."""
    return dict(_REGISTRY)
