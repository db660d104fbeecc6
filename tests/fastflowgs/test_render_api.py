"""API validation, backend selection and the gsplat backend's device-independent top-K merge."""

from __future__ import annotations

import pytest
import torch

from fastflowgs.render import rasterize
from fastflowgs.render.gsplat_backend import front_to_back_rank, topk_from_pairs
from fastflowgs.render.projection import covariance_3d, project_gaussians
from fastflowgs.render.reference import random_scene


def _scene():
    return random_scene(30, 0)


def test_auto_backend_on_cpu_is_numba_and_gsplat_refuses_cpu():
    out = rasterize(*_scene(), 40, 30)
    assert out.backend == "numba"  # the compiled CPU backend (numba is a core dependency)
    assert rasterize(*_scene(), 40, 30, backend="torch").backend == "torch"
    with pytest.raises(ValueError, match="CUDA"):
        rasterize(*_scene(), 40, 30, backend="gsplat")
    with pytest.raises(ValueError, match="backend"):
        rasterize(*_scene(), 40, 30, backend="opengl")


@pytest.mark.parametrize(
    "idx,bad,match",
    [
        (0, torch.zeros(30, 2), "means"),
        (1, torch.zeros(30, 3), "quats"),
        (2, torch.zeros(29, 3), "scales"),
        (3, torch.zeros(30, 1), "opacities"),
        (4, torch.zeros(30, 5, 3), "SH coefficient count"),
        (5, torch.zeros(1, 3, 4), "viewmats"),
        (6, torch.zeros(2, 3, 3), "Ks"),
    ],
)
def test_bad_shapes_raise_one_clear_error(idx, bad, match):
    args = list(_scene())
    args[idx] = bad.to(torch.float64)
    with pytest.raises(ValueError, match=match):
        rasterize(*args, 40, 30)


def test_bad_scalars():
    with pytest.raises(ValueError, match="positive"):
        rasterize(*_scene(), 0, 30)
    with pytest.raises(ValueError, match="backgrounds"):
        rasterize(*_scene(), 40, 30, backgrounds=torch.zeros(1, 4, dtype=torch.float64))
    with pytest.raises(ValueError, match="top_k"):
        rasterize(*_scene(), 40, 30, top_k=-1)
    sh = random_scene(30, 0, sh=1)
    with pytest.raises(ValueError, match="sh_degree"):
        rasterize(*sh, 40, 30, sh_degree=2)
    with pytest.raises(ValueError, match="sh_degree given"):
        rasterize(*_scene(), 40, 30, sh_degree=0)


def test_topk_from_pairs_matches_cpu_backend_over_two_batches():
    """Feed the blended (pixel, Gaussian) pairs in two depth batches, as gsplat's indices path does."""
    W, H, K = 40, 30, 3
    scene = random_scene(60, 1, W=W, H=H)
    full = rasterize(*scene, W, H, top_k=60, backend="torch")
    ref = rasterize(*scene, W, H, top_k=K, backend="torch")
    means, quats, scales, opac, _, vm, Ks = scene
    pr = project_gaussians(means, covariance_3d(quats, scales), vm, Ks, W, H, 0.3, 0.01, 1e10)
    ids = full.topk_ids[0].reshape(H * W, -1)
    pix = torch.arange(H * W)[:, None].expand_as(ids)[ids >= 0]
    gid = ids[ids >= 0]
    px, py = (pix % W).double() + 0.5, (pix // W).double() + 0.5
    dx, dy = pr.means2d[0, gid, 0] - px, pr.means2d[0, gid, 1] - py
    a, b, c = pr.conics[0, gid].unbind(-1)
    alpha = torch.clamp_max(opac[gid] * torch.exp(-(0.5 * (a * dx * dx + c * dy * dy) + b * dx * dy)), 0.999)
    rank = front_to_back_rank(pr.depths.detach())[0, gid]
    T = torch.ones(H * W, dtype=torch.float64)
    bi = torch.full((H * W, K), -1, dtype=torch.int64)
    bw = torch.zeros(H * W, K, dtype=torch.float64)
    br = torch.zeros(H * W, K, dtype=torch.int64)
    cut = 30
    for sel in (rank < cut, rank >= cut):
        T, bi, bw, br = topk_from_pairs(pix[sel], gid[sel], alpha[sel].detach(), rank[sel], T, bi, bw, br)
    assert torch.equal(bi.reshape(1, H, W, K), ref.topk_ids)
    assert torch.allclose(bw.reshape(1, H, W, K), ref.topk_weights, atol=1e-10)
    assert torch.allclose(1 - T.reshape(1, H, W, 1), ref.alphas.detach(), atol=1e-10)
