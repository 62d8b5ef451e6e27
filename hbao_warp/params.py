"""HBAOParams: every knob of the estimator, its default, its allowed range, validated in one place."""

from __future__ import annotations

import math
from dataclasses import asdict, dataclass, replace

FORMULATIONS = ("horizon", "split")
# "hbao" is this toolkit's subject; the others are baselines and successors in the same harness
# (hbao_warp.ao.estimators), each scored against the reference with its own weighting.
ESTIMATORS = ("hbao", "gtao", "bitmask", "ssao_so", "bitmask_layers", "horizon_layers")
# Names that select HBAO with a given formulation.
HBAO_ALIASES = FORMULATIONS
SECTOR_WEIGHTINGS = ("cosine", "uniform")
# The weighting of the reference each estimator is scored against, and whether its reference
# uses HBAOParams.attenuation ("params") or none; register_estimator_name adds a user's.
_WEIGHTING = {"hbao": "uniform", "horizon": "uniform", "split": "uniform", "gtao": "cosine", "bitmask": "cosine",
              "ssao_so": "cosine", "bitmask_layers": "cosine", "horizon_layers": "uniform"}
_ATTENUATION = {"bitmask": "none", "bitmask_layers": "none"}
# Estimators that read the rasteriser's depth layers (HBAOParams.layers >= 2).
LAYERED_ESTIMATORS = ("bitmask_layers", "horizon_layers")
MAX_LAYERS = 8
# Hybrid estimator: rays a flagged slice traces in the scene's BVH (0 = off), and which slices are traced.
MAX_FALLBACK_RAYS = 256
FALLBACK_SLICES = ("auto", "all", "none")
MAX_GUARD_PIXELS = 16384
_USER_ESTIMATORS: list[str] = []
ATTENUATIONS = ("quadratic", "linear", "none")
NORMAL_SOURCES = ("gbuffer", "depth")
AO_RESOLUTIONS = ("full", "half")

# Attenuation codes as the kernels see them.
ATTENUATION_CODE = {"none": 0, "linear": 1, "quadratic": 2}

# The kernels compute in float32: a radius beyond its largest finite value would be inf there.
FLOAT32_MAX = 3.4028234663852886e38


def _check_int(name, value, lo, hi):
    if isinstance(value, bool) or not isinstance(value, int) or not lo <= value <= hi:
        raise ValueError(f"{name} must be an integer in [{lo}, {hi}], got {value!r}")


def _range_words(lo, hi, lo_open, hi_open) -> str:
    """A range as people write it: "a positive number", "a number in [0, 60]"."""
    if hi >= FLOAT32_MAX:  # bounded above only by what float32 holds
        if lo == 0:
            return "a positive number" if lo_open else "a number >= 0"
        return f"a number {'>' if lo_open else '>='} {lo:g}"
    lb, rb = ("(" if lo_open else "["), (")" if hi_open else "]")
    return f"a number in {lb}{lo:g}, {hi:g}{rb}"


def _check_float(name, value, lo, hi, lo_open=False, hi_open=False):
    ok = isinstance(value, (int, float)) and not isinstance(value, bool) and math.isfinite(value)
    if ok:
        ok = (value > lo if lo_open else value >= lo) and (value < hi if hi_open else value <= hi)
    if not ok:
        words = _range_words(lo, hi, lo_open, hi_open)
        if hi == FLOAT32_MAX and isinstance(value, (int, float)) and math.isfinite(value) and value > hi:
            words += f" (at most {FLOAT32_MAX:.2g}, the largest float32)"
        raise ValueError(f"{name} must be {words}, got {value!r}")


def _check_choice(name, value, choices):
    if value not in choices:
        raise ValueError(f"{name} must be one of {', '.join(map(repr, choices))}; got {value!r}")


