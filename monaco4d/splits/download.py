"""Download splits from mirrors (``monaco4d download``): resumable, verified, safely extracted.

Pipeline per shard (shards run in parallel on a thread pool sharing one httpx client):

1. *skip* if ``ROOT/.monaco4d/installed.json`` records this shard with the same sha256 and all
   its files are present with the recorded sizes;
2. *fetch* into ``ROOT/.monaco4d/downloads/<path>.part``, resuming with ``Range: bytes=N-`` from
   what an earlier, interrupted run left (the existing prefix is hashed locally, never refetched);
   a read gap longer than ``stall_timeout`` counts as a stall, and fewer than ``min_speed`` bytes per
   second over a window of ``stall_timeout`` seconds as too slow (curl's --speed-limit/--speed-time);
   transport errors, 5xx/429, stalls, too-slow transfers and truncated bodies are retried on the next
   mirror, with bounded rounds and exponential backoff, resuming from the bytes already received;
3. *verify* the sha256 over the whole file against the manifest; a mismatch deletes the part file
   (the next attempt starts from zero on another mirror); only a verified file is renamed
   (atomically) to its final name;
4. *extract* with :func:`monaco4d.archive.safe_extract` into a private staging directory, check the
   members against the shard's own hash list (set and sha256 of every file), then move the files
   into ROOT and record the shard as installed. A failing shard leaves nothing in ROOT;
5. *clean up*, after all shards, for each selected split none of whose shards failed: the paths
   an earlier release of a re-installed shard owned (its record and hash list) and the new one
   does not have (kept as ``obsolete`` in its record until then), and the shards recorded for the
   split that the manifest no longer lists (within the component/modality selection), with their
   records. Only paths an install record owns are deleted, never one another record owns.

After all shards, ``ROOT/monaco4d.json`` is rebuilt by merging the sequences already listed there
with the splits whose metadata is now installed, so several ``download`` runs into one root
compose. A disk that fills stops every transfer at once; the ``.part`` files stay for the resume.
"""

from __future__ import annotations

import errno
import fnmatch
import hashlib
import json
import os
import shutil
import stat
import threading
import time
from collections.abc import Callable, Iterable
from concurrent.futures import ThreadPoolExecutor, as_completed
from dataclasses import dataclass, field
from pathlib import Path

from monaco4d import __version__
from monaco4d.archive import ArchiveLimits, ArchiveWriteError, UnsafeArchiveError, safe_extract
from monaco4d.errors import FormatError, Monaco4DError
from monaco4d.schema import LAYERS, ROOT_INDEX, SEQUENCE_FILE, load_root_index, write_json
from monaco4d.splits.manifest import (
    HASH_DIR,
    MANIFEST_FILE,
    META,
    STATE_DIR,
    TEST_GT,
    Manifest,
    Shard,
    is_safe_relpath,
    parse_hash_list,
    parse_manifest,
    sha256_file,
)

ENV_MIRROR = "MONACO4D_MIRROR"
INSTALLED_FILE = "installed.json"
COMPONENTS = (META, *LAYERS, TEST_GT)


class DiskFullError(Monaco4DError):
    """No space left while writing into the dataset root; rerunning after freeing space resumes."""


class _Cancelled(Exception):
    pass


class _Transient(Exception):
    """A failure worth retrying on another mirror (transport, 5xx, stall, too slow, truncation, bad digest)."""


@dataclass
class DownloadOptions:
    workers: int = 4
    rounds: int = 3  # passes over the mirror list per shard before giving up
    backoff: float = 0.5  # seconds before the second round, doubled each further round
    max_backoff: float = 8.0
    stall_timeout: float = 30.0  # seconds without receiving a byte; also the window of the min_speed rule
    min_speed: int = 1024  # bytes per second, averaged over stall_timeout seconds; 0 disables
    connect_timeout: float = 10.0
    keep_archives: bool = False
    rehash_existing: bool = False  # skip installed shards only after re-hashing their files
    check_space: bool = True
    progress: bool = True


@dataclass
class DownloadReport:
    installed: list[str] = field(default_factory=list)
    skipped: list[str] = field(default_factory=list)
    failed: dict[str, str] = field(default_factory=dict)  # shard name -> one-line problem
    removed: list[str] = field(default_factory=list)  # recorded shards the release no longer lists, deleted
    files_removed: int = 0  # dataset files deleted because their shard's new release (or no release) has them
    fetched: dict[str, int] = field(default_factory=dict)  # shard name -> bytes received over HTTP
    retried: dict[str, list[str]] = field(default_factory=dict)  # shard name -> `url: problem` per failed attempt
    sequences: list[str] = field(default_factory=list)  # the root index after the run

    @property
    def bytes_fetched(self) -> int:
        return sum(self.fetched.values())


