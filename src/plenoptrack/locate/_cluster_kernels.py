"""Compiled k-means of the clustering, step for step as scikit-learn's single-threaded run.

:func:`lloyd` repeats the dense float64 path of scikit-learn's ``_kmeans_single_lloyd``
(scikit-learn 1.3 - 1.9, ``sklearn/cluster/_kmeans.py`` and ``_k_means_lloyd.pyx``,
``_k_means_common.pyx``) with unit sample weights and one thread, so that
:func:`plenoptrack.locate.cluster.cluster_particle_images` gets the labels of
``KMeans(init=centres, n_init=1, algorithm="lloyd")`` without importing scikit-learn
(whose import is slow enough to matter at every command-line call). The steps:

1. E-step: every point goes to the centre of least ``|c|^2 - 2 x.c`` (the form of its
   chunked GEMM, with the dot product accumulated by fused multiply-adds as OpenBLAS's
   kernels accumulate it; the first of equal values wins); M-step: the new centres are the
   sums of their points in point order.
2. Centres left without points are moved to the points farthest from their centres,
   chosen with NumPy's ``argpartition`` as it does (done here in Python:
   :func:`_relocate_empty`), then every centre is divided by its weight (multiplied by
   the reciprocal) and a centre still empty takes the largest cluster's centre.
3. Convergence: labels unchanged since the last iteration (strict convergence), or the
   squared centre shifts, summed as NumPy sums (pairwise, :func:`pairwise_sum`), at most
   ``tol`` (scikit-learn's ``tol`` after its scaling by the mean variance of the data),
   or ``max_iter`` iterations; without strict convergence a last E-step makes the
   labels match the centres.

The rounding is the same as scikit-learn's where its BLAS accumulates the dot products
with fused multiply-adds (OpenBLAS on x86-64 with AVX2 / AVX-512 and on ARM64); with a
BLAS that does not, the labels can differ between centres equidistant from a point to the
last bit. ``tests/test_cluster.py`` checks labels and inertia against scikit-learn's
public ``KMeans`` on the clustering inputs of the test scenes and on runs that empty
centres.

The other kernels of the clustering: the greedy k-means++ seeding of scikit-learn's
``_kmeans_plusplus`` (:func:`kmeanspp_kernel`, driven by
:func:`plenoptrack.locate.cluster.cluster_particle_images` with its random draws) and the
trimming of clusters to a core smaller than the size threshold (:func:`trim_clusters`).
"""

from __future__ import annotations

import math

import numpy as np
from numba import njit, types
from numba.extending import intrinsic

__all__ = ["block_sum", "e_step", "kmeanspp_kernel", "lloyd", "lloyd_kernel", "pairwise_sum",
           "sq_dist", "trim_clusters"]

_DONE = 0
_RELOCATE = 1


# ----------------------------------------------------------------------------- Lloyd


def lloyd(X: np.ndarray, centers_init: np.ndarray, max_iter: int,
          tol: float) -> tuple[np.ndarray, float, np.ndarray, int]:
    """One run of Lloyd's k-means from given centres (scikit-learn's single-threaded
    ``_kmeans_single_lloyd`` with unit weights, dense float64).

    Parameters
    ----------
    X : ndarray, shape (n, d)
        Points (any unit; the caller centres them as ``KMeans.fit`` does).
    centers_init : ndarray, shape (k, d)
        Initial centres, same unit as ``X``; not modified.
    max_iter : int
        Most iterations (>= 1).
    tol : float
        Bound on the summed squared centre shift of an iteration that ends the run, in
        the squared unit of ``X`` (scikit-learn: ``tol`` times the mean of the
        per-coordinate variances of the data).

    Returns
    -------
    labels : ndarray of int64, shape (n,)
        Centre of each point.
    inertia : float
        Sum of squared distances of the points to their centres, squared unit of ``X``.
    centers : ndarray, shape (k, d)
        Final centres.
    n_iter : int
        Iterations run.
    """
    X = np.ascontiguousarray(X, dtype=np.float64)
    centers = np.array(centers_init, dtype=np.float64, order="C")
    n = X.shape[0]
    k = centers.shape[0]
    centers_new = np.zeros_like(centers)
    weight = np.zeros(k)
    labels = np.full(n, -1, dtype=np.int64)
    labels_old = labels.copy()
    shift = np.zeros(k)
    start, resume = 0, False
    while True:
        status, it, inertia = lloyd_kernel(X, centers, centers_new, weight, labels,
                                            labels_old, shift, start, int(max_iter),
                                            float(tol), resume)
        if status == _DONE:
            return labels, float(inertia), centers, int(it)
        _relocate_empty(X, centers, centers_new, weight, labels)
        start, resume = it, True


