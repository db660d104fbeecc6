"""``monaco4d stats --report DIR``: the displacement statistics as an HTML page with plots.

Per sequence: a sortable table of the cameras (peak median / p95 / max px coloured against the
paper's 200-400 px band, scaled to each camera's width), a plot of the per-frame p95 displacement
of every trackside camera and a histogram of the per-camera peak p95, both with the band shaded.
All figures come from :func:`monaco4d.stats.dataset_stats` (``CameraStats`` / ``FrameStats``).
"""

from __future__ import annotations

from collections.abc import Callable
from pathlib import Path

import numpy as np

from monaco4d.plots import agg_figure, safe_name
from monaco4d.reports.page import document, esc, num_cell, report_dir
from monaco4d.stats import PAPER_BAND_PX, PAPER_WIDTH, CameraStats, band_px, format_table

BAND_COLOUR = "#2ca02c"


def plot_name(sid: str, kind: str) -> str:
    """File name of a sequence's plot: ``kind`` is ``p95_per_frame`` or ``peak_p95_hist``."""
    return f"{safe_name(sid)}_{kind}.png"


def band_class(px: float, width: int) -> str:
    """``below`` / ``in`` / ``above`` the band at the camera's width (CSS class of its cells)."""
    lo, hi = band_px(width)
    return "below" if px < lo else ("in" if px <= hi else "above")


def _axis_scale(cams: list[CameraStats]) -> tuple[Callable[[CameraStats], float], tuple[float, float], str]:
    """How a plot shows cameras together: raw px with the band at their common width, or (mixed
    widths) every camera scaled to the paper's 960 px. Returns (factor per camera, band, unit label)."""
    widths = {c.width for c in cams}
    if len(widths) == 1:
        w = widths.pop()
        return (lambda c: 1.0), band_px(w), (f"px (at {w} px width)" if w else "px")
    unit = f"px (scaled to {PAPER_WIDTH} px width)"
    return (lambda c: PAPER_WIDTH / c.width if c.width else 1.0), PAPER_BAND_PX, unit


def _band_label(lo: float, hi: float) -> str:
    paper = f"band {PAPER_BAND_PX[0]:.0f}–{PAPER_BAND_PX[1]:.0f} px"
    return paper if (lo, hi) == PAPER_BAND_PX else f"{paper} @{PAPER_WIDTH}\n(= {lo:.0f}–{hi:.0f} px)"


