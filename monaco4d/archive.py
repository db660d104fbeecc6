"""Safe extraction of untrusted ``.tar``, ``.tar.gz``/``.tgz`` and ``.zip`` archives.

One implementation shared by ``monaco4d download`` (dataset shards from mirrors) and the
leaderboard (uploaded submissions). It never calls ``extractall`` (tarfile's extraction filters have
had bypasses); instead it iterates members and writes each one itself:

- only regular files and directories are accepted; symlinks, hard links, device files, FIFOs and
  anything else are rejected;
- every member path is checked: no absolute paths, drive letters, backslashes, NUL bytes or ``..``
  components; the normalised target must stay inside ``dest`` (checked again on the resolved path);
- member count, per-member size, total size and compression ratio are capped (zip: per member from
  the central directory; gzip: the decompressed stream against the compressed bytes read so far,
  checked while inflating, so a gzip bomb stops after a few MiB); sizes are counted on the bytes
  actually written, not only on what the headers claim;
- member names longer than the file system allows (a component over 255 bytes, a path over
  1024 bytes) are rejected as the archive's problem, never attempted;
- encrypted zip entries are rejected;
- files are created with ``O_EXCL | O_NOFOLLOW`` (an existing file or a planted symlink is never
  followed or overwritten), parent directories are created one component at a time and must be
  real directories.

On any failure -- unsafe member, corrupt archive, full disk, interrupt -- everything this call
created is removed again (files, then the directories it made, then ``dest`` if it made it), so
nothing partial remains, and one :class:`UnsafeArchiveError` (or :class:`ArchiveWriteError` for
local I/O failures) with a one-line message naming the archive, the member and the problem is raised.
"""

from __future__ import annotations

import contextlib
import errno
import gzip
import hashlib
import math
import os
import stat
import tarfile
import zipfile
import zlib
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path, PurePosixPath
from typing import BinaryIO

from monaco4d.errors import Monaco4DError

_CHUNK = 1 << 20
# Below this uncompressed size the zip ratio test is skipped: a tiny file cannot be a bomb, and
# small all-zero files legitimately compress by factors of hundreds.
_RATIO_MIN_BYTES = 64 << 10
# A gzip stream (tar headers and padding included) is ratio-checked once this much is inflated.
_STREAM_RATIO_MIN_BYTES = 1 << 20
# NAME_MAX of the common Linux file systems; a relative member path longer than _MAX_PATH_BYTES is
# refused too (dest itself needs room below PATH_MAX = 4096).
_MAX_NAME_BYTES = 255
_MAX_PATH_BYTES = 1024


@dataclass(frozen=True)
class ArchiveLimits:
    """Caps applied while extracting. Defaults fit dataset shards (up to a few GB)."""

    max_members: int = 200_000
    max_member_bytes: int = 8 << 30
    max_total_bytes: int = 64 << 30
    max_ratio: float = 200.0  # zip: uncompressed / compressed size per member
    # gzip (.tar.gz): inflated stream bytes / compressed bytes read; None = not checked (dataset shards,
    # whose sizes the download manifest bounds already)
    max_gzip_ratio: float | None = None


class UnsafeArchiveError(Monaco4DError):
    """The archive is unsafe or corrupt. ``str()`` is ``"archive: member: problem"`` on one line."""

    def __init__(self, archive: str | Path, member: str | None, problem: str):
        self.archive, self.member, self.problem = str(archive), member, problem
        where = f"{self.archive}: {_printable(member)}" if member is not None else self.archive
        super().__init__(f"{where}: {problem}")


class ArchiveWriteError(Monaco4DError):
    """Writing the extracted content failed locally (disk full, permissions). ``errno`` is kept."""

    def __init__(self, path: str | Path, err: OSError):
        self.path, self.errno = str(path), err.errno
        reason = "disk full (no space left on device)" if err.errno == errno.ENOSPC else (err.strerror or str(err))
        super().__init__(f"{self.path}: cannot write: {reason}")


def _printable(name: str | None) -> str:
    """Escape control characters so a hostile member name cannot break the one-line message."""
    if name is None:
        return ""
    return "".join(c if c.isprintable() else repr(c)[1:-1] for c in name)


@dataclass
class _Member:
    """What both archive kinds reduce to before anything is written."""

    name: str
    kind: str  # "file" or "dir"
    size: int  # declared uncompressed size (0 for directories)


