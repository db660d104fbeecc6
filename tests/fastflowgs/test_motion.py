"""fastflowgs.motion: each stage against an independent form (cv2, Monte-Carlo, direct least squares, brute force)."""

from __future__ import annotations

import math

import cv2
import numpy as np
import pytest
import torch

from fastflowgs.motion import (
    associate,
    collinear_keep,
    fuse,
    identify_dynamic,
    invalid_fallback,
    mask_counts,
    pixel_rays,
    process_noise,
    project,
    select_uncertain,
    triangulate,
    validate_counts,
    weighted_dlt,
)
from fastflowgs.render import rasterize
from monaco4d.cameras import intrinsics_from_hfov, look_at

T = torch.float64


def _rig(n_views: int, radius: float = 10.0, seed: int = 0, W: int = 64, H: int = 48, azimuths=None):
    """n_views cameras on a ring around the origin looking at it: Ks [V,3,3], w2cs [V,4,4]."""
    rng = np.random.default_rng(seed)
    Ks, w2cs = [], []
    for v in range(n_views):
        a = 2 * math.pi * v / n_views + rng.uniform(-0.2, 0.2)
        if azimuths is not None:
            a = math.radians(azimuths[v])
        eye = np.array([radius * math.cos(a), radius * math.sin(a), rng.uniform(1.0, 4.0)])
        w2cs.append(look_at(eye, rng.normal(0, 0.3, 3)))
        Ks.append(intrinsics_from_hfov(rng.uniform(40, 70), W, H))
    return torch.tensor(np.stack(Ks), dtype=T), torch.tensor(np.stack(w2cs), dtype=T)


# ----------------------------------------------------------------------------- triangulation


def test_equal_weight_dlt_matches_cv2_triangulate_points_on_noiseless_rays():
    Ks, w2cs = _rig(2, seed=1)
    pts = torch.tensor(np.random.default_rng(2).normal(0, 1.0, (50, 3)), dtype=T)
    uv, z = project(pts, Ks, w2cs)  # [2, 50, 2]
    assert bool((z > 0).all())
    Pm = [(Ks[v] @ w2cs[v, :3]).numpy() for v in range(2)]
    X = cv2.triangulatePoints(Pm[0], Pm[1], uv[0].numpy().T.copy(), uv[1].numpy().T.copy())
    X = (X[:3] / X[3]).T
    origins, d = pixel_rays(uv, Ks, torch.linalg.inv(w2cs))
    mean, cov, ok, n, s2 = weighted_dlt(origins, d.permute(1, 0, 2), torch.ones(50, 2, dtype=T))
    assert bool(ok.all()) and bool((n == 2).all())
    np.testing.assert_allclose(mean.numpy(), X, atol=1e-6)
    np.testing.assert_allclose(mean.numpy(), pts.numpy(), atol=1e-6)
    assert float(s2.max()) < 1e-12  # noiseless -> zero residual


def test_weighted_dlt_exact_for_any_weights_and_many_views():
    Ks, w2cs = _rig(6, seed=3)
    pts = torch.tensor(np.random.default_rng(4).normal(0, 1.0, (20, 3)), dtype=T)
    uv, _ = project(pts, Ks, w2cs)
    origins, d = pixel_rays(uv, Ks, torch.linalg.inv(w2cs))
    w = torch.rand(20, 6, dtype=T, generator=torch.Generator().manual_seed(0)) + 0.1
    mean, _, ok, _, _ = weighted_dlt(origins, d.permute(1, 0, 2), w)
    assert bool(ok.all())
    torch.testing.assert_close(mean, pts, atol=1e-9, rtol=0)


