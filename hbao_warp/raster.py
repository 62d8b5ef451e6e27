"""Rasterisation of a triangle soup into a G-buffer (linear depth, view-space normals, coverage)."""

from __future__ import annotations

import math
from contextlib import nullcontext
from dataclasses import dataclass
from typing import Any

import numpy as np
import warp as wp

from ._device import resolve_device
from .camera import Camera, project, view_ray
from .scene import check_scene_and_camera

# No gradients are taken through these kernels: no backward code (half the compile time).
wp.set_module_options({"enable_backward": False})


@dataclass
class GBuffer:
    """Per-pixel surface data, all on one Warp device.

    depth: (H, W) float32 view-space linear depth; 0 where ``mask`` is False.
    normal: (H, W) vec3 unit view-space normals facing the camera; 0 where ``mask`` is False.
    mask: (H, W) bool coverage. Background and invalid input pixels are False here and nowhere
        else: no later stage reads a depth value to decide what is background.
    triangle_id: (H, W) int32 index of the visible triangle, -1 for background (-2 for pixels of
        an external G-buffer, which has no triangles).
    intrinsics: (fx, fy, cx, cy) in pixels.
    camera: the camera that made it, if any.
    scene_width: the scene's width, used for the default radius; ``None`` if unknown.
    invalid_pixels: covered input pixels :meth:`from_arrays` dropped for an unusable depth or normal.
    depth_is_packed: True when ``depth`` is finite and > 0 exactly where ``mask`` is True and 0
        elsewhere, as the rasteriser and :meth:`from_arrays` make it; the fast AO passes then
        read depth alone and skip their packing pass. Leave it False for arrays built by hand, and
        set it False after writing into the arrays.
    guard: with a guard band (``rasterize(guard_band=...)``), the G-buffer of the image grown by
        ``margin`` pixels on every side, its intrinsics' principal point moved by ``margin``: pixel
        ``(j, i)`` here is its pixel ``(j + margin, i + margin)``, bit for bit. ``None`` without one.
    margin: the guard band's width in pixels (0 without one).
    layers: :class:`DepthLayers` of this image (``rasterize(layers=k)``), ``None`` if not asked for.
    """

    depth: wp.array
    normal: wp.array
    mask: wp.array
    triangle_id: wp.array
    intrinsics: tuple
    camera: Camera | None = None
    scene_width: float | None = None
    invalid_pixels: int = 0
    depth_is_packed: bool = False
    guard: "GBuffer | None" = None
    margin: int = 0
    layers: "DepthLayers | None" = None

    @property
    def height(self) -> int:
        return int(self.depth.shape[0])

    @property
    def width(self) -> int:
        return int(self.depth.shape[1])

    @property
    def device(self):
        return self.depth.device

    @property
    def intrinsics_wp(self) -> wp.vec4:
        return wp.vec4(*self.intrinsics)

    def numpy(self) -> dict[str, np.ndarray]:
        """Host copies: depth (H, W), normal (H, W, 3), mask (H, W) bool, triangle_id (H, W)."""
        return {
            "depth": self.depth.numpy(),
            "normal": self.normal.numpy(),
            "mask": self.mask.numpy().astype(bool),
            "triangle_id": self.triangle_id.numpy(),
        }

    @classmethod
    def from_arrays(
        cls,
        depth,
        normal=None,
        mask=None,
        intrinsics=None,
        camera: Camera | None = None,
        scene_width: float | None = None,
        device=None,
    ) -> "GBuffer":
        """A G-buffer from buffers made elsewhere (numpy or Warp arrays).

        depth: (H, W) float view-space linear depth (> 0 on surfaces).
        normal: (H, W, 3) float view-space normals, or a Warp vec3 array of shape (H, W); ``None``
            when normals are to be reconstructed from depth (``HBAOParams(normals="depth")``).
        mask: (H, W) bool coverage; ``None`` means every pixel with a valid depth, and a depth
            of exactly 0 is then background (the usual convention), not an invalid pixel.
        intrinsics: (fx, fy, cx, cy) in pixels, or ``camera``.

        Pixels whose depth is not finite or not positive (below float32's smallest normal
        number), or whose normal is not finite or has zero length, are invalid: they are
        cleared to 0, left out of ``mask`` and counted in ``invalid_pixels``, so that no later
        stage reads them. Normals of any finite non-zero length are normalised and turned to
        face the camera.
        """
        dev = resolve_device(device)
        if intrinsics is None:
            if camera is None:
                raise ValueError("intrinsics=(fx, fy, cx, cy) or camera is required")
            intrinsics = camera.intrinsics
        intr = np.asarray(intrinsics, dtype=np.float64).reshape(-1)
        if intr.shape != (4,) or not np.all(np.isfinite(intr)) or intr[0] <= 0 or intr[1] <= 0:
            raise ValueError(f"intrinsics must be 4 finite numbers (fx, fy, cx, cy) with fx, fy > 0, got {intrinsics!r}")
        if camera is not None and not isinstance(camera, Camera):
            raise ValueError(f"camera must be None or a hbao_warp.Camera, got {type(camera).__name__}")
        if scene_width is not None:
            # The radius fraction is taken of it: a non-positive width would give a radius of 0 or less.
            ok = isinstance(scene_width, (int, float, np.integer, np.floating)) and not isinstance(scene_width, bool)
            if not (ok and math.isfinite(scene_width) and scene_width > 0):
                raise ValueError(f"scene_width must be None or a finite number > 0 (world units), got {scene_width!r}")
            scene_width = float(scene_width)
        depth_wp = _as_warp("depth", depth, wp.float32, 2, dev)  # a Warp array's dtype is wp.float32, not float
        h, w = depth_wp.shape
        if normal is None:
            normal_wp = wp.zeros((h, w), dtype=wp.vec3, device=dev)
            has_normal = 0
        else:
            normal_wp = _as_warp("normal", normal, wp.vec3, 2, dev, shape=(h, w))
            has_normal = 1
        if mask is None:
            mask_wp = wp.full((h, w), True, dtype=wp.bool, device=dev)
        else:
            mask_wp = _as_warp("mask", mask, wp.bool, 2, dev, shape=(h, w))
        if camera is not None and (camera.width, camera.height) != (w, h):
            raise ValueError(f"camera resolution {camera.width}x{camera.height} does not match depth {w}x{h}")
        out = cls(
            depth=wp.empty((h, w), dtype=float, device=dev),
            normal=wp.empty((h, w), dtype=wp.vec3, device=dev),
            mask=wp.empty((h, w), dtype=wp.bool, device=dev),
            triangle_id=wp.full((h, w), -2, dtype=wp.int32, device=dev),
            intrinsics=tuple(float(x) for x in intr),
            camera=camera,
            scene_width=scene_width,
            depth_is_packed=True,  # the kernel below writes 0 wherever it clears the mask
        )
        invalid = wp.zeros(1, dtype=wp.int32, device=dev)
        wp.launch(
            _sanitise_kernel, dim=(h, w), device=dev,
            inputs=[depth_wp, normal_wp, has_normal, mask_wp, int(mask is not None), out.intrinsics_wp, out.depth,
                    out.normal, out.mask, out.triangle_id, invalid],
        )
        out.invalid_pixels = int(invalid.numpy()[0])
        return out

    def view_positions(self) -> np.ndarray:
        """View-space positions (H, W, 3) of every pixel centre at its depth (0 on background)."""
        fx, fy, cx, cy = self.intrinsics
        d = self.depth.numpy().astype(np.float64)
        i = np.arange(self.width) + 0.5
        j = np.arange(self.height) + 0.5
        u = (i[None, :] - cx) / fx
        v = (cy - j[:, None]) / fy
        return np.stack([u * d, v * d, -d], axis=-1)


