"""Performance of the AO kernels on the full Dragon (or a built-in ``--scene``), each against its
gather floor, in one run.

    python -m benchmarks.perf [DATA_DIR] [--device cuda:0] [--quick] [--json perf.json]
    python -m benchmarks.perf --scene courtyard --quick  # a built-in scene: no data folder needed
    python -m benchmarks.perf --cpu-smoke --scene courtyard  # tiny images on the CPU: the script end to end

Run from the repository root. Sections, printed as they finish (the JSON is rewritten after each
one). Kernel variants: "generic", the kernel :func:`hbao_warp.ao.make_kernel` generates for the
estimator, and, for "horizon", "fast" (HBAOParams.fast_math: the lean fast-math kernel of
hbao_warp.ao.lean, equal to float32 rounding) and "deinterleaved fast" (the same on 4x4 layers).
Every module is compiled first, in parallel.
1. the device's measured FP32 FMA rate;
2. per resolution (800x600, 1920x1080, 3840x2160): raster, blur and composite, then for 8x8 and
   16x16, every built-in estimator ("horizon" and "split" with 1 normal ray, "gtao", "bitmask",
   "ssao_so"), each variant: the AO pass, its gather floor (for a generated kernel the generated
   floor, ``make_kernel(estimator, floor=True)``: the same texel reads without the AO math; for
   "split", which marches its own rays, the "horizon" floor with Ns * (1 + normal_rays) reads per
   direction, since its own addresses depend on the horizon it finds), AO / floor, and the
   agreement of the image with the generic one; and the whole frame (raster, 8x8 horizon AO, blur,
   composite) captured as one graph, per variant;
3. half resolution against full at 4K (8x8 horizon): time ratio, the downsample / half-res AO /
   upsample stages, RMSE of the blurred images to each other and to a converged answer
   (32 x 32, no jitter, full resolution);
4. deinterleaved against interleaved at 4K with twice the default radius, 8x8 and 16x16: time
   ratio against the interleaved kernel with the same arithmetic, RMSE of the blurred images,
   mean A;
5. vectorised PyTorch against Warp at 1080p (8x8 horizon, the same noise): time ratio, agreement;
6. the ray-traced reference at equal RMSE at 800x600: a ground truth of 1024 stratified rays per
   pixel (HBAO's weighting and attenuation), the reference's tracing launch with N = 1, 2, 4, ...
   256 rays (another seed; the BVH built outside the timing), RMSE and time per N; HBAO "horizon"
   4x4, 8x8 and 16x16, generic and fast, raw and blurred: RMSE, time, and the N and time at which
   the ray tracer reaches the same RMSE (bracketed by powers of two and log-interpolated);
7. a summary against the targets, last.

Timing: GPU time from CUDA events, median of --repeats runs after --warmup. On CUDA each stage is
captured in a CUDA graph of k back-to-back launches (k chosen so one replay lasts about 1 ms) and
the median replay time is divided by k, so Python's launch overhead is not in the numbers (it is
in the "eager" frame column). Inputs stay resident in L2 across those k launches where they fit,
as a G-buffer just written by the rasteriser would be. Outputs are allocated before timing.
--cpu-smoke replays graphs on the CPU too (Warp records them there), so every path runs.
The ray tracer's launches (tens of ms at 256 rays) take at most 20 timed runs after at most 2.
"""

from __future__ import annotations

import math
import time
import traceback

import numpy as np
import warp as wp

# Nothing here is differentiated: skipping the adjoint code halves every module's compile time.
# Set before hbao_warp defines its kernels, because a module takes its options when created.
wp.config.enable_backward = False

from benchmarks.common import (base_parser, benchmark_camera, describe_device, load_benchmark_scene,  # noqa: E402
                               pick_device, print_table, provenance, write_json)
from hbao_warp import HBAOParams  # noqa: E402
from hbao_warp.timing import fp32_rate, time_gpu  # noqa: E402
from hbao_warp.ao import AOPlan, hbao_raw, make_kernel  # noqa: E402
from hbao_warp.ao import deinterleave, lean  # noqa: E402
from hbao_warp.ao.estimators import BUILTIN  # noqa: E402
from hbao_warp.ao.plan import horizon_noise  # noqa: E402
from hbao_warp.blur import bilateral_blur, bilateral_pass_kernel, blur_kernel  # noqa: E402
from hbao_warp.composite import blur_composite, composite, composite_kernel, fused_kernel  # noqa: E402
from hbao_warp.metrics import error_map  # noqa: E402
from hbao_warp.raster import Rasterizer  # noqa: E402

T0 = time.perf_counter()
TARGETS = []  # (target, measured text, met) rows of the final summary


def log(msg: str) -> None:
    print(f"[{time.perf_counter() - T0:7.1f} s] {msg}", flush=True)


def rmse(a, b, mask) -> float:
    return float(np.sqrt(np.mean((np.asarray(a, np.float64)[mask] - np.asarray(b, np.float64)[mask]) ** 2)))


# ---------------------------------------------------------------------------------------------
# Timing
# ---------------------------------------------------------------------------------------------
class StageClock:
    """Times a launch-only callable: CUDA graph of k launches on CUDA (eager if capture fails),
    wall clock on the CPU. Returns {"ms", "min_ms", "clock", "k"}."""

    def __init__(self, dev, warmup: int, repeats: int, graphs: bool = True):
        self.dev, self.warmup, self.repeats = dev, warmup, repeats
        self.graphs = graphs  # Warp also captures and replays graphs on the CPU (--cpu-smoke checks the path)
        self.failures = 0

    def __call__(self, fn, target_ms: float = 1.0, max_k: int = 20) -> dict:
        dev = self.dev
        fn()  # loads (compiles) every module it needs, outside any capture
        wp.synchronize_device(dev)
        if self.graphs:
            try:
                estimate = time_gpu(fn, dev, warmup=1, repeats=3)["median_ms"]
                k = int(min(max_k, max(1, math.ceil(target_ms / max(estimate, 1e-4)))))
                with wp.ScopedCapture(device=dev, force_module_load=False) as capture:
                    for _ in range(k):
                        fn()
                graph = capture.graph
                t = time_gpu(lambda: wp.capture_launch(graph), dev, warmup=self.warmup, repeats=self.repeats)
                kind = "cuda-graph" if dev.is_cuda else "cpu-graph"
                return {"ms": t["median_ms"] / k, "min_ms": t["min_ms"] / k, "clock": kind, "k": k}
            except Exception as exc:  # this stage is timed eagerly; the next one tries a graph again
                self.failures += 1
                log(f"graph capture failed ({type(exc).__name__}: {exc}); timing this stage eagerly")
        t = time_gpu(fn, dev, warmup=self.warmup, repeats=self.repeats)
        return {"ms": t["median_ms"], "min_ms": t["min_ms"], "clock": t["clock"] + ("-eager" if dev.is_cuda else ""), "k": 1}

    def eager(self, fn) -> float:
        return time_gpu(fn, self.dev, warmup=self.warmup, repeats=self.repeats)["median_ms"]


