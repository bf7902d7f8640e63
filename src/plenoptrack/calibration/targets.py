"""Dot-card calibration targets: dot centroids, grid indices, per-view detection.

The calibration target is a square grid of dots (Hall (2019) Appendix B.A; dark dots on
white paper or bright dots on black). For the direct light-field calibration (Hall (2019)
Chapter III.B, Appendix B.B) every dot must be located, in ``(s, t)`` (mm, microlens
plane), in each perspective view, and every detection must carry the grid node ``(i, j)``
of its dot so that the known target position ``(X, Y, Z) = (i * spacing, j * spacing, z)``
can be attached. Hall (2019) asks the user to click a centre and four corner dots; here
the grid is found automatically:

* :func:`find_dots` -- background flattening, polarity detection, Otsu threshold,
  connected regions, rejection of partial dots (image border, outside the microlens
  array), sub-pixel centroids (binarised, as in Hall (2019), or intensity-weighted).
* :func:`associate_grid` -- lattice vectors from nearest-neighbour statistics, origin dot
  nearest the image centre, indices grown outwards with local lattice predictions (works
  on distorted / perspective-foreshortened grids, missing dots, grids cut by the edges).
* :func:`detect_target` -- the grid association done once in the centre view, then
  propagated view by view (nearest neighbour to the prediction from an already matched
  neighbouring view), so one physical dot has one ``(i, j)`` in every view.

Image coordinates: ``row``, ``col`` are (fractional) view pixels, the centre of pixel
``[0, 0]`` is ``(0, 0)``; ``x = col``, ``y = row``. Target frame
(``docs/conventions.md``): ``i`` (X) grows with image column, ``j`` (Y) with image row,
Z away from the camera. The compiled centroid kernel is in :mod:`._targets_kernels`.

References
----------
.. [1] E. M. Hall, Development and uncertainty characterization of 3D particle location
   from refocused and perspective shifted plenoptic images, PhD dissertation, Auburn
   University, 2019.
"""

from __future__ import annotations

import heapq
from collections.abc import Iterator
from typing import Literal

import numpy as np
import pandas as pd
from scipy.spatial import cKDTree

from plenoptrack._shared.background import flatten
from plenoptrack._shared.regions import label
from plenoptrack._shared.threshold import otsu
from plenoptrack.calibration._targets_kernels import weighted_centroids
from plenoptrack.errors import PlenoptrackError

Method = Literal["weighted", "binary"]

__all__ = ["associate_grid", "detect_target", "find_dots", "flatten_background",
           "observation_columns", "partial_mask", "region_boxes"]


