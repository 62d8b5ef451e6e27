"""The ladder of oracles: where a screen-space estimator's error comes from, pixel by pixel.

From the same surface points as the ray-traced reference, with the same rays (directions, seeds,
weighting, attenuation and self-intersection offsets: :mod:`hbao_warp.reference`), trace against
progressively richer knowledge of the scene:

* rung (a) ``"one_layer"``: the viewport's depth buffer as a height field of infinite thickness.
  A brute-force screen-space march: the best any method reading one depth layer can do;
* rung (b) ``"guard_band"``: (a) read through a guard band rasterised beyond the viewport;
* rung (c) ``"layers"``: (b) with several depth layers, each of the finite thickness its back
  face gives (:class:`hbao_warp.raster.DepthLayers`);
* rung (d) ``"mesh"``: the full mesh, which is the reference itself.

The differences of consecutive rungs split the total error of an estimator (:meth:`LadderResult.parts`):
sampling (the estimate against its own converged value, :func:`converged_ao`), the
estimator (its converged value against rung a: a horizon against "a hit within R" on the same one
layer), the guard band (a against b), hidden layers and thickness (b against c) and the rest (c
against d: surfaces beyond the layers kept, in front of the near plane, or thinner than a pixel).

The march: each ray from ``P + n eps`` of length ``R - eps`` is clipped to the near plane,
projected, and sampled at ``steps`` points evenly spaced on screen (perspective-correct along the
ray), at most ``STEP_PX`` pixels and ``R / MIN_STEPS`` apart. A sample occludes when it lies behind
the front surface of a layer of the pixel it projects to and in front of that layer's back face;
each surface is read as the plane through its pixel's depth with its normal, so a flat surface
does not occlude itself between pixel centres. The first occluding sample is refined by bisection
and weighted by ``W(t)`` at its distance. A sample outside the buffers ends the ray unoccluded:
a segment's projection, once out of the (convex) image, does not come back.
"""

from __future__ import annotations

import math
import time
from dataclasses import dataclass, field

import numpy as np
import warp as wp

from ._device import resolve_device
from .camera import Camera, project, unproject, view_ray
from .params import ATTENUATION_CODE, HBAOParams, params_or_default
from .raster import GBuffer, rasterize
from .reference import (
    EPS_REL,
    WEIGHTING_CODE,
    ReferenceResult,
    _batch_seed,
    _batch_stats,
    _validate,
    falloff,
    next_direction,
    ray_batch,
    reference_ao,
)
from .scene import check_scene_and_camera

wp.set_module_options({"enable_backward": False})

RUNGS = ("one_layer", "guard_band", "layers", "mesh")
RUNG_LETTERS = {"one_layer": "a", "guard_band": "b", "layers": "c", "mesh": "d"}
# The parts of the error, in ladder order, and the two images each compares.
PARTS = (
    ("sampling", "estimate", "converged"),
    ("estimator", "converged", "one_layer"),
    ("guard_band", "one_layer", "guard_band"),
    ("layers", "guard_band", "layers"),
    ("rest", "layers", "mesh"),
)
# March spacing: at most STEP_PX pixels on screen and R / MIN_STEPS along the ray, at most MAX_STEPS samples.
STEP_PX = 0.5
MIN_STEPS = 128
MAX_STEPS = 8192
BISECTIONS = 8
# The converged screen-space answer: the estimator with this many directions and steps, no jitter.
CONVERGED_DIRECTIONS = 64
CONVERGED_STEPS = 64
# The ladder's defaults: a guard band of a quarter of the image's larger side, four layers.
DEFAULT_GUARD_BAND = 0.25
DEFAULT_LAYERS = 4


@wp.func
def _surface_depth(depth: float, n: wp.vec3, cx: float, cy: float, ray: wp.vec3, intr: wp.vec4) -> float:
    """Depth along ``ray`` of the plane through the pixel centre (cx, cy) at ``depth`` with normal ``n``."""
    p = unproject(cx, cy, depth, intr)
    denom = wp.dot(n, ray)
    z = depth
    if denom < -1.0e-6 * wp.length(ray):  # a plane seen edge-on keeps the pixel's depth
        z = wp.dot(n, p) / denom
    return z


