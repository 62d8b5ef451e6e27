"""The command line refuses bad input with one line on stderr and exit status 2, never a traceback."""

import os
import subprocess
import sys
from pathlib import Path

import pytest
import trimesh

import hbao_warp as hw
from hbao_warp.scene import camera_looking_at
from hbao_warp.cli import _scene_camera_params, build_parser, main

ROOT = Path(__file__).resolve().parent.parent

# (arguments after `render`, words the message must contain: the parameter and its range)
BAD_RENDER = [
    (["--directions", "0"], ["directions", "[1, 256]", "got 0"]),
    (["--steps", "-1"], ["steps", "[1, 256]", "got -1"]),
    (["--radius", "0"], ["radius must be a positive number, got 0.0"]),
    (["--radius", "nan"], ["radius must be a positive number, got nan"]),
    (["--radius=-inf"], ["radius must be a positive number, got -inf"]),  # "-inf" alone reads as an option
    (["--radius", "1e39"], ["radius must be a positive number (at most 3.4e+38, the largest float32), got 1e+39"]),
    (["--radius-fraction", "0"], ["--radius-fraction must be a positive number"]),
    (["--angle-bias", "90"], ["angle_bias must be a number in [0, 60], got 90.0"]),
    (["--formulation", "split", "--normal-rays", "65"], ["normal_rays", "[0, 64]"]),
    (["--contrast", "17"], ["contrast must be a number in (0, 16]"]),
    (["--blur-radius", "-1"], ["blur_radius", "[0, 32]"]),
    (["--seed", "-5"], ["seed", "[0, 2147483647]"]),
    (["--device", "cuda:7"], ["device='cuda:7' is not available; this machine has", "'cpu' (the CPU)"]),
    (["--width", "0"], ["width", ">= 1", "got 0"]),
    (["--height", "-3"], ["height", ">= 1", "got -3"]),
    (["--fov", "0"], ["fov_y", "(0, 180)", "got 0.0"]),
    (["--fov", "180"], ["fov_y", "(0, 180)"]),
    (["--scene", "nowhere"], ["unknown builtin scene 'nowhere'", "courtyard"]),
    (["--scene", "my_mesh.ply"], ["--scene takes a built-in scene name", "'my_mesh.ply'", "as the MESH argument"]),
    (["--config", "missing.toml"], ["missing.toml", "does not exist"]),
    (["--reference", "0"], ["--reference", "rays a pixel", "[1, 65536]", "got 0"]),
    (["--reference-cache", "refs"], ["--reference-cache", "give --reference RAYS too"]),
    (["--guard-band", "-1"], ["guard_band", "[0, 16384]", "got -1"]),
    (["--guard-band", "1.5"], ["guard_band", "[0, 1]", "got 1.5"]),
    (["--layers", "9"], ["layers", "[1, 8]", "got 9"]),
    (["--estimator", "horizon_layers"], ["estimator 'horizon_layers' reads depth layers", "[2, 8]", "got 1"]),
    (["--estimator", "bitmask_layers", "--layers", "2", "--thickness", "0"], ["thickness must be a positive number"]),
    (["--estimator", "horizon_layers", "--layers", "2", "--sectors", "8"],
     ["--sectors does not apply to --estimator horizon_layers"]),
    (["--estimator", "gtao", "--falloff-range", "0"], ["falloff_range must be a number in (0, 1], got 0.0"]),
    # A flag the chosen estimator does not read is refused by name, not silently ignored.
    (["--estimator", "gtao", "--formulation", "split"], ["--formulation does not apply to --estimator gtao",
                                                         "only hbao reads it"]),
    (["--estimator", "bitmask", "--attenuation", "linear"], ["--attenuation does not apply to --estimator bitmask"]),
    (["--estimator", "ssao_so", "--fast-math"], ["--fast-math does not apply to --estimator ssao_so"]),
    (["--estimator", "gtao", "--sectors", "8"], ["--sectors does not apply to --estimator gtao", "only bitmask"]),
    (["--thickness", "0.1"], ["--thickness does not apply to --estimator hbao",
                              "only bitmask, bitmask_layers and horizon_layers read it"]),
    (["--multibounce-albedo", "0.5"], ["--multibounce-albedo does not apply to --estimator hbao", "only gtao"]),
    (["--normal-rays", "2"], ["--normal-rays does not apply to --formulation horizon", "only split reads it"]),
    (["--eye", "0,1,5"], ["--eye and --target go together"]),
    (["--target", "0,0,0"], ["--eye and --target go together"]),
    (["--view", "1,0,0", "--eye", "0,1,5", "--target", "0,0,0"], ["--view", "--eye and --target, not both"]),
    (["--view", "0,0,0"], ["--view must be a non-zero direction"]),
    (["--up", "0,0,1"], ["--up on the built-in scene 'courtyard' needs --view or --eye and --target"]),
    (["--eye", "1,1,1", "--target", "1,1,1"], ["eye and target must differ"]),
    (["--scene", "room", "--config", "data/room.toml"], ["one of a MESH path, --scene or --config"]),
]


