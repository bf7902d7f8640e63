"""Compiled kernels of the linker (:mod:`plenoptrack.track.linker`).

Coordinates handed to the kernels are *scaled*: each axis divided by its search half-axis,
so that the search ellipsoid is the unit sphere and a squared scaled distance ``<= 1`` is a
candidate link. Every kernel is tested against a NumPy / SciPy reference
(``tests/test_track.py``: :func:`candidate_pairs` against ``cKDTree``, :func:`lsap` against
``scipy.optimize.linear_sum_assignment``, :func:`solve_assignment` against an assignment
of the whole frame pair, :func:`link_all` against a plain Python linker).
"""

from __future__ import annotations

import numpy as np
from numba import njit

from plenoptrack._shared._regions_kernels import find_root

__all__ = ["BEST_ESTIMATE", "LINK_GAIN", "NEAREST", "OPTIMAL",
           "best_estimate_costs", "candidate_pairs", "fill_pairs", "greedy", "link_all",
           "lsap", "nearest_distance", "solve_assignment"]

#: ``method`` codes of :func:`link_all` (the order of ``params.METHODS``).
OPTIMAL, NEAREST, BEST_ESTIMATE = 0, 1, 2

#: Gain of a link (``offset`` of :func:`solve_assignment`) for squared scaled distances
#: (0 .. 1): with a gain of 2 every link gains 1 .. 2, so two links always beat one and the
#: assignment makes as many links as a group allows, then the closest such set. (A gain
#: of 1, an unlinked track costing as much as a link at the edge of the ellipsoid, breaks
#: more tracks in dense bursts: link precision 0.91 instead of 0.95 on the splash of
#: ``tests/test_track.py``, the same elsewhere.) The four-frame costs (0 .. 2) take twice
#: the gain, for the same rule.
LINK_GAIN = 2.0


@njit(cache=True)
def fill_pairs(src, dst, order, xs, ii, jj, d2):  # pragma: no cover - numba
    """Write the pairs of :func:`candidate_pairs` into ``ii, jj, d2`` as far as they hold
    them; returns the number of pairs (which may exceed their length)."""
    m = dst.shape[0]
    cap = ii.shape[0]
    cnt = 0
    for i in range(src.shape[0]):
        x0, y0, z0 = src[i, 0], src[i, 1], src[i, 2]
        k = np.searchsorted(xs, x0 - 1.0)
        while k < m and xs[k] <= x0 + 1.0:
            j = order[k]
            dx, dy, dz = dst[j, 0] - x0, dst[j, 1] - y0, dst[j, 2] - z0
            s = dx * dx + dy * dy + dz * dz
            if s <= 1.0:
                if cnt < cap:
                    ii[cnt] = i
                    jj[cnt] = j
                    d2[cnt] = s
                cnt += 1
            k += 1
    return cnt


@njit(cache=True)
def candidate_pairs(src, dst, order):  # pragma: no cover - numba
    """Every pair (source, destination) within scaled distance 1.

    Parameters
    ----------
    src : ndarray (n, 3)
        Scaled source points (predicted track positions).
    dst : ndarray (m, 3)
        Scaled destination points (detections).
    order : ndarray of int (m,)
        ``argsort(dst[:, 0])``.

    Returns
    -------
    ii, jj : ndarray of int (E,)
        Source and destination index of each pair, ordered by source.
    d2 : ndarray (E,)
        Squared scaled distance.
    """
    m = dst.shape[0]
    xs = np.empty(m)
    for k in range(m):
        xs[k] = dst[order[k], 0]
    cap = 4 * src.shape[0] + 16
    ii = np.empty(cap, np.int64)
    jj = np.empty(cap, np.int64)
    d2 = np.empty(cap)
    cnt = fill_pairs(src, dst, order, xs, ii, jj, d2)
    if cnt > cap:  # a dense field: once more with room for all
        ii = np.empty(cnt, np.int64)
        jj = np.empty(cnt, np.int64)
        d2 = np.empty(cnt)
        fill_pairs(src, dst, order, xs, ii, jj, d2)
    return ii[:cnt], jj[:cnt], d2[:cnt]


