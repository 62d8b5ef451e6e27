"""render() end to end, its saved files read back, and the CLI's render command."""

import io as stdio

import matplotlib.image
import numpy as np
import pytest

import hbao_warp as hw
from hbao_warp.ao import estimate, resolve_ao_radius
from hbao_warp.composite import to_numpy_rgb
from hbao_warp.io import error_preview, read_png, save_gbuffer
from hbao_warp.reference import reference_key
from hbao_warp.scene import camera_looking_at
from hbao_warp.sweep import converged_ao
from hbao_warp.cli import main


def test_render_result_saves_readable_images(tmp_path):
    scene = hw.builtin_scene("courtyard")
    camera = hw.builtin_camera("courtyard", 64, 48)
    params = hw.HBAOParams(directions=4, steps=4, radius=0.5)
    result = hw.render(scene, camera, params, device="cpu")
    mask = result.mask
    assert mask.any() and not mask.all()
    for image in (result.ao_raw, result.ao):
        assert image.shape == (48, 64) and np.all(np.isfinite(image))
        assert image.min() >= 0.0 and image.max() <= 1.0
        assert np.all(image[~mask] == 1.0)  # background is unoccluded, never a magic depth
    # The courtyard has contacts and creases: some pixels are clearly occluded, most are open.
    assert np.mean(result.ao_raw[mask] < 0.8) > 0.02 and np.median(result.ao_raw[mask]) > 0.8
    assert result.composite.shape == (48, 64, 3)
    assert set(result.times_ms) == {"raster", "ao", "blur", "composite"} and result.clock == "cpu-wall"
    assert abs(result.radius - 0.5) < 1e-12

    paths = result.save(tmp_path, prefix="c")
    names = sorted(p.name for p in paths)
    assert names == ["c.exr", "c_ao.png", "c_ao_raw.png", "c_composite.png"]
    exr = hw.read_exr(tmp_path / "c.exr")
    np.testing.assert_array_equal(exr["ao_raw"], result.ao_raw)
    np.testing.assert_array_equal(exr["ao"], result.ao)
    np.testing.assert_array_equal(exr["depth"], result.gbuffer.depth.numpy())
    np.testing.assert_allclose(exr["composite"], result.composite, atol=1e-7)
    png = read_png(tmp_path / "c_ao_raw.png")
    assert png.shape == (48, 64, 3)
    np.testing.assert_allclose(png[..., 0][mask], result.ao_raw[mask], atol=1 / 255 + 1e-6)

    # Without a prefix the files are named after the scene, as `hbao-warp render` names them.
    default = sorted(p.name for p in result.save(tmp_path / "default"))
    assert default == ["courtyard.exr", "courtyard_ao.png", "courtyard_ao_raw.png", "courtyard_composite.png"]

    # Jupyter shows the result inline: raw AO, blurred AO and composite side by side.
    shown = matplotlib.image.imread(stdio.BytesIO(result._repr_png_()), format="png")
    assert shown.shape[:2] == (48, 3 * 64)


def test_cli_render_writes_png_and_exr(tmp_path, capsys):
    out = tmp_path / "render"
    code = main(["render", "--scene", "room", "--width", "48", "--height", "36", "--directions", "2", "--steps", "3",
                 "--formulation", "split", "--device", "cpu", "--out", str(out)])
    assert code == 0
    text = capsys.readouterr().out
    for name in ("room_ao_raw.png", "room_ao.png", "room_composite.png", "room.exr"):
        assert (out / name).is_file() and str(out / name) in text
    for stage in ("raster", "ao", "blur", "composite", "total"):
        assert stage in text
    exr = hw.read_exr(out / "room.exr")
    assert exr["ao"].shape == (36, 48) and np.all((exr["ao"] >= 0) & (exr["ao"] <= 1))
    # Inside the room every pixel is covered.
    assert exr["mask"].all()


