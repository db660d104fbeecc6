"""Losses (SSIM against scikit-image), Adam row surgery under densification, a 2-view toy fit."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from fastflowgs.gaussians import GaussianArrays, GaussianSet
from fastflowgs.optim import (
    DEFAULT_LRS,
    DensifyStrategy,
    GaussianOptimizer,
    clone_gaussians,
    depth_loss,
    exponential_lr,
    photometric_loss,
    psnr,
    split_gaussians,
    ssim,
)
from fastflowgs.render import rasterize
from monaco4d.cameras import intrinsics_from_hfov, look_at


@pytest.mark.parametrize("shape", [(2, 30, 41, 3), (1, 140, 37, 3), (1, 20, 150, 3)])  # band / conv per axis
def test_ssim_matches_skimage(shape):
    from skimage.metrics import structural_similarity

    rng = np.random.default_rng(3)
    a = rng.random(shape)
    b = np.clip(a + rng.normal(0, 0.1, a.shape), 0, 1)
    got = ssim(torch.tensor(a), torch.tensor(b))
    want = np.mean([structural_similarity(a[i], b[i], gaussian_weights=True, sigma=1.5, use_sample_covariance=False,
                                          data_range=1.0, channel_axis=-1) for i in range(shape[0])])
    assert abs(float(got) - want) < 1e-6
    assert float(ssim(torch.tensor(a), torch.tensor(a))) == pytest.approx(1.0, abs=1e-9)


def test_photometric_loss_masked_value():
    rng = np.random.default_rng(4)
    a, b = torch.tensor(rng.random((1, 24, 16, 3))), torch.tensor(rng.random((1, 24, 16, 3)))
    mask = torch.zeros(1, 24, 16, dtype=torch.bool)
    mask[0, 4:9, 2:12] = True
    l1 = (a - b).abs().mean(-1)[mask].mean()
    assert float(photometric_loss(a, b, mask, lambda_ssim=0.0)) == pytest.approx(float(l1), rel=1e-12)
    # pixels farther than the SSIM window's radius (5 px) from the mask do not change the loss
    b2 = b.clone()
    b2[0, 14:] = 0.0
    assert float(photometric_loss(a, b, mask)) == pytest.approx(float(photometric_loss(a, b2, mask)), rel=1e-6)
    assert psnr(a, a) == 100.0


def test_depth_loss_against_a_per_pixel_loop():
    """Mean of min(|D - D_ref| / D_ref, 1) over mask & finite positive reference & alpha > 1e-3; its gradient."""
    rng = np.random.default_rng(7)
    shape = (2, 9, 13)
    depth = torch.tensor(rng.uniform(0.5, 30, shape), requires_grad=True)
    ref = rng.uniform(1, 20, shape)
    ref[0, 0, :5] = np.inf  # sky
    ref[1, 2, :3] = 0.0  # no reading
    ref[1, 3, 4] = -1.0
    alpha = rng.uniform(0, 1, shape)
    alpha[0, 4, :] = 1e-4  # the layer does not cover these pixels
    mask = rng.random(shape) > 0.2
    loss = depth_loss(depth, torch.tensor(alpha), torch.tensor(ref), torch.tensor(mask))
    vals, grads = [], np.zeros(shape)
    d = depth.detach().numpy()
    for idx in np.ndindex(*shape):
        if mask[idx] and np.isfinite(ref[idx]) and ref[idx] > 0 and alpha[idx] > 1e-3:
            rel = abs(d[idx] - ref[idx]) / ref[idx]
            vals.append(min(rel, 1.0))
            grads[idx] = np.sign(d[idx] - ref[idx]) / ref[idx] if rel < 1.0 else 0.0
    assert len(vals) > 100 and any(v == 1.0 for v in vals)  # some errors clip
    assert float(loss) == pytest.approx(float(np.mean(vals)), rel=1e-12)
    loss.backward()
    np.testing.assert_allclose(depth.grad.numpy(), grads / len(vals), rtol=1e-12, atol=1e-15)
    assert torch.isfinite(depth.grad).all()
    # nothing counts: zero, and a zero gradient
    depth.grad = None
    none = depth_loss(depth, torch.zeros(shape, dtype=torch.float64), torch.tensor(ref), torch.tensor(mask))
    none.backward()
    assert float(none) == 0.0 and not depth.grad.any()
    with pytest.raises(AssertionError):
        depth_loss(depth, torch.tensor(alpha), torch.tensor(ref[:1]), torch.tensor(mask))


def _set(n: int, seed: int = 0) -> GaussianSet:
    rng = np.random.default_rng(seed)
    g = GaussianArrays(means=rng.normal(0, 0.3, (n, 3)) + [0, 0, 4], quats=rng.normal(size=(n, 4)),
                       log_scales=np.log(rng.uniform(0.05, 0.2, (n, 3))), opacity_logits=rng.normal(0, 1, n),
                       sh=rng.normal(0, 0.5, (n, 4, 3)))
    return GaussianSet.from_arrays(g, dtype=torch.float64, instance=1)


def _cams(c: int):
    K = torch.tensor(np.stack([intrinsics_from_hfov(60, 32, 24)] * c))
    vms = torch.tensor(np.stack([look_at([1.5 * np.sin(a), -1.5 * np.cos(a), 0.3], [0, 0, 4])
                                 for a in np.linspace(-0.3, 0.3, c)]))
    return vms, K


def _render(gs: GaussianSet, vms, Ks):
    return rasterize(**gs.render_args(), viewmats=vms, Ks=Ks, width=32, height=24)


def test_densify_keeps_adam_state_aligned():
    gs = _set(12)
    opt = GaussianOptimizer(gs, DEFAULT_LRS)
    vms, Ks = _cams(2)
    _render(gs, vms, Ks).colors.sum().backward()
    opt.step()
    parent = {n: opt.opt.state[gs.params[n]]["exp_avg"][[1, 2]].clone() for n in opt.names}
    clone_gaussians(opt, torch.tensor([1, 2]))
    assert len(opt.gs) == 14
    pre_split = opt.gs.params["log_scales"].detach()[[0, 5]].clone()
    split_gaussians(opt, torch.tensor([0, 5]), generator=torch.Generator().manual_seed(0))
    assert len(opt.gs) == 16  # -2 + 4
    for n in opt.names:
        p = opt.gs.params[n]
        st = opt.opt.state[p]
        assert st["exp_avg"].shape == p.shape and st["exp_avg_sq"].shape == p.shape
        # after the split rows 0 and 5 are gone: clones (old rows 12, 13) are now rows 10, 11; split rows are last 4
        assert torch.equal(st["exp_avg"][10:12], parent[n])
        assert torch.count_nonzero(st["exp_avg"][-4:]) == 0
        assert opt.opt.param_groups[opt.names.index(n)]["params"][0] is p
    assert opt.gs.instance.shape == (16,)
    # split children: scales divided by 1.6
    assert torch.allclose(opt.gs.params["log_scales"][-4:-2], pre_split - np.log(1.6))
    assert torch.allclose(opt.gs.params["log_scales"][-2:], pre_split - np.log(1.6))
    opt.keep(torch.arange(16) % 3 != 0)
    for n in opt.names:
        assert opt.opt.state[opt.gs.params[n]]["exp_avg"].shape[0] == len(opt.gs)
    opt.zero_grad()
    _render(opt.gs, vms, Ks).colors.sum().backward()
    opt.step()  # Adam still runs with the rewritten rows


def test_strategy_refines_by_accumulated_gradient():
    gs = _set(20, seed=1)
    opt = GaussianOptimizer(gs, DEFAULT_LRS)
    vms, Ks = _cams(2)
    strat = DensifyStrategy(scene_scale=1.0, refine_start=2, refine_every=2, refine_stop=100, grow_grad2d=0.0,
                            grow_scale3d=0.1, prune_opa=0.0, prune_scale3d=1e9, max_growth=10.0)
    out = _render(opt.gs, vms, Ks)
    strat.step_pre_backward(out)
    out.colors.sum().backward()
    strat.step_post_backward(opt, out, 0, 32, 24)
    out = _render(opt.gs, vms, Ks)
    strat.step_pre_backward(out)
    out.colors.sum().backward()
    visible = (out.radii > 0).any(0)
    big = opt.gs.scales().detach().max(-1).values > 0.1
    changes = strat.step_post_backward(opt, out, 1, 32, 24)
    assert changes["cloned"] == int((visible & ~big).sum()) and changes["split"] == int((visible & big).sum())
    assert len(opt.gs) == 20 + changes["cloned"] + changes["split"]


def test_exponential_lr_endpoints():
    f = exponential_lr(1e-2, 1e-4, 10)
    assert f(0) == pytest.approx(1e-2) and f(10) == pytest.approx(1e-4) and f(5) == pytest.approx(1e-3)


def test_two_view_toy_scene_fits_target():
    """A perturbed copy of a 40-Gaussian scene is fitted to two views' target renders: PSNR >= 35 dB (from < 28)."""
    torch.manual_seed(0)
    target = _set(40, seed=2)
    vms, Ks = _cams(2)
    with torch.no_grad():
        gt = _render(target, vms, Ks).colors.clamp(0, 1)
    start = target.clone()
    gen = torch.Generator().manual_seed(5)
    start.params["means"] += 0.1 * torch.randn(40, 3, generator=gen, dtype=torch.float64)
    start.params["sh0"] += 1.0 * torch.randn(40, 1, 3, generator=gen, dtype=torch.float64)
    start.params["opacity_logits"] -= 1.0
    lrs = dict(DEFAULT_LRS, means=2e-3, sh0=2e-2, opacity_logits=2e-2)
    opt = GaussianOptimizer(start, lrs)
    with torch.no_grad():
        before = psnr(_render(opt.gs, vms, Ks).colors.clamp(0, 1), gt)
    for _ in range(150):
        loss = photometric_loss(_render(opt.gs, vms, Ks).colors, gt)
        opt.zero_grad()
        loss.backward()
        opt.step()
    with torch.no_grad():
        after = psnr(_render(opt.gs, vms, Ks).colors.clamp(0, 1), gt)
    assert before < 28.0
    assert after >= 35.0 and after - before >= 10.0, (before, after)


