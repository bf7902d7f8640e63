"""Dot positions in thin-lens object space from focal stacks: the VDW input (Hall (2019)
Chapter III.B.ii).

:func:`measure_stack_dots` locates each dot of one target image in the thin-lens object
coordinates of Hall (2019) Eq. 5, from a focal stack, as Hall (2019) did: the best-focus
refocus plane by a focus metric with sub-plane interpolation, the in-plane centroid at
that plane, then Eq. 5. Volumetric Dewarping
(:class:`~plenoptrack.calibration.models.vdw.VDW`) is fitted to these positions.

Units and frames: ``x, y, z`` mm in the image-aligned thin-lens object frame
(``docs/conventions.md``: ``z`` from the nominal focal plane, + away from the camera);
``s, t`` mm on the microlens plane; window sizes in view pixels.

References
----------
.. [1] E. M. Hall, Development and uncertainty characterization of 3D particle location
   from refocused and perspective shifted plenoptic images, PhD dissertation, Auburn
   University, 2019.
"""

from __future__ import annotations

from typing import Literal

import numpy as np
import pandas as pd

from plenoptrack.camera import ThinLens
from plenoptrack.errors import PlenoptrackError
from plenoptrack.lightfield.refocus import focal_stack
from plenoptrack.lightfield.views import Views

__all__ = ["METRICS", "measure_stack_dots"]

Metric = Literal["tenengrad", "variance", "laplacian"]
#: Focus metrics of :func:`measure_stack_dots` (mean over the dot window, normalised by
#: the squared mean intensity of the window so that illumination cancels).
METRICS = ("tenengrad", "variance", "laplacian")

#: Default half range of the focal stack, in depth resolutions (Hall (2019) Eq. 10).
DEFAULT_HALF_RANGE_DZ = 4.0
#: Default window side, in dot spacings (view pixels), see :func:`measure_stack_dots`.
DEFAULT_WINDOW_SPACINGS = 1.0
#: Least valid fraction of a window (dots at the image edge have partial windows).
MIN_VALID = 0.6