def attempt(what: str, fn, default=None):
    """Run one case; a failure is printed and the run goes on."""
    try:
        return fn()
    except Exception as exc:
        log(f"FAILED {what}: {type(exc).__name__}: {exc}")
        traceback.print_exc(limit=4)
        return default


# ---------------------------------------------------------------------------------------------
# Blur and composite into preallocated buffers (the library calls allocate their outputs)
# ---------------------------------------------------------------------------------------------
class Post:
    """Blur and composite of one G-buffer into buffers allocated once, through the library's
    functions: bilateral_blur then composite, or blur_composite (the vertical pass and the shading
    in one launch, what Frame.run does)."""

    def __init__(self, gbuffer, params: HBAOParams, dev):
        self.g, self.dev, self.params = gbuffer, dev, params
        shape = tuple(gbuffer.depth.shape)
        self.shape = shape
        self.tmp = wp.empty(shape, dtype=float, device=dev)
        self.blurred = wp.empty(shape, dtype=float, device=dev)
        self.rgb = wp.empty(shape, dtype=wp.vec3, device=dev)

    def blur(self, src, fast_math: bool = False):
        p = self.params
        return bilateral_blur(src, self.g, p.blur_radius, p.blur_sharpness, device=self.dev, out=self.blurred,
                              scratch=self.tmp, fast_math=fast_math)

    def composite(self, ao):
        return composite(ao, self.g, device=self.dev, out=self.rgb)

    def blur_composite(self, src, fast_math: bool = False):
        p = self.params
        return blur_composite(src, self.g, p.blur_radius, p.blur_sharpness, self.blurred, self.tmp, self.rgb,
                              device=self.dev, fast_math=fast_math)

    def check(self, raw) -> float:
        """Largest difference of the fused blur + composite from the two separate calls."""
        rgb = self.composite(self.blur(raw)).numpy()
        blurred = self.blurred.numpy()
        self.blur_composite(raw)
        return float(max(np.abs(self.rgb.numpy() - rgb).max(), np.abs(self.blurred.numpy() - blurred).max()))


# ---------------------------------------------------------------------------------------------
# Variants and their compilation
# ---------------------------------------------------------------------------------------------
# The settings every timing is made at, pinned so that a change of HBAOParams' defaults does not
# change what a run measures (runs before and after such a change stay comparable).
TIMED = {"angle_bias": 10.0, "blur_radius": 4, "blur_sharpness": 40.0, "guard_band": 0}

VARIANTS = {"generic": {}, "fast": {"fast_math": True}, "deinterleaved fast": {"fast_math": True, "deinterleaved": True}}


# Every built-in estimator; "horizon" and "split" are HBAO's two formulations.
ESTIMATORS = tuple(BUILTIN)


def estimator_params(base: HBAOParams, estimator: str, **changes) -> HBAOParams:
    """``base`` set to the built-in ``estimator`` (HBAO's formulations with 1 normal ray) and ``changes``."""
    if estimator in ("horizon", "split"):
        return base.replace(estimator="hbao", formulation=estimator, normal_rays=1, **changes)
    return base.replace(estimator=estimator, **changes)


def variants_for(form: str, deinterleaved: bool = False) -> list[str]:
    if form != "horizon":  # fast_math and deinterleaved are "horizon" only
        return ["generic"]
    return ["generic", "fast"] + (["deinterleaved fast"] if deinterleaved else [])


def generated_kernels() -> list:
    """Every kernel :func:`~hbao_warp.ao.make_kernel` generates for the built-in estimators: each
    one, and the floor of each that marches the screen (the others have none)."""
    kernels = []
    for estimator in BUILTIN.values():
        kernels.extend({id(k): k for k in (make_kernel(estimator, shape=shape) for shape in ((600, 800), (2160, 3840)))}.values())
        if estimator.march == "screen":
            kernels.append(make_kernel(estimator, floor=True))
    return kernels


def precompile(dev) -> dict:
    """Define every kernel the run launches and compile all their modules at once, in parallel
    (``wp.force_load``): on a fresh machine each module is seconds of compiler time."""
    import os

    from hbao_warp import raster, reference
    from hbao_warp.ao import kernels as ao_kernels
    from hbao_warp.ao import plan, upsample

    kernels = [*generated_kernels(), ao_kernels.depth_normals_kernel, bilateral_pass_kernel, composite_kernel,
               raster._raster_kernel, plan.pack_depth_kernel, plan.horizon_noise_kernel,
               upsample.downsample_kernel, upsample.downsample_pairs_kernel, upsample.upsample_kernel,
               upsample.upsample_words_kernel,
               *upsample.fast_math_kernels(),
               *[blur_kernel(fast_math, layout, horizontal) for fast_math in (False, True)
                 for layout, horizontal in (("pixels", True), ("words", True), ("words", False))],
               fused_kernel(False), fused_kernel(True),
               deinterleave.deinterleave_layers_kernel, deinterleave.deinterleave_words_kernel,
               *[lean.lean_kernel(layout, fast_math, floor, cap)
                 for (fast_math, layout), bands in [*((key, ((0, 0, "auto"),)) for key in lean.DEFAULTS),
                                                    *lean.SIZE_REGISTERS.items()]
                 for _, _, cap in bands for floor in (False, True)]]
    modules = list({id(m): m for m in [*(k.module for k in kernels), wp.get_module(reference.__name__)]}.values())
    workers = max(1, min(16, os.cpu_count() or 1))
    t0 = time.perf_counter()
    wp.force_load(device=dev, modules=modules, max_workers=workers)
    seconds = time.perf_counter() - t0
    log(f"compiled/loaded {len(modules)} modules in {seconds:.1f} s with {workers} threads")
    return {"modules": len(modules), "seconds": seconds, "threads": workers}


