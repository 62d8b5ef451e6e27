"""The ``hbao-warp`` command: render a scene, list the built-in scenes, run a sweep.

Invalid parameters end in a one-line message on stderr and exit status 2, never a traceback.
"""

from __future__ import annotations

import argparse
import math
import os
import re
import sys
import warnings
from pathlib import Path

from .params import (AO_RESOLUTIONS, ATTENUATIONS, ESTIMATORS, FALLBACK_SLICES, FORMULATIONS, MAX_LAYERS, NORMAL_SOURCES,
                     SECTOR_WEIGHTINGS, HBAOParams)

PARAM_FLAGS = {
    # flag dest -> HBAOParams field
    "directions": "directions",
    "steps": "steps",
    "radius": "radius",
    "angle_bias": "angle_bias",
    "attenuation": "attenuation",
    "formulation": "formulation",
    "normal_rays": "normal_rays",
    "max_radius_pixels": "max_radius_pixels",
    "seed": "seed",
    "normals": "normals",
    "blur_radius": "blur_radius",
    "blur_sharpness": "blur_sharpness",
    "contrast": "contrast",
    "estimator": "estimator",
    "thickness": "thickness",
    "sectors": "sectors",
    "sector_weighting": "sector_weighting",
    "multibounce_albedo": "multibounce_albedo",
    "falloff_range": "falloff_range",
    "jitter": "jitter",
    "ao_resolution": "ao_resolution",
    "deinterleaved": "deinterleaved",
    "fast_math": "fast_math",
    "guard_band": "guard_band",
    "layers": "layers",
    "fallback_rays": "fallback_rays",
    "fallback_slices": "fallback_slices",
}


def _guard_band_arg(text: str):
    """A --guard-band value: pixels (an integer) or a fraction of the image's larger side (a
    number with a decimal point); HBAOParams checks the range."""
    try:
        return int(text)
    except ValueError:
        pass
    try:
        return float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected pixels (an integer) or a fraction (e.g. 0.1), got {text!r}") from None


def _vec3_arg(text: str) -> tuple:
    """An X,Y,Z flag value: three finite numbers."""
    try:
        value = tuple(float(x) for x in text.split(","))
    except ValueError:
        value = ()
    if len(value) != 3 or not all(math.isfinite(x) for x in value):
        raise argparse.ArgumentTypeError(f"expected three finite numbers X,Y,Z, got {text!r}")
    return value


# The X,Y,Z flags. argparse reads a value that starts with a minus (--view -0.3,0.35,1) as a flag
# unless it is a plain number, so such a value is attached to its flag (--view=-0.3,0.35,1) first.
VECTOR_FLAGS = ("--view", "--eye", "--target", "--up")
_STARTS_NEGATIVE = re.compile(r"-\.?\d")


def _attach_negative_vectors(argv: list) -> list:
    out, k = [], 0
    while k < len(argv):
        if argv[k] == "--":  # the rest are operands
            return out + argv[k:]
        if argv[k] in VECTOR_FLAGS and k + 1 < len(argv) and _STARTS_NEGATIVE.match(argv[k + 1]):
            out.append(f"{argv[k]}={argv[k + 1]}")
            k += 2
        else:
            out.append(argv[k])
            k += 1
    return out


class _Parser(argparse.ArgumentParser):
    """argparse with the command's rules: a bad flag is one line of stderr that points to
    ``--help`` (not the usage block before it), and an X,Y,Z value may start with a minus."""

    def parse_known_args(self, args=None, namespace=None):
        args = sys.argv[1:] if args is None else list(args)
        return super().parse_known_args(_attach_negative_vectors(args), namespace)

    def error(self, message):
        self.exit(2, f"{self.prog}: error: {message}; see {self.prog} --help\n")


# Most rays a pixel `render --reference` traces: the reference's own bound, the same for the API and sweeps.
from .reference import REFERENCE_MAX_SAMPLES as MAX_REFERENCE_RAYS  # noqa: E402


