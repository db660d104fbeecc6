"""SH evaluation against the closed-form complex spherical harmonics (scipy)."""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch

from fastflowgs.render.sh import eval_sh, sh_basis, sh_degree_from_bases, sh_to_color

scipy_special = pytest.importorskip("scipy.special")


def _real_sh_scipy(l: int, m: int, theta: np.ndarray, phi: np.ndarray) -> np.ndarray:
    """Real SH with the Condon-Shortley phase (the 3DGS / gsplat convention), from complex Y_l^m."""
    if hasattr(scipy_special, "sph_harm_y"):
        Y = scipy_special.sph_harm_y(l, abs(m), theta, phi)
    else:  # older scipy: sph_harm(m, l, azimuth, polar)
        Y = scipy_special.sph_harm(abs(m), l, phi, theta)
    if m > 0:
        return math.sqrt(2) * Y.real
    if m < 0:
        return math.sqrt(2) * Y.imag
    return Y.real


def test_basis_matches_closed_form_all_degrees():
    rng = np.random.default_rng(0)
    d = rng.normal(size=(200, 3))
    d /= np.linalg.norm(d, axis=1, keepdims=True)
    theta = np.arccos(np.clip(d[:, 2], -1, 1))
    phi = np.arctan2(d[:, 1], d[:, 0])
    got = sh_basis(3, torch.from_numpy(d)).numpy()
    for l in range(4):
        for m in range(-l, l + 1):
            k = l * l + l + m
            np.testing.assert_allclose(got[:, k], _real_sh_scipy(l, m, theta, phi), atol=1e-12, err_msg=f"l={l} m={m}")


def test_basis_known_values_and_normalisation():
    b = sh_basis(1, torch.tensor([[0.0, 0.0, 2.0]], dtype=torch.float64))[0]  # non-unit: normalised
    c1 = math.sqrt(3 / (4 * math.pi))
    np.testing.assert_allclose(b.numpy(), [0.5 / math.sqrt(math.pi), 0.0, c1, 0.0], atol=1e-12)
    # orthonormality by Monte Carlo over the sphere
    g = torch.Generator().manual_seed(1)
    d = torch.randn(400000, 3, generator=g, dtype=torch.float64)
    B = sh_basis(3, d)
    gram = (B.T @ B) * (4 * math.pi / d.shape[0])
    assert torch.allclose(gram, torch.eye(16, dtype=torch.float64), atol=0.02)


def test_lower_degree_ignores_extra_coefficients_and_color_clamp():
    g = torch.Generator().manual_seed(2)
    d = torch.randn(10, 3, generator=g, dtype=torch.float64)
    co = torch.randn(10, 16, 3, generator=g, dtype=torch.float64)
    low = eval_sh(1, d, co)
    assert torch.allclose(low, eval_sh(1, d, co[:, :4]))
    assert not torch.allclose(low, eval_sh(3, d, co))
    dc_only = torch.zeros(1, 1, 3, dtype=torch.float64)
    dc_only[0, 0] = torch.tensor([-10.0, 0.0, 1.0])
    col = sh_to_color(0, torch.tensor([[1.0, 0, 0]], dtype=torch.float64), dc_only)
    np.testing.assert_allclose(col[0].numpy(), [0.0, 0.5, 0.5 + 0.28209479177387814], atol=1e-12)


def test_sh_gradients():
    g = torch.Generator().manual_seed(3)
    d = torch.randn(6, 3, generator=g, dtype=torch.float64, requires_grad=True)
    co = torch.randn(6, 16, 3, generator=g, dtype=torch.float64, requires_grad=True)
    assert torch.autograd.gradcheck(lambda a, b: eval_sh(3, a, b), (d, co))


def test_degree_from_bases():
    assert [sh_degree_from_bases(k) for k in (1, 4, 9, 16)] == [0, 1, 2, 3]
    with pytest.raises(ValueError):
        sh_degree_from_bases(5)


@pytest.mark.parametrize("degree", [0, 1, 2, 3])
def test_compiled_sh_colors_equal_torch_path(degree):
    """render.sh_numba (the numba backend's colours) against sh_to_color toward each camera centre: values and
    gradients to means and coefficients, with clamped colours and coefficients beyond the degree present."""
    from fastflowgs.render.sh_numba import sh_colors_cpu

    g = torch.Generator().manual_seed(10 + degree)
    means = torch.randn(300, 3, generator=g, dtype=torch.float64, requires_grad=True)
    co = 0.6 * torch.randn(300, 16, 3, generator=g, dtype=torch.float64)
    co[:, 0] *= 4  # so that some colours clamp at every degree
    co.requires_grad_(True)
    centers = 3 * torch.randn(4, 3, generator=g, dtype=torch.float64)
    upstream = torch.randn(4, 300, 3, generator=g, dtype=torch.float64)
    ref = sh_to_color(degree, means[None] - centers[:, None], co[None])
    assert 0.01 < float((ref == 0).double().mean()) < 0.5  # both sides of the clamp are exercised
    ref_gm, ref_gc = torch.autograd.grad(ref, (means, co), upstream, allow_unused=True)
    got = sh_colors_cpu(degree, means, co, centers)
    gm, gc = torch.autograd.grad(got, (means, co), upstream)
    torch.testing.assert_close(got, ref, atol=1e-12, rtol=0)
    torch.testing.assert_close(gm, torch.zeros_like(means) if ref_gm is None else ref_gm, atol=1e-12, rtol=0)
    torch.testing.assert_close(gc, ref_gc, atol=1e-12, rtol=0)
    small = (means[:12].detach().clone().requires_grad_(True), co[:12].detach().clone().requires_grad_(True))
    assert torch.autograd.gradcheck(lambda m, c: sh_colors_cpu(degree, m, c, centers), small)


def test_compiled_sh_colors_reject_bad_input():
    from fastflowgs.render.sh_numba import sh_colors_cpu

    with pytest.raises(ValueError, match="needs 9 SH coefficients"):
        sh_colors_cpu(2, torch.zeros(3, 3), torch.zeros(3, 4, 3), torch.zeros(1, 3))
    with pytest.raises(ValueError, match="0..3"):
        sh_colors_cpu(4, torch.zeros(3, 3), torch.zeros(3, 25, 3), torch.zeros(1, 3))
