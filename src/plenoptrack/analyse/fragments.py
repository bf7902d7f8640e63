"""Fragment-field views (Hall (2019) Chapter VIII.B, Fig. 95).

:func:`fragment_outlines` projects every located fragment into the centre perspective
view through the calibration: its centre ``model.project(xyz, (0, 0))`` mapped to view
pixels (``Views.pixel_of_st``), and its outline, the in-plane ellipse of the measured
``major_mm, minor_mm, orientation_deg`` (a circle of ``diameter_mm`` when the axes are
unknown), mapped through the local Jacobian ``d(s, t) / d(X, Y)`` of the model (the
image of an ellipse under that linear map: exact for any tilt or distortion to first
order). :func:`plot_fragments` draws Fig. 95: the centre view overlaid with the outlines
coloured by depth ``z`` (blue near the camera, red far), and top-down (X-Z), isometric and
side (Z-Y) scatter plots whose marker size and grey level are proportional to the
fragment's in-plane area.

References
----------
.. [1] E. M. Hall, Development and uncertainty characterization of 3D particle location
   from refocused and perspective shifted plenoptic images, PhD dissertation, Auburn
   University, 2019.
"""

from __future__ import annotations

import math
import os
from pathlib import Path

import numpy as np
import pandas as pd

from plenoptrack.errors import PlenoptrackError

__all__ = ["OUTLINE_COLUMNS", "fragment_outlines", "plot_fragments"]

#: columns of :func:`fragment_outlines`
OUTLINE_COLUMNS = ["x_mm", "y_mm", "z_mm", "area_mm2", "col_px", "row_px", "width_px",
                   "height_px", "angle_deg", "in_view"]

CMAP = "coolwarm"  # depth: blue near the camera (small z), red far (Hall (2019) Fig. 95)


def _table(particles: pd.DataFrame) -> pd.DataFrame:
    if not isinstance(particles, pd.DataFrame):
        raise PlenoptrackError("particles must be a table (DataFrame) with x_mm, y_mm, z_mm")
    missing = [c for c in ("x_mm", "y_mm", "z_mm") if c not in particles.columns]
    if missing:
        raise PlenoptrackError(f"particle table lacks column(s) {missing}")
    cols = ["x_mm", "y_mm", "z_mm", "diameter_mm", "area_mm2", "major_mm", "minor_mm",
            "orientation_deg"]
    t = particles.reindex(columns=cols).apply(pd.to_numeric, errors="coerce").astype(float)
    t = t[np.isfinite(t[["x_mm", "y_mm", "z_mm"]].to_numpy()).all(axis=1)]
    area = t["area_mm2"].to_numpy()
    alt = np.where(np.isfinite(t["diameter_mm"]), math.pi / 4 * t["diameter_mm"] ** 2,
                   math.pi / 4 * t["major_mm"] * t["minor_mm"])
    t["area_mm2"] = np.where(np.isfinite(area), area, alt)
    return t.reset_index(drop=True)