def check_member_path(name: str) -> PurePosixPath:
    """Normalise an archive member name into a safe relative path or raise ``ValueError(problem)``.

    ``"./a//b/"`` -> ``a/b``. Rejects empty names, absolute paths, Windows drive letters and
    backslashes, NUL bytes and any ``..`` component.
    """
    if not name:
        raise ValueError("empty member name")
    if "\x00" in name:
        raise ValueError("NUL byte in member name")
    if "\\" in name:
        raise ValueError("backslash in member name (Windows path?)")
    if name.startswith("/"):
        raise ValueError("absolute path")
    parts = [p for p in name.split("/") if p not in ("", ".")]
    if not parts:
        raise ValueError("member name has no path components")
    if len(parts[0]) >= 2 and parts[0][1] == ":":
        raise ValueError("absolute path (drive letter)")
    if any(p == ".." for p in parts):
        raise ValueError("path contains '..'")
    longest = max(len(os.fsencode(p)) for p in parts)
    if longest > _MAX_NAME_BYTES:
        raise ValueError(f"name component too long ({longest} bytes > {_MAX_NAME_BYTES})")
    total = len(os.fsencode("/".join(parts)))
    if total > _MAX_PATH_BYTES:
        raise ValueError(f"member path too long ({total} bytes > {_MAX_PATH_BYTES})")
    return PurePosixPath(*parts)


def _sniff(archive: Path) -> str:
    """``"zip"``, ``"tar"`` or ``"tar.gz"`` by content (suffixes of uploads cannot be trusted)."""
    try:
        with open(archive, "rb") as fh:
            head = fh.read(512)
    except OSError as err:
        raise UnsafeArchiveError(archive, None, f"cannot read: {err.strerror or err}") from None
    if head[:4] in (b"PK\x03\x04", b"PK\x05\x06"):
        return "zip"
    if head[:2] == b"\x1f\x8b":
        return "tar.gz"
    if len(head) >= 262 and head[257:262] == b"ustar":
        return "tar"
    raise UnsafeArchiveError(archive, None, "not a .tar, .tar.gz or .zip archive")


