"""``monaco4d pack ROOT --out DIST``: cut a dataset root into split shards with a manifest."""

from __future__ import annotations

import argparse


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("root", help="dataset root (the directory holding monaco4d.json)")
    p.add_argument("--out", required=True, help="output directory for the shards and manifest.json")
    p.add_argument("--shard-size", default="2GB", help="target shard size, e.g. 2GB, 500MB, 512MiB (default 2GB)")
    p.add_argument("--exclude-test-gt", action="store_true",
                   help="leave the test cameras' ground truth out of the distribution (hosted benchmark)")
    p.add_argument("--sequences", nargs="+", metavar="SEQ", help="pack only these sequences (default: all)")
    p.add_argument("--gzip", action="store_true", help="gzip the shards (.tar.gz; PNG/EXR gain little)")
    p.add_argument("--workers", type=int, default=2, help="shards written in parallel (default 2)")
    p.add_argument("--quiet", action="store_true", help="no progress bar")


def run(args: argparse.Namespace) -> int:
    from pathlib import Path

    from monaco4d.splits.pack import pack, parse_size

    manifest = pack(Path(args.root), Path(args.out), shard_size=parse_size(args.shard_size),
                    exclude_test_gt=args.exclude_test_gt, sequences=args.sequences, compress=args.gzip,
                    workers=args.workers, progress=not args.quiet)
    total = sum(s.bytes for s in manifest.shards)
    print(f"{args.out}: {len(manifest.splits)} splits, {len(manifest.shards)} shards, {total / 1e6:.1f} MB, "
          f"test GT {manifest.test_gt}")
    return 0
