"""The ray-traced reference against closed forms (open plane, right-angle corner) and Embree."""

import math

import numpy as np
import pytest
import warp as wp

from hbao_warp import Camera, Scene
from hbao_warp.camera import view_ray
from hbao_warp.raster import GBuffer, rasterize
from hbao_warp.scene import builtin_camera, builtin_scene
from hbao_warp.reference import (
    RayTracer,
    ReferenceResult,
    reference_ao,
    reference_ao_cached,
    reference_ao_embree,
    reference_key,
)

DEVICE = "cpu"
R = 1.0
L = 12.0  # half-extent of the corner's floor and wall: "infinite" next to R


# -- test G-buffers: first hits of the pixel-centre rays on the same triangles -----------------


@wp.kernel
def _cast_gbuffer(
    mesh: wp.uint64,
    intr: wp.vec4,
    near: float,
    far: float,
    depth: wp.array2d(dtype=float),
    normal: wp.array2d(dtype=wp.vec3),
    mask: wp.array2d(dtype=wp.bool),
    face: wp.array2d(dtype=wp.int32),
):
    j, i = wp.tid()
    # view_ray has z = -1, so the hit parameter t is the linear depth.
    d = view_ray(float(i) + 0.5, float(j) + 0.5, intr)
    q = wp.mesh_query_ray(mesh, wp.vec3(0.0), d, 1.0e30)
    if q.result and q.t >= near and q.t <= far:
        n = q.normal
        if wp.dot(n, d) > 0.0:
            n = -n
        depth[j, i] = q.t
        normal[j, i] = n
        mask[j, i] = True
        face[j, i] = q.face
    else:
        face[j, i] = -1


def cast_gbuffer(scene, camera):
    mesh = wp.Mesh(
        points=wp.array(camera.to_view(scene.vertices).astype(np.float32), dtype=wp.vec3, device=DEVICE),
        indices=wp.array(scene.faces.reshape(-1), dtype=wp.int32, device=DEVICE),
    )
    shape = (camera.height, camera.width)
    depth = wp.zeros(shape, dtype=float, device=DEVICE)
    normal = wp.zeros(shape, dtype=wp.vec3, device=DEVICE)
    mask = wp.zeros(shape, dtype=wp.bool, device=DEVICE)
    face = wp.zeros(shape, dtype=wp.int32, device=DEVICE)
    wp.launch(_cast_gbuffer, dim=shape, device=DEVICE,
              inputs=[mesh.id, camera.intrinsics_wp, camera.near, camera.far, depth, normal, mask, face])
    return GBuffer(depth, normal, mask, face, camera.intrinsics, camera, scene.width)


# -- scenes ---------------------------------------------------------------------------------


def quad(a, b, c, d):
    return [a, b, c, d], [[0, 1, 2], [0, 2, 3]]


def merge(*parts):
    verts, faces = [], []
    for v, f in parts:
        faces.append(np.asarray(f) + sum(len(x) for x in verts))
        verts.append(np.asarray(v, dtype=np.float64))
    return np.concatenate(verts), np.concatenate(faces)


def corner_scene():
    """Floor y = 0 (x >= 0) and wall x = 0 (y >= 0): faces 0-1 are the floor, 2-3 the wall."""
    floor = quad((0, 0, -L), (0, 0, L), (L, 0, L), (L, 0, -L))
    wall = quad((0, 0, -L), (0, L, -L), (0, L, L), (0, 0, L))
    v, f = merge(floor, wall)
    return Scene(v.astype(np.float32), f, "corner")


CORNER = corner_scene()
CORNER_CAMERA = Camera(eye=(2.6, 1.9, 1.6), target=(0.55, 0.35, 0.0), fov_y=55.0, width=48, height=48, near=0.1, far=60.0)


@pytest.fixture(scope="module")
def corner():
    g = cast_gbuffer(CORNER, CORNER_CAMERA)
    mask = g.mask.numpy().astype(bool)
    face = g.triangle_id.numpy()
    world = CORNER_CAMERA.to_world(g.view_positions().reshape(-1, 3)).reshape(*mask.shape, 3)
    # Distance to the other plane: the wall for floor points, the floor for wall points.
    dist = np.where(face <= 1, world[..., 0], world[..., 1])
    # Away from the far edges the finite planes look infinite within R.
    inside = mask & (np.abs(world[..., 2]) < L - 1.5 * R)
    assert inside.sum() > 0.9 * mask.sum() > 0.5 * mask.size
    return g, dist, inside


