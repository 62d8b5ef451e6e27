"""Previous-frame reuse: reproject the accumulated AO of the last frame with the camera motion,
reject disocclusions by relative depth, and blend with an exponential moving average while the
noise turns from frame to frame.

Noise. Every pixel draws its direction rotation ``u`` and first-step fraction ``v`` from
``wp.rand_init(seed, j * W + i)`` as the single-frame "horizon" kernel does (so CPU and CUDA draw
the same). With ``noise="stratified"`` the draws stay the same every frame and frame ``k`` shifts
them: the rotation becomes ``frac(u + vdc(k)) * 2 pi / Nd``, with ``vdc`` the base-2 radical
inverse (0, 1/2, 1/4, 3/4, ...), and the fraction ``frac(v + k * (golden ratio - 1))``. Under a
still camera a pixel that keeps its history for ``2^m`` frames has then seen ``2^m * Nd`` evenly
spaced directions and first steps spread evenly over the step, as one frame with ``2^m`` times
the directions would; independent draws leave the directions clumped, with about 2.8 times the
error to the step-limited answer at 8 frames of 2 directions (tests/test_temporal.py). Under
motion the history comes from neighbouring pixels, whose draws differ, and the gain shrinks.
``noise="independent"`` draws frame ``k`` from seed ``params.seed + k`` with the single-frame
estimator (:func:`~hbao_warp.ao.hbao_raw`, any estimator). Frame 0 is the single-frame image of
``params`` either way.

Reprojection. A pixel's point is moved into the previous view; the history is read there with
bilinear weights, each of the four previous texels kept only if it is covered and its depth is
within ``depth_tolerance`` (relative) of the point's depth in the previous view. Where none is
kept (newly visible surfaces, the image border) the history restarts from the current frame. The
blend weight of the current frame is ``max(alpha, 1 / n)`` with ``n`` the pixel's accumulated
frame count, so the first frames are averaged evenly before the moving average takes over. The
history holds each frame's visibility before the clamp to [0, 1] (with one or two directions a
frame's occlusion can pass 1, and clamping every frame would bias the average brighter); the
image delivered is the clamped average.

What reuse cannot do. The frames average noise away, not the bias of too few steps: a horizon
missed between the steps of every frame stays missed (the mean of the frames' horizons is below
their maximum), so 8 frames of 4 x 4 end near one frame of 32 x 4, which against the ray-traced
reference is too bright by the same amount as one 4 x 4 frame, and does not reach one 16 x 16
frame. Reuse supplies directions, so the per-frame samples are better spent on steps: 8 frames
of 2 x 8, the same 16 samples per pixel and frame, reach the single-frame 16 x 16 error on the
built-in courtyard (tests/test_temporal.py) and come within 5% of it on the Dragon at 800x600
(benchmarks/temporal.py; docs/performance.md has the errors). The screen-space answer also
depends on the view (the height field is the one the camera sees), so under motion the history
mixes slightly different estimates of the last few views.
"""

from __future__ import annotations

import math

import numpy as np
import warp as wp

from .._device import resolve_device
from .._memory import check_gbuffer
from ..camera import Camera, project, unproject
from ..params import HBAOParams, params_or_default
from ..raster import GBuffer, Rasterizer
from .api import hbao_raw
from .device import covered_depth
from .estimators import HORIZON
from .gbuffer import resolve_ao_radius
from .kernels import ao_constants, gbuffer_view, launch_ao, make_kernel

wp.set_module_options({"enable_backward": False})

NOISES = ("stratified", "independent")
GOLDEN_FRACTION = (math.sqrt(5.0) - 1.0) / 2.0  # golden ratio - 1: the most evenly spreading additive step


def radical_inverse2(k: int) -> float:
    """Base-2 radical inverse (van der Corput) of ``k >= 0``: 0, 1/2, 1/4, 3/4, 1/8, ..."""
    inv, f = 0.0, 0.5
    while k > 0:
        if k & 1:
            inv += f
        k >>= 1
        f *= 0.5
    return inv


def frame_shifts(frame: int) -> tuple[float, float]:
    """(rotation shift, first-step shift) of frame ``frame`` under ``noise="stratified"``, both in
    [0, 1): the rotation in units of ``2 pi / Nd``, the first step in units of the step."""
    return radical_inverse2(frame), math.fmod(frame * GOLDEN_FRACTION, 1.0)




