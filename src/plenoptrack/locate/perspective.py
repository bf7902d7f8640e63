"""Depth from perspective: ``processImage`` of Hall (2019) (Chapter V, App. C Tables 9-15).

One raw frame -> a particles table, in the order of Hall (2019):

1. perspective views within the aperture (``samples1d``), optionally normalised by a
   background (flat-field) image decoded the same way;
2. particle images in every view (:func:`plenoptrack.segment.find_particle_images`,
   Table 12): local-mean subtraction, Otsu, regions, radius/eccentricity limits,
   sub-pixel centroids ``(u, v, s_m, t_m)``;
3. while unassigned images remain and particles are being added:

   a. shifted-plane k-means clustering of the unassigned images
      (:func:`plenoptrack.locate.cluster.cluster_particle_images`, Table 13);
   b. triangulation of each new particle through the volumetric calibration with
      rejection of discrepant views (:meth:`LightFieldModel.triangulate_many`, Table 14);
      rejected images go back to the unassigned pool;
   c. confidence (Eq. 16);
   d. adding missing images (Table 15): for every particle not seen in all views, from
      the highest confidence down, the unassigned image of a missing view nearest the
      particle's predicted ``(s, t)`` there is added when it lies within the allowable
      radius; the particle is re-triangulated; repeated while images are added;

4. in-plane size and shape from a small calibrated refocused patch using only the views
   where the particle was found (:func:`plenoptrack.locate.shape.measure_shapes`).

Coordinates: particle positions in the calibration's target frame (X with image columns,
Y with image rows, Z away from the camera; mm). The nominal focal plane is taken as
``Z = 0`` (the manifest convention) for the confidence's depth normalisation.
"""

from __future__ import annotations

import math
import time
import warnings
from dataclasses import dataclass, field, replace
from typing import Any

import numpy as np
import pandas as pd
from scipy.spatial import cKDTree

from plenoptrack.calibration.fit import CalibrationFile
from plenoptrack.calibration.model import LightFieldModel
from plenoptrack.camera import Camera, ThinLens, choose_camera
from plenoptrack.defaults import DEFAULT_SAMPLES1D
from plenoptrack.errors import PlenoptrackError
from plenoptrack.lightfield import Views, decode, perspective_views
from plenoptrack.lightfield.decode import WhiteField
from plenoptrack.locate.cluster import cluster_particle_images
from plenoptrack.locate.deblend import deblend_candidates, deblend_regions, region_units
from plenoptrack.locate.shape import DEFAULT_METHOD as SHAPE_DEFAULT
from plenoptrack.locate.shape import SHAPE_COLUMNS, measure_shapes
from plenoptrack.mla.grid import MicrolensGrid
from plenoptrack.segment import segment_views

__all__ = ["PARTICLE_COLUMNS", "LocateParams", "LocateResult", "frame_views", "locate",
           "locate_views"]

#: columns of the particles table, in order
PARTICLE_COLUMNS = [
    "x_mm", "y_mm", "z_mm", "diameter_mm", "area_mm2", "major_mm", "minor_mm",
    "eccentricity", "orientation_deg", "confidence", "n_views", "rms_mm",
    "sigma_x_mm", "sigma_y_mm", "sigma_z_mm", "n_images_added",
]


