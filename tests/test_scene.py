"""Mesh loading, built-in procedural scenes, cameras for them, and TOML scene descriptions."""

import gzip
import itertools
import math
import re
from pathlib import Path

import numpy as np
import pytest
import trimesh

from hbao_warp.camera import Camera
from hbao_warp.config import DATA_ENV, data_dir, load_config, resolve_mesh_path, scene_from_config, validate_config
from hbao_warp.params import HBAOParams
from hbao_warp.scene import (
    BUILTIN_SCENES,
    DEFAULT_SCENE,
    _box,
    _cylinder,
    _sphere,
    _torus,
    builtin_camera,
    builtin_scene,
    camera_orbit,
    load_scene,
    torus_knot_scene,
    vgroove_scene,
)

REPO = Path(__file__).resolve().parents[1]
DATA_FILES = REPO / "data"

# A tetrahedron with float32-exact, asymmetric coordinates, so every format stores it exactly and
# any swapped axis or reordered face shows.
TET_VERTICES = np.array([[0.0, 0.0, 0.0], [1.5, 0.0, 0.25], [0.25, 2.0, 0.0], [0.5, 0.5, -1.75]])
TET_FACES = np.array([[0, 2, 1], [0, 1, 3], [0, 3, 2], [1, 2, 3]])


def tet_triangles() -> np.ndarray:
    return TET_VERTICES[TET_FACES].astype(np.float32)


def face_normals(scene) -> np.ndarray:
    tri = scene.vertices[scene.faces].astype(np.float64)
    n = np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0])
    return n / np.linalg.norm(n, axis=1, keepdims=True)


def write(path: Path, data) -> Path:
    path.write_bytes(data if isinstance(data, bytes) else data.encode())
    return path


# -- loading -----------------------------------------------------------------------------------


@pytest.mark.parametrize("name", ["tet.obj", "tet.ply", "tet.stl", "tet.off", "tet.glb", "tet.ply.gz", "tet.OBJ.gz"])
def test_each_format_loads_the_same_triangles(tmp_path, name):
    mesh = trimesh.Trimesh(TET_VERTICES, TET_FACES, process=False)
    ext = name.split(".")[1].lower()
    data = mesh.export(file_type=ext)
    data = data.encode() if isinstance(data, str) else data
    if name.endswith(".gz"):
        data = gzip.compress(data)
    scene = load_scene(write(tmp_path / name, data))
    assert scene.name == "tet"
    assert scene.num_triangles == 4
    np.testing.assert_array_equal(scene.vertices[scene.faces], tet_triangles())


def test_ascii_ply_reader_agrees_with_trimesh_and_falls_back_for_polygons(tmp_path):
    rng = np.random.default_rng(3)
    mesh = trimesh.Trimesh(rng.normal(size=(30, 3)), rng.integers(0, 30, size=(40, 3)), process=False)
    path = write(tmp_path / "soup.ply", mesh.export(file_type="ply", encoding="ascii"))
    scene = load_scene(path)
    by_trimesh = trimesh.load(path, process=False)
    np.testing.assert_array_equal(scene.vertices[scene.faces], by_trimesh.vertices.astype(np.float32)[by_trimesh.faces])
    np.testing.assert_allclose(scene.vertices[scene.faces], mesh.vertices[mesh.faces], atol=1e-6)

    # A quad and a triangle: not the all-triangle layout, so trimesh reads it and splits the quad.
    quad = write(tmp_path / "quad.ply", "ply\nformat ascii 1.0\nelement vertex 5\nproperty float x\n"
                 "property float y\nproperty float z\nelement face 2\nproperty list uchar int vertex_indices\n"
                 "end_header\n0 0 0\n1 0 0\n1 1 0\n0 1 0\n0 0 1\n4 0 1 2 3\n3 0 1 4\n")
    scene = load_scene(quad)
    assert scene.num_triangles == 3
    tri = scene.vertices[scene.faces]
    areas = 0.5 * np.linalg.norm(np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0]), axis=1)
    np.testing.assert_allclose(sorted(areas), [0.5, 0.5, 0.5])  # two halves of the unit quad, one triangle


