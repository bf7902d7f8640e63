"""Particles that are two: pairs of spheres whose images overlap in every view.

Two spheres close to one line of sight (a few tenths of a millimetre apart across it and
millimetres apart along it) give overlapping images in every view. Each view's region
is then the union of two discs, its centroid lies between their centres, and the
centroids of all views triangulate like one point at an intermediate depth -- with an
ordinary reprojection RMS, since the union's centroid moves almost linearly with the
aperture point. Neither sphere is located where it is (1-3 mm off in depth on the
hexagonal 29 MP benchmark rig, ``benchmarks/bench_locate_scaling.py``), and the
per-view deblending (:mod:`plenoptrack.locate.deblend`) does not split such regions: in
one view the second disc lowers the residual by too little to be told from noise.

Seen through all views together the evidence is clear. :func:`split_pairs` fits the
not disc-like images of a particle with two discs under a lenient rule (``gain`` 0.95,
``noise_factor`` 2: :data:`PAIR_GAIN`, :data:`PAIR_NOISE_FACTOR`); a single sphere's
images give two plausible discs in 0-7 of ~55 views, a pair's in 13-32. The
:data:`PAIR_FIRST_VIEWS` least disc-like are fitted first, the others only where
:data:`PAIR_FIRST_SPLITS` of those split. Where at least
``min_views`` views split, the two disc centres of each view are assigned to two points
in space by alternating (a two-means in object space): project both points into every
view, give each the nearer disc, triangulate both (Hall (2019) Table 14, with its
rejection of discrepant views), from a few initial depth separations
(:data:`PAIR_STARTS`). The particle is replaced by the two when both are seen in at
least ``min_views`` views, both are consistent (reprojection RMS within the frame's
limit, :func:`plenoptrack.locate.triangulate.inconsistency_limit`) and their images are
apart (median distance of the projections at least :data:`PAIR_MIN_SEPARATION_PX` view
px, a single image cut in two gives coinciding points; and at least
:data:`PAIR_MIN_DEPTH_DZ` dz apart in depth, as a pair the per-view rule misses is).
The merged regions the discs came from are retired; the particle's other images are
free again, for the adding of missing images (Table 15) to give them to whichever of the
two they fit.

A pair can also hide inside a group the deblending has already split: its two images
are then one disc among the discs of each view's region, the particle is made of such
discs in (nearly) every view, and it sits between the two spheres in depth, pulled
towards the second one (0.6-0.8 dz off on the 29 MP benchmark frames at other seeds,
with the second sphere missed). A particle at least :data:`PAIR_MIN_DISC_FRACTION` of
whose images are discs is examined through them: each disc's region is fitted again
with one disc more than the deblending gave it, starting from the deblending's discs
(``deblend_regions(start=...)``); the old discs are matched to the new ones by nearest
centres, and the new disc no old one took, with the one the particle's own disc took,
are its two discs in that view. The rest is as above.

References
----------
.. [1] E. M. Hall, Development and uncertainty characterization of 3D particle location
   from refocused and perspective shifted plenoptic images, PhD dissertation, Auburn
   University, 2019.
"""

from __future__ import annotations

import warnings

import numpy as np
import pandas as pd

from plenoptrack.locate.deblend import RegionUnits, deblend_regions
from plenoptrack.locate.pool import NO_IMAGE, ParticlePool, Triangulated
from plenoptrack.locate.segment import Segmentation
from plenoptrack.locate.triangulate import FrameGeometry, triangulate

__all__ = ["PAIR_FIRST_DISC_VIEWS", "PAIR_FIRST_SPLITS", "PAIR_FIRST_VIEWS", "PAIR_GAIN",
           "PAIR_MAX_DISCS", "PAIR_MIN_DEPTH_DZ", "PAIR_MIN_DISC_FRACTION",
           "PAIR_MIN_ECCENTRICITY", "PAIR_MIN_POLAR", "PAIR_MIN_SEPARATION_PX",
           "PAIR_NOISE_FACTOR", "PAIR_STARTS", "split_pairs"]

