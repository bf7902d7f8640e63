"""Triangulating particles and adding their missing images (Hall (2019) Tables 14-15).

* :func:`triangulate` -- (re-)triangulate particles through the volumetric calibration;
  the images the rejection of discrepant views drops return to the pool (Table 14);
* :func:`find_missing_images` -- for the particles not seen in every view, the free
  images near their predicted ``(s, t)`` in the views they lack (Table 15); it changes
  nothing, :meth:`Additions.apply` adds them;
* :func:`attach_free` -- both, repeated while images are added;
* :func:`confidence` -- a particle's confidence (Eq. 16).

References
----------
.. [1] E. M. Hall, Development and uncertainty characterization of 3D particle location
   from refocused and perspective shifted plenoptic images, PhD dissertation, Auburn
   University, 2019.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy.spatial import cKDTree

from plenoptrack.calibration import LightFieldModel
from plenoptrack.locate.pool import NO_IMAGE, Owner, ParticlePool, Triangulated

__all__ = ["AddRule", "Additions", "FrameGeometry", "attach_free", "confidence",
           "find_missing_images", "inconsistency_limit", "predictions", "triangulate"]

#: Most passes of adding missing images and re-triangulating in :func:`attach_free`.
MAX_ADD_PASSES = 5


@dataclass(frozen=True)
class FrameGeometry:
    """What every step of locating one frame needs to know of the frame and the model.

    Attributes
    ----------
    model : LightFieldModel
        The volumetric calibration.
    uv_views : ndarray (n_views, 2)
        ``(u, v)`` of each view, main-lens plane mm.
    step_mm : float
        View pixel pitch in the microlens plane, mm.
    pitch_mm : float
        Microlens pitch in the microlens plane, mm (one view pixel on a rectangular
        array, two on a hexagonal one, at the default steps).
    z_lo_mm, z_hi_mm : float
        Depth limits of the search, target frame, mm.
    dz_mm : float
        Depth resolution, mm (the floor of the confidence's ``|z|``).
    """

    model: LightFieldModel
    uv_views: np.ndarray
    step_mm: float
    pitch_mm: float
    z_lo_mm: float
    z_hi_mm: float
    dz_mm: float

    @property
    def n_views(self) -> int:
        return len(self.uv_views)

    def confidence_of(self, tri: Triangulated, rows: np.ndarray) -> np.ndarray:
        """:func:`confidence` of particle ``rows`` (depth normalised by the search range)."""
        depth = max(self.z_hi_mm - self.z_lo_mm, 1e-9)
        return confidence(tri.n_used[rows], self.n_views, tri.d_mm[rows], tri.xyz[rows, 2],
                          depth, self.dz_mm)


def confidence(n_views: np.ndarray, n_possible: int, d_mm: np.ndarray, z_mm: np.ndarray,
               depth_mm: float, floor_mm: float) -> np.ndarray:
    """Hall (2019) Eq. 16: ``C = (n_v / n_p) / (d / z_n)``.

    ``d``: mean distance between measured and calculated ``(s, t)`` over the particle's
    views, mm; ``z_n = |z| / depth``: the depth from the nominal focal plane (Z = 0)
    normalised by the volume depth. ``|z|`` is floored at ``floor_mm`` (the depth
    resolution): the form of Hall (2019) is zero for every particle on the focal plane.

    References
    ----------
    .. [1] E. M. Hall, Development and uncertainty characterization of 3D particle location
       from refocused and perspective shifted plenoptic images, PhD dissertation, Auburn
       University, 2019.
    """
    zn = np.maximum(np.abs(z_mm), floor_mm) / depth_mm
    with np.errstate(divide="ignore", invalid="ignore"):
        c = (np.asarray(n_views, float) / n_possible) * zn / np.maximum(d_mm, 1e-12)
    return c


def triangulate(pool: ParticlePool, frame: FrameGeometry, rows: np.ndarray, *,
                min_views: int) -> None:
    """(Re-)triangulate particles ``rows`` of ``pool`` (Hall (2019) Table 14).

    Particles with fewer than two images are left as they are. A particle triangulated
    before starts from its last position, a new one from the model's depth search. The
    images the rejection of discrepant views drops are freed. Updates ``pool.tri`` (grown
    to every particle row), ``pool.members`` and ``pool.owner``.
    """
    members, owner = pool.members, pool.owner
    p_all, n_v = members.shape
    tri = pool.tri = Triangulated.sized(pool.tri, p_all)
    rows = np.asarray(rows, dtype=np.int64)
    rows = rows[(members[rows] >= 0).sum(axis=1) >= 2]
    if not len(rows):
        return
    m = members[rows]
    mask = m >= 0
    st = np.where(mask[..., None], pool.st[np.maximum(m, 0)], np.nan)
    uv = np.broadcast_to(frame.uv_views, (len(rows), n_v, 2)).copy()
    x0 = tri.xyz[rows].copy()
    cold = ~np.isfinite(x0).all(axis=1)
    if cold.any():
        x0[cold] = frame.model.initial_guess(uv[cold], st[cold], mask[cold])
    b = frame.model.triangulate_many(uv, st, mask, x0=x0, min_views=min(min_views, 3))
    dropped = mask & ~b.used
    owner[m[dropped]] = Owner.FREE
    pr, pv = np.nonzero(dropped)
    pool.rejected.update(zip(rows[pr].tolist(), m[pr, pv].tolist(), strict=True))
    members[rows] = np.where(b.used, m, NO_IMAGE)
    tri.xyz[rows], tri.cov[rows], tri.rms[rows] = b.xyz, b.cov, b.rms
    norm = np.hypot(b.residuals[..., 0], b.residuals[..., 1])
    tri.d_mm[rows] = np.nanmean(np.where(b.used, norm, np.nan), axis=1)
    tri.n_used[rows] = b.used.sum(axis=1)


@dataclass(frozen=True)
class AddRule:
    """When a free image is added to a particle that lacks its view (Table 15).

    Attributes
    ----------
    radius_mm : float
        Allowable distance of the image from the particle's predicted ``(s, t)``,
        microlens plane mm (``LocateParams.add_radius_px`` view pixels).
    rms_factor : float
        The allowable distance is at least this many times the particle's reprojection
        RMS (``LocateParams.add_rms_factor``).
    """

    radius_mm: float
    rms_factor: float
    #: A particle that the additions of one pass leave inconsistent
    #: (:func:`inconsistency_limit` with these: ``LocateParams.inconsistent_factor``,
    #: ``inconsistent_floor_pitch`` in mm), where it was not before, gets them taken back
    #: (:func:`attach_free`); the defaults take nothing back.
    inconsistent_factor: float = np.inf
    inconsistent_floor_mm: float = 0.0


def inconsistency_limit(pool: ParticlePool, *, factor: float, floor_mm: float) -> float:
    """Largest reprojection RMS of a particle whose images are those of one point, mm:
    ``factor`` times the median RMS of the pool's live particles, and at least
    ``floor_mm`` (inf with fewer than 3 live particles or ``factor`` inf).

    The limit of :func:`plenoptrack.locate.filters.drop_inconsistent` and of the
    additions of :func:`attach_free`."""
    if pool.tri is None or not np.isfinite(factor):
        return np.inf
    live = np.flatnonzero((pool.members >= 0).any(axis=1) & np.isfinite(pool.tri.rms))
    if len(live) < 3:
        return np.inf
    return max(factor * float(np.median(pool.tri.rms[live])), floor_mm)


@dataclass(frozen=True)
class Additions:
    """Images to add to particles: image ``image[k]`` to particle ``particle[k]`` in view
    ``view[k]`` (at most one per particle and view; each image once)."""

    particle: np.ndarray
    view: np.ndarray
    image: np.ndarray

    @classmethod
    def none(cls) -> Additions:
        e = np.zeros(0, np.int64)
        return cls(e, e, e)

    def __len__(self) -> int:
        return len(self.image)

    @property
    def rows(self) -> np.ndarray:
        """The particles that gain images, ascending."""
        return np.unique(self.particle)

    def apply(self, pool: ParticlePool) -> None:
        """Add the images to their particles (``pool.members``, ``pool.owner``) and count
        them in ``pool.tri.added``."""
        pool.members[self.particle, self.view] = self.image
        pool.owner[self.image] = self.particle
        np.add.at(pool.tri.added, self.particle, 1)


def predictions(pool: ParticlePool, frame: FrameGeometry, rows: np.ndarray) -> np.ndarray:
    """Projections ``(len(rows), n_views, 2)`` of particles ``rows`` (their last
    triangulated positions) into every view, microlens plane mm.

    Kept in ``pool.predicted``: a particle is projected again only when its position
    changed since (the rounds and add passes re-triangulate a few particles at a time,
    and Table 15 asks for all of them every time).
    """
    xyz = pool.tri.xyz
    n_p, n_v = len(xyz), len(frame.uv_views)
    at, st = pool.predicted if pool.predicted is not None else (np.zeros((0, 3)),
                                                                  np.zeros((0, n_v, 2)))
    if len(at) < n_p:
        at = np.concatenate([at, np.full((n_p - len(at), 3), np.nan)])
        st = np.concatenate([st, np.full((n_p - len(st), n_v, 2), np.nan)])
        pool.predicted = (at, st)
    rows = np.asarray(rows, dtype=np.int64)
    stale = rows[~(at[rows] == xyz[rows]).all(axis=1)]
    if len(stale):
        st[stale] = frame.model.project(np.repeat(xyz[stale], n_v, axis=0),
                                        np.tile(frame.uv_views, (len(stale), 1))
                                        ).reshape(len(stale), n_v, 2)
        at[stale] = xyz[stale]
    return st[rows]


def find_missing_images(pool: ParticlePool, frame: FrameGeometry, rule: AddRule
                        ) -> Additions:
    """Table 15: the free images near the predicted ``(s, t)`` of the views particles lack.

    Particles are served from the most confident down (Eq. 16); an image goes to a
    particle only when it lies within the particle's allowable distance (:class:`AddRule`)
    and no other particle is nearer to it in that view -- by its prediction there, or by
    the image it holds there: otherwise it is the other's image, or the merged image of
    both, and measures neither (a particle's reach grows with its RMS, and merged images
    taken so would pull it further off) -- and never an image this particle's
    triangulation rejected before (``pool.rejected``). ``pool`` is not changed.
    """
    members, tri = pool.members, pool.tri
    free = pool.free
    if not len(free) or not len(members):
        return Additions.none()
    live = np.flatnonzero(np.isfinite(tri.xyz[:, 0]) & ((members >= 0).sum(axis=1) > 0))
    if not len(live):
        return Additions.none()
    conf = frame.confidence_of(tri, live)
    order = live[np.argsort(-np.nan_to_num(conf, nan=-1.0))]
    missing = members[order] < 0  # (L, n_v)
    li, vi = np.nonzero(missing)
    if not len(li):
        return Additions.none()
    pred = predictions(pool, frame, order)[li, vi]
    lim = np.maximum(rule.radius_mm,
                     rule.rms_factor * np.nan_to_num(tri.rms[order[li]], nan=0.0))
    taken = np.zeros(len(pool.owner), dtype=bool)
    rejected = pool.rejected
    out: list[tuple[int, int, int]] = []
    for v in np.unique(vi):  # per view, all predictions at once
        fv = free[pool.view_of[free] == v]
        if not len(fv):
            continue
        sel = np.flatnonzero(vi == v)
        d, k = cKDTree(pool.st[fv]).query(pred[sel], k=1)
        hit = d <= lim[sel]
        if not hit.any():
            continue
        held = np.flatnonzero(members[:, v] >= 0)
        pos = np.concatenate([pred[sel], pool.st[members[held, v]]])
        who = np.concatenate([order[li[sel]], held])
        near_d, near_k = cKDTree(pos).query(pool.st[fv[k[hit]]], k=1)
        for n, kk, dn, nd, nk in zip(sel[hit], k[hit], d[hit], near_d, near_k, strict=True):
            p = int(order[li[n]])
            if who[nk] != p and nd < dn:
                continue
            img = int(fv[kk])
            if taken[img] or (p, img) in rejected:  # by a more confident particle, or
                continue  # rejected by this one's triangulation before
            taken[img] = True
            out.append((p, int(v), img))
    if not out:
        return Additions.none()
    a = np.array(out, dtype=np.int64)
    return Additions(a[:, 0], a[:, 1], a[:, 2])


def attach_free(pool: ParticlePool, frame: FrameGeometry, rule: AddRule, *,
                min_views: int) -> int:
    """Table 15 on the particles located so far: free images near their predicted
    positions in views they lack are added and the particles re-triangulated, repeated
    while images are added (at most :data:`MAX_ADD_PASSES` times). Updates ``pool``;
    returns the number of images added.

    A particle consistent before a pass (reprojection RMS within
    :func:`inconsistency_limit` of ``rule``) that the pass's additions leave
    inconsistent gets them taken back: its images and triangulation are restored, and
    the images added to it go back to the pool, not to be offered to it again
    (``pool.rejected``). A weakly seen particle predicts the views it lacks poorly; where
    its neighbour's images lie there, they were added and carried it off its sphere
    (``benchmarks/bench_locate_scaling.py``: 9-26 times its depth sigma), and the
    rejection rules then dissolved it."""
    n_added = 0
    for _ in range(MAX_ADD_PASSES):
        add = find_missing_images(pool, frame, rule)
        if not len(add):
            break
        rows = add.rows
        limit = inconsistency_limit(pool, factor=rule.inconsistent_factor,
                                    floor_mm=rule.inconsistent_floor_mm)
        before = None
        if np.isfinite(limit):  # the particles as they are, to restore
            before = (pool.members[rows].copy(), pool.tri.take(rows))
        add.apply(pool)
        triangulate(pool, frame, rows, min_views=min_views)
        n = len(add)
        if before is not None:
            members, tri = before
            bad = (pool.tri.rms[rows] > limit) & ~(tri.rms > limit)
            if bad.any():
                n -= _take_back(pool, add, rows[bad], members[bad], tri.take(bad))
        n_added += n
    return n_added


def _take_back(pool: ParticlePool, add: Additions, rows: np.ndarray, members: np.ndarray,
               tri: Triangulated) -> int:
    """Restore particles ``rows`` to ``members`` and ``tri`` (their state before
    ``add``); the images added to them are freed and marked rejected for them. Returns
    the number of additions taken back."""
    sel = np.isin(add.particle, rows)
    pool.rejected.update(zip(add.particle[sel].tolist(), add.image[sel].tolist(),
                             strict=True))
    now = pool.members[rows]
    pool.owner[now[now >= 0]] = Owner.FREE
    held = members >= 0
    pool.members[rows] = members
    pool.owner[members[held]] = np.repeat(rows, held.sum(axis=1))
    pool.tri.put(rows, tri)
    return int(sel.sum())
