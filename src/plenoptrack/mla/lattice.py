"""Finding the micro-image lattice of a white image and fitting it.

:func:`detect_lattice` reads layout (hexagonal or rectangular), pitch and rotation from
the first-order peaks of the power spectrum of a (Hann-windowed, mean-removed) central
crop (:func:`crop_window`); the peak positions are refined below one frequency bin by a
parabola through the log power of the peak and its neighbours, and the lattice phase
(origin) comes from the discrete Fourier coefficients at the refined peaks.

:func:`fit_lattice` fits an affine lattice (origin + two basis vectors; lattice indices
from rounding the predicted fractional indices) by least squares to measured centres
with iterative robust (median-based, :data:`REJECT_SIGMA` sigma) outlier rejection
(:func:`robust_fit`), and adds the polynomial correction of
:func:`~plenoptrack.mla.grid.poly_terms` only when an F-test says it explains
significantly more than noise (so a perfect lattice stays affine).
:func:`nodes_in_box` and :func:`enumerate_lenses` list the lattice nodes of a region.

Coordinates are sensor pixels, ``x_px`` = column, ``y_px`` = row, centre of the top-left
pixel at (0, 0); a lattice node ``(i, j)`` sits at ``origin + i a1 + j a2``.
"""

from __future__ import annotations

import os
from dataclasses import dataclass

import numpy as np

from plenoptrack.defaults import MAD_TO_SIGMA
from plenoptrack.errors import PlenoptrackError
from plenoptrack.mla.grid import N_POLY, MicrolensGrid, poly_terms

__all__ = ["DETECT_CROP_PX", "FIRST_ORDER_MIN_POWER", "MIN_PITCH_PX", "POLY_F_THRESHOLD",
           "REJECT_SIGMA", "Lattice", "crop_window", "detect_lattice", "enumerate_lenses",
           "fit_lattice", "nodes_in_box", "robust_fit"]

#: Largest crop (px per side) used for the spectral lattice detection.
DETECT_CROP_PX = 1024
#: Smallest micro-image pitch that can be detected, px.
MIN_PITCH_PX = 3.0
#: least power of a spectral peak, relative to the strongest, to be the lattice's first
#: order (harmonics aliased from above the Nyquist frequency stay below 1 %)
FIRST_ORDER_MIN_POWER = 0.05
#: Outlier threshold of the robust lattice fit, in robust standard deviations.
REJECT_SIGMA = 4.0
#: F statistic above which the polynomial correction is kept.
POLY_F_THRESHOLD = 10.0


@dataclass(frozen=True)
class Lattice:
    """The micro-image lattice as detected in the power spectrum of a white image.

    Attributes
    ----------
    layout : {"hexagonal", "rectangular"}
    origin : ndarray (2,)
        A lattice node ``(x_px, y_px)`` near the centre of the detection crop, px.
    basis : ndarray (2, 2)
        Rows ``a1`` (nearest the +x axis) and ``a2`` (+60 deg for hexagonal, +90 deg for
        rectangular), px.
    peak_ratio : float
        Power of the first-order peak over the median spectral background.
    modulation : float
        Modulation depth ``m`` of the first-order component, ``I ~ level (1 + m cos(...))``.
    """

    layout: str
    origin: np.ndarray
    basis: np.ndarray
    peak_ratio: float
    modulation: float


