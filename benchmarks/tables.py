"""Regenerate the tables of README.md and docs/*.md from the results of record in benchmarks/results/.

    python -m benchmarks.tables            # rewrite every table that is out of date, in place
    python -m benchmarks.tables --check    # change nothing; exit 1 naming each table that differs

A table lives in a Markdown file between ``<!-- table:NAME -->`` and ``<!-- /table:NAME -->``;
:data:`TABLES` says which groups of measurements each NAME cites, its header and its rows. A cell
is text with fields ``{GROUP.KEY|FORMAT}`` taken from ``measurements[GROUP][KEY]`` (or
``{seed_reported.KEY}``, the seed's own numbers, and ``{device}``), or a function of those
measurements (whether a target is met is computed, never written by hand).

Each group is read from the JSON a benchmark wrote with ``--json`` (:data:`RECORD`: ``seed`` from
``python -m benchmarks.seed_dragon``, ``perf_quick`` from ``python -m benchmarks.perf --quick``,
``temporal`` from ``python -m benchmarks.temporal``, ``beyond`` from ``python -m
benchmarks.beyond_one_layer``, ``rays`` from ``python -m benchmarks.rays``, ``tune`` from ``python
-m benchmarks.tune_defaults``), through that group's adapter (:data:`ADAPTERS`), which takes the
measurements out of the run's own rows and names them as the tables do. A run file names its
``device``, ``driver``, ``warp`` (the Warp version) and ``commit``; it is also checked to have run
the experiment the tables describe (:data:`SCENE_CHECKS` and :data:`EXPERIMENTS`: the full Stanford
Dragon, at 800×600 where the table says so; the Dragon and the room for ``beyond``, the three
scenes and budgets of the tuning study for ``tune``) and to have run to its end. A table whose rows
depend on the run (the Pareto rows of a view, the options of the ray tracer) has a function of the
measurements for its rows, which names the fields its cells read. :data:`RECORD` lists each group's files
newest first and the first present is read; ``h100_transcribed.json`` (``"source":
"transcribed"``: numbers transcribed from an earlier report, whose driver, Warp version and commit
were not recorded; its ``measurements`` already named as the tables name them) stands in where no
run file of that group is there. Below each table a line names the files it came from, the
command, device, driver, Warp version and commit of each, and says which numbers were transcribed.

Only the standard library: it runs without the package installed.
"""

from __future__ import annotations

import argparse
import json
import os
import re
import sys
import tempfile
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
RESULTS = ROOT / "benchmarks" / "results"
TRANSCRIBED = "h100_transcribed.json"

# The files each group of measurements may come from, newest first: the first present is read.
RECORD = {
    "seed": ("seed_dragon.json", TRANSCRIBED),
    "perf_quick": ("perf_quick.json", "perf_quick_h100_kernel_family.json"),
    "temporal": ("temporal.json", TRANSCRIBED),
    "beyond": ("beyond_one_layer_h100.json", "beyond_one_layer_h200.json"),
    "rays": ("rays_h200.json",),
    "tune": ("tune_defaults_h200.json",),
}
# How a table's note names each group where a table cites more than one.
GROUP_LABELS = {"seed": "the seed's experiment", "perf_quick": "the kernels, frames and speed variants",
                "temporal": "temporal reuse", "beyond": "the ladder and the Pareto front",
                "rays": "the ray tracer and the hybrid", "tune": "the tuning study"}

# The seed's own numbers: Bavoil, Sainz and Dimitrov, "Image-Space Horizon-Based Ambient
# Occlusion", SIGGRAPH 2008 talk, the Dragon at 800x600 on a 2008 GPU.
SEED_REPORTED = {"split_8x8_ms": 7.9, "split_16x16_ms": 26.9, "split_over_horizon": 1.5}

# What the tables describe, which a run of record must have measured.
DRAGON = "dragon_vrip.ply.gz"
DRAGON_TRIANGLES = 871_414

FORMATS = {
    # Milliseconds: three significant digits, at least three decimals below 1 ms (0.030, 0.691, 2.67).
    "ms": lambda v: (f"{v:.3g}" if abs(v) >= 1 else f"{v:.3f}") + " ms",
    "ms2": lambda v: f"{v:.2f} ms",  # the seed's runs were reported to 0.01 ms
    "ratio": lambda v: f"{v:.2f}×",
    "times": lambda v: f"{v:,.0f}×",
    "signed": lambda v: f"{v:+.5f}".replace("-", "−"),
    "g": lambda v: f"{v:g}",
    "g3": lambda v: f"{v:.3g}",
    "rmse": lambda v: f"{v:.3f}",
    "bias": lambda v: f"{v:+.3f}".replace("-", "−"),
    "percent": lambda v: f"{100 * v:.1f} %",
    "mrays": lambda v: f"{v / 1e6:.2f} M",
}
_FIELD = re.compile(r"\{(\w+)(?:\.(\w+))?(?:\|(\w+))?\}")


def error(message: str):
    """Stop with one line on stderr (exit status 1)."""
    raise SystemExit(f"tables.py: error: {message}")


class _Group(dict):
    """One group's measurements; a missing one stops with a line naming the file it should be in."""

    def __init__(self, values: dict, path):
        super().__init__(values)
        self.path = path

    def __missing__(self, key):
        error(f"results file {self.path} has no measurement {key!r}")


def _value(results: dict, run: str, key: str | None):
    if key is None:
        return results[run]
    if run == "seed_reported":
        return results["seed_reported"][key]
    return results["measurements"][run][key]


def cell(text: str, results: dict) -> str:
    """``text`` with each ``{RUN.KEY|FORMAT}`` field replaced by its formatted value."""
    def fill(match):
        run, key, fmt = match.groups()
        value = _value(results, run, key)
        return FORMATS[fmt or "g"](value) if fmt or not isinstance(value, str) else value
    return _FIELD.sub(fill, text)


