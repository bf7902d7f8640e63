"""Clustering of particle images into particles (Hall (2019) Chapter V.B.ii, Table 13).

Every particle image ``(u, v, s_m, t_m)`` (one row of
:func:`plenoptrack.locate.segment.find_particle_images`) is refocused to a set of planes
``alpha`` with Hall (2019) Eq. 14, ``s' = u + (s_m - u) alpha``, ``t' = v + (t_m - v)
alpha``. At the plane nearest a particle's depth its images form a tight cluster; k-means
(scikit-learn's ``KMeans`` computation, k-means++ initialisation, fixed seed, compiled here:
:mod:`plenoptrack.locate._cluster_kernels`) with ``k`` = the largest number of
images in one view finds the clusters, and a cluster smaller than the plane's size
threshold ``T`` is accepted as a particle and its images removed from the planes that
follow. Planes are visited from the smallest to the largest ``T``; then, while images
remain unassigned (particles overlapping in every view where ``k`` counted them), ``k`` is
increased and the planes visited again (the second loop of Hall (2019)). Finally repeated images
from one view in a particle are removed (the one nearest the cluster centre is kept), the
optional shape restriction is applied and particles seen in fewer than ``min_views``
views are dropped.

The size threshold (Hall (2019) Eq. 15)
---------------------------------------
The OCR text of Hall (2019) reads ``T = 1.2 [F/f_n * a_half / (a_s - a_half)]``, which is not
a length of the right size: with ``F/f_n = 26.25`` mm and plane spacings ``|a_s - a_half|``
of ~0.003 it gives ~9 m. The blur of a point focused at ``alpha_p`` seen on the plane
``alpha``: a ray through the aperture point ``u`` meets the plane ``alpha_p`` at the
point's image ``s'_p``, so ``s - u = (s'_p - u) / alpha_p`` and on the plane ``alpha``
``s' = u + (s - u) alpha = s'_p alpha / alpha_p + u (1 - alpha / alpha_p)``: over an
aperture of diameter ``D = F / f_n`` the images spread over
``D |alpha - alpha_p| / alpha_p`` (mm, in ``s'`` units). The largest spread of a particle
that is nearer to the plane ``alpha_s`` than to its neighbours is at the half-way value
``alpha_half``, so

    ``T = 1.2 D |alpha_s - alpha_half| / alpha_half``

(the larger of the two sides; an end plane uses its one neighbour on both sides): the
fraction of Hall (2019) inverted. Checked on the simulator (``tests/test_cluster.py``): the
largest pairwise distance of the true images of a particle projected to a plane is
``D_views |alpha - alpha_p| / alpha_p`` within a few per cent, where ``D_views`` (~0.93 D
for the 97 views of the rig of Hall (2019)) is the extent of the views' effective aperture points,
and so always below ``D |alpha - alpha_p| / alpha_p``; the OCR form is 5 orders of
magnitude larger.

Departures from Hall (2019), to make the result robust and the work bounded
---------------------------------------------------------------------------
* ``k`` at a plane is ``k_factor`` (default :data:`K_FACTOR`, 2) times the largest number
  of *unassigned* images in one view (the rule of Hall (2019), ``k_factor = 1``, applied
  to what is left), plus the increment of the second loop; clusters of one particle split
  by the surplus centres are merged again.
* A cluster larger than ``T`` may still be accepted by trimming at most
  ``trim_fraction`` of its farthest members, and an accepted cluster must be consistent
  with the images of one point (``fit_tol``): members far off the fitted line
  ``s = k u + s0, t = k v + t0`` are released, a cluster mixing two particles is refused.
* Accepted clusters that share few views and together fit under ``T`` at some plane are
  merged as fragments of one particle.
* A cluster is accepted only if it also holds images from at least ``min_views`` views;
  accepting smaller ones would only remove their images from consideration before they
  are dropped at the end.
* Accepted clusters of one plane within ``T`` of each other whose union is still smaller
  than ``T`` are merged (k-means can split a tight cluster in two when it puts one centre
  on two neighbouring particles).
* Large fields are clustered in overlapping spatial tiles (``tile_particles``): k-means
  runs on the images projected into a tile plus a margin of ``4 T_max``; clusters whose
  centre lies in the tile's core are judged. A tight cluster lies entirely in the tile
  holding its centre, so the accepted clusters are those of a global k-means (checked in
  ``benchmarks/bench_segment_cluster.py``) at a fraction of the cost (k-means is
  O(n k) per iteration, and ``k`` grows with the field). Fields with
  ``k <= 1.5 tile_particles`` use one tile, i.e. the global k-means of Hall (2019).
* The second loop stops after ``patience`` increments of ``k`` that accepted nothing, when
  fewer than ``min_views`` views hold unassigned images, or after ``max_extra_k``
  increments (default: the initial ``k``, the bound of Hall (2019), but at most 10). If more than
  ``warn_fraction`` of the images are left unassigned at the end, a ``UserWarning`` gives
  the counts (the field is too dense to cluster reliably).
"""

