"""Compiled kernels of :mod:`plenoptrack.lightfield.views`: the resampling weights of
the square view grid and their application to every view."""

from __future__ import annotations

import numpy as np
from numba import njit, prange

#: Interpolation cells: bilinear in a rectangular lattice cell; barycentric in the
#: triangle of a hexagonal cell, split along its short diagonal, which joins lattice
#: points (1, 0) and (0, 1) when the basis vectors are 60 degrees apart and (0, 0) and
#: (1, 1) when they are 120 degrees apart.
RECTANGULAR, HEX_60, HEX_120 = 0, 1, 2

_SNAP = 1e-9  # lattice coordinates this close to an integer are on the lens
_TINY = 1e-12  # weights at most this are not needed (their lens may be missing)


@njit(cache=True)
def lattice_weights(fij, cell, table, ilo, jlo, idx, w):  # pragma: no cover - numba
    """Vertices and weights of the lattice cell around each point.

    Parameters
    ----------
    fij : ndarray of float64, shape (N, 2)
        Fractional lattice coordinates ``(i, j)`` of the points.
    cell : int
        :data:`RECTANGULAR`, :data:`HEX_60` or :data:`HEX_120`.
    table : ndarray of int64, shape (nj + 2, ni + 2)
        Lens number at lattice point ``(i, j)``, stored at ``[j - jlo + 1, i - ilo + 1]``;
        -1 where there is no lens, including a one-cell border.
    ilo, jlo : int
        Smallest lattice indices of the grid.
    idx : ndarray of int64, shape (N, K)
        Out: lens numbers of the ``K`` vertices (4 rectangular, 3 hexagonal); every
        entry -1 for a point whose needed vertices are not all lenses. A vertex of zero
        weight whose lens is missing is given a present vertex of the cell.
    w : ndarray of float64, shape (N, K)
        Out: the weights (they sum to 1; 0 for a point outside).
    """
    n, k = idx.shape
    n_j, n_i = table.shape
    di = np.empty(4, np.int64)
    dj = np.empty(4, np.int64)
    wk = np.empty(4)
    for p in range(n):
        fi = fij[p, 0]
        fj = fij[p, 1]
        r = np.round(fi)
        if abs(fi - r) < _SNAP:
            fi = r
        r = np.round(fj)
        if abs(fj - r) < _SNAP:
            fj = r
        bi = np.floor(fi)
        bj = np.floor(fj)
        a = fi - bi
        b = fj - bj
        if cell == RECTANGULAR:
            di[0], dj[0], wk[0] = 0, 0, (1.0 - a) * (1.0 - b)
            di[1], dj[1], wk[1] = 1, 0, a * (1.0 - b)
            di[2], dj[2], wk[2] = 0, 1, (1.0 - a) * b
            di[3], dj[3], wk[3] = 1, 1, a * b
        elif cell == HEX_60:
            if a + b > 1.0:
                di[0], dj[0], wk[0] = 1, 1, a + b - 1.0
                di[1], dj[1], wk[1] = 1, 0, 1.0 - b
                di[2], dj[2], wk[2] = 0, 1, 1.0 - a
            else:
                di[0], dj[0], wk[0] = 0, 0, 1.0 - a - b
                di[1], dj[1], wk[1] = 1, 0, a
                di[2], dj[2], wk[2] = 0, 1, b
        else:
            if a >= b:
                di[0], dj[0], wk[0] = 0, 0, 1.0 - a
                di[1], dj[1], wk[1] = 1, 0, a - b
                di[2], dj[2], wk[2] = 1, 1, b
            else:
                di[0], dj[0], wk[0] = 0, 0, 1.0 - b
                di[1], dj[1], wk[1] = 0, 1, b - a
                di[2], dj[2], wk[2] = 1, 1, a
        ok = True
        first = -1
        for q in range(k):
            ti = min(max(int(bi) + di[q] - ilo + 1, 0), n_i - 1)
            tj = min(max(int(bj) + dj[q] - jlo + 1, 0), n_j - 1)
            lens = table[tj, ti]
            idx[p, q] = lens
            if lens >= 0:
                if first < 0:
                    first = lens
            elif wk[q] > _TINY:
                ok = False
        for q in range(k):
            if not ok:
                idx[p, q] = -1
                w[p, q] = 0.0
                continue
            if idx[p, q] < 0:
                idx[p, q] = first
            w[p, q] = wk[q] if wk[q] > _TINY else 0.0


@njit(parallel=True, cache=True)
def apply_weights(samples, idx, w, out):  # pragma: no cover - numba
    """out[m, p] = sum_q w[p, q] samples[m, idx[p, q]]; NaN where idx[p, 0] < 0."""
    n_v = samples.shape[0]
    n_out, kk = idx.shape
    for m in prange(n_v):
        for p in range(n_out):
            if idx[p, 0] < 0:
                out[m, p] = np.nan
                continue
            acc = 0.0
            for q in range(kk):
                wq = w[p, q]
                if wq != 0.0:
                    acc += wq * samples[m, idx[p, q]]
            out[m, p] = acc
