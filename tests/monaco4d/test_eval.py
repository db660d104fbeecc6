"""End-to-end evaluation: numbers cross-checked against independent computations, outputs, bad input."""

from __future__ import annotations

import csv
import json
import shutil
import struct
import subprocess
import sys
import zlib

import numpy as np
import pytest
from skimage.metrics import peak_signal_noise_ratio, structural_similarity
from test_eval_fixtures import SEQ, direct_vmaf, make_gt_root, make_submission

from monaco4d import io
from monaco4d.cli.main import main
from monaco4d.evaluation import InvalidSubmission, evaluate
from monaco4d.metrics import METRIC_VERSION

ROW_KEYS = {"vmaf", "psnr", "mpsnr", "delta_psnr", "ssim", "time_per_frame_s", "ve", "pe", "views", "frames",
            "empty_mask_images"}


@pytest.fixture(scope="module")
def gt(tmp_path_factory):
    return make_gt_root(tmp_path_factory.mktemp("gt") / "root")


@pytest.fixture(scope="module")
def submission(gt, tmp_path_factory):
    return make_submission(gt, tmp_path_factory.mktemp("sub") / "submission", seed=3, drift=1.5)


@pytest.fixture(scope="module")
def result(gt, submission, tmp_path_factory):
    out = tmp_path_factory.mktemp("out") / "eval"
    summary, details = evaluate(submission, gt, out_dir=out, return_details=True)
    return summary, details, out


def test_summary_structure_is_the_contract(result):
    summary, _, _ = result
    assert set(summary) == {"format_version", "metric_version", "sequences", "mean"}
    assert summary["metric_version"] == METRIC_VERSION
    assert list(summary["sequences"]) == [SEQ]
    row = summary["sequences"][SEQ]
    assert ROW_KEYS <= set(row) and ROW_KEYS <= set(summary["mean"])
    assert row["lpips"] is None  # no weights given
    assert (row["views"], row["frames"], row["empty_mask_images"]) == (2, 9, 1)


def test_scores_match_independent_computations(gt, submission, result, tmp_path):
    summary, details, _ = result
    row = summary["sequences"][SEQ]
    psnrs, mpsnrs, ssims, deltas, vmafs = [], [], [], [], []
    for cam, first in (("ts_test_a", 0), ("ts_test_b", 1)):
        curve = []
        for t in range(first, 5):
            pred = io.read_rgb8(submission / SEQ / cam / f"{t:06d}.png") / 255.0
            ref = io.read_rgb8(gt / SEQ / "rgb" / cam / f"{t:06d}.png") / 255.0
            mask = io.read_png(gt / SEQ / "mask" / cam / f"{t:06d}.png")
            p = peak_signal_noise_ratio(ref, pred, data_range=1)
            curve.append(p)
            sel = (mask >= 1) & (mask <= 65534)
            if sel.any():
                mpsnrs.append(10 * np.log10(1 / (np.sum((pred - ref)[sel] ** 2) / (sel.sum() * 3))))
            ssims.append(structural_similarity(pred, ref, gaussian_weights=True, sigma=1.5,
                                               use_sample_covariance=False, data_range=1, channel_axis=-1))
        psnrs += curve
        deltas.append(curve[0] - curve[-1])
        vmafs.append(direct_vmaf(submission / SEQ / cam, gt / SEQ / "rgb" / cam, first, tmp_path))
        view = details["sequences"][SEQ]["views"][cam]
        assert [f["psnr"] for f in view["per_frame"]] == pytest.approx(curve, abs=1e-6)
        assert view["vmaf"] == pytest.approx(vmafs[-1], abs=1e-6)
    assert row["psnr"] == pytest.approx(np.mean(psnrs), abs=1e-6)
    assert row["mpsnr"] == pytest.approx(np.mean(mpsnrs), abs=1e-6)
    assert row["ssim"] == pytest.approx(np.mean(ssims), abs=5e-6)
    assert row["delta_psnr"] == pytest.approx(np.mean(deltas), abs=1e-6)
    assert row["delta_psnr"] > 0.2  # the fixture's method degrades over time
    assert row["vmaf"] == pytest.approx(np.mean(vmafs), abs=1e-6)
    assert row["ve"] == pytest.approx(row["vmaf"] / 4.0) and row["pe"] == pytest.approx(row["psnr"] / 4.0)
    assert summary["mean"]["psnr"] == row["psnr"]


