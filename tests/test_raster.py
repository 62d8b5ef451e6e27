"""The rasteriser against a ray caster, analytic planes, the fill rule and near-plane clipping."""

import numpy as np
import pytest
from scipy import ndimage

from hbao_warp import Camera, Scene
from hbao_warp.raster import rasterize
from hbao_warp.scene import builtin_scene, load_scene

from raycast import raycast

RTOL = 1e-4


def boundary(mask):
    """Pixels on either side of the mask's edge (its silhouette)."""
    return ndimage.binary_dilation(mask) & ~ndimage.binary_erosion(mask, border_value=1)


def assert_matches_raycast(scene, camera):
    g = rasterize(scene, camera, device="cpu").numpy()
    ref_depth, ref_face = raycast(scene, camera)
    # The ray caster has no near/far planes; the camera frames the scene so nothing is clipped.
    ref_mask = ref_face >= 0
    mask = g["mask"]
    assert mask.sum() > 0.05 * mask.size
    # Coverage differs only on silhouette pixels.
    differ = mask != ref_mask
    assert not np.any(differ & ~boundary(mask)), f"{np.count_nonzero(differ & ~boundary(mask))} non-silhouette coverage mismatches"
    both = mask & ref_mask
    rel = np.abs(g["depth"] - ref_depth) / np.maximum(ref_depth, 1e-30)
    same = both & (g["triangle_id"] == ref_face)
    assert np.all(rel[same] <= RTOL), f"max rel depth error {rel[same].max():.2e} on the same triangle"
    # Where the two pick different triangles they must still agree on depth (a shared edge) unless
    # the pixel lies on a depth discontinuity, where either answer is a valid sample.
    other = both & ~same & (rel > RTOL)
    depth_edge = ndimage.maximum_filter(g["depth"], 3) - ndimage.minimum_filter(np.where(mask, g["depth"], np.inf), 3)
    assert np.all(depth_edge[other] > 1e-3 * g["depth"][other]), "depth mismatch away from an occlusion edge"
    assert np.count_nonzero(other) <= 0.01 * np.count_nonzero(both)
    return g


@pytest.mark.parametrize("name", ["courtyard", "room", "terrain", "box"])
def test_depth_matches_raycast_on_builtin_scenes(name):
    scene = builtin_scene(name)
    camera = Camera.frame(scene, 96, 72)
    assert_matches_raycast(scene, camera)


@pytest.mark.parametrize("direction", [(0.3, 0.2, 1.0), (0.3, 1.0, 0.6)])
def test_depth_matches_raycast_on_a_closed_curved_mesh(direction):
    """The knot (46,080 small triangles, strands passing over one another) stands in for a scanned
    model: self-occlusion, silhouettes against its own far side and many shared edges a pixel."""
    scene = builtin_scene("knot")
    camera = Camera.frame(scene, 96, 72, direction=direction)
    g = assert_matches_raycast(scene, camera)
    # Finer than the image: every covered pixel centre lands on a triangle of its own.
    assert len(np.unique(g["triangle_id"][g["mask"]])) == np.count_nonzero(g["mask"]) > 500


@pytest.mark.stanford_data
def test_depth_matches_raycast_on_bunny(data_dir):
    scene = load_scene(data_dir / "stanford" / "bunny.obj.gz")
    camera = Camera.frame(scene, 96, 96, direction=(0.3, 0.2, 1.0))
    assert_matches_raycast(scene, camera)


def plane_scene(normal, distance, size=50.0):
    """A large square in the plane n.x = distance (world), two triangles."""
    n = np.asarray(normal, float)
    n /= np.linalg.norm(n)
    t1 = np.cross(n, [0.0, 1.0, 0.0] if abs(n[1]) < 0.9 else [1.0, 0.0, 0.0])
    t1 /= np.linalg.norm(t1)
    t2 = np.cross(n, t1)
    c = n * distance
    v = np.array([c - size * t1 - size * t2, c + size * t1 - size * t2, c + size * t1 + size * t2, c - size * t1 + size * t2])
    return Scene(v.astype(np.float32), np.array([[0, 1, 2], [0, 2, 3]], np.int32), "plane")


