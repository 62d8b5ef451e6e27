"""Cross-bilateral blur and compositing, on analytic G-buffers (builders shared with test_ao)."""

import dataclasses
import math

import numpy as np
import pytest
import warp as wp

from hbao_warp import HBAOParams
from hbao_warp import hbao
from hbao_warp.ao import hbao_raw
from hbao_warp.blur import bilateral_blur
from hbao_warp.composite import DEFAULT_LIGHT_DIR, SKY, composite, to_numpy_rgb

from test_ao import DEVICE, corner_scene, height_field_scene, make_gbuffer, plate_scene, planes_gbuffer


def reference_blur(ao, depth, mask, radius, sharpness):
    """The filter written out in numpy (float64): two 1-D passes, covered neighbours only."""
    sigma = (radius + 1) / 2

    def one_pass(src, axis):
        h, w = src.shape
        out = np.ones_like(src)
        for j in range(h):
            for i in range(w):
                if not mask[j, i]:
                    continue
                total = weights = 0.0
                for o in range(-radius, radius + 1):
                    jj, ii = (j, i + o) if axis == 1 else (j + o, i)
                    if not (0 <= ii < w and 0 <= jj < h) or not mask[jj, ii]:
                        continue
                    dz = sharpness * (depth[jj, ii] - depth[j, i]) / depth[j, i]
                    wgt = 2.0 ** (-(o * o) / (2 * sigma * sigma) - dz * dz)
                    total += wgt * src[jj, ii]
                    weights += wgt
                out[j, i] = total / weights
        return out

    return one_pass(one_pass(ao.astype(np.float64), 1), 0)


def test_blur_matches_the_written_out_filter():
    gb = height_field_scene(24, 20, amp=0.3, k=6.0)
    g = gb.numpy()
    mask = g["mask"].copy()
    mask[3:8, 5:9] = False  # holes: their values must neither be read nor kept
    gb = make_gbuffer(np.where(mask, g["depth"], 0.0), g["normal"], mask, gb.intrinsics)
    rng = np.random.default_rng(3)
    noisy = rng.uniform(0.2, 1.0, mask.shape).astype(np.float32)
    # The depth is 0 off the mask, so the same buffers can be declared packed: the blur then reads
    # no mask and must give the same image.
    packed = dataclasses.replace(gb, depth_is_packed=True)
    for layout in ("pixels", "words"):  # a thread a pixel, a thread per four pixels of a row
        for radius, sharpness in ((1, 0.0), (3, 16.0), (4, 40.0)):
            got = bilateral_blur(noisy, gb, radius, sharpness, device=DEVICE, layout=layout).numpy()
            expected = reference_blur(noisy, g["depth"], mask, radius, sharpness)
            np.testing.assert_allclose(got, expected, atol=2e-6)
            assert np.all(got[~mask] == 1.0)
            np.testing.assert_array_equal(
                bilateral_blur(noisy, packed, radius, sharpness, device=DEVICE, layout=layout).numpy(), got)


def test_word_and_pixel_passes_give_the_same_bits():
    """The word kernels add each pixel's taps in the per-pixel kernel's order, with its
    arithmetic: bit for bit the same, at the image's edges (radius past the width), at holes, at
    NaN and infinite AO or depth, in both directions; an image whose width is not a multiple of 4
    falls back to pixels (the same image again)."""
    from hbao_warp.blur import blur_pass_args, flat, launch_pass

    rng = np.random.default_rng(11)
    for width, height in ((12, 9), (8, 40), (10, 7)):
        gb = height_field_scene(width, height, amp=0.3, k=6.0)
        g = gb.numpy()
        mask = rng.uniform(size=(height, width)) > 0.25
        depth = np.where(mask, g["depth"], 0.0).astype(np.float32)
        depth[0, 1] = np.nan  # a covered pixel with no usable depth
        depth[2, 3] = np.inf
        gb = make_gbuffer(depth, g["normal"], mask, gb.intrinsics)
        noisy = rng.uniform(0.0, 1.0, (height, width)).astype(np.float32)
        noisy[1, 2] = np.nan
        noisy[3, 0] = np.inf
        for radius in (1, 2, 5, 32):
            for horizontal in (True, False):
                args = blur_pass_args(gb, radius, 40.0, DEVICE)
                src = flat(wp.array(noisy, dtype=wp.float32, device=DEVICE))
                results, layouts = [], []
                for layout in ("pixels", "words"):
                    out = wp.zeros(width * height, dtype=wp.float32, device=DEVICE)
                    layouts.append(launch_pass(src, args, horizontal, out, False, layout, DEVICE))
                    results.append(out.numpy())
                assert layouts == ["pixels", "words" if width % 4 == 0 else "pixels"]
                np.testing.assert_array_equal(results[1], results[0])
                assert np.all(np.isfinite(results[0])) and np.all(results[0][~mask.ravel()] == 1.0)
    gb = height_field_scene(12, 9, amp=0.3, k=6.0)
    with pytest.raises(ValueError, match="layout"):
        bilateral_blur(np.ones((9, 12), np.float32), gb, 2, 40.0, device=DEVICE, layout="tiles")


