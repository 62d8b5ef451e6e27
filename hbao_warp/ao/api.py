"""The AO stage's Python face: one G-buffer in, ambient visibility out, for any registered
estimator and any speed variant."""

from __future__ import annotations

from dataclasses import dataclass

import warp as wp

from .._memory import gbuffer_arrays, output_array
from ..params import ATTENUATION_CODE, HBAOParams, params_or_default, reference_settings
from ..raster import GBuffer, guard_band_pixels
from ..scene import check_scene_and_camera
from .estimators import GTAO, estimator_of
from .gbuffer import depth_normals, resolve_ao_radius
from .hybrid import FallbackStats, check_hybrid, fallback_constants, fallback_stats, view_mesh
from .kernels import ao_constants, check_finite, compiled_kernel, gbuffer_view, launch_ao, make_kernel
from .plan import AOPlan, uses_ao_plan


@dataclass
class AOResult:
    """Ambient visibility of one G-buffer: ``raw`` estimator output and ``blurred`` (both (H, W)
    float32 Warp arrays, 1 = unoccluded, background 1), and the world ``radius`` used;
    ``fallback``, the hybrid estimator's :class:`~hbao_warp.ao.hybrid.FallbackStats` (how much was
    traced), None without it."""

    raw: wp.array
    blurred: wp.array
    radius: float
    fallback: FallbackStats | None = None


def scene_knowledge(gbuffer: GBuffer, params: HBAOParams, estimator):
    """The G-buffer the AO kernel reads for ``params`` (the guard band's grown one where
    ``params.guard_band`` asks for it) and its depth layers (None unless the estimator reads
    them); ValueError naming what the G-buffer lacks."""
    source = gbuffer
    if params.guard_band:
        want = guard_band_pixels(params.guard_band, gbuffer.depth.shape[1], gbuffer.depth.shape[0])
        if gbuffer.guard is None or gbuffer.margin != want:
            raise ValueError(f"params.guard_band={params.guard_band!r} needs a G-buffer rasterised with that guard band "
                             f"({want} pixels; rasterize(..., **params.raster_options())), got one with "
                             f"{gbuffer.margin} pixels")
        source = gbuffer.guard
    layers = None
    if estimator.reads == "layers":
        layers = source.layers
        if layers is None or layers.count < params.layers:
            have = 1 if layers is None else layers.count
            raise ValueError(f"estimator {estimator.name!r} reads {params.layers} depth layers; the G-buffer has {have} "
                             "(rasterize(..., **params.raster_options()))")
    return source, layers


class AOLaunch:
    """One exact-kernel AO launch of ``params``' estimator on ``gbuffer``, everything prepared in
    the constructor (the G-buffer's arrays, the constants, and with ``params.fallback_rays`` the
    scene's view-space mesh, its BVH built by ``bvh``: see :data:`hbao_warp.reference.BVH_CONSTRUCTORS`),
    so that :meth:`run` is the launch alone and can be timed. ``out`` receives the image, ``bent``
    the bent normals where ``want_bent``."""

    def __init__(self, gbuffer, params, radius=None, device=None, out=None, want_bent=False, scene=None, bvh=None):
        world_radius = resolve_ao_radius(gbuffer, params, radius)  # checks the G-buffer
        self.params = params
        self.estimator = estimator = estimator_of(params)
        self.hybrid = hybrid = bool(params.fallback_rays)
        if hybrid:
            check_hybrid(params, estimator, scene)
            if gbuffer.camera is None:
                raise ValueError(f"fallback_rays={params.fallback_rays} traces the scene from the G-buffer's camera, "
                                 "and this G-buffer has none (given as arrays): rasterise it, or set fallback_rays=0")
            check_scene_and_camera(scene, gbuffer.camera)
        source, layers = scene_knowledge(gbuffer, params, estimator)
        dev, depth, normal, mask = gbuffer_arrays(source, device)
        if params.normals == "depth":
            normal = depth_normals(source, device=dev)
        shape = tuple(gbuffer.depth.shape)
        self.device = dev
        self.covered = gbuffer.mask
        self.out = output_array(out, shape, wp.float32, dev)
        self.bent = wp.empty(shape, dtype=wp.vec3, device=dev) if want_bent else None
        self.constants = ao_constants(params, shape, source.intrinsics, world_radius, want_bent=want_bent,
                                      margin=gbuffer.margin if source is not gbuffer else 0,
                                      layer_count=0 if layers is None else params.layers)
        self.view = gbuffer_view(depth, normal, mask, layers)
        if hybrid:
            self.mesh, eps_abs = view_mesh(scene, gbuffer.camera, dev, bvh)
            settings = reference_settings(params.estimator, params, params.sector_weighting)
            fallback_constants(self.constants, params, settings["weighting"],
                               ATTENUATION_CODE[settings["attenuation"]], eps_abs)
            self.view.mesh = self.mesh.id
            self.view.flagged = wp.zeros(shape, dtype=wp.int32, device=dev)
        if estimator.builtin:
            self.kernel = make_kernel(estimator, hybrid=hybrid, shape=shape)
        else:
            self.kernel = compiled_kernel(estimator, dev, hybrid=hybrid, shape=shape)

    def run(self) -> wp.array:
        """Launch, and return ``out``."""
        launch_ao(self.kernel, self.view, self.constants, self.out, self.device, bent_out=self.bent)
        return self.out

    def fallback_stats(self) -> FallbackStats | None:
        """What the last :meth:`run` traced (None without the hybrid)."""
        if not self.hybrid:
            return None
        return fallback_stats(self.view.flagged, self.covered.numpy().astype(bool), self.params.directions,
                              self.estimator.sides, self.params.fallback_rays)


