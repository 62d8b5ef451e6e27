"""Scenes: one triangle soup, its bounds and width. Loading from files and built-in procedural scenes."""

from __future__ import annotations

import gzip
import io
import math
import os
import warnings
import zlib
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from .camera import Camera


@dataclass(frozen=True)
class Scene:
    """A triangle soup: all AO needs of a scene.

    vertices: float32 (N, 3); faces: int32 (M, 3) indices into ``vertices``. Validated on
    construction: at least one triangle, finite vertices, indices in range.
    """

    vertices: np.ndarray
    faces: np.ndarray
    name: str = "scene"
    _bounds: tuple = field(init=False, repr=False, compare=False)

    def __post_init__(self):
        v = np.ascontiguousarray(self.vertices, dtype=np.float32)
        f = np.asarray(self.faces)
        if v.ndim != 2 or v.shape[1] != 3:
            raise ValueError(f"vertices must have shape (N, 3), got {v.shape}")
        if f.ndim != 2 or f.shape[1] != 3:
            raise ValueError(f"faces must have shape (M, 3), got {f.shape}")
        if len(f) == 0 or len(v) == 0:
            raise ValueError(f"scene {self.name!r} is empty: it needs at least one triangle")
        if not np.issubdtype(f.dtype, np.integer):
            raise ValueError(f"faces must be integer indices, got dtype {f.dtype}")
        if not np.all(np.isfinite(v)):
            bad = int(np.count_nonzero(~np.isfinite(v).all(axis=1)))
            raise ValueError(f"scene {self.name!r} has {bad} vertices that are not finite")
        if f.min() < 0 or f.max() >= len(v):
            raise ValueError(
                f"scene {self.name!r} has face indices in [{f.min()}, {f.max()}], outside [0, {len(v) - 1}]"
            )
        f = np.ascontiguousarray(f, dtype=np.int32)
        object.__setattr__(self, "vertices", v)
        object.__setattr__(self, "faces", f)
        used = v[np.unique(f)]
        object.__setattr__(self, "_bounds", (used.min(axis=0), used.max(axis=0)))

    @property
    def bounds(self) -> tuple[np.ndarray, np.ndarray]:
        """(min, max) corners of the axis-aligned box of the referenced vertices."""
        return self._bounds

    @property
    def width(self) -> float:
        """The model's width: the largest extent of its bounding box (the seed's radius unit)."""
        lo, hi = self._bounds
        return float(np.max(hi - lo))

    @property
    def num_triangles(self) -> int:
        return int(len(self.faces))

    def transformed(self, scale: float = 1.0, offset=(0.0, 0.0, 0.0)) -> "Scene":
        """The scene scaled about the origin by ``scale`` then moved by ``offset``."""
        v = self.vertices.astype(np.float64) * scale + np.asarray(offset, dtype=np.float64)
        return Scene(v.astype(np.float32), self.faces, self.name)


def check_scene(scene) -> None:
    """ValueError unless ``scene`` is a :class:`Scene`: the stages read its arrays and bounds, and
    anything else would fail deep inside them."""
    if not isinstance(scene, Scene):
        raise ValueError(f"scene must be a hbao_warp.Scene (load_scene, builtin_scene or Scene(vertices, faces)), "
                         f"got {type(scene).__name__}")


# The scene widths float32 renders and traces right (docs/precision.md, "Scale invariance"): AO does
# not change with the scale, but outside this range the G-buffer's normals and the ray tracer's
# hits lose their accuracy, so such a scene is refused rather than given a wrong or blank image.
SCENE_WIDTH_RANGE = (1e-8, 1e9)


def check_scene_and_camera(scene, camera) -> None:
    """:func:`check_scene`, ValueError unless ``camera`` is a :class:`~hbao_warp.Camera`, and
    ValueError for a scene whose width lies outside ``SCENE_WIDTH_RANGE``."""
    check_scene(scene)
    if not isinstance(camera, Camera):
        raise ValueError(f"camera must be a hbao_warp.Camera, got {type(camera).__name__}")
    lo, hi = SCENE_WIDTH_RANGE
    if not lo <= scene.width <= hi:
        raise ValueError(f"scene {scene.name!r} has width {scene.width:.3g}, outside the supported range [{lo:g}, "
                         f"{hi:g}] (float32 loses the geometry there; AO does not depend on the scale: give the "
                         f"scene and the camera other units, e.g. Scene.transformed(scale=...))")


# -------------------------------------------------------------------------------------------------
# Loading meshes from files

MESH_EXTENSIONS = (".obj", ".ply", ".stl", ".off", ".glb")
# Most bytes a mesh file may hold, unpacked if gzipped (the full Stanford Dragon is 34 MB of text).
MAX_MESH_BYTES = 2**30