@pytest.mark.parametrize("shape", [(2, 12, 17, 3), (1, 9, 140, 3)])  # banded matmul / convolution along W
def test_ssim_map_backward_gradcheck(shape):
    from fastflowgs.optim.losses import ssim_map

    g = torch.Generator().manual_seed(5)
    a = torch.rand(shape, generator=g, dtype=torch.float64, requires_grad=True)
    b = torch.rand(shape, generator=g, dtype=torch.float64)
    w = torch.rand(shape[:3], generator=g, dtype=torch.float64)
    assert torch.autograd.gradcheck(lambda x: (ssim_map(x, b) * w).sum(), (a,), eps=1e-6, atol=1e-7, rtol=1e-5)


@pytest.mark.parametrize("shape", [(2, 30, 41, 3), (1, 5, 3, 3), (3, 9, 140, 3)])
@pytest.mark.parametrize("mask_kind", ["none", "bool", "float"])
def test_fused_loss_equals_torch_path(shape, mask_kind):
    """The compiled CPU loss (optim/loss_numba.py) gives the torch path's value and gradient."""
    g = torch.Generator().manual_seed(11)
    b = torch.rand(shape, generator=g, dtype=torch.float64)
    a0 = (b + 0.2 * torch.randn(shape, generator=g, dtype=torch.float64)).clamp(0, 1)
    mask = {"none": None, "bool": torch.rand(shape[:3], generator=g) > 0.4,
            "float": torch.rand(shape[:3], generator=g, dtype=torch.float64)}[mask_kind]
    for dtype, tol in ((torch.float64, 1e-12), (torch.float32, 2e-6)):
        res = []
        for fused in (False, True):
            a = a0.to(dtype).detach().clone().requires_grad_(True)
            loss = photometric_loss(a, b.to(dtype), mask, fused=fused)
            loss.backward()
            res.append((float(loss.detach()), a.grad))
        (l_ref, g_ref), (l_got, g_got) = res
        assert l_got == pytest.approx(l_ref, rel=tol, abs=tol)
        assert float((g_got - g_ref).abs().max()) <= tol * max(float(g_ref.abs().max()), 1e-30)


