"""The one kernel factory of the exact AO family: :func:`make_kernel` turns an
:class:`~hbao_warp.ao.estimators.Estimator` into a Warp kernel, with the estimator's functions
inlined through ``wp.static`` (the protocol is in :mod:`hbao_warp.ao.estimators`).

``floor=True`` generates the same body with the estimator's per-sample math switched off: it reads
the texels the kernel reads (the centre's mask, depth and normal, and per step the mask, and the
depth where covered, of texel ``floor(q)``), at the same positions from the same slice directions
and noise, and writes their sum so that no load can be dropped. It is the memory floor that kernel
is measured against.

``hybrid=True`` switches on the hybrid estimator (:mod:`hbao_warp.ao.hybrid`): flagged slices
are traced in the scene's BVH instead of marched, and merged as that module says. Without it
none of that code is compiled in.

Each kernel is generated once per (estimator, floor, hybrid) and cached; it lives in a module of its own
(``module="unique"``), so a user's estimator defined after a launch recompiles only itself.
"""

from __future__ import annotations

import math

import numpy as np
import warp as wp

from ..params import ATTENUATION_CODE

from ..camera import unproject
from ..reference import ray_start
from .device import (REL_EPS, TWO_PI, AOConstants, GBufferView, covered_depth, eye_position, facing_normal, pixel_at,
                     smaller_difference, step_texel, surface_at, texel_load, texel_point)
from .estimators import Estimator
from .hybrid import tangent_azimuth, trace_slice, turn_sense, undecided_layers, undecided_step
from .lean import LAYOUTS, lean_kernel
from .tuning import GENERATED_REGISTERS

_CACHE: dict[tuple, wp.Kernel] = {}


def make_kernel(estimator: Estimator, floor: bool = False, layout: str = "full", fast_math: bool = False,
                max_registers: int | None | str = "auto", hybrid: bool = False, shape=None) -> wp.Kernel:
    """The AO kernel of ``estimator`` in ``layout`` ("full" or "deinterleaved") and precision
    (``fast_math``), or (``floor``) its gather floor.

    The exact full-layout kernel is generated from the estimator's functions:
    ``(g: GBufferView, c: AOConstants, out: (H, W) float, bent_out: (H, W) vec3)`` launched over
    ``(H, W)`` (:func:`launch_ao`): ambient visibility in [0, 1] (1 on background and where
    ``R_px < 1``; the value before the clamp where ``c.clamp_output`` is 0), and the bent normal
    where the estimator gives one and ``c.want_bent`` is 1 (otherwise ``bent_out`` is not touched
    and may be 1 x 1). The fast-math and deinterleaved forms are the lean body of
    :mod:`hbao_warp.ao.lean`, which "horizon" has (:func:`~hbao_warp.ao.lean.lean_kernel`: its
    arguments and launch). ``max_registers`` caps the registers a thread (None: the compiler's
    choice; "auto": :data:`~hbao_warp.ao.tuning.GENERATED_REGISTERS` for a built-in at the (H, W)
    ``shape`` it will be launched over (None: the caps that hold at every size), the lean
    kernels' own table for those; it never changes the image). Half resolution is a step of the
    plan (:mod:`hbao_warp.ao.plan`) around the full layout, not a kernel of its own. ``hybrid``
    (full layout only): flagged slices are traced in ``g.mesh`` and ``g.flagged`` (H, W) receives
    each pixel's count of them (:mod:`hbao_warp.ao.hybrid`)."""
    if not isinstance(estimator, Estimator):
        raise ValueError(f"make_kernel takes an Estimator, got {type(estimator).__name__}")
    if layout not in LAYOUTS:
        raise ValueError(f"layout must be one of {LAYOUTS}, got {layout!r}")
    if layout != "full" or fast_math:
        if not (estimator.builtin and estimator.name == "horizon"):
            raise ValueError(f"estimator {estimator.name!r} has no fast-math or deinterleaved form (only 'horizon' "
                             f"has): use layout='full', fast_math=False")
        return lean_kernel(layout, fast_math, floor, max_registers)
    if max_registers == "auto":
        # The caps were measured on the screen-space kernels; the hybrid's BVH traversal is another load.
        tuned = estimator.builtin and not floor and not hybrid
        max_registers = generated_registers(estimator.name, shape) if tuned else None
    key = (id(estimator), estimator.name, bool(floor), bool(hybrid), max_registers)
    kernel = _CACHE.get(key)
    if kernel is None:
        if floor and estimator.march != "screen":
            raise ValueError(f"estimator {estimator.name!r} marches its own rays: it has no generated gather floor")
        if hybrid and (floor or estimator.march != "screen"):
            raise ValueError(f"fallback_rays needs an estimator that marches screen slices, without a gather floor "
                             f"(got {estimator.name!r}, floor={bool(floor)})")
        kernel = _generate(estimator, bool(floor), bool(hybrid), max_registers)
        _CACHE[key] = kernel
    return kernel


