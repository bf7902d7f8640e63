"""The rejection rules of particle location: which particles are not particles.

Each rule takes the frame's :class:`~plenoptrack.locate.pool.ParticlePool` after
triangulation, dissolves the particles it rejects (their images return to the pool, or
are retired) and returns what it removed; its tuned constants are
:class:`~plenoptrack.locate.params.LocateParams` fields, passed explicitly.

* :func:`drop_weak` -- seen in too few views, or outside the depth limits (Hall (2019)
  ``minNumViews`` and ``zLim``);
* :func:`drop_fragments` -- after deblending, new particles made mostly of images the
  first rounds left (fragments);
* :func:`drop_inconsistent` -- images that are not those of one point (a reprojection
  RMS far above the frame's);
* :func:`drop_merged_ghosts` -- virtual particles triangulated from the merged images of
  other particles;
* :func:`drop_duplicates` -- one particle measured twice;
* :func:`release_overlapped` -- not a rejection: the images a particle shares with
  another's image leave it, where it keeps enough views without them.

A rule works on the *live* particles (rows with images and, where it says so, a
position); the others are left as they are.

References
----------
.. [1] E. M. Hall, Development and uncertainty characterization of 3D particle location
   from refocused and perspective shifted plenoptic images, PhD dissertation, Auburn
   University, 2019.
"""

from __future__ import annotations

import warnings

import numpy as np
from scipy.spatial import cKDTree

from plenoptrack.locate.pool import ParticlePool
from plenoptrack.locate.triangulate import (
    FrameGeometry,
    inconsistency_limit,
    predictions,
    triangulate,
)

__all__ = ["drop_duplicates", "drop_fragments", "drop_inconsistent", "drop_merged_ghosts",
           "drop_weak", "release_overlapped"]


def drop_weak(pool: ParticlePool, frame: FrameGeometry, *, min_views: int,
              depth_margin: float) -> np.ndarray:
    """Dissolve particles seen in fewer than ``min_views`` views, without a position, or
    outside the depth limits by more than ``depth_margin`` times the depth range.

    The images of a particle seen in enough views but outside the depth limits are
    retired, not freed: they are a particle's, one the limits exclude, and clustered
    again they would make it again in every later round (on rigs calibrated to +-10 mm
    with spheres out to 13 mm, the rounds never stopped before ``max_rounds``). The
    images of the others become free for the next round.

    Parameters
    ----------
    pool : ParticlePool
        Particles with images are tested.
    frame : FrameGeometry
        The depth limits ``z_lo_mm .. z_hi_mm``.
    min_views : int
        ``LocateParams.min_views``.
    depth_margin : float
        ``LocateParams.depth_margin`` (fraction of ``z_hi_mm - z_lo_mm``).

    Returns
    -------
    ndarray of int64
        The dissolved particle rows.
    """
    n = (pool.members >= 0).sum(axis=1)
    z = pool.tri.xyz[:, 2] if pool.tri is not None else np.full(len(pool.members), np.nan)
    span = frame.z_hi_mm - frame.z_lo_mm
    weak = (n > 0) & ((n < min_views) | ~np.isfinite(z))
    with np.errstate(invalid="ignore"):
        beyond = (n >= min_views) & ((z < frame.z_lo_mm - depth_margin * span)
                                     | (z > frame.z_hi_mm + depth_margin * span))
    pool.dissolve(np.flatnonzero(weak))
    pool.dissolve(np.flatnonzero(beyond), retire=True)
    return np.flatnonzero(weak | beyond)


def drop_fragments(pool: ParticlePool, rows: np.ndarray, *, min_fraction: float
                   ) -> np.ndarray:
    """Dissolve the particles ``rows`` (new ones, found after deblending) of which less
    than ``min_fraction`` of the images are deblended disc centres.

    What the free images other than the discs could form, the rounds before deblending
    have found already; particles made mostly of them later are fragments.

    Parameters
    ----------
    pool : ParticlePool
        ``pool.images["deblended"]`` marks the disc centres.
    rows : ndarray of int
        Particle rows to test.
    min_fraction : float
        ``LocateParams.min_deblended_fraction``.

    Returns
    -------
    ndarray of int64
        The dissolved particle rows.
    """
    deb = pool.images["deblended"].to_numpy(bool)
    m = pool.members[rows]
    n_img = (m >= 0).sum(axis=1)
    frac = np.where(m >= 0, deb[np.maximum(m, 0)], False).sum(axis=1) / np.maximum(n_img, 1)
    out = rows[(n_img > 0) & (frac < min_fraction)]
    pool.dissolve(out)
    return out


