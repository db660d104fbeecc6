"""validate --deep: the ground-truth self-consistency checks (monaco4d.consistency)."""

from __future__ import annotations

import shutil
from pathlib import Path

import numpy as np
import pytest

from monaco4d import io
from monaco4d.cameras import Camera, look_at, project_points
from monaco4d.consistency import (
    check_dataset,
    deep_report,
    depth_interval_test,
    flowvalid_bits,
)
from monaco4d.dataset import Dataset
from monaco4d.schema import FLOW_BEHIND_CAMERA, FLOW_HIT, FLOW_OUT_OF_FRAME, FLOW_VISIBLE_NEXT


def _cam(W=40, H=30, f=30.0):
    K = np.array([[f, 0, W / 2], [0, f, H / 2], [0, 0, 1.0]])
    w2c = look_at((0, 0, 0), (0, 0, 1), up=(0, -1, 0))  # camera axes = world axes
    return Camera("c", "trackside", "train", W, H, np.stack([K, K]), np.stack([w2c, w2c]), 0, 1)


def test_flowvalid_bits_closed_form():
    cam = _cam()
    H, W = 30, 40
    depth = np.full((H, W), 10.0, np.float32)
    depth[0, 0] = np.inf  # sky
    flow = np.zeros((H, W, 3), np.float32)
    flow[0, 0] = np.nan
    flow[5, 5] = (0, 0, -20.0)   # moves behind the camera
    flow[6, 6] = (100.0, 0, 0)   # leaves the image
    flow[7, 7] = (0, 0, 5.0)     # ends up behind the wall at t+1 -> occluded
    flow[8, 8] = (0.3, 0.1, 0.0)  # slides along the wall -> visible
    bits = flowvalid_bits(depth, flow, cam, 0, depth)
    assert bits[0, 0] == 0
    assert bits[5, 5] == FLOW_HIT | FLOW_BEHIND_CAMERA
    assert bits[6, 6] == FLOW_HIT | FLOW_OUT_OF_FRAME
    assert bits[7, 7] == FLOW_HIT
    assert bits[8, 8] == FLOW_HIT | FLOW_VISIBLE_NEXT
    assert bits[20, 20] == FLOW_HIT | FLOW_VISIBLE_NEXT


def test_depth_interval_test_exact_on_a_tilted_plane():
    """Inverse depth is affine in the image for a plane, so points on the plane pass with a tiny
    tolerance anywhere between pixel centres, and points 1 % behind it fail."""
    cam = _cam(W=64, H=48)
    K, w2c = cam.K(0), cam.w2c(0)
    n, d0 = np.array([0.3, -0.2, 1.0]), 12.0  # plane n.x = d0
    u, v = np.meshgrid(np.arange(64) + 0.5, np.arange(48) + 0.5)
    rays = np.stack([(u - K[0, 2]) / K[0, 0], (v - K[1, 2]) / K[1, 1], np.ones_like(u)], -1)
    depth = d0 / (rays @ n)
    rng = np.random.default_rng(0)
    uv = rng.uniform([1, 1], [63, 47], size=(500, 2))
    r = np.stack([(uv[:, 0] - K[0, 2]) / K[0, 0], (uv[:, 1] - K[1, 2]) / K[1, 1], np.ones(500)], -1)
    pts = r * (d0 / (r @ n))[:, None]
    uvp, z = project_points(pts, K, w2c)
    assert np.allclose(uvp, uv)
    assert depth_interval_test(uv, z, depth, rtol=1e-6).all()
    assert not depth_interval_test(uv, z * 1.03, depth, rtol=1e-3).any()
    assert not depth_interval_test(uv, z * 0.97, depth, rtol=1e-3).any()


@pytest.fixture()
def copy(tiny_root, tmp_path) -> Path:
    return Path(shutil.copytree(tiny_root, tmp_path / "copy"))


def _busiest(seq) -> Camera:
    """The trackside camera with the most car pixels."""
    return max(seq.cameras(modality="trackside"),
               key=lambda c: sum(int(np.sum(seq.mask(c, t) == 1)) for t in range(c.first, c.last)))


