"""The benchmarks end to end on the CPU (tiny images, built-in scenes), so that a broken script is
found here and not in a GPU run. ``python -m benchmarks.perf --cpu-smoke`` runs every path of the
GPU suite (graph capture, the generated kernels and their floors, half resolution,
deinterleaving, the reference at equal error) and its results are checked, and
``benchmarks.compare_perf`` holds one such run against another; the other scripts must run, name
the device they measured, and write results that hold what they measure. No timing is asserted. (``torch_hbao`` needs PyTorch and ``sass_loops`` NVIDIA's tools, see
tests/test_sass.py: not run here; ``cpu_cuda_agreement`` compares the CPU with itself.) Every
script runs as a module from the repository root, as the GPU suite runs it.
"""

import json
import math
import os
import re
import subprocess
import sys
from pathlib import Path

import pytest
import warp

from benchmarks import tables

ROOT = Path(__file__).resolve().parents[1]
# The device line of every script, as benchmarks.common.describe_device names the CPU.
DEVICE_NAMED = r"CPU .*\(Warp CPU backend, one thread\)"


def run_module(name: str, *args, timeout: int = 900, env: dict | None = None) -> subprocess.CompletedProcess:
    """``python -m benchmarks.<name> args...`` from the repository root (``env``: variables added)."""
    return subprocess.run([sys.executable, "-m", f"benchmarks.{name}", *map(str, args)], capture_output=True,
                          text=True, timeout=timeout, cwd=ROOT, env=None if env is None else {**os.environ, **env})


def assert_of_record(saved: dict, command: str, commit: str, commit_from: str) -> None:
    """A results file of record names the device, its driver (none on the CPU), Warp, the commit given
    and where it came from, and the command as it can be typed again from the root."""
    assert saved["device"].startswith("CPU") and saved["driver"] is None, saved["device"]
    assert re.search(DEVICE_NAMED, saved["device_detail"])
    assert saved["warp"] == warp.__version__ and saved["python"]
    assert (saved["commit"], saved["commit_from"]) == (commit, commit_from)
    assert saved["source"] == saved["command"] == command
    assert saved["complete"] is True


def messages(stderr: str) -> list[str]:
    """The lines of ``stderr`` a script wrote (Warp's own warning of a machine without CUDA left out)."""
    return [line for line in stderr.strip().splitlines() if line and not line.startswith("Warp CUDA warning")]


def succeeded(run: subprocess.CompletedProcess) -> subprocess.CompletedProcess:
    assert run.returncode == 0, run.stdout[-3000:] + run.stderr[-3000:]
    assert re.search(DEVICE_NAMED, run.stdout), run.stdout[-2000:]
    return run


@pytest.fixture(scope="module")
def perf_smoke(tmp_path_factory):
    out = tmp_path_factory.mktemp("perf") / "perf.json"
    run = run_module("perf", "--cpu-smoke", "--scene", "courtyard", "--json", out)
    assert run.returncode == 0, run.stdout[-2000:] + run.stderr[-4000:]
    return json.loads(out.read_text()), run.stdout, out


def test_perf_names_the_device_and_what_it_measured(perf_smoke):
    result, stdout, _ = perf_smoke
    assert result["device"].startswith("CPU")
    assert f"device: {result['device']}" in stdout
    assert result["scene"] == "courtyard" and result["triangles"] > 0
    assert result["warp"] and "commit" in result  # None outside a git checkout
    # benchmarks.common.provenance()'s fields, which benchmarks.tables reads from a run of record
    assert result["device_name"].startswith("CPU") and "driver" in result
    assert result["command"].startswith("python -m benchmarks.perf --cpu-smoke --scene courtyard --json perf.json")
    assert stdout.rstrip().splitlines()[-1].startswith("HBAO vs ray-traced reference")  # the targets table prints last
    assert result["graph_capture_failures"] == 0


def test_perf_times_every_estimator_and_variant_against_its_floor(perf_smoke):
    result, _, _ = perf_smoke
    rows = [row for res in result["resolutions"].values() for row in res["rows"]]
    assert {(row["estimator"], row["variant"]) for row in rows} == {
        ("horizon", "generic"), ("horizon", "fast"), ("horizon", "deinterleaved fast"),
        ("split", "generic"), ("gtao", "generic"), ("bitmask", "generic"), ("ssao_so", "generic")}
    assert len(rows) == 3 * 2 * 7  # every resolution and configuration
    for row in rows:
        for key in ("ao_ms", "floor_ms"):
            assert math.isfinite(row[key]) and row[key] > 0.0, (row["case"], key, row[key])
        assert 0.0 < row["mean_A"] < 1.0, row["case"]  # the courtyard occludes somewhere


