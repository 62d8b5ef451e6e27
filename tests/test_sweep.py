"""Sweeps: the Pareto front, resuming after an interruption, the reference cache, the error
decomposition, the TOML command, the figures and the Jupyter explorer. Tiny images on the CPU."""

import csv
import itertools
import math
import random
import sys
from pathlib import Path

import numpy as np
import pytest

from hbao_warp import cli, figures, metrics, pipeline, reference
from hbao_warp.config import load_config
from hbao_warp.params import HBAOParams
from hbao_warp.raster import rasterize
from hbao_warp.scene import builtin_camera, builtin_scene
from hbao_warp.sweep import (
    ADDED_COLUMNS,
    COLUMNS,
    KNOWLEDGE_COLUMNS,
    LADDER_COLUMNS,
    config_label,
    current_key,
    SWEEP_OPTIONS,
    decompose_error,
    expand,
    load_sweep_config,
    pareto,
    parse_grid,
    read_csv,
    resolve_scenes,
    sweep,
    variant_tag,
)

ROOT = Path(__file__).resolve().parents[1]
W, H = 32, 24


@pytest.fixture(scope="module")
def courtyard():
    return ("courtyard", builtin_scene("courtyard"), builtin_camera("courtyard", W, H))


@pytest.fixture(autouse=True)
def frame_timer(monkeypatch):
    """The lead's ``time_frame`` if it is there; until then a stand-in that times one frame."""
    if not hasattr(pipeline, "time_frame"):
        def time_frame(scene, camera, params, device=None, repeats=20, warmup=3):
            r = pipeline.render(scene, camera, params, device=device)
            return {"stages": dict(r.times_ms), "total_ms": sum(r.times_ms.values()), "clock": r.clock,
                    "device": r.device, "repeats": repeats}

        monkeypatch.setattr(pipeline, "time_frame", time_frame, raising=False)


@pytest.fixture
def render_calls(monkeypatch):
    """Count calls of ``pipeline.render`` made by the sweep; ``fail_at`` makes call n raise."""
    state = {"calls": 0, "fail_at": None, "exc": KeyboardInterrupt}
    real = pipeline.render

    def counting(scene, camera, params=None, device=None, **kw):
        state["calls"] += 1
        if state["fail_at"] == state["calls"]:
            raise state["exc"]("simulated failure")
        return real(scene, camera, params, device=device, **kw)

    sweep_module = sys.modules["hbao_warp.sweep"]  # the package attribute is the function sweep()

    # The sweep calls pipeline.render; time_frame (or its stand-in) keeps the real one.
    monkeypatch.setattr(sweep_module, "pipeline", _Proxy(pipeline, render=counting))
    return state


class _Proxy:
    """The pipeline module with some attributes replaced."""

    def __init__(self, module, **overrides):
        self._module, self._overrides = module, overrides

    def __getattr__(self, name):
        return self._overrides[name] if name in self._overrides else getattr(self._module, name)


SMALL = dict(device="cpu", repeats=3, warmup=0, reference_samples=32, progress=False)


def data_lines(path):
    return Path(path).read_text().splitlines()[1:]


# ------------------------------------------------------------------------------- Pareto


def brute_force_front(rows, x, y):
    pts = [(float(r[x]), float(r[y])) for r in rows]
    return [r for r, (a, b) in zip(rows, pts)
            if not any((c <= a and d <= b) and (c < a or d < b) for c, d in pts)]


def test_pareto_hand_made_table():
    rows = [
        {"id": "A", "ms_total": 1.0, "rmse": 0.5},
        {"id": "B", "ms_total": 2.0, "rmse": 0.3},
        {"id": "C", "ms_total": 2.0, "rmse": 0.4},   # same time as B, worse: dominated
        {"id": "D", "ms_total": 3.0, "rmse": 0.3},   # same error as B, slower: dominated
        {"id": "E", "ms_total": 2.0, "rmse": 0.3},   # exact tie with B: kept
        {"id": "F", "ms_total": 4.0, "rmse": 0.1},
        {"id": "G", "ms_total": 5.0, "rmse": 0.2},   # dominated by F
        {"id": "H", "ms_total": 0.5, "rmse": math.nan},  # ignored
        {"id": "I", "ms_total": None, "rmse": 0.01},     # ignored
        {"id": "J", "ms_total": "6.0", "rmse": "0.05"},  # numbers as read from a CSV
        {"id": "K", "ms_total": 1.0, "rmse": 0.6},   # same time as A, worse: dominated
        {"id": "L", "ms_total": math.inf, "rmse": 0.0},  # not finite: ignored
    ]
    assert [r["id"] for r in pareto(rows)] == ["A", "B", "E", "F", "J"]
    assert [r["id"] for r in pareto(rows, x="rmse", y="ms_total")] == ["J", "F", "B", "E", "A"]
    assert pareto([]) == []


