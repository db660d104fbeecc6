"""monaco4d download over an earlier release: files a shard no longer holds, shards a release drops.

Release 1 is the `tiny` root packed as is; release 2 is a copy with some files deleted, re-packed
into a fresh dist directory. Both are served by the loopback test mirror of
``test_splits_download`` and downloaded into the same root.
"""

# ruff: noqa: F811 - the `mirrors` fixture is imported from test_splits_download; pytest passes it by name
from __future__ import annotations

import json
import shutil
import tarfile
from pathlib import Path

import pytest
from test_splits_download import FAST, _content_files, _manifest, mirrors  # noqa: F401 - fixture

from monaco4d.cli.main import main
from monaco4d.splits.download import download, select_shards
from monaco4d.splits.manifest import hash_list_path
from monaco4d.splits.pack import pack
from monaco4d.splits.verify import verify_root

SMALL = 200_000  # release 1 of the whole-shard tests: rgb-trackside-000..-00N, rgb-hemisphere-000..-001
DROP_FRAMES = ("000010.png", "000011.png")  # of rgb/ts000 in release 2


def _seq(root: Path) -> str:
    return json.loads((root / "monaco4d.json").read_text())["sequences"][0]


def _release(src: Path, out: Path, drop: list[str], **pack_args) -> Path:
    """Copy ``src`` without the root-relative files ``drop`` and pack it into ``out``; returns the dist."""
    root = out / "root"
    shutil.copytree(src, root)
    for rel in drop:
        (root / rel).unlink()
    dist = out / "dist"
    pack(root, dist, progress=False, **pack_args)
    return dist


@pytest.fixture(scope="module")
def releases(tiny_root: Path, tmp_path_factory) -> dict[str, Path]:
    seq = _seq(tiny_root)
    base = tmp_path_factory.mktemp("releases")
    gone_cams = [f"{seq}/rgb/{cam}/{p.name}" for cam in ("ts006", "ts007")
                 for p in sorted((tiny_root / seq / "rgb" / cam).iterdir())]
    return {
        "r1": _release(tiny_root, base / "r1", []),
        "r2": _release(tiny_root, base / "r2", [f"{seq}/rgb/ts000/{f}" for f in DROP_FRAMES]),
        "r1-small": _release(tiny_root, base / "r1-small", [], shard_size=SMALL),
        "r2-merged": _release(tiny_root, base / "r2-merged", gone_cams),  # one shard per key again
        "r1-hosted": _release(tiny_root, base / "r1-hosted", [], exclude_test_gt=True),
    }


def _expected(dist: Path, seq: str, components, modalities) -> dict[str, bytes]:
    """root-relative path -> bytes of every file the selected shards of ``dist`` hold (hash lists left out)."""
    out = {}
    for s in select_shards(_manifest(dist), [seq], components, modalities):
        with tarfile.open(dist / s.path) as tf:
            for member in tf.getmembers():
                if member.name != s.hash_list:
                    out[member.name] = tf.extractfile(member).read()
    return out


def _records(root: Path) -> dict[str, dict]:
    return json.loads((root / ".monaco4d" / "installed.json").read_text())["shards"]


def _shard_names(dist: Path, seq: str, sel) -> list[str]:
    return [s.name for s in select_shards(_manifest(dist), [seq], *sel)]


def _hash_lists(root: Path) -> set[str]:
    return {p.relative_to(root).as_posix() for p in (root / ".monaco4d" / "hashes").rglob("*.sha256")}


def _assert_state(root: Path, dist: Path, seq: str, components, modalities, user: dict[str, bytes]) -> None:
    """The root holds exactly the release's selected files plus the user's, records and hash lists match."""
    want = select_shards(_manifest(dist), [seq], components, modalities)
    assert _content_files(root) == {**_expected(dist, seq, components, modalities), **user}
    recs = _records(root)
    assert {n: r["sha256"] for n, r in recs.items()} == {s.name: s.sha256 for s in want}
    assert _hash_lists(root) == {s.hash_list for s in want}
    assert verify_root(root, progress=False).problems == []


# ------------------------------------------------------------------------------ a shard loses files


