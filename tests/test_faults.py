"""Faults of the file system and the machine: every failure is one line and exit 2, nothing is left
half-written, nothing that is not the toolkit's is touched. Each test reproduces one failure that
was found and asserts the behaviour that replaced it."""

import errno
import gzip
import os
import shutil
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from hbao_warp import cli, io, scene as scene_module
from hbao_warp.camera import Camera
from hbao_warp.raster import GBuffer
from hbao_warp.scene import load_scene

ROOT = Path(__file__).resolve().parent.parent
SMALL_RENDER = ["render", "--width", "32", "--height", "24", "--directions", "2", "--steps", "2", "--device", "cpu"]


def one_error_line(err: str) -> str:
    lines = [line for line in err.splitlines() if line.strip()]
    assert len(lines) == 1, err
    assert "Traceback" not in err
    return lines[0]


def leftovers(folder: Path) -> list[str]:
    """Temporary files of the atomic writer left in ``folder``."""
    return sorted(p.name for p in folder.rglob("*.tmp"))


# ------------------------------------------------------------------ 1: one error boundary


def test_out_pointing_at_a_file_is_one_line_exit_2(tmp_path, capsys):
    (tmp_path / "taken").write_text("not a folder")
    assert cli.main([*SMALL_RENDER, "--out", str(tmp_path / "taken")]) == 2
    line = one_error_line(capsys.readouterr().err)
    assert "taken" in line and "a file is where a folder is needed" in line
    assert (tmp_path / "taken").read_text() == "not a folder"


def test_a_reference_cache_at_a_file_fails_before_tracing(tmp_path, capsys, monkeypatch):
    """--reference-cache pointing at a file used to fail only after the whole reference was traced."""
    from hbao_warp import reference

    (tmp_path / "taken").write_text("x")
    traced = []
    monkeypatch.setattr(reference, "reference_ao", lambda *a, **k: traced.append(1))
    code = cli.main([*SMALL_RENDER, "--reference", "4", "--reference-cache", str(tmp_path / "taken"),
                     "--out", str(tmp_path / "o")])
    assert code == 2 and not traced
    assert "a file is where a folder is needed" in one_error_line(capsys.readouterr().err)
    assert (tmp_path / "taken").read_text() == "x"


def test_config_pointing_at_a_folder_is_one_line_exit_2(tmp_path, capsys):
    (tmp_path / "cfg").mkdir()
    assert cli.main([*SMALL_RENDER, "--config", str(tmp_path / "cfg"), "--out", str(tmp_path / "o")]) == 2
    assert "cfg" in one_error_line(capsys.readouterr().err)


def test_near_given_as_a_list_is_refused_by_name(tmp_path, capsys):
    with pytest.raises(ValueError, match=r"near must be a number .* got \[1\]"):
        Camera(near=[1])
    toml = tmp_path / "c.toml"
    toml.write_text('[scene]\nbuiltin = "courtyard"\n[camera]\nnear = [1.0]\n')
    assert cli.main([*SMALL_RENDER, "--config", str(toml), "--out", str(tmp_path / "o")]) == 2
    assert "near must be a number" in one_error_line(capsys.readouterr().err)


def test_an_image_too_large_for_memory_is_refused_before_allocation(tmp_path, capsys):
    code = cli.main(["render", "--width", "100000", "--height", "100000", "--device", "cpu",
                     "--out", str(tmp_path / "o")])
    assert code == 2
    line = one_error_line(capsys.readouterr().err)
    assert "100000x100000" in line and "GiB" in line and "free" in line
    assert not (tmp_path / "o").exists()


def test_an_allocation_failure_is_exit_2_and_a_bug_is_exit_1(tmp_path, capsys, monkeypatch):
    from hbao_warp import pipeline

    def failing(*a, **k):
        raise RuntimeError("Failed to allocate 80000000000 bytes on device 'cpu'")

    monkeypatch.setattr(pipeline, "render", failing)
    assert cli.main([*SMALL_RENDER, "--out", str(tmp_path / "o")]) == 2
    assert "out of memory" in one_error_line(capsys.readouterr().err)

    def buggy(*a, **k):
        raise KeyError("oops")

    monkeypatch.setattr(pipeline, "render", buggy)
    assert cli.main([*SMALL_RENDER, "--out", str(tmp_path / "o")]) == 1
    line = one_error_line(capsys.readouterr().err)
    assert "internal error" in line and "KeyError" in line and "report" in line


