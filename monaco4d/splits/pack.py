"""Cut a dataset root into reproducible tar shards plus ``manifest.json`` (``monaco4d pack``).

Shards are keyed by (split, component, layer, modality) -- see :mod:`monaco4d.splits.manifest` --
so a downloader can pick sequences, layers, modalities and (if hosted) test GT without fetching
anything else. Files of one key are cut into shards of about ``shard_size`` bytes in sorted path
order. Reproducibility: members sorted, mtime 0, uid/gid 0, empty owner names, mode 0644, PAX
format, gzip header mtime 0 and no file name; the same root gives byte-identical shards and
manifest on every run and machine.
"""

from __future__ import annotations

import gzip
import hashlib
import io
import os
import re
import tarfile
from collections.abc import Callable
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass, field
from pathlib import Path

from monaco4d import __version__
from monaco4d.errors import FormatError, Monaco4DError
from monaco4d.schema import LAYERS, ROOT_INDEX, load_cameras, load_root_index, load_sequence_meta, write_json
from monaco4d.splits.manifest import (
    MANIFEST_FILE,
    META,
    TEST_GT,
    Manifest,
    Shard,
    format_hash_list,
    hash_list_path,
    parse_manifest,
    shard_name,
)

DEFAULT_SHARD_SIZE = 2_000_000_000
_IN_MEMORY_MAX = 64 << 20  # files up to this size are read once (hash + archive from the same bytes)
_UNITS = {"": 1, "b": 1, "k": 10**3, "kb": 10**3, "m": 10**6, "mb": 10**6, "g": 10**9, "gb": 10**9,
          "t": 10**12, "tb": 10**12, "kib": 2**10, "mib": 2**20, "gib": 2**30, "tib": 2**40}


def parse_size(text: str) -> int:
    """``"2GB"`` -> 2_000_000_000, ``"512MiB"`` -> 536_870_912, ``"1000"`` -> 1000 (decimal units; *iB binary)."""
    m = re.fullmatch(r"\s*([0-9]+(?:\.[0-9]+)?)\s*([A-Za-z]*)\s*", text)
    if not m or m.group(2).lower() not in _UNITS:
        raise Monaco4DError(f"invalid size {text!r} (examples: 2GB, 500MB, 512MiB, 1000000)")
    value = int(float(m.group(1)) * _UNITS[m.group(2).lower()])
    if value <= 0:
        raise Monaco4DError(f"invalid size {text!r}: must be positive")
    return value


@dataclass
class _FileEntry:
    rel: str  # root-relative POSIX path
    size: int


@dataclass
class _ShardPlan:
    split: str
    component: str
    layer: str | None
    modality: str | None
    index: int
    files: list[_FileEntry] = field(default_factory=list)
    cameras: list[str] = field(default_factory=list)

    @property
    def name(self) -> str:
        return shard_name(self.split, self.component, self.layer, self.modality, self.index)


def _walk_files(seq_dir: Path, root: Path) -> list[_FileEntry]:
    """Every regular file under ``seq_dir`` (sorted); symlinks and specials are refused, dotfiles skipped."""
    out = []
    for dirpath, dirnames, filenames in os.walk(seq_dir, followlinks=False):
        dirnames[:] = sorted(d for d in dirnames if not d.startswith("."))
        for d in dirnames:
            if os.path.islink(os.path.join(dirpath, d)):
                raise FormatError(os.path.join(dirpath, d), "symbolic links cannot be packed")
        for name in sorted(filenames):
            if name.startswith("."):
                continue
            full = Path(dirpath) / name
            st = full.lstat()
            if not full.is_file() or full.is_symlink():
                raise FormatError(full, "only regular files can be packed (symlink or special file)")
            out.append(_FileEntry(full.relative_to(root).as_posix(), st.st_size))
    out.sort(key=lambda e: e.rel)
    return out


