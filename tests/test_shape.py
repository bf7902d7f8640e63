"""In-plane size and shape (plenoptrack.locate.shape) against simulated ground truth."""

from __future__ import annotations

import dataclasses

import numpy as np
import pandas as pd
import pytest

from plenoptrack.calibration.models.thinlens import ThinLensModel
from plenoptrack.camera import ThinLens
from plenoptrack.errors import PlenoptrackError
from plenoptrack.lightfield import decode, perspective_views
from plenoptrack.locate import shape
from plenoptrack.simulate import SphereField, White, ideal_grid, render, small_camera

VOLUME = np.array([[-10.0, 10.0], [-10.0, 10.0], [-20.0, 20.0]])


def thin_lens_model() -> ThinLensModel:
    """Identity pose: target frame = camera frame of the undistorted simulator."""
    return ThinLensModel(ThinLens(105.0, -0.5), np.zeros(3), np.zeros(3), VOLUME)


@pytest.fixture(scope="module")
def rig():
    cam = small_camera(width_px=800, height_px=600)
    grid = ideal_grid(cam)
    white = render(cam, White(), noise=False, rays_per_pixel=16).image
    return cam, grid, white


@pytest.fixture(scope="module")
def spheres(rig):
    """20 backlit spheres 0.5-1 mm on a 1.7 mm lateral lattice, |z| <= 15 mm, with noise."""
    cam, grid, white = rig
    rng = np.random.default_rng(7)
    gx, gy = np.meshgrid(np.arange(5) * 1.7 - 3.4, np.arange(4) * 1.7 - 2.55)
    n = gx.size
    table = pd.DataFrame({"x_mm": gx.ravel() + rng.uniform(-0.1, 0.1, n),
                          "y_mm": gy.ravel() + rng.uniform(-0.1, 0.1, n),
                          "z_mm": rng.uniform(-15, 15, n),
                          "diameter_mm": rng.uniform(0.5, 1.0, n)})
    raw = render(cam, SphereField(table, backlit=True), rays_per_pixel=16, noise=True, seed=3)
    views = perspective_views(decode(raw.image, grid, white=white))
    return views, raw.truth["spheres"]


def test_diameter_of_spheres_within_half_a_microlens(spheres, rig):
    views, truth = spheres
    cam = rig[0]
    dx = cam.resolution().dx_mm
    xyz = truth[["x_mm", "y_mm", "z_mm"]].to_numpy()
    dia = truth["diameter_mm"].to_numpy()
    used = np.ones((len(xyz), views.n_views), bool)
    size = 0.6 * dia + 2 * dx
    model = thin_lens_model()
    mae = {}
    for method in shape.METHODS:
        r = shape.measure_shapes(views, model, xyz, used, size_mm=size, method=method)
        assert list(r.columns) == shape.SHAPE_COLUMNS and len(r) == len(xyz)
        err = r["diameter_mm"].to_numpy() - dia
        assert np.isfinite(err).all()
        mae[method] = float(np.mean(np.abs(err)))
        print(f"{method}: diameter error mean {err.mean():+.4f} mm, MAE {mae[method]:.4f} mm "
              f"({mae[method] / dx:.3f} dx)")
        # area and equivalent diameter agree; the ellipse axes carry the same area
        np.testing.assert_allclose(r["area_mm2"], np.pi / 4 * r["diameter_mm"] ** 2, rtol=1e-9)
        if method == "contrast":
            np.testing.assert_allclose(np.pi / 4 * r["major_mm"] * r["minor_mm"], r["area_mm2"],
                                       rtol=1e-6)
        # spheres are round
        assert np.median(r["eccentricity"]) < 0.4
        assert np.all(r["minor_mm"] <= r["major_mm"] + 1e-12)
    assert mae[shape.DEFAULT_METHOD] <= 0.5 * dx  # issue 4 target
    assert mae[shape.DEFAULT_METHOD] <= mae["otsu"]  # the default is the more accurate


