"""monaco4d.archive.safe_extract: every malicious-archive case rejected, nothing partial, nothing outside."""

from __future__ import annotations

import errno
import io
import os
import stat
import tarfile
import zipfile
from pathlib import Path

import pytest

from monaco4d.archive import ArchiveLimits, ArchiveWriteError, UnsafeArchiveError, check_member_path, safe_extract
from monaco4d.errors import Monaco4DError


def _tree(base: Path) -> set[str]:
    """Every path under base (files, dirs, links) as relative strings."""
    out = set()
    for dirpath, dirnames, filenames in os.walk(base):
        for n in dirnames + filenames:
            out.add(os.path.relpath(os.path.join(dirpath, n), base))
    return out


def _tar(path: Path, members: list[tuple[tarfile.TarInfo, bytes | None]], gz: bool = False) -> Path:
    with tarfile.open(path, "w:gz" if gz else "w", format=tarfile.PAX_FORMAT) as tf:
        for info, data in members:
            if data is not None:
                info.size = len(data)
                tf.addfile(info, io.BytesIO(data))
            else:
                tf.addfile(info)
    return path


def _reg(name: str) -> tarfile.TarInfo:
    return tarfile.TarInfo(name)


def _special(name: str, kind: bytes, linkname: str = "") -> tarfile.TarInfo:
    info = tarfile.TarInfo(name)
    info.type = kind
    info.linkname = linkname
    return info


@pytest.fixture()
def sandbox(tmp_path: Path):
    """(dest, snapshot-check) with a sibling 'outside' directory that must never change."""
    outside = tmp_path / "outside"
    outside.mkdir()
    (outside / "keep.txt").write_text("keep")
    dest = tmp_path / "root" / "dest"
    before = _tree(tmp_path)

    def unchanged() -> None:
        archives = {p for p in _tree(tmp_path) if p.startswith("arch")}
        assert _tree(tmp_path) - archives == before - archives
        assert (outside / "keep.txt").read_text() == "keep"
        assert not dest.exists()

    return tmp_path, dest, unchanged


# ------------------------------------------------------------------------------ happy paths


@pytest.mark.parametrize("kind", ["tar", "tgz", "zip"])
def test_extracts_regular_files_and_dirs(tmp_path: Path, kind: str) -> None:
    files = {"a.txt": b"alpha", "sub/b.bin": bytes(range(256)) * 100, "sub/deeper/c.json": b"{}"}
    arch = tmp_path / f"arch.{kind}"
    if kind == "zip":
        with zipfile.ZipFile(arch, "w", zipfile.ZIP_DEFLATED) as zf:
            zf.writestr("sub/", b"")
            for n, d in files.items():
                zf.writestr(n, d)
    else:
        _tar(arch, [(_special("sub", tarfile.DIRTYPE), None)] + [(_reg(n), d) for n, d in files.items()],
             gz=kind == "tgz")
    dest = tmp_path / "out"
    written = safe_extract(arch, dest)
    assert sorted(p.relative_to(dest).as_posix() for p in written) == sorted(files)
    for n, d in files.items():
        assert (dest / n).read_bytes() == d
        assert stat.S_IMODE((dest / n).stat().st_mode) & 0o7000 == 0  # never setuid/setgid/sticky


def test_digests_are_computed_while_writing(tmp_path: Path) -> None:
    import hashlib

    files = {"a.bin": os.urandom(3 << 20), "d/b.txt": b"hello"}
    arch = _tar(tmp_path / "arch.tgz", [(_reg(n), d) for n, d in files.items()], gz=True)
    digests: dict[str, str] = {}
    safe_extract(arch, tmp_path / "out", digests=digests)
    assert digests == {n: hashlib.sha256(d).hexdigest() for n, d in files.items()}


def test_dot_components_are_normalised(tmp_path: Path) -> None:
    arch = _tar(tmp_path / "arch.tar", [(_special(".", tarfile.DIRTYPE), None), (_reg("./x//y.txt"), b"1")])
    written = safe_extract(arch, tmp_path / "out")
    assert written == [tmp_path / "out" / "x" / "y.txt"]


