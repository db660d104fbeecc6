"""Efficiency metrics of the paper: VE = VMAF / Time and PE = PSNR / Time.

Time is the submission's self-reported ``time_per_frame_s``. A time that is not a positive finite
number, or a missing score, gives NaN (written as ``null`` in JSON).
"""

from __future__ import annotations

import math


def efficiency(score: float | None, time_per_frame_s: float | None) -> float:
    """``score / time_per_frame_s``; NaN when the score is missing/NaN or the time is <= 0 or not finite."""
    if score is None or time_per_frame_s is None:
        return math.nan
    score, t = float(score), float(time_per_frame_s)
    if not math.isfinite(score) or not math.isfinite(t) or t <= 0.0:
        return math.nan
    return score / t


def ve(vmaf: float | None, time_per_frame_s: float | None) -> float:
    """VMAF efficiency: VMAF points per second of per-frame optimisation time."""
    return efficiency(vmaf, time_per_frame_s)


def pe(psnr: float | None, time_per_frame_s: float | None) -> float:
    """PSNR efficiency: dB per second of per-frame optimisation time."""
    return efficiency(psnr, time_per_frame_s)
