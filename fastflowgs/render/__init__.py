"""Differentiable Gaussian rasterizer: one API (`rasterize`), a PyTorch CPU backend and gsplat on CUDA."""

from .api import RenderOutput, gsplat_available, rasterize
from .projection import covariance_3d, project_gaussians, quat_to_rotmat
from .sh import eval_sh, sh_basis, sh_to_color

__all__ = [
    "RenderOutput",
    "rasterize",
    "gsplat_available",
    "covariance_3d",
    "project_gaussians",
    "quat_to_rotmat",
    "eval_sh",
    "sh_basis",
    "sh_to_color",
]