@pytest.mark.parametrize("normal", [(0, 0, 1), (0.3, -0.2, 1.0), (-1.0, 0.5, 0.6)])
def test_plane_gives_analytic_depth_and_normal(normal):
    camera = Camera(eye=(0, 0, 0), target=(0, 0, -1), fov_y=70, width=64, height=48, near=0.05, far=1e3)
    # A plane through (0, 0, -3) with the given normal, written in world = view coordinates.
    n = np.asarray(normal, float) / np.linalg.norm(normal)
    d = float(n @ np.array([0.0, 0.0, -3.0]))
    scene = plane_scene(n, d)
    g = rasterize(scene, camera, device="cpu").numpy()
    fx, fy, cx, cy = camera.intrinsics
    i, j = np.meshgrid(np.arange(64) + 0.5, np.arange(48) + 0.5)
    rays = np.stack([(i - cx) / fx, (cy - j) / fy, -np.ones_like(i)], -1)
    z = d / (rays @ n)
    # Inside the square (half-size 50 about its centre n*d) and the depth range.
    hit = rays * z[..., None] - n * d
    inside_square = np.linalg.norm(hit, axis=-1) < 50.0 * 0.999  # the disc inscribed in the square
    ok = (z > 0) & (z < 1e3) & inside_square
    assert ok.sum() > 0.5 * ok.size
    assert np.all(g["mask"][ok])
    np.testing.assert_allclose(g["depth"][ok], z[ok], rtol=2e-6)
    facing = n if d < 0 else -n  # the normal on the camera's side of the plane
    np.testing.assert_allclose(g["normal"][ok], np.broadcast_to(facing, g["normal"][ok].shape), atol=2e-6)
    # Outside the plane (behind the camera or beyond far) is background, with no depth value.
    off = ~((z > 0) & (z < 1e3))
    assert off.any() == (normal == (-1.0, 0.5, 0.6))  # only the steepest plane leaves the frame
    assert not g["mask"][off].any() and np.all(g["depth"][off] == 0) and np.all(g["triangle_id"][off] == -1)


def pixel_rect_scene(camera, x0, x1, y0, y1, depth, split="diagonal"):
    """A camera-facing rectangle spanning pixel coordinates [x0, x1] x [y0, y1] at ``depth``."""
    fx, fy, cx, cy = camera.intrinsics
    corners = [(x0, y0), (x1, y0), (x1, y1), (x0, y1)]
    view = np.array([[(x - cx) / fx * depth, (cy - y) / fy * depth, -depth] for x, y in corners])
    world = camera.to_world(view).astype(np.float32)
    faces = np.array([[0, 1, 2], [0, 2, 3]] if split == "diagonal" else [[0, 1, 3], [1, 2, 3]], np.int32)
    return Scene(world, faces, "rect")


@pytest.mark.parametrize(
    "rect, expected",
    [((10, 30, 8, 20), 20 * 12), ((10.3, 30.3, 8.7, 20.2), 20 * 11), ((4.5, 5.5, 4.5, 5.5), 1), ((7, 7.4, 3, 9), 0)],
)
@pytest.mark.parametrize("split", ["diagonal", "antidiagonal"])
def test_screen_aligned_square_covers_its_pixel_area(rect, expected, split):
    camera = Camera(eye=(0.2, 0.1, 4.0), target=(0.3, -0.2, 0.0), fov_y=50, width=40, height=32, near=0.1, far=10)
    scene = pixel_rect_scene(camera, *rect, depth=2.0, split=split)
    g = rasterize(scene, camera, device="cpu").numpy()
    x0, x1, y0, y1 = rect
    # The fill rule covers a pixel iff its centre lies in [x0, x1) x [y0, y1) (top-left edges inclusive).
    cx = np.arange(40) + 0.5
    cy = np.arange(32) + 0.5
    inside = ((cy[:, None] >= y0) & (cy[:, None] < y1)) & ((cx[None, :] >= x0) & (cx[None, :] < x1))
    assert g["mask"].sum() == expected
    assert np.array_equal(g["mask"], inside)


def fan_scene(camera, centre, radius_px, sectors, depth=2.0):
    """Triangles fanning around a pixel centre, their shared edges through pixel centres."""
    fx, fy, cx, cy = camera.intrinsics
    angles = np.arange(sectors) * 2 * np.pi / sectors
    pts = [centre] + [(centre[0] + radius_px * np.cos(a), centre[1] + radius_px * np.sin(a)) for a in angles]
    view = np.array([[(x - cx) / fx * depth, (cy - y) / fy * depth, -depth] for x, y in pts])
    faces = np.array([[0, 1 + k, 1 + (k + 1) % sectors] for k in range(sectors)], np.int32)
    return camera.to_world(view).astype(np.float32), faces


def test_shared_edges_cover_each_pixel_exactly_once():
    camera = Camera(eye=(0, 0, 5), target=(0, 0, 0), fov_y=40, width=48, height=48, near=0.1, far=20)
    verts, faces = fan_scene(camera, (24.5, 24.5), 16.0, 8)
    union = rasterize(Scene(verts, faces), camera, device="cpu").numpy()["mask"]
    count = np.zeros(union.shape, int)
    for f in faces:
        count += rasterize(Scene(verts, f[None]), camera, device="cpu").numpy()["mask"]
    assert count.max() == 1, "a pixel on a shared edge was covered twice"
    assert np.array_equal(count == 1, union)
    assert np.array_equal(ndimage.binary_fill_holes(union), union), "a crack inside the fan"


