"""``monaco4d synth``: render a synthetic Monaco4D dataset root with full ground truth."""

from __future__ import annotations

import argparse

PRESETS = ("tiny", "demo", "full")
SECTIONS = ("main-straight", "rascasse", "uphill", "pool", "tunnel", "fairmont")
ILLUMINATIONS = ("day", "evening", "night", "fog", "rain")


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("--out", required=True, metavar="DIR", help="output dataset root (must not exist or be empty)")
    p.add_argument("--preset", default="tiny", help=f"size preset: {', '.join(PRESETS)} (default tiny)")
    p.add_argument("--section", default="main-straight", help=f"track section: {', '.join(SECTIONS)}")
    p.add_argument("--cars", type=int, default=None, help="number of cars (default: preset)")
    p.add_argument("--illumination", default="day", help=f"lighting: {', '.join(ILLUMINATIONS)}")
    p.add_argument("--frames", type=int, default=None, help="number of output frames (default: preset)")
    p.add_argument("--seed", type=int, default=0, help="random seed; output is byte-identical per seed")
    p.add_argument("--fps", type=float, default=None, help="render frame rate (default 30; the paper's variant: 240)")
    p.add_argument("--stride", type=int, default=1,
                   help="keep every n-th rendered frame (temporally subsampled copy, fps / n)")
    p.add_argument("--width", type=int, default=None, help="image width (default: preset)")
    p.add_argument("--height", type=int, default=None, help="image height (default: preset)")
    p.add_argument("--trackside", type=int, default=None, help="number of trackside cameras (default: preset)")
    p.add_argument("--hemisphere", type=int, default=None, help="hemisphere views per car at frame 0 (default: preset)")
    p.add_argument("--modalities", default=None, metavar="LIST",
                   help="comma-separated rigs from trackside,onboard,drone,hemisphere (default: the preset's; "
                        "a rig named here is rendered even if the preset has none, e.g. onboard on tiny)")
    p.add_argument("--supersample", type=int, default=None,
                   help="colour samples per pixel side (default: preset; ground truth is always 1 sample)")
    p.add_argument("--workers", type=int, default=1, help="parallel rendering processes (default 1)")
    p.add_argument("--overwrite", action="store_true", help="replace a non-empty output directory")
    p.add_argument("--quiet", action="store_true", help="no progress bar")


def run(args: argparse.Namespace) -> int:
    from pathlib import Path

    from monaco4d.synth import generate

    mods = None if args.modalities is None else tuple(m.strip() for m in args.modalities.split(",") if m.strip())
    stats: dict = {}
    out = generate(Path(args.out), preset=args.preset, section=args.section, cars=args.cars,
                   illumination=args.illumination, frames=args.frames, seed=args.seed, fps=args.fps,
                   stride=args.stride, workers=args.workers, overwrite=args.overwrite, progress=not args.quiet,
                   width=args.width, height=args.height, trackside=args.trackside, modalities=mods,
                   supersample=args.supersample, hemisphere=args.hemisphere, stats=stats)
    print(f"{out}: wrote {stats['images']} images from {stats['cameras']} cameras in {stats['seconds']:.1f} s "
          f"({stats['rays'] / max(stats['seconds'], 1e-9) / 1e6:.2f} M rays/s)")
    return 0
