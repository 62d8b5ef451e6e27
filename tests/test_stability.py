"""Numerical stability at the extremes, and bad input refused clearly.

Property-based tests (hypothesis, CPU backend, derandomised and database-less so every run draws
the same examples) push every kernel to its ends: radius from 1e-6 to 1e6 times the scene width,
depth from 1e-3 to 1e6, 1 to 64 directions and steps, 1x1, 1xN, Nx1 and odd resolutions, grazing
normals, all-background frames and corrupted external G-buffers (NaN, inf, negative depth,
non-unit normals). The invariants: output finite and in [0, 1], background exactly 1, invalid
input pixels reported in the mask and never read by their neighbours. Then the things that are
not just finite but meaningful: open planes stay open, a huge radius converges instead of
stepping off the image, scaling the scene with the radius leaves AO unchanged, and the same seed
gives the same bits. docs/precision.md explains the float32 limits measured here.
"""

import dataclasses
import math

import numpy as np
import pytest
import warp as wp
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from hbao_warp import Camera, HBAOParams, render
from hbao_warp import hbao
from hbao_warp.ao import depth_normals, hbao_raw
from hbao_warp.blur import bilateral_blur
from hbao_warp.composite import SKY, composite, to_numpy_rgb
from hbao_warp.raster import GBuffer, rasterize
from hbao_warp.reference import reference_ao
from hbao_warp.scene import builtin_camera, builtin_scene

from raycast import raycast

DEVICE = "cpu"
PROPERTY = settings(max_examples=30, deadline=None, derandomize=True, database=None,
                    suppress_health_check=[HealthCheck.too_slow, HealthCheck.data_too_large])


# ---------------------------------------------------------------------------------------------
# Analytic buffers
# ---------------------------------------------------------------------------------------------
def intrinsics(width, height, fov_y):
    f = 0.5 * height / math.tan(math.radians(fov_y) / 2)
    return (f, f, width / 2, height / 2)


def view_rays(width, height, intr):
    """Rays (H, W, 3) through the pixel centres, scaled to z = -1 (the camera module's mapping)."""
    fx, fy, cx, cy = intr
    u = (np.arange(width) + 0.5 - cx) / fx
    v = (cy - (np.arange(height) + 0.5)) / fy
    uu, vv = np.meshgrid(u, v)
    return np.stack([uu, vv, -np.ones_like(uu)], -1)


def plane_buffers(width, height, fov_y, normal, depth_at_centre):
    """Depth (H, W) float64 (0 where the ray misses), normal (H, W, 3) and intrinsics of the plane
    through (0, 0, -depth_at_centre) with ``normal``."""
    intr = intrinsics(width, height, fov_y)
    rays = view_rays(width, height, intr)
    n = np.asarray(normal, float) / np.linalg.norm(normal)
    with np.errstate(divide="ignore", invalid="ignore"):
        t = (n @ np.array([0.0, 0.0, -depth_at_centre])) / (rays @ n)
    depth = np.where(np.isfinite(t) & (t > 0), t, 0.0)
    return depth, np.broadcast_to(n, (height, width, 3)).copy(), intr


def from_arrays(depth, normal, mask=None, intr=None, **kw):
    return GBuffer.from_arrays(depth, normal, mask, intrinsics=intr, device=DEVICE, **kw)


def assert_unit_interval(a, what="A"):
    assert np.all(np.isfinite(a)), f"{what} has non-finite values"
    assert a.min() >= 0.0 and a.max() <= 1.0, f"{what} outside [0, 1]: [{a.min()}, {a.max()}]"


# ---------------------------------------------------------------------------------------------
# GBuffer.from_arrays: the public entry for G-buffers made elsewhere
# ---------------------------------------------------------------------------------------------
def test_from_arrays_accepts_numpy_and_warp_arrays_alike():
    depth, normal, intr = plane_buffers(9, 7, 40.0, (0.3, -0.2, 1.0), 3.0)
    camera = Camera(width=9, height=7, fov_y=40.0)
    assert np.allclose(camera.intrinsics, intr)
    a = from_arrays(depth, normal, intr=intr)  # float64 in, float32 stored
    b = GBuffer.from_arrays(wp.array(depth.astype(np.float32), dtype=wp.float32, device=DEVICE),
                            wp.array(normal.astype(np.float32), dtype=wp.vec3, device=DEVICE),
                            wp.full((7, 9), True, dtype=wp.bool, device=DEVICE), camera=camera, device=DEVICE)
    c = from_arrays(depth.astype(np.float16).astype(np.float32), normal.astype(np.float16), np.ones((7, 9), bool), intr)
    for g in (a, b, c):
        n = g.numpy()
        assert n["mask"].all() and g.invalid_pixels == 0
        assert np.all(n["triangle_id"] == -2)  # external: no triangles
        np.testing.assert_allclose(np.linalg.norm(n["normal"], axis=-1), 1.0, atol=1e-6)
    for k in ("depth", "normal", "mask"):
        np.testing.assert_array_equal(a.numpy()[k], b.numpy()[k])
    assert b.camera is camera and a.intrinsics == tuple(intr)
    # Without normals (to be rebuilt from depth) every valid pixel gets the direction to the camera.
    g = from_arrays(depth, None, intr=intr)
    p = g.view_positions()
    np.testing.assert_allclose(g.numpy()["normal"], -p / np.linalg.norm(p, axis=-1, keepdims=True), atol=1e-6)


