"""Rasterise the full Stanford Dragon (871k triangles) at 800x600 and time each pass.

    python -m benchmarks.raster_dragon [DATA_DIR] [--device cuda:0] [--repeats 50]
    python -m benchmarks.raster_dragon --scene courtyard     # a built-in scene: no data folder needed

Prints the device and a table of the median time of each pass (vertex transform, coverage,
resolve) and of the whole rasterisation; GPU time from CUDA events after warm-up. ``--json``
writes them with the device, its driver, the Warp version, the commit and the command.
"""

import time

from benchmarks.common import (base_parser, benchmark_camera, describe_device, load_benchmark_scene, pick_device,
                               print_table, record, write_json)
from hbao_warp.timing import time_gpu
from hbao_warp.raster import Rasterizer


def main():
    p = base_parser(__doc__)
    p.add_argument("--width", type=int, default=800)
    p.add_argument("--height", type=int, default=600)
    args = p.parse_args()
    dev = pick_device(args.device)
    device = describe_device(dev)  # once: on CUDA it runs nvidia-smi
    t0 = time.perf_counter()
    name, scene = load_benchmark_scene(args)
    load_s = time.perf_counter() - t0
    camera = benchmark_camera(args, scene, args.width, args.height, direction=None)
    r = Rasterizer(scene, camera, device=dev)
    r.run()  # compile
    reps = args.repeats if dev.is_cuda else max(3, args.repeats // 10)
    head = record(dev, device, scene=name, triangles=scene.num_triangles, size=[args.width, args.height])
    rows = []
    for stage, fn in [("transform", r.transform), ("cover", r.cover), ("resolve", r.resolve), ("raster total", r.run)]:
        t = time_gpu(fn, dev, warmup=args.warmup, repeats=reps)
        rows.append({"pass": stage, "median_ms": t["median_ms"], "min_ms": t["min_ms"], "runs": reps})
        write_json(args.json, {**head, "rows": rows, "complete": False})
    covered = int(r.gbuffer.mask.numpy().sum())
    print(f"device: {device}")
    print(f"{name}: {scene.num_triangles} triangles (load {load_s:.1f} s), {args.width}x{args.height}, "
          f"{covered} covered pixels")
    print_table("rasterisation", rows, ["pass", "median_ms", "min_ms", "runs"])
    write_json(args.json, {**head, "rows": rows, "complete": True})


if __name__ == "__main__":
    main()
