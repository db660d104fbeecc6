"""Download throughput on loopback (MB/s) against floors measured in the same run.

    python benchmarks/bench_download.py [--mb 128] [--workers 1 2 4]

Builds a synthetic dataset root of incompressible layer files (``--mb`` in total), packs it with
``monaco4d pack``'s code, serves the dist from a threaded ``http.server`` on 127.0.0.1 that answers
with ``sendfile`` and Range support, then times ``monaco4d.splits.download.download`` (fetch, sha256,
safe extraction, hash-list check, install) for each worker count. Floors, same data, same run:

- raw socket: one loopback TCP stream, ``sendfile`` -> ``recv_into`` (bytes discarded);
- raw socket + file: the same stream written to a file (what a download must at least do);
- httpx stream: one GET of the largest shard through httpx ``iter_raw`` (bytes discarded);
- file copy: ``shutil.copyfile`` of every shard (the install moves extracted files, it does not copy);
- sha256: ``hashlib`` over every shard once (download hashes each byte twice: archive + files).
"""

from __future__ import annotations

import argparse
import hashlib
import os
import shutil
import socket
import sys
import tempfile
import threading
import time
from http.server import BaseHTTPRequestHandler, ThreadingHTTPServer
from pathlib import Path
from urllib.parse import unquote, urlparse

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from monaco4d.cameras import Camera, intrinsics_from_hfov, look_at  # noqa: E402
from monaco4d.schema import Instance, SequenceMeta, cameras_to_json, write_json  # noqa: E402
from monaco4d.splits.download import DownloadOptions, download  # noqa: E402
from monaco4d.splits.pack import pack  # noqa: E402