@pytest.mark.filterwarnings("ignore:overflow encountered in cast")  # 1e39 -> float32 inf, on purpose
def test_from_arrays_reports_and_clears_every_kind_of_invalid_pixel():
    h, w = 4, 6
    depth = np.full((h, w), 2.0)
    normal = np.tile([0.0, 0.0, 1.0], (h, w, 1))
    bad_depth = {(0, 0): np.nan, (0, 1): np.inf, (0, 2): -np.inf, (0, 3): -1.0, (0, 4): 0.0, (0, 5): 1e-45,
                 (1, 0): 1e39}  # 1e39 overflows float32 to inf
    bad_normal = {(2, 0): (np.nan, 0, 1), (2, 1): (np.inf, 0, 0), (2, 2): (0, 0, 0), (2, 3): (1e-45, 0, 0)}
    for ij, z in bad_depth.items():
        depth[ij] = z
    for ij, n in bad_normal.items():
        normal[ij] = n
    # Unusual but valid normals: any finite non-zero length is normalised, back-facing ones flipped.
    odd_normals = {(3, 0): (0, 0, 1e-30), (3, 1): (2e20, 2e20, 2e20), (3, 2): (0, 0, -5.0), (3, 3): (1e-20, 0, 3e-20)}
    for ij, n in odd_normals.items():
        normal[ij] = n
    mask = np.ones((h, w), bool)
    mask[1, 5] = False  # intended background is not counted as invalid
    g = from_arrays(depth, normal, mask, intrinsics(w, h, 40.0))
    n = g.numpy()
    bad = set(bad_depth) | set(bad_normal)
    assert g.invalid_pixels == len(bad)
    for j in range(h):
        for i in range(w):
            if (j, i) in bad or (j, i) == (1, 5):
                assert not n["mask"][j, i] and n["depth"][j, i] == 0.0 and np.all(n["normal"][j, i] == 0.0)
                assert n["triangle_id"][j, i] == -1
            else:
                assert n["mask"][j, i] and n["depth"][j, i] == 2.0
                assert abs(np.linalg.norm(n["normal"][j, i]) - 1.0) < 1e-6
                assert n["normal"][j, i][2] > 0.0  # faces the camera (view rays point to -z here)
    np.testing.assert_allclose(n["normal"][3, 1], np.full(3, 1 / math.sqrt(3)), atol=1e-6)
    np.testing.assert_allclose(n["normal"][3, 3], np.array([1, 0, 3]) / math.sqrt(10), atol=1e-6)


BAD_ARRAYS = [
    (dict(depth=np.ones(5)), "depth must have shape"),
    (dict(depth=np.ones((2, 3, 4))), "depth must have shape"),
    (dict(depth=np.ones((0, 4))), "depth must have at least one pixel"),
    (dict(depth=np.ones((3, 4), np.int32)), "depth must be floating point"),
    (dict(depth=np.ones((3, 4), bool)), "depth must be floating point"),
    (dict(depth=wp.zeros((0, 4), dtype=wp.float32, device=DEVICE)), "depth must have at least one pixel"),
    (dict(depth=wp.zeros((3, 4), dtype=wp.float64, device=DEVICE)),
     "depth must be a 2-d Warp array of float32, got 2-d of float64"),
    (dict(normal=np.ones((3, 4))), r"normal must have shape \(3, 4, 3\)"),
    (dict(normal=np.ones((4, 3, 3))), r"normal must have shape \(3, 4, 3\)"),
    (dict(normal=np.ones((3, 4, 3), np.int64)), "normal must be floating point"),
    (dict(normal=wp.zeros((3, 5), dtype=wp.vec3, device=DEVICE)), r"normal must have shape \(3, 4\)"),
    (dict(mask=np.ones((3, 4), np.uint8)), "mask must be a bool array"),
    (dict(mask=np.ones((4, 3), bool)), r"mask must have shape \(3, 4\)"),
    (dict(intrinsics=(1.0, 1.0, 2.0)), "intrinsics must be 4 finite numbers"),
    (dict(intrinsics=(0.0, 1.0, 2.0, 1.5)), "fx, fy > 0"),
    (dict(intrinsics=(np.nan, 1.0, 2.0, 1.5)), "intrinsics must be 4 finite numbers"),
    (dict(intrinsics=None), "intrinsics=.* or camera is required"),
    (dict(intrinsics=None, camera=Camera(width=5, height=3)), "camera resolution 5x3 does not match depth 4x3"),
    (dict(device="cuda:7"), "device='cuda:7' is not available"),
]


