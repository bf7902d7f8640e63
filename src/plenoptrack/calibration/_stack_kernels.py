"""Compiled kernel of the object-space focal stack (:mod:`plenoptrack.calibration.stack`)."""

from __future__ import annotations

import numpy as np
from numba import njit, prange

from plenoptrack.lightfield.refocus import bilinear_acc

__all__ = ["BLOCK_ROWS", "object_plane_kernel"]

#: Output rows per work item: their reads of a view stay in the cache.
BLOCK_ROWS = 16


@njit(parallel=True, cache=True, error_model="numpy")
def object_plane_kernel(images, weights, node_col, node_row, node_px, min_den,
                        out):  # pragma: no cover - numba
    """One refocused object-space plane.

    images (V, R, C) float32 views; weights (V,) aperture weights; node_col / node_row
    (V, NR, NC) fractional view pixel (column, row) at which view ``m`` sees the object
    point of node ``(i, j)``, the output pixel ``(i node_px, j node_px)`` (clipped to the
    last row / column); positions between nodes are bilinear in the node lattice. ``out``
    (n_rows, n_cols): the weighted mean of the valid bilinear view samples, NaN where
    their weight is below ``min_den``.
    """
    n_v = images.shape[0]
    n_nr, n_nc = node_col.shape[1], node_col.shape[2]
    n_r, n_c = out.shape
    h_2 = images.shape[1] - 2
    w_2 = images.shape[2] - 2
    h_1 = h_2 + 1.0
    w_1 = w_2 + 1.0
    # the node interval of every column, once
    col_j0 = np.empty(n_c, dtype=np.int64)
    col_f = np.empty(n_c)
    for c in range(n_c):
        gc = c / node_px
        col_j0[c] = min(int(gc), n_nc - 2)
        col_f[c] = gc - col_j0[c]
    n_blk = (n_r + BLOCK_ROWS - 1) // BLOCK_ROWS
    for b in prange(n_blk):
        r_lo = b * BLOCK_ROWS
        r_hi = min(r_lo + BLOCK_ROWS, n_r)
        num = np.zeros((r_hi - r_lo, n_c))
        den = np.zeros((r_hi - r_lo, n_c))
        xn = np.empty(n_nc)
        yn = np.empty(n_nc)
        for m in range(n_v):
            a = weights[m]
            if a == 0.0:
                continue
            img = images[m]
            for r in range(r_lo, r_hi):
                gr = r / node_px
                i0 = min(int(gr), n_nr - 2)
                fr = gr - i0
                # the node row of this output row, then linear along it: view m's read
                # positions move smoothly along the row, and the block's rows read the
                # same few rows of view m, which stay in the cache
                for j in range(n_nc):
                    xn[j] = (1.0 - fr) * node_col[m, i0, j] + fr * node_col[m, i0 + 1, j]
                    yn[j] = (1.0 - fr) * node_row[m, i0, j] + fr * node_row[m, i0 + 1, j]
                q = r - r_lo
                for c in range(n_c):
                    j0 = col_j0[c]
                    fc = col_f[c]
                    x = (1.0 - fc) * xn[j0] + fc * xn[j0 + 1]
                    y = (1.0 - fc) * yn[j0] + fc * yn[j0 + 1]
                    if not (x >= 0.0 and x <= w_1 and y >= 0.0 and y <= h_1):
                        continue
                    x0 = min(int(x), w_2)
                    y0 = min(int(y), h_2)
                    fx = x - x0
                    fy = y - y0
                    v = ((1.0 - fy) * ((1.0 - fx) * img[y0, x0] + fx * img[y0, x0 + 1])
                         + fy * ((1.0 - fx) * img[y0 + 1, x0] + fx * img[y0 + 1, x0 + 1]))
                    if v == v:  # all four samples valid (the common case)
                        num[q, c] += a * v
                        den[q, c] += a
                    else:  # some invalid (or a zero-weight NaN): the careful read
                        nn, dd = bilinear_acc(images, m, x, y, a)
                        num[q, c] += nn
                        den[q, c] += dd
        for r in range(r_lo, r_hi):
            q = r - r_lo
            for c in range(n_c):
                out[r, c] = (num[q, c] / den[q, c] if den[q, c] >= min_den and den[q, c] > 0.0
                             else np.nan)
