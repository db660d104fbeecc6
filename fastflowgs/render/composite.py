"""Vectorised front-to-back alpha compositing with a hand-written backward (CPU backend core).

Rows are (Gaussian, tile) intersections sorted by (tile, depth). Tiles are processed in buckets
(see tiles.py): a bucket is a dense block [T_c tiles, L_c rows (padded), P = tile_size^2 pixels].
Per row the exponent of alpha is a quadratic polynomial in the pixel offsets from the tile centre,
log(o) - sigma[m, p] = Q[m] . (1, lx, ly, lx^2, lx*ly, ly^2)[p], so one matmul evaluates a bucket.
Q is built from means2d / conics / opacities outside this op (cpu.RowQuadratics), so autograd
takes the chain rule from dQ back to the Gaussians.

Compositing rules (gsplat's forward kernel): alpha = min(0.999, o exp(-sigma)); skip alpha < 1/255;
a pixel stops *before* the first Gaussian whose next transmittance T (1 - alpha) would be <= 1e-4.
Transmittance only decreases along a pixel's list (also in floating point: partial sums of
non-positive log(1 - alpha) never increase), so that is "keep rows whose inclusive transmittance
is > 1e-4", a mask that needs no sequential loop. Transmittances come from a cumulative sum of
log(1 - alpha) along each tile's own list, so magnitudes stay small and the input dtype suffices.
Per-tile sums (colour, depth, and a ones channel giving alpha = sum w) are batched matmuls.
"""

from __future__ import annotations

import math

import torch
import torch.nn.functional as F
from torch import Tensor

from .constants import ALPHA_MAX, ALPHA_MIN, T_STOP
from .tiles import TilePlan

LOG_T_STOP = math.log(T_STOP)
PAD_LOGIT = -1e4  # exp(-1e4) == 0: padding rows never contribute


def _chunk_forward(Qp: Tensor, lanes: Tensor) -> dict[str, Tensor]:
    """Alphas (as blended: 0 where skipped or after the stop), transmittances in front and blending
    weights of one bucket; all [T_c, L_c, P]."""
    a = torch.exp(Qp @ lanes)  # o * exp(-sigma)
    # skip alpha < 1/255: threshold() zeroes x <= t, so t is the float just below 1/255
    a = F.threshold(a, _below(ALPHA_MIN, a.dtype), 0.0).clamp_max_(ALPHA_MAX)
    L = torch.log1p(-a)
    log_incl = torch.cumsum(L, 1)
    a.masked_fill_(log_incl <= LOG_T_STOP, 0.0)  # rows after the stop do not exist for this pixel
    T_excl = torch.exp(log_incl.sub_(L))
    return {"a": a, "T_excl": T_excl, "w": a * T_excl}


def _below(x: float, dtype: torch.dtype) -> float:
    t = torch.tensor(x, dtype=dtype)
    return float(torch.nextafter(t, torch.zeros_like(t)))


def _topk_chunk(w: Tensor, rows: Tensor, row_ids: Tensor, k: int) -> tuple[Tensor, Tensor]:
    """Per (tile, pixel): the k largest weights, descending; ties -> earlier row (front-most).

    w [T_c, L_c, P], rows [T_c, L_c] (padding = M), row_ids [M + 1] (-1 at M)
    -> ids [T_c, P, k] (-1 padded), weights [T_c, P, k] (0 padded).
    """
    T_c, L_c, P = w.shape
    kk = min(k, L_c)
    srt = torch.sort(w, dim=1, descending=True, stable=True)
    top_w = srt.values[:, :kk]  # [T_c, kk, P]
    top_r = torch.gather(rows[:, :, None].expand(T_c, L_c, P), 1, srt.indices[:, :kk])
    ids = torch.where(top_w > 0, row_ids[top_r], torch.full_like(top_r, -1))
    top_w = torch.where(top_w > 0, top_w, torch.zeros((), dtype=w.dtype))
    ids, top_w = ids.transpose(1, 2), top_w.transpose(1, 2)
    if kk < k:
        ids = F.pad(ids, (0, k - kk), value=-1)
        top_w = F.pad(top_w, (0, k - kk))
    return ids, top_w


