"""Register caps of the generated exact kernels, timed against each other in one run.

    python -m benchmarks.register_caps [DATA_DIR] [--caps none,64,48] [--estimators horizon,split]
                                       [--sizes 800x600,3840x2160] [--json caps.json]

A cap trades resident warps, which hide the gathers' latency, against spilled registers: which
wins depends on the kernel and the image, so it is measured, not guessed. For each built-in
estimator named, the generated kernel is compiled at every cap (``none``: the compiler's choice)
and timed on the Dragon (or ``--scene``) at each size and at 8x8 and 16x16 (CUDA events after
warm-up, the median), the images checked equal bit for bit (a cap cannot change them). The
cap chosen per estimator is the one with the lowest geometric mean of its time ratios to the
uncapped kernel, where that mean is at least ``--min-gain`` below 1 and no case is slower than
``--max-loss``; else none. ``--json`` writes the rows and the choice, which is what
:data:`hbao_warp.ao.tuning.GENERATED_REGISTERS` holds.
"""

from __future__ import annotations

import math

import numpy as np
import warp as wp

from benchmarks.common import (base_parser, benchmark_camera, describe_device, load_benchmark_scene, parse_caps,
                               parse_sizes, pick_device, print_table, record, write_json)
from hbao_warp import HBAOParams, rasterize
from hbao_warp.ao import AOPlan, make_kernel
from hbao_warp.ao.estimators import BUILTIN
from hbao_warp.timing import time_gpu

CONFIGS = ((8, 8), (16, 16))


def params_of(name: str, directions: int, steps: int) -> HBAOParams:
    """HBAO's two formulations with one normal ray, as benchmarks.perf times them; the others as they are."""
    base = HBAOParams(directions=directions, steps=steps)
    if name in ("horizon", "split"):
        return base.replace(estimator="hbao", formulation=name, normal_rays=1)
    return base.replace(estimator=name)


def choose(rows: list[dict], caps: list, min_gain: float, max_loss: float) -> dict:
    """``{estimator: cap or None}`` by the rule of the module docstring."""
    chosen = {}
    for name in dict.fromkeys(r["estimator"] for r in rows):
        mine = [r for r in rows if r["estimator"] == name]
        best, best_mean = None, 1.0 - min_gain
        for cap in caps:
            if cap is None:
                continue
            ratios = [r["ratio"] for r in mine if r["cap"] == cap]
            if not ratios or max(ratios) > 1.0 + max_loss:
                continue
            mean = math.exp(sum(math.log(x) for x in ratios) / len(ratios))
            if mean <= best_mean:
                best, best_mean = cap, mean
        chosen[name] = best
    return chosen


def main():
    p = base_parser(__doc__)
    p.add_argument("--caps", type=parse_caps, default=[None, 64, 56, 48], help="register caps, none = uncapped")
    p.add_argument("--estimators", default="horizon,split", help="built-in estimators, comma-separated")
    p.add_argument("--sizes", type=parse_sizes, default=[(800, 600), (3840, 2160)])
    p.add_argument("--min-gain", type=float, default=0.02, help="least geometric-mean gain that picks a cap")
    p.add_argument("--max-loss", type=float, default=0.01, help="most any case may lose under the chosen cap")
    args = p.parse_args()
    names = [n.strip() for n in args.estimators.split(",")]
    for name in names:
        if name not in BUILTIN or BUILTIN[name].march not in ("screen", "custom"):
            p.error(f"argument --estimators: {name!r} is not a built-in estimator ({', '.join(BUILTIN)})")
    caps = list(dict.fromkeys([None, *args.caps]))
    dev = pick_device(args.device)
    print(describe_device(dev))
    subject, scene = load_benchmark_scene(args)
    rows = []
    for width, height in args.sizes:
        g = rasterize(scene, benchmark_camera(args, scene, width, height), device=dev)
        for name in names:
            for d, s in CONFIGS:
                plan = AOPlan(g, params_of(name, d, s), device=dev)
                base_ms, base_image = None, None
                for cap in caps:
                    plan.inner.kernel = make_kernel(BUILTIN[name], max_registers=cap)
                    image = plan.run().numpy().copy()
                    if base_image is None:
                        base_image = image
                    elif not np.array_equal(image, base_image):
                        raise SystemExit(f"{name} at cap {cap} changed the image: a cap must not")
                    ms = time_gpu(plan.run, dev, warmup=args.warmup, repeats=args.repeats)["median_ms"]
                    base_ms = ms if cap is None else base_ms
                    rows.append({"estimator": name, "size": f"{width}x{height}", "config": f"{d}x{s}",
                                 "cap": cap, "ms": ms, "ratio": ms / base_ms})
    print_table(f"generated kernels at register caps, {subject}", rows,
                ["estimator", "size", "config", "cap", "ms", "ratio"])
    chosen = choose(rows, caps, args.min_gain, args.max_loss)
    print("chosen:", chosen)
    if args.json:
        write_json(args.json, record(dev, describe_device(dev), subject=subject, rows=rows, chosen=chosen,
                                     rule={"min_gain": args.min_gain, "max_loss": args.max_loss}))


if __name__ == "__main__":
    main()