def fragment_outlines(particles: pd.DataFrame, views, model) -> pd.DataFrame:
    """Fragments' outlines in the centre perspective view (view pixels).

    Parameters
    ----------
    particles : DataFrame
        ``x_mm, y_mm, z_mm`` (target frame of ``model``) and, where known,
        ``major_mm, minor_mm, orientation_deg`` (degrees from +X towards +Y),
        ``diameter_mm``, ``area_mm2`` (as ``plenoptrack locate`` writes). Rows with a
        non-finite position are left out.
    views : Views
        The frame's perspective views (their geometry maps ``(s, t)`` to view pixels).
    model : LightFieldModel
        The calibration (``CalibrationFile.model``).

    Returns
    -------
    DataFrame
        :data:`OUTLINE_COLUMNS`: the position, the in-plane area (``area_mm2``, else
        ``pi d^2 / 4``, else ``pi major minor / 4``), the centre ``col_px, row_px``, the
        full axes ``width_px, height_px`` and the angle ``angle_deg`` (from +column
        towards +row, as ``matplotlib.patches.Ellipse`` takes it on an image) of the
        outline, NaN without a size, and ``in_view`` (the centre lies on the view).
    """
    t = _table(particles)
    out = pd.DataFrame({c: t[c] for c in ("x_mm", "y_mm", "z_mm", "area_mm2")})
    n = len(t)
    if n == 0:
        for c in OUTLINE_COLUMNS[4:]:
            out[c] = np.zeros(0, dtype=bool if c == "in_view" else float)
        return out
    xyz = t[["x_mm", "y_mm", "z_mm"]].to_numpy()
    centre = np.zeros((1, 2))
    st = model.project(xyz, centre)
    row, col = views.pixel_of_st(st[:, 0], st[:, 1])
    jac = model.jacobian(xyz, centre)[:, :, :2] / views.step_mm  # view px per mm (X, Y)
    major = t["major_mm"].to_numpy()
    minor = t["minor_mm"].to_numpy()
    ang = np.radians(np.nan_to_num(t["orientation_deg"].to_numpy()))
    circle = ~(np.isfinite(major) & np.isfinite(minor))
    major = np.where(circle, t["diameter_mm"].to_numpy(), major)
    minor = np.where(circle, t["diameter_mm"].to_numpy(), minor)
    ang = np.where(circle, 0.0, ang)
    # semi-axis vectors of the object-space ellipse as columns, mapped by the Jacobian
    axes = np.empty((n, 2, 2))
    axes[:, 0, 0], axes[:, 1, 0] = 0.5 * major * np.cos(ang), 0.5 * major * np.sin(ang)
    axes[:, 0, 1], axes[:, 1, 1] = -0.5 * minor * np.sin(ang), 0.5 * minor * np.cos(ang)
    img = jac @ np.nan_to_num(axes)  # rows: (s, t) ~ (col, row)
    u, sv, _ = np.linalg.svd(img)
    size = np.isfinite(major) & np.isfinite(minor)
    out["col_px"] = col
    out["row_px"] = row
    out["width_px"] = np.where(size, 2.0 * sv[:, 0], np.nan)
    out["height_px"] = np.where(size, 2.0 * sv[:, 1], np.nan)
    out["angle_deg"] = np.where(size, np.degrees(np.arctan2(u[:, 1, 0], u[:, 0, 0])), np.nan)
    n_r, n_c = views.shape
    out["in_view"] = (col >= -0.5) & (col <= n_c - 0.5) & (row >= -0.5) & (row <= n_r - 0.5)
    return out


def _norm(values: np.ndarray):
    from matplotlib.colors import Normalize

    v = values[np.isfinite(values)]
    lo, hi = (float(v.min()), float(v.max())) if len(v) else (-1.0, 1.0)
    if hi - lo < 1e-9:
        lo, hi = lo - 1.0, hi + 1.0
    return Normalize(lo, hi)


