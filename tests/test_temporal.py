"""Previous-frame reuse (hbao_warp.ao.temporal): the frame-shifted noise, the reprojection and its
disocclusion test, the moving average, and the accumulated image against the ray tracer."""

import math
from dataclasses import replace

import numpy as np
import pytest
import warp as wp

from hbao_warp import HBAOParams, builtin_camera, builtin_scene, rasterize
from hbao_warp.ao import hbao_raw
from hbao_warp.blur import bilateral_blur
from hbao_warp.ao.estimators import HORIZON
from hbao_warp.ao.kernels import ao_constants, gbuffer_view, launch_ao, make_kernel
from hbao_warp.reference import reference_ao
from hbao_warp.ao.temporal import (
    TemporalAO,
    frame_shifts,
    hbao_sequence,
    radical_inverse2,
    reproject_blend_kernel,
)

from test_ao import DEVICE, height_field_scene

W, H = 96, 72


def covered(gb):
    return gb.mask.numpy().astype(bool)


def rmse(a, b, mask):
    return float(np.sqrt(np.mean((np.asarray(a, np.float64)[mask] - np.asarray(b, np.float64)[mask]) ** 2)))


def _orbit(camera, degrees, dolly=1.0):
    """``camera`` turned about the vertical axis through its target, its distance scaled by ``dolly``."""
    eye, target = np.asarray(camera.eye), np.asarray(camera.target)
    c, s = math.cos(math.radians(degrees)), math.sin(math.radians(degrees))
    off = (eye - target) * dolly
    return replace(camera, eye=tuple(target + np.array([c * off[0] + s * off[2], off[1], -s * off[0] + c * off[2]])))


@pytest.fixture(scope="module")
def courtyard():
    scene = builtin_scene("courtyard")
    camera = builtin_camera("courtyard", W, H)
    return scene, camera, rasterize(scene, camera, device=DEVICE)


def shifted(g, params, frame, radius=None, clamp=True):
    """The "horizon" image of ``params`` with frame ``frame``'s shifts, as TemporalAO computes it."""
    radius = params.resolve_radius(g.scene_width) if radius is None else radius
    rotation, first = frame_shifts(frame)
    out = wp.empty(g.depth.shape, dtype=float, device=DEVICE)
    constants = ao_constants(params, g.depth.shape, g.intrinsics, float(radius), clamp_output=clamp,
                             rotation_shift=rotation, first_shift=first)
    launch_ao(make_kernel(HORIZON), gbuffer_view(g.depth, g.normal, g.mask), constants, out, DEVICE)
    return out.numpy()


# ---------------------------------------------------------------------------------------------
# The frame's noise
# ---------------------------------------------------------------------------------------------
def test_frame_shifts_cover_the_strata_evenly():
    """8 frames shift the rotation by every eighth of a direction step once, and any first 2^m
    frames by every 2^-m; the first-step shifts (golden ratio) leave no gap wider than 1/4."""
    rotations, firsts = zip(*(frame_shifts(k) for k in range(8)))
    assert sorted(rotations) == [k / 8 for k in range(8)]
    assert sorted(rotations[:4]) == [0.0, 0.25, 0.5, 0.75] and sorted(rotations[:2]) == [0.0, 0.5]
    gaps = np.diff(sorted(firsts) + [1.0])
    assert firsts[0] == 0.0 and gaps.max() < 0.25 and gaps.min() > 0.05
    assert [radical_inverse2(k) for k in (0, 1, 2, 3, 5)] == [0.0, 0.5, 0.25, 0.75, 0.625]


def test_frame_zero_is_the_single_frame_image_bit_for_bit(courtyard):
    """The shifted kernel at frame 0 is the single-frame "horizon" kernel: the same image."""
    _, _, g = courtyard
    hf = height_field_scene(48, 40, amp=0.3, k=6.0)
    for gb, radius in ((hf, 1.0), (g, None)):
        for changes in ({}, {"jitter": False}, {"angle_bias": 30.0, "contrast": 2.0}):
            p = HBAOParams(directions=4, steps=3, **changes)
            r = p.resolve_radius(gb.scene_width) if radius is None else radius
            single = hbao_raw(gb, p, radius=r, device=DEVICE).numpy()
            assert single.min() < 0.9
            np.testing.assert_array_equal(shifted(gb, p, 0, radius=r), single)
            if p.jitter:  # later frames draw other rotations and steps
                occluded = single < 0.99
                assert np.mean(shifted(gb, p, 3, radius=r)[occluded] != single[occluded]) > 0.9