def load_scene(path) -> Scene:
    """Read a triangle mesh file into a :class:`Scene` named after the file's stem.

    Formats: OBJ, PLY, STL, OFF and GLB, each optionally gzipped (``bunny.obj.gz``). Polygons are
    fan-triangulated; vertices are kept exactly as stored (no merging, no reordering). The meshes
    of a multi-mesh file (GLB) are merged into one soup with each node's transform applied.

    Raises ``ValueError`` naming the path for a missing file, an unknown extension, a file that
    does not parse, a file (unpacked) larger than ``MAX_MESH_BYTES``, and a mesh with no
    triangles, non-finite vertices, fractional or out-of-range indices.
    """
    if not isinstance(path, (str, os.PathLike)) or not str(path):
        raise ValueError(f"path must be a mesh file path (str or pathlib.Path), got {path!r}")
    path = Path(path).expanduser()
    if not path.exists():
        raise ValueError(f"mesh file {str(path)!r} does not exist")
    if not path.is_file():
        raise ValueError(f"mesh path {str(path)!r} is not a file")
    gzipped = path.suffix.lower() == ".gz"
    stripped = path.name[:-3] if gzipped else path.name  # "bunny.obj.gz" -> "bunny.obj"
    ext = Path(stripped).suffix.lower()
    if ext not in MESH_EXTENSIONS:
        allowed = ", ".join(MESH_EXTENSIONS)
        raise ValueError(
            f"mesh file {str(path)!r} has unknown extension {ext!r}; allowed: {allowed}, each optionally + .gz"
        )
    name = stripped[: len(stripped) - len(ext)]

    limit = f"{MAX_MESH_BYTES:,} bytes (hbao_warp.scene.MAX_MESH_BYTES)"
    if path.stat().st_size > MAX_MESH_BYTES:
        raise ValueError(f"mesh file {str(path)!r} is larger than the limit of {limit}")
    if gzipped:
        # Unpacked in a bounded read: a small file that inflates without end is refused, not
        # decompressed into all the memory there is.
        try:
            with gzip.open(path, "rb") as f:
                data = f.read(MAX_MESH_BYTES + 1)
        except (OSError, EOFError, zlib.error) as exc:
            raise ValueError(f"mesh file {str(path)!r} is not valid gzip data: {exc}") from exc
        if len(data) > MAX_MESH_BYTES:
            raise ValueError(f"mesh file {str(path)!r} unpacks to more than the limit of {limit}")
    else:
        data = path.read_bytes()
    try:
        if ext == ".obj":
            vertices, faces = _read_obj(data)
        else:
            arrays = _read_ascii_ply_triangles(data) if ext == ".ply" else None
            vertices, faces = arrays if arrays is not None else _read_with_trimesh(data, ext[1:])
    except Exception as exc:  # the parsers raise all kinds of exceptions on malformed input
        raise ValueError(
            f"could not parse mesh file {str(path)!r} as {ext[1:].upper()}: {type(exc).__name__}: {exc}"
        ) from exc
    try:
        return Scene(vertices, faces, name)
    except ValueError as exc:
        raise ValueError(f"{exc} (mesh file {str(path)!r})") from None


def _read_obj(data: bytes) -> tuple[np.ndarray, np.ndarray]:
    """Vertices and fan-triangulated faces of an OBJ file; everything else in it is ignored.

    Read directly rather than with trimesh because trimesh 5 resolves relative indices
    (``f -4 -3 -2 -1``, as in the Cornell box) against the wrong vertex count.
    """
    vertices, faces = [], []
    for line_number, line in enumerate(data.decode("utf-8", errors="replace").splitlines(), start=1):
        words = line.split()
        if not words:
            continue
        if words[0] == "v":
            vertices.append([float(w) for w in words[1:4]])
            if len(vertices[-1]) != 3:
                raise ValueError(f"line {line_number}: a vertex needs 3 coordinates: {line.strip()!r}")
        elif words[0] == "f":
            # "f 1 2 3", "f 1/1/1 2/2/2 ...", "f -4 -3 -2 -1": the first number is the vertex, 1-based,
            # negative counting back from the latest vertex.
            corners = [int(w.split("/")[0]) for w in words[1:]]
            if len(corners) < 3 or 0 in corners:
                raise ValueError(f"line {line_number}: a face needs 3 or more non-zero indices: {line.strip()!r}")
            corners = [c - 1 if c > 0 else len(vertices) + c for c in corners]
            faces.extend([corners[0], corners[k], corners[k + 1]] for k in range(1, len(corners) - 1))
    return np.asarray(vertices, dtype=np.float64).reshape(-1, 3), np.asarray(faces, dtype=np.int64).reshape(-1, 3)


