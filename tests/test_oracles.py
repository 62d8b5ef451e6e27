"""The ladder of oracles: analytic scenes where each rung's answer is known."""

import numpy as np
import pytest

from hbao_warp import Camera, HBAOParams, Scene
from hbao_warp.oracles import RUNGS, LadderResult, ladder_figure, oracle_ladder, screen_traced_ao
from hbao_warp.raster import rasterize
from hbao_warp.reference import reference_ao
from hbao_warp.scene import builtin_camera, builtin_scene

from test_layers import slab_scene

# Uniform weighting, no falloff: the corner's analytic visibility (1 + d / R) / 2.
OPEN = HBAOParams(attenuation="none", blur_radius=0)


def down_camera(x, z, height, width=48, height_px=36, fov=40.0):
    """A camera straight above (x, z), looking down -y, image x along +x."""
    return Camera((x, height, z), (x, 0.0, z), (0.0, 0.0, -1.0), fov, width, height_px, 0.1 * height, 2.0 * height)


def test_open_plane_is_one_on_every_rung():
    scene = builtin_scene("plane")
    camera = builtin_camera("plane", 40, 30)
    ladder = oracle_ladder(scene, camera, HBAOParams(), samples=32, device="cpu")
    assert ladder.mask.sum() > 300
    for name in ladder.names():
        assert np.all(ladder.image(name)[ladder.mask] == 1.0), name
    assert all(v == 0.0 for v in ladder.parts().values())


def test_mesh_rung_is_the_reference_and_the_rungs_share_its_rays():
    scene = builtin_scene("room")
    camera = builtin_camera("room", 32, 24)
    ladder = oracle_ladder(scene, camera, HBAOParams(), samples=32, seed=5, estimator=False, device="cpu")
    g = rasterize(scene, camera, device="cpu")
    ref = reference_ao(scene, camera, ladder.radius, samples=32, seed=5, gbuffer=g, device="cpu")
    assert np.array_equal(ladder.rungs["mesh"], ref.visibility)
    assert ladder.estimate is None and "total" not in ladder.parts()
    # Same rays: where the layers know the scene, rung c gives the reference's very values.
    same = np.isclose(ladder.rungs["layers"], ref.visibility, atol=0.02) & ladder.mask
    assert same.sum() > 0.4 * ladder.mask.sum()
    # The biases of the parts telescope to the total.
    bias = ladder.parts("bias")
    errors = ladder.errors("bias")
    assert bias["guard_band"] + bias["layers"] + bias["rest"] == pytest.approx(errors["one_layer"], abs=1e-9)


def test_guard_band_recovers_a_wall_just_outside_the_viewport():
    # The corner's floor (y = 0, x > 0) seen from above, the wall x = 0 just left of the image.
    scene = builtin_scene("corner")
    camera = down_camera(0.75, 0.0, 2.0, 48, 36, fov=30.0)
    radius = 0.5
    params = OPEN.replace(radius=radius)
    ladder = oracle_ladder(scene, camera, params, guard_band=0.5, layers=2, samples=256, sampler="stratified",
                           estimator=False, device="cpu")
    v = rasterize(scene, camera, device="cpu").view_positions()
    x_world = camera.to_world(v.reshape(-1, 3))[:, 0].reshape(v.shape[:2])
    near_wall = ladder.mask & (x_world < radius - 0.05)
    assert x_world[ladder.mask].min() > 0.05 and near_wall.sum() > 30  # the wall itself is off screen
    analytic = (1.0 + np.minimum(x_world, radius) / radius) / 2.0
    err = lambda name: np.abs(ladder.rungs[name] - analytic)[near_wall].mean()  # noqa: E731
    # One layer sees nothing but the floor; the guard band and the mesh see the wall.
    assert np.all(ladder.rungs["one_layer"][ladder.mask] == 1.0)
    assert err("mesh") < 0.01
    assert err("guard_band") < 0.01
    assert err("one_layer") > 0.15
    assert ladder.parts()["guard_band"] > 0.1


def test_thin_slab_over_a_floor_layers_let_light_through():
    top, thickness = 0.25, 0.02
    scene = slab_scene(top, thickness, half=0.4)
    camera = Camera((0.0, 1.6, 1.6), (0.0, 0.0, 0.0), (0.0, 1.0, 0.0), 45.0, 48, 36, 0.5, 5.0)
    params = OPEN.replace(radius=0.6)
    ladder = oracle_ladder(scene, camera, params, guard_band=0.5, layers=3, samples=128, estimator=False, device="cpu")
    g = rasterize(scene, camera, device="cpu")
    tri = g.triangle_id.numpy()
    floor = ladder.mask & (tri >= 12)  # the floor's two triangles come after the slab's twelve
    p = camera.to_world(g.view_positions().reshape(-1, 3)).reshape(g.view_positions().shape)
    beside = floor & (np.abs(p[..., 0]) < 0.6) & (np.abs(p[..., 2]) < 0.6)  # floor around and under the slab's edge
    assert beside.sum() > 20
    mean = {k: float(ladder.rungs[k][beside].mean()) for k in RUNGS}
    # Infinite thickness closes the gap under the slab: far too dark. Its thickness lets light in.
    assert mean["one_layer"] < mean["mesh"] - 0.1
    assert abs(mean["layers"] - mean["mesh"]) < 0.02
    rmse = lambda k: float(np.sqrt(np.mean((ladder.rungs[k] - ladder.rungs["mesh"])[beside] ** 2)))  # noqa: E731
    assert rmse("layers") < 0.3 * rmse("one_layer")


