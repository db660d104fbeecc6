"""The compiled CPU backend: EWA projection, SH colours (`sh_numba.py`), binning and compositing in numba, backwards
written out.

Same rules and outputs as the pure-PyTorch backend (`cpu.py`, the reference every rule test runs on):
the candidate pixel box of a Gaussian is gsplat's tile rectangle intersected with its opacity-aware
ellipse box (`tiles.candidate_boxes`), rows are sorted by (camera, tile, depth, flat index), and each
pixel sees its tile's list front to back exactly as in gsplat's forward kernel: alpha = min(0.999,
o exp(-sigma)), skip alpha < 1/255 (and sigma < 0), stop before the first Gaussian whose next
transmittance would be <= 1e-4 (the loop runs rows outer, the tile's pixels inner, so a row's Gaussian
is read once per tile). The backward walks the same lists back to front from each pixel's last
contributing row, recovering T by division as gsplat's backward kernel does, and writes one gradient
row per (Gaussian, tile) pair, so tiles run in parallel without atomics; `_reduce_rows` sums them per
Gaussian.

Why a second CPU backend: the vectorised backend evaluates every padded (row, pixel) pair of a bucket
and builds an autograd graph of ~250 small ops per call; here a pixel stops at T_STOP and culled pairs
cost a comparison. Measured: 1.4-3.2x faster on full frames (benchmarks/bench_render.py), 2.2x per
3DGS-Base step on tiny (docs/renderer.md).
"""

from __future__ import annotations

import math

import numba
import numpy as np
import torch
from numba import njit, prange
from torch import Tensor

from .api import RenderOutput
from .constants import (
    ALPHA_MAX,
    ALPHA_MIN,
    FOV_CLAMP,
    GAUSSIAN_EXTEND,
    GSPLAT_TILE,
    RADIUS_CLIP,
    T_STOP,
)
from .cpu import assemble_output, gaussian_colors
from .projection import camera_centers

DEFAULT_TILE = 4  # divides gsplat's 16, so the binning stays exact (tiles.py); 4 was fastest (bench_render.py)
CHUNK = 4  # tiles per scheduling chunk of the parallel loops


def match_torch_threads(threads: int | None = None) -> None:
    """Run numba's parallel loops on ``threads`` workers (default torch's intra-op count), within numba's pool."""
    numba.set_num_threads(max(1, min(threads or torch.get_num_threads(), numba.config.NUMBA_NUM_THREADS)))


