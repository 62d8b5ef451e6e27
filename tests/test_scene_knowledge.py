"""Scene knowledge as switches of the kernel family: the guard band the estimators read into, and
the depth layers an estimator reads with their back faces."""

import math

import numpy as np
import pytest

import hbao_warp as hw
from hbao_warp import Camera, HBAOParams
from hbao_warp.reference import reference_ao
from test_layers import slab_scene

DEVICE = "cpu"


def test_a_guard_band_changes_only_pixels_whose_steps_leave_the_viewport():
    """With the projected radius capped at 6 pixels, every step of a pixel 7 or more pixels inside
    the viewport lands inside it: those pixels are the same with and without a guard band (same
    noise, same texels; to float32 rounding, since the grown image's principal point is shifted),
    and pixels at the border see what lies beyond it."""
    scene = hw.builtin_scene("room")
    camera = hw.builtin_camera("room", 64, 48)
    base = HBAOParams(directions=6, steps=4, max_radius_pixels=6.0, angle_bias=0.0)
    plain = hw.hbao_raw(hw.rasterize(scene, camera, device=DEVICE), base, device=DEVICE).numpy()
    guarded_params = base.replace(guard_band=8)
    gb = hw.rasterize(scene, camera, device=DEVICE, **guarded_params.raster_options())
    assert gb.margin == 8
    guarded = hw.hbao_raw(gb, guarded_params, device=DEVICE).numpy()
    inner = (slice(7, -7), slice(7, -7))
    np.testing.assert_allclose(guarded[inner], plain[inner], rtol=0, atol=2e-5)
    border = np.ones(plain.shape, bool)
    border[inner] = False
    covered = gb.mask.numpy().astype(bool)
    # Off-screen walls, floor and ceiling occlude: the border can only get darker or stay.
    assert (guarded[border & covered] <= plain[border & covered] + 0.05).all()
    assert guarded[border & covered].mean() < plain[border & covered].mean() - 0.005


def test_a_guard_band_moves_the_border_towards_the_reference():
    scene = hw.builtin_scene("room")
    camera = hw.builtin_camera("room", 64, 48)
    params = HBAOParams(directions=8, steps=8, angle_bias=0.0, jitter=False)
    gb = hw.rasterize(scene, camera, device=DEVICE)
    ref = reference_ao(scene, camera, radius=params.resolve_radius(scene.width), samples=128, device=DEVICE,
                       gbuffer=gb)
    covered = gb.mask.numpy().astype(bool) & np.asarray(ref.mask, bool)
    border = np.zeros(covered.shape, bool)
    border[:4] = border[-4:] = True
    border[:, :4] = border[:, -4:] = True
    errors = {}
    for guard in (0, 16):
        p = params.replace(guard_band=guard)
        g = hw.rasterize(scene, camera, device=DEVICE, **p.raster_options())
        ao = hw.hbao_raw(g, p, device=DEVICE).numpy()
        errors[guard] = float(np.mean((ao - ref.visibility)[border & covered]))
    # One layer of the viewport alone: the border too bright; the guard band takes part of it away.
    assert errors[0] > 0.02
    assert errors[16] < errors[0] - 0.01


def slab_view():
    scene = slab_scene(0.25, 0.02, half=0.4)
    camera = Camera((0.0, 1.6, 1.6), (0.0, 0.0, 0.0), (0.0, 1.0, 0.0), 45.0, 48, 36, 0.5, 5.0)
    return scene, camera


def floor_beside(gb, camera, floor_from, limit):
    """Covered pixels of the floor (triangles from ``floor_from`` on) within ``limit`` of the
    vertical axis in x and z: the floor around a slab of the slab scene."""
    tri = gb.triangle_id.numpy()
    p = camera.to_world(gb.view_positions().reshape(-1, 3)).reshape(gb.view_positions().shape)
    floor = gb.mask.numpy().astype(bool) & (tri >= floor_from)
    return floor & (np.abs(p[..., 0]) < limit) & (np.abs(p[..., 2]) < limit)


# Each layered estimator with its one-layer counterpart: the bitmask of infinite thickness (the
# height field) and HBAO's horizon.
LAYERED = [("bitmask_layers", {"estimator": "bitmask", "thickness": 1e6}), ("horizon_layers", {})]


