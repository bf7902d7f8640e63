"""The parameters of linking and velocities, their defaults and their checks, defined once.

:class:`LinkParams` holds every user parameter of :func:`plenoptrack.track.link`; the
command line (``plenoptrack track``) takes its option defaults and help from here
(:data:`HELP`). The linker and predictor names are listed once (:data:`METHODS`,
:data:`PREDICTORS`, the default first).

This module imports nothing heavy (no numpy, pandas, numba or scipy), so that the
command line can read it at start-up.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field, fields
from typing import Any

from plenoptrack.errors import ParameterError

__all__ = ["HELP", "METHODS", "PREDICTORS", "LinkParams"]

#: Linkers, the default first: the globally optimal assignment, the seed's nearest
#: neighbour (greedy, closest pairs first), and the four-frame best estimate.
METHODS = ("optimal", "nearest", "best-estimate")

#: Position predictors, the default first.
PREDICTORS = ("velocity", "none")


def _param(default: Any, help: str) -> Any:  # noqa: A002 - the CLI's word
    """A field with its one-line help (the command line's option help)."""
    return field(default=default, metadata={"help": help})


@dataclass(frozen=True)
class LinkParams:
    """User parameters of :func:`plenoptrack.track.link` and :func:`velocities`.

    Attributes
    ----------
    dt_s : float
        Time between frames, s: frame times are ``t_s = frame * dt_s`` unless the tables
        carry a ``t_s`` column.
    search_range_mm : (float, float, float) or None
        Half-axes ``(rx, ry, rz)`` of the search ellipsoid around a track's predicted
        position, mm: a detection is a candidate when
        ``(dx/rx)^2 + (dy/ry)^2 + (dz/rz)^2 <= 1``. None (default): from the rig,
        ``rig_radii`` times its in-plane and depth resolution (``dx``, ``dx``, ``dz``);
        without a rig it must be given.
    rig_radii : (float, float)
        The default radii in units of the rig's in-plane resolution ``dx`` (x and y) and
        depth resolution ``dz`` (Hall (2019) Eqs. 10-11): (8, 2).
    memory : int
        Frames a particle may go undetected and keep its track (0: none).
    predictor : {"velocity", "none"}
        Where a track is looked for in the next frame: its last position moved by its
        last velocity (from its last two points) times the time since, or its last
        position.
    method : {"optimal", "nearest", "best-estimate"}
        ``"optimal"``: the assignment of detections to tracks that minimises the sum of
        squared scaled distances (each group of tracks and detections that compete for
        each other solved exactly); ``"nearest"``: the closest pairs first (greedy);
        ``"best-estimate"``: as optimal, with the cost of a candidate the scaled distance
        from its extrapolation to the frame after to the nearest detection there
        (Ouellette et al. 2006, four-frame).
    smooth : int or None
        Velocities from a sliding polynomial fit (order 2) over ``smooth`` points (odd,
        >= 3), which also gives accelerations; None (default): central differences.

    References
    ----------
    .. [1] E. M. Hall, Development and uncertainty characterization of 3D particle location
       from refocused and perspective shifted plenoptic images, PhD dissertation, Auburn
       University, 2019.
    .. [2] N. T. Ouellette, H. Xu and E. Bodenschatz, A quantitative study of
       three-dimensional Lagrangian particle tracking algorithms, Exp. Fluids 40, 301-313
       (2006).
    """

    dt_s: float = _param(1.0, "Time between frames, s (t_s = frame * dt_s unless the "
                         "tables have t_s).")
    search_range_mm: tuple[float, float, float] | None = _param(
        None, "Search half-axes RX RY RZ around the predicted position, mm (default: "
        "--rig-radii times the rig's dx, dx, dz).")
    rig_radii: tuple[float, float] = _param(
        (8.0, 2.0), "Default search half-axes in units of the rig's in-plane dx and "
        "depth dz.")
    memory: int = _param(0, "Frames a particle may go undetected and keep its track.")
    predictor: str = _param(PREDICTORS[0], "Predicted position: velocity (last "
                            "velocity) or none (last position).")
    method: str = _param(METHODS[0], "Linker: optimal (assignment), nearest (closest "
                         "pairs first) or best-estimate (four-frame).")
    smooth: int | None = _param(
        None, "Velocities and accelerations from an order-2 polynomial over W points "
        "(odd; default: central differences).")

    def validate(self) -> LinkParams:
        """Check every value; returns ``self``.

        Raises
        ------
        ParameterError
            Naming the first parameter whose value is impossible.
        """
        if not (isinstance(self.dt_s, int | float) and math.isfinite(self.dt_s)
                and self.dt_s > 0):
            raise ParameterError("dt_s", f"must be positive, got {self.dt_s}")
        if self.search_range_mm is not None:
            r = tuple(self.search_range_mm)
            if len(r) != 3 or not all(math.isfinite(v) and v > 0 for v in r):
                raise ParameterError("search_range_mm", "must be three positive radii "
                                     f"RX RY RZ, got {self.search_range_mm}")
        k = tuple(self.rig_radii)
        if len(k) != 2 or not all(math.isfinite(v) and v > 0 for v in k):
            raise ParameterError("rig_radii", f"must be two positive factors, got "
                                 f"{self.rig_radii}")
        if isinstance(self.memory, bool) or not isinstance(self.memory, int) \
                or self.memory < 0:
            raise ParameterError("memory", f"must be an integer >= 0, got {self.memory}")
        if self.predictor not in PREDICTORS:
            raise ParameterError("predictor", f"must be one of {', '.join(PREDICTORS)}, "
                                 f"got {self.predictor!r}")
        if self.method not in METHODS:
            raise ParameterError("method", f"must be one of {', '.join(METHODS)}, got "
                                 f"{self.method!r}")
        w = self.smooth
        if w is not None and (isinstance(w, bool) or not isinstance(w, int) or w < 3
                              or w % 2 == 0):
            raise ParameterError("smooth", f"must be an odd window of >= 3 points, got {w}")
        return self

    def radii_mm(self, rig: Any = None) -> tuple[float, float, float]:
        """The search half-axes ``(rx, ry, rz)``, mm: ``search_range_mm``, else from
        ``rig``.

        Parameters
        ----------
        rig : Camera, Resolution or CalibrationFile, optional
            A :class:`plenoptrack.camera.Camera` (its ``resolution()``), a
            :class:`plenoptrack.camera.Resolution` (``dx_mm``, ``dz_mm``) or a calibration
            file that carries its camera.

        Raises
        ------
        ParameterError
            When neither is given, or the rig lacks the optics for its resolution.
        """
        if self.search_range_mm is not None:
            return tuple(float(v) for v in self.search_range_mm)
        if rig is None:
            raise ParameterError(
                "search_range_mm", "is needed: give the search half-axes RX RY RZ in mm "
                "(larger than a particle's displacement between frames, less than half "
                "the spacing of particles), or a rig (camera or calibration) whose "
                "resolution sets them")
        if hasattr(rig, "resolution"):  # a Camera
            res = rig.resolution()
        elif hasattr(rig, "dx_mm") and hasattr(rig, "dz_mm"):  # a Resolution
            res = rig
        elif getattr(rig, "camera", None) is not None:  # a CalibrationFile with a camera
            res = rig.camera.resolution()
        else:
            raise ParameterError("rig", "must be a Camera, a Resolution or a calibration "
                                 "made with a camera description")
        kx, kz = self.rig_radii
        dx, dz = float(res.dx_mm), float(res.dz_mm)
        return (kx * dx, kx * dx, kz * dz)


#: LinkParams field -> its one-line help (the command line's option help).
HELP: dict[str, str] = {f.name: f.metadata["help"] for f in fields(LinkParams)}