def test_format_table_writes_scores_not_computed_as_n_a():
    from hbao_warp.sweep import format_table

    rows = [{"scene": "courtyard", "width": 8, "height": 6, "formulation": "horizon", "directions": 2, "steps": 4,
             "blur": True, "ms_total": 1.23456, "rmse_blurred": 0.0712, "rmse": 0.08, "ssim_blurred": math.nan}]
    header, rule, line = format_table(rows).splitlines()
    assert header.split() == ["scene", "resolution", "config", "ms_total", "rmse_blurred", "rmse", "ssim_blurred"]
    assert line.split() == ["courtyard", "8x6", "h", "2x4", "b", "1.235", "0.0712", "0.08", "n/a"]


def test_pareto_matches_brute_force_on_random_tables():
    rng = random.Random(7)
    for _ in range(200):
        # Few distinct values, so ties in x, in y and in both are common.
        rows = [{"t": rng.randint(0, 6), "e": rng.randint(0, 6), "i": i} for i in range(rng.randint(1, 15))]
        front = pareto(rows, x="t", y="e")
        assert sorted(r["i"] for r in front) == sorted(r["i"] for r in brute_force_front(rows, "t", "e"))
        assert [r["t"] for r in front] == sorted(r["t"] for r in front)


# --------------------------------------------------------------------------------- grid


def test_grid_expands_in_order_and_validates(courtyard):
    scenes = resolve_scenes([courtyard])
    configs = expand(scenes, {"directions": [2, 4], "steps": [1, 3], "formulation": ["horizon", "split"],
                              "blur": [True, False], "resolution": [[16, 12], [W, H]], "radius_fraction": 0.5,
                              "angle_bias": 0.0})
    assert len(configs) == 2 * 2 * 2 * 2 * 2
    assert len({c.key for c in configs}) == len(configs)
    assert {(c.camera.width, c.camera.height) for c in configs} == {(16, 12), (W, H)}
    assert {c.params.blur_radius for c in configs} == {0, HBAOParams().blur_radius}
    assert all(c.params.radius == pytest.approx(0.5 * courtyard[1].width) for c in configs)
    assert all(c.params.angle_bias == 0.0 for c in configs)
    # Without a radius the sweep resolves the default (a quarter of the width) into the key.
    (only,) = expand(scenes, {"directions": 2})
    assert only.params.radius == pytest.approx(0.25 * courtyard[1].width)

    with pytest.raises(ValueError, match="directions"):
        expand(scenes, {"directions": [0, 2]})
    with pytest.raises(ValueError, match="unknown grid key"):
        parse_grid({"direction": [2]})
    with pytest.raises(ValueError, match="radius_fraction"):
        parse_grid({"radius": [1.0], "radius_fraction": [0.2]})
    with pytest.raises(ValueError, match="resolution"):
        parse_grid({"resolution": [[32]]})
    with pytest.raises(ValueError, match="unique names"):
        resolve_scenes([courtyard, courtyard])


def test_repeats_must_be_enough(courtyard, tmp_path):
    with pytest.raises(ValueError, match="repeats"):
        sweep([courtyard], {"directions": [2]}, tmp_path / "s.csv", **{**SMALL, "repeats": 2})
    assert not (tmp_path / "s.csv").exists()  # checked before anything is written


# ---------------------------------------------------------------------------- the sweep