def test_fused_loss_gradcheck_and_skimage_value():
    from skimage.metrics import structural_similarity

    g = torch.Generator().manual_seed(12)
    a = torch.rand((2, 8, 13, 3), generator=g, dtype=torch.float64, requires_grad=True)
    b = torch.rand((2, 8, 13, 3), generator=g, dtype=torch.float64)
    w = torch.rand((2, 8, 13), generator=g, dtype=torch.float64)
    assert torch.autograd.gradcheck(lambda x: photometric_loss(x, b, w, fused=True), (a,), eps=1e-6, atol=1e-8)
    # lambda 1 over the pixels a whole window covers: 1 - loss is scikit-image's SSIM
    rng = np.random.default_rng(13)
    x = rng.random((1, 40, 33, 3))
    y = np.clip(x + rng.normal(0, 0.1, x.shape), 0, 1)
    inner = torch.zeros((1, 40, 33), dtype=torch.bool)
    inner[:, 5:-5, 5:-5] = True
    got = 1 - float(photometric_loss(torch.tensor(x), torch.tensor(y), inner, lambda_ssim=1.0, fused=True))
    want = structural_similarity(x[0], y[0], gaussian_weights=True, sigma=1.5, use_sample_covariance=False,
                                 data_range=1.0, channel_axis=-1)
    assert got == pytest.approx(want, abs=1e-9)
