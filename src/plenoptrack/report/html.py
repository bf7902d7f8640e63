"""The batch report: one self-contained HTML file.

:func:`write_report` reads a batch output folder (:func:`~plenoptrack.report.data.
load_report_data`) and writes one HTML page that needs no network: inline CSS, inline
JavaScript (the 3D scatter, :mod:`plenoptrack.report.scatter`), figures as base64 PNGs
(:mod:`plenoptrack.report.figures`). Sections: the summary (frames, particles,
failures, tracks), the interactive 3D scatter, the depth / diameter / confidence
histograms, per-frame counts and seconds, the failures, tracks and velocities (when a
tracks table is there), and the run: method, every parameter, the inputs with size and
SHA-256, the runs and package versions from the manifest.
"""

from __future__ import annotations

import html
import os
from datetime import UTC, datetime
from pathlib import Path

import numpy as np
import pandas as pd

from plenoptrack.report.data import ReportData, load_report_data
from plenoptrack.report.figures import distributions, per_frame, track_figures
from plenoptrack.report.scatter import SCATTER_JS, payload_json, scatter_payload

__all__ = ["MAX_TABLE_ROWS", "render_report", "write_report"]

#: Most rows of a table written into the page (per-frame table, failures).
MAX_TABLE_ROWS = 500

_CSS = """
body{font-family:system-ui,-apple-system,Segoe UI,Helvetica,Arial,sans-serif;margin:0;
color:#222;background:#f4f5f7}
header{background:#24364b;color:#fff;padding:14px 24px}
header h1{margin:0;font-size:20px}header p{margin:4px 0 0;font-size:13px;opacity:.85}
main{padding:8px 24px 40px;max-width:1180px}
section{background:#fff;border-radius:6px;padding:12px 18px;margin:14px 0;
box-shadow:0 1px 2px rgba(0,0,0,.08)}
h2{font-size:16px;margin:4px 0 10px}
.cards{display:flex;flex-wrap:wrap;gap:10px}
.card{background:#eef2f7;border-radius:6px;padding:8px 14px;min-width:120px}
.card b{display:block;font-size:20px}.card span{font-size:12px;color:#555}
table{border-collapse:collapse;font-size:12px;margin:6px 0}
td,th{border-bottom:1px solid #e2e2e2;padding:3px 8px;text-align:left;vertical-align:top}
th{background:#f0f0f0}td.num{text-align:right;font-variant-numeric:tabular-nums}
canvas{border:1px solid #ddd;width:900px;height:560px;cursor:grab;display:block}
.controls{font-size:13px;margin:6px 0}.controls button{margin-right:4px}
img{max-width:100%}.note{font-size:12px;color:#666}
.err{color:#a02020}code{font-size:12px}
"""


def _e(v) -> str:
    return html.escape("" if v is None else str(v))


def _num(v) -> str:
    if isinstance(v, float | np.floating):
        return "" if not np.isfinite(v) else f"{v:.4g}"
    return _e(v)


def _table(df: pd.DataFrame, max_rows: int = MAX_TABLE_ROWS) -> str:
    """An HTML table of ``df`` (the first ``max_rows`` rows, with a note)."""
    head = "".join(f"<th>{_e(c)}</th>" for c in df.columns)
    rows = []
    for rec in df.head(max_rows).itertuples(index=False):
        cells = "".join(f'<td class="num">{_num(v)}</td>' if isinstance(
            v, int | float | np.integer | np.floating) else f"<td>{_e(v)}</td>"
            for v in rec)
        rows.append(f"<tr>{cells}</tr>")
    more = (f'<p class="note">first {max_rows} of {len(df)} rows shown (all in the '
            f'folder\'s CSV files)</p>' if len(df) > max_rows else "")
    return f"<table><tr>{head}</tr>{''.join(rows)}</table>{more}"


def _kv(items) -> str:
    return "<table>" + "".join(f"<tr><th>{_e(k)}</th><td>{_e(v)}</td></tr>"
                               for k, v in items) + "</table>"


def _img(uri: str | None, alt: str) -> str:
    return f'<img alt="{_e(alt)}" src="{uri}">' if uri else '<p class="note">no data</p>'


def _card(value, label: str, ident: str) -> str:
    return f'<div class="card" id="{ident}"><b>{_e(value)}</b><span>{_e(label)}</span></div>'