def _read_ascii_ply_triangles(data: bytes) -> tuple[np.ndarray, np.ndarray] | None:
    """Vertices and faces of an ASCII PLY whose faces are all triangles, or ``None`` for any other PLY.

    trimesh parses ASCII PLY line by line (13 s for the full Stanford Dragon); this reads the
    common layout, one ``vertex`` element of scalars and one ``face`` element holding one list,
    in a single numpy call. Other layouts, and files that don't match their header, go to trimesh.
    """
    end = data.find(b"end_header")
    body = data.find(b"\n", end) + 1
    if not data.startswith(b"ply") or end < 0 or body == 0:
        return None
    fmt, elements = None, []  # elements: (name, count, [property words])
    for line in data[:end].decode("ascii", errors="replace").splitlines():
        words = line.split()
        if words[:1] == ["format"]:
            fmt = words[1:2]
        elif words[:1] == ["element"] and len(words) == 3:
            elements.append((words[1], int(words[2]), []))
        elif words[:1] == ["property"] and elements:
            elements[-1][2].append(words[1:])
    if fmt != ["ascii"] or [e[0] for e in elements] != ["vertex", "face"]:
        return None
    (_, n_vertices, vertex_props), (_, n_faces, face_props) = elements
    names = [p[-1] for p in vertex_props]
    if any(p[0] == "list" for p in vertex_props) or not {"x", "y", "z"} <= set(names):
        return None
    if len(face_props) != 1 or face_props[0][0] != "list":
        return None
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        try:
            values = np.fromstring(data[body:], dtype=np.float64, sep=" ")
        except ValueError:
            return None
    n_vertex_values = n_vertices * len(vertex_props)
    if values.size != n_vertex_values + 4 * n_faces:
        return None
    table = values[:n_vertex_values].reshape(n_vertices, len(vertex_props))
    face_rows = values[n_vertex_values:].reshape(n_faces, 4)
    if not np.all(face_rows[:, 0] == 3):
        return None
    fractional = np.flatnonzero(np.any(face_rows != np.round(face_rows), axis=1))
    if fractional.size:  # trimesh would truncate them to other vertices
        k = int(fractional[0])
        raise ValueError(f"face {k} has indices {face_rows[k, 1:].tolist()}: vertex indices must be whole numbers")
    xyz = table[:, [names.index("x"), names.index("y"), names.index("z")]]
    return xyz, face_rows[:, 1:].astype(np.int64)


def _read_with_trimesh(data: bytes, file_type: str) -> tuple[np.ndarray, np.ndarray]:
    """All triangles of a file trimesh reads, each mesh moved by its scene-graph node's transform."""
    import trimesh

    loaded = trimesh.load(io.BytesIO(data), file_type=file_type, force="scene", process=False)
    vertices, faces, offset = [], [], 0
    for node in loaded.graph.nodes_geometry:
        transform, geometry_name = loaded.graph[node]
        mesh = loaded.geometry[geometry_name]
        if not isinstance(mesh, trimesh.Trimesh) or len(mesh.faces) == 0:
            continue  # point clouds and paths have no triangles
        vertices.append(trimesh.transform_points(np.asarray(mesh.vertices, dtype=np.float64), transform))
        faces.append(np.asarray(mesh.faces, dtype=np.int64) + offset)
        offset += len(mesh.vertices)
    if not faces:
        return np.zeros((0, 3)), np.zeros((0, 3), dtype=np.int64)
    return np.concatenate(vertices), np.concatenate(faces)


# -------------------------------------------------------------------------------------------------
# Procedural geometry. Every helper returns (vertices float64 (N, 3), faces int64 (M, 3)) with
# faces wound counter-clockwise seen from outside (closed bodies) or from the side named.


def _grid_faces(rows: int, cols: int, wrap_rows: bool = False, wrap_cols: bool = False) -> np.ndarray:
    """Two triangles per cell of a ``rows x cols`` vertex grid stored row-major.

    The normal of each triangle points along ``dP/drow x dP/dcol``.
    """
    r = np.arange(rows if wrap_rows else rows - 1)[:, None]
    c = np.arange(cols if wrap_cols else cols - 1)[None, :]
    r1, c1 = (r + 1) % rows, (c + 1) % cols
    a, b, cc, d = np.broadcast_arrays(r * cols + c, r1 * cols + c, r1 * cols + c1, r * cols + c1)
    quads = np.stack([a, b, cc, d], axis=-1).reshape(-1, 4)
    return np.concatenate([quads[:, [0, 1, 2]], quads[:, [0, 2, 3]]])


def _quad(origin, u, v, nu: int = 1, nv: int = 1):
    """The parallelogram ``origin + s u + t v`` (s, t in [0, 1]) in ``nu x nv`` cells, normal along ``u x v``."""
    s = np.linspace(0.0, 1.0, nu + 1)[:, None, None]
    t = np.linspace(0.0, 1.0, nv + 1)[None, :, None]
    points = np.asarray(origin, float) + s * np.asarray(u, float) + t * np.asarray(v, float)
    return points.reshape(-1, 3), _grid_faces(nu + 1, nv + 1)


