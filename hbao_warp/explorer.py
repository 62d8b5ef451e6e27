"""A Jupyter explorer: HBAO knobs as sliders, the live AO image and its error against the reference.

    from hbao_warp import explore
    explore(scene, camera, device="cuda:0")

Needs ipywidgets (``pip install hbao-warp[explore]``).
"""

from __future__ import annotations

import io as _stdio
import math

import numpy as np

from . import io, metrics, pipeline
from . import reference as _reference
from ._device import resolve_device
from .params import FORMULATIONS, HBAOParams, params_or_default

# Colour range of the signed error image: errors beyond it saturate.
ERROR_LIMIT = io.ERROR_LIMIT


def _png(rgb: np.ndarray) -> bytes:
    import matplotlib.image

    buf = _stdio.BytesIO()
    matplotlib.image.imsave(buf, np.clip(rgb, 0.0, 1.0), format="png")
    return buf.getvalue()


class Explorer:
    """State of one explorer: the scene's G-buffer (rasterised once), the controls, the images,
    and the references computed so far (one per radius and attenuation).

    ``widget`` is what :func:`explore` returns; ``controls`` maps knob name to its widget;
    ``renders`` counts frames; ``last`` is the last :class:`~hbao_warp.pipeline.RenderResult`.
    """

    def __init__(self, scene, camera, device=None, reference=None, params=None, reference_samples=256,
                 reference_cache=None):
        import ipywidgets as widgets

        from .raster import rasterize

        self.scene, self.camera = scene, camera
        self.device = resolve_device(device)
        self.params = params_or_default(params)
        if isinstance(reference_samples, bool) or not isinstance(reference_samples, int) or reference_samples < 1:
            raise ValueError(f"reference_samples must be an integer >= 1, got {reference_samples!r}")
        self.reference_samples = reference_samples
        self.reference_cache = reference_cache
        self.gbuffer = rasterize(scene, camera, device=self.device)
        self._references = {}
        radius = self.params.resolve_radius(scene.width)
        if reference is not None:
            if not hasattr(reference, "visibility") or reference.visibility.shape != (camera.height, camera.width):
                raise ValueError("reference must be a ReferenceResult of this camera's resolution, or None")
            self._references[(float(reference.radius), reference.attenuation)] = reference
        self.renders = 0
        self.last = None
        self.blur_radius = self.params.blur_radius or 4

        width = float(scene.width)
        slider = dict(continuous_update=False, style={"description_width": "initial"})
        self.controls = {
            "directions": widgets.IntSlider(value=self.params.directions, min=1, max=64, description="directions", **slider),
            "steps": widgets.IntSlider(value=self.params.steps, min=1, max=64, description="steps", **slider),
            "radius": widgets.FloatSlider(value=radius, min=0.01 * width, max=max(1.0 * width, radius),
                                          step=0.005 * width, readout_format=".3g", description="radius", **slider),
            "angle_bias": widgets.FloatSlider(value=self.params.angle_bias, min=0.0, max=60.0, step=1.0,
                                              description="angle bias (deg)", **slider),
            "formulation": widgets.Dropdown(options=list(FORMULATIONS), value=self.params.formulation,
                                            description="formulation"),
            "blur": widgets.Checkbox(value=self.params.blur_radius > 0, description="blur"),
        }
        self.ao_image = widgets.Image(format="png")
        self.error_image = widgets.Image(format="png")
        self.status = widgets.HTML()
        for control in self.controls.values():
            control.observe(self._on_change, names="value")
        images = widgets.HBox([
            widgets.VBox([widgets.HTML("<b>HBAO</b>"), self.ao_image]),
            widgets.VBox([widgets.HTML(f"<b>HBAO - reference</b> (red: too bright; range &plusmn;{ERROR_LIMIT})"),
                          self.error_image]),
        ])
        self.widget = widgets.VBox([widgets.HBox(list(self.controls.values())[:3]),
                                    widgets.HBox(list(self.controls.values())[3:]), images, self.status])
        self.widget.explorer = self
        self.update()

    def current_params(self) -> HBAOParams:
        c = self.controls
        return self.params.replace(
            directions=int(c["directions"].value), steps=int(c["steps"].value), radius=float(c["radius"].value),
            angle_bias=float(c["angle_bias"].value), formulation=c["formulation"].value,
            blur_radius=self.blur_radius if c["blur"].value else 0,
        )

    def reference_for(self, radius: float, attenuation: str):
        """The reference at ``radius``, ray traced the first time it is asked for."""
        for (r, a), ref in self._references.items():
            if a == attenuation and math.isclose(r, radius, rel_tol=1e-6):
                return ref
        kw = dict(weighting="uniform", attenuation=attenuation, samples=self.reference_samples,
                  gbuffer=self.gbuffer, device=self.device)
        if self.reference_cache is not None:
            ref = _reference.reference_ao_cached(self.scene, self.camera, radius, self.reference_cache, **kw)
        else:
            ref = _reference.reference_ao(self.scene, self.camera, radius, **kw)
        self._references[(float(radius), attenuation)] = ref
        return ref

    def _on_change(self, change):
        self.update()

    def update(self):
        """Render a frame with the current knobs and refresh the images and the status line."""
        params = self.current_params()
        result = pipeline.render(self.scene, self.camera, params, device=self.device, gbuffer=self.gbuffer)
        self.renders += 1
        self.last = result
        ref = self.reference_for(result.radius, params.attenuation)
        mask = result.mask & np.asarray(ref.mask, dtype=bool)
        self.ao_image.value = _png(io.ao_preview(result.ao, result.mask))
        if mask.any():
            err = metrics.error_map(result.ao, ref.visibility, mask)
            self.error_image.value = _png(io.error_preview(err, mask, ERROR_LIMIT))
            e = metrics.compare(result.ao, ref.visibility, mask, ref_stderr=ref.stderr)
            score = (f"RMSE {e['rmse']:.4f} ({e['rmse_corrected']:.4f} without the reference's noise), bias "
                     f"{e['bias']:+.4f} against the reference ({ref.samples} rays/pixel)")
        else:
            score = "no covered pixels"
        t = result.times_ms
        knob_ms = t.get("ao", 0.0) + t.get("blur", 0.0)
        first = " (the first frame includes kernel compilation)" if self.renders == 1 else ""
        self.status.value = (
            f"last frame: AO + blur {knob_ms:.2f} ms, whole frame {sum(t.values()):.2f} ms "
            f"({result.clock} on {result.device}){first}<br>{score}"
        )


def explore(scene, camera, device=None, reference=None, params=None, reference_samples: int = 256,
            reference_cache=None):
    """An ipywidgets panel: sliders for directions, steps, radius and angle bias, a formulation
    dropdown and a blur toggle; the live AO image, its signed error against the ray-traced
    reference, and the time and error of the last frame. Every change re-renders.

    The G-buffer is rasterised once. ``reference`` (a ReferenceResult) is used at its radius;
    other radii are ray traced with ``reference_samples`` rays when first shown, then kept (and
    stored in ``reference_cache`` if given). ``params`` sets the starting knobs and the fixed
    ones. Returns the widget; ``widget.explorer`` is the :class:`Explorer` behind it.
    """
    try:
        import ipywidgets  # noqa: F401
    except ImportError as exc:
        raise ImportError("explore needs ipywidgets: pip install hbao-warp[explore]  (or: pip install ipywidgets)") from exc
    return Explorer(scene, camera, device=device, reference=reference, params=params,
                    reference_samples=reference_samples, reference_cache=reference_cache).widget