def test_blur_lowers_noise_on_the_occluded_floor():
    """Floor rows near a wall have one true A each, so the spread along a row is noise."""
    gb, wall_distance, on_floor = corner_scene()
    params = HBAOParams(directions=4, steps=4, angle_bias=0.0, blur_radius=4, blur_sharpness=40.0)
    result = hbao(gb, params=params, device=DEVICE)
    raw, blurred = result.raw.numpy(), result.blurred.numpy()
    cols = slice(30, 66)
    rows = [j for j in range(raw.shape[0]) if on_floor[j, cols].all() and 0.3 < wall_distance[j, 48] / result.radius < 0.9]
    assert len(rows) >= 8
    raw_spread = np.mean([raw[j, cols].std() for j in rows])
    blurred_spread = np.mean([blurred[j, cols].std() for j in rows])
    assert raw_spread > 0.01  # there is noise to remove
    assert blurred_spread < 0.35 * raw_spread, (raw_spread, blurred_spread)
    # Smoothing, not shading: the mean over the region stays put.
    region = np.ix_(rows, range(30, 66))
    assert abs(blurred[region].mean() - raw[region].mean()) < 0.01


def test_blur_does_not_cross_depth_edges():
    """A plate at depth 2 in front of a wall at depth 6: the plate's occlusion must not bleed onto
    the wall next to the silhouette, and background stays exactly 1."""
    gb, on_plate = plate_scene()
    mask = gb.mask.numpy()
    rng = np.random.default_rng(0)
    ao = np.where(on_plate, rng.uniform(0.2, 0.6, mask.shape), 0.9)
    ao = np.where(mask, ao, 0.0).astype(np.float32)  # background input is ignored
    blurred = bilateral_blur(ao, gb, 6, 40.0, device=DEVICE).numpy()
    wall = mask & ~on_plate
    assert wall.sum() > 100
    np.testing.assert_allclose(blurred[wall], 0.9, atol=1e-3)
    assert np.all(blurred[~mask] == 1.0)
    plate = blurred[on_plate]
    assert plate.min() >= 0.2 - 1e-6 and plate.max() <= 0.6 + 1e-6
    assert plate.std() < 0.5 * ao[on_plate].std()
    # The estimator's own output: with R = 5 > the 4-unit gap, the plate (a height-field column in
    # screen space) darkens the wall round it, while the open plate stays at 1. None of that
    # darkness may reach the plate.
    raw = hbao_raw(gb, HBAOParams(directions=8, steps=8), radius=5.0, device=DEVICE).numpy()
    assert raw[wall].min() < 0.9
    np.testing.assert_allclose(raw[on_plate], 1.0, atol=1e-4)
    blurred = bilateral_blur(raw, gb, 4, 40.0, device=DEVICE).numpy()
    np.testing.assert_allclose(blurred[on_plate], raw[on_plate], atol=1e-3)
    assert np.all(blurred[~mask] == 1.0)


def test_blur_radius_zero_and_bad_input():
    gb, _, _ = corner_scene(32, 24)
    ao = np.random.default_rng(1).uniform(0, 1, (24, 32)).astype(np.float32)
    copy = bilateral_blur(ao, gb, 0, 40.0, device=DEVICE)
    np.testing.assert_array_equal(copy.numpy(), ao)
    with pytest.raises(ValueError, match="radius_px"):
        bilateral_blur(ao, gb, 33, 40.0)
    with pytest.raises(ValueError, match="radius_px"):
        bilateral_blur(ao, gb, 1.5, 40.0)
    with pytest.raises(ValueError, match="sharpness"):
        bilateral_blur(ao, gb, 2, -1.0)
    with pytest.raises(ValueError, match="ao"):
        bilateral_blur(ao[:, :10], gb, 2, 40.0)


