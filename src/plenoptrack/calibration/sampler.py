"""Calibrated refocusing: a ray sampler that uses a volumetric calibration.

:func:`plenoptrack.lightfield.refocus` sums the views along rays given by a
:class:`~plenoptrack.lightfield.refocus.RaySampler` ``(s', t', u, v) -> (s, t)``. With a
calibration the refocus plane is an object-space plane ``Z = z_mm`` (target frame): the
output pixel at ``(s', t')`` is the object point ``(X, Y, z_mm)`` that the centre view
(``u = v = 0``) sees at ``(s', t')``, and every view samples the light field where the
calibration says that point is imaged, ``(s, t) = model.project((X, Y, z_mm), (u, v))``.
Lens distortion and misalignment are therefore corrected in the refocused image.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from plenoptrack.calibration.models.base import LightFieldModel
from plenoptrack.errors import PlenoptrackError

__all__ = ["CalibratedSampler"]


@dataclass
class CalibratedSampler:
    """Ray sampler for refocusing at target-frame depth ``z_mm`` through ``model``.

    Hall (2019) Eq. 8, with ``model.project`` in place of the DLFC polynomial.

    Attributes
    ----------
    model : LightFieldModel
    z_mm : float
        Depth of the refocus plane, target frame, mm.

    References
    ----------
    .. [1] E. M. Hall, Development and uncertainty characterization of 3D particle location
       from refocused and perspective shifted plenoptic images, PhD dissertation, Auburn
       University, 2019.
    """

    model: LightFieldModel
    z_mm: float
    _cache: dict = field(default_factory=dict, repr=False)

    def __post_init__(self) -> None:
        if not np.isfinite(self.z_mm):
            raise PlenoptrackError(f"refocus depth must be finite, got {self.z_mm}")

    def object_points(self, s_prime: np.ndarray, t_prime: np.ndarray) -> np.ndarray:
        """``(X, Y)`` mm at ``Z = z_mm`` seen by the centre view at ``(s', t')`` (Newton)."""
        key = (s_prime.shape, float(s_prime.flat[0]), float(s_prime.flat[-1]),
               float(t_prime.flat[0]), float(t_prime.flat[-1]))
        if key in self._cache:
            return self._cache[key]
        target = np.column_stack([np.ravel(s_prime), np.ravel(t_prime)])
        z = float(self.z_mm)
        m = self.model
        # affine start from a 3 x 3 sample of the calibrated volume
        vx = np.linspace(*m.volume[0], 3)
        vy = np.linspace(*m.volume[1], 3)
        gx, gy = (a.ravel() for a in np.meshgrid(vx, vy))
        xyz = np.column_stack([gx, gy, np.full(gx.shape, z)])
        st = m.project(xyz, np.zeros((len(gx), 2)))
        a = np.column_stack([np.ones(len(gx)), st])
        coef = np.linalg.lstsq(a, np.column_stack([gx, gy]), rcond=None)[0]
        xy = np.column_stack([np.ones(len(target)), target]) @ coef
        zero = np.zeros((1, 2))
        for _ in range(8):
            p = np.column_stack([xy, np.full(len(xy), z)])
            calc, jac = m.project_and_jacobian(p, zero)
            r = calc - target
            j = jac[:, :, :2]
            det = j[:, 0, 0] * j[:, 1, 1] - j[:, 0, 1] * j[:, 1, 0]
            det = np.where(np.abs(det) > 1e-15, det, 1e-15)
            dx = (j[:, 1, 1] * r[:, 0] - j[:, 0, 1] * r[:, 1]) / det
            dy = (-j[:, 1, 0] * r[:, 0] + j[:, 0, 0] * r[:, 1]) / det
            xy = xy - np.column_stack([dx, dy])
            if np.max(np.abs(r)) < 1e-9:
                break
        self._cache = {key: xy}
        return xy

    def __call__(self, s_prime, t_prime, u, v):
        s_prime = np.asarray(s_prime, dtype=float)
        t_prime = np.asarray(t_prime, dtype=float)
        xy = self.object_points(s_prime, t_prime)
        p = np.column_stack([xy, np.full(len(xy), float(self.z_mm))])
        st = self.model.project(p, np.array([[float(u), float(v)]]))
        return st[:, 0].reshape(s_prime.shape), st[:, 1].reshape(s_prime.shape)
