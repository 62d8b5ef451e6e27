"""hbao-warp: screen-space ambient occlusion in NVIDIA Warp, measured against ray-traced ground truth.

The pipeline, one stage a module: ``scene`` -> ``camera`` -> ``raster`` (G-buffer) -> ``ao`` (every
estimator, one kernel family) -> ``blur`` -> ``composite``; beside it ``reference`` (the ray-traced
ground truth), ``metrics`` (scores against it) and ``sweep`` (time against accuracy). ``render``
runs a whole frame in one call; ``cli`` is the ``hbao-warp`` command.

The figures and the interactive explorer import matplotlib and ipywidgets, so they load when first
used: ``hbao_warp.figures``, ``hbao_warp.explore``.
"""

from .ao import AOPlan, AOResult, Estimator, hbao_raw, register_estimator
from .ao.temporal import TemporalAO
from .blur import bilateral_blur
from .camera import Camera
from .composite import composite
from .config import load_config
from .io import read_exr, write_exr, write_png
from .metrics import compare
from .params import HBAOParams
from .pipeline import Frame, RenderResult, hbao, render
from .raster import GBuffer, rasterize
from .reference import reference_ao
from .scene import Scene, builtin_camera, builtin_scene, camera_orbit, load_scene
from .oracles import oracle_ladder
from .sweep import decompose_error, pareto, sweep
from .tune import tune

__version__ = "0.1.0"

__all__ = [
    # the pipeline
    "Scene", "load_scene", "builtin_scene", "builtin_camera", "Camera", "camera_orbit", "GBuffer", "rasterize", "HBAOParams",
    "hbao", "hbao_raw", "AOResult", "AOPlan", "TemporalAO", "bilateral_blur", "composite", "render", "Frame",
    "RenderResult",
    # ground truth, scores, studies
    "reference_ao", "compare", "sweep", "pareto", "decompose_error", "oracle_ladder", "tune",
    # your own estimator
    "Estimator", "register_estimator",
    # files
    "load_config", "read_exr", "write_exr", "write_png",
    # loaded when used
    "figures", "explore",
]


def __getattr__(name):
    # matplotlib and ipywidgets only when a figure or the explorer is asked for.
    import importlib

    if name == "figures":
        return importlib.import_module(".figures", __name__)
    if name == "explore":
        return importlib.import_module(".explorer", __name__).explore
    raise AttributeError(f"module 'hbao_warp' has no attribute {name!r}")
