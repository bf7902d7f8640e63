"""Direct Light Field Calibration (seed Chapter III.B.iii, Eqs. 7-9) and triangulation.

The DLFC maps an object point and an aperture position straight to the microlens plane,
``(s, t) = P(X, Y, Z, u, v)``, with one polynomial (order 3: 56 terms) fitted by least
squares to dot-card observations. Object -> light field is a polynomial evaluation;
light field -> object is a non-linear least-squares problem per point (seed Table 14):
find ``(X, Y, Z)`` minimising ``sum_views |P(X, Y, Z, u, v) - (s_m, t_m)|^2``, solved
with Levenberg-Marquardt and the analytic Jacobian, rejecting the worst view while its
discrepancy is too large.

Units: X, Y, Z in mm (target frame), u, v in mm on the aperture plane, s, t in mm on the
microlens plane (see docs/conventions.md).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy.optimize import least_squares

from plenoptrack.calibration.polynomial import Polynomial
from plenoptrack.errors import PlenoptrackError


@dataclass
class Triangulation:
    """Result of triangulating one point from its observations in many views.

    Attributes
    ----------
    xyz : ndarray, shape (3,)
        ``(X, Y, Z)`` mm.
    cov : ndarray, shape (3, 3)
        Covariance of ``xyz`` (mm^2) from the Gauss-Newton normal matrix scaled by the
        residual variance of the kept views.
    residuals : ndarray, shape (n, 2)
        ``(s, t)`` discrepancy (calculated - measured) of every input view, mm.
    used : ndarray of bool, shape (n,)
        Views kept after outlier rejection.
    rms : float
        RMS discrepancy of the kept views (per coordinate), mm.
    converged : bool
    """

    xyz: np.ndarray
    cov: np.ndarray
    residuals: np.ndarray
    used: np.ndarray
    rms: float
    converged: bool

    @property
    def n_views(self) -> int:
        return int(self.used.sum())

    @property
    def sigma(self) -> np.ndarray:
        """Standard deviations of X, Y, Z, mm."""
        return np.sqrt(np.clip(np.diag(self.cov), 0, None))


@dataclass
class DLFC:
    """``(s, t) = P(X, Y, Z, u, v)`` (seed Eq. 7), a :class:`Polynomial` with 5 inputs."""

    poly: Polynomial

    @classmethod
    def fit(cls, xyz: np.ndarray, uv: np.ndarray, st: np.ndarray, order: int = 3) -> DLFC:
        """Least-squares DLFC from observations.

        Parameters
        ----------
        xyz : (N, 3) known dot positions, mm (target frame).
        uv : (N, 2) aperture coordinates of the view each observation comes from, mm.
        st : (N, 2) measured microlens-plane positions, mm.
        order : int, 1-4 (the seed uses 3).

        Raises
        ------
        PlenoptrackError
            Too few distinct target planes for the order (a polynomial of order n in Z
            needs at least n + 2 planes for an over-determined fit), or a rank-deficient
            system.
        """
        xyz = np.asarray(xyz, dtype=float)
        if not 1 <= order <= 4:
            raise PlenoptrackError(f"DLFC order must be 1-4, got {order}")
        n_planes = len(np.unique(np.round(xyz[:, 2], 6)))
        if n_planes <= order + 1:
            raise PlenoptrackError(
                f"an order-{order} DLFC needs more than {order + 1} target depths "
                f"(got {n_planes}); with exactly order + 1 the least-squares fit is not "
                f"over-determined in Z (seed Appendix B)"
            )
        x = np.column_stack([xyz, np.asarray(uv, dtype=float)])
        return cls(Polynomial.fit(x, np.asarray(st, dtype=float), order, what="DLFC"))

    @property
    def order(self) -> int:
        return self.poly.order

    @property
    def condition_number(self) -> float:
        return self.poly.condition_number

    def project(self, xyz: np.ndarray, uv: np.ndarray) -> np.ndarray:
        """Object points (N, 3) seen through aperture points (N, 2) -> (s, t) (N, 2), mm."""
        xyz = np.atleast_2d(np.asarray(xyz, dtype=float))
        uv = np.atleast_2d(np.asarray(uv, dtype=float))
        n = max(len(xyz), len(uv))
        x = np.column_stack([np.broadcast_to(xyz, (n, 3)), np.broadcast_to(uv, (n, 2))])
        return self.poly(x)

    def triangulate(
        self,
        uv: np.ndarray,
        st: np.ndarray,
        *,
        x0: np.ndarray | None = None,
        reject: bool = True,
        k_sigma: float = 3.0,
        floor_mm: float = 1e-3,
        min_views: int = 3,
    ) -> Triangulation:
        """Solve ``P(X, Y, Z, u, v) = (s_m, t_m)`` for one point (seed Table 14).

        Parameters
        ----------
        uv : (n, 2) aperture coordinates of the views, mm.
        st : (n, 2) measured microlens-plane positions in those views, mm.
        x0 : (3,) initial guess; default the centre of the calibrated volume.
        reject : bool
            Iteratively drop the view with the largest discrepancy while it exceeds
            ``max(k_sigma * robust sigma, floor_mm)`` (robust sigma from the median
            absolute deviation of the discrepancy norms), keeping ``min_views``.
        """
        uv = np.asarray(uv, dtype=float).reshape(-1, 2)
        st = np.asarray(st, dtype=float).reshape(-1, 2)
        n = len(uv)
        if n < 2:
            raise PlenoptrackError(f"triangulation needs at least 2 views, got {n}")
        used = np.ones(n, dtype=bool)
        xyz = self.poly.in_centre[:3].copy() if x0 is None else np.asarray(x0, float).copy()
        converged = False
        while True:
            xyz, converged = self._solve(uv[used], st[used], xyz)
            res = self.project(xyz, uv) - st
            if not reject or used.sum() <= max(min_views, 2):
                break
            norm = np.hypot(res[:, 0], res[:, 1])
            nu = norm[used]
            sigma = 1.4826 * np.median(np.abs(nu - np.median(nu)))
            limit = max(k_sigma * max(sigma, np.median(nu)), floor_mm)
            worst = np.flatnonzero(used)[np.argmax(nu)]
            if norm[worst] <= limit:
                break
            used[worst] = False
        r_used = res[used]
        dof = max(2 * used.sum() - 3, 1)
        s2 = float((r_used**2).sum() / dof)
        jac = self._jac(uv[used], xyz)
        try:
            cov = s2 * np.linalg.inv(jac.T @ jac)
        except np.linalg.LinAlgError:
            cov = np.full((3, 3), np.inf)
        return Triangulation(xyz, cov, res, used, float(np.sqrt(np.mean(r_used**2))),
                             converged)

    def _jac(self, uv: np.ndarray, xyz: np.ndarray) -> np.ndarray:
        x = np.column_stack([np.broadcast_to(xyz, (len(uv), 3)), uv])
        j = self.poly.jacobian(x, wrt=[0, 1, 2])  # (n, 2, 3)
        return j.reshape(-1, 3)

    def _solve(self, uv: np.ndarray, st: np.ndarray, x0: np.ndarray) -> tuple[np.ndarray, bool]:
        target = st.reshape(-1)

        def fun(p):
            x = np.column_stack([np.broadcast_to(p, (len(uv), 3)), uv])
            return self.poly(x).reshape(-1) - target

        sol = least_squares(fun, x0, jac=lambda p: self._jac(uv, p), method="lm",
                            xtol=1e-12, ftol=1e-12)
        return sol.x, bool(sol.success)