def test_perf_fast_kernel_times_the_same_image(perf_smoke):
    # The lean kernel is the generated "horizon" kernel with fast math: float rounding apart, the same image.
    result, _, _ = perf_smoke
    fast = [row for res in result["resolutions"].values() for row in res["rows"] if row["variant"] == "fast"]
    assert len(fast) == 6
    for row in fast:
        assert row["max_diff_vs_generic"] < 1e-4, (row["case"], row["max_diff_vs_generic"])


def test_perf_deinterleaved_and_half_images_agree(perf_smoke):
    result, _, _ = perf_smoke
    generic = {}
    for res in result["resolutions"].values():
        for row in res["rows"]:
            if row["variant"] == "generic" and row["estimator"] == "horizon":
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
    result, _, _ = perf_smoke
    summary = result["summary"]
    assert len(summary) >= 10
    assert {row["met"] for row in summary} <= {"yes", "NO", "n/a"}
    # Every target of the configurations the smoke run measures (4x4 and 8x8; no 16x16, no PyTorch) has a number.
    assert not [row for row in summary if row["measured"] == "not measured" and "16x16" not in row["target"]
                and "PyTorch" not in row["target"]]
    reference = result["vs_reference"]
    # The timed tracer is the library's reference: the same image.
    assert reference["tracer_vs_reference_ao_max_diff"] < 1e-5
    for row in reference["rows"]:
        assert 0.0 < row["rmse"] < 0.3 and row["rays_n"] >= 1, row


def test_the_tables_read_perfs_rows_by_size_configuration_and_variant(perf_smoke):
    result, _, _ = perf_smoke
    read = tables.perf_measurements(result)
    rows = {(row["res"], row["config"], row["estimator"], row["variant"]): row
            for res in result["resolutions"].values() for row in res["rows"]}
    for (res, config, estimator, variant), row in rows.items():
        if estimator == "horizon":
            name = tables.PERF_VARIANTS[variant]
            assert read[f"ao_{res}_{config}_{name}_ms"] == row["ao_ms"]
            assert read[f"floor_{res}_{config}_{name}_ms"] == row["floor_ms"]
    # The tables' whole frames are of 8x8 "horizon"; the smoke run's frames, of 4x4, are not read as those.
    assert {f["case"].split()[1] for res in result["resolutions"].values() for f in res["frames"]} == {"4x4"}
    assert not [key for key in read if key.startswith("frame_")]
    big = [row for row in rows.values() if row["res"] == "160x90" and row["estimator"] in ("horizon", "split")]
    assert read["floor_kernels"] == len(big) == 8
    assert read["floor_kernels_within_2x"] == sum(row["ao/floor"] <= 2.0 for row in big)
    assert read["floor_worst_ratio"] == max(row["ao/floor"] for row in big)
    half = {row["resolution"]: row for row in result["half"]["rows"] if row["variant"] == "fast"}
    assert read["half_160x90_8x8_fast_ms"] == half["half"]["ao_ms"]
    assert read["half_speedup_160x90_8x8_fast"] == half["half"]["speedup_vs_full"]
    assert {f"deinterleaved_speedup_{c}_{m}" for c in ("4x4", "8x8") for m in ("exact", "fast")} <= set(read)


def test_perf_needs_no_matplotlib():
    # It draws nothing: importing it must not need matplotlib (it used to install a stand-in for it).
    run = subprocess.run([sys.executable, "-c", "import sys; sys.modules['matplotlib'] = None; import benchmarks.perf"],
                         capture_output=True, text=True, timeout=300, cwd=ROOT)
    assert run.returncode == 0, run.stderr[-3000:]


