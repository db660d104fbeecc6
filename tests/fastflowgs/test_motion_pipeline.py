"""predict_motion on a synthetic `tiny` sequence with the oracle level: Gaussians land near their GT positions.

Dynamic Gaussians are placed on the car's surface at frame t0 by back-projecting the train views'
depth at instance pixels; GT at t0 + 1 is each point moved by flow3d at the pixel it came from.
"""

from __future__ import annotations

import numpy as np
import pytest
import torch

from fastflowgs.motion import ViewGroup, predict_motion
from fastflowgs.render import rasterize
from monaco4d.dataset import Dataset

T = torch.float64


def _frame_with_car(seq, cams) -> int:
    for t in range(seq.num_frames - 1):
        seen = sum(int(((seq.mask(c, t) > 0) & (seq.mask(c, t) < 65535)).sum() >= 40) for c in cams)
        if seen >= 3:
            return t
    raise AssertionError("no frame shows the car in 3 train views")


def _scene(seq, t0: int, stride: int = 2):
    cams = seq.cameras("train")
    pts, gt, inst = [], [], []
    for c in cams:
        m, d, f3 = seq.mask(c, t0), seq.depth(c, t0), seq.flow3d(c, t0)
        rr, cc = np.nonzero((m >= 1) & (m < 65535))
        keep = (rr % stride == 0) & (cc % stride == 0)
        rr, cc = rr[keep], cc[keep]
        p = c.unproject(np.stack([cc + 0.5, rr + 0.5], -1), d[rr, cc].astype(np.float64), t0)
        pts.append(p)
        gt.append(p + f3[rr, cc])
        inst.append(m[rr, cc].astype(np.int64))
    pts, gt = torch.tensor(np.concatenate(pts)), torch.tensor(np.concatenate(gt))
    return cams, pts, gt, torch.tensor(np.concatenate(inst))


def _group(seq, cams, pts, t0: int) -> ViewGroup:
    N = len(pts)
    W, H = cams[0].size

    def stack(f):
        return torch.tensor(np.stack([f(c) for c in cams]))

    Ks0, W0 = stack(lambda c: c.K(t0)), stack(lambda c: c.w2c(t0))
    out = rasterize(pts, torch.tensor([[1.0, 0, 0, 0]] * N, dtype=T), torch.full((N, 3), 0.02, dtype=T),
                    torch.full((N,), 0.95, dtype=T), torch.full((N, 3), 0.5, dtype=T), W0, Ks0, W, H, top_k=8)
    flows = stack(lambda c: np.nan_to_num(seq.optical_flow(c, t0)))[None].to(T)
    conf = stack(lambda c: np.isfinite(seq.optical_flow(c, t0)).all(-1))[None].to(T)
    m0 = stack(lambda c: seq.mask(c, t0).astype(np.int64))
    m1 = stack(lambda c: seq.mask(c, t0 + 1).astype(np.int64))
    return ViewGroup(out.topk_ids, out.topk_weights, out.means2d, flows, conf, m0, m1, Ks0, W0,
                     stack(lambda c: c.K(t0 + 1)), stack(lambda c: c.w2c(t0 + 1)))


def test_oracle_prediction_lands_dynamic_gaussians_near_their_gt_positions(tiny_root):
    seq = Dataset(tiny_root)[0]
    cams = seq.cameras("train")
    t0 = _frame_with_car(seq, cams)
    cams, pts, gt, inst = _scene(seq, t0)
    N = len(pts)
    pred = predict_motion(pts, torch.zeros(N, 3, 3, dtype=T), inst, [_group(seq, cams, pts, t0)], None)
    motion = (gt - pts).norm(dim=-1)
    err = (pred.means - gt).norm(dim=-1)
    scale = float(motion.median())
    assert scale > 0.05  # the car moves
    assert bool(pred.dynamic.all())  # every point sits on its car at t0
    assert int(pred.fused.sum()) >= 0.3 * N  # most points triangulated by at least one level
    # stated distance: median error within 20 % and 90th percentile within 40 % of the median motion
    # (measured on tiny, every frame: median 0.4-13 %, p90 9-26 %; 160x90 px limits the precision)
    assert float(err.median()) < 0.2 * scale, (float(err.median()), scale)
    assert float(torch.quantile(err, 0.9)) < 0.4 * scale, (float(torch.quantile(err, 0.9)), scale)
    assert float(err[pred.fused].median()) < 0.2 * scale
    assert 0.5 * scale < pred.q < 2.0 * scale  # q_t: the median triangulated displacement
    stats = pred.stats(["oracle"])
    assert stats["triangulated"]["oracle"] == int(pred.fused.sum()) and stats["q_t"] == pred.q
    # without the fallbacks (the paper's temporal term), untriangulated Gaussians stay behind
    stay = predict_motion(pts, torch.zeros(N, 3, 3, dtype=T), inst, [_group(seq, cams, pts, t0)], None,
                          untriangulated_follow=False, single_view=False)  # fmt: skip
    left = ~stay.fused & stay.valid
    if bool(left.any()):
        torch.testing.assert_close(stay.means[left], pts[left])


@pytest.fixture(scope="module")
def two_cars_onboard(tmp_path_factory):
    from monaco4d.synth import generate

    out = tmp_path_factory.mktemp("two_cars") / "root"
    generate(out, preset="tiny", cars=2, frames=2, modalities=("trackside", "onboard"), seed=5, progress=False)
    return out


def test_oracle_prediction_with_two_cars_and_moving_onboard_cameras(two_cars_onboard):
    """Two instances, car-mounted (moving) train cameras: rays are lifted with each camera's pose at t."""
    seq = Dataset(two_cars_onboard)[0]
    assert any(not c.is_static for c in seq.cameras("train"))
    cams, pts, gt, inst = _scene(seq, 0, stride=5)
    N = len(pts)
    pred = predict_motion(pts, torch.zeros(N, 3, 3, dtype=T), inst, [_group(seq, cams, pts, 0)], None)
    err = (pred.means - gt).norm(dim=-1)
    motion = (gt - pts).norm(dim=-1)
    assert sorted(inst.unique().tolist()) == [1, 2]
    for i in (1, 2):
        m = inst == i
        scale = float(motion[m].median())
        assert int(pred.fused[m].sum()) > 0.1 * int(m.sum())
        # measured (seed 5): median 0.02-0.03 m, p90 0.25-0.37 m for 2.5-2.7 m of motion
        assert float(err[m].median()) < 0.2 * scale and float(torch.quantile(err[m], 0.9)) < 0.4 * scale
