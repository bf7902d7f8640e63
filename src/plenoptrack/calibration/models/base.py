"""One interface for the three volumetric calibrations, and triangulation over it.

Every calibration method (thin lens, Volumetric Dewarping, DLFC) is a
:class:`LightFieldModel`: it maps an object point seen through an aperture point to the
microlens plane, ``(s, t) = project((X, Y, Z), (u, v))``, and everything else --
light field -> object (triangulation with outlier rejection, Hall (2019) Table 14), covariance,
saving and loading -- is done once, here, on top of ``project`` and its Jacobian.

Coordinates (``docs/conventions.md``): ``X, Y, Z`` mm in the target (world) frame (X
with image columns, Y with image rows, Z away from the camera, Z = manifest depth);
``u, v`` mm on the main-lens aperture plane; ``s, t`` mm on the microlens plane.

Triangulation is batched: ``P`` points with up to ``V`` observations each are solved
together by a vectorised Levenberg-Marquardt (3 unknowns per point, analytic or
central-difference Jacobian), so thousands of particles cost milliseconds, not seconds.

References
----------
.. [1] E. M. Hall, Development and uncertainty characterization of 3D particle location
   from refocused and perspective shifted plenoptic images, PhD dissertation, Auburn
   University, 2019.
"""

from __future__ import annotations

from abc import ABC, abstractmethod
from dataclasses import dataclass
from typing import TYPE_CHECKING, Any, ClassVar

import numpy as np

from plenoptrack.defaults import MAD_TO_SIGMA
from plenoptrack.errors import PlenoptrackError

if TYPE_CHECKING:
    import pandas as pd

    from plenoptrack.camera import Camera

__all__ = ["BatchTriangulation", "LightFieldModel", "Triangulation"]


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
class BatchTriangulation:
    """Triangulation of ``P`` points with up to ``V`` observations each.

    Attributes
    ----------
    xyz : (P, 3) mm.
    cov : (P, 3, 3) mm^2.
    residuals : (P, V, 2) calculated - measured ``(s, t)``, mm (NaN where no observation).
    used : (P, V) bool, observations kept after outlier rejection.
    rms : (P,) RMS discrepancy of the kept observations, per coordinate, mm.
    converged : (P,) bool.
    """

    xyz: np.ndarray
    cov: np.ndarray
    residuals: np.ndarray
    used: np.ndarray
    rms: np.ndarray
    converged: np.ndarray

    @property
    def n_views(self) -> np.ndarray:
        return self.used.sum(axis=1)

    @property
    def sigma(self) -> np.ndarray:
        """(P, 3) standard deviations of X, Y, Z, mm."""
        return np.sqrt(np.clip(np.diagonal(self.cov, axis1=1, axis2=2), 0, None))

    def __len__(self) -> int:
        return len(self.xyz)

    def __getitem__(self, k: int) -> Triangulation:
        ok = np.isfinite(self.residuals[k, :, 0])
        return Triangulation(self.xyz[k], self.cov[k], self.residuals[k][ok], self.used[k][ok],
                             float(self.rms[k]), bool(self.converged[k]))