def test_obj_polygons_relative_indices_and_slash_forms(tmp_path):
    # Relative indices count back from the latest vertex (the Cornell box uses them); polygons are fans.
    text = ("v 0 0 0\nv 1 0 0\nv 1 1 0\nv 0 1 0\nf -4 -3 -2 -1\n"
            "v 5 0 0\nv 6 0 0\nv 6 0 1\nvt 0 0\nvn 0 1 0\nf 5/1/1 6/1/1 7/1/1\nf -3//1 -2//1 -1//1\n")
    scene = load_scene(write(tmp_path / "polys.obj", text))
    assert scene.num_triangles == 4
    np.testing.assert_array_equal(scene.faces, [[0, 1, 2], [0, 2, 3], [4, 5, 6], [4, 5, 6]])
    np.testing.assert_array_equal(scene.vertices[6], [6, 0, 1])


def test_multi_mesh_glb_is_merged_with_node_transforms(tmp_path):
    gltf = trimesh.Scene()
    gltf.add_geometry(trimesh.creation.box(extents=(1, 1, 1)), node_name="a",
                      transform=trimesh.transformations.translation_matrix((10, 0, 0)))
    turn = trimesh.transformations.rotation_matrix(math.pi / 2, (0, 0, 1))  # x -> y, y -> -x
    turn[:3, 3] = (0, 0, -5)
    gltf.add_geometry(trimesh.creation.box(extents=(1, 2, 3)), node_name="b", transform=turn)
    scene = load_scene(write(tmp_path / "two.glb", gltf.export(file_type="glb")))
    assert scene.num_triangles == 24
    lo, hi = scene.bounds
    np.testing.assert_allclose(lo, [-1.0, -0.5, -6.5], atol=1e-6)
    np.testing.assert_allclose(hi, [10.5, 0.5, 0.5], atol=1e-6)
    used = scene.vertices[np.unique(scene.faces)]
    assert np.count_nonzero(used[:, 0] > 9) == 8  # box a's corners moved to x = 10 +- 0.5


@pytest.mark.stanford_data
def test_stanford_bunny(data_dir):
    scene = load_scene(data_dir / "stanford" / "bunny.obj.gz")
    assert scene.name == "bunny"
    assert scene.num_triangles == 69451
    lo, hi = scene.bounds
    np.testing.assert_allclose(lo, [-0.094690, 0.032987, -0.061874], atol=1e-6)
    np.testing.assert_allclose(hi, [0.061009, 0.187321, 0.058800], atol=1e-6)
    assert scene.width == pytest.approx(0.155699, abs=1e-6)  # along x; y-up


@pytest.mark.stanford_data
def test_full_stanford_dragon(data_dir):
    scene = load_scene(data_dir / "stanford" / "dragon_vrip.ply.gz")
    assert scene.num_triangles == 871414
    assert len(scene.vertices) == 437645
    assert scene.width == pytest.approx(0.204890, abs=1e-6)
    lo, hi = scene.bounds
    np.testing.assert_allclose(lo, [-0.108324, 0.052729, -0.050414], atol=1e-6)
    np.testing.assert_allclose(hi, [0.096566, 0.197173, 0.041207], atol=1e-6)


@pytest.mark.stanford_data
def test_lucy_and_cornell_box(data_dir):
    lucy = load_scene(data_dir / "stanford" / "lucy_decimated.ply.gz")  # binary PLY, through trimesh
    assert lucy.num_triangles == 99970
    assert np.argmax(lucy.bounds[1] - lucy.bounds[0]) == 2  # Lucy is z-up
    assert lucy.width == pytest.approx(1597.2219, abs=1e-3)
    cornell = load_scene(data_dir / "scenes" / "cornell_box.obj")
    assert cornell.num_triangles == 36  # 18 quads: floor x3, light, ceiling, 3 walls, 2 blocks x5
    np.testing.assert_allclose(cornell.bounds[0], [0, 0, 0])
    np.testing.assert_allclose(cornell.bounds[1], [556.0, 548.8, 559.2], rtol=1e-6)


