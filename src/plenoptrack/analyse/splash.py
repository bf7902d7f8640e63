"""Drop-impact statistics from tracked secondary droplets (Hall (2019) Chapter VIII.A).

Input: a tracks table (``plenoptrack track``, or any table with ``particle, frame, t_s,
x_mm, y_mm, z_mm`` and ``diameter_mm``), the impact point ``c`` and time, and the fluid.
Time since impact is ``t = t_s - t_impact``; rows with ``t < 0`` are before the impact
(the impacting drop), the others secondary droplets.

* **Initial drop** (Table 8): diameter ``d0`` (the median ``diameter_mm`` of the drop's
  track) and velocity ``V0`` (the derivative, at the drop's last frame before the
  impact, of a straight-line fit of its positions against time -- a parabola with four
  frames or more), or both given as options.
* **Weber number** (Eq. 26) ``We = rho V0^2 d0 / sigma`` and **non-dimensional time**
  (Eq. 27) ``tau = t V0 / d0``, SI units inside (``rho`` kg/m^3, ``sigma`` N/m).
* **Secondary diameters** (Fig. 91): one diameter per droplet track (its median), their
  histogram and mean ``d_bar`` (and ``d_bar / d0``).
* **Displacements** (Fig. 92): for consecutive rows of a droplet's track, the
  displacement ``(dx, dy, dz)`` over ``dt`` against the distance components
  ``(x - x_c, y - y_c, z - z_c)`` at the first row. Per component a linear fit
  ``dx / dt = m (x - x_c) + q``; the **model error** ``sigma_x`` (Table 8) is the RMS of
  ``dx - dt (m (x - x_c) + q)``, the measured displacement minus the one the fit
  predicts at the measured position (mm; also in mm/s).
* **Radial velocity law**: ``dp / dt = (a r + b) r_hat + G`` (``r`` the distance from
  ``c``, ``r_hat`` its direction, ``G`` a uniform drift such as the ``g dt / 2`` that
  gravity adds to a displacement), least squares over the three components, weighted by
  each component's residual variance (depth is less precise than x, y). For ballistic
  droplets that follow ``u_r = a r + b`` at a frame, the displacement to the next frame
  is ``dt (a r + b) r_hat + g dt^2 / 2`` exactly, so the fit of that frame's pairs
  recovers ``a`` and ``b``; the field's slope falls as it expands (``a / (1 + a t)`` for
  ``b = 0``), so each frame is fitted on its own and the summary reports the reference
  frame (the first after the impact with enough pairs, or the one asked for).

References
----------
.. [1] E. M. Hall, Development and uncertainty characterization of 3D particle location
   from refocused and perspective shifted plenoptic images, PhD dissertation, Auburn
   University, 2019.
"""

from __future__ import annotations

import math
import os
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import pandas as pd

from plenoptrack.analyse import FLUIDS
from plenoptrack.errors import ParameterError, PlenoptrackError
from plenoptrack.io import output_folder

__all__ = ["Drop", "SplashResult", "analyse_splash", "component_fits", "diameter_histogram",
           "displacement_pairs", "drop_from_track", "nondimensional_time", "plot_splash",
           "radial_law", "weber_number", "write_splash"]

FORMAT = "plenoptrack.splash"
VERSION = 1
_XYZ = ["x_mm", "y_mm", "z_mm"]
_AX = ("x", "y", "z")
#: fewest displacement pairs a frame needs to be fitted
MIN_PAIRS = 3


def weber_number(diameter_mm: float, speed_mm_s: float, *, density_kg_m3: float = 1000.0,
                 surface_tension_n_m: float = 0.0728) -> float:
    """Impact Weber number ``We = rho V0^2 d0 / sigma`` (Hall (2019) Eq. 26).

    Parameters
    ----------
    diameter_mm : float
        Drop diameter ``d0``, mm.
    speed_mm_s : float
        Impact speed ``V0``, mm/s.
    density_kg_m3 : float
        ``rho``, kg/m^3.
    surface_tension_n_m : float
        ``sigma``, N/m.

    Returns
    -------
    float

    Examples
    --------
    >>> round(weber_number(3.19, 4090.0, surface_tension_n_m=0.0756))  # Table 8
    706
    """
    return (density_kg_m3 * (speed_mm_s * 1e-3) ** 2 * (diameter_mm * 1e-3)
            / surface_tension_n_m)


