"""Ray casting with Embree (embreex, the backend of trimesh's ``ray_pyembree``): primary rays for
colour and ground truth, shadow rays towards the sun and the strongest lamp.

The static scenery is one Embree scene built once per process; the cars are a second, small
scene rebuilt for each instant from their posed vertices. A ray's hit is the nearer of the two.
Vertices and ray origins are shifted by a scene origin before the float32 conversion Embree
needs, so precision does not depend on where the section lies.

Ground truth is sampled once per pixel at the pixel centre (u + 0.5, v + 0.5); colour may be
supersampled on an ss x ss grid and averaged in linear radiance before tone mapping.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import trimesh

from monaco4d.cameras import unproject_points
from monaco4d.schema import MASK_SKY
from monaco4d.synth import lighting
from monaco4d.synth import textures as tx
from monaco4d.synth.world import World

MISS, STATIC, DYNAMIC = 0, 1, 2
_GLOSS_TABLE = np.array([tx.GLOSS.get(m, (0.05, 8.0, 0.0)) for m in range(32)])  # [material, 3]


def _require_embree() -> None:
    if not trimesh.ray.has_embree:  # the pure-Python fallback would be ~100x slower
        from monaco4d.errors import Monaco4DError

        raise Monaco4DError("embreex is not installed: `pip install embreex` (the synthetic generator needs Embree)")


class EmbreeMesh:
    """One triangle set in an Embree scene. vertices ``[V, 3]`` float64 world, faces ``[F, 3]``."""

    def __init__(self, vertices: np.ndarray, faces: np.ndarray, origin: np.ndarray):
        from embreex import rtcore_scene
        from embreex.mesh_construction import TriangleMesh

        self.origin = origin
        self.scene = rtcore_scene.EmbreeScene()
        self.empty = len(faces) == 0
        if not self.empty:
            TriangleMesh(scene=self.scene, vertices=(vertices - origin).astype(np.float32),
                         indices=np.ascontiguousarray(faces, dtype=np.int32))

    def intersect(self, origins: np.ndarray, dirs: np.ndarray) -> dict:
        """First hits: ``tfar [N]`` (in units of |dir|; +inf on miss), ``prim [N]`` (-1 on miss), ``u, v [N]``."""
        n = len(origins)
        if self.empty or n == 0:
            return {"tfar": np.full(n, np.inf), "prim": np.full(n, -1, np.int64), "u": np.zeros(n), "v": np.zeros(n)}
        r = self.scene.run((origins - self.origin).astype(np.float32), dirs.astype(np.float32), output=1)
        prim = r["primID"].astype(np.int64)
        tfar = np.where(prim >= 0, r["tfar"].astype(np.float64), np.inf)
        return {"tfar": tfar, "prim": prim, "u": r["u"].astype(np.float64), "v": r["v"].astype(np.float64)}

    def occluded(self, origins: np.ndarray, dirs: np.ndarray, tmax: np.ndarray | None = None) -> np.ndarray:
        n = len(origins)
        if self.empty or n == 0:
            return np.zeros(n, dtype=bool)
        d = None if tmax is None else np.minimum(tmax, 1e30).astype(np.float32)
        r = self.scene.run((origins - self.origin).astype(np.float32), dirs.astype(np.float32), dists=d,
                           query="OCCLUDED")
        return np.asarray(r) >= 0


@dataclass
class Instant:
    """The cars at one time: posed vertices now and at the next output frame, and their scene."""

    verts: np.ndarray        # [Vd, 3] world at t
    verts_next: np.ndarray | None  # [Vd, 3] world at t_next (None for no flow)
    scene: EmbreeMesh
    spheres: np.ndarray      # [C, 4] bounding sphere (centre, radius) of each car at t


@dataclass
class Hits:
    """Per-ray first hit. dist ``[N]`` (ray parameter, +inf on miss), kind ``[N]`` (MISS/STATIC/
    DYNAMIC), prim ``[N]`` face index within its scene, bary ``[N, 3]`` barycentric weights."""

    dist: np.ndarray
    kind: np.ndarray
    prim: np.ndarray
    bary: np.ndarray


class Renderer:
    """Renders views of a World. Holds the per-process Embree scenes."""

    def __init__(self, world: World):
        _require_embree()
        self.world = world
        sc = world.scenery
        self.origin = np.round(sc.tris.reshape(-1, 3).mean(axis=0))
        verts = sc.tris.reshape(-1, 3)
        faces = np.arange(len(verts)).reshape(-1, 3)
        self.static = EmbreeMesh(verts, faces, self.origin)
        self.static_normals = sc.normals
        self.dyn_faces = world.dynamic_faces()
        self.rays_cast = 0
        self._instants: dict[tuple[float, float | None], Instant] = {}
        self.il = world.illumination
        self.sun_dir = lighting.sun_direction(self.il)
        # lamp powers: street lamps follow the illumination, tunnel lamps are always on
        self.lamp_power = np.where(sc.tunnel_lamps, self.il.tunnel_lamps * 5.0, self.il.lamps * 60.0)

    # -------------------------------------------------------------------- geometry

    def instant(self, t: float, t_next: float | None) -> Instant:
        """The cars posed at t (and t_next for flow); cached, since every camera of this process
        renders the same instants."""
        key = (t, t_next)
        if key not in self._instants:
            an = self.world.animator
            v = an.world_vertices(t)
            vn = an.world_vertices(t_next) if t_next is not None else None
            nv = len(self.world.car_mesh.verts)
            spheres = []
            for i in range(len(self.world.cars)):
                cv = v[i * nv:(i + 1) * nv]
                c = 0.5 * (cv.min(axis=0) + cv.max(axis=0))
                spheres.append([*c, float(np.linalg.norm(cv - c, axis=1).max()) + 0.05])
            self._instants[key] = Instant(v, vn, EmbreeMesh(v, self.dyn_faces, self.origin),
                                          np.array(spheres).reshape(-1, 4))
        return self._instants[key]

    def trace(self, inst: Instant, origins: np.ndarray, dirs: np.ndarray) -> Hits:
        """Nearest hit of rays ``[N, 3]`` against scenery and cars."""
        self.rays_cast += 2 * len(origins)
        a = self.static.intersect(origins, dirs)
        # only rays that pass through a car's bounding sphere are cast against the cars
        near = np.flatnonzero(_through_spheres(origins, dirs, inst.spheres))
        b = {"tfar": np.full(len(origins), np.inf), "prim": np.full(len(origins), -1, np.int64),
             "u": np.zeros(len(origins)), "v": np.zeros(len(origins))}
        if len(near):
            sub = inst.scene.intersect(origins[near], dirs[near])
            for k in b:
                b[k][near] = sub[k]
        use_b = b["tfar"] < a["tfar"]
        dist = np.where(use_b, b["tfar"], a["tfar"])
        kind = np.where(np.isfinite(dist), np.where(use_b, DYNAMIC, STATIC), MISS)
        prim = np.where(use_b, b["prim"], a["prim"])
        u = np.where(use_b, b["u"], a["u"])
        v = np.where(use_b, b["v"], a["v"])
        return Hits(dist, kind, prim, np.stack([1.0 - u - v, u, v], axis=1))

    def occluded(self, inst: Instant, origins: np.ndarray, dirs: np.ndarray, tmax: np.ndarray | None = None):
        self.rays_cast += 2 * len(origins)
        occ = self.static.occluded(origins, dirs, tmax)
        near = np.flatnonzero(~occ & _through_spheres(origins, dirs, inst.spheres))
        if len(near):
            occ[near] = inst.scene.occluded(origins[near], dirs[near], None if tmax is None else tmax[near])
        return occ

    def surface(self, inst: Instant, hits: Hits, origins: np.ndarray, dirs: np.ndarray) -> dict:
        """Per-hit surface attributes for rays with hits. Returns arrays over all rays ``[N, ...]``:
        point, normal (unit, facing the ray origin), mask id, flow (world displacement to t_next)."""
        n = len(dirs)
        point = origins + dirs * np.where(np.isfinite(hits.dist), hits.dist, 0.0)[:, None]
        normal = np.zeros((n, 3))
        flow = np.full((n, 3), np.nan)
        mask = np.full(n, MASK_SKY, dtype=np.uint16)
        st = np.flatnonzero(hits.kind == STATIC)
        dy = np.flatnonzero(hits.kind == DYNAMIC)
        normal[st] = self.static_normals[hits.prim[st]]
        flow[st] = 0.0
        mask[st] = 0
        if len(dy):
            f = self.dyn_faces[hits.prim[dy]]
            tri = inst.verts[f]                                   # [n, 3, 3]
            nrm = np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0])
            normal[dy] = nrm / np.maximum(np.sqrt(_dot(nrm, nrm))[:, None], 1e-20)
            if inst.verts_next is not None:
                flow[dy] = np.einsum("nkc,nk->nc", inst.verts_next[f] - tri, hits.bary[dy])
            car = hits.prim[dy] // self.world.faces_per_car
            mask[dy] = np.array([c.instance_id for c in self.world.cars], dtype=np.uint16)[car]
        hit = hits.kind != MISS
        flip = _dot(normal, dirs) > 0
        normal[flip & hit] *= -1.0
        return {"point": point, "normal": normal, "flow": flow, "mask": mask}

    # -------------------------------------------------------------------- shading

    def _static_texture(self, mat: int, uv: np.ndarray, var: np.ndarray) -> np.ndarray:
        w = self.world
        if mat == tx.ASPHALT:
            return tx.asphalt(uv, w.track.half_width, w.seed)
        if mat == tx.KERB:
            return tx.kerb(uv)
        if mat == tx.BARRIER:
            return tx.barrier(uv, var.astype(np.int64) + (w.seed * 7919) % 2**31)
        if mat == tx.BUILDING:
            return tx.building(uv, var)
        if mat == tx.GRANDSTAND:
            return tx.grandstand(uv, var.astype(np.int64) + w.seed)
        if mat == tx.PAVEMENT:
            return tx.pavement(uv)
        if mat == tx.WATER:
            return tx.water(uv)
        if mat in (tx.TUNNEL_WALL, tx.TUNNEL_ROOF):
            return tx.tunnel_wall(uv) * (0.4 if mat == tx.TUNNEL_ROOF else 1.0)
        if mat == tx.POLE:
            return np.full((len(uv), 3), 0.3)
        return np.ones((len(uv), 3))  # lamps (emissive; albedo unused)

    def albedo(self, inst: Instant, hits: Hits, sel: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Albedo ``[n, 3]`` and material ids ``[n]`` of hits ``sel``."""
        sc, w = self.world.scenery, self.world
        out = np.zeros((len(sel), 3))
        mats = np.zeros(len(sel), dtype=np.int16)
        kind = hits.kind[sel]
        st = np.flatnonzero(kind == STATIC)
        if len(st):
            prim = hits.prim[sel[st]]
            m = sc.material[prim]
            mats[st] = m
            uv = np.einsum("nkc,nk->nc", sc.uv[prim], hits.bary[sel[st]])
            var = sc.variant[prim]
            col = np.zeros((len(st), 3))
            # one contiguous slice per material instead of a boolean mask per material
            order = np.argsort(m, kind="stable")
            ms = m[order]
            cuts = np.flatnonzero(np.diff(ms)) + 1
            for lo, hi in zip(np.r_[0, cuts], np.r_[cuts, len(ms)], strict=True):
                k = order[lo:hi]
                col[k] = self._static_texture(int(ms[lo]), uv[k], var[k])
            out[st] = col
        dy = np.flatnonzero(kind == DYNAMIC)
        if len(dy):
            cm = w.car_mesh
            prim = hits.prim[sel[dy]]
            local_face = prim % w.faces_per_car
            car = prim // w.faces_per_car
            f = cm.faces[local_face]
            tex = np.einsum("nkc,nk->nc", cm.tex[f], hits.bary[sel[dy]])
            m = cm.face_material[local_face]
            mats[dy] = m
            part = cm.vert_part[f[:, 0]]
            colours = np.stack([c.colours for c in w.cars])[car]
            numbers = np.array([c.number for c in w.cars])[car]
            col = tx.livery(tex, m, colours, numbers)
            wheel = part >= 2
            if np.any(wheel):
                col[wheel] = tx.wheel(tex[wheel], m[wheel])
            out[dy] = col
        return out, mats

    def radiance(self, inst: Instant, hits: Hits, origins: np.ndarray, dirs: np.ndarray,
                 surf: dict) -> np.ndarray:
        """Linear radiance ``[N, 3]`` of rays with their hits and surface attributes."""
        il = self.il
        n = len(dirs)
        unit = dirs / np.sqrt(_dot(dirs, dirs))[:, None]
        rad = np.zeros((n, 3))
        miss = hits.kind == MISS
        rad[miss] = lighting.sky(il, unit[miss])
        sel = np.flatnonzero(~miss)
        if len(sel) == 0:
            return rad
        alb, mats = self.albedo(inst, hits, sel)
        P, N = surf["point"][sel], surf["normal"][sel]
        eps = 1e-3 + 1e-4 * hits.dist[sel]
        Po = P + N * eps[:, None]
        sun_vis = np.zeros(len(sel))
        if self.sun_dir[2] > 0 and max(il.sun) > 0:
            lit = N @ self.sun_dir > 0
            idx = np.flatnonzero(lit)
            occ = self.occluded(inst, Po[idx], np.broadcast_to(self.sun_dir, (len(idx), 3)))
            sun_vis[idx] = (~occ).astype(np.float64)
        lamp_light = np.zeros((len(sel), 3))
        if len(self.world.scenery.lamps) and np.any(self.lamp_power > 0):
            lamps = self.world.scenery.lamps
            near = np.linalg.norm(lamps - origins[sel[0]], axis=1) < 90.0
            if np.any(near):
                irr, best, _ = lighting.lamp_irradiance(P, N, lamps[near], self.lamp_power[near])
                has = best >= 0
                idx = np.flatnonzero(has)
                to = lamps[near][best[idx]] - Po[idx]
                dist = np.sqrt(_dot(to, to))
                occ = self.occluded(inst, Po[idx], to / dist[:, None], dist - 0.3)
                irr[idx[occ]] *= 0.15  # the strongest lamp is blocked; the others still contribute
                lamp_light = irr[:, None] * np.array([1.0, 0.85, 0.6])
        gloss = _GLOSS_TABLE[mats]
        wet = np.where(np.isin(mats, (tx.ASPHALT, tx.KERB, tx.PAVEMENT)), il.wet, 0.0)
        col = lighting.shade(il, alb, N, -unit[sel], gloss, sun_vis, lamp_light, wet)
        emissive = mats == tx.LAMP
        col[emissive] = np.array([6.0, 5.4, 4.2]) * (1.0 if (il.lamps > 0 or self.il.tunnel_lamps > 0) else 0.2)
        rad[sel] = col
        rad = lighting.apply_fog(il, rad, np.where(miss, np.inf, hits.dist * np.sqrt(_dot(dirs, dirs))))
        return rad

    # -------------------------------------------------------------------- views

    def render_view(self, inst: Instant, K: np.ndarray, w2c: np.ndarray, width: int, height: int,
                    ss: int = 1, streak_seed: int | None = None) -> dict:
        """Render one view. Returns ``rgb uint8 [H, W, 3]``, ``depth float32 [H, W]``,
        ``normal float32 [H, W, 3]``, ``mask uint16 [H, W]``, ``flow3d float32 [H, W, 3]`` (NaN on sky;
        all NaN when the instant has no next pose)."""
        assert K.shape == (3, 3) and w2c.shape == (4, 4)
        o, d = pixel_rays(K, w2c, centre_grid(width, height))
        hits = self.trace(inst, o, d)
        surf = self.surface(inst, hits, o, d)
        if ss <= 1:
            rad = self.radiance(inst, hits, o, d, surf)
        else:
            offs = (np.arange(ss) + 0.5) / ss
            acc = np.zeros((width * height, 3))
            base = centre_grid(width, height) - 0.5
            for oy in offs:
                for ox in offs:
                    o2, d2 = pixel_rays(K, w2c, base + np.array([ox, oy]))
                    h2 = self.trace(inst, o2, d2)
                    s2 = self.surface(inst, h2, o2, d2)
                    acc += self.radiance(inst, h2, o2, d2, s2)
            rad = acc / (ss * ss)
        rgb = lighting.tone_map(rad.reshape(height, width, 3), self.il.exposure)
        if self.il.streaks > 0 and streak_seed is not None:
            rgb = lighting.rain_streaks(rgb, self.il.streaks, np.random.default_rng(streak_seed))
        depth = hits.dist.reshape(height, width).astype(np.float32)  # rays have unit camera z -> z-depth
        normal = surf["normal"].reshape(height, width, 3).astype(np.float32)
        return {"rgb": rgb, "depth": depth, "normal": normal, "mask": surf["mask"].reshape(height, width),
                "flow3d": surf["flow"].reshape(height, width, 3).astype(np.float32)}


