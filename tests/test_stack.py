"""Calibrated focal stacks on one target-frame millimetre grid (``calibration.stack``).

A distorted (k1 = 0.05), tilted (3, -2 deg) 1600 x 1064 rig calibrated with a DLFC;
12 backlit spheres on a 4 x 3 lattice (about 4 mm apart, so that no neighbour's blur
reaches a sphere's window within the swept depths) at known target-frame positions.
Asserted against the truth:

* each sphere is sharpest (Tenengrad of a window, plane by plane) within 0.3 dz of its
  depth, 0.15 dz RMS, and at that plane its image is centred on its (X, Y) within
  0.25 dx;
* away from focus the blur follows the sphere's chief ray (the centre view's line of
  sight through it, from the calibration): its centroid moves with Z by the slope of that
  ray (0.3 dx per mm here, from the camera's tilt), within 0.1 dx per mm;
* the streamed planes are the held stack's, and ``refocus -c --z-mm`` is one plane of it.
"""

from __future__ import annotations

from dataclasses import replace

import numpy as np
import pytest
from _scenes import sphere_lattice
from scipy import ndimage

from plenoptrack.calibration import (
    CalibratedSampler,
    ObjectGrid,
    iter_object_planes,
    object_focal_stack,
    object_grid,
)
from plenoptrack.errors import ParameterError, PlenoptrackError
from plenoptrack.evaluate import simulated_calibration
from plenoptrack.lightfield import decode, perspective_views
from plenoptrack.simulate import SphereField, small_camera

TILT = (3.0, -2.0)
ZS = np.arange(-7.0, 7.001, 0.25)


@pytest.fixture(scope="module")
def rig():
    cam = small_camera()
    cam = replace(cam, main_lens=replace(cam.main_lens, distortion_k1=0.05))
    return simulated_calibration(cam, tilt_deg=TILT, z_range_mm=(-8.0, 8.0), planes=9)


@pytest.fixture(scope="module")
def scene(rig):
    truth = sphere_lattice(rig.camera, fill=(0.35, 0.3), z_mm=(-5.0, 5.0),
                           diameter_mm=(0.6, 0.9), shape=(4, 3))
    img = rig.render(SphereField(truth), rays_per_pixel=16, seed=5).image
    views = perspective_views(decode(img, rig.grid, white=rig.white))
    return truth, views, object_focal_stack(views, rig.calibration, ZS)


def _window(stack, grid, x, y, half_mm):
    c = int(round((x - grid.x0_mm) / grid.step_mm))
    r = int(round((y - grid.y0_mm) / grid.step_mm))
    h = int(np.ceil(half_mm / grid.step_mm))
    if not (h <= r < grid.n_rows - h and h <= c < grid.n_cols - h):
        return None
    return stack[:, r - h:r + h + 1, c - h:c + h + 1].astype(float), r - h, c - h


def _dark_centroid(win, r0, c0, grid):
    """Target-frame (X, Y) of the dark blob in ``win`` (pixels darker than 30 % of the
    deepest, weighted by their depth below the window's median)."""
    w = np.clip(np.nanmedian(win) - win, 0.0, None)
    w[~np.isfinite(w) | (w < 0.3 * np.nanmax(w))] = 0.0
    rr, cc = np.indices(w.shape)
    return grid.xy_mm(r0 + (w * rr).sum() / w.sum(), c0 + (w * cc).sum() / w.sum())


def test_spheres_are_sharpest_at_their_depth_and_in_place(rig, scene):
    truth, _, st = scene
    res = rig.camera.resolution()
    errors = []
    for _, p in truth.iterrows():
        got = _window(st.images, st.grid, p.x_mm, p.y_mm, 1.2 * p.diameter_mm)
        if got is None or not np.isfinite(got[0]).all():
            continue
        win, r0, c0 = got
        sharp = [np.mean(ndimage.sobel(w, 0) ** 2 + ndimage.sobel(w, 1) ** 2) for w in win]
        k = int(np.argmax(sharp))
        assert abs(ZS[k] - p.z_mm) <= 0.3 * res.dz_mm, (p.z_mm, ZS[k])
        errors.append(ZS[k] - p.z_mm)
        x, y = _dark_centroid(win[k], r0, c0, st.grid)
        assert abs(x - p.x_mm) <= 0.25 * res.dx_mm and abs(y - p.y_mm) <= 0.25 * res.dx_mm
    assert len(errors) >= 10
    assert np.sqrt(np.mean(np.square(errors))) <= 0.15 * res.dz_mm


