"""Decoding a raw plenoptic frame into light-field samples.

A *view* is a fixed pixel offset ``(du_px, dv_px)`` (sensor pixels, ``du`` along the
columns / ``+x_px``, ``dv`` along the rows / ``+y_px``) from every micro-image centre.
Decoding samples the raw frame at ``grid.centres_px + (du, dv)`` for every lens of a
:class:`~plenoptrack.mla.MicrolensGrid` with sub-pixel bilinear interpolation (relative
to each model centre, not on integer windows), giving the exact, native samples
``samples[view, lens]``.

Light-field coordinates (``docs/conventions.md``): the view at offset ``(du, dv)`` sees
the aperture point ``(u, v) = -(du, dv) * p_p * l_i / f_mu`` (mm, main-lens aperture
plane, physical camera frame); lens ``k`` sits at ``(s, t) = grid.lens_positions_mm()[k]``
(mm, microlens plane). Both need the camera; without it images can still be decoded,
and asking for millimetres raises the grid's clear error.
"""

from __future__ import annotations

import functools
import math
import os
from dataclasses import dataclass, field
from typing import Any

import numpy as np
from numba import njit, prange

from plenoptrack.camera import Camera
from plenoptrack.defaults import DEFAULT_SAMPLES1D
from plenoptrack.errors import PlenoptrackError
from plenoptrack.mla.grid import MicrolensGrid

DEFAULT_WHITE_THRESHOLD = 0.1


def view_offsets(samples1d: int = DEFAULT_SAMPLES1D) -> np.ndarray:
    """Integer view offsets inside the circular aperture of diameter ``samples1d``.

    Parameters
    ----------
    samples1d : int
        Diameter of the aperture region in sensor pixels (Hall (2019) Table 10 ``samples1D``,
        default 11). A view ``(du, dv)`` is included when ``du**2 + dv**2 <
        (samples1d / 2)**2``; 11 gives the 97 views of Hall (2019).

    Returns
    -------
    offsets : ndarray of float, shape (n_views, 2)
        ``(du_px, dv_px)`` sensor-pixel offsets from the micro-image centres, ordered
        by ``dv`` (rows) first and then ``du`` (columns), both ascending.
    """
    if isinstance(samples1d, bool) or int(samples1d) != samples1d or samples1d < 1:
        raise PlenoptrackError(f"samples1d must be a positive integer, got {samples1d!r}")
    n = int(samples1d)
    r2 = (n / 2.0) ** 2
    h = n // 2 + 1
    out = [(du, dv) for dv in range(-h, h + 1) for du in range(-h, h + 1)
           if du * du + dv * dv < r2]
    return np.asarray(out, dtype=float).reshape(-1, 2)


@njit(parallel=True, cache=True)
def _sample_bilinear(img, cx, cy, du, dv, out):  # pragma: no cover - numba
    """out[m, k] = bilinear img at (cx[k] + du[m], cy[k] + dv[m]); NaN off the sensor."""
    h, w = img.shape
    n_l = cx.shape[0]
    n_v = du.shape[0]
    for k in prange(n_l):
        for m in range(n_v):
            x = cx[k] + du[m]
            y = cy[k] + dv[m]
            if not (x >= 0.0 and x <= w - 1.0 and y >= 0.0 and y <= h - 1.0):
                out[m, k] = np.nan
                continue
            x0 = min(int(x), w - 2)
            y0 = min(int(y), h - 2)
            fx = x - x0
            fy = y - y0
            top = (1.0 - fx) * img[y0, x0] + fx * img[y0, x0 + 1]
            bot = (1.0 - fx) * img[y0 + 1, x0] + fx * img[y0 + 1, x0 + 1]
            out[m, k] = (1.0 - fy) * top + fy * bot


