"""HBAO estimators ("horizon" and "split") against closed forms and against each other.

The G-buffers are analytic: every pixel-centre ray is intersected with planes (or a height field)
in numpy, so depth and normals are exact and every number below has a known answer.
"""

import math

import numpy as np
import pytest
import warp as wp

from hbao_warp import Camera, HBAOParams
from hbao_warp._device import StageTimer
from hbao_warp import hbao
from hbao_warp.ao import AOResult, depth_normals, hbao_raw
from hbao_warp.raster import GBuffer

DEVICE = "cpu"


# ---------------------------------------------------------------------------------------------
# Analytic G-buffers
# ---------------------------------------------------------------------------------------------
def pixel_rays(width, height, fov_y):
    """View rays (H, W, 3) scaled to z = -1 through the pixel centres, and the intrinsics."""
    f = 0.5 * height / math.tan(math.radians(fov_y) / 2)
    intr = (f, f, width / 2, height / 2)
    u = (np.arange(width) + 0.5 - intr[2]) / f
    v = (intr[3] - (np.arange(height) + 0.5)) / f
    uu, vv = np.meshgrid(u, v)
    return np.stack([uu, vv, -np.ones_like(uu)], -1), intr


def make_gbuffer(depth, normal, mask, intr, scene_width=None):
    h, w = depth.shape
    return GBuffer(
        depth=wp.array(np.asarray(depth, np.float32), dtype=wp.float32, device=DEVICE),
        normal=wp.array(np.asarray(normal, np.float32), dtype=wp.vec3, device=DEVICE),
        mask=wp.array(np.asarray(mask, bool), dtype=wp.bool, device=DEVICE),
        triangle_id=wp.full((h, w), -2, dtype=wp.int32, device=DEVICE),
        intrinsics=tuple(float(x) for x in intr),
        scene_width=scene_width,
    )


def planes_gbuffer(width, height, planes, fov_y=40.0):
    """Nearest hit among ``planes`` = [(normal, point, inside or None)]; ``inside(points)`` bounds
    a plane to a region. Returns the G-buffer and the view-space points (H, W, 3)."""
    rays, intr = pixel_rays(width, height, fov_y)
    best = np.full((height, width), np.inf)
    normal = np.zeros((height, width, 3))
    for n, p0, inside in planes:
        n = np.asarray(n, float) / np.linalg.norm(n)
        denom = rays @ n
        with np.errstate(divide="ignore", invalid="ignore"):
            t = np.where(denom < 0, (n @ np.asarray(p0, float)) / denom, np.inf)
        hit = (t > 0) & np.isfinite(t)
        if inside is not None:
            hit &= inside(rays * np.where(hit, t, 0.0)[..., None])
        t = np.where(hit, t, np.inf)
        nearer = t < best
        best[nearer] = t[nearer]
        normal[nearer] = n
    mask = np.isfinite(best)
    depth = np.where(mask, best, 0.0)
    return make_gbuffer(depth, normal, mask, intr), rays * depth[..., None]


CORNER_DEPTH = 4.0


def corner_scene(width=96, height=64):
    """Concave right angle seen at 45 degrees: floor (lower half) and wall (upper half) meet in a
    horizontal line at depth 4. Returns the G-buffer, each pixel's distance to the wall plane and
    the floor mask."""
    s = 1 / math.sqrt(2)
    floor_n, wall_n = np.array([0, s, s]), np.array([0, -s, s])
    corner_point = (0.0, 0.0, -CORNER_DEPTH)
    gb, points = planes_gbuffer(width, height, [(floor_n, corner_point, None), (wall_n, corner_point, None)])
    wall_distance = points @ wall_n + CORNER_DEPTH * s
    on_floor = np.abs(points @ floor_n + CORNER_DEPTH * s) < 1e-6 * CORNER_DEPTH
    return gb, wall_distance, on_floor


def plate_scene(width=64, height=64):
    """A square plate (|x|, |y| < 0.5 at depth 2) in front of a bounded background wall at depth 6
    (|x| < 1.9: five wall columns each side of the plate, then background)."""
    plate = ((0, 0, 1), (0, 0, -2), lambda p: (np.abs(p[..., 0]) < 0.5) & (np.abs(p[..., 1]) < 0.5))
    wall = ((0, 0, 1), (0, 0, -6), lambda p: np.abs(p[..., 0]) < 1.9)
    gb, points = planes_gbuffer(width, height, [plate, wall], fov_y=40.0)
    on_plate = np.abs(points[..., 2] + 2.0) < 1e-6
    return gb, on_plate


