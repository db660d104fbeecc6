"""t = 0 initialisation helpers: coloured points from depth, and the on-disk cache of the t = 0 state.

Static points come from the *train* and ``init`` (hemisphere) views' depth at t = 0 (pixels whose mask is
static, 0): the benchmark gives their depth, used here as a range sensor (documented in docs/methods.md).
Dynamic points come from the ``init`` cameras' depth at t = 0, pixels of each instance.

The cache key is a SHA-256 over the init config, the cameras the init reads (intrinsics and poses at
t = 0) and the decoded content of every rgb / depth / mask image it reads, so two methods (base3dgs,
fastflowgs) on the same sequence load the identical t = 0 model, and any change to the data or the
init settings misses the cache.
"""

from __future__ import annotations

import hashlib
import io
import json
import os
from pathlib import Path

import numpy as np
import torch

from monaco4d.atomic import atomic_write_bytes
from monaco4d.errors import Monaco4DError

CACHE_FORMAT = "fastflowgs-init-v1"


class InitCacheError(Monaco4DError):
    """An unreadable init-cache file."""


def default_cache_dir() -> Path:
    """``$MONACO4D_INIT_CACHE`` or ``$XDG_CACHE_HOME/monaco4d/init`` (``~/.cache/monaco4d/init``)."""
    env = os.environ.get("MONACO4D_INIT_CACHE")
    if env:
        return Path(env)
    base = os.environ.get("XDG_CACHE_HOME") or str(Path.home() / ".cache")
    return Path(base) / "monaco4d" / "init"


def pixel_centres(height: int, width: int, stride: int = 1) -> np.ndarray:
    """``[h, w, 2]`` pixel-centre coordinates (u + 0.5, v + 0.5) of every ``stride``-th pixel."""
    v, u = np.mgrid[0:height:stride, 0:width:stride]
    return np.stack([u + 0.5, v + 0.5], axis=-1).astype(np.float64)


def backproject(cam, t: int, rgb: np.ndarray, depth: np.ndarray, select: np.ndarray, stride: int = 1,
                max_depth: float = np.inf, normals: np.ndarray | None = None):
    """World points of the selected pixels with finite depth.

    rgb uint8 [H, W, 3], depth [H, W] z-depth (m), select bool [H, W] ->
    (points [M, 3], colours [M, 3] in [0, 1], footprint [M] = pixel size in metres at that depth * stride);
    with ``normals [H, W, 3]`` also (normals [M, 3], rays [M, 3] unit camera -> point)."""
    h, w = depth.shape
    assert rgb.shape == (h, w, 3) and select.shape == (h, w), (rgb.shape, depth.shape, select.shape)
    uv = pixel_centres(h, w, stride)
    d = depth[::stride, ::stride].astype(np.float64)
    keep = select[::stride, ::stride] & np.isfinite(d) & (d > 0) & (d < max_depth)
    pts = np.asarray(cam.unproject(uv[keep], d[keep], t), np.float64)
    cols = rgb[::stride, ::stride][keep].astype(np.float64) / 255.0
    f = 0.5 * (cam.K(t)[0, 0] + cam.K(t)[1, 1])
    if normals is None:
        return pts, cols, d[keep] / f * stride
    assert normals.shape == (h, w, 3), (normals.shape, depth.shape)
    rays = pts - np.asarray(cam.center(t), np.float64)[None]
    rays /= np.maximum(np.linalg.norm(rays, axis=-1, keepdims=True), 1e-12)
    return pts, cols, d[keep] / f * stride, normals[::stride, ::stride][keep].astype(np.float64), rays


def subsample(n: int, max_points: int, rng: np.random.Generator) -> np.ndarray:
    """Sorted indices of at most ``max_points`` of ``n`` items, uniformly without replacement."""
    if n <= max_points:
        return np.arange(n)
    return np.sort(rng.choice(n, size=max_points, replace=False))


