"""Golden-score regression: seeded submissions with their exact summary numbers committed.

Two goldens under tests/monaco4d/golden/:

- ``fixture.json``: the test-written GT of test_eval_fixtures (numpy + OpenCV only), so it pins the
  metrics independently of the synthetic generator. Always enforced.
- ``tiny.json``: the generator's ``tiny`` preset (the ``tiny_root`` fixture, seed 7) with a seeded
  blur+noise submission. The numbers must match whatever the machine: the GT's content digest is
  stored beside them, but it also covers the train views, which the scores do not read, and it has
  moved with a machine's libraries twice while every score stayed identical; so a changed digest only
  adds the regeneration hint to a failure, it never skips the comparison.

An intended metric change bumps METRIC_VERSION, updates these files and docs/metrics.md's changelog:
``python tests/monaco4d/test_eval_golden.py --update``.
"""

from __future__ import annotations

import hashlib
import json
import sys
from pathlib import Path

import pytest

sys.path.insert(0, str(Path(__file__).parent))
sys.path.insert(1, str(Path(__file__).parents[1]))  # tests/gt_fixtures.py when run as a script (--update)
from test_eval_fixtures import make_gt_root, make_submission  # noqa: E402

from monaco4d.evaluation import evaluate  # noqa: E402
from monaco4d.metrics import METRIC_VERSION  # noqa: E402

GOLDEN = Path(__file__).parent / "golden"
DOCS = Path(__file__).parents[2] / "docs" / "metrics.md"
# absolute tolerances: PSNR-type values are integer-exact up to float64 log10; libvmaf logs 6 decimals;
# SSIM filters in float32 (SIMD paths may differ in the last bits between CPUs)
TOL = {"psnr": 1e-9, "mpsnr": 1e-9, "delta_psnr": 1e-9, "pe": 1e-9, "vmaf": 1e-6, "ve": 1e-6, "ssim": 1e-6,
       "time_per_frame_s": 0.0}


def gt_digest(root: Path) -> str:
    """SHA-256 over what the evaluation reads: each JSON file's parsed content (canonical form) and each
    rgb/mask PNG's decoded pixels (dtype, shape, bytes) -- not the encoded bytes, so a zlib or OpenCV
    upgrade that re-encodes the same pixels differently does not change the digest."""
    import cv2
    import numpy as np

    h = hashlib.sha256()
    for p in sorted(Path(root).rglob("*")):
        rel = p.relative_to(root).as_posix()
        if not p.is_file():
            continue
        if p.suffix == ".json":
            h.update(rel.encode())
            h.update(json.dumps(json.loads(p.read_text()), sort_keys=True, separators=(",", ":")).encode())
        elif p.suffix == ".png" and ("/rgb/" in f"/{rel}" or "/mask/" in f"/{rel}"):
            px = cv2.imread(str(p), cv2.IMREAD_UNCHANGED)
            if px is None:
                raise ValueError(f"{p}: not a readable PNG")
            px = np.ascontiguousarray(px)
            h.update(rel.encode())
            h.update(f"{px.dtype.str}{px.shape}".encode())
            h.update(px.tobytes())
    return h.hexdigest()


def test_gt_digest_hashes_pixels_not_encodings(tmp_path):
    import cv2

    gt, _ = fixture_case(tmp_path)
    before = gt_digest(gt)
    pngs = sorted(gt.rglob("*.png"))
    assert pngs
    for p in pngs:  # the same pixels, encoded differently (another zlib level and strategy)
        px = cv2.imread(str(p), cv2.IMREAD_UNCHANGED)
        old = p.read_bytes()
        cv2.imwrite(str(p), px, [cv2.IMWRITE_PNG_COMPRESSION, 0,
                                 cv2.IMWRITE_PNG_STRATEGY, cv2.IMWRITE_PNG_STRATEGY_RLE])
        assert p.read_bytes() != old or len(pngs) == 1
    assert gt_digest(gt) == before
    js = gt / "monaco4d.json"
    js.write_text(json.dumps(json.loads(js.read_text()), indent=7))  # formatting only
    assert gt_digest(gt) == before
    px = cv2.imread(str(pngs[0]), cv2.IMREAD_UNCHANGED)
    px.flat[0] ^= 1  # one pixel value: the digest changes
    cv2.imwrite(str(pngs[0]), px)
    assert gt_digest(gt) != before