def test_compare_perf_holds_ao_blur_and_frames_to_the_tolerance(perf_smoke, tmp_path):
    result, _, path = perf_smoke
    same = run_module("compare_perf", path, path)
    assert same.returncode == 0, same.stdout[-2000:] + same.stderr[-2000:]
    held = re.search(r"(\d+) of (\d+) held timings within 3% of before", same.stdout)
    assert held and held.group(1) == held.group(2) and int(held.group(1)) >= 3 * 2 * 7
    # One AO pass 10 % slower is refused; its floor 50 % slower and a blur 2 % slower are not.
    changed = json.loads(json.dumps(result))
    res = next(iter(changed["resolutions"].values()))
    row = res["rows"][0]
    row["ao_ms"] *= 1.10
    row["floor_ms"] *= 1.5
    res["blur"]["ms"] *= 1.02
    after, table = tmp_path / "after.json", tmp_path / "compare.json"
    after.write_text(json.dumps(changed))
    slower = run_module("compare_perf", path, after, "--json", table)
    assert slower.returncode == 1, slower.stdout[-2000:] + slower.stderr[-2000:]
    assert json.loads(table.read_text())["slower"] == [row["case"]]
    # Runs of two devices do not compare: one line, exit 2.
    changed["device"] = "another device"
    after.write_text(json.dumps(changed))
    other = run_module("compare_perf", path, after)
    assert other.returncode == 2 and len(messages(other.stderr)) == 1 and "different devices" in other.stderr


def test_temporal_reuse_on_a_builtin_scene(tmp_path):
    out = tmp_path / "temporal.json"
    succeeded(run_module("temporal", "--scene", "courtyard", "--size", "64x48", "--frames", "3", "--rays", "16",
                         "--json", out, env={"HBAO_WARP_COMMIT": "abc1234"}))
    saved = json.loads(out.read_text())
    assert_of_record(saved, "python -m benchmarks.temporal --scene courtyard --size 64x48 --frames 3 --rays 16 --json "
                            "temporal.json", "abc1234", "$HBAO_WARP_COMMIT")
    assert saved["scene"] == "courtyard" and saved["frames"] == 3
    rows = {row["config"]: row for row in saved["rows"]}
    # The targets table reads the last frame's blurred error against the reference of each row.
    read = tables.temporal_measurements(saved)
    assert read == {"rmse_temporal_4x4": rows["temporal 4x4"]["last_ref_blur"],
                    "rmse_temporal_2x8": rows["temporal 2x8"]["last_ref_blur"],
                    "rmse_single_16x16": rows["single 16x16"]["last_ref_blur"],
                    "rmse_limit_4_steps": rows["limit of 4-step frames"]["last_ref_blur"], "frames": 3}
    assert {"temporal 4x4", "temporal 2x8", "single 4x4", "single 16x16", "limit of 4-step frames"} <= set(rows)
    # More samples in one frame come closer to the converged answer of that frame.
    assert rows["single 16x16"]["last_conv_raw"] < rows["single 4x4"]["last_conv_raw"]
    for row in saved["rows"]:
        assert 0.0 <= row["last_ref_blur"] < 0.3, row


def test_seed_experiment_on_a_builtin_scene(tmp_path):
    out = tmp_path / "seed.json"
    succeeded(run_module("seed_dragon", "--scene", "courtyard", "--width", "64", "--height", "48", "--json", out,
                         "--commit", "0123abc", env={"HBAO_WARP_COMMIT": "fffffff"}))  # the option wins
    saved = json.loads(out.read_text())
    assert_of_record(saved, "python -m benchmarks.seed_dragon --scene courtyard --width 64 --height 48 --json seed.json "
                            "--commit 0123abc", "0123abc", "--commit")
    rows = saved["rows"]
    assert [(row["config"], row["formulation"]) for row in rows] == [
        ("8x8x1", "split"), ("8x8", "horizon"), ("16x16x1", "split"), ("16x16", "horizon")]
    for row in rows:
        assert 0.0 < row["mean_A"] < 1.0 and row["ao_ms"] > 0.0, row
    assert rows[1]["split/horizon"] > 0.0 and rows[3]["split/horizon"] > 0.0
    # The seed's table reads each pass and the rasteriser (no CUDA graph on the CPU: no graph times).
    read = tables.seed_measurements(saved)
    assert read == {"split_8x8_ms": rows[0]["ao_ms"], "horizon_8x8_ms": rows[1]["ao_ms"],
                    "split_16x16_ms": rows[2]["ao_ms"], "horizon_16x16_ms": rows[3]["ao_ms"],
                    "split_over_horizon_8x8": pytest.approx(rows[1]["split/horizon"]),
                    "split_over_horizon_16x16": pytest.approx(rows[3]["split/horizon"]),
                    "raster_ms": saved["raster"]["ms"]}
    assert saved["raster"]["graph_ms"] is None and saved["raster"]["ms"] > 0.0


