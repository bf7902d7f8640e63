"""Deblending of merged particle images: a region is fitted as the union of 1-6 discs.

Where the images of two or three particles overlap in a view, thresholding gives one
region whose centroid lies between them; splitting along necks
(:func:`plenoptrack.segment.find_particle_images` ``split_merged``) separates touching
images but not overlapping ones. In a dense field a particle can overlap a neighbour in
every view (both near one line of sight, or a group of three), and then neither is
located. :func:`deblend_regions` re-measures such regions with an image model:

``x(p) = a * (1 - prod_k (1 - D_k(p))) + b``,  ``D_k(p) = S((r_k - |p - c_k|) / w_k)``

the flattened signal ``x`` (particles positive) of the region's pixels and of the
background within ``pad_px`` of it (pixels of other regions are left out) is that of
opaque discs of centre ``c_k``, radius ``r_k`` and edge blur ``w_k`` (``S(z) = 1 / (1 +
exp(-1.702 z))``, the logistic that approximates the normal CDF to 0.01: a disc edge
blurred by a Gaussian, the view's sub-aperture defocus and pixel integration), contrast
``a`` and offset ``b``. The fits (``K = 1 .. max_components``) run as one batched
Levenberg-Marquardt over all regions (analytic Jacobian, numba, parallel over regions).
``K`` discs replace the best fewer when they lower its residual sum of squares below
``gain`` times it, that residual is well above the noise, and every disc is plausible: a
radius within the limits, a centre inside the region, and at least ``min_visible`` of
its area not covered by the other discs (a disc hidden behind another is not measured).

The disc centres are the particle-image centres (unbiased by the overlap, unlike the
region's centroid); they are returned as particle images in the
:data:`plenoptrack.segment.COLUMNS` format with ``region`` the label they came from, so
the clustering, triangulation and the adding of missing images treat them like any other.
The locator runs this on every region that is not disc-like (:func:`deblend_candidates`)
once the loop of Hall (2019) has converged
(:func:`plenoptrack.locate.perspective.locate_views`).
"""

from __future__ import annotations

import math

import numpy as np
import pandas as pd
from numba import njit, prange

from plenoptrack.segment import COLUMNS, Segmentation

__all__ = ["deblend_candidates", "deblend_regions", "fit_discs", "region_units"]

#: slope of the logistic that approximates the normal CDF (max. difference 0.01)
_LOGISTIC = 1.702
#: fast-math flags of the per-pixel kernels: reassociation and contraction, but NaN and
#: infinity semantics kept (the solver tests for them)
_FASTMATH = {"reassoc", "contract", "arcp", "afn"}
_MIN_BLUR_PX = 0.3
_MAX_BLUR_PX = 3.0
_CHUNK_PIXELS = 1_000_000  # regions fitted together: count x largest box, pixels


def _unpack(p: np.ndarray, k: int):
    d = p[:, : 4 * k].reshape(len(p), k, 4)
    return d[..., 0], d[..., 1], d[..., 2], d[..., 3], p[:, 4 * k], p[:, 4 * k + 1]


@njit(cache=True, fastmath=_FASTMATH, inline="always")
def _pixel(p, k, r, c, grad, jv, miss):  # pragma: no cover - numba
    """Model value at pixel (r, c); its gradient in ``jv`` when ``grad`` (``miss``: a
    work array of length ``3 k``: per disc ``1 - D``, distance, ``z``)."""
    a = p[4 * k]
    prod = 1.0
    for q in range(k):
        dr = r - p[4 * q]
        dc = c - p[4 * q + 1]
        d = math.sqrt(dr * dr + dc * dc + 1e-9)
        z = (p[4 * q + 2] - d) / p[4 * q + 3]
        m = 1.0 / (1.0 + math.exp(min(_LOGISTIC * z, 50.0)))  # 1 - D(z)
        miss[q] = m
        miss[k + q] = d
        miss[2 * k + q] = z
        prod *= m
    t = 1.0 - prod
    if grad:
        for q in range(k):
            d = miss[k + q]
            z = miss[2 * k + q]
            blur = p[4 * q + 3]
            others = 1.0
            for j in range(k):
                if j != q:
                    others *= miss[j]
            # dD/dz = s D (1 - D)
            g = a * others * _LOGISTIC * miss[q] * (1.0 - miss[q]) / blur
            jv[4 * q] = g * (r - p[4 * q]) / d
            jv[4 * q + 1] = g * (c - p[4 * q + 1]) / d
            jv[4 * q + 2] = g
            jv[4 * q + 3] = -g * z
        jv[4 * k] = t
        jv[4 * k + 1] = 1.0
    return a * t + p[4 * k + 1]


