"""Figures of the uncertainty toolkit (matplotlib Agg PNGs, written atomically).

Each function draws one of the seed's figure types from a table the toolkit computed and
writes it to a PNG file: :func:`plot_theory` (dz, dx and DOF against M, Hall (2019)
Fig. 24), :func:`plot_propagation` (RMS error against centroid noise, log-log with the
fit e = a n^b, Figs. 85-90 / Eqs. 18-20), :func:`plot_apertures` (error against aperture
radius or number of views, Figs. 73-75), :func:`plot_residuals` (calibration residuals
against depth, view radius and field position, Figs. 67-72) and
:func:`plot_translation` (binned mean error and sigma with 99 % confidence intervals
against depth, Figs. 33-35 / 43-44; error against confidence, Fig. 49). No figure
touches pyplot's global state.

References
----------
.. [1] E. M. Hall, Development and uncertainty characterization of 3D particle location
   from refocused and perspective shifted plenoptic images, PhD dissertation, Auburn
   University, 2019.
"""

from __future__ import annotations

import os
from pathlib import Path

import numpy as np
import pandas as pd

from plenoptrack.io import atomic_path

__all__ = ["plot_apertures", "plot_propagation", "plot_residuals", "plot_theory",
           "plot_translation", "save_figure"]

DPI = 90
AXES = ("x", "y", "z")
COLOURS = {"x": "#1f77b4", "y": "#2ca02c", "z": "#d62728"}


def save_figure(fig, path: str | os.PathLike) -> Path:
    """Write a :class:`matplotlib.figure.Figure` as a PNG, atomically; the path."""
    from matplotlib.backends.backend_agg import FigureCanvasAgg

    path = Path(path)
    FigureCanvasAgg(fig)
    with atomic_path(path) as tmp:
        fig.savefig(tmp, format="png", dpi=DPI, bbox_inches="tight")
    return path


def plot_theory(table: pd.DataFrame, path: str | os.PathLike) -> Path:
    """dz, dx and DOF against |M| (Hall (2019) Fig. 24) from
    :func:`plenoptrack.uncertainty.resolution_table`."""
    from matplotlib.figure import Figure

    m = -table["magnification"].to_numpy(float)
    fig = Figure(figsize=(9, 3))
    panels = (("dz_mm", "depth resolution dz (mm)", 1.0),
              ("dx_mm", "in-plane resolution dx (um)", 1000.0),
              ("dof_mm", "depth of field DOF (mm)", 1.0))
    for k, (col, label, scale) in enumerate(panels):
        ax = fig.add_subplot(1, 3, k + 1)
        ax.plot(m, table[col].to_numpy(float) * scale, "o-", ms=3)
        ax.set_xlabel("magnification |M|")
        ax.set_ylabel(label)
        ax.grid(alpha=0.3)
    fig.suptitle("plenoptic resolution theory (Hall (2019) Eqs. 10-13)", fontsize=10)
    fig.tight_layout()
    return save_figure(fig, path)


def plot_propagation(result, folder: str | os.PathLike) -> list[Path]:
    """Figures of a :class:`~plenoptrack.uncertainty.Propagation` into ``folder``.

    ``propagation_levels.png``: RMS error and standard deviation per axis against the
    noise level, log-log, with the fitted ``e = a n^b`` (seed Figs. 83-84, Eqs. 18-23).
    ``propagation_map.png``: per-point depth error at the largest level over the (x, y)
    plane and against z (seed Figs. 85-87, 89-90).
    """
    from matplotlib.figure import Figure

    folder = Path(folder)
    t = result.levels
    n = t["level_px"].to_numpy(float)
    unit = result.params.unit
    fig = Figure(figsize=(9, 3.6))
    for k, (stat, label) in enumerate((("err", "RMS error (mm)"),
                                       ("sigma", "standard deviation of error (mm)"))):
        ax = fig.add_subplot(1, 2, k + 1)
        for a in AXES:
            y = t[f"{stat}_{a}_mm"].to_numpy(float)
            ok = (n > 0) & (y > 0)
            ax.loglog(n[ok], y[ok], "o", ms=3, color=COLOURS[a], label=a)
            f = result.fit[a]
            if stat == "err" and np.isfinite(f["a"]):
                ax.loglog(n[ok], f["a"] * n[ok] ** f["b"], "-", lw=0.8, color=COLOURS[a],
                          label=f"{a}: {f['a']:.3g} n^{f['b']:.3f}")
        ax.set_xlabel(f"noise level n ({unit} px)")
        ax.set_ylabel(label)
        ax.grid(alpha=0.3, which="both")
        ax.legend(fontsize=7)
    fig.suptitle(f"error propagation, {result.params.noise} noise, {result.n_views} views, "
                 f"{result.params.n_points} points per level", fontsize=10)
    fig.tight_layout()
    out = [save_figure(fig, folder / "propagation_levels.png")]
    p = result.points
    dz = np.abs(p["dz_mm"].to_numpy(float))
    fig = Figure(figsize=(9, 3.6))
    ax = fig.add_subplot(1, 2, 1)
    sc = ax.scatter(p["x_mm"], p["y_mm"], c=dz, s=6, cmap="viridis")
    ax.set_xlabel("x (mm)")
    ax.set_ylabel("y (mm)")
    ax.invert_yaxis()
    fig.colorbar(sc, ax=ax, label="|depth error| (mm)")
    ax = fig.add_subplot(1, 2, 2)
    sc = ax.scatter(p["x_mm"], p["z_mm"], c=dz, s=6, cmap="viridis")
    ax.set_xlabel("x (mm)")
    ax.set_ylabel("z (mm)")
    fig.colorbar(sc, ax=ax, label="|depth error| (mm)")
    fig.suptitle(f"depth error at n = {n.max():.3g} {unit} px ({result.params.noise})",
                 fontsize=10)
    fig.tight_layout()
    out.append(save_figure(fig, folder / "propagation_map.png"))
    return out


