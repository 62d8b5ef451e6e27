"""Changed kernels against their earlier versions, on the same inputs, in one run.

    git show 5f520c9:hbao_warp/lean.py > hbao_warp/_lean_before.py
    git show 2453d08:hbao_warp/upsample.py > hbao_warp/_upsample_before.py
    python benchmarks/before_after.py DATA_DIR [--small] [--lean-only] [--json out.json]
        [--caps none,64,56,48,40] [--fast-only] [--sizes 800x600,3840x2160] [--before current]
        [--blocks 128,96,64]

(the baseline files are git-ignored: the lean kernels as shipped at that commit, the
half-resolution downsample and upsample before their register changes; any
``hbao_warp/_lean_alt*.py``, a variant under trial with the current arguments, is timed too, with
the same register caps; ``--caps``, ``--fast-only`` and ``--sizes`` narrow the lean cases to
what a trial needs, so that it fits one short GPU call; ``--blocks`` times the layered kernel's
launch in blocks of each size; ``--before current`` takes the current
modules as the baseline, with no files written; ``--json`` is saved with every row, so that a
run stopped at a time limit keeps the rows it finished, ``"complete": false`` until its end). On the full Dragon: the lean "horizon"
kernels (interleaved and layered, fast math and IEEE) as they were, and as they are with the register
caps of LEAN_VARIANTS, 8x8 and 16x16 at 800x600 and 3840x2160, with each
image's largest difference from the previous kernel's; unless ``--lean-only``, the exact kernels
with register caps (EXACT_CAPS), the blur reading the packed depth against reading the mask, and
the half-resolution downsample and upsample against those of 2453d08 (on an H100 at 4K: the
downsample's 2x2 block written out, 32 registers where its loop took 80, 0.029 ms against 0.050;
the upsample capped at 32 registers, 0.050 ms against 0.062; both kept, bit-identical). Medians
of CUDA-graph replays (benchmarks/perf.py's clock). ``--small`` runs tiny images (a CPU check of
the script). The table prints last.

Timed and dropped, on an H100: an upsample of four pixels a thread sharing their taps' 8 texels,
with no early exit for background words (85 registers: 0.071 ms at 4K, 0.061 capped at 64, against
0.062; with that exit it is the word kernel now shipped); reading a packed depth without the mask (the downsample 0.031 ms against 0.029 at 4K, the four-pixel upsample 0.077 against
0.075); register caps of 64, 80 or 96 on the raster cover pass (0.0734-0.0772 ms
against 0.0738 uncapped at 800x600); a one-step-ahead prefetch of the lean
kernels' texels (0.71-0.98x); a downsample with unconditional loads (0.81x at 4K); lean kernels
marching two directions per loop (0.92-1.08x, best cap against best cap, case by case); launch
blocks of 64 or 128 threads for the lean kernels (0.95-1.13x, none faster everywhere); a lean
step with 6 fewer instructions on its common path (|h|^2 as a quadratic form in the slice plane,
the bias's cosine and sine from the host), 0.94-0.98x layered and 0.99-1.00x interleaved, and with
planar slices in a loop of their own besides (11 fewer), 0.91-1.00x layered and 0.91-1.03x
interleaved, each at its best cap: the step loops are not bound by their instruction count;
two steps a loop iteration, both loads first (1.01-1.11x for fast interleaved uncapped,
0.91-1.01x for the other three at their best caps). Kept: warps on 8 x 4 tiles of pixels or layer
texels in place of 32 of a row (bit-identical images; at the previous caps 1.08-1.20x layered and
1.03-1.22x interleaved; fewer warps are part covered at the Dragon's silhouette: at 4K 32,584
against 36,201 layered, 29,958 against 31,695 interleaved).
"""

from __future__ import annotations

import argparse
import dataclasses
import importlib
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
from common import (describe_device, kernel_properties, parse_caps, parse_ints, parse_sizes, pick_device,  # noqa: E402
                    print_table, write_json)

