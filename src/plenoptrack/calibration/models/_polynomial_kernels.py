"""Compiled kernels of the polynomial evaluation (:mod:`.polynomial`).

Polynomials are evaluated on normalised inputs ``q`` (N, n_in) with an exponent table
``exps`` (n_terms, n_in). Two ways: :func:`eval_jac_generic` forms every monomial from the
powers of the inputs (any exponent table); :func:`eval_chain_parallel` /
:func:`eval_chain_serial` form each monomial as one product of an earlier one (tables
with every divisor of every monomial, as those of
:func:`~plenoptrack.calibration.models.polynomial.exponents`), on coefficients that
:func:`chain_coef` extends with those of the derivatives.
"""

from __future__ import annotations

import numpy as np
from numba import njit, prange

__all__ = ["chain_coef", "chain_rows", "design_matrix", "eval_chain_parallel",
           "eval_chain_serial", "eval_jac_generic", "max_degree", "row_powers"]


@njit(cache=True)
def max_degree(exps):  # pragma: no cover - numba
    """Highest total degree in an exponent table (n_terms, n_in)."""
    order = 0
    for k in range(exps.shape[0]):
        order = max(order, exps[k].sum())
    return order


@njit(cache=True)
def row_powers(q_row, order):  # pragma: no cover - numba
    """``pw[m, e] = q_row[m] ** e`` for e = 0 .. order, shape (n_in, order + 1)."""
    pw = np.empty((len(q_row), order + 1))
    for m in range(len(q_row)):
        pw[m, 0] = 1.0
        for e in range(1, order + 1):
            pw[m, e] = pw[m, e - 1] * q_row[m]
    return pw


@njit(cache=True, parallel=True)
def eval_jac_generic(q, group, red, exps, inv_scale, n_jac):  # pragma: no cover - numba
    """Values (N, n_out) and derivatives d out / d in[:n_jac] (N, n_out, n_jac) of
    polynomials on normalised inputs ``q`` (N, n_in): row r uses the coefficients
    ``red[group[r]]`` (n_terms, n_out) on the monomials ``exps`` (n_terms, n_in);
    ``inv_scale`` converts the derivatives back to physical input units. One polynomial
    for all rows: ``group = 0``, ``red = coef[None]``."""
    n, n_in = q.shape
    n_terms = exps.shape[0]
    n_out = red.shape[2]
    order = max_degree(exps)
    val = np.zeros((n, n_out))
    jac = np.zeros((n, n_out, n_jac))
    for r in prange(n):
        g = group[r]
        pw = row_powers(q[r], order)
        for k in range(n_terms):
            mono = 1.0
            for m in range(n_in):
                mono *= pw[m, exps[k, m]]
            for o in range(n_out):
                val[r, o] += mono * red[g, k, o]
            for c in range(n_jac):
                e = exps[k, c]
                if e == 0:
                    continue
                dm = e * pw[c, e - 1] * inv_scale[c]
                for m in range(n_in):
                    if m != c:
                        dm *= pw[m, exps[k, m]]
                for o in range(n_out):
                    jac[r, o, c] += dm * red[g, k, o]
    return val, jac


@njit(cache=True)
def chain_coef(red, didx, dmul, inv_scale, n_jac):  # pragma: no cover - numba
    """Coefficients on the monomials of the values and derivatives together,
    ``(n_groups, n_terms, n_out * (1 + n_jac))``: entry ``o * (1 + n_jac)`` is
    ``red[g, k, o]`` (output o), entry ``o * (1 + n_jac) + 1 + c`` the coefficient of
    monomial k in d out_o / d in_c (physical units: times ``inv_scale[c]``)."""
    n_g, n_terms, n_out = red.shape
    nt = 1 + n_jac
    out = np.zeros((n_g, n_terms, n_out * nt))
    for g in range(n_g):
        for k in range(n_terms):
            for o in range(n_out):
                out[g, k, o * nt] = red[g, k, o]
                for c in range(n_jac):
                    j = didx[k, c]
                    if j >= 0:
                        out[g, j, o * nt + 1 + c] += dmul[k, c] * red[g, k, o] * inv_scale[c]
    return out


@njit(cache=True)
def chain_rows(q, group, coef, parent, var, mono, out, r0, r1):  # pragma: no cover
    """Rows ``r0 .. r1 - 1`` of :func:`eval_chain_parallel` (``mono``: scratch of
    length n_terms)."""
    n_terms = parent.shape[0]
    nt = coef.shape[2]
    for r in range(r0, r1):
        g = group[r]
        mono[0] = 1.0
        for k in range(1, n_terms):
            mono[k] = mono[parent[k]] * q[r, var[k]]
        for k in range(n_terms):
            m = mono[k]
            for t in range(nt):
                out[r, t] += m * coef[g, k, t]


@njit(cache=True, parallel=True)
def eval_chain_parallel(q, group, coef, parent, var):  # pragma: no cover - numba
    """``out[r, t] = sum_k monomial_k(q[r]) coef[group[r], k, t]`` with the tables of
    the polynomial module's chain tables (each monomial one product of an earlier one),
    rows in blocks of 256 over the threads."""
    n = q.shape[0]
    out = np.zeros((n, coef.shape[2]))
    n_blk = (n + 255) // 256
    for b in prange(n_blk):
        mono = np.empty(parent.shape[0])
        chain_rows(q, group, coef, parent, var, mono, out, b * 256, min(n, b * 256 + 256))
    return out


@njit(cache=True)
def eval_chain_serial(q, group, coef, parent, var):  # pragma: no cover - numba
    """:func:`eval_chain_parallel` in the calling thread (small batches: the many
    Levenberg-Marquardt steps on a few points, where starting the threads costs more
    than the work and, on a loaded machine, waits for a descheduled worker)."""
    n = q.shape[0]
    out = np.zeros((n, coef.shape[2]))
    chain_rows(q, group, coef, parent, var, np.empty(parent.shape[0]), out, 0, n)
    return out


@njit(cache=True, parallel=True)
def design_matrix(q, exps):  # pragma: no cover - numba
    """Monomials (N, n_terms) of normalised inputs q (N, n_in)."""
    n, n_in = q.shape
    n_terms = exps.shape[0]
    order = max_degree(exps)
    out = np.empty((n, n_terms))
    for r in prange(n):
        pw = row_powers(q[r], order)
        for k in range(n_terms):
            mono = 1.0
            for m in range(n_in):
                mono *= pw[m, exps[k, m]]
            out[r, k] = mono
    return out

