"""Ground-truth self-consistency checks (``monaco4d validate --deep``), for any dataset in format v1.

Per camera and frame:
- layer coherence: sky (mask 65535) <=> +inf depth <=> NaN flow3d <=> flowvalid hit bit 0;
  unit normals on surfaces, 0 on sky; zero flow3d on static surfaces (mask 0);
- reprojection: each surface pixel is lifted with its depth, moved by flow3d and projected into
  the same camera at t+1; the flowvalid bits implied by that point (behind the camera, outside the
  image, depth test against the t+1 depth map) must match the stored ones;
- instance agreement: a visible moved instance pixel lands on the same instance at t+1;
- photometric warping: the colour at the reprojected position in frame t+1 matches frame t
  clearly better than with the flow scaled by 1.2 (the error of a flow 20 % off), on the pixels
  where brightness constancy holds (surface orientation kept, sample inside the instance).
Problems come back as ``path: problem`` lines, worst cameras first; :func:`deep_report` gives the
per-camera figures (and per frame pair), :func:`pair_warp` the warped image and error map of one
frame pair (the pictures of ``validate --deep --report``).
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from monaco4d.cameras import Camera, pixel_grid, project_points, unproject_points
from monaco4d.schema import FLOW_BEHIND_CAMERA, FLOW_HIT, FLOW_OUT_OF_FRAME, FLOW_VISIBLE_NEXT

DEPTH_RTOL = 0.01  # relative tolerance of the t+1 depth test


def moved_points(depth: np.ndarray, flow3d: np.ndarray, cam: Camera, t: int) -> np.ndarray:
    """Pixel centres lifted with depth ``[H, W]`` at frame t and moved by flow3d ``[H, W, 3]``:
    world points at t+1 ``[H, W, 3]`` (NaN where depth is not finite)."""
    H, W = depth.shape
    assert flow3d.shape == (H, W, 3), f"flow3d must be [{H}, {W}, 3], got {flow3d.shape}"
    d = depth.astype(np.float64)
    finite = np.isfinite(d)
    pts = unproject_points(pixel_grid(W, H), np.where(finite, d, 1.0), cam.K(t), cam.w2c(t))
    pts = pts + flow3d.astype(np.float64)
    pts[~finite] = np.nan
    return pts


def in_view(uv: np.ndarray, z: np.ndarray, width: int, height: int) -> np.ndarray:
    """Points at pixel positions uv ``[N, 2]`` with camera depth z ``[N]`` that lie in front of the
    camera and inside a ``width`` x ``height`` image ``[N]``."""
    return (z > 0) & (uv[:, 0] >= 0) & (uv[:, 0] < width) & (uv[:, 1] >= 0) & (uv[:, 1] < height)


def depth_interval_test(uv: np.ndarray, z: np.ndarray, depth: np.ndarray, rtol: float = DEPTH_RTOL) -> np.ndarray:
    """Visibility of points at continuous pixel positions uv ``[N, 2]`` with camera depth z ``[N]``
    against a depth map ``[H, W]``: visible when z lies within the range of the 2x2 surrounding
    pixel-centre depths, widened by rtol. Exact for planar surfaces (inverse depth is affine in the
    image), and it does not reject points on silhouettes."""
    H, W = depth.shape
    x0 = np.clip(np.floor(uv[:, 0] - 0.5).astype(np.int64), 0, W - 1)
    y0 = np.clip(np.floor(uv[:, 1] - 0.5).astype(np.int64), 0, H - 1)
    x1, y1 = np.minimum(x0 + 1, W - 1), np.minimum(y0 + 1, H - 1)
    d = np.stack([depth[y0, x0], depth[y0, x1], depth[y1, x0], depth[y1, x1]], axis=1).astype(np.float64)
    lo, hi = d.min(axis=1), d.max(axis=1)
    return (z >= lo * (1 - rtol)) & (z <= hi * (1 + rtol))


def flowvalid_bits(depth: np.ndarray, flow3d: np.ndarray, cam: Camera, t: int, depth_next: np.ndarray,
                   cam_next: Camera | None = None, rtol: float = DEPTH_RTOL) -> np.ndarray:
    """The flowvalid bitmask ``uint8 [H, W]`` implied by depth ``[H, W]`` and flow3d ``[H, W, 3]`` at
    frame t and the depth ``[H, W]`` of the same camera at t+1: bit0 surface hit, bit1 visible at t+1
    (depth interval test), bit2 projects outside the image, bit3 behind the camera."""
    H, W = depth.shape
    nxt = cam_next or cam
    assert depth_next.shape == (nxt.height, nxt.width)
    pts = moved_points(depth, flow3d, cam, t)
    hit = np.isfinite(depth) & np.all(np.isfinite(flow3d), axis=-1)
    bits = np.zeros((H, W), dtype=np.uint8)
    bits[hit] = FLOW_HIT
    p = pts[hit]
    uv, z = project_points(p, nxt.K(t + 1), nxt.w2c(t + 1))
    behind = ~(z > 0)
    Wn, Hn = nxt.width, nxt.height
    outside = ~behind & ((uv[:, 0] < 0) | (uv[:, 0] >= Wn) | (uv[:, 1] < 0) | (uv[:, 1] >= Hn))
    inside = ~behind & ~outside
    vis = np.zeros(len(p), dtype=bool)
    vis[inside] = depth_interval_test(uv[inside], z[inside], depth_next, rtol)
    sub = bits[hit]
    sub[behind] |= FLOW_BEHIND_CAMERA
    sub[outside] |= FLOW_OUT_OF_FRAME
    sub[vis] |= FLOW_VISIBLE_NEXT
    bits[hit] = sub
    return bits


# ------------------------------------------------------------------------------- deep dataset check

STATIC_FLOW_ATOL = 1e-5     # m: flow3d on static surfaces must be zero
NORMAL_ATOL = 2e-2          # unit-length tolerance (half-float normals are allowed)
FLOWVALID_MAX_DISAGREE = 0.01   # fraction of hit pixels whose stored bits differ from the recomputed ones
MASK_MAX_MISMATCH = 0.05    # fraction of visible dynamic pixels landing on another instance at t+1
PHOTO_MIN_RATIO = 1.25      # a flow 20 % off must warp at least this much worse than the stored flow
PHOTO_MIN_PIXELS = 200      # evidence needed before the photometric check judges a camera
FLOW_SCALE_PROBE = 1.2
# Brightness constancy only holds where the surface keeps its orientation: a spinning tyre's tread
# turns tens of degrees per frame and its shading changes with it, correctly. The photometric check
# therefore uses pixels whose normal turns less than ~14 degrees and whose 2x2 sample at t+1 stays
# on the same instance (no blending with the background at silhouettes).
PHOTO_NORMAL_COS = 0.97


@dataclass
class FrameIssue:
    path: str
    problem: str
    severity: float  # for ranking the worst offenders


@dataclass
class PairFigures:
    """Deep-check figures of one frame pair (t, t+1) of a camera (its share of the CameraReport sums)."""

    t: int
    hit_pixels: int
    flowvalid_disagree: int
    dyn_visible: int
    mask_mismatch: int
    photo_err: float
    photo_err_probe: float
    photo_pixels: int

    @property
    def flowvalid_fails(self) -> bool:
        """More than FLOWVALID_MAX_DISAGREE of the pair's surface pixels disagree (the per-frame check)."""
        return _flowvalid_over_limit(self.flowvalid_disagree, self.hit_pixels)

    @property
    def photometric(self) -> tuple[float, float]:
        """Mean warping error of the stored flow and of the probe flow over the pair (NaN without evidence)."""
        return _mean_errors(self.photo_err, self.photo_err_probe, self.photo_pixels)


