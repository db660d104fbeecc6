"""A small hand-written dataset tree for foundation tests (independent of the generator).

The scene: a ground plane z=0 seen by cameras 10 m up looking down, sky in the top rows of the
trackside cameras, and one "car" patch (instance 1) moving +1 m along x per frame.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from monaco4d import io
from monaco4d.cameras import Camera, intrinsics_from_hfov, look_at
from monaco4d.schema import Instance, SequenceMeta, cameras_to_json, write_json

W, H, T = 16, 12, 3
SEQ = "toy-v1-day"


def make_cameras() -> list[Camera]:
    K = intrinsics_from_hfov(89.4, W, H)
    def static(cid, modality, split, eye, target, first=0, last=T - 1):
        n = last - first + 1
        return Camera(cid, modality, split, W, H, np.repeat(K[None], n, 0),
                      np.repeat(look_at(eye, target)[None], n, 0), first, last)
    cams = [
        static("ts00", "trackside", "train", [0, -10, 3], [0, 0, 3.5]),
        static("ts01", "trackside", "test", [5, -10, 3], [5, 0, 3.5]),
        static("hemi00", "hemisphere", "init", [0, 0, 10], [0.01, 0, 0], 0, 0),
    ]
    w2cs = np.stack([look_at([t, 0, 10], [t + 0.01, 0, 0]) for t in range(T)])
    cams.append(Camera("car1_fwd", "onboard", "train", W, H, np.repeat(K[None], T, 0), w2cs, 0, T - 1,
                       parent="1"))
    return cams


def write_tree(root: Path) -> Path:
    """Write the toy dataset under ``root`` and return it."""
    root = Path(root)
    seq_dir = root / SEQ
    meta = SequenceMeta(SEQ, "toy", "v1", "day", 30.0, T, [Instance(1, "car_1", "car")],
                        provenance={"generator": "tests.foundation_tree", "seed": 0})
    cams = make_cameras()
    write_json(root / "monaco4d.json", {"format": "monaco4d", "version": "1.0", "sequences": [SEQ]})
    write_json(seq_dir / "sequence.json", meta.to_json())
    write_json(seq_dir / "cameras.json", cameras_to_json(cams))
    rng = np.random.default_rng(0)
    for cam in cams:
        for t in cam.frames:
            sky = np.zeros((H, W), bool)
            if cam.modality == "trackside":
                sky[:3] = True
            depth = np.where(sky, np.inf, 8.0 + rng.random((H, W))).astype(np.float32)
            mask = np.where(sky, 65535, 0).astype(np.uint16)
            mask[6:9, 4:8] = 1
            normal = np.zeros((H, W, 3), np.float32)
            normal[~sky] = (0, 0, 1)
            flow = np.zeros((H, W, 3), np.float32)
            flow[sky] = np.nan
            flow[mask == 1] = (1.0, 0, 0)
            valid = np.where(sky, 0, 3).astype(np.uint8)
            rgb = rng.integers(0, 256, (H, W, 3), dtype=np.uint8)
            io.write_png(seq_dir / "rgb" / cam.id / f"{t:06d}.png", rgb)
            io.write_exr(seq_dir / "depth" / cam.id / f"{t:06d}.exr", depth, ["Z"])
            io.write_exr(seq_dir / "normal" / cam.id / f"{t:06d}.exr", normal, ["X", "Y", "Z"], "HALF")
            io.write_png(seq_dir / "mask" / cam.id / f"{t:06d}.png", mask)
            if t < cam.last:
                io.write_exr(seq_dir / "flow3d" / cam.id / f"{t:06d}.exr", flow, ["X", "Y", "Z"])
                io.write_png(seq_dir / "flowvalid" / cam.id / f"{t:06d}.png", valid)
    return root
