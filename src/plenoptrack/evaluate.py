"""Evaluating the pipeline against simulated truth: a calibrated rig, and particle
results scored against the simulator's spheres.

These tie the simulator (:mod:`plenoptrack.simulate`) to the pipeline so that tests,
benchmarks and experiment planning use one mechanism:

* :func:`simulated_calibration` renders a white image and a dot-card traverse with the
  rig's pose, finds the microlens grid in the white image and fits a volumetric
  calibration -- what a user does in the lab, on known optics.
* :func:`score_particles` matches located particles to the simulator's spheres and
  reports yield, ghosts and the error statistics the issues ask for.
* :func:`score_tracks` matches found tracks to true trajectories, frame by frame, and
  reports link precision and recall, track purity and completeness, the fraction of
  complete tracks and the RMS velocity error per axis (``docs/tracking.md``).
* :func:`clean_views` and :func:`visible_views` count, per sphere, the views in which its
  image can be segmented at all (a property of the scene, not of the method).
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import pandas as pd
from scipy.optimize import linear_sum_assignment
from scipy.spatial import cKDTree

from plenoptrack.camera import Camera

__all__ = ["CalibratedRig", "Score", "TrackScore", "clean_views", "score_particles",
           "score_tracks", "simulated_calibration", "visible_views"]


@dataclass
class CalibratedRig:
    """A simulated rig after white-image and volumetric calibration.

    Attributes
    ----------
    camera : Camera
    grid : MicrolensGrid
        Found from the rendered white image (not the ground truth).
    white : ndarray
        The white image (for flat-fielding frames).
    calibration : CalibrationFile
    diagnostics : Diagnostics
    tilt_deg, translation_mm : the rig pose used for every rendered scene.
    targets : list of TargetImage
        The rendered dot cards and their spacing (mm), when kept
        (``simulated_calibration(keep_targets=True)``; :meth:`refit`).
    """

    camera: Camera
    grid: Any
    white: np.ndarray
    calibration: Any
    diagnostics: Any
    tilt_deg: tuple[float, float] = (0.0, 0.0)
    translation_mm: tuple[float, float, float] = (0.0, 0.0, 0.0)
    targets: tuple[list, float] | None = None

    def refit(self, method: str, order: int | str = "auto") -> CalibratedRig:
        """The same rig calibrated from the same dot cards by another method."""
        from plenoptrack.calibration import calibrate

        if self.targets is None:
            raise ValueError("the dot cards were not kept: simulated_calibration("
                             "keep_targets=True)")
        images, spacing = self.targets
        cal, diag, _ = calibrate(images, self.grid, spacing_mm=spacing, method=method,
                                 order=order, camera=self.camera, white=self.white,
                                 heldout=False)
        return CalibratedRig(self.camera, self.grid, self.white, cal, diag, self.tilt_deg,
                             self.translation_mm, self.targets)

    def render(self, scene, **kw):
        """Render ``scene`` with the rig's pose (keywords as :func:`render`)."""
        from plenoptrack.simulate.render import render

        return render(self.camera, scene, tilt_deg=self.tilt_deg,
                      translation_mm=self.translation_mm, **kw)


def simulated_calibration(
    camera: Camera,
    *,
    z_range_mm: tuple[float, float] = (-10.0, 10.0),
    planes: int = 11,
    spacing_mm: float = 0.8,
    dot_diameter_mm: float = 0.4,
    method: str = "dlfc",
    order: int | str = "auto",
    tilt_deg: tuple[float, float] = (0.0, 0.0),
    translation_mm: tuple[float, float, float] = (0.0, 0.0, 0.0),
    rays_per_pixel: int = 16,
    seed: int = 0,
    heldout: bool = False,
    keep_targets: bool = False,
) -> CalibratedRig:
    """Render a white image and a dot-card traverse, and calibrate from them.

    The cards stand at ``planes`` depths evenly spaced over ``z_range_mm`` (target frame,
    which the simulator places at the camera's nominal focal plane for zero pose); the
    target frame of the result is therefore the simulator's target frame up to the
    choice of origin dot (the card's (0, 0) dot when it is imaged nearest the sensor
    centre, as for an untranslated rig). ``keep_targets``: keep the rendered cards in the
    result, so that :meth:`CalibratedRig.refit` can calibrate them by another method.
    """
    from plenoptrack.calibration import TargetImage, calibrate
    from plenoptrack.mla import calibrate_white
    from plenoptrack.simulate.render import render
    from plenoptrack.simulate.scenes import DotCard, White

    white = render(camera, White(), noise=False, rays_per_pixel=rays_per_pixel).image
    grid = calibrate_white(white, camera=camera)
    images = []
    for k, z in enumerate(np.linspace(*z_range_mm, planes)):
        r = render(camera, DotCard(float(z), spacing_mm, dot_diameter_mm),
                   rays_per_pixel=rays_per_pixel, seed=seed + 1 + k, tilt_deg=tilt_deg,
                   translation_mm=translation_mm)
        images.append(TargetImage(Path(f"card_z{z:+06.2f}mm.tif"), float(z), image=r.image))
    cal, diag, _ = calibrate(images, grid, spacing_mm=spacing_mm, method=method, order=order,
                             camera=camera, white=white, heldout=heldout)
    return CalibratedRig(camera, grid, white, cal, diag, tuple(tilt_deg),
                         tuple(translation_mm),
                         (images, float(spacing_mm)) if keep_targets else None)