@pytest.mark.parametrize(
    "name, content, message",
    [
        ("bad.xyz", "v 0 0 0\n", "unknown extension '.xyz'"),
        ("noext", "v 0 0 0\n", "unknown extension ''"),
        ("bad.ply", "ply\nformat ascii 1.0\nelement vertex 3\nproperty float x\nend_header\nnot numbers\n",
         "could not parse mesh file .* as PLY"),
        ("bad.glb", b"glTF\x02\x00\x00\x00garbage", "could not parse mesh file .* as GLB"),
        ("bad.obj", "v 0 0 zero\nf 1 1 1\n", "could not parse mesh file .* as OBJ"),
        ("short.obj", "v 0 0 0\nv 1 0 0\nf 1 2\n", "a face needs 3 or more"),
        ("bad.ply.gz", b"not gzip at all", "not valid gzip data"),
        ("points.obj", "v 0 0 0\nv 1 0 0\nv 0 1 0\n", "is empty"),
        ("empty.stl", b"\x00" * 80 + b"\x00\x00\x00\x00", "is empty"),
        ("nan.obj", "v nan 0 0\nv 1 0 0\nv 0 1 0\nf 1 2 3\n", "1 vertices that are not finite"),
        ("index.obj", "v 0 0 0\nv 1 0 0\nv 0 1 0\nf 1 2 9\n", r"face indices in \[0, 8\], outside \[0, 2\]"),
        ("index.off", "OFF\n3 1 0\n0 0 0\n1 0 0\n0 1 0\n3 0 1 7\n", "face index outside the range"),
    ],
)
def test_load_errors_name_the_problem_and_the_path(tmp_path, name, content, message):
    path = write(tmp_path / name, content)
    with pytest.raises(ValueError, match=message) as info:
        load_scene(path)
    assert str(path) in str(info.value)


def test_missing_file_and_folder(tmp_path):
    with pytest.raises(ValueError, match="does not exist") as info:
        load_scene(tmp_path / "nowhere.obj")
    assert str(tmp_path / "nowhere.obj") in str(info.value)
    with pytest.raises(ValueError, match="is not a file"):
        load_scene(tmp_path)


# -- procedural geometry -----------------------------------------------------------------------


@pytest.mark.parametrize(
    "part, volume, tolerance",
    [
        (_box((0, 0, 0), (1, 2, 3)), 6.0, 1e-12),
        (_cylinder((1, 0, 0), 1.0, 2.0, 64), 2 * math.pi, 0.005),
        (_sphere((0, 1, 0), 1.0, 96, 48), 4 / 3 * math.pi, 0.005),
        (_torus((0, 0, 0), 1.0, 0.3, 96, 48), 2 * math.pi**2 * 0.09, 0.005),
    ],
)
def test_primitives_are_closed_and_outward(part, volume, tolerance):
    mesh = trimesh.Trimesh(*part, process=False)
    assert mesh.is_watertight and mesh.is_winding_consistent
    assert mesh.volume == pytest.approx(volume, rel=tolerance)  # positive: wound outwards


@pytest.mark.parametrize("name", BUILTIN_SCENES)
def test_builtins_are_deterministic_valid_and_non_degenerate(name):
    a, b = builtin_scene(name), builtin_scene(name)
    assert a.name == name
    np.testing.assert_array_equal(a.vertices, b.vertices)
    np.testing.assert_array_equal(a.faces, b.faces)
    tri = a.vertices[a.faces].astype(np.float64)
    area = 0.5 * np.linalg.norm(np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0]), axis=1)
    assert area.min() > 1e-6 * a.width**2
    assert len(np.unique(a.faces)) == len(a.vertices)  # no stray vertices