def corner_visibility(c, weighting, attenuation):
    """Closed-form visibility of a corner point at distance c = d/R (c < 1) from the other plane.

    A direction hits the other plane at r = d / x, x its component towards that plane. Over the
    hemisphere, x is uniform on [-1, 1] for uniform weighting and has density 2 sqrt(1 - x^2) / pi
    (the projected disc) for cosine weighting, so occlusion = integral over x in [c, 1] of
    W(c R / x) times that density.
    """
    c = np.asarray(c, dtype=np.float64)
    if weighting == "uniform":
        if attenuation == "none":
            occ = (1 - c) / 2
        elif attenuation == "linear":
            occ = (1 - c + c * np.log(np.maximum(c, 1e-300))) / 2
        else:
            occ = (1 - c) ** 2 / 2
        return 1 - occ
    if attenuation == "none":  # area of the disc segment x > c over pi
        return 1 - (np.arccos(c) - c * np.sqrt(1 - c**2)) / np.pi
    # Numerical quadrature (midpoint rule, x = c + (1 - c) s; error ~1e-5, far below the noise).
    s = (np.arange(4000) + 0.5) / 4000
    x = c[..., None] + (1 - c[..., None]) * s
    w = 1 - c[..., None] / x if attenuation == "linear" else 1 - (c[..., None] / x) ** 2
    return 1 - (1 - c) * np.mean(w * 2 * np.sqrt(1 - x**2) / np.pi, axis=-1)


def expected_corner(dist, weighting, attenuation):
    c = np.clip(dist / R, 0.0, 1.0)
    return np.where(dist < R, corner_visibility(np.minimum(c, 1 - 1e-12), weighting, attenuation), 1.0)


# -- closed forms of the expected values themselves ------------------------------------------


def test_corner_closed_forms_agree_with_brute_force_sampling():
    """The formulas used below against a direct Monte Carlo integral of the corner (numpy only)."""
    rng = np.random.default_rng(1)
    u1, u2 = rng.random((2, 400_000))
    for weighting in ("uniform", "cosine"):
        cos_t = u1 if weighting == "uniform" else np.sqrt(1 - u1)
        x = np.sqrt(1 - cos_t**2) * np.cos(2 * np.pi * u2)  # component towards the wall
        for attenuation in ("none", "linear", "quadratic"):
            for c in (0.1, 0.5, 0.8):
                r = np.where(x > 0, c / np.maximum(x, 1e-30), np.inf)
                w = {"none": 1.0, "linear": 1 - r, "quadratic": 1 - r**2}[attenuation] * np.ones_like(r)
                mc = 1 - np.mean(np.where(r < 1, w, 0.0))
                assert abs(mc - corner_visibility(c, weighting, attenuation)) < 3e-3, (weighting, attenuation, c)
    # The limit R -> infinity (c = 0): half the hemisphere is wall for both weightings.
    assert corner_visibility(0.0, "uniform", "none") == pytest.approx(0.5)
    assert corner_visibility(0.0, "cosine", "none") == pytest.approx(0.5)
    # At c = 1/2 they differ: 3/4 against 1 - (pi/3 - sqrt(3)/4)/pi.
    assert corner_visibility(0.5, "uniform", "none") == pytest.approx(0.75)
    assert corner_visibility(0.5, "cosine", "none") == pytest.approx(1 - (np.pi / 3 - np.sqrt(3) / 4) / np.pi)


# -- open plane: nothing to hit -----------------------------------------------------------------


