"""Tile binning and depth sorting for the CPU backend.

A (Gaussian, pixel) pair can contribute only if
  (1) the pixel's 16x16 gsplat tile lies in the Gaussian's gsplat tile rectangle
      [floor((m_x - r_x)/16), ceil((m_x + r_x)/16)) x [floor((m_y - r_y)/16), ceil((m_y + r_y)/16))
      with gsplat 1.5's per-axis radii -- gsplat evaluates every Gaussian binned to a tile at every
      pixel of that tile, even outside its radius box, so this rule is part of its output;
  (2) o * exp(-sigma) >= 1/255, i.e. the pixel centre lies inside the ellipse
      d^T Sigma2d^-1 d <= 2 ln(255 o) -- pairs outside it are skipped by the compositor anyway.
The CPU backend uses small tiles (`tile_size` dividing 16) and bins each Gaussian to the small
tiles that overlap the intersection of both regions. That is exact: it only drops pairs that
cannot contribute, and any small tile lies inside exactly one gsplat tile.

Rows ("intersections") are sorted by (camera, tile, depth, Gaussian index): ties at equal depth
are broken by the Gaussian index, as gsplat's stable radix sort does.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import torch
from torch import Tensor

from .constants import ALPHA_MIN, GSPLAT_TILE


@dataclass
class Chunk:
    """A bucket of whole tiles with similar list lengths, processed as one dense block.

    Row lists are padded to the bucket's longest; padding points at the dummy row M.
    """

    rows: Tensor  # [T_c, L_c] int64 row index into [0, M]; M = padding
    pix: Tensor  # [T_c, P] int64 flat pixel index into C*H*W, or C*H*W (dummy) outside the image
    n_real: int  # number of real (non-padding) rows


@dataclass
class TilePlan:
    """Everything the compositor needs about which Gaussian meets which tile, in which order."""

    C: int
    H: int
    W: int
    tile_size: int
    tiles_x: int
    tiles_y: int
    row_gauss: Tensor  # [M] int64 flat index c*N + n into the per-camera arrays
    row_tile: Tensor  # [M] int64 global tile id c*TY*TX + ty*TX + tx
    tile_center: Tensor  # [M, 2] float pixel coordinates of the row's tile centre
    lanes: Tensor  # [6, P] float rows (1, lx, ly, lx^2, lx*ly, ly^2) of lane offsets from the tile centre
    save_budget: int = 1 << 24  # (row x pixel) pairs whose intermediates the backward may keep
    chunks: list[Chunk] = field(default_factory=list)

    @property
    def n_rows(self) -> int:
        return int(self.row_gauss.numel())


def lane_basis(tile_size: int, dtype: torch.dtype, device: torch.device) -> Tensor:
    """[6, P] quadratic monomials of the pixel-centre offsets from the tile centre, lane p = ly*ts + lx."""
    off = torch.arange(tile_size, dtype=dtype, device=device) + 0.5 - 0.5 * tile_size
    ly, lx = torch.meshgrid(off, off, indexing="ij")
    lx, ly = lx.reshape(-1), ly.reshape(-1)
    return torch.stack([torch.ones_like(lx), lx, ly, lx * lx, lx * ly, ly * ly], dim=0)


def gsplat_tile_rect(means2d: Tensor, radii: Tensor, width: int, height: int) -> Tensor:
    """gsplat's tile rectangle per Gaussian (`intersect_tile_kernel`), in pixels: [..., 4] = (u0, u1, v0, v1),
    half-open; empty where either radius is <= 0 (gsplat bins nothing then).

    means2d [..., 2], radii [..., 2] per-axis (x, y) or [...] one radius for both axes -> [..., 4] int64.
    """
    tw, th = math.ceil(width / GSPLAT_TILE), math.ceil(height / GSPLAT_TILE)
    r = radii.to(means2d.dtype)
    if r.shape != means2d.shape:
        r = r[..., None].expand(means2d.shape)
    tm = means2d / GSPLAT_TILE
    tr = r / GSPLAT_TILE
    x0 = torch.floor(tm[..., 0] - tr[..., 0]).clamp(0, tw)
    x1 = torch.ceil(tm[..., 0] + tr[..., 0]).clamp(0, tw)
    y0 = torch.floor(tm[..., 1] - tr[..., 1]).clamp(0, th)
    y1 = torch.ceil(tm[..., 1] + tr[..., 1]).clamp(0, th)
    live = (r > 0).all(-1)
    x1, y1 = torch.where(live, x1, x0), torch.where(live, y1, y0)
    return (torch.stack([x0, x1, y0, y1], dim=-1) * GSPLAT_TILE).to(torch.int64)


def candidate_boxes(
    means2d: Tensor, covars2d: Tensor, opacities: Tensor, radii: Tensor, width: int, height: int
) -> tuple[Tensor, Tensor, Tensor, Tensor, Tensor, Tensor]:
    """Per Gaussian, the inclusive pixel box that can hold its contributing pixels: gsplat's tile rectangle
    (rule 1) intersected with the bounding box of its opacity-aware ellipse (rule 2).

    means2d [M, 2], covars2d [M, 3] (xx, xy, yy), opacities [M], radii [M, 2] per-axis or [M, 1] ->
    (u0, u1, v0, v1 [M] int64, live [M] bool, q [M] = max(2 ln(255 o), 0)). No gradient."""
    with torch.no_grad():
        m, cov = means2d.detach(), covars2d.detach()
        o = opacities.detach().to(m.dtype)
        rad = radii if radii.dim() == 2 else radii[:, None]
        # Opacity-aware ellipse extent: o*exp(-sigma) >= 1/255  <=>  d^T S^-1 d <= 2 ln(255 o).
        q = 2.0 * torch.log((o / ALPHA_MIN).clamp_min(1e-30))
        live = (rad > 0).all(-1) & (q >= 0) & torch.isfinite(m).all(-1)
        qs = q.clamp_min(0)
        # A small margin only costs a few extra (exactly evaluated) pairs; it never loses one.
        ex = torch.sqrt(qs * cov[:, 0].clamp_min(0)) * (1 + 1e-6) + 1e-3
        ey = torch.sqrt(qs * cov[:, 2].clamp_min(0)) * (1 + 1e-6) + 1e-3
        rect = gsplat_tile_rect(m, rad if rad.shape[-1] == 2 else rad[:, 0], width, height)  # [M, 4]
        big = float(max(width, height) + 2 * GSPLAT_TILE)
        mxc = m[:, 0].clamp(-big, 2 * big)
        myc = m[:, 1].clamp(-big, 2 * big)
        # pixel u is a candidate iff |u + 0.5 - mx| <= ex
        u0 = torch.ceil((mxc - ex - 0.5).clamp(-big, 2 * big)).to(torch.int64)
        u1 = torch.floor((mxc + ex - 0.5).clamp(-big, 2 * big)).to(torch.int64)
        v0 = torch.ceil((myc - ey - 0.5).clamp(-big, 2 * big)).to(torch.int64)
        v1 = torch.floor((myc + ey - 0.5).clamp(-big, 2 * big)).to(torch.int64)
        u0 = torch.maximum(u0, rect[:, 0]).clamp_min(0)
        u1 = torch.minimum(u1, rect[:, 1] - 1).clamp_max(width - 1)
        v0 = torch.maximum(v0, rect[:, 2]).clamp_min(0)
        v1 = torch.minimum(v1, rect[:, 3] - 1).clamp_max(height - 1)
        live &= (u1 >= u0) & (v1 >= v0)
    return u0, u1, v0, v1, live, qs


def build_plan(
    means2d: Tensor,  # [C, N, 2]
    covars2d: Tensor,  # [C, N, 3] (xx, xy, yy) with eps2d
    opacities: Tensor,  # [C, N]
    depths: Tensor,  # [C, N]
    radii: Tensor,  # [C, N, 2] per-axis (x, y), or [C, N] one radius for both axes
    width: int,
    height: int,
    tile_size: int = 8,
    max_pairs: int = 1 << 20,
    save_budget: int = 1 << 24,
) -> TilePlan:
    """Bin visible Gaussians to small tiles, sort rows by (tile, depth, index) and cut chunks.

    Chunks hold whole tiles and at most `max_pairs` padded (row x pixel) pairs unless a single tile is
    larger; the backward keeps at most `save_budget` pairs of forward intermediates and recomputes
    the rest, so memory stays bounded for any frame.
    """
    if GSPLAT_TILE % tile_size:
        raise ValueError(f"tile_size must divide {GSPLAT_TILE}, got {tile_size}")
    C, N = radii.shape[:2]
    dev = means2d.device
    fdt = means2d.dtype
    ts = tile_size
    TX, TY = math.ceil(width / ts), math.ceil(height / ts)
    with torch.no_grad():
        m = means2d.detach().reshape(-1, 2)
        cov = covars2d.detach().reshape(-1, 3)
        o = opacities.detach().reshape(-1).to(fdt)
        rad = radii.reshape(C * N, 2 if radii.dim() == 3 else 1)
        u0, u1, v0, v1, live, qs = candidate_boxes(m, cov, o, rad, width, height)
        tx0, tx1 = torch.div(u0, ts, rounding_mode="floor"), torch.div(u1, ts, rounding_mode="floor")
        ty0, ty1 = torch.div(v0, ts, rounding_mode="floor"), torch.div(v1, ts, rounding_mode="floor")
        nx = torch.where(live, tx1 - tx0 + 1, torch.zeros_like(tx0))
        ny = torch.where(live, ty1 - ty0 + 1, torch.zeros_like(ty0))
        cnt = nx * ny  # [CN]

        # Depth rank with ties broken by flat index (stable sort keeps index order).
        order = torch.sort(depths.detach().reshape(-1), stable=True).indices
        rank = torch.empty_like(order)
        rank[order] = torch.arange(order.numel(), device=dev)

        # Per-Gaussian values the candidate rows need, gathered with one index_select per dtype.
        det = (cov[:, 0] * cov[:, 2] - cov[:, 1] * cov[:, 1]).clamp_min(1e-30)
        ia, ib, ic = cov[:, 2] / det, -cov[:, 1] / det, cov[:, 0] / det  # conic
        hb = 0.5 * (ia + ic)
        lmax = hb + torch.sqrt((hb * hb - (ia * ic - ib * ib)).clamp_min(0))
        h = 0.5 * ts
        reach = (torch.sqrt(qs) + h * math.sqrt(2.0) * torch.sqrt(lmax)) * (1 + 1e-6) + 1e-3
        fvals = torch.stack([m[:, 0] - h, m[:, 1] - h, ia, 2 * ib, ic, reach * reach], -1)  # [CN, 6]
        ivals = torch.stack([tx0, ty0, nx.clamp_min(1), rank], -1)  # [CN, 4]

        gid = torch.repeat_interleave(torch.arange(C * N, device=dev), cnt)
        starts = torch.cumsum(cnt, 0) - cnt
        gi = ivals.index_select(0, gid)
        gf = fvals.index_select(0, gid)
        k = torch.arange(gid.numel(), device=dev) - starts.index_select(0, gid)
        kx = torch.div(k, gi[:, 2], rounding_mode="floor")
        tx = gi[:, 0] + (k - kx * gi[:, 2])
        ty = gi[:, 1] + kx
        # Drop bbox tiles that miss the ellipse: a tile of half-size h can only meet
        # {d: d^T S^-1 d <= q} if its centre offset c has c^T S^-1 c <= (sqrt(q) + h sqrt(2 lmax(S^-1)))^2
        # (the tile lies in a disc of radius h sqrt(2), which S^-1/2 shrinks by at most sqrt(lmax)).
        cxo = tx.to(fdt) * ts - gf[:, 0]
        cyo = ty.to(fdt) * ts - gf[:, 1]
        hit = (gf[:, 2] * cxo + gf[:, 3] * cyo) * cxo + gf[:, 4] * cyo * cyo <= gf[:, 5]
        cam = torch.div(gid, N, rounding_mode="floor")
        # one sort of the packed key (tile, depth rank) by value; everything else is decoded from it
        key = (((cam * TY + ty) * TX + tx) * (C * N) + gi[:, 3])[hit]
        key = torch.sort(key).values
        row_tile = torch.div(key, C * N, rounding_mode="floor")
        row_gauss = order[key - row_tile * (C * N)]
        txs = row_tile % TX
        tys = torch.div(row_tile, TX, rounding_mode="floor") % TY
        center = torch.stack([txs.to(fdt) * ts + 0.5 * ts, tys.to(fdt) * ts + 0.5 * ts], dim=-1)

    plan = TilePlan(
        C=C, H=height, W=width, tile_size=ts, tiles_x=TX, tiles_y=TY,
        row_gauss=row_gauss, row_tile=row_tile, tile_center=center,
        lanes=lane_basis(ts, fdt, dev), save_budget=save_budget,
    )  # fmt: skip
    plan.chunks = _make_chunks(plan, max_pairs)
    return plan


def _make_chunks(plan: TilePlan, max_pairs: int, fill: float = 0.7) -> list[Chunk]:
    """Group tiles (sorted by list length, longest first) into buckets whose lists are padded to
    the longest; a bucket stops when a list is shorter than `fill` x the longest (bounded padding
    waste) or when it would exceed `max_pairs` padded row x pixel pairs (bounded memory)."""
    M = plan.n_rows
    if M == 0:
        return []
    ts, P = plan.tile_size, plan.tile_size * plan.tile_size
    dev = plan.row_tile.device
    tiles, counts = torch.unique_consecutive(plan.row_tile, return_counts=True)
    starts = torch.cumsum(counts, 0) - counts
    order = torch.sort(counts, descending=True, stable=True).indices
    cnt_sorted = counts[order].tolist()
    groups: list[tuple[int, int]] = []
    j, n = 0, len(cnt_sorted)
    while j < n:
        L0 = cnt_sorted[j]
        k = j + 1
        while k < n and cnt_sorted[k] >= fill * L0 and (k - j + 1) * L0 * P <= max_pairs:
            k += 1
        groups.append((j, k))
        j = k
    lane = torch.arange(P, device=dev)
    lx, ly = lane % ts, lane // ts
    TX, TY, H, W = plan.tiles_x, plan.tiles_y, plan.H, plan.W
    dummy = plan.C * H * W
    chunks = []
    for j, k in groups:
        sel = order[j:k]
        L0 = cnt_sorted[j]
        t_ids, st, cn = tiles[sel], starts[sel], counts[sel]
        ar = torch.arange(L0, device=dev)
        rows = torch.where(ar[None, :] < cn[:, None], st[:, None] + ar[None, :], torch.full_like(st[:, None], M))
        cam = torch.div(t_ids, TX * TY, rounding_mode="floor")
        rem = t_ids - cam * TX * TY
        ty = torch.div(rem, TX, rounding_mode="floor")
        tx = rem - ty * TX
        u = tx[:, None] * ts + lx[None, :]
        v = ty[:, None] * ts + ly[None, :]
        inside = (u < W) & (v < H)
        pix = torch.where(inside, (cam[:, None] * H + v) * W + u, torch.full_like(u, dummy))
        chunks.append(Chunk(rows=rows, pix=pix, n_real=int(cn.sum())))
    return chunks