def test_builtin_bounds_and_sizes():
    expected = {
        "courtyard": ([-2, 0, -2], [2, 1, 2]),
        "room": ([-2, 0, -2.5], [2, 2.5, 2.5]),
        "plane": ([-1, 0, -1], [1, 0, 1]),
        "corner": ([0, 0, -1], [2, 2, 1]),
        "vgroove": ([-math.sqrt(0.5), 0, -1], [math.sqrt(0.5), math.sqrt(0.5), 1]),
        "box": ([-0.5, -0.5, -0.5], [0.5, 0.5, 0.5]),
    }
    for name, (lo, hi) in expected.items():
        scene = builtin_scene(name)
        np.testing.assert_allclose(scene.bounds[0], lo, atol=1e-6, err_msg=name)
        np.testing.assert_allclose(scene.bounds[1], hi, atol=1e-6, err_msg=name)
    terrain = builtin_scene("terrain")
    np.testing.assert_allclose(terrain.bounds[0], [-2, 0, -2], atol=1e-6)
    assert terrain.num_triangles == 2 * 128 * 128
    assert 0.5 < terrain.bounds[1][1] < 1.0
    assert builtin_scene("plane").num_triangles == 2
    assert builtin_scene().name == DEFAULT_SCENE == "courtyard"
    assert builtin_scene("courtyard").num_triangles <= 20000


def test_open_primitives_face_the_documented_way():
    np.testing.assert_allclose(face_normals(builtin_scene("plane")), [[0, 1, 0]] * 2, atol=1e-7)
    corner = builtin_scene("corner")
    np.testing.assert_allclose(face_normals(corner), [[0, 1, 0]] * 2 + [[1, 0, 0]] * 2, atol=1e-7)
    s = math.sqrt(0.5)
    np.testing.assert_allclose(face_normals(builtin_scene("vgroove")), [[s, s, 0]] * 2 + [[-s, s, 0]] * 2, atol=1e-6)
    assert face_normals(builtin_scene("terrain"))[:, 1].min() > 0.2


@pytest.mark.parametrize("opening", [30.0, 90.0, 135.0, 180.0])
def test_vgroove_opening_angle(opening):
    v = vgroove_scene(opening).vertices
    left = v[np.argmin(v[:, 0])] * [1, 1, 0]
    right = v[np.argmax(v[:, 0])] * [1, 1, 0]
    cos_angle = left @ right / (np.linalg.norm(left) * np.linalg.norm(right))
    assert math.degrees(math.acos(np.clip(cos_angle, -1, 1))) == pytest.approx(opening, abs=1e-4)
    assert np.linalg.norm(left) == pytest.approx(1.0, abs=1e-6)  # planes run 1 unit from the crease


def test_vgroove_rejects_bad_angles():
    for bad in (0.0, -10.0, 181.0, "90"):
        with pytest.raises(ValueError, match=r"opening_degrees must be in \(0, 180\]"):
            vgroove_scene(bad)


def test_closed_builtin_box_is_watertight():
    box = builtin_scene("box")
    mesh = trimesh.Trimesh(box.vertices, box.faces, process=False)
    assert box.num_triangles == 12
    assert mesh.is_watertight and mesh.is_winding_consistent
    assert mesh.volume == pytest.approx(1.0)


@pytest.mark.parametrize("name, outward", [("courtyard", True), ("room", False)])
def test_scene_bodies_are_closed_and_consistently_wound(name, outward):
    # Every body of the courtyard is closed and wound outwards; the floor is the one open piece
    # and faces up. In the room the shell is wound inwards and the furniture outwards.
    scene = builtin_scene(name)
    bodies = trimesh.Trimesh(scene.vertices, scene.faces, process=False).split(only_watertight=False)
    closed = [b for b in bodies if b.is_watertight]
    open_ = [b for b in bodies if not b.is_watertight]
    assert all(b.is_winding_consistent for b in closed)
    volumes = sorted(b.volume for b in closed)
    if outward:
        assert len(open_) == 1 and np.allclose(open_[0].face_normals, [0, 1, 0])
        assert volumes[0] > 0
    else:
        assert not open_
        assert volumes[0] == pytest.approx(-4 * 2.5 * 5)
        assert volumes[1] > 0


def test_scene_unknown_builtin_lists_the_names():
    with pytest.raises(ValueError, match="unknown builtin scene 'cortyard'; allowed: courtyard, room, terrain"):
        builtin_scene("cortyard")