@dataclass
class Score:
    """Located particles against the truth.

    Attributes
    ----------
    n_true, n_found, n_matched : int
    yield_ : float
        Matched / true.
    ghosts : float
        Unmatched found / found.
    errors : DataFrame
        Per matched particle: ``dx_mm, dy_mm, dz_mm, dd_mm`` (found - true; diameter),
        ``z_mm`` (true).
    summary : dict
        ``mean_dz_mm, sigma_z_mm, sigma_xy_mm (per axis, pooled), mae_diameter_mm``, ...
    """

    n_true: int
    n_found: int
    n_matched: int
    yield_: float
    ghosts: float
    errors: pd.DataFrame
    summary: dict[str, float] = field(default_factory=dict)


def score_particles(found: pd.DataFrame, truth: pd.DataFrame, *, match_mm: float = 1.0,
                    z_weight: float = 0.2) -> Score:
    """One-to-one matching of found particles to true spheres (Hungarian assignment on a
    distance that weights depth by ``z_weight``, since depth errors are larger), accepting
    pairs within ``match_mm`` of that distance.

    Both tables have ``x_mm, y_mm, z_mm`` (same frame) and ``diameter_mm``.
    """
    t = truth[["x_mm", "y_mm", "z_mm"]].to_numpy(float)
    f = found[["x_mm", "y_mm", "z_mm"]].to_numpy(float) if len(found) else np.zeros((0, 3))
    w = np.array([1.0, 1.0, z_weight])
    pairs = []
    if len(f) and len(t):
        tree = cKDTree(t * w)
        cand = tree.query_ball_point(f * w, match_mm)
        cost = np.full((len(f), len(t)), 1e6)
        for i, js in enumerate(cand):
            for j in js:
                cost[i, j] = np.linalg.norm((f[i] - t[j]) * w)
        ri, ci = linear_sum_assignment(cost)
        pairs = [(i, j) for i, j in zip(ri, ci, strict=True) if cost[i, j] <= match_mm]
    fi = np.array([p[0] for p in pairs], dtype=np.int64)
    ti = np.array([p[1] for p in pairs], dtype=np.int64)
    e = f[fi] - t[ti] if len(pairs) else np.zeros((0, 3))
    dd = (found["diameter_mm"].to_numpy(float)[fi] - truth["diameter_mm"].to_numpy(float)[ti]
          if len(pairs) else np.zeros(0))
    errors = pd.DataFrame({"dx_mm": e[:, 0], "dy_mm": e[:, 1], "dz_mm": e[:, 2], "dd_mm": dd,
                           "z_mm": t[ti, 2] if len(pairs) else np.zeros(0)})
    n_m = len(pairs)
    summary = {
        "yield": n_m / max(len(t), 1), "ghosts": (len(f) - n_m) / max(len(f), 1),
        "mean_dz_mm": float(np.mean(e[:, 2])) if n_m else np.nan,
        "sigma_z_mm": float(np.std(e[:, 2])) if n_m > 1 else np.nan,
        "sigma_x_mm": float(np.std(e[:, 0])) if n_m > 1 else np.nan,
        "sigma_y_mm": float(np.std(e[:, 1])) if n_m > 1 else np.nan,
        "mae_diameter_mm": float(np.nanmean(np.abs(dd))) if n_m else np.nan,
        "mean_diameter_error_mm": float(np.nanmean(dd)) if n_m else np.nan,
    }
    return Score(len(t), len(f), n_m, summary["yield"], summary["ghosts"], errors, summary)


