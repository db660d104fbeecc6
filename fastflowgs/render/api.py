"""Public entry point: `rasterize(...)` and its `RenderOutput`; picks a backend by device or by name."""

from __future__ import annotations

from dataclasses import dataclass

import torch
from torch import Tensor

from .constants import EPS2D, FAR_PLANE, NEAR_PLANE

BACKENDS = ("auto", "torch", "numba", "gsplat")


@dataclass
class RenderOutput:
    """Rendered images and per-Gaussian screen-space data. C cameras, N Gaussians, K = top_k."""

    colors: Tensor  # [C, H, W, D] (D = 3 for RGB / SH), background composited behind
    alphas: Tensor  # [C, H, W, 1] accumulated opacity 1 - prod(1 - alpha_i)
    depths: Tensor | None  # [C, H, W, 1] expected depth sum(w z) / max(alpha, 1e-10); None if not rendered
    means2d: Tensor  # [C, N, 2] projected centres; call .retain_grad() before backward for densification
    radii: Tensor  # [C, N] int32 screen radius in pixels, 0 = culled
    topk_ids: Tensor  # [C, H, W, K] int64 Gaussian index in [0, N), -1 where fewer than K contribute
    topk_weights: Tensor  # [C, H, W, K] blending weights alpha_i T_i, descending (no gradient)
    backend: str = "torch"


def _check_inputs(
    means: Tensor, quats: Tensor, scales: Tensor, opacities: Tensor, colors: Tensor,
    viewmats: Tensor, Ks: Tensor, width: int, height: int, sh_degree: int | None,
    backgrounds: Tensor | None, top_k: int,
) -> None:  # fmt: skip
    N = means.shape[0]
    if means.ndim != 2 or means.shape[1] != 3:
        raise ValueError(f"means must be [N, 3], got {tuple(means.shape)}")
    if quats.shape != (N, 4):
        raise ValueError(f"quats must be [N, 4] (wxyz), got {tuple(quats.shape)}")
    if scales.shape != (N, 3):
        raise ValueError(f"scales must be [N, 3], got {tuple(scales.shape)}")
    if opacities.shape != (N,):
        raise ValueError(f"opacities must be [N], got {tuple(opacities.shape)}")
    if colors.ndim == 2:
        if colors.shape[0] != N:
            raise ValueError(f"colors must be [N, D], got {tuple(colors.shape)}")
        if sh_degree is not None:
            raise ValueError("sh_degree given but colors are [N, D]; SH coefficients must be [N, K, 3]")
    elif colors.ndim == 3:
        if colors.shape[0] != N or colors.shape[2] != 3:
            raise ValueError(f"SH coefficients must be [N, K, 3], got {tuple(colors.shape)}")
    else:
        raise ValueError(f"colors must be [N, D] or [N, K, 3], got {tuple(colors.shape)}")
    if viewmats.ndim != 3 or viewmats.shape[1:] != (4, 4):
        raise ValueError(f"viewmats must be [C, 4, 4], got {tuple(viewmats.shape)}")
    C = viewmats.shape[0]
    if Ks.shape != (C, 3, 3):
        raise ValueError(f"Ks must be [C, 3, 3] with C={C}, got {tuple(Ks.shape)}")
    if int(width) <= 0 or int(height) <= 0:
        raise ValueError(f"width and height must be positive, got {width}x{height}")
    if backgrounds is not None:
        D = 3 if colors.ndim == 3 else colors.shape[1]
        if backgrounds.shape != (C, D):
            raise ValueError(f"backgrounds must be [C, {D}], got {tuple(backgrounds.shape)}")
    if top_k < 0:
        raise ValueError(f"top_k must be >= 0, got {top_k}")
    devs = {t.device for t in (means, quats, scales, opacities, colors, viewmats, Ks)}
    if len(devs) != 1:
        raise ValueError(f"all inputs must be on one device, got {sorted(map(str, devs))}")


def numba_available() -> bool:
    """True when numba can be imported (the compiled CPU backend)."""
    import importlib.util

    return importlib.util.find_spec("numba") is not None


