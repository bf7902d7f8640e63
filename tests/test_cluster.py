"""Shifted-plane k-means clustering (Hall (2019) Table 13) against ground truth.

Two kinds of input: particle images found by :func:`find_particle_images` in simulated
backlit sphere fields (800 x 600 px rig, the optics of Hall (2019), undistorted), and
synthetic tables of exact thin-lens projections plus centroid noise (no segmentation
effects).
"""

from __future__ import annotations

import math
import time
import warnings

import numpy as np
import pandas as pd
import pytest
from scipy.spatial import cKDTree

from plenoptrack.camera import ThinLens
from plenoptrack.errors import PlenoptrackError
from plenoptrack.lightfield import decode, perspective_views, view_offsets
from plenoptrack.locate.cluster import (
    cluster_particle_images,
    project_to_plane,
    size_thresholds,
)
from plenoptrack.locate.segment import find_particle_images
from plenoptrack.simulate import (
    SphereField,
    random_spheres,
    render,
    small_camera,
)

F, FNUM = 105.0, 4.0
D = F / FNUM
TL = ThinLens(F, -0.5)
ALPHAS = TL.alpha_from_z(np.linspace(-20, 20, 10))


@pytest.fixture(scope="module")
def rig(ideal_rig_800x600):
    return ideal_rig_800x600


def simulate(rig, table, seed):
    """Particle images of a rendered field and the true sphere of each (-1: none or
    ambiguous, i.e. another sphere's image is within 4 px). The segmentation of Hall
    (2019) (no splitting of merged regions): the clustering alone is under test."""
    cam, g, white = rig
    r = render(cam, SphereField(table, backlit=True), rays_per_pixel=16, noise=True, seed=seed)
    views = perspective_views(decode(r.image, g, white=white))
    truth = r.truth["spheres"]
    df = find_particle_images(views, split_merged=False)
    uv = views.uv_mm  # effective aperture points (checked in tests/test_segment.py)
    tid = np.full(len(df), -1)
    for m in range(views.n_views):
        sel = np.flatnonzero(df.view.to_numpy() == m)
        if not len(sel):
            continue
        s, t = TL.object_to_lightfield(truth.x_cam_mm.to_numpy(), truth.y_cam_mm.to_numpy(),
                                       truth.z_cam_mm.to_numpy(), uv[m, 0], uv[m, 1])
        rc = np.column_stack(views.pixel_of_st(s, t))
        d, k = cKDTree(rc).query(df[["row", "col"]].to_numpy()[sel], k=min(2, len(rc)))
        d, k = d.reshape(len(sel), -1), k.reshape(len(sel), -1)
        far = d[:, 1] > 4.0 if d.shape[1] > 1 else np.ones(len(sel), bool)
        tid[sel] = np.where((d[:, 0] < 1.0) & far, k[:, 0], -1)
    return df, tid, truth


def score(labels, tid, view, min_views=12):
    """Purity (members that are the cluster's particle, among members with a truth),
    particles found exactly once, image completeness, ghost clusters."""
    found: dict[int, list[int]] = {}
    good = tot = ghosts = 0
    for c in range(labels.max() + 1):
        ids = tid[(labels == c) & (tid >= 0)]
        if not len(ids):
            ghosts += 1
            continue
        vals, cnt = np.unique(ids, return_counts=True)
        good += cnt.max()
        tot += len(ids)
        found.setdefault(int(vals[np.argmax(cnt)]), []).append(c)
    nv = pd.Series(view[tid >= 0]).groupby(tid[tid >= 0]).nunique()
    eligible = nv[nv >= min_views].index
    once = [len(found.get(int(i), [])) == 1 for i in eligible]
    ok = n_img = 0
    for i in eligible:
        m = tid == i
        n_img += m.sum()
        if int(i) in found:
            ok += np.sum(labels[m] == found[int(i)][0])
    return good / max(tot, 1), float(np.mean(once)), ok / max(n_img, 1), ghosts, len(eligible)


