"""From dot-card images to a saved volumetric calibration (Hall (2019) Chapter III, App. B).

The pipeline, one function per step:

1. :func:`read_manifest` -- ``file,z_mm`` CSV (paths relative to it; ``z_mm`` may be left
   out when file names carry it, e.g. ``card_z+05.00mm.tif``; an optional ``dots`` column
   names a per-dot table ``i,j,X_mm,Y_mm,Z_mm`` for non-planar targets).
2. :func:`measure_targets` -- decode each image, perspective views, dots per view with grid
   indices (:func:`plenoptrack.targets.detect_target`), then :func:`reconcile_planes` so
   that one physical dot has one ``(i, j)`` at every depth.
3. :func:`fit_model` -- thin lens, VDW or DLFC on the observations, with one robust
   re-fit that drops gross mis-detections.
4. :func:`diagnose` -- ``(s, t)`` residuals by target depth and by view radius, and
   leave-one-plane-out errors (each interior plane triangulated by a model fitted without
   it: the held-out check of Hall (2019) Chapter III.C).
5. :class:`CalibrationFile` -- the versioned JSON a calibration is saved as; loading
   validates it and refuses another microlens grid.
"""

from __future__ import annotations

import re
from dataclasses import dataclass, field
from datetime import UTC, datetime
from pathlib import Path
from typing import Any

import numpy as np
import pandas as pd

from plenoptrack import __version__
from plenoptrack.calibration.dlfc import DLFC
from plenoptrack.calibration.model import LightFieldModel
from plenoptrack.calibration.thinlens import ThinLensModel
from plenoptrack.camera import Camera
from plenoptrack.defaults import CALIBRATION_METHODS, DEFAULT_SAMPLES1D
from plenoptrack.errors import PlenoptrackError
from plenoptrack.io import read_image, read_json, read_table, write_json
from plenoptrack.lightfield import decode, perspective_views
from plenoptrack.lightfield.decode import decode_white
from plenoptrack.mla.grid import MicrolensGrid
from plenoptrack.targets import detect_target

FORMAT = "plenoptrack.calibration"
VERSION = 1
METHOD_NAMES = CALIBRATION_METHODS

__all__ = ["CalibrationFile", "TargetImage", "calibrate", "diagnose", "fit_model",
           "measure_targets", "read_manifest", "reconcile_planes", "z_from_filename"]

_Z_RE = re.compile(r"_z([+-]?\d+(?:\.\d+)?)mm", re.IGNORECASE)


# ----------------------------------------------------------------------------- manifest


@dataclass(frozen=True)
class TargetImage:
    """One calibration image: its file, the card depth and optional per-dot positions."""

    path: Path
    z_mm: float | None
    dots: pd.DataFrame | None = None  #: i, j, X_mm, Y_mm, Z_mm (non-planar targets)
    image: np.ndarray | None = None  #: the image itself, when it is not read from ``path``


def z_from_filename(name: str) -> float | None:
    """Card depth from a file name such as ``dots_z-05.00mm.tif`` (mm), or None."""
    m = _Z_RE.findall(Path(name).name)
    return float(m[-1]) if m else None