def clean_views(truth: pd.DataFrame, model, uv_mm: np.ndarray, *, magnification: float,
                margin_mm: float = 0.0) -> np.ndarray:
    """Number of views in which each sphere's image touches no other sphere's image.

    Images are discs of radius ``|M| d / 2`` (+ ``margin_mm``) on the microlens plane at
    ``model.project(centre, uv)`` for every view ``uv_mm`` (n_views, 2). A sphere with
    fewer clean views than a locator's ``min_views`` cannot be separated from its
    neighbours by any per-view segmentation: the issue's yield is also reported over the
    spheres that have enough clean views (a property of the scene, not of the method).
    """
    xyz = truth[["x_mm", "y_mm", "z_mm"]].to_numpy(float)
    r = 0.5 * abs(magnification) * truth["diameter_mm"].to_numpy(float) + margin_mm
    n, v = len(xyz), len(uv_mm)
    if n == 0:
        return np.zeros(0, dtype=np.int64)
    st = model.project(np.repeat(xyz, v, axis=0), np.tile(uv_mm, (n, 1))).reshape(n, v, 2)
    clean = np.zeros(n, dtype=np.int64)
    for m in range(v):
        tree = cKDTree(st[:, m])
        pairs = tree.query_pairs(2 * r.max())
        bad = np.zeros(n, dtype=bool)
        for i, j in pairs:
            if np.hypot(*(st[i, m] - st[j, m])) < r[i] + r[j]:
                bad[i] = bad[j] = True
        clean += ~bad
    return clean


def visible_views(truth: pd.DataFrame, model, views, *, magnification: float,
                  margin_px: float = 2.0) -> np.ndarray:
    """Number of views in which each sphere's whole image lies inside the view's valid
    area (on the view grid and on valid pixels, the disc of radius ``|M| d / 2`` grown by
    ``margin_px`` view pixels for the blur at ``model.project(centre, uv)``).

    A sphere at the edge of the field is imaged partly outside the microlens array in
    many views; per-view segmentation rejects partial images (their centroids are
    biased), so a sphere with fewer such views than a locator's ``min_views`` is outside
    the measurement volume, whatever the method.

    Parameters
    ----------
    truth : DataFrame
        ``x_mm, y_mm, z_mm, diameter_mm`` (target frame).
    model : LightFieldModel
        The calibration (or the rig's true model) that projects centres to ``(s, t)``.
    views : plenoptrack.lightfield.Views
        The perspective views (their valid pixels and ``uv_mm``).
    magnification : float
        Nominal magnification (image radius on the microlens plane).
    margin_px : float
        Growth of the disc, view px.
    """
    xyz = truth[["x_mm", "y_mm", "z_mm"]].to_numpy(float)
    n, v = len(xyz), views.n_views
    if n == 0:
        return np.zeros(0, dtype=np.int64)
    uv = np.asarray(views.uv_mm, float)
    st = model.project(np.repeat(xyz, v, axis=0), np.tile(uv, (n, 1))).reshape(n, v, 2)
    row, col = views.pixel_of_st(st[..., 0], st[..., 1])
    r_px = (0.5 * abs(magnification) * truth["diameter_mm"].to_numpy(float) / views.step_mm
            + margin_px)
    valid = np.isfinite(np.asarray(views.images))
    n_r, n_c = valid.shape[1:]
    out = np.zeros(n, dtype=np.int64)
    for i in range(n):
        for m in range(v):
            r0, r1 = math.floor(row[i, m] - r_px[i]), math.ceil(row[i, m] + r_px[i])
            c0, c1 = math.floor(col[i, m] - r_px[i]), math.ceil(col[i, m] + r_px[i])
            if r0 < 0 or c0 < 0 or r1 >= n_r or c1 >= n_c:
                continue
            out[i] += bool(valid[m, r0:r1 + 1, c0:c1 + 1].all())
    return out