def sample_image(image: np.ndarray, centres_px: np.ndarray,
                 offsets_px: np.ndarray) -> np.ndarray:
    """Bilinear samples of ``image`` at ``centres_px + offsets_px`` for every pair.

    Parameters
    ----------
    image : ndarray, shape (H, W)
        Sensor image indexed ``[y_px, x_px]``; uint8 and uint16 counts are sampled as
        they are (the same samples as their float32 copy, without making it), any other
        type as float32.
    centres_px : ndarray, shape (n_lenses, 2)
        ``(x_px, y_px)`` micro-image centres.
    offsets_px : ndarray, shape (n_views, 2)
        ``(du_px, dv_px)`` offsets (any real values).

    Returns
    -------
    samples : ndarray of float32, shape (n_views, n_lenses)
        NaN where the sample point falls off the sensor.
    """
    image = np.asarray(image)
    img = (np.ascontiguousarray(image) if image.dtype in (np.uint8, np.uint16)
           else np.ascontiguousarray(image, dtype=np.float32))
    c = np.asarray(centres_px, dtype=np.float64).reshape(-1, 2)
    o = np.asarray(offsets_px, dtype=np.float64).reshape(-1, 2)
    out = np.empty((len(o), len(c)), dtype=np.float32)
    if len(o) and len(c):
        _sample_bilinear(img, np.ascontiguousarray(c[:, 0]), np.ascontiguousarray(c[:, 1]),
                         np.ascontiguousarray(o[:, 0]), np.ascontiguousarray(o[:, 1]), out)
    return out


class ViewGeometry:
    """What a set of views shares, whatever their sampling: the grid, the optics and
    the views' pixel offsets. Mixed into :class:`LightField` and ``Views``, which define
    ``grid``, ``camera`` and ``offsets_px``."""

    grid: MicrolensGrid
    camera: Camera | None
    offsets_px: np.ndarray

    def require_camera(self) -> Camera:
        """The camera, or the grid's clear error when there is none."""
        if self.camera is not None:
            return self.camera
        return self.grid.require_camera()

    @property
    def optics_camera(self) -> Camera | None:
        """The camera (the views' own, else the grid's) when it gives millimetre
        light-field coordinates (:attr:`Camera.has_optics`), else None."""
        cam = self.camera if self.camera is not None else self.grid.camera
        return cam if cam is not None and cam.has_optics else None

    @property
    def has_optics(self) -> bool:
        """True when ``(u, v)`` and ``(s, t)`` in mm are known (see :attr:`optics_camera`)."""
        return self.optics_camera is not None

    def view_index(self, du_px: float, dv_px: float) -> int:
        """Index of the view at offset ``(du_px, dv_px)`` (exact match within 1e-6 px)."""
        d = np.abs(self.offsets_px - np.array([du_px, dv_px], dtype=float)).max(axis=1)
        hit = np.flatnonzero(d < 1e-6)
        if not len(hit):
            raise PlenoptrackError(f"no view at pixel offset ({du_px}, {dv_px})")
        return int(hit[0])

    @property
    def uv_mm(self) -> np.ndarray:
        """``(u, v)`` of each view on the main-lens aperture plane, mm, shape (n_views, 2).

        ``(u, v) = -(du_eff, dv_eff) * p_p * l_i / f_mu`` (the micro-image is an inverted
        image of the aperture), where ``(du_eff, dv_eff)`` is the view's effective offset
        (:func:`effective_offsets`): equal to its pixel offset ``offsets_px`` for views
        whose sampling footprint lies inside the aperture image, and pulled inwards, to
        the centroid of the part of the footprint that receives light, for views at the
        edge of the micro-image. Without an f-number in the camera the nominal offsets
        are used.
        """
        cam = self.require_camera()
        try:
            radius = 0.5 * cam.aperture_diameter_mm * cam.need(
                "microlens_array", "focal_length_mm") / cam.optics.l_i / cam.need(
                "sensor", "pixel_pitch_mm")
        except PlenoptrackError:
            return -self.offsets_px * cam.uv_per_pixel_mm
        return -effective_offsets(self.offsets_px, radius) * cam.uv_per_pixel_mm