@dataclass(frozen=True)
class HBAOParams:
    """Parameters of the HBAO estimator, the blur and the compositing.

    Defaults follow the seed's experiment (radius a quarter of the model's width, 8 x 8) and keep
    the estimator unbiased (contrast 1, small angle bias), because users compare it against the
    ray-traced reference.

    directions:
        Slices per pixel, ``Nd``, in [1, 256]. Evenly spaced, rotated by a per-pixel random angle.
    steps:
        Samples per slice, ``Ns``, in [1, 256]. Step length ``R_px / (Ns + 1)``, first step jittered.
    radius:
        Sphere of influence ``R`` in world units, a positive number (finite in float32). ``None``
        means a quarter of the scene's width (the seed's choice); where no scene is known, of the
        G-buffer's covered extent.
    angle_bias:
        Degrees in [0, 60]. The horizon starts this far above the tangent, which suppresses
        self-occlusion on tessellated surfaces; the result is renormalised by ``1 / (1 - sin bias)``
        so an open plane stays at A = 1. The DX10 sample used 30 degrees; 0 is unbiased. Default
        0.5 (10 before): tuned against the ray tracer at 800 x 600
        (benchmarks/results/tune_defaults_h200.json), every HBAO configuration the studies chose,
        per scene and across scenes with held-out views, had a bias between 0.3 and 2.2 degrees;
        at the same directions and steps, 10 degrees left the Dragon's 8x8 "horizon" at RMSE 0.073
        where 0 gives 0.051 (benchmarks/results/beyond_one_layer_*.json): the bias removes
        occlusion the reference sees. Half a degree, not 0, so that float32 rounding on an open
        plane still rounds to A = 1 exactly. The seed's experiment (data/dragon.toml) pins 10.
    attenuation:
        ``"quadratic"`` ``W = 1 - r^2/R^2`` (default), ``"linear"`` ``W = 1 - r/R``, ``"none"``.
    formulation:
        ``"horizon"``: slices around the view vector, ``sin h - sin t`` integrated on the
        piecewise-linear horizon, no normal rays (the seed's later formulation).
        ``"split"``: the 2008 split, slices around the normal, horizon component plus
        ``normal_rays`` ray-marched normal-occluder rays per slice.
    normal_rays:
        Normal-occluder rays per slice for ``"split"``, in [0, 64]. The seed used 1.
    max_radius_pixels:
        Cap on the projected radius in pixels, > 0, or ``None`` for no cap. A cap changes what is
        estimated close to the camera; it is a speed knob, off by default. The image diagonal caps
        it in any case: no sample can land further away, so a larger projected radius would only
        step off the image.
    seed:
        Seed of the per-pixel noise (direction rotation and step jitter), in [0, 2^31 - 1].
    jitter:
        ``False`` uses one fixed direction set and no step jitter: a deterministic estimator, which
        with many directions and steps is the converged screen-space answer.
    normals:
        ``"gbuffer"`` uses the G-buffer's normals; ``"depth"`` reconstructs them from depth as the
        2008 sample could.
    blur_radius:
        Half-width of the separable cross-bilateral blur in pixels, in [0, 32]; 0 turns it off.
    blur_sharpness:
        Depth-edge sharpness of the blur, >= 0. The weight falls as ``exp2(-(sharpness * dz/z)^2)``
        with the relative depth difference ``dz/z``, so the blur is scale-invariant.
    contrast:
        Occlusion multiplier in (0, 16]; ``A = clamp(1 - contrast * occlusion, 0, 1)``. 1 keeps
        the estimator unbiased.
    estimator:
        ``"hbao"`` (default; ``formulation`` picks which), or a baseline in the same harness
        (:mod:`hbao_warp.ao.estimators`): ``"gtao"`` (Jimenez et al. 2016, cosine-weighted),
        ``"bitmask"`` (visibility bitmask, Therrien et al. 2023, cosine by default) or
        ``"ssao_so"`` (Shanmugam and Okan 2007, eye-space micro-spheres); over the depth layers
        (``layers`` >= 2), ``"bitmask_layers"`` and ``"horizon_layers"`` (HBAO's horizon that
        passes beneath thin occluders). Each is scored against the reference with its own
        weighting (:func:`reference_settings`).
    thickness:
        Bitmask: assumed thickness of every surface in world units, > 0; ``None`` means 0.25 R.
        The layered estimators read real thicknesses from the layers' back faces and use this as
        the largest depth step between two samples of one surface (same default).
    sectors:
        Bitmask only: sectors per slice, in [1, 32].
    sector_weighting:
        Bitmask only: ``"cosine"`` (default) or ``"uniform"`` sectors.
    multibounce_albedo:
        GTAO only: albedo in [0, 1] for the published multi-bounce cubic fit; ``None`` is off.
    falloff_range:
        GTAO only: XeGTAO's falloff ramp as a fraction of R in (0, 1]; ``None`` uses ``attenuation``.
    guard_band:
        Scene knowledge beyond the viewport: the rasteriser renders a margin of this many pixels
        (an integer in [0, 16384]) or this fraction of the image's larger side (a float in [0, 1])
        around it, and every exact estimator reads into it, so that occluders just off screen
        count. 0 (default) is the one-viewport G-buffer of the seed.
    layers:
        Depth layers the rasteriser peels, in [1, 8], each with its back face (so its thickness).
        1 (default) is the one depth layer every screen-space estimator sees; estimators that read
        layers (``"bitmask_layers"``, ``"horizon_layers"``) need 2 or more.
    fallback_rays:
        Hybrid estimator: rays each side of a flagged slice traces in the scene's BVH instead of
        its screen march, an integer in [0, 256]; 0 (default) is off (the screen-space kernel as it
        is). Needs the scene's mesh and an estimator that marches screen slices
        (:mod:`hbao_warp.ao.hybrid`).
    fallback_slices:
        Which slices the hybrid traces: ``"auto"`` (default; where the march cannot decide what
        the direction sees: it leaves the G-buffer, passes behind the last depth layer, or crosses
        a depth step wider than the thickness), ``"all"`` (the ray tracer) or ``"none"`` (the
        screen-space estimator, bit for bit).
    ao_resolution:
        ``"full"`` (default) or ``"half"``: estimate on a 2x-downsampled G-buffer and upsample with
        depth-aware weights (:mod:`hbao_warp.ao.upsample`), about 4x less AO work for a slightly
        softer image. (Named apart from the image resolution, which the camera sets.)
    deinterleaved:
        ``True`` runs "horizon" on 4x4 interleaved quarter-resolution layers, one direction set
        per layer (:mod:`hbao_warp.ao.deinterleave`): cache-friendly at large radii, a different
        noise pattern, the same image after the blur within tolerance. "horizon" only: "split"
        slices follow each pixel's normal, so a layer's samples are not coherent anyway.
    fast_math:
        ``True`` (``"horizon"`` only) uses the lean kernel of :mod:`hbao_warp.ao.lean`: per-sample
        arithmetic cut to one division (affine view rays along a slice, squared tests), compiled
        with fast math on CUDA. The same texels at the same steps; values equal to float32
        rounding, not bit for bit (docs/performance.md gives its speed). Also applies
        to ``deinterleaved`` and half-resolution passes (their down/upsample included) and to the
        blur (a fast-math copy of its kernel).
    """

    directions: int = 8
    steps: int = 8
    radius: float | None = None
    angle_bias: float = 0.5
    attenuation: str = "quadratic"
    formulation: str = "horizon"
    normal_rays: int = 1
    max_radius_pixels: float | None = None
    seed: int = 0
    jitter: bool = True
    normals: str = "gbuffer"
    blur_radius: int = 4
    blur_sharpness: float = 40.0
    contrast: float = 1.0
    estimator: str = "hbao"
    thickness: float | None = None
    sectors: int = 32
    sector_weighting: str = "cosine"
    multibounce_albedo: float | None = None
    falloff_range: float | None = None
    ao_resolution: str = "full"
    deinterleaved: bool = False
    fast_math: bool = False
    guard_band: int | float = 0
    layers: int = 1
    fallback_rays: int = 0
    fallback_slices: str = "auto"

    def __post_init__(self):
        _check_int("directions", self.directions, 1, 256)
        _check_int("steps", self.steps, 1, 256)
        if self.radius is not None:
            _check_float("radius", self.radius, 0.0, FLOAT32_MAX, lo_open=True)
        _check_float("angle_bias", self.angle_bias, 0.0, 60.0)
        _check_choice("attenuation", self.attenuation, ATTENUATIONS)
        _check_choice("formulation", self.formulation, FORMULATIONS)
        _check_int("normal_rays", self.normal_rays, 0, 64)
        if self.max_radius_pixels is not None:
            _check_float("max_radius_pixels", self.max_radius_pixels, 0.0, math.inf, lo_open=True, hi_open=True)
        _check_int("seed", self.seed, 0, 2**31 - 1)
        if not isinstance(self.jitter, bool):
            raise ValueError(f"jitter must be True or False, got {self.jitter!r}")
        _check_choice("normals", self.normals, NORMAL_SOURCES)
        _check_int("blur_radius", self.blur_radius, 0, 32)
        _check_float("blur_sharpness", self.blur_sharpness, 0.0, 1e6)
        _check_float("contrast", self.contrast, 0.0, 16.0, lo_open=True)
        _check_choice("estimator", self.estimator, estimator_names())
        if self.thickness is not None:
            _check_float("thickness", self.thickness, 0.0, FLOAT32_MAX, lo_open=True)
        _check_int("sectors", self.sectors, 1, 32)
        _check_choice("sector_weighting", self.sector_weighting, SECTOR_WEIGHTINGS)
        if self.multibounce_albedo is not None:
            _check_float("multibounce_albedo", self.multibounce_albedo, 0.0, 1.0)
        if self.falloff_range is not None:
            _check_float("falloff_range", self.falloff_range, 0.0, 1.0, lo_open=True)
        _check_choice("ao_resolution", self.ao_resolution, AO_RESOLUTIONS)
        for name in ("deinterleaved", "fast_math"):
            if not isinstance(getattr(self, name), bool):
                raise ValueError(f"{name} must be True or False, got {getattr(self, name)!r}")
        if self.deinterleaved and self.formulation != "horizon":
            raise ValueError("deinterleaved=True needs formulation 'horizon' (allowed: deinterleaved=False with 'split')")
        if isinstance(self.guard_band, bool) or not isinstance(self.guard_band, (int, float)):
            raise ValueError(f"guard_band must be a pixel count (an integer in [0, {MAX_GUARD_PIXELS}]) or a fraction of "
                             f"the image's larger side (a float in [0, 1]), got {self.guard_band!r}")
        if isinstance(self.guard_band, int):
            _check_int("guard_band", self.guard_band, 0, MAX_GUARD_PIXELS)
        else:
            _check_float("guard_band", self.guard_band, 0.0, 1.0)
        _check_int("layers", self.layers, 1, MAX_LAYERS)
        _check_int("fallback_rays", self.fallback_rays, 0, MAX_FALLBACK_RAYS)
        _check_choice("fallback_slices", self.fallback_slices, FALLBACK_SLICES)
        if self.estimator in LAYERED_ESTIMATORS and self.layers < 2:
            raise ValueError(f"estimator {self.estimator!r} reads depth layers: layers must be in [2, {MAX_LAYERS}], "
                             f"got {self.layers}")
        variant = self.fast_math or self.deinterleaved or self.ao_resolution != "full"
        if self.guard_band and variant:
            raise ValueError("guard_band needs the exact kernels (allowed: guard_band=0 with fast_math, deinterleaved "
                             "or ao_resolution='half')")
        if self.fast_math and self.formulation != "horizon":
            raise ValueError("fast_math=True needs formulation 'horizon' (allowed: fast_math=False with 'split')")
        if self.fallback_rays and variant:
            raise ValueError("fallback_rays needs the exact kernels (allowed: fallback_rays=0 with fast_math, "
                             "deinterleaved or ao_resolution='half')")

    def resolve_radius(self, scene_width: float) -> float:
        """World radius: ``radius`` if set, else a quarter of ``scene_width``."""
        if self.radius is not None:
            return float(self.radius)
        if not (math.isfinite(scene_width) and scene_width > 0):
            raise ValueError(f"radius is None and the scene width {scene_width!r} gives no default; set radius > 0")
        return 0.25 * float(scene_width)

    def raster_options(self) -> dict:
        """What the rasteriser must know of the scene for these parameters, as keywords of
        :func:`hbao_warp.rasterize`: the guard band and, where more than one, the depth layers."""
        return {"guard_band": self.guard_band, "layers": self.layers if self.layers > 1 else None}

    def replace(self, **changes) -> "HBAOParams":
        return replace(self, **changes)

    def to_dict(self) -> dict:
        return asdict(self)


