from __future__ import annotations

import copy
import json

import numpy as np
import pytest
from foundation_tree import SEQ, make_cameras, write_tree

from monaco4d.errors import FormatError
from monaco4d.schema import (
    camera_to_json,
    load_cameras,
    load_root_index,
    load_sequence_meta,
    parse_camera,
    parse_sequence_meta,
)


@pytest.fixture()
def tree(tmp_path):
    return write_tree(tmp_path / "root")


def _edit(path, fn):
    data = json.loads(path.read_text())
    fn(data)
    path.write_text(json.dumps(data))


def test_load_valid_tree(tree):
    idx = load_root_index(tree)
    assert idx.sequences == [SEQ] and idx.version == "1.0"
    meta = load_sequence_meta(tree / SEQ)
    assert meta.fps == 30.0 and meta.num_frames == 3 and meta.instances[0].id == 1
    cams = load_cameras(tree / SEQ, meta)
    assert [c.id for c in cams] == ["ts00", "ts01", "hemi00", "car1_fwd"]
    assert cams[3].parent == "1" and not cams[3].is_static and cams[2].frames == range(0, 1)


@pytest.mark.parametrize(
    "mutate,pattern",
    [
        (lambda d: d.update(format="other"), "format: expected 'monaco4d'"),
        (lambda d: d.update(version="2.0"), "unsupported format version 2.0"),
        (lambda d: d.update(version="x"), "malformed version"),
        (lambda d: d.pop("sequences"), "sequences: missing required field"),
        (lambda d: d.update(sequences=["a", "a"]), "duplicate sequence ids"),
        (lambda d: d.update(sequences=["../x"]), "invalid sequence id"),
        (lambda d: d.update(sequences="abc"), "sequences: expected list, got str"),
    ],
)
def test_root_index_errors(tree, mutate, pattern):
    _edit(tree / "monaco4d.json", mutate)
    with pytest.raises(FormatError, match=pattern) as err:
        load_root_index(tree)
    assert str(err.value).startswith(str(tree / "monaco4d.json"))


def test_malformed_json_names_line(tree):
    (tree / "monaco4d.json").write_text('{"format": "monaco4d",\n  "version": }')
    with pytest.raises(FormatError, match=r"monaco4d\.json: malformed JSON at line 2"):
        load_root_index(tree)


def test_missing_root():
    with pytest.raises(FormatError, match="dataset root not found"):
        load_root_index("/nonexistent/root")


SEQ_CASES = [
    ("id", None, "id: missing required field"),
    ("section", 3, "section: expected str, got int"),
    ("variation", None, "variation: missing"),
    ("illumination", None, "illumination: missing"),
    ("fps", 0, "fps: must be positive"),
    ("fps", "30", "fps: expected float"),
    ("num_frames", -1, "num_frames: must be a positive integer"),
    ("num_frames", 2.5, "num_frames: expected int"),
    ("instances", {}, "instances: expected list"),
    ("provenance", [], "provenance: expected dict"),
]


@pytest.mark.parametrize("key,value,pattern", SEQ_CASES)
def test_sequence_fields(tree, key, value, pattern):
    raw = json.loads((tree / SEQ / "sequence.json").read_text())
    if value is None:
        raw.pop(key)
    else:
        raw[key] = value
    with pytest.raises(FormatError, match=pattern):
        parse_sequence_meta(tree / SEQ / "sequence.json", raw)


@pytest.mark.parametrize(
    "inst,pattern",
    [
        ({"id": 0, "name": "a", "category": "car"}, r"instances\[1\]\.id: instance id must be in 1..65534"),
        ({"id": 65535, "name": "a", "category": "car"}, "must be in 1..65534"),
        ({"id": 1, "name": "a", "category": "car"}, "duplicate instance id 1"),
        ({"id": 2, "category": "car"}, r"instances\[1\]\.name: missing"),
        ({"id": 2, "name": "a"}, r"instances\[1\]\.category: missing"),
        ({"id": True, "name": "a", "category": "car"}, "expected int, got bool"),
    ],
)
def test_instance_fields(tree, inst, pattern):
    raw = json.loads((tree / SEQ / "sequence.json").read_text())
    raw["instances"].append(inst)
    with pytest.raises(FormatError, match=pattern):
        parse_sequence_meta(tree / SEQ / "sequence.json", raw)