def _flowvalid_over_limit(disagree: int, hit: int) -> bool:
    return hit > 0 and disagree > FLOWVALID_MAX_DISAGREE * hit


def _mean_errors(err: float, err_probe: float, pixels: int) -> tuple[float, float]:
    if pixels == 0:
        return float("nan"), float("nan")
    return err / pixels, err_probe / pixels


_PAIR_COUNTERS = ("hit_pixels", "flowvalid_disagree", "dyn_visible", "mask_mismatch", "photo_err",
                  "photo_err_probe", "photo_pixels")


@dataclass
class CameraReport:
    """Deep-check figures of one camera (sums over its frames)."""

    sequence: str
    camera: str
    frames: int = 0
    hit_pixels: int = 0
    flowvalid_disagree: int = 0
    dyn_visible: int = 0
    mask_mismatch: int = 0
    photo_err: float = 0.0          # sum of mean-abs RGB error (0-255) x pixels, stored flow
    photo_err_probe: float = 0.0    # same with the flow scaled by 1.2
    photo_pixels: int = 0
    issues: list[FrameIssue] = field(default_factory=list)
    pairs: list[PairFigures] = field(default_factory=list)  # one per checked frame pair, in frame order

    @property
    def photometric(self) -> tuple[float, float]:
        """Mean warping error of the stored flow and of the probe flow (NaN without evidence)."""
        return _mean_errors(self.photo_err, self.photo_err_probe, self.photo_pixels)

    def to_json(self) -> dict:
        e, p = self.photometric
        return {"sequence": self.sequence, "camera": self.camera, "frames": self.frames,
                "hit_pixels": self.hit_pixels, "flowvalid_disagree": self.flowvalid_disagree,
                "dyn_visible": self.dyn_visible, "mask_mismatch": self.mask_mismatch,
                "photo_error": e, "photo_error_probe": p, "photo_pixels": self.photo_pixels,
                "problems": len(self.issues)}


