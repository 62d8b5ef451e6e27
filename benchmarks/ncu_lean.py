"""Why the lean "horizon" kernels take the time they do: Nsight Compute counters, one run.

    python benchmarks/ncu_lean.py DATA_DIR [--out DIR] [--sizes 3840x2160x1,3840x2160x2] [--ncu ncu] [--passes]

Runs itself under ``ncu`` (which must be on PATH or given by ``--ncu``; it needs access to the
GPU's performance counters). The inner run rasterises the full Dragon at each size (width x height
x radius scale, the radius a quarter of the Dragon's width times the scale) and launches, once
each, for 8x8 and 16x16: the interleaved fast kernel, the layered fast and IEEE kernels (on the
deinterleaved layers), and the two gather floors. ncu replays each launch to read its counters
(caches flushed, clocks locked to base: its durations are not the benchmarks' times, its ratios
and stall reasons are what this is for). Then the report is read back and a table prints last,
one row a launch: duration, issue-slot use, achieved occupancy, registers, L1 and L2 hit rates,
DRAM throughput, cycles per issued instruction, active threads per executed instruction (of 32),
the use of the XU, FMA and ALU pipes, and the three largest stall reasons in cycles per issued
instruction. The raw CSV is kept in ``--out``.

``--passes`` profiles the full-resolution passes instead: the deinterleave and the half-resolution
downsample and upsample (fast math), which do little arithmetic per byte.
"""

from __future__ import annotations

import argparse
import csv
import io
import math
import os
import shutil
import subprocess
import sys
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))
sys.path.insert(1, str(Path(__file__).resolve().parents[1]))

KERNELS = r"regex:horizon_lean|gather_floor"
PASS_KERNELS = r"regex:deinterleave_|downsample|upsample"
SECTIONS = ("SpeedOfLight", "Occupancy", "LaunchStats", "SchedulerStats", "WarpStateStats", "MemoryWorkloadAnalysis",
            "ComputeWorkloadAnalysis")
COLUMNS = {  # table column: ncu metric
    "ms": "gpu__time_duration.sum",
    "issue%": "smsp__issue_active.avg.pct_of_peak_sustained_active",
    "occ%": "sm__warps_active.avg.pct_of_peak_sustained_active",
    "regs": "launch__registers_per_thread",
    "L1hit%": "l1tex__t_sector_hit_rate.pct",
    "L2hit%": "lts__t_sector_hit_rate.pct",
    "dram%": "gpu__dram_throughput.avg.pct_of_peak_sustained_elapsed",
    "cpi": "smsp__average_warp_latency_per_inst_issued.ratio",
    "thr/warp": "smsp__thread_inst_executed_per_inst_executed.ratio",  # active threads an instruction, of 32
    # Pipe use (ComputeWorkloadAnalysis), % of each pipe's peak: XU is the quarter-rate unit of
    # the reciprocals, square roots, sines and float-int conversions.
    "xu%": "sm__inst_executed_pipe_xu.avg.pct_of_peak_sustained_active",
    "fma%": "sm__inst_executed_pipe_fma.avg.pct_of_peak_sustained_active",
    "alu%": "sm__inst_executed_pipe_alu.avg.pct_of_peak_sustained_active",
    "dram rd MB": "dram__bytes_read.sum",
    "dram wr MB": "dram__bytes_write.sum",
}
# ncu's units of the scaled columns, to the table's (ms and MB).
TO_TABLE_UNITS = {"nsecond": 1e-6, "ns": 1e-6, "usecond": 1e-3, "us": 1e-3, "msecond": 1.0, "ms": 1.0, "second": 1e3,
                  "s": 1e3, "byte": 1e-6, "Kbyte": 1e-3, "Mbyte": 1.0, "Gbyte": 1e3, "KB": 1e-3, "MB": 1.0, "GB": 1e3}
SCALED = ("ms", "dram rd MB", "dram wr MB")
STALL_PREFIX = "smsp__average_warps_issue_stalled_"
STALL_SUFFIX = "_per_issue_active.ratio"


def rasterised(data_dir: Path, sizes):
    """Yields ``(dev, scene, width, height, scale, gbuffer)``: the full Dragon rasterised at each
    size, as both inner runs begin."""
    import warp as wp

    wp.config.enable_backward = False
    from common import pick_device
    from hbao_warp import Camera
    from hbao_warp.raster import Rasterizer
    from hbao_warp.scene import load_scene

    dev = pick_device(None)
    scene = load_scene(data_dir / "stanford/dragon_vrip.ply.gz")
    for width, height, scale in sizes:
        camera = Camera.frame(scene, width, height, direction=(0.35, 0.3, 1.0))
        yield dev, scene, width, height, scale, Rasterizer(scene, camera, device=dev).run()


def launch_all(data_dir: Path, sizes) -> None:
    """The inner run: every kernel once, its label printed before it (ncu keeps launch order)."""
    import warp as wp
    from hbao_warp import HBAOParams
    from hbao_warp.fast import AOPlan

    for dev, scene, width, height, scale, g in rasterised(data_dir, sizes):
        floor_out = wp.empty((height, width), dtype=float, device=dev)
        for d, s in ((8, 8), (16, 16)):
            base = HBAOParams(radius=0.25 * scene.width * scale, directions=d, steps=s)
            plans = {
                "interleaved fast": AOPlan(g, base.replace(fast_math=True), device=dev),
                "layered fast": AOPlan(g, base.replace(fast_math=True, deinterleaved=True), device=dev),
                "layered IEEE": AOPlan(g, base.replace(deinterleaved=True), device=dev),
            }
            launches = [(name, plan.run) for name, plan in plans.items()]
            launches += [("floor interleaved", lambda: plans["interleaved fast"].inner.floor(floor_out)),
                         ("floor layered", lambda: plans["layered fast"].inner.floor(floor_out))]
            for name, fn in launches:  # ncu times the kernel alone, not the compile of its first launch
                print(f"LAUNCH {width}x{height} R x{scale:g} {d}x{s} | {name}", flush=True)
                fn()
                wp.synchronize_device(dev)


