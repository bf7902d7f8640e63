"""Deblending of merged particle images: a region is fitted as the union of 1-6 discs.

Where the images of two or three particles overlap in a view, thresholding gives one
region whose centroid lies between them; splitting along necks
(:func:`plenoptrack.locate.segment.segment_views` ``split_merged``) separates touching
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
:data:`plenoptrack.locate.segment.COLUMNS` format with ``region`` the label they came from, so
the clustering, triangulation and the adding of missing images treat them like any other.
The locator runs this on every region that is not disc-like (:func:`deblend_candidates`)
once the loop of Hall (2019) has converged
(:func:`plenoptrack.locate.pipeline.locate_views`).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
import pandas as pd

from plenoptrack._shared.regions import eccentricity as moments_eccentricity
from plenoptrack._shared.regions import major_axis_angle, principal_moments
from plenoptrack.locate import _deblend_kernels as kernels
from plenoptrack.locate.segment import COLUMNS, Segmentation

__all__ = ["DIGITISED_POLAR", "RegionUnits", "deblend_candidates", "deblend_regions",
           "fit_discs", "region_units"]

_CHUNK_PIXELS = 1_000_000  # regions fitted together: count x largest box, pixels
#: A digitised disc of ``A`` pixels has a normalised polar moment of inertia of up to
#: about ``1 + DIGITISED_POLAR / A`` from its pixels alone: ``(polar - 1) A`` reached 1.7
#: (99 % below 1.5) on 1,900 segmented discs of radius 1.2-4 px at random sub-pixel
#: positions, blurred by 0.4-1 px, with noise (1.31 at 2.8 px, 1.105 at 12 px, 1.026 at
#: 50 px for sharp discs). The shape limits of :func:`deblend_candidates` apply above
#: that floor.
DIGITISED_POLAR = 2.0
#: A region is given no further disc once this many disc counts from three on were
#: rejected in a row (two discs are always followed by three where they leave more than
#: the noise: a clump of three that two discs fit badly is found there). Regions that no
#: count fits to the noise -- on a rig whose images the disc model fits less well --
#: otherwise went through every count up to ``max_components``.
MAX_REJECTED_RUN = 2


@dataclass(frozen=True)
class RegionUnits:
    """The connected regions of a segmentation before any splitting of merged regions (a
    region cut into pieces is one unit). Index ``k`` of every array is label ``k + 1``;
    only the entries of labels that are their own ``parent`` are meaningful."""

    parent: np.ndarray  #: int64, the label of the unit each label belongs to
    n_pieces: np.ndarray  #: pieces the unit was cut into (1: not cut)
    area_px: np.ndarray  #: area, view px
    row: np.ndarray  #: binary centroid row, view px
    col: np.ndarray  #: binary centroid column, view px
    mu_rr: np.ndarray  #: central second moment / area, px^2
    mu_cc: np.ndarray  #: central second moment / area, px^2
    mu_rc: np.ndarray  #: central second moment / area, px^2
    bbox: np.ndarray  #: (r0, c0, r1, c1), view px (r1, c1 exclusive)
    peak: np.ndarray  #: highest signal in the unit
    view: np.ndarray  #: the view of the unit

    def shape(self) -> tuple[np.ndarray, np.ndarray]:
        """How far each unit is from a disc: its normalised polar moment of inertia
        ``2 pi (mu_rr + mu_cc + 1/6) / area`` (1 for a disc) and its eccentricity (NaN
        where the unit has no extent, a single pixel: no comparison holds for it)."""
        polar = 2.0 * np.pi * (self.mu_rr + self.mu_cc + 1.0 / 6.0) / np.maximum(
            self.area_px, 1)
        l1, l2 = principal_moments(self.mu_rr, self.mu_cc, self.mu_rc)
        with np.errstate(invalid="ignore", divide="ignore"):
            ecc = np.where(l1 > 0, moments_eccentricity(l1, l2), np.nan)
        return polar, ecc


def region_units(seg: Segmentation) -> RegionUnits:
    """Properties of the connected regions of a segmentation, one per unit
    (:class:`RegionUnits`)."""
    reg = seg.regions
    n = len(reg)
    parent = np.asarray(reg.parent, dtype=np.int64)
    g = parent - 1
    a = reg.area_px.astype(float)
    A = np.bincount(g, a, minlength=n)
    As = np.maximum(A, 1.0)
    r = np.bincount(g, a * reg.row_binary, minlength=n) / As
    c = np.bincount(g, a * reg.col_binary, minlength=n) / As
    dr, dc = reg.row_binary - r[g], reg.col_binary - c[g]
    mu_rr = np.bincount(g, a * (reg.mu_rr + dr * dr), minlength=n) / As
    mu_cc = np.bincount(g, a * (reg.mu_cc + dc * dc), minlength=n) / As
    mu_rc = np.bincount(g, a * (reg.mu_rc + dr * dc), minlength=n) / As
    bbox = reg.bbox.copy()
    for j, f in ((0, np.minimum), (1, np.minimum), (2, np.maximum), (3, np.maximum)):
        f.at(bbox[:, j], g, reg.bbox[:, j])
    peak = reg.peak.copy()
    np.maximum.at(peak, g, reg.peak)
    return RegionUnits(parent=parent, n_pieces=np.bincount(g, minlength=n), area_px=A,
                       row=r, col=c, mu_rr=mu_rr, mu_cc=mu_cc, mu_rc=mu_rc, bbox=bbox,
                       peak=peak, view=reg.view)


def deblend_candidates(seg: Segmentation, *, min_area_px: int = 8,
                       max_area_px: float = np.inf, min_polar: float = 1.04,
                       polar_any: float = 1.07, min_eccentricity: float = 0.55,
                       units: RegionUnits | None = None) -> np.ndarray:
    """Connected regions worth deblending (their ``parent`` labels).

    A candidate has at least ``min_area_px`` and at most ``max_area_px`` pixels and is
    either cut into pieces by the splitting of merged regions or not disc-like: a
    normalised polar moment of inertia ``2 pi (mu_rr + mu_cc + 1/6) / area`` (1 for a
    disc) of at least ``polar_any``, or of at least ``min_polar`` with an eccentricity of
    at least ``min_eccentricity``. The defaults are measured on the simulator
    (``benchmarks/bench_locate.py``): most single particle images have a polar moment
    below 1.04 and most regions of two overlapping images above it; of the regions
    between 1.04 and 1.07 almost only the elongated ones split, so the eccentricity
    test saves work at no loss. Small regions are held to the polar moment their pixels
    alone give a disc, ``1 + DIGITISED_POLAR / area`` where that is higher (below 50 px):
    on the rectangular 29 MP benchmark rig (particle images of 1.5-4 px radius) half the
    candidates were regions of at most 15 px, of which 1.8 % split.
    """
    if seg.regions is None or seg.labels is None:
        return np.zeros(0, dtype=np.int64)
    u = units if units is not None else region_units(seg)
    own = u.parent == np.arange(1, len(u.parent) + 1)
    area = u.area_px
    polar, ecc = u.shape()
    # an eccentricity needs an extent: a one-pixel unit is a candidate by its polar moment
    elongated = ecc >= min_eccentricity  # False where NaN
    floor = 1.0 + DIGITISED_POLAR / np.maximum(area, 1)
    shape = ((polar >= np.maximum(polar_any, floor))
             | ((polar >= np.maximum(min_polar, floor)) & elongated))
    ok = own & (area >= min_area_px) & (area <= max_area_px)
    ok &= shape | (u.n_pieces > 1)
    return np.flatnonzero(ok) + 1


def deblend_regions(seg: Segmentation, views, labels: np.ndarray, *,
                    radii_mm: tuple[float, float] = (0.01, 2.0), max_components: int = 6,
                    gain: float = 0.3, noise_factor: float = 6.0,
                    min_visible: float = 0.25, min_radius_px: float = 1.0, pad_px: int = 2,
                    units: RegionUnits | None = None,
                    start: np.ndarray | None = None) -> pd.DataFrame:
    """Split merged regions into the particle images they are made of.

    Parameters
    ----------
    seg : Segmentation
        The segmentation the regions come from (:func:`plenoptrack.locate.segment.segment_views`).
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
        clumps of five and six overlapping images occur in the dense benchmark fields
        (``benchmarks/bench_locate.py``).
    gain : float
        ``K + 1`` discs replace ``K`` when their residual sum of squares is below
        ``gain`` times that of ``K`` discs ...
    noise_factor : float
        ... and the ``K``-disc residual exceeds ``noise_factor`` times the noise
        expectation (pixels x the view's noise variance). Chosen on dense simulated
        fields (``benchmarks/bench_locate.py`` rig): the one-disc residual of a single
        particle image stays within a few noise expectations and two discs gain little,
        while two overlapping images leave tens of noise expectations that two discs
        remove, so almost no single image is split and most pairs are.
    min_visible : float
        Least fraction of a disc's area not covered by the other discs.
    min_radius_px : float
        Least radius of a disc, view px (and at least the lower limit of ``radii_mm``).
        Where the images are small (low magnification, one pixel per microlens: radii of
        1-2.5 px), the fits otherwise cut single images into 4-6 discs of 0.5-0.7 px
        (ghosts); 1.5 px keeps those out but also the true discs of overlapping images
        there, 1 px does neither.
    pad_px : int
        Growth of the region's bounding box for the fit, px.
    units : dict, optional
        :func:`region_units` of ``seg``, if already computed.
    start : ndarray, shape (len(labels), 3 k), optional
        ``k`` discs of each region to start from, ``row, col, radius`` (view px) per
        disc (an earlier fit, e.g. the deblending's discs of the region): they are
        refined and the fits of fewer discs skipped, so that only counts above ``k`` are
        tried (``max_components`` > ``k``).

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
    if start is not None:
        start = np.asarray(start, dtype=np.float64).reshape(len(labels), -1)
        if start.shape[1] % 3 or start.shape[1] // 3 >= max_components:
            raise ValueError("start must hold k < max_components discs of 3 parameters")
    # regions of similar size are fitted together (the patches are padded to the largest)
    bb = units.bbox[labels - 1]
    size = (bb[:, 2] - bb[:, 0] + 1 + 2 * pad_px) * (bb[:, 3] - bb[:, 1] + 1 + 2 * pad_px)
    order = np.argsort(size, kind="stable")
    labels, size = labels[order], size[order]
    start = None if start is None else start[order]
    parts = []
    i0 = 0
    for chunk in _chunks(labels, size, _CHUNK_PIXELS):
        st = None if start is None else (chunk, start[i0:i0 + len(chunk)])
        i0 += len(chunk)
        found = _deblend_chunk(seg, units, views, chunk, radii_mm, max_components,
                               gain, noise_factor, min_visible, min_radius_px, pad_px, st)
        if found is not None:
            parts.append(found)
    if not parts:
        return empty
    out = pd.concat(parts, ignore_index=True)
    return out.sort_values(["view", "region"], kind="stable", ignore_index=True)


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
    kernels.lm_kernel(rcc, xx, ww, npx, np.ascontiguousarray(rows[order]), pm, int(k),
                      int(n_iter), np.ascontiguousarray(r_max[order]), sse)
    p[order] = pm
    out = np.empty(B)
    out[order] = sse
    return p, out


def _deblend_chunk(seg, units, views, labels, radii_mm, max_components, gain, noise_factor,
                   min_visible, min_radius_px, pad_px, start=None) -> pd.DataFrame | None:
    labels, data = _gather(seg, units, labels, pad_px)
    if data is None:
        return None
    rc, x, w, npx = data
    mm_px = float(seg.mm_per_px)
    r_lim = (max(radii_mm[0] / mm_px, min_radius_px), radii_mm[1] / mm_px)
    i = labels - 1
    view = units.view[i]
    n_eff = w.sum(axis=1)
    noise_sse = noise_factor * n_eff * seg.noise[view] ** 2
    a0 = np.maximum(units.peak[i] - seg.level[view], 1e-6)
    r_cap = 1.5 * r_lim[1] + 2.0
    blur0 = np.full(len(i), 0.8)
    if start is not None:
        # the given discs, refined, are the best model so far; counts above are tried
        given, sp = start
        o = np.argsort(given)
        sp = sp[o[np.searchsorted(given[o], labels)]]  # ``_gather`` keeps a subset
        k0 = sp.shape[1] // 3
        p0 = np.zeros((len(i), 4 * k0 + 2))
        p0[:, 0:4 * k0:4], p0[:, 1:4 * k0:4], p0[:, 2:4 * k0:4] = (sp[:, 0::3], sp[:, 1::3],
                                                                    sp[:, 2::3])
        p0[:, 3:4 * k0:4] = 0.8
        p0[:, 4 * k0] = a0
        pk, ssek = fit_discs(rc, x, w, p0, k0, r_max_px=r_cap, npx=npx)
        best_k = np.full(len(i), k0, dtype=np.int64)
        best_sse = ssek.copy()
        return _more_discs(seg, units, views, labels, data, view, noise_sse, r_lim, r_cap,
                           k0 + 1, k0, max_components, gain, min_visible, best_k, best_sse,
                           {k0: pk}, pk, ssek, np.arange(len(i)))
    # K = 1 from the region's moments
    mu_rr, mu_cc, mu_rc = units.mu_rr[i], units.mu_cc[i], units.mu_rc[i]
    r_bin, c_bin = units.row[i], units.col[i]
    area = units.area_px[i]
    p1 = np.column_stack([r_bin, c_bin, np.sqrt(area / np.pi), blur0, a0, np.zeros(len(i))])
    p1, sse1 = fit_discs(rc, x, w, p1, 1, r_max_px=r_cap, npx=npx)
    # K = 2 (where one disc leaves more than the noise): from the pieces of a region cut
    # in two, otherwise from the second moments (two discs on the major axis)
    j2 = np.flatnonzero(sse1 > noise_sse)
    l1, l2 = principal_moments(mu_rr, mu_cc, mu_rc)
    l2 = np.maximum(l2, 0.05)
    theta = major_axis_angle(mu_rr, mu_cc, mu_rc)  # major axis from +col to +row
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
    return _more_discs(seg, units, views, labels, data, view, noise_sse, r_lim, r_cap, 2, 2,
                       max_components, gain, min_visible, best_k, best_sse, {}, p2, sse2, j2)


def _more_discs(seg, units, views, labels, data, view, noise_sse, r_lim, r_cap, k_from,
                k_fitted, max_components, gain, min_visible, best_k, best_sse, best_p,
                pk, ssek, jk) -> pd.DataFrame | None:
    """Disc counts ``k_from .. max_components`` after the best models so far (``best_*``;
    ``pk, ssek, jk``: the fit of ``k_fitted`` discs of the regions ``jk``), and the discs
    of the regions that hold two or more."""
    rc, x, w, npx = data
    mm_px = float(seg.mm_per_px)
    i = labels - 1
    rejected = np.zeros(len(i), dtype=np.int64)  # disc counts rejected in a row
    for k in range(k_from, max_components + 1):
        if k > k_fitted:
            # one more disc where the (k-1)-disc fit (accepted or not) leaves the most
            # signal unexplained, or the pieces of a region cut in k
            jk = np.flatnonzero((best_sse > noise_sse) & np.isfinite(ssek)
                                & (rejected < MAX_REJECTED_RUN))
            if not len(jk):
                break
            prev = pk[jk]
            pos = np.zeros((len(jk), 2))
            kernels.residual_peak(rc, x, w, npx, jk.astype(np.int64),
                                  np.ascontiguousarray(prev), k - 1, pos)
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
        if k > 2:  # two discs rejected say little: three may fit a clump of three
            rejected[jk] = np.where(ok[jk], 0, rejected[jk] + 1)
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


def _piece_init(seg: Segmentation, units: RegionUnits, labels: np.ndarray, k: int,
                p_fallback: np.ndarray) -> np.ndarray:
    """Initial ``k``-disc parameters from the pieces of units cut into exactly ``k``
    pieces (their centroids and equivalent radii); ``p_fallback`` rows elsewhere."""
    p = p_fallback.copy()
    reg = seg.regions
    parent = units.parent
    sel = np.flatnonzero(units.n_pieces[labels - 1] == k)
    if not len(sel):
        return p
    idx = np.flatnonzero(np.isin(parent, labels[sel]))
    pos = {int(L): j for j, L in enumerate(labels)}
    slot = np.zeros(len(labels), dtype=np.int64)
    for i in idx:
        j = pos[int(parent[i])]
        q = slot[j]
        p[j, 4 * q] = reg.row_binary[i]
        p[j, 4 * q + 1] = reg.col_binary[i]
        p[j, 4 * q + 2] = max(math.sqrt(reg.area_px[i] / math.pi), 1.0)
        p[j, 4 * q + 3] = 0.8
        slot[j] += 1
    return p


def _gather(seg: Segmentation, units: RegionUnits, labels: np.ndarray, pad: int):
    """The fitted pixels of each unit: its own and the background within ``pad`` px
    (Chebyshev) of it, inside its bounding box grown by ``pad`` (clipped to the view),
    listed first in each row of the ``(B, P)`` arrays. Units within one pixel of the
    view's edge or of an invalid pixel are dropped (partial images).

    Returns ``labels`` kept and ``(rc, x, w, npx)`` (None when none is kept).
    """
    labels = np.asarray(labels, dtype=np.int64)
    if not len(labels):
        return labels, None
    bb = units.bbox[labels - 1]
    P = int(((bb[:, 2] - bb[:, 0] + 1 + 2 * pad) * (bb[:, 3] - bb[:, 1] + 1 + 2 * pad)).max())
    B = len(labels)
    rc = np.zeros((B, P, 2))
    x = np.zeros((B, P))
    w = np.zeros((B, P))
    npx = np.zeros(B, dtype=np.int64)
    parent0 = np.concatenate([[0], units.parent]).astype(np.int64)
    kernels.gather_kernel(seg.labels, seg.signal, np.asarray(seg.level, np.float64),
                          parent0, labels, units.bbox.astype(np.int64),
                          units.view.astype(np.int64), int(pad), rc, x, w, npx)
    ok = npx > 0
    if not ok.any():
        return labels[:0], None
    return labels[ok], (rc[ok], x[ok], w[ok], npx[ok])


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


def _centres_in_region(seg: Segmentation, units: RegionUnits, labels: np.ndarray, p: np.ndarray,
                       k: int) -> np.ndarray:
    """(B, k): whether each disc centre falls on a pixel of its unit (or next to one)."""
    row, col, *_ = _unpack(p, k)
    view = units.view[labels - 1]
    parent0 = np.concatenate([[0], units.parent])
    n_v, n_r, n_c = seg.labels.shape
    out = np.zeros((len(p), k), dtype=bool)
    for dr in (-1, 0, 1):
        for dc in (-1, 0, 1):
            r = np.clip(np.rint(row).astype(np.int64) + dr, 0, n_r - 1)
            c = np.clip(np.rint(col).astype(np.int64) + dc, 0, n_c - 1)
            out |= parent0[seg.labels[view[:, None], r, c]] == labels[:, None]
    return out


def _mixed_order(n: int) -> np.ndarray:
    """A fixed permutation of ``range(n)`` that spreads neighbours apart (golden-ratio
    sequence): any contiguous block of it samples the whole range evenly."""
    return np.argsort(np.arange(n) * 0.6180339887498949 % 1.0, kind="stable")


def _unpack(p: np.ndarray, k: int):
    d = p[:, : 4 * k].reshape(len(p), k, 4)
    return d[..., 0], d[..., 1], d[..., 2], d[..., 3], p[:, 4 * k], p[:, 4 * k + 1]
