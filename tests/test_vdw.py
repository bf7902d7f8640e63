"""Volumetric Dewarping (seed Chapter III.B.ii, Eq. 6): focal-stack dot measurement against
simulator truth, the polynomial and its inversion, and VDW against the thin lens on a
distorted rig.

Rig: seed optics (M = -0.5, f = 105 mm, f/4, hexagonal MLA) on a 640 x 480 sensor; cards
with 0.8 mm spacing and 0.4 mm dots, 16 rays per pixel (as ``tests/test_targets.py``).
Resolution (seed Eqs. 10-11): dz = 2.67 mm, dx = 0.154 mm.
"""

from __future__ import annotations

import json
from dataclasses import replace

import numpy as np
import pandas as pd
import pytest
from scipy.spatial import cKDTree

from plenoptrack.calibration import VDW, LightFieldModel, ThinLensModel
from plenoptrack.calibration.measure_vdw import measure_stack_dots
from plenoptrack.camera import ThinLens
from plenoptrack.errors import PlenoptrackError
from plenoptrack.lightfield import decode, perspective_views
from plenoptrack.simulate import DotCard, Rig, White, ideal_grid, render, small_camera

SPACING, DIAM = 0.8, 0.4
DZ, DX = 2.671, 0.154  # seed Eqs. 10, 11 for this rig
LENS = ThinLens(105.0, -0.5)


def _camera(k1: float = 0.0):
    cam = small_camera(width_px=640, height_px=480)
    return replace(cam, main_lens=replace(cam.main_lens, distortion_k1=k1))


def _render_cards(cam, zs, *, seed0=0, dark=True):
    """Decoded views, the detect_target table and the truth dot table of each depth."""
    from plenoptrack.calibration.targets import detect_target

    g = ideal_grid(cam)
    white = render(cam, White(), noise=False, rays_per_pixel=16).image
    out = {}
    for n, z in enumerate(zs):
        r = render(cam, DotCard(z, SPACING, DIAM, dark_dots=dark), noise=True,
                   rays_per_pixel=16, seed=seed0 + n)
        views = perspective_views(decode(r.image, g, white=white))
        out[z] = (views, detect_target(views, spacing_mm=SPACING, z_mm=z), r.truth["dots"])
    return out


def _centre(det: pd.DataFrame) -> pd.DataFrame:
    return det[(det.du_px == 0) & (det.dv_px == 0)]


def _truth_of(measured: pd.DataFrame, centre: pd.DataFrame, truth: pd.DataFrame):
    """Truth rows of measured dots, matched through the centre-view (s, t) to the truth
    chief-ray crossing (nearest, within half a spacing on the microlens plane)."""
    st = centre.set_index(["i", "j"]).loc[list(zip(measured.i, measured.j, strict=True))]
    d, k = cKDTree(truth[["s_mm", "t_mm"]].to_numpy()).query(st[["s_mm", "t_mm"]].to_numpy())
    assert d.max() < 0.5 * SPACING * 0.5
    return truth.iloc[k]


def _observations(det: pd.DataFrame):
    """(P, V, 2) aperture and microlens-plane coordinates of every dot, and its (X, Y, Z)."""
    keys = sorted(set(zip(det.i, det.j, strict=True)))
    views = sorted(det.view.unique())
    ki = {k: n for n, k in enumerate(keys)}
    vi = {v: n for n, v in enumerate(views)}
    uv = np.zeros((len(keys), len(views), 2))
    st = np.full((len(keys), len(views), 2), np.nan)
    a = np.array([ki[k] for k in zip(det.i, det.j, strict=True)])
    b = np.array([vi[v] for v in det.view])
    uv[a, b] = det[["u_mm", "v_mm"]].to_numpy()
    st[a, b] = det[["s_mm", "t_mm"]].to_numpy()
    xyz = np.array([(i * SPACING, j * SPACING, det.Z_mm.iloc[0]) for i, j in keys])
    return uv, st, xyz


# ------------------------------------------------------------------ focal-stack accuracy


@pytest.fixture(scope="module")
def undistorted():
    return _render_cards(_camera(), [-8.0, -2.5, 3.5, 8.5], seed0=40)


