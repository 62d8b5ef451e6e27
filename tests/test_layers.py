"""The rasteriser's guard band and depth layers: the ordinary G-buffer unchanged, the margin and the
layers against ray casting through the mesh with all hits, and analytic slabs."""

import math

import numpy as np
import pytest

from hbao_warp import Camera, Scene
from hbao_warp.raster import MAX_GUARD_PIXELS, MAX_LAYERS, guard_band_pixels, rasterize
from hbao_warp.scene import builtin_camera, builtin_scene

from raycast import raycast

def all_hits(scene, camera, chunk=256):
    """Every surface along each pixel-centre ray, coincident ones included: depth (K, H, W) sorted
    (0: none) and whether each is a front face. Brute force (Moller-Trumbore against every
    triangle, in float64), independent of the rasteriser and of any BVH, which reports one of two
    coincident faces only (a box standing on a floor, a crate against a wall)."""
    origin, dirs = camera.pixel_rays()
    d = dirs.reshape(-1, 3)
    v = camera.to_world(camera.to_view(scene.vertices))  # float64 world positions
    a, b, c = (v[scene.faces[:, k]] for k in range(3))
    e1, e2 = b - a, c - a
    normal = np.cross(e1, e2)
    s = origin - a
    q = np.cross(s, e1)
    rows = []
    for lo in range(0, len(d), chunk):
        dd = d[lo:lo + chunk, None, :]
        p = np.cross(dd, e2[None])
        det = np.einsum("rtk,tk->rt", p, e1)
        with np.errstate(divide="ignore", invalid="ignore"):
            inv = 1.0 / det
            u = np.einsum("rtk,tk->rt", p, s) * inv
            w = np.einsum("rtk,tk->rt", np.broadcast_to(dd, p.shape), q) * inv
            t = np.einsum("tk,tk->t", e2, q)[None] * inv
        hit = (np.abs(det) > 1e-14) & (u >= 0) & (w >= 0) & (u + w <= 1) & (t > 0)
        z = np.where(hit, t * (dd @ camera.forward), np.inf)
        front = np.einsum("rk,tk->rt", d[lo:lo + chunk], normal) < 0
        order = np.argsort(z, axis=1)
        rows.append((np.take_along_axis(z, order, 1), np.take_along_axis(front, order, 1)))
    z = np.concatenate([r[0] for r in rows])
    front = np.concatenate([r[1] for r in rows])
    keep = int(np.isfinite(z).sum(axis=1).max())
    z, front = z[:, :keep], front[:, :keep]
    z[~np.isfinite(z)] = 0.0
    shape = (keep, camera.height, camera.width)
    return z.T.reshape(shape), front.T.reshape(shape)


def expected_layers(depth, front, count, eps=1e-5):
    """The layers the rasteriser's rule makes of one pixel's hits (sorted by depth): layer 0 the
    first surface, then the first back face behind each layer and the first front face behind that."""
    hits = [(z, f) for z, f in zip(depth, front) if z > 0]
    fronts, backs = np.zeros(count), np.zeros(count)
    if not hits:
        return fronts, backs
    fronts[0] = hits[0][0]
    for p in range(count):
        behind = fronts[p]
        if behind <= 0:
            break
        backs[p] = next((z for z, f in hits if not f and z > behind + eps * behind), 0.0)
        if p + 1 < count and backs[p] > 0:
            fronts[p + 1] = next((z for z, f in hits if f and z > backs[p] + eps * backs[p]), 0.0)
    return fronts, backs


def slab_scene(top=0.3, thickness=0.05, half=0.5):
    """A closed slab (a box) of the given thickness floating over a larger floor quad facing +y."""
    lo, hi = (-half, top - thickness, -half), (half, top, half)
    corners = np.array([[x, y, z] for x in (lo[0], hi[0]) for y in (lo[1], hi[1]) for z in (lo[2], hi[2])])
    quads = np.array([[0, 1, 3, 2], [4, 6, 7, 5], [0, 4, 5, 1], [2, 3, 7, 6], [0, 2, 6, 4], [1, 5, 7, 3]])
    box = np.concatenate([quads[:, [0, 1, 2]], quads[:, [0, 2, 3]]])
    floor = np.array([[-2, 0, -2], [-2, 0, 2], [2, 0, 2], [2, 0, -2]], float)
    vertices = np.concatenate([corners, floor]).astype(np.float32)
    faces = np.concatenate([box, np.array([[8, 9, 10], [8, 10, 11]])]).astype(np.int32)
    return Scene(vertices, faces, "slab")