def tilted_grid_plane(n=12, size=40.0, offset=(30.0, -5.0, 20.0)):
    """A tessellated plane far from the origin with an oblique normal: float32 rounding everywhere."""
    s = np.linspace(-size / 2, size / 2, n + 1)
    gx, gz = np.meshgrid(s, s)
    pts = np.stack([gx.ravel(), np.zeros(gx.size), gz.ravel()], axis=1)
    axis = np.array([0.3, 0.2, 0.9]) / np.linalg.norm([0.3, 0.2, 0.9])
    angle = 0.7  # Rodrigues rotation: the plane is not axis-aligned
    k = np.array([[0, -axis[2], axis[1]], [axis[2], 0, -axis[0]], [-axis[1], axis[0], 0]])
    rot = np.eye(3) + math.sin(angle) * k + (1 - math.cos(angle)) * k @ k
    pts = pts @ rot.T + np.asarray(offset)
    idx = np.arange((n + 1) ** 2).reshape(n + 1, n + 1)
    a, b, c, d = idx[:-1, :-1].ravel(), idx[:-1, 1:].ravel(), idx[1:, 1:].ravel(), idx[1:, :-1].ravel()
    faces = np.concatenate([np.stack([a, b, c], 1), np.stack([a, c, d], 1)])
    normal = rot @ np.array([0.0, 1.0, 0.0])
    return Scene(pts.astype(np.float32), faces, "plane"), normal, np.asarray(offset)


@pytest.mark.parametrize("weighting", ["uniform", "cosine"])
@pytest.mark.parametrize("attenuation", ["none", "linear", "quadratic"])
def test_open_plane_is_exactly_unoccluded(weighting, attenuation):
    scene, normal, centre = tilted_grid_plane()
    camera = Camera(eye=tuple(centre + 6.0 * normal + (2.0, 1.0, 3.0)), target=tuple(centre), fov_y=50.0,
                    width=32, height=32, near=0.1, far=100.0)
    g = cast_gbuffer(scene, camera)
    # A radius larger than the view distance: every ray could reach far over the plane.
    res = reference_ao(scene, camera, radius=20.0, weighting=weighting, attenuation=attenuation,
                       samples=64, gbuffer=g, device=DEVICE)
    assert res.mask.sum() > 0.9 * res.mask.size
    assert np.all(res.visibility == 1.0)
    assert np.all(res.stderr == 0.0)
    assert res.samples == 64


# -- the corner ---------------------------------------------------------------------------------


@pytest.mark.parametrize(
    "weighting,attenuation",
    [("uniform", "none"), ("uniform", "linear"), ("uniform", "quadratic"), ("cosine", "none"), ("cosine", "quadratic")],
)
def test_corner_matches_closed_form(corner, weighting, attenuation):
    g, dist, inside = corner
    n = 256
    res = reference_ao(CORNER, CORNER_CAMERA, R, weighting=weighting, attenuation=attenuation, samples=n,
                       gbuffer=g, device=DEVICE)
    expected = expected_corner(dist, weighting, attenuation)
    near = inside & (dist < 0.97 * R)
    far = inside & (dist > 1.001 * R)
    assert near.sum() > 300 and far.sum() > 100
    # Beyond R nothing is within reach: exactly 1, zero error.
    assert np.all(res.visibility[far] == 1.0) and np.all(res.stderr[far] == 0.0)
    err = res.visibility[near] - expected[near]
    se = res.stderr[near]
    # Per pixel: within 3 reported standard errors (pixels with se = 0 saw no hit at all and must
    # then be within 3 / n, the resolution of n samples, of the truth).
    ok = np.where(se > 0, np.abs(err) <= 3 * se, np.abs(err) <= 3.0 / n)
    assert ok.mean() >= 0.97, f"only {ok.mean():.3f} of pixels within 3 sigma"
    # Over the image: no bias beyond 4 standard errors of the pixel mean.
    assert abs(err.mean()) <= 4 * np.sqrt(np.sum(se**2)) / err.size
    # The reported error is honest: close to the true per-pixel error for attenuation "none",
    # where each sample is a Bernoulli(1 - expected) draw.
    if attenuation == "none":
        p = 1 - expected[near]
        true_se = np.sqrt(p * (1 - p) / n)
        assert np.median(se / true_se) == pytest.approx(1.0, abs=0.08)


