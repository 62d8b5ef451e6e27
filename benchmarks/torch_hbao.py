"""The "horizon" estimator as a Python user would write it without Warp: vectorised PyTorch.

Tensors over all directions x pixels, a Python loop over the steps; float32 throughout, on any
torch device. It follows the generated "horizon" kernel (hbao_warp.ao.make_kernel with the
functions of hbao_warp.ao.estimators.HORIZON) operation by operation: the covered depth, the
facing normal, the projected radius capped by the image diagonal (or max_radius_pixels), the
tangent elevation from the tangent plane (orthographic fallback), the angle bias, and each
sample read as hbao_warp.ao.device.surface_at does (texel floor(q); the texel's height above the
tangent plane placed on the exact view ray through q; the texel centre where the plane is
grazing). The per-pixel rotation and first-step fraction are inputs, so that the Warp noise
(hbao_warp.ao.plan.horizon_noise) can be passed in and both draw the same. Results agree with
Warp to float32 rounding, except where a rounding difference moves a step across a texel edge.

Run as a script it checks that agreement, on the CPU or the GPU (PyTorch needed; benchmarks/perf.py
times the two):

    python -m benchmarks.torch_hbao [DATA_DIR] [--device cpu] [--size 128x96] [--json F] [--commit HASH]
    python -m benchmarks.torch_hbao --scene room    # a built-in scene in place of the Dragon

two scenes (the Dragon at its second resolution, or ``--scene``; the built-in courtyard) and
parameter sets that cover one and many directions and steps, each attenuation, the angle bias,
the contrast, a pixel cap on the radius and tiny and huge radii, each against
hbao_warp.ao.hbao_raw with the same noise; it exits 1 where an image differs by more than 1e-3
on more than 0.1% of its covered pixels, or at all on the background. ``--json`` writes a results
file of record: the device, its driver, the Warp and PyTorch versions, the commit and the command
with every image's agreement. Without PyTorch it stops with one line (exit 2).
"""

from __future__ import annotations

import math

import numpy as np

try:
    import torch
except ImportError:  # benchmarks.perf imports this module only where PyTorch is installed
    torch = None

GRAZING = 1.0e-3
REL_EPS = 1.0e-6
ATTENUATION_CODE = {"none": 0, "linear": 1, "quadratic": 2}


def _unproject(px, py, z, intr):
    fx, fy, cx, cy = intr
    return torch.stack([(px - cx) / fx * z, (cy - py) / fy * z, -z], dim=-1)


def _plane_depth(px, py, p, n, intr):
    """Depth of the plane (p, n) along the view ray through (px, py); 0 where missed or grazing."""
    ray = _unproject(px, py, torch.ones_like(px), intr)
    n_ray = (n * ray).sum(-1)
    n_p = (n * p).sum(-1)
    hit = (n_p < 0) & (n_ray < -GRAZING * torch.linalg.vector_norm(ray, dim=-1))
    return torch.where(hit, n_p / torch.where(hit, n_ray, torch.ones_like(n_ray)), torch.zeros_like(n_p))


