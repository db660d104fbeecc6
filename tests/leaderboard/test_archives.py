"""Every malicious-archive kind is rejected with a 4xx and nothing lands outside the upload sandbox."""

from __future__ import annotations

import io
import os
import tarfile
import zipfile
from pathlib import Path

import httpx
import pytest
from lbhelpers import ThreadServer, create_team, make_settings


def _tar(members) -> bytes:
    buf = io.BytesIO()
    with tarfile.open(fileobj=buf, mode="w") as tf:
        for info, data in members:
            tf.addfile(info, io.BytesIO(data) if data is not None else None)
    return buf.getvalue()


def _file(name: str, data: bytes = b"x") -> tuple[tarfile.TarInfo, bytes]:
    info = tarfile.TarInfo(name)
    info.size = len(data)
    return info, data


def _special(name: str, kind: bytes, **kw) -> tuple[tarfile.TarInfo, None]:
    info = tarfile.TarInfo(name)
    info.type = kind
    for k, v in kw.items():
        setattr(info, k, v)
    return info, None


def _zip(entries, compression=zipfile.ZIP_STORED) -> bytes:
    buf = io.BytesIO()
    with zipfile.ZipFile(buf, "w", compression=compression) as zf:
        for name, data in entries:
            zf.writestr(name, data)
    return buf.getvalue()


def _encrypted_zip() -> bytes:
    data = bytearray(_zip([("submission.json", b"{}")]))
    # set the "encrypted" flag bit in the local and central headers
    for sig, off in ((b"PK\x03\x04", 6), (b"PK\x01\x02", 8)):
        i = data.find(sig)
        data[i + off] |= 0x01
    return bytes(data)


MALICIOUS = {
    "absolute-path": lambda: _tar([_file("/tmp/m4d-evil-abs.png")]),
    "dotdot": lambda: _tar([_file("../../m4d-evil-dotdot.png")]),
    "nested-dotdot": lambda: _tar([_file("seq/../../m4d-evil-nested.png")]),
    "symlink": lambda: _tar([_special("link.png", tarfile.SYMTYPE, linkname="/etc/passwd")]),
    "symlink-then-write": lambda: _tar([_special("d", tarfile.SYMTYPE, linkname="/tmp"),
                                        _file("d/m4d-evil-through-link.png")]),
    "hardlink": lambda: _tar([_special("hard.png", tarfile.LNKTYPE, linkname="/etc/passwd")]),
    "char-device": lambda: _tar([_special("dev.png", tarfile.CHRTYPE, devmajor=1, devminor=3)]),
    "block-device": lambda: _tar([_special("blk.png", tarfile.BLKTYPE, devmajor=8, devminor=0)]),
    "fifo": lambda: _tar([_special("fifo.png", tarfile.FIFOTYPE)]),
    "too-many-members": lambda: _tar([_file(f"f{i}.png") for i in range(60)]),
    "member-too-large": lambda: _tar([_file("big.png", b"\0" * 300_000)]),
    "total-too-large": lambda: _tar([_file(f"b{i}.png", b"\1" * 150_000) for i in range(5)]),
    "zip-bomb-ratio": lambda: _zip([("bomb.png", b"\0" * 900_000)], zipfile.ZIP_DEFLATED),
    "zip-dotdot": lambda: _zip([("../m4d-evil-zip.png", b"x")]),
    "zip-absolute": lambda: _zip([("/tmp/m4d-evil-zipabs.png", b"x")]),
    "zip-encrypted": _encrypted_zip,
    "wrong-suffix": lambda: _tar([_file("run.sh", b"#!/bin/sh\n")]),
    "corrupt": lambda: b"PK\x03\x04" + os.urandom(200),
}


@pytest.fixture(scope="module")
def archive_server(tmp_path_factory, gt_phases):
    from leaderboard.app import create_app
    from leaderboard.db import upgrade

    tmp = tmp_path_factory.mktemp("arch")
    url = f"sqlite:///{tmp / 'lb.db'}"
    upgrade(url)
    token = create_team(url, "mallory", quota=1000)
    settings = make_settings(url, tmp / "data", gt_phases, workers=0, archive_max_members=50,
                             archive_max_member_bytes=200_000, archive_max_total_bytes=500_000, archive_max_ratio=50.0)
    with ThreadServer(create_app(settings)) as srv:
        srv.token, srv.data, srv.tmp = token, tmp / "data", tmp
        yield srv


@pytest.mark.parametrize("kind", sorted(MALICIOUS))
def test_malicious_archive_rejected(archive_server, kind):
    before = _snapshot(archive_server.tmp)
    payload = MALICIOUS[kind]()
    with httpx.Client(base_url=archive_server.url, headers={"Authorization": f"Bearer {archive_server.token}"}) as c:
        r = c.post("/api/submissions", files={"file": (f"{kind}.bin", payload, "application/octet-stream")})
        assert 400 <= r.status_code < 500, (kind, r.status_code, r.text)
        assert c.get("/api/submissions").json()["submissions"] == []
    # nothing written anywhere: no planted files, sandbox and uploads unchanged
    for name in ("m4d-evil-abs.png", "m4d-evil-dotdot.png", "m4d-evil-nested.png", "m4d-evil-through-link.png",
                 "m4d-evil-zip.png", "m4d-evil-zipabs.png"):
        assert not (Path("/tmp") / name).exists()
        assert not list(archive_server.tmp.parent.rglob(name))
    assert _snapshot(archive_server.tmp) == before
    assert list((archive_server.data / "submissions").iterdir()) == []
    assert list((archive_server.data / "uploads").iterdir()) == []


def _snapshot(root: Path) -> set[str]:
    return {str(p.relative_to(root)) for p in root.rglob("*") if not p.name.startswith("lb.db")}