def _footprint_1d(step: float = 1.0 / 64) -> tuple[np.ndarray, np.ndarray]:
    """Sampling footprint (x, weight) of one decoded sample along one sensor axis, px.

    A sample at a fractional position is a bilinear blend of the two neighbouring pixels,
    each integrating a unit box; averaged over the (uniformly distributed) fractional
    position of the micro-image centres this is the box convolved with the mean bilinear
    kernel, a smooth bump of half-width 1.5 px.
    """
    x = np.arange(-1.5 + step / 2, 1.5, step)
    phi = (np.arange(64) + 0.5) / 64
    w = np.zeros_like(x)
    for f in phi:
        w += (1 - f) * (np.abs(x + f) <= 0.5) + f * (np.abs(x + f - 1) <= 0.5)
    return x, w / w.sum()


def effective_offsets(offsets_px: np.ndarray, radius_px: float) -> np.ndarray:
    """Effective aperture offsets of views: centroid of footprint x aperture image, px.

    Parameters
    ----------
    offsets_px : (n, 2) nominal view offsets ``(du, dv)`` from the micro-image centres.
    radius_px : float
        Radius of the aperture image behind a microlens (``D f_mu / (2 l_i)`` over the
        pixel pitch), px.

    Returns
    -------
    (n, 2) ndarray
        The light-weighted mean offset that each view's samples actually see. Views well
        inside the aperture image keep their nominal offset; at its edge, where part of
        the footprint is dark, the effective offset moves inwards (a 0.1-0.3 px shift for
        the outer ring of an 11-px aperture), which matters because a defocused point's
        image moves with ``u`` in proportion to its defocus.
    """
    off = np.ascontiguousarray(offsets_px, dtype=float).reshape(-1, 2)
    return _effective_offsets_cached(off.tobytes(), float(radius_px)).copy()


@functools.lru_cache(maxsize=32)
def _effective_offsets_cached(off_bytes: bytes, radius_px: float) -> np.ndarray:
    off = np.frombuffer(off_bytes, dtype=float).reshape(-1, 2)
    x, w = _footprint_1d()
    gx, gy = np.meshgrid(x, x)
    ww = np.outer(w, w)
    out = off.copy()
    for k, (du, dv) in enumerate(off):
        if np.hypot(du, dv) + 1.5 * np.sqrt(2) <= radius_px:
            continue  # footprint fully lit
        px, py = gx + du, gy + dv
        lit = ww * (px * px + py * py <= radius_px * radius_px)
        tot = lit.sum()
        if tot > 0:
            out[k] = (lit * px).sum() / tot, (lit * py).sum() / tot
    return out