def horizon_ao_torch(depth, mask, normal, intrinsics, radius, rotation, first, directions=8, steps=8,
                     angle_bias_deg=10.0, attenuation="quadratic", contrast=1.0, max_radius_px=None):
    """Raw ambient visibility (H, W) float32 of the "horizon" estimator.

    depth (H, W) float, mask (H, W) bool, normal (H, W, 3) view-space, intrinsics (fx, fy, cx, cy),
    radius in world units; rotation (radians) and first (fraction) (H, W), the per-pixel draws.
    """
    dev = depth.device
    f32 = torch.float32
    h, w = depth.shape
    intr = tuple(float(v) for v in intrinsics)
    z = torch.where(mask & torch.isfinite(depth) & (depth > 0), depth, torch.zeros((), dtype=f32, device=dev)).to(f32)
    jj, ii = torch.meshgrid(torch.arange(h, device=dev), torch.arange(w, device=dev), indexing="ij")
    px = ii.to(f32) + 0.5
    py = jj.to(f32) + 0.5
    p = _unproject(px, py, z, intr)
    length = torch.linalg.vector_norm(normal, dim=-1, keepdim=True)
    toward_camera = -p / torch.linalg.vector_norm(p, dim=-1, keepdim=True).clamp_min(1e-30)
    good = torch.isfinite(length) & (length > 1e-6)
    n = torch.where(good, normal / torch.where(good, length, torch.ones_like(length)), toward_camera).to(f32)

    cap = math.hypot(h, w) if max_radius_px is None else min(float(max_radius_px), math.hypot(h, w))
    # float32 throughout, as the kernel computes radius * fx / z
    radius_fx = torch.tensor(radius, dtype=f32, device=dev) * torch.tensor(intr[0], dtype=f32, device=dev)
    radius_px = torch.clamp(radius_fx / torch.where(z > 0, z, torch.ones_like(z)), max=cap)
    active = (z > 0) & (radius_px >= 1.0)
    step_px = radius_px / float(steps + 1)

    k = torch.arange(directions, device=dev, dtype=f32).view(-1, 1, 1)
    theta = rotation.unsqueeze(0) + k * (2.0 * math.pi) / float(directions)  # (Nd, H, W)
    dx, dy = torch.cos(theta), torch.sin(theta)
    p3, n3, z3 = p.unsqueeze(0), n.unsqueeze(0), z.unsqueeze(0)
    px3, py3 = px.unsqueeze(0), py.unsqueeze(0)

    # Tangent elevation in each direction.
    plane = _plane_depth(px3 + dx, py3 + dy, p3, n3, intr)
    t_persp = _unproject(px3 + dx, py3 + dy, plane, intr) - p3
    t_ortho = torch.stack([dx, -dy, -(n3[..., 0] * dx - n3[..., 1] * dy) / n3[..., 2].clamp_min(1e-4)], dim=-1)
    t = torch.where((plane > 0).unsqueeze(-1), t_persp, t_ortho)
    t_len = torch.linalg.vector_norm(t, dim=-1)
    sin_t = torch.where(t_len > 0, (t[..., 2] / torch.where(t_len > 0, t_len, torch.ones_like(t_len))).clamp(-1, 1),
                        torch.zeros_like(t_len))
    bias = math.radians(angle_bias_deg)
    sin_h = torch.sin(torch.clamp(torch.asin(sin_t) + bias, max=0.5 * math.pi))

    code = ATTENUATION_CODE[attenuation]
    flat_z = z.reshape(-1)
    occlusion = torch.zeros_like(sin_h)
    zero = torch.zeros((), dtype=f32, device=dev)
    for s in range(steps):
        offset = (float(s) + first.unsqueeze(0)) * step_px.unsqueeze(0)
        qx = px3 + offset * dx
        qy = py3 + offset * dy
        inside = (qx >= 0) & (qy >= 0) & (qx < w) & (qy < h)
        ti = torch.where(inside, qx, zero).to(torch.int64)
        tj = torch.where(inside, qy, zero).to(torch.int64)
        own = (ti == ii) & (tj == jj)
        zt = flat_z[tj * w + ti]
        valid = inside & ~own & (zt > 0)
        cx = ti.to(f32) + 0.5
        cy = tj.to(f32) + 0.5
        plane_texel = _plane_depth(cx, cy, p3, n3, intr)
        plane_q = _plane_depth(qx, qy, p3, n3, intr)
        zq = zt + (plane_q - plane_texel)
        on_q = (plane_texel > 0) & (plane_q > 0) & (zq > 0)
        sample = torch.where(on_q.unsqueeze(-1), _unproject(qx, qy, zq, intr), _unproject(cx, cy, zt, intr))
        hvec = sample - p3
        r = torch.linalg.vector_norm(hvec, dim=-1)
        ok = valid & (r < radius) & (r > REL_EPS * z3)
        sin_s = hvec[..., 2] / torch.where(ok, r, torch.ones_like(r))
        rise = ok & (sin_s > sin_h)
        x = r / radius
        weight = 1.0 - x * x if code == 2 else (1.0 - x if code == 1 else torch.ones_like(x))
        occlusion = occlusion + torch.where(rise, weight * (sin_s - sin_h), zero)
        sin_h = torch.where(rise, sin_s, sin_h)

    total = occlusion.sum(0) / (float(directions) * (1.0 - math.sin(bias)))
    a = torch.clamp(1.0 - contrast * total, 0.0, 1.0)
    return torch.where(active, a, torch.ones_like(a))