def test_new_release_of_a_shard_removes_dropped_files(releases, tmp_path: Path, mirrors, capsys) -> None:
    seq = _seq(releases["r1"].parent / "root")
    sel = (["rgb"], ["trackside"])
    root = tmp_path / "root"
    download([seq], root, [mirrors(releases["r1"]).url], *sel, opts=FAST)
    dropped = [root / seq / "rgb" / "ts000" / f for f in DROP_FRAMES]
    assert all(p.is_file() for p in dropped)
    user = {f"{seq}/notes.txt": b"my own notes\n"}
    (root / seq / "notes.txt").write_bytes(user[f"{seq}/notes.txt"])

    m2 = mirrors(releases["r2"])
    code = main(["download", seq, "--root", str(root), "--mirror", m2.url, "--quiet", "--components", "rgb",
                 "--modalities", "trackside"])
    out = capsys.readouterr()
    assert code == 0 and out.err == ""
    assert "1 shard(s) installed" in out.out and "0 removed" in out.out and "2 obsolete file(s) deleted" in out.out
    assert not any(p.exists() for p in dropped)
    assert (root / seq / "rgb" / "ts000" / "000009.png").is_file()
    _assert_state(root, releases["r2"], seq, *sel, user)
    assert main(["verify", str(root), "--quiet"]) == 0
    # only the changed shard was fetched again
    assert [e["path"] for e in m2.log if e["path"] != "manifest.json"] == [f"{seq}/rgb-trackside-000.tar"]


def test_failed_install_of_the_new_release_keeps_the_old_one(releases, tmp_path: Path, mirrors) -> None:
    seq = _seq(releases["r1"].parent / "root")
    sel = (["rgb"], ["trackside"])
    root = tmp_path / "root"
    download([seq], root, [mirrors(releases["r1"]).url], *sel, opts=FAST)
    before = _content_files(root)
    bad = mirrors(releases["r2"])
    bad.corrupt.add(f"{seq}/rgb-trackside-000.tar")  # sha mismatch on every try
    report = download([seq], root, [bad.url], *sel, opts=FAST)
    assert list(report.failed) == [f"{seq}/rgb-trackside-000"] and "sha256 mismatch" in report.failed[
        f"{seq}/rgb-trackside-000"]
    assert report.files_removed == 0 and report.removed == []
    assert _content_files(root) == before  # 000010/000011 included, byte-identical to release 1
    r1 = {s.name: s.sha256 for s in _manifest(releases["r1"]).shards}
    assert _records(root)[f"{seq}/rgb-trackside-000"]["sha256"] == r1[f"{seq}/rgb-trackside-000"]
    assert verify_root(root, progress=False).problems == []
    # a good mirror then completes the update
    report = download([seq], root, [mirrors(releases["r2"]).url], *sel, opts=FAST)
    assert report.installed == [f"{seq}/rgb-trackside-000"] and report.files_removed == len(DROP_FRAMES)
    _assert_state(root, releases["r2"], seq, *sel, {})


def test_clean_up_waits_while_another_shard_of_the_split_fails(releases, tmp_path: Path, mirrors) -> None:
    """The updated shard installs, but its split has a failure: its dropped files stay, pending in
    installed.json, until a run in which the whole split succeeds deletes them."""
    seq = _seq(releases["r1"].parent / "root")
    root = tmp_path / "root"
    download([seq], root, [mirrors(releases["r1"]).url], ["rgb"], ["trackside"], opts=FAST)
    dropped = [f"{seq}/rgb/ts000/{f}" for f in DROP_FRAMES]
    sel = (["rgb"], ["trackside", "hemisphere"])
    bad = mirrors(releases["r2"])
    bad.status_for[f"{seq}/rgb-hemisphere-000.tar"] = 503
    report = download([seq], root, [bad.url], *sel, opts=FAST)
    assert report.installed == [f"{seq}/rgb-trackside-000"] and list(report.failed) == [f"{seq}/rgb-hemisphere-000"]
    assert report.files_removed == 0 and all((root / rel).is_file() for rel in dropped)
    assert _records(root)[f"{seq}/rgb-trackside-000"]["obsolete"] == dropped
    assert verify_root(root, progress=False).problems == []  # pending files are no hash list's: not checked
    report = download([seq], root, [mirrors(releases["r2"]).url], *sel, opts=FAST)
    assert report.installed == [f"{seq}/rgb-hemisphere-000"] and report.files_removed == len(DROP_FRAMES)
    assert "obsolete" not in _records(root)[f"{seq}/rgb-trackside-000"]
    _assert_state(root, releases["r2"], seq, *sel, {})


