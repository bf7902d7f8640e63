"""Compiled kernels of particle segmentation (:mod:`plenoptrack.locate.segment`).

The per-pixel work of :func:`plenoptrack.locate.segment.segment_views` over the whole view
stack, parallel over views (or regions): the per-view histograms (:func:`histograms`) and
robust background level (:func:`level_kernel`), the region moments and bounding boxes
(:func:`moments_kernel`), the partial-image test and the weighted sums of the grown
regions (:func:`region_pass`), and the splitting of merged regions along the necks of
their distance transform (:func:`split_kernel`, :func:`relabel_pieces`). The box mean
and the labelling it shares with dot detection are in :mod:`plenoptrack._shared`. Each
is checked against its SciPy / scikit-image / NumPy counterpart in
``tests/test_segment.py``.
"""

from __future__ import annotations

import math

import numpy as np
from numba import njit, prange

from plenoptrack._shared._regions_kernels import find_root
from plenoptrack.defaults import MAD_TO_SIGMA

__all__ = ["histograms", "level_kernel", "moments_kernel", "nearest_in_row", "region_pass",
           "relabel_pieces", "split_kernel"]


# ----------------------------------------------------------------------------- flatten, levels


@njit(parallel=True, cache=True)
def histograms(sig, nbins, lo, hi, out):  # pragma: no cover - numba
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
def level_kernel(sig, stride, med, mad):  # pragma: no cover - numba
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


# ----------------------------------------------------------------------------- labels


# ----------------------------------------------------------------------------- regions


@njit(parallel=True, cache=True)
def moments_kernel(lab, sig, n, view, area, sr, sc, srr, scc, src, bbox,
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
def region_pass(lab, sig, idx, view, bbox, reach, grow, level, touch, wsum, wr,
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
            ring_noise[q] = MAD_TO_SIGMA * np.median(np.abs(ring - med))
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


# ----------------------------------------------------------------------------- merged regions


@njit(parallel=True, cache=True)
def split_kernel(lab, idx, view, bbox, h, min_piece, start, piece, count):  # pragma: no cover
    """Split the regions ``idx`` (0-based label numbers) along the necks of their distance
    transform: the h-maxima watershed of the Euclidean distance to the background.

    Per region (in its bounding-box window): the distance of each pixel to the nearest
    pixel outside the region; pixels are flooded from the highest distance down
    (union-find, 8-connected); when two basins meet, the one with the lower peak is merged
    into the other if its dynamic (peak - meeting level) is below ``h`` px or its area
    below ``min_piece`` px, else they stay apart (the meeting pixel joins the neighbour
    of the largest distance). Writes the piece number (1..k) of every pixel of region
    ``q`` into its bounding-box window of the flat ``piece`` (row-major, from
    ``start[q]``; the window's other pixels are left as they are) and ``k`` into
    ``count[q]``."""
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
            best = nearest_in_row(gcol, r * wc, c, c, wc, 1, best)
            best = nearest_in_row(gcol, r * wc, c, c - 1, -1, -1, best)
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
                        best = find_root(parent, rr * wc + cc)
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
                    a = find_root(parent, rr * wc + cc)
                    b = find_root(parent, p)
                    if a == b:
                        continue
                    lo, hi = (a, b) if peak[a] < peak[b] else (b, a)
                    if peak[lo] - e < h or size[lo] < min_piece:
                        parent[lo] = hi
                        size[hi] += size[lo]
        # number the basins that remain
        cnt = 0
        lab_of = np.zeros(npx, dtype=np.int64)
        s0 = start[q]
        for k in range(nf):
            p = fg[k]
            root = find_root(parent, p)
            if lab_of[root] == 0:
                cnt += 1
                lab_of[root] = cnt
            piece[s0 + p] = lab_of[root]
        count[q] = cnt


@njit(cache=True, inline="always")
def nearest_in_row(gcol, base, c, start, stop, step, best):  # pragma: no cover - numba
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


@njit(cache=True)
def relabel_pieces(lab, start, piece, idx, view, bbox, first):  # pragma: no cover - numba
    """Pieces 2..k of region ``idx[q]`` (``piece`` as :func:`split_kernel` wrote it) get
    labels ``first[q] + 1, ...``; piece 1 keeps the region's label. Serial: it visits
    only the bounding boxes of the split regions, which threads would not shorten by what
    they add to the compile time."""
    for q in range(len(idx)):
        i = idx[q]
        L = i + 1
        m = view[i]
        r0, c0 = bbox[i, 0], bbox[i, 1]
        wc = bbox[i, 3] - c0 + 1
        s0 = start[q]
        for r in range(r0, bbox[i, 2] + 1):
            for c in range(c0, bbox[i, 3] + 1):
                if lab[m, r, c] == L:
                    k = piece[s0 + (r - r0) * wc + (c - c0)]
                    if k > 1:
                        lab[m, r, c] = first[q] + k - 1
