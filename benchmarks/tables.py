"""Regenerate the tables of README.md and docs/*.md from the results of record in benchmarks/results/.

    python benchmarks/tables.py            # rewrite every table that is out of date, in place
    python benchmarks/tables.py --check    # change nothing; exit 1 naming each table that differs

A table lives in a Markdown file between ``<!-- table:NAME -->`` and ``<!-- /table:NAME -->``;
:data:`TABLES` says which results file each NAME is made from, its header and its rows. A cell
is text with fields ``{RUN.KEY|FORMAT}`` taken from the results file's ``measurements[RUN][KEY]``
(or ``{seed_reported.KEY}``, the seed's own numbers, and ``{device}``), or a function of those
measurements (whether a target is met is computed, never written by hand). Below each table a
line names the file it came from and, for numbers transcribed from an earlier report rather than
written by a run (``"source": "transcribed"``), says so.

A results file is JSON: ``source`` ("transcribed", or the script that wrote it), ``device``,
``driver``, ``warp`` (its version), ``commit`` (the toolkit's commit it ran at), ``runs`` (each
run's script and timing), ``measurements`` ({run: {key: number}}) and ``seed_reported``.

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

FORMATS = {
    # Milliseconds: three significant digits, at least three decimals below 1 ms (0.030, 0.691, 2.67).
    "ms": lambda v: (f"{v:.3g}" if abs(v) >= 1 else f"{v:.3f}") + " ms",
    "ms2": lambda v: f"{v:.2f} ms",  # the seed's runs were reported to 0.01 ms
    "ratio": lambda v: f"{v:.2f}×",
    "times": lambda v: f"{v:,.0f}×",
    "signed": lambda v: f"{v:+.5f}".replace("-", "−"),
    "g": lambda v: f"{v:g}",
    "rmse": lambda v: f"{v:.3f}",
}
_FIELD = re.compile(r"\{(\w+)(?:\.(\w+))?(?:\|(\w+))?\}")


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


TABLES = {
    "headline": {
        "results": TRANSCRIBED,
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
        "results": TRANSCRIBED,
        "header": ["", "seed (2008 GPU)", "hbao-warp"],
        "rows": [
            ["8×8 \"split\" AO pass, 1 normal ray", "{seed_reported.split_8x8_ms|ms}", "{seed.split_8x8_ms|ms2}"],
            ["16×16 \"split\" AO pass, 1 normal ray", "{seed_reported.split_16x16_ms|ms}", "{seed.split_16x16_ms|ms2}"],
            ["8×8 \"horizon\" AO pass", "", "{seed.horizon_8x8_ms|ms2}"],
            ["split / horizon time", "{seed_reported.split_over_horizon|g}× (claimed)",
             "{seed.split_over_horizon_8x8|g}× (8×8), {seed.split_over_horizon_16x16|g}× (16×16)"],
            ["whole frame (raster, 8×8 horizon, blur, composite) in a CUDA graph", "", "{seed.frame_graph_ms|ms2}"],
            ["rasterising 871k triangles", "",
             "{seed.raster_ms|ms2} launched from Python, {seed.raster_graph_ms|ms2} in a graph"],
        ],
    },
    "variants": {
        "results": "h100_variants_kernel_family.json",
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
        "results": TRANSCRIBED,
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
             lambda r: (f"{r['measurements']['perf_quick']['floor_kernels_within_2x']} of "
                        f"{r['measurements']['perf_quick']['floor_kernels']}; the deinterleaved 16×16 one at "
                        + FORMATS["ratio"](r["measurements"]["perf_quick"]["ao_3840x2160_16x16_fast_deinterleaved_ms"]
                                           / r["measurements"]["perf_quick"]["floor_3840x2160_16x16_deinterleaved_ms"])
                        + cell(" ({perf_quick.ao_3840x2160_16x16_fast_deinterleaved_ms|ms} against "
                               "{perf_quick.floor_3840x2160_16x16_deinterleaved_ms|ms})", r)),
             met(lambda m: m["perf_quick"]["floor_kernels_within_2x"] == m["perf_quick"]["floor_kernels"])],
            ["half resolution at 4K ≥ 3× faster, RMSE up ≤ 0.01",
             "{perf_quick.half_speedup_3840x2160_8x8_fast|ratio} ({perf_quick.half_3840x2160_8x8_fast_ms|ms} against "
             "{perf_quick.ao_3840x2160_8x8_fast_ms|ms}), RMSE {perf_quick.half_rmse_change|signed}",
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
             "{perf_quick.raytracer_speedup_equal_rmse|times} faster (800×600, {perf_quick.raytracer_rays_equal_rmse|g} "
             "rays a pixel for the same error)", ""],
        ],
    },
}

# The files that hold tables.
DOCUMENTS = ("README.md", "docs/performance.md")


def load_results(name: str, results_dir: Path = RESULTS) -> dict:
    path = Path(results_dir) / name
    try:
        results = json.loads(path.read_text(encoding="utf-8"))
    except FileNotFoundError:
        raise SystemExit(f"tables.py: error: results file {path} does not exist") from None
    except json.JSONDecodeError as exc:
        raise SystemExit(f"tables.py: error: results file {path} is not valid JSON: {exc}") from None
    for key in ("source", "device", "driver", "warp", "commit", "measurements"):
        if key not in results:
            raise SystemExit(f"tables.py: error: results file {path} has no {key!r} (a results file holds "
                             "source, device, driver, warp, commit and measurements)")
    return results


def render(name: str, results_dir: Path = RESULTS) -> str:
    """The Markdown of table ``name``, its source line included, without the markers."""
    spec = TABLES[name]
    results = load_results(spec["results"], results_dir)

    def text(c):
        return c(results) if callable(c) else cell(c, results)

    header = [text(c) for c in spec["header"]]
    lines = ["| " + " | ".join(header) + " |", "|" + " --- |" * len(header)]
    lines += ["| " + " | ".join(text(c) for c in row) + " |" for row in spec["rows"]]
    source = f"`benchmarks/results/{spec['results']}`"
    if results["source"] == "transcribed":
        note = (f"Transcribed into {source} from an earlier report of runs on the {results['device']} (its driver, "
                "Warp version and commit were not recorded); `python benchmarks/tables.py` regenerates this table.")
    else:
        note = (f"From {source}: `{results['source']}` on the {results['device']}, driver {results['driver']}, Warp "
                f"{results['warp']}, commit {str(results['commit'])[:10]}; `python benchmarks/tables.py` regenerates "
                "this table.")
    return "\n".join(lines) + "\n\n*" + note + "*\n"


def _markers(name: str) -> re.Pattern:
    return re.compile(rf"(<!-- table:{name} -->\n)(.*?)(<!-- /table:{name} -->)", re.S)


def update(text: str, results_dir: Path = RESULTS) -> tuple[str, list[str]]:
    """``text`` with every table between markers regenerated, and the names of those that changed."""
    changed = []
    for name in re.findall(r"<!-- table:(\w+) -->", text):
        if name not in TABLES:
            raise SystemExit(f"tables.py: error: unknown table {name!r}; known: {', '.join(TABLES)}")
        new = render(name, results_dir)
        pattern = _markers(name)
        match = pattern.search(text)
        if match is None:
            raise SystemExit(f"tables.py: error: table {name!r} has no closing <!-- /table:{name} -->")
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


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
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
        print("out of date (run python benchmarks/tables.py): " + "; ".join(stale), file=sys.stderr)
        return 1
    print(("regenerated: " + "; ".join(stale)) if stale else "every table matches its results")
    return 0


if __name__ == "__main__":
    sys.exit(main())