def _add_render(sub):
    p = sub.add_parser(
        "render",
        help="render AO of a mesh or a built-in scene and write PNG and EXR images",
        description="Rasterise a scene, estimate HBAO, blur it, composite it, write raw and blurred AO and the "
        "composite as PNG plus one multi-channel EXR, and print the time of each stage.",
    )
    p.add_argument("mesh", nargs="?", help="mesh file (OBJ, PLY, STL, OFF, GLB, optionally .gz); default: built-in scene")
    p.add_argument("--scene", help="built-in scene name (see `hbao-warp scenes`); default: courtyard")
    p.add_argument("--config", help="TOML scene description (see data/); flags override its values")
    d = HBAOParams()
    g = p.add_argument_group("HBAO parameters")
    g.add_argument("--directions", type=int, help=f"slices per pixel, 1..256 (default {d.directions})")
    g.add_argument("--steps", type=int, help=f"samples per slice, 1..256 (default {d.steps})")
    g.add_argument("--radius", type=float, help="radius of influence in world units, > 0")
    g.add_argument("--radius-fraction", type=float,
                   help="radius as a fraction of the scene's width (default 0.25, the seed's choice)")
    g.add_argument("--formulation", choices=FORMULATIONS,
                   help=f"'horizon': view-vector slices, no normal rays; 'split': the 2008 horizon + normal-occluder "
                   f"split (default {d.formulation})")
    g.add_argument("--normal-rays", type=int, help=f"normal-occluder rays per slice for 'split', 0..64 (default {d.normal_rays})")
    g.add_argument("--angle-bias", type=float, help=f"horizon bias above the tangent in degrees, 0..60 (default {d.angle_bias})")
    g.add_argument("--attenuation", choices=ATTENUATIONS, help=f"distance falloff W(r) (default {d.attenuation})")
    g.add_argument("--max-radius-pixels", type=float, help="cap on the projected radius in pixels (default: none)")
    g.add_argument("--seed", type=int, help=f"noise seed, 0..2^31-1 (default {d.seed})")
    g.add_argument("--jitter", action=argparse.BooleanOptionalAction,
                   help="per-pixel random rotation and first step (default on; --no-jitter: one fixed direction set)")
    g.add_argument("--normals", choices=NORMAL_SOURCES, help=f"normal source (default {d.normals})")
    g.add_argument("--blur-radius", type=int, help=f"cross-bilateral blur half-width in pixels, 0 = off (default {d.blur_radius})")
    g.add_argument("--blur-sharpness", type=float, help=f"blur depth-edge sharpness, >= 0 (default {d.blur_sharpness})")
    g.add_argument("--contrast", type=float, help=f"occlusion multiplier, (0, 16] (default {d.contrast}: unbiased)")
    b = p.add_argument_group("estimator (HBAO or a baseline in the same harness)")
    b.add_argument("--estimator", choices=ESTIMATORS,
                   help="'hbao' (default; --formulation picks which), 'gtao' (Jimenez et al. 2016), 'bitmask' "
                   "(visibility bitmask, Therrien et al. 2023), 'ssao_so' (Shanmugam and Okan 2007), or over "
                   "--layers 2 or more, 'bitmask_layers' and 'horizon_layers'")
    b.add_argument("--thickness", type=float,
                   help="bitmask: surface thickness in world units (default 0.25 x radius); layered estimators: the "
                   "largest depth step between two samples of one surface (same default)")
    b.add_argument("--sectors", type=int, help=f"bitmask: sectors per slice, 1..32 (default {d.sectors})")
    b.add_argument("--sector-weighting", choices=SECTOR_WEIGHTINGS, help="bitmask: cosine (default) or uniform sectors")
    b.add_argument("--multibounce-albedo", type=float, help="gtao: albedo in [0, 1] for the multi-bounce fit (default off)")
    b.add_argument("--falloff-range", type=float,
                   help="gtao: XeGTAO's falloff ramp as a fraction of the radius, (0, 1] (default: --attenuation)")
    f = p.add_argument_group("speed variants (they pay on a GPU)")
    f.add_argument("--ao-resolution", choices=AO_RESOLUTIONS,
                   help=f"'half': AO on a 2x-downsampled G-buffer, upsampled with depth-aware weights (default {d.ao_resolution})")
    f.add_argument("--deinterleaved", action=argparse.BooleanOptionalAction,
                   help="'horizon' only: march 4x4 interleaved quarter-resolution layers, one direction set a layer "
                   "(default off)")
    f.add_argument("--fast-math", action=argparse.BooleanOptionalAction,
                   help="'horizon' only: the lean kernels, the same samples, values equal to float32 rounding, fast "
                   "math on CUDA (default off)")
    k = p.add_argument_group("scene knowledge beyond one depth layer")
    k.add_argument("--guard-band", type=_guard_band_arg, metavar="PX|FRACTION",
                   help="rasterise a margin around the viewport that the estimators read into: pixels (an integer, "
                   "0..16384) or a fraction of the larger side (0.0..1.0) (default 0: none)")
    k.add_argument("--layers", type=int, help=f"depth layers the rasteriser peels, 1..{MAX_LAYERS}, each with its back "
                   f"face; 'bitmask_layers' and 'horizon_layers' need 2 or more (default {d.layers})")
    k.add_argument("--fallback-rays", type=int,
                   help="hybrid: rays each flagged slice traces in the mesh instead of its screen march, >= 0 "
                   "(default 0: off)")
    k.add_argument("--fallback-slices", choices=FALLBACK_SLICES,
                   help="hybrid: which slices trace rays: 'auto' those the screen march cannot decide (they leave "
                   "the image, pass behind a layer or cross a depth step wider than the thickness), 'all' or 'none' "
                   f"(default {d.fallback_slices})")
    r = p.add_argument_group("ground truth")
    r.add_argument("--reference", type=int, metavar="RAYS",
                   help=f"also ray trace the reference AO with RAYS rays a pixel, 1..{MAX_REFERENCE_RAYS} (same radius, "
                   "falloff and weighting), print the error of the raw and blurred AO against it and write "
                   "PREFIX_reference.png, PREFIX_error.png and reference channels in the EXR")
    r.add_argument("--reference-cache", metavar="DIR",
                   help="keep each traced reference in DIR and reuse it for the same view, geometry, radius, "
                   "falloff, weighting and rays (a later render with other HBAO parameters traces nothing)")
    c = p.add_argument_group("camera and output")
    c.add_argument("--width", type=int, help="image width in pixels (default 800, or the description's)")
    c.add_argument("--height", type=int, help="image height in pixels (default 600, or the description's)")
    c.add_argument("--fov", type=float,
                   help="vertical field of view in degrees (default: the built-in scene's own, 40 for a mesh)")
    c.add_argument("--view", type=_vec3_arg, metavar="DX,DY,DZ",
                   help="frame the whole scene from this direction (from its centre towards the camera; "
                   "default 0.55,0.45,1 for a mesh, the built-in scene's own view for a built-in)")
    c.add_argument("--eye", type=_vec3_arg, metavar="X,Y,Z", help="camera position, with --target (a look-at camera)")
    c.add_argument("--target", type=_vec3_arg, metavar="X,Y,Z", help="point the camera looks at, with --eye")
    c.add_argument("--up", type=_vec3_arg, metavar="X,Y,Z", help="up direction (default 0,1,0)")
    c.add_argument("--smooth-normals", action="store_true", help="interpolate vertex normals instead of geometric ones")
    c.add_argument("--device", help="Warp device, e.g. cpu or cuda:0 (default: Warp's default device)")
    c.add_argument("--out", default="out/render", help="output folder (default out/render)")
    p.set_defaults(func=cmd_render)

