"""Microlens-grid calibration from white images, against the simulator's ground truth."""

from __future__ import annotations

import json
import subprocess
import sys
import warnings
from dataclasses import replace
from functools import lru_cache

import numpy as np
import pandas as pd
import pytest
from scipy.spatial import cKDTree

from plenoptrack.camera import Camera, MainLens, MicrolensArray, Sensor
from plenoptrack.errors import PlenoptrackError
from plenoptrack.io import read_image
from plenoptrack.mla import MicrolensGrid, calibrate_white
from plenoptrack.simulate.presets import small_camera
from plenoptrack.simulate.render import render
from plenoptrack.simulate.scenes import White

W, H = 600, 400
# microlens pitch (mm) -> micro-image pitch 14.03 px (seed rig) and 10.29 px
CASES = {"hexagonal": 0.077, "rectangular": 0.0565}


def sim_camera(layout: str, pitch_mm: float | None = None, bit_depth: int = 16) -> Camera:
    """Small seed-optics rig rotated 0.3 deg with an MLA offset."""
    cam = small_camera(width_px=W, height_px=H, layout=layout, rotation_deg=0.3,
                       bit_depth=bit_depth)
    return replace(cam, microlens_array=replace(
        cam.microlens_array, pitch_mm=pitch_mm or CASES[layout], offset_x_mm=0.0123,
        offset_y_mm=-0.0071))


@lru_cache(maxsize=16)
def _sim(layout: str, bit_depth: int = 16, pitch_mm: float | None = None):
    cam = sim_camera(layout, pitch_mm, bit_depth)
    res = render(cam, White(), rays_per_pixel=16, seed=3, exposure=0.6)
    return cam, res.image, res.truth["micro_images"]


def sim(layout: str, bit_depth: int = 16, pitch_mm: float | None = None):
    cam, img, truth = _sim(layout, bit_depth, pitch_mm)
    return cam, img.copy(), truth


def match(grid: MicrolensGrid, truth: pd.DataFrame):
    """Ground-truth row of every grid lens (nearest truth centre), and the distances."""
    t = truth[["x_px", "y_px"]].to_numpy()
    d, k = cKDTree(t).query(grid.centres_px)
    assert np.all(d < 0.25 * grid.pitch_px), "a grid lens matches no true micro-image"
    assert len(set(k)) == len(k), "two grid lenses on one micro-image"
    return k, grid.centres_px - t[k]


def rms(err: np.ndarray) -> float:
    return float(np.sqrt(np.nanmean(np.sum(err**2, axis=1))))


def vignette(img: np.ndarray, fall: float) -> np.ndarray:
    """Multiply by ``1 - fall * r^2`` (r = 1 at the sensor corners)."""
    h, w = img.shape
    yy, xx = np.mgrid[0:h, 0:w]
    r2 = ((xx - (w - 1) / 2) ** 2 + (yy - (h - 1) / 2) ** 2) / (((w - 1) / 2) ** 2
                                                                + ((h - 1) / 2) ** 2)
    return (img * (1 - fall * r2)).astype(np.float32)


# ------------------------------------------------------------------ accuracy
@pytest.mark.parametrize("layout", ["hexagonal", "rectangular"])
def test_centres_match_ground_truth(layout):
    cam, img, truth = sim(layout)
    grid = calibrate_white(img)
    assert grid.layout == layout
    k, err = match(grid, truth)
    assert rms(err) <= 0.05
    assert rms(err) <= 0.01  # what the method actually achieves on this image
    # every complete micro-image found, no other
    assert set(k) == set(np.flatnonzero(truth["inside"].to_numpy()))
    # lattice geometry: pitch and rotation of the simulated array
    true_pitch = cam.pixels_per_microlens * cam.micro_image_scale
    assert grid.radius_px * 2 == pytest.approx(true_pitch, rel=2e-4)
    ang = np.degrees(np.arctan2(grid.basis_px[:, 1], grid.basis_px[:, 0]))
    turn = 60.0 if layout == "hexagonal" else 90.0
    assert ang[0] == pytest.approx(0.3, abs=0.01)
    assert ang[1] == pytest.approx(0.3 + turn, abs=0.01)
    # measured centres (per lens) are unbiased and sub-pixel
    meas = grid.measured_px - truth[["x_px", "y_px"]].to_numpy()[k]
    assert rms(meas) < 0.08
    assert np.all(np.abs(np.nanmean(meas, axis=0)) < 0.01)
    assert grid.meta["residual_rms_px"] == pytest.approx(rms(meas), rel=0.5)
    assert grid.meta["n_lenses"] == grid.n_lenses
    assert grid.meta["white_shape"] == [H, W]
    assert grid.meta["polynomial_correction"] is False  # a perfect lattice stays affine
    assert np.allclose(grid.brightness, 1.0, atol=0.1)


