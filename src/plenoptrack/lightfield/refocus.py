"""Computational refocusing (seed Eq. 3, shift-and-add) and focal stacks.

A refocused image is computed on the same ``(s', t')`` grid as the perspective views
(:class:`~plenoptrack.lightfield.views.Views`; pixel ``(row, col)`` at ``s' = s0 +
col * step``, ``t' = t0 + row * step``, mm)::

    E(s', t') = sum_m A_m L(u_m, v_m, s_m, t_m) / sum_m A_m      (valid samples only)

where ``(s_m, t_m) = sampler(s', t', u_m, v_m)`` is the microlens-plane point that the
ray through aperture point ``(u_m, v_m)`` and virtual-sensor point ``(s', t')`` crosses.
The thin lens (:class:`ThinLensSampler`, seed Eq. 2) gives ``s = u + (s' - u) / alpha``;
a volumetric calibration (DLFC) will plug in its own sampler with the same signature.
View images are read bilinearly; invalid (NaN) or off-image samples are left out and
the weights renormalised per output pixel.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Protocol, runtime_checkable

import numpy as np
import pandas as pd
from numba import njit, prange

from plenoptrack.errors import PlenoptrackError
from plenoptrack.lightfield.views import Views

DEFAULT_MIN_WEIGHT = 0.05


@runtime_checkable
class RaySampler(Protocol):
    """Maps virtual-sensor points and aperture points to microlens-plane points.

    ``sampler(s_prime, t_prime, u, v) -> (s, t)``: ``s_prime, t_prime`` are arrays of
    the refocus plane coordinates (mm, microlens-plane frame), ``u, v`` scalars (mm on
    the aperture plane); returns arrays ``(s, t)`` of the same shape (mm). A sampler may
    also define ``affine(u, v) -> (scale, offset_s, offset_t)`` meaning ``s = scale *
    s' + offset_s`` and ``t = scale * t' + offset_t``; refocusing then takes a fast path.
    """

    def __call__(self, s_prime: np.ndarray, t_prime: np.ndarray, u: float,
                 v: float) -> tuple[np.ndarray, np.ndarray]: ...


@dataclass(frozen=True)
class ThinLensSampler:
    """Thin-lens refocusing at ``alpha = l_i' / l_i`` (seed Eq. 2).

    ``s = u + (s' - u) / alpha``, ``t = v + (t' - v) / alpha`` (all mm).
    """

    alpha: float

    def __post_init__(self) -> None:
        if not (np.isfinite(self.alpha) and self.alpha > 0):
            raise PlenoptrackError(f"alpha must be a positive number, got {self.alpha}")

    def __call__(self, s_prime, t_prime, u, v):
        a = self.alpha
        return (u + (np.asarray(s_prime) - u) / a, v + (np.asarray(t_prime) - v) / a)

    def affine(self, u: float, v: float) -> tuple[float, float, float]:
        k = 1.0 / self.alpha
        return k, u * (1.0 - k), v * (1.0 - k)


@njit(cache=True)
def bilinear_acc(img, m, x, y, a):  # pragma: no cover - numba
    """Weighted bilinear read of view m at (x=col, y=row): (sum w*val, sum w) of valid."""
    _, h, w = img.shape
    if not (x >= 0.0 and x <= w - 1.0 and y >= 0.0 and y <= h - 1.0):
        return 0.0, 0.0
    x0 = min(int(x), w - 2)
    y0 = min(int(y), h - 2)
    fx = x - x0
    fy = y - y0
    num = 0.0
    den = 0.0
    for dy in range(2):
        wy = fy if dy else 1.0 - fy
        if wy == 0.0:
            continue
        for dx in range(2):
            wx = fx if dx else 1.0 - fx
            if wx == 0.0:
                continue
            val = img[m, y0 + dy, x0 + dx]
            if val == val:
                ww = a * wx * wy
                num += ww * val
                den += ww
    return num, den


@njit(parallel=True, cache=True)
def _refocus_affine(images, weights, scale, bx, by, min_den, out):  # pragma: no cover
    """Shift-and-add with per-view affine maps col = scale*c + bx[m], row = scale*r + by[m]."""
    n_v, n_r, n_c = images.shape
    for r in prange(n_r):
        num = np.zeros(n_c)
        den = np.zeros(n_c)
        for m in range(n_v):
            a = weights[m]
            if a == 0.0:
                continue
            y = scale * r + by[m]
            if not (y >= 0.0 and y <= n_r - 1.0):
                continue
            y0 = min(int(y), n_r - 2)
            fy = y - y0
            w0 = a * (1.0 - fy)
            w1 = a * fy
            # columns c whose sample x = scale*c + bx lies in [0, n_c - 1]
            c_lo = max(0, int(np.ceil(-bx[m] / scale)))
            c_hi = min(n_c - 1, int(np.floor((n_c - 1.0 - bx[m]) / scale)))
            for c in range(c_lo, c_hi + 1):
                x = scale * c + bx[m]
                if x < 0.0:
                    x = 0.0
                x0 = min(int(x), n_c - 2)
                fx = x - x0
                gx = 1.0 - fx
                nn = 0.0
                dd = 0.0
                v = images[m, y0, x0]
                if v == v:
                    ww = w0 * gx
                    nn += ww * v
                    dd += ww
                v = images[m, y0, x0 + 1]
                if v == v:
                    ww = w0 * fx
                    nn += ww * v
                    dd += ww
                if w1 != 0.0:
                    v = images[m, y0 + 1, x0]
                    if v == v:
                        ww = w1 * gx
                        nn += ww * v
                        dd += ww
                    v = images[m, y0 + 1, x0 + 1]
                    if v == v:
                        ww = w1 * fx
                        nn += ww * v
                        dd += ww
                num[c] += nn
                den[c] += dd
        for c in range(n_c):
            out[r, c] = num[c] / den[c] if den[c] >= min_den and den[c] > 0.0 else np.nan


@njit(parallel=True, cache=True)
def _accumulate_map(images, m, cols, rows, a, num, den):  # pragma: no cover - numba
    """num/den += weighted bilinear reads of view m at arbitrary (cols, rows) maps."""
    n_r, n_c = cols.shape
    for r in prange(n_r):
        for c in range(n_c):
            nn, dd = bilinear_acc(images, m, cols[r, c], rows[r, c], a)
            num[r, c] += nn
            den[r, c] += dd


def aperture_weights(views: Views, aperture=None) -> np.ndarray:
    """Aperture function ``A(u, v)`` as one weight per view.

    Parameters
    ----------
    views : Views
    aperture : None, float, or array
        ``None``: every view, weight 1. A number: circular aperture of that diameter
        in sensor pixels of view offset (``du**2 + dv**2 < (d/2)**2``). A boolean array
        ``(n_views,)``: the views to use. An integer array: indices of the views to use
        (e.g. the views in which a particle was found). A float array ``(n_views,)``:
        the weights themselves.

    Returns
    -------
    weights : ndarray of float64, shape (n_views,)
    """
    n = views.n_views
    if aperture is None:
        return np.ones(n)
    if np.isscalar(aperture) and not isinstance(aperture, (bool, np.bool_)):
        d = float(aperture)
        if not (np.isfinite(d) and d > 0):
            raise PlenoptrackError(f"aperture diameter must be positive, got {aperture}")
        r2 = (views.offsets_px ** 2).sum(axis=1)
        return (r2 < (d / 2.0) ** 2).astype(float)
    arr = np.asarray(aperture)
    if arr.dtype == bool:
        if arr.shape != (n,):
            raise PlenoptrackError(f"aperture mask must have {n} entries, got {arr.shape}")
        return arr.astype(float)
    if arr.dtype.kind in "iu":
        if arr.size and (arr.min() < 0 or arr.max() >= n):
            raise PlenoptrackError(f"aperture view indices must be in [0, {n})")
        w = np.zeros(n)
        w[arr.ravel()] = 1.0
        return w
    w = arr.astype(float).ravel()
    if w.shape != (n,) or not np.isfinite(w).all() or (w < 0).any():
        raise PlenoptrackError(f"aperture weights must be {n} finite non-negative numbers")
    return w


def _resolve_sampler(views: Views, alpha, z_mm, sampler) -> tuple[RaySampler, float, float]:
    given = sum(x is not None for x in (alpha, z_mm, sampler))
    if given != 1:
        raise PlenoptrackError("give exactly one of alpha, z_mm or sampler")
    if sampler is not None:
        return sampler, float("nan"), float("nan")
    if z_mm is not None:
        optics = views.require_camera().optics
        a = float(optics.alpha_from_z(float(z_mm)))
        if not (np.isfinite(a) and a > 0):
            raise PlenoptrackError(f"depth z = {z_mm} mm has no real image (alpha = {a})")
        return ThinLensSampler(a), a, float(z_mm)
    a = float(alpha)
    z = float("nan")
    cam = views.camera if views.camera is not None else views.grid.camera
    if cam is not None and cam.main_lens.focal_length_mm is not None \
            and cam.main_lens.magnification is not None:
        z = float(cam.optics.z_from_alpha(a))
    return ThinLensSampler(a), a, z


def refocus(
    views: Views,
    alpha: float | None = None,
    *,
    z_mm: float | None = None,
    sampler: RaySampler | None = None,
    aperture=None,
    min_weight: float = DEFAULT_MIN_WEIGHT,
) -> np.ndarray:
    """Refocus perspective views onto one plane (seed Eq. 3).

    Parameters
    ----------
    views : Views
        Perspective views; their camera gives ``(u, v)`` and ``(s, t)`` in mm.
    alpha : float, optional
        Refocus parameter ``l_i' / l_i`` (thin lens; 1 = nominal focal plane).
    z_mm : float, optional
        Depth from the nominal focal plane (mm, + away from the camera), converted with
        ``camera.optics.alpha_from_z``.
    sampler : RaySampler, optional
        Any ``(s', t', u, v) -> (s, t)`` mapping (e.g. a calibration polynomial).
        Exactly one of ``alpha``, ``z_mm``, ``sampler`` is given.
    aperture : see :func:`aperture_weights`
        Which views (and with what weight) to integrate.
    min_weight : float
        A pixel whose valid samples carry less than this fraction of the total
        aperture weight is NaN (default 0.05).

    Returns
    -------
    image : ndarray of float32, shape (n_rows, n_cols)
        ``E[row, col]`` at ``(s', t') = views.st_of_pixel(row, col)`` (mm); NaN where
        no (or too little) valid light arrives.
    """
    smp, _, _ = _resolve_sampler(views, alpha, z_mm, sampler)
    w = aperture_weights(views, aperture)
    total = float(w.sum())
    if total <= 0:
        raise PlenoptrackError("the aperture selects no views")
    min_den = float(min_weight) * total
    uv = views.uv_mm
    s0, t0 = views.st0_mm
    step = views.step_mm
    imgs = np.ascontiguousarray(views.images, dtype=np.float32)
    n_r, n_c = views.shape
    out = np.empty((n_r, n_c), dtype=np.float32)
    affine = getattr(smp, "affine", None)
    if affine is not None:
        coeffs = np.array([affine(float(u), float(v)) for u, v in uv]).reshape(-1, 3)
        scale = float(coeffs[0, 0])
        if not np.allclose(coeffs[:, 0], scale):
            affine = None  # per-view scales: use the general path
    if affine is not None:
        bx = (scale * s0 + coeffs[:, 1] - s0) / step
        by = (scale * t0 + coeffs[:, 2] - t0) / step
        _refocus_affine(imgs, w, scale, np.ascontiguousarray(bx), np.ascontiguousarray(by),
                        min_den, out)
        return out
    s_axis, t_axis = views.st_axes_mm()
    sp = np.broadcast_to(s_axis[None, :], (n_r, n_c))
    tp = np.broadcast_to(t_axis[:, None], (n_r, n_c))
    num = np.zeros((n_r, n_c))
    den = np.zeros((n_r, n_c))
    for m in range(views.n_views):
        if w[m] == 0:
            continue
        s, t = smp(sp, tp, float(uv[m, 0]), float(uv[m, 1]))
        cols = np.ascontiguousarray((np.asarray(s, dtype=float) - s0) / step)
        rows = np.ascontiguousarray((np.asarray(t, dtype=float) - t0) / step)
        if cols.shape != (n_r, n_c) or rows.shape != (n_r, n_c):
            raise PlenoptrackError("the ray sampler returned arrays of the wrong shape")
        _accumulate_map(imgs, m, cols, rows, float(w[m]), num, den)
    with np.errstate(divide="ignore", invalid="ignore"):
        res = np.where((den >= min_den) & (den > 0), num / den, np.nan)
    out[:] = res
    return out


@dataclass
class FocalStack:
    """Refocused planes on the views' ``(s', t')`` grid.

    Attributes
    ----------
    images : ndarray of float32, shape (n_planes, n_rows, n_cols)
        ``images[k, row, col]`` at ``(s', t') = views.st_of_pixel(row, col)`` mm.
    table : pandas.DataFrame
        Columns ``index, alpha, z_mm`` (``z_mm`` relative to the nominal focal plane,
        + away from the camera; NaN where the optics are unknown or a custom sampler
        was used).
    views : Views
        The views the stack was made from (geometry: ``st_of_pixel``).
    """

    images: np.ndarray
    table: pd.DataFrame
    views: Views


def focal_stack(
    views: Views,
    alphas: np.ndarray | None = None,
    *,
    z_mm: np.ndarray | None = None,
    samplers: list[RaySampler] | None = None,
    aperture=None,
    min_weight: float = DEFAULT_MIN_WEIGHT,
) -> FocalStack:
    """Refocus at a sequence of planes.

    Parameters
    ----------
    views : Views
    alphas : array of float, optional
        Refocus parameters (thin lens).
    z_mm : array of float, optional
        Depths (mm from the nominal focal plane), converted through the thin lens.
    samplers : list of RaySampler, optional
        One custom sampler per plane. Exactly one of the three is given.
    aperture, min_weight
        As :func:`refocus`.

    Returns
    -------
    FocalStack
        ``images`` of shape ``(n_planes, n_rows, n_cols)`` float32 and the plane table.
    """
    if sum(x is not None for x in (alphas, z_mm, samplers)) != 1:
        raise PlenoptrackError("give exactly one of alphas, z_mm or samplers")
    if alphas is not None:
        planes = [dict(alpha=float(a)) for a in np.atleast_1d(alphas)]
    elif z_mm is not None:
        planes = [dict(z_mm=float(z)) for z in np.atleast_1d(z_mm)]
    else:
        planes = [dict(sampler=s) for s in samplers]
    if not planes:
        raise PlenoptrackError("a focal stack needs at least one plane")
    n_r, n_c = views.shape
    images = np.empty((len(planes), n_r, n_c), dtype=np.float32)
    rows = []
    for k, kw in enumerate(planes):
        smp, a, z = _resolve_sampler(views, kw.get("alpha"), kw.get("z_mm"), kw.get("sampler"))
        images[k] = refocus(views, sampler=smp, aperture=aperture, min_weight=min_weight)
        rows.append((k, a, z))
    table = pd.DataFrame(rows, columns=["index", "alpha", "z_mm"])
    return FocalStack(images=images, table=table, views=views)
