"""Structural validation of a dataset root against the Monaco4D format v1 (docs/format.md).

Checks every file that the JSON promises: present once, decodable, the right dtype, channel
names and size, and value ranges the format fixes (mask ids, depth sign, unit normals, flowvalid
bits). Deep ground-truth self-consistency (reprojection with flow3d) lives in
:mod:`monaco4d.consistency` and is run by ``monaco4d validate --deep``.

Read-only: nothing is ever written into the root.
"""

from __future__ import annotations

from collections.abc import Iterator
from pathlib import Path

import numpy as np

from monaco4d import io
from monaco4d.cameras import Camera
from monaco4d.errors import FormatError
from monaco4d.schema import (
    CAMERAS_FILE,
    LAYERS,
    MASK_SKY,
    ROOT_INDEX,
    SEQUENCE_FILE,
    Layer,
    SequenceMeta,
    load_cameras,
    load_root_index,
    load_sequence_meta,
)

_EXR_TYPES = {"float32": {"FLOAT"}, "float16|float32": {"HALF", "FLOAT"}}
_FLOWVALID_BITS = 0b1111


def validate_dataset(root: str | Path, sequences: list[str] | None = None, progress: bool = False,
                     partial: bool = False, skipped: list[str] | None = None) -> list[str]:
    """Every problem of a dataset root as ``"path: problem"`` (an empty list means valid).

    A layer directory, or a camera's directory inside a layer, that is absent altogether is one
    problem line (not one per frame). With ``partial`` such absences are allowed — a download of
    some components or modalities, or from a host that withholds the test cameras' GT — and are
    listed in ``skipped`` (``"path: not present"``) instead; every camera directory that exists must
    still be complete and correct.
    """
    root = Path(root)
    try:
        index = load_root_index(root)
    except FormatError as err:
        return [str(err)]
    problems: list[str] = []
    seq_ids = index.sequences if sequences is None else sequences
    for seq_id in seq_ids:
        if seq_id not in index.sequences:
            problems.append(f"{root / ROOT_INDEX}: sequence {seq_id!r} is not listed")
            continue
        problems.extend(validate_sequence(root / seq_id, progress=progress, partial=partial, skipped=skipped))
    known = set(index.sequences) | {ROOT_INDEX}
    for entry in sorted(root.iterdir()):
        if entry.name not in known and not entry.name.startswith("."):
            problems.append(f"{entry}: not part of the dataset (not listed in {ROOT_INDEX})")
    return problems


def present_layers(seq_dir: Path, cam: Camera) -> list[str]:
    """Names of the layers whose directory for ``cam`` exists in the sequence directory."""
    return [name for name in LAYERS if (Path(seq_dir) / name / cam.id).is_dir()]


def _expected_frames(layer: Layer, cam: Camera) -> int:
    return len(cam.frames) - (0 if layer.last_frame else 1)


def validate_sequence(seq_dir: Path, progress: bool = False, partial: bool = False,
                      skipped: list[str] | None = None) -> list[str]:
    seq_dir = Path(seq_dir)
    if not seq_dir.is_dir():
        return [f"{seq_dir}: sequence directory listed in {ROOT_INDEX} does not exist"]
    try:
        meta = load_sequence_meta(seq_dir)
        cams = load_cameras(seq_dir, meta)
    except FormatError as err:
        return [str(err)]
    problems: list[str] = []
    absent: set[tuple[str, str]] = set()  # (layer, camera) whose directory is missing altogether

    def note(path: Path, problem: str) -> None:
        if not partial:
            problems.append(f"{path}: {problem}")
        elif skipped is not None:
            skipped.append(f"{path}: not present")

    for name, layer in LAYERS.items():
        need = {c.id: n for c in cams if (n := _expected_frames(layer, c)) > 0}
        if not need:
            continue
        if not (seq_dir / name).is_dir():
            absent |= {(name, cid) for cid in need}
            note(seq_dir / name, f"missing layer directory ({sum(need.values())} files expected)")
            continue
        for cid, n in need.items():
            if not (seq_dir / name / cid).is_dir():
                absent.add((name, cid))
                note(seq_dir / name / cid, f"missing camera directory ({n} files expected)")
    expected = set()
    jobs = [(cam, t) for cam in cams for t in cam.frames]
    it: Iterator = iter(jobs)
    if progress:
        from tqdm import tqdm

        it = tqdm(jobs, desc=f"validate {seq_dir.name}", unit="frame")
    for cam, t in it:
        decoded: dict[str, np.ndarray] = {}
        for layer in LAYERS.values():
            if (not layer.last_frame and t == cam.last) or (layer.name, cam.id) in absent:
                continue
            path = layer.path(seq_dir, cam.id, t)
            expected.add(path)
            problem, data = check_file(path, layer, cam, meta)
            if problem:
                problems.append(f"{path}: {problem}")
            elif data is not None:
                decoded[layer.name] = data
        problems.extend(_cross_layer(seq_dir, cam, t, decoded))
    problems.extend(_unexpected_files(seq_dir, expected, {c.id for c in cams}))
    return problems


