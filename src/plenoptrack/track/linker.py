"""Linking particle detections of a sequence into tracks.

Frame after frame, every track that is still open (last seen at most ``memory`` frames
ago) is looked for at its predicted position (:class:`~plenoptrack.track.params.LinkParams`
``predictor``: the last position moved by the last velocity, from the track's last two
points, times the time since; or the last position) inside the search ellipsoid of
half-axes ``search_range_mm``. Distances are measured in units of those half-axes, so that
depth, 10-20 times less precise than x and y in a plenoptic camera (Hall (2019) Eqs.
10-11), gets a search range to match. The candidate pairs are then resolved:

* ``"optimal"``: the candidate graph (tracks and detections, an edge per pair within the
  ellipsoid) is split into connected components; a component of one pair is linked at
  once, every larger one is solved exactly by minimum-cost assignment of its dense cost
  matrix: the most links the component allows, and among those the least sum of squared
  scaled distances (a broken track costs more than a slightly worse link: in dense
  bursts this links better than letting a close link outweigh two). Dense groups never
  fail (no "subnet too large"): their cost grows with the cube of their size.
* ``"nearest"``: the pairs in ascending distance, each taken when its track and detection
  are still free (the nearest-neighbour matching of the seed, Hall (2019) Ch. II.C).
* ``"best-estimate"``: as ``"optimal"``, with the cost of a candidate the four-frame cost
  of Ouellette et al. (2006): the candidate and the track's last point give a velocity,
  with the point before an acceleration, the candidate is extrapolated to the next frame
  and the cost is the squared scaled distance from there to the nearest detection of
  that frame (``1 + d^2`` when there is none within the ellipsoid), with the same rule
  (most links, then least cost). In the last frame the costs are those of
  ``"optimal"``.

Detections left without a track start new ones; a particle never linked is a track of
length one. Tracks are numbered in order of first appearance. The frame loop is one
compiled kernel (:mod:`plenoptrack.track._link_kernels`): the table is built once at the
end.

References
----------
.. [1] E. M. Hall, Development and uncertainty characterization of 3D particle location
   from refocused and perspective shifted plenoptic images, PhD dissertation, Auburn
   University, 2019.
.. [2] N. T. Ouellette, H. Xu and E. Bodenschatz, A quantitative study of
   three-dimensional Lagrangian particle tracking algorithms, Exp. Fluids 40, 301-313
   (2006).
"""

from __future__ import annotations

from typing import Any

import numpy as np
import pandas as pd

from plenoptrack.track import _link_kernels as kern
from plenoptrack.track.params import METHODS, LinkParams
from plenoptrack.track.sequence import POSITION, Sequence, read_sequence
from plenoptrack.track.velocity import ACCELERATION, VELOCITY, track_derivatives

__all__ = ["TRACK_COLUMNS", "link", "link_sequence", "tracks_table"]

#: The leading columns of a tracks table (the input's other columns follow, then the
#: velocities).
TRACK_COLUMNS = ("particle", "frame", "t_s", *POSITION)


