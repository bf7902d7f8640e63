"""Exactness of the fast internals behind ``locate`` (issue 4 item 10) against the
reference computations they replace: scikit-learn's k-means, the generic polynomial
kernel, NumPy's NaN-median and decoding the white image with every frame."""

from __future__ import annotations

import warnings

import numpy as np
import pytest

from plenoptrack.calibration.models import _polynomial_kernels as poly_kernels
from plenoptrack.calibration.models import polynomial as poly_mod
from plenoptrack.calibration.models.polynomial import Polynomial, exponents
from plenoptrack.lightfield.decode import decode, decode_white
from plenoptrack.locate.cluster import _kmeans
from plenoptrack.locate.segment import _robust_level


def _clustered(rng, n, k, spread, offset=100.0):
    centres = rng.uniform(-5, 5, (k, 2))
    return centres[rng.integers(0, k, n)] + rng.normal(0, spread, (n, 2)) + offset


def test_kmeans_labels_equal_sklearn():
    """The compiled k-means++ seeding and the compiled Lloyd run give scikit-learn's labels
    (same random draws, same greedy choices), including ties (duplicated points,
    coordinates on a coarse grid, tight pairs). The distances are summed in another order
    than its BLAS products, so where two candidate centres have equal potential up to
    rounding the choice may differ: then the clustering is another local optimum of
    k-means of about the same inertia (3 of these 40 runs, within 4 %)."""
    from sklearn.cluster import KMeans
    from threadpoolctl import threadpool_limits

    rng = np.random.default_rng(3)
    equal = 0
    with threadpool_limits(limits=1):  # scikit-learn's single-threaded sums, as _kmeans
        for trial in range(40):
            n = int(rng.integers(15, 1500))
            k = int(rng.integers(2, min(n, 120)))
            p = _clustered(rng, n, k, 0.05)
            if trial % 4 == 0:
                p[: n // 3] = p[0]
            if trial % 5 == 0:
                p = np.round(p, 1)
            seed = int(rng.integers(0, 20))
            with warnings.catch_warnings():
                warnings.simplefilter("ignore")
                ref = KMeans(n_clusters=k, init="k-means++", n_init=1, random_state=seed,
                             max_iter=100, algorithm="lloyd").fit(p)
            lab = _kmeans(p, k, seed, 1, 100)
            if np.array_equal(lab, ref.labels_):
                equal += 1
                continue
            inertia = sum(float(((p[lab == c] - p[lab == c].mean(axis=0)) ** 2).sum())
                          for c in np.unique(lab))
            assert abs(inertia - ref.inertia_) <= 0.05 * ref.inertia_, trial
    assert equal >= 36


@pytest.mark.parametrize("n_in,order", [(5, 3), (3, 3), (2, 4), (3, 1)])
def test_polynomial_kernel_matches_generic(n_in, order):
    """Values and derivatives of the chained-monomial kernel equal the generic one (both
    the serial and the threaded row counts), and the derivatives are those of the
    polynomial (central differences)."""
    rng = np.random.default_rng(n_in * 10 + order)
    exps = exponents(n_in, order)
    red = rng.normal(size=(4, len(exps), 2))
    inv = rng.uniform(0.5, 2.0, n_in)
    for n in (37, poly_mod._PARALLEL_ROWS + 5):
        q = rng.uniform(-1, 1, (n, n_in))
        grp = rng.integers(0, 4, n)
        for nj in sorted({0, min(3, n_in), n_in}):
            v0, j0 = poly_kernels.eval_jac_generic(q, grp, red, exps, inv, nj)
            v1, j1 = poly_mod._eval_jac(q, grp, red, exps, inv, nj)
            assert v1.shape == v0.shape and j1.shape == j0.shape
            np.testing.assert_allclose(v1, v0, rtol=0, atol=1e-12)
            np.testing.assert_allclose(j1, j0, rtol=0, atol=1e-12)
    # derivatives in physical units against central differences of a fitted polynomial
    x = rng.uniform(-3, 7, (400, n_in))
    y = np.column_stack([np.sin(x).sum(axis=1), (x ** 2).sum(axis=1)])
    p = Polynomial.fit(x, y, order)
    val, jac = p.evaluate(x[:20])
    h = 1e-6
    for c in range(n_in):
        d = np.zeros(n_in)
        d[c] = h
        num = (p(x[:20] + d) - p(x[:20] - d)) / (2 * h)
        np.testing.assert_allclose(jac[:, :, c], num, rtol=1e-6, atol=1e-6)
    np.testing.assert_allclose(val, p.design(x[:20]) @ p.coef, rtol=0, atol=1e-10)


def test_fixed_tail_projection_matches_full_polynomial():
    """``_eval_fixed_tail`` (values only, and refused when the tails are too varied)
    equals the 5-input polynomial."""
    rng = np.random.default_rng(7)
    x = rng.uniform(-1, 1, (3000, 5))
    y = np.column_stack([x[:, 0] + 0.1 * x[:, 3] * x[:, 2], x[:, 1] ** 2 - x[:, 4]])
    p = Polynomial.fit(x, y, 3)
    uv = rng.uniform(-1, 1, (9, 2))[rng.integers(0, 9, 5000)]
    xyz = rng.uniform(-1, 1, (5000, 3))
    val, jac = p._eval_fixed_tail(xyz, uv, 0)
    assert jac.shape == (5000, 2, 0)
    np.testing.assert_allclose(val, p(np.column_stack([xyz, uv])), rtol=0, atol=1e-12)
    assert p._eval_fixed_tail(xyz, rng.uniform(-1, 1, (5000, 2)), 0, max_groups=100) is None


def test_robust_level_equals_numpy_nanmedian():
    rng = np.random.default_rng(0)
    sig = rng.normal(0.0, 1.0, (6, 61, 47)).astype(np.float32)
    sig[:, :5] = np.nan
    sig[1] = np.nan
    sig[2, ::2] = np.round(sig[2, ::2], 1)  # ties
    sub = sig[:, ::3, ::3].reshape(6, -1)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", RuntimeWarning)
        med = np.nanmedian(sub, axis=1)
        mad = np.nanmedian(np.abs(sub - med[:, None]), axis=1)
    lev, noise = _robust_level(sig)
    assert np.array_equal(lev, med.astype(np.float64), equal_nan=True)
    assert np.array_equal(noise, 1.4826 * mad.astype(np.float64), equal_nan=True)


def test_decode_with_white_decoded_once(tmp_path):
    """A white image decoded once gives the light field of decoding it with the frame;
    one made for other offsets is refused."""
    from plenoptrack.errors import PlenoptrackError
    from plenoptrack.simulate import ideal_grid, small_camera

    cam = small_camera(width_px=320, height_px=240)
    grid = ideal_grid(cam)
    rng = np.random.default_rng(1)
    h, w = grid.image_shape
    yy, xx = np.mgrid[0:h, 0:w]
    white = (1000 + 200 * np.cos(xx / 7.0) * np.sin(yy / 5.0)).astype(np.float32)
    white[:, :9] = 5.0  # dim: invalid samples
    raw = (white * rng.uniform(0.2, 1.0, white.shape)).astype(np.float32)
    ref = decode(raw, grid, white=white)
    wf = decode_white(white, grid)
    got = decode(raw, grid, white=wf)
    assert np.array_equal(got.samples, ref.samples, equal_nan=True)
    assert np.isnan(ref.samples).any() and got.normalised
    assert got.meta["white_reference"] == ref.meta["white_reference"]
    with pytest.raises(PlenoptrackError, match="another grid"):
        decode(raw, grid, white=wf, samples1d=7)


def test_compiled_shape_measurement_matches_reference():
    """The compiled in-plane measurement (``shape._measure_kernel``) gives the values of
    the NumPy / scikit-image reference (``shape._measure_one``) on refocused-like patches:
    dark and bright discs and ellipses of 2-17 px radius, noise, missing pixels, a
    neighbour's shadow, pixels cut off as a neighbour's, flat and low-contrast patches
    (no particle), both area estimators; the orientation modulo 180 deg (a symmetric
    region's +-90 deg is decided by rounding)."""
    from plenoptrack.locate import shape

    rng = np.random.default_rng(5)
    for i in range(160):
        n = int(rng.integers(8, 30))
        yy, xx = np.mgrid[-n:n + 1, -n:n + 1].astype(float)
        r = rng.uniform(2.0, 0.6 * n)
        depth = 0.8 if i % 13 else 0.01  # low contrast: not a particle
        dist = np.hypot(yy - rng.normal(), (xx - rng.normal()) * rng.uniform(0.6, 1.0))
        img = 1.0 - depth / (1.0 + np.exp(-(r - dist) / 0.7))
        if i % 5 == 0:  # a neighbour's shadow
            img *= 1.0 - 0.8 / (1.0 + np.exp(-(r - np.hypot(yy - 1.5 * r, xx)) / 0.7))
        img += rng.normal(0.0, rng.uniform(0.005, 0.1), img.shape)
        if i % 17 == 0:
            img[:] = 1.0  # flat
        if i % 3 == 0:
            img[rng.random(img.shape) < 0.05] = np.nan
        foreign = np.hypot(yy - 1.6 * r, xx) < np.hypot(yy, xx) if i % 7 == 0 else None
        dark = bool(i % 11)
        patch = (img if dark else 2.0 - img).astype(np.float32)
        method = "contrast" if i % 4 else "otsu"
        ref = shape._measure_one(patch, 0.05, dark, method, foreign)
        got = shape._measure_fast(patch, 0.05, dark, method, foreign)
        assert np.array_equal(np.isnan(ref), np.isnan(got)), i
        if np.isnan(ref).all():
            continue
        np.testing.assert_allclose(got[:5], ref[:5], rtol=1e-5, atol=1e-9, err_msg=str(i))
        turn = (got[5] - ref[5] + 90.0) % 180.0 - 90.0
        assert abs(turn) < 1e-6, (i, got[5], ref[5])
