"""Renderer benchmark: forward+backward time of the CPU backends (pure torch, compiled numba) vs the
brute-force reference and a straightforward dense per-tile renderer, and peak memory at 320x180 / 50k Gaussians.

    python benchmarks/bench_render.py [--quick] [--reps 5]

Prints one row per (resolution, N): milliseconds (median of reps; min in brackets), process CPU
milliseconds, and the speed-ups measured in the same run. Baselines that would exceed the time or
memory budget are skipped and say so.
"""

from __future__ import annotations

import argparse
import json
import math
import resource
import statistics
import subprocess
import sys
import time

import torch


def make_scene(N: int, W: int, H: int, seed: int = 0, dtype=torch.float32):
    """N Gaussians filling a 2..6 m deep frustum; sigma ~ 0.3-5 px at 160x90, opacities 0.05-0.95."""
    g = torch.Generator().manual_seed(seed)
    z = torch.rand(N, generator=g) * 4 + 2
    x = (torch.rand(N, generator=g) * 2 - 1) * z * 0.6
    y = (torch.rand(N, generator=g) * 2 - 1) * z * 0.6 * H / W
    means = torch.stack([x, y, z], -1)
    quats = torch.randn(N, 4, generator=g)
    scales = torch.exp(torch.rand(N, 3, generator=g) * 2.0 - 4.5) * (160.0 / W) ** 0
    opac = torch.rand(N, generator=g) * 0.9 + 0.05
    colors = torch.rand(N, 3, generator=g)
    f = 0.8 * W
    K = torch.tensor([[[f, 0, W / 2], [0, f, H / 2], [0, 0, 1]]])
    vm = torch.eye(4)[None]
    params = [t.to(dtype).requires_grad_() for t in (means, quats, scales, opac, colors)]
    return params, vm.to(dtype), K.to(dtype)


def _time(fn, reps: int) -> tuple[float, float, float]:
    """(median wall ms, min wall ms, min process-CPU ms) over reps after one warm-up."""
    fn()
    walls, cpus = [], []
    for _ in range(reps):
        w0, c0 = time.perf_counter(), time.process_time()
        fn()
        walls.append(1e3 * (time.perf_counter() - w0))
        cpus.append(1e3 * (time.process_time() - c0))
    return statistics.median(walls), min(walls), min(cpus)


def _fwd_bwd(kind: str, params, vm, K, W, H, **kw):
    """A closure running forward + backward of one renderer: "torch" / "numba" (the CPU backends), "dense"
    (dense per-tile variant) or "brute" (every pixel x every Gaussian)."""
    from fastflowgs.render import rasterize
    from fastflowgs.render.reference import render_brute_force, render_dense_tiles

    def run():
        for p in params:
            p.grad = None
        if kind in ("torch", "numba"):
            out = rasterize(*params, vm, K, W, H, backend=kind, **kw)
            col, a, d = out.colors, out.alphas, out.depths
        elif kind == "dense":
            col, a, d = render_dense_tiles(*params, vm, K, W, H)
        else:
            out = render_brute_force(*params, vm, K, W, H)
            col, a, d = out.colors, out.alphas, out.depths
        (col.sum() + d.sum() + a.sum()).backward()

    return run


def _dense_block_elements(params, vm, K, W, H) -> int:
    """C * tiles * (longest tile list) * 256: the size of the dense variant's alpha block."""
    from fastflowgs.render.projection import covariance_3d, project_gaussians
    from fastflowgs.render.tiles import gsplat_tile_rect

    with torch.no_grad():
        pr = project_gaussians(params[0], covariance_3d(params[1], params[2]), vm, K, W, H, 0.3, 0.01, 1e10,
                               opacities=params[3])
        rect = torch.div(gsplat_tile_rect(pr.means2d, pr.radii_xy, W, H), 16, rounding_mode="floor")[0]
        TX, TY = math.ceil(W / 16), math.ceil(H / 16)
        cnt = torch.zeros(TY + 1, TX + 1)
        live = pr.radii[0] > 0
        for x0, x1, y0, y1 in rect[live].tolist():  # 2D difference array of tile coverage
            cnt[y0, x0] += 1
            cnt[y0, x1] -= 1
            cnt[y1, x0] -= 1
            cnt[y1, x1] += 1
        cov = cnt.cumsum(0).cumsum(1)[:TY, :TX]
    return int(TX * TY * cov.max().item() * 256)


def scene_stats(params, vm, K, W, H) -> dict:
    from fastflowgs.render import rasterize

    with torch.no_grad():
        out = rasterize(*params, vm, K, W, H, backend="torch", top_k=64)
    n = (out.topk_ids >= 0).sum(-1).float()
    return {"mean_alpha": float(out.alphas.mean()), "contributors_per_px": float(n.mean())}


def _peak_rss_mb() -> float:
    """This process's peak resident set (VmHWM). ru_maxrss would do, but Linux carries it across
    exec from the parent, so a child started by a big parent would report the parent's peak."""
    try:
        with open("/proc/self/status") as fh:
            for line in fh:
                if line.startswith("VmHWM:"):
                    return int(line.split()[1]) / 1024
    except OSError:
        pass
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024