@njit(cache=True)
def lloyd_kernel(X, centers, centers_new, weight, labels, labels_old, shift, start,
                  max_iter, tol, resume):  # pragma: no cover - numba
    """Lloyd iterations ``start ..`` (see :func:`lloyd`); ``resume``: iteration ``start``
    continues after the relocation of empty centres.

    Returns ``(status, n_iter, inertia)``: status ``_RELOCATE`` (1) when iteration
    ``n_iter`` left a centre without points (the caller relocates and resumes), else
    ``_DONE`` (0) with the number of iterations run and the inertia."""
    n, d = X.shape
    k = centers.shape[0]
    strict = False
    broke = False
    sq = np.empty(k)
    i = start
    while i < max_iter:
        if not resume:
            e_step(X, centers, centers_new, weight, labels, True)
            for j in range(k):
                if weight[j] == 0.0:
                    return _RELOCATE, i, 0.0
        resume = False
        # _average_centers: multiply by the reciprocal weight; an empty centre takes
        # the (possibly not yet averaged) centre of the largest cluster, as sklearn's
        big = 0
        for j in range(1, k):
            if weight[j] > weight[big]:
                big = j
        for j in range(k):
            if weight[j] > 0:
                alpha = 1.0 / weight[j]
                for f in range(d):
                    centers_new[j, f] *= alpha
            else:
                for f in range(d):
                    centers_new[j, f] = centers_new[big, f]
        # _center_shift, then centres <- new centres (sklearn swaps the buffers)
        for j in range(k):
            s = 0.0
            for f in range(d):
                s += (centers_new[j, f] - centers[j, f]) * (centers_new[j, f] - centers[j, f])
            shift[j] = math.sqrt(s)
            for f in range(d):
                centers[j, f] = centers_new[j, f]
        same = True
        for q in range(n):
            if labels[q] != labels_old[q]:
                same = False
                break
        if same:
            strict = True
            broke = True
            break
        for j in range(k):
            sq[j] = shift[j] * shift[j]
        if pairwise_sum(sq) <= tol:
            broke = True
            break
        for q in range(n):
            labels_old[q] = labels[q]
        i += 1
    n_iter = i + 1 if broke else max_iter
    if not strict:
        e_step(X, centers, centers_new, weight, labels, False)
    inertia = 0.0
    for q in range(n):
        s = 0.0
        for f in range(d):
            s += (X[q, f] - centers[labels[q], f]) * (X[q, f] - centers[labels[q], f])
        inertia += s
    return _DONE, n_iter, inertia


@njit(cache=True)
def e_step(X, centers, centers_new, weight, labels, update):  # pragma: no cover - numba
    """Nearest centre of every point (``labels``) and, if ``update``, the sums of the
    points of each centre (``centers_new``) and their counts (``weight``)."""
    n, d = X.shape
    k = centers.shape[0]
    cc = np.empty(k)
    for j in range(k):
        s = 0.0
        for f in range(d):
            s += centers[j, f] * centers[j, f]
        cc[j] = s
    if update:
        for j in range(k):
            weight[j] = 0.0
            for f in range(d):
                centers_new[j, f] = 0.0
    for i in range(n):
        best = 0
        best_d = 0.0
        for j in range(k):
            dot = X[i, 0] * centers[j, 0]
            for f in range(1, d):
                dot = _fma(X[i, f], centers[j, f], dot)
            dist = cc[j] + -2.0 * dot
            if j == 0 or dist < best_d:
                best_d = dist
                best = j
        labels[i] = best
        if update:
            weight[best] += 1.0
            for f in range(d):
                centers_new[best, f] += X[i, f]


