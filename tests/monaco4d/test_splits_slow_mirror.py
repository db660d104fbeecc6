"""The minimum-speed rule of ``monaco4d download``: a mirror that trickles is left like a stalled one.

Served by the loopback test mirror of ``test_splits_download`` with one more fault: a path can be
trickled (a few bytes, a pause, a few bytes ...), which never trips httpx's read timeout.
"""

from __future__ import annotations

import json
from pathlib import Path

import pytest
from test_splits_download import FAST, Mirror, _content_files, _hash_list, _manifest

from monaco4d.cli.main import main
from monaco4d.errors import Monaco4DError
from monaco4d.splits.download import DownloadOptions, _SpeedWindow, download
from monaco4d.splits.pack import pack
from monaco4d.splits.verify import verify_root

STEP, PAUSE = 4, 0.2  # the trickle: 4 bytes every 0.2 s, 20 B/s
# a 1 s window and 1000 B/s: the trickle is caught at the first chunk after a second
OPTS = DownloadOptions(**{**FAST.__dict__, "stall_timeout": 1.0, "min_speed": 1000})


class TrickleMirror(Mirror):
    """``Mirror`` whose bodies for the paths in ``trickle`` go out ``STEP`` bytes every ``PAUSE`` seconds."""

    def __init__(self, directory: Path):
        super().__init__(directory)
        self.trickle: dict[str, int | None] = {}  # path -> bytes trickled before full speed (None: all of them)

    def _send(self, h, entry: dict, data: bytes) -> None:
        if entry["path"] not in self.trickle:
            return super()._send(h, entry, data)
        slow = self.trickle[entry["path"]]
        head = data if slow is None else data[:slow]
        for i in range(0, len(head), STEP):
            if self.wake.is_set():  # the server is closing
                raise ConnectionResetError
            super()._send(h, entry, head[i:i + STEP])  # the socket writer is unbuffered: one write each
            self.wake.wait(PAUSE)
        super()._send(h, entry, data[len(head):])


@pytest.fixture()
def servers():
    made: list[TrickleMirror] = []

    def make(directory: Path) -> TrickleMirror:
        made.append(TrickleMirror(directory))
        return made[-1]

    yield make
    for m in made:
        m.close()


@pytest.fixture(scope="module")
def dist(tiny_root: Path, tmp_path_factory) -> Path:
    out = tmp_path_factory.mktemp("dist") / "dist"
    pack(tiny_root, out, shard_size=1_000_000, progress=False)
    return out


def _seq(root: Path) -> str:
    return json.loads((root / "monaco4d.json").read_text())["sequences"][0]


def _biggest(dist: Path):
    return max(_manifest(dist).shards, key=lambda s: s.bytes)


def _range_start(entry: dict) -> int:
    assert entry["status"] == 206 and entry["range"].startswith("bytes=") and entry["range"].endswith("-"), entry
    return int(entry["range"][len("bytes="):-1])


# ------------------------------------------------------------------------------ the rule itself


def test_speed_window_rule() -> None:
    # the case the rule is for: one byte every (window - 1) seconds never trips the read timeout
    w = _SpeedWindow(1024, 30.0, now=0.0)
    assert w.add(1, now=29.0) is None  # the window is not closed yet
    assert w.add(1, now=58.0) == "too slow: 0 B/s over the last 58 s (minimum 1024 B/s)"
    # a window that reached min_speed * seconds starts the next one; that one is judged on its own bytes
    w = _SpeedWindow(1000, 2.0, now=0.0)
    assert w.add(1500, now=1.0) is None
    assert w.add(600, now=2.0) is None  # 2100 bytes in 2 s
    assert w.add(100, now=3.0) is None
    assert w.add(100, now=4.5) == "too slow: 80 B/s over the last 2.5 s (minimum 1000 B/s)"
    # 0 disables it
    w = _SpeedWindow(0, 30.0, now=0.0)
    assert w.add(1, now=1000.0) is None


# ------------------------------------------------------------------------------ against mirrors