def plot_p95_per_frame(path: Path, sid: str, cams: list[CameraStats]) -> None:
    """Per-frame p95 displacement of each camera (a line per camera, broken where no car is in view)."""
    from matplotlib.ticker import MaxNLocator

    factor, (lo, hi), unit = _axis_scale(cams)
    fig = agg_figure((11, 4.2))
    ax = fig.subplots()
    ax.axhspan(lo, hi, color=BAND_COLOUR, alpha=0.15, label=_band_label(lo, hi))
    for i, c in enumerate(cams):
        xs: list[float] = []
        ys: list[float] = []
        for f in c.per_frame:
            if xs and f.frame != xs[-1] + 1:  # a gap: no car in view (or last frame) in between
                xs.append(np.nan)
                ys.append(np.nan)
            xs.append(f.frame)
            ys.append(f.p95_px * factor(c))
        # 10 colours, then the next line style: 48 cameras stay distinguishable
        ax.plot(xs, ys, marker=".", color=f"C{i % 10}", linestyle=("-", "--", ":", "-.")[(i // 10) % 4],
                label=c.camera)
    ax.set_title(f"{sid}: per-frame p95 displacement, trackside cameras")
    ax.set_xlabel("frame t (flow t → t+1)")
    ax.set_ylabel(f"p95 displacement, {unit}")
    ax.set_ylim(bottom=0)
    ax.grid(True, alpha=0.3)
    ax.xaxis.set_major_locator(MaxNLocator(integer=True))
    ax.legend(fontsize="x-small", loc="upper left", bbox_to_anchor=(1.01, 1.0), ncol=1 + len(cams) // 16)
    fig.subplots_adjust(left=0.07, right=0.80, bottom=0.12, top=0.92)
    fig.savefig(path, dpi=100)


def plot_peak_histogram(path: Path, sid: str, cams: list[CameraStats]) -> None:
    """Histogram of the per-camera peak p95 (cameras with a car in view), stacked by modality."""
    from matplotlib.ticker import MaxNLocator

    factor, (lo, hi), unit = _axis_scale(cams)
    by_mod: dict[str, list[float]] = {}
    for c in cams:
        by_mod.setdefault(c.modality, []).append(c.peak("p95_px") * factor(c))
    allv = [v for vs in by_mod.values() for v in vs]
    edges = np.histogram_bin_edges(allv + [0.0, hi * 1.1], bins=min(30, max(8, len(allv))))
    fig = agg_figure((7, 3.6))
    ax = fig.subplots()
    ax.axvspan(lo, hi, color=BAND_COLOUR, alpha=0.15, label=_band_label(lo, hi))
    mods = sorted(by_mod)
    ax.hist([by_mod[m] for m in mods], bins=edges, stacked=True, label=mods, edgecolor="white")
    ax.yaxis.set_major_locator(MaxNLocator(integer=True))
    ax.set_title(f"{sid}: peak p95 displacement per camera")
    ax.set_xlabel(f"peak p95 displacement, {unit}")
    ax.set_ylabel("cameras")
    ax.grid(True, alpha=0.3)
    ax.legend(fontsize="small")
    fig.subplots_adjust(left=0.1, right=0.97, bottom=0.15, top=0.9)
    fig.savefig(path, dpi=100)


def camera_table(cams: list[CameraStats]) -> str:
    """The sortable per-camera table (one ``<tr data-camera=ID>`` per camera; exact values in data-v)."""
    head = ("camera", "modality", "orientation", "split", "size", "frames", "car in view", "frames measured",
            "peak median px", "peak p95 px", "peak max px", f"peak p95 at {PAPER_WIDTH} px")
    rows = ["<table class=\"sortable stats\">", "<thead><tr>" + "".join(f"<th>{esc(h)}</th>" for h in head)
            + "</tr></thead>", "<tbody>"]
    for c in cams:
        cells = [f"<td>{esc(c.camera)}</td>", f"<td>{esc(c.modality)}</td>", f"<td>{esc(c.orientation)}</td>",
                 f"<td>{esc(c.split)}</td>", f'<td data-v="{c.width * c.height}">{c.width}×{c.height}</td>',
                 num_cell(c.frames, 0), num_cell(c.car_fraction, 0, suffix="%", scale=100.0),
                 num_cell(len(c.per_frame), 0)]
        for key in ("median_px", "p95_px", "max_px"):
            v = c.peak(key)
            cells.append(num_cell(v, 1, band_class(v, c.width) if np.isfinite(v) else ""))
        p95 = c.peak("p95_px")
        cells.append(num_cell(p95, 0, band_class(p95, c.width) if np.isfinite(p95) else "",
                              scale=PAPER_WIDTH / c.width if c.width else 1.0))
        rows.append(f'<tr data-camera="{esc(c.camera)}">' + "".join(cells) + "</tr>")
    rows.append("</tbody></table>")
    return "\n".join(rows)


def write_stats_report(out: Path, stats: list[CameraStats], root: Path | str = "", progress: bool = False) -> Path:
    """Write ``out/index.html`` and its PNGs (atomically: the folder appears complete or not at all).
    ``out`` must not exist or be empty. Returns the path of index.html."""
    from tqdm import tqdm

    seqs: dict[str, list[CameraStats]] = {}
    for c in stats:
        seqs.setdefault(c.sequence, []).append(c)
    plots: list[tuple[str, Callable[[Path, str, list[CameraStats]], None], str, list[CameraStats]]] = []
    for sid, cams in seqs.items():
        ts = [c for c in cams if c.modality == "trackside" and c.per_frame]
        if ts:
            plots.append((plot_name(sid, "p95_per_frame"), plot_p95_per_frame, sid, ts))
        seen = [c for c in cams if c.per_frame]
        if seen:
            plots.append((plot_name(sid, "peak_p95_hist"), plot_peak_histogram, sid, seen))
    out = Path(out)
    with report_dir(out) as tmp:
        for name, fn, sid, cams in tqdm(plots, desc="stats report", unit="plot", disable=not progress, leave=False):
            fn(tmp / name, sid, cams)
        made = {name for name, *_ in plots}
        (tmp / "index.html").write_text(_page(root, seqs, made), encoding="utf-8")
    return out / "index.html"


def _page(root: Path | str, seqs: dict[str, list[CameraStats]], made: set[str]) -> str:
    lo, hi = PAPER_BAND_PX
    n = sum(len(c) for c in seqs.values())
    body = [f"<h1>Displacement statistics: {esc(root)}</h1>",
            f"<p>{n} camera(s) in {len(seqs)} sequence(s). Per camera: the peaks over frames of the per-frame "
            "median / p95 / max optical-flow magnitude of the dynamic pixels (instance mask, point inside the "
            "image at t+1), and the fraction of frames with a car in view. Click a column header to sort.</p>",
            f'<p class="legend">Colour against the paper\'s {lo:.0f}–{hi:.0f} px band at {PAPER_WIDTH} px width, '
            'scaled to each camera\'s width: <span class="below">below</span><span class="in">inside</span>'
            '<span class="above">above</span></p>']
    for sid, cams in seqs.items():
        body.append(f'<h2 id="{esc(safe_name(sid))}">{esc(sid)}</h2>')
        body.append(camera_table(cams))
        for name, caption in ((plot_name(sid, "p95_per_frame"), "per-frame p95 displacement of every "
                               "trackside camera (frames without a car in view are gaps)"),
                              (plot_name(sid, "peak_p95_hist"), "per-camera peak p95 displacement")):
            if name in made:
                body.append(f'<figure><img class="plot" src="{esc(name)}" alt="{esc(caption)}">'
                            f"<figcaption>{esc(caption)}; shaded: the paper's band</figcaption></figure>")
        if plot_name(sid, "p95_per_frame") not in made:
            body.append("<p>No trackside camera with a car in view in this selection: no per-frame plot.</p>")
    all_cams = [c for cams in seqs.values() for c in cams]
    body.append(f"<details><summary>The table as <code>monaco4d stats</code> prints it</summary>"
                f"<pre>{esc(format_table(all_cams))}</pre></details>")
    return document(f"monaco4d stats: {root}", "\n".join(body))
