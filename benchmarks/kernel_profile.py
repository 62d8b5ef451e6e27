"""Registers, spills and GPU time of every "horizon" AO kernel variant on the full Dragon, in one run.

    python benchmarks/kernel_profile.py DATA_DIR [--device cuda:0] [--json out.json] [--once]

For 800x600 and 3840x2160 (default radius) and 3840x2160 with twice the radius, 8x8 and 16x16:
the exact kernel (hbao_warp.ao), the lean fast-math kernels (hbao_warp.lean) interleaved and
deinterleaved, the deinterleaved IEEE kernel, and the gather floors. Each row gives the kernel's
registers per thread and local memory (spills) from the CUDA driver, its median GPU time (CUDA
graph of k launches, as benchmarks/perf.py times) and its largest difference from the reference
image of its layout. ``--once`` launches every kernel once and times nothing (for a
profiler such as Nsight Compute, which then sees one launch per kernel). The table prints last.
"""

from __future__ import annotations

import argparse
import math
import sys
import time
from pathlib import Path

import numpy as np
import warp as wp

wp.config.enable_backward = False
sys.path.insert(0, str(Path(__file__).resolve().parent))
sys.path.insert(1, str(Path(__file__).resolve().parents[1]))

from perf import StageClock  # noqa: E402  (also installs the matplotlib stand-in where needed)
from common import describe_device, kernel_properties, pick_device, print_table, write_json  # noqa: E402

from hbao_warp import Camera, HBAOParams  # noqa: E402
from hbao_warp import lean  # noqa: E402
from hbao_warp.fast import AOPlan, pack_depth_kernel  # noqa: E402
from hbao_warp.params import ATTENUATION_CODE  # noqa: E402
from hbao_warp.raster import Rasterizer  # noqa: E402
from hbao_warp.scene import load_scene  # noqa: E402


