"""Where a lean kernel's time goes against its gather floor: per pixel, per direction, per step.

    python benchmarks/cost_model.py DATA_DIR [--device cuda:0] [--size 3840x2160] [--json F]
    python benchmarks/cost_model.py DATA_DIR --device cpu --size 160x120 --repeats 5   # a check of the script

The full Stanford Dragon seen from the view of ``perf.py`` (radius a quarter of the scene's
width, fast math). For each layout ("deinterleaved": the deinterleave pass and the layered
kernel; "interleaved": the packed kernel) the AO pass and its gather floor (the same texels read,
no AO math) are timed at directions x steps in {8, 16} x {4, 8, 16}, and each set of six times is
fitted by least squares to

    T(Nd, Ns) = a + b Nd + c Nd Ns

``a`` is what does not depend on the samples (the launch, the prologue of every thread, the
background pixels, the deinterleave pass), ``b`` a direction's set-up (its rotation, its
tangent, where its slice leaves the image), ``c`` a step. Their ratios, kernel over floor, say
which part of the AO math keeps a kernel above its floor: as Ns grows, T / T_floor tends to
c / c_floor. The residual columns (the largest misfit, relative to its time) say how well three
numbers describe the six times.
Times: CUDA graphs of the launches, after warm-up, median (see ``perf.StageClock``); on the CPU,
wall clock. Prints the fits last.
"""

from __future__ import annotations

import sys
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))
sys.path.insert(1, str(Path(__file__).resolve().parents[1]))

from common import base_parser, describe_device, parse_size, pick_device, print_table, write_json  # noqa: E402
from perf import StageClock  # noqa: E402

from hbao_warp import Camera, HBAOParams  # noqa: E402
from hbao_warp.fast import AOPlan  # noqa: E402
from hbao_warp.raster import Rasterizer  # noqa: E402
from hbao_warp.scene import load_scene  # noqa: E402

GRID = [(nd, ns) for nd in (8, 16) for ns in (4, 8, 16)]
LAYOUTS = {"deinterleaved": {"deinterleaved": True}, "interleaved": {}}


def fit(times: dict) -> dict:
    """Least-squares (a, b, c) of T = a + b Nd + c Nd Ns over the grid, and the largest residual
    relative to its time."""
    design = np.array([[1.0, nd, nd * ns] for nd, ns in GRID])
    t = np.array([times[k] for k in GRID])
    coef, *_ = np.linalg.lstsq(design, t, rcond=None)
    residual = np.abs(design @ coef - t) / t
    return {"a_ms": float(coef[0]), "b_ms": float(coef[1]), "c_ms": float(coef[2]),
            "max_rel_residual": float(residual.max())}


def main():
    p = base_parser(__doc__)
    p.add_argument("--size", type=parse_size, default="3840x2160", help="WxH (default 3840x2160)")
    p.add_argument("--mesh", default="stanford/dragon_vrip.ply.gz", help="mesh under DATA_DIR")
    args = p.parse_args()
    dev = pick_device(args.device)
    device = describe_device(dev)  # once: on CUDA it runs nvidia-smi
    width, height = args.size
    clock = StageClock(dev, warmup=args.warmup, repeats=args.repeats)
    scene = load_scene(args.data_dir / args.mesh)
    g = Rasterizer(scene, Camera.frame(scene, width, height, direction=(0.35, 0.3, 1.0)), device=dev).run()
    floor_out = None
    rows, fits = [], []
    for layout, variant in LAYOUTS.items():
        kernel_ms, floor_ms = {}, {}
        for nd, ns in GRID:
            params = HBAOParams(radius=0.25 * scene.width, directions=nd, steps=ns, fast_math=True, **variant)
            plan = AOPlan(g, params, device=dev)
            floor_out = plan.inner.floor(floor_out)
            kernel_ms[(nd, ns)] = clock(plan.run)["ms"]
            floor_ms[(nd, ns)] = clock(lambda: plan.inner.floor(floor_out))["ms"]
            rows.append({"layout": layout, "config": f"{nd}x{ns}", "ao_ms": kernel_ms[(nd, ns)],
                         "floor_ms": floor_ms[(nd, ns)], "ao/floor": kernel_ms[(nd, ns)] / floor_ms[(nd, ns)]})
            print(rows[-1], flush=True)
            # Saved with every row: a run stopped at a time limit keeps what it measured.
            write_json(args.json, {"device": device, "size": [width, height], "rows": rows,
                                   "complete": False})
        k, f = fit(kernel_ms), fit(floor_ms)
        for name, part in (("pass (a)", "a_ms"), ("direction (b)", "b_ms"), ("step (c)", "c_ms")):
            fits.append({"layout": layout, "part": name, "ao_ms": k[part], "floor_ms": f[part],
                         "ao/floor": k[part] / f[part] if f[part] else None,
                         "ao_residual": k["max_rel_residual"], "floor_residual": f["max_rel_residual"]})
    title = f"{width}x{height}, the Dragon, fast math; {device}"
    print_table(f"AO pass and gather floor, {title}", rows, ["layout", "config", "ao_ms", "floor_ms", "ao/floor"])
    print_table(f"T = a + b Nd + c Nd Ns fitted over {len(GRID)} configurations (ms), {title}", fits,
                ["layout", "part", "ao_ms", "floor_ms", "ao/floor", "ao_residual", "floor_residual"])
    write_json(args.json, {"device": device, "size": [width, height], "rows": rows, "fits": fits,
                           "complete": True})


if __name__ == "__main__":
    main()
