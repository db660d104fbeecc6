"""The distribution manifest (``manifest.json``) and the per-shard hash lists.

A *split* is one sequence (its id already encodes section, variation and illumination, e.g.
``fairmont-v3-day``). Each split is cut into shards keyed by (component, layer, modality):

==========  ==========================================================  =================
component   content                                                     layer / modality
==========  ==========================================================  =================
meta        ``<seq>/sequence.json``, ``<seq>/cameras.json`` and every   null / null
            other file of the sequence directory outside layer dirs
<layer>     ``<seq>/<layer>/<cam>/*`` of train and init cameras          layer / modality
test-gt     ``<seq>/<layer>/<cam>/*`` of test cameras (withholdable)     layer / modality
==========  ==========================================================  =================

Every shard is a tar whose last member is its hash list ``.monaco4d/hashes/<shard name>.sha256``
(``sha256sum`` format, paths relative to the dataset root), so extracting a shard into the
root also installs the list that ``monaco4d verify`` re-checks. Manifest layout::

    {"format": "monaco4d-manifest", "version": "1.0", "dataset_format_version": "1.0",
     "created_by": "monaco4d 0.1.0", "test_gt": "included" | "withheld",
     "splits": {"<seq>": {"section", "variation", "illumination", "fps", "num_frames",
                          "cameras": {"<modality>": n}, "components": [...], "bytes", "files"}},
     "shards": [{"name", "path", "bytes", "sha256", "split", "component", "layer", "modality",
                 "files", "contents": {"cameras": [...], "bytes_uncompressed", "hash_list"}}]}
"""

from __future__ import annotations

import hashlib
import re
from dataclasses import dataclass, field
from pathlib import Path, PurePosixPath
from typing import Any

from monaco4d.errors import FormatError

MANIFEST_FORMAT = "monaco4d-manifest"
MANIFEST_VERSION = "1.0"
MANIFEST_FILE = "manifest.json"
META = "meta"
TEST_GT = "test-gt"
STATE_DIR = ".monaco4d"  # under a dataset root: hash lists, manifest copy, install records, downloads
HASH_DIR = f"{STATE_DIR}/hashes"
SHARD_SUFFIXES = (".tar", ".tar.gz", ".tgz", ".zip")  # pack writes tar; mirrors may host any of these

_NAME_RE = re.compile(r"^[A-Za-z0-9][A-Za-z0-9._-]*$")
_HEX64 = re.compile(r"^[0-9a-f]{64}$")


def shard_name(split: str, component: str, layer: str | None, modality: str | None, index: int) -> str:
    """``fairmont-v3-day/rgb-trackside-000``, ``.../test-gt-depth-drone-001``, ``.../meta-000``."""
    parts = [component] + ([layer] if layer and layer != component else []) + ([modality] if modality else [])
    return f"{split}/{'-'.join(parts)}-{index:03d}"


def hash_list_path(name: str) -> str:
    """Root-relative path of a shard's hash list."""
    return f"{HASH_DIR}/{name}.sha256"


def is_safe_relpath(path: str) -> bool:
    """A normalised, relative POSIX path without ``..``, as manifests and hash lists must hold."""
    if not path or path.startswith("/") or "\\" in path or "\x00" in path:
        return False
    parts = path.split("/")
    return all(p not in ("", ".", "..") for p in parts) and PurePosixPath(path).as_posix() == path


# ------------------------------------------------------------------------------- hash lists


def format_hash_list(entries: dict[str, str]) -> bytes:
    """``sha256sum``-compatible text: ``<hex>  <path>`` per line, sorted by path."""
    return "".join(f"{entries[p]}  {p}\n" for p in sorted(entries)).encode("utf-8")


def parse_hash_list(source: str | Path, data: bytes) -> dict[str, str]:
    """Inverse of :func:`format_hash_list`; raises ``FormatError(source, "line N: problem")``."""
    out: dict[str, str] = {}
    try:
        text = data.decode("utf-8")
    except UnicodeDecodeError:
        raise FormatError(source, "hash list is not UTF-8") from None
    for n, line in enumerate(text.splitlines(), 1):
        if not line.strip():
            continue
        digest, sep, path = line.partition("  ")
        if not sep or not _HEX64.match(digest):
            raise FormatError(source, f"line {n}: expected '<sha256>  <path>'")
        if not is_safe_relpath(path):
            raise FormatError(source, f"line {n}: unsafe path {path!r}")
        if path in out:
            raise FormatError(source, f"line {n}: duplicate path {path!r}")
        out[path] = digest
    return out


def sha256_file(path: Path, chunk: int = 1 << 20) -> str:
    h = hashlib.sha256()
    with open(path, "rb") as fh:
        while block := fh.read(chunk):
            h.update(block)
    return h.hexdigest()


# ------------------------------------------------------------------------------- manifest model


