"""The benchmarks end to end on the CPU (tiny images), so that a broken script is found here and
not in a GPU run. ``benchmarks/perf.py --cpu-smoke`` runs every path of the GPU suite (graph
capture, the floors, half resolution, deinterleaving, the reference at equal error) and its
results are checked; the other scripts must run and name the device they measured. No timing is
asserted. (``torch_hbao.py`` needs PyTorch, ``ncu_lean.py`` and ``sass_loops.py`` NVIDIA's tools:
not run here; ``cpu_cuda_agreement.py`` compares the CPU with itself.)
"""

import json
import math
import re
import subprocess
import sys
import time
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]


@pytest.fixture(scope="module")
def perf_smoke(tmp_path_factory, data_dir):
    out = tmp_path_factory.mktemp("perf") / "perf.json"
    run = subprocess.run([sys.executable, str(ROOT / "benchmarks" / "perf.py"), str(data_dir), "--cpu-smoke",
                          "--json", str(out)], capture_output=True, text=True, timeout=900)
    assert run.returncode == 0, run.stdout[-2000:] + run.stderr[-4000:]
    return json.loads(out.read_text()), run.stdout


def test_perf_names_the_device_before_its_tables(perf_smoke):
    result, stdout = perf_smoke
    assert result["device"].startswith("CPU")
    assert f"device: {result['device']}" in stdout
    assert stdout.rstrip().splitlines()[-1].startswith("HBAO vs ray-traced reference")  # the targets table prints last
    assert result["graph_capture_failures"] == 0


def test_perf_rows_time_every_variant_against_its_floor(perf_smoke):
    result, _ = perf_smoke
    rows = [row for res in result["resolutions"].values() for row in res["rows"]]
    variants = {row["variant"] for row in rows}
    assert {"generic", "fast", "deinterleaved fast"} <= variants
    for row in rows:
        for key in ("ao_ms", "floor_ms"):
            assert math.isfinite(row[key]) and row[key] > 0.0, (row["case"], key, row[key])
        assert 0.0 < row["mean_A"] <= 1.0, row["case"]


def test_perf_fast_kernel_times_the_same_image(perf_smoke):
    # The lean kernel is the generic estimator with fast math: float rounding apart, the same image.
    result, _ = perf_smoke
    fast = [row for res in result["resolutions"].values() for row in res["rows"] if row["variant"] == "fast"]
    assert fast
    for row in fast:
        assert row["max_diff_vs_generic"] < 1e-4, (row["case"], row["max_diff_vs_generic"])


def test_perf_deinterleaved_and_half_images_agree(perf_smoke):
    result, _ = perf_smoke
    generic = {}
    for res in result["resolutions"].values():
        for row in res["rows"]:
            if row["variant"] == "generic":
                generic[(row["res"], row["config"])] = row["mean_A"]
    for res in result["resolutions"].values():
        for row in res["rows"]:
            if row["variant"] == "deinterleaved fast":
                # Other noise (one draw per layer), the same estimator: the same mean visibility.
                # (A kernel that missed its occluders would be off by about 0.2.)
                assert abs(row["mean_A"] - generic[(row["res"], row["config"])]) < 0.05, row["case"]
    for row in result["deinterleaved"]["rows"]:
        if "mean_A_diff" in row:
            assert abs(row["mean_A_diff"]) < 0.02, row
    half = [row for row in result["half"]["rows"] if row["resolution"] == "half"]
    assert half
    for row in half:
        assert row["rmse_vs_full"] < 0.1, row  # an upsample that broke would be off by far more
        assert 0.0 <= row["rmse_vs_converged"] < 0.25, row


def test_perf_summary_reports_every_target(perf_smoke):
    result, _ = perf_smoke
    summary = result["summary"]
    assert len(summary) >= 10
    assert {row["met"] for row in summary} <= {"yes", "NO", "n/a"}
    reference = result["vs_reference"]
    # The timed tracer is the library's reference: the same image.
    assert reference["tracer_vs_reference_ao_max_diff"] < 1e-5
    for row in reference["rows"]:
        assert 0.0 < row["rmse"] < 0.3 and row["rays_n"] >= 1, row


# Each script in its smallest setting: (script, arguments after the data folder, or None for a
# script that takes none), and what its output must say: the device timed, named as
# common.describe_device names it; for stability.py, every extreme as it expects.
DEVICE_NAMED = r"CPU .*\(Warp CPU backend, one thread\)"
SMALL_RUNS = [
    ("cost_model.py", ["--size", "96x54"], DEVICE_NAMED),
    ("temporal.py", ["--size", "64x48", "--frames", "3", "--rays", "16"], DEVICE_NAMED),
    ("seed_dragon.py", ["--width", "64", "--height", "48"], DEVICE_NAMED),
    ("raster_dragon.py", ["--width", "64", "--height", "48"], DEVICE_NAMED),
    ("raster_large_triangles.py", ["--width", "128", "--height", "72"], DEVICE_NAMED),
    ("estimators.py", ["--scenes", "room", "--width", "48", "--height", "32", "--directions", "4", "--steps", "4",
                       "--reference-samples", "32"], DEVICE_NAMED),
    ("kernel_profile.py", ["--small"], DEVICE_NAMED),
    ("stability.py", None, r"on cpu: (\d+) of \1 cases ok"),  # and exits 1 if one fails
]


