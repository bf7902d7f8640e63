"""Normal equations of polynomial least-squares fits, by blocks of rows, in bounded memory.

A least-squares fit of a :class:`~plenoptrack.calibration.models.polynomial.Polynomial`
needs only ``A^T A`` and ``A^T y`` of its design matrix ``A`` (one row of monomials per
observation). For a calibration of 11 full-size cards (4.5 million observations, 126
terms at order 4) ``A`` itself would take 4.5 GB; :func:`normal_equations` never forms
it. Both sums are additive over rows, so they are kept per block of rows (a target
plane): the fit without a plane is the sum over the other blocks
(:func:`~plenoptrack.calibration.models.fitting.PlaneFits`).

Two ways, the same sums to rounding (``tests/test_dlfc.py``):

* **grouped moments** (``tail_from``): when the trailing inputs take few distinct
  values -- a DLFC observation's ``Z`` is its card's depth and ``(u, v)`` its view's
  aperture point, so ``(Z, u, v)`` is one of ~1000 (plane, view) groups -- every entry
  of ``A^T A`` is a moment ``sum q^(e_k + e_l)`` that factors, within a group, into the
  group's constant tail powers times a moment of the free inputs ``(X, Y)`` alone. Only
  those free moments (45 per row at order 4 instead of the 126^2 / 2 products of
  ``A^T A``) are summed over rows; the rest is per group.
* **direct** (otherwise): ``A`` is formed :data:`CHUNK_ROWS` rows at a time and
  ``A^T A`` accumulated with BLAS.

References
----------
.. [1] E. M. Hall, Development and uncertainty characterization of 3D particle location
   from refocused and perspective shifted plenoptic images, PhD dissertation, Auburn
   University, 2019. Chapter III.B (the DLFC least-squares fit).
"""

from __future__ import annotations

import itertools

import numpy as np

from plenoptrack.calibration.models._polynomial_kernels import design_matrix

__all__ = ["CHUNK_ROWS", "MAX_GROUP_FRACTION", "monomials", "normal_equations",
           "row_groups"]

#: Rows of the design matrix formed at a time (65536 rows x 126 terms: 66 MB).
CHUNK_ROWS = 65536
#: The grouped-moment way is taken while the groups of equal trailing inputs number at
#: most this fraction of the rows (beyond it the per-group work does not pay).
MAX_GROUP_FRACTION = 1.0 / 16.0


def normal_equations(q: np.ndarray, y: np.ndarray, exps: np.ndarray, *,
                     blocks: np.ndarray | None = None, n_blocks: int = 1,
                     tail_from: int | None = None, weights: np.ndarray | None = None,
                     groups: tuple[np.ndarray, np.ndarray] | None = None
                     ) -> tuple[np.ndarray, np.ndarray]:
    """``A^T W A`` and ``A^T W y`` of the monomials ``A[r, k] = prod_m q[r, m]^exps[k, m]``
    per block of rows.

    Parameters
    ----------
    q : ndarray, shape (N, n_in)
        Normalised inputs (dimensionless, about [-1, 1]).
    y : ndarray, shape (N, n_out)
        Outputs, physical units.
    exps : ndarray of int, shape (n_terms, n_in)
        Exponent table of the polynomial.
    blocks : ndarray of int, shape (N,), optional
        Block of each row, ``0 .. n_blocks - 1`` (default: one block).
    n_blocks : int
        Number of blocks.
    tail_from : int, optional
        Inputs ``tail_from ..`` take few distinct values: sum by grouped moments (see the
        module notes) when the groups are few enough (:data:`MAX_GROUP_FRACTION`).
    weights : ndarray, shape (N,), optional
        Row weights ``W`` (default 1).
    groups : (ndarray, ndarray), optional
        :func:`row_groups` of ``blocks`` and the trailing inputs, when the caller has
        them (with ``tail_from``).

    Returns
    -------
    ata : ndarray, shape (n_blocks, n_terms, n_terms)
    aty : ndarray, shape (n_blocks, n_terms, n_out)
        Units of ``y`` (``aty``) and none (``ata``).
    """
    q = np.ascontiguousarray(q, dtype=np.float64)
    y = np.asarray(y, dtype=np.float64)
    if y.ndim == 1:
        y = y[:, None]
    exps = np.ascontiguousarray(exps, dtype=np.int64)
    n = len(q)
    blk = (np.zeros(n, dtype=np.int64) if blocks is None
           else np.asarray(blocks, dtype=np.int64))
    w = None if weights is None else np.asarray(weights, dtype=np.float64)
    if tail_from is not None and 0 < tail_from < q.shape[1] and n:
        out = _grouped(q, y, exps, blk, int(n_blocks), int(tail_from), w, groups)
        if out is not None:
            return out
    return _direct(q, y, exps, blk, int(n_blocks), w)