@njit(cache=True)
def _clamp1(p, k, lo, hi, r_max):  # pragma: no cover - numba
    for q in range(k):
        p[4 * q] = min(max(p[4 * q], lo[0]), hi[0])
        p[4 * q + 1] = min(max(p[4 * q + 1], lo[1]), hi[1])
        p[4 * q + 2] = min(max(p[4 * q + 2], 0.5), r_max)
        p[4 * q + 3] = min(max(p[4 * q + 3], _MIN_BLUR_PX), _MAX_BLUR_PX)


@njit(cache=True, fastmath=_FASTMATH)
def _normal(p, k, rc, x, w, n, A, g, J):  # pragma: no cover - numba
    """Normal equations ``A = J^T J``, ``g = J^T r`` and the SSE at ``p``.

    The Jacobian rows go to the work array ``J`` (``Q x n``, ``Q = 4 k + 2``, row ``Q``
    the residuals) first, then every product is one contiguous (vectorised) pass over
    the pixels."""
    Q = 4 * k + 2
    jv = np.empty(Q)
    miss = np.empty(3 * k)
    sse = 0.0
    for i in range(n):
        if w[i] <= 0:
            for a in range(Q + 1):
                J[a, i] = 0.0
            continue
        res = _pixel(p, k, rc[i, 0], rc[i, 1], True, jv, miss) - x[i]
        sse += res * res
        for a in range(Q):
            J[a, i] = jv[a]
        J[Q, i] = res
    for a in range(Q):
        ja = J[a]
        s = 0.0
        for i in range(n):
            s += ja[i] * J[Q, i]
        g[a] = s
        for b in range(a + 1):
            jb = J[b]
            s = 0.0
            for i in range(n):
                s += ja[i] * jb[i]
            A[a, b] = s
            A[b, a] = s
    return sse


@njit(parallel=True, cache=True)
def _lm_kernel(rc, x, w, npx, rows, P, k, n_iter, r_max, sse_out):  # pragma: no cover
    """Levenberg-Marquardt of every row of ``P`` (in place; patch ``rows[j]`` for row
    ``j``), parallel over regions."""
    Q = 4 * k + 2
    for j in prange(P.shape[0]):
        b = rows[j]
        n = npx[b]
        lo = np.empty(2)
        hi = np.empty(2)
        lo[:] = np.inf
        hi[:] = -np.inf
        for i in range(n):
            if w[b, i] > 0:
                for e in range(2):
                    lo[e] = min(lo[e], rc[b, i, e])
                    hi[e] = max(hi[e], rc[b, i, e])
        p = P[j].copy()
        _clamp1(p, k, lo, hi, r_max[j])
        A = np.empty((Q, Q))
        g = np.empty(Q)
        An = np.empty((Q, Q))
        gn = np.empty(Q)
        M = np.empty((Q, Q))
        J = np.empty((Q + 1, n))
        sse = _normal(p, k, rc[b], x[b], w[b], n, A, g, J)
        lam = 1e-2
        for _ in range(n_iter):
            for a in range(Q):
                for c in range(Q):
                    M[a, c] = A[a, c]
                M[a, a] += lam * A[a, a] + 1e-9
            ok = True
            for a in range(Q):
                if not np.isfinite(M[a, a]):
                    ok = False
            if not ok:
                break
            step = np.linalg.solve(M, -g)
            pn = p + step
            _clamp1(pn, k, lo, hi, r_max[j])
            # the trial point's normal equations in the same pass as its SSE (most
            # steps are accepted)
            sn = _normal(pn, k, rc[b], x[b], w[b], n, An, gn, J)
            if sn < sse:
                rel = (sse - sn) / max(sse, 1e-300)
                p = pn
                A, An = An, A
                g, gn = gn, g
                sse = sn
                lam = max(lam / 3.0, 1e-7)
                if rel < 1e-3:
                    break
            else:
                lam *= 4.0
                if lam > 1e6:
                    break
        P[j] = p
        sse_out[j] = sse