# ------------------------------------------------------------------------------- mirrors, manifest


def parse_mirrors(cli: Iterable[str] | None = None, env: str | None = None) -> list[str]:
    """Mirror base URLs: ``--mirror`` values first, then ``$MONACO4D_MIRROR`` (comma/space separated)."""
    env = os.environ.get(ENV_MIRROR, "") if env is None else env
    out: list[str] = []
    for raw in [*(cli or []), *env.replace(",", " ").split()]:
        url = raw.strip().rstrip("/")
        if not url:
            continue
        if not url.startswith(("http://", "https://")):
            raise Monaco4DError(f"{raw}: mirror must be an http:// or https:// URL")
        if url not in out:
            out.append(url)
    if not out:
        raise Monaco4DError(f"no mirror given: pass --mirror URL or set ${ENV_MIRROR}")
    return out


def make_client(opts: DownloadOptions):
    import httpx

    timeout = httpx.Timeout(connect=opts.connect_timeout, read=opts.stall_timeout, write=opts.stall_timeout,
                            pool=None)
    limits = httpx.Limits(max_connections=max(2, 2 * opts.workers), max_keepalive_connections=max(2, opts.workers))
    return httpx.Client(timeout=timeout, limits=limits, follow_redirects=True,
                        headers={"User-Agent": f"monaco4d/{__version__}", "Accept-Encoding": "identity"})


def _sleep_backoff(opts: DownloadOptions, round_index: int) -> None:
    if round_index > 0:
        time.sleep(min(opts.max_backoff, opts.backoff * 2 ** (round_index - 1)))


def fetch_manifest(client, mirrors: list[str], opts: DownloadOptions) -> tuple[Manifest, str]:
    """The manifest from the first mirror that answers with a valid one; returns (manifest, mirror)."""
    import httpx

    problems: list[str] = []
    for r in range(max(1, opts.rounds)):
        _sleep_backoff(opts, r)
        for mirror in mirrors:
            url = f"{mirror}/{MANIFEST_FILE}"
            try:
                resp = client.get(url)
                if resp.status_code != 200:
                    problems.append(f"{url}: HTTP {resp.status_code}")
                    continue
                return parse_manifest(url, json.loads(resp.content)), mirror
            except (httpx.HTTPError, httpx.InvalidURL) as err:
                problems.append(f"{url}: {_http_problem(err)}")
            except ValueError as err:  # JSON decode error
                problems.append(f"{url}: malformed JSON ({err})")
            except FormatError as err:
                problems.append(str(err))
    raise Monaco4DError(f"no mirror answered with a valid manifest ({'; '.join(problems[-len(mirrors):])})")


def _http_problem(err: Exception) -> str:
    import httpx

    if isinstance(err, httpx.TimeoutException):
        return f"stalled (no data for the timeout): {type(err).__name__}"
    if isinstance(err, httpx.ConnectError):
        return f"cannot connect: {err}"
    return f"{type(err).__name__}: {err}" if str(err) else type(err).__name__


# ------------------------------------------------------------------------------- selection


@dataclass(frozen=True)
class Selection:
    """What one ``download`` run asks for: splits, components/layers and modalities.

    Applied to the manifest's shards (:func:`select_shards`) and to the install records of the root,
    so a shard recorded there counts as "asked for again" exactly when the manifest's would.
    """

    splits: tuple[str, ...]
    components: frozenset[str] | None  # None: everything the manifest has
    modalities: frozenset[str] | None  # None: every modality
    test_gt_offered: bool = True  # False when the mirror withholds test GT: absence then says nothing

    def wants(self, split: str, component: str, layer: str | None, modality: str | None) -> bool:
        if split not in self.splits:
            return False
        if self.modalities is not None and modality is not None and modality not in self.modalities:
            return False
        comps = self.components
        if component == META:
            return True
        if component == TEST_GT:
            if not self.test_gt_offered:
                return False
            layers = set() if comps is None else comps & set(LAYERS)
            return comps is None or (TEST_GT in comps and (not layers or layer in layers))
        return comps is None or component in comps


def _known(kind: str, values: Iterable[str] | None, allowed: Iterable[str]) -> set[str] | None:
    """``values`` as a set (None stays None); Monaco4DError naming the unknown ones."""
    if values is None:
        return None
    got, allowed = set(values), list(allowed)
    unknown = sorted(got - set(allowed))
    if unknown:
        raise Monaco4DError(f"unknown {kind} {', '.join(unknown)} (choose from {', '.join(allowed)})")
    return got