def met(condition):
    """A cell saying whether a target is met, computed from the measurements (``m[run][key]``)."""
    return lambda results: "yes" if condition(results["measurements"]) else "no"


# ---------------------------------------------------------------------------------------------
# Adapters: a run's JSON -> the measurements of its group, named as the tables name them
# ---------------------------------------------------------------------------------------------
def _by(rows, *keys):
    return {tuple(row[k] for k in keys) if len(keys) > 1 else row[keys[0]]: row for row in rows}


def seed_measurements(run: dict) -> dict:
    """``python -m benchmarks.seed_dragon``: each formulation's AO pass at 8×8 and 16×16, their
    ratio, the whole frame (8×8 "horizon") replayed from a CUDA graph, and the rasteriser launched
    from Python and replayed from a graph."""
    by = _by(run["rows"], "config", "formulation")
    m = {}
    for d in (8, 16):
        split, horizon = by.get((f"{d}x{d}x1", "split")), by.get((f"{d}x{d}", "horizon"))
        if split:
            m[f"split_{d}x{d}_ms"] = split["ao_ms"]
        if horizon:
            m[f"horizon_{d}x{d}_ms"] = horizon["ao_ms"]
        if split and horizon:
            m[f"split_over_horizon_{d}x{d}"] = split["ao_ms"] / horizon["ao_ms"]
    if ("8x8", "horizon") in by:
        m["frame_graph_ms"] = by[("8x8", "horizon")].get("graph_frame_ms")
    raster = run.get("raster") or {}
    m["raster_ms"], m["raster_graph_ms"] = raster.get("ms"), raster.get("graph_ms")
    return {k: v for k, v in m.items() if v is not None}


# perf's variant names, as the tables name them
PERF_VARIANTS = {"generic": "exact", "fast": "fast", "deinterleaved fast": "fast_deinterleaved"}
KERNEL_LABELS = {"generic": "exact", "fast": "fast math", "deinterleaved fast": "fast math, deinterleaved"}


def perf_measurements(run: dict) -> dict:
    """``python -m benchmarks.perf``: per resolution ``R`` and configuration ``C`` the "horizon"
    passes ``ao_R_C_V_ms`` and their floors ``floor_R_C_V_ms`` (V: exact, fast, fast_deinterleaved),
    the whole frames ``frame_R_V_ms`` (8×8, blur fused with the composite, one graph); at the largest
    size the HBAO kernels within 2× of their floor and the worst; half resolution, deinterleaving,
    PyTorch and the ray tracer at equal error, as perf's summary picks them."""
    m = {}
    for res, section in (run.get("resolutions") or {}).items():
        for row in section.get("rows", []):
            if row["estimator"] == "horizon" and row["variant"] in PERF_VARIANTS:
                v = PERF_VARIANTS[row["variant"]]
                m[f"ao_{res}_{row['config']}_{v}_ms"] = row["ao_ms"]
                m[f"floor_{res}_{row['config']}_{v}_ms"] = row["floor_ms"]
        for frame in section.get("frames", []):
            words = frame["case"].split()  # "800x600 8x8 horizon fast fused": the tables' frames are of 8x8
            variant = " ".join(words[3:-1])
            if words[1] == "8x8" and words[-1] == "fused" and variant in PERF_VARIANTS:
                m[f"frame_{res}_{PERF_VARIANTS[variant]}_ms"] = frame["frame_ms"]
    big = run.get("config", {}).get("big")
    big_rows = [row for row in (run.get("resolutions") or {}).get(f"{big[0]}x{big[1]}" if big else "", {}).get("rows", [])
                if row["estimator"] in ("horizon", "split")]
    if big_rows:
        worst = max(big_rows, key=lambda row: row["ao/floor"])
        m["floor_kernels"] = len(big_rows)
        m["floor_kernels_within_2x"] = sum(row["ao/floor"] <= 2.0 for row in big_rows)
        m["floor_worst_ratio"] = worst["ao/floor"]
        m["floor_worst_kernel"] = (f"{worst['config'].replace('x', '×')} \"{worst['estimator']}\" "
                                   f"({KERNEL_LABELS.get(worst['variant'], worst['variant'])})")
    half = run.get("half") or {}
    rows = _by(half.get("rows", []), "resolution", "variant")
    if ("half", "fast") in rows:
        res = f"{half['width']}x{half['height']}"
        m[f"half_{res}_8x8_fast_ms"] = rows[("half", "fast")]["ao_ms"]
        m[f"half_full_{res}_8x8_fast_ms"] = rows[("full", "fast")]["ao_ms"]
        m[f"half_speedup_{res}_8x8_fast"] = rows[("half", "fast")]["speedup_vs_full"]
        m["half_rmse_change"] = rows[("half", "fast")]["rmse_increase"]
    for row in (run.get("deinterleaved") or {}).get("rows", []):
        if row["variant"] in ("deinterleaved", "deinterleaved fast") and "speedup_same_math" in row:
            math = "fast" if row["variant"].endswith("fast") else "exact"
            m[f"deinterleaved_speedup_{row['config']}_{math}"] = row["speedup_same_math"]
            m[f"deinterleaved_rmse_{row['config']}_{math}"] = row["rmse_same_math"]
    torch = run.get("torch") or {}
    warp_rows = [row for row in torch.get("rows", []) if row["implementation"].startswith("warp")]
    if warp_rows:
        m[f"torch_speedup_{torch['width']}x{torch['height']}_8x8"] = max(row["torch/warp"] for row in warp_rows)
    pick = _by([row for row in (run.get("vs_reference") or {}).get("rows", []) if "rt/hbao" in row],
               "config", "variant", "image").get(("8x8", "fast", "blurred"))
    if pick and (pick.get("bound") is None or "rt/hbao_interp" in pick):  # a bound is not a measurement
        m["raytracer_speedup_equal_rmse"] = pick.get("rt/hbao_interp", pick["rt/hbao"])
        m["raytracer_rays_equal_rmse"] = pick.get("rays_interp", pick["rays_n"])
    return m


