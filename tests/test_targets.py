"""Dot-card target detection against simulator ground truth.

Rig: seed optics (M = -0.5, hexagonal MLA) on a 640 x 480 sensor; card spacing 0.8 mm, dot
diameter 0.4 mm (0.4 / 0.2 mm on the microlens plane: about 10.4 / 5.2 view pixels).
Ground truth: the simulator's dot table (target indices, camera-frame position, chief-ray
microlens-plane position ``s_mm, t_mm`` of the central view).
"""

from __future__ import annotations

import numpy as np
import pytest
from scipy.spatial import cKDTree

from plenoptrack.calibration.targets import associate_grid, detect_target, find_dots
from plenoptrack.errors import PlenoptrackError
from plenoptrack.lightfield import decode, perspective_views
from plenoptrack.simulate import DotCard, White, ideal_grid, render, small_camera

SPACING, DIAM = 0.8, 0.4


@pytest.fixture(scope="module")
def rig():
    cam = small_camera(width_px=640, height_px=480)
    g = ideal_grid(cam)
    white = render(cam, White(), noise=False, rays_per_pixel=16).image
    return cam, g, white


def card_views(rig, z, *, dark=True, tilt=(0.0, 0.0), extent=None, offset=(0.0, 0.0), seed=0,
               background=0.0):
    cam, g, white = rig
    r = render(cam, DotCard(z, SPACING, DIAM, dark_dots=dark, extent_mm=extent,
                            offset_mm=offset, background=background),
               noise=True, rays_per_pixel=16, tilt_deg=tilt, seed=seed)
    return perspective_views(decode(r.image, g, white=white)), r.truth["dots"]


def truth_view_px(views, dots):
    """Central-view truth positions as view pixels (x = col, y = row)."""
    rr, cc = views.pixel_of_st(dots.s_mm.to_numpy(), dots.t_mm.to_numpy())
    return np.column_stack([cc, rr])


def truth_origin(cam, dots):
    """(i, j) of the truth dot whose central-view image is nearest the sensor centre."""
    w, h = cam.sensor.width_px, cam.sensor.height_px
    k = int(np.argmin(np.hypot(dots.x_px - (w - 1) / 2, dots.y_px - (h - 1) / 2)))
    return int(dots.i.iloc[k]), int(dots.j.iloc[k])


@pytest.fixture(scope="module")
def frontal(rig):
    return card_views(rig, 0.0, seed=1)


def test_centre_view_centroids_vs_truth(frontal):
    """Noisy frontal card at z = 0: the weighted centroid (default) beats the binarised
    one and is within 0.1 view px RMS of the truth (measured ~0.07 vs ~0.15 px)."""
    views, dots = frontal
    img = views.images[views.view_index(0, 0)]
    tree = cKDTree(truth_view_px(views, dots))
    rms = {}
    for method in ("weighted", "binary"):
        d = find_dots(img, method=method)
        assert d.attrs["dark"] is True
        assert len(d) >= 30
        dist, _ = tree.query(d[["col", "row"]].to_numpy())
        assert dist.max() < 0.4
        rms[method] = float(np.sqrt(np.mean(dist ** 2)))
    assert rms["weighted"] < rms["binary"]
    assert rms["weighted"] < 0.1
    # the default is the better method
    default = find_dots(img)
    assert default.attrs["method"] == "weighted"
    # partial dots (cut by the edge of the microlens array / image) are rejected: every
    # accepted dot is a whole dot well inside the valid area
    r_dot = 0.5 * DIAM * 0.5 / views.step_mm  # image radius, view px
    assert (default.area_px > 0.5 * np.pi * r_dot ** 2).all()


def test_centroids_beside_a_dark_surround(rig):
    """A card that ends inside the view with black around it: the flattened background
    has a gradient near the card edge; the weighted centroid with the local (ring-plane)
    card level stays accurate (measured ~0.15 px RMS vs ~0.32 binarised, ~0.36 with the
    global level)."""
    views, dots = card_views(rig, -3.0, extent=(4.1, 2.5), offset=(0.35, -0.25), seed=3)
    img = views.images[views.view_index(0, 0)]
    tree = cKDTree(truth_view_px(views, dots))
    rms = {}
    for key, kw in {"weighted": {}, "binary": {"method": "binary"},
                    "global": {"local_level": False}}.items():
        d = find_dots(img, **kw)
        assert len(d) == 15  # the 5 x 3 printed dots
        rms[key] = float(np.sqrt(np.mean(tree.query(d[["col", "row"]].to_numpy())[0] ** 2)))
    assert rms["weighted"] < 0.2
    assert rms["weighted"] < 0.7 * min(rms["binary"], rms["global"])