def parse_selection(manifest: Manifest, splits: list[str], components: Iterable[str] | None = None,
                    modalities: Iterable[str] | None = None) -> Selection:
    """Resolve split ids / glob patterns / ``all`` and check component and modality names."""
    names = list(manifest.splits)
    chosen: list[str] = []
    for pat in splits:
        hits = names if pat == "all" else [n for n in names if fnmatch.fnmatchcase(n, pat)]
        if not hits:
            raise Monaco4DError(f"no split {pat!r} on this mirror (available: {', '.join(names) or 'none'})")
        chosen += [h for h in hits if h not in chosen]
    from monaco4d.cameras import MODALITIES

    comps = _known("component", components, COMPONENTS)
    if comps is not None and TEST_GT in comps and manifest.test_gt == "withheld":
        raise Monaco4DError("test-gt: this mirror withholds the test cameras' ground truth")
    mods = _known("modality", modalities, MODALITIES)
    return Selection(tuple(chosen), None if comps is None else frozenset(comps),
                     None if mods is None else frozenset(mods), manifest.test_gt != "withheld")


def select_shards(manifest: Manifest, splits: list[str] | Selection, components: Iterable[str] | None = None,
                  modalities: Iterable[str] | None = None) -> list[Shard]:
    """Shards for the requested splits (ids or glob patterns, ``all``), components and modalities.

    ``meta`` is always included. Layer names select the train/init cameras' layers; ``test-gt``
    adds the test cameras' files of the selected layers (of every layer when no layer is named).
    ``components=None`` selects everything the manifest has. ``splits`` may be a parsed
    :class:`Selection` instead (``components``/``modalities`` are then ignored).
    """
    sel = splits if isinstance(splits, Selection) else parse_selection(manifest, splits, components, modalities)
    out = [s for s in manifest.shards if sel.wants(s.split, s.component, s.layer, s.modality)]
    order = {n: i for i, n in enumerate(sel.splits)}
    out.sort(key=lambda s: (order[s.split], s.component != META))  # meta first: index can be rebuilt early
    return out


# ------------------------------------------------------------------------------- install records


