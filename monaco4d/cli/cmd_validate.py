"""``monaco4d validate ROOT [--deep]``: check a dataset root against the format."""

from __future__ import annotations

import argparse


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("root", help="dataset root (the folder holding monaco4d.json)")
    p.add_argument("--sequences", nargs="+", metavar="ID", help="only these sequences")
    p.add_argument("--deep", action="store_true",
                   help="also re-check ground-truth self-consistency (reprojection with flow3d, "
                        "flowvalid agreement, photometric warping error)")
    p.add_argument("--report", metavar="DIR", default=None,
                   help="with --deep: also write an HTML report (per-camera figures, image strips of the worst "
                        "cameras) into DIR (new or empty); exit status and stderr are unchanged")
    p.add_argument("--partial", action="store_true",
                   help="accept absent layer and camera directories (a download of some components or "
                        "modalities, or test GT withheld); what exists must be complete. With --deep, only "
                        "cameras with every layer are deep-checked")
    p.add_argument("--quiet", action="store_true", help="no progress bar")


def run(args: argparse.Namespace) -> int:
    import sys
    from pathlib import Path

    from monaco4d.errors import FormatError, Monaco4DError
    from monaco4d.validate import validate_dataset

    root = Path(args.root)
    if not root.is_dir():
        raise FormatError(root, "dataset root not found (not a directory)")
    if args.report:
        if not args.deep:
            raise Monaco4DError("--report needs --deep (the report shows the deep-check figures)")
        from monaco4d.reports.page import check_report_dir

        check_report_dir(Path(args.report))  # before the work, not after it
    skipped: list[str] = []
    problems = validate_dataset(root, sequences=args.sequences, progress=not args.quiet, partial=args.partial,
                                skipped=skipped)
    if skipped:
        print(f"{root}: --partial: {len(skipped)} layer or camera director{'y' if len(skipped) == 1 else 'ies'} "
              f"not present, skipped (e.g. {skipped[0].rsplit(': ', 1)[0]})")
    reports = None  # stays None when the format validation fails: the deep checks do not run
    if not problems and args.deep:
        from monaco4d.consistency import deep_check

        reports, problems = deep_check(root, sequences=args.sequences, progress=not args.quiet,
                                       complete_only=args.partial)
    for line in problems:
        print(line, file=sys.stderr)
    if args.report:
        from monaco4d.reports.deep_html import write_deep_report

        index = write_deep_report(Path(args.report), root, reports, problems, progress=not args.quiet)
        print(f"{index}: report written")
    if problems:
        print(f"{root}: {len(problems)} problem(s) found", file=sys.stderr)
        return 1
    kind = "valid Monaco4D dataset" + (" (partial: what is present)" if skipped else "")
    print(f"{root}: {kind}{' (deep checks passed)' if args.deep else ''}")
    return 0
