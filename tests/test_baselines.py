"""GTAO, the visibility bitmask and Shanmugam-Okan against closed forms, the ray tracer and HBAO.

Analytic G-buffers come from tests/test_ao.py (ray-plane intersections in numpy); the thin-slab
and "thin" scenes are rasterised and scored against the ray-traced reference.
"""

import math

import numpy as np
import pytest

from hbao_warp import Camera, HBAOParams, builtin_camera, builtin_scene
from hbao_warp.ao import hbao_raw
from hbao_warp.ao import bent_normals, estimate, gtao
from hbao_warp.ao.kernels import THICKNESS_FRACTION, bitmask_thickness
from hbao_warp.params import reference_settings, weighting_of

MAX_SECTORS = 32
from hbao_warp.raster import rasterize
from hbao_warp.reference import reference_ao
from hbao_warp.scene import _box, _quad, _scene

from test_ao import PLANES, corner_scene, make_gbuffer, planes_gbuffer

DEVICE = "cpu"
BASELINES = [("gtao", {}), ("bitmask", {}), ("bitmask", {"sector_weighting": "uniform"}), ("ssao_so", {})]


def run(gb, estimator, radius=1.0, extras=None, **kw):
    return estimate(gb, HBAOParams(**kw, **(extras or {})), estimator, radius=radius, device=DEVICE).numpy()


# ---------------------------------------------------------------------------------------------
# Closed forms of the right-angle corner (floor point at distance d from a wall, no falloff)
# ---------------------------------------------------------------------------------------------
def corner_cosine_visibility(x):
    """Cosine-weighted visibility at d = x R: the wall within R is a half-disc of radius
    sqrt(R^2 - d^2), and its projected solid angle over pi is (acos x - x sqrt(1 - x^2)) / pi.
    (1/2 occluded as R -> infinity, since the wall plane halves the projected disc.)"""
    x = np.minimum(np.asarray(x, float), 1.0)
    return 1.0 - (np.arccos(x) - x * np.sqrt(1.0 - x * x)) / np.pi


def half_disc_moments(d, radius, n=1500):
    """Numerical integrals over the wall's half-disc within ``radius`` of a floor point at distance
    ``d``: (1/pi) int cos dw (the cosine-weighted occlusion), and the cosine-weighted moments of the
    occluded directions along the floor normal and along the direction to the wall.

    A wall point at height y and lateral offset z lies at D = sqrt(d^2 + y^2 + z^2) and subtends
    dw = d dA / D^3; its direction has cosine y / D with the floor normal and d / D with the wall's.
    Polar coordinates (s, psi) on the wall, y = s sin psi, midpoint rule.
    """
    rho = math.sqrt(max(radius * radius - d * d, 0.0))
    s = (np.arange(n) + 0.5) / n * rho
    psi = (np.arange(n) + 0.5) / n * np.pi
    s, psi = np.meshgrid(s, psi)
    y = s * np.sin(psi)
    dist = np.sqrt(d * d + s * s)
    dw = (rho / n) * (np.pi / n) * s * d / dist**3
    cos_n = y / dist
    return (cos_n * dw).sum() / np.pi, (cos_n * cos_n * dw).sum(), (cos_n * (d / dist) * dw).sum()


def corner_rows(on_floor, wall_distance, cols=slice(40, 56)):
    """Floor rows over the central columns (far from the image sides) and their wall distance."""
    rows = [j for j in range(on_floor.shape[0]) if on_floor[j, cols].all()]
    return rows, np.array([wall_distance[j, 48] for j in rows]), cols


def test_corner_cosine_closed_form_matches_numerical_integration():
    for x in (0.05, 0.3, 0.6, 0.95):
        occluded, _, _ = half_disc_moments(x, 1.0)
        assert corner_cosine_visibility(x) == pytest.approx(1.0 - occluded, abs=2e-4)
    assert corner_cosine_visibility(1e-9) == pytest.approx(0.5, abs=1e-6)  # R -> infinity
    assert corner_cosine_visibility(1.0) == 1.0