# Flags that only some estimators read (the others would silently ignore them): flag dest -> readers.
_HBAO_ONLY = ("formulation", "normal_rays", "ao_resolution", "deinterleaved", "fast_math")
_BITMASKS = ("bitmask", "bitmask_layers")
FLAG_ESTIMATORS = {**{dest: ("hbao",) for dest in _HBAO_ONLY},
                   "angle_bias": ("hbao", "horizon_layers"), "contrast": ("hbao", "horizon_layers"),
                   "thickness": _BITMASKS + ("horizon_layers",), "sectors": _BITMASKS, "sector_weighting": _BITMASKS,
                   "multibounce_albedo": ("gtao",), "falloff_range": ("gtao",),
                   # the bitmasks have a hard cut at R, no falloff
                   "attenuation": ("hbao", "gtao", "ssao_so", "horizon_layers")}


def _check_flags_apply(args, params: HBAOParams) -> None:
    """Refuse, by name, a flag that the chosen estimator (or HBAO formulation) does not read."""
    for dest, readers in FLAG_ESTIMATORS.items():
        if getattr(args, dest) is not None and params.estimator not in readers:
            flag = "--" + dest.replace("_", "-")
            names = readers[0] if len(readers) == 1 else f"{', '.join(readers[:-1])} and {readers[-1]}"
            raise ValueError(f"{flag} does not apply to --estimator {params.estimator} (only "
                             f"{names} read{'s' if len(readers) == 1 else ''} it)")
    if args.normal_rays is not None and params.formulation != "split":
        raise ValueError(f"--normal-rays does not apply to --formulation {params.formulation} (only split reads it)")


