"""The report's interactive 3D scatter: a canvas and a little inline JavaScript.

:func:`scatter_payload` turns the particles (and tracks) into the JSON the page embeds:
positions (target frame, mm), diameters, frames, the depth range and the colour table;
at most ``max_points`` particles (a random subset, the same for the same table and
seed, and the count shown says so) and the ``max_tracks`` longest tracks.
:data:`SCATTER_JS` draws them on a ``<canvas id="scatter">`` -- orthographic
projection, back-to-front, colour by depth ``z`` (coolwarm: blue near the camera, red
far, as :mod:`plenoptrack.plots`), disc size by diameter, tracks as polylines coloured
by speed -- and rotates on mouse drag, zooms on the wheel, resets on double-click. The
front view is the camera's (X right with image columns, Y down with rows, Z into the
screen). When it has drawn, the canvas carries ``data-drawn`` (the discs drawn) and
``data-rect`` (its place on the page, CSS px): the browser test reads them.
"""

from __future__ import annotations

import json
import math

import numpy as np
import pandas as pd

__all__ = ["SCATTER_JS", "lut", "payload_json", "scatter_payload"]


def lut(name: str, n: int = 256) -> list[str]:
    """``n`` colours of a matplotlib colour map as ``#rrggbb`` strings."""
    from matplotlib import colormaps

    cmap = colormaps[name]
    out = []
    for r, g, b, _ in cmap(np.linspace(0.0, 1.0, n)):
        out.append(f"#{int(round(r * 255)):02x}{int(round(g * 255)):02x}"
                   f"{int(round(b * 255)):02x}")
    return out


def _col(t: pd.DataFrame, name: str, default: float = math.nan) -> np.ndarray:
    if name not in t.columns:
        return np.full(len(t), default)
    return pd.to_numeric(t[name], errors="coerce").to_numpy(dtype=float)


def _round(v: np.ndarray, decimals: int = 4) -> list:
    return [None if not math.isfinite(x) else round(float(x), decimals) for x in v]


def scatter_payload(particles: pd.DataFrame, tracks: pd.DataFrame | None = None, *,
                    max_points: int = 20000, max_tracks: int = 300,
                    seed: int = 0) -> dict:
    """The scatter's data.

    Parameters
    ----------
    particles : DataFrame
        ``x_mm, y_mm, z_mm`` (target frame), ``diameter_mm``, ``frame``.
    tracks : DataFrame, optional
        ``particle, frame, x_mm, y_mm, z_mm`` and (optional) ``u_mm_s, v_mm_s, w_mm_s``.
    max_points, max_tracks : int
        The most particles and tracks embedded.
    seed : int
        Random state of the subset.

    Returns
    -------
    dict
        JSON-ready: ``x, y, z, d, f`` lists, ``n_total``, ``n_shown``, ``z_range``,
        ``d_range``, ``lut`` (depth colours), ``tracks`` (list of ``x, y, z, s``),
        ``speed_range``, ``tlut`` (speed colours), ``frames`` (the frames present).
    """
    x, y, z = (_col(particles, c) for c in ("x_mm", "y_mm", "z_mm"))
    ok = np.isfinite(x) & np.isfinite(y) & np.isfinite(z)
    idx = np.flatnonzero(ok)
    n_total = len(idx)
    if n_total > max_points:
        rng = np.random.default_rng(seed)
        idx = np.sort(rng.choice(idx, max_points, replace=False))
    d = _col(particles, "diameter_mm")
    f = _col(particles, "frame", 0.0)
    dd = d[idx]
    dfin = dd[np.isfinite(dd)]
    fill = float(np.median(dfin)) if len(dfin) else 0.0
    dd = np.where(np.isfinite(dd), dd, fill)
    zr = [float(z[ok].min()), float(z[ok].max())] if n_total else [0.0, 1.0]
    out = {"n_total": int(n_total), "n_shown": int(len(idx)),
           "x": _round(x[idx]), "y": _round(y[idx]), "z": _round(z[idx]),
           "d": _round(dd), "f": [int(v) for v in f[idx]],
           "z_range": zr,
           "d_range": [float(dd.min()), float(dd.max())] if len(dd) else [0.0, 1.0],
           "frames": sorted({int(v) for v in f[idx]}),
           "lut": lut("coolwarm"), "tlut": lut("plasma"), "tracks": [],
           "speed_range": [0.0, 1.0]}
    if tracks is not None and len(tracks):
        out.update(_tracks_payload(tracks, max_tracks))
    return out