def generated_registers(name: str, shape=None) -> int | None:
    """The register cap :data:`~hbao_warp.ao.tuning.GENERATED_REGISTERS` gives the built-in
    ``name``'s generated kernel for an (H, W) ``shape`` (None: only a cap that holds at every size)."""
    rule = GENERATED_REGISTERS.get(name)
    if rule is None or isinstance(rule, int):
        return rule
    if shape is None:
        return None
    pixels = int(shape[0]) * int(shape[1])
    return next((cap for fewest, most, cap in rule if fewest <= pixels <= most), None)


def _generate(est: Estimator, floor: bool, hybrid: bool = False, max_registers: int | None = None) -> wp.Kernel:
    custom = est.march == "custom"
    two_sided = est.sides == 2
    reads_texel = est.reads == "texel"
    layered = est.reads == "layers"
    has_active = est.active is not None
    has_bent = est.bent is not None and not floor
    # wp.static needs a callable for every name even on branches that are compiled out.
    start = est.start
    begin_slice = est.begin_slice or est.start
    sample = est.sample or est.start
    end_slice = est.end_slice or est.start
    slice_march = est.slice_march or est.start
    active = est.active or est.start
    finish = est.finish
    bent = est.bent or est.start
    layer_sample = est.layer_sample or est.start

    def ao_kernel(g: GBufferView, c: AOConstants, out: wp.array2d(dtype=float), bent_out: wp.array2d(dtype=wp.vec3)):
        j, i = wp.tid()  # the output pixel; (gi, gj) in the G-buffer arrays, past the guard band
        if wp.static(hybrid):
            g.flagged[j, i] = 0
        if wp.static(floor):
            out[j, i] = 0.0
        else:
            out[j, i] = 1.0
        if wp.static(has_bent):
            if c.want_bent != 0:
                bent_out[j, i] = wp.vec3(0.0)
        gi = i + c.margin
        gj = j + c.margin
        z = covered_depth(g.depth, g.mask, gi, gj)
        if z == 0.0:
            return
        pixel = wp.static(pixel_at)(g, c, gi, gj, z)
        if wp.static(has_bent):
            if c.want_bent != 0:
                bent_out[j, i] = pixel.n
        loads = float(0.0)
        if wp.static(floor):
            loads = z + pixel.n[0] + pixel.n[1] + pixel.n[2]
        if pixel.radius_px >= 1.0:
            acc = wp.static(start)(pixel, c)
            if wp.static(hybrid):
                # The wedges of the slices (see hbao_warp.ao.hybrid): their width, the azimuth of
                # slice 0 and the sense slice 1 turns in; what the traced ones saw, and their count.
                wedge = TWO_PI / float(c.directions * wp.static(est.sides))
                frame = ray_start(g.depth, g.normal, c.intr, gi, gj, c.radius, c.eps_rel, c.eps_abs).frame
                phi_0 = float(0.0)
                sense = float(1.0)
                traced = float(0.0)
                flagged = int(0)
                rng = wp.rand_init(c.fallback_seed, j * c.noise_width + i)
            for k in range(c.directions):
                if wp.static(custom):
                    acc = wp.static(slice_march)(acc, pixel, c, g, k)
                else:
                    s = wp.static(begin_slice)(acc, pixel, c, k)
                    if wp.static(hybrid):
                        phi_k = tangent_azimuth(pixel.px, pixel.py, s.dir[0], s.dir[1], pixel.p, pixel.n, frame, c.intr)
                        if k == 0:
                            phi_0 = phi_k
                        if k == 1:
                            sense = turn_sense(phi_0, phi_k)
                        if c.fallback_mode == 1:
                            w = trace_slice(g, c, gi, gj, k, wp.static(est.sides), phi_0, sense, wedge, rng)
                            rng = w.rng
                            traced += w.visible
                            flagged += 1
                            continue
                    if wp.static(has_active):
                        if not wp.static(active)(s):
                            continue
                    dx = s.dir[0]
                    dy = s.dir[1]
                    if wp.static(hybrid):
                        undecided = int(0)
                        previous_0 = z  # the last sample's depth on each side, the pixel's first
                        previous_1 = z
                    for step in range(c.steps):
                        offset = (float(step) + pixel.first) * pixel.step_px
                        for side in range(wp.static(est.sides)):
                            qx = pixel.px + offset * dx
                            qy = pixel.py + offset * dy
                            if wp.static(two_sided):
                                sign = 1.0 - 2.0 * float(side)
                                qx = pixel.px + sign * offset * dx
                                qy = pixel.py + sign * offset * dy
                            if wp.static(hybrid):
                                if c.fallback_mode == 0:
                                    if wp.static(layered):
                                        if undecided_layers(g, c, qx, qy) != 0:
                                            undecided = 1
                                    else:
                                        previous = previous_0
                                        if side == 1:
                                            previous = previous_1
                                        u = undecided_step(g.depth, g.mask, qx, qy, gi, gj, previous, c.thickness)
                                        if u[0] != 0.0:
                                            undecided = 1
                                        if side == 0:
                                            previous_0 = u[1]
                                        else:
                                            previous_1 = u[1]
                            if wp.static(floor):
                                loads += texel_load(g.depth, g.mask, qx, qy, gi, gj)
                            elif wp.static(layered):
                                # Every layer of the texel: its front face (layer 0 read on the
                                # exact slice, as the one-layer estimators read it) and its back.
                                landed = step_texel(g.depth, g.mask, qx, qy, gi, gj)
                                if landed[2] > 0.0:
                                    ti = int(landed[0])
                                    tj = int(landed[1])
                                    for layer in range(c.layer_count):
                                        zf = g.front[layer, tj, ti]
                                        if not (zf > 0.0 and wp.isfinite(zf)):
                                            break
                                        front = unproject(float(ti) + 0.5, float(tj) + 0.5, zf, c.intr)
                                        if layer == 0:
                                            front = surface_at(g.depth, g.mask, qx, qy, gi, gj, pixel.p, pixel.n, c.intr)
                                            if front[2] == 0.0:
                                                break
                                        zb = g.back[layer, tj, ti]
                                        back = wp.vec3(0.0)
                                        if zb > 0.0 and wp.isfinite(zb):
                                            back = unproject(float(ti) + 0.5, float(tj) + 0.5, zb, c.intr)
                                        h = front - pixel.p
                                        r = wp.length(h)
                                        if r < c.radius and r > REL_EPS * z:
                                            s = wp.static(layer_sample)(s, pixel, c, front, back, h, r, offset, side)
                                        if back[2] == 0.0:
                                            break  # solid to the far plane: nothing behind it is seen
                            else:
                                q = wp.vec3(0.0)
                                if wp.static(reads_texel):
                                    q = texel_point(g.depth, g.mask, qx, qy, gi, gj, c.intr)
                                else:
                                    q = surface_at(g.depth, g.mask, qx, qy, gi, gj, pixel.p, pixel.n, c.intr)
                                if q[2] == 0.0:
                                    continue  # outside, background or own texel: neither occludes nor stops
                                h = q - pixel.p
                                r = wp.length(h)
                                if r >= c.radius or r <= REL_EPS * z:
                                    continue
                                s = wp.static(sample)(s, pixel, c, q, h, r, offset, side)
                    if wp.static(hybrid):
                        if undecided != 0:
                            w = trace_slice(g, c, gi, gj, k, wp.static(est.sides), phi_0, sense, wedge, rng)
                            rng = w.rng
                            traced += w.visible
                            flagged += 1
                        else:
                            acc = wp.static(end_slice)(acc, s, pixel, c)
                    elif not wp.static(floor):
                        acc = wp.static(end_slice)(acc, s, pixel, c)
            if wp.static(floor):
                out[j, i] = loads
            else:
                visibility = wp.static(finish)(acc, pixel, c)
                if wp.static(hybrid):
                    g.flagged[j, i] = flagged
                    if flagged > 0:
                        # The traced wedges' share and the other slices' own visibility.
                        visibility = traced / float(c.directions * wp.static(est.sides))
                        if flagged < c.directions:
                            kept = c
                            kept.directions = c.directions - flagged
                            share = float(kept.directions) / float(c.directions)
                            visibility += share * wp.static(finish)(acc, pixel, kept)
                # A non-finite value is kept (a clamp would turn NaN into 0): the harness refuses it.
                if c.clamp_output != 0 and wp.isfinite(visibility):
                    visibility = wp.clamp(visibility, 0.0, 1.0)
                out[j, i] = visibility
                if wp.static(has_bent):
                    if c.want_bent != 0:
                        b = wp.static(bent)(acc, pixel, c)
                        length = wp.length(b)
                        if length > 0.0 and wp.isfinite(length):
                            bent_out[j, i] = b / length
        elif wp.static(floor):
            out[j, i] = loads

    # A distinct name per generated kernel: a user's estimator redefined under the same name (a
    # notebook cell run again) gets a kernel and a module of its own.
    ao_kernel.__name__ = f"ao_{est.name}{'_floor' if floor else ''}{'_hybrid' if hybrid else ''}_{len(_CACHE)}"
    ao_kernel.__qualname__ = ao_kernel.__name__
    extra = {} if max_registers is None else {"cuda_max_registers": int(max_registers)}
    return wp.kernel(enable_backward=False, module="unique", **extra)(ao_kernel)