def test_bent_lattice_gets_polynomial_correction():
    """A smooth cubic warp of a few px (a bent array) is followed by the correction."""
    from scipy import ndimage

    from plenoptrack.mla.grid import poly_terms

    cam, img, truth = sim("hexagonal")
    h, w = img.shape
    centre, hd = np.array([(w - 1) / 2, (h - 1) / 2]), 0.5 * np.hypot(w, h)
    coef = np.array([[2.0, 0.5, -1.0, 1.5, 0.0, 0.8, 0.0],
                     [-1.0, 1.0, 1.5, 0.0, -1.2, 0.0, 0.9]])

    def shift(p):
        return poly_terms((p - centre) / hd) @ coef.T

    yy, xx = np.mgrid[0:h, 0:w].astype(float)
    p = np.stack([xx.ravel(), yy.ravel()], 1)
    src = p.copy()
    for _ in range(6):  # invert p = y + shift(y)
        src = p - shift(src)
    warped = ndimage.map_coordinates(img, [src[:, 1].reshape(h, w), src[:, 0].reshape(h, w)],
                                     order=3, mode="constant").astype(np.float32)
    t = truth[["x_px", "y_px"]].to_numpy()
    bent = truth.assign(x_px=t[:, 0] + shift(t)[:, 0], y_px=t[:, 1] + shift(t)[:, 1])
    grid = calibrate_white(warped)
    assert grid.meta["polynomial_correction"] is True
    k, err = match(grid, bent)
    assert rms(err) <= 0.05
    assert np.allclose(grid.distortion_px, coef, atol=0.15)


@pytest.mark.parametrize("bits", [8, 12])
def test_quantised_white_images(bits):
    cam, img, truth = sim("hexagonal", bit_depth=bits)
    assert img.max() <= 2**bits - 1 and np.array_equal(img, np.round(img))
    grid = calibrate_white(img, layout="auto")
    k, err = match(grid, truth)
    assert rms(err) <= 0.05
    assert set(k) == set(np.flatnonzero(truth["inside"].to_numpy()))


def test_dark_frame_subtracted():
    cam, img, truth = sim("rectangular")
    rng = np.random.default_rng(5)
    h, w = img.shape
    # a dark frame with a strong gradient and fixed-pattern noise
    dark = (2000.0 + 8000.0 * np.linspace(0, 1, w)[None, :]
            + rng.normal(0, 30, (h, w))).astype(np.float32)
    grid = calibrate_white(img + dark, dark=dark)
    k, err = match(grid, truth)
    assert rms(err) <= 0.05
    assert set(k) == set(np.flatnonzero(truth["inside"].to_numpy()))
    assert grid.meta["dark_subtracted"] is True
    with pytest.raises(PlenoptrackError, match="dark frame is 600x399 px"):
        calibrate_white(img, dark=dark[:-1])


def test_vignetted_edges_are_kept():
    cam, img, truth = sim("hexagonal")
    grid = calibrate_white(vignette(img, 0.6))  # corners at 40 % of the centre
    k, err = match(grid, truth)
    assert rms(err) <= 0.05
    assert set(k) == set(np.flatnonzero(truth["inside"].to_numpy()))
    assert grid.brightness.min() < 0.6  # the corners are dim, yet in the grid


