"""Flattening an image's background: subtracting a NaN-aware moving box mean.

Dot detection (:func:`plenoptrack.calibration.targets.find_dots`) and particle
segmentation (:func:`plenoptrack.locate.segment.segment_views`) both remove the slowly
varying illumination of a view before thresholding it (Hall (2019) Table 12, the
``thresholdWindow`` local mean); both use :func:`flatten`. The mean of the window around
each pixel is taken over the valid (finite) pixels in it, clipped to the image -- the
normalised convolution ``uniform_filter(filled) / uniform_filter(valid)`` of
``scipy.ndimage`` with zero padding -- computed from summed-area tables in one compiled
pass (:mod:`plenoptrack._shared._background_kernels`), parallel over views.

References
----------
.. [1] E. M. Hall, Development and uncertainty characterization of 3D particle location
   from refocused and perspective shifted plenoptic images, PhD dissertation, Auburn
   University, 2019. Table 12.
"""

from __future__ import annotations

import numpy as np

from plenoptrack._shared import _background_kernels as kernels

__all__ = ["flatten"]


def flatten(images: np.ndarray, window_px: int) -> np.ndarray:
    """Subtract the NaN-aware box mean of side ``window_px`` from each image.

    Parameters
    ----------
    images : ndarray, shape (n_views, rows, cols) or (rows, cols)
        Images ``[view, row, col]``; NaN marks invalid pixels (outside the microlens
        array). float64 input is kept in float64, anything else is computed in float32
        (the sums are float64 either way).
    window_px : int
        Side of the square window, px. The window of pixel ``i`` spans
        ``i - window_px // 2 .. i - window_px // 2 + window_px - 1`` (the placement of
        ``scipy.ndimage.uniform_filter``), clipped to the image.

    Returns
    -------
    ndarray, the shape of ``images``
        ``image - mean``; NaN where the input is NaN.

    Examples
    --------
    >>> import numpy as np
    >>> img = np.array([[1.0, 2.0, np.nan], [3.0, 4.0, 5.0]])
    >>> flatten(img, 3)[0, 0]   # 1 - mean(1, 2, 3, 4)
    -1.5
    """
    arr = np.asarray(images)
    dtype = np.float64 if arr.dtype == np.float64 else np.float32
    img = np.ascontiguousarray(arr, dtype=dtype)
    if int(window_px) < 1:
        raise ValueError(f"window_px must be >= 1, got {window_px}")
    flat2d = img.ndim == 2
    if flat2d:
        img = img[None]
    out = np.empty_like(img)
    kernels.flatten_kernel(img, int(window_px), out)
    return out[0] if flat2d else out