@njit(parallel=True, cache=True)
def _residual_peak(rc, x, w, npx, rows, P, k, out):  # pragma: no cover - numba
    """For row ``j`` (patch ``rows[j]``): the pixel where the data most exceed the
    ``k``-disc model ``P[j]`` (``out[j]``: row, col)."""
    for j in prange(P.shape[0]):
        b = rows[j]
        jv = np.empty(1)
        miss = np.empty(3 * k)
        best = -np.inf
        for i in range(npx[b]):
            if w[b, i] > 0:
                res = x[b, i] - _pixel(P[j], k, rc[b, i, 0], rc[b, i, 1], False, jv, miss)
                if res > best:
                    best = res
                    out[j, 0] = rc[b, i, 0]
                    out[j, 1] = rc[b, i, 1]


def fit_discs(rc: np.ndarray, x: np.ndarray, w: np.ndarray, p0: np.ndarray, k: int, *,
              n_iter: int = 20, r_max_px: np.ndarray | float = np.inf,
              npx: np.ndarray | None = None, rows: np.ndarray | None = None
              ) -> tuple[np.ndarray, np.ndarray]:
    """Levenberg-Marquardt fit of ``k`` opaque discs to each of a batch of image patches.

    Parameters
    ----------
    rc : ndarray, shape (B, P, 2)
        Pixel coordinates ``(row, col)`` of each patch's pixels, view px (padded).
    x : ndarray, shape (B, P)
        Signal of those pixels (particles positive, background near 0).
    w : ndarray, shape (B, P)
        Weights: 1 for a fitted pixel, 0 for padding or a pixel left out.
    p0 : ndarray, shape (B, 4 k + 2)
        Initial parameters: per disc ``row, col, radius, blur`` (px), then ``a, b``.
    k : int
        Number of discs.
    n_iter : int
        Most iterations.
    r_max_px : float or ndarray (B,)
        Largest radius allowed, px. Centres are kept within the patch's fitted pixels,
        blurs within 0.3-3 px.
    npx : ndarray of int (B,), optional
        Number of fitted pixels of each patch when they come first in its row (as
        :func:`_gather` writes them); default: any order, ``w > 0`` selects.
    rows : ndarray of int, optional
        Fit only these patches (``p0`` then has one row per entry); default all.

    Returns
    -------
    params : ndarray, shape (B, 4 k + 2)
    sse : ndarray, shape (B,)
        Residual sum of squares over the fitted pixels.
    """
    p = np.array(p0, dtype=np.float64, copy=True)
    B = len(p)
    if B == 0:
        return p, np.zeros(0)
    rows = np.arange(B, dtype=np.int64) if rows is None else np.asarray(rows, np.int64)
    if npx is None:
        ww = np.where(np.isfinite(x), w, 0.0).astype(np.float64)
        # the fitted pixels of each patch first, so that the kernel loops over them only
        order = np.argsort(ww <= 0, axis=1, kind="stable")
        ww = np.take_along_axis(ww, order, axis=1)
        xx = np.where(ww > 0, np.take_along_axis(np.asarray(x, float), order, axis=1), 0.0)
        rcc = np.ascontiguousarray(np.take_along_axis(np.asarray(rc, float),
                                                      order[..., None], axis=1))
        npx = (ww > 0).sum(axis=1).astype(np.int64)
    else:
        ww, xx, rcc = (np.ascontiguousarray(a, dtype=np.float64) for a in (w, x, rc))
        npx = np.asarray(npx, dtype=np.int64)
    r_max = np.broadcast_to(np.asarray(r_max_px, float), (B,)).astype(np.float64)
    # the threads take contiguous blocks of rows and the batches come sorted by size:
    # fitted in a well-mixed order, every thread gets a similar share of the pixels
    order = _mixed_order(B)
    pm = np.ascontiguousarray(p[order])
    sse = np.zeros(B)
    _lm_kernel(rcc, xx, ww, npx, np.ascontiguousarray(rows[order]), pm, int(k), int(n_iter),
               np.ascontiguousarray(r_max[order]), sse)
    p[order] = pm
    out = np.empty(B)
    out[order] = sse
    return p, out


def _mixed_order(n: int) -> np.ndarray:
    """A fixed permutation of ``range(n)`` that spreads neighbours apart (golden-ratio
    sequence): any contiguous block of it samples the whole range evenly."""
    return np.argsort(np.arange(n) * 0.6180339887498949 % 1.0, kind="stable")