def bumps_scene(n=48, size=1.0, amplitude=0.12):
    """A gentle height field over [-size, size]^2 (no overhangs, slopes below 45 degrees)."""
    x = np.linspace(-size, size, n + 1)
    xx, zz = np.meshgrid(x, x)
    y = amplitude * (np.sin(3.0 * xx) * np.cos(2.5 * zz) + 0.6 * np.cos(4.0 * xx + 1.5 * zz))
    vertices = np.stack([xx, y, zz], axis=-1).reshape(-1, 3)
    r = np.arange(n)[:, None]
    c = np.arange(n)[None, :]
    a, b, cc, d = np.broadcast_arrays(r * (n + 1) + c, (r + 1) * (n + 1) + c, (r + 1) * (n + 1) + c + 1, r * (n + 1) + c + 1)
    quads = np.stack([a, b, cc, d], axis=-1).reshape(-1, 4)
    faces = np.concatenate([quads[:, [0, 1, 2]], quads[:, [0, 2, 3]]])
    return Scene(vertices.astype(np.float32), faces.astype(np.int32), "bumps")


def test_height_field_from_above_one_layer_is_the_reference():
    # The whole height field in view from straight above: the depth buffer holds the scene, so
    # rung a equals the reference within its standard error, and what is left between the
    # converged estimator and rung a is the estimator's own bias.
    scene = bumps_scene()
    camera = down_camera(0.0, 0.0, 6.0, 48, 48, fov=24.0)
    params = HBAOParams(radius=0.4, blur_radius=0)
    ladder = oracle_ladder(scene, camera, params, guard_band=0, layers=1, samples=256, device="cpu")
    m = ladder.mask
    assert 0.4 < m.mean() < 0.95  # all of the field, with background around it
    diff = (ladder.rungs["one_layer"] - ladder.rungs["mesh"])[m]
    se = np.hypot(ladder.stderr["one_layer"], ladder.stderr["mesh"])[m]
    assert ladder.rungs["mesh"][m].mean() < 0.97  # the bumps do occlude
    assert abs(diff.mean()) < 3.0 * np.sqrt(np.mean(se**2) / m.sum()) + 1e-3
    assert np.mean(np.abs(diff) > 3.0 * se + 1e-3) < 0.01
    parts = ladder.parts()
    assert parts["rest"] < 0.2 * parts["estimator"]
    assert ladder.parts("bias")["estimator"] == pytest.approx(ladder.errors("bias")["converged"], abs=0.005)


def test_room_off_screen_walls_seen_by_the_guard_band():
    scene = builtin_scene("room")
    camera = builtin_camera("room", 48, 36)
    ladder = oracle_ladder(scene, camera, HBAOParams(), guard_band=0.5, samples=64, device="cpu")
    errors = ladder.errors()
    assert errors["guard_band"] < errors["one_layer"]
    assert errors["layers"] < 0.6 * errors["guard_band"]
    # At the image border the guard band holds most of what one layer misses.
    border = np.zeros_like(ladder.mask)
    border[:, :4] = border[:, -4:] = border[:4] = border[-4:] = True
    border &= ladder.mask
    miss = lambda k: float(np.mean(np.abs(ladder.rungs[k] - ladder.rungs["mesh"])[border]))  # noqa: E731
    assert miss("guard_band") < 0.75 * miss("one_layer")
    fig = ladder_figure(ladder, title="room")
    assert len(fig.axes) == 7  # five error maps, the colour bar and the bar chart


def test_bad_requests_are_refused_by_name():
    scene = builtin_scene("plane")
    camera = builtin_camera("plane", 16, 12)
    g = rasterize(scene, camera, device="cpu")
    with pytest.raises(ValueError, match="knowledge"):
        screen_traced_ao(g, "two_layers", 0.5)
    with pytest.raises(ValueError, match="layers"):
        screen_traced_ao(g, "layers", 0.5)
    with pytest.raises(ValueError, match="gbuffer must carry depth layers"):
        oracle_ladder(scene, camera, gbuffer=g, device="cpu")
    with pytest.raises(ValueError, match="radius"):
        screen_traced_ao(g, "one_layer", -1.0)
    with pytest.raises(ValueError, match="metric"):
        LadderResult({}, {}, None, None, g.mask.numpy(), 1.0, "uniform", "none", 1, 0, "random", 0, 1).parts("mse")