def _check_association(cam, views, dots, result_df, xy_col=("col", "row")):
    tree = cKDTree(truth_view_px(views, dots))
    dist, k = tree.query(result_df[list(xy_col)].to_numpy())
    assert dist.max() < 0.5
    oi, oj = truth_origin(cam, dots)
    np.testing.assert_array_equal(result_df.i.to_numpy(), dots.i.to_numpy()[k] - oi)
    np.testing.assert_array_equal(result_df.j.to_numpy(), dots.j.to_numpy()[k] - oj)


@pytest.mark.parametrize("case", ["frontal", "tilted", "cut"])
def test_grid_association_matches_truth(rig, frontal, case):
    """(i, j) of each centre-view dot equals the truth index minus the truth origin (the
    dot nearest the sensor centre): frontal, tilted 10 deg (foreshortened) and a card
    whose printed area ends inside the view (dots missing at the edges)."""
    cam = rig[0]
    if case == "frontal":
        views, dots = frontal
    elif case == "tilted":
        views, dots = card_views(rig, 2.0, tilt=(4.0, 10.0), seed=2)
    else:
        views, dots = card_views(rig, -3.0, extent=(4.1, 2.5), offset=(0.35, -0.25), seed=3,
                                 background=1.0)
    d = find_dots(views.images[views.view_index(0, 0)])
    w, h = cam.sensor.width_px, cam.sensor.height_px
    centre = ((w - 1) / 2 - views.x0_px) / views.step_px, ((h - 1) / 2 - views.y0_px) / \
        views.step_px
    g = associate_grid(d[["col", "row"]].to_numpy(), image_centre_xy=centre)
    assert len(g) == len(d)  # every detected dot was indexed
    g = g.rename(columns={"x": "col", "y": "row"})
    _check_association(cam, views, dots, g)
    if case == "cut":
        assert g.i.nunique() == 5 and g.j.nunique() == 3  # i in -2..2, j in -1..1


def test_associate_grid_synthetic_perspective_rotation_missing():
    """A 25 x 19 grid under a homography (keystone: the spacing varies by ~20 % across
    the grid), rotated 20 deg, with 15 % of the dots removed and 0.1 px jitter: indices
    recovered relative to the dot nearest the centre, i along +x, j along +y."""
    rng = np.random.default_rng(4)
    ii, jj = np.meshgrid(np.arange(-12, 13), np.arange(-9, 10))
    ii, jj = ii.ravel(), jj.ravel()
    th = np.radians(20.0)
    rot = np.array([[np.cos(th), -np.sin(th)], [np.sin(th), np.cos(th)]])
    p = np.column_stack([ii, jj]) * 12.0 @ rot.T
    hom = np.array([[1.0, 0.02, 0.0], [0.0, 1.0, 0.0], [6e-4, 3e-4, 1.0]])
    q = np.column_stack([p, np.ones(len(p))]) @ hom.T
    xy = q[:, :2] / q[:, 2:] + (400.0, 300.0) + rng.normal(0, 0.1, (len(p), 2))
    keep = rng.random(len(xy)) > 0.15
    keep[(ii == 0) & (jj == 0)] = keep[(ii == 3) & (jj == -2)] = True
    xy, ii, jj = xy[keep], ii[keep], jj[keep]
    g = associate_grid(xy, image_centre_xy=(400.0, 300.0))
    assert len(g) >= 0.97 * len(xy)
    np.testing.assert_array_equal(g.i.to_numpy(), ii[g.dot_index.to_numpy()])
    np.testing.assert_array_equal(g.j.to_numpy(), jj[g.dot_index.to_numpy()])
    # an explicit origin re-bases the indices
    k = int(np.flatnonzero((ii == 3) & (jj == -2))[0])
    g2 = associate_grid(xy, origin_xy=tuple(xy[k] + 1.0), image_centre_xy=(400.0, 300.0))
    np.testing.assert_array_equal(g2.i.to_numpy(), ii[g2.dot_index.to_numpy()] - 3)
    np.testing.assert_array_equal(g2.j.to_numpy(), jj[g2.dot_index.to_numpy()] + 2)