@dataclass
class DepthLayers:
    """The first ``count`` solids along each pixel's view ray, by depth peeling.

    Arrays of shape (count, H, W), layer 0 first:

    front_depth: linear depth where the ray enters layer p; layer 0 is the visible surface (the
        G-buffer's depth, of either facing); layers p >= 1 are front faces (winding normal against
        the ray) behind the back face of layer p - 1. 0 where there is no such layer.
    back_depth: linear depth of the first back face (where the ray leaves a solid) behind
        ``front_depth[p]``: the layer's thickness is ``back_depth - front_depth``. 0 where no back
        face follows (an open surface, or no layer): the layer is then solid to the far plane, as a
        one-layer estimator assumes, and there is no layer p + 1.
    front_normal, back_normal: view-space unit normals of those surfaces, facing the camera (0 where none).
    front_triangle, back_triangle: their triangle ids, -1 where none.
    separation: the ``min_separation`` they were peeled with (world units).
    """

    ARRAYS = ("front_depth", "front_normal", "front_triangle", "back_depth", "back_normal", "back_triangle")

    front_depth: wp.array
    front_normal: wp.array
    front_triangle: wp.array
    back_depth: wp.array
    back_normal: wp.array
    back_triangle: wp.array
    separation: float = 0.0

    @property
    def count(self) -> int:
        return int(self.front_depth.shape[0])

    @classmethod
    def empty(cls, count: int, height: int, width: int, device, separation: float = 0.0) -> "DepthLayers":
        shape = (count, height, width)
        return cls(*(wp.empty(shape, dtype=t, device=device) for t in (float, wp.vec3, wp.int32) * 2),
                   separation=separation)

    def numpy(self) -> dict[str, np.ndarray]:
        """Host copies of the six arrays, by name."""
        return {name: getattr(self, name).numpy() for name in self.ARRAYS}


# --------------------------------------------------------------------------------------------
# Rasterisation.
#
# One thread per triangle walks the triangle's pixel bounding box. Coverage uses integer edge
# functions on vertices snapped to 1/256 pixel, so two triangles sharing an edge evaluate exactly
# opposite edge functions and the top-left rule gives every pixel on the edge to exactly one of
# them (no double hits, no cracks). Depth does not come from interpolated vertex attributes: each
# covered pixel intersects its view ray with the triangle's plane, which is perspective-correct
# by construction and as exact as a ray cast.
#
# Visibility is race-free: each covered pixel does one 64-bit atomic_min of a key packing the
# quantised log-depth (high 32 bits) over the triangle id (low 32 bits). Equal depths resolve to
# the lower id on every backend, so CPU and CUDA produce the same image. A resolve pass then
# recomputes the exact depth and the normal of the winning triangle.
# --------------------------------------------------------------------------------------------

SUBPIXEL = 256  # fixed-point vertex positions: 8 bits of sub-pixel precision
HALF_SUBPIXEL = SUBPIXEL // 2
# Snapped coordinates stay below 2^30 so that edge-function products fit in int64; vertices
# projecting further out than this (triangles grazing the near plane) use a float64 edge test.
GUARD_PX = float(2**21)
EMPTY_KEY = np.uint64(0xFFFFFFFFFFFFFFFF)
# Triangles whose clamped screen box exceeds BIG_TRIANGLE_PIXELS go to a second pass where
# BIG_TILES x BIG_TILES threads share each one; up to BIG_CAPACITY of them per frame (the rest
# stay in the per-triangle pass, which is slower for them but still correct).
BIG_TRIANGLE_PIXELS = 2048
BIG_TILES = 128  # a frame-filling triangle's tile work spread widest without idling (docs/performance.md)
BIG_CAPACITY = 256
# Threads of the big-triangle pass, which stride over its (triangle, tile) items: 2^18 fills a
# GPU of 132 SMs x 2048 threads while costing little when there is nothing to do.
BIG_THREADS = 1 << 18
# Smallest normal float32: external depths and normal lengths below it are invalid input.
FLT_MIN = wp.constant(1.17549435e-38)
# Depth layers: a surface closer than this fraction of its depth behind the previous one is the same
# surface (a coplanar face, a box standing on a floor); a user separation may ask for more.
LAYER_EPS_REL = wp.constant(1e-5)
# Most depth layers a rasteriser writes.
MAX_LAYERS = 8
# Largest guard band: a pixel count, or a fraction of the image's larger side.
MAX_GUARD_PIXELS = 16384
MAX_GUARD_FRACTION = 1.0


