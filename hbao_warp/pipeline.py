"""One call for notebooks: rasterise, estimate AO, blur, composite, and time every stage."""

from __future__ import annotations

from contextlib import nullcontext

import io as _stdio
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import warp as wp

from . import io, metrics
from ._device import StageTimer, resolve_device, time_gpu
from .ao.api import AOResult, hbao_raw, hbao_raw_stats
from .ao.gbuffer import resolve_ao_radius
from .blur import bilateral_blur
from .camera import Camera
from .composite import blur_composite, composite, to_numpy_rgb
from .ao.plan import AOPlan, uses_ao_plan
from ._memory import check_gbuffer
from .params import HBAOParams, params_or_default
from .raster import GBuffer, Rasterizer, rasterize


@dataclass
class RenderResult:
    """Everything one frame produced, on the host, plus the time of each stage.

    ``ao_raw`` and ``ao`` (blurred) are (H, W) float32 ambient visibility in [0, 1] (1 is
    unoccluded); ``composite`` is (H, W, 3) RGB. ``times_ms`` maps stage name to milliseconds and
    ``clock`` says whether they are GPU time from CUDA events or CPU wall clock. Timings of a
    single first call include Warp's kernel compilation; benchmarks time repeated runs instead.
    """

    gbuffer: GBuffer
    ao_raw: np.ndarray
    ao: np.ndarray
    composite: np.ndarray
    params: HBAOParams
    radius: float
    camera: Camera | None
    times_ms: dict = field(default_factory=dict)
    clock: str = "cpu-wall"
    device: str = "cpu"
    scene_name: str = "hbao"  # render() sets the scene's name: save() names the files after it, as the CLI does
    fallback: object = None  # the hybrid's FallbackStats (params.fallback_rays), None without it

    @property
    def mask(self) -> np.ndarray:
        return self.gbuffer.mask.numpy().astype(bool)

    def timing_table(self) -> str:
        rows = [f"{'stage':<10} {'ms':>10}"]
        rows += [f"{name:<10} {ms:>10.3f}" for name, ms in self.times_ms.items()]
        rows.append(f"{'total':<10} {sum(self.times_ms.values()):>10.3f}")
        rows.append(f"({self.clock} on {self.device})")
        return "\n".join(rows)

    def preview(self) -> np.ndarray:
        """Raw AO, blurred AO and the composite side by side, (H, 3W, 3) RGB."""
        mask = self.mask
        return np.concatenate(
            [io.ao_preview(self.ao_raw, mask), io.ao_preview(self.ao, mask), self.composite], axis=1
        )

    def _repr_png_(self) -> bytes:
        buf = _stdio.BytesIO()
        import matplotlib.image

        matplotlib.image.imsave(buf, np.clip(self.preview(), 0, 1), format="png")
        return buf.getvalue()

    def compare(self, reference) -> dict:
        """Error of the raw (``"ao_raw"``) and the blurred (``"ao"``) AO against ``reference``, a
        :class:`~hbao_warp.reference.ReferenceResult` of the same view: one
        :func:`~hbao_warp.metrics.compare` dict each, over the covered pixels, with the reference's
        noise taken out of ``rmse_corrected``."""
        mask = self._check_reference(reference)
        return {name: metrics.compare(image, reference.visibility, mask, ref_stderr=reference.stderr)
                for name, image in (("ao_raw", self.ao_raw), ("ao", self.ao))}

    def _check_reference(self, reference) -> np.ndarray:
        mask = self.mask
        visibility = getattr(reference, "visibility", None)
        if not isinstance(visibility, np.ndarray):
            raise ValueError(f"reference must be a ReferenceResult, got {type(reference).__name__}")
        if visibility.shape != mask.shape or not np.array_equal(reference.mask, mask):
            raise ValueError(f"reference covers another view ({visibility.shape[1]}x{visibility.shape[0]} pixels, "
                             f"{int(np.count_nonzero(reference.mask))} covered) than this render "
                             f"({mask.shape[1]}x{mask.shape[0]}, {int(np.count_nonzero(mask))} covered); "
                             f"trace it from this render's gbuffer")
        return mask

    def save(self, folder, prefix: str | None = None, reference=None) -> list[Path]:
        """Write ``prefix_ao_raw.png``, ``prefix_ao.png``, ``prefix_composite.png`` and one
        ``prefix.exr`` holding depth, normal, mask, raw and blurred AO and the composite. ``prefix``
        defaults to the scene's name (``courtyard_ao.png``, ``courtyard.exr``: the names
        ``hbao-warp render`` writes).

        Given ``reference`` (a :class:`~hbao_warp.reference.ReferenceResult` of this render's
        G-buffer), also ``prefix_reference.png``, ``prefix_error.png`` (blurred AO minus the
        reference, red where HBAO is too bright, saturating at +-``io.ERROR_LIMIT``, with its colour
        bar: :func:`~hbao_warp.io.error_image`) and the EXR channels ``reference`` and
        ``reference_stderr``.
        """
        folder = Path(folder)
        prefix = self.scene_name if prefix is None else prefix
        mask = self.mask if reference is None else self._check_reference(reference)
        folder.mkdir(parents=True, exist_ok=True)
        g = self.gbuffer.numpy()
        paths = [folder / f"{prefix}_ao_raw.png", folder / f"{prefix}_ao.png", folder / f"{prefix}_composite.png"]
        io.write_png(paths[0], io.ao_preview(self.ao_raw, mask))
        io.write_png(paths[1], io.ao_preview(self.ao, mask))
        io.write_png(paths[2], self.composite)
        channels = {
            "depth": g["depth"],
            "normal": g["normal"],
            "mask": g["mask"],
            "ao_raw": self.ao_raw,
            "ao": self.ao,
            "composite": self.composite.astype(np.float32),
        }
        if reference is not None:
            paths += [folder / f"{prefix}_reference.png", folder / f"{prefix}_error.png"]
            io.write_png(paths[-2], io.ao_preview(reference.visibility, mask))
            # error_map refuses a view with nothing covered; its error image is all background.
            err = metrics.error_map(self.ao, reference.visibility, mask) if mask.any() else np.zeros(mask.shape)
            io.write_png(paths[-1], io.error_image(err, mask, io.ERROR_LIMIT, "blurred HBAO - reference"))
            channels["reference"] = reference.visibility.astype(np.float32)
            channels["reference_stderr"] = reference.stderr.astype(np.float32)
        exr = folder / f"{prefix}.exr"
        io.write_exr(exr, channels)
        paths.append(exr)
        return paths