def drop_inconsistent(pool: ParticlePool, frame: FrameGeometry, *, factor: float,
                      floor_pitch: float) -> int:
    """Dissolve particles whose images are not those of one point: a reprojection RMS
    above ``factor`` times the median RMS of the frame's particles, and above
    ``floor_pitch`` microlens pitches.

    The rejection of Table 14 is relative to a particle's own residual scale, so a set of
    images that are uniformly inconsistent (pieces of different particles combined) is
    not caught by it. On the dense simulated fields of ``benchmarks/bench_locate.py``
    true particles reproject within a few times the median and such mixtures well above;
    mixtures that share images with true particles are also removed by
    :func:`drop_duplicates`, and the results there do not depend on ``factor`` between 4
    and 8. A pair of true particles that overlap in every view (deblended discs of partial
    images) can reproject at over 4 times the median: the default 6 keeps them.

    Parameters
    ----------
    pool : ParticlePool
        Live particles (images and a finite RMS) are tested, when there are at least 3.
    frame : FrameGeometry
        ``pitch_mm``, the microlens pitch.
    factor : float
        ``LocateParams.inconsistent_factor`` (inf: none dissolved).
    floor_pitch : float
        ``LocateParams.inconsistent_floor_pitch``.

    Returns
    -------
    int
        The number dissolved.
    """
    limit = inconsistency_limit(pool, factor=factor, floor_mm=floor_pitch * frame.pitch_mm)
    if not np.isfinite(limit):
        return 0
    live = np.flatnonzero((pool.members >= 0).any(axis=1) & np.isfinite(pool.tri.rms))
    bad = live[pool.tri.rms[live] > limit]
    pool.dissolve(bad)
    return len(bad)