def test_cosine_and_uniform_differ_by_the_closed_form(corner):
    g, dist, inside = corner
    kw = dict(attenuation="none", samples=512, gbuffer=g, device=DEVICE)
    uni = reference_ao(CORNER, CORNER_CAMERA, R, weighting="uniform", **kw)
    cos = reference_ao(CORNER, CORNER_CAMERA, R, weighting="cosine", **kw)
    band = inside & (dist > 0.2 * R) & (dist < 0.8 * R)
    assert band.sum() > 100
    predicted = expected_corner(dist, "cosine", "none") - expected_corner(dist, "uniform", "none")
    assert predicted[band].min() > 0.02  # cosine sees less of a grazing wall
    diff = (cos.visibility - uni.visibility)[band]
    se = np.sqrt(np.sum(cos.stderr[band] ** 2 + uni.stderr[band] ** 2)) / band.sum()
    assert abs(diff.mean() - predicted[band].mean()) <= 4 * se
    assert diff.mean() > 10 * se  # and the difference is far outside the noise


def test_stratified_sampler_is_honest_and_less_noisy(corner):
    g, dist, inside = corner
    near = inside & (dist < 0.97 * R)
    expected = expected_corner(dist, "uniform", "quadratic")[near]
    kw = dict(attenuation="quadratic", samples=512, batch=32, gbuffer=g, device=DEVICE)
    strat = reference_ao(CORNER, CORNER_CAMERA, R, sampler="stratified", **kw)
    rand = reference_ao(CORNER, CORNER_CAMERA, R, sampler="random", **kw)
    err_s = strat.visibility[near] - expected
    err_r = rand.visibility[near] - expected
    se = strat.stderr[near]
    # Honest on aggregate: the RMS reported error matches the RMS actual error, and no bias.
    assert np.sqrt(np.mean(err_s**2)) / np.sqrt(np.mean(se**2)) == pytest.approx(1.0, abs=0.2)
    assert abs(err_s.mean()) <= 4 * np.sqrt(np.sum(se**2)) / err_s.size
    # Per pixel mostly within 3 sigma. Sixteen batch replicates give a noisy error estimate, and
    # where an occluder's edge lines up with the strata (next to the crease) all batches can
    # agree, so a pixel may report se = 0 with an error below one stratum's worth (1 / batch).
    ok = np.where(se > 0, np.abs(err_s) <= 3 * se, np.abs(err_s) <= 1.0 / 32)
    assert ok.mean() >= 0.95
    # Less noisy than independent rays at the same count, by the actual error.
    assert np.sqrt(np.mean(err_s**2)) < 0.4 * np.sqrt(np.mean(err_r**2))  # measured: 0.19 to 0.21


# -- the progressive estimator ----------------------------------------------------------------


def test_stderr_shrinks_like_one_over_sqrt_n(corner):
    g, dist, inside = corner
    near = inside & (dist < 0.9 * R)
    kw = dict(attenuation="none", gbuffer=g, device=DEVICE, batch=32)
    small = reference_ao(CORNER, CORNER_CAMERA, R, samples=64, **kw)
    large = reference_ao(CORNER, CORNER_CAMERA, R, samples=1024, **kw)
    assert (small.samples, large.samples) == (64, 1024)
    assert not small.converged and not large.converged  # no target was set
    ratio = np.mean(small.stderr[near]) / np.mean(large.stderr[near])
    assert ratio == pytest.approx(4.0, rel=0.03)


def test_target_stderr_stops_early(corner):
    g, _, _ = corner
    kw = dict(attenuation="none", gbuffer=g, device=DEVICE, batch=32)
    res = reference_ao(CORNER, CORNER_CAMERA, R, samples=4096, target_stderr=0.05, **kw)
    # Binary samples have standard deviation <= 1/2, so the sample estimate is <= 0.5 / sqrt(n - 1):
    # 128 rays always meet 0.05. At 64 the corner's half-occluded pixels (~0.063) cannot.
    assert res.converged
    assert 64 < res.samples <= 128 and res.samples % 32 == 0
    assert res.max_stderr <= 0.05
    # An unreachable target runs to the sample budget and says so.
    res = reference_ao(CORNER, CORNER_CAMERA, R, samples=128, target_stderr=1e-4, **kw)
    assert not res.converged and res.samples == 128 and res.max_stderr > 1e-4
    # One sample: the spread is unknown and the reported error is the bound 1/2, not 0.
    res = reference_ao(CORNER, CORNER_CAMERA, R, samples=1, **kw)
    assert res.samples == 1 and np.all(res.stderr[res.mask] == 0.5)
    # At least two batches, even when the first would already do.
    res = reference_ao(CORNER, CORNER_CAMERA, R, samples=4096, target_stderr=0.9, **kw)
    assert res.converged and res.samples == 64


