"""Direct Light Field Calibration (Hall (2019) Chapter III.B.iii, Eqs. 7-9), triangulation.

The DLFC maps an object point and an aperture position straight to the microlens plane,
``(s, t) = P(X, Y, Z, u, v)``, with one polynomial (order 3: 56 terms) fitted by least
squares to dot-card observations. Object -> light field is a polynomial evaluation;
light field -> object is a non-linear least-squares problem per point (Hall (2019) Table 14):
find ``(X, Y, Z)`` minimising ``sum_views |P(X, Y, Z, u, v) - (s_m, t_m)|^2``, solved
with Levenberg-Marquardt and the analytic Jacobian, rejecting the worst view while its
discrepancy is too large.

Units: X, Y, Z in mm (target frame), u, v in mm on the aperture plane, s, t in mm on the
microlens plane (see docs/conventions.md).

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

from plenoptrack.calibration.models.base import LightFieldModel
from plenoptrack.calibration.models.polynomial import Polynomial, PolynomialModel, check_planes
from plenoptrack.errors import PlenoptrackError

if TYPE_CHECKING:
    import pandas as pd

    from plenoptrack.camera import Camera

__all__ = ["DLFC", "TAIL_FROM"]

#: Inputs ``(X, Y, Z, u, v)`` from this one on are constant per (target plane, view).
TAIL_FROM = 2


@dataclass
class DLFC(PolynomialModel, LightFieldModel):
    """``(s, t) = P(X, Y, Z, u, v)`` (Hall (2019) Eq. 7), a :class:`Polynomial` with 5 inputs.

    Eq. 9 is this polynomial at order 3 (56 terms); refocusing through it (Eq. 8) is
    :class:`~plenoptrack.calibration.sampler.CalibratedSampler`.

    Attributes
    ----------
    poly : Polynomial
        5 inputs ``(X, Y, Z, u, v)`` mm -> 2 outputs ``(s, t)`` mm.
    volume : (3, 2) ndarray
        Calibrated X, Y, Z ranges, mm (triangulation starts inside it).

    References
    ----------
    .. [1] E. M. Hall, Development and uncertainty characterization of 3D particle location
       from refocused and perspective shifted plenoptic images, PhD dissertation, Auburn
       University, 2019.
    """

    method: ClassVar[str] = "dlfc"
    has_order: ClassVar[bool] = True
    auto_order: ClassVar[bool] = True
    robust_refit: ClassVar[bool] = True
    poly: Polynomial
    volume: np.ndarray

    @classmethod
    def fit(cls, xyz: np.ndarray, uv: np.ndarray, st: np.ndarray, order: int = 3) -> DLFC:
        """Least-squares DLFC from observations.

        Parameters
        ----------
        xyz : (N, 3) known dot positions, mm (target frame).
        uv : (N, 2) aperture coordinates of the view each observation comes from, mm.
        st : (N, 2) measured microlens-plane positions, mm.
        order : int, 1-4 (Hall (2019) uses 3).

        Raises
        ------
        PlenoptrackError
            Too few distinct target planes for the order (a polynomial of order n in Z
            needs at least n + 2 planes for an over-determined fit), or a rank-deficient
            system.
        """
        xyz = np.asarray(xyz, dtype=float)
        check_planes(xyz[:, 2], order, "DLFC")
        x = np.column_stack([xyz, np.asarray(uv, dtype=float)])
        # (Z, u, v) is one of the few (plane, view) pairs: summed by grouped moments
        poly = Polynomial.fit(x, np.asarray(st, dtype=float), order, what="DLFC",
                              tail_from=TAIL_FROM)
        return cls(poly, np.column_stack([xyz.min(axis=0), xyz.max(axis=0)]))

    @classmethod
    def fit_dots(cls, xyz: np.ndarray, uv: np.ndarray, st: np.ndarray, *, order: int,
                 camera: Camera | None = None, stack_dots: pd.DataFrame | None = None
                 ) -> DLFC:
        """:meth:`fit` (``camera`` and ``stack_dots`` are not used)."""
        return cls.fit(xyz, uv, st, order=order)

    def project(self, xyz: np.ndarray, uv: np.ndarray) -> np.ndarray:
        """Object points (N, 3) seen through aperture points (N, 2) -> (s, t) (N, 2), mm."""
        xyz = np.atleast_2d(np.asarray(xyz, dtype=float))
        uv = np.atleast_2d(np.asarray(uv, dtype=float))
        n = max(len(xyz), len(uv))
        if n >= 2048:  # many points through few views: reduce the polynomial per view
            out = self.poly.evaluate_fixed_tail(np.broadcast_to(xyz, (n, 3)),
                                                np.broadcast_to(uv, (n, 2)), n_jac=0,
                                                max_groups=n // 8)
            if out is not None:
                return out[0]
        x = np.column_stack([np.broadcast_to(xyz, (n, 3)), np.broadcast_to(uv, (n, 2))])
        return self.poly(x)

    def jacobian(self, xyz: np.ndarray, uv: np.ndarray) -> np.ndarray:
        """Analytic ``d(s, t) / d(X, Y, Z)``, shape ``(N, 2, 3)``."""
        xyz = np.atleast_2d(np.asarray(xyz, dtype=float))
        uv = np.atleast_2d(np.asarray(uv, dtype=float))
        n = max(len(xyz), len(uv))
        x = np.column_stack([np.broadcast_to(xyz, (n, 3)), np.broadcast_to(uv, (n, 2))])
        return self.poly.evaluate(x, jacobian=3)[1]

    def project_and_jacobian(self, xyz: np.ndarray, uv: np.ndarray
                             ) -> tuple[np.ndarray, np.ndarray]:
        xyz = np.atleast_2d(np.asarray(xyz, dtype=float))
        uv = np.atleast_2d(np.asarray(uv, dtype=float))
        n = max(len(xyz), len(uv))
        if n >= 2048:  # many points through few views: reduce the polynomial per view
            return self.poly.evaluate_fixed_tail(np.broadcast_to(xyz, (n, 3)),
                                                 np.broadcast_to(uv, (n, 2)))
        x = np.column_stack([np.broadcast_to(xyz, (n, 3)), np.broadcast_to(uv, (n, 2))])
        return self.poly.evaluate(x, jacobian=3)

    def _params(self) -> dict[str, Any]:
        return {"polynomial": self.poly.to_dict()}

    @classmethod
    def _from_params(cls, d: dict[str, Any], volume: np.ndarray) -> DLFC:
        poly = Polynomial.from_dict(d["polynomial"])
        if poly.n_in != 5 or poly.coef.shape[1] != 2:
            raise PlenoptrackError("a DLFC polynomial maps 5 inputs to 2 outputs")
        return cls(poly, volume)
