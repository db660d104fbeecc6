"""Scene layers: skybox lookup and compositing, occlusion between layers, crop windows."""

from __future__ import annotations

import math

import numpy as np
import torch

from fastflowgs.gaussians import GaussianArrays, GaussianSet
from fastflowgs.render import rasterize
from fastflowgs.scene import Skybox, Window, camera_tensors, common_windows, composite_layers, layer_depth, render_layer
from fastflowgs.scene.layers import ray_directions
from monaco4d.cameras import Camera, intrinsics_from_hfov, look_at


def _camera(w: int = 48, h: int = 32, eye=(0.0, -10.0, 1.0), target=(0.0, 0.0, 1.0)) -> Camera:
    K = intrinsics_from_hfov(70, w, h)[None]
    return Camera("c0", "trackside", "train", w, h, K, look_at(eye, target)[None], 0, 0)


def _blob(centres, colour, scale=0.4, opacity=0.99, instance=0) -> GaussianSet:
    c = np.asarray(centres, np.float64).reshape(-1, 3)
    n = len(c)
    sh = np.zeros((n, 1, 3))
    sh[:, 0] = (np.asarray(colour) - 0.5) / 0.28209479177387814
    q = np.tile([1.0, 0, 0, 0], (n, 1))
    g = GaussianArrays(c, q, np.full((n, 3), math.log(scale)), np.full(n, math.log(opacity / (1 - opacity))), sh)
    return GaussianSet.from_arrays(g, instance=instance)


def _numpy_sky(tex: np.ndarray, d: np.ndarray) -> np.ndarray:
    """Independent bilinear equirectangular lookup: tex [3, Hs, Ws], d [M, 3] -> [M, 3]."""
    hs, ws = tex.shape[1:]
    d = d / np.linalg.norm(d, axis=-1, keepdims=True)
    u = (np.arctan2(d[:, 1], d[:, 0]) + np.pi) / (2 * np.pi) * ws - 0.5
    v = (0.5 - np.arcsin(np.clip(d[:, 2], -1, 1)) / np.pi) * hs - 0.5
    v = np.clip(v, 0, hs - 1)
    u0, v0 = np.floor(u).astype(int), np.minimum(np.floor(v).astype(int), hs - 2)
    fu, fv = u - u0, v - v0
    out = np.zeros((len(d), 3))
    for du, wu in ((0, 1 - fu), (1, fu)):
        for dv, wv in ((0, 1 - fv), (1, fv)):
            out += (wu * wv)[:, None] * tex[:, v0 + dv, (u0 + du) % ws].T
    return out


def test_skybox_lookup_matches_independent_bilinear():
    rng = np.random.default_rng(0)
    sky = Skybox(8, 16)
    sky.logits = torch.tensor(rng.normal(size=(3, 8, 16)), dtype=torch.float64)
    d = rng.normal(size=(500, 3))
    d[:5] = [[-1, 1e-9, 0.1], [-1, -1e-9, 0.1], [0, 0, 1], [0, 0, -1], [1, 0, 0]]  # seam, poles
    want = _numpy_sky(1 / (1 + np.exp(-sky.logits.numpy())), d)
    got = sky.lookup(torch.tensor(d)).numpy()
    np.testing.assert_allclose(got, want, atol=1e-6)