def nondimensional_time(t_s, speed_mm_s: float, diameter_mm: float):
    """Non-dimensional time since impact ``tau = t V0 / d0`` (Hall (2019) Eq. 27).

    Examples
    --------
    >>> round(nondimensional_time(0.002, 4090.0, 3.19), 2)
    2.56
    """
    tau = np.asarray(t_s, dtype=float) * speed_mm_s / diameter_mm
    return float(tau) if tau.ndim == 0 else tau


@dataclass(frozen=True)
class Drop:
    """The impacting drop: diameter ``d0`` (mm), velocity (mm/s) and where they came from
    (``source``: ``"track"`` or ``"options"``; ``particle``: its track id or -1)."""

    diameter_mm: float
    speed_mm_s: float
    velocity_mm_s: tuple[float, float, float] = (math.nan, math.nan, math.nan)
    particle: int = -1
    source: str = "options"
    n_frames: int = 0


def _check_tracks(tracks: pd.DataFrame) -> pd.DataFrame:
    if not isinstance(tracks, pd.DataFrame):
        raise PlenoptrackError("tracks must be a table (DataFrame)")
    need = ["particle", "frame", "t_s", *_XYZ]
    missing = [c for c in need if c not in tracks.columns]
    if missing:
        raise PlenoptrackError(f"tracks table lacks column(s) {missing}; needs {need} (and "
                               "diameter_mm)")
    t = tracks.copy()
    if "diameter_mm" not in t.columns:
        t["diameter_mm"] = np.nan
    for c in ["t_s", *_XYZ, "diameter_mm"]:
        t[c] = pd.to_numeric(t[c], errors="coerce").astype(float)
    t = t[np.isfinite(t[["t_s", *_XYZ]].to_numpy()).all(axis=1)]
    t = t[t["particle"].notna() & t["frame"].notna()]
    t["particle"] = t["particle"].astype(np.int64)
    t["frame"] = t["frame"].astype(np.int64)
    return t.sort_values(["particle", "frame"], kind="stable").reset_index(drop=True)


def drop_from_track(tracks: pd.DataFrame, particle: int) -> Drop:
    """The impacting drop measured from its own track (Hall (2019) Table 8).

    ``d0`` is the median ``diameter_mm``; the velocity is the derivative at the track's
    last frame of a least-squares fit of ``x, y, z`` against ``t_s`` (a line for two or
    three frames, a parabola for four or more; one frame: its ``u_mm_s, v_mm_s,
    w_mm_s``).
    """
    t = _check_tracks(tracks)
    rows = t[t["particle"] == int(particle)].sort_values("t_s")
    if rows.empty:
        raise ParameterError("drop_particle", f"{particle} is not a track of the table")
    d0 = float(np.nanmedian(rows["diameter_mm"])) if rows["diameter_mm"].notna().any() \
        else math.nan
    ts = rows["t_s"].to_numpy()
    if len(rows) >= 2:
        deg = 2 if len(rows) >= 4 else 1
        tc = ts - ts[-1]
        vel = np.array([np.polyfit(tc, rows[c].to_numpy(), deg)[-2] for c in _XYZ])
    elif {"u_mm_s", "v_mm_s", "w_mm_s"} <= set(rows.columns):
        vel = rows[["u_mm_s", "v_mm_s", "w_mm_s"]].to_numpy(dtype=float)[0]
    else:
        vel = np.full(3, np.nan)
    return Drop(d0, float(np.linalg.norm(vel)), tuple(float(v) for v in vel), int(particle),
                "track", len(rows))