def error_lines(text):
    """The non-empty lines of stderr. The CLI keeps Warp's native no-driver notice off stderr,
    so an error is exactly one line here too."""
    return [line for line in text.splitlines() if line.strip()]


@pytest.mark.parametrize("args,words", BAD_RENDER, ids=[" ".join(a) for a, _ in BAD_RENDER])
def test_bad_render_arguments_exit_2_with_one_line(args, words, tmp_path, capsys, monkeypatch):
    monkeypatch.chdir(tmp_path)
    out = tmp_path / "out"
    # The case's own flags come last, so they override these small defaults (argparse keeps the last).
    code = main(["render", "--width", "8", "--height", "6", "--device", "cpu", *args, "--out", str(out)])
    captured = capsys.readouterr()
    assert code == 2
    lines = error_lines(captured.err)
    assert len(lines) == 1, captured.err
    assert lines[0].startswith("hbao-warp: error: ")
    for word in words:
        assert word in lines[0], (word, lines[0])
    assert "Traceback" not in captured.err
    assert not out.exists()  # refused before anything is written


def test_missing_or_unreadable_mesh_file_exits_2(tmp_path, capsys):
    for path, words in ((tmp_path / "no_such_mesh.obj", ["no_such_mesh.obj", "does not exist"]),
                        (tmp_path, ["is not a file"])):
        code = main(["render", str(path), "--out", str(tmp_path / "out")])
        err = capsys.readouterr().err
        assert code == 2 and len(error_lines(err)) == 1 and "Traceback" not in err
        assert all(w in err for w in words), err


def test_a_mesh_file_with_bad_resolution_is_refused_before_framing(tmp_path, capsys):
    """Camera.frame divides by the resolution: 0 must be refused, not become a ZeroDivisionError."""
    mesh = tmp_path / "tri.obj"
    mesh.write_text("v 0 0 0\nv 1 0 0\nv 0 1 0\nf 1 2 3\n")
    for flag in ("--width", "--height"):
        code = main(["render", str(mesh), flag, "0", "--out", str(tmp_path / "out")])
        err = capsys.readouterr().err
        assert code == 2 and error_lines(err) == [f"hbao-warp: error: {flag[2:]} must be an integer >= 1, got 0"]


def camera_of(*argv):
    return _scene_camera_params(build_parser().parse_args(["render", *argv]))[1]