# ---------------------------------------------------------------------------------------------
# Open planes
# ---------------------------------------------------------------------------------------------
@pytest.mark.parametrize("plane", list(PLANES))
@pytest.mark.parametrize("estimator,extras", BASELINES)
def test_open_plane_is_unoccluded(plane, estimator, extras):
    n, p0 = PLANES[plane]
    gb, _ = planes_gbuffer(64, 48, [(n, p0, None)])
    mask = gb.mask.numpy()
    assert mask.mean() > 0.9
    for attenuation in ("quadratic", "none"):
        for normals in ("gbuffer", "depth"):
            a = run(gb, estimator, extras=extras, attenuation=attenuation, normals=normals, directions=4, steps=6)
            assert np.all(np.abs(a[mask] - 1.0) < 1e-4), (attenuation, normals, a[mask].min())
            assert np.all(a[~mask] == 1.0)


def test_gtao_bent_normal_of_open_plane_is_the_normal():
    for plane in PLANES.values():
        gb, _ = planes_gbuffer(64, 48, [(*plane, None)])
        mask = gb.mask.numpy()
        bent = bent_normals(gb, HBAOParams(directions=4, steps=4), radius=1.0, device=DEVICE).numpy()
        cos = np.sum(bent * gb.normal.numpy(), axis=-1)
        # Slices evenly spaced around V integrate the open hemisphere's moment exactly by symmetry:
        # measured within 0.03 degrees (float32).
        assert np.all(cos[mask] > math.cos(math.radians(0.1)))
        assert np.all(bent[~mask] == 0.0)


# ---------------------------------------------------------------------------------------------
# GTAO in the corner
# ---------------------------------------------------------------------------------------------
def test_gtao_converges_to_the_cosine_closed_form_in_the_corner():
    """32 slices x 32 steps, no falloff, R = 1: measured row errors up to 0.022 (in the first rows at
    the crease, where the horizon also counts wall directions hit only beyond R) and 0.006 on
    average. With 8 x 8 the coarse steps miss the horizon and the mean error is 0.03."""
    gb, wall_distance, on_floor = corner_scene()
    a = run(gb, "gtao", directions=32, steps=32, attenuation="none", seed=1)
    rows, d, cols = corner_rows(on_floor, wall_distance)
    measured = np.array([a[j, cols].mean() for j in rows])
    near = d < 0.98
    assert near.sum() >= 15
    err = measured[near] - corner_cosine_visibility(d[near])
    assert np.max(np.abs(err)) < 0.03, err
    assert np.mean(np.abs(err)) < 0.01
    coarse = run(gb, "gtao", directions=8, steps=8, attenuation="none", seed=1)
    coarse_err = np.array([coarse[j, cols].mean() for j in rows])[near] - corner_cosine_visibility(d[near])
    assert np.mean(np.abs(err)) < 0.5 * np.mean(np.abs(coarse_err))  # converging with samples
    far = d > 1.05
    assert far.sum() >= 10
    assert np.all(a[[j for j, f in zip(rows, far) if f], cols] > 1 - 1e-4)


def test_gtao_bent_normal_turns_away_from_the_wall():
    """The cosine-weighted mean free direction tilts from the floor normal towards the wall's
    normal; at d << R by atan(2 / pi) = 32.5 degrees. Measured against the half-disc integral:
    within 1.3 degrees (GTAO's horizon also hides the wall beyond R, so it tilts a little more)."""
    gb, wall_distance, on_floor = corner_scene()
    s = 1 / math.sqrt(2)
    floor_n, wall_n = np.array([0, s, s]), np.array([0, -s, s])
    _, bent = gtao(gb, HBAOParams(directions=32, steps=32, attenuation="none", seed=1), radius=1.0, device=DEVICE)
    bent = bent.numpy()
    rows, d, cols = corner_rows(on_floor, wall_distance)
    checked = 0
    for j, dj in zip(rows, d):
        b = bent[j, cols].mean(axis=0)
        tilt = math.degrees(math.atan2(b @ wall_n, b @ floor_n))
        if dj < 0.9:
            _, occluded_n, occluded_wall = half_disc_moments(dj, 1.0, n=400)
            expected = math.degrees(math.atan2(occluded_wall, 2 * math.pi / 3 - occluded_n))
            assert tilt == pytest.approx(expected, abs=1.5), dj
            checked += 1
        elif dj > 1.05:
            assert abs(tilt) < 0.1
    assert checked >= 15
    assert math.degrees(math.atan(2 / math.pi)) == pytest.approx(32.48, abs=0.01)


