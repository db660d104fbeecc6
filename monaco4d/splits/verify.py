"""Re-hash an installed dataset root against the per-shard hash lists (``monaco4d verify``).

Every shard ships ``.monaco4d/hashes/<shard>.sha256``; ``download`` installs it beside the content
and records each shard (with file sizes) in ``.monaco4d/installed.json``. Verification checks:

- every file of every recorded hash list exists and its sha256 matches (``missing`` / ``corrupt``);
- hash lists that an install record names still exist;
- every hash list under ``.monaco4d/hashes`` is named by an install record: one that is not is
  *stale* (left by a shard that is no longer installed) and reported, its entries not checked;
  without any ``installed.json`` (shards extracted by hand) every hash list counts;
- ``monaco4d.json`` lists exactly the sequences whose metadata is installed.

Files under a split directory that no hash list names are *not* reported: users may keep their
own files there, and ``download`` never deletes a path that no install record owns.
"""

from __future__ import annotations

import json
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass, field
from pathlib import Path

from monaco4d.errors import Monaco4DError
from monaco4d.schema import ROOT_INDEX, SEQUENCE_FILE, load_root_index
from monaco4d.splits.manifest import HASH_DIR, STATE_DIR, parse_hash_list, sha256_file


@dataclass
class VerifyResult:
    checked: int = 0  # files re-hashed
    ok: int = 0
    problems: list[tuple[str, str]] = field(default_factory=list)  # (path, problem), sorted

    def lines(self) -> list[str]:
        return [f"{p}: {why}" for p, why in self.problems]


def _installed_records(root: Path) -> tuple[dict[str, dict] | None, str | None]:
    """(shard records of ``installed.json`` or None when there is none or it is unreadable, problem)."""
    path = root / STATE_DIR / "installed.json"
    if not path.exists():
        return None, None
    try:
        return dict(json.loads(path.read_text(encoding="utf-8")).get("shards", {})), None
    except OSError as err:
        return None, f"cannot read: {err.strerror or err}"
    except (ValueError, AttributeError, TypeError):
        return None, "unreadable install records (the next download re-installs every shard)"


def verify_root(root: Path, workers: int = 2, progress: bool = True) -> VerifyResult:
    """Check ``root``; raises :class:`Monaco4DError` only when there is nothing to verify against."""
    root = Path(root)
    if not root.is_dir():
        raise Monaco4DError(f"{root}: not a directory")
    hash_dir = root / HASH_DIR
    lists = sorted(hash_dir.rglob("*.sha256")) if hash_dir.is_dir() else []
    recorded, unreadable = _installed_records(root)
    records = recorded or {}
    if not lists and not records:
        raise Monaco4DError(f"{root}: no hash lists under {HASH_DIR}/ (was this root installed by monaco4d download?)")
    res = VerifyResult()
    if unreadable:  # then every hash list counts, as in a root extracted by hand
        res.problems.append((str(root / STATE_DIR / "installed.json"), unreadable))
    expected: dict[str, str] = {}
    sizes: dict[str, int] = {}
    for rec in records.values():
        if not isinstance(rec, dict):
            continue
        hl = rec.get("hash_list")
        if isinstance(hl, str) and not (root / hl).is_file():
            res.problems.append((str(root / hl), "missing (hash list of an installed shard)"))
        for rel, stamp in (rec.get("files") or {}).items():
            if isinstance(stamp, list) and stamp and isinstance(stamp[0], int):
                sizes[rel] = stamp[0]
    named = {rec.get("hash_list") for rec in records.values() if isinstance(rec, dict)}
    for hl in lists:
        if recorded is not None and hl.relative_to(root).as_posix() not in named:
            res.problems.append((str(hl), "stale hash list (not in installed.json)"))
            continue
        try:
            entries = parse_hash_list(hl, hl.read_bytes())
        except Monaco4DError as err:
            res.problems.append((str(hl), getattr(err, "problem", str(err))))
            continue
        except OSError as err:
            res.problems.append((str(hl), f"cannot read: {err.strerror or err}"))
            continue
        for rel, digest in entries.items():
            if expected.setdefault(rel, digest) != digest:
                res.problems.append((str(root / rel), "listed with different sha256 values in two hash lists"))

    def check(item: tuple[str, str]) -> tuple[str, str | None]:
        rel, digest = item
        path = root / rel
        if not path.is_file():
            return rel, "missing"
        if rel in sizes and path.stat().st_size != sizes[rel]:
            return rel, f"corrupt (size {path.stat().st_size}, expected {sizes[rel]})"
        try:
            if sha256_file(path) != digest:
                return rel, "corrupt (sha256 mismatch)"
        except OSError as err:
            return rel, f"cannot read: {err.strerror or err}"
        return rel, None

    from tqdm import tqdm

    items = sorted(expected.items())
    with ThreadPoolExecutor(max(1, workers)) as pool:
        for rel, problem in tqdm(pool.map(check, items), total=len(items), desc="verify", unit="file",
                                 disable=not progress):
            res.checked += 1
            if problem is None:
                res.ok += 1
            else:
                res.problems.append((str(root / rel), problem))
    _check_index(root, expected, res)
    res.problems.sort()
    return res


def _check_index(root: Path, expected: dict[str, str], res: VerifyResult) -> None:
    installed = sorted({rel.split("/", 1)[0] for rel in expected if rel.endswith("/" + SEQUENCE_FILE)})
    if not (root / ROOT_INDEX).exists():
        if installed:
            res.problems.append((str(root / ROOT_INDEX), "missing (sequences are installed)"))
        return
    try:
        listed = load_root_index(root).sequences
    except Monaco4DError as err:
        res.problems.append((str(root / ROOT_INDEX), getattr(err, "problem", str(err))))
        return
    for seq in installed:
        if seq not in listed:
            res.problems.append((str(root / ROOT_INDEX), f"does not list installed sequence {seq!r}"))
    for seq in listed:
        if not (root / seq / SEQUENCE_FILE).is_file():
            res.problems.append((str(root / seq), "listed in monaco4d.json but not installed"))