@pytest.mark.parametrize("name", BUILTIN_SCENES)
def test_builtin_cameras_see_their_scene(name):
    scene = builtin_scene(name)
    camera = builtin_camera(name, 160, 120)
    assert (camera.width, camera.height) == (160, 120)
    view = camera.to_view(scene.vertices)
    depth = -view[:, 2]
    lo, hi = scene.bounds
    centre = camera.to_view((0.5 * (lo + hi))[None])[0]
    fx, fy, cx, cy = camera.intrinsics
    px, py = cx + fx * centre[0] / -centre[2], cy - fy * centre[1] / -centre[2]
    assert 0 < px < 160 and 0 < py < 120  # looking at the scene
    assert depth.max() <= camera.far
    if name == "room":
        assert np.all(np.asarray(camera.eye) > lo) and np.all(np.asarray(camera.eye) < hi)  # inside
        assert camera.near < 0.05
    else:
        assert depth.min() >= camera.near  # nothing clipped
    assert builtin_camera(name, 160, 120, fov_y=20.0).fov_y == 20.0


# -- TOML descriptions -------------------------------------------------------------------------


def test_data_dir_env_and_path_expansion(tmp_path, monkeypatch):
    monkeypatch.delenv("HBAO_WARP_DATA", raising=False)
    assert data_dir().parents[1] == REPO.parent  # <checkout's parent>/shared/data
    monkeypatch.setenv("HBAO_WARP_DATA", str(tmp_path / "meshes"))
    assert data_dir() == tmp_path / "meshes"
    base = tmp_path / "descriptions"
    bunny = resolve_mesh_path("${HBAO_WARP_DATA}/stanford/bunny.obj.gz", base)
    assert bunny == tmp_path / "meshes/stanford/bunny.obj.gz"
    assert resolve_mesh_path("$HBAO_WARP_DATA/a.ply", base) == tmp_path / "meshes/a.ply"
    assert resolve_mesh_path("$HBAO_WARP_DATAX/a.ply", base) == base / "$HBAO_WARP_DATAX/a.ply"  # another name
    assert resolve_mesh_path("sub/a.ply", base) == base / "sub/a.ply"
    assert resolve_mesh_path("~/a.ply", base) == Path.home() / "a.ply"
    assert resolve_mesh_path("/abs/a.ply", base) == Path("/abs/a.ply")
    with pytest.raises(ValueError, match="mesh must be a non-empty path"):
        resolve_mesh_path("", base)


@pytest.mark.parametrize("name", ["courtyard", "room", "terrain", *(
    pytest.param(n, marks=pytest.mark.stanford_data) for n in ("bunny", "lucy", "cornell"))])
def test_shipped_descriptions_build(name):
    path = DATA_FILES / f"{name}.toml"
    scene, camera, params = scene_from_config(load_config(path), path.parent)
    assert isinstance(camera, Camera) and isinstance(params, HBAOParams)
    if name in BUILTIN_SCENES:
        assert scene.name == name
        assert camera == builtin_camera(name, camera.width, camera.height)
        assert params.radius == pytest.approx(0.4 if name == "terrain" else 0.5)
    else:
        assert params.radius == pytest.approx(0.25 * scene.width)
    if name == "lucy":
        assert camera.up == (0.0, 0.0, 1.0)
    if name == "cornell":
        assert camera.eye == (278.0, 273.0, -800.0) and camera.fov_y == 39.3
        assert camera.near < 800 < 800 + 559 < camera.far


@pytest.mark.parametrize("name, directions", [("dragon", 8), ("dragon_16x16", 16)])
def test_dragon_descriptions_are_the_seed_experiment(name, directions):
    cfg = load_config(DATA_FILES / f"{name}.toml")  # checked without the mesh: it need not be here
    assert resolve_mesh_path(cfg["scene"]["mesh"], DATA_FILES) == data_dir() / "stanford" / "dragon_vrip.ply.gz"
    assert (cfg["camera"]["width"], cfg["camera"]["height"]) == (800, 600)
    # The angle bias pinned: the seed's experiment was measured at 10 degrees, the default then.
    assert cfg["params"] == {"formulation": "split", "directions": directions, "steps": directions,
                             "normal_rays": 1, "radius_fraction": 0.25, "angle_bias": 10.0}


