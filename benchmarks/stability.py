"""Every extreme the stability tests try, run once, with its outcome: a table printed last.

For each case: the parameter values, min / max / mean of A over the covered pixels, whether A is
finite and in [0, 1], and the outcome against what the case expects (an open plane is open, a
huge radius converges, a scaled scene gives the same AO, bad input is refused, ...). See
docs/precision.md for what the numbers mean.

    python benchmarks/stability.py                 # CPU (Warp's CPU backend)
    python benchmarks/stability.py --device cuda:0
"""

import argparse
import dataclasses
import math
import sys
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))
from common import print_table, write_json  # noqa: E402

from hbao_warp import Camera, GBuffer, HBAOParams, render  # noqa: E402
from hbao_warp.ao import hbao, hbao_raw  # noqa: E402
from hbao_warp.raster import rasterize  # noqa: E402
from hbao_warp.reference import reference_ao  # noqa: E402
from hbao_warp.scene import builtin_camera, builtin_scene  # noqa: E402

ROWS = []


def record(case, params, a=None, mask=None, ok=True, note=""):
    """One table row; ``a`` is the AO image (stats over ``mask``, or all pixels)."""
    row = {"case": case, "params": params}
    if a is not None:
        a = np.asarray(a, dtype=np.float64)
        sel = a[mask] if mask is not None and mask.any() else a.reshape(-1)
        finite = bool(np.all(np.isfinite(a)))
        unit = bool(finite and a.min() >= 0.0 and a.max() <= 1.0)
        row.update(min_A=float(sel.min()), max_A=float(sel.max()), mean_A=float(sel.mean()), finite=finite,
                   in_0_1=unit)
        ok = ok and finite and unit
    row["outcome"] = ("ok" if ok else "FAIL") + (f": {note}" if note else "")
    ROWS.append(row)
    return row


def refused(case, params, fn):
    """A case that must raise ValueError; the outcome quotes the message."""
    try:
        fn()
    except ValueError as exc:
        return record(case, params, ok=True, note=f"refused: {str(exc)[:70]}")
    return record(case, params, ok=False, note="accepted, should raise ValueError")


def plane_gbuffer(width, height, fov_y, normal, depth, device):
    f = 0.5 * height / math.tan(math.radians(fov_y) / 2)
    intr = (f, f, width / 2, height / 2)
    u = (np.arange(width) + 0.5 - intr[2]) / f
    v = (intr[3] - (np.arange(height) + 0.5)) / f
    uu, vv = np.meshgrid(u, v)
    rays = np.stack([uu, vv, -np.ones_like(uu)], -1)
    n = np.asarray(normal, float) / np.linalg.norm(normal)
    with np.errstate(divide="ignore", invalid="ignore"):
        t = -depth * n[2] / (rays @ n)
    z = np.where(np.isfinite(t) & (t > 0), t, 0.0)
    return GBuffer.from_arrays(z, np.broadcast_to(n, (height, width, 3)), None, intrinsics=intr, device=device)


def scaled_camera(camera, s):
    return dataclasses.replace(camera, eye=tuple(np.asarray(camera.eye) * s), target=tuple(np.asarray(camera.target) * s),
                               near=camera.near * s, far=camera.far * s)