def _bilinear(img: np.ndarray, uv: np.ndarray) -> np.ndarray:
    """Sample ``img [H, W, C]`` at continuous pixel coordinates ``uv [N, 2]`` (centres at +0.5)."""
    H, W = img.shape[:2]
    x = np.clip(uv[:, 0] - 0.5, 0, W - 1)
    y = np.clip(uv[:, 1] - 0.5, 0, H - 1)
    x0, y0 = np.floor(x).astype(np.int64), np.floor(y).astype(np.int64)
    x1, y1 = np.minimum(x0 + 1, W - 1), np.minimum(y0 + 1, H - 1)
    fx, fy = (x - x0)[:, None], (y - y0)[:, None]
    im = img.astype(np.float64)
    return (im[y0, x0] * (1 - fx) * (1 - fy) + im[y0, x1] * fx * (1 - fy)
            + im[y1, x0] * (1 - fx) * fy + im[y1, x1] * fx * fy)


def _nearest(img: np.ndarray, uv: np.ndarray) -> np.ndarray:
    """Values of ``img [H, W, ...]`` at the pixel containing each uv ``[N, 2]`` (clipped to the image)."""
    H, W = img.shape[:2]
    x = np.clip(np.floor(uv[:, 0]).astype(np.int64), 0, W - 1)
    y = np.clip(np.floor(uv[:, 1]).astype(np.int64), 0, H - 1)
    return img[y, x]


def _neighbour_ids(mask: np.ndarray, uv: np.ndarray) -> np.ndarray:
    """Mask ids of the 2x2 pixel centres around each uv ``[N, 2]`` -> ``[N, 4]``."""
    H, W = mask.shape
    x0 = np.clip(np.floor(uv[:, 0] - 0.5).astype(np.int64), 0, W - 1)
    y0 = np.clip(np.floor(uv[:, 1] - 0.5).astype(np.int64), 0, H - 1)
    x1, y1 = np.minimum(x0 + 1, W - 1), np.minimum(y0 + 1, H - 1)
    return np.stack([mask[y0, x0], mask[y0, x1], mask[y1, x0], mask[y1, x1]], axis=1)


