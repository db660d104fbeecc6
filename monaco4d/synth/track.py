"""Track sections modelled after the paper's: centreline splines, elevation and a speed profile.

A section is a *curvature spline*: a piecewise-constant curvature program (straights and arcs)
smoothed with a Gaussian so curvature changes continuously (like the clothoid transitions of real
roads), integrated once for heading and once for position. Curvature is then known exactly,
which gives the speed profile (lateral-acceleration limit, braking into corners, accelerating out)
and the body roll of the cars.

Arrays are sampled every ``DS`` metres of arc length: ``s [S]``, ``xyz [S, 3]``, ``heading [S]``,
``kappa [S]``.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np

DS = 0.25  # arc-length sampling (m)
G = 9.81

# Dynamics of the speed profile (m/s, m/s^2). Lateral grip ~3g gives 15-25 m/s in hairpins.
V_TOP = 84.0        # ~302 km/h on the straights
A_LAT = 32.0
A_ACCEL = 11.0
A_BRAKE = 38.0
SPEED_SCALE = 0.9   # the paper slows vehicles by ~10 % so each camera sees more frames


@dataclass(frozen=True)
class SectionSpec:
    """Program of one section. ``segments``: ("S", length) or ("A", radius, signed angle deg, +left)."""

    name: str
    segments: tuple
    width: float = 10.0
    grade: tuple = ()            # (s0, s1, slope) ramps: the road climbs `slope` m/m between s0 and s1
    tunnel: tuple | None = None  # (s0, s1) enclosed part
    focus: float = 0.5           # fraction of the length where the clip is centred (the corner apex)
    grandstands: bool = False
    sea_side: int = 0            # +1 left / -1 right: open view to the harbour on that side


SECTIONS: dict[str, SectionSpec] = {
    "main-straight": SectionSpec(
        "main-straight", (("S", 260.0), ("A", 900.0, 8.0), ("S", 280.0), ("A", 500.0, -6.0), ("S", 200.0)),
        width=10.0, focus=0.45, grandstands=True, sea_side=1),
    "rascasse": SectionSpec(
        "rascasse", (("S", 160.0), ("A", 13.0, 165.0), ("S", 35.0), ("A", 28.0, -70.0), ("S", 160.0)),
        width=9.5, focus=0.0, sea_side=-1),
    "uphill": SectionSpec(
        "uphill", (("S", 120.0), ("A", 180.0, 30.0), ("S", 180.0), ("A", 120.0, -25.0), ("S", 160.0)),
        width=9.5, grade=((80.0, 560.0, 0.07),), focus=0.5),
    "pool": SectionSpec(
        "pool", (("S", 180.0), ("A", 22.0, 45.0), ("A", 22.0, -90.0), ("A", 22.0, 45.0), ("S", 180.0)),
        width=9.5, focus=0.0, sea_side=1),
    "tunnel": SectionSpec(
        "tunnel", (("S", 160.0), ("A", 320.0, 50.0), ("S", 200.0)),
        width=10.0, tunnel=(200.0, 460.0), focus=0.31, sea_side=1),  # clip centred on the tunnel entry
    "fairmont": SectionSpec(
        "fairmont", (("S", 160.0), ("A", 9.0, -178.0), ("S", 160.0)),
        width=9.0, focus=0.0),
}
# Sections whose clip centres on the corner apex (focus 0.0 above means "apex of the tightest arc").


@dataclass
class Track:
    spec: SectionSpec
    s: np.ndarray        # [S]
    xyz: np.ndarray      # [S, 3] centreline
    heading: np.ndarray  # [S] yaw (rad) of the tangent
    kappa: np.ndarray    # [S] signed curvature (1/m, + = left)
    slope: np.ndarray    # [S] dz/ds
    v: np.ndarray = field(default_factory=lambda: np.zeros(0))   # [S] speed profile (m/s)
    t: np.ndarray = field(default_factory=lambda: np.zeros(0))   # [S] time at s along the profile

    @property
    def name(self) -> str:
        return self.spec.name

    @property
    def length(self) -> float:
        return float(self.s[-1])

    @property
    def half_width(self) -> float:
        return self.spec.width / 2.0

    def at(self, s) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Centreline point ``[..., 3]``, unit tangent ``[..., 3]`` (with slope) and horizontal left
        normal ``[..., 3]`` at arc length(s) s ``[...]`` (linear interpolation of the samples)."""
        s = np.clip(np.asarray(s, dtype=np.float64), 0.0, self.length)
        p = np.stack([np.interp(s, self.s, self.xyz[:, k]) for k in range(3)], axis=-1)
        h = np.interp(s, self.s, self.heading)
        sl = np.interp(s, self.s, self.slope)
        tan = np.stack([np.cos(h), np.sin(h), sl], axis=-1)
        tan /= np.linalg.norm(tan, axis=-1, keepdims=True)
        left = np.stack([-np.sin(h), np.cos(h), np.zeros_like(h)], axis=-1)
        return p, tan, left

    def curvature(self, s) -> np.ndarray:
        return np.interp(np.asarray(s, dtype=np.float64), self.s, self.kappa)

    def point(self, s, lateral, height=0.0) -> np.ndarray:
        """World point at arc length s, signed lateral offset (m, + left) and height above the road."""
        p, _, left = self.at(s)
        out = p + np.asarray(lateral, dtype=np.float64)[..., None] * left
        out[..., 2] += height
        return out

    # -------------------------------------------------------------------- motion along the profile

    def s_at_time(self, tau) -> np.ndarray:
        """Arc length reached at profile time tau (extrapolated at constant speed past the ends)."""
        tau = np.asarray(tau, dtype=np.float64)
        s = np.interp(tau, self.t, self.s)
        s = np.where(tau < self.t[0], self.s[0] - (self.t[0] - tau) * self.v[0], s)
        return np.where(tau > self.t[-1], self.s[-1] + (tau - self.t[-1]) * self.v[-1], s)

    def speed_at(self, s) -> np.ndarray:
        return np.interp(np.asarray(s, dtype=np.float64), self.s, self.v)

    def time_at(self, s) -> np.ndarray:
        return np.interp(np.asarray(s, dtype=np.float64), self.s, self.t)

    def focus_s(self) -> float:
        """Arc length where clips are centred: the apex of the tightest corner, or a fraction of the
        length on fast sections."""
        if self.spec.focus > 0:
            return self.spec.focus * self.length
        return float(self.s[int(np.argmax(np.abs(self.kappa)))])