def test_seeds_are_reproducible(corner):
    g, dist, inside = corner
    kw = dict(attenuation="quadratic", samples=64, gbuffer=g, device=DEVICE)
    a = reference_ao(CORNER, CORNER_CAMERA, R, seed=3, **kw)
    b = reference_ao(CORNER, CORNER_CAMERA, R, seed=3, **kw)
    c = reference_ao(CORNER, CORNER_CAMERA, R, seed=4, **kw)
    assert np.array_equal(a.visibility, b.visibility) and np.array_equal(a.stderr, b.stderr)
    near = inside & (dist < 0.9 * R)
    assert np.mean(a.visibility[near] != c.visibility[near]) > 0.9


def test_ray_tracer_launches_give_reference_ao_images(corner):
    """RayTracer is what reference_ao loops over: one launch of N stratified rays is its image with
    one batch of N, and batches traced by hand are its batches."""
    g, dist, inside = corner
    tracer = RayTracer(CORNER, CORNER_CAMERA, R, attenuation="linear", gbuffer=g)
    one = reference_ao(CORNER, CORNER_CAMERA, R, attenuation="linear", samples=8, batch=8, sampler="stratified",
                       seed=5, gbuffer=g, device=DEVICE)
    assert np.array_equal(tracer.image(8, seed=5), one.visibility)
    tracer.reset()
    for b in range(3):
        tracer.trace(4, seed=2, batch_index=b, stratified=False)
    tracer.statistics(3, 4, stratified=False, target_stderr=1e-9)
    three = reference_ao(CORNER, CORNER_CAMERA, R, attenuation="linear", samples=12, batch=4, seed=2, gbuffer=g,
                         device=DEVICE)
    assert np.array_equal(tracer.visibility.numpy(), three.visibility)
    assert np.array_equal(tracer.stderr.numpy(), three.stderr)
    near = inside & (dist < 0.5 * R)  # occluded pixels, whose error is not zero after 12 rays
    assert tracer.unconverged_pixels() >= int(near.sum()) > 0
    with pytest.raises(ValueError, match="rays"):
        tracer.trace(0)
    with pytest.raises(ValueError, match="radius"):
        RayTracer(CORNER, CORNER_CAMERA, -1.0, gbuffer=g)


@pytest.mark.parametrize("attenuation", ["none", "quadratic"])
def test_ray_throughput_options_give_the_same_image(attenuation):
    """The BVH's constructor, the threads' pixel order and the any-hit query change the speed
    only: the same rays find the same hits. A 37 x 29 image, so the tiles overhang both edges."""
    scene = builtin_scene("room")
    camera = builtin_camera("room", 37, 29)
    g = rasterize(scene, camera, device=DEVICE)
    plain = RayTracer(scene, camera, 1.0, attenuation=attenuation, gbuffer=g).image(16, seed=4)
    assert 0.1 < plain[g.mask.numpy()].mean() < 0.99  # the room occludes: the images say something
    for options in ({"order": "tiles"}, {"bvh": "median"}, {"bvh": "lbvh"}, {"anyhit": False},
                    {"bvh": "median", "order": "tiles", "anyhit": False}):
        image = RayTracer(scene, camera, 1.0, attenuation=attenuation, gbuffer=g, **options).image(16, seed=4)
        assert np.array_equal(image, plain), options
    with pytest.raises(ValueError, match="bvh"):
        RayTracer(scene, camera, 1.0, gbuffer=g, bvh="octree")
    with pytest.raises(ValueError, match="order"):
        RayTracer(scene, camera, 1.0, gbuffer=g, order="columns")