def test_weighted_dlt_equals_direct_weighted_least_squares():
    """Noisy rays: the solution minimises sum_v eta_v ||P_v (mu - o_v)||^2, written out with lstsq."""
    rng = np.random.default_rng(5)
    V = 5
    o = rng.normal(0, 5, (V, 3))
    d = rng.normal(0, 1, (V, 3))
    d /= np.linalg.norm(d, axis=1, keepdims=True)
    eta = rng.uniform(0.2, 3.0, V)
    rows = [math.sqrt(eta[v]) * (np.eye(3) - np.outer(d[v], d[v])) for v in range(V)]
    A = np.concatenate(rows)
    b = np.concatenate([rows[v] @ o[v] for v in range(V)])
    ref, res, *_ = np.linalg.lstsq(A, b, rcond=None)
    mean, cov, ok, n, s2 = weighted_dlt(torch.tensor(o), torch.tensor(d)[None], torch.tensor(eta)[None])
    np.testing.assert_allclose(mean[0].numpy(), ref, atol=1e-10)
    np.testing.assert_allclose(float(s2[0]), float(res[0]) / (2 * V - 3), rtol=1e-8)
    np.testing.assert_allclose(cov[0].numpy(), float(s2[0]) * np.linalg.inv(A.T @ A), rtol=1e-8)


def test_covariance_matches_monte_carlo_on_noisy_rays():
    """Eq. 5 with dof = 2n - 3 is unbiased: its mean equals the empirical covariance of the estimates."""
    Ks, w2cs = _rig(4, seed=6)
    c2w = torch.linalg.inv(w2cs)
    origins = c2w[:, :3, 3]
    X = torch.tensor([0.3, -0.2, 0.5], dtype=T)
    eta = torch.tensor([1.0, 0.5, 2.0, 1.5], dtype=T)
    s = 0.01  # m, perpendicular noise std at eta = 1
    S = 40000
    g = torch.Generator().manual_seed(1)
    d0 = X - origins
    d0 = d0 / d0.norm(dim=-1, keepdim=True)
    P = torch.eye(3, dtype=T) - d0[:, :, None] * d0[:, None, :]
    e = torch.randn(S, 4, 3, generator=g, dtype=T)
    e = torch.einsum("vij,svj->svi", P, e) * (s / eta.sqrt())[None, :, None]
    d = X + e - origins
    d = d / d.norm(dim=-1, keepdim=True)
    mean, cov, ok, _, _ = weighted_dlt(origins, d, eta.expand(S, 4))
    assert bool(ok.all())
    emp = torch.cov((mean - X).T)
    pred = cov.mean(0)
    assert float((emp - pred).norm() / pred.norm()) < 0.05
    assert float((mean.mean(0) - X).norm()) < 3 * math.sqrt(float(pred.trace()) / S) + 1e-6


def test_collinear_filter_on_constructed_angles():
    m = torch.tensor([1.0, 0.0, 0.0], dtype=T)
    angles = [5.0, 24.0, 26.0, 60.0, 90.0, 180 - 24.0, 180 - 26.0]
    dirs = torch.tensor([[math.cos(math.radians(a)), math.sin(math.radians(a)), 0.0] for a in angles], dtype=T)
    keep = collinear_keep(m, dirs, 25.0)
    assert keep.tolist() == [False, False, True, True, True, False, True]


def test_25_degree_filter_drops_the_view_whose_ray_follows_the_motion():
    """Gaussian moves along view 0's ray; view 0's tracker sees the depth change as a lateral slip.

    With the filter the estimate is the exact intersection of the other views; without it view 0 biases it.
    """
    Ks, w2cs = _rig(4, seed=8, azimuths=[0, 70, 140, 250])  # every other ray >= 40 degrees from view 0's
    c2w = torch.linalg.inv(w2cs)
    prev = torch.tensor([[0.0, 0.0, 0.5]], dtype=T)
    ray0 = prev[0] - c2w[0, :3, 3]
    new = prev + 0.8 * ray0 / ray0.norm()  # motion collinear with view 0's ray
    uv, _ = project(new, Ks, w2cs)  # [V, 1, 2]
    uv = uv.clone()
    uv[0, 0] += torch.tensor([1.5, -1.0], dtype=T)  # what a tracker reports for motion along the ray
    eta = torch.full((1, 4, 1), 1.0, dtype=T)
    tri = triangulate(uv[None], eta, Ks, c2w, prev, max_angle_deg=25.0)
    assert bool(tri.ok.all()) and int(tri.views[0, 0]) == 3
    torch.testing.assert_close(tri.means[0], new, atol=1e-8, rtol=0)
    off = triangulate(uv[None], eta, Ks, c2w, prev, max_angle_deg=None)
    assert int(off.views[0, 0]) == 4 and float((off.means[0] - new).norm()) > 1e-3


