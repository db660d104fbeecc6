"""The compiled CPU backend (numba) against the brute-force reference and the PyTorch backend: outputs, top-K,
radii and every gradient (float64 to rounding, float32 to its precision), gradcheck, tile sizes, edge cases."""

from __future__ import annotations

import pytest
import torch

from fastflowgs.render import rasterize
from fastflowgs.render.reference import random_scene, render_brute_force

pytest.importorskip("numba")

TOL = 1e-9  # float64: both sum the same terms in a different order


def _run(scene, W, H, backend, weights=None, **kw):
    params = [x.clone().requires_grad_() for x in scene[:5]]
    out = rasterize(*params, *scene[5:], W, H, backend=backend, **kw)
    if weights is None:
        g = torch.Generator().manual_seed(7)
        weights = [torch.randn(t.shape, generator=g, dtype=t.dtype) for t in (out.colors, out.alphas, out.depths)]
    loss = sum((t * w).sum() for t, w in zip((out.colors, out.alphas, out.depths), weights, strict=True))
    out.means2d.retain_grad()
    loss.backward()
    return out, [p.grad for p in params], out.means2d.grad, weights


def _close(a, b, tol):
    a, b = a.detach(), b.detach()
    scale = max(float(b.abs().max()), 1.0)
    return float((a - b).abs().max()) <= tol * scale


@pytest.mark.parametrize("seed", range(5))
def test_matches_brute_force_and_torch_backend(seed):
    W, H = (40, 30) if seed % 2 else (37, 23)
    scene = random_scene(80, seed, W=W, H=H, C=1 + seed % 3, sh=None if seed % 2 else 2)
    bg = torch.rand(scene[5].shape[0], 3, dtype=torch.float64) if seed % 3 == 0 else None
    nb, g_nb, m2d_nb, w = _run(scene, W, H, "numba", top_k=5, backgrounds=bg)
    th, g_th, m2d_th, _ = _run(scene, W, H, "torch", weights=w, top_k=5, backgrounds=bg)
    ref = render_brute_force(*scene, W, H, backgrounds=bg, top_k=5)
    assert nb.backend == "numba" and nb.alphas.max() > 0.5
    assert torch.equal(nb.radii, ref.radii)
    for a, b in ((nb.colors, ref.colors), (nb.alphas, ref.alphas), (nb.depths, ref.depths),
                 (nb.topk_weights, ref.topk_weights)):
        assert _close(a, b, 1e-5)
    assert torch.equal(nb.topk_ids, ref.topk_ids)
    for a, b in ((nb.colors, th.colors), (nb.alphas, th.alphas), (nb.depths, th.depths)):
        assert _close(a, b, TOL)
    for name, a, b in zip(("means", "quats", "scales", "opacities", "colors"), g_nb, g_th, strict=True):
        assert _close(a, b, TOL), name
    visible = nb.radii > 0
    assert _close(m2d_nb[visible], m2d_th[visible], TOL)


def test_float32_agrees_with_torch_backend():
    scene = random_scene(400, 31, W=64, H=48, C=3, sh=1, dtype=torch.float32, extreme=False)
    nb, g_nb, _, w = _run(scene, 64, 48, "numba", top_k=3)
    th, g_th, _, _ = _run(scene, 64, 48, "torch", weights=w, top_k=3)
    assert nb.colors.dtype == torch.float32
    assert _close(nb.colors, th.colors, 1e-5) and _close(nb.depths, th.depths, 1e-5)
    assert (nb.topk_ids == th.topk_ids).float().mean() > 0.999  # ties at float32 rounding may swap
    for name, a, b in zip(("means", "quats", "scales", "opacities", "colors"), g_nb, g_th, strict=True):
        assert _close(a, b, 1e-4), name


def test_gradcheck():
    scene = random_scene(14, 4, W=18, H=14, C=2, sh=1, extreme=False)
    g = torch.Generator().manual_seed(0)
    wc, wa, wd = (torch.randn(2, 14, 18, k, generator=g, dtype=torch.float64) for k in (3, 1, 1))

    def f(*p):
        out = rasterize(*p, *scene[5:], 18, 14, backend="numba")
        return (out.colors * wc).sum() + (out.alphas * wa).sum() + (out.depths * wd).sum()

    params = tuple(x.clone().requires_grad_() for x in scene[:5])
    assert torch.autograd.gradcheck(f, params, eps=1e-6, atol=1e-6, rtol=1e-4, fast_mode=True)


@pytest.mark.parametrize("tile_size", [1, 2, 4, 8, 16])
def test_tile_size_does_not_change_the_result(tile_size):
    scene = random_scene(50, 11, W=35, H=27)
    ref = render_brute_force(*scene, 35, 27, top_k=3)
    out = rasterize(*scene, 35, 27, top_k=3, backend="numba", tile_size=tile_size)
    assert _close(out.colors, ref.colors, 1e-5) and torch.equal(out.topk_ids, ref.topk_ids)


def test_empty_culled_and_auto():
    scene = random_scene(20, 2)
    empty = [x[:0] for x in scene[:5]] + list(scene[5:])
    out = rasterize(*empty, 20, 10, top_k=2, backend="numba")
    assert out.alphas.abs().max() == 0 and (out.topk_ids == -1).all()
    behind = [x.clone() for x in scene[:5]]
    behind[0][:, 2] = -5.0
    out = rasterize(*behind, *scene[5:], 20, 10, backend="numba")
    assert out.alphas.abs().max() == 0 and (out.radii == 0).all()
    assert rasterize(*scene, 20, 10).backend == "numba"  # auto on CPU tensors
    vm = scene[5].clone().requires_grad_()
    assert rasterize(*scene[:5], vm, scene[6], 20, 10).backend == "torch"  # camera gradients: the torch backend
    with pytest.raises(ValueError, match="viewmats"):
        rasterize(*scene[:5], vm, scene[6], 20, 10, backend="numba")
    with pytest.raises(ValueError, match="tile_size"):
        rasterize(*scene, 20, 10, backend="numba", tile_size=3)