class _State:
    """``ROOT/.monaco4d``: downloads, staging, installed.json; one lock for the records.

    The records also say which paths each installed shard *owns*: the only paths a later release
    update may delete (never a file no record names, so users' own files in a split survive).
    """

    def __init__(self, root: Path):
        self.root = root
        self.dir = root / STATE_DIR
        self.downloads = self.dir / "downloads"
        self.staging = self.dir / "staging"
        self.lock = threading.Lock()
        self.installed: dict[str, dict] = {}
        self.files_removed = 0
        path = self.dir / INSTALLED_FILE
        if path.exists():
            try:
                data = json.loads(path.read_text(encoding="utf-8"))
                self.installed = dict(data.get("shards", {}))
            except (OSError, ValueError, AttributeError):
                self.installed = {}  # unreadable records only cost a re-download, never data

    def save(self) -> None:
        write_json(self.dir / INSTALLED_FILE, {"format": "monaco4d-installed", "version": "1.0",
                                                 "shards": dict(sorted(self.installed.items()))})

    def is_installed(self, shard: Shard, rehash: bool = False) -> bool:
        """Recorded with this sha256 and every file unchanged since (size and mtime, like make/rsync).

        ``rehash`` re-checks every file against the shard's hash list instead of trusting mtimes.
        """
        rec = self.installed.get(shard.name)
        if not rec or rec.get("sha256") != shard.sha256 or not isinstance(rec.get("files"), dict):
            return False
        for rel, stamp in rec["files"].items():
            try:
                st = (self.root / rel).stat()
            except OSError:
                return False
            if not isinstance(stamp, list) or [st.st_size, st.st_mtime_ns] != stamp:
                return False
        if rehash:
            try:
                listing = parse_hash_list(shard.hash_list, (self.root / shard.hash_list).read_bytes())
                return all(sha256_file(self.root / rel) == d for rel, d in listing.items())
            except (OSError, Monaco4DError):
                return False
        return True

    def owned(self, name: str) -> set[str]:
        """Paths the record of shard ``name`` owns: its files, its hash list and that list's entries.

        Call before installing a new release of the shard: the new hash list replaces the old one.
        """
        with self.lock:
            rec = self.installed.get(name)
        if not isinstance(rec, dict):
            return set()
        paths = set(rec["files"]) if isinstance(rec.get("files"), dict) else set()
        hl = rec.get("hash_list")
        if isinstance(hl, str) and is_safe_relpath(hl):
            paths.add(hl)
            try:
                paths |= set(parse_hash_list(hl, (self.root / hl).read_bytes()))
            except (OSError, Monaco4DError):
                pass  # gone or unreadable: the record's file list still says what it owned
        return paths

    def record(self, shard: Shard, files: dict[str, list[int]], previous: set[str] | None = None) -> None:
        """Record ``shard`` as installed; what its earlier record owned and it does not is kept as pending.

        The pending paths (``obsolete``, saved with the record so a crash cannot orphan them) are
        deleted by :meth:`finish` once every shard of the run is in place: a file this shard gave
        up may have moved to another shard of the new release.
        """
        with self.lock:
            old = self.installed.get(shard.name)
            pending = set(old.get("obsolete") or []) if isinstance(old, dict) else set()
            obsolete = sorted(p for p in (pending | (previous or set())) - set(files) if isinstance(p, str))
            self.installed[shard.name] = {"sha256": shard.sha256, "split": shard.split, "component": shard.component,
                                          "layer": shard.layer, "modality": shard.modality,
                                          "hash_list": shard.hash_list, "files": files,
                                          **({"obsolete": obsolete} if obsolete else {})}
            self.save()

    def finish(self, manifest: Manifest, selection: Selection, failed_splits: set[str],
               before: dict[str, tuple[str | None, str | None]]) -> tuple[list[str], dict[str, str]]:
        """Clean up after the run for the selected splits where no shard failed.

        Deletes the pending ``obsolete`` paths of their records, then the shards recorded for them
        that ``manifest`` no longer lists and whose component, layer and modality are within
        ``selection`` (taken from the record or, for records of older toolkits, from ``before``,
        the previous manifest copy: name -> (layer, modality); records known by neither are kept).
        A split with a failed shard is left alone: that shard may be the new home of the files.
        Returns (removed shard names, {shard name: problem}).
        """
        listed = {s.name for s in manifest.shards}
        removed: list[str] = []
        problems: dict[str, str] = {}
        for name in sorted(self.installed):
            rec = self.installed[name]
            split = rec.get("split") if isinstance(rec, dict) else None
            if not isinstance(split, str) or not name.startswith(split + "/") or split not in selection.splits \
                    or split in failed_splits:
                continue
            try:
                if rec.get("obsolete"):
                    with self.lock:
                        self._remove_owned(split, set(rec["obsolete"]))
                        del rec["obsolete"]
                        self.save()
                if name in listed:
                    continue
                if "modality" in rec and "layer" in rec:
                    layer, modality = rec["layer"], rec["modality"]
                elif name in before:
                    layer, modality = before[name]
                else:
                    continue
                if not selection.wants(split, str(rec.get("component")), layer, modality):
                    continue
                paths = self.owned(name)
                with self.lock:
                    self._remove_owned(split, paths, exclude=name)
                    del self.installed[name]
                    self.save()
                removed.append(name)
            except Monaco4DError as err:
                problems[name] = str(err)
        return removed, problems

    def _remove_owned(self, split: str, paths: set[str], exclude: str | None = None) -> None:
        """Delete ``paths`` of ``split`` unless a record other than ``exclude`` owns them.

        Only paths below ``<split>/`` and hash lists below ``.monaco4d/hashes/<split>/`` qualify.
        """
        keep: set[str] = set()
        for name, rec in self.installed.items():
            if name != exclude and isinstance(rec, dict) and isinstance(rec.get("files"), dict):
                keep.update(rec["files"])
        for rel in sorted(p for p in paths - keep if isinstance(p, str) and is_safe_relpath(p)):
            if rel.startswith(split + "/"):
                if self._unlink_below(rel, split):
                    self.files_removed += 1
            elif rel.startswith(f"{HASH_DIR}/{split}/") and rel.endswith(".sha256"):
                self._unlink_below(rel, HASH_DIR)

    def _unlink_below(self, rel: str, base: str) -> bool:
        """Delete the file ``ROOT/rel`` if reached without leaving ``ROOT/base``; prune emptied dirs up to it."""
        top = self.root / base
        path = self.root / rel
        real_top = os.path.join(os.path.realpath(self.root), base)
        real_parent = os.path.realpath(path.parent)
        if real_parent != real_top and not real_parent.startswith(real_top + os.sep):
            return False  # a symlinked directory leads elsewhere: not the shard's to touch
        try:
            if stat.S_ISDIR(os.lstat(path).st_mode):
                return False
            os.unlink(path)
        except FileNotFoundError:
            return False
        except OSError as err:
            raise Monaco4DError(f"{path}: cannot remove (left by an earlier release): {err.strerror or err}") from None
        parent = path.parent
        while parent != top and top in parent.parents:
            try:
                parent.rmdir()  # only succeeds when empty: users' files keep their directory
            except OSError:
                break
            parent = parent.parent
        return True


