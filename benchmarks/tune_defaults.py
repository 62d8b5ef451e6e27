"""Retune HBAOParams' defaults: tuned against default at equal time, on held-out views.

    python -m benchmarks.tune_defaults data/tune_defaults.toml --device cuda:0 [--size 800x600 --size 1920x1080]
        [--budgets 0.1 0.2 0.5] [--trials 200] [--workers N] [--json benchmarks/results/tune_defaults.json]

The study is data/tune_defaults.toml: its training scenes (the Dragon, the courtyard, the room),
held-out scenes and cameras, space and reference settings. Every view's configuration is reset to
the current HBAOParams defaults at its radius, so "default" below means those defaults. For each
image size the script runs

1. one study per training scene (journal storage under the output folder, so a killed run
   resumes), answered for every ``--budgets`` time budget and for the default's own time (equal
   time): the chosen configuration, its training error, and on the scene's held-out cameras its
   error against the default's;
2. one study across all training scenes at the default's mean time: the candidate new defaults.
   It is scored on the held-out scenes and cameras; where it beats the default there, at equal
   time, it is the proposal (the change to HBAOParams and its docstring is made by hand, from the
   JSON).

Times are the AO pass plus the blur from CUDA events (on the CPU wall clock, labelled so, and only
good for checking that the script runs). Writes one JSON with every study's summary.
"""

import argparse
import json
import sys
from dataclasses import replace
from pathlib import Path

from hbao_warp.params import HBAOParams
from hbao_warp.tune import TuneView, load_tune_config, resolve_views, tune


def _size(text):
    try:
        w, h = (int(x) for x in text.lower().split("x"))
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected WIDTHxHEIGHT, got {text!r}") from None
    if w < 1 or h < 1:
        raise argparse.ArgumentTypeError(f"width and height must be >= 1, got {text!r}")
    return w, h


def _at_defaults(views, size):
    """The views at ``size`` with the current HBAOParams defaults at their own radius."""
    out = []
    for v in views:
        s = v.scene
        camera = replace(s.camera, width=size[0], height=size[1])
        out.append(TuneView(replace(s, camera=camera, params=HBAOParams(radius=s.params.radius)), v.scene_table))
    return out


def _summary(result):
    chosen = result.chosen
    holdout = {}
    for r in result.holdout:
        holdout.setdefault(r["config"], []).append({k: r[k] for k in ("view", "cost", "error")})
    return {
        "goal": result.goal, "clock": result.clock, "message": result.message,
        "chosen": None if chosen is None else {k: chosen[k] for k in ("number", "cost", "error", "label", "knobs")},
        "default": {k: result.default[k] for k in ("cost", "error")},
        "pareto": [{k: r[k] for k in ("number", "cost", "error", "label")} for r in result.pareto],
        "holdout": holdout, "generalises": result.generalises, "note": result.note,
    }


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("config", help="the study (data/tune_defaults.toml)")
    ap.add_argument("--device", default=None)
    ap.add_argument("--size", type=_size, action="append", help="image size, repeatable (default 800x600 and 1920x1080)")
    ap.add_argument("--budgets", type=float, nargs="+", default=[0.1, 0.2, 0.5], help="time budgets in ms")
    ap.add_argument("--trials", type=int, help="trials a study (default: the study file's)")
    ap.add_argument("--workers", type=int, default=1, help="worker processes, one a GPU")
    ap.add_argument("--out", default="out/tune_defaults", help="folder of the studies' storage and outputs")
    ap.add_argument("--json", default="benchmarks/results/tune_defaults.json")
    args = ap.parse_args(argv)
    sizes = args.size or [(800, 600), (1920, 1080)]
    kwargs = load_tune_config(args.config)
    base_dir = Path(args.config).parent
    train_all = resolve_views(kwargs.pop("views"), base_dir)
    held_scenes = resolve_views(kwargs.pop("holdout"), base_dir, "holdout") if "holdout" in kwargs else []
    for k in ("out", "budget_ms", "target_rmse", "budget_samples", "storage"):
        kwargs.pop(k, None)
    if args.trials is not None:
        kwargs["trials"] = args.trials
    common = dict(kwargs, device=args.device, workers=args.workers)
    out = Path(args.out)
    report = {"config": str(args.config), "sizes": [f"{w}x{h}" for w, h in sizes], "per_scene": {}, "across": {}}

    for size in sizes:
        tag = f"{size[0]}x{size[1]}"
        train = _at_defaults(train_all, size)
        held = _at_defaults(held_scenes, size)
        for view in train:
            storage = out / tag / f"{view.name}.journal"
            runs = {}
            # The first call runs the trials; the others answer other budgets from the same study.
            first = tune([view], budget_ms=args.budgets[0], storage=storage, out=out / tag / view.name, **common)
            runs[f"budget {args.budgets[0]:g} ms"] = _summary(first)
            for b in args.budgets[1:]:
                runs[f"budget {b:g} ms"] = _summary(tune([view], budget_ms=b, storage=storage, **common))
            equal = first.default["cost"]
            runs["equal time"] = _summary(tune([view], budget_ms=equal, storage=storage, **common))
            report["per_scene"].setdefault(tag, {})[view.name] = runs
            print(f"{tag} {view.name}: default {first.default['cost']:.4g} ms, error {first.default['error']:.4g}; "
                  f"at equal time: {runs['equal time']['chosen']}", flush=True)
        # Across scenes, at the default's mean time: the candidate defaults, scored on held-out views.
        storage = out / tag / "across.journal"
        probe = tune(train, budget_ms=args.budgets[0], storage=storage, **common)  # runs the study's trials
        across = tune(train, budget_ms=probe.default["cost"], storage=storage, holdout=[v.scene for v in held] or None,
                      out=out / tag / "across", **common)
        report["across"][tag] = _summary(across)
        print(f"{tag} across scenes at equal time ({probe.default['cost']:.4g} ms): {across.chosen and across.chosen['label']}; "
              f"{across.note}", flush=True)

    path = Path(args.json)
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(f".{path.name}.tmp")
    try:
        tmp.write_text(json.dumps(report, indent=1, default=str))
        tmp.replace(path)
    finally:
        if tmp.exists():
            tmp.unlink()
    print(f"wrote {path}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
