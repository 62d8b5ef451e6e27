"""Tuned against default at equal time, on held-out views, and the defaults a study would choose.

    python -m benchmarks.tune_defaults [data/tune_defaults.toml] [--data-dir DIR] --device cuda:0
        [--size 800x600 ...] [--budgets 0.1 0.2 0.5] [--study-seconds 20] [--across-seconds 30]
        [--json benchmarks/results/tune_defaults.json] [--quick]

The study is data/tune_defaults.toml: its training scenes (the Dragon, the courtyard, the room),
held-out scenes, space and reference settings. Every view's configuration is reset to the current
HBAOParams defaults at its radius, so "default" below means those defaults. For each image size:

1. One study per training scene (journal storage under ``--out``, so a killed run resumes),
   answered for every ``--budgets`` time budget and for the default's own time ("equal time"):
   the chosen configuration, its training cost and error, and on the scene's held-out cameras
   (``holdout_orbit`` other cameras from camera_orbit) its cost and error against the default's.
2. One study across all training scenes over HBAO's own knobs (the estimator stays "hbao": these
   are its defaults), answered at the default's mean time: the candidate defaults, scored on the
   held-out scenes and one other camera of each training scene. Where they beat the default there
   (error lower by more than tune.HOLDOUT_TOLERANCE at no more than TIME_TOLERANCE more time), the
   JSON's ``proposal`` lists the HBAOParams fields to change; the change to HBAOParams and its
   docstring is made by hand, from it.

Each study runs trials for its ``--*-seconds`` (at most ``--trials``), so the whole run is sized to
a time; one Evaluator scores everything, so each view's references are traced once per weighting
(and kept under ``--out``) and a configuration measured once per view. Times are the AO pass plus
the blur (plus what scene knowledge adds to the rasteriser) from CUDA events; on the CPU wall
clock, labelled so, and only good for checking that the script runs (``--quick``: a tiny size,
few reference rays and trials). Writes one JSON: device, driver, Warp version, commit, every
study's summary and the table it prints.
"""

from __future__ import annotations

import os
import sys
import time
from dataclasses import replace
from pathlib import Path

from benchmarks.common import BenchmarkParser, describe_device, parse_size, pick_device, print_table, provenance, \
    write_json

ROOT = Path(__file__).resolve().parents[1]
DEFAULT_CONFIG = ROOT / "data" / "tune_defaults.toml"
# A proposed default may take this much more time than the current one on held-out views and
# still count as "at equal time" (CUDA-event medians of one configuration vary by about this much).
TIME_TOLERANCE = 0.05
QUICK = {"size": (40, 30), "reference_samples": 16, "repeats": 3, "warmup": 1, "trials": 6}


def study_views(config: Path, script: str):
    """``(settings, training views, held-out scenes)`` of the study ``config`` (its [tune] table
    less the views), or None after one line naming ``script`` and the problem on stderr."""
    from hbao_warp.tune import load_tune_config, resolve_views

    try:
        kwargs = load_tune_config(config)
        train = resolve_views(kwargs.pop("views"), config.parent)
        held = resolve_views(kwargs.pop("holdout"), config.parent, "holdout") if "holdout" in kwargs else []
    except (ValueError, OSError) as exc:
        print(f"{script}: {exc}", file=sys.stderr)
        return None
    return kwargs, train, held


def _at_defaults(views, size, TuneView, HBAOParams):
    """The views at ``size`` with the current HBAOParams defaults at their own radius."""
    out = []
    for v in views:
        s = v.scene
        camera = replace(s.camera, width=size[0], height=size[1])
        out.append(TuneView(replace(s, camera=camera, params=HBAOParams(radius=s.params.radius)), v.scene_table))
    return out


def _mean(rows, key):
    return sum(r[key] for r in rows) / len(rows) if rows else None


def _summary(result) -> dict:
    chosen = result.chosen
    holdout = {}
    for r in result.holdout:
        holdout.setdefault(r["config"], []).append({k: r[k] for k in ("view", "cost", "error")})
    return {
        "goal": result.goal, "clock": result.clock, "message": result.message, "trials": len(result.trials),
        "chosen": None if chosen is None else {k: chosen[k] for k in ("number", "cost", "error", "label", "knobs")},
        "default": {k: result.default[k] for k in ("cost", "error")},
        "pareto": [{k: r[k] for k in ("number", "cost", "error", "label")} for r in result.pareto],
        "holdout": holdout,
        "holdout_mean": {c: {"cost": _mean(rs, "cost"), "error": _mean(rs, "error")} for c, rs in holdout.items()},
        "generalises": result.generalises, "note": result.note,
    }


