"""Monte-Carlo propagation of centroid errors through a calibration (Hall (2019) VII.G).

Random points are drawn uniformly in a volume, projected through the rig's model to the
microlens-plane positions ``(s, t)`` of every view (``model.project``), a noise model is
added to ``(s, t)``, and the points are triangulated again with the project's own
triangulation (:meth:`LightFieldModel.triangulate_many`, Hall (2019) Table 14). The error
is the triangulated minus the true position, per axis. Noise models (seed Table 7):

``uniform``
    ``s, t`` each get independent uniform noise on ``[-n, n]`` (n the level).
``direction``
    as ``uniform`` with the ``t`` noise ``t_factor`` times the ``s`` noise (seed: 5); the
    level is that of ``s``.
``spatial``
    spatially radial error, Eq. 24: ``s += (x / x_max) n``, ``t += (y / y_max) n``
    (``x, y`` the point's position, ``x_max, y_max`` the volume's half extents).
``angular``
    angularly radial error, Eq. 25: ``s += (u / u_max) n``, ``t += (v / v_max) n`` (``u,
    v`` the view's aperture position).
``depth``
    ``uniform`` noise over an extended volume (default: three times the depth range),
    for the error against depth (Figs. 89-90).

At each level the RMS error per axis is reported, and ``e = a n^b`` (Eqs. 18-20) is fitted
by least squares in log-log to the levels whose error stands clear (100 times) of the
noise-free floor -- the triangulation's own numerical error.

References
----------
.. [1] E. M. Hall, Development and uncertainty characterization of 3D particle location
   from refocused and perspective shifted plenoptic images, PhD dissertation, Auburn
   University, 2019.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
import pandas as pd

from plenoptrack.errors import ParameterError
from plenoptrack.uncertainty.params import NOISE_MODELS, PropagationParams
from plenoptrack.uncertainty.rig import StudyRig

__all__ = ["Propagation", "add_noise", "fit_power_law", "propagate", "triangulation_errors"]

AXES = ("x", "y", "z")


@dataclass
class Propagation:
    """Result of :func:`propagate`.

    Attributes
    ----------
    params : PropagationParams
    levels : DataFrame
        One row per level: ``level_px``, ``err_x_mm``, ``err_y_mm``, ``err_z_mm`` (RMS
        error), ``mean_x_mm`` ... (mean error), ``sigma_x_mm`` ... (standard deviation),
        ``n_points`` (triangulated points).
    fit : dict
        ``{"x": {"a": .., "b": ..}, "y": .., "z": ..}`` of ``e = a n^b`` (n in px, e in mm;
        NaN where fewer than two levels stand clear of the floor).
    floor_mm : (3,) ndarray
        RMS error of noise-free input per axis, mm.
    points : DataFrame
        Per point at the largest level: ``x_mm, y_mm, z_mm`` (truth), ``dx_mm, dy_mm,
        dz_mm`` (error), for the error maps of Figs. 85-90.
    by_depth : DataFrame
        RMS error per axis in depth bins at the largest level: ``z_mm`` (bin centre),
        ``n``, ``err_x_mm``, ``err_y_mm``, ``err_z_mm``.
    n_views : int
    """

    params: PropagationParams
    levels: pd.DataFrame
    fit: dict
    floor_mm: np.ndarray
    points: pd.DataFrame
    by_depth: pd.DataFrame
    n_views: int

    def to_dict(self) -> dict:
        """The JSON object of ``uncertainty propagate --json`` (NaN as None)."""
        def clean(v):
            return None if not math.isfinite(v) else float(v)

        out = {"noise": self.params.noise, "unit": self.params.unit,
               "n_points": self.params.n_points, "n_views": self.n_views,
               "levels_px": [float(v) for v in self.levels["level_px"]]}
        for ax in AXES:
            out[f"err_{ax}_mm"] = [clean(v) for v in self.levels[f"err_{ax}_mm"]]
        out["fit"] = {ax: {k: clean(v) for k, v in self.fit[ax].items()} for ax in AXES}
        out["floor_mm"] = {ax: clean(v) for ax, v in zip(AXES, self.floor_mm, strict=True)}
        return out


def add_noise(st: np.ndarray, uv: np.ndarray, xyz: np.ndarray, level_mm: float, noise: str,
              rng: np.random.Generator, *, t_factor: float = 5.0,
              half_extent_mm: np.ndarray | None = None) -> np.ndarray:
    """``st`` (P, V, 2, mm) with one of the seed's noise models added (Table 7, Eqs. 24-25).

    Parameters
    ----------
    st : (P, V, 2) microlens-plane positions, mm.
    uv : (V, 2) aperture positions of the views, mm.
    xyz : (P, 3) the points, mm.
    level_mm : float
        Noise level on the microlens plane, mm.
    noise : str
        One of :data:`NOISE_MODELS`.
    rng : numpy Generator
    t_factor : float
        ``direction``: t noise over s noise.
    half_extent_mm : (3,) array, optional
        ``spatial``: ``x_max, y_max`` (default: the largest ``|x|``, ``|y|``).

    Returns
    -------
    (P, V, 2) ndarray

    Examples
    --------
    >>> rng = np.random.default_rng(0)
    >>> st = np.zeros((1, 2, 2)); uv = np.array([[-1.0, 0.0], [2.0, 4.0]])
    >>> add_noise(st, uv, np.zeros((1, 3)), 0.1, "angular", rng)[0].tolist()
    [[-0.05, 0.0], [0.1, 0.1]]
    """
    if noise not in NOISE_MODELS:
        raise ParameterError("noise", f"must be one of {', '.join(NOISE_MODELS)}, got "
                             f"{noise!r}")
    st = np.array(st, dtype=float)
    p, v, _ = st.shape
    if noise in ("uniform", "depth", "direction"):
        e = rng.uniform(-level_mm, level_mm, size=st.shape)
        if noise == "direction":
            e[..., 1] *= t_factor
        return st + e
    if noise == "spatial":
        ext = np.abs(xyz).max(axis=0) if half_extent_mm is None else np.asarray(half_extent_mm)
        scale = xyz[:, :2] / np.maximum(ext[:2], 1e-300)  # (P, 2), Eq. 24
        return st + scale[:, None, :] * level_mm
    umax = np.maximum(np.abs(uv).max(axis=0), 1e-300)  # Eq. 25
    return st + (uv / umax)[None, :, :] * level_mm


def triangulation_errors(rig: StudyRig, xyz: np.ndarray, st: np.ndarray, *,
                         reject: bool = True) -> np.ndarray:
    """Triangulated minus true position (P, 3, mm) of points observed at ``st`` (P, V, 2)
    in all of ``rig``'s views; NaN where the triangulation did not converge."""
    p, v = st.shape[:2]
    uv = np.broadcast_to(rig.uv_mm[None], (p, v, 2))
    tri = rig.model.triangulate_many(uv, st, reject=reject)
    err = tri.xyz - xyz
    err[~tri.converged] = np.nan
    return err


