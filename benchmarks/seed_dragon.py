"""The seed's experiment: the full Dragon at 800x600, radius a quarter of the model's width,
8 directions x 8 steps x 1 normal ray, then 16 x 16, for both formulations.

    python -m benchmarks.seed_dragon [DATA_DIR] [--device cuda:0] [--repeats 100] [--json F] [--commit HASH]
    python -m benchmarks.seed_dragon --scene courtyard      # a built-in scene: no data folder needed

GPU time of each stage (raster, AO, blur, composite) from CUDA events after warm-up, median of
``--repeats`` runs (``--quick``: 20 after 3), the rasteriser and the whole frame each launched
from Python and replayed from a CUDA graph, and the speed ratio of "horizon" over "split" (the
seed reports 1.5x for its new formulation). The seed's own numbers, on a 2008 GPU: 7.9 ms (8x8)
and 26.9 ms (16x16). ``--json`` writes a results file of record (benchmarks/tables.py reads its
``rows`` and ``raster`` into the seed's table): the device, its driver, the Warp version, the
commit and the command with the numbers.
"""

import warp as wp

from benchmarks.common import (base_parser, benchmark_camera, describe_device, load_benchmark_scene, pick_device,
                               print_table, record, write_json)
from hbao_warp import HBAOParams
from hbao_warp.timing import time_gpu
from hbao_warp.ao import AOPlan
from hbao_warp.blur import bilateral_blur
from hbao_warp.composite import composite
from hbao_warp.pipeline import time_frame
from hbao_warp.raster import Rasterizer

# The angle bias the seed's experiment is run at, as data/dragon.toml pins it (HBAOParams
# defaulted to it when the results of record were first measured).
SEED_ANGLE_BIAS = 10.0

SEED_MS = {(8, 8): 7.9, (16, 16): 26.9}


def main():
    p = base_parser(__doc__)
    p.set_defaults(repeats=None, warmup=None)  # 50 and 5, or as --quick says
    p.add_argument("--width", type=int, default=800)
    p.add_argument("--height", type=int, default=600)
    p.add_argument("--quick", action="store_true", help="20 timed runs after 3 warm-up (else 50 after 5)")
    args = p.parse_args()
    if args.width < 8 or args.height < 8:
        p.error("--width and --height must be at least 8")
    dev = pick_device(args.device)
    device = describe_device(dev)  # once: on CUDA it runs nvidia-smi
    name, scene = load_benchmark_scene(args)
    camera = benchmark_camera(args, scene, args.width, args.height)
    radius = 0.25 * scene.width
    reps = (args.repeats or (20 if args.quick else 50)) if dev.is_cuda else 3
    warm = (args.warmup if args.warmup is not None else (3 if args.quick else 5)) if dev.is_cuda else 1
    rasterizer = Rasterizer(scene, camera, device=dev)
    g = rasterizer.run()
    t_raster = time_gpu(rasterizer.run, dev, warm, reps)["median_ms"]
    raster = {"ms": t_raster, "graph_ms": None}
    if dev.is_cuda:  # the rasteriser alone replayed from a CUDA graph: no Python launch overhead
        with wp.ScopedCapture(device=dev) as capture:
            rasterizer.run()
        raster["graph_ms"] = time_gpu(lambda: wp.capture_launch(capture.graph), dev, warm, reps)["median_ms"]
    head = record(dev, device, scene=name, triangles=scene.num_triangles, size=[args.width, args.height],
                  radius=radius, repeats=reps, warmup=warm, seed_reported_ms={"8x8": SEED_MS[(8, 8)],
                                                                              "16x16": SEED_MS[(16, 16)]})
    rows = []
    for d, s in [(8, 8), (16, 16)]:
        per_form = {}
        for form in ("split", "horizon"):
            params = HBAOParams(directions=d, steps=s, normal_rays=1, formulation=form, radius=radius,
                                angle_bias=SEED_ANGLE_BIAS)
            # Each stage's buffers made once, as a frame makes them, so that what is timed is the
            # stage's kernels, not allocations and argument packing.
            plan = AOPlan(g, params, device=dev)
            ao = plan.run()
            blurred, scratch = wp.empty_like(ao), wp.empty_like(ao)
            rgb = wp.empty(ao.shape, dtype=wp.vec3, device=dev)
            t_ao = time_gpu(plan.run, dev, warm, reps)["median_ms"]
            t_blur = time_gpu(lambda: bilateral_blur(ao, g, params.blur_radius, params.blur_sharpness, device=dev,
                                                     out=blurred, scratch=scratch), dev, warm, reps)["median_ms"]
            t_comp = time_gpu(lambda: composite(ao, g, device=dev, out=rgb), dev, warm, reps)["median_ms"]
            mask = g.mask.numpy().astype(bool)
            per_form[form] = t_ao
            # The whole frame as one unit: launched from Python, and replayed from a CUDA graph.
            whole = time_frame(scene, camera, params, device=dev, repeats=reps, warmup=warm, capture_graph=True)
            rows.append({
                "config": f"{d}x{s}" + ("x1" if form == "split" else ""),
                "formulation": form,
                "raster_ms": t_raster,
                "ao_ms": t_ao,
                "blur_ms": t_blur,
                "composite_ms": t_comp,
                "frame_ms": whole["total_ms"],
                "graph_frame_ms": whole.get("graph_ms"),
                "seed_ao_ms": SEED_MS[(d, s)] if form == "split" else None,
                "mean_A": float(ao.numpy()[mask].mean()),
            })
            # Saved with every row: a run stopped at a time limit keeps what it measured.
            write_json(args.json, {**head, "raster": raster, "rows": rows, "complete": False})
        rows[-1]["split/horizon"] = per_form["split"] / per_form["horizon"]
    print(f"device: {device}")
    print(f"{name}: {scene.num_triangles} triangles, {args.width}x{args.height}, radius {radius:.4g} "
          f"(a quarter of width {scene.width:.4g}), {int(g.mask.numpy().sum())} covered pixels, {reps} runs per median")
    print_table("seed experiment (median ms per stage)", rows,
                ["config", "formulation", "raster_ms", "ao_ms", "blur_ms", "composite_ms", "frame_ms", "graph_frame_ms", "seed_ao_ms",
                 "split/horizon", "mean_A"])
    print(f"rasteriser: {t_raster:.4g} ms launched from Python" + (
        f", {raster['graph_ms']:.4g} ms replayed from a CUDA graph" if raster["graph_ms"] is not None else ""))
    write_json(args.json, {**head, "raster": raster, "rows": rows, "complete": True})


if __name__ == "__main__":
    main()
