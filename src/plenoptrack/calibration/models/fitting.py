"""Fitting one calibration method to dot observations (Hall (2019) Chapter III.B).

:func:`fit_model` looks the method up in the registry and fits its model class to the
observations of :func:`plenoptrack.calibration.measure.measure_targets` through the one
call every model has (:meth:`~plenoptrack.calibration.models.base.LightFieldModel.fit_dots`),
re-fits once without gross mis-detections where the model says that pays, and attaches
:func:`noise_table`, the residual scatter by aperture radius that weights triangulation.

References
----------
.. [1] E. M. Hall, Development and uncertainty characterization of 3D particle location
   from refocused and perspective shifted plenoptic images, PhD dissertation, Auburn
   University, 2019.
"""

from __future__ import annotations

import numpy as np
import pandas as pd

from plenoptrack.calibration.models.base import LightFieldModel
from plenoptrack.calibration.models.registry import model_class
from plenoptrack.camera import Camera
from plenoptrack.defaults import CALIBRATION_METHODS
from plenoptrack.errors import PlenoptrackError

__all__ = ["fit_model", "noise_table"]


def fit_model(obs: pd.DataFrame, method: str = CALIBRATION_METHODS[0], *, order: int = 3,
              camera: Camera | None = None, robust: bool = True) -> LightFieldModel:
    """Fit one calibration method to dot observations.

    Parameters
    ----------
    obs : DataFrame
        Rows with ``X_mm, Y_mm, Z_mm, u_mm, v_mm, s_mm, t_mm`` (and ``plane``); for VDW
        ``obs.attrs["stack_dots"]`` (focal-stack dot positions, see
        :func:`~plenoptrack.calibration.measure.measure_targets` with ``vdw=True``).
    method : {"dlfc", "vdw", "thinlens"}
        A name of :data:`~plenoptrack.calibration.models.registry.METHODS`.
    order : int
        Polynomial order (DLFC 1-4; VDW 1-4); ignored by the thin lens.
    camera : Camera
        Nominal optics (focal length, magnification): needed by thin lens and VDW.
    robust : bool
        Re-fit once without observations whose residual exceeds 5 robust sigma (gross
        mis-detections), never dropping more than 1 % (for the methods fitted to the
        ``(s, t)`` observations themselves: DLFC).

    Returns
    -------
    LightFieldModel
        With ``noise`` (:func:`noise_table`) and ``n_dropped`` set.

    Raises
    ------
    PlenoptrackError
        An unknown method, missing optics or focal-stack positions, or a failed fit.
    """
    cls = model_class(method)
    xyz = obs[["X_mm", "Y_mm", "Z_mm"]].to_numpy(float)
    uv = obs[["u_mm", "v_mm"]].to_numpy(float)
    st = obs[["s_mm", "t_mm"]].to_numpy(float)
    if cls.needs_optics and (camera is None or camera.main_lens.magnification is None
                             or camera.main_lens.focal_length_mm is None):
        raise PlenoptrackError(f"the {method} method needs the main-lens focal length and "
                               f"magnification (camera file [main_lens])")
    stack_dots = obs.attrs.get("stack_dots")

    def once(keep):
        return cls.fit_dots(xyz[keep], uv[keep], st[keep], order=order, camera=camera,
                            stack_dots=stack_dots)

    keep = np.ones(len(obs), dtype=bool)
    model = once(keep)
    if robust and cls.robust_refit:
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