def hbao(gbuffer: GBuffer, camera=None, params: HBAOParams | None = None, device=None, timer=None,
         scene=None) -> AOResult:
    """AO of a G-buffer: raw visibility, its cross-bilateral blur and the radius used.

    ``camera`` is optional (the intrinsics come from the G-buffer); if given it must match the
    G-buffer's resolution and intrinsics. ``blur_radius`` 0 makes ``blurred`` a copy of ``raw``.
    ``timer``, a :class:`~hbao_warp._device.StageTimer`, records the stages "ao" (normals from
    depth included) and "blur". ``scene``: what the hybrid estimator (``params.fallback_rays``) traces.
    """
    params = params_or_default(params)
    height, width = check_gbuffer(gbuffer)
    if camera is not None:
        if (getattr(camera, "width", None), getattr(camera, "height", None)) != (width, height) or not np.allclose(
            camera.intrinsics, gbuffer.intrinsics, rtol=1e-5
        ):
            raise ValueError("camera must match the gbuffer's resolution and intrinsics (or be None)")
    world_radius = resolve_ao_radius(gbuffer, params)
    with timer.stage("ao") if timer is not None else nullcontext():
        raw, fallback = hbao_raw_stats(gbuffer, params, radius=world_radius, device=device, scene=scene)
    with timer.stage("blur") if timer is not None else nullcontext():
        if params.blur_radius == 0:
            blurred = wp.clone(raw)
        else:
            blurred = bilateral_blur(raw, gbuffer, params.blur_radius, params.blur_sharpness, device=raw.device,
                                     fast_math=params.fast_math)
    return AOResult(raw=raw, blurred=blurred, radius=world_radius, fallback=fallback)


def render(
    scene,
    camera: Camera,
    params: HBAOParams | None = None,
    device=None,
    smooth_normals: bool = False,
    gbuffer: GBuffer | None = None,
) -> RenderResult:
    """Rasterise ``scene`` (unless ``gbuffer`` is given), run HBAO, blur and composite.

    ``params`` defaults to :class:`HBAOParams` (radius a quarter of the scene width).
    """
    params = params_or_default(params)
    dev = resolve_device(device)
    timer = StageTimer(dev)
    if gbuffer is None:
        gbuffer = rasterize(scene, camera, device=dev, smooth_normals=smooth_normals, timer=timer,
                            **params.raster_options())
    ao = hbao(gbuffer, camera, params, device=dev, timer=timer, scene=scene)
    with timer.stage("composite"):
        rgb = composite(ao.blurred, gbuffer, device=dev)
    times = timer.resolve()
    return RenderResult(
        gbuffer=gbuffer,
        ao_raw=ao.raw.numpy(),
        ao=ao.blurred.numpy(),
        composite=to_numpy_rgb(rgb),
        params=params,
        radius=ao.radius,
        camera=camera,
        times_ms=times,
        clock=timer.kind,
        device=str(dev),
        scene_name=getattr(scene, "name", "hbao"),
        fallback=ao.fallback,
    )