from __future__ import annotations

import math
import warnings
from dataclasses import dataclass, field

import numpy as np
import pandas as pd

from plenoptrack._shared import regions
from plenoptrack.defaults import MAD_TO_SIGMA
from plenoptrack.errors import PlenoptrackError
from plenoptrack.locate import _cluster_kernels as kernels

__all__ = ["K_FACTOR", "ClusterResult", "cluster_particle_images", "project_to_plane",
           "size_thresholds"]

#: Default ``k_factor``: k-means centres per image of the fullest view (see
#: :func:`cluster_particle_images`).
K_FACTOR = 2.0


@dataclass
class ClusterResult:
    """Result of :func:`cluster_particle_images`.

    Attributes
    ----------
    labels : ndarray of int64, shape (n_images,)
        Particle number of each particle image (row of the input table), ``0 ..
        n_particles - 1``; ``-1`` for unassigned images (in no accepted cluster, or removed
        as a repeated view, by the shape restriction, or with a particle seen in too few
        views).
    n_particles : int
    plane_of_particle : ndarray of int64, shape (n_particles,)
        Index into ``alphas`` of the plane at which each particle's cluster was accepted.
    alphas : ndarray, shape (n_planes,)
        The refocus planes, as given.
    thresholds_mm : ndarray, shape (n_planes,)
        Size threshold ``T`` of each plane (Eq. 15 as derived in the module docstring), mm.
    plane_order : ndarray of int64
        Order in which the planes were visited (increasing ``T``).
    k_initial, k_final : int
        ``k`` of the first plane and the largest ``k`` used.
    n_kmeans : int
        Number of k-means runs (all tiles, planes and passes).
    n_unassigned : int
        Images with label -1.
    n_repeated_removed, n_shape_removed : int
        Images removed as repeated images of one view / by the shape restriction.
    n_merged_fragments : int
        Accepted clusters merged into another as fragments of one particle.
    n_dropped_particles : int
        Accepted clusters dropped for being seen in fewer than ``min_views`` views after
        the removals.
    warnings : list of str
        The messages of any warnings issued.
    """

    labels: np.ndarray
    n_particles: int
    plane_of_particle: np.ndarray
    alphas: np.ndarray
    thresholds_mm: np.ndarray
    plane_order: np.ndarray
    k_initial: int = 0
    k_final: int = 0
    n_kmeans: int = 0
    n_unassigned: int = 0
    n_repeated_removed: int = 0
    n_shape_removed: int = 0
    n_dropped_particles: int = 0
    n_merged_fragments: int = 0
    warnings: list[str] = field(default_factory=list)