def test_render_camera_flags_build_the_camera_they_name(tmp_path):
    from hbao_warp.camera import Camera
    from hbao_warp.config import DEFAULT_WIDTH, load_config, scene_from_config

    room = hw.builtin_scene("room")
    # A built-in keeps its own view and field of view (the room's is 70 degrees, not the mesh default of 40).
    assert camera_of("--scene", "room", "--width", "48", "--height", "36") == hw.builtin_camera("room", 48, 36)
    assert hw.builtin_camera("room", 48, 36).fov_y == 70.0
    assert camera_of("--scene", "room", "--fov", "55").fov_y == 55.0
    assert camera_of("--scene", "room", "--view", "1,0.5,2") == Camera.frame(room, 800, 600, direction=(1, 0.5, 2))
    assert camera_of("--scene", "room", "--eye=-1,1.5,2", "--target", "0,1,0", "--fov", "60") == \
        camera_looking_at(room, (-1, 1.5, 2), (0, 1, 0), 800, 600, fov_y=60.0)
    tilted = camera_of("--scene", "room", "--eye", "0,1.5,2", "--target", "0,1,0", "--up", "1,1,0")
    assert tilted == camera_looking_at(room, (0, 1.5, 2), (0, 1, 0), 800, 600, fov_y=40.0, up=(1, 1, 0))
    # A mesh is framed, from --view if given.
    mesh = tmp_path / "tri.obj"
    mesh.write_text("v 0 0 0\nv 1 0 0\nv 0 1 0\nf 1 2 3\n")
    tri = hw.load_scene(mesh)
    assert camera_of(str(mesh), "--width", "64", "--height", "48") == Camera.frame(tri, 64, 48)
    assert camera_of(str(mesh), "--view", "0,0,1") == Camera.frame(tri, 800, 600, direction=(0, 0, 1))
    # Flags override a description's camera: --view replaces its eye and target, --width its width.
    knot = hw.builtin_scene("knot")
    trimesh.Trimesh(knot.vertices, knot.faces, process=False).export(tmp_path / "knot.ply")
    config = tmp_path / "knot.toml"
    config.write_text('[scene]\nmesh = "knot.ply"\n[camera]\nwidth = 512\nheight = 512\nfov_y = 39.3\n'
                      'eye = [0.5, 3.0, -2.0]\ntarget = [0.1, 0.3, 0.0]\n')
    framed = camera_of("--config", str(config), "--view", "-0.3,0.35,-1", "--width", "32")
    assert framed == Camera.frame(hw.load_scene(tmp_path / "knot.ply"), 32, 512, direction=(-0.3, 0.35, -1),
                                  fov_y=39.3)
    # A description without a size renders at its own default, as a sweep of it does.
    bare = tmp_path / "bare.toml"
    bare.write_text('[scene]\nbuiltin = "room"\n')
    assert camera_of("--config", str(bare)) == scene_from_config(load_config(bare), tmp_path)[1]
    assert camera_of("--config", str(bare)).width == DEFAULT_WIDTH


@pytest.mark.parametrize("args,what", [
    (["render", "--eye", "1,2"], "argument --eye: expected three finite numbers X,Y,Z, got '1,2'"),
    (["render", "--view", "-0.3"], "argument --view: expected three finite numbers X,Y,Z, got '-0.3'"),
    (["render", "--view", "1,nan,0"], "argument --view: expected three finite numbers X,Y,Z, got '1,nan,0'"),
    (["render", "--formulation", "foo"], "argument --formulation: invalid choice: 'foo'"),
    (["render", "--attenuation", "cubic"], "argument --attenuation: invalid choice: 'cubic'"),
    (["render", "--directions", "two"], "argument --directions: invalid int value: 'two'"),
    (["render", "--radius", "big"], "argument --radius: invalid float value: 'big'"),
    (["render", "--guard-band", "wide"],
     "argument --guard-band: expected pixels (an integer) or a fraction (e.g. 0.1), got 'wide'"),
    (["paint"], "invalid choice: 'paint'"),
    ([], "the following arguments are required: command"),
])
def test_argparse_errors_exit_2_with_one_line(args, what, capsys):
    """A flag argparse refuses is one line that points to --help, without the usage block."""
    with pytest.raises(SystemExit) as exc:
        main(args)
    assert exc.value.code == 2
    lines = error_lines(capsys.readouterr().err)
    prog = "hbao-warp render" if args[:1] == ["render"] else "hbao-warp"
    assert len(lines) == 1, lines
    assert lines[0].startswith(f"{prog}: error: ") and what in lines[0], lines
    assert lines[0].endswith(f"; see {prog} --help")


@pytest.mark.parametrize("args,words", [
    (["render", "--radius", "nan"], ["radius must be a positive number", "got nan"]),
    (["render", "--device", "cuda:7", "--width", "4", "--height", "4"], ["device='cuda:7' is not available"]),
    (["render", "no_such_mesh.obj"], ["no_such_mesh.obj", "does not exist"]),
    (["render", "--formulation", "foo"], ["invalid choice: 'foo'"]),
])
def test_module_entry_point_exits_2_with_one_line_and_no_traceback(args, words, tmp_path):
    """One case of each kind in a real process (each costs an interpreter start and Warp's
    import, seconds); the in-process tests above cover every case."""
    env = dict(os.environ, PYTHONPATH=str(ROOT) + os.pathsep + os.environ.get("PYTHONPATH", ""))
    proc = subprocess.run([sys.executable, "-m", "hbao_warp.cli", *args, "--out", str(tmp_path / "out")],
                          capture_output=True, text=True, cwd=tmp_path, env=env, timeout=300)
    assert proc.returncode == 2, proc.stderr
    assert "Traceback" not in proc.stderr
    lines = [line for line in error_lines(proc.stderr) if ": error: " in line]
    assert len(lines) == 1, proc.stderr
    assert all(w in lines[0] for w in words), proc.stderr
    assert len(error_lines(proc.stderr)) == 1, proc.stderr  # argparse's errors too: no usage block
    assert proc.stdout == "" and not (tmp_path / "out").exists()