def test_depth_zero_is_background_without_a_mask_and_invalid_with_one():
    """Without a mask, depth 0 is background (out of the mask, not counted as invalid); NaN and
    negative depths are invalid either way. With a mask that covers them, zeros are invalid too."""
    depth, normal, intr = plane_buffers(9, 7, 40.0, (0.3, -0.2, 1.0), 3.0)
    depth[:, :3] = 0.0  # 21 background pixels
    depth[5, 6], depth[6, 7] = np.nan, -1.0
    g = from_arrays(depth, normal, intr=intr)
    mask = g.mask.numpy().astype(bool)
    assert g.invalid_pixels == 2 and mask.sum() == 9 * 7 - 21 - 2 and not mask[:, :3].any()
    g = from_arrays(depth, normal, np.ones((7, 9), bool), intr)
    assert g.invalid_pixels == 21 + 2 and np.array_equal(g.mask.numpy().astype(bool), mask)


@pytest.mark.parametrize("changes,message", BAD_ARRAYS, ids=[f"{m.split()[0]}{k}" for k, (_, m) in enumerate(BAD_ARRAYS)])
def test_from_arrays_refuses_bad_arrays_naming_them(changes, message):
    kw = dict(depth=np.ones((3, 4)), normal=np.tile([0.0, 0.0, 1.0], (3, 4, 1)), mask=None,
              intrinsics=(4.0, 4.0, 2.0, 1.5), device=DEVICE)
    kw.update(changes)
    with pytest.raises(ValueError, match=message):
        GBuffer.from_arrays(**kw)


# ---------------------------------------------------------------------------------------------
# Property: every kernel finite and in [0, 1] over the extremes
# ---------------------------------------------------------------------------------------------
SIZES = st.sampled_from([1, 2, 3, 5, 8, 13, 24])
DEPTH_CORRUPTIONS = [np.nan, np.inf, -np.inf, -1.0, 0.0, 1e-45]
NORMAL_CORRUPTIONS = [(np.nan, 0, 1), (np.inf, 1, 0), (0, 0, 0), (1e30, -1e30, 1e30), (1e-30, 0, 1e-30), (0, 0, -3)]


@st.composite
def external_frames(draw):
    """A G-buffer as another renderer might hand it over: some geometry at a scale between 1e-3
    and 1e6, at any resolution up to 24 x 24, with corrupted pixels, and the world radius."""
    width, height = draw(SIZES), draw(SIZES)
    fov_y = draw(st.sampled_from([0.5, 40.0, 90.0, 150.0]))
    scale = 10.0 ** draw(st.floats(-3.0, 6.0))
    kind = draw(st.sampled_from(["facing", "tilted", "grazing", "bumps", "step", "background"]))
    rng = np.random.default_rng(draw(st.integers(0, 2**31 - 1)))
    intr = intrinsics(width, height, fov_y)
    if kind in ("facing", "tilted", "grazing"):
        if kind == "facing":
            n = np.array([0.0, 0.0, 1.0])
        elif kind == "tilted":
            n = rng.normal(size=3)
            n[2] = abs(n[2]) + 0.2
        else:  # a floor seen almost edge-on, handed over with a normal perpendicular to the view axis
            n = np.array([0.0, 1.0, 1e-3])
        depth, normal, _ = plane_buffers(width, height, fov_y, n, scale)
        if kind == "grazing":
            normal[:] = (0.0, 1.0, 0.0)
    elif kind == "bumps":  # random rough terrain: every pixel its own depth and normal
        depth = scale * np.exp(rng.uniform(-1.0, 1.0, (height, width)))
        normal = rng.normal(size=(height, width, 3))
    elif kind == "step":  # a near plate in front of a far wall: a depth edge 100x deep
        depth = np.where(rng.random((height, width)) < 0.5, scale, 100.0 * scale)
        normal = np.tile([0.0, 0.0, 1.0], (height, width, 1))
    else:
        depth = np.zeros((height, width))
        normal = np.zeros((height, width, 3))
    depth = np.asarray(depth, float).copy()
    normal = np.asarray(normal, float).copy()
    corrupt = rng.random((height, width)) < draw(st.sampled_from([0.0, 0.1, 0.5]))
    for j, i in zip(*np.nonzero(corrupt)):
        if rng.random() < 0.5:
            depth[j, i] = DEPTH_CORRUPTIONS[rng.integers(len(DEPTH_CORRUPTIONS))]
        else:
            normal[j, i] = NORMAL_CORRUPTIONS[rng.integers(len(NORMAL_CORRUPTIONS))]
    radius = scale * 10.0 ** draw(st.floats(-6.0, 6.0))
    return depth, normal, intr, radius