@dataclass
class LocateParams:
    """User parameters of the perspective-shift method (Hall (2019) Table 10 and additions).

    Attributes
    ----------
    z_lim_mm : (float, float) or None
        Depth bounds of the search, target frame, mm (Hall (2019) ``zLim``, [-25, 25]). None
        (default): the calibrated depth range -- the default of Hall (2019) assumed a
        calibration covering +-25 mm; bounds outside the calibrated volume are refused.
    samples1d : int
        Aperture diameter of the views used, in view offsets (Hall (2019) ``samples1D``, 11).
    radii_mm : (float, float)
        Accepted particle-image radius, object space mm (Hall (2019) ``radii``, 0.01-2).
    focal_length_mm, f_number, magnification : float or None
        Main-lens focal length (mm), f-number and nominal magnification (negative), for
        the clustering planes (thin-lens alpha of each plane, Hall (2019) Eq. 14) and
        the cluster size threshold (Eq. 15). None (default): the camera's value (the
        camera file the grid or calibration was made with); a value given here
        overrides it. (The Table 10 defaults of Hall (2019), ``F`` 105 mm and ``Fnum`` 4,
        were its own lens: a fixed default gives wrong planes for every other lens.)
    eccentricity : (float, float)
        Accepted particle-image eccentricity (Hall (2019): 0-0.8).
    threshold_window_px : int
        Averaging window subtracted before thresholding, view px (Hall (2019): 100).
    cluster_planes : int
        Number of clustering planes, evenly spaced in z over ``z_lim_mm`` (Hall (2019): 10).
    min_views : int
        Least number of views a particle must be found in (Hall (2019) ``minNumViews``, 10).
    restrict_shape : (float, float)
        Allowed relative deviation of image area and eccentricity from the particle's
        medians (Hall (2019) ``restrictShape``, [inf, inf] = none).
    centroid : {"weighted", "binary"}
        Particle-image centroid (``"binary"`` is that of Hall (2019)). The clustering's
        single-point consistency tolerance follows the centroid noise: 0.1 T for the
        weighted centroids, 0.2 T for the noisier binarised ones (with 0.1 T a third of
        the particles of a sparse test field were left unclustered).
    size_method : {"contrast", "otsu"}
        In-plane area estimator (``"otsu"`` is that of Hall (2019)).
    split_merged : bool
        Split regions made of touching particle images along their necks before the
        radius / eccentricity limits (:func:`find_particle_images`); False is the
        segmentation of Hall (2019). On the benchmark's dense field it raises the yield
        from 0.74 to 0.78 and cuts the depth scatter of resolvable particles from 0.084 to
        0.033 dz.
    add_radius_px : float
        Allowable distance of an added image from its predicted position, view px (the
        "allowable radius" of Hall (2019); it is also at least 6 x the particle's
        reprojection RMS).
    max_rounds : int
        Most passes of the cluster / triangulate / add loop.
    deblend : bool
        Once no more particles are found, re-measure the regions that are not disc-like
        as unions of 1-6 discs (:mod:`plenoptrack.locate.deblend`) and run the loop again
        with the disc centres: particles that overlap a neighbour in every view are
        located (False: the behaviour of Hall (2019)).
    seed : int
        Random state of k-means.

    References
    ----------
    .. [1] E. M. Hall, Development and uncertainty characterization of 3D particle location
       from refocused and perspective shifted plenoptic images, PhD dissertation, Auburn
       University, 2019.
    """

    z_lim_mm: tuple[float, float] | None = None
    samples1d: int = DEFAULT_SAMPLES1D
    radii_mm: tuple[float, float] = (0.01, 2.0)
    focal_length_mm: float | None = None
    f_number: float | None = None
    magnification: float | None = None
    eccentricity: tuple[float, float] = (0.0, 0.8)
    threshold_window_px: int = 100
    cluster_planes: int = 10
    min_views: int = 10
    restrict_shape: tuple[float, float] = (math.inf, math.inf)
    centroid: str = "weighted"
    size_method: str = SHAPE_DEFAULT
    split_merged: bool = True
    add_radius_px: float = 0.75
    max_rounds: int = 5
    deblend: bool = True
    seed: int = 0

    def validate(self) -> None:
        lo, hi = self.radii_mm
        if not (0 <= lo < hi):
            raise PlenoptrackError(f"--radii must satisfy 0 <= MIN < MAX, got {self.radii_mm}")
        e0, e1 = self.eccentricity
        if not (0 <= e0 < e1 <= 1):
            raise PlenoptrackError(f"--eccentricity must satisfy 0 <= MIN < MAX <= 1, got "
                                   f"{self.eccentricity}")
        if self.samples1d < 1 or self.cluster_planes < 1 or self.min_views < 2:
            raise PlenoptrackError("--samples1d and --cluster-planes must be >= 1 and "
                                   "--min-views >= 2")
        if self.threshold_window_px < 3:
            raise PlenoptrackError(f"--threshold-window must be >= 3 px, got "
                                   f"{self.threshold_window_px}")
        for name in ("focal_length_mm", "f_number"):
            val = getattr(self, name)
            if val is not None and not (math.isfinite(val) and val > 0):
                raise PlenoptrackError(f"{name} must be positive, got {val}")
        m = self.magnification
        if m is not None and not (math.isfinite(m) and m < 0):
            raise PlenoptrackError(f"magnification must be negative (the image is inverted), "
                                   f"got {m}")
        if self.centroid not in ("weighted", "binary"):
            raise PlenoptrackError(f"--centroid must be weighted or binary, got "
                                   f"{self.centroid!r}")
        if self.z_lim_mm is not None and not (self.z_lim_mm[0] < self.z_lim_mm[1]):
            raise PlenoptrackError(f"--z-lim must satisfy MIN < MAX, got {self.z_lim_mm}")

    def with_optics(self, camera: Camera) -> LocateParams:
        """These parameters with every unset optics value taken from ``camera``.

        Raises
        ------
        PlenoptrackError
            When a value is neither set here nor in the camera.
        """
        vals = {}
        for name, key in (("focal_length_mm", "focal_length_mm"), ("f_number", "f_number"),
                          ("magnification", "magnification")):
            v = getattr(self, name)
            if v is None:
                v = getattr(camera.main_lens, key)
            if v is None:
                raise PlenoptrackError(f"locating needs the main-lens {key}: give it in the "
                                       f"camera file ([main_lens] {key}) or as a parameter")
            vals[name] = float(v)
        out = replace(self, **vals)
        out.validate()
        return out


@dataclass
class LocateResult:
    """Particles of one frame and how they were found.

    Attributes
    ----------
    particles : DataFrame
        One row per particle, :data:`PARTICLE_COLUMNS` (target frame, mm).
    images : DataFrame
        Every particle image of every view (:func:`find_particle_images` columns) plus
        ``particle`` (row of ``particles``, -1 unassigned), ``used`` (kept by the
        triangulation), ``res_s_mm, res_t_mm`` (calculated - measured, mm),
        ``deblended`` (a disc of a merged region, :mod:`plenoptrack.locate.deblend`;
        ``region`` is then the merged region's label), ``superseded`` (a merged region's
        own image, replaced by its discs, or a disc of a particle dissolved as a mixture of
        two: a measurement of no single particle).
    info : dict
        Counts and timings.
    """

    particles: pd.DataFrame
    images: pd.DataFrame
    info: dict[str, Any] = field(default_factory=dict)


def _model_of(calibration) -> LightFieldModel:
    return calibration.model if isinstance(calibration, CalibrationFile) else calibration