def test_blur_of_a_strided_view_and_a_strided_output():
    # The passes read flat views: a non-contiguous input is copied first (same image), while a
    # non-contiguous output cannot be written through a flat view and is refused by name.
    gb, _, _ = corner_scene(32, 24)
    ao = np.random.default_rng(5).uniform(0, 1, (24, 32)).astype(np.float32)
    wide = wp.array(np.repeat(ao, 2, axis=1), dtype=wp.float32, device=DEVICE)
    strided = wide[:, ::2]
    assert not strided.is_contiguous
    np.testing.assert_array_equal(bilateral_blur(strided, gb, 3, 40.0, device=DEVICE).numpy(),
                                  bilateral_blur(ao, gb, 3, 40.0, device=DEVICE).numpy())
    out_wide = wp.zeros((24, 64), dtype=wp.float32, device=DEVICE)
    with pytest.raises(ValueError, match="out must be a contiguous array"):
        bilateral_blur(ao, gb, 3, 40.0, device=DEVICE, out=out_wide[:, ::2])
    with pytest.raises(ValueError, match="scratch must be a contiguous array"):
        bilateral_blur(ao, gb, 3, 40.0, device=DEVICE, scratch=out_wide[:, ::2])


def test_fused_blur_and_composite_equal_the_two_calls():
    import warp as wp

    from hbao_warp.composite import blur_composite

    gb = height_field_scene(24, 20, amp=0.3, k=6.0)
    g = gb.numpy()
    mask = g["mask"].copy()
    mask[3:8, 5:9] = False
    gb = make_gbuffer(np.where(mask, g["depth"], 0.0), g["normal"], mask, gb.intrinsics)
    noisy = np.random.default_rng(4).uniform(0.2, 1.0, mask.shape).astype(np.float32)
    shape = mask.shape
    blurred, scratch = (wp.empty(shape, dtype=float, device=DEVICE) for _ in range(2))
    image = wp.empty(shape, dtype=wp.vec3, device=DEVICE)
    shading = dict(albedo=(0.9, 0.5, 0.2), ambient=0.7, diffuse=0.4)
    for radius, sharpness in ((1, 0.0), (4, 40.0)):
        blur_composite(noisy, gb, radius, sharpness, blurred, scratch, image, device=DEVICE, **shading)
        expected = bilateral_blur(noisy, gb, radius, sharpness, device=DEVICE)
        np.testing.assert_array_equal(blurred.numpy(), expected.numpy())
        np.testing.assert_array_equal(to_numpy_rgb(image), to_numpy_rgb(composite(expected, gb, device=DEVICE, **shading)))
    assert to_numpy_rgb(image)[~mask].tolist() == [list(np.float32(SKY))] * int((~mask).sum())
    with pytest.raises(ValueError, match="radius_px"):
        blur_composite(noisy, gb, 0, 40.0, blurred, scratch, image, device=DEVICE)
    with pytest.raises(ValueError, match="out"):
        blur_composite(noisy, gb, 2, 40.0, blurred, scratch, blurred, device=DEVICE)
    with pytest.raises(ValueError, match="sharpness"):
        blur_composite(noisy, gb, 2, -1.0, blurred, scratch, image, device=DEVICE)
    with pytest.raises(ValueError, match="ambient"):
        blur_composite(noisy, gb, 2, 40.0, blurred, scratch, image, device=DEVICE, ambient=-1.0)


# ---------------------------------------------------------------------------------------------
# Compositing
# ---------------------------------------------------------------------------------------------
def test_plane_facing_the_light_is_ambient_plus_full_diffuse():
    light = np.asarray(DEFAULT_LIGHT_DIR)
    gb, _ = planes_gbuffer(40, 32, [(light, (0.0, 0.0, -3.0), None)])
    g = gb.numpy()
    assert g["mask"].all()
    mask = g["mask"].copy()
    mask[:, :6] = False  # a background strip
    gb = make_gbuffer(g["depth"], g["normal"], mask, gb.intrinsics)
    a = np.random.default_rng(2).uniform(0, 1, mask.shape).astype(np.float32)
    rgb = to_numpy_rgb(composite(a, gb, device=DEVICE))
    expected = 0.8 * (0.6 * a + 0.6)
    np.testing.assert_allclose(rgb[mask], np.repeat(expected[mask][:, None], 3, 1), atol=1e-6)
    np.testing.assert_array_equal(rgb[~mask], np.broadcast_to(np.float32(SKY), (int((~mask).sum()), 3)))
    # Coloured albedo, a light at 60 degrees and clipping at 1.
    perpendicular = np.cross(light, [0.0, 0.0, 1.0])
    perpendicular /= np.linalg.norm(perpendicular)
    tilted = math.cos(math.radians(60)) * light + math.sin(math.radians(60)) * perpendicular
    rgb = to_numpy_rgb(composite(a, gb, light_dir_view=tilted * 3.0, albedo=(1.0, 0.5, 0.25), ambient=1.0, diffuse=1.0))
    expected = np.clip(np.asarray([1.0, 0.5, 0.25]) * (a[..., None] + 0.5), 0, 1)
    np.testing.assert_allclose(rgb[mask], expected[mask], atol=1e-6)
    assert rgb[mask][:, 0].max() == 1.0  # clipped
    # A light behind the surface leaves only the ambient term.
    rgb = to_numpy_rgb(composite(a, gb, light_dir_view=-light))
    np.testing.assert_allclose(rgb[mask][:, 0], 0.8 * 0.6 * a[mask], atol=1e-6)
    eight_bit = to_numpy_rgb(composite(a, gb), as_uint8=True)
    assert eight_bit.dtype == np.uint8 and eight_bit.shape == (32, 40, 3)


