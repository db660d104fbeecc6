"""The synthetic generator: layout, determinism, ground-truth consistency, bad input."""

from __future__ import annotations

import math
import shutil
from pathlib import Path

import cv2
import numpy as np
import pytest

from monaco4d.cameras import hfov_deg, pixel_grid, unproject_points
from monaco4d.dataset import Dataset
from monaco4d.errors import Monaco4DError
from monaco4d.schema import FLOW_HIT, FLOW_VISIBLE_NEXT, MASK_SKY
from monaco4d.synth import generate

SMALL = dict(width=64, height=36, frames=3, trackside=4, hemisphere=4, modalities=("trackside", "hemisphere"),
             progress=False)


def _png_bytes(root: Path) -> dict[str, bytes]:
    return {str(p.relative_to(root)): p.read_bytes() for p in sorted(root.rglob("*.png"))}


@pytest.fixture(scope="module")
def seq(tiny_root):
    return Dataset(tiny_root)[0]


@pytest.fixture(scope="module")
def world():
    """The tiny fixture's world rebuilt from its parameters (no rendering): the animation is the
    independent reference for where each car point is."""
    from monaco4d.synth.world import build_world

    return build_world("main-straight", 1, "day", seed=7, duration=11 / 30)


def test_tiny_layout(tiny_root, seq):
    from monaco4d.validate import validate_dataset

    assert validate_dataset(tiny_root) == []
    assert seq.id == "main-straight-v1-day" and seq.num_frames == 12 and seq.fps == 30.0
    ts = seq.cameras(modality="trackside")
    assert len(ts) == 8
    assert len([c for c in ts if c.split == "test"]) == 2
    assert len(seq.cameras(split="init", modality="hemisphere")) == 16
    assert all(c.first == c.last == 0 for c in seq.cameras(split="init"))
    prov = seq.meta.provenance
    assert prov["generator"] == "monaco4d.synth" and prov["seed"] == 7 and prov["preset"] == "tiny"
    assert prov["lens"] == {"focal_length_mm": 12.0, "sensor_width_mm": 23.76, "sensor_height_mm": 13.365}
    assert prov["hfov_deg"] == pytest.approx(89.4, abs=0.1)
    assert [i.name for i in seq.meta.instances] == ["car_1"]
    for c in seq.cameras():
        assert (c.width, c.height) == (160, 90)
        assert hfov_deg(c.K(0), c.width) == pytest.approx(89.4, abs=0.1)
    # the metrics need instance pixels in test views: a car is visible in some test view in most frames
    test = seq.cameras(split="test")
    seen = [any(np.any(seq.mask(c, t) == 1) for c in test) for t in range(seq.num_frames)]
    assert sum(seen) >= 0.75 * seq.num_frames


def test_mask_ids_match_instances(seq):
    ids = {i.id for i in seq.meta.instances}
    assert ids == {1}
    found: set[int] = set()
    for c in seq.cameras():
        for t in c.frames:
            found |= set(np.unique(seq.mask(c, t)).tolist())
    assert found <= ids | {0, MASK_SKY}
    assert ids <= found and 0 in found and MASK_SKY in found


def test_layers_coherent(seq):
    """Sky: +inf depth, 0 normals, NaN flow3d, flowvalid 0. Surfaces: unit normals facing the
    camera; static surfaces have exactly zero flow3d."""
    n_static = 0
    for c in seq.cameras(modality="trackside"):
        for t in range(c.first, c.last):
            d, n, m = seq.depth(c, t), seq.normals(c, t), seq.mask(c, t)
            f, fv = seq.flow3d(c, t), seq.flowvalid(c, t)
            sky = m == MASK_SKY
            assert np.all(np.isinf(d[sky])) and np.all(np.isfinite(d[~sky])) and np.all(d[~sky] > 0)
            assert np.all(n[sky] == 0) and np.all(np.isnan(f[sky])) and np.all(fv[sky] == 0)
            assert np.allclose(np.linalg.norm(n[~sky], axis=-1), 1.0, atol=1e-5)
            _, dirs = c.rays(t)
            assert np.all(np.sum(n[~sky] * dirs[~sky], axis=-1) <= 1e-6)  # facing the camera
            static = m == 0
            assert np.all(f[static] == 0.0)
            n_static += int(static.sum())
            assert np.all((fv[~sky] & FLOW_HIT) > 0)
    assert n_static > 0


