"""monaco4d pack: shard layout, manifest, reproducibility, test-GT withholding, bad input."""

from __future__ import annotations

import gzip
import hashlib
import json
import os
import shutil
import tarfile
from pathlib import Path

import pytest

from monaco4d.cli.main import main
from monaco4d.errors import FormatError, Monaco4DError
from monaco4d.schema import LAYERS, load_cameras, load_sequence_meta
from monaco4d.splits.manifest import (
    MANIFEST_FILE,
    format_hash_list,
    parse_hash_list,
    parse_manifest,
    shard_name,
)
from monaco4d.splits.pack import pack, parse_size
from monaco4d.splits.verify import verify_root


def _files(root: Path) -> dict[str, bytes]:
    return {p.relative_to(root).as_posix(): p.read_bytes() for p in sorted(root.rglob("*")) if p.is_file()}


def _load(dist: Path):
    return parse_manifest(dist / MANIFEST_FILE, json.loads((dist / MANIFEST_FILE).read_text()))


def _cams(root: Path, seq: str) -> dict:
    return {c.id: c for c in load_cameras(root / seq, load_sequence_meta(root / seq))}


@pytest.fixture(scope="module")
def packed(tiny_root: Path, tmp_path_factory) -> Path:
    out = tmp_path_factory.mktemp("packed") / "dist"
    pack(tiny_root, out, shard_size=300_000, progress=False)
    return out


def test_shards_cover_the_root_exactly_once(tiny_root: Path, packed: Path) -> None:
    manifest = _load(packed)
    seq = json.loads((tiny_root / "monaco4d.json").read_text())["sequences"][0]
    cams = _cams(tiny_root, seq)
    members: dict[str, bytes] = {}
    for s in manifest.shards:
        data = (packed / s.path).read_bytes()
        assert len(data) == s.bytes and hashlib.sha256(data).hexdigest() == s.sha256
        with tarfile.open(packed / s.path) as tf:
            infos = tf.getmembers()
            assert [i.name for i in infos[:-1]] == sorted(i.name for i in infos[:-1])  # sorted members
            assert infos[-1].name == s.hash_list  # the hash list travels last in its shard
            listing = parse_hash_list(s.hash_list, tf.extractfile(infos[-1]).read())
            assert len(infos) - 1 == s.files == len(listing)
            for info in infos:
                assert info.isreg() and info.mtime == 0 and info.uid == info.gid == 0
                assert info.uname == info.gname == "" and info.mode == 0o644
            for info in infos[:-1]:
                data = tf.extractfile(info).read()
                assert hashlib.sha256(data).hexdigest() == listing[info.name]
                assert info.name not in members
                members[info.name] = data
                parts = info.name.split("/")
                assert parts[0] == s.split == seq
                if s.component == "meta":
                    assert s.layer is None and s.modality is None and len(parts) == 2
                else:  # a layer file: the shard's key matches the camera it belongs to
                    layer, cam = parts[1], cams[parts[2]]
                    assert layer == s.layer and cam.modality == s.modality and cam.id in s.contents["cameras"]
                    assert s.component == ("test-gt" if cam.split == "test" else layer)
        assert s.contents["bytes_uncompressed"] == sum(len(members[n]) for n in listing)
    # every file of the root is in exactly one shard (the root index is rebuilt, not shipped)
    expected = {k: v for k, v in _files(tiny_root).items() if k != "monaco4d.json"}
    assert members == expected
    # the split summary agrees with the sequence
    info = manifest.splits[seq]
    meta = load_sequence_meta(tiny_root / seq)
    assert (info["section"], info["variation"], info["illumination"]) == (meta.section, meta.variation,
                                                                          meta.illumination)
    assert sum(info["cameras"].values()) == len(cams)
    assert info["bytes"] == sum(s.bytes for s in manifest.shards) and info["files"] == len(expected)
    assert manifest.test_gt == "included"


def test_shard_size_cuts_large_groups(tiny_root: Path, packed: Path) -> None:
    manifest = _load(packed)
    groups: dict[tuple, list] = {}
    for s in manifest.shards:
        groups.setdefault((s.split, s.component, s.layer, s.modality), []).append(s)
    assert any(len(v) > 1 for v in groups.values())  # 300 kB forces several shards for some key
    for key, shards in groups.items():
        assert [s.name for s in shards] == [shard_name(*key, i) for i in range(len(shards))]
        for s in shards[:-1]:
            assert s.contents["bytes_uncompressed"] <= 300_000


def test_packing_is_reproducible(tiny_root: Path, tmp_path: Path) -> None:
    a, b = tmp_path / "a", tmp_path / "b"
    pack(tiny_root, a, shard_size=1_000_000, progress=False, compress=True, workers=2)
    # the same content with other mtimes and permissions, packed by one worker, must not differ
    copy = tmp_path / "copy"
    shutil.copytree(tiny_root, copy)
    for p in copy.rglob("*"):
        if p.is_file():
            os.utime(p, (1_700_000_000, 1_700_000_000))
            p.chmod(0o600)
    pack(copy, b, shard_size=1_000_000, progress=False, compress=True, workers=1)
    fa, fb = _files(a), _files(b)
    assert fa.keys() == fb.keys() and len(fa) > 3
    for k in fa:
        assert fa[k] == fb[k], k
    # gzip header: mtime 0 and no embedded file name
    shard = next(p for p in a.rglob("*.tar.gz"))
    head = shard.read_bytes()[:10]
    assert head[:2] == b"\x1f\x8b" and head[4:8] == b"\0\0\0\0" and not head[3] & 0x08
    with gzip.open(shard) as fh, tarfile.open(fileobj=fh) as tf:
        assert tf.getmembers()


