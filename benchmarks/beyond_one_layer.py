"""Beyond one depth layer: where the screen-space error comes from, and what the estimators that
read more of the scene buy, on the Dragon at 800x600 and the room at 1920x1080.

    python -m benchmarks.beyond_one_layer [DATA_DIR] --json PATH [--figure PNG] [--quick]
    python -m benchmarks.beyond_one_layer --scene courtyard --quick     # no data folder needed

For each view:

* the ladder of oracles (:func:`hbao_warp.oracles.oracle_ladder`): the error of 8x8 "horizon"
  split into sampling, estimator, guard band, hidden layers and the rest, RMSE and bias;
* a Pareto front: GPU time of AO and blur (CUDA events after warm-up, median over ``--repeats``;
  the wall clock on the CPU) against the error of the blurred image, scored against the
  reference of the estimator's own weighting and attenuation (one reference per pair, traced
  once). RMSE with the reference's own noise taken out (``rmse_corrected``), the raw RMSE and
  the bias. The one-layer estimators beside the new ones: ``horizon_layers`` and
  ``bitmask_layers`` over depth layers, guard bands on and off, and the hybrid (fallback rays in
  the mesh) where this version has it;
* the issue's goals: the Dragon, radius a quarter of its width, RMSE <= 0.035 within 0.5 ms of AO
  and blur; the room, |bias| <= 0.03 and RMSE <= 0.06 within 1.5 ms. For each, the best row
  within the time, whether the goal is met, and the stages' times of the rows that come closest.

``--figure`` writes the Dragon's signed error maps: the most accurate row that reads more than one
layer (within the Dragon's time budget where one there beats every one-layer row, else at any time),
against the best one-layer row at no more than its time. The JSON names the
device, its driver, the Warp version and the commit, and is rewritten after every view, so a run
stopped early keeps what it measured. ``--quick`` is a small run that checks the script end to end
(tiny images, few rays, a few rows).
"""

from __future__ import annotations

import math
import time

import numpy as np

from benchmarks.common import base_parser, describe_device, fail, mesh_path, pick_device, print_table, record, write_json

# The goals: time budget of AO + blur (ms), the RMSE bound, and a bound on |bias| (None: none).
GOALS = {"dragon": {"ms": 0.5, "rmse": 0.035, "bias": None},
         "room": {"ms": 1.5, "rmse": 0.06, "bias": 0.03}}
SIZES = {"dragon": (800, 600), "room": (1920, 1080)}
QUICK_SIZES = {"dragon": (48, 36), "room": (64, 36)}
NEW_ESTIMATORS = ("horizon_layers", "bitmask_layers")


def configurations(quick: bool, hybrid: bool) -> list[dict]:
    """The rows of the Pareto front, as HBAOParams changes (radius and blur from the base)."""
    rows = [
        {"directions": 4, "steps": 4},
        {"directions": 8, "steps": 8},
        {"directions": 12, "steps": 12},
        {"directions": 8, "steps": 8, "guard_band": 0.1},
        {"estimator": "gtao", "directions": 4, "steps": 8, "attenuation": "none"},
        {"estimator": "bitmask", "directions": 4, "steps": 8},
        {"estimator": "bitmask_layers", "layers": 2, "directions": 4, "steps": 6},
        {"estimator": "bitmask_layers", "layers": 2, "directions": 4, "steps": 8, "guard_band": 0.1},
        {"estimator": "bitmask_layers", "layers": 3, "directions": 8, "steps": 8, "guard_band": 0.1},
        {"estimator": "horizon_layers", "layers": 2, "directions": 4, "steps": 6},
        {"estimator": "horizon_layers", "layers": 2, "directions": 8, "steps": 8},
        {"estimator": "horizon_layers", "layers": 2, "directions": 8, "steps": 8, "guard_band": 0.1},
        {"estimator": "horizon_layers", "layers": 3, "directions": 12, "steps": 8, "guard_band": 0.1},
    ]
    if hybrid:
        rows += [
            {"directions": 8, "steps": 8, "guard_band": 0.1, "fallback_rays": 2},
            {"estimator": "horizon_layers", "layers": 2, "directions": 8, "steps": 8, "guard_band": 0.1,
             "fallback_rays": 2},
        ]
    if quick:
        keep = [0, 3, 5, 6, 9] + ([len(rows) - 1] if hybrid else [])
        rows = [rows[k] for k in keep]
    return rows