def test_a_commit_that_is_not_a_hash_is_refused_in_one_line():
    for args, env, named in ((["--commit", "HEAD"], None, "argument --commit"),
                             ([], {"HBAO_WARP_COMMIT": "not a hash"}, "$HBAO_WARP_COMMIT")):
        run = run_module("seed_dragon", "--scene", "courtyard", "--width", "8", "--height", "8", *args, env=env)
        assert run.returncode == 2, run.stdout + run.stderr
        message = messages(run.stderr)
        assert len(message) == 1 and named in message[0] and "7 to 40 hex digits" in message[0], run.stderr


def test_torch_check_runs_where_pytorch_is_and_says_so_in_one_line_where_not(tmp_path):
    out = tmp_path / "torch.json"
    run = run_module("torch_hbao", "--scene", "courtyard", "--size", "32x24", "--json", out)
    try:
        import torch  # noqa: F401
    except ImportError:
        assert run.returncode == 2 and messages(run.stderr) == [
            "benchmarks.torch_hbao needs PyTorch: install torch (for CUDA, a build for the machine's CUDA)"], run.stderr
        return
    succeeded(run)
    saved = json.loads(out.read_text())
    assert saved["agree"] == saved["images"] == 2 * 7 and saved["torch"] and saved["complete"] is True


def test_rasteriser_passes_on_a_builtin_scene(tmp_path):
    out = tmp_path / "raster.json"
    succeeded(run_module("raster_dragon", "--scene", "courtyard", "--width", "64", "--height", "48", "--json", out))
    saved = json.loads(out.read_text())
    assert [row["pass"] for row in saved["rows"]] == ["transform", "cover", "resolve", "raster total"]
    assert all(row["median_ms"] > 0.0 for row in saved["rows"])


@pytest.mark.stanford_data
def test_rasteriser_on_the_full_dragon(tmp_path, data_dir):
    # The benchmark of record reads the Stanford Dragon from the data folder.
    out = tmp_path / "raster.json"
    run = succeeded(run_module("raster_dragon", data_dir, "--width", "64", "--height", "48", "--repeats", "3",
                               "--json", out))
    assert json.loads(out.read_text())["triangles"] == 871_414
    assert "dragon_vrip.ply.gz: 871414 triangles" in run.stdout


def test_large_triangles_against_a_fine_mesh(tmp_path):
    out = tmp_path / "large.json"
    width, height = 128, 72
    succeeded(run_module("raster_large_triangles", "--scene", "courtyard", "--width", width, "--height", height,
                         "--repeats", "2", "--json", out))
    rows = json.loads(out.read_text())["rows"]
    floor = [row for row in rows if row["scene"].startswith("floor")]
    assert len(floor) == 5 and len(rows) == 10
    for row in floor:  # seen from above, the two triangles cover every pixel, tiled or not
        assert row["covered_px"] == width * height, row
    fine = [row["covered_px"] for row in rows if not row["scene"].startswith("floor")]
    assert len(set(fine)) == 1 and 0 < fine[0] < width * height  # the same coverage on every path


def test_every_estimator_in_one_harness(tmp_path):
    out = tmp_path / "estimators.json"
    succeeded(run_module("estimators", "--scenes", "room", "--width", "48", "--height", "32", "--directions", "4",
                         "--steps", "4", "--reference-samples", "32", "--repeats", "2", "--warmup", "1", "--json", out))
    saved = json.loads(out.read_text())
    assert saved["complete"] is True
    assert {row["estimator"] for row in saved["rows"]} == {"horizon", "split", "gtao", "bitmask", "ssao_so"}
    assert len([row for row in saved["rows"] if row["estimator"] == "bitmask"]) == 3  # and two other thicknesses
    for row in saved["rows"]:
        assert 0.0 < row["rmse"] < 0.3 and row["max_abs"] <= 1.0, row
    assert saved["pareto"] and all(0.0 < row["ssim"] <= 1.0 for row in saved["pareto"])