def _lock_root(state_dir: Path):
    """An exclusive advisory lock: two downloads into one root would race on the same part files."""
    state_dir.mkdir(parents=True, exist_ok=True)
    fh = open(state_dir / "lock", "a+")  # noqa: SIM115 - held for the whole run
    try:
        import fcntl

        fcntl.flock(fh.fileno(), fcntl.LOCK_EX | fcntl.LOCK_NB)
    except ImportError:  # not POSIX: run without the lock
        pass
    except OSError:
        fh.close()
        raise Monaco4DError(f"{state_dir.parent}: another monaco4d download is using this root") from None
    return fh


# ------------------------------------------------------------------------------- fetching


class _SpeedWindow:
    """The minimum-speed rule: ``min_speed`` bytes per second over windows of ``window`` seconds.

    Fed at every chunk (a chunk only arrives when bytes do, so the chunk that closes a window of at
    least ``window`` seconds is where a trickle is caught; no byte at all is httpx's read timeout).
    Windows are consecutive, the first starting when the reply's headers arrived.
    """

    def __init__(self, min_speed: float, window: float, now: float | None = None):
        self.min_speed, self.window = min_speed, window
        self.enabled = min_speed > 0 and window > 0
        self.start = time.monotonic() if now is None else now
        self.bytes = 0

    def add(self, n: int, now: float | None = None) -> str | None:
        """Count ``n`` bytes that just arrived; a ``too slow: ...`` problem when the closed window fell short."""
        if not self.enabled:
            return None
        now = time.monotonic() if now is None else now
        self.bytes += n
        elapsed = now - self.start
        if elapsed < self.window:
            return None
        if self.bytes < self.min_speed * elapsed:
            return (f"too slow: {_num(self.bytes / elapsed)} B/s over the last {_num(elapsed)} s "
                    f"(minimum {_num(self.min_speed)} B/s)")
        self.start, self.bytes = now, 0
        return None


def _num(x: float) -> str:
    """``12`` for 12.04, ``0.4`` for 0.42, ``0`` for 0.03: one decimal only below 10, none when it is 0."""
    return f"{x:.0f}" if x >= 10 else f"{x:.1f}".rstrip("0").rstrip(".")


