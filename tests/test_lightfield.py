"""Light-field decoding, perspective views, refocusing and focal stacks.

Ground truth comes from raw images built analytically (a known value at every pixel
offset of every lens; light fields of a point whose (s, t) follows the thin lens) and,
when available, from the simulator.
"""

from __future__ import annotations

import json
import subprocess
import sys
from dataclasses import replace

import numpy as np
import pandas as pd
import pytest
import tifffile

from plenoptrack.errors import PlenoptrackError
from plenoptrack.lightfield import (
    PixelShiftSampler,
    Resampler,
    ThinLensSampler,
    alpha_from_shift,
    aperture_weights,
    decode,
    decode_views,
    focal_stack,
    perspective_views,
    refocus,
    refocus_plane,
    sample_image,
    shift_from_alpha,
    shift_k,
    view_offsets,
)
from plenoptrack.lightfield.decode import effective_offsets
from plenoptrack.mla import MicrolensGrid
from plenoptrack.simulate import ideal_grid, small_camera

# ----------------------------------------------------------------------------- helpers


def lattice_grid(cam, *, second_angle_deg=None, origin_shift_px=(0.0, 0.0)):
    """The camera's ideal micro-image lattice as a MicrolensGrid (no calibration)."""
    h, w = cam.sensor.height_px, cam.sensor.width_px
    p = cam.sensor.pixel_pitch_mm
    sc = cam.micro_image_scale
    pitch = cam.microlens_array.pitch_mm * sc / p
    r = np.radians(cam.microlens_array.rotation_deg)
    ang = np.radians(second_angle_deg) if second_angle_deg is not None else (
        np.pi / 3 if cam.microlens_array.layout == "hexagonal" else np.pi / 2)
    basis = pitch * np.array([[np.cos(r), np.sin(r)], [np.cos(r + ang), np.sin(r + ang)]])
    origin = np.array([(w - 1) / 2, (h - 1) / 2]) + np.asarray(origin_shift_px)
    n = int(np.hypot(w, h) / pitch) + 2
    ii, jj = np.meshgrid(np.arange(-n, n + 1), np.arange(-n, n + 1))
    ij = np.stack([ii.ravel(), jj.ravel()], 1)
    c = origin + ij @ basis
    m = pitch / 2
    keep = (c[:, 0] >= m) & (c[:, 0] <= w - 1 - m) & (c[:, 1] >= m) & (c[:, 1] <= h - 1 - m)
    return MicrolensGrid(layout=cam.microlens_array.layout, image_shape=(h, w),
                         origin_px=origin, basis_px=basis, indices=ij[keep],
                         measured_px=c[keep], brightness=np.ones(int(keep.sum())), camera=cam)


def disc_pixels(grid, radius_px):
    """Integer pixels within ``radius_px`` of each centre: (lens, x, y, dx, dy) arrays."""
    c = grid.centres_px
    r = int(np.ceil(radius_px))
    oy, ox = np.mgrid[-r:r + 1, -r:r + 1]
    base = np.round(c).astype(int)
    x = base[:, 0:1] + ox.ravel()[None]
    y = base[:, 1:2] + oy.ravel()[None]
    dx, dy = x - c[:, 0:1], y - c[:, 1:2]
    keep = dx * dx + dy * dy < radius_px ** 2
    k = np.broadcast_to(np.arange(len(c))[:, None], x.shape)
    h, w = grid.image_shape
    keep &= (x >= 0) & (x < w) & (y >= 0) & (y < h)
    return k[keep], x[keep], y[keep], dx[keep], dy[keep]


def point_lightfield_raw(grid, xyz, sigma_mm):
    """Raw frame of a point at image-aligned (x, y, z) mm: pixel at offset d of lens k
    sees u = -d * uv_per_px and holds exp(-|st_k - st(u)|^2 / 2 sigma^2) with st(u) from
    ThinLens.object_to_lightfield."""
    cam = grid.camera
    k, x, y, dx, dy = disc_pixels(grid, 0.49 * grid.pitch_px)
    u, v = -dx * cam.uv_per_pixel_mm, -dy * cam.uv_per_pixel_mm
    s_p, t_p = cam.optics.object_to_lightfield(*xyz, u, v)
    st = grid.lens_positions_mm()
    val = np.exp(-((st[k, 0] - s_p) ** 2 + (st[k, 1] - t_p) ** 2) / (2 * sigma_mm ** 2))
    raw = np.zeros(grid.image_shape, np.float32)
    raw[y, x] = val
    return raw


def centroid(img, centre_rc, half=12):
    """Intensity centroid (row, col) of ``img`` in a window around ``centre_rc``."""
    r0, c0 = (int(round(q)) for q in centre_rc)
    win = img[r0 - half:r0 + half + 1, c0 - half:c0 + half + 1]
    win = np.where(np.isfinite(win), win, 0.0)
    win = np.clip(win - 0.05 * win.max(), 0, None)
    rr, cc = np.mgrid[r0 - half:r0 + half + 1, c0 - half:c0 + half + 1]
    return (rr * win).sum() / win.sum(), (cc * win).sum() / win.sum()


@pytest.fixture(scope="module")
def cam():
    return small_camera(width_px=480, height_px=360)


@pytest.fixture(scope="module")
def grid(cam):
    return lattice_grid(cam, origin_shift_px=(0.37, -0.21))


# ----------------------------------------------------------------------------- decoding


def test_view_offsets_seed_default():
    o = view_offsets(11)
    assert o.shape == (97, 2)
    assert (np.sum(o ** 2, axis=1) < 5.5 ** 2).all()
    assert len(np.unique(o, axis=0)) == 97
    np.testing.assert_array_equal(o.mean(axis=0), [0, 0])  # symmetric
    # rows (dv) first, then columns (du)
    assert (np.diff(o[:, 1]) >= 0).all()
    np.testing.assert_array_equal(view_offsets(1), [[0, 0]])
    assert len(view_offsets(3)) == 9 and len(view_offsets(5)) == 21
    with pytest.raises(PlenoptrackError):
        view_offsets(0)


