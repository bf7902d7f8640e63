"""Evaluating the pipeline against simulated truth: a calibrated rig, and particle
results scored against the simulator's spheres.

These tie the simulator (:mod:`plenoptrack.simulate`) to the pipeline so that tests,
benchmarks and experiment planning use one mechanism:

* :func:`simulated_calibration` renders a white image and a dot-card traverse with the
  rig's pose, finds the microlens grid in the white image and fits a volumetric
  calibration -- what a user does in the lab, on known optics.
* :func:`score_particles` matches located particles to the simulator's spheres and
  reports yield, ghosts and the error statistics the issues ask for.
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

__all__ = ["CalibratedRig", "Score", "clean_views", "score_particles",
           "simulated_calibration", "visible_views"]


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
    """

    camera: Camera
    grid: Any
    white: np.ndarray
    calibration: Any
    diagnostics: Any
    tilt_deg: tuple[float, float] = (0.0, 0.0)
    translation_mm: tuple[float, float, float] = (0.0, 0.0, 0.0)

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
) -> CalibratedRig:
    """Render a white image and a dot-card traverse, and calibrate from them.

    The cards stand at ``planes`` depths evenly spaced over ``z_range_mm`` (target frame,
    which the simulator places at the camera's nominal focal plane for zero pose); the
    target frame of the result is therefore the simulator's target frame up to the
    choice of origin dot (the card's (0, 0) dot when it is imaged nearest the sensor
    centre, as for an untranslated rig).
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
                         tuple(translation_mm))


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