def fixture_case(tmp: Path) -> tuple[Path, Path]:
    gt = make_gt_root(tmp / "gt", seed=5)
    return gt, make_submission(gt, tmp / "sub", seed=3, drift=1.5, time_per_frame_s=4.0)


def tiny_case(gt: Path, tmp: Path) -> Path:
    return make_submission(gt, tmp / "tiny-sub", seed=11, noise=5.0, blur=1.0, time_per_frame_s=25.0, drift=0.5)


def compare(actual: dict, golden: dict) -> None:
    assert golden["metric_version"] == METRIC_VERSION, (
        "METRIC_VERSION changed: regenerate the goldens (--update) and add a docs/metrics.md changelog entry")
    exp = golden["summary"]
    assert set(actual["sequences"]) == set(exp["sequences"])
    for name, row in [*actual["sequences"].items(), ("mean", actual["mean"])]:
        ref = exp["mean"] if name == "mean" else exp["sequences"][name]
        for key in ("views", "frames", "empty_mask_images", "small_mask_images"):
            assert row[key] == ref[key], (name, key)
        for key, tol in TOL.items():
            assert (row[key] is None) == (ref[key] is None), (name, key)
            if ref[key] is not None:
                assert row[key] == pytest.approx(ref[key], abs=tol, rel=0), (name, key, row[key], ref[key])


def test_golden_fixture(tmp_path):
    gt, sub = fixture_case(tmp_path)
    golden = json.loads((GOLDEN / "fixture.json").read_text())
    assert gt_digest(gt) == golden["gt_digest"], "the test-written fixture changed: regenerate with --update"
    compare(evaluate(sub, gt), golden)


def test_golden_tiny(tiny_root, tmp_path):
    golden = json.loads((GOLDEN / "tiny.json").read_text())
    try:
        compare(evaluate(tiny_case(tiny_root, tmp_path), tiny_root), golden)
    except AssertionError as e:
        if gt_digest(tiny_root) != golden["gt_digest"]:
            raise AssertionError(f"{e}; the synthetic generator's tiny output changed since tiny.json was made: if "
                                 "the generator change is intended, regenerate: "
                                 "python tests/monaco4d/test_eval_golden.py --update") from e
        raise


def test_changelog_mentions_current_metric_version():
    assert f"## {METRIC_VERSION}" in DOCS.read_text(), "docs/metrics.md needs a changelog entry for METRIC_VERSION"


def _update() -> None:
    import tempfile

    from monaco4d.synth import generate

    GOLDEN.mkdir(exist_ok=True)
    with tempfile.TemporaryDirectory() as tmp:
        tmp = Path(tmp)
        gt, sub = fixture_case(tmp)
        cases = {"fixture": (gt, sub, "tests/monaco4d/test_eval_fixtures.make_gt_root(seed=5) + "
                             "make_submission(seed=3, drift=1.5, time 4.0)")}
        tiny = tmp / "tiny" / "root"
        generate(tiny, preset="tiny", section="main-straight", seed=7, progress=False)
        cases["tiny"] = (tiny, tiny_case(tiny, tmp), "synth tiny preset main-straight seed 7 + "
                         "make_submission(seed=11, noise=5, blur=1, drift=0.5, time 25.0)")
        for name, (g, s, how) in cases.items():
            data = {"metric_version": METRIC_VERSION, "generated_by": how, "gt_digest": gt_digest(g),
                    "summary": evaluate(s, g)}
            (GOLDEN / f"{name}.json").write_text(json.dumps(data, indent=2) + "\n")
            print(f"wrote {GOLDEN / f'{name}.json'}")


if __name__ == "__main__":
    if "--update" in sys.argv:
        _update()
    else:
        print(__doc__)