def test_trickling_mirror_is_left_and_the_next_resumes(tiny_root: Path, dist: Path, tmp_path: Path,
                                                       servers) -> None:
    seq = _seq(tiny_root)
    shard = _biggest(dist)
    slow, good = servers(dist), servers(dist)
    slow.trickle[shard.path] = None
    root = tmp_path / "root"
    report = download([seq], root, [slow.url, good.url], opts=OPTS)
    assert not report.failed and shard.name in report.installed
    first = slow.requests_for(shard.path)
    assert [e["range"] for e in first] == [None]
    rest = good.requests_for(shard.path)
    assert len(rest) == 1
    n = _range_start(rest[0])  # B resumes exactly where A's bytes end
    assert 0 < n <= first[0]["sent"]
    assert rest[0]["sent"] == shard.bytes - n
    assert report.fetched[shard.name] == shard.bytes  # n from A + the rest from B, nothing twice
    assert list(report.retried) == [shard.name] and len(report.retried[shard.name]) == 1  # A's one problem
    line = report.retried[shard.name][0]
    assert line.startswith(f"{slow.url}/{shard.path}: too slow: ") and "(minimum 1000 B/s)" in line
    assert line.endswith(f"after {n} of {shard.bytes} bytes")
    assert _content_files(root) == _content_files(tiny_root)
    assert verify_root(root, progress=False).problems == []


def test_only_a_trickling_mirror_fails_the_shard(tiny_root: Path, dist: Path, tmp_path: Path, servers,
                                                 capsys) -> None:
    seq = _seq(tiny_root)
    shard = _biggest(dist)
    slow = servers(dist)
    slow.trickle[shard.path] = None
    root = tmp_path / "root"
    code = main(["download", seq, "--root", str(root), "--mirror", slow.url, "--quiet", "--retries", "2",
                 "--stall-timeout", "1", "--min-speed", "1KB"])
    assert code == 1
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1
    assert err[0].startswith(f"{shard.name}: download failed on every mirror "
                             f"(last: {slow.url}/{shard.path}: too slow: ")
    assert "(minimum 1000 B/s)" in err[0]
    # bounded retries; the second attempt resumed from the first one's bytes
    reqs = slow.requests_for(shard.path)
    assert len(reqs) == 2 and reqs[0]["range"] is None
    k = _range_start(reqs[1])
    part = root / ".monaco4d" / "downloads" / (shard.path + ".part")
    assert 0 < k < part.stat().st_size
    assert part.read_bytes() == (dist / shard.path).read_bytes()[: part.stat().st_size]  # a valid prefix, kept
    # nothing of the shard reached the root; every other shard installed
    listing = [ln.split("  ", 1)[1] for ln in _hash_list(dist, shard).splitlines()]
    assert listing and not any((root / rel).exists() for rel in listing)
    assert not (root / shard.hash_list).exists()
    installed = json.loads((root / ".monaco4d" / "installed.json").read_text())["shards"]
    assert sorted(installed) == sorted(s.name for s in _manifest(dist).shards if s.name != shard.name)
    assert verify_root(root, progress=False).problems == []
    # a healthy mirror later fetches only the rest
    have = part.stat().st_size
    good = servers(dist)
    report = download([seq], root, [good.url], opts=OPTS)
    assert report.installed == [shard.name] and not report.failed
    assert [_range_start(e) for e in good.requests_for(shard.path)] == [have]
    assert _content_files(root) == _content_files(tiny_root)


def test_min_speed_zero_disables_the_rule(tiny_root: Path, dist: Path, tmp_path: Path, servers) -> None:
    seq = _seq(tiny_root)
    shard = _biggest(dist)
    slow = servers(dist)
    slow.trickle[shard.path] = 10 * STEP  # about 2 s at 20 B/s, then the rest at full speed
    root = tmp_path / "root"
    report = download([seq], root, [slow.url], opts=DownloadOptions(**{**OPTS.__dict__, "min_speed": 0}))
    assert not report.failed and report.retried == {} and shard.name in report.installed
    assert [e["range"] for e in slow.requests_for(shard.path)] == [None]
    assert report.fetched[shard.name] == shard.bytes
    assert _content_files(root) == _content_files(tiny_root)


@pytest.mark.parametrize("rate", ["-5", "fast", "1 parsec", "0.4"])
def test_bad_min_speed_is_one_line(tmp_path: Path, rate: str, capsys) -> None:
    root = tmp_path / "root"
    code = main(["download", "all", "--root", str(root), "--mirror", "http://127.0.0.1:9", "--quiet",
                 "--min-speed", rate])
    assert code == 1
    err = capsys.readouterr().err.strip().splitlines()
    assert err == [f"monaco4d download: error: --min-speed {rate!r}: not a rate in bytes per second "
                   "(examples: 1024, 1KB, 512KiB; 0 disables)"]
    assert not root.exists()


def test_negative_min_speed_in_the_api(tmp_path: Path) -> None:
    with pytest.raises(Monaco4DError, match="min_speed -1: must be >= 0"):
        download(["all"], tmp_path / "root", ["http://127.0.0.1:9"], opts=DownloadOptions(min_speed=-1))
    assert not (tmp_path / "root").exists()
