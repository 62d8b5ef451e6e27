"""The kernel family against images saved from the hand-written kernels it replaced, and the
estimator protocol's checks."""

from pathlib import Path

import numpy as np
import pytest
import warp as wp

import hbao_warp as hw
from hbao_warp.ao import Estimator, gtao, make_kernel, register_estimator
from hbao_warp.ao.estimators import BUILTIN
from hbao_warp.scene import builtin_camera

BEFORE = Path(__file__).parent / "data" / "estimators_before.npz"

# The cases the saved images were made with (6 directions x 5 steps, seed 3).
CASES = {
    "horizon": dict(estimator="hbao", formulation="horizon", angle_bias=10.0),
    "horizon_depth_normals": dict(estimator="hbao", formulation="horizon", normals="depth", angle_bias=0.0,
                                  attenuation="linear"),
    "horizon_nojitter": dict(estimator="hbao", formulation="horizon", jitter=False, contrast=1.5),
    "split": dict(estimator="hbao", formulation="split", normal_rays=2),
    "split_nojitter": dict(estimator="hbao", formulation="split", jitter=False),
    "gtao": dict(estimator="gtao"),
    "gtao_ramp_bounce": dict(estimator="gtao", falloff_range=0.6, multibounce_albedo=0.5),
    "bitmask": dict(estimator="bitmask"),
    "bitmask_uniform": dict(estimator="bitmask", sector_weighting="uniform", sectors=12, thickness=0.3),
    "ssao_so": dict(estimator="ssao_so", attenuation="none"),
}
SIZES = {"courtyard": (48, 36), "room": (40, 30)}


@pytest.fixture(scope="module")
def gbuffers():
    return {name: hw.rasterize(hw.builtin_scene(name), builtin_camera(name, *size), device="cpu")
            for name, size in SIZES.items()}


@pytest.mark.parametrize("scene", sorted(SIZES))
def test_every_estimator_is_bit_identical_to_the_kernels_it_replaced(gbuffers, scene):
    before = np.load(BEFORE)
    gb = gbuffers[scene]
    for name, kw in CASES.items():
        # The kernels replaced ran at the angle bias then the default, 10 degrees.
        settings = {"angle_bias": 10.0, **kw}
        image = hw.hbao_raw(gb, hw.HBAOParams(directions=6, steps=5, seed=3, **settings), device="cpu").numpy()
        np.testing.assert_array_equal(image, before[f"{scene}/{name}"], err_msg=f"{scene}/{name}")
    _, bent = gtao(gb, hw.HBAOParams(directions=6, steps=5, seed=3, estimator="gtao"), device="cpu")
    np.testing.assert_array_equal(bent.numpy(), before[f"{scene}/gtao_bent"], err_msg=f"{scene}/gtao_bent")


# ---------------------------------------------------------------------------------------------
# A user's estimator through the same factory
# ---------------------------------------------------------------------------------------------
from hbao_warp.ao.device import AOConstants, Pixel  # noqa: E402
from hbao_warp.ao.estimators import HorizonSlice, horizon_begin, horizon_end, horizon_finish, horizon_start  # noqa: E402


@wp.func
def copied_sample(s: HorizonSlice, pixel: Pixel, c: AOConstants, q: wp.vec3, h: wp.vec3, r: float, offset: float,
                  side: int) -> HorizonSlice:
    sin_s = h[2] / r
    if sin_s > s.sin_h:
        x = r / c.radius
        weight = 1.0 - x * x
        if c.attenuation == 0:
            weight = 1.0
        s.occlusion += weight * (sin_s - s.sin_h)
        s.sin_h = sin_s
    return s


@wp.func
def nan_finish(total: float, pixel: Pixel, c: AOConstants) -> float:
    return wp.sqrt(-1.0 - total)


@wp.func
def wrong_sample(s: HorizonSlice, pixel: Pixel, c: AOConstants, q: wp.vec3, h: wp.vec3, r: float, offset: float,
                 side: int) -> HorizonSlice:
    s.occlusion += h  # a vec3 into a float: does not compile
    return s


def user_estimator(name, **changes):
    parts = dict(weighting="uniform", start=horizon_start, begin_slice=horizon_begin, sample=copied_sample,
                 end_slice=horizon_end, finish=horizon_finish)
    parts.update(changes)
    return register_estimator(Estimator(name, **parts))