def test_a_gzip_bomb_is_refused_at_the_stated_limit(tmp_path, monkeypatch):
    bomb = tmp_path / "bomb.obj.gz"
    with gzip.open(bomb, "wb", compresslevel=9) as f:
        f.write(b"v 0 0 0\nv 1 0 0\nv 0 1 0\nf 1 2 3\n")
        f.write(b"#" * (8 << 20))  # a comment of 8 MiB: 8 KiB packed
    assert bomb.stat().st_size < 64 << 10
    monkeypatch.setattr(scene_module, "MAX_MESH_BYTES", 1 << 20)
    with pytest.raises(ValueError, match=r"unpacks to more than the limit of 1,048,576 bytes \(hbao_warp.scene.MAX_MESH_BYTES\)"):
        load_scene(bomb)
    monkeypatch.setattr(scene_module, "MAX_MESH_BYTES", 16 << 20)
    assert load_scene(bomb).num_triangles == 1


# ------------------------------------------------------------- 2: nothing half-written


def _failing_imsave_after(count, written):
    """matplotlib's imsave that writes ``count`` whole files, then half a file and a full disk."""
    import matplotlib.image

    real = matplotlib.image.imsave

    def imsave(path, *a, **k):
        if len(written) >= count:
            Path(path).write_bytes(b"\x89PNG\r\n\x1a\n half")
            raise OSError(errno.ENOSPC, "No space left on device", str(path))
        written.append(path)
        return real(path, *a, **k)

    return imsave


def test_a_full_disk_at_a_png_leaves_no_partial_file_and_one_line(tmp_path, capsys, monkeypatch):
    """Injected at the write: the second PNG runs out of space half-way."""
    import matplotlib.image

    written = []
    monkeypatch.setattr(matplotlib.image, "imsave", _failing_imsave_after(1, written))
    out = tmp_path / "o"
    assert cli.main([*SMALL_RENDER, "--out", str(out)]) == 2
    line = one_error_line(capsys.readouterr().err)
    assert "courtyard_ao.png" in line and "no space left" in line
    assert sorted(p.name for p in out.iterdir()) == ["courtyard_ao_raw.png"]  # the one finished, nothing else
    assert io.read_png(out / "courtyard_ao_raw.png").shape == (24, 32, 3)


def _tmpfs_runner():
    """``unshare`` that can mount a private tmpfs (root, or unprivileged user namespaces), or None."""
    unshare = shutil.which("unshare")
    if unshare is None or sys.platform != "linux":
        return None
    probe = subprocess.run([unshare, "-rm", "sh", "-c", "mount -t tmpfs -o size=4k tmpfs /mnt 2>/dev/null || "
                            "mount -t tmpfs -o size=4k tmpfs /tmp"], capture_output=True)
    return unshare if probe.returncode == 0 else None


def test_a_full_tmpfs_leaves_only_complete_files_and_one_line(tmp_path, monkeypatch, capsys):
    """A real full disk where a tiny tmpfs can be mounted (a private mount namespace, gone with
    the process); elsewhere the same write fails by injection (the test above)."""
    unshare = _tmpfs_runner()
    if unshare is None:
        # The injected fault covers the same path; here the exact EXR write runs out of space.
        monkeypatch.setattr(io, "atomic_path", _full_disk_atomic_path(io.atomic_path, "courtyard.exr"))
        out = tmp_path / "o"
        assert cli.main([*SMALL_RENDER, "--out", str(out)]) == 2
        assert "no space left" in one_error_line(capsys.readouterr().err)
        assert not (out / "courtyard.exr").exists() and not leftovers(out)
        return
    disk = tmp_path / "disk"
    disk.mkdir()
    env = dict(os.environ, PYTHONPATH=str(ROOT) + os.pathsep + os.environ.get("PYTHONPATH", ""))
    script = (f"mount -t tmpfs -o size=8k tmpfs {disk} && "
              f"{sys.executable} -m hbao_warp.cli {' '.join(SMALL_RENDER)} --out {disk}/o; "
              f"echo rc=$?; for f in {disk}/o/* {disk}/o/.*; do [ -f \"$f\" ] && echo file=$f; done; "
              f"{sys.executable} -c \"import sys; from hbao_warp import io; "
              f"[io.read_png(p) if p.endswith('.png') else io.read_exr(p) for p in sys.argv[1:] "
              f"if not p.endswith('*')]; print('readable')\" {disk}/o/*")
    proc = subprocess.run([unshare, "-rm", "sh", "-c", script], capture_output=True, text=True, env=env,
                          timeout=300)
    assert "rc=2" in proc.stdout, (proc.stdout, proc.stderr)
    line = one_error_line(proc.stderr)
    assert "no space left" in line and str(disk) in line
    files = [x.split("=", 1)[1] for x in proc.stdout.splitlines() if x.startswith("file=")]
    assert files and not any(f.endswith(".tmp") for f in files), proc.stdout  # some fit, none half
    assert "readable" in proc.stdout, proc.stdout


