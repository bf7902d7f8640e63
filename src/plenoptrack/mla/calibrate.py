"""Microlens-grid calibration from a white (flat-field) image.

:func:`calibrate_white` finds the micro-image lattice of a white image without any user
input and returns a :class:`~plenoptrack.mla.grid.MicrolensGrid`:

1. the dark frame is subtracted (clipped at 0) and an image without light is refused;
2. layout (hexagonal or rectangular), pitch and rotation are read from the first-order
   peaks of the power spectrum of a (Hann-windowed, mean-removed) central crop; the peak
   positions are refined below one frequency bin by a parabola through the log power of
   the peak and its neighbours, and the lattice phase (offset) comes from the discrete
   Fourier coefficients at the refined peaks;
3. every micro-image centre is refined sub-pixel by an iterated, background-removed,
   intensity-weighted centroid in a soft-edged disc about the predicted centre (the disc
   moves with the estimate, so its fixed point is the point of symmetry of the
   micro-image);
4. an affine lattice (origin + two basis vectors; lattice indices from rounding the
   predicted fractional indices) is fitted by least squares to the refined centres with
   iterative robust (median-based, 4 sigma) outlier rejection, and the polynomial
   correction of :func:`~plenoptrack.mla.grid.poly_terms` is added only when an F-test
   says it explains significantly more than noise (so a perfect lattice stays affine);
5. the grid keeps every lattice node whose micro-image (a disc of half the
   nearest-neighbour spacing about its model centre) lies fully within the span of the
   pixel centres ``[0, W-1] x [0, H-1]`` and that
   belongs to the lit area of the array: nodes whose micro-image contrast exceeds 30 % of
   the typical lens, plus dim or dead nodes enclosed by lit ones (holes in the lit map
   in lattice-index space). Dead lenses keep NaN measured centres.

Coordinates are sensor pixels, ``x_px`` = column, ``y_px`` = row, centre of the top-left
pixel at (0, 0).
"""

from __future__ import annotations

import math
import os
import warnings
from dataclasses import dataclass

import numpy as np
from numba import njit, prange

from plenoptrack.camera import Camera
from plenoptrack.errors import PlenoptrackError
from plenoptrack.mla.grid import N_POLY, MicrolensGrid, poly_terms

#: Largest crop (px per side) used for the spectral lattice detection.
DETECT_CROP_PX = 1024
#: Smallest micro-image pitch that can be detected, px.
MIN_PITCH_PX = 3.0
#: A node is "lit" when its micro-image contrast exceeds this fraction of the typical lens.
LIT_FRACTION = 0.3
#: Nodes dimmer than this fraction of the typical lens contrast are not measured (NaN).
MEASURE_FRACTION = 0.1
#: Radius of the centroid window as a fraction of the nearest-neighbour spacing.
CENTROID_RADIUS_FRACTION = 0.5
#: Radius of the disc in which the brightness of a micro-image is measured (fraction of
#: the nearest-neighbour spacing).
BRIGHTNESS_RADIUS_FRACTION = 0.3
#: Outlier threshold of the robust lattice fit, in robust standard deviations.
REJECT_SIGMA = 4.0
#: F statistic above which the polynomial correction is kept.
POLY_F_THRESHOLD = 10.0

_LAYOUT_ALIASES = {
    None: None, "auto": None, "hexagonal": "hexagonal", "hex": "hexagonal",
    "rectangular": "rectangular", "rect": "rectangular",
}