TEMPORAL_ROWS = {"temporal_4x4": "temporal 4x4", "temporal_2x8": "temporal 2x8", "single_16x16": "single 16x16",
                 "limit_4_steps": "limit of 4-step frames"}


def temporal_measurements(run: dict) -> dict:
    """``python -m benchmarks.temporal``: the last frame's RMSE after the blur against the
    ray-traced reference, ``rmse_NAME`` for temporal 4×4 and 2×8, a single 16×16 frame and the
    limit of 4-step frames; and the number of ``frames``."""
    by = _by(run["rows"], "config")
    m = {f"rmse_{key}": by[name]["last_ref_blur"] for key, name in TEMPORAL_ROWS.items() if name in by}
    m["frames"] = run.get("frames")
    return m


# The views of ``python -m benchmarks.beyond_one_layer`` the tables cite, and the goals for
# each: a time of AO and blur (ms), an RMSE bound and a bound on |bias| (None: none).
BEYOND_VIEWS = {"dragon": {"scene": "dragon_vrip", "triangles": DRAGON_TRIANGLES, "width": 800, "height": 600},
                "room": {"scene": "room", "width": 1920, "height": 1080}}
VIEW_LABELS = {"dragon": "the Dragon, 800×600", "room": "the room, 1920×1080"}
GOALS = {"dragon": {"ms": 0.5, "rmse": 0.035, "bias": None}, "room": {"ms": 1.5, "rmse": 0.06, "bias": 0.03}}
# The ladder's parts, in its order, as the tables name them.
LADDER_PARTS = {"sampling": "sampling (the estimate against its converged value)",
                "estimator": "estimator (a horizon against \"a hit within R\" on one layer)",
                "guard_band": "guard band (the viewport against a margin beyond it)",
                "layers": "hidden layers and thickness (one layer against several, each with its back face)",
                "rest": "the rest: off screen beyond the margin, behind the layers kept, thinner than a pixel",
                "total": "total (the estimate against the reference)"}
FRONT_FIELDS = ("config", "estimator", "layers", "guard_band", "fallback_rays", "ms_ao", "ms_blur", "ms_total", "rmse",
                "bias", "one_layer")
GOAL_FIELDS = ("ms", "rmse", "bias")


def beyond_measurements(run: dict) -> dict:
    """``python -m benchmarks.beyond_one_layer``: per view ``V`` (dragon, room) the ladder's
    ``V_ladder_rmse_PART`` and ``V_ladder_bias_PART`` (:data:`LADDER_PARTS`) of ``V_ladder_estimator``,
    and the front's measured rows ``V_rowI_FIELD`` (:data:`FRONT_FIELDS`, ``V_rowI_pareto``: on the
    Pareto front), ``V_rows`` of them, in the run's order."""
    views = {view["view"]: view for view in run["views"]}
    m = {}
    for name in BEYOND_VIEWS:
        view = views[name]
        ladder = view["ladder"]
        m[f"{name}_ladder_estimator"] = ladder["estimator"]
        for part in LADDER_PARTS:
            m[f"{name}_ladder_rmse_{part}"] = ladder["rmse"][part]
            m[f"{name}_ladder_bias_{part}"] = ladder["bias"][part]
        # a row that failed or has no finite error is not measured (the benchmark leaves it off its front too)
        rows = [row for row in view["rows"] if "error" not in row and isinstance(row.get("rmse"), (int, float))
                and row["rmse"] == row["rmse"]]
        pareto = set(view["pareto"])
        m[f"{name}_rows"] = len(rows)
        for i, row in enumerate(rows):
            for key in FRONT_FIELDS:
                m[f"{name}_row{i}_{key}"] = row[key]
            m[f"{name}_row{i}_pareto"] = row["config"] in pareto
    return m


def rays_measurements(run: dict) -> dict:
    """``python -m benchmarks.rays``: the reference trace's options ``refI_{bvh,order,query,grays,ms,build_s}``
    (``refs`` of them), the hybrid's ``hybridI_{bvh,slices,fallback_rays,pixels,slices_flagged,rays,ms,screen_ms,grays}``
    (``hybrids``) and the images' errors ``accI_{image,rmse,rmse_corrected,bias}`` (``accs``), in the run's order."""
    m = {"refs": len(run["reference"]), "hybrids": len(run["hybrid"]), "accs": len(run["accuracy"]),
         "reference_rays_per_pixel": run["reference_rays_per_pixel"], "covered_pixels": run["covered_pixels"]}
    for i, row in enumerate(run["reference"]):
        m.update({f"ref{i}_bvh": row["bvh"], f"ref{i}_order": row["order"], f"ref{i}_query": row["query"],
                  f"ref{i}_grays": row["grays_per_s"], f"ref{i}_ms": row["ms"], f"ref{i}_build_s": row["bvh_build_s"]})
    for i, row in enumerate(run["hybrid"]):
        m.update({f"hybrid{i}_bvh": row["bvh"], f"hybrid{i}_slices": row["slices"],
                  f"hybrid{i}_fallback_rays": row["fallback_rays"], f"hybrid{i}_pixels": row["pixels_flagged"],
                  f"hybrid{i}_slices_flagged": row["slices_flagged"], f"hybrid{i}_rays": row["rays"],
                  f"hybrid{i}_ms": row["ms"], f"hybrid{i}_screen_ms": row["screen_ms"],
                  f"hybrid{i}_grays": row["grays_per_s"]})
    for i, row in enumerate(run["accuracy"]):
        m.update({f"acc{i}_image": row["image"], f"acc{i}_rmse": row["rmse"],
                  f"acc{i}_rmse_corrected": row["rmse_corrected"], f"acc{i}_bias": row["bias"]})
    return m


