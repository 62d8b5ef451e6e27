"""Ray throughput of the reference and of the hybrid estimator's fallback, per option.

    python -m benchmarks.rays [DATA_DIR] [--json PATH] [--quick] [--scene NAME]

On the full Dragon (871k triangles) at 800x600, radius a quarter of its width:

* the reference's trace (:class:`hbao_warp.reference.RayTracer`, one launch of ``--rays``
  stratified rays a covered pixel) for every BVH constructor (``sah``, ``median``, ``lbvh``;
  on the CPU Warp builds ``lbvh`` as ``sah``),
  pixel order (``rows``, ``tiles``) and query: the closest hit with quadratic attenuation, and
  without attenuation the any-hit query against the closest hit;
* the hybrid estimator ("horizon" 8 x 8, ``--fallback-rays`` rays a wedge) per BVH constructor:
  the AO launch with the automatic flags and with every slice traced, against the screen-space
  launch alone; the fraction of pixels and slices flagged; the fallback's rays a second (the
  traced rays over the time the hybrid adds to the screen-space launch, and over the whole launch
  where everything is traced);
* the error of the screen-space image, the hybrid's and the all-traced one against a reference of
  ``--reference-rays`` stratified rays a pixel (RMSE with the reference's noise removed, bias).

Rays a second are rays traced over GPU time from CUDA events after warm-up (wall clock on the
CPU, labelled); ``--quick`` measures a 96x72 image with fewer rays and repeats, to check the script
end to end.
"""

from __future__ import annotations

import time

import warp as wp

from hbao_warp import HBAOParams, metrics
from hbao_warp.ao.api import AOLaunch
from hbao_warp.ao.hybrid import view_mesh
from hbao_warp.params import reference_settings
from hbao_warp.raster import rasterize
from hbao_warp.reference import BVH_CONSTRUCTORS, RAY_ORDERS, RayTracer, reference_ao
from hbao_warp.timing import time_gpu

from .common import (base_parser, benchmark_camera, describe_device, load_benchmark_scene, parse_size, pick_device,
                     print_table, provenance, write_json)

FULL_SIZE = (800, 600)
QUICK_SIZE = (96, 72)
# (label, attenuation, any-hit): the queries the reference makes.
QUERIES = (("closest, quadratic", "quadratic", False), ("any-hit, none", "none", True),
           ("closest, none", "none", False))


def _grays(rays: int, ms: float) -> float:
    return rays / (ms * 1e-3) / 1e9 if ms > 0 else float("nan")


def measure_reference(scene, camera, gbuffer, radius, dev, rays, warmup, repeats) -> list[dict]:
    covered = int(gbuffer.mask.numpy().sum())
    rows = []
    for bvh in BVH_CONSTRUCTORS:
        # Built once here (and timed: wall clock, the CPU constructors run on the host); every
        # tracer below takes it from the view-mesh cache.
        t0 = time.perf_counter()
        view_mesh(scene, camera, dev, bvh)
        wp.synchronize_device(dev)
        build_s = time.perf_counter() - t0
        for label, attenuation, anyhit in QUERIES:
            for order in RAY_ORDERS:
                tracer = RayTracer(scene, camera, radius, "uniform", attenuation, gbuffer=gbuffer, device=dev, bvh=bvh,
                                   order=order, anyhit=anyhit)
                ms = time_gpu(lambda: tracer.trace(rays, 0, 0, True), dev, warmup=warmup, repeats=repeats)["median_ms"]
                rows.append({"bvh": bvh, "order": order, "query": label, "rays": covered * rays, "ms": ms,
                             "grays_per_s": _grays(covered * rays, ms), "bvh_build_s": build_s})
    return rows


def measure_hybrid(scene, gbuffer, params, dev, warmup, repeats) -> list[dict]:
    screen = AOLaunch(gbuffer, params.replace(fallback_rays=0), device=dev)
    screen_ms = time_gpu(screen.run, dev, warmup=warmup, repeats=repeats)["median_ms"]
    rows = []
    for bvh in BVH_CONSTRUCTORS:
        for slices in ("auto", "all"):
            launch = AOLaunch(gbuffer, params.replace(fallback_slices=slices), device=dev, scene=scene, bvh=bvh)
            ms = time_gpu(launch.run, dev, warmup=warmup, repeats=repeats)["median_ms"]
            stats = launch.fallback_stats()
            added = ms - screen_ms if slices == "auto" else ms
            rows.append({"bvh": bvh, "slices": slices, "fallback_rays": params.fallback_rays, "ms": ms,
                         "screen_ms": screen_ms, "pixels_flagged": stats.pixels, "slices_flagged": stats.slices,
                         "rays": stats.rays, "grays_per_s": _grays(stats.rays, added)})
    return rows


