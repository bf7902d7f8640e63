"""Particle images per view (Hall (2019) Table 12) against simulator ground truth.

Rig: the optics of Hall (2019) (M = -0.5, f = 105 mm, f/4, hexagonal 77 um MLA) on an 800
x 600 sensor, undistorted; backlit spheres 0.5-1 mm. Ground truth of a particle image: the
sphere centre projected through the view's aperture point with
``ThinLens.object_to_lightfield``. The aperture point of a view is its *effective* one: a
decoded sample integrates the pixel (box) and the bilinear sampling (tent) over the
aperture, and for the outer views that footprint is cut by the aperture edge, which moves
its centroid inwards by up to 2 mm (``views.uv_mm`` is the nominal pixel centre). With the
nominal points the "errors" of the outer views grow with |z| (0.3 px at z = 10 mm),
whatever the estimator.
"""

from __future__ import annotations

import numpy as np
import pandas as pd
import pytest
from scipy import ndimage
from scipy.spatial import cKDTree

from plenoptrack.camera import ThinLens
from plenoptrack.errors import PlenoptrackError
from plenoptrack.lightfield import Views, decode, perspective_views
from plenoptrack.locate.segment import COLUMNS, find_particle_images, label_views, region_moments
from plenoptrack.simulate import SphereField, render
from plenoptrack.simulate.geometry import Rig


def effective_uv(views, camera) -> np.ndarray:
    """Centroid of each view's aperture footprint (box x tent kernel, cut by the aperture
    disc), mm, (n_views, 2)."""
    R = Rig.from_camera(camera).micro_image_radius_px
    x = np.linspace(-1.5, 1.5, 301)
    k = np.convolve((np.abs(x) <= 0.5).astype(float), np.clip(1 - np.abs(x), 0, None), "same")
    out = []
    for du, dv in views.offsets_px:
        U, V = np.meshgrid(du + x, dv + x)
        w = np.outer(k, k) * (U ** 2 + V ** 2 <= R ** 2)
        tot = w.sum()
        out.append((np.sum(w * U) / tot, np.sum(w * V) / tot) if tot > 0 else (du, dv))
    return -np.asarray(out) * camera.uv_per_pixel_mm


def truth_pixels(views, camera, spheres, m, uv):
    """(row, col) of every sphere centre in view m."""
    tl = ThinLens(camera.main_lens.focal_length_mm, camera.main_lens.magnification)
    s, t = tl.object_to_lightfield(spheres.x_cam_mm.to_numpy(), spheres.y_cam_mm.to_numpy(),
                                   spheres.z_cam_mm.to_numpy(), uv[m, 0], uv[m, 1])
    return np.column_stack(views.pixel_of_st(s, t))


@pytest.fixture(scope="module")
def rig(ideal_rig_800x600):
    return ideal_rig_800x600


def scene_views(rig, table, *, backlit=True, seed=1):
    cam, g, white = rig
    r = render(cam, SphereField(table, backlit=backlit), rays_per_pixel=16, noise=True,
               seed=seed)
    return perspective_views(decode(r.image, g, white=white)), r.truth["spheres"]


def grid_spheres(seed, zmax=15.0):
    """9 spheres on a 3 x 3 lateral grid 2.4 / 2.2 mm apart (their images never touch),
    random depths |z| <= zmax and diameters 0.5-1 mm."""
    rng = np.random.default_rng(seed)
    x, y = np.meshgrid([-2.4, 0.0, 2.4], [-2.2, 0.0, 2.2])
    n = x.size
    return pd.DataFrame({"x_mm": x.ravel() + rng.uniform(-0.2, 0.2, n),
                         "y_mm": y.ravel() + rng.uniform(-0.2, 0.2, n),
                         "z_mm": rng.uniform(-zmax, zmax, n),
                         "diameter_mm": rng.uniform(0.5, 1.0, n)})


@pytest.fixture(scope="module")
def isolated(rig):
    """9 well separated spheres, |z| <= 15 mm."""
    return scene_views(rig, grid_spheres(3), seed=3)


def centroid_errors(views, cam, truth, df):
    uv = effective_uv(views, cam)
    # the library's effective aperture points (lightfield.decode.effective_offsets) agree
    # with this independent computation
    np.testing.assert_allclose(views.uv_mm, uv, atol=5e-3)
    err = []
    for m in range(views.n_views):
        d = df[df.view == m]
        if not len(d):
            continue
        tree = cKDTree(truth_pixels(views, cam, truth, m, uv))
        dist, _ = tree.query(d[["row", "col"]].to_numpy())
        err.append(dist)
    return np.concatenate(err)


