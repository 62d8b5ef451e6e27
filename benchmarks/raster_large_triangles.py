"""Large triangles must not serialise the rasteriser: a two-triangle floor filling a 3840x2160
frame against the full Dragon (871k small triangles) in the same frame, with the tiled pass for
large triangles on and off.

    python -m benchmarks.raster_large_triangles [DATA_DIR] [--device cuda:0] [--width 3840 --height 2160]
    python -m benchmarks.raster_large_triangles --scene courtyard   # a built-in in place of the Dragon

Prints the median GPU time (CUDA events after warm-up) of the coverage pass and of the whole
rasterisation for each case, and the covered pixel counts. Without the tiled pass the floor takes
seconds a frame at 4K, so keep ``--repeats`` small (5).
"""

import numpy as np

from benchmarks.common import (base_parser, benchmark_camera, describe_device, load_benchmark_scene, pick_device,
                               print_table, record, write_json)
from hbao_warp import Camera, Scene
from hbao_warp.timing import time_gpu
from hbao_warp.raster import Rasterizer


def floor_scene():
    """A 2-triangle square floor, 100 x 100 units."""
    v = np.array([[-50, 0, -50], [50, 0, -50], [50, 0, 50], [-50, 0, 50]], np.float32)
    return Scene(v, np.array([[0, 1, 2], [0, 2, 3]], np.int32), "floor")


def main():
    p = base_parser(__doc__)
    p.add_argument("--width", type=int, default=3840)
    p.add_argument("--height", type=int, default=2160)
    args = p.parse_args()
    dev = pick_device(args.device)
    device = describe_device(dev)  # once: on CUDA it runs nvidia-smi
    reps = args.repeats if dev.is_cuda else 3
    floor = floor_scene()
    # Looking down at the floor from 2 units up: every pixel is covered by one of two triangles.
    floor_camera = Camera(eye=(0, 2, 0), target=(0, 0, -0.5), up=(0, 0, -1), fov_y=60, width=args.width,
                          height=args.height, near=0.05, far=500)
    name, fine = load_benchmark_scene(args)
    fine_camera = benchmark_camera(args, fine, args.width, args.height, direction=None)
    head = record(dev, device, scene=name, size=[args.width, args.height])  # once: on CUDA it runs nvidia-smi
    rows = []
    # (tiled pass, tiles per side, capacity): off, the default, and larger tile counts.
    settings = [(False, 32, 2048), (True, 32, 2048), (True, 64, 512), (True, 128, 256), (True, 128, 2048)]
    cases = [("floor, 2 triangles", floor, floor_camera),
             (f"{name}, {fine.num_triangles} triangles", fine, fine_camera)]
    for label, scene, camera in cases:
        for tiled, tiles, capacity in settings:
            r = Rasterizer(scene, camera, device=dev, big_triangles=tiled, big_tiles=tiles, big_capacity=capacity)
            g = r.run()
            covered = int(g.mask.numpy().sum())
            # Untiled, the floor costs seconds a frame: one warm-up and one timed run suffice there.
            warmup, n = (args.warmup, reps) if tiled else (min(args.warmup, 1), 1)
            t_cover = time_gpu(r.cover, dev, warmup, n)["median_ms"]
            t_all = time_gpu(r.run, dev, warmup, n)["median_ms"]
            rows.append({"scene": label, "tiled_pass": tiled, "tiles": tiles if tiled else None,
                         "capacity": capacity if tiled else None, "cover_ms": t_cover, "raster_ms": t_all,
                         "covered_px": covered, "big_triangles": int(r.big_count.numpy()[0])})
            write_json(args.json, {**head, "rows": rows, "complete": False})
    print(f"device: {device}; {args.width}x{args.height}; {reps} runs per median")
    print_table("large triangles against a fine mesh", rows,
                ["scene", "tiled_pass", "tiles", "capacity", "cover_ms", "raster_ms", "covered_px", "big_triangles"])
    write_json(args.json, {**head, "rows": rows, "complete": True})


if __name__ == "__main__":
    main()
