"""Thin-lens calibration (Hall (2019) Eq. 5): the nominal optics, the target's pose fitted.

The thin-lens model uses only what the camera file says -- main-lens focal length and
magnification -- to map an object point to the light field (Hall (2019) Eq. 5, inverted by
:meth:`plenoptrack.camera.ThinLens.object_to_lightfield`). Eq. 5 works in the camera's
image-aligned frame with ``z`` from the nominal focal plane, while the calibration targets
define the world frame (``docs/conventions.md``: origin dot, lattice axes, manifest Z). To
compare like with like, the rigid pose of the target frame in the camera frame (3 rotation
angles, 3 translations) is fitted to the dot observations; nothing else is. Its remaining
errors are therefore those of the optics model itself: lens distortion, a wrong nominal
magnification or focal length -- what the volumetric calibrations (VDW, DLFC) exist to
remove (Hall (2019) Chapter III.A).

References
----------
.. [1] E. M. Hall, Development and uncertainty characterization of 3D particle location
   from refocused and perspective shifted plenoptic images, PhD dissertation, Auburn
   University, 2019.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import TYPE_CHECKING, Any, ClassVar

import numpy as np
from scipy.spatial.transform import Rotation

from plenoptrack.calibration.models.base import LightFieldModel
from plenoptrack.camera import ThinLens
from plenoptrack.errors import PlenoptrackError

if TYPE_CHECKING:
    import pandas as pd

    from plenoptrack.camera import Camera

__all__ = ["ThinLensModel"]


@dataclass
class ThinLensModel(LightFieldModel):
    """Hall (2019) Eq. 5 with a fitted target pose.

    Attributes
    ----------
    lens : ThinLens
        Nominal main-lens focal length (mm) and magnification (negative).
    rotvec : (3,) ndarray
        Rotation of the target frame into the camera frame, as a rotation vector (rad).
    translation_mm : (3,) ndarray
        Camera-frame position (x, y, z from the nominal focal plane) of the target origin.
    volume : (3, 2) ndarray
        Calibrated X, Y, Z ranges (target frame), mm.

    References
    ----------
    .. [1] E. M. Hall, Development and uncertainty characterization of 3D particle location
       from refocused and perspective shifted plenoptic images, PhD dissertation, Auburn
       University, 2019.
    """

    method: ClassVar[str] = "thinlens"
    needs_optics: ClassVar[bool] = True
    lens: ThinLens
    rotvec: np.ndarray
    translation_mm: np.ndarray
    volume: np.ndarray

    @property
    def rotation(self) -> np.ndarray:
        return Rotation.from_rotvec(self.rotvec).as_matrix()

    def to_camera(self, xyz: np.ndarray) -> np.ndarray:
        """Target-frame points (N, 3) -> camera frame (x, y image-aligned; z from the
        nominal focal plane), mm."""
        return np.atleast_2d(np.asarray(xyz, float)) @ self.rotation.T + self.translation_mm

    def project(self, xyz: np.ndarray, uv: np.ndarray) -> np.ndarray:
        c = self.to_camera(xyz)
        uv = np.atleast_2d(np.asarray(uv, dtype=float))
        s, t = self.lens.object_to_lightfield(c[:, 0], c[:, 1], c[:, 2], uv[:, 0], uv[:, 1])
        return np.column_stack([s, t])

    @classmethod
    def fit(cls, xyz: np.ndarray, uv: np.ndarray, st: np.ndarray, *,
            focal_length_mm: float, magnification: float,
            max_points: int = 20000) -> ThinLensModel:
        """Fit the target pose (6 parameters) to dot observations.

        Parameters
        ----------
        xyz : (N, 3) known dot positions, target frame, mm.
        uv, st : (N, 2) aperture and measured microlens-plane coordinates, mm.
        focal_length_mm, magnification : nominal optics (camera file, ``[main_lens]``).
        max_points : int
            Observations used in the pose fit (an even subsample when there are more).
        """
        xyz = np.asarray(xyz, float)
        uv = np.asarray(uv, float)
        st = np.asarray(st, float)
        if len(xyz) < 6:
            raise PlenoptrackError(f"thin-lens pose fit needs at least 6 observations, "
                                   f"got {len(xyz)}")
        lens = ThinLens(float(focal_length_mm), float(magnification))
        vol = np.column_stack([xyz.min(axis=0), xyz.max(axis=0)])
        sel = np.linspace(0, len(xyz) - 1, min(len(xyz), max_points)).astype(np.int64)
        x_s, uv_s, st_s = xyz[sel], uv[sel], st[sel]

        def residual(p):
            m = cls(lens, p[:3], p[3:], vol)
            return (m.project(x_s, uv_s) - st_s).ravel()

        p0 = np.zeros(6)
        p0[5] = -float(np.median(xyz[:, 2]))
        from scipy.optimize import least_squares  # imported here: 0.07 s of every start

        sol = least_squares(residual, p0, method="lm", x_scale=np.r_[0.01, 0.01, 0.01,
                                                                     1.0, 1.0, 1.0])
        return cls(lens, sol.x[:3], sol.x[3:], vol)

    @classmethod
    def fit_dots(cls, xyz: np.ndarray, uv: np.ndarray, st: np.ndarray, *, order: int,
                 camera: Camera | None, stack_dots: pd.DataFrame | None = None
                 ) -> ThinLensModel:
        """:meth:`fit` with the camera's nominal optics (``order`` and ``stack_dots``
        are not used)."""
        ml = camera.main_lens
        return cls.fit(xyz, uv, st, focal_length_mm=ml.focal_length_mm,
                       magnification=ml.magnification)

    def _params(self) -> dict[str, Any]:
        return {"focal_length_mm": self.lens.f, "magnification": self.lens.M,
                "rotvec": self.rotvec.tolist(), "translation_mm": self.translation_mm.tolist()}

    @classmethod
    def _from_params(cls, d: dict[str, Any], volume: np.ndarray) -> ThinLensModel:
        rv = np.asarray(d["rotvec"], float)
        tr = np.asarray(d["translation_mm"], float)
        if rv.shape != (3,) or tr.shape != (3,):
            raise PlenoptrackError("thin-lens rotvec and translation_mm need 3 values each")
        return cls(ThinLens(float(d["focal_length_mm"]), float(d["magnification"])), rv, tr,
                   volume)
