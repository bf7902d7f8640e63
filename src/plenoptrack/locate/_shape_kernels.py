"""Compiled kernels of the in-plane size and shape of particles
(:mod:`plenoptrack.locate.shape`).

The refocused object-space patches of all particles at once (:func:`patch_kernel`,
parallel over particles, reading the views bilinearly through
:func:`plenoptrack.lightfield.refocus.bilinear_acc`) and the measurement of one patch
(:func:`measure_kernel`: the shared Otsu threshold, bit-identical to scikit-image's, the
8-connected region at the centre, background level and noise, second moments, integrated
contrast with the dilations of :func:`dilate_l1`), tested against the NumPy / SciPy /
scikit-image steps of the reference in ``tests/test_speed_kernels.py``.
"""

from __future__ import annotations

import numpy as np
from numba import njit, prange

from plenoptrack._shared._regions_kernels import eccentricity, principal_moments
from plenoptrack._shared._threshold_kernels import otsu_values
from plenoptrack.defaults import MAD_TO_SIGMA
from plenoptrack.lightfield.refocus import bilinear_acc

__all__ = ["dilate_l1", "measure_kernel", "patch_kernel", "skimage_orientation"]


@njit(parallel=True, cache=True)
def patch_kernel(images, view_idx, n_used, node_col, node_row, half, start,
                  min_frac, out):  # pragma: no cover - numba
    """Refocused patches, all particles at once.

    images (V, R, C) float32; view_idx (P, K) int64 views of each particle (first n_used[p]
    valid); node_col / node_row (P, K, 9) fractional view pixel of the 3x3 projection nodes
    (node a*3+b at patch offsets (row a-1, col b-1) * half); half (P,) half-width in px;
    start (P,) offset of each particle's (2 half + 1)**2 block in the flat ``out``.
    """
    n_p = view_idx.shape[0]
    for p in prange(n_p):
        k = half[p]
        n = 2 * k + 1
        nu = n_used[p]
        need = max(min_frac * nu, 1e-9)
        ly = np.empty(3)
        lx = np.empty(3)
        w = np.empty(9)  # the 3 x 3 nodes' weights at one patch pixel (all views)
        for i in range(n):
            eta = (i - k) / k if k > 0 else 0.0
            ly[0] = 0.5 * eta * (eta - 1.0)
            ly[1] = 1.0 - eta * eta
            ly[2] = 0.5 * eta * (eta + 1.0)
            for j in range(n):
                xi = (j - k) / k if k > 0 else 0.0
                lx[0] = 0.5 * xi * (xi - 1.0)
                lx[1] = 1.0 - xi * xi
                lx[2] = 0.5 * xi * (xi + 1.0)
                for a in range(3):
                    for b in range(3):
                        w[a * 3 + b] = ly[a] * lx[b]
                num = 0.0
                den = 0.0
                for q in range(nu):
                    m = view_idx[p, q]
                    x = 0.0
                    y = 0.0
                    for c in range(9):
                        x += w[c] * node_col[p, q, c]
                        y += w[c] * node_row[p, q, c]
                    nn, dd = bilinear_acc(images, m, x, y, 1.0)
                    if dd > 0.5:  # most of the bilinear footprint is valid
                        num += nn / dd
                        den += 1.0
                out[start[p] + i * n + j] = num / den if den >= need and den > 0 else np.nan