def displacement_pairs(tracks: pd.DataFrame, impact_mm, *, t_impact_s: float = 0.0,
                       exclude: tuple[int, ...] = ()) -> pd.DataFrame:
    """Displacements of consecutive rows of each track after the impact.

    Returns
    -------
    DataFrame
        ``particle, frame, frame_next, t_s, dt_s, rx_mm, ry_mm, rz_mm`` (distance
        components from the impact point at ``frame``), ``r_mm``, ``dx_mm, dy_mm,
        dz_mm`` (displacement to ``frame_next``), ``ur_mm_s`` (radial component of the
        displacement over ``dt``), ``diameter_mm`` (at ``frame``).
    """
    t = _check_tracks(tracks)
    c = np.asarray(impact_mm, dtype=float).ravel()
    if c.shape != (3,) or not np.isfinite(c).all():
        raise ParameterError("impact_mm", f"must be three finite numbers, got {impact_mm!r}")
    t = t[(t["t_s"] >= t_impact_s) & ~t["particle"].isin(list(exclude))]
    nxt = t.groupby("particle", sort=False).shift(-1)
    ok = nxt["t_s"].notna().to_numpy()
    a, b = t[ok], nxt[ok]
    dt = (b["t_s"] - a["t_s"]).to_numpy()
    rel = a[_XYZ].to_numpy() - c
    disp = b[_XYZ].to_numpy() - a[_XYZ].to_numpy()
    r = np.linalg.norm(rel, axis=1)
    keep = dt > 0
    with np.errstate(invalid="ignore", divide="ignore"):
        ur = np.where(r > 0, (disp * rel).sum(axis=1) / r, np.nan) / dt
    out = pd.DataFrame({
        "particle": a["particle"].to_numpy(), "frame": a["frame"].to_numpy(),
        "frame_next": b["frame"].to_numpy().astype(np.int64), "t_s": a["t_s"].to_numpy(),
        "dt_s": dt, "rx_mm": rel[:, 0], "ry_mm": rel[:, 1], "rz_mm": rel[:, 2], "r_mm": r,
        "dx_mm": disp[:, 0], "dy_mm": disp[:, 1], "dz_mm": disp[:, 2], "ur_mm_s": ur,
        "diameter_mm": a["diameter_mm"].to_numpy()})
    return out[keep].reset_index(drop=True)


def component_fits(pairs: pd.DataFrame) -> pd.DataFrame:
    """Linear fits of displacement components against distance from the impact centre
    (Hall (2019) Fig. 92) and the model errors (Table 8).

    Per component ``c`` of ``x, y, z``: ``dc / dt = m (c - c_impact) + q`` by least
    squares. ``sigma_mm`` is the RMS of ``dc - dt (m rc + q)`` (the model error),
    ``sigma_mm_s`` the RMS of the velocity residual.

    Returns
    -------
    DataFrame
        ``component, n, slope_per_s (m), intercept_mm_s (q), slope_mm_per_mm (m dt,
        the displacement per mm of distance at the median dt), sigma_mm, sigma_mm_s``.
    """
    rows = []
    for ax in _AX:
        n = len(pairs)
        if n < 2:
            rows.append((ax, n, *([math.nan] * 5)))
            continue
        rc = pairs[f"r{ax}_mm"].to_numpy()
        dt = pairs["dt_s"].to_numpy()
        vel = pairs[f"d{ax}_mm"].to_numpy() / dt
        m, q = np.polyfit(rc, vel, 1) if np.ptp(rc) > 0 else (math.nan, float(vel.mean()))
        res_v = vel - (m * rc + q)
        rows.append((ax, n, float(m), float(q), float(m * np.median(dt)),
                     float(np.sqrt(np.mean((res_v * dt) ** 2))),
                     float(np.sqrt(np.mean(res_v**2)))))
    return pd.DataFrame(rows, columns=["component", "n", "slope_per_s", "intercept_mm_s",
                                       "slope_mm_per_mm", "sigma_mm", "sigma_mm_s"])