def test_too_few_views_or_parallel_rays_are_not_triangulated():
    Ks, w2cs = _rig(3, seed=9)
    c2w = torch.linalg.inv(w2cs)
    prev = torch.tensor([[0.0, 0.0, 0.0], [0.5, 0.5, 0.5]], dtype=T)
    uv, _ = project(prev + 0.1, Ks, w2cs)
    eta = torch.zeros(1, 3, 2, dtype=T)
    eta[0, 0, 0] = 1.0  # Gaussian 0 seen in one view only
    eta[0, :, 1] = 1.0
    tri = triangulate(uv[None], eta, Ks, c2w, prev)
    assert tri.ok.tolist() == [[False, True]]
    torch.testing.assert_close(tri.means[0, 0], prev[0])  # not triangulated -> previous position
    o = torch.zeros(2, 3, dtype=T)
    o[1, 0] = 1e-9
    d = torch.tensor([[[0.0, 0.0, 1.0], [0.0, 0.0, 1.0]]], dtype=T)
    assert not bool(weighted_dlt(o, d, torch.ones(1, 2, dtype=T))[2][0])


# ----------------------------------------------------------------------------- fusion


def _spd(rng, n, scale):
    A = rng.normal(0, 1, (n, 3, 3))
    return scale * (A @ A.transpose(0, 2, 1) + 0.1 * np.eye(3))


def _whiten(cov):
    return np.linalg.cholesky(np.linalg.inv(cov)).T  # R with R^T R = cov^-1


def test_kalman_update_equals_direct_least_squares_minimiser_of_eq6():
    rng = np.random.default_rng(10)
    N, L, q = 7, 3, 0.3
    prev = rng.normal(0, 1, (N, 3))
    P = _spd(rng, N, 0.05)
    mu_l = prev[None] + rng.normal(0, 0.5, (L, N, 3))
    S_l = np.stack([_spd(rng, N, 0.01 * (l + 1)) for l in range(L)])
    ok = rng.uniform(size=(L, N)) > 0.3
    ok[:, 0] = False  # Gaussian 0: no level
    r = fuse(torch.tensor(prev), torch.tensor(P), torch.tensor(mu_l), torch.tensor(S_l), torch.tensor(ok), q,
             measurement_floor=0.0)  # fmt: skip
    for i in range(N):
        Pm = P[i] + q * q * np.eye(3)
        rows, rhs = [_whiten(Pm)], [_whiten(Pm) @ prev[i]]
        for lv in range(L):
            if ok[lv, i]:
                rows.append(_whiten(S_l[lv, i]))
                rhs.append(_whiten(S_l[lv, i]) @ mu_l[lv, i])
        A, b = np.concatenate(rows), np.concatenate(rhs)
        ref = np.linalg.lstsq(A, b, rcond=None)[0]
        np.testing.assert_allclose(r.means[i].numpy(), ref, atol=1e-10)
        np.testing.assert_allclose(r.cov[i].numpy(), Pm if not ok[:, i].any() else np.linalg.inv(A.T @ A), atol=1e-10)
    assert r.triangulated.tolist() == list(ok.any(0))
    np.testing.assert_allclose(r.means[0].numpy(), prev[0])