def test_gtao_falloff_and_multibounce():
    gb, _, _ = corner_scene(64, 48)
    mask = gb.mask.numpy()
    kw = dict(directions=6, steps=6)
    none = run(gb, "gtao", attenuation="none", **kw)
    quadratic = run(gb, "gtao", attenuation="quadratic", **kw)
    linear = run(gb, "gtao", attenuation="linear", **kw)
    # The falloff blends each sample's horizon towards the tangent, so it can only open the view.
    assert np.all(quadratic >= none - 1e-6) and np.all(linear >= none - 1e-6)
    assert quadratic[mask].mean() > none[mask].mean() + 0.02
    # XeGTAO's ramp over the whole radius is the linear W.
    ramp = run(gb, "gtao", attenuation="quadratic", extras={"falloff_range": 1.0}, **kw)
    np.testing.assert_allclose(ramp, linear, atol=1e-6)
    ramp_short = run(gb, "gtao", attenuation="quadratic", extras={"falloff_range": 0.3}, **kw)
    assert none[mask].mean() < ramp_short[mask].mean() < linear[mask].mean()

    # Multi-bounce: the published cubic in the albedo, never below the single-bounce value.
    def fit(x, albedo):
        a, b, c = 2.0404 * albedo - 0.3324, -4.7951 * albedo + 0.6417, 2.7552 * albedo + 0.6903
        return np.maximum(x, ((x * a + b) * x + c) * x)

    previous = none
    for albedo in (0.0, 0.5, 0.9):
        bounced = run(gb, "gtao", attenuation="none", extras={"multibounce_albedo": albedo}, **kw)
        np.testing.assert_allclose(bounced, np.clip(fit(none, albedo), 0, 1), atol=2e-6)
        assert np.all(bounced >= previous - 1e-6)
        previous = bounced
    assert previous[mask].mean() > none[mask].mean() + 0.05
    assert np.all(previous[~mask] == 1.0)


# ---------------------------------------------------------------------------------------------
# Bitmask
# ---------------------------------------------------------------------------------------------
def test_thick_bitmask_is_the_horizon_integral():
    """With a thickness far beyond R every sample occludes from its front face to the tangent: the
    bitmask is GTAO without falloff (cosine sectors) up to the sector rounding (measured mean
    difference 5e-4, max 0.03 on single pixels), and in the corner both weightings converge to
    their closed forms (measured max row error 0.022 cosine, 0.016 uniform)."""
    gb, wall_distance, on_floor = corner_scene()
    mask = gb.mask.numpy()
    kw = dict(directions=32, steps=32, attenuation="none", seed=1)
    thick = {"thickness": 100.0}
    cosine = run(gb, "bitmask", extras=thick, **kw)
    uniform = run(gb, "bitmask", extras={**thick, "sector_weighting": "uniform"}, **kw)
    horizon = run(gb, "gtao", **kw)
    diff = (cosine - horizon)[mask]
    assert abs(diff.mean()) < 0.003 and np.max(np.abs(diff)) < 0.06
    rows, d, cols = corner_rows(on_floor, wall_distance)
    near = d < 0.98
    for a, closed in ((cosine, corner_cosine_visibility(d)), (uniform, (1 + d) / 2)):
        err = np.array([a[j, cols].mean() for j in rows])[near] - closed[near]
        assert np.max(np.abs(err)) < 0.03 and np.mean(np.abs(err)) < 0.01, err


def test_bitmask_sectors_quantise_each_slice():
    """One uniform sector per slice: each slice is either free or occluded, so with 4 slices of
    equal weight A takes only the values k / 4; more sectors resolve more."""
    gb, _, _ = corner_scene(64, 48)
    mask = gb.mask.numpy()
    kw = dict(directions=4, steps=8, jitter=False)
    one = run(gb, "bitmask", extras={"sectors": 1, "sector_weighting": "uniform"}, **kw)
    assert np.allclose(one * 4, np.round(one * 4), atol=1e-5)
    assert len(np.unique(np.round(one[mask] * 4))) >= 2
    full = run(gb, "bitmask", extras={"sectors": MAX_SECTORS, "sector_weighting": "uniform"}, **kw)
    assert len(np.unique(np.round(full[mask], 4))) > 20