def test_gt_consistency_same_car_point(seq, world):
    """Back-project depth at t, move by flow3d, express the point in the car's body frame at t+1:
    it is the same body point as at t (median error < 1 cm), away from the spinning wheels and
    the DRS flap, on dynamic pixels visible in both frames; wheel pixels are the same point of
    the spinning, steering wheel frame."""
    from monaco4d.synth.car import PART_NAMES, WHEEL_R

    an, car = world.animator, world.cars[0]
    times = np.arange(seq.num_frames + 1) / 30.0
    errs, wheel_errs = [], []
    for c in seq.cameras(modality="trackside"):
        for t in range(c.first, c.last):
            m, fv = seq.mask(c, t), seq.flowvalid(c, t)
            dyn = (m == 1) & ((fv & FLOW_VISIBLE_NEXT) > 0)
            if not np.any(dyn):
                continue
            d, f = seq.depth(c, t).astype(np.float64), seq.flow3d(c, t).astype(np.float64)
            uv = pixel_grid(c.width, c.height)[dyn]
            x0 = unproject_points(uv, d[dyn], c.K(t), c.w2c(t))
            x1 = x0 + f[dyn]
            s0, s1 = an.state(car, times[t]), an.state(car, times[t + 1])
            b0, b1 = s0.body, s1.body
            l0 = (x0 - b0[:3, 3]) @ b0[:3, :3]
            l1 = (x1 - b1[:3, 3]) @ b1[:3, :3]
            near_wheel = (np.abs(np.abs(l0[:, 0]) - 1.8) < 0.45) & (l0[:, 2] < 0.85)
            flap = l0[:, 0] < -2.15
            keep = ~near_wheel & ~flap
            errs.append(np.linalg.norm(l1 - l0, axis=1)[keep])
            # wheels: the same point in the spinning, steering wheel frame
            for k in range(2, len(PART_NAMES)):
                w0, w1 = s0.parts[k], s1.parts[k]
                q0 = (x0 - w0[:3, 3]) @ w0[:3, :3]
                q1 = (x1 - w1[:3, 3]) @ w1[:3, :3]
                on = (np.hypot(q0[:, 0], q0[:, 2]) < WHEEL_R + 0.005) & (np.abs(q0[:, 1]) < 0.24)
                wheel_errs.append(np.linalg.norm(q1 - q0, axis=1)[on])
    e = np.concatenate(errs)
    assert len(e) > 200
    assert np.median(e) < 0.01
    assert np.percentile(e, 99) < 0.01
    ew = np.concatenate(wheel_errs)
    assert len(ew) > 20
    assert np.median(ew) < 0.01


def test_photometric_warp(seq):
    """Warping frame t+1 back with the GT flow matches frame t far better than a flow 20 % off
    (bilinear sampling by cv2.remap, independent of the generator and the deep check)."""
    from monaco4d.dataset import project_scene_flow

    err, err_probe = [], []
    for c in seq.cameras(modality="trackside"):
        for t in range(c.first, c.last):
            m, fv = seq.mask(c, t), seq.flowvalid(c, t)
            dyn = (m == 1) & ((fv & FLOW_VISIBLE_NEXT) > 0)
            if dyn.sum() < 5:
                continue
            d, f = seq.depth(c, t), seq.flow3d(c, t)
            rgb0, rgb1 = seq.rgb(c, t).astype(np.float32), seq.rgb(c, t + 1).astype(np.float32)
            for scale, out in ((1.0, err), (1.2, err_probe)):
                flow = project_scene_flow(d, np.nan_to_num(f) * scale, c, t)
                uv = pixel_grid(c.width, c.height).astype(np.float32) + np.nan_to_num(flow)
                warped = cv2.remap(rgb1, uv[..., 0] - 0.5, uv[..., 1] - 0.5, cv2.INTER_LINEAR,
                                   borderMode=cv2.BORDER_REPLICATE)
                out.append(np.abs(warped - rgb0)[dyn].mean(axis=-1))
    e, ep = np.concatenate(err), np.concatenate(err_probe)
    assert len(e) > 500
    assert e.mean() < 0.6 * ep.mean()
    assert np.median(e) < 0.5 * np.median(ep)