# name, directions, steps, attenuation, angle bias (degrees), max radius (pixels), contrast, radius / scene width
CHECKS = [
    ("default", 8, 8, "quadratic", 10.0, None, 1.0, 0.25),
    ("1 x 1", 1, 1, "quadratic", 10.0, None, 1.0, 0.25),
    ("16 x 16 linear, no bias", 16, 16, "linear", 0.0, None, 1.0, 0.25),
    ("4 x 12 none, bias 30, contrast 2", 4, 12, "none", 30.0, None, 2.0, 0.25),
    ("radius capped at 6 px", 8, 8, "quadratic", 10.0, 6.0, 1.0, 0.25),
    ("7 x 3, radius 2 W", 7, 3, "quadratic", 10.0, None, 1.0, 2.0),
    ("radius 0.005 W, under a pixel", 8, 8, "quadratic", 10.0, None, 1.0, 0.005),
]
TOLERANCE = 1.0e-3  # a step moved across a texel edge by rounding changes a pixel by more
TOLERATED_SHARE = 1.0e-3


def main() -> int:
    from benchmarks.common import (base_parser, describe_device, fail, load_benchmark_scene, parse_size, pick_device,
                                   print_table, record, write_json)
    from hbao_warp import Camera, HBAOParams, builtin_camera, builtin_scene
    from hbao_warp.ao import hbao_raw
    from hbao_warp.ao.plan import horizon_noise
    from hbao_warp.raster import Rasterizer

    p = base_parser("PyTorch's horizon estimator against the Warp kernel: the same image?",
                    mesh="stanford/dragon_vrip_res2.ply.gz")
    p.add_argument("--size", type=lambda text: parse_size(text, least=8), default="128x96")
    args = p.parse_args()
    if torch is None:
        fail("benchmarks.torch_hbao needs PyTorch: install torch (for CUDA, a build for the machine's CUDA)")
    dev = pick_device(args.device)
    device = describe_device(dev)  # once: on CUDA it runs nvidia-smi
    head = record(dev, device, torch=torch.__version__, size=list(args.size))
    torch_device = "cuda" if dev.is_cuda else "cpu"
    width, height = args.size
    name, first = load_benchmark_scene(args)
    first_camera = builtin_camera(args.scene, width, height) if args.scene else Camera.frame(first, width, height)
    courtyard = builtin_scene("courtyard")
    scenes = [(name, first, first_camera), ("courtyard", courtyard, builtin_camera("courtyard", width, height))]
    rows = []
    for scene_name, scene, camera in scenes:
        g = Rasterizer(scene, camera, device=dev).run()
        mask = g.mask.numpy().astype(bool)
        inputs = [torch.from_numpy(a.numpy().copy()).to(torch_device) for a in (g.depth, g.mask, g.normal)]
        for name, d, s, attenuation, bias, max_px, contrast, fraction in CHECKS:
            params = HBAOParams(radius=fraction * scene.width, directions=d, steps=s, attenuation=attenuation,
                                angle_bias=bias, max_radius_pixels=max_px, contrast=contrast)
            warp_image = hbao_raw(g, params, device=dev).numpy().copy()  # a view on the CPU: copied
            rotation, first = horizon_noise(tuple(g.depth.shape), params.seed, d, params.jitter, device=dev)
            noise = [torch.from_numpy(a.numpy().copy()).to(torch_device) for a in (rotation, first)]
            torch_image = horizon_ao_torch(*inputs, g.intrinsics, params.radius, *noise, d, s, bias, attenuation,
                                           contrast, max_px).cpu().numpy()
            diff = np.abs(torch_image - warp_image)
            share = float((diff[mask] > TOLERANCE).mean())
            rows.append({"scene": scene_name, "params": name, "mean_abs_diff": float(diff[mask].mean()),
                         "max_abs_diff": float(diff[mask].max()), "share_over_1e-3": share,
                         "background_max_diff": float(diff[~mask].max()) if (~mask).any() else 0.0,
                         "ok": share <= TOLERATED_SHARE and bool(np.all(diff[~mask] == 0.0))})
            write_json(args.json, {**head, "rows": rows, "complete": False})
    write_json(args.json, {**head, "rows": rows, "agree": sum(r["ok"] for r in rows), "images": len(rows),
                           "complete": True})
    print(f"device: {device}; torch {torch.__version__}; {width}x{height}")
    print_table(f"PyTorch against Warp, the same noise: {sum(r['ok'] for r in rows)} of {len(rows)} images agree", rows,
                ["scene", "params", "mean_abs_diff", "max_abs_diff", "share_over_1e-3", "background_max_diff", "ok"])
    return 0 if all(r["ok"] for r in rows) else 1


if __name__ == "__main__":
    raise SystemExit(main())
