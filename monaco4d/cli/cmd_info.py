"""``monaco4d info ROOT``: sequences, cameras per modality and split, frames."""

from __future__ import annotations

import argparse


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("root", nargs="?", help="dataset root (default: $MONACO4D_ROOT)")
    p.add_argument("--json", action="store_true", help="print a JSON summary instead of a table")


def summarize(root) -> dict:
    """Per-sequence summary dict used by ``info`` (and handy in notebooks)."""
    from collections import Counter

    from monaco4d.dataset import Dataset

    ds = Dataset(root)
    out = {"root": str(ds.root), "format_version": ds.index.version, "sequences": {}}
    for seq in ds:
        cams = seq.cameras()
        w, h = (cams[0].width, cams[0].height) if cams else (0, 0)
        out["sequences"][seq.id] = {
            "section": seq.meta.section,
            "variation": seq.meta.variation,
            "illumination": seq.meta.illumination,
            "fps": seq.fps,
            "frames": seq.num_frames,
            "resolution": f"{w}x{h}",
            "instances": len(seq.meta.instances),
            "cameras": dict(sorted(Counter(f"{c.modality}/{c.split}" for c in cams).items())),
            "moving_cameras": sum(not c.is_static for c in cams),
        }
    return out


def run(args: argparse.Namespace) -> int:
    import json

    info = summarize(args.root)
    if args.json:
        print(json.dumps(info, indent=2))
        return 0
    print(f"{info['root']}  (format {info['format_version']}, {len(info['sequences'])} sequence(s))")
    for sid, s in info["sequences"].items():
        print(f"\n{sid}: section={s['section']} variation={s['variation']} illumination={s['illumination']}")
        print(f"  {s['frames']} frames at {s['fps']:g} fps, {s['resolution']}, {s['instances']} instance(s), "
              f"{s['moving_cameras']} moving camera(s)")
        for key, n in s["cameras"].items():
            print(f"  {key:<22} {n:>5}")
    return 0