def radial_law(pairs: pd.DataFrame) -> dict[str, Any]:
    """Fit ``dp / dt = (a r + b) r_hat + G`` to displacement pairs.

    Weighted least squares over the three components (weights: the inverse residual
    variance of each component after an unweighted pass).

    Returns
    -------
    dict
        ``slope_per_s`` (``a``), ``offset_mm_s`` (``b``), ``drift_mm_s`` (``G``, 3),
        ``sigma_mm_s`` (RMS residual of the radial component ``u_r``), ``n`` (pairs).
    """
    n = len(pairs)
    nan = {"slope_per_s": math.nan, "offset_mm_s": math.nan, "drift_mm_s": [math.nan] * 3,
           "sigma_mm_s": math.nan, "n": int(n)}
    if n < MIN_PAIRS:
        return nan
    rel = pairs[["rx_mm", "ry_mm", "rz_mm"]].to_numpy()
    r = pairs["r_mm"].to_numpy()
    ok = r > 0
    rel, r, p = rel[ok], r[ok], pairs[ok]
    if len(r) < MIN_PAIRS or np.ptp(r) <= 0:
        return nan
    rhat = rel / r[:, None]
    vel = p[["dx_mm", "dy_mm", "dz_mm"]].to_numpy() / p["dt_s"].to_numpy()[:, None]
    design = np.zeros((len(r), 3, 5))
    design[:, :, 0] = rel
    design[:, :, 1] = rhat
    design[:, :, 2:] = np.eye(3)
    w = np.ones(3)
    for _ in range(2):
        sw = np.sqrt(w)
        sol, *_ = np.linalg.lstsq((design * sw[None, :, None]).reshape(-1, 5),
                                  (vel * sw).ravel(), rcond=None)
        res = vel - design @ sol
        var = np.maximum(np.mean(res**2, axis=0), 1e-30)
        w = 1.0 / var
    ur = (vel * rhat).sum(axis=1) - rhat @ sol[2:]
    return {"slope_per_s": float(sol[0]), "offset_mm_s": float(sol[1]),
            "drift_mm_s": [float(v) for v in sol[2:]],
            "sigma_mm_s": float(np.sqrt(np.mean((ur - sol[0] * r - sol[1]) ** 2))),
            "n": int(len(r))}


def diameter_histogram(diameters_mm, bins: int | str = "auto") -> pd.DataFrame:
    """Histogram of secondary droplet diameters (Hall (2019) Fig. 91).

    Returns
    -------
    DataFrame
        ``lo_mm, hi_mm, count``.
    """
    d = np.asarray(diameters_mm, dtype=float)
    d = d[np.isfinite(d)]
    if len(d) == 0:
        return pd.DataFrame({"lo_mm": [], "hi_mm": [], "count": []})
    if isinstance(bins, int | np.integer) and bins < 1:
        raise ParameterError("bins", f"must be >= 1 or 'auto', got {bins}")
    counts, edges = np.histogram(d, bins=bins)
    return pd.DataFrame({"lo_mm": edges[:-1], "hi_mm": edges[1:], "count": counts})


@dataclass
class SplashResult:
    """Everything :func:`analyse_splash` measured.

    Attributes
    ----------
    summary : dict
        Table 8's quantities and the radial law of the reference frame (JSON-ready).
    drop : Drop
    droplets : DataFrame
        One row per secondary droplet track: ``particle, n_frames, diameter_mm``.
    histogram : DataFrame
        :func:`diameter_histogram` of ``droplets.diameter_mm``.
    pairs : DataFrame
        :func:`displacement_pairs` (every frame).
    fits : DataFrame
        :func:`component_fits` per starting frame: ``frame, t_s, tau`` + its columns.
    laws : DataFrame
        :func:`radial_law` per starting frame: ``frame, t_s, tau, n, slope_per_s,
        offset_mm_s, gx_mm_s, gy_mm_s, gz_mm_s, sigma_mm_s``.
    """

    summary: dict[str, Any]
    drop: Drop
    droplets: pd.DataFrame
    histogram: pd.DataFrame
    pairs: pd.DataFrame
    fits: pd.DataFrame
    laws: pd.DataFrame
    table: pd.DataFrame = field(default_factory=pd.DataFrame)


