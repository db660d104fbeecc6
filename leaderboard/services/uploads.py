"""Upload staging: stream the multipart ``file`` field to disk while hashing, then extract safely.

FastAPI's form parsing has no file-size cap, so the upload route reads the raw body itself (the
route's ``max_body_size`` caps the whole request -> 413) and feeds python-multipart's streaming
parser; file bytes go straight to a temporary file in the uploads directory, hashed on the way.
"""

from __future__ import annotations

import errno
import functools
import hashlib
import json
import logging
import math
import os
import re
import secrets
import shutil
import time
import unicodedata
from collections.abc import AsyncIterator
from dataclasses import dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING

import anyio
from python_multipart.multipart import MultipartParser, parse_options_header

from leaderboard.config import Settings
from monaco4d.errors import Monaco4DError

if TYPE_CHECKING:
    from monaco4d.archive import ArchiveLimits

log = logging.getLogger("leaderboard.uploads")
FIELD = "file"
MAX_OTHER_FIELD_BYTES = 64 * 1024
ALLOWED_SUFFIXES = {".png", ".json"}
# submission.json is a few hundred bytes; a bound on size and nesting keeps json (recursive) safe
MAX_SUBMISSION_JSON_BYTES = 1 << 20
MAX_JSON_DEPTH = 32
# bidirectional-text controls: stripped from stored strings (a method name cannot reorder the page)
BIDI_CONTROLS = frozenset("\u061c\u200e\u200f\u202a\u202b\u202c\u202d\u202e\u2066\u2067\u2068\u2069")
_JSON_STRING = re.compile(r'"(?:[^"\\\x00-\x1f]|\\.)*"')
_NOT_BRACKET = re.compile(r"[^\[\]{}]+")
# PNG slack per frame on top of W*H*3 raw bytes + one filter byte per row (+1 %): ancillary chunks;
# the total gets a further allowance for submission.json
FRAME_SLACK_BYTES = 64 << 10
TOTAL_SLACK_BYTES = 2 << 20


class UploadError(Exception):
    def __init__(self, status: int, detail: str):
        self.status, self.detail = status, detail
        super().__init__(detail)


@dataclass
class Staged:
    path: Path
    sha256: str
    size: int
    filename: str
    fields: dict[str, str] = field(default_factory=dict)

    def discard(self) -> None:
        self.path.unlink(missing_ok=True)


class _Collector:
    """python-multipart callbacks -> (current part name, pending file bytes)."""

    def __init__(self) -> None:
        self.header_field = b""
        self.header_value = b""
        self.headers: dict[bytes, bytes] = {}
        self.name: str | None = None
        self.filename = ""
        self.pending: list[bytes] = []
        self.file_parts = 0
        self.file_done = False
        self.other: dict[str, bytearray] = {}
        self.ended = False

    def on_part_begin(self) -> None:
        self.headers, self.name = {}, None

    def on_header_field(self, data: bytes, start: int, end: int) -> None:
        self.header_field += data[start:end]

    def on_header_value(self, data: bytes, start: int, end: int) -> None:
        self.header_value += data[start:end]

    def on_header_end(self) -> None:
        self.headers[self.header_field.lower()] = self.header_value
        self.header_field, self.header_value = b"", b""

    def on_headers_finished(self) -> None:
        _, opts = parse_options_header(self.headers.get(b"content-disposition", b""))
        self.name = opts.get(b"name", b"").decode("utf-8", "replace")
        self.filename = opts.get(b"filename", b"").decode("utf-8", "replace") if self.name == FIELD else self.filename
        if self.name == FIELD:
            self.file_parts += 1
            if self.file_parts > 1:
                raise UploadError(422, "more than one 'file' field")
        else:
            self.other.setdefault(self.name, bytearray())

    def on_part_data(self, data: bytes, start: int, end: int) -> None:
        if self.name == FIELD:
            self.pending.append(bytes(data[start:end]))
        elif self.name is not None:
            buf = self.other[self.name]
            buf += data[start:end]
            if len(buf) > MAX_OTHER_FIELD_BYTES:
                raise UploadError(413, f"form field {self.name!r} is too large")

    def on_part_end(self) -> None:
        if self.name == FIELD:
            self.file_done = True

    def on_end(self) -> None:
        self.ended = True


