"""Depth from focus: the hybrid minimum-intensity / edge-sharpness method (Hall (2019) IV.A).

The method of Guildenbecher et al. for digital in-line holography, applied by Hall (2019)
to calibrated focal stacks of a plenoptic camera, as the reference the perspective method
is compared with:

1. the frame's views are refocused onto object-space planes ``Z`` of the target frame,
   one grid of millimetres for every plane (:mod:`plenoptrack.calibration.stack`),
   streamed; while they pass, the **minimum-intensity projection** (backlit particles are
   darkest where they are in focus) and every plane's **Tenengrad** edge sharpness (the
   squared Sobel gradient) are kept;
2. particles are the regions of the projection darker than a threshold chosen **per
   tile** (:func:`tile_thresholds`: the tile's background level minus a multiple of its
   noise, interpolated between tiles), so uneven illumination does not bias them;
3. each region's **depth** is the plane of maximum mean Tenengrad over its edge pixels (a
   band across the region's boundary), refined by a parabola through the neighbouring
   planes; its **focus quality** is ``1 - median / maximum`` of that sharpness curve;
4. its **in-plane position** is the dark-weighted centroid of a refocused patch at that
   depth and its **size and shape** those of
   :func:`plenoptrack.locate.shape.measure_shapes` there;
5. candidates along one line of sight (the elongated focus of a plenoptic camera: one
   particle's image is dark over a range of depths, and a region may split) closer than
   their radii in-plane and ``merge_dz`` resolution steps in depth are one particle, the
   one of best focus quality.

References
----------
.. [1] E. M. Hall, Development and uncertainty characterization of 3D particle location
   from refocused and perspective shifted plenoptic images, PhD dissertation, Auburn
   University, 2019. Chapter IV.A.
.. [2] D. R. Guildenbecher, J. Gao, P. L. Reu, J. Chen, "Digital holography simulations and
   experiments to quantify the accuracy of 3D particle location and 2D sizing using a
   proposed hybrid method", Applied Optics 52 (2013) 3790-3801.
"""

from __future__ import annotations

import time
from dataclasses import dataclass, field

import numpy as np
import pandas as pd

from plenoptrack._shared.regions import label
from plenoptrack.calibration.file import model_of
from plenoptrack.calibration.stack import ObjectGrid, iter_object_planes, object_grid
from plenoptrack.defaults import MAD_TO_SIGMA
from plenoptrack.errors import ParameterError
from plenoptrack.locate import _focus_kernels
from plenoptrack.locate.params import FocusParams

__all__ = ["FOCUS_COLUMNS", "FocusParams", "FocusResult", "locate_focus", "stack_frame",
           "tenengrad", "tile_thresholds"]  # FocusParams re-exported from locate.params

#: The particles table of the focus method: the perspective method's columns (those it
#: cannot measure -- n_views, rms_mm, the triangulation sigmas -- empty) and
#: ``focus_quality``.
FOCUS_COLUMNS = ["x_mm", "y_mm", "z_mm", "diameter_mm", "area_mm2", "major_mm", "minor_mm",
                 "eccentricity", "orientation_deg", "confidence", "n_views", "rms_mm",
                 "sigma_x_mm", "sigma_y_mm", "sigma_z_mm", "n_images_added", "focus_quality"]

#: The background level of a threshold tile: this quantile of its pixels.
LEVEL_QUANTILE = 0.9


@dataclass
class FocusResult:
    """Particles found by depth from focus and the maps they were found in.

    ``particles``: :data:`FOCUS_COLUMNS`; ``projection``: the minimum- (maximum- for
    bright particles) intensity projection and ``sharpness``: each pixel's largest
    Tenengrad over the stack, both on ``grid``; ``z_mm``: the planes; ``info``: counts and
    seconds. The grid and the planes are in the frame of the stack (:func:`stack_frame`):
    the target frame, or the thin-lens frame for ``stack="thinlens"``.
    """

    particles: pd.DataFrame
    projection: np.ndarray
    sharpness: np.ndarray
    grid: ObjectGrid
    z_mm: np.ndarray
    info: dict = field(default_factory=dict)