def test_sweep_rows_are_scored_against_the_reference(courtyard, tmp_path):
    grid = {"directions": [2, 4], "steps": [2], "formulation": ["horizon"], "blur": [True, False]}
    rows = sweep([courtyard], grid, tmp_path / "s.csv", reference_cache=tmp_path / "cache", **SMALL)
    assert len(rows) == 4 and not any(r["error"] for r in rows)
    assert rows == read_csv(tmp_path / "s.csv")
    with open(tmp_path / "s.csv", newline="") as f:
        assert next(csv.reader(f)) == COLUMNS
    (ref_file,) = (tmp_path / "cache").glob("*.npz")
    with np.load(ref_file) as z:
        ref_vis, ref_mask, ref_stderr = z["visibility"], z["mask"].astype(bool), z["stderr"]
    for r in rows:
        assert r["clock"] == "cpu-wall" and r["device"] == "cpu"
        assert r["ms_total"] == pytest.approx(r["ms_ao"] + r["ms_blur"])
        assert r["radius"] == pytest.approx(0.25 * courtyard[1].width)
        assert r["radius_fraction"] == pytest.approx(0.25)
        assert r["ref_samples"] == 32 and 0 < r["ref_stderr_mean"] < 0.1
        assert 0.0 < r["rmse"] < 0.5 and 0.0 < r["rmse_blurred"] < 0.5
        # Rendering the same configuration again gives the same image (seeded noise): the score
        # recomputed from scratch matches the row.
        p = HBAOParams(directions=r["directions"], steps=r["steps"], radius=r["radius"], blur_radius=r["blur_radius"])
        again = pipeline.render(courtyard[1], courtyard[2], p, device="cpu")
        mask = again.mask & ref_mask
        assert r["rmse"] == pytest.approx(metrics.compare(again.ao_raw, ref_vis, mask)["rmse"], rel=1e-9)
        assert r["rmse_blurred"] == pytest.approx(metrics.compare(again.ao, ref_vis, mask)["rmse"], rel=1e-9)
        # The reference's noise (32 rays) taken out: sqrt(MSE - mean(stderr^2)).
        noise = float(np.mean(ref_stderr[mask].astype(np.float64) ** 2))
        for score in ("rmse", "rmse_blurred"):
            corrected = r[score.replace("rmse", "rmse_corrected")]
            assert corrected == pytest.approx(math.sqrt(max(0.0, r[score] ** 2 - noise)), rel=1e-6)
            assert corrected < r[score] - 0.002
    off = [r for r in rows if not r["blur"]]
    assert all(r["rmse_blurred"] == r["rmse"] for r in off)  # no blur: the delivered image is the raw one
    noisiest = next(r for r in rows if r["blur"] and r["directions"] == 2)
    assert noisiest["rmse_blurred"] < 0.9 * noisiest["rmse"]  # the blur removes much of the 2 x 2 noise


def test_interrupted_sweep_resumes_without_redoing_or_losing_rows(courtyard, tmp_path, render_calls):
    out = tmp_path / "s.csv"
    grid = {"directions": [2, 4], "steps": [1, 2], "formulation": ["horizon"], "blur": [False]}
    render_calls["fail_at"] = 3
    with pytest.raises(KeyboardInterrupt):
        sweep([courtyard], grid, out, **SMALL)
    first = data_lines(out)
    assert len(first) == 2 and render_calls["calls"] == 3
    # A crash in the middle of a write leaves a partial last line.
    with open(out, "a") as f:
        f.write("courtyard,32,24,horizon,4,1,1,1.0")
    render_calls.update(calls=0, fail_at=None)
    rows = sweep([courtyard], grid, out, **SMALL)
    lines = data_lines(out)
    assert render_calls["calls"] == 2  # only configurations 3 and 4 were rendered
    assert len(rows) == 4 and len(lines) == 4
    assert lines[:2] == first  # the first rows are untouched
    keys = [r["key"] for r in read_csv(out)]
    assert len(set(keys)) == 4 and keys == [r["key"] for r in rows]
    assert all(line.count(",") >= len(COLUMNS) - 1 for line in lines)
    # A third run has nothing left to do.
    render_calls["calls"] = 0
    assert sweep([courtyard], grid, out, **SMALL) == rows and render_calls["calls"] == 0


