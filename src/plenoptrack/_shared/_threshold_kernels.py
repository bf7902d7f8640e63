"""Compiled Otsu threshold, the one implementation of :mod:`plenoptrack._shared.threshold`.

:func:`otsu_counts` thresholds a histogram with the arithmetic of
``skimage.filters.threshold_otsu`` (float32 class weights, float64 class means, the
between-class variance of each split, the first maximum); :func:`otsu_values` bins values
first as ``numpy.histogram(values, 256, range=(min, max))`` does (equal bins whose edges
are ``numpy.linspace(min, max, 257)``, a value on an inner edge in the bin above it, the
maximum in the last bin). Both run inside other kernels (the in-plane shape of particles)
and from NumPy code (segmentation, dot detection); ``tests/test_shared.py`` checks them
against scikit-image bit for bit.
"""

from __future__ import annotations

import numpy as np
from numba import njit

__all__ = ["histogram_256", "otsu_counts", "otsu_values"]

N_BINS = 256


@njit(cache=True)
def otsu_counts(counts, centres):  # pragma: no cover - numba
    """Otsu's threshold of a histogram: the bin centre that maximises the between-class
    variance of the split below / above it (empty bins at either end ignored).

    Parameters
    ----------
    counts : ndarray, shape (n_bins,)
        Counts per bin (integers, or floats holding integers).
    centres : ndarray of float64 or float32, shape (n_bins,)
        Bin centres; float32 centres give float32 class means, as NumPy would.

    Returns
    -------
    float
        The threshold (a bin centre).
    """
    n = counts.shape[0]
    lo = 0
    while lo < n and counts[lo] == 0:
        lo += 1
    hi = n
    while hi > lo and counts[hi - 1] == 0:
        hi -= 1
    m = hi - lo
    w_lo = np.empty(m, dtype=np.float32)
    w_hi = np.empty(m, dtype=np.float32)
    m_lo = np.empty(m, dtype=centres.dtype)
    m_hi = np.empty(m, dtype=centres.dtype)
    zero = centres[lo] - centres[lo]  # 0 in the centres' type
    acc_w = np.float32(0.0)
    acc_s = zero
    for i in range(m):
        c = np.float32(counts[lo + i])
        acc_w += c
        acc_s += c * centres[lo + i]
        w_lo[i] = acc_w
        m_lo[i] = acc_s / acc_w
    acc_w = np.float32(0.0)
    acc_s = zero
    for i in range(m - 1, -1, -1):
        c = np.float32(counts[lo + i])
        acc_w += c
        acc_s += c * centres[lo + i]
        w_hi[i] = acc_w
        m_hi[i] = acc_s / acc_w
    best = -np.inf
    idx = 0
    for i in range(m - 1):
        d = m_lo[i] - m_hi[i + 1]
        between = (w_lo[i] * w_hi[i + 1]) * (d * d)
        if between > best:
            best = between
            idx = i
    return centres[lo + idx]


@njit(cache=True)
def histogram_256(vals, counts, centres):  # pragma: no cover - numba
    """``counts, edges = numpy.histogram(vals, 256, range=(vals.min(), vals.max()))`` and
    ``centres = (edges[:-1] + edges[1:]) / 2`` (``vals`` finite, not all equal), into
    ``counts`` (int64) and ``centres`` (float64)."""
    first = vals.min()
    last = vals.max()
    step = (last - first) / N_BINS
    edges = np.empty(N_BINS + 1)
    for i in range(N_BINS + 1):
        edges[i] = i * step + first
    edges[N_BINS] = last
    norm = N_BINS / (last - first)
    counts[:] = 0
    for v in vals:
        k = int((v - first) * norm)
        if k == N_BINS:
            k -= 1
        if v < edges[k]:
            k -= 1
        elif v >= edges[k + 1] and k != N_BINS - 1:
            k += 1
        counts[k] += 1
    for i in range(N_BINS):
        centres[i] = (edges[i] + edges[i + 1]) / 2.0


@njit(cache=True)
def otsu_values(vals):  # pragma: no cover - numba
    """``skimage.filters.threshold_otsu(vals)`` of a 1-D float64 array (finite values):
    the value itself when all are equal, else :func:`otsu_counts` of
    :func:`histogram_256`."""
    v0 = vals[0]
    same = True
    for v in vals:
        if v != v0:
            same = False
            break
    if same:
        return v0
    counts = np.empty(N_BINS, dtype=np.int64)
    centres = np.empty(N_BINS)
    histogram_256(vals, counts, centres)
    return otsu_counts(counts, centres)