def _relocate_empty(X: np.ndarray, centers_old: np.ndarray, centers_new: np.ndarray,
                    weight: np.ndarray, labels: np.ndarray) -> None:
    """scikit-learn's ``_relocate_empty_clusters_dense`` (unit weights): each empty centre
    gets one of the points farthest from their centres, in the order NumPy's
    ``argpartition`` gives them; in place."""
    empty = np.where(np.equal(weight, 0))[0]
    n_empty = empty.shape[0]
    if n_empty == 0:
        return
    distances = ((X - centers_old[labels]) ** 2).sum(axis=1)
    far = np.argpartition(distances, -n_empty)[:-n_empty - 1:-1]
    if np.max(distances) == 0:
        return
    for new, fi in zip(empty.tolist(), far.tolist(), strict=True):
        old = labels[fi]
        centers_new[old] -= X[fi]
        centers_new[new] = X[fi]
        weight[new] = 1.0
        weight[old] -= 1.0


@njit(cache=True)
def pairwise_sum(a):  # pragma: no cover - numba
    """``a.sum()`` of a contiguous float64 array in the order of NumPy's pairwise
    summation: blocks of at most 128 values (:func:`block_sum`), halves split at a
    multiple of 8 and summed left + right. Evaluated with an explicit stack (a recursive
    kernel loaded from numba's cache crashes)."""
    n = len(a)
    if n <= 128:
        return block_sum(a, 0, n)
    cap = 256
    t_lo = np.empty(cap, dtype=np.int64)  # tasks: (lo, n, combine?)
    t_n = np.empty(cap, dtype=np.int64)
    t_comb = np.empty(cap, dtype=np.bool_)
    vals = np.empty(cap)
    nt = 1
    nv = 0
    t_lo[0] = 0
    t_n[0] = n
    t_comb[0] = False
    while nt > 0:
        nt -= 1
        lo = t_lo[nt]
        m = t_n[nt]
        if t_comb[nt]:
            nv -= 1
            vals[nv - 1] = vals[nv - 1] + vals[nv]
        elif m <= 128:
            vals[nv] = block_sum(a, lo, m)
            nv += 1
        else:
            m2 = m // 2
            m2 -= m2 % 8
            t_lo[nt], t_n[nt], t_comb[nt] = 0, 0, True
            t_lo[nt + 1], t_n[nt + 1], t_comb[nt + 1] = lo + m2, m - m2, False
            t_lo[nt + 2], t_n[nt + 2], t_comb[nt + 2] = lo, m2, False
            nt += 3
    return vals[0]


@njit(cache=True)
def block_sum(a, lo, n):  # pragma: no cover - numba
    """``a[lo:lo + n].sum()`` for ``n <= 128`` in the order of NumPy's pairwise summation
    (sequential below 8 values, else eight partial sums)."""
    if n < 8:
        res = 0.0
        for i in range(lo, lo + n):
            res += a[i]
        return res
    r = np.empty(8)
    for j in range(8):
        r[j] = a[lo + j]
    i = 8
    stop = n - n % 8
    while i < stop:
        for j in range(8):
            r[j] += a[lo + i + j]
        i += 8
    res = ((r[0] + r[1]) + (r[2] + r[3])) + ((r[4] + r[5]) + (r[6] + r[7]))
    while i < n:
        res += a[lo + i]
        i += 1
    return res


@intrinsic
def _fma(typingctx, a, b, c):  # pragma: no cover - numba
    """``a * b + c`` rounded once (LLVM's ``fma``: the FMA instruction where the CPU has
    one, else the C library's correctly rounded ``fma``)."""
    sig = types.float64(types.float64, types.float64, types.float64)

    def codegen(context, builder, signature, args):
        return builder.fma(*args)

    return sig, codegen


# ----------------------------------------------------------------------------- k-means++


