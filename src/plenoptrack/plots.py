"""Plots of located particles (Hall (2019) Figs. 42 and 95).

:func:`plot_particles` writes two PNG files into a folder:

``centre_view.png``
    The centre perspective view (the view nearest the aperture centre) with every particle
    outlined at its projected centre-view position -- ``model.project(xyz, (0, 0))`` mapped
    to view pixels by ``views.pixel_of_st`` -- as the ellipse of its measured major/minor
    axes and orientation (a circle of the measured diameter when only that is known, a
    cross when neither is), coloured by depth ``z`` with a colour bar.
``particles_3d.png``
    Front (X-Y, as the camera sees it), top (X-Z), side (Z-Y) and isometric 3D scatter
    plots of the particle positions, points sized by diameter and coloured by ``z``.

Matplotlib's Agg backend is used (no display needed); files are written atomically.
"""

from __future__ import annotations

import os
from pathlib import Path

import numpy as np
import pandas as pd

from plenoptrack.calibration.models.base import LightFieldModel
from plenoptrack.errors import PlenoptrackError
from plenoptrack.io import atomic_path, output_folder
from plenoptrack.lightfield.views import Views

__all__ = ["plot_particles"]

CMAP = "coolwarm"  # blue near the camera (small z), red far, as Hall (2019) Fig. 95


def _default_model(views: Views) -> LightFieldModel:
    """Identity-pose thin lens from the views' camera (target frame = camera frame)."""
    from plenoptrack.calibration.models.thinlens import ThinLensModel

    optics = views.require_camera().optics
    vol = np.array([[-10.0, 10.0], [-10.0, 10.0], [-20.0, 20.0]])
    return ThinLensModel(optics, np.zeros(3), np.zeros(3), vol)


def _table(particles: pd.DataFrame) -> pd.DataFrame:
    if not isinstance(particles, pd.DataFrame):
        raise PlenoptrackError("particles must be a table (DataFrame) with x_mm, y_mm, z_mm")
    missing = [c for c in ("x_mm", "y_mm", "z_mm") if c not in particles.columns]
    if missing:
        raise PlenoptrackError(f"particle table lacks column(s) {missing}")
    t = particles.copy()
    for c in ("diameter_mm", "major_mm", "minor_mm", "orientation_deg"):
        if c not in t.columns:
            t[c] = np.nan
    cols = ["x_mm", "y_mm", "z_mm", "diameter_mm", "major_mm", "minor_mm", "orientation_deg"]
    t = t[cols].apply(pd.to_numeric, errors="coerce").astype(float)
    return t[np.isfinite(t[["x_mm", "y_mm", "z_mm"]].to_numpy()).all(axis=1)].reset_index(
        drop=True)


def _norm(z: np.ndarray):
    from matplotlib.colors import Normalize

    if len(z) == 0:
        return Normalize(-1.0, 1.0)
    lo, hi = float(np.min(z)), float(np.max(z))
    if hi - lo < 1e-9:
        lo, hi = lo - 1.0, hi + 1.0
    return Normalize(lo, hi)


def _sizes(d: np.ndarray) -> np.ndarray:
    """Marker areas (pt^2) proportional to diameter; unknown diameters get the median."""
    if len(d) == 0:
        return np.zeros(0)
    ok = np.isfinite(d) & (d > 0)
    ref = float(np.median(d[ok])) if ok.any() else 1.0
    dd = np.where(ok, d, ref)
    return 15.0 + 120.0 * dd / max(float(dd.max()), 1e-12)


def _save(fig, path: Path) -> None:
    with atomic_path(path) as tmp:
        fig.savefig(tmp, format="png", dpi=120)