def render_header(params: HBAOParams, radius: float) -> str:
    """The line `render` prints after the scene's: the estimator, and only the knobs it reads."""
    p = params
    if p.estimator == "hbao":
        text = f"hbao, {p.formulation} formulation: {p.directions} directions x {p.steps} steps"
        if p.formulation == "split":
            text += f" x {p.normal_rays} normal rays"
    elif p.estimator == "horizon_layers":
        text = f"horizon_layers: {p.directions} directions x {p.steps} steps over {p.layers} depth layers"
    elif p.estimator == "ssao_so":
        text = f"ssao_so: {p.directions} directions x {p.steps} steps ({p.directions * p.steps} spheres)"
    else:  # gtao and the bitmask march both sides of each slice
        text = f"{p.estimator}: {p.directions} slices x {p.steps} steps a side"
        if p.estimator == "bitmask_layers":
            text += f" over {p.layers} depth layers, {p.sectors} {p.sector_weighting} sectors"
        if p.estimator == "bitmask":
            from .ao.kernels import bitmask_thickness

            text += f", {p.sectors} {p.sector_weighting} sectors, thickness {bitmask_thickness(radius, p.thickness):.4g}"
        if p.estimator == "gtao" and p.falloff_range is not None:
            text += f", falloff over the last {p.falloff_range:g} of the radius"
        if p.estimator == "gtao" and p.multibounce_albedo is not None:
            text += f", multi-bounce albedo {p.multibounce_albedo:g}"
    text += f", blur radius {p.blur_radius}"
    variants = (("half resolution", p.ao_resolution == "half"), ("deinterleaved", p.deinterleaved),
                ("fast math", p.fast_math), ("no jitter", not p.jitter))
    knowledge = ((f"guard band {p.guard_band:g}{' px' if isinstance(p.guard_band, int) else ' of the larger side'}",
                  bool(p.guard_band)),
                 (f"{p.layers} depth layers rasterised", p.layers > 1 and "layers" not in p.estimator),
                 (f"{p.fallback_rays} fallback rays a side of each {'flagged' if p.fallback_slices == 'auto' else p.fallback_slices} "
                  f"slice", p.fallback_rays > 0))
    return text + "".join(f"; {name}" for name, on in variants + knowledge if on)