def test_cli_render_with_reference_reports_the_error_against_it(tmp_path, capsys):
    """--reference traces the ground truth of the rendered view with the frame's radius and falloff
    (linear here, not the default), writes it, and prints the errors metrics.compare gives."""
    out = tmp_path / "ref"
    code = main(["render", "--scene", "courtyard", "--width", "40", "--height", "30", "--directions", "3",
                 "--steps", "3", "--radius", "0.6", "--attenuation", "linear", "--device", "cpu",
                 "--reference", "24", "--out", str(out)])
    assert code == 0
    text = capsys.readouterr().out
    for name in ("courtyard_reference.png", "courtyard_error.png", "courtyard.exr", "courtyard_ao.png"):
        assert (out / name).is_file() and str(out / name) in text
    exr = hw.read_exr(out / "courtyard.exr")
    mask = exr["mask"] > 0.5
    assert mask.any() and not mask.all()

    camera = hw.builtin_camera("courtyard", 40, 30)
    scene = hw.builtin_scene("courtyard")
    expected = hw.reference_ao(scene, camera, 0.6, attenuation="linear", samples=24,
                               gbuffer=hw.rasterize(scene, camera, device="cpu"), device="cpu")
    np.testing.assert_allclose(exr["reference"], expected.visibility, atol=1e-6)
    np.testing.assert_allclose(exr["reference_stderr"], expected.stderr, atol=1e-6)
    quadratic = hw.reference_ao(scene, camera, 0.6, samples=24, gbuffer=hw.rasterize(scene, camera, device="cpu"),
                                device="cpu")
    assert np.abs(quadratic.visibility - exr["reference"])[mask].max() > 0.01  # the falloff reached it

    for label, channel in (("raw", "ao_raw"), ("blurred", "ao")):
        e = hw.compare(exr[channel], exr["reference"], mask, ref_stderr=exr["reference_stderr"])
        row = next(line.split() for line in text.splitlines() if line.startswith(label + " "))
        assert row[1:4] == [f"{e['rmse']:.4f}", f"{e['rmse_corrected']:.4f}", f"{e['bias']:+.4f}"], (row, e)
        assert e["rmse_corrected"] < e["rmse"]
        assert 0.0 < e["rmse"] < 0.3
    # The error image is blurred AO minus the reference: blue (blue > red) where HBAO is too dark.
    # At 40 pixels wide each pixel is a 10 x 10 block, the colour bar in the strip below.
    err = exr["ao"] - exr["reference"]
    png = read_png(out / "courtyard_error.png")
    k = hw.io.COLORBAR_MIN_WIDTH // 40
    assert png.shape == (30 * k + hw.io.COLORBAR_STRIP_PX, 40 * k, 3)
    np.testing.assert_allclose(png[:30 * k:k, ::k], error_preview(err, mask, hw.io.ERROR_LIMIT), atol=0.5 / 255 + 1e-6)
    dark = mask & (err < -0.05)
    bright = mask & (err > 0.05)
    assert dark.any() and bright.any()
    pixels = png[:30 * k:k, ::k]
    assert np.all(pixels[dark][:, 2] > pixels[dark][:, 0]) and np.all(pixels[bright][:, 0] > pixels[bright][:, 2])


def test_cli_reference_cache_traces_a_view_once(tmp_path, capsys, monkeypatch):
    """--reference-cache: the second render of the same view, with other HBAO parameters, loads
    the reference instead of tracing it; another radius traces anew."""
    from hbao_warp import reference

    cache = tmp_path / "refs"
    args = ["render", "--width", "24", "--height", "18", "--steps", "2", "--device", "cpu", "--reference", "8",
            "--reference-cache", str(cache)]
    assert main([*args, "--directions", "2", "--out", str(tmp_path / "a")]) == 0
    assert len(list(cache.glob("*.npz"))) == 1 and "from the cache" not in capsys.readouterr().out

    def no_tracing(*a, **kw):
        raise AssertionError("traced again")

    monkeypatch.setattr(reference, "reference_ao", no_tracing)
    assert main([*args, "--directions", "4", "--out", str(tmp_path / "b")]) == 0
    assert f"from the cache {cache}" in capsys.readouterr().out
    first, second = (hw.read_exr(tmp_path / d / "courtyard.exr") for d in "ab")
    np.testing.assert_array_equal(first["reference"], second["reference"])
    assert np.abs(first["ao_raw"] - second["ao_raw"]).max() > 1e-3  # another estimate, the same reference
    monkeypatch.undo()
    assert main([*args, "--radius", "0.5", "--out", str(tmp_path / "c")]) == 0
    assert len(list(cache.glob("*.npz"))) == 2