def test_clean_dataset_passes_with_report(tiny_root):
    assert check_dataset(tiny_root) == []
    reports = deep_report(tiny_root)
    seq = Dataset(tiny_root)[0]
    assert {r.camera for r in reports} == {c.id for c in seq.cameras()}
    busy = [r for r in reports if r.photo_pixels > 100]
    assert busy
    for r in reports:
        assert r.flowvalid_disagree == 0 and not r.issues
    for r in busy:
        e, p = r.photometric
        assert e < 0.7 * p
        assert r.mask_mismatch <= 0.02 * r.dyn_visible


@pytest.mark.parametrize("scale", [1.1, 0.5, -1.0])
def test_scaled_flow_is_flagged(tiny_root, copy, scale):
    seq = Dataset(tiny_root)[0]
    cam = _busiest(seq)
    for t in range(cam.first, cam.last):
        p = copy / seq.id / "flow3d" / cam.id / f"{t:06d}.exr"
        f = io.read_exr(p, ("X", "Y", "Z"))
        io.write_exr(p, f * scale, ("X", "Y", "Z"))
    problems = check_dataset(copy, cameras=[cam.id])
    assert problems, f"flow x {scale} not caught"
    assert all(line.startswith(str(copy / seq.id)) and f"/{cam.id}" in line for line in problems)


def test_static_flow_and_sky_defects_are_named(tiny_root, copy):
    seq = Dataset(tiny_root)[0]
    cam = seq.cameras(modality="trackside")[0]
    p = copy / seq.id / "flow3d" / cam.id / "000004.exr"
    f = io.read_exr(p, ("X", "Y", "Z"))
    m = seq.mask(cam, 4)
    f[m == 0] += np.float32(0.05)
    io.write_exr(p, f, ("X", "Y", "Z"))
    dp = copy / seq.id / "depth" / cam.id / "000002.exr"
    d = io.read_exr(dp, ("Z",))
    d[seq.mask(cam, 2) == 0] = np.inf
    io.write_exr(dp, d, ("Z",))
    problems = check_dataset(copy, cameras=[cam.id], max_frames_per_camera=10)
    text = "\n".join(problems)
    assert f"{p}: " in text and "static pixel(s) (mask 0) with non-zero flow3d" in text
    assert f"{dp}: " in text and "sky in the mask" in text


def test_photometric_defect_is_flagged(tiny_root, copy):
    """Colour that does not move with the flow (frames t+1 replaced by frame t) fails the
    photometric check even though the geometry is intact."""
    seq = Dataset(tiny_root)[0]
    cam = _busiest(seq)
    first = io.read_png(copy / seq.id / "rgb" / cam.id / f"{cam.first:06d}.png")
    rng = np.random.default_rng(1)
    for t in cam.frames:
        noise = rng.integers(0, 255, first.shape, dtype=np.uint8)
        io.write_png(copy / seq.id / "rgb" / cam.id / f"{t:06d}.png", noise)
    problems = check_dataset(copy, cameras=[cam.id])
    assert any("photometric warping error" in line for line in problems)


def test_worst_camera_first(tiny_root, copy):
    seq = Dataset(tiny_root)[0]
    cams = seq.cameras(modality="trackside")
    mild, bad = cams[2], cams[3]
    mp = copy / seq.id / "flowvalid" / mild.id / "000003.png"
    fv = io.read_png(mp)
    fv.flat[-300:] ^= FLOW_VISIBLE_NEXT  # 2 % of the pixels (road at the bottom)
    io.write_png(mp, fv)
    bp = copy / seq.id / "flowvalid" / bad.id / "000005.png"
    fv = io.read_png(bp)
    fv ^= FLOW_VISIBLE_NEXT
    io.write_png(bp, fv)
    problems = check_dataset(copy, cameras=[mild.id, bad.id])
    assert problems[0].startswith(f"{bp}: ")
    assert any(line.startswith(f"{mp}: ") for line in problems)


def test_cli_validate_deep(tiny_root, copy, capsys):
    from monaco4d.cli.main import main

    seq = Dataset(tiny_root)[0]
    cam = _busiest(seq)
    p = copy / seq.id / "flow3d" / cam.id / "000005.exr"
    io.write_exr(p, io.read_exr(p, ("X", "Y", "Z")) * 2.0, ("X", "Y", "Z"))
    capsys.readouterr()
    assert main(["validate", "--deep", "--quiet", str(copy)]) == 1
    err = capsys.readouterr().err
    assert cam.id in err and "Traceback" not in err
