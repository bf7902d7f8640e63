"""Velocities (and accelerations) along tracks.

Two estimators, both on the frame times ``t_s`` (uneven spacing allowed):

* **central differences** (default): ``u_i = (x_{i+1} - x_{i-1}) / (t_{i+1} - t_{i-1})``
  inside a track, one-sided ``(x_1 - x_0) / (t_1 - t_0)`` at its ends, NaN for a track of
  one point. Exact for a quadratic trajectory inside the track (even spacing). Noise: a
  position noise ``sigma`` gives ``sigma / (sqrt(2) dt)`` inside, ``sqrt(2) sigma / dt``
  at the ends.
* **sliding polynomial** (``smooth=W``, odd ``W >= 3``): a least-squares parabola
  through the ``W`` points around each point (the window is shifted, not shortened, at the
  ends of a track; a track shorter than ``W`` is fitted whole), whose first and second
  derivatives at the point are the velocity and the acceleration. Exact for a
  constant acceleration. Noise inside a track: ``sigma / (dt sqrt(sum k^2))``, the sum
  over ``k = -h .. h``, ``h = (W - 1) / 2`` (``W = 5``: ``0.32 sigma / dt``, ``W = 9``:
  ``0.13 sigma / dt``), at the price of a bias from the trajectory's third derivative
  that grows as ``h^2 dt^2``: choose ``W`` so the motion is close to a parabola over
  ``W dt``. A track of two points gets the slope and no acceleration (NaN); of one, NaN.
"""

from __future__ import annotations

import numpy as np
import pandas as pd

from plenoptrack.errors import ParameterError
from plenoptrack.track.sequence import POSITION

__all__ = ["ACCELERATION", "VELOCITY", "track_derivatives", "velocities"]

#: Velocity columns, mm/s (along x, y, z).
VELOCITY = ("u_mm_s", "v_mm_s", "w_mm_s")
#: Acceleration columns, mm/s^2 (``smooth`` only).
ACCELERATION = ("ax_mm_s2", "ay_mm_s2", "az_mm_s2")

#: Rows fitted at once by the sliding polynomial (bounds its temporary memory).
_CHUNK = 1 << 19


def _check_window(smooth: int | None) -> None:
    if smooth is not None and (isinstance(smooth, bool) or not isinstance(smooth, int)
                               or smooth < 3 or smooth % 2 == 0):
        raise ParameterError("smooth", f"must be an odd window of >= 3 points, got {smooth}")


def _central(new: np.ndarray, t: np.ndarray, x: list[np.ndarray]) -> np.ndarray:
    n = len(t)
    vel = np.empty((n, 3))
    if n == 1:
        vel[:] = np.nan
        return vel
    first = new  # first row of a track
    last = np.empty(n, bool)
    last[:-1] = new[1:]
    last[-1] = True
    with np.errstate(invalid="ignore", divide="ignore"):
        inv_c = 1.0 / (t[2:] - t[:-2])  # central, rows 1 .. n-2
        inv_f = 1.0 / (t[1:] - t[:-1])  # forward from row i (i = 0 .. n-2)
        for k, c in enumerate(x):
            v = vel[:, k]
            v[1:-1] = (c[2:] - c[:-2]) * inv_c
            fwd = (c[1:] - c[:-1]) * inv_f
            # a track's first row: forward difference; its last row: backward difference
            sel = first[:-1]
            v[:-1][sel] = fwd[sel]
            sel = last[1:]
            v[1:][sel] = fwd[sel]
            v[first & last] = np.nan
    return vel