@wp.kernel(grid_stride=False)
def _to_view_kernel(
    vertices: wp.array(dtype=wp.vec3), rotation: wp.mat33, eye: wp.vec3, out: wp.array(dtype=wp.vec3)
):
    tid = wp.tid()
    out[tid] = rotation * (vertices[tid] - eye)


@wp.func
def _plane_depth(a: wp.vec3, b: wp.vec3, c: wp.vec3, px: float, py: float, intr: wp.vec4) -> float:
    """Linear depth where the view ray through (px, py) meets the plane of triangle abc (0 if none)."""
    n = wp.cross(b - a, c - a)
    r = view_ray(px, py, intr)
    denom = wp.dot(n, r)
    z = float(0.0)
    if denom != 0.0:
        z = wp.dot(n, a) / denom
    if not wp.isfinite(z):
        z = 0.0
    return z


@wp.func
def _depth_key(z: float, tri: int, log_near: float, inv_log_range: float) -> wp.uint64:
    # Quantised log-depth keeps constant relative precision from near to far.
    t = (wp.log(wp.float64(z)) - wp.float64(log_near)) * wp.float64(inv_log_range)
    t = wp.clamp(t, wp.float64(0.0), wp.float64(1.0))
    q = wp.uint64(t * wp.float64(4294967294.0))
    return (q << wp.uint64(32)) | wp.uint64(tri)


@wp.func
def _snap(x: float) -> wp.int64:
    return wp.int64(wp.floor(x * float(SUBPIXEL) + 0.5))


@wp.func
def _top_left(dx: wp.int64, dy: wp.int64) -> bool:
    # Direct3D's rule for triangles of positive edge-function area (clockwise on a y-down screen):
    # a top edge is horizontal and runs right, a left edge runs up. For an edge and its reverse
    # exactly one is top-left, so a shared edge's pixels go to exactly one triangle.
    return dy < wp.int64(0) or (dy == wp.int64(0) and dx > wp.int64(0))


@wp.func
def _edge_inside(e: wp.int64, dx: wp.int64, dy: wp.int64) -> bool:
    return e > wp.int64(0) or (e == wp.int64(0) and _top_left(dx, dy))


@wp.func
def _cover(
    keys: wp.array2d(dtype=wp.uint64),
    j: int,
    i: int,
    margin: int,
    z: float,
    tri: int,
    a: wp.vec3,
    b: wp.vec3,
    c: wp.vec3,
    intr: wp.vec4,
    log_near: float,
    inv_log_range: float,
):
    """The nearest surface: every fragment competes (the ordinary pass)."""
    wp.atomic_min(keys, j + margin, i + margin, _depth_key(z, tri, log_near, inv_log_range))


@wp.struct
class _Peel:
    """One depth-peeling pass: the fragments of one facing deeper than a given depth per pixel."""

    keys: wp.array2d(dtype=wp.uint64)
    behind: wp.array2d(dtype=float)  # a fragment counts only deeper than this; 0: nothing to peel here
    front: int  # 1: front faces (the view ray enters a solid), 0: back faces (it leaves one)
    separation: float  # fragments closer than this behind ``behind`` are the same surface


@wp.func
def _cover(
    peel: _Peel,
    j: int,
    i: int,
    margin: int,
    z: float,
    tri: int,
    a: wp.vec3,
    b: wp.vec3,
    c: wp.vec3,
    intr: wp.vec4,
    log_near: float,
    inv_log_range: float,
):
    """A peeling pass: only fragments of the pass's facing, deeper than ``behind`` plus the separation."""
    jj = j + margin
    ii = i + margin
    behind = peel.behind[jj, ii]
    if behind <= 0.0:
        return
    if z <= behind + wp.max(peel.separation, LAYER_EPS_REL * behind):
        return
    # The same facing rule as the resolve pass: a triangle faces the camera where its winding
    # normal points against the view ray.
    front = wp.dot(wp.cross(b - a, c - a), view_ray(float(i) + 0.5, float(j) + 0.5, intr)) < 0.0
    if front == (peel.front != 0):
        wp.atomic_min(peel.keys, jj, ii, _depth_key(z, tri, log_near, inv_log_range))