def fit_power_law(levels: np.ndarray, err: np.ndarray, floor: float) -> dict:
    """``e = a n^b`` fitted in log-log to the levels with ``e > 100 floor`` (Eqs. 18-20).

    Examples
    --------
    >>> n = np.logspace(-3, 0, 5)
    >>> f = fit_power_law(n, 0.1 * n, 1e-12)
    >>> round(f["a"], 6), round(f["b"], 6)
    (0.1, 1.0)
    """
    levels, err = np.asarray(levels, float), np.asarray(err, float)
    ok = (levels > 0) & np.isfinite(err) & (err > 100.0 * max(floor, 1e-300))
    if ok.sum() < 2:
        return {"a": math.nan, "b": math.nan}
    b, loga = np.polyfit(np.log(levels[ok]), np.log(err[ok]), 1)
    return {"a": float(np.exp(loga)), "b": float(b)}


def _depth_table(xyz: np.ndarray, err: np.ndarray, vol: np.ndarray, bins: int) -> pd.DataFrame:
    edges = np.linspace(vol[2, 0], vol[2, 1], bins + 1)
    k = np.clip(np.digitize(xyz[:, 2], edges) - 1, 0, bins - 1)
    rows = []
    for b in range(bins):
        e = err[(k == b) & np.isfinite(err).all(axis=1)]
        rms = np.sqrt((e**2).mean(axis=0)) if len(e) else np.full(3, np.nan)
        rows.append({"z_mm": 0.5 * (edges[b] + edges[b + 1]), "n": len(e),
                     **{f"err_{a}_mm": float(r) for a, r in zip(AXES, rms, strict=True)}})
    return pd.DataFrame(rows)