#: The images fitted: a normalised polar moment of inertia of at least this (1 for a
#: disc) ...
PAIR_MIN_POLAR = 1.015
#: ... and an eccentricity of at least this. On the hexagonal 29 MP benchmark frame 95 %
#: of the regions the lenient two-disc fit splits pass both, a quarter of all images do.
PAIR_MIN_ECCENTRICITY = 0.4
#: Two discs replace one when they lower its residual sum of squares below this fraction
#: of it ...
PAIR_GAIN = 0.95
#: ... and the one-disc residual exceeds this many noise expectations.
PAIR_NOISE_FACTOR = 2.0
#: The least disc-like images of a candidate fitted first (by polar moment) ...
PAIR_FIRST_VIEWS = 12
#: ... or this many of the largest, for a particle examined through its discs (a fit
#: of one disc more in a group costs more; on the 29 MP benchmark frames the pairs found
#: yields, ghosts and sigma z are the same as with 12) ...
PAIR_FIRST_DISC_VIEWS = 6
#: ... its other images only when this many of those split. On the hexagonal 29 MP
#: benchmark frame the particles split in the end had 5-12 such splits, 5 % of the
#: others 3 or more; this halves the fits there.
PAIR_FIRST_SPLITS = 3
#: A particle is examined through its discs of the deblending when at least this
#: fraction of its images are such discs (and fewer than ``min_views`` are whole regions
#: that qualify) ...
PAIR_MIN_DISC_FRACTION = 0.8
#: ... in the units the deblending gave fewer discs than this.
PAIR_MAX_DISCS = 5
#: Initial separations in depth of the two points, depth resolutions ``dz``.
PAIR_STARTS = (0.5, 1.0, 2.0)
#: Most rounds of the assignment of disc centres to points and triangulation (it stops
#: once no assignment changes).
PAIR_ITERATIONS = 6
#: Least median distance of the two points' projections, view px ...
PAIR_MIN_SEPARATION_PX = 1.0
#: ... and least depth between them, ``dz``. Two spheres at one depth are as far apart in
#: every view; where the per-view deblending does not split their images, nothing more
#: is seen in all views together, and a fragment or an asymmetric image cut in two gives
#: two points side by side. (The 20 particles split on the two 29 MP benchmark frames were
#: 0.64-5.2 dz deep.)
PAIR_MIN_DEPTH_DZ = 0.5


def split_pairs(pool: ParticlePool, seg: Segmentation, views, frame: FrameGeometry, *,
                units: RegionUnits, radii_mm: tuple[float, float], min_views: int,
                limit_mm: float) -> np.ndarray:
    """Replace the particles that are two spheres by the two (see the module docstring).

    Parameters
    ----------
    pool : ParticlePool
        The frame's particles, triangulated.
    seg : Segmentation
        The segmentation the pool's images come from.
    views : plenoptrack.lightfield.Views
        The views it was made from.
    frame : FrameGeometry
        Calibration and depth geometry of the frame.
    units : RegionUnits
        :func:`plenoptrack.locate.deblend.region_units` of ``seg``.
    radii_mm : (float, float)
        Accepted disc radius, object-space mm.
    min_views : int
        Least views each of the two is seen in, and least views that split.
    limit_mm : float
        Largest reprojection RMS of each of the two, mm.

    Returns
    -------
    ndarray of int
        The new particle rows (two per particle split), triangulated; the pool's images
        gain the disc centres.
    """
    if pool.tri is None or not len(pool.members):
        return np.zeros(0, np.int64)
    cand, unit, keep, first_key, k_unit = _candidates(pool, units, min_views)
    if not len(cand):
        return np.zeros(0, np.int64)
    n_v = pool.n_views
    split_row = np.full(keep.shape, -1, dtype=np.int64)
    found: list[pd.DataFrame] = []
    n_rows = 0

    def fit(sel: np.ndarray) -> None:
        nonlocal n_rows
        d, at = _fit_pairs(pool, seg, views, units, cand, unit, k_unit, sel, radii_mm)
        if len(d):
            ok = at >= 0
            split_row[ok] = at[ok] + n_rows
            found.append(d)
            n_rows += len(d)

    # first the least disc-like images of each candidate; the others of the candidates
    # that split there
    n_first = np.where((k_unit > 0).any(axis=1), PAIR_FIRST_DISC_VIEWS, PAIR_FIRST_VIEWS)
    rank = np.argsort(-np.where(keep, first_key, -np.inf), axis=1, kind="stable")
    first = keep & (np.argsort(rank, axis=1) < n_first[:, None])
    fit(first)
    go = (split_row >= 0).sum(axis=1) >= PAIR_FIRST_SPLITS
    rest = keep & ~first & go[:, None]
    if rest.any():
        fit(rest)
    if not found:
        return np.zeros(0, np.int64)
    discs = pd.concat(found, ignore_index=True)
    enough = (split_row >= 0).sum(axis=1) >= min_views
    cand, split_row = cand[enough], split_row[enough]
    if not len(cand):
        return np.zeros(0, np.int64)
    st = discs[["s_mm", "t_mm"]].to_numpy(float)
    has = split_row >= 0
    a = np.full((len(cand), n_v, 2, 2), np.nan)  # candidate, view, disc, (s, t)
    a[has, 0] = st[split_row[has]]
    a[has, 1] = st[split_row[has] + 1]
    xyz, used, rms, first_disc = _two_means(frame, pool.tri.xyz[cand], a, has)
    # accepted: both seen in enough views, consistent and apart
    sep = _separation(frame, xyz, has)
    ok = ((used.sum(axis=2) >= min_views).all(axis=1) & (rms <= limit_mm).all(axis=1)
          & (sep >= PAIR_MIN_SEPARATION_PX * frame.step_mm)
          & (np.abs(xyz[:, 0, 2] - xyz[:, 1, 2]) >= PAIR_MIN_DEPTH_DZ * frame.dz_mm))
    if not ok.any():
        return np.zeros(0, np.int64)
    return _replace(pool, frame, cand[ok], xyz[ok], discs, split_row[ok], used[ok],
                    first_disc[ok], min_views)