# ------------------------------------------------------------------------------ a release drops shards


def test_release_that_drops_shards_removes_them_within_the_selection(releases, tmp_path: Path, mirrors) -> None:
    seq = _seq(releases["r1"].parent / "root")
    r1, r2 = releases["r1-small"], releases["r2-merged"]
    old = {s.name for s in select_shards(_manifest(r1), [seq], ["rgb"], ["trackside", "hemisphere"])}
    assert {f"{seq}/rgb-trackside-001", f"{seq}/rgb-hemisphere-001"} <= old  # the packing really split them
    root = tmp_path / "root"
    download([seq], root, [mirrors(r1).url], ["rgb"], ["trackside", "hemisphere"], opts=FAST)
    user = {f"{seq}/notes.txt": b"notes\n", f"{seq}/rgb/ts006/mine.txt": b"kept beside dropped frames\n",
            "elsewhere/keep.txt": b"outside every split\n"}
    for rel, data in user.items():
        (root / rel).parent.mkdir(parents=True, exist_ok=True)
        (root / rel).write_bytes(data)
    # a tampered record naming paths outside its split must not make download delete them
    recs_path = root / ".monaco4d" / "installed.json"
    data = json.loads(recs_path.read_text())
    data["shards"][f"{seq}/rgb-trackside-001"]["files"]["elsewhere/keep.txt"] = [1, 1]
    data["shards"][f"{seq}/rgb-trackside-001"]["files"][f"{seq}/../elsewhere/keep.txt"] = [1, 1]
    recs_path.write_text(json.dumps(data))

    # release 2, trackside only: the old trackside -001.. go, the hemisphere ones are not asked about
    report = download([seq], root, [mirrors(r2).url], ["rgb"], ["trackside"], opts=FAST)
    gone_ts = sorted(n for n in old if "-trackside-" in n and not n.endswith("-000"))
    assert not report.failed and report.removed == gone_ts
    assert report.installed == [f"{seq}/rgb-trackside-000"]
    assert not (root / seq / "rgb" / "ts007").exists()  # emptied directory pruned
    assert sorted(p.name for p in (root / seq / "rgb" / "ts006").iterdir()) == ["mine.txt"]
    recs = _records(root)
    assert all(n in recs for n in old if "-hemisphere-" in n)  # out of the selection: kept as they were
    assert not any(n in recs for n in gone_ts)
    assert not {hash_list_path(n) for n in gone_ts} & _hash_lists(root)
    assert verify_root(root, progress=False).problems == []

    # now the hemisphere too: its files moved from -001 into the new -000 and must survive the clean-up
    report = download([seq], root, [mirrors(r2).url], ["rgb"], ["trackside", "hemisphere"], opts=FAST)
    assert report.installed == [f"{seq}/rgb-hemisphere-000"]
    assert report.removed == sorted(n for n in old if "-hemisphere-" in n and not n.endswith("-000"))
    _assert_state(root, r2, seq, ["rgb"], ["trackside", "hemisphere"], user)


def test_resharding_moves_files_between_shards_without_losing_them(releases, tmp_path: Path, mirrors) -> None:
    """One big -000 replaced by a smaller -000 plus new -001..: the files -000 gives up now belong to
    shards installed in parallel, so its clean-up must leave them (whatever order the workers take)."""
    seq = _seq(releases["r1"].parent / "root")
    sel = (["rgb"], ["trackside", "hemisphere"])
    root = tmp_path / "root"
    download([seq], root, [mirrors(releases["r1"]).url], *sel, opts=FAST)
    report = download([seq], root, [mirrors(releases["r1-small"]).url], *sel, opts=FAST)
    assert not report.failed and report.removed == [] and report.files_removed == 0
    _assert_state(root, releases["r1-small"], seq, *sel, {})


