"""Layer rendering and compositing: camera tensors, crop windows, the depth-tested three-layer composite.

The scene is three layers (paper Sec. 4.1): static Gaussians, dynamic Gaussians (all instances in one
set with an ``instance`` column), and the skybox. Each Gaussian layer is rendered on its own by
``fastflowgs.render.rasterize`` (colour without background, alpha, expected depth) and the layers are
merged per pixel by :func:`composite_layers`: the nearer of the two Gaussian layers (by expected depth)
is blended over the farther one, the sky behind both. This is what lets the static layer's renders be
cached between its SH updates, so per-frame cost follows the dynamic layer only.

A crop window ``(x0, y0, w, h)`` renders a sub-rectangle of a view: the principal point shifts by
``(x0, y0)``; the Gaussian renderer's tile rule is relative to the window, which moves tile borders only.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np
import torch
from torch import Tensor

from fastflowgs.gaussians.model import GaussianSet
from fastflowgs.render import RenderOutput, rasterize


@dataclass(frozen=True)
class Window:
    """A pixel rectangle ``[x0, x0 + w) x [y0, y0 + h)`` of a view."""

    x0: int
    y0: int
    w: int
    h: int

    def slice(self, img):
        """Crop ``[..., H, W, D]`` (the last three axes are rows, columns, channels)."""
        return img[..., self.y0:self.y0 + self.h, self.x0:self.x0 + self.w, :]


def full_window(width: int, height: int) -> Window:
    return Window(0, 0, int(width), int(height))


def camera_tensors(cams: Sequence, ts: Sequence[int], windows: Sequence[Window] | None, device,
                   dtype: torch.dtype = torch.float32) -> tuple[Tensor, Tensor]:
    """``(viewmats [C, 4, 4], Ks [C, 3, 3])`` for cameras at frames ``ts``, principal points shifted to the windows."""
    assert len(cams) == len(ts), (len(cams), len(ts))
    vm = np.stack([c.w2c(t) for c, t in zip(cams, ts, strict=True)]).astype(np.float64)
    ks = np.stack([c.K(t) for c, t in zip(cams, ts, strict=True)]).astype(np.float64).copy()
    if windows is not None:
        for i, w in enumerate(windows):
            ks[i, 0, 2] -= w.x0
            ks[i, 1, 2] -= w.y0
    return (torch.as_tensor(vm, dtype=dtype, device=device), torch.as_tensor(ks, dtype=dtype, device=device))


def ray_directions(cam, t: int, window: Window | None, device, dtype: torch.dtype = torch.float32) -> Tensor:
    """Unit world ray directions ``[h, w, 3]`` through the pixel centres of the window."""
    _, d = cam.rays(t)
    if window is not None:
        d = window.slice(d)
    return torch.as_tensor(np.ascontiguousarray(d), dtype=dtype, device=device)


def render_layer(gs: GaussianSet, viewmats: Tensor, Ks: Tensor, width: int, height: int, top_k: int = 0,
                 **options) -> RenderOutput:
    """Render one Gaussian layer (colour without background, alpha, depth) into ``C`` views of ``width x height``.

    An empty set gives zero colour/alpha and infinite depth without calling the renderer."""
    c = viewmats.shape[0]
    if len(gs) == 0:
        z = torch.zeros(c, height, width, 1, dtype=viewmats.dtype, device=viewmats.device)
        return RenderOutput(colors=z.expand(-1, -1, -1, 3).clone(), alphas=z, depths=torch.full_like(z, float("inf")),
                            means2d=torch.zeros(c, 0, 2, dtype=z.dtype, device=z.device),
                            radii=torch.zeros(c, 0, dtype=torch.int32, device=z.device),
                            topk_ids=torch.full((c, height, width, top_k), -1, dtype=torch.int64, device=z.device),
                            topk_weights=torch.zeros(c, height, width, top_k, dtype=z.dtype, device=z.device))
    return rasterize(**gs.render_args(), viewmats=viewmats, Ks=Ks, width=width, height=height, top_k=top_k,
                     **options)


def layer_depth(out: RenderOutput, min_alpha: float = 1e-3) -> Tensor:
    """Expected depth ``[C, H, W, 1]`` with +inf where the layer is (almost) transparent."""
    assert out.depths is not None
    return torch.where(out.alphas > min_alpha, out.depths, torch.full_like(out.depths, float("inf")))


def composite_layers(dyn_color: Tensor, dyn_alpha: Tensor, dyn_depth: Tensor, st_color: Tensor, st_alpha: Tensor,
                     st_depth: Tensor, sky: Tensor, fused: bool | None = None) -> Tensor:
    """Merge two Gaussian layers and the sky per pixel, nearer Gaussian layer in front.

    colours [C, H, W, 3] (premultiplied, no background), alphas and depths [C, H, W, 1] (+inf where empty),
    sky [C, H, W, 3] -> [C, H, W, 3]. ``fused`` (default: on CPU) runs the same formula compiled
    (:mod:`fastflowgs.scene.composite_numba`)."""
    assert dyn_color.shape == st_color.shape == sky.shape, (dyn_color.shape, st_color.shape, sky.shape)
    front = dyn_depth.detach() <= st_depth.detach()  # [C, H, W, 1]
    if fused is None:
        fused = dyn_color.device.type == "cpu"
    if fused:
        from .composite_numba import CompositeCPU

        shape1 = dyn_color.shape[:-1] + (1,)
        assert dyn_alpha.shape == st_alpha.shape == front.shape == shape1, (dyn_alpha.shape, st_alpha.shape, shape1)
        return CompositeCPU.apply(dyn_color, dyn_alpha, front, st_color, st_alpha, sky)
    behind_static = st_color + (1 - st_alpha) * sky
    behind_dyn = dyn_color + (1 - dyn_alpha) * sky
    dyn_first = dyn_color + (1 - dyn_alpha) * behind_static
    st_first = st_color + (1 - st_alpha) * behind_dyn
    return torch.where(front, dyn_first, st_first)


def bbox_of_mask(mask: np.ndarray) -> tuple[int, int, int, int] | None:
    """(x0, y0, x1, y1) exclusive bounds of the True pixels of ``mask [H, W]``; None when empty."""
    ys, xs = np.nonzero(mask)
    if len(xs) == 0:
        return None
    return int(xs.min()), int(ys.min()), int(xs.max()) + 1, int(ys.max()) + 1


def union_bbox(a, b):
    if a is None:
        return b
    if b is None:
        return a
    return min(a[0], b[0]), min(a[1], b[1]), max(a[2], b[2]), max(a[3], b[3])


def common_windows(boxes: Sequence[tuple[int, int, int, int]], widths: Sequence[int], heights: Sequence[int],
                   margin: int = 4, multiple: int = 4) -> list[Window]:
    """Windows of one common size (the largest box plus ``margin``, rounded up to ``multiple``, at most the smallest
    image) each placed to contain its box (centred on it, shifted back inside its image of widths[i] x heights[i])."""
    assert boxes and len(boxes) == len(widths) == len(heights), (len(boxes), len(widths), len(heights))
    bw = max(b[2] - b[0] for b in boxes) + 2 * margin
    bh = max(b[3] - b[1] for b in boxes) + 2 * margin
    w = min(min(widths), -(-bw // multiple) * multiple)
    h = min(min(heights), -(-bh // multiple) * multiple)
    wins = []
    for (x0, y0, x1, y1), width, height in zip(boxes, widths, heights, strict=True):
        cx, cy = (x0 + x1) // 2, (y0 + y1) // 2
        wx = int(np.clip(cx - w // 2, 0, width - w))
        wy = int(np.clip(cy - h // 2, 0, height - h))
        wins.append(Window(wx, wy, w, h))
    return wins