def _centre_view(path: Path, views: Views, t: pd.DataFrame, model: LightFieldModel) -> None:
    from matplotlib.figure import Figure
    from matplotlib.patches import Ellipse

    k = int(np.argmin(np.hypot(views.offsets_px[:, 0], views.offsets_px[:, 1])))
    img = views.images[k]
    n_r, n_c = views.shape
    fig = Figure(figsize=(9.0, 9.0 * n_r / max(n_c, 1) + 0.8))
    ax = fig.add_subplot(1, 1, 1)
    fin = np.isfinite(img)
    lo, hi = (np.percentile(img[fin], [0.5, 99.5]) if fin.any() else (0.0, 1.0))
    ax.imshow(np.where(fin, img, lo), cmap="gray", vmin=lo, vmax=max(hi, lo + 1e-9),
              origin="upper", interpolation="nearest")
    norm = _norm(t["z_mm"].to_numpy())
    from matplotlib import colormaps

    cmap = colormaps[CMAP]
    if len(t):
        xyz = t[["x_mm", "y_mm", "z_mm"]].to_numpy()
        st = model.project(xyz, np.zeros((1, 2)))
        row, col = views.pixel_of_st(st[:, 0], st[:, 1])
        j = model.jacobian(xyz, np.zeros((1, 2)))
        mag = np.sqrt(np.abs(j[:, 0, 0] * j[:, 1, 1] - j[:, 0, 1] * j[:, 1, 0]))
        px = mag / views.step_mm  # view pixels per object mm
        for i, rec in enumerate(t.itertuples(index=False)):
            colour = cmap(norm(rec.z_mm))
            if np.isfinite(rec.major_mm) and np.isfinite(rec.minor_mm):
                w, h = rec.major_mm * px[i], rec.minor_mm * px[i]
                ang = rec.orientation_deg if np.isfinite(rec.orientation_deg) else 0.0
            elif np.isfinite(rec.diameter_mm):
                w = h = rec.diameter_mm * px[i]
                ang = 0.0
            else:
                ax.plot([col[i]], [row[i]], marker="x", color=colour, ms=6)
                continue
            # y axis points down (image rows), so a positive angle turns from +X to +Y
            ax.add_patch(Ellipse((col[i], row[i]), max(w, 1.0), max(h, 1.0), angle=ang,
                                 fill=False, edgecolor=colour, linewidth=1.2))
    ax.set_xlim(-0.5, n_c - 0.5)
    ax.set_ylim(n_r - 0.5, -0.5)
    ax.set_xlabel("view column (s)")
    ax.set_ylabel("view row (t)")
    ax.set_title(f"centre perspective view, {len(t)} particles (outline colour: z)")
    from matplotlib.cm import ScalarMappable

    sm = ScalarMappable(norm=norm, cmap=cmap)
    fig.colorbar(sm, ax=ax, label="z (mm, + away from camera)", fraction=0.046, pad=0.02)
    fig.tight_layout()
    _save(fig, path)


def _scatter_3d(path: Path, t: pd.DataFrame) -> None:
    from matplotlib.cm import ScalarMappable
    from matplotlib.figure import Figure

    x, y, z = (t[c].to_numpy() for c in ("x_mm", "y_mm", "z_mm"))
    s = _sizes(t["diameter_mm"].to_numpy())
    norm = _norm(z)
    kw = dict(c=z, s=s, cmap=CMAP, norm=norm, edgecolors="k", linewidths=0.3)
    fig = Figure(figsize=(12.0, 10.0))
    ax = fig.add_subplot(2, 2, 1)
    ax.scatter(x, y, **kw)
    ax.set_xlabel("X (mm)")
    ax.set_ylabel("Y (mm)")
    ax.invert_yaxis()  # as the camera sees it: Y (image rows) downwards
    ax.set_title("front (X-Y)")
    ax.set_aspect("equal", adjustable="datalim")
    ax = fig.add_subplot(2, 2, 2, projection="3d")
    ax.scatter(x, z, y, **kw)
    ax.set_xlabel("X (mm)")
    ax.set_ylabel("Z (mm)")
    ax.set_zlabel("Y (mm)")
    ax.invert_zaxis()
    ax.view_init(elev=30, azim=-60)
    ax.set_title("isometric")
    ax = fig.add_subplot(2, 2, 3)
    ax.scatter(x, z, **kw)
    ax.set_xlabel("X (mm)")
    ax.set_ylabel("Z (mm, + away from camera)")
    ax.set_title("top (X-Z)")
    ax = fig.add_subplot(2, 2, 4)
    ax.scatter(z, y, **kw)
    ax.set_xlabel("Z (mm, + away from camera)")
    ax.set_ylabel("Y (mm)")
    ax.invert_yaxis()
    ax.set_title("side (Z-Y)")
    fig.subplots_adjust(left=0.08, right=0.86, bottom=0.07, top=0.9, hspace=0.3, wspace=0.3)
    cax = fig.add_axes((0.9, 0.15, 0.02, 0.7))
    fig.colorbar(ScalarMappable(norm=norm, cmap=CMAP), cax=cax, label="z (mm)")
    fig.suptitle(f"{len(t)} particles (marker size: diameter)")
    _save(fig, path)


