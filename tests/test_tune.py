"""Tuning: the choice an exhaustive grid confirms, the Pareto set, resuming a killed study, two
workers on one journal, the TOML that render and sweep accept, and bad input. Tiny views on the
CPU; the cost is the deterministic samples-a-pixel proxy except where the time itself is tested
(CPU wall clock is too noisy to rank configurations by)."""

import itertools
import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest

optuna = pytest.importorskip("optuna", reason="the tune extra: pip install 'hbao-warp[tune]'")

from hbao_warp import cli, metrics, pipeline
from hbao_warp.config import load_config, scene_from_config
from hbao_warp.io import read_exr
from hbao_warp.params import LAYERED_ESTIMATORS, HBAOParams
from hbao_warp.sweep import read_csv
from hbao_warp.tune import (
    DEFAULT_SPACE,
    Evaluator,
    open_storage,
    _generalisation,
    corrected_rmse,
    evaluation_log_path,
    parse_space,
    resolve_views,
    samples_per_pixel,
    suggest,
    tune,
)

W, H = 48, 36
VIEW = {"scene": {"builtin": "courtyard"}, "camera": {"width": W, "height": H}, "params": {"radius": 0.5}}
SPACE = {"directions": [1, 2, 4, 8], "steps": [1, 2, 4, 8], "blur_radius": [0, 2]}
REF = dict(reference_samples=64, device="cpu", progress=False)


def _dominates(a, b):
    return a["cost"] <= b["cost"] and a["error"] <= b["error"] and (a["cost"] < b["cost"] or a["error"] < b["error"])


def test_target_choice_is_the_cheapest_an_exhaustive_grid_finds(tmp_path):
    target = 0.08
    result = tune([VIEW], target_rmse=target, cost="samples", space=SPACE, trials=16, seed=1,
                  reference_cache=tmp_path / "refs", **REF)
    # The exhaustive grid over the same 32 configurations, scored by the same evaluator.
    ev = Evaluator(device="cpu", cost="samples", reference_samples=64, reference_cache=tmp_path / "refs")
    view = resolve_views([VIEW])[0]
    grid = []
    for d, s, b in itertools.product(*SPACE.values()):
        r = ev.evaluate(view, view.scene.params.replace(directions=d, steps=s, blur_radius=b))
        grid.append(r)
    cheapest = min(r["cost"] for r in grid if r["error"] <= target)
    chosen = result.chosen
    assert chosen is not None and chosen["error"] <= target
    # Stated tolerance: 16 trials of a 32-point space find a configuration within 1.5x the cheapest.
    assert chosen["cost"] <= 1.5 * cheapest
    # As measured: the chosen configuration scored again gives the recorded error and cost.
    again = ev.evaluate(view, result.chosen_params)
    assert again["error"] == pytest.approx(chosen["error"], rel=1e-12)
    assert again["cost"] == chosen["cost"] == samples_per_pixel(result.chosen_params)
    # The Pareto set is non-dominated, and every other trial is dominated by (or equal to) one of it.
    front = result.pareto
    assert not any(_dominates(a, b) for a in front for b in front)
    for r in result.trials:
        assert any(_dominates(p, r) or (p["cost"], p["error"]) == (r["cost"], r["error"]) for p in front)
    assert chosen in front


def test_budget_choice_meets_the_measured_time_and_a_rerun_resumes(tmp_path):
    storage = tmp_path / "study.journal"
    space = {"directions": [1, 4], "steps": [2, 8]}
    first = tune([VIEW], target_rmse=0.5, space=space, trials=4, storage=storage, seed=0, **REF)
    assert {r["clock"] for r in first.trials} == {"cpu-wall"} and first.clock == "cpu-wall"
    budget = float(np.median([r["cost"] for r in first.trials]))
    # The same study answers another goal: no trial is added, none lost.
    second = tune([VIEW], budget_ms=budget, space=space, trials=4, storage=storage, seed=0, **REF)
    assert [r["number"] for r in second.trials] == [r["number"] for r in first.trials]
    within = [r for r in second.trials if r["cost"] <= budget]
    assert second.chosen["cost"] <= budget
    assert second.chosen["error"] == min(r["error"] for r in within)