def test_a_users_estimator_runs_through_the_same_harness(gbuffers):
    """A user's copy of "horizon" (quadratic falloff written out) gives the built-in's image bit for
    bit, is scored against the reference of its weighting, and is a name HBAOParams accepts."""
    user_estimator("my_horizon")
    gb = gbuffers["courtyard"]
    params = hw.HBAOParams(directions=6, steps=5, seed=3, angle_bias=10.0)
    builtin = hw.hbao_raw(gb, params, device="cpu").numpy()
    mine = hw.hbao_raw(gb, params.replace(estimator="my_horizon"), device="cpu").numpy()
    np.testing.assert_array_equal(mine, builtin)
    assert builtin.min() < 0.9  # the courtyard occludes: the comparison is not between two blank images
    from hbao_warp.params import reference_settings

    assert reference_settings("my_horizon", params) == {"weighting": "uniform", "attenuation": "quadratic"}


def test_a_broken_estimator_is_named_with_its_problem(gbuffers):
    gb = gbuffers["courtyard"]
    with pytest.raises(ValueError, match="'no_weight' declares no weighting"):
        Estimator("no_weight", start=horizon_start, begin_slice=horizon_begin, sample=copied_sample,
                  end_slice=horizon_end, finish=horizon_finish)
    with pytest.raises(ValueError, match="'half_done': sample must be a @wp.func, got missing"):
        Estimator("half_done", weighting="cosine", start=horizon_start, begin_slice=horizon_begin,
                  end_slice=horizon_end, finish=horizon_finish)
    with pytest.raises(ValueError, match="'no_sides': sides must be 1 or 2"):
        user_estimator("no_sides", sides=3)
    user_estimator("nan_horizon", finish=nan_finish)
    with pytest.raises(ValueError, match="estimator 'nan_horizon' returned .* non-finite values"):
        hw.hbao_raw(gb, hw.HBAOParams(estimator="nan_horizon"), device="cpu")
    user_estimator("wrong_types", sample=wrong_sample)
    with pytest.raises(ValueError, match="estimator 'wrong_types' does not compile"):
        hw.hbao_raw(gb, hw.HBAOParams(estimator="wrong_types"), device="cpu")
    with pytest.raises(ValueError, match="built-in"):
        register_estimator(Estimator("gtao", weighting="cosine", start=horizon_start, begin_slice=horizon_begin,
                                     sample=copied_sample, end_slice=horizon_end, finish=horizon_finish))
    with pytest.raises(ValueError, match="estimator must be one of"):
        hw.HBAOParams(estimator="never_registered")


def test_the_image_diagonal_caps_the_radius_for_every_estimator(gbuffers):
    """A radius far beyond the image projects past its diagonal; capped there, every estimator
    still steps on the image and finds the courtyard's occlusion (uncapped, every step left the
    image and the baselines returned a blank A = 1)."""
    gb = gbuffers["courtyard"]
    for estimator, kw in (("hbao", {}), ("hbao", {"formulation": "split"}), ("gtao", {}), ("bitmask", {}),
                          ("ssao_so", {})):
        image = hw.hbao_raw(gb, hw.HBAOParams(estimator=estimator, radius=1e30, **kw), device="cpu").numpy()
        covered = gb.mask.numpy().astype(bool)
        assert np.isfinite(image).all()
        assert image[covered].mean() < 0.97, (estimator, kw)


def test_the_generated_floor_reads_what_its_kernel_reads(gbuffers):
    """Each screen-marching estimator's floor sums the centre's depth and normal and every texel
    its kernel's steps land on, at the same positions: two-sided slices read twice the texels of
    one-sided ones of the same step, and every floor changes when a texel they read changes."""
    from hbao_warp.ao.estimators import BUILTIN
    from hbao_warp.ao.kernels import ao_constants, gbuffer_view, launch_ao

    gb = gbuffers["courtyard"]
    params = hw.HBAOParams(directions=4, steps=3, jitter=False, radius=2.0)
    view = gbuffer_view(gb.depth, gb.normal, gb.mask)
    c = ao_constants(params, gb.depth.shape, gb.intrinsics, 2.0)
    sums = {}
    for name in ("horizon", "gtao", "bitmask", "ssao_so"):
        out = wp.empty(gb.depth.shape, dtype=float, device="cpu")
        launch_ao(make_kernel(BUILTIN[name], floor=True), view, c, out, "cpu")
        sums[name] = out.numpy()
    covered = gb.mask.numpy().astype(bool)
    depth = gb.depth.numpy()
    centre = depth + gb.normal.numpy().sum(axis=2)
    for name, total in sums.items():
        assert np.all(total[covered] >= centre[covered] - 1e-4), name
        assert np.all(total[~covered] == 0.0), name
    # horizon and ssao_so read the same texels (one side, screen angles 2 pi k / Nd).
    np.testing.assert_array_equal(sums["horizon"], sums["ssao_so"])
    # gtao and bitmask march the same slices on both sides.
    np.testing.assert_allclose(sums["gtao"], sums["bitmask"], rtol=1e-6)
    assert (sums["gtao"][covered] - centre[covered]).mean() > 1.5 * (sums["horizon"][covered] - centre[covered]).mean()


