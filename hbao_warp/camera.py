"""Pinhole camera: look-at pose, vertical field of view, resolution and depth range.

Conventions, fixed once for the whole toolkit:

* View space is right-handed with the camera at the origin looking down -z, x right, y up.
* Linear depth ``z > 0`` is the distance along the view axis, so a view-space point is
  ``(x, y, -z)``.
* Pixel ``(i, j)`` is column ``i``, row ``j`` (row 0 at the top); its centre is ``(i + 0.5, j + 0.5)``.
* Intrinsics are ``(fx, fy, cx, cy)`` in pixels, square pixels (``fx == fy``).

:func:`unproject` and :func:`project` are the only places where this mapping is written; every
kernel calls them.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field, replace

import numpy as np
import warp as wp


@wp.func
def unproject(px: float, py: float, depth: float, intr: wp.vec4) -> wp.vec3:
    """View-space point at continuous pixel coordinate ``(px, py)`` and linear depth ``depth``."""
    u = (px - intr[2]) / intr[0]
    v = (intr[3] - py) / intr[1]
    return wp.vec3(u * depth, v * depth, -depth)


@wp.func
def view_ray(px: float, py: float, intr: wp.vec4) -> wp.vec3:
    """Direction of the ray through ``(px, py)`` scaled so that ``depth * view_ray`` is the point."""
    return unproject(px, py, 1.0, intr)


@wp.func
def project(p: wp.vec3, intr: wp.vec4) -> wp.vec2:
    """Continuous pixel coordinate of view-space point ``p`` (which must have ``p.z < 0``)."""
    z = -p[2]
    return wp.vec2(intr[2] + intr[0] * p[0] / z, intr[3] - intr[1] * p[1] / z)


def _check_image(width, height, fov_y) -> None:
    for name, value in (("width", width), ("height", height)):
        if isinstance(value, bool) or not isinstance(value, (int, np.integer)) or value < 1:
            raise ValueError(f"{name} must be an integer >= 1, got {value!r}")
    if not (isinstance(fov_y, (int, float)) and 0.0 < fov_y < 180.0):
        raise ValueError(f"fov_y must be in (0, 180) degrees, got {fov_y!r}")


def _vec3(name: str, value) -> np.ndarray:
    arr = np.asarray(value, dtype=np.float64).reshape(-1)
    if arr.shape != (3,) or not np.all(np.isfinite(arr)):
        raise ValueError(f"{name} must be 3 finite numbers, got {value!r}")
    return arr


@dataclass(frozen=True)
class Camera:
    """A pinhole camera.

    Parameters
    ----------
    eye, target, up:
        Look-at pose in world units. ``up`` only has to be non-parallel to the view direction.
    fov_y:
        Vertical field of view in degrees, in (0, 180).
    width, height:
        Resolution in pixels, each at least 1.
    near, far:
        Depth range, ``0 < near < far``. Geometry in front of ``near`` is clipped; pixels beyond
        ``far`` are background.
    """

    eye: tuple = (0.0, 0.0, 3.0)
    target: tuple = (0.0, 0.0, 0.0)
    up: tuple = (0.0, 1.0, 0.0)
    fov_y: float = 45.0
    width: int = 640
    height: int = 480
    near: float = 0.01
    far: float = 100.0
    _basis: np.ndarray = field(init=False, repr=False, compare=False)

    def __post_init__(self):
        eye, target, up = _vec3("eye", self.eye), _vec3("target", self.target), _vec3("up", self.up)
        _check_image(self.width, self.height, self.fov_y)
        for name, value in (("near", self.near), ("far", self.far)):
            if isinstance(value, bool) or not isinstance(value, (int, float, np.integer, np.floating)):
                raise ValueError(f"{name} must be a number (the depth range is 0 < near < far), got {value!r}")
        near, far = float(self.near), float(self.far)
        if not (math.isfinite(near) and math.isfinite(far) and 0.0 < near < far):
            raise ValueError(f"near and far must satisfy 0 < near < far (finite), got near={near}, far={far}")
        forward = target - eye
        if np.linalg.norm(forward) == 0.0:
            raise ValueError("eye and target must differ")
        forward /= np.linalg.norm(forward)
        right = np.cross(forward, up)
        if np.linalg.norm(right) < 1e-9 * max(np.linalg.norm(up), 1e-300):
            raise ValueError("up must not be parallel to the view direction (target - eye)")
        right /= np.linalg.norm(right)
        true_up = np.cross(right, forward)
        object.__setattr__(self, "eye", tuple(eye))
        object.__setattr__(self, "target", tuple(target))
        object.__setattr__(self, "up", tuple(up))
        object.__setattr__(self, "width", int(self.width))
        object.__setattr__(self, "height", int(self.height))
        object.__setattr__(self, "near", near)
        object.__setattr__(self, "far", far)
        object.__setattr__(self, "_basis", np.stack([right, true_up, -forward]))

    # -- intrinsics -------------------------------------------------------------------------
    @property
    def focal_px(self) -> float:
        """Focal length in pixels: ``0.5 * height / tan(fov_y / 2)``."""
        return 0.5 * self.height / math.tan(math.radians(self.fov_y) * 0.5)

    @property
    def intrinsics(self) -> tuple[float, float, float, float]:
        """``(fx, fy, cx, cy)`` in pixels."""
        f = self.focal_px
        return (f, f, 0.5 * self.width, 0.5 * self.height)

    @property
    def intrinsics_wp(self) -> wp.vec4:
        return wp.vec4(*self.intrinsics)

    # -- pose -------------------------------------------------------------------------------
    @property
    def world_to_view(self) -> np.ndarray:
        """4x4 float64 matrix taking world points to view space."""
        m = np.eye(4)
        m[:3, :3] = self._basis
        m[:3, 3] = -self._basis @ np.asarray(self.eye)
        return m

    @property
    def forward(self) -> np.ndarray:
        return -self._basis[2]

    def to_view(self, points: np.ndarray) -> np.ndarray:
        """World points (N, 3) to view space, float64."""
        return (np.asarray(points, dtype=np.float64) - np.asarray(self.eye)) @ self._basis.T

    def to_world(self, points: np.ndarray) -> np.ndarray:
        """View-space points (N, 3) to world, float64."""
        return np.asarray(points, dtype=np.float64) @ self._basis + np.asarray(self.eye)

    def with_resolution(self, width: int, height: int) -> "Camera":
        """The same pose and field of view at another resolution."""
        return replace(self, width=width, height=height)

    def pixel_rays(self) -> tuple[np.ndarray, np.ndarray]:
        """World-space origins (3,) and unit directions (H, W, 3) through every pixel centre."""
        fx, fy, cx, cy = self.intrinsics
        i = np.arange(self.width) + 0.5
        j = np.arange(self.height) + 0.5
        u = (i[None, :] - cx) / fx
        v = (cy - j[:, None]) / fy
        d_view = np.stack(np.broadcast_arrays(u, v, -np.ones_like(u)), axis=-1)
        d_world = d_view @ self._basis
        d_world /= np.linalg.norm(d_world, axis=-1, keepdims=True)
        return np.asarray(self.eye), d_world

    @classmethod
    def frame(
        cls,
        scene,
        width: int = 640,
        height: int = 480,
        direction=(0.55, 0.45, 1.0),
        fov_y: float = 40.0,
        margin: float = 1.05,
        up=(0.0, 1.0, 0.0),
    ) -> "Camera":
        """A camera looking at ``scene``'s bounds from ``direction``, framing its bounding sphere.

        ``near`` and ``far`` bracket the bounding sphere, so depth precision is spent on the scene.
        """
        # Checked by what is read, not by type: scene.py builds on this module, so importing its
        # Scene here would make the two import each other.
        bounds = getattr(scene, "bounds", None)
        if not (isinstance(bounds, tuple) and len(bounds) == 2 and hasattr(scene, "faces")):
            raise ValueError(f"scene must be a hbao_warp.Scene (load_scene, builtin_scene or Scene(vertices, faces)), "
                             f"got {type(scene).__name__}")
        _check_image(width, height, fov_y)  # before they divide anything
        d = _vec3("direction", direction)
        if np.linalg.norm(d) == 0.0:
            raise ValueError("direction must be non-zero")
        d = d / np.linalg.norm(d)
        lo, hi = np.asarray(scene.bounds[0], dtype=np.float64), np.asarray(scene.bounds[1], dtype=np.float64)
        centre = 0.5 * (lo + hi)
        radius = max(0.5 * float(np.linalg.norm(hi - lo)), 1e-30)
        half_fov_y = math.radians(fov_y) * 0.5
        half_fov_x = math.atan(math.tan(half_fov_y) * width / height)
        distance = margin * radius / math.sin(min(half_fov_x, half_fov_y))
        eye = centre + d * distance
        upv = _vec3("up", up)
        if np.linalg.norm(np.cross(d, upv)) < 1e-6:
            upv = np.array([0.0, 0.0, 1.0]) if abs(d[2]) < 0.9 else np.array([1.0, 0.0, 0.0])
        near = max(distance - 1.02 * radius, distance * 1e-3)
        far = distance + 1.02 * radius
        return cls(tuple(eye), tuple(centre), tuple(upv), fov_y, width, height, near, far)
