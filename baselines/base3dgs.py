"""3DGS-Base, the paper's control: each frame's dynamic Gaussians start from the previous frame's and are
finetuned with the same masked L1+SSIM loss and iteration budget as FastFlowGS, with no position prediction.

It is :class:`fastflowgs.streaming.GaussianStreamingMethod` unchanged (the base's ``predict`` moves nothing),
so both methods share the t = 0 model (the on-disk init cache), the loss, the optimiser and the layers.
Its per-frame log carries the failure-mode diagnostics: ``mask_overlap`` (share of dynamic Gaussians whose
centre lands on their instance's mask at t, before finetuning) and ``mpsnr_train`` (train-view M-PSNR).
"""

from __future__ import annotations

from fastflowgs.streaming import GaussianStreamingMethod


class Base3DGS(GaussianStreamingMethod):
    """``Base3DGS(config, device)``; registered as ``base3dgs`` (entry point group ``monaco4d.methods``)."""

    name = "base3dgs"
    display_name = "3DGS-Base"
    description = ("previous frame's dynamic Gaussians, standard 3DGS finetune (masked 0.8 L1 + 0.2 D-SSIM), "
                   "no position prediction; static layer from the train / init views' depth at t = 0 (range sensor), "
                   "SH-only after; skybox")
