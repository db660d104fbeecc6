"""Shared helpers for the metrics / submission / evaluation tests (imported as ``test_eval_fixtures``).

``make_gt_root`` writes a small hand-made GT root (rgb + mask only, enough for evaluation) that
does not depend on the synthetic generator; ``make_submission`` turns any GT root's test renders
into a seeded "method" (blur + noise) through :class:`monaco4d.submission.SubmissionWriter`.
"""

from __future__ import annotations

import json
import subprocess
from pathlib import Path

import numpy as np

from monaco4d import io
from monaco4d.cameras import Camera, intrinsics_from_hfov, look_at
from monaco4d.dataset import Dataset
from monaco4d.schema import Instance, SequenceMeta, cameras_to_json, write_json
from monaco4d.submission import SubmissionWriter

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


def make_gt_root(root: Path, width: int = W, height: int = H, frames: int = T, seed: int = 0) -> Path:
    """One sequence, two test cameras (one starting at frame 1), one train, one init camera.

    A 12x10 px "car" (instance 1) crosses each view; in camera ts_test_b it has left the image in the
    last frame, so that frame's mask is empty (M-PSNR excludes and counts it)."""
    root = Path(root)
    seq_dir = root / SEQ
    cams = _cameras(width, height, frames)
    meta = SequenceMeta(SEQ, "toy", "v1", "day", 25.0, frames, [Instance(1, "car_1", "car")],
                        provenance={"generator": "tests.test_eval_fixtures", "seed": seed})
    write_json(root / "monaco4d.json", {"format": "monaco4d", "version": "1.0", "sequences": [SEQ]})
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


def direct_vmaf(sub_dir, gt_dir, first, tmp_path):
    """Mean VMAF of one view from libvmaf called by hand on the PNG files (independent of monaco4d.metrics)."""
    import ffmpeg

    ff = str(ffmpeg.FFMPEG_PATH)
    log = tmp_path / "v.json"
    subprocess.run([ff, "-hide_banner", "-loglevel", "error",
                    "-framerate", "25", "-start_number", str(first), "-i", f"{sub_dir}/%06d.png",
                    "-framerate", "25", "-start_number", str(first), "-i", f"{gt_dir}/%06d.png",
                    "-lavfi", "[0:v]format=yuv420p[d];[1:v]format=yuv420p[r];[d][r]libvmaf=model=version=vmaf_v0.6.1:"
                    "log_fmt=json:log_path=v.json:shortest=1:repeatlast=0", "-f", "null", "-"],
                   check=True, cwd=tmp_path)
    return float(np.mean([f["metrics"]["vmaf"] for f in json.loads(log.read_text())["frames"]]))


def degrade(img: np.ndarray, rng: np.random.Generator, noise: float = 6.0, blur: float = 0.8) -> np.ndarray:
    """The test "method": Gaussian blur then additive Gaussian noise (in 8-bit units)."""
    import cv2

    out = cv2.GaussianBlur(img.astype(np.float32), (0, 0), blur) if blur > 0 else img.astype(np.float32)
    out = out + noise * rng.standard_normal(img.shape).astype(np.float32)
    return np.clip(np.round(out), 0, 255).astype(np.uint8)


def make_submission(gt_root: Path, out: Path, seed: int = 1, noise: float = 6.0, blur: float = 0.8,
                    time_per_frame_s: float = 4.0, stride: int = 1, drift: float = 0.0) -> Path:
    """A seeded submission for every test view of every sequence of ``gt_root``.

    ``drift`` adds that much extra noise per frame index (a method that degrades over time)."""
    ds = Dataset(gt_root)
    rng = np.random.default_rng(seed)
    with SubmissionWriter(out, method_name="blur+noise", authors=["Test"], hardware="CPU") as w:
        for seq in ds:
            for cam in seq.cameras(split="test"):
                for i, t in enumerate(range(cam.first, cam.last + 1, stride)):
                    w.write(seq.id, cam.id, t, degrade(seq.rgb(cam, t), rng, noise + drift * i, blur))
            w.set_time(seq.id, time_per_frame_s, iterations_per_frame=100)
    return Path(out)
