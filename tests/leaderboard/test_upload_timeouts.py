"""Stalled and trickling uploads: 408, no row, no temp file, no quota used, the server keeps serving."""

from __future__ import annotations

import json
import select
import socket
import time

import httpx
import pytest
from lbhelpers import ThreadServer, create_team, make_settings, upload

BOUNDARY = "m4dtimeout"


@pytest.fixture
def make_server(sqlite_url, tmp_path, gt_phases):
    """A live server (no scoring threads) with the given upload time limits; one team with quota 1."""
    from leaderboard.app import create_app

    servers = []

    def make(**limits) -> ThreadServer:
        token = create_team(sqlite_url, "slowpoke", quota=1)
        srv = ThreadServer(create_app(make_settings(sqlite_url, tmp_path / "data", gt_phases, workers=0, **limits)))
        srv.__enter__()
        servers.append(srv)
        srv.token, srv.data = token, tmp_path / "data"
        return srv

    yield make
    for srv in servers:
        srv.__exit__(None, None, None)


def _open_upload(srv: ThreadServer, first_body_bytes: bytes, content_length: int = 100_000) -> socket.socket:
    """Raw HTTP/1.1: the request headers and the start of a multipart body, nothing more."""
    host, port = srv.url.removeprefix("http://").split(":")
    sock = socket.create_connection((host, int(port)), timeout=30)
    head = (f"POST /api/submissions HTTP/1.1\r\nHost: {host}\r\nAuthorization: Bearer {srv.token}\r\n"
            f"Content-Type: multipart/form-data; boundary={BOUNDARY}\r\nContent-Length: {content_length}\r\n\r\n")
    sock.sendall(head.encode() + first_body_bytes)
    return sock


def _part_head() -> bytes:
    return (f'--{BOUNDARY}\r\nContent-Disposition: form-data; name="file"; filename="slow.tar"\r\n'
            "Content-Type: application/x-tar\r\n\r\n").encode()


def _read_response(sock: socket.socket) -> tuple[int, dict[str, str], dict]:
    """Read until the server closes the connection (it must: the body was never finished)."""
    data = b""
    while chunk := sock.recv(65536):
        data += chunk
    head, _, body = data.partition(b"\r\n\r\n")
    lines = head.decode("latin-1").split("\r\n")
    headers = {k.strip().lower(): v.strip() for k, _, v in (line.partition(":") for line in lines[1:])}
    return int(lines[0].split()[1]), headers, json.loads(body)


def _nothing_left(srv: ThreadServer) -> None:
    assert list((srv.data / "uploads").iterdir()) == []  # the partial .incoming-* file is gone
    assert list((srv.data / "submissions").iterdir()) == []
    with httpx.Client(base_url=srv.url, headers={"Authorization": f"Bearer {srv.token}"}, timeout=30) as c:
        assert c.get("/api/submissions").json()["submissions"] == []
        assert c.get("/api/me").json()["used_today"] == 0


def test_stalled_upload_gets_408_and_leaves_nothing(make_server, submission_tar):
    srv = make_server(upload_idle_timeout_s=1)
    sock = _open_upload(srv, _part_head() + b"\0" * 4096)
    try:
        assert httpx.get(f"{srv.url}/healthz", timeout=30).json()["status"] == "ok"  # served beside the stall
        status, headers, body = _read_response(sock)  # the client sends nothing more
    finally:
        sock.close()
    assert status == 408
    assert body == {"detail": "upload stalled: no data for 1 s"}
    assert headers["connection"] == "close"
    _nothing_left(srv)
    # the quota slot (limit 1) is still free: a complete upload is accepted
    with httpx.Client(base_url=srv.url, headers={"Authorization": f"Bearer {srv.token}"}, timeout=30) as c:
        assert upload(c, submission_tar).status_code == 202
        assert c.get("/api/me").json()["used_today"] == 1


def test_trickling_upload_hits_the_total_deadline(make_server):
    srv = make_server(upload_max_seconds=2)  # idle limit stays at its 60 s default
    sock = _open_upload(srv, _part_head())
    sent, healthy = 0, False
    try:
        give_up = time.monotonic() + 60  # generous: the server must answer long before this
        while time.monotonic() < give_up:
            readable, _, _ = select.select([sock], [], [], 0.3)
            if readable:
                break
            try:
                sock.sendall(b"\0")
            except OSError:  # the server closed while we were sending: its answer is still readable
                break
            sent += 1
            if sent == 2:
                healthy = httpx.get(f"{srv.url}/healthz", timeout=30).json()["status"] == "ok"
        status, headers, body = _read_response(sock)
    finally:
        sock.close()
    assert healthy and sent >= 2
    assert status == 408
    assert body == {"detail": "upload too slow: the whole body must arrive within 2 s"}
    _nothing_left(srv)
    assert httpx.get(f"{srv.url}/healthz", timeout=30).json()["status"] == "ok"


def test_timeouts_are_settings():
    from leaderboard.config import Settings

    s = Settings()
    assert (s.upload_idle_timeout_s, s.upload_max_seconds) == (60.0, 3600.0)
    with pytest.raises(ValueError):
        Settings(upload_idle_timeout_s=0)