def _stack_errors(cards, **kw):
    zt, zm, xy = [], [], []
    for z, (views, det, truth) in cards.items():
        c = _centre(det)
        m = measure_stack_dots(views, c, lens=LENS, z_guess_mm=z, **kw)
        assert len(m) >= 0.9 * len(c)  # (almost) every centre-view dot is located
        t = _truth_of(m, c, truth)
        zt.append(t.z_cam_mm.to_numpy())
        zm.append(m.z_mm.to_numpy())
        xy.append(m[["x_mm", "y_mm"]].to_numpy() - t[["x_cam_mm", "y_cam_mm"]].to_numpy())
    zt, zm, xy = np.concatenate(zt), np.concatenate(zm), np.concatenate(xy)
    slope, off = np.polyfit(zt, zm, 1)
    return dict(xy_rms=np.sqrt((xy**2).mean(axis=0)), z_rms=np.sqrt(np.mean((zm - zt) ** 2)),
                slope=slope, resid=np.sqrt(np.mean((zm - slope * zt - off) ** 2)))


def test_focal_stack_dots_vs_truth(undistorted):
    """Undistorted rig, cards at -8 .. 8.5 mm: thin-lens (x, y, z) of every dot from the
    focal stack against the simulator's camera-frame truth.

    Measured (10 depths -9 .. 9.5 mm, 350 dots): x, y RMS 0.015 / 0.010 mm (0.09 / 0.07
    dx), z RMS 0.08 mm (0.03 dz), depth scale 1.003. The choice of metric and window rests
    on the same data: variance as good as Tenengrad (z RMS 0.09), the Laplacian much
    worse (0.23); windows of 9-13 px alike, 15 px (reaching the neighbouring dots) worse
    in x, y (0.02 mm)."""
    e = _stack_errors(undistorted)
    assert np.all(e["xy_rms"] < 0.15 * DX)
    assert e["z_rms"] < 0.06 * DZ
    assert e["resid"] < 0.05 * DZ
    assert abs(e["slope"] - 1.0) < 0.03
    lap = _stack_errors(undistorted, metric="laplacian")
    assert e["z_rms"] < 0.7 * lap["z_rms"]


def test_focal_stack_bright_dots_and_offset_guess():
    """Bright dots on black, polarity not given, the depth guess 2 mm off: every dot is
    still found at its depth (the stack spans +-4 dz)."""
    cards = _render_cards(_camera(), [-5.0], seed0=7, dark=False)
    views, det, truth = cards[-5.0]
    c = _centre(det).copy()
    c.attrs = {}
    m = measure_stack_dots(views, c, lens=LENS, z_guess_mm=-3.0)
    assert m.attrs["dark"] is False
    assert len(m) == len(c) and m.attrs["n_dropped"] == 0
    t = _truth_of(m, c, truth)
    assert np.all(np.abs(m.z_mm.to_numpy() - t.z_cam_mm.to_numpy()) < 0.15 * DZ)
    assert np.sqrt(np.mean((m.x_mm.to_numpy() - t.x_cam_mm.to_numpy()) ** 2)) < 0.15 * DX
    assert m.attrs["window_px"] == 11  # one dot spacing (10.4 view px), odd


def test_measure_stack_dots_input_errors(undistorted):
    views, det, _ = undistorted[-2.5]
    c = _centre(det)
    with pytest.raises(PlenoptrackError, match="lacks column"):
        measure_stack_dots(views, c.drop(columns=["s_mm"]), lens=LENS, z_guess_mm=0.0)
    with pytest.raises(PlenoptrackError, match="metric"):
        measure_stack_dots(views, c, lens=LENS, z_guess_mm=0.0, metric="nope")
    with pytest.raises(PlenoptrackError, match="at least 5 planes"):
        measure_stack_dots(views, c, lens=LENS, z_guess_mm=0.0, n_planes=3)
    with pytest.raises(PlenoptrackError, match="no centre-view dots"):
        measure_stack_dots(views, c.iloc[:0], lens=LENS, z_guess_mm=0.0)
    with pytest.raises(PlenoptrackError, match="half_range"):
        measure_stack_dots(views, c, lens=LENS, z_guess_mm=0.0, half_range_mm=-1.0)
    # rows of other views are ignored: the whole table gives the same answer
    a = measure_stack_dots(views, det, lens=LENS, z_guess_mm=-2.5)
    b = measure_stack_dots(views, c, lens=LENS, z_guess_mm=-2.5)
    pd.testing.assert_frame_equal(a, b)


# -------------------------------------------------------------------- polynomial algebra


def _warp(p):
    """A smooth dewarping with radial, depth-scale and cross terms (not a polynomial)."""
    r2 = p[:, 0] ** 2 + p[:, 1] ** 2
    return np.column_stack([p[:, 0] * (1 + 0.01 * r2) + 0.02 * p[:, 2],
                            p[:, 1] * (1 - 0.008 * r2) + 0.5,
                            1.07 * p[:, 2] * (1 + 0.002 * p[:, 2]) + 0.01 * r2 + 0.3])