def _direct(q, y, exps, blk, n_blocks, w):
    """The sums from the design matrix, :data:`CHUNK_ROWS` rows at a time."""
    n_terms, n_out = len(exps), y.shape[1]
    ata = np.zeros((n_blocks, n_terms, n_terms))
    aty = np.zeros((n_blocks, n_terms, n_out))
    order = np.argsort(blk, kind="stable")
    for s in range(0, len(q), CHUNK_ROWS):
        idx = order[s:s + CHUNK_ROWS]
        a = design_matrix(np.ascontiguousarray(q[idx]), exps)
        yy = y[idx]
        if w is not None:
            aw = a * w[idx, None]
        else:
            aw = a
        b = blk[idx]
        cut = np.flatnonzero(np.diff(b)) + 1
        for lo, hi in zip(np.r_[0, cut], np.r_[cut, len(b)], strict=True):
            ata[b[lo]] += aw[lo:hi].T @ a[lo:hi]
            aty[b[lo]] += aw[lo:hi].T @ yy[lo:hi]
    return ata, aty


def _grouped(q, y, exps, blk, n_blocks, nf, w, found=None):
    """The sums by grouped moments (module notes), or None where the rows fall into too
    many groups of equal trailing inputs (or a trailing input is not finite); ``found``:
    the groups when known."""
    n = len(q)
    tails = q[:, nf:]
    if found is None:
        found = row_groups(blk, n_blocks, tails)
    if found is None:
        return None
    gid, first = found
    n_groups = len(first)
    order = int(exps.sum(axis=1).max())
    # exponent tables of the free inputs: up to 2 x order (A^T A) and order (A^T y)
    e2 = monomials(nf, 2 * order)
    e1 = monomials(nf, order)
    m2 = np.zeros((n_groups, len(e2)))
    m1 = np.zeros((n_groups, len(e1), y.shape[1]))
    # observation tables come grouped (plane by plane, view by view): slices then
    grouped = bool(np.all(gid[1:] >= gid[:-1]))
    rows = None if grouped else np.argsort(gid, kind="stable")
    qf = q[:, :nf]
    if nf == 2 and n >= 64 * n_groups:
        # two free inputs, large groups: all sums x^i y^j of a group as one product of
        # its power tables (Vandermonde), (2 order + 1)^2 at once
        g_rows = gid if grouped else gid[rows]
        bounds = np.r_[0, np.flatnonzero(np.diff(g_rows)) + 1, n]
        for g, (a, b) in enumerate(zip(bounds[:-1], bounds[1:], strict=True)):
            idx = slice(a, b) if grouped else rows[a:b]
            vx = np.vander(qf[idx, 0], 2 * order + 1, increasing=True)
            vy = np.vander(qf[idx, 1], 2 * order + 1, increasing=True)
            if w is not None:
                vy *= w[idx, None]
            m2[g] = (vx.T @ vy)[e2[:, 0], e2[:, 1]]
            vx1, vy1 = vx[:, :order + 1], vy[:, :order + 1]
            yy = y[idx]
            for o in range(y.shape[1]):
                m1[g, :, o] = (vx1.T @ (vy1 * yy[:, o:o + 1]))[e1[:, 0], e1[:, 1]]
    else:
        for s in range(0, n, CHUNK_ROWS):
            idx = slice(s, min(s + CHUNK_ROWS, n)) if grouped else rows[s:s + CHUNK_ROWS]
            g = gid[idx]
            starts = np.flatnonzero(np.r_[True, g[1:] != g[:-1]])
            d2 = design_matrix(np.ascontiguousarray(qf[idx]), e2)
            if w is not None:
                d2 *= w[idx, None]
            d1 = d2[:, :len(e1)]  # the monomials of degree <= order come first
            m2[g[starts]] += np.add.reduceat(d2, starts, axis=0)
            m1[g[starts]] += np.add.reduceat(d1[:, :, None] * y[idx][:, None, :], starts,
                                             axis=0)
    # tail powers of each group, and its block
    tq = tails[first]
    pw = np.ones((n_groups, tails.shape[1], 2 * order + 1))
    for p in range(1, 2 * order + 1):
        pw[:, :, p] = pw[:, :, p - 1] * tq
    gblk = blk[first]
    # A^T A: entry (k, l) is the moment of e_k + e_l
    pair = exps[:, None, :] + exps[None, :, :]
    sums, inv = np.unique(pair.reshape(-1, exps.shape[1]), axis=0, return_inverse=True)
    mom = m2[:, _positions(e2, sums[:, :nf])]
    for m in range(tails.shape[1]):
        mom *= pw[:, m, sums[:, nf + m]]
    mb = np.zeros((n_blocks, len(sums)))
    np.add.at(mb, gblk, mom)
    ata = mb[:, inv.ravel()].reshape(n_blocks, len(exps), len(exps))
    # A^T y: the moment of e_k times y
    my = m1[:, _positions(e1, exps[:, :nf]), :]
    for m in range(tails.shape[1]):
        my *= pw[:, m, exps[:, nf + m]][:, :, None]
    aty = np.zeros((n_blocks, len(exps), y.shape[1]))
    np.add.at(aty, gblk, my)
    return ata, aty