@njit(cache=True)
def nearest_distance(p, dst, xs, order):  # pragma: no cover - numba
    """Squared scaled distance from ``p`` (3,) to the nearest of ``dst`` within 1 (inf
    when none); ``xs = dst[order, 0]``, ``order = argsort(dst[:, 0])``."""
    m = dst.shape[0]
    best = np.inf
    k = np.searchsorted(xs, p[0] - 1.0)
    while k < m and xs[k] <= p[0] + 1.0:
        j = order[k]
        dx, dy, dz = dst[j, 0] - p[0], dst[j, 1] - p[1], dst[j, 2] - p[2]
        s = dx * dx + dy * dy + dz * dz
        if s <= 1.0 and s < best:
            best = s
        k += 1
    return best


@njit(cache=True)
def lsap(cost):  # pragma: no cover - numba
    """Minimum-cost assignment of a dense rectangular matrix (shortest augmenting paths
    with dual potentials, rows are assigned one at a time).

    Parameters
    ----------
    cost : ndarray (nr, nc)
        Finite costs.

    Returns
    -------
    ndarray of int (nr,)
        The column of each row; -1 for the rows left over when ``nr > nc``.
    """
    if cost.shape[0] > cost.shape[1]:
        colt = lsap(np.ascontiguousarray(cost.T))
        out = np.full(cost.shape[0], -1, np.int64)
        for c in range(cost.shape[1]):
            out[colt[c]] = c
        return out
    nr, nc = cost.shape
    u = np.zeros(nr)
    v = np.zeros(nc)
    col4row = np.full(nr, -1, np.int64)
    row4col = np.full(nc, -1, np.int64)
    shortest = np.empty(nc)
    path = np.empty(nc, np.int64)
    seen_r = np.empty(nr, np.bool_)
    seen_c = np.empty(nc, np.bool_)
    for cur in range(nr):
        shortest[:] = np.inf
        path[:] = -1
        seen_r[:] = False
        seen_c[:] = False
        dist = 0.0
        i = cur
        sink = -1
        while sink < 0:
            seen_r[i] = True
            low = np.inf
            pick = -1
            for j in range(nc):
                if seen_c[j]:
                    continue
                r = dist + cost[i, j] - u[i] - v[j]
                if r < shortest[j]:
                    path[j] = i
                    shortest[j] = r
                # ties prefer a free column: the path ends sooner
                if shortest[j] < low or (shortest[j] == low and row4col[j] < 0):
                    low = shortest[j]
                    pick = j
            dist = low
            seen_c[pick] = True
            if row4col[pick] < 0:
                sink = pick
            else:
                i = row4col[pick]
        u[cur] += dist
        for r in range(nr):
            if seen_r[r] and r != cur:
                u[r] += dist - shortest[col4row[r]]
        for j in range(nc):
            if seen_c[j]:
                v[j] -= dist - shortest[j]
        j = sink
        while True:
            i = path[j]
            row4col[j] = i
            nxt = col4row[i]
            col4row[i] = j
            j = nxt
            if i == cur:
                break
    return col4row