@njit(cache=True)
def kmeanspp_kernel(X, xx, first, u, k):  # pragma: no cover - numba
    """Indices into ``X`` (n, d) of the ``k`` seeds of scikit-learn's greedy k-means++
    (its ``_kmeans_plusplus``: each centre the best of ``u.shape[1]`` candidates).

    ``xx``: the squared norms of the rows of ``X``; ``first``: the index of the first
    centre; ``u[c - 1]``: the uniform draws that choose the candidates for centre ``c``
    (the caller draws them from scikit-learn's ``RandomState`` sequence)."""
    n = X.shape[0]
    trials = u.shape[1]
    idx = np.empty(k, dtype=np.int64)
    idx[0] = first
    closest = np.empty(n)
    cap = np.empty(n)
    for i in range(n):
        cap[i] = np.inf
    pot = sq_dist(X, xx, first, cap, closest)
    cum = np.empty(n)
    dist = np.empty((trials, n))
    cand = np.empty(trials, dtype=np.int64)
    for c in range(1, k):
        s = 0.0
        for i in range(n):
            s += closest[i]
            cum[i] = s
        for t in range(trials):
            # np.searchsorted(cum, v) (side "left"): the first i with cum[i] >= v
            v = u[c - 1, t] * pot
            lo, hi = 0, n
            while lo < hi:
                mid = (lo + hi) // 2
                if cum[mid] < v:
                    lo = mid + 1
                else:
                    hi = mid
            cand[t] = min(lo, n - 1)
        best = 0
        best_pot = np.inf
        for t in range(trials):
            cp = sq_dist(X, xx, cand[t], closest, dist[t])
            if cp < best_pot:
                best_pot = cp
                best = t
        pot = best_pot
        for i in range(n):
            closest[i] = dist[best, i]
        idx[c] = cand[best]
    return idx


@njit(cache=True)
def sq_dist(X, xx, q, cap, out):  # pragma: no cover - numba
    """``out[i] = min(max(|X_i - X_q|^2, 0), cap[i])`` as scikit-learn's
    ``euclidean_distances`` forms it (``-2 x.y + |y|^2 + |x|^2``); returns its sum."""
    n, dim = X.shape
    cq = 0.0
    for j in range(dim):
        cq += X[q, j] * X[q, j]
    tot = 0.0
    for i in range(n):
        dot = 0.0
        for j in range(dim):
            dot += X[q, j] * X[i, j]
        v = max(-2.0 * dot + cq + xx[i], 0.0)
        v = min(v, cap[i])
        out[i] = v
        tot += v
    return tot


# ----------------------------------------------------------------------------- trimming


@njit(cache=True)
def trim_clusters(x, y, order, starts, limit, max_trim):  # pragma: no cover - numba
    """Largest core of each cluster smaller than ``limit``, trimming at most ``max_trim``
    (a fraction) of its members, farthest from the cluster median first.

    Reorders ``order[starts[j]:starts[j + 1]]`` by distance from the median and returns
    the core size ``n_keep[j]`` (0 when no admissible core exists) and the full size
    (largest pairwise distance) of each cluster."""
    nk = len(starts) - 1
    keep = np.zeros(nk, dtype=np.int64)
    full = np.zeros(nk)
    lim2 = limit * limit
    for j in range(nk):
        a, b = starts[j], starts[j + 1]
        m = b - a
        if m == 0:
            continue
        idx = order[a:b].copy()
        mx = np.median(x[idx])
        my = np.median(y[idx])
        d = (x[idx] - mx) ** 2 + (y[idx] - my) ** 2
        srt = np.argsort(d, kind="mergesort")
        idx = idx[srt]
        order[a:b] = idx
        best = 0.0
        n_ok = 0
        for p in range(m):
            ip = idx[p]
            for q in range(p):
                iq = idx[q]
                dd = (x[ip] - x[iq]) ** 2 + (y[ip] - y[iq]) ** 2
                if dd > best:
                    best = dd
            if best < lim2:
                n_ok = p + 1
        full[j] = math.sqrt(best)
        keep[j] = n_ok if n_ok >= m - int(max_trim * m) else 0
    return keep, full
