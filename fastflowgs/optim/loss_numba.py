"""The photometric loss L = (1 - lambda) L1 + lambda (1 - SSIM) over a weight mask, fused in numba for CPU tensors.

Same definition as the torch path of :func:`fastflowgs.optim.losses.photometric_loss` (the reference the tests
compare it with): per-channel SSIM with the separable Gaussian window (11 taps, sigma 1.5) and zero padding, the
metric's K1 / K2, both terms averaged over the mask with the normaliser max(sum(mask), 1).

Why: the loss is a scalar and its gradient needs nothing but the images and the mask, so one pass per colour
plane computes the five blurred statistics, the SSIM map, both sums *and* the gradient (three blurs of the
per-pixel derivatives, as ``losses._SSIMPerChannel`` does in torch). The backward only scales the stored
gradient. In torch the same loss is ~60 image-sized ops and their autograd graph per optimisation step
(benchmarks/bench_losses.py).
"""

from __future__ import annotations

import numpy as np
import torch
from numba import njit, prange
from torch import Tensor

from fastflowgs.render.numba_backend import match_torch_threads

WINDOW = 11  # the kernels unroll the SSIM window's 11 taps (losses falls back to torch for any other window)


@njit(cache=True, inline="always")
def _blur_plane(src, taps, row, tmp, out):  # pragma: no cover - compiled
    """out [H, W] = separable blur of src [H, W] with the symmetric 11 taps and zero padding.

    Scratch: row [W + 10] with zero ends, tmp [H + 10, W] with zero first and last 5 rows (both stay zero), so
    no loop tests a bound and the unrolled taps vectorise along the row."""
    H, W = src.shape
    w0, w1, w2, w3, w4, w5 = taps[5], taps[6], taps[7], taps[8], taps[9], taps[10]
    for i in range(H):
        row[5:5 + W] = src[i]
        t = tmp[i + 5]
        for j in range(W):
            c = j + 5
            t[j] = (w0 * row[c] + w1 * (row[c - 1] + row[c + 1]) + w2 * (row[c - 2] + row[c + 2])
                    + w3 * (row[c - 3] + row[c + 3]) + w4 * (row[c - 4] + row[c + 4]) + w5 * (row[c - 5] + row[c + 5]))
    for i in range(H):
        a0, m1, p1, m2, p2 = tmp[i + 5], tmp[i + 4], tmp[i + 6], tmp[i + 3], tmp[i + 7]
        m3, p3, m4, p4, m5, p5 = tmp[i + 2], tmp[i + 8], tmp[i + 1], tmp[i + 9], tmp[i], tmp[i + 10]
        o = out[i]
        for j in range(W):
            o[j] = (w0 * a0[j] + w1 * (m1[j] + p1[j]) + w2 * (m2[j] + p2[j]) + w3 * (m3[j] + p3[j])
                    + w4 * (m4[j] + p4[j]) + w5 * (m5[j] + p5[j]))