def label(params) -> str:
    """A row's short name: estimator, directions x steps, then the scene knowledge it reads."""
    name = params.formulation if params.estimator == "hbao" else params.estimator
    text = f"{name} {params.directions}x{params.steps}"
    if params.layers > 1:
        text += f" L{params.layers}"
    if params.guard_band:
        text += f" gb{params.guard_band:g}"
    if getattr(params, "fallback_rays", 0):
        text += f" fb{params.fallback_rays}"
    return text


def one_layer(params) -> bool:
    """Whether a row knows only the viewport's one depth layer (the toolkit before this issue)."""
    return params.layers == 1 and not params.guard_band and not getattr(params, "fallback_rays", 0)


def measure_view(name, scene, camera, base, rows_wanted, dev, args) -> dict:
    from hbao_warp import metrics
    from hbao_warp.oracles import oracle_ladder
    from hbao_warp.params import reference_settings
    from hbao_warp.pipeline import Frame
    from hbao_warp.reference import reference_ao
    from hbao_warp.timing import time_gpu

    radius = base.resolve_radius(scene.width)
    base = base.replace(radius=radius)
    references, rows, images = {}, [], {}
    started = time.perf_counter()
    for changes in rows_wanted:
        try:
            params = base.replace(**changes)
        except ValueError as exc:
            rows.append({"config": str(changes), "error": str(exc)})
            continue
        row = {"config": label(params), "estimator": params.estimator, "directions": params.directions,
               "steps": params.steps, "layers": params.layers, "guard_band": params.guard_band,
               "fallback_rays": getattr(params, "fallback_rays", 0), "one_layer": one_layer(params)}
        try:
            frame = Frame(scene, camera, params, device=dev)
            settings = reference_settings(params.estimator, params, params.sector_weighting)
            key = (settings["weighting"], settings["attenuation"])
            if key not in references:
                t0 = time.perf_counter()
                references[key] = reference_ao(scene, camera, radius=radius, samples=args.reference_samples,
                                               gbuffer=frame.gbuffer if not frame.gbuffer.margin else None,
                                               device=dev, **settings)
                row["reference_s"] = time.perf_counter() - t0
            ref = references[key]
            frame.stage_ao()
            frame.stage_blur()
            raw, blurred = frame.raw.numpy(), frame.blurred.numpy()
            mask = frame.gbuffer.mask.numpy().astype(bool) & np.asarray(ref.mask, bool)
            ms_ao = time_gpu(frame.stage_ao, dev, warmup=args.warmup, repeats=args.repeats)
            ms_blur = time_gpu(frame.stage_blur, dev, warmup=args.warmup, repeats=args.repeats)
            scores = metrics.compare(blurred, ref.visibility, mask, ref_stderr=ref.stderr)
            raw_scores = metrics.compare(raw, ref.visibility, mask, ref_stderr=ref.stderr)
            row.update({
                "ms_ao": ms_ao["median_ms"], "ms_blur": ms_blur["median_ms"],
                "ms_total": ms_ao["median_ms"] + ms_blur["median_ms"], "clock": ms_ao["clock"],
                "rmse": scores["rmse_corrected"], "rmse_uncorrected": scores["rmse"], "bias": scores["bias"],
                "rmse_raw": raw_scores["rmse_corrected"], "weighting": settings["weighting"],
                "attenuation": settings["attenuation"],
            })
            images[row["config"]] = (blurred, np.asarray(ref.visibility), mask)
        except Exception as exc:  # one row that cannot run (a knob this version lacks) must not stop the run
            row["error"] = f"{type(exc).__name__}: {exc}"
        rows.append(row)
    out = {"view": name, "scene": scene.name, "triangles": int(scene.num_triangles), "width": camera.width,
           "height": camera.height, "radius": radius, "radius_fraction": radius / scene.width,
           "reference_samples": args.reference_samples,
           "references": {f"{w}/{a}": {"samples": int(r.samples), "stderr_mean": float(np.mean(r.stderr[r.mask]))}
                          for (w, a), r in references.items()},
           "rows": rows, "pareto": pareto_labels(rows), "pareto_s": time.perf_counter() - started}
    if args.ladder_samples > 0:
        t0 = time.perf_counter()
        ladder = oracle_ladder(scene, camera, base.replace(directions=8, steps=8), samples=args.ladder_samples,
                               device=dev)
        out["ladder"] = {"estimator": "horizon 8x8", "samples": ladder.samples, "margin": ladder.margin,
                         "layers": ladder.layers, "rmse": ladder.parts("rmse"), "bias": ladder.parts("bias"),
                         "errors": ladder.errors(), "elapsed_ms": ladder.elapsed_ms}
        out["ladder_s"] = time.perf_counter() - t0
    goal = GOALS.get(name)
    if goal is not None:
        out["goal"] = check_goal(rows, goal)
    return out, images


