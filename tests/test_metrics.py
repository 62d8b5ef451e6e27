"""Error metrics on hand-made images with known answers."""

import builtins
import math

import numpy as np
import pytest

from hbao_warp.metrics import PSNR_CAP_DB, compare, error_map, flip_error, ssim


def pair():
    """8x8 images: four covered pixels with errors +0.1, -0.1, +0.2, 0; background wildly different."""
    ref = np.full((8, 8), 0.5)
    ao = np.zeros((8, 8))  # background differs by 0.5 everywhere and must not count
    mask = np.zeros((8, 8), dtype=bool)
    cells = [(1, 1), (2, 5), (6, 3), (4, 4)]
    errors = [0.1, -0.1, 0.2, 0.0]
    for (j, i), e in zip(cells, errors):
        mask[j, i] = True
        ao[j, i] = 0.5 + e
    return ao, ref, mask


def test_compare_known_values():
    ao, ref, mask = pair()
    m = compare(ao, ref, mask)
    mse = (0.01 + 0.01 + 0.04 + 0.0) / 4
    assert m["rmse"] == pytest.approx(math.sqrt(mse))
    assert m["mae"] == pytest.approx(0.1)
    assert m["bias"] == pytest.approx(0.05)
    assert m["max_abs"] == pytest.approx(0.2)
    assert m["psnr"] == pytest.approx(10 * math.log10(1 / mse))  # 18.24 dB
    assert m["pixels"] == 4
    assert 0.0 < m["ssim"] < 1.0


def test_identical_images():
    rng = np.random.default_rng(0)
    ref = rng.random((32, 32))
    mask = rng.random((32, 32)) < 0.7
    ao = np.where(mask, ref, 0.0)  # background differs, covered pixels identical
    m = compare(ao, ref, mask)
    assert m["rmse"] == 0.0 and m["mae"] == 0.0 and m["bias"] == 0.0 and m["max_abs"] == 0.0
    assert m["psnr"] == PSNR_CAP_DB and math.isfinite(m["psnr"])
    assert m["ssim"] == pytest.approx(1.0)
    assert m["flip"] == pytest.approx(0.0, abs=1e-7)


def test_ssim_drops_with_structure_loss():
    rng = np.random.default_rng(1)
    ref = 0.5 + 0.3 * np.sin(np.arange(32)[None, :] / 3.0) * np.cos(np.arange(32)[:, None] / 4.0)
    mask = np.ones((32, 32), dtype=bool)
    slightly = ref + rng.normal(0, 0.01, ref.shape)
    badly = ref + rng.normal(0, 0.2, ref.shape)
    s_slight, s_bad = ssim(slightly, ref, mask), ssim(badly, ref, mask)
    assert 0.9 < s_slight < 1.0
    assert s_bad < 0.5 * s_slight
    # A constant offset changes SSIM's luminance term a little, and not its structure term.
    assert ssim(ref + 0.05, ref, mask) > 0.95


def test_error_map_is_signed_and_zero_on_background():
    ao, ref, mask = pair()
    e = error_map(ao, ref, mask)
    assert e.dtype == np.float32 and e.shape == (8, 8)
    assert e[1, 1] == pytest.approx(0.1) and e[2, 5] == pytest.approx(-0.1) and e[6, 3] == pytest.approx(0.2)
    assert np.all(e[~mask] == 0.0)


def test_flip_sees_a_difference():
    ref = np.full((32, 32), 0.8)
    ao = ref.copy()
    ao[8:24, 8:24] = 0.4
    mask = np.ones((32, 32), dtype=bool)
    inner = np.zeros_like(mask)
    inner[:4, :4] = True  # far from the dark square
    assert flip_error(ao, ref, mask) > 0.1
    assert flip_error(ao, ref, inner) < 0.5 * flip_error(ao, ref, mask)
    assert flip_error(ao, ref) == pytest.approx(flip_error(ao, ref, mask))