def _box(lo, hi):
    """The closed axis-aligned box [lo, hi]: 8 shared corners, 12 outward triangles."""
    (x0, y0, z0), (x1, y1, z1) = lo, hi
    corners = np.array([[x, y, z] for x in (x0, x1) for y in (y0, y1) for z in (z0, z1)], dtype=float)
    # Corner index 4*ix + 2*iy + iz; each quad counter-clockwise seen from outside.
    quads = np.array([[0, 1, 3, 2], [4, 6, 7, 5], [0, 4, 5, 1], [2, 3, 7, 6], [0, 2, 6, 4], [1, 5, 7, 3]])
    return corners, np.concatenate([quads[:, [0, 1, 2]], quads[:, [0, 2, 3]]])


def _ring(radius: float, segments: int, y: float = 0.0) -> np.ndarray:
    """``segments`` points on the circle of ``radius`` around the y axis at height ``y``."""
    theta = 2.0 * np.pi * np.arange(segments) / segments
    return np.stack([radius * np.cos(theta), np.full(segments, y), radius * np.sin(theta)], axis=-1)


def _cap_fan(centre: int, ring: np.ndarray, upward: bool) -> np.ndarray:
    """Triangles from vertex ``centre`` to consecutive ``ring`` vertices, facing +y or -y."""
    centres, nxt = np.full_like(ring, centre), np.roll(ring, -1)
    return np.stack([centres, nxt, ring] if upward else [centres, ring, nxt], axis=-1)


def _cylinder(base, radius: float, height: float, segments: int = 32):
    """A closed cylinder along +y standing on the point ``base``."""
    rings = [_ring(radius, segments, 0.0), _ring(radius, segments, height)]
    points = np.concatenate(rings + [[[0, 0, 0], [0, height, 0]]])
    ring = np.arange(segments)
    faces = np.concatenate([
        _grid_faces(2, segments, wrap_cols=True),
        _cap_fan(2 * segments, ring, upward=False),
        _cap_fan(2 * segments + 1, ring + segments, upward=True),
    ])
    return points + np.asarray(base, float), faces


def _sphere(centre, radius: float, segments: int = 48, rings: int = 24):
    """A closed UV sphere: ``rings`` latitude bands (pole fans at both ends), ``segments`` longitudes."""
    latitudes = np.pi * (np.arange(1, rings) / rings - 0.5)  # south to north, poles excluded
    bands = [_ring(radius * np.cos(a), segments, radius * np.sin(a)) for a in latitudes]
    points = np.concatenate(bands + [[[0, -radius, 0], [0, radius, 0]]])
    south, north = len(points) - 2, len(points) - 1
    faces = np.concatenate([
        _grid_faces(rings - 1, segments, wrap_cols=True),
        _cap_fan(south, np.arange(segments), upward=False),
        _cap_fan(north, np.arange(segments) + (rings - 2) * segments, upward=True),
    ])
    return points + np.asarray(centre, float), faces


def _torus(centre, major: float, minor: float, segments: int = 48, sides: int = 16):
    """A torus around the y axis (lying flat), tube radius ``minor`` at distance ``major``."""
    phi = 2.0 * np.pi * np.arange(sides) / sides
    tubes = [_ring(major + minor * np.cos(p), segments, minor * np.sin(p)) for p in phi]
    return np.concatenate(tubes) + np.asarray(centre, float), _grid_faces(sides, segments, True, True)


def _height_field(x: np.ndarray, z: np.ndarray, y: np.ndarray):
    """The surface ``(x[i], y[j, i], z[j])`` over a grid, triangles facing +y. ``y`` has shape (len(z), len(x))."""
    xx, zz = np.meshgrid(x, z)
    points = np.stack([xx, y, zz], axis=-1).reshape(-1, 3)
    return points, _grid_faces(len(z), len(x))  # rows along +z, columns along +x: z cross x = +y


def _stairs(x0: float, z0: float, z1: float, steps: int, run: float, rise: float):
    """A solid flight of ``steps`` steps climbing towards +x from ``x0``, one box per step."""
    return _merge([_box((x0 + k * run, 0.0, z0), (x0 + (k + 1) * run, (k + 1) * rise, z1)) for k in range(steps)])


def _rotated(part, axis, degrees: float, pivot=(0.0, 0.0, 0.0)):
    """``part`` turned by ``degrees`` about ``axis`` through ``pivot`` (right-hand rule)."""
    points, faces = part
    k = np.asarray(axis, float) / np.linalg.norm(axis)
    a = math.radians(degrees)
    cross = np.array([[0, -k[2], k[1]], [k[2], 0, -k[0]], [-k[1], k[0], 0]])
    rotation = np.eye(3) + math.sin(a) * cross + (1 - math.cos(a)) * cross @ cross  # Rodrigues
    pivot = np.asarray(pivot, float)
    return (points - pivot) @ rotation.T + pivot, faces


def _flipped(part):
    """``part`` with every triangle's winding reversed (a box seen from inside)."""
    points, faces = part
    return points, faces[:, ::-1]


def _merge(parts):
    points, faces, offset = [], [], 0
    for p, f in parts:
        points.append(p)
        faces.append(np.asarray(f) + offset)
        offset += len(p)
    return np.concatenate(points), np.concatenate(faces)


