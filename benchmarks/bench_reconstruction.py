"""Reconstruction-core benchmark: t = 0 initialisation time, test-view PSNR at t = 0 beside the coverage
ceiling, and per-frame step(t) time of 3DGS-Base, on a freshly generated synthetic sequence.

    python benchmarks/bench_reconstruction.py [--preset tiny|demo] [--seed 901] [--frames 5] [--iters 100]
                                       [--threads N] [--json out.json]

Coverage: the share of test-view pixels at t = 0 onto which at least one train pixel forward-splats with
its GT depth (train pixels back-projected and re-projected into the test view), with and without the test
view's sky pixels counted as covered (the issue's ~60-70 % counts them: the skybox is fitted from the train
views' sky); and the stricter share where the splatted point is the surface the test view sees (depth within
5 % of the test view's GT depth). PSNR is also reported over the strictly covered pixels, beside a reference
measured in the same run: the PSNR there of the train pixels themselves, forward-splatted with GT depth
(z-buffered, nearest point wins) — what exact geometry with one train view's colours gives; and over the pixels
whose surface some train / init view sees at a finer footprint than the test view, beside that finest view's
pixels sampled bilinearly there (image-based rendering with GT geometry, ``finest_view``). Reference for
the step time: the same finetune iterations with the dynamic layer rendered over the full train views instead
of the crop windows (``crop=False``), on the same model and frame in the same run, best of two each.
"""

from __future__ import annotations

import argparse
import json
import math
import statistics
import sys
import tempfile
import time
from pathlib import Path

import numpy as np
import torch


def train_points(seq, t: int = 0, static_only: bool = False) -> tuple[np.ndarray, np.ndarray]:
    """Every train pixel with finite GT depth at t (only static-mask ones with ``static_only``), back-projected:
    (points [M, 3], colours [M, 3] in [0, 1])."""
    pts, cols = [], []
    for c in seq.cameras(split="train"):
        if not c.exists_at(t):
            continue
        d = seq.depth(c, t)
        sel = np.isfinite(d) & (seq.mask(c, t) == 0) if static_only else np.isfinite(d)
        v, u = np.nonzero(sel)
        pts.append(c.unproject(np.stack([u + 0.5, v + 0.5], -1), d[v, u], t))
        cols.append(seq.rgb(c, t)[v, u].astype(np.float64) / 255.0)
    return np.concatenate(pts), np.concatenate(cols)


def _landing(c, pts: np.ndarray, t: int):
    """Integer pixel (u, v) and depth z of the points that land inside test camera c, and which did."""
    uv, z = c.project(pts, t)
    u, v = np.floor(uv[:, 0]).astype(int), np.floor(uv[:, 1]).astype(int)
    ok = (z > 0) & (u >= 0) & (v >= 0) & (u < c.width) & (v < c.height)
    return u[ok], v[ok], z[ok], ok


def coverage_masks(seq, t: int = 0, tol: float | None = None) -> dict[str, np.ndarray]:
    """Per test camera at t, bool [H, W]: pixels onto which a train pixel forward-splats with its GT depth
    (with ``tol``: only where the splatted point's depth is within ``tol`` (relative) of the test view's GT depth,
    i.e. the same surface and not an occluded one)."""
    pts, _ = train_points(seq, t)
    out = {}
    for c in seq.cameras(split="test"):
        if not c.exists_at(t):
            continue
        u, v, z, _ = _landing(c, pts, t)
        ok = np.ones(len(u), bool)
        if tol is not None:
            gt = seq.depth(c, t)
            ok = np.abs(z - gt[v, u]) <= tol * gt[v, u]
        hit = np.zeros((c.height, c.width), bool)
        hit[v[ok], u[ok]] = True
        out[c.id] = hit
    return out


def forward_splat(seq, t: int = 0) -> dict[str, np.ndarray]:
    """Per test camera at t, float [H, W, 3] in [0, 1]: the train views' static pixels forward-splatted with their
    GT depth, nearest point per pixel (0 where nothing lands)."""
    pts, cols = train_points(seq, t, static_only=True)
    out = {}
    for c in seq.cameras(split="test"):
        if not c.exists_at(t):
            continue
        u, v, z, ok = _landing(c, pts, t)
        order = np.argsort(-z)  # farthest first, so the nearest point is written last
        img = np.zeros((c.height, c.width, 3))
        img[v[order], u[order]] = cols[ok][order]
        out[c.id] = img
    return out


