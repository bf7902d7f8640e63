"""One-to-one matching of two point sets within a search ellipsoid.

The step every linker takes between two frames, also used to match found particles to the
truth (:func:`plenoptrack.evaluate.score_tracks`): candidates are the pairs within the
ellipsoid of half-axes ``radius_mm`` (a scaled distance ``<= 1``), split into connected
groups that compete for each other; each group is solved exactly (the most pairs it
allows, and among those the least sum of squared scaled distances), a group of one pair
without a solver call.
"""

from __future__ import annotations

import numpy as np

from plenoptrack.errors import ParameterError
from plenoptrack.track import _link_kernels as kern

__all__ = ["match_points"]


def match_points(a: np.ndarray, b: np.ndarray, radius_mm, *,
                 method: str = "optimal") -> tuple[np.ndarray, np.ndarray]:
    """Pairs ``(a[i], b[j])`` matched one to one within the ellipsoid ``radius_mm``.

    Parameters
    ----------
    a, b : ndarray (n, 3), (m, 3)
        Points, mm.
    radius_mm : float or (float, float, float)
        Half-axes of the ellipsoid, mm.
    method : {"optimal", "nearest"}
        Least total squared scaled distance, or the closest pairs first.

    Returns
    -------
    ia, ib : ndarray of int
        Indices of the matched pairs, ``ia`` increasing.

    Examples
    --------
    >>> import numpy as np
    >>> a = np.array([[0.0, 0, 0], [1.0, 0, 0]])
    >>> b = np.array([[0.6, 0, 0], [1.7, 0, 0]])
    >>> [x.tolist() for x in match_points(a, b, 1.0)]
    [[0, 1], [0, 1]]
    >>> [x.tolist() for x in match_points(a, b, 1.0, method="nearest")]
    [[1], [0]]
    """
    r = np.broadcast_to(np.asarray(radius_mm, np.float64), (3,))
    if not (np.isfinite(r).all() and (r > 0).all()):
        raise ParameterError("radius_mm", f"must be positive, got {radius_mm}")
    inv = 1.0 / r
    sa = np.ascontiguousarray(np.asarray(a, np.float64).reshape(-1, 3) * inv)
    sb = np.ascontiguousarray(np.asarray(b, np.float64).reshape(-1, 3) * inv)
    order = np.argsort(sb[:, 0]).astype(np.int64)
    ii, jj, d2 = kern.candidate_pairs(sa, sb, order)
    if method == "optimal":
        link = kern.solve_assignment(ii, jj, d2, len(sa), len(sb), kern.LINK_GAIN)
    elif method == "nearest":
        link = kern.greedy(ii, jj, d2, len(sa), len(sb))
    else:
        raise ParameterError("method", f"must be optimal or nearest, got {method!r}")
    ia = np.flatnonzero(link >= 0)
    return ia, link[ia]