def test_decode_recovers_known_values_at_integer_offsets():
    """Integer-centred rectangular lattice: pixel (du, dv) of lens k holds code(k, du, dv)."""
    ij = np.array([(i, j) for j in range(6) for i in range(8)])
    origin = np.array([10.0, 12.0])
    basis = np.array([[14.0, 0.0], [0.0, 14.0]])
    g = MicrolensGrid(layout="rectangular", image_shape=(100, 130), origin_px=origin,
                      basis_px=basis, indices=ij, measured_px=origin + ij @ basis,
                      brightness=np.ones(len(ij)))
    raw = np.zeros(g.image_shape, np.float32)
    offs = view_offsets(11)
    c = g.centres_px.astype(int)
    code = lambda k, du, dv: k * 1000 + (dv + 7) * 20 + (du + 7)  # noqa: E731
    for k in range(g.n_lenses):
        for du, dv in offs.astype(int):
            raw[c[k, 1] + dv, c[k, 0] + du] = code(k, du, dv)
    lf = decode(raw, g)
    k = np.arange(g.n_lenses)
    for m, (du, dv) in enumerate(offs.astype(int)):
        np.testing.assert_array_equal(lf.samples[m], code(k, du, dv))
    assert lf.lattice_images()[0].shape == (97, 6, 8)
    np.testing.assert_array_equal(lf.lattice_images()[0][:, 2, 3], lf.samples[:, 2 * 8 + 3])


def test_decode_is_bilinear_about_the_model_centres(grid):
    """Fractional centres and offsets: exact on a linear ramp, equal to scipy order-1
    interpolation on a random image; NaN off the sensor."""
    h, w = grid.image_shape
    yy, xx = np.mgrid[0:h, 0:w]
    ramp = (0.75 * xx - 1.25 * yy + 1000).astype(np.float32)
    offs = np.array([[0.0, 0.0], [0.3, -1.7], [-4.25, 2.5], [3.0, 3.0]])
    lf = decode(ramp, grid, offsets_px=offs)
    pos = grid.centres_px[None] + offs[:, None]
    np.testing.assert_allclose(lf.samples, 0.75 * pos[..., 0] - 1.25 * pos[..., 1] + 1000,
                               atol=2e-3)
    from scipy.ndimage import map_coordinates

    img = np.random.default_rng(1).random((h, w)).astype(np.float32)
    got = sample_image(img, grid.centres_px, offs)
    ref = map_coordinates(img, [pos[..., 1].ravel(), pos[..., 0].ravel()], order=1)
    np.testing.assert_allclose(got.ravel(), ref, atol=1e-5)
    off = sample_image(img, np.array([[0.5, 0.5], [w - 1.0, h - 1.0]]), [[-1.0, 0.0], [0, 0]])
    assert np.isnan(off[0, 0]) and off[1, 1] == pytest.approx(img[-1, -1])


def test_white_normalisation_flat_dim_samples_invalid_dark_subtracted(grid):
    """raw = 0.4 * white + dark, recorded white = white + dark: the flat field
    (raw - dark) / (white - dark) is 0.4 where the white is lit, NaN (never inf) in the
    vignetted aperture corners and at a dead lens."""
    k, x, y, dx, dy = disc_pixels(grid, 4.67)  # seed f/4: aperture image 9.33 px across
    gain = 1.0 + 0.3 * np.sin(k * 0.7)  # lens-to-lens variation
    white = np.zeros(grid.image_shape, np.float32)
    white[y, x] = 3000.0 * gain * (1 - 0.5 * (dx ** 2 + dy ** 2) / 4.67 ** 2)
    dead = 17
    white[y[k == dead], x[k == dead]] = 0.0
    dark = np.full(grid.image_shape, 100.0, np.float32)
    raw = 0.4 * white + dark
    lf = decode(raw, grid, white=white + dark, dark=dark)
    assert lf.normalised
    s = lf.samples
    assert not np.isinf(s).any()
    assert np.isnan(s[:, dead]).all()
    good = np.isfinite(s)
    np.testing.assert_allclose(s[good], 0.4, rtol=1e-5)
    r = np.hypot(*lf.offsets_px.T)
    assert good[r <= 3.0].mean() > 0.99  # inner views lit
    assert good[r >= 5.0].mean() < 0.5  # beyond the aperture image: mostly flagged
    wsamp = sample_image(white, grid.centres_px, lf.offsets_px)
    ref = np.median(wsamp[lf.view_index(0, 0)])
    live = np.arange(grid.n_lenses) != dead
    np.testing.assert_array_equal(good[:, live], wsamp[:, live] >= 0.1 * ref)
    # without a white image: raw counts minus dark
    lf2 = decode(raw, grid, dark=dark, offsets_px=[[0, 0]])
    np.testing.assert_allclose(lf2.samples[0], 0.4 * sample_image(white, grid.centres_px,
                                                                  [[0, 0]])[0], rtol=1e-5)


@pytest.mark.parametrize("dtype", [np.uint16, np.uint8])
def test_integer_counts_decode_as_their_float_copy(grid, dtype):
    """A 16- or 8-bit frame and white image decoded as stored (as ``locate`` reads them,
    ``read_image(keep_counts=True)``) give exactly the light field of their float32
    copies, with and without a dark frame, and the frame is not copied to float."""
    k, x, y, dx, dy = disc_pixels(grid, 4.67)
    top = np.iinfo(dtype).max
    rng = np.random.default_rng(3)
    white = np.zeros(grid.image_shape, dtype)
    white[y, x] = (0.8 * top * (1 - 0.5 * (dx ** 2 + dy ** 2) / 4.67 ** 2)).astype(dtype)
    raw = (white * rng.uniform(0.2, 1.0, white.shape)).astype(dtype)
    dark = np.full(grid.image_shape, 3, dtype)
    for kw in ({}, {"dark": dark}):
        a = decode(raw, grid, white=white, **kw).samples
        b = decode(raw.astype(np.float32), grid, white=white.astype(np.float32),
                   **{q: v.astype(np.float32) for q, v in kw.items()}).samples
        np.testing.assert_array_equal(a, b)
        assert np.isfinite(a).mean() > 0.5
    # ... and sampled as stored: no float copy of the frame is made (an int32 frame is
    # converted, as any other type)
    import tracemalloc

    one = np.zeros((1, 2))
    for img, copies in ((raw, False), (raw.astype(np.int32), True)):
        sample_image(img, grid.centres_px, one)
        tracemalloc.start()
        try:
            sample_image(img, grid.centres_px, one)
            peak = tracemalloc.get_traced_memory()[1]
        finally:
            tracemalloc.stop()
        assert (peak >= 4 * img.size) == copies, (img.dtype, peak)