def plan_split(root: Path, seq_id: str, shard_size: int, include_test_gt: bool) -> tuple[list[_ShardPlan], dict]:
    """Group one sequence's files into shards. Returns (shard plans, split summary for the manifest)."""
    seq_dir = root / seq_id
    meta = load_sequence_meta(seq_dir)
    cams = {c.id: c for c in load_cameras(seq_dir, meta)}
    groups: dict[tuple[str, str | None, str | None], list[tuple[_FileEntry, str | None]]] = {}
    for entry in _walk_files(seq_dir, root):
        parts = entry.rel.split("/")  # <seq>/<layer>/<cam>/<file> or <seq>/<anything else>
        if len(parts) >= 4 and parts[1] in LAYERS:
            layer, cam_id = parts[1], parts[2]
            cam = cams.get(cam_id)
            if cam is None:
                raise FormatError(root / entry.rel, f"camera {cam_id!r} is not listed in {seq_id}/cameras.json")
            if cam.split == "test":
                if not include_test_gt:
                    continue
                key = (TEST_GT, layer, cam.modality)
            else:
                key = (layer, layer, cam.modality)
            groups.setdefault(key, []).append((entry, cam_id))
        else:
            groups.setdefault((META, None, None), []).append((entry, None))
    plans: list[_ShardPlan] = []
    for (component, layer, modality) in sorted(groups, key=lambda k: (k[0] != META, k[0], k[1] or "", k[2] or "")):
        current: _ShardPlan | None = None
        size = 0
        for entry, cam_id in groups[(component, layer, modality)]:
            if current is None or (current.files and size + entry.size > shard_size):
                current = _ShardPlan(seq_id, component, layer, modality, 0 if current is None else current.index + 1)
                plans.append(current)
                size = 0
            current.files.append(entry)
            size += entry.size
            if cam_id is not None and cam_id not in current.cameras:
                current.cameras.append(cam_id)
    modalities: dict[str, int] = {}
    for c in cams.values():
        modalities[c.modality] = modalities.get(c.modality, 0) + 1
    summary = {
        "section": meta.section, "variation": meta.variation, "illumination": meta.illumination,
        "fps": meta.fps, "num_frames": meta.num_frames, "cameras": dict(sorted(modalities.items())),
        "test_cameras": sorted(c.id for c in cams.values() if c.split == "test"),
        "components": sorted({p.component for p in plans}, key=lambda c: (c != META, c)),
        "layers": sorted({p.layer for p in plans if p.layer}),
    }
    return plans, summary


class _HashingWriter(io.RawIOBase):
    """File wrapper that hashes and counts every byte written."""

    def __init__(self, fh):
        self.fh, self.sha, self.count = fh, hashlib.sha256(), 0

    def writable(self) -> bool:
        return True

    def tell(self) -> int:  # tarfile asks for the start offset
        return self.count

    def write(self, b) -> int:
        self.sha.update(b)
        self.count += len(b)
        self.fh.write(b)
        return len(b)


def _tarinfo(name: str, size: int) -> tarfile.TarInfo:
    info = tarfile.TarInfo(name)
    info.size, info.mtime, info.mode = size, 0, 0o644
    info.uid = info.gid = 0
    info.uname = info.gname = ""
    info.type = tarfile.REGTYPE
    return info