def _scene(name: str, parts) -> Scene:
    points, faces = _merge(parts)
    return Scene(points.astype(np.float32), faces.astype(np.int32), name)


# -------------------------------------------------------------------------------------------------
# Built-in scenes. All are y-up, floors at y = 0, and deterministic (no randomness).


def _courtyard() -> Scene:
    """An open courtyard, x and z in [-2, 2], y in [0, 1]: width 4.

    Contact shadows under boxes, a sphere and a torus on the floor; a crate 0.15 from two walls
    (narrow gaps); a small box on a crate; a plank leaning at 50 degrees against a pillar (acute
    creases with the floor and the pillar); a concave corner where two walls meet the floor; a
    flight of six steps; a barrel; open sky above everything.
    """
    plank_length, plank_angle, plank_x0 = 0.7, 50.0, -0.35
    pillar_x = plank_x0 + plank_length * math.cos(math.radians(plank_angle))  # where the plank's top edge rests
    plank = _rotated(_box((plank_x0, 0.0, -0.85), (plank_x0 + plank_length, 0.05, -0.65)),
                     (0, 0, 1), plank_angle, pivot=(plank_x0, 0.0, 0.0))
    return _scene("courtyard", [
        _quad((-2, 0, -2), (0, 0, 4), (4, 0, 0)),  # floor, facing +y
        _box((-2.0, 0.0, -2.0), (0.6, 1.0, -1.9)),  # back wall
        _box((-2.0, 0.0, -1.9), (-1.9, 1.0, 0.4)),  # left wall, meeting the back wall in a corner
        _box((-1.75, 0.0, -1.75), (-1.25, 0.5, -1.25)),  # crate in the corner
        _box((-1.65, 0.5, -1.6), (-1.4, 0.75, -1.35)),  # small box on the crate
        _box((pillar_x, 0.0, -0.9), (pillar_x + 0.3, 0.9, -0.6)),  # pillar
        plank,
        _box((-0.9, 0.0, -0.2), (-0.5, 0.25, 0.1)),  # low box
        _box((-0.5, 0.0, -0.15), (-0.3, 0.4, 0.05)),  # taller box touching the low one
        _stairs(0.9, -1.7, -1.1, steps=6, run=0.15, rise=0.1),
        _cylinder((0.5, 0.0, 0.3), 0.15, 0.4, segments=32),  # barrel
        _torus((1.1, 0.08, 0.9), 0.3, 0.08, segments=48, sides=16),
        _sphere((-0.8, 0.3, 0.9), 0.3, segments=48, rings=24),
    ])


def _room() -> Scene:
    """A closed room seen from inside: x in [-2, 2], y in [0, 2.5], z in [-2.5, 2.5]: width 5.

    Floor, four walls and a ceiling facing inwards; a table with a box on it; boxes in the two
    back corners (one stacked); a shelf of two boards with books on the right wall (x = 2).
    """
    legs = [_box((x, 0.0, z), (x + 0.06, 0.72, z + 0.06)) for x in (-0.56, 0.5) for z in (-0.96, -0.26)]
    books = [_box((1.72, 1.24, z), (2.0, 1.24 + h, z + 0.1)) for z, h in ((-1.3, 0.3), (-1.2, 0.26), (-1.1, 0.34))]
    return _scene("room", [
        _flipped(_box((-2.0, 0.0, -2.5), (2.0, 2.5, 2.5))),
        _box((-0.6, 0.72, -1.0), (0.6, 0.78, -0.2)),  # table top
        *legs,
        _box((-0.2, 0.78, -0.75), (0.1, 0.98, -0.45)),  # box on the table
        _box((-2.0, 0.0, -2.5), (-1.4, 0.6, -1.9)),  # back-left corner crate
        _box((-2.0, 0.6, -2.5), (-1.6, 1.0, -2.1)),  # stacked on it
        _box((1.5, 0.0, -2.5), (2.0, 0.5, -2.0)),  # back-right corner crate
        _box((1.65, 1.2, -1.4), (2.0, 1.24, 0.4)),  # lower shelf board
        _box((1.65, 1.7, -1.4), (2.0, 1.74, 0.4)),  # upper shelf board
        *books,
        _box((1.75, 1.74, -0.3), (2.0, 1.9, 0.1)),  # box on the upper board
        _box((1.7, 0.0, 0.8), (2.0, 0.9, 1.6)),  # cabinet against the right wall
    ])


def terrain_height(x, z):
    """Height of the ``"terrain"`` scene before it is shifted to start at y = 0: fixed waves and bumps."""
    x, z = np.asarray(x, float), np.asarray(z, float)
    waves = 0.10 * np.sin(1.7 * x + 0.4) * np.cos(1.3 * z) + 0.05 * np.sin(3.1 * x - 2.3 * z + 1.0)
    hills = (0.45 * np.exp(-((x - 0.7) ** 2 + (z + 0.6) ** 2) / 0.25)
             + 0.30 * np.exp(-((x + 1.1) ** 2 + (z - 1.0) ** 2) / 0.18))
    ridge = 0.35 * np.exp(-((x + 0.6 * z + 0.4) ** 2) / 0.04) * np.exp(-(z + 0.3) ** 2 / 1.5)  # a sharp ridge
    valley = -0.25 * np.exp(-((x - 0.8 * z - 0.2) ** 2) / 0.06)  # a valley running diagonally
    return waves + hills + ridge + valley


