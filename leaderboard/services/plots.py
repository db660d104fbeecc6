"""Small server-side graphics: per-frame PSNR curves as inline SVG, and error images for the viewer."""

from __future__ import annotations

import math
from html import escape
from pathlib import Path
from typing import Any

PALETTE = ["#1f77b4", "#d62728", "#2ca02c", "#9467bd", "#ff7f0e", "#17becf", "#8c564b", "#e377c2"]


def frame_curves(details: Any, path: str = "", out: dict | None = None) -> dict[str, list[tuple[int, float]]]:
    """Every ``per_frame`` list of {frame, psnr} found in metrics_details, keyed by where it was."""
    out = {} if out is None else out
    if isinstance(details, dict):
        for k, v in details.items():
            if k == "per_frame" and isinstance(v, list):
                pts = [(int(f.get("frame", i)), float(f["psnr"])) for i, f in enumerate(v)
                       if isinstance(f, dict) and isinstance(f.get("psnr"), int | float)
                       and math.isfinite(f["psnr"])]
                if pts:
                    out[path.strip("/") or "view"] = pts
            else:
                frame_curves(v, f"{path}/{k}", out)
    elif isinstance(details, list):
        for i, v in enumerate(details):
            label = v.get("camera", v.get("view", v.get("id", i))) if isinstance(v, dict) else i
            frame_curves(v, f"{path}/{label}", out)
    return out


def svg_polyline_plot(curves: dict[str, list[tuple[int, float]]], width: int = 640, height: int = 260) -> str:
    pts = [p for c in curves.values() for p in c]
    if not pts:
        return ""
    x0, x1 = min(p[0] for p in pts), max(p[0] for p in pts)
    y0, y1 = min(p[1] for p in pts), max(p[1] for p in pts)
    x1, y1 = (x1 if x1 > x0 else x0 + 1), (y1 if y1 > y0 else y0 + 1)
    m = 40

    def sx(x: float) -> float:
        return m + (x - x0) / (x1 - x0) * (width - 2 * m)

    def sy(y: float) -> float:
        return height - m - (y - y0) / (y1 - y0) * (height - 2 * m)

    parts = [f'<svg xmlns="http://www.w3.org/2000/svg" width="{width}" height="{height}" class="plot" '
             f'role="img" aria-label="per-frame PSNR">',
             f'<text x="{m}" y="15" font-size="12">PSNR (dB) per frame</text>',
             f'<text x="2" y="{sy(y1) + 4:.1f}" font-size="10">{y1:.1f}</text>',
             f'<text x="2" y="{sy(y0) + 4:.1f}" font-size="10">{y0:.1f}</text>',
             f'<text x="{sx(x0):.1f}" y="{height - 22}" font-size="10">{x0}</text>',
             f'<text x="{sx(x1) - 10:.1f}" y="{height - 22}" font-size="10">{x1}</text>']
    for i, (label, c) in enumerate(sorted(curves.items())):
        color = PALETTE[i % len(PALETTE)]
        line = " ".join(f"{sx(x):.1f},{sy(y):.1f}" for x, y in c)
        parts.append(f'<polyline fill="none" stroke="{color}" stroke-width="1.5" points="{line}">'
                     f"<title>{escape(label)}</title></polyline>")
        parts.append(f'<text x="{width - m - 150}" y="{28 + 12 * i}" font-size="10" fill="{color}">'
                     f"{escape(label[:30])}</text>")
    parts.append("</svg>")
    return "".join(parts)


def png_bytes(path: Path, size: tuple[int, int] | None = None) -> bytes:
    """Re-encode (never stream the uploaded bytes back verbatim); ``size`` (w, h) is checked from the
    header before decoding, so a decompression bomb is never decoded."""
    import cv2

    from monaco4d.io import read_rgb8

    img = read_rgb8(path, size)  # [H, W, 3] uint8
    ok, buf = cv2.imencode(".png", img[..., ::-1])
    assert ok
    return buf.tobytes()


def error_png(render: Path, gt: Path) -> bytes:
    """|render - GT| averaged over channels, scaled x4, as a grey PNG. # [H, W] uint8"""
    import cv2
    import numpy as np

    from monaco4d.io import read_rgb8

    b = read_rgb8(gt)
    a = read_rgb8(render, (b.shape[1], b.shape[0]))
    err = np.abs(a.astype(np.int16) - b.astype(np.int16)).mean(axis=2)
    ok, buf = cv2.imencode(".png", np.clip(err * 4, 0, 255).astype(np.uint8))
    assert ok
    return buf.tobytes()