def test_deterministic_and_worker_independent(tmp_path):
    a = generate(tmp_path / "a", seed=3, workers=1, **SMALL)
    b = generate(tmp_path / "b", seed=3, workers=2, **SMALL)
    c = generate(tmp_path / "c", seed=4, workers=1, **SMALL)
    pa, pb, pc = _png_bytes(a), _png_bytes(b), _png_bytes(c)
    assert pa.keys() == pb.keys() and len(pa) > 10
    assert all(pa[k] == pb[k] for k in pa)
    rgb = [k for k in pa if "/rgb/" in k]
    assert any(pa[k] != pc[k] for k in rgb)
    assert not list(tmp_path.glob(".*"))  # no temporary directories left behind


def test_fps_and_stride(tmp_path):
    kw = dict(SMALL, frames=2, trackside=2, modalities=("trackside",))
    r30 = generate(tmp_path / "r30", **kw)
    r240 = generate(tmp_path / "r240", fps=240, **kw)
    rs = generate(tmp_path / "rs", stride=3, **kw)
    metas = {k: Dataset(r)[0] for k, r in (("30", r30), ("240", r240), ("s", rs))}
    assert metas["240"].id == "main-straight-v1-day-240fps" and metas["240"].fps == 240.0
    assert metas["s"].id == "main-straight-v1-day-stride3" and metas["s"].fps == 10.0

    def car_step(seq):
        mags = []
        for c in seq.cameras():
            f, m = seq.flow3d(c, 0), seq.mask(c, 0)
            mags.append(np.linalg.norm(f[m == 1], axis=-1))
        return float(np.median(np.concatenate(mags)))

    v = car_step(metas["30"]) * 30.0  # m/s of the leader on the main straight
    assert 60.0 < v < 85.0
    assert car_step(metas["240"]) * 240.0 == pytest.approx(v, rel=0.02)
    assert car_step(metas["s"]) * 10.0 == pytest.approx(v, rel=0.02)


@pytest.mark.parametrize("kwargs, message", [
    (dict(preset="huge"), "--preset: unknown value 'huge'"),
    (dict(section="monza"), "--section: unknown value 'monza'"),
    (dict(illumination="dusk"), "--illumination: unknown value 'dusk'"),
    (dict(width=0), "--width: must be an integer >= 1"),
    (dict(frames=-3), "--frames: must be an integer >= 1"),
    (dict(cars=0), "--cars: must be an integer >= 1"),
    (dict(fps=0.0), "--fps: must be a positive number"),
    (dict(stride=0), "--stride: must be an integer >= 1"),
    (dict(seed=-1), "--seed: must be an integer >= 0"),
    (dict(workers=0), "--workers: must be an integer >= 1"),
])
def test_bad_input_raises(tmp_path, kwargs, message):
    with pytest.raises(Monaco4DError, match=message.replace("-", r"\-")):
        generate(tmp_path / "out", progress=False, **kwargs)
    assert list(tmp_path.iterdir()) == []


def test_existing_output_needs_overwrite(tmp_path):
    out = tmp_path / "out"
    out.mkdir()
    (out / "keep.txt").write_text("precious")
    with pytest.raises(Monaco4DError, match="not empty"):
        generate(out, **SMALL)
    assert (out / "keep.txt").read_text() == "precious"
    generate(out, overwrite=True, **SMALL)
    assert not (out / "keep.txt").exists() and (out / "monaco4d.json").is_file()
    assert sorted(p.name for p in tmp_path.iterdir()) == ["out"]


