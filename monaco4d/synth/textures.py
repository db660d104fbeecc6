"""Procedural textures: albedo as a pure function of surface coordinates.

Every texture is evaluated from coordinates attached to the surface (track arc length, facade
coordinates, car-body or wheel-local positions), never from image coordinates, so the same surface
point has the same colour in every view and frame. That is what makes the photometric check of the
ground truth meaningful and what gives trackers something to latch onto.

All functions are vectorised: inputs ``[N]`` / ``[N, 2]`` / ``[N, 3]``, outputs linear RGB ``[N, 3]``.
"""

from __future__ import annotations

import numpy as np

# Material ids (per face). Static scenery first, car parts from 20.
ASPHALT, KERB, BARRIER, BUILDING, GRANDSTAND, PAVEMENT, WATER, TUNNEL_WALL, TUNNEL_ROOF, LAMP, POLE = range(11)
CAR_PAINT, CAR_CARBON, CAR_TYRE, CAR_RIM, CAR_HELMET, CAR_WING = range(20, 26)

#: material -> (specular strength, shininess, environment reflectance)
GLOSS = {
    ASPHALT: (0.04, 8.0, 0.02), KERB: (0.08, 16.0, 0.03), BARRIER: (0.15, 32.0, 0.04),
    BUILDING: (0.05, 16.0, 0.03), GRANDSTAND: (0.03, 8.0, 0.0), PAVEMENT: (0.03, 8.0, 0.01),
    WATER: (0.6, 200.0, 0.35), TUNNEL_WALL: (0.1, 24.0, 0.02), TUNNEL_ROOF: (0.02, 8.0, 0.0),
    LAMP: (0.0, 1.0, 0.0), POLE: (0.3, 32.0, 0.05),
    CAR_PAINT: (0.9, 120.0, 0.18), CAR_CARBON: (0.5, 60.0, 0.08), CAR_TYRE: (0.03, 6.0, 0.0),
    CAR_RIM: (0.8, 80.0, 0.25), CAR_HELMET: (0.9, 150.0, 0.15), CAR_WING: (0.6, 80.0, 0.1),
}
EMISSIVE = {LAMP}


def hash_u32(*ints: np.ndarray) -> np.ndarray:
    """Deterministic integer hash of integer lattice coordinates -> uint32 (wrap-around arithmetic)."""
    h = np.full(np.shape(ints[0]), 0x9E3779B9, dtype=np.uint32)
    with np.errstate(over="ignore"):
        for k in ints:
            h ^= np.asarray(k).astype(np.int64).astype(np.uint32) + np.uint32(0x7F4A7C15) + (h << 6) + (h >> 2)
            h *= np.uint32(0x85EBCA6B)
            h ^= h >> 13
            h *= np.uint32(0xC2B2AE35)
            h ^= h >> 16
    return h


def hash01(*ints: np.ndarray) -> np.ndarray:
    """Hash -> float64 in [0, 1)."""
    return hash_u32(*ints).astype(np.float64) / 4294967296.0


def value_noise(x: np.ndarray, y: np.ndarray, seed: int = 0) -> np.ndarray:
    """Smooth 2D value noise in [0, 1] on a unit lattice. x, y ``[N]``."""
    xi, yi = np.floor(x), np.floor(y)
    fx, fy = x - xi, y - yi
    fx, fy = fx * fx * (3 - 2 * fx), fy * fy * (3 - 2 * fy)
    s = np.full(xi.shape, seed)
    a = hash01(xi, yi, s)
    b = hash01(xi + 1, yi, s)
    c = hash01(xi, yi + 1, s)
    d = hash01(xi + 1, yi + 1, s)
    return (a * (1 - fx) + b * fx) * (1 - fy) + (c * (1 - fx) + d * fx) * fy


def fbm(x: np.ndarray, y: np.ndarray, octaves: int = 3, seed: int = 0) -> np.ndarray:
    out = np.zeros_like(x, dtype=np.float64)
    amp, total = 1.0, 0.0
    for o in range(octaves):
        out += amp * value_noise(x * 2**o, y * 2**o, seed + 17 * o)
        total += amp
        amp *= 0.5
    return out / total


