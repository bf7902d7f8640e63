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


# ---- the compiled plane, the read positions interpolated in Z, the focus kernels


def _reference_plane(images, weights, node_col, node_row, node_px, min_den, shape):
    """NumPy reference of ``object_plane_kernel``: read positions bilinear in the node
    lattice, each view read bilinearly from its valid samples (by their weights)."""
    n_v, n_h, n_w = images.shape
    n_nr, n_nc = node_col.shape[1:]
    rr, cc = np.meshgrid(np.arange(shape[0]), np.arange(shape[1]), indexing="ij")
    gr, gc = rr / node_px, cc / node_px
    i0 = np.minimum(gr.astype(int), n_nr - 2)
    j0 = np.minimum(gc.astype(int), n_nc - 2)
    fr, fc = gr - i0, gc - j0
    num = np.zeros(shape)
    den = np.zeros(shape)
    for m in range(n_v):
        if weights[m] == 0:
            continue
        x, y = ((1 - fr) * ((1 - fc) * a[m, i0, j0] + fc * a[m, i0, j0 + 1])
                + fr * ((1 - fc) * a[m, i0 + 1, j0] + fc * a[m, i0 + 1, j0 + 1])
                for a in (node_col, node_row))
        inside = (x >= 0) & (x <= n_w - 1) & (y >= 0) & (y <= n_h - 1)
        x0 = np.clip(np.floor(x), 0, n_w - 2).astype(int)
        y0 = np.clip(np.floor(y), 0, n_h - 2).astype(int)
        fx, fy = x - x0, y - y0
        for dy, dx, wt in ((0, 0, (1 - fx) * (1 - fy)), (0, 1, fx * (1 - fy)),
                           (1, 0, (1 - fx) * fy), (1, 1, fx * fy)):
            val = images[m, y0 + dy, x0 + dx]
            ok = inside & np.isfinite(val)
            num += np.where(ok, weights[m] * wt * np.where(ok, val, 0.0), 0.0)
            den += np.where(ok, weights[m] * wt, 0.0)
    with np.errstate(invalid="ignore", divide="ignore"):
        return np.where((den >= min_den) & (den > 0), num / den, np.nan)


def test_plane_kernel_matches_a_numpy_reference():
    """Invalid samples, reads across and beyond the views' borders, a view of weight 0
    (all NaN: never read), node intervals that do not divide the grid."""
    from plenoptrack.calibration._stack_kernels import object_plane_kernel

    rng = np.random.default_rng(4)
    n_v, n_h, n_w, shape, npx = 6, 40, 50, (37, 53), 4
    images = rng.uniform(0.2, 1.0, (n_v, n_h, n_w)).astype(np.float32)
    images[rng.random(images.shape) < 0.03] = np.nan
    images[:, :3, :] = np.nan  # an invalid border band
    images[2] = np.nan
    weights = np.array([1.0, 0.5, 0.0, 1.0, 2.0, 1.0])
    n_nr, n_nc = (shape[0] - 2) // npx + 2, (shape[1] - 2) // npx + 2
    ii, jj = np.meshgrid(np.arange(n_nr) * npx, np.arange(n_nc) * npx, indexing="ij")
    shift = rng.uniform(-4, 4, (n_v, 2))
    node_col = 0.97 * jj[None] + 0.02 * ii[None] + shift[:, :1, None] - 1.5 \
        + 0.3 * np.sin(ii / 9.0)[None]
    node_row = 1.02 * ii[None] - 0.03 * jj[None] + shift[:, 1:, None] + 0.5
    node_col, node_row = (np.ascontiguousarray(a) for a in (node_col, node_row))
    out = np.empty(shape, dtype=np.float32)
    object_plane_kernel(images, weights, node_col, node_row, float(npx), 0.6, out)
    ref = _reference_plane(images.astype(float), weights, node_col, node_row, npx, 0.6,
                           shape)
    assert np.array_equal(np.isnan(out), np.isnan(ref))
    assert 0.02 < np.isnan(ref).mean() < 0.5  # both cases are exercised
    np.testing.assert_allclose(out[np.isfinite(ref)], ref[np.isfinite(ref)], rtol=2e-6)