@wp.kernel
def reproject_blend_kernel(
    depth: wp.array2d(dtype=float),
    mask: wp.array2d(dtype=wp.bool),
    intr: wp.vec4,
    to_previous: wp.mat44,
    previous_ao: wp.array2d(dtype=float),
    previous_depth: wp.array2d(dtype=float),
    previous_count: wp.array2d(dtype=float),
    previous_intr: wp.vec4,
    current_ao: wp.array2d(dtype=float),
    alpha: float,
    depth_tolerance: float,
    out_ao: wp.array2d(dtype=float),
    out_count: wp.array2d(dtype=float),
    out_depth: wp.array2d(dtype=float),
    out_visible: wp.array2d(dtype=float),
):
    """Blend ``current_ao`` with the history reprojected from the previous frame.

    ``previous_depth`` is the previous frame's covered depth (0 where it had no surface), and
    ``out_depth`` receives this frame's, so the history does not depend on G-buffer arrays that
    a renderer overwrites every frame. ``to_previous`` takes this frame's view space to the
    previous one's.
    """
    j, i = wp.tid()
    z = covered_depth(depth, mask, i, j)
    out_depth[j, i] = z
    current = current_ao[j, i]
    if z == 0.0:
        out_ao[j, i] = current
        out_count[j, i] = 0.0
        out_visible[j, i] = wp.clamp(current, 0.0, 1.0)
        return
    p = unproject(float(i) + 0.5, float(j) + 0.5, z, intr)
    q = wp.transform_point(to_previous, p)
    zq = -q[2]
    history = float(0.0)
    count = float(0.0)
    weight_sum = float(0.0)
    if zq > 0.0:
        uv = project(q, previous_intr)
        hx = uv[0] - 0.5
        hy = uv[1] - 0.5
        if wp.abs(hx) < 1.0e7 and wp.abs(hy) < 1.0e7:  # far off the image (or not finite): no history
            x0 = int(wp.floor(hx))
            y0 = int(wp.floor(hy))
            fx = hx - float(x0)
            fy = hy - float(y0)
            height = previous_depth.shape[0]
            width = previous_depth.shape[1]
            for b in range(2):
                for a in range(2):
                    xa = x0 + a
                    yb = y0 + b
                    if xa >= 0 and yb >= 0 and xa < width and yb < height:
                        zp = previous_depth[yb, xa]
                        if zp > 0.0 and wp.abs(zp - zq) <= depth_tolerance * zq:
                            wx = fx
                            if a == 0:
                                wx = 1.0 - fx
                            wy = fy
                            if b == 0:
                                wy = 1.0 - fy
                            w = wx * wy
                            history += w * previous_ao[yb, xa]
                            count += w * previous_count[yb, xa]
                            weight_sum += w
    value = current  # disoccluded: start again
    n = float(1.0)
    if weight_sum > 1.0e-3:
        history = history / weight_sum
        n = count / weight_sum + 1.0
        blend = wp.max(alpha, 1.0 / n)
        value = (1.0 - blend) * history + blend * current  # exactly current at blend 1
    out_ao[j, i] = value
    out_count[j, i] = n
    out_visible[j, i] = wp.clamp(value, 0.0, 1.0)


def _check_number(name, value, lo, hi, lo_open=True):
    ok = isinstance(value, (int, float, np.floating)) and not isinstance(value, bool) and math.isfinite(value)
    if ok:
        ok = (value > lo if lo_open else value >= lo) and value <= hi
    if not ok:
        raise ValueError(f"{name} must be a finite number in {'(' if lo_open else '['}{lo}, {hi}], got {value!r}")


def stratified_supported(params: HBAOParams) -> str | None:
    """None if ``noise="stratified"`` can run ``params``, else the reason it cannot."""
    if params.estimator != "hbao":
        return f"estimator {params.estimator!r} (it needs 'hbao')"
    if params.formulation != "horizon":
        return f"formulation {params.formulation!r} (it needs 'horizon')"
    if params.ao_resolution != "full":
        return f"ao_resolution {params.ao_resolution!r} (it needs 'full')"
    if params.deinterleaved:
        return "deinterleaved=True"
    if params.fast_math:
        return "fast_math=True"
    if params.normals != "gbuffer":
        return f"normals {params.normals!r} (it needs 'gbuffer')"
    return None


