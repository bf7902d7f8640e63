"""The report's static figures: matplotlib (Agg) PNGs as ``data:`` URIs.

Histograms of depth, diameter and confidence, the per-frame particle counts and
seconds, and (with tracks) track lengths, speeds and velocity components. Each function
returns one ``data:image/png;base64,...`` string, or None when there is nothing to draw.
No figure touches pyplot's global state (each is a :class:`matplotlib.figure.Figure`
with its own Agg canvas).
"""

from __future__ import annotations

import base64
import io

import numpy as np
import pandas as pd

__all__ = ["distributions", "per_frame", "png_uri", "track_figures"]

BAR = "#3b6ea8"
DPI = 96


def png_uri(fig) -> str:
    """A matplotlib figure as a base64 PNG ``data:`` URI."""
    from matplotlib.backends.backend_agg import FigureCanvasAgg

    FigureCanvasAgg(fig)
    buf = io.BytesIO()
    fig.savefig(buf, format="png", dpi=DPI, bbox_inches="tight")
    return "data:image/png;base64," + base64.b64encode(buf.getvalue()).decode("ascii")


def _finite(s: pd.Series | None) -> np.ndarray:
    if s is None:
        return np.zeros(0)
    v = pd.to_numeric(s, errors="coerce").to_numpy(dtype=float)
    return v[np.isfinite(v)]


def _hist(ax, values: np.ndarray, label: str, bins: int = 40) -> None:
    if len(values):
        ax.hist(values, bins=bins, color=BAR, edgecolor="white", linewidth=0.3)
        med = float(np.median(values))
        ax.axvline(med, color="#c0392b", lw=1.0)
        ax.set_title(f"{label}: median {med:.4g}, n = {len(values)}", fontsize=9)
    else:
        ax.text(0.5, 0.5, "no values", ha="center", va="center", transform=ax.transAxes)
        ax.set_title(label, fontsize=9)
    ax.set_xlabel(label, fontsize=9)
    ax.set_ylabel("count", fontsize=9)
    ax.tick_params(labelsize=8)


def distributions(particles: pd.DataFrame) -> str | None:
    """Histograms of depth ``z_mm``, ``diameter_mm`` and ``confidence``."""
    from matplotlib.figure import Figure

    if not len(particles):
        return None
    fig = Figure(figsize=(11, 3.0))
    axes = fig.subplots(1, 3)
    for ax, col, label in zip(axes, ("z_mm", "diameter_mm", "confidence"),
                              ("depth z, mm", "diameter, mm", "confidence"), strict=True):
        _hist(ax, _finite(particles.get(col)), label)
    fig.tight_layout()
    return png_uri(fig)


def per_frame(stats: pd.DataFrame) -> str | None:
    """Particles per frame and seconds per frame against the frame index."""
    from matplotlib.figure import Figure

    if not len(stats):
        return None
    fig = Figure(figsize=(11, 3.0))
    a1, a2 = fig.subplots(1, 2)
    f = stats["frame"].to_numpy()
    many = len(stats) > 200
    kw = {"s": 4} if many else {"s": 12}
    a1.scatter(f, stats["n_particles"], color=BAR, **kw)
    a1.set_xlabel("frame", fontsize=9)
    a1.set_ylabel("particles", fontsize=9)
    a1.set_title("particles per frame", fontsize=9)
    a2.scatter(f, stats["t_s"], color=BAR, **kw)
    a2.set_xlabel("frame", fontsize=9)
    a2.set_ylabel("seconds", fontsize=9)
    a2.set_title("seconds per frame (read + decode + locate, one worker thread)",
                 fontsize=9)
    for ax in (a1, a2):
        ax.tick_params(labelsize=8)
        ax.set_ylim(bottom=0)
    fig.tight_layout()
    return png_uri(fig)


def track_figures(tracks: pd.DataFrame) -> str | None:
    """Track lengths (frames), speed ``|(u, v, w)|`` and the velocity components."""
    from matplotlib.figure import Figure

    if tracks is None or not len(tracks):
        return None
    vel = [c for c in ("u_mm_s", "v_mm_s", "w_mm_s") if c in tracks.columns]
    fig = Figure(figsize=(11, 3.0))
    axes = fig.subplots(1, 3)
    lengths = tracks.groupby("particle")["frame"].count().to_numpy(dtype=float)
    _hist(axes[0], lengths, "track length, frames",
          bins=min(40, max(5, int(lengths.max() if len(lengths) else 5))))
    if len(vel) == 3:
        v = tracks[vel].apply(pd.to_numeric, errors="coerce").to_numpy(dtype=float)
        speed = np.sqrt((v ** 2).sum(axis=1))
        _hist(axes[1], speed[np.isfinite(speed)], "speed, mm/s")
        for col, colour in zip(vel, ("#1f77b4", "#2ca02c", "#d62728"), strict=True):
            vals = _finite(tracks[col])
            if len(vals):
                axes[2].hist(vals, bins=40, histtype="step", color=colour, label=col)
        axes[2].legend(fontsize=8)
        axes[2].set_xlabel("velocity component, mm/s", fontsize=9)
        axes[2].set_title("velocity components", fontsize=9)
        axes[2].tick_params(labelsize=8)
    else:
        for ax in axes[1:]:
            ax.text(0.5, 0.5, "no velocity columns", ha="center", va="center",
                    transform=ax.transAxes)
            ax.set_axis_off()
    fig.tight_layout()
    return png_uri(fig)