def _summary(d: ReportData) -> str:
    p, s = d.particles, d.stats
    cards = [_card(d.n_frames, "frames in the list", "n-frames"),
             _card(len(s), "frames located", "n-located"),
             _card(len(d.failures), "frames failed", "n-failed"),
             _card(len(p), "particles", "n-particles")]
    if len(s):
        cards.append(_card(f"{np.median(s['n_particles']):.0f}", "particles per frame "
                           "(median)", "per-frame"))
        cards.append(_card(f"{np.median(s['t_s']):.2f} s", "per frame and worker (median)",
                           "t-frame"))
    if d.tracks is not None:
        cards.append(_card(d.tracks["particle"].nunique(), "tracks", "n-tracks"))
    runs = d.manifest.get("runs", [])
    last = runs[-1] if runs else {}
    text = (f"<p>{len(p)} particles in {len(s)} of {d.n_frames} frames; "
            f"{len(d.failures)} frames failed. Last run: {_e(last.get('status', '?'))}"
            f" ({_e(last.get('finished', last.get('started', '')))}).</p>")
    return f'<section id="summary"><h2>Summary</h2><div class="cards">{"".join(cards)}' \
           f"</div>{text}</section>"


def _scatter(d: ReportData, max_points: int) -> str:
    pay = scatter_payload(d.particles, d.tracks, max_points=max_points)
    nf = len(pay["frames"])
    tracks = ('<label><input type="checkbox" id="scatter-tracks" checked> tracks '
              f'({len(pay["tracks"])} drawn, coloured by speed)</label>'
              if pay["tracks"] else "")
    sub = (f" A random {pay['n_shown']} of the {pay['n_total']} particles are drawn."
           if pay["n_shown"] < pay["n_total"] else "")
    return (
        '<section id="scatter-section"><h2>Particles in 3D</h2>'
        '<div class="controls"><button data-view="front">front (X-Y)</button>'
        '<button data-view="top">top (X-Z)</button><button data-view="side">side (Z-Y)'
        '</button><button data-view="reset">reset</button> &nbsp; '
        f'<input type="range" id="scatter-frame" min="-1" max="{nf - 1}" value="-1"> '
        f'<span id="scatter-frame-label">all frames</span> &nbsp; {tracks}</div>'
        '<canvas id="scatter" width="900" height="560"></canvas>'
        '<p class="note"><span id="scatter-info"></span>. Target frame, mm; colour: depth '
        'z (blue near the camera, red far); disc size: diameter. Drag to rotate, wheel to '
        f'zoom, double-click to reset; the slider shows one frame.{sub}</p>'
        f'<script type="application/json" id="scatter-data">{payload_json(pay)}</script>'
        f"<script>{SCATTER_JS}</script></section>")


def _distributions(d: ReportData) -> str:
    p = d.particles
    rows = []
    for col in ("z_mm", "diameter_mm", "confidence"):
        if col in p.columns and len(p):
            v = pd.to_numeric(p[col], errors="coerce").dropna()
            if len(v):
                q = np.percentile(v, [5, 50, 95])
                rows.append([col, len(v), v.mean(), v.std(), q[0], q[1], q[2]])
    tab = _table(pd.DataFrame(rows, columns=["column", "n", "mean", "std", "p5", "median",
                                             "p95"])) if rows else ""
    return ('<section id="distributions"><h2>Depth, diameter and confidence</h2>'
            f'{_img(distributions(p), "histograms")}{tab}</section>')


def _per_frame(d: ReportData) -> str:
    s = d.stats
    if not len(s):
        return '<section id="frames"><h2>Per frame</h2><p>no frame located</p></section>'
    cols = ["frame", "file", "n_particles", "n_images", "t_read_s", "t_views_s",
            "t_locate_s", "t_s", "cpu_s", "worker", "warning"]
    txt = (f"<p>{len(s)} frames located; seconds per frame: median {s['t_s'].median():.3g}, "
           f"95th percentile {s['t_s'].quantile(0.95):.3g}, sum {s['t_s'].sum():.4g} "
           f"(worker time).</p>")
    return (f'<section id="frames"><h2>Per frame</h2>{txt}'
            f'{_img(per_frame(s), "per-frame counts and seconds")}'
            f'{_table(s[[c for c in cols if c in s.columns]])}</section>')


def _failures(d: ReportData) -> str:
    f = d.failures
    body = ("<p>none: every frame was located.</p>" if not len(f) else
            f'<p class="err">{len(f)} frames could not be processed (failures.csv); '
            f'the other frames are not affected.</p>{_table(f)}')
    return f'<section id="failures"><h2>Failures</h2>{body}</section>'


