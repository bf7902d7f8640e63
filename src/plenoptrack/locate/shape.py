"""In-plane size and shape of located particles (Hall (2019) Chapter V.B.v, App. C Table 15).

For every particle a small **refocused patch** is built at its measured depth, directly in
object space and through the calibration, so it works for any
:class:`~plenoptrack.calibration.model.LightFieldModel` (thin lens, DLFC, ...): patch pixel
``(i, j)`` is the object point ``(X, Y, Z) = (x_p + (j - k) h, y_p + (i - k) h, z_p)``
(``h`` the patch pixel size, ``k`` the half-width in pixels; columns along +X, rows along
+Y of the target frame). For each view ``m`` in which the particle was found, the ray from
that point through the view's aperture point ``(u_m, v_m)`` meets the microlens plane at
``model.project((X, Y, Z), (u_m, v_m))``; view ``m`` is read there (bilinear, NaN-aware)
and the reads are averaged over the views. Only the views where the particle was found are
used, as Hall (2019) does, so occluding neighbours and vignetted views stay out.

``project`` is evaluated on a 3 x 3 lattice of nodes spanning each patch and view and
interpolated biquadratically (exact for the thin lens, whose map at fixed depth and
aperture point is affine, and to third order for a smooth polynomial calibration), so the
cost is ``9 P V`` model evaluations plus one compiled pass over the patch pixels.

The patch is segmented with Otsu's threshold (Hall (2019)) and the connected region at the
particle's position is measured with the definitions of :func:`skimage.measure.regionprops`
(compiled, :func:`plenoptrack.locate._shape_kernels.measure_kernel`; the NumPy /
scikit-image steps of :func:`_measure_one`
are the reference it is tested against, and the fallback where the particle's position
misses the region). Two area estimators:

``"otsu"``
    That of Hall (2019): pixel count of the thresholded region times ``h**2``. The refocused image
    of a particle is blurred over one to two patch pixels (the microlens pitch in object
    space is the in-plane resolution), so this area depends on where the threshold falls
    on the blurred edge.
``"contrast"`` (default)
    Integrated contrast: for an opaque particle (``dark=True``, a backlit shadow) the
    patch obeys ``I = I_bg (1 - c)`` with ``c`` the fraction of each pixel the shadow
    covers, and every step of the imaging chain (microlens integration, view resampling,
    bilinear reads, averaging over views) is a normalised linear filter, which preserves
    ``sum(c)``. So ``A = h**2 * sum(1 - I / I_bg)`` over a neighbourhood of the region is
    the shadow area independent of blur. ``I_bg`` is the median of the background pixels of
    the patch (away from every thresholded region, and not nearer to a neighbouring
    particle than to this one: see ``max_dz_mm`` of :func:`measure_shapes`). For bright
    particles (``dark=False``) the full-contrast level is the brightest pixel of the
    region, which is exact only for particles that keep a plateau.

The major and minor axes, eccentricity and orientation come from the region's second
moments; with ``"contrast"`` the axes are rescaled by a common factor so that
``pi/4 * major * minor`` equals the estimated area (the eccentricity is the region's).
"""

from __future__ import annotations

import numpy as np
import pandas as pd
from scipy.spatial import cKDTree

from plenoptrack._shared.regions import eccentricity, principal_moments
from plenoptrack.calibration.models.base import LightFieldModel
from plenoptrack.defaults import MAD_TO_SIGMA
from plenoptrack.errors import PlenoptrackError
from plenoptrack.lightfield.views import Views
from plenoptrack.locate import _shape_kernels as kernels

__all__ = [
    "DEFAULT_METHOD",
    "DEFAULT_PIXEL_FACTOR",
    "METHODS",
    "SHAPE_COLUMNS",
    "Patches",
    "measure_shapes",
    "local_magnification",
    "refocus_patches",
]

#: Output columns of :func:`measure_shapes`, in order.
SHAPE_COLUMNS = ["area_mm2", "diameter_mm", "major_mm", "minor_mm", "eccentricity",
                 "orientation_deg"]
#: Area estimators.
METHODS = ("contrast", "otsu")
DEFAULT_METHOD = "contrast"
#: Default patch pixel = this times the view pixel in object space (``step_mm / |M|``).
DEFAULT_PIXEL_FACTOR = 1.0
#: Largest patch half-width, patch pixels (a larger ``size_mm`` coarsens the pixels).
MAX_HALF_PX = 64
#: A patch pixel needs valid reads from at least this fraction of its views.
MIN_VIEW_FRACTION = 0.25
#: Pixels of background margin added around the region for the integrated contrast.
CONTRAST_MARGIN_PX = 3
#: A region must differ from the background median by more than this many robust noise
#: sigmas and this fraction of the background level to count as a particle.
MIN_CONTRAST_SIGMA = 6.0
MIN_CONTRAST = 0.1