def test_sequential_kalman_equals_last_state_of_the_batch_energy_over_all_frames():
    """Eq. 6 over tau = 1..t (random walk + measurements every frame): filtering = batch minimiser's last state."""
    rng = np.random.default_rng(11)
    Tn, q = 5, 0.2
    mu0, P0 = rng.normal(0, 1, 3), _spd(rng, 1, 0.02)[0]
    meas = [mu0 + rng.normal(0, 0.4, 3) * (t + 1) for t in range(Tn)]
    covs = [_spd(rng, 1, 0.03)[0] for _ in range(Tn)]
    mu, P = torch.tensor(mu0)[None], torch.tensor(P0)[None]
    for t in range(Tn):
        r = fuse(mu, P, torch.tensor(meas[t])[None, None], torch.tensor(covs[t])[None, None],
                 torch.ones(1, 1, dtype=torch.bool), q, measurement_floor=0.0)  # fmt: skip
        mu, P = r.means, r.cov
    n = 3 * (Tn + 1)  # states mu_0..mu_T
    rows, rhs = [], []

    def block(i, M):
        R = np.zeros((3, n))
        R[:, 3 * i : 3 * i + 3] = M
        return R

    rows.append(block(0, _whiten(P0)))
    rhs.append(_whiten(P0) @ mu0)
    Wq = np.eye(3) / q
    for t in range(1, Tn + 1):
        rows.append(block(t, Wq) - block(t - 1, Wq))
        rhs.append(np.zeros(3))
        rows.append(block(t, _whiten(covs[t - 1])))
        rhs.append(_whiten(covs[t - 1]) @ meas[t - 1])
    x = np.linalg.lstsq(np.concatenate(rows), np.concatenate(rhs), rcond=None)[0]
    np.testing.assert_allclose(mu[0].numpy(), x[-3:], atol=1e-9)


def test_untriangulated_gaussians_keep_position_and_grow_covariance():
    prev = torch.zeros(2, 3, dtype=T)
    P = torch.eye(3, dtype=T).expand(2, 3, 3) * 0.01
    no = torch.zeros(1, 2, dtype=torch.bool)
    r1 = fuse(prev, P, prev[None] + 1.0, P[None], no, 0.1)
    torch.testing.assert_close(r1.means, prev)
    torch.testing.assert_close(r1.cov, P + 0.01 * torch.eye(3, dtype=T))
    r2 = fuse(r1.means, r1.cov, prev[None] + 1.0, P[None], no, 0.1)
    assert bool((r2.cov.diagonal(dim1=1, dim2=2) > r1.cov.diagonal(dim1=1, dim2=2)).all())


def test_process_noise_is_median_displacement_and_carries_over():
    prev = torch.zeros(4, 3, dtype=T)
    meas = torch.zeros(2, 4, 3, dtype=T)
    meas[0, :, 0] = torch.tensor([1.0, 2.0, 3.0, 100.0], dtype=T)
    meas[1, :, 1] = torch.tensor([5.0, 5.0, 5.0, 5.0], dtype=T)
    ok = torch.tensor([[True, True, True, False], [False, False, False, True]])
    assert process_noise(prev, meas, ok, None) == pytest.approx(np.median([1.0, 2.0, 3.0, 5.0]))
    none = torch.zeros(2, 4, dtype=torch.bool)
    assert process_noise(prev, meas, none, 0.7) == pytest.approx(0.7)
    assert process_noise(prev, meas, none, None) > 0


# ----------------------------------------------------------------------------- association


def _two_gaussian_scene():
    W, H = 40, 30
    K = torch.tensor(intrinsics_from_hfov(60.0, W, H), dtype=T)
    w2c = torch.eye(4, dtype=T)
    means = torch.tensor([[-0.5, 0.0, 3.0], [0.6, 0.2, 4.0]], dtype=T)
    quats = torch.tensor([[1.0, 0, 0, 0]] * 2, dtype=T)
    scales = torch.full((2, 3), 0.08, dtype=T)
    op = torch.tensor([0.9, 0.8], dtype=T)
    cols = torch.eye(3, dtype=T)[:2]
    out = rasterize(means, quats, scales, op, cols, w2c[None], K[None], W, H, top_k=4)
    return means, K, w2c, out, W, H