def read_manifest(path: str | Path) -> list[TargetImage]:
    """Read a target manifest (CSV ``file,z_mm[,dots]``; paths relative to the manifest).

    ``z_mm`` may be empty or absent when every file name carries the depth
    (``..._z+05.00mm.tif``); a ``dots`` entry names a CSV/Parquet table with columns
    ``i, j, X_mm, Y_mm, Z_mm`` giving the known position of every dot of a non-planar
    target (the globe of Hall (2019)); its ``Z_mm`` then replaces the card depth.
    """
    path = Path(path)
    table = read_table(path)
    if "file" not in table.columns:
        raise PlenoptrackError("manifest needs a 'file' column (and z_mm, or depths in the "
                               "file names such as card_z+05.00mm.tif)", path)
    base = path.parent
    out = []
    for k, row in table.iterrows():
        f = base / str(row["file"])
        z = row.get("z_mm", np.nan)
        z = float(z) if z is not None and str(z).strip() not in ("", "nan") else np.nan
        if not np.isfinite(z):
            z = z_from_filename(str(row["file"]))
        dots = None
        if "dots" in table.columns and isinstance(row["dots"], str) and row["dots"].strip():
            dpath = base / row["dots"].strip()
            dots = read_table(dpath)
            need = {"i", "j", "X_mm", "Y_mm", "Z_mm"}
            if not need <= set(dots.columns):
                raise PlenoptrackError(f"per-dot table needs columns {sorted(need)}", dpath)
        if z is None and dots is None:
            raise PlenoptrackError(f"row {k + 2}: no z_mm for {row['file']} (give z_mm or a "
                                   f"file name with _z<depth>mm)", path)
        if not f.exists():
            raise PlenoptrackError(f"row {k + 2}: target image {row['file']} does not exist",
                                   path)
        out.append(TargetImage(f, z, dots))
    if not out:
        raise PlenoptrackError("manifest lists no target images", path)
    return out


# ----------------------------------------------------------------------------- measuring


def measure_targets(
    targets: list[TargetImage],
    grid: MicrolensGrid,
    *,
    spacing_mm: float,
    camera: Camera | None = None,
    samples1d: int = DEFAULT_SAMPLES1D,
    white: np.ndarray | None = None,
    dark: np.ndarray | None = None,
    origin_px: tuple[float, float] | None = None,
    centroid: str = "weighted",
    vdw: bool = False,
    progress=None,
) -> pd.DataFrame:
    """Dot observations of every target image, indices consistent across depths.

    ``white`` (flat field) is decoded once for all images; ``dark`` is subtracted from
    every target image and from the white image.

    Returns
    -------
    DataFrame
        The rows of :func:`~plenoptrack.targets.detect_target` for every image plus
        ``plane`` (index into ``targets``) and ``file``; ``attrs["skipped_views"]`` maps
        file name -> views without usable dots; with ``vdw`` also
        ``attrs["stack_dots"]``: focal-stack dot positions per plane (for VDW).
    """
    cam = camera if camera is not None else grid.camera
    parts, skipped, stacks = [], {}, []
    if white is not None:
        white = decode_white(white, grid, samples1d=samples1d, dark=dark)
    for k, tg in enumerate(targets):
        raw = read_image(tg.path) if tg.image is None else np.asarray(tg.image, np.float32)
        grid.check_image(raw, tg.path)
        lf = decode(raw, grid, samples1d=samples1d, white=white, dark=dark, camera=cam,
                    raw_path=tg.path)
        views = perspective_views(lf)
        z = tg.z_mm if tg.z_mm is not None else float(np.median(tg.dots.Z_mm))
        try:
            obs = detect_target(views, spacing_mm=spacing_mm, z_mm=z, origin_px=origin_px,
                                method=centroid)
        except PlenoptrackError as exc:
            raise PlenoptrackError(exc.reason, tg.path) from None
        obs["plane"] = k
        obs["file"] = tg.path.name
        skipped[tg.path.name] = obs.attrs.get("skipped_views", [])
        parts.append(obs)
        if vdw:
            stacks.append((k, views, obs))
        if progress is not None:
            progress(1)
    obs = reconcile_planes(pd.concat(parts, ignore_index=True), spacing_mm)
    obs = _apply_dot_tables(obs, targets, spacing_mm)
    obs.attrs["skipped_views"] = skipped
    if vdw:
        obs.attrs["stack_dots"] = _stack_dots(stacks, obs, cam)
    return obs