def row_groups(blocks: np.ndarray, n_blocks: int, tails: np.ndarray
               ) -> tuple[np.ndarray, np.ndarray] | None:
    """Groups of rows of one block and equal trailing inputs, by hashing column by column
    (no sort).

    Parameters
    ----------
    blocks : ndarray of int, shape (N,)
        Block of each row, ``0 .. n_blocks - 1``.
    n_blocks : int
    tails : ndarray of float, shape (N, n_tail)
        The trailing inputs (any units).

    Returns
    -------
    (ndarray of int64 (N,), ndarray of int64 (G,)) or None
        The group of every row (``0 ..`` in order of first appearance) and the first row
        of every group; None when the groups number more than
        :data:`MAX_GROUP_FRACTION` of the rows or a tail value is not finite.
    """
    import pandas as pd

    n = len(tails)
    key = np.asarray(blocks, dtype=np.int64).copy()
    span = max(int(n_blocks), 1)
    for m in range(tails.shape[1]):
        codes, uniq = pd.factorize(tails[:, m])
        if (codes < 0).any() or not np.isfinite(uniq).all() or span * len(uniq) > 2**62:
            return None
        key = key * len(uniq) + codes
        span *= len(uniq)
    gid, first = _first_codes(key)
    if len(first) > max(1.0, MAX_GROUP_FRACTION * n):
        return None
    return gid, first


def _first_codes(key: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Dense codes ``0 ..`` of ``key`` (in order of first appearance) and the row of each
    code's first appearance."""
    import pandas as pd

    gid = pd.factorize(key)[0].astype(np.int64)
    # codes are numbered in order of first appearance: a row is a first appearance
    # where its code exceeds every earlier one
    first = np.flatnonzero(np.r_[True, gid[1:] > np.maximum.accumulate(gid)[:-1]])
    return gid, first


def monomials(n_in: int, degree: int) -> np.ndarray:
    """Exponent table (n, n_in) of every monomial of total degree <= ``degree``: by
    degree, then lexicographically (constant first). The table of
    :func:`~plenoptrack.calibration.models.polynomial.exponents`, which limits the
    degree; the moments of a fit need twice its order."""
    rows = []
    for deg in range(degree + 1):
        for combo in itertools.combinations_with_replacement(range(n_in), deg):
            e = np.zeros(n_in, dtype=np.int64)
            for k in combo:
                e[k] += 1
            rows.append(e)
    return np.array(rows, dtype=np.int64).reshape(-1, n_in)


def _positions(table: np.ndarray, rows: np.ndarray) -> np.ndarray:
    """Index in ``table`` of each row of ``rows`` (every one must be in it)."""
    lookup = {tuple(e): j for j, e in enumerate(table.tolist())}
    return np.array([lookup[tuple(e)] for e in np.asarray(rows).tolist()], dtype=np.int64)