def test_association_on_two_gaussians_with_a_known_flow_matches_brute_force():
    means, K, w2c, out, W, H = _two_gaussian_scene()
    uv, _ = project(means, K[None], w2c[None])
    torch.testing.assert_close(out.means2d[0], uv[0], atol=1e-9, rtol=0)  # known projections
    known = torch.tensor([[3.0, -1.0], [-2.0, 4.0]], dtype=T)  # per-Gaussian rigid 2D motion
    flow = torch.zeros(2, 1, H, W, 2, dtype=T)  # level 0: Gaussian 0's motion left of x=W/2, 1's right
    flow[0, 0, :, : W // 2] = known[0]
    flow[0, 0, :, W // 2 :] = known[1]
    g = torch.Generator().manual_seed(3)
    flow[1] = torch.randn(1, H, W, 2, generator=g, dtype=T)  # level 1: arbitrary
    conf = torch.rand(2, 1, H, W, generator=g, dtype=T)
    conf[0] = 1.0
    a = associate(out.topk_ids, out.topk_weights, flow, conf, 2)
    # level 0 with C = 1: each Gaussian's displaced mean is its projection plus its known motion
    torch.testing.assert_close(a.disp[0, 0], known, atol=1e-9, rtol=0)
    # brute force over every pixel and slot
    eta = np.zeros((2, 1, 2))
    num = np.zeros((2, 1, 2, 2))
    den = np.zeros((2, 1, 2))
    ids, wts = out.topk_ids.numpy(), out.topk_weights.numpy()
    for y in range(H):
        for x in range(W):
            for k in range(ids.shape[-1]):
                i = ids[0, y, x, k]
                if i < 0:
                    continue
                for lv in range(2):
                    f, c = flow[lv, 0, y, x].numpy(), float(conf[lv, 0, y, x])
                    eta[lv, 0, i] += wts[0, y, x, k] * c * np.linalg.norm(f)
                    num[lv, 0, i] += wts[0, y, x, k] * c * f
                    den[lv, 0, i] += wts[0, y, x, k] * c
    np.testing.assert_allclose(a.eta.numpy(), eta, rtol=1e-10)
    np.testing.assert_allclose(a.disp.numpy(), num / den[..., None], rtol=1e-10)
    assert float(a.alpha_sum.min()) > 1.0  # both Gaussians cover several pixels
    sel = associate(out.topk_ids, out.topk_weights, flow, conf, 2, select=torch.tensor([True, False]))
    assert float(sel.eta[:, 0, 1].abs().max()) == 0.0 and float(sel.eta[0, 0, 0]) == pytest.approx(eta[0, 0, 0])


# ----------------------------------------------------------------------------- validation / densification


def test_mask_counts_validation_and_fallback():
    Ks, w2cs = _rig(4, seed=12)
    pts = torch.tensor([[0.0, 0.0, 0.0], [1.0, 0.8, 0.6], [0.0, 0.0, 500.0]], dtype=T)
    uv, z = project(pts, Ks, w2cs)
    masks = torch.zeros(4, 48, 64, dtype=torch.int32)
    inst = torch.tensor([1, 2, 1])
    for v in range(3):  # point 0 on instance 1 in views 0-2; point 1 on instance 2 in view 0 only
        c, r = int(uv[v, 0, 0]), int(uv[v, 0, 1])
        masks[v, r, c] = 1
    c, r = int(uv[0, 1, 0]), int(uv[0, 1, 1])
    masks[0, r, c] = 2
    inside, visible = mask_counts(pts, Ks, w2cs, masks, inst)
    assert inside.tolist()[:2] == [3, 1] and visible.tolist()[:2] == [4, 4]
    assert int(visible[2]) == 0
    valid = validate_counts(inside, visible, tolerance=2)
    assert valid.tolist() == [True, False, True]  # 1 < 4 - 2; invisible cannot be checked
    assert identify_dynamic(inside).tolist() == [True, True, False]
    prev = torch.zeros(4, 3, dtype=T)
    fused = torch.tensor([[1.0, 0, 0], [3.0, 0, 0], [9.0, 9, 9], [-5.0, 0, 0]], dtype=T)
    out = invalid_fallback(prev, fused, torch.tensor([True, True, False, False]), torch.tensor([1, 1, 1, 2]))
    torch.testing.assert_close(out[:2], fused[:2])
    torch.testing.assert_close(out[2], torch.tensor([1.0, 0, 0], dtype=T))  # lower median of {1, 3}
    torch.testing.assert_close(out[3], prev[3])  # no valid Gaussian in instance 2 -> stays


def test_select_uncertain_picks_high_trace_and_splits_large_ones():
    trace = torch.tensor([1.0, 1.1, 0.9, 1.0, 10.0, 12.0, 50.0, 1.0, 1.0, 1.0] * 2, dtype=T)
    trace[15] = 11.0  # no tie at the cap
    scale = torch.tensor([0.1] * 4 + [0.5, 0.01, 0.5] + [0.1] * 3, dtype=T).repeat(2)
    cand = torch.ones(20, dtype=torch.bool)
    cand[16] = False  # the 50 in the second copy is not a candidate
    clone, split = select_uncertain(trace, scale, cand, ratio=2.0, max_fraction=0.3)  # cap 5 of 19
    chosen = set(clone.tolist()) | set(split.tolist())
    assert chosen == {6, 4, 5, 15, 14}
    assert set(split.tolist()) == {6, 4, 14} and set(clone.tolist()) == {5, 15}
    clone, split = select_uncertain(trace, scale, cand, ratio=2.0, max_fraction=0.15)
    assert sorted(clone.tolist() + split.tolist()) == [5, 6]  # capped at 2 -> the largest traces


def test_single_view_horizontal_recovers_a_move_along_the_ground():
    from fastflowgs.motion.triangulation import single_view_horizontal

    Ks, w2cs = _rig(3, seed=4)
    c2ws = torch.linalg.inv(w2cs)
    rng = np.random.default_rng(2)
    N = 20
    prev = torch.tensor(rng.normal(0, 1.0, (N, 3)), dtype=T)
    prev[:, 2] -= 4.0  # below the cameras (rays look down on the ground, not along it)
    move = torch.tensor(rng.normal(0, 0.5, (N, 3)), dtype=T)
    move[:, 2] = 0.0  # along the ground (world Z up)
    new = prev + move
    p_cam = torch.einsum("vij,nj->vni", w2cs[:, :3, :3], new) + w2cs[:, None, :3, 3]
    uv = torch.einsum("vij,vnj->vni", Ks, p_cam)
    uv = (uv[..., :2] / uv[..., 2:])[None].repeat(2, 1, 1, 1)  # [L=2, V, N, 2]
    eta = torch.zeros(2, 3, N, dtype=T)
    view = torch.tensor(rng.integers(0, 3, N))
    eta[1, view, torch.arange(N)] = 1.0  # one observation per Gaussian, in a random view, at level 1
    eta[0, (view + 1) % 3, torch.arange(N)] = 0.5  # a weaker one elsewhere, with a wrong position
    uv[0] += 7.0
    means, ok = single_view_horizontal(uv, eta, Ks, c2ws, prev)
    assert bool(ok.all())
    assert torch.allclose(means, new, atol=1e-9)  # the best-weighted view's ray met with z = z_{t-1}
    eta[:, :, :5] = 0.0  # unobserved: nothing
    means, ok = single_view_horizontal(uv, eta, Ks, c2ws, prev)
    assert not bool(ok[:5].any()) and torch.equal(means[:5], prev[:5]) and bool(ok[5:].all())
    # a ray (nearly) parallel to the ground plane gives nothing
    flat_c2w = torch.eye(4, dtype=T)[None]
    flat_c2w[0, :3, :3] = torch.tensor([[1.0, 0, 0], [0, 0, 1], [0, -1, 0]], dtype=T)  # optical axis along +Y
    K = torch.tensor([[[50.0, 0, 32], [0, 50, 24], [0, 0, 1]]], dtype=T)
    m, ok = single_view_horizontal(torch.tensor([[[[32.0, 24.0]]]], dtype=T), torch.ones(1, 1, 1, dtype=T), K,
                                   flat_c2w, torch.tensor([[0.0, 5.0, -1.0]], dtype=T))
    assert not bool(ok[0])