async def stage_multipart(content_type: str | None, body: AsyncIterator[bytes], uploads_dir: Path, *,
                          idle_timeout_s: float | None = None, max_seconds: float | None = None) -> Staged:
    """Stream the request body into ``uploads_dir/.incoming-*``; returns path, sha256 and size.

    UploadError(408) when no body bytes arrive for ``idle_timeout_s`` or the whole body has not
    arrived ``max_seconds`` after the call (None: no limit); the partial file is deleted.
    """
    ctype, opts = parse_options_header(content_type or "")
    if ctype != b"multipart/form-data" or not opts.get(b"boundary"):
        raise UploadError(415, "expected a multipart/form-data body with the archive in field 'file'")
    col = _Collector()
    try:
        parser = MultipartParser(opts[b"boundary"], callbacks=_bound(col))
    except Exception as err:
        raise UploadError(400, f"malformed multipart boundary: {err}") from None
    uploads_dir.mkdir(parents=True, exist_ok=True)
    path = uploads_dir / f".incoming-{secrets.token_hex(8)}"
    digest, size = hashlib.sha256(), 0
    fh = await anyio.to_thread.run_sync(open, path, "xb")
    chunks = _timed(body, idle_timeout_s, max_seconds)
    try:
        async for chunk in chunks:
            try:
                parser.write(chunk)
            except UploadError:
                raise
            except Exception as err:  # python-multipart's parse errors
                raise UploadError(400, f"malformed multipart body: {err}") from None
            if col.pending:
                data = b"".join(col.pending)
                col.pending.clear()
                digest.update(data)
                size += len(data)
                await anyio.to_thread.run_sync(fh.write, data)
        try:
            parser.finalize()
        except Exception as err:
            raise UploadError(400, f"malformed multipart body: {err}") from None
        await anyio.to_thread.run_sync(fh.close)
        if not col.file_parts or not col.file_done:
            raise UploadError(422, "multipart field 'file' is missing or incomplete")
        if size == 0:
            raise UploadError(422, "the uploaded file is empty")
        fields = {k: v.decode("utf-8", "replace") for k, v in col.other.items()}
        return Staged(path, digest.hexdigest(), size, safe_filename(col.filename), fields)
    except BaseException:
        fh.close()
        path.unlink(missing_ok=True)
        raise
    finally:
        await chunks.aclose()


async def _timed(body: AsyncIterator[bytes], idle_s: float | None, total_s: float | None) -> AsyncIterator[bytes]:
    """``body``'s chunks; UploadError(408) when the next one takes longer than ``idle_s`` or the
    stream is not done within ``total_s`` of the first call (a stalled or trickling client would
    otherwise hold its request, a coroutine and a temp file forever)."""
    deadline = None if total_s is None else time.monotonic() + total_s
    it = aiter(body)
    while True:
        remaining = None if deadline is None else deadline - time.monotonic()
        wait = min(w for w in (idle_s, remaining, math.inf) if w is not None)
        try:
            with anyio.fail_after(max(wait, 0.0)):
                chunk = await anext(it)
        except StopAsyncIteration:
            return
        except TimeoutError:
            if remaining is not None and (idle_s is None or remaining <= idle_s):
                raise UploadError(408, f"upload too slow: the whole body must arrive within {total_s:g} s") from None
            raise UploadError(408, f"upload stalled: no data for {idle_s:g} s") from None
        yield chunk


def _bound(col: _Collector) -> dict:
    names = ["on_part_begin", "on_part_data", "on_part_end", "on_header_field", "on_header_value",
             "on_header_end", "on_headers_finished", "on_end"]
    return {n: getattr(col, n) for n in names}


def archive_limits(settings: Settings, need: RenderBudget | None = None, budget_left: int | None = None):
    """The extraction caps: the settings', tightened to what the phase's test views can need
    (``need``) and to what is left of the team's disk budget (``budget_left``)."""
    from monaco4d.archive import ArchiveLimits

    members, member_bytes, total = (settings.archive_max_members, settings.archive_max_member_bytes,
                                    settings.archive_max_total_bytes)
    if need is not None:
        members, member_bytes, total = (min(members, need.members), min(member_bytes, need.member_bytes),
                                        min(total, need.total_bytes))
    if budget_left is not None:
        total = max(0, min(total, budget_left))
    return ArchiveLimits(max_members=members, max_member_bytes=member_bytes, max_total_bytes=total,
                         max_ratio=settings.archive_max_ratio, max_gzip_ratio=settings.archive_max_ratio)