def locate(
    raw: np.ndarray,
    grid: MicrolensGrid,
    calibration: CalibrationFile | LightFieldModel,
    *,
    camera: Camera | None = None,
    background: np.ndarray | WhiteField | None = None,
    dark: np.ndarray | None = None,
    params: LocateParams | None = None,
    raw_path=None,
) -> LocateResult:
    """Locate particles in one raw plenoptic frame (Hall (2019) ``processImage``).

    Parameters
    ----------
    raw : ndarray (H, W)
        Raw frame, ``[y_px, x_px]``.
    grid : MicrolensGrid
        The microlens grid the calibration was made with (checked).
    calibration : CalibrationFile or LightFieldModel
        Volumetric calibration (DLFC, VDW or thin lens).
    camera : Camera, optional
        Optics for the views' mm coordinates and the optics defaults of ``params``.
        Default: the camera the calibration was fitted with, else the grid's (they must
        agree where both are set, :func:`plenoptrack.camera.choose_camera`).
    background : ndarray (H, W) or WhiteField, optional
        Background (flat-field) image: the views are divided by its views (Hall (2019)
        ``backgroundNormalization``). For a sequence of frames decode it once with
        :func:`plenoptrack.lightfield.decode.decode_white` (same ``samples1d``) and pass
        that: the same result, 0.1-0.4 s less per frame.
    dark : ndarray (H, W), optional
        Dark frame, subtracted from the frame (and from an undecoded background).
    params : LocateParams, optional
        Table 10 parameters (defaults as in Hall (2019), see :class:`LocateParams`;
        optics values left unset come from the camera).

    Returns
    -------
    LocateResult

    References
    ----------
    .. [1] E. M. Hall, Development and uncertainty characterization of 3D particle location
       from refocused and perspective shifted plenoptic images, PhD dissertation, Auburn
       University, 2019.
    """
    params = params or LocateParams()
    params.validate()
    stored = [(grid.camera, "the MLA file")]
    if isinstance(calibration, CalibrationFile):
        calibration.check_grid(grid)
        stored.insert(0, (calibration.camera, "the calibration"))
    camera, _ = choose_camera(camera, stored)
    views = frame_views(raw, grid, samples1d=params.samples1d, camera=camera,
                        background=background, dark=dark, raw_path=raw_path)
    return locate_views(views, _model_of(calibration), params=params)


def frame_views(raw: np.ndarray, grid: MicrolensGrid, *, samples1d: int = DEFAULT_SAMPLES1D,
                camera: Camera | None = None,
                background: np.ndarray | WhiteField | None = None,
                dark: np.ndarray | None = None,
                raw_path=None) -> Views:
    """The perspective views a frame is located in (step 1 of :func:`locate`): checked
    against the grid, dark-subtracted, decoded with ``samples1d``, divided by the
    background's views."""
    grid.check_image(raw, raw_path)
    if background is not None and not isinstance(background, WhiteField):
        grid.check_image(background, "background image")
    cam = camera if camera is not None else grid.camera
    lf = decode(raw, grid, samples1d=samples1d, white=background, dark=dark, camera=cam,
                raw_path=raw_path)
    return perspective_views(lf)


def _depth_limits(model: LightFieldModel, z_lim) -> tuple[float, float]:
    lo, hi = (float(q) for q in model.volume[2])
    if z_lim is None:
        return lo, hi
    tol = 1e-6 + 0.02 * (hi - lo)
    if z_lim[0] < lo - tol or z_lim[1] > hi + tol:
        raise PlenoptrackError(f"--z-lim {z_lim[0]:g} {z_lim[1]:g} mm reaches outside the "
                               f"calibrated depth range {lo:g} .. {hi:g} mm")
    return float(z_lim[0]), float(z_lim[1])


def confidence(n_views: np.ndarray, n_possible: int, d_mm: np.ndarray, z_mm: np.ndarray,
               depth_mm: float, floor_mm: float) -> np.ndarray:
    """Hall (2019) Eq. 16: ``C = (n_v / n_p) / (d / z_n)``.

    ``d``: mean distance between measured and calculated ``(s, t)`` over the particle's
    views, mm; ``z_n = |z| / depth``: the depth from the nominal focal plane (Z = 0)
    normalised by the volume depth. ``|z|`` is floored at ``floor_mm`` (the depth
    resolution): the form of Hall (2019) is zero for every particle on the focal plane.

    References
    ----------
    .. [1] E. M. Hall, Development and uncertainty characterization of 3D particle location
       from refocused and perspective shifted plenoptic images, PhD dissertation, Auburn
       University, 2019.
    """
    zn = np.maximum(np.abs(z_mm), floor_mm) / depth_mm
    with np.errstate(divide="ignore", invalid="ignore"):
        c = (np.asarray(n_views, float) / n_possible) * zn / np.maximum(d_mm, 1e-12)
    return c