class CompositeRows(torch.autograd.Function):
    """(Q [M, 6], f [M, D]) -> (features [C*H*W, D], alpha [C*H*W], topk ids, topk weights).

    features = sum_i w_i f_i with w_i = alpha_i T_i (no background); alpha = sum_i w_i
    (= 1 - prod(1 - alpha_i)). top-K outputs are [C*H*W, K] and carry no gradient.
    """

    @staticmethod
    def forward(ctx, Q: Tensor, f: Tensor, plan: TilePlan, top_k: int, n_gauss: int):  # type: ignore[override]
        n_pix = plan.C * plan.H * plan.W
        M, D = f.shape
        dev, dt = f.device, f.dtype
        # one extra (padding) row: Q -> alpha 0, f -> 0, id -> -1
        Qx = torch.cat([Q, Q.new_tensor([[PAD_LOGIT, 0, 0, 0, 0, 0]])], 0)
        fx = F.pad(torch.cat([f, torch.ones_like(f[:, :1])], dim=1), (0, 0, 0, 1))  # ones channel -> alpha
        out = torch.zeros(n_pix + 1, D + 1, dtype=dt, device=dev)
        K = max(int(top_k), 0)
        tk_i = torch.full((n_pix + 1, K), -1, dtype=torch.int64, device=dev)
        tk_w = torch.zeros(n_pix + 1, K, dtype=dt, device=dev)
        lanes = plan.lanes.to(dt)
        row_ids = F.pad(plan.row_gauss % n_gauss, (0, 1), value=-1) if K else None
        saved: list[tuple[Tensor, ...] | None] = []
        kept = 0
        for ch in plan.chunks:
            r = _chunk_forward(Qx[ch.rows], lanes)
            fp = fx[ch.rows]  # [T_c, L_c, D+1]
            acc = fp.transpose(1, 2) @ r["w"]  # [T_c, D+1, P]
            pix = ch.pix.reshape(-1)
            out[pix] = acc.transpose(1, 2).reshape(-1, D + 1)
            if K:
                ti, tw = _topk_chunk(r["w"], ch.rows, row_ids, K)
                tk_i[pix] = ti.reshape(-1, K)
                tk_w[pix] = tw.reshape(-1, K)
            # keep the bucket's intermediates for the backward while they fit the budget, else
            # recompute them there (bounded memory for big frames)
            n = r["w"].numel()
            if kept + n <= plan.save_budget:
                saved.append((r["a"], r["T_excl"], r["w"]))
                kept += n
            else:
                saved.append(None)
        ctx.plan = plan
        ctx.saved_chunks = saved
        ctx.save_for_backward(fx, Qx)
        ctx.mark_non_differentiable(tk_i, tk_w)
        return out[:n_pix, :D], out[:n_pix, D], tk_i[:n_pix], tk_w[:n_pix]

    @staticmethod
    def backward(ctx, g_feat: Tensor, g_alpha: Tensor, _gi, _gw):  # type: ignore[override]
        fx, Qx = ctx.saved_tensors
        plan: TilePlan = ctx.plan
        dt, dev = fx.dtype, fx.device
        M1, D1 = fx.shape
        n_pix = plan.C * plan.H * plan.W
        g = torch.zeros(n_pix + 1, D1, dtype=dt, device=dev)  # dummy pixel row keeps zero gradient
        if g_feat is not None:
            g[:n_pix, : D1 - 1] = g_feat
        if g_alpha is not None:
            g[:n_pix, D1 - 1] = g_alpha
        lanes_t = plan.lanes.to(dt).T.contiguous()
        dQ = torch.zeros(M1, 6, dtype=dt, device=dev)
        df = torch.zeros(M1, D1, dtype=dt, device=dev)
        lanes = plan.lanes.to(dt)
        for ch, sv in zip(plan.chunks, ctx.saved_chunks, strict=True):
            if sv is None:
                r = _chunk_forward(Qx[ch.rows], lanes)
                sv = (r["a"], r["T_excl"], r["w"])
            a, T_excl, w = sv
            g_t = g[ch.pix].transpose(1, 2)  # [T_c, D1, P]
            fp = fx[ch.rows]  # [T_c, L_c, D1]
            s = fp @ g_t  # [T_c, L_c, P]: dL/d(pixel) . f_i
            df[ch.rows] = w @ g_t.transpose(1, 2)  # [T_c, L_c, D1]; padding rows land on row M
            # suffix over later rows of the same tile: S_i = sum_{j > i} w_j s_j
            cv = torch.cumsum(w * s, 1)
            S = cv[:, -1:, :] - cv
            da = T_excl * s - S / (1.0 - a)
            # d alpha / d(log o - sigma) = alpha where alpha was blended and not clamped at 0.999
            # (as gsplat); zero where skipped or stopped (a == 0) or clamped
            dn = da.mul_(a).masked_fill_(a >= ALPHA_MAX, 0.0)
            dQ[ch.rows] = dn @ lanes_t
        return dQ[:-1], df[:-1, : D1 - 1], None, None, None