def _fluid(fluid: str, density_kg_m3: float | None,
           surface_tension_n_m: float | None) -> tuple[float, float]:
    if fluid not in FLUIDS:
        raise ParameterError("fluid", f"must be one of {', '.join(FLUIDS)}, got {fluid!r}")
    rho, sig = FLUIDS[fluid]
    rho = rho if density_kg_m3 is None else float(density_kg_m3)
    sig = sig if surface_tension_n_m is None else float(surface_tension_n_m)
    for name, v in (("density_kg_m3", rho), ("surface_tension_n_m", sig)):
        if not (math.isfinite(v) and v > 0):
            raise ParameterError(name, f"must be positive, got {v}")
    return rho, sig


def _find_drop(t: pd.DataFrame, t_impact_s: float, drop_particle: int | None,
               drop_diameter_mm: float | None, drop_speed_mm_s: float | None) -> Drop:
    drop = None
    if drop_particle is None:
        before = t[t["t_s"] < t_impact_s]
        if len(before):  # the largest track before the impact
            med = before.groupby("particle")["diameter_mm"].median().fillna(-1.0)
            drop_particle = int(med.idxmax())
    if drop_particle is not None:
        drop = drop_from_track(t, drop_particle)
    d0 = drop_diameter_mm if drop_diameter_mm is not None else (
        drop.diameter_mm if drop else math.nan)
    v0 = drop_speed_mm_s if drop_speed_mm_s is not None else (
        drop.speed_mm_s if drop else math.nan)
    for name, v in (("drop_diameter_mm", d0), ("drop_speed_mm_s", v0)):
        if not (math.isfinite(v) and v > 0):
            raise ParameterError(name, f"must be positive, got {v}: give it, or a drop track "
                                 "(rows before the impact, or drop_particle)")
    if drop is None:
        return Drop(float(d0), float(v0))
    src = "track" if drop_diameter_mm is None and drop_speed_mm_s is None else "track+options"
    return Drop(float(d0), float(v0), drop.velocity_mm_s, drop.particle, src, drop.n_frames)