def test_output_piped_into_a_reader_that_is_gone_ends_without_a_traceback(tmp_path):
    """`hbao-warp render | head`: a reader that closes the pipe early (here `true`, before the
    first line) leaves the files written and no BrokenPipeError traceback."""
    env = dict(os.environ, PYTHONPATH=str(ROOT) + os.pathsep + os.environ.get("PYTHONPATH", ""))
    cmd = (f"set -o pipefail; {sys.executable} -m hbao_warp.cli render --width 8 --height 6 --directions 1 "
           f"--steps 1 --device cpu --out {tmp_path / 'out'} | true; echo rc=$?")
    proc = subprocess.run(["bash", "-c", cmd], capture_output=True, text=True, cwd=tmp_path, env=env, timeout=300)
    assert proc.stdout.strip() == "rc=1", (proc.stdout, proc.stderr)
    assert "Traceback" not in proc.stderr and "BrokenPipe" not in proc.stderr, proc.stderr
    assert (tmp_path / "out" / "courtyard.exr").is_file()


def test_negative_vectors_are_values_not_flags(tmp_path, capsys):
    """--view -0.3,0.35,1 (data/bunny.toml's own kind of direction) and a minus in --eye, --target
    and --up are read as the vectors they are, with or without '='."""
    from hbao_warp.camera import Camera

    room = hw.builtin_scene("room")
    assert camera_of("--scene", "room", "--view", "-0.3,0.35,1") == \
        Camera.frame(room, 800, 600, direction=(-0.3, 0.35, 1.0))
    assert camera_of("--scene", "room", "--view", "-.5,-1,-2") == Camera.frame(room, 800, 600, direction=(-0.5, -1, -2))
    looked = camera_of("--scene", "room", "--eye", "-1,1.5,2", "--target", "-0.5,-0.25,0", "--up", "-0.2,1,0")
    assert looked == camera_looking_at(room, (-1, 1.5, 2), (-0.5, -0.25, 0), 800, 600, up=(-0.2, 1, 0))
    assert camera_of("--scene", "room", "--eye=-1,1.5,2", "--target", "0,1,0") == \
        camera_looking_at(room, (-1, 1.5, 2), (0, 1, 0), 800, 600)
    # End to end: the render frames the scene from there and exits 0.
    out = tmp_path / "out"
    assert main(["render", "--view", "-0.3,0.35,1", "--width", "16", "--height", "12", "--directions", "2",
                 "--steps", "2", "--device", "cpu", "--out", str(out)]) == 0
    assert (out / "courtyard.exr").is_file()
    capsys.readouterr()


@pytest.mark.parametrize("flags, header", [
    ([], "hbao, horizon formulation: 2 directions x 3 steps, blur radius 4"),
    (["--formulation", "split", "--normal-rays", "2"],
     "hbao, split formulation: 2 directions x 3 steps x 2 normal rays, blur radius 4"),
    (["--estimator", "gtao", "--falloff-range", "0.5"],
     "gtao: 2 slices x 3 steps a side, falloff over the last 0.5 of the radius, blur radius 4"),
    (["--estimator", "bitmask", "--sectors", "16", "--radius", "0.8"],
     "bitmask: 2 slices x 3 steps a side, 16 cosine sectors, thickness 0.2, blur radius 4"),
    (["--estimator", "ssao_so", "--no-jitter"], "ssao_so: 2 directions x 3 steps (6 spheres), blur radius 4; no jitter"),
    (["--estimator", "horizon_layers", "--layers", "2", "--guard-band", "4", "--thickness", "0.1"],
     "horizon_layers: 2 directions x 3 steps over 2 depth layers, blur radius 4; guard band 4 px"),
    (["--estimator", "bitmask_layers", "--layers", "3", "--guard-band", "0.25"],
     "bitmask_layers: 2 slices x 3 steps a side over 3 depth layers, 32 cosine sectors, blur radius 4; "
     "guard band 0.25 of the larger side"),
])
def test_render_header_names_the_estimator(flags, header, tmp_path, capsys):
    """The line after the scene's names the estimator that ran, the formulation only for HBAO, and
    the knobs that estimator reads (the bitmask's thickness: 0.25 of the radius by default)."""
    code = main(["render", "--width", "16", "--height", "12", "--directions", "2", "--steps", "3", *flags,
                 "--device", "cpu", "--out", str(tmp_path / "out")])
    assert code == 0
    lines = capsys.readouterr().out.splitlines()
    assert lines[0].startswith("scene courtyard: ") and lines[1] == header, lines[:2]