def test_cpu_cuda_agreement_of_the_cpu_with_itself(tmp_path):
    # Its CUDA side fed the CPU's saved inputs on the CPU: every kernel's output the same bits,
    # so what a GPU run reports is the kernels' own difference.
    saved, table = tmp_path / "cpu.npz", tmp_path / "rows.json"
    scenes = ["--scenes", "courtyard,room"]
    for extra in (["--save", saved], ["--compare", saved, "--device", "cpu", "--json", table]):
        run = run_module("cpu_cuda_agreement", *scenes, *extra)
        assert run.returncode == 0, run.stdout[-3000:] + run.stderr[-3000:]
    rows = json.loads(table.read_text())["rows"]
    # Per scene: the G-buffer's 4 arrays, 8 AO variants, normals, blur, composite, reference; the
    # grown G-buffer's depth and mask, 4 layer arrays and 3 AO variants that read them.
    assert len(rows) == 2 * 25
    for row in rows:
        assert row["max_abs"] == 0.0 and row["ok"], row
    # Compared against the outputs of other scenes, it says so instead of comparing what it has.
    run = run_module("cpu_cuda_agreement", "--scenes", "courtyard", "--compare", saved, "--device", "cpu")
    assert run.returncode == 2 and len(messages(run.stderr)) == 1 and "other scenes" in run.stderr, run.stderr


def test_a_missing_data_folder_is_one_line_naming_the_ways_out(tmp_path):
    run = run_module("seed_dragon", tmp_path / "nowhere", "--width", "8", "--height", "8")
    assert run.returncode == 2, run.stdout + run.stderr
    message = messages(run.stderr)
    assert len(message) == 1 and "HBAO_WARP_DATA" in message[0] and "--scene" in message[0], run.stderr
    run = run_module("seed_dragon", "--scene", "nowhere")
    assert run.returncode == 2 and len(messages(run.stderr)) == 1 and "courtyard" in run.stderr, run.stderr


def test_seed_sweep_on_a_small_grid(tmp_path):
    # The seed's sweep script on a built-in scene, a 2 x 2 x 2 x 2 grid at 48 x 36.
    config = tmp_path / "tiny.toml"
    config.write_text(f"""[sweep]
scenes = ["{(ROOT / 'data' / 'courtyard.toml').as_posix()}"]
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
    run = succeeded(run_module("seed_sweep", "--config", config, "--out", tmp_path))
    assert "16 configurations, 0 failed" in run.stdout
    csv_rows = (tmp_path / "sweep_seed_dragon.csv").read_text().strip().splitlines()
    assert len(csv_rows) == 1 + 16  # the header and every configuration
    for png in ("sweep_seed_dragon_pareto.png", "sweep_seed_dragon_convergence.png"):
        assert (tmp_path / png).stat().st_size > 0
    assert "8x8, blur off" in run.stdout  # the seed's case, both formulations timed


def test_beyond_one_layer_measures_the_ladder_the_front_and_the_goals(tmp_path):
    """The issue's GPU measurement at tiny sizes on the CPU, a built-in scene for the Dragon: both
    views hold the one-layer rows beside the layered ones with their scores, the ladder's parts,
    the goal's verdict, and the error maps are written."""
    out, figure = tmp_path / "beyond.json", tmp_path / "beyond.png"
    succeeded(run_module("beyond_one_layer", "--scene", "courtyard", "--quick", "--json", out, "--figure", figure,
                         "--commit", "0123abc"))
    saved = json.loads(out.read_text())
    assert_of_record(saved, "python -m benchmarks.beyond_one_layer --scene courtyard --quick --json beyond.json "
                            f"--figure {figure} --commit 0123abc", "0123abc", "--commit")
    assert [v["view"] for v in saved["views"]] == ["dragon", "room"]
    for view in saved["views"]:
        rows = {r["config"]: r for r in view["rows"]}
        assert {"horizon 4x4", "horizon_layers 4x6 L2", "bitmask_layers 4x6 L2"} <= set(rows)
        for row in rows.values():
            assert "error" not in row, row
            assert row["ms_total"] > 0 and 0.0 <= row["rmse"] < 0.5 and abs(row["bias"]) < 0.5, row
        assert rows["horizon 4x4"]["one_layer"] and not rows["horizon_layers 4x6 L2"]["one_layer"]
        assert view["pareto"] and set(view["pareto"]) <= set(rows)
        ladder = view["ladder"]
        assert set(ladder["rmse"]) == {"sampling", "estimator", "guard_band", "layers", "rest", "total"}
        # The biases of the parts add up to the total bias.
        parts = sum(v for k, v in ladder["bias"].items() if k != "total")
        assert parts == pytest.approx(ladder["bias"]["total"], abs=1e-5)
        goal = view["goal"]
        assert goal["met"] == (goal["best_within"] is not None and goal["best_within"]["rmse"] <= goal["rmse"]
                               and (goal["bias"] is None or abs(goal["best_within"]["bias"]) <= goal["bias"]))
    assert saved["complete"] is True and " vs " in saved["figure"]
    assert figure.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