@pytest.mark.parametrize("seed", [1, 2])
def test_simulated_field_purity_completeness(rig, seed):
    """12 spheres 0.5-1 mm, |z| <= 15 mm, in a 7.6 x 5.6 mm field (images overlap in some
    views): every sphere seen in >= 12 views gets exactly one cluster, >= 98 % of the
    members of the clusters are the cluster's own images and >= 98 % of each sphere's
    images end in its cluster (measured 100 / 100 / 99.8-100 %)."""
    table = random_spheres(12, ((-3.8, 3.8), (-2.8, 2.8), (-15, 15)), seed=seed,
                           min_separation=0.1)
    df, tid, _ = simulate(rig, table, seed)
    res = cluster_particle_images(df, alphas=ALPHAS, aperture_mm=D)
    purity, once, completeness, ghosts, n_el = score(res.labels, tid, df.view.to_numpy())
    assert n_el >= 10
    assert once == 1.0
    assert purity >= 0.98 and completeness >= 0.98
    assert ghosts == 0
    assert not res.warnings
    # every particle is seen in >= min_views views and has one image per view
    for c in range(res.n_particles):
        v = df.view.to_numpy()[res.labels == c]
        assert len(v) == len(np.unique(v)) >= 10


def test_size_threshold_against_simulator(rig):
    """Eq. 15 as derived: the true images of a particle at alpha_p projected to a plane
    alpha spread over D_views |alpha - alpha_p| / alpha_p, always below
    D |alpha - alpha_p| / alpha_p (measured ratio 0.89-0.94), while the OCR text's
    F/f_n * a_half / (a_s - a_half) is metres."""
    table = pd.DataFrame({"x_mm": [-2.0, 2.0, 0.0], "y_mm": [-1.5, 1.0, 0.5],
                          "z_mm": [-12.0, 6.0, 14.0], "diameter_mm": [0.6, 0.7, 0.6]})
    df, tid, truth = simulate(rig, table, 11)
    ratios = []
    for i in range(len(truth)):
        m = tid == i
        assert m.sum() > 40
        ap = float(TL.alpha_from_z(truth.z_cam_mm.iloc[i]))
        for a in np.linspace(0.97, 1.03, 7):
            pred = D * abs(a - ap) / ap
            if pred < 0.05:
                continue
            sp, tp = project_to_plane(df.u_mm.to_numpy()[m], df.v_mm.to_numpy()[m],
                                      df.s_mm.to_numpy()[m], df.t_mm.to_numpy()[m], a)
            P = np.column_stack([sp, tp])
            size = np.sqrt(((P[:, None] - P[None]) ** 2).sum(-1)).max()
            ratios.append(size / pred)
    ratios = np.array(ratios)
    assert len(ratios) > 10
    assert ratios.max() < 1.0 and ratios.min() > 0.8
    # the thresholds: 1.2 D |a_s - a_half| / a_half, ~0.1 mm here; the OCR form is ~1e4 mm
    thr = size_thresholds(ALPHAS, D)
    a = np.sort(ALPHAS)
    half = 0.5 * (a[4] + a[5])
    assert thr[np.argsort(ALPHAS)][4] >= 1.2 * D * abs(a[4] - half) / half - 1e-12
    assert 0.05 < thr.min() and thr.max() < 0.2
    assert D * half / abs(a[4] - half) > 1000.0