def launch_passes(data_dir: Path, sizes) -> None:
    """The inner run of ``--passes``: each full-resolution pass once, its label printed before it."""
    import warp as wp
    from hbao_warp import HBAOParams
    from hbao_warp.fast import AOPlan

    for dev, scene, width, height, scale, g in rasterised(data_dir, sizes):
        base = HBAOParams(radius=0.25 * scene.width * scale, directions=8, steps=8, fast_math=True)
        layered = AOPlan(g, base.replace(deinterleaved=True), device=dev).inner
        half = AOPlan(g, base.replace(ao_resolution="half"), device=dev).inner
        # The half-resolution AO the upsample reads; ncu profiles these two launches too.
        print(f"LAUNCH {width}x{height} | (first run) downsample", flush=True)
        print(f"LAUNCH {width}x{height} | (first run) upsample", flush=True)
        half.run()
        wp.synchronize_device(dev)
        for name, fn in (("deinterleave", layered.deinterleave), ("downsample", half.downsample),
                         ("upsample", half.upsample)):
            print(f"LAUNCH {width}x{height} | {name}", flush=True)
            fn()
            wp.synchronize_device(dev)


def parse_raw(text: str) -> tuple[list[dict], dict]:
    """``ncu --page raw --csv``: a header row, a units row, then one row per launch."""
    rows = list(csv.reader(io.StringIO(text)))
    header_at = next(k for k, r in enumerate(rows) if "Kernel Name" in r)
    header = rows[header_at]
    units = dict(zip(header, rows[header_at + 1]))
    return [dict(zip(header, r)) for r in rows[header_at + 2:] if len(r) == len(header)], units


def number(value: str) -> float:
    try:
        return float(value.replace(",", ""))
    except (AttributeError, ValueError):
        return math.nan


def summarise(raw_rows: list[dict], units: dict, labels: list[str]) -> list[dict]:
    table = []
    for k, r in enumerate(raw_rows):
        row = {"launch": labels[k] if k < len(labels) else r.get("Kernel Name", "?")[:40]}
        for column, metric in COLUMNS.items():
            row[column] = number(r.get(metric, ""))
        for column in SCALED:
            row[column] *= TO_TABLE_UNITS.get(units.get(COLUMNS[column]), math.nan)
        stalls = {m[len(STALL_PREFIX):-len(STALL_SUFFIX)]: number(v) for m, v in r.items()
                  if m.startswith(STALL_PREFIX) and m.endswith(STALL_SUFFIX) and "not_issued" not in m}
        top = sorted(((v, name) for name, v in stalls.items() if not math.isnan(v)), reverse=True)[:3]
        row["top stalls (cycles per issue)"] = ", ".join(f"{name} {v:.2f}" for v, name in top)
        table.append(row)
    return table


def main():
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("data_dir", type=Path)
    p.add_argument("--out", type=Path, default=Path("ncu_lean"))
    p.add_argument("--sizes", default="3840x2160x1,3840x2160x2", help="width x height x radius scale, comma-separated")
    p.add_argument("--ncu", default="ncu")
    p.add_argument("--passes", action="store_true", help="the full-resolution passes, not the lean kernels")
    p.add_argument("--inner", action="store_true", help=argparse.SUPPRESS)
    args = p.parse_args()
    sizes = [(int(w), int(h), float(r)) for w, h, r in (item.split("x") for item in args.sizes.split(","))]
    if args.inner:
        (launch_passes if args.passes else launch_all)(args.data_dir, sizes)
        return
    ncu = shutil.which(args.ncu) or args.ncu
    args.out.mkdir(parents=True, exist_ok=True)
    report = args.out / "lean"
    cmd = [ncu, "--target-processes", "all", "-k", PASS_KERNELS if args.passes else KERNELS, "-f", "-o", str(report)]
    for section in SECTIONS:
        cmd += ["--section", section]
    cmd += ["--metrics", f"{COLUMNS['dram rd MB']},{COLUMNS['dram wr MB']}"]
    cmd += [sys.executable, str(Path(__file__).resolve()), str(args.data_dir), "--sizes", args.sizes, "--inner"]
    cmd += ["--passes"] if args.passes else []
    run = subprocess.run(cmd, capture_output=True, text=True, env=os.environ.copy())
    (args.out / "ncu_stdout.txt").write_text(run.stdout + "\n--- stderr ---\n" + run.stderr)
    if run.returncode != 0:
        print(run.stdout[-3000:], run.stderr[-3000:])
        sys.exit(f"ncu exited with {run.returncode}")
    labels = [line.split("LAUNCH ", 1)[1] for line in run.stdout.splitlines() if line.startswith("LAUNCH ")]
    raw = subprocess.run([ncu, "--import", str(report) + ".ncu-rep", "--page", "raw", "--csv"], capture_output=True,
                         text=True, check=True).stdout
    (args.out / "raw.csv").write_text(raw)
    table = summarise(*parse_raw(raw), labels)
    from common import print_table

    what = "full-resolution passes" if args.passes else "lean kernels"
    print_table(f"{what} under Nsight Compute (clocks locked to base, caches flushed: compare rows, not with the "
                "benchmarks' times)", table, ["launch", *COLUMNS, "top stalls (cycles per issue)"])


if __name__ == "__main__":
    main()
