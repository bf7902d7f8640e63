"""The batch report (``plenoptrack report``, issue 14): one self-contained HTML page that
shows the data, checked on a batch folder with known contents and rendered in headless
Chromium (Debian's ``chromium``; the browser tests skip where it is absent)."""

from __future__ import annotations

import json
import re
import shutil
import subprocess
from pathlib import Path

import numpy as np
import pandas as pd
import pytest
from _cli import fails, ok

from plenoptrack.batch import read_particles
from plenoptrack.batch.frames import frames_digest
from plenoptrack.batch.manifest import build_manifest, record_run
from plenoptrack.batch.parts import (
    FAILURES,
    FRAME_STATS,
    PARTS,
    PartMeta,
    failures_table,
    stats_table,
    write_part,
)
from plenoptrack.io import write_table
from plenoptrack.locate import LocateParams
from plenoptrack.report import render_report, write_report
from plenoptrack.report.data import load_report_data

N_FRAMES, FAILED, CHUNK = 6, 4, 2
CHROMIUM = shutil.which("chromium") or shutil.which("chromium-browser")


def _particles(k: int, rng) -> pd.DataFrame:
    n = 20 + 3 * k  # frame k has 20 + 3 k particles
    return pd.DataFrame({"frame": k, "file": f"f_{k}.tif",
                         "x_mm": rng.uniform(-8, 8, n), "y_mm": rng.uniform(-5, 5, n),
                         "z_mm": rng.uniform(-6, 6, n), "diameter_mm": rng.uniform(0.4, 1, n),
                         "confidence": rng.uniform(10, 90, n), "n_views": 40})


