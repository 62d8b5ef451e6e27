"""Performance variants against the estimator they speed up: fast-math kernels, half resolution
with its depth-aware upsample, deinterleaved layers, and the gather floors."""

import dataclasses
import math

import numpy as np
import pytest
import warp as wp

from hbao_warp import HBAOParams, builtin_camera, builtin_scene, rasterize
from hbao_warp.ao import hbao_raw
from hbao_warp.blur import bilateral_blur
from hbao_warp.ao.deinterleave import layer_shape
from hbao_warp.ao.plan import hbao_deinterleaved
from hbao_warp.ao import lean
from hbao_warp.ao.deinterleave import Deinterleave, deinterleave_depth
from hbao_warp.ao.lean import SIZE_REGISTERS, lean_kernel, plan_registers
from hbao_warp.timing import FMA_CHAINS, fp32_rate
from hbao_warp.ao.estimators import HORIZON
from hbao_warp.ao.kernels import ao_constants, gbuffer_view, launch_ao, make_kernel
from hbao_warp.ao.plan import AOPlan, hbao_half, horizon_noise
from hbao_warp.pipeline import Frame
from hbao_warp.ao.upsample import Upsample, depth_aware_upsample, downsample_gbuffer, upsample_inputs, upsample_kernel

from test_ao import DEVICE, height_field_scene, plate_scene, planes_gbuffer

SMALL = dict(directions=4, steps=3)  # few samples: the CPU runs stay quick


@pytest.fixture(scope="module")
def courtyard():
    """The builtin courtyard rasterised at 160x120 (walls, floor, steps: edges and corners)."""
    return rasterize(builtin_scene("courtyard"), builtin_camera("courtyard", 160, 120), device=DEVICE)


def covered(gb):
    return gb.mask.numpy().astype(bool)


def rmse(a, b, mask):
    return float(np.sqrt(np.mean((a[mask] - b[mask]) ** 2)))


# ---------------------------------------------------------------------------------------------
# Fast-math kernels
# ---------------------------------------------------------------------------------------------
def test_fast_math_matches_the_exact_kernel_to_rounding(courtyard):
    hf = height_field_scene(48, 40, amp=0.3, k=6.0)
    for gb, radius in ((hf, 1.0), (courtyard, None)):
        for attenuation in ("quadratic", "linear", "none"):
            p = HBAOParams(attenuation=attenuation, **SMALL)
            exact = hbao_raw(gb, p, radius=radius, device=DEVICE).numpy()
            fast = hbao_raw(gb, p.replace(fast_math=True), radius=radius, device=DEVICE).numpy()
            diff = np.abs(fast - exact)
            # The same texels are read at the same steps; only float32 rounding of the rebuilt
            # points differs.
            assert diff.max() < 1e-4 and diff.mean() < 1e-6


def test_tiled_launches_write_every_pixel_once_on_odd_sizes():
    """The lean kernels' warps take 8x4 tiles (of pixels, or of one layer's texels), padded past
    the image: on sizes that are no multiple of the tiles every pixel is still written, and the
    image is the one the exact kernel gives (to rounding)."""
    gb = height_field_scene(37, 23, amp=0.3, k=6.0)
    mask = covered(gb)
    assert mask.all()
    p = HBAOParams(**SMALL)
    exact = hbao_raw(gb, p, radius=1.0, device=DEVICE).numpy()
    for changes in ({"fast_math": True}, {"fast_math": True, "deinterleaved": True}, {"deinterleaved": True}):
        out = wp.full((23, 37), float("nan"), dtype=float, device=DEVICE)
        image = AOPlan(gb, p.replace(**changes), radius=1.0, device=DEVICE, out=out).run().numpy()
        assert np.isfinite(image).all() and image.min() >= 0.0 and image.max() <= 1.0
        if not changes.get("deinterleaved"):
            assert np.abs(image - exact).max() < 1e-4
        else:  # one direction set per layer: the same estimator, other noise
            assert abs(float(image.mean()) - float(exact.mean())) < 0.02 and image.min() < 0.95


def test_packed_gbuffers_skip_the_pack_pass_for_the_same_image(courtyard):
    """The rasteriser and from_arrays promise depth 0 exactly off the mask, so the fast passes read
    depth alone; a G-buffer without the promise is packed first. Both give one image."""
    from dataclasses import replace

    assert courtyard.depth_is_packed
    depth, mask = courtyard.depth.numpy(), covered(courtyard)
    assert np.all(depth[~mask] == 0.0) and np.all(depth[mask] > 0.0)
    ext = type(courtyard).from_arrays(np.where(mask, depth, np.nan), normal=courtyard.normal.numpy(), mask=mask,
                                      intrinsics=courtyard.intrinsics, scene_width=courtyard.scene_width,
                                      device=DEVICE)
    assert ext.depth_is_packed and ext.invalid_pixels == 0
    unpacked = replace(courtyard, depth_is_packed=False)
    first = {}
    for changes in ({"fast_math": True}, {"deinterleaved": True}, {"deinterleaved": True, "fast_math": True}):
        p = HBAOParams(**SMALL, **changes)
        images = [AOPlan(g, p, device=DEVICE).run().numpy() for g in (courtyard, unpacked, ext)]
        assert images[0].min() < 0.9
        np.testing.assert_array_equal(images[1], images[0])
        np.testing.assert_allclose(images[2], images[0], atol=1e-4)  # from_arrays renormalises the normals
        first.setdefault("fast", images[0])
    # Without the promise, whatever the off-mask depth holds (NaN here) is never read.
    nan_depth = wp.array(np.where(mask, depth, np.nan).astype(np.float32), dtype=float, device=DEVICE)
    raw = AOPlan(replace(unpacked, depth=nan_depth), HBAOParams(**SMALL, fast_math=True), device=DEVICE).run().numpy()
    np.testing.assert_array_equal(raw, first["fast"])


