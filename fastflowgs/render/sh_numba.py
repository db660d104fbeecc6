"""View-dependent colours from SH (`render.cpu.gaussian_colors`), compiled for CPU tensors, backward written out.

Same formula as `render.sh.sh_to_color` toward each camera centre (the reference the tests compare it with, values
and gradients): colour = clamp_min(sum_k Y_k(d / |d|) c_k + 0.5, 0) with d = mean - centre, the norm clamped at
1e-12, gradients to the coefficients and, through the directions, to the means. In torch this is ~40 small ops
forward and twice as many in autograd, run for every render of every optimisation step: forward + backward for tiny's
dynamic layer (3 000 Gaussians, 4 views) 2.6 ms in torch, 0.85 ms here (`benchmarks/bench_losses.py`).
"""

from __future__ import annotations

import numpy as np
import torch
from numba import njit, prange
from torch import Tensor

from .numba_backend import match_torch_threads
from .sh import SH_C0, SH_C1, SH_C2, SH_C3, num_sh_bases

_C2 = np.array(SH_C2)
_C3 = np.array(SH_C3)


@njit(cache=True, inline="always")
def _basis(x, y, z, nb, Y, C2, C3):  # pragma: no cover - compiled
    Y[0] = SH_C0
    if nb > 1:
        Y[1], Y[2], Y[3] = -SH_C1 * y, SH_C1 * z, -SH_C1 * x
    if nb > 4:
        xx, yy, zz = x * x, y * y, z * z
        Y[4], Y[5], Y[6] = C2[0] * x * y, C2[1] * y * z, C2[2] * (2.0 * zz - xx - yy)
        Y[7], Y[8] = C2[3] * x * z, C2[4] * (xx - yy)
    if nb > 9:
        xx, yy, zz = x * x, y * y, z * z
        Y[9] = C3[0] * y * (3.0 * xx - yy)
        Y[10] = C3[1] * x * y * z
        Y[11] = C3[2] * y * (4.0 * zz - xx - yy)
        Y[12] = C3[3] * z * (2.0 * zz - 3.0 * xx - 3.0 * yy)
        Y[13] = C3[4] * x * (4.0 * zz - xx - yy)
        Y[14] = C3[5] * z * (xx - yy)
        Y[15] = C3[6] * x * (xx - 3.0 * yy)


@njit(parallel=True, cache=True)
def _forward(means, coeffs, centers, nb, out):  # pragma: no cover - compiled
    """means [N, 3], coeffs [N, K, 3], centers [C, 3] -> out [C, N, 3]."""
    C, N = centers.shape[0], means.shape[0]
    Y_a = np.empty((N, 16))  # scratch allocated once (an allocation per row inside prange costs more than the row)
    for n in prange(N):
        Y = Y_a[n]
        for c in range(C):
            dx, dy, dz = means[n, 0] - centers[c, 0], means[n, 1] - centers[c, 1], means[n, 2] - centers[c, 2]
            r = max(np.sqrt(dx * dx + dy * dy + dz * dz), 1e-12)
            _basis(dx / r, dy / r, dz / r, nb, Y, _C2, _C3)
            for d in range(3):
                s = 0.5
                for k in range(nb):
                    s += Y[k] * coeffs[n, k, d]
                out[c, n, d] = s if s > 0.0 else 0.0