def test_disk_cache_round_trip(corner, tmp_path):
    g, _, _ = corner
    kw = dict(attenuation="linear", samples=64, gbuffer=g, device=DEVICE)
    first = reference_ao_cached(CORNER, CORNER_CAMERA, R, tmp_path, **kw)
    files = list(tmp_path.glob("*.npz"))
    assert len(files) == 1
    again = reference_ao_cached(CORNER, CORNER_CAMERA, R, tmp_path, **kw)
    assert np.array_equal(first.visibility, again.visibility) and np.array_equal(first.mask, again.mask)
    assert (again.samples, again.radius, again.attenuation) == (64, R, "linear")
    # Changing what is estimated changes the key.
    keys = {
        reference_key(CORNER, CORNER_CAMERA, R),
        reference_key(CORNER, CORNER_CAMERA, 2 * R),
        reference_key(CORNER, CORNER_CAMERA, R, seed=1),
        reference_key(CORNER, CORNER_CAMERA, R, weighting="cosine"),
        reference_key(CORNER, CORNER_CAMERA.with_resolution(32, 32), R),
        reference_key(CORNER.transformed(scale=2.0), CORNER_CAMERA, R),
    }
    assert len(keys) == 6


def test_device_results_are_float_numpy(corner):
    g, _, _ = corner
    res = reference_ao(CORNER, CORNER_CAMERA, R, samples=32, batch=16, gbuffer=g, device=DEVICE)
    assert isinstance(res, ReferenceResult)
    assert res.visibility.dtype == np.float32 and res.stderr.dtype == np.float32
    assert res.visibility.shape == (48, 48) and res.mask.dtype == bool
    assert np.all(np.isfinite(res.visibility)) and np.all((res.visibility >= 0) & (res.visibility <= 1))
    assert np.all(res.visibility[~res.mask] == 1.0)


@pytest.mark.parametrize(
    "kw,name",
    [
        (dict(radius=0.0), "radius"),
        (dict(radius=float("inf")), "radius"),
        (dict(weighting="cos"), "weighting"),
        (dict(attenuation="gauss"), "attenuation"),
        (dict(samples=0), "samples"),
        (dict(target_stderr=0.0), "target_stderr"),
        (dict(batch=0), "batch"),
        (dict(seed=-1), "seed"),
        (dict(sampler="sobol"), "sampler"),
    ],
)
def test_bad_arguments_raise(corner, kw, name):
    g, _, _ = corner
    args = dict(radius=R, gbuffer=g, device=DEVICE) | kw
    with pytest.raises(ValueError, match=name):
        reference_ao(CORNER, CORNER_CAMERA, **args)


def test_rasterised_gbuffer_gives_the_same_image(corner):
    """Without a G-buffer the scene is rasterised: the same surface points, so the same rays."""
    g, _, _ = corner
    kw = dict(attenuation="quadratic", samples=64, device=DEVICE)
    cast = reference_ao(CORNER, CORNER_CAMERA, R, gbuffer=g, **kw)
    raster = reference_ao(CORNER, CORNER_CAMERA, R, **kw)
    assert np.array_equal(cast.mask, raster.mask)
    diff = np.abs(cast.visibility - raster.visibility)[cast.mask]
    # Same seed and the same points up to float rounding: rays only differ where one grazes an edge.
    assert np.mean(diff < 1e-5) > 0.98 and diff.max() < 0.05


def test_gbuffer_of_another_camera_is_rejected(corner):
    g, _, _ = corner
    with pytest.raises(ValueError, match="gbuffer"):
        reference_ao(CORNER, CORNER_CAMERA.with_resolution(32, 32), R, gbuffer=g, device=DEVICE)
    moved = Camera(eye=(2.7, 1.9, 1.6), target=CORNER_CAMERA.target, fov_y=55.0, width=48, height=48,
                   near=0.1, far=60.0)
    with pytest.raises(ValueError, match="gbuffer"):
        reference_ao(CORNER, moved, R, gbuffer=g, device=DEVICE)


# -- Embree cross-check -------------------------------------------------------------------------


