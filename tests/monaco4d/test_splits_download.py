"""monaco4d download / verify against a real HTTP server on 127.0.0.1 (Range support written here).

The server is independent of the downloader: stdlib ``http.server`` with its own Range parsing, and
fault injection per path (cut the connection after N bytes, stall, answer 5xx, flip a byte,
ignore Range). Every test counts the bytes the server actually sent.
"""

from __future__ import annotations

import errno
import hashlib
import io
import json
import os
import shutil
import socket
import stat
import tarfile
import threading
import zipfile
from http.server import BaseHTTPRequestHandler, ThreadingHTTPServer
from pathlib import Path
from urllib.parse import unquote, urlparse

import pytest

from monaco4d.cli.main import main
from monaco4d.errors import Monaco4DError
from monaco4d.schema import load_cameras, load_sequence_meta
from monaco4d.splits import download as dl
from monaco4d.splits.download import DiskFullError, DownloadOptions, download, parse_mirrors
from monaco4d.splits.manifest import MANIFEST_FILE, parse_manifest
from monaco4d.splits.pack import pack
from monaco4d.splits.verify import verify_root

FAST = DownloadOptions(workers=3, rounds=2, backoff=0.01, max_backoff=0.02, stall_timeout=1.0,
                       connect_timeout=1.0, progress=False)


# ------------------------------------------------------------------------------ the test server