def locate_views(views: Views, model: LightFieldModel, *,
                 params: LocateParams | None = None) -> LocateResult:
    """:func:`locate` on perspective views already computed (Hall (2019) Chapter V).

    References
    ----------
    .. [1] E. M. Hall, Development and uncertainty characterization of 3D particle location
       from refocused and perspective shifted plenoptic images, PhD dissertation, Auburn
       University, 2019.
    """
    params = params or LocateParams()
    params.validate()
    t0 = time.perf_counter()
    info: dict[str, Any] = {}
    cam = views.require_camera()
    params = params.with_optics(cam)
    info["optics"] = {"focal_length_mm": params.focal_length_mm,
                      "f_number": params.f_number, "magnification": params.magnification}
    z_lo, z_hi = _depth_limits(model, params.z_lim_mm)
    n_v = views.n_views
    uv_views = views.uv_mm
    seg = segment_views(
        views, threshold_window_px=params.threshold_window_px, radii_mm=params.radii_mm,
        eccentricity=params.eccentricity, centroid=params.centroid,
        split_merged=params.split_merged)
    images = seg.images
    dark = bool(images.attrs.get("dark", True))
    info["n_images"] = len(images)
    info["t_segment_s"] = time.perf_counter() - t0
    images = images.reset_index(drop=True)
    images["deblended"] = False
    lens = ThinLens(params.focal_length_mm, params.magnification)
    z_planes = np.linspace(z_lo, z_hi, params.cluster_planes)
    alphas = np.asarray(lens.alpha_from_z(z_planes), dtype=float)
    if not (np.all(np.isfinite(alphas)) and np.all(alphas > 0)):
        raise PlenoptrackError("the depth range includes planes with no real image")
    if len(np.unique(alphas)) != len(alphas):
        alphas = np.unique(alphas)
    st = _State(images, n_v)
    ctx = _Context(model=model, params=params, alphas=alphas,
                   aperture=params.focal_length_mm / params.f_number, res=cam.resolution(),
                   add_radius=params.add_radius_px * views.step_mm, uv_views=uv_views,
                   step_mm=views.step_mm, z_lo=z_lo, z_hi=z_hi, n_v=n_v)
    _rounds(st, ctx, info)
    if params.deblend and len(st.members):
        td = time.perf_counter()
        n_new = _deblend(st, seg, views, ctx, info)
        info["n_deblended_images"] = n_new
        info["t_deblend_s"] = time.perf_counter() - td
        if n_new:
            _rounds(st, ctx, info, min_deblended=0.5)
    else:
        info["n_deblended_images"] = 0
        info["t_deblend_s"] = 0.0
    info["n_inconsistent_removed"] = _drop_inconsistent(st, ctx)
    res = ctx.res
    # virtual particles of merged images first: a duplicate pair may be one of them and
    # the particle it hides
    mag = params.magnification
    info["n_merged_ghosts_removed"] = _drop_merged_ghosts(st, ctx, mag)
    info["n_duplicates_removed"] = _drop_duplicates(st, ctx, mag)
    if info["n_duplicates_removed"]:  # the survivor may take its double's images
        _attach_free(st, ctx, info)
    images, members, owner, tri = st.images, st.members, st.owner, st.tri
    keep = np.flatnonzero((members >= 0).any(axis=1)) if len(members) else np.zeros(0, int)
    ts = time.perf_counter()
    particles, img_table = _tables(images, members, owner, keep, tri, model, views, res,
                                   n_v, z_lo, z_hi, dark, params)
    info["t_shape_s"] = time.perf_counter() - ts
    info["t_total_s"] = time.perf_counter() - t0
    info["n_particles"] = len(particles)
    info["n_unassigned"] = (int(((img_table.particle < 0) & ~img_table.superseded).sum())
                            if len(img_table) else 0)
    if info["n_images"] and info["n_unassigned"] > 0.1 * info["n_images"]:
        msg = (f"{info['n_unassigned']} of {info['n_images']} particle images were assigned "
               f"to no particle ({info['n_particles']} particles found): particles may lie "
               f"outside the depth limits {z_lo:g} .. {z_hi:g} mm, or the field be too "
               f"dense or the images too irregular to cluster reliably")
        info.setdefault("warnings", []).append(msg)
        warnings.warn(msg, stacklevel=2)
    return LocateResult(particles, img_table, info)


@dataclass
class _State:
    """Working state of one frame: the image pool and the particles made from it.

    ``owner[i]``: particle of image ``i`` (-1 free, -2 retired: a region replaced by
    its deblended pieces); ``members[p, view]``: image of particle ``p`` in that view
    (-1 none)."""

    images: pd.DataFrame
    n_v: int
    owner: np.ndarray = field(init=False)
    members: np.ndarray = field(init=False)
    view_of: np.ndarray = field(init=False)
    st: np.ndarray = field(init=False)
    tri: _Tri | None = None

    def __post_init__(self) -> None:
        self.owner = np.full(len(self.images), -1, dtype=np.int64)
        self.members = np.zeros((0, self.n_v), dtype=np.int64)
        self._index()

    def _index(self) -> None:
        self.view_of = self.images["view"].to_numpy(np.int64)
        self.st = self.images[["s_mm", "t_mm"]].to_numpy(float).reshape(-1, 2)

    def dissolve(self, rows: np.ndarray, retire: bool = False) -> None:
        """Dissolve particles ``rows``: their images become free (``retire``: retired,
        as measurements of no single particle)."""
        m = self.members[rows]
        self.owner[m[m >= 0]] = -2 if retire else -1
        self.members[rows] = -1

    def extend(self, new: pd.DataFrame) -> None:
        """Append images (free)."""
        self.images = pd.concat([self.images, new[self.images.columns]], ignore_index=True)
        self.owner = np.concatenate([self.owner, np.full(len(new), -1, np.int64)])
        self._index()


@dataclass
class _Context:
    """What the rounds of one frame share (model, parameters, derived constants)."""

    model: LightFieldModel
    params: LocateParams
    alphas: np.ndarray
    aperture: float
    res: Any
    add_radius: float
    uv_views: np.ndarray
    step_mm: float
    z_lo: float
    z_hi: float
    n_v: int


