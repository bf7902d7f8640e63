"""Particle images in perspective views (Hall (2019) Chapter V.B.i, Appendix C Table 12).

:func:`find_particle_images` finds, in every perspective view, the connected regions of a
thresholded image that are particle images, and returns their light-field coordinates
``(u, v, s_m, t_m)`` with their size and shape. Per view, as ``findParticleImages.m`` of
Hall (2019):

1. subtract an averaging (box) filter of ``threshold_window_px`` from the view (NaN-aware:
   pixels outside the microlens array are left out of every window mean);
2. Otsu threshold (scikit-image ``threshold_otsu`` on the view's 256-bin histogram);
3. connected regions (8-connected within a view);
4. reject regions whose equivalent radius (from the area) or eccentricity is outside the
   limits, and regions touching the view border or the NaN area (partial images).

Additions to Hall (2019), each measured on the simulator (``tests/test_segment.py``):

* The polarity (dark particles on a bright background, as backlit, or bright on dark) is
  detected once for all views from the skewness of the flattened intensities.
* A noise floor: the threshold of a view is at least ``min_snr`` robust noise standard
  deviations (1.4826 x MAD) above its background level (median). Otsu always splits a
  histogram in two, so a view with no particle would otherwise be cut through its noise;
  in views with particles the Otsu level lies far above this floor. And a local test:
  the mean signal of a region must be at least ``min_snr`` robust noise deviations of a
  ring of background pixels around it (the noise of the outer views grows towards the
  aperture edge, where the white image is dim, and made noise blobs there).
* Regions smaller than ``min_area_px`` (no meaningful shape) are dropped.
* Centroid estimators: ``"binary"`` (Hall (2019): mean of the region's pixel coordinates) and
  ``"weighted"`` (the default, the more accurate): the centroid of the background-
  subtracted signal (relative to the view's background level, clipped at zero) over the
  region grown by ``grow_px`` pixels (pixels as near another region are left out), so the
  blurred edge of the image counts in proportion to its signal rather than through the
  all-or-nothing threshold. Measured on noisy simulated backlit spheres (800 x 600 px
  rig, |z| <= 15 mm): per-particle scatter about 0.03-0.06 view px (weighted) against
  0.06-0.10 px (binary); figures in the tests and ``benchmarks/bench_segment_cluster.py``.

Implementation: the per-pixel work (NaN-aware box mean by summed-area tables, histograms,
region moments and bounding boxes, partial-image test, weighted sums) runs in numba
kernels over the whole view stack, parallel over views (or regions); region properties
are computed from the moments with the definitions of ``skimage.measure.regionprops``
(area, centroid, eccentricity; checked against it in the tests), since
``regionprops_table`` loops over regions in Python (~0.1 s per 470 x 310 view with 400
regions, i.e. seconds per frame).

Coordinates: ``row``, ``col`` are fractional view pixels (centre of pixel ``[0, 0]`` is
``(0, 0)``); ``s_mm, t_mm`` the microlens-plane position of that point
(:meth:`plenoptrack.lightfield.Views.st_of_pixel`); ``u_mm, v_mm`` the view's aperture
coordinates (``docs/conventions.md``).
"""

from __future__ import annotations

import math
import warnings
from dataclasses import dataclass, field
from typing import Literal

import numpy as np
import pandas as pd
from numba import njit, prange

from plenoptrack._shared import otsu_from_histogram
from plenoptrack.errors import PlenoptrackError

Centroid = Literal["weighted", "binary"]

__all__ = ["COLUMNS", "Segmentation", "find_particle_images", "flatten_views", "label_views",
           "region_moments", "segment_views"]

#: Columns of the table returned by :func:`find_particle_images`, in order.
COLUMNS = [
    "view", "u_mm", "v_mm", "row", "col", "s_mm", "t_mm", "area_px", "area_mm2", "radius_mm",
    "eccentricity", "orientation_deg", "bbox_r0", "bbox_c0", "bbox_r1", "bbox_c1",
    "row_binary", "col_binary", "contrast", "region",
]
_INT_COLS = {"view", "area_px", "bbox_r0", "bbox_c0", "bbox_r1", "bbox_c1", "region"}
_NBINS = 256


def _empty(attrs: dict) -> pd.DataFrame:
    df = pd.DataFrame({c: pd.Series(dtype=np.int64 if c in _INT_COLS else np.float64)
                       for c in COLUMNS})
    df.attrs.update(attrs)
    return df


