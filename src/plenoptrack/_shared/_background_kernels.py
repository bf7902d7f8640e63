"""Compiled NaN-aware box mean (summed-area tables), shared by dot detection and particle
segmentation through :mod:`plenoptrack._shared.background`."""

from __future__ import annotations

import numpy as np
from numba import njit, prange

__all__ = ["flatten_kernel", "flatten_view"]


@njit(parallel=True, cache=True)
def flatten_kernel(img, window, out):  # pragma: no cover - numba
    """out = img - (NaN-aware box mean of side ``window``); NaN where img is NaN.

    The window of pixel i spans ``[i - window // 2, i - window // 2 + window - 1]`` (the
    placement of ``scipy.ndimage.uniform_filter``), clipped to the view."""
    n_v, n_r, n_c = img.shape
    h0 = window // 2
    # the tables are allocated once per group of views (views m, m + n_grp, ...), not
    # per view: fresh pages for two 5 MB tables per view cost as much as filling them
    n_grp = min(n_v, 8)
    for grp in prange(n_grp):
        s = np.empty((n_r + 1, n_c + 1))
        k = np.empty((n_r + 1, n_c + 1), dtype=np.int32)  # counts: exact in either type
        s[0, :] = 0.0
        k[0, :] = 0
        s[:, 0] = 0.0
        k[:, 0] = 0
        for m in range(grp, n_v, n_grp):
            flatten_view(img, m, window, h0, s, k, out)


@njit(cache=True)
def flatten_view(img, m, window, h0, s, k, out):  # pragma: no cover - numba
    """View ``m`` of :func:`flatten_kernel` with the summed-area tables ``s`` (values)
    and ``k`` (valid counts), whose first row and column are zero."""
    n_v, n_r, n_c = img.shape
    for r in range(n_r):
        rs = 0.0
        rk = 0
        for c in range(n_c):
            x = img[m, r, c]
            if x == x:
                rs += x
                rk += 1
            s[r + 1, c + 1] = s[r, c + 1] + rs
            k[r + 1, c + 1] = k[r, c + 1] + rk
    for r in range(n_r):
        r0 = max(r - h0, 0)
        r1 = min(r - h0 + window, n_r)
        for c in range(n_c):
            x = img[m, r, c]
            if x != x:
                out[m, r, c] = np.nan
                continue
            c0 = max(c - h0, 0)
            c1 = min(c - h0 + window, n_c)
            cnt = k[r1, c1] - k[r0, c1] - k[r1, c0] + k[r0, c0]
            tot = s[r1, c1] - s[r0, c1] - s[r1, c0] + s[r0, c0]
            out[m, r, c] = x - tot / np.float64(cnt)