def radius_sweep(dev):
    scene = builtin_scene("corner")
    camera = builtin_camera("corner", 24, 20)
    g = rasterize(scene, camera, device=dev)
    mask = g.mask.numpy().astype(bool)
    converged = {}
    for formulation in ("horizon", "split"):
        params = HBAOParams(directions=16, steps=16, formulation=formulation, attenuation="none", angle_bias=0.0)
        for factor in (1e-6, 1e-3, 0.25, 1e2, 1e4, 1e6):
            a = hbao_raw(g, params, radius=factor * scene.width, device=dev).numpy()
            if factor < 1e-2:
                ok, note = bool(np.all(a == 1.0)), "R_px < 1: early out, A = 1"
            elif factor > 1:
                converged.setdefault(formulation, a)
                ok = bool(np.array_equal(a, converged[formulation]))
                note = "converged: same bits as R = 1e2 W"
            else:
                ok, note = bool(a[mask].min() < 0.9), "the corner occludes"
            record(f"radius {formulation}", f"R = {factor:g} W, 16x16, no falloff", a, mask, ok, note)
    refs = {}
    for factor in (1e-6, 0.25, 1e2, 1e6):
        ref = reference_ao(scene, camera, factor * scene.width, attenuation="none", samples=128, seed=3, gbuffer=g,
                           device=dev)
        refs[factor] = ref.visibility
        if factor == 1e6:
            ok = bool(np.array_equal(ref.visibility, refs[1e2]))
            gap = max(abs(converged[f][mask].mean() - ref.visibility[mask].mean()) for f in converged)
            note = f"same bits as R = 1e2 W; |HBAO - ref| mean {gap:.3f}"
            ok = ok and gap < 0.03
        elif factor == 1e-6:
            ok, note = bool(np.all(ref.visibility == 1.0)), "nothing within reach"
        else:
            ok, note = True, ""
        record("radius reference", f"R = {factor:g} W, 128 rays, no falloff", ref.visibility, mask, ok, note)


def scale_invariance(dev):
    scene = builtin_scene("courtyard")
    camera = builtin_camera("courtyard", 64, 48)
    g1 = rasterize(scene, camera, device=dev)
    mask = g1.mask.numpy().astype(bool)
    for formulation in ("horizon", "split"):
        params = HBAOParams(formulation=formulation, directions=8, steps=8, radius=0.25 * scene.width)
        base = hbao_raw(g1, params, device=dev).numpy()
        for s in (1e-3, 1e-1, 1e1, 1e3, 1e6):
            gs = rasterize(scene.transformed(s), scaled_camera(camera, s), device=dev)
            a = hbao_raw(gs, params.replace(radius=params.radius * s), device=dev).numpy()
            diff = np.abs(a.astype(np.float64) - base)
            ok = bool(diff.mean() < 2e-5 and np.mean(diff > 1e-3) < 0.002)
            record(f"scale {formulation}", f"scene and R x {s:g}, 64x48", a, mask, ok,
                   f"vs s = 1: mean |d| {diff.mean():.1e}, max {diff.max():.3f}, frac > 1e-3 {np.mean(diff > 1e-3):.4f}")


def rasteriser(dev):
    box = builtin_scene("box")
    for near, far in ((1e-7, 1.0), (1e-3, 1e4)):
        camera = Camera(eye=(0.1, -0.05, 0.2), target=(0.3, 0.2, -1.0), fov_y=90.0, width=17, height=11, near=near, far=far)
        g = rasterize(box, camera, device=dev)
        n = g.numpy()
        a = hbao_raw(g, HBAOParams(), radius=0.25, device=dev).numpy()
        ok = bool(n["mask"].all() and np.all(np.isfinite(n["depth"])) and n["depth"].min() >= near)
        record("camera inside box", f"near {near:g}, far {far:g} (ratio {near / far:.0e})", a, n["mask"], ok,
               f"covered {n['mask'].mean():.0%}, depth [{n['depth'].min():.3g}, {n['depth'].max():.3g}]")
    scene = builtin_scene("courtyard")
    for size in ((1, 1), (1, 9), (9, 1), (31, 23)):
        camera = builtin_camera("courtyard", *size)
        base = rasterize(scene, camera, device=dev).numpy()
        for s in (1e-3, 1e6):
            g = rasterize(scene.transformed(s), scaled_camera(camera, s), device=dev)
            n = g.numpy()
            m = base["mask"]
            rel = float(np.max(np.abs(n["depth"][m] / s - base["depth"][m]) / base["depth"][m])) if m.any() else 0.0
            ok = bool(np.array_equal(n["mask"], m) and np.array_equal(n["triangle_id"], base["triangle_id"]) and rel < 1e-6)
            a = hbao_raw(g, HBAOParams(radius=s), device=dev).numpy()
            record("raster scaled", f"courtyard x {s:g}, {size[0]}x{size[1]}", a, m, ok, f"same ids, depth rel {rel:.1e}")