# --------------------------------------------------------------------------- kernels
@njit(cache=True, nogil=True, parallel=True)
def _refine_centroids(img, x0, y0, bg, radius, n_iter, tol, max_shift):  # pragma: no cover
    """Iterated soft-disc centroids about starting points (numba kernel).

    Parameters
    ----------
    img : float32 [row, col]
    x0, y0 : float64 (N,)
        Starting centres, px.
    bg : float64 (N,)
        Background level subtracted (clipped at 0) before weighting.
    radius : float
        Window radius, px; pixel weights fall linearly from 1 to 0 over
        ``radius - 0.5 .. radius + 0.5``.
    n_iter : int
    tol : float
        Stop when the centre moves less than this, px.
    max_shift : float
        A centre that ends further than this from its start is marked failed.

    Returns
    -------
    x, y : float64 (N,)
        Refined centres (NaN where the window leaves the image, is empty, or ran away).
    mass : float64 (N,)
        Background-removed weighted intensity in the final window.
    """
    h, w = img.shape
    n = x0.shape[0]
    ox = np.full(n, np.nan)
    oy = np.full(n, np.nan)
    mass = np.zeros(n)
    rr = radius + 0.5
    for k in prange(n):
        x = x0[k]
        y = y0[k]
        b = bg[k]
        ok = True
        sw = 0.0
        for _ in range(n_iter):
            c0 = int(math.floor(x - rr))
            c1 = int(math.ceil(x + rr))
            r0 = int(math.floor(y - rr))
            r1 = int(math.ceil(y + rr))
            if c0 < 0 or r0 < 0 or c1 > w - 1 or r1 > h - 1:
                ok = False
                break
            sw = 0.0
            sx = 0.0
            sy = 0.0
            for r in range(r0, r1 + 1):
                dy = r - y
                for c in range(c0, c1 + 1):
                    dx = c - x
                    wt = rr - math.sqrt(dx * dx + dy * dy)
                    if wt <= 0.0:
                        continue
                    if wt > 1.0:
                        wt = 1.0
                    v = img[r, c] - b
                    if v <= 0.0:
                        continue
                    wt *= v
                    sw += wt
                    sx += wt * dx
                    sy += wt * dy
            if sw <= 0.0:
                ok = False
                break
            ddx = sx / sw
            ddy = sy / sw
            x += ddx
            y += ddy
            if ddx * ddx + ddy * ddy < tol * tol:
                break
        if ok and (x - x0[k]) ** 2 + (y - y0[k]) ** 2 <= max_shift * max_shift:
            ox[k] = x
            oy[k] = y
            mass[k] = sw
    return ox, oy, mass


@njit(cache=True, nogil=True, parallel=True)
def _disc_means(img, x0, y0, radius):  # pragma: no cover
    """Mean of the on-sensor pixels within ``radius`` of each point (numba kernel).

    Returns the means (NaN where no pixel is on the sensor) and the fraction of the
    disc's pixels that lie on the sensor.
    """
    h, w = img.shape
    n = x0.shape[0]
    out = np.full(n, np.nan)
    frac = np.zeros(n)
    r2 = radius * radius
    for k in prange(n):
        x = x0[k]
        y = y0[k]
        c0 = int(math.ceil(x - radius))
        c1 = int(math.floor(x + radius))
        r0 = int(math.ceil(y - radius))
        r1 = int(math.floor(y + radius))
        tot = 0
        cnt = 0
        s = 0.0
        for r in range(r0, r1 + 1):
            for c in range(c0, c1 + 1):
                if (c - x) ** 2 + (r - y) ** 2 > r2:
                    continue
                tot += 1
                if r < 0 or c < 0 or r >= h or c >= w:
                    continue
                cnt += 1
                s += img[r, c]
        if cnt > 0:
            out[k] = s / cnt
            frac[k] = cnt / tot
    return out, frac