def region_units(seg: Segmentation) -> dict[str, np.ndarray]:
    """Properties of the connected regions of a segmentation (before any splitting of
    merged regions; a region cut into pieces is one unit).

    Returns
    -------
    dict of ndarray, index ``k`` is the unit of label ``k + 1`` (only the entries of
    labels that are their own ``parent`` are meaningful)
        ``parent`` (per label), ``n_pieces``, ``area_px``, ``row``, ``col`` (binary
        centroid), ``mu_rr, mu_cc, mu_rc`` (central second moments / area), ``bbox``,
        ``peak``, ``view``.
    """
    props = seg.props
    n = len(props["area_px"])
    parent = np.asarray(props.get("parent", np.arange(1, n + 1)), dtype=np.int64)
    g = parent - 1
    a = props["area_px"].astype(float)
    A = np.bincount(g, a, minlength=n)
    As = np.maximum(A, 1.0)
    r = np.bincount(g, a * props["row_binary"], minlength=n) / As
    c = np.bincount(g, a * props["col_binary"], minlength=n) / As
    dr, dc = props["row_binary"] - r[g], props["col_binary"] - c[g]
    mu_rr = np.bincount(g, a * (props["mu_rr"] + dr * dr), minlength=n) / As
    mu_cc = np.bincount(g, a * (props["mu_cc"] + dc * dc), minlength=n) / As
    mu_rc = np.bincount(g, a * (props["mu_rc"] + dr * dc), minlength=n) / As
    bbox = props["bbox"].copy()
    for j, f in ((0, np.minimum), (1, np.minimum), (2, np.maximum), (3, np.maximum)):
        f.at(bbox[:, j], g, props["bbox"][:, j])
    peak = props["peak"].copy()
    np.maximum.at(peak, g, props["peak"])
    return {"parent": parent, "n_pieces": np.bincount(g, minlength=n), "area_px": A,
            "row": r, "col": c, "mu_rr": mu_rr, "mu_cc": mu_cc, "mu_rc": mu_rc,
            "bbox": bbox, "peak": peak, "view": props["view"]}


def deblend_candidates(seg: Segmentation, *, min_area_px: int = 8,
                       max_area_px: float = np.inf, min_polar: float = 1.04,
                       polar_any: float = 1.07, min_eccentricity: float = 0.55,
                       units: dict | None = None) -> np.ndarray:
    """Connected regions worth deblending (their ``parent`` labels).

    A candidate has at least ``min_area_px`` and at most ``max_area_px`` pixels and is
    either cut into pieces by the splitting of merged regions or not disc-like: a
    normalised polar moment of inertia ``2 pi (mu_rr + mu_cc + 1/6) / area`` (1 for a
    disc) of at least ``polar_any``, or of at least ``min_polar`` with an eccentricity of
    at least ``min_eccentricity``. Measured on the simulator: 95 % of single particle
    images have a polar moment below 1.04 and 87 % of the regions of two overlapping
    images above it; on the 29 MP benchmark frame of 500 spheres the regions between
    1.04 and 1.07 are a third of all such candidates, and of them only those with an
    eccentricity above 0.6 split (62 %, against 0-3 % below 0.6), so the eccentricity
    test halves the work at no loss.
    """
    if not seg.props or seg.labels is None:
        return np.zeros(0, dtype=np.int64)
    u = units if units is not None else region_units(seg)
    own = u["parent"] == np.arange(1, len(u["parent"]) + 1)
    area = u["area_px"]
    polar = 2.0 * np.pi * (u["mu_rr"] + u["mu_cc"] + 1.0 / 6.0) / np.maximum(area, 1)
    tr = 0.5 * (u["mu_rr"] + u["mu_cc"])
    disc = np.sqrt(0.25 * (u["mu_rr"] - u["mu_cc"]) ** 2 + u["mu_rc"] ** 2)
    with np.errstate(invalid="ignore", divide="ignore"):
        ecc = np.sqrt(np.clip(1.0 - (tr - disc) / (tr + disc), 0.0, 1.0))
    shape = (polar >= polar_any) | ((polar >= min_polar) & (ecc >= min_eccentricity))
    ok = own & (area >= min_area_px) & (area <= max_area_px)
    ok &= shape | (u["n_pieces"] > 1)
    return np.flatnonzero(ok) + 1