def _area_style(area: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Marker areas (pt^2) and grey levels (0 white .. 1 black) proportional to area."""
    if len(area) == 0:
        return np.zeros(0), np.zeros(0)
    ok = np.isfinite(area) & (area > 0)
    a = np.where(ok, area, np.median(area[ok]) if ok.any() else 1.0)
    frac = a / max(float(a.max()), 1e-12)
    return 8.0 + 200.0 * frac, 0.25 + 0.75 * frac


def plot_fragments(out_dir: str | os.PathLike, views, particles: pd.DataFrame, model, *,
                   title: str | None = None) -> list[Path]:
    """Write ``fragments.png`` (Hall (2019) Fig. 95) and ``outlines.csv``.

    Panels: top-down (X-Z, top left), isometric (top right), the centre perspective view
    overlaid with the outlines of :func:`fragment_outlines` coloured by depth (bottom
    left) and side (Z-Y, bottom right); the scatter markers' size and grey level are
    proportional to each fragment's in-plane area.

    Parameters
    ----------
    out_dir : path
        Folder (created if missing).
    views, particles, model :
        As :func:`fragment_outlines`.
    title : str, optional
        Figure title.

    Returns
    -------
    list of Path
        ``[out_dir / "fragments.png", out_dir / "outlines.csv"]``.
    """
    import matplotlib

    matplotlib.use("Agg", force=False)
    from matplotlib import colormaps
    from matplotlib.cm import ScalarMappable
    from matplotlib.figure import Figure
    from matplotlib.patches import Ellipse

    from plenoptrack.io import atomic_path, output_folder, write_table

    out = output_folder(out_dir)
    o = fragment_outlines(particles, views, model)
    x, y, z = (o[c].to_numpy() for c in ("x_mm", "y_mm", "z_mm"))
    size, grey = _area_style(o["area_mm2"].to_numpy())
    kw = dict(s=size, c=grey, cmap="gray_r", vmin=0.0, vmax=1.0, edgecolors="k",
              linewidths=0.3)
    fig = Figure(figsize=(11.0, 9.5))
    ax = fig.add_subplot(2, 2, 1)
    ax.scatter(x, z, **kw)
    ax.set_xlabel("X (mm)")
    ax.set_ylabel("Z (mm, + away from camera)")
    ax.set_title("top (X-Z)")
    ax = fig.add_subplot(2, 2, 2, projection="3d")
    ax.scatter(x, z, y, **kw)
    ax.set_xlabel("X (mm)")
    ax.set_ylabel("Z (mm)")
    ax.set_zlabel("Y (mm)")
    ax.invert_zaxis()  # Y (image rows) downwards, as the camera sees it
    ax.view_init(elev=25, azim=-55)
    ax.set_title("isometric")
    ax = fig.add_subplot(2, 2, 3)
    k = int(np.argmin(np.hypot(views.offsets_px[:, 0], views.offsets_px[:, 1])))
    img = views.images[k]
    fin = np.isfinite(img)
    lo, hi = np.percentile(img[fin], [0.5, 99.5]) if fin.any() else (0.0, 1.0)
    ax.imshow(np.where(fin, img, lo), cmap="gray", vmin=lo, vmax=max(hi, lo + 1e-9),
              origin="upper", interpolation="nearest")
    norm = _norm(z)
    cmap = colormaps[CMAP]
    for rec in o.itertuples(index=False):
        colour = cmap(norm(rec.z_mm))
        if np.isfinite(rec.width_px):
            ax.add_patch(Ellipse((rec.col_px, rec.row_px), max(rec.width_px, 1.0),
                                 max(rec.height_px, 1.0), angle=rec.angle_deg, fill=False,
                                 edgecolor=colour, linewidth=1.2))
        else:
            ax.plot([rec.col_px], [rec.row_px], marker="x", color=colour, ms=5)
    n_r, n_c = views.shape
    ax.set_xlim(-0.5, n_c - 0.5)
    ax.set_ylim(n_r - 0.5, -0.5)
    ax.set_xlabel("view column (s)")
    ax.set_ylabel("view row (t)")
    ax.set_title("centre perspective view (outline colour: z)")
    fig.colorbar(ScalarMappable(norm=norm, cmap=cmap), ax=ax, label="z (mm)",
                 fraction=0.046, pad=0.02)
    ax = fig.add_subplot(2, 2, 4)
    ax.scatter(z, y, **kw)
    ax.set_xlabel("Z (mm, + away from camera)")
    ax.set_ylabel("Y (mm)")
    ax.invert_yaxis()
    ax.set_title("side (Z-Y)")
    fig.suptitle(title or f"{len(o)} fragments (marker size and grey level: in-plane area)")
    fig.tight_layout()
    paths = [out / "fragments.png", out / "outlines.csv"]
    with atomic_path(paths[0]) as tmp:
        fig.savefig(tmp, format="png", dpi=100)
    write_table(paths[1], o)
    return paths
