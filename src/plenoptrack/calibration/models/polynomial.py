"""Multivariate polynomials on normalised coordinates: the algebra behind VDW and DLFC.

A :class:`Polynomial` maps ``n_in`` input coordinates to ``n_out`` outputs with every
monomial of total degree ``<= order`` (Hall (2019) Eq. 9 is the 5-input, order-3 case: 56
terms; Eq. 6 the 3-input order-3 case: 20 terms). Inputs are normalised to about
[-1, 1] (centre and half-range of the training data) before the monomials are formed,
which keeps the least-squares system well conditioned; the condition number of the
normalised design matrix is reported. The compiled evaluation kernels are in
:mod:`._polynomial_kernels`.

References
----------
.. [1] E. M. Hall, Development and uncertainty characterization of 3D particle location
   from refocused and perspective shifted plenoptic images, PhD dissertation, Auburn
   University, 2019.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any

import numpy as np

from plenoptrack.calibration.models._polynomial_kernels import (
    chain_coef,
    design_matrix,
    eval_chain_parallel,
    eval_chain_serial,
    eval_jac_generic,
)
from plenoptrack.calibration.models.normal_equations import (
    monomials,
    normal_equations,
    row_groups,
)
from plenoptrack.errors import PlenoptrackError

__all__ = ["NORMAL_MAX_CONDITION", "Polynomial", "PolynomialModel", "check_planes",
           "exponents", "normalisation"]


def check_planes(z_mm: np.ndarray, order: int, what: str) -> None:
    """Refuse a fit whose target depths cannot determine an order-``order`` polynomial in Z.

    With exactly ``order + 1`` distinct depths the polynomial passes through every plane
    and the least-squares fit is not over-determined in Z (Hall (2019) Appendix B).
    """
    if not 1 <= order <= 4:
        raise PlenoptrackError(f"{what} order must be 1-4, got {order}")
    n_planes = len(np.unique(np.round(np.asarray(z_mm, dtype=float), 6)))
    if n_planes <= order + 1:
        raise PlenoptrackError(
            f"an order-{order} {what} needs more than {order + 1} target depths "
            f"(got {n_planes}); with exactly order + 1 the least-squares fit is not "
            f"over-determined in Z (Hall (2019) Appendix B)")


#: Largest condition number of the normalised design at which a fit solves its normal
#: equations (above it: an SVD least-squares solve of the rows).
NORMAL_MAX_CONDITION = 1e5


def normalisation(x: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Centre and half-range (n_in,) of inputs ``x`` (N, n_in), physical units: a fit
    normalises them as ``(x - centre) / scale`` (a constant input gets scale 1)."""
    x = np.asarray(x, dtype=float)
    lo, hi = x.min(axis=0), x.max(axis=0)
    centre = 0.5 * (lo + hi)
    scale = 0.5 * (hi - lo)
    scale[scale == 0] = 1.0
    return centre, scale


def _rank_message(what: str, rank: int, n_terms: int, order: int) -> str:
    return (f"{what}: the least-squares system is rank deficient (rank {rank} of "
            f"{n_terms} terms); the observations do not span the volume for an "
            f"order-{order} polynomial (more planes or a lower order are needed)")


def exponents(n_in: int, order: int) -> np.ndarray:
    """Exponent table (n_terms, n_in) of all monomials of total degree <= ``order``.

    Ordered by degree, then lexicographically (constant term first).
    """
    if not 1 <= order <= 6:
        raise PlenoptrackError(f"polynomial order must be between 1 and 6, got {order}")
    return monomials(n_in, order)