def test_two_workers_on_one_journal_evaluate_every_trial_once(tmp_path):
    storage = tmp_path / "study.journal"
    trials = 14
    result = tune([VIEW], target_rmse=0.08, cost="samples", space=SPACE, trials=trials, storage=storage, workers=2,
                  reference_cache=tmp_path / "refs", **REF)
    study = optuna.load_study(study_name="hbao-warp-tune", storage=open_storage(storage))
    states = [t.state.name for t in study.get_trials()]
    assert states == ["COMPLETE"] * trials
    log = [json.loads(line) for line in evaluation_log_path(storage).read_text().splitlines()]
    numbers = [e["trial"] for e in log]
    assert sorted(numbers) == list(range(trials))  # each trial evaluated exactly once, none lost
    values = {t.number: list(t.values) for t in study.get_trials()}
    assert all(e["values"] == values[e["trial"]] for e in log)
    assert len(result.trials) == trials


def _tune_toml(tmp_path, **tune_keys):
    lines = ["[scene]", 'builtin = "courtyard"', "[camera]", f"width = {W}", f"height = {H}", "[params]", "radius = 0.5",
             "[tune]", 'cost = "samples"', "reference_samples = 64"]
    lines += [f"{k} = {json.dumps(v)}" for k, v in tune_keys.items()]
    lines += ["[tune.space]", "directions = [1, 2, 4, 8]", "steps = [1, 2, 4, 8]", "blur_radius = [0, 2]"]
    path = tmp_path / "tune.toml"
    path.write_text("\n".join(lines) + "\n")
    return path


