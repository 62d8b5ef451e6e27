"""The AO stage's Python face: one G-buffer in, ambient visibility out, for any registered
estimator and any speed variant."""

from __future__ import annotations

from dataclasses import dataclass

import warp as wp

from .._memory import gbuffer_arrays, output_array
from ..params import HBAOParams, params_or_default
from ..raster import GBuffer
from .estimators import GTAO, estimator_of
from .gbuffer import depth_normals, resolve_ao_radius
from .kernels import ao_constants, check_finite, compiled_kernel, gbuffer_view, launch_ao, make_kernel
from .plan import AOPlan, uses_ao_plan


@dataclass
class AOResult:
    """Ambient visibility of one G-buffer: ``raw`` estimator output and ``blurred`` (both (H, W)
    float32 Warp arrays, 1 = unoccluded, background 1), and the world ``radius`` used."""

    raw: wp.array
    blurred: wp.array
    radius: float


def _run_estimator(gbuffer, params, radius, device, out=None, want_bent=False):
    world_radius = resolve_ao_radius(gbuffer, params, radius)  # checks the G-buffer
    dev, depth, normal, mask = gbuffer_arrays(gbuffer, device)
    if params.normals == "depth":
        normal = depth_normals(gbuffer, device=dev)
    estimator = estimator_of(params)
    out = output_array(out, depth.shape, wp.float32, dev)
    bent = wp.empty(depth.shape, dtype=wp.vec3, device=dev) if want_bent else None
    c = ao_constants(params, depth.shape, gbuffer.intrinsics, world_radius, want_bent=want_bent)
    kernel = make_kernel(estimator) if estimator.builtin else compiled_kernel(estimator, dev)
    launch_ao(kernel, gbuffer_view(depth, normal, mask), c, out, dev, bent_out=bent)
    if not estimator.builtin:
        check_finite(estimator, out)
    return out, bent


def hbao_raw(
    gbuffer: GBuffer, params: HBAOParams | None = None, radius: float | None = None, device=None, out: wp.array | None = None
) -> wp.array:
    """Raw (unblurred) ambient visibility of the estimator ``params`` selects, (H, W) float32 in
    [0, 1]; background pixels are 1.

    ``radius`` (world units) overrides the one ``params`` and the G-buffer give
    (see :func:`resolve_ao_radius`).
    """
    params = params_or_default(params)
    if uses_ao_plan(params):
        return AOPlan(gbuffer, params, radius=radius, device=device, out=out).run()
    return _run_estimator(gbuffer, params, radius, device, out)[0]


def estimate(gbuffer: GBuffer, params: HBAOParams | None = None, estimator: str | None = None,
             radius: float | None = None, device=None) -> wp.array:
    """Raw ambient visibility of ``gbuffer`` by ``estimator`` (a registered name, or ``"horizon"``
    / ``"split"`` for HBAO with that formulation; None: ``params.estimator``), (H, W) float32 in
    [0, 1], background 1. Every option comes from ``params``."""
    params = params_or_default(params)
    if estimator is not None:
        if estimator in ("horizon", "split"):
            params = params.replace(estimator="hbao", formulation=estimator)
        else:
            params = params.replace(estimator=estimator)
    return hbao_raw(gbuffer, params, radius=radius, device=device)


def gtao(gbuffer: GBuffer, params: HBAOParams | None = None, radius: float | None = None,
         device=None) -> tuple[wp.array, wp.array]:
    """GTAO visibility (H, W) float32 and bent normals (H, W) vec3 (unit, view space; 0 on
    background), from one launch; ``params.multibounce_albedo`` and ``params.falloff_range`` apply.
    Where nothing is marched (``R_px < 1``) the bent normal is the normal."""
    params = params_or_default(params).replace(estimator=GTAO.name)
    return _run_estimator(gbuffer, params, radius, device, want_bent=True)


def bent_normals(gbuffer: GBuffer, params: HBAOParams | None = None, radius: float | None = None,
                 device=None) -> wp.array:
    """GTAO's bent normals, (H, W) vec3: the cosine-weighted mean unoccluded direction per pixel."""
    return gtao(gbuffer, params, radius, device)[1]