@pytest.mark.parametrize("z, dark", [(5.0, True), (-8.0, False)])
def test_detect_target_all_views_same_physical_dot(rig, z, dark):
    """Every (view, i, j) is the same physical dot: its (s, t) lies near the thin-lens
    prediction ThinLens.object_to_lightfield of the truth dot through the view's (u, v)
    (asserted: max within half a spacing, in fact < 0.15 spacing; RMS < 0.05 spacing).
    Bright-dot polarity is detected; vignetted edge views are skipped, not failed."""
    cam = rig[0]
    views, dots = card_views(rig, z, dark=dark, seed=5)
    out = detect_target(views, spacing_mm=SPACING, z_mm=z)
    assert out.attrs["dark"] is dark
    assert out.view.nunique() >= 0.8 * views.n_views
    inner = np.flatnonzero(np.hypot(*views.offsets_px.T) <= 3.5)
    assert set(inner) <= set(out.view)
    assert not out.duplicated(["view", "i", "j"]).any()
    c = views.view_index(0, 0)
    _check_association(cam, views, dots, out[out.view == c])
    oi, oj = truth_origin(cam, dots)
    t = dots.set_index(["i", "j"]).loc[list(zip(out.i + oi, out.j + oj, strict=True))]
    s_p, t_p = cam.optics.object_to_lightfield(t.x_cam_mm.to_numpy(), t.y_cam_mm.to_numpy(),
                                               t.z_cam_mm.to_numpy(), out.u_mm.to_numpy(),
                                               out.v_mm.to_numpy())
    err = np.hypot(out.s_mm.to_numpy() - s_p, out.t_mm.to_numpy() - t_p)
    spacing_st = SPACING * -cam.optics.M
    assert err.max() < 0.5 * spacing_st
    assert err.max() < 0.15 * spacing_st
    assert np.sqrt(np.mean(err ** 2)) < 0.05 * spacing_st
    np.testing.assert_allclose(out.X_mm, out.i * SPACING)
    np.testing.assert_allclose(out.Y_mm, out.j * SPACING)
    assert (out.Z_mm == z).all()
    # dots move across views as the thin lens says: ds/du = 1 - 1/alpha per dot
    a = float(cam.optics.alpha_from_z(z))
    slopes = [np.polyfit(grp.u_mm, grp.s_mm, 1)[0] for _, grp in out.groupby(["i", "j"])
              if len(grp) > 20]
    assert np.median(slopes) == pytest.approx(1 - 1 / a, rel=0.15)


def test_detect_target_skips_views_off_the_mla(rig):
    """An outer view with (almost) no valid pixels -- on a 800 x 600 rig with the MLA
    turned by 2 deg the (+-2, +-5) px views of the 11 px aperture keep 3 valid pixels
    after white normalisation -- is skipped, not an error for the whole card (it was:
    "dot image has fewer than 16 valid pixels")."""
    views, _ = card_views(rig, 5.0, seed=5)
    outer = int(np.argmax(np.hypot(*views.offsets_px.T)))
    views.images[outer] = np.nan
    views.images[outer, 10, 10:13] = 1.0
    out = detect_target(views, spacing_mm=SPACING, z_mm=5.0)
    assert outer not in set(out.view)
    assert out.view.nunique() >= 0.8 * views.n_views


def test_detect_target_errors_name_the_view(rig):
    views, _ = card_views(rig, 0.0, extent=(1.2, 1.2), seed=6)  # a 1 x 1 "grid"
    with pytest.raises(PlenoptrackError, match=r"view \d+ \(offset 0, 0 px\)"):
        detect_target(views, spacing_mm=SPACING, z_mm=0.0)
    with pytest.raises(PlenoptrackError, match="spacing"):
        detect_target(views, spacing_mm=-1.0, z_mm=0.0)
    with pytest.raises(PlenoptrackError, match="method"):
        find_dots(np.zeros((20, 20)), method="nope")
    with pytest.raises(PlenoptrackError, match="at least 4"):
        associate_grid(np.zeros((2, 2)))


def test_region_boxes_match_scipy_ndimage(frontal):
    """The boxes, areas and mask flags of the labelled regions from one sort of their
    pixels are those of ``scipy.ndimage.find_objects``, ``numpy.bincount`` and
    ``scipy.ndimage.maximum``."""
    from scipy import ndimage

    from plenoptrack._shared.regions import label
    from plenoptrack.calibration.targets import region_boxes

    views, _ = frontal
    img = -views.images[views.view_index(0.0, 0.0)].astype(np.float64)
    img[:40, :25] = np.nan  # an invalid corner
    valid = np.isfinite(img)
    lab, n = label(np.where(valid, img, np.nan)[None], [np.nanpercentile(img, 85)])
    lab = lab[0]
    mask = ~valid | (np.arange(img.shape[1])[None, :] % 7 == 0)
    bbox, area, hit = region_boxes(lab, n, mask)
    assert n > 30
    want = np.array([(o[0].start, o[1].start, o[0].stop, o[1].stop)
                     for o in ndimage.find_objects(lab)])
    np.testing.assert_array_equal(bbox, want)
    np.testing.assert_array_equal(area, np.bincount(lab.ravel(), minlength=n + 1)[1:])
    np.testing.assert_array_equal(hit, ndimage.maximum(mask, lab, np.arange(1, n + 1))
                                  .astype(bool))