def test_output_files(result):
    summary, _, out = result
    names = sorted(p.name for p in out.iterdir())
    assert names == ["metrics.csv", "metrics.md", "metrics_details.json", "metrics_frames.csv",
                     "metrics_summary.json", "plots"]
    assert json.loads((out / "metrics_summary.json").read_text()) == summary
    details = json.loads((out / "metrics_details.json").read_text())
    assert details["protocol"]["vmaf_model"] == "vmaf_v0.6.1" and details["protocol"]["libvmaf_version"]
    assert len(details["sequences"][SEQ]["views"]["ts_test_b"]["per_frame"]) == 4
    rows = list(csv.DictReader((out / "metrics.csv").open()))
    assert [r["sequence"] for r in rows] == [SEQ, "mean"]
    assert float(rows[0]["psnr"]) == summary["sequences"][SEQ]["psnr"]
    frames = list(csv.DictReader((out / "metrics_frames.csv").open()))
    assert len(frames) == 9 and sum(r["mask_empty"] == "True" for r in frames) == 1
    md = (out / "metrics.md").read_text()
    assert md.splitlines()[0].startswith("| Sequence | VMAF ↑ | PSNR ↑ | M-PSNR ↑ | ΔPSNR ↓ | Time (s) ↓ | VE ↑ | PE ↑")
    assert f"| {SEQ} | {summary['sequences'][SEQ]['vmaf']:.2f} |" in md
    plot = out / "plots" / f"{SEQ}_psnr.png"
    assert plot.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    assert not [p for p in out.iterdir() if p.name.startswith(".")]  # no temp dir left behind


def test_workers_do_not_change_scores(gt, submission, result):
    summary, _, _ = result
    assert evaluate(submission, gt, workers=2) == summary


def test_stride_and_no_vmaf(gt, submission):
    s = evaluate(submission, gt, stride=2, vmaf=False, ssim=False, progress=True)
    row = s["sequences"][SEQ]
    assert row["vmaf"] is None and row["ve"] is None and row["ssim"] is None
    assert row["frames"] == 5  # ts_test_a: 0, 2, 4; ts_test_b: 1, 3
    assert row["psnr"] is not None and row["pe"] == pytest.approx(row["psnr"] / 4.0)


def test_missing_mask_layer_gives_null_mpsnr(gt, submission, tmp_path):
    gt2 = shutil.copytree(gt, tmp_path / "gt")
    shutil.rmtree(gt2 / SEQ / "mask")
    row = evaluate(submission, gt2, vmaf=False)["sequences"][SEQ]
    assert row["mpsnr"] is None and row["empty_mask_images"] == 0


def _png_with_bad_zlib(width, height) -> bytes:
    """A PNG whose chunks and CRCs are intact but whose IDAT is not a valid zlib stream."""
    def chunk(kind, data):
        return struct.pack(">I", len(data)) + kind + data + struct.pack(">I", zlib.crc32(kind + data))
    ihdr = struct.pack(">IIBBBBB", width, height, 8, 2, 0, 0, 0)
    return b"\x89PNG\r\n\x1a\n" + chunk(b"IHDR", ihdr) + chunk(b"IDAT", b"garbage" * 10) + chunk(b"IEND", b"")


@pytest.mark.parametrize("workers", [1, 2])
def test_undecodable_render_is_invalid_and_nothing_written(gt, submission, tmp_path, workers):
    sub = shutil.copytree(submission, tmp_path / "sub")
    bad = sub / SEQ / "ts_test_b" / "000003.png"
    bad.write_bytes(_png_with_bad_zlib(64, 48))
    out = tmp_path / "out"
    with pytest.raises(InvalidSubmission) as err:
        evaluate(sub, gt, out_dir=out, workers=workers, vmaf=False)
    assert err.value.problems == [f"{bad}: corrupt or truncated PNG"]
    assert not out.exists()