def test_rows_of_an_older_version_count_as_done(courtyard, tmp_path, render_calls):
    """A CSV whose keys name a parameter since removed, and lack one since added (at its
    default), is resumed, not recomputed; a key with a non-default value of a new parameter is not
    taken for the default configuration."""
    out = tmp_path / "s.csv"
    grid = {"directions": [2, 4], "steps": [1], "formulation": ["horizon"], "blur": [False]}
    rows = sweep([courtyard], grid, out, **SMALL)
    assert render_calls["calls"] == 2
    text = out.read_text()
    for r in rows:
        old = r["key"].replace(";jitter=True", "").replace("formulation=", "formulation_old_flag=False;formulation=")
        assert old != r["key"] and current_key(old) == r["key"]
        text = text.replace(r["key"], old)
    out.write_text(text)
    render_calls["calls"] = 0
    again = sweep([courtyard], grid, out, **SMALL)
    assert render_calls["calls"] == 0 and [r["rmse"] for r in again] == [r["rmse"] for r in rows]
    assert current_key(rows[0]["key"].replace("jitter=True", "jitter=False")) != rows[0]["key"]


@pytest.mark.parametrize("lacks", [ADDED_COLUMNS, KNOWLEDGE_COLUMNS + LADDER_COLUMNS],
                         ids=["before rmse_corrected", "before the scene-knowledge columns"])
def test_a_csv_without_the_added_columns_is_migrated_and_resumed(courtyard, tmp_path, render_calls, lacks):
    """A sweep begun by an earlier version (before rmse_corrected, or before the scene-knowledge
    columns): its rows are kept (the new scores empty), the file gets the current header, and only
    the missing configurations are rendered."""
    out = tmp_path / "s.csv"
    grid = {"directions": [2, 4], "steps": [1], "formulation": ["horizon"], "blur": [False]}
    rows = sweep([courtyard], grid, out, **SMALL)
    old_columns = [c for c in COLUMNS if c not in lacks]
    with open(out, newline="") as f:
        first = list(csv.DictReader(f))[:1]
    with open(out, "w", newline="") as f:  # what the earlier version wrote: its columns, one row done
        writer = csv.DictWriter(f, fieldnames=old_columns, extrasaction="ignore", lineterminator="\n")
        writer.writeheader()
        writer.writerows(first)
    render_calls["calls"] = 0
    again = sweep([courtyard], grid, out, **SMALL)
    assert render_calls["calls"] == 1  # the second configuration only
    with open(out, newline="") as f:
        assert next(csv.reader(f)) == COLUMNS
    assert [r["key"] for r in again] == [r["key"] for r in rows] and again[0]["rmse"] == rows[0]["rmse"]
    assert math.isnan(again[0]["rmse_corrected"]) == ("rmse_corrected" in lacks)
    assert again[1]["rmse_corrected"] == rows[1]["rmse_corrected"]
    # The scene knowledge it read comes from its key: the defaults then.
    assert (again[0]["guard_band"], again[0]["layers"], again[0]["fallback_rays"]) == ("0", 1, 0)
    assert read_csv(out) == again
    # Columns of another kind are still refused.
    with open(out, "w") as f:
        f.write("scene,width,height,nonsense\n")
    with pytest.raises(ValueError, match="has other columns than a sweep writes"):
        sweep([courtyard], grid, out, **SMALL)


def test_failing_configuration_is_recorded_and_can_be_retried(courtyard, tmp_path, render_calls):
    out = tmp_path / "s.csv"
    grid = {"directions": [2, 3, 4], "steps": [1]}
    render_calls.update(fail_at=2, exc=RuntimeError)
    rows = sweep([courtyard], grid, out, **SMALL)
    assert [bool(r["error"]) for r in rows] == [False, True, False]
    assert "RuntimeError: simulated failure" in rows[1]["error"]
    assert math.isnan(rows[1]["rmse"]) and rows[1]["directions"] == 3
    assert pareto(rows) == pareto([rows[0], rows[2]])  # the failed row has no scores
    render_calls.update(calls=0, fail_at=None)
    # keep_errors: the failed row counts as done.
    assert sweep([courtyard], grid, out, keep_errors=True, **SMALL) == rows and render_calls["calls"] == 0
    # By default a rerun heals it (the failure may have been transient): only that one is rendered.
    healed = sweep([courtyard], grid, out, **SMALL)
    assert render_calls["calls"] == 1 and not any(r["error"] for r in healed)
    assert [healed[0], healed[2]] == [rows[0], rows[2]]
    assert len(data_lines(out)) == 3 and len({r["key"] for r in read_csv(out)}) == 3


