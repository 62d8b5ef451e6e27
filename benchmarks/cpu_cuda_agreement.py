"""CPU and CUDA run the same kernels: this checks they give the same results, kernel by kernel.

The CPU results are computed where Warp's CPU backend is available and saved; the CUDA run loads
them, feeds every kernel the same inputs (the CPU G-buffer for the AO kernels, the CPU raw AO for
the blur, and so on, so that each comparison isolates one kernel) and prints a table last.

    python -m benchmarks.cpu_cuda_agreement [DATA_DIR] --save cpu_results.npz     # where the CPU backend runs
    python -m benchmarks.cpu_cuda_agreement [DATA_DIR] --compare cpu_results.npz  # on the GPU machine

The scenes (``--scenes``, the same on both sides): the built-in courtyard and the Stanford bunny
by default; any built-in scene name stands in for the bunny where there is no data folder.
"""

import argparse
from pathlib import Path

import numpy as np

from benchmarks.common import (base_parser, describe_device, fail, mesh_path, pick_device, print_table, record,
                               write_json)
from hbao_warp import Camera, GBuffer, HBAOParams
from hbao_warp.ao import depth_normals, hbao_raw
from hbao_warp.blur import bilateral_blur
from hbao_warp.composite import composite, to_numpy_rgb
from hbao_warp.raster import rasterize
from hbao_warp.reference import reference_ao
from hbao_warp.scene import BUILTIN_SCENES, builtin_camera, builtin_scene, load_scene

# Stated tolerances. Rasterisation is integer coverage plus one float division: identical ids and
# masks, depth to float32 rounding. The AO kernels branch on float comparisons (a sample is or is
# not above the horizon), so an FMA contraction on one backend can flip a rare pixel: the bound is
# on the mean and on the fraction of pixels that differ by more than 1e-4.
TOL = {"max_rel_depth": 1e-5, "mean_abs": 1e-4, "frac_over_1e-4": 0.01}


BUNNY = "stanford/bunny.obj.gz"


def cases(args):
    """(name, scene, camera) of each of ``args.scenes``: "bunny" the Stanford bunny at 128x128,
    a built-in at 160x120."""
    for name in args.scenes:
        if name == "bunny":
            bunny = load_scene(mesh_path(args, BUNNY, instead="--scenes courtyard,room"))
            yield name, bunny, Camera.frame(bunny, 128, 128, direction=(0.3, 0.2, 1.0))
        else:
            yield name, builtin_scene(name), builtin_camera(name, 160, 120)


def scene_names(text: str) -> list[str]:
    """``"courtyard,bunny"`` -> ["courtyard", "bunny"]: "bunny" or built-in names; an argparse type."""
    names = [n.strip() for n in text.split(",") if n.strip()]
    unknown = [n for n in names if n != "bunny" and n not in BUILTIN_SCENES]
    if not names or unknown:
        raise argparse.ArgumentTypeError(f"scenes are bunny or built-in names ({', '.join(BUILTIN_SCENES)}), "
                                         f"comma-separated, got {text!r}")
    return names


PARAMS = {
    "horizon": HBAOParams(directions=8, steps=8, formulation="horizon"),
    "split": HBAOParams(directions=8, steps=8, normal_rays=2, formulation="split"),
    "depth_normals_horizon": HBAOParams(directions=8, steps=8, formulation="horizon", normals="depth"),
    "gtao": HBAOParams(directions=8, steps=8, estimator="gtao"),
    "bitmask": HBAOParams(directions=8, steps=8, estimator="bitmask"),
    "ssao_so": HBAOParams(directions=8, steps=8, estimator="ssao_so"),
    "half_resolution": HBAOParams(directions=8, steps=8, ao_resolution="half"),
    "deinterleaved": HBAOParams(directions=8, steps=8, deinterleaved=True),
}

# What reads the scene beyond one depth layer: a guard band of GUARD pixels and LAYERS depth
# layers, rasterised on each side (the peeling passes are kernels of their own), and the
# estimators that read them, each from its own side's G-buffer.
GUARD, LAYERS = 12, 3
KNOWLEDGE_PARAMS = {
    "horizon_guard_band": HBAOParams(directions=8, steps=8, guard_band=GUARD),
    "bitmask_layers": HBAOParams(directions=8, steps=8, estimator="bitmask_layers", layers=LAYERS),
    "horizon_layers": HBAOParams(directions=8, steps=8, estimator="horizon_layers", layers=LAYERS),
}


