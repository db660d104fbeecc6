"""Image-quality metrics of the Monaco4D benchmark (DESIGN §4; definitions in docs/metrics.md).

One implementation, used by ``monaco4d eval`` and by the hosted leaderboard, so local and server
scores are identical. Every per-image function takes numpy arrays or torch tensors ``[H, W, 3]``
(uint8, uint16 or float in [0, 1]) and returns a Python float.

``METRIC_VERSION`` changes whenever a number any of these functions produces could change; the
changelog in docs/metrics.md says what changed.
"""

from __future__ import annotations

from monaco4d.metrics.accumulator import FrameScores, SequenceAccumulator, ViewAccumulator
from monaco4d.metrics.efficiency import efficiency, pe, ve
from monaco4d.metrics.psnr import PSNR_CAP_DB, delta_psnr, masked_psnr, mse, psnr, to_float_rgb
from monaco4d.metrics.ssim import ssim
from monaco4d.metrics.vmaf import MIN_VMAF_SIDE, VMAF_MODEL, VmafResult, resolve_ffmpeg, vmaf_arrays, vmaf_view

METRIC_VERSION = "1.0.0"

__all__ = [
    "METRIC_VERSION",
    "PSNR_CAP_DB",
    "MIN_VMAF_SIDE",
    "VMAF_MODEL",
    "FrameScores",
    "SequenceAccumulator",
    "ViewAccumulator",
    "VmafResult",
    "delta_psnr",
    "efficiency",
    "masked_psnr",
    "mse",
    "pe",
    "psnr",
    "resolve_ffmpeg",
    "ssim",
    "to_float_rgb",
    "ve",
    "vmaf_arrays",
    "vmaf_view",
]