# ---------------------------------------------------------------------------------------------
# Sections
# ---------------------------------------------------------------------------------------------
def section_fp32(dev, cfg) -> dict:
    r = fp32_rate(dev) if dev.is_cuda else fp32_rate(dev, threads=2048, iterations=512, repeats=3)
    out = {k: r[k] for k in ("gflops", "ms", "threads", "iterations", "clock")}
    log(f"FP32 FMA rate: {out['gflops']:.1f} GFLOP/s ({out['threads']} threads x {out['iterations']} iterations x 8 chains, "
        f"{out['ms']:.3f} ms)")
    return out


def resolution_cases(subject, width, height, cfg, clock, dev) -> dict:
    scene, camera = subject.scene, subject.camera(width, height)
    radius = 0.25 * scene.width
    rasterizer = Rasterizer(scene, camera, device=dev)
    g = rasterizer.run()
    mask = g.mask.numpy().astype(bool)
    log(f"{width}x{height}: {int(mask.sum())} covered pixels")
    base = HBAOParams(radius=radius, **TIMED)
    post = Post(g, base, dev)
    res = {"width": width, "height": height, "covered": int(mask.sum()), "radius": radius, "rows": [], "frames": []}
    res["raster"] = attempt("raster", lambda: clock(rasterizer.run))
    ref = AOPlan(g, base, device=dev).run()
    res["post_check_max_diff"] = attempt("post check", lambda: post.check(ref))
    if res["post_check_max_diff"] not in (None, 0.0):
        log(f"note: the fused blur + composite differs from the separate passes by {res['post_check_max_diff']:.3g}")
    res["blur"] = attempt("blur", lambda: clock(lambda: post.blur(ref)))
    res["blur_fast"] = attempt("blur (fast math)", lambda: clock(lambda: post.blur(ref, fast_math=True)))
    res["composite"] = attempt("composite", lambda: clock(lambda: post.composite(post.blurred)))
    res["blur_composite_fast"] = attempt("blur + composite fused (fast math)",
                                         lambda: clock(lambda: post.blur_composite(ref, fast_math=True)))
    stage_ms = {k: (res[k] or {}).get("ms") for k in ("raster", "blur", "composite")}

    floor_out = wp.empty(tuple(g.depth.shape), dtype=float, device=dev)
    for d, s in cfg["configs"]:
        for form in ESTIMATORS:
            images = {}
            for variant in variants_for(form, deinterleaved=True):
                name = f"{width}x{height} {d}x{s}{'x1' if form == 'split' else ''} {form} {variant}"

                def one_case():
                    params = estimator_params(base, form, directions=d, steps=s, **VARIANTS[variant])
                    plan = AOPlan(g, params, device=dev)
                    t0 = time.perf_counter()
                    out = plan.run()
                    wp.synchronize_device(dev)
                    first_call_s = time.perf_counter() - t0
                    images[variant] = out.numpy()
                    t_ao = clock(plan.run)
                    floor_steps = s if form == "horizon" else s * (1 + params.normal_rays)
                    t_floor = clock(lambda: plan.inner.floor(floor_out, steps=floor_steps))
                    row = {"case": name, "res": f"{width}x{height}", "config": f"{d}x{s}" + ("x1" if form == "split" else ""),
                           "estimator": form, "variant": variant, "ao_ms": t_ao["ms"], "floor_ms": t_floor["ms"],
                           "ao/floor": t_ao["ms"] / t_floor["ms"], "k": t_ao["k"], "clock": t_ao["clock"],
                           "first_call_s": first_call_s, "mean_A": float(images[variant][mask].mean())}
                    blur_key = "blur_fast" if params.fast_math else "blur"
                    stage = dict(stage_ms, blur=(res.get(blur_key) or {}).get("ms"))
                    row["frame_sum_ms"] = None if None in stage.values() else t_ao["ms"] + sum(stage.values())
                    if variant != "generic" and "generic" in images:
                        diff = np.abs(images[variant] - images["generic"])
                        row["max_diff_vs_generic"] = float(diff.max())
                        row["frac_differing"] = float((diff > 1e-5).mean())  # of all pixels
                    if (d, s) == cfg["configs"][0] and form == "horizon":
                        fast_blur = bool(params.fast_math)

                        def frame():
                            rasterizer.run()
                            post.composite(post.blur(plan.run(), fast_math=fast_blur))

                        def fused_frame():  # as Frame.run: the blur's vertical pass and the composite fused
                            rasterizer.run()
                            post.blur_composite(plan.run(), fast_math=fast_blur)
                        for tag, fn in (("", frame), (" fused", fused_frame)):
                            t_frame = clock(fn)
                            res["frames"].append({"case": name + tag, "frame_ms": t_frame["ms"], "clock": t_frame["clock"],
                                                  "eager_frame_ms": clock.eager(fn)})
                    return row

                row = attempt(name, one_case)
                if row is not None:
                    res["rows"].append(row)
                    log(f"{name}: AO {row['ao_ms']:.4g} ms, floor {row['floor_ms']:.4g} ms, "
                        f"AO/floor {row['ao/floor']:.3g}, first call {row['first_call_s']:.1f} s")
    print_table(f"{width}x{height}: AO passes (median ms; raster {fmt(stage_ms['raster'])}, blur {fmt(stage_ms['blur'])} "
                f"(fast math {fmt((res.get('blur_fast') or {}).get('ms'))}), "
                f"composite {fmt(stage_ms['composite'])})", res["rows"],
                ["config", "estimator", "variant", "ao_ms", "floor_ms", "ao/floor", "frame_sum_ms", "max_diff_vs_generic",
                 "frac_differing", "mean_A", "k", "first_call_s"])
    if res["frames"]:
        print_table(f"{width}x{height}: whole frame (raster + AO + blur + composite)", res["frames"],
                    ["case", "frame_ms", "clock", "eager_frame_ms"])
    return res