class _Writer:
    """Creates files and directories under ``dest`` and remembers them, so a failure can undo all."""

    def __init__(self, archive: Path, dest: Path, limits: ArchiveLimits, allowed_suffixes: set[str] | None,
                 digests: dict[str, str] | None = None):
        self.archive, self.limits, self.digests = archive, limits, digests
        self.allowed = None if allowed_suffixes is None else {s.lower() for s in allowed_suffixes}
        self.dest = Path(os.path.abspath(dest))
        self.files: list[Path] = []
        self.dirs: list[Path] = []  # created by us, in creation order
        self.seen: set[PurePosixPath] = set()
        self.count = 0
        self.total = 0
        self.real_dest = self.dest

    def start(self) -> None:
        if self.dest.exists() or self.dest.is_symlink():
            if self.dest.is_symlink() or not self.dest.is_dir():
                raise UnsafeArchiveError(self.archive, None, f"destination {self.dest} is not a directory")
        else:
            self._mkdirs_from_root(self.dest)
        self.real_dest = Path(os.path.realpath(self.dest))

    def _mkdirs_from_root(self, path: Path) -> None:
        missing = []
        p = path
        while not p.exists():
            missing.append(p)
            p = p.parent
        for d in reversed(missing):
            try:
                d.mkdir()
            except FileExistsError:
                if not d.is_dir() or d.is_symlink():
                    raise UnsafeArchiveError(self.archive, None, f"destination {d} is not a directory") from None
                continue  # created concurrently by someone else: theirs, never ours to remove
            except OSError as err:
                raise ArchiveWriteError(d, err) from None
            self.dirs.append(d)

    def fail(self, member: str | None, problem: str) -> UnsafeArchiveError:
        return UnsafeArchiveError(self.archive, member, problem)

    def admit(self, m: _Member) -> PurePosixPath | None:
        """All checks that need no writing: count, path, type, size; returns the relative path.

        ``None`` for the archive's own root directory entry (``./``), which needs nothing written.
        """
        self.count += 1
        if self.count > self.limits.max_members:
            raise self.fail(m.name, f"too many members (more than {self.limits.max_members})")
        is_root_entry = m.name and not m.name.startswith("/") and set(m.name) <= {".", "/"} and ".." not in m.name
        if m.kind == "dir" and is_root_entry:
            return None
        try:
            rel = check_member_path(m.name)
        except ValueError as err:
            raise self.fail(m.name, str(err)) from None
        if rel in self.seen:
            raise self.fail(m.name, "duplicate member")
        self.seen.add(rel)
        if m.kind == "file":
            if self.allowed is not None and not any(rel.name.lower().endswith(s) for s in self.allowed):
                raise self.fail(m.name, f"file type not allowed (allowed: {', '.join(sorted(self.allowed))})")
            if m.size > self.limits.max_member_bytes:
                raise self.fail(m.name, f"member too large ({m.size} bytes > {self.limits.max_member_bytes})")
            if self.total + m.size > self.limits.max_total_bytes:
                raise self.fail(m.name, f"archive content too large (more than {self.limits.max_total_bytes} bytes)")
        return rel

    def _target(self, member: str, rel: PurePosixPath) -> Path:
        target = self.dest.joinpath(*rel.parts)
        # Defence in depth: the lexical checks already exclude escapes; this also catches a symlink
        # that was planted inside dest before we started.
        real_parent = Path(os.path.realpath(target.parent))
        if real_parent != self.real_dest and self.real_dest not in real_parent.parents:
            raise self.fail(member, "path escapes the destination directory")
        return target

    def _ensure_dir(self, member: str, rel_dir: PurePosixPath) -> None:
        cur = self.dest
        for part in rel_dir.parts:
            cur = cur / part
            try:
                st = os.lstat(cur)
            except FileNotFoundError:
                try:
                    os.mkdir(cur, 0o755)
                except OSError as err:
                    raise ArchiveWriteError(cur, err) from None
                self.dirs.append(cur)
                continue
            except OSError as err:
                raise ArchiveWriteError(cur, err) from None
            if not stat.S_ISDIR(st.st_mode):
                raise self.fail(member, f"path conflicts with an existing non-directory {cur.name!r}")

    def install(self, m: _Member, open_data) -> None:
        """Admit one member and create it; ``open_data()`` returns its data stream (files only)."""
        rel = self.admit(m)
        if m.kind == "dir":
            if rel is not None:
                self.make_dir(m.name, rel)
            return
        assert rel is not None
        with open_data() as src:
            self.write_file(m.name, rel, src, m.size)

    def make_dir(self, member: str, rel: PurePosixPath) -> None:
        self._ensure_dir(member, rel)
        self._target(member, rel)

    def write_file(self, member: str, rel: PurePosixPath, src: BinaryIO, declared: int) -> Path:
        self._ensure_dir(member, rel.parent)
        target = self._target(member, rel)
        flags = os.O_WRONLY | os.O_CREAT | os.O_EXCL | getattr(os, "O_NOFOLLOW", 0) | getattr(os, "O_BINARY", 0)
        try:
            fd = os.open(target, flags, 0o644)
        except FileExistsError:
            raise self.fail(member, "target already exists in the destination") from None
        except OSError as err:
            raise ArchiveWriteError(target, err) from None
        self.files.append(target)  # before writing: a failure mid-write must still remove it
        written = 0
        cap = min(self.limits.max_member_bytes, self.limits.max_total_bytes - self.total)
        sha = hashlib.sha256() if self.digests is not None else None
        with os.fdopen(fd, "wb") as out:
            while True:
                try:
                    chunk = src.read(_CHUNK)
                except (zipfile.BadZipFile, zlib.error, tarfile.TarError, EOFError) as err:
                    raise self.fail(member, f"corrupt data: {err}") from None
                if not chunk:
                    break
                written += len(chunk)
                if written > cap or written > declared:
                    raise self.fail(member, f"member data exceeds its declared size ({declared} bytes) or the limits")
                try:
                    out.write(chunk)
                except OSError as err:
                    raise ArchiveWriteError(target, err) from None
                if sha is not None:
                    sha.update(chunk)
            try:
                out.flush()
            except OSError as err:
                raise ArchiveWriteError(target, err) from None
        if written != declared:
            raise self.fail(member, f"truncated member ({written} of {declared} bytes)")
        self.total += written
        if sha is not None and self.digests is not None:
            self.digests[rel.as_posix()] = sha.hexdigest()
        return target

    def rollback(self) -> None:
        for f in reversed(self.files):
            try:
                os.unlink(f)
            except OSError:
                pass
        for d in reversed(self.dirs):
            try:
                os.rmdir(d)
            except OSError:
                pass  # not empty: something else owns content there; never delete it