def test_decode_refuses_wrong_size_and_needs_camera_for_mm(grid, tmp_path):
    bad = np.zeros((grid.image_shape[0], grid.image_shape[1] + 2), np.float32)
    with pytest.raises(PlenoptrackError, match=r"frame\.tif: image is 482x360 px"):
        decode(bad, grid, raw_path=tmp_path / "frame.tif")
    with pytest.raises(PlenoptrackError, match="white.tif"):
        decode(np.zeros(grid.image_shape), grid, white=bad, white_path="white.tif")
    nocam = replace(grid, camera=None)
    lf = decode(np.ones(grid.image_shape), nocam, samples1d=3)
    assert lf.samples.shape == (9, grid.n_lenses)
    with pytest.raises(PlenoptrackError, match="no camera description"):
        _ = lf.uv_mm
    with pytest.raises(PlenoptrackError, match="no camera description"):
        _ = lf.st_mm
    with pytest.raises(PlenoptrackError, match="no camera description"):
        _ = perspective_views(lf).uv_mm
    lf2 = decode(np.ones(grid.image_shape), nocam, samples1d=3, camera=grid.camera)
    np.testing.assert_allclose(lf2.uv_mm, -lf2.offsets_px * grid.camera.uv_per_pixel_mm)
    np.testing.assert_allclose(lf2.st_mm, grid.lens_positions_mm())


# -------------------------------------------------------------------------------- views


@pytest.mark.parametrize("layout, second", [("hexagonal", 60), ("hexagonal", 120),
                                            ("rectangular", 90)])
def test_views_exact_for_linear_light_field(layout, second):
    """A light field linear in (s, t) is reproduced exactly by the lattice interpolation;
    view pixels are at s = s0 + col*step, t = t0 + row*step."""
    cam = small_camera(width_px=400, height_px=300, layout=layout, rotation_deg=0.8)
    g = lattice_grid(cam, second_angle_deg=second, origin_shift_px=(0.2, 0.4))
    yy, xx = np.mgrid[0:g.image_shape[0], 0:g.image_shape[1]]
    lf = decode((2.0 * xx + 3.0 * yy).astype(np.float32), g, samples1d=5)
    v = perspective_views(lf)
    assert v.step_px == pytest.approx(g.pitch_px / (2 if layout == "hexagonal" else 1))
    s, t = v.st_axes_mm()
    k_mm = cam.sensor.pixel_pitch_mm / cam.micro_image_scale  # mm per sensor px (s,t)
    x_px = s[None, :] / k_mm + (g.image_shape[1] - 1) / 2
    y_px = t[:, None] / k_mm + (g.image_shape[0] - 1) / 2
    for m, (du, dv) in enumerate(lf.offsets_px):
        ok = np.isfinite(v.images[m])
        expect = 2.0 * (x_px + du) + 3.0 * (y_px + dv)
        np.testing.assert_allclose(v.images[m][ok], np.broadcast_to(expect, ok.shape)[ok],
                                   atol=5e-3)
        assert ok.mean() > 0.9
    # out-of-array pixels are NaN and only those
    assert (np.isnan(v.images[0]) == ~Resampler.for_grid(g).inside).all()


@pytest.mark.parametrize("layout, second", [("hexagonal", 60), ("hexagonal", 120),
                                            ("rectangular", 90)])
def test_resampler_weights_interpolate_in_the_lattice_cell(layout, second):
    """Each view pixel's weights are those of its lattice cell (barycentric in the
    hexagonal triangle, bilinear in the rectangle): the weighted vertex indices are the
    pixel's fractional lattice coordinates, the weights are non-negative and sum to 1,
    the vertices lie in the cell; bilinear weights also reproduce i * j. A pixel is
    outside exactly where a vertex it needs has no lens."""
    cam = small_camera(width_px=300, height_px=240, layout=layout, rotation_deg=2.5)
    g = lattice_grid(cam, second_angle_deg=second, origin_shift_px=(0.3, -0.2))
    keep = np.random.default_rng(4).random(g.n_lenses) > 0.03  # a few lenses missing
    g = MicrolensGrid(layout=g.layout, image_shape=g.image_shape, origin_px=g.origin_px,
                      basis_px=g.basis_px, indices=g.indices[keep],
                      measured_px=g.measured_px[keep], brightness=g.brightness[keep],
                      camera=g.camera)
    rs = Resampler.for_grid(g, step_px=g.pitch_px / 3.1)
    rows, cols = np.divmod(np.arange(rs.idx.shape[0]), rs.shape[1])
    pts = np.stack([rs.x0_px + cols * rs.step_px, rs.y0_px + rows * rs.step_px], axis=1)
    fij = g.fractional_indices(pts)
    ok = rs.idx[:, 0] >= 0
    assert 0.5 < ok.mean() < 1.0
    vij = g.indices[rs.idx[ok]].astype(float)  # (n, K, 2) lattice indices of the vertices
    w = rs.weights[ok]
    assert (w >= 0).all()
    np.testing.assert_allclose(w.sum(axis=1), 1.0, atol=1e-12)
    np.testing.assert_allclose((w[..., None] * vij).sum(axis=1), fij[ok], atol=1e-9)
    base = np.floor(fij[ok] + 1e-9)
    used = w > 0
    assert (np.abs(vij - base[:, None, :] - 0.5)[used] <= 0.5 + 1e-9).all()
    if layout == "rectangular":
        np.testing.assert_allclose((w * vij[..., 0] * vij[..., 1]).sum(axis=1),
                                   fij[ok, 0] * fij[ok, 1], atol=1e-6)
    # outside: some corner of the pixel's cell has no lens (and every pixel whose four
    # corners are all lenses is inside)
    present = {tuple(ij) for ij in g.indices.tolist()}
    corners = np.floor(fij + 1e-9).astype(int)[:, None, :] + np.array([[0, 0], [1, 0],
                                                                       [0, 1], [1, 1]])
    full = np.array([all(tuple(c) in present for c in cell) for cell in corners.tolist()])
    assert ok[full].all()
    assert not full[~ok].any()