TUNE_FIELDS = ("size", "scene", "goal", "trials", "chosen", "tuned_ms", "tuned_err", "default_ms", "default_err",
               "held_tuned_ms", "held_tuned_err", "held_default_ms", "held_default_err", "generalises")


def tune_measurements(run: dict) -> dict:
    """``python -m benchmarks.tune_defaults``: the rows of the table it prints, ``rowI_FIELD``
    (:data:`TUNE_FIELDS`; a goal nothing meets has no tuned or held-out fields), ``rows`` of them."""
    m = {"rows": len(run["table"])}
    for i, row in enumerate(run["table"]):
        for key in ("size", "scene", "goal", "trials", "chosen", "default_ms", "default_err"):
            m[f"row{i}_{key}"] = row[key]
        m.update({f"row{i}_{key}": row[key] for key in TUNE_FIELDS if key in row and row[key] is not None})
    return m


ADAPTERS = {"seed": seed_measurements, "perf_quick": perf_measurements, "temporal": temporal_measurements,
            "beyond": beyond_measurements, "rays": rays_measurements, "tune": tune_measurements}
# What each group's run must have measured: the image size where the tables name one.
EXPERIMENTS = {"seed": {"size": [800, 600]}, "perf_quick": {}, "temporal": {"size": [800, 600], "frames": 8},
               "beyond": {"quick": False}, "rays": {"resolution": [800, 600], "quick": False},
               "tune": {"sizes": ["800x600"], "budgets_ms": [0.1, 0.2, 0.5]}}
TUNE_SCENES = ("dragon_vrip", "courtyard", "room")


def _full_dragon(run: dict, path) -> None:
    scene, triangles = run.get("scene"), run.get("triangles")
    if scene != DRAGON or triangles not in (None, DRAGON_TRIANGLES):
        error(f"results file {path} measured {scene!r}, not the full Stanford Dragon ({DRAGON}) the tables cite")


def _beyond_views(run: dict, path) -> None:
    views = {view.get("view"): view for view in run.get("views") or [] if isinstance(view, dict)}
    for name, wanted in BEYOND_VIEWS.items():
        if name not in views:
            error(f"results file {path} has no view {name!r} (the tables cite the views {', '.join(BEYOND_VIEWS)})")
        for key, value in wanted.items():
            if views[name].get(key) != value:
                error(f"results file {path} measured the {name!r} view's {key} {views[name].get(key)!r}, not the "
                      f"{value!r} the tables cite")
        goal = {key: (views[name].get("goal") or {}).get(key) for key in GOAL_FIELDS}
        if goal != GOALS[name]:
            error(f"results file {path} measured the {name!r} view against the goal {goal}, not the {GOALS[name]} "
                  "the tables cite")


def _tune_scenes(run: dict, path) -> None:
    for size in EXPERIMENTS["tune"]["sizes"]:
        studied = (run.get("per_scene") or {}).get(size) or {}
        missing = [scene for scene in TUNE_SCENES if scene not in studied]
        if missing:
            error(f"results file {path} has no study of {', '.join(missing)} at {size} (the tables cite "
                  f"{', '.join(TUNE_SCENES)})")


# How each group's run is checked to have measured the scenes the tables describe.
SCENE_CHECKS = {"seed": _full_dragon, "perf_quick": _full_dragon, "temporal": _full_dragon, "rays": _full_dragon,
                "beyond": _beyond_views, "tune": _tune_scenes}


