"""``monaco4d validate --deep --report DIR``: the deep ground-truth check as an HTML page.

A sortable table of the per-camera figures of :func:`monaco4d.consistency.deep_report`, worst
camera first, coloured pass / fail, and for the (up to) :data:`STRIP_CAMERAS` worst cameras with a
frame pair an image strip of their worst pair (:func:`monaco4d.consistency.worst_pair`), four
panels of the camera's size side by side, so a strip is ``[H, 4 W, 3]``:

1. frame t, 2. frame t+1,
3. frame t+1 warped back onto frame t's pixels with the stored flow (what the photometric check
   compares with frame t), grey where the warp is undefined (stored flowvalid not visible at t+1,
   or the point leaves the image),
4. the mean absolute RGB error between 1 and 3 (0-255) as a heat map, 0 black to
   :data:`ERROR_VMAX` and above light yellow, grey where undefined.
"""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np

from monaco4d.consistency import (
    FLOW_SCALE_PROBE,
    FLOWVALID_MAX_DISAGREE,
    MASK_MAX_MISMATCH,
    PHOTO_MIN_PIXELS,
    PHOTO_MIN_RATIO,
    CameraReport,
    camera_severity,
    pair_warp,
    problem_lines,
    worst_pair,
)
from monaco4d.plots import heat_map, safe_name
from monaco4d.reports.page import document, esc, num_cell, report_dir

STRIP_CAMERAS = 5
ERROR_VMAX = 64.0                  # heat-map saturation (0-255 RGB error); a correct flow stays mostly far below
UNDEFINED = (96, 96, 96)           # grey: no warp / no error at this pixel
MAX_LISTED_PROBLEMS = 200          # format-validation lines listed on the page when the deep checks did not run


def photo_ratio(rep: CameraReport) -> float:
    """Probe error / stored-flow error (the check wants >= PHOTO_MIN_RATIO); NaN without evidence."""
    e, p = rep.photometric
    if not rep.photo_pixels:
        return float("nan")
    return p / e if e > 0 else float("inf")


def rank_reports(reports: list[CameraReport]) -> list[CameraReport]:
    """Worst first: failing cameras by the severity of their worst problem (the order of the stderr
    lines), then passing ones by photometric margin (lowest probe / stored ratio first, no evidence last)."""
    def key(r: CameraReport) -> tuple[int, float, float]:
        ratio = photo_ratio(r)
        return (0 if r.issues else 1, -camera_severity(r), ratio if math.isfinite(ratio) else math.inf)

    return sorted(reports, key=key)


def frame_strip(seq, cam, t: int) -> np.ndarray:
    """The ``uint8 [H, 4 W, 3]`` strip of the pair (t, t+1): frame t | frame t+1 | warp | error heat map."""
    rgb, rgb_next, warped, error = pair_warp(seq, cam, t)
    w8 = np.where(np.isnan(warped), np.array(UNDEFINED, np.float64), np.clip(np.nan_to_num(warped) + 0.5, 0, 255))
    return np.concatenate([rgb, rgb_next, w8.astype(np.uint8), heat_map(error, ERROR_VMAX, undefined=UNDEFINED)],
                          axis=1)


def _pct(num: int, den: int) -> float:
    return 100.0 * num / den if den else float("nan")


def _flowvalid_over(rep: CameraReport) -> bool:
    return any(p.flowvalid_fails for p in rep.pairs)


def strip_anchor(rep: CameraReport) -> str:
    return f"strip-{safe_name(rep.sequence)}-{safe_name(rep.camera)}"


def camera_table(ranked: list[CameraReport], with_strip: set[tuple[str, str]]) -> str:
    """The sortable per-camera table, in ``ranked`` order (one ``<tr class=pass|fail data-camera=ID>``
    per camera, exact values in data-v); cameras in ``with_strip`` ((sequence, camera) pairs) link to their strip."""
    head = ("#", "sequence", "camera", "status", "frames", "hit pixels", "flowvalid disagreement %",
            "instance mismatch %", "photometric pixels", "photo error, stored flow",
            f"photo error, {FLOW_SCALE_PROBE}× probe", "ratio probe / stored", "problems")
    rows = ['<table class="sortable deep">', "<thead><tr>" + "".join(f"<th>{esc(h)}</th>" for h in head)
            + "</tr></thead>", "<tbody>"]
    for i, r in enumerate(ranked, 1):
        e, p = r.photometric
        ratio = photo_ratio(r)
        judged = r.photo_pixels >= PHOTO_MIN_PIXELS
        mism = _pct(r.mask_mismatch, r.dyn_visible)
        status = "fail" if r.issues else "pass"
        lines = problem_lines([r])
        listed = '<ul class="problems">' + "".join(f"<li>{esc(x)}</li>" for x in lines) + "</ul>" if lines else "–"
        cam = esc(r.camera)
        if (r.sequence, r.camera) in with_strip:
            cam = f'<a href="#{esc(strip_anchor(r))}">{cam}</a>'
        cells = [num_cell(i, 0), f'<td class="id">{esc(r.sequence)}</td>', f'<td class="id">{cam}</td>',
                 f'<td class="status">{status}</td>', num_cell(r.frames, 0), num_cell(r.hit_pixels, 0),
                 num_cell(_pct(r.flowvalid_disagree, r.hit_pixels), 3, "above" if _flowvalid_over(r) else ""),
                 num_cell(mism, 2, "above" if math.isfinite(mism) and mism > 100 * MASK_MAX_MISMATCH else ""),
                 num_cell(r.photo_pixels, 0), num_cell(e, 2), num_cell(p, 2),
                 num_cell(ratio, 2, ("above" if ratio < PHOTO_MIN_RATIO else "in") if judged else ""),
                 f'<td data-v="{len(r.issues)}">{listed}</td>']
        rows.append(f'<tr class="{status}" data-camera="{esc(r.camera)}" data-sequence="{esc(r.sequence)}">'
                    + "".join(cells) + "</tr>")
    rows.append("</tbody></table>")
    return "\n".join(rows)