def test_reference_is_traced_once_per_scene_and_radius(courtyard, tmp_path, monkeypatch):
    calls = []
    real = reference.reference_ao

    def counting(scene, camera, radius, **kw):
        calls.append((scene.name, camera.width, radius))
        return real(scene, camera, radius, **kw)

    monkeypatch.setattr(reference, "reference_ao", counting)
    corner = ("corner", builtin_scene("corner"), builtin_camera("corner", W, H))
    grid = {"directions": [2, 4], "formulation": ["horizon", "split"], "blur": [True, False]}
    cache = tmp_path / "cache"
    rows = sweep([courtyard, corner], grid, tmp_path / "a.csv", reference_cache=cache, **SMALL)
    assert len(rows) == 16 and sorted(c[0] for c in calls) == ["corner", "courtyard"]
    # Two radii, one new resolution: one more reference each.
    grid2 = {"directions": [2], "radius_fraction": [0.25, 0.1], "resolution": [[W, H], [16, 12]]}
    calls.clear()
    sweep([courtyard], grid2, tmp_path / "b.csv", reference_cache=cache, **SMALL)
    assert len(calls) == 3 and len(set(calls)) == 3  # (32x24, 0.25) came from the disk cache
    # A new CSV with the same cache traces nothing.
    calls.clear()
    sweep([courtyard, corner], grid, tmp_path / "c.csv", reference_cache=cache, **SMALL)
    assert calls == []


# ------------------------------------------------------------------------ decomposition


@pytest.fixture(scope="module")
def corner_case():
    scene = builtin_scene("courtyard")
    camera = builtin_camera("courtyard", W, H)
    gbuffer = rasterize(scene, camera, device="cpu")
    radius = 0.25 * scene.width
    ref = reference.reference_ao(scene, camera, radius, samples=64, gbuffer=gbuffer, device="cpu")
    return scene, camera, gbuffer, radius, ref


@pytest.mark.parametrize("formulation", ["horizon", "split"])
def test_decomposition_sampling_error_falls_with_samples(corner_case, formulation):
    scene, camera, gbuffer, radius, ref = corner_case
    base = HBAOParams(radius=radius, formulation=formulation, blur_radius=0)
    parts = {n: decompose_error(scene, camera, base.replace(directions=n, steps=n), ref, "cpu",
                                converged_directions=32, converged_steps=32, gbuffer=gbuffer)
             for n in (2, 6, 16)}
    for d in parts.values():
        for k in ("total", "sampling_error", "screen_space_error", "total_blurred", "sampling_error_blurred"):
            assert math.isfinite(d[k]) and d[k] >= 0.0
        assert d["total_blurred"] == d["total"]  # blur off
    assert parts[2]["sampling_error"] > parts[6]["sampling_error"] > parts[16]["sampling_error"]
    # The screen-space part depends only on the converged answer, not on the sample count.
    assert parts[2]["screen_space_error"] == parts[16]["screen_space_error"] > 0.0
    # The converged configuration itself has no sampling error.
    same = decompose_error(scene, camera, base.replace(directions=32, steps=32, jitter=False), ref, "cpu",
                           converged_directions=32, converged_steps=32, gbuffer=gbuffer)
    assert same["sampling_error"] == 0.0 and same["total"] == same["screen_space_error"]
    with pytest.raises(ValueError, match="converged_steps"):
        decompose_error(scene, camera, base, ref, "cpu", converged_steps=0, gbuffer=gbuffer)


def test_sweep_fills_decomposition_columns(courtyard, tmp_path):
    rows = sweep([courtyard], {"directions": [2, 8], "steps": [2, 8], "blur": [False]}, tmp_path / "s.csv",
                 decompose=True, converged_directions=32, converged_steps=32, **SMALL)
    by = {(r["directions"], r["steps"]): r for r in rows}
    assert by[(2, 2)]["sampling_error"] > by[(8, 8)]["sampling_error"] > 0.0
    assert len({r["screen_space_error"] for r in rows}) == 1