@st.composite
def extreme_params(draw):
    formulation = draw(st.sampled_from(["horizon", "split"]))
    return HBAOParams(
        directions=draw(st.integers(1, 64)),
        steps=draw(st.integers(1, 64)),
        formulation=formulation,
        normal_rays=draw(st.integers(0, 2)) if formulation == "split" else 1,
        angle_bias=draw(st.sampled_from([0.0, 10.0, 60.0])),
        attenuation=draw(st.sampled_from(["quadratic", "linear", "none"])),
        normals=draw(st.sampled_from(["gbuffer", "depth"])),
        jitter=draw(st.booleans()),
        seed=draw(st.integers(0, 2**31 - 1)),
        contrast=draw(st.sampled_from([1.0, 16.0])),
        blur_radius=draw(st.integers(0, 6)),
        blur_sharpness=draw(st.sampled_from([0.0, 40.0, 1e6])),
        max_radius_pixels=draw(st.sampled_from([None, 0.5, 4.0])),
    )


@PROPERTY
@given(frame=external_frames(), params=extreme_params())
def test_every_stage_is_finite_in_unit_interval_and_background_is_one(frame, params):
    depth, normal, intr, radius = frame
    g = from_arrays(depth, normal, intr=intr)
    mask = g.mask.numpy().astype(bool)
    flt_min = np.finfo(np.float32).tiny  # smallest normal float32
    d32, n32 = depth.astype(np.float32), normal.astype(np.float32)
    unusable = ~(np.isfinite(d32) & (d32 >= flt_min))
    unusable |= ~np.all(np.isfinite(n32), axis=-1) | (np.max(np.abs(n32), axis=-1) < flt_min)
    # Every unusable input pixel is out of the mask; all but depth-0 background (no mask was
    # given) are counted as invalid.
    assert g.invalid_pixels == int((unusable & (d32 != 0)).sum())
    np.testing.assert_array_equal(mask, ~unusable)
    # ...and every valid one holds a unit normal, however long the one handed over.
    np.testing.assert_allclose(np.linalg.norm(g.normal.numpy()[mask], axis=-1), 1.0, atol=1e-6)
    result = hbao(g, params=params.replace(radius=radius), device=DEVICE)
    raw, blurred = result.raw.numpy(), result.blurred.numpy()
    for name, a in (("raw", raw), ("blurred", blurred)):
        assert_unit_interval(a, name)
        assert np.all(a[~mask] == 1.0), name
    rgb = to_numpy_rgb(composite(result, g, device=DEVICE))
    assert_unit_interval(rgb, "composite")
    np.testing.assert_allclose(rgb[~mask], np.broadcast_to(np.float32(SKY), rgb[~mask].shape))
    if params.normals == "depth":
        n = depth_normals(g, device=DEVICE).numpy()
        assert np.all(np.isfinite(n))
        np.testing.assert_allclose(np.linalg.norm(n[mask], axis=-1), 1.0, atol=1e-5)


@PROPERTY
@given(frame=external_frames(), params=extreme_params())
def test_invalid_pixels_never_reach_their_neighbours(frame, params):
    """A corrupted external G-buffer gives the same bits as the clean one with those pixels cut
    out of the mask; so does a hand-made GBuffer whose mask still covers NaN/inf/negative depths."""
    depth, normal, intr, radius = frame
    dirty = from_arrays(depth, normal, intr=intr)
    keep = dirty.mask.numpy().astype(bool)
    clean = from_arrays(np.where(keep, depth, 1.0), np.where(keep[..., None], normal, 1.0), keep, intr)
    p = params.replace(radius=radius)
    a_dirty = hbao(dirty, params=p, device=DEVICE)
    a_clean = hbao(clean, params=p, device=DEVICE)
    np.testing.assert_array_equal(a_dirty.raw.numpy(), a_clean.raw.numpy())
    np.testing.assert_array_equal(a_dirty.blurred.numpy(), a_clean.blurred.numpy())
    # Bypassing the sanitiser: the kernels read a covered pixel's depth only if it is finite and > 0.
    bad_depth = ~(np.isfinite(depth) & (depth > 0))
    if not bad_depth.any():
        return
    raw_depth = np.where(keep, depth, np.where(bad_depth, depth, -1.0)).astype(np.float32)
    hand_made = GBuffer(
        depth=wp.array(raw_depth, dtype=wp.float32, device=DEVICE),
        normal=clean.normal, mask=wp.array(keep | bad_depth, dtype=wp.bool, device=DEVICE),
        triangle_id=clean.triangle_id, intrinsics=clean.intrinsics)
    ao_hand = hbao_raw(hand_made, p, device=DEVICE).numpy()
    np.testing.assert_array_equal(ao_hand, a_clean.raw.numpy())
    blurred = bilateral_blur(ao_hand, hand_made, 3, 40.0, device=DEVICE).numpy()
    np.testing.assert_array_equal(blurred, bilateral_blur(a_clean.raw, clean, 3, 40.0, device=DEVICE).numpy())