def test_cli_bad_input_one_line(tmp_path, capsys):
    from monaco4d.cli.main import main

    rc = main(["synth", "--out", str(tmp_path / "x"), "--preset", "huge", "--quiet"])
    err = capsys.readouterr().err.strip().splitlines()
    assert rc == 1 and len(err) == 1 and "unknown value 'huge'" in err[0] and "Traceback" not in err[0]
    assert list(tmp_path.iterdir()) == []
    rc = main(["synth", "--out", str(tmp_path / "x"), "--width", "-5", "--quiet"])
    assert rc == 1 and len(capsys.readouterr().err.strip().splitlines()) == 1
    assert list(tmp_path.iterdir()) == []


def test_cli_writes_dataset(tmp_path, capsys):
    from monaco4d.cli.main import main

    rc = main(["synth", "--out", str(tmp_path / "x"), "--width", "48", "--height", "27", "--frames", "2",
               "--trackside", "2", "--modalities", "trackside", "--quiet", "--seed", "1"])
    assert rc == 0 and "wrote 4 images from 2 cameras" in capsys.readouterr().out
    assert Dataset(tmp_path / "x")[0].num_frames == 2


def test_every_section_and_illumination_renders(tmp_path):
    """Each section and each lighting condition renders finite, non-degenerate images with the car in view."""
    from monaco4d.synth.lighting import ILLUMINATIONS
    from monaco4d.synth.track import SECTIONS

    combos = [(s, "day") for s in SECTIONS] + [("main-straight", il) for il in ILLUMINATIONS if il != "day"]
    means = {}
    for section, il in combos:
        r = generate(tmp_path / f"{section}-{il}", section=section, illumination=il, width=48, height=27,
                     frames=1, trackside=0, hemisphere=4, modalities=("hemisphere",), progress=False)
        seq = Dataset(r)[0]
        cams = seq.cameras()
        img = np.stack([seq.rgb(c, 0) for c in cams[:4]])
        assert img.std() > 3.0
        assert all(np.any(seq.mask(c, 0) == 1) for c in cams[:4])
        means[(section, il)] = float(img.mean())
    assert means[("main-straight", "night")] < 0.6 * means[("main-straight", "day")]


def test_track_speed_profiles():
    from monaco4d.synth.track import build_track

    ms = build_track("main-straight")
    assert 60.0 <= ms.v.max() <= 85.0 and ms.v.min() > 60.0
    for name in ("rascasse", "fairmont"):
        tr = build_track(name)
        assert 13.5 <= tr.v.min() <= 25.0 and tr.v.max() > 60.0
        # the slowest point is the apex of the hairpin
        assert abs(tr.s[np.argmin(tr.v)] - tr.s[np.argmax(np.abs(tr.kappa))]) < 5.0
    up = build_track("uphill")
    assert up.xyz[:, 2].max() - up.xyz[:, 2].min() > 20.0
    # total turning of a 165 deg hairpin survives the curvature smoothing
    ras = build_track("rascasse")
    assert math.degrees(ras.heading[-1]) == pytest.approx(165.0 - 70.0, abs=0.5)


def test_embree_backend():
    import trimesh

    from monaco4d.synth.raycast import EmbreeMesh

    assert trimesh.ray.has_embree
    box = trimesh.creation.box((2.0, 2.0, 2.0))
    m = EmbreeMesh(np.asarray(box.vertices), np.asarray(box.faces), np.zeros(3))
    o = np.array([[0.0, 0.0, -5.0], [3.0, 0.0, -5.0]])
    d = np.array([[0.0, 0.0, 2.0], [0.0, 0.0, 1.0]])
    r = m.intersect(o, d)
    assert r["tfar"][0] == pytest.approx(2.0) and math.isinf(r["tfar"][1]) and r["prim"][1] == -1
    assert m.occluded(o, d).tolist() == [True, False]
    assert m.occluded(o, d, np.array([1.0, 100.0])).tolist() == [False, False]