def make_outdir(d: Path, with_tracks: bool = True) -> dict:
    """A batch folder written by the batch's own writers, with known contents."""
    rng = np.random.default_rng(5)
    for name in ("mla.json", "cal.json"):
        (d / name).write_text("{}")
    frames = pd.DataFrame({"frame": range(N_FRAMES),
                           "file": [f"f_{k}.tif" for k in range(N_FRAMES)]})
    man = build_manifest(frames_source={"kind": "folder", "source": str(d)},
                         n_frames=N_FRAMES, frames_sha256=frames_digest(frames),
                         files={"mla": d / "mla.json", "calibration": d / "cal.json",
                                "camera": None, "background": None, "dark": None},
                         method="perspective", params=LocateParams(),
                         optics={"focal_length_mm": 105.0}, chunk=CHUNK)
    out = d / "out"
    out.mkdir()
    (out / PARTS).mkdir()
    record_run(out, man, {"id": "r1", "status": "complete", "workers": 2})
    tables, metas = [], []
    for c in range(N_FRAMES // CHUNK):
        ks = [c * CHUNK + i for i in range(CHUNK)]
        t = [_particles(k, rng) for k in ks if k != FAILED]
        stats = [{"frame": k, "file": f"f_{k}.tif", "n_particles": 20 + 3 * k,
                  "n_images": 900, "t_read_s": 0.01, "t_views_s": 0.1, "t_locate_s": 0.5,
                  "t_s": 0.61 + 0.01 * k, "cpu_s": 0.6, "worker": "w1", "warning": ""}
                 for k in ks if k != FAILED]
        fails_ = [{"frame": k, "file": f"f_{k}.tif", "error": "cannot read image "
                   "(truncated or corrupt?): bad <tiff> & more"} for k in ks if k == FAILED]
        meta = PartMeta(index=c, frames=ks, rows=0, stats=stats, failures=fails_,
                        identity=man["identity"], worker="w1")
        write_part(out, pd.concat(t, ignore_index=True), meta)
        tables += t
        metas.append(meta)
    write_table(out / FRAME_STATS, stats_table(metas))
    write_table(out / FAILURES, failures_table(metas))
    particles = pd.concat(tables, ignore_index=True)
    tracks = None
    if with_tracks:  # 5 straight tracks of 4 frames at known velocities
        rows = []
        for p in range(5):
            for k in range(4):
                rows.append({"particle": p, "frame": k, "t_s": k * 1e-3,
                             "x_mm": p + 0.1 * k, "y_mm": 0.0, "z_mm": -p + 0.0,
                             "u_mm_s": 100.0, "v_mm_s": 0.0, "w_mm_s": 10.0 * p})
        tracks = pd.DataFrame(rows)
        tracks.to_csv(out / "tracks.csv", index=False)
    return {"out": out, "particles": particles, "tracks": tracks}


@pytest.fixture(scope="module")
def folder(tmp_path_factory):
    return make_outdir(tmp_path_factory.mktemp("report"))


@pytest.fixture(scope="module")
def page(folder, tmp_path_factory):
    path = tmp_path_factory.mktemp("page") / "report.html"
    write_report(folder["out"], path)
    return path


def _payload(text: str) -> dict:
    m = re.search(r'<script type="application/json" id="scatter-data">(.*?)</script>', text,
                  re.S)
    return json.loads(m.group(1))


def test_the_page_is_self_contained_and_holds_the_data(folder, page):
    text = page.read_text()
    p = folder["particles"]
    n = len(p)
    assert n == sum(20 + 3 * k for k in range(N_FRAMES) if k != FAILED)
    # no network: no external script, style, image or frame
    assert not re.search(r'<(script|link|img|iframe)[^>]+(src|href)="(https?:)?//', text)
    assert "<canvas" in text and "<style>" in text
    assert f'<b>{n}</b><span>particles</span>' in text
    assert f"{n} particles in {N_FRAMES - 1} of {N_FRAMES} frames" in text
    # the failure, escaped, in its table; the parameters and inputs of the manifest
    assert "bad &lt;tiff&gt; &amp; more" in text and "f_4.tif" in text
    assert "<th>min_views</th><td>10</td>" in text and "sha256" in text
    pay = _payload(text)
    assert pay["n_total"] == pay["n_shown"] == n
    np.testing.assert_allclose(pay["x"], p["x_mm"].round(4), atol=1e-9)
    np.testing.assert_allclose(pay["z_range"], [p["z_mm"].min(), p["z_mm"].max()])
    assert pay["frames"] == [k for k in range(N_FRAMES) if k != FAILED]
    # the tracks: 5 polylines with their speeds, and the section
    assert len(pay["tracks"]) == 5 and "Tracks and velocities" in text
    np.testing.assert_allclose(pay["tracks"][3]["s"], [np.hypot(100, 30)] * 4, atol=1e-3)
    assert text.count("data:image/png;base64,") == 3  # histograms, per frame, tracks


def test_subset_of_a_large_field_is_said(folder):
    data = load_report_data(folder["out"])
    text = render_report(data, max_points=50)
    pay = _payload(text)
    assert pay["n_shown"] == 50 and pay["n_total"] == len(folder["particles"])
    assert f"A random 50 of the {len(folder['particles'])} particles are drawn" in text
    assert len(set(zip(pay["x"], pay["y"], strict=True))) == 50  # a subset, no repeats
    got = set(zip(pay["x"], pay["y"], strict=True))
    allp = set(zip(folder["particles"]["x_mm"].round(4), folder["particles"]["y_mm"].round(4),
                   strict=True))
    assert got <= allp


def test_command_line(folder, tmp_path, capsys):
    out = tmp_path / "r.html"
    assert "report of" in ok(capsys, "report", folder["out"], "-o", out)
    assert out.read_text().startswith("<!DOCTYPE html>")
    fails(capsys, "report", tmp_path / "none", "-o", out, match="no such folder")
    bad = tmp_path / "t.csv"
    pd.DataFrame({"particle": [0], "x_mm": [1.0]}).to_csv(bad, index=False)
    fails(capsys, "report", folder["out"], "-o", out, "--tracks", bad,
          match="missing frame, y_mm, z_mm")
    fails(capsys, "report", tmp_path, "-o", out, match="no manifest.json")
    assert read_particles(folder["out"]).shape[0] == len(folder["particles"])


def _chromium(*args: str, tmp: Path) -> subprocess.CompletedProcess:
    return subprocess.run([CHROMIUM, "--headless", "--no-sandbox", "--disable-gpu",
                           "--hide-scrollbars", f"--user-data-dir={tmp / 'profile'}",
                           "--virtual-time-budget=5000", *args],
                          capture_output=True, text=True, timeout=120)


def _render(page: Path, tmp: Path) -> tuple[dict, np.ndarray, str]:
    """``data-*`` of the drawn canvas, the canvas region of a screenshot, the DOM."""
    from PIL import Image

    r = _chromium("--dump-dom", page.as_uri(), tmp=tmp)
    assert r.returncode == 0, r.stderr[-2000:]
    m = re.search(r'<canvas id="scatter"[^>]*>', r.stdout)
    assert m, r.stdout[:2000]
    attrs = dict(re.findall(r'data-(\w+)="([^"]*)"', m.group(0)))
    rect = json.loads(attrs["rect"].replace("&quot;", '"'))
    shot = tmp / f"{page.stem}.png"
    r2 = _chromium("--window-size=1280,1100", f"--screenshot={shot}", page.as_uri(), tmp=tmp)
    assert shot.exists(), r2.stderr[-2000:]
    img = np.asarray(Image.open(shot).convert("RGB")).astype(int)
    x0, y0 = int(rect["left"]), int(rect["top"])
    # the plot area: inside the border, left of the colour bar
    crop = img[y0 + 2:y0 + int(rect["height"]) - 2, x0 + 2:x0 + int(rect["width"]) - 95]
    assert crop.shape[0] > 300 and crop.shape[1] > 500, (rect, img.shape)
    return attrs, crop, r.stdout


def _coloured(crop: np.ndarray) -> int:
    return int((np.abs(crop[..., 0] - crop[..., 2]) > 60).sum())


@pytest.mark.skipif(CHROMIUM is None, reason="chromium is not installed (Debian: apt-get "
                    "install chromium)")
def test_the_page_renders_the_data_in_a_browser(folder, page, tmp_path):
    from dataclasses import replace

    n = len(folder["particles"])
    attrs, crop, dom = _render(page, tmp_path)
    assert int(attrs["drawn"]) == n  # the script ran and drew every particle
    assert f"{n} particles drawn" in dom and f"{n} particles in" in dom
    # the same page without particles or tracks: the canvas shows only the box and axes
    data = load_report_data(folder["out"])
    empty = tmp_path / "empty.html"
    empty.write_text(render_report(replace(data, particles=data.particles.iloc[:0],
                                           tracks=None)))
    attrs0, crop0, _ = _render(empty, tmp_path)
    assert int(attrs0["drawn"]) == 0
    # not blank: the discs add thousands of coloured pixels, both ends of the colour map
    assert _coloured(crop) > _coloured(crop0) + 2000, (_coloured(crop), _coloured(crop0))
    r_, b_ = crop[..., 0], crop[..., 2]
    r0, b0 = crop0[..., 0], crop0[..., 2]
    for sel, sel0 in (((r_ > 150) & (b_ < 110), (r0 > 150) & (b0 < 110)),
                      ((b_ > 150) & (r_ < 120), (b0 > 150) & (r0 < 120))):
        assert sel.sum() > sel0.sum() + 200, (sel.sum(), sel0.sum())