def test_mesh_description_relative_path_and_explicit_camera(tmp_path):
    write(tmp_path / "tet.obj", trimesh.Trimesh(TET_VERTICES, TET_FACES).export(file_type="obj"))
    description = write(tmp_path / "tet.toml", """
[scene]
mesh = "tet.obj"
[camera]
width = 64
height = 48
eye = [0.5, 0.5, 6.0]
target = [0.5, 0.5, 0.0]
far = 50.0
[params]
radius = 0.3
directions = 4
jitter = false
[sweep]
directions = [4, 8, 16]
nested = { a = 1 }
""")
    cfg = load_config(description)
    assert cfg["sweep"] == {"directions": [4, 8, 16], "nested": {"a": 1}}  # passed through untouched
    scene, camera, params = scene_from_config(cfg, description.parent)
    assert scene.name == "tet" and scene.num_triangles == 4
    assert camera.eye == (0.5, 0.5, 6.0) and (camera.width, camera.height) == (64, 48) and camera.far == 50.0
    assert 0 < camera.near <= (-camera.to_view(scene.vertices)[:, 2]).min()  # automatic near: nothing clipped
    assert params == HBAOParams(radius=0.3, directions=4, jitter=False)


def test_mesh_description_defaults_frame_the_scene(tmp_path):
    write(tmp_path / "tet.ply", trimesh.Trimesh(TET_VERTICES, TET_FACES).export(file_type="ply"))
    description = {"scene": {"mesh": "tet.ply"}, "params": {"radius_fraction": 0.5}}
    scene, camera, params = scene_from_config(description, tmp_path)
    assert camera == Camera.frame(scene, 640, 480)
    assert params.radius == pytest.approx(0.5 * scene.width) == pytest.approx(0.5 * 2.0)
    scene, camera, params = scene_from_config({}, tmp_path)  # everything defaulted: the courtyard
    assert scene.name == DEFAULT_SCENE and camera == builtin_camera(DEFAULT_SCENE) and params == HBAOParams()
    _, camera, _ = scene_from_config({"camera": {"direction": [0, 1, 1], "fov_y": 30}}, tmp_path)
    assert camera == Camera.frame(builtin_scene(DEFAULT_SCENE), 640, 480, direction=(0, 1, 1), fov_y=30)


@pytest.mark.parametrize(
    "raw, message",
    [
        ({"params": {"radus": 0.3}}, "unknown key 'radus' in \\[params\\]; allowed keys: directions, steps, radius,"),
        ({"camera": {"widht": 5, "eyes": [0, 0, 0]}}, "unknown keys 'widht', 'eyes' in \\[camera\\]"),
        ({"scene": {"builtin": "room", "scale": 2}}, "unknown key 'scale' in \\[scene\\]; allowed keys: builtin, mesh"),
        ({"scen": {"builtin": "room"}}, "unknown table or key 'scen'; allowed tables: scene, camera, params, sweep"),
        ({"scene": "room"}, "\\[scene\\] must be a table"),
        ({"scene": {"builtin": "rooom"}}, "builtin must be one of courtyard, room, terrain, plane, corner, vgroove, box"),
        ({"scene": {"builtin": "room", "mesh": "a.obj"}}, "one of builtin or mesh, not both"),
        ({"scene": {"mesh": ""}}, "mesh must be a non-empty path string"),
        ({"camera": {"eye": [0, 0, 1]}}, "eye and target go together"),
        ({"camera": {"eye": [0, 0, 1], "target": [0, 0, 0], "direction": [1, 0, 0]}}, "not both"),
        ({"camera": {"direction": [1, 0]}}, "direction must be a list of 3 finite numbers"),
        ({"params": {"radius": 1.0, "radius_fraction": 0.25}}, "radius .* or radius_fraction .*, not both"),
        ({"params": {"radius_fraction": -0.1}}, "radius_fraction must be a positive number"),
        ({"params": {"directions": 0}}, "directions must be an integer in \\[1, 256\\]"),
        ({"params": {"attenuation": "cubic"}}, "attenuation must be one of"),
    ],
)
def test_description_errors(raw, message):
    with pytest.raises(ValueError, match=message):
        validate_config(raw)