def boxes_scene():
    """The corner with two boxes standing on the floor, one against the wall."""
    import trimesh

    parts = [(CORNER.vertices, CORNER.faces)]
    for extents, centre in [((0.6, 0.8, 0.6), (0.3, 0.4, 0.5)), ((0.5, 0.5, 0.9), (1.3, 0.25, -0.4))]:
        box = trimesh.creation.box(extents=extents)
        parts.append((box.vertices + np.asarray(centre), box.faces))
    v, f = merge(*parts)
    return Scene(v.astype(np.float32), f, "boxes")


@pytest.mark.parametrize("weighting,attenuation", [("uniform", "quadratic"), ("cosine", "none")])
def test_warp_matches_embree(weighting, attenuation):
    try:
        import embreex  # noqa: F401
    except ImportError:
        pytest.skip("embreex is not installed (pip install hbao-warp[embree]); no Embree cross-check")
    scene = boxes_scene()
    g = cast_gbuffer(scene, CORNER_CAMERA)
    kw = dict(weighting=weighting, attenuation=attenuation, samples=256, gbuffer=g)
    a = reference_ao(scene, CORNER_CAMERA, R, device=DEVICE, **kw)
    b = reference_ao_embree(scene, CORNER_CAMERA, R, seed=7, **kw)
    m = a.mask
    assert np.array_equal(m, b.mask)
    occluded = m & (a.visibility < 1)
    assert occluded.sum() > 0.5 * m.sum()
    se = np.sqrt(a.stderr**2 + b.stderr**2)[m]
    diff = (a.visibility - b.visibility)[m]
    assert abs(diff.mean()) <= 4 * np.sqrt(np.sum(se**2)) / diff.size
    assert np.mean(np.abs(diff) <= 4 * se + 1e-6) >= 0.99


# -- the disk cache checks what it reads -------------------------------------------------------