def _run_estimator(gbuffer, params, radius, device, out=None, want_bent=False, scene=None):
    """The estimator's image, its bent normals (or None) and, with ``params.fallback_rays``, the
    hybrid's :class:`FallbackStats` (else None)."""
    launch = AOLaunch(gbuffer, params, radius, device, out, want_bent, scene)
    launch.run()
    if not launch.estimator.builtin:
        check_finite(launch.estimator, launch.out)
    return launch.out, launch.bent, launch.fallback_stats()


def hbao_raw_stats(gbuffer: GBuffer, params: HBAOParams | None = None, radius: float | None = None, device=None,
                   out: wp.array | None = None, scene=None) -> tuple[wp.array, FallbackStats | None]:
    """:func:`hbao_raw` and, with ``params.fallback_rays``, the hybrid's :class:`FallbackStats`
    (the fraction of pixels and of slices traced; None without it)."""
    params = params_or_default(params)
    if uses_ao_plan(params):
        return AOPlan(gbuffer, params, radius=radius, device=device, out=out).run(), None
    image, _, stats = _run_estimator(gbuffer, params, radius, device, out, scene=scene)
    return image, stats


def hbao_raw(
    gbuffer: GBuffer, params: HBAOParams | None = None, radius: float | None = None, device=None,
    out: wp.array | None = None, scene=None,
) -> wp.array:
    """Raw (unblurred) ambient visibility of the estimator ``params`` selects, (H, W) float32 in
    [0, 1]; background pixels are 1.

    ``radius`` (world units) overrides the one ``params`` and the G-buffer give
    (see :func:`resolve_ao_radius`). ``scene``: the scene the G-buffer was rasterised from, which
    the hybrid estimator (``params.fallback_rays``) traces; not read without it.
    """
    return hbao_raw_stats(gbuffer, params, radius, device, out, scene)[0]


def estimate(gbuffer: GBuffer, params: HBAOParams | None = None, estimator: str | None = None,
             radius: float | None = None, device=None, scene=None) -> wp.array:
    """Raw ambient visibility of ``gbuffer`` by ``estimator`` (a registered name, or ``"horizon"``
    / ``"split"`` for HBAO with that formulation; None: ``params.estimator``), (H, W) float32 in
    [0, 1], background 1. Every option comes from ``params``; ``scene`` as for :func:`hbao_raw`."""
    params = params_or_default(params)
    if estimator is not None:
        if estimator in ("horizon", "split"):
            params = params.replace(estimator="hbao", formulation=estimator)
        else:
            params = params.replace(estimator=estimator)
    return hbao_raw(gbuffer, params, radius=radius, device=device, scene=scene)


def gtao(gbuffer: GBuffer, params: HBAOParams | None = None, radius: float | None = None,
         device=None, scene=None) -> tuple[wp.array, wp.array]:
    """GTAO visibility (H, W) float32 and bent normals (H, W) vec3 (unit, view space; 0 on
    background), from one launch; ``params.multibounce_albedo`` and ``params.falloff_range`` apply.
    Where nothing is marched (``R_px < 1``) the bent normal is the normal; with the hybrid
    (``params.fallback_rays``, ``scene``) it is that of the slices not traced."""
    params = params_or_default(params).replace(estimator=GTAO.name)
    return _run_estimator(gbuffer, params, radius, device, want_bent=True, scene=scene)[:2]


def bent_normals(gbuffer: GBuffer, params: HBAOParams | None = None, radius: float | None = None,
                 device=None) -> wp.array:
    """GTAO's bent normals, (H, W) vec3: the cosine-weighted mean unoccluded direction per pixel."""
    return gtao(gbuffer, params, radius, device)[1]