@njit(cache=True)
def measure_kernel(patch, foreign, h, dark, contrast, margin, min_sigma, min_contrast,
                    out):  # pragma: no cover - numba
    """The in-plane measurement of one refocused patch, compiled (the steps of the NumPy /
    scikit-image reference of :mod:`plenoptrack.locate.shape`). Writes ``out`` (area,
    diameter, major, minor,
    eccentricity, skimage orientation in rad) and returns 0 (measured), 1 (not a
    particle: NaN) or 2 (the centre pixel is not in the thresholded region: the caller
    measures it with the reference, which looks for the nearest region)."""
    n = patch.shape[0]
    flat = patch.ravel()
    fin = np.isfinite(patch)
    if fin.sum() < 9:
        return 1
    vals = flat[fin.ravel()]
    lo, hi = vals.min(), vals.max()
    if hi - lo <= 1e-6 * max(abs(hi), 1e-12):
        return 1
    thr = otsu_values(vals)
    binary = np.zeros((n, n), dtype=np.bool_)
    for r in range(n):
        for c in range(n):
            if fin[r, c] and not foreign[r, c]:
                v = patch[r, c]
                binary[r, c] = v < thr if dark else v > thr
    k = n // 2
    if not binary[k, k]:
        return 2
    # the 8-connected region at the centre
    region = np.zeros((n, n), dtype=np.bool_)
    stack = np.empty(n * n, dtype=np.int64)
    stack[0] = k * n + k
    region[k, k] = True
    top = 1
    while top > 0:
        top -= 1
        r, c = divmod(stack[top], n)
        for dr in (-1, 0, 1):
            for dc in (-1, 0, 1):
                rr, cc = r + dr, c + dc
                if 0 <= rr < n and 0 <= cc < n and binary[rr, cc] and not region[rr, cc]:
                    region[rr, cc] = True
                    stack[top] = rr * n + cc
                    top += 1
    # the background: away from every region, and no neighbour's
    back_px = fin & ~foreign & ~dilate_l1(binary, margin)
    if back_px.sum() < 5:
        back_px = fin & ~foreign & ~binary
    if back_px.sum() < 3:
        return 1
    back = flat[back_px.ravel()]
    bg = np.median(back)
    sigma = MAD_TO_SIGMA * np.median(np.abs(back - bg))
    inside = flat[region.ravel()]
    extreme = inside.min() if dark else inside.max()
    depth = bg - extreme if dark else extreme - bg
    if not depth > max(min_sigma * sigma, min_contrast * abs(bg)):
        return 1
    # second moments of the region, as the reference measures them
    rr, cc = np.nonzero(region)
    cnt = len(rr)
    dr = rr - rr.mean()
    dc = cc - cc.mean()
    mu_rr, mu_cc, mu_rc = np.mean(dr * dr), np.mean(dc * dc), np.mean(dr * dc)
    l1, l2 = principal_moments(mu_rr, mu_cc, mu_rc)
    ecc = eccentricity(l1, l2)
    orient = skimage_orientation(mu_rr, mu_cc, mu_rc)
    major, minor = 4.0 * np.sqrt(l1) * h, 4.0 * np.sqrt(l2) * h
    if not contrast:
        area = cnt * h * h
    else:
        if dark:
            if not bg > 0:
                return 1
        elif not extreme > bg:
            return 1
        others = dilate_l1(binary & ~region, 1)
        window = dilate_l1(region, margin) & ~others & fin & ~foreign
        v = flat[window.ravel()]
        tot = np.sum(1.0 - v / bg) if dark else np.sum((v - bg) / (extreme - bg))
        area = tot * h * h
        if not area > 0:
            return 1
        ell = 0.25 * np.pi * major * minor
        if ell > 0:
            f = np.sqrt(area / ell)
            major, minor = major * f, minor * f
        else:  # one-pixel-wide region: axes from the area alone
            major = minor = np.sqrt(4.0 * area / np.pi)
    out[0] = area
    out[1] = np.sqrt(4.0 * area / np.pi)
    out[2] = major
    out[3] = minor
    out[4] = ecc
    out[5] = orient
    return 0


@njit(cache=True)
def skimage_orientation(mu_rr, mu_cc, mu_rc):  # pragma: no cover - numba
    """``orientation`` of ``skimage.measure.regionprops`` from the central second moments
    (divided by the area, px^2) of a region: the angle from the rows axis to the major
    axis, radians in ``[-pi/2, pi/2]`` (``pi/4`` signed by ``mu_rc`` when the two moments
    are equal). Evaluated by Python (``.py_func``) for the NumPy reference."""
    if mu_cc - mu_rr == 0:
        return np.pi / 4 if mu_rc > 0 else -np.pi / 4
    return 0.5 * np.arctan2(2.0 * mu_rc, mu_rr - mu_cc)


@njit(cache=True)
def dilate_l1(mask, radius):  # pragma: no cover - numba
    """``scipy.ndimage.binary_dilation(mask, iterations=radius)`` (the cross structure
    iterated: every pixel within L1 distance ``radius`` of a set pixel)."""
    n_r, n_c = mask.shape
    out = np.zeros_like(mask)
    for r in range(n_r):
        for c in range(n_c):
            if not mask[r, c]:
                continue
            for dr in range(-radius, radius + 1):
                rr = r + dr
                if rr < 0 or rr >= n_r:
                    continue
                rem = radius - abs(dr)
                for dc in range(-rem, rem + 1):
                    cc = c + dc
                    if 0 <= cc < n_c:
                        out[rr, cc] = True
    return out