def measure_stack_dots(
    views: Views,
    centre_dots: pd.DataFrame,
    *,
    lens: ThinLens,
    z_guess_mm: float,
    half_range_mm: float | None = None,
    n_planes: int = 13,
    window_px: int | None = None,
    metric: Metric = "tenengrad",
    dark: bool | None = None,
    aperture=None,
) -> pd.DataFrame:
    """Locate the dots of one target image in thin-lens object space from a focal stack.

    The VDW measurement of Hall (2019) (Chapter III.B.ii): the views are refocused (thin
    lens, Eq. 3) at ``n_planes`` planes evenly spaced in ``alpha`` between the depths
    ``z_guess_mm -+ half_range_mm``. Each dot is followed through the stack -- its chief
    ray crosses the refocus plane ``alpha`` at ``(s', t') = alpha (s, t)``, ``(s, t)`` its
    centre-view position -- and a focus metric is taken on a square window of
    ``window_px`` view pixels around it. The best-focus ``alpha`` is the vertex of a
    parabola fitted to the log metric on the five planes around its maximum; the dot's
    ``(s', t')`` is its contrast-weighted centroid in the refocused images on either side
    of that ``alpha`` (interpolated, in units of ``s'/alpha``), and Eq. 5 at
    ``u = v = 0`` gives ``x = s' / (alpha (1 - M) - 1)``, ``y`` likewise, and
    ``z = f [1/M + 1/(alpha (1 - M) - 1)]``.

    Parameters
    ----------
    views : Views
        Perspective views of the target image (their camera gives the geometry).
    centre_dots : DataFrame
        Dots found in the centre view: columns ``i, j, s_mm, t_mm`` (mm, microlens plane),
        e.g. the rows of :func:`plenoptrack.calibration.targets.detect_target` with
        ``du_px == dv_px == 0`` (rows of other views, when present, are ignored).
    lens : ThinLens
        Nominal main-lens optics (camera ``[main_lens]``).
    z_guess_mm : float
        Expected thin-lens depth of the card, mm from the nominal focal plane.
    half_range_mm : float, optional
        Half depth range of the stack, mm (default 4 depth resolutions, Hall (2019)
        Eq. 10: 10.7 mm on the rig of Hall (2019)).
    n_planes : int
        Number of refocus planes (>= 5; default 13: 0.67 depth resolutions apart with the
        default range).
    window_px : int, optional
        Side of the metric / centroid window, view pixels, made odd (default: one dot
        spacing, from the centre-view dots).
    metric : {"tenengrad", "variance", "laplacian"}
        Focus metric over the window, each divided by the squared mean intensity:
        mean squared Sobel gradient (Tenengrad, the edge-sharpness measure of Hall (2019);
        default, the most accurate on the simulator, see ``tests/test_vdw.py``), the
        intensity variance, or the mean squared Laplacian.
    dark : bool, optional
        Dark dots on a bright card (default: ``centre_dots.attrs["dark"]`` when present,
        else decided from the windows at the best-focus plane).
    aperture : optional
        Views to integrate, as :func:`plenoptrack.lightfield.aperture_weights` (default:
        all).

    Returns
    -------
    DataFrame
        One row per located dot: ``i, j`` (int), ``x_mm, y_mm, z_mm`` (thin-lens object
        coordinates, image-aligned frame), ``alpha`` (best-focus refocus parameter) and
        ``focus`` (peak metric value). Dots whose metric peaks at the first or last plane,
        or whose window on a plane of the peak fit is less than 60 % valid (or its 3 x 3
        core not valid: outside the image or the microlens array), are left out.
        ``attrs``: ``metric``, ``window_px``, ``alphas`` (the planes), ``dark``,
        ``n_dropped``.

    Raises
    ------
    PlenoptrackError
        Missing columns, no dots, bad ranges or an unknown metric.

    References
    ----------
    .. [1] E. M. Hall, Development and uncertainty characterization of 3D particle location
       from refocused and perspective shifted plenoptic images, PhD dissertation, Auburn
       University, 2019.
    """
    if metric not in METRICS:
        raise PlenoptrackError(f"focus metric must be one of {METRICS}, got {metric!r}")
    need = ["i", "j", "s_mm", "t_mm"]
    missing = [c for c in need if c not in centre_dots.columns]
    if missing:
        raise PlenoptrackError(f"centre dot table lacks column(s) {missing}; needs {need}")
    dots = centre_dots
    if "du_px" in dots.columns and "dv_px" in dots.columns:
        dots = dots[(dots.du_px == 0) & (dots.dv_px == 0)]
    if dots.duplicated(["i", "j"]).any():
        raise PlenoptrackError("centre dot table holds a grid node (i, j) more than once")
    if len(dots) == 0:
        raise PlenoptrackError("no centre-view dots to measure")
    if not np.isfinite(z_guess_mm):
        raise PlenoptrackError(f"z_guess_mm must be finite, got {z_guess_mm}")
    if int(n_planes) < 5:
        raise PlenoptrackError(f"a focal stack for dot depths needs at least 5 planes, "
                               f"got {n_planes}")
    n_planes = int(n_planes)
    if half_range_mm is None:
        half_range_mm = DEFAULT_HALF_RANGE_DZ * views.require_camera().resolution().dz_mm
    half_range_mm = float(half_range_mm)
    if not (np.isfinite(half_range_mm) and half_range_mm > 0):
        raise PlenoptrackError(f"half_range_mm must be positive, got {half_range_mm}")
    a_lo, a_hi = (float(lens.alpha_from_z(z_guess_mm + d)) for d in (half_range_mm,
                                                                       -half_range_mm))
    if not (np.isfinite(a_lo) and np.isfinite(a_hi) and 0 < a_lo < a_hi):
        raise PlenoptrackError(f"depths {z_guess_mm} -+ {half_range_mm} mm have no real "
                               "image through the main lens")
    alphas = np.linspace(a_lo, a_hi, n_planes)

    s0 = dots.s_mm.to_numpy(dtype=float)
    t0 = dots.t_mm.to_numpy(dtype=float)
    if not (np.isfinite(s0).all() and np.isfinite(t0).all()):
        raise PlenoptrackError("centre dot table holds NaN or infinite s_mm / t_mm")
    ij = dots[["i", "j"]].to_numpy(dtype=np.int64)
    nd = len(dots)
    step = views.step_mm
    if window_px is None:
        if nd >= 2:
            from scipy.spatial import cKDTree

            d, _ = cKDTree(np.column_stack([s0, t0])).query(np.column_stack([s0, t0]), k=2)
            spacing_px = float(np.median(d[:, 1])) / step
        else:
            spacing_px = 11.0
        window_px = int(round(DEFAULT_WINDOW_SPACINGS * spacing_px))
    w = int(window_px) | 1
    if w < 3:
        raise PlenoptrackError(f"window_px must be at least 3, got {window_px}")
    h = w // 2
    off = np.arange(-h, h + 1)

    stack = focal_stack(views, alphas=alphas, aperture=aperture).images
    # planes padded with NaN so that windows at the image edge are partial, not lost
    pad = h + 1
    stack = np.pad(stack, ((0, 0), (pad, pad), (pad, pad)), constant_values=np.nan)
    focus = np.full((nd, n_planes), np.nan)
    win_r = np.empty((nd, n_planes), dtype=np.int64)  # window centre, padded pixels
    win_c = np.empty((nd, n_planes), dtype=np.int64)
    n_r, n_c = views.shape
    for k, a in enumerate(alphas):
        rr, cc = views.pixel_of_st(a * s0, a * t0)
        ri = np.clip(np.rint(rr).astype(np.int64), -1, n_r) + pad
        ci = np.clip(np.rint(cc).astype(np.int64), -1, n_c) + pad
        win_r[:, k], win_c[:, k] = ri, ci
        img = stack[k].astype(np.float64)
        R = ri[:, None, None] + off[None, :, None]
        C = ci[:, None, None] + off[None, None, :]
        iw = img[R, C].reshape(nd, -1)
        if metric == "variance":
            mw = iw
        else:
            mw = _metric_image(img, metric)[R, C].reshape(nd, -1)
        ok = np.isfinite(mw) & np.isfinite(iw)
        n_ok = ok.sum(axis=1)
        with np.errstate(invalid="ignore", divide="ignore"):
            mu = np.where(ok, iw, 0.0).sum(axis=1) / n_ok
            if metric == "variance":
                val = np.where(ok, (iw - mu[:, None]) ** 2, 0.0).sum(axis=1) / n_ok
            else:
                val = np.where(ok, mw, 0.0).sum(axis=1) / n_ok
            val = val / mu**2
        # at least MIN_VALID of the window, and the dot's own 3 x 3 core, must be valid
        core = ok.reshape(nd, w, w)[:, h - 1:h + 2, h - 1:h + 2].all(axis=(1, 2))
        focus[:, k] = np.where((n_ok >= MIN_VALID * w * w) & core, val, np.nan)
    kf, good = _focus_peak(focus)
    alpha_b = np.interp(kf, np.arange(n_planes), alphas)

    # in-plane position: contrast-weighted centroid on the planes either side of the peak
    k0 = np.clip(np.floor(kf).astype(np.int64), 0, n_planes - 2)
    frac = kf - k0
    if dark is None:
        dark = centre_dots.attrs.get("dark")
    if dark is None:  # from the windows at the best plane: dots darker than the card?
        kk = np.rint(kf).astype(np.int64)
        sel = np.flatnonzero(good)
        votes = []
        for n in sel:
            img = stack[kk[n]]
            win = img[win_r[n, kk[n]] - h:win_r[n, kk[n]] + h + 1,
                      win_c[n, kk[n]] - h:win_c[n, kk[n]] + h + 1]
            centre = win[h - 1:h + 2, h - 1:h + 2]
            votes.append(np.nanmean(centre) < np.nanmedian(win))
        dark = bool(np.mean(votes) >= 0.5) if votes else True
    sp = np.full((nd, 2), np.nan)  # s'/alpha, t'/alpha at each of the two planes
    tp = np.full((nd, 2), np.nan)
    for side in (0, 1):
        kk = k0 + side
        for k in np.unique(kk[good]):
            idx = np.flatnonzero(good & (kk == k))
            if not len(idx):
                continue
            cs, ct = _window_centroids(stack[k], win_r[idx, k], win_c[idx, k], h, dark)
            s_mm, t_mm = views.st_of_pixel(ct - pad, cs - pad)  # unpadded pixels
            sp[idx, side] = s_mm / alphas[k]
            tp[idx, side] = t_mm / alphas[k]
    s_b = alpha_b * ((1 - frac) * sp[:, 0] + frac * sp[:, 1])
    t_b = alpha_b * ((1 - frac) * tp[:, 0] + frac * tp[:, 1])
    x, y, z = lens.lightfield_to_object(0.0, 0.0, s_b, t_b, alpha_b)
    keep = good & np.isfinite(x) & np.isfinite(y) & np.isfinite(z)
    out = pd.DataFrame({
        "i": ij[keep, 0], "j": ij[keep, 1],
        "x_mm": np.asarray(x)[keep], "y_mm": np.asarray(y)[keep], "z_mm": np.asarray(z)[keep],
        "alpha": alpha_b[keep],
        "focus": np.where(np.isfinite(focus), focus, -np.inf).max(axis=1)[keep],
    })
    out.attrs.update(metric=metric, window_px=w, alphas=alphas.tolist(), dark=bool(dark),
                     n_dropped=int(nd - keep.sum()))
    return out