def test_static_camera_average_is_the_stratified_estimate(courtyard):
    """A camera standing still for 8 frames averages 8 shifted draws: the frames' mean exactly
    (1/n weights while 1/n > alpha), and far closer to the step-limited answer than 8 frames
    with independent seeds, because the 8 x 2 directions are evenly spaced at every pixel."""
    scene, camera, g = courtyard
    mask = covered(g)
    p = HBAOParams(directions=2, steps=8)
    frames = [shifted(g, p, k, clamp=False) for k in range(8)]  # the history holds unclamped frames
    stratified = hbao_sequence(scene, [camera] * 8, p, device=DEVICE)
    np.testing.assert_allclose(stratified[-1], np.clip(np.mean(frames, axis=0), 0, 1), atol=2e-5)
    np.testing.assert_allclose(stratified[3], np.clip(np.mean(frames[:4], axis=0), 0, 1), atol=2e-5)
    independent = hbao_sequence(scene, [camera] * 8, p, device=DEVICE, noise="independent")[-1]
    limit = hbao_raw(g, p.replace(directions=64), device=DEVICE).numpy()
    single = rmse(frames[0], limit, mask)
    assert rmse(stratified[-1], limit, mask) < 0.5 * rmse(independent, limit, mask)
    assert rmse(independent, limit, mask) < 0.5 * single  # about 1/sqrt(8) of one frame


def test_moving_average_weights(courtyard):
    """Still camera, alpha = 0.25: frames are averaged evenly up to n = 4, then each new frame
    takes a quarter (an exponential moving average); the count keeps growing."""
    scene, camera, g = courtyard
    p = HBAOParams(directions=2, steps=4)
    temporal = TemporalAO(W, H, p, alpha=0.25, device=DEVICE)
    expected = None
    for k in range(7):
        out = temporal.step(g, camera).numpy()
        frame = shifted(g, p, k, clamp=False)
        expected = frame if k == 0 else (1 - max(0.25, 1 / (k + 1))) * expected + max(0.25, 1 / (k + 1)) * frame
        np.testing.assert_allclose(temporal.history.numpy(), expected, atol=2e-5)
        np.testing.assert_allclose(out, np.clip(expected, 0, 1), atol=2e-5)
    mask = covered(g)
    np.testing.assert_allclose(temporal.count.numpy()[mask], 7.0, atol=1e-4)
    assert np.all(temporal.count.numpy()[~mask] == 0.0) and np.all(out[~mask] == 1.0)


# ---------------------------------------------------------------------------------------------
# Against the answers
# ---------------------------------------------------------------------------------------------
def test_accumulating_frames_reaches_the_step_limited_answer(courtyard):
    """8 frames of 4x4 under a camera orbiting 0.3 degrees a frame average the noise away: the
    error to the converged answer falls well below one 4x4 frame's and comes within 12% of one
    64x4 frame's, the limit for 4 steps. (It does not reach 16x16: 4 steps miss horizons that 16
    find, a bias no amount of averaging removes.)"""
    scene, last, g = courtyard
    cameras = [_orbit(last, 0.3 * (k - 7)) for k in range(8)]
    mask = covered(g)
    p = HBAOParams(directions=4, steps=4)
    converged = hbao_raw(g, p.replace(directions=32, steps=32, jitter=False), device=DEVICE).numpy()
    error = lambda a: rmse(a, converged, mask)
    for noise in ("stratified", "independent"):
        frames = hbao_sequence(scene, cameras, p, alpha=0.1, device=DEVICE, noise=noise)
        single = hbao_raw(g, p.replace(seed=7), device=DEVICE).numpy()
        limit = hbao_raw(g, p.replace(directions=64), device=DEVICE).numpy()
        assert error(frames[-1]) < 0.9 * error(single)
        assert error(frames[-1]) < 1.12 * error(limit)
        assert np.all(frames[-1][~mask] == 1.0)  # background (of the last view)
        assert all(np.all(np.isfinite(f)) and f.min() >= 0.0 and f.max() <= 1.0 for f in frames)


