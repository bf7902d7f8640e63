"""Otsu's threshold, one implementation for every stage, without importing scikit-image.

Particle segmentation thresholds every view of every frame from a 256-bin histogram
(:func:`otsu_from_histogram`), dot detection the values of a view (:func:`otsu`), the
in-plane shape of particles every refocused patch (inside a compiled kernel). All three
are :func:`plenoptrack._shared._threshold_kernels.otsu_counts`, which computes what
``skimage.filters.threshold_otsu`` computes with the same arithmetic (float32 counts,
cumulative class weights and means, the between-class variance of each split), so the
thresholds are bit-identical; ``tests/test_shared.py`` checks it against scikit-image.

References
----------
.. [1] N. Otsu, "A threshold selection method from gray-level histograms", IEEE Trans.
   Systems, Man, and Cybernetics 9 (1979) 62-66.
"""

from __future__ import annotations

import numpy as np

from plenoptrack._shared import _threshold_kernels as kernels


def otsu_from_histogram(counts: np.ndarray, centres: np.ndarray) -> float:
    """Otsu's threshold of a histogram: the bin centre that maximises the between-class
    variance of the split below / above it.

    Parameters
    ----------
    counts : ndarray, shape (n_bins,)
        Counts per bin (empty bins at either end are ignored).
    centres : ndarray, shape (n_bins,)
        Bin centres, in the units of the thresholded values (float32 centres are
        computed in float32, as scikit-image does).

    Returns
    -------
    float
        The threshold (a bin centre): values above it are one class.

    Examples
    --------
    >>> import numpy as np
    >>> otsu_from_histogram(np.array([5, 9, 1, 0, 1, 8, 4]), np.arange(7.0))
    2.0
    """
    x = np.asarray(centres)
    x = x if x.dtype in (np.float32, np.float64) else x.astype(np.float64)
    return float(kernels.otsu_counts(np.ascontiguousarray(counts), np.ascontiguousarray(x)))


def otsu(values: np.ndarray, nbins: int = 256) -> float:
    """Otsu's threshold of floating-point values, as ``skimage.filters.threshold_otsu``.

    The values are binned into ``nbins`` equal bins between their minimum and maximum
    (``numpy.histogram``, bin centres half-way between the edges) and the histogram is
    thresholded by :func:`otsu_from_histogram`; values that are all equal give that value.

    Parameters
    ----------
    values : ndarray of float
        The values to split (any shape; NaN not allowed).
    nbins : int
        Number of histogram bins.

    Returns
    -------
    float
        The threshold: values above it are one class.

    Examples
    --------
    >>> import numpy as np
    >>> otsu(np.array([0.1, 0.2, 0.15, 0.9, 1.0, 0.95])) < 0.9
    True
    """
    v = np.asarray(values).reshape(-1)
    if np.all(v == v[0]):
        return float(v[0])
    counts, edges = np.histogram(v, bins=nbins, range=(v.min(), v.max()))
    return otsu_from_histogram(counts, (edges[:-1] + edges[1:]) / 2.0)