def _polynomial(new: np.ndarray, t: np.ndarray, x: list[np.ndarray],
                w: int) -> tuple[np.ndarray, np.ndarray]:
    n = len(t)
    idx = np.arange(n)
    start_of = np.maximum.accumulate(np.where(new, idx, 0))
    cut = np.flatnonzero(new)
    length = np.diff(np.append(cut, n))
    track_len = np.repeat(length, length)
    track_end = start_of + track_len
    span = np.minimum(track_len, w)
    first = np.clip(idx - w // 2, start_of, track_end - span)
    xyz = np.stack(x, axis=1)
    vel = np.full((n, 3), np.nan)
    acc = np.full((n, 3), np.nan)
    two = span == 2
    if two.any():
        r = first[two]
        vel[two] = (xyz[r + 1] - xyz[r]) / (t[r + 1] - t[r])[:, None]
    rows = np.flatnonzero(span >= 3)
    k = np.arange(w)
    for a in range(0, len(rows), _CHUNK):
        rr = rows[a:a + _CHUNK]
        g = first[rr, None] + k  # (R, W) window rows
        valid = k < span[rr, None]
        g = np.where(valid, g, first[rr, None])
        tau = t[g] - t[rr, None]
        scale = np.max(np.abs(tau), axis=1)
        tau = np.where(valid, tau / scale[:, None], 0.0)
        wt = valid.astype(np.float64)
        p = [wt * tau ** q for q in range(5)]
        s = [pq.sum(axis=1) for pq in p]
        m = np.stack([np.stack([s[i + j] for j in range(3)], axis=-1) for i in range(3)],
                     axis=-2)  # (R, 3, 3)
        xs = xyz[g]  # (R, W, 3)
        b = np.stack([np.einsum("rw,rwd->rd", p[q], xs) for q in range(3)], axis=1)
        coef = np.linalg.solve(m, b)  # (R, 3 coefficients, 3 axes)
        vel[rr] = coef[:, 1, :] / scale[:, None]
        acc[rr] = 2.0 * coef[:, 2, :] / (scale ** 2)[:, None]
    return vel, acc


def track_derivatives(particle: np.ndarray, t: np.ndarray, xyz: list[np.ndarray] | np.ndarray,
                      smooth: int | None = None) -> tuple[np.ndarray, np.ndarray | None]:
    """Velocities (and accelerations) of rows ordered by track, then time.

    Parameters
    ----------
    particle : ndarray of int (N,)
        Track id of each row; the rows of a track are contiguous and in time order.
    t : ndarray (N,)
        Time of each row, s.
    xyz : ndarray (N, 3) or three arrays (N,)
        Positions, mm.
    smooth : int or None
        Window of the sliding polynomial (module docstring); None: central differences.

    Returns
    -------
    vel : ndarray (N, 3)
        mm/s.
    acc : ndarray (N, 3) or None
        mm/s^2 (``smooth`` only).

    Examples
    --------
    >>> import numpy as np
    >>> t = np.arange(5.0)
    >>> vel, acc = track_derivatives(np.zeros(5, int), t, [t ** 2, t, 0 * t], smooth=3)
    >>> vel[:, 0].round(6).tolist(), acc[:, 0].round(6).tolist()
    ([0.0, 2.0, 4.0, 6.0, 8.0], [2.0, 2.0, 2.0, 2.0, 2.0])
    """
    _check_window(smooth)
    t = np.asarray(t, np.float64)
    cols = [np.asarray(c, np.float64) for c in (xyz.T if isinstance(xyz, np.ndarray)
                                                 else xyz)]
    n = len(t)
    if n == 0:
        return np.zeros((0, 3)), (None if smooth is None else np.zeros((0, 3)))
    particle = np.asarray(particle)
    new = np.empty(n, bool)
    new[0] = True
    new[1:] = particle[1:] != particle[:-1]
    if smooth is None:
        return _central(new, t, cols), None
    return _polynomial(new, t, cols, smooth)


def velocities(tracks: pd.DataFrame, *, dt_s: float = 1.0,
               smooth: int | None = None) -> pd.DataFrame:
    """Velocities ``u_mm_s, v_mm_s, w_mm_s`` (and, with ``smooth``, accelerations
    ``ax_mm_s2, ay_mm_s2, az_mm_s2``) of a tracks table.

    Parameters
    ----------
    tracks : DataFrame
        ``particle, frame, x_mm, y_mm, z_mm`` (and ``t_s``, else ``t = frame * dt_s``).
    dt_s : float
        Time between frames, s (without a ``t_s`` column).
    smooth : int or None
        Odd window of the sliding order-2 polynomial; None: central differences
        (module docstring for the noise of each).

    Returns
    -------
    DataFrame
        ``tracks`` (same rows, same order) with the velocity columns set (replaced when
        present); with ``smooth`` also the acceleration columns.

    Examples
    --------
    >>> import pandas as pd
    >>> tr = pd.DataFrame({"particle": [0, 0, 0], "frame": [0, 1, 2],
    ...                    "x_mm": [0.0, 1.0, 2.0], "y_mm": 0.0, "z_mm": 0.0})
    >>> velocities(tr, dt_s=0.5)["u_mm_s"].tolist()
    [2.0, 2.0, 2.0]
    """
    _check_window(smooth)
    missing = [c for c in ("particle", "frame", *POSITION) if c not in tracks.columns]
    if missing:
        raise ParameterError("tracks", f"lacks column(s) {', '.join(missing)}")
    if "t_s" in tracks.columns:
        t = tracks["t_s"].to_numpy(np.float64)
    else:
        if not (np.isfinite(dt_s) and dt_s > 0):
            raise ParameterError("dt_s", f"must be positive, got {dt_s}")
        t = tracks["frame"].to_numpy(np.float64) * dt_s
    pid = tracks["particle"].to_numpy()
    order = np.lexsort((t, pid))
    xyz = [tracks[c].to_numpy(np.float64)[order] for c in POSITION]
    vel, acc = track_derivatives(pid[order], t[order], xyz, smooth)
    back = np.empty_like(order)
    back[order] = np.arange(len(order))
    out = tracks.copy()
    for k, c in enumerate(VELOCITY):
        out[c] = vel[back, k]
    if acc is not None:
        for k, c in enumerate(ACCELERATION):
            out[c] = acc[back, k]
    return out
