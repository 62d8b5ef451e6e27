"""Where the test meshes live, and TOML scene descriptions: scene + camera + HBAO parameters.

A description looks like::

    [scene]
    builtin = "courtyard"          # or: mesh = "${HBAO_WARP_DATA}/stanford/bunny.obj.gz"

    [camera]                       # all optional
    width = 800
    height = 600
    direction = [0.55, 0.45, 1.0]  # Camera.frame from this side; or eye = [...] and target = [...]
    up = [0.0, 1.0, 0.0]
    fov_y = 40.0

    [params]                       # any HBAOParams field, plus radius_fraction
    directions = 8
    steps = 8
    radius_fraction = 0.25         # radius as a fraction of the scene's width; or radius = 0.3

A ``[sweep]`` table is passed through untouched. Unknown tables and keys are errors, so that a typo
is never silently ignored. Relative mesh paths are relative to the TOML file's folder.
"""

from __future__ import annotations

import math
import os
import re
from dataclasses import fields, replace
from pathlib import Path

try:
    import tomllib
except ModuleNotFoundError:  # Python 3.10
    import tomli as tomllib

from .camera import Camera
from .params import HBAOParams
from .scene import BUILTIN_SCENES, DEFAULT_SCENE, Scene, builtin_camera, builtin_scene, camera_looking_at, load_scene

DATA_ENV = "HBAO_WARP_DATA"

TABLES = ("scene", "camera", "params", "sweep")
SCENE_KEYS = ("builtin", "mesh")
CAMERA_KEYS = ("width", "height", "fov_y", "direction", "eye", "target", "up", "near", "far")
PARAM_KEYS = tuple(f.name for f in fields(HBAOParams)) + ("radius_fraction",)

DEFAULT_WIDTH, DEFAULT_HEIGHT = 640, 480


def data_dir() -> Path:
    """The folder holding ``stanford/`` (the Stanford meshes) and ``scenes/`` (the Cornell box).

    ``$HBAO_WARP_DATA`` if set, else ``shared/data`` beside the repository checkout.
    """
    env = os.environ.get(DATA_ENV)
    if env:
        return Path(env).expanduser()
    return Path(__file__).resolve().parents[2] / "shared" / "data"


_DATA_VAR = re.compile(r"\$(\{" + DATA_ENV + r"\}|" + DATA_ENV + r"\b)")


def resolve_mesh_path(text: str, base_dir) -> Path:
    """A mesh path from a description: ``${HBAO_WARP_DATA}`` / ``$HBAO_WARP_DATA`` become
    :func:`data_dir`, ``~`` the home folder, and a relative path is taken relative to ``base_dir``."""
    if not isinstance(text, str) or not text.strip():
        raise ValueError(f"mesh must be a non-empty path string, got {text!r}")
    path = Path(os.path.expanduser(_DATA_VAR.sub(lambda _: str(data_dir()), text)))
    return path if path.is_absolute() else Path(base_dir) / path


def _check_keys(table: str, value, allowed) -> dict:
    if not isinstance(value, dict):
        raise ValueError(f"[{table}] must be a table, got {value!r}")
    unknown = [k for k in value if k not in allowed]
    if unknown:
        raise ValueError(
            f"unknown key{'s' if len(unknown) > 1 else ''} {', '.join(map(repr, unknown))} in [{table}]; "
            f"allowed keys: {', '.join(allowed)}"
        )
    return dict(value)


def _check_vec3(table: str, key: str, value):
    ok = isinstance(value, (list, tuple)) and len(value) == 3
    ok = ok and all(isinstance(x, (int, float)) and not isinstance(x, bool) and math.isfinite(x) for x in value)
    if not ok:
        raise ValueError(f"[{table}] {key} must be a list of 3 finite numbers, got {value!r}")


def validate_config(raw: dict) -> dict:
    """Check a parsed description and return it as ``{"scene", "camera", "params"[, "sweep"]}``.

    ``scene`` holds exactly one of ``builtin`` / ``mesh`` (default: the builtin courtyard).
    Values are checked here as far as they can be without the scene: HBAOParams fields fully,
    camera vectors' shapes. Raises ``ValueError`` naming the offending table and key.
    """
    if not isinstance(raw, dict):
        raise ValueError(f"a scene description must be a table, got {type(raw).__name__}")
    unknown = [k for k in raw if k not in TABLES]
    if unknown:
        raise ValueError(f"unknown table or key {', '.join(map(repr, unknown))}; allowed tables: {', '.join(TABLES)}")

    scene = _check_keys("scene", raw.get("scene", {}), SCENE_KEYS)
    if "builtin" in scene and "mesh" in scene:
        raise ValueError("[scene] takes one of builtin or mesh, not both")
    if "mesh" in scene:
        if not isinstance(scene["mesh"], str) or not scene["mesh"].strip():
            raise ValueError(f"[scene] mesh must be a non-empty path string, got {scene['mesh']!r}")
    else:
        scene.setdefault("builtin", DEFAULT_SCENE)
        if scene["builtin"] not in BUILTIN_SCENES:
            raise ValueError(f"[scene] builtin must be one of {', '.join(BUILTIN_SCENES)}; got {scene['builtin']!r}")

    camera = _check_keys("camera", raw.get("camera", {}), CAMERA_KEYS)
    for key in ("direction", "eye", "target", "up"):
        if key in camera:
            _check_vec3("camera", key, camera[key])
    if ("eye" in camera) != ("target" in camera):
        raise ValueError("[camera] eye and target go together: give both or neither")
    if "eye" in camera and "direction" in camera:
        raise ValueError("[camera] takes direction (framing the scene) or eye and target, not both")

    params = _check_keys("params", raw.get("params", {}), PARAM_KEYS)
    if "radius" in params and "radius_fraction" in params:
        raise ValueError("[params] takes radius (world units) or radius_fraction (of the scene width), not both")
    if "radius_fraction" in params:
        fraction = params["radius_fraction"]
        if isinstance(fraction, bool) or not isinstance(fraction, (int, float)) or not (
            math.isfinite(fraction) and fraction > 0
        ):
            raise ValueError(f"[params] radius_fraction must be a positive number, got {fraction!r}")
    HBAOParams(**{k: v for k, v in params.items() if k != "radius_fraction"})  # raises on a bad value

    config = {"scene": scene, "camera": camera, "params": params}
    if "sweep" in raw:
        config["sweep"] = raw["sweep"]
    return config