def measure_accuracy(scene, camera, gbuffer, params, dev, samples) -> list[dict]:
    settings = reference_settings(params.estimator, params, params.sector_weighting)
    # Eight batches at least: the stratified reference estimates its noise from their spread.
    ref = reference_ao(scene, camera, params.radius, samples=samples, batch=max(1, samples // 8),
                       sampler="stratified", gbuffer=gbuffer, device=dev, **settings)
    rows = []
    for label, changes in (("screen", {"fallback_rays": 0}), ("hybrid auto", {}),
                           ("hybrid all", {"fallback_slices": "all"})):
        image = AOLaunch(gbuffer, params.replace(**changes), device=dev, scene=scene).run().numpy()
        score = metrics.compare(image, ref.visibility, ref.mask, ref_stderr=ref.stderr)
        rows.append({"image": label, "rmse": score["rmse"], "rmse_corrected": score["rmse_corrected"],
                     "bias": score["bias"], "reference_rays": ref.samples})
    return rows


def main(argv=None) -> None:
    p = base_parser(__doc__.split("\n\n")[0])
    p.add_argument("--quick", action="store_true", help=f"a {QUICK_SIZE[0]}x{QUICK_SIZE[1]} image, fewer rays and "
                                                        "repeats: checks the script end to end")
    p.add_argument("--size", type=parse_size, default=None, help="WIDTHxHEIGHT (default 800x600; --quick 96x72)")
    p.add_argument("--rays", type=int, default=None, help="reference rays a pixel per launch (default 64; --quick 4)")
    p.add_argument("--fallback-rays", type=int, default=None,
                   help="hybrid rays a traced wedge (default 8; --quick 2)")
    p.add_argument("--reference-rays", type=int, default=None,
                   help="rays a pixel of the reference the images are scored against (default 256; --quick 64)")
    p.set_defaults(repeats=10, warmup=2)  # 18 reference cases of tens of ms each on the full Dragon
    args = p.parse_args(argv)
    quick = args.quick
    width, height = args.size or (QUICK_SIZE if quick else FULL_SIZE)
    rays = args.rays if args.rays is not None else (4 if quick else 64)
    fallback_rays = args.fallback_rays if args.fallback_rays is not None else (2 if quick else 8)
    repeats = 2 if quick else args.repeats
    warmup = 1 if quick else args.warmup
    if rays < 1:
        p.error(f"--rays must be a positive integer, got {rays}")
    reference_rays = args.reference_rays if args.reference_rays is not None else (64 if quick else 256)
    if not 1 <= reference_rays <= 65536:
        p.error(f"--reference-rays must be an integer in [1, 65536], got {reference_rays}")
    if fallback_rays < 1:
        p.error(f"--fallback-rays must be an integer in [1, 256] (the hybrid is measured), got {fallback_rays}")
    dev = pick_device(args.device)
    name, scene = load_benchmark_scene(args)
    camera = benchmark_camera(args, scene, width, height)
    try:
        params = HBAOParams(blur_radius=0, fallback_rays=fallback_rays)
    except ValueError as error:
        p.error(str(error).replace("fallback_rays", "--fallback-rays"))
    radius = params.resolve_radius(scene.width)
    params = params.replace(radius=radius)
    gbuffer = rasterize(scene, camera, device=dev)
    covered = int(gbuffer.mask.numpy().sum())

    reference = measure_reference(scene, camera, gbuffer, radius, dev, rays, warmup, repeats)
    hybrid = measure_hybrid(scene, gbuffer, params, dev, warmup, repeats)
    accuracy = measure_accuracy(scene, camera, gbuffer, params, dev, reference_rays)
    print(f"{name}: {len(scene.faces)} triangles, {width}x{height}, {covered} covered pixels, R = {radius:.4g}; "
          f"{describe_device(dev)}")
    print_table(f"Reference trace, {rays} rays a pixel", reference,
                ["bvh", "order", "query", "ms", "grays_per_s", "bvh_build_s"])
    print_table(f"Hybrid 'horizon' {params.directions}x{params.steps}, {fallback_rays} rays a wedge", hybrid,
                ["bvh", "slices", "ms", "screen_ms", "pixels_flagged", "slices_flagged", "rays", "grays_per_s"])
    print_table(f"Error against the reference ({reference_rays} stratified rays a pixel)", accuracy,
                ["image", "rmse", "rmse_corrected", "bias"])
    write_json(args.json, {
        "device": describe_device(dev), **provenance(), "scene": name, "triangles": int(len(scene.faces)),
        "resolution": [width, height], "covered_pixels": covered, "radius": radius, "quick": quick,
        "reference_rays_per_pixel": rays, "clock": "cuda-events" if dev.is_cuda else "cpu-wall",
        "repeats": repeats, "warmup": warmup, "params": params.to_dict(),
        "reference": reference, "hybrid": hybrid, "accuracy": accuracy,
    })


if __name__ == "__main__":
    main()