@wp.func
def unit_scaled(d: wp.vec3) -> wp.vec3:
    """``d`` divided by its largest component where that lies outside [1e-8, 1e8], else ``d`` as it is."""
    big = wp.max(wp.abs(d[0]), wp.max(wp.abs(d[1]), wp.abs(d[2])))
    if big > 0.0 and (big < 1.0e-8 or big > 1.0e8):
        return d / big
    return d


# Normals from depth, as the 2008 sample reconstructed them (hbao_warp.ao.depth_normals).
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
    # Far from unit scale the cross product over- or underflows in float32; the normal's direction
    # does not depend on the differences' lengths, so each is brought near 1 first there.
    d_x = unit_scaled(d_x)
    d_y = unit_scaled(d_y)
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
# Settings -> constants, once a frame; launching a generated kernel
# ---------------------------------------------------------------------------------------------
# Bitmask thickness when none is given, as a fraction of the radius (see bitmask_thickness).
THICKNESS_FRACTION = 0.25


def bitmask_thickness(radius: float, thickness: float | None = None) -> float:
    """The bitmask's thickness in world units: ``thickness`` if given, else ``THICKNESS_FRACTION * radius``.

    Tied to the radius so that the estimator is scale-invariant, like the radius itself. The
    fraction trades two errors: each sample occludes only the angles between its front and back
    faces, so a thickness below the spacing of the samples leaves gaps on solid occluders
    (under-occlusion), and a thickness above a thin object's puts back the height field's
    over-occlusion behind it.
    """
    return float(thickness) if thickness is not None else THICKNESS_FRACTION * float(radius)