def _stack_dots(stacks, obs, cam) -> pd.DataFrame:
    """Thin-lens (x, y, z) of every dot from focal stacks (VDW input), per plane."""
    from plenoptrack.calibration.vdw import measure_stack_dots

    lens = cam.optics
    out = []
    for k, views, _ in stacks:
        o = obs[obs.plane == k]
        centre = o[(o.du_px == 0) & (o.dv_px == 0)]
        # thin-lens depth of the card from its disparity (identity-pose thin lens)
        tl = ThinLensModel(lens, np.zeros(3), np.zeros(3),
                           np.array([[-1.0, 1.0], [-1.0, 1.0], [-40.0, 40.0]]))
        z_guess = _thin_depth(tl, o)
        d = measure_stack_dots(views, centre, lens=lens, z_guess_mm=z_guess)
        d = d.merge(centre[["i", "j", "X_mm", "Y_mm", "Z_mm"]], on=["i", "j"], how="inner")
        d["plane"] = k
        out.append(d)
    return pd.concat(out, ignore_index=True)


def _thin_depth(tl: ThinLensModel, o: pd.DataFrame) -> float:
    """Median thin-lens depth of the 9 dots seen in the most views, mm."""
    _, _, uv, st = dot_table(o)
    best = np.argsort(-np.isfinite(st[..., 0]).sum(axis=1), kind="stable")[:9]
    b = tl.triangulate_many(uv[best], st[best], reject=False)
    return float(np.median(b.xyz[:, 2]))


def reconcile_planes(obs: pd.DataFrame, spacing_mm: float) -> pd.DataFrame:
    """Make the grid indices of all target planes refer to the same physical dots.

    Each plane's origin dot is the one imaged nearest the sensor centre; when the card's
    image drifts between depths (camera tilt, off-axis traverse) that can be a different
    physical dot. Planes are walked outwards from the one in the middle of the depth
    range; the centre-view image of the reference origin is predicted at the next plane
    (scaled about the image centre by the change of lattice spacing for the first step,
    then extrapolated linearly in Z from the two previous planes), and that plane's
    indices are shifted so the dot nearest the prediction becomes (0, 0). This assumes the
    drift between neighbouring planes is below half a dot spacing on the first step and
    smooth after it (true for a traverse along the viewing direction with planes a few mm
    apart).
    """
    obs = obs.copy()
    planes = np.sort(obs.plane.unique())
    if len(planes) < 2:
        return obs
    info = {}
    for k in planes:
        c = obs[(obs.plane == k) & (obs.du_px == 0) & (obs.dv_px == 0)]
        a = np.column_stack([np.ones(len(c)), c.i, c.j])
        near = (np.abs(c.i) <= 4) & (np.abs(c.j) <= 4)
        use = near.to_numpy() if near.sum() >= 6 else np.ones(len(c), bool)
        coef = np.linalg.lstsq(a[use], c[["s_mm", "t_mm"]].to_numpy()[use], rcond=None)[0]
        z = float(c.Z_mm.median())
        info[k] = (z, coef)  # coef rows: origin, d/di, d/dj (s, t mm)
    zs = np.array([info[k][0] for k in planes])
    ref = planes[int(np.argmin(np.abs(zs - np.median(zs))))]
    order_up = [k for k in planes[np.argsort(zs)] if info[k][0] > info[ref][0]]
    order_dn = [k for k in planes[np.argsort(-zs)] if info[k][0] < info[ref][0]]
    centre_st = np.zeros(2)  # the s, t origin is the optical axis (microlens plane centre)
    for chain in (order_up, order_dn):
        hist = [(info[ref][0], info[ref][1][0])]  # (z, s-t position of the reference origin)
        prev = ref
        for k in chain:
            z, coef = info[k]
            if len(hist) >= 2:
                (z1, p1), (z2, p2) = hist[-2], hist[-1]
                pred = p2 + (p2 - p1) * (z - z2) / (z2 - z1) if z2 != z1 else p2
            else:
                sc = (np.linalg.norm(coef[1:], axis=1).mean()
                      / np.linalg.norm(info[prev][1][1:], axis=1).mean())
                pred = centre_st + (hist[-1][1] - centre_st) * sc
            ij = np.linalg.solve(coef[1:].T, pred - coef[0])
            di, dj = (int(np.rint(q)) for q in ij)
            if di or dj:
                m = obs.plane == k
                obs.loc[m, "i"] -= di
                obs.loc[m, "j"] -= dj
            hist.append((z, coef[0] + di * coef[1] + dj * coef[2]))
            prev = k
    obs["X_mm"] = obs.i * float(spacing_mm)
    obs["Y_mm"] = obs.j * float(spacing_mm)
    return obs