@dataclass(frozen=True)
class RenderBudget:
    """What a complete submission of a phase can occupy: one 8-bit RGB PNG per (test view, frame)."""

    frames: int
    members: int  # files + directories + submission.json, with slack
    member_bytes: int  # the largest frame's bound (or submission.json's)
    total_bytes: int

    @staticmethod
    def for_frames(sizes: list[tuple[int, int, int]], dirs: int) -> RenderBudget:
        """``sizes``: (width, height, frames) per test view; ``dirs``: sequence + view directories."""
        # raw RGB rows + filter bytes, +1 % for chunk / stored-block framing (8 KiB IDAT chunks: 0.15 %)
        frame_bytes = [(w * h * 3 + h) * 101 // 100 + FRAME_SLACK_BYTES for w, h, _ in sizes]
        total = sum(b * n for b, (_, _, n) in zip(frame_bytes, sizes, strict=True)) + TOTAL_SLACK_BYTES
        frames = sum(n for _, _, n in sizes)
        return RenderBudget(frames, frames + dirs + 64, max([MAX_SUBMISSION_JSON_BYTES, *frame_bytes]), total)


@functools.lru_cache(maxsize=64)
def render_budget(gt_root: Path, sequences: tuple[str, ...]) -> RenderBudget | None:
    """The phase's bound from its test cameras (``cameras.json``: sizes and frame ranges, no pixels);
    None when the GT metadata is not readable here (a web host without the GT: settings caps apply)."""
    from monaco4d.schema import load_cameras, load_sequence_meta

    sizes: list[tuple[int, int, int]] = []
    dirs = 1
    try:
        for seq in sequences:
            seq_dir = Path(gt_root) / seq
            tests = [c for c in load_cameras(seq_dir, load_sequence_meta(seq_dir)) if c.split == "test"]
            sizes += [(c.width, c.height, c.last - c.first + 1) for c in tests]
            dirs += 1 + len(tests)
    except (OSError, ValueError, Monaco4DError):
        return None
    return RenderBudget.for_frames(sizes, dirs) if sizes else None


def safe_filename(name: str) -> str:
    """The client's file name as stored and shown: base name, at most 255 characters, control,
    surrogate and bidi characters replaced by ``_``."""
    base = os.path.basename(name.replace("\\", "/"))[:255]
    return "".join("_" if unicodedata.category(c) in ("Cc", "Cs") or c in BIDI_CONTROLS else c for c in base)


def clean_text(value: str, where: str, *, single_line: bool = True) -> str:
    """``value`` with bidi controls removed; UploadError(422) for control characters (tab, newline
    and CR allowed unless ``single_line``) and lone surrogates, which no database column stores
    alike (PostgreSQL refuses NUL)."""
    for ch in value:
        cat = unicodedata.category(ch)
        if cat == "Cs" or (cat == "Cc" and (single_line or ch not in "\t\n\r")):
            raise UploadError(422, f"{where}: contains the control character U+{ord(ch):04X}")
    return "".join(ch for ch in value if ch not in BIDI_CONTROLS)


def _clean_json(obj, where: str):
    """Every string (keys included) of a parsed JSON value through :func:`clean_text`."""
    if isinstance(obj, str):
        return clean_text(obj, where, single_line=False)
    if isinstance(obj, list):
        return [_clean_json(v, f"{where}[{i}]") for i, v in enumerate(obj)]
    if isinstance(obj, dict):
        return {clean_text(k, f"{where}: key"): _clean_json(v, f"{where}.{k[:40]}") for k, v in obj.items()}
    return obj


def json_depth(text: str) -> int:
    """Deepest bracket nesting of a JSON text (strings masked first), without parsing it."""
    import numpy as np

    brackets = _NOT_BRACKET.sub("", _JSON_STRING.sub('""', text)).encode()
    if not brackets:
        return 0
    b = np.frombuffer(brackets, np.uint8)
    steps = np.where((b == ord("[")) | (b == ord("{")), 1, -1)
    return int(np.cumsum(steps).max())


def sniff_kind(path: Path) -> str:
    with open(path, "rb") as fh:
        head = fh.read(4)
    return "zip" if head.startswith(b"PK") else ("tar.gz" if head.startswith(b"\x1f\x8b") else "tar")


def extract_submission(archive: Path, sub_id: str, settings: Settings, display_name: str,
                       limits: ArchiveLimits | None = None) -> Path:
    """Safely extract into the sandbox ``<data>/submissions/<sub_id>``; returns that directory.

    An archive holding one top-level folder with ``submission.json`` in it is unwrapped. ``limits``
    (default: :func:`archive_limits` of the settings) caps the extraction. Raises UploadError(422) for
    unsafe or corrupt archives, UploadError(503) when the server cannot write (disk full: not the
    team's fault, nothing counted); nothing is left behind on failure.
    """
    from monaco4d.archive import ArchiveWriteError, UnsafeArchiveError, safe_extract

    sandbox = Path(settings.sandbox_dir)
    sandbox.mkdir(parents=True, exist_ok=True)
    staging = sandbox / f".x-{sub_id}"
    final = sandbox / sub_id
    try:
        safe_extract(archive, staging, limits=limits or archive_limits(settings), allowed_suffixes=ALLOWED_SUFFIXES)
    except UnsafeArchiveError as err:
        shutil.rmtree(staging, ignore_errors=True)
        # never echo server paths: name the upload as the client named it
        msg = str(err).replace(str(archive), display_name or "upload")
        raise UploadError(422, f"unsafe or unreadable archive: {msg}") from None
    except ArchiveWriteError as err:
        shutil.rmtree(staging, ignore_errors=True)
        log.warning("extracting upload %s failed locally: %s", sub_id, err)
        reason = "disk full" if err.errno == errno.ENOSPC else "storage error"
        raise UploadError(503, f"the server cannot store uploads right now ({reason}); nothing was counted, "
                               "please retry later") from None
    except BaseException:  # an unexpected failure (a bug) still leaves nothing extracted behind
        shutil.rmtree(staging, ignore_errors=True)
        raise
    root = staging
    if not (staging / "submission.json").exists():
        entries = list(staging.iterdir())
        if len(entries) == 1 and entries[0].is_dir() and (entries[0] / "submission.json").is_file():
            root = entries[0]
    os.replace(root, final)
    shutil.rmtree(staging, ignore_errors=True)
    return final


def read_method(sub_dir: Path) -> tuple[str, dict]:
    """(method name, {"method":..., "hardware":..., "sequences":...}) from submission.json.

    Tolerant of a missing or malformed file (the scorer's validation reports it to the team), but
    UploadError(422) for what must never reach the database or a recursive parser: a file over
    ``MAX_SUBMISSION_JSON_BYTES``, nesting deeper than ``MAX_JSON_DEPTH``, control characters or lone
    surrogates in a stored string. Bidi controls are stripped from every stored string.
    """
    path = sub_dir / "submission.json"
    try:
        size = path.stat().st_size
        if size > MAX_SUBMISSION_JSON_BYTES:
            raise UploadError(422, f"submission.json: too large ({size} bytes > {MAX_SUBMISSION_JSON_BYTES})")
        text = path.read_text(encoding="utf-8")
    except (OSError, ValueError):
        return "", {}
    depth = json_depth(text)
    if depth > MAX_JSON_DEPTH:
        raise UploadError(422, f"submission.json: nested {depth} levels deep (at most {MAX_JSON_DEPTH})")
    try:
        data = json.loads(text)
    except ValueError:
        return "", {}
    if not isinstance(data, dict):
        return "", {}
    keep = {k: _clean_json(data[k], f"submission.json: {k}") for k in ("method", "hardware", "sequences")
            if k in data}
    method = keep.get("method") if isinstance(keep.get("method"), dict) else {}
    name = method.get("name") if isinstance(method.get("name"), str) else ""
    return clean_text(name, "submission.json: method.name"), keep


def remove_stale_staging(settings: Settings, max_age_s: float = 3600.0) -> list[Path]:
    """Delete half-received uploads and half-extracted sandboxes left by a crashed server.

    Age-based, so it is safe while other servers sharing the data directory are mid-upload."""
    cutoff = time.time() - max_age_s
    removed: list[Path] = []
    for pattern, base in ((".incoming-*", Path(settings.uploads_dir)), (".x-*", Path(settings.sandbox_dir))):
        if not base.is_dir():
            continue
        for p in base.glob(pattern):
            try:
                if p.lstat().st_mtime < cutoff:
                    shutil.rmtree(p) if p.is_dir() and not p.is_symlink() else p.unlink()
                    removed.append(p)
            except OSError:
                pass
    return removed
