"""GaussianSet: PLY round trip through GaussianArrays, kNN scale init against brute force, colours -> SH."""

from __future__ import annotations

import numpy as np
import torch

from fastflowgs.gaussians import GaussianSet, init_from_points, knn_scales, load_ply, save_ply, sh0_to_rgb


def test_ply_round_trip_keeps_every_tensor(tmp_path):
    rng = np.random.default_rng(0)
    pts, cols = rng.normal(size=(50, 3)), rng.random((50, 3))
    gs = init_from_points(pts, cols, sh_degree=2, instance=3)
    gs.params["shN"] = torch.tensor(rng.normal(size=(50, 8, 3)), dtype=torch.float32)
    back = GaussianSet.from_arrays(load_ply(save_ply(tmp_path / "g.ply", gs.to_arrays())))
    for k, v in gs.state_tensors().items():
        assert torch.equal(v, back.state_tensors()[k]), k
    assert back.sh_degree == 2 and back.instance.dtype == torch.int32 and int(back.instance[0]) == 3


def test_knn_scales_match_brute_force():
    rng = np.random.default_rng(1)
    pts = rng.random((200, 3))
    d = np.linalg.norm(pts[:, None] - pts[None], axis=-1)
    np.fill_diagonal(d, np.inf)
    want = np.sqrt(np.mean(np.sort(d, axis=1)[:, :3] ** 2, axis=1))
    np.testing.assert_allclose(knn_scales(pts, k=3), want, rtol=1e-12)


def test_init_from_points_colours_and_scale_cap():
    rng = np.random.default_rng(2)
    pts, cols = rng.random((30, 3)) * 10, rng.random((30, 3))
    gs = init_from_points(pts, cols, sh_degree=1, max_scale=0.01)
    np.testing.assert_allclose(sh0_to_rgb(gs.params["sh0"][:, 0]).numpy(), cols, atol=1e-6)
    assert torch.all(gs.scales() <= 0.01 + 1e-7)
    assert gs.params["shN"].shape == (30, 3, 3) and torch.count_nonzero(gs.params["shN"]) == 0
    np.testing.assert_allclose(gs.opacities().numpy(), 0.1, atol=1e-6)


def test_finest_observations_drops_coarse_duplicates_only():
    from fastflowgs.scene.init import finest_observations

    rng = np.random.default_rng(3)
    fine = rng.random((400, 3)) * [1, 1, 0]  # a 1 m patch seen from near: 5 cm footprint
    coarse = np.array([[0.5, 0.5, 0.0], [5.0, 5.0, 0.0]])  # one over the patch, one where nothing finer exists
    pts = np.concatenate([fine, coarse])
    foot = np.concatenate([np.full(400, 0.05), [0.4, 0.4]])
    keep = finest_observations(pts, foot)
    assert keep[:400].all() and not keep[400] and keep[401]


def test_fineness_ratio_equals_brute_force():
    from fastflowgs.scene.init import fineness_ratio

    rng = np.random.default_rng(4)
    pts = rng.random((300, 3)) * [4, 4, 0.1]
    foot = np.exp(rng.normal(-2.5, 0.8, 300))
    got = fineness_ratio(pts, foot, radius=3.0, k=300)  # every point a neighbour candidate: the brute force
    d = np.linalg.norm(pts[:, None] - pts[None], axis=-1)
    ref = foot / np.where(d <= 3.0 * foot[:, None], foot[None], np.inf).min(axis=1)
    np.testing.assert_allclose(got, ref, rtol=1e-12)
    assert (got >= 1).all() and (got > 1).mean() > 0.3
    # k caps the neighbourhood: with k = 1 only the point itself is seen
    np.testing.assert_array_equal(fineness_ratio(pts, foot, radius=3.0, k=1), 1.0)
    assert fineness_ratio(np.zeros((0, 3)), np.zeros(0)).shape == (0,)


def test_rotmat_to_quat_matches_scipy_and_the_renderer():
    from scipy.spatial.transform import Rotation

    from fastflowgs.gaussians.model import rotmat_to_quat
    from fastflowgs.render.projection import quat_to_rotmat

    R = Rotation.random(500, random_state=3)
    q = rotmat_to_quat(R.as_matrix())
    want = R.as_quat()[:, [3, 0, 1, 2]]
    want *= np.sign(want[:, :1])
    np.testing.assert_allclose(q, want, atol=1e-12)
    back = quat_to_rotmat(torch.tensor(q)).numpy()
    np.testing.assert_allclose(back, R.as_matrix(), atol=1e-12)


def test_surfels_lie_in_the_tangent_plane_with_the_pixel_footprint():
    from fastflowgs.gaussians.model import init_surfels
    from fastflowgs.render.projection import covariance_3d

    rng = np.random.default_rng(4)
    n = 64
    normals = rng.normal(size=(n, 3))
    normals /= np.linalg.norm(normals, axis=-1, keepdims=True)
    rays = rng.normal(size=(n, 3))
    rays /= np.linalg.norm(rays, axis=-1, keepdims=True)
    foot = rng.random(n) + 0.1
    normals[0] = 0.0  # no normal (e.g. a layer without one): isotropic
    gs = init_surfels(rng.normal(size=(n, 3)), rng.random((n, 3)), normals, rays, foot, scale=0.5, thickness=0.1,
                      max_stretch=4.0, dtype=torch.float64)
    cov = covariance_3d(gs.params["quats"], gs.scales()).numpy()
    for i in range(1, n):
        nrm, r = normals[i], rays[i]
        cos = abs(nrm @ r)
        across = 0.5 * foot[i]
        assert np.isclose(nrm @ cov[i] @ nrm, (0.1 * across) ** 2, rtol=1e-9)  # thin along the normal
        e1 = r - (r @ nrm) * nrm
        e1 /= np.linalg.norm(e1)
        e2 = np.cross(nrm, e1)
        assert np.isclose(e2 @ cov[i] @ e2, across**2, rtol=1e-9)  # the footprint across the ray
        along = across / np.clip(cos, 0.25, 1.0)  # stretched along the ray on an oblique surface, at most 4x
        assert np.isclose(e1 @ cov[i] @ e1, along**2, rtol=1e-9)
    np.testing.assert_allclose(cov[0], np.eye(3) * (0.5 * foot[0]) ** 2, rtol=1e-9)