def test_partial_mla_coverage():
    cam, img, truth = sim("hexagonal")
    edge = 420  # the array ends here: columns >= edge see no light (read noise only)
    rng = np.random.default_rng(1)
    img[:, edge:] = np.abs(rng.normal(0, 3, img[:, edge:].shape))
    grid = calibrate_white(img)
    k, err = match(grid, truth)
    p = grid.pitch_px
    x = grid.centres_px[:, 0]
    assert np.all(x < edge + 0.3 * p), "lenses in the unlit part of the sensor"
    inside = truth["inside"].to_numpy()
    lit = inside & (truth["x_px"].to_numpy() < edge - 0.5 * p)
    assert set(np.flatnonzero(lit)) <= set(k), "complete lit micro-images missing"
    assert set(k) <= set(np.flatnonzero(inside))
    assert rms(err) <= 0.05


def test_dead_and_dim_lenses_stay_in_the_lattice():
    cam, img, truth = sim("rectangular")
    t = truth[truth["inside"]].reset_index(drop=True)
    centre = np.array([(W - 1) / 2, (H - 1) / 2])
    order = np.argsort(np.hypot(t.x_px - centre[0], t.y_px - centre[1]).to_numpy())
    dead, dim = t.iloc[order[0]], t.iloc[order[5]]
    h, w = img.shape
    yy, xx = np.mgrid[0:h, 0:w]
    r = 0.5 * cam.pixels_per_microlens * cam.micro_image_scale
    img[np.hypot(xx - dead.x_px, yy - dead.y_px) < r] = 0.0
    img[np.hypot(xx - dim.x_px, yy - dim.y_px) < r] *= 0.2
    grid = calibrate_white(img)
    k, err = match(grid, truth)
    assert set(k) == set(np.flatnonzero(truth["inside"].to_numpy()))
    assert rms(err) <= 0.05
    tx = truth[["x_px", "y_px"]].to_numpy()[k]
    i_dead = np.flatnonzero(np.all(np.isclose(tx, [dead.x_px, dead.y_px]), axis=1))[0]
    i_dim = np.flatnonzero(np.all(np.isclose(tx, [dim.x_px, dim.y_px]), axis=1))[0]
    assert grid.brightness[i_dead] < 0.02
    assert np.all(np.isnan(grid.measured_px[i_dead]))
    assert grid.brightness[i_dim] == pytest.approx(0.2, abs=0.03)
    assert np.all(np.isfinite(grid.measured_px[i_dim]))
    assert grid.meta["n_dim"] == 2


def test_layout_option_and_pitch_check():
    cam, img, truth = sim("hexagonal")
    grid = calibrate_white(img, layout="hexagonal", camera=cam)
    assert grid.camera == cam
    assert grid.meta["predicted_pitch_px"] == pytest.approx(
        cam.pixels_per_microlens * cam.micro_image_scale)
    assert abs(grid.meta["pitch_deviation"]) < 1e-3
    with pytest.raises(PlenoptrackError, match="no rectangular lattice"):
        calibrate_white(img, layout="rectangular")
    with pytest.raises(PlenoptrackError, match="unknown layout"):
        calibrate_white(img, layout="triangular")
    wrong = replace(cam, microlens_array=replace(cam.microlens_array, pitch_mm=0.085))
    with pytest.warns(UserWarning, match="differs by"):
        g2 = calibrate_white(img, camera=wrong)
    assert g2.meta["pitch_deviation"] == pytest.approx(0.077 / 0.085 - 1, abs=1e-3)


def test_json_round_trip(tmp_path):
    cam, img, truth = sim("hexagonal")
    img[200:215, 300:315] = 0.0  # a dead lens: NaN measured centre in the file
    grid = calibrate_white(img, camera=cam, source="white.tif")
    path = tmp_path / "mla.json"
    grid.save(path)
    back = MicrolensGrid.load(path)
    assert back.layout == grid.layout and back.n_lenses == grid.n_lenses
    assert np.allclose(back.centres_px, grid.centres_px, atol=1e-9)
    assert np.array_equal(back.indices, grid.indices)
    assert np.allclose(back.measured_px, grid.measured_px, atol=1e-4, equal_nan=True)
    assert np.isnan(back.measured_px).any()
    assert back.camera == cam
    assert back.meta == json.loads(json.dumps(grid.meta))
    assert back.meta["source"] == "white.tif"