def test_camera_values_are_checked_when_built():
    with pytest.raises(ValueError, match="width must be an integer >= 1"):
        scene_from_config({"camera": {"width": 0}})


def test_load_config_file_errors(tmp_path):
    typo = write(tmp_path / "typo.toml", "[params]\nstep = 8\n")
    with pytest.raises(ValueError, match=re.escape(str(typo)) + ": unknown key 'step' in \\[params\\]"):
        load_config(typo)
    broken = write(tmp_path / "broken.toml", "[params\nsteps = 8\n")
    with pytest.raises(ValueError, match="is not valid TOML"):
        load_config(broken)
    with pytest.raises(ValueError, match="does not exist"):
        load_config(tmp_path / "missing.toml")


def test_a_missing_mesh_of_a_description_names_the_data_variable(tmp_path, monkeypatch):
    """A description that names its mesh through $HBAO_WARP_DATA says, when the mesh is not there,
    which folder the variable gave and how to set it; a plain path is only said to be missing."""
    monkeypatch.setenv(DATA_ENV, str(tmp_path / "meshes"))
    mesh_missing = write(tmp_path / "m.toml", '[scene]\nmesh = "${HBAO_WARP_DATA}/stanford/nope.obj"\n')
    with pytest.raises(ValueError) as exc:
        scene_from_config(load_config(mesh_missing), tmp_path)
    message = str(exc.value)
    assert "nope.obj' does not exist" in message and f"HBAO_WARP_DATA is {tmp_path / 'meshes'}" in message
    assert "set HBAO_WARP_DATA to the folder holding stanford/ and scenes/" in message
    monkeypatch.delenv(DATA_ENV)
    with pytest.raises(ValueError, match=r"HBAO_WARP_DATA is not set, so .*shared/data.* set HBAO_WARP_DATA"):
        scene_from_config(load_config(mesh_missing), tmp_path)
    plain = write(tmp_path / "p.toml", '[scene]\nmesh = "nope.obj"\n')
    with pytest.raises(ValueError) as exc:
        scene_from_config(load_config(plain), tmp_path)
    assert "nope.obj' does not exist" in str(exc.value) and DATA_ENV not in str(exc.value)


def test_the_knot_is_closed_curved_concave_and_large():
    """The procedural stand-in for a scanned model: one closed, outward-wound genus-1 surface of
    tens of thousands of triangles, every vertex on a tube around the trefoil, and concave (the
    solid fills well under its convex hull)."""
    knot = builtin_scene("knot")
    mesh = trimesh.Trimesh(knot.vertices, knot.faces, process=False)
    assert knot.num_triangles == 2 * 480 * 48 == 46080
    assert mesh.is_watertight and mesh.is_winding_consistent and mesh.euler_number == 0
    assert mesh.body_count == 1 and mesh.volume > 0  # positive: wound outwards
    assert mesh.volume < 0.5 * mesh.convex_hull.volume
    assert knot.bounds[0][1] == 0.0 and 2.0 < knot.width < 2.6
    # Curved everywhere: neighbouring faces along the tube turn, no two adjacent faces are coplanar.
    angles = mesh.face_adjacency_angles
    assert np.percentile(angles, 1) > 1e-3
    # Without grooves the tube has the radius the docstring gives: 0.65 / 3 from the curve.
    smooth = torus_knot_scene(grooves=0, segments=96, sides=12)
    t = 2 * np.pi * np.arange(96) / 96
    ring = 2 + np.cos(3 * t)
    curve = np.stack([ring * np.cos(2 * t), np.sin(3 * t), ring * np.sin(2 * t)], -1) / 3
    offsets = smooth.vertices.reshape(96, 12, 3).astype(np.float64) - curve[:, None, :]
    offsets[..., 1] -= offsets[..., 1].mean()  # the lift onto y = 0 (each ring's offsets sum to zero)
    np.testing.assert_allclose(np.linalg.norm(offsets, axis=-1), 0.65 / 3, rtol=2e-3)
    for bad, message in (({"p": 2, "q": 4}, "coprime"), ({"sides": 2}, "sides must be an integer >= 3")):
        with pytest.raises(ValueError, match=message):
            torus_knot_scene(**bad)


