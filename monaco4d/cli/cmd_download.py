"""``monaco4d download SPLIT... --root DIR``: fetch dataset splits from mirrors, verified and resumable."""

from __future__ import annotations

import argparse


def _csv(text: str) -> list[str]:
    return [t for t in text.replace(" ", ",").split(",") if t]


def _rate(text: str) -> int:
    """``--min-speed`` in bytes per second: ``1024``, ``1KB``, ``512KiB``, optionally with ``/s``; 0 disables."""
    import re

    from monaco4d.errors import Monaco4DError
    from monaco4d.splits.pack import parse_size

    body = text.strip()
    body = body[:-2] if body.lower().endswith("/s") else body
    try:
        zero = re.fullmatch(r"\s*0+(?:\.0*)?\s*([A-Za-z]*)\s*", body)
        if zero:  # parse_size only takes positive sizes; still check the unit
            parse_size("1" + zero.group(1))
            return 0
        return parse_size(body)
    except Monaco4DError:
        raise Monaco4DError(f"--min-speed {text!r}: not a rate in bytes per second "
                            f"(examples: 1024, 1KB, 512KiB; 0 disables)") from None


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("splits", nargs="*", metavar="SPLIT",
                   help="split (sequence) ids or glob patterns such as 'fairmont-*-day'; 'all' for every split")
    p.add_argument("--root", help="dataset root to install into (created if missing)")
    p.add_argument("--mirror", action="append", metavar="URL",
                   help="mirror base URL (repeatable; tried in order, then $MONACO4D_MIRROR)")
    p.add_argument("--components", type=_csv, metavar="LIST",
                   help="comma list of meta,rgb,depth,normal,mask,flow3d,flowvalid,test-gt (default: all; "
                        "meta is always included; test-gt adds the test cameras' files of the chosen layers)")
    p.add_argument("--modalities", type=_csv, metavar="LIST",
                   help="comma list of trackside,onboard,drone,hemisphere (default: all)")
    p.add_argument("--workers", type=int, default=4, help="parallel shard downloads (default 4)")
    p.add_argument("--list", action="store_true", help="list the mirror's splits and sizes, download nothing")
    p.add_argument("--retries", type=int, default=3, help="rounds over all mirrors per shard (default 3)")
    p.add_argument("--stall-timeout", type=float, default=30.0, help="seconds without data before a mirror "
                   "counts as stalled (default 30)")
    p.add_argument("--min-speed", default="1024", metavar="RATE",
                   help="bytes per second a mirror must average over every --stall-timeout window, "
                        "e.g. 1024, 1KB, 512KiB; slower counts as stalled (default 1024; 0 disables)")
    p.add_argument("--keep-archives", action="store_true", help="keep verified shard archives in ROOT/.monaco4d")
    p.add_argument("--rehash", action="store_true",
                   help="re-hash installed files before skipping them (default: size and mtime unchanged)")
    p.add_argument("--no-space-check", action="store_true", help="skip the free-space check before starting")
    p.add_argument("--quiet", action="store_true", help="no progress bars")


def _list(manifest, shards_of) -> None:
    print(f"{'split':32s} {'size':>10s} {'shards':>6s}  components")
    for name, info in manifest.splits.items():
        shards = shards_of(name)
        if not shards:
            continue
        by_comp: dict[str, int] = {}
        for s in shards:
            by_comp[s.component] = by_comp.get(s.component, 0) + s.bytes
        comps = ", ".join(f"{c} {b / 1e6:.1f}MB" for c, b in by_comp.items())
        cams = ", ".join(f"{m} {n}" for m, n in info.get("cameras", {}).items())
        print(f"{name:32s} {sum(s.bytes for s in shards) / 1e6:8.1f}MB {len(shards):6d}  {comps}")
        print(f"{'':32s} cameras: {cams}")
    if manifest.test_gt == "withheld":
        print("(test-camera ground truth is withheld by this mirror)")


def run(args: argparse.Namespace) -> int:
    import sys
    from pathlib import Path

    from monaco4d.errors import Monaco4DError
    from monaco4d.splits.download import (
        DownloadOptions,
        download,
        fetch_manifest,
        make_client,
        parse_mirrors,
        select_shards,
    )

    min_speed = _rate(args.min_speed)
    mirrors = parse_mirrors(args.mirror)
    opts = DownloadOptions(workers=max(1, args.workers), rounds=max(1, args.retries),
                           stall_timeout=args.stall_timeout, min_speed=min_speed, keep_archives=args.keep_archives,
                           rehash_existing=args.rehash, check_space=not args.no_space_check, progress=not args.quiet)
    if args.list:
        with make_client(opts) as client:
            manifest, _ = fetch_manifest(client, mirrors, opts)
        if args.splits or args.components or args.modalities:
            picked = select_shards(manifest, args.splits or ["all"], args.components, args.modalities)
            _list(manifest, lambda name: [s for s in picked if s.split == name])
        else:
            _list(manifest, manifest.shards_of)
        return 0
    if not args.splits:
        raise Monaco4DError("name at least one SPLIT (or 'all'); `monaco4d download --list` shows them")
    if not args.root:
        raise Monaco4DError("--root is required to download")
    report = download(args.splits, Path(args.root), mirrors, args.components, args.modalities, opts)
    for name in report.removed:
        print(f"{name}: removed (no longer in the release)")
    for name in sorted(set(report.retried) - set(report.failed)):
        tries = report.retried[name]
        print(f"{name}: installed after {len(tries)} failed attempt(s) (last: {tries[-1]})")
    for name, problem in sorted(report.failed.items()):
        print(f"{name}: {problem}", file=sys.stderr)
    print(f"{args.root}: {len(report.installed)} shard(s) installed, {len(report.skipped)} already present, "
          f"{len(report.removed)} removed, {len(report.failed)} failed; {report.files_removed} obsolete file(s) "
          f"deleted; {report.bytes_fetched / 1e6:.1f} MB fetched; "
          f"sequences: {', '.join(report.sequences) or 'none'}")
    return 1 if report.failed else 0
