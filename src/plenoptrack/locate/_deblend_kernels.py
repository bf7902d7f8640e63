"""Compiled kernels of the deblending of merged particle images
(:mod:`plenoptrack.locate.deblend`).

The image model of a region as the union of ``k`` opaque discs (:func:`pixel`: its value
and analytic gradient at one pixel), its Levenberg-Marquardt fit over a batch of regions
(:func:`lm_kernel`, parallel over regions, with the normal equations of :func:`normal`
and the parameter bounds of :func:`clamp1`), the pixel a fit leaves most unexplained
(:func:`residual_peak`, where the next disc starts) and the gathering of each region's
pixels from the label stack (:func:`gather_kernel`).
"""

from __future__ import annotations

import math

import numpy as np
from numba import njit, prange

__all__ = ["FASTMATH", "LOGISTIC", "MAX_BLUR_PX", "MIN_BLUR_PX", "clamp1", "gather_kernel",
           "lm_kernel", "normal", "pixel", "residual_peak"]

#: Slope of the logistic that approximates the normal CDF (max. difference 0.01).
LOGISTIC = 1.702
#: Fast-math flags of the per-pixel kernels: reassociation and contraction, but NaN and
#: infinity semantics kept (the solver tests for them).
FASTMATH = {"reassoc", "contract", "arcp", "afn"}
#: Bounds of a disc's edge blur, px.
MIN_BLUR_PX = 0.3
MAX_BLUR_PX = 3.0


@njit(parallel=True, cache=True)
def lm_kernel(rc, x, w, npx, rows, P, k, n_iter, r_max, sse_out):  # pragma: no cover
    """Levenberg-Marquardt of every row of ``P`` (in place; patch ``rows[j]`` for row
    ``j``), parallel over regions."""
    Q = 4 * k + 2
    for j in prange(P.shape[0]):
        b = rows[j]
        n = npx[b]
        lo = np.empty(2)
        hi = np.empty(2)
        lo[:] = np.inf
        hi[:] = -np.inf
        for i in range(n):
            if w[b, i] > 0:
                for e in range(2):
                    lo[e] = min(lo[e], rc[b, i, e])
                    hi[e] = max(hi[e], rc[b, i, e])
        p = P[j].copy()
        clamp1(p, k, lo, hi, r_max[j])
        A = np.empty((Q, Q))
        g = np.empty(Q)
        An = np.empty((Q, Q))
        gn = np.empty(Q)
        M = np.empty((Q, Q))
        J = np.empty((Q + 1, n))
        sse = normal(p, k, rc[b], x[b], w[b], n, A, g, J)
        lam = 1e-2
        for _ in range(n_iter):
            for a in range(Q):
                for c in range(Q):
                    M[a, c] = A[a, c]
                M[a, a] += lam * A[a, a] + 1e-9
            ok = True
            for a in range(Q):
                if not np.isfinite(M[a, a]):
                    ok = False
            if not ok:
                break
            step = np.linalg.solve(M, -g)
            pn = p + step
            clamp1(pn, k, lo, hi, r_max[j])
            # the trial point's normal equations in the same pass as its SSE (most
            # steps are accepted)
            sn = normal(pn, k, rc[b], x[b], w[b], n, An, gn, J)
            if sn < sse:
                rel = (sse - sn) / max(sse, 1e-300)
                p = pn
                A, An = An, A
                g, gn = gn, g
                sse = sn
                lam = max(lam / 3.0, 1e-7)
                if rel < 1e-3:
                    break
            else:
                lam *= 4.0
                if lam > 1e6:
                    break
        P[j] = p
        sse_out[j] = sse


@njit(cache=True, fastmath=FASTMATH)
def normal(p, k, rc, x, w, n, A, g, J):  # pragma: no cover - numba
    """Normal equations ``A = J^T J``, ``g = J^T r`` and the SSE at ``p``.

    The Jacobian rows go to the work array ``J`` (``Q x n``, ``Q = 4 k + 2``, row ``Q``
    the residuals) first, then every product is one contiguous (vectorised) pass over
    the pixels."""
    Q = 4 * k + 2
    jv = np.empty(Q)
    miss = np.empty(3 * k)
    sse = 0.0
    for i in range(n):
        if w[i] <= 0:
            for a in range(Q + 1):
                J[a, i] = 0.0
            continue
        res = pixel(p, k, rc[i, 0], rc[i, 1], True, jv, miss) - x[i]
        sse += res * res
        for a in range(Q):
            J[a, i] = jv[a]
        J[Q, i] = res
    for a in range(Q):
        ja = J[a]
        s = 0.0
        for i in range(n):
            s += ja[i] * J[Q, i]
        g[a] = s
        for b in range(a + 1):
            jb = J[b]
            s = 0.0
            for i in range(n):
                s += ja[i] * jb[i]
            A[a, b] = s
            A[b, a] = s
    return sse