class TemporalAO:
    """Previous-frame reuse at one resolution, every buffer allocated once.

    ``step(gbuffer, camera)`` estimates this frame's AO ("horizon" with the frame's noise, see the
    module docstring), reprojects the history and blends; it only launches kernels (with the
    radius given, or after the first step, which resolves it), so it can be timed or captured in a
    CUDA graph. ``blend(gbuffer, camera, current)`` does the reuse alone for an AO image made
    elsewhere (any estimator). Both return :attr:`ao`, the accumulated visibility (background 1),
    which stays valid until the next call; :attr:`current` is the frame's own estimate and
    :attr:`count` the frames accumulated per pixel (0 on background, 1 where the history restarted).

    ``alpha`` in (0, 1] is the moving average's weight of the current frame (1 turns reuse off);
    ``depth_tolerance`` in (0, 1] is the relative depth difference beyond which a previous texel
    belongs to another surface; ``noise`` is "stratified" or "independent" (module docstring).
    "stratified" runs the generic "horizon" kernel with the frame's shifts: it needs
    ``estimator="hbao"``, ``formulation="horizon"``, full resolution, interleaved, exact math and
    G-buffer normals. "independent" takes any ``params``; with a performance variant
    (:func:`~hbao_warp.ao.plan.uses_ao_plan`) each frame builds its plan, so it allocates.
    ``clamp_frames`` clamps every frame's visibility before the average ("stratified" only;
    "independent" frames come clamped). ``radius`` (world units) overrides the one ``params``
    and the first G-buffer give.
    """

    def __init__(self, width: int, height: int, params: HBAOParams | None = None, radius: float | None = None,
                 alpha: float = 0.1, depth_tolerance: float = 0.05, noise: str = "stratified",
                 clamp_frames: bool = False, device=None):
        for name, value in (("width", width), ("height", height)):
            if isinstance(value, bool) or not isinstance(value, (int, np.integer)) or value < 1:
                raise ValueError(f"{name} must be an integer >= 1, got {value!r}")
        self.params = params = params_or_default(params)
        _check_number("alpha", alpha, 0.0, 1.0)
        _check_number("depth_tolerance", depth_tolerance, 0.0, 1.0)
        if noise not in NOISES:
            raise ValueError(f"noise must be one of {', '.join(map(repr, NOISES))}; got {noise!r}")
        if noise == "stratified":
            reason = stratified_supported(params)
            if reason is not None:
                raise ValueError(f"noise='stratified' cannot run {reason}; use noise='independent'")
        if not isinstance(clamp_frames, bool):
            raise ValueError(f"clamp_frames must be True or False, got {clamp_frames!r}")
        if radius is not None:
            _check_number("radius", radius, 0.0, 3.4028234663852886e38)
        self.radius = None if radius is None else float(radius)
        self.alpha = float(alpha)
        self.depth_tolerance = float(depth_tolerance)
        self.noise = noise
        self.clamp_frames = clamp_frames
        self.device = resolve_device(device)
        self.shape = (int(height), int(width))
        d = self.device
        self.current = wp.empty(self.shape, dtype=float, device=d)
        # Two sets of history buffers: a step reads one and writes the other.
        self._ao = [wp.empty(self.shape, dtype=float, device=d) for _ in range(2)]
        self._count = [wp.zeros(self.shape, dtype=float, device=d) for _ in range(2)]
        self._depth = [wp.zeros(self.shape, dtype=float, device=d) for _ in range(2)]
        self.visible = wp.empty(self.shape, dtype=float, device=d)
        self.reset()

    def reset(self):
        """Forget the history: the next frame starts again (frame 0)."""
        self.frame = 0
        self._previous = None  # (camera world_to_view, intrinsics) of the last frame
        self._write = 0

    @property
    def ao(self) -> wp.array:
        """The accumulated visibility of the last frame, clamped to [0, 1]."""
        return self.visible

    @property
    def history(self) -> wp.array:
        """The accumulated visibility of the last frame as the moving average holds it (unclamped
        unless ``clamp_frames``)."""
        return self._ao[1 - self._write]

    @property
    def count(self) -> wp.array:
        """Frames accumulated per pixel in the last frame."""
        return self._count[1 - self._write]

    def _check_frame(self, gbuffer, camera):
        shape = check_gbuffer(gbuffer)
        if shape != self.shape:
            raise ValueError(f"gbuffer is {shape[1]}x{shape[0]}, this TemporalAO is {self.shape[1]}x{self.shape[0]}")
        if not isinstance(camera, Camera):
            raise ValueError(f"camera must be a hbao_warp.Camera, got {type(camera).__name__}")
        if (camera.width, camera.height) != (shape[1], shape[0]) or not np.allclose(
                camera.intrinsics, gbuffer.intrinsics, rtol=1e-5):
            raise ValueError("camera must match the gbuffer's resolution and intrinsics")

    def frame_params(self, frame: int | None = None) -> HBAOParams:
        """The single-frame parameters whose image frame ``frame`` (default: the next) computes with
        ``noise="independent"``: ``params`` with seed ``(seed + frame) mod 2^31``."""
        frame = self.frame if frame is None else frame
        return self.params.replace(seed=(self.params.seed + frame) % 2**31)

    def estimate(self, gbuffer: GBuffer) -> wp.array:
        """This frame's own AO into :attr:`current` (launch only once the radius is known)."""
        p = self.params
        if self.radius is None:
            self.radius = resolve_ao_radius(gbuffer, p)
        if self.noise == "independent":
            return hbao_raw(gbuffer, self.frame_params(), radius=self.radius, device=self.device, out=self.current)
        rotation_shift, first_shift = frame_shifts(self.frame)
        # The horizon kernel with the pixel's two draws shifted by the frame's fractions: with both
        # shifts 0 the image is the single-frame one bit for bit.
        constants = ao_constants(p, self.shape, gbuffer.intrinsics, self.radius, clamp_output=self.clamp_frames,
                                 rotation_shift=rotation_shift, first_shift=first_shift)
        view = gbuffer_view(gbuffer.depth, gbuffer.normal, gbuffer.mask)
        launch_ao(make_kernel(HORIZON, shape=self.shape), view, constants, self.current, self.device)
        return self.current

    def blend(self, gbuffer: GBuffer, camera: Camera, current: wp.array) -> wp.array:
        """Reproject the history into this frame and blend ``current`` ((H, W) float32) into it."""
        self._check_frame(gbuffer, camera)
        if not isinstance(current, wp.array) or tuple(current.shape) != self.shape or current.dtype != wp.float32:
            raise ValueError(f"current must be a float32 Warp array of shape {self.shape}")
        w, r = self._write, 1 - self._write
        world_to_view = camera.world_to_view
        if self._previous is None:
            to_previous = np.eye(4)
            previous_intr = gbuffer.intrinsics
            self._count[r].zero_()  # no history: every pixel restarts
            self._depth[r].zero_()
        else:
            previous_world_to_view, previous_intr = self._previous
            to_previous = previous_world_to_view @ np.linalg.inv(world_to_view)
        wp.launch(reproject_blend_kernel, dim=self.shape, device=self.device,
                  inputs=[gbuffer.depth, gbuffer.mask, gbuffer.intrinsics_wp,
                          wp.mat44(*to_previous.astype(np.float32).reshape(-1)), self._ao[r], self._depth[r],
                          self._count[r], wp.vec4(*previous_intr), current, self.alpha, self.depth_tolerance],
                  outputs=[self._ao[w], self._count[w], self._depth[w], self.visible])
        self._previous = (world_to_view, tuple(gbuffer.intrinsics))
        self._write = r
        self.frame += 1
        return self.visible

    def step(self, gbuffer: GBuffer, camera: Camera) -> wp.array:
        """Estimate this frame's AO and blend it with the reprojected history; returns :attr:`ao`."""
        self._check_frame(gbuffer, camera)
        return self.blend(gbuffer, camera, self.estimate(gbuffer))


