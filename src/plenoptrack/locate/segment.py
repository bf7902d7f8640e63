"""Particle images in perspective views (Hall (2019) Chapter V.B.i, Appendix C Table 12).

:func:`segment_views` finds, in every perspective view, the connected regions of a
thresholded image that are particle images, and returns their light-field coordinates
``(u, v, s_m, t_m)`` with their size and shape (:func:`find_particle_images`: the table
alone). Per view, as ``findParticleImages.m`` of Hall (2019):

1. subtract an averaging (box) filter of ``threshold_window_px`` from the view (NaN-aware:
   pixels outside the microlens array are left out of every window mean);
2. Otsu threshold (scikit-image ``threshold_otsu`` on the view's 256-bin histogram);
3. connected regions (8-connected within a view);
4. reject regions whose equivalent radius (from the area) or eccentricity is outside the
   limits, and regions touching the view border or the NaN area (partial images).

Additions to Hall (2019), each measured on the simulator (``tests/test_segment.py``):

* The polarity (dark particles on a bright background, as backlit, or bright on dark) is
  detected once for all views from the skewness of the flattened intensities away from
  the border of the light (:func:`guess_dark`).
* A noise floor: the threshold of a view is at least ``min_snr`` robust noise standard
  deviations (1.4826 x MAD) above its background level (median). Otsu always splits a
  histogram in two, so a view with no particle would otherwise be cut through its noise;
  in views with particles the Otsu level lies far above this floor. And a local test:
  the mean signal of a region must be at least ``min_snr`` robust noise deviations of a
  ring of background pixels around it (the noise of the outer views grows towards the
  aperture edge, where the white image is dim, and made noise blobs there).
* Regions smaller than ``min_area_px`` (no meaningful shape) are dropped.
* Centroid estimators: ``"binary"`` (Hall (2019): mean of the region's pixel coordinates) and
  ``"weighted"`` (the default, the more accurate on the simulator): the centroid of the
  background-subtracted signal (relative to the view's background level, clipped at zero)
  over the region grown by ``grow_px`` pixels (pixels as near another region are left
  out), so the blurred edge of the image counts in proportion to its signal rather than
  through the all-or-nothing threshold (``benchmarks/bench_segment_cluster.py``).
* Regions that are touching particle images are cut along the necks of their distance
  transform (``split_merged``).

Implementation: the per-pixel work runs in the numba kernels of
:mod:`plenoptrack.locate._segment_kernels` over the whole view stack; region properties
are computed from the moments with the definitions of ``skimage.measure.regionprops``
(area, centroid, eccentricity: :mod:`plenoptrack._shared.regions`; checked against it in
the tests), since ``regionprops_table`` loops over regions in Python.

Coordinates: ``row``, ``col`` are fractional view pixels (centre of pixel ``[0, 0]`` is
``(0, 0)``); ``s_mm, t_mm`` the microlens-plane position of that point
(:meth:`plenoptrack.lightfield.Views.st_of_pixel`); ``u_mm, v_mm`` the view's aperture
coordinates (``docs/conventions.md``).

References
----------
.. [1] E. M. Hall, Development and uncertainty characterization of 3D particle location
   from refocused and perspective shifted plenoptic images, PhD dissertation, Auburn
   University, 2019.
"""

from __future__ import annotations

import dataclasses
import math
import warnings
from dataclasses import dataclass, field
from typing import Literal

import numpy as np
import pandas as pd

from plenoptrack._shared import otsu_from_histogram
from plenoptrack._shared.background import flatten
from plenoptrack._shared.regions import eccentricity as moments_eccentricity
from plenoptrack._shared.regions import label, major_axis_angle, principal_moments
from plenoptrack.defaults import MAD_TO_SIGMA
from plenoptrack.errors import PlenoptrackError
from plenoptrack.locate import _segment_kernels as kernels

Centroid = Literal["weighted", "binary"]

__all__ = ["COLUMNS", "SPLIT_H_PX", "SPLIT_POLAR", "RegionTable", "Segmentation",
           "find_particle_images", "flatten_views", "guess_dark", "label_views",
           "region_moments", "segment_views"]