@njit(cache=True, fastmath=FASTMATH, inline="always")
def pixel(p, k, r, c, grad, jv, miss):  # pragma: no cover - numba
    """Model value at pixel (r, c); its gradient in ``jv`` when ``grad`` (``miss``: a
    work array of length ``3 k``: per disc ``1 - D``, distance, ``z``)."""
    a = p[4 * k]
    prod = 1.0
    for q in range(k):
        dr = r - p[4 * q]
        dc = c - p[4 * q + 1]
        d = math.sqrt(dr * dr + dc * dc + 1e-9)
        z = (p[4 * q + 2] - d) / p[4 * q + 3]
        m = 1.0 / (1.0 + math.exp(min(LOGISTIC * z, 50.0)))  # 1 - D(z)
        miss[q] = m
        miss[k + q] = d
        miss[2 * k + q] = z
        prod *= m
    t = 1.0 - prod
    if grad:
        for q in range(k):
            d = miss[k + q]
            z = miss[2 * k + q]
            blur = p[4 * q + 3]
            others = 1.0
            for j in range(k):
                if j != q:
                    others *= miss[j]
            # dD/dz = s D (1 - D)
            g = a * others * LOGISTIC * miss[q] * (1.0 - miss[q]) / blur
            jv[4 * q] = g * (r - p[4 * q]) / d
            jv[4 * q + 1] = g * (c - p[4 * q + 1]) / d
            jv[4 * q + 2] = g
            jv[4 * q + 3] = -g * z
        jv[4 * k] = t
        jv[4 * k + 1] = 1.0
    return a * t + p[4 * k + 1]


@njit(cache=True)
def clamp1(p, k, lo, hi, r_max):  # pragma: no cover - numba
    for q in range(k):
        p[4 * q] = min(max(p[4 * q], lo[0]), hi[0])
        p[4 * q + 1] = min(max(p[4 * q + 1], lo[1]), hi[1])
        p[4 * q + 2] = min(max(p[4 * q + 2], 0.5), r_max)
        p[4 * q + 3] = min(max(p[4 * q + 3], MIN_BLUR_PX), MAX_BLUR_PX)


@njit(parallel=True, cache=True)
def residual_peak(rc, x, w, npx, rows, P, k, out):  # pragma: no cover - numba
    """For row ``j`` (patch ``rows[j]``): the pixel where the data most exceed the
    ``k``-disc model ``P[j]`` (``out[j]``: row, col)."""
    for j in prange(P.shape[0]):
        b = rows[j]
        jv = np.empty(1)
        miss = np.empty(3 * k)
        best = -np.inf
        for i in range(npx[b]):
            if w[b, i] > 0:
                res = x[b, i] - pixel(P[j], k, rc[b, i, 0], rc[b, i, 1], False, jv, miss)
                if res > best:
                    best = res
                    out[j, 0] = rc[b, i, 0]
                    out[j, 1] = rc[b, i, 1]


@njit(cache=True)
def gather_kernel(lab, sig, level, parent0, labels, bbox, view, pad, rc, x, w,
                  npx):  # pragma: no cover - numba
    """Fitted pixels of each unit ``labels[b]``: its own and the background within ``pad``
    px (Chebyshev) of it, inside its bounding box grown by ``pad`` (clipped to the view),
    written first in row ``b`` of ``rc`` (row, col), ``x`` (signal above the view's
    ``level``) and ``w`` (1), ``npx[b]`` of them; ``npx[b] = -1`` for a partial image
    (within one pixel of the view's edge or of an invalid pixel). ``parent0[L]``: the unit
    of label ``L`` (0 for the background)."""
    n_v, n_r, n_c = lab.shape
    P = rc.shape[1]
    for b in range(len(labels)):
        L = labels[b]
        i = L - 1
        b0, b1, b2, b3 = bbox[i, 0], bbox[i, 1], bbox[i, 2], bbox[i, 3]
        npx[b] = -1
        if b0 < 1 or b1 < 1 or b2 > n_r - 2 or b3 > n_c - 2:
            continue
        m = view[i]
        bad = False
        for r in range(b0, b2 + 1):
            for c in range(b1, b3 + 1):
                if parent0[lab[m, r, c]] == L:
                    for rr in range(r - 1, r + 2):
                        for cc in range(c - 1, c + 2):
                            v = sig[m, rr, cc]
                            if v != v:
                                bad = True
            if bad:
                break
        if bad:
            continue
        r0, c0 = max(b0 - pad, 0), max(b1 - pad, 0)
        r1, c1 = min(b2 + pad, n_r - 1), min(b3 + pad, n_c - 1)
        n = 0
        for r in range(r0, r1 + 1):
            for c in range(c0, c1 + 1):
                v = sig[m, r, c]
                if v != v:
                    continue
                owner = parent0[lab[m, r, c]]
                use = owner == L
                if owner == 0:
                    for rr in range(max(r - pad, b0), min(r + pad, b2) + 1):
                        for cc in range(max(c - pad, b1), min(c + pad, b3) + 1):
                            if parent0[lab[m, rr, cc]] == L:
                                use = True
                                break
                        if use:
                            break
                if use and n < P:
                    rc[b, n, 0] = r
                    rc[b, n, 1] = c
                    x[b, n] = v - level[m]
                    w[b, n] = 1.0
                    n += 1
        npx[b] = n
