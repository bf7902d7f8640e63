"""Compiled kernel of the dot detection (:mod:`plenoptrack.calibration.targets`)."""

from __future__ import annotations

import numpy as np
from numba import njit

__all__ = ["weighted_centroids"]


@njit(cache=True, nogil=True)  # nogil: the views of a card are searched on threads
def weighted_centroids(sig, lab, bbox, which, g, local, card_level):  # pragma: no cover
    """Contrast-weighted centroids of the regions ``which`` (0-based label indices).

    For region L the window is its bounding box padded by ``g + 4`` px; a two-pass
    chamfer gives every window pixel its cityblock distance d to the region. Pixels with
    d <= g that belong to no other region are the grown region; card pixels (no region,
    finite) with g + 1 < d <= g + 4 form the ring to which a plane is fitted by least
    squares (the local card level; ``card_level`` when the ring has < 8 pixels, its
    normal matrix is singular, or ``local`` is False). The plane is fitted about the
    box centre and solved by cofactors (the 3 x 3 normal equations, no allocation per
    region; ``tests/test_targets.py`` checks the kernel against NumPy's least squares
    and SciPy's cityblock distance transform).
    The region is partial (1) when a pixel within d <= g + 1 is not finite or lies
    beyond the image frame: what dilating the invalid pixels and the frame by g + 1
    cityblock steps flags (the window holds every pixel within g + 4 of the region, and
    the cityblock distance in it is exact).
    Returns (n, 5): row, col (px), peak contrast, total weight, partial (0 or 1).
    """
    rows, cols = sig.shape
    out = np.zeros((len(which), 5))
    big = 1 << 30
    pad = g + 4
    size = 1
    for n in range(len(which)):
        size = max(size, (bbox[which[n], 2] - bbox[which[n], 0] + 2 * pad)
                   * (bbox[which[n], 3] - bbox[which[n], 1] + 2 * pad))
    buf = np.empty(size, dtype=np.int64)  # the distances of one window at a time
    for n in range(len(which)):
        L = which[n] + 1
        b0, b1, b2, b3 = bbox[which[n], 0], bbox[which[n], 1], bbox[which[n], 2], bbox[which[n], 3]
        r0 = max(b0 - pad, 0)
        c0 = max(b1 - pad, 0)
        r1 = min(b2 + pad, rows)
        c1 = min(b3 + pad, cols)
        h, w = r1 - r0, c1 - c0
        d = buf[:h * w].reshape((h, w))
        for i in range(h):
            for j in range(w):
                d[i, j] = 0 if lab[r0 + i, c0 + j] == L else big
        for i in range(h):
            for j in range(w):
                if i > 0 and d[i - 1, j] + 1 < d[i, j]:
                    d[i, j] = d[i - 1, j] + 1
                if j > 0 and d[i, j - 1] + 1 < d[i, j]:
                    d[i, j] = d[i, j - 1] + 1
        for i in range(h - 1, -1, -1):
            for j in range(w - 1, -1, -1):
                if i < h - 1 and d[i + 1, j] + 1 < d[i, j]:
                    d[i, j] = d[i + 1, j] + 1
                if j < w - 1 and d[i, j + 1] + 1 < d[i, j]:
                    d[i, j] = d[i, j + 1] + 1
        partial = b0 <= g or b1 <= g or b2 - 1 >= rows - 1 - g or b3 - 1 >= cols - 1 - g
        # ring sums about the box centre (rc, cc)
        rc = 0.5 * (b0 + b2 - 1)
        cc = 0.5 * (b1 + b3 - 1)
        s0 = s1 = s2 = s11 = s12 = s22 = t0 = t1 = t2 = 0.0
        cnt = 0
        if local:  # the ring and the partial test in one pass over the window
            for i in range(h):
                y = r0 + i - rc
                for j in range(w):
                    v = sig[r0 + i, c0 + j]
                    dd = d[i, j]
                    if dd <= g + 1 and v != v:
                        partial = True
                    if g + 1 < dd <= g + 4 and lab[r0 + i, c0 + j] == 0 and v == v:
                        x = c0 + j - cc
                        s0 += 1.0
                        s1 += y
                        s2 += x
                        s11 += y * y
                        s12 += y * x
                        s22 += x * x
                        t0 += v
                        t1 += y * v
                        t2 += x * v
                        cnt += 1
        elif not partial:
            for i in range(h):
                for j in range(w):
                    v = sig[r0 + i, c0 + j]
                    if d[i, j] <= g + 1 and v != v:
                        partial = True
        k0, k1, k2 = card_level, 0.0, 0.0  # plane k0 + k1 (row - rc) + k2 (col - cc)
        if cnt >= 8:
            # [[s0, s1, s2], [s1, s11, s12], [s2, s12, s22]] k = (t0, t1, t2) by cofactors
            m00 = s11 * s22 - s12 * s12
            m01 = s2 * s12 - s1 * s22
            m02 = s1 * s12 - s2 * s11
            det = s0 * m00 + s1 * m01 + s2 * m02
            if abs(det) > 1e-9 * float(cnt) ** 3:
                m11 = s0 * s22 - s2 * s2
                m12 = s1 * s2 - s0 * s12
                m22 = s0 * s11 - s1 * s1
                k0 = (m00 * t0 + m01 * t1 + m02 * t2) / det
                k1 = (m01 * t0 + m11 * t1 + m12 * t2) / det
                k2 = (m02 * t0 + m12 * t1 + m22 * t2) / det
        tot = 0.0
        sr = 0.0
        sc = 0.0
        peak = 0.0
        # the grown region (d <= g) lies within the box padded by g
        for i in range(max(b0 - g, r0) - r0, min(b2 + g, r1) - r0):
            for j in range(max(b1 - g, c0) - c0, min(b3 + g, c1) - c0):
                lv = lab[r0 + i, c0 + j]
                v = sig[r0 + i, c0 + j]
                if d[i, j] <= g and (lv == 0 or lv == L) and v == v:
                    wt = v - (k0 + k1 * (r0 + i - rc) + k2 * (c0 + j - cc))
                    if wt > 0:
                        tot += wt
                        sr += wt * (r0 + i)
                        sc += wt * (c0 + j)
                        if wt > peak:
                            peak = wt
        if tot > 0:
            out[n, 0] = sr / tot
            out[n, 1] = sc / tot
        else:
            out[n, 0] = np.nan
            out[n, 1] = np.nan
        out[n, 2] = peak
        out[n, 3] = tot
        out[n, 4] = 1.0 if partial else 0.0
    return out