def test_hex_native_and_rect_resampling_consistent(grid):
    """At a view pixel that falls on a lens centre the resampled value is the native
    sample; the sparse matrix equals the fast kernel; weights sum to 1."""
    rs = Resampler.for_grid(grid, step_px=grid.pitch_px / 2)
    assert rs.idx.shape[1] == 3
    ok = rs.idx[:, 0] >= 0
    np.testing.assert_allclose(rs.weights[ok].sum(axis=1), 1.0, atol=1e-12)
    assert (rs.weights >= -1e-12).all()
    raw = np.random.default_rng(2).random(grid.image_shape).astype(np.float32)
    lf = decode(raw, grid, samples1d=5)
    v = perspective_views(lf, resampler=rs)
    dense = (rs.matrix @ lf.samples.T.astype(np.float64)).T.reshape(v.images.shape)
    np.testing.assert_allclose(v.images[np.isfinite(v.images)],
                               dense[np.isfinite(v.images)], atol=1e-5)
    # view pixel nearest each lens; lenses exactly on the square grid match exactly
    rc = np.stack(v.pixel_of_st(*lf.st_mm.T), axis=1)
    on = np.abs(rc - np.round(rc)).max(axis=1) < 1e-6
    assert on.sum() > 20  # the top lens row lies on the grid (it starts at the top lens)
    r, c = np.round(rc[on]).astype(int).T
    np.testing.assert_allclose(v.images[:, r, c], lf.samples[:, on], atol=1e-5)


# ---------------------------------------------------------------------- refocusing


def test_point_moves_with_uv_as_thin_lens_and_refocuses_sharp(cam):
    """A point at depth z: its image in each view sits at the (s, t) of
    ThinLens.object_to_lightfield, and refocusing at alpha_from_z(z) gathers it into a
    peak at (x, y) * (alpha (1 - M) - 1) that is sharper than at neighbouring alphas."""
    g = lattice_grid(cam, origin_shift_px=(0.3, 0.1))
    optics = cam.optics
    xyz = (0.12, -0.08, -10.0)  # mm, image-aligned, 10 mm towards the camera
    sigma = 0.11  # mm on the microlens plane (~1.4 lens pitches)
    raw = point_lightfield_raw(g, xyz, sigma)
    lf = decode(raw, g)
    v = perspective_views(lf)
    uv = v.uv_mm
    s_p, t_p = optics.object_to_lightfield(*xyz, uv[:, 0], uv[:, 1])
    rows, cols = v.pixel_of_st(s_p, t_p)
    inner = np.flatnonzero(np.hypot(*v.offsets_px.T) <= 4)
    err = []
    for m in inner:
        rr, cc = centroid(v.images[m], (rows[m], cols[m]))
        err.append(np.hypot(rr - rows[m], cc - cols[m]) * v.step_mm)
    span = np.ptp(s_p[inner])
    assert span > 4 * cam.microlens_array.pitch_mm  # the point really moves across views
    assert max(err) < 0.1 * cam.microlens_array.pitch_mm
    # refocusing
    a0 = float(optics.alpha_from_z(xyz[2]))
    den = a0 * (1 - optics.M) - 1
    r_pred, c_pred = v.pixel_of_st(xyz[0] * den, xyz[1] * den)
    E = refocus(v, z_mm=xyz[2], aperture=8)
    rr, cc = centroid(E, (r_pred, c_pred))
    assert np.hypot(rr - r_pred, cc - c_pred) * v.step_mm < 0.05 * cam.microlens_array.pitch_mm
    np.testing.assert_allclose(refocus(v, a0, aperture=8), E)
    peak = {}
    for a in (a0 - 0.02, a0 - 0.005, a0, a0 + 0.005, a0 + 0.02):
        img = refocus(v, a, aperture=8)
        peak[a] = np.nanmax(img)
    assert max(peak, key=peak.get) == a0
    assert peak[a0] > 1.5 * max(peak[a0 - 0.02], peak[a0 + 0.02])
    # nominal plane: the average over views
    E1 = refocus(v, 1.0)
    with np.errstate(invalid="ignore"):
        ok = np.isfinite(v.images).all(axis=0)
        np.testing.assert_allclose(E1[ok], v.images[:, ok].mean(axis=0), rtol=1e-4, atol=1e-6)


def test_pluggable_sampler_and_aperture_subsets(grid):
    """A general (non-affine) sampler that encodes the thin lens reproduces the fast path;
    an aperture given as indices, mask or diameter selects the same views."""
    raw = np.random.default_rng(3).random(grid.image_shape).astype(np.float32)
    v = decode_views(raw, grid, samples1d=7)

    class Plain:
        def __init__(self, a):
            self.a = a

        def __call__(self, sp, tp, u, v):
            return u + (sp - u) / self.a, v + (tp - v) / self.a

    a = 1.012
    fast = refocus(v, sampler=ThinLensSampler(a))
    slow = refocus(v, sampler=Plain(a))
    ok = np.isfinite(fast)
    assert ok.mean() > 0.8
    np.testing.assert_array_equal(ok, np.isfinite(slow))
    np.testing.assert_allclose(fast[ok], slow[ok], rtol=1e-5, atol=1e-6)
    inner = np.hypot(*v.offsets_px.T) < 2.5
    w_d = aperture_weights(v, 5)
    np.testing.assert_array_equal(w_d, inner.astype(float))
    np.testing.assert_array_equal(aperture_weights(v, np.flatnonzero(inner)), w_d)
    np.testing.assert_array_equal(aperture_weights(v, inner), w_d)
    one = refocus(v, a, aperture=[v.view_index(1, -1)], min_weight=0.5)
    # a single view shifted: E(s') = L(u, s(s')) -- compare with a direct bilinear read
    m = v.view_index(1, -1)
    uv = v.uv_mm[m]
    s_ax, t_ax = v.st_axes_mm()
    s, t = ThinLensSampler(a)(s_ax[None, :], t_ax[:, None], *uv)
    rr, cc = v.pixel_of_st(s, t)
    from scipy.ndimage import map_coordinates

    ref = map_coordinates(v.images[m], [np.broadcast_to(rr, one.shape).ravel(),
                                        np.broadcast_to(cc, one.shape).ravel()],
                          order=1, cval=np.nan).reshape(one.shape)
    both = np.isfinite(ref) & np.isfinite(one)
    assert both.mean() > 0.8
    np.testing.assert_allclose(one[both], ref[both], atol=1e-5)
    with pytest.raises(PlenoptrackError, match="exactly one"):
        refocus(v)
    with pytest.raises(PlenoptrackError, match="no views"):
        refocus(v, 1.0, aperture=np.zeros(v.n_views, bool))