def drop_merged_ghosts(pool: ParticlePool, frame: FrameGeometry, *, magnification: float,
                       fraction: float, deblended_fraction: float) -> int:
    """Dissolve virtual particles made of merged images of other particles.

    Where the images of two particles touch in a view they form one region whose centroid
    lies between them; in the views where this happens for both, the merged centroids are
    mutually consistent and can be triangulated as a third, "virtual" particle. Such a
    particle is recognised by its images: (nearly) every one of them lies within the
    predicted image of some other, more confident particle (distance below the sum of the
    two image radii), whereas a real particle, even one partly occluded, keeps clean views
    of its own. A deblended image (a disc centre, :mod:`plenoptrack.locate.deblend`) is a
    measurement of its own particle, and counts as overlapped only when it lies within
    ``deblended_fraction`` of its radius of the other particle's predicted centre in a view
    where that particle holds an image too (a piece of that particle's image, measured
    twice). Particles are tested from the least confident (Eq. 16) up, against the more
    confident ones not yet dissolved.

    Parameters
    ----------
    pool : ParticlePool
        Live particles (images and a position) are tested, when there are at least 2.
    frame : FrameGeometry
        Model, views and confidence normalisation.
    magnification : float
        Nominal magnification (object -> microlens-plane radii).
    fraction : float
        ``LocateParams.ghost_fraction``: particles with more than this fraction of their
        images overlapped are dissolved (1: none).
    deblended_fraction : float
        ``LocateParams.ghost_deblended_fraction``.

    Returns
    -------
    int
        The number dissolved.
    """
    if pool.tri is None:
        return 0
    live, pred, r_p, rad = _live_predictions(pool, frame, magnification)
    if len(live) < 2:
        return 0
    st_img = pool.st
    deblended = pool.images["deblended"].to_numpy(bool)
    conf = frame.confidence_of(pool.tri, live)
    # only particles whose predicted images come near a's images can overlap them: with
    # c the mean predicted centre, s the largest distance of a prediction from it and e
    # the largest distance of one of a's images from its own prediction, a's image in a
    # view is at least |c_a - c_b| - s_a - s_b - e_a from b's prediction there
    m = pool.members[live]
    mine = np.where(m >= 0, st_img[np.maximum(m, 0)].transpose(2, 0, 1), np.nan)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", RuntimeWarning)  # all-NaN rows
        centre = np.nanmean(pred, axis=1)
        spread = np.nanmax(np.hypot(*(pred - centre[:, None, :]).transpose(2, 0, 1)), axis=1)
        err = np.nanmax(np.hypot(*(mine - pred.transpose(2, 0, 1))), axis=1)
        r_own = np.nanmax(np.where(m >= 0, rad[np.maximum(m, 0)], np.nan), axis=1)
    usable = np.isfinite(centre).all(axis=1) & np.isfinite(spread)
    centre = np.where(usable[:, None], centre, 0.0)
    reach = (np.nan_to_num(spread) + np.nanmax(spread[usable], initial=0.0) + np.nan_to_num(err)
             + np.nanmax(r_p[usable], initial=0.0) + np.nan_to_num(r_own))
    tree = cKDTree(centre[usable])
    u_idx = np.flatnonzero(usable)
    conf = np.nan_to_num(conf, nan=-1.0)
    removed = 0
    order = np.argsort(conf)  # least confident first
    alive = np.ones(len(live), dtype=bool)
    for a in order:
        imgs = pool.members[live[a]]
        have = np.flatnonzero(imgs >= 0)
        if not len(have):
            continue
        near_a = (u_idx[tree.query_ball_point(centre[a], reach[a] * (1 + 1e-9) + 1e-12)]
                  if usable[a] else np.arange(len(live)))
        near_a = near_a[alive[near_a] & (near_a != a) & (conf[near_a] > conf[a])]
        others = np.sort(near_a)
        if not len(others):
            continue
        d = np.hypot(*(st_img[imgs[have]][None, :, :] - pred[others][:, have, :]
                       ).transpose(2, 0, 1))
        r_img = rad[imgs[have]][None, :]
        # a merged centroid lies within the other particle's image; a deblended disc
        # centre is a measurement of its own unless it coincides with the other's centre
        # ... and where the other particle holds an image of that view too (else the
        # disc is the only measurement there, not a second one)
        seen = pool.members[live[others]][:, have] >= 0
        near = np.where(deblended[imgs[have]][None, :],
                        (d < deblended_fraction * r_img) & seen,
                        d < r_p[others][:, None] + r_img)
        if near.any(axis=0).mean() > fraction:
            pool.dissolve(live[a:a + 1])
            alive[a] = False
            removed += 1
    return removed


def drop_duplicates(pool: ParticlePool, frame: FrameGeometry, *, magnification: float,
                    fraction: float, floor_px: float, rms_factor: float) -> int:
    """Dissolve particles that are another particle measured twice.

    Two particles whose predicted images nearly coincide (the median over the views of
    the distance between their centres below ``fraction`` of the smaller median image
    radius, or below ``floor_px`` view pixels) are not two physical particles: the far one
    would be hidden behind the near one in every view, and nothing could have measured it.
    Such pairs arise when a particle's images are split between two clusters (noisy
    centroids) or when deblended pieces of one particle's images form a second cluster.
    The one seen in fewer views (then: the larger reprojection RMS) is dissolved, unless
    one reprojects more than ``rms_factor`` times worse than the other: that one is not
    one point but a mixture (the centres of discs fitted over two particles near one line
    of sight, at an intermediate depth, typically seen in more views than either true
    particle); it is dissolved and its images are retired, not offered to the survivor.
    Pairs are searched among particles whose mean predicted centres lie within twice the
    largest median image radius, and taken in order of their rows.

    Parameters
    ----------
    pool : ParticlePool
        Live particles (images and a position) are tested, when there are at least 2.
    frame : FrameGeometry
        Model, views and the view pixel ``step_mm``.
    magnification : float
        Nominal magnification (object -> microlens-plane radii).
    fraction, floor_px : float
        ``LocateParams.duplicate_fraction`` and ``duplicate_floor_px`` (both 0: none).
    rms_factor : float
        ``LocateParams.duplicate_rms_factor`` (inf: no pair is a mixture).

    Returns
    -------
    int
        The number dissolved.
    """
    if pool.tri is None:
        return 0
    live, pred, r_p, _ = _live_predictions(pool, frame, magnification)
    if len(live) < 2:
        return 0
    centre = np.nanmean(pred, axis=1)
    pairs = cKDTree(centre).query_pairs(2.0 * float(np.nanmax(r_p)))
    n_views = (pool.members[live] >= 0).sum(axis=1)
    rms = pool.tri.rms[live]
    gone = np.zeros(len(live), dtype=bool)
    for a, b in sorted(pairs):
        if gone[a] or gone[b]:
            continue
        d = np.nanmedian(np.hypot(*(pred[a] - pred[b]).T))
        if not d < max(fraction * min(r_p[a], r_p[b]), floor_px * frame.step_mm):
            continue
        mixed = max(rms[a], rms[b]) > rms_factor * min(rms[a], rms[b])
        if mixed:
            weak = a if rms[a] > rms[b] else b
        else:
            weak = b if (n_views[a], -rms[a]) >= (n_views[b], -rms[b]) else a
        gone[weak] = True
        # the images of the one that is not one point are merged images of two
        # particles (discs fitted over both): retired, not offered to the survivor
        pool.dissolve(live[weak:weak + 1], retire=mixed)
    return int(gone.sum())