def test_occlusion_both_particles_found(rig):
    """Two spheres on nearly the same line of sight 16 mm apart in depth: their images
    merge in the central views, separate in the outer ones; both are clustered, each
    from its own images."""
    table = pd.DataFrame({"x_mm": [0.0, 0.4, -2.5], "y_mm": [0.0, 0.1, 1.5],
                          "z_mm": [-10.0, 10.0, 0.0], "diameter_mm": [0.5, 0.5, 0.8]})
    df, tid, _ = simulate(rig, table, 12)
    # the pair is not seen separately in every view
    for i in (0, 1):
        assert 12 <= len(np.unique(df.view.to_numpy()[tid == i])) < 90
    res = cluster_particle_images(df, alphas=ALPHAS, aperture_mm=D)
    purity, once, completeness, ghosts, _ = score(res.labels, tid, df.view.to_numpy())
    assert once == 1.0 and purity >= 0.98 and completeness >= 0.98
    # at most one extra cluster, made of the merged images of the pair only (its
    # centroids lie on a line too; the triangulation must judge it)
    assert res.n_particles - 3 == ghosts <= 1


def synthetic(n, *, seed=0, half_width=(8.0, 5.0), z=(-15.0, 15.0), noise_mm=0.002,
              samples1d=11):
    """Exact thin-lens particle images of n points in all views (+ Gaussian noise)."""
    rng = np.random.default_rng(seed)
    x = rng.uniform(-half_width[0], half_width[0], n)
    y = rng.uniform(-half_width[1], half_width[1], n)
    zz = rng.uniform(*z, n)
    cam = small_camera()
    uv = -view_offsets(samples1d) * cam.uv_per_pixel_mm
    uv = uv[np.hypot(uv[:, 0], uv[:, 1]) < 0.5 * D]
    nv = len(uv)
    pid = np.repeat(np.arange(n), nv)
    view = np.tile(np.arange(nv), n)
    s, t = TL.object_to_lightfield(x[pid], y[pid], zz[pid], uv[view, 0], uv[view, 1])
    s = s + rng.normal(0, noise_mm, len(s))
    t = t + rng.normal(0, noise_mm, len(t))
    df = pd.DataFrame({"view": view, "u_mm": uv[view, 0], "v_mm": uv[view, 1], "s_mm": s,
                       "t_mm": t, "area_px": rng.normal(40, 2, len(s)),
                       "eccentricity": rng.uniform(0.1, 0.2, len(s))})
    return df, pid


def test_synthetic_exact_recovery_shape_and_min_views():
    """40 particles, exact projections: every particle recovered exactly; the shape
    restriction removes images of abnormal area; particles seen in too few views are
    dropped."""
    df, pid = synthetic(40, seed=3)
    t0 = time.perf_counter()
    res = cluster_particle_images(df, alphas=ALPHAS, aperture_mm=D)
    elapsed = time.perf_counter() - t0
    assert res.n_particles == 40
    # one cluster per particle (a few images of particles whose images coincide within
    # ~1 view px in some views may swap)
    purity, once, completeness, ghosts, _ = score(res.labels, pid, df.view.to_numpy())
    assert once == 1.0 and ghosts == 0
    assert purity >= 0.99 and completeness >= 0.98
    assert elapsed < 10  # generous; the benchmark measures ~0.05 s
    # shape restriction: images with twice the area are removed from their particle
    big = np.zeros(len(df), bool)
    big[::37] = True
    df2 = df.copy()
    df2.loc[big, "area_px"] *= 2.0
    res2 = cluster_particle_images(df2, alphas=ALPHAS, aperture_mm=D,
                                   restrict_shape=(0.3, math.inf))
    assert np.all(res2.labels[big] == -1)
    assert res2.n_shape_removed >= 0.95 * big.sum()
    assert np.sum(res2.labels[~big] >= 0) >= 0.98 * np.sum(~big)
    # min_views: keep particle 0 in only 8 views
    drop = (pid == 0) & (df.view.to_numpy() >= 8)
    res3 = cluster_particle_images(df[~drop].reset_index(drop=True), alphas=ALPHAS,
                                   aperture_mm=D, min_views=10)
    assert res3.n_particles == 39
    assert np.all(res3.labels[pid[~drop] == 0] == -1)