def cluster_particle_images(
    images: pd.DataFrame,
    *,
    alphas: np.ndarray,
    aperture_mm: float,
    min_views: int = 10,
    restrict_shape: tuple[float, float] = (math.inf, math.inf),
    seed: int = 0,
    max_extra_k: int | None = None,
    size_factor: float = 1.2,
    n_init: int = 1,
    max_iter: int = 100,
    tile_particles: int = 48,
    patience: int = 3,
    trim_fraction: float = 0.2,
    fit_tol: float | None = 0.1,
    fit_floor_mm: float = 0.0,
    k_factor: float = K_FACTOR,
    warn_fraction: float = 0.1,
) -> ClusterResult:
    """Sort particle images into particles by shifted-plane k-means (Hall (2019) Table 13).

    Parameters
    ----------
    images : DataFrame
        One row per particle image with columns ``view`` (int), ``u_mm, v_mm`` (aperture
        point), ``s_mm, t_mm`` (centroid on the microlens plane), mm; for the shape
        restriction also ``area_px`` (or ``area_mm2``) and ``eccentricity``.
    alphas : array_like, shape (n_planes,)
        Refocus parameters of the clustering planes (Hall (2019): ``numClusterPlanes``
        planes evenly spaced in ``z`` over ``zLim``, ``alpha = ThinLens.alpha_from_z(z)``).
    aperture_mm : float
        Main-lens aperture diameter ``F / f_n``, mm (defaults of Hall (2019): 105 / 4).
    min_views : int
        Smallest number of views a particle must be seen in (Hall (2019) ``minNumViews``, 10).
    restrict_shape : (float, float)
        Largest relative deviation of an image's area and eccentricity from the medians of
        its particle, as fractions (Hall (2019) ``restrictShape``; ``inf`` = no restriction).
    seed : int
        Random state of the k-means++ initialisation.
    max_extra_k : int, optional
        Most increments of ``k`` in the second loop (default: the initial ``k`` as in
        Hall (2019), at most 10).
    size_factor : float
        Allowance multiplying the size threshold (Hall (2019): 1.2).
    n_init, max_iter : int
        k-means restarts and iterations per run.
    tile_particles : int
        Target ``k`` per spatial tile (see module docstring).
    patience : int
        The second loop stops after this many increments of ``k`` without acceptance.
    trim_fraction : float
        A cluster larger than ``T`` is still accepted if removing at most this fraction
        of its members (the farthest from its median) leaves a core smaller than ``T``
        (0: the rule of Hall (2019)).
    k_factor : float
        ``k`` is ``ceil(k_factor * max images in one view)`` (+ the increment of the second
        loop). 1 is the rule of Hall (2019); the default 2 over-segments, and the split
        clusters of one particle are merged again (same-plane merge and fragment merge):
        with exactly ``k`` centres k-means often puts one centre on two particles and two
        on one, which leaves particles unfound (``benchmarks/bench_segment_cluster.py``).
        The locator's last rounds use more (:data:`plenoptrack.locate.pipeline.
        LEFTOVER_K_FACTOR`): among left-over images spread over the field a tight
        cluster's cell otherwise takes in more of them than ``trim_fraction`` allows.
    fit_tol : float or None
        Consistency test of a cluster as the images of *one* point: ``s = k u + s0``,
        ``t = k v + t0`` (a common slope ``k = 1 - 1 / alpha_p``) is fitted; the cluster is
        accepted only if the median residual is at most ``fit_tol * T`` and members with
        residuals above ``max(5 x 1.4826 x median, 4 fit_tol T)`` are released. Two
        particles whose images meet within ``T`` at a plane (common in 1.7 MP frames with
        40 particles) otherwise give one mixed cluster. None: no test (as in Hall (2019)).
    fit_floor_mm : float
        Least consistency tolerance, mm on the microlens plane: the centroid noise does
        not shrink with ``T``, so where the planes are dense in alpha (low magnification)
        ``fit_tol * T`` alone falls below it and rejects true clusters. The locator passes
        half a view pixel.
    warn_fraction : float
        Warn when more than this fraction of the images is left unassigned.

    Returns
    -------
    ClusterResult

    Raises
    ------
    PlenoptrackError
        For missing columns, non-finite coordinates or bad parameters.

    References
    ----------
    .. [1] E. M. Hall, Development and uncertainty characterization of 3D particle location
       from refocused and perspective shifted plenoptic images, PhD dissertation, Auburn
       University, 2019.
    """
    need = ["view", "u_mm", "v_mm", "s_mm", "t_mm"]
    missing = [c for c in need if c not in images.columns]
    if missing:
        raise PlenoptrackError(f"particle-image table lacks column(s) {missing}")
    a = np.atleast_1d(np.asarray(alphas, dtype=float))
    if a.ndim != 1 or not len(a) or not np.all(np.isfinite(a)) or np.any(a <= 0):
        raise PlenoptrackError(f"cluster planes must be positive finite alphas, got {alphas}")
    if len(np.unique(a)) != len(a):
        raise PlenoptrackError("cluster planes must be distinct")
    if not (math.isfinite(aperture_mm) and aperture_mm > 0):
        raise PlenoptrackError(f"aperture diameter must be positive, got {aperture_mm}")
    if min_views < 1 or n_init < 1 or max_iter < 1 or tile_particles < 1 or patience < 1:
        raise PlenoptrackError("min_views, n_init, max_iter, tile_particles and patience "
                               "must be >= 1")
    ra, re = (float(x) for x in restrict_shape)
    if not (ra >= 0 and re >= 0):
        raise PlenoptrackError(f"shape restriction must be >= 0, got {restrict_shape}")
    thr = size_thresholds(a, aperture_mm, size_factor)
    plane_order = np.argsort(thr, kind="stable")
    n = len(images)
    labels = np.full(n, -1, dtype=np.int64)
    res = ClusterResult(labels=labels, n_particles=0, plane_of_particle=np.zeros(0, np.int64),
                        alphas=a, thresholds_mm=thr, plane_order=plane_order)
    if n == 0:
        return res
    view = images["view"].to_numpy(dtype=np.int64)
    uvst = images[["u_mm", "v_mm", "s_mm", "t_mm"]].to_numpy(dtype=float)
    if not np.isfinite(uvst).all():
        raise PlenoptrackError("particle-image coordinates hold NaN or infinite values")
    if view.min() < 0:
        raise PlenoptrackError("view numbers must be >= 0")
    u, v, s, t = uvst.T
    n_views = int(view.max()) + 1
    margin = 4.0 * float(np.max(thr[np.isfinite(thr)])) if np.isfinite(thr).any() else np.inf

    raw_label = np.full(n, -1, dtype=np.int64)  # cluster number before the clean-up
    cluster_plane: list[int] = []

    def k_of(idx: np.ndarray) -> int:
        return int(np.bincount(view[idx], minlength=n_views).max()) if len(idx) else 0

    def visit_planes(extra: int) -> int:
        """One pass over the planes with k = k_remaining + extra; returns # accepted."""
        accepted = 0
        for p in plane_order:
            free = np.flatnonzero(raw_label < 0)
            if len(free) < min_views:
                break
            if len(np.unique(view[free])) < min_views:
                break
            sp, tp = project_to_plane(u[free], v[free], s[free], t[free], a[p])
            P = np.column_stack([sp, tp])
            k_all = int(math.ceil(k_factor * k_of(free))) + extra
            res.k_final = max(res.k_final, k_all)
            if res.k_initial == 0:
                res.k_initial = k_all
            tiles = _tiles(P, k_all, tile_particles, margin)
            for x0, x1, y0, y1 in tiles:
                live = raw_label[free] < 0
                inside = (live & (P[:, 0] >= x0 - margin) & (P[:, 0] < x1 + margin)
                          & (P[:, 1] >= y0 - margin) & (P[:, 1] < y1 + margin))
                loc = np.flatnonzero(inside)
                if len(loc) < min_views:
                    continue
                k = int(math.ceil(k_factor * k_of(free[loc]))) + extra
                lab = _kmeans(P[loc], k, seed, n_init, max_iter)
                res.n_kmeans += 1
                kk = int(lab.max()) + 1
                order, starts = _group(lab, kk)
                xs, ys = P[loc, 0], P[loc, 1]
                n_keep, _ = kernels.trim_clusters(xs, ys, order, starts, thr[p],
                                                  trim_fraction)
                rank = np.empty(len(loc), dtype=np.int64)
                rank[order] = np.arange(len(loc)) - np.repeat(starts[:-1], np.diff(starts))
                core = rank < n_keep[lab]
                cnt = np.bincount(lab, core, minlength=kk)
                cx = np.bincount(lab, xs * core, minlength=kk) / np.maximum(cnt, 1)
                cy = np.bincount(lab, ys * core, minlength=kk) / np.maximum(cnt, 1)
                nv = np.bincount(np.unique((lab * n_views + view[free[loc]])[core]) // n_views,
                                 minlength=kk)
                ok = ((n_keep > 0) & (nv >= min_views) & (cx >= x0) & (cx < x1)
                      & (cy >= y0) & (cy < y1))
                good = np.flatnonzero(ok)
                if not len(good):
                    continue
                members = [order[starts[j]:starts[j] + n_keep[j]] for j in good]
                if fit_tol is not None:
                    gi = free[loc]
                    members = [_consistent_core(mm, order[starts[j]:starts[j + 1]], u[gi],
                                                v[gi], s[gi], t[gi], view[gi],
                                                max(thr[p] * fit_tol, fit_floor_mm),
                                                min_views)
                               for mm, j in zip(members, good, strict=True)]
                    keep_g = [len(mm) > 0 for mm in members]
                    members = [mm for mm, kg in zip(members, keep_g, strict=True) if kg]
                    good = good[np.asarray(keep_g, dtype=bool)]
                    if not len(good):
                        continue
                for g in _merge_split(members, cx[good], cy[good], xs, ys, thr[p]):
                    mem = np.concatenate([members[q] for q in g])
                    raw_label[free[loc[mem]]] = len(cluster_plane)
                    cluster_plane.append(int(p))
                    accepted += 1
        return accepted

    visit_planes(0)
    k0 = res.k_initial
    extra_max = min(k0, 10) if max_extra_k is None else int(max_extra_k)
    idle = 0
    extra = 0
    while extra < extra_max and idle < patience:
        free = np.flatnonzero(raw_label < 0)
        if len(free) < min_views or len(np.unique(view[free])) < min_views:
            break
        extra += 1
        got = visit_planes(extra)
        idle = 0 if got else idle + 1

    # ---- clean-up: fragments, repeated views, shape restriction, min_views
    n_cl = len(cluster_plane)
    plane_arr = np.asarray(cluster_plane, dtype=np.int64)
    lab = raw_label.copy()
    if n_cl > 1:
        tol_of = None if fit_tol is None else np.maximum(thr * fit_tol, fit_floor_mm)
        res.n_merged_fragments = _merge_fragments(lab, plane_arr, view, n_views, u, v, s, t,
                                                  a, thr, aperture_mm, tol_of=tol_of,
                                                  min_views=min_views)
    if n_cl:
        sel = np.flatnonzero(lab >= 0)
        sp, tp = project_to_plane(u[sel], v[sel], s[sel], t[sel], a[plane_arr[lab[sel]]])
        # distance of each image from its cluster's median position at the acceptance plane
        df = pd.DataFrame({"c": lab[sel], "v": view[sel], "x": sp, "y": tp, "i": sel})
        med = df.groupby("c")[["x", "y"]].transform("median")
        df["d"] = np.hypot(df.x - med.x, df.y - med.y)
        df = df.sort_values(["c", "v", "d"], kind="stable")
        rep = df.duplicated(["c", "v"], keep="first").to_numpy()
        lab[df.i.to_numpy()[rep]] = -1
        res.n_repeated_removed = int(rep.sum())
        if math.isfinite(ra) or math.isfinite(re):
            res.n_shape_removed = _restrict_shape(images, lab, ra, re)
        nv = np.zeros(n_cl, dtype=np.int64)
        sel = np.flatnonzero(lab >= 0)
        pairs = np.unique(lab[sel] * n_views + view[sel])
        np.add.at(nv, pairs // n_views, 1)
        keep = nv >= min_views
        res.n_dropped_particles = int((~keep).sum())
        new = np.full(n_cl, -1, dtype=np.int64)
        new[keep] = np.arange(int(keep.sum()))
        lab = np.where(lab >= 0, new[np.maximum(lab, 0)], -1)
        res.plane_of_particle = plane_arr[keep]
    res.labels = lab
    res.n_particles = int(lab.max()) + 1 if n_cl else 0
    res.n_unassigned = int((lab < 0).sum())
    if res.n_unassigned > warn_fraction * n:
        msg = (f"clustering left {res.n_unassigned} of {n} particle images unassigned "
               f"({res.n_particles} particles found, k from {res.k_initial} to {res.k_final}, "
               f"{res.n_kmeans} k-means runs): the particle field may be too dense to "
               "cluster reliably")
        res.warnings.append(msg)
        warnings.warn(msg, UserWarning, stacklevel=2)
    return res


def project_to_plane(u, v, s, t, alpha):
    """Hall (2019) Eq. 14: ``(s', t') = (u + (s - u) alpha, v + (t - v) alpha)``, mm.

    References
    ----------
    .. [1] E. M. Hall, Development and uncertainty characterization of 3D particle location
       from refocused and perspective shifted plenoptic images, PhD dissertation, Auburn
       University, 2019.
    """
    return u + (s - u) * alpha, v + (t - v) * alpha


def size_thresholds(alphas: np.ndarray, aperture_mm: float, factor: float = 1.2) -> np.ndarray:
    """Cluster size threshold ``T`` of each plane (Hall (2019) Eq. 15, corrected), mm.

    Parameters
    ----------
    alphas : array_like, shape (n_planes,)
        Refocus parameters of the planes (any order, distinct).
    aperture_mm : float
        Main-lens aperture diameter ``D = F / f_n``, mm.
    factor : float
        Allowance for experimental error (1.2 in Hall (2019)).

    Returns
    -------
    ndarray, shape (n_planes,)
        ``factor * D * |alpha_s - alpha_half| / alpha_half``, the larger of the two
        half-way points to the neighbouring planes (an end plane mirrors its one
        neighbour). A single plane gets ``inf`` (every cluster is accepted).

    References
    ----------
    .. [1] E. M. Hall, Development and uncertainty characterization of 3D particle location
       from refocused and perspective shifted plenoptic images, PhD dissertation, Auburn
       University, 2019.
    """
    a = np.asarray(alphas, dtype=float)
    n = len(a)
    if n == 1:
        return np.array([np.inf])
    order = np.argsort(a)
    srt = a[order]
    t = np.empty(n)
    for i in range(n):
        halves = []
        if i > 0:
            halves.append(0.5 * (srt[i] + srt[i - 1]))
        if i < n - 1:
            halves.append(0.5 * (srt[i] + srt[i + 1]))
        if len(halves) == 1:  # end plane: mirror the one neighbour
            halves.append(2.0 * srt[i] - halves[0])
        t[i] = max(abs(srt[i] - h) / h for h in halves)
    out = np.empty(n)
    out[order] = factor * float(aperture_mm) * t
    return out


def _kmeans(P: np.ndarray, k: int, seed: int, n_init: int, max_iter: int) -> np.ndarray:
    """Labels of ``KMeans(n_clusters=k, init="k-means++", n_init=n_init,
    random_state=seed, max_iter=max_iter, algorithm="lloyd").fit_predict(P)``.

    The same computation done here step by step as its ``fit`` does it (centring,
    tolerance, the k-means++ seeding of :func:`_kmeanspp_seeds`, single-threaded Lloyd
    runs of :func:`plenoptrack.locate._cluster_kernels.lloyd`, the best of ``n_init``
    runs by inertia as it picks it), without the per-call validation, which for the
    hundreds of small runs of a frame cost more than the clustering, and without
    importing scikit-learn. The labels are scikit-learn's but where rounding decides
    between candidate seeds (:func:`_kmeanspp_seeds`) or between equidistant centres
    (:mod:`plenoptrack.locate._cluster_kernels`)."""
    if k >= len(P):
        return np.arange(len(P), dtype=np.int64)
    if k <= 1:
        return np.zeros(len(P), dtype=np.int64)
    X = np.array(P, dtype=np.float64, order="C")
    tol = float(np.mean(np.var(X, axis=0)) * 1e-4)  # sklearn _tolerance(X, 1e-4)
    X -= X.mean(axis=0)
    rs = np.random.RandomState(seed)
    best, best_inertia = None, math.inf
    for _ in range(n_init):
        centres = X[_kmeanspp_seeds(X, k, rs)]
        labels, inertia, _, _ = kernels.lloyd(X, centres, max_iter, tol)
        if best is None or (inertia < best_inertia and not _same_clustering(labels, best, k)):
            best, best_inertia = labels, inertia
    return best


def _kmeanspp_seeds(X: np.ndarray, k: int, seed: int | np.random.RandomState) -> np.ndarray:
    """Indices into ``X`` of scikit-learn's k-means++ seeds for ``KMeans(n_clusters=k,
    random_state=seed)`` (unit weights), ``X`` (n, d) centred as its ``fit`` centres
    the data.

    The steps of its ``_kmeans_plusplus`` (greedy, ``2 + log k`` candidates per centre)
    with the same draws from ``RandomState(seed)`` (or from the given ``RandomState``,
    which is advanced as scikit-learn advances its own between the ``n_init`` runs),
    compiled (:func:`plenoptrack.locate._cluster_kernels.kmeanspp_kernel`): the
    per-centre NumPy calls cost more than the arithmetic for the small tiles here. The
    distances are summed in another order than its BLAS products, so a choice between
    candidates of equal potential up to rounding may differ; candidates at the same
    coordinates (duplicated points) are told apart as it does, by their order."""
    n = len(X)
    trials = 2 + int(np.log(k))
    rs = seed if isinstance(seed, np.random.RandomState) else np.random.RandomState(seed)
    first = rs.choice(n, p=np.full(n, 1.0 / n))
    u = rs.uniform(size=(max(k - 1, 0), trials))
    xx = np.einsum("ij,ij->i", X, X)  # sklearn row_norms(X, squared=True)
    return kernels.kmeanspp_kernel(np.ascontiguousarray(X, dtype=np.float64), xx, int(first),
                                   u, int(k))


def _same_clustering(a: np.ndarray, b: np.ndarray, k: int) -> bool:
    """scikit-learn's ``_is_same_clustering``: every label of ``a`` maps to one label of
    ``b``."""
    return len(np.unique(a * k + b)) == len(np.unique(a))


def _tiles(P: np.ndarray, k: int, tile_particles: int, margin: float):
    """Core boxes (x0, x1, y0, y1) tiling the bounding box of ``P`` into about
    ``k / tile_particles`` tiles; a single tile (everything) for small ``k``."""
    lo, hi = P.min(axis=0), P.max(axis=0)
    n_t = k / float(tile_particles)
    if n_t <= 1.5:
        return [(-np.inf, np.inf, -np.inf, np.inf)]
    w, h = max(hi[0] - lo[0], 1e-9), max(hi[1] - lo[1], 1e-9)
    nx = max(1, int(round(math.sqrt(n_t * w / h))))
    ny = max(1, int(round(n_t / nx)))
    xs = np.linspace(lo[0], hi[0], nx + 1)
    ys = np.linspace(lo[1], hi[1], ny + 1)
    xs[0], xs[-1], ys[0], ys[-1] = -np.inf, np.inf, -np.inf, np.inf
    return [(xs[i], xs[i + 1], ys[j], ys[j + 1]) for j in range(ny) for i in range(nx)]


def _group(labels: np.ndarray, k: int):
    order = np.argsort(labels, kind="stable")
    counts = np.bincount(labels, minlength=k)
    starts = np.concatenate([[0], np.cumsum(counts)]).astype(np.int64)
    return order.astype(np.int64), starts


def _consistent_core(mem, full, u, v, s, t, view, tol, min_views):
    """Members of a cluster consistent with one point (see ``fit_tol``); empty if the
    cluster is not one particle or too few views remain. The line is fitted to the core
    ``mem``; members of the whole cluster ``full`` (trimmed ones included) within the
    release residual are kept."""
    uu, vv, ss, tt = u[mem], v[mem], s[mem], t[mem]
    mu, mv, ms, mt = uu.mean(), vv.mean(), ss.mean(), tt.mean()
    cu, cv, cs, ct = uu - mu, vv - mv, ss - ms, tt - mt
    den = float(cu @ cu + cv @ cv)
    k = float(cu @ cs + cv @ ct) / den if den > 0 else 0.0
    med = float(np.median(np.hypot(cs - k * cu, ct - k * cv)))
    if med > tol:
        return mem[:0]
    res = np.hypot(s[full] - ms - k * (u[full] - mu), t[full] - mt - k * (v[full] - mv))
    core = full[res <= max(5.0 * MAD_TO_SIGMA * med, 4.0 * tol)]
    if len(np.unique(view[core])) < min_views:
        return mem[:0]
    return core


def _merge_split(members, cx, cy, xs, ys, T):
    """Group accepted clusters of one k-means run whose centres are within ``T`` and whose
    union is still smaller than ``T`` (one particle split in two by k-means). Returns
    lists of indices into ``members``."""
    n = len(members)
    if n < 2:
        return [[q] for q in range(n)]
    from scipy.spatial import cKDTree

    pairs = cKDTree(np.column_stack([cx, cy])).query_pairs(T, output_type="ndarray")
    parent = np.arange(n, dtype=np.int64)  # union-find forest of the clusters

    for i, j in pairs:
        ri, rj = regions.find_root(parent, int(i)), regions.find_root(parent, int(j))
        if ri == rj:
            continue
        mem = np.concatenate([members[q] for q in range(n)
                              if regions.find_root(parent, q) in (ri, rj)])
        px, py = xs[mem], ys[mem]
        d2 = (px[:, None] - px[None]) ** 2 + (py[:, None] - py[None]) ** 2
        if math.sqrt(float(d2.max())) < T:
            parent[max(ri, rj)] = min(ri, rj)
    groups: dict[int, list[int]] = {}
    for q in range(n):
        groups.setdefault(regions.find_root(parent, q), []).append(q)
    return list(groups.values())


def _merge_fragments(lab, plane_arr, view, n_views, u, v, s, t, alphas, thr, aperture_mm,
                     max_overlap=0.2, tol_of=None, min_views=1):
    """Merge accepted clusters that are fragments of one particle; returns how many.

    k-means can cut the images of one particle in two, each part tight enough (and seen
    in enough views) to be accepted, at the same or at different planes. Two clusters
    are merged when they share few views (at most ``max_overlap`` of the smaller one's)
    and their union is one particle: smaller than ``T`` at some plane, or (``tol_of``,
    the consistency tolerance of each plane, mm) at least 90 % of it consistent with one
    point by the test the clusters were accepted by (:func:`_consistent_core`, at the
    larger tolerance of their two planes). The second test catches the particles whose
    images at the nearest plane spread wider than ``T`` -- the planes' thin-lens spacing
    is nominal, and on a rig whose calibration departs from it (the rectangular M -0.4
    bench rig, particles near the ends of the depth range) such particles were cut in
    halves that were both dropped. ``lab`` (cluster numbers, -1 none) is updated in
    place; ``plane_arr`` keeps the plane of the surviving (larger) cluster."""
    n_cl = len(plane_arr)
    sel = np.flatnonzero(lab >= 0)
    members = [[] for _ in range(n_cl)]
    for i, c in zip(sel, lab[sel], strict=True):
        members[c].append(i)
    members = [np.asarray(m, dtype=np.int64) for m in members]
    med = np.array([[np.median(s[m]), np.median(t[m])] for m in members])
    reach = float(aperture_mm) * float(np.max(np.abs(1.0 - 1.0 / alphas))) * 2.0 + 2.0 * float(
        np.max(thr[np.isfinite(thr)], initial=0.0))
    from scipy.spatial import cKDTree

    pairs = cKDTree(med).query_pairs(reach, output_type="ndarray")
    if not len(pairs):
        return 0
    vsets = [set(view[m].tolist()) for m in members]
    parent = np.arange(n_cl, dtype=np.int64)  # union-find forest of the clusters

    merged = 0
    for i, j in pairs:
        ri, rj = regions.find_root(parent, int(i)), regions.find_root(parent, int(j))
        if ri == rj:
            continue
        a_set, b_set = vsets[ri], vsets[rj]
        if len(a_set & b_set) > max_overlap * min(len(a_set), len(b_set)):
            continue
        mem = np.concatenate([members[ri], members[rj]])
        fits = False
        for p in range(len(alphas)):
            sp, tp = project_to_plane(u[mem], v[mem], s[mem], t[mem], alphas[p])
            d2 = (sp[:, None] - sp[None]) ** 2 + (tp[:, None] - tp[None]) ** 2
            if math.sqrt(float(d2.max())) < thr[p]:
                fits = True
                break
        if not fits and tol_of is not None:
            # the union is one point's images by the consistency test of the clusters
            tol = float(max(tol_of[plane_arr[ri]], tol_of[plane_arr[rj]]))
            core = _consistent_core(mem, mem, u, v, s, t, view, tol, min_views)
            fits = len(core) >= 0.9 * len(mem)
        if not fits:
            continue
        keep, drop = (ri, rj) if len(members[ri]) >= len(members[rj]) else (rj, ri)
        parent[drop] = keep
        members[keep] = mem
        vsets[keep] = a_set | b_set
        merged += 1
    root = np.array([regions.find_root(parent, c) for c in range(n_cl)])
    lab[sel] = root[lab[sel]]
    return merged


def _restrict_shape(images: pd.DataFrame, lab: np.ndarray, ra: float, re: float) -> int:
    """Set to -1 the images whose area / eccentricity deviate from their particle's
    medians by more than the fractions ``ra`` / ``re``; returns how many."""
    area_col = "area_px" if "area_px" in images.columns else "area_mm2"
    for c in (area_col, "eccentricity"):
        if c not in images.columns:
            raise PlenoptrackError(f"shape restriction needs column {c!r}")
    sel = np.flatnonzero(lab >= 0)
    if not len(sel):
        return 0
    area = images[area_col].to_numpy(dtype=float)[sel]
    ecc = images["eccentricity"].to_numpy(dtype=float)[sel]
    c = lab[sel]
    df = pd.DataFrame({"c": c, "a": area, "e": ecc})
    ma = df.groupby("c").a.transform("median").to_numpy()
    me = df.groupby("c").e.transform("median").to_numpy()
    bad = np.zeros(len(sel), dtype=bool)
    if math.isfinite(ra):
        bad |= (area < ma * (1 - ra)) | (area > ma * (1 + ra))
    if math.isfinite(re):
        bad |= (ecc < me * (1 - re)) | (ecc > me * (1 + re))
    lab[sel[bad]] = -1
    return int(bad.sum())
