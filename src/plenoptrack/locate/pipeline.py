"""Depth from perspective: ``processImage`` of Hall (2019) (Chapter V, App. C Tables 9-15).

One raw frame -> a particles table, in the order of Hall (2019):

1. perspective views within the aperture (``samples1d``), optionally normalised by a
   background (flat-field) image decoded the same way (:func:`frame_views`);
2. particle images in every view (:func:`plenoptrack.locate.segment.segment_views`,
   Table 12): local-mean subtraction, Otsu, regions, radius/eccentricity limits,
   sub-pixel centroids ``(u, v, s_m, t_m)``;
3. while unassigned images remain and particles are being added:

   a. shifted-plane k-means clustering of the unassigned images
      (:func:`plenoptrack.locate.cluster.cluster_particle_images`, Table 13);
   b. triangulation of each new particle through the volumetric calibration with
      rejection of discrepant views (:func:`plenoptrack.locate.triangulate.triangulate`,
      Table 14); rejected images go back to the unassigned pool;
   c. confidence (Eq. 16, :func:`confidence`);
   d. adding missing images (Table 15, :func:`plenoptrack.locate.triangulate.attach_free`):
      for every particle not seen in all views, from the highest confidence down, the
      unassigned image of a missing view nearest the particle's predicted ``(s, t)``
      there is added when it lies within the allowable radius; the particle is
      re-triangulated; repeated while images are added;
   e. particles seen in too few views or outside the depth limits are dissolved
      (:func:`plenoptrack.locate.filters.drop_weak`);

4. (``deblend``) merged regions re-measured as unions of discs, and step 3 again; then
   step 3 once more on what is left, with more k-means centres (:data:`LEFTOVER_K_FACTOR`);
   particles that are two spheres merged in every view are replaced by the two
   (:mod:`plenoptrack.locate.pairs`);
5. the rejection rules (:mod:`plenoptrack.locate.filters`): inconsistent particles,
   virtual particles of merged images, particles measured twice, images touching another
   particle's (the particles that lose images there are tested for consistency again);
6. in-plane size and shape from a small calibrated refocused patch using only the views
   where the particle was found (:func:`plenoptrack.locate.shape.measure_shapes`).

The working state (which image belongs to which particle) is a
:class:`~plenoptrack.locate.pool.ParticlePool`.

Coordinates: particle positions in the calibration's target frame (X with image columns,
Y with image rows, Z away from the camera; mm). The nominal focal plane is taken as
``Z = 0`` (the manifest convention) for the confidence's depth normalisation.

References
----------
.. [1] E. M. Hall, Development and uncertainty characterization of 3D particle location
   from refocused and perspective shifted plenoptic images, PhD dissertation, Auburn
   University, 2019.
"""

from __future__ import annotations

import math
import time
import warnings
from dataclasses import asdict, dataclass, field
from typing import Any

import numpy as np
import pandas as pd

from plenoptrack.calibration import CalibrationFile, LightFieldModel
from plenoptrack.calibration.file import model_of
from plenoptrack.camera import Camera, ThinLens, choose_camera
from plenoptrack.defaults import DEFAULT_SAMPLES1D
from plenoptrack.errors import ParameterError
from plenoptrack.lightfield import Views, decode, perspective_views
from plenoptrack.lightfield.decode import WhiteField
from plenoptrack.locate import filters
from plenoptrack.locate.cluster import K_FACTOR, cluster_particle_images
from plenoptrack.locate.deblend import (
    RegionUnits,
    deblend_candidates,
    deblend_regions,
    region_units,
)
from plenoptrack.locate.pairs import split_pairs
from plenoptrack.locate.params import LocateParams
from plenoptrack.locate.pool import Owner, ParticlePool
from plenoptrack.locate.segment import Segmentation, segment_views
from plenoptrack.locate.shape import SHAPE_COLUMNS, measure_shapes
from plenoptrack.locate.triangulate import (
    AddRule,
    FrameGeometry,
    attach_free,
    confidence,
    inconsistency_limit,
    triangulate,
)
from plenoptrack.mla.grid import MicrolensGrid