TABLES = {
    "headline": {
        "groups": ("seed", "perf_quick"),
        "header": ["the Stanford Dragon (871,414 triangles) on one {device}", "hbao-warp", "the seed, on a 2008 GPU"],
        "rows": [
            ["800×600, 8×8 AO pass, the seed's \"split\" estimator", "{seed.split_8x8_ms|ms2}",
             "{seed_reported.split_8x8_ms|ms}"],
            ["800×600, 16×16 \"split\" AO pass", "{seed.split_16x16_ms|ms2}", "{seed_reported.split_16x16_ms|ms}"],
            ["whole 800×600 frame: rasterise, 8×8 \"horizon\" AO, blur, composite (fast math, one CUDA graph)",
             "{perf_quick.frame_800x600_fast_ms|ms}", ""],
            ["whole 3840×2160 frame (fast math, deinterleaved)", "{perf_quick.frame_3840x2160_fast_deinterleaved_ms|ms}",
             ""],
            ["the ray tracer, for the same error as 8×8 \"horizon\" at 800×600",
             "{perf_quick.raytracer_speedup_equal_rmse|times} slower", ""],
        ],
    },
    "seed": {
        "groups": ("seed",),
        "header": ["", "seed (2008 GPU)", "hbao-warp"],
        "rows": [
            ["8×8 \"split\" AO pass, 1 normal ray", "{seed_reported.split_8x8_ms|ms}", "{seed.split_8x8_ms|ms2}"],
            ["16×16 \"split\" AO pass, 1 normal ray", "{seed_reported.split_16x16_ms|ms}", "{seed.split_16x16_ms|ms2}"],
            ["8×8 \"horizon\" AO pass", "", "{seed.horizon_8x8_ms|ms2}"],
            ["split / horizon time", "{seed_reported.split_over_horizon|g}× (claimed)",
             "{seed.split_over_horizon_8x8|ratio} (8×8), {seed.split_over_horizon_16x16|ratio} (16×16)"],
            ["whole frame (raster, 8×8 horizon, blur, composite) in a CUDA graph", "", "{seed.frame_graph_ms|ms2}"],
            ["rasterising 871k triangles", "",
             "{seed.raster_ms|ms2} launched from Python, {seed.raster_graph_ms|ms2} in a graph"],
        ],
    },
    "variants": {
        "groups": ("perf_quick",),
        "header": ["\"horizon\" AO pass", "exact kernel", "fast_math", "fast_math + deinterleaved"],
        "rows": [
            [label] + [f"{{perf_quick.{prefix}_{variant}_ms|ms}}" for variant in ("exact", "fast", "fast_deinterleaved")]
            for label, prefix in (("800×600, 8×8", "ao_800x600_8x8"), ("800×600, 16×16", "ao_800x600_16x16"),
                                  ("3840×2160, 8×8", "ao_3840x2160_8x8"), ("3840×2160, 16×16", "ao_3840x2160_16x16"),
                                  ("whole 800×600 frame (raster, 8×8, blur + composite)", "frame_800x600"),
                                  ("whole 3840×2160 frame", "frame_3840x2160"))
        ],
    },
    "targets": {
        "groups": ("perf_quick", "temporal"),
        "header": ["target", "measured", "met"],
        "rows": [
            ["Dragon at 800×600, whole frame ≤ 0.15 ms",
             "{perf_quick.frame_800x600_fast_ms|ms} (fast math, blur fused with the composite, one CUDA graph)",
             met(lambda m: m["perf_quick"]["frame_800x600_fast_ms"] <= 0.15)],
            ["800×600 8×8 AO pass ≤ 0.05 ms", "{perf_quick.ao_800x600_8x8_fast_ms|ms}",
             met(lambda m: m["perf_quick"]["ao_800x600_8x8_fast_ms"] <= 0.05)],
            ["3840×2160 8×8 ≤ 0.40 ms, 16×16 ≤ 1.2 ms",
             "{perf_quick.ao_3840x2160_8x8_fast_deinterleaved_ms|ms}, "
             "{perf_quick.ao_3840x2160_16x16_fast_deinterleaved_ms|ms} (deinterleaved, fast math)",
             met(lambda m: m["perf_quick"]["ao_3840x2160_8x8_fast_deinterleaved_ms"] <= 0.40
                 and m["perf_quick"]["ao_3840x2160_16x16_fast_deinterleaved_ms"] <= 1.2)],
            ["every 4K AO kernel within 2× of its gather floor",
             "{perf_quick.floor_kernels_within_2x|g} of {perf_quick.floor_kernels|g}; the furthest, "
             "{perf_quick.floor_worst_kernel}, at {perf_quick.floor_worst_ratio|ratio}",
             met(lambda m: m["perf_quick"]["floor_kernels_within_2x"] == m["perf_quick"]["floor_kernels"])],
            ["half resolution at 4K ≥ 3× faster, RMSE up ≤ 0.01",
             "{perf_quick.half_speedup_3840x2160_8x8_fast|ratio} ({perf_quick.half_3840x2160_8x8_fast_ms|ms} against "
             "{perf_quick.half_full_3840x2160_8x8_fast_ms|ms}), RMSE {perf_quick.half_rmse_change|signed}",
             met(lambda m: m["perf_quick"]["half_speedup_3840x2160_8x8_fast"] >= 3.0
                 and m["perf_quick"]["half_rmse_change"] <= 0.01)],
            ["deinterleaved ≥ 1.5× faster at 4K, twice the radius",
             "fast math {perf_quick.deinterleaved_speedup_8x8_fast|ratio} (8×8), "
             "{perf_quick.deinterleaved_speedup_16x16_fast|ratio} (16×16); IEEE "
             "{perf_quick.deinterleaved_speedup_8x8_exact|ratio}, {perf_quick.deinterleaved_speedup_16x16_exact|ratio}",
             met(lambda m: min(m["perf_quick"][f"deinterleaved_speedup_{c}"]
                               for c in ("8x8_fast", "16x16_fast", "8x8_exact", "16x16_exact")) >= 1.5)],
            ["temporal 4×4 over 8 moving frames ≤ one 16×16 frame",
             "RMSE {temporal.rmse_temporal_4x4|rmse} against {temporal.rmse_single_16x16|rmse} "
             "(`benchmarks/temporal.py`)",
             met(lambda m: m["temporal"]["rmse_temporal_4x4"] <= m["temporal"]["rmse_single_16x16"])],
            ["Warp ≥ 10× the same estimator in PyTorch", "{perf_quick.torch_speedup_1920x1080_8x8|times} (1920×1080, 8×8)",
             met(lambda m: m["perf_quick"]["torch_speedup_1920x1080_8x8"] >= 10)],
            ["HBAO against the ray tracer at equal RMSE",
             "{perf_quick.raytracer_speedup_equal_rmse|times} faster (800×600, {perf_quick.raytracer_rays_equal_rmse|g3} "
             "rays a pixel for the same error)", ""],
        ],
    },
}

# ---------------------------------------------------------------------------------------------
# Tables whose rows depend on the run: functions of the measurements, their cells fields of them
# ---------------------------------------------------------------------------------------------
def _ladder_rows(m):
    return [[label] + [f"{{beyond.{view}_ladder_{metric}_{part}|{fmt}}}" for view in BEYOND_VIEWS
                       for metric, fmt in (("rmse", "rmse"), ("bias", "bias"))]
            for part, label in LADDER_PARTS.items()]