def detect_target(
    views,
    *,
    spacing_mm: float,
    z_mm: float,
    origin_px: tuple[float, float] | None = None,
    method: Method = "weighted",
    dark: bool | None = None,
    tol: float = 0.3,
    min_dots: int = 3,
    **find_kw,
) -> pd.DataFrame:
    """Locate and index the dots of a dot card in every perspective view.

    Parameters
    ----------
    views : plenoptrack.lightfield.Views
        Perspective views of one dot-card image (``images[view, row, col]``); needs a
        camera for the millimetre coordinates.
    spacing_mm : float
        Dot spacing of the card, mm.
    z_mm : float
        Depth of the card (target frame, the manifest value), mm.
    origin_px : (float, float), optional
        Sensor position ``(x_px, y_px)`` (micro-image-centre space, px) near the image of
        the origin dot in the centre view. Default: the sensor centre ``((W-1)/2,
        (H-1)/2)`` (``docs/conventions.md``).
    method : {"weighted", "binary"}
        Centroid method of :func:`find_dots`.
    dark : bool, optional
        Dot polarity; None detects it in the centre view and uses it for all views.
    tol : float
        Match tolerance, lattice spacings (grid growth and view-to-view matching).
    min_dots : int
        A view whose dots span fewer than ``min_dots`` indices in i or j is skipped
        (the centre view raises).
    **find_kw
        Passed to :func:`find_dots` (``min_area_px``, ``background_px``, ...).

    Returns
    -------
    DataFrame
        One row per (view, dot): ``view`` (index into ``views``), ``du_px``, ``dv_px``,
        ``u_mm``, ``v_mm`` (aperture plane), ``i``, ``j``, ``row``, ``col`` (view px),
        ``s_mm``, ``t_mm`` (microlens plane), ``X_mm = i * spacing``,
        ``Y_mm = j * spacing``, ``Z_mm = z_mm``. ``attrs``: ``dark``,
        ``skipped_views`` (list of view indices without a usable match).

    Raises
    ------
    PlenoptrackError
        When there is no centre view, or the centre view holds fewer than
        ``min_dots x min_dots`` associated dots (the message names the view).

    Notes
    -----
    The grid association is done once, in the centre view (offset (0, 0)). Views are
    then visited in order of their offset from the centre; each is matched against the
    already matched view nearest in offset: every dot is predicted at its position there
    plus the dot shift per unit view offset (a 2x2 map fitted over all matched views),
    the median residual of a first nearest-neighbour pass corrects the prediction, and a
    second pass keeps detections within ``tol`` spacings (one detection per dot). The
    dots of the views are found on :func:`detect_threads` threads while the views found
    are matched.
    """
    if not (np.isfinite(spacing_mm) and spacing_mm > 0) or not np.isfinite(z_mm):
        raise PlenoptrackError("spacing_mm must be positive and z_mm finite")
    try:
        c = views.view_index(0.0, 0.0)
    except PlenoptrackError as exc:
        raise PlenoptrackError("the views have no centre view (offset 0, 0)") from exc
    rows, cols = views.shape
    if origin_px is None:
        h, w = views.grid.image_shape
        origin_px = ((w - 1) / 2.0, (h - 1) / 2.0)
    ox = (float(origin_px[0]) - views.x0_px) / views.step_px
    oy = (float(origin_px[1]) - views.y0_px) / views.step_px
    label = _view_label(views, c)
    d0 = find_dots(views.images[c], dark=dark, method=method, **find_kw)
    dark = d0.attrs["dark"]
    if len(d0) < min_dots * min_dots:
        raise PlenoptrackError(f"{label}: found {len(d0)} dots, need at least "
                               f"{min_dots}x{min_dots}")
    try:
        g = associate_grid(d0[["col", "row"]].to_numpy(), origin_xy=(ox, oy),
                           image_centre_xy=((cols - 1) / 2.0, (rows - 1) / 2.0), tol=tol)
    except PlenoptrackError as exc:
        raise PlenoptrackError(f"{label}: {exc.reason}") from exc
    if len(g) < min_dots * min_dots or g.i.nunique() < min_dots or g.j.nunique() < min_dots:
        raise PlenoptrackError(f"{label}: only {len(g)} dots fit a grid, need at least "
                               f"{min_dots}x{min_dots}")
    spacing_px = float(np.mean(np.linalg.norm(g.attrs["lattice_px"], axis=1)))
    keys = list(zip(g.i.to_numpy(), g.j.to_numpy(), strict=True))
    nd = len(keys)
    n_v = views.n_views
    P = np.full((n_v, nd, 2), np.nan)  # matched (x, y) per view, dot
    P[c] = g[["x", "y"]].to_numpy()
    offs = np.asarray(views.offsets_px, dtype=float)
    done = [c]
    skipped = []
    # the shift per unit view offset is a least-squares fit through 0 over the dots of all
    # matched views; every dot of view q contributes the row offs[q] - offs[c], so the
    # tall system is kept compressed, one row per view: sqrt(n_q) times the offset and
    # the mean shift of its n_q dots (the same minimiser and singular values)
    comp_o, comp_p, n_rows = [], [], 0
    order = [m for m in sorted(range(n_v), key=lambda m: (np.hypot(*offs[m]), m)) if m != c]
    found = _find_in_views(views.images, order, dark=dark, method=method, **find_kw)
    for m, d in zip(order, found, strict=True):
        if d is None:  # (almost) no valid pixels: an outer view off the MLA
            skipped.append(m)
            continue
        if len(d) == 0:
            skipped.append(m)
            continue
        det = d[["col", "row"]].to_numpy()
        if comp_o:
            Rm = np.linalg.lstsq(np.array(comp_o), np.array(comp_p),
                                 rcond=np.finfo(float).eps * max(n_rows, 2))[0]
        else:
            Rm = np.zeros((2, 2))
        dist_o = np.hypot(*(offs[done] - offs[m]).T)
        parent = done[int(np.argmin(dist_o))]
        have = np.isfinite(P[parent, :, 0])
        pred = P[parent] + (offs[m] - offs[parent]) @ Rm
        # dots the parent missed: predict from the centre view
        pred[~have] = P[c, ~have] + (offs[m] - offs[c]) @ Rm
        tree = cKDTree(det)
        dd, kk = tree.query(pred, k=1)
        close = dd < 0.45 * spacing_px
        if close.sum() < 3:
            skipped.append(m)
            continue
        pred = pred + np.median(det[kk[close]] - pred[close], axis=0)
        dd, kk = tree.query(pred, k=1)
        # one detection per dot: keep the closest claimant (the first of equals)
        cand = np.flatnonzero(dd < tol * spacing_px)
        cand = cand[np.lexsort((cand, dd[cand], kk[cand]))]
        sel = np.sort(cand[np.r_[True, kk[cand][1:] != kk[cand][:-1]]] if len(cand)
                      else cand)
        if len(sel) < min_dots * min_dots:
            skipped.append(m)
            continue
        P[m, sel] = det[kk[sel]]
        done.append(m)
        n_q = len(sel)
        root = np.sqrt(n_q)
        comp_o.append(root * (offs[m] - offs[c]))
        comp_p.append(root * (P[m, sel] - P[c, sel]).mean(axis=0))
        n_rows += n_q
    ij = np.array(keys, dtype=np.int64)
    vd = np.array(sorted(done), dtype=np.int64)
    rv, dot = np.nonzero(np.isfinite(P[vd, :, 0]))  # view by view, dots in index order
    mv = vd[rv]
    out = pd.DataFrame(observation_columns(views, mv, ij[dot, 0], ij[dot, 1], P[mv, dot, 1],
                                           P[mv, dot, 0], spacing_mm=spacing_mm, z_mm=z_mm),
                       copy=False)
    out.attrs.update(dark=bool(dark), skipped_views=sorted(skipped))
    return out