@dataclass
class TrackScore:
    """Found tracks against the true trajectories (:func:`score_tracks`).

    Attributes
    ----------
    n_true_links : int
        Linkable true links: pairs of consecutive matched detections of one true particle
        (the links a perfect linker could make from these detections).
    n_found_links, n_correct_links : int
        Links of the found tracks (consecutive detections of one track), and those whose
        two ends match one true particle at consecutive matched detections of it.
    link_precision, link_recall : float
        Correct / found links, correct / linkable true links.
    purity : float
        Detections that belong to their track's dominant true particle / all detections
        of the found tracks.
    completeness : float
        Target effectiveness: for each true particle, the detections of it in the one
        found track that holds most of them; their sum / all true detections.
    complete_fraction : float
        True particles one found track follows through every frame of the truth.
    detection_yield : float
        Matched / true detections.
    rms_velocity_mm_s : (float, float, float)
        RMS error of ``u, v, w`` (found - true) over the matched detections with finite
        velocities, mm/s (NaN when the tables lack them).
    n_tracks, n_particles : int
        Found tracks, true particles.
    matched : DataFrame
        Per found detection (the rows of the tracks table, its order): ``true_particle``
        (-1 unmatched), ``true_row`` (row of the truth table, -1).
    """

    n_true_links: int
    n_found_links: int
    n_correct_links: int
    link_precision: float
    link_recall: float
    purity: float
    completeness: float
    complete_fraction: float
    detection_yield: float
    rms_velocity_mm_s: tuple[float, float, float]
    n_tracks: int
    n_particles: int
    matched: pd.DataFrame = field(repr=False, default_factory=pd.DataFrame)

    def summary(self) -> dict[str, float]:
        """The figures as a flat dict (for benchmark tables)."""
        u, v, w = self.rms_velocity_mm_s
        return {"link_precision": self.link_precision, "link_recall": self.link_recall,
                "purity": self.purity, "completeness": self.completeness,
                "complete_fraction": self.complete_fraction,
                "detection_yield": self.detection_yield, "rms_u_mm_s": u, "rms_v_mm_s": v,
                "rms_w_mm_s": w, "n_tracks": self.n_tracks, "n_particles": self.n_particles}


def _match_frames(tracks: pd.DataFrame, truth: pd.DataFrame, radius) -> np.ndarray:
    """Truth row matched to each tracks row (-1), frame by frame."""
    from plenoptrack.track import match_points

    cols = ["x_mm", "y_mm", "z_mm"]
    fa, fb = tracks["frame"].to_numpy(np.int64), truth["frame"].to_numpy(np.int64)
    pa, pb = tracks[cols].to_numpy(float), truth[cols].to_numpy(float)
    oa, ob = np.argsort(fa, kind="stable"), np.argsort(fb, kind="stable")
    ua, sa = np.unique(fa[oa], return_index=True)
    ub, sb = np.unique(fb[ob], return_index=True)
    ea, eb = np.append(sa[1:], len(oa)), np.append(sb[1:], len(ob))
    where_b = dict(zip(ub.tolist(), range(len(ub)), strict=True))
    out = np.full(len(fa), -1, np.int64)
    for k, f in enumerate(ua.tolist()):
        q = where_b.get(f)
        if q is None:
            continue
        ra, rb = oa[sa[k]:ea[k]], ob[sb[q]:eb[q]]
        ia, ib = match_points(pa[ra], pb[rb], radius)
        out[ra[ia]] = rb[ib]
    return out


def _dominant(group: np.ndarray, label: np.ndarray, n_groups: int) -> np.ndarray:
    """For each group, the count of its most frequent label (labels >= 0 only)."""
    keep = label >= 0
    g, lab = group[keep], label[keep]
    best = np.zeros(n_groups, np.int64)
    if len(g):
        pairs, counts = np.unique(np.stack([g, lab], axis=1), axis=0, return_counts=True)
        np.maximum.at(best, pairs[:, 0], counts)
    return best