def _row(size, scene, goal, summary) -> dict:
    chosen, default, held = summary["chosen"], summary["default"], summary["holdout_mean"]
    row = {"size": size, "scene": scene, "goal": goal, "trials": summary["trials"],
           "default_ms": default["cost"], "default_err": default["error"]}
    if chosen is None:
        row["chosen"] = "none meets it (the JSON's message names the closest)"
        return row
    row.update(chosen=chosen["label"], tuned_ms=chosen["cost"], tuned_err=chosen["error"])
    if "chosen" in held:
        row.update(held_tuned_ms=held["chosen"]["cost"], held_tuned_err=held["chosen"]["error"],
                   held_default_ms=held["default"]["cost"], held_default_err=held["default"]["error"],
                   generalises=summary["generalises"])
    return row


def proposal(across: dict, defaults, device: str = "") -> dict:
    """What the across-scenes study proposes for HBAOParams: the fields whose chosen value differs
    from the current default, and whether it beats the default on the held-out views at equal time."""
    from hbao_warp.tune import HOLDOUT_TOLERANCE

    chosen = across["chosen"]
    if chosen is None:
        return {"changes": {}, "beats_default_on_holdout": False, "why": across["message"]}
    changes = {k: {"from": getattr(defaults, k), "to": v} for k, v in chosen["knobs"].items()
               if v != getattr(defaults, k)}
    held = across["holdout_mean"]
    if "chosen" not in held:
        return {"changes": changes, "beats_default_on_holdout": False, "why": across["note"]}
    c, d = held["chosen"], held["default"]
    beats = c["error"] < d["error"] * (1.0 - HOLDOUT_TOLERANCE) and c["cost"] <= d["cost"] * (1.0 + TIME_TOLERANCE)
    why = (f"held out: error {c['error']:.4g} against the default's {d['error']:.4g}, "
           f"{c['cost']:.4g} ms against {d['cost']:.4g} ms")
    # The line of HBAOParams' docstring that says why, for each field changed.
    docstring = {k: (f"{k}: {v['from']!r} before; {v['to']!r} is more accurate at equal time on held-out views "
                     f"(mean rmse_corrected {c['error']:.3g} against {d['error']:.3g}, {device})")
                 for k, v in changes.items()} if beats else {}
    return {"changes": changes if beats else {}, "candidate": changes, "beats_default_on_holdout": beats, "why": why,
            "docstring": docstring}


