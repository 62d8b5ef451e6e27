"""Previous-frame reuse against its target: over 8 frames of a moving camera, does temporal 4x4
("horizon", 4 directions x 4 steps) reach the single-frame error of 16x16?

    python -m benchmarks.temporal [DATA_DIR] [--device cuda:0] [--json F] [--size 800x600] [--frames 8] [--rays 512]
    python -m benchmarks.temporal DATA_DIR --quick --json temporal.json --commit HASH  # the table's run, fewer timings
    python -m benchmarks.temporal --device cpu --size 160x120 --rays 128              # a few minutes on a CPU
    python -m benchmarks.temporal --scene courtyard --size 160x120 --rays 128        # a built-in scene

The full Stanford Dragon (``--mesh``, or a builtin ``--scene``) seen by a camera that orbits
``--degrees`` a frame about the up axis through its target and dollies in by ``--dolly``
(relative) a frame, ending at the seed's view of the Dragon (the view of dragon.toml for the
Dragon, the builtin camera for a builtin scene). Radius a quarter of the scene's width, the
default estimator settings otherwise. For the last frame, and averaged over the last four, every
configuration is scored over the covered pixels against

* ``ref``: the ray-traced reference of that frame (same radius, falloff and uniform weighting;
  ``--rays`` stratified rays per pixel, its standard error reported), the product's ground truth;
* ``conv``: the converged screen-space answer of that frame (32 x 32, no jitter, no blur), what
  more samples of this estimator tend to;
* the row ``limit of 4-step frames``: the mean of 16 frames of 16 x 4 with their own noise, what
  averaging 4-step frames tends to however many there are; its error is the part of temporal 4x4's
  expected squared error that no reuse removes, so temporal 4x4 cannot reach a single 16x16 frame
  where this row does not;

each raw and blurred (the default cross-bilateral blur, radius 4, sharpness 40). Configurations:
temporal 4x4 with stratified (frame-shifted) noise, the default; temporal 4x4 with an independent
seed per frame; temporal 2x8 (the same 16 samples per pixel and frame as 4x4); and single frames
of 4x4, 8x8 and 16x16 (seed = frame index, the draw of the independent-noise frame). Two rows
bound what any estimate can score: ``converged 32x32`` (the screen-space answer against the
reference) and ``reference, blurred`` (the blur applied to the reference itself: what the blur
alone costs at this resolution). Times: the AO pass and the reprojection of one frame (median of
``--repeats`` after ``--warmup``, CUDA events on a GPU, wall clock on the CPU), and on CUDA the
temporal step replayed from a CUDA graph (``--quick``: 10 timed runs after 2, the scores
unchanged). Prints the target check and the table last. ``--json`` writes a results file of
record (benchmarks/tables.py reads its rows into the targets table): the device, its driver, the
Warp version, the commit and the command with the numbers.
"""

import numpy as np
import warp as wp

from benchmarks.common import (base_parser, benchmark_camera, describe_device, load_benchmark_scene, parse_size,
                               pick_device, print_table, record, write_json)
from hbao_warp import HBAOParams
from hbao_warp.timing import time_gpu
from hbao_warp.ao import AOPlan, hbao_raw
from hbao_warp.ao.temporal import TemporalAO
from hbao_warp.blur import bilateral_blur
from hbao_warp.raster import Rasterizer
from hbao_warp.reference import reference_ao
from hbao_warp.scene import camera_orbit

TEMPORAL = [  # name, directions, steps, noise
    ("temporal 4x4", 4, 4, "stratified"),
    ("temporal 4x4 independent", 4, 4, "independent"),
    ("temporal 2x8", 2, 8, "stratified"),
]
SINGLE = [("single 4x4", 4, 4), ("single 8x8", 8, 8), ("single 16x16", 16, 16)]
CONVERGED = (32, 32)
# What averaging 4-step frames tends to, however many: the mean of LIMIT_SEEDS frames of 16 x 4,
# each its own draw of rotations and first steps (256 directions, 16 first steps a pixel). Its
# squared error is the part of a temporal 4x4 frame's expected squared error no reuse removes
# (the rest is the variance of the frames' mean), so it bounds what temporal 4x4 can reach.
LIMIT_DIRECTIONS, LIMIT_STEPS, LIMIT_SEEDS = 16, 4, 16
LIMIT = "limit of 4-step frames"
SCORED_FRAMES = 4  # the mean is over the last four frames (5..8 of 8)


def rmse(a, b, mask):
    return float(np.sqrt(np.mean((np.asarray(a, np.float64)[mask] - np.asarray(b, np.float64)[mask]) ** 2)))


