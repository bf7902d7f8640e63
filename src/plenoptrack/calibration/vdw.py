"""Volumetric Dewarping (Hall (2019) Chapter III.B.ii, Eq. 6): a thin-lens volume, dewarped.

VDW measures every calibration dot in the thin-lens object space of Hall (2019) Eq. 5 --
from a focal stack, as Hall (2019) did -- and fits one third-order polynomial (20 terms,
Eq. 6) from those thin-lens coordinates ``(x, y, z)`` to the known target coordinates
``(X, Y, Z)``::

    (X, Y, Z) = P(x, y, z)                                     (Hall (2019) Eq. 6)

* :func:`measure_stack_dots` -- the VDW input of Hall (2019): each dot of one target image is
  located in thin-lens object coordinates from a focal stack (best-focus refocus plane by
  a focus metric with sub-plane interpolation; in-plane centroid at that plane; Eq. 5).
* :class:`VDW` -- the calibration as a :class:`~plenoptrack.calibration.model.LightFieldModel`:
  ``project((X, Y, Z), (u, v))`` inverts the polynomial (batched Newton) and applies
  Eq. 5 forward, so triangulation, covariance and saving work as for every method.

Units and frames: ``x, y, z`` mm in the image-aligned thin-lens object frame
(``docs/conventions.md``: ``z`` from the nominal focal plane, + away from the camera);
``X, Y, Z`` mm in the target frame (DESIGN.md); ``u, v`` mm on the aperture plane,
``s, t`` mm on the microlens plane.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any, ClassVar, Literal

import numpy as np
import pandas as pd

from plenoptrack.calibration.model import LightFieldModel
from plenoptrack.calibration.polynomial import Polynomial, PolynomialModel, check_planes
from plenoptrack.camera import ThinLens
from plenoptrack.errors import PlenoptrackError
from plenoptrack.lightfield.refocus import focal_stack
from plenoptrack.lightfield.views import Views

__all__ = ["VDW", "measure_stack_dots", "METRICS"]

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


# --------------------------------------------------------------------------- measurement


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
        e.g. the rows of :func:`plenoptrack.targets.detect_target` with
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


# ---------------------------------------------------------------------------- calibration


#: Batches at least this large are evaluated with the numba kernel of
#: :meth:`Polynomial.evaluate`; smaller ones (the Newton steps of a triangulation) in
#: numpy, which avoids the thread start-up of a parallel kernel on every small call.
_NUMBA_MIN_POINTS = 4096


def _evaluate(poly: Polynomial, x: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Values (N, n_out) and analytic d out / d in (N, n_out, n_in) of ``poly`` at ``x``
    (N, n_in), physical units; the same numbers as ``poly.evaluate(x, jacobian=True)``."""
    x = np.atleast_2d(np.asarray(x, dtype=float))
    if len(x) >= _NUMBA_MIN_POINTS:
        return poly.evaluate(x, jacobian=True)
    q = poly.normalise(x)
    n_in = q.shape[1]
    pw = np.empty((poly.order + 1, *q.shape))
    pw[0] = 1.0
    for p in range(1, poly.order + 1):
        pw[p] = pw[p - 1] * q
    exps = poly.exps
    fac = np.stack([pw[exps[:, m], :, m] for m in range(n_in)])  # (n_in, T, N)
    coef = np.asarray(poly.coef, dtype=float)
    val = np.prod(fac, axis=0).T @ coef
    jac = np.empty((len(x), coef.shape[1], n_in))
    for c in range(n_in):
        e = exps[:, c]
        d = e[:, None] * pw[np.maximum(e - 1, 0), :, c]
        for m in range(n_in):
            if m != c:
                d = d * fac[m]
        jac[:, :, c] = (d.T @ coef) / poly.in_scale[c]
    return val, jac