@njit(cache=True)
def _gather_kernel(lab, sig, level, parent0, labels, bbox, view, pad, rc, x, w,
                   npx):  # pragma: no cover - numba
    """Fitted pixels of each unit ``labels[b]`` (see :func:`_gather`); ``npx[b] = -1``
    for a partial image."""
    n_v, n_r, n_c = lab.shape
    P = rc.shape[1]
    for b in range(len(labels)):
        L = labels[b]
        i = L - 1
        b0, b1, b2, b3 = bbox[i, 0], bbox[i, 1], bbox[i, 2], bbox[i, 3]
        npx[b] = -1
        if b0 < 1 or b1 < 1 or b2 > n_r - 2 or b3 > n_c - 2:
            continue
        m = view[i]
        bad = False
        for r in range(b0, b2 + 1):
            for c in range(b1, b3 + 1):
                if parent0[lab[m, r, c]] == L:
                    for rr in range(r - 1, r + 2):
                        for cc in range(c - 1, c + 2):
                            v = sig[m, rr, cc]
                            if v != v:
                                bad = True
            if bad:
                break
        if bad:
            continue
        r0, c0 = max(b0 - pad, 0), max(b1 - pad, 0)
        r1, c1 = min(b2 + pad, n_r - 1), min(b3 + pad, n_c - 1)
        n = 0
        for r in range(r0, r1 + 1):
            for c in range(c0, c1 + 1):
                v = sig[m, r, c]
                if v != v:
                    continue
                owner = parent0[lab[m, r, c]]
                use = owner == L
                if owner == 0:
                    for rr in range(max(r - pad, b0), min(r + pad, b2) + 1):
                        for cc in range(max(c - pad, b1), min(c + pad, b3) + 1):
                            if parent0[lab[m, rr, cc]] == L:
                                use = True
                                break
                        if use:
                            break
                if use and n < P:
                    rc[b, n, 0] = r
                    rc[b, n, 1] = c
                    x[b, n] = v - level[m]
                    w[b, n] = 1.0
                    n += 1
        npx[b] = n


def _gather(seg: Segmentation, units: dict, labels: np.ndarray, pad: int):
    """The fitted pixels of each unit: its own and the background within ``pad`` px
    (Chebyshev) of it, inside its bounding box grown by ``pad`` (clipped to the view),
    listed first in each row of the ``(B, P)`` arrays. Units within one pixel of the
    view's edge or of an invalid pixel are dropped (partial images).

    Returns ``labels`` kept and ``(rc, x, w, npx)`` (None when none is kept).
    """
    labels = np.asarray(labels, dtype=np.int64)
    if not len(labels):
        return labels, None
    bb = units["bbox"][labels - 1]
    P = int(((bb[:, 2] - bb[:, 0] + 1 + 2 * pad) * (bb[:, 3] - bb[:, 1] + 1 + 2 * pad)).max())
    B = len(labels)
    rc = np.zeros((B, P, 2))
    x = np.zeros((B, P))
    w = np.zeros((B, P))
    npx = np.zeros(B, dtype=np.int64)
    parent0 = np.concatenate([[0], units["parent"]]).astype(np.int64)
    _gather_kernel(seg.labels, seg.signal, np.asarray(seg.level, np.float64), parent0,
                   labels, units["bbox"].astype(np.int64), units["view"].astype(np.int64),
                   int(pad), rc, x, w, npx)
    ok = npx > 0
    if not ok.any():
        return labels[:0], None
    return labels[ok], (rc[ok], x[ok], w[ok], npx[ok])


def _overlap_area(r1, r2, d):
    """Area of the intersection of two discs of radii r1, r2 at centre distance d."""
    r1, r2, d = np.broadcast_arrays(*(np.asarray(v, float) for v in (r1, r2, d)))
    out = np.zeros(r1.shape)
    full = d <= np.abs(r1 - r2)
    out[full] = np.pi * np.minimum(r1, r2)[full] ** 2
    part = (d < r1 + r2) & ~full
    if part.any():
        a, b, s = r1[part], r2[part], d[part]
        c1 = np.clip((s * s + a * a - b * b) / (2 * s * a), -1, 1)
        c2 = np.clip((s * s + b * b - a * a) / (2 * s * b), -1, 1)
        k = (-s + a + b) * (s + a - b) * (s - a + b) * (s + a + b)
        out[part] = a * a * np.arccos(c1) + b * b * np.arccos(c2) - 0.5 * np.sqrt(
            np.maximum(k, 0))
    return out


def _plausible(p: np.ndarray, k: int, lab_in, r_lim_px, min_visible: float) -> np.ndarray:
    """Which ``k``-disc fits are plausible (see the module docstring)."""
    row, col, rad, _, a, _ = _unpack(p, k)
    ok = (a > 0) & np.all((rad >= r_lim_px[0]) & (rad <= r_lim_px[1]), axis=1)
    ok &= np.all(lab_in, axis=1)
    for q in range(k):
        covered = np.zeros(len(p))
        for j in range(k):
            if j == q:
                continue
            dist = np.hypot(row[:, q] - row[:, j], col[:, q] - col[:, j])
            covered += _overlap_area(rad[:, q], rad[:, j], dist)
        ok &= covered <= (1.0 - min_visible) * np.pi * rad[:, q] ** 2
    return ok