def plot_apertures(by_radius: pd.DataFrame | None, by_depth: pd.DataFrame | None,
                   by_views: pd.DataFrame | None, path: str | os.PathLike) -> Path:
    """Error against the number of views (Hall (2019) Fig. 73), against the aperture
    radius (Fig. 74) and the depth error against radius per depth bin (Fig. 75), from
    :func:`~plenoptrack.uncertainty.views_study` and
    :func:`~plenoptrack.uncertainty.aperture_study`: RMS error (lines) and the magnitude of
    the mean error (dotted), log scale."""
    from matplotlib.figure import Figure

    panels = [p for p in (by_views, by_radius, by_depth) if p is not None and len(p)]
    fig = Figure(figsize=(4.2 * max(len(panels), 1), 3.6))
    k = 0
    for table, xcol, xlabel, title in ((by_views, "n_views", "number of views",
                                        "error vs number of views (Fig. 73)"),
                                       (by_radius, "radius_px",
                                        "aperture radius (sensor px of view offset)",
                                        "error vs aperture radius (Fig. 74)")):
        if table is None or not len(table):
            continue
        k += 1
        ax = fig.add_subplot(1, len(panels), k)
        x = table[xcol].to_numpy(float)
        for a in AXES:
            ax.plot(x, table[f"rms_{a}_mm"], "o-", ms=3, color=COLOURS[a], label=f"{a} RMS")
            ax.plot(x, np.abs(table[f"mean_{a}_mm"]), ":", lw=1, color=COLOURS[a],
                    label=f"{a} |mean|")
        ax.set_yscale("log")
        ax.set_xlabel(xlabel)
        ax.set_ylabel("error (mm)")
        ax.set_title(title, fontsize=9)
        ax.grid(alpha=0.3, which="both")
        ax.legend(fontsize=7)
    if by_depth is not None and len(by_depth):
        k += 1
        ax = fig.add_subplot(1, len(panels), k)
        for z, g in by_depth.groupby("z_mm"):
            ax.plot(g["radius_px"], g["rms_z_mm"], "o-", ms=3, label=f"z = {z:.1f} mm")
        ax.set_yscale("log")
        ax.set_xlabel("aperture radius (sensor px of view offset)")
        ax.set_ylabel("RMS depth error (mm)")
        ax.set_title("depth error vs radius and depth (Fig. 75)", fontsize=9)
        ax.grid(alpha=0.3, which="both")
        ax.legend(fontsize=6)
    fig.tight_layout()
    return save_figure(fig, path)


def plot_residuals(analysis, path: str | os.PathLike) -> Path:
    """Calibration residuals of a :class:`~plenoptrack.uncertainty.ResidualAnalysis`:
    mean ``|residual|`` of s and t with the standard deviation as error bars against
    target depth (Hall (2019) Figs. 67-68) and against view radius (Figs. 69-72), the RMS
    residual over the field, and the leave-one-plane-out errors."""
    from matplotlib.figure import Figure

    fig = Figure(figsize=(16, 3.6))
    for k, (table, xcol, xlabel, title) in enumerate((
            (analysis.by_depth, "Z_mm", "target depth Z (mm)",
             "residual vs depth (Figs. 67-68)"),
            (analysis.by_radius, "radius_px", "view radius (sensor px of view offset)",
             "residual vs view radius (Figs. 69-72)"))):
        ax = fig.add_subplot(1, 4, k + 1)
        x = table[xcol].to_numpy(float)
        for c, off, colour in (("s", -0.02, "#1f77b4"), ("t", 0.02, "#d62728")):
            dx = off * (np.ptp(x) if len(x) > 1 else 1.0)
            ax.errorbar(x + dx, table[f"mean_abs_{c}_px"], yerr=table[f"sigma_{c}_px"],
                        fmt="o", ms=3, capsize=2, color=colour,
                        label=f"{c}: mean |r| +- sigma")
        ax.set_xlabel(xlabel)
        ax.set_ylabel("residual (px)")
        ax.set_title(title, fontsize=9)
        ax.grid(alpha=0.3)
        ax.legend(fontsize=7)
    ax = fig.add_subplot(1, 4, 3)
    f = analysis.by_field
    sc = ax.scatter(f["X_mm"], f["Y_mm"], c=f["rms_px"], s=60, marker="s", cmap="viridis")
    ax.invert_yaxis()
    ax.set_xlabel("X (mm)")
    ax.set_ylabel("Y (mm)")
    ax.set_title("RMS residual over the field", fontsize=9)
    fig.colorbar(sc, ax=ax, label="RMS residual (px)")
    ax = fig.add_subplot(1, 4, 4)
    h = analysis.heldout
    if len(h):
        for a in AXES:
            ax.plot(h["Z_mm"], h[f"rms_{a}_mm"], "o-", ms=3, color=COLOURS[a], label=a)
        ax.set_yscale("log")
        ax.legend(fontsize=7)
    else:
        ax.text(0.5, 0.5, "no held-out planes", ha="center", va="center",
                transform=ax.transAxes)
    ax.set_xlabel("held-out plane Z (mm)")
    ax.set_ylabel("RMS error (mm)")
    ax.set_title("leave-one-plane-out error", fontsize=9)
    ax.grid(alpha=0.3, which="both")
    fig.tight_layout()
    return save_figure(fig, path)