@wp.func
def _raster_screen(
    s0: wp.vec2,
    s1: wp.vec2,
    s2: wp.vec2,
    a: wp.vec3,
    b: wp.vec3,
    c: wp.vec3,
    tri: int,
    intr: wp.vec4,
    width: int,
    height: int,
    margin: int,
    near: float,
    far: float,
    log_near: float,
    inv_log_range: float,
    tile: int,
    tiles: int,
    keys: Any,
):
    """Cover the pixels of the screen triangle s0 s1 s2 (the projected vertices of abc, or of a
    part of it left by near clipping) of triangle abc."""
    lo_x = wp.min(wp.min(s0[0], s1[0]), s2[0])
    hi_x = wp.max(wp.max(s0[0], s1[0]), s2[0])
    lo_y = wp.min(wp.min(s0[1], s1[1]), s2[1])
    hi_y = wp.max(wp.max(s0[1], s1[1]), s2[1])
    if not (wp.isfinite(lo_x) and wp.isfinite(hi_x) and wp.isfinite(lo_y) and wp.isfinite(hi_y)):
        return
    # Pixels run from -margin to width - 1 + margin: the viewport and its guard band.
    i0 = int(wp.max(wp.ceil(lo_x - 0.5), -float(margin)))
    i1 = int(wp.min(wp.floor(hi_x - 0.5), float(width - 1 + margin)))
    j0 = int(wp.max(wp.ceil(lo_y - 0.5), -float(margin)))
    j1 = int(wp.min(wp.floor(hi_y - 0.5), float(height - 1 + margin)))
    if tiles > 1:
        # This thread covers one tile of a tiles x tiles split of the bounding box.
        tw = (i1 - i0 + tiles) // tiles
        th = (j1 - j0 + tiles) // tiles
        i0 = i0 + (tile % tiles) * tw
        j0 = j0 + (tile // tiles) * th
        i1 = wp.min(i1, i0 + tw - 1)
        j1 = wp.min(j1, j0 + th - 1)
    if i0 > i1 or j0 > j1:
        return
    exact = (
        lo_x > -float(margin) - GUARD_PX
        and lo_y > -float(margin) - GUARD_PX
        and hi_x < float(width + margin) + GUARD_PX
        and hi_y < float(height + margin) + GUARD_PX
    )
    if exact:
        x0 = _snap(s0[0])
        y0 = _snap(s0[1])
        x1 = _snap(s1[0])
        y1 = _snap(s1[1])
        x2 = _snap(s2[0])
        y2 = _snap(s2[1])
        area = (x1 - x0) * (y2 - y0) - (y1 - y0) * (x2 - x0)
        if area == wp.int64(0):
            return
        if area < wp.int64(0):  # orient counter-clockwise in the edge-function sense
            tx = x1
            ty = y1
            x1 = x2
            y1 = y2
            x2 = tx
            y2 = ty
        half = wp.int64(HALF_SUBPIXEL)
        sub = wp.int64(SUBPIXEL)
        for j in range(j0, j1 + 1):
            py = wp.int64(j) * sub + half
            for i in range(i0, i1 + 1):
                px = wp.int64(i) * sub + half
                e0 = (x1 - x0) * (py - y0) - (y1 - y0) * (px - x0)
                e1 = (x2 - x1) * (py - y1) - (y2 - y1) * (px - x1)
                e2 = (x0 - x2) * (py - y2) - (y0 - y2) * (px - x2)
                if (
                    _edge_inside(e0, x1 - x0, y1 - y0)
                    and _edge_inside(e1, x2 - x1, y2 - y1)
                    and _edge_inside(e2, x0 - x2, y0 - y2)
                ):
                    z = _plane_depth(a, b, c, float(i) + 0.5, float(j) + 0.5, intr)
                    if z >= near and z <= far:
                        _cover(keys, j, i, margin, z, tri, a, b, c, intr, log_near, inv_log_range)
    else:
        # Far outside the guard band integer products could overflow: test in float64.
        ax = wp.float64(s0[0])
        ay = wp.float64(s0[1])
        bx = wp.float64(s1[0])
        by = wp.float64(s1[1])
        cx = wp.float64(s2[0])
        cy = wp.float64(s2[1])
        farea = (bx - ax) * (cy - ay) - (by - ay) * (cx - ax)
        if farea == wp.float64(0.0):
            return
        fsign = wp.float64(1.0)
        if farea < wp.float64(0.0):
            fsign = wp.float64(-1.0)
        for jj in range(j0, j1 + 1):
            fy = wp.float64(jj) + wp.float64(0.5)
            for ii in range(i0, i1 + 1):
                fx = wp.float64(ii) + wp.float64(0.5)
                f0 = fsign * ((bx - ax) * (fy - ay) - (by - ay) * (fx - ax))
                f1 = fsign * ((cx - bx) * (fy - by) - (cy - by) * (fx - bx))
                f2 = fsign * ((ax - cx) * (fy - cy) - (ay - cy) * (fx - cx))
                if f0 >= wp.float64(0.0) and f1 >= wp.float64(0.0) and f2 >= wp.float64(0.0):
                    z = _plane_depth(a, b, c, float(ii) + 0.5, float(jj) + 0.5, intr)
                    if z >= near and z <= far:
                        _cover(keys, jj, ii, margin, z, tri, a, b, c, intr, log_near, inv_log_range)


@wp.func
def _clip_point(inside: wp.vec3, outside: wp.vec3, near: float) -> wp.vec3:
    # Always interpolate from the inside vertex: the two triangles sharing a clipped edge then
    # compute the same bits for the new vertex, and the fill rule stays exact on it.
    d_in = -inside[2]
    d_out = -outside[2]
    t = (d_in - near) / (d_in - d_out)
    p = inside + t * (outside - inside)
    return wp.vec3(p[0], p[1], -near)


@wp.func
def _raster_clipped(
    a: wp.vec3,
    b: wp.vec3,
    c: wp.vec3,
    tri: int,
    intr: wp.vec4,
    width: int,
    height: int,
    margin: int,
    near: float,
    far: float,
    log_near: float,
    inv_log_range: float,
    tile: int,
    tiles: int,
    keys: Any,
):
    """Clip triangle abc against the near plane (0, 1 or 2 parts) and cover each part."""
    ina = -a[2] >= near
    inb = -b[2] >= near
    inc = -c[2] >= near
    n_in = int(ina) + int(inb) + int(inc)
    if n_in == 3:
        _raster_screen(project(a, intr), project(b, intr), project(c, intr), a, b, c, tri, intr, width, height, margin, near, far,
                       log_near, inv_log_range, tile, tiles, keys)
    elif n_in > 0:
        # Rotate (keeping the winding) so that p is the vertex alone on its side of the plane.
        p = a
        q = b
        r = c
        if n_in == 1:
            if inb:
                p = b
                q = c
                r = a
            elif inc:
                p = c
                q = a
                r = b
            # p inside, q and r outside: one triangle.
            _raster_screen(
                project(p, intr), project(_clip_point(p, q, near), intr), project(_clip_point(p, r, near), intr), a, b,
                c, tri, intr, width, height, margin, near, far, log_near, inv_log_range, tile, tiles, keys,
            )
        else:
            if not inb:
                p = b
                q = c
                r = a
            elif not inc:
                p = c
                q = a
                r = b
            # p outside, q and r inside: a quad q r r' p', split in two.
            qp = _clip_point(q, p, near)
            rp = _clip_point(r, p, near)
            sq = project(q, intr)
            srp = project(rp, intr)
            _raster_screen(sq, project(r, intr), srp, a, b, c, tri, intr, width, height, margin, near, far, log_near,
                           inv_log_range, tile, tiles, keys)
            _raster_screen(sq, srp, project(qp, intr), a, b, c, tri, intr, width, height, margin, near, far, log_near,
                           inv_log_range, tile, tiles, keys)


@wp.kernel(grid_stride=False)
def _raster_kernel(
    verts: wp.array(dtype=wp.vec3),
    faces: wp.array(dtype=wp.vec3i),
    intr: wp.vec4,
    width: int,
    height: int,
    margin: int,
    near: float,
    far: float,
    log_near: float,
    inv_log_range: float,
    big_pixels: float,
    big_capacity: int,
    big_list: wp.array(dtype=wp.int32),
    big_count: wp.array(dtype=wp.int32),
    keys: Any,
):
    tri = wp.tid()
    f = faces[tri]
    a = verts[f[0]]
    b = verts[f[1]]
    c = verts[f[2]]
    if big_capacity > 0:
        # A triangle covering many pixels would serialise its thread: hand it to the tiled pass.
        big = wp.min(wp.min(-a[2], -b[2]), -c[2]) < near  # clipped ones are usually huge
        sa = wp.vec2()
        sb = wp.vec2()
        sc = wp.vec2()
        if not big:
            sa = project(a, intr)
            sb = project(b, intr)
            sc = project(c, intr)
            bw = (wp.min(wp.max(wp.max(sa[0], sb[0]), sc[0]), float(width + margin))
                  - wp.max(wp.min(wp.min(sa[0], sb[0]), sc[0]), -float(margin)))
            bh = (wp.min(wp.max(wp.max(sa[1], sb[1]), sc[1]), float(height + margin))
                  - wp.max(wp.min(wp.min(sa[1], sb[1]), sc[1]), -float(margin)))
            big = bw > 0.0 and bh > 0.0 and bw * bh > big_pixels
        if big:
            slot = wp.atomic_add(big_count, 0, 1)
            if slot < big_capacity:
                big_list[slot] = tri
                return
        else:
            # In front of the near plane (nothing to clip), and already projected: six divisions
            # fewer than projecting again in _raster_clipped, and the same bits.
            _raster_screen(sa, sb, sc, a, b, c, tri, intr, width, height, margin, near, far, log_near, inv_log_range,
                           0, 1, keys)
            return
    _raster_clipped(a, b, c, tri, intr, width, height, margin, near, far, log_near, inv_log_range, 0, 1, keys)


@wp.kernel(grid_stride=False)
def _raster_big_kernel(
    verts: wp.array(dtype=wp.vec3),
    faces: wp.array(dtype=wp.vec3i),
    big_list: wp.array(dtype=wp.int32),
    big_count: wp.array(dtype=wp.int32),
    big_capacity: int,
    tiles: int,
    intr: wp.vec4,
    width: int,
    height: int,
    margin: int,
    near: float,
    far: float,
    log_near: float,
    inv_log_range: float,
    threads: int,
    keys: Any,
):
    # A fixed number of threads strides over the (triangle, tile) items of this frame, so a frame
    # with no big triangle costs a few thousand idle threads, not capacity x tiles^2 of them.
    per_triangle = tiles * tiles
    items = wp.min(big_count[0], big_capacity) * per_triangle
    item = wp.tid()
    while item < items:
        k = item / per_triangle
        tri = big_list[k]
        f = faces[tri]
        _raster_clipped(verts[f[0]], verts[f[1]], verts[f[2]], tri, intr, width, height, margin, near, far, log_near,
                        inv_log_range, item - k * per_triangle, tiles, keys)
        item += threads


# The ordinary pass (nearest fragment) and the depth-peeling passes are the same two kernels: only
# what a covered pixel does differs (the two ``_cover`` overloads).
_RASTER_NEAREST = wp.overload(_raster_kernel, {"keys": wp.array2d(dtype=wp.uint64)})
_RASTER_BIG_NEAREST = wp.overload(_raster_big_kernel, {"keys": wp.array2d(dtype=wp.uint64)})
_RASTER_PEEL = wp.overload(_raster_kernel, {"keys": _Peel})
_RASTER_BIG_PEEL = wp.overload(_raster_big_kernel, {"keys": _Peel})


@wp.kernel(grid_stride=False)
def _resolve_kernel(
    keys: wp.array2d(dtype=wp.uint64),
    verts: wp.array(dtype=wp.vec3),
    faces: wp.array(dtype=wp.vec3i),
    vertex_normals: wp.array(dtype=wp.vec3),
    smooth: int,
    intr: wp.vec4,
    margin: int,
    depth: wp.array2d(dtype=float),
    normal: wp.array2d(dtype=wp.vec3),
    mask: wp.array2d(dtype=wp.bool),
    triangle_id: wp.array2d(dtype=wp.int32),
):
    j, i = wp.tid()
    key = keys[j, i]
    if key == wp.uint64(0xFFFFFFFFFFFFFFFF):
        depth[j, i] = 0.0
        normal[j, i] = wp.vec3(0.0)
        mask[j, i] = False
        triangle_id[j, i] = -1
        return
    tri = int(key & wp.uint64(0xFFFFFFFF))
    f = faces[tri]
    a = verts[f[0]]
    b = verts[f[1]]
    c = verts[f[2]]
    # Pixel (j, i) of a buffer with a guard band is pixel (j - margin, i - margin) of the viewport.
    px = float(i - margin) + 0.5
    py = float(j - margin) + 0.5
    z = _plane_depth(a, b, c, px, py, intr)
    ray = view_ray(px, py, intr)
    n = wp.normalize(wp.cross(b - a, c - a))
    facing = float(1.0)
    if wp.dot(n, ray) > 0.0:  # both faces are rendered; normals always face the camera
        facing = -1.0
    n = n * facing
    if smooth != 0:
        # Barycentric interpolation of the vertex normals at the hit point.
        p = ray * z
        area = wp.cross(b - a, c - a)
        inv = 1.0 / wp.dot(area, area)
        wb = wp.dot(wp.cross(p - a, c - a), area) * inv
        wc = wp.dot(wp.cross(b - a, p - a), area) * inv
        ns = (1.0 - wb - wc) * vertex_normals[f[0]] + wb * vertex_normals[f[1]] + wc * vertex_normals[f[2]]
        ns = ns * facing
        if wp.length(ns) > 1.0e-6 and wp.dot(ns, ray) < 0.0:
            n = wp.normalize(ns)
    depth[j, i] = z
    normal[j, i] = n
    mask[j, i] = True
    triangle_id[j, i] = tri


def vertex_normals(scene) -> np.ndarray:
    """Area-weighted unit vertex normals (N, 3) float32, for smooth shading."""
    v = scene.vertices.astype(np.float64)
    f = scene.faces
    fn = np.cross(v[f[:, 1]] - v[f[:, 0]], v[f[:, 2]] - v[f[:, 0]])
    vn = np.zeros_like(v)
    for k in range(3):
        np.add.at(vn, f[:, k], fn)
    length = np.linalg.norm(vn, axis=1, keepdims=True)
    return (vn / np.where(length > 0, length, 1.0)).astype(np.float32)


@wp.kernel
def _crop2(src: wp.array2d(dtype=Any), margin: int, dst: wp.array2d(dtype=Any)):
    j, i = wp.tid()
    dst[j, i] = src[j + margin, i + margin]


@wp.kernel
def _crop3(src: wp.array3d(dtype=Any), margin: int, dst: wp.array3d(dtype=Any)):
    k, j, i = wp.tid()
    dst[k, j, i] = src[k, j + margin, i + margin]


_CROP = {}
for _dtype in (float, wp.vec3, wp.bool, wp.int32):
    _CROP[2, _dtype] = wp.overload(_crop2, [wp.array2d(dtype=_dtype), int, wp.array2d(dtype=_dtype)])
    _CROP[3, _dtype] = wp.overload(_crop3, [wp.array3d(dtype=_dtype), int, wp.array3d(dtype=_dtype)])


def _crop(src: wp.array, margin: int, dst: wp.array) -> None:
    """``dst`` = the centre of ``src`` with ``margin`` pixels cut from every side of its last two axes."""
    dtype = float if src.dtype == wp.float32 else src.dtype
    wp.launch(_CROP[src.ndim, dtype], dim=dst.shape, device=dst.device, inputs=[src, int(margin), dst])


def guard_band_pixels(guard_band, width: int, height: int) -> int:
    """The margin in pixels of a ``guard_band`` request: an integer is a pixel count in
    [0, MAX_GUARD_PIXELS], a float a fraction in [0, MAX_GUARD_FRACTION] of the image's larger side
    (rounded up)."""
    if isinstance(guard_band, bool) or not isinstance(guard_band, (int, np.integer, float, np.floating)):
        raise ValueError(f"guard_band must be a pixel count (an integer in [0, {MAX_GUARD_PIXELS}]) or a fraction of "
                         f"the image (a float in [0, {MAX_GUARD_FRACTION}]), got {guard_band!r}")
    if isinstance(guard_band, (int, np.integer)):
        if not 0 <= guard_band <= MAX_GUARD_PIXELS:
            raise ValueError(f"guard_band as a pixel count must be in [0, {MAX_GUARD_PIXELS}], got {guard_band!r}")
        return int(guard_band)
    if not (np.isfinite(guard_band) and 0.0 <= guard_band <= MAX_GUARD_FRACTION):
        raise ValueError(f"guard_band as a fraction of the image must be in [0, {MAX_GUARD_FRACTION}], got {guard_band!r}")
    return int(np.ceil(float(guard_band) * max(width, height) - 1e-9))


class Rasterizer:
    """A scene uploaded to one device with preallocated buffers for one camera.

    ``run()`` launches the three passes (to view space, raster, resolve) with no allocation, so it
    can be timed, repeated for benchmarks, or captured in a CUDA graph.

    ``big_triangles`` (default: on CUDA) bins triangles larger than BIG_TRIANGLE_PIXELS of screen
    box to a pass where ``big_tiles`` x ``big_tiles`` threads (in [1, 256]) share each one, up to
    ``big_capacity`` (in [1, 65536]) per frame; benchmarks/raster_large_triangles.py measures the
    trade (more tiles: less work per thread on a frame-filling triangle, more idle threads).

    ``guard_band`` (see :func:`guard_band_pixels`) also rasterises a margin of that many pixels
    around the viewport: the result's ``guard`` is the G-buffer of the grown image and the
    ordinary arrays are its centre, bit for bit the G-buffer rasterised without a margin.

    ``layers`` (an integer in [1, MAX_LAYERS], or None for none) adds :class:`DepthLayers`: by
    depth peeling, the first ``layers`` surfaces where the view ray enters a solid and, behind
    each, the back face where it leaves it. ``min_separation`` (world units, >= 0) merges a
    surface lying closer than that behind the previous one into it. Each peeling pass is a full
    raster of the scene (the same kernels, the same race-free keys), so the layers cost about
    ``2 * layers - 1`` more rasters and are the same on CPU and CUDA.

    Its four kernels are compiled without Warp's grid-stride loop (``grid_stride=False``, a thread
    per launch index): the same G-buffer bit for bit, and faster (docs/performance.md).
    """

    def __init__(self, scene, camera: Camera, device=None, smooth_normals: bool = False, big_triangles=None,
                 big_tiles: int = BIG_TILES, big_capacity: int = BIG_CAPACITY, guard_band=0, layers=None,
                 min_separation: float = 0.0):
        for name, value, hi in (("big_tiles", big_tiles, 256), ("big_capacity", big_capacity, 65536)):
            if isinstance(value, bool) or not isinstance(value, (int, np.integer)) or not 1 <= value <= hi:
                raise ValueError(f"{name} must be an integer in [1, {hi}], got {value!r}")
        check_scene_and_camera(scene, camera)
        if layers is not None and (isinstance(layers, bool) or not isinstance(layers, (int, np.integer))
                                   or not 1 <= layers <= MAX_LAYERS):
            raise ValueError(f"layers must be None or an integer in [1, {MAX_LAYERS}], got {layers!r}")
        if isinstance(min_separation, bool) or not isinstance(min_separation, (int, float, np.floating, np.integer)) \
                or not (np.isfinite(min_separation) and min_separation >= 0.0):
            raise ValueError(f"min_separation must be a finite number >= 0 (world units), got {min_separation!r}")
        self.margin = guard_band_pixels(guard_band, camera.width, camera.height)
        self.layers = None if layers is None else int(layers)
        self.min_separation = float(min_separation)
        self.big_tiles = int(big_tiles)
        self.device = resolve_device(device)
        self.scene = scene
        self.camera = camera
        self.smooth_normals = bool(smooth_normals)
        d = self.device
        self.vertices = wp.array(scene.vertices, dtype=wp.vec3, device=d)
        self.faces = wp.array(scene.faces, dtype=wp.vec3i, device=d)
        self.view_vertices = wp.empty(len(scene.vertices), dtype=wp.vec3, device=d)
        if self.smooth_normals:
            vn = vertex_normals(scene) @ camera.world_to_view[:3, :3].T.astype(np.float32)
            self.vertex_normals = wp.array(vn.astype(np.float32), dtype=wp.vec3, device=d)
        else:
            self.vertex_normals = wp.zeros(1, dtype=wp.vec3, device=d)
        h, w, m = camera.height, camera.width, self.margin
        self.keys = wp.empty((h + 2 * m, w + 2 * m), dtype=wp.uint64, device=d)
        # Large triangles are binned to a tiled pass on CUDA only: CPU launches are serial anyway.
        if big_triangles is None:
            big_triangles = d.is_cuda
        self.big_capacity = min(int(big_capacity), scene.num_triangles) if big_triangles else 0
        self.big_list = wp.zeros(max(self.big_capacity, 1), dtype=wp.int32, device=d)
        self.big_count = wp.zeros(1, dtype=wp.int32, device=d)

        def gbuffer(height, width, intrinsics, cam):
            return GBuffer(
                depth=wp.empty((height, width), dtype=float, device=d),
                normal=wp.empty((height, width), dtype=wp.vec3, device=d),
                mask=wp.empty((height, width), dtype=wp.bool, device=d),
                triangle_id=wp.empty((height, width), dtype=wp.int32, device=d),
                intrinsics=intrinsics,
                camera=cam,
                scene_width=scene.width,
                depth_is_packed=True,  # resolve writes 0 on background (and where it finds no plane depth,
                # which every AO pass also reads as no surface), a finite plane depth elsewhere
                layers=None if self.layers is None else DepthLayers.empty(self.layers, height, width, d,
                                                                          self.min_separation),
            )

        self.gbuffer = gbuffer(h, w, camera.intrinsics, camera)
        # The buffers the passes write: the viewport's, or those of the image grown by the guard band,
        # whose centre is then cropped into the viewport's.
        self.target = self.gbuffer
        if m > 0:
            fx, fy, cx, cy = camera.intrinsics
            self.target = gbuffer(h + 2 * m, w + 2 * m, (fx, fy, cx + m, cy + m), None)
            self.gbuffer.guard = self.target
            self.gbuffer.margin = m
        if self.layers is not None:
            self._peel = _Peel()
            self._peel.keys = self.keys
            self._peel.separation = self.min_separation
            self._layer_mask = wp.empty(self.keys.shape, dtype=wp.bool, device=d)

    def transform(self):
        """Pass 1: vertices to view space."""
        cam = self.camera
        rotation = wp.mat33(*cam.world_to_view[:3, :3].astype(np.float32).reshape(-1))
        wp.launch(
            _to_view_kernel, dim=len(self.scene.vertices), device=self.device,
            inputs=[self.vertices, rotation, wp.vec3(*cam.eye), self.view_vertices],
        )

    def cover(self, peel=None):
        """Pass 2: clear the key buffer, then one atomic_min of (log-depth, id) per covered pixel
        (with ``peel``, a :class:`_Peel`, only of the fragments that pass peels)."""
        cam = self.camera
        log_near = float(np.log(cam.near))
        inv_log_range = float(1.0 / (np.log(cam.far) - np.log(cam.near)))
        self.keys.fill_(int(EMPTY_KEY))
        self.big_count.zero_()
        target = self.keys if peel is None else peel
        wp.launch(
            _RASTER_NEAREST if peel is None else _RASTER_PEEL, dim=self.scene.num_triangles, device=self.device,
            inputs=[self.view_vertices, self.faces, cam.intrinsics_wp, cam.width, cam.height, self.margin,
                    cam.near, cam.far, log_near, inv_log_range, float(BIG_TRIANGLE_PIXELS), self.big_capacity,
                    self.big_list, self.big_count, target],
        )
        if self.big_capacity > 0:
            threads = min(self.big_capacity * self.big_tiles * self.big_tiles, BIG_THREADS)
            wp.launch(
                _RASTER_BIG_NEAREST if peel is None else _RASTER_BIG_PEEL, dim=threads, device=self.device,
                inputs=[self.view_vertices, self.faces, self.big_list, self.big_count, self.big_capacity, self.big_tiles,
                        cam.intrinsics_wp, cam.width, cam.height, self.margin, cam.near, cam.far, log_near,
                        inv_log_range, threads, target],
            )

    def _resolve_into(self, depth, normal, mask, triangle_id):
        cam = self.camera
        wp.launch(
            _resolve_kernel, dim=self.keys.shape, device=self.device,
            inputs=[self.keys, self.view_vertices, self.faces, self.vertex_normals, int(self.smooth_normals),
                    cam.intrinsics_wp, self.margin, depth, normal, mask, triangle_id],
        )

    def resolve(self):
        """Pass 3: exact depth, normal, mask and id of each pixel's winning triangle."""
        g = self.target
        self._resolve_into(g.depth, g.normal, g.mask, g.triangle_id)

    def peel(self):
        """The depth layers (with ``layers``): layer 0 is the visible surface; then, alternately, the
        back face behind layer p and the front face behind that back face (layer p + 1)."""
        layers = self.target.layers
        wp.copy(layers.front_depth[0], self.target.depth)
        wp.copy(layers.front_normal[0], self.target.normal)
        wp.copy(layers.front_triangle[0], self.target.triangle_id)
        for p in range(self.layers):
            self._peel_pass(0, layers.front_depth[p], layers.back_depth[p], layers.back_normal[p],
                            layers.back_triangle[p])
            if p + 1 < self.layers:
                self._peel_pass(1, layers.back_depth[p], layers.front_depth[p + 1], layers.front_normal[p + 1],
                                layers.front_triangle[p + 1])

    def _peel_pass(self, front, behind, depth, normal, triangle_id):
        self._peel.behind = behind
        self._peel.front = front
        self.cover(self._peel)
        self._resolve_into(depth, normal, self._layer_mask, triangle_id)

    def crop(self):
        """The viewport's buffers from those grown by the guard band (nothing to do without one)."""
        if self.margin == 0:
            return
        src, dst, m = self.target, self.gbuffer, self.margin
        for name in ("depth", "normal", "mask", "triangle_id"):
            _crop(getattr(src, name), m, getattr(dst, name))
        if self.layers is not None:
            for name in DepthLayers.ARRAYS:
                _crop(getattr(src.layers, name), m, getattr(dst.layers, name))

    def run(self, timer=None) -> GBuffer:
        with timer.stage("raster") if timer is not None else nullcontext():
            self.transform()
            self.cover()
            self.resolve()
            if self.layers is not None:
                self.peel()
            self.crop()
        return self.gbuffer


def rasterize(scene, camera: Camera, device=None, smooth_normals: bool = False, timer=None, guard_band=0,
              layers=None, min_separation: float = 0.0) -> GBuffer:
    """Rasterise ``scene`` seen by ``camera`` into a :class:`GBuffer` on ``device``.

    Perspective-correct depth, top-left fill rule, near-plane clipping, both faces, geometric
    normals facing the camera (``smooth_normals=True`` interpolates area-weighted vertex normals).
    ``guard_band``, ``layers`` and ``min_separation``: see :class:`Rasterizer`.
    """
    return Rasterizer(scene, camera, device=device, smooth_normals=smooth_normals, guard_band=guard_band,
                      layers=layers, min_separation=min_separation).run(timer)


def _as_warp(name, value, dtype, ndim, device, shape=None):
    """Check an input buffer's shape and dtype and return it as a Warp array on ``device``."""
    if isinstance(value, wp.array):
        if value.dtype != dtype or value.ndim != ndim:
            raise ValueError(f"{name} must be a {ndim}-d Warp array of {dtype.__name__}, got {value.ndim}-d of {value.dtype.__name__}")
        if shape is not None and tuple(value.shape) != tuple(shape):
            raise ValueError(f"{name} must have shape {tuple(shape)}, got {tuple(value.shape)}")
        if min(value.shape) < 1:
            raise ValueError(f"{name} must have at least one pixel, got shape {tuple(value.shape)}")
        return value.to(device)
    arr = np.asarray(value)
    want = tuple(shape) if shape is not None else None
    if dtype is wp.vec3:
        if arr.ndim != 3 or arr.shape[-1] != 3 or (want and arr.shape[:2] != want):
            raise ValueError(f"{name} must have shape {(want or ('H', 'W')) + (3,)}, got {arr.shape}")
        if not np.issubdtype(arr.dtype, np.floating):
            raise ValueError(f"{name} must be floating point, got dtype {arr.dtype}")
        return wp.array(np.ascontiguousarray(arr, dtype=np.float32), dtype=wp.vec3, device=device)
    if arr.ndim != ndim or (want and arr.shape != want):
        raise ValueError(f"{name} must have shape {want or ('H', 'W')}, got {arr.shape}")
    if arr.shape[0] < 1 or arr.shape[1] < 1:
        raise ValueError(f"{name} must have at least one pixel, got shape {arr.shape}")
    if dtype is wp.bool:
        if arr.dtype != np.bool_:
            raise ValueError(f"{name} must be a bool array, got dtype {arr.dtype}")
        return wp.array(arr, dtype=wp.bool, device=device)
    if not np.issubdtype(arr.dtype, np.floating):
        raise ValueError(f"{name} must be floating point, got dtype {arr.dtype}")
    return wp.array(np.ascontiguousarray(arr, dtype=np.float32), dtype=float, device=device)


@wp.kernel
def _sanitise_kernel(
    depth_in: wp.array2d(dtype=float),
    normal_in: wp.array2d(dtype=wp.vec3),
    has_normal: int,
    mask_in: wp.array2d(dtype=wp.bool),
    mask_given: int,
    intr: wp.vec4,
    depth: wp.array2d(dtype=float),
    normal: wp.array2d(dtype=wp.vec3),
    mask: wp.array2d(dtype=wp.bool),
    triangle_id: wp.array2d(dtype=wp.int32),
    invalid: wp.array(dtype=wp.int32),
):
    j, i = wp.tid()
    z = depth_in[j, i]
    ray = view_ray(float(i) + 0.5, float(j) + 0.5, intr)
    n = -wp.normalize(ray)  # placeholder facing the camera when normals come from depth
    ok = wp.isfinite(z) and z >= FLT_MIN  # a subnormal depth carries almost no precision
    if has_normal != 0:
        m = normal_in[j, i]
        # Divide by the largest component first: |m|^2 overflows float32 beyond |m| ~ 1e19 and
        # underflows below 1e-19, which would turn a valid but unnormalised normal into 0 or NaN.
        scale = wp.max(wp.max(wp.abs(m[0]), wp.abs(m[1])), wp.abs(m[2]))
        ok = ok and wp.isfinite(m) and scale >= FLT_MIN
        if ok:
            n = wp.normalize(m / scale)
            if wp.dot(n, ray) > 0.0:
                n = -n
    covered = mask_in[j, i]
    if mask_given == 0 and z == 0.0:
        covered = False  # without a mask, depth 0 is background: nothing was lost there
    if covered and not ok:
        wp.atomic_add(invalid, 0, 1)
    if covered and ok:
        depth[j, i] = z
        normal[j, i] = n
        mask[j, i] = True
    else:
        depth[j, i] = 0.0
        normal[j, i] = wp.vec3(0.0)
        mask[j, i] = False
        triangle_id[j, i] = -1