def test_deep_check_flags_corrupted_flow(tiny_root, seq, tmp_path):
    from monaco4d import io
    from monaco4d.consistency import check_dataset

    bad = Path(shutil.copytree(tiny_root, tmp_path / "bad"))
    # corrupt the flow of the lateral camera that sees the car longest: scale its car motion by 1.3
    best = max(seq.cameras(modality="trackside"),
               key=lambda c: sum(int(np.sum(seq.mask(c, t) == 1)) for t in range(c.first, c.last)))
    for t in range(best.first, best.last):
        p = bad / seq.id / "flow3d" / best.id / f"{t:06d}.exr"
        f = io.read_exr(p, ("X", "Y", "Z"))
        io.write_exr(p, f * 1.3, ("X", "Y", "Z"))
    problems = check_dataset(bad, cameras=[best.id, seq.cameras(split="init")[0].id])
    assert problems and all(": " in line for line in problems)
    assert all(f"/{best.id}" in line for line in problems)


@pytest.mark.slow
def test_demo_preset_validates(tmp_path):
    """The demo preset (2 cars, onboard, drones, per-frame K on the zoom drone) passes both the
    format validation and the deep ground-truth checks."""
    from monaco4d.consistency import check_dataset
    from monaco4d.validate import validate_dataset

    root = generate(tmp_path / "demo", preset="demo", seed=1, workers=2, progress=False)
    assert validate_dataset(root) == []
    assert check_dataset(root) == []
    seq = Dataset(root)[0]
    assert len(seq.cameras(modality="onboard")) == 14 and len(seq.cameras(modality="drone")) == 3
    zoom = seq.camera("drone-zoom")
    assert len({round(float(k[0, 0]), 3) for k in zoom.Ks}) >= 3
    assert {c.parent for c in seq.cameras(modality="onboard")} == {"1", "2"}


def test_moving_cameras_consistent(tmp_path):
    """Onboard (rigid to the cars) and drone cameras, including the zoom drone's per-frame K,
    pass the deep ground-truth check; onboard cameras see their own bodywork with zero image motion."""
    from monaco4d.consistency import check_dataset
    from monaco4d.dataset import project_scene_flow

    root = generate(tmp_path / "moving", cars=2, width=48, height=27, frames=4, trackside=0,
                    modalities=("onboard", "drone"), preset="demo", progress=False)
    seq = Dataset(root)[0]
    assert len(seq.cameras(modality="onboard")) == 14 and len(seq.cameras(modality="drone")) == 3
    assert check_dataset(root) == []
    cam = seq.camera("onb-car1-tcam-fwd")
    own = seq.mask(cam, 0) == 1
    assert own.sum() > 20  # the airbox T-cam sees its own car's bodywork
    flow = project_scene_flow(seq.depth(cam, 0), seq.flow3d(cam, 0), cam, 0)
    still = np.linalg.norm(flow[own], axis=-1) < 0.05  # bodywork is still; the spinning front wheels are not
    assert still.mean() > 0.7
    zoom = seq.camera("drone-zoom")
    assert len({round(float(k[0, 0]), 3) for k in zoom.Ks}) >= 2


def test_named_modalities_override_the_preset(tmp_path):
    """``tiny`` has no onboard cameras or drones by default; naming them renders them anyway,
    while leaving ``modalities`` out keeps the preset's own rigs."""
    root = generate(tmp_path / "named", preset="tiny", width=40, height=24, frames=2, trackside=4, hemisphere=2,
                    modalities=("trackside", "onboard", "drone"), progress=False)
    mods = {c.modality for c in Dataset(root)[0].cameras()}
    assert mods == {"trackside", "onboard", "drone"}
    root = generate(tmp_path / "preset", preset="tiny", width=40, height=24, frames=2, trackside=4, hemisphere=2,
                    progress=False)
    assert {c.modality for c in Dataset(root)[0].cameras()} == {"trackside", "hemisphere"}