class _InflationGuard:
    """The inflated side of a gzip stream, as tarfile reads it, failing fast when it outgrows its input.

    Every read (tarfile's own header, GNU long-name and pax reads included, and forward seeks, which
    inflate and discard) goes through here in chunks of at most 1 MiB; after each chunk the total
    inflated so far is compared with the compressed bytes consumed (``ratio``) and with an absolute
    ceiling (``ceiling``), so a bomb is stopped after a few MiB of work rather than after gigabytes.
    """

    def __init__(self, archive: Path, raw: BinaryIO, gz, ratio: float | None, ceiling: int):
        self.archive, self.raw, self.gz, self.ratio, self.ceiling = archive, raw, gz, ratio, ceiling
        self.pos = 0  # position in the inflated stream
        self.inflated = 0  # total bytes inflated (re-reads after a backward seek count again)

    def _check(self) -> None:
        consumed = max(self.raw.tell(), 1)
        if self.ratio is not None and self.inflated >= _STREAM_RATIO_MIN_BYTES \
                and self.inflated > self.ratio * consumed:
            raise UnsafeArchiveError(self.archive, None, f"compression ratio over {self.ratio:g} "
                                     f"({self.inflated} bytes from {consumed}; gzip bomb?)")
        if self.inflated > self.ceiling:
            raise UnsafeArchiveError(self.archive, None, f"archive content too large (the tar stream "
                                     f"inflates to more than {self.ceiling} bytes)")

    def read(self, n: int = -1) -> bytes:
        parts: list[bytes] = []
        want = math.inf if n is None or n < 0 else n
        while want > 0:
            chunk = self.gz.read(int(min(want, _CHUNK)))
            if not chunk:
                break
            parts.append(chunk)
            self.pos += len(chunk)
            self.inflated += len(chunk)
            want -= len(chunk)
            self._check()
        return b"".join(parts)

    def seek(self, offset: int, whence: int = 0) -> int:
        target = {0: offset, 1: self.pos + offset}.get(whence)
        if target is not None and target >= self.pos:
            while self.pos < target and self.read(min(target - self.pos, _CHUNK)):
                pass
        else:  # backwards (rare): gzip rewinds and inflates again from the start
            self.pos = self.gz.seek(offset, whence)
        return self.pos

    def tell(self) -> int:
        return self.pos


def _tar_members(archive: Path, tf: tarfile.TarFile, w: _Writer) -> Iterator[tuple[_Member, tarfile.TarInfo]]:
    for info in tf:
        if info.isdir():
            if info.size:  # tarfile would skip its "data" on the next header read: no work for nothing
                raise w.fail(info.name, f"directory member carries {info.size} bytes of data")
            kind = "dir"
        elif info.isreg():
            kind = "file"
        elif info.issym():
            raise w.fail(info.name, f"symbolic link (to {_printable(info.linkname)!r}) not allowed")
        elif info.islnk():
            raise w.fail(info.name, f"hard link (to {_printable(info.linkname)!r}) not allowed")
        elif info.ischr() or info.isblk():
            raise w.fail(info.name, "device file not allowed")
        elif info.isfifo():
            raise w.fail(info.name, "FIFO not allowed")
        else:
            raise w.fail(info.name, f"unsupported member type {info.type!r}")
        yield _Member(info.name, kind, info.size if kind == "file" else 0), info


def _extract_tar(archive: Path, w: _Writer, compressed: bool) -> None:
    # Members are handled as iteration reaches them (one forward pass). Seekable mode rather than
    # stream mode ("r|"): same order of reads, but member data is read in large blocks (3x faster).
    try:
        with contextlib.ExitStack() as stack:
            if compressed:
                raw = stack.enter_context(open(archive, "rb"))
                gz = stack.enter_context(gzip.GzipFile(fileobj=raw, mode="rb"))
                # headers, padding and pax records on top of the allowed content
                ceiling = w.limits.max_total_bytes + 4096 * (w.limits.max_members + 1) + (1 << 20)
                src = _InflationGuard(archive, raw, gz, w.limits.max_gzip_ratio, ceiling)
                tf = stack.enter_context(tarfile.open(fileobj=src, mode="r:"))
            else:
                tf = stack.enter_context(tarfile.open(archive, mode="r:"))
            for m, info in _tar_members(archive, tf, w):

                def open_data(m=m, info=info):
                    src = tf.extractfile(info)
                    if src is None:
                        raise w.fail(m.name, "cannot read member data")
                    return src

                w.install(m, open_data)
    except (tarfile.TarError, EOFError, zlib.error) as err:
        raise w.fail(None, f"corrupt tar archive: {err}") from None
    except OSError as err:
        # gzip raises BadGzipFile (an OSError) on corrupt compressed data
        raise w.fail(None, f"corrupt archive: {err}") from None