def _entry_faults(path, other):
    """Ways a cache entry goes bad: (name, how to damage the file at ``path``); ``other`` is a
    valid entry of another radius."""
    data = path.read_bytes()

    def rewrite(**changes):
        with np.load(path, allow_pickle=False) as z:
            fields = {k: z[k] for k in z.files}
        fields.update(changes)
        np.savez_compressed(path, **fields)

    with np.load(path, allow_pickle=False) as z:
        vis = z["visibility"]
    return [
        ("truncated", lambda: path.write_bytes(data[: len(data) // 2])),
        ("zeroed", lambda: path.write_bytes(b"\0" * len(data))),
        ("empty", lambda: path.write_bytes(b"")),
        ("wrongly shaped", lambda: rewrite(visibility=vis[:-1], stderr=np.zeros_like(vis[:-1]))),
        ("visibility above 1", lambda: rewrite(visibility=np.where(vis < 1, vis + 1.5, vis).astype(np.float32))),
        ("not finite", lambda: rewrite(visibility=np.full_like(vis, np.nan))),
        ("another radius under this key", lambda: path.write_bytes(other.read_bytes())),
        ("an older format", lambda: rewrite(provenance=np.array("{}"))),
    ]


@pytest.mark.parametrize("fault", range(8))
def test_a_bad_cache_entry_is_set_aside_named_and_traced_again(corner, tmp_path, fault):
    from hbao_warp.reference import ReferenceCacheWarning

    g, _, _ = corner
    kw = dict(attenuation="linear", samples=16, gbuffer=g, device=DEVICE)
    good = reference_ao_cached(CORNER, CORNER_CAMERA, R, tmp_path / "a", **kw)
    other = reference_ao_cached(CORNER, CORNER_CAMERA, 0.5 * R, tmp_path / "b", **kw)
    assert not np.array_equal(good.visibility, other.visibility)
    (path,) = (tmp_path / "a").glob("*.npz")
    name, damage = _entry_faults(path, next((tmp_path / "b").glob("*.npz")))[fault]
    damage()
    with pytest.warns(ReferenceCacheWarning, match=rf"reference cache entry .*{path.name} .*set aside as "
                                                    rf"{path.name}.rejected and traced again"):
        again = reference_ao_cached(CORNER, CORNER_CAMERA, R, tmp_path / "a", **kw)
    assert not again.cached
    assert np.array_equal(again.visibility, good.visibility), name  # traced again: the same rays
    assert (tmp_path / "a" / f"{path.name}.rejected").exists()
    third = reference_ao_cached(CORNER, CORNER_CAMERA, R, tmp_path / "a", **kw)  # the new entry is good
    assert third.cached and np.array_equal(third.visibility, good.visibility)


def test_the_entry_records_its_provenance_and_a_mismatch_is_named(corner, tmp_path):
    import json

    from hbao_warp.reference import ReferenceCacheWarning, reference_cache_path

    g, _, _ = corner
    kw = dict(attenuation="quadratic", samples=8, gbuffer=g, device=DEVICE)
    path = reference_cache_path(CORNER, CORNER_CAMERA, R, tmp_path, **kw)
    reference_ao_cached(CORNER, CORNER_CAMERA, R, tmp_path, **kw)
    with np.load(path, allow_pickle=False) as z:
        record = json.loads(str(z["provenance"]))
        fields = {k: z[k] for k in z.files}
    assert record["radius"] == R and record["attenuation"] == "quadratic" and record["weighting"] == "uniform"
    assert record["samples"] == 8 and record["seed"] == 0 and record["resolution"] == [48, 48]
    assert set(record) >= {"format_version", "scene_sha256", "camera", "gbuffer_sha256", "sampler", "batch"}
    fields["provenance"] = np.array(json.dumps({**record, "attenuation": "linear"}))
    np.savez_compressed(path, **fields)
    with pytest.warns(ReferenceCacheWarning, match="computed with attenuation = 'linear', not 'quadratic'"):
        reference_ao_cached(CORNER, CORNER_CAMERA, R, tmp_path, **kw)


def test_a_failed_cache_write_leaves_no_temporary(corner, tmp_path, monkeypatch):
    g, _, _ = corner

    def full(*a, **k):
        raise OSError(28, "No space left on device")

    monkeypatch.setattr(np, "savez_compressed", full)
    with pytest.raises(OSError, match="No space left"):
        reference_ao_cached(CORNER, CORNER_CAMERA, R, tmp_path, samples=4, gbuffer=g, device=DEVICE)
    assert list(tmp_path.iterdir()) == []


def test_one_bound_on_work(corner):
    from hbao_warp.reference import REFERENCE_MAX_RAYS, REFERENCE_MAX_SAMPLES, check_reference_work

    g, _, _ = corner
    with pytest.raises(ValueError, match=r"samples .*must be an integer \[1, 65536\], got 1000000000000"):
        reference_ao(CORNER, CORNER_CAMERA, R, samples=10**12, gbuffer=g, device=DEVICE)
    check_reference_work(REFERENCE_MAX_SAMPLES, 1024, 1024)  # 2**36 rays: at the limit
    assert REFERENCE_MAX_SAMPLES * 1024 * 1024 == REFERENCE_MAX_RAYS
    with pytest.raises(ValueError, match=r"samples=65536 rays a pixel at 1025x1024 is 6.88e\+10 rays, more than the limit .*REFERENCE_MAX_RAYS"):
        check_reference_work(REFERENCE_MAX_SAMPLES, 1025, 1024)
    big = CORNER_CAMERA.with_resolution(4096, 4096)
    with pytest.raises(ValueError, match="REFERENCE_MAX_RAYS"):
        reference_ao(CORNER, big, R, samples=4097)  # refused before the G-buffer is rasterised


@pytest.mark.parametrize("height", [1e-4, 1e-5, 1e-6])
def test_an_eye_next_to_a_floor_still_sees_it_open(height):
    """The floor's own rounding (its vertices are ~1 from the eye) exceeded the offset relative
    to |P| when the eye was within 1e-4 to 1e-6 of it: the reference dropped from 1 to 0.56."""
    plane = Scene(np.array([[-1, 0, -1], [1, 0, -1], [1, 0, 1], [-1, 0, 1]], np.float32),
                  np.array([[0, 2, 1], [0, 3, 2]]), "floor")
    cam = Camera(eye=(0.0, height, 0.9), target=(0.0, 0.0, 0.0), fov_y=60, width=32, height=24,
                 near=0.01 * height, far=10.0)
    res = reference_ao(plane, cam, 0.1, samples=64, device=DEVICE)
    assert res.mask.sum() > 300 and np.all(res.visibility[res.mask] == 1.0)
