"""Gradients of the CPU backend: finite differences (float64 gradcheck) and the brute-force autograd."""

from __future__ import annotations

import pytest
import torch

from fastflowgs.render import rasterize
from fastflowgs.render.reference import random_scene, render_brute_force

W, H = 18, 14


def _small_scene(seed: int, sh: int | None = None):
    g = torch.Generator().manual_seed(seed)
    dt = torch.float64
    N = 10
    means = torch.randn(N, 3, generator=g, dtype=dt) * torch.tensor([0.7, 0.5, 0.3], dtype=dt)
    means[:, 2] += 3.0
    quats = torch.randn(N, 4, generator=g, dtype=dt)
    scales = torch.rand(N, 3, generator=g, dtype=dt) * 0.2 + 0.05
    opac = torch.rand(N, generator=g, dtype=dt) * 0.8 + 0.1
    colors = (
        torch.rand(N, 3, generator=g, dtype=dt)
        if sh is None
        else torch.randn(N, (sh + 1) ** 2, 3, generator=g, dtype=dt) * 0.3
    )
    bg = torch.rand(1, 3, generator=g, dtype=dt)
    vm = torch.eye(4, dtype=dt)[None]
    K = torch.tensor([[[0.9 * W, 0, W / 2], [0, 0.9 * W, H / 2], [0, 0, 1]]], dtype=dt)
    wts = [torch.randn(1, H, W, c, generator=g, dtype=dt) for c in (3, 1, 1)]
    return (means, quats, scales, opac, colors, bg), (vm, K), wts


def _loss(params, cams, wts, **kw):
    m, q, s, o, c, bg = params
    out = rasterize(m, q, s, o, c, *cams, W, H, backgrounds=bg, backend="torch", **kw)
    return (out.colors * wts[0]).sum() + (out.alphas * wts[1]).sum() + (out.depths * wts[2]).sum()


@pytest.mark.parametrize("sh", [None, 3])
def test_gradcheck_every_parameter(sh):
    params, cams, wts = _small_scene(0 if sh is None else 1, sh)
    params = tuple(p.clone().requires_grad_() for p in params)
    out = rasterize(*params[:5], *cams, W, H, backend="torch")
    assert out.alphas.max() > 0.5
    assert torch.autograd.gradcheck(
        lambda *p: _loss(p, cams, wts), params, eps=1e-6, atol=1e-6, rtol=1e-4, fast_mode=True
    )


def test_gradcheck_with_tiny_tiles_and_many_chunks():
    params, cams, wts = _small_scene(2)
    params = tuple(p.clone().requires_grad_() for p in params)
    f = lambda *p: _loss(p, cams, wts, tile_size=2, max_pairs=16)  # noqa: E731
    assert torch.autograd.gradcheck(f, params, eps=1e-6, atol=1e-6, rtol=1e-4, fast_mode=True)


def test_recomputed_backward_equals_saved_backward():
    params, cams, wts = _small_scene(4)
    grads = []
    for budget in (1 << 24, 0):  # keep every bucket's intermediates / recompute all of them
        leaves = tuple(p.clone().requires_grad_() for p in params)
        _loss(leaves, cams, wts, max_pairs=64, save_budget=budget).backward()
        grads.append([t.grad for t in leaves])
    for a, b in zip(*grads, strict=True):
        assert torch.equal(a, b)


def test_gradients_match_brute_force_autograd():
    scene = random_scene(60, 4, C=2, sh=2)
    leaves = [t.clone().requires_grad_() for t in scene[:5]]
    bg = torch.rand(2, 3, dtype=torch.float64, requires_grad=True)
    g = torch.Generator().manual_seed(9)
    wc, wa, wd = (torch.randn(2, 30, 40, c, generator=g, dtype=torch.float64) for c in (3, 1, 1))
    grads = []
    for fn in (lambda *a, **k: rasterize(*a, backend="torch", **k), render_brute_force):
        out = fn(*leaves, *scene[5:], 40, 30, backgrounds=bg)
        out.means2d.retain_grad()
        loss = (out.colors * wc).sum() + (out.alphas * wa).sum() + (out.depths * wd).sum()
        loss.backward()
        grads.append([t.grad.clone() for t in leaves] + [bg.grad.clone(), out.means2d.grad.clone()])
        for t in [*leaves, bg]:
            t.grad = None
    names = ["means", "quats", "scales", "opacities", "sh", "backgrounds", "means2d"]
    for name, a, b in zip(names, *grads, strict=True):
        assert a.abs().max() > 0, name
        assert torch.allclose(a, b, atol=1e-8, rtol=1e-6), f"{name}: {(a - b).abs().max()}"


def test_topk_outputs_carry_no_gradient_and_do_not_break_backward():
    params, cams, wts = _small_scene(3)
    params = tuple(p.clone().requires_grad_() for p in params)
    out = rasterize(*params[:5], *cams, W, H, top_k=4, backend="torch")
    assert not out.topk_weights.requires_grad
    out.colors.sum().backward()
    assert params[0].grad is not None and params[0].grad.abs().max() > 0


@pytest.mark.slow
@pytest.mark.parametrize("sh", [None, 3])
def test_gradcheck_full_jacobian(sh):
    params, cams, wts = _small_scene(5, sh)
    params = tuple(p.clone().requires_grad_() for p in params)
    assert torch.autograd.gradcheck(lambda *p: _loss(p, cams, wts), params, eps=1e-6, atol=1e-6, rtol=1e-4)
