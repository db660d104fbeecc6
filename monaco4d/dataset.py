"""Loaders: ``Dataset(root)`` -> ``Sequence`` -> cameras and per-frame ground truth.

Everything is lazy and random access: opening a dataset reads only the JSON files; each
``seq.rgb(cam, t)`` call decodes one file. Images come back as numpy arrays in RGB order.

=============  ==============================  =========================================
accessor       dtype / shape                   meaning
=============  ==============================  =========================================
rgb            uint8   [H, W, 3]               sRGB colour
depth          float32 [H, W]                  camera z-depth in metres, +inf on sky
normals        float32 [H, W, 3]               world-space unit normals, 0 on sky
mask           uint16  [H, W]                  0 static, 1..65534 instance, 65535 sky
flow3d         float32 [H, W, 3]               world displacement t -> t+1 (m), NaN on sky
flowvalid      uint8   [H, W]                  bitmask (see monaco4d.schema FLOW_*)
optical_flow   float32 [H, W, 2]               derived pixel flow t -> t+1 (dx, dy)
=============  ==============================  =========================================
"""

from __future__ import annotations

import os
from collections.abc import Iterator
from functools import cached_property
from pathlib import Path

import numpy as np

from monaco4d import io
from monaco4d.cameras import Camera, pixel_grid, project_points, unproject_points
from monaco4d.errors import FormatError, Monaco4DError
from monaco4d.schema import (
    LAYERS,
    SequenceMeta,
    load_cameras,
    load_root_index,
    load_sequence_meta,
)

ENV_ROOT = "MONACO4D_ROOT"


def default_root() -> Path:
    """The dataset root named by ``$MONACO4D_ROOT``."""
    value = os.environ.get(ENV_ROOT)
    if not value:
        raise Monaco4DError(f"no dataset root given and ${ENV_ROOT} is not set")
    return Path(value)


class Dataset:
    """A Monaco4D dataset root (``monaco4d.json`` + one directory per sequence)."""

    def __init__(self, root: str | Path | None = None):
        self.root = Path(root) if root is not None else default_root()
        self.index = load_root_index(self.root)
        self._cache: dict[str, Sequence] = {}

    @property
    def sequence_ids(self) -> list[str]:
        return list(self.index.sequences)

    def __len__(self) -> int:
        return len(self.index.sequences)

    def __iter__(self) -> Iterator[Sequence]:
        return (self[s] for s in self.index.sequences)

    def __contains__(self, seq_id: str) -> bool:
        return seq_id in self.index.sequences

    def __getitem__(self, key: str | int) -> Sequence:
        seq_id = self.index.sequences[key] if isinstance(key, int) else key
        if seq_id not in self.index.sequences:
            raise KeyError(f"{self.root}: no sequence {seq_id!r} (have: {', '.join(self.index.sequences)})")
        if seq_id not in self._cache:
            self._cache[seq_id] = Sequence(self.root / seq_id)
        return self._cache[seq_id]

    def __repr__(self) -> str:
        return f"Dataset({str(self.root)!r}, sequences={self.index.sequences})"