def _centres_in_region(seg: Segmentation, units: dict, labels: np.ndarray, p: np.ndarray,
                       k: int) -> np.ndarray:
    """(B, k): whether each disc centre falls on a pixel of its unit (or next to one)."""
    row, col, *_ = _unpack(p, k)
    view = units["view"][labels - 1]
    parent0 = np.concatenate([[0], units["parent"]])
    n_v, n_r, n_c = seg.labels.shape
    out = np.zeros((len(p), k), dtype=bool)
    for dr in (-1, 0, 1):
        for dc in (-1, 0, 1):
            r = np.clip(np.rint(row).astype(np.int64) + dr, 0, n_r - 1)
            c = np.clip(np.rint(col).astype(np.int64) + dc, 0, n_c - 1)
            out |= parent0[seg.labels[view[:, None], r, c]] == labels[:, None]
    return out


def deblend_regions(seg: Segmentation, views, labels: np.ndarray, *,
                    radii_mm: tuple[float, float] = (0.01, 2.0), max_components: int = 6,
                    gain: float = 0.3, noise_factor: float = 6.0,
                    min_visible: float = 0.25, min_radius_px: float = 1.0, pad_px: int = 2,
                    units: dict | None = None) -> pd.DataFrame:
    """Split merged regions into the particle images they are made of.

    Parameters
    ----------
    seg : Segmentation
        The segmentation the regions come from (:func:`plenoptrack.segment.segment_views`).
    views : plenoptrack.lightfield.Views
        The views it was made from (aperture points, pixel -> ``(s, t)``).
    labels : ndarray of int
        Connected regions to examine, by their ``parent`` label (e.g.
        :func:`deblend_candidates`); a region cut into pieces by the splitting of merged
        regions is fitted whole.
    radii_mm : (float, float)
        Accepted disc radius, object-space mm (as the segmentation's limits).
    max_components : int
        Most discs per region (2 or more; each further disc is tried only where the
        previous number was accepted and still leaves more than the noise). Default 6:
        on the benchmark's dense 1.7 MP field a clump of five overlapping images was
        left whole with 4; on the 29 MP frame of 500 spheres 52 regions reach 5 discs
        and 29 reach 6, for 0.04 s.
    gain : float
        ``K + 1`` discs replace ``K`` when their residual sum of squares is below
        ``gain`` times that of ``K`` discs ...
    noise_factor : float
        ... and the ``K``-disc residual exceeds ``noise_factor`` times the noise
        expectation (pixels x the view's noise variance). Measured on dense simulated
        fields (3 frames, 97 views, 6100 regions, ``benchmarks/bench_locate.py`` rig):
        for single particle images the one-disc residual is a median 2.9 (95 %: 9)
        noise expectations and the two-disc gain a median 0.84; for two overlapping
        images 50 and 0.06. With these defaults 0.25 % of single images are split and
        87 % of the pairs that reach the fit.
    min_visible : float
        Least fraction of a disc's area not covered by the other discs.
    min_radius_px : float
        Least radius of a disc, view px (and at least the lower limit of ``radii_mm``).
        Where the images are small (low magnification, one pixel per microlens: radii of
        1-2.5 px), the fits otherwise cut single images into 4-6 discs of 0.5-0.7 px
        (ghosts); 1.5 px kept those out but also the true discs of overlapping images
        there (2 of 37 spheres lost, depth scatter 0.02 -> 0.07 dz), 1 px does neither.
    pad_px : int
        Growth of the region's bounding box for the fit, px.
    units : dict, optional
        :func:`region_units` of ``seg``, if already computed.

    Returns
    -------
    DataFrame
        One row per disc of every region that holds two or more (:data:`COLUMNS`; the
        centroid columns hold the disc centre, ``area_px`` its area ``pi r^2``,
        ``contrast`` the fitted ``a``, ``eccentricity`` 0, ``region`` the parent label),
        plus ``deblended`` (True) and ``n_components``. Regions that are one disc give no
        rows.
    """
    labels = np.asarray(labels, dtype=np.int64)
    empty = pd.DataFrame({c: pd.Series(dtype=float) for c in [*COLUMNS, "n_components"]})
    empty["deblended"] = pd.Series(dtype=bool)
    if not len(labels) or seg.labels is None or max_components < 2:
        return empty
    units = units if units is not None else region_units(seg)
    # regions of similar size are fitted together (the patches are padded to the largest)
    bb = units["bbox"][labels - 1]
    size = (bb[:, 2] - bb[:, 0] + 1 + 2 * pad_px) * (bb[:, 3] - bb[:, 1] + 1 + 2 * pad_px)
    labels = labels[np.argsort(size, kind="stable")]
    size = np.sort(size, kind="stable")
    parts = []
    for chunk in _chunks(labels, size, _CHUNK_PIXELS):
        found = _deblend_chunk(seg, units, views, chunk, radii_mm, max_components,
                               gain, noise_factor, min_visible, min_radius_px, pad_px)
        if found is not None:
            parts.append(found)
    if not parts:
        return empty
    out = pd.concat(parts, ignore_index=True)
    return out.sort_values(["view", "region"], kind="stable", ignore_index=True)