@dataclass
class Polynomial:
    """Least-squares polynomial map ``R^n_in -> R^n_out`` on normalised coordinates.

    Attributes
    ----------
    order : int
    exps : ndarray of int, shape (n_terms, n_in)
    in_centre, in_scale : ndarray, shape (n_in,)
        Inputs are normalised as ``(x - in_centre) / in_scale``.
    coef : ndarray, shape (n_terms, n_out)
        Coefficients acting on the monomials of the normalised inputs; outputs are
        in the original (physical) units.
    condition_number : float
        Of the normalised design matrix of the fit.
    rms : ndarray, shape (n_out,)
        Root-mean-square fit residual of each output, physical units.
    """

    order: int
    exps: np.ndarray
    in_centre: np.ndarray
    in_scale: np.ndarray
    coef: np.ndarray
    condition_number: float = float("nan")
    rms: np.ndarray = field(default_factory=lambda: np.zeros(0))
    #: reduced polynomials of the last few fixed tails (:meth:`evaluate_fixed_tail`)
    _reduced_cache: dict = field(default_factory=dict, init=False, repr=False,
                                 compare=False)

    @property
    def n_in(self) -> int:
        return self.exps.shape[1]

    @property
    def n_terms(self) -> int:
        return self.exps.shape[0]

    def normalise(self, x: np.ndarray) -> np.ndarray:
        return (np.asarray(x, dtype=float) - self.in_centre) / self.in_scale

    def design(self, x: np.ndarray) -> np.ndarray:
        """Monomials of the normalised inputs, (N, n_terms)."""
        q = np.ascontiguousarray(self.normalise(np.atleast_2d(x)))
        return design_matrix(q, self.exps)

    def __call__(self, x: np.ndarray) -> np.ndarray:
        """Evaluate at inputs (N, n_in) -> (N, n_out)."""
        return self.evaluate(x, jacobian=False)[0]

    def evaluate(self, x: np.ndarray, jacobian: bool | int = True
                 ) -> tuple[np.ndarray, np.ndarray]:
        """Values (N, n_out) and analytic derivatives d out / d in (N, n_out, k; physical
        units) in one pass (numba). ``jacobian``: True for all inputs, False for none, or
        an int k for the first k inputs."""
        q = np.ascontiguousarray(self.normalise(np.atleast_2d(x)))
        k = self.n_in if jacobian is True else int(jacobian)
        return _eval_jac(q, np.zeros(len(q), dtype=np.int64),
                         np.ascontiguousarray(self.coef[None], dtype=float), self.exps,
                         1.0 / self.in_scale, k)

    def evaluate_fixed_tail(self, head: np.ndarray, tail: np.ndarray, *,
                            n_jac: int | None = None, max_groups: int | None = None
                            ) -> tuple[np.ndarray, np.ndarray] | None:
        """:meth:`evaluate` for inputs ``[head, tail]`` whose trailing inputs ``tail``
        (N, n_tail) take few distinct values (the aperture point of a view): the polynomial
        is reduced once per distinct tail to one in the head inputs, then evaluated with
        the head-input derivatives (N, n_out, n_head). Same result as :meth:`evaluate`
        with ``jacobian=n_head``, several times faster for 5-input DLFC polynomials.

        ``n_jac``: derivatives for the first ``n_jac`` head inputs only (default all;
        0: values only). ``max_groups``: None is returned when the tails take more
        distinct values than that (the reduction would not pay)."""
        head = np.atleast_2d(np.asarray(head, dtype=float))
        return self._eval_fixed_tail(head, tail, head.shape[1] if n_jac is None else n_jac,
                                     max_groups)

    def _eval_fixed_tail(self, head: np.ndarray, tail: np.ndarray, n_jac: int,
                         max_groups: int | None = None
                         ) -> tuple[np.ndarray, np.ndarray] | None:
        """:meth:`evaluate_fixed_tail` with derivatives for the first ``n_jac`` head
        inputs only (0: values only). With ``max_groups``: None when the tails take more
        distinct values than that (the reduction would not pay)."""
        head = np.atleast_2d(np.asarray(head, dtype=float))
        tail = np.atleast_2d(np.asarray(tail, dtype=float))
        nh = head.shape[1]
        # hash-based grouping (np.unique(axis=0) sorts: 30x slower)
        if tail.shape[1] == 2:
            import pandas as pd

            inv, keys = pd.factorize(tail[:, 0] + 1j * tail[:, 1])
            uniq = np.column_stack([keys.real, keys.imag])
        else:
            found = row_groups(np.zeros(len(tail), dtype=np.int64), 1, tail)
            if found is not None:
                inv, uniq = found[0], tail[found[1]]
            else:
                uniq, inv = np.unique(tail, axis=0, return_inverse=True)
        if max_groups is not None and len(uniq) > max_groups:
            return None
        qh = (head - self.in_centre[:nh]) / self.in_scale[:nh]
        return self.evaluate_grouped(qh, inv, uniq, n_jac=n_jac)

    def evaluate_grouped(self, q_head: np.ndarray, groups: np.ndarray, tails: np.ndarray, *,
                         n_jac: int = 0) -> tuple[np.ndarray, np.ndarray]:
        """:meth:`evaluate_fixed_tail` of inputs already normalised and grouped: ``q_head``
        (N, n_head) the normalised head inputs, row ``r``'s tail ``tails[groups[r]]``
        (``tails`` (U, n_tail) physical units). For callers that evaluate many
        polynomials of one normalisation at the same inputs (the refits of
        :class:`~plenoptrack.calibration.models.fitting.PlaneFits`)."""
        nh = q_head.shape[1]
        red, red_exps = self._reduced(np.ascontiguousarray(tails, dtype=float), nh)
        return _eval_jac(np.ascontiguousarray(q_head, dtype=float),
                         np.ascontiguousarray(np.ravel(groups), dtype=np.int64),
                         np.ascontiguousarray(red), red_exps, 1.0 / self.in_scale[:nh],
                         int(n_jac))

    def _reduced(self, tails: np.ndarray, nh: int) -> tuple[np.ndarray, np.ndarray]:
        """Coefficients (U, n_red, n_out) of the polynomial in the first ``nh`` inputs for
        each fixed tail (U, n_in - nh), and their exponent table; the last few are kept
        (triangulation evaluates the same views dozens of times)."""
        key = (nh, tails.tobytes())
        cache = self._reduced_cache
        if key in cache:
            return cache[key]
        qt = (tails - self.in_centre[nh:]) / self.in_scale[nh:]  # (U, n_tail)
        e_head, e_tail = self.exps[:, :nh], self.exps[:, nh:]
        red_exps = exponents(nh, self.order)
        lookup = {tuple(e): j for j, e in enumerate(red_exps.tolist())}
        jk = np.array([lookup[tuple(e)] for e in e_head.tolist()], dtype=np.int64)
        w = np.ones((len(tails), self.n_terms))
        for m in range(qt.shape[1]):
            w *= qt[:, m:m + 1] ** e_tail[None, :, m]
        onehot = np.zeros((self.n_terms, len(red_exps)))
        onehot[np.arange(self.n_terms), jk] = 1.0
        red = np.ascontiguousarray(np.einsum("uko,kt->uto", w[:, :, None] * self.coef[None],
                                             onehot, optimize=True))
        if len(cache) >= 8:
            cache.clear()
        cache[key] = (red, red_exps)
        return red, red_exps

    def jacobian(self, x: np.ndarray, wrt: list[int] | None = None) -> np.ndarray:
        """Analytic derivatives d out / d in, shape (N, n_out, len(wrt)), physical units."""
        jac = self.evaluate(x, jacobian=True)[1]
        return jac if wrt is None else jac[:, :, list(wrt)]

    @classmethod
    def fit(cls, x: np.ndarray, y: np.ndarray, order: int, *, what: str = "mapping",
            weights: np.ndarray | None = None, tail_from: int | None = None) -> Polynomial:
        """Least-squares fit of ``y (N, n_out)`` on ``x (N, n_in)``.

        The normal equations are summed in bounded memory
        (:func:`~plenoptrack.calibration.models.normal_equations.normal_equations`;
        ``tail_from``: inputs ``tail_from ..`` take few distinct values, as a DLFC's
        ``(Z, u, v)``, and are summed by grouped moments). Raises a clear error when
        there are fewer observations than terms or the normalised system is rank
        deficient (e.g. too few distinct planes).
        """
        x = np.asarray(x, dtype=float)
        y = np.asarray(y, dtype=float)
        if y.ndim == 1:
            y = y[:, None]
        exps = exponents(x.shape[1], order)
        if len(x) < len(exps):
            raise PlenoptrackError(
                f"{what}: {len(x)} observations cannot determine the {len(exps)} terms of an "
                f"order-{order} polynomial"
            )
        centre, scale = normalisation(x)
        poly = cls(order, exps, centre, scale, np.zeros((len(exps), y.shape[1])))
        q = np.array(x, dtype=np.float64, order="C")  # normalised in place
        q -= centre
        q /= scale
        ata, aty = normal_equations(q, y, exps, tail_from=tail_from, weights=weights)
        solved = poly.solve_normal(ata[0], aty[0], what=what)
        if solved:
            del q
        else:
            # too ill-conditioned for the normal equations: an SVD solve of the rows
            a = design_matrix(q, exps)
            if weights is not None:
                w = np.sqrt(np.asarray(weights, dtype=float))[:, None]
                a_w, y_w = a * w, y * w
            else:
                a_w, y_w = a, y
            coef, _, rank, sv = np.linalg.lstsq(a_w, y_w, rcond=None)
            if rank < len(exps):
                raise PlenoptrackError(_rank_message(what, rank, len(exps), order))
            poly.coef = coef
            poly.condition_number = float(sv[0] / sv[-1])
        poly.rms = poly.rms_of(x, y, tail_from=tail_from)
        return poly

    def solve_normal(self, ata: np.ndarray, aty: np.ndarray, *, what: str = "mapping"
                     ) -> bool:
        """Set ``coef`` and ``condition_number`` from the normal equations ``ata`` (n_terms,
        n_terms) and ``aty`` (n_terms, n_out) of this polynomial's normalised monomials.

        Returns False (and changes nothing) when the system is too ill-conditioned for
        them (condition number of the normalised design >= :data:`NORMAL_MAX_CONDITION`):
        the fit then needs an SVD solve of the rows. Raises where ``ata`` has no positive
        eigenvalue bound (rank deficient)."""
        ev = np.linalg.eigvalsh(ata)
        cond = float(np.sqrt(ev[-1] / ev[0])) if ev[0] > 0 else np.inf
        if not cond < NORMAL_MAX_CONDITION:
            return False
        self.coef = np.linalg.solve(ata, aty)
        self.condition_number = float(np.sqrt(ev[-1]) / np.sqrt(ev[0]))
        return True

    def rms_of(self, x: np.ndarray, y: np.ndarray, *, tail_from: int | None = None
               ) -> np.ndarray:
        """Root-mean-square residual (n_out,) of ``y`` (N, n_out) at inputs ``x`` (N, n_in),
        physical units (``tail_from``: as :meth:`fit`, evaluated per distinct tail)."""
        y = np.asarray(y, dtype=float).reshape(len(x), -1)
        val = None
        if tail_from is not None and 0 < tail_from < self.n_in:
            val = self.evaluate_fixed_tail(x[:, :tail_from], x[:, tail_from:], n_jac=0,
                                           max_groups=max(len(x) // 8, 1))
        val = self(x) if val is None else val[0]
        return np.sqrt(np.mean((val - y) ** 2, axis=0))

    def to_dict(self) -> dict[str, Any]:
        return {
            "order": self.order,
            "exponents": self.exps.tolist(),
            "in_centre": self.in_centre.tolist(),
            "in_scale": self.in_scale.tolist(),
            "coef": self.coef.tolist(),
            "condition_number": self.condition_number,
            "rms": np.asarray(self.rms).tolist(),
        }

    @classmethod
    def from_dict(cls, d: dict[str, Any]) -> Polynomial:
        exps = np.asarray(d["exponents"], dtype=np.int64)
        order = int(d["order"])
        if exps.ndim != 2 or not np.array_equal(exps, exponents(exps.shape[1], order)):
            raise PlenoptrackError("polynomial exponent table does not match its order")
        coef = np.asarray(d["coef"], dtype=float)
        if coef.ndim != 2 or coef.shape[0] != len(exps):
            raise PlenoptrackError("polynomial coefficient table has the wrong shape")
        return cls(order, exps, np.asarray(d["in_centre"], float), np.asarray(d["in_scale"], float),
                   coef, float(d.get("condition_number", float("nan"))),
                   np.asarray(d.get("rms", []), float))


class PolynomialModel:
    """Mixin for calibrations built on one fitted :class:`Polynomial` ``self.poly``."""

    poly: Polynomial

    @property
    def order(self) -> int:
        return self.poly.order

    @property
    def condition_number(self) -> float:
        return self.poly.condition_number


# ----------------------------------------------------------------------------- evaluation


def _chain_tables(exps: np.ndarray) -> tuple[np.ndarray, ...] | None:
    """Evaluation tables of an exponent table (n_terms, n_in) that holds, with every
    monomial, all its divisors (the full tables of :func:`exponents`), constant first:
    ``parent[k], var[k]`` with monomial ``k`` = monomial ``parent[k]`` x input ``var[k]``
    (``parent[k] < k``), and ``didx[k, c], dmul[k, c]``: d monomial k / d input c =
    ``dmul`` x monomial ``didx`` (``didx = -1`` where it is zero). None when the table
    is not of that form."""
    key = (exps.shape, exps.tobytes())
    hit = _CHAIN_CACHE.get(key)
    if hit is not None or key in _CHAIN_CACHE:
        return hit
    n_terms, n_in = exps.shape
    lookup = {tuple(e): j for j, e in enumerate(exps.tolist())}
    parent = np.zeros(n_terms, dtype=np.int64)
    var = np.zeros(n_terms, dtype=np.int64)
    didx = np.full((n_terms, n_in), -1, dtype=np.int64)
    dmul = np.zeros((n_terms, n_in))
    out: tuple[np.ndarray, ...] | None = (parent, var, didx, dmul)
    if n_terms == 0 or exps[0].any():
        out = None
    else:
        for k, e in enumerate(exps.tolist()):
            for c in range(n_in):
                if e[c] == 0:
                    continue
                d = list(e)
                d[c] -= 1
                j = lookup.get(tuple(d))
                if j is None or j >= k:
                    out = None
                    break
                didx[k, c] = j
                dmul[k, c] = e[c]
                parent[k], var[k] = j, c  # the last input with a nonzero exponent
            if out is None:
                break
    if len(_CHAIN_CACHE) > 32:
        _CHAIN_CACHE.clear()
    _CHAIN_CACHE[key] = out
    return out


_CHAIN_CACHE: dict = {}


#: Rows from which :func:`_eval_jac` evaluates in parallel threads.
_PARALLEL_ROWS = 16384


def _eval_jac(q, group, red, exps, inv_scale, n_jac):
    """Values (N, n_out) and derivatives d out / d in[:n_jac] (N, n_out, n_jac) of
    polynomials on normalised inputs ``q`` (N, n_in): row r uses the coefficients
    ``red[group[r]]`` (n_terms, n_out) on the monomials ``exps`` (n_terms, n_in);
    ``inv_scale`` converts the derivatives back to physical input units. One polynomial
    for all rows: ``group = 0``, ``red = coef[None]``."""
    tab = _chain_tables(exps)
    if tab is None:
        return eval_jac_generic(q, group, red, exps, inv_scale, n_jac)
    parent, var, didx, dmul = tab
    n_jac = int(n_jac)
    coef = chain_coef(np.ascontiguousarray(red, dtype=np.float64), didx, dmul,
                       np.ascontiguousarray(inv_scale, dtype=np.float64), n_jac)
    run = eval_chain_parallel if len(q) >= _PARALLEL_ROWS else eval_chain_serial
    out = run(q, group, coef, parent, var).reshape(len(q), red.shape[2], 1 + n_jac)
    return np.ascontiguousarray(out[:, :, 0]), np.ascontiguousarray(out[:, :, 1:])
