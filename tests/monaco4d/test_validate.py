from __future__ import annotations

import hashlib
import json
import shutil
import subprocess
import sys

import numpy as np
import pytest
from foundation_tree import SEQ, write_tree

from monaco4d import io
from monaco4d.cli.main import main
from monaco4d.validate import validate_dataset


@pytest.fixture(scope="module")
def clean(tmp_path_factory):
    return write_tree(tmp_path_factory.mktemp("v") / "root")


@pytest.fixture()
def tree(clean, tmp_path):
    return shutil.copytree(clean, tmp_path / "root")


def tree_digest(root):
    h = hashlib.sha256()
    for p in sorted(root.rglob("*")):
        h.update(str(p.relative_to(root)).encode())
        if p.is_file():
            h.update(p.read_bytes())
    return h.hexdigest()


def test_clean_tree_is_valid(clean):
    assert validate_dataset(clean) == []


D = SEQ


def _png(root, layer, cam, t, arr):
    io.write_png(root / D / layer / cam / f"{t:06d}.png", arr)


DEFECTS = {
    "missing file": (lambda r: (r / D / "rgb/ts00/000001.png").unlink(), "rgb/ts00/000001.png: missing file"),
    "8-bit mask": (lambda r: _png(r, "mask", "ts00", 0, np.zeros((12, 16), np.uint8)), "expected a 16-bit PNG"),
    "RGBA rgb": (lambda r: _png(r, "rgb", "ts01", 1, np.zeros((12, 16, 4), np.uint8)), "expected 3 channel"),
    "wrong size": (lambda r: _png(r, "rgb", "ts01", 0, np.zeros((10, 16, 3), np.uint8)), "size 16x10 differs"),
    "exr channel": (lambda r: io.write_exr(r / D / "depth/ts00/000000.exr", np.ones((12, 16), np.float32), ["Y"]),
                    "expected channels Z; found Y"),
    "half depth": (lambda r: io.write_exr(r / D / "depth/ts00/000000.exr", np.ones((12, 16)), ["Z"], "HALF"),
                   "channel Z is HALF, expected FLOAT"),
    "truncated png": (lambda r: (r / D / "rgb/ts00/000000.png").write_bytes(
        (r / D / "rgb/ts00/000000.png").read_bytes()[:60]), "rgb/ts00/000000.png: corrupt or truncated PNG"),
    "truncated exr": (lambda r: (r / D / "flow3d/ts00/000000.exr").write_bytes(
        (r / D / "flow3d/ts00/000000.exr").read_bytes()[:100]), "flow3d/ts00/000000.exr: corrupt or truncated EXR"),
    "unknown mask id": (lambda r: _png(r, "mask", "ts00", 1, np.full((12, 16), 9, np.uint16)),
                        "mask ids [9] are not instances"),
    "flow for last frame": (lambda r: shutil.copy(r / D / "flow3d/ts00/000000.exr", r / D / "flow3d/ts00/000002.exr"),
                            "flow3d/ts00/000002.exr: unexpected file"),
    "frame out of range": (lambda r: shutil.copy(r / D / "rgb/hemi00/000000.png", r / D / "rgb/hemi00/000001.png"),
                           "rgb/hemi00/000001.png: unexpected file"),
    "unknown camera dir": (lambda r: shutil.copytree(r / D / "rgb/ts00", r / D / "rgb/ghost"), "rgb/ghost: unexpected"),
    "non-unit normals": (lambda r: io.write_exr(r / D / "normal/ts01/000002.exr", np.full((12, 16, 3), 0.3),
                                                ["X", "Y", "Z"]), "normals are not unit length"),
    "negative depth": (lambda r: io.write_exr(r / D / "depth/ts01/000002.exr", -np.ones((12, 16)), ["Z"]),
                       "depth must be positive"),
    "sky disagreement": (lambda r: _png(r, "mask", "ts00", 2, np.zeros((12, 16), np.uint16)),
                         "mask/ts00/000002.png: sky pixels disagree with depth"),
    "flowvalid bits": (lambda r: _png(r, "flowvalid", "ts00", 1, np.full((12, 16), 32, np.uint8)),
                       "bits set outside"),
    "missing sequence dir": (lambda r: shutil.rmtree(r / D),
                             "sequence directory listed in monaco4d.json does not exist"),
    "malformed cameras.json": (lambda r: (r / D / "cameras.json").write_text("{"), "cameras.json: malformed JSON"),
    "stray entry": (lambda r: (r / "notes.txt").write_text("x"), "notes.txt: not part of the dataset"),
    "missing layer dir": (lambda r: shutil.rmtree(r / D / "normal"), "normal: missing layer directory"),
    "missing camera dir": (lambda r: shutil.rmtree(r / D / "depth/ts01"), "depth/ts01: missing camera directory"),
}


@pytest.mark.parametrize("name", sorted(DEFECTS))
def test_each_defect_is_caught(tree, name):
    mutate, pattern = DEFECTS[name]
    mutate(tree)
    problems = validate_dataset(tree)
    assert any(pattern in p for p in problems), problems
    assert all(": " in p for p in problems)