# LocateParams and confidence are defined in params / triangulate and re-exported here
__all__ = ["PARTICLE_COLUMNS", "ClusterRound", "LocateInfo", "LocateParams", "LocateResult",
           "confidence", "frame_views", "locate", "locate_views"]

#: ``k_factor`` of the clustering (:func:`~plenoptrack.locate.cluster.
#: cluster_particle_images`) in the rounds that follow the rounds after deblending, once
#: those have converged. What is left free then is mostly left-overs (fragments, merged
#: images of located particles) spread over the field, and with the default factor
#: (:data:`~plenoptrack.locate.cluster.K_FACTOR`, 2) the k-means cell of a tight cluster
#: of deblended discs takes in more of them than the trimming allows: spheres whose disc
#: centres lay within a view pixel of the truth in 30-45 views were never clustered.
#: ``benchmarks/bench_locate_scaling.py``: yield in the field 0.972 -> 0.976 on
#: ``hex6600_n500_z13``, 0.980 -> 0.988 on ``rect6600_n500_z13``, sigma z unchanged.
#: Using it in every round after the first also split the images of a pair on one line
#: of sight into worse particles
#: (``tests/test_locate.py::test_pair_on_one_line_of_sight_next_to_a_third``).
LEFTOVER_K_FACTOR = 4.0

#: columns of the particles table, in order
PARTICLE_COLUMNS = [
    "x_mm", "y_mm", "z_mm", "diameter_mm", "area_mm2", "major_mm", "minor_mm",
    "eccentricity", "orientation_deg", "confidence", "n_views", "rms_mm",
    "sigma_x_mm", "sigma_y_mm", "sigma_z_mm", "n_images_added",
]


@dataclass
class ClusterRound:
    """One clustering pass (step 3a) of :func:`locate_views`.

    Attributes
    ----------
    k_initial, k_final : int
        Clusters k-means started from and ended with.
    n_particles : int
        Particles the pass found.
    n_unassigned : int
        Free images it left unclustered.
    n_free : int
        Free images it clustered.
    t_cluster_s : float
        Its time, s.
    """

    k_initial: int
    k_final: int
    n_particles: int
    n_unassigned: int
    n_free: int
    t_cluster_s: float


@dataclass
class LocateInfo:
    """How the particles of one frame were found: optics, counts and timings.

    Attributes
    ----------
    focal_length_mm, f_number, magnification : float
        The optics used (main-lens focal length, mm; f-number; nominal magnification).
    n_images : int
        Particle images found in all views (before deblending).
    n_particles : int
        Rows of the particles table.
    n_unassigned : int
        Images assigned to no particle (retired images aside).
    n_images_added : int
        Images added to particles after their clustering (Table 15).
    n_deblend_candidates : int
        Regions re-measured as unions of discs.
    n_deblended_images : int
        Disc centres these gave.
    n_pairs_split : int
        Particles that were two spheres merged in every view, replaced by the two
        (:mod:`plenoptrack.locate.pairs`).
    n_inconsistent_removed, n_merged_ghosts_removed, n_duplicates_removed : int
        Particles dissolved by :func:`~plenoptrack.locate.filters.drop_inconsistent`,
        :func:`~plenoptrack.locate.filters.drop_merged_ghosts` and
        :func:`~plenoptrack.locate.filters.drop_duplicates`.
    n_overlap_released : int
        Particles triangulated again without their images that touch another particle's
        (:func:`~plenoptrack.locate.filters.release_overlapped`).
    rounds : list of ClusterRound
        The clustering passes, in order.
    cluster_warnings : list of str
        Warnings of the clustering.
    warnings : list of str
        Warnings of the frame (also issued as :class:`UserWarning`).
    t_segment_s, t_cluster_s, t_triangulate_s, t_add_s : float
        Time of segmentation, clustering, triangulation and adding images, s.
    t_deblend_s, t_deblend_fit_s, t_shape_s, t_total_s : float
        Time of deblending (re-measuring the merged regions and offering their discs to
        the particles located, not the rounds after; and of it, fitting the discs),
        in-plane shape, and all of :func:`locate_views`, s.
    t_pairs_s : float
        Time of the splitting of pairs (:mod:`plenoptrack.locate.pairs`), s.
    """

    focal_length_mm: float = math.nan
    f_number: float = math.nan
    magnification: float = math.nan
    n_images: int = 0
    n_particles: int = 0
    n_unassigned: int = 0
    n_images_added: int = 0
    n_deblend_candidates: int = 0
    n_deblended_images: int = 0
    n_pairs_split: int = 0
    n_inconsistent_removed: int = 0
    n_merged_ghosts_removed: int = 0
    n_duplicates_removed: int = 0
    n_overlap_released: int = 0
    rounds: list[ClusterRound] = field(default_factory=list)
    cluster_warnings: list[str] = field(default_factory=list)
    warnings: list[str] = field(default_factory=list)
    t_segment_s: float = 0.0
    t_cluster_s: float = 0.0
    t_triangulate_s: float = 0.0
    t_add_s: float = 0.0
    t_deblend_s: float = 0.0
    t_deblend_fit_s: float = 0.0
    t_pairs_s: float = 0.0
    t_shape_s: float = 0.0
    t_total_s: float = 0.0

    @property
    def optics(self) -> dict[str, float]:
        """``focal_length_mm``, ``f_number`` and ``magnification`` as a dict."""
        return {"focal_length_mm": self.focal_length_mm, "f_number": self.f_number,
                "magnification": self.magnification}

    def to_dict(self) -> dict[str, Any]:
        """Every field as plain values (``rounds`` as dicts) plus ``optics`` (for JSON)."""
        return {**asdict(self), "optics": self.optics}

    def __getitem__(self, key: str) -> Any:
        """``info["n_particles"]``: the dict-style reading of earlier releases."""
        return self.to_dict()[key]


