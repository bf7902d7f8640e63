"""The static-field translation experiment (Hall (2019) Chapters IV.D and VI.A).

A static particle field is moved along the depth axis by known traverse steps and
located in every frame. The particles are followed through the frames
(:func:`follow_particles`: with the known traverse taken off, the field is static, and
:func:`plenoptrack.track.link` links it), and per particle (:func:`translation_errors`):

* a preliminary linear fit of measured ``z`` against the traverse ``T``; measurements
  farther than ``outlier_mm`` (the seed: 5 mm) from it are outliers;
* a fit of the rest with the slope forced to 1, ``z = T + c``: the depth error is
  ``z - (T + c)`` (the offset ``c`` is unknown -- the particle's place in the field);
* the in-plane errors are the deviations of ``x`` and ``y`` from their mean.

:func:`binned_statistics` gives the mean error and its standard deviation with 99 %
confidence intervals (Student t for the mean, chi-square for sigma) in bins of depth
(Figs. 33-35) or of the locate confidence (Fig. 49); :func:`normalise` divides the
depth errors by ``dz`` (Eq. 10), in-plane errors by ``dx`` (Eq. 11) and the depth by
``z_N`` (``z < 0``) or ``z_F`` (``z > 0``) (Eq. 13), as the seed's normalised figures.
The depth of a measurement in these bins is its fitted depth ``T + c``.

Sign convention: ``traverse_mm`` is the displacement of the particle field along +Z
(away from the camera) at that frame, so a particle's depth is ``z0 + traverse_mm``.

References
----------
.. [1] E. M. Hall, Development and uncertainty characterization of 3D particle location
   from refocused and perspective shifted plenoptic images, PhD dissertation, Auburn
   University, 2019.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np
import pandas as pd

from plenoptrack.camera import Resolution
from plenoptrack.errors import ParameterError, PlenoptrackError
from plenoptrack.uncertainty.params import TranslationParams

__all__ = ["Translation", "binned_statistics", "follow_particles", "normalise",
           "translation_analysis", "translation_errors"]

AXES = ("x", "y", "z")


def follow_particles(frames: Sequence[pd.DataFrame], traverse_mm: Sequence[float], *,
                     search_range_mm=None, rig=None,
                     memory: int = TranslationParams.memory,
                     rig_radii: tuple[float, float] = TranslationParams.rig_radii
                     ) -> pd.DataFrame:
    """Follow a translated static field through its frames.

    Parameters
    ----------
    frames : list of DataFrames
        Particle tables (``x_mm, y_mm, z_mm`` and any other columns), one per frame.
    traverse_mm : sequence of float
        The field's displacement along +Z at each frame, mm.
    search_range_mm, rig, memory, rig_radii
        As :func:`plenoptrack.track.link` (``rig``: a Camera, Resolution or calibration
        that sets the search range, ``rig_radii`` times its dx, dx, dz, when none is
        given).

    Returns
    -------
    DataFrame
        One row per detection: ``particle, frame, traverse_mm, x_mm, y_mm, z_mm`` (as
        measured) and the tables' other columns.
    """
    from plenoptrack.track import link

    traverse = np.asarray(traverse_mm, dtype=float)
    if len(frames) != len(traverse):
        raise PlenoptrackError(f"{len(frames)} frames but {len(traverse)} traverse positions")
    if len(frames) < 2:
        raise PlenoptrackError("the translation experiment needs at least 2 frames")
    static = []
    for k, (f, t) in enumerate(zip(frames, traverse, strict=True)):
        missing = [c for c in ("x_mm", "y_mm", "z_mm") if c not in f.columns]
        if missing:
            raise PlenoptrackError(f"frame {k} lacks column(s) {missing}")
        g = f.drop(columns=[c for c in ("frame", "t_s", "particle") if c in f.columns])
        static.append(g.assign(z_measured_mm=g["z_mm"], z_mm=g["z_mm"] - t,
                               traverse_mm=t))
    tracks = link(static, dt_s=1.0, search_range_mm=search_range_mm, rig=rig, memory=memory,
                  predictor="none", method="optimal", rig_radii=tuple(rig_radii))
    tracks["z_mm"] = tracks.pop("z_measured_mm")
    keep = ["particle", "frame", "traverse_mm", "x_mm", "y_mm", "z_mm"]
    drop = {"t_s", "u_mm_s", "v_mm_s", "w_mm_s"}
    rest = [c for c in tracks.columns if c not in keep and c not in drop]
    return tracks[keep + rest].reset_index(drop=True)


def translation_errors(tracks: pd.DataFrame, params: TranslationParams | None = None
                       ) -> pd.DataFrame:
    """Per-measurement errors of a followed translated field (the seed's Fig. 31 fit).

    Parameters
    ----------
    tracks : DataFrame
        ``particle, traverse_mm, x_mm, y_mm, z_mm`` (:func:`follow_particles`).
    params : TranslationParams, optional

    Returns
    -------
    DataFrame
        The input with ``z_fit_mm`` (``T + c``), ``err_x_mm, err_y_mm, err_z_mm`` and
        ``outlier`` (bool: farther than ``outlier_mm`` from the preliminary fit, or of a
        particle with fewer than ``min_frames`` inliers; not used in statistics).

    Examples
    --------
    >>> t = pd.DataFrame({"particle": 0, "traverse_mm": [0.0, 1.0, 2.0, 3.0],
    ...                   "x_mm": 1.0, "y_mm": 2.0, "z_mm": [5.1, 5.9, 7.1, 7.9]})
    >>> translation_errors(t)["err_z_mm"].round(3).tolist()
    [0.1, -0.1, 0.1, -0.1]
    """
    prm = params if params is not None else TranslationParams()
    need = ("particle", "traverse_mm", "x_mm", "y_mm", "z_mm")
    missing = [c for c in need if c not in tracks.columns]
    if missing:
        raise PlenoptrackError(f"track table lacks column(s) {missing}")
    out = tracks.copy()
    cols = {c: np.full(len(out), np.nan) for c in ("z_fit_mm", "err_x_mm", "err_y_mm",
                                                   "err_z_mm")}
    outlier = np.ones(len(out), dtype=bool)
    pos = out.groupby("particle").indices
    t_all = out["traverse_mm"].to_numpy(float)
    xyz_all = out[["x_mm", "y_mm", "z_mm"]].to_numpy(float)
    for rows in pos.values():
        t, xyz = t_all[rows], xyz_all[rows]
        ok = np.isfinite(xyz).all(axis=1)
        if ok.sum() < prm.min_frames:
            continue
        if np.ptp(t[ok]) > 0:
            b, a = np.polyfit(t[ok], xyz[ok, 2], 1)
            ok &= np.abs(xyz[:, 2] - (a + b * t)) <= prm.outlier_mm
        if ok.sum() < prm.min_frames:
            continue
        c = float(np.mean(xyz[ok, 2] - t[ok]))  # slope forced to 1
        cols["z_fit_mm"][rows] = t + c
        cols["err_z_mm"][rows] = xyz[:, 2] - (t + c)
        cols["err_x_mm"][rows] = xyz[:, 0] - xyz[ok, 0].mean()
        cols["err_y_mm"][rows] = xyz[:, 1] - xyz[ok, 1].mean()
        outlier[rows] = ~ok
    for k, v in cols.items():
        out[k] = v
    out["outlier"] = outlier
    return out


def _interval_mean(m: float, s: float, n: int, level: float) -> tuple[float, float]:
    from scipy.stats import t as student

    if n < 2:
        return math.nan, math.nan
    h = float(student.ppf(0.5 + level / 2, n - 1)) * s / math.sqrt(n)
    return m - h, m + h


def _interval_sigma(s: float, n: int, level: float) -> tuple[float, float]:
    from scipy.stats import chi2

    if n < 2:
        return math.nan, math.nan
    k = n - 1
    lo = math.sqrt(k * s * s / float(chi2.ppf(0.5 + level / 2, k)))
    hi = math.sqrt(k * s * s / float(chi2.ppf(0.5 - level / 2, k)))
    return lo, hi


def binned_statistics(errors: pd.DataFrame, by: str = "z_fit_mm",
                      bins: int = TranslationParams.z_bins, *,
                      level: float = TranslationParams.confidence_level,
                      edges: np.ndarray | None = None) -> pd.DataFrame:
    """Mean and standard deviation of the errors in bins of ``by``, with intervals.

    Parameters
    ----------
    errors : DataFrame
        :func:`translation_errors` output (outliers are left out).
    by : str
        The column binned (``z_fit_mm`` for Figs. 33-35, ``confidence`` for Fig. 49).
    bins : int
        Equal-width bins over the column's range (or ``edges``).
    level : float
        Confidence level of the intervals (0.99: the seed's).

    Returns
    -------
    DataFrame
        ``<by>`` (bin centre), ``n``, and per axis ``mean_<a>_mm, mean_<a>_lo_mm,
        mean_<a>_hi_mm`` (Student-t interval), ``sigma_<a>_mm, sigma_<a>_lo_mm,
        sigma_<a>_hi_mm`` (chi-square interval), ``rms_<a>_mm``.
    """
    if by not in errors.columns:
        raise PlenoptrackError(f"error table has no column {by!r}")
    e = errors[~errors["outlier"].astype(bool)]
    e = e[np.isfinite(e[by].to_numpy(float))]
    v = e[by].to_numpy(float)
    if edges is None:
        lo, hi = (float(v.min()), float(v.max())) if len(v) else (0.0, 1.0)
        edges = np.linspace(lo, hi + 1e-9 * max(1.0, abs(hi)), bins + 1)
    k = np.clip(np.digitize(v, edges) - 1, 0, len(edges) - 2)
    rows = []
    for b in range(len(edges) - 1):
        g = e[k == b]
        row: dict = {by: 0.5 * (edges[b] + edges[b + 1]), "n": len(g)}
        for a in AXES:
            q = g[f"err_{a}_mm"].to_numpy(float)
            m = float(q.mean()) if len(q) else math.nan
            s = float(q.std(ddof=1)) if len(q) > 1 else math.nan
            row[f"mean_{a}_mm"] = m
            row[f"mean_{a}_lo_mm"], row[f"mean_{a}_hi_mm"] = _interval_mean(m, s, len(q), level)
            row[f"sigma_{a}_mm"] = s
            row[f"sigma_{a}_lo_mm"], row[f"sigma_{a}_hi_mm"] = _interval_sigma(s, len(q), level)
            row[f"rms_{a}_mm"] = float(np.sqrt(np.mean(q**2))) if len(q) else math.nan
        rows.append(row)
    return pd.DataFrame(rows)


def normalise(table: pd.DataFrame, res: Resolution, by: str = "z_fit_mm") -> pd.DataFrame:
    """:func:`binned_statistics` normalised as the seed's right-hand figures: depth
    errors by ``dz``, in-plane errors by ``dx``, the depth ``by`` by ``z_N`` (negative
    side, so ``z / |z_N|`` runs to -1 at the near limit) or ``z_F`` (Figs. 33-35)."""
    out = pd.DataFrame({"z_norm": np.where(table[by] < 0, table[by] / abs(res.z_near_mm),
                                           table[by] / res.z_far_mm), "n": table["n"]})
    for a, scale in (("x", res.dx_mm), ("y", res.dx_mm), ("z", res.dz_mm)):
        unit = "dz" if a == "z" else "dx"
        for stat in ("mean", "sigma"):
            for part in ("", "_lo", "_hi"):
                out[f"{stat}_{a}{part}_{unit}"] = table[f"{stat}_{a}{part}_mm"] / scale
    return out


@dataclass
class Translation:
    """Result of :func:`translation_analysis`.

    Attributes
    ----------
    errors : DataFrame
        Per measurement (:func:`translation_errors`).
    by_depth, by_depth_normalised, by_confidence : DataFrame
        :func:`binned_statistics` in depth bins, the same normalised
        (:func:`normalise`), and in confidence bins (empty without a ``confidence``
        column).
    summary : dict
        ``n_particles, n_measurements, n_outliers``, ``mean_<a>_mm`` and
        ``sigma_<a>_mm`` over all inlier measurements, and with a resolution ``dz_mm,
        dx_mm, z_near_mm, z_far_mm, sigma_z_dz, sigma_x_dx, sigma_y_dx``.
    """

    errors: pd.DataFrame
    by_depth: pd.DataFrame
    by_depth_normalised: pd.DataFrame | None
    by_confidence: pd.DataFrame
    summary: dict


def translation_analysis(frames: Sequence[pd.DataFrame], traverse_mm: Sequence[float], *,
                         resolution: Resolution | None = None,
                         params: TranslationParams | None = None) -> Translation:
    """Follow, fit and summarise a translation series (Hall (2019) Chapters IV.D, VI.A).

    Parameters
    ----------
    frames : list of DataFrames
        Particle tables, one per frame (``x_mm, y_mm, z_mm``; ``confidence`` if present).
    traverse_mm : sequence of float
        The field's displacement along +Z at each frame, mm.
    resolution : Resolution, optional
        The rig's theory (:meth:`plenoptrack.camera.Camera.resolution`): the default
        linking search range and the normalisations.
    params : TranslationParams, optional

    Returns
    -------
    Translation

    References
    ----------
    .. [1] E. M. Hall, Development and uncertainty characterization of 3D particle location
       from refocused and perspective shifted plenoptic images, PhD dissertation, Auburn
       University, 2019.
    """
    prm = params if params is not None else TranslationParams()
    if prm.search_range_mm is None and resolution is None:
        raise ParameterError("search_range_mm", "is needed without the rig's resolution")
    tracks = follow_particles(frames, traverse_mm, search_range_mm=prm.search_range_mm,
                              rig=resolution, memory=prm.memory, rig_radii=prm.rig_radii)
    err = translation_errors(tracks, prm)
    by_depth = binned_statistics(err, "z_fit_mm", prm.z_bins, level=prm.confidence_level)
    norm = normalise(by_depth, resolution) if resolution is not None else None
    by_conf = pd.DataFrame()
    if "confidence" in err.columns and np.isfinite(err["confidence"].to_numpy(float)).any():
        by_conf = binned_statistics(err, "confidence", prm.confidence_bins,
                                    level=prm.confidence_level)
    good = err[~err["outlier"]]
    summary: dict = {"n_particles": int(good["particle"].nunique()),
                     "n_measurements": int(len(good)),
                     "n_outliers": int(err["outlier"].sum()), "n_frames": len(frames),
                     "outlier_mm": prm.outlier_mm}
    for a in AXES:
        q = good[f"err_{a}_mm"].to_numpy(float)
        summary[f"mean_{a}_mm"] = float(q.mean()) if len(q) else math.nan
        summary[f"sigma_{a}_mm"] = float(q.std(ddof=1)) if len(q) > 1 else math.nan
    if resolution is not None:
        summary.update(dz_mm=resolution.dz_mm, dx_mm=resolution.dx_mm,
                       z_near_mm=resolution.z_near_mm, z_far_mm=resolution.z_far_mm,
                       sigma_z_dz=summary["sigma_z_mm"] / resolution.dz_mm,
                       sigma_x_dx=summary["sigma_x_mm"] / resolution.dx_mm,
                       sigma_y_dx=summary["sigma_y_mm"] / resolution.dx_mm)
    return Translation(err, by_depth, norm, by_conf, summary)
