"""The plenoptic simulator against analytic optics (thin lens, seed Eq. 5, radiometry)."""

from __future__ import annotations

import importlib
import math
import subprocess
import sys
from dataclasses import replace

import numpy as np
import pandas as pd
import pytest
from scipy.ndimage import map_coordinates
from scipy.spatial import cKDTree

from plenoptrack.camera import Camera
from plenoptrack.errors import PlenoptrackError
from plenoptrack.simulate import (
    DotCard,
    DotSurface,
    PointSource,
    Pose,
    Rig,
    SphereField,
    White,
    micro_image_centres,
    random_spheres,
    render,
    render_radiance,
    small_camera,
)

CAM = small_camera(width_px=400, height_px=300)
RIG = Rig.from_camera(CAM)
render_mod = importlib.import_module("plenoptrack.simulate.render")
PITCH = RIG.pitch  # microlens pitch, mm


def lens_sums(img: np.ndarray, centres: pd.DataFrame, radius_px: float) -> np.ndarray:
    """Sum of the pixels within ``radius_px`` of each centre (rows of ``centres``)."""
    h, w = img.shape
    yy, xx = np.mgrid[0:h, 0:w]
    pix = np.column_stack([xx.ravel(), yy.ravel()])
    tree = cKDTree(centres[["x_px", "y_px"]].to_numpy())
    d, k = tree.query(pix)
    keep = d < radius_px
    return np.bincount(k[keep], weights=img.ravel()[keep], minlength=len(centres))


def weighted_st(centres: pd.DataFrame, weights: np.ndarray) -> np.ndarray:
    w = np.clip(weights, 0, None)
    return np.array([np.sum(w * centres.s_mm) / w.sum(), np.sum(w * centres.t_mm) / w.sum()])


# --------------------------------------------------------------------- geometry
def test_micro_image_centres_are_scaled_lens_centres():
    cam = replace(CAM, microlens_array=replace(CAM.microlens_array, rotation_deg=3.0,
                                               offset_x_mm=0.011, offset_y_mm=-0.02))
    c = micro_image_centres(cam)
    assert list(c.columns[:5]) == ["i", "j", "x_px", "y_px", "inside"]
    rig = Rig.from_camera(cam)
    k = (rig.l_i + rig.f_mu) / rig.l_i
    th = math.radians(3.0)
    a1 = 0.077 * np.array([math.cos(th), math.sin(th)])
    a2 = 0.077 * np.array([math.cos(th + math.pi / 3), math.sin(th + math.pi / 3)])
    lens = np.array([0.011, -0.02]) + c.i.to_numpy()[:, None] * a1 + c.j.to_numpy()[:, None] * a2
    expect = lens * k / 0.0055 + np.array([199.5, 149.5])
    np.testing.assert_allclose(c[["x_px", "y_px"]].to_numpy(), expect, atol=1e-9)
    assert c.x_px.between(0, 399).all() and c.y_px.between(0, 299).all()
    r = 0.5 * 0.077 * k / 0.0055
    inside = (c.x_px >= r) & (c.x_px <= 399 - r) & (c.y_px >= r) & (c.y_px <= 299 - r)
    assert (inside == c.inside).all()
    # every lattice point on the sensor is listed: hexagonal density
    cell_px2 = (0.077 * k / 0.0055) ** 2 * math.sqrt(3) / 2
    assert len(c) == pytest.approx(399 * 299 / cell_px2, rel=0.03)


def test_rays_satisfy_seed_eq5():
    """A ray (A, x_ml) of the renderer's object-side model passes through (x, y, z) exactly
    when s = ThinLens.object_to_lightfield(x, y, z, u, v) (no distortion)."""
    lens = CAM.optics
    rng = np.random.default_rng(3)
    for _ in range(20):
        x, y, z = rng.uniform(-3, 3), rng.uniform(-2, 2), rng.uniform(-30, 30)
        u, v = rng.uniform(-13, 13, 2)
        s, t = lens.object_to_lightfield(x, y, z, u, v)
        # renderer: X(z) = -A + (P + A) (l_o + z) / l_o, P = -x_ml / M
        P = -np.array([s, t]) / lens.M
        A = np.array([u, v])
        X = -A + (P + A) * (lens.l_o + z) / lens.l_o
        np.testing.assert_allclose(X, [x, y], atol=1e-9)