def test_invalid_submission_raises_with_all_problems_and_writes_nothing(gt, submission, tmp_path):
    sub = shutil.copytree(submission, tmp_path / "sub")
    (sub / SEQ / "ts_test_a" / "000001.png").unlink()
    (sub / SEQ / "ts_test_b" / "000002.png").write_bytes(b"junk")
    out = tmp_path / "out"
    with pytest.raises(InvalidSubmission) as err:
        evaluate(sub, gt, out_dir=out)
    assert len(err.value.problems) == 2
    assert not out.exists()


def test_cli_eval_and_invalid_exit_code(gt, submission, tmp_path):
    out = tmp_path / "cli-out"
    proc = subprocess.run([sys.executable, "-m", "monaco4d.cli.main", "eval", str(submission), "--gt", str(gt),
                           "--out", str(out), "--no-vmaf", "--workers", "2"], capture_output=True, text=True)
    assert proc.returncode == 0, proc.stderr
    assert f"| {SEQ} |" in proc.stdout and (out / "metrics_summary.json").is_file()
    sub = shutil.copytree(submission, tmp_path / "bad")
    (sub / SEQ / "ts_test_a" / "000001.png").unlink()
    (sub / SEQ / "extra.txt").write_text("x")
    proc = subprocess.run([sys.executable, "-m", "monaco4d.cli.main", "eval", str(sub), "--gt", str(gt),
                           "--out", str(tmp_path / "bad-out")], capture_output=True, text=True)
    assert proc.returncode == 1
    assert "Traceback" not in proc.stderr
    lines = proc.stderr.strip().splitlines()
    assert any(line.startswith(f"{sub / SEQ / 'ts_test_a' / '000001.png'}: missing frame") for line in lines)
    assert any(line.startswith(f"{sub / SEQ / 'extra.txt'}: unexpected file") for line in lines)
    assert not (tmp_path / "bad-out").exists()
    assert main(["validate-submission", str(submission), "--gt", str(gt)]) == 0


def test_cli_gt_errors_are_one_line(submission, tmp_path, capsys):
    rc = main(["eval", str(submission), "--gt", str(tmp_path / "nowhere"), "--no-vmaf"])
    assert rc == 1
    err = capsys.readouterr().err
    assert len(err.strip().splitlines()) == 1 and "nowhere" in err


@pytest.mark.parametrize("workers", [1, 2])
def test_broken_gt_file_is_a_one_line_error(gt, submission, tmp_path, workers):
    from monaco4d.errors import Monaco4DError

    gt2 = shutil.copytree(gt, tmp_path / "gt")
    (gt2 / SEQ / "mask" / "ts_test_a" / "000002.png").write_bytes(b"broken")
    with pytest.raises(Monaco4DError, match="000002.png: not a PNG") as err:
        evaluate(submission, gt2, vmaf=False, workers=workers, out_dir=tmp_path / "out")
    assert not isinstance(err.value, InvalidSubmission)
    assert not (tmp_path / "out").exists()


def test_public_signature_and_sequence_selection(gt, submission, tmp_path):
    import inspect

    params = list(inspect.signature(evaluate).parameters)
    assert params[:9] == ["submission_dir", "gt_root", "out_dir", "sequences", "vmaf", "workers", "stride",
                          "progress", "ffmpeg"]
    s = evaluate(submission, gt, None, [SEQ], False, 1, 1, False, None)
    assert list(s["sequences"]) == [SEQ] and s["sequences"][SEQ]["vmaf"] is None
    with pytest.raises(InvalidSubmission) as err:
        evaluate(submission, gt, sequences=["not-a-sequence"], vmaf=False)
    assert "requested sequence is not in the GT root" in err.value.problems[0]