def test_existing_dest_with_content_is_kept(tmp_path: Path) -> None:
    dest = tmp_path / "out"
    (dest / "sub").mkdir(parents=True)
    (dest / "sub" / "old.txt").write_text("old")
    arch = _tar(tmp_path / "arch.tar", [(_reg("sub/new.txt"), b"new"), (_reg("/abs"), b"x")])
    with pytest.raises(UnsafeArchiveError):
        safe_extract(arch, dest)
    # the pre-existing directory and file survive the rollback; the new file is gone
    assert (dest / "sub" / "old.txt").read_text() == "old"
    assert not (dest / "sub" / "new.txt").exists()


# ------------------------------------------------------------------------------ malicious tar


TAR_CASES = {
    "absolute": ([(_reg("/etc/evil"), b"x")], "absolute path"),
    "dotdot": ([(_reg("ok.txt"), b"ok"), (_reg("sub/../../evil"), b"x")], "'..'"),
    "drive": ([(_reg("C:/evil"), b"x")], "drive letter"),
    "backslash": ([(_reg("..\\evil"), b"x")], "backslash"),
    "symlink": ([(_reg("ok.txt"), b"ok"), (_special("link", tarfile.SYMTYPE, "/etc/passwd"), None)], "symbolic link"),
    "hardlink": ([(_reg("ok.txt"), b"ok"), (_special("hard", tarfile.LNKTYPE, "/etc/passwd"), None)], "hard link"),
    "chardev": ([(_special("dev", tarfile.CHRTYPE), None)], "device file"),
    "blockdev": ([(_special("dev", tarfile.BLKTYPE), None)], "device file"),
    "fifo": ([(_special("pipe", tarfile.FIFOTYPE), None)], "FIFO"),
    "duplicate": ([(_reg("a.txt"), b"1"), (_reg("./a.txt"), b"2")], "duplicate"),
}


@pytest.mark.parametrize("gz", [False, True], ids=["tar", "tgz"])
@pytest.mark.parametrize("case", sorted(TAR_CASES))
def test_malicious_tar_rejected(sandbox, case: str, gz: bool) -> None:
    tmp, dest, unchanged = sandbox
    members, expect = TAR_CASES[case]
    arch = _tar(tmp / ("arch.tgz" if gz else "arch.tar"), members, gz=gz)
    with pytest.raises(UnsafeArchiveError) as exc:
        safe_extract(arch, dest)
    msg = str(exc.value)
    assert expect in msg and "\n" not in msg and str(arch) in msg
    assert isinstance(exc.value, Monaco4DError)
    unchanged()


def test_too_many_members_tar(sandbox) -> None:
    tmp, dest, unchanged = sandbox
    arch = _tar(tmp / "arch.tar", [(_reg(f"f{i}.txt"), b"x") for i in range(6)])
    with pytest.raises(UnsafeArchiveError, match="too many members"):
        safe_extract(arch, dest, ArchiveLimits(max_members=5))
    unchanged()
    assert len(safe_extract(arch, dest, ArchiveLimits(max_members=6))) == 6


def test_member_and_total_size_limits(sandbox) -> None:
    tmp, dest, unchanged = sandbox
    arch = _tar(tmp / "arch.tar", [(_reg("a.bin"), b"x" * 600), (_reg("b.bin"), b"y" * 600)])
    with pytest.raises(UnsafeArchiveError, match="member too large"):
        safe_extract(arch, dest, ArchiveLimits(max_member_bytes=500))
    unchanged()
    with pytest.raises(UnsafeArchiveError, match="content too large"):
        safe_extract(arch, dest, ArchiveLimits(max_total_bytes=1000))
    unchanged()


