"""Compiled kernel of the object-space focal stack (:mod:`plenoptrack.calibration.stack`)."""

from __future__ import annotations

import numpy as np
from numba import njit, prange

from plenoptrack.lightfield.refocus import bilinear_acc

__all__ = ["BLOCK_ROWS", "object_plane_kernel"]

#: Output rows per work item: their reads of a view stay in the cache.
BLOCK_ROWS = 16


@njit(parallel=True, cache=True, error_model="numpy", fastmath={"contract", "arcp"})
def object_plane_kernel(images, weights, node_col, node_row, node_px, min_den,
                        out):  # pragma: no cover - numba
    """One refocused object-space plane.

    images (V, R, C) float32 views; weights (V,) aperture weights; node_col / node_row
    (V, NR, NC) fractional view pixel (column, row) at which view ``m`` sees the object
    point of node ``(i, j)``, the output pixel ``(i node_px, j node_px)`` (clipped to the
    last row / column); positions between nodes are bilinear in the node lattice. ``out``
    (n_rows, n_cols): the weighted mean of the valid bilinear view samples (a read with
    invalid (NaN) samples: its valid ones, by their bilinear weights), NaN where their
    weight is below ``min_den``.

    Work: per block of :data:`BLOCK_ROWS` output rows, view by view (a view's rows stay in
    the cache), row by row, one node interval (``node_px`` output pixels) at a time: the
    read positions are linear along it (stepped), so when both its ends read inside the
    view every pixel of it does and the per-pixel bounds check is skipped; the four
    samples of a read are indexed without the wrap-around of negative indices. Compiled
    with fused multiply-adds (``fastmath`` contract and reciprocal division only, not the
    NaN-free assumptions: invalid samples are detected by ``v == v``).
    """
    n_v = images.shape[0]
    n_nr, n_nc = node_col.shape[1], node_col.shape[2]
    n_r, n_c = out.shape
    n_h, n_w = images.shape[1], images.shape[2]
    h_2 = n_h - 2
    w_2 = n_w - 2
    h_1 = h_2 + 1.0
    w_1 = w_2 + 1.0
    npx = int(node_px)
    flat = images.reshape(n_v, n_h * n_w)
    u_w = np.uint64(n_w)
    u_1 = np.uint64(1)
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
            img = flat[m]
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
                num_r = num[r - r_lo]
                den_r = den[r - r_lo]
                for j in range(n_nc - 1):
                    c_lo = j * npx
                    if c_lo >= n_c:
                        break
                    # the last interval runs to the last column (its end node is on or
                    # past it)
                    c_hi = min(c_lo + npx, n_c) if j < n_nc - 2 else n_c
                    xa = xn[j]
                    ya = yn[j]
                    dx = (xn[j + 1] - xa) / node_px
                    dy = (yn[j + 1] - ya) / node_px
                    xe = xa + (c_hi - 1 - c_lo) * dx
                    ye = ya + (c_hi - 1 - c_lo) * dy
                    if (xa >= 0.0 and xa <= w_1 and ya >= 0.0 and ya <= h_1
                            and xe >= 0.0 and xe <= w_1 and ye >= 0.0 and ye <= h_1):
                        # inside (a rounding step past an end is clamped by min / int)
                        x = xa - dx
                        y = ya - dy
                        for c in range(c_lo, c_hi):
                            x += dx
                            y += dy
                            x0 = min(int(x), w_2)
                            y0 = min(int(y), h_2)
                            fx = x - x0
                            fy = y - y0
                            k = np.uint64(y0 * n_w + x0)
                            v00 = img[k]
                            v01 = img[k + u_1]
                            v10 = img[k + u_w]
                            v11 = img[k + u_w + u_1]
                            v = ((1.0 - fy) * ((1.0 - fx) * v00 + fx * v01)
                                 + fy * ((1.0 - fx) * v10 + fx * v11))
                            if v == v:  # all four samples valid (the common case)
                                num_r[c] += a * v
                                den_r[c] += a
                                continue
                            # some invalid: the valid ones by their bilinear weights
                            nn = 0.0
                            dd = 0.0
                            if v00 == v00:
                                ww = (1.0 - fx) * (1.0 - fy)
                                nn += ww * v00
                                dd += ww
                            if v01 == v01:
                                ww = fx * (1.0 - fy)
                                nn += ww * v01
                                dd += ww
                            if v10 == v10:
                                ww = (1.0 - fx) * fy
                                nn += ww * v10
                                dd += ww
                            if v11 == v11:
                                ww = fx * fy
                                nn += ww * v11
                                dd += ww
                            num_r[c] += a * nn
                            den_r[c] += a * dd
                    else:  # the interval crosses the view's border: read pixel by pixel
                        for c in range(c_lo, c_hi):
                            x = xa + (c - c_lo) * dx
                            y = ya + (c - c_lo) * dy
                            nn, dd = bilinear_acc(images, m, x, y, a)
                            num_r[c] += nn
                            den_r[c] += dd
        for r in range(r_lo, r_hi):
            q = r - r_lo
            for c in range(n_c):
                out[r, c] = (num[q, c] / den[q, c] if den[q, c] >= min_den and den[q, c] > 0.0
                             else np.nan)