def _candidates(pool: ParticlePool, units: RegionUnits, min_views: int):
    """Live particles with at least ``min_views`` images that may hide a second sphere:
    whole regions of their own that are not disc-like, or discs of the deblending (the
    unit they came from is fitted again with one disc more). Their units ``(C, V)``,
    which to fit, the key of the order they are fitted in (largest first) and the discs
    the deblending gave each unit (0: a whole region)."""
    live = np.flatnonzero((pool.members >= 0).any(axis=1)
                          & np.isfinite(pool.tri.xyz).all(axis=1))
    m = pool.members[live]
    used = m >= 0
    img = np.maximum(m, 0)
    deb = pool.images["deblended"].to_numpy(bool)
    region = pool.images["region"].to_numpy(np.int64)
    label = region[img]
    unit = units.parent[label - 1]
    i = unit - 1
    polar, ecc = (q[i] for q in units.shape())
    k_label = np.bincount(region[deb], minlength=len(units.parent) + 1)  # discs per unit
    whole = (used & ~deb[img] & (label == unit) & (units.n_pieces[i] == 1)
             & (polar >= PAIR_MIN_POLAR) & (ecc >= PAIR_MIN_ECCENTRICITY))  # NaN: False
    k_disc = k_label[unit]
    disc = used & deb[img] & (k_disc < PAIR_MAX_DISCS)
    # a particle is examined through its whole regions where it has enough of them,
    # otherwise through its discs
    by_whole = whole.sum(axis=1) >= min_views
    disc &= (disc.sum(axis=1) >= PAIR_MIN_DISC_FRACTION * used.sum(axis=1))[:, None]
    keep = np.where(by_whole[:, None], whole, disc)
    k_unit = np.where(keep & ~by_whole[:, None], k_disc, 0)
    sel = keep.sum(axis=1) >= min_views
    # which views first: the least disc-like regions; for discs the largest (where a
    # second sphere's image sticks out of the first one's, their disc grows)
    area = np.where(disc, pool.images["area_px"].to_numpy(float)[img], np.nan)
    with np.errstate(invalid="ignore"), warnings.catch_warnings():
        warnings.simplefilter("ignore", RuntimeWarning)
        grown = area / np.nanmedian(area, axis=1, keepdims=True)
    first_key = np.where(by_whole[:, None], polar, grown)
    return live[sel], unit[sel], keep[sel], first_key[sel], k_unit[sel]


