"""Shared helpers of the benchmark scripts: argument parsing, the scene measured, device
description, tables and JSON."""

from __future__ import annotations

import argparse
import json
import os
import platform
import subprocess
import sys
from pathlib import Path

import warp as wp

# The mesh most scripts measure, under the data folder; ``--scene`` replaces it with a built-in.
DRAGON = "stanford/dragon_vrip.ply.gz"
DRAGON_VIEW = (0.35, 0.3, 1.0)  # the view direction of data/dragon.toml


class BenchmarkParser(argparse.ArgumentParser):
    """An argument parser whose usage errors are one line and exit 2."""

    def error(self, message):
        self.exit(2, f"{self.prog}: {message} (see --help)\n")


def base_parser(description: str, mesh: str | None = DRAGON, timing: bool = True,
                json_out: bool = True) -> BenchmarkParser:
    """The arguments the scripts share: an optional DATA_DIR and ``--device``; with ``json_out``,
    ``--json``; with ``mesh``, ``--mesh`` (that default, relative to DATA_DIR) and ``--scene`` (a built-in
    procedural scene instead, which needs no data folder; see :func:`load_benchmark_scene`); with
    ``timing``, ``--repeats`` and ``--warmup``."""
    p = BenchmarkParser(description=description, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("data_dir", type=Path, nargs="?", default=None,
                   help="folder holding stanford/ (default: $HBAO_WARP_DATA, else the data folder beside the "
                        "checkout); not read with --scene")
    if mesh is not None:
        add_scene_arguments(p, mesh)
    p.add_argument("--device", default=None, help="Warp device (default: cuda:0 if present, else cpu)")
    if timing:
        p.add_argument("--repeats", type=int, default=50, help="timed runs per case (median reported)")
        p.add_argument("--warmup", type=int, default=5, help="untimed runs per case")
    if json_out:
        p.add_argument("--json", type=Path, default=None, help="also write the results here as JSON")
    return p


def add_scene_arguments(p: argparse.ArgumentParser, mesh: str = DRAGON) -> None:
    from hbao_warp.scene import BUILTIN_SCENES

    p.add_argument("--mesh", default=mesh, help=f"mesh file, relative to DATA_DIR or absolute (default {mesh})")
    p.add_argument("--scene", default=None, choices=BUILTIN_SCENES, metavar="NAME",
                   help=f"a built-in procedural scene instead of --mesh: {', '.join(BUILTIN_SCENES)}")


def data_folder(args) -> Path:
    """DATA_DIR if given, else the library's data folder (``$HBAO_WARP_DATA`` or beside the checkout)."""
    from hbao_warp.config import data_dir

    return args.data_dir if getattr(args, "data_dir", None) is not None else data_dir()


def fail(message: str) -> None:
    """Stop with one line on stderr and exit status 2 (bad input)."""
    print(message, file=sys.stderr)
    raise SystemExit(2)


def mesh_path(args, relative: str, instead: str = "--scene NAME") -> Path:
    """``relative`` under the data folder (an absolute path as it is); exit 2 naming the folder,
    the ways to give one, and ``instead`` (how to measure a built-in scene) where the file is missing."""
    path = Path(relative)
    if not path.is_absolute():
        path = data_folder(args) / path
    if not path.is_file():
        fail(f"mesh {path} not found: pass DATA_DIR or set HBAO_WARP_DATA to the folder holding stanford/, "
             f"or measure a built-in scene with {instead}")
    return path


def load_benchmark_scene(args):
    """``(name, scene)``: the built-in ``args.scene``, else the mesh ``args.mesh`` (:func:`mesh_path`)."""
    from hbao_warp.scene import builtin_scene, load_scene

    if args.scene is not None:
        return args.scene, builtin_scene(args.scene)
    path = mesh_path(args, args.mesh)
    return path.name, load_scene(path)


def benchmark_camera(args, scene, width: int, height: int, direction=DRAGON_VIEW):
    """The view of the scene measured: a built-in's own camera, or a mesh framed from
    ``direction`` (default :data:`DRAGON_VIEW`, the seed's view of the Dragon; None:
    :meth:`~hbao_warp.Camera.frame`'s own)."""
    from hbao_warp import Camera
    from hbao_warp.scene import builtin_camera

    if args.scene is not None:
        return builtin_camera(args.scene, width, height)
    if direction is None:
        return Camera.frame(scene, width, height)
    return Camera.frame(scene, width, height, direction=direction)


def parse_size(text: str, least: int = 1) -> tuple[int, int]:
    """``"800x600"`` -> (800, 600), each at least ``least``; an argparse type (a bad one is a usage error)."""
    try:
        width, height = (int(v) for v in text.lower().split("x"))
    except ValueError:
        raise argparse.ArgumentTypeError(f"size must be WIDTHxHEIGHT, e.g. 160x120, got {text!r}") from None
    if width < least or height < least:
        raise argparse.ArgumentTypeError(f"size must be at least {least}x{least}, got {text!r}")
    return width, height


def parse_sizes(text: str) -> list[tuple[int, int]]:
    """``"800x600,3840x2160"`` -> [(800, 600), (3840, 2160)] (:func:`parse_size` each)."""
    return [parse_size(item) for item in text.split(",")]


def parse_caps(text: str) -> list:
    """``"none,48,40"`` -> [None, 48, 40]: register caps, None uncapped; an argparse type."""
    try:
        return [None if c.strip().lower() == "none" else int(c) for c in text.split(",")]
    except ValueError:
        raise argparse.ArgumentTypeError(f"caps are integers or 'none', comma-separated, got {text!r}") from None


def parse_ints(text: str) -> list:
    """``"128,96,64"`` -> [128, 96, 64]: positive integers, comma-separated; an argparse type."""
    try:
        values = [int(c) for c in text.split(",")]
    except ValueError:
        values = []
    if not values or min(values) < 1:
        raise argparse.ArgumentTypeError(f"expected positive integers, comma-separated, got {text!r}")
    return values


def pick_device(name):
    wp.init()
    if name is None:
        name = "cuda:0" if wp.get_cuda_device_count() > 0 else "cpu"
    return wp.get_device(name)


def describe_device(dev) -> str:
    if dev.is_cuda:
        try:
            driver = subprocess.run(
                ["nvidia-smi", "--query-gpu=name,driver_version,clocks.max.sm", "--format=csv,noheader"],
                capture_output=True, text=True, timeout=10,
            ).stdout.strip()
        except Exception:
            driver = ""
        return f"{dev.name} (sm_{dev.arch}, {dev.sm_count} SMs) {driver}; timing: CUDA events, median"
    return f"CPU {platform.processor() or platform.machine()} (Warp CPU backend, one thread); timing: wall clock, median"


def print_table(title: str, rows: list[dict], columns: list[str]) -> None:
    widths = {c: max(len(c), *(len(_fmt(r.get(c))) for r in rows)) for c in columns}
    print(f"\n{title}")
    print("  ".join(c.ljust(widths[c]) for c in columns))
    print("  ".join("-" * widths[c] for c in columns))
    for r in rows:
        print("  ".join(_fmt(r.get(c)).ljust(widths[c]) for c in columns))


def _fmt(v) -> str:
    if isinstance(v, float):
        return f"{v:.4g}"
    return "" if v is None else str(v)


def kernel_properties(kernel, dev) -> dict:
    """Registers per thread and local memory of ``kernel`` on CUDA (the driver's numbers); {} on the CPU."""
    if not dev.is_cuda:
        return {}
    try:
        return wp.get_cuda_kernel_properties(kernel, dev)
    except Exception as exc:  # older Warp: no query
        return {"error": str(exc)}


def write_json(path, payload) -> None:
    """Write ``payload`` to ``path`` (nothing for None) whole or not at all: through a temporary
    file beside it and a rename, so that a run killed while saving keeps the last complete file."""
    if path is not None:
        path = Path(path)
        path.parent.mkdir(parents=True, exist_ok=True)
        partial = path.with_name(path.name + ".partial")
        partial.write_text(json.dumps(payload, indent=2, default=str))
        os.replace(partial, path)


def provenance() -> dict:
    """What a result file must name besides the device: the Warp version and the commit measured
    (``dirty`` where the working tree differs from it; None outside a git checkout)."""
    root = Path(__file__).resolve().parents[1]

    def git(*args):
        try:
            run = subprocess.run(["git", "-C", str(root), *args], capture_output=True, text=True, timeout=10)
        except (OSError, subprocess.SubprocessError):
            return None
        return run.stdout.strip() if run.returncode == 0 else None

    commit = git("rev-parse", "HEAD")
    status = git("status", "--porcelain", "--untracked-files=no") if commit else None
    return {"warp": wp.__version__, "python": platform.python_version(), "commit": commit,
            "dirty": None if status is None else bool(status)}
