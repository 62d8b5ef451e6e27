"""Scene knowledge as switches of the kernel family: the guard band the estimators read into, and
the depth layers an estimator reads with their back faces."""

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


def test_layers_let_light_under_a_thin_slab_as_the_reference_does():
    """A 0.02-thick slab 0.25 over a floor: one depth layer (the bitmask with an infinite
    thickness) closes the gap under the slab and is far too dark beside it; the layered bitmask
    reads the slab's back face and lets the light under it through. (It overshoots: a thin
    occluder's samples each occlude only its own thickness, with gaps between the steps.)"""
    scene, camera = slab_view()
    radius = 0.6
    base = HBAOParams(directions=8, steps=12, radius=radius, jitter=False, sectors=32)
    layered = base.replace(estimator="bitmask_layers", layers=3)
    gb = hw.rasterize(scene, camera, device=DEVICE, **layered.raster_options())
    ref = reference_ao(scene, camera, radius=radius, samples=256, device=DEVICE, gbuffer=gb,
                       **hw.params.reference_settings("bitmask_layers", layered))
    tri = gb.triangle_id.numpy()
    p = camera.to_world(gb.view_positions().reshape(-1, 3)).reshape(gb.view_positions().shape)
    floor = gb.mask.numpy().astype(bool) & (tri >= 12)
    beside = floor & (np.abs(p[..., 0]) < 0.6) & (np.abs(p[..., 2]) < 0.6)
    assert beside.sum() > 20
    mine = hw.hbao_raw(gb, layered, device=DEVICE).numpy()
    solid = hw.hbao_raw(gb, base.replace(estimator="bitmask", thickness=1e6), device=DEVICE).numpy()
    truth = np.asarray(ref.visibility)
    err = lambda a: float(np.sqrt(np.mean((a - truth)[beside] ** 2)))  # noqa: E731
    assert solid[beside].mean() < truth[beside].mean() - 0.05
    assert mine[beside].mean() > solid[beside].mean() + 0.1
    assert err(mine) < 1.5 * err(solid)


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
