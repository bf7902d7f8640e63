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
from plenoptrack.calibration.models.dlfc import DLFC, TAIL_FROM
from plenoptrack.calibration.models.normal_equations import normal_equations, row_groups
from plenoptrack.calibration.models.polynomial import (
    Polynomial,
    check_planes,
    exponents,
    normalisation,
)
from plenoptrack.calibration.models.registry import model_class
from plenoptrack.camera import Camera
from plenoptrack.defaults import CALIBRATION_METHODS, MAD_TO_SIGMA
from plenoptrack.errors import PlenoptrackError

__all__ = ["ROBUST_MAX_FRACTION", "ROBUST_SIGMAS", "PlaneFits", "fit_model",
           "noise_table", "plane_fits"]

#: The robust re-fit drops observations whose residual exceeds the median by this many
#: robust sigma ...
ROBUST_SIGMAS = 5.0
#: ... when they are at most this fraction of the observations.
ROBUST_MAX_FRACTION = 0.01


def fit_model(obs: pd.DataFrame, method: str = CALIBRATION_METHODS[0], *, order: int = 3,
              camera: Camera | None = None, robust: bool = True,
              fits: PlaneFits | None = None) -> LightFieldModel:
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
    fits : PlaneFits, optional
        The per-plane normal equations of ``obs`` (:func:`plane_fits`) when the caller
        has them: a DLFC is then solved from their sum (:meth:`PlaneFits.fit_all`).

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
    if fits is not None and cls is DLFC and fits.order >= order:
        model = fits.fit_all(order, robust=robust)
        if model is not None:
            return model
    xyz = obs[["X_mm", "Y_mm", "Z_mm"]].to_numpy(float)
    uv = obs[["u_mm", "v_mm"]].to_numpy(float)
    st = obs[["s_mm", "t_mm"]].to_numpy(float)
    if cls.needs_optics and (camera is None or camera.main_lens.magnification is None
                             or camera.main_lens.focal_length_mm is None):
        raise PlenoptrackError(f"the {method} method needs the main-lens focal length and "
                               f"magnification (camera file [main_lens])")
    stack_dots = obs.attrs.get("stack_dots")

    def once(keep):
        if keep.all():
            return cls.fit_dots(xyz, uv, st, order=order, camera=camera,
                                stack_dots=stack_dots)
        return cls.fit_dots(xyz[keep], uv[keep], st[keep], order=order, camera=camera,
                            stack_dots=stack_dots)

    # a DLFC's residuals: evaluated per group of one (Z, u, v) (a plane's view), the
    # grouping found once
    groups = (row_groups(np.zeros(len(obs), dtype=np.int64), 1,
                         np.column_stack([xyz[:, 2], uv]))
              if cls is DLFC and len(obs) else None)

    def residuals(model):
        if groups is None:
            return model.project(xyz, uv) - st
        gid, first = groups
        p = model.poly
        q = (xyz[:, :2] - p.in_centre[:2]) / p.in_scale[:2]
        tails = np.column_stack([xyz[first, 2], uv[first]])
        return p.evaluate_grouped(q, gid, tails)[0] - st

    keep = np.ones(len(obs), dtype=bool)
    model = once(keep)
    res = None
    if robust and cls.robust_refit:
        res = residuals(model)
        r = np.hypot(*res.T)
        sig = MAD_TO_SIGMA * np.median(np.abs(r - np.median(r)))
        bad = r > np.median(r) + ROBUST_SIGMAS * max(sig, 1e-12)
        if 0 < bad.sum() <= ROBUST_MAX_FRACTION * len(r):
            keep = ~bad
            model = once(keep)
            model.n_dropped = int(bad.sum())
            res = None
    if res is None:
        res = residuals(model)
    model.noise = _Rings(uv).noise(res, None if keep.all() else keep)
    return model


def noise_table(model: LightFieldModel, xyz: np.ndarray, uv: np.ndarray,
                st: np.ndarray) -> np.ndarray:
    """Robust ``(s, t)`` scatter of the fit residuals by aperture radius.

    Returns ``(n, 2)``: increasing aperture radii ``|(u, v)|`` (mm, one per distinct view
    ring) and ``1.4826 * median |residual|`` per coordinate there (mm). Triangulation
    weights observations by its inverse.
    """
    return _Rings(uv).noise(model.project(xyz, uv) - st)