def _synthetic_vdw(zs=(-9.0, -6.0, -3.0, 0.0, 3.0, 6.0, 9.0)):
    rng = np.random.default_rng(0)
    thin = np.column_stack([rng.uniform(-4, 4, 100 * len(zs)), rng.uniform(-3, 3, 100 * len(zs)),
                            np.repeat(zs, 100)])
    return VDW.fit(thin, _warp(thin), focal_length_mm=105.0, magnification=-0.5), thin


def test_inversion_round_trips_and_jacobian_is_analytic():
    vdw, thin = _synthetic_vdw()
    assert vdw.poly.n_terms == 20 and vdw.order == 3  # seed Eq. 6
    assert np.isfinite(vdw.condition_number)
    rng = np.random.default_rng(1)
    # inside the calibrated volume, small batch (numpy path) and large (numba path)
    for n in (200, 5000):
        p = np.column_stack([rng.uniform(-4, 4, n), rng.uniform(-3, 3, n), rng.uniform(-9, 9, n)])
        xyz = vdw.to_object(p)
        np.testing.assert_allclose(vdw.to_thin(xyz), p, atol=1e-9)
    # the fitted map is close to the true (non-polynomial) warp
    np.testing.assert_allclose(vdw.to_object(thin), _warp(thin), atol=5e-3)
    # project = Eq. 5 forward of the inverted point
    xyz = vdw.to_object(p[:50])
    uv = rng.uniform(-12, 12, (50, 2))
    s, t = LENS.object_to_lightfield(p[:50, 0], p[:50, 1], p[:50, 2], uv[:, 0], uv[:, 1])
    np.testing.assert_allclose(vdw.project(xyz, uv), np.column_stack([s, t]), atol=1e-10)
    # one object point through many apertures broadcasts
    np.testing.assert_allclose(vdw.project(xyz[:1], uv), vdw.project(np.repeat(xyz[:1], 50, 0),
                                                                     uv), atol=1e-12)
    # analytic Jacobian = central differences
    jac = vdw.jacobian(xyz, uv)
    h = 1e-5
    for k in range(3):
        d = np.zeros(3)
        d[k] = h
        num = (vdw.project(xyz + d, uv) - vdw.project(xyz - d, uv)) / (2 * h)
        np.testing.assert_allclose(jac[:, :, k], num, atol=1e-7)
    st2, jac2 = vdw.project_and_jacobian(xyz, uv)
    np.testing.assert_allclose(jac2, jac)


def test_triangulation_through_vdw_recovers_points():
    """Rays from thin-lens points p (Eq. 5 forward) triangulate to (X, Y, Z) = P(p)."""
    vdw, _ = _synthetic_vdw()
    du = np.array([(a, b) for a in range(-5, 6) for b in range(-5, 6) if a * a + b * b < 30.25])
    uv = -du * 2.8125
    rng = np.random.default_rng(2)
    p = np.column_stack([rng.uniform(-3, 3, 30), rng.uniform(-2, 2, 30), rng.uniform(-8, 8, 30)])
    s, t = LENS.object_to_lightfield(*(np.repeat(p, len(uv), 0).T),
                                     *np.tile(uv, (30, 1)).T)
    st = np.column_stack([s, t]).reshape(30, len(uv), 2)
    b = vdw.triangulate_many(np.broadcast_to(uv, st.shape), st)
    np.testing.assert_allclose(b.xyz, vdw.to_object(p), atol=1e-6)
    assert b.converged.all()


def test_too_few_planes_and_rank_deficiency_are_clear_errors():
    rng = np.random.default_rng(3)
    zs = np.repeat([-6.0, -2.0, 2.0, 6.0], 50)
    thin = np.column_stack([rng.uniform(-3, 3, 200), rng.uniform(-3, 3, 200), zs])
    target = _warp(thin)
    target[:, 2] = zs + 1.0  # a card's Z is its manifest depth
    with pytest.raises(PlenoptrackError, match="more than 4 target depths"):
        VDW.fit(thin, target, focal_length_mm=105.0, magnification=-0.5)
    VDW.fit(thin, target, focal_length_mm=105.0, magnification=-0.5, order=2)  # fine
    flat = thin.copy()
    flat[:, 1] = 0.0  # one row of dots: y never varies
    flat = np.vstack([flat, flat + [0, 0, 1.0]])
    with pytest.raises(PlenoptrackError, match="rank deficient"):
        VDW.fit(flat, _warp(flat), focal_length_mm=105.0, magnification=-0.5, order=2)
    with pytest.raises(PlenoptrackError, match=r"\(N, 3\)"):
        VDW.fit(thin[:, :2], _warp(thin), focal_length_mm=105.0, magnification=-0.5)