def observation_columns(views, view: np.ndarray, i: np.ndarray, j: np.ndarray,
                        row: np.ndarray, col: np.ndarray, *, spacing_mm: float,
                        z_mm: float) -> dict[str, np.ndarray]:
    """The columns of :func:`detect_target`'s table from its dots.

    Parameters
    ----------
    views : plenoptrack.lightfield.Views
        The views' geometry (offsets, aperture and microlens-plane millimetres; no images
        needed).
    view, i, j : ndarray of int, shape (N,)
        View index and grid node of each detection.
    row, col : ndarray of float, shape (N,)
        Its position, view px.
    spacing_mm, z_mm : float
        Dot spacing and card depth, mm.

    Returns
    -------
    dict of str to ndarray
        ``view, du_px, dv_px, u_mm, v_mm, i, j, row, col, s_mm, t_mm, X_mm, Y_mm, Z_mm``.
    """
    offs = np.asarray(views.offsets_px, dtype=float)
    uv = views.uv_mm
    s, t = views.st_of_pixel(row, col)
    return {
        "view": view, "du_px": offs[view, 0], "dv_px": offs[view, 1],
        "u_mm": uv[view, 0], "v_mm": uv[view, 1],
        "i": i, "j": j, "row": row, "col": col, "s_mm": s, "t_mm": t,
        "X_mm": i * float(spacing_mm), "Y_mm": j * float(spacing_mm),
        "Z_mm": np.full(len(view), float(z_mm)),
    }