class Patches:
    """Refocused object-space patches of ``P`` particles (ragged: one size each).

    Attributes
    ----------
    flat : ndarray of float32
        All patches, concatenated.
    half_px : ndarray of int64, shape (P,)
        Half-width ``k`` of each patch: patch ``p`` is ``(2k+1, 2k+1)``, rows along +Y and
        columns along +X of the target frame, centre pixel ``(k, k)`` at the particle.
    pixel_mm : ndarray, shape (P,)
        Patch pixel size ``h`` in the object (target frame), mm.
    start : ndarray of int64, shape (P,)
        Offset of each patch in ``flat``.
    """

    def __init__(self, flat: np.ndarray, half_px: np.ndarray, pixel_mm: np.ndarray,
                 start: np.ndarray) -> None:
        self.flat = flat
        self.half_px = half_px
        self.pixel_mm = pixel_mm
        self.start = start

    def __len__(self) -> int:
        return len(self.half_px)

    def __getitem__(self, p: int) -> np.ndarray:
        """Patch ``p`` as a ``(2k+1, 2k+1)`` float32 array ``[row (+Y), col (+X)]``."""
        n = 2 * int(self.half_px[p]) + 1
        s = int(self.start[p])
        return self.flat[s:s + n * n].reshape(n, n)


def measure_shapes(
    views: Views,
    model: LightFieldModel,
    xyz: np.ndarray,
    used: np.ndarray,
    *,
    size_mm: np.ndarray | float,
    dark: bool = True,
    pixel_mm: np.ndarray | float | None = None,
    method: str = DEFAULT_METHOD,
    max_dz_mm: float = np.inf,
) -> pd.DataFrame:
    """In-plane size and shape of particles from refocused patches (Hall (2019) Table 15, end).

    Parameters
    ----------
    views : Views
        Perspective views (white-normalised for the integrated contrast to be exact).
    model : LightFieldModel
        Calibration, ``(s, t) = model.project((X, Y, Z), (u, v))``.
    xyz : (P, 3)
        Particle positions, target frame, mm.
    used : (P, n_views) bool
        Views where each particle was found (only these are refocused).
    size_mm : (P,) or float
        Half-width of each patch, mm: from the largest bounding box the particle had in a
        view, enlarged so that background shows on all sides.
    dark : bool
        True (default): dark particles on a bright background (backlit, opaque); False:
        bright particles on a dark background.
    pixel_mm : (P,) or float, optional
        Patch pixel size in object space, mm (default: the view pixel in object space,
        see :func:`refocus_patches`).
    method : {"contrast", "otsu"}
        Area estimator (module docstring). Default ``"contrast"``.
    max_dz_mm : float
        Neighbouring particles (of this table) within this depth difference, mm, whose
        in-plane position falls near the patch split it: pixels nearer (in X, Y) to a
        neighbour's centre than to the particle's are not the particle's (default: every
        neighbour, whatever its depth). This separates touching particles that blur into one
        thresholded region.

    Returns
    -------
    DataFrame
        One row per particle, in input order, columns :data:`SHAPE_COLUMNS`:
        ``area_mm2`` (in-plane area, mm^2), ``diameter_mm`` (equivalent diameter
        ``sqrt(4 A / pi)``), ``major_mm``, ``minor_mm`` (axes of the ellipse with the
        region's second moments, mm), ``eccentricity`` (0 circle .. 1 line),
        ``orientation_deg`` (angle of the major axis from the target frame's +X axis towards
        +Y, degrees in (-90, 90]; +Y is the image row direction, so on an image displayed
        with rows downwards positive angles turn clockwise). A row is NaN when the particle
        cannot be measured (no views, no valid patch, no region at its position).

    References
    ----------
    .. [1] E. M. Hall, Development and uncertainty characterization of 3D particle location
       from refocused and perspective shifted plenoptic images, PhD dissertation, Auburn
       University, 2019.
    """
    if method not in METHODS:
        raise PlenoptrackError(f"unknown shape method {method!r}; choose one of {METHODS}")
    patches = refocus_patches(views, model, xyz, used, size_mm=size_mm, pixel_mm=pixel_mm)
    out = np.full((len(patches), len(SHAPE_COLUMNS)), np.nan)
    xyz = np.asarray(xyz, dtype=float)
    good = np.flatnonzero(patches.half_px > 0)
    if len(good) == 0:
        return pd.DataFrame(out, columns=SHAPE_COLUMNS)
    tree = cKDTree(xyz[good, :2])
    reach = patches.half_px[good] * patches.pixel_mm[good] * np.sqrt(2.0)
    for gi, i in enumerate(good):
        n = 2 * int(patches.half_px[i]) + 1
        h = float(patches.pixel_mm[i])
        near = [good[q] for q in tree.query_ball_point(xyz[i, :2], 2.0 * reach[gi]) if q != gi]
        dz = np.abs(xyz[near, 2] - xyz[i, 2]) if near else np.zeros(0)
        close = [q for q, d in zip(near, dz, strict=True) if d <= max_dz_mm]
        foreign = _neighbour_mask(n, h, xyz[close, :2] - xyz[i, :2]) if close else None
        out[i] = _measure_fast(patches[i], h, bool(dark), method, foreign)
    return pd.DataFrame(out, columns=SHAPE_COLUMNS)