def test_weighted_centroid_kernel_flags_the_partial_dots_as_a_dilation_does(rig):
    """The compiled weighted-centroid kernel flags a dot partial when a pixel within
    grow_px + 1 cityblock steps is invalid or beyond the frame: the regions that the
    invalid pixels and the frame dilated by scipy.ndimage.binary_dilation touch. An outer
    view (NaN beyond the microlens array) and invalid blocks put many dots at the edge."""
    from plenoptrack._shared.regions import label
    from plenoptrack._shared.threshold import otsu
    from plenoptrack.calibration._targets_kernels import weighted_centroids
    from plenoptrack.calibration.targets import flatten_background, partial_mask, region_boxes

    views, _ = card_views(rig, 3.0, seed=8)
    frac = np.isfinite(views.images).mean(axis=(1, 2))
    edge = int(np.argmin(np.where(frac > 0.5, frac, 2.0)))  # the most cut of the usable
    assert frac[edge] < 0.95
    for m in (views.view_index(0.0, 0.0), edge):
        img = views.images[m].astype(np.float64)
        img[60:90, 100:160] = np.nan
        flat = flatten_background(img, 61)
        valid = np.isfinite(flat)
        sig = -flat
        lab, n = label(sig[None], [otsu(sig[valid])])
        lab = lab[0]
        bbox, area, _ = region_boxes(lab, n)
        which = np.flatnonzero(area >= 4).astype(np.int64)
        for g in (0, 2, 3):
            want = region_boxes(lab, n, partial_mask(valid, g))[2][which]
            got = weighted_centroids(np.where(valid, sig, np.nan), lab.astype(np.int64),
                                     bbox, which, g, True, 0.0)[:, 4] > 0
            assert 0 < want.sum() < len(want)
            np.testing.assert_array_equal(got, want)


def _weighted_centroid_by_numpy(sig, lab, box, label_no, g, card_level):
    """One region's weighted centroid by SciPy and NumPy: its cityblock distance
    transform (``distance_transform_cdt``), the ring's plane by ``numpy.linalg.lstsq``."""
    from scipy import ndimage

    rows, cols = sig.shape
    r0, c0 = max(box[0] - g - 4, 0), max(box[1] - g - 4, 0)
    r1, c1 = min(box[2] + g + 4, rows), min(box[3] + g + 4, cols)
    s, lb = sig[r0:r1, c0:c1], lab[r0:r1, c0:c1]
    d = ndimage.distance_transform_cdt(lb != label_no, metric="taxicab")
    rr, cc = np.mgrid[r0:r1, c0:c1]
    ring = (d > g + 1) & (d <= g + 4) & (lb == 0) & np.isfinite(s)
    level = np.full(s.shape, card_level)
    if ring.sum() >= 8:
        a = np.column_stack([np.ones(ring.sum()), rr[ring], cc[ring]])
        if abs(np.linalg.det(a.T @ a)) > 1e-9 * float(ring.sum()) ** 3:
            k = np.linalg.lstsq(a, s[ring], rcond=None)[0]
            level = k[0] + k[1] * rr + k[2] * cc
    grown = (d <= g) & ((lb == 0) | (lb == label_no)) & np.isfinite(s)
    wt = np.where(grown, s - level, 0.0)
    wt[wt < 0] = 0.0
    tot = wt.sum()
    return (wt * rr).sum() / tot, (wt * cc).sum() / tot, wt.max(), tot


def test_weighted_centroid_kernel_matches_numpy_and_scipy(frontal):
    """The compiled weighted centroids (cityblock growth, local plane of the card level
    solved by cofactors) against the same definition by SciPy's distance transform and
    NumPy's least squares, on every region of a view."""
    from plenoptrack._shared.regions import label
    from plenoptrack._shared.threshold import otsu
    from plenoptrack.calibration._targets_kernels import weighted_centroids
    from plenoptrack.calibration.targets import flatten_background, region_boxes

    views, _ = frontal
    img = views.images[views.view_index(0.0, 0.0)].astype(np.float64)
    flat = flatten_background(img, 61)
    valid = np.isfinite(flat)
    sig = np.where(valid, -flat, np.nan)
    lab, n = label(sig[None], [otsu(sig[valid])])
    lab = lab[0].astype(np.int64)
    bbox, area, _ = region_boxes(lab, n)
    which = np.flatnonzero(area >= 4).astype(np.int64)
    got = weighted_centroids(sig, lab, bbox, which, 2, True, 0.0)
    assert len(which) > 30
    for k, m in enumerate(which):
        want = _weighted_centroid_by_numpy(sig, lab, bbox[m], m + 1, 2, 0.0)
        np.testing.assert_allclose(got[k, :4], want, rtol=1e-9, atol=1e-9)