def test_every_shipped_description_is_valid():
    # Scene descriptions; sweep and tune descriptions (sweep_*.toml, tune_*.toml) add a [sweep] or
    # [tune] table and are tested with the sweeps and the tuner.
    names = sorted(p.stem for p in DATA_FILES.glob("*.toml") if not p.stem.startswith(("sweep_", "tune_")))
    assert names == ["bunny", "cornell", "courtyard", "dragon", "dragon_16x16", "lucy", "room", "terrain"]
    for name in names:
        cfg = load_config(DATA_FILES / f"{name}.toml")
        assert set(cfg) == {"scene", "camera", "params"}
        assert ("mesh" in cfg["scene"]) != ("builtin" in cfg["scene"])


def test_camera_orbit_ends_at_the_last_view_and_turns_about_up():
    scene = builtin_scene("courtyard")
    last = builtin_camera("courtyard", 64, 48)
    cameras = camera_orbit(scene, last, frames=5, degrees=3.0, dolly=0.02)
    assert len(cameras) == 5 and cameras[-1] == last
    target, offset = np.asarray(last.target), np.asarray(last.eye) - np.asarray(last.target)
    for k, cam in enumerate(cameras[:-1]):
        # Frame k by hand: the up axis is +y, so the turn by a is x' = c x + s z, z' = -s x + c z.
        a = math.radians(3.0 * (k - 4))
        c, s = math.cos(a), math.sin(a)
        eye = target + np.array([c * offset[0] + s * offset[2], offset[1], -s * offset[0] + c * offset[2]]) * (
            1.0 + 0.02 * (4 - k))
        np.testing.assert_allclose(cam.eye, eye, atol=1e-12)
        assert (cam.target, cam.up, cam.fov_y, cam.width, cam.height) == (
            last.target, last.up, last.fov_y, last.width, last.height)
        # Its depth range brackets the scene from its own eye: every corner of the bounds fits.
        corners = np.array(list(itertools.product(*zip(*scene.bounds))), dtype=np.float64)
        depth = -cam.to_view(corners)[:, 2]
        assert depth.max() < cam.far
    # A tilted up axis turns the eye about that axis: its component along up stays.
    tilted = Camera(last.eye, last.target, (0.3, 1.0, 0.2), last.fov_y, 64, 48, last.near, last.far)
    up = np.asarray(tilted.up) / np.linalg.norm(tilted.up)
    for cam in camera_orbit(scene, tilted, frames=4, degrees=20.0, dolly=0.0):
        off = np.asarray(cam.eye) - np.asarray(cam.target)
        assert off @ up == pytest.approx(offset @ up, abs=1e-9)
        assert np.linalg.norm(off) == pytest.approx(np.linalg.norm(offset), rel=1e-12)
    assert camera_orbit(scene, last, frames=1) == [last]


@pytest.mark.parametrize("kwargs, message", [
    ({"frames": 0}, "frames must be an integer >= 1"),
    ({"frames": 2.5}, "frames must be an integer >= 1"),
    ({"degrees": float("nan")}, "degrees must be a finite number"),
    ({"dolly": float("inf")}, "dolly must be a finite number"),
    ({"dolly": -0.1}, "dolly must be >= 0"),
])
def test_camera_orbit_errors(kwargs, message):
    scene = builtin_scene("courtyard")
    with pytest.raises(ValueError, match=message):
        camera_orbit(scene, builtin_camera("courtyard", 16, 12), **kwargs)
    with pytest.raises(ValueError, match="last must be a hbao_warp.Camera"):
        camera_orbit(scene, "camera")