@dataclass
class LocateResult:
    """Particles of one frame and how they were found.

    Attributes
    ----------
    particles : DataFrame
        One row per particle, :data:`PARTICLE_COLUMNS` (target frame, mm).
    images : DataFrame
        Every particle image of every view
        (:func:`plenoptrack.locate.segment.segment_views` columns) plus ``particle`` (row
        of ``particles``, -1 unassigned), ``used`` (kept by the triangulation),
        ``res_s_mm, res_t_mm`` (calculated - measured, mm), ``deblended`` (a disc of a
        merged region, :mod:`plenoptrack.locate.deblend`; ``region`` is then the merged
        region's label), ``superseded`` (a merged region's own image, replaced by its
        discs, a disc of a particle dissolved as a mixture of two, or an image that
        touched another particle's and was taken from its particle: a measurement of no
        single particle).
    info : LocateInfo
        Optics, counts and timings.
    """

    particles: pd.DataFrame
    images: pd.DataFrame
    info: LocateInfo = field(default_factory=LocateInfo)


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
        that: the same result, less time per frame.
    dark : ndarray (H, W), optional
        Dark frame, subtracted from the frame (and from an undecoded background).
    params : LocateParams, optional
        Table 10 parameters (defaults as in Hall (2019), see :class:`LocateParams`;
        optics values left unset come from the camera).
    raw_path : str or PathLike, optional
        The frame's file, for messages.

    Returns
    -------
    LocateResult

    Raises
    ------
    PlenoptrackError
        Bad input; :class:`~plenoptrack.errors.ParameterError` (naming the parameter) for
        a parameter value that is impossible or that the calibration cannot satisfy.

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
    model = model_of(calibration)
    return locate_views(views, model, params=params)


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
    cam = views.require_camera()
    params = params.with_optics(cam)
    info = LocateInfo(focal_length_mm=params.focal_length_mm, f_number=params.f_number,
                      magnification=params.magnification)
    z_lo, z_hi = _depth_limits(model, params.z_lim_mm)
    seg = segment_views(
        views, threshold_window_px=params.threshold_window_px, radii_mm=params.radii_mm,
        eccentricity=params.eccentricity, centroid=params.centroid,
        split_merged=params.split_merged,
        dark=None if params.particles == "auto" else params.particles == "dark")
    images = seg.images
    dark = bool(images.attrs.get("dark", True))
    info.n_images = len(images)
    info.t_segment_s = time.perf_counter() - t0
    images = images.reset_index(drop=True)
    images["deblended"] = False
    lens = ThinLens(params.focal_length_mm, params.magnification)
    z_planes = np.linspace(z_lo, z_hi, params.cluster_planes)
    alphas = np.asarray(lens.alpha_from_z(z_planes), dtype=float)
    if not (np.all(np.isfinite(alphas)) and np.all(alphas > 0)):
        raise ParameterError("z_lim_mm", f"{z_lo:g} .. {z_hi:g} mm includes planes with no "
                             f"real image")
    if len(np.unique(alphas)) != len(alphas):
        alphas = np.unique(alphas)
    pool = ParticlePool(images, views.n_views)
    frame = FrameGeometry(model=model, uv_views=views.uv_mm, step_mm=views.step_mm,
                          pitch_mm=views.pitch_mm,
                          z_lo_mm=z_lo, z_hi_mm=z_hi, dz_mm=cam.resolution().dz_mm)
    setup = _Setup(params=params, frame=frame, alphas=alphas,
                   aperture_mm=params.focal_length_mm / params.f_number,
                   add=AddRule(radius_mm=params.add_radius_px * views.step_mm,
                               rms_factor=params.add_rms_factor,
                               inconsistent_factor=params.inconsistent_factor,
                               inconsistent_floor_mm=params.inconsistent_floor_pitch
                               * frame.pitch_mm))
    _rounds(pool, setup, info)
    if params.deblend and len(pool.members):
        td = time.perf_counter()
        units = region_units(seg)
        n_new = _deblend(pool, seg, units, views, setup, info)
        info.n_deblended_images = n_new
        info.t_deblend_s = time.perf_counter() - td
        if n_new:
            _rounds(pool, setup, info, min_deblended=params.min_deblended_fraction)
            # what the rounds leave is clustered again with more centres
            _rounds(pool, setup, info, min_deblended=params.min_deblended_fraction,
                    k_factor=LEFTOVER_K_FACTOR)
        tp = time.perf_counter()
        info.n_pairs_split = _split_pairs(pool, seg, units, views, setup, info)
        info.t_pairs_s = time.perf_counter() - tp
    _reject(pool, setup, info)
    keep = (np.flatnonzero((pool.members >= 0).any(axis=1)) if len(pool.members)
            else np.zeros(0, int))
    ts = time.perf_counter()
    particles, img_table = _tables(pool, keep, frame, views, dark, params)
    info.t_shape_s = time.perf_counter() - ts
    info.t_total_s = time.perf_counter() - t0
    info.n_particles = len(particles)
    info.n_unassigned = (int(((img_table.particle < 0) & ~img_table.superseded).sum())
                         if len(img_table) else 0)
    if info.n_images and info.n_unassigned > 0.1 * info.n_images:
        msg = (f"{info.n_unassigned} of {info.n_images} particle images were assigned "
               f"to no particle ({info.n_particles} particles found): particles may lie "
               f"outside the depth limits {z_lo:g} .. {z_hi:g} mm, or the field be too "
               f"dense or the images too irregular to cluster reliably")
        info.warnings.append(msg)
        warnings.warn(msg, stacklevel=2)
    return LocateResult(particles, img_table, info)


