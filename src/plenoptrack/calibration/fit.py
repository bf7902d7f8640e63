"""From dot-card images to a saved volumetric calibration (Hall (2019) Chapter III, App. B).

:func:`calibrate` runs the pipeline, one module per step:

1. :func:`~plenoptrack.calibration.manifest.read_manifest` -- the target images and their
   depths (``manifest.py``).
2. :func:`~plenoptrack.calibration.measure.measure_targets` -- decode each image,
   perspective views, dots per view with grid indices
   (:func:`~plenoptrack.calibration.targets.detect_target`), then
   :func:`~plenoptrack.calibration.measure.reconcile_planes` so that one physical dot has
   one ``(i, j)`` at every depth (``measure.py``; VDW's focal stacks in
   ``measure_vdw.py``).
3. :func:`~plenoptrack.calibration.models.fitting.fit_model` -- thin lens, VDW or DLFC on
   the observations, with one robust re-fit that drops gross mis-detections; the order by
   held-out error with :func:`select_order` (``order="auto"``). A DLFC's fits -- the order
   selection's, the calibration's and the held-out checks' -- solve one set of per-plane
   normal equations (:class:`~plenoptrack.calibration.models.fitting.PlaneFits`), summed
   once in bounded memory.
4. :func:`~plenoptrack.calibration.diagnostics.diagnose` -- ``(s, t)`` residuals by target
   depth and by view radius, and leave-one-plane-out errors (the held-out check of
   Hall (2019) Chapter III.C).
5. :class:`~plenoptrack.calibration.file.CalibrationFile` -- the versioned JSON a
   calibration is saved as; loading validates it and refuses another microlens grid.

References
----------
.. [1] E. M. Hall, Development and uncertainty characterization of 3D particle location
   from refocused and perspective shifted plenoptic images, PhD dissertation, Auburn
   University, 2019.
"""

from __future__ import annotations

import numpy as np
import pandas as pd

from plenoptrack.calibration.diagnostics import (
    Diagnostics,
    diagnose,
    heldout_errors,
    write_report,
)
from plenoptrack.calibration.file import FORMAT, VERSION, CalibrationFile
from plenoptrack.calibration.manifest import TargetImage, read_manifest, z_from_filename
from plenoptrack.calibration.measure import (
    apply_dot_tables,
    dot_table,
    measure_targets,
    reconcile_planes,
)
from plenoptrack.calibration.models.fitting import (
    PlaneFits,
    fit_model,
    noise_table,
    plane_fits,
)
from plenoptrack.calibration.models.registry import model_class
from plenoptrack.camera import Camera
from plenoptrack.defaults import CALIBRATION_METHODS, DEFAULT_SAMPLES1D
from plenoptrack.errors import ParameterError, PlenoptrackError
from plenoptrack.mla.grid import MicrolensGrid

#: The method names (re-exported for the old path: the list is
#: :data:`plenoptrack.defaults.CALIBRATION_METHODS`).
METHOD_NAMES = CALIBRATION_METHODS
#: The DLFC orders ``order="auto"`` chooses from (:func:`select_order`).
ORDER_CANDIDATES = (3, 4)

__all__ = [
    "calibrate", "select_order",
    # re-exported for the old path plenoptrack.calibration.fit (they live in manifest,
    # measure, models.fitting, diagnostics and file)
    "FORMAT", "METHOD_NAMES", "VERSION", "CalibrationFile", "Diagnostics", "TargetImage",
    "apply_dot_tables", "diagnose", "dot_table", "fit_model", "heldout_errors",
    "measure_targets", "noise_table", "read_manifest", "reconcile_planes", "write_report",
    "z_from_filename",
]


def calibrate(
    targets: list[TargetImage],
    grid: MicrolensGrid,
    *,
    spacing_mm: float,
    method: str = CALIBRATION_METHODS[0],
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
    cls = model_class(method)
    if not (np.isfinite(spacing_mm) and spacing_mm > 0):
        raise ParameterError("spacing_mm", f"must be positive, got {spacing_mm}")
    cam = camera if camera is not None else grid.camera
    if cam is None:
        raise ParameterError("camera", "is needed: (u, v) and (s, t) in mm need the optics "
                             "(give a camera, or a grid that carries one)")
    auto = isinstance(order, str)
    if auto and order != "auto":
        raise ParameterError("order", f"must be 1-4 or 'auto', got {order!r}")
    if auto:
        order = 3
    if cls.has_order:
        n_planes = len({(t.z_mm, t.path) for t in targets})
        if n_planes <= order + 1:
            raise ParameterError(
                "order", f"{order} of a {method.upper()} needs more than {order + 1} target "
                f"depths (got {n_planes} images): add planes or lower it")
    obs = measure_targets(targets, grid, spacing_mm=spacing_mm, camera=cam,
                          samples1d=samples1d, white=white, dark=dark, origin_px=origin_px,
                          centroid=centroid, vdw=cls.needs_focal_stacks,
                          progress=progress)
    scores = {}
    # a DLFC's fits (order selection, the calibration, held-out checks) share one set of
    # per-plane normal equations, summed to the highest order they need
    fits = plane_fits(obs, method, max(ORDER_CANDIDATES) if auto else order)
    if auto and cls.auto_order:
        order, scores = select_order(obs, method, camera=cam, fits=fits)
    model = fit_model(obs, method, order=order, camera=cam, fits=fits)
    diag = diagnose(model, obs, method=method, order=order, camera=cam, heldout=heldout,
                    fits=fits)
    del fits
    if scores:
        diag.summary["order_selection"] = {str(k): v for k, v in scores.items()}
    offsets = obs[["view", "du_px", "dv_px"]].drop_duplicates().sort_values("view")[
        ["du_px", "dv_px"]].to_numpy(float)
    cal = CalibrationFile(model, grid.fingerprint(), float(spacing_mm), int(samples1d),
                          offsets, order if cls.has_order else None, diag.summary,
                          camera=cam)
    return cal, diag, obs


def select_order(obs: pd.DataFrame, method: str, *, camera: Camera | None = None,
                 candidates: tuple[int, ...] = ORDER_CANDIDATES,
                 fits: PlaneFits | None = None) -> tuple[int, dict[int, float]]:
    """Polynomial order with the smallest held-out error (``order="auto"``).

    ``fits``: the per-plane normal equations of ``obs`` up to ``max(candidates)``
    (:func:`~plenoptrack.calibration.models.fitting.plane_fits`) when the caller has
    them; else they are summed here, once for all candidates.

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
    usable = [o for o in candidates if n - 1 > o + 1]
    if usable and (fits is None or fits.order < max(usable)):
        fits = plane_fits(obs, method, max(usable))
    for order in usable:
        ho, note = heldout_errors(obs, method, order=order, camera=camera, planes=picks,
                                  fits=fits)
        if note or not len(ho):
            continue
        w = ho.n_dots.to_numpy(float)
        e2 = ((ho.rms_x_mm**2 + ho.rms_y_mm**2) / sx**2 + ho.rms_z_mm**2 / sz**2).to_numpy()
        scores[order] = float(np.sqrt(np.average(e2, weights=w)))
    if not scores:
        return candidates[0], scores
    best = min(scores, key=lambda o: (scores[o] * (1.0 if o == candidates[0] else 1.05), o))
    return best, scores