# --------------------------------------------------------------------- white image
@pytest.fixture(scope="module")
def white():
    return render(CAM, White(), noise=False)


def micro_image_centroids(img, centres):
    """Intensity centroids (x, y) and sums of the pixels within 7 px of each centre."""
    h, w = img.shape
    yy, xx = np.mgrid[0:h, 0:w]
    pix = np.column_stack([xx.ravel(), yy.ravel()])
    d, k = cKDTree(centres[["x_px", "y_px"]].to_numpy()).query(pix)
    keep = d < 7.0
    wt = img.ravel()[keep]
    sw = np.bincount(k[keep], weights=wt, minlength=len(centres))
    cx = np.bincount(k[keep], weights=wt * pix[keep, 0], minlength=len(centres)) / sw
    cy = np.bincount(k[keep], weights=wt * pix[keep, 1], minlength=len(centres)) / sw
    return cx, cy, sw


def test_white_centroids_at_scaled_lens_centres(white):
    img = white.image.astype(float)
    c = micro_image_centres(CAM)
    c = c[c.inside].reset_index(drop=True)
    cx, cy, _ = micro_image_centroids(img, c)
    err = np.hypot(cx - c.x_px, cy - c.y_px)
    assert np.max(err) < 0.05, np.max(err)


def test_white_level_gap_and_lit_fraction(white):
    img = white.image.astype(float)
    level = white.meta["white_level_counts"]
    assert level == pytest.approx(0.7 * 65535)
    c = micro_image_centres(CAM)
    r_img = RIG.micro_image_radius_px  # D f_mu / (2 l_i p_p) = 4.67 px
    assert r_img == pytest.approx(CAM.resolution().micro_image_diameter_px / 2)
    yy, xx = np.mgrid[0:300, 0:400]
    pix = np.column_stack([xx.ravel(), yy.ravel()])
    d, k = cKDTree(c[["x_px", "y_px"]].to_numpy()).query(pix)
    v = img.ravel()
    # fully lit pixels near the micro-image centres read the white level exactly
    np.testing.assert_allclose(v[d < r_img - 0.8], level, rtol=1e-6)
    # image-side f/6 > microlens f/4: a dark gap; nothing beyond the aperture image
    interior = (pix[:, 0] > 10) & (pix[:, 0] < 389) & (pix[:, 1] > 10) & (pix[:, 1] < 289)
    assert np.all(v[(d > r_img + 0.75) & interior] == 0)
    # lit area per micro-image = pi r_img^2 (px^2)
    inside = c.inside.to_numpy()
    sums = lens_sums(img, c, 0.5 * RIG.pitch * RIG.scale / RIG.pixel_pitch)[inside] / level
    assert np.mean(sums) == pytest.approx(math.pi * r_img**2, rel=2e-3)
    # ... i.e. the lit fraction is the micro-image area over the hexagonal cell area
    cell = (RIG.pitch * RIG.scale / RIG.pixel_pitch) ** 2 * math.sqrt(3) / 2
    assert np.mean(sums) / cell == pytest.approx(math.pi * r_img**2 / cell, rel=2e-3)


def test_rect_rotated_white_centroids():
    cam = small_camera(width_px=300, height_px=240, layout="rectangular", rotation_deg=-4.0)
    img = render(cam, White(), noise=False).image.astype(float)
    c = micro_image_centres(cam)
    c = c[c.inside].reset_index(drop=True)
    cx, cy, sw = micro_image_centroids(img, c)
    assert np.max(np.hypot(cx - c.x_px, cy - c.y_px)) < 0.05
    # rectangular cell: lit fraction pi r^2 / p^2
    p_px = cam.microlens_array.pitch_mm * cam.micro_image_scale / 0.0055
    assert np.median(sw) / (0.7 * 65535) == pytest.approx(
        math.pi * Rig.from_camera(cam).micro_image_radius_px ** 2, rel=5e-3)
    assert p_px > 2 * Rig.from_camera(cam).micro_image_radius_px


