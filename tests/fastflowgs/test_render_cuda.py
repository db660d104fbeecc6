"""Parity of the gsplat CUDA backend with the PyTorch backend (needs CUDA and gsplat; skipped elsewhere)."""

from __future__ import annotations

import importlib.util

import pytest
import torch

from fastflowgs.render import rasterize
from fastflowgs.render.reference import random_scene

pytestmark = [
    pytest.mark.cuda,
    pytest.mark.skipif(not torch.cuda.is_available(), reason="needs a CUDA device"),
    pytest.mark.skipif(importlib.util.find_spec("gsplat") is None, reason="needs gsplat (pip install monaco4d[gpu])"),
]


def _both(scene, W, H, **kw):
    cpu = [t.detach().float().cuda().requires_grad_() for t in scene[:5]] + [t.float().cuda() for t in scene[5:]]
    gs = [t.detach().float().cuda().requires_grad_() for t in scene[:5]] + [t.float().cuda() for t in scene[5:]]
    a = rasterize(*cpu, W, H, backend="torch", **kw)
    b = rasterize(*gs, W, H, backend="gsplat", **kw)
    return a, b, cpu, gs


@pytest.mark.parametrize("sh", [None, 3])
def test_images_match_gsplat(sh):
    scene = random_scene(300, 0, W=96, H=64, C=2, sh=sh, extreme=True)
    a, b, *_ = _both(scene, 96, 64, top_k=4)
    assert (a.radii != b.radii).float().mean() < 0.01
    assert (a.colors - b.colors).abs().max() < 2e-3
    assert (a.alphas - b.alphas).abs().max() < 2e-3
    valid = a.alphas > 0.05
    assert ((a.depths - b.depths).abs()[valid]).max() < 1e-2
    agree = (a.topk_ids == b.topk_ids).float().mean()
    assert agree > 0.98, agree
    assert (a.topk_weights - b.topk_weights).abs().max() < 2e-3


@pytest.mark.parametrize("method", ["indices", "contributing"])
def test_topk_methods(method):
    scene = random_scene(200, 1, W=64, H=48)
    cpu = [t.float().cuda() for t in scene]
    a = rasterize(*cpu, 64, 48, backend="torch", top_k=3)
    b = rasterize(*cpu, 64, 48, backend="gsplat", top_k=3, topk_method=method)
    assert (a.topk_ids == b.topk_ids).float().mean() > 0.98


def test_gradients_match_gsplat():
    scene = random_scene(200, 2, W=64, H=48, sh=1)
    a, b, pa, pb = _both(scene, 64, 48)
    g = torch.Generator(device="cuda").manual_seed(0)
    wc = torch.randn(a.colors.shape, generator=g, device="cuda")
    for out in (a, b):
        out.means2d.retain_grad()
        ((out.colors * wc).sum() + out.alphas.sum()).backward()
    for x, y in zip(pa, pb, strict=True):
        if x.grad is None:
            continue
        scale = y.grad.abs().max().clamp_min(1e-6)
        assert ((x.grad - y.grad).abs().max() / scale) < 5e-2
    assert ((a.means2d.grad - b.means2d.grad).abs().max() / b.means2d.grad.abs().max()) < 5e-2