def _mix(a: np.ndarray, b: np.ndarray, t: np.ndarray) -> np.ndarray:
    return a * (1 - t[:, None]) + b * t[:, None]


def _rgb(c, n: int) -> np.ndarray:
    return np.broadcast_to(np.asarray(c, dtype=np.float64), (n, 3)).copy()


# ------------------------------------------------------------------------------- static scenery


def asphalt(uv: np.ndarray, half_width: float, seed: int) -> np.ndarray:
    """uv ``[N, 2]`` = (arc length s, signed lateral offset) in metres."""
    s, lat = uv[:, 0], uv[:, 1]
    g = 0.055 + 0.05 * fbm(s * 1.3, lat * 1.3, 2, seed) + 0.03 * value_noise(s * 9.0, lat * 9.0, seed + 5)
    col = np.stack([g, g, g * 1.05], axis=1)
    # racing-line rubber: a darker band near the middle
    col *= (1.0 - 0.35 * np.exp(-((lat - 0.3) ** 2) / 2.0))[:, None]
    # painted white edge lines and a dashed centre line, plus grid slots every 16 m
    edge = np.abs(np.abs(lat) - (half_width - 0.35)) < 0.12
    centre = (np.abs(lat) < 0.08) & (np.mod(s, 12.0) < 6.0)
    slot = (np.abs(np.mod(s, 16.0) - 1.0) < 0.1) & (np.abs(lat) > 1.0) & (np.abs(lat) < 3.5)
    paint = edge | centre | slot
    col[paint] = 0.75
    # tar patches (dark blotches) and sealed cracks: trackable features at several scales
    patch = value_noise(s * 0.25 + 11.0, lat * 0.25, seed + 9) > 0.7
    col[patch & ~paint] *= 0.6
    return col


def kerb(uv: np.ndarray) -> np.ndarray:
    stripe = np.mod(np.floor(uv[:, 0] / 1.5), 2) == 0
    col = _rgb((0.70, 0.04, 0.03), len(uv))
    col[stripe] = (0.80, 0.80, 0.78)
    return col


_ADVERT_COLOURS = np.array([
    [0.75, 0.02, 0.02], [0.02, 0.10, 0.45], [0.85, 0.65, 0.02], [0.02, 0.35, 0.08],
    [0.80, 0.80, 0.80], [0.05, 0.05, 0.05], [0.60, 0.15, 0.50], [0.90, 0.35, 0.02],
])