def main(argv=None) -> int:
    ap = BenchmarkParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("config", nargs="?", type=Path, default=DEFAULT_CONFIG,
                    help="the study (default data/tune_defaults.toml)")
    ap.add_argument("--data-dir", type=Path, default=None,
                    help="folder holding stanford/ (sets HBAO_WARP_DATA for the study's meshes)")
    ap.add_argument("--device", default=None, help="Warp device (default: cuda:0 if present, else cpu)")
    ap.add_argument("--size", type=parse_size, action="append", help="image size, repeatable (default 800x600)")
    ap.add_argument("--budgets", type=float, nargs="+", default=[0.1, 0.2, 0.5], help="time budgets in ms")
    ap.add_argument("--study-seconds", type=float, default=20.0, help="seconds of trials for each scene's study")
    ap.add_argument("--across-seconds", type=float, default=30.0, help="seconds of trials for the study across scenes")
    ap.add_argument("--trials", type=int, default=None, help="at most this many trials a study (default: the file's)")
    ap.add_argument("--out", type=Path, default=Path("out/tune_defaults"), help="folder of the studies' storage")
    ap.add_argument("--json", type=Path, default=None, help="write the results here")
    ap.add_argument("--quick", action="store_true",
                    help=f"check that it runs: {QUICK['size'][0]}x{QUICK['size'][1]}, few reference rays and trials")
    args = ap.parse_args(argv)
    for name in ("study_seconds", "across_seconds"):
        if not getattr(args, name) > 0:
            ap.error(f"--{name.replace('_', '-')} must be a positive number of seconds")
    if any(not b > 0 for b in args.budgets):
        ap.error("--budgets must be positive numbers of milliseconds")
    if args.trials is not None and args.trials < 1:
        ap.error("--trials must be an integer >= 1")
    if args.data_dir is not None:
        os.environ["HBAO_WARP_DATA"] = str(args.data_dir.resolve())

    from hbao_warp.params import HBAOParams
    from hbao_warp.tune import DEFAULT_SPACE, Evaluator, TuneView, tune

    dev = pick_device(args.device)
    device_line = describe_device(dev)
    print(f"device: {device_line}", flush=True)
    study = study_views(args.config, "tune_defaults")
    if study is None:
        return 2
    kwargs, train_all, held_scenes = study
    space = kwargs.pop("space", None)
    orbit = kwargs.pop("holdout_orbit", 2)
    degrees = kwargs.pop("orbit_degrees", 15.0)
    trials = args.trials if args.trials is not None else kwargs.pop("trials", 200)
    settings = {k: kwargs[k] for k in ("repeats", "warmup", "reference_samples", "reference_stderr", "reference_seed")
                if k in kwargs}
    if args.quick:
        settings.update(repeats=QUICK["repeats"], warmup=QUICK["warmup"], reference_samples=QUICK["reference_samples"])
        trials = min(trials, QUICK["trials"])
    sizes = args.size or ([QUICK["size"]] if args.quick else [(800, 600)])
    out = args.out
    evaluator = Evaluator(device=dev.alias, cost="time", reference_cache=out / "reference_cache", **settings)
    # HBAO's defaults are HBAO's: the study across scenes keeps the estimator.
    across_space = dict(space if space is not None else DEFAULT_SPACE, estimator="hbao")
    common = dict(space=space, trials=trials, evaluator=evaluator, progress=False, seed=kwargs.get("seed", 0))
    report = {"device": device_line, **provenance(), "config": str(args.config), "cost": "ms of the AO pass and the blur",
              "clock": evaluator.clock, "sizes": [f"{w}x{h}" for w, h in sizes], "budgets_ms": args.budgets,
              "study_seconds": args.study_seconds, "across_seconds": args.across_seconds, "max_trials": trials,
              "reference": settings, "per_scene": {}, "across": {}, "proposal": {}, "table": []}
    started = time.perf_counter()

    for size in sizes:
        tag = f"{size[0]}x{size[1]}"
        train = _at_defaults(train_all, size, TuneView, HBAOParams)
        held = _at_defaults(held_scenes, size, TuneView, HBAOParams)
        for view in train:
            storage = out / tag / f"{view.name}.journal"
            study = dict(common, storage=storage, holdout_orbit=orbit, orbit_degrees=degrees, holdout_rivals=2)
            t0 = time.perf_counter()
            # The first call runs the trials; the others answer other goals from the same study.
            first = tune([view], budget_ms=args.budgets[0], time_limit_s=args.study_seconds, out=out / tag / view.name,
                         **study)
            answer = dict(study, trials=1)
            runs = {f"budget {args.budgets[0]:g} ms": _summary(first)}
            for b in args.budgets[1:]:
                runs[f"budget {b:g} ms"] = _summary(tune([view], budget_ms=b, **answer))
            runs["equal time"] = _summary(tune([view], budget_ms=first.default["cost"], **answer))
            report["per_scene"].setdefault(tag, {})[view.name] = runs
            for goal, summary in runs.items():
                report["table"].append(_row(tag, view.name, goal, summary))
            print(f"{tag} {view.name}: {len(first.trials)} trials, {time.perf_counter() - t0:.1f} s", flush=True)
            write_json(args.json, report)  # what is done so far survives a run cut short

        t0 = time.perf_counter()
        storage = out / tag / "across.journal"
        study = dict(common, space=across_space, storage=storage)
        # The trials first (their goal does not matter: the study is the same); then the answer at the
        # default's mean time, scored on the held-out views.
        first = tune(train, budget_ms=args.budgets[0], time_limit_s=args.across_seconds, **study)
        across = _summary(tune(train, budget_ms=first.default["cost"], out=out / tag / "across", holdout=held or None,
                               holdout_orbit=1, orbit_degrees=degrees, holdout_rivals=2, **dict(study, trials=1)))
        report["across"][tag] = across
        report["proposal"][tag] = proposal(across, HBAOParams(), f"{tag}, {dev.name if dev.is_cuda else 'CPU'}")
        report["table"].append(_row(tag, "across", "equal time", across))
        print(f"{tag} across scenes: {len(first.trials)} trials, {time.perf_counter() - t0:.1f} s", flush=True)

    report["seconds"] = time.perf_counter() - started
    columns = ["size", "scene", "goal", "trials", "chosen", "tuned_ms", "tuned_err", "default_ms", "default_err",
               "held_tuned_ms", "held_tuned_err", "held_default_ms", "held_default_err", "generalises"]
    print_table(f"tuned against default ({evaluator.clock}; errors: rmse_corrected of the blurred AO; held: "
                "held-out views)", report["table"], columns)
    for tag, p in report["proposal"].items():
        change = ", ".join(f"{k} {v['from']!r} -> {v['to']!r}" for k, v in p["changes"].items()) or "no change"
        print(f"\ndefaults at {tag}: {change} ({p['why']})")
    write_json(args.json, report)
    if args.json is not None:
        print(f"wrote {args.json}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