def test_white_noise_matches_photon_and_read_noise():
    cam = replace(CAM, sensor=replace(CAM.sensor, read_noise_e=40.0, full_well_e=5000.0))
    res = render(cam, White(), noise=True, seed=7, exposure=0.5)
    img = res.image.astype(float)
    c = micro_image_centres(cam)
    yy, xx = np.mgrid[0:300, 0:400]
    d, _ = cKDTree(c[["x_px", "y_px"]].to_numpy()).query(np.column_stack([xx.ravel(),
                                                                         yy.ravel()]))
    v = img.ravel()[d < 3.0]
    gain = res.meta["gain_e_per_count"]
    mean_e = 0.5 * 5000.0
    assert v.mean() == pytest.approx(mean_e / gain, rel=2e-3)
    expect_var = (mean_e + 40.0**2) / gain**2 + 1 / 12
    assert v.var() == pytest.approx(expect_var, rel=0.05)
    assert np.all(v == np.round(v)) and img.max() <= 65535
    # reproducible
    again = render(cam, White(), noise=True, seed=7, exposure=0.5).image
    np.testing.assert_array_equal(again, res.image)


# --------------------------------------------------------------------- point sources
def test_focused_point_lights_the_predicted_lens():
    c = micro_image_centres(CAM)
    for x, y in [(0.0, 0.0), (0.5, -0.3), (-1.2, 0.7)]:
        res = render(CAM, PointSource(x, y, 0.0), noise=False)
        sums = lens_sums(res.image.astype(float), c, 7.0)
        best = int(np.argmax(sums))
        assert sums[best] > 0.999 * sums.sum()
        # the lit lens contains the conjugate point s = -M x of the object point
        s_pred = -CAM.main_lens.magnification * np.array([x, y])
        lens_st = c.loc[best, ["s_mm", "t_mm"]].to_numpy(dtype=float)
        d_all = np.hypot(c.s_mm - s_pred[0], c.t_mm - s_pred[1])
        assert np.hypot(*(lens_st - s_pred)) == pytest.approx(d_all.min(), abs=1e-12)
        # and its micro-image is lit uniformly over the aperture image
        r = RIG.micro_image_radius_px
        cx, cy = c.loc[best, ["x_px", "y_px"]]
        yy, xx = np.mgrid[0:300, 0:400]
        core = np.hypot(xx - cx, yy - cy) < r - 0.8
        vals = res.image[core]
        assert vals.std() / vals.mean() < 1e-6


def test_point_energy_conserved():
    tot = []
    for x, y, z in [(0, 0, 0), (0.6, 0.2, 0), (0.1, -0.4, 8), (-0.7, 0.3, -12), (0.3, 0.3, 25)]:
        rad, _ = render_radiance(CAM, PointSource(x, y, z, power=10.0))
        tot.append(rad.sum())
    np.testing.assert_allclose(tot, 10.0, rtol=5e-3)


def test_defocused_point_disparity_follows_eq5():
    """A pixel at offset d from its micro-image centre sees u = -d l_i / f_mu; the lenses
    that receive the point's light through that pixel sit at object_to_lightfield(...)."""
    x, y, z = 0.2, -0.15, 20.0
    rad, truth = render_radiance(CAM, PointSource(x, y, z))
    c = truth["micro_images"]
    c = c[c.inside].reset_index(drop=True)
    lens = CAM.optics
    f_mu, pp = CAM.microlens_array.focal_length_mm, CAM.sensor.pixel_pitch_mm
    errs, us, ss = [], [], []
    for dx in range(-3, 4):
        for dy in range(-3, 4):
            if dx * dx + dy * dy > 9:
                continue
            vals = map_coordinates(rad.astype(float), [c.y_px + dy, c.x_px + dx], order=1)
            if vals.sum() <= 0:
                continue
            st = weighted_st(c, vals)
            u, v = -dx * pp * lens.l_i / f_mu, -dy * pp * lens.l_i / f_mu
            pred = np.array(lens.object_to_lightfield(x, y, z, u, v), dtype=float)
            errs.append(np.hypot(*(st - pred)))
            us.append(u)
            ss.append(st[0])
    assert len(errs) >= 25
    assert max(errs) < 0.35 * PITCH, max(errs) / PITCH
    # the slope ds/du = 1 - 1/alpha: the light-field shear of depth z
    slope = np.polyfit(us, ss, 1)[0]
    assert slope == pytest.approx(1 - 1 / lens.alpha_from_z(z), rel=0.05)


