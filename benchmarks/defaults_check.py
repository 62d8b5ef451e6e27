"""Candidate defaults of HBAOParams, each scored on the same views in one run: which parts of a
tuned proposal carry its gain.

    python -m benchmarks.defaults_check [data/tune_defaults.toml] --data-dir DATA [--json F] [--quick]

A tuning study proposes a set of changes together; a default may change only where the change
is measured on its own. Every candidate below is the current default with some of the changes,
scored with :class:`hbao_warp.tune.Evaluator` (the corrected RMSE of the blurred image against the
matched reference; the AO + blur time from CUDA events, plus what a guard band adds to the
rasteriser) on the study's training views, its held-out scenes, and one orbit camera of each
training view, at 800x600. The table gives each candidate's mean error and time over the
held-out views (scenes and orbits) and over all of them.
"""

from __future__ import annotations

import os
import sys
from pathlib import Path

from benchmarks.common import BenchmarkParser, describe_device, parse_size, pick_device, print_table, provenance, write_json
from benchmarks.tune_defaults import DEFAULT_CONFIG, _at_defaults, study_views

# name -> the changes to HBAOParams' defaults it makes.
CANDIDATES = {
    "default": {},
    "bias 0": {"angle_bias": 0.0},
    "no blur": {"blur_radius": 0},
    "bias 0, no blur": {"angle_bias": 0.0, "blur_radius": 0},
    "bias 0, 9x10": {"angle_bias": 0.0, "directions": 9, "steps": 10},
    "bias 0, 9x10, no blur": {"angle_bias": 0.0, "directions": 9, "steps": 10, "blur_radius": 0},
    "bias 0, 9x10, no blur, guard band 48": {"angle_bias": 0.0, "directions": 9, "steps": 10, "blur_radius": 0,
                                             "guard_band": 48},
}


def main(argv=None) -> int:
    ap = BenchmarkParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("config", nargs="?", type=Path, default=DEFAULT_CONFIG, help="the study's views")
    ap.add_argument("--data-dir", type=Path, default=None, help="folder holding stanford/")
    ap.add_argument("--device", default=None, help="Warp device (default: cuda:0 if present, else cpu)")
    ap.add_argument("--size", type=parse_size, default=(800, 600))
    ap.add_argument("--json", type=Path, default=None)
    ap.add_argument("--quick", action="store_true", help="check that it runs: 64x48, 16 reference rays")
    args = ap.parse_args(argv)
    if args.data_dir is not None:
        os.environ["HBAO_WARP_DATA"] = str(args.data_dir.resolve())

    from hbao_warp.params import HBAOParams
    from hbao_warp.tune import Evaluator, TuneView, orbit_views, params_for

    dev = pick_device(args.device)
    device_line = describe_device(dev)
    print(f"device: {device_line}", flush=True)
    study = study_views(args.config, "defaults_check")
    if study is None:
        return 2
    kwargs, train, held_scenes = study
    size = (64, 48) if args.quick else args.size
    train = _at_defaults(train, size, TuneView, HBAOParams)
    held = _at_defaults(held_scenes, size, TuneView, HBAOParams) + orbit_views(train, 1, kwargs.get("orbit_degrees", 15.0))
    settings = {k: kwargs[k] for k in ("repeats", "warmup", "reference_samples", "reference_seed") if k in kwargs}
    if args.quick:
        settings.update(repeats=5, warmup=1, reference_samples=16)
    evaluator = Evaluator(device=dev.alias, cost="time", **settings)
    rows = []
    for name, changes in CANDIDATES.items():
        scores = {}
        for group, views in (("train", train), ("held", held)):
            scores[group] = [evaluator.evaluate(v, params_for(v, changes)) for v in views]
        every = scores["train"] + scores["held"]
        mean = lambda rs, key: sum(r[key] for r in rs) / len(rs)  # noqa: E731
        rows.append({"candidate": name, "changes": changes,
                     "held_err": mean(scores["held"], "error"), "held_ms": mean(scores["held"], "cost"),
                     "all_err": mean(every, "error"), "all_ms": mean(every, "cost"),
                     "views": {r["view"]: {"error": r["error"], "ms": r["cost"]} for r in every}})
        print(f"{name}: held-out error {rows[-1]['held_err']:.4f} at {rows[-1]['held_ms']:.3f} ms", flush=True)
    print_table(f"candidate defaults at {size[0]}x{size[1]} ({evaluator.clock}; error: rmse_corrected of the "
                f"blurred AO; held: {', '.join(v.name for v in held)})", rows,
                ["candidate", "held_err", "held_ms", "all_err", "all_ms"])
    write_json(args.json, {"device": device_line, **provenance(dev), "config": str(args.config),
                           "size": f"{size[0]}x{size[1]}", "clock": evaluator.clock, "reference": settings,
                           "views": {"train": [v.name for v in train], "held": [v.name for v in held]}, "rows": rows})
    return 0


if __name__ == "__main__":
    sys.exit(main())