def test_composite_is_finite_on_nan_background_and_rejects_bad_input():
    gb, _, _ = corner_scene(32, 24)
    g = gb.numpy()
    mask = g["mask"].copy()
    mask[:5] = False
    dirty = make_gbuffer(np.where(mask, g["depth"], np.nan), np.where(mask[..., None], g["normal"], np.nan), mask, gb.intrinsics)
    result = hbao(dirty, params=HBAOParams(directions=4, steps=4, blur_radius=2), device=DEVICE)
    rgb = to_numpy_rgb(composite(result, dirty))
    assert np.all(np.isfinite(rgb)) and rgb.min() >= 0.0 and rgb.max() <= 1.0
    a = np.ones((24, 32), np.float32)
    with pytest.raises(ValueError, match="light_dir_view"):
        composite(a, gb, light_dir_view=(0, 0, 0))
    with pytest.raises(ValueError, match="albedo"):
        composite(a, gb, albedo=1.5)
    with pytest.raises(ValueError, match="ambient"):
        composite(a, gb, ambient=float("nan"))
    with pytest.raises(ValueError, match="ao"):
        composite(a[:3], gb)


@pytest.mark.parametrize("bad", [np.nan, np.inf])
def test_a_host_ao_image_with_non_finite_covered_pixels_is_refused(bad):
    """A numpy AO image is checked where it is covered (not where it is background); a Warp array
    is not read back, and the stages still write finite values from it."""
    from hbao_warp.composite import blur_composite

    gb, _, _ = corner_scene(32, 24)
    mask = gb.mask.numpy().astype(bool)
    a = np.full((24, 32), 0.5, np.float32)
    a[~mask] = np.nan  # background: never read
    assert np.isfinite(to_numpy_rgb(composite(a, gb))).all()
    assert np.isfinite(bilateral_blur(a, gb, 2, 40.0, device=DEVICE).numpy()).all()
    j, i = np.argwhere(mask)[7]
    a[j, i] = bad
    scratch = [wp.empty((24, 32), dtype=float, device=DEVICE) for _ in range(2)]
    image = wp.empty((24, 32), dtype=wp.vec3, device=DEVICE)
    for call in (lambda ao: composite(ao, gb), lambda ao: bilateral_blur(ao, gb, 2, 40.0, device=DEVICE),
                 lambda ao: blur_composite(ao, gb, 2, 40.0, *scratch, image, device=DEVICE)):
        with pytest.raises(ValueError, match="ao has 1 covered pixels that are not finite"):
            call(a)
        out = call(wp.array(a, device=DEVICE))
        values = to_numpy_rgb(out) if out.dtype == wp.vec3 else out.numpy()
        assert np.isfinite(values).all() and values.min() >= 0.0 and values.max() <= 1.0


def test_composite_of_a_strided_view_and_a_strided_output():
    # The kernel reads flat views: a strided AO is copied first (the same image); a strided
    # output cannot be written through a flat view and is refused by name, before any launch.
    gb, _, _ = corner_scene(32, 24)
    g = gb.numpy()
    mask = g["mask"].copy()
    mask[:5] = False
    gb = make_gbuffer(g["depth"], g["normal"], mask, gb.intrinsics)
    ao = np.random.default_rng(7).uniform(0, 1, (24, 32)).astype(np.float32)
    wide = wp.array(np.repeat(ao, 2, axis=1), dtype=wp.float32, device=DEVICE)
    expected = to_numpy_rgb(composite(ao, gb, device=DEVICE))
    np.testing.assert_array_equal(to_numpy_rgb(composite(wide[:, ::2], gb, device=DEVICE)), expected)
    covered = gb.mask.numpy().astype(bool)
    assert covered.any() and not covered.all()
    np.testing.assert_array_equal(expected[~covered], np.broadcast_to(np.float32(SKY), expected[~covered].shape))
    out_wide = wp.zeros((24, 64), dtype=wp.vec3, device=DEVICE)
    with pytest.raises(ValueError, match="out must be a contiguous array"):
        composite(ao, gb, device=DEVICE, out=out_wide[:, ::2])
    assert not out_wide.numpy().any()