@pytest.mark.parametrize("estimator, one_layer", LAYERED)
def test_layers_let_light_under_a_thin_slab_as_the_reference_does(estimator, one_layer):
    """A 0.02-thick slab 0.25 over a floor: one depth layer closes the gap under the slab and is
    far too dark beside it; the layered estimators read the slab's back face and the floor below
    it. Consecutive samples of the slab join into one occluder, so the light under it is not
    overestimated either: the floor beside the slab comes within 0.02 of the reference on
    average (measured: bitmask 0.771 against 0.761; horizon 0.874 against 0.892, where one
    layer gives 0.667 and 0.767)."""
    scene, camera = slab_view()
    radius = 0.6
    base = HBAOParams(directions=8, steps=12, radius=radius, jitter=False, sectors=32, angle_bias=0.0)
    layered = base.replace(estimator=estimator, layers=3)
    gb = hw.rasterize(scene, camera, device=DEVICE, **layered.raster_options())
    ref = reference_ao(scene, camera, radius=radius, samples=256, device=DEVICE, gbuffer=gb,
                       **hw.params.reference_settings(estimator, layered))
    beside = floor_beside(gb, camera, 12, 0.6)
    assert beside.sum() > 20
    mine = hw.hbao_raw(gb, layered, device=DEVICE).numpy()
    solid = hw.hbao_raw(gb, base.replace(**one_layer), device=DEVICE).numpy()
    truth = np.asarray(ref.visibility)
    err = lambda a: float(np.sqrt(np.mean((a - truth)[beside] ** 2)))  # noqa: E731
    assert solid[beside].mean() < truth[beside].mean() - 0.09
    assert abs(mine[beside].mean() - truth[beside].mean()) < 0.02
    assert err(mine) < 0.04
    assert err(mine) < 0.35 * err(solid)


@pytest.mark.parametrize("estimator, one_layer, tolerance, one_off", [
    (LAYERED[0][0], LAYERED[0][1], 0.045, 0.12), (LAYERED[1][0], LAYERED[1][1], 0.012, 0.03)])
def test_two_layers_see_the_floor_under_a_table_top(estimator, one_layer, tolerance, one_off):
    """A 0.05-thick table top 0.4 over the floor, seen from high up, hides the floor under it
    from the camera. Around the table, one layer takes the top for a solid block down to the
    floor; the second layer holds the floor beneath it, and the floor's mean visibility comes
    within ``tolerance`` of the reference, where one layer misses it by more than ``one_off``
    (measured: bitmask 0.888 and 0.700 against 0.849, horizon 0.980 and 0.937 against 0.974).
    The bitmask keeps an excess: each texel knows the table's faces along its own view ray
    only, so the wedge between the table's edge and the first texel's ray lets light through."""
    scene = slab_scene(0.4, 0.05, half=0.35)
    camera = Camera((0.0, 2.4, 1.4), (0.0, 0.0, 0.0), (0.0, 1.0, 0.0), 45.0, 48, 36, 0.5, 6.0)
    radius = 0.5
    base = HBAOParams(directions=8, steps=12, radius=radius, jitter=False, angle_bias=0.0)
    layered = base.replace(estimator=estimator, layers=2)
    gb = hw.rasterize(scene, camera, device=DEVICE, **layered.raster_options())
    hidden = gb.layers.front_depth.numpy()[1] > 0
    assert hidden.sum() > 20  # the floor under the table is in the second layer only
    ref = reference_ao(scene, camera, radius=radius, samples=256, device=DEVICE, gbuffer=gb,
                       **hw.params.reference_settings(estimator, layered))
    around = floor_beside(gb, camera, 12, 0.55)
    assert around.sum() > 20
    truth = np.asarray(ref.visibility)[around].mean()
    two = hw.hbao_raw(gb, layered, device=DEVICE).numpy()[around].mean()
    one = hw.hbao_raw(gb, base.replace(**one_layer), device=DEVICE).numpy()[around].mean()
    assert abs(two - truth) < tolerance, (two, truth)
    assert abs(one - truth) > one_off, (one, truth)


@pytest.mark.parametrize("estimator", ["bitmask_layers", "horizon_layers"])
def test_an_open_plane_stays_exactly_open_with_every_option_on(estimator):
    """The plane filling the view, rasterised with a guard band and three layers (it has no back
    face: solid to the far plane), with a thickness set and the angle bias at 0: visibility 1
    (exactly for the bitmask's sectors; to float32 rounding of the horizon's sines)."""
    scene = hw.builtin_scene("plane")
    camera = Camera((0.0, 1.2, 0.3), (0.0, 0.0, 0.0), (0.0, 1.0, 0.0), 40.0, 40, 30, 0.1, 5.0)
    params = HBAOParams(estimator=estimator, layers=3, guard_band=6, thickness=0.05, directions=8, steps=8,
                        radius=0.5, angle_bias=0.0)
    gb = hw.rasterize(scene, camera, device=DEVICE, **params.raster_options())
    mask = gb.mask.numpy().astype(bool)
    assert mask.all()
    a = hw.hbao_raw(gb, params, device=DEVICE).numpy()
    if estimator == "bitmask_layers":
        assert np.all(a == 1.0), a.min()
    else:
        assert np.all(np.abs(a - 1.0) < 1e-5), a.min()


def wall_outside_view():
    """A floor seen from straight above and a wall (a box 1 high) standing just beyond the
    viewport's right edge: every pixel is floor, and the wall is off screen."""
    from hbao_warp import Scene
    from hbao_warp.scene import _box, _merge, _quad

    points, faces = _merge([_quad((-3, 0, -3), (0, 0, 6), (6, 0, 0)), _box((1.5, 0.0, -2.0), (1.7, 1.0, 2.0))])
    scene = Scene(points.astype(np.float32), faces.astype(np.int32), "wall")
    camera = Camera((0.0, 3.0, 0.0), (0.0, 0.0, 0.0), (0.0, 0.0, -1.0), 40.0, 48, 36, 0.5, 6.0)
    return scene, camera


