"""Measurements of connected regions shared by the stages: union-find, moments -> axes.

The shape of a region from its central second moments ``mu_rr, mu_cc, mu_rc`` (the
definitions of ``skimage.measure.regionprops``) is needed by particle segmentation (every
region of every view), by the deblending of merged regions and by the in-plane shape of
located particles (compiled kernels and their NumPy references). One implementation serves
them all: :func:`principal_moments` and :func:`eccentricity` here are the NumPy
evaluations (arrays or Python floats) of the kernels of
:mod:`plenoptrack._shared._regions_kernels` -- the same source text, compiled there --
so the compiled and the NumPy paths agree to the last bit. :func:`find_root` is the
compiled union-find root lookup; Python callers call it directly.
"""

from __future__ import annotations

import numpy as np

from plenoptrack._shared import _regions_kernels as kernels

__all__ = ["eccentricity", "find_root", "major_axis_angle", "principal_moments"]

#: The union-find root lookup (compiled; also called from Python).
find_root = kernels.find_root
#: Principal moments ``(l1, l2)`` of the inertia tensor, evaluated by NumPy
#: (:func:`plenoptrack._shared._regions_kernels.principal_moments`).
principal_moments = kernels.principal_moments.py_func
#: Eccentricity from the principal moments, evaluated by NumPy
#: (:func:`plenoptrack._shared._regions_kernels.eccentricity`).
eccentricity = kernels.eccentricity.py_func


def major_axis_angle(mu_rr, mu_cc, mu_rc):
    """Angle of a region's major axis from the ``+col`` (+x) axis towards ``+row`` (+y).

    Parameters
    ----------
    mu_rr, mu_cc, mu_rc : float or ndarray
        Central second moments divided by the area, px^2.

    Returns
    -------
    float or ndarray
        Radians in ``[-pi/2, pi/2]`` (``0.5 atan2(2 mu_rc, mu_cc - mu_rr)``).
    """
    return 0.5 * np.arctan2(2.0 * mu_rc, mu_cc - mu_rr)