def barrier(uv: np.ndarray, variant: np.ndarray) -> np.ndarray:
    """Advert boards on the guardrails: uv = (s, height). 8 m panels with letter-like blocks."""
    s, z = uv[:, 0], uv[:, 1]
    panel = np.floor(s / 8.0)
    h = hash_u32(panel, variant)
    bg = _ADVERT_COLOURS[h % 8]
    fg = _ADVERT_COLOURS[(h // 8 + 3) % 8]
    # "letters": a 1.0 x 0.5 m cell grid, each cell lit by a hash -> blocky text the trackers can use
    cx, cz = np.floor(s / 0.45), np.floor(z / 0.22)
    lit = (hash01(cx, cz, panel) > 0.45) & (z > 0.2) & (z < 0.85) & (np.mod(s, 8.0) > 0.8) & (np.mod(s, 8.0) < 7.2)
    col = np.where(lit[:, None], fg, bg)
    # a steel rail at the top
    col[z > 0.9] = (0.45, 0.46, 0.48)
    return col


def building(uv: np.ndarray, variant: np.ndarray) -> np.ndarray:
    """Facades: uv = (horizontal along the facade, height); window grid and floor bands."""
    u, z = uv[:, 0], uv[:, 1]
    base = np.stack([0.45 + 0.35 * hash01(variant, 1), 0.38 + 0.3 * hash01(variant, 2),
                     0.30 + 0.25 * hash01(variant, 3)], axis=1)
    base *= (0.85 + 0.3 * value_noise(u * 0.7, z * 0.7, 3))[:, None]
    wu, wz = np.mod(u, 3.2), np.mod(z, 3.3)
    window = (wu > 0.7) & (wu < 2.5) & (wz > 0.9) & (wz < 2.6) & (z > 3.0)
    lit = hash01(np.floor(u / 3.2), np.floor(z / 3.3), variant) > 0.8
    win = np.where(lit[:, None], np.array([0.55, 0.5, 0.35]), np.array([0.06, 0.08, 0.11]))
    col = np.where(window[:, None], win, base)
    # shop fronts on the ground floor: awnings in a per-building colour
    shop = z < 3.0
    aw = (z > 2.3) & shop
    col[aw] = _ADVERT_COLOURS[hash_u32(variant[aw], 7) % 8] * 0.9
    return col


def grandstand(uv: np.ndarray, variant: np.ndarray) -> np.ndarray:
    """Stepped stands: coloured seat rows with random 'spectators'."""
    u, z = uv[:, 0], uv[:, 1]
    rows = np.floor(z / 0.5)
    col = _rgb((0.1, 0.2, 0.55), len(u))
    col[np.mod(rows, 2) == 0] = (0.7, 0.7, 0.72)
    person = hash01(np.floor(u / 0.5), rows, variant) > 0.55
    tint = _ADVERT_COLOURS[hash_u32(np.floor(u / 0.5), rows, 3) % 8]
    return np.where(person[:, None], tint, col)


def pavement(uv: np.ndarray) -> np.ndarray:
    u, v = uv[:, 0], uv[:, 1]
    tile = hash01(np.floor(u / 0.6), np.floor(v / 0.6))
    g = 0.32 + 0.12 * tile
    grout = (np.mod(u, 0.6) < 0.03) | (np.mod(v, 0.6) < 0.03)
    g = np.where(grout, 0.18, g)
    return np.stack([g, g * 0.97, g * 0.92], axis=1)


def water(uv: np.ndarray) -> np.ndarray:
    n = value_noise(uv[:, 0] * 0.3, uv[:, 1] * 0.3, 4)
    return np.stack([0.01 + 0.01 * n, 0.05 + 0.03 * n, 0.10 + 0.05 * n], axis=1)


def tunnel_wall(uv: np.ndarray) -> np.ndarray:
    u, z = uv[:, 0], uv[:, 1]
    tile = (np.mod(u, 1.0) < 0.03) | (np.mod(z, 0.5) < 0.03)
    stripe = (z > 1.0) & (z < 1.3)
    col = _rgb((0.55, 0.55, 0.52), len(u))
    col[stripe] = (0.7, 0.35, 0.05)
    col[tile] = 0.25
    return col


# ------------------------------------------------------------------------------- cars


def _seven_segment(x: np.ndarray, y: np.ndarray, digit: np.ndarray) -> np.ndarray:
    """Inside-test for a 7-segment digit in a unit cell (x right in [0,1], y up in [0,2])."""
    segs = np.array([  # a b c d e f g
        [1, 1, 1, 1, 1, 1, 0], [0, 1, 1, 0, 0, 0, 0], [1, 1, 0, 1, 1, 0, 1], [1, 1, 1, 1, 0, 0, 1],
        [0, 1, 1, 0, 0, 1, 1], [1, 0, 1, 1, 0, 1, 1], [1, 0, 1, 1, 1, 1, 1], [1, 1, 1, 0, 0, 0, 0],
        [1, 1, 1, 1, 1, 1, 1], [1, 1, 1, 1, 0, 1, 1]], dtype=bool)[digit]
    t = 0.22
    hor = (x > t) & (x < 1 - t)
    on = np.zeros_like(x, dtype=bool)
    on |= segs[:, 0] & hor & (y > 2 - t) & (y < 2)          # a: top
    on |= segs[:, 1] & (x > 1 - t) & (x < 1) & (y > 1) & (y < 2)   # b: upper right
    on |= segs[:, 2] & (x > 1 - t) & (x < 1) & (y > 0) & (y < 1)   # c: lower right
    on |= segs[:, 3] & hor & (y > 0) & (y < t)              # d: bottom
    on |= segs[:, 4] & (x > 0) & (x < t) & (y > 0) & (y < 1)       # e: lower left
    on |= segs[:, 5] & (x > 0) & (x < t) & (y > 1) & (y < 2)       # f: upper left
    on |= segs[:, 6] & hor & (np.abs(y - 1) < t / 2)        # g: middle
    return on


def livery(local: np.ndarray, material: np.ndarray, colours: np.ndarray, number: np.ndarray) -> np.ndarray:
    """Car albedo. local ``[N, 3]`` body-frame points (x forward, y left, z up); material ``[N]``;
    colours ``[N, 3, 3]`` (primary, accent, number colour per hit's car); number ``[N]`` 0..99."""
    x, y, z = local[:, 0], local[:, 1], local[:, 2]
    n = len(x)
    col = colours[:, 0].copy()
    # accent stripe along the body and a darker lower half of the sidepods
    stripe = np.abs(z - 0.5 + 0.06 * x) < 0.06
    col[stripe] = colours[stripe, 1]
    # race number on both sides of the engine cover and on the nose
    side = (x > -1.7) & (x < -0.7) & (z > 0.45) & (z < 0.95)
    tens, ones = number // 10, number % 10
    dx = (-(x + 0.7)) / 0.45 * np.sign(y + 1e-9)  # read front-to-back on the left, mirrored on the right
    cell = np.floor(dx)
    inside = side & (((cell == 0) & _seven_segment(dx - 0, (z - 0.5) / 0.2, tens))
                     | ((cell == 1) & _seven_segment(dx - 1, (z - 0.5) / 0.2, ones)))
    nose = (x > 2.0) & (x < 2.6) & (z > 0.3)
    nd = (x - 2.0) / 0.3
    ncell = np.floor(nd)
    yy = (y + 0.2) / 0.2
    inside |= nose & (((ncell == 0) & _seven_segment(nd, yy, tens)) | ((ncell == 1) & _seven_segment(nd - 1, yy, ones)))
    col[inside] = colours[inside, 2]
    out = col
    carbon = np.isin(material, (CAR_CARBON, CAR_WING))
    weave = np.mod(np.floor(x * 12) + np.floor(y * 12) + np.floor(z * 12), 2) == 0
    out[carbon] = np.where(weave[carbon, None], 0.035, 0.02)
    wing = material == CAR_WING
    # sponsor blocks on the wings: accent colour panels
    wblock = wing & (hash01(np.floor(y * 3), np.floor(x * 4), 5) > 0.5)
    out[wblock] = colours[wblock, 1]
    helmet = material == CAR_HELMET
    out[helmet] = np.where((z[helmet] > 0.86)[:, None], colours[helmet, 1], np.array([0.9, 0.85, 0.1]))
    return out if n else np.zeros((0, 3))


def wheel(local: np.ndarray, material: np.ndarray) -> np.ndarray:
    """Tyres and rims in wheel-local coordinates (axle along y): sidewall markings and spokes make
    the spin visible."""
    x, z = local[:, 0], local[:, 2]
    r = np.hypot(x, z)
    ang = np.arctan2(z, x)
    col = _rgb((0.025, 0.025, 0.027), len(x))
    letters = (r > 0.27) & (r < 0.31) & (np.mod(ang * 6 / np.pi, 1.0) < 0.35)
    col[letters] = (0.85, 0.8, 0.1)  # compound band: yellow markings
    rim = material == CAR_RIM
    spoke = np.mod(ang * 5 / np.pi + 0.25, 1.0) < 0.5
    col[rim] = np.where(spoke[rim, None], 0.6, 0.12)
    return col