# --------------------------------------------------------------------- distortion, tilt
def _dot_centroids(img, c, dots, win_mm):
    """Centroid (s, t) of each dot's image in the per-lens sums of a bright-dot image."""
    sums = lens_sums(img, c, 7.0)
    out = []
    for s0, t0 in dots[["s_mm", "t_mm"]].to_numpy():
        near = np.hypot(c.s_mm - s0, c.t_mm - t0) < win_mm
        out.append(weighted_st(c[near], sums[near.to_numpy()]))
    return np.array(out)


def test_distortion_moves_dot_images_radially():
    k1 = 0.3
    cam0 = small_camera(width_px=640, height_px=480)
    cam1 = replace(cam0, main_lens=replace(cam0.main_lens, distortion_k1=k1))
    card = DotCard(z_mm=0.0, spacing_mm=1.6, dot_diameter_mm=0.6, dark_dots=False)
    r0 = render(cam0, card, noise=False)
    r1 = render(cam1, card, noise=False)
    c = r1.truth["micro_images"]
    dots = r1.truth["dots"]
    rig1 = Rig.from_camera(cam1)
    # keep dots whose image lies well inside the sensor
    dots = dots[(dots.x_px > 60) & (dots.x_px < 580) & (dots.y_px > 60) & (dots.y_px < 420)]
    assert len(dots) >= 6
    # prediction: solve -s/M (1 + k1 |s|^2/R^2) = x by bisection on |s| (independent of Rig)
    M, R = cam1.main_lens.magnification, rig1.half_diagonal
    pred = []
    for x, y in dots[["x_mm", "y_mm"]].to_numpy():
        rx = math.hypot(x, y)
        lo, hi = 0.0, rx * -M
        for _ in range(80):
            mid = 0.5 * (lo + hi)
            lo, hi = (mid, hi) if mid / -M * (1 + k1 * mid**2 / R**2) < rx else (lo, mid)
        pred.append(np.array([x, y]) / max(rx, 1e-12) * lo)
    pred = np.array(pred)
    meas1 = _dot_centroids(r1.image.astype(float), c, dots, 0.3)
    np.testing.assert_allclose(dots[["s_mm", "t_mm"]].to_numpy(), pred, atol=1e-9)
    err = np.hypot(*(meas1 - pred).T)
    assert err.max() < 0.15 * PITCH, err.max() / PITCH
    # without distortion the dots sit at s = -M x; the measured shift is the predicted
    # inward radial displacement (several pitches at the edge of the field)
    s0 = -M * dots[["x_mm", "y_mm"]].to_numpy()
    meas0 = _dot_centroids(r0.image.astype(float), c, dots.assign(s_mm=s0[:, 0],
                                                                  t_mm=s0[:, 1]), 0.3)
    np.testing.assert_allclose(meas0, s0, atol=0.15 * PITCH)
    shift, shift_pred = meas1 - meas0, pred - s0
    assert np.max(np.hypot(*shift_pred.T)) > 2 * PITCH
    np.testing.assert_allclose(shift, shift_pred, atol=0.2 * PITCH)
    far = np.hypot(*s0.T) > 0.5
    radial = np.sum(shift[far] * s0[far], axis=1) / np.hypot(*s0[far].T)
    assert np.all(radial < 0)


def test_pose_convention_and_point_equivalence():
    pose = Pose((5.0, 20.0), (0.1, -0.2, 3.0))
    q = np.array([[1.0, 0.0, 0.0], [0.0, 1.0, 0.0]])
    p = pose.to_camera(q) - pose.translation
    ay, ax = math.radians(20.0), math.radians(5.0)
    # about y by +20 deg brings the +x side towards the camera (z decreases)
    assert p[0, 2] == pytest.approx(-math.sin(ay))
    assert p[1, 2] == pytest.approx(math.sin(ax) * math.cos(ay))
    np.testing.assert_allclose(pose.to_target(pose.to_camera(q)), q, atol=1e-12)
    # a point source in the tilted target frame == the transformed point, untilted
    xyz = np.array([[0.4, -0.3, 2.0]])
    cam_xyz = pose.to_camera(xyz)[0]
    a, _ = render_radiance(CAM, PointSource(*xyz[0]), tilt_deg=(5.0, 20.0),
                           translation_mm=(0.1, -0.2, 3.0))
    b, _ = render_radiance(CAM, PointSource(*cam_xyz))
    np.testing.assert_allclose(a, b, atol=1e-6)