def _scene_camera_params(args):
    from .config import camera_from_table, load_config, params_from_table, scene_from_table
    from .scene import BUILTIN_SCENES, DEFAULT_SCENE, builtin_scene, load_scene

    if sum(x is not None for x in (args.mesh, args.scene, args.config)) > 1:
        raise ValueError("give one of a MESH path, --scene or --config, not several")
    if args.scene and args.scene not in BUILTIN_SCENES and ("." in args.scene or "/" in args.scene):
        # A mesh file given to --scene: say where it goes rather than only listing the built-ins.
        raise ValueError(f"--scene takes a built-in scene name ({', '.join(BUILTIN_SCENES)}), got {args.scene!r}; "
                         f"pass a mesh file as the MESH argument: hbao-warp render {args.scene}")
    if (args.eye is None) != (args.target is None):
        raise ValueError("--eye and --target go together: give both or neither")
    if args.eye is not None and args.view is not None:
        raise ValueError("give --view (framing the whole scene) or --eye and --target, not both")
    if args.view is not None and not any(args.view):
        raise ValueError("--view must be a non-zero direction, got 0,0,0")
    base = {}
    if args.config:
        cfg_path = Path(args.config)
        config = load_config(cfg_path)
        scene = scene_from_table(config["scene"], cfg_path.parent)
        cam, builtin = dict(config["camera"]), config["scene"].get("builtin")
        base = params_from_table(scene, config["params"]).to_dict()
    else:
        scene = load_scene(args.mesh) if args.mesh else builtin_scene(args.scene or DEFAULT_SCENE)
        cam, builtin = {}, None if args.mesh else scene.name
    # The flags override the description's camera: a view replaces its eye and target, and the other way round.
    if args.view is not None:
        cam.pop("eye", None), cam.pop("target", None)
        cam["direction"] = args.view
    if args.eye is not None:
        cam.pop("direction", None)
        cam["eye"], cam["target"] = args.eye, args.target
    if args.up is not None and builtin is not None and "direction" not in cam and "eye" not in cam:
        # The built-in view would silently give way to framing the scene (a description's rule for `up`).
        raise ValueError(f"--up on the built-in scene {builtin!r} needs --view or --eye and --target: "
                         f"its own view keeps its own up")
    # `is not None`: an explicit 0 must reach the camera's validation, not mean "default".
    for flag, key in (("up", "up"), ("width", "width"), ("height", "height"), ("fov", "fov_y")):
        if getattr(args, flag) is not None:
            cam[key] = getattr(args, flag)
    # A description's own default size (what a sweep of it renders) where it gives none; 800x600 otherwise.
    size = {} if args.config else {"width": 800, "height": 600}
    camera = camera_from_table(scene, cam, builtin, **size)
    changes = {field: getattr(args, flag) for flag, field in PARAM_FLAGS.items() if getattr(args, flag) is not None}
    if args.radius_fraction is not None:
        if args.radius is not None:
            raise ValueError("give either --radius or --radius-fraction, not both")
        if not (args.radius_fraction > 0 and args.radius_fraction < float("inf")):
            raise ValueError(f"--radius-fraction must be a positive number, got {args.radius_fraction}")
        changes["radius"] = args.radius_fraction * scene.width
    params = HBAOParams(**{**base, **changes})
    _check_flags_apply(args, params)
    if args.reference_cache and args.reference is None:
        raise ValueError("--reference-cache keeps the traced references: give --reference RAYS too")
    if args.reference is not None:
        from .reference import check_reference_work

        check_reference_work(args.reference, camera.width, camera.height, "--reference")
    return scene, camera, params


def cmd_render(args) -> int:
    from ._device import check_frame_memory
    from .pipeline import render

    scene, camera, params = _scene_camera_params(args)
    check_frame_memory(camera.width, camera.height, args.device, "--width x --height")
    result = render(scene, camera, params, device=args.device, smooth_normals=args.smooth_normals)
    # The frame is written before the reference is traced, so that a failed or stopped trace loses nothing.
    paths = result.save(args.out, prefix=scene.name)
    print(f"scene {scene.name}: {scene.num_triangles} triangles, width {scene.width:.4g}; "
          f"{camera.width}x{camera.height}; radius {result.radius:.4g} ({result.radius / scene.width:.3g} of width)")
    print(render_header(params, result.radius))
    cov = result.mask
    if cov.any():
        print(f"mean visibility over covered pixels: raw {result.ao_raw[cov].mean():.4f}, blurred {result.ao[cov].mean():.4f}")
    print(result.timing_table())
    print("(the first run of a process includes kernel compilation; see benchmarks/ for warm GPU timings)")
    if args.reference is not None:
        paths = _reference_report(scene, camera, params, result, args)
    print("wrote:")
    for p in paths:
        print(f"  {Path(p).resolve()}")
    return 0