@wp.func
def _occludes(
    x: wp.vec3,
    front: wp.array3d(dtype=float),
    front_normal: wp.array3d(dtype=wp.vec3),
    back: wp.array3d(dtype=float),
    back_normal: wp.array3d(dtype=wp.vec3),
    layers: int,
    finite: int,
    intr: wp.vec4,
    margin: int,
) -> int:
    """1 if view-space point ``x`` lies inside a layer of the pixel it projects to, 0 if not, -1 if
    it projects outside the buffers."""
    s = project(x, intr)
    ii = int(wp.floor(s[0])) + margin
    jj = int(wp.floor(s[1])) + margin
    if ii < 0 or jj < 0 or ii >= front.shape[2] or jj >= front.shape[1]:
        return -1
    z = -x[2]
    ray = view_ray(s[0], s[1], intr)
    cx = float(ii - margin) + 0.5
    cy = float(jj - margin) + 0.5
    for p in range(layers):
        f = front[p, jj, ii]
        if f <= 0.0:
            return 0
        if z > _surface_depth(f, front_normal[p, jj, ii], cx, cy, ray, intr):
            if finite == 0:
                return 1
            b = back[p, jj, ii]
            if b <= 0.0:
                return 1  # no back face behind this layer: solid to the far plane
            if z < _surface_depth(b, back_normal[p, jj, ii], cx, cy, ray, intr):
                return 1
    return 0


@wp.kernel
def _march_batch(
    depth: wp.array2d(dtype=float),
    normal: wp.array2d(dtype=wp.vec3),
    mask: wp.array2d(dtype=wp.bool),
    front: wp.array3d(dtype=float),
    front_normal: wp.array3d(dtype=wp.vec3),
    back: wp.array3d(dtype=float),
    back_normal: wp.array3d(dtype=wp.vec3),
    layers: int,
    finite: int,
    margin: int,
    intr: wp.vec4,
    near: float,
    radius: float,
    weighting: int,
    attenuation: int,
    stratified: int,
    batch: int,
    batch_seed: int,
    eps_rel: float,
    acc_sum: wp.array2d(dtype=wp.float64),
    acc_sq: wp.array2d(dtype=wp.float64),
    acc_batch_sq: wp.array2d(dtype=wp.float64),
):
    j, i = wp.tid()
    if not mask[j, i]:
        return
    # The reference's point, frame, offsets and random numbers (reference._trace_batch), draw for draw.
    # The G-buffer has no mesh, so no mesh rounding term: eps_abs 0.
    rays = ray_batch(depth, normal, intr, i, j, radius, eps_rel, 0.0, batch_seed, batch)
    eps = rays.ray.eps
    s = float(0.0)
    s2 = float(0.0)
    for k in range(batch):
        rays = next_direction(rays, k, stratified, weighting)
        d = rays.d
        start = rays.ray.origin + d * eps
        length = radius - eps
        # Clip to the near plane: nothing in front of it is in any buffer.
        z0 = -start[2]
        z1 = -(start[2] + d[2] * length)
        if z1 < near:
            length = (z0 - near) / wp.max(z0 - z1, 1.0e-30) * length
        end = start + d * length
        steps = MIN_STEPS
        if length > 0.0:
            span = wp.length(project(end, intr) - project(start, intr))
            steps = wp.clamp(int(wp.ceil(span / STEP_PX)), MIN_STEPS, MAX_STEPS)
        occ = float(0.0)
        if length > 0.0:
            # Evenly spaced on screen: 1/z and x/z are linear in the screen parameter.
            w0 = 1.0 / z0
            w1 = 1.0 / (-end[2])
            h0 = start * w0
            h1 = end * w1
            lo = float(0.0)
            for m in range(1, steps + 1):
                u = float(m) / float(steps)
                x = (h0 * (1.0 - u) + h1 * u) / (w0 * (1.0 - u) + w1 * u)
                hit = _occludes(x, front, front_normal, back, back_normal, layers, finite, intr, margin)
                if hit < 0:
                    break
                if hit == 1:
                    hi = u
                    for b in range(BISECTIONS):
                        mid = 0.5 * (lo + hi)
                        xm = (h0 * (1.0 - mid) + h1 * mid) / (w0 * (1.0 - mid) + w1 * mid)
                        if _occludes(xm, front, front_normal, back, back_normal, layers, finite, intr, margin) == 1:
                            hi = mid
                        else:
                            lo = mid
                    xh = (h0 * (1.0 - hi) + h1 * hi) / (w0 * (1.0 - hi) + w1 * hi)
                    occ = falloff(wp.length(xh - start) + eps, radius, attenuation)
                    break
                lo = u
        s += occ
        s2 += occ * occ

    acc_sum[j, i] = acc_sum[j, i] + wp.float64(s)
    acc_sq[j, i] = acc_sq[j, i] + wp.float64(s2)
    acc_batch_sq[j, i] = acc_batch_sq[j, i] + wp.float64(s) * wp.float64(s)


