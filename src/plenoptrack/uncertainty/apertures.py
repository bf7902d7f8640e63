"""Error against aperture radius and number of views (Hall (2019) Chapter VII.D, Figs. 73-75).

Both studies triangulate dots (or particles) of known position from subsets of their
observations and compare with the truth:

* :func:`aperture_study` -- only the views within an aperture radius ``R`` (sensor px of
  micro-image offset; ``R = 3`` is the seed's "7 pixel diameter aperture"): RMS, mean and
  standard deviation of the x, y, z error against ``R`` (Fig. 74), and of the depth error
  in depth bins against ``R`` (Fig. 75).
* :func:`views_study` -- each point triangulated from ``k`` views drawn at random from the
  ones it was seen in (Fig. 73).

The observations are a table in the format of ``calibrate fit --report``'s
``observations.csv`` (``plane, i, j, view, du_px, dv_px, X_mm, Y_mm, Z_mm, u_mm, v_mm,
s_mm, t_mm``): the calibration's own targets, or points simulated through a rig with the
seed's aperture noise models (:func:`simulated_observations`, Eq. 17, Table 6).

References
----------
.. [1] E. M. Hall, Development and uncertainty characterization of 3D particle location
   from refocused and perspective shifted plenoptic images, PhD dissertation, Auburn
   University, 2019.
"""

from __future__ import annotations

import math
from collections.abc import Sequence

import numpy as np
import pandas as pd

from plenoptrack.calibration.measure import dot_table
from plenoptrack.calibration.models.base import LightFieldModel
from plenoptrack.errors import ParameterError, PlenoptrackError
from plenoptrack.uncertainty.params import APERTURE_SCALINGS, ApertureParams
from plenoptrack.uncertainty.rig import StudyRig

__all__ = ["OBSERVATION_COLUMNS", "aperture_study", "simulated_observations", "views_study"]

OBSERVATION_COLUMNS = ("plane", "i", "j", "view", "du_px", "dv_px", "X_mm", "Y_mm", "Z_mm",
                       "u_mm", "v_mm", "s_mm", "t_mm")
AXES = ("x", "y", "z")


def simulated_observations(rig: StudyRig, *, n_points: int = ApertureParams.n_points,
                           noise_px: float = ApertureParams.noise_px,
                           scaling: str = ApertureParams.scaling, unit: str = "view",
                           seed: int = 0) -> pd.DataFrame:
    """Random points of the rig's volume seen in all its views, with aperture noise.

    Parameters
    ----------
    rig : StudyRig
    n_points : int
    noise_px : float
        ``r`` of Eq. 17: uniform noise on ``[-noise_px, noise_px]`` (``unit`` pixels).
    scaling : str
        ``uniform`` (``s += r``), ``linear`` (Eq. 17: ``s += |u / u_max| r``) or ``cubic``
        (``s += |u / u_max|^3 r``); the same for ``t`` with ``v``. ``u_max`` is the
        largest ``|u|`` of all the rig's views.
    unit : str
        ``view`` or ``sensor`` pixels.
    seed : int

    Returns
    -------
    DataFrame
        :data:`OBSERVATION_COLUMNS`, one row per point and view (point ``k`` is dot
        ``plane=0, i=k, j=0``).

    Examples
    --------
    >>> from plenoptrack.simulate import small_camera
    >>> from plenoptrack.uncertainty import thin_lens_rig
    >>> obs = simulated_observations(thin_lens_rig(small_camera()), n_points=3)
    >>> len(obs), obs["i"].nunique()
    (207, 3)
    """
    ApertureParams(scaling=scaling, noise_px=noise_px, n_points=n_points)  # checks
    rng = np.random.default_rng(seed)
    vol = np.asarray(rig.volume_mm, float)
    v = len(rig.uv_mm)
    xyz = rng.uniform(vol[:, 0], vol[:, 1], size=(n_points, 3))
    uv = np.tile(rig.uv_mm, (n_points, 1))
    xyz_r = np.repeat(xyz, v, axis=0)
    st = rig.model.project(xyz_r, uv)
    k = APERTURE_SCALINGS[scaling]
    umax = np.maximum(np.abs(rig.uv_mm).max(axis=0), 1e-300)
    scale = np.abs(uv / umax) ** k
    st = st + scale * rng.uniform(-1.0, 1.0, size=st.shape) * noise_px * rig.pixel_mm(unit)
    off = np.tile(rig.offsets_px, (n_points, 1))
    return pd.DataFrame({
        "plane": 0, "i": np.repeat(np.arange(n_points), v), "j": 0,
        "view": np.tile(np.arange(v), n_points), "du_px": off[:, 0], "dv_px": off[:, 1],
        "X_mm": xyz_r[:, 0], "Y_mm": xyz_r[:, 1], "Z_mm": xyz_r[:, 2],
        "u_mm": uv[:, 0], "v_mm": uv[:, 1], "s_mm": st[:, 0], "t_mm": st[:, 1]})


def _arrays(obs: pd.DataFrame, min_views: int):
    missing = [c for c in OBSERVATION_COLUMNS if c not in obs.columns]
    if missing:
        raise PlenoptrackError(f"observation table lacks column(s) {missing} (the "
                               "observations.csv of calibrate fit --report)")
    _, truth, uv, st = dot_table(obs, min_views=min_views)
    if not len(truth):
        raise PlenoptrackError(f"no dot is seen in {min_views} or more views")
    views = np.sort(obs.view.unique())
    rad = obs.groupby("view")[["du_px", "dv_px"]].first().loc[views]
    radius = np.hypot(rad.du_px.to_numpy(float), rad.dv_px.to_numpy(float))
    mask = np.isfinite(st).all(axis=-1)
    return truth, uv, st, mask, radius