from hbao_warp import Camera, HBAOParams, lean  # noqa: E402
from hbao_warp.blur import bilateral_blur, blur_kernel  # noqa: E402
from hbao_warp import ao as ao_module  # noqa: E402
from hbao_warp.fast import AOPlan, FullResAO  # noqa: E402
from hbao_warp.params import ATTENUATION_CODE  # noqa: E402
from hbao_warp.raster import Rasterizer  # noqa: E402
from hbao_warp.scene import load_scene  # noqa: E402

upsample_after = importlib.import_module("hbao_warp.upsample")


def baselines(which: str = "files"):
    """The lean and upsample modules timed as "before": the git-written copies, or with
    ``which="current"`` the current ones (a trial against HEAD with no files written)."""
    if which == "current":
        return lean, upsample_after
    try:
        return importlib.import_module("hbao_warp._lean_before"), importlib.import_module("hbao_warp._upsample_before")
    except ImportError:
        sys.exit("the baselines are missing: write them with the two git show commands in this script's docstring")


def alternatives() -> dict:
    """Optional further versions of lean.py under trial, ``hbao_warp/_lean_alt*.py`` (with the
    current kernels' arguments), by the name after ``_lean_``."""
    found = {}
    for path in sorted((Path(__file__).resolve().parents[1] / "hbao_warp").glob("_lean_alt*.py")):
        found[path.stem[len("_lean_"):]] = importlib.import_module(f"hbao_warp.{path.stem}")
    return found


# (fast_math, max_registers) of the current lean kernels timed against the previous ones.
LEAN_VARIANTS = [(True, None), (True, 64), (True, 56), (True, 48), (True, 40),
                 (False, None), (False, 64), (False, 56), (False, 48), (False, 40)]

# Register caps tried on the exact kernels (hbao_warp.ao), against the compiler's own choice.
EXACT_CAPS = (64, 56, 48)


def lean_tag(fast, regs) -> str:
    return f"regs<={regs}"


def lean_variants(caps=None, fast_only: bool = False) -> list:
    """LEAN_VARIANTS, or the (fast_math, max_registers) pairs of ``caps`` (None: uncapped), fast
    math only if ``fast_only``."""
    if caps is None:
        return [v for v in LEAN_VARIANTS if v[0] or not fast_only]
    return [(fast, cap) for fast in ((True,) if fast_only else (True, False)) for cap in caps]


def best_settings(rows, variants) -> dict:
    """Per "<precision> <layout>" (e.g. "fast layered"): the max_registers of the
    current lean kernel with the smallest geometric mean time over every case timed, as
    lean.DEFAULTS takes them, with the geometric mean time of the library's current default."""
    best = {}
    for fast in (True, False):
        for layout in lean.LAYOUTS:
            name = f"{'fast' if fast else 'IEEE'} {layout}"
            means = {}
            for regs in {r for f, r in variants if f == fast}:
                times = [r["ms"] for r in rows if r.get("lean") == [name, regs]]
                if times:
                    means[regs] = float(np.exp(np.mean(np.log(times))))
            if means:
                choice = min(means, key=means.get)
                default = lean.DEFAULTS[(fast, layout)]
                best[name] = {"max_registers": choice, "geomean_ms": means[choice], "default": default,
                              "default_geomean_ms": means.get(default)}
    return best


def exact_cases(g, radius, capped, clock, dev, add):
    """The exact "horizon" and "split" kernels as compiled and with the register caps of
    ``capped`` ({(formulation, cap): kernel}), 8x8 (and 1 normal ray); the images must not change."""
    height, width = g.depth.shape
    for formulation, kernel in (("horizon", ao_module.horizon_kernel), ("split", ao_module.split_kernel)):
        plan = FullResAO(g.depth, g.normal, g.mask, g.intrinsics, HBAOParams(radius=radius, formulation=formulation),
                         radius, dev)
        reference, base_ms = None, None
        for regs in (None, *EXACT_CAPS):
            plan.kernel = kernel if regs is None else capped[(formulation, regs)]
            plan.run()
            image = plan.out.numpy().copy()  # on the CPU numpy() is a view of the buffer the next launch writes
            reference = image if reference is None else reference
            props = kernel_properties(plan.kernel, dev)
            ms = clock(plan.run)["ms"]
            base_ms = ms if base_ms is None else base_ms
            add({"case": f"{width}x{height} 8x8", "kernel": f"exact {formulation}, regs<={regs}", "ms": ms,
                 "speedup": base_ms / ms, "max_diff": float(np.abs(image - reference).max()),
                 "register_count": props.get("register_count"), "local_memory_size": props.get("local_memory_size")})