def _full_disk_atomic_path(real, name):
    import contextlib

    @contextlib.contextmanager
    def atomic_path(path):
        with real(path) as tmp:
            yield tmp
            if Path(path).name == name:
                raise OSError(errno.ENOSPC, "No space left on device", str(path))

    return atomic_path


def test_a_read_only_output_folder_is_one_line_exit_2(tmp_path, capsys, monkeypatch):
    import tempfile

    def read_only(*a, dir=None, **k):
        raise OSError(errno.EROFS, "Read-only file system", str(dir))

    monkeypatch.setattr(tempfile, "mkstemp", read_only)
    assert cli.main([*SMALL_RENDER, "--out", str(tmp_path / "ro")]) == 2
    assert "the file system is read-only" in one_error_line(capsys.readouterr().err)


# ------------------------------------------------------------------ 9: the numerical extremes


def _scaled_courtyard(width, size=(32, 24)):
    from dataclasses import replace

    from hbao_warp.scene import builtin_camera, builtin_scene

    base, cam = builtin_scene("courtyard"), builtin_camera("courtyard", *size)
    s = width / base.width
    return base.transformed(scale=s), replace(cam, eye=tuple(np.array(cam.eye) * s),
                                              target=tuple(np.array(cam.target) * s), near=cam.near * s,
                                              far=cam.far * s)


def _ao_and_reference(scene, camera):
    from hbao_warp import pipeline, reference
    from hbao_warp.params import HBAOParams

    r = pipeline.render(scene, camera, HBAOParams(radius=0.25 * scene.width, directions=4, steps=4), device="cpu")
    ref = reference.reference_ao(scene, camera, 0.25 * scene.width, samples=16, gbuffer=r.gbuffer, device="cpu")
    return r.ao_raw, ref.visibility, r.mask


def test_ao_and_reference_do_not_change_with_the_scale_inside_the_supported_range():
    """9: at scale 1e+-12 the courtyard's mean visibility moved from 0.831 to 0.710."""
    from hbao_warp.scene import SCENE_WIDTH_RANGE

    ao1, ref1, mask1 = _ao_and_reference(*_scaled_courtyard(4.0))
    for width in (SCENE_WIDTH_RANGE[0] * 1.01, SCENE_WIDTH_RANGE[1] * 0.99):  # inside, after float32 rounding
        ao, ref, mask = _ao_and_reference(*_scaled_courtyard(width))
        assert np.array_equal(mask, mask1)
        assert np.abs(ao - ao1)[mask].mean() <= 2e-3 and np.abs(ref - ref1)[mask].mean() <= 2e-3, width


@pytest.mark.parametrize("width", [4e-12, 4e12, 4e18])
def test_a_scene_outside_the_supported_scale_is_refused_not_rendered_wrong(width):
    from hbao_warp import pipeline, reference

    scene, camera = _scaled_courtyard(width)
    with pytest.raises(ValueError, match=r"has width .*, outside the supported range \[1e-08, 1e\+09\]"):
        pipeline.render(scene, camera, device="cpu")
    with pytest.raises(ValueError, match="outside the supported range"):
        reference.reference_ao(scene, camera, 0.25 * width, samples=4, device="cpu")