def test_all_problems_listed_not_just_first(tree):
    for name in ("missing file", "wrong size", "unknown mask id", "half depth"):
        DEFECTS[name][0](tree)
    assert len(validate_dataset(tree)) >= 4


def test_validate_cli_exit_codes_and_no_traceback(tree, capsys):
    assert main(["validate", str(tree), "--quiet"]) == 0
    assert "valid Monaco4D dataset" in capsys.readouterr().out
    DEFECTS["wrong size"][0](tree)
    DEFECTS["missing file"][0](tree)
    assert main(["validate", str(tree), "--quiet"]) == 1
    err = capsys.readouterr().err.strip().splitlines()
    assert any("size 16x10 differs" in line for line in err) and any("missing file" in line for line in err)
    assert err[-1].endswith("2 problem(s) found")


@pytest.mark.parametrize("cmd", ["validate", "info"])
def test_cli_bad_root_one_line(tmp_path, cmd):
    proc = subprocess.run([sys.executable, "-m", "monaco4d.cli.main", cmd, str(tmp_path / "missing")],
                          capture_output=True, text=True)
    assert proc.returncode == 1
    assert "Traceback" not in proc.stderr
    assert len(proc.stderr.strip().splitlines()) == 1 and "missing" in proc.stderr


def test_info_cli_malformed_json_one_line(tree):
    (tree / "monaco4d.json").write_text("{nope")
    proc = subprocess.run([sys.executable, "-m", "monaco4d.cli.main", "info", str(tree)],
                          capture_output=True, text=True)
    assert proc.returncode == 1 and "Traceback" not in proc.stderr
    assert "monaco4d.json: malformed JSON at line 1" in proc.stderr


def test_info_reports_cameras(clean, capsys):
    assert main(["info", str(clean), "--json"]) == 0
    info = json.loads(capsys.readouterr().out)
    s = info["sequences"][SEQ]
    assert s["frames"] == 3 and s["resolution"] == "16x12" and s["instances"] == 1
    assert s["cameras"] == {"hemisphere/init": 1, "onboard/train": 1, "trackside/test": 1, "trackside/train": 1}
    assert s["moving_cameras"] == 1
    assert main(["info", str(clean)]) == 0
    assert "trackside/test" in capsys.readouterr().out


def test_read_commands_write_nothing(clean):
    before = tree_digest(clean)
    main(["info", str(clean)])
    main(["validate", str(clean), "--quiet"])
    assert tree_digest(clean) == before


def test_help_does_not_import_heavy_modules():
    code = ("import sys; from monaco4d.cli.main import build_parser; build_parser(); "
            "heavy = [m for m in ('torch', 'cv2', 'OpenEXR', 'fastapi', 'trimesh') if m in sys.modules]; "
            "print(heavy); sys.exit(1 if heavy else 0)")
    proc = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True)
    assert proc.returncode == 0, proc.stdout + proc.stderr


def test_missing_directories_are_one_line_each(tree):
    shutil.rmtree(tree / D / "normal")
    shutil.rmtree(tree / D / "mask" / "ts00")
    problems = validate_dataset(tree)
    assert len(problems) == 2, problems
    assert problems[0].endswith(f"{D}/normal: missing layer directory (10 files expected)"), problems
    assert problems[1].endswith(f"{D}/mask/ts00: missing camera directory (3 files expected)"), problems


def test_partial_accepts_absent_directories_but_not_missing_files(tree, capsys):
    """A download of some components / modalities (or with test GT withheld) lacks whole layer or
    camera directories; --partial accepts that, yet a file missing inside a present directory is
    still a problem."""
    for layer in ("depth", "normal", "flow3d", "flowvalid"):
        shutil.rmtree(tree / D / layer)
    shutil.rmtree(tree / D / "rgb" / "ts01")
    assert main(["validate", str(tree), "--quiet"]) == 1
    capsys.readouterr()
    skipped: list[str] = []
    assert validate_dataset(tree, partial=True, skipped=skipped) == []
    assert len(skipped) == 5 and all(line.endswith(": not present") for line in skipped)
    assert main(["validate", str(tree), "--partial", "--quiet"]) == 0
    out = capsys.readouterr().out
    assert "5 layer or camera directories not present" in out and "partial" in out
    (tree / D / "rgb" / "ts00" / "000001.png").unlink()
    assert main(["validate", str(tree), "--partial", "--quiet"]) == 1
    assert "rgb/ts00/000001.png: missing file" in capsys.readouterr().err


def test_partial_deep_checks_only_complete_cameras(tiny_root, tmp_path):
    from monaco4d.consistency import deep_report
    from monaco4d.dataset import Dataset

    root = shutil.copytree(tiny_root, tmp_path / "partial")
    seq = Dataset(root)[0]
    gone = seq.cameras(split="test")[0]
    shutil.rmtree(root / seq.id / "flow3d" / gone.id)
    keep = [c.id for c in seq.cameras(modality="trackside") if c.id != gone.id][:2]
    reports = deep_report(root, cameras=[gone.id, *keep], complete_only=True)
    assert sorted(r.camera for r in reports) == sorted(keep)
    assert main(["validate", str(root), "--partial", "--deep", "--quiet"]) == 0
    assert main(["validate", str(root), "--deep", "--quiet"]) == 1
