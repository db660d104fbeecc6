"""Synthetic generator benchmark: renderer rays per second and seconds per preset.

    python benchmarks/bench_synth.py [--presets tiny,demo] [--workers 2]

Figures printed: raw Embree primary-ray throughput on the static scenery (the floor every
render pays), the full renderer's throughput (primary + shadow rays + shading + GT layers) as a
ratio of it, and wall-clock seconds per preset (images, cameras, M rays/s).
"""

from __future__ import annotations

import argparse
import tempfile
import time
from pathlib import Path

import numpy as np


def bench_rays(width: int = 320, height: int = 180, repeats: int = 5) -> None:
    from monaco4d.synth.raycast import Renderer, centre_grid, pixel_rays
    from monaco4d.synth.rigs import lens_K, trackside
    from monaco4d.synth.world import build_world

    world = build_world("main-straight", 2, "day", seed=0, duration=1.0)
    r = Renderer(world)
    times = np.arange(31) / 30.0
    cam = trackside(world, 8, 2, times, width, height)[4]
    K, w2c = lens_K(width, height), cam.w2c(0)
    o, d = pixel_rays(K, w2c, centre_grid(width, height))
    inst = r.instant(0.5, 0.5 + 1 / 30)
    r.static.intersect(o, d)  # warm up
    t0 = time.perf_counter()
    for _ in range(repeats):
        r.static.intersect(o, d)
    raw = repeats * len(o) / (time.perf_counter() - t0)
    r.rays_cast = 0
    t0 = time.perf_counter()
    for _ in range(repeats):
        r.render_view(inst, K, w2c, width, height, ss=1)
    dt = time.perf_counter() - t0
    full = r.rays_cast / dt
    print(f"rays: raw Embree primary rays on the scenery  {raw / 1e6:7.2f} M rays/s ({width}x{height})")
    print(f"rays: full renderer (trace + shadow + shade)   {full / 1e6:7.2f} M rays/s "
          f"= {full / raw:.2f} x raw; {dt / repeats * 1000:.0f} ms per {width}x{height} view with all GT layers")


def bench_presets(presets: list[str], workers: int) -> None:
    from monaco4d.synth import generate

    for name in presets:
        with tempfile.TemporaryDirectory() as tmp:
            stats: dict = {}
            t0 = time.perf_counter()
            generate(Path(tmp) / "root", preset=name, seed=0, workers=workers, progress=False, stats=stats)
            dt = time.perf_counter() - t0
            print(f"preset {name:<5} workers={workers}: {dt:7.1f} s  {stats['images']} images from "
                  f"{stats['cameras']} cameras, {stats['rays'] / 1e6:.1f} M rays "
                  f"({stats['rays'] / dt / 1e6:.2f} M rays/s overall)")


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--presets", default="tiny,demo")
    ap.add_argument("--workers", type=int, default=2)
    args = ap.parse_args()
    bench_rays()
    bench_presets([p for p in args.presets.split(",") if p], args.workers)


if __name__ == "__main__":
    main()