def _ci_plot(ax, x, table, stat: str, axes_units, colours=COLOURS) -> None:
    for a, unit in axes_units:
        m = table[f"{stat}_{a}_{unit}"].to_numpy(float)
        lo = table[f"{stat}_{a}_lo_{unit}"].to_numpy(float)
        hi = table[f"{stat}_{a}_hi_{unit}"].to_numpy(float)
        ax.errorbar(x, m, yerr=np.vstack([m - lo, hi - m]), fmt="o-", ms=3, capsize=2,
                    color=colours[a], label=a)
    ax.grid(alpha=0.3)
    ax.legend(fontsize=7)


def plot_translation(result, folder: str | os.PathLike, level: float = 0.99) -> list[Path]:
    """Figures of a :class:`~plenoptrack.uncertainty.Translation` into ``folder``.

    ``translation_depth.png``: mean depth error, standard deviation of the depth error
    and of the in-plane errors against depth, with ``level`` confidence intervals as error
    bars (Hall (2019) Figs. 33-35), on the top row in mm, on the bottom row normalised
    (errors by dz or dx, depth by z_N / z_F) when a resolution was given.
    ``translation_confidence.png``: the same statistics against the locate confidence
    (Fig. 49), when the tables carry one.
    """
    from matplotlib.figure import Figure

    folder = Path(folder)
    pct = f"{100 * level:g} %"
    d, nd = result.by_depth, result.by_depth_normalised
    rows = 2 if nd is not None else 1
    fig = Figure(figsize=(12, 3.4 * rows))
    z = d["z_fit_mm"].to_numpy(float)
    panels = (("mean", [("z", "mm")], "mean depth error (mm)"),
              ("sigma", [("z", "mm")], "sigma of depth error (mm)"),
              ("sigma", [("x", "mm"), ("y", "mm")], "sigma of in-plane error (mm)"))
    for k, (stat, au, label) in enumerate(panels):
        ax = fig.add_subplot(rows, 3, k + 1)
        _ci_plot(ax, z, d, stat, au)
        ax.set_xlabel("depth z (mm)")
        ax.set_ylabel(label)
        ax.set_title(f"Fig. {33 + k}: bars {pct} CI", fontsize=9)
    if nd is not None:
        zn = nd["z_norm"].to_numpy(float)
        panels = (("mean", [("z", "dz")], "mean depth error / dz"),
                  ("sigma", [("z", "dz")], "sigma of depth error / dz"),
                  ("sigma", [("x", "dx"), ("y", "dx")], "sigma of in-plane error / dx"))
        for k, (stat, au, label) in enumerate(panels):
            ax = fig.add_subplot(rows, 3, 4 + k)
            _ci_plot(ax, zn, nd, stat, au)
            ax.set_xlabel("z / |z_N| (z < 0), z / z_F (z > 0)")
            ax.set_ylabel(label)
    fig.suptitle(f"translation experiment: {result.summary['n_particles']} particles, "
                 f"{result.summary['n_measurements']} measurements", fontsize=10)
    fig.tight_layout()
    out = [save_figure(fig, folder / "translation_depth.png")]
    c = result.by_confidence
    if c is not None and len(c):
        fig = Figure(figsize=(8, 3.4))
        x = c["confidence"].to_numpy(float)
        for k, (stat, label) in enumerate((("mean", "mean error (mm)"),
                                           ("sigma", "sigma of error (mm)"))):
            ax = fig.add_subplot(1, 2, k + 1)
            _ci_plot(ax, x, c, stat, [("x", "mm"), ("y", "mm"), ("z", "mm")])
            ax.set_xlabel("locate confidence")
            ax.set_ylabel(label)
            ax.set_title(f"Fig. 49: error vs confidence, bars {pct} CI", fontsize=9)
        fig.tight_layout()
        out.append(save_figure(fig, folder / "translation_confidence.png"))
    return out
