"""Error metrics of an AO image against the reference, over covered pixels.

All functions take host ``numpy`` arrays of shape (H, W): ``ao`` (the estimate), ``ref`` (the
reference visibility) and ``mask`` (covered pixels, bool or 0/1). Errors are signed ``ao - ref``,
so a positive bias means the estimate is too bright (under-occludes).

Images are compared as visibility in [0, 1] (data range 1). For the windowed metrics (SSIM,
FLIP), which must see whole images, the background is set to 1 (unoccluded) in both images, so
it contributes no difference; the score is then averaged over covered pixels only.
"""

from __future__ import annotations

import math

import numpy as np

# PSNR of identical images would be infinite; cap it so every output stays finite. 100 dB is an
# RMS error of 1e-5, below what a float32 AO image resolves in practice.
PSNR_CAP_DB = 100.0


def _check(ao, ref, mask) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    ao = np.asarray(ao)
    if ao.ndim != 2:
        raise ValueError(f"ao must be a 2-D (H, W) array, got shape {ao.shape}")
    arrays = {}
    for name, value in (("ao", ao), ("ref", ref)):
        arr = np.asarray(value)
        if arr.shape != ao.shape:
            raise ValueError(f"{name} has shape {arr.shape}, expected {ao.shape} (the shape of ao)")
        if not (np.issubdtype(arr.dtype, np.floating) or np.issubdtype(arr.dtype, np.integer)):
            raise ValueError(f"{name} must be a numeric array, got dtype {arr.dtype}")
        arrays[name] = arr.astype(np.float64)
    m = np.asarray(mask)
    if m.shape != ao.shape:
        raise ValueError(f"mask has shape {m.shape}, expected {ao.shape} (the shape of ao)")
    if m.dtype != bool:
        if not np.all((m == 0) | (m == 1)):
            raise ValueError("mask must be boolean (or 0/1)")
        m = m.astype(bool)
    if not m.any():
        raise ValueError("mask has no covered pixels: nothing to compare")
    for name, arr in arrays.items():
        bad = int(np.count_nonzero(~np.isfinite(arr[m])))
        if bad:
            raise ValueError(f"{name} has {bad} covered pixels that are not finite")
    return arrays["ao"], arrays["ref"], m


def error_map(ao, ref, mask) -> np.ndarray:
    """Signed per-pixel error ``ao - ref`` (float32), 0 on background."""
    a, r, m = _check(ao, ref, mask)
    return np.where(m, a - r, 0.0).astype(np.float32)


def _with_background(img, mask):
    return np.where(mask, img, 1.0)


def ssim(ao, ref, mask) -> float:
    """Mean structural similarity over covered pixels (scikit-image, data range 1).

    The SSIM map is computed on the whole image with the background set to 1 in both images,
    then averaged over covered pixels. Default 7x7 uniform window, reduced (odd) for images
    smaller than that; images must be at least 3x3.
    """
    try:
        from skimage.metrics import structural_similarity
    except ImportError as exc:
        raise ImportError("SSIM needs scikit-image: pip install 'hbao-warp[metrics]'") from exc

    a, r, m = _check(ao, ref, mask)
    side = min(a.shape)
    if side < 3:
        raise ValueError(f"ao must be at least 3x3 pixels for SSIM, got shape {a.shape}")
    win = min(7, side if side % 2 == 1 else side - 1)
    _, smap = structural_similarity(
        _with_background(a, m), _with_background(r, m), data_range=1.0, win_size=win, full=True
    )
    return float(np.mean(smap[m]))


def flip_error(ao, ref, mask=None, ppd: float | None = None) -> float:
    """Mean FLIP error (NVIDIA, ``flip-evaluator``), LDR, of ``ao`` against ``ref``.

    The AO images are read as grey display values (what a viewer of the AO buffer sees) with
    the background set to 1 in both; the mean is taken over covered pixels (all pixels if
    ``mask`` is None). ``ppd``: pixels per degree of visual angle (FLIP's default, 67, if None).
    """
    try:
        import flip_evaluator
    except ImportError as exc:
        raise ImportError("flip_error needs flip-evaluator: pip install hbao-warp[metrics]  "
                          "(or: pip install flip-evaluator)") from exc
    if mask is None:
        mask = np.ones(np.shape(ao), dtype=bool)
    a, r, m = _check(ao, ref, mask)
    if ppd is not None and not (math.isfinite(ppd) and ppd > 0):
        raise ValueError(f"ppd must be a finite number > 0 (pixels per degree), got {ppd!r}")

    def rgb(img):
        return np.repeat(np.clip(_with_background(img, m), 0.0, 1.0)[..., None], 3, axis=-1).astype(np.float32)

    parameters = {} if ppd is None else {"ppd": float(ppd)}
    error, _, _ = flip_evaluator.evaluate(rgb(r), rgb(a), "LDR", applyMagma=False, parameters=parameters)
    return float(np.mean(np.asarray(error).reshape(a.shape)[m]))


def compare(ao, ref, mask, ref_stderr=None) -> dict:
    """Error of ``ao`` against ``ref`` over covered pixels.

    Returns a dict: ``rmse``, ``mae``, ``bias`` (mean of ao - ref), ``max_abs``, ``psnr`` (dB,
    data range 1, capped at 100), ``pixels`` (covered count), and where their packages are
    installed (``pip install 'hbao-warp[metrics]'``) ``ssim`` (scikit-image, see :func:`ssim`;
    images of at least 3x3 pixels) and ``flip`` (flip-evaluator, see :func:`flip_error`).

    Given ``ref_stderr``, the (H, W) standard error of each pixel of a Monte Carlo ``ref`` (the
    reference's ``stderr``), also ``rmse_corrected``: the RMSE against the noise-free reference,
    estimated. The reference's noise is independent of ``ao``'s, so it adds its variance to the
    expected squared error of every pixel, and ``sqrt(max(0, MSE - mean(stderr^2)))`` removes it
    (at 64 rays a pixel that noise is about half of an 8x8 frame's RMSE).
    """
    a, r, m = _check(ao, ref, mask)
    err = (a - r)[m]
    mse = float(np.mean(err**2))
    noise_var = None
    if ref_stderr is not None:
        s = np.asarray(ref_stderr, dtype=np.float64)
        if s.shape != a.shape:
            raise ValueError(f"ref_stderr has shape {s.shape}, expected {a.shape} (the shape of ao)")
        s = s[m]
        if not np.all(np.isfinite(s) & (s >= 0)):
            raise ValueError("ref_stderr must be finite and >= 0 at every covered pixel")
        noise_var = float(np.mean(s**2))
    out = {
        "rmse": math.sqrt(mse),
        "mae": float(np.mean(np.abs(err))),
        "bias": float(np.mean(err)),
        "max_abs": float(np.max(np.abs(err))),
        "psnr": min(PSNR_CAP_DB, 10.0 * math.log10(1.0 / mse)) if mse > 0 else PSNR_CAP_DB,
        "pixels": int(np.count_nonzero(m)),
    }
    if min(a.shape) >= 3:  # SSIM's smallest window; a smaller image simply has no SSIM score
        try:
            out["ssim"] = ssim(a, r, m)
        except ImportError:  # an optional extra: the error metrics above need only numpy
            pass
    if noise_var is not None:
        out["rmse_corrected"] = math.sqrt(max(0.0, mse - noise_var))
    try:
        out["flip"] = flip_error(a, r, m)
    except ImportError:
        pass
    return out