def _painted_views(rig, centre, a_mm, b_mm, angle_deg, ss=4):
    """Views of a black ellipse (semi-axes a, b, major axis at angle_deg from +X towards +Y)
    on a white plane at depth centre[2], painted analytically (ss x ss supersampling)."""
    cam, grid, white = rig
    base = perspective_views(decode(white, grid, white=white))
    model = thin_lens_model()
    n_r, n_c = base.shape
    off = (np.arange(ss) + 0.5) / ss - 0.5
    rr = (np.arange(n_r)[:, None, None, None] + off[None, None, :, None])
    cc = (np.arange(n_c)[None, :, None, None] + off[None, None, None, :])
    s, t = base.st_of_pixel(rr, cc)
    th = np.deg2rad(angle_deg)
    imgs = np.empty_like(base.images)
    z = centre[2]
    for m, uv in enumerate(base.uv_mm):
        # at fixed depth and aperture point the thin-lens map X -> s is affine
        p0, px, py = model.project(np.array([[0, 0, z], [1, 0, z], [0, 1, z]], float), uv[None])
        x = (s - p0[0]) / (px[0] - p0[0]) - centre[0]
        y = (t - p0[1]) / (py[1] - p0[1]) - centre[1]
        xr = x * np.cos(th) + y * np.sin(th)
        yr = -x * np.sin(th) + y * np.cos(th)
        inside = (xr / a_mm) ** 2 + (yr / b_mm) ** 2 <= 1.0
        imgs[m] = np.where(np.isnan(base.images[m]), np.nan,
                           1.0 - inside.mean(axis=(2, 3)))
    return dataclasses.replace(base, images=imgs.astype(np.float32)), model


@pytest.mark.parametrize("angle", [30.0, -55.0, 90.0])
def test_elongated_particle_orientation_and_eccentricity(rig, angle):
    a, b = 0.6, 0.25
    centre = np.array([0.4, -0.3, 6.0])
    views, model = _painted_views(rig, centre, a, b, angle)
    used = np.ones((1, views.n_views), bool)
    for method in shape.METHODS:
        r = shape.measure_shapes(views, model, centre[None], used, size_mm=1.0, method=method)
        row = r.iloc[0]
        d_ang = (row["orientation_deg"] - angle + 90.0) % 180.0 - 90.0
        assert abs(d_ang) < 3.0, (method, row["orientation_deg"])
        assert -90.0 < row["orientation_deg"] <= 90.0
        assert row["eccentricity"] == pytest.approx(np.sqrt(1 - (b / a) ** 2), abs=0.05)
        assert row["major_mm"] == pytest.approx(2 * a, abs=0.08)
        assert row["minor_mm"] == pytest.approx(2 * b, abs=0.08)
        rel = 0.05 if method == "contrast" else 0.15
        assert row["area_mm2"] == pytest.approx(np.pi * a * b, rel=rel)


def test_patch_is_in_object_millimetres(rig):
    """A disc painted at (x, y, z) appears centred in its patch with the right radius."""
    centre = np.array([-1.0, 0.5, -12.0])
    views, model = _painted_views(rig, centre, 0.4, 0.4, 0.0)
    used = np.ones((1, views.n_views), bool)
    p = shape.refocus_patches(views, model, centre[None], used, size_mm=0.8)
    img = p[0]
    h = p.pixel_mm[0]
    k = p.half_px[0]
    assert img.shape == (2 * k + 1, 2 * k + 1) and np.isfinite(img).all()
    c = 1.0 - img
    yy, xx = (np.mgrid[0:img.shape[0], 0:img.shape[1]] - k) * h
    assert np.sum(c * xx) / np.sum(c) == pytest.approx(0.0, abs=0.01)
    assert np.sum(c * yy) / np.sum(c) == pytest.approx(0.0, abs=0.01)
    assert np.sum(c) * h * h == pytest.approx(np.pi * 0.4 ** 2, rel=0.03)