def analyse_splash(tracks: pd.DataFrame, impact_mm, *, t_impact_s: float = 0.0,
                   fluid: str = "water", density_kg_m3: float | None = None,
                   surface_tension_n_m: float | None = None, drop_particle: int | None = None,
                   drop_diameter_mm: float | None = None, drop_speed_mm_s: float | None = None,
                   frame: int | None = None, bins: int | str = "auto") -> SplashResult:
    """Drop-impact statistics of a tracked splash (Hall (2019) Chapter VIII.A).

    Parameters
    ----------
    tracks : DataFrame
        ``particle, frame, t_s, x_mm, y_mm, z_mm, diameter_mm`` (target frame, mm, s).
    impact_mm : (float, float, float)
        Impact point ``c``, mm.
    t_impact_s : float
        Time of the impact on the tracks' clock, s (rows before it: the drop).
    fluid : str
        A preset of :data:`plenoptrack.analyse.FLUIDS` (``"water"``).
    density_kg_m3, surface_tension_n_m : float, optional
        Override the preset's ``rho`` (kg/m^3) and ``sigma`` (N/m).
    drop_particle : int, optional
        Track id of the impacting drop (default: the track with the largest median
        diameter among the rows before the impact, if any).
    drop_diameter_mm, drop_speed_mm_s : float, optional
        ``d0`` (mm) and ``V0`` (mm/s), overriding the drop track's.
    frame : int, optional
        Reference frame of the summary's fits (default: the first frame after the impact
        with at least :data:`MIN_PAIRS` displacement pairs).
    bins : int or str
        Histogram bins (numpy's rules, default ``"auto"``).

    Returns
    -------
    SplashResult

    References
    ----------
    .. [1] E. M. Hall, Development and uncertainty characterization of 3D particle
       location from refocused and perspective shifted plenoptic images, PhD
       dissertation, Auburn University, 2019.
    """
    rho, sig = _fluid(fluid, density_kg_m3, surface_tension_n_m)
    t = _check_tracks(tracks)
    drop = _find_drop(t, t_impact_s, drop_particle, drop_diameter_mm, drop_speed_mm_s)
    d0, v0 = drop.diameter_mm, drop.speed_mm_s
    excl = (drop.particle,) if drop.particle >= 0 else ()
    after = t[(t["t_s"] >= t_impact_s) & ~t["particle"].isin(list(excl))]
    droplets = after.groupby("particle").agg(n_frames=("frame", "size"),
                                             diameter_mm=("diameter_mm", "median"))
    droplets = droplets.reset_index()
    hist = diameter_histogram(droplets["diameter_mm"], bins)
    pairs = displacement_pairs(t, impact_mm, t_impact_s=t_impact_s, exclude=excl)
    fits, laws = [], []
    for k, grp in pairs.groupby("frame", sort=True):
        ts = float(grp["t_s"].iloc[0])
        tau = nondimensional_time(ts - t_impact_s, v0, d0)
        f = component_fits(grp)
        f.insert(0, "frame", int(k))
        f.insert(1, "t_s", ts)
        f.insert(2, "tau", tau)
        fits.append(f)
        law = radial_law(grp)
        g = law.pop("drift_mm_s")
        laws.append({"frame": int(k), "t_s": ts, "tau": tau, **law, "gx_mm_s": g[0],
                     "gy_mm_s": g[1], "gz_mm_s": g[2]})
    fits_t = pd.concat(fits, ignore_index=True) if fits else pd.DataFrame(
        columns=["frame", "t_s", "tau", *component_fits(pairs.iloc[:0]).columns])
    laws_t = pd.DataFrame(laws, columns=["frame", "t_s", "tau", "slope_per_s", "offset_mm_s",
                                         "sigma_mm_s", "n", "gx_mm_s", "gy_mm_s", "gz_mm_s"])
    counts = pairs.groupby("frame").size()
    if frame is None:
        good = counts[counts >= MIN_PAIRS]
        ref = int(good.index[0]) if len(good) else None
    else:
        if int(frame) not in counts.index:
            raise ParameterError("frame", f"{frame} starts no displacement pair after the "
                                 f"impact (frames with pairs: {list(counts.index)[:10]})")
        ref = int(frame)
    summary = _summary(drop, rho, sig, fluid, impact_mm, t_impact_s, droplets, pairs, fits_t,
                       laws_t, ref)
    return SplashResult(summary, drop, droplets, hist, pairs, fits_t, laws_t,
                        _table8(summary))


def _summary(drop, rho, sig, fluid, impact_mm, t_impact_s, droplets, pairs, fits, laws,
             ref) -> dict[str, Any]:
    d0, v0 = drop.diameter_mm, drop.speed_mm_s
    dbar = float(droplets["diameter_mm"].mean()) if len(droplets) else math.nan
    s: dict[str, Any] = {
        "format": FORMAT, "version": VERSION, "fluid": fluid, "density_kg_m3": rho,
        "surface_tension_n_m": sig, "impact_mm": [float(v) for v in np.ravel(impact_mm)],
        "t_impact_s": float(t_impact_s),
        "drop": {"source": drop.source, "particle": drop.particle if drop.particle >= 0
                 else None, "n_frames": drop.n_frames, "diameter_mm": d0,
                 "speed_mm_s": v0, "velocity_mm_s": list(drop.velocity_mm_s)},
        "weber_number": weber_number(d0, v0, density_kg_m3=rho, surface_tension_n_m=sig),
        "n_droplets": int(len(droplets)), "n_pairs": int(len(pairs)),
        "mean_secondary_diameter_mm": dbar, "mean_diameter_over_d0": dbar / d0,
        "reference_frame": ref,
    }
    if ref is None:
        s.update({"t_s": None, "tau": None, "fits": {}, "radial_law": {}})
        return s
    f = fits[fits["frame"] == ref].set_index("component")
    law = laws[laws["frame"] == ref].iloc[0]
    s["t_s"] = float(law["t_s"])
    s["time_since_impact_s"] = float(law["t_s"]) - float(t_impact_s)
    s["tau"] = float(law["tau"])
    s["fits"] = {ax: {k: (None if not np.isfinite(v) else int(v) if k == "n" else float(v))
                      for k, v in f.loc[ax].drop(["frame", "t_s", "tau"]).items()}
                 for ax in f.index}
    for ax in _AX:
        s[f"sigma_{ax}_mm"] = s["fits"][ax]["sigma_mm"]
    s["radial_law"] = {k: float(law[k]) for k in ("slope_per_s", "offset_mm_s",
                                                  "sigma_mm_s")}
    s["radial_law"]["n"] = int(law["n"])
    s["radial_law"]["drift_mm_s"] = [float(law[c]) for c in ("gx_mm_s", "gy_mm_s",
                                                              "gz_mm_s")]
    return s