@PROPERTY
@given(frame=external_frames(), params=extreme_params(),
       variant=st.sampled_from([dict(ao_resolution="half"), dict(deinterleaved=True, formulation="horizon"),
                                dict(ao_resolution="half", deinterleaved=True, formulation="horizon")]))
def test_performance_variants_are_finite_in_unit_interval_too(frame, params, variant):
    """Half-resolution and deinterleaved passes keep the same invariants on the same extremes."""
    depth, normal, intr, radius = frame
    g = from_arrays(depth, normal, intr=intr)
    mask = g.mask.numpy().astype(bool)
    a = hbao_raw(g, params.replace(radius=radius, **variant), device=DEVICE).numpy()
    assert_unit_interval(a, str(variant))
    assert np.all(a[~mask] == 1.0), variant


# ---------------------------------------------------------------------------------------------
# Meaningful, not just finite
# ---------------------------------------------------------------------------------------------
@PROPERTY
@given(
    scale=st.floats(-3.0, 6.0),
    radius_px=st.floats(0.0, 8.0),
    tilt=st.floats(0.0, 80.0),
    azimuth=st.floats(0.0, 360.0),
    formulation=st.sampled_from(["horizon", "split"]),
    size=st.sampled_from([(1, 1), (1, 17), (17, 1), (23, 19)]),
)
def test_open_plane_stays_open_at_every_scale_and_radius(scale, radius_px, tilt, azimuth, formulation, size):
    """An open plane has A = 1 at any depth (1e-3 .. 1e6) and any projected radius (1 .. 1e8
    pixels). Unbiased (bias 0), float32 depths put samples up to ~7 ulp x fx above the tangent:
    measured 1 - A <= 4e-7 fx (docs/precision.md); the default 10 degree bias absorbs it."""
    z = 10.0**scale
    th, ph = math.radians(tilt), math.radians(azimuth)
    width, height = size
    n = (math.sin(th) * math.cos(ph), math.sin(th) * math.sin(ph), math.cos(th))
    depth, normal, intr = plane_buffers(width, height, 30.0, n, z)
    g = from_arrays(depth, normal, intr=intr)
    mask = g.mask.numpy().astype(bool)
    radius = 10.0**radius_px * z / intr[0]
    for bias, tolerance in ((0.0, 1e-6 * intr[0]), (10.0, 1e-6)):
        a = hbao_raw(g, HBAOParams(angle_bias=bias, formulation=formulation, directions=8, steps=8), radius=radius,
                     device=DEVICE).numpy()
        assert np.all(a[mask] >= 1.0 - tolerance), (bias, a[mask].min())


def test_float32_self_occlusion_grows_with_the_focal_length_not_the_depth():
    """What docs/precision.md states: an unbiased tilted plane's worst 1 - A is ~1e-7 fx whatever
    the depth, from depth quantisation at one pixel's footprint; lengths under 1e-6 z are ignored."""
    n = (0.5, -0.6, 0.62)
    worst = {}
    for fov in (40.0, 0.4, 0.004):
        for z in (1e-3, 1e6):
            depth, normal, intr = plane_buffers(32, 32, fov, n, z)
            g = from_arrays(depth, normal, intr=intr)
            a = hbao_raw(g, HBAOParams(angle_bias=0.0), radius=8 * z / intr[0], device=DEVICE).numpy()
            worst[fov, z] = (1.0 - a.min()) / intr[0]
            assert worst[fov, z] < 4e-7, (fov, z, worst[fov, z])
            # The default bias (0.5 degrees) keeps it at 1 up to fx ~ 5e3 (fov 0.4 here), 10 degrees
            # up to fx ~ 5e5 (4.6e5 at the narrowest).
            biases = (10.0,) if fov < 0.1 else (10.0, HBAOParams().angle_bias)
            for bias in biases:
                a = hbao_raw(g, HBAOParams(angle_bias=bias), radius=8 * z / intr[0], device=DEVICE).numpy()
                assert a.min() == 1.0, (fov, z, bias)
    # The error is a property of the focal length: it does not change with depth...
    for fov in (40.0, 0.4, 0.004):
        assert 0.25 < worst[fov, 1e-3] / max(worst[fov, 1e6], 1e-12) < 4.0
    # ...and it is really there at a narrow field of view (fx = 4.6e5: 1 - A ~ 0.03).
    assert worst[0.004, 1e6] * intrinsics(32, 32, 0.004)[0] > 0.005
    # Radii below REL_EPS * z = 1e-6 z: every sample is within float32 noise of P, none counts.
    depth, normal, intr = plane_buffers(16, 16, 4e-5, n, 1e3)
    a = hbao_raw(from_arrays(depth, normal, intr=intr), HBAOParams(angle_bias=0.0), radius=5e-7 * 1e3, device=DEVICE)
    assert intr[0] * 5e-7 > 8  # still several pixels on screen
    assert np.all(a.numpy() == 1.0)