@dataclass
class Segmentation:
    """What :func:`segment_views` found: the particle-image table and the label stack
    it was measured from (for later re-measurement of merged images).

    Attributes
    ----------
    images : DataFrame
        Accepted particle images, :data:`COLUMNS` (see :func:`find_particle_images`);
        ``region`` is the image's label in ``labels``.
    labels : ndarray of int32, shape (n_views, rows, cols) or None
        Region labels ``1..n`` (0 = background) of the thresholded signal, after any
        splitting of merged regions; None when nothing was thresholded.
    signal : ndarray of float32, shape (n_views, rows, cols) or None
        The flattened view signal, particles positive (NaN outside the microlens array).
    props : dict of ndarray
        :func:`region_moments` of every label (index ``k`` is label ``k + 1``), accepted
        or not, and ``parent``: the label of the connected region a label was cut from
        by the splitting of merged regions (itself when not cut).
    level, noise : ndarray, shape (n_views,)
        Background level (median) and robust noise (1.4826 MAD) of ``signal`` per view.
    thresholds : ndarray, shape (n_views,)
        Threshold used per view (NaN: none).
    dark : bool
        Whether the particles are dark on a bright background.
    mm_per_px : float
        Object-space size of a view pixel, mm.
    """

    images: pd.DataFrame
    labels: np.ndarray | None = None
    signal: np.ndarray | None = None
    props: dict = field(default_factory=dict)
    level: np.ndarray = field(default_factory=lambda: np.zeros(0))
    noise: np.ndarray = field(default_factory=lambda: np.zeros(0))
    thresholds: np.ndarray = field(default_factory=lambda: np.zeros(0))
    dark: bool = True
    mm_per_px: float = float("nan")


# ----------------------------------------------------------------------------- kernels


@njit(parallel=True, cache=True)
def _flatten_kernel(img, window, out):  # pragma: no cover - numba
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
            _flatten_view(img, m, window, h0, s, k, out)


