"""What a calibration fit left behind: residuals, held-out errors, the report.

:func:`diagnose` gives the ``(s, t)`` residuals of a fitted model by target depth and by
view radius, and leave-one-plane-out errors (:func:`heldout_errors`: each interior plane
triangulated by a model fitted without it, the held-out check of Hall (2019) Chapter
III.C); :func:`write_report` saves them as CSV tables, a JSON summary and one figure.

References
----------
.. [1] E. M. Hall, Development and uncertainty characterization of 3D particle location
   from refocused and perspective shifted plenoptic images, PhD dissertation, Auburn
   University, 2019.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import pandas as pd

from plenoptrack.calibration.measure import dot_keys, dot_table
from plenoptrack.calibration.models.base import LightFieldModel
from plenoptrack.calibration.models.dlfc import DLFC
from plenoptrack.calibration.models.fitting import PlaneFits, fit_model, plane_fits
from plenoptrack.calibration.models.registry import model_class
from plenoptrack.camera import Camera
from plenoptrack.io import write_json

__all__ = ["Diagnostics", "diagnose", "heldout_errors", "write_report"]


@dataclass
class Diagnostics:
    """What the fit left behind (Hall (2019) Figs. 67-72 and Chapter III.C).

    Attributes
    ----------
    by_depth : DataFrame
        ``Z_mm, n, rms_s_mm, rms_t_mm, rms_mm`` residuals of the fit per target plane.
    by_radius : DataFrame
        ``view, du_px, dv_px, radius_px, n, rms_mm`` per view (radius from the aperture
        centre in view offsets).
    heldout : DataFrame
        ``Z_mm, n_dots, rms_x_mm, rms_y_mm, rms_z_mm, mean_z_mm`` of each interior plane
        triangulated with a model fitted without it (empty if too few planes).
    summary : dict
        Overall figures (counts, RMS, condition number, held-out RMS per axis).
    warnings : list of str
    """

    by_depth: pd.DataFrame
    by_radius: pd.DataFrame
    heldout: pd.DataFrame
    summary: dict[str, Any]
    warnings: list[str] = field(default_factory=list)


def diagnose(model: LightFieldModel, obs: pd.DataFrame, *, method: str, order: int = 3,
             camera: Camera | None = None, heldout: bool = True,
             max_heldout_dots: int | None = 150, fits: PlaneFits | None = None
             ) -> Diagnostics:
    """Residuals by depth and view radius, and leave-one-plane-out triangulation errors.

    ``max_heldout_dots`` caps the dots triangulated per held-out plane (an even subsample
    over the plane's (i, j) order, i.e. spread over the card; None: all). 150 dots give
    each plane's RMS to about 6 %. ``fits``: the per-plane normal equations of ``obs``
    (:func:`~plenoptrack.calibration.models.fitting.plane_fits`) when the caller has
    them (:func:`~plenoptrack.calibration.fit.calibrate` shares them with the order
    selection); else they are summed here.
    """
    if fits is not None and fits.normalises_as(model, obs):
        res = fits.residuals(model)  # the inputs normalised and grouped once
    else:
        res = model.project(obs[["X_mm", "Y_mm", "Z_mm"]].to_numpy(float),
                            obs[["u_mm", "v_mm"]].to_numpy(float)) - obs[
            ["s_mm", "t_mm"]].to_numpy(float)
    # only the columns the tables need (not a copy of the whole observation table)
    cols = [c for c in ("plane", "Z_mm", "view", "du_px", "dv_px") if c in obs]
    r = pd.DataFrame({**{c: obs[c].to_numpy() for c in cols}, "rs": res[:, 0],
                      "rt": res[:, 1], "r2": np.einsum("ij,ij->i", res, res)}, copy=False)
    del res
    by_depth = r.groupby("Z_mm" if "plane" not in r else "plane").agg(
        Z_mm=("Z_mm", "median"), n=("rs", "size"), rms_s_mm=("rs", lambda q: _rms(q)),
        rms_t_mm=("rt", lambda q: _rms(q)), rms_mm=("r2", lambda q: np.sqrt(q.mean() / 2)),
    ).reset_index(drop=True).sort_values("Z_mm", ignore_index=True)
    by_radius = r.groupby("view").agg(
        du_px=("du_px", "first"), dv_px=("dv_px", "first"), n=("rs", "size"),
        rms_mm=("r2", lambda q: np.sqrt(q.mean() / 2))).reset_index()
    by_radius.insert(3, "radius_px", np.hypot(by_radius.du_px, by_radius.dv_px))
    warnings = []
    cond = float(getattr(model, "condition_number", np.nan))
    if np.isfinite(cond) and cond > 1e6:
        warnings.append(f"condition number {cond:.3g} is large: the fit is poorly "
                        f"constrained (too few planes or views for order {order}?)")
    planes = np.sort(obs.plane.unique())
    if heldout:
        ho, note = heldout_errors(obs, method, order=order, camera=camera,
                                  max_dots=max_heldout_dots, fits=fits)
        if note:
            warnings.append(note)
    else:
        ho = heldout_errors(obs.iloc[:0], method, order=order, camera=camera)[0]
    summary = {
        "method": method, "order": order if model.has_order else None,
        "n_planes": int(len(planes)), "n_observations": int(len(obs)),
        "n_dots": _count_distinct(dot_keys(obs)),
        "n_views": int(obs.view.nunique()),
        "rms_residual_mm": float(np.sqrt(r.r2.mean() / 2)),
        "condition_number": cond if np.isfinite(cond) else None,
        "n_dropped": int(model.n_dropped),
    }
    if len(ho):
        w = ho.n_dots.to_numpy(float)
        for a in "xyz":
            summary[f"heldout_rms_{a}_mm"] = float(np.sqrt(np.average(ho[f"rms_{a}_mm"]**2,
                                                                      weights=w)))
    return Diagnostics(by_depth, by_radius, ho, summary, warnings)


def heldout_errors(obs: pd.DataFrame, method: str, *, order: int = 3,
                   camera: Camera | None = None, planes=None,
                   max_dots: int | None = 150, fits: PlaneFits | None = None
                   ) -> tuple[pd.DataFrame, str | None]:
    """Leave-one-plane-out errors: each plane (default: every interior one) triangulated
    with a model fitted without it.

    Returns the table ``Z_mm, n_dots, rms_x_mm, rms_y_mm, rms_z_mm, mean_z_mm`` and a note
    when there are too few planes for the check at this order. ``max_dots`` caps the dots
    triangulated per plane (an even subsample over the card; None: all): 150 dots give a
    plane's RMS to about 6 %. A DLFC is refitted from per-plane normal equations summed
    once (``fits``: those of ``obs`` when the caller has them, of an order >= ``order``;
    :class:`~plenoptrack.calibration.models.fitting.PlaneFits`), the other methods from
    the observations.
    """
    cols = ["Z_mm", "n_dots", "rms_x_mm", "rms_y_mm", "rms_z_mm", "mean_z_mm"]
    rows, note = [], None
    if len(obs):
        zmed = obs.groupby("plane").Z_mm.median()
        if planes is None:
            planes = [k for k in zmed.index if zmed[k] not in (zmed.min(), zmed.max())]
        n_planes = obs.plane.nunique()
        # a DLFC's refits solve per-plane normal equations summed once
        if fits is None or fits.order < order or model_class(method) is not DLFC:
            fits = (plane_fits(obs, method, order)
                    if len(planes) and n_planes - 1 > order + 1 else None)
        for k in planes:
            if n_planes - (k in zmed.index) <= order + 1 and model_class(method).has_order:
                note = "too few planes for leave-one-plane-out checks at this order"
                break
            m = fits.fit_without([k], order) if fits is not None else None
            if m is None:
                m = fit_model(_without_plane(obs, k), method, order=order, camera=camera)
            _, truth, uv, st = dot_table(obs[obs.plane == k])
            if len(truth) == 0:
                continue
            if max_dots is not None and len(truth) > max_dots:
                pick = np.unique(np.linspace(0, len(truth) - 1, max_dots).round()
                                 .astype(np.int64))
                truth, uv, st = truth[pick], uv[pick], st[pick]
            e = m.triangulate_many(uv, st).xyz - truth
            rows.append({"Z_mm": float(zmed[k]), "n_dots": len(e),
                         "rms_x_mm": _rms(e[:, 0]), "rms_y_mm": _rms(e[:, 1]),
                         "rms_z_mm": _rms(e[:, 2]), "mean_z_mm": float(e[:, 2].mean())})
    return pd.DataFrame(rows, columns=cols), note


def _without_plane(obs: pd.DataFrame, k) -> pd.DataFrame:
    """The observations of every plane but ``k``, with the attributes (and the focal-stack
    dots of the other planes)."""
    sub = obs[obs.plane != k].copy()
    sub.attrs = dict(obs.attrs)
    if "stack_dots" in obs.attrs:
        sd = obs.attrs["stack_dots"]
        sub.attrs["stack_dots"] = sd[sd.plane != k]
    return sub


def write_report(diag: Diagnostics, out_dir: str | Path) -> list[Path]:
    """Write the diagnostics as CSV tables and one PNG figure into ``out_dir``."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from plenoptrack.io import atomic_path, write_table

    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    paths = []
    for name, t in (("residuals_by_depth.csv", diag.by_depth),
                    ("residuals_by_view.csv", diag.by_radius),
                    ("heldout_errors.csv", diag.heldout)):
        write_table(out / name, t)
        paths.append(out / name)
    write_json(out / "summary.json", {**diag.summary, "warnings": diag.warnings})
    paths.append(out / "summary.json")
    fig, ax = plt.subplots(1, 3, figsize=(13, 3.8))
    d = diag.by_depth
    ax[0].plot(d.Z_mm, d.rms_s_mm * 1e3, "o-", label="s")
    ax[0].plot(d.Z_mm, d.rms_t_mm * 1e3, "s-", label="t")
    ax[0].set(xlabel="target depth Z (mm)", ylabel="RMS residual (µm, microlens plane)",
              title="fit residual by depth")
    ax[0].legend()
    b = diag.by_radius
    ax[1].scatter(b.radius_px, b.rms_mm * 1e3, s=12)
    ax[1].set(xlabel="view radius (px offset)", ylabel="RMS residual (µm)",
              title="fit residual by view")
    h = diag.heldout
    if len(h):
        for a, mk in zip("xyz", "o^s", strict=True):
            ax[2].plot(h.Z_mm, h[f"rms_{a}_mm"] * 1e3, mk + "-", label=a)
        ax[2].legend()
    ax[2].set(xlabel="held-out plane Z (mm)", ylabel="RMS error (µm)",
              title="leave-one-plane-out error")
    fig.tight_layout()
    png = out / "residuals.png"
    with atomic_path(png) as tmp:
        fig.savefig(tmp, dpi=110, format="png")
    plt.close(fig)
    paths.append(png)
    return paths


def _count_distinct(keys: np.ndarray) -> int:
    """Distinct keys (N,) or rows (N, k)."""
    return int(len(np.unique(keys, axis=0)) if keys.ndim == 2 else len(pd.unique(keys)))


def _rms(q) -> float:
    q = np.asarray(q, dtype=float)
    return float(np.sqrt(np.mean(q**2))) if len(q) else float("nan")