def tenengrad(plane: np.ndarray) -> np.ndarray:
    """Tenengrad sharpness ``Gx^2 + Gy^2`` (3 x 3 Sobel) of a plane; 0 on its border and
    where the 3 x 3 neighbourhood holds an invalid (NaN) pixel.

    Parameters
    ----------
    plane : ndarray, shape (R, C)
        An image (intensity units).

    Returns
    -------
    ndarray of float64, shape (R, C)
        Squared gradient, intensity units squared (the Sobel kernel's, as
        ``scipy.ndimage.sobel``).

    Examples
    --------
    >>> import numpy as np
    >>> step = np.zeros((5, 5)); step[:, 3:] = 1.0
    >>> tenengrad(step)[2]
    array([ 0.,  0., 16., 16.,  0.])
    """
    a = np.asarray(plane)
    if a.ndim != 2:
        raise ParameterError("plane", f"must be a 2-D image, got shape {a.shape}")
    a = np.ascontiguousarray(a, dtype=np.float32 if a.dtype == np.float32 else np.float64)
    out = np.empty(a.shape)
    _focus_kernels.tenengrad_kernel(a, out)
    return out


def tile_thresholds(image: np.ndarray, tile_px: int, sigma: float, min_contrast: float,
                    dark: bool = True) -> np.ndarray:
    """Per-pixel threshold of a projection from per-tile levels (uneven illumination).

    Each ``tile_px`` square tile gives its background level (the :data:`LEVEL_QUANTILE`
    quantile of its valid pixels: a tile may be mostly particles) and noise (1.4826 x the
    median absolute deviation of its brighter half); its threshold is the level minus
    ``max(sigma * noise, min_contrast * |level|)`` (plus, for bright particles).
    Thresholds are bilinear between tile centres; tiles without valid pixels take the
    median of the others.
    """
    from scipy import ndimage

    n_r, n_c = image.shape
    tr, tc = max(1, -(-n_r // tile_px)), max(1, -(-n_c // tile_px))
    thr = np.full((tr, tc), np.nan)
    for i in range(tr):
        for j in range(tc):
            v = image[i * tile_px:(i + 1) * tile_px, j * tile_px:(j + 1) * tile_px]
            v = v[np.isfinite(v)]
            if v.size < 9:
                continue
            level = float(np.quantile(v, LEVEL_QUANTILE if dark else 1.0 - LEVEL_QUANTILE))
            bg = v[v >= np.median(v)] if dark else v[v <= np.median(v)]
            noise = MAD_TO_SIGMA * float(np.median(np.abs(bg - np.median(bg))))
            gap = max(sigma * noise, min_contrast * abs(level))
            thr[i, j] = level - gap if dark else level + gap
    if np.isnan(thr).all():
        return np.full(image.shape, np.nan)
    thr = np.where(np.isnan(thr), np.nanmedian(thr), thr)
    rows = (np.arange(n_r) + 0.5) / tile_px - 0.5
    cols = (np.arange(n_c) + 0.5) / tile_px - 0.5
    rr, cc = np.meshgrid(np.clip(rows, 0, tr - 1), np.clip(cols, 0, tc - 1), indexing="ij")
    return ndimage.map_coordinates(thr, [rr, cc], order=1, mode="nearest")


def locate_focus(views, calibration, *, params: FocusParams | None = None,
                 grid: ObjectGrid | None = None) -> FocusResult:
    """Locate particles in a frame's perspective views by depth from focus.

    Parameters
    ----------
    views : plenoptrack.lightfield.Views
        White-normalised perspective views with optics (:func:`frame_views`).
    calibration : CalibrationFile or LightFieldModel
    params : FocusParams, optional
    grid : ObjectGrid, optional
        In-plane grid of the stack, in its frame (default: the calibrated field at one
        view pixel, ``params.supersample`` finer).

    Returns
    -------
    FocusResult
    """
    from plenoptrack.locate.shape import measure_shapes, refocus_patches

    p = params or FocusParams()
    p.validate()
    cal = model_of(calibration)
    t0 = time.perf_counter()
    vol = np.asarray(cal.volume, dtype=float)
    lo, hi = p.z_lim_mm if p.z_lim_mm is not None else (float(vol[2, 0]), float(vol[2, 1]))
    res = views.camera.resolution() if views.camera is not None else None
    dz_res = res.dz_mm if res is not None else (hi - lo) / 10.0
    step_z = p.dz_mm if p.dz_mm is not None else dz_res / 20.0
    # the model the stack is refocused through, and the map of its frame to the target
    # frame (the calibration itself and the identity, or the nominal thin lens and the
    # dewarping of the calibration)
    model, to_target = stack_frame(cal, p.stack, (lo, hi))
    z_lo, z_hi = (lo, hi) if p.stack == "calibrated" else tuple(model.volume[2])
    zs = np.arange(z_lo, z_hi + 1e-9, step_z)
    if len(zs) < 3:
        raise ParameterError("dz_mm", f"gives {len(zs)} planes over {z_lo:g} .. {z_hi:g} "
                             "mm; depth from focus needs at least 3")
    g = grid if grid is not None else _with_margin(
        object_grid(views, model, supersample=p.supersample), p.margin_px * p.supersample)
    proj = np.full(g.shape, np.inf if p.dark else -np.inf)
    depth = np.zeros(g.shape, dtype=np.int32)  # the plane of each pixel's extreme
    sharp = np.empty((len(zs), *g.shape), dtype=np.float32)
    for k, (_, plane) in enumerate(iter_object_planes(views, model, zs, grid=g)):
        # one compiled pass: the plane's Tenengrad into sharp[k], the projection updated
        _focus_kernels.stack_plane_update(plane, k, bool(p.dark), proj, depth, sharp[k])
    proj[~np.isfinite(proj)] = np.nan
    t_stack = time.perf_counter() - t0

    thr = tile_thresholds(proj, p.tile_px, p.threshold_sigma, p.min_contrast, p.dark)
    sig = (thr - proj) if p.dark else (proj - thr)
    min_sep = max(1, int(round(p.merge_dz * dz_res / step_z)))
    lab3, n = label(np.where(_depth_edges(depth, 2 * min_sep), np.nan, sig)[None], [0.0])
    lab = lab3[0]
    cands = _candidates(lab, n, proj, p.min_area_px)
    rows = []
    for reg, band in cands:
        curve = sharp[:, band[0], band[1]].mean(axis=1)
        w = np.clip(sig[reg[0], reg[1]], 0, None)
        x, y = g.xy_mm((w * reg[0]).sum() / w.sum(), (w * reg[1]).sum() / w.sum())
        r_mm = np.sqrt(len(reg[0]) / np.pi) * g.step_mm
        for k, quality in _focus_peaks(curve, min_sep):
            rows.append((float(x), float(y), _refine(zs, curve, k), r_mm, quality))
    parts = np.array(rows, dtype=float).reshape(-1, 5)
    info = {"n_planes": len(zs), "dz_mm": step_z, "n_candidates": len(cands),
            "stack": p.stack, "t_stack_s": t_stack}
    if len(parts):
        xyz = to_target(parts[:, :3])
        parts[:, :3] = xyz
        used = np.ones((len(xyz), views.n_views), dtype=bool)
        size = np.maximum(2.5 * parts[:, 3], 4 * g.step_mm)
        for _ in range(2):  # centre the patches on the particles, then measure again
            xyz[:, :2] = _dark_centroids(refocus_patches(views, cal, xyz, used,
                                                         size_mm=size), xyz, p.dark)
        keep = _merge_line_of_sight(np.column_stack([xyz, parts[:, 3:]]),
                                    p.merge_dz * dz_res, index=True)
        xyz, parts, used, size = xyz[keep], parts[keep], used[keep], size[keep]
        shapes = measure_shapes(views, cal, xyz, used, size_mm=size, dark=p.dark)
        table = pd.DataFrame({"x_mm": xyz[:, 0], "y_mm": xyz[:, 1], "z_mm": xyz[:, 2]})
        for col in shapes.columns:
            table[col] = shapes[col].to_numpy()
        table["focus_quality"] = parts[:, 4]
        table["confidence"] = parts[:, 4]
        r = table["diameter_mm"] / 2
        keep = (r >= p.radii_mm[0]) & (r <= p.radii_mm[1]) & np.isfinite(table["z_mm"])
        table = table[keep.to_numpy()].reset_index(drop=True)
    else:
        table = pd.DataFrame({c: pd.Series(dtype=float) for c in FOCUS_COLUMNS})
    for col in FOCUS_COLUMNS:
        if col not in table:
            table[col] = np.nan
    info.update(n_particles=len(table), t_total_s=time.perf_counter() - t0)
    return FocusResult(particles=table[FOCUS_COLUMNS], projection=proj.astype(np.float32),
                       sharpness=sharp.max(axis=0), grid=g, z_mm=zs, info=info)


def stack_frame(calibration, stack: str, z_lim_mm: tuple[float, float]):
    """The model a focal stack is refocused through, and the map of its frame to the
    target frame.

    ``stack="calibrated"``: the calibration itself and the identity. ``"thinlens"``: the
    nominal thin lens of the calibration (Hall (2019) Eq. 5, image-aligned camera frame,
    ``z`` from the nominal focal plane), whose planes of constant ``z`` are the refocus
    planes of the alpha of Eq. 2 (sampled here on one thin-lens ``(x, y)`` grid), and the
    calibration's dewarping of thin-lens points into the target frame: the VDW polynomial
    (Hall (2019) Eq. 6), or the target pose of a thin-lens calibration. The thin-lens
    model's volume is the bounding box of the calibrated field over ``z_lim_mm`` in its
    frame, so the stack covers the requested target-frame depths.

    Returns
    -------
    (LightFieldModel, callable)
        ``to_target((N, 3) ndarray) -> (N, 3) ndarray``, mm.
    """
    from plenoptrack.calibration.models import VDW, ThinLensModel

    if stack == "calibrated":
        return calibration, lambda xyz: np.asarray(xyz, dtype=float)
    if isinstance(calibration, VDW):
        to_thin, to_target = calibration.to_thin, calibration.to_object
    elif isinstance(calibration, ThinLensModel):
        rot, shift = calibration.rotation, np.asarray(calibration.translation_mm, float)
        to_thin = calibration.to_camera
        def to_target(xyz):  # noqa: E306 - the inverse of to_camera
            return (np.atleast_2d(np.asarray(xyz, float)) - shift) @ rot
    else:
        raise ParameterError("stack", f"thinlens needs a vdw or thinlens calibration (its "
                             f"dewarping), this one is {calibration.method}; use the "
                             "calibrated stack")
    vol = np.asarray(calibration.volume, dtype=float)
    corners = np.array(np.meshgrid(vol[0], vol[1], z_lim_mm, indexing="ij")).reshape(3, -1).T
    thin = to_thin(corners)
    box = np.column_stack([thin.min(axis=0), thin.max(axis=0)])
    lens = calibration.lens
    return ThinLensModel(lens, np.zeros(3), np.zeros(3), box), to_target


def _depth_edges(depth: np.ndarray, tol: int) -> np.ndarray:
    """Pixels whose plane of extreme intensity differs from a 4-neighbour's by more than
    ``tol`` planes: the seams between particles at different depths that overlap in the
    projection (cut there, each is a region of its own)."""
    edge = np.zeros(depth.shape, dtype=bool)
    d = depth.astype(np.int64)
    dv = np.abs(np.diff(d, axis=0)) > tol
    dh = np.abs(np.diff(d, axis=1)) > tol
    edge[1:] |= dv
    edge[:-1] |= dv
    edge[:, 1:] |= dh
    edge[:, :-1] |= dh
    return edge


def _focus_peaks(curve: np.ndarray, min_sep: int) -> list[tuple[int, float]]:
    """Planes of focus of one region: the largest sharpness, and further local maxima of
    at least half of it, ``min_sep`` planes or more from every stronger one and separated
    from it by a dip below half their height (particles behind one another on a line of
    sight); each with its focus quality ``1 - median / peak``."""
    base = float(np.median(curve))
    order = np.argsort(-curve)
    top = float(curve[order[0]])
    if top <= 0:
        return []
    peaks: list[int] = []
    for k in order:
        if curve[k] < 0.5 * top:
            break
        left = curve[k - 1] if k > 0 else -np.inf
        right = curve[k + 1] if k < len(curve) - 1 else -np.inf
        if not (curve[k] >= left and curve[k] >= right):
            continue
        # a further particle: far enough from every stronger peak, with a clear dip (below
        # half of this peak) between them
        if all(abs(k - q) >= min_sep and curve[min(k, q):max(k, q) + 1].min() < 0.5 * curve[k]
               for q in peaks):
            peaks.append(int(k))
    return [(k, 1.0 - base / float(curve[k])) for k in peaks]


def _refine(zs: np.ndarray, curve: np.ndarray, k: int) -> float:
    """Depth of the sharpness peak at plane ``k``: the vertex of the parabola through it
    and its neighbours (within half a plane)."""
    z = float(zs[k])
    if 0 < k < len(zs) - 1:
        a, b, c = curve[k - 1], curve[k], curve[k + 1]
        den = a - 2.0 * b + c
        if den < 0:
            z += float(np.clip(0.5 * (a - c) / den, -0.5, 0.5)) * float(zs[1] - zs[0])
    return z


def _with_margin(grid: ObjectGrid, margin_px: int) -> ObjectGrid:
    """``grid`` grown by ``margin_px`` pixels on every side (same pixel size)."""
    m = int(margin_px)
    return ObjectGrid(grid.x0_mm - m * grid.step_mm, grid.y0_mm - m * grid.step_mm,
                      grid.step_mm, grid.n_rows + 2 * m, grid.n_cols + 2 * m)


#: A region may touch pixels without light (beyond the field the views share) along at
#: most this fraction of its outline; more, and it is a particle cut by the field's edge.
MAX_INVALID_OUTLINE = 0.25


def _candidates(lab: np.ndarray, n: int, proj: np.ndarray, min_area: int):
    """``(region pixels, sharpness support pixels)`` of every whole region of ``lab``: at
    least ``min_area`` pixels, not touching the grid's border, and touching its invalid
    pixels along at most :data:`MAX_INVALID_OUTLINE` of its outline. The support is the
    region grown by two pixels (it holds the particle's edge at every depth)."""
    from scipy import ndimage

    invalid = ~np.isfinite(proj)
    out = []
    for k, sl in enumerate(ndimage.find_objects(lab), start=1):
        if sl is None:
            continue
        r0, r1 = max(sl[0].start - 2, 0), min(sl[0].stop + 2, lab.shape[0])
        c0, c1 = max(sl[1].start - 2, 0), min(sl[1].stop + 2, lab.shape[1])
        if r0 == 0 or c0 == 0 or r1 == lab.shape[0] or c1 == lab.shape[1]:
            continue
        m = lab[r0:r1, c0:c1] == k
        if m.sum() < min_area:
            continue
        outline = ndimage.binary_dilation(m) & ~m
        if (invalid[r0:r1, c0:c1] & outline).sum() > MAX_INVALID_OUTLINE * outline.sum():
            continue
        band = ndimage.binary_dilation(m, iterations=2)
        rr, cc = np.nonzero(m)
        br, bc = np.nonzero(band)
        out.append(((rr + r0, cc + c0), (br + r0, bc + c0)))
    return out


def _merge_line_of_sight(parts: np.ndarray, max_dz: float, index: bool = False):
    """Candidates ``(x, y, z, r, quality)`` closer than the sum of their radii in-plane
    and ``max_dz`` in depth are one particle: the one of best focus quality is kept
    (``index``: return the indices of those kept)."""
    if len(parts) < 2:
        return np.arange(len(parts)) if index else parts
    order = np.argsort(-parts[:, 4])
    keep: list[int] = []
    for i in order:
        x, y, z, r, _ = parts[i]
        if all(np.hypot(x - parts[j, 0], y - parts[j, 1]) > r + parts[j, 3]
               or abs(z - parts[j, 2]) > max_dz for j in keep):
            keep.append(int(i))
    return np.array(sorted(keep)) if index else parts[sorted(keep)]


def _dark_centroids(patches, xyz: np.ndarray, dark: bool) -> np.ndarray:
    """In-plane centroid of each patch's particle (its pixels beyond half the deepest
    contrast from the patch median, the strongest connected set of them, weighted by
    their contrast); the old position where a patch has none."""
    from scipy import ndimage

    out = xyz[:, :2].copy()
    for i in range(len(patches)):
        k = int(patches.half_px[i])
        n = 2 * k + 1
        a = patches.flat[patches.start[i]:patches.start[i] + n * n].reshape(n, n)
        if not np.isfinite(a).any():
            continue
        w = (np.nanmedian(a) - a) if dark else (a - np.nanmedian(a))
        w = np.where(np.isfinite(w), np.clip(w, 0, None), 0.0)
        if w.max() <= 0:
            continue
        w[w < 0.5 * w.max()] = 0.0  # the half-depth region of the particle in focus
        lab, n = ndimage.label(w > 0)
        if n > 1:  # another particle's blur: keep the strongest component
            best = 1 + int(np.argmax(ndimage.sum(w, lab, np.arange(1, n + 1))))
            w[lab != best] = 0.0
        rr, cc = np.indices(w.shape)
        h = float(patches.pixel_mm[i])
        out[i, 0] = xyz[i, 0] + ((w * cc).sum() / w.sum() - k) * h
        out[i, 1] = xyz[i, 1] + ((w * rr).sum() / w.sum() - k) * h
    return out