def hbao_sequence(scene, cameras, params: HBAOParams | None = None, alpha: float = 0.1, depth_tolerance: float = 0.05,
                  device=None, noise: str | None = None, clamp_frames: bool = False) -> list[np.ndarray]:
    """Raw AO of every camera of ``cameras`` (all of one resolution) with previous-frame reuse;
    :func:`~hbao_warp.scene.camera_orbit` makes such a sequence, a camera moving to a given view.

    The radius is the one ``params`` gives for ``scene``. ``alpha`` in (0, 1] is the moving
    average's weight of the current frame (1 turns reuse off); ``depth_tolerance`` in (0, 1] is
    the relative depth difference beyond which a previous texel belongs to another surface.
    ``noise``: "stratified" (frame-shifted draws, "horizon" only), "independent" (seed
    ``params.seed + k`` for frame ``k``, any estimator) or None for "stratified" where ``params``
    allows it and "independent" elsewhere; ``clamp_frames``: see :class:`TemporalAO`. Returns one
    (H, W) float32 array per frame, the accumulated visibility in [0, 1] (background 1).
    """
    params = params_or_default(params)
    cameras = list(cameras)
    if not cameras or not all(isinstance(c, Camera) for c in cameras):
        raise ValueError("cameras must be a non-empty sequence of hbao_warp.Camera")
    if len({(c.width, c.height) for c in cameras}) != 1:
        raise ValueError("cameras must all have the same width and height")
    if noise is None:
        noise = "stratified" if stratified_supported(params) is None else "independent"
    dev = resolve_device(device)
    temporal = TemporalAO(cameras[0].width, cameras[0].height, params, radius=params.resolve_radius(scene.width),
                          alpha=alpha, depth_tolerance=depth_tolerance, noise=noise, clamp_frames=clamp_frames,
                          device=dev)
    results = []
    for camera in cameras:
        g = Rasterizer(scene, camera, device=dev).run()
        results.append(temporal.step(g, camera).numpy().copy())  # on the CPU numpy() is a view of the buffer
    return results
