"""Compiled kernel of the dot detection (:mod:`plenoptrack.calibration.targets`)."""

from __future__ import annotations

import numpy as np
from numba import njit

__all__ = ["weighted_centroids"]


@njit(cache=True)
def weighted_centroids(sig, lab, bbox, which, g, local, card_level):  # pragma: no cover
    """Contrast-weighted centroids of the regions ``which`` (0-based label indices).

    For region L the window is its bounding box padded by ``g + 4`` px; a two-pass
    chamfer gives every window pixel its cityblock distance d to the region. Pixels with
    d <= g that belong to no other region are the grown region; card pixels (no region,
    finite) with g + 1 < d <= g + 4 form the ring to which a plane is fitted (the local
    card level; ``card_level`` when the ring has < 8 pixels or ``local`` is False).
    Returns (n, 4): row, col, peak contrast, total weight.
    """
    rows, cols = sig.shape
    out = np.zeros((len(which), 4))
    big = 1 << 30
    for n in range(len(which)):
        L = which[n] + 1
        pad = g + 4
        r0 = max(bbox[which[n], 0] - pad, 0)
        c0 = max(bbox[which[n], 1] - pad, 0)
        r1 = min(bbox[which[n], 2] + pad, rows)
        c1 = min(bbox[which[n], 3] + pad, cols)
        h, w = r1 - r0, c1 - c0
        d = np.empty((h, w), dtype=np.int64)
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
        a = np.zeros((3, 3))
        bv = np.zeros(3)
        cnt = 0
        if local:
            for i in range(h):
                for j in range(w):
                    v = sig[r0 + i, c0 + j]
                    if g + 1 < d[i, j] <= g + 4 and lab[r0 + i, c0 + j] == 0 and v == v:
                        x = (1.0, float(r0 + i), float(c0 + j))
                        for p in range(3):
                            bv[p] += x[p] * v
                            for q in range(3):
                                a[p, q] += x[p] * x[q]
                        cnt += 1
        coef = np.array([card_level, 0.0, 0.0])
        if cnt >= 8:
            if abs(np.linalg.det(a)) > 1e-9 * float(cnt) ** 3:
                coef = np.linalg.solve(a, bv)
        tot = 0.0
        sr = 0.0
        sc = 0.0
        peak = 0.0
        for i in range(h):
            for j in range(w):
                lv = lab[r0 + i, c0 + j]
                v = sig[r0 + i, c0 + j]
                if d[i, j] <= g and (lv == 0 or lv == L) and v == v:
                    wt = v - (coef[0] + coef[1] * (r0 + i) + coef[2] * (c0 + j))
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
    return out