@njit(parallel=True, cache=True)
def _fused(x, y, wt, taps, c1, c2, lam, inv_n, grad, sums):  # pragma: no cover - compiled
    """x, y [P, H, W] planes (plane p is channel p % 3 of image p // 3), wt [B, H, W] weights, inv_n = 1 / (3 N).
    Writes grad [P, H, W] = dL/dx and sums [P, 2] = (sum wt |x - y|, sum wt SSIM) per plane."""
    P, H, W = x.shape
    for p in prange(P):
        b = p // 3
        xp, yp, wp = x[p], y[p], wt[b]
        row = np.zeros(W + 10, x.dtype)
        tmp = np.zeros((H + 10, W), x.dtype)
        mx, my, sxx, syy, sxy = (np.empty_like(xp), np.empty_like(xp), np.empty_like(xp), np.empty_like(xp),
                                 np.empty_like(xp))
        sq = np.empty_like(xp)
        _blur_plane(xp, taps, row, tmp, mx)
        _blur_plane(yp, taps, row, tmp, my)
        for i in range(H):
            for j in range(W):
                sq[i, j] = xp[i, j] * xp[i, j]
        _blur_plane(sq, taps, row, tmp, sxx)
        for i in range(H):
            for j in range(W):
                sq[i, j] = yp[i, j] * yp[i, j]
        _blur_plane(sq, taps, row, tmp, syy)
        for i in range(H):
            for j in range(W):
                sq[i, j] = xp[i, j] * yp[i, j]
        _blur_plane(sq, taps, row, tmp, sxy)
        l1 = 0.0
        ss = 0.0
        # the three per-pixel derivatives of SSIM w.r.t. (m1, m2, m3), times dL/dS = -lam wt / (3N),
        # overwrite (sxx, syy, sxy) once read
        for i in range(H):
            for j in range(W):
                a, bb = mx[i, j], my[i, j]
                a1 = 2.0 * a * bb + c1
                a2 = 2.0 * (sxy[i, j] - a * bb) + c2
                b1 = a * a + bb * bb + c1
                b2 = (sxx[i, j] - a * a) + (syy[i, j] - bb * bb) + c2
                s = (a1 * a2) / (b1 * b2)
                w = wp[i, j]
                d = xp[i, j] - yp[i, j]
                l1 += w * abs(d)
                ss += w * s
                g = -lam * w * inv_n
                den = b1 * b2
                sxx[i, j] = g * (2.0 * (bb * a2 - bb * a1) / den + 2.0 * a * s * (1.0 / b2 - 1.0 / b1))
                syy[i, j] = g * (-s / b2)
                sxy[i, j] = g * (2.0 * a1 / den)
                sgn = 1.0 if d > 0 else (-1.0 if d < 0 else 0.0)
                grad[p, i, j] = (1.0 - lam) * w * inv_n * sgn
        sums[p, 0] = l1
        sums[p, 1] = ss
        _blur_plane(sxx, taps, row, tmp, mx)
        _blur_plane(syy, taps, row, tmp, my)
        _blur_plane(sxy, taps, row, tmp, sq)
        for i in range(H):
            for j in range(W):
                grad[p, i, j] += mx[i, j] + 2.0 * xp[i, j] * my[i, j] + yp[i, j] * sq[i, j]


class _FusedLoss(torch.autograd.Function):
    @staticmethod
    def forward(ctx, pred: Tensor, gt: Tensor, weight: Tensor, taps: np.ndarray, c1: float, c2: float,  # type: ignore[override]
                lam: float) -> Tensor:
        B, H, W, _ = pred.shape
        x = pred.detach().permute(0, 3, 1, 2).contiguous().numpy().reshape(3 * B, H, W)
        y = gt.detach().to(pred.dtype).permute(0, 3, 1, 2).contiguous().numpy().reshape(3 * B, H, W)
        wt = weight.detach().to(pred.dtype).contiguous().numpy()
        n = max(float(wt.sum(dtype=np.float64)), 1.0)
        grad = np.empty_like(x)
        sums = np.zeros((3 * B, 2))
        match_torch_threads()
        _fused(x, y, wt, taps.astype(x.dtype), c1, c2, lam, 1.0 / (3.0 * n), grad, sums)
        ctx.grad = torch.from_numpy(grad.reshape(B, 3, H, W)).permute(0, 2, 3, 1)
        l1, ss = sums.sum(0) / (3.0 * n)
        return torch.tensor((1.0 - lam) * l1 + lam * (1.0 - ss), dtype=pred.dtype)

    @staticmethod
    def backward(ctx, g: Tensor):  # type: ignore[override]
        return ctx.grad * g, None, None, None, None, None, None


def fused_photometric_loss(pred: Tensor, gt: Tensor, weight: Tensor, taps: np.ndarray, c1: float, c2: float,
                           lam: float) -> Tensor:
    """Scalar loss of pred [B, H, W, 3] (differentiable) against gt [B, H, W, 3] over weight [B, H, W] (CPU)."""
    assert pred.ndim == 4 and pred.shape[-1] == 3 and gt.shape == pred.shape, (pred.shape, gt.shape)
    assert weight.shape == pred.shape[:3], (weight.shape, pred.shape)
    return _FusedLoss.apply(pred, gt, weight, taps, float(c1), float(c2), float(lam))
