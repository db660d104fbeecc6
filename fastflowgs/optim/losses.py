"""Photometric losses in torch: SSIM (Gaussian window 11, sigma 1.5) and L = 0.8 L1 + 0.2 (1 - SSIM).

The SSIM constants are the metric's (monaco4d.metrics.ssim) so the training loss and the scored SSIM
agree; the filter is a separable normalised Gaussian applied with zero padding ("same" size map), so
the map exists at every pixel and can be masked. Images are ``[C, H, W, 3]`` floats in [0, 1].
"""

from __future__ import annotations

import functools
import math

import torch
import torch.nn.functional as F
from torch import Tensor

from monaco4d.metrics.ssim import SSIM_K1, SSIM_K2, SSIM_SIGMA, SSIM_WINDOW

LAMBDA_SSIM = 0.2


def gaussian_window(size: int = SSIM_WINDOW, sigma: float = SSIM_SIGMA, dtype=torch.float32, device=None) -> Tensor:
    """Normalised 1-D Gaussian taps ``[size]``."""
    x = torch.arange(size, dtype=torch.float64) - (size - 1) / 2
    w = torch.exp(-(x**2) / (2 * sigma**2))
    return (w / w.sum()).to(dtype=dtype, device=device)


@functools.lru_cache(maxsize=16)
def _taps(size: int, sigma: float, dtype: torch.dtype, device: torch.device) -> Tensor:
    """:func:`gaussian_window`, cached: the blur runs ~10 times per optimisation step."""
    return gaussian_window(size, sigma, dtype=dtype, device=device)


@functools.lru_cache(maxsize=64)
def _band(n: int, size: int, sigma: float, dtype: torch.dtype, device: torch.device) -> Tensor:
    """``[n, n]`` matrix B with (B v)_i = sum_j w_(j - i + size // 2) v_j: the 1-D Gaussian filter with zero padding."""
    w = _taps(size, sigma, dtype, device)
    i = torch.arange(n, device=device)
    d = i[None, :] - i[:, None] + size // 2
    return torch.where((d >= 0) & (d < size), w[d.clamp(0, size - 1)], torch.zeros((), dtype=dtype, device=device))


BAND_MAX = 128  # image sides up to this are filtered by a banded matmul, longer ones by a 1-D convolution