def _rounds(st: _State, ctx: _Context, info: dict, min_deblended: float = 0.0) -> None:
    """Steps 3a-3d of :func:`locate_views` until no particle is added (``max_rounds``).

    ``min_deblended``: least fraction of a new particle's images that must be deblended
    disc centres (the rounds after deblending: what the other free images could form
    the first rounds have found already; later clusters of them alone are fragments)."""
    params, n_v = ctx.params, ctx.n_v
    for _round in range(params.max_rounds):
        free = np.flatnonzero(st.owner == -1)
        if len(free) < params.min_views:
            break
        tc = time.perf_counter()
        with warnings.catch_warnings(record=True) as caught:
            warnings.simplefilter("always")
            cr = cluster_particle_images(st.images.iloc[free], alphas=ctx.alphas,
                                         aperture_mm=ctx.aperture, min_views=params.min_views,
                                         restrict_shape=params.restrict_shape,
                                         seed=params.seed + len(info.get("rounds", [])),
                                         fit_tol=0.1 if params.centroid == "weighted" else 0.2,
                                         fit_floor_mm=0.5 * ctx.step_mm)
        info.setdefault("cluster_warnings", []).extend(str(w.message) for w in caught)
        info["t_cluster_s"] = info.get("t_cluster_s", 0.0) + time.perf_counter() - tc
        info.setdefault("rounds", []).append(
            {"k_initial": cr.k_initial, "k_final": cr.k_final, "n_particles": cr.n_particles,
             "n_unassigned": cr.n_unassigned, "n_free": len(free),
             "t_cluster_s": time.perf_counter() - tc})
        if cr.n_particles == 0:
            break
        new = np.full((cr.n_particles, n_v), -1, dtype=np.int64)
        lab = cr.labels
        ok = lab >= 0
        new[lab[ok], st.view_of[free[ok]]] = free[ok]
        start = len(st.members)
        st.members = np.vstack([st.members, new])
        st.owner[free[ok]] = start + lab[ok]
        # triangulate the new particles (Table 14); rejected images are released
        tt = time.perf_counter()
        st.tri = _triangulate(ctx.model, st.members, st.st, ctx.uv_views, st.owner,
                              params.min_views, st.tri, rows=np.arange(start, len(st.members)))
        info["t_triangulate_s"] = info.get("t_triangulate_s", 0.0) + time.perf_counter() - tt
        # add missing particle images (Table 15), repeated while images are added
        ta = time.perf_counter()
        _attach_free(st, ctx, info)
        info["t_add_s"] = info.get("t_add_s", 0.0) + time.perf_counter() - ta
        if min_deblended > 0:
            deb = st.images["deblended"].to_numpy(bool)
            rows = np.arange(start, len(st.members))
            m = st.members[rows]
            n_img = (m >= 0).sum(axis=1)
            frac = np.where(m >= 0, deb[np.maximum(m, 0)], False).sum(axis=1) / np.maximum(
                n_img, 1)
            st.dissolve(rows[(n_img > 0) & (frac < min_deblended)])
        # particles too weakly seen or outside the limits release their images
        _drop(st, ctx)


def _deblend(st: _State, seg, views: Views, ctx: _Context, info: dict) -> int:
    """Re-measure the regions that are not disc-like as unions of discs
    (:mod:`plenoptrack.locate.deblend`). The images of regions that split are retired
    (taken from their particles, which are re-triangulated); the pieces join the pool
    and are first offered to the particles already located (Table 15), the rest go to
    the next rounds of clustering. Returns the number of pieces."""
    params = ctx.params
    r_hi_px = params.radii_mm[1] / seg.mm_per_px
    t0 = time.perf_counter()
    units = region_units(seg)
    cand = deblend_candidates(seg, max_area_px=3 * np.pi * r_hi_px ** 2, units=units)
    new = deblend_regions(seg, views, cand, radii_mm=params.radii_mm, units=units)
    info["t_deblend_fit_s"] = time.perf_counter() - t0
    info["n_deblend_candidates"] = len(cand)
    if not len(new):
        return 0
    parent = units["parent"]
    split = np.flatnonzero(np.isin(parent[st.images["region"].to_numpy(np.int64) - 1],
                                   new["region"].to_numpy()))
    had = st.owner[split]
    touched = np.unique(had[had >= 0])
    held = split[had >= 0]
    st.members[st.owner[held], st.view_of[held]] = -1
    st.owner[split] = -2
    st.extend(new)
    if len(touched):
        st.tri = _triangulate(ctx.model, st.members, st.st, ctx.uv_views, st.owner,
                              params.min_views, st.tri, rows=touched)
    _attach_free(st, ctx, info)
    _drop(st, ctx)
    return len(new)


def _attach_free(st: _State, ctx: _Context, info: dict) -> None:
    """Table 15 on the particles located so far: free images near their predicted
    positions in views they lack are added and the particles re-triangulated, repeated
    while images are added."""
    for _ in range(5):
        added, st.members, st.owner = _add_missing(
            ctx.model, st.members, st.owner, st.tri, st.view_of, st.st, ctx.uv_views,
            ctx.add_radius, ctx.res, ctx.z_lo, ctx.z_hi, ctx.n_v)
        if not len(added):
            break
        info["n_images_added"] = (info.get("n_images_added", 0)
                                  + int(sum(len(a) for a in added.values())))
        st.tri = _triangulate(ctx.model, st.members, st.st, ctx.uv_views, st.owner,
                              ctx.params.min_views, st.tri,
                              rows=np.array(sorted(added), dtype=np.int64))


@dataclass
class _Tri:
    xyz: np.ndarray
    cov: np.ndarray
    rms: np.ndarray
    d_mm: np.ndarray  # mean |calculated - measured| of the used views
    n_used: np.ndarray
    added: np.ndarray