def _tracks_payload(tracks: pd.DataFrame, max_tracks: int) -> dict:
    t = tracks.sort_values(["particle", "frame"], kind="stable")
    vel = all(c in t.columns for c in ("u_mm_s", "v_mm_s", "w_mm_s"))
    sizes = t.groupby("particle").size().sort_values(ascending=False, kind="stable")
    keep = set(sizes.index[:max_tracks])
    items, speeds = [], []
    for pid, g in t[t["particle"].isin(keep)].groupby("particle", sort=True):
        if len(g) < 2:
            continue
        s = (np.sqrt(sum(_col(g, c) ** 2 for c in ("u_mm_s", "v_mm_s", "w_mm_s")))
             if vel else np.full(len(g), math.nan))
        speeds.append(s[np.isfinite(s)])
        items.append({"p": int(pid) if float(pid).is_integer() else str(pid),
                      "x": _round(_col(g, "x_mm")), "y": _round(_col(g, "y_mm")),
                      "z": _round(_col(g, "z_mm")), "s": _round(s, 3)})
    allv = np.concatenate(speeds) if speeds else np.zeros(0)
    sr = [float(allv.min()), float(allv.max())] if len(allv) else [0.0, 1.0]
    return {"tracks": items, "speed_range": sr}


def payload_json(payload: dict) -> str:
    """The payload as JSON safe inside a ``<script>`` element."""
    return json.dumps(payload, separators=(",", ":"), allow_nan=False).replace("</", "<\\/")