def params_or_default(params) -> HBAOParams:
    """``params``, or the documented defaults for None; anything else is refused by name (every
    public entry point that takes optional parameters goes through here)."""
    if params is None:
        return HBAOParams()
    if not isinstance(params, HBAOParams):
        raise ValueError(f"params must be an HBAOParams or None, got {type(params).__name__}")
    return params


def estimator_names() -> tuple[str, ...]:
    """Every name ``HBAOParams.estimator`` accepts: the built-ins, then registered ones."""
    return ESTIMATORS + tuple(_USER_ESTIMATORS)


def register_estimator_name(name: str, weighting: str, attenuation: str = "params") -> None:
    """Let ``HBAOParams(estimator=name)`` through, scored against the ``weighting`` reference
    (:func:`hbao_warp.ao.register_estimator` calls this)."""
    if name not in _USER_ESTIMATORS:
        _USER_ESTIMATORS.append(name)
    _WEIGHTING[name] = weighting
    _ATTENUATION[name] = attenuation


def weighting_of(estimator: str, sector_weighting: str = "cosine") -> str:
    """``"uniform"`` or ``"cosine"``: the weighting ``estimator`` integrates (the bitmask's is its
    ``sector_weighting``)."""
    if estimator not in _WEIGHTING:
        allowed = ", ".join(map(repr, estimator_names() + HBAO_ALIASES))
        raise ValueError(f"estimator must be one of {allowed}; got {estimator!r}")
    if estimator in ("bitmask", "bitmask_layers"):
        _check_choice("sector_weighting", sector_weighting, SECTOR_WEIGHTINGS)
        return sector_weighting
    return _WEIGHTING[estimator]


def reference_settings(estimator: str, params: HBAOParams | None = None, sector_weighting: str = "cosine") -> dict:
    """``weighting`` and ``attenuation`` of the ray-traced reference that ``estimator`` is scored
    against, as keywords for :func:`hbao_warp.reference_ao`.

    The attenuation is ``params.attenuation`` except for an estimator without falloff (the
    bitmask), whose reference has none. GTAO's horizon-blending falloff is not the reference's
    ``W(r)`` per ray (they agree for ``"none"``), nor is S-O's ``W(d)`` per sphere: with a falloff
    their scores include that difference.
    """
    params = params_or_default(params)
    attenuation = "none" if _ATTENUATION.get(estimator) == "none" else params.attenuation
    return {"weighting": weighting_of(estimator, sector_weighting), "attenuation": attenuation}