def _triangulate(model, members, st_img, uv_views, owner, min_views, tri, rows):
    """(Re-)triangulate particles ``rows``; release the images the rejection drops."""
    p_all, n_v = members.shape
    if tri is None or len(tri.xyz) < p_all:
        old = tri
        tri = _Tri(np.full((p_all, 3), np.nan), np.full((p_all, 3, 3), np.nan),
                   np.full(p_all, np.nan), np.full(p_all, np.nan), np.zeros(p_all, np.int64),
                   np.zeros(p_all, np.int64))
        if old is not None:
            n = len(old.xyz)
            tri.xyz[:n], tri.cov[:n], tri.rms[:n] = old.xyz, old.cov, old.rms
            tri.d_mm[:n], tri.n_used[:n], tri.added[:n] = old.d_mm, old.n_used, old.added
    rows = np.asarray(rows, dtype=np.int64)
    rows = rows[(members[rows] >= 0).sum(axis=1) >= 2]
    if not len(rows):
        return tri
    m = members[rows]
    mask = m >= 0
    st = np.where(mask[..., None], st_img[np.maximum(m, 0)], np.nan)
    uv = np.broadcast_to(uv_views, (len(rows), n_v, 2)).copy()
    # a particle triangulated before (it gained or lost a few images) starts from where
    # it was; a new one from the model's depth search
    x0 = tri.xyz[rows].copy()
    cold = ~np.isfinite(x0).all(axis=1)
    if cold.any():
        x0[cold] = model.initial_guess(uv[cold], st[cold], mask[cold])
    b = model.triangulate_many(uv, st, mask, x0=x0, min_views=min(min_views, 3))
    dropped = mask & ~b.used
    rel = m[dropped]
    owner[rel] = -1
    members[rows] = np.where(b.used, m, -1)
    tri.xyz[rows], tri.cov[rows], tri.rms[rows] = b.xyz, b.cov, b.rms
    norm = np.hypot(b.residuals[..., 0], b.residuals[..., 1])
    tri.d_mm[rows] = np.nanmean(np.where(b.used, norm, np.nan), axis=1)
    tri.n_used[rows] = b.used.sum(axis=1)
    return tri


def _add_missing(model, members, owner, tri, view_of, st_img, uv_views, radius, res, z_lo,
                 z_hi, n_v):
    """Table 15: add unassigned images near the predicted (s, t) of missing views (to the
    particle nearest to them there; the more confident one first)."""
    p_all = len(members)
    free = np.flatnonzero(owner == -1)
    added: dict[int, list[int]] = {}
    if not len(free) or not p_all:
        return added, members, owner
    live = np.flatnonzero(np.isfinite(tri.xyz[:, 0]) & ((members >= 0).sum(axis=1) > 0))
    if not len(live):
        return added, members, owner
    depth = max(z_hi - z_lo, 1e-9)
    conf = confidence(tri.n_used[live], n_v, tri.d_mm[live], tri.xyz[live, 2], depth,
                      res.dz_mm)
    order = live[np.argsort(-np.nan_to_num(conf, nan=-1.0))]
    missing = members[order] < 0  # (L, n_v)
    li, vi = np.nonzero(missing)
    if not len(li):
        return added, members, owner
    pred = model.project(tri.xyz[order[li]], uv_views[vi])
    lim = np.maximum(radius, 6 * np.nan_to_num(tri.rms[order[li]], nan=0.0))
    # per view, all predictions at once. An image is added to a particle only when no
    # other particle is nearer to it in that view (by its prediction there, or by the
    # image it holds there): otherwise it is the other's image, or the merged image of
    # both, and measures neither (a particle's reach grows with its RMS, and merged
    # images taken so pull it further off)
    for v in np.unique(vi):
        fv = free[view_of[free] == v]
        if not len(fv):
            continue
        sel = np.flatnonzero(vi == v)
        d, k = cKDTree(st_img[fv]).query(pred[sel], k=1)
        hit = d <= lim[sel]
        if not hit.any():
            continue
        held = np.flatnonzero(members[:, v] >= 0)
        pos = np.concatenate([pred[sel], st_img[members[held, v]]])
        who = np.concatenate([order[li[sel]], held])
        near_d, near_k = cKDTree(pos).query(st_img[fv[k[hit]]], k=1)
        for n, kk, dn, nd, nk in zip(sel[hit], k[hit], d[hit], near_d, near_k, strict=True):
            p = int(order[li[n]])
            if who[nk] != p and nd < dn:
                continue
            img = int(fv[kk])
            if owner[img] != -1:  # taken by a more confident particle
                continue
            members[p, v] = img
            owner[img] = p
            added.setdefault(p, []).append(img)
    for p, imgs in added.items():
        tri.added[p] += len(imgs)
    return added, members, owner


def _live_predictions(st: _State, ctx: _Context, magnification: float):
    """Particles with a position and images, their predicted image centres in every view
    ``(L, n_views, 2)`` (microlens plane, mm) and their median image radius there (mm)."""
    live = np.flatnonzero((st.members >= 0).any(axis=1) & np.isfinite(st.tri.xyz[:, 0]))
    rad = st.images["radius_mm"].to_numpy(float) * abs(magnification)
    m = st.members[live]
    r_p = np.nanmedian(np.where(m >= 0, rad[np.maximum(m, 0)], np.nan), axis=1)
    pred = ctx.model.project(np.repeat(st.tri.xyz[live], ctx.n_v, axis=0),
                             np.tile(ctx.uv_views, (len(live), 1))
                             ).reshape(len(live), ctx.n_v, 2)
    return live, pred, r_p, rad


