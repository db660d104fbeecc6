"""The pure-PyTorch backend: projection + SH (autograd), tile binning, custom-backward compositing."""

from __future__ import annotations

import torch
from torch import Tensor

from .api import RenderOutput
from .composite import CompositeRows
from .constants import DEPTH_ALPHA_MIN
from .projection import camera_centers, covariance_3d, project_gaussians
from .sh import sh_to_color
from .tiles import build_plan


def gaussian_colors(
    means: Tensor, colors: Tensor, viewmats: Tensor, sh_degree: int | None
) -> Tensor:  # [N, 3], [N, D] | [N, K, 3], [C, 4, 4] -> [C, N, D]
    """Per-camera Gaussian colours: plain features broadcast, or SH evaluated toward each camera."""
    C = viewmats.shape[0]
    if colors.ndim == 2:
        return colors[None].expand(C, -1, -1)
    assert sh_degree is not None
    dirs = means[None, :, :] - camera_centers(viewmats)[:, None, :]  # [C, N, 3]
    return sh_to_color(sh_degree, dirs, colors[None])


class RowQuadratics(torch.autograd.Function):
    """Per-row coefficients Q [M, 6] of log(o) - sigma in the lane offsets (1, lx, ly, lx^2, lx*ly, ly^2).

    Inputs are per (camera, Gaussian): means2d [CN, 2], conics [CN, 3], log-opacities [CN]; rows
    gather them by `row_gauss` and use A, B = mean - tile centre, so with d = (A - lx, B - ly),
    sigma = 0.5 a dx^2 + b dx dy + 0.5 c dy^2. The backward is written out: one index_add per
    call instead of autograd through ~30 gathers and elementwise ops on [M].
    """

    @staticmethod
    def forward(ctx, means2d: Tensor, conics: Tensor, logo: Tensor, row_gauss: Tensor, center: Tensor):  # type: ignore[override]
        m = means2d.index_select(0, row_gauss)
        con = conics.index_select(0, row_gauss)
        a, b, c = con.unbind(-1)
        A = m[:, 0] - center[:, 0]
        B = m[:, 1] - center[:, 1]
        aA_bB = a * A + b * B
        bA_cB = b * A + c * B
        Q = torch.stack(
            [logo.index_select(0, row_gauss) - 0.5 * (A * aA_bB + B * bA_cB), aA_bB, bA_cB, -0.5 * a, -b, -0.5 * c],
            dim=-1,
        )
        ctx.save_for_backward(A, B, a, b, c, row_gauss)
        ctx.n = means2d.shape[0]
        return Q

    @staticmethod
    def backward(ctx, g: Tensor):  # type: ignore[override]
        A, B, a, b, c, rg = ctx.saved_tensors
        g0, g1, g2, g3, g4, g5 = g.unbind(-1)
        dA = -g0 * (a * A + b * B) + g1 * a + g2 * b
        dB = -g0 * (b * A + c * B) + g1 * b + g2 * c
        da = -0.5 * g0 * A * A + g1 * A - 0.5 * g3
        db = -g0 * A * B + g1 * B + g2 * A - g4
        dc = -0.5 * g0 * B * B + g2 * B - 0.5 * g5
        rows = torch.stack([dA, dB, da, db, dc, g0], dim=-1)
        acc = torch.zeros(ctx.n, 6, dtype=g.dtype, device=g.device).index_add_(0, rg, rows)
        return acc[:, :2], acc[:, 2:5], acc[:, 5], None, None


def rasterize_torch(
    means: Tensor, quats: Tensor, scales: Tensor, opacities: Tensor, colors: Tensor,
    viewmats: Tensor, Ks: Tensor, width: int, height: int, sh_degree: int | None,
    backgrounds: Tensor | None, top_k: int, render_depth: bool, near_plane: float, far_plane: float,
    eps2d: float, tile_size: int = 4, max_pairs: int = 1 << 20, save_budget: int = 1 << 24,
) -> RenderOutput:  # fmt: skip
    """See `fastflowgs.render.rasterize`. `tile_size` (divides 16), `max_pairs` (pairs per vectorised
    block) and `save_budget` (pairs whose intermediates the backward keeps) tune speed/memory only."""
    C, N = viewmats.shape[0], means.shape[0]
    H, W = height, width
    proj = project_gaussians(
        means, covariance_3d(quats, scales), viewmats, Ks, W, H, eps2d, near_plane, far_plane, opacities=opacities
    )
    col = gaussian_colors(means, colors, viewmats, sh_degree)  # [C, N, Dc]
    Dc = col.shape[-1]
    feats = torch.cat([col, proj.depths[..., None]], dim=-1) if render_depth else col
    opac_cn = opacities[None].expand(C, N)
    plan = build_plan(
        proj.means2d,
        proj.covars2d,
        opac_cn,
        proj.depths,
        proj.radii_xy,
        W,
        H,
        tile_size=tile_size,
        max_pairs=max_pairs,
        save_budget=save_budget,
    )
    # rows only exist for o >= 1/255 (see tiles.build_plan), so the log is finite where it is used
    logo = torch.log(opacities.clamp_min(1e-30))[None].expand(C, N).reshape(C * N)
    Q = RowQuadratics.apply(
        proj.means2d.reshape(C * N, 2), proj.conics.reshape(C * N, 3), logo, plan.row_gauss, plan.tile_center
    )
    f_rows = feats.reshape(C * N, feats.shape[-1]).index_select(0, plan.row_gauss)
    feat, alpha, tk_i, tk_w = CompositeRows.apply(Q, f_rows, plan, top_k, max(N, 1))
    return assemble_output(feat, alpha, C, H, W, Dc, backgrounds, render_depth, proj.means2d, proj.radii, tk_i,
                           tk_w.detach(), top_k, "torch")


def assemble_output(feat: Tensor, alpha: Tensor, C: int, H: int, W: int, Dc: int, backgrounds: Tensor | None,
                    render_depth: bool, means2d: Tensor, radii: Tensor, tk_i: Tensor, tk_w: Tensor, top_k: int,
                    backend: str) -> RenderOutput:
    """RenderOutput from composited features ``[C*H*W, Dc (+1 depth)]`` and alpha ``[C*H*W]`` (both CPU backends):
    background behind the colour, expected depth = sum(w z) / max(alpha, 1e-10)."""
    feat = feat.reshape(C, H, W, -1)
    alpha = alpha.reshape(C, H, W, 1)
    out_col = feat[..., :Dc]
    if backgrounds is not None:
        out_col = out_col + (1.0 - alpha) * backgrounds[:, None, None, :]
    depths = feat[..., Dc:] / alpha.clamp_min(DEPTH_ALPHA_MIN) if render_depth else None
    return RenderOutput(
        colors=out_col,
        alphas=alpha,
        depths=depths,
        means2d=means2d,
        radii=radii,
        topk_ids=tk_i.reshape(C, H, W, top_k),
        topk_weights=tk_w.reshape(C, H, W, top_k),
        backend=backend,
    )