def _chunks(labels: np.ndarray, size: np.ndarray, budget: int):
    """Consecutive groups of ``labels`` (sorted by their box ``size``, px) whose count
    times largest size stays within ``budget`` (at least one label per group)."""
    i0 = 0
    n = len(labels)
    while i0 < n:
        j = i0 + 1
        while j < n and (j + 1 - i0) * size[j] <= budget:
            j += 1
        yield labels[i0:j]
        i0 = j


def _piece_init(seg: Segmentation, units: dict, labels: np.ndarray, k: int,
                p_fallback: np.ndarray) -> np.ndarray:
    """Initial ``k``-disc parameters from the pieces of units cut into exactly ``k``
    pieces (their centroids and equivalent radii); ``p_fallback`` rows elsewhere."""
    p = p_fallback.copy()
    props = seg.props
    parent = units["parent"]
    sel = np.flatnonzero(units["n_pieces"][labels - 1] == k)
    if not len(sel):
        return p
    idx = np.flatnonzero(np.isin(parent, labels[sel]))
    pos = {int(L): j for j, L in enumerate(labels)}
    slot = np.zeros(len(labels), dtype=np.int64)
    for i in idx:
        j = pos[int(parent[i])]
        q = slot[j]
        p[j, 4 * q] = props["row_binary"][i]
        p[j, 4 * q + 1] = props["col_binary"][i]
        p[j, 4 * q + 2] = max(math.sqrt(props["area_px"][i] / math.pi), 1.0)
        p[j, 4 * q + 3] = 0.8
        slot[j] += 1
    return p