def propagate(rig: StudyRig, params: PropagationParams | None = None) -> Propagation:
    """Monte-Carlo error propagation from ``(s, t)`` noise to ``(x, y, z)`` error.

    Parameters
    ----------
    rig : StudyRig
        Model, views and volume (:func:`~plenoptrack.uncertainty.thin_lens_rig` or
        :func:`~plenoptrack.uncertainty.rig_from_calibration`).
    params : PropagationParams, optional

    Returns
    -------
    Propagation

    Examples
    --------
    >>> from plenoptrack.simulate import small_camera
    >>> from plenoptrack.uncertainty import thin_lens_rig
    >>> res = propagate(thin_lens_rig(small_camera()),
    ...                 PropagationParams(levels_px=(0.001, 0.01, 0.1, 1.0), n_points=500))
    >>> abs(res.fit["z"]["b"] - 1.0) < 0.05   # error linear in the noise (Eqs. 18-20)
    True

    References
    ----------
    .. [1] E. M. Hall, Development and uncertainty characterization of 3D particle location
       from refocused and perspective shifted plenoptic images, PhD dissertation, Auburn
       University, 2019.
    """
    prm = params if params is not None else PropagationParams()
    vol = np.asarray(rig.volume_mm, dtype=float)
    if prm.noise == "depth":
        zc, zh = vol[2].mean(), 0.5 * (vol[2, 1] - vol[2, 0]) * prm.depth_factor
        vol = vol.copy()
        vol[2] = (zc - zh, zc + zh)
    rng = np.random.default_rng(prm.seed)
    n, v = prm.n_points, len(rig.uv_mm)
    pix = rig.pixel_mm(prm.unit)
    half = np.abs(vol).max(axis=1)

    def sample():
        xyz = rng.uniform(vol[:, 0], vol[:, 1], size=(n, 3))
        st = rig.model.project(np.repeat(xyz, v, axis=0), np.tile(rig.uv_mm, (n, 1)))
        return xyz, st.reshape(n, v, 2)

    xyz, st = sample()
    e0 = triangulation_errors(rig, xyz, st, reject=prm.reject)
    floor = np.sqrt(np.nanmean(e0**2, axis=0))
    rows, err = [], e0
    for level in prm.levels_px:
        xyz, st = sample()
        noisy = add_noise(st, rig.uv_mm, xyz, level * pix, prm.noise, rng,
                          t_factor=prm.t_factor, half_extent_mm=half)
        err = triangulation_errors(rig, xyz, noisy, reject=prm.reject)
        ok = np.isfinite(err).all(axis=1)
        e = err[ok]
        row = {"level_px": level, "n_points": int(ok.sum())}
        for k, ax in enumerate(AXES):
            row[f"err_{ax}_mm"] = float(np.sqrt((e[:, k] ** 2).mean())) if len(e) else math.nan
            row[f"mean_{ax}_mm"] = float(e[:, k].mean()) if len(e) else math.nan
            row[f"sigma_{ax}_mm"] = float(e[:, k].std(ddof=1)) if len(e) > 1 else math.nan
        rows.append(row)
    table = pd.DataFrame(rows)
    fit = {ax: fit_power_law(table["level_px"].to_numpy(), table[f"err_{ax}_mm"].to_numpy(),
                             float(floor[k])) for k, ax in enumerate(AXES)}
    points = pd.DataFrame({"x_mm": xyz[:, 0], "y_mm": xyz[:, 1], "z_mm": xyz[:, 2],
                           "dx_mm": err[:, 0], "dy_mm": err[:, 1], "dz_mm": err[:, 2]})
    return Propagation(prm, table, fit, floor, points,
                       _depth_table(xyz, err, vol, prm.depth_bins), v)