@dataclass
class LightField(ViewGeometry):
    """Native light-field samples of one raw frame.

    Attributes
    ----------
    samples : ndarray of float32, shape (n_views, n_lenses)
        ``samples[m, k]``: the (dark-subtracted, white-normalised when a white image was
        given) raw frame at ``grid.centres_px[k] + offsets_px[m]``. NaN marks invalid
        samples (off the sensor, or the white image too dim there: vignetted aperture
        corners, dead lenses).
    offsets_px : ndarray of float, shape (n_views, 2)
        ``(du_px, dv_px)`` of each view: sensor-pixel offset from the micro-image centres
        (``du`` along columns ``+x_px``, ``dv`` along rows ``+y_px``).
    grid : MicrolensGrid
        The grid the frame was decoded with.
    camera : Camera or None
        The rig (given explicitly or carried by the grid); needed for millimetres.
    normalised : bool
        True when the samples were divided by a decoded white image (values ~1 for a
        uniformly lit scene).
    meta : dict
        Provenance (source files, white threshold).
    """

    samples: np.ndarray
    offsets_px: np.ndarray
    grid: MicrolensGrid
    camera: Camera | None = None
    normalised: bool = False
    meta: dict[str, Any] = field(default_factory=dict)

    @property
    def n_views(self) -> int:
        return int(self.samples.shape[0])

    @property
    def n_lenses(self) -> int:
        return int(self.samples.shape[1])

    @property
    def valid(self) -> np.ndarray:
        """Boolean mask ``(n_views, n_lenses)`` of usable samples (not NaN)."""
        return np.isfinite(self.samples)

    @property
    def st_mm(self) -> np.ndarray:
        """``(s, t)`` of each lens on the microlens plane, mm, shape (n_lenses, 2)."""
        return grid_with_camera(self.grid, self.camera).lens_positions_mm()

    def lattice_images(self) -> tuple[np.ndarray, np.ndarray]:
        """Native samples arranged by lattice index, no interpolation.

        Returns
        -------
        images : ndarray of float32, shape (n_views, n_j, n_i)
            ``images[m, j - j_min, i - i_min]`` is the sample of view ``m`` of lens
            ``(i, j)``; NaN where the lattice holds no lens. For a hexagonal grid this
            image is sheared relative to the sensor (its axes are the lattice vectors).
        ij_min : ndarray of int, shape (2,)
            ``(i_min, j_min)``.
        """
        ij = self.grid.indices
        lo = ij.min(axis=0)
        n_i, n_j = ij.max(axis=0) - lo + 1
        out = np.full((self.n_views, n_j, n_i), np.nan, dtype=np.float32)
        out[:, ij[:, 1] - lo[1], ij[:, 0] - lo[0]] = self.samples
        return out, lo


def grid_with_camera(grid: MicrolensGrid, camera: Camera | None) -> MicrolensGrid:
    """The grid, carrying ``camera`` when one is given (a shallow copy)."""
    if camera is None or camera is grid.camera:
        return grid
    from dataclasses import replace

    return replace(grid, camera=camera)


def _as_image(image: np.ndarray | str | os.PathLike, what: str) -> tuple[np.ndarray, Any]:
    if isinstance(image, (str, os.PathLike)):
        from plenoptrack.io import read_image

        return read_image(image), image
    arr = np.asarray(image)
    if arr.ndim != 2:
        raise PlenoptrackError(f"{what} must be a 2-D image, got shape {arr.shape}")
    return arr, None


def check_camera_matches(grid: MicrolensGrid, camera: Camera | None,
                         source: str | os.PathLike | None = None) -> None:
    """Refuse a camera whose sensor size differs from the grid's image shape."""
    if camera is None:
        return
    w, h = camera.sensor.width_px, camera.sensor.height_px
    if w is not None and h is not None and (h, w) != tuple(grid.image_shape):
        raise PlenoptrackError(
            f"camera sensor is {w}x{h} px but the microlens grid is for "
            f"{grid.image_shape[1]}x{grid.image_shape[0]} px images", source)


@dataclass
class WhiteField:
    """A white (background) image decoded once for many frames (:func:`decode_white`).

    Attributes
    ----------
    samples : ndarray of float32, shape (n_views, n_lenses)
        The white image sampled as :func:`decode` samples a frame.
    bad : ndarray of bool, shape (n_views, n_lenses)
        Samples below ``white_threshold`` times ``reference`` (or NaN): invalid.
    reference : float
        The white level: median of the central view's white samples.
    offsets_px : ndarray, shape (n_views, 2)
        View offsets it was sampled at.
    fingerprint : str
        The grid's lattice fingerprint (a frame decoded with another grid is refused).
    white_threshold : float
    path : str or None
        Source file, for provenance and messages.
    """

    samples: np.ndarray
    bad: np.ndarray
    reference: float
    offsets_px: np.ndarray
    fingerprint: str
    white_threshold: float
    path: str | None = None