def read_toml(path, kind: str = "scene description") -> dict:
    """The TOML file at ``path`` as a dict; ValueError naming the ``kind`` of file and the path
    where it is missing or not valid TOML (every description the toolkit reads comes this way)."""
    path = Path(path).expanduser()
    try:
        with open(path, "rb") as f:
            return tomllib.load(f)
    except FileNotFoundError:
        raise ValueError(f"{kind} {str(path)!r} does not exist") from None
    except tomllib.TOMLDecodeError as exc:
        raise ValueError(f"{kind} {str(path)!r} is not valid TOML: {exc}") from None


def load_config(path, raw: dict | None = None) -> dict:
    """Parse and validate the TOML description at ``path`` (see :func:`validate_config`); ``raw``:
    the file already read by :func:`read_toml`.

    Build it with ``scene_from_config(config, Path(path).parent)``.
    """
    path = Path(path).expanduser()
    if raw is None:
        raw = read_toml(path)
    try:
        return validate_config(raw)
    except ValueError as exc:
        raise ValueError(f"{path}: {exc}") from None


def scene_from_config(config: dict, base_dir=".") -> tuple[Scene, Camera, HBAOParams]:
    """The scene, camera and parameters a description names; mesh paths are relative to ``base_dir``.

    Camera: see :func:`camera_from_table`.
    """
    config = validate_config(config)
    scene = scene_from_table(config["scene"], base_dir)
    camera = camera_from_table(scene, config["camera"], config["scene"].get("builtin"))
    return scene, camera, params_from_table(scene, config["params"])


def scene_from_table(spec: dict, base_dir=".") -> Scene:
    """The scene of a validated ``[scene]`` table: its ``mesh`` (relative to ``base_dir``) or its builtin."""
    if "mesh" in spec:
        path = resolve_mesh_path(spec["mesh"], base_dir)
        if not path.exists() and _DATA_VAR.search(spec["mesh"]):
            # The usual cause is the data folder, not the description: say which one was used.
            env = os.environ.get(DATA_ENV)
            where = (f"{DATA_ENV} is {env}" if env else
                     f"{DATA_ENV} is not set, so {data_dir()} (shared/data beside the checkout) was used")
            raise ValueError(f"mesh file {str(path)!r} does not exist; the description names it through "
                             f"${{{DATA_ENV}}} and {where}; set {DATA_ENV} to the folder holding stanford/ "
                             f"and scenes/")
        return load_scene(path)
    return builtin_scene(spec.get("builtin", DEFAULT_SCENE))


def camera_from_table(scene: Scene, cam: dict, builtin: str | None = None, width: int = DEFAULT_WIDTH,
                      height: int = DEFAULT_HEIGHT) -> Camera:
    """The camera of a validated ``[camera]`` table for ``scene`` (the builtin ``builtin``, or None
    for a mesh). ``eye``/``target`` give a look-at camera; ``direction`` (or ``up``, or a mesh)
    frames the scene with :meth:`Camera.frame`; a builtin with neither gets :func:`builtin_camera`,
    with the builtin's own field of view unless ``fov_y`` is given. ``near``/``far`` override the
    automatic depth range; ``width``/``height`` are used where the table has none.
    """
    width, height = cam.get("width", width), cam.get("height", height)
    optional = {k: tuple(cam[k]) if k == "up" else cam[k] for k in ("fov_y", "up") if k in cam}
    if "eye" in cam:
        camera = camera_looking_at(scene, tuple(cam["eye"]), tuple(cam["target"]), width, height, **optional)
    elif builtin is not None and "direction" not in cam and "up" not in cam:
        camera = builtin_camera(builtin, width, height, fov_y=cam.get("fov_y"))
    else:
        if "direction" in cam:
            optional["direction"] = tuple(cam["direction"])
        camera = Camera.frame(scene, width, height, **optional)
    if "near" in cam or "far" in cam:
        camera = replace(camera, near=cam.get("near", camera.near), far=cam.get("far", camera.far))
    return camera


def params_from_table(scene: Scene, table: dict) -> HBAOParams:
    """The HBAOParams of a validated ``[params]`` table, ``radius_fraction`` taken of ``scene``'s width."""
    params = dict(table)
    fraction = params.pop("radius_fraction", None)
    if fraction is not None:
        params["radius"] = float(fraction) * scene.width
    return HBAOParams(**params)