def test_cli_reference_needs_no_optional_extra(tmp_path, capsys, monkeypatch):
    """A base install has no scikit-image: the error table still prints, SSIM as n/a, with how to get it."""
    import builtins

    real_import = builtins.__import__

    def no_skimage(name, *args, **kwargs):
        if name.startswith("skimage"):
            raise ImportError("No module named 'skimage'")
        return real_import(name, *args, **kwargs)

    monkeypatch.setattr(builtins, "__import__", no_skimage)
    code = main(["render", "--width", "24", "--height", "18", "--directions", "2", "--steps", "2", "--device", "cpu",
                 "--reference", "4", "--out", str(tmp_path / "out")])
    assert code == 0
    text = capsys.readouterr().out
    row = next(line.split() for line in text.splitlines() if line.startswith("blurred "))
    assert row[5] == "n/a" and float(row[1]) > 0
    assert "pip install 'hbao-warp[metrics]'" in text and (tmp_path / "out" / "courtyard_error.png").is_file()


def test_cli_reference_of_a_view_with_nothing_in_it(tmp_path, capsys):
    """Looking up into the sky: no covered pixel, nothing to score, every file still written."""
    out = tmp_path / "sky"
    code = main(["render", "--eye", "0,5,0", "--target", "0,9,0.1", "--width", "16", "--height", "12",
                 "--device", "cpu", "--reference", "2", "--out", str(out)])
    assert code == 0
    assert "no covered pixels: nothing to compare" in capsys.readouterr().out
    exr = hw.read_exr(out / "courtyard.exr")
    assert not exr["mask"].any() and np.all(exr["reference"] == 1.0) and np.all(exr["ao"] == 1.0)
    assert (out / "courtyard_error.png").is_file()