def main():
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("data_dir", type=Path)
    p.add_argument("--device", default=None)
    p.add_argument("--json", type=Path, default=None)
    p.add_argument("--once", action="store_true", help="launch each kernel once, time nothing")
    p.add_argument("--small", action="store_true", help="tiny images (a CPU check of the script)")
    p.add_argument("--repeats", type=int, default=30)
    p.add_argument("--sizes", default=None, help="e.g. 3840x2160x1,800x600x1 (width x height x radius scale)")
    args = p.parse_args()
    dev = pick_device(args.device)
    device = describe_device(dev)  # once: on CUDA it runs nvidia-smi
    clock = StageClock(dev, warmup=3, repeats=args.repeats)
    scene = load_scene(args.data_dir / "stanford/dragon_vrip.ply.gz")
    sizes = [(80, 60, 1.0), (160, 90, 1.0)] if args.small else [(800, 600, 1.0), (3840, 2160, 1.0), (3840, 2160, 2.0)]
    if args.sizes:
        sizes = [tuple(float(v) if k == 2 else int(v) for k, v in enumerate(item.split("x"))) for item in args.sizes.split(",")]
    rows = []
    t0 = time.perf_counter()
    for width, height, radius_scale in sizes:
        camera = Camera.frame(scene, width, height, direction=(0.35, 0.3, 1.0))
        g = Rasterizer(scene, camera, device=dev).run()
        shape = (height, width)
        mask = g.mask.numpy().astype(bool)
        radius = 0.25 * scene.width * radius_scale
        hq, wq = (height + 3) // 4, (width + 3) // 4
        packed = wp.empty(shape, dtype=float, device=dev)
        layers = wp.zeros((16, hq, wq), dtype=float, device=dev)
        out = wp.empty(shape, dtype=float, device=dev)
        floor_out = wp.empty(shape, dtype=float, device=dev)
        max_r = math.hypot(*shape)
        intr = g.intrinsics_wp

        def pack():
            wp.launch(pack_depth_kernel, dim=shape, inputs=[g.depth, g.mask], outputs=[packed], device=dev)

        def deinterleave():
            lean.deinterleave_depth(g.depth, g.mask, layers, use_mask=not g.depth_is_packed)

        pack()
        deinterleave()
        if not args.once:
            rasterizer = Rasterizer(scene, camera, device=dev)
            rasterizer.run()
            for name, fn in (("raster: transform", rasterizer.transform), ("raster: cover (clear + both passes)", rasterizer.cover),
                             ("raster: resolve", rasterizer.resolve), ("raster: whole", rasterizer.run)):
                rows.append({"case": f"{width}x{height}", "kernel": name, "ms": clock(fn)["ms"]})
                print(rows[-1], flush=True)
        for d, s in ((8, 8), (16, 16)):
            params = HBAOParams(radius=radius, directions=d, steps=s)
            tail = [math.radians(params.angle_bias), ATTENUATION_CODE[params.attenuation], 1.0, params.seed, 1]
            case = f"{width}x{height} R x{radius_scale:g} {d}x{s}"
            plans = {
                "exact": AOPlan(g, params, device=dev),
                "fast_math plan": AOPlan(g, params.replace(fast_math=True), device=dev),
                "deinterleaved plan (IEEE)": AOPlan(g, params.replace(deinterleaved=True), device=dev),
                "deinterleaved fast_math plan": AOPlan(g, params.replace(deinterleaved=True, fast_math=True), device=dev),
                "half fast_math plan": AOPlan(g, params.replace(ao_resolution="half", fast_math=True), device=dev),
            }
            images = {}
            for name, plan in plans.items():
                images[name] = plan.run().numpy()

            inv_f, inv_radius = lean.lean_args(g.intrinsics, radius)
            flat_normal, flat_out = g.normal.flatten(), out.flatten()

            def launcher(kernel, layered, block_dim=256):
                if layered:
                    return lambda: wp.launch(kernel, dim=lean.layered_launch_dim(layers),
                                             inputs=[*lean.depth_inputs(layers), wq, hq, flat_normal, intr, inv_f, width, height,
                                                     radius, inv_radius, max_r, d, s, *tail],
                                             outputs=[flat_out], device=dev, block_dim=block_dim)
                return lambda: wp.launch(kernel, dim=lean.packed_launch_dim(width, height),
                                         inputs=[*lean.depth_inputs(packed), flat_normal, intr, inv_f, width, height, radius,
                                                 inv_radius, max_r, d, s, *tail],
                                         outputs=[flat_out], device=dev, block_dim=block_dim)

            cases = [(name, plan.run, None, "exact" if "deinterleaved" not in name else "deinterleaved plan (IEEE)")
                     for name, plan in plans.items()]
            for regs, block_dim in ((None, 256), (None, 128), (64, 128)):
                inter, layered = lean.lean_kernels(True, regs)
                tag = ("" if regs is None else f" regs<={regs}") + ("" if block_dim == 256 else f" block {block_dim}")
                for kern, is_layered, ref in ((inter, False, "exact"), (layered, True, "deinterleaved plan (IEEE)")):
                    name = ("lean layered" if is_layered else "lean interleaved") + tag + " (kernel only)"
                    fn = launcher(kern, is_layered, block_dim)
                    fn()
                    images[name] = out.numpy().copy()  # a view on the CPU, overwritten by the next launch
                    cases.append((name, fn, kern, ref))
            cases += [
                ("floor: exact addressing", lambda: plans["exact"].inner.floor(floor_out), None, None),
                ("floor: lean interleaved", lambda: plans["fast_math plan"].inner.floor(floor_out), None, None),
                ("floor: layered", lambda: plans["deinterleaved plan (IEEE)"].inner.floor(floor_out), None, None),
                ("pack pass", pack, pack_depth_kernel, None),
                ("deinterleave pass", deinterleave, lean.Deinterleave(g.depth, g.mask, layers).kernel, None),
                ("half: downsample (fast)", plans["half fast_math plan"].inner.downsample, None, None),
                ("half: AO (fast)", plans["half fast_math plan"].inner.inner.run, None, None),
                ("half: upsample (fast)", plans["half fast_math plan"].inner.upsample, None, None),
            ]
            for name, fn, kernel, compare_to in cases:
                row = {"case": case, "kernel": name}
                if kernel is not None:
                    row.update(kernel_properties(kernel, dev))
                if not args.once:
                    row["ms"] = clock(fn)["ms"]
                else:
                    fn()
                img = images.get(name)
                if compare_to is not None and img is not None:
                    diff = np.abs(img - images[compare_to])[mask]
                    row["max_diff"] = float(diff.max())
                    row["mean_diff"] = float(diff.mean())
                rows.append(row)
                print(row, flush=True)
                write_json(args.json, {"device": device, "rows": rows, "complete": False})
    wp.synchronize_device(dev)
    write_json(args.json, {"device": device, "rows": rows, "complete": True})
    print(f"\ndevice: {device}; {time.perf_counter() - t0:.0f} s")
    print_table("kernel profile (ms: median GPU time of one launch; registers per thread; local bytes per thread)", rows,
                ["case", "kernel", "ms", "register_count", "local_memory_size", "max_diff", "mean_diff"])


if __name__ == "__main__":
    main()