def test_centroids_vs_truth(rig, isolated):
    """Weighted centroids (the default) beat the binarised ones (Hall (2019)) against the
    thin-lens truth; measured RMS 0.104 vs 0.155 view px (0.0385 mm per view px on the
    microlens plane: 4.0 vs 6.0 um)."""
    cam = rig[0]
    views, truth = isolated
    rms = {}
    for method in ("weighted", "binary"):
        df = find_particle_images(views, centroid=method)
        assert df.attrs["dark"] is True
        e = centroid_errors(views, cam, truth, df)
        # every detection is one of the spheres (no ghosts, no merged images)
        assert e.max() < 0.6
        # most spheres are seen in most views
        assert len(e) > 0.6 * len(truth) * views.n_views
        rms[method] = float(np.sqrt(np.mean(e ** 2)))
    assert rms["weighted"] < 0.8 * rms["binary"]
    assert rms["weighted"] < 0.13
    assert rms["binary"] < 0.2
    assert find_particle_images(views).attrs["centroid"] == "weighted"
    # the binarised centroid is carried along in the default table
    dfw = find_particle_images(views)
    dfb = find_particle_images(views, centroid="binary", grow_px=1)
    common = dfw.merge(dfb, on=["view", "bbox_r0", "bbox_c0"], suffixes=("", "_b"))
    assert np.allclose(common.row_binary, common.row_b)


def test_table_columns_and_units(rig, isolated):
    """Columns, (u, v) of the views, (s, t) from the view pixel, sizes in object mm."""
    cam = rig[0]
    views, truth = isolated
    df = find_particle_images(views)
    assert list(df.columns) == COLUMNS
    assert np.allclose(df[["u_mm", "v_mm"]].to_numpy(), views.uv_mm[df.view])
    s, t = views.st_of_pixel(df.row.to_numpy(), df.col.to_numpy())
    assert np.allclose(df.s_mm, s) and np.allclose(df.t_mm, t)
    mm_px = views.step_mm / abs(cam.main_lens.magnification)
    assert np.allclose(df.area_mm2, df.area_px * mm_px ** 2)
    # radius ~ the sphere radius (at z near 0 the magnification is nominal)
    tree = cKDTree(truth_pixels(views, cam, truth, views.view_index(0, 0),
                                effective_uv(views, cam)))
    centre = df[df.view == views.view_index(0, 0)]
    _, k = tree.query(centre[["row", "col"]].to_numpy())
    near = np.abs(truth.z_cam_mm.to_numpy()[k]) < 5
    ratio = centre.radius_mm.to_numpy()[near] / (0.5 * truth.diameter_mm.to_numpy()[k][near])
    assert np.all(np.abs(ratio - 1) < 0.2)
    assert (df.eccentricity <= 0.8).all() and df.eccentricity.median() < 0.4
    assert (df.bbox_r1 > df.bbox_r0).all() and (df.bbox_c1 > df.bbox_c0).all()
    assert ((df.row >= df.bbox_r0) & (df.row < df.bbox_r1)).all()


def test_bright_particles_polarity(rig):
    """Bright spheres on black are found as bright (polarity auto-detected)."""
    views, truth = scene_views(rig, grid_spheres(5, zmax=5.0), backlit=False, seed=5)
    df = find_particle_images(views)
    assert df.attrs["dark"] is False
    e = centroid_errors(views, rig[0], truth, df)
    assert e.max() < 0.8 and len(e) > 0.6 * len(truth) * views.n_views


def test_empty_scene(rig):
    """Only noise: an empty table with the columns, not an error (the noise floors)."""
    views, _ = scene_views(rig, pd.DataFrame({"x_mm": [], "y_mm": [], "z_mm": [],
                                              "diameter_mm": []}), seed=7)
    df = find_particle_images(views)
    assert len(df) == 0 and list(df.columns) == COLUMNS


def test_noiseless_empty_frame(rig):
    """A frame with no particles and no photon noise (the noise-free white image divided
    by itself: views constant up to float rounding, noise estimate 0): no particle
    images, rather than thousands cut from the rounding errors."""
    cam, g, white = rig
    for gain in (0.98, 1.0):
        views = perspective_views(decode(gain * white, g, white=white))
        assert len(find_particle_images(views)) == 0


def synthetic_views(rig, image):
    """A Views object of 3 identical copies of ``image`` (view pixel = grid step)."""
    cam, g, _ = rig
    imgs = np.repeat(image[None].astype(np.float32), 3, axis=0)
    return Views(images=imgs, offsets_px=np.array([[0.0, 0.0], [1.0, 0.0], [0.0, 1.0]]),
                 x0_px=0.0, y0_px=0.0, step_px=7.0, grid=g, camera=cam)


