"""``monaco4d validate ROOT [--deep]``: check a dataset root against the format."""

from __future__ import annotations

import argparse


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("root", help="dataset root (the folder holding monaco4d.json)")
    p.add_argument("--sequences", nargs="+", metavar="ID", help="only these sequences")
    p.add_argument("--deep", action="store_true",
                   help="also re-check ground-truth self-consistency (reprojection with flow3d, "
                        "flowvalid agreement, photometric warping error)")
    p.add_argument("--quiet", action="store_true", help="no progress bar")


def run(args: argparse.Namespace) -> int:
    import sys
    from pathlib import Path

    from monaco4d.errors import FormatError
    from monaco4d.validate import validate_dataset

    root = Path(args.root)
    if not root.is_dir():
        raise FormatError(root, "dataset root not found (not a directory)")
    problems = validate_dataset(root, sequences=args.sequences, progress=not args.quiet)
    if not problems and args.deep:
        from monaco4d.consistency import check_dataset

        problems = check_dataset(root, sequences=args.sequences, progress=not args.quiet)
    for line in problems:
        print(line, file=sys.stderr)
    if problems:
        print(f"{root}: {len(problems)} problem(s) found", file=sys.stderr)
        return 1
    print(f"{root}: valid Monaco4D dataset{' (deep checks passed)' if args.deep else ''}")
    return 0