def fmt(v) -> str:
    return "n/a" if v is None else f"{v:.4g}"


def blurred_numpy(raw, g, params, dev):
    return bilateral_blur(raw, g, params.blur_radius, params.blur_sharpness, device=dev).numpy()


def section_half(subject, width, height, cfg, clock, dev) -> dict:
    scene, camera = subject.scene, subject.camera(width, height)
    g = Rasterizer(scene, camera, device=dev).run()
    mask = g.mask.numpy().astype(bool)
    base = HBAOParams(radius=0.25 * scene.width, directions=8, steps=8, **TIMED)
    converged = hbao_raw(g, base.replace(directions=cfg["converged"], steps=cfg["converged"], jitter=False), device=dev).numpy()
    rows, images = [], {}
    # Each variant at both resolutions (the half-resolution pass runs the same AO kernel inside).
    variants = variants_for("horizon", deinterleaved=True)
    for res_name in ("full", "half"):
        for variant in variants:
            params = base.replace(ao_resolution=res_name, **VARIANTS[variant])
            plan = AOPlan(g, params, device=dev)
            raw = plan.run()
            images[(res_name, variant)] = blurred = blurred_numpy(raw, g, params, dev)
            t = clock(plan.run)
            row = {"resolution": res_name, "variant": variant, "ao_ms": t["ms"],
                   "rmse_vs_converged": rmse(blurred, converged, mask), "mean_A": float(blurred[mask].mean())}
            if res_name == "half":  # the stages inside the half-resolution pass
                half = plan.inner
                row["downsample_ms"] = clock(half.downsample)["ms"]
                row["half_ao_ms"] = clock(half.inner.run)["ms"]
                row["upsample_ms"] = clock(half.upsample)["ms"]
            rows.append(row)
    by = {(r["resolution"], r["variant"]): r for r in rows}
    for variant in variants:
        h, f = by[("half", variant)], by[("full", variant)]
        h["speedup_vs_full"] = f["ao_ms"] / h["ao_ms"]
        h["rmse_vs_full"] = rmse(images[("half", variant)], images[("full", variant)], mask)
        h["rmse_increase"] = h["rmse_vs_converged"] - f["rmse_vs_converged"]
    print_table(f"half vs full resolution at {width}x{height}, 8x8 horizon (blurred images; converged = "
                f"{cfg['converged']}x{cfg['converged']} no jitter)", rows,
                ["resolution", "variant", "ao_ms", "downsample_ms", "half_ao_ms", "upsample_ms", "speedup_vs_full",
                 "rmse_vs_converged", "rmse_increase", "rmse_vs_full", "mean_A"])
    return {"width": width, "height": height, "rows": rows}


def section_deinterleaved(subject, width, height, cfg, clock, dev) -> dict:
    scene, camera = subject.scene, subject.camera(width, height)
    g = Rasterizer(scene, camera, device=dev).run()
    mask = g.mask.numpy().astype(bool)
    radius = 0.5 * scene.width  # twice the default: a large footprint, where the cache matters
    rows = []
    floor_out = wp.empty(tuple(g.depth.shape), dtype=float, device=dev)
    for d, s in cfg["configs"]:
        base = HBAOParams(radius=radius, directions=d, steps=s, **TIMED)
        images = {}
        for variant, changes in (("interleaved generic", {}), ("interleaved fast", {"fast_math": True}),
                                 ("deinterleaved", {"deinterleaved": True}),
                                 ("deinterleaved fast", {"deinterleaved": True, "fast_math": True})):
            def one():
                params = base.replace(**changes)
                plan = AOPlan(g, params, device=dev)
                images[variant] = blurred_numpy(plan.run(), g, params, dev)
                t = clock(plan.run)
                t_floor = clock(lambda: plan.inner.floor(floor_out))
                row = {"config": f"{d}x{s}", "variant": variant, "ao_ms": t["ms"], "floor_ms": t_floor["ms"],
                       "ao/floor": t["ms"] / t_floor["ms"], "mean_A": float(images[variant][mask].mean())}
                if params.deinterleaved:
                    row["deinterleave_ms"] = clock(plan.inner.deinterleave)["ms"]
                return row

            row = attempt(f"deinterleaved section {d}x{s} {variant}", one)
            if row is not None:
                rows.append(row)
        by = {r["variant"]: r for r in rows if r["config"] == f"{d}x{s}"}
        # Each deinterleaved kernel against the interleaved one with the same arithmetic.
        for de_name, same in (("deinterleaved", "interleaved generic"), ("deinterleaved fast", "interleaved fast")):
            if de_name in by and same in by:
                de = by[de_name]
                de["speedup_same_math"] = by[same]["ao_ms"] / de["ao_ms"]
                de["rmse_same_math"] = rmse(images[de_name], images[same], mask)
                de["mean_A_diff"] = de["mean_A"] - by[same]["mean_A"]
                if "interleaved generic" in by:
                    de["speedup_vs_generic"] = by["interleaved generic"]["ao_ms"] / de["ao_ms"]
    print_table(f"deinterleaved vs interleaved at {width}x{height}, radius {radius:.4g} (2x default), blurred images; "
                "'same math' = against the interleaved kernel of the same precision (fast vs fast, IEEE vs generic)", rows,
                ["config", "variant", "ao_ms", "deinterleave_ms", "floor_ms", "ao/floor", "speedup_same_math", "speedup_vs_generic",
                 "rmse_same_math", "mean_A", "mean_A_diff"])
    return {"width": width, "height": height, "radius": radius, "rows": rows}


