"""Connected regions shared by the stages: labelling, union-find, moments -> axes.

The shape of a region from its central second moments ``mu_rr, mu_cc, mu_rc`` (the
definitions of ``skimage.measure.regionprops``) is needed by particle segmentation (every
region of every view), by the deblending of merged regions and by the in-plane shape of
located particles (compiled kernels and their NumPy references). One implementation serves
them all: :func:`principal_moments` and :func:`eccentricity` here are the NumPy
evaluations (arrays or Python floats) of the kernels of
:mod:`plenoptrack._shared._regions_kernels` -- the same source text, compiled there --
so the compiled and the NumPy paths agree to the last bit. :func:`find_root` is the
compiled union-find root lookup; Python callers call it directly. :func:`label` labels
the 8-connected regions above a threshold, view by view, for particle segmentation and
dot detection alike.
"""

from __future__ import annotations

import numpy as np

from plenoptrack._shared import _regions_kernels as kernels
from plenoptrack.errors import PlenoptrackError

__all__ = ["eccentricity", "find_root", "label", "major_axis_angle", "principal_moments"]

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


def label(sig: np.ndarray, thresholds) -> tuple[np.ndarray, int]:
    """Label the 8-connected regions of ``sig > thresholds[view]`` in each view.

    Parameters
    ----------
    sig : ndarray, shape (n_views, rows, cols)
        Signal (regions positive); NaN pixels are background. float64 input is compared
        in float64, anything else in float32.
    thresholds : array_like, shape (n_views,)
        Per-view threshold (``inf``: nothing in that view).

    Returns
    -------
    lab : ndarray of int32, shape (n_views, rows, cols)
        0 for background, labels ``1..n`` numbered view by view, within a view in the
        raster order of each region's first pixel (the labels of ``scipy.ndimage.label``
        and ``skimage.measure.label(connectivity=2)`` of each view).
    n : int
        Number of regions.

    Examples
    --------
    >>> import numpy as np
    >>> lab, n = label(np.array([[[1.0, 0.0, 1.0], [0.0, 1.0, 0.0]]]), [0.5])
    >>> n, lab[0].tolist()
    (1, [[1, 0, 1], [0, 1, 0]])
    """
    arr = np.asarray(sig)
    dtype = np.float64 if arr.dtype == np.float64 else np.float32
    s = np.ascontiguousarray(arr, dtype=dtype)
    lab = np.empty(s.shape, dtype=np.int32)
    counts = np.zeros(s.shape[0], dtype=np.int64)
    kernels.label_kernel(s, np.asarray(thresholds, dtype=dtype).reshape(-1), lab, counts)
    if counts.sum() > np.iinfo(np.int32).max:
        raise PlenoptrackError("too many regions to label")
    offsets = np.concatenate([[0], np.cumsum(counts)[:-1]]).astype(np.int32)
    kernels.offset_labels(lab, offsets)
    return lab, int(counts.sum())