def disc_image(shape, objs):
    """Dark ellipses (row, col, semi-axis a along cols, b along rows) on 1.0."""
    rr, cc = np.mgrid[: shape[0], : shape[1]]
    img = np.ones(shape)
    for r, c, a, b in objs:
        img[((cc - c) / a) ** 2 + ((rr - r) / b) ** 2 <= 1.0] = 0.0
    return img + np.random.default_rng(0).normal(0, 0.01, shape)


def test_limits_and_partial_images(rig):
    """Radius and eccentricity limits and the partial-image test reject what they
    should."""
    objs = [(30, 30, 4, 4),     # round, r = 4 px
            (30, 80, 2, 2),     # small, r = 2 px
            (30, 130, 8, 2.5),  # elongated: eccentricity 0.95
            (90, 30, 10, 10),   # large, r = 10 px
            (90, 80, 4, 4),     # round, beside the NaN patch but not touching
            (1, 130, 4, 4),     # cut by the top border
            (90, 140, 4, 4)]    # cut by the NaN patch
    img = disc_image((120, 170), objs)
    img[80:100, 143:170] = np.nan
    img[80:100, 88] = np.nan  # one px from the r=4 disc at col 80 (edge at col 84)
    views = synthetic_views(rig, img)
    mm_px = 0.1
    df = find_particle_images(views, mm_per_px=mm_px, threshold_window_px=61)
    got = {(round(r), round(c)) for r, c in df[df.view == 0][["row", "col"]].to_numpy()}
    assert got == {(30, 30), (30, 80), (90, 30), (90, 80)}
    ecc = df[(df.view == 0) & (df.col.round() == 130)]
    assert ecc.empty
    # radius limits in object mm: 0.3 - 0.6 mm keeps only the r = 4 px discs
    df = find_particle_images(views, mm_per_px=mm_px, radii_mm=(0.3, 0.6),
                              threshold_window_px=61)
    assert {(round(r), round(c)) for r, c in df[df.view == 0][["row", "col"]].to_numpy()} \
        == {(30, 30), (90, 80)}
    # the eccentricity limit widened: the ellipse comes back with its eccentricity
    df = find_particle_images(views, mm_per_px=mm_px, eccentricity=(0.0, 1.0),
                              threshold_window_px=61)
    e = df[(df.view == 0) & (df.col.round() == 130) & (df.row.round() == 30)]
    assert len(e) == 1
    assert e.eccentricity.iloc[0] == pytest.approx(np.sqrt(1 - (2.5 / 8) ** 2), abs=0.03)
    assert abs(e.orientation_deg.iloc[0]) < 2  # major axis along +x (columns)
    with pytest.raises(PlenoptrackError):
        find_particle_images(views, mm_per_px=mm_px, centroid="gauss")
    with pytest.raises(PlenoptrackError):
        find_particle_images(views, mm_per_px=mm_px, radii_mm=(2, 1))


def test_region_kernels_match_scipy_skimage():
    """Labels = scipy.ndimage.label (per-view 8-connectivity); moments-derived area,
    centroid, eccentricity and orientation = skimage regionprops."""
    from skimage.measure import regionprops

    rng = np.random.default_rng(2)
    sig = ndimage.gaussian_filter(rng.normal(size=(3, 60, 80)), (0, 2, 2)).astype(np.float32)
    sig[1, :10] = np.nan
    thr = np.array([0.1, 0.15, 0.2])
    lab, n = label_views(sig, thr)
    st = np.zeros((3, 3, 3), bool)
    st[1] = True
    ref, n_ref = ndimage.label(sig > thr[:, None, None].astype(np.float32), structure=st)
    assert n == n_ref and np.array_equal(lab, ref)
    p = region_moments(lab, n)
    for rp in regionprops(lab[2]):
        i = rp.label - 1
        assert p.view[i] == 2 and p.area_px[i] == rp.area
        assert np.allclose([p.row_binary[i], p.col_binary[i]], rp.centroid)
        assert p.eccentricity[i] == pytest.approx(rp.eccentricity, abs=1e-5)
        if rp.area > 3 and rp.eccentricity > 0.2:
            # skimage: angle between the row axis and the major axis, counter-clockwise
            # in (row, col); ours: from +col towards +row
            ours = np.radians(p.orientation_deg[i])
            ref_vec = (np.cos(rp.orientation), np.sin(rp.orientation))  # (row, col)
            assert abs(abs(np.sin(ours) * ref_vec[0] + np.cos(ours) * ref_vec[1]) - 1) < 1e-6