def slab_scene():
    """A plate 0.02 thick floating 0.25 above a floor (R = 0.5), seen from above and in front."""
    scene = _scene("slab", [_quad((-2, 0, -2), (0, 0, 4), (4, 0, 0)), _box((-0.4, 0.25, -0.4), (0.4, 0.27, 0.4))])
    camera = Camera((0.0, 1.5, 2.2), (0.0, 0.1, -0.2), (0, 1, 0), 40.0, 64, 48, 0.5, 10.0)
    gb = rasterize(scene, camera, device=DEVICE)
    points = camera.to_world(gb.view_positions().reshape(-1, 3)).reshape(gb.height, gb.width, 3)
    gap = np.hypot(np.maximum(np.abs(points[..., 0]) - 0.4, 0), np.maximum(np.abs(points[..., 2]) - 0.4, 0))
    tri = gb.triangle_id.numpy()
    near_floor = (tri >= 0) & (tri < 2) & (gap < 0.25)  # floor within 0.25 of the plate's footprint
    return scene, camera, gb, near_floor


def test_bitmask_lets_light_through_behind_a_thin_slab():
    """Floor points around and behind the plate: the depth buffer holds only the plate's top, and a
    height field makes it a solid block down to the floor. Measured mean errors there (16 x 16, no
    falloff): HBAO -0.149 and GTAO -0.101, the bitmask with its default thickness (0.25 R, six
    times the plate's) -0.027 (both weightings)."""
    scene, camera, gb, near_floor = slab_scene()
    radius = 0.5
    assert near_floor.sum() > 300
    ref = {w: reference_ao(scene, camera, radius, weighting=w, attenuation="none", samples=256, gbuffer=gb,
                           device=DEVICE, sampler="stratified").visibility for w in ("uniform", "cosine")}
    kw = dict(directions=16, steps=16, attenuation="none", angle_bias=0.0)
    hbao = run(gb, "horizon", radius, **kw)
    horizon_gtao = run(gb, "gtao", radius, **kw)
    bitmask = run(gb, "bitmask", radius, **kw)
    bitmask_uniform = run(gb, "bitmask", radius, extras={"sector_weighting": "uniform"}, **kw)

    def bias(a, weighting):
        return float((a - ref[weighting])[near_floor].mean())

    assert bias(hbao, "uniform") < -0.1
    assert bias(horizon_gtao, "cosine") < -0.07
    assert abs(bias(bitmask_uniform, "uniform")) < 0.04
    assert abs(bias(bitmask, "cosine")) < 0.04
    assert bitmask_uniform[near_floor].mean() > hbao[near_floor].mean() + 0.08
    assert bitmask[near_floor].mean() > horizon_gtao[near_floor].mean() + 0.05
    # Thinner still, closer to the plate's own thickness along the view rays: less occlusion.
    thin = run(gb, "bitmask", radius, extras={"thickness": 0.05}, **kw)
    assert thin[near_floor].mean() > bitmask[near_floor].mean() + 0.02
    assert bitmask_thickness(radius) == pytest.approx(THICKNESS_FRACTION * radius)


def test_thin_scene_shows_the_height_field_over_occlusion():
    """The builtin "thin" scene (rails, leaves, a floating plate over a grazing floor): GTAO reads
    the thin occluders as solid and over-occludes; the bitmask halves its error (measured at
    96 x 64, 8 x 16: GTAO bias -0.083, RMSE 0.200; bitmask bias -0.015, RMSE 0.096)."""
    scene = builtin_scene("thin")
    camera = builtin_camera("thin", 96, 64)
    gb = rasterize(scene, camera, device=DEVICE)
    mask = gb.mask.numpy()
    radius = 0.25 * scene.width
    ref = reference_ao(scene, camera, radius, weighting="cosine", attenuation="none", samples=128, gbuffer=gb,
                       device=DEVICE, sampler="stratified").visibility
    kw = dict(directions=8, steps=16, attenuation="none")
    rmse = {est: float(np.sqrt(np.mean((run(gb, est, radius, **kw) - ref)[mask] ** 2))) for est in ("gtao", "bitmask")}
    bias_gtao = float((run(gb, "gtao", radius, **kw) - ref)[mask].mean())
    assert bias_gtao < -0.03
    assert rmse["bitmask"] < 0.7 * rmse["gtao"], rmse