class Frame:
    """One scene, camera and parameter set on one device, with each stage callable on its own.

    The G-buffer and every intermediate image are allocated once, so a stage can be repeated for
    timing without allocating or redoing the stages before it, and on CUDA the whole frame can be
    captured in a CUDA graph (:meth:`capture`), which removes the per-launch overhead of Python.
    """

    def __init__(self, scene, camera: Camera, params: HBAOParams | None = None, device=None, smooth_normals=False):
        self.params = params_or_default(params)
        self.device = resolve_device(device)
        self.scene = scene
        self.rasterizer = Rasterizer(scene, camera, device=self.device, smooth_normals=smooth_normals,
                                     **self.params.raster_options())
        self.gbuffer = self.rasterizer.gbuffer
        self.radius = self.params.resolve_radius(scene.width)
        shape = (camera.height, camera.width)
        self.raw = wp.empty(shape, dtype=float, device=self.device)
        self.blurred = wp.empty(shape, dtype=float, device=self.device)
        self._scratch = wp.empty(shape, dtype=float, device=self.device)
        self.image = wp.empty(shape, dtype=wp.vec3, device=self.device)
        # The performance variants keep their intermediate buffers in a plan, allocated once.
        self._ao_plan = None
        if uses_ao_plan(self.params):
            self._ao_plan = AOPlan(self.gbuffer, self.params, radius=self.radius, device=self.device, out=self.raw)
        self.graph = None
        self.run()

    def stage_raster(self):
        return self.rasterizer.run()

    def stage_ao(self):
        if self._ao_plan is not None:
            return self._ao_plan.run()
        return hbao_raw(self.gbuffer, self.params, radius=self.radius, device=self.device, out=self.raw,
                        scene=self.scene)

    def stage_blur(self):
        p = self.params
        if p.blur_radius == 0:
            wp.copy(self.blurred, self.raw)
            return self.blurred
        return bilateral_blur(self.raw, self.gbuffer, p.blur_radius, p.blur_sharpness, device=self.device,
                              out=self.blurred, scratch=self._scratch, fast_math=p.fast_math)

    def stage_composite(self):
        return composite(self.blurred, self.gbuffer, device=self.device, out=self.image)

    def stage_blur_composite(self):
        """The blur and the composite with the blur's vertical pass and the shading in one launch
        (:func:`~hbao_warp.composite.blur_composite`): the same images as :meth:`stage_blur` then
        :meth:`stage_composite`, one pass fewer. :meth:`run` uses it."""
        p = self.params
        if p.blur_radius == 0:
            self.stage_blur()
            return self.stage_composite()
        return blur_composite(self.raw, self.gbuffer, p.blur_radius, p.blur_sharpness, self.blurred, self._scratch,
                              self.image, device=self.device, fast_math=p.fast_math)

    def run(self):
        """Every stage once, launched from Python (or replayed from the graph once captured)."""
        if self.graph is not None:
            wp.capture_launch(self.graph)
            return
        self.stage_raster()
        self.stage_ao()
        self.stage_blur_composite()

    def capture(self) -> bool:
        """Capture the frame in a CUDA graph so that :meth:`run` replays it; False where it cannot:
        on the CPU, for the baseline estimators, for normals from depth outside the performance plan
        and for the hybrid (``fallback_rays``): their launchers allocate per call, and a graph must
        only write memory that outlives it."""
        allocates = self.params.estimator != "hbao" or (self.params.normals == "depth" and self._ao_plan is None) \
            or self.params.fallback_rays > 0
        if not self.device.is_cuda or allocates:
            return False
        self.run()  # compile every kernel before capturing
        with wp.ScopedCapture(device=self.device) as capture:
            self.run()
        self.graph = capture.graph
        return True


def time_frame(scene, camera: Camera, params: HBAOParams | None = None, device=None, repeats: int = 20,
               warmup: int = 3, smooth_normals: bool = False, capture_graph: bool = False) -> dict:
    """Median time of each stage and of the whole frame over ``repeats`` runs after ``warmup``.

    GPU time from CUDA events on CUDA devices; wall clock on the CPU (``clock`` says which).
    Returns ``{"stages": {name: ms}, "total_ms": ms, "clock", "device", "repeats"}``, plus
    ``graph_ms``, the whole frame replayed from a CUDA graph, when ``capture_graph`` is set on CUDA.
    """
    if isinstance(repeats, bool) or not isinstance(repeats, int) or repeats < 1:
        raise ValueError(f"repeats must be an integer >= 1, got {repeats!r}")
    if isinstance(warmup, bool) or not isinstance(warmup, int) or warmup < 0:
        raise ValueError(f"warmup must be an integer >= 0, got {warmup!r}")
    frame = Frame(scene, camera, params, device, smooth_normals)
    stages = {}
    for name, fn in [("raster", frame.stage_raster), ("ao", frame.stage_ao), ("blur", frame.stage_blur),
                     ("composite", frame.stage_composite)]:
        stages[name] = time_gpu(fn, frame.device, warmup=warmup, repeats=repeats)["median_ms"]
    total = time_gpu(frame.run, frame.device, warmup=warmup, repeats=repeats)
    result = {"stages": stages, "total_ms": total["median_ms"], "clock": total["clock"], "device": total["device"],
              "repeats": repeats}
    if capture_graph and frame.capture():
        result["graph_ms"] = time_gpu(frame.run, frame.device, warmup=warmup, repeats=repeats)["median_ms"]
    return result
