"""Shared helpers of the benchmark scripts: argument parsing, device description, tables."""

from __future__ import annotations

import argparse
import json
import os
import platform
import subprocess
from pathlib import Path

import warp as wp


def base_parser(description: str) -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(description=description)
    p.add_argument("data_dir", type=Path, help="folder holding stanford/ and scenes/ meshes")
    p.add_argument("--device", default=None, help="Warp device (default: cuda:0 if present, else cpu)")
    p.add_argument("--repeats", type=int, default=50, help="timed runs per case (median reported)")
    p.add_argument("--warmup", type=int, default=5, help="untimed runs per case")
    p.add_argument("--json", type=Path, default=None, help="also write the results here as JSON")
    return p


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