def height_field_scene(width=64, height=64, depth=4.0, amp=0.2, k=5.0, fov_y=30.0):
    """Bumps and troughs ``depth - amp sin(k x) sin(k y)`` seen from above (bisection per pixel ray;
    the root is unique since the slope times the field of view is < 1)."""
    rays, intr = pixel_rays(width, height, fov_y)
    u, v = rays[..., 0], rays[..., 1]
    lo = np.full(u.shape, depth - amp - 1e-3)
    hi = np.full(u.shape, depth + amp + 1e-3)
    for _ in range(60):
        t = 0.5 * (lo + hi)
        below = t - depth + amp * np.sin(k * u * t) * np.sin(k * v * t) < 0
        lo, hi = np.where(below, t, lo), np.where(below, hi, t)
    t = 0.5 * (lo + hi)
    x, y = u * t, v * t
    grad_x = amp * k * np.cos(k * x) * np.sin(k * y)
    grad_y = amp * k * np.sin(k * x) * np.cos(k * y)
    n = np.stack([-grad_x, -grad_y, np.ones_like(t)], -1)
    n /= np.linalg.norm(n, axis=-1, keepdims=True)
    return make_gbuffer(t, n, np.ones(t.shape, bool), intr)


def ao(gb, radius=1.0, **kw):
    return hbao_raw(gb, HBAOParams(**kw), radius=radius, device=DEVICE).numpy()


FORMULATIONS = [("horizon", 0), ("split", 2)]


# ---------------------------------------------------------------------------------------------
# Closed forms
# ---------------------------------------------------------------------------------------------
PLANES = {
    "facing": ((0.0, 0.0, 1.0), (0.0, 0.0, -3.0)),
    "tilted": ((0.5, -0.6, 0.62), (0.0, 0.0, -3.0)),
    # A floor seen towards its vanishing line: depths from 1.4 to 137, grazing at the top.
    "grazing": ((0.0, 0.9, 0.3), (0.0, 0.0, -3.0)),
}


@pytest.mark.parametrize("plane", list(PLANES))
@pytest.mark.parametrize("formulation,normal_rays", FORMULATIONS)
@pytest.mark.parametrize("attenuation", ["quadratic", "linear", "none"])
@pytest.mark.parametrize("bias", [0.0, 30.0])
def test_open_plane_is_unoccluded(plane, formulation, normal_rays, attenuation, bias):
    n, p0 = PLANES[plane]
    gb, _ = planes_gbuffer(64, 48, [(n, p0, None)])
    mask = gb.mask.numpy()
    assert mask.mean() > 0.9
    for normals in ("gbuffer", "depth"):
        a = ao(gb, formulation=formulation, normal_rays=normal_rays, attenuation=attenuation,
               angle_bias=bias, normals=normals, directions=8, steps=8)
        assert np.all(np.abs(a[mask] - 1.0) < 1e-4), (normals, a[mask].min())
        assert np.all(a[~mask] == 1.0)


@pytest.mark.parametrize("formulation,normal_rays,tolerance", [("horizon", 0, 0.025), ("split", 1, 0.04)])
def test_corner_matches_half_disc(formulation, normal_rays, tolerance):
    """Floor at distance d < R from a wall: A = (1 + d/R) / 2 (uniform weighting, no falloff).

    Every floor row has one d, so the row mean over the central columns (far from the image
    sides) averages the noise. Measured: row errors up to 0.017 (horizon) and 0.028 (split), the
    largest in the first pixel rows at the crease and, for split, near d = R; a converged horizon
    estimator also counts rays that hit the wall beyond R, so it is not exact here.
    """
    gb, wall_distance, on_floor = corner_scene()
    radius = 1.0
    a = ao(gb, radius, formulation=formulation, normal_rays=normal_rays, directions=32, steps=32,
           angle_bias=0.0, attenuation="none", seed=1)
    cols = slice(40, 56)
    rows = [j for j in range(a.shape[0]) if on_floor[j, cols].all()]
    d = np.array([wall_distance[j, 48] for j in rows]) / radius
    measured = np.array([a[j, cols].mean() for j in rows])
    near = d < 0.98
    assert near.sum() >= 15
    err = measured[near] - (1 + d[near]) / 2
    assert np.max(np.abs(err)) < tolerance, err
    assert np.mean(np.abs(err)) < 0.5 * tolerance  # measured 0.008 (horizon), 0.011 (split)
    # Beyond R the wall is out of reach and the floor is an open plane: A = 1 (up to float32
    # rounding in the plane's own samples, as in test_open_plane_is_unoccluded).
    far = d > 1.05
    assert far.sum() >= 10
    assert np.all(a[[j for j, f in zip(rows, far) if f], cols] > 1 - 1e-4)