@njit(cache=True)
def solve_assignment(ii, jj, cost, n, m, offset):  # pragma: no cover - numba
    """The set of links (a matching of the candidate pairs) of least total
    ``cost - offset``, solved exactly per connected component of the candidate graph.

    A link lowers the total when its cost is below ``offset``: the total is that of the
    links plus ``offset`` for each source left unlinked. With ``offset`` at least twice
    the largest cost (:data:`LINK_GAIN` for squared scaled distances) each component gets
    as many links as it can hold, then the cheapest such set. A component
    of one pair is linked without a solver call; larger ones are solved by :func:`lsap` on the
    dense matrix of their sources and destinations (0 = no link).

    Parameters
    ----------
    ii, jj : ndarray of int (E,)
        Candidate pairs (source, destination).
    cost : ndarray (E,)
        Cost of each pair.
    n, m : int
        Numbers of sources and destinations.
    offset : float
        Gain of a link.

    Returns
    -------
    ndarray of int (n,)
        The destination linked to each source, -1 for none.
    """
    link = np.full(n, -1, np.int64)
    ne = ii.shape[0]
    if ne == 0:
        return link
    parent = np.arange(n + m)
    for e in range(ne):
        a, b = find_root(parent, ii[e]), find_root(parent, n + jj[e])
        if a != b:
            parent[max(a, b)] = min(a, b)
    root = np.empty(ne, np.int64)
    for e in range(ne):
        root[e] = find_root(parent, ii[e])
    order = np.argsort(root, kind="mergesort")
    loc_src = np.full(n, -1, np.int64)
    loc_dst = np.full(m, -1, np.int64)
    rows = np.empty(n, np.int64)
    cols = np.empty(m, np.int64)
    a = 0
    while a < ne:
        r = root[order[a]]
        b = a
        while b < ne and root[order[b]] == r:
            b += 1
        if b - a == 1:
            e = order[a]
            link[ii[e]] = jj[e]
        else:
            ns = 0
            nd = 0
            for q in range(a, b):
                e = order[q]
                if loc_src[ii[e]] < 0:
                    loc_src[ii[e]] = ns
                    rows[ns] = ii[e]
                    ns += 1
                if loc_dst[jj[e]] < 0:
                    loc_dst[jj[e]] = nd
                    cols[nd] = jj[e]
                    nd += 1
            mat = np.zeros((ns, nd))
            for q in range(a, b):
                e = order[q]
                mat[loc_src[ii[e]], loc_dst[jj[e]]] = cost[e] - offset
            col = lsap(mat)
            for k in range(ns):
                c = col[k]
                if c >= 0 and mat[k, c] < 0.0:
                    link[rows[k]] = cols[c]
            for k in range(ns):
                loc_src[rows[k]] = -1
            for k in range(nd):
                loc_dst[cols[k]] = -1
        a = b
    return link


@njit(cache=True)
def greedy(ii, jj, d2, n, m):  # pragma: no cover - numba
    """Nearest-neighbour links: candidate pairs in ascending distance, each taken when
    neither its source nor its destination is taken yet.

    Returns
    -------
    ndarray of int (n,)
        The destination linked to each source, -1 for none.
    """
    link = np.full(n, -1, np.int64)
    used = np.zeros(m, np.bool_)
    for e in np.argsort(d2, kind="mergesort"):
        if link[ii[e]] < 0 and not used[jj[e]]:
            link[ii[e]] = jj[e]
            used[jj[e]] = True
    return link


@njit(cache=True)
def best_estimate_costs(ii, jj, d2, last, prev, has_prev, t_last, t_prev, dst_mm, t_k,
                        nxt, nxt_xs, nxt_order, t_next, inv_r):  # pragma: no cover - numba
    """Four-frame cost of each candidate pair (Ouellette et al. 2006).

    The track's last point ``x_l`` (at ``t_last``) and the candidate ``x_c`` (at ``t_k``)
    give a velocity, the track's point before (``prev``, when ``has_prev``) with them an
    acceleration; the candidate is extrapolated to ``t_next``
    (``x_c + v tau + a tau^2 / 2``) and its cost is the squared scaled distance to the
    nearest detection of the next frame (``nxt``, scaled). A candidate whose
    extrapolation has no detection within the search ellipsoid costs
    ``1 + d2`` (worse than any look-ahead match, ranked by its own distance).

    Returns
    -------
    ndarray (E,)
        Costs in 0 .. 2.
    """
    ne = ii.shape[0]
    out = np.empty(ne)
    p = np.empty(3)
    tau = t_next - t_k
    for e in range(ne):
        i, j = ii[e], jj[e]
        h1 = t_k - t_last[i]
        for d in range(3):
            v = (dst_mm[j, d] - last[i, d]) / h1
            acc = 0.0
            if has_prev[i]:
                h0 = t_last[i] - t_prev[i]
                acc = 2.0 * (v - (last[i, d] - prev[i, d]) / h0) / (h1 + h0)
            p[d] = (dst_mm[j, d] + v * tau + 0.5 * acc * tau * tau) * inv_r[d]
        s = nearest_distance(p, nxt, nxt_xs, nxt_order)
        out[e] = s if s <= 1.0 else 1.0 + d2[e]
    return out