def _apply_dot_tables(obs: pd.DataFrame, targets: list[TargetImage],
                      spacing_mm: float) -> pd.DataFrame:
    """Replace (X, Y, Z) by the per-dot tables of non-planar targets (returns a new table;
    ``obs`` is left as it was)."""
    obs = obs.copy()
    for k, tg in enumerate(targets):
        if tg.dots is None:
            continue
        m = obs.plane == k
        known = tg.dots.set_index(["i", "j"])[["X_mm", "Y_mm", "Z_mm"]]
        keys = pd.MultiIndex.from_arrays([obs.loc[m, "i"], obs.loc[m, "j"]])
        have = keys.isin(known.index)
        idx = obs.index[m][have]
        obs.loc[idx, ["X_mm", "Y_mm", "Z_mm"]] = known.loc[keys[have]].to_numpy()
        obs = obs.drop(index=obs.index[m][~have])
    return obs.reset_index(drop=True)


# ----------------------------------------------------------------------------- fitting


def fit_model(obs: pd.DataFrame, method: str = "dlfc", *, order: int = 3,
              camera: Camera | None = None, robust: bool = True) -> LightFieldModel:
    """Fit one calibration method to dot observations.

    Parameters
    ----------
    obs : DataFrame
        Rows with ``X_mm, Y_mm, Z_mm, u_mm, v_mm, s_mm, t_mm`` (and ``plane``); for VDW
        ``obs.attrs["stack_dots"]`` (focal-stack dot positions, see
        :func:`measure_targets` with ``vdw=True``).
    method : {"dlfc", "vdw", "thinlens"}
    order : int
        Polynomial order (DLFC 1-4; VDW 1-4); ignored by the thin lens.
    camera : Camera
        Nominal optics (focal length, magnification): needed by thin lens and VDW.
    robust : bool
        Re-fit once without observations whose residual exceeds 5 robust sigma (gross
        mis-detections), never dropping more than 1 %.
    """
    if method not in METHOD_NAMES:
        raise PlenoptrackError(f"unknown calibration method {method!r}; choose one of "
                               f"{', '.join(METHOD_NAMES)}")
    xyz = obs[["X_mm", "Y_mm", "Z_mm"]].to_numpy(float)
    uv = obs[["u_mm", "v_mm"]].to_numpy(float)
    st = obs[["s_mm", "t_mm"]].to_numpy(float)
    if method in ("thinlens", "vdw") and (camera is None or camera.main_lens.magnification
                                          is None or camera.main_lens.focal_length_mm is None):
        raise PlenoptrackError(f"the {method} method needs the main-lens focal length and "
                               f"magnification (camera file [main_lens])")

    def once(keep):
        if method == "dlfc":
            return DLFC.fit(xyz[keep], uv[keep], st[keep], order=order)
        if method == "thinlens":
            ml = camera.main_lens
            return ThinLensModel.fit(xyz[keep], uv[keep], st[keep],
                                     focal_length_mm=ml.focal_length_mm,
                                     magnification=ml.magnification)
        from plenoptrack.calibration.vdw import VDW

        sd = obs.attrs.get("stack_dots")
        if sd is None or len(sd) == 0:
            raise PlenoptrackError("VDW needs focal-stack dot positions (measure_targets "
                                   "with vdw=True)")
        ml = camera.main_lens
        return VDW.fit(sd[["x_mm", "y_mm", "z_mm"]].to_numpy(float),
                       sd[["X_mm", "Y_mm", "Z_mm"]].to_numpy(float),
                       focal_length_mm=ml.focal_length_mm, magnification=ml.magnification,
                       order=order)

    keep = np.ones(len(obs), dtype=bool)
    model = once(keep)
    if robust and method == "dlfc":
        r = np.hypot(*(model.project(xyz, uv) - st).T)
        sig = 1.4826 * np.median(np.abs(r - np.median(r)))
        bad = r > np.median(r) + 5 * max(sig, 1e-12)
        if 0 < bad.sum() <= 0.01 * len(r):
            keep = ~bad
            model = once(keep)
            model.n_dropped = int(bad.sum())
    model.noise = noise_table(model, xyz[keep], uv[keep], st[keep])
    return model


