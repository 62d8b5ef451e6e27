"""The hybrid estimator: flagged slices traced in the scene's BVH, merged with the screen march."""

import numpy as np
import pytest
import warp as wp

from hbao_warp import Camera, HBAOParams, render
from hbao_warp.ao.api import hbao_raw, hbao_raw_stats
from hbao_warp.params import reference_settings
from hbao_warp.raster import GBuffer, rasterize
from hbao_warp.reference import reference_ao
from hbao_warp.scene import builtin_camera, builtin_scene

ROOM = builtin_scene("room")
ROOM_CAMERA = builtin_camera("room", 32, 24)
RADIUS = 1.0
BASE = HBAOParams(blur_radius=0, radius=RADIUS)
ESTIMATORS = ("hbao", "gtao", "bitmask")


@pytest.fixture(scope="module")
def room():
    return rasterize(ROOM, ROOM_CAMERA, device="cpu")


@pytest.fixture(scope="module")
def references(room):
    """The reference each estimator is scored against, 256 random rays a pixel."""
    out = {}
    for name in ESTIMATORS:
        settings = reference_settings(name, BASE)
        key = (settings["weighting"], settings["attenuation"])
        if key not in out:
            out[key] = reference_ao(ROOM, ROOM_CAMERA, RADIUS, samples=256, seed=3, gbuffer=room, device="cpu",
                                    **settings)
    return {name: out[tuple(reference_settings(name, BASE).values())] for name in ESTIMATORS}


@pytest.mark.parametrize("estimator", ESTIMATORS)
def test_flagging_nothing_is_the_screen_space_image_bit_for_bit(room, estimator):
    params = BASE.replace(estimator=estimator)
    screen = hbao_raw(room, params, device="cpu").numpy()
    hybrid, stats = hbao_raw_stats(room, params.replace(fallback_rays=8, fallback_slices="none"), device="cpu",
                                   scene=ROOM)
    assert np.array_equal(hybrid.numpy(), screen)
    assert stats.pixels == 0.0 and stats.slices == 0.0 and stats.rays == 0


@pytest.mark.parametrize("estimator", ESTIMATORS)
def test_flagging_everything_agrees_with_the_reference_within_its_standard_error(room, references, estimator):
    params = BASE.replace(estimator=estimator, fallback_rays=32, fallback_slices="all")
    hybrid, stats = hbao_raw_stats(room, params, device="cpu", scene=ROOM)
    ref = references[estimator]
    mask = ref.mask
    assert stats.pixels == 1.0 and stats.slices == 1.0
    sides = 1 if estimator == "hbao" else 2
    assert stats.rays == mask.sum() * params.directions * sides * 32
    d = hybrid.numpy()[mask] - ref.visibility[mask]
    # The hybrid traces at least as many rays as the reference, stratified: its error is at most
    # the reference's, so the difference's spread is at most sqrt(2) times the reference's.
    se = ref.stderr[mask]
    combined = np.sqrt(2.0 * np.mean(se**2))
    assert np.sqrt(np.mean(d**2)) < 1.2 * combined
    assert abs(d.mean()) < 4.0 * combined / np.sqrt(d.size)


@pytest.mark.parametrize("estimator", ESTIMATORS)
def test_automatic_flags_cut_the_error_against_the_reference(room, references, estimator):
    params = BASE.replace(estimator=estimator)
    ref = references[estimator]
    mask = ref.mask
    screen = hbao_raw(room, params, device="cpu").numpy()
    hybrid, stats = hbao_raw_stats(room, params.replace(fallback_rays=16), device="cpu", scene=ROOM)
    rms_screen = np.sqrt(np.mean((screen[mask] - ref.visibility[mask]) ** 2))
    rms_hybrid = np.sqrt(np.mean((hybrid.numpy()[mask] - ref.visibility[mask]) ** 2))
    assert rms_hybrid < 0.5 * rms_screen
    assert 0.0 < stats.slices < 1.0 and stats.slices <= stats.pixels <= 1.0
    assert stats.counts.shape == mask.shape and stats.counts[~mask].sum() == 0
    # Unflagged pixels keep the screen-space value exactly.
    kept = mask & (stats.counts == 0)
    assert np.array_equal(hybrid.numpy()[kept], screen[kept])


def test_slices_that_leave_the_screen_are_flagged_and_an_open_plane_stays_one():
    # A plane filling the view from straight above: no depth step, so only slices leaving the
    # image are traced, and those see the open plane: A = 1 on every pixel (exactly where all are
    # traced; GTAO's own slices on a plane give 1 to float32 rounding).
    scene = builtin_scene("plane")
    camera = Camera((0.0, 2.0, 0.0), (0.0, 0.0, 0.0), (0.0, 0.0, -1.0), 40.0, 48, 36, 0.2, 4.0)
    g = rasterize(scene, camera, device="cpu")
    mask = g.mask.numpy().astype(bool)
    assert mask.all()
    radius = 0.3  # about 12 pixels at this depth
    for estimator in ESTIMATORS:
        params = HBAOParams(estimator=estimator, blur_radius=0, radius=radius, fallback_rays=8)
        image, stats = hbao_raw_stats(g, params, device="cpu", scene=scene)
        assert np.abs(image.numpy() - 1.0).max() <= 1e-6, estimator
        counts = stats.counts
        assert counts[18, 24] == 0 and counts[0, 0] > 0 and counts[35, 47] > 0, estimator
        inner = counts[14:22, 16:32]
        assert inner.sum() == 0, estimator
        traced_all, _ = hbao_raw_stats(g, params.replace(fallback_slices="all"), device="cpu", scene=scene)
        assert np.all(traced_all.numpy() == 1.0), estimator