class _Fetcher:
    def __init__(self, client, mirrors: list[str], state: _State, opts: DownloadOptions,
                 cancel: threading.Event, on_bytes: Callable[[int], None]):
        self.client, self.mirrors, self.state, self.opts = client, mirrors, state, opts
        self.cancel, self.on_bytes = cancel, on_bytes
        self.mirror_failures = {m: 0 for m in mirrors}
        self.lock = threading.Lock()

    def _ordered_mirrors(self) -> list[str]:
        # Mirrors that keep failing are tried last (stable order otherwise), so one dead mirror
        # does not cost every shard a timeout.
        with self.lock:
            return sorted(self.mirrors, key=lambda m: min(self.mirror_failures[m], 3))

    def _note(self, mirror: str, ok: bool) -> None:
        with self.lock:
            self.mirror_failures[mirror] = 0 if ok else self.mirror_failures[mirror] + 1

    def fetch(self, shard: Shard, bar, problems: list[str] | None = None) -> tuple[Path, int]:
        """Download ``shard`` to its verified final path. Returns (path, bytes received over HTTP).

        ``problems`` receives one ``url: problem`` line per failed attempt.
        """
        final = self.state.downloads / shard.path
        part = final.with_name(final.name + ".part")
        if final.exists():
            if final.stat().st_size == shard.bytes and sha256_file(final) == shard.sha256:
                return final, 0
            final.unlink()
        received = 0
        problems = [] if problems is None else problems
        for r in range(max(1, self.opts.rounds)):
            _sleep_backoff(self.opts, r)
            for mirror in self._ordered_mirrors():
                if self.cancel.is_set():
                    raise _Cancelled()
                url = f"{mirror}/{shard.path}"
                try:
                    n, digest = self._fetch_once(url, part, shard.bytes, bar)
                    received += n
                except _Transient as err:
                    received += getattr(err, "received", 0)
                    problems.append(f"{url}: {err}")
                    self._note(mirror, ok=False)
                    continue
                if digest != shard.sha256:
                    part.unlink(missing_ok=True)
                    bar.reset()
                    problems.append(f"{url}: sha256 mismatch (corrupt transfer or mirror copy)")
                    self._note(mirror, ok=False)
                    continue
                self._note(mirror, ok=True)
                os.replace(part, final)
                return final, received
        err = _Transient(problems[-1] if problems else "no mirror")
        err.received = received  # type: ignore[attr-defined]
        raise err

    def _fetch_once(self, url: str, part: Path, expected: int, bar) -> tuple[int, str]:
        """One GET (ranged when a prefix exists). Returns (bytes received, sha256 of the whole file)."""
        import httpx

        part.parent.mkdir(parents=True, exist_ok=True)
        offset = part.stat().st_size if part.exists() else 0
        if offset > expected:
            part.unlink()
            offset = 0
        sha = hashlib.sha256()
        if offset:
            with open(part, "rb") as fh:  # hash the prefix locally instead of fetching it again
                while block := fh.read(1 << 20):
                    sha.update(block)
        bar.reset(total=expected)
        bar.update(offset)
        if offset == expected:
            return 0, sha.hexdigest()
        headers = {"Range": f"bytes={offset}-"} if offset else {}
        received = 0
        try:
            with self.client.stream("GET", url, headers=headers) as resp:
                speed = _SpeedWindow(self.opts.min_speed, self.opts.stall_timeout)
                if resp.status_code == 206:
                    crange = resp.headers.get("content-range", "")
                    if not crange.startswith(f"bytes {offset}-"):
                        raise _Transient(f"unexpected Content-Range {crange!r} for offset {offset}")
                elif resp.status_code == 200:
                    if offset:  # the server ignored Range: start over
                        offset = 0
                        sha = hashlib.sha256()
                        bar.reset(total=expected)
                elif resp.status_code == 416:
                    part.unlink(missing_ok=True)  # our prefix does not fit the mirror's file
                    raise _Transient("HTTP 416 (range not satisfiable): restarting from zero")
                else:
                    raise _Transient(f"HTTP {resp.status_code}")
                try:
                    with open(part, "ab" if offset else "wb") as out:
                        # no chunk_size: httpx would buffer up to it and lose that buffer on a cut
                        for chunk in resp.iter_raw():
                            if self.cancel.is_set():
                                raise _Cancelled()
                            if offset + received + len(chunk) > expected:
                                raise _Transient(f"mirror sent more than the manifest's {expected} bytes")
                            out.write(chunk)
                            sha.update(chunk)
                            received += len(chunk)
                            bar.update(len(chunk))
                            self.on_bytes(len(chunk))
                            slow = speed.add(len(chunk))
                            if slow and offset + received < expected:  # the chunk is written: a valid prefix
                                raise _Transient(f"{slow} after {offset + received} of {expected} bytes")
                except OSError as err:
                    if err.errno in (errno.ENOSPC, errno.EDQUOT):
                        raise DiskFullError(f"{part}: disk full while downloading (free space and rerun to "
                                            f"resume; {offset + received} of {expected} bytes kept)") from None
                    raise Monaco4DError(f"{part}: cannot write: {err.strerror or err}") from None
        except _Transient as err:
            err.received = received  # type: ignore[attr-defined]
            raise
        except (httpx.HTTPError, httpx.InvalidURL) as err:
            t = _Transient(_http_problem(err) + f" after {offset + received} of {expected} bytes")
            t.received = received  # type: ignore[attr-defined]
            raise t from None
        if offset + received != expected:
            t = _Transient(f"truncated transfer ({offset + received} of {expected} bytes)")
            t.received = received  # type: ignore[attr-defined]
            raise t
        return received, sha.hexdigest()


# ------------------------------------------------------------------------------- installing


def _extract_limits(shard: Shard) -> ArchiveLimits:
    # The manifest says what the shard holds; anything beyond that (plus its hash list) is refused.
    raw = shard.contents.get("bytes_uncompressed")
    listing = (shard.files + 1) * 1200 + (1 << 20)
    total = int(raw) + listing if isinstance(raw, int) and raw >= 0 else ArchiveLimits().max_total_bytes
    return ArchiveLimits(max_members=shard.files + 1, max_member_bytes=max(total, 1), max_total_bytes=max(total, 1))