# ---------------------------------------------------------------------------------------------
# Shanmugam-Okan
# ---------------------------------------------------------------------------------------------
def test_ssao_so_over_occludes_where_spheres_overlap():
    """Near the crease the wall is seen edge-on from the floor point: its spheres overlap in the
    point's view and each still counts its full cross-section, so the sum exceeds the wall's true
    form factor by about D / d (distance to the wall point over distance to the wall). Measured at
    32 x 32: S-O 0.52 below the cosine closed form at d = 0.03 R and 0.22 below at d = 0.2 R, while
    GTAO (cosine) and HBAO (uniform, against (1 + d/R) / 2) stay within 0.022. Where the wall
    faces the point (d > 0.5 R) S-O is within 0.015."""
    gb, wall_distance, on_floor = corner_scene()
    kw = dict(directions=32, steps=32, attenuation="none", angle_bias=0.0, seed=1)
    so = run(gb, "ssao_so", **kw)
    gt = run(gb, "gtao", **kw)
    hb = run(gb, "horizon", **kw)
    rows, d, cols = corner_rows(on_floor, wall_distance)

    def row_means(a):
        return np.array([a[j, cols].mean() for j in rows])

    crease = d < 0.3
    facing = (d > 0.5) & (d < 0.95)
    assert crease.sum() >= 4 and facing.sum() >= 4
    so_err = row_means(so) - corner_cosine_visibility(d)
    assert np.all(so_err[crease] < -0.1), so_err[crease]
    assert so_err[crease].mean() < -0.2
    assert np.max(np.abs(so_err[facing])) < 0.03
    assert np.max(np.abs(row_means(gt)[crease] - corner_cosine_visibility(d[crease]))) < 0.03
    assert np.max(np.abs(row_means(hb)[crease] - (1 + d[crease]) / 2)) < 0.03


# ---------------------------------------------------------------------------------------------
# Shared behaviour: dispatch, noise, radius, robustness, validation
# ---------------------------------------------------------------------------------------------
def test_estimate_dispatches_hbao_and_names_the_weighting():
    gb, _, _ = corner_scene(48, 32)
    params = HBAOParams(directions=4, steps=4, formulation="split")
    for name, formulation in (("hbao", "split"), ("horizon", "horizon"), ("split", "split")):
        expected = hbao_raw(gb, params.replace(formulation=formulation), radius=1.0, device=DEVICE).numpy()
        np.testing.assert_array_equal(estimate(gb, params, name, radius=1.0, device=DEVICE).numpy(), expected)
    weightings = {"hbao": "uniform", "horizon": "uniform", "split": "uniform", "gtao": "cosine",
                  "bitmask": "cosine", "ssao_so": "cosine"}
    assert {name: weighting_of(name) for name in weightings} == weightings
    assert weighting_of("bitmask", "uniform") == "uniform"
    params = HBAOParams(attenuation="quadratic")
    assert reference_settings("gtao", params) == {"weighting": "cosine", "attenuation": "quadratic"}
    assert reference_settings("bitmask", params) == {"weighting": "cosine", "attenuation": "none"}
    assert reference_settings("bitmask", params, "uniform") == {"weighting": "uniform", "attenuation": "none"}
    assert reference_settings("ssao_so", params) == {"weighting": "cosine", "attenuation": "quadratic"}
    assert reference_settings("split", params) == {"weighting": "uniform", "attenuation": "quadratic"}
    # GTAO's visibility is the same launch as its bent normals.
    np.testing.assert_array_equal(gtao(gb, HBAOParams(), radius=1.0, device=DEVICE)[0].numpy(),
                                  run(gb, "gtao", 1.0))


@pytest.mark.parametrize("estimator,extras", BASELINES)
def test_seed_controls_the_noise(estimator, extras):
    gb, _, _ = corner_scene(64, 48)
    mask = gb.mask.numpy()
    kw = dict(directions=3, steps=4)
    a0, a0_again = run(gb, estimator, extras=extras, seed=0, **kw), run(gb, estimator, extras=extras, seed=0, **kw)
    a1 = run(gb, estimator, extras=extras, seed=7, **kw)
    np.testing.assert_array_equal(a0, a0_again)
    assert np.mean(np.abs(a0 - a1)[mask]) > 1e-3
    assert abs(a0[mask].mean() - a1[mask].mean()) < 0.02
    fixed = [run(gb, estimator, extras=extras, seed=s, jitter=False, **kw) for s in (0, 7)]
    np.testing.assert_array_equal(fixed[0], fixed[1])