# ------------------------------------------------------------------ preparation
def _prepare(white: np.ndarray, dark: np.ndarray | None, source) -> np.ndarray:
    """Dark-subtracted float32 white image; refuse images without usable light."""
    img = np.asarray(white)
    if img.ndim != 2:
        raise PlenoptrackError(f"white image must be 2-D [row, col], got shape {img.shape}",
                               source)
    if min(img.shape) < 16:
        raise PlenoptrackError(f"white image is too small ({img.shape[1]}x{img.shape[0]} px)",
                               source)
    img = img.astype(np.float32, copy=True)
    if not np.isfinite(img).all():
        n_bad = int((~np.isfinite(img)).sum())
        raise PlenoptrackError(f"white image holds {n_bad} NaN/Inf pixel values", source)
    if dark is not None:
        d = np.asarray(dark)
        if d.shape != img.shape:
            raise PlenoptrackError(
                f"dark frame is {d.shape[-1]}x{d.shape[0]} px but the white image is "
                f"{img.shape[1]}x{img.shape[0]} px", source)
        d = d.astype(np.float32, copy=False)
        if not np.isfinite(d).all():
            raise PlenoptrackError("dark frame holds NaN/Inf pixel values", source)
        np.subtract(img, d, out=img)
        np.maximum(img, 0.0, out=img)
    lo, hi = float(img.min()), float(img.max())
    after = " after dark subtraction" if dark is not None else ""
    if hi <= 0.0:
        raise PlenoptrackError(f"white image is dark: every pixel is {hi:g} counts{after}",
                               source)
    if hi == lo:
        raise PlenoptrackError(
            f"white image is uniform: every pixel is {hi:g} counts{after}, so it shows no "
            "micro-images (saturated, or micro-images that overlap: a main-lens f-number "
            "below the microlenses')", source)
    return img