def test_read_positions_interpolated_in_z():
    """A polynomial in Z is interpolated at its degree (to rounding), a smooth
    non-polynomial one to Z_TOL_PX, and the interpolation is refused where it does not
    pay (few planes) or cannot reach the tolerance (a kink)."""
    from plenoptrack.calibration.stack import Z_TOL_PX, _z_interpolation

    rng = np.random.default_rng(2)
    coef = rng.normal(size=(4, 2, 3, 5, 6)) * 50.0
    calls = []

    def cubic(z):
        calls.append(z)
        return sum(c * (z / 8.0) ** k for k, c in enumerate(coef))

    zs = np.linspace(-8.0, 8.0, 200)
    f = _z_interpolation(cubic, zs, 3)
    assert f is not None and len(calls) == 4 + 3  # the 4 nodes of degree 3, 3 checks
    assert max(np.abs(f(z) - cubic(z)).max() for z in zs[::7]) < 1e-9
    assert _z_interpolation(cubic, zs[:7], 3) is None  # 4 nodes + 3 checks: no gain

    def lens(z):  # the thin-lens form: 1 / (distance)
        return coef[0] + 400.0 / (90.0 + z) * coef[1]

    f = _z_interpolation(lens, zs, None)
    assert f is not None
    assert max(np.abs(f(z) - lens(z)).max() for z in zs) <= Z_TOL_PX

    def kink(z):
        return coef[0] + np.abs(z - 1.234) * coef[1]

    assert _z_interpolation(kink, zs, None) is None


def test_many_planes_are_the_single_planes(rig, scene):
    """A stack of many planes (read positions interpolated in Z) gives each plane as it
    is made alone (projected through the calibration), within 1e-6 of the image range."""
    _, views, st = scene
    for k in (0, 17, 40, len(ZS) - 1):
        (_, alone), = iter_object_planes(views, rig.calibration, ZS[k:k + 1], grid=st.grid)
        a, b = alone[np.isfinite(alone)], st.images[k][np.isfinite(alone)]
        assert np.array_equal(np.isnan(alone), np.isnan(st.images[k]))
        assert np.abs(a - b).max() <= 1e-6 * (a.max() - a.min())


def _reference_tenengrad(plane):
    """The Tenengrad through scipy.ndimage: Sobel of the zero-filled plane, zeroed where
    the 3 x 3 neighbourhood (or the border) holds an invalid pixel."""
    valid = np.isfinite(plane)
    filled = np.where(valid, plane, 0.0).astype(np.float64)
    gx, gy = ndimage.sobel(filled, 1), ndimage.sobel(filled, 0)
    ok = ndimage.minimum_filter(valid, size=3, mode="constant", cval=False)
    return np.where(ok, gx * gx + gy * gy, 0.0)


@pytest.mark.parametrize("dark", [True, False])
def test_focus_plane_update_matches_numpy(dark):
    """The fused pass of depth from focus: each plane's Tenengrad (scipy's Sobel) and the
    running minimum (maximum) projection with the plane of its extreme."""
    from plenoptrack.locate import _focus_kernels
    from plenoptrack.locate.focus import tenengrad

    rng = np.random.default_rng(6)
    planes = rng.normal(1.0, 0.3, (5, 30, 41)).astype(np.float32)
    planes[rng.random(planes.shape) < 0.02] = np.nan
    planes[:, :, 0] = np.inf
    proj = np.full((30, 41), np.inf if dark else -np.inf)
    depth = np.zeros((30, 41), dtype=np.int32)
    sharp = np.empty(planes.shape, dtype=np.float32)
    for k, p in enumerate(planes):
        _focus_kernels.stack_plane_update(p, k, dark, proj, depth, sharp[k])
        ref = _reference_tenengrad(p)
        np.testing.assert_allclose(sharp[k], ref, rtol=1e-6, atol=1e-6)
        np.testing.assert_allclose(tenengrad(p), ref, rtol=1e-12, atol=1e-12)
        np.testing.assert_allclose(tenengrad(p.astype(float)), ref, rtol=1e-12, atol=1e-12)
    with np.errstate(invalid="ignore"):
        filled = np.where(np.isnan(planes), np.inf if dark else -np.inf, planes)
        want = filled.min(axis=0) if dark else filled.max(axis=0)
        want_k = np.argmin(filled, axis=0) if dark else np.argmax(filled, axis=0)
    np.testing.assert_array_equal(proj, want)
    hit = np.isfinite(want) & ~np.isinf(planes).all(axis=0)
    np.testing.assert_array_equal(depth[hit], want_k[hit])
