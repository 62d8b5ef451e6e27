"""Every estimator in one harness: HBAO (horizon, split), GTAO, the visibility bitmask and
Shanmugam-Okan, at 1920x1080 on the full Dragon, inside the "room" builtin and on the "thin" one
(rails, leaves and a floating plate over a grazing floor).

    python -m benchmarks.estimators [DATA_DIR] [--device cuda:0] [--width 1920 --height 1080] [--figures DIR]
    python -m benchmarks.estimators --scenes room,thin      # built-in scenes only: no data folder needed

For each scene: one G-buffer, then for each estimator and each directions x steps of the grid the
GPU time of the raw AO pass (CUDA events, median of ``--repeats`` after ``--warmup``) and its error
against the ray-traced reference of the same weighting and attenuation
(``hbao_warp.params.reference_settings``: uniform for HBAO, cosine for the others; the bitmask
has no falloff). The default attenuation is "none", the one falloff all five estimate in the same
way, so each scene needs only two references (uniform and cosine, computed once). The bitmask is
also run at three thicknesses. Radius: a quarter of the scene's width (the seed's choice).

Every row gets RMSE, MAE, signed bias (estimate - reference; negative = too dark) and max error
over covered pixels; the Pareto front (time against RMSE, over all estimators of a scene) gets
SSIM as well, and with ``--flip`` the full :func:`hbao_warp.metrics.compare` (FLIP included, slow
at 1080p). The front is printed last. ``--figures DIR`` writes, per scene and estimator at the middle
grid point, the AO, its reference and their signed error (``DIR/<scene>_<estimator>.png``, the
error scale fixed at +-0.3 so that the pictures compare).

Samples per pixel: HBAO directions x steps (+ one normal ray per direction for split), GTAO and
bitmask 2 x slices x steps (each slice marches both sides), S-O directions x steps.
"""

import time
from pathlib import Path

import numpy as np

from benchmarks.common import (DRAGON, DRAGON_VIEW, base_parser, describe_device, mesh_path, pick_device, print_table,
                               write_json)
from hbao_warp import Camera, HBAOParams, builtin_camera, builtin_scene
from hbao_warp.timing import time_gpu
from hbao_warp.ao import estimate
from hbao_warp.ao.kernels import THICKNESS_FRACTION
from hbao_warp.metrics import compare, error_map, ssim
from hbao_warp.params import reference_settings
from hbao_warp.raster import rasterize
from hbao_warp.reference import reference_ao
from hbao_warp.scene import load_scene
from hbao_warp.sweep import pareto

ESTIMATORS = ("horizon", "split", "gtao", "bitmask", "ssao_so")
EXTRA_THICKNESS = (0.1, 0.5)  # fractions of R, besides the default, at one grid point
COLUMNS = ["scene", "estimator", "config", "spp", "reference", "ms", "rmse", "mae", "bias", "max_abs"]


def int_list(text: str) -> list[int]:
    values = [int(v) for v in text.split(",") if v.strip()]
    if not values or min(values) < 1:
        raise ValueError(f"expected a comma-separated list of integers >= 1, got {text!r}")
    return values


def samples_per_pixel(estimator: str, directions: int, steps: int) -> int:
    if estimator in ("gtao", "bitmask"):
        return 2 * directions * steps
    if estimator == "split":
        return directions * (steps + steps)  # horizon steps + one normal ray of up to `steps` steps
    return directions * steps


def scene_and_camera(name: str, args):
    if name == "dragon":
        scene = load_scene(mesh_path(args, args.mesh, instead="--scenes room,thin"))
        return scene, Camera.frame(scene, args.width, args.height, direction=DRAGON_VIEW)
    return builtin_scene(name), builtin_camera(name, args.width, args.height)