def _terrain() -> Scene:
    """A height field over x and z in [-2, 2] on 128 x 128 cells (32768 triangles), lowest point y = 0."""
    x = np.linspace(-2.0, 2.0, 129)
    z = np.linspace(-2.0, 2.0, 129)
    y = terrain_height(x[None, :], z[:, None])
    return _scene("terrain", [_height_field(x, z, y - y.min())])


def _plane() -> Scene:
    """The square y = 0, x and z in [-1, 1], as 2 triangles facing +y: width 2. Open, so A = 1 on it."""
    return _scene("plane", [_quad((-1, 0, -1), (0, 0, 2), (2, 0, 0))])


def _corner() -> Scene:
    """A concave right-angle corner: floor y = 0 (x in [0, 2], z in [-1, 1], facing +y) and wall
    x = 0 (y in [0, 2], z in [-1, 1], facing +x), meeting along the z axis. 4 triangles, width 2.

    For a floor point (d, 0, z) with ``|z| + R <= 1`` and ``d + R <= 2``, the corner is infinite
    within radius R (R = 0.5, a quarter of the width, works for ``|z| <= 0.5``). With uniform
    weighting and no falloff its visibility is ``(1 + d/R) / 2`` for d < R.
    """
    return _scene("corner", [_quad((0, 0, -1), (0, 0, 2), (2, 0, 0)), _quad((0, 0, -1), (0, 2, 0), (0, 0, 2))])


def vgroove_scene(opening_degrees: float = 90.0) -> Scene:
    """A V-shaped groove: two planes meeting along the z axis at an ``opening_degrees`` angle.

    Each plane runs 1 unit from the crease (the line x = y = 0) up at ``opening_degrees / 2`` from
    the +y axis, one towards -x and one towards +x, with z in [-1, 1]; both face into the opening.
    2 triangles each. ``opening_degrees`` in (0, 180]; 180 is a flat strip. At 90 degrees the
    width is 2 (along z) and a point at distance d from the crease sees the other plane as
    infinite within radius R when ``d + R <= 1`` and ``|z| + R <= 1``.
    """
    if not (isinstance(opening_degrees, (int, float)) and 0.0 < opening_degrees <= 180.0):
        raise ValueError(f"opening_degrees must be in (0, 180], got {opening_degrees!r}")
    half = math.radians(opening_degrees) / 2.0
    left = (-math.sin(half), math.cos(half), 0.0)
    right = (math.sin(half), math.cos(half), 0.0)
    return _scene("vgroove", [_quad((0, 0, -1), left, (0, 0, 2)), _quad((0, 0, -1), (0, 0, 2), right)])


def _box_scene() -> Scene:
    """The closed cube [-0.5, 0.5]^3: 8 shared vertices, 12 outward triangles, watertight. Width 1."""
    return _scene("box", [_box((-0.5, -0.5, -0.5), (0.5, 0.5, 0.5))])


def _thin() -> Scene:
    """Thin occluders over a wide floor: x and z in [-3, 3], y in [0, 1.5], width 6 (R = 1.5 at a quarter).

    Everything here is far thinner than R: a railing along z = -1.2 (three posts and two rails, 0.04
    thick), a plate 0.02 thick floating 0.25 above the floor, and five tilted leaves 0.01 thick at
    heights 0.15 to 0.6, where a depth buffer read as a height field casts far too much occlusion.
    The floor, seen at grazing angles towards the back, and the back wall (z = -3, facing +z, a long
    crease) are large flat areas that must not occlude themselves.
    """
    posts = [_box((x - 0.02, 0.0, -1.22), (x + 0.02, 0.7, -1.18)) for x in (-2.0, 0.0, 2.0)]
    rails = [_box((-2.2, y - 0.02, -1.22), (2.2, y + 0.02, -1.18)) for y in (0.35, 0.68)]
    leaf_poses = [  # centre, tilt axis, tilt in degrees
        ((-1.5, 0.2, 0.8), (1, 0, 0), 25.0),
        ((-1.1, 0.35, 1.2), (0, 0, 1), -30.0),
        ((-1.8, 0.5, 1.4), (1, 0, 1), 40.0),
        ((-0.8, 0.15, 0.5), (0, 0, 1), 15.0),
        ((-1.3, 0.6, 0.3), (1, 0, 0), -20.0),
    ]
    leaves = [_rotated(_box((x - 0.15, y - 0.005, z - 0.1), (x + 0.15, y + 0.005, z + 0.1)), axis, degrees,
                       pivot=(x, y, z)) for (x, y, z), axis, degrees in leaf_poses]
    return _scene("thin", [
        _quad((-3, 0, -3), (0, 0, 6), (6, 0, 0)),  # floor, facing +y
        _quad((-3, 0, -3), (6, 0, 0), (0, 1.5, 0)),  # back wall, facing +z
        *posts,
        *rails,
        _box((0.6, 0.25, 0.2), (1.6, 0.27, 1.0)),  # floating plate
        *leaves,
    ])


