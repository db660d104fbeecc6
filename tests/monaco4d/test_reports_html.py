"""HTML reports: `monaco4d stats --report DIR` and `monaco4d validate --deep --report DIR`."""

from __future__ import annotations

import re
import shutil
from html.parser import HTMLParser
from pathlib import Path

import cv2
import numpy as np
import pytest

from monaco4d import io
from monaco4d.cameras import Camera, look_at
from monaco4d.cli.main import main
from monaco4d.consistency import deep_report, stored_flow_warp
from monaco4d.dataset import Dataset
from monaco4d.schema import FLOW_HIT, FLOW_VISIBLE_NEXT
from monaco4d.stats import dataset_stats


class Page(HTMLParser):
    """The parts of a report page the tests read: table headers, camera rows, images, figures, text."""

    def __init__(self, path: Path):
        super().__init__()
        self.headers: list[str] = []
        self.rows: dict[str, dict] = {}      # camera id -> {"attrs": tr attributes, "cells": [(attrs, text)]}
        self.order: list[str] = []           # camera ids in table order
        self.images: list[str] = []
        self.figures: dict[str, str] = {}    # figure id -> img src
        self.text: list[str] = []
        self._row: dict | None = None
        self._cell: tuple[dict, list[str]] | None = None
        self._th: list[str] | None = None
        self._figure: str | None = None
        self._in_script = False
        self.feed(path.read_text(encoding="utf-8"))

    def handle_starttag(self, tag, attrs):
        a = dict(attrs)
        if tag == "tr" and "data-camera" in a:
            self._row = {"attrs": a, "cells": []}
            self.rows[a["data-camera"]] = self._row
            self.order.append(a["data-camera"])
        elif tag == "td" and self._row is not None:
            self._cell = (a, [])
        elif tag == "th":
            self._th = []
        elif tag == "img":
            self.images.append(a["src"])
            if self._figure:
                self.figures[self._figure] = a["src"]
        elif tag == "figure":
            self._figure = a.get("id")
        elif tag == "script":
            self._in_script = True

    def handle_endtag(self, tag):
        if tag == "td" and self._cell is not None:
            self._row["cells"].append((self._cell[0], "".join(self._cell[1]).strip()))
            self._cell = None
        elif tag == "tr":
            self._row = None
        elif tag == "th" and self._th is not None:
            self.headers.append("".join(self._th).strip())
            self._th = None
        elif tag == "figure":
            self._figure = None
        elif tag == "script":
            self._in_script = False

    def handle_data(self, data):
        if self._in_script:
            return
        self.text.append(data)
        if self._cell is not None:
            self._cell[1].append(data)
        if self._th is not None:
            self._th.append(data)

    def cell(self, camera: str, header: str) -> tuple[dict, str]:
        return self.rows[camera]["cells"][self.headers.index(header)]

    @property
    def all_text(self) -> str:
        return " ".join(" ".join(self.text).split())


def _check_images(out: Path, page: Page) -> None:
    assert page.images
    for src in page.images:
        assert "/" not in src and ":" not in src, src  # relative, beside index.html
        img = cv2.imread(str(out / src))
        assert img is not None and img.size > 0, src


def _corrupt_copy(tiny_root: Path, dest: Path) -> tuple[Path, Camera]:
    """Copy of the tiny root with the car motion of the trackside camera that sees the car longest
    scaled by 1.3 (as tests/monaco4d/test_synth.py::test_deep_check_flags_corrupted_flow)."""
    seq = Dataset(tiny_root)[0]
    bad = Path(shutil.copytree(tiny_root, dest))
    best = max(seq.cameras(modality="trackside"),
               key=lambda c: sum(int(np.sum(seq.mask(c, t) == 1)) for t in range(c.first, c.last)))
    for t in range(best.first, best.last):
        p = bad / seq.id / "flow3d" / best.id / f"{t:06d}.exr"
        io.write_exr(p, io.read_exr(p, ("X", "Y", "Z")) * 1.3, ("X", "Y", "Z"))
    return bad, best


# ------------------------------------------------------------------------------------- stats --report