def _knowledge(group, view, i) -> str:
    """What a front row reads beyond one depth layer without margin."""
    g = group[f"{view}_row{i}_guard_band"], group[f"{view}_row{i}_layers"], group[f"{view}_row{i}_fallback_rays"]
    # HBAOParams reads an integer guard band as pixels and a float as a fraction of the larger side
    band = f"{{beyond.{view}_row{i}_guard_band|" + ("g} px" if isinstance(g[0], int) else "percent} of the larger side")
    parts = ([f"guard band {band}"] if g[0] else []) + \
            ([f"{{beyond.{view}_row{i}_layers|g}} layers"] if g[1] > 1 else []) + \
            ([f"{{beyond.{view}_row{i}_fallback_rays|g}} fallback rays"] if g[2] else [])
    return ", ".join(parts) or "one layer"


def _front_rows(m):
    rows = []
    for view in BEYOND_VIEWS:
        group = m["beyond"]
        for i in range(group[f"{view}_rows"]):
            on_front, new = group[f"{view}_row{i}_pareto"], not group[f"{view}_row{i}_one_layer"]
            if not (on_front or new):
                continue
            f = f"beyond.{view}_row{i}"
            rows.append([VIEW_LABELS[view], f"`{{{f}_config}}`", _knowledge(group, view, i), f"{{{f}_ms_ao|ms}}",
                         f"{{{f}_ms_blur|ms}}", f"{{{f}_rmse|rmse}}", f"{{{f}_bias|bias}}", "yes" if on_front else ""])
    return rows


def _meets(group, view, i) -> bool:
    goal = GOALS[view]
    return group[f"{view}_row{i}_rmse"] <= goal["rmse"] and (
        goal["bias"] is None or abs(group[f"{view}_row{i}_bias"]) <= goal["bias"])


def _row_summary(view, i) -> str:
    f = f"beyond.{view}_row{i}"
    return (f"`{{{f}_config}}`: {{{f}_ms_total|ms}} (AO {{{f}_ms_ao|ms}}, blur {{{f}_ms_blur|ms}}), "
            f"RMSE {{{f}_rmse|rmse}}, bias {{{f}_bias|bias}}")


def _goal_rows(m):
    """Per view: the goal, the most accurate row within its time, the most accurate row at any time,
    the fastest row that meets the goal's error, and whether a row meets it within the time: each
    picked here from the measured rows."""
    rows = []
    group = m["beyond"]
    for view, goal in GOALS.items():
        measured = range(group[f"{view}_rows"])
        within = [i for i in measured if group[f"{view}_row{i}_ms_total"] <= goal["ms"]]
        meeting = [i for i in measured if _meets(group, view, i)]
        best_within = min(within, key=lambda i: group[f"{view}_row{i}_rmse"], default=None)
        most_accurate = min(measured, key=lambda i: group[f"{view}_row{i}_rmse"], default=None)
        fastest = min(meeting, key=lambda i: group[f"{view}_row{i}_ms_total"], default=None)
        text = f"RMSE ≤ {goal['rmse']:g}" + (f", \\|bias\\| ≤ {goal['bias']:g}" if goal["bias"] is not None else "") + \
            f" within {goal['ms']:g} ms of AO and blur"
        rows.append([VIEW_LABELS[view], text,
                     "none" if best_within is None else _row_summary(view, best_within),
                     "none" if most_accurate is None else _row_summary(view, most_accurate),
                     "none" if fastest is None else _row_summary(view, fastest),
                     "yes" if any(i in within for i in meeting) else "no"])
    return rows


def _rays_rows(m):
    group = m["rays"]
    options, orders = {}, []
    for i in range(group["refs"]):
        options.setdefault((group[f"ref{i}_bvh"], group[f"ref{i}_query"]), {})[group[f"ref{i}_order"]] = i
        if group[f"ref{i}_order"] not in orders:
            orders.append(group[f"ref{i}_order"])
    if orders != list(RAY_ORDERS):
        error(f"results file {group.path} traced in the orders {orders}, not the {list(RAY_ORDERS)} the table cites")
    rows = []
    for (bvh, query), by_order in options.items():
        first = next(iter(by_order.values()))
        rows.append([f"`{bvh}`", query] + [f"{{rays.ref{by_order[o]}_grays|g3}} ({{rays.ref{by_order[o]}_ms|ms}})"
                                           if o in by_order else "" for o in RAY_ORDERS]
                    + [f"{{rays.ref{first}_build_s|g3}} s"])
    return rows


RAY_ORDERS = {"rows": "rows of pixels", "tiles": "tiles of pixels"}


def _hybrid_rows(m):
    group = m["rays"]
    return [[f"`{{rays.hybrid{i}_bvh}}`", f"`{{rays.hybrid{i}_slices}}`", f"{{rays.hybrid{i}_fallback_rays|g}}",
             f"{{rays.hybrid{i}_pixels|percent}}", f"{{rays.hybrid{i}_slices_flagged|percent}}",
             f"{{rays.hybrid{i}_rays|mrays}}", f"{{rays.hybrid{i}_ms|ms}}", f"{{rays.hybrid{i}_screen_ms|ms}}",
             f"{{rays.hybrid{i}_grays|g3}}"] for i in range(group["hybrids"])]


def _hybrid_error_rows(m):
    return [[f"{{rays.acc{i}_image}}", f"{{rays.acc{i}_rmse_corrected|rmse}}", f"{{rays.acc{i}_rmse|rmse}}",
             f"{{rays.acc{i}_bias|signed}}"] for i in range(m["rays"]["accs"])]