def test_the_error_image_carries_its_colour_bar(tmp_path):
    """Under the error pixels: a bar from blue (-limit, too dark) through white (0) to red
    (+limit, too bright), on a white strip; an image wider than the bar's minimum keeps its size."""
    rng = np.random.default_rng(3)
    err = rng.uniform(-0.3, 0.3, (60, 480))
    mask = np.ones(err.shape, bool)
    image = hw.io.error_image(err, mask, 0.25)
    assert image.shape == (60 + hw.io.COLORBAR_STRIP_PX, 480, 3)
    np.testing.assert_array_equal(image[:60], error_preview(err, mask, 0.25))
    strip = image[60:]
    # The bar's row: the strip's most saturated one. Blue at its left end, red at its right end.
    saturation = strip.max(axis=2) - strip.min(axis=2)
    row = strip[int(np.argmax(saturation.sum(axis=1)))]
    coloured = np.flatnonzero(saturation[int(np.argmax(saturation.sum(axis=1)))] > 0.2)
    left, right, middle = row[coloured[0] + 2], row[coloured[-1] - 2], row[(coloured[0] + coloured[-1]) // 2]
    assert left[2] > left[0] + 0.3 and right[0] > right[2] + 0.3
    assert middle.min() > 0.85  # white at 0
    assert coloured[-1] - coloured[0] > 0.6 * 480
    assert strip[:, :5].min() > 0.95  # a white strip, not part of the image
    with pytest.raises(ValueError, match="limit"):
        hw.io.error_image(err, mask, 0.0)


def test_corrected_rmse_against_a_noisy_reference_is_that_against_a_converged_one():
    """RenderResult.compare takes the reference's noise out: at 32 rays a pixel the plain RMSE is
    well above the one against a 1024-ray reference, the corrected one agrees with it."""
    scene = hw.builtin_scene("courtyard")
    camera = hw.builtin_camera("courtyard", 80, 60)
    result = hw.render(scene, camera, hw.HBAOParams(directions=4, steps=4), device="cpu")
    noisy = result.compare(hw.reference_ao(scene, camera, result.radius, samples=32, seed=1, gbuffer=result.gbuffer))
    converged = result.compare(hw.reference_ao(scene, camera, result.radius, samples=1024, seed=2,
                                               gbuffer=result.gbuffer))
    for name in ("ao_raw", "ao"):
        n, c = noisy[name], converged[name]
        assert n["rmse"] > c["rmse_corrected"] + 0.008  # the 32-ray noise (about 0.05 rms) shows: 0.013 here
        assert abs(n["rmse_corrected"] - c["rmse_corrected"]) < 0.003, (name, n, c)
        assert abs(c["rmse"] - c["rmse_corrected"]) < 0.002


def test_render_result_refuses_a_reference_of_another_view(tmp_path):
    scene = hw.builtin_scene("courtyard")
    result = hw.render(scene, hw.builtin_camera("courtyard", 24, 18), hw.HBAOParams(directions=2, steps=2), device="cpu")
    other = hw.reference_ao(scene, hw.builtin_camera("courtyard", 20, 18), 1.0, samples=2, device="cpu")
    for call in (lambda: result.compare(other), lambda: result.save(tmp_path / "x", reference=other)):
        with pytest.raises(ValueError, match=r"reference covers another view \(20x18 .* than this render \(24x18"):
            call()
    assert not (tmp_path / "x").exists()  # refused before anything is written


def test_cli_speed_variant_flags_render_what_the_params_do(tmp_path, capsys):
    """--ao-resolution, --deinterleaved, --fast-math and --no-jitter reach HBAOParams: the EXR is
    render()'s image with those params, and differs from the plain one."""
    scene, camera = hw.builtin_scene("courtyard"), hw.builtin_camera("courtyard", 32, 24)
    base = hw.HBAOParams(directions=3, steps=3)
    cases = [(["--ao-resolution", "half"], {"ao_resolution": "half"}),
             (["--deinterleaved", "--fast-math"], {"deinterleaved": True, "fast_math": True}),
             (["--no-jitter"], {"jitter": False})]
    plain = hw.render(scene, camera, base, device="cpu").ao_raw
    for flags, fields in cases:
        out = tmp_path / flags[0].strip("-")
        code = main(["render", "--width", "32", "--height", "24", "--directions", "3", "--steps", "3", *flags,
                     "--device", "cpu", "--out", str(out)])
        assert code == 0
        expected = hw.render(scene, camera, base.replace(**fields), device="cpu").ao_raw
        raw = hw.read_exr(out / "courtyard.exr")["ao_raw"]
        np.testing.assert_array_equal(raw, expected)
        assert np.abs(raw - plain).max() > 1e-3, flags
    text = capsys.readouterr().out
    assert "; half resolution" in text and "; deinterleaved; fast math" in text and "; no jitter" in text
    assert main(["render", "--deinterleaved", "--formulation", "split", "--device", "cpu",
                 "--out", str(tmp_path / "no")]) == 2
    assert "deinterleaved=True needs formulation 'horizon'" in capsys.readouterr().err


def test_cli_renders_a_mesh_file(tmp_path, capsys):
    """A gzipped binary PLY of the knot (a closed, curved mesh like a scan): the render of the file
    is the render of the same triangles, and the files are named after it."""
    import gzip

    import trimesh

    knot = hw.builtin_scene("knot")
    mesh = tmp_path / "knot_scan.ply.gz"
    mesh.write_bytes(gzip.compress(trimesh.Trimesh(knot.vertices, knot.faces, process=False).export(file_type="ply")))
    out = tmp_path / "scan"
    code = main(["render", str(mesh), "--width", "40", "--height", "40", "--directions", "2", "--steps", "2",
                 "--device", "cpu", "--out", str(out)])
    assert code == 0
    assert "scene knot_scan: 46080 triangles" in capsys.readouterr().out
    exr = hw.read_exr(out / "knot_scan.exr")
    camera = hw.Camera.frame(knot, 40, 40)
    expected = hw.render(knot, camera, hw.HBAOParams(directions=2, steps=2), device="cpu")
    np.testing.assert_array_equal(exr["ao_raw"], expected.ao_raw)
    assert (exr["ao_raw"][exr["mask"] > 0.5] < 0.9).any()  # the strands occlude one another


@pytest.mark.stanford_data
def test_cli_renders_the_stanford_bunny(tmp_path, data_dir, capsys):
    out = tmp_path / "bunny"
    code = main(["render", str(data_dir / "stanford" / "bunny.obj.gz"), "--width", "40", "--height", "40",
                 "--directions", "2", "--steps", "2", "--device", "cpu", "--out", str(out)])
    assert code == 0
    assert "69451 triangles" in capsys.readouterr().out
    assert (out / "bunny.exr").is_file()


def test_frame_reuses_its_buffers_and_matches_render():
    from hbao_warp.pipeline import Frame, time_frame

    scene = hw.builtin_scene("courtyard")
    camera = hw.builtin_camera("courtyard", 40, 30)
    params = hw.HBAOParams(directions=3, steps=3, radius=0.5)
    frame = Frame(scene, camera, params, device="cpu")
    buffers = (frame.raw.ptr, frame.blurred.ptr, frame.image.ptr)
    frame.run()
    assert (frame.raw.ptr, frame.blurred.ptr, frame.image.ptr) == buffers
    result = hw.render(scene, camera, params, device="cpu")
    np.testing.assert_array_equal(frame.raw.numpy(), result.ao_raw)
    np.testing.assert_array_equal(frame.blurred.numpy(), result.ao)
    # The frame fuses the blur's vertical pass with the composite; render() runs them apart.
    np.testing.assert_array_equal(to_numpy_rgb(frame.image), result.composite)
    frame.image.zero_()
    frame.stage_composite()  # the stand-alone pass on the fused pass's blurred image
    np.testing.assert_array_equal(to_numpy_rgb(frame.image), result.composite)
    assert frame.capture() is False  # graphs are a CUDA feature; the CPU keeps launching
    t = time_frame(scene, camera, params, device="cpu", repeats=2, warmup=0)
    assert set(t["stages"]) == {"raster", "ao", "blur", "composite"} and t["clock"] == "cpu-wall"
    assert t["total_ms"] > 0


def test_baseline_estimators_run_through_render_sweep_and_cli(tmp_path, monkeypatch, capsys):
    import sys

    scene = hw.builtin_scene("courtyard")
    camera = hw.builtin_camera("courtyard", 32, 24)
    gtao = hw.render(scene, camera, hw.HBAOParams(estimator="gtao", directions=4, steps=4, radius=0.5), device="cpu")
    direct = estimate(gtao.gbuffer, hw.HBAOParams(directions=4, steps=4), "gtao", radius=0.5, device="cpu")
    np.testing.assert_array_equal(gtao.ao_raw, direct.numpy())
    hbao = hw.render(scene, camera, hw.HBAOParams(directions=4, steps=4, radius=0.5), device="cpu")
    assert not np.array_equal(gtao.ao_raw, hbao.ao_raw)

    # A sweep scores each estimator against the reference of its own weighting.
    sweep_module = sys.modules["hbao_warp.sweep"]
    weightings = []
    real = sweep_module.reference.reference_ao_cached

    def spy(*args, **kwargs):
        weightings.append(kwargs["weighting"])
        return real(*args, **kwargs)

    monkeypatch.setattr(sweep_module.reference, "reference_ao_cached", spy)
    rows = hw.sweep([("courtyard", scene, camera)], {"estimator": ["hbao", "gtao"], "directions": [2], "steps": [2]},
                    tmp_path / "rows.csv", reference_cache=tmp_path / "ref", device="cpu", repeats=3, warmup=0,
                    reference_samples=32, progress=False)
    assert [r["estimator"] for r in rows] == ["hbao", "gtao"]
    assert sorted(weightings) == ["cosine", "uniform"]
    assert all(np.isfinite(r["rmse"]) for r in rows)
    fig = hw.figures.pareto_plot(rows)
    legend = [t.get_text() for t in fig.axes[0].get_legend().get_texts()]
    assert "horizon, blur on" in legend and "gtao, blur on" in legend

    code = main(["render", "--scene", "courtyard", "--estimator", "bitmask", "--width", "24", "--height", "18",
                 "--directions", "2", "--steps", "2", "--device", "cpu", "--out", str(tmp_path / "cli")])
    assert code == 0 and (tmp_path / "cli" / "courtyard.exr").is_file()
    assert main(["render", "--estimator", "bitmask", "--sectors", "40", "--device", "cpu"]) == 2
    assert "sectors must be an integer in [1, 32]" in capsys.readouterr().err


@pytest.mark.parametrize("what", ["scene", "camera"])
def test_a_scene_or_camera_of_another_type_is_named(what):
    """Not a crash inside the rasteriser or the ray tracer: the argument and what it must be."""
    scene = hw.builtin_scene("courtyard")
    camera = hw.builtin_camera("courtyard", 16, 12)
    args = {"scene": scene, "camera": camera} | {what: None}
    message = f"{what} must be a hbao_warp.{what.capitalize()}"
    for call in (lambda: hw.render(args["scene"], args["camera"], device="cpu"),
                 lambda: hw.rasterize(args["scene"], args["camera"], device="cpu"),
                 lambda: hw.reference_ao(args["scene"], args["camera"], 0.5, samples=1, device="cpu"),
                 lambda: reference_key(args["scene"], args["camera"], 0.5)):
        with pytest.raises(ValueError, match=message):
            call()
    gbuffer = hw.rasterize(scene, camera, device="cpu")
    with pytest.raises(ValueError, match=message):  # the G-buffer given, the scene and camera still traced
        hw.reference_ao(args["scene"], args["camera"], 0.5, samples=1, gbuffer=gbuffer, device="cpu")
    if what == "scene":
        for call in (lambda: hw.Camera.frame(None), lambda: camera_looking_at(None, (0, 0, 1), (0, 0, 0)),
                     lambda: hw.camera_orbit(None, camera), lambda: hw.camera_orbit(None, camera, frames=1)):
            with pytest.raises(ValueError, match="scene must be a hbao_warp.Scene"):
                call()


def test_frame_params_and_gbuffer_arguments_of_another_type_are_named(tmp_path):
    scene = hw.builtin_scene("courtyard")
    camera = hw.builtin_camera("courtyard", 16, 12)
    with pytest.raises(ValueError, match="params must be an HBAOParams or None, got str"):
        hw.Frame(scene, camera, "8x8", device="cpu")
    gbuffer = hw.rasterize(scene, camera, device="cpu")
    with pytest.raises(ValueError, match="gbuffer must be a hbao_warp.GBuffer"):
        save_gbuffer(tmp_path, gbuffer)  # the folder first: the arguments swapped
    with pytest.raises(ValueError, match="gbuffer must be a hbao_warp.GBuffer"):
        converged_ao(None, hw.HBAOParams())
    with pytest.raises(ValueError, match="params must be an HBAOParams, got NoneType"):
        resolve_ao_radius(gbuffer, None)