def _smooth(x: np.ndarray, sigma_m: float) -> np.ndarray:
    r = int(3 * sigma_m / DS)
    k = np.exp(-0.5 * (np.arange(-r, r + 1) * DS / sigma_m) ** 2)
    k /= k.sum()
    padded = np.concatenate([np.full(r, x[0]), x, np.full(r, x[-1])])
    return np.convolve(padded, k, mode="valid")


def speed_profile(kappa: np.ndarray, v_top: float = V_TOP) -> np.ndarray:
    """Speed ``[S]`` (m/s): lateral grip limit, then forward (traction) and backward (braking)
    passes with v^2 = v0^2 + 2 a ds, then the paper's ~10 % reduction."""
    v = np.minimum(v_top, np.sqrt(A_LAT / np.maximum(np.abs(kappa), 1e-9)))
    for i in range(1, len(v)):
        v[i] = min(v[i], math.sqrt(v[i - 1] ** 2 + 2 * A_ACCEL * DS))
    for i in range(len(v) - 2, -1, -1):
        v[i] = min(v[i], math.sqrt(v[i + 1] ** 2 + 2 * A_BRAKE * DS))
    return v * SPEED_SCALE


def build_track(name: str) -> Track:
    """Integrate a section's curvature program into a Track with its speed profile."""
    spec = SECTIONS[name]
    kap: list[np.ndarray] = []
    for seg in spec.segments:
        if seg[0] == "S":
            kap.append(np.zeros(int(round(seg[1] / DS))))
        else:
            radius, ang = seg[1], math.radians(seg[2])
            length = radius * abs(ang)
            kap.append(np.full(int(round(length / DS)), math.copysign(1.0 / radius, ang)))
    kappa_raw = np.concatenate(kap)
    # smoothing keeps the total turning angle (sum of kappa * ds) of each corner
    kappa = _smooth(kappa_raw, sigma_m=4.0)
    n = len(kappa)
    s = np.arange(n) * DS
    heading = np.concatenate([[0.0], np.cumsum(kappa[:-1] * DS)])
    slope = np.zeros(n)
    for s0, s1, sl in spec.grade:
        slope[(s >= s0) & (s <= s1)] = sl
    slope = _smooth(slope, sigma_m=15.0)
    xyz = np.zeros((n, 3))
    xyz[1:, 0] = np.cumsum(np.cos(heading[:-1]) * DS)
    xyz[1:, 1] = np.cumsum(np.sin(heading[:-1]) * DS)
    xyz[1:, 2] = np.cumsum(slope[:-1] * DS)
    # centre the section near the world origin: Embree works in float32
    centre = 0.5 * (xyz.min(axis=0) + xyz.max(axis=0))
    xyz[:, :2] -= centre[:2]
    v = speed_profile(kappa)
    t = np.concatenate([[0.0], np.cumsum(DS / (0.5 * (v[1:] + v[:-1])))])
    return Track(spec, s, xyz, heading, kappa, slope, v, t)