def plot_particles(out_dir: str | os.PathLike, views: Views, particles: pd.DataFrame, *,
                   model: LightFieldModel | None = None) -> list[Path]:
    """Write ``centre_view.png`` and ``particles_3d.png`` (Hall (2019) Figs. 42 and 95).

    Parameters
    ----------
    out_dir : path
        Folder for the plots (created if missing).
    views : Views
        Perspective views; the one nearest the aperture centre is the background.
    particles : DataFrame
        Columns ``x_mm, y_mm, z_mm`` (target frame, mm) and optionally ``diameter_mm``,
        ``major_mm, minor_mm, orientation_deg`` (as :func:`plenoptrack.locate.shape.
        measure_shapes`). Rows with a non-finite position are left out; an empty table
        gives valid, empty plots.
    model : LightFieldModel, optional
        Calibration that projects the particles into the centre view. Default: the thin
        lens of the views' camera with the identity pose (target frame = image-aligned
        camera frame, z from the nominal focal plane).

    Returns
    -------
    list of Path
        ``[out_dir / "centre_view.png", out_dir / "particles_3d.png"]``.
    """
    import matplotlib

    matplotlib.use("Agg", force=False)
    out = output_folder(out_dir, "plot folder")
    t = _table(particles)
    mdl = model if model is not None else _default_model(views)
    paths = [out / "centre_view.png", out / "particles_3d.png"]
    _centre_view(paths[0], views, t, mdl)
    _scatter_3d(paths[1], t)
    return paths


def plot_focus_maps(out_dir: str | os.PathLike, result) -> list[Path]:
    """Write ``projection.png`` and ``sharpness.png`` of depth from focus (Hall (2019)
    Fig. 36): the minimum-intensity projection of the focal stack with the particles
    found (circles of their diameter), and each pixel's largest Tenengrad over the stack.

    Parameters
    ----------
    out_dir : path
        Folder for the plots (created if missing).
    result : plenoptrack.locate.focus.FocusResult

    Returns
    -------
    list of Path
    """
    import matplotlib

    matplotlib.use("Agg", force=False)
    import matplotlib.pyplot as plt

    out = output_folder(out_dir, "plot folder")
    g = result.grid
    extent = (g.x0_mm - g.step_mm / 2, g.x0_mm + (g.n_cols - 0.5) * g.step_mm,
              g.y0_mm + (g.n_rows - 0.5) * g.step_mm, g.y0_mm - g.step_mm / 2)
    paths = []
    for name, img, title, cmap in (
            ("projection.png", result.projection, "minimum-intensity projection", "gray"),
            ("sharpness.png", np.sqrt(result.sharpness), "largest edge sharpness "
             "(sqrt Tenengrad)", "magma")):
        fig, ax = plt.subplots(figsize=(8, 8 * g.n_rows / max(g.n_cols, 1) + 0.8))
        ax.imshow(img, cmap=cmap, extent=extent, interpolation="nearest")
        p = result.particles
        for x, y, d in zip(p["x_mm"], p["y_mm"], p["diameter_mm"], strict=True):
            if np.isfinite(x) and np.isfinite(y):
                ax.add_patch(plt.Circle((x, y), (d if np.isfinite(d) else 0.5) / 2,
                                        fill=False, color="tab:cyan", lw=0.8))
        ax.set_xlabel("X (mm)")
        ax.set_ylabel("Y (mm)")
        ax.set_title(f"{title}: {len(p)} particles")
        path = out / name
        with atomic_path(path) as tmp:
            fig.savefig(tmp, dpi=120, format="png")
        plt.close(fig)
        paths.append(path)
    return paths