def test_stats_report_matches_dataset_stats(tiny_root, tmp_path, capsys):
    out = tmp_path / "stats-report"
    assert main(["stats", str(tiny_root), "--report", str(out), "--quiet"]) == 0
    assert f"{out / 'index.html'}: report written" in capsys.readouterr().out
    seq_id = Dataset(tiny_root)[0].id
    assert sorted(p.name for p in out.iterdir()) == sorted(
        ["index.html", f"{seq_id}_p95_per_frame.png", f"{seq_id}_peak_p95_hist.png"])
    page = Page(out / "index.html")
    _check_images(out, page)
    stats = dataset_stats(tiny_root)
    assert page.order == [c.camera for c in stats]
    in_band = 0
    for c in stats:
        assert page.cell(c.camera, "modality")[1] == c.modality
        assert page.cell(c.camera, "split")[1] == c.split
        attrs, text = page.cell(c.camera, "car in view")
        assert text == f"{100 * c.car_fraction:.0f}%" and float(attrs["data-v"]) == pytest.approx(c.car_fraction)
        assert float(page.cell(c.camera, "frames measured")[1]) == len(c.per_frame)
        for header, key in (("peak median px", "median_px"), ("peak p95 px", "p95_px"), ("peak max px", "max_px")):
            attrs, text = page.cell(c.camera, header)
            if not c.per_frame:
                assert text == "–"
                continue
            assert float(text) == pytest.approx(c.peak(key), abs=0.05)
            assert float(attrs["data-v"]) == pytest.approx(c.peak(key), rel=1e-12)
        if c.per_frame:
            # the band is 200-400 px at 960 px, i.e. 33.3-66.7 px at the tiny preset's 160 px
            cls = page.cell(c.camera, "peak p95 px")[0]["class"].split()
            expect = "in" if 200 <= c.peak("p95_px") * 960 / c.width <= 400 else "below"
            assert expect in cls
            in_band += expect == "in"
            assert float(page.cell(c.camera, "peak p95 at 960 px")[1]) == pytest.approx(
                c.peak("p95_px") * 6, abs=0.5)
    assert in_band >= 2


def test_report_dir_refused_when_not_empty(tiny_root, tmp_path, capsys):
    out = tmp_path / "busy"
    out.mkdir()
    (out / "keep.txt").write_text("mine")
    for argv in (["stats", str(tiny_root)], ["validate", "--deep", str(tiny_root)]):
        assert main([*argv, "--report", str(out), "--quiet"]) == 1
        cap = capsys.readouterr()
        err = cap.err.strip().splitlines()
        assert len(err) == 1 and str(out) in err[0] and "not empty" in err[0], err
        assert cap.out == ""  # refused before the work
        assert [p.name for p in out.iterdir()] == ["keep.txt"]
    assert main(["validate", str(tiny_root), "--report", str(tmp_path / "r"), "--quiet"]) == 1
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "--deep" in err[0]
    assert not (tmp_path / "r").exists()


# ------------------------------------------------------------------------------ validate --deep --report

def test_deep_report_clean(tiny_root, tmp_path, capsys):
    out = tmp_path / "deep"
    out.mkdir()  # an empty directory is accepted
    assert main(["validate", "--deep", str(tiny_root), "--report", str(out), "--quiet"]) == 0
    cap = capsys.readouterr()
    assert cap.err == ""
    assert cap.out.splitlines() == [f"{out / 'index.html'}: report written",
                                    f"{tiny_root}: valid Monaco4D dataset (deep checks passed)"]
    page = Page(out / "index.html")
    n = len(Dataset(tiny_root)[0].cameras())
    assert f"all {n} cameras pass" in page.all_text
    assert len(page.rows) == n and all(r["attrs"]["class"] == "pass" for r in page.rows.values())
    _check_images(out, page)
    assert 1 <= len(page.images) <= 5
    for src in page.images:
        assert cv2.imread(str(out / src)).shape == (90, 4 * 160, 3)
    assert not [p for p in tmp_path.iterdir() if p.name.startswith(".")]  # no temporary folder left