def test_truncated_and_garbage_archives(sandbox) -> None:
    tmp, dest, unchanged = sandbox
    good = _tar(tmp / "arch-good.tgz", [(_reg(f"f{i}.bin"), os.urandom(20000)) for i in range(5)], gz=True)
    cut = tmp / "arch-cut.tgz"
    cut.write_bytes(good.read_bytes()[: good.stat().st_size // 2])
    with pytest.raises(UnsafeArchiveError, match="corrupt"):
        safe_extract(cut, dest)
    unchanged()
    junk = tmp / "arch-junk.tar"
    junk.write_bytes(b"hello, not an archive" * 50)
    with pytest.raises(UnsafeArchiveError, match="not a .tar"):
        safe_extract(junk, dest)
    unchanged()


def test_planted_symlink_in_dest_is_not_followed(tmp_path: Path) -> None:
    outside = tmp_path / "outside"
    outside.mkdir()
    dest = tmp_path / "dest"
    dest.mkdir()
    (dest / "sub").symlink_to(outside, target_is_directory=True)
    (dest / "file.txt").symlink_to(outside / "victim.txt")
    for name in ("sub/evil.txt", "file.txt"):
        arch = _tar(tmp_path / "arch.tar", [(_reg(name), b"x")])
        with pytest.raises(UnsafeArchiveError):
            safe_extract(arch, dest)
        assert list(outside.iterdir()) == []


def test_allowed_suffixes(sandbox) -> None:
    tmp, dest, unchanged = sandbox
    arch = _tar(tmp / "arch.tar", [(_reg("a.PNG"), b"x"), (_reg("run.sh"), b"rm -rf /")])
    with pytest.raises(UnsafeArchiveError, match="file type not allowed"):
        safe_extract(arch, dest, allowed_suffixes={".png", ".json"})
    unchanged()


def test_control_characters_in_names_stay_on_one_line(sandbox) -> None:
    tmp, dest, unchanged = sandbox
    arch = _tar(tmp / "arch.tar", [(_reg("/evil\nname\x1b[31m"), b"x")])
    with pytest.raises(UnsafeArchiveError) as exc:
        safe_extract(arch, dest)
    assert "\n" not in str(exc.value) and "\x1b" not in str(exc.value) and "\\n" in str(exc.value)


# ------------------------------------------------------------------------------ malicious zip


def _zip(path: Path, entries: list[tuple[zipfile.ZipInfo | str, bytes]], method: int = zipfile.ZIP_DEFLATED) -> Path:
    with zipfile.ZipFile(path, "w", method) as zf:
        for info, data in entries:
            zf.writestr(info, data, compress_type=method)
    return path


def _zinfo(name: str, mode: int) -> zipfile.ZipInfo:
    info = zipfile.ZipInfo(name)
    info.create_system = 3  # unix: external_attr carries st_mode
    info.external_attr = mode << 16
    return info


def _set_encrypted_flag(path: Path) -> None:
    """Set general-purpose bit 0 in every local and central header (zipfile cannot write encryption)."""
    data = bytearray(path.read_bytes())
    for sig, off in ((b"PK\x03\x04", 6), (b"PK\x01\x02", 8)):
        i = data.find(sig)
        while i >= 0:
            data[i + off] |= 0x01
            i = data.find(sig, i + 4)
    path.write_bytes(bytes(data))


ZIP_CASES = {
    "absolute": ([("/etc/evil", b"x")], "absolute path"),
    "dotdot": ([("ok.txt", b"ok"), ("a/../../evil", b"x")], "'..'"),
    "symlink": ([("ok.txt", b"ok"), (_zinfo("link", stat.S_IFLNK | 0o777), b"/etc/passwd")], "symbolic link"),
    "chardev": ([(_zinfo("dev", stat.S_IFCHR | 0o644), b"")], "device file"),
    "fifo": ([(_zinfo("pipe", stat.S_IFIFO | 0o644), b"")], "FIFO"),
    "duplicate": ([("a.txt", b"1"), ("a.txt", b"2")], "duplicate"),
    "empty name": ([("ok.txt", b"ok"), (zipfile.ZipInfo(""), b"x")], "empty name"),  # found by test_upload_properties
}


@pytest.mark.parametrize("case", sorted(ZIP_CASES))
def test_malicious_zip_rejected(sandbox, case: str) -> None:
    tmp, dest, unchanged = sandbox
    entries, expect = ZIP_CASES[case]
    import warnings

    with warnings.catch_warnings():
        warnings.simplefilter("ignore")  # zipfile warns on the duplicate name
        arch = _zip(tmp / "arch.zip", entries)
    with pytest.raises(UnsafeArchiveError) as exc:
        safe_extract(arch, dest)
    assert expect in str(exc.value) and "\n" not in str(exc.value)
    unchanged()


def test_encrypted_zip_entry_rejected(sandbox) -> None:
    tmp, dest, unchanged = sandbox
    arch = _zip(tmp / "arch.zip", [("a.txt", b"secret" * 10)], method=zipfile.ZIP_STORED)
    _set_encrypted_flag(arch)
    assert zipfile.ZipFile(arch).infolist()[0].flag_bits & 1  # the fixture really is flagged encrypted
    with pytest.raises(UnsafeArchiveError, match="a.txt: encrypted entry"):
        safe_extract(arch, dest)
    unchanged()


def test_zip_bomb_ratio_rejected(sandbox) -> None:
    tmp, dest, unchanged = sandbox
    arch = _zip(tmp / "arch.zip", [("ok.txt", b"fine"), ("zeros.bin", bytes(4 << 20))])
    info = zipfile.ZipFile(arch).getinfo("zeros.bin")
    assert info.file_size / info.compress_size > 200  # the fixture is a real high-ratio member
    with pytest.raises(UnsafeArchiveError, match="zeros.bin: compression ratio"):
        safe_extract(arch, dest)
    unchanged()
    # the same archive passes when the caller allows that ratio
    assert len(safe_extract(arch, dest, ArchiveLimits(max_ratio=1e6))) == 2


def test_too_many_members_zip_checked_before_writing(sandbox) -> None:
    tmp, dest, unchanged = sandbox
    arch = _zip(tmp / "arch.zip", [(f"f{i}.txt", b"x") for i in range(4)])
    with pytest.raises(UnsafeArchiveError, match="too many members"):
        safe_extract(arch, dest, ArchiveLimits(max_members=3))
    unchanged()


def test_zip_total_size(sandbox) -> None:
    tmp, dest, unchanged = sandbox
    arch = _zip(tmp / "arch.zip", [("a.bin", os.urandom(3000)), ("b.bin", os.urandom(3000))])
    with pytest.raises(UnsafeArchiveError, match="too large"):
        safe_extract(arch, dest, ArchiveLimits(max_total_bytes=5000))
    unchanged()


# ------------------------------------------------------------------------------ local failures


def test_disk_full_rolls_back(sandbox, monkeypatch) -> None:
    tmp, dest, unchanged = sandbox
    arch = _tar(tmp / "arch.tar", [(_reg(f"d/f{i}.bin"), os.urandom(3 << 20)) for i in range(3)])
    real_fdopen = os.fdopen
    calls = {"n": 0}

    class FullDisk(io.RawIOBase):
        def __init__(self, fh):
            self.fh = fh

        def write(self, b):
            calls["n"] += 1
            if calls["n"] > 4:  # the first member (3 chunks) fits, the second hits a full disk
                raise OSError(errno.ENOSPC, "No space left on device")
            return self.fh.write(b)

        def close(self):
            self.fh.close()

    monkeypatch.setattr("monaco4d.archive.os.fdopen", lambda fd, mode="r", *a, **k: (
        FullDisk(real_fdopen(fd, mode)) if mode == "wb" else real_fdopen(fd, mode, *a, **k)))
    with pytest.raises(ArchiveWriteError, match="disk full") as exc:
        safe_extract(arch, dest)
    assert exc.value.errno == errno.ENOSPC and "\n" not in str(exc.value)
    unchanged()


def test_check_member_path() -> None:
    assert check_member_path("./a/./b//c").as_posix() == "a/b/c"
    for bad in ("", "/", ".", "/a", "a/../b", "..", "C:x", "a\\b", "a\x00b"):
        with pytest.raises(ValueError):
            check_member_path(bad)