def ao_constants(params, shape, intrinsics, radius: float, max_radius_px: float | None = None, *,
                 clamp_output: bool = True, rotation_shift: float = 0.0, first_shift: float = 0.0,
                 want_bent: bool = False, margin: int = 0, layer_count: int = 0) -> AOConstants:
    """The :class:`~hbao_warp.ao.device.AOConstants` of ``params`` for an (H, W) ``shape`` buffer
    with ``intrinsics`` and world ``radius``. The projected radius is capped at ``max_radius_px``
    (this buffer's pixels; None: ``params.max_radius_pixels``) and, for every estimator, at the
    buffer's diagonal: no sample can land further away, so a larger projected radius would only
    step off the image. ``margin``: the guard band of the G-buffer the kernel reads, whose
    ``intrinsics`` these then are; ``shape`` stays the output's (the viewport's)."""
    c = AOConstants()
    c.intr = wp.vec4(*[float(x) for x in intrinsics])
    c.radius = float(radius)
    if max_radius_px is None:
        max_radius_px = float(params.max_radius_pixels) if params.max_radius_pixels is not None else math.inf
    c.max_radius_px = min(float(max_radius_px), math.hypot(*shape))
    c.directions = int(params.directions)
    c.steps = int(params.steps)
    c.attenuation = ATTENUATION_CODE[params.attenuation]
    c.seed = int(params.seed)
    c.jitter = int(params.jitter)
    c.rotation_shift = float(rotation_shift)
    c.first_shift = float(first_shift)
    c.clamp_output = int(bool(clamp_output))
    c.margin = int(margin)
    c.noise_width = int(shape[1])
    c.layer_count = int(layer_count)
    c.bias = math.radians(params.angle_bias)
    c.contrast = float(params.contrast)
    c.normal_rays = int(params.normal_rays)
    c.falloff_range = float(params.falloff_range or 0.0)
    c.albedo = -1.0 if params.multibounce_albedo is None else float(params.multibounce_albedo)
    c.want_bent = int(bool(want_bent))
    c.thickness = bitmask_thickness(radius, params.thickness)
    c.sectors = int(params.sectors)
    c.cosine = int(params.sector_weighting == "cosine")
    return c