KNOWLEDGE = ("one_layer", "guard_band", "layers")


def _knowledge_arrays(gbuffer: GBuffer, knowledge: str):
    """(front, front_normal, back, back_normal, layers, finite, margin) of what ``knowledge`` reads."""
    if knowledge == "one_layer":
        source, margin = gbuffer, 0
    else:
        source = gbuffer.guard if gbuffer.guard is not None else gbuffer
        margin = gbuffer.margin
    if knowledge == "layers":
        layers = source.layers
        if layers is None:
            raise ValueError("knowledge 'layers' needs a G-buffer rasterised with layers (rasterize(..., layers=k))")
        return (layers.front_depth, layers.front_normal, layers.back_depth, layers.back_normal, layers.count, 1,
                margin)
    h, w = source.depth.shape
    front = source.depth.reshape((1, h, w))
    front_normal = source.normal.reshape((1, h, w))
    return front, front_normal, front, front_normal, 1, 0, margin


def screen_traced_ao(
    gbuffer: GBuffer,
    knowledge: str,
    radius: float,
    weighting: str = "uniform",
    attenuation: str = "quadratic",
    samples: int = 256,
    batch: int = 32,
    seed: int = 0,
    sampler: str = "random",
    near: float | None = None,
    device=None,
) -> ReferenceResult:
    """The rays of :func:`hbao_warp.reference.reference_ao` (same arguments, same draws) traced in
    screen space against ``knowledge``: ``"one_layer"`` (the viewport's depth as a height field of
    infinite thickness), ``"guard_band"`` (the same through the G-buffer's guard band, if it has
    one) or ``"layers"`` (the guard band's depth layers with their thickness).

    ``near`` (the camera's near plane, the G-buffer's camera's by default) ends rays coming closer.
    Always runs every batch (no ``target_stderr``): the same rays as a reference of ``samples``.
    """
    t0 = time.perf_counter()
    if not isinstance(gbuffer, GBuffer):
        raise ValueError(f"gbuffer must be a hbao_warp.GBuffer, got {type(gbuffer).__name__}")
    if knowledge not in KNOWLEDGE:
        raise ValueError(f"knowledge must be one of {', '.join(map(repr, KNOWLEDGE))}; got {knowledge!r}")
    _validate(radius, weighting, attenuation, samples, None, batch, seed, sampler)
    if near is None:
        near = gbuffer.camera.near if gbuffer.camera is not None else 0.0
    if not (isinstance(near, (int, float, np.floating)) and math.isfinite(near) and near >= 0.0):
        raise ValueError(f"near must be a finite number >= 0, got {near!r}")
    dev = resolve_device(device if device is not None else gbuffer.device)
    arrays = _knowledge_arrays(gbuffer, knowledge)
    on_dev = lambda a: a if a.device == dev else wp.clone(a, device=dev)  # noqa: E731
    front, front_normal, back, back_normal = (on_dev(a) for a in arrays[:4])
    count, finite, margin = arrays[4:]
    depth, normal, mask = (on_dev(a) for a in (gbuffer.depth, gbuffer.normal, gbuffer.mask))
    shape = tuple(depth.shape)
    acc = [wp.zeros(shape, dtype=wp.float64, device=dev) for _ in range(3)]
    stratified = int(sampler == "stratified")
    batch = min(batch, samples)
    batches = max(1, -(-samples // batch))
    for b in range(batches):
        wp.launch(_march_batch, dim=shape, device=dev,
                  inputs=[depth, normal, mask, front, front_normal, back, back_normal, count, finite, margin,
                          gbuffer.intrinsics_wp, float(near), float(radius), WEIGHTING_CODE[weighting],
                          ATTENUATION_CODE[attenuation], stratified, batch, _batch_seed(seed, b), EPS_REL, *acc])
    visibility = wp.zeros(shape, dtype=wp.float32, device=dev)
    stderr = wp.zeros(shape, dtype=wp.float32, device=dev)
    unconverged = wp.zeros(1, dtype=wp.int32, device=dev)
    wp.launch(_batch_stats, dim=shape, device=dev,
              inputs=[mask, *acc, batches, batch, stratified, -1.0, visibility, stderr, unconverged])
    return ReferenceResult(
        visibility=visibility.numpy(), stderr=stderr.numpy(), samples=batches * batch, converged=False,
        mask=mask.numpy().astype(bool), radius=float(radius), weighting=weighting, attenuation=attenuation,
        elapsed_ms=(time.perf_counter() - t0) * 1e3, sampler=sampler, seed=seed,
    )


def _rmse(a, b, mask) -> float:
    d = (np.asarray(a, dtype=np.float64) - np.asarray(b, dtype=np.float64))[mask]
    return float(np.sqrt(np.mean(d * d))) if d.size else math.nan


def _bias(a, b, mask) -> float:
    d = (np.asarray(a, dtype=np.float64) - np.asarray(b, dtype=np.float64))[mask]
    return float(np.mean(d)) if d.size else math.nan


@dataclass
class LadderResult:
    """The rungs of :func:`oracle_ladder` and the estimator they explain.

    rungs: visibility (H, W) of each of :data:`RUNGS`, 1 on background; ``rungs["mesh"]`` is the reference.
    stderr: each rung's per-pixel standard error (the rungs share their rays, so their differences
        are far less noisy than this).
    estimate, converged: the estimator's raw visibility and its converged value (None if not asked for).
    mask: pixels scored (covered in the G-buffer).
    radius, weighting, attenuation, samples, seed, sampler: the rays.
    margin: the guard band in pixels; layers: the depth layers of rung c.
    elapsed_ms: wall time of each rung and of the estimator (``"estimate"``, ``"converged"``).
    """

    rungs: dict
    stderr: dict
    estimate: np.ndarray | None
    converged: np.ndarray | None
    mask: np.ndarray
    radius: float
    weighting: str
    attenuation: str
    samples: int
    seed: int
    sampler: str
    margin: int
    layers: int
    elapsed_ms: dict = field(default_factory=dict)

    def image(self, name: str) -> np.ndarray:
        """A rung, ``"estimate"`` or ``"converged"``, by name."""
        if name in self.rungs:
            return self.rungs[name]
        value = {"estimate": self.estimate, "converged": self.converged}.get(name)
        if value is None:
            raise ValueError(f"no image {name!r} in this ladder; it has {', '.join(self.names())}")
        return value

    def names(self) -> list[str]:
        """The images held, estimator first, then the rungs from (a) to (d)."""
        return [n for n in ("estimate", "converged") if getattr(self, n) is not None] + list(RUNGS)

    def parts(self, metric: str = "rmse") -> dict:
        """The error split along the ladder: ``sampling``, ``estimator``, ``guard_band``, ``layers``,
        ``rest`` (each the RMSE, or with ``metric="bias"`` the mean signed difference, of the
        earlier image minus the later, over ``mask``: positive where the earlier is too bright) and ``total`` (the estimate, or without one the
        converged value, against the reference). Parts whose images were not computed are left out.
        The biases add up to the total bias; the RMSEs do not add (the parts can correlate)."""
        if metric not in ("rmse", "bias"):
            raise ValueError(f"metric must be 'rmse' or 'bias', got {metric!r}")
        score = _rmse if metric == "rmse" else _bias
        have = set(self.names())
        out = {}
        for name, earlier, later in PARTS:
            if earlier in have and later in have:
                # Signed as "what the earlier image gets wrong that the later one fixes".
                out[name] = score(self.image(earlier), self.image(later), self.mask)
        first = "estimate" if self.estimate is not None else ("converged" if self.converged is not None else None)
        if first is not None:
            out["total"] = score(self.image(first), self.rungs["mesh"], self.mask)
        return out

    def errors(self, metric: str = "rmse") -> dict:
        """Each image against the reference (rung d): RMSE, or mean signed error with ``metric="bias"``."""
        score = _rmse if metric == "rmse" else _bias
        return {n: score(self.image(n), self.rungs["mesh"], self.mask) for n in self.names()}


def converged_params(params: HBAOParams, directions: int = CONVERGED_DIRECTIONS,
                     steps: int = CONVERGED_STEPS) -> HBAOParams:
    """The same estimator with many directions and steps, no jitter, no blur: its output is the
    screen-space answer the configuration converges to."""
    return params.replace(directions=directions, steps=steps, jitter=False, blur_radius=0)


def converged_ao(gbuffer, params: HBAOParams, directions: int = CONVERGED_DIRECTIONS,
                 steps: int = CONVERGED_STEPS, device=None, scene=None) -> np.ndarray:
    """(H, W) float32 converged visibility of ``params`` (see :func:`converged_params`); ``scene``:
    what a hybrid (``params.fallback_rays``) traces."""
    from .ao import hbao_raw, resolve_ao_radius

    radius = resolve_ao_radius(gbuffer, params)
    return hbao_raw(gbuffer, converged_params(params, directions, steps), radius=radius, device=device,
                    scene=scene).numpy()


def oracle_ladder(
    scene,
    camera: Camera,
    params: HBAOParams | None = None,
    *,
    guard_band=DEFAULT_GUARD_BAND,
    layers: int = DEFAULT_LAYERS,
    min_separation: float = 0.0,
    samples: int = 256,
    batch: int = 32,
    seed: int = 0,
    sampler: str = "random",
    estimator: bool = True,
    reference: ReferenceResult | None = None,
    gbuffer: GBuffer | None = None,
    device=None,
) -> LadderResult:
    """The four rungs for ``scene`` seen by ``camera``, with the radius, weighting and attenuation
    of ``params``'s estimator (:func:`hbao_warp.params.reference_settings`), and with
    ``estimator=True`` that estimator's raw image and its converged value.

    ``guard_band`` (pixels or a fraction of the larger side, :func:`hbao_warp.raster.guard_band_pixels`)
    and ``layers`` (>= 1) are what rungs b and c know; ``min_separation`` as in
    :func:`~hbao_warp.raster.rasterize`. ``samples``, ``batch``, ``seed`` and ``sampler`` are those
    of :func:`~hbao_warp.reference.reference_ao`; every rung traces the same rays. ``reference``
    (rung d, traced if None) must be of these settings; ``gbuffer`` (rasterised if None, with the
    guard band and layers) must then carry them.
    """
    from .ao import resolve_ao_radius
    from .params import reference_settings
    from .pipeline import hbao

    params = params_or_default(params)
    check_scene_and_camera(scene, camera)
    if not isinstance(estimator, bool):
        raise ValueError(f"estimator must be True or False, got {estimator!r}")
    dev = resolve_device(device)
    times = {}
    if gbuffer is None:
        t0 = time.perf_counter()
        gbuffer = rasterize(scene, camera, device=dev, guard_band=guard_band, layers=layers,
                            min_separation=min_separation)
        times["raster"] = (time.perf_counter() - t0) * 1e3
    elif not isinstance(gbuffer, GBuffer):
        raise ValueError(f"gbuffer must be a hbao_warp.GBuffer, got {type(gbuffer).__name__}")
    if (gbuffer.guard or gbuffer).layers is None:
        raise ValueError("gbuffer must carry depth layers for rung c: rasterize(scene, camera, guard_band=..., layers=k)")
    settings = reference_settings(params.estimator, params, params.sector_weighting)
    radius = resolve_ao_radius(gbuffer, params)
    rays = dict(radius=radius, samples=samples, batch=batch, seed=seed, sampler=sampler, **settings)
    rungs, stderr = {}, {}
    for knowledge in KNOWLEDGE:
        if knowledge == "guard_band" and gbuffer.margin == 0:
            rungs[knowledge], stderr[knowledge] = rungs["one_layer"], stderr["one_layer"]
            continue
        result = screen_traced_ao(gbuffer, knowledge, near=camera.near, device=dev, **rays)
        rungs[knowledge], stderr[knowledge] = result.visibility, result.stderr
        times[knowledge] = result.elapsed_ms
    if reference is None:
        reference = reference_ao(scene, camera, gbuffer=gbuffer, device=dev, **rays)
        times["mesh"] = reference.elapsed_ms
    elif not isinstance(reference, ReferenceResult):
        raise ValueError(f"reference must be a ReferenceResult, got {type(reference).__name__}")
    elif reference.visibility.shape != gbuffer.depth.shape:
        raise ValueError(f"reference has shape {reference.visibility.shape}, expected {tuple(gbuffer.depth.shape)}")
    rungs["mesh"], stderr["mesh"] = np.asarray(reference.visibility), np.asarray(reference.stderr)
    estimate = converged = None
    if estimator:
        t0 = time.perf_counter()
        estimate = hbao(gbuffer, camera, params, device=dev).raw.numpy()
        times["estimate"] = (time.perf_counter() - t0) * 1e3
        t0 = time.perf_counter()
        converged = converged_ao(gbuffer, params, device=dev)
        times["converged"] = (time.perf_counter() - t0) * 1e3
    count = (gbuffer.guard or gbuffer).layers.count
    return LadderResult(
        rungs=rungs, stderr=stderr, estimate=estimate, converged=converged,
        mask=gbuffer.mask.numpy().astype(bool), radius=radius, weighting=settings["weighting"],
        attenuation=settings["attenuation"], samples=int(reference.samples), seed=seed, sampler=sampler,
        margin=gbuffer.margin, layers=count, elapsed_ms=times,
    )


def ladder_figure(result: LadderResult, title: str | None = None, vmax: float = 0.3):
    """Error maps (image minus reference) of the estimator and of rungs a to c, and a bar chart of
    the parts of the error (RMSE and bias). Returns the matplotlib figure."""
    import matplotlib.pyplot as plt

    if not isinstance(result, LadderResult):
        raise ValueError(f"result must be a LadderResult, got {type(result).__name__}")
    names = [n for n in result.names() if n != "mesh"]
    labels = {"estimate": "estimator", "converged": "converged estimator", "one_layer": "(a) one layer",
              "guard_band": "(b) + guard band", "layers": "(c) + layers, thickness"}
    fig, axes = plt.subplots(1, len(names) + 1, figsize=(3.0 * (len(names) + 1) + 1.5, 3.2),
                             gridspec_kw={"width_ratios": [1] * len(names) + [1.5]})
    ref = result.rungs["mesh"]
    rmse = result.errors()
    image = None
    for ax, name in zip(axes, names):
        err = np.where(result.mask, result.image(name) - ref, np.nan)
        image = ax.imshow(err, cmap="RdBu_r", vmin=-vmax, vmax=vmax)
        ax.set_title(f"{labels[name]}\nRMSE {rmse[name]:.3f}", fontsize=9)
        ax.set_axis_off()
    fig.colorbar(image, ax=list(axes[:-1]), fraction=0.02, pad=0.01, label="visibility - reference")
    parts_rmse, parts_bias = result.parts("rmse"), result.parts("bias")
    keys = [k for k in parts_rmse if k != "total"] + ["total"]
    x = np.arange(len(keys))
    bar = axes[-1]
    bar.bar(x - 0.2, [parts_rmse[k] for k in keys], 0.4, label="RMSE")
    bar.bar(x + 0.2, [parts_bias[k] for k in keys], 0.4, label="bias")
    bar.axhline(0.0, color="k", lw=0.5)
    bar.set_xticks(x, [k.replace("_", " ") for k in keys], rotation=45, ha="right", fontsize=8)
    bar.set_title("parts of the error", fontsize=9)
    bar.legend(fontsize=8)
    if title:
        fig.suptitle(title, fontsize=10)
    return fig