def test_save_load_round_trip():
    vdw, _ = _synthetic_vdw()
    d = json.loads(json.dumps(vdw.to_dict()))
    assert d["method"] == "vdw"
    back = LightFieldModel.from_dict(d)
    assert isinstance(back, VDW)
    rng = np.random.default_rng(4)
    xyz = vdw.to_object(np.column_stack([rng.uniform(-3, 3, 20), rng.uniform(-2, 2, 20),
                                         rng.uniform(-8, 8, 20)]))
    uv = rng.uniform(-10, 10, (20, 2))
    np.testing.assert_array_equal(back.project(xyz, uv), vdw.project(xyz, uv))
    np.testing.assert_array_equal(back.volume, vdw.volume)
    assert (back.lens.f, back.lens.M) == (105.0, -0.5)
    bad = json.loads(json.dumps(d))
    bad["params"]["polynomial"]["coef"] = [row[:2] for row in bad["params"]["polynomial"]["coef"]]
    with pytest.raises(PlenoptrackError, match="3 outputs"):
        LightFieldModel.from_dict(bad)
    del bad["params"]["magnification"]
    with pytest.raises(PlenoptrackError, match="VDW parameters"):
        LightFieldModel.from_dict(bad)


# ------------------------------------------------------------ VDW vs thin lens, distorted

K1 = 0.15
FIT_Z = [-9.0, -6.0, -3.0, 0.0, 3.0, 6.0, 9.0]
HELD_OUT_Z = 4.5


def test_vdw_beats_thin_lens_on_a_held_out_depth_with_distortion():
    """Radial distortion k1 = 0.15 (the field edge in x is displaced by ~2 dx, the corners
    by ~4 dx); VDW fitted on focal-stack dots of 7 cards, the thin-lens pose on the
    perspective-view detections of the same cards; both triangulate the dots of a card at
    a depth not in the fit (4.5 mm) from their perspective views.

    Measured RMS error (X, Y, Z) mm: VDW 0.018, 0.010, 0.085; thin lens 0.134, 0.077, 1.21
    (the distortion raises the mean magnification, which the fitted pose can only mimic
    by moving the card ~0.9 mm in depth)."""
    cam = _camera(K1)
    rig = Rig.from_camera(cam)
    for r in (0.5 * 640 * rig.pixel_pitch, rig.half_diagonal):  # x-edge, corner (sensor mm)
        shift = K1 * (r / rig.half_diagonal) ** 2 * r / rig.scale / -rig.M
        assert 1.5 * DX < shift < 5 * DX
    cards = _render_cards(cam, FIT_Z + [HELD_OUT_Z], seed0=20)
    thin, target, dets = [], [], []
    for z in FIT_Z:
        views, det, _ = cards[z]
        m = measure_stack_dots(views, _centre(det), lens=LENS, z_guess_mm=z)
        assert len(m) >= 0.9 * len(_centre(det))
        thin.append(m[["x_mm", "y_mm", "z_mm"]].to_numpy())
        target.append(np.column_stack([m.i * SPACING, m.j * SPACING, np.full(len(m), z)]))
        dets.append(det)
    vdw = VDW.fit(np.vstack(thin), np.vstack(target), focal_length_mm=LENS.f,
                  magnification=LENS.M)
    alld = pd.concat(dets, ignore_index=True)
    thinlens = ThinLensModel.fit(alld[["X_mm", "Y_mm", "Z_mm"]].to_numpy(),
                                 alld[["u_mm", "v_mm"]].to_numpy(),
                                 alld[["s_mm", "t_mm"]].to_numpy(),
                                 focal_length_mm=LENS.f, magnification=LENS.M)
    views, det, truth = cards[HELD_OUT_Z]
    # the held-out indices are the simulator's (the card is centred on the axis)
    t = truth.set_index(["i", "j"]).loc[list(zip(det.i, det.j, strict=True))]
    np.testing.assert_allclose(t.x_mm.to_numpy(), det.X_mm.to_numpy())
    uv, st, xyz = _observations(det)
    rms = {}
    for name, model in (("vdw", vdw), ("thinlens", thinlens)):
        b = model.triangulate_many(uv, st)
        assert b.converged.all()
        rms[name] = np.sqrt(np.mean((b.xyz - xyz) ** 2, axis=0))
    v, tl = rms["vdw"], rms["thinlens"]
    assert np.all(v < 0.5 * tl)  # X, Y and Z each
    assert np.sqrt((v**2).sum()) < 0.25 * np.sqrt((tl**2).sum())
    assert np.all(v[:2] < 0.25 * DX) and v[2] < 0.1 * DZ