def decode_white(white: np.ndarray | str | os.PathLike, grid: MicrolensGrid, *,
                 offsets_px: np.ndarray | None = None,
                 samples1d: int = DEFAULT_SAMPLES1D,
                 white_threshold: float = DEFAULT_WHITE_THRESHOLD,
                 dark: np.ndarray | str | os.PathLike | None = None,
                 white_path: str | os.PathLike | None = None,
                 dark_path: str | os.PathLike | None = None) -> WhiteField:
    """Decode a white (background) image once, for :func:`decode` ``white=`` of a
    sequence of frames (a real experiment has one background for thousands of frames).

    Parameters as :func:`decode` (``dark`` is subtracted from the white image);
    ``decode(raw, grid, white=decode_white(w, grid, dark=d), dark=d)`` gives the same
    light field as ``decode(raw, grid, white=w, dark=d)``.

    Raises
    ------
    PlenoptrackError
        If the image does not have the grid's shape or is dark at the micro-image
        centres, or an option value is impossible.
    """
    if not (0.0 <= white_threshold < 1.0):
        raise PlenoptrackError(f"white threshold must be in [0, 1), got {white_threshold}")
    offs = _checked_offsets(grid, offsets_px, samples1d)
    white_arr, wp = _as_image(white, "white image")
    white_path = white_path if white_path is not None else wp
    grid.check_image(white_arr, white_path)
    if dark is not None:
        dark_arr, dp = _as_image(dark, "dark frame")
        grid.check_image(dark_arr, dark_path if dark_path is not None else dp)
        white_arr = np.asarray(white_arr, dtype=np.float32) - np.asarray(dark_arr,
                                                                           dtype=np.float32)
    centres = grid.centres_px
    wsamp = sample_image(white_arr, centres, offs)
    ref_s = sample_image(white_arr, centres, np.zeros((1, 2)))[0]
    ref_s = ref_s[np.isfinite(ref_s)]
    ref = float(np.median(ref_s)) if len(ref_s) else 0.0
    if not (math.isfinite(ref) and ref > 0):
        raise PlenoptrackError("white image is dark at the micro-image centres; is it a "
                               "white image taken with this microlens grid?", white_path)
    bad = ~(wsamp >= white_threshold * ref)  # also catches NaN
    return WhiteField(samples=wsamp, bad=bad, reference=ref, offsets_px=offs.copy(),
                      fingerprint=grid.fingerprint(), white_threshold=float(white_threshold),
                      path=None if white_path is None else str(white_path))


def _checked_offsets(grid: MicrolensGrid, offsets_px: np.ndarray | None,
                     samples1d: int) -> np.ndarray:
    """The view offsets of :func:`decode`, checked against the grid's cells."""
    offs = (view_offsets(samples1d) if offsets_px is None
            else np.asarray(offsets_px, dtype=float).reshape(-1, 2))
    if len(offs) == 0 or not np.isfinite(offs).all():
        raise PlenoptrackError("view offsets must be a non-empty array of finite numbers")
    reach = float(np.hypot(offs[:, 0], offs[:, 1]).max())
    if reach > grid.radius_px + 0.5:
        raise PlenoptrackError(
            f"views reach {reach:.2f} px from the micro-image centres but a micro-image cell "
            f"has a radius of {grid.radius_px:.2f} px: those samples would come from the "
            f"neighbouring lenses (use a smaller samples1d / offsets)"
        )
    return offs