def _reference_report(scene, camera, params, result, args) -> list:
    """Trace the reference of ``result``'s view, write the frame again with it, print the error of
    its AO; returns the paths written."""
    import numpy as np

    from .params import reference_settings
    from .reference import reference_ao, reference_ao_cached, reference_cache_path

    settings = reference_settings(params.estimator, params, params.sector_weighting)
    kw = dict(samples=args.reference, gbuffer=result.gbuffer, device=result.gbuffer.device, **settings)
    cached = False
    if args.reference_cache:
        path = reference_cache_path(scene, camera, result.radius, args.reference_cache, **kw)
        ref = reference_ao_cached(scene, camera, result.radius, args.reference_cache, path=path, **kw)
        cached = ref.cached  # an entry that failed its checks was traced again
    else:
        ref = reference_ao(scene, camera, result.radius, **kw)
    paths = result.save(args.out, prefix=scene.name, reference=ref)  # written before anything is printed
    falloff = "no falloff" if settings["attenuation"] == "none" else f"{settings['attenuation']} falloff"
    print(f"reference: {ref.samples} rays a pixel, {settings['weighting']} weighting, {falloff}, "
          + (f"from the cache {Path(args.reference_cache).resolve()}" if cached else f"{ref.elapsed_ms / 1e3:.2f} s"))
    mask = result.mask
    if mask.any():
        rms_stderr = float(np.sqrt(np.mean(ref.stderr[mask].astype(np.float64) ** 2)))
        print(f"its standard error: rms {rms_stderr:.4f}, largest {ref.max_stderr:.4f}")
        errors = result.compare(ref)
        print(f"{'against it':<10} {'rmse':>8} {'rmse_cor':>8} {'bias':>8} {'max':>8} {'ssim':>8} {'psnr dB':>8}")
        for name, label in (("ao_raw", "raw"), ("ao", "blurred")):
            e = errors[name]
            ssim = f"{e['ssim']:>8.4f}" if "ssim" in e else f"{'n/a':>8}"
            print(f"{label:<10} {e['rmse']:>8.4f} {e['rmse_corrected']:>8.4f} {e['bias']:>+8.4f} {e['max_abs']:>8.4f} "
                  f"{ssim} {e['psnr']:>8.2f}")
        print("(rmse_cor: the RMSE against a noise-free reference, estimated by taking the reference's "
              "variance out; the other columns include its noise)")
        if "ssim" not in errors["ao"] and min(mask.shape) >= 3:
            print("(SSIM needs scikit-image: pip install 'hbao-warp[metrics]')")
    else:
        print("no covered pixels: nothing to compare")
    return paths


def cmd_scenes(args) -> int:
    from .scene import BUILTIN_SCENES, DEFAULT_SCENE, builtin_scene

    for name in BUILTIN_SCENES:
        s = builtin_scene(name)
        print(f"{name:<12} {s.num_triangles:>8} triangles  width {s.width:.3g}" + ("  (default)" if name == DEFAULT_SCENE else ""))
    return 0


def cmd_sweep(args) -> int:
    from .figures import pareto_plot
    from .sweep import run_sweep_config

    return run_sweep_config(args, pareto_plot)


def cmd_tune(args) -> int:
    from .tune import run_tune_config

    return run_tune_config(args)


def _add_tune(sub):
    t = sub.add_parser("tune", help="tune a view to a time budget or an error target (an Optuna study; "
                       "pip install 'hbao-warp[tune]')",
                       description="Search the knobs a configuration uses for the most accurate one within a time "
                       "budget, or the cheapest one within an error target, scored against the reference; write the "
                       "chosen configuration as a TOML that render --config and sweep accept.")
    t.add_argument("config", help="tuning TOML: a scene description plus a [tune] table (see data/tune_*.toml)")
    t.add_argument("--budget-ms", type=float, help="time budget of the AO pass plus the blur, in ms")
    t.add_argument("--target-rmse", type=float, help="error target: rmse_corrected of the blurred AO")
    t.add_argument("--budget-samples", type=float, help="budget of the samples-a-pixel proxy (with --cost samples)")
    t.add_argument("--cost", choices=("time", "samples"),
                   help="what a configuration costs: 'time' (CUDA events, or CPU wall clock) or the 'samples' proxy")
    t.add_argument("--trials", type=int, help="trials of the study in all, those already in the storage included")
    t.add_argument("--workers", type=int, help="worker processes, one a GPU (never two timing on one)")
    t.add_argument("--storage", help="journal file or database URL holding the study (default OUT/study.journal)")
    t.add_argument("--out", help="output folder (default out/tune/CONFIG-STEM)")
    t.add_argument("--device", help="Warp device")
    t.add_argument("--no-progress", action="store_true", help="no progress bar")
    t.set_defaults(func=cmd_tune)


