"""DLFC polynomial (seed Eqs. 7-9) and triangulation (Table 14) on analytic light fields."""

from __future__ import annotations

import numpy as np
import pytest

from plenoptrack.calibration import DLFC, Polynomial, exponents
from plenoptrack.camera import ThinLens
from plenoptrack.errors import PlenoptrackError

LENS = ThinLens(105.0, -0.5)


def _distorted_lightfield(xyz, uv, k1=2e-4):
    """Thin lens plus a radial distortion of the object point: a rig Eq. 5 cannot fit."""
    r2 = xyz[:, 0] ** 2 + xyz[:, 1] ** 2
    scale = 1 + k1 * r2
    s, t = LENS.object_to_lightfield(xyz[:, 0] * scale, xyz[:, 1] * scale, xyz[:, 2],
                                     uv[:, 0], uv[:, 1])
    return np.column_stack([s, t])


def _dot_cards(zs, spacing=2.0, half=8.0):
    g = np.arange(-half, half + 1e-9, spacing)
    X, Y = np.meshgrid(g, g)
    du = np.array([(a, b) for a in range(-5, 6) for b in range(-5, 6) if a * a + b * b < 30.25])
    uv = -du * 2.34  # mm on the aperture (seed rig: 2.34 mm per pixel offset)
    rows = []
    for z in zs:
        for x, y in zip(X.ravel(), Y.ravel(), strict=True):
            for u, v in uv:
                rows.append((x, y, z, u, v))
    a = np.array(rows)
    return a[:, :3], a[:, 3:]


def test_term_counts_match_the_seed():
    assert len(exponents(5, 3)) == 56  # Eq. 9
    assert len(exponents(3, 3)) == 20  # Eq. 6
    assert len(exponents(5, 1)) == 6 and len(exponents(5, 4)) == 126


def test_polynomial_reproduces_a_cubic_and_its_jacobian():
    rng = np.random.default_rng(0)
    x = rng.uniform(-3, 5, (400, 3))

    def f(p):
        return np.column_stack([1 + p[:, 0] * p[:, 1] ** 2 - 2 * p[:, 2] ** 3, p[:, 0] - p[:, 1]])

    poly = Polynomial.fit(x, f(x), 3)
    xt = rng.uniform(-3, 5, (20, 3))
    np.testing.assert_allclose(poly(xt), f(xt), atol=1e-8)
    jac = poly.jacobian(xt)
    h = 1e-6
    for k in range(3):
        d = np.zeros(3)
        d[k] = h
        np.testing.assert_allclose(jac[:, :, k], (f(xt + d) - f(xt - d)) / (2 * h), atol=1e-5)
    assert Polynomial.from_dict(poly.to_dict()).coef.tolist() == poly.coef.tolist()


def test_dlfc_fits_distorted_rig_and_triangulates_held_out_points():
    xyz, uv = _dot_cards(np.arange(-20, 21, 5.0))
    st = _distorted_lightfield(xyz, uv)
    cal = DLFC.fit(xyz, uv, st, order=3)
    assert cal.poly.n_terms == 56 and np.isfinite(cal.condition_number)
    rng = np.random.default_rng(3)
    views = np.unique(uv, axis=0)
    errs = []
    for _ in range(20):
        p = np.array([rng.uniform(-7, 7), rng.uniform(-7, 7), rng.uniform(-18, 18)])
        st_m = _distorted_lightfield(np.broadcast_to(p, (len(views), 3)), views)
        tri = cal.triangulate(views, st_m)
        errs.append(tri.xyz - p)
    errs = np.array(errs)
    # held-out error far below the rig's resolution (dz = 2.67 mm, dx = 0.154 mm)
    assert np.sqrt(np.mean(errs[:, 2] ** 2)) < 0.02 * 2.67
    assert np.sqrt(np.mean(errs[:, :2] ** 2)) < 0.05 * 0.154


def test_triangulation_rejects_outlier_views_and_reports_covariance():
    xyz, uv = _dot_cards(np.arange(-20, 21, 5.0))
    cal = DLFC.fit(xyz, uv, _distorted_lightfield(xyz, uv), order=3)
    views = np.unique(uv, axis=0)
    p = np.array([1.0, -2.0, 6.0])
    rng = np.random.default_rng(5)
    noise = 0.002  # mm on the microlens plane
    st = _distorted_lightfield(np.broadcast_to(p, (len(views), 3)), views)
    st = st + rng.normal(0, noise, st.shape)
    # three edge views with a wrong centroid (e.g. an overlapping particle): pushed
    # outwards in s, which biases the depth when they are kept
    bad = np.argsort(views[:, 0])[-3:]
    st[bad, 0] += 0.05
    tri = cal.triangulate(views, st)
    assert not tri.used[bad].any()
    assert tri.used.sum() >= len(views) - 6
    assert np.all(np.abs(tri.xyz - p) < 4 * tri.sigma + 1e-6)
    assert tri.rms == pytest.approx(noise, rel=0.3)
    plain = cal.triangulate(views, st, reject=False)
    assert abs(plain.xyz[2] - p[2]) > 3 * abs(tri.xyz[2] - p[2])