def test_empty_and_bad_input():
    df, _ = synthetic(0)
    res = cluster_particle_images(df, alphas=ALPHAS, aperture_mm=D)
    assert res.n_particles == 0 and len(res.labels) == 0
    with pytest.raises(PlenoptrackError):
        cluster_particle_images(df.drop(columns="s_mm"), alphas=ALPHAS, aperture_mm=D)
    with pytest.raises(PlenoptrackError):
        cluster_particle_images(df, alphas=[1.0, 1.0], aperture_mm=D)
    with pytest.raises(PlenoptrackError):
        cluster_particle_images(df, alphas=ALPHAS, aperture_mm=-1.0)


def test_dense_field_warns_and_is_bounded():
    """120 particles in a 1 x 1 mm column: too dense to cluster; a warning with the
    counts comes back in bounded time."""
    df, _ = synthetic(120, seed=4, half_width=(0.5, 0.5))
    t0 = time.perf_counter()
    with warnings.catch_warnings(record=True) as w:
        warnings.simplefilter("always")
        res = cluster_particle_images(df, alphas=ALPHAS, aperture_mm=D)
    assert time.perf_counter() - t0 < 60
    msgs = [str(x.message) for x in w if issubclass(x.category, UserWarning)]
    assert any("unassigned" in m and f"of {len(df)}" in m for m in msgs)
    assert res.warnings and res.n_unassigned > 0.1 * len(df)


# ---- the compiled Lloyd iterations against scikit-learn (the oracle, public API only)


def _kmeans_inputs(monkeypatch, scenes):
    """The ``(P, k, seed, max_iter)`` of every k-means run of
    :func:`cluster_particle_images` on the given particle-image tables."""
    from plenoptrack.locate import cluster as cluster_mod

    runs = []
    real = cluster_mod._kmeans

    def record(P, k, seed, n_init, max_iter):
        runs.append((np.array(P, dtype=float), k, seed, max_iter))
        return real(P, k, seed, n_init, max_iter)

    monkeypatch.setattr(cluster_mod, "_kmeans", record)
    for df in scenes:
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")
            cluster_particle_images(df, alphas=ALPHAS, aperture_mm=D)
    monkeypatch.undo()
    return [r for r in runs if 1 < r[1] < len(r[0])]


def _sklearn_lloyd(P, init, max_iter):
    """``KMeans(init=init, n_init=1, algorithm="lloyd")`` fitted on ``P``, one thread."""
    from sklearn.cluster import KMeans
    from threadpoolctl import threadpool_limits

    with warnings.catch_warnings(), threadpool_limits(limits=1):
        warnings.simplefilter("ignore")  # ConvergenceWarning for duplicated points
        return KMeans(n_clusters=len(init), init=init, n_init=1, algorithm="lloyd",
                      max_iter=max_iter).fit(P)


def _ours(P, init, max_iter):
    """The compiled run on ``P`` centred as ``KMeans.fit`` centres it (and as ``_kmeans``
    does), with scikit-learn's tolerance; centres returned in the frame of ``P``."""
    from plenoptrack.locate._cluster_kernels import lloyd

    X = np.array(P, dtype=np.float64, order="C")
    tol = float(np.mean(np.var(X, axis=0)) * 1e-4)
    mean = X.mean(axis=0)
    X -= mean
    labels, inertia, centres, n_iter = lloyd(X, init - mean, max_iter, tol)
    return labels, inertia, centres + mean, n_iter


def _check_equal(P, init, max_iter):
    ref = _sklearn_lloyd(P, init, max_iter)
    labels, inertia, centres, n_iter = _ours(P, init, max_iter)
    assert np.array_equal(labels, ref.labels_)
    assert abs(inertia - ref.inertia_) <= 1e-9 * max(ref.inertia_, 1e-300)
    assert n_iter == ref.n_iter_
    np.testing.assert_allclose(centres, ref.cluster_centers_, rtol=0, atol=1e-12)