def _cross_layer(seq_dir: Path, cam: Camera, t: int, d: dict[str, np.ndarray]) -> list[str]:
    """Sky must agree across layers: depth +inf <=> mask 65535 <=> normal 0 <=> flow3d NaN."""
    out = []
    if "depth" not in d:
        return out
    sky = np.isinf(d["depth"])
    checks = {
        "mask": lambda m: m == MASK_SKY,
        "normal": lambda n: ~np.any(n != 0, axis=-1),
        "flow3d": lambda f: np.isnan(f).all(axis=-1),
    }
    for name, is_sky in checks.items():
        if name in d:
            disagree = int(np.count_nonzero(is_sky(d[name]) != sky))
            if disagree:
                path = LAYERS[name].path(seq_dir, cam.id, t)
                out.append(f"{path}: sky pixels disagree with depth (+inf) at {disagree} pixel(s)")
    return out


def _unexpected_files(seq_dir: Path, expected: set[Path], cam_ids: set[str]) -> list[str]:
    out = []
    for entry in sorted(seq_dir.iterdir()):
        if entry.name in (SEQUENCE_FILE, CAMERAS_FILE) or entry.name.startswith("."):
            continue
        if entry.name not in LAYERS or not entry.is_dir():
            out.append(f"{entry}: unexpected entry (not a layer directory of the format)")
            continue
        for cam_dir in sorted(entry.iterdir()):
            if cam_dir.name not in cam_ids or not cam_dir.is_dir():
                out.append(f"{cam_dir}: unexpected entry (no such camera in {CAMERAS_FILE})")
                continue
            for f in sorted(cam_dir.iterdir()):
                if f not in expected:
                    out.append(f"{f}: unexpected file (outside the camera's frame range or misnamed)")
    return out


def check_file(path: Path, layer: Layer, cam: Camera, meta: SequenceMeta) -> tuple[str | None, np.ndarray | None]:
    """``(first problem or None, decoded data or None)`` of one layer file."""
    if not path.is_file():
        return "missing file", None
    try:
        if layer.ext == "png":
            return _check_png(path, layer, cam, meta)
        return _check_exr(path, layer, cam)
    except FormatError as err:
        return err.problem, None


def _check_png(path: Path, layer: Layer, cam: Camera, meta: SequenceMeta) -> tuple[str | None, np.ndarray | None]:
    hdr = io.png_header(path)
    want_bits = 16 if layer.dtype == "uint16" else 8
    want_ch = len(layer.channels)
    if hdr["palette"]:
        return "palette PNG (expected direct colour)", None
    if hdr["bit_depth"] != want_bits:
        return f"expected a {want_bits}-bit PNG, found {hdr['bit_depth']}-bit", None
    if hdr["channels"] != want_ch:
        return f"expected {want_ch} channel(s), found {hdr['channels']}", None
    if (hdr["width"], hdr["height"]) != cam.size:
        return f"size {hdr['width']}x{hdr['height']} differs from camera {cam.width}x{cam.height}", None
    img = io.read_png(path)
    if layer.name == "mask":
        allowed = np.array(sorted({0, MASK_SKY} | {i.id for i in meta.instances}), dtype=np.uint16)
        bad = np.setdiff1d(np.unique(img), allowed)
        if bad.size:
            return f"mask ids {bad[:5].tolist()} are not instances of {SEQUENCE_FILE}", None
    if layer.name == "flowvalid" and np.any(img & ~np.uint8(_FLOWVALID_BITS)):
        return "flowvalid has bits set outside bit0..bit3", None
    return None, img


def _check_exr(path: Path, layer: Layer, cam: Camera) -> tuple[str | None, np.ndarray | None]:
    types = io.exr_channels(path)
    if sorted(types) != sorted(layer.channels):
        return f"expected channels {', '.join(layer.channels)}; found {', '.join(sorted(types)) or 'none'}", None
    allowed = _EXR_TYPES[layer.dtype]
    for name, kind in types.items():
        if kind not in allowed:
            return f"channel {name} is {kind}, expected {'/'.join(sorted(allowed))}", None
    data = io.read_exr(path, layer.channels)
    if data.shape[:2] != (cam.height, cam.width):
        return f"size {data.shape[1]}x{data.shape[0]} differs from camera {cam.width}x{cam.height}", None
    if layer.name == "depth":
        if np.any(np.isnan(data)) or np.any(data <= 0):
            return "depth must be positive or +inf (found NaN, zero or negative values)", None
    elif layer.name == "normal":
        n = np.linalg.norm(data, axis=-1)
        if np.any(~np.isfinite(n)):
            return "normals contain NaN or infinity", None
        surface = n > 0
        if np.any(np.abs(n[surface] - 1.0) > 2e-3):
            return f"normals are not unit length (max deviation {np.abs(n[surface] - 1).max():.3g})", None
    elif layer.name == "flow3d":
        partial = np.isnan(data).any(axis=-1) & ~np.isnan(data).all(axis=-1)
        if np.any(partial) or np.any(np.isinf(data)):
            return "flow3d must be finite on surfaces and NaN in all channels on sky", None
    return None, data