@njit(parallel=True, cache=True)
def _backward(means, coeffs, centers, nb, g, g_means, g_coeffs):  # pragma: no cover - compiled
    """g [C, N, 3] -> g_means [N, 3], g_coeffs [N, K, 3] (rows k >= nb stay 0)."""
    C, N = centers.shape[0], means.shape[0]
    C2, C3 = _C2, _C3
    Y_a, gY_a = np.empty((N, 16)), np.empty((N, 16))
    for n in prange(N):
        Y, gY = Y_a[n], gY_a[n]
        for j in range(3):
            g_means[n, j] = 0.0
        for k in range(coeffs.shape[1]):
            for d in range(3):
                g_coeffs[n, k, d] = 0.0
        for c in range(C):
            dx, dy, dz = means[n, 0] - centers[c, 0], means[n, 1] - centers[c, 1], means[n, 2] - centers[c, 2]
            norm = np.sqrt(dx * dx + dy * dy + dz * dz)
            r = max(norm, 1e-12)
            x, y, z = dx / r, dy / r, dz / r
            _basis(x, y, z, nb, Y, C2, C3)
            for k in range(nb):
                gY[k] = 0.0
            for d in range(3):
                if _raw(Y, coeffs, n, d, nb) >= 0.0:  # clamp_min(., 0) passes the gradient where its input >= 0
                    gd = g[c, n, d]
                    for k in range(nb):
                        g_coeffs[n, k, d] += Y[k] * gd
                        gY[k] += coeffs[n, k, d] * gd
            if nb == 1:
                continue
            # d Y / d (x, y, z), summed against gY
            gx = -SH_C1 * gY[3]
            gy = -SH_C1 * gY[1]
            gz = SH_C1 * gY[2]
            if nb > 4:
                gx += C2[0] * y * gY[4] - 2.0 * C2[2] * x * gY[6] + C2[3] * z * gY[7] + 2.0 * C2[4] * x * gY[8]
                gy += C2[0] * x * gY[4] + C2[1] * z * gY[5] - 2.0 * C2[2] * y * gY[6] - 2.0 * C2[4] * y * gY[8]
                gz += C2[1] * y * gY[5] + 4.0 * C2[2] * z * gY[6] + C2[3] * x * gY[7]
            if nb > 9:
                xx, yy, zz = x * x, y * y, z * z
                gx += (6.0 * C3[0] * x * y * gY[9] + C3[1] * y * z * gY[10] - 2.0 * C3[2] * x * y * gY[11]
                       - 6.0 * C3[3] * x * z * gY[12] + C3[4] * (4.0 * zz - 3.0 * xx - yy) * gY[13]
                       + 2.0 * C3[5] * x * z * gY[14] + 3.0 * C3[6] * (xx - yy) * gY[15])
                gy += (3.0 * C3[0] * (xx - yy) * gY[9] + C3[1] * x * z * gY[10]
                       + C3[2] * (4.0 * zz - xx - 3.0 * yy) * gY[11] - 6.0 * C3[3] * y * z * gY[12]
                       - 2.0 * C3[4] * x * y * gY[13] - 2.0 * C3[5] * y * z * gY[14] - 6.0 * C3[6] * x * y * gY[15])
                gz += (C3[1] * x * y * gY[10] + 8.0 * C3[2] * y * z * gY[11]
                       + C3[3] * (6.0 * zz - 3.0 * xx - 3.0 * yy) * gY[12] + 8.0 * C3[4] * x * z * gY[13]
                       + C3[5] * (xx - yy) * gY[14])
            if norm > 1e-12:  # through d / |d|: (g - u (u . g)) / |d|
                dot = x * gx + y * gy + z * gz
                g_means[n, 0] += (gx - x * dot) / r
                g_means[n, 1] += (gy - y * dot) / r
                g_means[n, 2] += (gz - z * dot) / r
            else:  # the clamped norm is a constant
                g_means[n, 0] += gx / r
                g_means[n, 1] += gy / r
                g_means[n, 2] += gz / r


@njit(cache=True, inline="always")
def _raw(Y, coeffs, n, d, nb):  # pragma: no cover - compiled
    s = 0.5
    for k in range(nb):
        s += Y[k] * coeffs[n, k, d]
    return s


class ShColorsCPU(torch.autograd.Function):
    """(means [N, 3], coeffs [N, K, 3], centers [C, 3], degree) -> colours [C, N, 3]; no gradient to centers."""

    @staticmethod
    def forward(ctx, means: Tensor, coeffs: Tensor, centers: Tensor, degree: int) -> Tensor:  # type: ignore[override]
        dt = means.dtype
        m = means.detach().contiguous().numpy().astype(np.float64, copy=False)
        co = coeffs.detach().contiguous().numpy().astype(np.float64, copy=False)
        ce = centers.detach().contiguous().numpy().astype(np.float64, copy=False)
        nb = num_sh_bases(degree)
        out = np.empty((ce.shape[0], m.shape[0], 3))
        match_torch_threads()
        if out.size:
            _forward(m, co, ce, nb, out)
        ctx.arrs, ctx.nb, ctx.dtypes = (m, co, ce), nb, (dt, coeffs.dtype)
        return torch.from_numpy(out).to(dt)

    @staticmethod
    def backward(ctx, g: Tensor):  # type: ignore[override]
        m, co, ce = ctx.arrs
        g_means, g_coeffs = np.zeros_like(m), np.zeros_like(co)
        if m.size and ce.size:
            _backward(m, co, ce, ctx.nb, g.detach().contiguous().numpy().astype(np.float64, copy=False),
                      g_means, g_coeffs)
        gm = torch.from_numpy(g_means).to(ctx.dtypes[0]) if ctx.needs_input_grad[0] else None
        gc = torch.from_numpy(g_coeffs).to(ctx.dtypes[1]) if ctx.needs_input_grad[1] else None
        return gm, gc, None, None


def sh_colors_cpu(degree: int, means: Tensor, coeffs: Tensor, centers: Tensor) -> Tensor:
    """``[N, 3], [N, K, 3], [C, 3] -> [C, N, 3]``: `render.sh.sh_to_color` toward every camera centre, compiled."""
    assert means.ndim == 2 and means.shape[1] == 3, means.shape
    assert coeffs.ndim == 3 and coeffs.shape[0] == means.shape[0] and coeffs.shape[2] == 3, coeffs.shape
    assert centers.ndim == 2 and centers.shape[1] == 3, centers.shape
    if not 0 <= degree <= 3:
        raise ValueError(f"sh degree must be in 0..3, got {degree}")
    if coeffs.shape[1] < num_sh_bases(degree):
        raise ValueError(f"degree {degree} needs {num_sh_bases(degree)} SH coefficients, got K={coeffs.shape[1]}")
    return ShColorsCPU.apply(means, coeffs, centers, degree)
