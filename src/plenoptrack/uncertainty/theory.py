"""Resolution theory over a range of magnifications (Hall (2019) Table 1, Fig. 24).

:func:`resolution_table` evaluates Eqs. 10-13 (:func:`plenoptrack.camera.resolution`) at
each magnification of a list and returns one row per magnification: the quantities the
seed's Table 1 lists and Fig. 24 draws against ``M`` -- depth resolution ``dz``,
in-plane resolution ``dx`` and depth of field ``DOF``.

References
----------
.. [1] E. M. Hall, Development and uncertainty characterization of 3D particle location
   from refocused and perspective shifted plenoptic images, PhD dissertation, Auburn
   University, 2019.
"""

from __future__ import annotations

import math
from collections.abc import Sequence

import numpy as np
import pandas as pd

from plenoptrack.camera import resolution
from plenoptrack.errors import ParameterError

__all__ = ["magnification_range", "resolution_table"]


def magnification_range(values: Sequence[float], n: int | None = None) -> np.ndarray:
    """The magnifications of a theory study.

    Parameters
    ----------
    values : sequence of float
        Magnifications (negative). With ``n``, exactly two: the first and last.
    n : int, optional
        Number of evenly spaced magnifications from ``values[0]`` to ``values[1]``.

    Returns
    -------
    ndarray

    Examples
    --------
    >>> magnification_range([-0.25, -0.75], 3).tolist()
    [-0.25, -0.5, -0.75]
    """
    vals = [float(v) for v in values]
    if not vals:
        raise ParameterError("magnification", "needs at least one value")
    if n is not None:
        if len(vals) != 2:
            raise ParameterError("n", f"needs exactly two magnifications (first, last), got "
                                 f"{len(vals)}")
        if n < 2:
            raise ParameterError("n", f"must be at least 2, got {n}")
        vals = np.linspace(vals[0], vals[1], n).tolist()
    for v in vals:
        if not (math.isfinite(v) and v < 0):
            raise ParameterError("magnification", f"must be negative (the seed's sign "
                                 f"convention), got {v}; did you mean {-v}?")
    return np.asarray(vals, dtype=float)


def resolution_table(magnifications: Sequence[float], *, focal_length_mm: float,
                     microlens_pitch_mm: float, microlens_focal_length_mm: float,
                     pixel_pitch_mm: float, f_number: float | None = None) -> pd.DataFrame:
    """Hall (2019) Eqs. 10-13 at each magnification.

    Parameters
    ----------
    magnifications : sequence of float
        Nominal magnifications (negative).
    focal_length_mm, microlens_pitch_mm, microlens_focal_length_mm, pixel_pitch_mm : float
        The rig's optics, mm.
    f_number : float, optional
        Main-lens f-number (adds the micro-image diameter columns).

    Returns
    -------
    DataFrame
        ``magnification`` and every field of :class:`plenoptrack.camera.Resolution`
        (``dof_mm``, ``dz_mm``, ``dx_mm``, ``z_near_mm``, ``z_far_mm``, ``l_o_mm``,
        ``l_i_mm``, ...), one row per magnification; ``z_far_mm`` is ``inf`` where the
        far limit does not exist.

    Examples
    --------
    >>> t = resolution_table([-0.35], focal_length_mm=105, microlens_pitch_mm=0.077,
    ...                      microlens_focal_length_mm=0.308, pixel_pitch_mm=0.0055)
    >>> round(float(t["dof_mm"][0]), 1)   # seed Table 1
    70.9

    References
    ----------
    .. [1] E. M. Hall, Development and uncertainty characterization of 3D particle location
       from refocused and perspective shifted plenoptic images, PhD dissertation, Auburn
       University, 2019.
    """
    rows = []
    for m in magnifications:
        r = resolution(focal_length_mm=focal_length_mm, magnification=float(m),
                       microlens_pitch_mm=microlens_pitch_mm,
                       microlens_focal_length_mm=microlens_focal_length_mm,
                       pixel_pitch_mm=pixel_pitch_mm, f_number=f_number)
        rows.append({"magnification": float(m), **r.to_dict()})
    return pd.DataFrame(rows)