def refocus_patches(
    views: Views,
    model: LightFieldModel,
    xyz: np.ndarray,
    used: np.ndarray,
    *,
    size_mm: np.ndarray | float,
    pixel_mm: np.ndarray | float | None = None,
) -> Patches:
    """Calibrated refocused patches at the particles' depths (see the module docstring).

    Parameters
    ----------
    views : Views
        Perspective views ``images[view, row, col]`` (their camera gives ``(u, v)``).
    model : LightFieldModel
        The calibration: ``(s, t) = model.project((X, Y, Z), (u, v))``, mm.
    xyz : (P, 3)
        Particle positions, target frame, mm.
    used : (P, n_views) bool
        Views to average for each particle (those where it was found).
    size_mm : (P,) or float
        Patch half-width, mm.
    pixel_mm : (P,) or float, optional
        Patch pixel size, mm. Default: ``DEFAULT_PIXEL_FACTOR * views.step_mm / mag`` with
        ``mag`` the local magnification (:func:`local_magnification`), i.e. the view pixel
        in object space. The half-width is capped at ``MAX_HALF_PX`` pixels by enlarging
        the pixel.

    Returns
    -------
    Patches
        NaN where fewer than ``MIN_VIEW_FRACTION`` of the particle's views had a valid read,
        and the whole patch for particles with a non-finite position or no views.
    """
    xyz, used, size = _check_inputs(views, xyz, used, size_mm)
    p = len(xyz)
    if p == 0:
        z = np.zeros(0, np.int64)
        return Patches(np.zeros(0, np.float32), z, np.zeros(0), z)
    ok = np.isfinite(xyz).all(axis=1) & used.any(axis=1)
    xyz_ok = np.where(ok[:, None], xyz, np.asarray(model.volume, float).mean(axis=1))
    if pixel_mm is None:
        mag = local_magnification(model, xyz_ok)
        pix = DEFAULT_PIXEL_FACTOR * views.step_mm / np.where(mag > 0, mag, np.nan)
    else:
        pix = np.broadcast_to(np.asarray(pixel_mm, dtype=float), (p,)).copy()
    pix = np.where(ok, pix, 1.0)
    size = np.where(ok, size, 1.0)
    if not (np.all(np.isfinite(pix)) and np.all(pix > 0)):
        raise PlenoptrackError("patch pixel size must be a positive finite number (mm)")
    half = np.ceil(size / pix - 1e-9).astype(np.int64)
    big = half > MAX_HALF_PX
    pix = np.where(big, size / MAX_HALF_PX, pix)
    half = np.clip(half, 1, MAX_HALF_PX)
    half[~ok] = 0
    # views of each particle, padded
    n_used = np.where(ok, used.sum(axis=1), 0).astype(np.int64)
    kmax = max(int(n_used.max()), 1)
    order = np.argsort(~used, axis=1, kind="stable")[:, :kmax]
    view_idx = np.where(np.arange(kmax)[None, :] < n_used[:, None], order, -1).astype(np.int64)
    # 3 x 3 projection nodes per (particle, view slot)
    edge = half * pix  # node spacing, mm
    off = np.array([-1.0, 0.0, 1.0])
    dy = np.repeat(off, 3)  # node a*3+b: row offset a-1, col offset b-1
    dx = np.tile(off, 3)
    nodes = np.empty((p, 9, 3))
    nodes[:, :, 0] = xyz_ok[:, None, 0] + dx[None, :] * edge[:, None]
    nodes[:, :, 1] = xyz_ok[:, None, 1] + dy[None, :] * edge[:, None]
    nodes[:, :, 2] = xyz_ok[:, None, 2]
    uv = views.uv_mm[np.clip(view_idx, 0, None)]  # (P, K, 2)
    pts = np.broadcast_to(nodes[:, None], (p, kmax, 9, 3)).reshape(-1, 3)
    uvs = np.broadcast_to(uv[:, :, None], (p, kmax, 9, 2)).reshape(-1, 2)
    valid_slot = (view_idx >= 0)
    st = np.full((p * kmax * 9, 2), np.nan)
    sel = np.broadcast_to(valid_slot[:, :, None], (p, kmax, 9)).reshape(-1)
    if sel.any():
        st[sel] = model.project(pts[sel], uvs[sel])
    row, col = views.pixel_of_st(st[:, 0], st[:, 1])
    node_col = np.ascontiguousarray(col.reshape(p, kmax, 9))
    node_row = np.ascontiguousarray(row.reshape(p, kmax, 9))
    n_px = (2 * half + 1) ** 2
    start = np.concatenate([[0], np.cumsum(n_px)[:-1]]).astype(np.int64)
    flat = np.empty(int(n_px.sum()), dtype=np.float32)
    images = np.ascontiguousarray(views.images, dtype=np.float32)
    kernels.patch_kernel(images, view_idx, n_used, node_col, node_row, half, start,
                         float(MIN_VIEW_FRACTION), flat)
    return Patches(flat, half, pix, start)