def _drop_merged_ghosts(st: _State, ctx: _Context, magnification: float,
                        fraction: float = 0.8, dup_fraction: float = 0.35) -> int:
    """Remove particles made of merged images of other particles.

    Where the images of two particles touch in a view they form one region whose centroid
    lies between them; in the views where this happens for both, the merged centroids are
    mutually consistent and can be triangulated as a third, "virtual" particle. Such a
    particle is recognised by its images: (nearly) every one of them lies within the
    predicted image of some other, more confident particle (distance below the sum of the
    two image radii), whereas a real particle, even one partly occluded, keeps clean views
    of its own. A deblended image (a disc centre, :mod:`plenoptrack.locate.deblend`) is a
    measurement of its own particle, and counts as overlapped only when it lies within
    ``dup_fraction`` of its radius of the other particle's predicted centre in a view where
    that particle holds an image too (a piece of that particle's image, measured twice).
    Particles with more than ``fraction`` of their images overlapped so are dissolved
    (their images become unassigned). Returns the number removed.
    """
    if st.tri is None:
        return 0
    live, pred, r_p, rad = _live_predictions(st, ctx, magnification)
    if len(live) < 2:
        return 0
    tri = st.tri
    st_img = st.st
    deblended = st.images["deblended"].to_numpy(bool)
    conf = confidence(tri.n_used[live], ctx.n_v, tri.d_mm[live], tri.xyz[live, 2],
                      max(ctx.z_hi - ctx.z_lo, 1e-9), ctx.res.dz_mm)
    # only particles whose predicted images come near a's images can overlap them: with
    # c the mean predicted centre, s the largest distance of a prediction from it and e
    # the largest distance of one of a's images from its own prediction, a's image in a
    # view is at least |c_a - c_b| - s_a - s_b - e_a from b's prediction there
    m = st.members[live]
    mine = np.where(m >= 0, st_img[np.maximum(m, 0)].transpose(2, 0, 1), np.nan)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", RuntimeWarning)  # all-NaN rows
        centre = np.nanmean(pred, axis=1)
        spread = np.nanmax(np.hypot(*(pred - centre[:, None, :]).transpose(2, 0, 1)), axis=1)
        err = np.nanmax(np.hypot(*(mine - pred.transpose(2, 0, 1))), axis=1)
        r_own = np.nanmax(np.where(m >= 0, rad[np.maximum(m, 0)], np.nan), axis=1)
    usable = np.isfinite(centre).all(axis=1) & np.isfinite(spread)
    centre = np.where(usable[:, None], centre, 0.0)
    reach = (np.nan_to_num(spread) + np.nanmax(spread[usable], initial=0.0) + np.nan_to_num(err)
             + np.nanmax(r_p[usable], initial=0.0) + np.nan_to_num(r_own))
    tree = cKDTree(centre[usable])
    u_idx = np.flatnonzero(usable)
    conf = np.nan_to_num(conf, nan=-1.0)
    removed = 0
    order = np.argsort(conf)  # least confident first
    alive = np.ones(len(live), dtype=bool)
    for a in order:
        imgs = st.members[live[a]]
        have = np.flatnonzero(imgs >= 0)
        if not len(have):
            continue
        near_a = (u_idx[tree.query_ball_point(centre[a], reach[a] * (1 + 1e-9) + 1e-12)]
                  if usable[a] else np.arange(len(live)))
        near_a = near_a[alive[near_a] & (near_a != a) & (conf[near_a] > conf[a])]
        others = np.sort(near_a)
        if not len(others):
            continue
        d = np.hypot(*(st_img[imgs[have]][None, :, :] - pred[others][:, have, :]
                       ).transpose(2, 0, 1))
        r_img = rad[imgs[have]][None, :]
        # a merged centroid lies within the other particle's image; a deblended disc
        # centre is a measurement of its own unless it coincides with the other's centre
        # ... and where the other particle holds an image of that view too (else the
        # disc is the only measurement there, not a second one)
        seen = st.members[live[others]][:, have] >= 0
        near = np.where(deblended[imgs[have]][None, :], (d < dup_fraction * r_img) & seen,
                        d < r_p[others][:, None] + r_img)
        if near.any(axis=0).mean() > fraction:
            st.dissolve(live[a:a + 1])
            alive[a] = False
            removed += 1
    return removed


def _drop_duplicates(st: _State, ctx: _Context, magnification: float,
                     fraction: float = 0.35, floor_px: float = 0.75,
                     rms_factor: float = 1.5) -> int:
    """Dissolve particles that are another particle measured twice.

    Two particles whose predicted images nearly coincide (the median over the views of
    the distance between their centres below ``fraction`` of the smaller image radius,
    or below ``floor_px`` view pixels) are not two physical particles: the far one would
    be hidden behind the near one in every view, and nothing could have measured it.
    Such pairs arise when a particle's images are split between two clusters (noisy
    centroids) or when deblended pieces of one particle's images form a second cluster.
    The one seen in fewer views (then: the larger reprojection RMS) is dissolved, unless
    one reprojects more than ``rms_factor`` times worse than the other: that one is not
    one point but a mixture (the centres of discs fitted over two particles near one line
    of sight, at an intermediate depth, typically seen in more views than either true
    particle); it is dissolved and its images are retired, not offered to the survivor.
    Returns the number dissolved."""
    if st.tri is None:
        return 0
    live, pred, r_p, _ = _live_predictions(st, ctx, magnification)
    if len(live) < 2:
        return 0
    centre = np.nanmean(pred, axis=1)
    pairs = cKDTree(centre).query_pairs(2.0 * float(np.nanmax(r_p)))
    n_views = (st.members[live] >= 0).sum(axis=1)
    rms = st.tri.rms[live]
    gone = np.zeros(len(live), dtype=bool)
    for a, b in sorted(pairs):
        if gone[a] or gone[b]:
            continue
        d = np.nanmedian(np.hypot(*(pred[a] - pred[b]).T))
        if not d < max(fraction * min(r_p[a], r_p[b]), floor_px * ctx.step_mm):
            continue
        mixed = max(rms[a], rms[b]) > rms_factor * min(rms[a], rms[b])
        if mixed:
            weak = a if rms[a] > rms[b] else b
        else:
            weak = b if (n_views[a], -rms[a]) >= (n_views[b], -rms[b]) else a
        gone[weak] = True
        # the images of the one that is not one point are merged images of two
        # particles (discs fitted over both): retired, not offered to the survivor
        st.dissolve(live[weak:weak + 1], retire=mixed)
    return int(gone.sum())


