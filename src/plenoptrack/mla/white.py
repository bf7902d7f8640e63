"""Microlens-grid calibration from a white (flat-field) image.

:func:`calibrate_white` finds the micro-image lattice of a white image without any user
input and returns a :class:`~plenoptrack.mla.grid.MicrolensGrid`:

1. the dark frame is subtracted (clipped at 0) and an image without light is refused;
2. layout (hexagonal or rectangular), pitch and rotation are read from the first-order
   peaks of the power spectrum of a central crop, the lattice phase (offset) from the
   discrete Fourier coefficients there (:func:`~plenoptrack.mla.lattice.detect_lattice`);
3. every micro-image centre is refined sub-pixel by an iterated, background-removed,
   intensity-weighted centroid in a soft-edged disc about the predicted centre
   (:func:`~plenoptrack.mla.centroids.measure_micro_images`);
4. an affine lattice is fitted by least squares to the refined centres with iterative
   robust outlier rejection, and a polynomial correction is added only when an F-test
   says it explains significantly more than noise
   (:func:`~plenoptrack.mla.lattice.fit_lattice`); steps 3 and 4 are repeated over the
   whole sensor until the lens set and the predictions settle;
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

import os
import warnings

import numpy as np

from plenoptrack.camera import Camera
from plenoptrack.errors import PlenoptrackError
from plenoptrack.mla.centroids import (
    BRIGHTNESS_RADIUS_FRACTION,
    CENTROID_RADIUS_FRACTION,
    background_map,
    inside_mask,
    lit_area,
    measure_micro_images,
)
from plenoptrack.mla.grid import MicrolensGrid
from plenoptrack.mla.lattice import (
    DETECT_CROP_PX,
    FIRST_ORDER_MIN_POWER,
    MIN_PITCH_PX,
    POLY_F_THRESHOLD,
    REJECT_SIGMA,
    crop_window,
    detect_lattice,
    enumerate_lenses,
    fit_lattice,
    nodes_in_box,
    robust_fit,
)

# the tuning constants of the former ``plenoptrack.mla.calibrate`` are re-exported here,
# where its old path leads (``plenoptrack._moved``)
__all__ = ["BRIGHTNESS_RADIUS_FRACTION", "CENTROID_RADIUS_FRACTION", "DETECT_CROP_PX",
           "FIRST_ORDER_MIN_POWER", "LIT_FRACTION", "MEASURE_FRACTION", "MIN_PITCH_PX",
           "POLY_F_THRESHOLD", "REJECT_SIGMA", "calibrate_white"]

#: A node is "lit" when its micro-image contrast exceeds this fraction of the typical lens.
LIT_FRACTION = 0.3
#: Nodes dimmer than this fraction of the typical lens contrast are not measured (NaN).
MEASURE_FRACTION = 0.1

_LAYOUT_ALIASES = {
    None: None, "auto": None, "hexagonal": "hexagonal", "hex": "hexagonal",
    "rectangular": "rectangular", "rect": "rectangular",
}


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
    lat = detect_lattice(img, forced, source)
    grid = MicrolensGrid(lat.layout, (h, w), lat.origin, lat.basis, np.zeros((0, 2)),
                         np.zeros((0, 2)), np.zeros(0))
    spacing = grid.radius_px * 2  # nearest-neighbour spacing
    bgmap = background_map(img, spacing)

    # pass 0: refine the lattice on the detection crop, where it is known to be good
    rs, cs = crop_window(img, DETECT_CROP_PX)
    ij = nodes_in_box(grid.origin_px, grid.basis_px, rs.start, cs.start,
                       rs.stop - rs.start, cs.stop - cs.start)
    meas = measure_micro_images(img, grid.model_px(ij), spacing, bgmap)
    ok = np.isfinite(meas["x"]) & (meas["contrast"] > LIT_FRACTION * np.nanpercentile(
        meas["contrast"], 90))
    if ok.sum() < 12:
        raise PlenoptrackError("too few micro-images found to fit the microlens lattice",
                               source)
    xy = np.column_stack([meas["x"], meas["y"]])
    origin, basis, _, _ = robust_fit(ij[ok], xy[ok], grid, use_poly=False)
    grid.origin_px, grid.basis_px = origin, basis

    # passes over the whole sensor until the lens set and predictions settle (the
    # centroids iterate to their fixed point, so they do not depend on the start)
    ij, pred, meas = None, None, None
    for _ in range(4):
        ij_new = enumerate_lenses(grid)
        pred_new = grid.model_px(ij_new)
        if (ij is not None and np.array_equal(ij_new, ij)
                and np.max(np.abs(pred_new - pred)) < 0.05 * spacing):
            break
        ij, pred = ij_new, pred_new
        meas = measure_micro_images(img, pred, spacing, bgmap)
        inside = inside_mask(pred, grid.radius_px, (h, w))
        ref = float(np.nanpercentile(meas["contrast"][inside], 90)) if inside.any() else 0.0
        if not ref > 0:
            raise PlenoptrackError("white image is dark: no lit micro-image found", source)
        lit = np.nan_to_num(meas["contrast"], nan=0.0) > LIT_FRACTION * ref
        use = lit & inside & np.isfinite(meas["x"])
        if use.sum() < 12:
            raise PlenoptrackError("too few micro-images found to fit the microlens lattice",
                                   source)
        xy = np.column_stack([meas["x"], meas["y"]])
        fit = fit_lattice(ij[use], xy[use], grid)
        grid = MicrolensGrid(grid.layout, (h, w), fit["origin"], fit["basis"],
                             np.zeros((0, 2)), np.zeros((0, 2)), np.zeros(0),
                             distortion_px=fit["distortion"])

    # final lens set about the final model
    pred = grid.model_px(ij)
    inside = inside_mask(pred, grid.radius_px, (h, w))
    ref = float(np.nanpercentile(meas["contrast"][inside], 90))
    contrast = np.nan_to_num(meas["contrast"], nan=0.0)
    lit = contrast > LIT_FRACTION * ref
    area = lit_area(ij, lit)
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
