"""GaussianStreamingMethod on the tiny fixture: init cache, resume == uninterrupted, SH-only static update,
PLY export, the predict hook, diagnostics and stats. Small settings keep every test a few seconds."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from fastflowgs.streaming import GaussianStreamingMethod, MethodConfigError
from monaco4d.dataset import Dataset
from monaco4d.methods.data import DataGate

FAST = {"static_max_points": 1500, "static_init_iters": 3, "dynamic_max_points": 400, "dynamic_init_iters": 3,
        "init_frame_iters": 2, "iters": 3, "static_sh_every": 2, "static_sh_iters": 1, "densify_every": 2,
        "grow_grad2d": 0.0, "max_dynamic": 600, "views_per_iter": 2}


@pytest.fixture(scope="module")
def seq(tiny_root):
    return Dataset(tiny_root)[0]


@pytest.fixture(scope="module")
def cache_dir(tmp_path_factory, seq):
    """A cache holding the FAST t=0 state (computed once for the module)."""
    d = tmp_path_factory.mktemp("init-cache")
    m = GaussianStreamingMethod({**FAST, "init_cache": str(d)})
    stats = m.initialize(DataGate(seq).view)
    assert m.init_info["cache"] == "miss" and "init_static" in stats["stage_seconds"]
    return d


def _run(seq, cfg, frames, cls=GaussianStreamingMethod):
    gate = DataGate(seq)
    m = cls(cfg)
    m.initialize(gate.view)
    stats = []
    for t in frames:
        gate.set_frame(t)
        stats.append(m.step(t))
    return m, gate, stats


def _tensors(m: GaussianStreamingMethod) -> dict[str, torch.Tensor]:
    out = {f"static.{k}": v for k, v in m.static.state_tensors().items()}
    out.update({f"dynamic.{k}": v for k, v in m.dynamic.state_tensors().items()})
    out["sky"] = m.sky.logits.detach()
    return out


def _assert_identical(a: dict, b: dict) -> None:
    assert a.keys() == b.keys()
    for k in a:
        assert a[k].shape == b[k].shape and torch.equal(a[k], b[k]), k


def test_init_cache_hit_is_identical_and_skips_work(seq, cache_dir):
    from baselines.base3dgs import Base3DGS

    a = GaussianStreamingMethod({**FAST, "init_cache": str(cache_dir)})
    sa = a.initialize(DataGate(seq).view)
    b = Base3DGS({**FAST, "init_cache": str(cache_dir), "iters": 7})  # per-frame settings do not change the key
    sb = b.initialize(DataGate(seq).view)
    assert a.init_info["cache"] == b.init_info["cache"] == "hit"
    assert not {"init_static", "init_dynamic", "init_frame"} & (set(sa["stage_seconds"]) | set(sb["stage_seconds"]))
    _assert_identical(_tensors(a), _tensors(b))
    fresh = GaussianStreamingMethod({**FAST, "init_cache": "off"})
    fresh.initialize(DataGate(seq).view)
    _assert_identical(_tensors(a), _tensors(fresh))  # the cache holds exactly what the init computes
    c = GaussianStreamingMethod({**FAST, "init_cache": str(cache_dir), "static_init_iters": 4})
    assert c.init_cache_key(DataGate(seq).view) != a.init_info["key"]


def test_resume_equals_uninterrupted(seq, cache_dir, tmp_path):
    cfg = {**FAST, "init_cache": str(cache_dir)}
    full, _, full_stats = _run(seq, cfg, [1, 2, 3])
    first, _, _ = _run(seq, cfg, [1])
    first.save_state(tmp_path / "ckpt")
    gate = DataGate(seq)
    resumed = GaussianStreamingMethod(cfg)
    resumed.initialize(gate.view)
    resumed.load_state(tmp_path / "ckpt")
    stats = []
    for t in (2, 3):
        gate.set_frame(t)
        stats.append(resumed.step(t))
    _assert_identical(_tensors(full), _tensors(resumed))
    assert [s["loss"] for s in stats] == [s["loss"] for s in full_stats[1:]]
    for k, v in full.dyn_opt.opt.state_dict()["state"].items():
        assert torch.equal(v["exp_avg"], resumed.dyn_opt.opt.state_dict()["state"][k]["exp_avg"])


def test_static_sh_update_leaves_geometry_bit_identical(seq, cache_dir):
    gate = DataGate(seq)
    m = GaussianStreamingMethod({**FAST, "init_cache": str(cache_dir), "static_sh_iters": 2})
    m.initialize(gate.view)
    before = {k: v.clone() for k, v in m.static.state_tensors().items()}
    sky0 = m.sky.logits.detach().clone()
    for t in (1, 2):  # static_sh_every = 2: the SH update runs at t = 2
        gate.set_frame(t)
        stats = m.step(t)
    assert "static_sh" in stats["stage_seconds"]
    after = m.static.state_tensors()
    for k in ("means", "quats", "log_scales", "opacity_logits", "instance"):
        assert torch.equal(before[k], after[k]), k
    assert not torch.equal(before["sh0"], after["sh0"])
    assert not torch.equal(sky0, m.sky.logits.detach())


def test_stats_and_failure_mode_diagnostics(seq, cache_dir):
    m, gate, stats = _run(seq, {**FAST, "init_cache": str(cache_dir)}, [1, 2])
    s = stats[-1]
    for key in ("loss", "psnr_train", "mpsnr_train", "iterations", "gaussians", "stage_seconds", "mask_overlap"):
        assert key in s
    assert s["iterations"] == FAST["iters"]
    assert s["gaussians"]["static"] == len(m.static) and s["gaussians"]["dynamic"] == len(m.dynamic)
    assert s["gaussians"]["sky"] == 16 * 32
    assert 0.0 <= s["mask_overlap"] <= 1.0 and np.isfinite(s["psnr_train"])
    assert {"predict", "diagnostics", "finetune"} <= set(s["stage_seconds"])
    # overlap computed independently: project every dynamic centre into every train view at t = 2
    hit = tot = 0
    pts = m.dynamic_means().numpy().astype(np.float64)
    inst = m.dynamic_instance.numpy()
    m2, _, _ = _run(seq, {**FAST, "init_cache": str(cache_dir)}, [1])  # state before frame 2's finetune
    pts = m2.dynamic_means().numpy().astype(np.float64)
    inst = m2.dynamic_instance.numpy()
    for cam in seq.cameras(split="train"):
        mask = seq.mask(cam, 2)
        for p, i in zip(pts, inst, strict=True):
            uv, z = cam.project(p[None], 2)
            u, v = int(np.floor(uv[0, 0])), int(np.floor(uv[0, 1]))
            if z[0] > 0 and 0 <= u < cam.width and 0 <= v < cam.height:
                tot += 1
                hit += int(mask[v, u] == i)
    assert s["mask_overlap"] == pytest.approx(hit / tot, abs=1e-12)


def test_render_test_camera(seq, cache_dir):
    m, _, _ = _run(seq, {**FAST, "init_cache": str(cache_dir)}, [])
    cam = seq.cameras(split="test")[0]
    img = m.render(cam, 0)
    assert img.dtype == np.uint8 and img.shape == (cam.height, cam.width, 3)
    assert img.std() > 5  # not a constant image


def test_export_ply_is_readable_by_plyfile(seq, cache_dir, tmp_path):
    from plyfile import PlyData

    m, _, _ = _run(seq, {**FAST, "init_cache": str(cache_dir)}, [])
    paths = m.export_ply(tmp_path / "ply", 0)
    assert [p.name for p in paths] == ["static.ply", "dynamic.ply"]
    ply = PlyData.read(str(paths[1]))
    v = ply["vertex"]
    assert v.count == len(m.dynamic)
    np.testing.assert_array_equal(np.asarray(v["x"]), m.dynamic_means()[:, 0].numpy())
    np.testing.assert_array_equal(np.asarray(v["instance"]), m.dynamic_instance.numpy())
    assert PlyData.read(str(paths[0]))["vertex"].count == len(m.static)


class _Shift(GaussianStreamingMethod):
    """A predict hook that moves every dynamic Gaussian by a fixed vector (through the optimiser-aware setter)."""

    offset = torch.tensor([0.0, 0.0, 100.0])

    def predict(self, t):
        self.set_dynamic_means(self.dynamic_means() + self.offset, reset_state=True)
        return {"moved": len(self.dynamic)}


def test_predict_hook_runs_before_finetune(seq, cache_dir):
    m, _, stats = _run(seq, {**FAST, "init_cache": str(cache_dir), "iters": 0}, [1], cls=_Shift)
    assert stats[0]["moved"] == len(m.dynamic)
    assert stats[0]["mask_overlap"] != stats[0]["mask_overlap"] or stats[0]["mask_overlap"] == 0.0  # 100 m up
    base, _, _ = _run(seq, {**FAST, "init_cache": str(cache_dir), "iters": 0}, [])
    torch.testing.assert_close(m.dynamic_means(), base.dynamic_means() + _Shift.offset)
    for p in m.dyn_opt.opt.param_groups:
        assert p["params"][0] is m.dynamic.params[p["name"]]


def test_bad_config_is_one_clear_error():
    with pytest.raises(MethodConfigError, match="iters"):
        GaussianStreamingMethod({"iters": -1})
    with pytest.raises(MethodConfigError, match="sh_degree"):
        GaussianStreamingMethod({"sh_degree": 5})
    with pytest.raises(MethodConfigError, match="bucket_ratio"):
        GaussianStreamingMethod({"bucket_ratio": 0.5})
    with pytest.raises(MethodConfigError, match="views_per_iter"):
        GaussianStreamingMethod({"views_per_iter": -2})
    for key, bad in (("static_batch", 0), ("static_sh_batch", 1.5), ("static_fine_weight", -1),
                     ("static_fine_weight", float("nan")), ("static_fine_weight", "1"),
                     ("static_depth_weight", -0.5), ("static_depth_weight", float("inf")),
                     ("static_depth_weight", None)):
        with pytest.raises(MethodConfigError, match=key):
            GaussianStreamingMethod({key: bad})
    if not torch.cuda.is_available():
        with pytest.raises(MethodConfigError, match="CUDA"):
            GaussianStreamingMethod({}, device="cuda")


def test_static_surfels_lie_on_the_train_views_surfaces(seq, tmp_path):
    """Static Gaussians start flat in the plane of the normal their pixel saw; without normals, isotropic."""
    from fastflowgs.render.projection import quat_to_rotmat

    cfg = {**FAST, "static_init_iters": 0, "dynamic_init_iters": 0, "init_frame_iters": 0, "init_cache": "off"}
    m = GaussianStreamingMethod(cfg)
    m.initialize(DataGate(seq).view)
    s = m.static.scales().detach()
    R = quat_to_rotmat(m.static.params["quats"].detach())
    thin = R[:, :, 2]  # the third axis (scale 0.1x the others) is the surfel normal
    assert torch.allclose(s[:, 2], 0.1 * s[:, 1], rtol=1e-4)
    # the normal each surfel was given: look it up in the train view that sees its centre best
    pts = m.static.params["means"].detach().numpy().astype(np.float64)
    hits, agree = 0, 0
    for cam in [c for c in seq.cameras(split="train") if c.exists_at(0)]:
        uv, z = cam.project(pts, 0)
        u, v = np.floor(uv[:, 0]).astype(int), np.floor(uv[:, 1]).astype(int)
        ok = (z > 0) & (u >= 0) & (v >= 0) & (u < cam.width) & (v < cam.height)
        d = seq.depth(cam, 0)
        ok[ok] &= np.abs(d[v[ok], u[ok]] - z[ok]) < 1e-3 * z[ok]  # the centre is the surface this pixel shows
        n = seq.normals(cam, 0)[v[ok], u[ok]].astype(np.float64)
        cos = np.abs((n * thin[torch.as_tensor(ok)].numpy()).sum(-1))
        hits += int(ok.sum())
        agree += int((cos > 0.99).sum())
    assert hits > 100 and agree / hits > 0.95
    # surfels with finer observations of their surface nearby start fainter (static_fine_weight), none above the base
    op = m.static.opacities().detach()
    assert bool((op <= m.config["static_opacity"] + 1e-6).all()) and float((op < 0.9 * 0.3).double().mean()) > 0.05

    iso = GaussianStreamingMethod({**cfg, "static_surfels": False, "static_fine_weight": 0})
    iso.initialize(DataGate(seq).view)
    si = iso.static.scales().detach()
    assert torch.allclose(si[:, 0], si[:, 2]) and torch.allclose(si[:, 0], si[:, 1])
    torch.testing.assert_close(iso.static.opacities().detach(), torch.full((len(iso.static),), 0.3), atol=1e-6, rtol=0)


def test_static_fit_depth_term_follows_the_train_views_depth(seq):
    """With static_depth_weight the static fit keeps the layer's expected depth on the views' depth: the relative depth
    error over the train / init views is lower than the same fit without the term, and the term is part of the loss."""
    from fastflowgs.optim.losses import depth_loss
    from fastflowgs.scene.layers import camera_tensors, render_layer

    cfg = {**FAST, "static_init_iters": 60, "dynamic_init_iters": 0, "init_frame_iters": 0, "init_cache": "off"}
    errs = {}
    for w in (0.0, 1.0):
        m = GaussianStreamingMethod({**cfg, "static_depth_weight": w})
        m.initialize(DataGate(seq).view)
        cams = m.train_cameras(0) + m._init_cameras()
        vm, ks = camera_tensors(cams, [0] * len(cams), None, m.device, m.dtype)
        with torch.no_grad():
            out = render_layer(m.static, vm, ks, *cams[0].size)
        bg = torch.as_tensor(np.stack([~m.foreground(c, 0) for c in cams]))
        ref = torch.stack([m.depth(c, 0) for c in cams])
        errs[w] = float(depth_loss(out.depths[..., 0], out.alphas[..., 0], ref, bg))
        if w:  # the loss the fit minimised carries the weighted depth term
            views = cams[:2]
            photo = float(m._static_loss(views, 0))
            assert float(m._static_loss(views, 0, depth_weight=1.0)) > photo
    assert errs[1.0] < 0.8 * errs[0.0], errs


def test_static_init_without_normals_falls_back_to_isotropic(tiny_root, tmp_path):
    import shutil

    root = tmp_path / "root"
    shutil.copytree(tiny_root, root)
    seq = Dataset(root)[0]
    shutil.rmtree(seq.path / "normal")
    cfg = {**FAST, "static_init_iters": 0, "dynamic_init_iters": 0, "init_frame_iters": 0, "init_cache": "off"}
    m = GaussianStreamingMethod(cfg)
    m.initialize(DataGate(Dataset(root)[0]).view)
    s = m.static.scales().detach()
    assert len(s) > 100 and torch.allclose(s[:, 0], s[:, 2])


def test_crop_buckets_group_views_of_similar_box_area(seq, cache_dir):
    m = GaussianStreamingMethod({**FAST, "init_cache": str(cache_dir), "views_per_iter": 1, "bucket_ratio": 2.0})
    gate = DataGate(seq)
    m.initialize(gate.view)
    gate.set_frame(1)
    cams, boxes = m._crop_windows(m.train_cameras(1), 1)
    area = {c.id: (b[2] - b[0]) * (b[3] - b[1]) for c, b in zip(cams, boxes, strict=True)}
    groups = m._crop_batch(1)
    ids = [c.id for g in groups for c in g["cams"]]
    assert sorted(ids) == sorted(area) and len(ids) == len(set(ids))  # every view exactly once
    for g in groups:
        a = [area[c.id] for c in g["cams"]]
        assert max(a) <= 2.0 * min(a) or len(a) == 1
        assert g["gt"].shape[1:3] == (g["h"], g["w"]) and g["vm"].shape[0] == len(g["cams"])
    assert [max(area[c.id] for c in g["cams"]) for g in groups] == sorted(
        (max(area[c.id] for c in g["cams"]) for g in groups), reverse=True)
    for cfg in ({"bucket_ratio": 0}, {"views_per_iter": 0, "bucket_ratio": 2.0}):  # one bucket: every view
        one, g1 = GaussianStreamingMethod({**FAST, "init_cache": str(cache_dir), **cfg}), DataGate(seq)
        one.initialize(g1.view)
        g1.set_frame(1)
        assert len(one._crop_batch(1)) == 1
