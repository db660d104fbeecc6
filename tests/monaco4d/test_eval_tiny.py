"""End-to-end on the synthetic generator's ``tiny`` preset: a blur+noise "method" scored by
``monaco4d eval`` and every number re-derived independently (scikit-image, numpy, libvmaf by hand)."""

from __future__ import annotations

import json

import numpy as np
import pytest
from skimage.metrics import peak_signal_noise_ratio
from test_eval_fixtures import direct_vmaf, make_submission

from monaco4d import io
from monaco4d.cli.main import main
from monaco4d.dataset import Dataset
from monaco4d.submission import validate_submission


@pytest.fixture(scope="module")
def tiny_sub(tiny_root, tmp_path_factory):
    return make_submission(tiny_root, tmp_path_factory.mktemp("tiny-sub") / "submission", seed=2, drift=0.3)


def test_tiny_end_to_end(tiny_root, tiny_sub, tmp_path):
    assert validate_submission(tiny_sub, tiny_root) == []
    out = tmp_path / "eval"
    assert main(["eval", str(tiny_sub), "--gt", str(tiny_root), "--out", str(out), "--workers", "2",
                 "--quiet"]) == 0
    summary = json.loads((out / "metrics_summary.json").read_text())
    details = json.loads((out / "metrics_details.json").read_text())
    ds = Dataset(tiny_root)
    for seq in ds:
        row = summary["sequences"][seq.id]
        psnrs, mpsnrs, deltas, vmafs, empty = [], [], [], [], 0
        tests = seq.cameras(split="test")
        assert row["views"] == len(tests) >= 1
        for cam in tests:
            curve = []
            for t in cam.frames:
                pred = io.read_rgb8(tiny_sub / seq.id / cam.id / f"{t:06d}.png") / 255.0
                gt = seq.rgb(cam, t) / 255.0
                mask = seq.mask(cam, t)
                curve.append(peak_signal_noise_ratio(gt, pred, data_range=1))
                sel = (mask >= 1) & (mask <= 65534)
                if sel.any():
                    mpsnrs.append(10 * np.log10(1 / (np.sum((pred - gt)[sel] ** 2) / (sel.sum() * 3))))
                else:
                    empty += 1
            psnrs += curve
            deltas.append(curve[0] - curve[-1])
            vmafs.append(direct_vmaf(tiny_sub / seq.id / cam.id, seq.path / "rgb" / cam.id, cam.first, tmp_path))
            assert details["sequences"][seq.id]["views"][cam.id]["vmaf"] == pytest.approx(vmafs[-1], abs=1e-6)
        assert row["psnr"] == pytest.approx(np.mean(psnrs), abs=1e-6)
        assert row["mpsnr"] == pytest.approx(np.mean(mpsnrs), abs=1e-6)
        assert row["empty_mask_images"] == empty
        assert row["delta_psnr"] == pytest.approx(np.mean(deltas), abs=1e-6)
        assert row["vmaf"] == pytest.approx(np.mean(vmafs), abs=1e-6)
        assert row["ve"] == pytest.approx(row["vmaf"] / 4.0) and row["pe"] == pytest.approx(row["psnr"] / 4.0)
    assert (out / "plots").is_dir() and len(list((out / "plots").glob("*.png"))) == len(summary["sequences"])