def decode(
    raw: np.ndarray | str | os.PathLike,
    grid: MicrolensGrid,
    *,
    offsets_px: np.ndarray | None = None,
    samples1d: int = DEFAULT_SAMPLES1D,
    white: np.ndarray | str | os.PathLike | None = None,
    dark: np.ndarray | str | os.PathLike | None = None,
    white_threshold: float = DEFAULT_WHITE_THRESHOLD,
    camera: Camera | None = None,
    raw_path: str | os.PathLike | None = None,
    white_path: str | os.PathLike | None = None,
    dark_path: str | os.PathLike | None = None,
) -> LightField:
    """Decode a raw frame into native light-field samples.

    Parameters
    ----------
    raw : ndarray (H, W) or path
        Raw sensor frame, indexed ``[y_px, x_px]`` (counts). A path is read with
        :func:`plenoptrack.io.read_image`.
    grid : MicrolensGrid
        Micro-image centres; ``raw`` must have ``grid.image_shape``.
    offsets_px : ndarray, shape (n_views, 2), optional
        ``(du_px, dv_px)`` view offsets (sensor px, may be fractional). Default: the
        integer offsets of :func:`view_offsets` (``samples1d``).
    samples1d : int
        Aperture diameter in pixels for the default views (default 11 -> 97 views).
    white : ndarray (H, W), path or WhiteField, optional
        White image taken with the same optics (or the same decoded once by
        :func:`decode_white`, for a sequence of frames). It is decoded the same way and the raw
        samples are divided by it (devignetting, lens-to-lens gain); samples where the
        white is below ``white_threshold`` times its reference level (the median of
        the central view's white samples) are set to NaN, never divided by ~0.
    dark : ndarray (H, W) or path, optional
        Dark frame subtracted from ``raw`` before sampling, and from ``white`` when that
        is an image: the flat field is ``(raw - dark) / (white - dark)`` (a pre-decoded
        :class:`WhiteField` is used as it was decoded, see :func:`decode_white`).
    white_threshold : float
        Relative white level below which samples are invalid (default 0.1).
    camera : Camera, optional
        The rig; overrides ``grid.camera``. Needed only for millimetre coordinates.
    raw_path, white_path, dark_path : path, optional
        Names used in error messages when arrays are passed.

    Returns
    -------
    LightField
        ``samples`` of shape ``(n_views, n_lenses)`` float32, NaN where invalid.

    Raises
    ------
    PlenoptrackError
        If an image does not have the grid's shape (the message names the file), or
        an option value is impossible.
    """
    raw_arr, p = _as_image(raw, "raw frame")
    raw_path = raw_path if raw_path is not None else p
    grid.check_image(raw_arr, raw_path)
    check_camera_matches(grid, camera)
    if not (0.0 <= white_threshold < 1.0):
        raise PlenoptrackError(f"white threshold must be in [0, 1), got {white_threshold}")
    offs = _checked_offsets(grid, offsets_px, samples1d)
    img = raw_arr
    meta: dict[str, Any] = {"raw": None if raw_path is None else str(raw_path)}
    dark_arr = None
    if dark is not None:
        dark_arr, dp = _as_image(dark, "dark frame")
        dark_path = dark_path if dark_path is not None else dp
        grid.check_image(dark_arr, dark_path)
        img = np.asarray(raw_arr, dtype=np.float32) - np.asarray(dark_arr, dtype=np.float32)
        meta["dark"] = None if dark_path is None else str(dark_path)
    centres = grid.centres_px
    samples = sample_image(img, centres, offs)
    normalised = False
    if white is not None:
        if isinstance(white, WhiteField):
            wf = white
            if (wf.fingerprint != grid.fingerprint() or wf.offsets_px.shape != offs.shape
                    or not np.array_equal(wf.offsets_px, offs)
                    or wf.white_threshold != float(white_threshold)):
                raise PlenoptrackError("the decoded white image was made with another grid, "
                                       "other view offsets or another white threshold",
                                       white_path if white_path is not None else wf.path)
            white_path = white_path if white_path is not None else wf.path
        else:
            wf = decode_white(white, grid, offsets_px=offs, white_threshold=white_threshold,
                              dark=dark_arr, white_path=white_path, dark_path=dark_path)
            white_path = wf.path
        with np.errstate(divide="ignore", invalid="ignore"):
            np.divide(samples, wf.samples, out=samples)
        samples[wf.bad] = np.nan
        normalised = True
        meta.update(white=None if white_path is None else str(white_path),
                    white_reference=wf.reference, white_threshold=white_threshold)
    return LightField(samples=samples, offsets_px=offs, grid=grid,
                      camera=camera if camera is not None else grid.camera,
                      normalised=normalised, meta=meta)