def score_tracks(tracks: pd.DataFrame, truth: pd.DataFrame, *, match_mm: float = 1.0,
                 z_weight: float = 0.2) -> TrackScore:
    """Score found tracks against the true trajectories (definitions: ``docs/tracking.md``).

    Found detections are matched to the truth frame by frame, one to one, by the
    assignment of least total squared distance among the pairs within ``match_mm`` of
    the distance that weights depth by ``z_weight`` (depth errors are larger; as
    :func:`score_particles`).

    Parameters
    ----------
    tracks : DataFrame
        ``particle, frame, x_mm, y_mm, z_mm`` (and ``u_mm_s, v_mm_s, w_mm_s``), as
        :func:`plenoptrack.track.link` returns.
    truth : DataFrame
        ``particle`` (true id), ``frame``, ``x_mm, y_mm, z_mm`` (and the true velocities).
    match_mm : float
        Largest weighted distance of a match, mm.
    z_weight : float
        Weight of the depth difference in that distance.

    Returns
    -------
    TrackScore

    Examples
    --------
    >>> import pandas as pd
    >>> truth = pd.DataFrame({"particle": [0, 0, 0], "frame": [0, 1, 2],
    ...                       "x_mm": [0.0, 1.0, 2.0], "y_mm": 0.0, "z_mm": 0.0})
    >>> found = truth.assign(particle=[5, 5, 6])  # the track breaks after frame 1
    >>> s = score_tracks(found, truth)
    >>> s.link_precision, s.link_recall, s.purity, round(s.completeness, 3)
    (1.0, 0.5, 1.0, 0.667)
    """
    radius = (match_mm, match_mm, match_mm / z_weight)
    true_row = _match_frames(tracks, truth, radius)
    t_pid = truth["particle"].to_numpy(np.int64)
    t_frame = truth["frame"].to_numpy(np.int64)
    true_pid = np.where(true_row >= 0, t_pid[np.maximum(true_row, 0)], -1)
    # next matched truth row of the same particle (the linkable true links)
    matched_t = np.zeros(len(truth), bool)
    matched_t[true_row[true_row >= 0]] = True
    tm = np.flatnonzero(matched_t)
    tm = tm[np.lexsort((t_frame[tm], t_pid[tm]))]
    nxt = np.full(len(truth), -1, np.int64)
    same = t_pid[tm[1:]] == t_pid[tm[:-1]]
    nxt[tm[:-1][same]] = tm[1:][same]
    n_true_links = int(same.sum())
    # found links
    f_pid = tracks["particle"].to_numpy(np.int64)
    fo = np.lexsort((tracks["frame"].to_numpy(np.int64), f_pid))
    link = f_pid[fo[1:]] == f_pid[fo[:-1]]
    a, b = fo[:-1][link], fo[1:][link]
    ok = (true_row[a] >= 0) & (true_row[b] >= 0) & (nxt[np.maximum(true_row[a], 0)]
                                                    == true_row[b])
    n_found, n_ok = int(link.sum()), int(ok.sum())
    # purity and completeness
    _, f_idx = np.unique(f_pid, return_inverse=True)
    n_tracks = int(f_idx.max()) + 1 if len(f_idx) else 0
    t_ids, t_idx = np.unique(t_pid, return_inverse=True)
    t_len = np.bincount(t_idx, minlength=len(t_ids))
    lab_t = np.where(true_row >= 0, t_idx[np.maximum(true_row, 0)], -1)
    purity = _dominant(f_idx, lab_t, n_tracks).sum() / max(len(tracks), 1)
    m = lab_t >= 0
    best = _dominant(lab_t[m], f_idx[m], len(t_ids))
    rms = [np.nan] * 3
    vcols = ["u_mm_s", "v_mm_s", "w_mm_s"]
    if all(c in tracks.columns for c in vcols) and all(c in truth.columns for c in vcols):
        fv = tracks[vcols].to_numpy(float)[m]
        tv = truth[vcols].to_numpy(float)[true_row[m]]
        good = np.isfinite(fv).all(axis=1) & np.isfinite(tv).all(axis=1)
        if good.any():
            rms = [float(v) for v in np.sqrt(np.mean((fv[good] - tv[good]) ** 2, axis=0))]
    matched = pd.DataFrame({"true_particle": true_pid, "true_row": true_row},
                           index=tracks.index)
    return TrackScore(
        n_true_links=n_true_links, n_found_links=n_found, n_correct_links=n_ok,
        link_precision=n_ok / n_found if n_found else np.nan,
        link_recall=n_ok / n_true_links if n_true_links else np.nan,
        purity=float(purity), completeness=float(best.sum() / max(t_len.sum(), 1)),
        complete_fraction=float(np.mean(best == t_len)) if len(t_ids) else np.nan,
        detection_yield=float(m.sum() / max(len(truth), 1)),
        rms_velocity_mm_s=tuple(rms), n_tracks=n_tracks, n_particles=len(t_ids),
        matched=matched)