SCATTER_JS = r"""
(function () {
  const D = JSON.parse(document.getElementById('scatter-data').textContent);
  const cv = document.getElementById('scatter');
  const ctx = cv.getContext('2d');
  const dpr = window.devicePixelRatio || 1;
  const CW = cv.clientWidth || 900, CH = cv.clientHeight || 560;
  cv.width = Math.round(CW * dpr); cv.height = Math.round(CH * dpr);
  ctx.scale(dpr, dpr);
  const N = D.x.length;
  const lo = [Infinity, Infinity, Infinity], hi = [-Infinity, -Infinity, -Infinity];
  function grow(x, y, z) {
    const p = [x, y, z];
    for (let k = 0; k < 3; k++) {
      if (p[k] === null) continue;
      if (p[k] < lo[k]) lo[k] = p[k];
      if (p[k] > hi[k]) hi[k] = p[k];
    }
  }
  for (let i = 0; i < N; i++) grow(D.x[i], D.y[i], D.z[i]);
  for (const t of D.tracks) for (let i = 0; i < t.x.length; i++) grow(t.x[i], t.y[i], t.z[i]);
  for (let k = 0; k < 3; k++) {
    if (!isFinite(lo[k])) { lo[k] = -1; hi[k] = 1; }
    if (hi[k] - lo[k] < 1e-9) { lo[k] -= 0.5; hi[k] += 0.5; }
  }
  const c = [0, 1, 2].map(k => 0.5 * (lo[k] + hi[k]));
  const span = Math.max(hi[0] - lo[0], hi[1] - lo[1], hi[2] - lo[2]);
  const V0 = {yaw: -0.55, pitch: 0.35, zoom: 1.0};
  let view = Object.assign({}, V0);
  let frame = -1, showTracks = true;
  function project(x, y, z) {
    const X = (x - c[0]) / span, Y = (y - c[1]) / span, Z = (z - c[2]) / span;
    const cy = Math.cos(view.yaw), sy = Math.sin(view.yaw);
    const cp = Math.cos(view.pitch), sp = Math.sin(view.pitch);
    const x1 = X * cy + Z * sy, z1 = -X * sy + Z * cy;
    const y2 = Y * cp - z1 * sp, z2 = Y * sp + z1 * cp;
    const s = 0.72 * Math.min(CW - 90, CH) * view.zoom;
    return [0.5 * (CW - 90) + x1 * s, 0.5 * CH + y2 * s, z2];
  }
  function colour(table, v, r) {
    const t = (r[1] > r[0]) ? (v - r[0]) / (r[1] - r[0]) : 0.5;
    const k = Math.max(0, Math.min(table.length - 1, Math.round(t * (table.length - 1))));
    return table[k];
  }
  function radius(d) {
    const r = D.d_range, t = (r[1] > r[0]) ? (d - r[0]) / (r[1] - r[0]) : 0.5;
    return (1.8 + 5.0 * t) * Math.sqrt(view.zoom);
  }
  function line(a, b, style) {
    ctx.strokeStyle = style; ctx.beginPath(); ctx.moveTo(a[0], a[1]); ctx.lineTo(b[0], b[1]);
    ctx.stroke();
  }
  function box() {
    ctx.lineWidth = 1;
    const corners = [];
    for (let i = 0; i < 8; i++) {
      corners.push(project(i & 1 ? hi[0] : lo[0], i & 2 ? hi[1] : lo[1], i & 4 ? hi[2] : lo[2]));
    }
    for (let i = 0; i < 8; i++) for (const b of [1, 2, 4]) {
      if (!(i & b)) line(corners[i], corners[i | b], '#c8c8c8');
    }
    ctx.fillStyle = '#333'; ctx.font = '12px sans-serif';
    const o = corners[0];
    const ax = [[corners[1], 'X ' + lo[0].toFixed(1) + '..' + hi[0].toFixed(1) + ' mm'],
                [corners[2], 'Y ' + lo[1].toFixed(1) + '..' + hi[1].toFixed(1) + ' mm'],
                [corners[4], 'Z ' + lo[2].toFixed(1) + '..' + hi[2].toFixed(1) + ' mm']];
    const cols = ['#b03030', '#308030', '#3050b0'];
    ax.forEach((a, k) => {
      ctx.lineWidth = 2; line(o, a[0], cols[k]); ctx.lineWidth = 1;
      ctx.fillStyle = cols[k]; ctx.fillText(a[1], a[0][0] + 4, a[0][1] - 4);
    });
  }
  function colourbar() {
    const x0 = CW - 60, y0 = 30, h = CH - 80;
    for (let i = 0; i < h; i++) {
      ctx.fillStyle = D.lut[Math.round((1 - i / h) * (D.lut.length - 1))];
      ctx.fillRect(x0, y0 + i, 16, 1.5);
    }
    ctx.fillStyle = '#333'; ctx.font = '11px sans-serif';
    ctx.fillText('z, mm', x0 - 6, y0 - 10);
    ctx.fillText(D.z_range[1].toFixed(2), x0 + 20, y0 + 8);
    ctx.fillText(D.z_range[0].toFixed(2), x0 + 20, y0 + h);
  }
  function draw() {
    ctx.setTransform(dpr, 0, 0, dpr, 0, 0);
    ctx.fillStyle = '#ffffff'; ctx.fillRect(0, 0, CW, CH);
    box();
    const order = [], P = new Array(N);
    for (let i = 0; i < N; i++) {
      if (frame >= 0 && D.f[i] !== frame) continue;
      P[i] = project(D.x[i], D.y[i], D.z[i]); order.push(i);
    }
    order.sort((a, b) => P[b][2] - P[a][2]);
    ctx.lineWidth = 0.5; ctx.strokeStyle = 'rgba(0,0,0,0.45)';
    for (const i of order) {
      const p = P[i];
      ctx.fillStyle = colour(D.lut, D.z[i], D.z_range);
      ctx.beginPath(); ctx.arc(p[0], p[1], radius(D.d[i]), 0, 2 * Math.PI); ctx.fill();
      ctx.stroke();
    }
    if (showTracks) {
      ctx.lineWidth = 1.5;
      for (const t of D.tracks) {
        let prev = null;
        for (let i = 0; i < t.x.length; i++) {
          const q = project(t.x[i], t.y[i], t.z[i]);
          if (prev) line(prev, q, t.s[i] === null ? '#555' : colour(D.tlut, t.s[i], D.speed_range));
          prev = q;
        }
      }
    }
    colourbar();
    cv.dataset.drawn = String(order.length);
    const r = cv.getBoundingClientRect();
    cv.dataset.rect = JSON.stringify({left: r.left + window.scrollX, top: r.top + window.scrollY,
                                      width: r.width, height: r.height});
    const info = document.getElementById('scatter-info');
    if (info) info.textContent = order.length + ' particles drawn' +
        (frame >= 0 ? ' (frame ' + frame + ')' : '') +
        (D.n_shown < D.n_total ? ' of a random ' + D.n_shown + ' of ' + D.n_total : '');
  }
  let drag = null;
  cv.addEventListener('mousedown', e => { drag = [e.clientX, e.clientY]; });
  window.addEventListener('mouseup', () => { drag = null; });
  window.addEventListener('mousemove', e => {
    if (!drag) return;
    view.yaw += 0.01 * (e.clientX - drag[0]);
    view.pitch = Math.max(-1.57, Math.min(1.57, view.pitch + 0.01 * (e.clientY - drag[1])));
    drag = [e.clientX, e.clientY]; draw();
  });
  cv.addEventListener('wheel', e => { e.preventDefault();
    view.zoom = Math.max(0.2, Math.min(20, view.zoom * Math.exp(-0.0015 * e.deltaY))); draw(); },
    {passive: false});
  cv.addEventListener('dblclick', () => { view = Object.assign({}, V0); draw(); });
  const views = {front: [0, 0], top: [0, -1.5707], side: [1.5707, 0], reset: [V0.yaw, V0.pitch]};
  document.querySelectorAll('[data-view]').forEach(b => b.addEventListener('click', () => {
    const v = views[b.dataset.view]; view.yaw = v[0]; view.pitch = v[1];
    if (b.dataset.view === 'reset') view.zoom = 1; draw(); }));
  const fsel = document.getElementById('scatter-frame');
  if (fsel) fsel.addEventListener('input', () => {
    const k = parseInt(fsel.value, 10);
    frame = k < 0 ? -1 : D.frames[k];
    document.getElementById('scatter-frame-label').textContent =
        frame < 0 ? 'all frames' : 'frame ' + frame;
    draw(); });
  const tsel = document.getElementById('scatter-tracks');
  if (tsel) tsel.addEventListener('change', () => { showTracks = tsel.checked; draw(); });
  draw();
})();
"""
