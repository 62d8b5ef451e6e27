"""EXR and PNG round trips, preview colours and G-buffer files."""

import matplotlib
import numpy as np
import pytest
import warp as wp

from hbao_warp.io import (
    BACKGROUND_RGB,
    ERROR_BACKGROUND_RGB,
    NORMAL_BACKGROUND_RGB,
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
from hbao_warp.raster import GBuffer

H, W = 24, 32


@pytest.fixture
def rng():
    return np.random.default_rng(7)


def _disc_mask():
    j, i = np.mgrid[0:H, 0:W]
    return (i - W / 2) ** 2 + (j - H / 2) ** 2 < 10**2


# ------------------------------------------------------------------------------------ EXR


def test_exr_round_trip_is_exact(tmp_path, rng):
    # Random mantissas over a huge exponent range, plus subnormal, extreme and signed-zero values.
    values = (rng.standard_normal((H, W)) * 10.0 ** rng.uniform(-30, 30, (H, W))).astype(np.float32)
    values[0, :4] = [1e-45, np.finfo(np.float32).max, -np.finfo(np.float32).tiny, -0.0]
    ids = rng.integers(-2, 2**31 - 1, (H, W), dtype=np.int64).astype(np.int32)
    ids[0, :3] = [2**24 + 1, -1, 2**31 - 1]  # above 2**24 a float32 would round these
    channels = {
        "depth": values,
        "normal": rng.standard_normal((H, W, 3)).astype(np.float32),
        "composite": rng.uniform(0, 1, (H, W, 3)).astype(np.float32),
        "mask": _disc_mask(),
        "triangle_id": ids,
    }
    path = write_exr(tmp_path / "deep" / "folder" / "all.exr", channels)
    assert path.is_file()

    back = read_exr(path)
    assert set(back) == set(channels)
    for name in ("depth", "normal", "composite"):
        assert back[name].dtype == np.float32 and back[name].shape == channels[name].shape
        # Bit-exact, so -0.0 and subnormals count too.
        np.testing.assert_array_equal(back[name].view(np.uint32), channels[name].view(np.uint32))
    assert back["triangle_id"].dtype == np.int32
    np.testing.assert_array_equal(back["triangle_id"], ids)
    assert back["mask"].dtype == np.float32
    np.testing.assert_array_equal(back["mask"], channels["mask"].astype(np.float32))


def test_exr_vector_and_colour_channel_names(tmp_path):
    import OpenEXR

    ones = np.ones((H, W, 3), np.float32)
    path = write_exr(tmp_path / "names.exr", {"normal": ones, "composite": ones})
    with OpenEXR.File(str(path), separate_channels=True) as exr:
        names = set(exr.channels())
    assert names == {"normal.X", "normal.Y", "normal.Z", "composite.R", "composite.G", "composite.B"}


def test_exr_rejects_mismatched_shapes(tmp_path):
    with pytest.raises(ValueError, match="'normal'"):
        write_exr(tmp_path / "x.exr", {"depth": np.zeros((H, W)), "normal": np.zeros((H, W + 1, 3))})
    with pytest.raises(ValueError, match="'depth'"):
        write_exr(tmp_path / "x.exr", {"depth": np.zeros((H, W, 2))})
    with pytest.raises(ValueError, match="'ids'"):
        write_exr(tmp_path / "x.exr", {"ids": np.full((H, W), 2**40, np.int64)})
    assert not (tmp_path / "x.exr").exists()


def test_exr_missing_or_broken_file_raises(tmp_path):
    with pytest.raises(ValueError, match="nothing.exr"):
        read_exr(tmp_path / "nothing.exr")
    broken = tmp_path / "broken.exr"
    broken.write_bytes(b"not an exr file")
    with pytest.raises(ValueError, match="broken.exr"):
        read_exr(broken)


# ------------------------------------------------------------------------------------ PNG


def test_png_round_trip_within_one_step(tmp_path, rng):
    grey = rng.uniform(0, 1, (H, W))
    rgb = rng.uniform(0, 1, (H, W, 3))
    back_grey = read_png(write_png(tmp_path / "grey.png", grey))
    back_rgb = read_png(write_png(tmp_path / "sub" / "rgb.png", rgb))
    assert back_grey.shape == (H, W, 3) and back_grey.dtype == np.float32
    assert back_rgb.shape == (H, W, 3) and back_rgb.dtype == np.float32
    np.testing.assert_allclose(back_grey, np.repeat(grey[..., None], 3, -1), atol=1 / 255)
    np.testing.assert_allclose(back_rgb, rgb, atol=1 / 255)


def test_png_clips_and_applies_range_and_colormap(tmp_path):
    ramp = np.linspace(-1.0, 3.0, W)[None, :].repeat(H, 0)
    clipped = read_png(write_png(tmp_path / "clip.png", ramp))
    np.testing.assert_allclose(clipped[..., 0], np.clip(ramp, 0, 1), atol=1 / 255)
    scaled = read_png(write_png(tmp_path / "scaled.png", ramp, vmin=-1.0, vmax=3.0))
    np.testing.assert_allclose(scaled[..., 0], (ramp + 1) / 4, atol=1 / 255)
    coloured = read_png(write_png(tmp_path / "viridis.png", ramp, vmin=-1.0, vmax=3.0, cmap="viridis"))
    expected = matplotlib.colormaps["viridis"]((ramp + 1) / 4)[..., :3]
    np.testing.assert_allclose(coloured, expected, atol=1 / 255)


@pytest.mark.parametrize("bad", [np.nan, np.inf, -np.inf])
def test_png_rejects_non_finite(tmp_path, bad):
    image = np.zeros((H, W))
    image[3, 4] = bad
    with pytest.raises(ValueError, match="non-finite"):
        write_png(tmp_path / "bad.png", image)
    assert not (tmp_path / "bad.png").exists()


def test_png_missing_file_raises(tmp_path):
    with pytest.raises(ValueError, match="missing.png"):
        read_png(tmp_path / "missing.png")


# ------------------------------------------------------------------------------- previews


def test_depth_preview_near_is_bright_and_background_fixed():
    mask = _disc_mask()
    j, i = np.mgrid[0:H, 0:W]
    depth = np.where(mask, 2.0 + 0.1 * i, np.nan)  # NaN off the mask must be ignored
    img = depth_preview(depth, mask)
    assert img.shape == (H, W, 3) and img.dtype == np.float32
    np.testing.assert_array_equal(img[~mask], np.tile(np.float32(BACKGROUND_RGB), (np.sum(~mask), 1)))
    covered = img[mask][:, 0]
    assert covered.max() == pytest.approx(1.0) and covered.min() == pytest.approx(0.0)
    near = np.unravel_index(np.argmin(np.where(mask, depth, np.inf)), depth.shape)
    assert img[near][0] == pytest.approx(1.0)
    # Grey ramp: the three channels agree on covered pixels.
    np.testing.assert_array_equal(img[mask][:, 0], img[mask][:, 2])


def test_normal_preview_maps_axes_and_background_black():
    mask = _disc_mask()
    normal = np.zeros((H, W, 3))
    normal[..., 2] = 1.0  # facing the camera
    img = normal_preview(normal, mask)
    assert img.shape == (H, W, 3)
    np.testing.assert_allclose(img[mask], np.tile([0.5, 0.5, 1.0], (mask.sum(), 1)))
    np.testing.assert_array_equal(img[~mask], np.tile(NORMAL_BACKGROUND_RGB, (np.sum(~mask), 1)))


def test_ao_preview_is_grey_with_one_white():
    ao = np.linspace(0.0, 1.0, W)[None, :].repeat(H, 0)
    img = ao_preview(ao)
    np.testing.assert_allclose(img, np.repeat(ao[..., None], 3, -1), atol=1e-7)
    mask = _disc_mask()
    masked = ao_preview(ao, mask)
    np.testing.assert_array_equal(masked[~mask], np.tile(np.float32(BACKGROUND_RGB), (np.sum(~mask), 1)))


def test_error_preview_is_symmetric_diverging():
    mask = _disc_mask()
    err = np.zeros((H, W))
    c = (H // 2, W // 2)
    err[c[0], c[1] - 1], err[c[0], c[1] + 1] = 0.05, -0.05
    err[c[0] + 1, c[1]] = 10.0  # beyond the limit: saturates
    img = error_preview(err, mask, limit=0.1)
    cmap = matplotlib.colormaps["RdBu_r"]
    np.testing.assert_allclose(img[c], cmap(0.5)[:3], atol=1e-6)  # zero error: the centre colour
    np.testing.assert_allclose(img[c[0], c[1] - 1], cmap(0.75)[:3], atol=1e-6)
    np.testing.assert_allclose(img[c[0], c[1] + 1], cmap(0.25)[:3], atol=1e-6)
    np.testing.assert_allclose(img[c[0] + 1, c[1]], cmap(1.0)[:3], atol=1e-6)
    assert img[c[0], c[1] - 1][0] > img[c[0], c[1] - 1][2]  # positive error is red
    np.testing.assert_array_equal(img[~mask], np.tile(ERROR_BACKGROUND_RGB, (np.sum(~mask), 1)))
    with pytest.raises(ValueError, match="limit"):
        error_preview(err, mask, limit=0.0)


# ------------------------------------------------------------------------------ G-buffer


def _plane_gbuffer():
    """A tilted plane z = 3 + 0.5 * y seen through a pinhole camera, covered inside a disc."""
    fx = fy = 30.0
    cx, cy = W / 2, H / 2
    j, i = np.mgrid[0:H, 0:W]
    u, v = (i + 0.5 - cx) / fx, (cy - (j + 0.5)) / fy
    # Plane n . P = d with P = (u z, v z, -z): z = d / (n . (u, v, -1)).
    n = np.array([0.0, 0.5, 1.0]) / np.linalg.norm([0.0, 0.5, 1.0])
    depth = -3.0 * n[2] / (n[0] * u + n[1] * v - n[2])
    mask = _disc_mask()
    depth = np.where(mask, depth, 0.0).astype(np.float32)
    normal = np.where(mask[..., None], n, 0.0).astype(np.float32)
    ids = np.where(mask, 2**24 + 3 + i, -1).astype(np.int32)
    gbuffer = GBuffer(
        depth=wp.array(depth, dtype=wp.float32, device="cpu"),
        normal=wp.array(normal, dtype=wp.vec3, device="cpu"),
        mask=wp.array(mask, dtype=wp.bool, device="cpu"),
        triangle_id=wp.array(ids, dtype=wp.int32, device="cpu"),
        intrinsics=(fx, fy, cx, cy),
        scene_width=4.5,
    )
    return gbuffer


def test_save_and_load_gbuffer(tmp_path):
    gbuffer = _plane_gbuffer()
    paths = save_gbuffer(gbuffer, tmp_path / "out", prefix="plane")
    assert [p.name for p in paths] == ["plane.exr", "plane_depth.png", "plane_normal.png"]
    assert all(p.is_file() for p in paths)

    loaded = load_gbuffer_exr(paths[0])
    expected = gbuffer.numpy()
    for name in ("depth", "normal", "mask", "triangle_id"):
        assert loaded[name].dtype == expected[name].dtype
        np.testing.assert_array_equal(loaded[name], expected[name])
    np.testing.assert_array_equal(loaded["intrinsics"], gbuffer.intrinsics)
    assert loaded["scene_width"] == 4.5

    depth_png = read_png(paths[1])
    mask = expected["mask"]
    assert depth_png.shape == (H, W, 3)
    np.testing.assert_allclose(depth_png[~mask], np.tile(BACKGROUND_RGB, (np.sum(~mask), 1)), atol=1 / 255)
    # The plane recedes towards the top of the image (y up), so the bottom covered row is brightest.
    rows = np.nonzero(mask.any(axis=1))[0]
    assert depth_png[rows[-1], W // 2, 0] > depth_png[rows[0], W // 2, 0]


def test_load_gbuffer_rejects_plain_exr(tmp_path):
    path = write_exr(tmp_path / "plain.exr", {"depth": np.ones((H, W), np.float32)})
    with pytest.raises(ValueError, match="normal"):
        load_gbuffer_exr(path)


# ----------------------------------------------------------------------------- atomic writes


def test_a_failed_write_leaves_the_old_file_and_no_temporary(tmp_path):
    from hbao_warp.io import atomic_open

    target = tmp_path / "t.bin"
    target.write_bytes(b"old")
    with pytest.raises(OSError, match="No space left"):
        with atomic_open(target, "wb") as f:
            f.write(b"new, half")
            raise OSError(28, "No space left on device")
    assert target.read_bytes() == b"old" and sorted(p.name for p in tmp_path.iterdir()) == ["t.bin"]
    with atomic_open(target, "wb") as f:
        f.write(b"new")
    assert target.read_bytes() == b"new" and sorted(p.name for p in tmp_path.iterdir()) == ["t.bin"]
    assert oct(target.stat().st_mode & 0o777) == oct(0o666 & ~_umask())


def _umask():
    import os

    mask = os.umask(0)
    os.umask(mask)
    return mask


def test_a_planted_symlink_is_replaced_not_followed(tmp_path):
    victim = tmp_path / "victim.png"
    victim.write_bytes(b"someone else's")
    out = tmp_path / "out"
    out.mkdir()
    (out / "a.png").symlink_to(victim)
    (out / "a.exr").symlink_to(victim)
    write_png(out / "a.png", np.zeros((H, W)))
    write_exr(out / "a.exr", {"ao": np.zeros((H, W), np.float32)})
    assert victim.read_bytes() == b"someone else's"
    assert not (out / "a.png").is_symlink() and read_png(out / "a.png").shape == (H, W, 3)
    assert not (out / "a.exr").is_symlink() and read_exr(out / "a.exr")["ao"].shape == (H, W)


def test_a_killed_writers_temporary_is_removed_by_the_next_write(tmp_path):
    import subprocess
    import sys

    from hbao_warp.io import remove_stale_temps

    dead = subprocess.run([sys.executable, "-c", "import os; print(os.getpid())"], capture_output=True, text=True)
    pid = int(dead.stdout)
    stale = tmp_path / f".a.png.{pid}.x1y2.tmp"
    other = tmp_path / f".b.png.{pid}.x1y2.tmp"
    mine = tmp_path / f".a.png.{__import__('os').getpid()}.z9.tmp"  # a live writer's: kept
    for p in (stale, other, mine):
        p.write_bytes(b"half")
    write_png(tmp_path / "a.png", np.zeros((H, W)))
    assert not stale.exists() and other.exists() and mine.exists()
    assert remove_stale_temps(tmp_path) == [other] and mine.exists()


def test_exr_write_on_a_full_disk_is_an_os_error_naming_the_file(tmp_path, monkeypatch):
    import errno

    import OpenEXR

    from hbao_warp import io as hio

    class FullDisk:
        def __init__(self, *a, **k):
            pass

        def __enter__(self):
            return self

        def __exit__(self, *a):
            return False

        def write(self, name):
            with open(name, "wb") as f:
                f.write(b"v/1\x01half")
            raise RuntimeError(f'Failed to write pixel data to image file "{name}". No space left on device.')

    monkeypatch.setattr(OpenEXR, "File", FullDisk)
    with pytest.raises(OSError) as info:
        hio.write_exr(tmp_path / "x.exr", {"ao": np.zeros((H, W), np.float32)})
    assert info.value.errno == errno.ENOSPC and info.value.filename == str(tmp_path / "x.exr")
    assert list(tmp_path.iterdir()) == []