def section_torch(subject, width, height, cfg, clock, dev) -> dict:
    try:
        import torch
    except ImportError:
        log("torch is not installed: PyTorch comparison skipped")
        return {"skipped": "torch not installed"}
    from benchmarks.torch_hbao import horizon_ao_torch

    scene, camera = subject.scene, subject.camera(width, height)
    g = Rasterizer(scene, camera, device=dev).run()
    mask = g.mask.numpy().astype(bool)
    params = HBAOParams(radius=0.25 * scene.width, directions=8, steps=8, **TIMED)
    rotation, first = horizon_noise(tuple(g.depth.shape), params.seed, params.directions, params.jitter, device=dev)
    wp.synchronize_device(dev)
    tensors = [wp.to_torch(a) for a in (g.depth, g.mask, g.normal, rotation, first)]
    depth_t, mask_t, normal_t, rot_t, first_t = tensors

    def run_torch():
        return horizon_ao_torch(depth_t, mask_t, normal_t, g.intrinsics, params.radius, rot_t, first_t, params.directions,
                                params.steps, params.angle_bias, params.attenuation, params.contrast,
                                params.max_radius_pixels)

    torch_img = run_torch().cpu().numpy()
    reps = max(3, min(cfg["repeats"], 20))
    samples = []
    for i in range(2 + reps):
        if dev.is_cuda:
            start, end = torch.cuda.Event(enable_timing=True), torch.cuda.Event(enable_timing=True)
            torch.cuda.synchronize()
            start.record()
            run_torch()
            end.record()
            torch.cuda.synchronize()
            ms = start.elapsed_time(end)
        else:
            t0 = time.perf_counter()
            run_torch()
            ms = (time.perf_counter() - t0) * 1e3
        if i >= 2:
            samples.append(ms)
    torch_ms = float(np.median(samples))
    rows = [{"implementation": "pytorch (vectorised, eager)", "ao_ms": torch_ms}]
    for variant in variants_for("horizon"):
        plan = AOPlan(g, params.replace(**VARIANTS[variant]), device=dev)
        img = plan.run().numpy()
        t = clock(plan.run)
        diff = np.abs(img - torch_img)[mask]
        rows.append({"implementation": f"warp {variant}", "ao_ms": t["ms"], "torch/warp": torch_ms / t["ms"],
                     "mean_abs_diff": float(diff.mean()), "max_abs_diff": float(diff.max()),
                     "frac_over_1e-3": float((diff > 1e-3).mean())})
    print_table(f"PyTorch vs Warp at {width}x{height}, 8x8 horizon (same noise; torch {torch.__version__})", rows,
                ["implementation", "ao_ms", "torch/warp", "mean_abs_diff", "max_abs_diff", "frac_over_1e-3"])
    return {"width": width, "height": height, "torch_version": torch.__version__, "rows": rows}


# ---------------------------------------------------------------------------------------------
# HBAO against the ray-traced reference at equal error
# ---------------------------------------------------------------------------------------------
TRUTH_SEED = 1_000_003  # the ground truth's rays; the timed tracer draws others (TRACER_SEED)
TRACER_SEED = 7


def error_vs(img, truth, mask) -> tuple[float, float]:
    """(RMSE, bias) over covered pixels, from hbao_warp.metrics' signed error (its checks: shapes,
    finite values, a non-empty mask)."""
    e = error_map(img, truth, mask)[mask].astype(np.float64)
    return float(np.sqrt(np.mean(e * e))), float(np.mean(e))


def equal_error(target: float, tracer_rows: list[dict], hbao_ms: float) -> dict:
    """What the ray tracer needs to reach RMSE ``target``, and its time over ``hbao_ms``.

    Bracketed: the smallest N (a power of two) whose RMSE <= target, and its time. Since the
    N before it misses the target, the true N lies between the two; interpolated: N and the time
    log-interpolated between those two points (RMSE and time taken as powers of N in between).
    If N = 1 already meets the target, the ray tracer would need at most one ray per pixel, so
    time(N=1) / hbao_ms is an upper bound of the ratio ("<="). If the largest N misses it, the
    tracer needs more, so time(N_max) / hbao_ms is a lower bound (">")."""
    rows = [r for r in tracer_rows if r.get("rmse") is not None and r.get("ms")]
    if not rows:
        return {}
    hit = next((i for i, r in enumerate(rows) if r["rmse"] <= target), None)
    if hit is None:
        last = rows[-1]
        ratio = last["ms"] / hbao_ms
        return {"rays": f"> {last['rays']}", "rays_n": last["rays"], "rt_ms": last["ms"], "rt/hbao": ratio,
                "bound": "lower", "speedup": f"> {ratio:.3g}x",
                "note": f"{last['rays']} rays still miss HBAO's RMSE: the ratio is a lower bound"}
    r = rows[hit]
    ratio = r["ms"] / hbao_ms
    if hit == 0:
        return {"rays": f"<= {r['rays']}", "rays_n": r["rays"], "rt_ms": r["ms"], "rt/hbao": ratio, "bound": "upper",
                "speedup": f"<= {ratio:.3g}x",
                "note": f"{r['rays']} ray already beats HBAO's RMSE: the ratio is an upper bound"}
    lo = rows[hit - 1]
    f = math.log(target / lo["rmse"]) / math.log(r["rmse"] / lo["rmse"])  # in (0, 1]: where target lies
    n = lo["rays"] * (r["rays"] / lo["rays"]) ** f
    t = lo["ms"] * (r["ms"] / lo["ms"]) ** f
    return {"rays": str(r["rays"]), "rays_n": r["rays"], "rt_ms": r["ms"], "rt/hbao": ratio, "bound": None,
            "speedup": f"{ratio:.3g}x",
            "rays_interp": n, "rt_ms_interp": t, "rt/hbao_interp": t / hbao_ms, "speedup_interp": f"{t / hbao_ms:.3g}x"}