def test_closed_mesh_leaves_no_hole():
    import trimesh

    sphere = trimesh.creation.icosphere(subdivisions=4, radius=1.0)
    rot = trimesh.transformations.random_rotation_matrix(np.random.default_rng(3).random(3))
    sphere.apply_transform(rot)
    scene = Scene(sphere.vertices.astype(np.float32), sphere.faces.astype(np.int32), "sphere")
    for width, height in [(97, 61), (64, 64)]:
        camera = Camera.frame(scene, width, height, direction=(0.2, 0.7, 0.4))
        g = rasterize(scene, camera, device="cpu").numpy()
        assert g["mask"].sum() > 0.1 * width * height
        assert np.array_equal(ndimage.binary_fill_holes(g["mask"]), g["mask"])


def test_triangle_crossing_near_plane_is_clipped_not_dropped():
    # A floor triangle that reaches behind the camera: one vertex behind the eye, two in front.
    camera = Camera(eye=(0, 1, 0), target=(0, 0.6, -3), fov_y=60, width=64, height=48, near=0.5, far=100)
    verts = np.array([[0.0, 0.0, 5.0], [-20.0, 0.0, -30.0], [20.0, 0.0, -30.0]], np.float32)
    for faces in ([[0, 1, 2]], [[1, 2, 0]], [[2, 0, 1]], [[0, 2, 1]]):  # every rotation and both windings
        scene = Scene(verts, np.array(faces, np.int32))
        g = rasterize(scene, camera, device="cpu").numpy()
        ref_depth, ref_face = raycast(scene, camera)
        expect = (ref_face >= 0) & (ref_depth >= camera.near)
        differ = g["mask"] != expect
        assert not np.any(differ & ~boundary(expect))
        assert g["mask"].sum() > 0.3 * g["mask"].size
        both = g["mask"] & expect
        np.testing.assert_allclose(g["depth"][both], ref_depth[both], rtol=RTOL)
    # A quad split by the near plane with two vertices behind: the clipped part is two triangles.
    camera2 = Camera(eye=(0, 1, 0), target=(0, 0.9, -3), fov_y=60, width=64, height=48, near=2.0, far=100)
    verts2 = np.array([[-3.0, 0.0, 1.0], [3.0, 0.0, 1.0], [0.0, 0.0, -30.0]], np.float32)
    scene2 = Scene(verts2, np.array([[0, 1, 2]], np.int32))
    g2 = rasterize(scene2, camera2, device="cpu").numpy()
    ref_depth, ref_face = raycast(scene2, camera2)
    expect = (ref_face >= 0) & (ref_depth >= camera2.near)
    assert expect.sum() > 100
    assert not np.any((g2["mask"] != expect) & ~boundary(expect))
    assert g2["depth"][g2["mask"]].min() >= camera2.near


def test_rasterisation_is_deterministic_and_smooth_normals_are_unit():
    scene = builtin_scene("courtyard")
    camera = Camera.frame(scene, 64, 48)
    a = rasterize(scene, camera, device="cpu").numpy()
    b = rasterize(scene, camera, device="cpu").numpy()
    for key in a:
        assert np.array_equal(a[key], b[key])
    s = rasterize(scene, camera, device="cpu", smooth_normals=True).numpy()
    assert np.array_equal(s["mask"], a["mask"]) and np.array_equal(s["depth"], a["depth"])
    n = s["normal"][s["mask"]]
    np.testing.assert_allclose(np.linalg.norm(n, axis=-1), 1.0, atol=1e-5)
    # Facing the camera: the normal points against the view ray.
    pos = rasterize(scene, camera, device="cpu").view_positions()[s["mask"]]
    assert np.all(np.einsum("ij,ij->i", n, pos) < 0)


def test_tiled_pass_for_large_triangles_gives_the_same_image():
    # The binned pass (on by default on CUDA) must agree bit for bit with one thread a triangle.
    from hbao_warp.raster import Rasterizer

    scene = builtin_scene("courtyard")
    camera = Camera.frame(scene, 160, 120)
    per_triangle = Rasterizer(scene, camera, "cpu", big_triangles=False)
    tiled = Rasterizer(scene, camera, "cpu", big_triangles=True)
    a, b = per_triangle.run().numpy(), tiled.run().numpy()
    assert int(tiled.big_count.numpy()[0]) > 0, "no triangle took the tiled pass"
    for key in a:
        assert np.array_equal(a[key], b[key])