def check_frame_layers(seq, cam: Camera, t: int, rep: CameraReport) -> dict:
    """Per-frame coherence of depth / normals / mask (and flow3d / flowvalid where present)."""
    from monaco4d.schema import LAYERS, MASK_SKY

    depth, mask, normals = seq.depth(cam, t), seq.mask(cam, t), seq.normals(cam, t)
    sky = mask == MASK_SKY
    finite = np.isfinite(depth)
    where = str(LAYERS["depth"].path(seq.path, cam.id, t))
    bad = int(np.count_nonzero(sky == finite))
    if bad:
        rep.issues.append(FrameIssue(where, f"{bad} pixel(s) where sky in the mask (65535) and +inf depth disagree",
                                     1.0 + bad))
    if np.any(finite & (depth <= 0)):
        rep.issues.append(FrameIssue(where, "non-positive depth on surface pixels", 1.0))
    nlen = np.linalg.norm(normals.astype(np.float64), axis=-1)
    bad_n = int(np.count_nonzero(finite & (np.abs(nlen - 1) > NORMAL_ATOL)) + np.count_nonzero(~finite & (nlen > 0)))
    if bad_n:
        rep.issues.append(FrameIssue(str(LAYERS["normal"].path(seq.path, cam.id, t)),
                                     f"{bad_n} normal(s) not unit length on surfaces or not 0 on sky", 1.0 + bad_n))
    out = {"depth": depth, "mask": mask, "normals": normals}
    if t < cam.last:
        flow, fv = seq.flow3d(cam, t), seq.flowvalid(cam, t)
        fpath = str(LAYERS["flow3d"].path(seq.path, cam.id, t))
        flow_finite = np.all(np.isfinite(flow), axis=-1)
        bad_f = int(np.count_nonzero(flow_finite != finite))
        if bad_f:
            rep.issues.append(FrameIssue(fpath, f"{bad_f} pixel(s) with flow3d finite on sky or NaN on a surface",
                                         1.0 + bad_f))
        static = finite & (mask == 0)
        moving = int(np.count_nonzero(static & (np.abs(np.nan_to_num(flow)).max(axis=-1) > STATIC_FLOW_ATOL)))
        if moving:
            rep.issues.append(FrameIssue(fpath, f"{moving} static pixel(s) (mask 0) with non-zero flow3d",
                                         1.0 + moving))
        hit_bit = (fv & FLOW_HIT) > 0
        bad_b = int(np.count_nonzero(hit_bit != finite) + np.count_nonzero(~finite & (fv != 0)))
        if bad_b:
            rep.issues.append(FrameIssue(str(LAYERS["flowvalid"].path(seq.path, cam.id, t)),
                                         f"{bad_b} pixel(s) where the hit bit disagrees with depth or sky "
                                         "pixels carry flags", 1.0 + bad_b))
        out.update(flow=flow, flowvalid=fv)
    return out


def check_flow_pair(seq, cam: Camera, t: int, cur: dict, nxt: dict, rgb: np.ndarray, rgb_next: np.ndarray,
                    rep: CameraReport) -> None:
    """Reprojection of frame t into t+1 with flow3d: flowvalid agreement, instance agreement and the
    photometric warping error against a 1.2x probe flow."""
    from monaco4d.schema import LAYERS, MAX_INSTANCE_ID

    depth, flow, fv, mask = cur["depth"], cur["flow"], cur["flowvalid"], cur["mask"]
    bits = flowvalid_bits(depth, np.nan_to_num(flow), cam, t, nxt["depth"])
    hit = np.isfinite(depth)
    dis = int(np.count_nonzero((bits != fv) & hit))
    n_hit = int(np.count_nonzero(hit))
    rep.hit_pixels += n_hit
    rep.flowvalid_disagree += dis
    if _flowvalid_over_limit(dis, n_hit):
        rep.issues.append(FrameIssue(
            str(LAYERS["flowvalid"].path(seq.path, cam.id, t)),
            f"{100.0 * dis / n_hit:.1f}% of surface pixels have flowvalid bits that disagree with depth + flow3d "
            f"reprojected into frame {t + 1}", 10.0 * dis / n_hit))
    dyn = hit & (mask >= 1) & (mask <= MAX_INSTANCE_ID) & ((bits & FLOW_VISIBLE_NEXT) > 0)
    if not np.any(dyn):
        return
    pts = moved_points(depth, np.nan_to_num(flow), cam, t)[dyn]
    uv, _ = project_points(pts, cam.K(t + 1), cam.w2c(t + 1))
    ids = _neighbour_ids(nxt["mask"], uv)
    mism = int(np.count_nonzero(~np.any(ids == mask[dyn][:, None], axis=1)))
    rep.dyn_visible += int(np.count_nonzero(dyn))
    rep.mask_mismatch += mism
    # photometric: stored flow vs the same flow scaled by 1.2 (sky never counts)
    probe_pts = moved_points(depth, FLOW_SCALE_PROBE * np.nan_to_num(flow), cam, t)[dyn]
    uvp, zp = project_points(probe_pts, cam.K(t + 1), cam.w2c(t + 1))
    ok = in_view(uvp, zp, cam.width, cam.height)
    ok &= np.linalg.norm(uvp - uv, axis=1) > 1.0  # the probe must actually move the sample
    ok &= np.all(ids == mask[dyn][:, None], axis=1)  # interior at t+1: bilinear sampling stays on the car
    n_now = cur["normals"][dyn].astype(np.float64)
    n_next = _nearest(nxt["normals"], uv).astype(np.float64)
    ok &= np.sum(n_now * n_next, axis=1) > PHOTO_NORMAL_COS
    if np.count_nonzero(ok) == 0:
        return
    src = rgb[dyn][ok].astype(np.float64)
    e = np.abs(_bilinear(rgb_next, uv[ok]) - src).mean(axis=1)
    ep = np.abs(_bilinear(rgb_next, uvp[ok]) - src).mean(axis=1)
    rep.photo_err += float(e.sum())
    rep.photo_err_probe += float(ep.sum())
    rep.photo_pixels += int(np.count_nonzero(ok))


