"""Calibration residual analysis (Hall (2019) Chapter VII.C-D, Figs. 67-72).

The residual of an observation is the calibration's ``(s, t)`` of a dot's known
``(X, Y, Z)`` seen through its view's ``(u, v)`` minus the measured ``(s, t)`` -- the
discrepancy of Hall (2019) Chapter VII.C. What ``calibrate fit --report`` computes is
reused, not recomputed: :func:`plenoptrack.calibration.diagnose` gives the RMS residual
per target depth and per view and the leave-one-plane-out errors (read from the report's
``heldout_errors.csv`` when there is one); this module adds the seed's statistics --
the mean of ``|residual|`` and the standard deviation of the residual, in pixels, per
depth (Figs. 67-68), per view radius (Figs. 69-72) and per field position.

References
----------
.. [1] E. M. Hall, Development and uncertainty characterization of 3D particle location
   from refocused and perspective shifted plenoptic images, PhD dissertation, Auburn
   University, 2019.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import pandas as pd

from plenoptrack.calibration.diagnostics import Diagnostics, diagnose
from plenoptrack.calibration.models.base import LightFieldModel
from plenoptrack.camera import Camera
from plenoptrack.errors import ParameterError, PlenoptrackError

__all__ = ["ResidualAnalysis", "observation_residuals", "residual_analysis"]

NEEDED = ("plane", "i", "j", "view", "du_px", "dv_px", "X_mm", "Y_mm", "Z_mm", "u_mm",
          "v_mm", "s_mm", "t_mm")


@dataclass
class ResidualAnalysis:
    """Result of :func:`residual_analysis`.

    Attributes
    ----------
    diagnostics : Diagnostics
        What ``calibrate fit --report`` computes (RMS by depth and view, held-out errors,
        summary).
    by_depth : DataFrame
        Per target plane: ``Z_mm, n, rms_s_mm, rms_t_mm, rms_mm`` (the report's) and
        ``mean_abs_s_px, mean_abs_t_px, sigma_s_px, sigma_t_px`` (Figs. 67-68).
    by_radius : DataFrame
        Per view radius (sensor px of view offset): ``radius_px, n_views, n,
        mean_abs_s_px, mean_abs_t_px, sigma_s_px, sigma_t_px, rms_px`` (Figs. 69-72).
    by_field : DataFrame
        Per field-position cell: ``X_mm, Y_mm`` (cell centre), ``n, rms_px``.
    heldout : DataFrame
        Leave-one-plane-out errors: ``Z_mm, n_dots, rms_x_mm, rms_y_mm, rms_z_mm,
        mean_z_mm``.
    pixel_mm : float
        The pixel the ``_px`` columns are in, mm on the microlens plane.
    """

    diagnostics: Diagnostics
    by_depth: pd.DataFrame
    by_radius: pd.DataFrame
    by_field: pd.DataFrame
    heldout: pd.DataFrame
    pixel_mm: float

    def summary(self) -> dict:
        """The report's summary plus the largest and overall residual statistics, px."""
        d = dict(self.diagnostics.summary)
        h = self.heldout
        if len(h):
            w = h["n_dots"].to_numpy(float)
            for a in ("x", "y", "z"):
                d[f"heldout_rms_{a}_mm"] = float(np.sqrt(np.average(
                    h[f"rms_{a}_mm"].to_numpy(float) ** 2, weights=w)))
        d["pixel_mm"] = self.pixel_mm
        d["rms_residual_px"] = d["rms_residual_mm"] / self.pixel_mm
        d["max_sigma_s_px"] = float(self.by_radius["sigma_s_px"].max())
        d["max_sigma_t_px"] = float(self.by_radius["sigma_t_px"].max())
        return d


def observation_residuals(model: LightFieldModel, obs: pd.DataFrame) -> np.ndarray:
    """(N, 2) residuals, calibration minus measured ``(s, t)``, mm, of each observation."""
    missing = [c for c in NEEDED if c not in obs.columns]
    if missing:
        raise PlenoptrackError(f"observation table lacks column(s) {missing} (the "
                               "observations.csv of calibrate fit --report)")
    xyz = obs[["X_mm", "Y_mm", "Z_mm"]].to_numpy(float)
    return model.project(xyz, obs[["u_mm", "v_mm"]].to_numpy(float)) - obs[
        ["s_mm", "t_mm"]].to_numpy(float)


def _stats(g: pd.DataFrame) -> pd.Series:
    return pd.Series({"n": len(g), "mean_abs_s_px": g.rs.abs().mean(),
                      "mean_abs_t_px": g.rt.abs().mean(),
                      "sigma_s_px": g.rs.std(ddof=1) if len(g) > 1 else np.nan,
                      "sigma_t_px": g.rt.std(ddof=1) if len(g) > 1 else np.nan,
                      "rms_px": float(np.sqrt(((g.rs**2 + g.rt**2) / 2).mean()))})


def residual_analysis(model: LightFieldModel, obs: pd.DataFrame, *, method: str,
                      pixel_mm: float, order: int | None = 3, camera: Camera | None = None,
                      heldout: bool | pd.DataFrame = True, field_bins: int = 6,
                      ) -> ResidualAnalysis:
    """Residuals of a calibration by depth, view radius and field position (Figs. 67-72).

    Parameters
    ----------
    model : LightFieldModel
        The fitted calibration.
    obs : DataFrame
        Its dot observations (``observations.csv`` of ``calibrate fit --report``).
    method : str
        The calibration method (for the held-out re-fits).
    pixel_mm : float
        The pixel of the ``_px`` statistics, mm on the microlens plane (a view pixel: the
        microlens pitch).
    order : int, optional
        Polynomial order of the calibration (held-out re-fits).
    camera : Camera, optional
        Optics for the held-out re-fits (thin lens, VDW).
    heldout : bool or DataFrame
        Compute the leave-one-plane-out errors (:func:`~plenoptrack.calibration.heldout_errors`),
        or use this table (the report's ``heldout_errors.csv``).
    field_bins : int
        Cells per side of the field-position table.

    Returns
    -------
    ResidualAnalysis

    References
    ----------
    .. [1] E. M. Hall, Development and uncertainty characterization of 3D particle location
       from refocused and perspective shifted plenoptic images, PhD dissertation, Auburn
       University, 2019.
    """
    if not pixel_mm > 0:
        raise ParameterError("pixel_mm", f"must be positive, got {pixel_mm}")
    if field_bins < 1:
        raise ParameterError("field_bins", f"must be at least 1, got {field_bins}")
    res = observation_residuals(model, obs) / pixel_mm
    given = heldout if isinstance(heldout, pd.DataFrame) else None
    diag = diagnose(model, obs, method=method, order=order or 3, camera=camera,
                    heldout=bool(heldout) if given is None else False)
    ho = given if given is not None else diag.heldout
    r = obs.assign(rs=res[:, 0], rt=res[:, 1],
                   radius_px=np.round(np.hypot(obs.du_px, obs.dv_px), 6))
    per_plane = r.groupby("plane").apply(_stats, include_groups=False)
    per_plane["Z_mm"] = r.groupby("plane").Z_mm.median()
    extra = per_plane.sort_values("Z_mm").reset_index(drop=True).drop(columns=["n", "rms_px"])
    by_depth = pd.concat([diag.by_depth.reset_index(drop=True),
                          extra.drop(columns=["Z_mm"])], axis=1)
    by_radius = r.groupby("radius_px").apply(_stats, include_groups=False).reset_index()
    by_radius["n"] = by_radius["n"].astype(int)
    by_radius.insert(1, "n_views", r.groupby("radius_px").view.nunique().to_numpy())
    ex = np.linspace(r.X_mm.min(), r.X_mm.max() + 1e-9, field_bins + 1)
    ey = np.linspace(r.Y_mm.min(), r.Y_mm.max() + 1e-9, field_bins + 1)
    cx = np.clip(np.digitize(r.X_mm, ex) - 1, 0, field_bins - 1)
    cy = np.clip(np.digitize(r.Y_mm, ey) - 1, 0, field_bins - 1)
    f = r.assign(cx=cx, cy=cy).groupby(["cy", "cx"]).apply(_stats, include_groups=False)
    f = f.reset_index()
    by_field = pd.DataFrame({"X_mm": 0.5 * (ex[f.cx] + ex[f.cx + 1]),
                             "Y_mm": 0.5 * (ey[f.cy] + ey[f.cy + 1]),
                             "n": f.n.astype(int), "rms_px": f.rms_px})
    return ResidualAnalysis(diag, by_depth, by_radius, by_field, ho, float(pixel_mm))