@njit(cache=True)
def link_all(pos, t_frame, frame_no, starts, inv_r, memory, use_velocity, method,
             gain):  # pragma: no cover - numba
    """Link a whole sequence, frame after frame.

    Parameters
    ----------
    pos : ndarray (N, 3)
        Detections, mm, ordered by frame.
    t_frame : ndarray (F,)
        Time of each frame, s.
    frame_no : ndarray of int (F,)
        Frame number of each frame (increasing; gaps count as missed frames).
    starts : ndarray of int (F + 1,)
        Rows ``starts[k]:starts[k + 1]`` of ``pos`` are frame ``k``.
    inv_r : ndarray (3,)
        Inverse search half-axes, 1/mm.
    memory : int
        Frames a track may miss.
    use_velocity : bool
        Predict with the track's last velocity.
    method : int
        :data:`OPTIMAL`, :data:`NEAREST` or :data:`BEST_ESTIMATE`.
    gain : float
        Gain of a link for the assignment (:data:`LINK_GAIN`); twice that for the
        four-frame costs.

    Returns
    -------
    ndarray of int (N,)
        Track id of each detection, numbered in order of first appearance.
    """
    n_all = pos.shape[0]
    nf = frame_no.shape[0]
    pid = np.full(n_all, -1, np.int64)
    max_m = 0
    for k in range(nf):
        max_m = max(max_m, starts[k + 1] - starts[k])
    cap = (memory + 2) * max_m + 1
    last = np.empty((cap, 3))
    prev = np.empty((cap, 3))
    tl = np.empty(cap)
    tp = np.empty(cap)
    npts = np.zeros(cap, np.int64)
    fl = np.empty(cap, np.int64)
    tid = np.empty(cap, np.int64)
    free = np.arange(cap - 1, -1, -1)  # stack of free slots
    n_free = cap
    active = np.empty(cap, np.int64)
    na = 0
    n_tracks = 0
    nxt = np.empty((0, 3))
    nxt_order = np.empty(0, np.int64)
    if nf > 0:
        nxt = pos[starts[0]:starts[1]] * inv_r
        nxt_order = np.argsort(nxt[:, 0])
    for k in range(nf):
        s, e = starts[k], starts[k + 1]
        m = e - s
        fk, tk = frame_no[k], t_frame[k]
        dst, order = nxt, nxt_order
        if k + 1 < nf:
            nxt = pos[starts[k + 1]:starts[k + 2]] * inv_r
            nxt_order = np.argsort(nxt[:, 0])
        c = 0
        for a in range(na):
            sl = active[a]
            if fk - fl[sl] <= memory + 1:
                active[c] = sl
                c += 1
            else:
                free[n_free] = sl
                n_free += 1
        na = c
        src = np.empty((na, 3))
        for a in range(na):
            sl = active[a]
            for d in range(3):
                q = last[sl, d]
                if use_velocity and npts[sl] >= 2:
                    q += (last[sl, d] - prev[sl, d]) / (tl[sl] - tp[sl]) * (tk - tl[sl])
                src[a, d] = q * inv_r[d]
        ii, jj, d2 = candidate_pairs(src, dst, order)
        if method == NEAREST:
            link = greedy(ii, jj, d2, na, m)
        elif method == BEST_ESTIMATE and k + 1 < nf:
            sl_a = active[:na]
            xs = np.empty(nxt.shape[0])
            for q in range(nxt.shape[0]):
                xs[q] = nxt[nxt_order[q], 0]
            cost = best_estimate_costs(ii, jj, d2, last[sl_a], prev[sl_a], npts[sl_a] >= 2,
                                       tl[sl_a], tp[sl_a], pos[s:e], tk, nxt, xs,
                                       nxt_order, t_frame[k + 1], inv_r)
            link = solve_assignment(ii, jj, cost, na, m, 2.0 * gain)
        else:
            link = solve_assignment(ii, jj, d2, na, m, gain)
        taken = np.zeros(m, np.bool_)
        for a in range(na):
            j = link[a]
            if j >= 0:
                sl = active[a]
                taken[j] = True
                for d in range(3):
                    prev[sl, d] = last[sl, d]
                    last[sl, d] = pos[s + j, d]
                tp[sl] = tl[sl]
                tl[sl] = tk
                fl[sl] = fk
                npts[sl] += 1
                pid[s + j] = tid[sl]
        for j in range(m):
            if not taken[j]:
                n_free -= 1
                sl = free[n_free]
                for d in range(3):
                    last[sl, d] = pos[s + j, d]
                tl[sl] = tk
                fl[sl] = fk
                npts[sl] = 1
                tid[sl] = n_tracks
                pid[s + j] = n_tracks
                n_tracks += 1
                active[na] = sl
                na += 1
    return pid