def test_variant_params_reject_bad_input():
    with pytest.raises(ValueError, match="ao_resolution"):
        HBAOParams(ao_resolution="quarter")
    with pytest.raises(ValueError, match="deinterleaved"):
        HBAOParams(formulation="split", deinterleaved=True)
    with pytest.raises(ValueError, match="fast_math"):
        HBAOParams(formulation="split", fast_math=True)
    with pytest.raises(ValueError, match="fast_math"):
        HBAOParams(fast_math=1)


def test_plans_write_in_place_and_frames_use_them(courtyard):
    p = HBAOParams(ao_resolution="half", **SMALL)
    out = wp.zeros(courtyard.depth.shape, dtype=float, device=DEVICE)
    got = hbao_raw(courtyard, p, device=DEVICE, out=out)
    assert got is out
    plan = AOPlan(courtyard, p, device=DEVICE)
    np.testing.assert_array_equal(plan.run().numpy(), out.numpy())
    frame = Frame(builtin_scene("courtyard"), builtin_camera("courtyard", 160, 120), p, device=DEVICE)
    np.testing.assert_array_equal(frame.raw.numpy(), out.numpy())  # same scene, camera and parameters
    with pytest.raises(ValueError, match="out"):
        AOPlan(courtyard, p, device=DEVICE, out=wp.zeros((3, 3), dtype=float, device=DEVICE))


# ---------------------------------------------------------------------------------------------
# Half resolution
# ---------------------------------------------------------------------------------------------
def test_downsample_is_exact_on_a_plane_and_keeps_it_open():
    n = np.array([0.5, -0.6, 0.62])
    n /= np.linalg.norm(n)
    gb, _ = planes_gbuffer(64, 48, [(n, (0.0, 0.0, -3.0), None)])
    half = downsample_gbuffer(gb)
    assert tuple(half.depth.shape) == (24, 32)
    assert half.intrinsics == tuple(0.5 * v for v in gb.intrinsics)
    # The half-resolution texel centre lies on the full-resolution ray through (2x + 1, 2y + 1).
    fx, fy, cx, cy = gb.intrinsics
    x, y = np.meshgrid(np.arange(32), np.arange(24))
    rays = np.stack([(2 * x + 1 - cx) / fx, (cy - (2 * y + 1)) / fy, -np.ones(x.shape)], -1)
    expected = (n @ np.array([0.0, 0.0, -3.0])) / (rays @ n)
    np.testing.assert_allclose(half.depth.numpy(), expected, rtol=2e-6)
    for changes in ({}, {"fast_math": True}):
        a = hbao_half(gb, HBAOParams(**SMALL, **changes), radius=1.0, device=DEVICE).numpy()
        assert a.min() == 1.0


def test_half_resolution_is_close_to_full_resolution(courtyard):
    mask = covered(courtyard)
    p = HBAOParams()
    full = hbao_raw(courtyard, p, device=DEVICE).numpy()
    half = hbao_half(courtyard, p, device=DEVICE).numpy()
    assert np.all(np.isfinite(half)) and half.min() >= 0.0 and half.max() <= 1.0
    assert np.all(half[~mask] == 1.0)
    assert abs(half[mask].mean() - full[mask].mean()) < 0.01
    blur = lambda a: bilateral_blur(a, courtyard, p.blur_radius, p.blur_sharpness, device=DEVICE).numpy()
    assert rmse(blur(half), blur(full), mask) < 0.02
    np.testing.assert_array_equal(hbao_raw(courtyard, p.replace(ao_resolution="half"), device=DEVICE).numpy(), half)
    # Odd sizes: the last half-resolution row and column cover one full-resolution pixel.
    odd = rasterize(builtin_scene("courtyard"), builtin_camera("courtyard", 63, 47), device=DEVICE)
    a = hbao_half(odd, p, device=DEVICE).numpy()
    assert a.shape == (47, 63) and np.all(np.isfinite(a)) and np.all(a[~covered(odd)] == 1.0)
    assert a[covered(odd)].min() < 0.9


def test_half_pass_ignores_what_background_half_normals_hold(odd_courtyard):
    """The half pass leaves background half-resolution normals unwritten: the AO must be the same
    bit for bit whatever they hold (NaN here), for every half-resolution kernel, while
    downsample_gbuffer still writes 0 there."""
    gb = odd_courtyard
    half_gb = downsample_gbuffer(gb)
    background = ~half_gb.mask.numpy()
    assert background.sum() > 50 and np.all(half_gb.normal.numpy()[background] == 0.0)
    radius = 0.2 * gb.scene_width
    for changes in ({}, {"fast_math": True}, {"fast_math": True, "deinterleaved": True}, {"formulation": "split"}):
        params = HBAOParams(ao_resolution="half", **changes)
        plan = AOPlan(gb, params, radius=radius, device=DEVICE)
        clean = plan.run().numpy().copy()
        assert np.array_equal(plan.inner.half_normal.numpy()[background], np.zeros((background.sum(), 3)))
        poisoned = plan.inner.half_normal.numpy()
        poisoned[background] = np.nan
        plan.inner.half_normal.assign(poisoned)
        assert np.array_equal(plan.run().numpy(), clean), changes
        assert np.isnan(plan.inner.half_normal.numpy()[background]).all()  # left as it was


def test_upsample_does_not_cross_depth_edges():
    """A plate at depth 2 in front of a wall at depth 6: half-resolution AO 0.3 on the plate and
    0.9 on the wall must come back as exactly that on each side of the silhouette."""
    gb, on_plate = plate_scene()
    mask = covered(gb)
    half = downsample_gbuffer(gb)
    half_depth = half.depth.numpy()
    ao_half = np.where(half_depth < 4.0, 0.3, 0.9).astype(np.float32)
    up = depth_aware_upsample(ao_half, half, gb).numpy()
    wall = mask & ~on_plate
    assert wall.sum() > 100 and on_plate.sum() > 100
    np.testing.assert_allclose(up[wall], 0.9, atol=1e-4)
    np.testing.assert_allclose(up[on_plate], 0.3, atol=1e-4)
    assert np.all(up[~mask] == 1.0)
    # Both surfaces survive the downsample next to the silhouette (the checkerboard choice).
    assert (half_depth > 4.0).sum() > 0 and ((half_depth > 0) & (half_depth < 4.0)).sum() > 0