# ------------------------------------------------------------------ bad input
def test_dark_and_broken_white_images_refused():
    with pytest.raises(PlenoptrackError, match="white image is dark"):
        calibrate_white(np.zeros((H, W), np.float32))
    rng = np.random.default_rng(0)
    with pytest.raises(PlenoptrackError, match="white image is dark"):
        calibrate_white(rng.normal(100, 5, (H, W)).astype(np.float32))
    cam, img, truth = sim("hexagonal")
    with pytest.raises(PlenoptrackError, match="white image is dark"):
        calibrate_white(img, dark=img + 1.0)
    # a saturated (or overlapping-micro-image) white: bright, but no structure
    with pytest.raises(PlenoptrackError, match="white image is uniform: every pixel is "
                       "45874 counts"):
        calibrate_white(np.full((H, W), 45874.0, np.float32))
    bad = img.copy()
    bad[10, 10] = np.nan
    with pytest.raises(PlenoptrackError, match="NaN"):
        calibrate_white(bad, source="w.tif")
    # a smooth image without a lattice is not dark, but holds no microlens grid
    yy, xx = np.mgrid[0:H, 0:W]
    with pytest.raises(PlenoptrackError, match="no microlens lattice"):
        calibrate_white((1000 + xx + 0.5 * yy).astype(np.float32))


# ------------------------------------------------------------------ CLI
def run(*args: str) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-m", "plenoptrack", *args], capture_output=True,
                          text=True, timeout=120)


def test_cli_calibrate_and_export(tmp_path):
    import tifffile

    cam, img, truth = sim("rectangular")
    dark = np.full(img.shape, 100, np.uint16)
    tifffile.imwrite(tmp_path / "white.tif", (img + 100).astype(np.uint16))
    tifffile.imwrite(tmp_path / "dark.tif", dark)
    (tmp_path / "cam.toml").write_text(cam.to_toml())
    out = tmp_path / "mla.json"
    r = run("mla", "calibrate", str(tmp_path / "white.tif"), "-o", str(out), "--dark",
            str(tmp_path / "dark.tif"), "--camera", str(tmp_path / "cam.toml"))
    assert r.returncode == 0, r.stderr
    assert "rectangular" in r.stdout and "pitch 10.29" in r.stdout
    grid = MicrolensGrid.load(out)
    assert grid.camera == cam
    k, err = match(grid, truth)
    assert rms(err) <= 0.05
    csv = tmp_path / "centres.csv"
    r = run("mla", "export", str(out), "-o", str(csv))
    assert r.returncode == 0, r.stderr
    table = pd.read_csv(csv)
    assert list(table.columns[:2]) == ["x_px", "y_px"]
    assert list(table.columns) == list(grid.to_table().columns)
    assert np.allclose(table[["x_px", "y_px"]].to_numpy(), grid.centres_px)

    # errors: one line, exit code 2, nothing written
    tifffile.imwrite(tmp_path / "black.tif", np.zeros(img.shape, np.uint16))
    (tmp_path / "corrupt.png").write_bytes(b"\x89PNG\r\n\x1a\n" + b"\x00" * 40)
    tifffile.imwrite(tmp_path / "small_dark.tif", dark[:-2])
    for args, what in [
        (["black.tif"], "white image is dark"),
        (["corrupt.png"], "cannot read image"),
        (["white.tif", "--dark", str(tmp_path / "small_dark.tif")], "dark frame is"),
    ]:
        bad = tmp_path / "bad.json"
        r = run("mla", "calibrate", str(tmp_path / args[0]), *args[1:], "-o", str(bad))
        assert r.returncode == 2
        lines = r.stderr.strip().splitlines()
        assert len(lines) == 1 and lines[0].startswith("error: ") and what in lines[0]
        assert not bad.exists()
    r = run("mla", "export", str(tmp_path / "corrupt.png"), "-o", str(tmp_path / "x.csv"))
    assert r.returncode == 2 and r.stderr.startswith("error: ")