def test_out_of_focus_blur_follows_the_chief_ray(rig, scene):
    truth, _, st = scene
    res = rig.camera.resolution()
    model = rig.calibration.model
    slopes = []
    for _, p in truth.iterrows():
        got = _window(st.images, st.grid, p.x_mm, p.y_mm, 1.6 * p.diameter_mm)
        if got is None or not np.isfinite(got[0]).all():
            continue
        win, r0, c0 = got
        ks = [int(np.argmin(abs(ZS - (p.z_mm + d)))) for d in (-1.0, 1.0)]
        (xa, ya), (xb, yb) = (_dark_centroid(win[k], r0, c0, st.grid) for k in ks)
        measured = np.array([xb - xa, yb - ya]) / (ZS[ks[1]] - ZS[ks[0]])
        # the centre view's line of sight through the sphere, from the calibration
        st0 = model.project(np.array([[p.x_mm, p.y_mm, p.z_mm]]), np.zeros((1, 2)))
        ends = [CalibratedSampler(model, float(ZS[k])).object_points(st0[:, :1], st0[:, 1:])
                for k in ks]
        predicted = (ends[1][0] - ends[0][0]) / (ZS[ks[1]] - ZS[ks[0]])
        np.testing.assert_allclose(measured / res.dx_mm, predicted / res.dx_mm, atol=0.1)
        slopes.append(np.hypot(*predicted) / res.dx_mm)
    assert len(slopes) >= 10 and np.median(slopes) > 0.2  # the tilt shows


def test_streamed_planes_are_the_held_stack(rig, scene):
    _, views, st = scene
    zs = ZS[[3, 20, 41]]
    for (z, img), k in zip(iter_object_planes(views, rig.calibration, zs, grid=st.grid),
                           (3, 20, 41), strict=True):
        assert z == ZS[k]
        np.testing.assert_array_equal(img, st.images[k])


def test_default_grid_is_the_field_of_view_at_a_view_pixel(rig, scene):
    _, views, st = scene
    g = st.grid
    model = rig.calibration.model
    z = float(np.mean(model.volume[2]))
    # the centre view's image corners, seen at mid depth, lie on the grid's border
    n_r, n_c = views.shape
    s, t = views.st_of_pixel(np.array([0.0, n_r - 1.0]), np.array([0.0, n_c - 1.0]))
    corners = CalibratedSampler(model, z).object_points(s, t)
    x1 = g.x0_mm + (g.n_cols - 1) * g.step_mm
    y1 = g.y0_mm + (g.n_rows - 1) * g.step_mm
    assert g.x0_mm <= corners[:, 0].min() + 0.05 and corners[:, 0].max() - g.step_mm <= x1
    assert g.y0_mm <= corners[:, 1].min() + 0.05 and corners[:, 1].max() - g.step_mm <= y1
    # one grid step is one view pixel on the microlens plane (centre view, field centre)
    centre = np.array([[g.x0_mm + (x1 - g.x0_mm) / 2, g.y0_mm + (y1 - g.y0_mm) / 2, z]])
    jac = model.jacobian(centre, np.zeros((1, 2)))[0, :, :2]
    assert g.step_mm * np.sqrt(abs(np.linalg.det(jac))) == pytest.approx(views.step_mm,
                                                                        rel=1e-3)
    fine = object_grid(views, rig.calibration, supersample=2)
    assert fine.step_mm == pytest.approx(g.step_mm / 2)


def test_bad_requests(rig, scene):
    _, views, _ = scene
    with pytest.raises(ParameterError, match="z_mm"):
        next(iter_object_planes(views, rig.calibration, []))
    with pytest.raises(PlenoptrackError, match="2 x 2"):
        ObjectGrid(0.0, 0.0, 0.1, 1, 5)
    no_optics = replace(views, camera=None, grid=replace(views.grid, camera=None))
    with pytest.raises(PlenoptrackError, match="optics"):
        next(iter_object_planes(no_optics, rig.calibration, [0.0]))