def test_otsu_matches_skimage(isolated):
    from skimage.filters import threshold_otsu

    from plenoptrack.locate.segment import _otsu_per_view, flatten_views

    views, _ = isolated
    sig = -flatten_views(views.images, 100)
    thr = _otsu_per_view(sig)
    for m in (0, views.view_index(0, 0)):
        vals = sig[m][np.isfinite(sig[m])]
        assert thr[m] == pytest.approx(float(threshold_otsu(vals)), rel=1e-4, abs=1e-6)


def test_flatten_nan_aware():
    """Outside-MLA pixels do not bias the window mean."""
    from plenoptrack.locate.segment import flatten_views

    img = np.full((1, 40, 50), 2.0, dtype=np.float32)
    img[0, :, :10] = np.nan
    out = flatten_views(img, 15)
    assert np.all(np.isnan(out[0, :, :10]))
    assert np.allclose(out[0, :, 10:], 0.0, atol=1e-6)


def test_split_merged_touching_images(rig):
    """Two touching discs form one region; split_merged=True (the default) cuts it at
    the neck into two images with their own centroids near the disc centres; single discs
    and an ellipse (eccentricity 0.95) are not cut; False is the behaviour of Hall (2019)
    (one region, here rejected by the eccentricity limit, or one centroid between the
    two)."""
    objs = [(30, 30, 5, 5), (30, 38.5, 5, 5),      # pair, centres 8.5 px apart (r = 5)
            (80, 40, 4, 4), (86, 46, 4.5, 4.5),    # unequal diagonal pair, 8.5 px apart
            (30, 110, 5, 5),                        # single disc
            (80, 110, 8, 2.5)]                      # ellipse
    img = disc_image((120, 150), objs)
    views = synthetic_views(rig, img)
    kw = {"mm_per_px": 0.1, "threshold_window_px": 61}
    df = find_particle_images(views, eccentricity=(0.0, 1.0), split_merged=True, **kw)
    got = df[df.view == 0][["row", "col"]].to_numpy()
    truth = np.array([o[:2] for o in objs], dtype=float)
    d, k = cKDTree(truth).query(got)
    assert sorted(k) == list(range(len(objs)))  # one image per object, no extra pieces
    assert d.max() < 0.8  # the cut leaves each piece's centroid near its disc centre
    # the pieces are round enough to pass the default eccentricity limit
    df = find_particle_images(views, **kw)
    assert len(df[df.view == 0]) == 5 and list(df.view) == sorted(df.view)
    # Hall (2019): each pair is one region (centroid between the discs or rejected)
    off = find_particle_images(views, eccentricity=(0.0, 1.0), split_merged=False, **kw)
    got = off[off.view == 0][["row", "col"]].to_numpy()
    assert len(got) == 4
    d, _ = cKDTree(truth).query(got)
    assert np.sum(d > 2) == 2


def test_polarity_guess_ignores_the_border_of_the_light():
    """A sparse frame: a few dark discs, and along the border of the light a rim of
    deviations whose skewness is positive and that outnumber the discs' pixels (as
    flattening leaves them on a 29 MP hexagonal frame of 40 spheres). The skewness of
    all pixels says "bright"; the guess, from the inner pixels only, says dark, and
    bright for the negated frame."""
    from plenoptrack.locate.segment import POLARITY_MARGIN_PX, guess_dark

    rng = np.random.default_rng(3)
    sig = rng.normal(0.0, 0.01, (9, 120, 160)).astype(np.float32)
    sig[:, :, :20] = np.nan  # no light on the left of every view
    rim = (slice(None), slice(None), slice(20, 20 + POLARITY_MARGIN_PX))
    sig[rim] += rng.choice([0.6, -0.1], size=sig[rim].shape, p=[0.3, 0.7])
    rr, cc = np.mgrid[0:120, 0:160]
    for r0, c0 in [(40, 80), (90, 120)]:
        sig[:, (rr - r0) ** 2 + (cc - c0) ** 2 <= 9] -= 0.5
    v = sig[np.isfinite(sig)].astype(float)
    assert np.mean((v - v.mean()) ** 3) > 0  # all pixels: "bright"
    assert guess_dark(sig) is True
    assert guess_dark(-sig) is False
    uv = np.column_stack([np.arange(9) - 4.0, np.zeros(9)])
    assert guess_dark(sig, uv) is True