def gsplat_available() -> bool:
    """True when gsplat can be imported (does not compile or touch CUDA)."""
    import importlib.util

    return importlib.util.find_spec("gsplat") is not None


def rasterize(
    means: Tensor,  # [N, 3]
    quats: Tensor,  # [N, 4] wxyz, need not be normalised
    scales: Tensor,  # [N, 3] (activated)
    opacities: Tensor,  # [N] in [0, 1] (activated)
    colors: Tensor,  # [N, D] colours/features, or [N, K, 3] SH coefficients
    viewmats: Tensor,  # [C, 4, 4] world -> camera (OpenCV)
    Ks: Tensor,  # [C, 3, 3]
    width: int,
    height: int,
    sh_degree: int | None = None,
    backgrounds: Tensor | None = None,  # [C, D]
    top_k: int = 0,
    render_depth: bool = True,
    near_plane: float = NEAR_PLANE,
    far_plane: float = FAR_PLANE,
    eps2d: float = EPS2D,
    backend: str = "auto",
    **backend_options,
) -> RenderOutput:
    """Differentiable Gaussian splatting; see docs/renderer.md for conventions and constants.

    backend: "auto" (gsplat for CUDA tensors when importable; numba for CPU tensors when importable; else
    the PyTorch backend), "torch" (pure PyTorch, any device), "numba" (compiled, CPU tensors, no gradient to
    viewmats / Ks) or "gsplat" (CUDA tensors only; never given CPU tensors because
    gsplat would JIT-compile CUDA). SH: colors [N, K, 3] with sh_degree None uses the full degree
    sqrt(K) - 1; colours are clamp_min(SH + 0.5, 0) as in gsplat.
    """
    if backend not in BACKENDS:
        raise ValueError(f"backend must be one of {BACKENDS}, got {backend!r}")
    width, height, top_k = int(width), int(height), int(top_k)
    _check_inputs(means, quats, scales, opacities, colors, viewmats, Ks, width, height, sh_degree, backgrounds, top_k)
    if colors.ndim == 3:
        from .sh import sh_degree_from_bases

        full = sh_degree_from_bases(colors.shape[1])
        if sh_degree is None:
            sh_degree = full
        elif not 0 <= sh_degree <= full:
            raise ValueError(f"sh_degree {sh_degree} needs more than the K={colors.shape[1]} coefficients given")
    if backend == "auto":
        if means.is_cuda:
            backend = "gsplat" if gsplat_available() else "torch"
        else:
            cams_grad = viewmats.requires_grad or Ks.requires_grad  # only the torch backend differentiates cameras
            backend = "numba" if (means.device.type == "cpu" and numba_available() and not cams_grad) else "torch"
    args = dict(
        means=means, quats=quats, scales=scales, opacities=opacities, colors=colors, viewmats=viewmats,
        Ks=Ks, width=width, height=height, sh_degree=sh_degree, backgrounds=backgrounds, top_k=top_k,
        render_depth=render_depth, near_plane=near_plane, far_plane=far_plane, eps2d=eps2d,
    )  # fmt: skip
    if backend == "gsplat":
        if not means.is_cuda:
            raise ValueError("backend='gsplat' needs CUDA tensors (gsplat JIT-compiles CUDA); use backend='torch'")
        from .gsplat_backend import rasterize_gsplat

        return rasterize_gsplat(**args, **backend_options)
    if backend == "numba":
        from .numba_backend import rasterize_numba

        return rasterize_numba(**args, **backend_options)
    from .cpu import rasterize_torch

    return rasterize_torch(**args, **backend_options)


def empty_topk(C: int, H: int, W: int, device: torch.device, dtype: torch.dtype) -> tuple[Tensor, Tensor]:
    """The K = 0 top-K outputs: [C, H, W, 0] ids and weights."""
    return (
        torch.empty(C, H, W, 0, dtype=torch.int64, device=device),
        torch.empty(C, H, W, 0, dtype=dtype, device=device),
    )