def build_root(root: Path, total_mb: int, file_kb: int = 512) -> int:
    """A one-sequence root: 4 trackside cameras x rgb/depth of random bytes. Returns bytes written."""
    seq = "bench-v1-day"
    n_files = max(8, total_mb * 1024 // file_kb)
    cams_n, layers = 4, ("rgb", "depth")
    frames = max(1, n_files // (cams_n * len(layers)))
    K = intrinsics_from_hfov(60.0, 64, 48)
    cams = [Camera(f"ts{i:02d}", "trackside", "train" if i else "test", 64, 48, np.repeat(K[None], frames, 0),
                   np.repeat(look_at([i, -10, 3], [i, 0, 3])[None], frames, 0), 0, frames - 1) for i in range(cams_n)]
    meta = SequenceMeta(seq, "bench", "v1", "day", 30.0, frames, [Instance(1, "car_1", "car")],
                        provenance={"generator": "benchmarks.bench_download"})
    write_json(root / "monaco4d.json", {"format": "monaco4d", "version": "1.0", "sequences": [seq]})
    write_json(root / seq / "sequence.json", meta.to_json())
    write_json(root / seq / "cameras.json", cameras_to_json(cams))
    rng = np.random.default_rng(0)
    total = 0
    for layer, ext in zip(layers, ("png", "exr"), strict=True):
        for cam in cams:
            d = root / seq / layer / cam.id
            d.mkdir(parents=True, exist_ok=True)
            for t in range(frames):
                data = rng.bytes(file_kb * 1024)
                (d / f"{t:06d}.{ext}").write_bytes(data)
                total += len(data)
    return total


class _Handler(BaseHTTPRequestHandler):
    protocol_version = "HTTP/1.1"
    directory = Path(".")

    def log_message(self, *args) -> None:
        pass

    def do_GET(self) -> None:  # noqa: N802
        path = (self.directory / unquote(urlparse(self.path).path).lstrip("/")).resolve()
        if not path.is_file():
            self.send_response(404)
            self.send_header("Content-Length", "0")
            self.end_headers()
            return
        size = path.stat().st_size
        start = 0
        rng = self.headers.get("Range")
        if rng and rng.startswith("bytes=") and rng.endswith("-"):
            start = int(rng[6:-1])
            self.send_response(206)
            self.send_header("Content-Range", f"bytes {start}-{size - 1}/{size}")
        else:
            self.send_response(200)
        self.send_header("Content-Length", str(size - start))
        self.end_headers()
        self.wfile.flush()
        with open(path, "rb") as fh:
            self.connection.sendfile(fh, start, size - start)


def serve(directory: Path) -> tuple[ThreadingHTTPServer, str]:
    handler = type("H", (_Handler,), {"directory": directory})
    server = ThreadingHTTPServer(("127.0.0.1", 0), handler)
    server.daemon_threads = True
    threading.Thread(target=server.serve_forever, args=(0.05,), daemon=True).start()
    return server, f"http://127.0.0.1:{server.server_address[1]}"


def raw_socket_floor(files: list[Path], out_dir: Path | None) -> float:
    """Seconds to push every file through one loopback TCP connection (optionally into files)."""
    lsock = socket.socket()
    lsock.bind(("127.0.0.1", 0))
    lsock.listen(1)
    sizes = [f.stat().st_size for f in files]

    def sender() -> None:
        conn, _ = lsock.accept()
        with conn:
            for f in files:
                with open(f, "rb") as fh:
                    conn.sendfile(fh)

    th = threading.Thread(target=sender)
    th.start()
    buf = bytearray(1 << 20)
    view = memoryview(buf)
    t0 = time.perf_counter()
    with socket.create_connection(lsock.getsockname()) as s:
        for i, size in enumerate(sizes):
            out = open(out_dir / f"{i}.bin", "wb") if out_dir else None  # noqa: SIM115
            left = size
            while left:
                n = s.recv_into(view, min(left, len(buf)))
                if out:
                    out.write(view[:n])
                left -= n
            if out:
                out.close()
    dt = time.perf_counter() - t0
    th.join()
    lsock.close()
    return dt


def httpx_floor(url: str) -> tuple[int, float]:
    import httpx

    n = 0
    with httpx.Client(timeout=60) as c:  # client set-up (TLS context) is not part of the floor
        t0 = time.perf_counter()
        with c.stream("GET", url) as r:
            for chunk in r.iter_raw():
                n += len(chunk)
        return n, time.perf_counter() - t0


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--mb", type=int, default=128, help="dataset size in MB (default 128)")
    ap.add_argument("--workers", type=int, nargs="+", default=[1, 2, 4])
    ap.add_argument("--shard-size", type=int, default=16_000_000)
    ap.add_argument("--repeat", type=int, default=2, help="runs per figure, best printed")
    args = ap.parse_args()
    with tempfile.TemporaryDirectory(prefix="bench-download-") as tmp:
        tmp = Path(tmp)
        raw = build_root(tmp / "root", args.mb)
        t0 = time.perf_counter()
        manifest = pack(tmp / "root", tmp / "dist", shard_size=args.shard_size, progress=False)
        t_pack = time.perf_counter() - t0
        shards = [tmp / "dist" / s.path for s in manifest.shards]
        total = sum(s.bytes for s in manifest.shards)
        mb = total / 1e6
        print(f"dataset: {raw / 1e6:.1f} MB in {len(shards)} shards ({mb:.1f} MB of tar); "
              f"CPU cores: {os.cpu_count()}")
        print(f"pack:                         {mb / t_pack:8.1f} MB/s")
        server, url = serve(tmp / "dist")
        try:
            floors = {}
            reps = range(max(1, args.repeat))
            floors["raw socket (discard)"] = mb / min(raw_socket_floor(shards, None) for _ in reps)
            sink = tmp / "sink"
            sink.mkdir()
            floors["raw socket -> file"] = mb / min(raw_socket_floor(shards, sink) for _ in reps)
            shutil.rmtree(sink)
            big = max(manifest.shards, key=lambda s: s.bytes)
            floors["httpx single GET (discard)"] = max(n / 1e6 / dt for n, dt in
                                                       (httpx_floor(f"{url}/{big.path}") for _ in reps))
            t0 = time.perf_counter()
            for i, f in enumerate(shards):
                shutil.copyfile(f, tmp / f"copy{i}")
            floors["file copy"] = mb / (time.perf_counter() - t0)
            for i in range(len(shards)):
                (tmp / f"copy{i}").unlink()
            t0 = time.perf_counter()
            for f in shards:
                h = hashlib.sha256()
                with open(f, "rb") as fh:
                    while block := fh.read(1 << 20):
                        h.update(block)
            floors["sha256"] = mb / (time.perf_counter() - t0)
            for name, v in floors.items():
                print(f"floor {name:26s} {v:8.1f} MB/s")
            ref = floors["raw socket -> file"]
            for w in args.workers:
                dest = tmp / f"dl{w}"
                opts = DownloadOptions(workers=w, progress=False, check_space=False)
                dt = float("inf")
                for _ in range(max(1, args.repeat)):
                    t0 = time.perf_counter()
                    report = download(["all"], dest, [url], opts=opts)
                    dt = min(dt, time.perf_counter() - t0)
                    assert not report.failed, report.failed
                    assert report.bytes_fetched == total
                    shutil.rmtree(dest)
                print(f"download --workers {w}:          {mb / dt:8.1f} MB/s  "
                      f"({mb / dt / ref:.2f}x raw socket->file, end to end: fetch+sha256+extract+verify+install)")
        finally:
            server.shutdown()
            server.server_close()
    return 0


if __name__ == "__main__":
    sys.exit(main())