def test_empty_unmeasurable_and_bad_input(spheres):
    views, truth = spheres
    model = thin_lens_model()
    r = shape.measure_shapes(views, model, np.zeros((0, 3)), np.zeros((0, views.n_views), bool),
                             size_mm=np.zeros(0))
    assert r.empty and list(r.columns) == shape.SHAPE_COLUMNS
    xyz = truth[["x_mm", "y_mm", "z_mm"]].to_numpy()[:2]
    used = np.ones((2, views.n_views), bool)
    used[1] = False  # found in no view: a NaN row
    r = shape.measure_shapes(views, model, xyz, used, size_mm=0.8)
    assert np.isfinite(r.iloc[0].to_numpy()).all() and r.iloc[1].isna().all()
    # a "particle" on blank background (between lattice sites): NaN, not noise
    r = shape.measure_shapes(views, model, np.array([[-2.55, 0.0, 0.0]]),
                             np.ones((1, views.n_views), bool), size_mm=0.3)
    assert len(r) == 1 and r.iloc[0].isna().all()
    with pytest.raises(PlenoptrackError, match="used"):
        shape.measure_shapes(views, model, xyz, used[:, :5], size_mm=0.8)
    with pytest.raises(PlenoptrackError, match="method"):
        shape.measure_shapes(views, model, xyz, used, size_mm=0.8, method="magic")
    with pytest.raises(PlenoptrackError, match="size_mm"):
        shape.measure_shapes(views, model, xyz, used, size_mm=-1.0)
    with pytest.raises(PlenoptrackError, match="positions"):
        shape.measure_shapes(views, model, xyz[:, :2], used, size_mm=0.8)


def test_particle_beside_a_defocused_neighbour_is_measured():
    """A 0.32 mm sphere 0.34 and 0.54 mm (in-plane) from two spheres 5 mm deeper, as in a
    dense frame of an M = -0.8 rig: the pixels nearer to the neighbours are cut off the
    particle's patch, and its background is taken from what is left. The neighbours'
    defocused shadows, counted as background, had made the noise look as deep as the
    particle: its size came out NaN. Located and measured as a user's frame is
    (locate_views); every sphere within half the in-plane resolution."""
    from plenoptrack.locate import LocateParams, locate_views

    mag = -0.8
    cam = small_camera(width_px=800, height_px=600, magnification=mag)
    grid = ideal_grid(cam)
    white = render(cam, White(), noise=False, rays_per_pixel=16).image
    model = ThinLensModel(ThinLens(105.0, mag), np.zeros(3), np.zeros(3),
                          np.array([[-5.0, 5.0], [-5.0, 5.0], [-6.0, 6.0]]))
    table = pd.DataFrame({"x_mm": [0.3, -0.024, 0.791, 0.071, 1.324],
                          "y_mm": [-0.2, -0.104, -0.418, 0.732, -0.277],
                          "z_mm": [-3.09, 1.83, 1.98, 0.16, -1.97],
                          "diameter_mm": [0.324, 0.536, 0.339, 0.335, 0.436]})
    raw = render(cam, SphereField(table, backlit=True), rays_per_pixel=16, noise=True, seed=3)
    views = perspective_views(decode(raw.image, grid, white=white))
    p = locate_views(views, model, params=LocateParams().with_optics(cam)).particles
    assert len(p) == len(table)
    near = np.hypot(p["x_mm"].to_numpy()[:, None] - table["x_mm"].to_numpy()[None],
                    p["y_mm"].to_numpy()[:, None] - table["y_mm"].to_numpy()[None]).argmin(1)
    assert sorted(near) == list(range(len(table)))
    err = p["diameter_mm"].to_numpy() - table["diameter_mm"].to_numpy()[near]
    assert np.isfinite(err).all()
    assert np.abs(err).max() <= 0.5 * cam.resolution().dx_mm
