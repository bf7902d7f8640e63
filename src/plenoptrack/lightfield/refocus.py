"""Computational refocusing (Hall (2019) Eq. 3, shift-and-add) and focal stacks.

A refocused image is computed on the ``(s', t')`` grid of the perspective views
(:class:`~plenoptrack.lightfield.views.Views`; pixel ``(row, col)`` at ``s' = s0 +
col * step``, ``t' = t0 + row * step``, mm), optionally ``K`` times finer
(``supersample``: output pixel ``(r, c)`` at view-pixel coordinates ``(r / K, c / K)``)::

    E(s', t') = sum_m A_m L(u_m, v_m, s_m, t_m) / sum_m A_m      (valid samples only)

where ``(s_m, t_m)`` is where view ``m`` is read. Two kinds of sampler say where:

* millimetre ray samplers (:class:`RaySampler`): ``(s_m, t_m) = sampler(s', t', u_m,
  v_m)``, the microlens-plane point that the ray through aperture point ``(u_m, v_m)``
  and virtual-sensor point ``(s', t')`` crosses. The thin lens (:class:`ThinLensSampler`,
  Hall (2019) Eq. 2) gives ``s = u + (s' - u) / alpha``; a volumetric calibration plugs in
  its own (:class:`plenoptrack.calibration.sampler.CalibratedSampler`). They need the
  optics (``views.uv_mm``, ``views.st0_mm``).
* the pixel sampler (:class:`PixelShiftSampler`), which needs no optics: view ``m`` is
  read at micro-image-centre sensor position ``x = x_c + (x' - x_c) * scale + shift_px *
  du_m`` (``docs/conventions.md``, "Refocusing in pixel units").

Both end up in one kernel, ``_refocus_affine`` (per-view ``col = scale * c + bx[m]``,
``row = scale * r + by[m]`` in view pixels), whenever the map is affine with one scale
for every view; other samplers go through a general per-pixel path. View images are read
bilinearly; invalid (NaN) or off-image samples are left out and the weights renormalised
per output pixel.
"""

from __future__ import annotations

import math
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from typing import Protocol, runtime_checkable

import numpy as np
import pandas as pd
from numba import njit, prange