def noise_table(model: LightFieldModel, xyz: np.ndarray, uv: np.ndarray,
                st: np.ndarray) -> np.ndarray:
    """Robust ``(s, t)`` scatter of the fit residuals by aperture radius.

    Returns ``(n, 2)``: increasing aperture radii ``|(u, v)|`` (mm, one per distinct view
    ring) and ``1.4826 * median |residual|`` per coordinate there (mm). Triangulation
    weights observations by its inverse.
    """
    res = np.abs(model.project(xyz, uv) - st)
    rho = np.round(np.hypot(uv[:, 0], uv[:, 1]), 6)
    t = pd.DataFrame({"rho": np.repeat(rho, 2), "r": res.ravel()})
    g = t.groupby("rho").r.median() * 1.4826
    g = g[g > 0]
    return np.column_stack([g.index.to_numpy(float), g.to_numpy(float)])


# ----------------------------------------------------------------------------- diagnostics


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


def dot_table(obs: pd.DataFrame, min_views: int = 5):
    """Group observations by physical dot: ``keys`` (list of (plane, i, j)), truth
    ``(P, 3)``, and padded ``uv``, ``st`` ``(P, V, 2)`` arrays (NaN where missing)."""
    views = np.sort(obs.view.unique())
    col = np.full(views.max() + 1, -1, dtype=np.int64)
    col[views] = np.arange(len(views))
    g = obs.groupby(["plane", "i", "j"], sort=True)
    sizes = g.size()
    sizes = sizes[sizes >= min_views]
    keys = list(sizes.index)
    pid = pd.Series(np.arange(len(keys)), index=sizes.index)
    sel = obs.set_index(["plane", "i", "j"]).loc[sizes.index].reset_index()
    p = pid.loc[pd.MultiIndex.from_frame(sel[["plane", "i", "j"]])].to_numpy()
    v = col[sel.view.to_numpy()]
    uv = np.full((len(keys), len(views), 2), np.nan)
    st = np.full_like(uv, np.nan)
    uv[p, v] = sel[["u_mm", "v_mm"]].to_numpy()
    st[p, v] = sel[["s_mm", "t_mm"]].to_numpy()
    truth = sel.groupby(["plane", "i", "j"], sort=True)[["X_mm", "Y_mm", "Z_mm"]].first()
    return keys, truth.to_numpy(float), uv, st