def torus_knot_scene(p: int = 2, q: int = 3, segments: int = 480, sides: int = 48, grooves: int = 6) -> Scene:
    """A closed, curved tube along the ``(p, q)`` torus knot: the stand-in for a scanned model.

    Like the Stanford models it is one closed, consistently wound surface of tens of thousands of
    triangles (``2 * segments * sides``: 46,080 by default), curved everywhere, with concavities at
    two scales: where the strands pass over one another (the trefoil's closest strands leave a
    gap of about a quarter of the tube's width), and ``grooves`` shallow grooves that spiral along
    the tube like the strands of a rope. The curve is ``((2 + cos qt) cos pt, sin qt,
    (2 + cos qt) sin pt)`` around the y axis (the knot lies flat), the tube's radius 0.65 (grooves
    0.1 deep), all scaled by 1/3 and lifted to stand on y = 0: width about 2.3. ``p`` and ``q`` must be coprime integers >= 1 for one closed strand (2, 3: the
    trefoil).
    """
    for name, value, least in (("p", p, 1), ("q", q, 1), ("segments", segments, 8), ("sides", sides, 3),
                               ("grooves", grooves, 0)):
        if isinstance(value, bool) or not isinstance(value, int) or value < least:
            raise ValueError(f"{name} must be an integer >= {least}, got {value!r}")
    if math.gcd(p, q) != 1:
        raise ValueError(f"p and q must be coprime (one closed strand), got p={p}, q={q}")

    def curve(t):
        ring = 2.0 + np.cos(q * t)
        return np.stack([ring * np.cos(p * t), np.sin(q * t), ring * np.sin(p * t)], axis=-1)

    t = 2.0 * np.pi * np.arange(segments) / segments
    centre = curve(t)
    tangent = curve(t + 1e-5) - curve(t - 1e-5)
    tangent /= np.linalg.norm(tangent, axis=1, keepdims=True)
    # The tube's frame: the direction away from the torus's core circle, made normal to the curve.
    # It is periodic in t (unlike a transported frame), so the tube closes without a seam.
    away = centre - np.stack([2.0 * np.cos(p * t), np.zeros_like(t), 2.0 * np.sin(p * t)], axis=-1)
    normal = away - np.sum(away * tangent, axis=1, keepdims=True) * tangent
    normal /= np.linalg.norm(normal, axis=1, keepdims=True)
    binormal = np.cross(tangent, normal)
    phi = 2.0 * np.pi * np.arange(sides) / sides
    # The grooves turn three times around the tube over the knot's length (a rope's twist).
    depth = 0.1 if grooves else 0.0
    radius = 0.65 - depth * (0.5 + 0.5 * np.cos(grooves * (phi[None, :] + 3.0 * t[:, None])))
    ring = np.cos(phi)[None, :, None] * normal[:, None, :] + np.sin(phi)[None, :, None] * binormal[:, None, :]
    points = (centre[:, None, :] + radius[..., None] * ring).reshape(-1, 3) / 3.0
    points[:, 1] -= points[:, 1].min()
    # dP/dt x dP/dphi points into the tube: reversed, the triangles face outwards.
    faces = _grid_faces(segments, sides, wrap_rows=True, wrap_cols=True)[:, ::-1]
    return _scene("knot", [(points, faces)])


_BUILDERS = {
    "courtyard": _courtyard,
    "room": _room,
    "terrain": _terrain,
    "plane": _plane,
    "corner": _corner,
    "vgroove": vgroove_scene,
    "box": _box_scene,
    "thin": _thin,
    "knot": torus_knot_scene,
}
BUILTIN_SCENES: tuple[str, ...] = tuple(_BUILDERS)
DEFAULT_SCENE = "courtyard"


def builtin_scene(name: str = DEFAULT_SCENE) -> Scene:
    """One of the procedural scenes in :data:`BUILTIN_SCENES`, the same arrays on every call.

    ``"courtyard"`` (default), ``"room"`` and ``"terrain"`` show the usual AO features; ``"plane"``,
    ``"corner"``, ``"vgroove"`` (90 degrees) and ``"box"`` are test primitives with known answers;
    ``"knot"`` (:func:`torus_knot_scene`) is a closed, curved mesh of 46,080 triangles with
    concavities, what the tests use where a scanned model's character matters.
    """
    if name not in _BUILDERS:
        raise ValueError(f"unknown builtin scene {name!r}; allowed: {', '.join(BUILTIN_SCENES)}")
    return _BUILDERS[name]()


