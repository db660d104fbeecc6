"""The per-step ops of the streaming fit on CPU outside the rasteriser: the photometric loss (0.8 L1 + 0.2 (1 - SSIM),
masked), the layer composite and the SH colours toward each camera, forward + backward, compiled (numba, the default
on CPU) vs the torch path, same inputs.

    python benchmarks/bench_losses.py [--reps 30] [--threads N]

Sizes: tiny's crop windows (4 views of 160x56, the 3DGS-Base step at t = 3), a full tiny view batch (6 x 160x90)
and a full demo batch (4 x 320x180); SH colours (degree 1, the default) for tiny's dynamic layer (3 000 Gaussians,
4 views), demo's (6 000, 4 views) and tiny's static layer in an SH-only update (40 000, 2 views). Each figure is
the best of three means over --reps calls; the ratio is torch / compiled in the same run. The values are checked
equal before timing.
"""

from __future__ import annotations

import argparse
import time

import torch

from fastflowgs.optim.losses import photometric_loss
from fastflowgs.render.sh import sh_to_color
from fastflowgs.render.sh_numba import sh_colors_cpu
from fastflowgs.scene.layers import composite_layers

SIZES = {"tiny crop windows": (4, 56, 160), "tiny full views": (6, 90, 160), "demo full views": (4, 180, 320)}
SH_SIZES = {"tiny dynamic layer": (3000, 4), "demo dynamic layer": (6000, 4), "tiny static layer": (40000, 2)}


def _time(fn, reps: int) -> float:
    fn()
    best = float("inf")
    for _ in range(3):
        t0 = time.perf_counter()
        for _ in range(reps):
            fn()
        best = min(best, (time.perf_counter() - t0) / reps)
    return best * 1e3


def _loss_ms(c: int, h: int, w: int, g: torch.Generator, reps: int) -> list[float]:
    gt = torch.rand((c, h, w, 3), generator=g)
    pred = (gt + 0.1 * torch.randn((c, h, w, 3), generator=g)).clamp(0, 1).requires_grad_(True)
    mask = torch.rand((c, h, w), generator=g) > 0.5
    ref, got = (float(photometric_loss(pred, gt, mask, fused=f).detach()) for f in (False, True))
    assert abs(ref - got) < 1e-5, (ref, got)
    return [_time(lambda f=f: photometric_loss(pred, gt, mask, fused=f).backward(), reps) for f in (False, True)]


def _composite_ms(c: int, h: int, w: int, g: torch.Generator, reps: int) -> list[float]:
    ins = [torch.rand((c, h, w, k), generator=g) for k in (3, 1, 1, 3, 1, 1, 3)]
    ins[0].requires_grad_(True)
    ins[1].requires_grad_(True)
    up = torch.rand((c, h, w, 3), generator=g)
    ref, got = (composite_layers(*ins, fused=f).detach() for f in (False, True))
    assert torch.allclose(ref, got, atol=1e-6)
    return [_time(lambda f=f: composite_layers(*ins, fused=f).backward(up), reps) for f in (False, True)]


def _sh_ms(n: int, c: int, g: torch.Generator, reps: int) -> list[float]:
    means = (10 * torch.randn((n, 3), generator=g)).requires_grad_(True)
    coeffs = (0.3 * torch.randn((n, 4, 3), generator=g)).requires_grad_(True)
    centers = 30 * torch.randn((c, 3), generator=g)
    up = torch.rand((c, n, 3), generator=g)
    paths = (lambda: sh_to_color(1, means[None] - centers[:, None], coeffs[None]),
             lambda: sh_colors_cpu(1, means, coeffs, centers))
    assert torch.allclose(paths[0]().detach(), paths[1]().detach(), atol=1e-5)
    return [_time(lambda f=f: f().backward(up), reps) for f in paths]


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--reps", type=int, default=30)
    ap.add_argument("--threads", type=int, default=0, help="torch threads (0: torch's default)")
    args = ap.parse_args(argv)
    if args.threads:
        torch.set_num_threads(args.threads)
    g = torch.Generator().manual_seed(0)
    print(f"{'op':<10} {'size':<20} {'torch ms':>9} {'compiled ms':>12} {'ratio':>6}")
    for name, (c, h, w) in SIZES.items():
        for op, fn in (("loss", _loss_ms), ("composite", _composite_ms)):
            ms = fn(c, h, w, g, args.reps)
            print(f"{op:<10} {name:<20} {ms[0]:>9.2f} {ms[1]:>12.2f} {ms[0] / ms[1]:>5.1f}x", flush=True)
    for name, (n, c) in SH_SIZES.items():
        ms = _sh_ms(n, c, g, args.reps)
        print(f"{'sh colours':<10} {name:<20} {ms[0]:>9.2f} {ms[1]:>12.2f} {ms[0] / ms[1]:>5.1f}x", flush=True)
    print(f"torch threads {torch.get_num_threads()}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