from plenoptrack.errors import PlenoptrackError
from plenoptrack.lightfield.views import Views, check_supersample, supersampled_shape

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
    """Thin-lens refocusing at ``alpha = l_i' / l_i`` (Hall (2019) Eq. 2).

    ``s = u + (s' - u) / alpha``, ``t = v + (t' - v) / alpha`` (all mm).

    References
    ----------
    .. [1] E. M. Hall, Development and uncertainty characterization of 3D particle location
       from refocused and perspective shifted plenoptic images, PhD dissertation, Auburn
       University, 2019.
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


def shift_from_alpha(alpha: float | np.ndarray, k: float) -> np.ndarray:
    """Pixel-unit shift of the thin-lens refocus parameter ``alpha``.

    ``S = (1 / alpha - 1) * (k + 1)`` (``docs/conventions.md``, "Refocusing in pixel
    units"): refocusing at ``alpha`` reads view ``m`` ``S * (du_m, dv_m)`` sensor px away
    (plus the ``1 / alpha`` magnification about the optical axis).

    Parameters
    ----------
    alpha : float or array
        ``l_i' / l_i`` (> 0).
    k : float
        ``l_i / f_mu`` (image distance over microlens focal length); by convention the
        micro-image pitch in px when the optics are unknown (:func:`shift_k`).

    Returns
    -------
    shift_px : ndarray of float (0-d for a scalar ``alpha``)
        Sensor px of image displacement per sensor px of view offset.
    """
    return (1.0 / np.asarray(alpha, dtype=float) - 1.0) * (float(k) + 1.0)


def alpha_from_shift(shift_px: float | np.ndarray, k: float) -> np.ndarray:
    """Inverse of :func:`shift_from_alpha`: ``alpha = 1 / (1 + S / (k + 1))``; NaN where
    the shift has no positive alpha (``S <= -(k + 1)``)."""
    d = 1.0 + np.asarray(shift_px, dtype=float) / (float(k) + 1.0)
    with np.errstate(divide="ignore", invalid="ignore"):
        return np.where(d > 0, 1.0 / d, np.nan)


def shift_k(views: Views) -> float:
    """``k`` of :func:`shift_from_alpha` for these views.

    ``l_i / f_mu`` from the camera when the optics are known (``views.has_optics``), else
    the convention ``k := P``, the micro-image pitch in px (``views.grid.pitch_px``): one
    pixel of view offset spans one microlens pitch on the aperture side (the normalised
    light field of Ng-style toolboxes). An alpha without optics is therefore not the
    physical alpha.
    """
    cam = views.optics_camera
    if cam is None:
        return float(views.grid.pitch_px)
    return float(cam.optics.l_i / cam.need("microlens_array", "focal_length_mm"))


@dataclass(frozen=True)
class PixelShiftSampler:
    """Refocusing in micro-image-centre sensor pixels; needs no optics.

    View ``m`` (offset ``(du_m, dv_m)`` px) is read at the micro-image-centre sensor
    position::

        x = x_c + scale * (x' - x_c) + shift_px * du_m
        y = y_c + scale * (y' - y_c) + shift_px * dv_m

    for the output point ``(x', y')`` (px; ``x`` along columns, ``y`` along rows), with
    nominal (not effective) offsets. ``scale = 1`` is a pure shift (``shift_px = 0``: the
    nominal focal plane); the thin lens at ``alpha`` is ``scale = 1 / alpha``, ``shift_px
    = shift_from_alpha(alpha, k)`` (:meth:`from_alpha`).

    Attributes
    ----------
    shift_px : float
        Sensor px of image displacement per sensor px of view offset (dimensionless);
        positive corresponds to ``alpha < 1``.
    scale : float
        Magnification about ``centre_px`` (> 0).
    centre_px : (float, float) or None
        ``(x_c, y_c)``, the optical axis on the sensor, px; None: the grid's sensor centre
        (``MicrolensGrid.sensor_centre_px``, as ``sensor_px_to_mm`` uses).
    """

    shift_px: float
    scale: float = 1.0
    centre_px: tuple[float, float] | None = None

    def __post_init__(self) -> None:
        if not math.isfinite(self.shift_px):
            raise PlenoptrackError(f"shift_px must be a finite number, got {self.shift_px}")
        if not (math.isfinite(self.scale) and self.scale > 0):
            raise PlenoptrackError(f"scale must be a positive number, got {self.scale}")

    @classmethod
    def from_alpha(cls, alpha: float, k: float,
                   centre_px: tuple[float, float] | None = None) -> PixelShiftSampler:
        """The thin lens at ``alpha`` in pixel units with ``k = l_i / f_mu`` (or the
        no-optics convention, :func:`shift_k`)."""
        a = float(alpha)
        if not (math.isfinite(a) and a > 0):
            raise PlenoptrackError(f"alpha must be a positive number, got {alpha}")
        return cls(float(shift_from_alpha(a, k)), 1.0 / a, centre_px)

    def view_affine(self, views: Views) -> tuple[float, np.ndarray, np.ndarray]:
        """Per-view affine map in view pixels: ``col = scale * c + bx[m]``, ``row = scale *
        r + by[m]`` for output view pixel ``(r, c)``.

        ``bx = ((x0_px - x_c) * (scale - 1) + shift_px * du) / step_px`` (and the same in
        ``y``), from ``x = x0_px + col * step_px``.
        """
        xc, yc = (views.grid.sensor_centre_px if self.centre_px is None
                  else np.asarray(self.centre_px, dtype=float))
        g = self.scale - 1.0
        d = views.offsets_px
        bx = ((views.x0_px - xc) * g + self.shift_px * d[:, 0]) / views.step_px
        by = ((views.y0_px - yc) * g + self.shift_px * d[:, 1]) / views.step_px
        return float(self.scale), np.ascontiguousarray(bx), np.ascontiguousarray(by)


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
    """Shift-and-add with per-view affine maps col = scale*c + bx[m], row = scale*r + by[m]
    from output pixel (r, c) of ``out`` (any shape) to view pixels of ``images``."""
    n_v, n_r, n_c = images.shape
    n_ro, n_co = out.shape
    for r in prange(n_ro):
        num = np.zeros(n_co)
        den = np.zeros(n_co)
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
            c_hi = min(n_co - 1, int(np.floor((n_c - 1.0 - bx[m]) / scale)))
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
        for c in range(n_co):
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


Sampler = RaySampler | PixelShiftSampler


@dataclass(frozen=True)
class RefocusPlane:
    """One refocus plane: how the views are read, and what the plane is in every unit.

    Attributes
    ----------
    sampler : RaySampler or PixelShiftSampler
    shift_px : float
        Pixel-unit shift (``docs/conventions.md``): the sampler's own for a
        :class:`PixelShiftSampler`, :func:`shift_from_alpha` for the thin lens, and for any
        other sampler the equivalent shift, the least-squares slope of the sampled sensor
        position against the nominal view offset at the view pixel nearest the optical
        axis.
    alpha : float
        Thin-lens refocus parameter; with a :class:`PixelShiftSampler` its ``1 / scale``,
        or ``alpha_from_shift(shift_px, shift_k(views))`` for a pure shift (not physical
        without optics); NaN for other samplers.
    z_mm : float
        Depth, mm, + away from the camera: from the nominal focal plane (thin lens, needs
        the optics), or the sampler's own ``z_mm`` (a calibrated sampler: target frame);
        NaN when unknown.
    """

    sampler: Sampler
    shift_px: float
    alpha: float
    z_mm: float


def _sampler(views: Views, alpha, z_mm, shift_px, sampler) -> Sampler:
    """The sampler of exactly one of the four ways to name a plane."""
    given = sum(x is not None for x in (alpha, z_mm, shift_px, sampler))
    if given != 1:
        raise PlenoptrackError("give exactly one of alpha, z_mm, shift_px or sampler")
    if sampler is not None:
        return sampler
    if shift_px is not None:
        return PixelShiftSampler(float(shift_px))
    cam = views.optics_camera
    if z_mm is not None:
        if cam is None:
            raise PlenoptrackError(
                "refocusing at a depth z_mm needs the optics (pixel pitch, microlens focal "
                "length, main-lens focal length and magnification) and these views have "
                "none; refocus by alpha or shift_px instead")
        a = float(cam.optics.alpha_from_z(float(z_mm)))
        if not (np.isfinite(a) and a > 0):
            raise PlenoptrackError(f"depth z = {z_mm} mm has no real image (alpha = {a})")
        return ThinLensSampler(a)
    a = float(alpha)
    if cam is not None:
        return ThinLensSampler(a)
    if not (np.isfinite(a) and a > 0):
        raise PlenoptrackError(f"alpha must be a positive number, got {alpha}")
    return PixelShiftSampler.from_alpha(a, shift_k(views))


def _affine_view_px(views: Views, smp: Sampler) -> tuple[float, np.ndarray, np.ndarray] | None:
    """``(scale, bx, by)`` in view pixels when ``smp`` is affine with one scale, else None."""
    view_affine = getattr(smp, "view_affine", None)
    if view_affine is not None:
        return view_affine(views)
    affine = getattr(smp, "affine", None)
    if affine is None:
        return None
    uv = views.uv_mm
    coeffs = np.array([affine(float(u), float(v)) for u, v in uv]).reshape(-1, 3)
    scale = float(coeffs[0, 0])
    if not np.allclose(coeffs[:, 0], scale):
        return None  # per-view scales: use the general path
    s0, t0 = views.st0_mm
    step = views.step_mm
    bx = (scale * s0 + coeffs[:, 1] - s0) / step
    by = (scale * t0 + coeffs[:, 2] - t0) / step
    return scale, np.ascontiguousarray(bx), np.ascontiguousarray(by)


def _read_positions(views: Views, smp: Sampler, rows: np.ndarray,
                    cols: np.ndarray) -> Callable[[int], tuple[np.ndarray, np.ndarray]]:
    """For the general path: a function of the view index giving the (fractional) view
    pixel ``(cols, rows)`` that view reads for output points at view pixels ``(rows,
    cols)`` (arrays of one shape)."""
    uv = views.uv_mm
    s0, t0 = views.st0_mm
    step = views.step_mm
    sp, tp = views.st_of_pixel(rows, cols)

    def at(m: int) -> tuple[np.ndarray, np.ndarray]:
        s, t = smp(sp, tp, float(uv[m, 0]), float(uv[m, 1]))
        c = (np.asarray(s, dtype=float) - s0) / step
        r = (np.asarray(t, dtype=float) - t0) / step
        if c.shape != sp.shape or r.shape != sp.shape:
            raise PlenoptrackError("the ray sampler returned arrays of the wrong shape")
        return np.ascontiguousarray(c), np.ascontiguousarray(r)

    return at


def _equivalent_shift(views: Views, smp: Sampler) -> float:
    """Least-squares ``S`` in ``x - x' = S du``, ``y - y' = S dv`` (sensor px) at the view
    pixel nearest the optical axis (see :class:`RefocusPlane`)."""
    d = views.offsets_px
    dd = float((d ** 2).sum())
    if dd == 0:
        return 0.0
    xc, yc = views.grid.sensor_centre_px
    n_r, n_c = views.shape
    r0 = float(np.clip(np.round((yc - views.y0_px) / views.step_px), 0, n_r - 1))
    c0 = float(np.clip(np.round((xc - views.x0_px) / views.step_px), 0, n_c - 1))
    coeffs = _affine_view_px(views, smp)
    if coeffs is not None:
        scale, bx, by = coeffs
        cols, rows = scale * c0 + bx, scale * r0 + by
    else:
        at = _read_positions(views, smp, np.full((1, 1), r0), np.full((1, 1), c0))
        cr = np.array([[q.item() for q in at(m)] for m in range(views.n_views)])
        cols, rows = cr[:, 0], cr[:, 1]
    dx = (cols - c0) * views.step_px
    dy = (rows - r0) * views.step_px
    return float((dx * d[:, 0] + dy * d[:, 1]).sum() / dd)


def refocus_plane(views: Views, alpha: float | None = None, *, z_mm: float | None = None,
                  shift_px: float | None = None, sampler: Sampler | None = None
                  ) -> RefocusPlane:
    """Resolve a refocus plane named by exactly one of ``alpha``, ``z_mm``, ``shift_px``
    or ``sampler`` (as :func:`refocus`) and say what it is in every unit.

    Returns
    -------
    RefocusPlane
        The sampler :func:`refocus` uses and the plane's ``shift_px``, ``alpha`` and
        ``z_mm`` (NaN where unknown).
    """
    smp = _sampler(views, alpha, z_mm, shift_px, sampler)
    cam = views.optics_camera
    k = shift_k(views)
    nan = float("nan")
    if isinstance(smp, ThinLensSampler):
        a = float(smp.alpha)
        shift = float(shift_from_alpha(a, k))
    elif isinstance(smp, PixelShiftSampler):
        shift = float(smp.shift_px)
        if alpha is not None:
            a = float(alpha)
        else:
            a = 1.0 / smp.scale if smp.scale != 1.0 else float(alpha_from_shift(shift, k))
    else:
        return RefocusPlane(smp, _equivalent_shift(views, smp), nan,
                            float(getattr(smp, "z_mm", nan)))
    z = nan
    if cam is not None and np.isfinite(a):
        z = float(z_mm) if z_mm is not None else float(cam.optics.z_from_alpha(a))
    return RefocusPlane(smp, shift, a, z)


def refocus(
    views: Views,
    alpha: float | None = None,
    *,
    z_mm: float | None = None,
    shift_px: float | None = None,
    sampler: Sampler | None = None,
    supersample: int = 1,
    aperture=None,
    min_weight: float = DEFAULT_MIN_WEIGHT,
) -> np.ndarray:
    """Refocus perspective views onto one plane (Hall (2019) Eq. 3).

    Parameters
    ----------
    views : Views
        Perspective views. Their camera gives ``(u, v)`` and ``(s, t)`` in mm; without
        optics only ``alpha`` (pixel units, not the physical alpha) and ``shift_px`` work.
    alpha : float, optional
        Refocus parameter ``l_i' / l_i`` (thin lens; 1 = nominal focal plane). With optics
        the millimetre thin lens (Hall (2019) Eq. 2, effective view offsets); without, the
        pixel path ``PixelShiftSampler.from_alpha(alpha, grid.pitch_px)``:
        ``shift_px = (1 / alpha - 1) (P + 1)`` plus the ``1 / alpha`` magnification about
        the sensor centre (``docs/conventions.md``, "Refocusing in pixel units").
    z_mm : float, optional
        Depth from the nominal focal plane (mm, + away from the camera), converted with
        ``camera.optics.alpha_from_z``; needs the optics.
    shift_px : float, optional
        Pixel-unit refocus: view ``m`` is read ``shift_px * (du_m, dv_m)`` sensor px away
        from the output point (no magnification; 0 = nominal focal plane; > 0 is
        ``alpha < 1``). Needs no optics.
    sampler : RaySampler or PixelShiftSampler, optional
        Any ``(s', t', u, v) -> (s, t)`` mapping in mm (e.g. a calibration's), or a pixel
        sampler. Exactly one of ``alpha``, ``z_mm``, ``shift_px``, ``sampler`` is given.
    supersample : int
        ``K >= 1``: the output grid is ``K`` times finer than the views' (output pixel
        ``(r, c)`` at view-pixel coordinates ``(r / K, c / K)``; ``K = 1``: the views'
        grid).
    aperture : see :func:`aperture_weights`
        Which views (and with what weight) to integrate.
    min_weight : float
        A pixel whose valid samples carry less than this fraction of the total
        aperture weight is NaN (default 0.05).

    Returns
    -------
    image : ndarray of float32, shape ((n_rows - 1) K + 1, (n_cols - 1) K + 1)
        ``E[row, col]`` (rows along ``t``, columns along ``s``) at ``(s', t') =
        views.st_of_pixel(row / K, col / K)`` (mm), i.e. micro-image-centre sensor
        position ``(x0_px + col step_px / K, y0_px + row step_px / K)``; NaN where no (or
        too little) valid light arrives.

    References
    ----------
    .. [1] E. M. Hall, Development and uncertainty characterization of 3D particle location
       from refocused and perspective shifted plenoptic images, PhD dissertation, Auburn
       University, 2019.
    """
    k = check_supersample(supersample)
    smp = _sampler(views, alpha, z_mm, shift_px, sampler)
    w = aperture_weights(views, aperture)
    total = float(w.sum())
    if total <= 0:
        raise PlenoptrackError("the aperture selects no views")
    min_den = float(min_weight) * total
    imgs = np.ascontiguousarray(views.images, dtype=np.float32)
    n_r, n_c = supersampled_shape(views.shape, k)
    out = np.empty((n_r, n_c), dtype=np.float32)
    coeffs = _affine_view_px(views, smp)
    if coeffs is not None:
        scale, bx, by = coeffs
        _refocus_affine(imgs, w, scale / k, bx, by, min_den, out)
        return out
    rows = np.broadcast_to((np.arange(n_r) / k)[:, None], (n_r, n_c))
    cols = np.broadcast_to((np.arange(n_c) / k)[None, :], (n_r, n_c))
    at = _read_positions(views, smp, rows, cols)
    num = np.zeros((n_r, n_c))
    den = np.zeros((n_r, n_c))
    for m in range(views.n_views):
        if w[m] == 0:
            continue
        c, r = at(m)
        _accumulate_map(imgs, m, c, r, float(w[m]), num, den)
    with np.errstate(divide="ignore", invalid="ignore"):
        res = np.where((den >= min_den) & (den > 0), num / den, np.nan)
    out[:] = res
    return out


@dataclass
class FocalStack:
    """Refocused planes on the views' ``(s', t')`` grid (refined ``supersample`` times).

    Attributes
    ----------
    images : ndarray of float32, shape (n_planes, n_rows, n_cols)
        ``images[k, row, col]`` (rows along ``t``, columns along ``s``) at ``(s', t') =
        views.st_of_pixel(row / K, col / K)`` mm (``K = supersample``).
    table : pandas.DataFrame
        Columns ``index, shift_px, alpha`` and, when the optics are known or the samplers
        name their depth, ``z_mm`` (see :class:`RefocusPlane`: ``z_mm`` from the nominal
        focal plane for the thin lens, target frame for a calibrated sampler, + away
        from the camera; NaN where unknown).
    views : Views
        The views the stack was made from (geometry: ``views.geometry(supersample)``).
    supersample : int
    """

    images: np.ndarray
    table: pd.DataFrame
    views: Views
    supersample: int = 1


def focal_stack(
    views: Views,
    alphas: np.ndarray | None = None,
    *,
    z_mm: np.ndarray | None = None,
    shifts_px: np.ndarray | None = None,
    samplers: Sequence[Sampler] | None = None,
    supersample: int = 1,
    aperture=None,
    min_weight: float = DEFAULT_MIN_WEIGHT,
    callback: Callable[[], object] | None = None,
) -> FocalStack:
    """Refocus at a sequence of planes (:func:`refocus` at each).

    Parameters
    ----------
    views : Views
    alphas : array of float, optional
        Refocus parameters (thin lens; without optics in pixel units, see
        :func:`refocus`).
    z_mm : array of float, optional
        Depths (mm from the nominal focal plane), converted through the thin lens; needs
        the optics.
    shifts_px : array of float, optional
        Pixel-unit shifts (:func:`refocus` ``shift_px``); need no optics.
    samplers : sequence of RaySampler or PixelShiftSampler, optional
        One sampler per plane. Exactly one of the four is given.
    supersample, aperture, min_weight
        As :func:`refocus`.
    callback : callable, optional
        Called with no argument after each plane (progress bars).

    Returns
    -------
    FocalStack
        ``images`` of shape ``(n_planes, n_rows, n_cols)`` float32 and the plane table.
    """
    named = {"alpha": alphas, "z_mm": z_mm, "shift_px": shifts_px, "sampler": samplers}
    given = [(key, val) for key, val in named.items() if val is not None]
    if len(given) != 1:
        raise PlenoptrackError("give exactly one of alphas, z_mm, shifts_px or samplers")
    key, values = given[0]
    values = list(values) if key == "sampler" else np.atleast_1d(values).astype(float)
    if not len(values):
        raise PlenoptrackError("a focal stack needs at least one plane")
    k = check_supersample(supersample)
    planes = [refocus_plane(views, **{key: val}) for val in values]
    images = np.empty((len(planes), *supersampled_shape(views.shape, k)), dtype=np.float32)
    for i, pl in enumerate(planes):
        images[i] = refocus(views, sampler=pl.sampler, supersample=k, aperture=aperture,
                            min_weight=min_weight)
        if callback is not None:
            callback()
    table = pd.DataFrame({"index": np.arange(len(planes)),
                          "shift_px": [pl.shift_px for pl in planes],
                          "alpha": [pl.alpha for pl in planes]})
    zs = np.array([pl.z_mm for pl in planes])
    if views.has_optics or np.isfinite(zs).any():
        table["z_mm"] = zs
    return FocalStack(images=images, table=table, views=views, supersample=k)