def install_shard(archive: Path, shard: Shard, state: _State) -> dict[str, list[int]]:
    """Extract a verified shard into staging, check it against its hash list, move it into the root.

    Returns ``{root-relative path: [size, mtime_ns]}`` of the installed files (the hash list included).
    """
    root = state.root
    # One staging tree per worker thread, kept between its shards: the files move out, the empty
    # directories stay for the next shard of the same split (rmdir is slow on some file systems).
    staging = state.staging / f"worker-{threading.get_ident()}"
    ok = False
    try:
        # created here, not by safe_extract: its rollback would remove the shared parent that
        # other workers are using at the same moment
        staging.mkdir(parents=True, exist_ok=True)
        digests: dict[str, str] = {}
        written = safe_extract(archive, staging, _extract_limits(shard), digests=digests)
        rels = {p.relative_to(staging).as_posix(): p for p in written}
        for rel in rels:
            if rel != shard.hash_list and not rel.startswith(shard.split + "/"):
                raise UnsafeArchiveError(archive, rel, f"outside the shard's split directory {shard.split}/")
        if shard.hash_list not in rels:
            raise UnsafeArchiveError(archive, shard.hash_list, "hash list missing from the shard")
        listing = parse_hash_list(f"{archive}:{shard.hash_list}", rels[shard.hash_list].read_bytes())
        for rel in rels:
            if rel != shard.hash_list and rel not in listing:
                raise UnsafeArchiveError(archive, rel, "not listed in the shard's hash list")
        for rel, digest in listing.items():
            if rel not in rels:
                raise UnsafeArchiveError(archive, rel, "listed in the hash list but missing from the shard")
            if digests.get(rel) != digest:
                raise UnsafeArchiveError(archive, rel, "sha256 does not match the shard's hash list")
        real_root = Path(os.path.realpath(root))
        files: dict[str, list[int]] = {}
        for rel, src in sorted(rels.items()):
            target = root / rel
            target.parent.mkdir(parents=True, exist_ok=True)
            real_parent = Path(os.path.realpath(target.parent))
            if real_parent != real_root and real_root not in real_parent.parents:
                raise UnsafeArchiveError(archive, rel, "target directory in the root leads outside it (symlink?)")
            os.replace(src, target)  # same filesystem: atomic per file, never a half-written file
            st = target.stat()
            files[rel] = [st.st_size, st.st_mtime_ns]
        ok = True
        return files
    except OSError as err:
        if err.errno in (errno.ENOSPC, errno.EDQUOT):
            raise DiskFullError(f"{root}: disk full while extracting {shard.name} (free space and rerun)") from None
        raise Monaco4DError(f"{root}: cannot install {shard.name}: {err.strerror or err}") from None
    except ArchiveWriteError as err:
        if err.errno in (errno.ENOSPC, errno.EDQUOT):
            raise DiskFullError(f"{root}: disk full while extracting {shard.name} (free space and rerun)") from None
        raise
    finally:
        if not ok:  # never let a failed shard's leftovers meet the next shard
            shutil.rmtree(staging, ignore_errors=True)


def rebuild_root_index(root: Path, manifest: Manifest) -> list[str]:
    """Merge ``monaco4d.json``: sequences already listed, plus every manifest split now installed."""
    path = root / ROOT_INDEX
    current = load_root_index(root).sequences if path.exists() else []
    have = [s for s in manifest.splits if (root / s / SEQUENCE_FILE).is_file()]
    merged = list(current) + [s for s in have if s not in current]
    version = manifest.dataset_format_version
    if merged or path.exists():
        write_json(path, {"format": "monaco4d", "version": version, "sequences": merged})
    return merged


# ------------------------------------------------------------------------------- driver


def download(splits: list[str], root: Path, mirrors: list[str], components: Iterable[str] | None = None,
             modalities: Iterable[str] | None = None, opts: DownloadOptions | None = None,
             client=None) -> DownloadReport:
    """Download and install ``splits`` into ``root``. Per-shard failures are collected in the report.

    Raises :class:`Monaco4DError` for problems that stop the whole run: no usable manifest, a bad
    selection, an invalid existing ``monaco4d.json``, too little free space, a full disk.
    """
    opts = opts or DownloadOptions()
    if opts.min_speed < 0:
        raise Monaco4DError(f"min_speed {opts.min_speed}: must be >= 0 bytes per second (0 disables the rule)")
    root = Path(root)
    if root.exists() and not root.is_dir():
        raise Monaco4DError(f"{root}: not a directory")
    if (root / ROOT_INDEX).exists():
        load_root_index(root)  # refuse to merge into a broken index instead of silently replacing it
    own_client = client is None
    client = client or make_client(opts)
    try:
        manifest, answered = fetch_manifest(client, mirrors, opts)
        selection = parse_selection(manifest, splits, components, modalities)
        root.mkdir(parents=True, exist_ok=True)
        lock = _lock_root(root / STATE_DIR)
        try:
            return _run(client, manifest, [answered] + [m for m in mirrors if m != answered], selection, root, opts)
        finally:
            lock.close()
    finally:
        if own_client:
            client.close()


def _previous_shard_keys(path: Path) -> dict[str, tuple[str | None, str | None]]:
    """Shard name -> (layer, modality) from the manifest copy of the previous run ({} if none/unreadable)."""
    try:
        return {s.name: (s.layer, s.modality)
                for s in parse_manifest(path, json.loads(path.read_text(encoding="utf-8"))).shards}
    except (OSError, ValueError, Monaco4DError):
        return {}