def run_all(args, device, inputs=None):
    """Every kernel's output; with ``inputs`` (the CPU results) each kernel reads the CPU inputs."""
    out = {}
    for name, scene, camera in cases(args):
        g = rasterize(scene, camera, device=device)
        gn = g.numpy()
        for k in ("depth", "normal", "mask", "triangle_id"):
            out[f"{name}/raster/{k}"] = gn[k]
        # The later kernels read the CPU G-buffer on both sides (isolated from raster differences),
        # through the same from_arrays, so that the CPU against itself agrees bit for bit.
        source = out if inputs is None else inputs
        g = GBuffer.from_arrays(source[f"{name}/raster/depth"], source[f"{name}/raster/normal"],
                                source[f"{name}/raster/mask"], camera=camera, scene_width=scene.width, device=device)
        radius = 0.125 * scene.width
        for pname, params in PARAMS.items():
            out[f"{name}/ao/{pname}"] = hbao_raw(g, params, radius=radius, device=device).numpy()
        out[f"{name}/depth_normals"] = depth_normals(g, device=device).numpy()
        raw = out[f"{name}/ao/horizon"] if inputs is None else inputs[f"{name}/ao/horizon"]
        blurred = bilateral_blur(raw, g, 4, 40.0, device=device)
        out[f"{name}/blur"] = blurred.numpy()
        comp_in = blurred if inputs is None else inputs[f"{name}/blur"]
        out[f"{name}/composite"] = to_numpy_rgb(composite(comp_in, g, device=device))
        ref = reference_ao(scene, camera, radius, samples=64, seed=7, gbuffer=g, device=device)
        out[f"{name}/reference"] = ref.visibility
        grown = rasterize(scene, camera, device=device, guard_band=GUARD, layers=LAYERS)
        out[f"{name}/raster_guard/depth"] = grown.guard.depth.numpy()
        out[f"{name}/raster_guard/mask"] = grown.guard.mask.numpy()
        for k in ("front_depth", "back_depth", "front_triangle", "back_triangle"):
            out[f"{name}/raster_layers/{k}"] = getattr(grown.layers, k).numpy()
        for pname, params in KNOWLEDGE_PARAMS.items():
            out[f"{name}/ao/{pname}"] = hbao_raw(grown, params, radius=radius, device=device).numpy()
    return out


def compare(cpu, cuda):
    if set(cpu) != set(cuda):  # not the same scenes on both sides
        fail(f"--compare: the saved outputs are of other scenes (saved {sorted({k.split('/')[0] for k in cpu})}, "
             f"this run {sorted({k.split('/')[0] for k in cuda})}); give the same --scenes")
    rows = []
    for key in cpu:
        a, b = cpu[key].astype(np.float64), cuda[key].astype(np.float64)
        diff = np.abs(a - b)
        row = {"output": key, "max_abs": float(diff.max()), "mean_abs": float(diff.mean()),
               "frac_over_1e-4": float(np.mean(diff > 1e-4))}
        if key.endswith(("raster/depth", "raster_guard/depth", "_depth")):
            rel = diff / np.maximum(np.abs(a), 1e-30)
            row["max_rel"] = float(rel.max())
            row["ok"] = bool(rel.max() <= TOL["max_rel_depth"])
        elif key.endswith(("raster/mask", "raster/triangle_id", "raster_guard/mask", "_triangle")):
            row["ok"] = bool(np.array_equal(a, b))
        else:
            row["ok"] = bool(row["mean_abs"] <= TOL["mean_abs"] and row["frac_over_1e-4"] <= TOL["frac_over_1e-4"])
        rows.append(row)
    return rows


def main():
    p = base_parser(__doc__, mesh=None, timing=False)
    p.add_argument("--scenes", type=scene_names, default=["courtyard", "bunny"],
                   help="comma-separated: bunny (the Stanford bunny) and/or built-in scene names "
                        "(default courtyard,bunny)")
    p.add_argument("--save", type=Path, help="compute on the CPU and save the results here (.npz)")
    p.add_argument("--compare", type=Path, help="compute on --device (CUDA) and compare with these CPU results")
    args = p.parse_args()
    if bool(args.save) == bool(args.compare):
        p.error("give exactly one of --save or --compare")
    if args.save:
        res = run_all(args, "cpu")
        np.savez_compressed(args.save, **res)
        print(f"saved {len(res)} CPU outputs to {args.save}")
        return
    dev = pick_device(args.device)
    if not args.compare.is_file():
        fail(f"--compare: {args.compare} does not exist (write it with --save where the CPU backend runs)")
    cpu = dict(np.load(args.compare))
    cuda = run_all(args, dev, inputs=cpu)
    rows = compare(cpu, cuda)
    print(f"device: {describe_device(dev)}; tolerances {TOL}")
    print_table("CPU vs CUDA, kernel by kernel", rows, ["output", "max_abs", "mean_abs", "frac_over_1e-4", "max_rel", "ok"])
    print(f"\n{sum(r['ok'] for r in rows)} of {len(rows)} outputs within tolerance")
    write_json(args.json, record(dev, describe_device(dev), tolerances=TOL, rows=rows))


if __name__ == "__main__":
    main()
