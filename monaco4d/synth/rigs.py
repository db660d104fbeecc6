"""Camera rigs, as in the paper: trackside cameras along the guardrails (fixed; lateral and
oblique), 7 onboard cameras per car (rigid to the body), 3 drones (tracking, rapid pan, abrupt
zoom with per-frame K) and the t=0 hemisphere rig around each car (split ``init``).

Every camera uses the common 12 mm lens on a 23.76 mm filmback (HFOV ~89.4 deg) except the zoom
drone. Output frame k is at clip time ``times[k]``.
"""

from __future__ import annotations

import math

import numpy as np

from monaco4d.cameras import Camera, intrinsics_from_lens, look_at
from monaco4d.synth.world import World

FOCAL_MM = 12.0
SENSOR_W_MM = 23.76
SENSOR_H_MM = 13.365
TRACKSIDE_TYPES = ("lateral", "oblique", "lateral", "oblique")


def lens_K(width: int, height: int, focal_mm: float = FOCAL_MM) -> np.ndarray:
    return intrinsics_from_lens(focal_mm, SENSOR_W_MM, width, height)


def _static(cam_id: str, modality: str, split: str, K: np.ndarray, w2c: np.ndarray, width: int, height: int,
            first: int, last: int, extra: dict | None = None) -> Camera:
    n = last - first + 1
    return Camera(cam_id, modality, split, width, height, np.repeat(K[None], n, 0), np.repeat(w2c[None], n, 0),
                  first, last, extra=extra or {})


def test_indices(n: int, n_test: int) -> set[int]:
    """Deterministic split: test cameras are spread evenly, starting at the second oblique camera
    position (index 1), so held-out views look along the track at the passing cars."""
    if n_test <= 0:
        return set()
    cand = [k for k in range(n) if TRACKSIDE_TYPES[k % 4] == "oblique"] or list(range(n))
    picks = np.linspace(0, len(cand) - 1, n_test + 2)[1:-1] if n_test < len(cand) else np.arange(len(cand))
    return {cand[int(round(p))] for p in picks}


def coverage(world: World, times: np.ndarray) -> tuple[float, float, float]:
    """Arc-length range covered by any car during the clip, and the leader's mid-clip position."""
    an = world.animator
    ss = [an.state(c, float(t)).s for c in world.cars for t in (times[0], times[-1])]
    mid = an.state(world.cars[0], float(0.5 * (times[0] + times[-1]))).s
    return float(min(ss)), float(max(ss)), float(mid)