def test_dropped_shards_stay_while_a_shard_of_their_split_fails(releases, tmp_path: Path, mirrors,
                                                                 capsys) -> None:
    seq = _seq(releases["r1"].parent / "root")
    r1, r2 = releases["r1-small"], releases["r2-merged"]
    sel = (["rgb"], ["trackside"])
    root = tmp_path / "root"
    download([seq], root, [mirrors(r1).url], *sel, opts=FAST)
    before = _content_files(root)
    bad = mirrors(r2)
    bad.corrupt.add(f"{seq}/rgb-trackside-000.tar")  # the new home of the dropped shards' files
    report = download([seq], root, [bad.url], *sel, opts=FAST)
    assert list(report.failed) == [f"{seq}/rgb-trackside-000"] and report.removed == []
    assert _content_files(root) == before
    assert set(_records(root)) == {s.name for s in select_shards(_manifest(r1), [seq], *sel)}
    assert verify_root(root, progress=False).problems == []
    capsys.readouterr()
    code = main(["download", seq, "--root", str(root), "--mirror", mirrors(r2).url, "--quiet",
                 "--components", "rgb", "--modalities", "trackside"])
    out = capsys.readouterr()
    gone = sorted(set(_shard_names(r1, seq, sel)) - set(_shard_names(r2, seq, sel)))
    assert code == 0 and out.err == "" and gone
    assert [ln for ln in out.out.splitlines() if "removed (" in ln] == [
        f"{n}: removed (no longer in the release)" for n in gone]
    assert f"{len(gone)} removed, 0 failed" in out.out
    _assert_state(root, r2, seq, *sel, {})


def test_records_of_older_toolkits_use_the_previous_manifest(releases, tmp_path: Path, mirrors) -> None:
    """installed.json written before records held layer/modality: the manifest copy tells them."""
    seq = _seq(releases["r1"].parent / "root")
    r1, r2 = releases["r1-small"], releases["r2-merged"]
    sel = (["rgb"], ["trackside"])
    root = tmp_path / "root"
    download([seq], root, [mirrors(r1).url], *sel, opts=FAST)
    path = root / ".monaco4d" / "installed.json"
    data = json.loads(path.read_text())
    for rec in data["shards"].values():
        del rec["layer"], rec["modality"]
    path.write_text(json.dumps(data))
    report = download([seq], root, [mirrors(r2).url], *sel, opts=FAST)
    assert report.removed and all("-trackside-" in n for n in report.removed)
    _assert_state(root, r2, seq, *sel, {})


def test_withheld_test_gt_is_not_a_dropped_shard(releases, tmp_path: Path, mirrors) -> None:
    seq = _seq(releases["r1"].parent / "root")
    root = tmp_path / "root"
    download([seq], root, [mirrors(releases["r1"]).url], None, ["trackside"], opts=FAST)
    test_gt = {n for n in _records(root) if "/test-gt-" in n}
    assert test_gt
    before = _content_files(root)
    # the same release from a leaderboard host that withholds test GT: nothing is "no longer listed"
    report = download([seq], root, [mirrors(releases["r1-hosted"]).url], None, ["trackside"], opts=FAST)
    assert report.removed == [] and report.installed == [] and not report.failed
    assert test_gt <= set(_records(root)) and _content_files(root) == before
    assert verify_root(root, progress=False).problems == []


# ------------------------------------------------------------------------------ verify: stale hash lists


def test_verify_flags_hash_lists_without_a_record(releases, tmp_path: Path, mirrors, capsys) -> None:
    seq = _seq(releases["r1"].parent / "root")
    root = tmp_path / "root"
    download([seq], root, [mirrors(releases["r1"]).url], ["rgb"], ["trackside"], opts=FAST)
    hashes = root / ".monaco4d" / "hashes" / seq
    stale = hashes / "rgb-trackside-007.sha256"
    stale.write_text((hashes / "rgb-trackside-000.sha256").read_text() + "0" * 64 + f"  {seq}/rgb/ts000/gone.png\n")
    capsys.readouterr()
    assert main(["verify", str(root), "--quiet"]) == 1
    # one line for the list itself; its entries (one of them missing) are not checked
    assert capsys.readouterr().err.strip().splitlines() == [f"{stale}: stale hash list (not in installed.json)"]
    # without installed.json (shards extracted by hand) every hash list counts
    installed = root / ".monaco4d" / "installed.json"
    installed.rename(tmp_path / "installed.json")
    assert verify_root(root, progress=False).lines() == [f"{root / seq / 'rgb/ts000/gone.png'}: missing"]
    installed.write_text("{broken")
    lines = verify_root(root, progress=False).lines()
    assert lines[0].startswith(f"{installed}: unreadable install records") and len(lines) == 2