def finest_view(seq, t: int = 0) -> dict[str, tuple[np.ndarray, np.ndarray]]:
    """Per test camera at t: (ratio [H, W], colour [H, W, 3] in [0, 1]). ``ratio`` is the footprint of the finest
    train / init view that sees the test pixel's surface (GT depth; the view's own depth within 5 % at the reprojected
    pixel, static mask there) over the test pixel's footprint, +inf where no view sees it (and on sky); ``colour`` is
    that view's image sampled bilinearly there — image-based rendering from the single finest view, a reference for
    what the observations hold where they are finer than the test view."""
    from scipy.ndimage import map_coordinates

    # each view's layers decoded once, not once per test camera
    views = [(c, seq.depth(c, t), seq.mask(c, t) == 0, seq.rgb(c, t).astype(np.float64) / 255.0)
             for s in ("train", "init") for c in seq.cameras(split=s) if c.exists_at(t)]
    out = {}
    for cam in seq.cameras(split="test"):
        if not cam.exists_at(t):
            continue
        dep = seq.depth(cam, t)
        v, u = np.nonzero(np.isfinite(dep))
        pts = cam.unproject(np.stack([u + 0.5, v + 0.5], -1), dep[v, u], t)
        best, col = np.full(len(pts), np.inf), np.zeros((len(pts), 3))
        for c, d, static, rgb in views:
            uv, z = c.project(pts, t)
            cu, cv = np.floor(uv[:, 0]).astype(int), np.floor(uv[:, 1]).astype(int)
            inside = (z > 0) & (cu >= 0) & (cv >= 0) & (cu < c.width) & (cv < c.height)
            seen = np.zeros(len(pts), bool)
            seen[inside] = (np.abs(d[cv[inside], cu[inside]] - z[inside]) < 0.05 * z[inside]) & static[
                cv[inside], cu[inside]]
            f = z / c.K(t)[0, 0]
            better = seen & (f < best)
            col[better] = np.stack([map_coordinates(rgb[..., k], [uv[better, 1] - 0.5, uv[better, 0] - 0.5], order=1,
                                                    mode="nearest") for k in range(3)], -1)
            best[better] = f[better]
        ratio = np.full(dep.shape, np.inf)
        ratio[v, u] = best / (dep[v, u] / cam.K(t)[0, 0])
        img = np.zeros(dep.shape + (3,))
        img[v, u] = col
        out[cam.id] = (ratio, img)
    return out