class Sequence:
    """One sequence: metadata, cameras and lazy per-frame layers."""

    def __init__(self, path: str | Path):
        self.path = Path(path)
        if not self.path.is_dir():
            raise FormatError(self.path, "sequence directory not found")
        self.meta: SequenceMeta = load_sequence_meta(self.path)

    @property
    def id(self) -> str:
        return self.meta.id

    @property
    def num_frames(self) -> int:
        return self.meta.num_frames

    @property
    def fps(self) -> float:
        return self.meta.fps

    @cached_property
    def _cameras(self) -> dict[str, Camera]:
        return {c.id: c for c in load_cameras(self.path, self.meta)}

    def cameras(self, split: str | None = None, modality: str | None = None) -> list[Camera]:
        """Cameras, optionally filtered by split (train/test/init) and modality."""
        return [c for c in self._cameras.values()
                if (split is None or c.split == split) and (modality is None or c.modality == modality)]

    def camera(self, cam: str | Camera) -> Camera:
        if isinstance(cam, Camera):
            return cam
        try:
            return self._cameras[cam]
        except KeyError:
            raise KeyError(f"{self.path}: no camera {cam!r}") from None

    def file(self, layer: str, cam: str | Camera, t: int) -> Path:
        """Path of one layer's file (whether or not it exists)."""
        c = self.camera(cam)
        return LAYERS[layer].path(self.path, c.id, t)

    def _checked(self, layer: str, cam: str | Camera, t: int) -> tuple[Camera, Path]:
        c = self.camera(cam)
        if not c.exists_at(t):
            raise IndexError(f"camera {c.id} exists in frames [{c.first}, {c.last}], not {t}")
        if not LAYERS[layer].last_frame and t == c.last:
            raise IndexError(f"{layer} is not defined for the last frame ({t}) of camera {c.id}")
        return c, LAYERS[layer].path(self.path, c.id, t)

    def _load(self, layer: str, cam: str | Camera, t: int) -> np.ndarray:
        """Decode one layer file, checked against the LAYERS table and the camera's size."""
        c, p = self._checked(layer, cam, t)
        spec = LAYERS[layer]
        if spec.ext == "exr":
            arr = io.read_exr(p, spec.channels)
        else:
            arr = io.read_png(p)
            if arr.dtype != np.dtype(spec.dtype) or arr.ndim != 2:
                raise FormatError(p, f"{layer} must be a {np.dtype(spec.dtype).itemsize * 8}-bit single-channel PNG, "
                                     f"got {arr.dtype} with shape {arr.shape}")
        if arr.shape[:2] != (c.height, c.width):
            raise FormatError(p, f"size {arr.shape[1]}x{arr.shape[0]} differs from camera {c.width}x{c.height}")
        return arr

    def rgb(self, cam: str | Camera, t: int) -> np.ndarray:
        """sRGB colour ``uint8 [H, W, 3]``."""
        c, p = self._checked("rgb", cam, t)
        return io.read_rgb8(p, size=c.size)

    def depth(self, cam: str | Camera, t: int) -> np.ndarray:
        """z-depth in metres ``float32 [H, W]``, +inf where no surface."""
        return self._load("depth", cam, t)

    def normals(self, cam: str | Camera, t: int) -> np.ndarray:
        """World-space unit normals ``float32 [H, W, 3]``, 0 on sky."""
        return self._load("normal", cam, t)

    def mask(self, cam: str | Camera, t: int) -> np.ndarray:
        """Instance ids ``uint16 [H, W]``: 0 static, 1..65534 instance, 65535 sky."""
        return self._load("mask", cam, t)

    def flow3d(self, cam: str | Camera, t: int) -> np.ndarray:
        """World-space displacement t -> t+1 ``float32 [H, W, 3]`` (m); NaN on sky."""
        return self._load("flow3d", cam, t)

    def flowvalid(self, cam: str | Camera, t: int) -> np.ndarray:
        """flowvalid bitmask ``uint8 [H, W]`` (monaco4d.schema.FLOW_*)."""
        return self._load("flowvalid", cam, t)

    def optical_flow(self, cam: str | Camera, t: int) -> np.ndarray:
        """Derived optical flow t -> t+1 ``float32 [H, W, 2]`` for this camera (see
        :func:`project_scene_flow`)."""
        c = self.camera(cam)
        return project_scene_flow(self.depth(c, t), self.flow3d(c, t), c, t)

    def __repr__(self) -> str:
        return f"Sequence({self.id!r}, frames={self.num_frames}, cameras={len(self._cameras)})"


def project_scene_flow(depth: np.ndarray, flow3d: np.ndarray, cam: Camera, t: int,
                       cam_next: Camera | None = None) -> np.ndarray:
    """2D optical flow t -> t+1 from depth and world scene flow.

    depth ``[H, W]`` (z-depth at t in ``cam``), flow3d ``[H, W, 3]``. Each pixel centre is lifted
    with the camera at t, moved by flow3d and projected with the camera at t+1 (``cam_next`` or the
    same camera; moving cameras use their own pose at t+1). Returns ``float32 [H, W, 2]`` (dx, dy),
    NaN where depth is not finite or the moved point is behind the camera at t+1.
    """
    H, W = depth.shape
    assert flow3d.shape == (H, W, 3), f"flow3d must be [{H}, {W}, 3], got {flow3d.shape}"
    assert (cam.height, cam.width) == (H, W)
    nxt = cam_next or cam
    uv = pixel_grid(W, H)
    d = depth.astype(np.float64)
    finite = np.isfinite(d)
    pts = unproject_points(uv, np.where(finite, d, 1.0), cam.K(t), cam.w2c(t))
    moved = pts + flow3d.astype(np.float64)
    uv1, z1 = project_points(moved, nxt.K(t + 1), nxt.w2c(t + 1))
    flow = (uv1 - uv).astype(np.float32)
    flow[~finite | ~(z1 > 0)] = np.nan
    return flow


class TorchFrames:
    """A ``torch.utils.data.Dataset`` view over (camera, frame) pairs of one sequence.

    Items are dicts of float tensors: ``rgb [3, H, W]`` in [0, 1], ``K [3, 3]``, ``w2c [4, 4]``,
    plus ``depth [1, H, W]`` / ``mask [1, H, W]`` (int64) when requested in ``layers``.
    """

    def __init__(self, seq: Sequence, split: str | None = "train", layers: tuple[str, ...] = ("rgb",),
                 frames: range | None = None):
        self.seq, self.layers = seq, layers
        frames = frames if frames is not None else range(seq.num_frames)
        self.items = [(c.id, t) for t in frames for c in seq.cameras(split=split) if c.exists_at(t)]

    def __len__(self) -> int:
        return len(self.items)

    def __getitem__(self, i: int) -> dict:
        import torch

        cam_id, t = self.items[i]
        cam = self.seq.camera(cam_id)
        out = {"camera": cam_id, "frame": t,
               "K": torch.as_tensor(cam.K(t), dtype=torch.float32),
               "w2c": torch.as_tensor(cam.w2c(t), dtype=torch.float32)}
        if "rgb" in self.layers:
            out["rgb"] = torch.from_numpy(self.seq.rgb(cam, t)).permute(2, 0, 1).float() / 255.0
        if "depth" in self.layers:
            out["depth"] = torch.from_numpy(self.seq.depth(cam, t))[None]
        if "mask" in self.layers:
            out["mask"] = torch.from_numpy(self.seq.mask(cam, t).astype(np.int64))[None]
        return out
