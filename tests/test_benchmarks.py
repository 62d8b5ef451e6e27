"""The main benchmark, ``benchmarks/perf.py --cpu-smoke``, end to end on the CPU (tiny images).

It runs every path of the GPU suite (graph capture, the floors, half resolution, deinterleaving,
the reference at equal error), so that a broken script is found here and not in a GPU run. No
timing is asserted: only that what it measures is there and the images it times agree.
"""

import json
import math
import subprocess
import sys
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
