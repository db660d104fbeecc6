from __future__ import annotations

import numpy as np
import pytest
from foundation_tree import SEQ, H, W, write_tree

from monaco4d import Dataset, project_scene_flow
from monaco4d.cameras import Camera, intrinsics_from_hfov, look_at
from monaco4d.dataset import TorchFrames
from monaco4d.errors import FormatError, Monaco4DError


@pytest.fixture(scope="module")
def tree(tmp_path_factory):
    return write_tree(tmp_path_factory.mktemp("ds") / "root")


def test_random_access_shapes_and_dtypes(tree):
    ds = Dataset(tree)
    assert len(ds) == 1 and SEQ in ds and ds.sequence_ids == [SEQ]
    seq = ds[SEQ]
    assert seq is ds[0]
    assert {c.id for c in seq.cameras(split="train")} == {"ts00", "car1_fwd"}
    assert [c.id for c in seq.cameras(modality="hemisphere")] == ["hemi00"]
    for cam, t in [("ts01", 2), ("ts00", 0), ("car1_fwd", 1)]:
        assert seq.rgb(cam, t).shape == (H, W, 3) and seq.rgb(cam, t).dtype == np.uint8
        assert seq.depth(cam, t).dtype == np.float32 and seq.depth(cam, t).shape == (H, W)
        assert seq.normals(cam, t).shape == (H, W, 3)
        assert seq.mask(cam, t).dtype == np.uint16
    assert seq.flow3d("ts00", 1).shape == (H, W, 3)
    assert seq.flowvalid("ts00", 0).dtype == np.uint8
    with pytest.raises(IndexError, match="last frame"):
        seq.flow3d("ts00", 2)
    with pytest.raises(IndexError, match=r"exists in frames \[0, 0\]"):
        seq.rgb("hemi00", 1)
    with pytest.raises(KeyError):
        seq.camera("nope")
    with pytest.raises(KeyError):
        ds["nope"]


def test_rgb_values_are_rgb_order(tree):
    seq = Dataset(tree)[SEQ]
    from monaco4d import io

    path = seq.file("rgb", "ts00", 0)
    np.testing.assert_array_equal(seq.rgb("ts00", 0), io.read_png(path))
    import cv2

    np.testing.assert_array_equal(seq.rgb("ts00", 0), cv2.imread(str(path))[..., ::-1])


def test_default_root_from_environment(tree, monkeypatch):
    monkeypatch.setenv("MONACO4D_ROOT", str(tree))
    assert Dataset().root == tree
    monkeypatch.delenv("MONACO4D_ROOT")
    with pytest.raises(Monaco4DError, match="MONACO4D_ROOT"):
        Dataset()


def test_wrong_size_file_is_format_error(tmp_path):
    root = write_tree(tmp_path / "r")
    from monaco4d import io

    io.write_exr(root / SEQ / "depth" / "ts00" / "000001.exr", np.ones((3, 3), np.float32), ["Z"])
    with pytest.raises(FormatError, match="size 3x3 differs from camera 16x12"):
        Dataset(root)[SEQ].depth("ts00", 1)


def test_torch_adapter(tree):
    import torch

    frames = TorchFrames(Dataset(tree)[SEQ], split="test", layers=("rgb", "depth", "mask"))
    assert len(frames) == 3
    item = frames[1]
    assert item["rgb"].shape == (3, H, W) and item["rgb"].dtype == torch.float32
    assert 0 <= item["rgb"].min() and item["rgb"].max() <= 1
    assert item["depth"].shape == (1, H, W) and item["mask"].dtype == torch.int64
    assert item["frame"] == 1 and item["camera"] == "ts01"
    loader = torch.utils.data.DataLoader(frames, batch_size=3)
    assert next(iter(loader))["rgb"].shape == (3, 3, H, W)


def test_project_scene_flow_closed_form():
    # Camera looking down -z from 10 m: a world move of dx metres is f*dx/10 px to the right
    # in image x of a camera whose image-x axis is world +x.
    w, h = 20, 10
    K = intrinsics_from_hfov(90.0, w, h)
    w2c = look_at([0, 0, 10], [0, 0.0001, 0], up=(0, 1, 0))
    c2w = np.linalg.inv(w2c)
    cam = Camera("c", "trackside", "train", w, h, K[None].repeat(2, 0), w2c[None].repeat(2, 0), 0, 1)
    depth = np.full((h, w), 10.0, np.float32)
    depth[0, 0] = np.inf
    flow3d = np.zeros((h, w, 3), np.float32)
    flow3d[..., :] = 0.5 * c2w[:3, 0]  # move along the camera's x axis
    flow = project_scene_flow(depth, flow3d, cam, 0)
    assert np.isnan(flow[0, 0]).all()
    np.testing.assert_allclose(flow[1:, :, 0], K[0, 0] * 0.5 / 10.0, atol=1e-4)
    np.testing.assert_allclose(flow[1:, :, 1], 0.0, atol=1e-4)


def test_project_scene_flow_moving_camera(tree):
    # The onboard camera moves +1 m in x per frame like the car patch: the patch has zero flow.
    seq = Dataset(tree)[SEQ]
    flow = seq.optical_flow("car1_fwd", 0)
    mask = seq.mask("car1_fwd", 0)
    assert flow.shape == (H, W, 2)
    np.testing.assert_allclose(flow[mask == 1], 0.0, atol=1e-3)
    assert np.abs(flow[mask == 0]).max() > 0.1  # the static ground moves in this camera


def test_wrong_png_kind_is_format_error(tmp_path):
    root = write_tree(tmp_path / "r")
    from monaco4d import io

    io.write_png(root / SEQ / "mask" / "ts00" / "000001.png", np.zeros((H, W), np.uint8))
    with pytest.raises(FormatError, match="mask must be a 16-bit single-channel PNG, got uint8"):
        Dataset(root)[SEQ].mask("ts00", 1)