def centre_grid(width: int, height: int) -> np.ndarray:
    """Pixel-centre coordinates ``[H * W, 2]`` in row-major order."""
    u, v = np.meshgrid(np.arange(width) + 0.5, np.arange(height) + 0.5)
    return np.stack([u.ravel(), v.ravel()], axis=1)


def pixel_rays(K: np.ndarray, w2c: np.ndarray, uv: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Rays through continuous pixel coordinates ``uv [N, 2]``: origins ``[N, 3]`` and directions
    ``[N, 3]`` with unit camera-z, so the hit parameter is the z-depth."""
    pts = unproject_points(uv, np.ones(len(uv)), K, w2c)
    c = np.linalg.inv(w2c)[:3, 3]
    return np.broadcast_to(c, pts.shape).copy(), pts - c


def _through_spheres(origins: np.ndarray, dirs: np.ndarray, spheres: np.ndarray) -> np.ndarray:
    """Whether each ray ``[N, 3]`` (origin, direction) passes through any sphere ``[C, 4]`` ahead of
    its origin (a conservative pre-test before casting against the cars)."""
    out = np.zeros(len(origins), dtype=bool)
    dd = _dot(dirs, dirs)
    for cx, cy, cz, r in spheres:
        oc = np.array([cx, cy, cz]) - origins
        tc = _dot(oc, dirs) / dd
        oo = _dot(oc, oc)
        closest = oo - tc * tc * dd
        inside = oo <= r * r
        out |= (closest <= r * r) & ((tc > 0) | inside)
    return out


def _dot(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Row-wise dot product of ``[N, 3]`` arrays -> ``[N]``."""
    return np.einsum("ij,ij->i", a, b)