def find_dots(
    view_image: np.ndarray,
    *,
    dark: bool | None = None,
    method: Method = "weighted",
    min_area_px: int = 4,
    max_area_px: int | None = None,
    background_px: int | None = None,
    grow_px: int = 2,
    local_level: bool = True,
) -> pd.DataFrame:
    """Find the dots of a dot-card image and their sub-pixel centroids.

    Parameters
    ----------
    view_image : ndarray, shape (rows, cols)
        A perspective view (or any image) indexed ``[row, col]``; NaN marks pixels outside
        the microlens array.
    dark : bool, optional
        True: dark dots on a bright card; False: bright dots on a dark card; None
        (default): decided from the image (the dots are the minority tail of the
        flattened intensity distribution: negative skew means dark dots).
    method : {"weighted", "binary"}
        ``"binary"``: centroid of the thresholded region (the region-finding approach of
        Hall (2019)). ``"weighted"`` (default, more accurate on the simulator, see
        ``tests/test_targets.py``): centroid weighted by the local contrast (flattened
        intensity relative to the card level, clipped at zero) over the region dilated
        by ``grow_px`` pixels.
    min_area_px, max_area_px : int
        Accepted thresholded region areas, px (default maximum: no limit).
    background_px : int, optional
        Averaging window of the background flattening, px (default
        ``max(15, min(rows, cols) // 3)``, odd).
    grow_px : int
        Dilation of each region for the weighted centroid, px.
    local_level : bool
        Weighted centroid: measure the contrast against a plane fitted to the card pixels
        of a ring around each dot (default; removes residual background gradients, e.g.
        beside a dark surround) rather than against the global card level.

    Returns
    -------
    DataFrame
        One row per accepted dot: ``row``, ``col`` (view px), ``area_px`` (thresholded
        area), ``contrast`` (peak contrast in flattened units). Regions touching the
        image border or the NaN area (partial dots), or whose dilated region does, are
        rejected. ``attrs``: ``dark`` (bool), ``threshold``, ``method``.

    Raises
    ------
    PlenoptrackError
        For a non-2-D image, an unknown method or an image without valid pixels.
    """
    from scipy import ndimage

    img = np.asarray(view_image, dtype=np.float64)
    if img.ndim != 2:
        raise PlenoptrackError(f"dot image must be 2-D, got shape {img.shape}")
    if method not in ("weighted", "binary"):
        raise PlenoptrackError(f"centroid method must be 'weighted' or 'binary', got {method!r}")
    if min_area_px < 1 or grow_px < 0:
        raise PlenoptrackError("min_area_px must be >= 1 and grow_px >= 0")
    rows, cols = img.shape
    size = background_px if background_px is not None else max(15, min(rows, cols) // 3)
    size = int(size) | 1
    flat = flatten_background(img, size)
    valid = np.isfinite(flat)
    empty = pd.DataFrame({"row": [], "col": [], "area_px": [], "contrast": []})
    if valid.sum() < 16:
        raise PlenoptrackError("dot image has fewer than 16 valid pixels")
    if dark is None:
        vals = flat[valid]
        med, mean = np.median(vals), vals.mean()
        m3 = np.mean((vals - mean) ** 3)
        dark = bool(m3 < 0) if abs(mean - med) < 1e-12 else bool(mean < med)
        del vals
    sig = np.negative(flat, out=flat) if dark else flat  # dots positive (flat is ours)
    sv = sig[valid]
    if np.ptp(sv) <= 0:
        empty.attrs.update(dark=dark, threshold=np.nan, method=method)
        return empty
    thr = otsu(sv)
    below = sv[sv <= thr]
    card_level = float(np.median(below, overwrite_input=True)) if len(below) else 0.0
    del below
    lab3, n_lab = label(sig[None], [thr])  # NaN (invalid) pixels are background
    lab = lab3[0]
    if n_lab == 0:
        empty.attrs.update(dark=dark, threshold=thr, method=method)
        return empty
    idx = np.arange(1, n_lab + 1)
    g = grow_px if method == "weighted" else 0
    # partial dots: the region grown by g + 1 px meets the NaN area or the image frame
    if method == "binary":
        bbox, area, partial = region_boxes(lab, n_lab, partial_mask(valid, g))
    else:  # the weighted centroids' windows flag them (the same test, per region)
        bbox, area, _ = region_boxes(lab, n_lab)
    keep = area >= min_area_px
    if max_area_px is not None:
        keep &= area <= max_area_px
    if method == "binary":
        keep &= ~partial
        rr_img, cc_img = np.indices(img.shape, dtype=np.float64)
        rr = ndimage.mean(rr_img, lab, idx)
        cc = ndimage.mean(cc_img, lab, idx)
        contrast = ndimage.maximum(sig, lab, idx) - card_level
    else:
        # each region grown by g px (cityblock, never into another region); the card level
        # under it from a plane fitted to the card pixels g+1 .. g+4 px around it
        kk = np.flatnonzero(keep)
        res = weighted_centroids(np.where(valid, sig, np.nan), lab.astype(np.int64), bbox,
                                 kk.astype(np.int64), int(g), bool(local_level),
                                 float(card_level))
        rr = np.full(n_lab, np.nan)
        cc = np.full(n_lab, np.nan)
        contrast = np.zeros(n_lab)
        tot = np.zeros(n_lab)
        rr[kk], cc[kk], contrast[kk], tot[kk] = res[:, :4].T
        keep[kk[res[:, 4] > 0]] = False
        keep &= tot > 0
    df = pd.DataFrame({"row": rr[keep], "col": cc[keep], "area_px": area[keep].astype(int),
                       "contrast": np.asarray(contrast, dtype=float)[keep]})
    df.attrs.update(dark=dark, threshold=thr, method=method)
    return df


def associate_grid(
    centroids_xy: np.ndarray,
    *,
    origin_xy: tuple[float, float] | None = None,
    image_centre_xy: tuple[float, float] | None = None,
    tol: float = 0.3,
) -> pd.DataFrame:
    """Assign grid nodes ``(i, j)`` to detected dot centroids, without user input.

    Parameters
    ----------
    centroids_xy : array_like, shape (N, 2)
        Dot positions ``(x, y) = (col, row)``, px.
    origin_xy : (float, float), optional
        The dot nearest this point becomes node (0, 0). Default: ``image_centre_xy``.
    image_centre_xy : (float, float), optional
        Image centre, px; default the centre of the dots' bounding box.
    tol : float
        A dot is accepted at a node when it lies within ``tol`` lattice spacings of the
        node's prediction.

    Returns
    -------
    DataFrame
        One row per associated dot: ``dot_index`` (row number in ``centroids_xy``), ``x``,
        ``y``, ``i``, ``j`` (int). ``i`` grows along the lattice vector nearest +x
        (columns), ``j`` along the one nearest +y (rows). Dots that fit no node are left
        out. ``attrs["lattice_px"]``: the global lattice vectors (rows a1, a2), px.

    Notes
    -----
    The lattice vectors are the medians of the nearest-neighbour displacements along the
    two grid directions (the direction from the circular mean of 4x the displacement
    angles), so missing dots do not disturb them. Indices then grow outwards from the
    origin, nearest nodes first; each unassigned neighbour node is predicted by a local
    affine fit (position = c + i a1 + j a2) to the assigned dots within two nodes, or from
    the current dot and the global vectors when fewer than three are known, and takes
    the nearest free dot within the tolerance. Distortion and perspective
    foreshortening that change the spacing slowly across the grid are followed.
    """
    xy = np.asarray(centroids_xy, dtype=float)
    if xy.ndim != 2 or xy.shape[1] != 2 or not np.isfinite(xy).all():
        raise PlenoptrackError("centroids must be a finite (N, 2) array of (x, y) px")
    if len(xy) < 4:
        raise PlenoptrackError(f"need at least 4 dots to find the grid, got {len(xy)}")
    a = _lattice_vectors(xy)
    spacing = float(np.mean(np.linalg.norm(a, axis=1)))
    if image_centre_xy is None:
        image_centre_xy = tuple(0.5 * (xy.min(axis=0) + xy.max(axis=0)))
    o = np.asarray(origin_xy if origin_xy is not None else image_centre_xy, dtype=float)
    tree = cKDTree(xy)
    start = int(tree.query(o)[1])
    xyl = xy.tolist()  # Python floats: the growth below is one node at a time
    node_of = {(0, 0): start}
    pos = {(0, 0): xyl[start]}
    taken = np.zeros(len(xy), dtype=bool)
    taken[start] = True
    heap = [(0, 0, 0)]
    seen = {(0, 0)}
    limit = tol * spacing
    while heap:
        _, i, j = heapq.heappop(heap)
        if (i, j) not in node_of:
            continue
        for di, dj in ((1, 0), (-1, 0), (0, 1), (0, -1)):
            n = (i + di, j + dj)
            if n in node_of:
                continue
            known = [(p, q) for p in range(n[0] - 2, n[0] + 3) for q in range(n[1] - 2, n[1] + 3)
                     if (p, q) in pos]
            pred = _local_affine(known, pos, n) if len(known) >= 3 else None
            if pred is None:
                step = a[0] * di + a[1] * dj
                back = (i - di, j - dj)
                if back in pos:  # local vector along this direction
                    step = np.subtract(pos[(i, j)], pos[back])
                pred = pos[(i, j)] + step
            dist, k = tree.query(pred, k=2)
            for dd, kk in zip(dist.tolist(), k.tolist(), strict=True):
                if dd > limit or kk >= len(xy):
                    break
                if not taken[kk]:
                    node_of[n] = kk
                    pos[n] = xyl[kk]
                    taken[kk] = True
                    if n not in seen:
                        seen.add(n)
                        heapq.heappush(heap, (n[0] ** 2 + n[1] ** 2, n[0], n[1]))
                    break
    items = sorted(node_of.items(), key=lambda t: t[1])
    df = pd.DataFrame({
        "dot_index": np.array([t[1] for t in items], dtype=np.int64),
        "x": xy[[t[1] for t in items], 0],
        "y": xy[[t[1] for t in items], 1],
        "i": np.array([t[0][0] for t in items], dtype=np.int64),
        "j": np.array([t[0][1] for t in items], dtype=np.int64),
    })
    df.attrs["lattice_px"] = a
    return df


def partial_mask(valid: np.ndarray, grow_px: int) -> np.ndarray:
    """Pixels within ``grow_px + 1`` cityblock steps of an invalid pixel or of the image
    frame: a dot with a pixel there is partial (:func:`find_dots`).

    Parameters
    ----------
    valid : ndarray of bool, shape (rows, cols)
        Finite pixels.
    grow_px : int
        Growth of the regions for their centroids, px.

    Returns
    -------
    ndarray of bool, shape (rows, cols)
    """
    from scipy import ndimage

    struct = ndimage.generate_binary_structure(2, 1)
    bad = np.pad(~valid, 1, constant_values=True)
    return ndimage.binary_dilation(bad, struct, iterations=int(grow_px) + 1)[1:-1, 1:-1]


def region_boxes(lab: np.ndarray, n_lab: int, mask: np.ndarray | None = None
                 ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Bounding box, area and whether it holds a ``mask`` pixel, of every region of a
    label image, from one sort of its labelled pixels.

    What ``scipy.ndimage.find_objects(lab)`` (the boxes), ``numpy.bincount(lab)`` (the
    areas) and ``scipy.ndimage.maximum(mask, lab, 1 .. n_lab)`` (the flags) give
    (``tests/test_targets.py``), without a Python object per region.

    Parameters
    ----------
    lab : ndarray of int, shape (rows, cols)
        Labels ``1 .. n_lab`` (0: background).
    n_lab : int
        Number of regions.
    mask : ndarray of bool, shape (rows, cols), optional
        (None: ``hit`` is all False.)

    Returns
    -------
    bbox : ndarray of int64, shape (n_lab, 4)
        ``row0, col0, row1, col1`` of region ``L = 1 ..`` in row ``L - 1``, px (the
        stops exclusive, as the slices of ``find_objects``; zeros for a label without
        pixels).
    area : ndarray of int64, shape (n_lab,)
        Pixels of each region.
    hit : ndarray of bool, shape (n_lab,)
        Whether a pixel of the region is set in ``mask``.
    """
    flat = lab.ravel()
    pix = np.flatnonzero(flat)
    lv = flat[pix]
    order = np.argsort(lv, kind="stable")  # stable: raster order within each region
    pix, lv = pix[order], lv[order].astype(np.int64)
    starts = np.flatnonzero(np.r_[True, lv[1:] != lv[:-1]]) if len(lv) else np.zeros(0, int)
    stops = np.r_[starts[1:], len(lv)]
    rows, cols = np.divmod(pix, lab.shape[1])
    slot = lv[starts] - 1
    bbox = np.zeros((n_lab, 4), dtype=np.int64)
    area = np.zeros(n_lab, dtype=np.int64)
    hit = np.zeros(n_lab, dtype=bool)
    if len(starts):
        bbox[slot, 0] = rows[starts]
        bbox[slot, 1] = np.minimum.reduceat(cols, starts)
        bbox[slot, 2] = rows[stops - 1] + 1
        bbox[slot, 3] = np.maximum.reduceat(cols, starts) + 1
        area[slot] = stops - starts
        if mask is not None:
            hit[slot] = np.logical_or.reduceat(mask.ravel()[pix], starts)
    return bbox, area, hit


def flatten_background(image: np.ndarray, size_px: int) -> np.ndarray:
    """Subtract a large moving average (NaN-aware) from an image, in float64: the box mean
    of particle segmentation (:func:`plenoptrack._shared.background.flatten`).

    Parameters
    ----------
    image : ndarray, shape (rows, cols)
        View image; NaN marks invalid pixels (outside the microlens array).
    size_px : int
        Side of the square averaging window, px; it should span a few dot spacings.

    Returns
    -------
    ndarray of float64, shape (rows, cols)
        ``image - mean`` where the mean is taken over the valid pixels of the window
        (normalised convolution); NaN where the input is NaN.
    """
    return flatten(np.asarray(image, dtype=np.float64), size_px)


# ----------------------------------------------------------------------------- helpers


def _find_in_views(images: np.ndarray, which: list[int], **find_kw) -> Iterator:
    """:func:`find_dots` of the views ``which`` of ``images``, yielded in that order (None
    for a view it refuses), found on :func:`detect_threads` threads while the caller
    matches the views already found: the views are independent, and the work releases
    the GIL for most of its time (NumPy, the compiled kernels)."""

    def one(m: int) -> pd.DataFrame | None:
        try:
            return find_dots(images[m], **find_kw)
        except PlenoptrackError:
            return None

    n = detect_threads()
    if n <= 1 or len(which) < 2:
        yield from map(one, which)
        return
    from concurrent.futures import ThreadPoolExecutor

    with ThreadPoolExecutor(n, thread_name_prefix="find_dots") as ex:
        yield from ex.map(one, which)


def detect_threads() -> int:
    """Threads that find the dots of the views of a card: numba's thread count (the
    ``NUMBA_NUM_THREADS`` limit the batch workers set as well), 1 where numba's threading
    layer is its ``workqueue``, which must not be entered from two threads at once."""
    import numba

    try:
        if numba.threading_layer() == "workqueue":
            return 1
    except ValueError:  # no parallel kernel has run yet: the layer is not chosen
        return 1
    return max(1, int(numba.get_num_threads()))


def _local_affine(known: list[tuple[int, int]], pos: dict, node: tuple[int, int]
                  ) -> tuple[float, float] | None:
    """Position ``(x, y)`` px predicted at grid node ``node`` by the least-squares affine
    map ``position = c + i a1 + j a2`` of the nodes ``known`` (at least 3) and their
    positions ``pos``; None when the known nodes are collinear (rank < 2).

    The 3 x 3 normal equations of ``[1, i, j]`` are integer, so the rank test (the
    Cauchy-Schwarz determinant of the centred indices) and the weights of the
    prediction are exact; it is the fit ``numpy.linalg.lstsq`` makes, to rounding."""
    n = len(known)
    si = sj = sii = sjj = sij = 0
    sx = sy = six = siy = sjx = sjy = 0.0
    for p, q in known:
        x, y = pos[(p, q)]
        si += p
        sj += q
        sii += p * p
        sjj += q * q
        sij += p * q
        sx += x
        sy += y
        six += p * x
        siy += p * y
        sjx += q * x
        sjy += q * y
    cii, cjj, cij = n * sii - si * si, n * sjj - sj * sj, n * sij - si * sj
    if cii * cjj - cij * cij <= 0:
        return None
    # w = M^-1 (1, i, j) for M = [[n, si, sj], [si, sii, sij], [sj, sij, sjj]] (cofactors)
    m00, m01, m02 = sii * sjj - sij * sij, sj * sij - si * sjj, si * sij - sj * sii
    m11, m12, m22 = n * sjj - sj * sj, si * sj - n * sij, n * sii - si * si
    det = n * m00 + si * m01 + sj * m02
    a, b = node
    w0 = (m00 + m01 * a + m02 * b) / det
    w1 = (m01 + m11 * a + m12 * b) / det
    w2 = (m02 + m12 * a + m22 * b) / det
    return (w0 * sx + w1 * six + w2 * sjx, w0 * sy + w1 * siy + w2 * sjy)


def _view_label(views, m: int) -> str:
    du, dv = views.offsets_px[m]
    return f"view {m} (offset {du:g}, {dv:g} px)"




def _lattice_vectors(xy: np.ndarray) -> np.ndarray:
    """Two lattice vectors (rows a1 ~ +x, a2 ~ +y) from nearest-neighbour displacements."""
    tree = cKDTree(xy)
    k = min(5, len(xy))
    d, idx = tree.query(xy, k=k)
    disp = xy[idx[:, 1:]] - xy[:, None, :]
    dist = d[:, 1:]
    r0 = np.median(dist[:, 0])
    keep = dist < 1.35 * r0  # the four nearest neighbours of a square grid, not diagonals
    v = disp[keep]
    if len(v) < 4:
        raise PlenoptrackError("too few dots to estimate the grid spacing")
    ang = np.arctan2(v[:, 1], v[:, 0])
    theta = np.angle(np.mean(np.exp(4j * ang))) / 4.0  # grid rotation in (-45, 45] deg
    res = []
    for base in (theta, theta + np.pi / 2):
        # fold so that the vectors point along +base
        dirn = np.array([np.cos(base), np.sin(base)])
        cosang = (v @ dirn) / np.linalg.norm(v, axis=1)
        sel = np.abs(cosang) > np.cos(np.radians(25))
        if sel.sum() < 2:
            raise PlenoptrackError("could not find two lattice directions in the dot pattern")
        w = v[sel] * np.sign(cosang[sel])[:, None]
        res.append(np.median(w, axis=0))
    a = np.array(res)
    # a1 along +x, a2 along +y (i with columns, j with rows)
    if abs(a[0, 0]) < abs(a[1, 0]):
        a = a[::-1]
    if a[0, 0] < 0:
        a[0] = -a[0]
    if a[1, 1] < 0:
        a[1] = -a[1]
    return a