def test_a_description_whose_mesh_is_missing_names_the_data_variable(tmp_path, monkeypatch, capsys):
    """data/bunny.toml with HBAO_WARP_DATA pointing at a folder without the model: one line that
    names the missing file, the variable, the folder it gave, and what to set."""
    monkeypatch.setenv("HBAO_WARP_DATA", str(tmp_path / "empty"))
    code = main(["render", "--config", str(ROOT / "data" / "bunny.toml"), "--width", "8", "--height", "6",
                 "--device", "cpu", "--out", str(tmp_path / "out")])
    lines = error_lines(capsys.readouterr().err)
    assert code == 2 and len(lines) == 1, lines
    for words in (str(tmp_path / "empty" / "stanford" / "bunny.obj.gz"), "does not exist",
                  f"HBAO_WARP_DATA is {tmp_path / 'empty'}", "set HBAO_WARP_DATA to the folder holding stanford/"):
        assert words in lines[0], (words, lines[0])
    assert not (tmp_path / "out").exists()


def test_printed_paths_are_resolved(tmp_path, monkeypatch, capsys):
    """`--out out/../x` is printed as the absolute folder the files are in."""
    monkeypatch.chdir(tmp_path)
    (tmp_path / "out").mkdir()
    assert main(["render", "--width", "8", "--height", "6", "--directions", "1", "--steps", "1", "--device", "cpu",
                 "--out", "out/../x"]) == 0
    text = capsys.readouterr().out
    written = [line.strip() for line in text.split("wrote:")[1].splitlines() if line.strip()]
    assert written and all(Path(p).is_absolute() and ".." not in p and Path(p).is_file() for p in written)
    assert str(tmp_path / "x" / "courtyard.exr") in written


def test_a_sweep_rerun_says_how_many_rows_it_reused(tmp_path, capsys, monkeypatch):
    """The second run of a sweep computes nothing and says so, with the CSV's resolved path; a
    grid that grew says how many rows were reused and how many computed."""
    monkeypatch.chdir(tmp_path)
    (tmp_path / "cfg").mkdir()
    toml = tmp_path / "cfg" / "tiny.toml"
    body = ('[scene]\nbuiltin = "courtyard"\n[camera]\nwidth = 16\nheight = 12\n[sweep]\ndirections = {}\n'
            'steps = [2]\nrepeats = 3\nwarmup = 0\nreference_samples = 8\noutput = "../out/tiny.csv"\n')
    toml.write_text(body.format("[1, 2]"))
    assert main(["sweep", "cfg/tiny.toml", "--device", "cpu"]) == 0
    first = capsys.readouterr().out
    csv = tmp_path / "out" / "tiny.csv"
    assert "reused" not in first and f"rows in {csv}" in first and ".." not in first.split("rows in")[1]
    assert main(["sweep", "cfg/tiny.toml", "--device", "cpu"]) == 0
    again = capsys.readouterr().out
    assert f"reused 2 rows from {csv}, computed 0; every row came from the CSV" in again
    toml.write_text(body.format("[1, 2, 3]"))
    assert main(["sweep", "cfg/tiny.toml", "--device", "cpu"]) == 0
    grown = capsys.readouterr().out
    assert f"reused 2 rows from {csv}, computed 1\n" in grown
    assert f"wrote {tmp_path / 'out' / 'tiny_pareto.png'}" in grown