def test_huge_radius_converges_instead_of_stepping_off_the_image():
    """Beyond the scene's size a larger radius changes nothing (no attenuation): the estimate must
    settle at the whole-scene obscurance, equal for R = 1e2 .. 1e6 x width, and agree with the
    ray-traced reference, which must not lose its hits to a self-intersection offset grown with R."""
    scene = builtin_scene("corner")
    camera = builtin_camera("corner", 24, 20)
    g = rasterize(scene, camera, device=DEVICE)
    mask = g.mask.numpy().astype(bool)
    ref_mean = None
    for formulation in ("horizon", "split"):
        params = HBAOParams(directions=16, steps=16, formulation=formulation, attenuation="none", angle_bias=0.0)
        images = [hbao_raw(g, params, radius=f * scene.width, device=DEVICE).numpy() for f in (1e2, 1e4, 1e6)]
        for a in images:
            assert_unit_interval(a)
            np.testing.assert_array_equal(a, images[0])
        refs = [reference_ao(scene, camera, f * scene.width, attenuation="none", samples=128, gbuffer=g, seed=3)
                for f in (1e2, 1e6)]
        np.testing.assert_array_equal(refs[0].visibility, refs[1].visibility)
        ref_mean = refs[0].visibility[mask].mean()
        assert ref_mean < 0.85  # the corner occludes a lot when nothing is out of reach
        # Measured: 0.810 (horizon), 0.795 (split) against 0.799.
        assert abs(images[0][mask].mean() - ref_mean) < 0.03, formulation


def test_reference_stays_finite_at_the_extremes():
    scene = builtin_scene("box").transformed(1e6)
    camera = Camera.frame(scene, 7, 5)
    g = rasterize(scene, camera, device=DEVICE)
    mask = g.mask.numpy().astype(bool)
    assert mask.any()
    for factor in (1e-6, 1.0, 1e6):
        for attenuation in ("quadratic", "none"):
            ref = reference_ao(scene, camera, factor * scene.width, attenuation=attenuation, samples=16, gbuffer=g)
            assert_unit_interval(ref.visibility)
            assert np.all(np.isfinite(ref.stderr)) and np.all(ref.visibility[~mask] == 1.0)
            if factor == 1e-6:  # nothing within reach: open
                assert np.all(ref.visibility == 1.0)
    # A convex box only sees itself below its tangent planes: open at every radius.
    assert np.all(reference_ao(scene, camera, 1e6 * scene.width, samples=16, gbuffer=g).visibility == 1.0)


# ---------------------------------------------------------------------------------------------
# Rasteriser at the extremes
# ---------------------------------------------------------------------------------------------
@pytest.mark.parametrize("near,far", [(1e-7, 1.0), (1e-4, 1e3)])
def test_camera_inside_a_box_covers_every_pixel(near, far):
    box = builtin_scene("box")  # the cube [-0.5, 0.5]^3
    camera = Camera(eye=(0.1, -0.05, 0.2), target=(0.3, 0.2, -1.0), fov_y=90.0, width=17, height=11, near=near, far=far)
    g = rasterize(box, camera, device=DEVICE).numpy()
    assert g["mask"].all()
    assert np.all(np.isfinite(g["depth"])) and g["depth"].min() >= near and g["depth"].max() <= far
    ref_depth, ref_face = raycast(box, camera)
    assert np.all(ref_face >= 0)
    np.testing.assert_allclose(g["depth"], ref_depth, rtol=1e-5)
    a = hbao_raw(rasterize(box, camera, device=DEVICE), HBAOParams(), radius=0.25, device=DEVICE).numpy()
    assert_unit_interval(a)
    assert a.min() < 0.9  # the cube's inner edges and corners occlude


@pytest.mark.parametrize("scale", [1e-3, 1e6])
@pytest.mark.parametrize("size", [(1, 1), (1, 9), (9, 1), (31, 23)])
def test_scaled_scene_rasterises_like_the_unit_one(scale, size):
    scene = builtin_scene("courtyard")
    camera = builtin_camera("courtyard", *size)
    base = rasterize(scene, camera, device=DEVICE).numpy()
    g = rasterize(scene.transformed(scale), scaled_camera(camera, scale), device=DEVICE).numpy()
    np.testing.assert_array_equal(g["mask"], base["mask"])
    np.testing.assert_array_equal(g["triangle_id"], base["triangle_id"])
    m = base["mask"]
    # Measured 2.2e-7 in depth and 2.2e-5 in the normals of the smallest (sphere, torus)
    # triangles: float32 rounding of the scaled vertices.
    np.testing.assert_allclose(g["depth"][m], scale * base["depth"][m], rtol=1e-6)
    np.testing.assert_allclose(g["normal"], base["normal"], atol=1e-4)


