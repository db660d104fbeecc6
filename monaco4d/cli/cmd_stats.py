"""``monaco4d stats ROOT``: per-camera displacement statistics of a dataset."""

from __future__ import annotations

import argparse


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("root", help="dataset root (the folder holding monaco4d.json)")
    p.add_argument("--sequences", nargs="+", metavar="ID", help="only these sequences")
    p.add_argument("--modality", default=None, help="only cameras of this modality (trackside, onboard, drone, ...)")
    p.add_argument("--split", default=None, help="only cameras of this split (train, test, init)")
    p.add_argument("--json", metavar="PATH", default=None, help="also write per-camera and per-frame figures as JSON")
    p.add_argument("--report", metavar="DIR", default=None,
                   help="also write an HTML report (index.html + PNG plots) into DIR (new or empty)")
    p.add_argument("--quiet", action="store_true", help="no progress bar")


def run(args: argparse.Namespace) -> int:
    from pathlib import Path

    from monaco4d.errors import FormatError, Monaco4DError
    from monaco4d.schema import write_json
    from monaco4d.stats import dataset_stats, format_table

    root = Path(args.root)
    if not root.is_dir():
        raise FormatError(root, "dataset root not found (not a directory)")
    if args.modality is not None and args.modality not in ("trackside", "onboard", "drone", "hemisphere"):
        raise Monaco4DError(f"--modality: unknown modality {args.modality!r}")
    if args.split is not None and args.split not in ("train", "test", "init"):
        raise Monaco4DError(f"--split: unknown split {args.split!r}")
    if args.report:
        from monaco4d.reports.page import check_report_dir

        check_report_dir(Path(args.report))  # before the work, not after it
    stats = dataset_stats(root, args.sequences, args.modality, args.split, progress=not args.quiet)
    print(format_table(stats))
    if args.json:
        write_json(Path(args.json), {"cameras": [c.to_json() for c in stats]})
    if args.report:
        from monaco4d.reports.stats_html import write_stats_report

        index = write_stats_report(Path(args.report), stats, root, progress=not args.quiet)
        print(f"{index}: report written")
    return 0