def detect_lattice(img: np.ndarray, layout: str | None,
                   source: str | os.PathLike | None) -> Lattice:
    """Layout, basis and origin of the micro-image lattice from the power spectrum.

    Parameters
    ----------
    img : ndarray of float32 [row, col]
        Dark-subtracted white image, counts.
    layout : {"hexagonal", "rectangular"} or None
        The layout to fit; None detects it.
    source : path, optional
        Name of the white image for error messages.

    Returns
    -------
    Lattice

    Raises
    ------
    PlenoptrackError
        When the image holds no light, no lattice, or not the layout asked for.
    """
    from scipy import ndimage

    rs, cs = crop_window(img, DETECT_CROP_PX)
    patch = img[rs, cs].astype(np.float64)
    ch, cw = patch.shape
    win = np.outer(np.hanning(ch), np.hanning(cw))
    level = float(patch.mean())
    patch = (patch - level) * win
    spec = np.fft.fftshift(np.abs(np.fft.fft2(patch)) ** 2)
    fy = np.fft.fftshift(np.fft.fftfreq(ch))
    fx = np.fft.fftshift(np.fft.fftfreq(cw))
    fmag = np.hypot(fy[:, None], fx[None, :])
    f_min = 5.0 / min(ch, cw)
    band = (fmag >= f_min) & (fmag <= 1.0 / MIN_PITCH_PX)
    if not band.any():
        raise PlenoptrackError("white image is too small to detect a microlens lattice", source)
    background = float(np.median(spec[band]))
    masked = np.where(band, spec, 0.0)
    i0 = int(np.argmax(masked))
    p1 = float(masked.flat[i0])
    ratio = p1 / background if background > 0 else np.inf
    # modulation depth of the strongest component, I ~ level (1 + m cos(2 pi k.x))
    modulation = 2.0 * np.sqrt(p1) / (max(level, 1e-30) * win.sum())
    if not (ratio > 200.0 and modulation > 0.02):
        why = _dark_reason(img)
        if why is not None:
            raise PlenoptrackError(f"white image is dark: {why}", source)
        raise PlenoptrackError(
            "no microlens lattice found in the white image (its strongest periodic component "
            f"has {100 * modulation:.3g} % modulation and {ratio:.3g}x the spectral "
            "background power)", source)
    logs = np.log(np.maximum(spec, p1 * 1e-12))

    def refine(idx: int) -> np.ndarray:
        r, c = divmod(idx, cw)
        dr = dc = 0.0
        if 0 < r < ch - 1:
            a, b, e = logs[r - 1, c], logs[r, c], logs[r + 1, c]
            den = a - 2 * b + e
            dr = 0.5 * (a - e) / den if den < 0 else 0.0
        if 0 < c < cw - 1:
            a, b, e = logs[r, c - 1], logs[r, c], logs[r, c + 1]
            den = a - 2 * b + e
            dc = 0.5 * (a - e) / den if den < 0 else 0.0
        return np.array([(c - cw // 2 + dc) / cw, (r - ch // 2 + dr) / ch])

    # local maxima of the spectrum inside the band
    peaks = (masked == ndimage.maximum_filter(masked, size=5)) & (masked > 0.02 * p1)
    pidx = np.flatnonzero(peaks)
    pk = np.array([refine(int(q)) for q in pidx])
    pp = masked.flat[pidx]
    # the first order is the lowest-frequency strong peak, not always the strongest: where
    # the micro-images nearly fill their cells (f-number matched; e.g. a 50 mm f/2.8 lens
    # behind the f/4 microlenses of Hall (2019): 13.3 px discs on a 14 px hexagonal pitch)
    # the disc's transform is near its first zero at the first order, and the second order
    # (pitch / sqrt(3), turned 30 deg) is 3x stronger
    mags = np.linalg.norm(pk, axis=1)
    strong = pp >= FIRST_ORDER_MIN_POWER * p1
    lowest = strong & (mags < 1.05 * mags[strong].min())
    q1 = np.flatnonzero(lowest)[np.argmax(pp[lowest])]
    k1 = pk[q1]
    p1 = float(pp[q1])
    n1 = float(np.linalg.norm(k1))

    def find(angle_deg: float, mag_lo: float, mag_hi: float) -> tuple[float, np.ndarray | None]:
        """Strongest local maximum at ``angle_deg`` (mod 180) from k1 within a |k| range."""
        ang = np.degrees(np.arctan2(pk[:, 1], pk[:, 0]) - np.arctan2(k1[1], k1[0]))
        dang = (ang - angle_deg + 90.0) % 180.0 - 90.0
        mags = np.linalg.norm(pk, axis=1) / n1
        ok = (np.abs(dang) < 6.0) & (mags > mag_lo) & (mags < mag_hi)
        if not ok.any():
            return 0.0, None
        q = np.flatnonzero(ok)[np.argmax(pp[ok])]
        v = pk[q]
        # the representative on the +angle side of k1 (peaks come in +- pairs)
        if np.cos(np.radians(angle_deg)) * (v @ k1) < 0 or (
                angle_deg == 90.0 and (k1[0] * v[1] - k1[1] * v[0]) < 0):
            v = -v
        return float(pp[q]) / p1, v

    s60, k60 = find(60.0, 0.93, 1.07)
    s120, _ = find(120.0, 0.93, 1.07)
    s90, k90 = find(90.0, 0.6, 1.67)
    hex_score = min(s60, s120)
    if layout is None:
        if hex_score > 0.15 and k60 is not None:
            layout = "hexagonal"
        elif s90 > 0.05 and k90 is not None:
            layout = "rectangular"
        else:
            raise PlenoptrackError(
                "cannot tell the microlens layout: the white image's spectrum shows neither "
                "hexagonal (60 deg) nor rectangular (90 deg) first-order peaks", source)
    k2 = k60 if layout == "hexagonal" else k90
    if k2 is None:
        raise PlenoptrackError(
            f"the white image's spectrum shows no {layout} lattice (no first-order peak "
            f"{'60' if layout == 'hexagonal' else '90'} deg from the strongest one)", source)
    recip = np.stack([k1, k2])
    basis = _canonical_basis(np.linalg.inv(recip).T, layout)
    recip = np.linalg.inv(basis).T  # rows b_m with a_n . b_m = delta_nm
    # lattice phase: I ~ sum_m F_m cos(2 pi b_m.(x - c)) => arg C_m = -2 pi b_m.c
    r0, c0 = rs.start, cs.start
    frac = np.array([-np.angle(_dft_at(patch, r0, c0, recip[m])) / (2 * np.pi)
                     for m in range(2)])
    origin = frac @ basis
    # move the origin to the node nearest the crop centre
    centre = np.array([c0 + (cw - 1) / 2.0, r0 + (ch - 1) / 2.0])
    n_shift = np.round((centre - origin) @ np.linalg.inv(basis))
    origin = origin + n_shift @ basis
    # guard against a sign flip of the first-order coefficient: keep the brightest
    # of the lattice and its half-period shifts
    best, best_val = origin, -np.inf
    ij = nodes_in_box(origin, basis, r0, c0, ch, cw, margin=np.linalg.norm(basis[0]))
    for sh in ((0.0, 0.0), (0.5, 0.5), (0.5, 0.0), (0.0, 0.5)):
        o = origin + np.array(sh) @ basis
        pts = o + ij @ basis
        rr = np.clip(np.round(pts[:, 1]).astype(int), 0, img.shape[0] - 1)
        cc = np.clip(np.round(pts[:, 0]).astype(int), 0, img.shape[1] - 1)
        val = float(img[rr, cc].mean())
        if val > best_val * (1 + 1e-6):
            best, best_val = o, val
    return Lattice(layout=layout, origin=best, basis=basis, peak_ratio=ratio,
                    modulation=float(modulation))


def fit_lattice(ij: np.ndarray, xy: np.ndarray, grid: MicrolensGrid) -> dict:
    """Affine fit, then the polynomial correction if an F-test supports it.

    Parameters
    ----------
    ij : ndarray of int (N, 2)
        Lattice indices of the measured micro-images.
    xy : ndarray (N, 2)
        Their measured centres ``(x_px, y_px)``.
    grid : MicrolensGrid
        The current lattice (starting point; its layout and image shape are kept).

    Returns
    -------
    dict
        ``origin`` (2,) and ``basis`` (2, 2), px; ``distortion`` (2, N_POLY) polynomial
        coefficients, px (zeros when affine); ``inliers`` (N,) bool; ``poly``: whether
        the correction is kept; ``f_stat``: its F statistic (NaN when too few
        micro-images to test it).
    """
    o_a, b_a, d_a, inl_a = robust_fit(ij, xy, grid, use_poly=False)
    trial = MicrolensGrid(grid.layout, grid.image_shape, o_a, b_a, ij[:0], np.zeros((0, 2)),
                          np.zeros(0))
    use = False
    o, b, d, inl = o_a, b_a, d_a, inl_a
    if inl_a.sum() > 4 * (3 + N_POLY):
        o_p, b_p, d_p, inl_p = robust_fit(ij, xy, trial, use_poly=True)
        # compare both models on the same (poly) inlier set
        trial_p = MicrolensGrid(grid.layout, grid.image_shape, o_p, b_p, ij[:0],
                                np.zeros((0, 2)), np.zeros(0), distortion_px=d_p)
        rss_p = float(np.sum((trial_p.model_px(ij[inl_p]) - xy[inl_p]) ** 2))
        o_r, b_r, _, _ = robust_fit(ij, xy, trial, use_poly=False, keep=inl_p)
        trial_r = MicrolensGrid(grid.layout, grid.image_shape, o_r, b_r, ij[:0],
                                np.zeros((0, 2)), np.zeros(0))
        rss_a = float(np.sum((trial_r.model_px(ij[inl_p]) - xy[inl_p]) ** 2))
        df2 = 2 * int(inl_p.sum()) - 2 * (3 + N_POLY)
        f_stat = ((rss_a - rss_p) / (2 * N_POLY)) / max(rss_p / df2, 1e-30)
        if f_stat > POLY_F_THRESHOLD:
            use = True
            o, b, d, inl = o_p, b_p, d_p, inl_p
    else:
        f_stat = float("nan")
    return {"origin": o, "basis": b, "distortion": d, "inliers": inl, "poly": use,
            "f_stat": f_stat}


def robust_fit(ij: np.ndarray, xy: np.ndarray, grid: MicrolensGrid, use_poly: bool,
               keep: np.ndarray | None = None) -> tuple[np.ndarray, ...]:
    """Least-squares lattice (+ optional polynomial) fit with iterative outlier rejection.

    Parameters
    ----------
    ij : ndarray of int (N, 2)
        Lattice indices.
    xy : ndarray (N, 2)
        Measured centres ``(x_px, y_px)``.
    grid : MicrolensGrid
        Starting lattice; its model normalises the polynomial terms.
    use_poly : bool
        Fit the polynomial correction of :func:`~plenoptrack.mla.grid.poly_terms` too.
    keep : ndarray of bool (N,), optional
        Only these points may be inliers.

    Returns
    -------
    origin : ndarray (2,)
        px.
    basis : ndarray (2, 2)
        px.
    distortion : ndarray (2, N_POLY)
        px (zeros without ``use_poly``).
    inliers : ndarray of bool (N,)
        Points within :data:`REJECT_SIGMA` robust sigma of the fit.
    """
    n = len(ij)
    inl = np.ones(n, bool) if keep is None else keep.copy()
    origin, basis = grid.origin_px.copy(), grid.basis_px.copy()
    dist = np.zeros((2, N_POLY))
    cols = [np.ones(n), ij[:, 0].astype(float), ij[:, 1].astype(float)]
    if use_poly:
        # normalised positions from the starting lattice: a lattice update moves them by
        # far less than the precision the (smooth, small) correction needs
        q = (grid.lattice_px(ij) - grid.sensor_centre_px) / grid.half_diagonal_px
        x = np.column_stack(cols + [poly_terms(q)])
    else:
        x = np.column_stack(cols)
    for _ in range(12):
        if inl.sum() < x.shape[1] * 2:
            raise PlenoptrackError("too few micro-images to fit the microlens lattice")
        coef, *_ = np.linalg.lstsq(x[inl], xy[inl], rcond=None)
        origin, basis = coef[0], coef[1:3]
        dist = coef[3:].T if use_poly else np.zeros((2, N_POLY))
        res = np.linalg.norm(x @ coef - xy, axis=1)
        sigma = max(float(np.median(res[inl])) / 1.1774, 1e-9)  # Rayleigh median
        new = res <= REJECT_SIGMA * sigma
        if keep is not None:
            new &= keep
        if np.array_equal(new, inl):
            break
        inl = new
    return origin, basis, dist, inl


def crop_window(img: np.ndarray, size: int) -> tuple[slice, slice]:
    """A crop of at most ``size`` px per side centred on the brightness centroid.

    Returns the row and column slices.
    """
    h, w = img.shape
    ch, cw = min(h, size), min(w, size)
    step = max(1, int(max(h, w) // 512))
    sub = img[::step, ::step].astype(np.float64)
    tot = sub.sum()
    yy = (np.arange(sub.shape[0]) * step) @ sub.sum(axis=1) / tot
    xx = sub.sum(axis=0) @ (np.arange(sub.shape[1]) * step) / tot
    r0 = int(np.clip(round(yy - ch / 2), 0, h - ch))
    c0 = int(np.clip(round(xx - cw / 2), 0, w - cw))
    return slice(r0, r0 + ch), slice(c0, c0 + cw)


def nodes_in_box(origin: np.ndarray, basis: np.ndarray, r0: int, c0: int, h: int, w: int,
                 margin: float = 0.0) -> np.ndarray:
    """Integer lattice indices whose node lies in a box (with ``margin`` px around).

    Parameters
    ----------
    origin : ndarray (2,)
        Lattice origin, px.
    basis : ndarray (2, 2)
        Basis rows ``a1, a2``, px.
    r0, c0 : int
        Top-left pixel (row, column) of the box.
    h, w : int
        Box height and width, px.
    margin : float
        Margin around the box, px.

    Returns
    -------
    ndarray of int (N, 2)
    """
    inv = np.linalg.inv(basis)
    corners = np.array([[c0 - margin, r0 - margin], [c0 + w - 1 + margin, r0 - margin],
                        [c0 - margin, r0 + h - 1 + margin],
                        [c0 + w - 1 + margin, r0 + h - 1 + margin]])
    f = (corners - origin) @ inv
    lo = np.floor(f.min(axis=0)).astype(int) - 1
    hi = np.ceil(f.max(axis=0)).astype(int) + 1
    i, j = np.meshgrid(np.arange(lo[0], hi[0] + 1), np.arange(lo[1], hi[1] + 1), indexing="ij")
    ij = np.stack([i.ravel(), j.ravel()], axis=1)
    xy = origin + ij @ basis
    keep = ((xy[:, 0] >= c0 - margin) & (xy[:, 0] <= c0 + w - 1 + margin)
            & (xy[:, 1] >= r0 - margin) & (xy[:, 1] <= r0 + h - 1 + margin))
    return ij[keep]


def enumerate_lenses(grid: MicrolensGrid) -> np.ndarray:
    """Lattice indices of every node whose model centre is within half a pitch of the
    sensor (partial micro-images included).

    Returns an ndarray of int (N, 2).
    """
    h, w = grid.image_shape
    m = grid.pitch_px
    ij = nodes_in_box(grid.origin_px, grid.basis_px, 0, 0, h, w, margin=m + 2)
    xy = grid.model_px(ij)
    keep = ((xy[:, 0] >= -0.5 - m / 2) & (xy[:, 0] <= w - 0.5 + m / 2)
            & (xy[:, 1] >= -0.5 - m / 2) & (xy[:, 1] <= h - 0.5 + m / 2))
    return ij[keep]


def _canonical_basis(a: np.ndarray, layout: str) -> np.ndarray:
    """Reduce a lattice basis: a1 nearest the +x axis, a2 at +60 (hex) or +90 (rect) deg."""
    a1, a2 = a
    cands = []
    for m in range(-2, 3):
        for n in range(-2, 3):
            if m or n:
                cands.append(m * a1 + n * a2)
    cands = np.array(cands)
    lens = np.linalg.norm(cands, axis=1)
    order = np.argsort(lens)
    shortest = cands[order[: 6 if layout == "hexagonal" else 4]]
    ang = np.degrees(np.arctan2(shortest[:, 1], shortest[:, 0]))
    b1 = shortest[np.argmin(np.abs(ang))]
    target = np.degrees(np.arctan2(b1[1], b1[0])) + (60.0 if layout == "hexagonal" else 90.0)
    d = (ang - target + 180.0) % 360.0 - 180.0
    b2 = shortest[np.argmin(np.abs(d))]
    return np.stack([b1, b2])


def _dft_at(patch: np.ndarray, r0: int, c0: int, k: np.ndarray) -> complex:
    """Fourier coefficient ``sum I(x) exp(-2 pi i k.x)`` of a patch, sensor coordinates."""
    ys = r0 + np.arange(patch.shape[0])
    xs = c0 + np.arange(patch.shape[1])
    ex = np.exp(-2j * np.pi * k[0] * xs)
    ey = np.exp(-2j * np.pi * k[1] * ys)
    return complex(ey @ (patch @ ex))


def _dark_reason(img: np.ndarray) -> str | None:
    """Why ``img`` looks like a frame without light (None when it does not).

    The noise is estimated from differences of neighbouring pixels in a subset of full
    rows; an image whose 0.5-99.5 percentile range stays within 8 noise sigma holds no
    usable light.
    """
    rstep = max(1, img.shape[0] // 256)
    rows = img[::rstep]
    noise = MAD_TO_SIGMA * float(np.median(np.abs(np.diff(rows, axis=1)))) / np.sqrt(2.0)
    p_lo, p_hi = np.percentile(rows, [0.5, 99.5])
    if p_hi - p_lo <= 8.0 * noise or p_hi <= 0:
        return (f"its brightness range ({p_hi - p_lo:.3g} counts, 0.5-99.5 percentile) is "
                f"within the noise ({noise:.3g} counts RMS)")
    return None