def section_vs_reference(subject, width, height, cfg, clock, dev) -> dict:
    """HBAO ("horizon") against the ray-traced reference, the other thing a user could run: the
    ray tracer's error falls with its rays per pixel N, so at some N it matches HBAO's error, and
    the ratio of the two times is how much faster HBAO gets there."""
    from hbao_warp.params import reference_settings
    from hbao_warp.reference import RayTracer, reference_ao

    scene, camera = subject.scene, subject.camera(width, height)
    g = Rasterizer(scene, camera, device=dev).run()
    mask = g.mask.numpy().astype(bool)
    radius = 0.25 * scene.width
    base = HBAOParams(radius=radius, **TIMED)
    settings = reference_settings(base.estimator, base)  # what HBAO estimates: uniform weighting, its attenuation
    # The library's own tracing launch, with the BVH and the accumulators built here, outside every
    # timed region; the timed part is RayTracer.trace alone. Its statistics pass (a cheap per-pixel
    # pass) is left out of the timing, which favours the ray tracer: the speed-ups are if anything
    # understated.
    t0 = time.perf_counter()
    tracer = RayTracer(scene, camera, radius, settings["weighting"], settings["attenuation"], gbuffer=g, device=dev)
    wp.synchronize_device(dev)
    build_s = time.perf_counter() - t0
    log(f"reference at {width}x{height}: view-space BVH built in {build_s * 1e3:.1f} ms (outside the timing)")

    # Ground truth: many stratified rays, its own seed; the same G-buffer (surface points, normals).
    t0 = time.perf_counter()
    truth = reference_ao(scene, camera, radius, **settings, samples=cfg["truth_rays"], sampler="stratified",
                         gbuffer=g, seed=TRUTH_SEED, device=dev)
    truth_s = time.perf_counter() - t0
    mask &= truth.mask
    # Its own noise: an N-ray image's RMSE against it cannot fall below about this.
    truth_noise = float(np.sqrt(np.mean(truth.stderr[mask].astype(np.float64) ** 2)))
    covered = int(mask.sum())
    log(f"ground truth: {truth.samples} stratified rays x {covered} pixels in {truth_s:.2f} s, "
        f"RMS standard error {truth_noise:.2g}")
    out = {"width": width, "height": height, "covered": covered, "radius": radius, **settings,
           "truth": {"rays": truth.samples, "sampler": "stratified", "seed": TRUTH_SEED, "seconds": truth_s,
                     "stderr_rms": truth_noise},
           "tracer_seed": TRACER_SEED, "bvh_build_ms": build_s * 1e3, "tracer": [], "rows": []}

    # The timed launch is the library's estimator: the same image as reference_ao with one batch.
    one = reference_ao(scene, camera, radius, **settings, samples=1, batch=1, sampler="stratified", gbuffer=g,
                       seed=TRACER_SEED, device=dev).visibility
    out["tracer_vs_reference_ao_max_diff"] = float(np.abs(tracer.image(1, TRACER_SEED) - one).max())

    # Slow launches need few repeats for a stable median (the largest N lasts tens of ms on a GPU).
    rt_clock = StageClock(dev, min(cfg["warmup"], 2), max(3, min(cfg["repeats"], 20)), graphs=clock.graphs)
    rays = 1
    while rays <= cfg["max_rays"]:
        def one_n(n=rays):
            img = tracer.image(n, TRACER_SEED)
            t = rt_clock(lambda: tracer.trace(n, TRACER_SEED))
            err, bias = error_vs(img, truth.visibility, mask)
            return {"rays": n, "ms": t["ms"], "rmse": err, "bias": bias, "grays_s": covered * n / (t["ms"] * 1e6),
                    "clock": t["clock"], "k": t["k"]}

        row = attempt(f"ray tracer {rays} rays", one_n)
        if row is not None:
            prev = out["tracer"][-1] if out["tracer"] else None
            if prev is not None:  # local log-log slope: -0.5 for independent rays, steeper when stratified
                row["slope"] = math.log(row["rmse"] / prev["rmse"]) / math.log(row["rays"] / prev["rays"])
            out["tracer"].append(row)
            log(f"ray tracer {rays} rays: {row['ms']:.4g} ms, RMSE {row['rmse']:.4f}")
        rays *= 2
    clock.failures += rt_clock.failures

    post = Post(g, base, dev)
    blur_ms = {}
    for d, s in cfg["vs_reference_configs"]:
        for variant in variants_for("horizon"):
            def one_case():
                params = base.replace(directions=d, steps=s, **VARIANTS[variant])
                plan = AOPlan(g, params, device=dev)
                raw = plan.run().numpy()
                blurred = post.blur(plan.out, fast_math=params.fast_math).numpy()
                t_ao = clock(plan.run)
                if params.fast_math not in blur_ms:  # the same blur for every config of this precision
                    blur_ms[params.fast_math] = clock(lambda: post.blur(plan.out, fast_math=params.fast_math))["ms"]
                rows = []
                with_blur = t_ao["ms"] + blur_ms[params.fast_math]
                for image, img, ms in (("raw", raw, t_ao["ms"]), ("blurred", blurred, with_blur)):
                    err, bias = error_vs(img, truth.visibility, mask)
                    row = {"config": f"{d}x{s}", "variant": variant, "image": image, "hbao_ms": ms, "rmse": err,
                           "bias": bias, "clock": t_ao["clock"]}
                    row.update(equal_error(err, out["tracer"], ms))
                    rows.append(row)
                return rows

            rows = attempt(f"vs reference {d}x{s} {variant}", one_case)
            for row in rows or []:
                out["rows"].append(row)
                log(f"{row['config']} {row['variant']} {row['image']}: {row['hbao_ms']:.4g} ms, RMSE {row['rmse']:.4f}; "
                    f"ray tracer at that RMSE: {row.get('rays', '?')} rays, HBAO {row.get('speedup', '?')} faster")

    print_table(f"ray-traced reference at {width}x{height}, N stratified rays per pixel, one launch (BVH built "
                f"outside the timing; RMSE against {truth.samples} rays, whose own RMS error is {truth_noise:.2g})",
                out["tracer"], ["rays", "ms", "rmse", "slope", "bias", "grays_s", "clock", "k"])
    print_table(f"HBAO horizon vs the ray-traced reference at equal RMSE, {width}x{height} (hbao_ms: AO, + blur when "
                "blurred; rays / rt_ms / speedup: smallest power of two reaching HBAO's RMSE, speedup = rt_ms / "
                "hbao_ms; *_interp: log-interpolated; '<=' N=1 already reaches it, '>' the largest N does not)",
                out["rows"], ["config", "variant", "image", "hbao_ms", "rmse", "bias", "rays", "rt_ms", "speedup",
                              "rays_interp", "rt_ms_interp", "speedup_interp", "clock", "note"])
    return out


