"""``monaco4d validate-submission SUBMISSION --gt ROOT``: check a submission's layout and meta only."""

from __future__ import annotations

import argparse


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("submission", help="submission directory (holding submission.json)")
    p.add_argument("--gt", metavar="ROOT", help="ground-truth dataset root (default: $MONACO4D_ROOT)")
    p.add_argument("--sequences", nargs="+", metavar="ID", help="only these sequences (default: all submitted)")
    p.add_argument("--stride", type=int, default=1, metavar="S", help="only every S-th frame is required")


def run(args: argparse.Namespace) -> int:
    import sys
    from pathlib import Path

    from monaco4d.dataset import default_root
    from monaco4d.submission import check_submission

    sub = Path(args.submission)
    gt = Path(args.gt) if args.gt else default_root()
    check = check_submission(sub, gt, args.sequences, stride=args.stride)
    for line in check.problems:
        print(line, file=sys.stderr)
    if check.problems:
        print(f"{sub}: invalid submission, {len(check.problems)} problem(s)", file=sys.stderr)
        return 1
    frames = sum(len(v.frames) for v in check.views)
    print(f"{sub}: valid submission ({len(check.sequences)} sequence(s), {len(check.views)} test view(s), "
          f"{frames} frame(s))")
    return 0