#: Columns of the table returned by :func:`find_particle_images`, in order.
COLUMNS = [
    "view", "u_mm", "v_mm", "row", "col", "s_mm", "t_mm", "area_px", "area_mm2", "radius_mm",
    "eccentricity", "orientation_deg", "bbox_r0", "bbox_c0", "bbox_r1", "bbox_c1",
    "row_binary", "col_binary", "contrast", "region",
]
#: A region is a candidate for splitting when its polar moment of inertia, relative to
#: that of a disc of the same area, exceeds this (1 for a disc, 1.13 for an ellipse of
#: eccentricity 0.8, 1.5 for two equal touching discs).
SPLIT_POLAR = 1.15
#: Least dynamic of a distance-transform maximum (px) for it to mark its own particle.
SPLIT_H_PX = 1.0

_INT_COLS = {"view", "area_px", "bbox_r0", "bbox_c0", "bbox_r1", "bbox_c1", "region"}
_NBINS = 256


@dataclass(frozen=True)
class RegionTable:
    """Properties of the labels ``1..n`` of a label stack ``[view, row, col]``
    (:func:`region_moments`); every field is an array of length ``n``, index ``k`` for
    label ``k + 1``.

    Attributes
    ----------
    view : ndarray of int64
        View of each label (the pixels of one label lie in one view).
    area_px : ndarray of int64
        Pixel count.
    row_binary, col_binary : ndarray
        Mean pixel coordinates (the binary centroid), view px.
    mu_rr, mu_cc, mu_rc : ndarray
        Central second moments divided by the area, px^2.
    eccentricity : ndarray
        ``sqrt(1 - l2 / l1)`` of the eigenvalues of the inertia tensor (as
        ``skimage.measure.regionprops``; 0 for a single pixel).
    orientation_deg : ndarray
        Angle of the major axis from the ``+col`` (+x) axis towards ``+row`` (+y),
        degrees in ``(-90, 90]``.
    bbox : ndarray of int64, shape (n, 4)
        ``r0, c0, r1, c1``, inclusive.
    peak : ndarray
        Largest signal in the region (0 without a signal image).
    parent : ndarray of int64
        Label of the connected region a label was cut from by the splitting of merged
        regions; the label itself when not cut.
    """

    view: np.ndarray
    area_px: np.ndarray
    row_binary: np.ndarray
    col_binary: np.ndarray
    mu_rr: np.ndarray
    mu_cc: np.ndarray
    mu_rc: np.ndarray
    eccentricity: np.ndarray
    orientation_deg: np.ndarray
    bbox: np.ndarray
    peak: np.ndarray
    parent: np.ndarray

    def __len__(self) -> int:
        return len(self.area_px)