# ----------------------------------------------------------------------------- helpers


def _metric_image(img: np.ndarray, metric: str) -> np.ndarray:
    """Per-pixel focus measure of a refocused image (NaN propagates to neighbours)."""
    from scipy import ndimage

    if metric == "tenengrad":
        gx = ndimage.sobel(img, axis=1, mode="nearest")
        gy = ndimage.sobel(img, axis=0, mode="nearest")
        return gx * gx + gy * gy
    if metric == "laplacian":
        lap = ndimage.laplace(img, mode="nearest")
        return lap * lap
    return img  # variance: computed from the window itself


def _focus_peak(m: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Sub-plane peak of focus curves ``m`` (N, K), K >= 5 planes evenly spaced in alpha.

    A parabola is fitted by least squares to the logarithm of the metric at the five
    planes around the maximum (a Gaussian focus curve); its vertex is the peak. On the
    simulator this is steadier across plane spacings than the three-point parabola
    (``tests/test_vdw.py``). Returns (fractional plane index, ok); not ok where the
    maximum is at the first or last plane, a value is missing or the fit is not peaked.
    """
    n, k = m.shape
    valid = np.isfinite(m) & (m > 0)
    kb = np.argmax(np.where(valid, m, -np.inf), axis=1)
    kc = np.clip(kb, 2, k - 3)
    r = np.arange(n)
    offs = np.arange(-2, 3)
    cols = kc[:, None] + offs[None, :]
    y = m[r[:, None], cols]
    ok = (kb > 0) & (kb < k - 1) & valid[r[:, None], cols].all(axis=1)
    with np.errstate(invalid="ignore", divide="ignore"):
        ly = np.log(np.where(ok[:, None], y, 1.0))
    # least squares on x = -2..2: c1 = sum(x y) / 10, c2 = (sum(x^2 y) - 2 sum(y)) / 14
    c1 = ly @ offs / 10.0
    c2 = (ly @ (offs**2) - 2.0 * ly.sum(axis=1)) / 14.0
    ok &= c2 < 0
    with np.errstate(invalid="ignore", divide="ignore"):
        d = np.where(ok, -c1 / (2.0 * np.where(ok, c2, -1.0)), 0.0)
    ok &= np.abs(d) <= 2.5
    return kc + np.where(ok, d, 0.0), ok


def _window_centroids(img: np.ndarray, ri: np.ndarray, ci: np.ndarray, h: int, dark: bool,
                      iterations: int = 2) -> tuple[np.ndarray, np.ndarray]:
    """Contrast-weighted centroids (col, row), view px, of the dots in square windows of
    half side ``h`` around ``(ri, ci)``; the window is re-centred on the centroid once.

    Contrast is measured against the median of the window's border pixels (the card
    level) and clipped at zero; NaN pixels carry no weight. NaN where no contrast."""
    n_r, n_c = img.shape
    off = np.arange(-h, h + 1)
    rc, cc = ri.astype(np.int64), ci.astype(np.int64)
    col = np.full(len(rc), np.nan)
    row = np.full(len(rc), np.nan)
    border = np.ones((2 * h + 1, 2 * h + 1), dtype=bool)
    border[1:-1, 1:-1] = False
    for it in range(iterations):
        rc = np.clip(rc, h, n_r - 1 - h)
        cc = np.clip(cc, h, n_c - 1 - h)
        R = rc[:, None, None] + off[None, :, None]
        C = cc[:, None, None] + off[None, None, :]
        win = img[R, C].astype(np.float64)
        level = np.nanmedian(win[:, border], axis=1)
        sig = (level[:, None, None] - win) if dark else (win - level[:, None, None])
        wgt = np.where(np.isfinite(sig), np.clip(sig, 0.0, None), 0.0)
        tot = wgt.sum(axis=(1, 2))
        with np.errstate(invalid="ignore", divide="ignore"):
            row = (wgt * R).sum(axis=(1, 2)) / tot
            col = (wgt * C).sum(axis=(1, 2)) / tot
        bad = ~(tot > 0)
        row[bad] = col[bad] = np.nan
        if it + 1 < iterations:
            rc = np.where(bad, rc, np.rint(np.nan_to_num(row))).astype(np.int64)
            cc = np.where(bad, cc, np.rint(np.nan_to_num(col))).astype(np.int64)
    return col, row