def test_ssim_without_scikit_image_says_how_to_install_and_compare_goes_on(monkeypatch):
    real_import = builtins.__import__

    def no_skimage(name, *args, **kwargs):
        if name.startswith("skimage"):
            raise ImportError("No module named 'skimage'")
        return real_import(name, *args, **kwargs)

    ao, ref, mask = pair()
    full = compare(ao, ref, mask)
    monkeypatch.setattr(builtins, "__import__", no_skimage)
    with pytest.raises(ImportError, match=r"pip install 'hbao-warp\[metrics\]'"):
        ssim(ao, ref, mask)
    bare = compare(ao, ref, mask)
    assert "ssim" in full and "ssim" not in bare
    assert {k: v for k, v in full.items() if k not in ("ssim", "flip")} == {k: v for k, v in bare.items() if k != "flip"}


def test_flip_without_the_package_says_how_to_install(monkeypatch):
    real_import = builtins.__import__

    def no_flip(name, *args, **kwargs):
        if name == "flip_evaluator":
            raise ImportError("No module named 'flip_evaluator'")
        return real_import(name, *args, **kwargs)

    monkeypatch.setattr(builtins, "__import__", no_flip)
    with pytest.raises(ImportError, match="pip install"):
        flip_error(np.ones((8, 8)), np.ones((8, 8)))
    ao, ref, mask = pair()
    assert "flip" not in compare(ao, ref, mask)


@pytest.mark.parametrize(
    "args,name",
    [
        ((np.ones((8, 8)), np.ones((8, 9)), np.ones((8, 8), bool)), "ref"),
        ((np.ones((8, 8)), np.ones((8, 8)), np.ones((7, 8), bool)), "mask"),
        ((np.ones(8), np.ones(8), np.ones(8, bool)), "ao"),
        ((np.ones((8, 8)), np.ones((8, 8)), np.zeros((8, 8), bool)), "mask"),
        ((np.ones((8, 8)), np.ones((8, 8)), np.full((8, 8), 2)), "mask"),
        ((np.full((8, 8), np.nan), np.ones((8, 8)), np.ones((8, 8), bool)), "ao"),
        ((np.ones((8, 8)), np.full((8, 8), np.inf), np.ones((8, 8), bool)), "ref"),
    ],
)
def test_bad_input_raises(args, name):
    with pytest.raises(ValueError, match=name):
        compare(*args)
    with pytest.raises(ValueError, match=name):
        error_map(*args)


def test_nan_on_background_is_ignored():
    ao, ref, mask = pair()
    ao[~mask] = np.nan  # background may hold anything
    assert compare(ao, ref, mask)["mae"] == pytest.approx(0.1)


def test_corrected_rmse_takes_the_reference_noise_out():
    """A reference with known per-pixel noise: the plain RMSE includes it, the corrected one is
    the error against the noise-free image (an offset of 0.02 here)."""
    rng = np.random.default_rng(3)
    truth = rng.uniform(0.3, 1.0, size=(400, 500))
    sigma = rng.uniform(0.02, 0.08, size=truth.shape)
    ref = truth + sigma * rng.standard_normal(truth.shape)
    ao = truth + 0.02
    mask = np.ones(truth.shape, dtype=bool)
    plain = compare(ao, ref, mask)
    noisy = compare(ao, ref, mask, ref_stderr=sigma)
    assert plain["rmse"] == pytest.approx(math.sqrt(0.02**2 + np.mean(sigma**2)), rel=0.01)
    assert noisy["rmse_corrected"] == pytest.approx(0.02, rel=0.03)
    assert noisy["rmse"] == plain["rmse"] and "rmse_corrected" not in plain
    # Noise larger than the error leaves nothing: 0, never a NaN.
    assert compare(truth, truth, mask, ref_stderr=np.full(truth.shape, 0.1))["rmse_corrected"] == 0.0
    with pytest.raises(ValueError, match="ref_stderr has shape"):
        compare(ao, ref, mask, ref_stderr=sigma[:, :10])
    bad = sigma.copy()
    bad[5, 5] = np.nan
    with pytest.raises(ValueError, match="ref_stderr must be finite"):
        compare(ao, ref, mask, ref_stderr=bad)


def test_compare_scores_an_image_too_small_for_ssim_without_it():
    ao, ref, mask = np.full((2, 5), 0.5), np.full((2, 5), 0.7), np.ones((2, 5), bool)
    scores = compare(ao, ref, mask)
    assert "ssim" not in scores and scores["rmse"] == pytest.approx(0.2)
    with pytest.raises(ValueError, match="at least 3x3"):
        ssim(ao, ref, mask)