def _jsonable(v):
    """NaN and infinities as None (JSON has no NaN), recursively."""
    if isinstance(v, dict):
        return {k: _jsonable(x) for k, x in v.items()}
    if isinstance(v, list | tuple):
        return [_jsonable(x) for x in v]
    if isinstance(v, float | np.floating):
        return float(v) if math.isfinite(v) else None
    return v


def _table8(s: dict[str, Any]) -> pd.DataFrame:
    """The rows of Hall (2019) Table 8 that a tracks table gives."""
    rows = [("initial diameter", s["drop"]["diameter_mm"], "mm"),
            ("initial velocity", s["drop"]["speed_mm_s"] * 1e-3, "m/s"),
            ("Weber number", s["weber_number"], ""),
            ("mean secondary diameter", s["mean_secondary_diameter_mm"], "mm"),
            ("tau", s.get("tau"), ""),
            ("sigma_x", s.get("sigma_x_mm"), "mm"), ("sigma_y", s.get("sigma_y_mm"), "mm"),
            ("sigma_z", s.get("sigma_z_mm"), "mm"),
            ("radial slope a", s["radial_law"].get("slope_per_s"), "1/s"),
            ("radial offset b", s["radial_law"].get("offset_mm_s"), "mm/s")]
    return pd.DataFrame(rows, columns=["quantity", "value", "unit"])


def write_splash(out_dir: str | os.PathLike, result: SplashResult, *,
                 plots: bool = True) -> list[Path]:
    """Write ``summary.json``, the CSV tables and (``plots``) the PNG figures.

    Files: ``summary.json``, ``table.csv`` (Table 8's rows), ``droplets.csv``,
    ``diameters.csv`` (histogram), ``pairs.csv``, ``fits.csv``, ``radial_law.csv``, and
    the figures of :func:`plot_splash`.
    """
    from plenoptrack.io import write_json, write_table

    out = output_folder(out_dir)
    paths = [out / "summary.json"]
    write_json(paths[0], _jsonable(result.summary))
    for name, table in (("table.csv", result.table), ("droplets.csv", result.droplets),
                        ("diameters.csv", result.histogram), ("pairs.csv", result.pairs),
                        ("fits.csv", result.fits), ("radial_law.csv", result.laws)):
        write_table(out / name, table)
        paths.append(out / name)
    if plots:
        paths += plot_splash(out, result)
    return paths


def _save(fig, path: Path) -> None:
    from plenoptrack.io import atomic_path

    with atomic_path(path) as tmp:
        fig.savefig(tmp, format="png", dpi=100)