def test_pixel_without_gaussians_shows_skybox_for_its_ray():
    cam = _camera()
    rng = np.random.default_rng(1)
    sky = Skybox(8, 16)
    sky.logits = torch.tensor(rng.normal(size=(3, 8, 16)), dtype=torch.float32)
    static = _blob([[0.0, 0.0, 1.0]], (0.9, 0.1, 0.1), scale=0.3)  # one Gaussian in the image centre
    dynamic = GaussianSet.empty(0)
    vm, ks = camera_tensors([cam], [0], None, "cpu")
    st, dy = render_layer(static, vm, ks, cam.width, cam.height), render_layer(dynamic, vm, ks, cam.width, cam.height)
    dirs = ray_directions(cam, 0, None, "cpu")
    img = composite_layers(dy.colors, dy.alphas, layer_depth(dy), st.colors, st.alphas, layer_depth(st),
                           sky.lookup(dirs)[None])[0]
    _, rays = cam.rays(0)
    corner = img[0, 0].numpy()  # far from the Gaussian: alpha 0 there
    assert float(st.alphas[0, 0, 0, 0]) == 0.0
    np.testing.assert_allclose(corner, _numpy_sky(torch.sigmoid(sky.logits).numpy(), rays[0, 0][None])[0], atol=1e-5)
    centre = img[cam.height // 2, cam.width // 2].numpy()
    assert centre[0] > 0.8 and centre[1] < 0.2  # the opaque static Gaussian hides the sky


def _layers_and_joint(dyn_y: float):
    cam = _camera()
    static = _blob([[0.0, 0.0, 1.0]], (0.9, 0.1, 0.1), scale=0.5)
    dynamic = _blob([[0.0, dyn_y, 1.0]], (0.1, 0.1, 0.9), scale=0.5, instance=1)
    vm, ks = camera_tensors([cam], [0], None, "cpu")
    st, dy = render_layer(static, vm, ks, cam.width, cam.height), render_layer(dynamic, vm, ks, cam.width, cam.height)
    sky = torch.full((1, cam.height, cam.width, 3), 0.5)
    comp = composite_layers(dy.colors, dy.alphas, layer_depth(dy), st.colors, st.alphas, layer_depth(st), sky)[0]
    both = GaussianSet.cat([static, dynamic])
    joint = rasterize(**both.render_args(), viewmats=vm, Ks=ks, width=cam.width, height=cam.height,
                      backgrounds=torch.full((1, 3), 0.5)).colors[0]
    return comp, joint, cam


def test_dynamic_gaussian_behind_static_is_hidden():
    comp, joint, cam = _layers_and_joint(dyn_y=4.0)  # 4 m behind the static Gaussian seen from y = -10
    c = comp[cam.height // 2, cam.width // 2]
    assert c[0] > 0.8 and c[2] < 0.2, c
    np.testing.assert_allclose(c.numpy(), joint[cam.height // 2, cam.width // 2].numpy(), atol=0.02)
    comp, joint, cam = _layers_and_joint(dyn_y=-4.0)  # now in front: it hides the static one
    c = comp[cam.height // 2, cam.width // 2]
    assert c[2] > 0.8 and c[0] < 0.2, c
    np.testing.assert_allclose(c.numpy(), joint[cam.height // 2, cam.width // 2].numpy(), atol=0.02)


def test_crop_window_render_equals_full_view_slice():
    cam = _camera(64, 48)
    rng = np.random.default_rng(2)
    gs = _blob(rng.normal(0, 0.6, (60, 3)) + [0, 0, 1], (0.2, 0.7, 0.4), scale=0.15, opacity=0.7)
    gs.params["sh0"] = torch.tensor(rng.normal(0, 1, (60, 1, 3)), dtype=torch.float32)
    vm, ks = camera_tensors([cam], [0], None, "cpu")
    full = render_layer(gs, vm, ks, 64, 48)
    win = Window(16, 16, 32, 32)  # tile-aligned: the renderer's 16 px tile rule is unchanged
    vmw, ksw = camera_tensors([cam], [0], [win], "cpu")
    crop = render_layer(gs, vmw, ksw, win.w, win.h)
    np.testing.assert_allclose(crop.colors[0].numpy(), win.slice(full.colors[0]).numpy(), atol=1e-5)
    np.testing.assert_allclose(crop.alphas[0].numpy(), win.slice(full.alphas[0]).numpy(), atol=1e-5)


def test_common_windows_contain_their_boxes():
    rng = np.random.default_rng(3)
    for _ in range(200):
        n = int(rng.integers(1, 5))
        widths, heights = rng.integers(20, 90, n), rng.integers(20, 90, n)
        boxes = []
        for w, h in zip(widths, heights, strict=True):
            x0, y0 = int(rng.integers(0, w - 1)), int(rng.integers(0, h - 1))
            boxes.append((x0, y0, int(rng.integers(x0 + 1, w + 1)), int(rng.integers(y0 + 1, h + 1))))
        wins = common_windows(boxes, widths.tolist(), heights.tolist(), margin=3)
        assert len({(w.w, w.h) for w in wins}) == 1
        for b, win, w, h in zip(boxes, wins, widths, heights, strict=True):
            assert 0 <= win.x0 and win.x0 + win.w <= w and 0 <= win.y0 and win.y0 + win.h <= h
            fits = win.w >= b[2] - b[0] and win.h >= b[3] - b[1]
            if fits:
                assert win.x0 <= b[0] and b[2] <= win.x0 + win.w and win.y0 <= b[1] and b[3] <= win.y0 + win.h


def test_fused_composite_equals_torch_path():
    """The compiled CPU merge (scene/composite_numba.py): the torch formula's output and every input gradient."""
    g = torch.Generator().manual_seed(21)
    shapes = (3, 1, 1, 3, 1, 1, 3)  # dyn colour, alpha, depth, static colour, alpha, depth, sky
    ins = [torch.rand((2, 7, 9, k), generator=g, dtype=torch.float64) for k in shapes]
    ins[2][0, :3] = float("inf")  # empty dynamic pixels: static in front
    ins[5][1, 4:] = float("inf")
    up = torch.rand((2, 7, 9, 3), generator=g, dtype=torch.float64)
    res = []
    for fused in (False, True):
        x = [t.clone().requires_grad_(k not in (2, 5)) for k, t in enumerate(ins)]
        out = composite_layers(*x, fused=fused)
        out.backward(up)
        res.append([out.detach()] + [x[k].grad for k in (0, 1, 3, 4, 6)])
    for want, got in zip(*res, strict=True):
        assert torch.allclose(got, want, rtol=1e-12, atol=1e-14)
    assert bool((res[1][1] != 0).any())  # the dynamic colour gradient is not trivially zero
