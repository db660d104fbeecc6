"""Procedural F1-like cars and their animation along a track.

A car is a set of rigid *parts*: the body (chassis, nose, sidepods, engine cover, halo, helmet,
wings, suspension), the DRS flap (hinged at its leading edge) and four wheels (spinning about
their axles, the front pair steering). Each part's mesh is stored in the part's own frame;
``part_transforms(t)`` gives its world pose ``[P, 4, 4]`` at time t. Because every part is
rigid, the world position at t+1 of the surface point hit at t is the same barycentric mix of
the triangle's vertices posed at t+1 — exact scene flow with no approximation.

Body frame: x forward, y left, z up, origin on the ground midway between the axles.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
import trimesh

from monaco4d.synth import textures as tx
from monaco4d.synth.track import DS, Track

WHEELBASE = 3.6
WHEEL_R = 0.36
PART_NAMES = ("body", "drs", "wheel_fl", "wheel_fr", "wheel_rl", "wheel_rr")
_WHEEL_MOUNTS = {"wheel_fl": (1.8, 0.80, 0.37), "wheel_fr": (1.8, -0.80, 0.37),
                 "wheel_rl": (-1.8, 0.78, 0.45), "wheel_rr": (-1.8, -0.78, 0.45)}  # x, y, tyre width
DRS_HINGE = np.array([-2.22, 0.0, 0.86])
ROLL_PER_ACC = 0.0012   # rad per m/s^2 of lateral acceleration (~2 deg at 3 g)
PITCH_PER_ACC = 0.0008  # rad per m/s^2 of longitudinal acceleration


@dataclass
class CarMesh:
    """Triangles of one car, all parts concatenated. ``verts [V, 3]`` in part frames,
    ``faces [F, 3]``, ``vert_part [V]`` index into PART_NAMES, ``face_material [F]``,
    ``tex [V, 3]`` texture coordinates (body-frame rest position; wheel-local for wheels)."""

    verts: np.ndarray
    faces: np.ndarray
    vert_part: np.ndarray
    face_material: np.ndarray
    tex: np.ndarray
    mounts: np.ndarray  # [P, 4, 4] part frame -> body frame at rest


def _tf(t=(0.0, 0.0, 0.0), R=None) -> np.ndarray:
    m = np.eye(4)
    if R is not None:
        m[:3, :3] = R
    m[:3, 3] = t
    return m


def _rx(a: float) -> np.ndarray:
    c, s = math.cos(a), math.sin(a)
    return np.array([[1, 0, 0], [0, c, -s], [0, s, c]])


def _ry(a: float) -> np.ndarray:
    c, s = math.cos(a), math.sin(a)
    return np.array([[c, 0, s], [0, 1, 0], [-s, 0, c]])


def _rz(a: float) -> np.ndarray:
    c, s = math.cos(a), math.sin(a)
    return np.array([[c, -s, 0], [s, c, 0], [0, 0, 1]])


def _hull(points) -> trimesh.Trimesh:
    return trimesh.convex.convex_hull(np.asarray(points, dtype=np.float64))


def _taper(x0, y0, z0a, z0b, x1, y1, z1a, z1b, mirror=True) -> trimesh.Trimesh:
    """Convex hull of two rectangular cross-sections (half-width y, z range) at x0 and x1."""
    pts = []
    for x, y, za, zb in ((x0, y0, z0a, z0b), (x1, y1, z1a, z1b)):
        for yy in ((y, -y) if mirror else (y[0], y[1])):
            pts += [[x, yy, za], [x, yy, zb]]
    return _hull(pts)


def build_car_mesh() -> CarMesh:
    """The shared geometry of every car (liveries differ by colour and number only)."""
    body: list[tuple[trimesh.Trimesh, int]] = []
    B = body.append
    B((trimesh.creation.box((3.5, 1.4, 0.05), _tf((-0.25, 0.0, 0.08))), tx.CAR_CARBON))          # floor
    B((_taper(-0.5, 0.42, 0.10, 0.70, 1.5, 0.30, 0.15, 0.55), tx.CAR_PAINT))                      # monocoque
    B((_taper(1.5, 0.30, 0.15, 0.55, 3.0, 0.12, 0.16, 0.30), tx.CAR_PAINT))                       # nose
    for sgn in (1.0, -1.0):                                                                        # sidepods
        ys = (0.42 * sgn, 0.86 * sgn)
        ysr = (0.42 * sgn, 0.60 * sgn)
        B((_hull([[x, y, z] for x, yy, zz in ((0.7, ys, (0.12, 0.62)), (-1.2, ysr, (0.12, 0.40)))
                  for y in yy for z in zz]), tx.CAR_PAINT))
    B((_hull([[-0.5, 0.42, 0.10], [-0.5, -0.42, 0.10], [-0.5, 0.40, 0.80], [-0.5, -0.40, 0.80],
              [-0.35, 0.13, 1.06], [-0.35, -0.13, 1.06], [-0.9, 0.1, 1.0], [-0.9, -0.1, 1.0],
              [-2.15, 0.15, 0.15], [-2.15, -0.15, 0.15], [-2.15, 0.12, 0.45], [-2.15, -0.12, 0.45]]),
       tx.CAR_PAINT))                                                                              # engine cover
    B((trimesh.creation.icosphere(subdivisions=2, radius=0.15).apply_translation((0.05, 0.0, 0.80)),
       tx.CAR_HELMET))
    # halo: a tube loop around the cockpit and its centre pillar
    ang = np.radians(np.linspace(-150, 150, 9))
    ring = np.stack([0.15 + 0.45 * np.cos(ang), 0.36 * np.sin(ang), 0.93 + 0.0 * ang], axis=1)
    ring[[0, -1], 2] = 0.72
    for p0, p1 in zip(ring[:-1], ring[1:], strict=True):
        B((trimesh.creation.cylinder(radius=0.035, segment=[p0, p1], sections=8), tx.CAR_CARBON))
    B((trimesh.creation.cylinder(radius=0.04, segment=[ring[4], [0.85, 0.0, 0.6]], sections=8), tx.CAR_CARBON))
    # front wing: main plane, flap, endplates
    B((trimesh.creation.box((0.55, 1.9, 0.03), _tf((2.85, 0.0, 0.10))), tx.CAR_WING))
    B((trimesh.creation.box((0.30, 1.8, 0.02), _tf((2.62, 0.0, 0.17), _ry(-0.35))), tx.CAR_WING))
    for sgn in (1.0, -1.0):
        B((trimesh.creation.box((0.6, 0.02, 0.24), _tf((2.8, 0.95 * sgn, 0.18))), tx.CAR_PAINT))
        B((trimesh.creation.box((0.55, 0.02, 0.55), _tf((-2.35, 0.5 * sgn, 0.62))), tx.CAR_PAINT))  # rear endplate
        B((trimesh.creation.box((0.12, 0.12, 0.06), _tf((0.55, 0.45 * sgn, 0.72))), tx.CAR_CARBON))  # mirror
        for wx, wy in ((1.8, 0.80), (-1.8, 0.78)):  # suspension arms
            for dz in (0.28, 0.46):
                B((trimesh.creation.cylinder(radius=0.02, segment=[[wx * 0.75, 0.3 * sgn, dz],
                                                                    [wx, (wy - 0.15) * sgn, dz]], sections=6),
                   tx.CAR_CARBON))
    B((trimesh.creation.box((0.35, 1.0, 0.03), _tf((-2.40, 0.0, 0.80))), tx.CAR_WING))            # rear main plane
    B((trimesh.creation.box((0.15, 0.05, 0.45), _tf((-2.2, 0.0, 0.55))), tx.CAR_CARBON))           # pillar

    parts: list[tuple[list[tuple[trimesh.Trimesh, int]], np.ndarray, bool]] = [(body, np.eye(4), False)]
    flap = trimesh.creation.box((0.28, 0.98, 0.02), _tf((-0.14, 0.0, 0.0)))
    parts.append(([(flap, tx.CAR_WING)], _tf(DRS_HINGE), False))
    for name in PART_NAMES[2:]:
        x, y, w = _WHEEL_MOUNTS[name]
        tyre = trimesh.creation.cylinder(radius=WHEEL_R, height=w, sections=24, transform=_tf(R=_rx(math.pi / 2)))
        parts.append(([(tyre, tx.CAR_TYRE)], _tf((x, y, WHEEL_R)), True))

    verts, faces, vpart, fmat, tex = [], [], [], [], []
    offset = 0
    for pi, (meshes, mount, wheel_local) in enumerate(parts):
        for mesh, mat in meshes:
            v = np.asarray(mesh.vertices, dtype=np.float64)
            f = np.asarray(mesh.faces, dtype=np.int64)
            verts.append(v)
            faces.append(f + offset)
            vpart.append(np.full(len(v), pi, dtype=np.int32))
            fmat.append(np.full(len(f), mat, dtype=np.int16))
            tex.append(v if wheel_local else v @ mount[:3, :3].T + mount[:3, 3])
            offset += len(v)
    mounts = np.stack([m for _, m, _ in parts])
    return CarMesh(np.concatenate(verts), np.concatenate(faces), np.concatenate(vpart), np.concatenate(fmat),
                   np.concatenate(tex), mounts)


@dataclass
class CarSpec:
    """One car: livery and where it runs relative to the leader."""

    instance_id: int
    name: str
    number: int
    colours: np.ndarray   # [3, 3] linear RGB: primary, accent, number
    lane: float           # lateral offset from the centreline (m, + left)
    lag: float            # time behind the leader at mid-clip (s)
    gain: float           # how fast it closes on the leader (s per s); > 0 is faster


# lateral offsets (m): neighbours at least 2.3 m apart so cars running side by side never touch
_LANES = (1.0, -1.3, 3.3, -3.6, 2.2, -2.5, 0.0, 3.6)
_TEAM_COLOURS = np.array([
    [0.70, 0.02, 0.02], [0.02, 0.05, 0.30], [0.03, 0.25, 0.22], [0.80, 0.30, 0.01],
    [0.60, 0.60, 0.62], [0.02, 0.02, 0.02], [0.02, 0.15, 0.60], [0.35, 0.00, 0.25],
])


def make_cars(n: int, rng: np.random.Generator) -> list[CarSpec]:
    """n cars with distinct liveries and lanes; each follower drafts behind the car ahead, then
    pulls out and overtakes."""
    order = rng.permutation(len(_TEAM_COLOURS))
    cars = []
    for i in range(n):
        primary = _TEAM_COLOURS[order[i % len(order)]]
        accent = np.array([0.85, 0.85, 0.8]) if primary.mean() < 0.4 else np.array([0.05, 0.05, 0.05])
        number_col = np.array([0.9, 0.75, 0.05]) if i % 2 == 0 else np.array([0.9, 0.9, 0.9])
        lag = 0.0 if i == 0 else 0.12 + 0.3 * (i - 1) + float(rng.uniform(0.0, 0.05))
        gain = 0.0 if i == 0 else float(rng.uniform(0.04, 0.09))
        cars.append(CarSpec(i + 1, f"car_{i + 1}", int(rng.integers(1, 99)), np.stack([primary, accent, number_col]),
                            _LANES[i % len(_LANES)], lag, gain))
    return cars


@dataclass
class CarState:
    """Kinematic state of one car at one instant."""

    s: float
    speed: float
    body: np.ndarray  # [4, 4] body -> world
    parts: np.ndarray  # [P, 4, 4] part frame -> world


class Animator:
    """Poses of all cars as a function of clip time. The leader passes the section's focus point
    at mid-clip; ``t0`` is the profile time at clip time 0."""

    def __init__(self, track: Track, cars: list[CarSpec], mesh: CarMesh, duration: float):
        self.track, self.cars, self.mesh = track, cars, mesh
        self.t_mid = duration / 2.0
        self.t0 = float(track.time_at(track.focus_s())) - self.t_mid
        self.dvds = np.gradient(track.v, DS)

    def profile_time(self, car: CarSpec, t: float) -> float:
        return self.t0 + t - (car.lag - car.gain * (t - self.t_mid))

    def arc_length(self, car: CarSpec, t: float) -> float:
        return float(self.track.s_at_time(self.profile_time(car, t)))

    def lane(self, car: CarSpec, t: float) -> float:
        """Lateral offset at time t: a following car drafts in the slipstream of the car ahead
        while more than ~14 m behind, and pulls out into its own lane to overtake as it closes."""
        i = self.cars.index(car)
        if i == 0:
            return car.lane
        ahead = self.cars[i - 1]
        gap = self.arc_length(ahead, t) - self.arc_length(car, t)
        w = float(np.clip((14.0 - gap) / 6.0, 0.0, 1.0))
        w = w * w * (3 - 2 * w)
        return self.lane(ahead, t) * (1 - w) + car.lane * w

    def state(self, car: CarSpec, t: float) -> CarState:
        tr = self.track
        s = self.arc_length(car, t)
        speed = float(tr.speed_at(s)) * (1.0 + car.gain)
        kappa = float(tr.curvature(s))
        a_long = speed * float(np.interp(s, tr.s, self.dvds)) * (1.0 + car.gain)
        a_lat = speed * speed * kappa
        p, tan, left = tr.at(np.array([s]))
        lane = self.lane(car, t)
        pos = p[0] + lane * left[0]
        # heading follows the lane change: yaw = atan(d lane / d s)
        h = 1e-3
        dlane = (self.lane(car, t + h) - self.lane(car, t - h)) / (2 * h * max(speed, 1e-3))
        T, L = tan[0], left[0]
        R_path = np.stack([T, L, np.cross(T, L)], axis=1) @ _rz(math.atan(dlane))
        R = R_path @ _rx(ROLL_PER_ACC * a_lat) @ _ry(-PITCH_PER_ACC * a_long)
        body = _tf(pos, R)
        # parts: DRS opens (flap flattens) above ~55 m/s on straights; wheels spin and front wheels steer
        drs_open = float(np.clip((speed - 50.0) / 10.0, 0.0, 1.0)) * float(abs(kappa) < 1 / 300)
        flap = 0.55 * (1.0 - drs_open)
        steer = math.atan(WHEELBASE * float(tr.curvature(s + WHEELBASE / 2)))
        spin = s / WHEEL_R
        parts = np.empty((len(PART_NAMES), 4, 4))
        parts[0] = body
        parts[1] = body @ self.mesh.mounts[1] @ _tf(R=_ry(flap))
        for k, name in enumerate(PART_NAMES[2:], start=2):
            local = _tf(R=_ry(spin))
            if name.startswith("wheel_f"):
                local = _tf(R=_rz(steer)) @ local
            parts[k] = body @ self.mesh.mounts[k] @ local
        return CarState(s, speed, body, parts)

    def world_vertices(self, t: float) -> np.ndarray:
        """All cars' vertices in world coordinates at time t: ``[C * V, 3]`` (car-major)."""
        out = []
        m = self.mesh
        for car in self.cars:
            parts = self.state(car, t).parts
            Rs, ts = parts[m.vert_part, :3, :3], parts[m.vert_part, :3, 3]
            out.append(np.einsum("vij,vj->vi", Rs, m.verts) + ts)
        return np.concatenate(out) if out else np.zeros((0, 3))