def lean_cases(g, radius, before, alts, clock, dev, add, settings, blocks=(lean.LAYERED_BLOCK_DIM,)):
    """The lean kernels before, after and as in each alternative, with each setting of
    ``settings`` (:func:`lean_variants`), 8x8 and 16x16, the layered kernel in blocks of each
    size in ``blocks`` (the baseline in the library's); every image against the previous kernel's."""
    height, width = g.depth.shape
    mask = g.mask.numpy().astype(bool)
    hq, wq = (height + 3) // 4, (width + 3) // 4
    layers = wp.zeros((16, hq, wq), dtype=float, device=dev)
    lean.deinterleave_depth(g.depth, g.mask, layers, use_mask=False)
    out = wp.empty((height, width), dtype=float, device=dev)
    max_r = math.hypot(height, width)
    inv_f, inv_radius = lean.lean_args(g.intrinsics, radius)
    normal, out_flat = g.normal.flatten(), out.flatten()
    depth_in, layers_in = lean.depth_inputs(g.depth), lean.depth_inputs(layers)
    variants = [("before", before.lean_kernels(fast), fast, None) for fast in sorted({f for f, _ in settings}, reverse=True)]
    variants += [(lean_tag(*v), lean.lean_kernels(*v), v[0], v) for v in settings]
    for name, module in alts.items():
        variants += [(f"{name}, {lean_tag(*v)}", module.lean_kernels(*v), v[0], None) for v in settings]
    for d, s in ((8, 8), (16, 16)):
        params = HBAOParams(radius=radius, directions=d, steps=s)
        tail = [math.radians(params.angle_bias), ATTENUATION_CODE[params.attenuation], 1.0, params.seed, 1]
        case = f"{width}x{height} {d}x{s}"
        images, times = {}, {}
        for tag, (inter, layered), fast, setting in variants:
            # Each version launches with its own dimensions (the tiled kernels pad to 8 x 4 tiles).
            module = before if tag == "before" else alts.get(tag.split(",")[0], lean)
            inter_dim = getattr(module, "packed_launch_dim", lambda w, h: w * h)(width, height)
            layered_dim = module.layered_launch_dim(layers)
            launches = [("interleaved", None, lambda: wp.launch(inter, dim=inter_dim, inputs=[
                *depth_in, normal, g.intrinsics_wp, inv_f, width, height, radius, inv_radius, max_r, d, s, *tail],
                outputs=[out_flat], device=dev))]
            for block in ((lean.LAYERED_BLOCK_DIM,) if tag == "before" else blocks):
                launches.append(("layered", block, lambda block=block: wp.launch(layered, dim=layered_dim, inputs=[
                    *layers_in, wq, hq, normal, g.intrinsics_wp, inv_f, width, height, radius, inv_radius, max_r, d, s,
                    *tail], outputs=[out_flat], device=dev, block_dim=block)))
            for layout, block, launch in launches:
                name = f"{layout} {'fast' if fast else 'IEEE'}"
                launch()
                image = out.numpy().copy()  # a view on the CPU, overwritten by the next launch
                kernel = inter if layout == "interleaved" else layered
                props = kernel_properties(kernel, dev)
                label = tag if block in (None, lean.LAYERED_BLOCK_DIM) else f"{tag}, block {block}"
                row = {"case": case, "kernel": f"{name} ({label})", "ms": clock(launch)["ms"],
                       "register_count": props.get("register_count"), "local_memory_size": props.get("local_memory_size")}
                if tag == "before":
                    images[name], times[name] = image, row["ms"]
                else:
                    diff = np.abs(image - images[name])[mask]
                    row.update(max_diff=float(diff.max()), mean_diff=float(diff.mean()), speedup=times[name] / row["ms"])
                    if setting is not None and block in (None, lean.LAYERED_BLOCK_DIM):  # best_settings: the library's blocks
                        row["lean"] = [f"{'fast' if fast else 'IEEE'} {layout}", setting[1]]
                add(row)