def _psnr(a: np.ndarray, b: np.ndarray, mask: np.ndarray | None = None) -> float:
    err = ((a.astype(np.float64) - b.astype(np.float64)) / 255.0) ** 2
    mse = err.mean() if mask is None else err[mask].mean()
    return min(100.0, -10 * math.log10(max(mse, 1e-10)))


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--preset", default="tiny", choices=["tiny", "demo"])
    ap.add_argument("--seed", type=int, default=901)
    ap.add_argument("--frames", type=int, default=5,
                    help="frames to step through (t = 1 .. frames-1; the default 5 includes one static SH update, "
                         "at t = 4, as one frame in static_sh_every = 4 does in a whole run)")
    ap.add_argument("--iters", type=int, default=100)
    ap.add_argument("--threads", type=int, default=0, help="torch threads (0: torch's default)")
    ap.add_argument("--json", type=Path, default=None)
    args = ap.parse_args(argv)
    if args.threads:
        torch.set_num_threads(args.threads)

    from baselines.base3dgs import Base3DGS
    from monaco4d.dataset import Dataset
    from monaco4d.methods.data import DataGate
    from monaco4d.synth import generate

    with tempfile.TemporaryDirectory() as tmp:
        root = generate(Path(tmp) / "root", preset=args.preset, seed=args.seed, progress=False)
        seq = Dataset(root)[0]
        gate = DataGate(seq)
        method = Base3DGS({"iters": args.iters, "init_cache": "off", "seed": 0}, "cpu")
        t0 = time.perf_counter()
        init_stats = method.initialize(gate.view)
        init_s = time.perf_counter() - t0
        cov = coverage_masks(seq, 0, tol=0.05)
        land = coverage_masks(seq, 0)
        splat = forward_splat(seq, 0)
        finest = finest_view(seq, 0)
        psnrs, psnr_cov, covs, lands, lands_sky, ref_cov = [], [], [], [], [], []
        fine_share, fine_ours, fine_ibr = [], [], []
        for cam in seq.cameras(split="test"):
            if cam.exists_at(0):
                img, gt = method.render(cam, 0), seq.rgb(cam, 0)
                psnrs.append(_psnr(img, gt))
                psnr_cov.append(_psnr(img, gt, cov[cam.id]))
                ref_cov.append(_psnr((splat[cam.id] * 255).astype(np.float64), gt, cov[cam.id]))
                covs.append(float(cov[cam.id].mean()))
                lands.append(float(land[cam.id].mean()))
                lands_sky.append(float((land[cam.id] | ~np.isfinite(seq.depth(cam, 0))).mean()))
                ratio, ibr = finest[cam.id]
                fine = ratio < 1  # some view sees the surface finer than this test view
                fine_share.append(float(fine.mean()))
                fine_ours.append(_psnr(img, gt, fine))
                fine_ibr.append(_psnr(ibr * 255, gt, fine))
        steps, per_iter = [], []
        last = {}
        for t in range(1, min(args.frames, seq.num_frames)):
            gate.set_frame(t)
            t0 = time.perf_counter()
            last = method.step(t)
            dt = time.perf_counter() - t0
            steps.append(dt)
            per_iter.append(1e3 * last["stage_seconds"]["finetune"] / max(args.iters, 1))
            print(f"  t={t}: step {dt:.2f} s, loss {last['loss']:.4f}, train PSNR {last['psnr_train']:.2f} dB, "
                  f"M-PSNR {last['mpsnr_train']:.2f} dB, mask overlap {last['mask_overlap']:.3f}, "
                  f"gaussians {last['gaussians']}", flush=True)
        # reference: the same finetune with the dynamic layer rendered over the full views instead of crop windows
        # (same model, same frame, same machine); run last because it changes the model
        crop_ms, full_ms = [math.nan], [math.nan]
        for crop, acc in ((True, crop_ms), (False, full_ms), (True, crop_ms), (False, full_ms)) if steps else ():
            method.config["crop"] = crop
            t0 = time.perf_counter()
            method._finetune(t, 10)
            acc.append(100 * (time.perf_counter() - t0))  # ms per iteration
    res = {
        "preset": args.preset, "seed": args.seed, "iters": args.iters, "threads": torch.get_num_threads(),
        "init_s": round(init_s, 2), "init_stage_s": init_stats["stage_seconds"],
        "test_psnr_t0": round(statistics.mean(psnrs), 2), "test_psnr_covered_t0": round(statistics.mean(psnr_cov), 2),
        "coverage_t0": round(statistics.mean(lands), 3), "coverage_with_sky_t0": round(statistics.mean(lands_sky), 3),
        "coverage_same_surface_t0": round(statistics.mean(covs), 3),
        "forward_splat_psnr_covered_t0": round(statistics.mean(ref_cov), 2),
        "seen_finer_t0": round(statistics.mean(fine_share), 3),
        "test_psnr_seen_finer_t0": round(statistics.mean(fine_ours), 2),
        "finest_view_psnr_seen_finer_t0": round(statistics.mean(fine_ibr), 2),
        "step_s_mean": round(statistics.mean(steps), 3) if steps else None,
        "finetune_ms_per_iter": round(statistics.mean(per_iter), 1) if per_iter else None,
        "finetune_ms_per_iter_crop": round(min(crop_ms[1:] or crop_ms), 1),
        "finetune_ms_per_iter_full": round(min(full_ms[1:] or full_ms), 1),
        "gaussians": last.get("gaussians", init_stats["gaussians"]),
    }  # fmt: skip
    print(f"{args.preset} seed {args.seed}: t=0 init {res['init_s']} s; test PSNR t=0 {res['test_psnr_t0']} dB "
          f"(coverage {100 * res['coverage_with_sky_t0']:.1f} % with sky, {100 * res['coverage_t0']:.1f} % without; "
          f"same-surface coverage {100 * res['coverage_same_surface_t0']:.1f} %, PSNR there "
          f"{res['test_psnr_covered_t0']} dB vs {res['forward_splat_psnr_covered_t0']} dB for the train pixels "
          f"forward-splatted with GT depth; {100 * res['seen_finer_t0']:.1f} % seen finer by a train / init view, PSNR "
          f"there {res['test_psnr_seen_finer_t0']} dB vs {res['finest_view_psnr_seen_finer_t0']} dB for that view's "
          f"pixels, bilinear); "
          f"step({args.iters} it) {res['step_s_mean']} s/frame = {res['finetune_ms_per_iter']} ms/it "
          f"(same frame, 10 iterations: crop windows {res['finetune_ms_per_iter_crop']} ms/it vs full views "
          f"{res['finetune_ms_per_iter_full']} ms/it, "
          f"{res['finetune_ms_per_iter_full'] / max(res['finetune_ms_per_iter_crop'], 1e-9):.2f}x); "
          f"torch threads {res['threads']}")
    if args.json:
        args.json.write_text(json.dumps(res, indent=2))
    return 0


if __name__ == "__main__":
    sys.exit(main())
