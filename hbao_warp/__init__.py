"""hbao-warp: screen-space horizon-based ambient occlusion in NVIDIA Warp, measured against ground truth.

The pipeline, one module a stage: ``scene`` -> ``camera`` -> ``raster`` (G-buffer) -> ``ao``
(HBAO, both formulations) -> ``blur`` -> ``composite``; ``reference`` is the ray-traced ground
truth, ``metrics`` scores against it, ``sweep`` trades time for accuracy, ``io`` reads and writes
images and ``cli`` is the ``hbao-warp`` command. ``render`` runs the whole frame in one call.
"""

from ._device import StageTimer, resolve_device, time_gpu
from .ao import AOResult, depth_normals, hbao, hbao_raw, resolve_ao_radius
from .baselines import ESTIMATORS, bent_normals, estimate, gtao, reference_settings, weighting_of
from .blur import bilateral_blur
from .deinterleave import hbao_deinterleaved
from .fast import AOPlan, fp32_rate
from .temporal import TemporalAO, hbao_sequence
from .upsample import hbao_half
from .camera import Camera
from .composite import composite, to_numpy_rgb
from .config import data_dir, load_config, resolve_mesh_path, scene_from_config, validate_config
from .io import (
    ao_preview,
    depth_preview,
    error_preview,
    load_gbuffer_exr,
    normal_preview,
    read_exr,
    read_png,
    save_gbuffer,
    write_exr,
    write_png,
)
from .params import HBAOParams
from .pipeline import Frame, RenderResult, render
from .raster import GBuffer, Rasterizer, rasterize
from .reference import RayTracer, ReferenceResult, reference_ao, reference_ao_cached, reference_ao_embree, reference_key
from .metrics import compare, error_map, flip_error, ssim
from .sweep import converged_ao, decompose_error, load_sweep_config, pareto, read_csv, sweep
from .explore import explore
from . import figures
from .scene import (
    BUILTIN_SCENES,
    DEFAULT_SCENE,
    MESH_EXTENSIONS,
    Scene,
    builtin_camera,
    builtin_scene,
    camera_looking_at,
    camera_orbit,
    load_scene,
    vgroove_scene,
)

__version__ = "0.1.0"