def test_default_outputs_unchanged_by_guard_band_and_layers():
    scene = builtin_scene("courtyard")
    camera = builtin_camera("courtyard", 64, 48)
    plain = rasterize(scene, camera, device="cpu").numpy()
    for kw in ({"guard_band": 0}, {"guard_band": 9}, {"guard_band": 0.2}, {"layers": 3}, {"guard_band": 5, "layers": 2}):
        g = rasterize(scene, camera, device="cpu", **kw)
        out = g.numpy()
        for name in plain:
            assert np.array_equal(out[name], plain[name]), (kw, name)
        assert (g.guard is None) == (g.margin == 0)
        if g.guard is not None:
            grown = g.guard.numpy()
            m = g.margin
            assert g.guard.depth.shape == (48 + 2 * m, 64 + 2 * m)
            for name in plain:
                assert np.array_equal(grown[name][m:-m, m:-m], plain[name]), (kw, name)


def test_guard_band_pixels():
    assert guard_band_pixels(0, 64, 48) == 0
    assert guard_band_pixels(12, 64, 48) == 12
    assert guard_band_pixels(0.25, 64, 48) == 16
    assert guard_band_pixels(0.1, 64, 48) == 7  # 6.4 rounded up
    for bad in (-1, MAX_GUARD_PIXELS + 1, 1.5, -0.1, float("nan"), True, "8", None):
        with pytest.raises(ValueError, match="guard_band"):
            guard_band_pixels(bad, 64, 48)


def test_guard_band_matches_raycast_of_the_grown_view():
    # The guard band of a camera is the middle of a wider camera's image with the same focal length.
    scene = builtin_scene("room")
    camera = builtin_camera("room", 48, 36)
    m = 10
    g = rasterize(scene, camera, device="cpu", guard_band=m).guard
    fov = 2.0 * math.degrees(math.atan((camera.height + 2 * m) / (2.0 * camera.focal_px)))
    wide = Camera(camera.eye, camera.target, camera.up, fov, camera.width + 2 * m, camera.height + 2 * m,
                  camera.near, camera.far)
    assert np.allclose(wide.intrinsics, g.intrinsics, rtol=1e-9)
    depth, face = raycast(scene, wide)
    got = g.numpy()
    same = got["mask"] & (got["triangle_id"] == face)
    assert same.mean() > 0.97  # the room's walls fill the view; ids differ only on shared edges
    rel = np.abs(got["depth"] - depth) / depth
    assert rel[same].max() < 1e-4
    # The margin itself holds surfaces: the ring outside the viewport is covered too.
    ring = np.ones(got["mask"].shape, bool)
    ring[m:-m, m:-m] = False
    assert got["mask"][ring].mean() > 0.97


@pytest.mark.parametrize("name, count", [("room", 3), ("courtyard", 2), ("thin", 3)])
def test_layers_match_raycast_with_all_hits(name, count):
    scene = builtin_scene(name)
    camera = builtin_camera(name, 64, 48)
    layers = rasterize(scene, camera, device="cpu", layers=count).layers.numpy()
    depth, front = all_hits(scene, camera)
    want_f = np.zeros((count,) + depth.shape[1:])
    want_b = np.zeros_like(want_f)
    for j in range(depth.shape[1]):
        for i in range(depth.shape[2]):
            want_f[:, j, i], want_b[:, j, i] = expected_layers(depth[:, j, i], front[:, j, i], count)
    checked = 0
    for got, want in ((layers["front_depth"], want_f), (layers["back_depth"], want_b)):
        for p in range(count):
            g, w = got[p], want[p]
            both = (g > 0) & (w > 0)
            agree = both & (np.abs(g - w) <= 1e-4 * w)
            present = (g > 0) | (w > 0)
            # Disagreement (a surface in one and not the other, or another depth) only on a small
            # fraction: pixel rays grazing a triangle edge, where either answer is a valid sample.
            assert np.count_nonzero(present & ~agree) <= max(2, 0.03 * np.count_nonzero(present)), (p, name)
            checked += np.count_nonzero(agree)
    assert np.count_nonzero(want_f[1]) >= 20  # the view has hidden surfaces to compare
    assert checked > np.count_nonzero(want_f[0])
    # Layer 0 is the G-buffer, and each layer lies behind the one before.
    f, b = layers["front_depth"], layers["back_depth"]
    assert np.all((b == 0) | (b > f))
    assert np.all((f[1:] == 0) | (f[1:] > b[:-1]))
    assert np.all((f[1:] == 0) | (b[:-1] > 0))  # no layer behind a solid that never ends