@pytest.mark.parametrize("estimator, layers", [("hbao", 1), ("horizon_layers", 2), ("bitmask_layers", 2)])
def test_the_guard_band_recovers_a_wall_just_outside_the_viewport(estimator, layers):
    """Without a guard band the edge columns see no wall (visibility 1, the reference about
    0.69); with one they are what a camera 16 pixels wider on every side, which sees the wall,
    gives there (measured: the same to the bit), and what is left against the reference is the
    estimator's own error at the wall's foot, under a third of the error the band removes."""
    scene, camera = wall_outside_view()
    radius, m = 0.6, 16
    base = HBAOParams(estimator=estimator, layers=layers, directions=8, steps=8, radius=radius, jitter=False,
                      angle_bias=0.0)
    plain = hw.rasterize(scene, camera, device=DEVICE, **base.raster_options())
    assert plain.mask.numpy().all() and (plain.triangle_id.numpy() < 2).all()  # only floor on screen
    ref = reference_ao(scene, camera, radius=radius, samples=256, device=DEVICE, gbuffer=plain,
                       **hw.params.reference_settings(estimator, base))
    edge = np.zeros((camera.height, camera.width), bool)
    edge[:, -3:] = True
    truth = np.asarray(ref.visibility)[edge].mean()
    assert truth < 0.75  # the wall occludes the edge columns
    without = hw.hbao_raw(plain, base, device=DEVICE).numpy()
    guarded = base.replace(guard_band=m)
    with_band = hw.hbao_raw(hw.rasterize(scene, camera, device=DEVICE, **guarded.raster_options()), guarded,
                            device=DEVICE).numpy()
    fov = 2.0 * math.degrees(math.atan((camera.height + 2 * m) / (2.0 * camera.focal_px)))
    wide = Camera(camera.eye, camera.target, camera.up, fov, camera.width + 2 * m, camera.height + 2 * m,
                  camera.near, camera.far)
    seen = hw.hbao_raw(hw.rasterize(scene, wide, device=DEVICE, **base.raster_options()), base, device=DEVICE).numpy()
    np.testing.assert_allclose(with_band, seen[m:-m, m:-m], rtol=0, atol=2e-5)
    assert np.all(without[edge] == 1.0)
    assert abs(with_band[edge].mean() - truth) < 0.3 * (1.0 - truth)


def test_one_open_layer_is_the_bitmask_of_infinite_thickness():
    """On a height field seen from above nothing lies behind the first surface: the layered
    bitmask equals the bitmask whose thickness reaches the far plane."""
    scene = hw.builtin_scene("terrain")
    camera = hw.builtin_camera("terrain", 48, 36)
    p = HBAOParams(directions=6, steps=6, jitter=False)
    gb = hw.rasterize(scene, camera, device=DEVICE, layers=2)
    layered = hw.hbao_raw(gb, p.replace(estimator="bitmask_layers", layers=2), device=DEVICE).numpy()
    solid = hw.hbao_raw(gb, p.replace(estimator="bitmask", thickness=1e7), device=DEVICE).numpy()
    assert np.mean(np.abs(layered - solid)) < 2e-3
    assert layered.min() < 0.95


def test_missing_scene_knowledge_is_named():
    scene = hw.builtin_scene("courtyard")
    camera = hw.builtin_camera("courtyard", 32, 24)
    gb = hw.rasterize(scene, camera, device=DEVICE)
    with pytest.raises(ValueError, match="guard_band=4 needs a G-buffer rasterised with that guard band"):
        hw.hbao_raw(gb, HBAOParams(guard_band=4), device=DEVICE)
    with pytest.raises(ValueError, match="'bitmask_layers' reads 2 depth layers; the G-buffer has 1"):
        hw.hbao_raw(gb, HBAOParams(estimator="bitmask_layers", layers=2), device=DEVICE)
    with pytest.raises(ValueError, match="layers must be in \\[2, 8\\]"):
        HBAOParams(estimator="bitmask_layers")
    with pytest.raises(ValueError, match="guard_band needs the exact kernels"):
        HBAOParams(guard_band=8, fast_math=True)
    for bad in (-1, 1.5, True, "8"):
        with pytest.raises(ValueError, match="guard_band"):
            HBAOParams(guard_band=bad)


def test_render_rasterises_the_knowledge_its_parameters_ask_for():
    scene = hw.builtin_scene("room")
    camera = hw.builtin_camera("room", 32, 24)
    params = HBAOParams(estimator="bitmask_layers", layers=2, guard_band=4, blur_radius=0)
    result = hw.render(scene, camera, params, device=DEVICE)
    gb = hw.rasterize(scene, camera, device=DEVICE, **params.raster_options())
    np.testing.assert_array_equal(result.ao_raw, hw.hbao_raw(gb, params, device=DEVICE).numpy())