def test_importing_the_package_loads_no_plotting_or_optional_library():
    """``import hbao_warp`` loads matplotlib, ipywidgets and optuna only when a figure, the explorer
    or a study asks for them; the public API fits on a page."""
    import subprocess
    import sys

    heavy = ("matplotlib", "ipywidgets", "optuna", "trimesh", "OpenEXR", "skimage")
    code = f"import sys, hbao_warp; print([m for m in {heavy!r} if m in sys.modules]); print(len(hbao_warp.__all__))"
    run = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True)
    loaded, count = run.stdout.split("\n")[:2]
    assert loaded == "[]", loaded
    assert 20 <= int(count) <= 36
    assert set(hw.__all__) <= set(dir(hw)) | {"figures", "explore"}
    assert callable(hw.explore) and hasattr(hw.figures, "pareto_plot")


def package_imports() -> dict[str, set[str]]:
    """``{module: the package's modules it imports}`` for every module of hbao_warp, read from its
    source (imports inside functions included): ``from .x import name`` is an edge to ``x`` and,
    where ``name`` is a module, to that module instead."""
    import ast

    root = Path(hw.__file__).parent
    modules = {}
    for path in root.rglob("*.py"):
        parts = path.relative_to(root.parent).with_suffix("").parts
        modules[".".join(parts[:-1] if parts[-1] == "__init__" else parts)] = path
    graph = {name: set() for name in modules}
    for name, path in modules.items():
        package = name if path.name == "__init__.py" else name.rpartition(".")[0]
        for node in ast.walk(ast.parse(path.read_text())):
            if isinstance(node, ast.ImportFrom):
                base = node.module or ""
                if node.level:
                    head = package.split(".")[: len(package.split(".")) - node.level + 1]
                    base = ".".join(head + ([node.module] if node.module else []))
                found = [f"{base}.{alias.name}" for alias in node.names if f"{base}.{alias.name}" in modules]
                targets = found or [base]
            elif isinstance(node, ast.Import):
                targets = [alias.name for alias in node.names]
            else:
                continue
            graph[name] |= {t for t in targets if t in modules and t != name}
    return graph


def test_the_package_has_no_import_loop():
    """No module of hbao_warp imports, directly or through others, a module that imports it back
    (the stages build on each other in one direction: scene -> camera -> raster -> ao -> blur ...)."""
    graph = package_imports()
    assert graph["hbao_warp.camera"] == set() and "hbao_warp.camera" in graph["hbao_warp.scene"]
    state = {}

    def visit(name, path):
        state[name] = "open"
        for target in sorted(graph[name]):
            assert state.get(target) != "open", " -> ".join(path + [target])
            if target not in state:
                visit(target, path + [target])
        state[name] = "done"

    for name in sorted(graph):
        if name not in state:
            visit(name, [name])


@pytest.mark.parametrize("scale", [1e-12, 1.0, 1e12])
def test_normals_from_depth_hold_far_from_unit_scale(scale):
    """A tilted open plane at depth ``3 * scale`` through an external G-buffer: with normals from
    depth, both formulations give A = 1 at every scale (the differences' cross product would
    under- or overflow in float32 at 1e+-12)."""
    from test_ao import planes_gbuffer

    gb, points = planes_gbuffer(40, 30, [((0.3, 0.2, 1.0), (0.0, 0.0, -3.0), None)])
    depth = gb.depth.numpy() * np.float32(scale)
    scaled = hw.GBuffer.from_arrays(depth, gb.normal.numpy(), gb.mask.numpy(), intrinsics=gb.intrinsics)
    covered = scaled.mask.numpy().astype(bool)
    for formulation in ("horizon", "split"):
        params = hw.HBAOParams(normals="depth", formulation=formulation, radius=0.5 * scale, angle_bias=0.0,
                               directions=6, steps=6)
        a = hw.hbao_raw(scaled, params, device="cpu").numpy()
        assert a[covered].mean() > 0.999, (formulation, scale, a[covered].mean())