def _dark_reason(img: np.ndarray) -> str | None:
    """Why ``img`` looks like a frame without light (None when it does not).

    The noise is estimated from differences of neighbouring pixels in a subset of full
    rows; an image whose 0.5-99.5 percentile range stays within 8 noise sigma holds no
    usable light.
    """
    rstep = max(1, img.shape[0] // 256)
    rows = img[::rstep]
    noise = 1.4826 * float(np.median(np.abs(np.diff(rows, axis=1)))) / np.sqrt(2.0)
    p_lo, p_hi = np.percentile(rows, [0.5, 99.5])
    if p_hi - p_lo <= 8.0 * noise or p_hi <= 0:
        return (f"its brightness range ({p_hi - p_lo:.3g} counts, 0.5-99.5 percentile) is "
                f"within the noise ({noise:.3g} counts RMS)")
    return None


# ------------------------------------------------------------------ detection
#: least power of a spectral peak, relative to the strongest, to be the lattice's first
#: order (harmonics aliased from above the Nyquist frequency stay below 1 %)
FIRST_ORDER_MIN_POWER = 0.05


@dataclass
class _Lattice:
    layout: str
    origin: np.ndarray  # (2,) px
    basis: np.ndarray  # (2, 2) rows a1, a2, px
    peak_ratio: float  # first-order peak power over the spectral background
    modulation: float  # modulation depth of the first-order component


def _crop_window(img: np.ndarray, size: int) -> tuple[slice, slice]:
    """A crop of at most ``size`` px per side centred on the brightness centroid."""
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


def _dft_at(patch: np.ndarray, r0: int, c0: int, k: np.ndarray) -> complex:
    """Fourier coefficient ``sum I(x) exp(-2 pi i k.x)`` of a patch, sensor coordinates."""
    ys = r0 + np.arange(patch.shape[0])
    xs = c0 + np.arange(patch.shape[1])
    ex = np.exp(-2j * np.pi * k[0] * xs)
    ey = np.exp(-2j * np.pi * k[1] * ys)
    return complex(ey @ (patch @ ex))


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


def _detect_lattice(img: np.ndarray, layout: str | None, source) -> _Lattice:
    """Layout, basis and origin of the micro-image lattice from the power spectrum."""
    from scipy import ndimage

    rs, cs = _crop_window(img, DETECT_CROP_PX)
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
    ij = _nodes_in_box(origin, basis, r0, c0, ch, cw, margin=np.linalg.norm(basis[0]))
    for sh in ((0.0, 0.0), (0.5, 0.5), (0.5, 0.0), (0.0, 0.5)):
        o = origin + np.array(sh) @ basis
        pts = o + ij @ basis
        rr = np.clip(np.round(pts[:, 1]).astype(int), 0, img.shape[0] - 1)
        cc = np.clip(np.round(pts[:, 0]).astype(int), 0, img.shape[1] - 1)
        val = float(img[rr, cc].mean())
        if val > best_val * (1 + 1e-6):
            best, best_val = o, val
    return _Lattice(layout=layout, origin=best, basis=basis, peak_ratio=ratio,
                    modulation=float(modulation))


def _nodes_in_box(origin, basis, r0, c0, h, w, margin=0.0) -> np.ndarray:
    """Integer lattice indices whose node lies in the box (with ``margin`` px around)."""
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


# ------------------------------------------------------------------ fitting
def _robust_fit(ij: np.ndarray, xy: np.ndarray, grid: MicrolensGrid, use_poly: bool,
                keep: np.ndarray | None = None) -> tuple[np.ndarray, ...]:
    """Least-squares lattice (+ optional polynomial) fit with iterative outlier rejection.

    Returns ``(origin, basis, distortion)`` and the boolean inlier mask.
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


def _fit_lattice(ij: np.ndarray, xy: np.ndarray, grid: MicrolensGrid) -> dict:
    """Affine fit, then the polynomial correction if an F-test supports it."""
    o_a, b_a, d_a, inl_a = _robust_fit(ij, xy, grid, use_poly=False)
    trial = MicrolensGrid(grid.layout, grid.image_shape, o_a, b_a, ij[:0], np.zeros((0, 2)),
                          np.zeros(0))
    use = False
    o, b, d, inl = o_a, b_a, d_a, inl_a
    if inl_a.sum() > 4 * (3 + N_POLY):
        o_p, b_p, d_p, inl_p = _robust_fit(ij, xy, trial, use_poly=True)
        # compare both models on the same (poly) inlier set
        trial_p = MicrolensGrid(grid.layout, grid.image_shape, o_p, b_p, ij[:0],
                                np.zeros((0, 2)), np.zeros(0), distortion_px=d_p)
        rss_p = float(np.sum((trial_p.model_px(ij[inl_p]) - xy[inl_p]) ** 2))
        o_r, b_r, _, _ = _robust_fit(ij, xy, trial, use_poly=False, keep=inl_p)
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


def _inside_mask(centres: np.ndarray, radius: float, shape: tuple[int, int]) -> np.ndarray:
    """Micro-images that lie fully on the sensor: the disc of ``radius`` px (half the
    micro-image pitch) about the centre lies within ``[0, W-1] x [0, H-1]`` (the span of
    the pixel centres), as in :func:`plenoptrack.simulate.geometry.micro_image_centres`."""
    h, w = shape
    x, y = centres[:, 0], centres[:, 1]
    return ((x - radius >= 0) & (x + radius <= w - 1)
            & (y - radius >= 0) & (y + radius <= h - 1))


def _background_map(img: np.ndarray, pitch: float) -> tuple[np.ndarray, int, int]:
    """Local dark level between micro-images: the 5th percentile of blocks of about
    three pitches. Returns the block map and the block height and width, px."""
    h, w = img.shape
    blk = int(max(8, round(3 * pitch)))
    nby, nbx = max(1, h // blk), max(1, w // blk)
    by, bx = h // nby, w // nbx
    # subsample the pixels of each block to keep the percentile cheap
    s = max(1, int(np.sqrt(by * bx / 256)))
    sub = img[: nby * by: s, : nbx * bx: s]
    ny, nx = sub.shape[0] // nby, sub.shape[1] // nbx
    vals = sub[: nby * ny, : nbx * nx].reshape(nby, ny, nbx, nx).transpose(0, 2, 1, 3)
    level = np.percentile(vals.reshape(nby, nbx, -1), 5, axis=2)
    return level, by, bx


def _background_at(bgmap: tuple[np.ndarray, int, int], pts: np.ndarray) -> np.ndarray:
    """Bilinear interpolation of the block background map at points ``(x_px, y_px)``."""
    from scipy import ndimage

    level, by, bx = bgmap
    nby, nbx = level.shape
    fy = np.clip((pts[:, 1] - (by - 1) / 2) / by, 0, nby - 1)
    fx = np.clip((pts[:, 0] - (bx - 1) / 2) / bx, 0, nbx - 1)
    return ndimage.map_coordinates(level, [fy, fx], order=1, mode="nearest")


def _measure(img: np.ndarray, pts: np.ndarray, spacing: float, bgmap) -> dict:
    """Refined centroids, brightness and contrast of micro-images predicted at ``pts``."""
    bg = _background_at(bgmap, pts)
    x = np.ascontiguousarray(pts[:, 0], dtype=np.float64)
    y = np.ascontiguousarray(pts[:, 1], dtype=np.float64)
    mean, frac = _disc_means(img, x, y, BRIGHTNESS_RADIUS_FRACTION * spacing)
    cx, cy, mass = _refine_centroids(img, x, y, bg, CENTROID_RADIUS_FRACTION * spacing,
                                     30, 1e-4, 0.25 * spacing)
    return {"x": cx, "y": cy, "mean": mean, "frac": frac, "contrast": mean - bg, "bg": bg}


def _enumerate(grid: MicrolensGrid) -> np.ndarray:
    """Lattice indices of every node whose model centre is within half a pitch of the
    sensor (partial micro-images included)."""
    h, w = grid.image_shape
    m = grid.pitch_px
    ij = _nodes_in_box(grid.origin_px, grid.basis_px, 0, 0, h, w, margin=m + 2)
    xy = grid.model_px(ij)
    keep = ((xy[:, 0] >= -0.5 - m / 2) & (xy[:, 0] <= w - 0.5 + m / 2)
            & (xy[:, 1] >= -0.5 - m / 2) & (xy[:, 1] <= h - 0.5 + m / 2))
    return ij[keep]


def _lit_area(ij: np.ndarray, lit: np.ndarray) -> np.ndarray:
    """Lit nodes plus the unlit nodes they enclose (holes), in lattice-index space."""
    from scipy import ndimage

    lo = ij.min(axis=0)
    shape = tuple(ij.max(axis=0) - lo + 1)
    m = np.zeros(shape, bool)
    m[ij[lit, 0] - lo[0], ij[lit, 1] - lo[1]] = True
    lab, nlab = ndimage.label(m)
    if nlab > 1:  # keep the array: drop isolated lit specks far smaller than it
        sizes = ndimage.sum(m, lab, index=np.arange(1, nlab + 1))
        big = sizes >= max(4, 0.05 * sizes.max())
        m = big[lab - 1] & (lab > 0)
    filled = ndimage.binary_fill_holes(m)
    return filled[ij[:, 0] - lo[0], ij[:, 1] - lo[1]]


# ------------------------------------------------------------------ main entry
def calibrate_white(
    white: np.ndarray,
    *,
    dark: np.ndarray | None = None,
    camera: Camera | None = None,
    layout: str | None = None,
    source: str | os.PathLike | None = None,
) -> MicrolensGrid:
    """Microlens grid of a white (flat-field) image, found without user input.

    Parameters
    ----------
    white : ndarray [row, col]
        White image, counts (any bit depth; float or integer).
    dark : ndarray [row, col], optional
        Dark frame of the same shape, subtracted (result clipped at 0).
    camera : Camera, optional
        Rig description stored in the grid; with a pixel pitch and microlens pitch the
        measured micro-image pitch is compared with the predicted one (``meta``; a
        warning if they differ by more than 5 %).
    layout : {"auto", "hexagonal", "rectangular"}, optional
        Force the layout; default (None or "auto") detects it from the spectrum.
    source : path, optional
        Name of the white image for error messages and ``meta``.

    Returns
    -------
    MicrolensGrid
        Lattice (origin, basis, polynomial correction, px) and the lenses kept: every
        micro-image fully on the sensor within the lit array area. ``meta`` holds the
        fit statistics (``residual_rms_px``, ``n_lenses``, ``n_rejected``, ...).

    Raises
    ------
    PlenoptrackError
        For an image without light ("white image is dark: ..."), NaN values, a dark frame
        of another shape, or when no lattice can be found.
    """
    if layout not in _LAYOUT_ALIASES:
        raise PlenoptrackError(
            f"unknown layout {layout!r}; expected auto, hexagonal or rectangular")
    forced = _LAYOUT_ALIASES[layout]
    img = _prepare(white, dark, source)
    h, w = img.shape
    lat = _detect_lattice(img, forced, source)
    grid = MicrolensGrid(lat.layout, (h, w), lat.origin, lat.basis, np.zeros((0, 2)),
                         np.zeros((0, 2)), np.zeros(0))
    spacing = grid.radius_px * 2  # nearest-neighbour spacing
    bgmap = _background_map(img, spacing)

    # pass 0: refine the lattice on the detection crop, where it is known to be good
    rs, cs = _crop_window(img, DETECT_CROP_PX)
    ij = _nodes_in_box(grid.origin_px, grid.basis_px, rs.start, cs.start,
                       rs.stop - rs.start, cs.stop - cs.start)
    meas = _measure(img, grid.model_px(ij), spacing, bgmap)
    ok = np.isfinite(meas["x"]) & (meas["contrast"] > LIT_FRACTION * np.nanpercentile(
        meas["contrast"], 90))
    if ok.sum() < 12:
        raise PlenoptrackError("too few micro-images found to fit the microlens lattice",
                               source)
    xy = np.column_stack([meas["x"], meas["y"]])
    origin, basis, _, _ = _robust_fit(ij[ok], xy[ok], grid, use_poly=False)
    grid.origin_px, grid.basis_px = origin, basis

    # passes over the whole sensor until the lens set and predictions settle (the
    # centroids iterate to their fixed point, so they do not depend on the start)
    ij, pred, meas = None, None, None
    for _ in range(4):
        ij_new = _enumerate(grid)
        pred_new = grid.model_px(ij_new)
        if (ij is not None and np.array_equal(ij_new, ij)
                and np.max(np.abs(pred_new - pred)) < 0.05 * spacing):
            break
        ij, pred = ij_new, pred_new
        meas = _measure(img, pred, spacing, bgmap)
        inside = _inside_mask(pred, grid.radius_px, (h, w))
        ref = float(np.nanpercentile(meas["contrast"][inside], 90)) if inside.any() else 0.0
        if not ref > 0:
            raise PlenoptrackError("white image is dark: no lit micro-image found", source)
        lit = np.nan_to_num(meas["contrast"], nan=0.0) > LIT_FRACTION * ref
        use = lit & inside & np.isfinite(meas["x"])
        if use.sum() < 12:
            raise PlenoptrackError("too few micro-images found to fit the microlens lattice",
                                   source)
        xy = np.column_stack([meas["x"], meas["y"]])
        fit = _fit_lattice(ij[use], xy[use], grid)
        grid = MicrolensGrid(grid.layout, (h, w), fit["origin"], fit["basis"],
                             np.zeros((0, 2)), np.zeros((0, 2)), np.zeros(0),
                             distortion_px=fit["distortion"])

    # final lens set about the final model
    pred = grid.model_px(ij)
    inside = _inside_mask(pred, grid.radius_px, (h, w))
    ref = float(np.nanpercentile(meas["contrast"][inside], 90))
    contrast = np.nan_to_num(meas["contrast"], nan=0.0)
    lit = contrast > LIT_FRACTION * ref
    area = _lit_area(ij, lit)
    keep = inside & area
    if not keep.any():
        raise PlenoptrackError("no complete lit micro-image on the sensor", source)
    ij_k = ij[keep]
    xy = np.column_stack([meas["x"], meas["y"]])[keep]
    measurable = contrast[keep] > MEASURE_FRACTION * ref
    xy[~measurable] = np.nan
    bright = meas["mean"][keep]
    med = float(np.median(bright[lit[keep]]))
    brightness = bright / med if med > 0 else np.zeros_like(bright)

    used = lit[keep] & np.isfinite(xy[:, 0])
    res = np.linalg.norm(grid.model_px(ij_k[used]) - xy[used], axis=1)
    sigma = max(float(np.median(res)) / 1.1774, 1e-9)
    inl = res <= REJECT_SIGMA * sigma
    meta = {
        "method": "fft-lattice + soft-disc centroid + robust affine"
                  + (" + cubic polynomial" if fit["poly"] else "") + " fit",
        "source": None if source is None else str(source),
        "white_shape": [h, w],
        "dark_subtracted": dark is not None,
        "layout_detected": forced is None,
        "spectral_peak_ratio": float(lat.peak_ratio) if np.isfinite(lat.peak_ratio) else None,
        "spectral_modulation": lat.modulation,
        "pitch_px": grid.pitch_px,
        "rotation_deg": grid.rotation_deg,
        "n_lenses": int(keep.sum()),
        "n_measured": int(np.isfinite(xy[:, 0]).sum()),
        "n_fitted": int(inl.sum()),
        "n_rejected": int((~inl).sum()),
        "n_dim": int((~lit[keep]).sum()),
        "residual_rms_px": float(np.sqrt(np.mean(res[inl] ** 2))) if inl.any() else None,
        "residual_max_px": float(res[inl].max()) if inl.any() else None,
        "polynomial_correction": bool(fit["poly"]),
        "polynomial_f_statistic": None if not np.isfinite(fit["f_stat"])
        else float(fit["f_stat"]),
    }
    if camera is not None:
        _pitch_check(camera, grid, meta)
    return MicrolensGrid(
        layout=grid.layout, image_shape=(h, w), origin_px=grid.origin_px,
        basis_px=grid.basis_px, indices=ij_k, measured_px=xy, brightness=brightness,
        distortion_px=grid.distortion_px, camera=camera, meta=meta,
    )


def _pitch_check(camera: Camera, grid: MicrolensGrid, meta: dict) -> None:
    """Compare the measured micro-image pitch with the camera's prediction (meta, warning)."""
    p_mu, p_px = camera.microlens_array.pitch_mm, camera.sensor.pixel_pitch_mm
    if p_mu is None or p_px is None:
        return
    try:
        scale = camera.micro_image_scale
        how = "p_mu / p_p * (l_i + f_mu) / l_i"
    except PlenoptrackError:
        scale = 1.0
        how = "p_mu / p_p (no main-lens data for the (l_i + f_mu) / l_i scale)"
    predicted = p_mu / p_px * scale
    # nearest-neighbour spacing is the microlens pitch for both layouts
    measured = 2 * grid.radius_px
    rel = measured / predicted - 1.0
    meta["predicted_pitch_px"] = float(predicted)
    meta["predicted_pitch_formula"] = how
    meta["measured_pitch_px"] = float(measured)
    meta["pitch_deviation"] = float(rel)
    if camera.microlens_array.layout is not None and camera.microlens_array.layout != grid.layout:
        warnings.warn(f"the camera file says the microlens layout is "
                      f"{camera.microlens_array.layout} but the white image shows a "
                      f"{grid.layout} lattice", stacklevel=3)
    if abs(rel) > 0.05:
        warnings.warn(f"measured micro-image pitch {measured:.3f} px differs by {100 * rel:+.1f} % "
                      f"from the camera's prediction {predicted:.3f} px ({how})", stacklevel=3)