def test_tilted_card_dot_lands_where_its_camera_frame_position_says():
    """Ray transform into the target frame agrees with the pose used for the truth."""
    tilt = (-12.0, 25.0)
    x0, y0 = 0.6, -0.4
    card = DotCard(z_mm=0.0, spacing_mm=5.0, dot_diameter_mm=0.5, dark_dots=False,
                   extent_mm=(1.0, 1.0), offset_mm=(x0, y0))
    res = render(CAM, card, noise=False, tilt_deg=tilt)
    dots = res.truth["dots"]
    assert len(dots) == 1
    xc, yc, zc = dots.loc[0, ["x_cam_mm", "y_cam_mm", "z_cam_mm"]]
    expect = Pose(tilt).to_camera(np.array([[x0, y0, 0.0]]))[0]
    np.testing.assert_allclose([xc, yc, zc], expect, atol=1e-12)
    assert abs(zc) > 0.15  # the tilt moved the dot in depth
    # the same dot, frontal, at its camera-frame position
    flat = DotCard(z_mm=zc, spacing_mm=5.0, dot_diameter_mm=0.5, dark_dots=False,
                   extent_mm=(1.0, 1.0), offset_mm=(xc, yc))
    ref = render(CAM, flat, noise=False)
    c = res.truth["micro_images"]
    a = weighted_st(c, lens_sums(res.image.astype(float), c, 7.0))
    b = weighted_st(c, lens_sums(ref.image.astype(float), c, 7.0))
    assert np.hypot(*(a - b)) < 0.05 * PITCH
    np.testing.assert_allclose(b, dots.loc[0, ["s_mm", "t_mm"]].to_numpy(float),
                               atol=0.1 * PITCH)


def test_tilted_card_dot_depth_from_view_disparity():
    """Tilt + translation put a dot at depth z_cam; its light-field shear matches Eq. 5."""
    tilt, shift = (0.0, 45.0), (0.0, 0.0, 4.0)
    card = DotCard(z_mm=0.0, spacing_mm=9.0, dot_diameter_mm=0.4, dark_dots=False,
                   extent_mm=(1.0, 1.0), offset_mm=(-2.0, 0.2))
    rad, truth = render_radiance(CAM, card, tilt_deg=tilt, translation_mm=shift)
    d = truth["dots"].iloc[0]
    assert d.z_cam_mm == pytest.approx(4.0 + 2.0 * math.sin(math.radians(45.0)))
    c = truth["micro_images"]
    c = c[c.inside].reset_index(drop=True)
    lens = CAM.optics
    k = CAM.sensor.pixel_pitch_mm * lens.l_i / CAM.microlens_array.focal_length_mm
    us, ss = [], []
    for dx in range(-3, 4):
        vals = map_coordinates(rad.astype(float), [c.y_px, c.x_px + dx], order=1)
        u = -dx * k
        st = weighted_st(c, vals)
        pred = np.array(lens.object_to_lightfield(d.x_cam_mm, d.y_cam_mm, d.z_cam_mm, u, 0.0))
        assert np.hypot(*(st - pred)) < 0.2 * PITCH
        us.append(u)
        ss.append(st[0])
    slope = np.polyfit(us, ss, 1)[0]
    assert slope == pytest.approx(1 - 1 / lens.alpha_from_z(d.z_cam_mm), rel=0.08)
    # clearly not the shear of the untilted depth (4 mm)
    assert abs(slope - (1 - 1 / lens.alpha_from_z(4.0))) > 0.2 * abs(slope)


