"""Optimisation: SSIM / L1 and depth losses in torch, Adam over Gaussian tensors, densification strategy."""

from .adam import DEFAULT_LRS, GaussianOptimizer, exponential_lr
from .densify import DensifyStrategy, clone_gaussians, split_gaussians
from .losses import depth_loss, masked_mean, photometric_loss, psnr, ssim, ssim_map

__all__ = [
    "DEFAULT_LRS", "GaussianOptimizer", "exponential_lr", "DensifyStrategy", "clone_gaussians",
    "split_gaussians", "depth_loss", "masked_mean", "photometric_loss", "psnr", "ssim", "ssim_map",
]  # fmt: skip