def _drop_inconsistent(st: _State, ctx: _Context, factor: float = 6.0,
                       floor_px: float = 0.25) -> int:
    """Dissolve particles whose images are not those of one point: a reprojection RMS
    above ``factor`` times the frame's median RMS (and above ``floor_px`` view pixels).

    The rejection of Table 14 is relative to a particle's own residual scale, so a set of
    images that are uniformly inconsistent (pieces of different particles combined) is
    not caught by it. On the dense simulated fields of ``benchmarks/bench_locate.py`` the
    RMS of true particles is at most 3.1 times the median, that of such mixtures 4-15
    times; mixtures that share images with true particles are also removed by the test
    for particles measured twice (:func:`_drop_duplicates`), and with it the dense
    benchmark's results are the same for factors 4, 6 and 8. On an 800 x 600 rig a pair
    of true particles that overlap in every view, near the field's edge, reprojected at
    4-4.5 times the median (deblended discs of partial images): 6 keeps them.
    Returns the number dissolved."""
    if st.tri is None:
        return 0
    live = np.flatnonzero((st.members >= 0).any(axis=1) & np.isfinite(st.tri.rms))
    if len(live) < 3:
        return 0
    limit = max(factor * float(np.median(st.tri.rms[live])), floor_px * ctx.step_mm)
    bad = live[st.tri.rms[live] > limit]
    st.dissolve(bad)
    return len(bad)


def _drop(st: _State, ctx: _Context) -> np.ndarray:
    """Dissolve particles seen in fewer than ``min_views`` views or outside the depth
    limits; their images become unassigned. Returns the dissolved rows."""
    n = (st.members >= 0).sum(axis=1)
    z = st.tri.xyz[:, 2] if st.tri is not None else np.full(len(st.members), np.nan)
    span = ctx.z_hi - ctx.z_lo
    out = (n > 0) & ((n < ctx.params.min_views) | ~np.isfinite(z)
                     | (z < ctx.z_lo - 0.02 * span) | (z > ctx.z_hi + 0.02 * span))
    rows = np.flatnonzero(out)
    st.dissolve(rows)
    return rows


def _tables(images, members, owner, keep, tri, model, views, res, n_v, z_lo, z_hi, dark,
            params):
    """The particles table (with in-plane shape) and the per-image table."""
    p = len(keep)
    img = images.copy()
    new_id = np.full(len(members) + 1, -1, dtype=np.int64)
    new_id[keep] = np.arange(p)
    img["particle"] = new_id[np.maximum(owner, -1)] if len(img) else np.zeros(0, np.int64)
    img["used"] = img["particle"] >= 0
    img["superseded"] = owner == -2 if len(img) else np.zeros(0, bool)
    if p == 0:
        particles = pd.DataFrame({c: pd.Series(dtype=float) for c in PARTICLE_COLUMNS})
        particles["n_views"] = particles["n_views"].astype(np.int64)
        particles["n_images_added"] = particles["n_images_added"].astype(np.int64)
        img["res_s_mm"] = np.nan
        img["res_t_mm"] = np.nan
        return particles, img
    xyz = tri.xyz[keep]
    m = members[keep]
    used = m >= 0
    sig = np.sqrt(np.clip(np.diagonal(tri.cov[keep], axis1=1, axis2=2), 0, None))
    # patch half-size from the largest bounding box of the particle's images (object mm)
    bb = np.maximum(images.bbox_r1 - images.bbox_r0, images.bbox_c1 - images.bbox_c0)
    bb = bb.to_numpy(float)
    largest = np.nanmax(np.where(used, bb[np.maximum(m, 0)], np.nan), axis=1)
    mag = abs(params.magnification)
    size_mm = 0.5 * largest * views.step_mm / mag * 1.6 + 2 * views.step_mm / mag
    shapes = measure_shapes(views, model, xyz, used, size_mm=size_mm, dark=dark,
                            method=params.size_method)
    depth = max(z_hi - z_lo, 1e-9)
    conf = confidence(tri.n_used[keep], n_v, tri.d_mm[keep], xyz[:, 2], depth, res.dz_mm)
    particles = pd.DataFrame({
        "x_mm": xyz[:, 0], "y_mm": xyz[:, 1], "z_mm": xyz[:, 2],
        **{c: shapes[c].to_numpy() for c in SHAPE_COLUMNS},
        "confidence": conf, "n_views": used.sum(axis=1).astype(np.int64),
        "rms_mm": tri.rms[keep], "sigma_x_mm": sig[:, 0], "sigma_y_mm": sig[:, 1],
        "sigma_z_mm": sig[:, 2], "n_images_added": tri.added[keep].astype(np.int64),
    })[PARTICLE_COLUMNS]
    # residuals of each assigned image
    pid = img["particle"].to_numpy()
    rs = np.full((len(img), 2), np.nan)
    a = pid >= 0
    if a.any():
        calc = model.project(xyz[pid[a]], views.uv_mm[img["view"].to_numpy()[a]])
        rs[a] = calc - img.loc[a, ["s_mm", "t_mm"]].to_numpy(float)
    img["res_s_mm"], img["res_t_mm"] = rs[:, 0], rs[:, 1]
    return particles, img