# --------------------------------------------------------------------------- the steps


@dataclass(frozen=True)
class _Setup:
    """What the steps of one frame share: parameters, geometry and derived constants."""

    params: LocateParams
    frame: FrameGeometry
    alphas: np.ndarray  # clustering planes (thin-lens alpha)
    aperture_mm: float  # main-lens aperture diameter
    add: AddRule


def _depth_limits(model: LightFieldModel, z_lim) -> tuple[float, float]:
    lo, hi = (float(q) for q in model.volume[2])
    if z_lim is None:
        return lo, hi
    tol = 1e-6 + 0.02 * (hi - lo)
    if z_lim[0] < lo - tol or z_lim[1] > hi + tol:
        raise ParameterError("z_lim_mm", f"{z_lim[0]:g} .. {z_lim[1]:g} mm reaches outside "
                             f"the calibrated depth range {lo:g} .. {hi:g} mm")
    return float(z_lim[0]), float(z_lim[1])


def _rounds(pool: ParticlePool, setup: _Setup, info: LocateInfo,
            min_deblended: float = 0.0, k_factor: float = K_FACTOR) -> None:
    """Steps 3a-3e of :func:`locate_views` until a round adds no particle that survives
    it (at most ``max_rounds``).

    ``min_deblended``: least fraction of a new particle's images that must be deblended
    disc centres (the rounds after deblending, :func:`~plenoptrack.locate.filters.
    drop_fragments`); ``k_factor``: the clustering's k-means centres per image of the
    fullest view."""
    params, frame = setup.params, setup.frame
    for _round in range(params.max_rounds):
        free = pool.free
        if len(free) < params.min_views:
            break
        tc = time.perf_counter()
        with warnings.catch_warnings(record=True) as caught:
            warnings.simplefilter("always")
            cr = cluster_particle_images(pool.images.iloc[free], alphas=setup.alphas,
                                         aperture_mm=setup.aperture_mm,
                                         min_views=params.min_views,
                                         restrict_shape=params.restrict_shape,
                                         seed=params.seed + len(info.rounds),
                                         k_factor=k_factor,
                                         fit_tol=0.1 if params.centroid == "weighted" else 0.2,
                                         fit_floor_mm=0.5 * frame.step_mm)
        info.cluster_warnings.extend(str(w.message) for w in caught)
        info.t_cluster_s += time.perf_counter() - tc
        info.rounds.append(ClusterRound(
            k_initial=cr.k_initial, k_final=cr.k_final, n_particles=cr.n_particles,
            n_unassigned=cr.n_unassigned, n_free=len(free),
            t_cluster_s=time.perf_counter() - tc))
        if cr.n_particles == 0:
            break
        rows = pool.add_particles(free, cr.labels, cr.n_particles)
        # triangulate the new particles (Table 14); rejected images are released
        tt = time.perf_counter()
        triangulate(pool, frame, rows, min_views=params.min_views)
        info.t_triangulate_s += time.perf_counter() - tt
        # add missing particle images (Table 15), repeated while images are added
        ta = time.perf_counter()
        info.n_images_added += attach_free(pool, frame, setup.add, min_views=params.min_views)
        info.t_add_s += time.perf_counter() - ta
        if min_deblended > 0:
            filters.drop_fragments(pool, rows, min_fraction=min_deblended)
        # particles too weakly seen or outside the limits release their images
        filters.drop_weak(pool, frame, min_views=params.min_views,
                          depth_margin=params.depth_margin)
        # converged when none of the round's particles survived it: the images of the
        # dissolved ones are free again, and clustered again they would only make the
        # same particles and lose them again
        if not (pool.members[rows] >= 0).any():
            break