def cases(args):
    """(estimator, directions, steps, extras, label) for every configuration of one scene."""
    for estimator in ESTIMATORS:
        for d in args.directions:
            for s in args.steps:
                yield estimator, d, s, {}, f"{d}x{s}"
    d, s = args.directions[len(args.directions) // 2], args.steps[len(args.steps) // 2]
    for fraction in EXTRA_THICKNESS:
        yield "bitmask", d, s, {"thickness_fraction": fraction}, f"{d}x{s} t={fraction:g}R"


def main():
    p = base_parser(__doc__, mesh=None)
    p.set_defaults(repeats=20, warmup=3)
    p.add_argument("--mesh", default=DRAGON, help="the Dragon, relative to DATA_DIR or absolute")
    p.add_argument("--scenes", default="dragon,room,thin",
                   help="comma-separated: dragon (the Stanford Dragon, --mesh) and/or built-in scene names")
    p.add_argument("--width", type=int, default=1920)
    p.add_argument("--height", type=int, default=1080)
    p.add_argument("--directions", type=int_list, default=[4, 8, 16], help="grid of directions (slices)")
    p.add_argument("--steps", type=int_list, default=[4, 8, 16], help="grid of steps per direction (side)")
    p.add_argument("--attenuation", default="none", choices=["none", "linear", "quadratic"])
    p.add_argument("--reference-samples", type=int, default=256, help="rays per pixel of each reference")
    p.add_argument("--flip", action="store_true", help="full metrics.compare (FLIP too) on the Pareto front")
    p.add_argument("--figures", type=Path, default=None, help="write AO / reference / error pictures here")
    args = p.parse_args()
    if args.repeats < 1 or args.warmup < 0:
        p.error("--repeats must be >= 1 and --warmup >= 0")
    dev = pick_device(args.device)
    device = describe_device(dev)  # once: on CUDA it runs nvidia-smi
    started = time.perf_counter()
    rows, fronts, references = [], [], []

    for name in [s.strip() for s in args.scenes.split(",") if s.strip()]:
        scene, camera = scene_and_camera(name, args)
        gbuffer = rasterize(scene, camera, device=dev)
        mask = gbuffer.mask.numpy().astype(bool)
        radius = 0.25 * scene.width
        base = HBAOParams(radius=radius, attenuation=args.attenuation, normal_rays=1, blur_radius=0)
        refs = {}

        def reference_for(settings):
            key = (settings["weighting"], settings["attenuation"])
            if key not in refs:
                ref = reference_ao(scene, camera, radius, samples=args.reference_samples, gbuffer=gbuffer,
                                   device=dev, sampler="stratified", **settings)
                refs[key] = ref
                references.append({"scene": name, "reference": "/".join(key), "samples": ref.samples,
                                   "max_stderr": ref.max_stderr, "mean_A": float(ref.visibility[mask].mean()),
                                   "ms": ref.elapsed_ms})
            return refs[key]

        scene_rows = []
        figure_label = f"{args.directions[len(args.directions) // 2]}x{args.steps[len(args.steps) // 2]}"
        for estimator, d, s, extras, label in cases(args):
            params = base.replace(directions=d, steps=s)
            if "thickness_fraction" in extras:
                params = params.replace(thickness=extras["thickness_fraction"] * radius)
            settings = reference_settings(estimator, params)
            ref = reference_for(settings)

            def run(estimator=estimator, params=params):
                return estimate(gbuffer, params, estimator, device=dev)

            ao = run().numpy()
            timing = time_gpu(run, dev, args.warmup, args.repeats)
            err = error_map(ao, ref.visibility, mask)[mask].astype(np.float64)
            row = {
                "scene": name, "estimator": estimator, "config": label, "spp": samples_per_pixel(estimator, d, s),
                "reference": "/".join((settings["weighting"], settings["attenuation"])),
                "ms": timing["median_ms"], "rmse": float(np.sqrt(np.mean(err**2))), "mae": float(np.mean(np.abs(err))),
                "bias": float(np.mean(err)), "max_abs": float(np.max(np.abs(err))), "mean_A": float(ao[mask].mean()),
                "clock": timing["clock"], "_run": run, "_ref": ref,
            }
            scene_rows.append(row)
            # Saved with every row: a run stopped at a time limit keeps what it measured.
            write_json(args.json, {"device": device, "rows": [
                {k: v for k, v in r.items() if not k.startswith("_")} for r in rows + scene_rows], "complete": False})
            if args.figures is not None and label == figure_label:
                from hbao_warp.figures import image_grid, savefig  # matplotlib, only where pictures are asked for

                fig = image_grid(ao, ref.visibility, mask, limit=0.3,
                                 titles=(f"{estimator} {label}", f"reference ({row['reference']})",
                                         f"signed error: bias {row['bias']:+.3f}, RMSE {row['rmse']:.3f}"),
                                 title=f"{name}, {args.width}x{args.height}")
                savefig(fig, args.figures / f"{name}_{estimator}.png", dpi=100)
            print(f"  {name} {estimator} {label}: {row['ms']:.3f} ms, rmse {row['rmse']:.4f}", flush=True)

        front = pareto(scene_rows, x="ms", y="rmse")
        for row in front:
            ao = row["_run"]().numpy()
            if args.flip:
                full = compare(ao, row["_ref"].visibility, mask)
                row.update({k: full[k] for k in ("ssim", "psnr", "flip") if k in full})
            else:
                row["ssim"] = ssim(ao, row["_ref"].visibility, mask)
        print(f"\n{name}: {scene.num_triangles} triangles, {args.width}x{args.height}, radius {radius:.4g} "
              f"(a quarter of width {scene.width:.4g}), {int(mask.sum())} covered pixels; default bitmask "
              f"thickness {THICKNESS_FRACTION:g} R")
        print_table(f"{name}: every estimator (median ms of the raw AO pass; errors against the matching reference)",
                    scene_rows, COLUMNS[1:] + ["mean_A"])
        rows += scene_rows
        fronts += front

    for row in rows:
        row.pop("_run"), row.pop("_ref")
    print(f"\ndevice: {device}; {args.repeats} timed runs per median after {args.warmup} warm-up")
    print_table("references (ray-traced, stratified)", references,
                ["scene", "reference", "samples", "max_stderr", "mean_A", "ms"])
    print_table("Pareto front per scene: time against RMSE over all estimators, each against its own reference",
                fronts, COLUMNS + ["ssim"] + (["flip"] if args.flip else []))
    print(f"\ntotal {time.perf_counter() - started:.1f} s")
    write_json(args.json, {"device": device, "args": {k: str(v) for k, v in vars(args).items()},
                           "references": references, "rows": rows, "pareto": [
                               {k: v for k, v in r.items() if not k.startswith("_")} for r in fronts], "complete": True})


if __name__ == "__main__":
    main()