def test_deep_report_flags_corrupted_flow(tiny_root, tmp_path, capsys):
    bad, best = _corrupt_copy(tiny_root, tmp_path / "bad")
    assert main(["validate", "--deep", str(bad), "--quiet"]) == 1
    plain = capsys.readouterr()
    out = tmp_path / "deep"
    assert main(["validate", "--deep", str(bad), "--report", str(out), "--quiet"]) == 1
    cap = capsys.readouterr()
    assert cap.err == plain.err and f"/{best.id}" in cap.err  # stderr and exit status as without --report
    assert cap.out == f"{out / 'index.html'}: report written\n"

    page = Page(out / "index.html")
    assert page.order[0] == best.id and page.rows[best.id]["attrs"]["class"] == "fail"
    assert page.cell(best.id, "status")[1] == "fail"
    assert all(page.rows[c]["attrs"]["class"] == "pass" for c in page.order[1:])
    assert f"1 of {len(page.rows)} cameras fail" in page.all_text
    rep = next(r for r in deep_report(bad, cameras=[best.id]))
    e, p = rep.photometric
    assert float(page.cell(best.id, "photo error, stored flow")[0]["data-v"]) == pytest.approx(e)
    assert float(page.cell(best.id, "ratio probe / stored")[0]["data-v"]) == pytest.approx(p / e)
    assert float(page.cell(best.id, "flowvalid disagreement %")[0]["data-v"]) == pytest.approx(
        100 * rep.flowvalid_disagree / rep.hit_pixels)

    seq = Dataset(bad)[0]
    src = page.figures[f"strip-{seq.id}-{best.id}"]
    strip = cv2.cvtColor(cv2.imread(str(out / src)), cv2.COLOR_BGR2RGB)
    H, W = best.height, best.width
    assert strip.shape == (H, 4 * W, 3)
    t = int(re.search(r"_(\d{6})\.png$", src).group(1))
    np.testing.assert_array_equal(strip[:, :W], seq.rgb(best, t))           # panel 1: frame t
    np.testing.assert_array_equal(strip[:, W:2 * W], seq.rgb(best, t + 1))  # panel 2: frame t+1
    # panel 4: the corrupted flow warps the car badly: bright error on the car pixels
    car = (seq.mask(best, t) == 1) & ((seq.flowvalid(best, t) & FLOW_VISIBLE_NEXT) > 0)
    assert car.sum() > 100 and strip[:, 3 * W:][car].mean() > strip[:, 3 * W:][~car].mean() + 40


def test_deep_report_when_the_format_check_fails(tiny_root, tmp_path, capsys):
    broken = Path(shutil.copytree(tiny_root, tmp_path / "broken"))
    seq = Dataset(broken)[0]
    victim = seq.file("rgb", seq.cameras()[0], 0)
    victim.unlink()
    out = tmp_path / "deep"
    assert main(["validate", "--deep", str(broken), "--report", str(out), "--quiet"]) == 1
    cap = capsys.readouterr()
    assert str(victim) in cap.err
    text = Page(out / "index.html").all_text
    assert "format validation failed" in text and "deep checks did not run" in text and str(victim) in text


# ------------------------------------------------------------------------------------ pure functions

def test_stored_flow_warp_closed_form():
    """A static camera and a wall moving 1 px per frame to the right in the image: the warp samples
    frame t+1 one pixel to the right; undefined where flowvalid says not visible or it leaves the image."""
    H, W, f, z = 6, 8, 10.0, 5.0
    K = np.array([[f, 0, W / 2], [0, f, H / 2], [0, 0, 1.0]])
    w2c = look_at((0, 0, 0), (0, 0, 1), up=(0, -1, 0))
    cam = Camera("c", "trackside", "train", W, H, np.stack([K, K]), np.stack([w2c, w2c]), 0, 1)
    depth = np.full((H, W), z, np.float32)
    flow3d = np.zeros((H, W, 3), np.float32)
    flow3d[..., 0] = z / f  # 1 px in the image
    fv = np.full((H, W), FLOW_HIT | FLOW_VISIBLE_NEXT, np.uint8)
    fv[0, 0] = FLOW_HIT  # occluded at t+1
    rng = np.random.default_rng(0)
    rgb, rgb_next = (rng.integers(0, 256, (H, W, 3), dtype=np.uint8) for _ in range(2))
    warped, error = stored_flow_warp(rgb, rgb_next, depth, flow3d, fv, cam, 0)
    defined = np.isfinite(error)
    assert not defined[0, 0] and not defined[:, -1].any()  # occluded / leaves the image
    assert defined.sum() == H * (W - 1) - 1
    ys, xs = np.nonzero(defined)
    np.testing.assert_allclose(warped[ys, xs], rgb_next[ys, xs + 1], atol=1e-6)
    np.testing.assert_allclose(error[ys, xs], np.abs(rgb[ys, xs].astype(float) - rgb_next[ys, xs + 1]).mean(-1),
                               atol=1e-6)


def test_pair_figures_sum_to_the_camera_figures(tiny_root):
    for rep in deep_report(tiny_root, cameras=["ts001", "ts004"]):
        assert [p.t for p in rep.pairs] == list(range(rep.frames - 1))
        for key in ("hit_pixels", "flowvalid_disagree", "dyn_visible", "mask_mismatch", "photo_pixels"):
            assert sum(getattr(p, key) for p in rep.pairs) == getattr(rep, key)
        assert sum(p.photo_err for p in rep.pairs) == pytest.approx(rep.photo_err)