def test_sequence_id_must_match_directory(tree):
    _edit(tree / SEQ / "sequence.json", lambda d: d.update(id="other"))
    with pytest.raises(FormatError, match="does not match the directory name"):
        load_sequence_meta(tree / SEQ)


def _cam_json(i=0):
    return camera_to_json(make_cameras()[i])


CAM_CASES = [
    (lambda c: c.pop("id"), "id: missing"),
    (lambda c: c.update(id="a/b"), "invalid camera id"),
    (lambda c: c.update(modality="satellite"), "unknown modality 'satellite'"),
    (lambda c: c.update(split="val"), "unknown split 'val'"),
    (lambda c: c.update(width=0), "width: must be a positive integer"),
    (lambda c: c.update(height="9"), "height: expected int"),
    (lambda c: c.update(frames=[0]), r"frames: expected \[first, last\]"),
    (lambda c: c.update(frames=[0, 9]), r"frames: \[0, 9\] is not inside"),
    (lambda c: c.update(frames=[2, 1]), "is not inside"),
    (lambda c: c.update(K=[[1, 0], [0, 1]]), r"K: expected shape \[3, 3\], got \[2, 2\]"),
    (lambda c: c.update(K=[[1, 0, 0], [0, 1, 0], [0, 1, 1]]), "not a pinhole matrix"),
    (lambda c: c.update(K=[[float("nan"), 0, 0], [0, 1, 0], [0, 0, 1]]), "NaN or infinity"),
    (lambda c: c.pop("K"), "exactly one of 'K' and 'K_per_frame'"),
    (lambda c: c.update(K_per_frame=[c["K"]] * 3), "exactly one of 'K' and 'K_per_frame'"),
    (lambda c: c.update(w2c=np.diag([2, 2, 2, 1.0]).tolist()), "not a proper rotation"),
    (lambda c: c.update(w2c=np.diag([1, 1, -1, 1.0]).tolist()), "not a proper rotation"),
    (lambda c: c.update(w2c=[[1, 0, 0, 0], [0, 1, 0, 0], [0, 0, 1, 0], [1, 0, 0, 1]]), "last row"),
    (lambda c: (c.pop("w2c"), c.update(w2c_per_frame=[np.eye(4).tolist()] * 2)), "has 2 entries but frames"),
    (lambda c: c.update(modality="onboard"), "parent: onboard cameras need"),
    (lambda c: c.update(modality="onboard", parent=7), "instance 7 is not listed"),
    (lambda c: c.update(split="init"), "only hemisphere cameras"),
]


@pytest.mark.parametrize("mutate,pattern", CAM_CASES)
def test_camera_fields(tree, mutate, pattern):
    raw = copy.deepcopy(_cam_json())
    mutate(raw)
    with pytest.raises(FormatError, match=pattern):
        parse_camera(tree / SEQ / "cameras.json", raw, 0, 3, {1})


def test_camera_json_roundtrip():
    for cam in make_cameras():
        raw = json.loads(json.dumps(camera_to_json(cam)))
        back = parse_camera("cameras.json", raw, 0, 3, {1})
        assert (back.id, back.modality, back.split, back.size, back.first, back.last, back.parent) == (
            cam.id, cam.modality, cam.split, cam.size, cam.first, cam.last, cam.parent)
        np.testing.assert_array_equal(back.w2cs, cam.w2cs)
        np.testing.assert_array_equal(back.Ks, cam.Ks)
    assert "w2c_per_frame" in camera_to_json(make_cameras()[3]) and "w2c" in camera_to_json(make_cameras()[0])


def test_duplicate_camera_ids(tree):
    def dup(d):
        d["cameras"].append(d["cameras"][0])
    _edit(tree / SEQ / "cameras.json", dup)
    with pytest.raises(FormatError, match="duplicate camera id 'ts00'"):
        load_cameras(tree / SEQ, load_sequence_meta(tree / SEQ))


def test_camera_error_names_camera(tree):
    _edit(tree / SEQ / "cameras.json", lambda d: d["cameras"][1].update(split="nope"))
    with pytest.raises(FormatError, match=r"cameras\[1\] \(ts01\)\.split"):
        load_cameras(tree / SEQ, load_sequence_meta(tree / SEQ))