def test_scene_knowledge_is_an_axis_with_columns_labels_decomposition_and_ladder(courtyard, tmp_path):
    """Guard band, layers and thickness as grid axes: each row names them in its columns and its
    label, the decomposition rasterises what the row read, and the ladder columns hold the
    rungs' errors against the row's own reference: the same as a ladder traced afresh."""
    from hbao_warp.oracles import oracle_ladder

    grid = {"estimator": ["horizon_layers"], "layers": [2], "guard_band": [0, 4], "thickness": [0.2],
            "directions": [2], "steps": [2], "blur": [False]}
    out = tmp_path / "k.csv"
    rows = sweep([courtyard], grid, out, reference_cache=tmp_path / "cache", decompose=True, converged_directions=8,
                 converged_steps=8, ladder=True, **SMALL)
    assert not any(r["error"] for r in rows)
    assert [(r["guard_band"], r["layers"], r["thickness"]) for r in rows] == [("0", 2, 0.2), ("4", 2, 0.2)]
    assert [config_label(r) for r in rows] == ["horizon_layers 2x2 L2", "horizon_layers 2x2 gb4 L2"]
    assert read_csv(out) == rows
    _, scene, camera = courtyard
    (ref_file,) = (tmp_path / "cache").glob("*.npz")
    with np.load(ref_file) as z:
        ref_vis, ref_mask = z["visibility"], z["mask"].astype(bool)
    for r in rows:
        p = HBAOParams(estimator="horizon_layers", layers=2, guard_band=int(r["guard_band"]), thickness=0.2,
                       directions=2, steps=2, blur_radius=0, radius=r["radius"])
        again = pipeline.render(scene, camera, p, device="cpu")
        # The decomposition of the row's parameters, with nothing handed in, rasterises the guard band.
        parts = decompose_error(scene, camera, p, ref_vis, "cpu", converged_directions=8, converged_steps=8)
        mask = again.mask & ref_mask
        assert parts["total"] == pytest.approx(metrics.compare(again.ao_raw, ref_vis, mask)["rmse"], rel=1e-6)
        assert r["screen_space_error"] == pytest.approx(parts["screen_space_error"], rel=1e-6)
    fresh = oracle_ladder(scene, camera, HBAOParams(radius=rows[0]["radius"]), samples=rows[0]["ref_samples"],
                          estimator=False, device="cpu").errors()
    for r in rows:
        for rung in ("one_layer", "guard_band", "layers"):
            assert r[f"ladder_{rung}"] == pytest.approx(fresh[rung], rel=1e-5), rung
    assert set(KNOWLEDGE_COLUMNS) | set(LADDER_COLUMNS) <= set(COLUMNS)


# ------------------------------------------------------------------------ TOML and CLI


def test_sweep_command_runs_a_toml_and_prints_the_front(tmp_path, capsys):
    toml = tmp_path / "tiny.toml"
    toml.write_text(
        '[scene]\nbuiltin = "courtyard"\n[camera]\nwidth = 32\nheight = 24\n[params]\nangle_bias = 0.0\n'
        '[sweep]\ndirections = [2, 4]\nsteps = [2]\nformulation = ["horizon", "split"]\nrepeats = 3\nwarmup = 0\n'
        'reference_samples = 32\noutput = "out/tiny.csv"\npareto_png = "out/tiny.png"\n'
    )
    assert cli.main(["sweep", str(toml), "--device", "cpu"]) == 0
    out = capsys.readouterr().out
    rows = read_csv(tmp_path / "out" / "tiny.csv")
    assert len(rows) == 4 and all(r["angle_bias"] == 0.0 for r in rows)
    assert (tmp_path / "out" / "tiny.png").stat().st_size > 1000
    front = pareto(rows, "ms_total", "rmse_blurred")
    assert "Pareto frontier" in out
    table = out.split("Pareto frontier")[1]
    assert all(f"{r['rmse_blurred']:.4g}" in table for r in front)
    # --out puts the CSV (and the PNG beside it) elsewhere.
    assert cli.main(["sweep", str(toml), "--device", "cpu", "--out", str(tmp_path / "b" / "x.csv")]) == 0
    assert len(read_csv(tmp_path / "b" / "x.csv")) == 4 and (tmp_path / "b" / "x_pareto.png").exists()