def local_magnification(model: LightFieldModel, xyz: np.ndarray) -> np.ndarray:
    """``sqrt(|det d(s, t)/d(X, Y)|)`` through the aperture centre at each point ``(P,)``:
    the local lateral magnification from the object (target frame) to the microlens plane."""
    j = model.jacobian(xyz, np.zeros((1, 2)))
    return np.sqrt(np.abs(j[:, 0, 0] * j[:, 1, 1] - j[:, 0, 1] * j[:, 1, 0]))


def _measure_fast(patch: np.ndarray, h: float, dark: bool, method: str,
                  foreign: np.ndarray | None = None) -> np.ndarray:
    """:func:`_measure_one` through the compiled
    :func:`plenoptrack.locate._shape_kernels.measure_kernel` (the same
    steps; its Otsu histogram is binned in double precision), falling back to
    :func:`_measure_one` where the particle's position is not on the thresholded
    region."""
    res = np.empty(6)
    fg = np.zeros(patch.shape, dtype=bool) if foreign is None else foreign
    status = kernels.measure_kernel(np.ascontiguousarray(patch, dtype=np.float64), fg,
                                    float(h), bool(dark), method == "contrast",
                                    CONTRAST_MARGIN_PX, MIN_CONTRAST_SIGMA, MIN_CONTRAST, res)
    if status == 2:
        return _measure_one(patch, h, dark, method, foreign)
    if status == 1:
        return np.full(len(SHAPE_COLUMNS), np.nan)
    res[5] = _orientation_deg(res[5])
    return res


def _measure_one(patch: np.ndarray, h: float, dark: bool, method: str,
                 foreign: np.ndarray | None = None) -> np.ndarray:
    """Shape parameters of the region at the centre of one patch (NaN when impossible).

    ``foreign``: pixels that belong to neighbouring particles (nearer to their centres);
    they are cut off the particle's region and its contrast window.
    """
    from scipy import ndimage
    from skimage.filters import threshold_otsu
    from skimage.measure import label

    nan = np.full(len(SHAPE_COLUMNS), np.nan)
    fin = np.isfinite(patch)
    if fin.sum() < 9:
        return nan
    vals = patch[fin]
    if float(vals.max() - vals.min()) <= 1e-6 * max(abs(float(vals.max())), 1e-12):
        return nan
    thr = threshold_otsu(vals)
    binary = fin & ((patch < thr) if dark else (patch > thr))
    if foreign is not None:
        binary &= ~foreign
    lab = label(binary, connectivity=2)
    k = patch.shape[0] // 2
    target = int(lab[k, k])
    if target == 0:  # the centre missed the region: the region nearest to the centre
        if lab.max() == 0:
            return nan
        dist = ndimage.distance_transform_edt(lab == 0, return_indices=True)[1]
        target = int(lab[dist[0][k, k], dist[1][k, k]])
        rr, cc = np.nonzero(lab == target)
        if np.min(np.hypot(rr - k, cc - k)) > max(2.0, 0.25 * k):
            return nan
    region = lab == target
    # a region no deeper than the background noise is no particle; the background is
    # away from every region and no neighbour's (a neighbour's shadow there made the
    # noise look as deep as the particle)
    own = fin if foreign is None else fin & ~foreign
    back = own & ~ndimage.binary_dilation(binary, iterations=CONTRAST_MARGIN_PX)
    if back.sum() < 5:
        back = own & ~binary
    if back.sum() < 3:
        return nan
    bg = float(np.median(patch[back]))
    sigma = MAD_TO_SIGMA * float(np.median(np.abs(patch[back] - bg)))
    depth = bg - float(patch[region].min()) if dark else float(patch[region].max()) - bg
    if not depth > max(MIN_CONTRAST_SIGMA * sigma, MIN_CONTRAST * abs(bg)):
        return nan
    major, minor, ecc, sk_orient = _axes(region)
    major, minor = major * h, minor * h
    orient = _orientation_deg(sk_orient)
    area_otsu = float(region.sum()) * h * h
    if method == "otsu":
        area = area_otsu
    else:
        others = ndimage.binary_dilation((lab > 0) & ~region, iterations=1)
        near = ndimage.binary_dilation(region, iterations=CONTRAST_MARGIN_PX)
        window = near & ~others & fin
        if foreign is not None:
            window &= ~foreign
        if dark:
            if not bg > 0:
                return nan
            c = 1.0 - patch[window] / bg
        else:
            top = float(np.max(patch[region]))
            if not top > bg:
                return nan
            c = (patch[window] - bg) / (top - bg)
        area = float(np.sum(c)) * h * h
        if not area > 0:
            return nan
        ell = 0.25 * np.pi * major * minor
        if ell > 0:
            scale = np.sqrt(area / ell)
            major, minor = major * scale, minor * scale
        else:  # one-pixel-wide region: axes from the area alone
            major = minor = float(np.sqrt(4.0 * area / np.pi))
    diameter = float(np.sqrt(4.0 * area / np.pi))
    return np.array([area, diameter, major, minor, ecc, orient])