@pytest.mark.parametrize("formulation,normal_rays", FORMULATIONS)
def test_visibility_rises_towards_one_as_radius_shrinks(formulation, normal_rays):
    gb, _, _ = corner_scene()
    mask = gb.mask.numpy()
    means = [ao(gb, r, formulation=formulation, normal_rays=normal_rays, directions=8, steps=8)[mask].mean()
             for r in (2.0, 1.0, 0.5, 0.25, 0.1)]
    assert np.all(np.diff(means) > 0), means
    assert means[0] < 0.9
    # R = 0.02 projects to under a pixel (R * fx / z ~ 0.4): the early out gives exactly 1.
    assert np.all(ao(gb, 0.02, formulation=formulation, normal_rays=normal_rays) == 1.0)


def test_split_agrees_with_horizon_on_height_field():
    """Both estimate the uniform obscurance within R; measured mean difference <= 0.002 and pixel
    RMS ~0.01 (16 x 16, 4 normal rays) on three bump fields and two radii."""
    gb = height_field_scene()
    for attenuation in ("none", "quadratic"):
        common = dict(directions=16, steps=16, angle_bias=0.0, attenuation=attenuation)
        horizon = ao(gb, 0.5, formulation="horizon", **common)
        split = ao(gb, 0.5, formulation="split", normal_rays=4, **common)
        split_no_rays = ao(gb, 0.5, formulation="split", normal_rays=0, **common)
        assert 0.7 < horizon.mean() < 0.95  # clearly occluded, so agreement means something
        assert abs(split.mean() - horizon.mean()) < 0.01
        assert np.sqrt(np.mean((split - horizon) ** 2)) < 0.02
        # Normal rays only add occlusion to the same horizon component (same noise draws).
        assert np.all(split <= split_no_rays + 1e-6)
        assert split_no_rays.mean() - split.mean() > 0.001


# ---------------------------------------------------------------------------------------------
# Noise, degenerate settings, robustness
# ---------------------------------------------------------------------------------------------
@pytest.mark.parametrize("formulation,normal_rays", FORMULATIONS)
def test_seed_controls_the_noise(formulation, normal_rays):
    gb, _, _ = corner_scene(64, 48)
    mask = gb.mask.numpy()
    kw = dict(formulation=formulation, normal_rays=normal_rays, directions=4, steps=4)
    a0, a0_again, a1 = ao(gb, seed=0, **kw), ao(gb, seed=0, **kw), ao(gb, seed=7, **kw)
    np.testing.assert_array_equal(a0, a0_again)
    assert np.mean(np.abs(a0 - a1)[mask]) > 1e-3
    assert abs(a0[mask].mean() - a1[mask].mean()) < 0.01
    # Without jitter the seed plays no part.
    np.testing.assert_array_equal(ao(gb, seed=0, jitter=False, **kw), ao(gb, seed=7, jitter=False, **kw))


@pytest.mark.parametrize("formulation,normal_rays", FORMULATIONS)
def test_one_direction_one_step_is_valid(formulation, normal_rays):
    for gb in (corner_scene(64, 48)[0], height_field_scene(48, 48)):
        a = ao(gb, 1.0, formulation=formulation, normal_rays=normal_rays, directions=1, steps=1)
        assert np.all(np.isfinite(a)) and a.min() >= 0.0 and a.max() <= 1.0
        assert a.min() < 1.0  # it does see something


@pytest.mark.parametrize("formulation,normal_rays", FORMULATIONS)
def test_nan_and_inf_at_masked_pixels_are_never_read(formulation, normal_rays):
    gb, _, _ = corner_scene(64, 48)
    g = gb.numpy()
    mask = g["mask"].copy()
    mask[10:20, 20:40] = False
    mask[30:34, :] = False
    clean_depth = np.where(mask, g["depth"], 0.0)
    clean_normal = np.where(mask[..., None], g["normal"], 0.0)
    dirty_depth = clean_depth.copy()
    dirty_depth[~mask] = np.nan
    dirty_depth[10:20, 20:30] = np.inf
    dirty_depth[30:34, :8] = -np.inf
    dirty_normal = np.where(mask[..., None], g["normal"], np.nan)
    clean = make_gbuffer(clean_depth, clean_normal, mask, gb.intrinsics)
    dirty = make_gbuffer(dirty_depth, dirty_normal, mask, gb.intrinsics)
    for normals in ("gbuffer", "depth"):
        kw = dict(formulation=formulation, normal_rays=normal_rays, normals=normals, directions=6, steps=6)
        a_dirty = ao(dirty, **kw)
        assert np.all(np.isfinite(a_dirty))
        np.testing.assert_array_equal(a_dirty, ao(clean, **kw))
        assert np.all(a_dirty[~mask] == 1.0)
    result = hbao(dirty, params=HBAOParams(blur_radius=3), device=DEVICE)
    assert np.all(np.isfinite(result.blurred.numpy()))
    # With no radius and no scene width, the default comes from the covered pixels only.
    assert math.isfinite(result.radius) and result.radius > 0