def _deblend(pool: ParticlePool, seg: Segmentation, units: RegionUnits, views: Views,
             setup: _Setup, info: LocateInfo) -> int:
    """Step 4: re-measure the regions that are not disc-like as unions of discs
    (:mod:`plenoptrack.locate.deblend`). The images of regions that split are retired
    (taken from their particles, which are re-triangulated); the pieces join the pool
    and are first offered to the particles already located (Table 15), the rest go to
    the next rounds of clustering. Returns the number of pieces."""
    params, frame = setup.params, setup.frame
    r_hi_px = params.radii_mm[1] / seg.mm_per_px
    t0 = time.perf_counter()
    cand = deblend_candidates(seg, max_area_px=3 * np.pi * r_hi_px ** 2, units=units)
    new = deblend_regions(seg, views, cand, radii_mm=params.radii_mm, units=units)
    info.t_deblend_fit_s = time.perf_counter() - t0
    info.n_deblend_candidates = len(cand)
    if not len(new):
        return 0
    parent = units.parent
    split = np.flatnonzero(np.isin(parent[pool.images["region"].to_numpy(np.int64) - 1],
                                   new["region"].to_numpy()))
    touched = pool.retire(split)
    pool.extend(new)
    if len(touched):
        triangulate(pool, frame, touched, min_views=params.min_views)
    info.n_images_added += attach_free(pool, frame, setup.add, min_views=params.min_views)
    filters.drop_weak(pool, frame, min_views=params.min_views,
                      depth_margin=params.depth_margin)
    return len(new)