def test_focal_stack_table_and_planes(grid):
    raw = np.random.default_rng(4).random(grid.image_shape).astype(np.float32)
    v = decode_views(raw, grid, samples1d=5)
    z = np.array([-8.0, 0.0, 8.0])
    fs = focal_stack(v, z_mm=z)
    assert fs.images.shape == (3, *v.shape) and fs.images.dtype == np.float32
    assert list(fs.table.columns) == ["index", "shift_px", "alpha", "z_mm"]
    np.testing.assert_allclose(fs.table["z_mm"], z)
    np.testing.assert_allclose(fs.table["alpha"], grid.camera.optics.alpha_from_z(z))
    k = grid.camera.optics.l_i / grid.camera.microlens_array.focal_length_mm
    np.testing.assert_allclose(fs.table["shift_px"], (1 / fs.table["alpha"] - 1) * (k + 1))
    assert fs.table["alpha"][1] == pytest.approx(1.0)
    np.testing.assert_allclose(fs.images[2], refocus(v, fs.table["alpha"][2]))
    fa = focal_stack(v, [0.99, 1.0])
    np.testing.assert_allclose(fa.table["z_mm"], grid.camera.optics.z_from_alpha([0.99, 1.0]))


# ------------------------------------------------------- refocusing in pixel units


def without_optics(v):
    """The same views with no camera anywhere (as from an MLA file made without one)."""
    return replace(v, camera=None, grid=replace(v.grid, camera=None))


def true_k(cam):
    """``k = l_i / f_mu`` of the rig."""
    return cam.optics.l_i / cam.microlens_array.focal_length_mm


def test_pixel_sampler_is_the_mm_thin_lens_with_nominal_offsets(cam):
    """Sign and formula: x = x_c + (x' - x_c) / alpha + S d with S = (1/alpha - 1)(k + 1)
    gives, per view, the same affine map in view pixels as the mm thin lens (Hall (2019)
    Eq. 2) when the mm path uses the nominal offsets (a camera without f-number); S > 0
    is alpha < 1."""
    g = lattice_grid(cam, origin_shift_px=(0.3, 0.1))
    v = decode_views(np.ones(g.image_shape, np.float32), g, samples1d=7)
    nominal = replace(v, camera=replace(cam, main_lens=replace(cam.main_lens, f_number=None)))
    from plenoptrack.lightfield.refocus import _affine_view_px

    k = true_k(cam)
    for a in (0.97, 1.0, 1.013):
        mm = _affine_view_px(nominal, ThinLensSampler(a))
        px = _affine_view_px(nominal, PixelShiftSampler.from_alpha(a, k))
        assert mm[0] == pytest.approx(px[0], abs=1e-14)
        np.testing.assert_allclose(px[1], mm[1], atol=1e-9)
        np.testing.assert_allclose(px[2], mm[2], atol=1e-9)
    assert shift_from_alpha(0.99, k) > 0 > shift_from_alpha(1.01, k)
    np.testing.assert_allclose(alpha_from_shift(shift_from_alpha([0.9, 1.0, 1.2], k), k),
                               [0.9, 1.0, 1.2])
    assert shift_k(v) == pytest.approx(k) and shift_k(without_optics(v)) == g.pitch_px


def test_mm_and_pixel_paths_agree_up_to_effective_offsets(cam):
    """A point at z = -10 mm refocused at alpha(z): the mm path (effective offsets) and
    the pixel path with the true k (nominal offsets) give the same image on the views
    whose sampling footprint is fully lit (effective = nominal, r <= 2.8 px of an aperture
    image of radius 4.67 px), and differ by a few per cent of the peak when the outer,
    vignetted views (effective offsets 0.1-0.3 px smaller) are included."""
    g = lattice_grid(cam, origin_shift_px=(0.3, 0.1))
    v = perspective_views(decode(point_lightfield_raw(g, (0.12, -0.08, -10.0), 0.11), g))
    a0 = float(cam.optics.alpha_from_z(-10.0))
    pix = PixelShiftSampler.from_alpha(a0, true_k(cam))
    r = np.hypot(*v.offsets_px.T)
    inner = r <= 2.9
    rad = 0.5 * cam.aperture_diameter_mm * cam.microlens_array.focal_length_mm / \
        cam.optics.l_i / cam.sensor.pixel_pitch_mm
    np.testing.assert_allclose(effective_offsets(v.offsets_px[inner], rad),
                               v.offsets_px[inner], atol=1e-4)
    e_mm = refocus(v, a0, aperture=inner)
    e_px = refocus(v, sampler=pix, aperture=inner)
    ok = np.isfinite(e_mm)
    assert ok.mean() > 0.8
    np.testing.assert_array_equal(ok, np.isfinite(e_px))
    np.testing.assert_allclose(e_px[ok], e_mm[ok], atol=1e-5)
    e_mm, e_px = refocus(v, a0), refocus(v, sampler=pix)
    ok = np.isfinite(e_mm) & np.isfinite(e_px)
    diff = np.abs(e_mm - e_px)[ok].max() / np.nanmax(e_mm)
    assert 1e-3 < diff < 0.03
    # the same views without optics: alpha is the pixel path with k := P
    nocam = without_optics(v)
    np.testing.assert_array_equal(
        refocus(nocam, 0.995), refocus(nocam, sampler=PixelShiftSampler.from_alpha(
            0.995, g.pitch_px)))
    pl = refocus_plane(nocam, 0.995)
    assert pl.shift_px == pytest.approx((1 / 0.995 - 1) * (g.pitch_px + 1))
    assert pl.alpha == 0.995 and np.isnan(pl.z_mm)
    with pytest.raises(PlenoptrackError, match="needs the optics"):
        refocus(nocam, z_mm=-10.0)


def test_point_sharpest_at_the_predicted_shift_without_optics(cam):
    """A point at depth z (light field exactly thin lens, nominal view offsets), refocused
    without any optics by shift: the peak is highest at S(alpha(z)) = (1/alpha - 1)(k + 1)
    with the rig's true k = l_i / f_mu, and the parabola through the peak's neighbours
    puts the best shift within 2 % of it."""
    g = lattice_grid(cam, origin_shift_px=(0.3, 0.1))
    k = true_k(cam)
    for z in (-10.0, 6.0):
        v = without_optics(perspective_views(decode(
            point_lightfield_raw(g, (0.12, -0.08, z), 0.11), g)))
        s0 = float(shift_from_alpha(cam.optics.alpha_from_z(z), k))
        shifts = s0 + np.linspace(-6, 6, 25)
        fs = focal_stack(v, shifts_px=shifts)
        assert list(fs.table.columns) == ["index", "shift_px", "alpha"]  # no optics: no z
        np.testing.assert_allclose(fs.table["alpha"], alpha_from_shift(shifts, g.pitch_px))
        peak = np.nanmax(fs.images, axis=(1, 2))
        i = int(np.argmax(peak))
        assert i == 12  # s0
        c = np.polyfit(shifts[i - 2:i + 3], peak[i - 2:i + 3], 2)
        assert -c[1] / (2 * c[0]) == pytest.approx(s0, rel=0.02)
        assert peak[i] > 1.3 * max(peak[0], peak[-1])


