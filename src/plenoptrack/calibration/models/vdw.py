"""Volumetric Dewarping (Hall (2019) Chapter III.B.ii, Eq. 6): a thin-lens volume, dewarped.

VDW measures every calibration dot in the thin-lens object space of Hall (2019) Eq. 5 --
from a focal stack, as Hall (2019) did
(:func:`plenoptrack.calibration.measure_vdw.measure_stack_dots`) -- and fits one
third-order polynomial (20 terms, Eq. 6) from those thin-lens coordinates ``(x, y, z)``
to the known target coordinates ``(X, Y, Z)``::

    (X, Y, Z) = P(x, y, z)                                     (Hall (2019) Eq. 6)

:class:`VDW` is the calibration as a
:class:`~plenoptrack.calibration.models.base.LightFieldModel`: ``project((X, Y, Z), (u, v))``
inverts the polynomial (batched Newton) and applies Eq. 5 forward, so triangulation,
covariance and saving work as for every method.

Units and frames: ``x, y, z`` mm in the image-aligned thin-lens object frame
(``docs/conventions.md``: ``z`` from the nominal focal plane, + away from the camera);
``X, Y, Z`` mm in the target frame; ``u, v`` mm on the aperture plane, ``s, t`` mm on the
microlens plane.

References
----------
.. [1] E. M. Hall, Development and uncertainty characterization of 3D particle location
   from refocused and perspective shifted plenoptic images, PhD dissertation, Auburn
   University, 2019.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import TYPE_CHECKING, Any, ClassVar

import numpy as np

from plenoptrack.calibration.measure_vdw import METRICS, measure_stack_dots
from plenoptrack.calibration.models.base import LightFieldModel
from plenoptrack.calibration.models.polynomial import Polynomial, PolynomialModel, check_planes
from plenoptrack.camera import ThinLens
from plenoptrack.errors import PlenoptrackError

if TYPE_CHECKING:
    import pandas as pd

    from plenoptrack.camera import Camera

# measure_stack_dots and METRICS are re-exported for the old path plenoptrack.calibration.vdw
__all__ = ["METRICS", "VDW", "measure_stack_dots"]


@dataclass
class VDW(PolynomialModel, LightFieldModel):
    """Volumetric Dewarping: ``(X, Y, Z) = P(x, y, z)`` (Hall (2019) Eq. 6) on top of Eq. 5.

    ``P`` maps thin-lens object coordinates ``(x, y, z)`` (mm, image-aligned camera frame,
    ``z`` from the nominal focal plane) to target coordinates ``(X, Y, Z)`` (mm). A ray
    ``(u, v)`` from a target point is found by inverting ``P`` (batched Newton) and
    applying Eq. 5 forward (:meth:`ThinLens.object_to_lightfield`).

    Attributes
    ----------
    lens : ThinLens
        Nominal optics used for the thin-lens coordinates.
    poly : Polynomial
        3 inputs ``(x, y, z)`` -> 3 outputs ``(X, Y, Z)`` (order 3: 20 terms).
    volume : (3, 2) ndarray
        Calibrated X, Y, Z ranges (target frame), mm.

    References
    ----------
    .. [1] E. M. Hall, Development and uncertainty characterization of 3D particle location
       from refocused and perspective shifted plenoptic images, PhD dissertation, Auburn
       University, 2019.
    """

    method: ClassVar[str] = "vdw"
    needs_optics: ClassVar[bool] = True
    needs_focal_stacks: ClassVar[bool] = True
    has_order: ClassVar[bool] = True
    lens: ThinLens
    poly: Polynomial
    volume: np.ndarray
    _lin: np.ndarray = field(init=False, repr=False)  # (4, 3) affine inverse X -> x

    def __post_init__(self) -> None:
        if self.poly.n_in != 3 or self.poly.coef.shape[1] != 3:
            raise PlenoptrackError("a VDW polynomial maps 3 inputs (x, y, z) to 3 outputs "
                                   "(X, Y, Z)")
        self.volume = np.asarray(self.volume, dtype=float)
        # affine inverse of P over its input box: the starting point of the Newton solve
        g = np.linspace(-1.0, 1.0, 5)
        q = np.stack(np.meshgrid(g, g, g, indexing="ij"), axis=-1).reshape(-1, 3)
        x = self.poly.in_centre + q * self.poly.in_scale
        xx = self.poly(x)
        a = np.column_stack([np.ones(len(xx)), xx])
        self._lin = np.linalg.lstsq(a, x, rcond=None)[0]

    # ------------------------------------------------------------------ fitting
    @classmethod
    def fit(cls, thin_xyz: np.ndarray, target_xyz: np.ndarray, *, focal_length_mm: float,
            magnification: float, order: int = 3) -> VDW:
        """Least-squares Eq. 6 from dots measured in thin-lens space.

        Parameters
        ----------
        thin_xyz : (N, 3)
            Thin-lens object coordinates of the dots (:func:`measure_stack_dots`), mm.
        target_xyz : (N, 3)
            Their known target coordinates ``(X, Y, Z)``, mm (``Z`` = manifest depth).
        focal_length_mm, magnification : float
            Nominal optics (camera ``[main_lens]``), the ones ``thin_xyz`` was made with.
        order : int, 1-4 (Hall (2019) uses 3).

        Raises
        ------
        PlenoptrackError
            Mismatched or non-finite input, too few distinct target depths for the order
            (an order-n polynomial in Z needs more than n + 1 planes for an
            over-determined fit, Hall (2019) Appendix B), or a rank-deficient system.
        """
        thin = np.asarray(thin_xyz, dtype=float)
        tgt = np.asarray(target_xyz, dtype=float)
        if thin.ndim != 2 or thin.shape[1] != 3 or thin.shape != tgt.shape:
            raise PlenoptrackError(f"thin-lens {thin.shape} and target {tgt.shape} points "
                                   "must both be (N, 3)")
        if not (np.isfinite(thin).all() and np.isfinite(tgt).all()):
            raise PlenoptrackError("VDW fit: the dot coordinates hold NaN or infinite values")
        check_planes(tgt[:, 2], order, "VDW")
        lens = ThinLens(float(focal_length_mm), float(magnification))
        poly = Polynomial.fit(thin, tgt, order, what="VDW")
        return cls(lens, poly, np.column_stack([tgt.min(axis=0), tgt.max(axis=0)]))

    @classmethod
    def fit_dots(cls, xyz: np.ndarray, uv: np.ndarray, st: np.ndarray, *, order: int,
                 camera: Camera | None, stack_dots: pd.DataFrame | None = None) -> VDW:
        """:meth:`fit` to the focal-stack dot positions ``stack_dots`` with the camera's
        nominal optics (the per-view observations ``xyz, uv, st`` are not used)."""
        sd = stack_dots
        if sd is None or len(sd) == 0:
            raise PlenoptrackError("VDW needs focal-stack dot positions (measure_targets "
                                   "with vdw=True)")
        ml = camera.main_lens
        return cls.fit(sd[["x_mm", "y_mm", "z_mm"]].to_numpy(float),
                       sd[["X_mm", "Y_mm", "Z_mm"]].to_numpy(float),
                       focal_length_mm=ml.focal_length_mm, magnification=ml.magnification,
                       order=order)

    # ------------------------------------------------------------------ mapping
    def to_object(self, thin_xyz: np.ndarray) -> np.ndarray:
        """Thin-lens points ``(x, y, z)`` (N, 3) -> target points ``(X, Y, Z)`` (N, 3), mm."""
        return self.poly(np.atleast_2d(np.asarray(thin_xyz, dtype=float)))

    def to_thin(self, xyz: np.ndarray, *, max_iter: int = 30, tol_mm: float = 1e-10
                ) -> np.ndarray:
        """Target points ``(X, Y, Z)`` (N, 3) -> thin-lens points ``(x, y, z)`` (N, 3), mm.

        Inverts Eq. 6 by Newton's method, all points at once, from the affine inverse of
        the polynomial over its fitted box, with the analytic 3 x 3 Jacobian and step
        halving while the discrepancy grows. Points that do not converge (far outside
        the calibrated volume, where the cubic may fold) are NaN.
        """
        return self._invert(xyz, max_iter=max_iter, tol_mm=tol_mm)[0]

    def _invert(self, xyz, *, max_iter: int = 30, tol_mm: float = 1e-10):
        """``to_thin`` plus the polynomial Jacobian dP/dx (N, 3, 3) at the solution."""
        target = np.atleast_2d(np.asarray(xyz, dtype=float))
        n = len(target)
        x = self._lin[0] + target @ self._lin[1:]
        val, jac = _evaluate(self.poly, x)
        r = val - target
        cost = (r**2).sum(axis=1)
        done = np.zeros(n, dtype=bool)
        tol = tol_mm * max(float(np.max(self.poly.in_scale)), 1.0)
        for _ in range(max_iter):
            act = np.flatnonzero(~done)
            if not len(act):
                break
            try:
                dx = np.linalg.solve(jac[act], r[act][..., None])[..., 0]
            except np.linalg.LinAlgError:
                dx = np.stack([np.linalg.lstsq(j, b, rcond=None)[0]
                               for j, b in zip(jac[act], r[act], strict=True)])
            lam = np.ones(len(act))
            pending = np.ones(len(act), dtype=bool)
            xa = x[act].copy()
            va, ja = val[act].copy(), jac[act].copy()
            for _half in range(8):  # step halving: accept when the discrepancy drops
                p = np.flatnonzero(pending)
                xn = xa[p] - lam[p, None] * dx[p]
                vn, jn = _evaluate(self.poly, xn)
                cn = ((vn - target[act[p]]) ** 2).sum(axis=1)
                ok = np.isfinite(cn) & (cn <= cost[act[p]] * (1 + 1e-12) + 1e-30)
                q = p[ok]
                xa[q], va[q], ja[q] = xn[ok], vn[ok], jn[ok]
                cost[act[q]] = cn[ok]
                pending[q] = False
                lam[p[~ok]] *= 0.5
                if not pending.any():
                    break
            x[act], val[act], jac[act] = xa, va, ja
            r[act] = va - target[act]
            small = np.max(np.abs(lam[:, None] * dx), axis=1) <= tol
            done[act[small | pending]] = True
        conv = np.sqrt(cost) <= 1e-6 * max(float(np.max(np.abs(self.volume))), 1.0)
        x[~conv] = np.nan
        return x, jac

    def _thin_jacobian(self, thin: np.ndarray, uv: np.ndarray) -> np.ndarray:
        """``d(s, t) / d(x, y, z)`` of Eq. 5 forward (N, 2, 3) at thin-lens points."""
        f, m = self.lens.f, self.lens.M
        x, y, z = thin[:, 0], thin[:, 1], thin[:, 2]
        u, v = uv[:, 0], uv[:, 1]
        lo = self.lens.l_o + z
        a = self.lens.alpha_from_z(z)
        da = -f * f / ((lo - f) ** 2 * self.lens.l_i)  # d alpha / dz
        den = a * (1.0 - m) - 1.0
        dden = (1.0 - m) * da
        out = np.zeros((len(thin), 2, 3))
        out[:, 0, 0] = den / a
        out[:, 1, 1] = den / a
        # s = u + (x den - u) / a
        out[:, 0, 2] = (x * dden * a - (x * den - u) * da) / a**2
        out[:, 1, 2] = (y * dden * a - (y * den - v) * da) / a**2
        return out

    def project(self, xyz: np.ndarray, uv: np.ndarray) -> np.ndarray:
        """Target points (N, 3) seen through aperture points (N, 2) -> (s, t) (N, 2), mm."""
        return self.project_and_jacobian(xyz, uv, jacobian=False)[0]

    def jacobian(self, xyz: np.ndarray, uv: np.ndarray) -> np.ndarray:
        """Analytic ``d(s, t) / d(X, Y, Z)`` (N, 2, 3): ``J_Eq5 @ inv(dP/dx)``."""
        return self.project_and_jacobian(xyz, uv)[1]

    def project_and_jacobian(self, xyz: np.ndarray, uv: np.ndarray, jacobian: bool = True
                             ) -> tuple[np.ndarray, np.ndarray]:
        xyz = np.atleast_2d(np.asarray(xyz, dtype=float))
        uv = np.atleast_2d(np.asarray(uv, dtype=float))
        n = max(len(xyz), len(uv))
        xyz = np.broadcast_to(xyz, (n, 3))
        # invert each run of repeated object points once (triangulation repeats every
        # point over its views)
        new = np.ones(n, dtype=bool)
        new[1:] = np.any(xyz[1:] != xyz[:-1], axis=1)
        run = np.cumsum(new) - 1
        thin_u, jp_u = self._invert(xyz[new])
        thin, jp = thin_u[run], jp_u[run]
        uv = np.broadcast_to(uv, (n, 2))
        s, t = self.lens.object_to_lightfield(thin[:, 0], thin[:, 1], thin[:, 2],
                                              uv[:, 0], uv[:, 1])
        st = np.column_stack([s, t])
        if not jacobian:
            return st, np.zeros((n, 2, 3))
        with np.errstate(invalid="ignore"):
            try:
                jinv = np.linalg.inv(jp)
            except np.linalg.LinAlgError:
                jinv = np.linalg.pinv(jp)
        return st, self._thin_jacobian(thin, uv) @ jinv

    # ---------------------------------------------------------------- serialise
    def _params(self) -> dict[str, Any]:
        return {"focal_length_mm": self.lens.f, "magnification": self.lens.M,
                "polynomial": self.poly.to_dict()}

    @classmethod
    def _from_params(cls, d: dict[str, Any], volume: np.ndarray) -> VDW:
        try:
            lens = ThinLens(float(d["focal_length_mm"]), float(d["magnification"]))
            poly = Polynomial.from_dict(d["polynomial"])
        except (KeyError, TypeError, ValueError) as exc:
            raise PlenoptrackError(f"VDW parameters are incomplete or malformed ({exc})") \
                from exc
        if poly.n_in != 3 or poly.coef.shape[1] != 3:
            raise PlenoptrackError("a VDW polynomial maps 3 inputs (x, y, z) to 3 outputs "
                                   "(X, Y, Z)")
        return cls(lens, poly, volume)


#: Batches at least this large are evaluated with the numba kernel of
#: :meth:`Polynomial.evaluate`; smaller ones (the Newton steps of a triangulation) in
#: numpy, which avoids the thread start-up of a parallel kernel on every small call.
_NUMBA_MIN_POINTS = 4096


def _evaluate(poly: Polynomial, x: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Values (N, n_out) and analytic d out / d in (N, n_out, n_in) of ``poly`` at ``x``
    (N, n_in), physical units; the same numbers as ``poly.evaluate(x, jacobian=True)``."""
    x = np.atleast_2d(np.asarray(x, dtype=float))
    if len(x) >= _NUMBA_MIN_POINTS:
        return poly.evaluate(x, jacobian=True)
    q = poly.normalise(x)
    n_in = q.shape[1]
    pw = np.empty((poly.order + 1, *q.shape))
    pw[0] = 1.0
    for p in range(1, poly.order + 1):
        pw[p] = pw[p - 1] * q
    exps = poly.exps
    fac = np.stack([pw[exps[:, m], :, m] for m in range(n_in)])  # (n_in, T, N)
    coef = np.asarray(poly.coef, dtype=float)
    val = np.prod(fac, axis=0).T @ coef
    jac = np.empty((len(x), coef.shape[1], n_in))
    for c in range(n_in):
        e = exps[:, c]
        d = e[:, None] * pw[np.maximum(e - 1, 0), :, c]
        for m in range(n_in):
            if m != c:
                d = d * fac[m]
        jac[:, :, c] = (d.T @ coef) / poly.in_scale[c]
    return val, jac
