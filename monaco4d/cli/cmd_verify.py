"""``monaco4d verify ROOT``: re-hash downloaded content against the shards' hash lists."""

from __future__ import annotations

import argparse


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("root", help="dataset root filled by `monaco4d download`")
    p.add_argument("--workers", type=int, default=2, help="files hashed in parallel (default 2)")
    p.add_argument("--quiet", action="store_true", help="no progress bar")


def run(args: argparse.Namespace) -> int:
    import sys
    from pathlib import Path

    from monaco4d.splits.verify import verify_root

    res = verify_root(Path(args.root), workers=args.workers, progress=not args.quiet)
    for line in res.lines():
        print(line, file=sys.stderr)
    print(f"{args.root}: {res.ok} of {res.checked} files verified, {len(res.problems)} problem(s)")
    return 1 if res.problems else 0