def plot_splash(out_dir: str | os.PathLike, result: SplashResult) -> list[Path]:
    """Write ``diameters.png`` (Fig. 91), ``displacements.png`` (Fig. 92: each
    displacement component against the distance component from the impact centre, with
    the linear fit) and ``radial_law.png`` (``u_r`` against ``r`` with ``a r + b``), for
    the reference frame's pairs. Matplotlib's Agg backend; files written atomically."""
    import matplotlib

    matplotlib.use("Agg", force=False)
    from matplotlib.figure import Figure

    out = output_folder(out_dir)
    s = result.summary
    ref = s["reference_frame"]
    pairs = result.pairs[result.pairs["frame"] == ref] if ref is not None else \
        result.pairs.iloc[:0]
    tau = f", tau = {s['tau']:.2f}" if s.get("tau") is not None else ""
    paths = [out / "diameters.png", out / "displacements.png", out / "radial_law.png"]

    fig = Figure(figsize=(5.0, 3.6))
    ax = fig.add_subplot(1, 1, 1)
    h = result.histogram
    if len(h):
        ax.bar(h["lo_mm"], h["count"], width=h["hi_mm"] - h["lo_mm"], align="edge",
               color="0.6", edgecolor="k", linewidth=0.5)
    ax.axvline(s["mean_secondary_diameter_mm"], color="tab:red", lw=1,
               label=f"mean {s['mean_secondary_diameter_mm']:.3f} mm")
    ax.set_xlabel("secondary droplet diameter (mm)")
    ax.set_ylabel("droplets")
    ax.set_title(f"{s['n_droplets']} droplets, d0 = {s['drop']['diameter_mm']:.2f} mm")
    ax.legend(fontsize=8)
    fig.tight_layout()
    _save(fig, paths[0])

    fig = Figure(figsize=(10.5, 3.6))
    dt = float(pairs["dt_s"].median()) if len(pairs) else math.nan
    for i, comp in enumerate(_AX):
        ax = fig.add_subplot(1, 3, i + 1)
        rc, dc = pairs[f"r{comp}_mm"].to_numpy(), pairs[f"d{comp}_mm"].to_numpy()
        ax.scatter(rc, dc, s=8, c="tab:blue", edgecolors="none")
        fit = s["fits"].get(comp) if s["fits"] else None
        if fit and fit["slope_per_s"] is not None and len(rc):
            xs = np.array([rc.min(), rc.max()])
            ax.plot(xs, (fit["slope_per_s"] * xs + fit["intercept_mm_s"]) * dt, "k-",
                    lw=1, label=f"fit, sigma = {fit['sigma_mm']:.3g} mm")
            ax.legend(fontsize=8)
        ax.set_xlabel(f"{comp} - {comp}_impact (mm)")
        ax.set_ylabel(f"{comp} displacement (mm)")
    fig.suptitle(f"displacements of frame {ref} (dt = {dt * 1e6:.0f} us{tau})")
    fig.tight_layout()
    _save(fig, paths[1])

    fig = Figure(figsize=(5.0, 3.6))
    ax = fig.add_subplot(1, 1, 1)
    law = s["radial_law"]
    if len(pairs) and law:
        g = np.asarray(law["drift_mm_s"])
        rel = pairs[["rx_mm", "ry_mm", "rz_mm"]].to_numpy()
        r = pairs["r_mm"].to_numpy()
        ur = pairs["ur_mm_s"].to_numpy() - rel @ g / np.where(r > 0, r, 1.0)
        ax.scatter(r, ur * 1e-3, s=8, c="tab:blue", edgecolors="none")
        xs = np.array([0.0, r.max()])
        ax.plot(xs, (law["slope_per_s"] * xs + law["offset_mm_s"]) * 1e-3, "k-", lw=1,
                label=f"u_r = {law['slope_per_s']:.4g} r + {law['offset_mm_s']:.4g} mm/s")
        ax.legend(fontsize=8)
    ax.set_xlabel("distance from impact r (mm)")
    ax.set_ylabel("radial velocity u_r (m/s)")
    ax.set_title(f"radial law, frame {ref}, We = {s['weber_number']:.0f}")
    fig.tight_layout()
    _save(fig, paths[2])
    return paths