# ---------------------------------------------------------------------------------------------
# Summary
# ---------------------------------------------------------------------------------------------
def summarise(results: dict, cfg, scene: str) -> list[dict]:
    rows = []

    def add(target, measured, met, note=""):
        rows.append({"target": target, "measured": measured, "met": {True: "yes", False: "NO", None: "n/a"}[met],
                     "note": note})

    per_res = results.get("resolutions", {})
    small, big = cfg["small"], cfg["big"]
    small_res = per_res.get(f"{small[0]}x{small[1]}", {})
    big_res = per_res.get(f"{big[0]}x{big[1]}", {})

    def best(res, config, form="horizon"):
        cands = [r for r in res.get("rows", []) if r["config"] == config and r["estimator"] == form]
        return min(cands, key=lambda r: r["ao_ms"]) if cands else None

    frames = small_res.get("frames", [])
    if frames:
        f = min(frames, key=lambda r: r["frame_ms"])
        add(f"{scene} {small[0]}x{small[1]} whole frame <= 0.15 ms", f"{f['frame_ms']:.4g} ms ({f['case'].split()[-1]})",
            f["frame_ms"] <= 0.15, "raster + 8x8 horizon + blur + composite, one graph")
    else:
        add(f"{scene} {small[0]}x{small[1]} whole frame <= 0.15 ms", "not measured", None)
    b = best(small_res, "8x8")
    add(f"{small[0]}x{small[1]} 8x8 AO pass <= 0.05 ms", f"{b['ao_ms']:.4g} ms ({b['variant']})" if b else "not measured",
        b["ao_ms"] <= 0.05 if b else None)
    for config, limit, naive in (("8x8", 0.40, 1.22), ("16x16", 1.2, 4.38)):
        b = best(big_res, config)
        gen = [r for r in big_res.get("rows", []) if r["config"] == config and r["estimator"] == "horizon"
               and r["variant"] == "generic"]
        note = f"generic {gen[0]['ao_ms']:.4g} ms (naive Warp, earlier: {naive} ms)" if gen else ""
        add(f"{big[0]}x{big[1]} {config} horizon AO <= {limit} ms (full resolution)",
            f"{b['ao_ms']:.4g} ms ({b['variant']})" if b else "not measured", b["ao_ms"] <= limit if b else None, note)
    # The issue states the floor target under its 3840x2160 one: judged at the big size, the other
    # sizes in the note.
    floor_target = f"every {big[0]}x{big[1]} HBAO kernel within 2x of its floor"
    # HBAO's kernels, as the target was set; the other estimators' rows are in the tables.
    hbao_rows = [r for res in per_res.values() for r in res.get("rows", []) if r["estimator"] in ("horizon", "split")]
    big_rows = [r for r in hbao_rows if r["res"] == f"{big[0]}x{big[1]}"]
    all_rows = hbao_rows
    if big_rows:
        worst = max(big_rows, key=lambda r: r["ao/floor"])
        worst_all = max(all_rows, key=lambda r: r["ao/floor"])
        add(floor_target, f"worst {worst['ao/floor']:.3g} ({worst['case']})", worst["ao/floor"] <= 2.0,
            f"{sum(r['ao/floor'] <= 2.0 for r in big_rows)}/{len(big_rows)} within; all sizes: worst "
            f"{worst_all['ao/floor']:.3g} ({worst_all['case']}), {sum(r['ao/floor'] <= 2.0 for r in all_rows)}/"
            f"{len(all_rows)} within")
    else:
        add(floor_target, "not measured", None)
    half = results.get("half", {}).get("rows", [])
    hrows = [r for r in half if r["resolution"] == "half"]
    if hrows:
        # The fastest variant within the RMSE bound (the fastest of all if none is).
        within = [r for r in hrows if r["rmse_increase"] <= 0.01]
        h = max(within or hrows, key=lambda r: r["speedup_vs_full"])
        add(f"half resolution at {big[0]}x{big[1]} >= 3x faster, RMSE increase <= 0.01",
            f"{h['speedup_vs_full']:.3g}x, RMSE {h['rmse_increase']:+.4f} ({h['variant']})",
            h["speedup_vs_full"] >= 3.0 and h["rmse_increase"] <= 0.01, f"RMSE half vs full {h['rmse_vs_full']:.4f}")
    else:
        add("half resolution >= 3x faster, RMSE increase <= 0.01", "not measured", None)
    de = [r for r in results.get("deinterleaved", {}).get("rows", [])
          if r["variant"].startswith("deinterleaved") and "speedup_same_math" in r]
    if de:
        for r in de:
            sp, err = r["speedup_same_math"], r["rmse_same_math"]
            add(f"{r['variant']} >= 1.5x faster at {big[0]}x{big[1]}, large radius, {r['config']}; RMSE <= 0.02",
                f"{sp:.3g}x (same math), {r.get('speedup_vs_generic', float('nan')):.3g}x vs generic; RMSE {err:.4f}",
                sp >= 1.5 and err <= 0.02, f"mean A {r['mean_A_diff']:+.4f}")
    else:
        add("deinterleaved >= 1.5x faster, same image within tolerance", "not measured", None)
    tr = results.get("torch", {}).get("rows", [])
    warp_rows = [r for r in tr if r["implementation"].startswith("warp")]
    if warp_rows:
        w = max(warp_rows, key=lambda r: r["torch/warp"])
        add(f"Warp >= 10x faster than PyTorch ({results['torch']['width']}x{results['torch']['height']} 8x8)",
            f"{w['torch/warp']:.3g}x ({w['implementation']}); "
            f"mean |diff| {w['mean_abs_diff']:.2g}", w["torch/warp"] >= 10.0)
    else:
        add("Warp >= 10x faster than PyTorch", "not measured", None)
    vr = results.get("vs_reference", {})
    vr_target = f"HBAO vs ray-traced reference at equal RMSE ({small[0]}x{small[1]} {scene})"
    by = {(r["config"], r["variant"], r["image"]): r for r in vr.get("rows", []) if "rt/hbao" in r}
    pick = by.get(("8x8", "fast", "blurred"))
    if pick:
        def speedup(r):  # the interpolated ratio where there is one, else the bracketed one or its bound
            return r.get("speedup_interp") or r["speedup"]

        ratio = pick.get("rt/hbao_interp", pick["rt/hbao"])
        # No number in the issue ("report how much faster"): met when HBAO is faster at equal
        # error, undecided when only an upper bound above 1 is known.
        met = None if pick["bound"] == "upper" and ratio > 1.0 else ratio > 1.0
        if "rays_interp" in pick:  # the interpolated point first, the bracketing power of two after
            measured = (f"HBAO {pick['speedup_interp']} faster (fast 8x8 blurred, RMSE {pick['rmse']:.3g} = ray tracer "
                        f"at {pick['rays_interp']:.3g} rays, interpolated; {pick['rays']} rays: {pick['speedup']})")
        else:
            measured = (f"HBAO {pick['speedup']} faster (fast 8x8 blurred, RMSE {pick['rmse']:.3g}; ray tracer "
                        f"{pick['rays']} rays)")
        # The others: every blurred image (what is delivered), and the raw fast 8x8.
        others = ", ".join(f"{c} {v} {speedup(r)}" for (c, v, i), r in by.items() if i == "blurred" and r is not pick)
        raw = by.get(("8x8", "fast", "raw"))
        add(vr_target, measured, met, f"met = HBAO faster (no number in the issue); blurred: {others}"
            + (f"; raw fast 8x8: {speedup(raw)}" if raw else ""))
    else:
        add(vr_target, "not measured", None)
    return rows


