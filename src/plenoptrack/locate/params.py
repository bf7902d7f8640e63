"""The parameters of particle location, their defaults and their checks, defined once.

:class:`LocateParams` holds every user parameter of :func:`plenoptrack.locate.locate`:
those of Hall (2019) Table 10, the optics, and the tuned constants of the rejection rules
(:mod:`plenoptrack.locate.filters`); :class:`FocusParams` those of depth from focus
(:mod:`plenoptrack.locate.focus`). The command line (``plenoptrack locate``) takes its
option defaults and help from here (:data:`HELP`).

This module imports nothing heavy (no numpy, pandas, numba or scipy), so that the
command line can read it at start-up.

References
----------
.. [1] E. M. Hall, Development and uncertainty characterization of 3D particle location
   from refocused and perspective shifted plenoptic images, PhD dissertation, Auburn
   University, 2019.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field, fields, replace
from typing import TYPE_CHECKING, Any

from plenoptrack.defaults import (
    CENTROID_METHODS,
    DEFAULT_SAMPLES1D,
    FOCUS_STACKS,
    PARTICLE_POLARITIES,
    SIZE_METHODS,
)
from plenoptrack.errors import ParameterError

if TYPE_CHECKING:
    from plenoptrack.camera import Camera

#: Accepted particle radius MIN MAX, object mm (both methods).
DEFAULT_RADII_MM = (0.01, 2.0)

__all__ = ["HELP", "FocusParams", "LocateParams"]


def _param(default: Any, help: str) -> Any:  # noqa: A002 - the CLI's word
    """A field with its one-line help (the command line's option help)."""
    return field(default=default, metadata={"help": help})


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
    particles : str
        Particle polarity (:data:`plenoptrack.defaults.PARTICLE_POLARITIES`): ``auto``
        detects it once for all views from the skewness of the flattened intensities
        (a field with few particles can fool it), ``dark`` for backlit shadows,
        ``bright`` for particles brighter than the background.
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
        weighted centroids, 0.2 T for the noisier binarised ones.
    size_method : {"contrast", "otsu"}
        In-plane area estimator (``"otsu"`` is that of Hall (2019)).
    split_merged : bool
        Split regions made of touching particle images along their necks before the
        radius / eccentricity limits
        (:func:`plenoptrack.locate.segment.find_particle_images`); False is the
        segmentation of Hall (2019). On dense fields it raises the yield and cuts the
        depth scatter of resolvable particles.
    add_radius_px : float
        Allowable distance of an added image from its predicted position, view px (the
        "allowable radius" of Hall (2019) Table 15).
    add_rms_factor : float
        An added image may also lie up to this many times the particle's reprojection
        RMS from its predicted position (the allowable radius grows for particles whose
        images scatter more): :func:`plenoptrack.locate.triangulate.find_missing_images`.
    max_rounds : int
        Most passes of the cluster / triangulate / add loop.
    deblend : bool
        Once no more particles are found, re-measure the regions that are not disc-like
        as unions of 1-6 discs (:mod:`plenoptrack.locate.deblend`) and run the loop again
        with the disc centres: particles that overlap a neighbour in every view are
        located; then split the particles that are two spheres merged in every view
        (:mod:`plenoptrack.locate.pairs`). False: the behaviour of Hall (2019).
    seed : int
        Random state of k-means.
    depth_margin : float
        Particles further outside the depth limits than this fraction of the depth range
        are dissolved (:func:`plenoptrack.locate.filters.drop_weak`).
    min_deblended_fraction : float
        In the rounds after deblending, the least fraction of a new particle's images that
        must be deblended disc centres (:func:`plenoptrack.locate.filters.drop_fragments`).
    inconsistent_factor, inconsistent_floor_pitch : float
        A particle whose reprojection RMS exceeds ``inconsistent_factor`` times the frame's
        median RMS, and ``inconsistent_floor_pitch`` microlens pitches (in the microlens
        plane), is dissolved: its images are not those of one point
        (:func:`plenoptrack.locate.filters.drop_inconsistent`). The floor is in pitches,
        not view pixels, so that it is the same on hexagonal and rectangular arrays
        (whose default view pixels are half a pitch and a whole one): 0.125 pitch is the
        0.25 view px it was on hexagonal rigs; at 0.25 view px a rectangular rig kept
        mixed particles 0.4-2.2 dz off (``docs/scaling.md``, sixth pass).
    ghost_fraction : float
        A particle with more than this fraction of its images within the predicted images
        of more confident particles is a virtual particle of merged images, and dissolved
        (:func:`plenoptrack.locate.filters.drop_merged_ghosts`).
    ghost_deblended_fraction : float
        A deblended image counts as overlapped only within this fraction of its radius of
        the other particle's predicted centre (:func:`~plenoptrack.locate.filters.
        drop_merged_ghosts`).
    duplicate_fraction, duplicate_floor_px : float
        Two particles whose predicted image centres lie closer (median over the views)
        than ``duplicate_fraction`` of the smaller image radius, or than
        ``duplicate_floor_px`` view pixels, are one particle measured twice
        (:func:`plenoptrack.locate.filters.drop_duplicates`).
    duplicate_rms_factor : float
        Of such a pair, one that reprojects more than this many times worse than the
        other is a mixture of two particles: dissolved, its images retired.

    References
    ----------
    .. [1] E. M. Hall, Development and uncertainty characterization of 3D particle location
       from refocused and perspective shifted plenoptic images, PhD dissertation, Auburn
       University, 2019.
    """

    z_lim_mm: tuple[float, float] | None = _param(
        None, "Depth bounds MIN MAX, mm (default: the calibrated range).")
    samples1d: int = _param(DEFAULT_SAMPLES1D, "Aperture diameter of the views used.")
    radii_mm: tuple[float, float] = _param(
        DEFAULT_RADII_MM, "Particle-image radius MIN MAX, object mm.")
    focal_length_mm: float | None = _param(
        None, "Main-lens focal length for the clustering planes and size threshold, mm "
        "(default: the camera's).")
    f_number: float | None = _param(
        None, "Main-lens f-number for the cluster size threshold (default: the camera's).")
    magnification: float | None = _param(
        None, "Nominal magnification, negative (default: the camera's).")
    eccentricity: tuple[float, float] = _param(
        (0.0, 0.8), "Particle-image eccentricity MIN MAX.")
    threshold_window_px: int = _param(
        100, "Averaging window subtracted before thresholding, view px.")
    cluster_planes: int = _param(10, "Number of clustering planes.")
    min_views: int = _param(10, "Least views a particle is found in.")
    restrict_shape: tuple[float, float] = _param(
        (math.inf, math.inf),
        "Allowed relative deviation of image area and eccentricity (inf = none).")
    centroid: str = _param(
        CENTROID_METHODS[0], "Particle-image centroid: weighted or binary (Hall (2019)'s).")
    size_method: str = _param(
        SIZE_METHODS[0], "In-plane area: contrast or otsu (Hall (2019)'s).")
    split_merged: bool = _param(
        True, "Split touching particle images along their necks (off: the segmentation "
        "of Hall (2019)).")
    particles: str = _param(
        PARTICLE_POLARITIES[0], "Particle polarity: auto (from the skewness of the views), "
        "dark (backlit shadows) or bright (on a dark background).")
    add_radius_px: float = _param(
        0.75, "Allowable distance of an added image from its predicted position, view px.")
    max_rounds: int = _param(5, "Most passes of the cluster / triangulate / add loop.")
    deblend: bool = _param(
        True, "Re-measure merged particle images as unions of discs and locate the "
        "particles hidden in them, pairs merged in every view included (off: the method "
        "of Hall (2019)).")
    seed: int = _param(0, "Random state of k-means.")
    add_rms_factor: float = _param(
        6.0, "An added image may lie this many reprojection RMS from its prediction.")
    depth_margin: float = _param(
        0.02, "Tolerance of the depth limits, fraction of the depth range.")
    min_deblended_fraction: float = _param(
        0.5, "Least fraction of deblended images of a particle found after deblending.")
    inconsistent_factor: float = _param(
        6.0, "Largest reprojection RMS, times the frame's median RMS.")
    inconsistent_floor_pitch: float = _param(
        0.125, "Reprojection RMS always accepted, microlens pitches.")
    ghost_fraction: float = _param(
        0.8, "Largest fraction of a particle's images lying in other particles' images.")
    ghost_deblended_fraction: float = _param(
        0.35, "Distance of a deblended image from another's centre that overlaps it, "
        "fraction of its radius.")
    duplicate_fraction: float = _param(
        0.35, "Closest median distance of two particles' images, fraction of the radius.")
    duplicate_floor_px: float = _param(
        0.75, "Closest median distance of two particles' images, view px.")
    duplicate_rms_factor: float = _param(
        1.5, "RMS ratio above which the worse of a duplicate pair is a mixture.")

    def validate(self) -> None:
        """Check every value.

        Raises
        ------
        ParameterError
            Naming the first parameter whose value is impossible.
        """
        _check_shared(self)
        e0, e1 = self.eccentricity
        if not (0 <= e0 < e1 <= 1):
            raise ParameterError("eccentricity", f"must satisfy 0 <= MIN < MAX <= 1, got "
                                 f"{self.eccentricity}")
        for name, least in (("cluster_planes", 1), ("min_views", 2),
                            ("threshold_window_px", 3), ("max_rounds", 1)):
            val = getattr(self, name)
            if not val >= least:
                raise ParameterError(name, f"must be >= {least}, got {val}")
        for name in ("focal_length_mm", "f_number"):
            val = getattr(self, name)
            if val is not None and not (math.isfinite(val) and val > 0):
                raise ParameterError(name, f"must be positive, got {val}")
        m = self.magnification
        if m is not None and not (math.isfinite(m) and m < 0):
            raise ParameterError("magnification", f"must be negative (the image is "
                                 f"inverted), got {m}")
        if self.particles not in PARTICLE_POLARITIES:
            raise ParameterError("particles", f"must be one of "
                                 f"{', '.join(PARTICLE_POLARITIES)}, got {self.particles!r}")
        if self.centroid not in CENTROID_METHODS:
            raise ParameterError("centroid", f"must be one of {', '.join(CENTROID_METHODS)},"
                                 f" got {self.centroid!r}")
        if self.size_method not in SIZE_METHODS:
            raise ParameterError("size_method", f"must be one of {', '.join(SIZE_METHODS)}, "
                                 f"got {self.size_method!r}")
        ra, re = self.restrict_shape
        if not (ra >= 0 and re >= 0):
            raise ParameterError("restrict_shape", f"must be >= 0, got {self.restrict_shape}")
        for name in ("add_radius_px", "add_rms_factor", "depth_margin",
                     "inconsistent_floor_pitch", "ghost_deblended_fraction",
                     "duplicate_fraction", "duplicate_floor_px"):
            val = getattr(self, name)
            if not (math.isfinite(val) and val >= 0):
                raise ParameterError(name, f"must be finite and >= 0, got {val}")
        for name in ("min_deblended_fraction", "ghost_fraction"):
            val = getattr(self, name)
            if not (0 <= val <= 1):
                raise ParameterError(name, f"must lie in 0 .. 1, got {val}")
        if not self.inconsistent_factor > 0:  # inf: no limit
            raise ParameterError("inconsistent_factor", f"must be positive, got "
                                 f"{self.inconsistent_factor}")
        if not self.duplicate_rms_factor >= 1:  # inf: no pair is a mixture
            raise ParameterError("duplicate_rms_factor", f"must be >= 1, got "
                                 f"{self.duplicate_rms_factor}")

    def with_optics(self, camera: Camera) -> LocateParams:
        """These parameters with every unset optics value taken from ``camera``.

        Raises
        ------
        ParameterError
            When a value is neither set here nor in the camera.
        """
        vals = {}
        for name in ("focal_length_mm", "f_number", "magnification"):
            v = getattr(self, name)
            if v is None:
                v = getattr(camera.main_lens, name)
            if v is None:
                raise ParameterError(name, f"is needed to locate particles: give it in the "
                                     f"camera file ([main_lens] {name}) or set it")
            vals[name] = float(v)
        out = replace(self, **vals)
        out.validate()
        return out


#: One-line help of each parameter (the command line's option help).
HELP: dict[str, str] = {f.name: f.metadata["help"] for f in fields(LocateParams)}


@dataclass(frozen=True)
class FocusParams:
    """Parameters of depth from focus (defaults shared with :class:`LocateParams` where
    the meaning is the same)."""

    #: Depth range of the stack, target frame, mm (default: the calibrated range).
    z_lim_mm: tuple[float, float] | None = None
    #: Plane spacing, mm (default: a twentieth of the rig's depth resolution dz, or of the
    #: range when the optics are unknown).
    dz_mm: float | None = None
    #: Aperture diameter of the views, px (Hall (2019) samples1D).
    samples1d: int = DEFAULT_SAMPLES1D
    #: Grid pixels per view pixel of the stack.
    supersample: int = 1
    #: View pixels added on every side of the default grid (the field the centre view
    #: sees at mid depth), so that particles near the edge of the field, seen by part of
    #: the aperture, are not cut by the grid's border.
    margin_px: int = 24
    #: Side of the threshold tiles, grid px.
    tile_px: int = 48
    #: A particle pixel is this many noise sigmas below its tile's background.
    threshold_sigma: float = 6.0
    #: ... and at least this fraction of the background below it (0.5: the half-depth
    #: edge of an opaque particle in focus, whose image is black).
    min_contrast: float = 0.5
    #: Least region area in the projection, grid px.
    min_area_px: int = 6
    #: Accepted particle radius, object mm (as the perspective method).
    radii_mm: tuple[float, float] = DEFAULT_RADII_MM
    #: Candidates closer in depth than this many depth resolutions dz (and overlapping
    #: in-plane) are one particle: the depth resolution is what focus can separate.
    merge_dz: float = 1.0
    #: True: dark particles on a bright background (backlit); False: bright on dark.
    dark: bool = True
    #: The stack's planes (:data:`plenoptrack.defaults.FOCUS_STACKS`): ``calibrated``,
    #: planes of the target frame through the calibration; ``thinlens``, thin-lens
    #: (alpha) planes, the particles dewarped afterwards (a VDW or thin-lens calibration).
    stack: str = FOCUS_STACKS[0]

    def validate(self) -> None:
        """Raise :class:`~plenoptrack.errors.ParameterError` for impossible values."""
        _check_shared(self)
        if self.stack not in FOCUS_STACKS:
            raise ParameterError("stack", f"must be one of {', '.join(FOCUS_STACKS)}, got "
                                 f"{self.stack!r}")
        if self.dz_mm is not None and not (self.dz_mm > 0):
            raise ParameterError("dz_mm", f"must be positive, got {self.dz_mm}")
        for name in ("tile_px", "min_area_px", "supersample"):
            if getattr(self, name) < 1:
                raise ParameterError(name, f"must be >= 1, got {getattr(self, name)}")
        if self.margin_px < 0:
            raise ParameterError("margin_px", f"must be >= 0, got {self.margin_px}")
        if not self.threshold_sigma > 0:
            raise ParameterError("threshold_sigma", f"must be positive, got "
                                 f"{self.threshold_sigma}")
        if not 0 <= self.min_contrast < 1:
            raise ParameterError("min_contrast", f"must lie in [0, 1), got "
                                 f"{self.min_contrast}")


def _check_shared(params: LocateParams | FocusParams) -> None:
    """The checks of the parameters both methods have: ``z_lim_mm``, ``samples1d``,
    ``radii_mm``."""
    if params.z_lim_mm is not None and not (params.z_lim_mm[0] < params.z_lim_mm[1]):
        raise ParameterError("z_lim_mm", f"must satisfy MIN < MAX, got {params.z_lim_mm}")
    if not params.samples1d >= 1:
        raise ParameterError("samples1d", f"must be >= 1, got {params.samples1d}")
    lo, hi = params.radii_mm
    if not (0 <= lo < hi):
        raise ParameterError("radii_mm", f"must satisfy 0 <= MIN < MAX, got "
                             f"{params.radii_mm}")
