"""Compiled kernels of depth from focus (:mod:`plenoptrack.locate.focus`).

The Tenengrad edge sharpness (Hall (2019) Chapter IV.A) of a plane and the running
extreme-intensity projection of the stack, in one pass over each plane as it is made.

References
----------
.. [1] E. M. Hall, Development and uncertainty characterization of 3D particle location
   from refocused and perspective shifted plenoptic images, PhD dissertation, Auburn
   University, 2019. Chapter IV.A.
"""

from __future__ import annotations

from numba import njit, prange

__all__ = ["stack_plane_update", "tenengrad_at", "tenengrad_kernel"]


@njit(cache=True, error_model="numpy")
def tenengrad_at(plane, r, c):  # pragma: no cover - numba
    """``Gx^2 + Gy^2`` (3 x 3 Sobel) of ``plane`` at pixel ``(r, c)``; 0 on the border and
    where the 3 x 3 neighbourhood holds a non-finite pixel."""
    n_r, n_c = plane.shape
    if r < 1 or c < 1 or r >= n_r - 1 or c >= n_c - 1:
        return 0.0
    a00 = float(plane[r - 1, c - 1])
    a01 = float(plane[r - 1, c])
    a02 = float(plane[r - 1, c + 1])
    a10 = float(plane[r, c - 1])
    a11 = float(plane[r, c])
    a12 = float(plane[r, c + 1])
    a20 = float(plane[r + 1, c - 1])
    a21 = float(plane[r + 1, c])
    a22 = float(plane[r + 1, c + 1])
    s = a00 + a01 + a02 + a10 + a11 + a12 + a20 + a21 + a22
    if not (s - s == 0.0):  # a NaN or an infinity among them
        return 0.0
    gx = (a02 + 2.0 * a12 + a22) - (a00 + 2.0 * a10 + a20)
    gy = (a20 + 2.0 * a21 + a22) - (a00 + 2.0 * a01 + a02)
    return gx * gx + gy * gy


@njit(parallel=True, cache=True, error_model="numpy")
def tenengrad_kernel(plane, out):  # pragma: no cover - numba
    """:func:`tenengrad_at` of every pixel of ``plane`` (R, C) into ``out`` (R, C)."""
    n_r, n_c = plane.shape
    for r in prange(n_r):
        for c in range(n_c):
            out[r, c] = tenengrad_at(plane, r, c)


@njit(parallel=True, cache=True, error_model="numpy")
def stack_plane_update(plane, k, dark, proj, depth, sharp):  # pragma: no cover - numba
    """One plane ``k`` of a focal stack passes: ``sharp`` (R, C) gets its Tenengrad
    (:func:`tenengrad_at`); where it is darker (``dark``; else brighter) than ``proj``
    (R, C) it becomes ``proj`` and ``depth`` (R, C) becomes ``k`` (NaN never does)."""
    n_r, n_c = plane.shape
    for r in prange(n_r):
        for c in range(n_c):
            v = plane[r, c]
            if (v < proj[r, c]) if dark else (v > proj[r, c]):
                proj[r, c] = v
                depth[r, c] = k
            sharp[r, c] = tenengrad_at(plane, r, c)