def peak_memory_child(W: int, H: int, N: int) -> None:
    """Run in a subprocess: print JSON with the peak RSS before and after one forward+backward."""
    params, vm, K = make_scene(N, W, H)
    base = _peak_rss_mb()
    _fwd_bwd("torch", params, vm, K, W, H)()
    print(json.dumps({"baseline_mb": base, "peak_mb": _peak_rss_mb()}))


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--reps", type=int, default=5)
    ap.add_argument("--quick", action="store_true", help="only 160x90 with 2k and 10k Gaussians")
    ap.add_argument("--brute-budget-s", type=float, default=60.0, help="skip brute force above this estimate")
    ap.add_argument("--brute-max-pairs", type=float, default=6e7, help="skip brute force above N*H*W")
    ap.add_argument("--dense-max-elements", type=float, default=1.5e7, help="skip dense tiles above this block size")
    ap.add_argument("--sizes", default="160x90,320x180", help="comma-separated WxH list")
    ap.add_argument("--counts", default="2000,10000,50000", help="comma-separated Gaussian counts")
    ap.add_argument("--no-memory", action="store_true", help="skip the peak-memory subprocess")
    ap.add_argument("--threads", type=int, default=0, help="torch.set_num_threads (0 = leave the default)")
    ap.add_argument("--memory-child", nargs=3, type=int, metavar=("W", "H", "N"), help=argparse.SUPPRESS)
    args = ap.parse_args()
    if args.memory_child:
        peak_memory_child(*args.memory_child)
        return 0
    if args.threads:
        torch.set_num_threads(args.threads)
    print(f"torch {torch.__version__}, threads {torch.get_num_threads()}, reps {args.reps}")
    sizes = [tuple(int(v) for v in wh.split("x")) for wh in args.sizes.split(",")]
    counts = [int(n) for n in args.counts.split(",")]
    if args.quick:
        sizes, counts = [(160, 90)], [2000, 10000]
    # one small scene where the brute-force reference can actually run within the budget
    cases = ([(160, 90, 300)] if (160, 90) in sizes else []) + [(W, H, N) for W, H in sizes for N in counts]
    hdr = f"{'res':>8} {'N':>6} {'contrib/px':>10} {'torch ms (min)':>16} {'cpu ms':>7} {'numba ms':>9} {'x torch':>8} {'dense ms':>10} {'x dense':>8} {'brute ms':>10} {'x brute':>8}"  # noqa: E501
    print(hdr)
    for W, H, N in cases:
        params, vm, K = make_scene(N, W, H)
        st = scene_stats(params, vm, K, W, H)
        med, mn, cpu = _time(_fwd_bwd("torch", params, vm, K, W, H), args.reps)
        nmed, _, _ = _time(_fwd_bwd("numba", params, vm, K, W, H), args.reps)
        dense = "skipped"
        x_dense = "-"
        n_el = _dense_block_elements(params, vm, K, W, H)
        if n_el <= args.dense_max_elements:
            dmed, _, _ = _time(_fwd_bwd("dense", params, vm, K, W, H), max(1, args.reps // 2))
            dense, x_dense = f"{dmed:.0f}", f"{dmed / med:.1f}"
        else:
            dense = f"skip({n_el / 1e6:.0f}M)"
        brute, x_brute = "skipped", "-"
        # brute force costs ~ N * H * W; calibrate on a 200-Gaussian run
        small, svm, sK = make_scene(200, W, H)
        t0 = time.perf_counter()
        _fwd_bwd("brute", small, svm, sK, W, H)()
        est = (time.perf_counter() - t0) * N / 200
        # its autograd graph keeps ~40 bytes per (pixel, Gaussian): cap that too
        if est <= args.brute_budget_s and N * W * H <= args.brute_max_pairs:
            bmed, _, _ = _time(_fwd_bwd("brute", params, vm, K, W, H), 1)
            brute, x_brute = f"{bmed:.0f}", f"{bmed / med:.0f}"
        else:
            brute = f"~{est:.0f}s est"
            x_brute = f"~{1e3 * est / med:.0f}"
        print(
            f"{W}x{H:<4} {N:>6} {st['contributors_per_px']:>10.1f} {med:>9.1f} ({mn:>5.1f}) {cpu:>7.0f} "
            f"{nmed:>9.1f} {med / nmed:>8.1f} "
            f"{dense:>10} {x_dense:>8} {brute:>10} {x_brute:>8}",
            flush=True,
        )
    if not (args.quick or args.no_memory):
        res = subprocess.run(
            [sys.executable, __file__, "--memory-child", "320", "180", "50000"],
            capture_output=True,
            text=True,
            check=True,
        )
        mem = json.loads(res.stdout.strip().splitlines()[-1])
        print(
            f"peak RSS 320x180 / 50k forward+backward: {mem['peak_mb']:.0f} MB "
            f"(process baseline before rendering {mem['baseline_mb']:.0f} MB; target < 2048 MB)"
        )
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