def scaled_camera(camera, s):
    return dataclasses.replace(camera, eye=tuple(np.asarray(camera.eye) * s), target=tuple(np.asarray(camera.target) * s),
                               near=camera.near * s, far=camera.far * s)


def test_render_of_an_all_background_frame_is_sky_and_unoccluded():
    scene = builtin_scene("courtyard")
    camera = Camera(eye=(0.0, 5.0, 0.0), target=(0.0, 10.0, 0.1), width=9, height=7)  # looking up at the sky
    result = render(scene, camera, HBAOParams(directions=2, steps=2), device=DEVICE)
    assert not result.mask.any()
    assert np.all(result.ao_raw == 1.0) and np.all(result.ao == 1.0)
    np.testing.assert_allclose(result.composite, np.broadcast_to(np.float32(SKY), (7, 9, 3)))
    assert result.radius == pytest.approx(0.25 * scene.width)
    # An external all-background buffer, with no scene to size a default radius: still A = 1.
    g = from_arrays(np.zeros((3, 5)), np.zeros((3, 5, 3)), intr=(4.0, 4.0, 2.5, 1.5))
    assert g.invalid_pixels == 0 and not g.mask.numpy().any()  # depth 0 without a mask: background
    out = hbao(g, params=HBAOParams(), device=DEVICE)
    assert np.all(out.raw.numpy() == 1.0) and np.all(out.blurred.numpy() == 1.0) and math.isfinite(out.radius)


# ---------------------------------------------------------------------------------------------
# Invariance and reproducibility
# ---------------------------------------------------------------------------------------------
# Scaling the scene, the camera and the radius by s leaves AO unchanged up to float32 rounding of
# the scaled vertices. Measured on the courtyard at 64 x 48, s in {1e-3, 1e-1, 1e1, 1e3, 1e6}, raw
# and blurred, at the default angle bias (0.5 degrees): mean |difference| <= 4.8e-7 (horizon) and
# <= 1.3e-5 (split); horizon's largest is 3.4e-5; at most 1 pixel in 3072 (split, raw) differs by
# more than 1e-3 (a sample flipping across the horizon or across R), by 0.039, which the blur
# spreads over 10 pixels above 1e-3 (largest 0.0081).
SCALE_TOL = {"mean_abs": 4e-5, "frac_over_1e-3": {"raw": 0.002, "blurred": 0.006}, "max_abs_horizon": 1e-3}


@pytest.mark.parametrize("s", [1e-3, 1e-1, 1e1, 1e3])
def test_scaling_scene_and_radius_together_leaves_ao_unchanged(s):
    scene = builtin_scene("courtyard")
    camera = builtin_camera("courtyard", 64, 48)
    g1 = rasterize(scene, camera, device=DEVICE)
    gs = rasterize(scene.transformed(s), scaled_camera(camera, s), device=DEVICE)
    np.testing.assert_array_equal(gs.mask.numpy(), g1.mask.numpy())
    radius = 0.25 * scene.width
    for formulation in ("horizon", "split"):
        for normals in ("gbuffer", "depth"):
            params = HBAOParams(formulation=formulation, normals=normals, directions=8, steps=8, blur_radius=4)
            a1 = hbao(g1, params=params.replace(radius=radius), device=DEVICE)
            a_s = hbao(gs, params=params.replace(radius=radius * s), device=DEVICE)
            assert a_s.radius == pytest.approx(radius * s)
            for which in ("raw", "blurred"):
                x, y = getattr(a1, which).numpy(), getattr(a_s, which).numpy()
                diff = np.abs(x.astype(np.float64) - y)
                assert diff.mean() < SCALE_TOL["mean_abs"], (formulation, normals, which, diff.mean())
                assert np.mean(diff > 1e-3) < SCALE_TOL["frac_over_1e-3"][which], (formulation, normals, which)
                if formulation == "horizon":
                    assert diff.max() < SCALE_TOL["max_abs_horizon"]
            assert a1.raw.numpy()[g1.mask.numpy()].mean() < 0.97  # there is occlusion to compare


def test_same_seed_gives_the_same_bits():
    scene = builtin_scene("courtyard")
    camera = builtin_camera("courtyard", 24, 18)
    runs = []
    for _ in range(2):
        g = rasterize(scene, camera, device=DEVICE)
        out = [g.depth.numpy(), g.normal.numpy()]
        for formulation in ("horizon", "split"):
            r = hbao(g, params=HBAOParams(formulation=formulation, seed=12345, radius=0.8), device=DEVICE)
            out += [r.raw.numpy(), r.blurred.numpy()]
        out.append(reference_ao(scene, camera, 0.8, samples=16, seed=12345, gbuffer=g).visibility)
        runs.append(out)
    for x, y in zip(*runs):
        assert x.tobytes() == y.tobytes()
    other = hbao(rasterize(scene, camera, device=DEVICE), params=HBAOParams(seed=1, radius=0.8), device=DEVICE)
    assert not np.array_equal(other.raw.numpy(), runs[0][2])