def test_too_few_planes_and_rank_deficiency_are_clear_errors():
    xyz, uv = _dot_cards([-10.0, 0.0, 10.0, 20.0])
    st = _distorted_lightfield(xyz, uv)
    with pytest.raises(PlenoptrackError, match="more than 4 target depths"):
        DLFC.fit(xyz, uv, st, order=3)
    xyz2 = xyz.copy()
    xyz2[:, 1] = 0.0  # a single row of dots: Y never varies
    xyz2, uv2 = np.vstack([xyz2, xyz2 + [0, 0, 5.0]]), np.vstack([uv, uv])
    with pytest.raises(PlenoptrackError, match="rank deficient"):
        DLFC.fit(xyz2, uv2, np.vstack([st, st]), order=2)


def test_per_view_reduction_matches_full_evaluation():
    """Triangulation evaluates the DLFC through few aperture points: reducing the 5-input
    polynomial once per view gives the same values and (X, Y, Z) derivatives."""
    xyz, uv = _dot_cards(np.arange(-20, 21, 5.0))
    cal = DLFC.fit(xyz, uv, _distorted_lightfield(xyz, uv), order=4)
    rng = np.random.default_rng(5)
    views = np.unique(uv, axis=0)
    pts = rng.uniform([-7, -7, -18], [7, 7, 18], (40, 3))
    head = np.repeat(pts, len(views), axis=0)
    tail = np.tile(views, (40, 1))
    v_full, j_full = cal.poly.evaluate(np.column_stack([head, tail]), jacobian=3)
    v_red, j_red = cal.poly.evaluate_fixed_tail(head, tail)
    np.testing.assert_allclose(v_red, v_full, atol=1e-12)
    np.testing.assert_allclose(j_red, j_full, atol=1e-12)
    v2, j2 = cal.project_and_jacobian(head, tail)  # the path triangulation takes
    np.testing.assert_allclose(v2, v_full, atol=1e-12)


def test_normal_equations_by_grouped_moments_match_the_design_matrix():
    """The normal equations of a fit, per block of rows, summed by grouped moments (the
    trailing inputs take few values, as a DLFC's (Z, u, v)) and directly in chunks, are
    A^T W A and A^T W y of the full design matrix to rounding."""
    from plenoptrack.calibration.models._polynomial_kernels import design_matrix
    from plenoptrack.calibration.models.normal_equations import normal_equations

    rng = np.random.default_rng(3)
    n, n_blocks = 20_000, 4
    blocks = np.sort(rng.integers(0, n_blocks, n))
    view = rng.integers(0, 25, n)
    q = np.column_stack([rng.uniform(-1, 1, (n, 2)), np.linspace(-1, 1, n_blocks)[blocks],
                         rng.uniform(-1, 1, (25, 2))[view]])
    y = rng.normal(size=(n, 2))
    w = rng.uniform(0.5, 2.0, n)
    for order in (3, 4):
        e = exponents(5, order)
        a = design_matrix(q, e)
        ref_a = np.stack([(a[blocks == b] * w[blocks == b, None]).T @ a[blocks == b]
                          for b in range(n_blocks)])
        ref_y = np.stack([(a[blocks == b] * w[blocks == b, None]).T @ y[blocks == b]
                          for b in range(n_blocks)])
        for tail_from in (2, 3, None):  # grouped: two free inputs, three; direct
            ata, aty = normal_equations(q, y, e, blocks=blocks, n_blocks=n_blocks,
                                        tail_from=tail_from, weights=w)
            np.testing.assert_allclose(ata, ref_a, rtol=0, atol=1e-12 * np.abs(ref_a).max())
            np.testing.assert_allclose(aty, ref_y, rtol=0, atol=1e-12 * np.abs(ref_y).max())


def test_fit_from_normal_equations_matches_a_least_squares_solve_of_the_rows():
    """Polynomial.fit (normal equations in bounded memory) against NumPy's SVD
    least-squares solve of the whole design matrix: the same DLFC to rounding."""
    from plenoptrack.calibration.models._polynomial_kernels import design_matrix

    xyz, uv = _dot_cards(np.arange(-20, 21, 5.0))
    st = _distorted_lightfield(xyz, uv)
    for order in (3, 4):
        cal = DLFC.fit(xyz, uv, st, order=order)
        x = np.column_stack([xyz, uv])
        a = design_matrix(np.ascontiguousarray(cal.poly.normalise(x)), cal.poly.exps)
        coef, *_ = np.linalg.lstsq(a, st, rcond=None)
        np.testing.assert_allclose(cal.poly.coef, coef, rtol=0, atol=1e-9)
        np.testing.assert_allclose(cal.poly.rms, np.sqrt(np.mean((a @ coef - st) ** 2, axis=0)),
                                   rtol=1e-6)