def diagnose(model: LightFieldModel, obs: pd.DataFrame, *, method: str, order: int = 3,
             camera: Camera | None = None, heldout: bool = True,
             max_heldout_dots: int | None = 150) -> Diagnostics:
    """Residuals by depth and view radius, and leave-one-plane-out triangulation errors.

    ``max_heldout_dots`` caps the dots triangulated per held-out plane (an even subsample
    over the plane's (i, j) order, i.e. spread over the card; None: all). Triangulation
    dominates the diagnostics' time, and 150 dots give each plane's RMS to about 6 %.
    """
    xyz = obs[["X_mm", "Y_mm", "Z_mm"]].to_numpy(float)
    res = model.project(xyz, obs[["u_mm", "v_mm"]].to_numpy(float)) - obs[
        ["s_mm", "t_mm"]].to_numpy(float)
    r = obs.assign(rs=res[:, 0], rt=res[:, 1], r2=(res**2).sum(axis=1))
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
                                  max_dots=max_heldout_dots)
        if note:
            warnings.append(note)
    else:
        ho = heldout_errors(obs.iloc[:0], method, order=order, camera=camera)[0]
    summary = {
        "method": method, "order": order if method != "thinlens" else None,
        "n_planes": int(len(planes)), "n_observations": int(len(obs)),
        "n_dots": int(obs.groupby(["plane", "i", "j"]).ngroups),
        "n_views": int(obs.view.nunique()),
        "rms_residual_mm": float(np.sqrt(r.r2.mean() / 2)),
        "condition_number": cond if np.isfinite(cond) else None,
        "n_dropped": int(getattr(model, "n_dropped", 0)),
    }
    if len(ho):
        w = ho.n_dots.to_numpy(float)
        for a in "xyz":
            summary[f"heldout_rms_{a}_mm"] = float(np.sqrt(np.average(ho[f"rms_{a}_mm"]**2,
                                                                      weights=w)))
    return Diagnostics(by_depth, by_radius, ho, summary, warnings)


def heldout_errors(obs: pd.DataFrame, method: str, *, order: int = 3,
                   camera: Camera | None = None, planes=None,
                   max_dots: int | None = 150) -> tuple[pd.DataFrame, str | None]:
    """Leave-one-plane-out errors: each plane (default: every interior one) triangulated
    with a model fitted without it.

    Returns the table ``Z_mm, n_dots, rms_x_mm, rms_y_mm, rms_z_mm, mean_z_mm`` and a note
    when there are too few planes for the check at this order. ``max_dots`` caps the dots
    triangulated per plane (an even subsample over the card; None: all): 150 dots give a
    plane's RMS to about 6 %.
    """
    cols = ["Z_mm", "n_dots", "rms_x_mm", "rms_y_mm", "rms_z_mm", "mean_z_mm"]
    rows, note = [], None
    if len(obs):
        zmed = obs.groupby("plane").Z_mm.median()
        if planes is None:
            planes = [k for k in zmed.index if zmed[k] not in (zmed.min(), zmed.max())]
        for k in planes:
            train = obs[obs.plane != k]
            if train.plane.nunique() <= order + 1 and method != "thinlens":
                note = "too few planes for leave-one-plane-out checks at this order"
                break
            sub = train.copy()
            sub.attrs = dict(obs.attrs)
            if "stack_dots" in obs.attrs:
                sd = obs.attrs["stack_dots"]
                sub.attrs["stack_dots"] = sd[sd.plane != k]
            m = fit_model(sub, method, order=order, camera=camera)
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


def select_order(obs: pd.DataFrame, method: str, *, camera: Camera | None = None,
                 candidates: tuple[int, ...] = (3, 4)) -> tuple[int, dict[int, float]]:
    """Polynomial order with the smallest held-out error (``order="auto"``).

    Two interior planes (nearest the 30 % and 70 % points of the depth range) are each
    left out and triangulated; the score is the 3-D RMS error in units of the rig's
    resolution, ``sqrt(mean((dx^2 + dy^2) / dx_r^2 + dz^2 / dz_r^2))`` when the camera
    gives ``dx_r, dz_r`` (else mm). Orders that the planes cannot support (n_planes - 1
    <= order + 1) are skipped; the 3 of Hall (2019) wins ties. Radial lens distortion puts
    degree-4 terms (``X^2 Z u``) into the light field that the cubic cannot represent; on
    distorted rigs order 4 roughly halves the depth error (``tests/test_calibration.py``).
    """
    zmed = obs.groupby("plane").Z_mm.median().sort_values()
    n = len(zmed)
    if n < 4:
        return candidates[0], {}
    lo, hi = zmed.iloc[0], zmed.iloc[-1]
    inner = zmed.iloc[1:-1]
    picks = []
    for f in (0.3, 0.7):
        k = (inner - (lo + f * (hi - lo))).abs().idxmin()
        if k not in picks:
            picks.append(k)
    try:
        res = camera.resolution() if camera is not None else None
        sx, sz = (res.dx_mm, res.dz_mm) if res is not None else (1.0, 1.0)
    except PlenoptrackError:
        sx, sz = 1.0, 1.0
    scores: dict[int, float] = {}
    for order in candidates:
        if n - 1 <= order + 1:
            continue
        ho, note = heldout_errors(obs, method, order=order, camera=camera, planes=picks)
        if note or not len(ho):
            continue
        w = ho.n_dots.to_numpy(float)
        e2 = ((ho.rms_x_mm**2 + ho.rms_y_mm**2) / sx**2 + ho.rms_z_mm**2 / sz**2).to_numpy()
        scores[order] = float(np.sqrt(np.average(e2, weights=w)))
    if not scores:
        return candidates[0], scores
    best = min(scores, key=lambda o: (scores[o] * (1.0 if o == candidates[0] else 1.05), o))
    return best, scores