def _tuned_rows(m):
    group = m["tune"]

    def value(i, key, fmt):
        return f"{{tune.row{i}_{key}|{fmt}}}" if f"row{i}_{key}" in group else "—"

    rows = []
    for i in range(group["rows"]):
        held = group.get(f"row{i}_generalises")
        rows.append([f"{{tune.row{i}_scene}}", f"{{tune.row{i}_goal}}", f"{{tune.row{i}_trials|g}}",
                     f"`{{tune.row{i}_chosen}}`" if f"row{i}_tuned_ms" in group else "none meets it",
                     value(i, "tuned_ms", "ms"), value(i, "tuned_err", "rmse"), f"{{tune.row{i}_default_ms|ms}}",
                     f"{{tune.row{i}_default_err|rmse}}", value(i, "held_tuned_ms", "ms"),
                     value(i, "held_tuned_err", "rmse"), value(i, "held_default_ms", "ms"),
                     value(i, "held_default_err", "rmse"), "—" if held is None else ("yes" if held else "no")])
    return rows


TABLES.update({
    "ladder": {
        "groups": ("beyond",),
        "header": ["part of the error of 8×8 \"horizon\"", "Dragon 800×600: RMSE", "bias", "room 1920×1080: RMSE",
                   "bias"],
        "rows": _ladder_rows,
    },
    "front": {
        "groups": ("beyond",),
        "header": ["view", "configuration", "reads beyond one layer", "AO", "blur", "RMSE", "bias", "on the Pareto front"],
        "rows": _front_rows,
    },
    "goals": {
        "groups": ("beyond",),
        "header": ["view", "goal", "most accurate within the time", "most accurate", "fastest that meets the error",
                   "met"],
        "rows": _goal_rows,
    },
    "rays": {
        "groups": ("rays",),
        "header": ["BVH", "query", "Grays/s, pixels in rows (time)", "Grays/s, pixels in tiles (time)", "BVH build"],
        "rows": _rays_rows,
    },
    "hybrid": {
        "groups": ("rays",),
        "header": ["BVH", "slices flagged", "fallback rays", "pixels flagged", "slices flagged", "rays traced",
                   "time", "of which screen space", "Grays/s"],
        "rows": _hybrid_rows,
    },
    "hybrid_error": {
        "groups": ("rays",),
        "header": ["image", "RMSE (the reference's noise taken out)", "RMSE", "bias"],
        "rows": _hybrid_error_rows,
    },
    "tuned": {
        "groups": ("tune",),
        "header": ["scene", "goal", "trials", "chosen", "tuned: AO + blur", "tuned RMSE", "default: AO + blur",
                   "default RMSE",
                   "held out: tuned ms", "tuned RMSE", "default ms", "default RMSE", "generalises"],
        "rows": _tuned_rows,
    },
})

# The files that hold tables.
DOCUMENTS = ("README.md", "docs/performance.md", "docs/beyond_one_layer.md", "docs/tuning.md")
PROVENANCE = ("device", "driver", "warp", "commit")


def _read_json(path: Path) -> dict:
    try:
        data = json.loads(path.read_text(encoding="utf-8"))
    except FileNotFoundError:
        error(f"results file {path} does not exist")
    except (OSError, UnicodeDecodeError) as exc:
        error(f"results file {path} cannot be read: {exc}")
    except json.JSONDecodeError as exc:
        error(f"results file {path} is not valid JSON: {exc}")
    if not isinstance(data, dict):
        error(f"results file {path} holds {type(data).__name__}, not an object")
    return data


def load_results(name: str, results_dir: Path = RESULTS) -> dict:
    """A transcribed results file: ``source``, ``device``, ``driver``, ``warp``, ``commit`` (the
    last three None: not recorded) and ``measurements`` named as the tables name them."""
    path = Path(results_dir) / name
    results = _read_json(path)
    for key in ("source", *PROVENANCE, "measurements"):
        if key not in results:
            error(f"results file {path} has no {key!r} (a results file holds source, device, driver, warp, commit "
                  "and measurements)")
    return results


def load_run(group: str, path: Path) -> dict:
    """The run file ``path`` of ``group``: its provenance (``source``: the command; ``device``,
    ``driver``, ``warp``, ``commit``) and its measurements through the group's adapter. One line
    and exit 1 where a field is missing, the run stopped before its end, or it measured another
    experiment than the tables describe."""
    run = _read_json(path)
    head = {"file": path.name, "source": run.get("command") or run.get("source"),
            # benchmarks.perf names the device in a line of its own; its provenance, by name
            "device": run.get("device_name") or str(run.get("device") or "").split(" (")[0] or None,
            **{key: run.get(key) for key in ("driver", "warp", "commit")}}
    for key in ("source", *PROVENANCE):
        if not head[key]:
            error(f"results file {path} has no {key!r} (a run of record names its command, device, driver, warp and "
                  "commit)")
    if run.get("complete") is False:
        error(f"results file {path} is of a run that stopped before its end (\"complete\": false)")
    SCENE_CHECKS[group](run, path)
    for key, wanted in EXPERIMENTS[group].items():
        if run.get(key) != wanted:
            error(f"results file {path} measured {key} {run.get(key)!r}, not the {wanted!r} the tables cite")
    try:
        measurements = ADAPTERS[group](run)
    except (KeyError, TypeError, ValueError, ZeroDivisionError) as exc:
        error(f"results file {path} is not a run of {GROUP_SCRIPTS[group]} as this script reads it "
              f"({type(exc).__name__}: {exc})")
    return {**head, "measurements": _Group(measurements, path)}


GROUP_SCRIPTS = {"seed": "benchmarks.seed_dragon", "perf_quick": "benchmarks.perf", "temporal": "benchmarks.temporal",
                 "beyond": "benchmarks.beyond_one_layer", "rays": "benchmarks.rays", "tune": "benchmarks.tune_defaults"}


