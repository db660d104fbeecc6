"""Illumination conditions, sky model, shading and tone mapping.

Shading is Lambert + Blinn-Phong specular with a Fresnel-weighted reflection of the analytic sky
(glossy bodywork, wet road in rain), sun shadows from shadow rays, street / tunnel lamp pools
(inverse-square, one shadow ray to the nearest lamp), depth-dependent haze (fog, rain) and rain
streaks. Transitions within a clip (tunnel entry, building shade) come from the geometry itself:
the shadow rays find the tunnel roof and the facades.

All functions take ``[N, 3]`` arrays and return linear RGB ``[N, 3]``.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from monaco4d.io import linear_to_srgb


@dataclass(frozen=True)
class Illumination:
    name: str
    sun_dir: tuple[float, float, float]   # towards the sun (normalised on use)
    sun: tuple[float, float, float]       # sun radiance (linear)
    sky_zenith: tuple[float, float, float]
    sky_horizon: tuple[float, float, float]
    ground: tuple[float, float, float]    # solid lower hemisphere (as in the paper)
    ambient: float                        # sky-light strength
    lamps: float = 0.0                    # street-lamp intensity (0 = off)
    tunnel_lamps: float = 6.0             # tunnel lamps are always on
    fog_distance: float = 0.0             # e-folding distance of haze (m); 0 = clear
    fog: tuple[float, float, float] = (0.6, 0.62, 0.65)
    wet: float = 0.0                      # extra mirror reflection of the road (rain)
    streaks: float = 0.0                  # rain streak density
    exposure: float = 1.0


ILLUMINATIONS: dict[str, Illumination] = {
    "day": Illumination("day", (0.45, -0.35, 0.82), (3.2, 3.0, 2.7), (0.18, 0.35, 0.85), (0.65, 0.75, 0.9),
                        (0.25, 0.24, 0.22), 1.0, exposure=1.0),
    "evening": Illumination("evening", (-0.8, 0.35, 0.18), (2.6, 1.4, 0.6), (0.15, 0.2, 0.45),
                            (0.95, 0.55, 0.3), (0.18, 0.14, 0.12), 0.55, lamps=0.1, exposure=1.5),
    "night": Illumination("night", (0.2, 0.3, -0.9), (0.0, 0.0, 0.0), (0.002, 0.003, 0.008),
                          (0.008, 0.01, 0.018), (0.01, 0.01, 0.01), 0.04, lamps=1.5, exposure=2.5),
    "fog": Illumination("fog", (0.3, -0.2, 0.9), (0.9, 0.9, 0.88), (0.55, 0.57, 0.6), (0.62, 0.63, 0.65),
                        (0.3, 0.3, 0.3), 1.3, fog_distance=90.0, fog=(0.6, 0.61, 0.63), exposure=1.1),
    "rain": Illumination("rain", (0.3, -0.2, 0.9), (0.5, 0.5, 0.52), (0.25, 0.27, 0.3), (0.38, 0.4, 0.43),
                         (0.12, 0.12, 0.12), 0.8, lamps=0.1, fog_distance=220.0, fog=(0.35, 0.37, 0.4), wet=0.45,
                         streaks=0.004, exposure=1.6),
}


def sun_direction(il: Illumination) -> np.ndarray:
    d = np.asarray(il.sun_dir, dtype=np.float64)
    return d / np.linalg.norm(d)


def sky(il: Illumination, dirs: np.ndarray) -> np.ndarray:
    """Radiance of the sky along unit directions ``[N, 3]``: zenith-horizon gradient, a sun glow,
    and a solid colour below the horizon."""
    z = dirs[:, 2]
    t = np.clip(z, 0.0, 1.0) ** 0.5
    col = np.asarray(il.sky_horizon) * (1 - t[:, None]) + np.asarray(il.sky_zenith) * t[:, None]
    sd = sun_direction(il)
    if il.sun_dir[2] > 0:
        c = np.clip(dirs @ sd, 0.0, 1.0)
        col = col + np.asarray(il.sun) * (0.5 * c**400 + 0.05 * c**8)[:, None]
    below = z < 0
    col[below] = np.asarray(il.ground) * (0.6 + 0.4 * np.exp(z[below] * 8.0))[:, None]
    return col


def shade(il: Illumination, albedo: np.ndarray, normal: np.ndarray, view: np.ndarray, gloss: np.ndarray,
          sun_vis: np.ndarray, lamp_light: np.ndarray, wet: np.ndarray) -> np.ndarray:
    """Radiance of surface points.

    albedo, normal (unit, facing the viewer), view (unit, from the surface towards the eye) ``[N, 3]``;
    gloss ``[N, 3]`` (specular strength, shininess, sky reflectance); sun_vis ``[N]`` in [0, 1];
    lamp_light ``[N, 3]`` irradiance from lamps (already cosine- and shadow-weighted);
    wet ``[N]`` extra mirror reflectance (rain on the road).
    """
    ld = sun_direction(il)
    ndl = np.clip(normal @ ld, 0.0, None) * sun_vis
    sky_amb = il.ambient * (0.55 + 0.45 * normal[:, 2])[:, None] * (
        0.5 * (np.asarray(il.sky_zenith) + np.asarray(il.sky_horizon)))
    diffuse = albedo * (np.asarray(il.sun) * ndl[:, None] + sky_amb + lamp_light)
    h = ld + view
    h /= np.maximum(np.sqrt(_dot(h, h))[:, None], 1e-12)
    spec = gloss[:, 0] * np.clip(_dot(normal, h), 0.0, 1.0) ** gloss[:, 1] * sun_vis
    specular = np.asarray(il.sun) * spec[:, None]
    # Fresnel-weighted mirror reflection of the sky (Schlick)
    cos_v = np.clip(_dot(normal, view), 0.0, 1.0)
    refl_dir = 2 * cos_v[:, None] * normal - view
    fres = (gloss[:, 2] + wet) + (1 - gloss[:, 2] - wet) * (1 - cos_v) ** 5 * ((gloss[:, 2] + wet) > 0)
    reflection = sky(il, refl_dir) * fres[:, None] * il.ambient
    return diffuse + specular + reflection


def lamp_irradiance(points: np.ndarray, normal: np.ndarray, lamps: np.ndarray, power: np.ndarray) -> np.ndarray:
    """Irradiance ``[N]`` at points ``[N, 3]`` from point lamps ``[L, 3]`` with powers ``[L]``
    (inverse square, cosine), and the index of the strongest lamp ``[N]`` for its shadow ray."""
    n = len(points)
    total = np.zeros(n)
    best = np.full(n, -1, dtype=np.int64)
    best_val = np.zeros(n)
    for k in range(len(lamps)):
        d = lamps[k] - points
        r2 = np.maximum(_dot(d, d), 0.25)
        cos = np.clip(_dot(d, normal) / np.sqrt(r2), 0.0, None)
        e = power[k] * cos / r2
        total += e
        better = e > best_val
        best[better], best_val[better] = k, e[better]
    return total, best, best_val


def apply_fog(il: Illumination, radiance: np.ndarray, distance: np.ndarray) -> np.ndarray:
    """Depth-dependent haze: mix towards the fog colour with 1 - exp(-d / D)."""
    if il.fog_distance <= 0:
        return radiance
    f = 1.0 - np.exp(-np.where(np.isfinite(distance), distance, 1e9) / il.fog_distance)
    return radiance * (1 - f[:, None]) + np.asarray(il.fog) * il.ambient * f[:, None]


def tone_map(radiance: np.ndarray, exposure: float) -> np.ndarray:
    """Linear radiance ``[..., 3]`` -> 8-bit sRGB: exponential shoulder then the sRGB curve."""
    mapped = 1.0 - np.exp(-np.maximum(radiance, 0.0) * exposure)
    return np.round(linear_to_srgb(mapped) * 255.0).astype(np.uint8)


def rain_streaks(image: np.ndarray, density: float, rng: np.random.Generator) -> np.ndarray:
    """Overlay bright slanted streaks on an 8-bit image ``[H, W, 3]`` (deterministic for rng)."""
    H, W = image.shape[:2]
    n = int(density * H * W)
    if n == 0:
        return image
    out = image.astype(np.float32)
    x0 = rng.uniform(0, W, n)
    y0 = rng.uniform(0, H, n)
    length = rng.uniform(0.03, 0.08, n) * H
    for step in np.linspace(0.0, 1.0, 12):
        xs = np.clip((x0 + 0.15 * length * step).astype(int), 0, W - 1)
        ys = np.clip((y0 + length * step).astype(int), 0, H - 1)
        out[ys, xs] = out[ys, xs] * 0.7 + 0.3 * 200.0
    return np.clip(out + 0.5, 0, 255).astype(np.uint8)


def _dot(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Row-wise dot product of ``[N, 3]`` arrays -> ``[N]``."""
    return np.einsum("ij,ij->i", a, b)