def _tracks(d: ReportData) -> str:
    t = d.tracks
    if t is None:
        return ""
    n = t["particle"].nunique()
    lengths = t.groupby("particle")["frame"].count()
    items = [("tracks table", d.tracks_path), ("tracks", n), ("rows", len(t)),
             ("mean length, frames", f"{lengths.mean():.3g}" if n else "")]
    if all(c in t.columns for c in ("u_mm_s", "v_mm_s", "w_mm_s")):
        v = t[["u_mm_s", "v_mm_s", "w_mm_s"]].apply(pd.to_numeric, errors="coerce")
        sp = np.sqrt((v ** 2).sum(axis=1, min_count=3)).dropna()
        if len(sp):
            items += [("median speed, mm/s", f"{sp.median():.4g}"),
                      ("mean velocity (u, v, w), mm/s",
                       ", ".join(f"{x:.4g}" for x in v.mean().to_numpy()))]
    return (f'<section id="tracks"><h2>Tracks and velocities</h2>{_kv(items)}'
            f'{_img(track_figures(t), "track lengths and velocities")}</section>')


def _run(d: ReportData) -> str:
    m = d.manifest
    fr = m.get("frames", {})
    items = [("method", m.get("method")), ("chunk (frames per part)", m.get("chunk")),
             ("frames", f"{fr.get('count')} from {fr.get('kind')} {fr.get('source')}"),
             ("identity", m.get("identity")), ("created", m.get("created"))]
    if m.get("optics"):
        items += [(f"optics: {k}", v) for k, v in m["optics"].items()]
    params = _kv((k, v) for k, v in m.get("params", {}).items())
    inputs = pd.DataFrame([{"role": r, "path": (v or {}).get("path", "-"),
                            "bytes": (v or {}).get("size", ""),
                            "sha256": (v or {}).get("sha256", "")}
                           for r, v in m.get("inputs", {}).items()])
    runs = pd.DataFrame([{k: r.get(k) for k in ("id", "started", "finished", "status",
                                                 "scheduler", "workers", "frames_this_run",
                                                 "frames_failed_this_run", "t_process_s",
                                                 "peak_rss_mb")}
                         for r in m.get("runs", [])])
    versions = m.get("runs", [{}])[-1].get("versions", {}) if m.get("runs") else {}
    return (f'<section id="run"><h2>Run</h2>{_kv(items)}<h2>Parameters</h2>{params}'
            f'<h2>Inputs</h2>{_table(inputs)}<h2>Runs</h2>{_table(runs)}'
            f'<h2>Package versions (last run)</h2>{_kv(versions.items())}</section>')


def render_report(data: ReportData, *, max_points: int = 20000) -> str:
    """The report page of ``data`` as one HTML string (no external resource)."""
    when = datetime.now(UTC).isoformat(timespec="seconds")
    title = f"plenoptrack batch report: {data.outdir.name or data.outdir}"
    body = "".join([_summary(data), _scatter(data, max_points), _distributions(data),
                    _per_frame(data), _failures(data), _tracks(data), _run(data)])
    return (f'<!DOCTYPE html><html lang="en"><head><meta charset="utf-8">'
            f'<meta name="viewport" content="width=device-width, initial-scale=1">'
            f"<title>{_e(title)}</title><style>{_CSS}</style></head><body>"
            f"<header><h1>{_e(title)}</h1><p>{_e(data.outdir.resolve())} &middot; "
            f"written {when}</p></header><main>{body}</main></body></html>\n")


def write_report(outdir: str | os.PathLike, out: str | os.PathLike, *,
                 tracks: str | os.PathLike | None = None, max_points: int = 20000) -> Path:
    """Write the HTML report of a batch output folder, atomically.

    Parameters
    ----------
    outdir : path
        A batch output folder (``plenoptrack batch``).
    out : path
        The HTML file.
    tracks : path, optional
        A tracks table (default: ``tracks.parquet`` / ``tracks.csv`` in ``outdir``).
    max_points : int
        The most particles drawn in the 3D scatter (a random subset beyond).

    Returns
    -------
    Path
        ``out``.

    Raises
    ------
    PlenoptrackError
        Not a batch folder, a damaged part, a bad tracks table.

    Examples
    --------
    >>> from plenoptrack.report import write_report  # doctest: +SKIP
    >>> write_report("run1", "run1/report.html")
    """
    from plenoptrack.io import atomic_path

    page = render_report(load_report_data(outdir, tracks), max_points=max_points)
    out = Path(out)
    with atomic_path(out) as tmp:
        tmp.write_text(page, encoding="utf-8")
    return out