@njit(parallel=True, cache=True)
def _boxes(m2d, cov2d, opac, radii, W, H, ts, box, n_tiles):  # pragma: no cover - compiled
    """Per flat Gaussian its candidate pixel box ``box [CN, 4]`` (u0, u1, v0, v1) and how many ts-tiles it touches
    (``n_tiles [CN]``, 0: culled): `tiles.candidate_boxes` (gsplat's 16-px tile rectangle of its per-axis radii,
    intersected with its opacity-aware ellipse box), the same arithmetic in float64."""
    G = GSPLAT_TILE
    tw, th = (W + G - 1) // G, (H + G - 1) // G
    big = float(max(W, H) + 2 * G)
    for g in prange(m2d.shape[0]):
        n_tiles[g] = 0
        o = float(opac[g])
        q = 2.0 * math.log(max(o / ALPHA_MIN, 1e-30))
        rx, ry = radii[g, 0], radii[g, 1]
        mx, my = float(m2d[g, 0]), float(m2d[g, 1])
        if not (rx > 0 and ry > 0 and q >= 0 and math.isfinite(mx) and math.isfinite(my)):
            continue
        ex = math.sqrt(q * max(float(cov2d[g, 0]), 0.0)) * (1 + 1e-6) + 1e-3
        ey = math.sqrt(q * max(float(cov2d[g, 2]), 0.0)) * (1 + 1e-6) + 1e-3
        rx0 = min(max(math.floor(mx / G - rx / G), 0), tw) * G
        rx1 = min(max(math.ceil(mx / G + rx / G), 0), tw) * G
        ry0 = min(max(math.floor(my / G - ry / G), 0), th) * G
        ry1 = min(max(math.ceil(my / G + ry / G), 0), th) * G
        mxc, myc = min(max(mx, -big), 2 * big), min(max(my, -big), 2 * big)
        u0 = max(max(int(math.ceil(min(max(mxc - ex - 0.5, -big), 2 * big))), int(rx0)), 0)
        u1 = min(min(int(math.floor(min(max(mxc + ex - 0.5, -big), 2 * big))), int(rx1) - 1), W - 1)
        v0 = max(max(int(math.ceil(min(max(myc - ey - 0.5, -big), 2 * big))), int(ry0)), 0)
        v1 = min(min(int(math.floor(min(max(myc + ey - 0.5, -big), 2 * big))), int(ry1) - 1), H - 1)
        if u1 < u0 or v1 < v0:
            continue
        box[g, 0], box[g, 1], box[g, 2], box[g, 3] = u0, u1, v0, v1
        n_tiles[g] = (u1 // ts - u0 // ts + 1) * (v1 // ts - v0 // ts + 1)


@njit(cache=True)
def _bin(m2d, cov2d, opac, radii, depth, N, W, H, ts):  # pragma: no cover - compiled
    """Rows sorted by (camera, tile, depth, flat index): (row_gauss [M] flat c*N+n, tile_start [C*TY*TX + 1])."""
    CN = m2d.shape[0]
    C = CN // N if N else 0
    TX = (W + ts - 1) // ts
    TY = (H + ts - 1) // ts
    box = np.empty((CN, 4), np.int64)
    n_touch = np.empty(CN, np.int64)
    _boxes(m2d, cov2d, opac, radii, W, H, ts, box, n_touch)
    live = np.flatnonzero(n_touch)
    total = n_touch.sum()
    # stable: equal depths keep index order, as gsplat's radix sort (live is ascending)
    order = live[np.argsort(depth[live], kind="mergesort")]
    rank = np.empty(CN, np.int64)
    for i in range(len(order)):
        rank[order[i]] = i
    # counting sort by tile, then each tile's short list by depth rank (parallel over tiles)
    n_t = C * TY * TX
    tile_start = np.zeros(n_t + 1, np.int64)
    keys = np.empty(total, np.int64)
    _count_fill(live, box, rank, N, C, TX, TY, ts, tile_start, keys)
    row_gauss = np.empty(total, np.int64)
    _sort_tiles(keys, tile_start, order, row_gauss)
    return row_gauss, tile_start


@njit(parallel=True, cache=True)
def _count_fill(live, box, rank, N, C, TX, TY, ts, tile_start, keys):  # pragma: no cover - compiled
    """Counting sort of the (Gaussian, tile) pairs by tile, parallel over cameras (their tiles are disjoint):
    tile_start [C*TY*TX + 1] becomes the row offsets, keys [M] the depth ranks in tile order (unsorted)."""
    starts = np.searchsorted(live, np.arange(C + 1) * N)  # live is ascending: camera c's are live[starts[c]:...]
    per = TY * TX
    for c in prange(C):
        for i in range(starts[c], starts[c + 1]):
            g = live[i]
            for ty in range(box[g, 2] // ts, box[g, 3] // ts + 1):
                for tx in range(box[g, 0] // ts, box[g, 1] // ts + 1):
                    tile_start[(c * TY + ty) * TX + tx + 1] += 1
    for t in range(C * per):
        tile_start[t + 1] += tile_start[t]
    fill = tile_start[:-1].copy()
    for c in prange(C):
        for i in range(starts[c], starts[c + 1]):
            g = live[i]
            for ty in range(box[g, 2] // ts, box[g, 3] // ts + 1):
                for tx in range(box[g, 0] // ts, box[g, 1] // ts + 1):
                    tile = (c * TY + ty) * TX + tx
                    keys[fill[tile]] = rank[g]
                    fill[tile] += 1


@njit(parallel=True, cache=True)
def _sort_tiles(keys, tile_start, order, row_gauss):  # pragma: no cover - compiled
    """Sort each tile's depth ranks in place and decode them to flat Gaussian indices."""
    for t in prange(len(tile_start) - 1):
        a, b = tile_start[t], tile_start[t + 1]
        if b > a:
            keys[a:b] = np.sort(keys[a:b])
            for i in range(a, b):
                row_gauss[i] = order[keys[i]]


@njit(cache=True)
def _reduce_rows(row_gauss, row_grad, n):  # pragma: no cover - compiled
    """Sum per-(Gaussian, tile) gradient rows per Gaussian: [n, K] float64. Serial over rows (no atomics);
    cheap next to the compositing."""
    out = np.zeros((n, row_grad.shape[1]))
    for r in range(len(row_gauss)):
        g = row_gauss[r]
        for k in range(row_grad.shape[1]):
            out[g, k] += row_grad[r, k]
    return out


@njit(parallel=True, cache=True)
def _forward(tile_start, row_gauss, m2d, con, op, lim, feats, N, C, H, W, ts,
             out_f, out_t, last, tk_i, tk_w):  # pragma: no cover - compiled
    """Rows outer, the tile's pixels inner: each row's Gaussian is read once for the whole tile."""
    TX = (W + ts - 1) // ts
    TY = (H + ts - 1) // ts
    D = feats.shape[1]
    K = tk_i.shape[1]
    P = ts * ts
    n_t = C * TY * TX
    # per-tile scratch allocated once (an allocation per tile inside the parallel loop costs more than the tile)
    pix_a = np.empty((n_t, P), np.int64)
    cxp_a, cyp_a, T_a = np.empty((n_t, P)), np.empty((n_t, P)), np.empty((n_t, P))
    last_a = np.empty((n_t, P), np.int64)
    done_a = np.empty((n_t, P), np.bool_)
    acc_a = np.empty((n_t, P, D))
    fr_a = np.empty((n_t, D))
    for tile in prange(n_t):
        s, e = tile_start[tile], tile_start[tile + 1]
        c = tile // (TX * TY)
        rem = tile - c * TX * TY
        ty = rem // TX
        tx = rem - ty * TX
        pix, cxp, cyp, T = pix_a[tile], cxp_a[tile], cyp_a[tile], T_a[tile]
        lastr, done, acc, fr = last_a[tile], done_a[tile], acc_a[tile], fr_a[tile]
        n_done = 0
        for lane in range(P):
            T[lane] = 1.0
            lastr[lane] = s - 1
            done[lane] = False
            for d in range(D):
                acc[lane, d] = 0.0
            px, py = tx * ts + lane % ts, ty * ts + lane // ts
            pix[lane] = (c * H + py) * W + px
            cxp[lane], cyp[lane] = px + 0.5, py + 0.5
            if px >= W or py >= H:
                done[lane] = True
                n_done += 1
        for r in range(s, e):
            if n_done == P:
                break
            g = row_gauss[r]
            mx, my = m2d[g, 0], m2d[g, 1]
            ca, cb, cc = con[g, 0], con[g, 1], con[g, 2]
            o, lm = op[g], lim[g]
            for d in range(D):
                fr[d] = feats[g, d]
            for lane in range(P):
                if done[lane]:
                    continue
                dx = mx - cxp[lane]
                dy = my - cyp[lane]
                sig = 0.5 * (ca * dx * dx + cc * dy * dy) + cb * dx * dy
                if sig < 0.0 or sig > lm:  # lm: o exp(-sig) < 1/255 for sure, no exp needed
                    continue
                a = o * math.exp(-sig)
                if a > ALPHA_MAX:
                    a = ALPHA_MAX
                if a < ALPHA_MIN:
                    continue
                nT = T[lane] * (1.0 - a)
                if nT <= T_STOP:
                    done[lane] = True
                    n_done += 1
                    continue
                w = a * T[lane]
                for d in range(D):
                    acc[lane, d] += w * fr[d]
                p = pix[lane]
                if K > 0 and w > tk_w[p, K - 1]:  # strict: ties keep the front-most
                    j = K - 1
                    while j > 0 and tk_w[p, j - 1] < w:
                        tk_w[p, j] = tk_w[p, j - 1]
                        tk_i[p, j] = tk_i[p, j - 1]
                        j -= 1
                    tk_w[p, j] = w
                    tk_i[p, j] = g % N
                T[lane] = nT
                lastr[lane] = r
        for lane in range(P):
            if cxp[lane] < W and cyp[lane] < H:
                p = pix[lane]
                for d in range(D):
                    out_f[p, d] = acc[lane, d]
                out_t[p] = T[lane]
                last[p] = lastr[lane]


@njit(parallel=True, cache=True)
def _backward(tile_start, row_gauss, m2d, con, op, lim, feats, C, H, W, ts,
              out_t, last, g_f, g_a, row_grad):  # pragma: no cover - compiled
    """Back to front over the tile's rows, pixels inner; a row's gradient is summed over the tile in registers."""
    TX = (W + ts - 1) // ts
    TY = (H + ts - 1) // ts
    D = feats.shape[1]
    P = ts * ts
    n_t = C * TY * TX
    cxp_a, cyp_a, T_a = np.empty((n_t, P)), np.empty((n_t, P)), np.empty((n_t, P))
    Tf_a, ga_a = np.empty((n_t, P)), np.empty((n_t, P))
    gf_a, buf_a = np.empty((n_t, P, D)), np.empty((n_t, P, D))
    lst_a = np.empty((n_t, P), np.int64)
    loc_a, fr_a = np.empty((n_t, 6 + D)), np.empty((n_t, D))
    for tile in prange(n_t):
        s = tile_start[tile]
        c = tile // (TX * TY)
        rem = tile - c * TX * TY
        ty = rem // TX
        tx = rem - ty * TX
        cxp, cyp, T, Tf, ga = cxp_a[tile], cyp_a[tile], T_a[tile], Tf_a[tile], ga_a[tile]
        gf, buf, lst, loc, fr = gf_a[tile], buf_a[tile], lst_a[tile], loc_a[tile], fr_a[tile]
        r_max = s - 1
        for lane in range(P):
            px, py = tx * ts + lane % ts, ty * ts + lane // ts
            cxp[lane], cyp[lane] = px + 0.5, py + 0.5
            lst[lane] = s - 1
            for d in range(D):
                gf[lane, d] = 0.0
                buf[lane, d] = 0.0
            if px >= W or py >= H:
                continue
            p = (c * H + py) * W + px
            T[lane] = Tf[lane] = out_t[p]
            ga[lane] = g_a[p]
            for d in range(D):
                gf[lane, d] = g_f[p, d]
            lst[lane] = last[p]
            r_max = max(r_max, last[p])
        for r in range(r_max, s - 1, -1):
            g = row_gauss[r]
            mx, my = m2d[g, 0], m2d[g, 1]
            ca, cb, cc = con[g, 0], con[g, 1], con[g, 2]
            o, lm = op[g], lim[g]
            for d in range(D):
                fr[d] = feats[g, d]
            for k in range(6 + D):
                loc[k] = 0.0
            for lane in range(P):
                if r > lst[lane]:
                    continue
                dx = mx - cxp[lane]
                dy = my - cyp[lane]
                sig = 0.5 * (ca * dx * dx + cc * dy * dy) + cb * dx * dy
                if sig < 0.0 or sig > lm:
                    continue
                vis = math.exp(-sig)
                a_raw = o * vis
                a = ALPHA_MAX if a_raw > ALPHA_MAX else a_raw
                if a < ALPHA_MIN:
                    continue
                ra = 1.0 / (1.0 - a)
                T[lane] = T[lane] * ra  # transmittance in front of this Gaussian
                w = a * T[lane]
                v_a = Tf[lane] * ra * ga[lane]
                for d in range(D):
                    gd = gf[lane, d]
                    fd = fr[d]
                    loc[6 + d] += w * gd
                    v_a += (fd * T[lane] - buf[lane, d] * ra) * gd
                    buf[lane, d] += fd * w
                if a_raw < ALPHA_MAX:  # clamped alphas pass no gradient (as the torch backend)
                    v_s = -a_raw * v_a
                    loc[0] += v_s * (ca * dx + cb * dy)
                    loc[1] += v_s * (cb * dx + cc * dy)
                    loc[2] += 0.5 * v_s * dx * dx
                    loc[3] += v_s * dx * dy
                    loc[4] += 0.5 * v_s * dy * dy
                    loc[5] += vis * v_a
            for k in range(6 + D):
                row_grad[r, k] = loc[k]
        for r in range(r_max + 1, tile_start[tile + 1]):  # rows behind every pixel's last: no gradient
            for k in range(6 + D):
                row_grad[r, k] = 0.0

# ====================================================================== fused EWA projection (projection.py's maths)
@njit(cache=True, inline="always")
def _rotmat(qw, qx, qy, qz):  # pragma: no cover - compiled
    return (1 - 2 * (qy * qy + qz * qz), 2 * (qx * qy - qw * qz), 2 * (qx * qz + qw * qy),
            2 * (qx * qy + qw * qz), 1 - 2 * (qx * qx + qz * qz), 2 * (qy * qz - qw * qx),
            2 * (qx * qz - qw * qy), 2 * (qy * qz + qw * qx), 1 - 2 * (qx * qx + qy * qy))


@njit(cache=True)
def _cov3d(quats, scales, n, out):  # pragma: no cover - compiled
    """Sigma = R(q) diag(s)^2 R(q)^T of Gaussian n into out [3, 3]; returns the normalised quaternion and |q|."""
    qn = math.sqrt(quats[n, 0] ** 2 + quats[n, 1] ** 2 + quats[n, 2] ** 2 + quats[n, 3] ** 2)
    nq = max(qn, 1e-12)
    qw, qx, qy, qz = quats[n, 0] / nq, quats[n, 1] / nq, quats[n, 2] / nq, quats[n, 3] / nq
    r = _rotmat(qw, qx, qy, qz)
    for i in range(3):
        for j in range(3):
            acc = 0.0
            for k in range(3):
                acc += r[3 * i + k] * r[3 * j + k] * scales[n, k] * scales[n, k]
            out[i, j] = acc
    return qw, qx, qy, qz, qn


@njit(cache=True, inline="always")
def _ewa(vm, c, Sig, means, n, Ks, W, H, eps2d, near, far, S):  # pragma: no cover - compiled
    """Camera-space centre, the EWA Jacobian at the clamped x/z, y/z, S = R Sigma R^T (into S) and the 2D
    covariance of one (camera, Gaussian) — projection.py's maths, shared by the forward and backward kernels.
    Outside [near, far] the depth used is 1 (the safe value culled Gaussians go through the maths with)."""
    tx = vm[c, 0, 0] * means[n, 0] + vm[c, 0, 1] * means[n, 1] + vm[c, 0, 2] * means[n, 2] + vm[c, 0, 3]
    ty = vm[c, 1, 0] * means[n, 0] + vm[c, 1, 1] * means[n, 1] + vm[c, 1, 2] * means[n, 2] + vm[c, 1, 3]
    tz = vm[c, 2, 0] * means[n, 0] + vm[c, 2, 1] * means[n, 1] + vm[c, 2, 2] * means[n, 2] + vm[c, 2, 3]
    z = tz if near <= tz <= far else 1.0
    fx, fy, cx, cy = Ks[c, 0, 0], Ks[c, 1, 1], Ks[c, 0, 2], Ks[c, 1, 2]
    lxp = (W - cx) / fx + FOV_CLAMP * 0.5 * W / fx
    lxn = cx / fx + FOV_CLAMP * 0.5 * W / fx
    lyp = (H - cy) / fy + FOV_CLAMP * 0.5 * H / fy
    lyn = cy / fy + FOV_CLAMP * 0.5 * H / fy
    xr, yr = tx / z, ty / z
    xz = max(min(xr, lxp), -lxn)
    yz = max(min(yr, lyp), -lyn)
    j00, j02, j11, j12 = fx / z, -fx * xz / z, fy / z, -fy * yz / z
    # S = (R Sigma) R^T: two 3x3 products, 54 multiply-adds where a 4-deep sum per entry took 162
    a00 = vm[c, 0, 0] * Sig[0, 0] + vm[c, 0, 1] * Sig[1, 0] + vm[c, 0, 2] * Sig[2, 0]
    a01 = vm[c, 0, 0] * Sig[0, 1] + vm[c, 0, 1] * Sig[1, 1] + vm[c, 0, 2] * Sig[2, 1]
    a02 = vm[c, 0, 0] * Sig[0, 2] + vm[c, 0, 1] * Sig[1, 2] + vm[c, 0, 2] * Sig[2, 2]
    a10 = vm[c, 1, 0] * Sig[0, 0] + vm[c, 1, 1] * Sig[1, 0] + vm[c, 1, 2] * Sig[2, 0]
    a11 = vm[c, 1, 0] * Sig[0, 1] + vm[c, 1, 1] * Sig[1, 1] + vm[c, 1, 2] * Sig[2, 1]
    a12 = vm[c, 1, 0] * Sig[0, 2] + vm[c, 1, 1] * Sig[1, 2] + vm[c, 1, 2] * Sig[2, 2]
    a20 = vm[c, 2, 0] * Sig[0, 0] + vm[c, 2, 1] * Sig[1, 0] + vm[c, 2, 2] * Sig[2, 0]
    a21 = vm[c, 2, 0] * Sig[0, 1] + vm[c, 2, 1] * Sig[1, 1] + vm[c, 2, 2] * Sig[2, 1]
    a22 = vm[c, 2, 0] * Sig[0, 2] + vm[c, 2, 1] * Sig[1, 2] + vm[c, 2, 2] * Sig[2, 2]
    for j in range(3):
        S[0, j] = a00 * vm[c, j, 0] + a01 * vm[c, j, 1] + a02 * vm[c, j, 2]
        S[1, j] = a10 * vm[c, j, 0] + a11 * vm[c, j, 1] + a12 * vm[c, j, 2]
        S[2, j] = a20 * vm[c, j, 0] + a21 * vm[c, j, 1] + a22 * vm[c, j, 2]
    sxx = j00 * j00 * S[0, 0] + 2 * j00 * j02 * S[0, 2] + j02 * j02 * S[2, 2] + eps2d
    syy = j11 * j11 * S[1, 1] + 2 * j11 * j12 * S[1, 2] + j12 * j12 * S[2, 2] + eps2d
    sxy = j00 * j11 * S[0, 1] + j00 * j12 * S[0, 2] + j02 * j11 * S[1, 2] + j02 * j12 * S[2, 2]
    x_free, y_free = -lxn < xr < lxp, -lyn < yr < lyp
    return tx, ty, tz, z, xz, yz, j00, j02, j11, j12, sxx, sxy, syy, x_free, y_free


@njit(parallel=True, cache=True)
def _project_fwd(means, quats, scales, opac, use_opac, vm, Ks, W, H, eps2d, near, far,
                 m2d, con, cov2d, depth, radii, ok):  # pragma: no cover - compiled
    N = means.shape[0]
    C = vm.shape[0]
    Sig_a, S_a = np.empty((N, 3, 3)), np.empty((N, 3, 3))  # scratch, allocated once
    for n in prange(N):
        Sig, S = Sig_a[n], S_a[n]
        _cov3d(quats, scales, n, Sig)
        for c in range(C):
            tx, ty, tz, z, _, _, _, _, _, _, sxx, sxy, syy, _, _ = _ewa(
                vm, c, Sig, means, n, Ks, W, H, eps2d, near, far, S)
            depth[c, n] = tz
            in_depth = tz >= near and tz <= far
            m2d[c, n, 0] = Ks[c, 0, 0] * tx / z + Ks[c, 0, 2]
            m2d[c, n, 1] = Ks[c, 1, 1] * ty / z + Ks[c, 1, 2]
            cov2d[c, n, 0], cov2d[c, n, 1], cov2d[c, n, 2] = sxx, sxy, syy
            det = sxx * syy - sxy * sxy
            dets = det if det > 0 else 1.0
            con[c, n, 0], con[c, n, 1], con[c, n, 2] = syy / dets, -sxy / dets, sxx / dets
            keep = in_depth and det > 0
            extend = GAUSSIAN_EXTEND
            if use_opac:
                keep = keep and opac[n] >= ALPHA_MIN
                extend = min(math.sqrt(2.0 * math.log(max(opac[n] / ALPHA_MIN, 1.0))), GAUSSIAN_EXTEND)
            rx = math.ceil(extend * math.sqrt(max(sxx, 0.0)))
            ry = math.ceil(extend * math.sqrt(max(syy, 0.0)))
            keep = keep and (rx > RADIUS_CLIP or ry > RADIUS_CLIP)
            mx, my = m2d[c, n, 0], m2d[c, n, 1]
            keep = keep and not (mx + rx <= 0 or mx - rx >= W or my + ry <= 0 or my - ry >= H)
            keep = keep and math.isfinite(rx) and math.isfinite(ry)
            ok[c, n] = in_depth and det > 0
            radii[c, n, 0] = int(rx) if keep else 0
            radii[c, n, 1] = int(ry) if keep else 0


@njit(parallel=True, cache=True)
def _project_bwd(means, quats, scales, vm, Ks, W, H, eps2d, ok, v_m2d, v_con, v_depth,
                 v_means, v_quats, v_scales):  # pragma: no cover - compiled
    N = means.shape[0]
    C = vm.shape[0]
    Sig_a, S_a = np.empty((N, 3, 3)), np.empty((N, 3, 3))  # scratch, allocated once
    vS_a, vSig_a = np.empty((N, 3, 3)), np.empty((N, 3, 3))
    vr_a = np.empty((N, 9))
    for n in prange(N):
        Sig, S, vS, vSig, vr = Sig_a[n], S_a[n], vS_a[n], vSig_a[n], vr_a[n]
        qw, qx, qy, qz, qn = _cov3d(quats, scales, n, Sig)
        for i in range(3):
            for j in range(3):
                vSig[i, j] = 0.0
        for c in range(C):
            if not ok[c, n]:
                continue
            tx, ty, _, z, xz, yz, j00, j02, j11, j12, sxx, sxy, syy, x_free, y_free = _ewa(
                vm, c, Sig, means, n, Ks, W, H, eps2d, -np.inf, np.inf, S)  # ok: in [near, far]
            fx, fy = Ks[c, 0, 0], Ks[c, 1, 1]
            det = sxx * syy - sxy * sxy
            pa, pb, pc = syy / det, -sxy / det, sxx / det  # P = cov2d^-1
            ga, gb, gc = v_con[c, n, 0], 0.5 * v_con[c, n, 1], v_con[c, n, 2]
            # dL/dcov2d = -P G P with G = [[ga, gb], [gb, gc]]
            t00, t01 = pa * ga + pb * gb, pa * gb + pb * gc
            t10, t11 = pb * ga + pc * gb, pb * gb + pc * gc
            g00 = -(t00 * pa + t01 * pb)
            g01 = -(t00 * pb + t01 * pc)
            g11 = -(t10 * pb + t11 * pc)
            # v_S = J^T G2 J and v_J = 2 G2 J S with G2 = [[g00, g01], [g01, g11]] (J = [[j00, 0, j02], [0, j11, j12]])
            J0 = (j00, 0.0, j02)
            J1 = (0.0, j11, j12)
            for k in range(3):
                for m in range(3):
                    vS[k, m] = g00 * J0[k] * J0[m] + g01 * (J0[k] * J1[m] + J1[k] * J0[m]) + g11 * J1[k] * J1[m]
            JS0 = (J0[0] * S[0, 0] + J0[2] * S[2, 0], J0[0] * S[0, 1] + J0[2] * S[2, 1],
                   J0[0] * S[0, 2] + J0[2] * S[2, 2])
            JS1 = (J1[1] * S[1, 0] + J1[2] * S[2, 0], J1[1] * S[1, 1] + J1[2] * S[2, 1],
                   J1[1] * S[1, 2] + J1[2] * S[2, 2])
            v_j00 = 2 * (g00 * JS0[0] + g01 * JS1[0])
            v_j02 = 2 * (g00 * JS0[2] + g01 * JS1[2])
            v_j11 = 2 * (g01 * JS0[1] + g11 * JS1[1])
            v_j12 = 2 * (g01 * JS0[2] + g11 * JS1[2])
            vmx, vmy = v_m2d[c, n, 0], v_m2d[c, n, 1]
            v_tx = vmx * fx / z
            v_ty = vmy * fy / z
            v_z = v_depth[c, n] - vmx * fx * tx / (z * z) - vmy * fy * ty / (z * z)
            v_z += -v_j00 * fx / (z * z) + v_j02 * fx * xz / (z * z) - v_j11 * fy / (z * z) + v_j12 * fy * yz / (z * z)
            v_xz, v_yz = -v_j02 * fx / z, -v_j12 * fy / z
            if x_free:
                v_tx += v_xz / z
                v_z -= v_xz * tx / (z * z)
            if y_free:
                v_ty += v_yz / z
                v_z -= v_yz * ty / (z * z)
            for k in range(3):
                v_means[n, k] += vm[c, 0, k] * v_tx + vm[c, 1, k] * v_ty + vm[c, 2, k] * v_z
            # v_Sigma += (R^T v_S) R, two 27-term products
            for i in range(3):
                b0 = vm[c, 0, i] * vS[0, 0] + vm[c, 1, i] * vS[1, 0] + vm[c, 2, i] * vS[2, 0]
                b1 = vm[c, 0, i] * vS[0, 1] + vm[c, 1, i] * vS[1, 1] + vm[c, 2, i] * vS[2, 1]
                b2 = vm[c, 0, i] * vS[0, 2] + vm[c, 1, i] * vS[1, 2] + vm[c, 2, i] * vS[2, 2]
                for j in range(3):
                    vSig[i, j] += b0 * vm[c, 0, j] + b1 * vm[c, 1, j] + b2 * vm[c, 2, j]
        # Sigma = M M^T, M = Rq diag(s): v_M = 2 v_Sigma M; v_s_j = sum_i v_M_ij Rq_ij; v_Rq_ij = v_M_ij s_j
        r = _rotmat(qw, qx, qy, qz)
        for i in range(3):
            for j in range(3):
                vM = 0.0
                for k in range(3):
                    vM += 2.0 * vSig[i, k] * r[3 * k + j] * scales[n, j]
                v_scales[n, j] += vM * r[3 * i + j]
                vr[3 * i + j] = vM * scales[n, j]
        v00, v01, v02, v10, v11, v12, v20, v21, v22 = vr[0], vr[1], vr[2], vr[3], vr[4], vr[5], vr[6], vr[7], vr[8]
        dw = 2 * (-qz * v01 + qy * v02 + qz * v10 - qx * v12 - qy * v20 + qx * v21)
        dx = 2 * (qy * v01 + qz * v02 + qy * v10 - 2 * qx * v11 - qw * v12 + qz * v20 + qw * v21 - 2 * qx * v22)
        dy = 2 * (-2 * qy * v00 + qx * v01 + qw * v02 + qx * v10 + qz * v12 - qw * v20 + qz * v21 - 2 * qy * v22)
        dz = 2 * (-2 * qz * v00 - qw * v01 + qx * v02 + qw * v10 - 2 * qz * v11 + qy * v12 + qx * v20 + qy * v21)
        dot = qw * dw + qx * dx + qy * dy + qz * dz
        inv = 1.0 / qn if qn > 1e-12 else 1e12
        v_quats[n, 0] = (dw - qw * dot) * inv if qn > 1e-12 else dw * inv
        v_quats[n, 1] = (dx - qx * dot) * inv if qn > 1e-12 else dx * inv
        v_quats[n, 2] = (dy - qy * dot) * inv if qn > 1e-12 else dy * inv
        v_quats[n, 3] = (dz - qz * dot) * inv if qn > 1e-12 else dz * inv


class _Project(torch.autograd.Function):
    """(means [N, 3], quats [N, 4], scales [N, 3]) -> (means2d [C, N, 2], conics [C, N, 3], depths [C, N]);
    covars2d [C, N, 3] and radii [C, N, 2] int32 ride along without gradient (viewmats / Ks get none)."""

    @staticmethod
    def forward(ctx, means, quats, scales, opac, vm, Ks, dims):  # type: ignore[override]
        W, H, eps2d, near, far = dims
        C, N = vm.shape[0], means.shape[0]
        dt = means.detach().numpy().dtype
        m2d, con, cov2d = (np.empty((C, N, k), dt) for k in (2, 3, 3))
        depth = np.empty((C, N), dt)
        radii = np.zeros((C, N, 2), np.int32)
        ok = np.zeros((C, N), np.bool_)
        arrs = (_np(means), _np(quats), _np(scales))
        vm_np, k_np = _np(vm).astype(np.float64), _np(Ks).astype(np.float64)
        o = _np(opac) if opac is not None else np.zeros(N, dt)
        if N and C:
            _project_fwd(*arrs, o, opac is not None, vm_np, k_np, W, H, eps2d, near, far, m2d, con, cov2d, depth,
                         radii, ok)
        ctx.saved = (arrs, vm_np, k_np, ok, dims)
        cov_t, radii_t = torch.from_numpy(cov2d), torch.from_numpy(radii)
        ctx.mark_non_differentiable(cov_t, radii_t)
        return torch.from_numpy(m2d), torch.from_numpy(con), torch.from_numpy(depth), cov_t, radii_t

    @staticmethod
    def backward(ctx, v_m2d, v_con, v_depth, _vc, _vr):  # type: ignore[override]
        (means, quats, scales), vm_np, k_np, ok, (W, H, eps2d, _, _) = ctx.saved
        C, N = vm_np.shape[0], means.shape[0]
        z = lambda shape: np.zeros(shape, np.float64)  # noqa: E731
        vm2 = z((C, N, 2)) if v_m2d is None else _np(v_m2d).astype(np.float64)
        vco = z((C, N, 3)) if v_con is None else _np(v_con).astype(np.float64)
        vde = z((C, N)) if v_depth is None else _np(v_depth).astype(np.float64)
        gm, gq, gs = z((N, 3)), z((N, 4)), z((N, 3))
        if N and C:
            _project_bwd(means, quats, scales, vm_np, k_np, W, H, eps2d, ok, vm2, vco, vde, gm, gq, gs)
        dt = torch.from_numpy(means[:0]).dtype
        return (torch.from_numpy(gm).to(dt), torch.from_numpy(gq).to(dt), torch.from_numpy(gs).to(dt),
                None, None, None, None)


def _np(x: Tensor) -> np.ndarray:
    return x.detach().contiguous().numpy()


class _Raster(torch.autograd.Function):
    """(means2d [CN, 2], conics [CN, 3], opacities [CN], feats [CN, D]) -> (feats [CHW, D], alpha [CHW], topk)."""

    @staticmethod
    def forward(ctx, m2d: Tensor, con: Tensor, op: Tensor, feats: Tensor, row_gauss: np.ndarray,  # type: ignore[override]
                tile_start: np.ndarray, dims: tuple[int, int, int, int, int], top_k: int):
        N, C, H, W, ts = dims
        dt_np = feats.detach().numpy().dtype
        D = feats.shape[1]
        n_pix = C * H * W
        out_f = np.zeros((n_pix, D), dt_np)
        out_t = np.ones(n_pix, dt_np)
        last = np.full(n_pix, -1, np.int64)
        tk_i = np.full((n_pix, top_k), -1, np.int64)
        tk_w = np.zeros((n_pix, top_k), dt_np)
        o = _np(op)
        # sigma beyond ln(255 o) (plus a margin for rounding) cannot reach alpha 1/255; the exact test decides the rest
        lim = (np.log(np.maximum(o.astype(np.float64), 1e-30) / ALPHA_MIN) * (1 + 1e-6) + 1e-6).astype(o.dtype)
        arrs = (_np(m2d), _np(con), o, lim, _np(feats))
        if len(row_gauss):
            with numba.parallel_chunksize(CHUNK):  # tiles differ 100x in cost: small chunks balance the threads
                _forward(tile_start, row_gauss, *arrs, N, C, H, W, ts, out_f, out_t, last, tk_i, tk_w)
        ctx.arrs, ctx.plan, ctx.dims, ctx.dtype = arrs, (row_gauss, tile_start), dims, feats.dtype
        ctx.out_t, ctx.last = out_t, last
        tk_i_t, tk_w_t = torch.from_numpy(tk_i), torch.from_numpy(tk_w)
        ctx.mark_non_differentiable(tk_i_t, tk_w_t)
        return torch.from_numpy(out_f), torch.from_numpy(1.0 - out_t), tk_i_t, tk_w_t

    @staticmethod
    def backward(ctx, g_f: Tensor, g_a: Tensor, _gi, _gw):  # type: ignore[override]
        m2d, con, op, lim, feats = ctx.arrs
        row_gauss, tile_start = ctx.plan
        N, C, H, W, ts = ctx.dims
        D = feats.shape[1]
        n_pix = C * H * W
        g_f = np.zeros((n_pix, D), feats.dtype) if g_f is None else _np(g_f).astype(feats.dtype, copy=False)
        g_a = np.zeros(n_pix, feats.dtype) if g_a is None else _np(g_a).astype(feats.dtype, copy=False)
        row_grad = np.empty((len(row_gauss), 6 + D), feats.dtype)  # every row is written; float32 suffices
        if len(row_gauss):
            with numba.parallel_chunksize(CHUNK):
                _backward(tile_start, row_gauss, m2d, con, op, lim, feats, C, H, W, ts, ctx.out_t, ctx.last, g_f, g_a,
                          row_grad)
        acc = torch.from_numpy(_reduce_rows(row_gauss, row_grad, C * N)).to(ctx.dtype)
        return acc[:, 0:2], acc[:, 2:5], acc[:, 5], acc[:, 6:], None, None, None, None


def rasterize_numba(
    means: Tensor, quats: Tensor, scales: Tensor, opacities: Tensor, colors: Tensor,
    viewmats: Tensor, Ks: Tensor, width: int, height: int, sh_degree: int | None,
    backgrounds: Tensor | None, top_k: int, render_depth: bool, near_plane: float, far_plane: float,
    eps2d: float, tile_size: int = DEFAULT_TILE, threads: int | None = None,
) -> RenderOutput:  # fmt: skip
    """See `fastflowgs.render.rasterize` (backend "numba", CPU tensors only). `tile_size` divides 16 and tunes
    speed only; `threads` (default torch's intra-op count) sets numba's worker threads."""
    if means.device.type != "cpu":
        raise ValueError("backend='numba' needs CPU tensors; use backend='gsplat' or 'torch' on CUDA")
    if viewmats.requires_grad or Ks.requires_grad:
        raise ValueError("backend='numba' gives no gradient to viewmats / Ks; use backend='torch' for camera gradients")
    if 16 % tile_size:
        raise ValueError(f"tile_size must divide 16, got {tile_size}")
    match_torch_threads(threads)
    C, N = viewmats.shape[0], means.shape[0]
    H, W = height, width
    means2d, conics, depths_cn, covars2d, radii_xy = _Project.apply(
        means, quats, scales, opacities, viewmats, Ks, (W, H, float(eps2d), float(near_plane), float(far_plane)))
    if colors.ndim == 3:  # SH toward each camera, compiled (render/sh_numba.py)
        from .sh_numba import sh_colors_cpu

        col = sh_colors_cpu(sh_degree, means, colors, camera_centers(viewmats))  # [C, N, 3]
    else:
        col = gaussian_colors(means, colors, viewmats, sh_degree)  # [C, N, Dc]
    Dc = col.shape[-1]
    feats = torch.cat([col, depths_cn[..., None]], dim=-1) if render_depth else col
    opac_cn = opacities[None].expand(C, N).reshape(C * N)
    opac_np = np.broadcast_to(_np(opacities), (C, N)).reshape(C * N)
    row_gauss, tile_start = _bin(_np(means2d).reshape(C * N, 2), _np(covars2d).reshape(C * N, 3), opac_np,
                                 _np(radii_xy).reshape(C * N, 2), _np(depths_cn).reshape(C * N), N, W, H, tile_size)
    feat, alpha, tk_i, tk_w = _Raster.apply(
        means2d.reshape(C * N, 2), conics.reshape(C * N, 3), opac_cn, feats.reshape(C * N, feats.shape[-1]),
        row_gauss, tile_start, (N, C, H, W, tile_size), int(top_k),
    )  # fmt: skip
    return assemble_output(feat, alpha, C, H, W, Dc, backgrounds, render_depth, means2d, radii_xy.amax(-1), tk_i,
                           tk_w, top_k, "numba")