def table_rows(scores, times, restarted):
    """One row a configuration: its times (those measured so far), and each metric's last and mean value."""
    rows = []
    for name, metrics in scores.items():
        row = {"config": name, **times.get(name, {})}
        for metric, values in metrics.items():
            row[f"last_{metric}"] = values[-1]
            row[f"mean_{metric}"] = float(np.mean(values))
        if name in restarted:
            row["restarted"] = restarted[name]
        rows.append(row)
    return rows


def main():
    p = base_parser(__doc__)
    p.set_defaults(repeats=None, warmup=None)  # 50 and 5, or as --quick says
    p.add_argument("--quick", action="store_true", help="time with 10 runs after 2 warm-up (else 50 after 5)")
    p.add_argument("--size", type=lambda text: parse_size(text, least=8), default="800x600",
                   help="WIDTHxHEIGHT, at least 8x8 (default 800x600)")
    p.add_argument("--frames", type=int, default=8, help="frames of the camera path, >= 1 (default 8)")
    p.add_argument("--rays", type=int, default=512, help="reference rays per pixel (default 512)")
    p.add_argument("--degrees", type=float, default=2.0, help="orbit per frame in degrees (default 2)")
    p.add_argument("--dolly", type=float, default=0.015, help="relative dolly per frame (default 0.015)")
    p.add_argument("--alpha", type=float, default=0.1, help="moving average weight of the current frame")
    args = p.parse_args()
    width, height = args.size
    if args.frames < 1 or args.rays < 1:
        p.error("--frames and --rays must be >= 1")
    dev = pick_device(args.device)
    reps = (args.repeats or (10 if args.quick else 50)) if dev.is_cuda else 3
    warm = (args.warmup if args.warmup is not None else (2 if args.quick else 5)) if dev.is_cuda else 1

    scene_name, scene = load_benchmark_scene(args)
    last = benchmark_camera(args, scene, width, height)
    cameras = camera_orbit(scene, last, args.frames, args.degrees, args.dolly)
    base = HBAOParams()
    radius = base.resolve_radius(scene.width)
    temporal = {name: TemporalAO(width, height, base.replace(directions=d, steps=s), radius=radius, alpha=args.alpha,
                                 noise=noise, device=dev)
                for name, d, s, noise in TEMPORAL}

    def blurred(a, g):
        arr = a if isinstance(a, wp.array) else wp.array(np.ascontiguousarray(a, dtype=np.float32), dtype=float, device=dev)
        return bilateral_blur(arr, g, base.blur_radius, base.blur_sharpness, device=dev).numpy()

    scores = {}  # name -> metric -> list over scored frames
    ref_stderr, restarted = [], {}
    first_scored = max(0, args.frames - SCORED_FRAMES)
    for k, camera in enumerate(cameras):
        g = Rasterizer(scene, camera, device=dev).run()
        images = {name: t.step(g, camera).numpy().copy() for name, t in temporal.items()}
        if k < first_scored:
            continue
        mask = g.mask.numpy().astype(bool)
        ref = reference_ao(scene, camera, radius, samples=args.rays, gbuffer=g, device=dev, sampler="stratified")
        ref_stderr.append(float(np.sqrt(np.mean(ref.stderr[mask] ** 2))))
        conv = hbao_raw(g, base.replace(directions=CONVERGED[0], steps=CONVERGED[1], jitter=False), radius=radius,
                        device=dev).numpy()
        for name, t in temporal.items():
            restarted[name] = float(np.mean(t.count.numpy()[mask] < 1.5))  # pixels whose history restarted
        for name, d, s in SINGLE:
            images[name] = hbao_raw(g, base.replace(directions=d, steps=s, seed=(base.seed + k) % 2**31), radius=radius,
                                    device=dev).numpy()
        images[f"converged {CONVERGED[0]}x{CONVERGED[1]}"] = conv
        images[LIMIT] = np.mean([hbao_raw(g, base.replace(directions=LIMIT_DIRECTIONS, steps=LIMIT_STEPS,
                                                          seed=(base.seed + 1000 + j) % 2**31), radius=radius,
                                          device=dev).numpy() for j in range(LIMIT_SEEDS)], axis=0)
        images["reference, blurred"] = ref.visibility
        for name, a in images.items():
            b = blurred(a, g)
            metrics = {"ref_raw": rmse(a, ref.visibility, mask), "ref_blur": rmse(b, ref.visibility, mask),
                       "conv_raw": rmse(a, conv, mask), "conv_blur": rmse(b, conv, mask),
                       "bias_ref": float(np.mean((a - ref.visibility)[mask]))}
            if name == "reference, blurred":
                metrics = {"ref_blur": metrics["ref_blur"]}  # the row scores the blur alone
            for metric, value in metrics.items():
                scores.setdefault(name, {}).setdefault(metric, []).append(value)
        covered = int(mask.sum())

    device = describe_device(dev)  # once: on CUDA it runs nvidia-smi
    setup = {**record(dev, device), "scene": scene_name, "triangles": scene.num_triangles, "size": [width, height],
             "frames": args.frames, "repeats": reps, "degrees": args.degrees, "dolly": args.dolly, "alpha": args.alpha,
             "rays": args.rays, "ref_stderr": ref_stderr, "radius": radius}

    # Times on the last frame's G-buffer: the AO pass, and for the temporal rows the reprojection.
    # The scores are saved first and again with each timed configuration, so a stopped run keeps them.
    times = {}
    write_json(args.json, {**setup, "rows": table_rows(scores, times, restarted), "complete": False})
    for name, t in temporal.items():
        t_ao = time_gpu(lambda: t.estimate(g), dev, warm, reps)["median_ms"]
        t_reproject = time_gpu(lambda: t.blend(g, camera, t.current), dev, warm, reps)["median_ms"]
        t_step = time_gpu(lambda: t.step(g, camera), dev, warm, reps)["median_ms"]
        times[name] = {"ms_ao": t_ao, "ms_reproject": t_reproject, "ms_frame": t_step}
        if dev.is_cuda:
            t.step(g, camera)
            with wp.ScopedCapture(device=dev) as capture:
                t.step(g, camera)
            graph = capture.graph
            times[name]["ms_graph"] = time_gpu(lambda: wp.capture_launch(graph), dev, warm, reps)["median_ms"]
        write_json(args.json, {**setup, "rows": table_rows(scores, times, restarted), "complete": False})
    for name, d, s in SINGLE:
        plan = AOPlan(g, base.replace(directions=d, steps=s), radius=radius, device=dev)
        t_ao = time_gpu(plan.run, dev, warm, reps)["median_ms"]
        times[name] = {"ms_ao": t_ao, "ms_frame": t_ao}

    rows = table_rows(scores, times, restarted)
    by = {r["config"]: r for r in rows}

    checks = []
    for temporal_name in ("temporal 4x4", "temporal 2x8", LIMIT):
        for metric in ("last_ref_raw", "last_ref_blur", "mean_ref_raw", "mean_ref_blur", "last_conv_raw",
                       "last_conv_blur"):
            a, b = by[temporal_name][metric], by["single 16x16"][metric]
            checks.append({"temporal": temporal_name, "metric": metric, "temporal_rmse": a, "single_16x16_rmse": b,
                           "reached": "yes" if a <= b else "no"})

    scored = f"frames {first_scored + 1}..{args.frames}"
    print(f"\ndevice: {device}")
    print(f"{scene_name}: {scene.num_triangles} triangles, {width}x{height}, {covered} covered pixels in the last "
          f"frame, radius {radius:.4g} (a quarter of the width); {args.frames} frames, orbit {args.degrees} deg and "
          f"dolly {args.dolly} a frame, alpha {args.alpha}")
    print(f"reference: {args.rays} stratified rays/pixel, RMS standard error {ref_stderr[-1]:.4f} (last frame), "
          f"{np.mean(ref_stderr):.4f} (mean over {scored})")
    print(f"last_* = the last frame, mean_* = mean over {scored}; ref = against the ray-traced reference, conv = against "
          f"the converged {CONVERGED[0]}x{CONVERGED[1]} screen-space answer; raw / blur = before / after the default "
          f"blur; bias_ref = mean(estimate - reference), raw; restarted = share of covered pixels whose history "
          f"restarted in the last frame (disoccluded); ms_* median of {reps} runs")
    write_json(args.json, {**setup, "rows": rows, "target": checks, "complete": True})
    print_table("target: temporal (8 frames) <= single-frame 16x16", checks,
                ["temporal", "metric", "temporal_rmse", "single_16x16_rmse", "reached"])
    print_table(f"temporal reuse against single frames ({device})", rows,
                ["config", "ms_ao", "ms_reproject", "ms_frame", "ms_graph", "last_ref_raw", "last_ref_blur",
                 "mean_ref_raw", "mean_ref_blur", "last_conv_raw", "last_conv_blur", "mean_conv_raw", "mean_conv_blur",
                 "last_bias_ref", "restarted"])


if __name__ == "__main__":
    main()