def camera_report(seq, cam: Camera) -> CameraReport:
    rep = CameraReport(seq.id, cam.id)
    prev = None
    prev_rgb = None
    for t in cam.frames:
        cur = check_frame_layers(seq, cam, t, rep)
        rgb = seq.rgb(cam, t)
        if prev is not None and "flow" in prev:
            # the pair's share of the sums (what the report needs to pick a camera's worst pair)
            before = [getattr(rep, k) for k in _PAIR_COUNTERS]
            check_flow_pair(seq, cam, t - 1, prev, cur, prev_rgb, rgb, rep)
            rep.pairs.append(PairFigures(t - 1, *(getattr(rep, k) - b for k, b in zip(_PAIR_COUNTERS, before,
                                                                                     strict=True))))
        prev, prev_rgb = cur, rgb
        rep.frames += 1
    if rep.dyn_visible and rep.mask_mismatch > MASK_MAX_MISMATCH * rep.dyn_visible:
        rep.issues.append(FrameIssue(
            f"{seq.path / 'flow3d' / cam.id}",
            f"{100.0 * rep.mask_mismatch / rep.dyn_visible:.1f}% of visible instance pixels land on another "
            f"instance or the background at t+1 when moved by flow3d", 10.0 * rep.mask_mismatch / rep.dyn_visible))
    e, p = rep.photometric
    if rep.photo_pixels >= PHOTO_MIN_PIXELS and not (p >= PHOTO_MIN_RATIO * e):
        rep.issues.append(FrameIssue(
            f"{seq.path / 'flow3d' / cam.id}",
            f"photometric warping error {e:.1f} (0-255) is not clearly below that of the flow scaled by "
            f"{FLOW_SCALE_PROBE} ({p:.1f})", 5.0 + e / max(p, 1e-9)))
    return rep


def deep_report(root, sequences=None, progress: bool = False, cameras=None,
                complete_only: bool = False) -> list[CameraReport]:
    """Per-camera deep-check reports of a dataset root (every camera of every sequence, or only
    the camera ids in ``cameras``). ``complete_only`` skips cameras that lack a layer directory
    (a partial download: ``validate --partial --deep``)."""
    from pathlib import Path

    from tqdm import tqdm

    from monaco4d.dataset import Dataset
    from monaco4d.schema import LAYERS
    from monaco4d.validate import present_layers

    ds = Dataset(Path(root))
    ids = ds.sequence_ids if not sequences else list(sequences)
    jobs = []
    for sid in ids:
        seq = ds[sid]
        jobs += [(seq, c) for c in seq.cameras() if (cameras is None or c.id in cameras)
                 and (not complete_only or len(present_layers(seq.path, c)) == len(LAYERS))]
    reports = []
    for seq, cam in tqdm(jobs, desc="validate --deep", unit="cam", disable=not progress, leave=False):
        reports.append(camera_report(seq, cam))
    return reports


def check_dataset(root, sequences=None, progress: bool = False, max_frames_per_camera: int = 3,
                  cameras=None) -> list[str]:
    """Ground-truth self-consistency of a dataset: ``path: problem`` lines, worst cameras first and
    at most ``max_frames_per_camera`` frame-level lines per camera (then a count of the rest).
    Empty when every check passes. ``cameras`` restricts the check to these camera ids."""
    return deep_check(root, sequences, progress, max_frames_per_camera, cameras)[1]


def deep_check(root, sequences=None, progress: bool = False, max_frames_per_camera: int = 3,
               cameras=None, complete_only: bool = False) -> tuple[list[CameraReport], list[str]]:
    """:func:`check_dataset`'s lines together with the per-camera reports they come from (one pass
    over the data); an unknown sequence is a :class:`~monaco4d.errors.Monaco4DError`."""
    from monaco4d.errors import Monaco4DError

    try:
        reports = deep_report(root, sequences, progress, cameras, complete_only)
    except KeyError as err:
        raise Monaco4DError(str(err.args[0]) if err.args else str(err)) from None
    return reports, problem_lines(reports, max_frames_per_camera)