def _run(client, manifest: Manifest, mirrors: list[str], selection: Selection, root: Path,
         opts: DownloadOptions) -> DownloadReport:
    from tqdm import tqdm

    state = _State(root)
    shards = select_shards(manifest, selection)
    shutil.rmtree(state.staging, ignore_errors=True)  # left by a crashed run; we hold the root's lock
    before = _previous_shard_keys(state.dir / MANIFEST_FILE)  # for records written by older toolkits
    write_json(state.dir / MANIFEST_FILE, manifest.to_json())  # a copy for `verify` and later runs
    report = DownloadReport()
    todo = []
    for s in shards:
        if state.is_installed(s, rehash=opts.rehash_existing):
            report.skipped.append(s.name)
        else:
            todo.append(s)
    if opts.check_space and todo:
        _check_space(state, todo)
    cancel = threading.Event()
    total = sum(s.bytes for s in todo)
    overall = tqdm(total=total, unit="B", unit_scale=True, desc="download", disable=not opts.progress, position=0)
    fetcher = _Fetcher(client, mirrors, state, opts, cancel, overall.update)
    slots = list(range(1, max(1, opts.workers) + 1))
    slot_lock = threading.Lock()
    fatal: list[BaseException] = []

    def job(shard: Shard) -> None:
        with slot_lock:
            pos = slots.pop(0) if slots else 0
        bar = tqdm(total=shard.bytes, unit="B", unit_scale=True, desc=shard.name, leave=False,
                   disable=not opts.progress, position=pos)
        attempts: list[str] = []
        try:
            archive, n = fetcher.fetch(shard, bar, attempts)
            report.fetched[shard.name] = report.fetched.get(shard.name, 0) + n
            previous = state.owned(shard.name)  # an earlier release's paths, read before its hash list is replaced
            try:
                files = install_shard(archive, shard, state)
            except UnsafeArchiveError:
                archive.unlink(missing_ok=True)  # verified yet unsafe: the mirror's file itself is bad
                raise
            state.record(shard, files, previous)  # what it no longer has is deleted after the run
            if not opts.keep_archives:
                archive.unlink(missing_ok=True)
            report.installed.append(shard.name)
        except _Transient as err:
            report.fetched[shard.name] = report.fetched.get(shard.name, 0) + getattr(err, "received", 0)
            report.failed[shard.name] = f"download failed on every mirror (last: {err})"
        except _Cancelled:
            report.failed[shard.name] = "cancelled"
        except DiskFullError as err:
            cancel.set()
            fatal.append(err)
            report.failed[shard.name] = str(err)
        except Monaco4DError as err:
            report.failed[shard.name] = str(err)
        except OSError as err:  # local file system trouble outside the guarded writes (mkdir, rename)
            where = err.filename or root
            if err.errno in (errno.ENOSPC, errno.EDQUOT):
                full = DiskFullError(f"{where}: disk full (free space and rerun to resume)")
                cancel.set()
                fatal.append(full)
                report.failed[shard.name] = str(full)
            else:
                report.failed[shard.name] = f"{where}: {err.strerror or err}"
        finally:
            if attempts:
                report.retried[shard.name] = attempts
            bar.close()
            with slot_lock:
                if pos:
                    slots.append(pos)

    pool = ThreadPoolExecutor(max(1, opts.workers))
    try:
        futures = [pool.submit(job, s) for s in todo]
        for f in as_completed(futures):
            f.result()
    except BaseException:  # Ctrl-C: stop the running transfers at their next chunk, start no new ones
        cancel.set()
        pool.shutdown(wait=True, cancel_futures=True)
        raise
    finally:
        pool.shutdown(wait=True)
        overall.close()
        shutil.rmtree(state.staging, ignore_errors=True)
        # whatever got installed is listed, even when the run stops early
        report.sequences = rebuild_root_index(root, manifest)
    if fatal:
        raise fatal[0]
    failed_splits = {name.split("/", 1)[0] for name in report.failed}
    report.removed, problems = state.finish(manifest, selection, failed_splits, before)
    report.failed.update(problems)
    report.files_removed = state.files_removed
    return report


def _check_space(state: _State, todo: list[Shard]) -> None:
    need = 0
    for s in todo:
        part = state.downloads / (s.path + ".part")
        have = part.stat().st_size if part.exists() else 0
        raw = s.contents.get("bytes_uncompressed", s.bytes)
        need += max(0, s.bytes - have) + (raw if isinstance(raw, int) else s.bytes)
    probe = state.dir
    probe.mkdir(parents=True, exist_ok=True)
    free = shutil.disk_usage(probe).free
    if free < need:
        raise DiskFullError(f"{state.root}: not enough free space: {need / 1e9:.2f} GB needed, "
                            f"{free / 1e9:.2f} GB free (use --no-space-check to try anyway)")