# ---------------------------------------------------------------------------------------------
# Validation: ValueError naming the parameter and its range
# ---------------------------------------------------------------------------------------------
BAD_PARAMS = [
    (dict(directions=0), r"directions must be an integer in \[1, 256\]"),
    (dict(directions=257), r"directions must be an integer in \[1, 256\]"),
    (dict(directions=2.0), r"directions must be an integer"),
    (dict(steps=-1), r"steps must be an integer in \[1, 256\]"),
    (dict(steps=True), r"steps must be an integer"),
    (dict(radius=0.0), r"radius must be a positive number"),
    (dict(radius=-1.0), r"radius must be a positive number"),
    (dict(radius=float("nan")), r"radius must be a positive number"),
    (dict(radius=float("inf")), r"radius must be a positive number"),
    (dict(radius=1e39), r"radius must be a positive number"),  # inf in float32
    (dict(angle_bias=-1.0), r"angle_bias must be a number in \[0, 60\]"),
    (dict(angle_bias=90.0), r"angle_bias must be a number in \[0, 60\]"),
    (dict(angle_bias=float("nan")), r"angle_bias must be a number in \[0, 60\]"),
    (dict(formulation="foo"), r"formulation must be one of 'horizon', 'split'"),
    (dict(attenuation="cubic"), r"attenuation must be one of 'quadratic', 'linear', 'none'"),
    (dict(normals="mesh"), r"normals must be one of 'gbuffer', 'depth'"),
    (dict(normal_rays=65), r"normal_rays must be an integer in \[0, 64\]"),
    (dict(max_radius_pixels=0.0), r"max_radius_pixels must be a positive number"),
    (dict(contrast=0.0), r"contrast must be a number in \(0, 16\]"),
    (dict(blur_radius=33), r"blur_radius must be an integer in \[0, 32\]"),
    (dict(blur_sharpness=-1.0), r"blur_sharpness must be a number in \[0, 1e\+06\]"),
    (dict(seed=-1), r"seed must be an integer in \[0, 2147483647\]"),
    (dict(jitter=1), r"jitter must be True or False"),
]


@pytest.mark.parametrize("changes,message", BAD_PARAMS, ids=[f"{k}={v!r}" for c, _ in BAD_PARAMS for k, v in c.items()])
def test_bad_parameters_raise_naming_parameter_and_range(changes, message):
    with pytest.raises(ValueError, match=message):
        HBAOParams(**changes)


def test_bad_radius_device_and_gbuffer_raise_at_every_entry():
    depth, normal, intr = plane_buffers(6, 5, 40.0, (0, 0, 1), 2.0)
    g = from_arrays(depth, normal, intr=intr)
    for radius in (0.0, -2.0, float("nan"), float("inf"), 1e39, True):
        with pytest.raises(ValueError, match=r"radius must be a number in \(0, 3.40"):
            hbao_raw(g, HBAOParams(), radius=radius)
    with pytest.raises(ValueError, match="device='cuda:7' is not available"):
        hbao_raw(g, HBAOParams(), device="cuda:7")
    with pytest.raises(ValueError, match="device='cuda:7' is not available"):
        render(builtin_scene("plane"), builtin_camera("plane", 4, 4), device="cuda:7")
    with pytest.raises(ValueError, match="radius must be a finite number > 0"):
        reference_ao(builtin_scene("plane"), builtin_camera("plane", 4, 4), float("nan"))
    with pytest.raises(ValueError, match="gbuffer.depth must be a 2-D float32 array"):
        hbao_raw(dataclasses.replace(g, depth=wp.zeros((5, 6), dtype=wp.float64, device=DEVICE)), HBAOParams())
    with pytest.raises(ValueError, match=r"gbuffer.normal must be a vec3 array of shape \(5, 6\)"):
        hbao_raw(dataclasses.replace(g, normal=wp.zeros((6, 5), dtype=wp.vec3, device=DEVICE)), HBAOParams())
    with pytest.raises(ValueError, match=r"ao must be a float32 array of shape \(5, 6\)"):
        bilateral_blur(np.ones((4, 6), np.float32), g, 2, 40.0)
    for bad in (dict(width=0), dict(height=-3), dict(fov_y=0.0), dict(fov_y=float("nan"))):
        with pytest.raises(ValueError, match=next(iter(bad))):
            Camera(**bad)
        with pytest.raises(ValueError, match=next(iter(bad))):  # before it divides by them
            Camera.frame(builtin_scene("box"), **{"width": 8, "height": 6, **bad})