def release_overlapped(pool: ParticlePool, frame: FrameGeometry, *, magnification: float,
                       min_views: int) -> int:
    """Take from each particle its images that touch another particle's image, where it
    keeps at least ``min_views`` views without them, and triangulate it again.

    Where two particles' images touch in a view, thresholding gives one region; a region
    that is not deblended (disc-like enough, or a fit that kept one disc) has its centroid
    between the two, and the particle that holds it is pulled towards the other: on the
    29 MP frame of 500 spheres over |z| <= 13 mm those images made most of the depth
    outliers. Two images touch when the particles' predicted centres in the view lie
    closer than the sum of their median image radii. Deblended disc centres are kept
    (they measure their own particle). The images taken are retired: a merged image
    measures neither particle.

    Parameters
    ----------
    pool : ParticlePool
        Live particles (images and a position) are examined, when there are at least 2.
    frame : FrameGeometry
        Model and views.
    magnification : float
        Nominal magnification (object -> microlens-plane radii).
    min_views : int
        ``LocateParams.min_views``: views a particle must keep.

    Returns
    -------
    int
        The number of particles triangulated again.
    """
    if pool.tri is None:
        return 0
    live, pred, r_p, _ = _live_predictions(pool, frame, magnification)
    if len(live) < 2:
        return 0
    touch = np.zeros(pred.shape[:2], dtype=bool)
    reach = 2.0 * float(np.nanmax(r_p)) if np.isfinite(r_p).any() else 0.0
    for v in range(frame.n_views):
        idx = np.flatnonzero(np.isfinite(pred[:, v]).all(axis=1) & np.isfinite(r_p))
        if len(idx) < 2:
            continue
        pairs = cKDTree(pred[idx, v]).query_pairs(reach, output_type="ndarray")
        if not len(pairs):
            continue
        a, b = idx[pairs[:, 0]], idx[pairs[:, 1]]
        hit = np.hypot(*(pred[a, v] - pred[b, v]).T) < r_p[a] + r_p[b]
        touch[a[hit], v] = True
        touch[b[hit], v] = True
    m = pool.members[live]
    held = m >= 0
    deblended = pool.images["deblended"].to_numpy(bool)
    release = touch & held & ~np.where(held, deblended[np.maximum(m, 0)], False)
    rows = np.flatnonzero(release.any(axis=1) & ((held & ~release).sum(axis=1) >= min_views))
    if not len(rows):
        return 0
    touched = pool.retire(m[rows][release[rows]])
    triangulate(pool, frame, touched, min_views=min_views)
    return len(touched)


def _live_predictions(pool: ParticlePool, frame: FrameGeometry, magnification: float):
    """Particles with a position and images, their predicted image centres in every view
    ``(L, n_views, 2)`` (microlens plane, mm), their median image radius there (mm) and
    the radius of every image (mm)."""
    live = np.flatnonzero((pool.members >= 0).any(axis=1) & np.isfinite(pool.tri.xyz[:, 0]))
    rad = pool.images["radius_mm"].to_numpy(float) * abs(magnification)
    m = pool.members[live]
    r_p = np.nanmedian(np.where(m >= 0, rad[np.maximum(m, 0)], np.nan), axis=1)
    return live, predictions(pool, frame, live), r_p, rad