@pytest.mark.parametrize("script, extra, expected", SMALL_RUNS, ids=[run[0] for run in SMALL_RUNS])
def test_benchmark_runs_and_names_its_device(script, extra, expected, data_dir):
    command = [sys.executable, str(ROOT / "benchmarks" / script)]
    command += [] if extra is None else [str(data_dir), *extra]
    run = subprocess.run(command, capture_output=True, text=True, timeout=900, cwd=ROOT)
    assert run.returncode == 0, run.stdout[-3000:] + run.stderr[-3000:]
    assert re.search(expected, run.stdout), run.stdout[-2000:]


def test_before_after_against_the_current_kernels(tmp_path, data_dir):
    # The current modules as their own baseline: every kernel pair it compares gives the same
    # image (the downsample pairs kernel against the per-texel one, register caps, fast blur,
    # the layered kernel in blocks of another size).
    out = tmp_path / "before_after.json"
    run = subprocess.run([sys.executable, str(ROOT / "benchmarks" / "before_after.py"), str(data_dir), "--small",
                          "--before", "current", "--caps", "48", "--blocks", "128,64", "--sizes", "64x48", "--json", str(out)],
                         capture_output=True, text=True, timeout=900, cwd=ROOT)
    assert run.returncode == 0, run.stdout[-3000:] + run.stderr[-3000:]
    assert re.search(DEVICE_NAMED, run.stdout)
    saved = json.loads(out.read_text())
    assert saved["complete"] is True and saved["best"]
    rows = saved["rows"]
    compared = [row for row in rows if "max_diff" in row and "alt" not in row["kernel"]]
    assert len(compared) >= 10
    assert any("block 64" in row["kernel"] for row in compared)
    for row in compared:
        assert row["max_diff"] == 0.0, row


def test_before_after_stopped_midway_keeps_its_finished_rows(tmp_path, data_dir):
    # A run stopped at a time limit (as a GPU call is) keeps the rows it finished: its JSON,
    # saved whole with each row, is stopped after the first one and still reads.
    out = tmp_path / "before_after.json"
    command = [sys.executable, str(ROOT / "benchmarks" / "before_after.py"), str(data_dir), "--small", "--lean-only",
               "--before", "current", "--caps", "48", "--sizes", "64x48", "--repeats", "2", "--json", str(out)]
    log = tmp_path / "log.txt"  # a file, not a pipe: a pipe nobody reads can fill and stall the run
    with open(log, "w") as sink:
        proc = subprocess.Popen(command, stdout=sink, stderr=subprocess.STDOUT, cwd=ROOT)
        deadline = time.monotonic() + 600
        try:
            while not out.exists() and proc.poll() is None and time.monotonic() < deadline:
                time.sleep(0.05)
        finally:
            proc.kill()
            proc.wait()
    assert out.exists(), log.read_text()[-3000:]
    saved = json.loads(out.read_text())
    # Stopped before its end (a script that saved only at its end would have finished, or saved
    # a complete file, by then).
    assert proc.returncode != 0
    assert saved["complete"] is False and "best" not in saved
    assert len(saved["rows"]) >= 1
    for row in saved["rows"]:
        assert row["ms"] > 0.0 and row["case"].startswith("64x48 "), row


def test_cpu_cuda_agreement_of_the_cpu_with_itself(tmp_path, data_dir):
    # Its CUDA side fed the CPU's saved inputs on the CPU: every kernel's output the same bits,
    # so what a GPU run reports is the kernels' own difference.
    saved, table = tmp_path / "cpu.npz", tmp_path / "rows.json"
    script = str(ROOT / "benchmarks" / "cpu_cuda_agreement.py")
    for extra in (["--save", str(saved)], ["--compare", str(saved), "--device", "cpu", "--json", str(table)]):
        run = subprocess.run([sys.executable, script, str(data_dir), *extra], capture_output=True, text=True,
                             timeout=900, cwd=ROOT)
        assert run.returncode == 0, run.stdout[-3000:] + run.stderr[-3000:]
    rows = json.loads(table.read_text())["rows"]
    assert len(rows) >= 30
    for row in rows:
        assert row["max_abs"] == 0.0 and row["ok"], row


def test_seed_sweep_on_a_small_grid(tmp_path, data_dir):
    # The seed's sweep script on its own scene, a 2 x 2 x 2 x 2 grid at 48 x 36.
    config = tmp_path / "tiny.toml"
    config.write_text(f"""[sweep]
scenes = ["{(ROOT / 'data' / 'dragon.toml').as_posix()}"]
directions = [2, 8]
steps = [2, 8]
formulation = ["horizon", "split"]
blur = [true, false]
resolution = [[48, 36]]
normal_rays = 1
radius_fraction = 0.25
repeats = 2
reference_samples = 32
decompose = true
converged_directions = 8
converged_steps = 8
""")
    run = subprocess.run([sys.executable, str(ROOT / "benchmarks" / "seed_sweep.py"), str(data_dir), "--config",
                          str(config), "--out", str(tmp_path)], capture_output=True, text=True, timeout=900, cwd=ROOT)
    assert run.returncode == 0, run.stdout[-3000:] + run.stderr[-3000:]
    assert re.search(DEVICE_NAMED, run.stdout)
    assert "16 configurations, 0 failed" in run.stdout
    csv_rows = (tmp_path / "sweep_seed_dragon.csv").read_text().strip().splitlines()
    assert len(csv_rows) == 1 + 16  # the header and every configuration
    for png in ("sweep_seed_dragon_pareto.png", "sweep_seed_dragon_convergence.png"):
        assert (tmp_path / png).stat().st_size > 0
    assert "8x8, blur off" in run.stdout  # the seed's case, both formulations timed