# View of each builtin: ("frame", direction, fov_y) for Camera.frame, or ("look", eye, target, fov_y).
_BUILTIN_VIEWS = {
    "courtyard": ("look", (2.3, 2.3, 3.6), (-0.1, 0.15, -0.3), 40.0),
    "room": ("look", (-1.2, 1.6, 2.3), (0.7, 0.8, -1.0), 70.0),
    "terrain": ("look", (3.0, 3.2, 4.4), (0.0, 0.0, -0.2), 40.0),
    "plane": ("frame", (0.3, 1.0, 0.6), 40.0),
    "corner": ("frame", (1.0, 0.8, 0.6), 40.0),
    "vgroove": ("frame", (0.4, 0.8, 1.0), 40.0),
    "box": ("frame", (0.55, 0.45, 1.0), 40.0),
    "thin": ("look", (0.4, 0.9, 4.4), (0.0, 0.25, -1.0), 50.0),
    "knot": ("frame", (0.3, 1.0, 0.6), 40.0),
}


def camera_looking_at(scene: Scene, eye, target, width: int = 640, height: int = 480,
                      fov_y: float = 40.0, up=(0.0, 1.0, 0.0)) -> Camera:
    """A look-at camera whose near and far planes bracket ``scene``'s bounding sphere as seen from ``eye``."""
    check_scene(scene)
    lo, hi = (np.asarray(b, dtype=np.float64) for b in scene.bounds)
    radius = 0.5 * float(np.linalg.norm(hi - lo))
    distance = float(np.linalg.norm(np.asarray(eye, dtype=np.float64) - 0.5 * (lo + hi)))
    far = distance + 1.02 * radius
    near = max(distance - 1.02 * radius, 1e-3 * far)  # an eye inside the scene gets a near plane close by
    return Camera(tuple(eye), tuple(target), tuple(up), fov_y, width, height, near, far)


def camera_orbit(scene: Scene, last: Camera, frames: int = 8, degrees: float = 2.0, dolly: float = 0.015) -> list[Camera]:
    """A moving camera for previous-frame reuse: ``frames`` cameras, the last of them ``last``.

    Frame ``k`` (0-based) is ``last`` turned by ``degrees * (k - frames + 1)`` about the axis
    through its target along its ``up``, and pulled back from the target by the factor
    ``1 + dolly * (frames - 1 - k)``: the camera orbits and moves in, and the final frame is
    ``last`` itself (so its reference is the one of ``last``). The others keep ``last``'s target,
    up, field of view and resolution, with near and far planes that bracket ``scene`` from their
    own eye (:func:`camera_looking_at`), so the pulled-back frames do not clip the scene.
    ``degrees`` is any finite angle (negative turns the other way), ``dolly`` a finite number >= 0
    (0: orbit only).
    """
    check_scene(scene)
    if not isinstance(last, Camera):
        raise ValueError(f"last must be a hbao_warp.Camera, got {type(last).__name__}")
    if isinstance(frames, bool) or not isinstance(frames, (int, np.integer)) or frames < 1:
        raise ValueError(f"frames must be an integer >= 1, got {frames!r}")
    for name, value in (("degrees", degrees), ("dolly", dolly)):
        if isinstance(value, bool) or not isinstance(value, (int, float, np.floating, np.integer)) \
                or not math.isfinite(value):
            raise ValueError(f"{name} must be a finite number, got {value!r}")
    if dolly < 0.0:
        raise ValueError(f"dolly must be >= 0 (the relative pull-back a frame), got {dolly!r}")
    target = np.asarray(last.target, dtype=np.float64)
    offset = np.asarray(last.eye, dtype=np.float64) - target
    axis = np.asarray(last.up, dtype=np.float64)
    axis = axis / np.linalg.norm(axis)
    cameras = []
    for k in range(int(frames) - 1):
        a = math.radians(float(degrees) * (k - frames + 1))
        c, s = math.cos(a), math.sin(a)
        # Rodrigues' rotation of the eye's offset about the up axis.
        turned = offset * c + np.cross(axis, offset) * s + axis * (axis @ offset) * (1.0 - c)
        eye = target + turned * (1.0 + float(dolly) * (frames - 1 - k))
        cameras.append(camera_looking_at(scene, tuple(eye), tuple(target), last.width, last.height, last.fov_y, last.up))
    return cameras + [last]


def builtin_camera(
    name: str = DEFAULT_SCENE, width: int = 640, height: int = 480, fov_y: float | None = None
) -> Camera:
    """A good default camera for the builtin scene ``name``; the room's stands inside the room.

    ``fov_y`` (degrees) overrides the scene's default field of view.
    """
    scene = builtin_scene(name)
    view = _BUILTIN_VIEWS[name]
    if view[0] == "frame":
        _, direction, default_fov = view
        return Camera.frame(scene, width, height, direction=direction, fov_y=default_fov if fov_y is None else fov_y)
    _, eye, target, default_fov = view
    return camera_looking_at(scene, eye, target, width, height, fov_y=default_fov if fov_y is None else fov_y)