def test_lloyd_equals_sklearn_on_scene_inputs(rig, monkeypatch):
    """Every k-means run of the clustering of the test scenes (two synthetic fields, one
    of them too dense to cluster, and a rendered one), started from the k-means++ seeds
    ``_kmeans`` draws: the compiled Lloyd run gives scikit-learn's labels, iteration
    count, centres and inertia (measured: equal to the last bit)."""
    from plenoptrack.locate.cluster import _kmeanspp_seeds

    table = random_spheres(12, ((-3.8, 3.8), (-2.8, 2.8), (-15, 15)), seed=1,
                           min_separation=0.1)
    rendered, _, _ = simulate(rig, table, 1)
    scenes = [synthetic(40, seed=3)[0], synthetic(120, seed=4, half_width=(0.5, 0.5))[0],
              rendered]
    runs = _kmeans_inputs(monkeypatch, scenes)
    assert len(runs) > 100
    for P, k, seed, max_iter in runs:
        X = P - P.mean(axis=0)
        idx = _kmeanspp_seeds(X, k, seed)
        _check_equal(P, P[idx], max_iter)


def test_lloyd_empty_centres_relocated_as_sklearn(monkeypatch):
    """Runs that leave centres without points (duplicated initial centres, duplicated
    points, coordinates on a coarse grid): the centres are moved to the farthest points
    as scikit-learn moves them, and labels, iterations, centres and inertia are its."""
    from plenoptrack.locate import _cluster_kernels as ck

    relocations = []
    real = ck._relocate_empty

    def count(*args):
        relocations.append(1)
        return real(*args)

    monkeypatch.setattr(ck, "_relocate_empty", count)
    rng = np.random.default_rng(11)
    for trial in range(60):
        n = int(rng.integers(5, 700))
        k = int(rng.integers(2, min(n, 60)))
        P = rng.normal(size=(n, 2)) * rng.uniform(0.1, 10.0) + 50.0
        if trial % 3 == 0:
            P = np.round(P, 0)
        if trial % 4 == 0:
            P[: n // 2] = P[0]
        init = P[rng.integers(0, n, k)].copy()
        if trial % 2 == 0:
            init[1::3] = init[0]  # duplicated centres: all but one start empty
        _check_equal(P, init, 100)
    assert len(relocations) >= 20


def test_lloyd_pairwise_sum_is_numpys():
    """The convergence test sums the squared centre shifts as NumPy does (pairwise): the
    same float64 to the last bit for every length."""
    from plenoptrack.locate._cluster_kernels import pairwise_sum

    rng = np.random.default_rng(2)
    for n in [*range(0, 270), 511, 512, 513, 1000, 1024, 4099, 100003]:
        a = rng.normal(size=n) * 10.0 ** rng.uniform(-8, 8, n)
        assert pairwise_sum(a) == a.sum(), n


def test_kmeans_restarts_as_sklearn():
    """``n_init > 1``: the restarts draw their seeds from one ``RandomState`` as
    scikit-learn's do and the lowest inertia wins; on well separated clusters (no
    rounding ties in the seeding) the labels are ``KMeans(n_init=3)``'s."""
    from sklearn.cluster import KMeans
    from threadpoolctl import threadpool_limits

    from plenoptrack.locate.cluster import _kmeans

    rng = np.random.default_rng(5)
    for trial in range(12):
        k = int(rng.integers(3, 30))
        centres = rng.uniform(-50, 50, (k, 2))
        P = centres[rng.integers(0, k, 40 * k)] + rng.normal(0, 0.5, (40 * k, 2))
        seed = int(rng.integers(0, 100))
        with threadpool_limits(limits=1):
            ref = KMeans(n_clusters=k, init="k-means++", n_init=3, random_state=seed,
                         max_iter=100, algorithm="lloyd").fit(P)
        assert np.array_equal(_kmeans(P, k, seed, 3, 100), ref.labels_), trial


def test_clustering_does_not_import_sklearn():
    """scikit-learn is only the tests' oracle: clustering a field in a fresh interpreter
    leaves it unimported (``import sklearn.cluster`` alone took ~0.6-1.7 s of every
    command-line call)."""
    import subprocess
    import sys

    code = ("import sys, numpy as np, pandas as pd\n"
            "from plenoptrack.locate.cluster import cluster_particle_images\n"
            "rng = np.random.default_rng(0)\n"
            "n = 400\n"
            "df = pd.DataFrame({'view': np.arange(n) % 20, 'u_mm': rng.normal(size=n),\n"
            "                   'v_mm': rng.normal(size=n), 's_mm': rng.normal(size=n),\n"
            "                   't_mm': rng.normal(size=n)})\n"
            "cluster_particle_images(df, alphas=[0.98, 1.0, 1.02], aperture_mm=26.25,\n"
            "                        warn_fraction=1.0)\n"
            "print(sorted(m for m in sys.modules if m.split('.')[0] == 'sklearn'))\n")
    r = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True,
                       timeout=600, check=True)
    assert r.stdout.strip() == "[]"


