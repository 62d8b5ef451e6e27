"""What the AO stage takes from a G-buffer besides its arrays: the world radius and, where asked
for, normals reconstructed from depth."""

from __future__ import annotations

import numpy as np
import warp as wp

from .._memory import check_gbuffer, gbuffer_arrays
from ..params import FLOAT32_MAX, HBAOParams
from ..raster import GBuffer
from .kernels import depth_normals_kernel


def resolve_ao_radius(gbuffer: GBuffer, params: HBAOParams, radius: float | None = None) -> float:
    """World radius: ``radius`` if given, else ``params.resolve_radius(gbuffer.scene_width)``, else a
    quarter of the largest extent of the covered view-space positions."""
    check_gbuffer(gbuffer)
    if not isinstance(params, HBAOParams):
        raise ValueError(f"params must be an HBAOParams, got {type(params).__name__}")
    if radius is not None:
        ok = isinstance(radius, (int, float, np.floating)) and not isinstance(radius, bool)
        if not (ok and 0 < radius <= FLOAT32_MAX):  # also refuses nan and inf
            raise ValueError(f"radius must be a number in (0, {FLOAT32_MAX:.8g}] (world units) or None, got {radius!r}")
        return float(radius)
    if params.radius is not None or gbuffer.scene_width is not None:
        return params.resolve_radius(gbuffer.scene_width)
    points = gbuffer.view_positions()[gbuffer.mask.numpy().astype(bool)]
    points = points[np.all(np.isfinite(points), axis=1)]
    extent = float(np.max(np.ptp(points, axis=0))) if len(points) else 0.0
    if extent <= 0.0:
        return 1.0  # fewer than two distinct covered points: nothing can occlude, any radius gives A = 1
    return params.resolve_radius(extent)


def depth_normals(gbuffer: GBuffer, device=None) -> wp.array:
    """View-space normals reconstructed from depth (the 2008 sample's way), (H, W) vec3.

    Each axis takes the shorter of the differences to its two covered neighbours, so a normal
    never mixes the two sides of a depth edge. Where an axis has no covered neighbour the
    G-buffer normal is used (or the direction to the camera if that is unusable). Background: 0.
    """
    check_gbuffer(gbuffer)
    dev, depth, normal, mask = gbuffer_arrays(gbuffer, device)
    out = wp.empty(depth.shape, dtype=wp.vec3, device=dev)
    wp.launch(depth_normals_kernel, dim=depth.shape, inputs=[depth, mask, normal, gbuffer.intrinsics_wp], outputs=[out], device=dev)
    return out