def main():
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("data_dir", type=Path)
    p.add_argument("--device", default=None)
    p.add_argument("--json", type=Path, default=None)
    p.add_argument("--small", action="store_true", help="tiny images (a CPU check of the script)")
    p.add_argument("--repeats", type=int, default=20)
    p.add_argument("--lean-only", action="store_true", help="only the lean kernels (no blur, upsample or exact caps)")
    p.add_argument("--caps", type=parse_caps, default=None,
                   help="register caps of the lean cases, e.g. none,48,40 (default: those of LEAN_VARIANTS)")
    p.add_argument("--fast-only", action="store_true", help="only the fast-math lean kernels")
    p.add_argument("--before", choices=("files", "current"), default="files",
                   help="the baseline: the git-written _lean_before / _upsample_before (files), or the current modules")
    p.add_argument("--blocks", type=parse_ints, default=[lean.LAYERED_BLOCK_DIM],
                   help=f"block sizes of the layered kernel's launches, e.g. 128,96,64 (default {lean.LAYERED_BLOCK_DIM})")
    p.add_argument("--sizes", type=parse_sizes, default=None,
                   help="image sizes, e.g. 3840x2160,1920x1080 (default 800x600,3840x2160; --small 80x60,96x54)")
    args = p.parse_args()
    variants = lean_variants(args.caps, args.fast_only)
    before, upsample_before = baselines(args.before)
    alts = alternatives()
    dev = pick_device(args.device)
    device = describe_device(dev)  # once: on CUDA it runs nvidia-smi
    clock = StageClock(dev, warmup=3, repeats=args.repeats)
    scene = load_scene(args.data_dir / "stanford/dragon_vrip.ply.gz")
    sizes = args.sizes or ([(80, 60), (96, 54)] if args.small else [(800, 600), (3840, 2160)])
    rows = []
    capped_exact = {(name, regs): wp.kernel(kernel.func, module="unique", cuda_max_registers=regs,
                                            module_options={"enable_backward": False})
                    for name, kernel in (("horizon", ao_module.horizon_kernel), ("split", ao_module.split_kernel))
                    for regs in EXACT_CAPS}
    # Every module compiled first, in parallel, as perf.py does.
    kernels = [*[k for fast in {f for f, _ in variants} for k in before.lean_kernels(fast)],
               *[k for module in alts.values() for v in variants for k in module.lean_kernels(*v)],
               *[k for v in variants for k in lean.lean_kernels(*v)],
               lean.deinterleave_layers_kernel, lean.deinterleave_words_kernel]
    if not args.lean_only:
        kernels += [*capped_exact.values(), *upsample_before.fast_math_kernels(), *upsample_after.fast_math_kernels(),
                    blur_kernel(True)]
    t0 = time.perf_counter()
    if dev.is_cuda:
        wp.force_load(device=dev, modules=list({id(k.module): k.module for k in kernels}.values()), max_workers=16)
    print(f"compiled in {time.perf_counter() - t0:.1f} s", flush=True)

    def add(row):
        # Saved with every row, so that a run stopped at its time limit keeps the rows it finished
        # ("complete" tells them from a whole run's).
        rows.append(row)
        print(row, flush=True)
        write_json(args.json, {"device": device, "rows": rows, "complete": False})

    for width, height in sizes:
        camera = Camera.frame(scene, width, height, direction=(0.35, 0.3, 1.0))
        g = Rasterizer(scene, camera, device=dev).run()
        case = f"{width}x{height}"
        radius = 0.25 * scene.width

        if args.lean_only:
            lean_cases(g, radius, before, alts, clock, dev, add, variants, args.blocks)
            continue

        # The blur: the packed depth alone against the mask and depth.
        noisy = wp.array(np.random.default_rng(0).uniform(0.3, 1, (height, width)).astype(np.float32), device=dev)
        blurred, scratch = wp.empty_like(noisy), wp.empty_like(noisy)
        for name, gb in (("blur, mask read (before)", dataclasses.replace(g, depth_is_packed=False)),
                         ("blur, packed depth (after)", g)):
            add({"case": case, "kernel": name, "ms": clock(lambda gb=gb: bilateral_blur(
                noisy, gb, 4, 40.0, device=dev, out=blurred, scratch=scratch, fast_math=True))["ms"]})

        # The half-resolution upsample, on the half-resolution plan's own buffers.
        half = AOPlan(g, HBAOParams(radius=radius, ao_resolution="half", fast_math=True), device=dev).inner
        half.run()
        images = {}
        halves = [half.half_depth, half.half_normal, half.half_mask]
        halves_flat = [a.flatten() for a in halves]
        up_args = (half.half_ao, half.half_depth, half.half_normal, half.half_intr, half.depth, half.mask, half.intr,
                   half.sharpness)
        down_args = (half.depth, half.normal, half.mask, half.intr)
        launches = {
            # the previous kernels: the upsample uncapped, the downsample looping over its block
            "before": (upsample_before.fast_math_kernels()[1], half.shape[0] * half.shape[1],
                       upsample_before.upsample_inputs(*up_args), [half.out.flatten()]),
            # the current ones: the upsample a mask word a thread (or a pixel, capped at 32 registers),
            # the downsample's block written out, background normals not written
            "after": (half._upsample.kernel, half._upsample.dim, half._upsample.inputs, half._upsample.outputs),
            "down before": (upsample_before.fast_math_kernels()[0], half.half_depth.size,
                            upsample_before.downsample_inputs(*down_args), halves_flat),
            "down after": (half._downsample.kernel, half._downsample.dim, half._downsample.inputs, halves_flat),
        }
        for tag, (kernel, dim, inputs, out) in launches.items():
            def launch(kernel=kernel, dim=dim, inputs=inputs, out=out):
                wp.launch(kernel, dim=dim, inputs=inputs, outputs=out, device=dev)
            launch()
            images[tag] = np.concatenate([a.numpy().reshape(-1).astype(np.float64) for a in halves]) \
                if tag.startswith("down") else half.out.numpy().copy()
            name = f"downsample fast ({tag.split()[1]})" if tag.startswith("down") else f"upsample fast ({tag})"
            row = {"case": case, "kernel": name, "ms": clock(launch)["ms"]}
            if tag.endswith("after"):
                previous = tag.replace("after", "before")
                row["max_diff"] = float(np.abs(images[tag] - images[previous]).max())
                row["speedup"] = rows[-1]["ms"] / row["ms"]
            add(row)

        lean_cases(g, radius, before, alts, clock, dev, add, variants, args.blocks)
        exact_cases(g, radius, capped_exact, clock, dev, add)

    wp.synchronize_device(dev)
    best = best_settings(rows, variants)
    write_json(args.json, {"device": device, "rows": rows, "best": best, "complete": True})
    print(f"\ndevice: {device}")
    print_table("changed kernels against their previous versions (ms: median GPU time of one launch)", rows,
                ["case", "kernel", "ms", "speedup", "max_diff", "mean_diff", "register_count", "local_memory_size"])
    print_table("best setting of each lean kernel (geometric mean over the cases above) against lean.DEFAULTS",
                [{"kernel": k, **v} for k, v in best.items()],
                ["kernel", "max_registers", "geomean_ms", "default", "default_geomean_ms"])


if __name__ == "__main__":
    main()