class _Rings:
    """The observations sorted by aperture ring ``round(|(u, v)|, 6)`` mm, once, for the
    per-ring medians of :func:`noise_table` (a few rings: one median each)."""

    def __init__(self, uv: np.ndarray) -> None:
        rho = np.round(np.hypot(uv[:, 0], uv[:, 1]), 6)
        codes, rings = pd.factorize(rho)
        rank = np.argsort(rings)
        self.rings = np.asarray(rings, dtype=float)[rank]  # increasing radius
        pos = np.empty(len(rank), dtype=np.int64)
        pos[rank] = np.arange(len(rank))
        ring_of = pos[codes]
        self.rows = np.argsort(ring_of, kind="stable")
        self.bounds = np.searchsorted(ring_of[self.rows], np.arange(len(rank) + 1))

    def noise(self, res: np.ndarray, keep: np.ndarray | None = None) -> np.ndarray:
        """``(radius mm, 1.4826 median |res| mm)`` per ring of the rows ``keep`` (mask;
        default all), rings whose median is 0 left out."""
        out = []
        for r, (a, b) in enumerate(zip(self.bounds[:-1], self.bounds[1:], strict=True)):
            rows = self.rows[a:b]
            if keep is not None:
                rows = rows[keep[rows]]
            if not len(rows):
                continue
            med = float(np.median(np.abs(res[rows]), overwrite_input=True)) * MAD_TO_SIGMA
            if med > 0:
                out.append((float(self.rings[r]), med))
        return np.array(out, dtype=float).reshape(-1, 2)


