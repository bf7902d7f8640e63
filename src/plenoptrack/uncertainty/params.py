"""Parameters of the uncertainty studies: every default, limit and method list, once.

Light on purpose (no numpy): the command line reads its defaults from here at start-up.

References
----------
.. [1] E. M. Hall, Development and uncertainty characterization of 3D particle location
   from refocused and perspective shifted plenoptic images, PhD dissertation, Auburn
   University, 2019.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

from plenoptrack.errors import ParameterError

__all__ = ["APERTURE_SCALINGS", "LEVELS_RANGE_PX", "NOISE_MODELS", "N_LEVELS", "PIXEL_UNITS",
           "ApertureParams", "PropagationParams", "TranslationParams", "log_levels"]

#: noise models of the propagation (Hall (2019) Table 7)
NOISE_MODELS = ("uniform", "direction", "spatial", "angular", "depth")
#: units of centroid noise: a view pixel (one microlens pitch on the microlens plane, the
#: pixel of a perspective view, in which particle centroids are measured) or a sensor pixel
PIXEL_UNITS = ("view", "sensor")
#: how aperture noise grows with the view's aperture position (Eq. 17: ``|u/u_max|^k``)
APERTURE_SCALINGS = {"uniform": 0, "linear": 1, "cubic": 3}
#: default noise levels of the propagation: log-spaced over this range, px (the seed:
#: 1e-8 to 2)
LEVELS_RANGE_PX = (1e-6, 2.0)
N_LEVELS = 13


def log_levels(lo: float, hi: float, n: int) -> tuple[float, ...]:
    """``n`` levels log-spaced from ``lo`` to ``hi`` (``(hi,)`` when ``n`` is 1).

    Examples
    --------
    >>> log_levels(0.01, 1.0, 3)
    (0.01, 0.1, 1.0)
    """
    if n < 1:
        raise ParameterError("levels", f"must be at least 1, got {n}")
    if not (0 < lo <= hi and math.isfinite(hi)):
        raise ParameterError("levels_px", f"must be 0 < min <= max, got {lo} {hi}")
    if n == 1:
        return (float(hi),)
    a, b = math.log10(lo), math.log10(hi)
    return tuple(float(10 ** (a + k * (b - a) / (n - 1))) for k in range(n))


def _default_levels() -> tuple[float, ...]:
    return log_levels(*LEVELS_RANGE_PX, N_LEVELS)


@dataclass(frozen=True)
class PropagationParams:
    """Parameters of :func:`propagate` (every default is defined here).

    Attributes
    ----------
    noise : str
        One of :data:`NOISE_MODELS`.
    levels_px : tuple of float
        Noise levels (maximum of the uniform noise, or the scale ``p`` of Eqs. 24-25), in
        ``unit`` pixels; default 13 levels log-spaced from 1e-6 to 2 (the seed: 1e-8 to 2).
    n_points : int
        Random points per level (the seed: 10000; 1000 for the radial models).
    t_factor : float
        ``direction``: ``t`` noise over ``s`` noise.
    unit : str
        ``view`` (one microlens pitch, the pixel of a perspective view) or ``sensor``.
    depth_factor : float
        ``depth``: the z range of the volume is multiplied by this.
    reject : bool
        Outlier rejection of the triangulation (Table 14), as ``locate`` uses it.
    depth_bins : int
        Bins of the error-against-depth table.
    seed : int
    """

    noise: str = "uniform"
    levels_px: tuple[float, ...] = field(default_factory=_default_levels)
    n_points: int = 2000
    t_factor: float = 5.0
    unit: str = "view"
    depth_factor: float = 3.0
    reject: bool = True
    depth_bins: int = 10
    seed: int = 0

    def __post_init__(self) -> None:
        if self.noise not in NOISE_MODELS:
            raise ParameterError("noise", f"must be one of {', '.join(NOISE_MODELS)}, got "
                                 f"{self.noise!r}")
        lv = tuple(float(v) for v in self.levels_px)
        if not lv or any(not (math.isfinite(v) and v >= 0) for v in lv):
            raise ParameterError("levels_px", "must be one or more non-negative numbers")
        object.__setattr__(self, "levels_px", lv)
        if self.n_points < 10:
            raise ParameterError("n_points", f"must be at least 10, got {self.n_points}")
        if not (math.isfinite(self.t_factor) and self.t_factor >= 0):
            raise ParameterError("t_factor", f"must be a non-negative number, got "
                                 f"{self.t_factor}")
        if self.unit not in PIXEL_UNITS:
            raise ParameterError("unit", f"must be one of {', '.join(PIXEL_UNITS)}, got "
                                 f"{self.unit!r}")
        if not self.depth_factor >= 1:
            raise ParameterError("depth_factor", f"must be at least 1, got "
                                 f"{self.depth_factor}")
        if self.depth_bins < 1:
            raise ParameterError("depth_bins", f"must be at least 1, got {self.depth_bins}")


@dataclass(frozen=True)
class ApertureParams:
    """Parameters of the aperture and views studies (simulated points).

    Attributes
    ----------
    scaling : str
        One of :data:`APERTURE_SCALINGS` (Eq. 17).
    noise_px : float
        ``r`` of Eq. 17: uniform on ``[-noise_px, noise_px]``.
    n_points : int
    depth_bins : int
        Depth bins of the radius-depth table (Fig. 75).
    """

    scaling: str = "linear"
    noise_px: float = 1.0
    n_points: int = 500
    depth_bins: int = 6

    def __post_init__(self) -> None:
        if self.scaling not in APERTURE_SCALINGS:
            raise ParameterError("scaling", f"must be one of {', '.join(APERTURE_SCALINGS)}, "
                                 f"got {self.scaling!r}")
        if not (math.isfinite(self.noise_px) and self.noise_px >= 0):
            raise ParameterError("noise_px", f"must be a non-negative number, got "
                                 f"{self.noise_px}")
        if self.n_points < 1:
            raise ParameterError("n_points", f"must be at least 1, got {self.n_points}")
        if self.depth_bins < 1:
            raise ParameterError("depth_bins", f"must be at least 1, got {self.depth_bins}")


@dataclass(frozen=True)
class TranslationParams:
    """Parameters of the translation analysis (every default is defined here).

    Attributes
    ----------
    outlier_mm : float
        Measurements farther than this from a particle's preliminary linear fit are
        outliers (the seed: 5 mm).
    min_frames : int
        Particles followed through fewer inlier frames are left out.
    z_bins : int
        Depth bins of the statistics.
    confidence_bins : int
        Confidence bins (Fig. 49).
    confidence_level : float
        Of the intervals (the seed: 0.99).
    search_range_mm : (3,) floats, optional
        Linking search half-axes x, y, z, mm (default: ``rig_radii`` times the rig's dx,
        dx, dz).
    rig_radii : (float, float)
        Default search half-axes in the rig's dx (in-plane) and dz (depth): the field is
        static once the traverse is removed, so tighter than the tracker's default.
    memory : int
        Frames a particle may be missed and keep its identity.
    """

    outlier_mm: float = 5.0
    min_frames: int = 3
    z_bins: int = 8
    confidence_bins: int = 6
    confidence_level: float = 0.99
    search_range_mm: tuple[float, float, float] | None = None
    rig_radii: tuple[float, float] = (3.0, 1.5)
    memory: int = 1

    def __post_init__(self) -> None:
        if not (math.isfinite(self.outlier_mm) and self.outlier_mm > 0):
            raise ParameterError("outlier_mm", f"must be positive, got {self.outlier_mm}")
        if self.min_frames < 2:
            raise ParameterError("min_frames", f"must be at least 2, got {self.min_frames}")
        for name in ("z_bins", "confidence_bins"):
            if getattr(self, name) < 1:
                raise ParameterError(name, f"must be at least 1, got {getattr(self, name)}")
        if not 0 < self.confidence_level < 1:
            raise ParameterError("confidence_level", f"must be in (0, 1), got "
                                 f"{self.confidence_level}")
        if self.memory < 0:
            raise ParameterError("memory", f"must be >= 0, got {self.memory}")