def _stats(err: np.ndarray) -> dict:
    e = err[np.isfinite(err).all(axis=1)]
    row: dict = {"n": len(e)}
    for k, ax in enumerate(AXES):
        q = e[:, k]
        row[f"rms_{ax}_mm"] = float(np.sqrt(np.mean(q**2))) if len(q) else math.nan
        row[f"mean_{ax}_mm"] = float(q.mean()) if len(q) else math.nan
        row[f"sigma_{ax}_mm"] = float(q.std(ddof=1)) if len(q) > 1 else math.nan
    return row


def _triangulate(model: LightFieldModel, truth, uv, st, mask) -> np.ndarray:
    keep = mask.sum(axis=1) >= 2
    err = np.full(truth.shape, np.nan)
    if keep.any():
        tri = model.triangulate_many(uv[keep], st[keep], mask[keep])
        e = tri.xyz - truth[keep]
        e[~tri.converged] = np.nan
        err[keep] = e
    return err


def aperture_study(model: LightFieldModel, obs: pd.DataFrame,
                   radii_px: Sequence[float] | None = None, *,
                   depth_bins: int = ApertureParams.depth_bins
                   ) -> tuple[pd.DataFrame, pd.DataFrame]:
    """Triangulation error against the aperture radius of the views used (Figs. 74-75).

    Parameters
    ----------
    model : LightFieldModel
    obs : DataFrame
        Observations (:data:`OBSERVATION_COLUMNS`) of points of known ``X, Y, Z``.
    radii_px : sequence of float, optional
        Aperture radii, sensor px of view offset (default: every distinct non-zero view
        radius); a view is used when its radius is at most ``R`` (plus 1e-6).
    depth_bins : int
        Depth bins of the second table.

    Returns
    -------
    by_radius : DataFrame
        ``radius_px, n_views, n, rms_x_mm, mean_x_mm, sigma_x_mm, ...`` per radius.
    by_depth : DataFrame
        ``radius_px, z_mm`` (bin centre), ``n, rms_z_mm, mean_z_mm, sigma_z_mm``.

    References
    ----------
    .. [1] E. M. Hall, Development and uncertainty characterization of 3D particle location
       from refocused and perspective shifted plenoptic images, PhD dissertation, Auburn
       University, 2019.
    """
    truth, uv, st, mask, radius = _arrays(obs, 2)
    if radii_px is None:
        radii_px = np.unique(np.round(radius[radius > 0], 6))
    radii = [float(r) for r in radii_px]
    if not radii or any(not (math.isfinite(r) and r >= 0) for r in radii):
        raise ParameterError("radii_px", "must be one or more non-negative numbers")
    if depth_bins < 1:
        raise ParameterError("depth_bins", f"must be at least 1, got {depth_bins}")
    z = truth[:, 2]
    edges = np.linspace(z.min(), z.max() + 1e-9, depth_bins + 1)
    zb = np.clip(np.digitize(z, edges) - 1, 0, depth_bins - 1)
    rows, drows = [], []
    for r in radii:
        use = radius <= r + 1e-6
        err = _triangulate(model, truth, uv, st, mask & use[None, :])
        rows.append({"radius_px": r, "n_views": int(use.sum()), **_stats(err)})
        for b in range(depth_bins):
            s = _stats(err[zb == b])
            drows.append({"radius_px": r, "z_mm": 0.5 * (edges[b] + edges[b + 1]),
                          "n": s["n"], "rms_z_mm": s["rms_z_mm"], "mean_z_mm": s["mean_z_mm"],
                          "sigma_z_mm": s["sigma_z_mm"]})
    return pd.DataFrame(rows), pd.DataFrame(drows)


def views_study(model: LightFieldModel, obs: pd.DataFrame,
                counts: Sequence[int] | None = None, *, seed: int = 0) -> pd.DataFrame:
    """Triangulation error against the number of views a point is measured in (Fig. 73).

    Each point is triangulated from ``k`` of its observed views drawn at random (points
    seen in fewer than ``k`` views are left out at that ``k``).

    Parameters
    ----------
    model : LightFieldModel
    obs : DataFrame
        Observations (:data:`OBSERVATION_COLUMNS`).
    counts : sequence of int, optional
        Numbers of views (default 3, 5, 10, 20, 40 and all, up to the most views seen).
    seed : int

    Returns
    -------
    DataFrame
        ``n_views, n, rms_x_mm, mean_x_mm, sigma_x_mm, ...`` per count.
    """
    truth, uv, st, mask, _ = _arrays(obs, 2)
    most = int(mask.sum(axis=1).max())
    if counts is None:
        counts = sorted({c for c in (3, 5, 10, 20, 40) if c < most} | {most})
    counts = [int(c) for c in counts]
    if not counts or min(counts) < 2:
        raise ParameterError("counts", "must be one or more numbers of views >= 2")
    rng = np.random.default_rng(seed)
    rows = []
    for k in counts:
        have = mask.sum(axis=1) >= k
        key = np.where(mask, rng.random(mask.shape), np.inf)
        rank = np.argsort(np.argsort(key, axis=1), axis=1)
        sub = mask & (rank < k) & have[:, None]
        err = _triangulate(model, truth, uv, st, sub)
        rows.append({"n_views": k, **_stats(err)})
    return pd.DataFrame(rows)