def test_a_mesh_at_scale_1e18_is_exit_2_not_a_blank_image(tmp_path, capsys):
    """9: at 1e18 the image was blank, with exit 0."""
    obj = tmp_path / "huge.obj"
    obj.write_text("v 0 0 0\nv 1e18 0 0\nv 0 1e18 0\nf 1 2 3\n")
    assert cli.main([*SMALL_RENDER, str(obj), "--out", str(tmp_path / "o")]) == 2
    assert "outside the supported range" in one_error_line(capsys.readouterr().err)
    assert not (tmp_path / "o").exists()


# --------------------------------------------------------------------- 10: smaller things


def test_a_fractional_face_index_is_refused(tmp_path):
    ply = tmp_path / "frac.ply"
    ply.write_text("ply\nformat ascii 1.0\nelement vertex 4\nproperty float x\nproperty float y\nproperty float z\n"
                   "element face 2\nproperty list uchar int vertex_indices\nend_header\n"
                   "0 0 0\n1 0 0\n0 1 0\n1 1 0\n3 0 1.5 2\n3 1 3 2\n")
    with pytest.raises(ValueError, match=r"face 0 has indices \[0.0, 1.5, 2.0\]: vertex indices must be whole"):
        load_scene(ply)
    for name, text in (("frac.obj", "v 0 0 0\nv 1 0 0\nv 0 1 0\nf 1 2.5 3\n"),
                       ("frac.off", "OFF\n3 1 0\n0 0 0\n1 0 0\n0 1 0\n3 0 1.5 2\n")):
        (tmp_path / name).write_text(text)
        with pytest.raises(ValueError, match="could not parse mesh file"):
            load_scene(tmp_path / name)


@pytest.mark.parametrize("path", [None, 3, ""])
def test_load_scene_of_no_path_is_a_value_error(path):
    with pytest.raises(ValueError, match="path must be a mesh file path"):
        load_scene(path)


@pytest.mark.parametrize("width", [-1, 0, float("nan"), float("inf"), "2", True])
def test_gbuffer_from_arrays_refuses_a_bad_scene_width(width):
    depth = np.ones((4, 4), dtype=np.float32)
    with pytest.raises(ValueError, match="scene_width must be None or a finite number > 0"):
        GBuffer.from_arrays(depth, np.dstack([np.zeros((4, 4)), np.zeros((4, 4)), np.ones((4, 4))]),
                            intrinsics=(4, 4, 2, 2), scene_width=width, device="cpu")
    assert GBuffer.from_arrays(depth, intrinsics=(4, 4, 2, 2), scene_width=2, device="cpu").scene_width == 2.0