@pytest.mark.parametrize("estimator,extras", BASELINES)
def test_radius_limits(estimator, extras):
    gb, _, _ = corner_scene(64, 48)
    mask = gb.mask.numpy()
    kw = dict(directions=6, steps=6, attenuation="none")
    means = [run(gb, estimator, r, extras=extras, **kw)[mask].mean() for r in (2.0, 1.0, 0.5, 0.2)]
    assert np.all(np.diff(means) > 0), means
    assert means[0] < 0.9
    # Under a pixel (R fx / z ~ 0.4) nothing is marched; a 0.5 px cap does the same.
    assert np.all(run(gb, estimator, 0.02, extras=extras) == 1.0)
    assert np.all(run(gb, estimator, 1.0, extras=extras, max_radius_pixels=0.5) == 1.0)
    capped = run(gb, estimator, 1.0, extras=extras, max_radius_pixels=6.0, **kw)
    assert capped[mask].mean() > means[1] + 0.01


@pytest.mark.parametrize("estimator,extras", BASELINES)
def test_nan_and_inf_at_masked_pixels_are_never_read(estimator, extras):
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
    dirty_normal = np.where(mask[..., None], g["normal"], np.nan)
    clean = make_gbuffer(clean_depth, clean_normal, mask, gb.intrinsics)
    dirty = make_gbuffer(dirty_depth, dirty_normal, mask, gb.intrinsics)
    for normals in ("gbuffer", "depth"):
        a = run(dirty, estimator, extras=extras, normals=normals, directions=4, steps=6)
        assert np.all(np.isfinite(a)) and a.min() >= 0.0 and a.min() < 1.0
        np.testing.assert_array_equal(a, run(clean, estimator, extras=extras, normals=normals, directions=4, steps=6))
        assert np.all(a[~mask] == 1.0)
    bent = bent_normals(dirty, HBAOParams(directions=4, steps=6), radius=1.0, device=DEVICE).numpy()
    assert np.all(np.isfinite(bent))
    np.testing.assert_allclose(np.linalg.norm(bent[mask], axis=-1), 1.0, atol=1e-5)


@pytest.mark.parametrize("estimator,extras", BASELINES)
def test_one_direction_one_step_is_valid(estimator, extras):
    gb, _, _ = corner_scene(64, 48)
    a = run(gb, estimator, extras=extras, directions=1, steps=1)
    assert np.all(np.isfinite(a)) and a.min() >= 0.0 and a.max() <= 1.0
    assert a.min() < 1.0


def test_bad_input_raises_value_error():
    gb, _, _ = corner_scene(32, 32)
    params = HBAOParams()
    cases = [
        (dict(estimator="ssao"), "estimator"),
        (dict(estimator="bitmask", thickness=0.0), "thickness"),
        (dict(estimator="bitmask", thickness=float("inf")), "thickness"),
        (dict(estimator="bitmask", sectors=0), "sectors"),
        (dict(estimator="bitmask", sectors=33), "sectors"),
        (dict(estimator="bitmask", sectors=True), "sectors"),
        (dict(estimator="bitmask", sector_weighting="angle"), "sector_weighting"),
        (dict(estimator="gtao", multibounce_albedo=1.5), "multibounce_albedo"),
        (dict(estimator="gtao", falloff_range=0.0), "falloff_range"),
        (dict(estimator="gtao", radius=-1.0), "radius"),
        (dict(estimator="ssao_so", device="tpu:3"), "device"),
    ]
    call = ("radius", "device")
    for kw, name in cases:
        with pytest.raises(ValueError, match=name):
            settings = {k: v for k, v in kw.items() if k not in call}
            estimate(gb, params.replace(**settings), **{k: v for k, v in kw.items() if k in call})
    with pytest.raises(ValueError, match="params"):
        estimate(gb, {"directions": 4}, "gtao")
    with pytest.raises(ValueError, match="gbuffer"):
        estimate(np.zeros((4, 4)), params, "bitmask")
    with pytest.raises(ValueError, match="estimator"):
        weighting_of("hbao+")
    # The options are checked for every estimator, also where they play no part.
    with pytest.raises(ValueError, match="sectors"):
        estimate(gb, params.replace(sectors=64), "gtao")