class Mirror:
    """A static file server over ``directory`` with Range requests and injectable faults."""

    def __init__(self, directory: Path):
        self.dir = Path(directory)
        self.log: list[dict] = []  # one entry per request: path, range, status, sent
        self.lock = threading.Lock()
        self.status_for: dict[str, int] = {}  # path or "*" -> status code to answer instead
        self.cut_after: dict[str, int] = {}  # path -> close the connection after sending N body bytes (one-shot)
        self.stall: dict[str, float] = {}  # path or "*" -> send half the body, then go silent this long
        self.corrupt: set[str] = set()  # paths served with one byte flipped
        self.ignore_range = False
        self.override: dict[str, bytes] = {}  # path -> bytes served instead of the file
        self.wake = threading.Event()
        mirror = self

        class Handler(BaseHTTPRequestHandler):
            protocol_version = "HTTP/1.1"

            def log_message(self, *args) -> None:  # keep test output clean
                pass

            def do_GET(self) -> None:  # noqa: N802 - http.server naming
                mirror.handle(self)

        class Server(ThreadingHTTPServer):
            daemon_threads = True

            def handle_error(self, request, client_address) -> None:  # clients hanging up are expected
                pass

        self.server = Server(("127.0.0.1", 0), Handler)
        self.thread = threading.Thread(target=self.server.serve_forever, args=(0.05,), daemon=True)
        self.thread.start()
        self.url = f"http://127.0.0.1:{self.server.server_address[1]}"

    def close(self) -> None:
        self.wake.set()
        self.server.shutdown()
        self.server.server_close()

    def requests_for(self, path: str) -> list[dict]:
        with self.lock:
            return [e for e in self.log if e["path"] == path]

    def sent_for(self, path: str) -> int:
        return sum(e["sent"] for e in self.requests_for(path))

    def handle(self, h: BaseHTTPRequestHandler) -> None:
        path = unquote(urlparse(h.path).path).lstrip("/")
        entry = {"path": path, "range": h.headers.get("Range"), "status": 0, "sent": 0}
        with self.lock:
            self.log.append(entry)
        code = self.status_for.get(path, self.status_for.get("*"))
        if code:
            return self._reply(h, entry, code, b"mirror failure\n")
        file = (self.dir / path).resolve()
        if path in self.override:
            data = bytearray(self.override[path])
        elif self.dir.resolve() not in file.parents or not file.is_file():
            return self._reply(h, entry, 404, b"not found\n")
        else:
            data = bytearray(file.read_bytes())
        if path in self.corrupt:
            data[len(data) // 2] ^= 0xFF
        start, status, headers = 0, 200, {}
        rng = h.headers.get("Range")
        if rng and not self.ignore_range:
            assert rng.startswith("bytes=") and rng.endswith("-"), rng  # the client only asks open ranges
            start = int(rng[len("bytes="):-1])
            if start >= len(data):
                return self._reply(h, entry, 416, b"", {"Content-Range": f"bytes */{len(data)}"})
            status = 206
            headers["Content-Range"] = f"bytes {start}-{len(data) - 1}/{len(data)}"
        body = bytes(data[start:])
        entry["status"] = status
        h.send_response(status)
        for k, v in headers.items():
            h.send_header(k, v)
        h.send_header("Content-Length", str(len(body)))
        h.send_header("Accept-Ranges", "bytes")
        h.end_headers()
        try:
            cut = self.cut_after.pop(path, None)
            stall = self.stall.get(path, self.stall.get("*")) if path != MANIFEST_FILE else None
            if cut is not None:
                self._send(h, entry, body[:cut])
                h.close_connection = True
                h.wfile.flush()
                h.connection.shutdown(socket.SHUT_RDWR)  # mid-body: the client sees a truncated transfer
                return
            if stall is not None:
                self._send(h, entry, body[: len(body) // 2])
                h.wfile.flush()
                self.wake.wait(stall)
                h.close_connection = True
                return
            self._send(h, entry, body)
        except (BrokenPipeError, ConnectionResetError, OSError):
            h.close_connection = True

    def _send(self, h, entry: dict, data: bytes) -> None:
        h.wfile.write(data)
        entry["sent"] += len(data)

    def _reply(self, h, entry: dict, code: int, body: bytes, headers: dict | None = None) -> None:
        entry["status"] = code
        h.send_response(code)
        for k, v in (headers or {}).items():
            h.send_header(k, v)
        h.send_header("Content-Length", str(len(body)))
        h.end_headers()
        h.wfile.write(body)


@pytest.fixture()
def mirrors(request):
    made: list[Mirror] = []

    def make(directory: Path) -> Mirror:
        m = Mirror(directory)
        made.append(m)
        return m

    yield make
    for m in made:
        m.close()


def _refused_url() -> str:
    """A loopback port nobody listens on."""
    s = socket.socket()
    s.bind(("127.0.0.1", 0))
    port = s.getsockname()[1]
    s.close()
    return f"http://127.0.0.1:{port}"


# ------------------------------------------------------------------------------ data


@pytest.fixture(scope="module")
def src_root(tiny_root: Path, tmp_path_factory) -> Path:
    """The `tiny` root plus a relabelled copy of its sequence, so there are two splits to merge."""
    root = tmp_path_factory.mktemp("src") / "root"
    shutil.copytree(tiny_root, root)
    index = json.loads((root / "monaco4d.json").read_text())
    first = index["sequences"][0]
    second = first + "-copy"
    shutil.copytree(root / first, root / second)
    meta = json.loads((root / second / "sequence.json").read_text())
    meta["id"] = second
    (root / second / "sequence.json").write_text(json.dumps(meta))
    index["sequences"] = [first, second]
    (root / "monaco4d.json").write_text(json.dumps(index))
    return root


@pytest.fixture(scope="module")
def dist(src_root: Path, tmp_path_factory) -> Path:
    out = tmp_path_factory.mktemp("dist") / "dist"
    pack(src_root, out, shard_size=1_000_000, progress=False)
    return out


def _manifest(dist: Path):
    return parse_manifest(dist / MANIFEST_FILE, json.loads((dist / MANIFEST_FILE).read_text()))


def _content_files(root: Path, seq: str | None = None) -> dict[str, bytes]:
    """Dataset files (not the toolkit's state directory), optionally of one sequence -> bytes."""
    out = {}
    for p in sorted((root / seq if seq else root).rglob("*")):
        rel = p.relative_to(root).as_posix()
        if p.is_file() and not rel.startswith(".monaco4d") and rel != "monaco4d.json":
            out[rel] = p.read_bytes()
    return out


def _seqs(src_root: Path) -> list[str]:
    return json.loads((src_root / "monaco4d.json").read_text())["sequences"]


def _camera_info(src_root: Path, seq: str) -> dict[str, tuple[str, str]]:
    meta = load_sequence_meta(src_root / seq)
    return {c.id: (c.modality, c.split) for c in load_cameras(src_root / seq, meta)}


def _biggest_shard(dist: Path):
    """The largest shard of the first split (the tests below download only that split)."""
    m = _manifest(dist)
    return max(m.shards_of(next(iter(m.splits))), key=lambda s: s.bytes)


# ------------------------------------------------------------------------------ full download


def test_full_download_verify_and_rerun(src_root: Path, dist: Path, tmp_path: Path, mirrors, capsys) -> None:
    m = mirrors(dist)
    root = tmp_path / "root"
    report = download(["all"], root, [m.url], opts=FAST)
    manifest = _manifest(dist)
    assert sorted(report.installed) == sorted(s.name for s in manifest.shards) and not report.failed
    assert report.bytes_fetched == sum(s.bytes for s in manifest.shards)
    # byte-identical to the source, and the index lists both sequences in manifest order
    assert _content_files(root) == _content_files(src_root)
    assert json.loads((root / "monaco4d.json").read_text())["sequences"] == _seqs(src_root)
    assert not list((root / ".monaco4d" / "downloads").rglob("*.tar*"))  # archives removed after install
    assert (root / ".monaco4d" / "manifest.json").is_file()
    res = verify_root(root, progress=False)
    assert res.problems == [] and res.checked == res.ok == len(_content_files(src_root))
    # a rerun skips everything already present and verified: only the manifest is fetched again
    n_before = len(m.log)
    again = download(["all"], root, [m.url], opts=FAST)
    assert again.installed == [] and sorted(again.skipped) == sorted(report.installed)
    assert [e["path"] for e in m.log[n_before:]] == [MANIFEST_FILE]
    # the dataset loads through the project's own loader
    from monaco4d.dataset import Dataset

    assert Dataset(root).sequence_ids == _seqs(src_root)

    # verify reports corrupt and missing files as `path: problem`, exit 1
    files = sorted(_content_files(root))
    victim, gone = root / files[-1], root / files[-2]
    data = bytearray(victim.read_bytes())
    data[0] ^= 1
    victim.write_bytes(bytes(data))
    gone.unlink()
    capsys.readouterr()
    assert main(["verify", str(root), "--quiet"]) == 1
    err = capsys.readouterr().err.strip().splitlines()
    assert sorted(err) == sorted([f"{victim}: corrupt (sha256 mismatch)", f"{gone}: missing"])
    # rerunning download repairs exactly the affected shards
    fixed = download(["all"], root, [m.url], opts=FAST)
    assert 1 <= len(fixed.installed) <= 2
    assert verify_root(root, progress=False).problems == []


def test_cli_download_list_and_env_mirror(src_root: Path, dist: Path, tmp_path: Path, mirrors, capsys,
                                          monkeypatch) -> None:
    m = mirrors(dist)
    monkeypatch.setenv("MONACO4D_MIRROR", f"{_refused_url()}, {m.url}")
    assert main(["download", "--list"]) == 0
    out = capsys.readouterr().out
    for seq in _seqs(src_root):
        assert seq in out
    first = _seqs(src_root)[0]
    root = tmp_path / "root"
    assert main(["download", first, "--root", str(root), "--components", "rgb"]) == 0  # with progress bars
    assert "sequences: " + first in capsys.readouterr().out
    assert main(["download", "no-such-split", "--root", str(root), "--quiet"]) == 1
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "no split 'no-such-split'" in err[0]


def test_parse_mirrors() -> None:
    assert parse_mirrors(["http://a/x/"], env="http://b, http://c http://a/x") == ["http://a/x", "http://b", "http://c"]
    with pytest.raises(Monaco4DError, match="no mirror"):
        parse_mirrors([], env="")
    with pytest.raises(Monaco4DError, match="http"):
        parse_mirrors(["ftp://x"], env="")


# ------------------------------------------------------------------------------ selection, index merge


def test_components_modalities_and_index_merge(src_root: Path, dist: Path, tmp_path: Path, mirrors) -> None:
    m = mirrors(dist)
    first, second = _seqs(src_root)
    cams = _camera_info(src_root, first)
    root = tmp_path / "root"
    # a sequence of the user's own, already listed in the root, must survive the merges
    (root / "mine").mkdir(parents=True)
    (root / "monaco4d.json").write_text(json.dumps({"format": "monaco4d", "version": "1.0", "sequences": ["mine"]}))

    download([first], root, [m.url], components=["rgb"], opts=FAST)
    got = set(_content_files(root))
    assert f"{first}/sequence.json" in got and f"{first}/cameras.json" in got
    layer_files = [r for r in got if r.count("/") >= 3]
    assert layer_files and all(r.split("/")[1] == "rgb" for r in layer_files)
    assert all(cams[r.split("/")[2]][1] != "test" for r in layer_files)  # test GT needs test-gt
    assert json.loads((root / "monaco4d.json").read_text())["sequences"] == ["mine", first]

    download([first], root, [m.url], components=["rgb", "test-gt"], opts=FAST)
    test_cams = {c for c, (_, split) in cams.items() if split == "test"}
    got = set(_content_files(root))
    if test_cams:
        assert any(r.split("/")[2] in test_cams and r.split("/")[1] == "rgb" for r in got if r.count("/") >= 3)
    assert all(r.split("/")[1] == "rgb" for r in got if r.count("/") >= 3)

    modality = sorted({mod for mod, _ in cams.values()})[0]
    download([second], root, [m.url], modalities=[modality], opts=FAST)
    sec = [r for r in _content_files(root) if r.startswith(second + "/") and r.count("/") >= 3]
    assert sec and all(cams[r.split("/")[2]][0] == modality for r in sec)
    src_sec = {r for r in _content_files(src_root) if r.startswith(second + "/") and r.count("/") >= 3
               and cams[r.split("/")[2]][0] == modality}
    assert set(sec) == src_sec  # every layer, incl. test GT, of exactly that modality
    assert json.loads((root / "monaco4d.json").read_text())["sequences"] == ["mine", first, second]
    problems = verify_root(root, progress=False).lines()
    assert problems == [f"{root / 'mine'}: listed in monaco4d.json but not installed"]

    with pytest.raises(Monaco4DError, match="unknown component"):
        download([first], root, [m.url], components=["rgbx"], opts=FAST)
    with pytest.raises(Monaco4DError, match="unknown modality"):
        download([first], root, [m.url], modalities=["satellite"], opts=FAST)


def test_broken_existing_index_is_not_replaced(src_root: Path, dist: Path, tmp_path: Path, mirrors) -> None:
    one = _seqs(src_root)[0]
    m = mirrors(dist)
    root = tmp_path / "root"
    root.mkdir()
    (root / "monaco4d.json").write_text("{not json")
    with pytest.raises(Monaco4DError, match="monaco4d.json: malformed JSON"):
        download([one], root, [m.url], opts=FAST)
    assert (root / "monaco4d.json").read_text() == "{not json"


# ------------------------------------------------------------------------------ resume


def test_resume_after_interrupted_transfer(src_root: Path, dist: Path, tmp_path: Path, mirrors) -> None:
    one = _seqs(src_root)[0]
    m = mirrors(dist)
    shard = _biggest_shard(dist)
    cut = shard.bytes // 3
    m.cut_after[shard.path] = cut
    root = tmp_path / "root"
    one_try = DownloadOptions(**{**FAST.__dict__, "rounds": 1})
    report = download([one], root, [m.url], opts=one_try)
    assert list(report.failed) == [shard.name], report.failed
    assert "truncated" in report.failed[shard.name] or "RemoteProtocolError" in report.failed[shard.name]
    part = root / ".monaco4d" / "downloads" / (shard.path + ".part")
    assert part.stat().st_size == cut == m.sent_for(shard.path)
    assert part.read_bytes() == (dist / shard.path).read_bytes()[:cut]
    # nothing of the failed shard is in the root
    listing = [ln.split("  ", 1)[1] for ln in _hash_list(dist, shard).splitlines()]
    assert not any((root / rel).exists() for rel in listing)

    before = len(m.requests_for(shard.path))
    report2 = download([one], root, [m.url], opts=one_try)
    assert report2.installed == [shard.name] and not report2.failed
    second = m.requests_for(shard.path)[before:]
    assert [e["range"] for e in second] == [f"bytes={cut}-"] and second[0]["status"] == 206
    assert second[0]["sent"] == shard.bytes - cut == report2.fetched[shard.name]
    assert _content_files(root) == _content_files(src_root, one)
    assert verify_root(root, progress=False).problems == []


def test_resume_within_one_run_and_server_ignoring_range(src_root: Path, dist: Path, tmp_path: Path,
                                                          mirrors) -> None:
    one = _seqs(src_root)[0]
    m = mirrors(dist)
    shard = _biggest_shard(dist)
    m.cut_after[shard.path] = shard.bytes // 2
    root = tmp_path / "root"
    report = download([one], root, [m.url], opts=FAST)  # round 2 resumes on the same mirror
    reqs = m.requests_for(shard.path)
    assert [e["range"] for e in reqs] == [None, f"bytes={shard.bytes // 2}-"]
    assert report.fetched[shard.name] == shard.bytes and not report.failed
    # a mirror that ignores Range answers 200: the client restarts the file from zero, still correct
    m2 = mirrors(dist)
    m2.ignore_range = True
    m2.cut_after[shard.path] = shard.bytes // 2
    root2 = tmp_path / "root2"
    report2 = download([one], root2, [m2.url], opts=FAST)
    assert not report2.failed and report2.fetched[shard.name] == shard.bytes // 2 + shard.bytes
    assert _content_files(root2) == _content_files(src_root, one)


# ------------------------------------------------------------------------------ mirrors


def test_mirror_fallback_5xx_refused_and_stalled(src_root: Path, dist: Path, tmp_path: Path, mirrors) -> None:
    one = _seqs(src_root)[0]
    bad_manifest = mirrors(dist)
    bad_manifest.status_for["*"] = 503  # even the manifest: the next mirror is asked
    bad_shards = mirrors(dist)
    bad_shards.status_for.update({s.path: 500 for s in _manifest(dist).shards})
    stalled = mirrors(dist)
    stalled.stall["*"] = 3.0
    good = mirrors(dist)
    root = tmp_path / "root"
    urls = [_refused_url(), bad_manifest.url, bad_shards.url, stalled.url, good.url]
    report = download([one], root, urls, opts=FAST)
    assert not report.failed
    assert bad_manifest.requests_for(MANIFEST_FILE)[0]["status"] == 503
    assert any(e["status"] == 500 for e in bad_shards.log)
    assert stalled.log == [] or all(e["path"] != MANIFEST_FILE for e in stalled.log)
    for s in _manifest(dist).shards_of(one):
        assert good.sent_for(s.path) + stalled.sent_for(s.path) >= s.bytes
    assert _content_files(root) == _content_files(src_root, one)
    assert verify_root(root, progress=False).problems == []


def test_stalled_mirror_is_detected_and_its_bytes_kept(src_root: Path, dist: Path, tmp_path: Path, mirrors) -> None:
    one = _seqs(src_root)[0]
    shard = _biggest_shard(dist)
    stalled = mirrors(dist)
    stalled.stall[shard.path] = 5.0  # half the body, then silence far beyond the 1 s stall timeout
    good = mirrors(dist)
    root = tmp_path / "root"
    report = download([one], root, [stalled.url, good.url], opts=FAST)
    assert not report.failed
    first = stalled.requests_for(shard.path)
    assert len(first) == 1 and first[0]["sent"] == shard.bytes // 2
    # the stalled transfer's half is kept and only the rest is fetched from the next mirror
    rest = good.requests_for(shard.path)
    assert [e["range"] for e in rest] == [f"bytes={shard.bytes // 2}-"]
    assert rest[0]["sent"] == shard.bytes - shard.bytes // 2
    assert report.fetched[shard.name] == shard.bytes
    assert _content_files(root) == _content_files(src_root, one)


def test_all_mirrors_failing_is_reported_per_shard(src_root: Path, dist: Path, tmp_path: Path, mirrors, capsys) -> None:
    one = _seqs(src_root)[0]
    a, b = mirrors(dist), mirrors(dist)
    shard = _biggest_shard(dist)
    a.status_for[shard.path] = 502
    b.status_for[shard.path] = 503
    root = tmp_path / "root"
    code = main(["download", one, "--root", str(root), "--mirror", a.url, "--mirror", b.url, "--quiet",
                 "--retries", "2"])
    assert code == 1
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and err[0].startswith(f"{shard.name}: download failed on every mirror")
    assert "HTTP 50" in err[0]
    assert len(a.requests_for(shard.path)) == 2 and len(b.requests_for(shard.path)) == 2  # bounded retries


def test_no_mirror_answers(src_root: Path, tmp_path: Path, mirrors) -> None:
    one = _seqs(src_root)[0]
    with pytest.raises(Monaco4DError, match="no mirror answered with a valid manifest"):
        download([one], tmp_path / "root", [_refused_url()], opts=FAST)
    assert not (tmp_path / "root").exists()


# ------------------------------------------------------------------------------ corruption


def test_corrupted_shard_detected_and_not_extracted(src_root: Path, dist: Path, tmp_path: Path, mirrors) -> None:
    one = _seqs(src_root)[0]
    a, b = mirrors(dist), mirrors(dist)
    shard = _biggest_shard(dist)
    a.corrupt.add(shard.path)
    b.corrupt.add(shard.path)
    root = tmp_path / "root"
    report = download([one], root, [a.url, b.url], opts=FAST)
    assert list(report.failed) == [shard.name] and "sha256 mismatch" in report.failed[shard.name]
    listing = [ln.split("  ", 1)[1] for ln in _hash_list(dist, shard).splitlines()]
    assert not any((root / rel).exists() for rel in listing)
    assert not (root / shard.hash_list).exists()
    assert list((root / ".monaco4d" / "downloads").rglob("*")) == [p for p in (root / ".monaco4d" / "downloads")
                                                                   .rglob("*") if p.is_dir()]
    # a mirror with a good copy repairs it
    good = mirrors(dist)
    report2 = download([one], root, [a.url, good.url], opts=FAST)
    assert report2.installed == [shard.name]
    assert verify_root(root, progress=False).problems == []


def _hash_list(dist: Path, shard) -> str:
    with tarfile.open(dist / shard.path) as tf:
        return tf.extractfile(shard.hash_list).read().decode()


# ------------------------------------------------------------------------------ malicious mirrors


def _tar_bytes(members: list[tuple[tarfile.TarInfo, bytes | None]]) -> bytes:
    buf = io.BytesIO()
    with tarfile.open(fileobj=buf, mode="w", format=tarfile.PAX_FORMAT) as tf:
        for info, data in members:
            if data is not None:
                info.size = len(data)
            tf.addfile(info, io.BytesIO(data) if data is not None else None)
    return buf.getvalue()


def _ti(name: str, kind: bytes = tarfile.REGTYPE, link: str = "") -> tarfile.TarInfo:
    info = tarfile.TarInfo(name)
    info.type, info.linkname = kind, link
    return info


def _zip_bytes(entries: list[tuple[zipfile.ZipInfo | str, bytes]], encrypted: bool = False) -> bytes:
    buf = io.BytesIO()
    with zipfile.ZipFile(buf, "w", zipfile.ZIP_DEFLATED) as zf:
        for info, data in entries:
            zf.writestr(info, data)
    data = bytearray(buf.getvalue())
    if encrypted:
        for sig, off in ((b"PK\x03\x04", 6), (b"PK\x01\x02", 8)):
            i = data.find(sig)
            while i >= 0:
                data[i + off] |= 1
                i = data.find(sig, i + 4)
    return bytes(data)


def _malicious_cases(seq: str, hash_list: str) -> dict[str, tuple[str, bytes, str]]:
    ok = (_ti(f"{seq}/rgb/x/000000.png"), b"fine")
    symlink = zipfile.ZipInfo(f"{seq}/link")
    symlink.create_system, symlink.external_attr = 3, (stat.S_IFLNK | 0o777) << 16
    return {
        "absolute": ("tar", _tar_bytes([ok, (_ti("/tmp/monaco4d-evil"), b"x")]), "absolute path"),
        "dotdot": ("tar", _tar_bytes([ok, (_ti(f"{seq}/../../evil"), b"x")]), "'..'"),
        "symlink": ("tar", _tar_bytes([ok, (_ti(f"{seq}/l", tarfile.SYMTYPE, "/etc"), None)]), "symbolic link"),
        "hardlink": ("tar", _tar_bytes([ok, (_ti(f"{seq}/h", tarfile.LNKTYPE, "/etc/passwd"), None)]), "hard link"),
        "device": ("tar", _tar_bytes([ok, (_ti(f"{seq}/d", tarfile.CHRTYPE), None)]), "device file"),
        "too-many": ("tar", _tar_bytes([(_ti(f"{seq}/f{i}"), b"x") for i in range(10)]), "too many members"),
        "outside-split": ("tar", _tar_bytes([(_ti("other-seq/x.png"), b"x")]), "outside the shard's split"),
        "zip-bomb": ("zip", _zip_bytes([(f"{seq}/zeros.bin", bytes(4 << 20))]), "compression ratio"),
        "zip-encrypted": ("zip", _zip_bytes([(f"{seq}/a.png", b"x" * 100)], encrypted=True), "encrypted entry"),
        "zip-symlink": ("zip", _zip_bytes([(symlink, b"/etc/passwd")]), "symbolic link"),
    }


@pytest.mark.parametrize("case", ["absolute", "dotdot", "symlink", "hardlink", "device", "too-many",
                                  "outside-split", "zip-bomb", "zip-encrypted", "zip-symlink"])
def test_malicious_shard_rejected(src_root: Path, dist: Path, tmp_path: Path, mirrors, case: str, capsys) -> None:
    """A hostile mirror controls the manifest too: digests match, the archive itself is the attack."""
    one = _seqs(src_root)[0]
    manifest = json.loads((dist / MANIFEST_FILE).read_text())
    entry = next(s for s in manifest["shards"] if s["component"] == "rgb" and s["split"] == one)
    original = next(s for s in _manifest(dist).shards if s.name == entry["name"])
    seq = entry["split"]
    kind, data, expect = _malicious_cases(seq, entry["contents"]["hash_list"])[case]
    entry["path"] = entry["path"].rsplit(".", 1)[0] + (".zip" if kind == "zip" else ".tar")
    entry.update(bytes=len(data), sha256=hashlib.sha256(data).hexdigest(), files=2)
    entry["contents"]["bytes_uncompressed"] = 8 << 20
    m = mirrors(dist)
    m.override = {MANIFEST_FILE: json.dumps(manifest).encode(), entry["path"]: data}
    sandbox = tmp_path / "sandbox"
    root = sandbox / "root"
    (sandbox / "outside").mkdir(parents=True)
    code = main(["download", one, "--root", str(root), "--mirror", m.url, "--quiet", "--components", "rgb"])
    assert code == 1
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and err[0].startswith(entry["name"] + ": ") and expect in err[0]
    # nothing outside the root, nothing of the evil shard inside it, no staging left
    assert sorted(p.name for p in sandbox.iterdir()) == ["outside", "root"]
    assert list((sandbox / "outside").iterdir()) == []
    assert not os.path.lexists("/tmp/monaco4d-evil")
    assert not (root / seq / "rgb" / "x").exists() and not os.path.lexists(root / seq / "l")
    got = _content_files(root)
    wanted = {r: b for r, b in _content_files(src_root, one).items() if r.count("/") < 3 or (
        r.split("/")[1] == "rgb" and _camera_info(src_root, one)[r.split("/")[2]][1] != "test")}
    replaced = {ln.split("  ", 1)[1] for ln in _hash_list(dist, original).splitlines()}
    assert got == {r: b for r, b in wanted.items() if r not in replaced}  # only genuine files arrived
    assert not any(p.is_symlink() for p in root.rglob("*"))
    staging = root / ".monaco4d" / "staging"
    assert not staging.exists() or list(staging.iterdir()) == []
    # every other shard installed and verifies
    assert verify_root(root, progress=False).problems == []


# ------------------------------------------------------------------------------ disk full


def test_disk_full_while_downloading(src_root: Path, dist: Path, tmp_path: Path, mirrors, monkeypatch,
                                     capsys) -> None:
    one = _seqs(src_root)[0]
    m = mirrors(dist)
    root = tmp_path / "root"
    budget = {"left": 60_000}
    real_open = open

    class FillingFile:
        def __init__(self, fh):
            self.fh = fh

        def write(self, b):
            if budget["left"] < len(b):
                raise OSError(errno.ENOSPC, "No space left on device")
            budget["left"] -= len(b)
            return self.fh.write(b)

        def __enter__(self):
            return self

        def __exit__(self, *exc):
            self.fh.close()

    def fake_open(path, mode="r", *a, **k):
        fh = real_open(path, mode, *a, **k)
        return FillingFile(fh) if str(path).endswith(".part") and ("a" in mode or "w" in mode) else fh

    monkeypatch.setattr(dl, "open", fake_open, raising=False)
    code = main(["download", one, "--root", str(root), "--mirror", m.url, "--quiet", "--workers", "1"])
    assert code == 1
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "disk full" in err[0] and "rerun" in err[0]
    parts = list((root / ".monaco4d" / "downloads").rglob("*.part"))
    # whatever was written is a valid prefix of its shard, kept for the resume
    for p in parts:
        rel = p.relative_to(root / ".monaco4d" / "downloads").as_posix()[: -len(".part")]
        assert (dist / rel).read_bytes().startswith(p.read_bytes())
    monkeypatch.undo()
    download([one], root, [m.url], opts=FAST)
    assert _content_files(root) == _content_files(src_root, one)
    assert verify_root(root, progress=False).problems == []


def test_disk_full_while_extracting(src_root: Path, dist: Path, tmp_path: Path, mirrors, monkeypatch) -> None:
    one = _seqs(src_root)[0]
    m = mirrors(dist)
    root = tmp_path / "root"
    real_fdopen = os.fdopen

    class Full(io.RawIOBase):
        def __init__(self, fh):
            self.fh = fh

        def write(self, b):
            raise OSError(errno.ENOSPC, "No space left on device")

        def close(self):
            self.fh.close()

    monkeypatch.setattr("monaco4d.archive.os.fdopen", lambda fd, mode="r", *a, **k: (
        Full(real_fdopen(fd, mode)) if mode == "wb" else real_fdopen(fd, mode, *a, **k)))
    with pytest.raises(DiskFullError, match="disk full while extracting"):
        download([one], root, [m.url], opts=DownloadOptions(**{**FAST.__dict__, "workers": 1}))
    assert _content_files(root) == {}
    assert not list((root / ".monaco4d" / "staging").rglob("*.*")) if (root / ".monaco4d" / "staging").exists() \
        else True


def test_not_enough_space_is_refused_upfront(src_root: Path, dist: Path, tmp_path: Path, mirrors, monkeypatch) -> None:
    one = _seqs(src_root)[0]
    m = mirrors(dist)
    monkeypatch.setattr(dl.shutil, "disk_usage", lambda p: shutil._ntuple_diskusage(10, 10, 10))
    with pytest.raises(DiskFullError, match="not enough free space"):
        download([one], tmp_path / "root", [m.url], opts=DownloadOptions(**{**FAST.__dict__,
                                                                              "check_space": True}))


# ------------------------------------------------------------------------------ stale state


def test_stale_part_file_is_discarded_after_digest_mismatch(src_root: Path, dist: Path, tmp_path: Path,
                                                            mirrors) -> None:
    one = _seqs(src_root)[0]
    m = mirrors(dist)
    shard = _biggest_shard(dist)
    root = tmp_path / "root"
    part = root / ".monaco4d" / "downloads" / (shard.path + ".part")
    part.parent.mkdir(parents=True)
    part.write_bytes(b"\0" * (shard.bytes // 2))  # a prefix that is not the shard's
    report = download([one], root, [m.url], opts=FAST)
    assert not report.failed
    assert [e["range"] for e in m.requests_for(shard.path)] == [f"bytes={shard.bytes // 2}-", None]
    assert _content_files(root) == _content_files(src_root, one)


def test_rehash_catches_same_size_same_mtime_corruption(src_root: Path, dist: Path, tmp_path: Path,
                                                        mirrors) -> None:
    one = _seqs(src_root)[0]
    m = mirrors(dist)
    root = tmp_path / "root"
    download([one], root, [m.url], opts=FAST)
    victim = root / one / "sequence.json"
    st = victim.stat()
    data = bytearray(victim.read_bytes())
    data[1] ^= 0x20
    victim.write_bytes(bytes(data))
    os.utime(victim, ns=(st.st_atime_ns, st.st_mtime_ns))  # a silent bit flip keeps size and mtime
    assert download([one], root, [m.url], opts=FAST).installed == []  # the cheap check cannot see it
    assert verify_root(root, progress=False).lines() == [f"{victim}: corrupt (sha256 mismatch)"]
    fixed = download([one], root, [m.url], opts=DownloadOptions(**{**FAST.__dict__, "rehash_existing": True}))
    assert fixed.installed == [f"{one}/meta-000"]
    assert verify_root(root, progress=False).problems == []


def test_gzip_shards_roundtrip(src_root: Path, tmp_path: Path, mirrors) -> None:
    one = _seqs(src_root)[0]
    dist = tmp_path / "dist"
    pack(src_root, dist, sequences=[one], compress=True, progress=False)
    assert all(s.path.endswith(".tar.gz") for s in _manifest(dist).shards)
    m = mirrors(dist)
    root = tmp_path / "root"
    report = download([one], root, [m.url], opts=FAST)
    assert not report.failed and report.bytes_fetched == sum(s.bytes for s in _manifest(dist).shards)
    assert _content_files(root) == _content_files(src_root, one)
    assert verify_root(root, progress=False).problems == []