def test_reuse_against_the_ray_traced_reference(courtyard):
    """Over 8 frames of a camera orbiting 2 degrees and moving in 1.5% a frame, scored against the
    ray tracer on the last frame (reference noise bounded first):

    * temporal 4x4 removes noise (raw error well below one 4x4 frame's) but not the bias of 4
      steps: its mean error equals the single frame's, and 16x16 stays out of its reach;
    * temporal 2x8, the same samples per frame, reaches the single-frame 16x16 error, raw and
      after the blur, because 8 steps carry less bias and the frames supply the directions.
    """
    scene, last, g = courtyard
    cameras = [_orbit(last, 2.0 * (k - 7), 1.0 + 0.015 * (7 - k)) for k in range(8)]
    mask = covered(g)
    # At the angle bias the temporal results of record were measured at (benchmarks/temporal.py).
    p = HBAOParams(angle_bias=10.0)
    radius = p.resolve_radius(scene.width)
    ref = reference_ao(scene, last, radius, samples=128, gbuffer=g, device=DEVICE, sampler="stratified")
    assert math.sqrt(np.mean(ref.stderr[mask] ** 2)) < 0.01  # small against the differences below

    def blurred(a):
        return bilateral_blur(np.ascontiguousarray(a, np.float32), g, p.blur_radius, p.blur_sharpness, device=DEVICE).numpy()

    def errors(a):
        return rmse(a, ref.visibility, mask), rmse(blurred(a), ref.visibility, mask), float(np.mean((a - ref.visibility)[mask]))

    t44 = errors(hbao_sequence(scene, cameras, p.replace(directions=4, steps=4), device=DEVICE)[-1])
    t28 = errors(hbao_sequence(scene, cameras, p.replace(directions=2, steps=8), device=DEVICE)[-1])
    s44 = errors(hbao_raw(g, p.replace(directions=4, steps=4, seed=7), radius=radius, device=DEVICE).numpy())
    s16 = errors(hbao_raw(g, p.replace(directions=16, steps=16, seed=7), radius=radius, device=DEVICE).numpy())
    assert t44[0] < 0.8 * s44[0]
    assert abs(t44[2] - s44[2]) < 0.003 and t44[2] > 0.02  # too bright by the same 4-step bias
    assert t44[0] > s16[0] and t44[1] > s16[1]
    assert t28[0] < 0.95 * s16[0]
    assert t28[1] <= s16[1]


# ---------------------------------------------------------------------------------------------
# Reprojection and disocclusion
# ---------------------------------------------------------------------------------------------
def test_reprojection_rejects_other_surfaces():
    """Same camera twice: every pixel averages its two frames, except where the previous depth
    was moved by 10%, which restarts from the current frame."""
    gb = height_field_scene(32, 24)
    h, w = gb.depth.shape
    depth = gb.depth.numpy()
    moved = np.zeros((h, w), bool)
    moved[5:12, 8:20] = True
    previous_depth = wp.array(np.where(moved, 1.1 * depth, depth).astype(np.float32), dtype=float, device=DEVICE)
    previous = wp.full((h, w), 0.2, dtype=float, device=DEVICE)
    current = wp.full((h, w), 0.6, dtype=float, device=DEVICE)
    ones = wp.full((h, w), 1.0, dtype=float, device=DEVICE)
    out, count, out_depth, visible = (wp.empty((h, w), dtype=float, device=DEVICE) for _ in range(4))
    wp.launch(reproject_blend_kernel, dim=(h, w), device=DEVICE,
              inputs=[gb.depth, gb.mask, gb.intrinsics_wp, wp.mat44(*np.eye(4, dtype=np.float32).reshape(-1)), previous,
                      previous_depth, ones, gb.intrinsics_wp, current, 0.1, 0.05],
              outputs=[out, count, out_depth, visible])
    a, n = out.numpy(), count.numpy()
    inside = np.zeros((h, w), bool)
    inside[7:10, 10:18] = True  # all four bilinear taps moved
    np.testing.assert_allclose(a[inside], 0.6)
    np.testing.assert_allclose(n[inside], 1.0)
    far = np.ones((h, w), bool)
    far[3:14, 6:22] = False  # no tap moved
    np.testing.assert_allclose(a[far], 0.4, atol=1e-6)  # blend weight 1/2 at the second frame
    np.testing.assert_allclose(n[far], 2.0)
    np.testing.assert_array_equal(out_depth.numpy(), depth)  # this frame's depth, for the next
    np.testing.assert_array_equal(visible.numpy(), a)


def test_pixels_new_to_the_view_restart(courtyard):
    """The camera backs away by 15%: the surface entering at the image edges was not in the previous
    view, so its pixels restart (count 1, the frame's own estimate); the rest carries history."""
    scene, camera, g = courtyard
    before = _orbit(camera, 0.0, dolly=0.85)
    p = HBAOParams(directions=4, steps=4)
    temporal = TemporalAO(W, H, p, device=DEVICE)
    temporal.step(rasterize(scene, before, device=DEVICE), before)
    out = temporal.step(g, camera).numpy()
    n = temporal.count.numpy()
    mask = covered(g)
    # Where each covered pixel's point lands in the previous view.
    points = camera.to_world(g.view_positions()[mask])
    q = before.to_view(points)
    fx, fy, cx, cy = before.intrinsics
    x = cx + fx * q[:, 0] / -q[:, 2]
    y = cy - fy * q[:, 1] / -q[:, 2]
    outside = (x < -1.0) | (x > W + 1.0) | (y < -1.0) | (y > H + 1.0)
    inside = (x > 2.0) & (x < W - 2.0) & (y > 2.0) & (y < H - 2.0)
    assert outside.sum() > 20  # the turn brings new surface into view
    np.testing.assert_array_equal(n[mask][outside], 1.0)
    np.testing.assert_array_equal(out[mask][outside], np.clip(temporal.current.numpy()[mask][outside], 0.0, 1.0))
    assert np.mean(n[mask][inside] > 1.5) > 0.95