def _fit_pairs(pool: ParticlePool, seg: Segmentation, views, units: RegionUnits,
               cand: np.ndarray, unit: np.ndarray, k_unit: np.ndarray, sel: np.ndarray,
               radii_mm: tuple[float, float]) -> tuple[pd.DataFrame, np.ndarray]:
    """Two discs in place of the candidate's image in each selected view.

    A whole region is fitted with two discs; the unit of a deblended disc with one disc
    more than the deblending gave it, and the candidate's two are the new disc left over
    when the old discs are matched to the new ones (nearest centres) and the one its old
    disc matched. Returns the discs (two consecutive rows per split) and, per
    ``(candidate, view)``, the first of them (-1: not split)."""
    at = np.full(sel.shape, -1, dtype=np.int64)
    parts, n = [], 0
    for k in np.unique(k_unit[sel]):
        s = sel & (k_unit == k)
        want = 2 if k == 0 else int(k) + 1
        labels = np.unique(unit[s])
        old = None if k == 0 else _unit_discs(pool, labels, int(k))
        start = None
        if old is not None:
            im = pool.images
            start = np.stack([im["row"].to_numpy(float)[old], im["col"].to_numpy(float)[old],
                              im["radius_mm"].to_numpy(float)[old] / float(seg.mm_per_px)],
                             axis=2).reshape(len(labels), 3 * int(k))
        d = deblend_regions(seg, views, labels, radii_mm=radii_mm, max_components=want,
                            gain=PAIR_GAIN, noise_factor=PAIR_NOISE_FACTOR, units=units,
                            start=start)
        if not len(d):
            continue
        d = d[d["n_components"] == want].sort_values("region", kind="stable",
                                                     ignore_index=True)
        if not len(d):
            continue
        lab = d["region"].to_numpy(np.int64)[0::want]
        c_i, v_i = np.nonzero(s)
        u = unit[c_i, v_i]
        pos = np.minimum(np.searchsorted(lab, u), len(lab) - 1)
        hit = lab[pos] == u
        c_i, v_i, pos, u = c_i[hit], v_i[hit], pos[hit], u[hit]
        rc_new = d[["row", "col"]].to_numpy(float).reshape(-1, want, 2)[pos]  # (S, k+1, 2)
        if old is None:
            pick = np.tile(np.arange(2), (len(c_i), 1))
        else:
            pick = _two_of(pool, pool.members[cand[c_i], v_i],
                           old[np.searchsorted(labels, u)], rc_new)
            ok = pick[:, 0] >= 0
            c_i, v_i, pos, pick = c_i[ok], v_i[ok], pos[ok], pick[ok]
        if not len(c_i):
            continue
        rows = (pos * want)[:, None] + pick  # rows of ``d``
        parts.append(d.iloc[rows.ravel()])
        at[c_i, v_i] = n + 2 * np.arange(len(c_i))
        n += 2 * len(c_i)
    if not parts:
        return pd.DataFrame(), at
    return pd.concat(parts, ignore_index=True), at


def _unit_discs(pool: ParticlePool, labels: np.ndarray, k: int) -> np.ndarray:
    """The pool's rows of the ``k`` discs the deblending gave each unit of ``labels``
    (sorted), ``(len(labels), k)``."""
    region = pool.images["region"].to_numpy(np.int64)
    rows = np.flatnonzero(pool.images["deblended"].to_numpy(bool) & np.isin(region, labels))
    return rows[np.argsort(region[rows], kind="stable")].reshape(len(labels), k)


def _two_of(pool: ParticlePool, own: np.ndarray, old: np.ndarray,
            rc_new: np.ndarray) -> np.ndarray:
    """Which two of the ``k + 1`` new discs of each unit take the place of a particle's
    old disc (pool row ``own``; ``old``: the unit's ``k`` old discs): the old discs are
    matched to the new ones by nearest centres (an optimal assignment), and the particle
    gets the one its old disc matched and the one no old disc did. ``(S, 2)`` indices
    into the new discs; -1 where the particle's disc is not among the old ones."""
    from scipy.optimize import linear_sum_assignment

    rc_old = pool.images[["row", "col"]].to_numpy(float)[old]  # (S, k, 2)
    dist = np.linalg.norm(rc_old[:, :, None, :] - rc_new[:, None, :, :], axis=3)
    k = old.shape[1]
    out = np.full((len(own), 2), -1, dtype=np.int64)
    for j in range(len(own)):
        r_i, c_i = linear_sum_assignment(dist[j])
        mine = c_i[old[j, r_i] == own[j]]
        if len(mine):
            out[j] = mine[0], np.setdiff1d(np.arange(k + 1), c_i)[0]
    return out