def test_exclude_test_gt(tiny_root: Path, tmp_path: Path) -> None:
    dist = tmp_path / "dist"
    manifest = pack(tiny_root, dist, exclude_test_gt=True, progress=False)
    seq = next(iter(manifest.splits))
    test_cams = {c.id for c in _cams(tiny_root, seq).values() if c.split == "test"}
    assert test_cams, "the tiny preset has test cameras"
    assert manifest.test_gt == "withheld" and all(s.component != "test-gt" for s in manifest.shards)
    for s in manifest.shards:
        with tarfile.open(dist / s.path) as tf:
            for name in tf.getnames():
                parts = name.split("/")
                assert not (len(parts) >= 4 and parts[1] in LAYERS and parts[2] in test_cams)
    assert json.loads((dist / MANIFEST_FILE).read_text())["test_gt"] == "withheld"


def test_repack_removes_stale_shards(tiny_root: Path, tmp_path: Path) -> None:
    dist = tmp_path / "dist"
    pack(tiny_root, dist, shard_size=200_000, progress=False)
    small = set(_files(dist))
    pack(tiny_root, dist, shard_size=10_000_000, progress=False)
    big = set(_files(dist))
    listed = {s.path for s in _load(dist).shards} | {MANIFEST_FILE}
    assert big == listed and small != big


def test_cli_pack(tiny_root: Path, tmp_path: Path, capsys) -> None:
    seq = json.loads((tiny_root / "monaco4d.json").read_text())["sequences"][0]
    out = tmp_path / "dist"
    assert main(["pack", str(tiny_root), "--out", str(out), "--shard-size", "5MB", "--sequences", seq,
                 "--quiet"]) == 0
    assert "1 splits" in capsys.readouterr().out
    assert main(["pack", str(tiny_root), "--out", str(out), "--sequences", "nope", "--quiet"]) == 1
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "no sequence nope" in err[0]
    assert main(["pack", str(tiny_root), "--out", str(out), "--shard-size", "lots", "--quiet"]) == 1
    assert "invalid size" in capsys.readouterr().err


def test_pack_refuses_symlinks_and_unknown_cameras(tiny_root: Path, tmp_path: Path) -> None:
    root = tmp_path / "root"
    shutil.copytree(tiny_root, root)
    seq = json.loads((root / "monaco4d.json").read_text())["sequences"][0]
    link = root / seq / "rgb" / "evil.png"
    (root / seq / "rgb" / "zz").mkdir()
    link.symlink_to("/etc/passwd")
    with pytest.raises(FormatError, match="symbolic links cannot be packed|only regular files"):
        pack(root, tmp_path / "d1", progress=False)
    link.unlink()
    (root / seq / "rgb" / "zz" / "000000.png").write_bytes(b"x")
    with pytest.raises(FormatError, match="camera 'zz' is not listed"):
        pack(root, tmp_path / "d2", progress=False)
    with pytest.raises(Monaco4DError, match="must not be inside the dataset root"):
        pack(tiny_root, tiny_root / "dist", progress=False)
    assert not (tiny_root / "dist").exists()


def test_parse_size() -> None:
    assert parse_size("2GB") == 2_000_000_000
    assert parse_size("512MiB") == 512 * 2**20
    assert parse_size("1.5k") == 1500
    assert parse_size("1000") == 1000
    for bad in ("", "GB", "-1", "0", "2 parsecs"):
        with pytest.raises(Monaco4DError):
            parse_size(bad)


def test_hash_list_roundtrip_and_sha256sum_format() -> None:
    entries = {"b/x.png": "a" * 64, "a/y.exr": "0" * 64}
    text = format_hash_list(entries)
    assert text.decode().splitlines() == [f"{'0' * 64}  a/y.exr", f"{'a' * 64}  b/x.png"]
    assert parse_hash_list("h", text) == entries
    for bad in (b"zz  a\n", f"{'0' * 64}  ../x\n".encode(), f"{'0' * 64}  /abs\n".encode(),
                f"{'0' * 64} one-space\n".encode()):
        with pytest.raises(FormatError):
            parse_hash_list("h", bad)


def test_manifest_from_a_mirror_is_validated(packed: Path) -> None:
    good = json.loads((packed / MANIFEST_FILE).read_text())
    assert parse_manifest("m", good).shards

    def broken(mutate) -> dict:
        obj = json.loads(json.dumps(good))
        mutate(obj)
        return obj

    cases = {
        "format": lambda o: o.update(format="zip"),
        "version": lambda o: o.update(version="2.0"),
        "path": lambda o: o["shards"][0].update(path="../../etc/x.tar"),
        "sha256": lambda o: o["shards"][0].update(sha256="XYZ"),
        "bytes": lambda o: o["shards"][0].update(bytes=-1),
        "split": lambda o: o["shards"][0].update(split="other"),
        "name": lambda o: o["shards"][1].update(name=o["shards"][0]["name"]),
        "suffix": lambda o: o["shards"][0].update(path=o["shards"][0]["path"] + ".exe"),
    }
    for field, mutate in cases.items():
        with pytest.raises(FormatError) as exc:
            parse_manifest("https://mirror/manifest.json", broken(mutate))
        assert str(exc.value).startswith("https://mirror/manifest.json: ") and "\n" not in str(exc.value), field


def test_verify_needs_hash_lists(tiny_root: Path, capsys) -> None:
    with pytest.raises(Monaco4DError, match="no hash lists"):
        verify_root(tiny_root, progress=False)
    assert main(["verify", str(tiny_root), "--quiet"]) == 1
    assert len(capsys.readouterr().err.strip().splitlines()) == 1