def test_dot_card_and_globe_truth():
    card = DotCard(z_mm=1.0, spacing_mm=0.8, dot_diameter_mm=0.3)
    dots = card.dots(RIG, Pose())
    assert dots.in_view.all() and len(dots) > 10
    np.testing.assert_allclose(dots.x_mm, 0.8 * dots.i)
    np.testing.assert_allclose(dots.z_mm, 1.0)
    globe = DotSurface(z_mm=-1.0, spacing_mm=0.5, dot_diameter_mm=0.2, shape="sphere",
                       radius_mm=2.0, extent_mm=(4.0, 4.0))
    g = globe.dots(RIG, Pose())
    # dots lie on the sphere centred (0, 0, z + R)
    np.testing.assert_allclose(np.sqrt(g.x_mm**2 + g.y_mm**2 + (g.z_mm - 1.0) ** 2), 2.0)
    assert g.z_mm.min() == pytest.approx(-1.0)
    # rendered: the globe's dark dots darken the image; its apex dot is at the centre
    img = render(CAM, globe, noise=False).image
    assert 0 < img.mean() < 0.7 * 65535 * 0.41


# --------------------------------------------------------------------- spheres
def test_backlit_sphere_shadow_area():
    """A focused opaque sphere removes pi (r M)^2 of microlens-plane area of light."""
    d = 0.8
    sph = pd.DataFrame({"x_mm": [0.3], "y_mm": [-0.2], "z_mm": [0.0], "diameter_mm": [d]})
    res = render(CAM, SphereField(sph), noise=False)
    white = render(CAM, White(), noise=False)
    c = res.truth["micro_images"]
    inside = c.inside.to_numpy()
    full = lens_sums(white.image.astype(float), c, 7.0)[inside]
    lost = 1.0 - lens_sums(res.image.astype(float), c, 7.0)[inside] / full
    cell = PITCH**2 * math.sqrt(3) / 2
    M = CAM.main_lens.magnification
    assert lost.sum() * cell == pytest.approx(math.pi * (0.5 * d * M) ** 2, rel=0.02)
    st = weighted_st(c[inside], lost)
    np.testing.assert_allclose(st, -M * np.array([0.3, -0.2]), atol=0.05 * PITCH)
    # bright particle on black: same footprint, inverted
    bright = render(CAM, SphereField(sph, backlit=False), noise=False)
    got = lens_sums(bright.image.astype(float), c, 7.0)[inside] / full
    np.testing.assert_allclose(got, lost, atol=1e-6)


def test_candidate_lists_are_conservative(monkeypatch):
    """The per-lens sphere lists give the same image as testing every sphere."""
    cam = replace(CAM, main_lens=replace(CAM.main_lens, distortion_k1=0.2))
    spheres = random_spheres(25, ((-2, 2), (-1.5, 1.5), (-25, 25)), (0.2, 0.8), seed=4)
    fast, _ = render_radiance(cam, SphereField(spheres), rays_per_pixel=16,
                              tilt_deg=(3, -4))

    def all_candidates(rig, lens_ij, objs, radius):
        n = len(lens_ij)
        ptr = np.arange(n + 1, dtype=np.int64) * len(objs)
        return ptr, np.tile(np.arange(len(objs), dtype=np.int64), n)

    monkeypatch.setattr(render_mod, "_candidates", all_candidates)
    slow, _ = render_radiance(cam, SphereField(spheres), rays_per_pixel=16, tilt_deg=(3, -4))
    np.testing.assert_array_equal(fast, slow)
    assert fast.min() == 0 and (fast < 1).mean() > 0.01  # the spheres did cast shadows


def test_random_spheres_respect_separation():
    t = random_spheres(60, ((-3, 3), (-2, 2), (-5, 5)), (0.5, 1.0), seed=2, min_separation=0.1)
    xyz = t[["x_mm", "y_mm", "z_mm"]].to_numpy()
    d = np.linalg.norm(xyz[:, None] - xyz[None], axis=2)
    r = t.diameter_mm.to_numpy() / 2
    gap = d - r[:, None] - r[None]
    np.fill_diagonal(gap, np.inf)
    assert gap.min() >= 0.1
    assert t.diameter_mm.between(0.5, 1.0).all() and t.z_mm.between(-5, 5).all()
    with pytest.raises(PlenoptrackError):
        random_spheres(40, ((0, 1), (0, 1), (0, 1)), (0.5, 0.6), seed=0)