@pytest.fixture(scope="module")
def odd_courtyard():
    """The courtyard at 67x45: the last column and row of 2x2 blocks cut in half."""
    return rasterize(builtin_scene("courtyard"), builtin_camera("courtyard", 67, 45), device=DEVICE)


def test_downsample_matches_its_rule_in_numpy(odd_courtyard):
    """Each half-resolution texel of an odd-sized image against the module docstring's rule in
    float64: the nearest covered pixel of its block on even x + y, the farthest on odd, moved along
    its tangent plane onto the centre's ray and clamped to the block's covered depth range."""
    gb = odd_courtyard
    half = downsample_gbuffer(gb)
    depth, normal, mask = gb.depth.numpy().astype(np.float64), gb.normal.numpy().astype(np.float64), covered(gb)
    fx, fy, cx, cy = gb.intrinsics
    expected = np.zeros(half.depth.shape)
    for y, x in np.ndindex(*expected.shape):
        block = [(2 * x + a, 2 * y + b) for b in (0, 1) for a in (0, 1)]
        zs = [(depth[j, i], i, j) for i, j in block if i < depth.shape[1] and j < depth.shape[0] and mask[j, i]]
        if not zs:
            continue
        z, i, j = (max if (x + y) % 2 else min)(zs)
        p = z * np.array([(i + 0.5 - cx) / fx, (cy - j - 0.5) / fy, -1.0])
        n = normal[j, i] / np.linalg.norm(normal[j, i])
        ray = np.array([(2 * x + 1 - cx) / fx, (cy - 2 * y - 1) / fy, -1.0])
        centre = z
        if n @ p < 0 and n @ ray < -1e-3 * np.linalg.norm(ray):
            centre = np.clip((n @ p) / (n @ ray), min(zs)[0], max(zs)[0])
        expected[y, x] = centre
    assert (expected == 0).sum() > 20 and (expected > 0).sum() > 400
    np.testing.assert_allclose(half.depth.numpy(), expected, rtol=1e-5)
    np.testing.assert_array_equal(half.mask.numpy(), expected > 0)