def problem_lines(reports: list[CameraReport], max_frames_per_camera: int = 3) -> list[str]:
    """``path: problem`` lines of deep-check reports, worst camera first, at most
    ``max_frames_per_camera`` lines per camera plus a count of the rest."""
    lines: list[tuple[float, list[str]]] = []
    for rep in reports:
        if not rep.issues:
            continue
        ranked = sorted(rep.issues, key=lambda i: -i.severity)
        out = [f"{i.path}: {i.problem}" for i in ranked[:max_frames_per_camera]]
        if len(ranked) > max_frames_per_camera:
            out.append(f"{ranked[max_frames_per_camera].path.rsplit('/', 1)[0]}: "
                       f"... and {len(ranked) - max_frames_per_camera} more problem(s) in camera {rep.camera}")
        lines.append((ranked[0].severity, out))
    lines.sort(key=lambda x: -x[0])
    return [line for _, group in lines for line in group]


def camera_severity(rep: CameraReport) -> float:
    """Severity of a camera's worst problem (0 when it passes): the key that orders the problem lines."""
    return max((i.severity for i in rep.issues), default=0.0)


def worst_pair(rep: CameraReport) -> int | None:
    """Frame t of the camera's worst checked pair (t, t+1), None without pairs: the pair with the
    largest flowvalid disagreement among those over the per-frame limit, else the one with the
    largest summed photometric error of the stored flow, else the most visible moving pixels."""
    if not rep.pairs:
        return None

    def key(p: PairFigures) -> tuple[float, float, int]:
        frac = p.flowvalid_disagree / p.hit_pixels if p.flowvalid_fails else 0.0
        return (frac, p.photo_err, p.dyn_visible)

    return max(rep.pairs, key=key).t


def stored_flow_warp(rgb: np.ndarray, rgb_next: np.ndarray, depth: np.ndarray, flow3d: np.ndarray,
                     flowvalid: np.ndarray, cam: Camera, t: int) -> tuple[np.ndarray, np.ndarray]:
    """Frame t+1 warped back onto frame t's pixel grid with the stored flow, and its error.

    rgb, rgb_next ``uint8 [H, W, 3]`` (frames t and t+1 of ``cam``), depth ``[H, W]``, flow3d
    ``[H, W, 3]`` and flowvalid ``uint8 [H, W]`` of frame t. Each pixel of t is moved by flow3d and
    projected into t+1 (as the deep check does), and frame t+1 is sampled there bilinearly. Defined
    where the stored flowvalid says the point is visible at t+1 and the projection lies in front of
    the camera and inside the image. Returns the warped image ``float64 [H, W, 3]`` (0-255) and the
    mean absolute RGB error against frame t ``float64 [H, W]`` (0-255); both NaN where undefined.
    """
    H, W = depth.shape
    assert rgb.shape == rgb_next.shape == (H, W, 3) and flowvalid.shape == (H, W)
    warped = np.full((H, W, 3), np.nan)
    error = np.full((H, W), np.nan)
    sel = np.isfinite(depth) & ((flowvalid & FLOW_VISIBLE_NEXT) > 0)
    if not np.any(sel):
        return warped, error
    pts = moved_points(depth, np.nan_to_num(flow3d), cam, t)[sel]
    uv, z = project_points(pts, cam.K(t + 1), cam.w2c(t + 1))
    ok = in_view(uv, z, cam.width, cam.height)
    idx = np.flatnonzero(sel)[ok]
    sample = _bilinear(rgb_next, uv[ok])
    warped.reshape(-1, 3)[idx] = sample
    error.reshape(-1)[idx] = np.abs(sample - rgb.reshape(-1, 3)[idx].astype(np.float64)).mean(axis=1)
    return warped, error


def pair_warp(seq, cam: Camera, t: int) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """The pair (t, t+1) of ``cam`` read from a sequence and :func:`stored_flow_warp` of it: frame t,
    frame t+1 (``uint8 [H, W, 3]``), the warped image ``[H, W, 3]`` and the error map ``[H, W]``."""
    rgb, rgb_next = seq.rgb(cam, t), seq.rgb(cam, t + 1)
    warped, error = stored_flow_warp(rgb, rgb_next, seq.depth(cam, t), seq.flow3d(cam, t), seq.flowvalid(cam, t),
                                     cam, t)
    return rgb, rgb_next, warped, error
