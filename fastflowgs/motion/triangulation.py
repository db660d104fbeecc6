"""Uncertainty-aware multi-view triangulation (paper Sec. 4.5, Eqs. 4-5), batched over levels and Gaussians.

Each view v contributes the constraint eta_v (I - d_v d_v^T)(mu - o_v) = 0 (Eq. 4). Writing
P_v = I - d_v d_v^T (idempotent), the weighted least-squares normal equations are
(sum_v eta_v P_v) mu = sum_v eta_v P_v o_v, the paper's (A^T W A)^-1 A^T W b with
W = diag(eta_v I_3). The covariance is Eq. 5, sigma^2 (A^T W A)^-1 with
sigma^2 = sum_v eta_v ||P_v(mu - o_v)||^2 / dof. Each view constrains the 2 directions
perpendicular to its ray (P_v has rank 2), so a Gaussian seen in n views has 2n scalar
constraints and dof = 2n - 3 residual degrees of freedom; n < `min_views` (default 2, dof >= 1)
or rays too close to parallel -> "not triangulated" for that level.

25-degree filter: the motion direction of Gaussian i at level l is m = mu_hat0 - mu_prev, with
mu_hat0 the unfiltered first-pass estimate; views whose ray d_v lies within 25 degrees of the
line of m are dropped and the level is re-solved. Where |m| is below the first pass's own
standard deviation sqrt(tr Sigma) the direction is undefined and every view is kept.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import torch
from torch import Tensor

from .geometry import det3, inv3, pixel_rays

MAX_ANGLE_DEG = 25.0  # paper Sec. 4.5
MIN_CONDITION = 1e-6  # det(sum eta P / sum eta) below this = near-parallel rays (det <= the smallest eigenvalue)


@dataclass
class Triangulation:
    """Per level l and Gaussian i."""

    means: Tensor  # [L, N, 3] world (the previous position where not ok)
    cov: Tensor  # [L, N, 3, 3] Eq. 5 covariance, m^2 (identity where not ok)
    ok: Tensor  # [L, N] bool: triangulated at this level
    views: Tensor  # [L, N] int64 views used after the 25-degree filter
    sigma2: Tensor  # [L, N] residual variance estimate


def weighted_dlt(
    origins: Tensor,  # [V, 3] camera centres
    dirs: Tensor,  # [..., V, 3] unit ray directions
    weights: Tensor,  # [..., V] eta_v >= 0 (0 = view unused)
    min_views: int = 2,
    min_weight_frac: float = 1e-3,
) -> tuple[Tensor, Tensor, Tensor, Tensor, Tensor]:
    """Weighted DLT ray intersection with its Eq. 5 covariance, batched over the leading dims.

    Returns (means [..., 3], cov [..., 3, 3], ok [...] bool, views [...] int64, sigma2 [...]).
    A view counts when its weight exceeds `min_weight_frac` of the largest weight of that point.
    """
    V = origins.shape[0]
    assert origins.shape == (V, 3), f"origins must be [V, 3], got {tuple(origins.shape)}"
    assert dirs.shape[-2:] == (V, 3) and weights.shape == dirs.shape[:-1], "dirs [..., V, 3], weights [..., V]"
    eye = torch.eye(3, dtype=dirs.dtype, device=dirs.device)
    wmax = weights.amax(dim=-1, keepdim=True)
    used = (weights > 0) & (weights > min_weight_frac * wmax)
    w = torch.where(used, weights, torch.zeros_like(weights))
    n = used.sum(dim=-1)
    wd = w[..., None] * dirs  # [..., V, 3]
    wsum = w.sum(dim=-1)
    M = wsum[..., None, None] * eye - torch.einsum("...vi,...vj->...ij", wd, dirs)  # sum_v w_v (I - d d^T)
    do = (dirs * origins).sum(-1)  # [..., V] d_v . o_v
    rhs = torch.einsum("...v,vi->...i", w, origins) - (wd * do[..., None]).sum(-2)  # sum_v w_v P_v o_v
    # trace(M / sum eta) = 2 (each P has trace 2), so its other eigenvalues are <= 1 and det <= the smallest one
    cond = det3(M / wsum.clamp_min(1e-30)[..., None, None])
    ok = (n >= max(2, int(min_views))) & (cond > MIN_CONDITION)
    Ms = torch.where(ok[..., None, None], M, eye.expand_as(M))
    Minv = inv3(Ms)
    mean = (Minv @ torch.where(ok[..., None], rhs, torch.zeros_like(rhs))[..., None]).squeeze(-1)
    x = mean[..., None, :] - origins  # [..., V, 3]
    r = (x * x).sum(-1) - (x * dirs).sum(-1) ** 2  # ||P_v x||^2 = |x|^2 - (d.x)^2, [..., V]
    dof = (2 * n - 3).clamp_min(1).to(dirs.dtype)
    sigma2 = (w * r).sum(dim=-1) / dof
    cov = sigma2[..., None, None] * Minv
    cov = torch.where(ok[..., None, None], cov, eye.expand_as(cov))
    return mean, cov, ok, n, torch.where(ok, sigma2, torch.zeros_like(sigma2))


def collinear_keep(motion: Tensor, dirs: Tensor, max_angle_deg: float = MAX_ANGLE_DEG) -> Tensor:
    """Views whose ray is NOT within `max_angle_deg` of the motion line.

    motion [..., 3]; dirs [..., V, 3] unit -> keep [..., V] bool. The angle is between lines
    (a ray pointing against the motion is as collinear as one along it).
    """
    assert dirs.shape[:-2] == motion.shape[:-1] and dirs.shape[-1] == 3, "motion [..., 3], dirs [..., V, 3]"
    m = motion / motion.norm(dim=-1, keepdim=True).clamp_min(1e-30)
    cos = (dirs * m[..., None, :]).sum(dim=-1).abs()
    return cos < math.cos(math.radians(max_angle_deg))


def triangulate(
    uv: Tensor,  # [L, V, N, 2] displaced projected means at t (pixels of each view's camera at t)
    eta: Tensor,  # [L, V, N] observation weights
    Ks: Tensor,  # [V, 3, 3] intrinsics at t
    c2ws: Tensor,  # [V, 4, 4] camera-to-world at t
    prev_means: Tensor,  # [N, 3] positions at t-1
    max_angle_deg: float | None = MAX_ANGLE_DEG,
    min_views: int = 2,
) -> Triangulation:
    """Per-level weighted DLT with the 25-degree filter (None disables it) and Eq. 5 covariance."""
    L, V, N, _ = uv.shape
    assert uv.shape == (L, V, N, 2), f"uv must be [L, V, N, 2], got {tuple(uv.shape)}"
    assert eta.shape == (L, V, N), f"eta must be {(L, V, N)}, got {tuple(eta.shape)}"
    assert prev_means.shape == (N, 3), f"prev_means must be [{N}, 3], got {tuple(prev_means.shape)}"
    origins, d = pixel_rays(uv, Ks, c2ws)
    dirs = d.permute(0, 2, 1, 3)  # [L, N, V, 3]
    w = eta.permute(0, 2, 1)  # [L, N, V]
    mean, cov, ok, n, s2 = weighted_dlt(origins, dirs, w, min_views=min_views)
    if max_angle_deg is not None:
        motion = mean - prev_means
        significant = ok & (motion.norm(dim=-1) ** 2 > cov.diagonal(dim1=-2, dim2=-1).sum(-1))
        keep = collinear_keep(motion, dirs, max_angle_deg) | ~significant[..., None]
        mean, cov, ok, n, s2 = weighted_dlt(origins, dirs, w * keep, min_views=min_views)
    mean = torch.where(ok[..., None], mean, prev_means.expand_as(mean))
    return Triangulation(means=mean, cov=cov, ok=ok, views=n, sigma2=s2)


def single_view_horizontal(
    uv: Tensor,  # [L, V, N, 2] displaced projected means at t (pixels of each view's camera at t)
    eta: Tensor,  # [L, V, N] observation weights
    Ks: Tensor,  # [V, 3, 3] intrinsics at t
    c2ws: Tensor,  # [V, 4, 4] camera-to-world at t
    prev_means: Tensor,  # [N, 3] positions at t-1
    min_cos: float = 0.05,
) -> tuple[Tensor, Tensor]:
    """Where one view is all there is: the best-weighted observation's ray met with the horizontal plane through
    the Gaussian's position at t-1 (world Z up, DESIGN.md §2) — a car moves along the ground between two frames.

    The weighted DLT needs two views; on sparse rigs the car is often tracked in one. This is a departure from the
    paper, used only for Gaussians no level triangulated (docs/fastflowgs.md). Rays within ``min_cos`` of
    horizontal (grazing the plane) give nothing. -> (means [N, 3], ok [N])."""
    L, V, N, _ = uv.shape
    assert eta.shape == (L, V, N) and prev_means.shape == (N, 3), (eta.shape, prev_means.shape)
    if L == 0 or V == 0 or N == 0:
        return prev_means.clone(), torch.zeros(N, dtype=torch.bool, device=prev_means.device)
    origins, d = pixel_rays(uv, Ks, c2ws)  # [V, 3], [L, V, N, 3]
    flat = eta.permute(2, 0, 1).reshape(N, L * V)  # per Gaussian, its (level, view) observations
    best = flat.argmax(-1)
    has = flat.gather(1, best[:, None])[:, 0] > 0
    lvl, view = best // V, best % V
    n = torch.arange(N, device=uv.device)
    ray = d[lvl, view, n]  # [N, 3]
    o = origins[view]  # [N, 3]
    ok = has & (ray[:, 2].abs() > min_cos)
    s = (prev_means[:, 2] - o[:, 2]) / torch.where(ok, ray[:, 2], torch.ones_like(ray[:, 2]))
    ok &= s > 0
    hit = o + s[:, None] * ray
    return torch.where(ok[:, None], hit, prev_means), ok