@dataclass(frozen=True)
class Segmentation:
    """What :func:`segment_views` found: the particle-image table and the label stack
    it was measured from (for later re-measurement of merged images).

    Attributes
    ----------
    images : DataFrame
        Accepted particle images, :data:`COLUMNS` (see :func:`segment_views`);
        ``region`` is the image's label in ``labels``.
    labels : ndarray of int32, shape (n_views, rows, cols) or None
        Region labels ``1..n`` (0 = background) of the thresholded signal, after any
        splitting of merged regions; None when nothing was thresholded.
    signal : ndarray of float32, shape (n_views, rows, cols) or None
        The flattened view signal, particles positive (NaN outside the microlens array).
    regions : RegionTable or None
        :func:`region_moments` of every label, accepted or not, with the ``parent`` of
        each label cut by the splitting of merged regions; None when there is no label.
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
    regions: RegionTable | None = None
    level: np.ndarray = field(default_factory=lambda: np.zeros(0))
    noise: np.ndarray = field(default_factory=lambda: np.zeros(0))
    thresholds: np.ndarray = field(default_factory=lambda: np.zeros(0))
    dark: bool = True
    mm_per_px: float = float("nan")


# ----------------------------------------------------------------------------- API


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
    split_merged: bool = True,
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
        intensities away from the border of the light means dark particles,
        :func:`guess_dark`).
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
        particle before the radius / eccentricity limits (default True, as
        :class:`plenoptrack.locate.LocateParams`; False: the behaviour of Hall (2019)).
        Only regions whose shape is far from a disc (normalised polar moment of inertia
        above :data:`SPLIT_POLAR`) are examined; they are cut along the necks of their
        distance transform (h-maxima watershed, h = :data:`SPLIT_H_PX`) and each piece
        gets its own centroid, size and shape (``benchmarks/bench_locate.py``). Images of
        two spheres that overlap without a neck stay one region.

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
        ``centroid``, ``thresholds`` (per view, NaN for a view without valid pixels),
        ``mm_per_px``.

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
        raise PlenoptrackError("threshold_window_px must be a positive integer (px), got "
                               f"{threshold_window_px!r}")
    r_lo, r_hi = (float(x) for x in radii_mm)
    e_lo, e_hi = (float(x) for x in eccentricity)
    if not (0 <= r_lo <= r_hi):
        raise PlenoptrackError(f"radii_mm must satisfy 0 <= min <= max, got {radii_mm}")
    if not (0 <= e_lo <= e_hi <= 1):
        raise PlenoptrackError("eccentricity must satisfy 0 <= min <= max <= 1, got "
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
        dark = guess_dark(sig, getattr(views, "uv_mm", None))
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

    def result(images: pd.DataFrame | None = None, labels: np.ndarray | None = None,
               regions: RegionTable | None = None) -> Segmentation:
        return Segmentation(_empty(attrs) if images is None else images, labels=labels,
                            signal=sig, regions=regions, level=level, noise=noise,
                            thresholds=thr_used, dark=bool(dark), mm_per_px=mm_per_px)

    if not np.isfinite(thr_used).any():
        return result()
    tv = np.where(np.isfinite(thr_used), thr_used, np.inf).astype(np.float32)
    lab, n = label_views(sig, tv)
    if n == 0:
        return result(labels=lab)
    reg = region_moments(lab, n, sig)
    if split_merged:
        lab, reg = _split_merged(lab, reg, sig, min_area_px)
    radius = np.sqrt(reg.area_px / np.pi) * mm_per_px
    cand = np.flatnonzero((reg.area_px >= min_area_px)
                          & (radius >= r_lo) & (radius <= r_hi)
                          & (reg.eccentricity >= e_lo) & (reg.eccentricity <= e_hi))
    if not len(cand):
        return result(labels=lab, regions=reg)
    grow = int(grow_px) if centroid == "weighted" else 0
    # partial images: a region (grown by ``grow`` for the weighted centroid) within one
    # pixel of the view border or of an invalid pixel
    reach = grow + 1
    nc = len(cand)
    touch = np.zeros(nc, dtype=np.bool_)
    wsum, wr, wc = np.zeros(nc), np.zeros(nc), np.zeros(nc)
    mean_sig, ring_noise = np.zeros(nc), np.zeros(nc)
    kernels.region_pass(lab, sig, cand.astype(np.int64), reg.view, reg.bbox, reach, grow,
                        level, touch, wsum, wr, wc, mean_sig, ring_noise)
    # local significance: noise blobs where the view is noisy (dim white near the
    # aperture edge of the outer views) have a mean signal of a few local sigmas
    ok = ~touch & (mean_sig >= min_snr * ring_noise)
    if centroid == "weighted":
        ok &= wsum > 0
    kept = cand[ok]
    if not len(kept):
        return result(labels=lab, regions=reg)
    row_b = reg.row_binary[kept]
    col_b = reg.col_binary[kept]
    if centroid == "weighted":
        row, col = wr[ok] / wsum[ok], wc[ok] / wsum[ok]
    else:
        row, col = row_b, col_b
    view = reg.view[kept]
    s, t = views.st_of_pixel(row, col)
    area = reg.area_px[kept]
    bb = reg.bbox[kept]
    df = pd.DataFrame({
        "view": view, "u_mm": uv[view, 0], "v_mm": uv[view, 1], "row": row, "col": col,
        "s_mm": s, "t_mm": t, "area_px": area, "area_mm2": area * mm_per_px ** 2,
        "radius_mm": radius[kept], "eccentricity": reg.eccentricity[kept],
        "orientation_deg": reg.orientation_deg[kept],
        "bbox_r0": bb[:, 0], "bbox_c0": bb[:, 1], "bbox_r1": bb[:, 2] + 1,
        "bbox_c1": bb[:, 3] + 1, "row_binary": row_b, "col_binary": col_b,
        "contrast": reg.peak[kept] - level[view], "region": kept + 1,
    }, columns=COLUMNS)
    if split_merged:  # pieces of split regions carry labels after all others
        df = df.sort_values("view", kind="stable", ignore_index=True)
    df.attrs.update(attrs)
    return result(df, labels=lab, regions=reg)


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


def label_views(sig: np.ndarray, thresholds: np.ndarray) -> tuple[np.ndarray, int]:
    """Label the 8-connected regions of ``sig > thresholds[view]`` in each view, compared
    in float32 (:func:`plenoptrack._shared.regions.label`).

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
    return label(np.asarray(sig, dtype=np.float32), np.asarray(thresholds, dtype=np.float32))