# ---------------------------------------------------------------------------------------------
class Subject:
    """The scene measured, its name, and its view at any image size."""

    def __init__(self, args):
        self.args = args
        self.name, self.scene = load_benchmark_scene(args)

    def camera(self, width: int, height: int):
        return benchmark_camera(self.args, self.scene, width, height)


def main():
    p = base_parser(__doc__)
    p.set_defaults(repeats=None, warmup=None)  # 50 and 5, or as --quick says
    p.add_argument("--quick", action="store_true",
                   help="skip 1920x1080 in the per-resolution section; 20 timed runs after 3 warm-up (else 50 after 5)")
    p.add_argument("--cpu-smoke", action="store_true", help="tiny images and few repeats: checks the script end to end")
    p.add_argument("--no-graphs", action="store_true", help="time eagerly (launch overhead included)")
    p.add_argument("--budget-s", type=float, default=300.0,
                   help="start no new section after this many seconds, so the summary always prints (default 300)")
    args = p.parse_args()
    subject = Subject(args)

    dev = pick_device("cpu" if args.cpu_smoke and args.device is None else args.device)
    if args.cpu_smoke:
        cfg = {"resolutions": [(48, 36), (64, 36), (160, 90)], "configs": [(4, 4), (8, 8)], "repeats": 2, "warmup": 1,
               "converged": 16, "truth_rays": 128, "max_rays": 32}
    else:
        res = [(800, 600), (3840, 2160)] if args.quick else [(800, 600), (1920, 1080), (3840, 2160)]
        cfg = {"resolutions": res, "configs": [(8, 8), (16, 16)], "repeats": 20 if args.quick else 50,
               "warmup": 3 if args.quick else 5, "converged": 32, "truth_rays": 1024, "max_rays": 256}
    # Against the ray-traced reference (at the small size): HBAO's configs, the ground truth's rays
    # and the ray tracer's N = 1, 2, 4, ... up to max_rays.
    cfg["vs_reference_configs"] = [(4, 4), (8, 8), (16, 16)]
    cfg["repeats"] = args.repeats or cfg["repeats"]
    cfg["warmup"] = args.warmup if args.warmup is not None else cfg["warmup"]
    cfg["small"] = cfg["resolutions"][0]
    cfg["big"] = max(cfg["resolutions"], key=lambda r: r[0] * r[1])
    mid = (64, 36) if args.cpu_smoke else (1920, 1080)
    clock = StageClock(dev, cfg["warmup"], cfg["repeats"], graphs=not args.no_graphs)

    results = {"device": describe_device(dev), **provenance(), "scene": subject.name,
               "triangles": subject.scene.num_triangles, "config": {k: v for k, v in cfg.items()},
               "lean_defaults": {f"{'fast' if fast else 'IEEE'} {layout}": v for (fast, layout), v in lean.DEFAULTS.items()}}

    def save():
        write_json(args.json, results)

    log(f"device: {results['device']}")
    results["compile"] = attempt("precompile", lambda: precompile(dev))
    save()
    results["fp32"] = attempt("fp32 rate", lambda: section_fp32(dev, cfg))
    save()
    log(f"{subject.name}: {subject.scene.num_triangles} triangles, width {subject.scene.width:.4g}")
    results["resolutions"] = {}
    results["skipped"] = []

    def section(name, fn):
        """Run a section unless the time budget is spent (then record it as skipped)."""
        if time.perf_counter() - T0 > args.budget_s:
            log(f"time budget of {args.budget_s:.0f} s spent: {name} skipped")
            results["skipped"].append(name)
            return None
        return attempt(name, fn)

    def one_resolution(width, height):
        r = section(f"resolution {width}x{height}", lambda: resolution_cases(subject, width, height, cfg, clock, dev))
        if r is not None:
            results["resolutions"][f"{width}x{height}"] = r
        save()

    # The sections the targets need first; the remaining resolutions (1080p: no target) last.
    big = cfg["big"]
    first = [cfg["small"], big]
    for width, height in first:
        one_resolution(width, height)
    results["half"] = section("half resolution", lambda: section_half(subject, *big, cfg, clock, dev)) or {}
    save()
    results["deinterleaved"] = section("deinterleaved", lambda: section_deinterleaved(subject, *big, cfg, clock, dev)) or {}
    save()
    results["torch"] = section("torch", lambda: section_torch(subject, *mid, cfg, clock, dev)) or {}
    save()
    results["vs_reference"] = section("vs reference", lambda: section_vs_reference(subject, *cfg["small"], cfg, clock,
                                                                                    dev)) or {}
    save()
    for width, height in cfg["resolutions"]:
        if (width, height) not in first:
            one_resolution(width, height)

    results["graph_capture_failures"] = clock.failures
    results["summary"] = summarise(results, cfg, subject.name)
    save()
    fp = results.get("fp32") or {}
    print(f"\ndevice: {results['device']}; FP32 FMA {fp.get('gflops', float('nan')):.1f} GFLOP/s measured; "
          f"{cfg['repeats']} runs per median after {cfg['warmup']} warm-up; {clock.failures} graph captures failed "
          f"(timed eagerly); skipped for time: {', '.join(results['skipped']) or 'nothing'}; "
          f"total {time.perf_counter() - T0:.0f} s")
    print_table("targets (H100 targets; measured on the device above)", results["summary"], ["target", "measured", "met", "note"])


if __name__ == "__main__":
    main()