def strip_name(rep: CameraReport, t: int) -> str:
    return f"strip_{safe_name(rep.sequence)}_{safe_name(rep.camera)}_{t:06d}.png"


def write_deep_report(out: Path, root: Path | str, reports: list[CameraReport] | None, problems: list[str],
                      progress: bool = False) -> Path:
    """Write ``out/index.html`` and its strips (atomically; ``out`` must not exist or be empty).
    ``reports`` None means the format validation failed and the deep checks did not run: the page
    then lists the format ``problems``. Returns the path of index.html."""
    from tqdm import tqdm

    from monaco4d import io
    from monaco4d.dataset import Dataset

    out = Path(out)
    with report_dir(out) as tmp:
        if reports is None:
            body = _structural_body(root, problems)
        else:
            ranked = rank_reports(reports)
            picks = [(r, t) for r in ranked if (t := worst_pair(r)) is not None][:STRIP_CAMERAS]
            ds = Dataset(Path(root)) if picks else None
            for r, t in tqdm(picks, desc="validate report", unit="strip", disable=not progress, leave=False):
                seq = ds[r.sequence]
                io.write_png(tmp / strip_name(r, t), frame_strip(seq, seq.camera(r.camera), t))
            body = _deep_body(root, ranked, picks)
        (tmp / "index.html").write_text(document(f"monaco4d validate --deep: {root}", body), encoding="utf-8")
    return out / "index.html"


def _structural_body(root: Path | str, problems: list[str]) -> str:
    items = "".join(f"<li><code>{esc(x)}</code></li>" for x in problems[:MAX_LISTED_PROBLEMS])
    more = (f"<p>… and {len(problems) - MAX_LISTED_PROBLEMS} more (all on stderr).</p>"
            if len(problems) > MAX_LISTED_PROBLEMS else "")
    return (f"<h1>Deep ground-truth check: {esc(root)}</h1>\n"
            f'<p class="banner fail">format validation failed with {len(problems)} problem(s): '
            f"the deep checks did not run</p>\n<ul>{items}</ul>{more}")


def _deep_body(root: Path | str, ranked: list[CameraReport], picks: list[tuple[CameraReport, int]]) -> str:
    failing = [r for r in ranked if r.issues]
    n_problems = sum(len(r.issues) for r in failing)
    banner = (f'<p class="banner pass">all {len(ranked)} cameras pass</p>' if not failing else
              f'<p class="banner fail">{len(failing)} of {len(ranked)} cameras fail ({n_problems} problem(s))</p>')
    if picks:
        banner += ' <a href="#strips">image strips of the worst cameras ↓</a>'
    body = [f"<h1>Deep ground-truth check: {esc(root)}</h1>", banner,
            "<p>Per camera, summed over its frame pairs (t, t+1): flowvalid bits recomputed from depth + flow3d "
            f"that disagree with the stored ones (a frame fails above {100 * FLOWVALID_MAX_DISAGREE:.0f}% of its "
            f"surface pixels), visible moved instance pixels landing on another instance (fails above "
            f"{100 * MASK_MAX_MISMATCH:.0f}%), and the mean photometric warping error (0–255) of the stored flow "
            f"against the flow scaled by {FLOW_SCALE_PROBE} (fails when the ratio probe / stored is below "
            f"{PHOTO_MIN_RATIO}, judged with at least {PHOTO_MIN_PIXELS} pixels). Worst cameras first: failing "
            "ones by the severity of their worst problem, then passing ones by photometric ratio. Click a header "
            "to sort.</p>",
            camera_table(ranked, {(r.sequence, r.camera) for r, _ in picks}), '<h2 id="strips">Worst frame pairs</h2>']
    if not picks:
        body.append("<p>No camera has a frame pair to show.</p>")
    else:
        body.append(f"<p>For the {len(picks)} worst camera(s) with a frame pair: the pair with the largest flowvalid "
                    "disagreement if one fails that check, else the largest summed warping error. Panels: frame t | "
                    "frame t+1 | frame t+1 warped back onto frame t with the stored flow (grey: undefined: not "
                    "visible at t+1 per the stored flowvalid, or leaves the image) | mean absolute RGB error of the "
                    f"warp against frame t, black 0 to light yellow {ERROR_VMAX:.0f}+ of 255.</p>")
    for r, t in picks:
        pf = next(p for p in r.pairs if p.t == t)
        e, ep = pf.photometric
        status = "fail" if r.issues else "pass"
        body.append(
            f'<figure id="{esc(strip_anchor(r))}" class="{status}">'
            f'<img class="strip" src="{esc(strip_name(r, t))}" alt="{esc(r.camera)} frames {t} and {t + 1}">'
            f"<figcaption><b>{esc(r.sequence)} / {esc(r.camera)}</b> ({status}), frames {t} → {t + 1}: flowvalid "
            f"disagreement {_pct(pf.flowvalid_disagree, pf.hit_pixels):.2f}% of {pf.hit_pixels} surface pixels; "
            f"photometric error stored {e:.1f}, probe {ep:.1f} over {pf.photo_pixels} pixels</figcaption></figure>")
    return "\n".join(body)