def test_render_reports_what_the_hybrid_traced():
    result = render(ROOM, ROOM_CAMERA, BASE.replace(fallback_rays=4), device="cpu")
    assert result.fallback is not None and 0.0 < result.fallback.slices <= result.fallback.pixels <= 1.0
    assert render(ROOM, ROOM_CAMERA, BASE, device="cpu").fallback is None


def test_a_gbuffer_without_a_mesh_cannot_trace(room):
    g = room.numpy()
    arrays = GBuffer.from_arrays(g["depth"], g["normal"], mask=g["mask"], intrinsics=room.intrinsics, device="cpu")
    with pytest.raises(ValueError, match="fallback_rays"):
        hbao_raw(arrays, BASE.replace(fallback_rays=4), device="cpu", scene=ROOM)
    with pytest.raises(ValueError, match="fallback_rays"):
        hbao_raw(room, BASE.replace(fallback_rays=4), device="cpu")


@pytest.mark.parametrize("bad", [{"fallback_rays": -1}, {"fallback_rays": 257}, {"fallback_rays": 2.0},
                                 {"fallback_rays": True}, {"fallback_slices": "some"},
                                 {"fallback_rays": 4, "fast_math": True}])
def test_bad_fallback_settings_are_refused_by_name(bad):
    with pytest.raises(ValueError, match="fallback_"):
        HBAOParams(**bad)


@pytest.mark.parametrize("params", [BASE.replace(formulation="split", fallback_rays=4),
                                    BASE.replace(estimator="ssao_so", fallback_rays=4)])
def test_estimators_the_merge_does_not_fit_are_refused(room, params):
    with pytest.raises(ValueError, match="fallback_rays"):
        hbao_raw(room, params, device="cpu", scene=ROOM)


@pytest.mark.parametrize("params", [BASE.replace(estimator="bitmask_layers", layers=2),
                                    BASE.replace(estimator="horizon_layers", layers=3),
                                    BASE.replace(guard_band=6)])
def test_layers_and_guard_band_keep_the_screen_image_where_nothing_is_flagged(params):
    g = rasterize(ROOM, ROOM_CAMERA, device="cpu", **params.raster_options())
    screen = hbao_raw(g, params, device="cpu").numpy()
    none, _ = hbao_raw_stats(g, params.replace(fallback_rays=4, fallback_slices="none"), device="cpu", scene=ROOM)
    assert np.array_equal(none.numpy(), screen)
    auto, stats = hbao_raw_stats(g, params.replace(fallback_rays=4), device="cpu", scene=ROOM)
    kept = g.mask.numpy().astype(bool) & (stats.counts == 0)
    assert 0.0 < stats.slices < 1.0
    assert np.array_equal(auto.numpy()[kept], screen[kept])


def test_a_scene_that_is_not_one_is_refused_by_name(room):
    with pytest.raises(ValueError, match="scene"):
        hbao_raw(room, BASE.replace(fallback_rays=4), device="cpu", scene="room")


def test_decompose_error_of_the_hybrid_traces_its_converged_answer(room, references):
    """decompose_error gives the hybrid the scene: flagging every slice, its converged answer is a
    ray-traced one, so what is left against the reference is the reference's own noise, far below
    the one-layer estimator's screen-space error in the room (off-screen walls and ceiling)."""
    from hbao_warp.sweep import decompose_error

    ref = references["hbao"]
    one_layer = decompose_error(ROOM, ROOM_CAMERA, BASE, ref, device="cpu", gbuffer=room,
                                converged_directions=16, converged_steps=16)
    hybrid = decompose_error(ROOM, ROOM_CAMERA, BASE.replace(fallback_rays=4, fallback_slices="all"), ref,
                             device="cpu", gbuffer=room, converged_directions=16, converged_steps=16)
    noise = float(np.sqrt(np.mean(ref.stderr[ref.mask] ** 2)))
    assert one_layer["screen_space_error"] > 0.05
    assert hybrid["screen_space_error"] < 2.0 * noise + 0.01 < one_layer["screen_space_error"]


def test_the_cli_renders_the_hybrid_and_says_so(tmp_path, capsys):
    from hbao_warp.cli import main

    code = main(["render", "--scene", "room", "--width", "32", "--height", "24", "--device", "cpu",
                 "--fallback-rays", "2", "--fallback-slices", "all", "--out", str(tmp_path)])
    out = capsys.readouterr().out
    assert code == 0 and "2 fallback rays a side of each all slice" in out
    with pytest.raises(SystemExit) as stop:
        main(["render", "--scene", "room", "--fallback-slices", "some", "--out", str(tmp_path)])
    assert stop.value.code == 2 and "--fallback-slices" in capsys.readouterr().err