def _two_means(frame: FrameGeometry, start: np.ndarray, a: np.ndarray, has: np.ndarray):
    """Two points per candidate from the two disc centres of its split views.

    Returns the points ``(C, 2, 3)``, the views each kept ``(C, 2, V)``, their RMS
    ``(C, 2)`` (mm) and whether a view's first disc went to the first point ``(C, V)``,
    for the best of the starts (lowest summed RMS)."""
    c_n, n_v = has.shape
    n_s = len(PAIR_STARTS)
    half = 0.5 * frame.dz_mm * np.asarray(PAIR_STARTS, float)
    x = np.repeat(start[:, None, None, :], n_s, axis=1).repeat(2, axis=2)  # (C, S, 2, 3)
    x[:, :, 0, 2] += half
    x[:, :, 1, 2] -= half
    uv = np.broadcast_to(frame.uv_views, (c_n, n_s, 2, n_v, 2))
    aa = np.broadcast_to(a[:, None], (c_n, n_s, n_v, 2, 2))
    mask = np.broadcast_to(has[:, None, None, :], (c_n, n_s, 2, n_v))
    pts = c_n * n_s * 2
    last = None
    for _ in range(PAIR_ITERATIONS):
        pr = frame.model.project(np.repeat(x.reshape(-1, 3), n_v, axis=0),
                                 uv.reshape(-1, 2)).reshape(c_n, n_s, 2, n_v, 2)
        keep_order = (_sq(pr[:, :, 0] - aa[..., 0, :]) + _sq(pr[:, :, 1] - aa[..., 1, :])
                      <= _sq(pr[:, :, 0] - aa[..., 1, :]) + _sq(pr[:, :, 1] - aa[..., 0, :]))
        if last is not None and np.array_equal(keep_order, last):
            break  # the assignment is settled: ``x`` is its triangulation
        last = keep_order
        st = np.where(keep_order[..., None, None], aa, aa[..., ::-1, :])  # (C, S, V, 2, 2)
        st = np.moveaxis(st, 3, 2)  # (C, S, 2, V, 2)
        b = frame.model.triangulate_many(  # the views that did not split are NaN in ``a``
            uv.reshape(pts, n_v, 2), st.reshape(pts, n_v, 2), mask.reshape(pts, n_v),
            x0=x.reshape(pts, 3), min_views=3)
        bad = ~np.isfinite(b.xyz).all(axis=1)
        nxt = np.where(bad[:, None], x.reshape(pts, 3), b.xyz)
        x = nxt.reshape(c_n, n_s, 2, 3)
    rms = np.where(np.isfinite(b.rms), b.rms, np.inf).reshape(c_n, n_s, 2)
    used = b.used.reshape(c_n, n_s, 2, n_v)
    best = np.argmin(rms.sum(axis=2), axis=1)
    r = np.arange(c_n)
    return x[r, best], used[r, best], rms[r, best], keep_order[r, best]


def _sq(d: np.ndarray) -> np.ndarray:
    return (d * d).sum(axis=-1)


def _separation(frame: FrameGeometry, xyz: np.ndarray, has: np.ndarray) -> np.ndarray:
    """Median distance of the two points' projections over the split views, mm."""
    c_n, n_v = has.shape
    uv = np.broadcast_to(frame.uv_views, (c_n, 2, n_v, 2)).reshape(-1, 2)
    pr = frame.model.project(np.repeat(xyz.reshape(-1, 3), n_v, axis=0),
                             uv).reshape(c_n, 2, n_v, 2)
    d = np.hypot(*np.moveaxis(pr[:, 0] - pr[:, 1], -1, 0))
    return np.nanmedian(np.where(has, d, np.nan), axis=1)


def _replace(pool: ParticlePool, frame: FrameGeometry, rows: np.ndarray, xyz: np.ndarray,
             discs: pd.DataFrame, split_row: np.ndarray, used: np.ndarray,
             first_disc: np.ndarray, min_views: int) -> np.ndarray:
    """Particles ``rows`` give way to two each (at ``xyz``), made of the disc centres."""

    c_i, v_i = np.nonzero(split_row >= 0)
    d0 = split_row[c_i, v_i]
    # which point each disc went to: disc 0 to point 0 where ``first_disc``
    to0 = first_disc[c_i, v_i]
    disc_rows = np.concatenate([d0, d0 + 1])
    point = np.concatenate([np.where(to0, 0, 1), np.where(to0, 1, 0)])
    cc = np.concatenate([c_i, c_i])
    vv = np.concatenate([v_i, v_i])
    kept = used[cc, point, vv]
    # the merged images the discs replace are retired, the particles' others freed
    old = pool.members[rows[c_i], v_i]
    pool.retire(old[old != NO_IMAGE])
    pool.dissolve(rows)
    start = len(pool.images)
    pool.extend(discs.iloc[disc_rows].reset_index(drop=True))
    new_img = start + np.arange(len(disc_rows))
    labels = np.where(kept, 2 * cc + point, -1)
    new_rows = pool.add_particles(new_img, labels, 2 * len(rows))
    pool.tri = Triangulated.sized(pool.tri, len(pool.members))
    pool.tri.xyz[new_rows] = xyz.reshape(-1, 3)  # the two-means' points as the start
    triangulate(pool, frame, new_rows, min_views=min_views)
    return new_rows
