"""Tracking: linking particle detections of a sequence into tracks, and their velocities.

* :mod:`plenoptrack.track.params` -- :class:`LinkParams`, every parameter of the stage
  with its default and its checks, the linker and predictor names;
* :mod:`plenoptrack.track.sequence` -- a sequence of particle tables (DataFrames, files,
  a folder) read into one table ordered by frame (:func:`read_sequence`);
* :mod:`plenoptrack.track.assign` -- one-to-one matching of two point sets within a
  search ellipsoid (:func:`match_points`), the step between two frames;
* :mod:`plenoptrack.track.linker` -- :func:`link`: nearest-neighbour, globally optimal and
  four-frame best-estimate linking with memory and a velocity predictor;
* :mod:`plenoptrack.track.velocity` -- :func:`velocities`: central differences or a
  sliding polynomial (velocities and accelerations).

The names below are imported on first use, so that reading the parameters
(``from plenoptrack.track.params import LinkParams``, as the command line does at
start-up) loads no numerical library. See ``docs/tracking.md``.
"""

from __future__ import annotations

from typing import TYPE_CHECKING

from plenoptrack._shared.lazy import lazy_exports

#: public name -> the module of this package that defines it
_HOME = {
    "ACCELERATION": "velocity",
    "METHODS": "params",
    "PREDICTORS": "params",
    "TRACK_COLUMNS": "linker",
    "VELOCITY": "velocity",
    "LinkParams": "params",
    "Sequence": "sequence",
    "link": "linker",
    "link_sequence": "linker",
    "match_points": "assign",
    "read_sequence": "sequence",
    "track_derivatives": "velocity",
    "velocities": "velocity",
}

__all__ = ["ACCELERATION", "METHODS", "PREDICTORS", "TRACK_COLUMNS", "VELOCITY",
           "LinkParams", "Sequence", "link", "link_sequence", "match_points",
           "read_sequence", "track_derivatives", "velocities"]

if TYPE_CHECKING:
    from plenoptrack.track.assign import match_points
    from plenoptrack.track.linker import TRACK_COLUMNS, link, link_sequence
    from plenoptrack.track.params import METHODS, PREDICTORS, LinkParams
    from plenoptrack.track.sequence import Sequence, read_sequence
    from plenoptrack.track.velocity import (
        ACCELERATION,
        VELOCITY,
        track_derivatives,
        velocities,
    )


__getattr__, __dir__ = lazy_exports(__name__, _HOME, __all__)