def _axes(region: np.ndarray) -> tuple[float, float, float, float]:
    """Major and minor axis lengths (px), eccentricity and orientation (rad, skimage's
    convention) of a binary region: the definitions of ``skimage.measure.regionprops``
    (``axis_major_length = 4 sqrt(l1)`` of the inertia tensor's eigenvalues, ...),
    without building a region object per particle."""
    rr, cc = np.nonzero(region)
    dr, dc = rr - rr.mean(), cc - cc.mean()
    mu_rr, mu_cc = float(np.mean(dr * dr)), float(np.mean(dc * dc))
    mu_rc = float(np.mean(dr * dc))
    l1, l2 = principal_moments(mu_rr, mu_cc, mu_rc)
    ecc = float(eccentricity(l1, l2))
    orient = float(kernels.skimage_orientation.py_func(mu_rr, mu_cc, mu_rc))
    return 4.0 * float(np.sqrt(l1)), 4.0 * float(np.sqrt(l2)), ecc, orient


def _orientation_deg(sk_orientation: float) -> float:
    """skimage's angle (rows axis towards columns) -> angle from +X (columns) towards +Y
    (rows), degrees in (-90, 90]."""
    a = 90.0 - np.degrees(sk_orientation)
    if a > 90.0:
        a -= 180.0
    return float(a)


def _neighbour_mask(n: int, h: float, offsets: np.ndarray) -> np.ndarray | None:
    """Pixels of an ``n x n`` patch (pixel ``h`` mm, centre at the particle) nearer to one
    of the neighbours at in-plane ``offsets`` (K, 2) mm (X, Y) than to the particle."""
    if len(offsets) == 0:
        return None
    k = n // 2
    c = (np.arange(n) - k) * h
    x, y = c[None, :], c[:, None]
    own = x * x + y * y
    mask = np.zeros((n, n), dtype=bool)
    for ox, oy in offsets:
        mask |= (x - ox) ** 2 + (y - oy) ** 2 < own
    return mask


def _check_inputs(views: Views, xyz, used, size_mm) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    xyz = np.asarray(xyz, dtype=float)
    if xyz.ndim != 2 or xyz.shape[1] != 3:
        raise PlenoptrackError(f"particle positions must be (P, 3) mm, got {xyz.shape}")
    p = len(xyz)
    used = np.asarray(used)
    if used.shape != (p, views.n_views):
        raise PlenoptrackError(f"used must be (P, n_views) = ({p}, {views.n_views}) booleans, "
                               f"got {used.shape}")
    used = used.astype(bool)
    size = np.broadcast_to(np.asarray(size_mm, dtype=float), (p,)).copy() if p else np.zeros(0)
    if p and (not np.all(np.isfinite(size[np.isfinite(xyz).all(axis=1)]))
              or np.any(size[np.isfinite(size)] <= 0)):
        raise PlenoptrackError("patch half-widths size_mm must be positive finite numbers")
    return xyz, used, size