def test_a_truncated_exr_is_one_error_naming_the_path_and_prints_nothing(tmp_path, capfd):
    path = io.write_exr(tmp_path / "a.exr", {"ao": np.linspace(0, 1, 32 * 24, dtype=np.float32).reshape(24, 32)})
    data = path.read_bytes()
    cut = tmp_path / "cut.exr"
    cut.write_bytes(data[: len(data) // 2])
    capfd.readouterr()
    with pytest.raises(ValueError, match=r"'.*cut.exr' is not a readable EXR file \(truncated or damaged\?\)"):
        io.read_exr(cut)
    printed = capfd.readouterr()
    assert printed.out == "" and printed.err == ""


# ------------------------------------------------------------------------------ sweeps

from hbao_warp.sweep import COLUMNS, SweepCSVWarning, SweepLock, _rewrite_without, read_csv, sweep  # noqa: E402

SWEEP_TOML = ('[scene]\nbuiltin = "courtyard"\n[camera]\nwidth = 32\nheight = 24\n'
              '[sweep]\ndirections = [2, 4]\nsteps = [2]\nformulation = ["horizon"]\nrepeats = 3\nwarmup = 0\n'
              'reference_samples = 16\n')
TIMING_COLUMNS = {c for c in COLUMNS if c.startswith("ms_")}


def _courtyard():
    from hbao_warp.scene import builtin_camera, builtin_scene

    return ("courtyard", builtin_scene("courtyard"), builtin_camera("courtyard", 32, 24))


SMALL_SWEEP = dict(device="cpu", repeats=3, warmup=0, reference_samples=16, progress=False)
GRID = {"directions": [2, 4], "steps": [2], "formulation": ["horizon"], "blur": [False]}


def test_error_rows_heal_on_a_rerun_unless_kept(tmp_path, capsys, monkeypatch):
    """3: an error row (a transient failure) counted as done on every rerun; retrying was a TOML key only."""
    monkeypatch.chdir(tmp_path)
    toml = tmp_path / "s.toml"
    toml.write_text(SWEEP_TOML)
    out = tmp_path / "s.csv"
    assert cli.main(["sweep", str(toml), "--device", "cpu", "--out", str(out)]) == 0
    rows = read_csv(out)
    rows[1] = {**rows[1], "error": "OSError: [Errno 28] No space left on device", "rmse": float("nan")}
    _rewrite_without(out, rows)
    capsys.readouterr()
    assert cli.main(["sweep", str(toml), "--device", "cpu", "--out", str(out), "--keep-errors"]) == 0
    assert "(1 failed)" in capsys.readouterr().out
    assert cli.main(["sweep", str(toml), "--device", "cpu", "--out", str(out)]) == 0
    assert "(0 failed)" in capsys.readouterr().out
    healed = read_csv(out)
    assert len(healed) == 2 and not any(r["error"] for r in healed) and healed[0] == rows[0]


@pytest.mark.parametrize("option, words", [
    ("converged_directions = 1000\ndecompose = true", "converged_directions must be an integer in [1, 256], got 1000"),
    ("reference_seed = -1", "reference_seed must be an integer in [0, 2147483647], got -1"),
    ("reference_samples = 1000000000", "reference_samples must be an integer in [1, 65536], got 1000000000"),
    ("reference_stderr = -0.5", "reference_stderr must be a finite number > 0"),
])
def test_a_bad_sweep_option_is_refused_before_the_sweep(tmp_path, capsys, option, words):
    """3 and 6: bad options gave "1 failed" and exit 0, and reference_samples had no bound."""
    toml = tmp_path / "s.toml"
    toml.write_text(SWEEP_TOML.replace("reference_samples = 16\n", "") + option + "\n")
    out = tmp_path / "s.csv"
    assert cli.main(["sweep", str(toml), "--device", "cpu", "--out", str(out)]) == 2
    assert words in one_error_line(capsys.readouterr().err)
    assert not out.exists()


def test_sweep_bounds_total_rays_like_the_reference(tmp_path):
    from hbao_warp.reference import REFERENCE_MAX_RAYS

    big = dict(GRID, resolution=[[4096, 4096]])
    with pytest.raises(ValueError, match=r"reference_samples=16384 rays a pixel at 4096x4096 .*REFERENCE_MAX_RAYS"):
        sweep([_courtyard()], big, tmp_path / "s.csv", **{**SMALL_SWEEP, "reference_samples": 16384})
    assert 16384 * 4096 * 4096 > REFERENCE_MAX_RAYS and not (tmp_path / "s.csv").exists()


@pytest.mark.parametrize("through_symlink", [False, True])
def test_a_file_that_is_not_a_sweep_csv_is_refused_untouched(tmp_path, capsys, through_symlink):
    """4: the refusal came after the file's last line had been cut away."""
    toml = tmp_path / "s.toml"
    toml.write_text(SWEEP_TOML)
    victim = tmp_path / "v.txt"
    victim.write_bytes(b"my notes\nlast line without a newline")
    target = victim
    if through_symlink:
        target = tmp_path / "link.csv"
        target.symlink_to(victim)
    assert cli.main(["sweep", str(toml), "--device", "cpu", "--out", str(target)]) == 2
    assert "has other columns than a sweep writes" in one_error_line(capsys.readouterr().err)
    assert victim.read_bytes() == b"my notes\nlast line without a newline"
    assert not (tmp_path / "v.txt.lock").exists() and not (tmp_path / "link.csv.lock").exists()


def test_a_bad_cache_entry_in_a_sweep_is_traced_again_not_recorded_as_failures(tmp_path):
    """5: one bad entry recorded every configuration as failed, with exit 0, and they stayed failed."""
    from hbao_warp.reference import ReferenceCacheWarning

    out = tmp_path / "s.csv"
    first = sweep([_courtyard()], GRID, out, **SMALL_SWEEP)
    (entry,) = (tmp_path / "reference_cache").glob("*.npz")
    entry.write_bytes(entry.read_bytes()[:100])
    out.unlink()
    with pytest.warns(ReferenceCacheWarning, match=entry.name):
        again = sweep([_courtyard()], GRID, out, **SMALL_SWEEP)
    assert not any(r["error"] for r in again)
    assert [r["rmse"] for r in again] == [r["rmse"] for r in first]


def test_a_second_sweep_on_the_same_csv_is_refused_naming_the_holder(tmp_path):
    """7: two sweeps on one CSV wrote 72 rows for 36 keys."""
    out = tmp_path / "s.csv"
    with SweepLock(out):
        with pytest.raises(ValueError, match=rf"being written by another sweep \(process {os.getpid()} on "):
            sweep([_courtyard()], GRID, out, **SMALL_SWEEP)
    assert not out.exists()
    # A lock file left by a killed sweep holds no lock: the next sweep goes ahead and removes it.
    (tmp_path / "s.csv.lock").write_text("process 999999 on elsewhere\n")
    assert len(sweep([_courtyard()], GRID, out, **SMALL_SWEEP)) == 2
    assert not (tmp_path / "s.csv.lock").exists()


@pytest.mark.parametrize("key, value", [
    ("pareto_png", "../../victim.png"),
    ("output", "../../victim.csv"),
    ("reference_cache", "../../refs"),
    ("pareto_png", "/tmp/victim.png"),
])
def test_sweep_paths_stay_inside_the_sweep_folder(tmp_path, capsys, monkeypatch, key, value):
    """8: pareto_png = "../../victim.png" overwrote an unrelated file."""
    from hbao_warp.sweep import load_sweep_config

    work = tmp_path / "a" / "b"
    work.mkdir(parents=True)
    monkeypatch.chdir(work)
    toml = work / "s.toml"
    toml.write_text(SWEEP_TOML + f'{key} = "{value}"\n')
    victim = tmp_path / "victim.png"
    victim.write_bytes(b"someone else's")
    assert cli.main(["sweep", str(toml), "--device", "cpu"]) == 2
    line = one_error_line(capsys.readouterr().err)
    assert f"[sweep] {key} = {value!r} resolves to" in line and "--allow-outside-paths" in line
    assert victim.read_bytes() == b"someone else's" and sorted(p.name for p in work.iterdir()) == ["s.toml"]
    assert load_sweep_config(toml, allow_outside=True)  # the flag lets it through


def test_a_symlink_in_the_sweep_folder_does_not_lead_a_write_out(tmp_path, capsys, monkeypatch):
    work = tmp_path / "w"
    (work / "out").mkdir(parents=True)
    elsewhere = tmp_path / "elsewhere"
    elsewhere.mkdir()
    (work / "out" / "link").symlink_to(elsewhere)
    monkeypatch.chdir(work)
    toml = work / "s.toml"
    toml.write_text(SWEEP_TOML + 'output = "out/link/s.csv"\n')
    assert cli.main(["sweep", str(toml), "--device", "cpu"]) == 2
    assert "resolves to" in one_error_line(capsys.readouterr().err)
    assert list(elsewhere.iterdir()) == []


def test_read_csv_skips_malformed_lines_naming_file_and_line(tmp_path):
    """10: a garbage line was returned by read_csv, and a bad number named neither file nor line."""
    out = tmp_path / "s.csv"
    rows = sweep([_courtyard()], GRID, out, **SMALL_SWEEP)
    lines = out.read_text().splitlines(keepends=True)
    bad_number = lines[2].replace(f",{rows[1]['directions']},", ",four,", 1)
    assert bad_number != lines[2]
    out.write_text(lines[0] + lines[1] + "garbage, not a row\n" + bad_number)
    with pytest.warns(SweepCSVWarning) as caught:
        assert read_csv(out) == rows[:1]
    messages = [str(w.message) for w in caught]
    assert messages[0] == f"{out}:3: skipped a malformed row (2 fields, not {len(COLUMNS)})"
    assert messages[1] == f"{out}:4: skipped a malformed row (column directions holds 'four', not a number)"
    # The sweep recomputes what the bad lines held, and every key is there once.
    with pytest.warns(SweepCSVWarning):
        again = sweep([_courtyard()], GRID, out, **SMALL_SWEEP)
    assert [r["key"] for r in again] == [r["key"] for r in rows] and again[0] == rows[0]


# ------------------------------------------------------------------------ kill test

KILL_SCRIPT = """
import sys
from hbao_warp.scene import builtin_camera, builtin_scene
from hbao_warp.sweep import sweep
scene = ("courtyard", builtin_scene("courtyard"), builtin_camera("courtyard", 32, 24))
# A sweep of one tiny configuration first (kernels, scores' imports), so that the kill lands in the
# sweep under test, among its writes, not in start-up.
sweep([("warm", scene[1], builtin_camera("courtyard", 4, 3))], {"directions": [1], "steps": [1]},
      sys.argv[1] + ".warm/w.csv", device="cpu", repeats=3, warmup=0, reference_samples=1, progress=False)
print("ready", flush=True)
grid = {"directions": [2, 4, 8, 16], "steps": [1, 2], "formulation": ["horizon"], "blur": [False, True],
        "radius_fraction": [0.2, 0.3]}
sweep([scene], grid, sys.argv[1], device="cpu", repeats=3, warmup=0, reference_samples=16, progress=False)
print("complete", flush=True)
"""
CONFIGS = 32


def test_twenty_kills_of_a_sweep_lose_nothing_and_repeat_nothing(tmp_path):
    """SIGKILL at random moments of a small sweep (CSV and reference cache together), then a
    rerun: every configuration exactly once, no temporary file left, the same results as an
    uninterrupted run but for the timings."""
    import random
    import signal
    import time

    env = dict(os.environ, PYTHONPATH=str(ROOT) + os.pathsep + os.environ.get("PYTHONPATH", ""))
    script = tmp_path / "kill_sweep.py"
    script.write_text(KILL_SCRIPT)

    def data_rows(csv_path):
        return max(csv_path.read_bytes().count(b"\n") - 1, 0) if csv_path.exists() else 0

    def run(csv_path, after_rows=None, delay=0.0):
        """Run the sweep; once it has written ``after_rows`` more rows, wait ``delay`` seconds into
        the next one and SIGKILL it. Returns the exit status and the seconds from ready to the end."""
        proc = subprocess.Popen([sys.executable, str(script), str(csv_path)], env=env, cwd=tmp_path,
                                stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
        assert proc.stdout.readline().strip() == "ready", proc.communicate()[1]
        ready = time.perf_counter()
        if after_rows is not None:
            target = data_rows(csv_path) + after_rows
            while proc.poll() is None and data_rows(csv_path) < target:
                time.sleep(0.002)
            try:
                proc.wait(timeout=delay)
            except subprocess.TimeoutExpired:
                proc.send_signal(signal.SIGKILL)
        out, err = proc.communicate(timeout=600)
        if proc.returncode != -signal.SIGKILL:
            assert proc.returncode == 0 and "complete" in out, err
        return proc.returncode, time.perf_counter() - ready

    clean = tmp_path / "clean" / "s.csv"
    _, work = run(clean)
    expected = read_csv(clean)
    assert len(expected) == CONFIGS

    killed = tmp_path / "killed" / "s.csv"
    rng = random.Random(34)
    # Each kill lands at a random moment of the run's first or second row (its rendering, its
    # reference and cache write, its CSV line), wherever the sweep has got to.
    codes = [run(killed, rng.choice([0, 1]), rng.uniform(0.0, work / CONFIGS))[0] for _ in range(20)]
    assert codes.count(-signal.SIGKILL) >= 18 and 0 < data_rows(killed) < CONFIGS
    run(killed)
    got = read_csv(killed)
    assert sorted(r["key"] for r in got) == sorted(r["key"] for r in expected)  # each exactly once
    assert len(killed.read_text().splitlines()) == 1 + len(expected)
    assert leftovers(killed.parent) == [] and not (killed.parent / "s.csv.lock").exists()
    by_key = {r["key"]: r for r in got}
    for r in expected:
        differ = [c for c in COLUMNS if c not in TIMING_COLUMNS and not _same(r[c], by_key[r["key"]][c])]
        assert differ == [], (r["key"], differ)


def _same(a, b) -> bool:
    return a == b or (isinstance(a, float) and isinstance(b, float) and np.isnan(a) and np.isnan(b))
