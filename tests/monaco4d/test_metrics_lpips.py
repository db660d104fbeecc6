"""Optional LPIPS: only from local weights files (random weights here; nothing is downloaded)."""

from __future__ import annotations

import numpy as np
import pytest
import torch
from torch import nn

from monaco4d.errors import Monaco4DError
from monaco4d.metrics.lpips import LPIPS

CHANNELS = (64, 192, 384, 256, 256)


def alexnet_features() -> nn.Sequential:
    """torchvision's AlexNet ``features`` layout, written out (torchvision is not a dependency)."""
    return nn.Sequential(
        nn.Conv2d(3, 64, 11, 4, 2), nn.ReLU(), nn.MaxPool2d(3, 2),
        nn.Conv2d(64, 192, 5, padding=2), nn.ReLU(), nn.MaxPool2d(3, 2),
        nn.Conv2d(192, 384, 3, padding=1), nn.ReLU(),
        nn.Conv2d(384, 256, 3, padding=1), nn.ReLU(),
        nn.Conv2d(256, 256, 3, padding=1), nn.ReLU(), nn.MaxPool2d(3, 2),
    )


@pytest.fixture(scope="module")
def weights(tmp_path_factory):
    torch.manual_seed(0)
    feats = alexnet_features()
    state = {f"features.{k}": v for k, v in feats.state_dict().items()}
    lins = {f"lin{i}.model.1.weight": torch.rand(1, c, 1, 1) for i, c in enumerate(CHANNELS)}
    d = tmp_path_factory.mktemp("lpips")
    torch.save(state, d / "alexnet.pth")
    torch.save(lins, d / "lin.pth")
    return d, feats, lins


def reference_lpips(feats, lins, a, b):
    """LPIPS written with nn modules: slices after ReLUs 1, 4, 7, 9, 11 of AlexNet ``features``."""
    shift = torch.tensor([-0.030, -0.088, -0.188]).view(1, 3, 1, 1)
    scale = torch.tensor([0.458, 0.448, 0.450]).view(1, 3, 1, 1)

    def taps(x):
        x = ((torch.from_numpy(x).permute(2, 0, 1)[None].float() / 255) * 2 - 1 - shift) / scale
        out = []
        for i, layer in enumerate(feats):
            x = layer(x)
            if i in (1, 4, 7, 9, 11):
                out.append(x)
        return out

    total = 0.0
    with torch.no_grad():
        for i, (fa, fb) in enumerate(zip(taps(a), taps(b), strict=True)):
            na = fa / (fa.norm(dim=1, keepdim=True) + 1e-10)
            nb = fb / (fb.norm(dim=1, keepdim=True) + 1e-10)
            total += float(nn.functional.conv2d((na - nb) ** 2, lins[f"lin{i}.model.1.weight"]).mean())
    return total


def test_lpips_matches_module_reference_and_basic_properties(weights):
    d, feats, lins = weights
    lp = LPIPS.from_weights(f"{d / 'alexnet.pth'},{d / 'lin.pth'}")
    rng = np.random.default_rng(0)
    a = rng.integers(0, 256, (64, 80, 3), dtype=np.uint8)
    b = np.clip(a.astype(int) + rng.integers(-30, 30, a.shape), 0, 255).astype(np.uint8)
    assert lp(a, b) == pytest.approx(reference_lpips(feats, lins, a, b), rel=1e-5)
    assert lp(a, a) == pytest.approx(0.0, abs=1e-7)
    assert lp(a, b) > 0
    assert lp(a, b) == pytest.approx(lp(b, a), rel=1e-5)


def test_lpips_bad_weights(weights, tmp_path):
    d, _, _ = weights
    with pytest.raises(Monaco4DError, match="not found"):
        LPIPS.from_weights(tmp_path / "none.pth")
    with pytest.raises(Monaco4DError, match="missing lin0"):
        LPIPS.from_weights(d / "alexnet.pth")
    (tmp_path / "junk.pth").write_bytes(b"junk")
    with pytest.raises(Monaco4DError, match="cannot read"):
        LPIPS.from_weights(tmp_path / "junk.pth")


def test_evaluate_reports_lpips_only_with_weights(weights, tmp_path):
    from test_eval_fixtures import SEQ, make_gt_root, make_submission

    from monaco4d.evaluation import evaluate

    d, _, _ = weights
    gt = make_gt_root(tmp_path / "gt")
    sub = make_submission(gt, tmp_path / "sub")
    row = evaluate(sub, gt, vmaf=False, ssim=False,
                   lpips_weights=f"{d / 'alexnet.pth'},{d / 'lin.pth'}")["sequences"][SEQ]
    assert row["lpips"] is not None and row["lpips"] > 0
    assert evaluate(sub, gt, vmaf=False, ssim=False)["sequences"][SEQ]["lpips"] is None
