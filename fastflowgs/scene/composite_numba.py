"""The per-pixel layer merge of :func:`fastflowgs.scene.layers.composite_layers`, compiled for CPU tensors.

Same formula as the torch path (the reference the tests compare it with): the nearer Gaussian layer in front,
the skybox behind both. The backward is written out; it is ~12 image-sized torch ops and twice as many in
autograd otherwise, run every optimisation step (2.0 ms per step at tiny's crop windows, 0.2 ms here).
"""

from __future__ import annotations

import numpy as np
import torch
from numba import njit, prange
from torch import Tensor

from fastflowgs.render.numba_backend import match_torch_threads


@njit(parallel=True, cache=True)
def _forward(dc, da, front, sc, sa, sky, out):  # pragma: no cover - compiled
    """dc, sc, sky, out [P, 3]; da, sa [P]; front [P] bool (dynamic layer nearer)."""
    for p in prange(dc.shape[0]):
        td, ts = 1.0 - da[p], 1.0 - sa[p]
        for k in range(3):
            if front[p]:
                out[p, k] = dc[p, k] + td * (sc[p, k] + ts * sky[p, k])
            else:
                out[p, k] = sc[p, k] + ts * (dc[p, k] + td * sky[p, k])


@njit(parallel=True, cache=True)
def _backward(g, dc, da, front, sc, sa, sky, g_dc, g_da, g_sc, g_sa, g_sky):  # pragma: no cover - compiled
    for p in prange(dc.shape[0]):
        td, ts = 1.0 - da[p], 1.0 - sa[p]
        a_d = 0.0
        a_s = 0.0
        for k in range(3):
            gk = g[p, k]
            g_sky[p, k] = gk * td * ts
            if front[p]:
                g_dc[p, k] = gk
                g_sc[p, k] = gk * td
                a_d -= gk * (sc[p, k] + ts * sky[p, k])
                a_s -= gk * td * sky[p, k]
            else:
                g_sc[p, k] = gk
                g_dc[p, k] = gk * ts
                a_s -= gk * (dc[p, k] + td * sky[p, k])
                a_d -= gk * ts * sky[p, k]
        g_da[p] = a_d
        g_sa[p] = a_s


def _flat(x: Tensor, d: int) -> np.ndarray:
    return x.detach().contiguous().numpy().reshape(-1, d) if d > 1 else x.detach().contiguous().numpy().reshape(-1)


class CompositeCPU(torch.autograd.Function):
    """(dyn_color, dyn_alpha, front, st_color, st_alpha, sky) -> composite, shapes as ``composite_layers``."""

    @staticmethod
    def forward(ctx, dc: Tensor, da: Tensor, front: Tensor, sc: Tensor, sa: Tensor, sky: Tensor) -> Tensor:  # type: ignore[override]
        dt = dc.dtype
        arrs = (_flat(dc, 3), _flat(da.to(dt), 1), _flat(front, 1), _flat(sc.to(dt), 3), _flat(sa.to(dt), 1),
                _flat(sky.to(dt), 3))
        out = np.empty_like(arrs[0])
        match_torch_threads()
        _forward(*arrs, out)
        ctx.arrs, ctx.shapes = arrs, (dc.shape, da.shape, sc.shape, sa.shape, sky.shape)
        ctx.dtypes = (dt, da.dtype, sc.dtype, sa.dtype, sky.dtype)
        return torch.from_numpy(out).reshape(dc.shape)

    @staticmethod
    def backward(ctx, g: Tensor):  # type: ignore[override]
        dc, da, front, sc, sa, sky = ctx.arrs
        gs = [np.empty_like(x) for x in (dc, da, sc, sa, sky)]
        _backward(_flat(g.to(ctx.dtypes[0]), 3), dc, da, front, sc, sa, sky, *gs)
        need = [ctx.needs_input_grad[i] for i in (0, 1, 3, 4, 5)]
        res = [torch.from_numpy(x).reshape(shape).to(dt) if n else None
               for x, shape, n, dt in zip(gs, ctx.shapes, need, ctx.dtypes, strict=True)]
        return res[0], res[1], None, res[2], res[3], res[4]
