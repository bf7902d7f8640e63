"""Compiled region helpers: 8-connected labelling, the union-find root lookup and the
second-moment axes.

:func:`find_root` serves every union-find of the package (connected-component labelling
and the distance-transform watershed of particle segmentation, the cluster merges of the
clustering); the root it returns does not depend on how far earlier lookups compressed
the paths, so any caller gets the same components.

:func:`principal_moments` and :func:`eccentricity` are written so that one text serves
both evaluations: compiled into kernels (scalars) and, through their ``py_func`` (see
:mod:`plenoptrack._shared.regions`), by NumPy on arrays or Python floats; they use only
``+ - * /``, ``**2``, ``np.sqrt`` and ``np.maximum``, whose results are the same in
either.
"""

from __future__ import annotations

import numpy as np
from numba import njit, prange

__all__ = ["eccentricity", "find_root", "label_kernel", "offset_labels", "principal_moments"]


@njit(cache=True)
def find_root(parent, x):  # pragma: no cover - numba
    """Root of ``x`` in the union-find forest ``parent`` (``parent[r] == r`` at a root),
    halving the path on the way (every visited node is pointed at its grandparent).

    Parameters
    ----------
    parent : ndarray of int
        Parent of each node, modified in place by the path halving (the roots, and so the
        components, stay as they are).
    x : int
        The node.

    Returns
    -------
    int
        The root of ``x``'s tree.
    """
    while parent[x] != x:
        parent[x] = parent[parent[x]]
        x = parent[x]
    return x


@njit(cache=True)
def principal_moments(mu_rr, mu_cc, mu_rc):  # pragma: no cover - numba
    """Eigenvalues of a region's inertia tensor from its central second moments.

    Parameters
    ----------
    mu_rr, mu_cc, mu_rc : float or ndarray
        Central second moments divided by the area (``mean(dr^2)``, ``mean(dc^2)``,
        ``mean(dr dc)`` of the pixel coordinates about the centroid), px^2.

    Returns
    -------
    l1, l2 : float or ndarray
        The larger and the smaller eigenvalue (``l2`` at least 0), px^2; the axes of the
        ellipse with the same second moments are ``4 sqrt(l1)`` and ``4 sqrt(l2)`` long,
        the definitions of ``skimage.measure.regionprops``.
    """
    tr = 0.5 * (mu_rr + mu_cc)
    disc = np.sqrt(0.25 * (mu_rr - mu_cc) ** 2 + mu_rc * mu_rc)
    return tr + disc, np.maximum(tr - disc, 0.0)


@njit(cache=True)
def eccentricity(l1, l2):  # pragma: no cover - numba
    """Eccentricity ``sqrt(1 - l2 / l1)`` of the ellipse with the principal moments
    ``l1 >= l2 >= 0`` (:func:`principal_moments`); 0 where ``l1`` is 0 (a single pixel),
    as ``skimage.measure.regionprops``.

    Parameters
    ----------
    l1, l2 : float or ndarray
        Principal moments, px^2.

    Returns
    -------
    float or ndarray
        0 for a circle, towards 1 for a line.
    """
    # ``l1 > 0`` multiplies rather than selects, so that arrays and scalars take the
    # same expression; where l1 is 0 the denominator is 1 (and l2 is 0)
    return (l1 > 0) * np.sqrt(1.0 - l2 / (l1 + (l1 <= 0)))


@njit(parallel=True, cache=True)
def label_kernel(sig, thr, lab, counts):  # pragma: no cover - numba
    """8-connected components of ``sig > thr[m]`` in each view (NaN is background).

    Union-find over a raster scan; labels are numbered per view in the raster order of
    each component's first pixel (as ``scipy.ndimage.label``), ``counts[m]`` of them."""
    n_v, n_r, n_c = sig.shape
    for m in prange(n_v):
        t = thr[m]
        parent = np.empty(n_r * ((n_c + 1) // 2) + 2, dtype=np.int32)
        nxt = 1
        parent[0] = 0
        for r in range(n_r):
            for c in range(n_c):
                if not sig[m, r, c] > t:
                    lab[m, r, c] = 0
                    continue
                best = 0
                for dr, dc in ((0, -1), (-1, -1), (-1, 0), (-1, 1)):
                    rr = r + dr
                    cc = c + dc
                    if rr < 0 or cc < 0 or cc >= n_c:
                        continue
                    q = lab[m, rr, cc]
                    if q == 0:
                        continue
                    q = find_root(parent, q)
                    if best == 0:
                        best = q
                    elif q != best:
                        if q < best:
                            parent[best] = q
                            best = q
                        else:
                            parent[q] = best
                if best == 0:
                    parent[nxt] = nxt
                    best = nxt
                    nxt += 1
                lab[m, r, c] = best
        final = np.zeros(nxt, dtype=np.int32)
        k = 0
        for i in range(1, nxt):
            root = find_root(parent, i)
            if root == i:
                k += 1
                final[i] = k
            else:
                final[i] = final[root]
        for r in range(n_r):
            for c in range(n_c):
                q = lab[m, r, c]
                if q != 0:
                    lab[m, r, c] = final[q]
        counts[m] = k


@njit(cache=True)
def offset_labels(lab, offsets):  # pragma: no cover - numba
    """``lab[m] += offsets[m]`` where ``lab[m] != 0``, in place. Serial: one cheap pass
    over the labels, which threads would not shorten by what they add to the compile
    time."""
    n_v, n_r, n_c = lab.shape
    for m in range(n_v):
        o = offsets[m]
        for r in range(n_r):
            for c in range(n_c):
                if lab[m, r, c] != 0:
                    lab[m, r, c] += o
