"""Compiled kernels of the micro-image measurement (:mod:`plenoptrack.mla.centroids`).

Both kernels run in parallel over the micro-images; coordinates are sensor pixels,
``x`` = column, ``y`` = row, centre of the top-left pixel at (0, 0).
"""

from __future__ import annotations

import math

import numpy as np
from numba import njit, prange

__all__ = ["disc_means", "refine_centroids"]


@njit(cache=True, nogil=True, parallel=True)
def refine_centroids(img, x0, y0, bg, radius, n_iter, tol, max_shift):  # pragma: no cover
    """Iterated soft-disc centroids about starting points (numba kernel).

    Parameters
    ----------
    img : float32 [row, col]
    x0, y0 : float64 (N,)
        Starting centres, px.
    bg : float64 (N,)
        Background level subtracted (clipped at 0) before weighting.
    radius : float
        Window radius, px; pixel weights fall linearly from 1 to 0 over
        ``radius - 0.5 .. radius + 0.5``.
    n_iter : int
    tol : float
        Stop when the centre moves less than this, px.
    max_shift : float
        A centre that ends further than this from its start is marked failed.

    Returns
    -------
    x, y : float64 (N,)
        Refined centres (NaN where the window leaves the image, is empty, or ran away).
    mass : float64 (N,)
        Background-removed weighted intensity in the final window.
    """
    h, w = img.shape
    n = x0.shape[0]
    ox = np.full(n, np.nan)
    oy = np.full(n, np.nan)
    mass = np.zeros(n)
    rr = radius + 0.5
    for k in prange(n):
        x = x0[k]
        y = y0[k]
        b = bg[k]
        ok = True
        sw = 0.0
        for _ in range(n_iter):
            c0 = int(math.floor(x - rr))
            c1 = int(math.ceil(x + rr))
            r0 = int(math.floor(y - rr))
            r1 = int(math.ceil(y + rr))
            if c0 < 0 or r0 < 0 or c1 > w - 1 or r1 > h - 1:
                ok = False
                break
            sw = 0.0
            sx = 0.0
            sy = 0.0
            for r in range(r0, r1 + 1):
                dy = r - y
                for c in range(c0, c1 + 1):
                    dx = c - x
                    wt = rr - math.sqrt(dx * dx + dy * dy)
                    if wt <= 0.0:
                        continue
                    if wt > 1.0:
                        wt = 1.0
                    v = img[r, c] - b
                    if v <= 0.0:
                        continue
                    wt *= v
                    sw += wt
                    sx += wt * dx
                    sy += wt * dy
            if sw <= 0.0:
                ok = False
                break
            ddx = sx / sw
            ddy = sy / sw
            x += ddx
            y += ddy
            if ddx * ddx + ddy * ddy < tol * tol:
                break
        if ok and (x - x0[k]) ** 2 + (y - y0[k]) ** 2 <= max_shift * max_shift:
            ox[k] = x
            oy[k] = y
            mass[k] = sw
    return ox, oy, mass


@njit(cache=True, nogil=True, parallel=True)
def disc_means(img, x0, y0, radius):  # pragma: no cover
    """Mean of the on-sensor pixels within ``radius`` of each point (numba kernel).

    Returns the means (NaN where no pixel is on the sensor) and the fraction of the
    disc's pixels that lie on the sensor.
    """
    h, w = img.shape
    n = x0.shape[0]
    out = np.full(n, np.nan)
    frac = np.zeros(n)
    r2 = radius * radius
    for k in prange(n):
        x = x0[k]
        y = y0[k]
        c0 = int(math.ceil(x - radius))
        c1 = int(math.floor(x + radius))
        r0 = int(math.ceil(y - radius))
        r1 = int(math.floor(y + radius))
        tot = 0
        cnt = 0
        s = 0.0
        for r in range(r0, r1 + 1):
            for c in range(c0, c1 + 1):
                if (c - x) ** 2 + (r - y) ** 2 > r2:
                    continue
                tot += 1
                if r < 0 or c < 0 or r >= h or c >= w:
                    continue
                cnt += 1
                s += img[r, c]
        if cnt > 0:
            out[k] = s / cnt
            frac[k] = cnt / tot
    return out, frac
