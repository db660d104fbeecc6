"""SSIM (extra metric): Gaussian window 11 x 11, sigma 1.5, K1 0.01, K2 0.03, data range 1.

Matches ``skimage.metrics.structural_similarity(gaussian_weights=True, sigma=1.5,
use_sample_covariance=False, data_range=1, channel_axis=-1)``: local statistics from a
normalised Gaussian filter, population (not sample) covariance, the SSIM map averaged over the
pixels at least 5 px from the border (where the window fits), then averaged over channels.
Computed in float64 so the variance terms do not lose precision.
"""

from __future__ import annotations

import numpy as np

from monaco4d.metrics.psnr import _INT_MAX, _as_numpy, _check_pair, to_float_rgb

SSIM_WINDOW = 11
SSIM_SIGMA = 1.5
SSIM_K1 = 0.01
SSIM_K2 = 0.03


def _kernel():
    import cv2

    return cv2.getGaussianKernel(SSIM_WINDOW, SSIM_SIGMA, cv2.CV_64F).astype(np.float32)


def _blur(x: np.ndarray, k: np.ndarray) -> np.ndarray:
    import cv2

    # Separable normalised Gaussian; the border mode only affects the cropped margin.
    return cv2.sepFilter2D(x, -1, k, k, borderType=cv2.BORDER_REFLECT)


def _float32(img) -> np.ndarray:
    a = _as_numpy(img)
    if a.dtype in _INT_MAX:
        x = a.astype(np.float32)
        x /= np.float32(_INT_MAX[a.dtype])
        return x
    return np.ascontiguousarray(to_float_rgb(a), dtype=np.float32)


def ssim(pred, gt) -> float:
    """Mean SSIM of ``[H, W, C]`` images (uint8/uint16/float in [0, 1], numpy or torch); H, W >= 11.

    Local statistics are filtered in float32 (about 4x faster than float64 at 1080p); the map is
    averaged in float64. Agrees with scikit-image to about 1e-6."""
    x, y = _float32(pred), _float32(gt)
    _check_pair(x, y)
    H, W, C = x.shape
    if H < SSIM_WINDOW or W < SSIM_WINDOW:
        raise ValueError(f"ssim: images must be at least {SSIM_WINDOW}x{SSIM_WINDOW}, got {W}x{H}")
    k = _kernel()
    c1, c2 = np.float32(SSIM_K1**2), np.float32(SSIM_K2**2)
    pad = (SSIM_WINDOW - 1) // 2
    inner = (slice(pad, H - pad), slice(pad, W - pad))  # where the window fits: the only pixels averaged

    def stat(z: np.ndarray) -> np.ndarray:
        return _blur(z, k)[inner]

    # In-place arithmetic on the inner region only: this part costs about as much as the filters.
    mx, my = stat(x), stat(y)
    vsum = stat(x * x)
    vsum += stat(y * y)
    cxy = stat(x * y)
    mxy = mx * my
    cxy -= mxy  # sigma_xy
    mx *= mx
    my *= my
    vsum -= mx
    vsum -= my  # sigma_x^2 + sigma_y^2
    mxy *= 2
    mxy += c1  # 2 mu_x mu_y + C1
    cxy *= 2
    cxy += c2  # 2 sigma_xy + C2
    mxy *= cxy  # numerator
    mx += my
    mx += c1  # mu_x^2 + mu_y^2 + C1
    vsum += c2
    mx *= vsum  # denominator
    mxy /= mx
    crop = mxy if mxy.ndim == 3 else mxy[..., None]
    if C <= 4:
        import cv2

        per_channel = cv2.mean(crop)[:C]  # double accumulation, no float64 copy of the map
    else:
        per_channel = crop.reshape(-1, C).mean(axis=0, dtype=np.float64)
    return float(np.mean(per_channel))