@njit(cache=True)
def _flatten_view(img, m, window, h0, s, k, out):  # pragma: no cover - numba
    """View ``m`` of :func:`_flatten_kernel` with the summed-area tables ``s`` (values)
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


@njit(parallel=True, cache=True)
def _histograms(sig, nbins, lo, hi, out):  # pragma: no cover - numba
    """Per view: range ``[lo[m], hi[m]]`` of the finite values of ``sig`` (NaN when there
    are none) and their ``nbins``-bin histogram over it."""
    n_v, n_r, n_c = sig.shape
    for m in prange(n_v):
        a = np.inf
        b = -np.inf
        for r in range(n_r):
            for c in range(n_c):
                x = sig[m, r, c]
                if x == x:
                    if x < a:
                        a = x
                    if x > b:
                        b = x
        if not b > a:
            lo[m] = np.nan
            hi[m] = np.nan
            continue
        lo[m] = a
        hi[m] = b
        scale = nbins / (b - a)
        for r in range(n_r):
            for c in range(n_c):
                x = sig[m, r, c]
                if x == x:
                    k = int((x - a) * scale)
                    if k >= nbins:
                        k = nbins - 1
                    out[m, k] += 1


@njit(parallel=True, cache=True)
def _moments_kernel(lab, sig, n, view, area, sr, sc, srr, scc, src, bbox,
                    peak):  # pragma: no cover - numba
    """Area, raw first / second moments, bounding box and peak signal of labels 1..n.

    The pixels of one label all lie in one view, so views can run in parallel."""
    n_v, n_r, n_c = lab.shape
    for m in prange(n_v):
        for r in range(n_r):
            for c in range(n_c):
                L = lab[m, r, c]
                if L == 0:
                    continue
                i = L - 1
                if area[i] == 0:
                    view[i] = m
                    bbox[i, 0] = r
                    bbox[i, 1] = c
                    bbox[i, 2] = r
                    bbox[i, 3] = c
                    peak[i] = sig[m, r, c]
                area[i] += 1
                sr[i] += r
                sc[i] += c
                srr[i] += r * r
                scc[i] += c * c
                src[i] += r * c
                if c < bbox[i, 1]:
                    bbox[i, 1] = c
                if c > bbox[i, 3]:
                    bbox[i, 3] = c
                bbox[i, 2] = r  # raster order: the last row seen is the largest
                x = sig[m, r, c]
                if x > peak[i]:
                    peak[i] = x


@njit(parallel=True, cache=True)
def _region_pass(lab, sig, idx, view, bbox, reach, grow, level, touch, wsum, wr,
                 wc, mean_sig, ring_noise):  # pragma: no cover - numba
    """For the regions ``idx`` (0-based label numbers): whether a pixel within ``reach``
    (Chebyshev) of the region is outside the view or NaN (a partial image), and the
    signal-weighted sums over the region grown by ``grow`` px (a grown pixel must be
    nearer to no other region)."""
    n_v, n_r, n_c = lab.shape
    for q in prange(len(idx)):
        i = idx[q]
        L = i + 1
        m = view[i]
        r0, c0, r1, c1 = bbox[i, 0], bbox[i, 1], bbox[i, 2], bbox[i, 3]
        lev = level[m]
        bad = False
        if r0 - reach < 0 or c0 - reach < 0 or r1 + reach >= n_r or c1 + reach >= n_c:
            bad = True
        else:
            for r in range(r0 - reach, r1 + reach + 1):
                for c in range(c0 - reach, c1 + reach + 1):
                    if sig[m, r, c] != sig[m, r, c]:
                        # is this NaN pixel within reach of the region?
                        for rr in range(max(r - reach, r0), min(r + reach, r1) + 1):
                            for cc in range(max(c - reach, c0), min(c + reach, c1) + 1):
                                if lab[m, rr, cc] == L:
                                    bad = True
                                    break
                            if bad:
                                break
                    if bad:
                        break
                if bad:
                    break
        touch[q] = bad
        if bad:
            continue
        # mean signal of the region and robust noise of a ring of background around it
        ring_w = grow + 4
        rr0, cc0 = max(r0 - ring_w, 0), max(c0 - ring_w, 0)
        rr1, cc1 = min(r1 + ring_w, n_r - 1), min(c1 + ring_w, n_c - 1)
        buf = np.empty((rr1 - rr0 + 1) * (cc1 - cc0 + 1))
        nb = 0
        ssum = 0.0
        scnt = 0
        for r in range(rr0, rr1 + 1):
            for c in range(cc0, cc1 + 1):
                o = lab[m, r, c]
                x = sig[m, r, c]
                if o == L:
                    ssum += x - lev
                    scnt += 1
                elif o == 0 and x == x and (r < r0 - grow - 1 or r > r1 + grow + 1
                                            or c < c0 - grow - 1 or c > c1 + grow + 1):
                    buf[nb] = x
                    nb += 1
        mean_sig[q] = ssum / max(scnt, 1)
        if nb >= 8:
            ring = buf[:nb]
            med = np.median(ring)
            ring_noise[q] = 1.4826 * np.median(np.abs(ring - med))
        else:
            ring_noise[q] = 0.0
        tw = 0.0
        tr = 0.0
        tc = 0.0
        for r in range(r0 - grow, r1 + grow + 1):
            for c in range(c0 - grow, c1 + grow + 1):
                own = lab[m, r, c]
                if own != L:
                    if own != 0 or grow == 0:
                        continue
                    near_me = False
                    near_other = False
                    for rr in range(r - grow, r + grow + 1):
                        for cc in range(c - grow, c + grow + 1):
                            if rr < 0 or cc < 0 or rr >= n_r or cc >= n_c:
                                continue
                            o = lab[m, rr, cc]
                            if o == L:
                                near_me = True
                            elif o != 0:
                                near_other = True
                    if not near_me or near_other:
                        continue
                x = sig[m, r, c] - lev
                if x > 0:
                    tw += x
                    tr += x * r
                    tc += x * c
        wsum[q] = tw
        wr[q] = tr
        wc[q] = tc


@njit(cache=True)
def _find(parent, x):  # pragma: no cover - numba
    root = x
    while parent[root] != root:
        root = parent[root]
    while parent[x] != root:  # path compression
        nxt = parent[x]
        parent[x] = root
        x = nxt
    return root


@njit(parallel=True, cache=True)
def _label_kernel(sig, thr, lab, counts):  # pragma: no cover - numba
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
                    q = _find(parent, q)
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
            root = _find(parent, i)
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


@njit(cache=True, inline="always")
def _nearest_in_row(gcol, base, c, start, stop, step, best):  # pragma: no cover - numba
    """Smallest ``(cc - c)^2 + gcol[base + cc]^2`` below ``best`` over the columns
    ``cc = start, start + step, ...`` (to ``stop``) of one window row: the search outwards
    from column ``c`` ends where ``(cc - c)^2`` alone reaches the best so far."""
    for cc in range(start, stop, step):
        dc2 = (cc - c) * (cc - c)
        if dc2 >= best:
            break
        g = gcol[base + cc]
        if dc2 + g * g < best:
            best = dc2 + g * g
    return best


@njit(parallel=True, cache=True)
def _split_kernel(lab, idx, view, bbox, h, min_piece, piece, count):  # pragma: no cover
    """Split the regions ``idx`` (0-based label numbers) along the necks of their distance
    transform: the h-maxima watershed of the Euclidean distance to the background.

    Per region (in its bounding-box window): the distance of each pixel to the nearest
    pixel outside the region; pixels are flooded from the highest distance down
    (union-find, 8-connected); when two basins meet, the one with the lower peak is merged
    into the other if its dynamic (peak - meeting level) is below ``h`` px or its area
    below ``min_piece`` px, else they stay apart (the meeting pixel joins the neighbour
    of the largest distance). Writes the piece number (1..k) of every pixel of the region
    into ``piece`` and ``k`` into ``count[q]``."""
    n_v, n_r, n_c = lab.shape
    for q in prange(len(idx)):
        i = idx[q]
        L = i + 1
        m = view[i]
        r0, c0, r1, c1 = bbox[i, 0], bbox[i, 1], bbox[i, 2], bbox[i, 3]
        hr = r1 - r0 + 1
        wc = c1 - c0 + 1
        npx = hr * wc
        # pixels of the region (window coordinates)
        fg = np.empty(npx, dtype=np.int64)
        nf = 0
        for r in range(hr):
            for c in range(wc):
                if lab[m, r0 + r, c0 + c] == L:
                    fg[nf] = r * wc + c
                    nf += 1
        fg = fg[:nf]
        # exact Euclidean distance to the nearest background pixel (the window's outside
        # counts as background): per column the distance to the nearest background row
        # (rows -1 and hr are background), then the minimum over the columns of
        # dc^2 + dr^2, searched outwards from the pixel's column (columns -1 and wc are
        # background throughout)
        gcol = np.empty(npx, dtype=np.int64)
        for c in range(wc):
            last = -1
            for r in range(hr):
                if lab[m, r0 + r, c0 + c] != L:
                    last = r
                    gcol[r * wc + c] = 0
                else:
                    gcol[r * wc + c] = r - last
            nxt = hr
            for r in range(hr - 1, -1, -1):
                if lab[m, r0 + r, c0 + c] != L:
                    nxt = r
                elif nxt - r < gcol[r * wc + c]:
                    gcol[r * wc + c] = nxt - r
        dist = np.full(npx, -1.0)
        for k in range(nf):
            r = fg[k] // wc
            c = fg[k] % wc
            best = min((c + 1) * (c + 1), (wc - c) * (wc - c))
            best = _nearest_in_row(gcol, r * wc, c, c, wc, 1, best)
            best = _nearest_in_row(gcol, r * wc, c, c - 1, -1, -1, best)
            dist[fg[k]] = math.sqrt(best)
        order = np.argsort(-dist[fg], kind="mergesort")
        parent = np.full(npx, -1, dtype=np.int64)
        peak = np.zeros(npx)
        size = np.zeros(npx, dtype=np.int64)
        for o in range(nf):
            p = fg[order[o]]
            e = dist[p]
            r = p // wc
            c = p % wc
            parent[p] = p
            peak[p] = e
            size[p] = 1
            # join the basin of the neighbour of the largest distance (steepest ascent),
            # then test the other neighbouring basins
            best = -1
            best_d = -1.0
            for dr in range(-1, 2):
                for dc in range(-1, 2):
                    rr = r + dr
                    cc = c + dc
                    if rr < 0 or cc < 0 or rr >= hr or cc >= wc or parent[rr * wc + cc] < 0:
                        continue
                    if (rr != r or cc != c) and dist[rr * wc + cc] > best_d:
                        best_d = dist[rr * wc + cc]
                        best = _find_root(parent, rr * wc + cc)
            if best < 0:
                continue
            parent[p] = best
            size[best] += 1
            for dr in range(-1, 2):
                for dc in range(-1, 2):
                    rr = r + dr
                    cc = c + dc
                    if rr < 0 or cc < 0 or rr >= hr or cc >= wc or parent[rr * wc + cc] < 0:
                        continue
                    a = _find_root(parent, rr * wc + cc)
                    b = _find_root(parent, p)
                    if a == b:
                        continue
                    lo, hi = (a, b) if peak[a] < peak[b] else (b, a)
                    if peak[lo] - e < h or size[lo] < min_piece:
                        parent[lo] = hi
                        size[hi] += size[lo]
        # number the basins that remain
        cnt = 0
        lab_of = np.zeros(npx, dtype=np.int64)
        for k in range(nf):
            p = fg[k]
            root = _find_root(parent, p)
            if lab_of[root] == 0:
                cnt += 1
                lab_of[root] = cnt
            piece[m, r0 + p // wc, c0 + p % wc] = lab_of[root]
        count[q] = cnt


@njit(cache=True)
def _relabel_pieces(lab, piece, idx, view, bbox, first):  # pragma: no cover - numba
    """Pieces 2..k of region ``idx[q]`` get labels ``first[q] + 1, ...``; piece 1 keeps
    the region's label. Serial: it visits only the bounding boxes of the split regions
    (< 1 ms per 1.7 MP frame), and the threaded version took 0.5 s longer to compile."""
    for q in range(len(idx)):
        i = idx[q]
        L = i + 1
        m = view[i]
        for r in range(bbox[i, 0], bbox[i, 2] + 1):
            for c in range(bbox[i, 1], bbox[i, 3] + 1):
                if lab[m, r, c] == L:
                    k = piece[m, r, c]
                    if k > 1:
                        lab[m, r, c] = first[q] + k - 1


@njit(cache=True)
def _find_root(parent, x):  # pragma: no cover - numba
    while parent[x] != x:
        parent[x] = parent[parent[x]]
        x = parent[x]
    return x


@njit(cache=True)
def _offset_labels(lab, offsets):  # pragma: no cover - numba
    """``lab[m] += offsets[m]`` where ``lab[m] != 0``, in place. Serial: one pass over
    the labels (~1 ms per 1.7 MP frame, threads saved a few ms at 29 MP) and the threaded
    version took 0.5 s longer to compile."""
    n_v, n_r, n_c = lab.shape
    for m in range(n_v):
        o = offsets[m]
        for r in range(n_r):
            for c in range(n_c):
                if lab[m, r, c] != 0:
                    lab[m, r, c] += o


def label_views(sig: np.ndarray, thresholds: np.ndarray) -> tuple[np.ndarray, int]:
    """Label the 8-connected regions of ``sig > thresholds[view]`` in each view.

    Parameters
    ----------
    sig : ndarray of float32, shape (n_views, rows, cols)
        Signal (particles positive); NaN pixels are background.
    thresholds : ndarray, shape (n_views,)
        Per-view threshold (``inf``: nothing in that view).

    Returns
    -------
    lab : ndarray of int32, shape (n_views, rows, cols)
        0 for background, labels ``1..n`` numbered view by view, within a view in the
        raster order of each region's first pixel (the labels of
        ``scipy.ndimage.label`` with a per-view 8-connected structure).
    n : int
    """
    s = np.ascontiguousarray(sig, dtype=np.float32)
    lab = np.empty(s.shape, dtype=np.int32)
    counts = np.zeros(s.shape[0], dtype=np.int64)
    _label_kernel(s, np.asarray(thresholds, dtype=np.float32), lab, counts)
    offsets = np.concatenate([[0], np.cumsum(counts)[:-1]]).astype(np.int32)
    if counts.sum() > np.iinfo(np.int32).max:
        raise PlenoptrackError("too many regions to label")
    _offset_labels(lab, offsets)
    return lab, int(counts.sum())


# ----------------------------------------------------------------------------- helpers


def flatten_views(images: np.ndarray, window_px: int) -> np.ndarray:
    """Subtract a NaN-aware moving average from each view.

    Parameters
    ----------
    images : ndarray, shape (n_views, rows, cols) or (rows, cols)
        View images ``[view, row, col]``; NaN marks pixels outside the microlens array.
    window_px : int
        Side of the square averaging window, view px (``thresholdWindow`` of Hall (2019)).

    Returns
    -------
    ndarray of float32, shape (n_views, rows, cols)
        ``image - mean``, the mean over the valid pixels of the window centred on each
        pixel (clipped to the view; the same as a normalised convolution with zero
        padding); NaN where the input is NaN.
    """
    img = np.ascontiguousarray(images, dtype=np.float32)
    if img.ndim == 2:
        img = img[None]
    out = np.empty_like(img)
    _flatten_kernel(img, int(window_px), out)
    return out


def _otsu_per_view(sig: np.ndarray) -> np.ndarray:
    """Otsu threshold of each view's finite values: Otsu on the 256-bin histogram over
    the view's range (what skimage's ``threshold_otsu(values)`` computes)."""
    n = sig.shape[0]
    lo, hi = np.empty(n), np.empty(n)
    hist = np.zeros((n, _NBINS), dtype=np.int64)
    _histograms(sig, _NBINS, lo, hi, hist)
    ok = np.isfinite(lo)
    out = np.full(n, np.nan)
    for m in np.flatnonzero(ok):
        width = hi[m] - lo[m]
        centres = lo[m] + width * (np.arange(_NBINS) + 0.5) / _NBINS
        if np.count_nonzero(hist[m]) < 2:
            continue
        out[m] = otsu_from_histogram(hist[m], centres)
    return out


@njit(parallel=True, cache=True)
def _level_kernel(sig, stride, med, mad):  # pragma: no cover - numba
    """Per view: median and median absolute deviation of the finite values of
    ``sig[m, ::stride, ::stride]`` (NaN when there are none), as float32 arithmetic
    gives them (``np.nanmedian`` of the float32 values): the middle pair's mean and the
    deviations are exact in float64 and rounded once to float32."""
    n_v, n_r, n_c = sig.shape
    for m in prange(n_v):
        buf = np.empty(((n_r + stride - 1) // stride) * ((n_c + stride - 1) // stride))
        nb = 0
        for r in range(0, n_r, stride):
            for c in range(0, n_c, stride):
                x = sig[m, r, c]
                if x == x:
                    buf[nb] = x
                    nb += 1
        if nb == 0:
            med[m] = np.nan
            mad[m] = np.nan
            continue
        vals = buf[:nb]
        md = np.float32(np.median(vals))
        for i in range(nb):
            buf[i] = np.float32(abs(vals[i] - md))
        med[m] = md
        mad[m] = np.float32(np.median(buf[:nb]))


def _robust_level(sig: np.ndarray, stride: int = 3) -> tuple[np.ndarray, np.ndarray]:
    """Per-view background level (median) and noise (1.4826 MAD) of the flattened signal
    from a strided subsample of the pixels (NaN ignored)."""
    s = np.ascontiguousarray(sig, dtype=np.float32)
    med = np.empty(s.shape[0])
    mad = np.empty(s.shape[0])
    _level_kernel(s, int(stride), med, mad)
    return med, 1.4826 * mad


def region_moments(lab: np.ndarray, n: int | None = None,
                   sig: np.ndarray | None = None) -> dict[str, np.ndarray]:
    """Region properties of labels ``1..n`` of a label stack ``[view, row, col]``.

    Parameters
    ----------
    lab : ndarray of int, shape (n_views, rows, cols) or (rows, cols)
        Labels (0 = background); one label must lie in one view.
    n : int, optional
        Number of labels (default ``lab.max()``).
    sig : ndarray, optional
        Signal image of the same shape for ``peak`` (default zeros).

    Returns
    -------
    dict of ndarray, each of length ``n`` (index ``k`` is label ``k + 1``)
        ``view``, ``area_px``, ``row_binary``, ``col_binary`` (mean pixel coordinates),
        ``mu_rr``, ``mu_cc``, ``mu_rc`` (central second moments / area, px^2),
        ``eccentricity`` (``sqrt(1 - l2 / l1)`` of the eigenvalues of the inertia
        tensor, as ``skimage.measure.regionprops``), ``orientation_deg`` (angle of the
        major axis from the ``+col`` (+x) axis towards ``+row`` (+y), degrees in
        ``(-90, 90]``), ``bbox`` (int, ``(n, 4)``: ``r0, c0, r1, c1`` inclusive),
        ``peak`` (largest ``sig`` in the region).
    """
    lab3 = np.ascontiguousarray(lab if lab.ndim == 3 else lab[None])
    if lab3.dtype not in (np.int32, np.int64):
        lab3 = lab3.astype(np.int64)
    n = int(lab3.max()) if n is None else int(n)
    if sig is None:
        sig3 = np.zeros(lab3.shape, dtype=np.float32)
    else:
        sig3 = np.ascontiguousarray(sig if sig.ndim == 3 else sig[None], dtype=np.float32)
    view = np.zeros(n, dtype=np.int64)
    area = np.zeros(n, dtype=np.int64)
    sums = [np.zeros(n) for _ in range(5)]
    bbox = np.zeros((n, 4), dtype=np.int64)
    peak = np.zeros(n, dtype=np.float64)
    _moments_kernel(lab3, sig3, n, view, area, *sums, bbox, peak)
    sr, sc, srr, scc, src = sums
    a = np.maximum(area, 1).astype(np.float64)
    mr, mc = sr / a, sc / a
    mu_rr = np.maximum(srr / a - mr * mr, 0.0)
    mu_cc = np.maximum(scc / a - mc * mc, 0.0)
    mu_rc = src / a - mr * mc
    tr = 0.5 * (mu_rr + mu_cc)
    disc = np.sqrt(0.25 * (mu_rr - mu_cc) ** 2 + mu_rc ** 2)
    l1, l2 = tr + disc, np.maximum(tr - disc, 0.0)
    safe = np.where(l1 > 0, l1, 1.0)
    ecc = np.where(l1 > 0, np.sqrt(np.clip(1.0 - l2 / safe, 0.0, 1.0)), 0.0)
    ori = 0.5 * np.degrees(np.arctan2(2.0 * mu_rc, mu_cc - mu_rr))
    ori = np.where(ori <= -90.0, ori + 180.0, ori)
    return {"view": view, "area_px": area, "row_binary": mr, "col_binary": mc,
            "mu_rr": mu_rr, "mu_cc": mu_cc, "mu_rc": mu_rc, "eccentricity": ecc,
            "orientation_deg": ori, "bbox": bbox, "peak": peak}


#: A region is a candidate for splitting when its polar moment of inertia, relative to
#: that of a disc of the same area, exceeds this (1 for a disc, 1.13 for an ellipse of
#: eccentricity 0.8, 1.5 for two equal touching discs).
_SPLIT_POLAR = 1.15
#: Least dynamic of a distance-transform maximum (px) for it to mark its own particle.
_SPLIT_H_PX = 1.0


def _split_merged(lab: np.ndarray, n: int, props: dict, sig: np.ndarray,
                  min_area_px: int) -> tuple[np.ndarray, int, dict]:
    """Split regions that are touching particle images (see :func:`_split_kernel`).

    Only regions whose normalised polar moment ``2 pi (mu_rr + mu_cc + 1/6) / area``
    (the 1/6 px^2: the pixels' own second moment) exceeds :data:`_SPLIT_POLAR` are
    examined. Pieces 2.. of a split region get new labels ``n + 1, ...``; the moments
    are recomputed, with ``parent``: the label of the region each label was cut from
    (itself if not cut). Returns ``(lab, n, props)`` (``lab`` modified in place)."""
    area = props["area_px"].astype(np.float64)
    polar = 2.0 * np.pi * (props["mu_rr"] + props["mu_cc"] + 1.0 / 6.0) / np.maximum(area, 1)
    cand = np.flatnonzero((polar > _SPLIT_POLAR) & (area >= 3 * min_area_px))
    if not len(cand):
        return lab, n, props
    piece = np.empty(lab.shape, dtype=np.int32)
    count = np.zeros(len(cand), dtype=np.int64)
    _split_kernel(lab, cand.astype(np.int64), props["view"], props["bbox"],
                  float(_SPLIT_H_PX), int(min_area_px), piece, count)
    split = count > 1
    if not split.any():
        return lab, n, props
    idx = cand[split]
    first = n + np.concatenate([[0], np.cumsum(count[split] - 1)[:-1]])
    _relabel_pieces(lab, piece, idx.astype(np.int64), props["view"], props["bbox"],
                    first.astype(np.int64))
    n_new = int(n + (count[split] - 1).sum())
    parent = np.arange(1, n_new + 1, dtype=np.int64)
    parent[n:] = np.repeat(idx + 1, count[split] - 1)
    props = region_moments(lab, n_new, sig)
    props["parent"] = parent
    return lab, n_new, props



# ----------------------------------------------------------------------------- API


def find_particle_images(views, **kwargs) -> pd.DataFrame:
    """Particle images in every perspective view (Hall (2019) Table 12): the ``images``
    table of :func:`segment_views` (same parameters, documented there).

    References
    ----------
    .. [1] E. M. Hall, Development and uncertainty characterization of 3D particle location
       from refocused and perspective shifted plenoptic images, PhD dissertation, Auburn
       University, 2019.
    """
    return segment_views(views, **kwargs).images


def segment_views(
    views,
    *,
    threshold_window_px: int = 100,
    radii_mm: tuple[float, float] = (0.01, 2.0),
    eccentricity: tuple[float, float] = (0.0, 0.8),
    mm_per_px: float | None = None,
    dark: bool | None = None,
    centroid: Centroid = "weighted",
    grow_px: int = 1,
    min_area_px: int = 4,
    min_snr: float = 10.0,
    split_merged: bool = False,
) -> Segmentation:
    """Particle images in every perspective view (Hall (2019) Table 12), with the label stack
    they were measured from.

    Parameters
    ----------
    views : plenoptrack.lightfield.Views
        Perspective views ``images[view, row, col]`` (NaN outside the microlens array)
        with their aperture coordinates ``uv_mm`` and the view-pixel -> ``(s, t)`` mapping.
    threshold_window_px : int
        Side of the averaging window subtracted before thresholding, view px (Hall (2019)
        ``thresholdWindow``, default 100).
    radii_mm : (float, float)
        Accepted equivalent radius ``sqrt(area / pi)`` of a region, object-space mm
        (Hall (2019) ``radii``, default 0.01-2 mm).
    eccentricity : (float, float)
        Accepted eccentricity range (default of Hall (2019): 0-0.8).
    mm_per_px : float, optional
        Object-space size of a view pixel, mm. Default: ``views.step_mm / |M|`` (the
        nominal magnification of the views' camera, exact at ``z = 0``).
    dark : bool, optional
        True: dark particles on a bright background (backlit); False: bright particles;
        None (default): detected once for all views (negative skew of the flattened
        intensities means dark particles).
    centroid : {"weighted", "binary"}
        Which centroid gives ``row, col, s_mm, t_mm`` (the binarised one is always in the
        table as ``row_binary, col_binary``). ``"weighted"`` (default, the more accurate
        on the simulator): signal-weighted over the region grown by ``grow_px``;
        ``"binary"``: the region centroid of Hall (2019).
    grow_px : int
        Growth of each region for the weighted centroid, px (default 1).
    min_area_px : int
        Smallest region kept, px (default 4).
    min_snr : float
        Noise floor of the threshold, in robust noise standard deviations above the
        background level of the view, and the least mean signal of a region in noise
        deviations of the background ring around it (default 10; opaque backlit spheres
        reach 25-40 on the simulator, noise blobs of an empty scene up to ~9).

    split_merged : bool
        Split regions that are two or more touching particle images into one region per
        particle before the radius / eccentricity limits (default False: the behaviour
        of Hall (2019)). Only regions whose shape is far from a disc (normalised polar
        moment of inertia > 1.15) are examined; they are cut along the necks of their
        distance transform (h-maxima watershed, h = 1 px) and each piece gets its own
        centroid, size and shape. Measured (``benchmarks/bench_locate.py``, 3 seeds):
        dense field yield 0.74 -> 0.78 (weighted), sparse 0.83 -> 0.93, resolvable
        spheres 1.0 either way. Off by default: images of two spheres that overlap
        without a neck stay one region, and in ``tests/test_cluster.py`` (seed 2) such
        left-over images then form a cluster of their own.

    Returns
    -------
    Segmentation
        ``images``: one row per accepted particle image, columns :data:`COLUMNS`:
        ``view`` (index into ``views``), ``u_mm, v_mm`` (aperture point of the view),
        ``row, col`` (view px),
        ``s_mm, t_mm`` (microlens plane, mm), ``area_px``, ``area_mm2`` (object space),
        ``radius_mm`` (equivalent radius, object space), ``eccentricity``,
        ``orientation_deg`` (major axis from +x (columns) towards +y (rows), degrees),
        ``bbox_r0, bbox_c0, bbox_r1, bbox_c1`` (view px, end exclusive), ``row_binary,
        col_binary`` (binarised centroid), ``contrast`` (peak background-subtracted signal,
        image units), ``region`` (label in ``labels``). Sorted by view, then position.
        An empty scene gives an empty table with these columns. ``attrs``: ``dark``,
        ``centroid``, ``thresholds`` (per view, NaN for a view without valid pixels), ``mm_per_px``.

    Raises
    ------
    PlenoptrackError
        For bad parameters or view images that are not a 3-D stack.

    References
    ----------
    .. [1] E. M. Hall, Development and uncertainty characterization of 3D particle location
       from refocused and perspective shifted plenoptic images, PhD dissertation, Auburn
       University, 2019.
    """
    imgs = np.asarray(views.images)
    if imgs.ndim != 3:
        raise PlenoptrackError(f"view images must be (n_views, rows, cols), got {imgs.shape}")
    uv = np.asarray(views.uv_mm, dtype=float)
    if len(uv) != imgs.shape[0]:
        raise PlenoptrackError(f"views have {imgs.shape[0]} images but {len(uv)} aperture "
                               "points")
    if centroid not in ("weighted", "binary"):
        raise PlenoptrackError(f"centroid must be 'weighted' or 'binary', got {centroid!r}")
    if not (isinstance(threshold_window_px, (int, np.integer)) and threshold_window_px >= 1):
        raise PlenoptrackError("threshold window must be a positive integer (px), got "
                               f"{threshold_window_px!r}")
    r_lo, r_hi = (float(x) for x in radii_mm)
    e_lo, e_hi = (float(x) for x in eccentricity)
    if not (0 <= r_lo <= r_hi):
        raise PlenoptrackError(f"radius limits must satisfy 0 <= min <= max, got {radii_mm}")
    if not (0 <= e_lo <= e_hi <= 1):
        raise PlenoptrackError("eccentricity limits must satisfy 0 <= min <= max <= 1, got "
                               f"{eccentricity}")
    if grow_px < 0 or min_area_px < 1 or not min_snr >= 0:
        raise PlenoptrackError("grow_px must be >= 0, min_area_px >= 1 and min_snr >= 0")
    if mm_per_px is None:
        cam = views.require_camera()
        mm_per_px = float(views.step_mm / abs(cam.main_lens.magnification))
    mm_per_px = float(mm_per_px)
    if not (math.isfinite(mm_per_px) and mm_per_px > 0):
        raise PlenoptrackError(f"mm_per_px must be positive, got {mm_per_px}")

    sig = flatten_views(imgs, int(threshold_window_px))
    if dark is None:
        step = max(3, int(np.sqrt(sig.size / 2e6)))  # ~2 million values suffice
        sub = sig[:, ::step, ::step]
        vals = sub[np.isfinite(sub)].astype(np.float64)
        dark = bool(np.mean((vals - vals.mean()) ** 3) < 0) if len(vals) > 2 else True
    if dark:
        np.negative(sig, out=sig)  # particles positive
    thr = _otsu_per_view(sig)
    level, noise = _robust_level(sig)
    # a noiseless view (a synthetic or saturated frame) has a noise of 0 and Otsu would
    # cut its rounding errors: the noise is at least 1e-4 of the view's intensity scale
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", RuntimeWarning)
        scale = np.nanmedian(np.abs(imgs[:, ::3, ::3]).reshape(len(imgs), -1), axis=1)
    noise = np.fmax(noise, 1e-4 * np.nan_to_num(scale, nan=0.0))
    thr_used = np.where(np.isfinite(thr), np.fmax(thr, level + min_snr * noise), np.nan)
    attrs = {"dark": bool(dark), "centroid": centroid, "thresholds": thr_used,
             "mm_per_px": mm_per_px}
    seg = Segmentation(_empty(attrs), signal=sig, level=level, noise=noise,
                       thresholds=thr_used, dark=bool(dark), mm_per_px=mm_per_px)
    if not np.isfinite(thr_used).any():
        return seg
    tv = np.where(np.isfinite(thr_used), thr_used, np.inf).astype(np.float32)
    lab, n = label_views(sig, tv)
    seg.labels = lab
    if n == 0:
        return seg
    props = region_moments(lab, n, sig)
    if split_merged:
        lab, n, props = _split_merged(lab, n, props, sig, min_area_px)
    props.setdefault("parent", np.arange(1, n + 1, dtype=np.int64))
    seg.props = props
    radius = np.sqrt(props["area_px"] / np.pi) * mm_per_px
    cand = np.flatnonzero((props["area_px"] >= min_area_px)
                          & (radius >= r_lo) & (radius <= r_hi)
                          & (props["eccentricity"] >= e_lo) & (props["eccentricity"] <= e_hi))
    if not len(cand):
        return seg
    grow = int(grow_px) if centroid == "weighted" else 0
    # partial images: a region (grown by ``grow`` for the weighted centroid) within one
    # pixel of the view border or of an invalid pixel
    reach = grow + 1
    nc = len(cand)
    touch = np.zeros(nc, dtype=np.bool_)
    wsum, wr, wc = np.zeros(nc), np.zeros(nc), np.zeros(nc)
    mean_sig, ring_noise = np.zeros(nc), np.zeros(nc)
    _region_pass(lab, sig, cand.astype(np.int64), props["view"], props["bbox"], reach, grow,
                 level, touch, wsum, wr, wc, mean_sig, ring_noise)
    # local significance: noise blobs where the view is noisy (dim white near the
    # aperture edge of the outer views) have a mean signal of a few local sigmas
    ok = ~touch & (mean_sig >= min_snr * ring_noise)
    if centroid == "weighted":
        ok &= wsum > 0
    kept = cand[ok]
    if not len(kept):
        return seg
    row_b = props["row_binary"][kept]
    col_b = props["col_binary"][kept]
    if centroid == "weighted":
        row, col = wr[ok] / wsum[ok], wc[ok] / wsum[ok]
    else:
        row, col = row_b, col_b
    view = props["view"][kept]
    s, t = views.st_of_pixel(row, col)
    area = props["area_px"][kept]
    bb = props["bbox"][kept]
    df = pd.DataFrame({
        "view": view, "u_mm": uv[view, 0], "v_mm": uv[view, 1], "row": row, "col": col,
        "s_mm": s, "t_mm": t, "area_px": area, "area_mm2": area * mm_per_px ** 2,
        "radius_mm": radius[kept], "eccentricity": props["eccentricity"][kept],
        "orientation_deg": props["orientation_deg"][kept],
        "bbox_r0": bb[:, 0], "bbox_c0": bb[:, 1], "bbox_r1": bb[:, 2] + 1,
        "bbox_c1": bb[:, 3] + 1, "row_binary": row_b, "col_binary": col_b,
        "contrast": props["peak"][kept] - level[view], "region": kept + 1,
    }, columns=COLUMNS)
    if split_merged:  # pieces of split regions carry labels after all others
        df = df.sort_values("view", kind="stable", ignore_index=True)
    df.attrs.update(attrs)
    seg.images = df
    return seg