def test_alpha_one_keeps_no_history(courtyard):
    scene, last, g = courtyard
    cameras = [_orbit(last, 1.0 * (k - 2)) for k in range(3)]
    p = HBAOParams(directions=4, steps=4, seed=5)
    stratified = hbao_sequence(scene, cameras, p, alpha=1.0, device=DEVICE)
    np.testing.assert_array_equal(stratified[-1], shifted(g, p, 2))
    independent = hbao_sequence(scene, cameras, p, alpha=1.0, device=DEVICE, noise="independent")
    np.testing.assert_array_equal(independent[-1], hbao_raw(g, p.replace(seed=7), device=DEVICE).numpy())


def test_unclamped_history_keeps_the_average_unbiased(courtyard):
    """With one direction a frame's occlusion can exceed 1; the history keeps the unclamped value
    (so the clamp does not bias the average upwards) and only the delivered image is clamped."""
    scene, camera, g = courtyard
    p = HBAOParams(directions=1, steps=8)
    temporal = TemporalAO(W, H, p, device=DEVICE)
    clamped = TemporalAO(W, H, p, clamp_frames=True, device=DEVICE)
    for _ in range(3):
        temporal.step(g, camera)
        clamped.step(g, camera)
    mask = covered(g)
    history, ao = temporal.history.numpy(), temporal.ao.numpy()
    assert history[mask].min() < 0.0
    np.testing.assert_array_equal(ao, np.clip(history, 0.0, 1.0))
    assert clamped.history.numpy()[mask].min() >= 0.0
    assert np.mean(clamped.ao.numpy()[mask]) > np.mean(ao[mask])  # per-frame clamping brightens


# ---------------------------------------------------------------------------------------------
# Bad input
# ---------------------------------------------------------------------------------------------
def test_bad_input_raises_value_error_naming_the_parameter(courtyard):
    scene, camera, g = courtyard
    cams = [camera, camera]
    for value in (0.0, 1.5, -0.1, math.nan, True, "0.1"):
        with pytest.raises(ValueError, match="alpha"):
            hbao_sequence(scene, cams, alpha=value, device=DEVICE)
    for value in (0.0, -1.0, 2.0, math.inf, None):
        with pytest.raises(ValueError, match="depth_tolerance"):
            hbao_sequence(scene, cams, depth_tolerance=value, device=DEVICE)
    with pytest.raises(ValueError, match="noise"):
        hbao_sequence(scene, cams, noise="blue", device=DEVICE)
    with pytest.raises(ValueError, match="formulation"):
        hbao_sequence(scene, cams, HBAOParams(formulation="split"), noise="stratified", device=DEVICE)
    with pytest.raises(ValueError, match="clamp_frames"):
        hbao_sequence(scene, cams, clamp_frames=1, device=DEVICE)
    with pytest.raises(ValueError, match="cameras"):
        hbao_sequence(scene, [], device=DEVICE)
    with pytest.raises(ValueError, match="cameras"):
        hbao_sequence(scene, [camera, camera.with_resolution(48, 36)], device=DEVICE)
    with pytest.raises(ValueError, match="params"):
        hbao_sequence(scene, cams, params={"directions": 4}, device=DEVICE)
    with pytest.raises(ValueError, match="width"):
        TemporalAO(0, H, device=DEVICE)
    with pytest.raises(ValueError, match="radius"):
        TemporalAO(W, H, radius=-1.0, device=DEVICE)
    temporal = TemporalAO(W, H, device=DEVICE)
    with pytest.raises(ValueError, match="gbuffer"):
        temporal.step(rasterize(scene, camera.with_resolution(48, 36), device=DEVICE), camera.with_resolution(48, 36))
    with pytest.raises(ValueError, match="camera"):
        temporal.step(g, camera.with_resolution(48, 36))
    with pytest.raises(ValueError, match="current"):
        temporal.blend(g, camera, wp.zeros((H, W + 1), dtype=float, device=DEVICE))


def test_split_reuses_with_independent_seeds(courtyard):
    """"split", which the shifted kernel does not cover, still gets reuse, with seed + k per frame."""
    scene, camera, g = courtyard
    p = HBAOParams(formulation="split", directions=2, steps=2, normal_rays=1)
    frames = hbao_sequence(scene, [camera] * 2, p, device=DEVICE)  # noise=None picks "independent"
    first = hbao_raw(g, p, device=DEVICE).numpy()
    second = hbao_raw(g, p.replace(seed=1), device=DEVICE).numpy()
    np.testing.assert_array_equal(frames[0], first)
    np.testing.assert_allclose(frames[1], 0.5 * (first + second), atol=2e-5)
