"""The one small hand-made GT root of the tests (rgb + mask only: all evaluation needs).

It does not depend on the synthetic generator, so metric, submission, evaluation and leaderboard
tests can pin exact numbers on it. Imported as ``gt_fixtures`` (``tests/`` is on ``sys.path`` through
its conftest) by ``tests/monaco4d/test_eval_fixtures.py`` and ``tests/leaderboard/lbhelpers.py``.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from monaco4d import io
from monaco4d.cameras import Camera, intrinsics_from_hfov, look_at
from monaco4d.schema import Instance, SequenceMeta, cameras_to_json, write_json

SEQ = "toy-eval-day"
W, H, T = 64, 48, 5


def _cameras(width: int, height: int, frames: int) -> list[Camera]:
    K = intrinsics_from_hfov(60.0, width, height)

    def cam(cid, modality, split, x, first=0, last=frames - 1):
        n = last - first + 1
        return Camera(cid, modality, split, width, height, np.repeat(K[None], n, 0),
                      np.repeat(look_at([x, -10, 2], [x, 0, 2])[None], n, 0), first, last)

    return [
        cam("ts_train", "trackside", "train", 0.0),
        cam("ts_test_a", "trackside", "test", 3.0),
        cam("ts_test_b", "trackside", "test", 6.0, first=1),  # exists from frame 1 only
        cam("hemi00", "hemisphere", "init", 0.0, 0, 0),
    ]


def _texture(rng, height, width) -> np.ndarray:
    import cv2

    base = rng.random((height // 4 + 1, width // 4 + 1, 3)).astype(np.float32)
    img = cv2.resize(base, (width, height), interpolation=cv2.INTER_CUBIC)
    img += 0.15 * rng.standard_normal((height, width, 3)).astype(np.float32)
    return np.clip(img * 255, 0, 255).astype(np.uint8)


def make_gt_root(root: Path, width: int = W, height: int = H, frames: int = T, seed: int = 0,
                 seq_id: str = SEQ) -> Path:
    """One sequence, two test cameras (one starting at frame 1), one train, one init camera.

    A 12x10 px "car" (instance 1) crosses each view; in camera ts_test_b it has left the image in the
    last frame, so that frame's mask is empty (M-PSNR excludes and counts it)."""
    root = Path(root)
    seq_dir = root / seq_id
    cams = _cameras(width, height, frames)
    meta = SequenceMeta(seq_id, "toy", "v1", "day", 25.0, frames, [Instance(1, "car_1", "car")],
                        provenance={"generator": "tests.test_eval_fixtures", "seed": seed})
    write_json(root / "monaco4d.json", {"format": "monaco4d", "version": "1.0", "sequences": [seq_id]})
    write_json(seq_dir / "sequence.json", meta.to_json())
    write_json(seq_dir / "cameras.json", cameras_to_json(cams))
    rng = np.random.default_rng(seed)
    for ci, cam in enumerate(cams):
        background = _texture(rng, height, width)
        car = _texture(rng, 10, 12)
        for t in cam.frames:
            img = background.copy()
            mask = np.zeros((height, width), np.uint16)
            mask[:4] = 65535  # a strip of sky
            x0 = 4 + 11 * t + 3 * ci
            if cam.id == "ts_test_b" and t == cam.last:
                x0 = width + 5  # the car has left the view
            if x0 + 12 <= width:
                img[20:30, x0:x0 + 12] = car
                mask[20:30, x0:x0 + 12] = 1
            io.write_png(io_path(seq_dir, "rgb", cam.id, t), img)
            io.write_png(io_path(seq_dir, "mask", cam.id, t), mask)
    return root


def io_path(seq_dir: Path, layer: str, cam: str, t: int) -> Path:
    return Path(seq_dir) / layer / cam / f"{t:06d}.png"