@dataclass
class VDW(PolynomialModel, LightFieldModel):
    """Volumetric Dewarping: ``(X, Y, Z) = P(x, y, z)`` (Hall (2019) Eq. 6) on top of Eq. 5.

    ``P`` maps thin-lens object coordinates ``(x, y, z)`` (mm, image-aligned camera frame,
    ``z`` from the nominal focal plane) to target coordinates ``(X, Y, Z)`` (mm). A ray
    ``(u, v)`` from a target point is found by inverting ``P`` (batched Newton) and
    applying Eq. 5 forward (:meth:`ThinLens.object_to_lightfield`).

    Attributes
    ----------
    lens : ThinLens
        Nominal optics used for the thin-lens coordinates.
    poly : Polynomial
        3 inputs ``(x, y, z)`` -> 3 outputs ``(X, Y, Z)`` (order 3: 20 terms).
    volume : (3, 2) ndarray
        Calibrated X, Y, Z ranges (target frame), mm.

    References
    ----------
    .. [1] E. M. Hall, Development and uncertainty characterization of 3D particle location
       from refocused and perspective shifted plenoptic images, PhD dissertation, Auburn
       University, 2019.
    """

    method: ClassVar[str] = "vdw"
    lens: ThinLens
    poly: Polynomial
    volume: np.ndarray
    _lin: np.ndarray = field(init=False, repr=False)  # (4, 3) affine inverse X -> x

    def __post_init__(self) -> None:
        if self.poly.n_in != 3 or self.poly.coef.shape[1] != 3:
            raise PlenoptrackError("a VDW polynomial maps 3 inputs (x, y, z) to 3 outputs "
                                   "(X, Y, Z)")
        self.volume = np.asarray(self.volume, dtype=float)
        # affine inverse of P over its input box: the starting point of the Newton solve
        g = np.linspace(-1.0, 1.0, 5)
        q = np.stack(np.meshgrid(g, g, g, indexing="ij"), axis=-1).reshape(-1, 3)
        x = self.poly.in_centre + q * self.poly.in_scale
        xx = self.poly(x)
        a = np.column_stack([np.ones(len(xx)), xx])
        self._lin = np.linalg.lstsq(a, x, rcond=None)[0]

    # ------------------------------------------------------------------ fitting
    @classmethod
    def fit(cls, thin_xyz: np.ndarray, target_xyz: np.ndarray, *, focal_length_mm: float,
            magnification: float, order: int = 3) -> VDW:
        """Least-squares Eq. 6 from dots measured in thin-lens space.

        Parameters
        ----------
        thin_xyz : (N, 3)
            Thin-lens object coordinates of the dots (:func:`measure_stack_dots`), mm.
        target_xyz : (N, 3)
            Their known target coordinates ``(X, Y, Z)``, mm (``Z`` = manifest depth).
        focal_length_mm, magnification : float
            Nominal optics (camera ``[main_lens]``), the ones ``thin_xyz`` was made with.
        order : int, 1-4 (Hall (2019) uses 3).

        Raises
        ------
        PlenoptrackError
            Mismatched or non-finite input, too few distinct target depths for the order
            (an order-n polynomial in Z needs more than n + 1 planes for an
            over-determined fit, Hall (2019) Appendix B), or a rank-deficient system.
        """
        thin = np.asarray(thin_xyz, dtype=float)
        tgt = np.asarray(target_xyz, dtype=float)
        if thin.ndim != 2 or thin.shape[1] != 3 or thin.shape != tgt.shape:
            raise PlenoptrackError(f"thin-lens {thin.shape} and target {tgt.shape} points "
                                   "must both be (N, 3)")
        if not (np.isfinite(thin).all() and np.isfinite(tgt).all()):
            raise PlenoptrackError("VDW fit: the dot coordinates hold NaN or infinite values")
        check_planes(tgt[:, 2], order, "VDW")
        lens = ThinLens(float(focal_length_mm), float(magnification))
        poly = Polynomial.fit(thin, tgt, order, what="VDW")
        return cls(lens, poly, np.column_stack([tgt.min(axis=0), tgt.max(axis=0)]))

    # ------------------------------------------------------------------ mapping
    def to_object(self, thin_xyz: np.ndarray) -> np.ndarray:
        """Thin-lens points ``(x, y, z)`` (N, 3) -> target points ``(X, Y, Z)`` (N, 3), mm."""
        return self.poly(np.atleast_2d(np.asarray(thin_xyz, dtype=float)))

    def to_thin(self, xyz: np.ndarray, *, max_iter: int = 30, tol_mm: float = 1e-10
                ) -> np.ndarray:
        """Target points ``(X, Y, Z)`` (N, 3) -> thin-lens points ``(x, y, z)`` (N, 3), mm.

        Inverts Eq. 6 by Newton's method, all points at once, from the affine inverse of
        the polynomial over its fitted box, with the analytic 3 x 3 Jacobian and step
        halving while the discrepancy grows. Points that do not converge (far outside
        the calibrated volume, where the cubic may fold) are NaN.
        """
        return self._invert(xyz, max_iter=max_iter, tol_mm=tol_mm)[0]

    def _invert(self, xyz, *, max_iter: int = 30, tol_mm: float = 1e-10):
        """``to_thin`` plus the polynomial Jacobian dP/dx (N, 3, 3) at the solution."""
        target = np.atleast_2d(np.asarray(xyz, dtype=float))
        n = len(target)
        x = self._lin[0] + target @ self._lin[1:]
        val, jac = _evaluate(self.poly, x)
        r = val - target
        cost = (r**2).sum(axis=1)
        done = np.zeros(n, dtype=bool)
        tol = tol_mm * max(float(np.max(self.poly.in_scale)), 1.0)
        for _ in range(max_iter):
            act = np.flatnonzero(~done)
            if not len(act):
                break
            try:
                dx = np.linalg.solve(jac[act], r[act][..., None])[..., 0]
            except np.linalg.LinAlgError:
                dx = np.stack([np.linalg.lstsq(j, b, rcond=None)[0]
                               for j, b in zip(jac[act], r[act], strict=True)])
            lam = np.ones(len(act))
            pending = np.ones(len(act), dtype=bool)
            xa = x[act].copy()
            va, ja = val[act].copy(), jac[act].copy()
            for _half in range(8):  # step halving: accept when the discrepancy drops
                p = np.flatnonzero(pending)
                xn = xa[p] - lam[p, None] * dx[p]
                vn, jn = _evaluate(self.poly, xn)
                cn = ((vn - target[act[p]]) ** 2).sum(axis=1)
                ok = np.isfinite(cn) & (cn <= cost[act[p]] * (1 + 1e-12) + 1e-30)
                q = p[ok]
                xa[q], va[q], ja[q] = xn[ok], vn[ok], jn[ok]
                cost[act[q]] = cn[ok]
                pending[q] = False
                lam[p[~ok]] *= 0.5
                if not pending.any():
                    break
            x[act], val[act], jac[act] = xa, va, ja
            r[act] = va - target[act]
            small = np.max(np.abs(lam[:, None] * dx), axis=1) <= tol
            done[act[small | pending]] = True
        conv = np.sqrt(cost) <= 1e-6 * max(float(np.max(np.abs(self.volume))), 1.0)
        x[~conv] = np.nan
        return x, jac

    def _thin_jacobian(self, thin: np.ndarray, uv: np.ndarray) -> np.ndarray:
        """``d(s, t) / d(x, y, z)`` of Eq. 5 forward (N, 2, 3) at thin-lens points."""
        f, m = self.lens.f, self.lens.M
        x, y, z = thin[:, 0], thin[:, 1], thin[:, 2]
        u, v = uv[:, 0], uv[:, 1]
        lo = self.lens.l_o + z
        a = self.lens.alpha_from_z(z)
        da = -f * f / ((lo - f) ** 2 * self.lens.l_i)  # d alpha / dz
        den = a * (1.0 - m) - 1.0
        dden = (1.0 - m) * da
        out = np.zeros((len(thin), 2, 3))
        out[:, 0, 0] = den / a
        out[:, 1, 1] = den / a
        # s = u + (x den - u) / a
        out[:, 0, 2] = (x * dden * a - (x * den - u) * da) / a**2
        out[:, 1, 2] = (y * dden * a - (y * den - v) * da) / a**2
        return out

    def project(self, xyz: np.ndarray, uv: np.ndarray) -> np.ndarray:
        """Target points (N, 3) seen through aperture points (N, 2) -> (s, t) (N, 2), mm."""
        return self.project_and_jacobian(xyz, uv, jacobian=False)[0]

    def jacobian(self, xyz: np.ndarray, uv: np.ndarray) -> np.ndarray:
        """Analytic ``d(s, t) / d(X, Y, Z)`` (N, 2, 3): ``J_Eq5 @ inv(dP/dx)``."""
        return self.project_and_jacobian(xyz, uv)[1]

    def project_and_jacobian(self, xyz: np.ndarray, uv: np.ndarray, jacobian: bool = True
                             ) -> tuple[np.ndarray, np.ndarray]:
        xyz = np.atleast_2d(np.asarray(xyz, dtype=float))
        uv = np.atleast_2d(np.asarray(uv, dtype=float))
        n = max(len(xyz), len(uv))
        xyz = np.broadcast_to(xyz, (n, 3))
        # invert each run of repeated object points once (triangulation repeats every
        # point over its views)
        new = np.ones(n, dtype=bool)
        new[1:] = np.any(xyz[1:] != xyz[:-1], axis=1)
        run = np.cumsum(new) - 1
        thin_u, jp_u = self._invert(xyz[new])
        thin, jp = thin_u[run], jp_u[run]
        uv = np.broadcast_to(uv, (n, 2))
        s, t = self.lens.object_to_lightfield(thin[:, 0], thin[:, 1], thin[:, 2],
                                              uv[:, 0], uv[:, 1])
        st = np.column_stack([s, t])
        if not jacobian:
            return st, np.zeros((n, 2, 3))
        with np.errstate(invalid="ignore"):
            try:
                jinv = np.linalg.inv(jp)
            except np.linalg.LinAlgError:
                jinv = np.linalg.pinv(jp)
        return st, self._thin_jacobian(thin, uv) @ jinv

    # ---------------------------------------------------------------- serialise
    def _params(self) -> dict[str, Any]:
        return {"focal_length_mm": self.lens.f, "magnification": self.lens.M,
                "polynomial": self.poly.to_dict()}

    @classmethod
    def _from_params(cls, d: dict[str, Any], volume: np.ndarray) -> VDW:
        try:
            lens = ThinLens(float(d["focal_length_mm"]), float(d["magnification"]))
            poly = Polynomial.from_dict(d["polynomial"])
        except (KeyError, TypeError, ValueError) as exc:
            raise PlenoptrackError(f"VDW parameters are incomplete or malformed ({exc})") \
                from exc
        if poly.n_in != 3 or poly.coef.shape[1] != 3:
            raise PlenoptrackError("a VDW polynomial maps 3 inputs (x, y, z) to 3 outputs "
                                   "(X, Y, Z)")
        return cls(lens, poly, volume)
