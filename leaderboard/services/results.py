"""Reading the metrics_summary structure written by ``monaco4d.evaluation`` (DESIGN §4).

The leaderboard never recomputes a metric: it displays the numbers the evaluation code produced.
These helpers only locate them (overall row, per-sequence rows) and make them JSON-safe.
"""

from __future__ import annotations

import math
from typing import Any

# display order and labels of the leaderboard columns
COLUMNS: list[tuple[str, str]] = [
    ("vmaf", "VMAF"), ("psnr", "PSNR"), ("mpsnr", "M-PSNR"), ("delta_psnr", "ΔPSNR"),
    ("time_per_frame_s", "Time (s/frame)"), ("ve", "VE"), ("pe", "PE"),
]
OVERALL_KEYS = ("overall", "mean", "all", "total")


def json_safe(obj: Any) -> Any:
    """NaN/±inf -> None (JSON has no NaN; PostgreSQL JSON and Starlette's encoder reject it)."""
    if isinstance(obj, float):
        return obj if math.isfinite(obj) else None
    if isinstance(obj, dict):
        return {str(k): json_safe(v) for k, v in obj.items()}
    if isinstance(obj, list | tuple):
        return [json_safe(v) for v in obj]
    return obj


def _is_row(obj: Any) -> bool:
    return isinstance(obj, dict) and any(k in obj for k in ("psnr", "vmaf", "mpsnr"))


def sequence_metrics(summary: dict) -> dict[str, dict]:
    seqs = summary.get("sequences") if isinstance(summary, dict) else None
    if isinstance(seqs, dict):
        return {k: v for k, v in seqs.items() if _is_row(v)}
    if isinstance(seqs, list):
        return {str(v.get("sequence", v.get("id", i))): v for i, v in enumerate(seqs) if _is_row(v)}
    return {}


def overall_metrics(summary: dict) -> dict:
    if not isinstance(summary, dict):
        return {}
    for key in OVERALL_KEYS:
        if _is_row(summary.get(key)):
            return summary[key]
    if _is_row(summary):
        return summary
    rows = list(sequence_metrics(summary).values())
    out: dict[str, Any] = {}
    for key, _ in COLUMNS:
        vals = [r.get(key) for r in rows]
        nums = [v for v in vals if isinstance(v, int | float) and math.isfinite(v)]
        out[key] = sum(nums) / len(nums) if nums and len(nums) == len(vals) else None
    return out