def build_parser() -> argparse.ArgumentParser:
    parser = _Parser(
        prog="hbao-warp",
        description="Horizon-based ambient occlusion in NVIDIA Warp, measured against a ray-traced reference.",
    )
    sub = parser.add_subparsers(dest="command", required=True)
    _add_render(sub)
    s = sub.add_parser("scenes", help="list the built-in procedural scenes")
    s.set_defaults(func=cmd_scenes)
    sw = sub.add_parser("sweep", help="run a parameter sweep described in a TOML file, scored against the reference")
    sw.add_argument("config", help="sweep TOML (see data/sweep_*.toml)")
    sw.add_argument("--out", help="CSV to append rows to (default: next to the config's output setting)")
    sw.add_argument("--device", help="Warp device")
    sw.add_argument("--keep-errors", action="store_true",
                    help="keep the rows of configurations that failed before (default: compute them again)")
    sw.add_argument("--allow-outside-paths", action="store_true",
                    help="let the TOML's output, pareto_png and reference_cache lie outside its folder, the "
                    "current folder and --out's folder")
    sw.set_defaults(func=cmd_sweep)
    _add_tune(sub)
    return parser


# What an OS error means for the user, by errno; the others keep the system's own words.
_OS_ERROR_WORDS = {
    "EEXIST": "a file is where a folder is needed",
    "ENOTDIR": "a file is where a folder is needed",
    "EISDIR": "is a folder, not a file",
    "ENOSPC": "no space left on the device (nothing half-written was kept)",
    "EDQUOT": "disk quota exceeded (nothing half-written was kept)",
    "EROFS": "the file system is read-only",
    "EACCES": "permission denied",
    "EPERM": "operation not permitted",
    "ENOENT": "no such file or folder",
}


def describe_error(exc: BaseException) -> str:
    """One line saying what went wrong: the message of a refused value, the path and the reason of
    an OS error, what ran out for a failed allocation."""
    import errno

    if isinstance(exc, OSError) and exc.errno is not None:
        name = errno.errorcode.get(exc.errno, "")
        words = _OS_ERROR_WORDS.get(name, exc.strerror or str(exc))
        where = " -> ".join(str(f) for f in (exc.filename, exc.filename2) if f is not None)
        text = f"{where}: {words}" if where else words
    elif isinstance(exc, MemoryError):
        text = "out of memory" + (f" ({exc})" if str(exc) else "") + "; choose a smaller image or fewer samples"
    else:
        text = str(exc) or type(exc).__name__
    return " ".join(text.split())


def _is_allocation_failure(exc: BaseException) -> bool:
    """Warp reports a failed device allocation as a RuntimeError naming the bytes."""
    return isinstance(exc, RuntimeError) and "allocate" in str(exc).lower()


def _warning_line(message, category, filename, lineno, file=None, line=None) -> None:
    """A warning (a cache entry set aside, a CSV line skipped) as one line of stderr."""
    print(f"hbao-warp: warning: {' '.join(str(message).split())}", file=sys.stderr)


def main(argv=None) -> int:
    """Run the command; every failure ends in one line on stderr: exit 2 for what the user can
    change (a value, a path, a full disk, too little memory), 1 for a bug in the toolkit."""
    parser = build_parser()
    args = parser.parse_args(argv)
    from ._device import init_warp

    try:
        with warnings.catch_warnings():
            warnings.showwarning = _warning_line
            init_warp()
            return args.func(args)
    except BrokenPipeError:
        # The reader of stdout went away (`hbao-warp render | head`): each stage's files are written
        # before it prints, so end quietly, with stdout sent nowhere so that the interpreter's
        # final flush does not fail too.
        os.dup2(os.open(os.devnull, os.O_WRONLY), sys.stdout.fileno())
        return 1
    except KeyboardInterrupt:
        print("hbao-warp: interrupted (every file written so far is complete)", file=sys.stderr)
        return 130
    except (ValueError, ImportError, OSError, MemoryError) as exc:
        print(f"hbao-warp: error: {describe_error(exc)}", file=sys.stderr)
        return 2
    except Exception as exc:
        if _is_allocation_failure(exc):
            print(f"hbao-warp: error: out of memory: {describe_error(exc)}; choose a smaller image", file=sys.stderr)
            return 2
        print(f"hbao-warp: internal error: {type(exc).__name__}: {describe_error(exc)} (a bug in hbao-warp: "
              f"please report it with the command line that gave it)", file=sys.stderr)
        return 1


if __name__ == "__main__":
    sys.exit(main())