def test_fragments_of_one_particle_merged_when_wider_than_threshold():
    """One particle half-way between two planes, with the size threshold made too small
    for its views' spread (the aperture given as 0.6 of the true one, as where a rig's
    calibration departs from the nominal thin lens): k-means cuts its images into
    fragments that are each accepted, and the fragments are merged again because their
    union is consistent with one point."""
    zs = np.sort(TL.z_from_alpha(ALPHAS))
    z_mid = float(0.5 * (zs[3] + zs[4]))
    for seed in range(4):
        df, _ = synthetic(1, seed=seed, z=(z_mid, z_mid))
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")
            res = cluster_particle_images(df, alphas=ALPHAS, aperture_mm=0.6 * D)
        assert res.n_particles == 1 and res.n_merged_fragments >= 1, seed
        assert res.n_unassigned == 0


def test_a_tight_cluster_among_left_over_images_needs_more_centres():
    """What the rounds of the locator leave: a particle's images in 40 views among 400
    left-overs spread over the field (fragments, merged images). With the default
    ``k_factor`` (2) the k-means cell of the tight cluster takes in more left-overs than
    the trimming allows and the particle is mostly lost; with the locator's last rounds'
    ``LEFTOVER_K_FACTOR`` it is found every time, and no cluster is made of left-overs
    alone."""
    from plenoptrack.locate.pipeline import LEFTOVER_K_FACTOR

    uvs = synthetic(1, seed=0)[0].groupby("view")[["u_mm", "v_mm"]].first().to_numpy()
    found = {2.0: 0, LEFTOVER_K_FACTOR: 0}
    for seed in range(8):
        df, _ = synthetic(1, seed=seed, half_width=(6.0, 4.0))
        rng = np.random.default_rng(100 + seed)
        df = df[df.view.isin(rng.permutation(len(uvs))[:40])]
        views = rng.integers(0, len(uvs), 400)
        junk = pd.DataFrame({"view": views, "u_mm": uvs[views, 0], "v_mm": uvs[views, 1],
                             "s_mm": rng.uniform(-4.5, 4.5, 400),
                             "t_mm": rng.uniform(-3.0, 3.0, 400), "area_px": 40.0,
                             "eccentricity": 0.1})
        images = pd.concat([df, junk], ignore_index=True)
        for k_factor in found:
            with warnings.catch_warnings():
                warnings.simplefilter("ignore")  # most images stay unassigned
                res = cluster_particle_images(images, alphas=ALPHAS, aperture_mm=D,
                                              k_factor=k_factor)
            own = res.labels[:len(df)]
            if (own >= 0).mean() > 0.8 and len(set(own[own >= 0])) == 1:
                found[k_factor] += 1
                assert res.n_particles == 1, (seed, k_factor)
    assert found[LEFTOVER_K_FACTOR] == 8
    assert found[2.0] <= 4