@pytest.mark.parametrize("body, message", [
    ('[sweep]\ndirection = [2]\n', "unknown grid key"),
    ('[sweep]\ndirections = [0]\nrepeats = 3\n', "directions"),
    ('[scene]\nbuiltin = "courtyard"\n', "needs a [sweep] table"),
    ('[sweep]\nscenes = ["a.toml"]\n[camera]\nwidth = 8\n', "scenes replaces"),
])
def test_sweep_command_rejects_bad_configs(tmp_path, capsys, body, message):
    toml = tmp_path / "bad.toml"
    toml.write_text(body)
    assert cli.main(["sweep", str(toml), "--device", "cpu", "--out", str(tmp_path / "x.csv")]) == 2
    err = capsys.readouterr().err
    assert message in err and len(err.strip().splitlines()) == 1


def test_shipped_sweep_configs():
    small = load_sweep_config(ROOT / "data" / "sweep_small.toml")
    assert len(expand(resolve_scenes(small.scenes), small.grid)) == 3 * 3 * 2 * 2
    assert small.output.resolve() == ROOT / "out" / "sweep_small" / "sweep_small.csv"
    assert small.options["repeats"] >= 20
    # The dragon is large: check its grid without loading the mesh.
    table = load_config(ROOT / "data" / "sweep_seed_dragon.toml")["sweep"]
    axes = parse_grid({k: v for k, v in table.items() if k not in SWEEP_OPTIONS})
    assert axes["directions"] == axes["steps"] == [2, 4, 8, 16, 32]
    assert len(list(itertools.product(*axes.values()))) == 100
    assert axes["radius_fraction"] == [0.25] and axes["normal_rays"] == [1]
    dragon = load_config(ROOT / "data" / table["scenes"][0])
    assert (dragon["camera"]["width"], dragon["camera"]["height"]) == (800, 600)
    # The speed variants' sweep: every combination is a valid HBAOParams, 72 in all.
    table = load_config(ROOT / "data" / "sweep_variants.toml")["sweep"]
    axes = parse_grid({k: v for k, v in table.items() if k not in SWEEP_OPTIONS})
    combos = [dict(zip(axes, values)) for values in itertools.product(*axes.values())]
    assert len(combos) == 72 and axes["resolution"] == [(1920, 1080)]
    for c in combos:
        HBAOParams(**{k: v for k, v in c.items() if k not in ("resolution", "blur", "radius_fraction")})
    assert table["scenes"] == ["dragon.toml"] and table["output"].endswith("sweep_variants.csv")


# ------------------------------------------------------------------------------ figures


def fake_rows():
    rows = []
    for f, blur, d, s in itertools.product(("horizon", "split"), (False, True), (2, 4, 8), (2, 8)):
        n = d * s
        rows.append({"scene": "x", "width": 8, "height": 8, "formulation": f, "blur": blur, "directions": d,
                     "steps": s, "ms_total": n * (1.5 if f == "split" else 1.0) + (2 if blur else 0),
                     "rmse": 0.05 + 1.0 / n + 0.001 * s + (0.01 if f == "split" else 0.0) - (0.02 if blur else 0.0),
                     "clock": "cpu-wall", "device": "cpu"})
    rows.append({**rows[0], "rmse": math.nan})  # not drawn
    return rows


def test_pareto_plot_draws_points_front_and_labels():
    rows = fake_rows()
    front = pareto(rows)
    fig = figures.pareto_plot(rows, front)
    ax = fig.axes[0]
    assert sum(len(c.get_offsets()) for c in ax.collections) == len(rows) - 1
    (line,) = ax.lines
    assert list(line.get_xdata()) == [r["ms_total"] for r in front]
    labels = [t.get_text() for t in ax.texts]
    assert len(labels) == len(front) and labels[0] == "h 2x2"
    assert any(label.endswith(" b") for label in labels)
    assert ax.get_xscale() == "log"


def test_convergence_plot_one_line_per_formulation_and_blur():
    rows = fake_rows()
    fig = figures.convergence_plot(rows)
    ax = fig.axes[0]
    assert len(ax.lines) == 4 and ax.get_xscale() == ax.get_yscale() == "log"
    # 2 x 8 and 8 x 2 share 16 samples: the line goes through the better one.
    h = next(line for line in ax.lines if line.get_label() == "horizon, blur off")
    assert list(h.get_xdata()) == [4, 8, 16, 32, 64]
    assert h.get_ydata()[2] == pytest.approx(0.05 + 1 / 16 + 0.002)