class PlaneFits:
    """DLFC fits of one observation table without some of its target planes, from
    per-plane normal equations summed once (leave-one-plane-out checks, order selection).

    The normal equations are additive over observations, so those of every plane are
    summed once (:func:`~plenoptrack.calibration.models.normal_equations.normal_equations`)
    and a fit without planes solves the sum over the others. They are summed in one
    normalisation, that of the whole table, rather than that of each training set: the
    fitted polynomial is the same function either way (an affine change of each input
    maps the polynomials of total degree <= order onto themselves), to rounding; only its
    coefficients and condition number are expressed differently. Otherwise
    :meth:`fit_without` is :func:`fit_model` of the table without the planes
    (``tests/test_calibration.py``): the same checks, the same robust re-fit (the dropped
    observations' equations subtracted), the same noise table. The residuals of every
    refit are evaluated at inputs normalised and grouped by view once.

    Parameters
    ----------
    obs : DataFrame
        Observations with ``plane, X_mm, Y_mm, Z_mm, u_mm, v_mm, s_mm, t_mm``.
    order : int
        Highest polynomial order that will be fitted (the lower orders' equations are
        leading blocks of these).
    """

    def __init__(self, obs: pd.DataFrame, order: int) -> None:
        self.xyz = obs[["X_mm", "Y_mm", "Z_mm"]].to_numpy(float)
        uv = obs[["u_mm", "v_mm"]].to_numpy(float)
        self.st = obs[["s_mm", "t_mm"]].to_numpy(float)
        block, self.planes = pd.factorize(obs["plane"].to_numpy())
        self.block = block.astype(np.int64)
        self.n_rows = np.bincount(self.block, minlength=len(self.planes))
        self.order = int(order)
        self.exps = exponents(5, self.order)
        q = np.column_stack([self.xyz, uv])
        self.centre, self.scale = normalisation(q)
        q -= self.centre
        q /= self.scale
        # rows of one plane and one (Z, u, v): one view of a flat card
        found = row_groups(self.block, len(self.planes), q[:, TAIL_FROM:])
        self.ata, self.aty = normal_equations(q, self.st, self.exps, blocks=self.block,
                                              n_blocks=len(self.planes), tail_from=TAIL_FROM,
                                              groups=found)
        # the models are evaluated at inputs normalised once, reduced per group to
        # polynomials in (X, Y), else per view to polynomials in (X, Y, Z)
        if found is not None:
            self.group_of, first = found
            self.q_head = np.ascontiguousarray(q[:, :2])
            self.tails = np.column_stack([self.xyz[first, 2], uv[first]])
        else:
            groups, tails = pd.factorize(uv[:, 0] + 1j * uv[:, 1])
            self.group_of = groups.astype(np.int64)
            self.q_head = np.ascontiguousarray(q[:, :3])
            self.tails = np.column_stack([tails.real, tails.imag])
        del q
        self.rings = _Rings(uv)
        # per plane: its (X, Y, Z) ranges, and rows per distinct target depth (rounded as
        # check_planes does)
        if np.all(self.block[1:] >= self.block[:-1]):  # as tables come: plane by plane
            xyz_b = self.xyz
            self.bounds = np.searchsorted(self.block, np.arange(len(self.planes) + 1))
        else:
            xyz_b = self.xyz[np.argsort(self.block, kind="stable")]
            self.bounds = None
        starts = np.searchsorted(np.sort(self.block), np.arange(len(self.planes)))
        self.box = np.stack([np.minimum.reduceat(xyz_b, starts, axis=0),
                             np.maximum.reduceat(xyz_b, starts, axis=0)], axis=1)
        z = np.round(xyz_b[:, 2], 6)
        self.z_counts = [pd.Series(z[a:b]).value_counts()
                         for a, b in zip(starts, np.r_[starts[1:], len(z)], strict=True)]
        del xyz_b, z
        self._fitted: dict = {}

    def normalises_as(self, model: LightFieldModel, obs: pd.DataFrame) -> bool:
        """Whether :meth:`residuals` can evaluate ``model`` at the observations ``obs`` (a
        DLFC normalised as these equations, ``obs`` the table they were summed from)."""
        return (isinstance(model, DLFC) and len(obs) == len(self.st)
                and np.array_equal(model.poly.in_centre, self.centre)
                and np.array_equal(model.poly.in_scale, self.scale))

    def residuals(self, model: DLFC) -> np.ndarray:
        """``model.project(xyz, uv) - (s, t)`` of every observation (N, 2), mm; ``model``
        one of :meth:`fit_without` (normalised as the table)."""
        return (model.poly.evaluate_grouped(self.q_head, self.group_of, self.tails)[0]
                - self.st)

    def _inputs(self, rows: np.ndarray) -> np.ndarray:
        """Normalised inputs (n, 5) of the observations ``rows`` (indices)."""
        nh = self.q_head.shape[1]
        tails = (self.tails[self.group_of[rows]] - self.centre[nh:]) / self.scale[nh:]
        return np.column_stack([self.q_head[rows], tails])

    def fit_without(self, planes, order: int, *, robust: bool = True) -> DLFC | None:
        """The DLFC of ``order`` (<= the table's) fitted to every plane but ``planes``
        (values of the ``plane`` column), as :func:`fit_model` with ``robust``; None when
        the system is too ill-conditioned for normal equations (fit the rows then).

        Raises
        ------
        PlenoptrackError
            As :func:`fit_model`: too few planes for the order, too few observations.
        """
        if order > self.order:
            raise PlenoptrackError(f"these equations were summed up to order {self.order}, "
                                   f"not {order}")
        out = set(np.atleast_1d(planes).tolist())
        key = (frozenset(out), int(order), bool(robust))
        if key not in self._fitted:  # order selection and held-out checks share refits
            self._fitted[key] = self._fit_without(out, int(order), robust)
        return self._fitted[key]

    def fit_all(self, order: int, *, robust: bool = True) -> DLFC | None:
        """:func:`fit_model` of the whole table (the calibration itself): the same model,
        normalised as :func:`fit_model` normalises it (that of the whole table, or of the
        observations the robust re-fit keeps: None where those span other ranges, so
        that the caller fits the rows)."""
        return self._fit_without(set(), int(order), robust, exact=True)

    def _fit_without(self, out: set, order: int, robust: bool, exact: bool = False
                     ) -> DLFC | None:
        """:meth:`fit_without` (not kept); ``exact``: see :meth:`fit_all`."""
        use = np.array([p not in out for p in self.planes.tolist()])
        spans = self._spans(use)  # the training rows as slices (planes come in turn)
        exps = exponents(5, int(order))
        nt = len(exps)
        ata = self.ata[use][:, :nt, :nt].sum(axis=0)
        aty = self.aty[use][:, :nt].sum(axis=0)
        z_counts = pd.concat([self.z_counts[b] for b in np.flatnonzero(use)])
        z_counts = z_counts.groupby(level=0).sum()
        n = int(self.n_rows[use].sum())
        model = self._solve(ata, aty, exps, order, n, z_counts,
                            volume=np.column_stack([self.box[use, 0].min(axis=0),
                                                    self.box[use, 1].max(axis=0)]))
        if model is None:
            return None
        dropped = np.zeros(0, dtype=np.int64)
        res = self.residuals(model)
        if robust:
            r_all = np.hypot(res[:, 0], res[:, 1])
            r = np.concatenate([r_all[a:b] for a, b in spans])  # ours: reordered below
            med = np.median(r, overwrite_input=True)
            r -= med
            np.abs(r, out=r)
            sig = MAD_TO_SIGMA * np.median(r, overwrite_input=True)
            cut = med + ROBUST_SIGMAS * max(sig, 1e-12)
            bad = np.concatenate([np.flatnonzero(r_all[a:b] > cut) + a for a, b in spans])
            del r, r_all
            if 0 < len(bad) <= ROBUST_MAX_FRACTION * n:
                a_b, y_b = normal_equations(self._inputs(bad), self.st[bad], exps,
                                            tail_from=TAIL_FROM)
                dz = pd.Series(np.round(self.xyz[bad, 2], 6)).value_counts()
                z_counts = z_counts.sub(dz, fill_value=0)
                keep = use[self.block]
                keep[bad] = False
                model = self._solve(ata - a_b[0], aty - y_b[0], exps, order,
                                    n - len(bad), z_counts, rows=keep)
                if model is None or (exact and not self._same_ranges(model.volume, bad)):
                    return None
                model.n_dropped = int(len(bad))
                dropped = bad
                res = self.residuals(model)
        # residual RMS and noise of the rows fitted (the training rows but the dropped)
        ss = sum(np.einsum("ij,ij->j", res[a:b], res[a:b]) for a, b in spans)
        if len(dropped):
            ss = ss - np.einsum("ij,ij->j", res[dropped], res[dropped])
        model.poly.rms = np.sqrt(ss / (n - len(dropped)))
        if len(spans) == 1 and spans[0] == (0, len(res)) and not len(dropped):
            keep = None
        else:
            keep = use[self.block]
            keep[dropped] = False
        model.noise = self.rings.noise(res, keep)
        return model

    def _spans(self, use: np.ndarray) -> list[tuple[int, int]]:
        """The rows of the planes ``use`` (mask over :attr:`planes`) as merged slices
        ``(start, stop)`` (the rows sorted by plane; else one slice per run of rows)."""
        if self.bounds is None:
            m = np.r_[False, use[self.block], False]
            edges = np.flatnonzero(m[1:] != m[:-1])
            return list(zip(edges[::2].tolist(), edges[1::2].tolist(), strict=True))
        out: list[tuple[int, int]] = []
        for b in np.flatnonzero(use):
            a, z = int(self.bounds[b]), int(self.bounds[b + 1])
            if out and out[-1][1] == a:
                out[-1] = (out[-1][0], z)
            else:
                out.append((a, z))
        return out

    def _same_ranges(self, volume: np.ndarray, dropped: np.ndarray) -> bool:
        """Whether the observations without the rows ``dropped`` span the whole table's
        input ranges (``volume``: their (X, Y, Z) ranges): then they normalise as it."""
        if not np.array_equal(volume, np.column_stack([self.box[:, 0].min(axis=0),
                                                       self.box[:, 1].max(axis=0)])):
            return False
        size = np.bincount(self.group_of, minlength=len(self.tails))
        gone = np.bincount(self.group_of[dropped], minlength=len(self.tails))
        uv = self.tails[:, -2:]  # (u, v) of each group (its tails end with them)
        left = uv[size > gone]
        return (np.array_equal(left.min(axis=0), uv.min(axis=0))
                and np.array_equal(left.max(axis=0), uv.max(axis=0)))

    def _solve(self, ata, aty, exps, order, n, z_counts, *, volume=None, rows=None
               ) -> DLFC | None:
        """The DLFC of the summed equations of ``n`` observations (mask ``rows``), with
        the checks of :meth:`DLFC.fit` and :meth:`Polynomial.fit`; ``volume``: their
        (X, Y, Z) ranges when known (else taken over ``rows``)."""
        check_planes(z_counts.index[z_counts.to_numpy() > 0].to_numpy(float), order, "DLFC")
        if n < len(exps):
            raise PlenoptrackError(
                f"DLFC: {n} observations cannot determine the {len(exps)} terms of an "
                f"order-{order} polynomial")
        poly = Polynomial(int(order), exps, self.centre, self.scale,
                          np.zeros((len(exps), 2)))
        if not poly.solve_normal(ata, aty, what="DLFC"):
            return None
        if volume is None:
            xyz = self.xyz[rows]
            volume = np.column_stack([xyz.min(axis=0), xyz.max(axis=0)])
        return DLFC(poly, volume)


def plane_fits(obs: pd.DataFrame, method: str, order: int) -> PlaneFits | None:
    """:class:`PlaneFits` of ``obs`` where ``method`` fits its polynomial to the
    observations themselves (DLFC); None for the others (fit them with
    :func:`fit_model`)."""
    if model_class(method) is not DLFC or not len(obs):
        return None
    return PlaneFits(obs, order)