def test_bad_inputs():
    with pytest.raises(PlenoptrackError, match="square"):
        render(CAM, White(), rays_per_pixel=10)
    with pytest.raises(PlenoptrackError, match="lacks"):
        render(Camera(), White())
    with pytest.raises(PlenoptrackError, match="below the spacing"):
        render(CAM, DotCard(0.0, 0.5, 0.6))
    with pytest.raises(PlenoptrackError, match="column"):
        render(CAM, SphereField(pd.DataFrame({"x_mm": [0.0]})))
    with pytest.raises(PlenoptrackError, match="main lens"):
        render(CAM, PointSource(0, 0, -400.0))


# --------------------------------------------------------------------- CLI
def run(*args: str) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-m", "plenoptrack", *args], capture_output=True,
                          text=True, timeout=120)


def test_cli_camera_white_dots_particles(tmp_path):
    import tifffile

    cam = tmp_path / "cam.toml"
    r = run("simulate", "camera", "-o", str(cam), "--width-px", "200", "--height-px", "160",
            "--layout", "rect", "--rotation-deg", "2", "--distortion-k1", "0.05")
    assert r.returncode == 0, r.stderr
    c = Camera.from_toml(cam)
    assert c.microlens_array.layout == "rectangular" and c.sensor.width_px == 200
    assert c.main_lens.distortion_k1 == 0.05
    r = run("simulate", "white", "--camera", str(cam), "-o", str(tmp_path / "w.tif"),
            "--no-noise")
    assert r.returncode == 0, r.stderr
    img = tifffile.imread(tmp_path / "w.tif")
    assert img.dtype == np.uint16 and img.shape == (160, 200)
    assert abs(int(img.max()) - 0.7 * 65535) <= 1
    centres = pd.read_csv(tmp_path / "w_centres.csv")
    pd.testing.assert_frame_equal(centres, micro_image_centres(c), check_dtype=False)
    r = run("simulate", "dots", "--camera", str(cam), "--z-mm", "2", "--spacing-mm", "0.5",
            "--dot-diameter-mm", "0.2", "-o", str(tmp_path / "d.tif"), "--tilt-deg", "0", "10")
    assert r.returncode == 0, r.stderr
    dots = pd.read_csv(tmp_path / "d_dots.csv")
    assert {"i", "j", "x_mm", "y_mm", "z_mm"} <= set(dots.columns) and (dots.z_mm == 2).all()
    r = run("simulate", "particles", "--camera", str(cam), "-n", "5", "--diameter-mm", "0.3",
            "0.5", "--z-lim", "-4", "4", "-o", str(tmp_path / "p.tif"), "--bright",
            "--truth", str(tmp_path / "p.parquet"))
    assert r.returncode == 0, r.stderr
    p = pd.read_parquet(tmp_path / "p.parquet")
    assert len(p) == 5 and p.z_mm.between(-4, 4).all()
    assert list(p.columns[:4]) == ["x_mm", "y_mm", "z_mm", "diameter_mm"]


def test_cli_errors(tmp_path):
    r = run("simulate", "white", "--camera", str(tmp_path / "none.toml"), "-o",
            str(tmp_path / "w.tif"))
    assert r.returncode == 2 and r.stderr.startswith("error:") and "no such file" in r.stderr
    assert len(r.stderr.strip().splitlines()) == 1
    cam = tmp_path / "cam.toml"
    cam.write_text(small_camera(width_px=64, height_px=48).to_toml())
    r = run("simulate", "white", "--camera", str(cam), "-o", str(tmp_path / "no" / "w.tif"))
    assert r.returncode == 2 and "does not exist" in r.stderr
    r = run("simulate", "dots", "--camera", str(cam), "--z-mm", "0", "--spacing-mm", "0.2",
            "--dot-diameter-mm", "0.3", "-o", str(tmp_path / "d.tif"))
    assert r.returncode == 2 and "below the spacing" in r.stderr
    assert not (tmp_path / "d.tif").exists() and not (tmp_path / "d_dots.csv").exists()