def trackside(world: World, n: int, n_test: int, times: np.ndarray, width: int, height: int) -> list[Camera]:
    """n fixed cameras near the guardrails over the stretch the cars cover (plus a margin), sides and
    orientations alternating: lateral (across the track, the large-displacement views) and oblique
    (looking along the track towards the middle of the action)."""
    tr = world.track
    s_a, s_b, s_mid = coverage(world, times)
    margin = 6.0
    s_pos = np.linspace(max(1.0, s_a - margin), min(tr.length - 1.0, s_b + margin), n) if n > 1 else np.array([s_mid])
    K = lens_K(width, height)
    tests = test_indices(n, n_test)
    cams = []
    hw = tr.half_width
    for k, s in enumerate(s_pos):
        side = 1.0 if (k // 2) % 2 == 0 else -1.0
        kind = TRACKSIDE_TYPES[k % 4]
        if kind == "lateral":
            eye = tr.point(np.array([s]), np.array([side * (hw + 0.8)]), 1.2)[0]  # just in front of the rail
            target = tr.point(np.array([s]), np.array([0.0]), 0.5)[0]
        else:
            ahead = s_mid - s
            step = math.copysign(min(25.0, max(12.0, abs(ahead))), ahead if abs(ahead) > 1e-6 else -1.0)
            eye = tr.point(np.array([s]), np.array([side * (hw + 0.6)]), 2.0)[0]
            target = tr.point(np.array([np.clip(s + step, 0, tr.length)]), np.array([0.0]), 0.5)[0]
        split = "test" if k in tests else "train"
        cams.append(_static(f"ts{k:03d}", "trackside", split, K, look_at(eye, target), width, height, 0,
                            len(times) - 1, {"orientation": kind, "arc_length_m": round(float(s), 3)}))
    return cams


def hemisphere(world: World, n_per_car: int, width: int, height: int, t0: float) -> list[Camera]:
    """A dense hemisphere of cameras around each car at frame 0 (split init)."""
    K = lens_K(width, height)
    cams = []
    an = world.animator
    rings = (12.0, 32.0, 55.0, 78.0)
    for car in world.cars:
        body = an.state(car, t0).body
        centre = body[:3, 3] + body[:3, :3] @ np.array([0.0, 0.0, 0.5])
        for j in range(n_per_car):
            elev = math.radians(rings[j % len(rings)])
            az = 2 * math.pi * j / n_per_car + 0.4 * (j % len(rings))
            r = 6.5
            off = np.array([math.cos(az) * math.cos(elev), math.sin(az) * math.cos(elev), math.sin(elev)]) * r
            eye = centre + body[:3, :3] @ off
            cams.append(_static(f"hemi-car{car.instance_id}-{j:02d}", "hemisphere", "init", K, look_at(eye, centre),
                                width, height, 0, 0))
    return cams


# (name, eye in body frame, viewing direction in body frame)
ONBOARD_MOUNTS = (
    ("tcam-fwd", (-0.35, 0.0, 1.17), (1.0, 0.0, -0.08)),
    ("tcam-rear", (-0.35, 0.0, 1.17), (-1.0, 0.0, -0.15)),
    ("nose", (2.7, 0.0, 0.44), (1.0, 0.0, -0.02)),
    ("sidepod-left", (0.1, 0.95, 0.72), (0.15, 1.0, -0.1)),
    ("mirror-right", (0.55, -0.62, 0.80), (-1.0, -0.12, -0.05)),
    ("driver", (0.22, 0.0, 0.98), (1.0, 0.0, -0.12)),
    ("rear-wing", (-2.65, 0.0, 0.98), (-1.0, 0.0, -0.2)),
)


def onboard(world: World, times: np.ndarray, width: int, height: int) -> list[Camera]:
    """Seven cameras rigid to each car's body (forward, rear, lateral, driver)."""
    K = lens_K(width, height)
    cams = []
    an = world.animator
    for car in world.cars:
        bodies = np.stack([an.state(car, float(t)).body for t in times])
        for name, eye, fwd in ONBOARD_MOUNTS:
            e = np.asarray(eye)
            c2w_body = np.linalg.inv(look_at(e, e + np.asarray(fwd)))
            w2cs = np.stack([np.linalg.inv(b @ c2w_body) for b in bodies])
            cams.append(Camera(f"onb-car{car.instance_id}-{name}", "onboard", "train", width, height,
                               np.repeat(K[None], len(times), 0), w2cs, 0, len(times) - 1,
                               parent=str(car.instance_id), extra={"mount": name}))
    return cams


def drones(world: World, times: np.ndarray, width: int, height: int) -> list[Camera]:
    """Three broadcast drones: tracking the leader, a fixed hover with a rapid pan, and an
    abrupt zoom (12 -> 35 -> 18 mm, per-frame K)."""
    an, tr = world.animator, world.track
    leader = world.cars[0]
    states = [an.state(leader, float(t)) for t in times]
    pos = np.stack([s.body[:3, 3] for s in states]) + np.array([0.0, 0.0, 0.5])
    fwd = np.stack([s.body[:3, 0] for s in states])
    left = np.stack([s.body[:3, 1] for s in states])
    n = len(times)
    K = lens_K(width, height)
    _, _, s_mid = coverage(world, times)
    cams = []
    # tracking: behind, to the side and above the leader, smoothed follow
    eye = pos - 14.0 * fwd + 7.0 * left + np.array([0.0, 0.0, 9.0])
    w2cs = np.stack([look_at(eye[i], pos[i]) for i in range(n)])
    cams.append(Camera("drone-track", "drone", "train", width, height, np.repeat(K[None], n, 0), w2cs, 0, n - 1,
                       extra={"trajectory": "tracking"}))
    # rapid pan: hovering close to the apex, yawing to keep the car centred
    hover = tr.point(np.array([s_mid]), np.array([tr.half_width + 14.0]), 16.0)[0]
    w2cs = np.stack([look_at(hover, pos[i]) for i in range(n)])
    cams.append(Camera("drone-pan", "drone", "train", width, height, np.repeat(K[None], n, 0), w2cs, 0, n - 1,
                       extra={"trajectory": "rapid-pan"}))
    # abrupt zoom: far hover, focal length jumps within two frames
    far = tr.point(np.array([max(0.0, s_mid - 60.0)]), np.array([-(tr.half_width + 10.0)]), 22.0)[0]
    w2cs = np.stack([look_at(far, pos[i]) for i in range(n)])
    k = np.arange(n) / max(n - 1, 1)
    focal = np.where(k < 0.35, 12.0, np.where(k < 0.7, 35.0, 18.0))
    ramp = (k >= 0.35) & (k < 0.35 + 1.5 / max(n - 1, 1))
    focal[ramp] = 23.0  # one in-between frame: abrupt, not instantaneous
    Ks = np.stack([lens_K(width, height, f) for f in focal])
    cams.append(Camera("drone-zoom", "drone", "train", width, height, Ks, w2cs, 0, n - 1,
                       extra={"trajectory": "abrupt-zoom", "focal_length_mm_per_frame": focal.tolist()}))
    return cams
