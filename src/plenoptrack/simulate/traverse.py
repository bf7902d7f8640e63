"""A static sphere field moved by known traverse steps along Z (Hall (2019) Chapter IV.C).

The seed's translation experiment: a field of fixed particles on a translation stage is
moved along the camera axis and imaged at each stage position. :func:`traverse_truth`
gives the truth of such a series: frame ``k`` holds every sphere at ``z + traverse[k]``.

References
----------
.. [1] E. M. Hall, Development and uncertainty characterization of 3D particle location
   from refocused and perspective shifted plenoptic images, PhD dissertation, Auburn
   University, 2019.
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np
import pandas as pd

from plenoptrack.errors import ParameterError

__all__ = ["TRAVERSE_COLUMNS", "traverse_truth"]

TRAVERSE_COLUMNS = ("particle", "frame", "traverse_mm", "x_mm", "y_mm", "z_mm", "diameter_mm")


def traverse_truth(spheres: pd.DataFrame, traverse_mm: Sequence[float]) -> pd.DataFrame:
    """Truth of a translated static field.

    Parameters
    ----------
    spheres : DataFrame
        ``x_mm, y_mm, z_mm, diameter_mm`` at traverse 0 (target frame, mm).
    traverse_mm : sequence of float
        The field's displacement along +Z (away from the camera) at each frame, mm.

    Returns
    -------
    DataFrame
        :data:`TRAVERSE_COLUMNS`, one row per sphere and frame (``particle`` the sphere's
        row in ``spheres``).

    Examples
    --------
    >>> s = pd.DataFrame({"x_mm": [0.0], "y_mm": [1.0], "z_mm": [2.0], "diameter_mm": [0.5]})
    >>> traverse_truth(s, [0.0, 1.5])["z_mm"].tolist()
    [2.0, 3.5]
    """
    t = np.asarray(traverse_mm, dtype=float).ravel()
    if len(t) == 0 or not np.isfinite(t).all():
        raise ParameterError("traverse_mm", "must be one or more finite positions")
    n = len(spheres)
    rep = spheres.iloc[np.tile(np.arange(n), len(t))].reset_index(drop=True)
    return pd.DataFrame({
        "particle": np.tile(np.arange(n), len(t)), "frame": np.repeat(np.arange(len(t)), n),
        "traverse_mm": np.repeat(t, n), "x_mm": rep["x_mm"].to_numpy(float),
        "y_mm": rep["y_mm"].to_numpy(float),
        "z_mm": rep["z_mm"].to_numpy(float) + np.repeat(t, n),
        "diameter_mm": rep["diameter_mm"].to_numpy(float)})