def _rms(q) -> float:
    q = np.asarray(q, dtype=float)
    return float(np.sqrt(np.mean(q**2))) if len(q) else float("nan")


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


# ----------------------------------------------------------------------------- file


@dataclass
class CalibrationFile:
    """A saved volumetric calibration and where it is valid.

    Attributes
    ----------
    model : LightFieldModel
    mla_fingerprint : str
        :meth:`MicrolensGrid.fingerprint` of the grid the targets were decoded with.
    spacing_mm : float
        Dot spacing of the target.
    samples1d : int
    offsets_px : (n_views, 2) view offsets used in the fit.
    order : int or None
    summary : dict
        Diagnostics summary at fit time.
    camera : Camera or None
        The camera description the calibration was fitted with: its millimetre
        light-field coordinates ``(u, v, s, t)`` are those of this camera, so every later
        use of the calibration takes its optics from here (``--camera`` overrides).
        None in files written before it was stored.
    """

    model: LightFieldModel
    mla_fingerprint: str
    spacing_mm: float
    samples1d: int
    offsets_px: np.ndarray
    order: int | None = None
    summary: dict[str, Any] = field(default_factory=dict)
    camera: Camera | None = None

    @property
    def method(self) -> str:
        return self.model.method

    def to_dict(self) -> dict[str, Any]:
        return {
            "format": FORMAT, "version": VERSION, "plenoptrack": __version__,
            "created": datetime.now(UTC).isoformat(timespec="seconds"),
            "method": self.method, "order": self.order,
            "mla_fingerprint": self.mla_fingerprint, "spacing_mm": self.spacing_mm,
            "samples1d": self.samples1d, "views_offsets_px": np.asarray(self.offsets_px)
            .tolist(), "model": self.model.to_dict(), "summary": self.summary,
            "camera": None if self.camera is None else self.camera.to_dict(),
        }

    def save(self, path: str | Path) -> None:
        write_json(path, self.to_dict())

    @classmethod
    def load(cls, path: str | Path, grid: MicrolensGrid | None = None) -> CalibrationFile:
        """Load and validate; with ``grid``, refuse a calibration made for another grid."""
        d = read_json(path)
        if not isinstance(d, dict) or d.get("format") != FORMAT:
            raise PlenoptrackError("not a plenoptrack calibration file", path)
        if d.get("version") != VERSION:
            raise PlenoptrackError(f"calibration file version {d.get('version')} is not "
                                   f"supported (this plenoptrack reads version {VERSION})",
                                   path)
        try:
            model = LightFieldModel.from_dict(d["model"])
            cam = d.get("camera")
            cal = cls(model, str(d["mla_fingerprint"]), float(d["spacing_mm"]),
                      int(d["samples1d"]), np.asarray(d["views_offsets_px"], float),
                      d.get("order"), dict(d.get("summary", {})),
                      None if cam is None else Camera.from_dict(cam, path))
        except PlenoptrackError as exc:
            raise PlenoptrackError(exc.reason, path) from None
        except (KeyError, TypeError, ValueError) as exc:
            raise PlenoptrackError(f"calibration file is incomplete or malformed ({exc})",
                                   path) from None
        if cal.method != d.get("method"):
            raise PlenoptrackError("calibration method does not match its model", path)
        if grid is not None:
            cal.check_grid(grid, path)
        return cal

    def check_grid(self, grid: MicrolensGrid, source=None) -> None:
        if grid.fingerprint() != self.mla_fingerprint:
            raise PlenoptrackError(
                f"calibration was made with another microlens grid (fingerprint "
                f"{self.mla_fingerprint}, this grid {grid.fingerprint()}); recalibrate with "
                f"this MLA file or use the MLA file of the calibration", source)