def gbuffer_view(depth, normal, mask, layers=None) -> GBufferView:
    """The :class:`GBufferView` of these arrays, with the front and back depths of ``layers``
    (a :class:`~hbao_warp.raster.DepthLayers`) or 1 x 1 x 1 stand-ins."""
    g = GBufferView()
    g.depth = depth
    g.normal = normal
    g.mask = mask
    if layers is None:
        g.front = g.back = _layer_stand_in(depth.device)
    else:
        g.front = layers.front_depth if layers.front_depth.device == depth.device else layers.front_depth.to(depth.device)
        g.back = layers.back_depth if layers.back_depth.device == depth.device else layers.back_depth.to(depth.device)
    return g


def _layer_stand_in(device) -> wp.array:
    key = ("layers", str(device))
    if key not in _STAND_INS:
        _STAND_INS[key] = wp.zeros((1, 1, 1), dtype=float, device=device)
    return _STAND_INS[key]


def launch_ao(kernel: wp.Kernel, g: GBufferView, c: AOConstants, out, device, bent_out=None) -> None:
    """Launch a :func:`make_kernel` kernel over ``out``'s shape (``bent_out`` None: a 1 x 1 stand-in)."""
    if bent_out is None:
        bent_out = _bent_stand_in(device)
    wp.launch(kernel, dim=tuple(out.shape), inputs=[g, c], outputs=[out, bent_out], device=device)


def compiled_kernel(estimator: Estimator, device, floor: bool = False, hybrid: bool = False, shape=None) -> wp.Kernel:
    """:func:`make_kernel`'s kernel, compiled for ``device`` now, so that an estimator whose
    functions do not compile is named in a ValueError (with the compiler's first line) instead of
    failing inside a launch."""
    kernel = make_kernel(estimator, floor, hybrid=hybrid, shape=shape)
    try:
        kernel.module.load(wp.get_device(device))
    except Exception as error:  # Warp's codegen and the C++/CUDA compilers raise several types
        if estimator.builtin:
            raise
        first = next((line for line in str(error).splitlines() if line.strip()), type(error).__name__)
        raise ValueError(f"estimator {estimator.name!r} does not compile: {first.strip()}") from None
    return kernel


def check_finite(estimator: Estimator, out) -> None:
    """ValueError naming ``estimator`` where its image holds a non-finite value (a user's
    estimator is checked after every launch, so that no NaN image leaves the AO stage)."""
    values = out.numpy()
    bad = ~np.isfinite(values)
    if bad.any():
        j, i = np.argwhere(bad)[0]
        raise ValueError(f"estimator {estimator.name!r} returned {int(bad.sum())} non-finite values "
                         f"(the first at pixel x={i}, y={j}); its finish must return a finite visibility")


_STAND_INS: dict = {}


def _bent_stand_in(device) -> wp.array:
    key = str(device)
    if key not in _STAND_INS:
        _STAND_INS[key] = wp.zeros((1, 1), dtype=wp.vec3, device=device)
    return _STAND_INS[key]