def test_sim_point_best_shift_is_the_thin_lens_shift_of_the_lit_aperture(cam, sim):
    """Rendered point source at z = +-10 mm, refocused by shift without optics: the best
    shift (parabola vertex of the peak of a 4x supersampled refocus) is the thin-lens
    S(alpha(z)) scaled by the least-squares ratio of effective to nominal view offsets
    (0.91 here: the outer views see only the lit part of their footprint), within 5 %."""
    sim_mod, g, white = sim
    k = true_k(cam)
    rad = 0.5 * cam.aperture_diameter_mm * cam.microlens_array.focal_length_mm / \
        cam.optics.l_i / cam.sensor.pixel_pitch_mm
    for z in (-10.0, 10.0):
        raw = sim_mod.render(cam, sim_mod.PointSource(0.12, -0.08, z), noise=False,
                             rays_per_pixel=16).image
        v = without_optics(perspective_views(decode(raw, g, white=white)))
        d = v.offsets_px
        ratio = float((effective_offsets(d, rad) * d).sum() / (d * d).sum())
        assert 0.85 < ratio < 0.95
        s_pred = ratio * float(shift_from_alpha(cam.optics.alpha_from_z(z), k))
        shifts = s_pred * np.linspace(0.7, 1.3, 13)
        peak = np.nanmax(focal_stack(v, shifts_px=shifts, supersample=4).images, axis=(1, 2))
        i = int(np.argmax(peak))
        assert 2 <= i <= 10
        c = np.polyfit(shifts[i - 2:i + 3], peak[i - 2:i + 3], 2)
        assert -c[1] / (2 * c[0]) == pytest.approx(s_pred, rel=0.05)


# -------------------------------------------------------------------- supersampling


def test_supersample_grid_exact_on_a_linear_light_field(grid):
    """Output pixel (r, c) of a K-times supersampled refocus sits at view pixel
    (r/K, c/K): a light field linear in the sensor position is reproduced there exactly
    (the views' bilinear reads are exact and the symmetric view offsets average out), by
    the pixel path and the mm general path alike."""
    h, w = grid.image_shape
    yy, xx = np.mgrid[0:h, 0:w]
    lf = decode((2.0 * xx + 3.0 * yy).astype(np.float32), grid, samples1d=5)
    v = perspective_views(lf)

    class Plain:  # no affine(): the general path
        def __call__(self, sp, tp, u, vv):
            return sp, tp

    for kk, smp in ((3, PixelShiftSampler(0.37)), (3, PixelShiftSampler(0.0)), (2, Plain())):
        full = refocus(v, sampler=smp, supersample=kk, min_weight=0.999)  # every view
        assert full.shape == ((v.shape[0] - 1) * kk + 1, (v.shape[1] - 1) * kk + 1)
        geo = v.geometry(kk)
        assert geo["step_px"] == pytest.approx(v.step_px / kk)
        assert geo["step_mm"] == pytest.approx(v.step_mm / kk)
        x = geo["x0_px"] + np.arange(full.shape[1]) * geo["step_px"]
        y = geo["y0_px"] + np.arange(full.shape[0]) * geo["step_px"]
        ok = np.isfinite(full)
        assert ok.mean() > 0.7
        expect = 2.0 * x[None, :] + 3.0 * y[:, None]
        np.testing.assert_allclose(full[ok], np.broadcast_to(expect, ok.shape)[ok], atol=2e-3)
    with pytest.raises(PlenoptrackError, match="supersample"):
        refocus(v, shift_px=0.0, supersample=0)


@pytest.mark.parametrize("kw", [dict(shift_px=0.0), dict(shift_px=0.8), dict(alpha=1.012),
                                dict(z_mm=-5.0)])
def test_supersample_4_coincides_with_1_on_the_coarse_pixels(grid, kw):
    """K = 4 sampled at pixels (4r, 4c) is bit-for-bit the K = 1 image, NaN included."""
    raw = np.random.default_rng(5).random(grid.image_shape).astype(np.float32)
    v = decode_views(raw, grid, samples1d=7)
    one = refocus(v, **kw)
    four = refocus(v, supersample=4, **kw)
    np.testing.assert_array_equal(four[::4, ::4], one)
    fs = focal_stack(v, **{"shift_px": dict(shifts_px=[kw.get("shift_px")]),
                           "alpha": dict(alphas=[kw.get("alpha")]),
                           "z_mm": dict(z_mm=[kw.get("z_mm")])}[next(iter(kw))],
                     supersample=4)
    assert fs.supersample == 4
    np.testing.assert_array_equal(fs.images[0], four)


def test_general_path_supersampled_matches_fast_path(grid):
    """A sampler without ``affine`` that encodes the thin lens gives the fast path's
    image at K = 3 too; its equivalent shift is the thin-lens shift."""
    raw = np.random.default_rng(6).random(grid.image_shape).astype(np.float32)
    v = decode_views(raw, grid, samples1d=5)  # footprints fully lit: nominal offsets

    class Plain:
        def __call__(self, sp, tp, u, vv):
            a = 1.008
            return u + (sp - u) / a, vv + (tp - vv) / a

    fast = refocus(v, 1.008, supersample=3)
    slow = refocus(v, sampler=Plain(), supersample=3)
    ok = np.isfinite(fast)
    np.testing.assert_array_equal(ok, np.isfinite(slow))
    np.testing.assert_allclose(slow[ok], fast[ok], rtol=1e-5, atol=1e-6)
    pl = refocus_plane(v, sampler=Plain())
    assert pl.shift_px == pytest.approx(shift_from_alpha(1.008, true_k(grid.camera)), rel=1e-6)
    assert np.isnan(pl.alpha)


# --------------------------------------------------------------------------- the CLI


def run(*args):
    return subprocess.run([sys.executable, "-m", "plenoptrack", *map(str, args)],
                          capture_output=True, text=True, timeout=120)