def group_source(group: str, results_dir: Path) -> dict:
    """The group's measurements and provenance from the first of its :data:`RECORD` files present."""
    for name in RECORD[group]:
        path = Path(results_dir) / name
        if not path.exists():
            continue
        if name == TRANSCRIBED:
            results = load_results(name, results_dir)
            if group not in results["measurements"]:
                error(f"results file {path} has no {group!r} measurements")
            return {"file": name, "transcribed": True, "source": results["source"],
                    **{key: results[key] for key in PROVENANCE},
                    "measurements": _Group(results["measurements"][group], path)}
        return {**load_run(group, path), "transcribed": False}
    error(f"no results file for the {group!r} measurements in {results_dir}: expected one of "
          f"{', '.join(RECORD[group])} (the JSON of `python -m {GROUP_SCRIPTS[group]} --json FILE`)")


def _command(text: str) -> str:
    """A run's command with the folders of its absolute paths left out: they name the machine it ran
    on, not the repository (``--figure /somewhere/out/dragon.png`` reads ``--figure dragon.png``)."""
    return re.sub(r"(?<![\w.])/(?:[^\s/]+/)*(?=[^\s/]+)", "", str(text))


def _note(sources: dict) -> str:
    """The line under a table: where each group's numbers came from."""
    by_file = {}
    for group, src in sources.items():
        by_file.setdefault(src["file"], (src, []))[1].append(group)
    parts = []
    for name, (src, groups) in by_file.items():
        where = f"`benchmarks/results/{name}`"
        if src["transcribed"]:
            text = (f"transcribed into {where} from an earlier report of runs on the {src['device']} (its driver, Warp "
                    "version and commit were not recorded)")
        else:
            text = (f"from {where} (`{_command(src['source'])}` on the {src['device']}, driver {src['driver']}, Warp "
                    f"{src['warp']}, commit {str(src['commit'])[:10]})")
        if len(by_file) > 1:
            label = " and ".join(GROUP_LABELS[g] for g in groups)
            text = f"{label[0].upper()}{label[1:]}: {text}"
        else:
            text = text[0].upper() + text[1:]
        parts.append(text + ".")
    return " ".join(parts) + " `python -m benchmarks.tables` regenerates this table."


def render(name: str, results_dir: Path = RESULTS) -> str:
    """The Markdown of table ``name``, its source line included, without the markers."""
    spec = TABLES[name]
    sources = {group: group_source(group, results_dir) for group in spec["groups"]}
    devices = sorted({src["device"] for src in sources.values()})
    if len(devices) > 1:
        error(f"table {name!r} would mix devices: " + "; ".join(f"{src['file']} ran on the {src['device']}"
                                                               for src in sources.values())
              + " (run its benchmarks on one device)")
    results = {"device": devices[0], "seed_reported": SEED_REPORTED,
               "measurements": {group: src["measurements"] for group, src in sources.items()}}

    def text(c):
        return c(results) if callable(c) else cell(c, results)

    header = [text(c) for c in spec["header"]]
    rows = spec["rows"](results["measurements"]) if callable(spec["rows"]) else spec["rows"]
    lines = ["| " + " | ".join(header) + " |", "|" + " --- |" * len(header)]
    lines += ["| " + " | ".join(text(c) for c in row) + " |" for row in rows]
    return "\n".join(lines) + "\n\n*" + _note(sources) + "*\n"


def _markers(name: str) -> re.Pattern:
    return re.compile(rf"(<!-- table:{name} -->\n)(.*?)(<!-- /table:{name} -->)", re.S)


def update(text: str, results_dir: Path = RESULTS) -> tuple[str, list[str]]:
    """``text`` with every table between markers regenerated, and the names of those that changed."""
    changed = []
    for name in re.findall(r"<!-- table:(\w+) -->", text):
        if name not in TABLES:
            error(f"unknown table {name!r}; known: {', '.join(TABLES)}")
        new = render(name, results_dir)
        pattern = _markers(name)
        match = pattern.search(text)
        if match is None:
            error(f"table {name!r} has no closing <!-- /table:{name} -->")
        if match.group(2) != new:
            changed.append(name)
            text = text[: match.start(2)] + new + text[match.end(2):]
    return text, changed


def _write_atomically(path: Path, text: str) -> None:
    fd, tmp = tempfile.mkstemp(dir=path.parent, prefix=f".{path.name}.", suffix=".tmp")
    try:
        with os.fdopen(fd, "w", encoding="utf-8") as f:
            f.write(text)
        os.replace(tmp, path)
    except BaseException:
        os.unlink(tmp)
        raise


class _Parser(argparse.ArgumentParser):
    def error(self, message):  # one line, not the usage block
        self.exit(2, f"tables.py: error: {message} (see --help)\n")


def main(argv=None) -> int:
    p = _Parser(prog="tables.py", description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--check", action="store_true", help="change nothing; exit 1 if a table is out of date")
    p.add_argument("--root", type=Path, default=ROOT, help="the repository whose documents to update (default: this one)")
    p.add_argument("--results", type=Path, default=None, help="the results folder (default: ROOT/benchmarks/results)")
    args = p.parse_args(argv)
    results_dir = args.results or args.root / "benchmarks" / "results"
    stale = []
    for document in DOCUMENTS:
        path = args.root / document
        text = path.read_text(encoding="utf-8")
        new, changed = update(text, results_dir)
        stale += [f"{document}: {name}" for name in changed]
        if changed and not args.check:
            _write_atomically(path, new)
    if args.check and stale:
        print("out of date (run python -m benchmarks.tables): " + "; ".join(stale), file=sys.stderr)
        return 1
    print(("regenerated: " + "; ".join(stale)) if stale else "every table matches its results")
    return 0


if __name__ == "__main__":
    sys.exit(main())