def _deblend_chunk(seg, units, views, labels, radii_mm, max_components, gain, noise_factor,
                   min_visible, min_radius_px, pad_px) -> pd.DataFrame | None:
    labels, data = _gather(seg, units, labels, pad_px)
    if data is None:
        return None
    rc, x, w, npx = data
    mm_px = float(seg.mm_per_px)
    r_lim = (max(radii_mm[0] / mm_px, min_radius_px), radii_mm[1] / mm_px)
    i = labels - 1
    view = units["view"][i]
    n_eff = w.sum(axis=1)
    noise_sse = noise_factor * n_eff * seg.noise[view] ** 2
    # K = 1 from the region's moments
    mu_rr, mu_cc, mu_rc = units["mu_rr"][i], units["mu_cc"][i], units["mu_rc"][i]
    r_bin, c_bin = units["row"][i], units["col"][i]
    area = units["area_px"][i]
    a0 = np.maximum(units["peak"][i] - seg.level[view], 1e-6)
    r_cap = 1.5 * r_lim[1] + 2.0
    blur0 = np.full(len(i), 0.8)
    p1 = np.column_stack([r_bin, c_bin, np.sqrt(area / np.pi), blur0, a0, np.zeros(len(i))])
    p1, sse1 = fit_discs(rc, x, w, p1, 1, r_max_px=r_cap, npx=npx)
    # K = 2 (where one disc leaves more than the noise): from the pieces of a region cut
    # in two, otherwise from the second moments (two discs on the major axis)
    j2 = np.flatnonzero(sse1 > noise_sse)
    tr = 0.5 * (mu_rr + mu_cc)
    disc = np.sqrt(0.25 * (mu_rr - mu_cc) ** 2 + mu_rc ** 2)
    l1, l2 = tr + disc, np.maximum(tr - disc, 0.05)
    theta = 0.5 * np.arctan2(2 * mu_rc, mu_cc - mu_rr)  # major axis from +col to +row
    h = np.sqrt(np.maximum(l1 - l2, 0.25))
    er, ec = np.sin(theta), np.cos(theta)
    r2 = np.maximum(2.0 * np.sqrt(l2), 1.0)
    p2 = np.column_stack([r_bin - h * er, c_bin - h * ec, r2, blur0,
                          r_bin + h * er, c_bin + h * ec, r2, blur0, p1[:, 4], p1[:, 5]])
    p2 = _piece_init(seg, units, labels, 2, p2)
    sse2 = np.full(len(i), np.inf)
    p2[j2], sse2[j2] = fit_discs(rc, x, w, p2[j2], 2, r_max_px=r_cap, npx=npx, rows=j2)
    # the best model so far: K discs replace it when they lower its residual by ``gain``
    best_k = np.ones(len(i), dtype=np.int64)
    best_sse = sse1.copy()
    best_p = {}
    pk, ssek, jk = p2, sse2, j2
    for k in range(2, max_components + 1):
        if k > 2:
            # one more disc where the (k-1)-disc fit (accepted or not) leaves the most
            # signal unexplained, or the pieces of a region cut in k
            jk = np.flatnonzero((best_sse > noise_sse) & np.isfinite(ssek))
            if not len(jk):
                break
            prev = pk[jk]
            pos = np.zeros((len(jk), 2))
            _residual_peak(rc, x, w, npx, jk.astype(np.int64), np.ascontiguousarray(prev),
                           k - 1, pos)
            init = np.column_stack([prev[:, :4 * (k - 1)], pos[:, 0], pos[:, 1],
                                    prev[:, 2:4 * (k - 1):4].min(axis=1),
                                    np.full(len(jk), 0.8), prev[:, -2], prev[:, -1]])
            init = _piece_init(seg, units, labels[jk], k, init)
            pk = np.zeros((len(i), 4 * k + 2))
            ssek = np.full(len(i), np.inf)
            pk[jk], ssek[jk] = fit_discs(rc, x, w, init, k, r_max_px=r_cap, npx=npx,
                                         rows=jk)
        if not len(jk):
            break
        ok = np.zeros(len(i), dtype=bool)
        ok[jk] = ssek[jk] < gain * best_sse[jk]
        ok[jk] &= _plausible(pk[jk], k, _centres_in_region(seg, units, labels[jk], pk[jk], k),
                             r_lim, min_visible)
        best_k[ok] = k
        best_sse[ok] = ssek[ok]
        best_p[k] = pk
    rows = []
    for k in range(2, max_components + 1):
        sel = np.flatnonzero(best_k == k)
        if not len(sel):
            continue
        row, col, rad, _, a, _ = _unpack(best_p[k][sel], k)
        for q in range(k):
            rows.append(pd.DataFrame({
                "view": view[sel], "row": row[:, q], "col": col[:, q], "rad": rad[:, q],
                "contrast": a, "region": labels[sel], "n_components": k}))
    if not rows:
        return None
    d = pd.concat(rows, ignore_index=True)
    v = d["view"].to_numpy(np.int64)
    s, t = views.st_of_pixel(d["row"].to_numpy(), d["col"].to_numpy())
    uv = np.asarray(views.uv_mm, float)
    rad = d["rad"].to_numpy()
    area_px = np.pi * rad ** 2
    n_r, n_c = seg.labels.shape[1:]
    out = pd.DataFrame({
        "view": v, "u_mm": uv[v, 0], "v_mm": uv[v, 1], "row": d["row"], "col": d["col"],
        "s_mm": s, "t_mm": t, "area_px": np.rint(area_px).astype(np.int64),
        "area_mm2": area_px * mm_px ** 2, "radius_mm": rad * mm_px, "eccentricity": 0.0,
        "orientation_deg": 0.0,
        "bbox_r0": np.clip(np.floor(d["row"] - rad), 0, n_r - 1).astype(np.int64),
        "bbox_c0": np.clip(np.floor(d["col"] - rad), 0, n_c - 1).astype(np.int64),
        "bbox_r1": np.clip(np.ceil(d["row"] + rad) + 1, 1, n_r).astype(np.int64),
        "bbox_c1": np.clip(np.ceil(d["col"] + rad) + 1, 1, n_c).astype(np.int64),
        "row_binary": d["row"], "col_binary": d["col"], "contrast": d["contrast"],
        "region": d["region"].astype(np.int64), "n_components": d["n_components"],
    })
    out["deblended"] = True
    return out
