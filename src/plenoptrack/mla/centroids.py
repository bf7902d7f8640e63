"""Measuring the micro-images of a white image about their predicted centres.

:func:`measure_micro_images` refines every micro-image centre sub-pixel by an iterated,
background-removed, intensity-weighted centroid in a soft-edged disc about the predicted
centre (the disc moves with the estimate, so its fixed point is the point of symmetry of
the micro-image), and measures its brightness and contrast over the local dark level of
:func:`background_map`. :func:`inside_mask` and :func:`lit_area` decide which lattice
nodes the grid keeps: micro-images fully on the sensor, within the lit area of the array
(lit nodes plus the dim or dead nodes they enclose).

Coordinates are sensor pixels, ``x_px`` = column, ``y_px`` = row, centre of the top-left
pixel at (0, 0).
"""

from __future__ import annotations

import numpy as np

from plenoptrack.mla._centroid_kernels import disc_means, refine_centroids

__all__ = ["BRIGHTNESS_RADIUS_FRACTION", "CENTROID_RADIUS_FRACTION", "BackgroundMap",
           "background_map", "inside_mask", "lit_area", "measure_micro_images"]

#: Radius of the centroid window as a fraction of the nearest-neighbour spacing.
CENTROID_RADIUS_FRACTION = 0.5
#: Radius of the disc in which the brightness of a micro-image is measured (fraction of
#: the nearest-neighbour spacing).
BRIGHTNESS_RADIUS_FRACTION = 0.3

#: Block background map: levels ``[block row, block col]`` (counts), block height and
#: block width (px), as returned by :func:`background_map`.
BackgroundMap = tuple[np.ndarray, int, int]


def measure_micro_images(img: np.ndarray, pts: np.ndarray, spacing: float,
                         bgmap: BackgroundMap) -> dict[str, np.ndarray]:
    """Refined centroids, brightness and contrast of micro-images predicted at ``pts``.

    Parameters
    ----------
    img : ndarray of float32 [row, col]
        Dark-subtracted white image, counts.
    pts : ndarray (N, 2)
        Predicted centres ``(x_px, y_px)``.
    spacing : float
        Nearest-neighbour spacing of the lattice, px; the centroid window has a radius of
        :data:`CENTROID_RADIUS_FRACTION`, the brightness disc of
        :data:`BRIGHTNESS_RADIUS_FRACTION` of it, and a centroid that moves further than
        a quarter of it from its prediction is failed (NaN).
    bgmap : BackgroundMap
        Local dark level from :func:`background_map`.

    Returns
    -------
    dict of ndarray (N,)
        ``x``, ``y``: refined centres, px (NaN where the window leaves the image, is
        empty, or ran away); ``mean``: mean counts in the brightness disc (NaN off the
        sensor); ``frac``: the fraction of that disc on the sensor; ``bg``: the local
        dark level, counts; ``contrast``: ``mean - bg``, counts.
    """
    bg = _background_at(bgmap, pts)
    x = np.ascontiguousarray(pts[:, 0], dtype=np.float64)
    y = np.ascontiguousarray(pts[:, 1], dtype=np.float64)
    mean, frac = disc_means(img, x, y, BRIGHTNESS_RADIUS_FRACTION * spacing)
    cx, cy, mass = refine_centroids(img, x, y, bg, CENTROID_RADIUS_FRACTION * spacing,
                                    30, 1e-4, 0.25 * spacing)
    return {"x": cx, "y": cy, "mean": mean, "frac": frac, "contrast": mean - bg, "bg": bg}


def background_map(img: np.ndarray, pitch: float) -> BackgroundMap:
    """Local dark level between micro-images: the 5th percentile of blocks of about
    three pitches.

    Parameters
    ----------
    img : ndarray [row, col]
        White image, counts.
    pitch : float
        Micro-image spacing, px.

    Returns
    -------
    BackgroundMap
        The block map (counts) and the block height and width, px.
    """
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


def inside_mask(centres: np.ndarray, radius: float, shape: tuple[int, int]) -> np.ndarray:
    """Micro-images that lie fully on the sensor.

    The disc of ``radius`` px (half the micro-image pitch) about the centre lies within
    ``[0, W-1] x [0, H-1]`` (the span of the pixel centres), as in
    :func:`plenoptrack.simulate.geometry.micro_image_centres`.

    Parameters
    ----------
    centres : ndarray (N, 2)
        Micro-image centres ``(x_px, y_px)``.
    radius : float
        Micro-image radius, px.
    shape : (int, int)
        Sensor shape ``(rows, cols)``, px.

    Returns
    -------
    ndarray of bool (N,)
    """
    h, w = shape
    x, y = centres[:, 0], centres[:, 1]
    return ((x - radius >= 0) & (x + radius <= w - 1)
            & (y - radius >= 0) & (y + radius <= h - 1))


def lit_area(ij: np.ndarray, lit: np.ndarray) -> np.ndarray:
    """Lit nodes plus the unlit nodes they enclose (holes), in lattice-index space.

    Isolated lit specks far smaller than the array (under 4 nodes or 5 % of the largest
    lit region) are dropped first.

    Parameters
    ----------
    ij : ndarray of int (N, 2)
        Lattice indices of the nodes.
    lit : ndarray of bool (N,)
        Whether each node's micro-image is lit.

    Returns
    -------
    ndarray of bool (N,)
        The nodes within the lit area of the array.
    """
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


def _background_at(bgmap: BackgroundMap, pts: np.ndarray) -> np.ndarray:
    """Bilinear interpolation of the block background map at points ``(x_px, y_px)``."""
    from scipy import ndimage

    level, by, bx = bgmap
    nby, nbx = level.shape
    fy = np.clip((pts[:, 1] - (by - 1) / 2) / by, 0, nby - 1)
    fx = np.clip((pts[:, 0] - (bx - 1) / 2) / bx, 0, nbx - 1)
    return ndimage.map_coordinates(level, [fy, fx], order=1, mode="nearest")