def test_depth_normals_match_planes_and_stay_on_their_side_of_edges():
    n, p0 = PLANES["tilted"]
    gb, _ = planes_gbuffer(48, 48, [(n, p0, None)])
    reconstructed = depth_normals(gb, device=DEVICE).numpy()
    expected = np.asarray(n) / np.linalg.norm(n)
    assert np.max(np.abs(reconstructed - expected)) < 1e-3
    # Plate in front of a wall: the shorter difference never crosses the depth edge, so every
    # covered pixel, silhouette included, keeps the facing normal (0, 0, 1).
    gb, on_plate = plate_scene()
    mask = gb.mask.numpy()
    reconstructed = depth_normals(gb, device=DEVICE).numpy()
    assert np.max(np.abs(reconstructed[mask] - [0, 0, 1])) < 1e-4
    assert np.all(reconstructed[~mask] == 0.0)
    # A lone covered pixel has no neighbours: it falls back to the G-buffer normal.
    g = gb.numpy()
    lone = np.zeros_like(g["mask"])
    lone[5, 5] = True
    normal = np.zeros_like(g["normal"])
    normal[5, 5] = (0.6, 0.0, 0.8)
    lone_gb = make_gbuffer(g["depth"], normal, lone, gb.intrinsics)
    np.testing.assert_allclose(depth_normals(lone_gb, device=DEVICE).numpy()[5, 5], (0.6, 0.0, 0.8), atol=1e-6)


@pytest.mark.parametrize("formulation,normal_rays", FORMULATIONS)
def test_contrast_scales_occlusion(formulation, normal_rays):
    gb, _, _ = corner_scene(64, 48)
    kw = dict(formulation=formulation, normal_rays=normal_rays, directions=6, steps=6)
    plain, doubled = ao(gb, **kw), ao(gb, contrast=2.0, **kw)
    np.testing.assert_allclose(doubled, np.clip(1 - 2 * (1 - plain), 0, 1), atol=1e-5)
    assert doubled.min() < plain.min()


def test_cap_on_projected_radius_reduces_occlusion():
    gb, _, _ = corner_scene()
    mask = gb.mask.numpy()
    free = ao(gb, 1.0, directions=8, steps=8)
    capped = ao(gb, 1.0, directions=8, steps=8, max_radius_pixels=6.0)
    # Close to 1 pixel the cap leaves nothing to march: A = 1.
    assert np.all(ao(gb, 1.0, max_radius_pixels=0.5) == 1.0)
    assert capped[mask].mean() > free[mask].mean() + 0.02


# ---------------------------------------------------------------------------------------------
# hbao() and validation
# ---------------------------------------------------------------------------------------------
def test_hbao_result_radius_and_blur_switch():
    gb, _, _ = corner_scene(64, 48)
    params = HBAOParams(blur_radius=0, directions=4, steps=4)
    result = hbao(gb, params=params, device=DEVICE)
    assert isinstance(result, AOResult)
    # No scene width: a quarter of the largest covered view-space extent.
    points = gb.view_positions()[gb.mask.numpy()]
    assert result.radius == pytest.approx(0.25 * np.max(np.ptp(points, axis=0)), rel=1e-6)
    np.testing.assert_array_equal(result.blurred.numpy(), result.raw.numpy())
    assert result.blurred.ptr != result.raw.ptr
    np.testing.assert_array_equal(result.raw.numpy(), hbao_raw(gb, params, radius=result.radius).numpy())
    gb.scene_width = 8.0
    assert hbao(gb, params=params).radius == pytest.approx(2.0)
    assert hbao(gb, params=params.replace(radius=0.7)).radius == pytest.approx(0.7)
    timer = StageTimer(DEVICE)
    blurred = hbao(gb, params=params.replace(blur_radius=2), timer=timer).blurred.numpy()
    assert not np.array_equal(blurred, result.raw.numpy())
    assert set(timer.resolve()) == {"ao", "blur"}


def test_bad_input_raises_value_error():
    gb, _, _ = corner_scene(32, 32)
    with pytest.raises(ValueError, match="radius"):
        hbao_raw(gb, HBAOParams(), radius=-1.0)
    with pytest.raises(ValueError, match="radius"):
        hbao_raw(gb, HBAOParams(), radius=float("nan"))
    with pytest.raises(ValueError, match="params"):
        hbao_raw(gb, {"directions": 4})
    with pytest.raises(ValueError, match="gbuffer"):
        hbao_raw(np.zeros((4, 4)), HBAOParams())
    with pytest.raises(ValueError, match="camera"):
        hbao(gb, camera=Camera(width=64, height=64), params=HBAOParams())
    with pytest.raises(ValueError, match="device"):
        hbao_raw(gb, HBAOParams(), device="tpu:3")