# ------------------------------------------------------------------ real data
def test_real_rectangular_camera(cwi_dir):
    white = read_image(cwi_dir / "letters_ULF_M1_white.png")
    dark = read_image(cwi_dir / "letters_ULF_M1_dark.png")
    # rig file: MLA300-14AR (300 um pitch, f = 18.6 mm) 400 mm behind a 200 mm lens:
    # l_i = 400 mm, so M = 1 - l_i / F = -1; sensor 18.6 mm behind the MLA, 6.45 um pixels
    cam = Camera(
        sensor=Sensor(pixel_pitch_mm=0.00645, width_px=white.shape[1],
                      height_px=white.shape[0], bit_depth=8),
        microlens_array=MicrolensArray(pitch_mm=0.3, focal_length_mm=18.6,
                                       layout="rectangular"),
        main_lens=MainLens(focal_length_mm=200.0, magnification=-1.0),
    )
    assert cam.optics.l_i == pytest.approx(400.0)
    nominal = 0.3 / 0.00645 * (400.0 + 18.6) / 400.0  # 48.67 px
    with warnings.catch_warnings():
        warnings.simplefilter("error")  # no pitch warning: within 5 % of the nominal
        grid = calibrate_white(white, dark=dark, camera=cam)
    assert grid.layout == "rectangular"
    assert grid.radius_px * 2 == pytest.approx(nominal, rel=0.03)
    assert abs(grid.rotation_deg) < 1.0
    assert grid.meta["residual_rms_px"] < 0.15
    assert grid.meta["n_rejected"] < 0.03 * grid.n_lenses  # dust specks only
    # the dark band on the left edge (columns < 30) holds no micro-image
    band = white[:, :30].mean()
    assert band < 0.3 * white[:, 100:1100].mean()
    r = grid.radius_px
    c = grid.centres_px
    assert np.all(c[:, 0] - r > 25)
    # every complete micro-image right of the band is in the grid (no holes)
    lat_all = grid.model_px(np.array([(i, j) for i in range(-40, 41) for j in range(-40, 41)]))
    full = ((lat_all[:, 0] - r >= 25) & (lat_all[:, 0] + r <= white.shape[1] - 1)
            & (lat_all[:, 1] - r >= 0) & (lat_all[:, 1] + r <= white.shape[0] - 1))
    assert grid.n_lenses == int(full.sum())
    # the model centres sit on the micro-images: bright there, darker half a pitch away
    cc = np.round(c).astype(int)
    half = np.round(c + 0.5 * (grid.basis_px[0] + grid.basis_px[1])).astype(int)
    ok = (half[:, 0] < white.shape[1]) & (half[:, 1] < white.shape[0])
    assert white[cc[:, 1], cc[:, 0]].mean() > 3 * white[half[ok, 1], half[ok, 0]].mean()


def test_cli_averages_several_white_images(tmp_path):
    """Four noisy exposures averaged: the same lattice as the noise-free white, and the
    per-lens measurements scatter about half as much as from one exposure (photon noise
    averages as 1/sqrt(n)); images of another size are refused, naming the file."""
    import tifffile

    cam, clean, truth = sim("hexagonal")
    names = []
    for k in range(4):
        noisy = render(cam, White(), rays_per_pixel=16, seed=100 + k, exposure=0.05).image
        names.append(tmp_path / f"white_{k}.tif")
        tifffile.imwrite(names[-1], np.round(noisy).astype(np.uint16))
    one, four = tmp_path / "one.json", tmp_path / "four.json"
    assert run("mla", "calibrate", str(names[0]), "-o", str(one)).returncode == 0
    r = run("mla", "calibrate", *map(str, names), "-o", str(four))
    assert r.returncode == 0, r.stderr
    g1, g4 = MicrolensGrid.load(one), MicrolensGrid.load(four)
    assert g4.meta["averaged_whites"] == [str(n) for n in names]
    k, err = match(g4, truth)
    assert rms(err) <= 0.05
    t = truth[["x_px", "y_px"]].to_numpy()

    def scatter(g):
        _, kk = cKDTree(t).query(g.centres_px)
        return rms(g.measured_px - t[kk])

    assert scatter(g4) < 0.7 * scatter(g1)
    tifffile.imwrite(tmp_path / "small.tif", np.zeros((H - 2, W), np.uint16))
    r = run("mla", "calibrate", str(names[0]), str(tmp_path / "small.tif"), "-o",
            str(tmp_path / "bad.json"))
    assert r.returncode == 2 and "small.tif" in r.stderr and "one size" in r.stderr
    assert not (tmp_path / "bad.json").exists()
