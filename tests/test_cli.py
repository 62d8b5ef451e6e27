"""The command line refuses bad input with one line on stderr and exit status 2, never a traceback."""

import os
import subprocess
import sys
from pathlib import Path

import pytest

import hbao_warp as hw
from hbao_warp.scene import camera_looking_at
from hbao_warp.cli import _scene_camera_params, build_parser, main

ROOT = Path(__file__).resolve().parent.parent

# (arguments after `render`, words the message must contain: the parameter and its range)
BAD_RENDER = [
    (["--directions", "0"], ["directions", "[1, 256]", "got 0"]),
    (["--steps", "-1"], ["steps", "[1, 256]", "got -1"]),
    (["--radius", "0"], ["radius", "(0.0, 3.4028234663852886e+38]", "got 0.0"]),
    (["--radius", "nan"], ["radius", "finite", "got nan"]),
    (["--radius=-inf"], ["radius", "finite", "got -inf"]),  # "-inf" alone reads as an option
    (["--radius-fraction", "0"], ["--radius-fraction", "> 0"]),
    (["--angle-bias", "90"], ["angle_bias", "[0.0, 60.0]", "got 90.0"]),
    (["--normal-rays", "65"], ["normal_rays", "[0, 64]"]),
    (["--contrast", "17"], ["contrast", "(0.0, 16.0]"]),
    (["--blur-radius", "-1"], ["blur_radius", "[0, 32]"]),
    (["--seed", "-5"], ["seed", "[0, 2147483647]"]),
    (["--device", "cuda:7"], ["device='cuda:7'", "not available", "allowed"]),
    (["--width", "0"], ["width", ">= 1", "got 0"]),
    (["--height", "-3"], ["height", ">= 1", "got -3"]),
    (["--fov", "0"], ["fov_y", "(0, 180)", "got 0.0"]),
    (["--fov", "180"], ["fov_y", "(0, 180)"]),
    (["--scene", "nowhere"], ["unknown builtin scene 'nowhere'", "courtyard"]),
    (["--scene", "my_mesh.ply"], ["--scene takes a built-in scene name", "'my_mesh.ply'", "as the MESH argument"]),
    (["--config", "missing.toml"], ["missing.toml", "does not exist"]),
    (["--reference", "0"], ["--reference", "rays a pixel", "[1, 65536]", "got 0"]),
    (["--reference-cache", "refs"], ["--reference-cache", "give --reference RAYS too"]),
    (["--estimator", "gtao", "--falloff-range", "0"], ["falloff_range", "(0.0, 1.0]", "got 0.0"]),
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


def test_render_camera_flags_build_the_camera_they_name(tmp_path, data_dir):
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
    config = ROOT / "data" / "cornell.toml"
    table = load_config(config)["camera"]
    assert "eye" in table and table["width"] == table["height"] == 512
    box = camera_of("--config", str(config), "--view", "0,0,-1", "--width", "32")
    assert box == Camera.frame(hw.load_scene(data_dir / "scenes" / "cornell_box.obj"), 32, 512,
                               direction=(0, 0, -1), fov_y=table["fov_y"])
    # A description without a size renders at its own default, as a sweep of it does.
    bare = tmp_path / "bare.toml"
    bare.write_text('[scene]\nbuiltin = "room"\n')
    assert camera_of("--config", str(bare)) == scene_from_config(load_config(bare), tmp_path)[1]
    assert camera_of("--config", str(bare)).width == DEFAULT_WIDTH


@pytest.mark.parametrize("args,what", [
    (["render", "--eye", "1,2"], "argument --eye: expected three finite numbers X,Y,Z, got '1,2'"),
    (["render", "--view", "1,nan,0"], "argument --view: expected three finite numbers X,Y,Z, got '1,nan,0'"),
    (["render", "--formulation", "foo"], "argument --formulation: invalid choice: 'foo'"),
    (["render", "--attenuation", "cubic"], "argument --attenuation: invalid choice: 'cubic'"),
    (["render", "--directions", "two"], "argument --directions: invalid int value: 'two'"),
    (["render", "--radius", "big"], "argument --radius: invalid float value: 'big'"),
    (["paint"], "invalid choice: 'paint'"),
    ([], "the following arguments are required: command"),
])
def test_argparse_errors_exit_2_without_traceback(args, what, capsys):
    with pytest.raises(SystemExit) as exc:
        main(args)
    assert exc.value.code == 2
    err = capsys.readouterr().err
    assert "Traceback" not in err
    # argparse prints its usage, then exactly one error line.
    errors = [line for line in err.splitlines() if ": error: " in line]
    assert len(errors) == 1 and what in errors[0], err


@pytest.mark.parametrize("args,words", [
    (["render", "--radius", "nan"], ["radius must be a finite number", "got nan"]),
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
    if "--formulation" not in args:  # argparse adds its usage lines; our own errors are one line
        assert len(error_lines(proc.stderr)) == 1, proc.stderr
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