def _extract_zip(archive: Path, w: _Writer) -> None:
    try:
        zf = zipfile.ZipFile(archive)
    except (zipfile.BadZipFile, zlib.error, OSError, EOFError, ValueError) as err:
        raise w.fail(None, f"corrupt zip archive: {err}") from None
    with zf:
        infos = zf.infolist()
        # Everything the central directory tells is checked before the first byte is written.
        if len(infos) > w.limits.max_members:
            raise w.fail(None, f"too many members ({len(infos)} > {w.limits.max_members})")
        plan: list[tuple[_Member, zipfile.ZipInfo]] = []
        for info in infos:
            name = info.orig_filename
            if "\x00" in name:
                raise w.fail(name, "NUL byte in member name")
            if not info.filename:  # zipfile's is_dir() would raise IndexError on it
                raise w.fail(None, "member with an empty name")
            if info.flag_bits & 0x1:
                raise w.fail(name, "encrypted entry not allowed")
            mode = (info.external_attr >> 16) & 0xFFFF
            if info.is_dir():
                kind = "dir"
            elif stat.S_ISLNK(mode):
                raise w.fail(name, "symbolic link not allowed")
            elif stat.S_ISCHR(mode) or stat.S_ISBLK(mode):
                raise w.fail(name, "device file not allowed")
            elif stat.S_ISFIFO(mode) or stat.S_ISSOCK(mode):
                raise w.fail(name, "FIFO or socket not allowed")
            elif mode and not stat.S_ISREG(mode) and stat.S_IFMT(mode):
                raise w.fail(name, f"unsupported member type (mode {oct(mode)})")
            else:
                kind = "file"
            if kind == "file" and info.file_size >= _RATIO_MIN_BYTES:
                ratio = info.file_size / max(info.compress_size, 1)
                if ratio > w.limits.max_ratio:
                    raise w.fail(name, f"compression ratio {ratio:.0f} exceeds {w.limits.max_ratio:g} (zip bomb?)")
            plan.append((_Member(info.filename, kind, info.file_size if kind == "file" else 0), info))
        declared_total = sum(m.size for m, _ in plan)
        if declared_total > w.limits.max_total_bytes:
            raise w.fail(None, f"archive content too large ({declared_total} bytes > {w.limits.max_total_bytes})")
        for m, info in plan:

            def open_data(m=m, info=info):
                try:
                    return zf.open(info)
                except (zipfile.BadZipFile, zlib.error, NotImplementedError, RuntimeError, EOFError) as err:
                    raise w.fail(m.name, f"cannot read member: {err}") from None

            w.install(m, open_data)


def safe_extract(
    archive: Path,
    dest: Path,
    limits: ArchiveLimits = ArchiveLimits(),
    allowed_suffixes: set[str] | None = None,
    digests: dict[str, str] | None = None,
) -> list[Path]:
    """Extract ``archive`` (.tar, .tar.gz/.tgz or .zip, detected by content) into ``dest``.

    Returns the paths of the regular files written, in archive order. ``allowed_suffixes`` (e.g.
    ``{".png", ".json"}``, case-insensitive) restricts the accepted file names. ``dest`` is created
    if missing; existing files in it are never overwritten. Pass a dict as ``digests`` to receive
    ``{relative POSIX path: sha256 hex}`` of every file, computed while writing (no second read).
    Raises :class:`UnsafeArchiveError` or :class:`ArchiveWriteError`; on any failure nothing this
    call wrote remains.
    """
    archive = Path(archive)
    kind = _sniff(archive)
    w = _Writer(archive, Path(dest), limits, allowed_suffixes, digests)
    try:
        w.start()
        if kind == "zip":
            _extract_zip(archive, w)
        else:
            _extract_tar(archive, w, compressed=kind == "tar.gz")
    except BaseException:
        w.rollback()
        raise
    return list(w.files)