def sampling_and_sizes(dev):
    scene = builtin_scene("courtyard")
    for width, height in ((1, 1), (1, 13), (13, 1), (7, 5), (24, 24)):
        camera = builtin_camera("courtyard", width, height)
        g = rasterize(scene, camera, device=dev)
        mask = g.mask.numpy().astype(bool)
        for nd, ns in ((1, 1), (1, 64), (64, 1), (64, 64)):
            for formulation in ("horizon", "split"):
                a = hbao(g, params=HBAOParams(directions=nd, steps=ns, formulation=formulation, radius=1.0), device=dev)
                record(f"sampling {formulation}", f"{width}x{height}, {nd} dirs x {ns} steps", a.blurred.numpy(), mask)


def planes(dev):
    # Grazing: a floor seen edge-on, handed over with the exactly perpendicular normal (0, 1, 0).
    g = plane_gbuffer(24, 24, 40.0, (0.0, 1.0, 1e-3), 1.0, dev)
    gn = g.numpy()
    normal = np.where(gn["mask"][..., None], [0.0, 1.0, 0.0], 0.0)
    g = GBuffer.from_arrays(gn["depth"], normal, gn["mask"], intrinsics=g.intrinsics, device=dev)
    mask = g.mask.numpy().astype(bool)
    for formulation in ("horizon", "split"):
        for normals in ("gbuffer", "depth"):
            a = hbao_raw(g, HBAOParams(formulation=formulation, normals=normals), radius=0.5, device=dev).numpy()
            record(f"grazing {formulation}", f"normal perpendicular to view, normals {normals}", a, mask,
                   note="finite; the normal handed over is 0.06 deg off the depth's plane" if normals == "gbuffer" else "")
    # float32 limit: an unbiased tilted open plane, R_px = 8, at growing focal lengths.
    for fov in (40.0, 0.4, 0.004, 4e-5):
        for z in (1e-3, 1e6):
            g = plane_gbuffer(32, 32, fov, (0.5, -0.6, 0.62), z, dev)
            fx = g.intrinsics[0]
            mask = g.mask.numpy().astype(bool)
            for bias in (0.0, 10.0):
                a = hbao_raw(g, HBAOParams(angle_bias=bias), radius=8 * z / fx, device=dev).numpy()
                err = 1.0 - a[mask].min()
                ok = err < 4e-7 * fx if bias == 0.0 else err < 1e-6 or fx > 1e6
                record("float32 open plane", f"fx {fx:.2g}, z {z:g}, R/z {8 / fx:.1e}, bias {bias:g}", a, mask, ok,
                       f"1 - min A = {err:.2e} = {err / fx:.1e} fx")