def test_slab_thickness_and_floor_below_are_analytic():
    top, thickness = 0.3, 0.05
    scene = slab_scene(top, thickness)
    height = 3.0  # straight above: depth is height - y
    camera = Camera((0.0, height, 0.0), (0.0, 0.0, 0.0), (0.0, 0.0, -1.0), 40.0, 48, 36, 0.5, 10.0)
    g = rasterize(scene, camera, device="cpu", layers=2)
    layers, plain = g.layers.numpy(), g.numpy()
    assert np.array_equal(layers["front_depth"][0], plain["depth"])
    # Pixels over the slab (well inside its 1 x 1 top) and over the bare floor.
    x, _ = np.meshgrid(np.arange(48), np.arange(36))
    fx = camera.focal_px
    half_px = 0.5 / (height - top) * fx
    inside = (np.abs(x + 0.5 - 24) < half_px - 1) & (np.abs(np.arange(36)[:, None] + 0.5 - 18) < half_px - 1)
    outside = np.hypot(x + 0.5 - 24, np.arange(36)[:, None] + 0.5 - 18) > 0.5 / (height - top + thickness) * fx * 1.5
    assert inside.sum() > 50 and outside.sum() > 50
    f, b = layers["front_depth"], layers["back_depth"]
    np.testing.assert_allclose(f[0][inside], height - top, rtol=1e-5)
    np.testing.assert_allclose(b[0][inside], height - top + thickness, rtol=1e-5)
    np.testing.assert_allclose(f[1][inside], height, rtol=1e-5)
    assert np.all(b[1][inside] == 0)  # the floor is an open quad: nothing behind it
    np.testing.assert_allclose(f[0][outside], height, rtol=1e-5)
    assert np.all(b[0][outside] == 0) and np.all(f[1][outside] == 0)
    # Normals of the hidden floor face the camera: +z in view space.
    np.testing.assert_allclose(layers["front_normal"][1][inside], np.tile([0, 0, 1], (inside.sum(), 1)), atol=1e-6)
    # A separation larger than the slab merges its back face into its top: the layer is solid.
    merged = rasterize(scene, camera, device="cpu", layers=2, min_separation=2 * thickness).layers.numpy()
    assert np.all(merged["back_depth"][0][inside] == 0) and np.all(merged["front_depth"][1][inside] == 0)


def test_layers_are_deterministic():
    scene = builtin_scene("thin")
    camera = builtin_camera("thin", 48, 36)
    a = rasterize(scene, camera, device="cpu", layers=3, guard_band=4).guard.layers.numpy()
    b = rasterize(scene, camera, device="cpu", layers=3, guard_band=4).guard.layers.numpy()
    for name in a:
        assert np.array_equal(a[name], b[name]), name


@pytest.mark.parametrize("kw, match", [
    ({"layers": 0}, "layers"), ({"layers": MAX_LAYERS + 1}, "layers"), ({"layers": True}, "layers"),
    ({"layers": 2.0}, "layers"), ({"min_separation": -0.1}, "min_separation"),
    ({"min_separation": float("inf")}, "min_separation"), ({"guard_band": -3}, "guard_band"),
])
def test_bad_layer_and_guard_requests_are_refused_by_name(kw, match):
    with pytest.raises(ValueError, match=match):
        rasterize(builtin_scene("plane"), builtin_camera("plane", 16, 12), device="cpu", **kw)