@pytest.fixture(scope="module")
def cli_files(tmp_path_factory, cam):
    d = tmp_path_factory.mktemp("lfcli")
    g = lattice_grid(cam, origin_shift_px=(0.3, 0.1))
    g.save(d / "mla.json")
    replace(g, camera=None).save(d / "mla_nocam.json")
    (d / "cam.toml").write_text(cam.to_toml())
    raw = point_lightfield_raw(g, (0.1, 0.05, 8.0), 0.11) * 4000
    tifffile.imwrite(d / "raw.tif", raw.astype(np.uint16))
    tifffile.imwrite(d / "small.tif", np.zeros((100, 100), np.uint16))
    tifffile.imwrite(d / "full.tif", np.ones(g.image_shape, np.uint16))
    data = (d / "full.tif").read_bytes()
    (d / "broken.tif").write_bytes(data[:len(data) // 2])  # truncated
    (d / "full.tif").unlink()
    old = json.loads((d / "mla.json").read_text())
    old["version"] = 0
    (d / "old.json").write_text(json.dumps(old))
    return d, g


def test_cli_views_round_trip(cli_files):
    d, g = cli_files
    out = d / "views"
    r = run("views", d / "raw.tif", "-m", d / "mla.json", "-o", out, "--samples1d", "5")
    assert r.returncode == 0, r.stderr
    idx = pd.read_csv(out / "index.csv")
    assert list(idx.columns) == ["file", "u", "v", "u_px", "v_px"] and len(idx) == 21
    k = g.camera.uv_per_pixel_mm
    np.testing.assert_allclose(idx["u"], -idx["u_px"] * k)
    np.testing.assert_allclose(idx["v"], -idx["v_px"] * k)
    lf = decode(d / "raw.tif", g, samples1d=5)
    v = perspective_views(lf)
    for m, f in enumerate(idx["file"]):
        img = tifffile.imread(out / f)
        assert img.dtype == np.float32
        np.testing.assert_array_equal(img, v.images[m])
    meta = json.loads((out / "views.json").read_text())
    assert meta["step_mm"] == pytest.approx(v.step_mm)
    assert [meta["s0_mm"], meta["t0_mm"]] == pytest.approx(list(v.st0_mm))
    # rerun replaces the folder; --hex writes native lattice samples + lens table
    r = run("views", d / "raw.tif", "-m", d / "mla.json", "-o", out, "--samples1d", "3",
            "--hex")
    assert r.returncode == 0, r.stderr
    assert len(pd.read_csv(out / "index.csv")) == 9 and len(list(out.glob("*.tif"))) == 9
    lenses = pd.read_csv(out / "lenses.csv")
    np.testing.assert_allclose(lenses[["s_mm", "t_mm"]], g.lens_positions_mm())
    img = tifffile.imread(out / pd.read_csv(out / "index.csv")["file"][4])  # (0, 0) view
    lf0 = decode(d / "raw.tif", g, offsets_px=[[0, 0]])
    i_min, j_min = g.indices.min(axis=0)
    np.testing.assert_array_equal(img[g.indices[:, 1] - j_min, g.indices[:, 0] - i_min],
                                  lf0.samples[0])
    # camera from --camera when the MLA file has none
    r = run("views", d / "raw.tif", "-m", d / "mla_nocam.json", "-o", d / "v2",
            "--samples1d", "1", "--camera", d / "cam.toml")
    assert r.returncode == 0, r.stderr
    assert pd.read_csv(d / "v2" / "index.csv")["u"].tolist() == [0.0]


def test_cli_refocus_and_focal_stack(cli_files):
    d, g = cli_files
    r = run("refocus", d / "raw.tif", "-m", d / "mla.json", "--z-mm", "8", "-o",
            d / "ref.tif")
    assert r.returncode == 0, r.stderr
    img = tifffile.imread(d / "ref.tif")
    v = decode_views(d / "raw.tif", g)
    np.testing.assert_allclose(img, refocus(v, z_mm=8.0), rtol=1e-6)
    r = run("focal-stack", d / "raw.tif", "-m", d / "mla.json", "--z-min", "-8", "--z-max",
            "8", "--n", "5", "-o", d / "stack.tif")
    assert r.returncode == 0, r.stderr
    st = tifffile.imread(d / "stack.tif")
    tab = pd.read_csv(d / "stack.csv")
    assert st.shape == (5, *v.shape)
    assert list(tab.columns) == ["index", "shift_px", "alpha", "z_mm"]
    np.testing.assert_allclose(tab["z_mm"], [-8, -4, 0, 4, 8], atol=1e-9)
    np.testing.assert_allclose(st[4], img, rtol=1e-6)
    # the point (z = +8 mm) is sharpest in the z = +8 plane
    assert int(np.argmax(np.nanmax(st, axis=(1, 2)))) == 4
    r = run("focal-stack", d / "raw.tif", "-m", d / "mla.json", "--alpha-min", "0.99",
            "--alpha-max", "1.01", "--n", "3", "-o", d / "stack2.tif")
    assert r.returncode == 0, r.stderr
    np.testing.assert_allclose(pd.read_csv(d / "stack2.csv")["alpha"], [0.99, 1.0, 1.01])


@pytest.mark.parametrize("verb, fragment", [
    ("views", "small.tif: image is 100x100 px"),
    ("refocus", "small.tif: image is 100x100 px"),
    ("focal-stack", "small.tif: image is 100x100 px"),
])
def test_cli_wrong_size_raw_exit_2_no_output(cli_files, verb, fragment):
    d, _ = cli_files
    out = d / f"out_{verb}"
    extra = {"views": ["-o", out], "refocus": ["--alpha", "1", "-o", out.with_suffix(".tif")],
             "focal-stack": ["--alpha-min", "0.99", "--alpha-max", "1.01", "--n", "2",
                             "-o", out.with_suffix(".tif")]}[verb]
    before = set(d.iterdir())
    r = run(verb, d / "small.tif", "-m", d / "mla.json", *extra)
    assert r.returncode == 2
    lines = r.stderr.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith("error: ") and fragment in lines[0]
    assert set(d.iterdir()) == before  # no output, no temporary folder left behind


@pytest.mark.parametrize("args, fragment", [
    (["views", "{d}/raw.tif", "-m", "{d}/old.json", "-o", "{d}/x"], "version 0 is not supported"),
    (["views", "{d}/broken.tif", "-m", "{d}/mla.json", "-o", "{d}/x"], "broken.tif: cannot read"),
    (["refocus", "{d}/raw.tif", "-m", "{d}/mla_nocam.json", "--z-mm", "8", "-o", "{d}/x.tif"],
     "no camera"),
    (["views", "{d}/raw.tif", "-m", "{d}/mla.json", "-o", "{d}/x", "--white", "{d}/small.tif"],
     "small.tif: image is 100x100"),
    (["refocus", "{d}/raw.tif", "-m", "{d}/mla.json", "-o", "{d}/x.tif"], "exactly one"),
    (["focal-stack", "{d}/raw.tif", "-m", "{d}/mla.json", "--z-min", "1", "-o", "{d}/x.tif"],
     "--z-min and --z-max"),
])
def test_cli_errors(cli_files, args, fragment):
    d, _ = cli_files
    before = set(d.iterdir())
    r = run(*[a.format(d=d) for a in args])
    assert r.returncode == 2, r.stderr
    lines = r.stderr.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith("error: ") and fragment in lines[0], lines
    assert set(d.iterdir()) == before


# ------------------------------------------------------------ simulator ground truth


def sim_grid(camera):
    """The simulator's ground-truth grid (no calibration), checked against its table."""
    from plenoptrack.simulate import micro_image_centres

    mc = micro_image_centres(camera)
    mc = mc[mc["inside"]]
    g = ideal_grid(camera)
    np.testing.assert_allclose(g.centres_px, mc[["x_px", "y_px"]], atol=1e-9)
    np.testing.assert_allclose(g.lens_positions_mm(), mc[["s_mm", "t_mm"]], atol=1e-12)
    return g


@pytest.fixture(scope="module")
def sim(cam):
    sim_mod = pytest.importorskip("plenoptrack.simulate")
    if not hasattr(sim_mod, "render"):
        pytest.skip("simulator not available")
    g = sim_grid(cam)
    white = sim_mod.render(cam, sim_mod.White(), noise=False, rays_per_pixel=16).image
    return sim_mod, g, white


def test_sim_white_normalised_views_are_flat(cam, sim):
    sim_mod, g, white = sim
    half = sim_mod.render(cam, sim_mod.White(), noise=True, exposure=0.35, seed=3,
                          rays_per_pixel=16).image
    raw_lf = decode(white, g)
    r = np.hypot(*raw_lf.offsets_px.T)
    centre = np.nanmedian(raw_lf.samples[raw_lf.view_index(0, 0)])
    assert np.nanmedian(raw_lf.samples[raw_lf.view_index(5, 0)]) < 0.5 * centre  # vignetted
    v = perspective_views(decode(half, g, white=white))
    inside = Resampler.for_grid(g).inside
    for m in range(v.n_views):
        img = v.images[m]
        ok = np.isfinite(img)
        assert not np.isinf(img).any()
        # outer views: partially vignetted pixels carry Monte-Carlo noise of the renderer
        assert np.median(img[ok]) == pytest.approx(0.5, abs=0.005 if r[m] <= 4 else 0.03)
        if r[m] <= 3:  # unvignetted views: flat to photon noise
            assert np.std(img[ok]) < 0.01
            np.testing.assert_array_equal(ok, inside)  # only outside-the-MLA pixels NaN


def test_sim_point_source_views_follow_thin_lens_and_refocus(cam, sim):
    """Simulated point at z = -10 mm: (s, t) in each view follows
    ThinLens.object_to_lightfield; the native hexagonal centroid agrees with the square
    resampling; refocusing at alpha_from_z(z) gives the sharpest peak, at the image point."""
    sim_mod, g, white = sim
    xyz = (0.12, -0.08, -10.0)
    raw = sim_mod.render(cam, sim_mod.PointSource(*xyz), noise=False, rays_per_pixel=16).image
    pitch = cam.microlens_array.pitch_mm
    lf = decode(raw, g, white=white)
    v = perspective_views(lf)
    uv = v.uv_mm
    s_p, t_p = cam.optics.object_to_lightfield(*xyz, uv[:, 0], uv[:, 1])
    rows, cols = v.pixel_of_st(s_p, t_p)
    st = lf.st_mm
    err, err_native = [], []
    for m in np.flatnonzero(np.hypot(*v.offsets_px.T) <= 4):
        rr, cc = centroid(v.images[m], (rows[m], cols[m]), half=6)
        s, t = v.st_of_pixel(rr, cc)
        err.append((s - s_p[m], t - t_p[m]))
        near = np.hypot(st[:, 0] - s_p[m], st[:, 1] - t_p[m]) < 3 * pitch
        w = np.nan_to_num(lf.samples[m, near])
        err_native.append((w @ st[near]) / w.sum() - (s_p[m], t_p[m]))
    err, err_native = np.array(err) / pitch, np.array(err_native) / pitch
    assert np.sqrt((err ** 2).mean()) < 0.1 and np.abs(err).max() < 0.25
    assert np.sqrt((err_native ** 2).mean()) < 0.1
    assert np.abs(err - err_native).max() < 0.15  # hex native vs square resampling
    a0 = float(cam.optics.alpha_from_z(xyz[2]))
    den = a0 * (1 - cam.optics.M) - 1
    rp, cp = v.pixel_of_st(xyz[0] * den, xyz[1] * den)
    peaks = {}
    for a in (a0 - 0.02, a0 - 0.005, a0, a0 + 0.005, a0 + 0.02):
        peaks[a] = float(np.nanmax(refocus(v, a)))
    assert max(peaks, key=peaks.get) == a0
    assert peaks[a0] > 1.2 * max(peaks[a0 - 0.005], peaks[a0 + 0.005])
    E = refocus(v, z_mm=xyz[2])
    rr, cc = centroid(E, (rp, cp), half=8)
    assert np.hypot(rr - rp, cc - cp) * v.step_mm < 0.05 * pitch


def test_views_beyond_the_micro_image_are_refused():
    cam = small_camera(width_px=200, height_px=160)
    grid = ideal_grid(cam)
    raw = np.ones(grid.image_shape, np.float32)
    lf = decode(raw, grid, samples1d=15)  # reaches 7.07 px; cell radius 7.02 px: allowed
    assert lf.samples.shape[0] == len(view_offsets(15))
    with pytest.raises(PlenoptrackError, match="neighbouring lenses"):
        decode(raw, grid, samples1d=17)