def _scored(rows):
    return [r for r in rows if "error" not in r and math.isfinite(r.get("rmse", math.nan))]


def pareto_labels(rows) -> list[str]:
    """The rows no other beats on both time and RMSE, by time."""
    front, best = [], math.inf
    for r in sorted(_scored(rows), key=lambda r: (r["ms_total"], r["rmse"])):
        if r["rmse"] < best:
            front.append(r["config"])
            best = r["rmse"]
    return front


def check_goal(rows, goal) -> dict:
    """The best row within the goal's time, whether it meets the goal, and the rows that come closest."""
    scored = _scored(rows)

    def meets(r):
        return r["rmse"] <= goal["rmse"] and (goal["bias"] is None or abs(r["bias"]) <= goal["bias"])

    within = [r for r in scored if r["ms_total"] <= goal["ms"]]
    best_within = min(within, key=lambda r: r["rmse"], default=None)
    meeting = [r for r in scored if meets(r)]
    fastest_meeting = min(meeting, key=lambda r: r["ms_total"], default=None)
    best = min(scored, key=lambda r: r["rmse"], default=None)
    stages = ("config", "ms_ao", "ms_blur", "ms_total", "rmse", "bias")
    report = {"ms": goal["ms"], "rmse": goal["rmse"], "bias": goal["bias"],
              "met": any(meets(r) for r in within),
              "best_within": None if best_within is None else {k: best_within[k] for k in stages},
              "fastest_meeting": None if fastest_meeting is None else {k: fastest_meeting[k] for k in stages},
              "most_accurate": None if best is None else {k: best[k] for k in stages}}
    return report


def error_figure(view, images, path, budget_ms: float) -> str | None:
    """The Dragon's signed error maps: the most accurate new row within ``budget_ms`` where it
    beats every one-layer row (else the most accurate new row at any time: a guard band that
    changes nothing is no picture of what knowledge of the scene buys), against the best one-layer
    row at no more than its time (else the fastest one-layer row)."""
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.figure import Figure

    from hbao_warp.io import atomic_path

    scored = [r for r in _scored(view["rows"]) if r["config"] in images]
    old = [r for r in scored if r["one_layer"]]
    new = [r for r in scored if not r["one_layer"]]
    if not old or not new:
        return None
    in_budget = [r for r in new if r["ms_total"] <= budget_ms]
    best_old = min(r["rmse"] for r in old)
    second = min(in_budget, key=lambda r: r["rmse"]) if in_budget else None
    if second is None or second["rmse"] >= best_old - 0.005:
        second = min(new, key=lambda r: r["rmse"])
    same_time = [r for r in old if r["ms_total"] <= second["ms_total"]]
    first = min(same_time, key=lambda r: r["rmse"]) if same_time else min(old, key=lambda r: r["ms_total"])
    h, w = images[first["config"]][2].shape
    fig = Figure(figsize=(2 * 4.2 + 0.8, 4.2 * h / w + 0.7), layout="constrained")
    FigureCanvasAgg(fig)
    axes = fig.subplots(1, 2)
    import matplotlib

    cmap = matplotlib.colormaps["RdBu_r"].with_extremes(bad="0.55")
    shown = None
    for ax, row in zip(axes, (first, second)):
        ao, ref, mask = images[row["config"]]
        shown = ax.imshow(np.ma.masked_where(~mask, ao - ref), cmap=cmap, vmin=-0.3, vmax=0.3, interpolation="nearest")
        ax.set_title(f"{row['config']}: {row['ms_total']:.3g} ms, RMSE {row['rmse']:.3f}", fontsize=9)
        ax.set_xticks([])
        ax.set_yticks([])
    fig.colorbar(shown, ax=list(axes), shrink=0.85, label="visibility - reference")
    fig.suptitle(f"{view['scene']} {view['width']}x{view['height']}: one depth layer against the best new estimator",
                 fontsize=10)
    with atomic_path(path) as tmp:
        fig.savefig(tmp, dpi=150, format="png")
    return f"{first['config']} vs {second['config']}"