def _split_pairs(pool: ParticlePool, seg: Segmentation, units: RegionUnits, views: Views,
                 setup: _Setup, info: LocateInfo) -> int:
    """Step 4b: particles that are two spheres merged in every view are replaced by the
    two (:mod:`plenoptrack.locate.pairs`); the images of the views where they did not
    split are offered to both (Table 15). Returns the number of particles split."""
    params, frame = setup.params, setup.frame
    limit = inconsistency_limit(pool, factor=setup.add.inconsistent_factor,
                                floor_mm=setup.add.inconsistent_floor_mm)
    rows = split_pairs(pool, seg, views, frame, units=units, radii_mm=params.radii_mm,
                       min_views=params.min_views, limit_mm=limit)
    if not len(rows):
        return 0
    info.n_images_added += attach_free(pool, frame, setup.add, min_views=params.min_views)
    filters.drop_weak(pool, frame, min_views=params.min_views,
                      depth_margin=params.depth_margin)
    return len(rows) // 2


def _reject(pool: ParticlePool, setup: _Setup, info: LocateInfo) -> None:
    """Step 5: the rejection rules, in order."""
    params, frame = setup.params, setup.frame

    def drop_inconsistent() -> int:
        return filters.drop_inconsistent(pool, frame, factor=params.inconsistent_factor,
                                         floor_pitch=params.inconsistent_floor_pitch)

    info.n_inconsistent_removed = drop_inconsistent()
    # virtual particles of merged images first: a duplicate pair may be one of them and
    # the particle it hides
    info.n_merged_ghosts_removed = filters.drop_merged_ghosts(
        pool, frame, magnification=params.magnification, fraction=params.ghost_fraction,
        deblended_fraction=params.ghost_deblended_fraction)
    info.n_duplicates_removed = filters.drop_duplicates(
        pool, frame, magnification=params.magnification, fraction=params.duplicate_fraction,
        floor_px=params.duplicate_floor_px, rms_factor=params.duplicate_rms_factor)
    if info.n_duplicates_removed:  # the survivor may take its double's images
        info.n_images_added += attach_free(pool, frame, setup.add,
                                           min_views=params.min_views)
    info.n_overlap_released = filters.release_overlapped(
        pool, frame, magnification=params.magnification, min_views=params.min_views)
    if info.n_overlap_released:  # the particles triangulated again are tested again
        info.n_inconsistent_removed += drop_inconsistent()


def _tables(pool: ParticlePool, keep: np.ndarray, frame: FrameGeometry, views: Views,
            dark: bool, params: LocateParams) -> tuple[pd.DataFrame, pd.DataFrame]:
    """Step 6: the particles table (with in-plane shape) and the per-image table."""
    images, members, owner, tri = pool.images, pool.members, pool.owner, pool.tri
    p = len(keep)
    img = images.copy()
    new_id = np.full(len(members) + 1, -1, dtype=np.int64)
    new_id[keep] = np.arange(p)
    # both owner states map to the last entry, -1: assigned to no particle
    img["particle"] = (new_id[np.maximum(owner, Owner.FREE)] if len(img)
                       else np.zeros(0, np.int64))
    img["used"] = img["particle"] >= 0
    img["superseded"] = owner == Owner.RETIRED if len(img) else np.zeros(0, bool)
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
    shapes = measure_shapes(views, frame.model, xyz, used, size_mm=size_mm, dark=dark,
                            method=params.size_method)
    conf = frame.confidence_of(tri, keep)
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
        calc = frame.model.project(xyz[pid[a]], views.uv_mm[img["view"].to_numpy()[a]])
        rs[a] = calc - img.loc[a, ["s_mm", "t_mm"]].to_numpy(float)
    img["res_s_mm"], img["res_t_mm"] = rs[:, 0], rs[:, 1]
    return particles, img
