"""FastFlowGS's motion prediction for one frame (Alg. 1 steps 1, 3-6 before finetuning), a composition of the stages.

Inputs are the t-1 state of the dynamic Gaussians, the t-1 render of the V train views (top-K ids
and weights, projected means) and the per-level flows t-1 -> t with their confidences; outputs
are the predicted positions at t, their covariances and per-stage statistics. Pure: no state,
no I/O; the method (fastflowgs/method.py) owns the state and gathers the inputs.
"""

from __future__ import annotations

import time
from dataclasses import dataclass, field

import torch
from torch import Tensor

from .association import associate
from .fusion import FusionResult, fuse, process_noise
from .triangulation import MAX_ANGLE_DEG, single_view_horizontal, triangulate
from .validation import identify_dynamic, invalid_fallback, mask_counts, validate_counts


@dataclass
class MotionPrediction:
    means: Tensor  # [N, 3] predicted positions at t
    cov: Tensor  # [N, 3, 3] posterior covariances (Sigma_t)
    dynamic: Tensor  # [N] bool: identified as dynamic at t-1 (inside its instance mask)
    triangulated: Tensor  # [L, N] bool per level
    fused: Tensor  # [N] bool: at least one level triangulated
    valid: Tensor  # [N] bool: passed the mask validation at t
    q: float  # process-noise std q_t (m)
    seconds: dict[str, float] = field(default_factory=dict)  # association, triangulation, fusion, validation
    single_view: Tensor | None = None  # [N] bool: moved by the one-view horizontal fallback

    def stats(self, level_names: list[str]) -> dict:
        """Per-frame log entries: counts per level, q_t, covariance statistics."""
        tr = self.cov.diagonal(dim1=-2, dim2=-1).sum(-1)
        ok = self.fused
        return {
            "dynamic_gaussians": int(self.dynamic.sum()),
            "triangulated": {n: int(self.triangulated[i].sum()) for i, n in enumerate(level_names)},
            "fused": int(ok.sum()),
            "single_view": int(self.single_view.sum()) if self.single_view is not None else 0,
            "invalid": int((~self.valid).sum()),
            "q_t": self.q,
            "cov_trace_median": float(tr[ok].median()) if bool(ok.any()) else float("nan"),
            "cov_trace_p90": float(torch.quantile(tr[ok], 0.9)) if bool(ok.any()) else float("nan"),
        }


def _average_levels(prev: Tensor, cov: Tensor, tri_means: Tensor, tri_cov: Tensor, ok: Tensor, q: float
                    ) -> FusionResult:  # fmt: skip
    """The --no-kalman fusion: equal-weight mean of the levels that triangulated, no temporal prior."""
    okf = ok.to(prev.dtype)
    n = okf.sum(0)  # [N]
    any_ok = n > 0
    mean = (tri_means * okf[..., None]).sum(0) / n.clamp_min(1)[:, None]
    c = (tri_cov * okf[..., None, None]).sum(0) / n.clamp_min(1)[:, None, None]
    grown = cov + (q * q) * torch.eye(3, dtype=prev.dtype, device=prev.device)
    return FusionResult(torch.where(any_ok[:, None], mean, prev), torch.where(any_ok[:, None, None], c, grown),
                        any_ok, q)


@dataclass
class ViewGroup:
    """Train views of one image size (the renderer draws one size per call); V_g views of H x W."""

    topk_ids: Tensor  # [V_g, H, W, K] t-1 render (ids index the N Gaussians)
    topk_weights: Tensor  # [V_g, H, W, K]
    means2d: Tensor  # [V_g, N, 2] projected means at t-1
    flows: Tensor  # [L, V_g, H, W, 2] t-1 -> t, pixels
    conf: Tensor  # [L, V_g, H, W] C_l
    masks_prev: Tensor  # [V_g, H, W] instance masks at t-1
    masks: Tensor  # [V_g, H, W] instance masks at t
    Ks_prev: Tensor  # [V_g, 3, 3]
    w2cs_prev: Tensor  # [V_g, 4, 4]
    Ks: Tensor  # [V_g, 3, 3] at t
    w2cs: Tensor  # [V_g, 4, 4] at t


def _mask_counts(means: Tensor, instance_ids: Tensor, groups: list[ViewGroup], prev: bool) -> tuple[Tensor, Tensor]:
    inside = torch.zeros(means.shape[0], dtype=torch.long, device=means.device)
    visible = torch.zeros_like(inside)
    for g in groups:
        Ks, w2cs, m = (g.Ks_prev, g.w2cs_prev, g.masks_prev) if prev else (g.Ks, g.w2cs, g.masks)
        i, v = mask_counts(means, Ks.to(means.dtype), w2cs.to(means.dtype), m, instance_ids)
        inside += i
        visible += v
    return inside, visible