def test_a_sweep_over_speed_variants_tells_them_apart(courtyard, tmp_path):
    """fast_math, deinterleaved and ao_resolution as grid axes: each row scored, its label and
    its convergence line naming the variant (the CSV has no column of their own; the key does)."""
    grid = {"directions": [2], "steps": [1, 2], "formulation": ["horizon"], "blur": [False],
            "fast_math": [False, True], "ao_resolution": ["full", "half"]}
    rows = sweep([courtyard], grid, tmp_path / "v.csv", **SMALL)
    assert len(rows) == 8 and not any(r["error"] for r in rows)
    labels = sorted(config_label(r) for r in rows)
    assert labels == sorted(f"h 2x{s}{t}" for s in (1, 2) for t in ("", " fm", " half", " half fm"))
    assert len({r["rmse"] for r in rows}) == 8  # four different images a step count
    fig = figures.convergence_plot(rows)
    names = sorted(line.get_label() for line in fig.axes[0].lines)
    assert names == sorted(f"horizon{t}, blur off" for t in ("", " fm", " half", " half fm"))
    pareto_fig = figures.pareto_plot(rows)
    colours = {tuple(c.get_facecolors()[0][:3]) for c in pareto_fig.axes[0].collections if len(c.get_offsets()) == 2}
    assert len(colours) == 4  # one colour per variant group (two step counts each)
    assert variant_tag({"key": "x|8x6|deinterleaved=True;fast_math=False"}) == "di" and variant_tag({}) == ""


def test_image_grid_shows_signed_error(tmp_path):
    rng = np.random.default_rng(0)
    ref = rng.random((12, 16))
    ao = np.clip(ref + 0.1, 0, 1)
    mask = np.ones((12, 16), bool)
    mask[:2] = False
    fig = figures.image_grid(ao, ref, mask)
    assert len(fig.axes) == 4  # three panels and the colour bar
    err = fig.axes[2].images[0]
    data = err.get_array()
    assert data.mask[:2].all() and np.allclose(data[2:], (ao - ref)[2:])
    low, high = err.get_clim()
    assert low == -high and high == pytest.approx(0.1, rel=1e-6)  # symmetric, the 99th percentile of |error|
    assert err.get_cmap().name.startswith("RdBu")
    path = figures.savefig(fig, tmp_path / "sub" / "grid.png")
    assert path.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"


# ----------------------------------------------------------------------------- explorer


def test_explorer_rerenders_on_change(monkeypatch):
    from hbao_warp import explore

    scene = builtin_scene("courtyard")
    camera = builtin_camera("courtyard", W, H)
    traced = []
    real = reference.reference_ao
    monkeypatch.setattr(reference, "reference_ao", lambda *a, **kw: traced.append(a[2]) or real(*a, **kw))
    widget = explore(scene, camera, device="cpu", reference_samples=16)
    ex = widget.explorer
    assert ex.renders == 1 and len(traced) == 1
    first = ex.ao_image.value
    assert first[:4] == b"\x89PNG" and ex.error_image.value[:4] == b"\x89PNG"
    assert "RMSE" in ex.status.value and "cpu-wall" in ex.status.value
    e = metrics.compare(ex.last.ao, ex.reference_for(ex.last.radius, "quadratic").visibility, ex.last.mask,
                        ref_stderr=ex.reference_for(ex.last.radius, "quadratic").stderr)
    assert f"RMSE {e['rmse']:.4f} ({e['rmse_corrected']:.4f} without the reference's noise)" in ex.status.value
    ex.controls["directions"].value = 2
    assert ex.renders == 2 and ex.last.params.directions == 2
    assert ex.ao_image.value != first
    ex.controls["formulation"].value = "split"
    ex.controls["blur"].value = False
    assert ex.renders == 4 and ex.last.params.formulation == "split" and ex.last.params.blur_radius == 0
    assert len(traced) == 1  # same radius: the reference is reused
    ex.controls["radius"].value = 0.5
    assert ex.renders == 5 and ex.last.radius == pytest.approx(0.5) and traced[-1] == pytest.approx(0.5)


def test_explorer_without_ipywidgets_says_how_to_install(monkeypatch):
    from hbao_warp import explore

    monkeypatch.setitem(sys.modules, "ipywidgets", None)
    with pytest.raises(ImportError, match=r"pip install hbao-warp\[explore\]"):
        explore(builtin_scene("plane"), builtin_camera("plane", 8, 8))
