"""Static scenery of a section as one triangle soup: road, kerbs, guardrails with adverts,
pavements, buildings / grandstands, street lamps, tunnel, harbour water.

Triangles are stored unshared (``tris [F, 3, 3]``) with per-face material and variant ids and
per-corner texture coordinates ``uv [F, 3, 2]``, so a hit's texture coordinate is the barycentric
mix of its triangle's corners — no seams, no vertex-sharing bookkeeping.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from monaco4d.synth import textures as tx
from monaco4d.synth.track import Track


@dataclass
class StaticScene:
    tris: np.ndarray      # [F, 3, 3] float64 world
    material: np.ndarray  # [F] int16
    variant: np.ndarray   # [F] int32
    uv: np.ndarray        # [F, 3, 2] float64
    lamps: np.ndarray     # [L, 3] light positions (street + tunnel lamps)
    tunnel_lamps: np.ndarray  # [L] bool

    @property
    def normals(self) -> np.ndarray:
        """Unit face normals ``[F, 3]`` (orientation arbitrary; the renderer faces them to the ray)."""
        n = np.cross(self.tris[:, 1] - self.tris[:, 0], self.tris[:, 2] - self.tris[:, 0])
        return n / np.maximum(np.linalg.norm(n, axis=1, keepdims=True), 1e-20)


class _Builder:
    def __init__(self) -> None:
        self.tris: list[np.ndarray] = []
        self.uv: list[np.ndarray] = []
        self.mat: list[np.ndarray] = []
        self.var: list[np.ndarray] = []

    def add(self, tris: np.ndarray, uv: np.ndarray, mat: int, var: int | np.ndarray = 0) -> None:
        tris = np.asarray(tris, dtype=np.float64).reshape(-1, 3, 3)
        self.tris.append(tris)
        self.uv.append(np.asarray(uv, dtype=np.float64).reshape(-1, 3, 2))
        self.mat.append(np.full(len(tris), mat, dtype=np.int16))
        self.var.append(np.broadcast_to(np.asarray(var, dtype=np.int32), (len(tris),)).copy())

    def strip(self, pa: np.ndarray, pb: np.ndarray, uva: np.ndarray, uvb: np.ndarray, mat: int, var=0) -> None:
        """Quads between two polylines ``pa [n, 3]`` and ``pb [n, 3]`` (two triangles per step)."""
        a0, a1, b0, b1 = pa[:-1], pa[1:], pb[:-1], pb[1:]
        ua0, ua1, ub0, ub1 = uva[:-1], uva[1:], uvb[:-1], uvb[1:]
        t1 = np.stack([a0, b0, b1], axis=1)
        t2 = np.stack([a0, b1, a1], axis=1)
        u1 = np.stack([ua0, ub0, ub1], axis=1)
        u2 = np.stack([ua0, ub1, ua1], axis=1)
        self.add(np.concatenate([t1, t2]), np.concatenate([u1, u2]), mat, var)

    def quad(self, p: np.ndarray, uv: np.ndarray, mat: int, var=0) -> None:
        """p ``[4, 3]`` corners in order, uv ``[4, 2]``."""
        self.add(np.stack([p[[0, 1, 2]], p[[0, 2, 3]]]), np.stack([uv[[0, 1, 2]], uv[[0, 2, 3]]]), mat, var)

    def box(self, corners: np.ndarray, mat: int, var=0, top_mat: int | None = None) -> None:
        """An upright box from its 4 ground corners ``[4, 3]`` (counter-clockwise) and a height in
        ``corners[4, 2]`` (row 4 holds (height, 0, 0)). Side faces get (along-facade, height) uv."""
        base, height = corners[:4], corners[4, 0]
        top = base + np.array([0.0, 0.0, height])
        for i in range(4):
            j = (i + 1) % 4
            w = float(np.linalg.norm(base[j] - base[i]))
            u0 = float(i * 37.0)  # offset so neighbouring faces do not repeat the same windows
            p = np.stack([base[i], base[j], top[j], top[i]])
            uv = np.array([[u0, 0.0], [u0 + w, 0.0], [u0 + w, height], [u0, height]])
            self.quad(p, uv, mat, var)
        self.quad(top, top[:, :2], top_mat if top_mat is not None else mat, var)

    def build(self, lamps: np.ndarray, tunnel_lamps: np.ndarray) -> StaticScene:
        return StaticScene(np.concatenate(self.tris), np.concatenate(self.mat), np.concatenate(self.var),
                           np.concatenate(self.uv), lamps, tunnel_lamps)


def _edge(track: Track, s: np.ndarray, lateral: float, height: float = 0.0) -> np.ndarray:
    return track.point(s, np.full(len(s), lateral), height)


def build_scenery(track: Track, seed: int) -> StaticScene:
    """Assemble the static scene of a section. Layout depends on the section and the seed."""
    rng = np.random.default_rng([seed, 90210, len(track.name)])
    b = _Builder()
    hw = track.half_width
    s = np.arange(0.0, track.length + 1e-6, 1.0)
    if s[-1] < track.length:
        s = np.append(s, track.length)
    tun = track.spec.tunnel
    in_tunnel = np.zeros(len(s), dtype=bool) if tun is None else (s >= tun[0]) & (s <= tun[1])

    def uvs(lat: float, sarr=s) -> np.ndarray:
        return np.stack([sarr, np.full(len(sarr), lat)], axis=1)

    # road surface, split in two lanes so long quads stay well conditioned
    for a, c in ((-hw, 0.0), (0.0, hw)):
        b.strip(_edge(track, s, a), _edge(track, s, c), uvs(a), uvs(c), tx.ASPHALT)
    # kerbs on the outside of the white lines where the road bends, run-off elsewhere
    curvy = np.abs(track.curvature(s)) > 1.0 / 400.0
    for side in (-1.0, 1.0):
        lat0, lat1 = side * hw, side * (hw + 0.9)
        mat_seg = np.where(curvy[:-1], tx.KERB, tx.PAVEMENT)
        pa, pb = _edge(track, s, lat0, 0.0), _edge(track, s, lat1, 0.03)
        for mat in (tx.KERB, tx.PAVEMENT):
            sel = np.flatnonzero(mat_seg == mat)
            if len(sel) == 0:
                continue
            tris_a = np.stack([pa[sel], pb[sel], pb[sel + 1]], axis=1)
            tris_b = np.stack([pa[sel], pb[sel + 1], pa[sel + 1]], axis=1)
            ua, ub = uvs(lat0), uvs(lat1)
            b.add(np.concatenate([tris_a, tris_b]),
                  np.concatenate([np.stack([ua[sel], ub[sel], ub[sel + 1]], 1),
                                  np.stack([ua[sel], ub[sel + 1], ua[sel + 1]], 1)]), mat)
        lat_bar = side * (hw + 1.0)
        b.strip(pb, _edge(track, s, lat_bar, 0.03), uvs(lat1), uvs(lat_bar), tx.PAVEMENT)
        # guardrail with advert boards (outside the tunnel), 1 m high
        out = np.flatnonzero(~in_tunnel[:-1])
        if len(out):
            lo, hi = _edge(track, s, lat_bar, 0.0), _edge(track, s, lat_bar, 1.0)
            t1 = np.stack([lo[out], lo[out + 1], hi[out + 1]], 1)
            t2 = np.stack([lo[out], hi[out + 1], hi[out]], 1)
            ul = np.stack([s, np.zeros_like(s)], 1)
            uh = np.stack([s, np.ones_like(s)], 1)
            b.add(np.concatenate([t1, t2]), np.concatenate([np.stack([ul[out], ul[out + 1], uh[out + 1]], 1),
                                                            np.stack([ul[out], uh[out + 1], uh[out]], 1)]),
                  tx.BARRIER, int(side > 0))
        # pavement behind the barrier
        far = 8.0 if track.spec.sea_side == side else 6.0
        b.strip(_edge(track, s, lat_bar, 0.0), _edge(track, s, side * (hw + far), 0.0), uvs(lat_bar),
                uvs(side * (hw + far)), tx.PAVEMENT)

    lamps: list[np.ndarray] = []
    tunnel_lamp: list[bool] = []
    centre2d = track.xyz[::8, :2]  # every 2 m
    # buildings / grandstands on the land side(s)
    for side in (-1.0, 1.0):
        if track.spec.sea_side == side:
            continue
        pos = 0.0
        idx = 0
        while pos < track.length:
            length = float(rng.uniform(12.0, 30.0))
            gap = float(rng.uniform(0.5, 4.0))
            sm = pos + length / 2
            if tun is not None and tun[0] - 10 < sm < tun[1] + 10:
                pos += length + gap
                continue
            stand = track.spec.grandstands and side < 0 and 0.25 * track.length < sm < 0.75 * track.length
            if stand:
                _grandstand(b, track, pos, pos + length, side * (hw + 6.5), side, idx)
            else:
                depth = float(rng.uniform(10.0, 20.0))
                height = float(rng.uniform(8.0, 32.0))
                setback = hw + 6.0 + float(rng.uniform(0.0, 2.0))
                p, tan, left = track.at(np.array([pos, pos + length]))
                z0 = float(min(p[0, 2], p[1, 2])) - 0.5
                q = []
                for k, lat in ((0, setback), (1, setback), (1, setback + depth), (0, setback + depth)):
                    c = p[k] + side * lat * left[k]
                    q.append([c[0], c[1], z0])
                # the block (a straight quad between two cross-sections) must keep clear of every
                # part of the road: in tight bends and between the legs of a hairpin it would reach
                # across the track, so that plot stays open
                quad = np.array(q)[:, :2]
                a, bb = np.meshgrid(np.linspace(0, 1, 7), np.linspace(0, 1, 4))
                a, bb = a.ravel()[:, None], bb.ravel()[:, None]
                foot = (quad[0] * (1 - a) * (1 - bb) + quad[1] * a * (1 - bb) + quad[2] * a * bb
                        + quad[3] * (1 - a) * bb)
                if _min_distance(foot, centre2d) < hw + 5.0:
                    pos += length + gap
                    idx += 1
                    continue
                corners = np.array(q + [[height + 0.5, 0, 0]])
                if side < 0:  # keep counter-clockwise order
                    corners[:4] = corners[[1, 0, 3, 2]]
                b.box(corners, tx.BUILDING, var=int(rng.integers(0, 2**31 - 1)), top_mat=tx.PAVEMENT)
            pos += length + gap
            idx += 1

    # street lamps every 30 m, alternating sides (outside the tunnel)
    for i, sl in enumerate(np.arange(10.0, track.length - 5.0, 30.0)):
        if tun is not None and tun[0] - 5 < sl < tun[1] + 5:
            continue
        side = 1.0 if i % 2 else -1.0
        base = track.point(np.array([sl]), np.array([side * (hw + 1.6)]))[0]
        head = track.point(np.array([sl]), np.array([side * (hw - 1.0)]), 8.0)[0]
        _, tan, left = track.at(np.array([sl]))
        t0, l0 = tan[0] * 0.12, left[0] * 0.12
        pole = np.array([base - t0 - l0, base + t0 - l0, base + t0 + l0, base - t0 + l0])
        if side < 0:
            pole = pole[[1, 0, 3, 2]]
        b.box(np.vstack([pole, [8.2, 0, 0]]), tx.POLE)
        arm_a = np.array([base[0], base[1], base[2] + 8.0])
        b.quad(np.array([arm_a - t0, head - t0 - [0, 0, 0.1], head + t0 - [0, 0, 0.1], arm_a + t0]),
               np.zeros((4, 2)), tx.POLE)
        lamp = head - np.array([0, 0, 0.15])
        b.quad(np.array([lamp - 2.5 * t0 - 2 * l0, lamp + 2.5 * t0 - 2 * l0, lamp + 2.5 * t0 + 2 * l0,
                         lamp - 2.5 * t0 + 2 * l0]), np.zeros((4, 2)), tx.LAMP)
        lamps.append(lamp - np.array([0, 0, 0.05]))
        tunnel_lamp.append(False)

    if tun is not None:
        st = s[(s >= tun[0]) & (s <= tun[1])]
        wall = hw + 1.5
        for side in (-1.0, 1.0):
            b.strip(_edge(track, st, side * wall, 0.0), _edge(track, st, side * wall, 6.5),
                    np.stack([st, np.zeros_like(st)], 1), np.stack([st, np.full_like(st, 6.5)], 1), tx.TUNNEL_WALL)
            b.strip(_edge(track, st, side * (hw + 1.0), 0.0), _edge(track, st, side * wall, 0.0),
                    uvs(side * (hw + 1.0), st), uvs(side * wall, st), tx.PAVEMENT)
        b.strip(_edge(track, st, -wall, 6.5), _edge(track, st, wall, 6.5), uvs(-wall, st), uvs(wall, st),
                tx.TUNNEL_ROOF)
        # portal faces above the entrances, so the tunnel reads as a hole in a hillside
        for sp in (tun[0], tun[1]):
            p0 = track.point(np.array([sp, sp, sp, sp]), np.array([-40.0, 40.0, 40.0, -40.0]),
                             np.array([6.5, 6.5, 25.0, 25.0]))
            b.quad(p0, p0[:, [0, 2]], tx.BUILDING, var=77)
            for lat0, lat1 in ((-40.0, -wall), (wall, 40.0)):
                p1 = track.point(np.array([sp, sp, sp, sp]), np.array([lat0, lat1, lat1, lat0]),
                                 np.array([0.0, 0.0, 6.5, 6.5]))
                b.quad(p1, p1[:, [0, 2]], tx.BUILDING, var=77)
        for sl in np.arange(tun[0] + 4.0, tun[1], 8.0):
            c = track.point(np.array([sl]), np.array([0.0]), 6.45)[0]
            _, tan, left = track.at(np.array([sl]))
            t0, l0 = tan[0] * 0.8, left[0] * 0.25
            b.quad(np.array([c - t0 - l0, c + t0 - l0, c + t0 + l0, c - t0 + l0]), np.zeros((4, 2)), tx.LAMP)
            lamps.append(c - np.array([0, 0, 0.1]))
            tunnel_lamp.append(True)

    # harbour water far below / around everything (the horizon on the sea side)
    zmin = float(track.xyz[:, 2].min()) - 1.5
    e = 1500.0
    b.quad(np.array([[-e, -e, zmin], [e, -e, zmin], [e, e, zmin], [-e, e, zmin]]),
           np.array([[-e, -e], [e, -e], [e, e], [-e, e]]), tx.WATER)
    return b.build(np.array(lamps).reshape(-1, 3), np.array(tunnel_lamp, dtype=bool))


def _grandstand(b: _Builder, track: Track, s0: float, s1: float, lat0: float, side: float, var: int) -> None:
    """Stepped stand: 10 rows of 0.8 m treads rising 0.5 m each, facing the track."""
    s = np.linspace(s0, s1, max(2, int((s1 - s0) / 2.0) + 1))
    for r in range(10):
        la, lb = lat0 + side * 0.8 * r, lat0 + side * 0.8 * (r + 1)
        z = 0.5 * (r + 1)
        riser_lo = _edge(track, s, la, z - 0.5)
        riser_hi = _edge(track, s, la, z)
        uv_lo = np.stack([s, np.full_like(s, z - 0.5)], 1)
        uv_hi = np.stack([s, np.full_like(s, z)], 1)
        b.strip(riser_lo, riser_hi, uv_lo, uv_hi, tx.GRANDSTAND, var)
        b.strip(riser_hi, _edge(track, s, lb, z), uv_hi, uv_hi + [0.0, 0.25], tx.GRANDSTAND, var)
    # back wall
    lb = lat0 + side * 8.0
    b.strip(_edge(track, s, lb, 0.0), _edge(track, s, lb, 8.0), np.stack([s, np.zeros_like(s)], 1),
            np.stack([s, np.full_like(s, 8.0)], 1), tx.BUILDING, var)


def _min_distance(points: np.ndarray, polyline: np.ndarray) -> float:
    """Smallest distance between points ``[N, 2]`` and the samples of a polyline ``[M, 2]``."""
    d = points[:, None, :] - polyline[None, :, :]
    return float(np.sqrt(np.min(np.einsum("nmk,nmk->nm", d, d))))