#: Pixels within this many view px of a pixel without light are left out of the
#: polarity guess (:func:`guess_dark`).
POLARITY_MARGIN_PX = 5


def guess_dark(sig: np.ndarray, uv_mm: np.ndarray | None = None) -> bool:
    """Whether the particles are darker than the background: the sign of the skewness of
    the flattened views ``sig`` (``[view, row, col]``, NaN outside the microlens array).

    Only the inner pixels of the central half of the views are used: those at least
    :data:`POLARITY_MARGIN_PX` from any pixel without light, in the views whose aperture
    points ``uv_mm`` (n_views, 2) lie nearest the aperture centre (all views when None).
    At the border of the light, flattening leaves deviations of both signs that
    outnumber the particles' pixels of a sparse frame: on a 29 MP frame of 40 backlit
    spheres they made the skewness of all pixels positive and the frame "bright".
    """
    sel = np.arange(len(sig))
    if uv_mm is not None and len(uv_mm) == len(sig):
        rho = np.hypot(*np.asarray(uv_mm, float).T)
        sel = np.flatnonzero(rho <= np.median(rho))
    step = max(1, int(np.sqrt(len(sel) * sig[0].size / 2e6)))  # ~2 million values suffice
    sub = sig[sel, ::step, ::step]
    inner = _interior(np.isfinite(sub), -(-POLARITY_MARGIN_PX // step))
    v = sub[inner].astype(np.float64)
    if len(v) < 3:
        return True
    d = v - v.mean()
    return bool(np.dot(d * d, d) < 0)


def _interior(valid: np.ndarray, margin: int) -> np.ndarray:
    """Pixels of the mask ``valid`` (``[view, row, col]``) whose ``(2 margin + 1)``
    square neighbourhood in their view is all valid (outside the view counts as
    invalid)."""
    k = 2 * margin + 1
    bad = np.pad(~valid, ((0, 0), (margin, margin), (margin, margin)),
                 constant_values=True).astype(np.int32)
    c = np.zeros((bad.shape[0], bad.shape[1] + 1, bad.shape[2] + 1), np.int32)
    c[:, 1:, 1:] = bad.cumsum(axis=1).cumsum(axis=2)
    n = c[:, k:, k:] - c[:, :-k, k:] - c[:, k:, :-k] + c[:, :-k, :-k]
    return n == 0


def flatten_views(images: np.ndarray, window_px: int) -> np.ndarray:
    """Subtract a NaN-aware moving average from each view, in float32
    (:func:`plenoptrack._shared.background.flatten`).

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
    img = np.asarray(images, dtype=np.float32)
    return flatten(img[None] if img.ndim == 2 else img, window_px)


def region_moments(lab: np.ndarray, n: int | None = None,
                   sig: np.ndarray | None = None) -> RegionTable:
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
    RegionTable
        Area, binary centroid, central second moments, eccentricity and orientation
        (from the moments, with the definitions of ``skimage.measure.regionprops``),
        bounding box and peak signal of every label; ``parent`` is the label itself.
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
    kernels.moments_kernel(lab3, sig3, n, view, area, *sums, bbox, peak)
    sr, sc, srr, scc, src = sums
    a = np.maximum(area, 1).astype(np.float64)
    mr, mc = sr / a, sc / a
    mu_rr = np.maximum(srr / a - mr * mr, 0.0)
    mu_cc = np.maximum(scc / a - mc * mc, 0.0)
    mu_rc = src / a - mr * mc
    l1, l2 = principal_moments(mu_rr, mu_cc, mu_rc)
    ori = np.degrees(major_axis_angle(mu_rr, mu_cc, mu_rc))
    ori = np.where(ori <= -90.0, ori + 180.0, ori)
    return RegionTable(view=view, area_px=area, row_binary=mr, col_binary=mc, mu_rr=mu_rr,
                       mu_cc=mu_cc, mu_rc=mu_rc, eccentricity=moments_eccentricity(l1, l2),
                       orientation_deg=ori, bbox=bbox, peak=peak,
                       parent=np.arange(1, n + 1, dtype=np.int64))


# ----------------------------------------------------------------------------- helpers


def _empty(attrs: dict) -> pd.DataFrame:
    df = pd.DataFrame({c: pd.Series(dtype=np.int64 if c in _INT_COLS else np.float64)
                       for c in COLUMNS})
    df.attrs.update(attrs)
    return df


def _otsu_per_view(sig: np.ndarray) -> np.ndarray:
    """Otsu threshold of each view's finite values: Otsu on the 256-bin histogram over
    the view's range (what skimage's ``threshold_otsu(values)`` computes)."""
    n = sig.shape[0]
    lo, hi = np.empty(n), np.empty(n)
    hist = np.zeros((n, _NBINS), dtype=np.int64)
    kernels.histograms(sig, _NBINS, lo, hi, hist)
    ok = np.isfinite(lo)
    out = np.full(n, np.nan)
    for m in np.flatnonzero(ok):
        width = hi[m] - lo[m]
        centres = lo[m] + width * (np.arange(_NBINS) + 0.5) / _NBINS
        if np.count_nonzero(hist[m]) < 2:
            continue
        out[m] = otsu_from_histogram(hist[m], centres)
    return out


def _robust_level(sig: np.ndarray, stride: int = 3) -> tuple[np.ndarray, np.ndarray]:
    """Per-view background level (median) and noise (1.4826 MAD) of the flattened signal
    from a strided subsample of the pixels (NaN ignored)."""
    s = np.ascontiguousarray(sig, dtype=np.float32)
    med = np.empty(s.shape[0])
    mad = np.empty(s.shape[0])
    kernels.level_kernel(s, int(stride), med, mad)
    return med, MAD_TO_SIGMA * mad


def _split_merged(lab: np.ndarray, reg: RegionTable, sig: np.ndarray,
                  min_area_px: int) -> tuple[np.ndarray, RegionTable]:
    """Split regions that are touching particle images (see
    :func:`plenoptrack.locate._segment_kernels.split_kernel`).

    Only regions whose normalised polar moment ``2 pi (mu_rr + mu_cc + 1/6) / area``
    (the 1/6 px^2: the pixels' own second moment) exceeds :data:`SPLIT_POLAR` are
    examined. Pieces 2.. of a split region get new labels ``n + 1, ...``; the moments
    are recomputed, with ``parent``: the label of the region each label was cut from
    (itself if not cut). Returns ``(lab, regions)`` (``lab`` modified in place)."""
    n = len(reg)
    area = reg.area_px.astype(np.float64)
    polar = 2.0 * np.pi * (reg.mu_rr + reg.mu_cc + 1.0 / 6.0) / np.maximum(area, 1)
    cand = np.flatnonzero((polar > SPLIT_POLAR) & (area >= 3 * min_area_px))
    if not len(cand):
        return lab, reg
    # the piece numbers of each candidate's bounding box, one after the other
    bb = reg.bbox[cand]
    size = (bb[:, 2] - bb[:, 0] + 1) * (bb[:, 3] - bb[:, 1] + 1)
    start = np.concatenate([[0], np.cumsum(size)[:-1]]).astype(np.int64)
    piece = np.zeros(int(size.sum()), dtype=np.int32)
    count = np.zeros(len(cand), dtype=np.int64)
    kernels.split_kernel(lab, cand.astype(np.int64), reg.view, reg.bbox, float(SPLIT_H_PX),
                         int(min_area_px), start, piece, count)
    split = count > 1
    if not split.any():
        return lab, reg
    idx = cand[split]
    first = n + np.concatenate([[0], np.cumsum(count[split] - 1)[:-1]])
    kernels.relabel_pieces(lab, start[split], piece, idx.astype(np.int64), reg.view,
                           reg.bbox, first.astype(np.int64))
    n_new = int(n + (count[split] - 1).sum())
    parent = np.arange(1, n_new + 1, dtype=np.int64)
    parent[n:] = np.repeat(idx + 1, count[split] - 1)
    return lab, dataclasses.replace(region_moments(lab, n_new, sig), parent=parent)