def finest_observations(points: np.ndarray, footprint: np.ndarray, min_fine: int = 3) -> np.ndarray:
    """bool [N]: False for a point with at least ``min_fine`` observations at least 2x finer (footprint one octave
    or more smaller) within its own footprint — where one view sees a surface from near and another from far,
    only the near view's small Gaussians are kept. points [N, 3], footprint [N] (m); vectorised per octave."""
    from scipy.spatial import cKDTree

    assert points.shape == (len(footprint), 3), (points.shape, footprint.shape)
    keep = np.ones(len(points), bool)
    if len(points) < 2:
        return keep
    octave = np.floor(np.log2(np.maximum(footprint, 1e-9))).astype(np.int64)
    for level in np.unique(octave):
        finer = octave < level
        here = octave == level
        if finer.sum() < min_fine:
            continue
        counts = cKDTree(points[finer]).query_ball_point(points[here], r=footprint[here], return_length=True)
        keep[np.flatnonzero(here)[counts >= min_fine]] = False
    return keep


def fineness_ratio(points: np.ndarray, footprint: np.ndarray, radius: float = 5.0, k: int = 64) -> np.ndarray:
    """[N] >= 1: a point's footprint over the finest footprint among its ``k`` nearest points (itself included) that
    lie within ``radius`` x its own footprint; 1 where no neighbour saw the surface finer. points [N, 3], footprint [N]
    (m)."""
    from scipy.spatial import cKDTree

    assert points.shape == (len(footprint), 3), (points.shape, footprint.shape)
    if len(points) == 0:
        return np.ones(0)
    k = min(k, len(points))
    dist, idx = cKDTree(points).query(points, k=k)
    dist, idx = dist.reshape(len(points), k), idx.reshape(len(points), k)
    near = dist <= radius * footprint[:, None]
    finest = np.where(near, footprint[idx], np.inf).min(axis=1)
    return footprint / np.minimum(finest, footprint)


class ContentHasher:
    """Incremental SHA-256 over config, camera matrices and image arrays (dtype, shape and bytes)."""

    def __init__(self, config: dict):
        self.h = hashlib.sha256(CACHE_FORMAT.encode())
        self.h.update(json.dumps(config, sort_keys=True, default=str).encode())

    def add_array(self, tag: str, a: np.ndarray) -> None:
        a = np.ascontiguousarray(a)
        self.h.update(f"{tag}|{a.dtype.str}|{a.shape}".encode())
        self.h.update(a.tobytes())

    def add_camera(self, cam, t: int) -> None:
        self.add_array(f"cam:{cam.id}:K", np.asarray(cam.K(t), np.float64))
        self.add_array(f"cam:{cam.id}:w2c", np.asarray(cam.w2c(t), np.float64))

    def hexdigest(self) -> str:
        return self.h.hexdigest()


def cache_path(cache_dir: Path, sequence_id: str, key: str) -> Path:
    safe = "".join(ch if ch.isalnum() or ch in "-_." else "_" for ch in sequence_id)
    return Path(cache_dir) / f"{safe}-{key[:24]}.pt"


def save_cache(path: Path, state: dict) -> None:
    """Write the t = 0 state (a dict of tensors / plain values) atomically."""
    buf = io.BytesIO()
    torch.save({"format": CACHE_FORMAT, "state": state}, buf)
    Path(path).parent.mkdir(parents=True, exist_ok=True)
    atomic_write_bytes(path, buf.getvalue())


def load_cache(path: Path) -> dict | None:
    """The cached state, or None when absent; a corrupt file raises :class:`InitCacheError`."""
    path = Path(path)
    if not path.is_file():
        return None
    try:
        obj = torch.load(path, map_location="cpu", weights_only=True)
    except Exception as err:  # noqa: BLE001 - any unpickling failure is a corrupt cache file
        raise InitCacheError(f"{path}: unreadable init cache ({type(err).__name__}); delete it to recompute") from None
    if not isinstance(obj, dict) or obj.get("format") != CACHE_FORMAT:
        raise InitCacheError(f"{path}: not a {CACHE_FORMAT} init cache; delete it to recompute")
    return obj["state"]