def write_shard(root: Path, plan: _ShardPlan, out_dir: Path, compress: bool,
                on_bytes: Callable[[int], None] | None = None) -> Shard:
    """Write one shard to ``out_dir/<name>.tar[.gz]`` atomically (temp + rename); returns its manifest entry."""
    rel_path = plan.name + (".tar.gz" if compress else ".tar")
    out_path = out_dir / rel_path
    out_path.parent.mkdir(parents=True, exist_ok=True)
    tmp = out_path.with_name(f".{out_path.name}.tmp-{os.getpid()}")
    hashes: dict[str, str] = {}
    raw_total = 0
    try:
        with open(tmp, "wb") as fh:
            hw = _HashingWriter(fh)
            gz = gzip.GzipFile(filename="", mode="wb", fileobj=hw, mtime=0, compresslevel=6) if compress else None
            with tarfile.open(fileobj=gz or hw, mode="w", format=tarfile.PAX_FORMAT) as tf:
                for entry in plan.files:
                    src = root / entry.rel
                    try:
                        if entry.size <= _IN_MEMORY_MAX:
                            data = src.read_bytes()
                            if len(data) != entry.size:
                                raise FormatError(src, "file changed while packing")
                            hashes[entry.rel] = hashlib.sha256(data).hexdigest()
                            tf.addfile(_tarinfo(entry.rel, len(data)), io.BytesIO(data))
                        else:
                            with open(src, "rb") as f:
                                h = hashlib.sha256()
                                while block := f.read(1 << 20):
                                    h.update(block)
                                f.seek(0)
                                tf.addfile(_tarinfo(entry.rel, entry.size), f)
                            hashes[entry.rel] = h.hexdigest()
                    except OSError as err:
                        raise FormatError(src, f"cannot read: {err.strerror or err}") from None
                    raw_total += entry.size
                    if on_bytes:
                        on_bytes(entry.size)
                listing = format_hash_list(hashes)
                tf.addfile(_tarinfo(hash_list_path(plan.name), len(listing)), io.BytesIO(listing))
            if gz is not None:
                gz.close()
        os.replace(tmp, out_path)
    except OSError as err:
        raise Monaco4DError(f"{out_path}: cannot write shard: {err.strerror or err}") from None
    finally:
        tmp.unlink(missing_ok=True)
    return Shard(
        name=plan.name, path=rel_path, bytes=hw.count, sha256=hw.sha.hexdigest(), split=plan.split,
        component=plan.component, layer=plan.layer, modality=plan.modality, files=len(plan.files),
        contents={"cameras": plan.cameras, "bytes_uncompressed": raw_total, "hash_list": hash_list_path(plan.name)},
    )


def pack(root: Path, out: Path, shard_size: int = DEFAULT_SHARD_SIZE, exclude_test_gt: bool = False,
         sequences: list[str] | None = None, compress: bool = False, workers: int = 2,
         progress: bool = True) -> Manifest:
    """Pack ``root`` into ``out`` (shards + ``manifest.json``). Returns the manifest written.

    Shards of a previous pack into ``out`` that the new manifest no longer lists are removed.
    """
    root, out = Path(root), Path(out)
    index = load_root_index(root)
    seq_ids = list(index.sequences)
    if sequences:
        unknown = [s for s in sequences if s not in seq_ids]
        if unknown:
            raise FormatError(root / ROOT_INDEX, f"no sequence {', '.join(unknown)} (have: {', '.join(seq_ids)})")
        seq_ids = [s for s in seq_ids if s in set(sequences)]
    if out.resolve() == root.resolve() or root.resolve() in out.resolve().parents:
        raise Monaco4DError(f"{out}: the output directory must not be inside the dataset root")
    plans: list[_ShardPlan] = []
    splits: dict[str, dict] = {}
    for seq in seq_ids:
        p, summary = plan_split(root, seq, shard_size, include_test_gt=not exclude_test_gt)
        plans += p
        splits[seq] = summary
    total = sum(f.size for p in plans for f in p.files)
    from tqdm import tqdm

    with tqdm(total=total, unit="B", unit_scale=True, desc="pack", disable=not progress) as bar:
        def job(plan: _ShardPlan) -> Shard:
            return write_shard(root, plan, out, compress, on_bytes=bar.update)

        with ThreadPoolExecutor(max(1, workers)) as pool:
            shards = list(pool.map(job, plans))  # map keeps plan order: the manifest stays deterministic
    for seq in seq_ids:
        mine = [s for s in shards if s.split == seq]
        splits[seq]["bytes"] = sum(s.bytes for s in mine)
        splits[seq]["files"] = sum(s.files for s in mine)
        splits[seq]["shards"] = len(mine)
    manifest = Manifest(splits=splits, shards=shards, dataset_format_version=index.version,
                        test_gt="withheld" if exclude_test_gt else "included", created_by=f"monaco4d {__version__}")
    old = _read_old_manifest(out / MANIFEST_FILE)
    write_json(out / MANIFEST_FILE, manifest.to_json())
    if old is not None:
        keep = {s.path for s in shards}
        for s in old.shards:
            if s.path not in keep:
                (out / s.path).unlink(missing_ok=True)
    return manifest


def _read_old_manifest(path: Path) -> Manifest | None:
    try:
        import json

        return parse_manifest(path, json.loads(path.read_text(encoding="utf-8")))
    except (OSError, ValueError, Monaco4DError):
        return None