def test_killed_tune_resumes_and_keeps_every_finished_trial_once(tmp_path):
    cfg = _tune_toml(tmp_path, target_rmse=0.08)
    out, trials = tmp_path / "out", 40
    storage = out / "study.journal"
    log_path = evaluation_log_path(storage)
    proc = subprocess.Popen([sys.executable, "-m", "hbao_warp.cli", "tune", str(cfg), "--trials", str(trials),
                             "--device", "cpu", "--out", str(out), "--no-progress"],
                            stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    deadline = time.time() + 120
    while time.time() < deadline and proc.poll() is None:
        if log_path.exists() and len(log_path.read_text().splitlines()) >= 3:
            break
        time.sleep(0.02)
    assert proc.poll() is None, "the study finished before it could be killed"
    proc.send_signal(signal.SIGKILL)
    proc.wait()
    before = {e["trial"]: e["values"] for e in map(json.loads, log_path.read_text().splitlines())}
    assert len(before) >= 3

    code = cli.main(["tune", str(cfg), "--trials", str(trials), "--device", "cpu", "--out", str(out), "--no-progress"])
    assert code == 0
    study = optuna.load_study(study_name="hbao-warp-tune", storage=open_storage(storage))
    done = [t for t in study.get_trials() if t.state.name == "COMPLETE"]
    assert len(done) == trials and not [t for t in study.get_trials() if t.state.name == "RUNNING"]
    kept = {t.number: list(t.values) for t in done}
    for number, values in before.items():  # every trial finished before the kill, kept as it was
        assert kept[number] == values
    log = [json.loads(line)["trial"] for line in log_path.read_text().splitlines()]
    assert len(log) == len(set(log)) and set(kept) <= set(log)


def test_tuned_toml_round_trips_and_render_and_sweep_accept_it(tmp_path, capsys):
    cfg = _tune_toml(tmp_path, target_rmse=0.08, trials=10, holdout_orbit=1)
    out = tmp_path / "out"
    assert cli.main(["tune", str(cfg), "--device", "cpu", "--out", str(out), "--no-progress"]) == 0
    summary = json.loads((out / "tune.json").read_text())
    chosen = summary["chosen"]
    assert summary["clock"] == "samples-proxy" and {r["view"] for r in summary["holdout"]} == {"courtyard@orbit1"}
    assert (out / "trials.csv").read_text().count("\n") == 11 and (out / "pareto.png").stat().st_size > 0

    toml = out / "tuned.toml"
    scene, camera, params = scene_from_config(load_config(toml), toml.parent)
    view = resolve_views([VIEW])[0]
    assert camera == view.scene.camera
    assert params == view.scene.params.replace(**chosen["knobs"])

    assert cli.main(["render", "--config", str(toml), "--device", "cpu", "--out", str(tmp_path / "render")]) == 0
    rendered = read_exr(tmp_path / "render" / "courtyard.exr")["ao"]
    expected = pipeline.render(view.scene.scene, view.scene.camera, params, device="cpu").ao
    np.testing.assert_array_equal(rendered, expected)

    csv_path = tmp_path / "sweep.csv"
    assert cli.main(["sweep", str(toml), "--device", "cpu", "--out", str(csv_path)]) == 0
    (row,) = read_csv(csv_path)
    assert row["error"] == ""
    # The sweep scores it against the same reference: the error tune recorded for it.
    assert row["rmse_corrected_blurred"] == pytest.approx(chosen["views"][0]["error"], rel=1e-6)


def test_corrected_rmse_is_the_sweeps_rmse_corrected():
    view = resolve_views([VIEW])[0]
    ev = Evaluator(device="cpu", cost="samples", reference_samples=32)
    s = view.scene
    result = pipeline.render(s.scene, s.camera, s.params, device="cpu")
    ref = ev.reference_for(view, s.params, result.radius, result.gbuffer)
    mask = result.mask & ref.mask
    expected = metrics.compare(result.ao, ref.visibility, mask, ref_stderr=ref.stderr)["rmse_corrected"]
    assert corrected_rmse(result.ao, ref, mask) == pytest.approx(expected, rel=1e-12)


def test_the_space_asks_only_for_the_knobs_a_configuration_uses():
    knobs = parse_space(None)
    base = HBAOParams()
    # A FixedTrial refuses any knob it was not given: these are all a GTAO configuration asks for.
    gtao = suggest(optuna.trial.FixedTrial({"estimator": "gtao", "directions": 3, "steps": 5, "guard_band": 16,
                                            "fallback_rays": 2, "blur_radius": 0}), knobs, base)
    assert gtao["estimator"] == "gtao" and gtao["fast_math"] is False and gtao["ao_resolution"] == "full"
    assert gtao["guard_band"] == 16 and gtao["layers"] == 1 and gtao["fallback_rays"] == 2
    # Half resolution is a speed variant: no guard band is asked, none is used.
    split = suggest(optuna.trial.FixedTrial({"estimator": "hbao", "formulation": "split", "directions": 2, "steps": 2,
                                             "normal_rays": 3, "angle_bias": 0.0, "ao_resolution": "half",
                                             "blur_radius": 2, "blur_sharpness": 10.0}), knobs, base)
    HBAOParams(**split)  # a valid configuration: no fast math or deinterleaving with "split"
    assert split["normal_rays"] == 3 and split["deinterleaved"] is False and split["fast_math"] is False
    assert split["guard_band"] == 0 and split["fallback_rays"] == 0
    with pytest.raises(ValueError, match="normal_rays"):
        suggest(optuna.trial.FixedTrial({"estimator": "hbao", "formulation": "split", "directions": 2, "steps": 2,
                                         "angle_bias": 0.0, "ao_resolution": "full", "guard_band": 0,
                                         "blur_radius": 0}), knobs, base)
    # The layered bitmask asks for its layers; the plain bitmask for its thickness.
    layered = suggest(optuna.trial.FixedTrial({"estimator": "bitmask_layers", "directions": 2, "steps": 2, "layers": 3,
                                               "guard_band": 0, "fallback_rays": 0, "blur_radius": 0}), knobs, base)
    assert layered["layers"] == 3
    bitmask = suggest(optuna.trial.FixedTrial({"estimator": "bitmask", "directions": 2, "steps": 2, "thickness": 0.1,
                                               "guard_band": 0, "fallback_rays": 0, "blur_radius": 0}),
                      parse_space({**DEFAULT_SPACE, "thickness": {"low": 0.01, "high": 1.0, "log": True}}), base)
    assert bitmask["thickness"] == 0.1 and bitmask["layers"] == 1


def _asked(space, trials=300, base=HBAOParams()):
    """``trials`` random configurations of ``space``: (what each asked of its trial, its knob values)."""
    knobs = parse_space(space)
    study = optuna.create_study(directions=["minimize", "minimize"], sampler=optuna.samplers.RandomSampler(seed=3))
    out = []
    for _ in range(trials):
        trial = study.ask()
        values = suggest(trial, knobs, base)
        out.append((set(trial.params), values))
        study.tell(trial, [0.0, 0.0])
    return out


def test_every_configuration_of_the_default_space_is_valid_and_asks_only_what_it_uses():
    space = {**DEFAULT_SPACE, "thickness": {"low": 0.01, "high": 1.0, "log": True}, "fallback_slices": ["auto", "all"]}
    for asked, values in _asked(space):
        HBAOParams(**values)  # the constraints between knobs hold: HBAOParams takes every configuration
        est, exact = values["estimator"], not (values["fast_math"] or values["deinterleaved"]
                                                 or values["ao_resolution"] != "full")
        assert ("formulation" in asked) == (est == "hbao")
        assert ("normal_rays" in asked) == (est == "hbao" and values["formulation"] == "split")
        assert ("angle_bias" in asked) == (est in ("hbao", "horizon_layers"))
        marches_screen = est not in ("ssao_so",) and not (est == "hbao" and values["formulation"] == "split")
        assert ("fallback_rays" in asked) == (exact and marches_screen)
        assert values["fallback_rays"] == 0 or (exact and marches_screen)
        assert ("fallback_slices" in asked) == (values["fallback_rays"] > 0)
        by_steps = values["fallback_rays"] > 0 and values["fallback_slices"] == "auto"
        assert ("thickness" in asked) == (est in ("bitmask", "bitmask_layers", "horizon_layers") or by_steps)
        assert ("layers" in asked) == (est in LAYERED_ESTIMATORS)
        assert values["layers"] >= 2 if est in LAYERED_ESTIMATORS else values["layers"] == 1
        assert ("guard_band" in asked) == exact
        assert values["guard_band"] == 0 or exact
        assert ("deinterleaved" in asked) == (est == "hbao" and values["formulation"] == "horizon"
                                              and values["ao_resolution"] == "full")
        assert ("fast_math" in asked) == (est == "hbao" and values["formulation"] == "horizon")
        assert ("blur_sharpness" in asked) == (values["blur_radius"] > 0)


def test_layered_estimators_get_two_layers_or_more_from_the_space():
    runs = _asked({"estimator": ["bitmask", "bitmask_layers"], "layers": [1, 2, 3]}, trials=60)
    layered = [v["layers"] for asked, v in runs if v["estimator"] == "bitmask_layers"]
    assert layered and set(layered) <= {2, 3} and {2, 3} <= set(layered)
    assert all(v["layers"] == 1 for _, v in runs if v["estimator"] == "bitmask")
    # Without a layers knob a layered estimator reads two layers; a space that offers it none is refused.
    runs = _asked({"estimator": ["bitmask_layers", "gtao"]}, trials=20)
    assert {v["layers"] for _, v in runs if v["estimator"] == "bitmask_layers"} == {2}
    with pytest.raises(ValueError, match=r"estimator 'bitmask_layers' reads depth layers, so layers must offer a value in \[2"):
        parse_space({"estimator": ["bitmask_layers", "gtao"], "layers": [1]})


@pytest.mark.parametrize("space,words", [
    ({"guard_band": {"low": 0, "high": 0.5}}, ["guard_band", "both be pixel counts", "both fractions"]),
    ({"guard_band": [0, 1.5]}, ["guard_band", "[0, 1]"]),
    ({"layers": {"low": 2, "high": 9}}, ["layers", "[1, 8]", "got 9"]),
    ({"thickness": [0.1, -1.0]}, ["thickness", "positive", "-1.0"]),
])
def test_bad_scene_knowledge_ranges_are_named(space, words):
    with pytest.raises(ValueError) as info:
        parse_space(space)
    for w in words:
        assert w in str(info.value)


def test_guard_band_only_with_the_exact_kernels():
    runs = _asked({"fast_math": [False, True], "ao_resolution": ["full", "half"], "guard_band": [0, 8],
                   "directions": [2, 4]}, trials=80)
    for asked, v in runs:
        HBAOParams(**v)
        variant = v["fast_math"] or v["ao_resolution"] == "half"
        assert ("guard_band" in asked) != variant and (v["guard_band"] == 0 or not variant)
    assert {v["guard_band"] for _, v in runs if not (v["fast_math"] or v["ao_resolution"] == "half")} == {0, 8}


def test_scene_knowledge_choice_is_the_one_an_exhaustive_grid_finds(tmp_path):
    """The thickness of the bitmask and of the layered bitmask, and the layers of the latter: six
    configurations, each costing the proxy's (the layered one reads every layer), the most accurate
    within a budget of samples chosen, as scoring every one of them confirms."""
    space = {"estimator": ["bitmask", "bitmask_layers"], "thickness": [0.05, 0.4], "layers": [2, 3],
             "directions": [4], "steps": [4]}
    blur = 2 * (2 * 4 + 1)  # the view's default blur, radius 4
    budget = 2 * 4 * 4 * 2 + blur  # the layered bitmask with 2 layers, not 3
    result = tune([VIEW], budget_samples=budget, cost="samples", space=space, trials=16, seed=2,
                  reference_cache=tmp_path / "refs", **REF)
    ev = Evaluator(device="cpu", cost="samples", reference_samples=64, reference_cache=tmp_path / "refs")
    view = resolve_views([VIEW])[0]
    base = view.scene.params.replace(directions=4, steps=4)
    configs = [base.replace(estimator="bitmask", thickness=t) for t in (0.05, 0.4)]
    configs += [base.replace(estimator="bitmask_layers", thickness=t, layers=k) for t in (0.05, 0.4) for k in (2, 3)]
    grid = {(p.estimator, p.thickness, p.layers): ev.evaluate(view, p) for p in configs}
    assert grid[("bitmask", 0.05, 1)]["cost"] == 2 * 4 * 4 + blur
    assert grid[("bitmask_layers", 0.05, 3)]["cost"] == 2 * 4 * 4 * 3 + blur > budget
    seen = {(r["knobs"]["estimator"], r["knobs"]["thickness"], r["knobs"]["layers"]) for r in result.trials}
    assert seen == set(grid)  # sixteen trials of six configurations find every one
    for r in result.trials:
        g = grid[(r["knobs"]["estimator"], r["knobs"]["thickness"], r["knobs"]["layers"])]
        assert r["cost"] == g["cost"] and r["error"] == pytest.approx(g["error"], rel=1e-12)
    within = [g for g in grid.values() if g["cost"] <= budget]
    assert result.chosen["error"] == pytest.approx(min(g["error"] for g in within), rel=1e-12)
    # The knowledge matters: the thickness changes the error of either estimator.
    assert grid[("bitmask", 0.05, 1)]["error"] != pytest.approx(grid[("bitmask", 0.4, 1)]["error"], rel=1e-3)


def test_held_out_cameras_of_an_interior_stay_inside_it():
    """The room is seen from inside: orbiting its camera by 15 degrees would put the eye behind a
    wall, which then hides the room and scores any configuration 0. The held-out cameras stay in
    the room and see it occluded; an exterior view's are camera_orbit's own."""
    from hbao_warp.scene import camera_orbit
    from hbao_warp.tune import orbit_views

    room = resolve_views([{"scene": {"builtin": "room"}, "camera": {"width": W, "height": H}, "params": {"radius": 0.5}}])
    scene = room[0].scene.scene
    lo, hi = scene.vertices.min(axis=0), scene.vertices.max(axis=0)
    plain = camera_orbit(scene, room[0].scene.camera, frames=3, degrees=-15.0, dolly=0.0)[0]
    assert not np.all((np.asarray(plain.eye) > lo) & (np.asarray(plain.eye) < hi))  # the orbit leaves the room
    ev = Evaluator(device="cpu", cost="samples", reference_samples=32)
    for view in orbit_views(room, 2, 15.0):
        eye = np.asarray(view.scene.camera.eye)
        assert np.all((eye > lo) & (eye < hi)), view.name
        s = view.scene
        r = pipeline.render(s.scene, s.camera, s.params, device="cpu")
        ref = ev.reference_for(view, s.params, r.radius, r.gbuffer)
        assert float(np.mean(ref.visibility[ref.mask])) < 0.95  # walls, furniture and corners occlude
        assert ev.evaluate(view, s.params)["error"] > 0.02
    court = resolve_views([VIEW])[0]
    cams = camera_orbit(court.scene.scene, court.scene.camera, frames=3, degrees=-15.0, dolly=0.0)[:-1]
    assert [v.scene.camera for v in orbit_views([court], 2, 15.0)] == list(reversed(cams))


def test_the_default_trial_is_what_the_default_configuration_asks():
    from hbao_warp.tune import _default_trial

    knobs = parse_space(DEFAULT_SPACE)
    d = HBAOParams(blur_radius=4)  # the defaults, with the blur on (its sharpness is then asked)
    assert _default_trial(knobs, d) == {
        "estimator": "hbao", "directions": d.directions, "steps": d.steps, "formulation": "horizon",
        "angle_bias": d.angle_bias, "ao_resolution": "full", "deinterleaved": False, "fast_math": False, "guard_band": 0,
        "fallback_rays": 0, "blur_radius": 4, "blur_sharpness": d.blur_sharpness}
    layered = HBAOParams(estimator="bitmask_layers", layers=3, blur_radius=0)
    assert _default_trial(knobs, layered) == {"estimator": "bitmask_layers", "directions": 8, "steps": 8, "layers": 3,
                                              "guard_band": 0, "fallback_rays": 0, "blur_radius": 0}
    assert _default_trial(knobs, HBAOParams(guard_band=32)) is None  # 32 px is not one of the space's bands


def test_a_chosen_configuration_that_misses_the_target_on_held_out_views_is_said_to():
    holdout = [{"view": "v", "config": "chosen", "cost": 10.0, "error": 0.09},
               {"view": "v", "config": "trial 3", "cost": 20.0, "error": 0.05},
               {"view": "v", "config": "default", "cost": 50.0, "error": 0.04}]
    ok, note = _generalisation(("target_rmse", 0.08), {"number": 1}, holdout)
    assert ok is False and "only on its training views" in note and "trial 3" in note
    ok, note = _generalisation(("budget_samples", 15.0), {"number": 1}, holdout)
    assert ok is True
    holdout[1]["cost"] = 12.0
    ok, note = _generalisation(("budget_samples", 15.0), {"number": 1}, holdout)
    assert ok is False and "trial 3 is more accurate" in note


def test_a_budget_nothing_meets_names_the_fastest_configuration(tmp_path, capsys):
    cfg = _tune_toml(tmp_path, trials=4)
    code = cli.main(["tune", str(cfg), "--budget-samples", "0.5", "--device", "cpu", "--out", str(tmp_path / "o"),
                     "--no-progress"])
    err = [line for line in capsys.readouterr().err.splitlines() if line.strip()]
    assert code == 2 and len(err) == 1
    assert "no configuration meets budget_samples=0.5" in err[0] and "the fastest, trial" in err[0]


BAD_TUNE = [
    (["--budget-samples", "10", "--target-rmse", "0.1"], ["one goal", "--target-rmse and --budget-samples"]),
    ([], ["exactly one goal", "neither"]),
    (["--target-rmse", "-0.1"], ["target_rmse", "> 0", "-0.1"]),
    (["--budget-ms", "0.2"], ["budget_ms", "cost='time'"]),
    (["--target-rmse", "0.1", "--trials", "0"], ["trials", ">= 1"]),
    (["--target-rmse", "0.1", "--cost", "time", "--workers", "2"], ["workers=2", "one CPU", "corrupts the times"]),
    (["--target-rmse", "0.1", "--storage", "sqlite:////no/such/folder/x.db"], ["storage", "cannot be opened"]),
]


@pytest.mark.parametrize("args,words", BAD_TUNE, ids=[" ".join(a) or "no goal" for a, _ in BAD_TUNE])
def test_bad_tune_arguments_exit_2_with_one_line(args, words, tmp_path, capsys):
    cfg = _tune_toml(tmp_path)
    code = cli.main(["tune", str(cfg), "--device", "cpu", "--out", str(tmp_path / "o"), "--no-progress", *args])
    err = [line for line in capsys.readouterr().err.splitlines() if line.strip()]
    assert code == 2 and len(err) == 1, err
    for w in words:
        assert w in err[0]


@pytest.mark.parametrize("space,words", [
    ({"directions": [2], "colour": [1, 2]}, ["unknown knob 'colour'", "allowed", "directions"]),
    ({}, ["space is empty"]),
    ({"directions": 4}, ["leaves no knob free"]),
    ({"directions": {"low": 0, "high": 8}}, ["directions", "[1, 256]", "got 0"]),
    ({"fast_math": {"low": 0, "high": 1}}, ["fast_math", "list of values"]),
])
def test_bad_spaces_are_named(space, words, tmp_path, capsys):
    with pytest.raises(ValueError) as info:
        parse_space(space)
    for w in words:
        assert w in str(info.value)
    # The same through the command line: one line, exit 2.
    lines = ["[scene]", 'builtin = "courtyard"', "[tune]", "target_rmse = 0.1", "[tune.space]"]
    lines += [f"{k} = {json.dumps(v) if not isinstance(v, dict) else '{' + ', '.join(f'{a} = {b}' for a, b in v.items()) + '}'}"
              for k, v in space.items()]
    cfg = tmp_path / "bad.toml"
    cfg.write_text("\n".join(lines) + "\n" if space else "[scene]\nbuiltin = 'courtyard'\n[tune]\ntarget_rmse = 0.1\nspace = {}\n")
    assert cli.main(["tune", str(cfg), "--device", "cpu", "--out", str(tmp_path / "o")]) == 2
    err = [line for line in capsys.readouterr().err.splitlines() if line.strip()]
    assert len(err) == 1 and words[0] in err[0]


def test_a_storage_holding_another_study_is_refused(tmp_path):
    storage = tmp_path / "study.journal"
    tune([VIEW], target_rmse=0.1, cost="samples", space={"directions": [1, 2]}, trials=2, storage=storage, **REF)
    with pytest.raises(ValueError, match="already holds study 'hbao-warp-tune' for other views, space"):
        tune([VIEW], target_rmse=0.1, cost="samples", space={"steps": [1, 2]}, trials=2, storage=storage, **REF)


def test_without_optuna_tune_names_the_extra(tmp_path, monkeypatch, capsys):
    monkeypatch.setitem(sys.modules, "optuna", None)
    with pytest.raises(ImportError, match=r"hbao-warp\[tune\]"):
        tune([VIEW], target_rmse=0.1, cost="samples", space=SPACE, trials=1, **REF)
    cfg = _tune_toml(tmp_path, target_rmse=0.1)
    assert cli.main(["tune", str(cfg), "--device", "cpu", "--out", str(tmp_path / "o")]) == 2
    err = [line for line in capsys.readouterr().err.splitlines() if line.strip()]
    assert len(err) == 1 and "pip install 'hbao-warp[tune]'" in err[0]


def test_the_default_configuration_is_the_first_trial():
    space = {"directions": [4, 8], "steps": [4, 8], "blur_radius": [0, 4]}
    view = {**VIEW, "params": {"radius": 0.5, "directions": 8, "steps": 8, "blur_radius": 4}}  # the view's default
    result = tune([view], target_rmse=0.1, cost="samples", space=space, trials=2, **REF)
    first = min(result.trials, key=lambda r: r["number"])
    assert first["number"] == 0
    assert (first["knobs"]["directions"], first["knobs"]["steps"], first["knobs"]["blur_radius"]) == (8, 8, 4)
    assert first["cost"] == result.default["cost"] and first["error"] == pytest.approx(result.default["error"], rel=1e-12)


def test_tune_defaults_runs_its_studies_and_reports_tuned_against_default(tmp_path):
    root = Path(__file__).resolve().parents[1]
    d = HBAOParams()
    cfg = tmp_path / "study.toml"
    cfg.write_text("\n".join([
        "[params]", "radius_fraction = 0.25", "[tune]",
        f"scenes = [{json.dumps(str(root / 'data' / 'courtyard.toml'))}, {json.dumps(str(root / 'data' / 'room.toml'))}]",
        f"holdout = [{json.dumps(str(root / 'data' / 'terrain.toml'))}]",
        'cost = "time"', "trials = 5", "holdout_orbit = 1",
        # The space holds HBAOParams' defaults, to which the script resets every view.
        "[tune.space]", f"directions = {sorted({2, d.directions})}", f"steps = {sorted({2, d.steps})}",
        f"blur_radius = {sorted({0, d.blur_radius})}"]) + "\n")
    out = tmp_path / "r.json"
    run = subprocess.run([sys.executable, "-m", "benchmarks.tune_defaults", str(cfg), "--quick", "--device", "cpu",
                          "--budgets", "1000", "0.001", "--study-seconds", "60", "--across-seconds", "60",
                          "--out", str(tmp_path / "o"), "--json", str(out)],
                         capture_output=True, text=True, timeout=600, cwd=root)
    assert run.returncode == 0, run.stderr[-2000:]
    report = json.loads(out.read_text())
    assert report["device"].startswith("CPU") and report["warp"] and "commit" in report
    assert report["clock"] == "cpu-wall" and report["sizes"] == ["40x30"]
    assert set(report["per_scene"]["40x30"]) == {"courtyard", "room"}
    for name, runs in report["per_scene"]["40x30"].items():
        assert set(runs) == {"budget 1000 ms", "budget 0.001 ms", "equal time"}
        # A budget of 1000 ms holds every CPU trial at 40x30: the choice is the most accurate trial.
        loose = runs["budget 1000 ms"]
        assert loose["trials"] == 5 and loose["chosen"]["error"] == min(p["error"] for p in loose["pareto"])
        # No configuration takes a microsecond: the fastest is named instead.
        assert runs["budget 0.001 ms"]["chosen"] is None and "the fastest" in runs["budget 0.001 ms"]["message"]
        # The default is a trial of the study, so at its own time the tuned error is at most its error.
        equal = runs["equal time"]
        assert equal["chosen"]["cost"] <= equal["default"]["cost"] and equal["chosen"]["error"] <= equal["default"]["error"]
        assert {r["view"] for r in equal["holdout"]["chosen"]} == {f"{name}@orbit1"}
    across = report["across"]["40x30"]
    assert {r["view"] for r in across["holdout"]["default"]} == {"terrain", "courtyard@orbit1", "room@orbit1"}
    assert across["chosen"]["knobs"]["estimator"] == "hbao"
    proposal = report["proposal"]["40x30"]
    assert isinstance(proposal["beats_default_on_holdout"], bool)
    assert all(set(v) == {"from", "to"} for v in proposal["candidate"].values())
    rows = [r for r in report["table"] if r["goal"] == "equal time"]
    assert [r["scene"] for r in rows] == ["courtyard", "room", "across"]
    assert "tuned against default" in run.stdout and "defaults at 40x30" in run.stdout


def test_a_record_cut_by_a_kill_is_dropped_and_the_log_backfilled(tmp_path):
    """A run killed inside a write leaves a last line without its newline, in the journal or the
    evaluation log: tune drops it before resuming (else the next record is glued to it and lost),
    and a trial finished but not yet logged when the kill came gets its line back."""
    from hbao_warp.tune import _backfill_log, repair_cut_line

    journal = tmp_path / "study.journal"
    journal.write_bytes(b'{"op": 1}\n{"op": 2}\n{"op": 3, "cu')
    assert repair_cut_line(journal) and journal.read_bytes() == b'{"op": 1}\n{"op": 2}\n'
    assert not repair_cut_line(journal) and journal.read_bytes() == b'{"op": 1}\n{"op": 2}\n'
    journal.write_bytes(b'{"no newline at all"')
    assert repair_cut_line(journal) and journal.read_bytes() == b""
    assert not repair_cut_line(tmp_path / "missing.journal")

    storage = tmp_path / "s.journal"
    study = optuna.create_study(storage=open_storage(storage), study_name="s", directions=["minimize", "minimize"])
    for k in range(3):
        trial = study.ask()
        study.tell(trial, [float(k), 1.0 / (k + 1)])
    log = evaluation_log_path(storage)
    log.write_text(json.dumps({"trial": 1, "values": [1.0, 0.5]}) + "\n")
    assert _backfill_log(study, log) == 2
    lines = [json.loads(line) for line in log.read_text().splitlines()]
    assert sorted(e["trial"] for e in lines) == [0, 1, 2]
    assert {e["trial"]: e["values"] for e in lines}[2] == [2.0, 1.0 / 3.0]
    assert _backfill_log(study, log) == 0