def main():
    p = base_parser(__doc__)
    p.add_argument("--quick", action="store_true", help="tiny images, few rays and rows: checks the script end to end")
    p.add_argument("--figure", default=None, help="write the Dragon's error maps (PNG) here")
    p.add_argument("--reference-samples", type=int, default=None,
                   help="rays a pixel of each reference (default 256; 16 with --quick)")
    p.add_argument("--ladder-samples", type=int, default=None,
                   help="rays a pixel of each rung of the ladder, 0: no ladder (default 32; 8 with --quick)")
    p.set_defaults(repeats=None, warmup=None)
    args = p.parse_args()
    quick = args.quick
    args.reference_samples = args.reference_samples or (16 if quick else 256)
    args.ladder_samples = (8 if quick else 32) if args.ladder_samples is None else args.ladder_samples
    if args.reference_samples < 1 or args.ladder_samples < 0:
        fail("--reference-samples must be >= 1 and --ladder-samples >= 0")
    dev = pick_device(args.device)
    args.repeats = args.repeats or (3 if quick or not dev.is_cuda else 30)
    args.warmup = args.warmup if args.warmup is not None else (1 if quick or not dev.is_cuda else 5)

    from hbao_warp import HBAOParams
    from hbao_warp.camera import Camera
    from hbao_warp.scene import builtin_camera, builtin_scene, load_scene

    from benchmarks.common import DRAGON_VIEW

    if args.scene is not None:
        dragon = builtin_scene(args.scene)
        dragon_camera = lambda w, h: builtin_camera(args.scene, w, h)  # noqa: E731
    else:
        dragon = load_scene(mesh_path(args, args.mesh))
        dragon_camera = lambda w, h: Camera.frame(dragon, w, h, direction=DRAGON_VIEW)  # noqa: E731
    room = builtin_scene("room")
    hybrid = "fallback_rays" in HBAOParams.__dataclass_fields__
    rows = configurations(quick, hybrid)
    sizes = QUICK_SIZES if quick else SIZES
    payload = {**record(dev, describe_device(dev)), "quick": quick, "repeats": args.repeats,
               "warmup": args.warmup, "hybrid": hybrid, "views": [], "complete": False}
    dragon_images = None
    started = time.perf_counter()
    for name, scene, camera_of in (("dragon", dragon, dragon_camera), ("room", room, lambda w, h: builtin_camera("room", w, h))):
        camera = camera_of(*sizes[name])
        view, images = measure_view(name, scene, camera, HBAOParams(), rows, dev, args)
        if name == "dragon":
            dragon_images = (view, images)
        payload["views"].append(view)
        payload["elapsed_s"] = time.perf_counter() - started
        write_json(args.json, payload)
        print(f"\n{name}: {scene.name} {camera.width}x{camera.height}, radius {view['radius']:.4g} "
              f"({view['radius_fraction']:.3g} of the width), references {view['references']}")
        print_table("AO + blur against the matched reference (rmse: reference noise removed)", view["rows"],
                    ["config", "ms_ao", "ms_blur", "ms_total", "rmse", "rmse_uncorrected", "bias", "rmse_raw", "error"])
        print(f"Pareto front: {', '.join(view['pareto'])}")
        if "ladder" in view:
            print(f"ladder (horizon 8x8, {view['ladder']['samples']} rays): rmse {fmt(view['ladder']['rmse'])}; "
                  f"bias {fmt(view['ladder']['bias'])}")
        if "goal" in view:
            print(f"goal {GOALS[name]}: {'met' if view['goal']['met'] else 'missed'}; best within the time: "
                  f"{view['goal']['best_within']}; fastest meeting it: {view['goal']['fastest_meeting']}")
    if args.figure and dragon_images is not None:
        payload["figure"] = error_figure(*dragon_images, args.figure, GOALS["dragon"]["ms"])
        print(f"wrote {args.figure}: {payload['figure']}")
    payload["complete"] = True
    payload["elapsed_s"] = time.perf_counter() - started
    write_json(args.json, payload)
    print(f"device: {payload['device_detail']}; {payload['elapsed_s']:.1f} s")


def fmt(parts: dict) -> str:
    return ", ".join(f"{k} {v:.3f}" for k, v in parts.items())


if __name__ == "__main__":
    main()