def calibrate(
    targets: list[TargetImage],
    grid: MicrolensGrid,
    *,
    spacing_mm: float,
    method: str = "dlfc",
    order: int | str = "auto",
    camera: Camera | None = None,
    samples1d: int = DEFAULT_SAMPLES1D,
    white: np.ndarray | None = None,
    dark: np.ndarray | None = None,
    origin_px: tuple[float, float] | None = None,
    centroid: str = "weighted",
    heldout: bool = True,
    progress=None,
) -> tuple[CalibrationFile, Diagnostics, pd.DataFrame]:
    """The whole calibration: measure targets, fit, diagnose.

    ``order``: polynomial order of DLFC/VDW (1-4), or ``"auto"`` (default): 3 as in Hall (2019),
    or 4 when it is measurably better on held-out planes (:func:`select_order`; DLFC only,
    and only with at least 7 planes; VDW uses 3).

    ``camera`` (default: the grid's) gives the millimetre light-field coordinates; the
    calibration stores it, so later verbs take their optics from the calibration file.
    ``white`` / ``dark``: flat field and dark frame (see :func:`measure_targets`).

    Returns the calibration, its diagnostics and the dot observations.
    """
    if method not in METHOD_NAMES:
        raise PlenoptrackError(f"unknown calibration method {method!r}; choose one of "
                               f"{', '.join(METHOD_NAMES)}")
    if not (np.isfinite(spacing_mm) and spacing_mm > 0):
        raise PlenoptrackError(f"--spacing-mm must be positive, got {spacing_mm}")
    cam = camera if camera is not None else grid.camera
    if cam is None:
        raise PlenoptrackError("no camera description: (u, v) and (s, t) in mm need the "
                               "optics (give --camera or an MLA file that carries one)")
    auto = isinstance(order, str)
    if auto and order != "auto":
        raise PlenoptrackError(f"order must be 1-4 or 'auto', got {order!r}")
    if auto:
        order = 3
    if method != "thinlens":
        n_planes = len({(t.z_mm, t.path) for t in targets})
        if n_planes <= order + 1:
            raise PlenoptrackError(
                f"an order-{order} {method.upper()} needs more than {order + 1} target depths "
                f"(got {n_planes} images); add planes or lower --order")
    obs = measure_targets(targets, grid, spacing_mm=spacing_mm, camera=cam,
                          samples1d=samples1d, white=white, dark=dark, origin_px=origin_px,
                          centroid=centroid, vdw=(method == "vdw"), progress=progress)
    scores = {}
    if auto and method == "dlfc":
        order, scores = select_order(obs, method, camera=cam)
    model = fit_model(obs, method, order=order, camera=cam)
    diag = diagnose(model, obs, method=method, order=order, camera=cam, heldout=heldout)
    if scores:
        diag.summary["order_selection"] = {str(k): v for k, v in scores.items()}
    offsets = obs[["view", "du_px", "dv_px"]].drop_duplicates().sort_values("view")[
        ["du_px", "dv_px"]].to_numpy(float)
    cal = CalibrationFile(model, grid.fingerprint(), float(spacing_mm), int(samples1d),
                          offsets, order if method != "thinlens" else None, diag.summary,
                          camera=cam)
    return cal, diag, obs