def link(frames: Any, *, dt_s: float = 1.0,
         search_range_mm: tuple[float, float, float] | None = None, memory: int = 0,
         predictor: str = "velocity", method: str = "optimal", rig: Any = None,
         smooth: int | None = None,
         rig_radii: tuple[float, float] = LinkParams().rig_radii) -> pd.DataFrame:
    """Link the particles of a sequence of frames into tracks, with velocities.

    Parameters
    ----------
    frames : DataFrame, list of DataFrames, path or list of paths
        The per-frame particle tables (:mod:`plenoptrack.track.sequence`): columns
        ``x_mm, y_mm, z_mm`` (mm) and any others.
    dt_s, search_range_mm, memory, predictor, method, smooth, rig_radii
        As :class:`~plenoptrack.track.params.LinkParams` (time between frames, s; search
        half-axes, mm; frames a particle may be missed; ``"velocity"`` or ``"none"``;
        ``"optimal"``, ``"nearest"`` or ``"best-estimate"``; polynomial window; default
        radii in the rig's ``dx``, ``dz``).
    rig : Camera, Resolution or CalibrationFile, optional
        Sets the search half-axes when ``search_range_mm`` is None: ``rig_radii`` times
        the rig's ``(dx, dx, dz)``.

    Returns
    -------
    DataFrame
        One row per detection, ordered by track then frame: ``particle`` (track id),
        ``frame``, ``t_s`` (s), ``x_mm, y_mm, z_mm``, the input's other columns, then
        ``u_mm_s, v_mm_s, w_mm_s`` (mm/s; NaN for a track of one point) and with
        ``smooth`` ``ax_mm_s2, ay_mm_s2, az_mm_s2``. Input columns with these names are
        replaced.

    Raises
    ------
    ParameterError
        An impossible parameter, or neither ``search_range_mm`` nor ``rig``.
    PlenoptrackError
        Unreadable or incomplete tables (naming the file).

    Examples
    --------
    >>> import pandas as pd
    >>> f0 = pd.DataFrame({"x_mm": [0.0, 5.0], "y_mm": 0.0, "z_mm": 0.0})
    >>> f1 = pd.DataFrame({"x_mm": [5.2, 0.1], "y_mm": 0.0, "z_mm": 0.0})
    >>> tr = link([f0, f1], dt_s=0.01, search_range_mm=(1.0, 1.0, 5.0))
    >>> tr[["particle", "frame", "x_mm", "u_mm_s"]].round(3).values.tolist()
    [[0.0, 0.0, 0.0, 10.0], [0.0, 1.0, 0.1, 10.0], [1.0, 0.0, 5.0, 20.0], [1.0, 1.0, 5.2, 20.0]]
    """
    params = LinkParams(dt_s=dt_s, search_range_mm=search_range_mm, rig_radii=rig_radii,
                        memory=memory, predictor=predictor, method=method,
                        smooth=smooth).validate()
    return link_sequence(read_sequence(frames, dt_s=params.dt_s), params, rig=rig)


def link_sequence(seq: Sequence, params: LinkParams, *, rig: Any = None) -> pd.DataFrame:
    """:func:`link` on a sequence already read (:func:`read_sequence`)."""
    params.validate()
    radii = np.asarray(params.radii_mm(rig), np.float64)
    pid = kern.link_all(seq.positions, np.ascontiguousarray(seq.t_frame, np.float64),
                        np.ascontiguousarray(seq.frame_no, np.int64),
                        np.ascontiguousarray(seq.starts, np.int64), 1.0 / radii,
                        int(params.memory), params.predictor == "velocity",
                        METHODS.index(params.method), kern.LINK_GAIN)
    return tracks_table(seq.table, pid, smooth=params.smooth)


def tracks_table(table: pd.DataFrame, particle: np.ndarray, *,
                 smooth: int | None = None) -> pd.DataFrame:
    """The tracks table of the detections ``table`` (ordered by frame, with ``frame``
    and ``t_s``) and their track ids ``particle``: rows ordered by track then frame,
    columns as :func:`link` returns them."""
    order = np.argsort(particle, kind="stable")
    out: dict[str, Any] = {"particle": particle[order]}
    for c in TRACK_COLUMNS[1:]:
        out[c] = table[c].to_numpy()[order]
    skip = set(TRACK_COLUMNS) | set(VELOCITY) | set(ACCELERATION)
    for c in table.columns:
        if c not in skip:
            out[c] = table[c].array.take(order)
    vel, acc = track_derivatives(out["particle"], out["t_s"],
                                 [out[c] for c in POSITION], smooth)
    for k, c in enumerate(VELOCITY):
        out[c] = vel[:, k]
    if acc is not None:
        for k, c in enumerate(ACCELERATION):
            out[c] = acc[:, k]
    return pd.DataFrame(out, copy=False)