def _blur(x: Tensor, size: int = SSIM_WINDOW, sigma: float = SSIM_SIGMA) -> Tensor:
    """Separable Gaussian blur of ``[B, C, H, W]`` with zero padding (same size). Each axis is a banded matmul
    when short (on CPU 1.3-1.5x faster than a grouped conv2d at the crop-window sizes of the streaming fit) and a
    grouped 1-D convolution when long (the matmul's O(side) work per pixel loses there)."""
    h, w = x.shape[-2:]
    if w <= BAND_MAX:
        x = x @ _band(w, size, sigma, x.dtype, x.device).T
    else:
        k, c = _taps(size, sigma, x.dtype, x.device), x.shape[1]
        x = F.conv2d(x, k.view(1, 1, 1, size).expand(c, 1, 1, size), padding=(0, size // 2), groups=c)
    if h <= BAND_MAX:
        return _band(h, size, sigma, x.dtype, x.device) @ x
    k, c = _taps(size, sigma, x.dtype, x.device), x.shape[1]
    return F.conv2d(x, k.view(1, 1, size, 1).expand(c, 1, size, 1), padding=(size // 2, 0), groups=c)


class _SSIMPerChannel(torch.autograd.Function):
    """Per-channel SSIM map ``[B, C, H, W]`` of x (differentiable) against y, with the backward written out:
    three blurs of the per-pixel derivatives instead of autograd through ~25 image-sized ops.

    With m1 = blur(x), m2 = blur(x^2), m3 = blur(xy) (the filter is symmetric with zero padding, so it is its
    own transpose): dL/dx = blur(g dS/dm1) + 2x blur(g dS/dm2) + y blur(g dS/dm3)."""

    @staticmethod
    def forward(ctx, x: Tensor, y: Tensor, c1: float, c2: float) -> Tensor:  # type: ignore[override]
        mx, my = _blur(x), _blur(y)
        sxx = _blur(x * x) - mx * mx
        syy = _blur(y * y) - my * my
        sxy = _blur(x * y) - mx * my
        a1, a2 = 2 * mx * my + c1, 2 * sxy + c2
        b1, b2 = mx * mx + my * my + c1, sxx + syy + c2
        s = (a1 * a2) / (b1 * b2)
        ctx.save_for_backward(x, y, mx, my, a1, a2, b1, b2, s)
        return s

    @staticmethod
    def backward(ctx, g: Tensor):  # type: ignore[override]
        x, y, mx, my, a1, a2, b1, b2, s = ctx.saved_tensors
        d = b1 * b2
        dm1 = 2 * (my * a2 - my * a1) / d + 2 * mx * s * (1 / b2 - 1 / b1)
        dm2 = -s / b2
        dm3 = 2 * a1 / d
        gx = _blur(g * dm1) + 2 * x * _blur(g * dm2) + y * _blur(g * dm3)
        return gx, None, None, None


def ssim_map(pred: Tensor, gt: Tensor, data_range: float = 1.0) -> Tensor:
    """Per-pixel SSIM ``[C, H, W]`` (mean over colour channels) of ``[C, H, W, 3]`` images.

    Population statistics from the normalised Gaussian window; differentiable in ``pred``."""
    assert pred.shape == gt.shape and pred.ndim == 4, (pred.shape, gt.shape)
    x = pred.permute(0, 3, 1, 2)
    y = gt.permute(0, 3, 1, 2).to(pred.dtype).detach()
    c1, c2 = (SSIM_K1 * data_range) ** 2, (SSIM_K2 * data_range) ** 2
    return _SSIMPerChannel.apply(x, y, c1, c2).mean(dim=1)


def ssim(pred: Tensor, gt: Tensor, crop_border: bool = True) -> Tensor:
    """Mean SSIM of ``[C, H, W, 3]`` images; with ``crop_border`` the map is averaged where the whole window
    fits (5 px from the border), which is what scikit-image / monaco4d.metrics.ssim report."""
    m = ssim_map(pred, gt)
    if crop_border:
        r = SSIM_WINDOW // 2
        m = m[:, r:-r, r:-r]
    return m.mean()


def masked_mean(x: Tensor, mask: Tensor | None) -> Tensor:
    """Mean of ``x [C, H, W]`` over ``mask [C, H, W]`` (weights in [0, 1]); 0 when the mask is empty."""
    if mask is None:
        return x.mean()
    m = mask.to(x.dtype)
    return (x * m).sum() / m.sum().clamp_min(1.0)


def photometric_loss(pred: Tensor, gt: Tensor, mask: Tensor | None = None, lambda_ssim: float = LAMBDA_SSIM,
                     fused: bool | None = None) -> Tensor:
    """L = (1 - lambda) L1 + lambda (1 - SSIM), both averaged over ``mask``.

    pred, gt: [C, H, W, 3] in [0, 1]; mask: [C, H, W] bool/float or None (every pixel). ``fused`` (default: on CPU)
    computes the same value and gradient in one compiled pass (:mod:`fastflowgs.optim.loss_numba`)."""
    assert pred.shape == gt.shape and pred.ndim == 4, (pred.shape, gt.shape)
    if mask is not None:
        assert mask.shape == pred.shape[:3], (mask.shape, pred.shape)
    if fused is None:
        fused = pred.device.type == "cpu" and lambda_ssim != 0
    if fused:
        from .loss_numba import WINDOW, fused_photometric_loss

        assert SSIM_WINDOW == WINDOW, "the fused loss unrolls an 11-tap window"

        weight = torch.ones(pred.shape[:3], dtype=pred.dtype) if mask is None else mask
        taps = _taps(SSIM_WINDOW, SSIM_SIGMA, torch.float64, torch.device("cpu")).numpy()
        return fused_photometric_loss(pred, gt, weight, taps, SSIM_K1**2, SSIM_K2**2, lambda_ssim)
    l1 = masked_mean((pred - gt).abs().mean(dim=-1), mask)
    if lambda_ssim == 0:
        return l1
    return (1 - lambda_ssim) * l1 + lambda_ssim * (1 - masked_mean(ssim_map(pred, gt), mask))


def depth_loss(depth: Tensor, alpha: Tensor, ref: Tensor, mask: Tensor, min_alpha: float = 1e-3) -> Tensor:
    """Mean relative depth error ``|D - D_ref| / D_ref``, clipped at 1, over the pixels of ``mask`` where the
    reference is finite and positive and the layer covers the pixel (alpha > ``min_alpha``; elsewhere its expected
    depth is undefined). depth (rendered, expected), alpha, ref [C, H, W]; mask bool [C, H, W]; 0 when none counts.

    The clip keeps a Gaussian seen against a far background from dominating; relative, so near and far surfaces
    weigh alike."""
    assert depth.shape == alpha.shape == ref.shape == mask.shape and depth.ndim == 3, (
        depth.shape, alpha.shape, ref.shape, mask.shape)
    ok = mask & torch.isfinite(ref) & (ref > 0) & (alpha > min_alpha)
    safe = torch.where(ok, ref, torch.ones_like(ref))
    rel = ((torch.where(ok, depth, safe) - safe).abs() / safe).clamp_max(1.0)
    return masked_mean(rel, ok)


def psnr(pred: Tensor, gt: Tensor, mask: Tensor | None = None) -> float:
    """PSNR in dB (data range 1) over all pixels or ``mask [C, H, W]``; capped at 100 dB; NaN for an empty mask."""
    err = ((pred.detach() - gt) ** 2).mean(dim=-1)
    if mask is not None and not bool(mask.any()):
        return float("nan")
    mse = float(masked_mean(err, mask))
    return 100.0 if mse <= 1e-10 else min(100.0, -10.0 * math.log10(mse))