class LightFieldModel(ABC):
    """A volumetric calibration: ``(s, t) = project((X, Y, Z), (u, v))``.

    Subclasses implement :meth:`project`, :meth:`_params` / :meth:`_from_params`
    (serialisation of their own parameters) and, to be fitted by the calibration
    pipeline, :meth:`fit_dots`; they may override :meth:`jacobian` (default: central
    differences) and :meth:`initial_guess`. They set ``method`` (the name in
    :data:`plenoptrack.defaults.CALIBRATION_METHODS`), the class flags below that say how
    the calibration pipeline treats them, and ``volume`` (the ``(3, 2)`` min/max of the
    calibrated X, Y, Z, mm).
    """

    method: ClassVar[str] = ""
    #: The fit needs the nominal main-lens optics (camera ``[main_lens]``: focal length
    #: and magnification).
    needs_optics: ClassVar[bool] = False
    #: The fit takes dot positions measured in focal stacks (the VDW input of Hall (2019)
    #: Chapter III.B.ii), not only the per-view dot observations.
    needs_focal_stacks: ClassVar[bool] = False
    #: A polynomial of selectable order (1-4), which needs more than ``order + 1`` target
    #: depths.
    has_order: ClassVar[bool] = False
    #: ``order="auto"`` may choose the order by held-out error (else it is 3).
    auto_order: ClassVar[bool] = False
    #: Fitted to the ``(s, t)`` observations themselves: one re-fit without gross
    #: mis-detections (residual above 5 robust sigma) is worth it.
    robust_refit: ClassVar[bool] = False
    #: (3, 2) [[Xmin, Xmax], [Ymin, Ymax], [Zmin, Zmax]] of the calibration data, mm
    volume: np.ndarray
    #: optional (n, 2) table: aperture radius |(u, v)| mm -> (s, t) scatter mm (per
    #: coordinate) of the calibration residuals; weights the triangulation
    noise: np.ndarray | None = None
    #: observations left out of the fit as gross mis-detections (``robust_refit``)
    n_dropped: int = 0

    # ------------------------------------------------------------------ fitting
    @classmethod
    def fit_dots(cls, xyz: np.ndarray, uv: np.ndarray, st: np.ndarray, *, order: int,
                 camera: Camera | None, stack_dots: pd.DataFrame | None = None
                 ) -> LightFieldModel:
        """Fit the method to dot observations (the one call through which
        :func:`plenoptrack.calibration.fit_model` fits every method).

        Parameters
        ----------
        xyz : (N, 3)
            Known dot positions, target frame, mm.
        uv, st : (N, 2)
            Aperture coordinates of the views and measured microlens-plane positions, mm.
        order : int
            Polynomial order (ignored unless ``has_order``).
        camera : Camera or None
            Nominal optics (required when ``needs_optics``).
        stack_dots : DataFrame, optional
            Focal-stack dot positions ``x_mm, y_mm, z_mm, X_mm, Y_mm, Z_mm`` (required
            when ``needs_focal_stacks``).
        """
        raise NotImplementedError(f"{cls.__name__} cannot be fitted to dot observations")

    # ------------------------------------------------------------------ mapping
    @abstractmethod
    def project(self, xyz: np.ndarray, uv: np.ndarray) -> np.ndarray:
        """Object points ``(N, 3)`` seen through aperture points ``(N, 2)`` -> ``(s, t)``
        ``(N, 2)``, mm (either input may have one row; it is broadcast)."""

    def jacobian(self, xyz: np.ndarray, uv: np.ndarray) -> np.ndarray:
        """``d(s, t) / d(X, Y, Z)``, shape ``(N, 2, 3)`` (central differences)."""
        xyz = np.atleast_2d(np.asarray(xyz, dtype=float))
        uv = np.atleast_2d(np.asarray(uv, dtype=float))
        n = max(len(xyz), len(uv))
        xyz = np.broadcast_to(xyz, (n, 3))
        h = 1e-4 * np.maximum(np.ptp(self.volume, axis=1), 1.0)
        out = np.empty((n, 2, 3))
        for k in range(3):
            d = np.zeros(3)
            d[k] = h[k]
            out[:, :, k] = (self.project(xyz + d, uv) - self.project(xyz - d, uv)) / (2 * h[k])
        return out

    def project_and_jacobian(self, xyz: np.ndarray, uv: np.ndarray
                             ) -> tuple[np.ndarray, np.ndarray]:
        """:meth:`project` and :meth:`jacobian` together (override when one pass does both)."""
        return self.project(xyz, uv), self.jacobian(xyz, uv)

    def initial_guess(self, uv: np.ndarray, st: np.ndarray, mask: np.ndarray) -> np.ndarray:
        """Starting points ``(P, 3)`` for triangulation from observations ``(P, V, 2)``.

        Depth search: at 9 depths across the calibrated Z range the in-plane position is
        solved by two Gauss-Newton steps with Z held, and the depth with the smallest
        discrepancy wins. Robust for any smooth model; at most 12 observations per point,
        spread over its views, are used for the search.
        """
        p, v = mask.shape
        if v > 12:  # a spread subset: the first 12 valid observations in a strided order
            order = np.argsort(np.arange(v) % max(v // 12, 1), kind="stable")
            rank = np.cumsum(mask[:, order], axis=1)
            keep = np.zeros_like(mask)
            keep[:, order] = mask[:, order] & (rank <= 12)
            cols = np.flatnonzero(keep.any(axis=0))
            uv, st, mask = uv[:, cols], st[:, cols], keep[:, cols]
        zs = np.linspace(self.volume[2, 0], self.volume[2, 1], 9)
        centre = self.volume.mean(axis=1)
        best = np.tile(centre, (p, 1))
        best_cost = np.full(p, np.inf)
        for z in zs:
            x = np.tile(centre, (p, 1))
            x[:, 2] = z
            for _ in range(2):
                r, j = self._residual_and_jac(x, uv, st, mask)
                jxy = j[..., :2]
                a = np.einsum("pvik,pvil->pkl", jxy, jxy) + 1e-12 * np.eye(2)
                g = np.einsum("pvik,pvi->pk", jxy, r)
                x[:, :2] -= _solve(a, g)
            r = self._residuals(x, uv, st, mask)
            cost = (r**2).sum(axis=(1, 2))
            better = cost < best_cost
            best[better], best_cost[better] = x[better], cost[better]
        return best

    # ------------------------------------------------------------ triangulation
    def _residuals(self, x, uv, st, mask, w=None):
        """Weighted residuals (P, V, 2); zero where ``mask`` is False (the model is
        evaluated at the observations only)."""
        p, v = mask.shape
        obs = np.flatnonzero(mask.ravel())
        calc = self.project(x[obs // v], uv.reshape(-1, 2)[obs])
        r = np.zeros((p * v, 2))
        r[obs] = calc - st.reshape(-1, 2)[obs]
        if w is not None:
            r[obs] *= w.reshape(-1)[obs, None]
        return r.reshape(p, v, 2)

    def _residual_and_jac(self, x, uv, st, mask, w=None):
        """:meth:`_residuals` and their Jacobian (P, V, 2, 3), zero where ``mask`` is
        False."""
        p, v = mask.shape
        obs = np.flatnonzero(mask.ravel())
        calc, jac = self.project_and_jacobian(x[obs // v], uv.reshape(-1, 2)[obs])
        r = np.zeros((p * v, 2))
        j = np.zeros((p * v, 2, 3))
        r[obs] = calc - st.reshape(-1, 2)[obs]
        j[obs] = jac
        if w is not None:
            wo = w.reshape(-1)[obs]
            r[obs] *= wo[:, None]
            j[obs] *= wo[:, None, None]
        return r.reshape(p, v, 2), j.reshape(p, v, 2, 3)

    def view_sigma(self, uv: np.ndarray) -> np.ndarray | None:
        """Expected ``(s, t)`` scatter (mm, per coordinate) of an observation through
        aperture point ``uv`` (..., 2), from the calibration residuals by aperture radius
        (``noise``); None when the model has no noise table."""
        noise = getattr(self, "noise", None)
        if noise is None:
            return None
        rho = np.hypot(uv[..., 0], uv[..., 1])
        return np.interp(rho, noise[:, 0], noise[:, 1])

    def _lm(self, x, uv, st, mask, w=None, max_iter=50, tol=1e-7):
        """Vectorised Levenberg-Marquardt over points (rows of ``x``); a point has
        converged when an accepted step is below ``tol`` times the calibrated volume's
        extent on every axis (1e-7: nanometres, a thousandth of the best precision; a
        tighter limit only added iterations, 30 % of the locate time, for changes below
        1e-7 mm)."""
        x = x.copy()
        p = len(x)
        lam = np.full(p, 1e-3)
        r, j = self._residual_and_jac(x, uv, st, mask, w)
        cost = (r**2).sum(axis=(1, 2))
        active = np.ones(p, dtype=bool)
        converged = np.zeros(p, dtype=bool)
        scale = np.maximum(np.ptp(self.volume, axis=1), 1e-6)
        for _ in range(max_iter):
            if not active.any():
                break
            ia = np.flatnonzero(active)
            ja, ra = j[ia], r[ia]
            a = np.einsum("pvik,pvil->pkl", ja, ja)
            g = np.einsum("pvik,pvi->pk", ja, ra)
            damp = lam[ia, None] * np.maximum(np.diagonal(a, axis1=1, axis2=2), 1e-12)
            step = -_solve(a + damp[:, :, None] * np.eye(3), g)
            xn = x[ia] + step
            rn, jn = self._residual_and_jac(xn, uv[ia], st[ia], mask[ia],
                                            None if w is None else w[ia])
            cn = (rn**2).sum(axis=(1, 2))
            good = np.isfinite(cn) & (cn <= cost[ia])
            gi = ia[good]
            x[gi], r[gi], j[gi], cost[gi] = xn[good], rn[good], jn[good], cn[good]
            lam[gi] = np.maximum(lam[gi] / 10, 1e-12)
            bi = ia[~good]
            lam[bi] *= 10
            small = np.all(np.abs(step) <= tol * scale + 1e-14, axis=1)
            done = (good & small) | (lam[ia] > 1e12)
            converged[ia[good & small]] = True
            converged[ia[~good & (lam[ia] > 1e12)]] = True  # cannot improve: at a minimum
            active[ia[done]] = False
        return x, converged

    def triangulate_many(
        self,
        uv: np.ndarray,
        st: np.ndarray,
        mask: np.ndarray | None = None,
        *,
        x0: np.ndarray | None = None,
        reject: bool = True,
        k_sigma: float = 6.0,
        floor_mm: float = 1e-3,
        min_views: int = 3,
        weighted: bool = True,
    ) -> BatchTriangulation:
        """Triangulate ``P`` points at once (Hall (2019) Table 14).

        Parameters
        ----------
        uv, st : (P, V, 2)
            Aperture coordinates of the views and the measured microlens-plane positions,
            mm. Rows of unequal length are padded; padding is excluded by ``mask`` (or by
            NaN in ``st`` when ``mask`` is None).
        mask : (P, V) bool, optional
            Which observations exist.
        x0 : (P, 3), optional
            Starting points; default :meth:`initial_guess`.
        reject : bool
            Hall (2019) Table 14: while the largest discrepancy of a point exceeds
            ``max(k_sigma * sigma, floor_mm)`` -- ``sigma`` a robust per-coordinate scale
            of its discrepancies, ``1.4826 median |s_c - s_m|`` -- drop that observation and
            solve again, keeping at least ``min_views``. The limit is deliberately wide
            (6 sigma): the views at the aperture edge carry most of the depth information
            and have the largest discrepancies, and trimming them by a tight limit biases
            depth (measured on simulated dot cards: 3 x median trimmed ~10 % of views and
            tripled the depth error); what it must catch are mismatched images, many
            sigma away.

        weighted : bool
            Weight each observation by ``1 / view_sigma(uv)`` (the calibration's residual
            scatter at that aperture radius): the views at the aperture edge are noisier
            (vignetting, partial micro-images). Rejection then works on the weighted
            discrepancies. No effect for a model without a noise table.

        Returns
        -------
        BatchTriangulation
            Residuals and ``rms`` are unweighted, mm; the covariance accounts for the
            weights.

        References
        ----------
        .. [1] E. M. Hall, Development and uncertainty characterization of 3D particle location
           from refocused and perspective shifted plenoptic images, PhD dissertation, Auburn
           University, 2019.
        """
        uv = np.asarray(uv, dtype=float)
        st = np.asarray(st, dtype=float)
        if uv.ndim == 2:
            uv, st = uv[None], st[None]
            mask = None if mask is None else np.asarray(mask)[None]
        if uv.shape != st.shape or uv.shape[-1] != 2:
            raise PlenoptrackError(f"uv {uv.shape} and st {st.shape} must both be (P, V, 2)")
        if mask is None:
            mask = np.isfinite(st).all(axis=-1) & np.isfinite(uv).all(axis=-1)
        mask = np.asarray(mask, dtype=bool).copy()
        observed = mask.copy()
        p, v = mask.shape
        if p == 0:
            return BatchTriangulation(np.zeros((0, 3)), np.zeros((0, 3, 3)), np.zeros((0, v, 2)),
                                      np.zeros((0, v), bool), np.zeros(0), np.zeros(0, bool))
        if (mask.sum(axis=1) < 2).any():
            raise PlenoptrackError("triangulation needs at least 2 views per point")
        uv = np.where(mask[..., None], uv, 0.0)
        st = np.where(mask[..., None], st, 0.0)
        sig = self.view_sigma(uv) if weighted else None
        w = None if sig is None else 1.0 / np.maximum(sig, 1e-9)
        if w is not None:
            w = w / np.exp(np.nanmean(np.log(np.where(mask, w, np.nan)), axis=1))[:, None]
        x = self.initial_guess(uv, st, mask) if x0 is None else np.array(x0, float).reshape(p, 3)
        x, conv = self._lm(x, uv, st, mask, w)
        todo = np.ones(p, dtype=bool) if reject else np.zeros(p, dtype=bool)
        while todo.any():
            r = self._residuals(x, uv, st, mask, w)
            norm = np.where(mask, np.hypot(r[..., 0], r[..., 1]), np.nan)
            comp = np.where(mask[..., None], np.abs(r), np.nan).reshape(p, -1)
            sigma = MAD_TO_SIGMA * np.nanmedian(comp, axis=1)
            limit = np.maximum(k_sigma * sigma, floor_mm)
            worst = np.nanargmax(np.where(mask, norm, -1.0), axis=1)
            wn = norm[np.arange(p), worst]
            drop = todo & (wn > limit) & (mask.sum(axis=1) > max(min_views, 2))
            if not drop.any():
                break
            idx = np.flatnonzero(drop)
            mask[idx, worst[idx]] = False
            x[idx], conv[idx] = self._lm(x[idx], uv[idx], st[idx], mask[idx],
                                         None if w is None else w[idx])
            todo = drop
        r, j = self._residual_and_jac(x, uv, st, mask, w)
        n = mask.sum(axis=1)
        dof = np.maximum(2 * n - 3, 1)
        s2 = (r**2).sum(axis=(1, 2)) / dof
        a = np.einsum("pvik,pvil->pkl", j, j)
        cov = np.full((p, 3, 3), np.inf)
        ok = np.abs(np.linalg.det(a)) > 1e-300
        cov[ok] = s2[ok, None, None] * np.linalg.inv(a[ok])
        calc = self.project(np.repeat(x, v, axis=0), uv.reshape(-1, 2)).reshape(p, v, 2)
        res = np.where(observed[..., None], calc - st, np.nan)
        ru = np.where(mask[..., None], res, 0.0)
        rms = np.sqrt((ru**2).sum(axis=(1, 2)) / np.maximum(2 * n, 1))
        return BatchTriangulation(x, cov, res, mask, rms, conv)

    def triangulate(self, uv: np.ndarray, st: np.ndarray, **kw) -> Triangulation:
        """Triangulate one point from ``(n, 2)`` aperture and microlens-plane coordinates
        (mm); keywords as :meth:`triangulate_many`."""
        uv = np.asarray(uv, dtype=float).reshape(-1, 2)
        st = np.asarray(st, dtype=float).reshape(-1, 2)
        if len(uv) < 2:
            raise PlenoptrackError(f"triangulation needs at least 2 views, got {len(uv)}")
        if "x0" in kw and kw["x0"] is not None:
            kw["x0"] = np.asarray(kw["x0"], float).reshape(1, 3)
        b = self.triangulate_many(uv[None], st[None], **kw)
        return Triangulation(b.xyz[0], b.cov[0], b.residuals[0], b.used[0], float(b.rms[0]),
                             bool(b.converged[0]))

    # --------------------------------------------------------------- serialise
    @abstractmethod
    def _params(self) -> dict[str, Any]:
        """Method-specific parameters as JSON-able values."""

    @classmethod
    @abstractmethod
    def _from_params(cls, d: dict[str, Any], volume: np.ndarray) -> LightFieldModel:
        """Inverse of :meth:`_params`."""

    def to_dict(self) -> dict[str, Any]:
        noise = getattr(self, "noise", None)
        return {"method": self.method, "volume_mm": np.asarray(self.volume).tolist(),
                "params": self._params(),
                "noise_rho_sigma_mm": None if noise is None else np.asarray(noise).tolist()}

    @staticmethod
    def from_dict(d: dict[str, Any]) -> LightFieldModel:
        """Rebuild any registered method from :meth:`to_dict` output."""
        from plenoptrack.calibration.models import registry  # its classes import this one

        try:
            cls = registry.METHODS[d["method"]]
        except KeyError as exc:
            raise PlenoptrackError(f"unknown calibration method {d.get('method')!r}") from exc
        vol = np.asarray(d["volume_mm"], dtype=float)
        if vol.shape != (3, 2) or not np.all(np.isfinite(vol)):
            raise PlenoptrackError("calibration volume_mm must be a finite 3x2 table")
        model = cls._from_params(d["params"], vol)
        noise = d.get("noise_rho_sigma_mm")
        if noise is not None:
            noise = np.asarray(noise, dtype=float)
            if noise.ndim != 2 or noise.shape[1] != 2 or not np.all(np.isfinite(noise)) \
                    or np.any(noise[:, 1] <= 0) or np.any(np.diff(noise[:, 0]) <= 0):
                raise PlenoptrackError("calibration noise table must be increasing aperture "
                                       "radii with positive sigmas")
            model.noise = noise
        return model


def _solve(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Batched ``a x = b`` for (P, k, k), (P, k); singular systems give a zero step."""
    try:
        return np.linalg.solve(a, b[..., None])[..., 0]
    except np.linalg.LinAlgError:
        out = np.zeros_like(b)
        for i in range(len(a)):
            try:
                out[i] = np.linalg.solve(a[i], b[i])
            except np.linalg.LinAlgError:
                out[i] = np.linalg.lstsq(a[i], b[i], rcond=None)[0]
        return out