@dataclass
class Shard:
    name: str
    path: str  # relative to the mirror's base URL / the dist directory
    bytes: int
    sha256: str
    split: str
    component: str  # "meta", a layer name, or "test-gt"
    layer: str | None
    modality: str | None
    files: int
    contents: dict = field(default_factory=dict)

    @property
    def hash_list(self) -> str:
        return hash_list_path(self.name)

    def to_json(self) -> dict:
        return {"name": self.name, "path": self.path, "bytes": self.bytes, "sha256": self.sha256,
                "split": self.split, "component": self.component, "layer": self.layer,
                "modality": self.modality, "files": self.files, "contents": self.contents}


@dataclass
class Manifest:
    splits: dict[str, dict]
    shards: list[Shard]
    dataset_format_version: str = "1.0"
    test_gt: str = "included"
    version: str = MANIFEST_VERSION
    created_by: str = ""

    def to_json(self) -> dict:
        return {"format": MANIFEST_FORMAT, "version": self.version,
                "dataset_format_version": self.dataset_format_version, "created_by": self.created_by,
                "test_gt": self.test_gt, "splits": self.splits, "shards": [s.to_json() for s in self.shards]}

    def shards_of(self, split: str) -> list[Shard]:
        return [s for s in self.shards if s.split == split]


def _req(source: str, obj: dict, key: str, kind: type | tuple[type, ...], where: str) -> Any:
    if key not in obj:
        raise FormatError(source, f"{where}{key}: missing required field")
    value = obj[key]
    kinds = kind if isinstance(kind, tuple) else (kind,)
    if isinstance(value, bool) or not isinstance(value, kinds):
        raise FormatError(source, f"{where}{key}: expected {'/'.join(k.__name__ for k in kinds)}")
    return value


def parse_manifest(source: str | Path, obj: Any) -> Manifest:
    """Validate a decoded ``manifest.json``; every problem names ``source`` and the field.

    A manifest comes from a mirror, so it is untrusted: names and paths must be plain relative
    paths (no ``..``), sizes non-negative, digests 64 lowercase hex digits.
    """
    source = str(source)
    if not isinstance(obj, dict):
        raise FormatError(source, "expected a JSON object")
    fmt = obj.get("format")
    if fmt != MANIFEST_FORMAT:
        raise FormatError(source, f"format: expected {MANIFEST_FORMAT!r}, got {fmt!r}")
    version = _req(source, obj, "version", str, "")
    if version.split(".")[0] != MANIFEST_VERSION.split(".")[0]:
        raise FormatError(source, f"version: unsupported manifest version {version} (this toolkit reads 1.x)")
    dfv = _req(source, obj, "dataset_format_version", str, "")
    if dfv.split(".")[0] != "1":
        raise FormatError(source, f"dataset_format_version: unsupported dataset format {dfv}")
    splits = _req(source, obj, "splits", dict, "")
    for name, info in splits.items():
        if not _NAME_RE.match(name):
            raise FormatError(source, f"splits: invalid split name {name!r}")
        if not isinstance(info, dict):
            raise FormatError(source, f"splits.{name}: expected a JSON object")
    shards = []
    seen: set[str] = set()
    for i, raw in enumerate(_req(source, obj, "shards", list, "")):
        where = f"shards[{i}]."
        if not isinstance(raw, dict):
            raise FormatError(source, f"shards[{i}]: expected a JSON object")
        s = Shard(
            name=_req(source, raw, "name", str, where),
            path=_req(source, raw, "path", str, where),
            bytes=_req(source, raw, "bytes", int, where),
            sha256=_req(source, raw, "sha256", str, where),
            split=_req(source, raw, "split", str, where),
            component=_req(source, raw, "component", str, where),
            layer=raw.get("layer"),
            modality=raw.get("modality"),
            files=_req(source, raw, "files", int, where),
            contents=raw.get("contents") or {},
        )
        if not is_safe_relpath(s.name) or not is_safe_relpath(s.path) or not s.path.endswith(SHARD_SUFFIXES):
            raise FormatError(source, f"{where}path: unsafe or unsupported shard name/path {s.path!r}")
        if s.name in seen:
            raise FormatError(source, f"{where}name: duplicate shard {s.name!r}")
        seen.add(s.name)
        if s.split not in splits:
            raise FormatError(source, f"{where}split: {s.split!r} is not listed in splits")
        if not s.name.startswith(s.split + "/"):
            raise FormatError(source, f"{where}name: {s.name!r} does not belong to split {s.split!r}")
        if s.bytes < 0 or s.files < 0:
            raise FormatError(source, f"{where}bytes: must be non-negative")
        if not _HEX64.match(s.sha256):
            raise FormatError(source, f"{where}sha256: expected 64 lowercase hex digits")
        for key in ("layer", "modality"):
            v = getattr(s, key)
            if v is not None and (not isinstance(v, str) or not _NAME_RE.match(v)):
                raise FormatError(source, f"{where}{key}: expected a name or null")
        shards.append(s)
    return Manifest(splits=splits, shards=shards, dataset_format_version=dfv,
                    test_gt=str(obj.get("test_gt", "included")), version=version,
                    created_by=str(obj.get("created_by", "")))