def bad_input(dev):
    # A corrupted external G-buffer must equal the clean one with those pixels masked out.
    rng = np.random.default_rng(1)
    depth = 2.0 + rng.random((16, 16))
    normal = rng.normal(size=(16, 16, 3))
    corrupt = rng.random((16, 16)) < 0.2
    dirty_depth, dirty_normal = depth.copy(), normal.copy()
    bad_depths = [np.nan, np.inf, -np.inf, -1.0, 0.0]
    bad_normals = [(np.nan, 0, 0), (0, 0, 0), (1e30, 1e30, 0)]  # the last is valid: it is normalised
    expected_bad = 0
    for k, (j, i) in enumerate(zip(*np.nonzero(corrupt))):
        if k % 2:
            dirty_depth[j, i] = bad_depths[k % len(bad_depths)]
            expected_bad += bad_depths[k % len(bad_depths)] != 0.0  # without a mask depth 0 is background, not invalid
        else:
            dirty_normal[j, i] = bad_normals[k % 3]
            expected_bad += k % 3 != 2
    intr = (20.0, 20.0, 8.0, 8.0)
    dirty = GBuffer.from_arrays(dirty_depth, dirty_normal, None, intrinsics=intr, device=dev)
    keep = dirty.mask.numpy().astype(bool)
    clean = GBuffer.from_arrays(np.where(keep, dirty_depth, 1.0), np.where(keep[..., None], dirty_normal, 1.0), keep,
                                intrinsics=intr, device=dev)
    for formulation in ("horizon", "split"):
        p = HBAOParams(formulation=formulation, radius=1.0)
        a, b = hbao(dirty, params=p, device=dev), hbao(clean, params=p, device=dev)
        same = np.array_equal(a.raw.numpy(), b.raw.numpy()) and np.array_equal(a.blurred.numpy(), b.blurred.numpy())
        record(f"corrupt G-buffer {formulation}", "NaN/inf/neg/0 depth, NaN/0/1e30 normals, 20% of pixels",
               a.blurred.numpy(), keep, same and dirty.invalid_pixels == expected_bad,
               f"{dirty.invalid_pixels} invalid reported; same bits as the clean buffer: {same}")
    scene = builtin_scene("courtyard")
    result = render(scene, Camera(eye=(0.0, 5.0, 0.0), target=(0.0, 10.0, 0.1), width=9, height=7),
                    HBAOParams(directions=2, steps=2), device=dev)
    record("all background", "camera looking at the sky", result.ao, None,
           bool(not result.mask.any() and np.all(result.ao_raw == 1.0) and np.all(result.ao == 1.0)), "A = 1, sky")
    g = plane_gbuffer(6, 5, 40.0, (0, 0, 1), 2.0, dev)
    for name, fn in [
        ("directions 0", lambda: HBAOParams(directions=0)),
        ("steps -1", lambda: HBAOParams(steps=-1)),
        ("radius 0", lambda: HBAOParams(radius=0.0)),
        ("radius nan", lambda: HBAOParams(radius=float("nan"))),
        ("radius 1e39 (inf in float32)", lambda: HBAOParams(radius=1e39)),
        ("angle_bias 90", lambda: HBAOParams(angle_bias=90.0)),
        ("formulation foo", lambda: HBAOParams(formulation="foo")),
        ("attenuation cubic", lambda: HBAOParams(attenuation="cubic")),
        ("device cuda:7", lambda: hbao_raw(g, HBAOParams(), device="cuda:7")),
        ("depth int32", lambda: GBuffer.from_arrays(np.ones((3, 4), np.int32), None, intrinsics=(4, 4, 2, 1.5))),
        ("normal wrong shape", lambda: GBuffer.from_arrays(np.ones((3, 4)), np.ones((4, 3, 3)), intrinsics=(4, 4, 2, 1.5))),
        ("width 0", lambda: Camera(width=0)),
    ]:
        refused("validation", name, fn)


def reference_extremes(dev):
    scene = builtin_scene("box").transformed(1e6)
    camera = Camera.frame(scene, 7, 5)
    g = rasterize(scene, camera, device=dev)
    mask = g.mask.numpy().astype(bool)
    for factor in (1e-6, 1.0, 1e6):
        ref = reference_ao(scene, camera, factor * scene.width, samples=16, gbuffer=g, device=dev)
        record("reference", f"box x 1e6, R = {factor:g} W, 16 rays", ref.visibility, mask,
               bool(np.all(ref.visibility == 1.0)), "convex: open at every radius")


def main():
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--device", default="cpu", help="Warp device (default cpu)")
    p.add_argument("--json", type=Path, default=None, help="also write the rows here as JSON")
    args = p.parse_args()
    for part in (radius_sweep, scale_invariance, rasteriser, sampling_and_sizes, planes, bad_input, reference_extremes):
        part(args.device)
        write_json(args.json, {"device": args.device, "rows": ROWS, "complete": False})  # kept if a later part dies
    failed = [r for r in ROWS if r["outcome"].startswith("FAIL")]
    print_table(f"Stability at the extremes on {args.device}: {len(ROWS) - len(failed)} of {len(ROWS)} cases ok", ROWS,
                ["case", "params", "min_A", "max_A", "mean_A", "finite", "in_0_1", "outcome"])
    write_json(args.json, {"device": args.device, "rows": ROWS, "complete": True})
    return 1 if failed else 0


if __name__ == "__main__":
    sys.exit(main())