def predict_motion(
    means: Tensor,  # [N, 3] dynamic Gaussians at t-1
    cov: Tensor,  # [N, 3, 3] their posterior covariances P_{t-1}
    instance_ids: Tensor,  # [N] int instance id of each Gaussian
    groups: list[ViewGroup],  # the train views existing at t-1 and t, by image size
    q_prev: float | None,
    kalman: bool = True,
    max_angle_deg: float | None = MAX_ANGLE_DEG,
    tolerance: int = 2,
    untriangulated_follow: bool = True,
    single_view: bool = True,
) -> MotionPrediction:
    """Steps 1 and 3-6 of Alg. 1 for all dynamic Gaussians of all instances at once.

    Invalid Gaussians (and, with `untriangulated_follow`, those no level triangulated) take their
    instance's median displacement (validation.invalid_fallback); with it off, untriangulated
    Gaussians stay at their t-1 position as in the paper's temporal term. With `single_view`, a dynamic
    Gaussian no level triangulated but seen moving in one view moves along the horizontal plane to that view's
    ray (triangulation.single_view_horizontal) before the mask validation.
    """
    N = means.shape[0]
    assert means.shape == (N, 3) and cov.shape == (N, 3, 3) and instance_ids.shape == (N,)
    assert groups, "predict_motion needs at least one view group"
    dt = means.dtype
    for g in groups:
        V, H, W, _ = g.topk_ids.shape
        assert g.means2d.shape == (V, N, 2), f"means2d must be [{V}, {N}, 2], got {tuple(g.means2d.shape)}"
        assert g.masks_prev.shape == (V, H, W) and g.masks.shape == (V, H, W), "masks must be [V, H, W]"
    sec: dict[str, float] = {}
    t0 = time.perf_counter()
    inside_prev, _ = _mask_counts(means, instance_ids, groups, prev=True)
    dynamic = identify_dynamic(inside_prev)
    etas, uvs = [], []
    for g in groups:
        a = associate(g.topk_ids, g.topk_weights, g.flows.to(dt), g.conf.to(dt), N, select=dynamic,
                      pixel_instance=g.masks_prev, instance_ids=instance_ids)
        etas.append(a.eta)
        uvs.append(g.means2d[None].to(dt) + a.disp)  # [L, V_g, N, 2]
    t1 = time.perf_counter()
    sec["association"] = t1 - t0
    Ks = torch.cat([g.Ks for g in groups]).to(dt)
    c2ws = torch.linalg.inv(torch.cat([g.w2cs for g in groups]).to(dt))
    tri = triangulate(torch.cat(uvs, dim=1), torch.cat(etas, dim=1), Ks, c2ws, means, max_angle_deg=max_angle_deg)
    t2 = time.perf_counter()
    sec["triangulation"] = t2 - t1
    q = process_noise(means, tri.means, tri.ok, q_prev)
    if kalman:
        fr = fuse(means, cov, tri.means, tri.cov, tri.ok, q)
    else:
        fr = _average_levels(means, cov, tri.means, tri.cov, tri.ok, q)
    t3 = time.perf_counter()
    sec["fusion"] = t3 - t2
    fused = fr.triangulated
    if single_view:
        sv_means, sv_ok = single_view_horizontal(torch.cat(uvs, dim=1), torch.cat(etas, dim=1), Ks, c2ws, means)
        sv_ok &= dynamic & ~fr.triangulated
        fr = FusionResult(torch.where(sv_ok[:, None], sv_means, fr.means), fr.cov, fr.triangulated | sv_ok, fr.q)
    inside, visible = _mask_counts(fr.means, instance_ids, groups, prev=False)
    valid = validate_counts(inside, visible, tolerance)
    follow = valid & fr.triangulated if untriangulated_follow else valid
    out = invalid_fallback(means, fr.means, follow, instance_ids)
    grown = cov + (q * q) * torch.eye(3, dtype=dt, device=means.device)
    P = torch.where(follow[:, None, None], fr.cov, grown)
    sec["validation"] = time.perf_counter() - t3
    return MotionPrediction(means=out, cov=P, dynamic=dynamic, triangulated=tri.ok, fused=fused,
                            valid=valid, q=q, seconds=sec, single_view=fr.triangulated & ~fused)