def test_downsample_ignores_background_depth(odd_courtyard):
    """The downsample loads a block's four depths together and drops the background ones after
    the load: NaN, negative or huge values there change nothing, at the image's cut-off edges
    too, and a covered pixel of unusable depth counts as background."""
    gb = odd_courtyard
    half = downsample_gbuffer(gb)
    depth, mask = gb.depth.numpy().copy(), covered(gb)
    background = np.argwhere(~mask)
    assert len(background) > 100
    junk = np.array([np.nan, -1.0, 1.0e30, np.inf], dtype=np.float32)
    depth[~mask] = junk[np.arange(len(background)) % 4]
    noisy = downsample_gbuffer(dataclasses.replace(gb, depth=wp.array(depth, dtype=float, device=DEVICE),
                                                   depth_is_packed=False))
    np.testing.assert_array_equal(noisy.depth.numpy(), half.depth.numpy())
    np.testing.assert_array_equal(noisy.mask.numpy(), half.mask.numpy())
    np.testing.assert_array_equal(noisy.normal.numpy(), half.normal.numpy())
    # A block whose covered pixels all have a NaN depth is background at half resolution.
    hm = half.mask.numpy()
    y, x = np.argwhere(hm)[len(np.argwhere(hm)) // 3]
    block = depth[2 * y:2 * y + 2, 2 * x:2 * x + 2]
    block[mask[2 * y:2 * y + 2, 2 * x:2 * x + 2]] = np.nan
    lost = downsample_gbuffer(dataclasses.replace(gb, depth=wp.array(depth, dtype=float, device=DEVICE),
                                                  depth_is_packed=False))
    assert not lost.mask.numpy()[y, x] and lost.depth.numpy()[y, x] == 0.0
    assert lost.mask.numpy().sum() == hm.sum() - 1



@pytest.mark.parametrize("fast_math", [False, True], ids=["IEEE", "fast"])
def test_downsample_pairs_give_the_texel_kernels_bits(fast_math):
    """Where the width is a multiple of 4 the downsample takes two texels (two mask words) a
    thread: bit for bit the texel-a-thread kernel's depth, normal and mask, with junk under the
    background, a covered pixel of NaN depth, an odd height (a last row of half blocks) and
    words of every mix; odd widths keep the texel kernel."""
    from hbao_warp.ao.upsample import Downsample, half_res_kernels, half_shape

    gb = rasterize(builtin_scene("courtyard"), builtin_camera("courtyard", 68, 45), device=DEVICE)
    depth, mask = gb.depth.numpy().copy(), covered(gb)
    depth[~mask] = np.array([np.nan, -1.0, 1.0e30, np.inf], dtype=np.float32)[np.arange((~mask).sum()) % 4]
    j, i = np.argwhere(mask)[len(np.argwhere(mask)) // 2]
    depth[j, i] = np.nan
    assert {0, 1, 2, 3, 4} <= set(np.unique(mask.reshape(45, 17, 4).sum(-1)))
    depth_wp = wp.array(depth, dtype=float, device=DEVICE)
    results = []
    for pairs in (True, False):
        halves = [wp.full(half_shape(depth.shape), 7.0, dtype=float, device=DEVICE),
                  wp.full(half_shape(depth.shape), wp.vec3(7.0), dtype=wp.vec3, device=DEVICE),
                  wp.zeros(half_shape(depth.shape), dtype=wp.bool, device=DEVICE)]
        down = Downsample(depth_wp, gb.normal, gb.mask, gb.intrinsics_wp, *halves, fast_math, DEVICE)
        assert down.pairs  # on the CPU at any size that fits
        if not pairs:  # the texel kernel on the same buffers
            down.kernel, down.dim = half_res_kernels(fast_math)[0], halves[0].size
        down.run()
        results.append([a.numpy() for a in halves])
    for got, expected in zip(*results):
        np.testing.assert_array_equal(got, expected)
    assert results[0][2].sum() > 200 and not results[0][2].all()
    assert np.all(results[0][1][~results[0][2]] == 0.0) and np.all(results[0][0][~results[0][2]] == 0.0)
    odd = rasterize(builtin_scene("courtyard"), builtin_camera("courtyard", 67, 45), device=DEVICE)
    halves = [wp.zeros(half_shape(odd.depth.shape), dtype=t, device=DEVICE) for t in (float, wp.vec3, wp.bool)]
    assert not Downsample(odd.depth, odd.normal, odd.mask, odd.intrinsics_wp, *halves, fast_math, DEVICE).pairs


def test_shifted_floor_gives_floor_as_float_and_int():
    """The lean kernels' texel coordinates: floor(x) + 1.5 * 2^23 exactly, its float value less
    the shift and its bits less the shift's both floor(x), for negative, integer and large x."""
    xs = np.array([0.0, 0.3, 0.999999, 1.0, 1.5, 2.0, 7.75, -0.3, -1.0, -1.5, 1023.999, 4095.5, 2.0**22 - 1.5,
                   -(2.0**22) + 0.5, 123456.25, 0.49999997], dtype=np.float32)

    @wp.kernel(module="unique")
    def floors(x: wp.array(dtype=float), as_float: wp.array(dtype=float), as_int: wp.array(dtype=int)):
        i = wp.tid()
        s = lean.shifted_floor(x[i])
        as_float[i] = s - lean.FLOOR_SHIFT
        as_int[i] = lean.shifted_floor_int(s)

    x = wp.array(xs, dtype=float, device=DEVICE)
    as_float = wp.empty(len(xs), dtype=float, device=DEVICE)
    as_int = wp.empty(len(xs), dtype=int, device=DEVICE)
    wp.launch(floors, dim=len(xs), inputs=[x], outputs=[as_float, as_int], device=DEVICE)
    expected = np.floor(xs.astype(np.float64))
    np.testing.assert_array_equal(as_float.numpy(), expected)
    np.testing.assert_array_equal(as_int.numpy(), expected.astype(np.int64))


def test_exit_offset_counts_the_steps_inside_the_box():
    """The lean kernels' last step of a slice: steps_before(exit_offset(...)) is the number of steps
    ``(s + first) step`` from a point inside a box that are still in it (a float64 count), for
    random directions, the four axis directions (a zero component, of either sign), and steps
    past the box or none in it."""
    rng = np.random.default_rng(5)
    n = 400
    lo = rng.uniform(-3.0, 2.0, (n, 2))
    hi = lo + rng.uniform(1.0, 60.0, (n, 2))
    start = lo + rng.uniform(0.05, 0.95, (n, 2)) * (hi - lo)
    angle = rng.uniform(0.0, 2.0 * np.pi, n)
    d = np.stack([np.cos(angle), np.sin(angle)], axis=1)
    d[:8] = [[1.0, 0.0], [-1.0, 0.0], [0.0, 1.0], [0.0, -1.0], [1.0, -0.0], [-0.0, 1.0], [-1.0, -0.0], [-0.0, -1.0]]
    step = rng.uniform(0.05, 8.0, n)
    first = rng.uniform(0.0, 1.0, n)
    steps = rng.integers(1, 33, n)
    f32 = lambda a: a.astype(np.float32).astype(np.float64)  # noqa: E731 - the kernel's inputs, exactly
    lo, hi, start, d, step, first = map(f32, (lo, hi, start, d, step, first))
    o = (np.arange(32)[None, :] + first[:, None]) * step[:, None]
    q = start[:, None, :] + o[..., None] * d[:, None, :]
    inside = np.all((q >= lo[:, None, :]) & (q < hi[:, None, :]), axis=2) & (np.arange(32)[None, :] < steps[:, None])
    expected = np.argmin(np.concatenate([inside, np.zeros((n, 1), bool)], axis=1), axis=1)  # the first step outside
    # Leave out the cases where a step lies within rounding of an edge (counted either way).
    margin = np.min(np.abs(np.concatenate([q - lo[:, None, :], q - hi[:, None, :]], axis=2)), axis=2)
    clear = np.all((margin > 1e-3) | (np.arange(32)[None, :] >= steps[:, None]), axis=1)
    e, s = expected[clear], steps[clear]
    assert clear.sum() > 0.8 * n and (e == 0).any() and ((0 < e) & (e < s)).any() and (e == s).any()

    @wp.kernel(module="unique")
    def counts(lo: wp.array(dtype=wp.vec2), hi: wp.array(dtype=wp.vec2), start: wp.array(dtype=wp.vec2),
               d: wp.array(dtype=wp.vec2), step: wp.array(dtype=float), first: wp.array(dtype=float),
               steps: wp.array(dtype=int), out: wp.array(dtype=int)):
        k = wp.tid()
        o_exit = lean.exit_offset(lo[k] - start[k], hi[k] - start[k], d[k][0], d[k][1])
        out[k] = lean.steps_before(o_exit, 1.0 / step[k], first[k], steps[k])

    arrays = [wp.array(a, dtype=wp.vec2, device=DEVICE) for a in (lo, hi, start, d)]
    arrays += [wp.array(step, dtype=float, device=DEVICE), wp.array(first, dtype=float, device=DEVICE),
               wp.array(steps, dtype=int, device=DEVICE)]
    out = wp.empty(n, dtype=int, device=DEVICE)
    wp.launch(counts, dim=n, inputs=arrays, outputs=[out], device=DEVICE)
    np.testing.assert_array_equal(out.numpy()[clear], expected[clear])


def test_small_divide_is_exact_division():
    """The tiled launches' index arithmetic divides with a float estimate and integer
    corrections: the exact quotient and remainder at multiples of d, one below and one above,
    for small and large d, up to 2^30."""
    from hbao_warp.ao.lean import small_divide

    @wp.kernel
    def divide(n: wp.array(dtype=int), d: wp.array(dtype=int), out: wp.array(dtype=wp.vec2i)):
        k = wp.tid()
        out[k] = small_divide(n[k], d[k])

    rng = np.random.default_rng(2)
    ds = np.array([1, 2, 3, 7, 8, 30, 32, 120, 135, 480, 518400, 3 * 10 ** 7], dtype=np.int64)
    n, d = [], []
    for dv in ds:
        for q in (0, 1, 2, 15, 16, 135, 540, 4095, 2 ** 20, 2 ** 22 + 1):
            for e in (-1, 0, 1):
                v = q * dv + e
                if 0 <= v < 2 ** 30:
                    n.append(v)
                    d.append(dv)
    n += list(rng.integers(0, 2 ** 30, 2000))
    d += list(rng.integers(1, 2 ** 20, 2000))
    n, d = np.array(n, np.int32), np.array(d, np.int32)
    out = wp.zeros(len(n), dtype=wp.vec2i, device=DEVICE)
    wp.launch(divide, dim=len(n), inputs=[wp.array(n, device=DEVICE), wp.array(d, device=DEVICE)], outputs=[out],
              device=DEVICE)
    got = out.numpy()
    np.testing.assert_array_equal(got[:, 0], n // d)
    np.testing.assert_array_equal(got[:, 1], n % d)


def upsample_in_numpy(ao_half, half, gb, sharpness):
    """The upsample of the upsample module's docstring, written again in float64 numpy."""
    depth, mask = gb.depth.numpy().astype(np.float64), covered(gb)
    zh, nh, vh = half.depth.numpy().astype(np.float64), half.normal.numpy().astype(np.float64), ao_half.astype(np.float64)
    fx, fy, cx, cy = gb.intrinsics
    hfx, hfy, hcx, hcy = half.intrinsics
    hh, hw = zh.shape
    out = np.ones(depth.shape)
    for j, i in zip(*np.nonzero(mask & np.isfinite(depth) & (depth > 0))):
        z, px, py = depth[j, i], i + 0.5, j + 0.5
        ray = np.array([(px - cx) / fx, (cy - py) / fy, -1.0])
        hx, hy = 0.5 * px - 0.5, 0.5 * py - 0.5
        x0, y0 = int(np.floor(hx)), int(np.floor(hy))
        ax, ay = hx - x0, hy - y0
        total = weight = 0.0
        best_error, best_ao = np.inf, 1.0
        for x, y, bilinear in ((x0, y0, (1 - ax) * (1 - ay)), (x0 + 1, y0, ax * (1 - ay)), (x0, y0 + 1, (1 - ax) * ay),
                               (x0 + 1, y0 + 1, ax * ay)):
            if not (0 <= x < hw and 0 <= y < hh) or zh[y, x] == 0 or not np.isfinite(vh[y, x]):
                continue
            zs, n = zh[y, x], nh[y, x]
            n_p = zs * n @ np.array([(x + 0.5 - hcx) / hfx, (hcy - y - 0.5) / hfy, -1.0])
            n_ray = n @ ray
            predicted = zs
            if n_p < 0 and n_ray < -1e-3 * np.linalg.norm(ray) and n_p / n_ray > 0:
                predicted = n_p / n_ray
            error = (z - predicted) * sharpness / z
            total += bilinear * np.exp(-error * error) * vh[y, x]
            weight += bilinear * np.exp(-error * error)
            if abs(error) < best_error:
                best_error, best_ao = abs(error), vh[y, x]
        out[j, i] = np.clip(total / weight if weight > 1e-20 else best_ao, 0.0, 1.0)
    return out


def test_upsample_matches_its_formula_in_numpy(odd_courtyard):
    """Every pixel of an odd-sized image against the formula in float64, for random
    half-resolution AO with a NaN texel."""
    gb = odd_courtyard
    half = downsample_gbuffer(gb)
    rng = np.random.default_rng(3)
    ao_half = rng.uniform(0.0, 1.0, half.depth.shape).astype(np.float32)
    ao_half[10, 12] = np.nan
    expected = upsample_in_numpy(ao_half, half, gb, 40.0)
    got = depth_aware_upsample(ao_half, half, gb, sharpness=40.0).numpy()
    ao_half_wp = wp.array(ao_half, dtype=float, device=DEVICE)
    assert not Upsample(ao_half_wp, half.depth, half.normal, half.intrinsics_wp, gb.depth, gb.mask, gb.intrinsics_wp,
                        40.0, wp.empty(gb.depth.shape, dtype=float, device=DEVICE), False, DEVICE).words  # 67 wide
    assert np.all(np.isfinite(got))
    np.testing.assert_allclose(got, expected, atol=2e-5)
    assert np.all(got[~covered(gb)] == 1.0) and (expected[covered(gb)] < 0.99).mean() > 0.5


@pytest.mark.parametrize("width", [68, 67], ids=["mask-word kernel", "per-pixel kernel"])
def test_upsample_at_the_image_border(width):
    """A tilted plane fills the frame, so every border pixel is covered and blends taps that fall
    outside the half-resolution image: those must add nothing (clamped onto the edge texel they
    would count it twice). The half-resolution normals are tilted at random per texel, so that
    neighbouring taps predict different depths and weigh differently; the formula in float64."""
    gb, _ = planes_gbuffer(width, 45, [((0.3, 0.2, 1.0), (0.0, 0.0, -4.0), None)])
    assert covered(gb).all()
    half = downsample_gbuffer(gb)
    rng = np.random.default_rng(11)
    n = half.normal.numpy() + rng.normal(0.0, 0.15, (*half.normal.shape, 3)).astype(np.float32)
    n /= np.linalg.norm(n, axis=-1, keepdims=True)
    half = dataclasses.replace(half, normal=wp.array(n.astype(np.float32), dtype=wp.vec3, device=DEVICE))
    ao_half = rng.uniform(0.0, 1.0, half.depth.shape).astype(np.float32)
    expected = upsample_in_numpy(ao_half, half, gb, 40.0)
    got = depth_aware_upsample(ao_half, half, gb, sharpness=40.0).numpy()
    border = np.zeros(gb.depth.shape, bool)
    border[[0, -1], :] = border[:, [0, -1]] = True
    np.testing.assert_allclose(got[border], expected[border], atol=2e-5)
    np.testing.assert_allclose(got, expected, atol=2e-5)


def test_upsample_word_kernel_matches_its_formula_and_the_pixel_kernel():
    """A width that is a multiple of 4 takes the kernel of a mask word a thread: the formula in
    float64 again, and bit for bit the per-pixel kernel's image, with a covered pixel of unusable
    depth (NaN: background) and words of every mix of covered and background pixels."""
    gb = rasterize(builtin_scene("courtyard"), builtin_camera("courtyard", 68, 45), device=DEVICE)
    depth = gb.depth.numpy()
    mask = covered(gb)
    j, i = np.argwhere(mask)[len(np.argwhere(mask)) // 2]
    depth[j, i] = np.nan
    gb = dataclasses.replace(gb, depth=wp.array(depth, dtype=float, device=DEVICE), depth_is_packed=False)
    words = mask.reshape(45, 17, 4).sum(-1)
    assert {0, 1, 2, 3, 4} <= set(np.unique(words))
    half = downsample_gbuffer(gb)
    rng = np.random.default_rng(5)
    ao_half = rng.uniform(0.0, 1.0, half.depth.shape).astype(np.float32)
    expected = upsample_in_numpy(ao_half, half, gb, 40.0)
    got = depth_aware_upsample(ao_half, half, gb, sharpness=40.0).numpy()
    np.testing.assert_allclose(got, expected, atol=2e-5)
    assert got[j, i] == 1.0
    ao_half_wp = wp.array(ao_half, dtype=float, device=DEVICE)
    per_pixel = wp.empty(gb.depth.shape, dtype=float, device=DEVICE)
    up = Upsample(ao_half_wp, half.depth, half.normal, half.intrinsics_wp, gb.depth, gb.mask, gb.intrinsics_wp, 40.0,
                  per_pixel, fast_math=False, device=DEVICE)
    assert up.words
    inputs = upsample_inputs(ao_half_wp, half.depth, half.normal, half.intrinsics_wp, gb.depth, gb.mask,
                             gb.intrinsics_wp, 40.0)
    wp.launch(upsample_kernel, dim=gb.depth.size, inputs=inputs, outputs=[per_pixel.flatten()], device=DEVICE)
    np.testing.assert_array_equal(got, per_pixel.numpy())


# ---------------------------------------------------------------------------------------------
# Deinterleaved layers
# ---------------------------------------------------------------------------------------------
@pytest.mark.parametrize("w", [13, 12], ids=["any-width kernel", "mask-word kernel"])
@pytest.mark.parametrize("use_mask", [True, False])
def test_deinterleave_puts_pixel_4x_plus_a_4y_plus_b_in_layer_a_b(w, use_mask):
    h = 10
    depth = (1.0 + np.arange(h * w, dtype=np.float32)).reshape(h, w)
    depth[7, 2] = np.nan  # covered but unusable: no surface
    depth[9, 5] = -2.0  # covered behind the camera: no surface
    mask = np.ones((h, w), bool)
    mask[2, 3] = False
    mask[4, 4:8] = False  # one whole mask word of background
    mask[6, 9] = False
    mask[5, 2] = False  # one byte of a word
    if not use_mask:  # packed: 0 wherever the mask is False
        depth[~mask] = 0.0
    else:
        depth[1, 8:12] = np.nan  # background with anything underneath: never read
        mask[1, 8:12] = False
    lh, lw = layer_shape((h, w))
    assert (lh, lw) == (3, (w + 3) // 4)
    depth_wp, mask_wp = wp.array(depth, dtype=float, device=DEVICE), wp.array(mask, dtype=wp.bool, device=DEVICE)
    assert Deinterleave(depth_wp, mask_wp, wp.zeros((16, lh, lw), dtype=float, device=DEVICE)).words == (w % 4 == 0)
    layers = wp.full((16, lh, lw), 7.0, dtype=float, device=DEVICE)  # the padding must be overwritten too
    deinterleave_depth(depth_wp, mask_wp, layers, use_mask=use_mask)
    got = layers.numpy()
    expected = np.zeros_like(got)
    for j in range(h):
        for i in range(w):
            if mask[j, i] and np.isfinite(depth[j, i]) and depth[j, i] > 0:
                expected[4 * (j % 4) + i % 4, j // 4, i // 4] = depth[j, i]
    np.testing.assert_array_equal(got, expected)


def test_layered_register_cap_follows_the_image_size(courtyard):
    """Small images get the layered fast kernel capped at 64 registers, from 1920x1080 up the
    default (48), from 3840x2160 up 40; IEEE keeps its default everywhere. The cap does not
    change the image."""
    assert plan_registers(True, "deinterleaved", (600, 800)) == 64
    assert plan_registers(True, "deinterleaved", (1079, 1920)) == 64
    assert plan_registers(True, "deinterleaved", (1080, 1920)) == "auto" and plan_registers(True, "deinterleaved", (2159, 3840)) == "auto"
    assert plan_registers(True, "deinterleaved", (2160, 3840)) == 40 and plan_registers(True, "deinterleaved", (4320, 7680)) == 40
    assert plan_registers(False, "deinterleaved", (600, 800)) == "auto"
    p = HBAOParams(seed=2, fast_math=True, deinterleaved=True, **SMALL)
    plan = AOPlan(courtyard, p, device=DEVICE)
    assert plan.inner.kernel is lean_kernel("deinterleaved", True, False, 64)
    image = plan.run().numpy().copy()
    plan.inner.kernel = lean_kernel("deinterleaved", True, False, "auto")
    np.testing.assert_array_equal(plan.run().numpy(), image)


def test_interleaved_register_cap_follows_the_image_size():
    """The interleaved fast kernel is capped at 56 registers from 1280x720 to 1920x1080 pixels
    (both included) and left to its default elsewhere, at full and at half resolution (by the
    half-resolution texels); IEEE keeps its default."""
    assert plan_registers(True, "full", (720, 1280)) == 56
    assert plan_registers(True, "full", (1080, 1920)) == 56 and plan_registers(True, "full", (1440, 1440)) == 56
    for shape in ((719, 1280), (1081, 1920), (600, 800), (2160, 3840)):
        assert plan_registers(True, "full", shape) == "auto", shape
    assert plan_registers(False, "full", (1080, 1920)) == "auto"
    fast = HBAOParams(fast_math=True, **SMALL)
    full = AOPlan(planes_gbuffer(1280, 720, [((0.0, 0.0, 1.0), (0.0, 0.0, -3.0), None)])[0], fast, radius=1.0, device=DEVICE)
    assert full.inner.kernel is lean_kernel("full", True, False, 56)
    # Half of 2560x1440 is 1280x720 texels: capped; half of 3840x2160 is 1920x1080: capped too.
    for w, h, cap in ((2560, 1440, 56), (3840, 2160, 56), (1920, 1080, "auto")):
        gb = planes_gbuffer(w, h, [((0.0, 0.0, 1.0), (0.0, 0.0, -3.0), None)])[0]
        half = AOPlan(gb, fast.replace(ao_resolution="half"), radius=1.0, device=DEVICE)
        assert half.inner.inner.kernel is lean_kernel("full", True, False, cap), (w, h)


def test_register_bands_are_disjoint_and_named():
    """Each layout's size bands in SIZE_REGISTERS are ordered, disjoint and capped within what
    the kernels are measured at; an unknown layout is refused by name."""
    for (fast_math, layout), bands in SIZE_REGISTERS.items():
        assert layout in ("full", "deinterleaved")
        for (lo, hi, cap), nxt in zip(bands, bands[1:] + ((None, None, None),)):
            assert 0 <= lo <= hi and 32 <= cap <= 255
            assert nxt[0] is None or hi < nxt[0]
            assert plan_registers(fast_math, layout, (1, lo)) == cap and plan_registers(fast_math, layout, (1, hi)) == cap
    with pytest.raises(ValueError, match="layout"):
        plan_registers(True, "tiled", (10, 10))


def test_deinterleaved_keeps_open_planes_open_and_matches_interleaved():
    for n in ((0.0, 0.0, 1.0), (0.5, -0.6, 0.62), (0.0, 0.9, 0.3)):
        gb, _ = planes_gbuffer(64, 48, [(n, (0.0, 0.0, -3.0), None)])
        for fast in (False, True):
            assert hbao_deinterleaved(gb, HBAOParams(fast_math=fast), radius=1.0, device=DEVICE).numpy().min() == 1.0
    # At 256 x 192 the 4-pixel layer spacing is small against the projected radius.
    gb = rasterize(builtin_scene("courtyard"), builtin_camera("courtyard", 256, 192), device=DEVICE)
    mask = covered(gb)
    p = HBAOParams()
    inter = hbao_raw(gb, p, device=DEVICE).numpy()
    de = hbao_deinterleaved(gb, p, device=DEVICE).numpy()
    assert np.all(np.isfinite(de)) and np.all(de[~mask] == 1.0)
    assert abs(de[mask].mean() - inter[mask].mean()) < 0.01
    blur = lambda a: bilateral_blur(a, gb, p.blur_radius, p.blur_sharpness, device=DEVICE).numpy()
    assert rmse(blur(de), blur(inter), mask) < 0.02
    fast = hbao_raw(gb, p.replace(deinterleaved=True, fast_math=True), device=DEVICE).numpy()
    assert np.abs(fast - de).max() < 1e-4


# ---------------------------------------------------------------------------------------------
# Floors and the FP32 rate
# ---------------------------------------------------------------------------------------------
def test_generated_floor_reads_the_horizon_kernels_texels():
    """Fronto-parallel plane at depth 3 with a hole, no jitter: each pixel's floor is its depth,
    its normal's components and 3 per covered texel that a step lands on, counted here in numpy
    with the kernel's addressing."""
    gb, _ = planes_gbuffer(40, 30, [((0.0, 0.0, 1.0), (0.0, 0.0, -3.0), lambda q: np.hypot(q[..., 0] - 0.3, q[..., 1]) > 0.25)])
    mask = covered(gb)
    assert (~mask).sum() > 20
    directions, steps, radius = 4, 3, 0.5
    fx = gb.intrinsics[0]
    h, w = mask.shape
    out = wp.empty((h, w), dtype=float, device=DEVICE)
    params = HBAOParams(directions=directions, steps=steps, jitter=False)
    constants = ao_constants(params, (h, w), gb.intrinsics, radius)
    launch_ao(make_kernel(HORIZON, floor=True), gbuffer_view(gb.depth, gb.normal, gb.mask), constants, out, DEVICE)

    step = np.float32(radius) * np.float32(fx) / np.float32(3.0) / np.float32(steps + 1)  # as the kernel, in float32
    expected = np.zeros((h, w))
    for j in range(h):
        for i in range(w):
            if not mask[j, i]:
                continue
            count = 0
            for k in range(directions):
                theta = np.float32(k) * np.float32(2 * math.pi) / np.float32(directions)
                for s in range(steps):
                    qx = np.float32(i + 0.5) + np.float32(s + 1) * step * np.cos(theta, dtype=np.float32)
                    qy = np.float32(j + 0.5) + np.float32(s + 1) * step * np.sin(theta, dtype=np.float32)
                    if 0 <= qx < w and 0 <= qy < h and (int(qx), int(qy)) != (i, j) and mask[int(qy), int(qx)]:
                        count += 1
            expected[j, i] = 3.0 * (1 + count) + 1.0  # normal (0, 0, 1)
    np.testing.assert_allclose(out.numpy(), expected, rtol=1e-6)


def test_lean_floors_read_the_lean_kernels_texels(courtyard):
    """The lean floors count what the lean kernels read: the interleaved one the texels of the
    generic floor (checked above against numpy), the layered one those of its layer addressing,
    counted here in numpy (float32, as the kernel) on a plane with a hole."""
    plan = AOPlan(courtyard, HBAOParams(seed=3, fast_math=True, **SMALL), device=DEVICE)
    lean_floor = plan.inner.floor().numpy()
    generic_floor = AOPlan(courtyard, HBAOParams(seed=3, **SMALL), device=DEVICE).inner.floor().numpy()
    np.testing.assert_allclose(lean_floor, generic_floor, rtol=1e-6)

    gb, _ = planes_gbuffer(26, 18, [((0.0, 0.0, 1.0), (0.0, 0.0, -3.0), lambda q: np.hypot(q[..., 0] - 0.3, q[..., 1]) > 0.25)])
    mask = covered(gb)
    h, w = mask.shape
    directions, steps, radius = 4, 3, 0.5
    params = HBAOParams(directions=directions, steps=steps, radius=radius, jitter=False, deinterleaved=True, fast_math=True)
    floor = AOPlan(gb, params, device=DEVICE).inner.floor().numpy()
    hq, wq = layer_shape((h, w))
    f32 = np.float32
    step = f32(radius) * f32(gb.intrinsics[0]) / f32(3.0) / f32(steps + 1)
    expected = np.zeros((h, w))
    for j in range(h):
        for i in range(w):
            if not mask[j, i]:
                continue
            a, b, x, y = i % 4, j % 4, i // 4, j // 4
            shift_x, shift_y = f32(0.375) - f32(0.25) * f32(a), f32(0.375) - f32(0.25) * f32(b)
            lo_x, lo_y = max(f32(0), shift_x), max(f32(0), shift_y)
            hi_x, hi_y = min(f32(wq), f32(0.25) * f32(w) + shift_x), min(f32(hq), f32(0.25) * f32(h) + shift_y)
            lx0, ly0 = f32(0.25) * f32(i + 0.5) + shift_x, f32(0.25) * f32(j + 0.5) + shift_y
            count = 0
            for k in range(directions):
                theta = f32(k) * f32(2 * math.pi) / f32(directions)
                ldx, ldy = f32(0.25) * np.cos(theta, dtype=f32), f32(0.25) * np.sin(theta, dtype=f32)
                for s_ in range(steps):
                    lx, ly = lx0 + f32(s_ + 1) * step * ldx, ly0 + f32(s_ + 1) * step * ldy
                    if not (lo_x <= lx < hi_x and lo_y <= ly < hi_y):
                        break  # a slice leaves the image once
                    tx, ty = int(lx), int(ly)
                    ti, tj = 4 * tx + a, 4 * ty + b  # may be the layer's zero padding past the image
                    if (tx, ty) != (x, y) and ti < w and tj < h and mask[tj, ti]:
                        count += 1
            expected[j, i] = 3.0 * (1 + count) + 1.0  # normal (0, 0, 1)
    assert expected[mask].max() > 3.0 * 4 + 1.0  # most steps land on the plane
    np.testing.assert_allclose(floor, expected, rtol=1e-6)


def test_floor_follows_the_jittered_draws(courtyard):
    """With jitter, the floor's steps use the draws horizon_noise reports (and the kernel uses)."""
    h, w = courtyard.depth.shape
    rotation, first = horizon_noise((h, w), seed=3, directions=4, jitter=True, device=DEVICE)
    r, f = rotation.numpy(), first.numpy()
    assert 0.0 <= r.min() and r.max() < 2 * math.pi / 4 and 0.0 <= f.min() and f.max() < 1.0
    assert np.std(r) > 0.3 and np.std(f) > 0.2  # a different draw per pixel
    plan = AOPlan(courtyard, HBAOParams(seed=3, **SMALL), device=DEVICE)
    floor = plan.inner.floor().numpy()
    mask = covered(courtyard)
    depth = courtyard.depth.numpy()
    assert np.all(floor[~mask] == 0.0)
    normal_sum = courtyard.normal.numpy().sum(-1)
    # Between the centre alone and the centre plus every step on the farthest surface.
    samples = (floor - normal_sum - depth)[mask]
    assert samples.min() >= 0.0 and samples.max() <= 12 * depth[mask].max()
    assert np.mean(samples > 0) > 0.9


def test_fp32_rate_runs_the_fma_chains():
    r = fp32_rate(DEVICE, threads=64, iterations=100, repeats=2)
    assert math.isfinite(r["gflops"]) and r["gflops"] > 0.0
    x0 = np.arange(64, dtype=np.float32) * np.float32(1e-9)
    chains = [x0 + np.float32(0.1 * c) if c else x0 for c in range(FMA_CHAINS)]
    for _ in range(100):
        chains = [x * np.float32(0.999) + np.float32(1e-3) for x in chains]
    np.testing.assert_allclose(r["out"].numpy(), sum(chains), rtol=1e-5)
