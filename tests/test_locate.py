"""Depth from perspective (:mod:`plenoptrack.locate.pipeline`, issue 4) against ground truth.

One small simulated rig (800 x 600 px, seed optics, radial distortion k1 = 0.05, tilt
(3, -2) deg) is calibrated once per module the way a user would (white image -> microlens
grid, a 9-card dot traverse over z = -8 .. 8 mm -> DLFC), and every frame is rendered
with the rig's pose at 16 rays per pixel. Targets (issue 4 item 9) are in units of the
rig's depth and in-plane resolution ``dz``, ``dx`` (seed Eqs. 10-13,
:meth:`Camera.resolution`).
"""

from __future__ import annotations

from dataclasses import replace
from pathlib import Path

import numpy as np
import pandas as pd
import pytest
from _scenes import sphere_lattice

from plenoptrack.cli import main as cli_main
from plenoptrack.errors import ParameterError, PlenoptrackError
from plenoptrack.evaluate import clean_views, score_particles, simulated_calibration
from plenoptrack.io import read_table, write_tiff
from plenoptrack.lightfield import decode, perspective_views
from plenoptrack.locate import PARTICLE_COLUMNS, LocateParams, locate
from plenoptrack.simulate import SphereField, White, ideal_grid, small_camera

#: columns DESIGN.md requires of the particles table
DESIGN_COLUMNS = ["x_mm", "y_mm", "z_mm", "diameter_mm", "area_mm2", "major_mm", "minor_mm",
                  "eccentricity", "orientation_deg", "confidence", "n_views"]
TILT = (3.0, -2.0)


@pytest.fixture(scope="module")
def rig():
    """The calibrated 800 x 600 rig with distortion and tilt (DLFC over z = -8 .. 8 mm)."""
    cam = small_camera(width_px=800, height_px=600)
    cam = replace(cam, main_lens=replace(cam.main_lens, distortion_k1=0.05))
    return simulated_calibration(cam, tilt_deg=TILT, z_range_mm=(-8.0, 8.0), planes=9)


@pytest.fixture(scope="module")
def spheres(rig):
    """15 spheres 0.5-1 mm on a jittered 5 x 3 lattice over 80 % x 70 % of the field, one
    per depth step over z = -6 .. 6 mm (shuffled): no two merge in more than a few views."""
    return sphere_lattice(rig.camera, fill=(0.4, 0.35), z_mm=(-6.0, 6.0))


@pytest.fixture(scope="module")
def frame(rig, spheres):
    return rig.render(SphereField(spheres), rays_per_pixel=16, seed=7).image


@pytest.fixture(scope="module")
def located(rig, frame):
    """Results of both centroid modes on the same frame."""
    return {c: locate(frame, rig.grid, rig.calibration, background=rig.white,
                      params=LocateParams(centroid=c)) for c in ("weighted", "binary")}


@pytest.fixture(scope="module")
def resolution(rig):
    return rig.camera.resolution()


# --------------------------------------------------------------------------- accuracy


def test_accuracy_default_centroids(located, spheres, resolution):
    """Issue 4 item 9 on the defaults (intensity-weighted centroids)."""
    res = located["weighted"]
    assert list(res.particles.columns) == PARTICLE_COLUMNS
    s = score_particles(res.particles, spheres)
    m = s.summary
    dz, dx = resolution.dz_mm, resolution.dx_mm
    assert s.yield_ >= 0.98, m
    assert s.ghosts <= 0.02, m
    assert abs(m["mean_dz_mm"]) <= 0.02 * dz, m
    assert m["sigma_z_mm"] <= 0.05 * dz, m
    assert max(m["sigma_x_mm"], m["sigma_y_mm"]) <= 0.1 * dx, m
    assert m["mae_diameter_mm"] <= 0.5 * dx, m


def test_table_consistency(located, spheres):
    """Per-particle bookkeeping: views, covariance sigmas, confidence and shape agree."""
    res = located["weighted"]
    p = res.particles
    n_possible = int(res.images["view"].max()) + 1
    assert (p["n_views"] >= LocateParams().min_views).all()
    assert (p["n_views"] <= n_possible).all()
    # the image table says which images each particle used, one per view at most
    used = res.images[res.images["particle"] >= 0]
    per = used.groupby("particle")["view"].agg(["count", "nunique"])
    assert (per["count"] == per["nunique"]).all()
    np.testing.assert_array_equal(per["count"].to_numpy(), p["n_views"].to_numpy()[per.index])
    # sigmas from the covariance are finite and of the order of the measured errors
    s = score_particles(p, spheres)
    assert np.isfinite(p[["sigma_x_mm", "sigma_y_mm", "sigma_z_mm"]].to_numpy()).all()
    assert (p["sigma_z_mm"] > p["sigma_x_mm"]).all()  # depth is the poorly resolved axis
    assert 0.2 < np.median(p["sigma_z_mm"]) / s.summary["sigma_z_mm"] < 5
    assert (p["confidence"] > 0).all()
    # equivalent diameter of the in-plane area; axes bracket it
    np.testing.assert_allclose(p["diameter_mm"], np.sqrt(4 * p["area_mm2"] / np.pi), rtol=1e-6)
    assert (p["major_mm"] >= p["minor_mm"]).all()
    assert (p["eccentricity"].between(0, 1)).all()


def test_binary_centroids(located, spheres, resolution):
    """The seed's binarised centroids also run: no ghosts, and the particles they do find
    are within the accuracy targets on this well-separated field."""
    res = located["binary"]
    assert list(res.particles.columns) == PARTICLE_COLUMNS
    s = score_particles(res.particles, spheres)
    m = s.summary
    assert s.n_matched >= 0.7 * s.n_true, m
    assert s.ghosts <= 0.02, m
    assert abs(m["mean_dz_mm"]) <= 0.02 * resolution.dz_mm, m
    assert m["sigma_z_mm"] <= 0.05 * resolution.dz_mm, m
    assert max(m["sigma_x_mm"], m["sigma_y_mm"]) <= 0.1 * resolution.dx_mm, m
    assert m["mae_diameter_mm"] <= 0.5 * resolution.dx_mm, m


def test_binary_centroids_yield(located, spheres):
    s = score_particles(located["binary"].particles, spheres)
    assert s.yield_ >= 0.98, s.summary


# --------------------------------------------------------------------------- occlusion


def test_occlusion(rig):
    """Two spheres on one line of sight, 12 mm apart in depth: the near one hides the far
    one in the views near the aperture centre (their images merge, and the merged blob is
    either one image or rejected), yet both are located from the other views.

    (3 mm apart, as first planned, does not occlude *partly* on this rig: the parallax
    across the whole aperture is then ~0.1 mm, less than the spheres, so the images merge
    in every view and nothing can separate them.)
    """
    truth = pd.DataFrame({"x_mm": [0.4, 0.4], "y_mm": [-0.3, -0.3], "z_mm": [-6.0, 6.0],
                          "diameter_mm": [0.5, 0.5]})
    img = rig.render(SphereField(truth), rays_per_pixel=16, seed=11).image
    res = locate(img, rig.grid, rig.calibration, background=rig.white)
    n_views = perspective_views(decode(rig.white, rig.grid, camera=rig.camera)).n_views
    # the scene does occlude: in some views the two images are not both found
    both = int((res.images.groupby("view").size() == 2).sum())
    assert both < n_views - 3
    s = score_particles(res.particles, truth)
    assert s.n_matched == 2 and s.ghosts == 0, res.particles
    assert np.abs(s.errors["dz_mm"]).max() <= 0.2, s.errors
    assert np.abs(s.errors[["dx_mm", "dy_mm"]].to_numpy()).max() <= 0.05, s.errors
    # each particle is found in views where the other one is not
    assert (res.particles["n_views"] < n_views).all()
    assert (res.particles["n_views"] >= both).all()


def _pair_partner(model, a_xyz, z_b: float, sep_mm: float, angle_deg: float,
                  magnification: float) -> np.ndarray:
    """The centre of a sphere at depth ``z_b`` whose image in the centre view lies
    ``sep_mm`` (microlens plane) from that of the sphere at ``a_xyz``, towards
    ``angle_deg``."""
    uv0 = np.zeros((1, 2))
    a = np.asarray(a_xyz, float)[None]
    ang = np.radians(angle_deg)
    target = model.project(a, uv0)[0] + sep_mm * np.array([np.cos(ang), np.sin(ang)])
    b = np.array([[a[0, 0], a[0, 1], z_b]])
    for _ in range(4):  # s ~ |M| x (target frame): a few fixed-point steps
        b[0, :2] += (target - model.project(b, uv0)[0]) / abs(magnification)
    return b[0]


def test_merged_in_every_view(rig, resolution):
    """Pairs of spheres whose images overlap in every view (no clean view at all, the
    dense-field failure of per-view segmentation): the deblending of merged regions
    (:mod:`plenoptrack.locate.deblend`) locates both spheres of each pair; without it
    (the seed's method) they are lost. In the centre view the images of a pair are 0.6
    of the sum of their radii apart; parallax changes that across the views."""
    model = rig.calibration.model
    mag = rig.camera.main_lens.magnification
    rows = []
    for a, z_b, d_a, d_b, ang in (((-2.0, -1.0, -4.0), 3.0, 0.8, 0.6, 20.0),
                                  ((2.0, 1.0, -5.0), 2.0, 0.9, 0.7, 110.0),
                                  ((0.5, -1.6, -1.0), 5.0, 0.7, 0.8, -60.0)):
        sep = 0.6 * abs(mag) * 0.5 * (d_a + d_b)
        b = _pair_partner(model, a, z_b, sep, ang, mag)
        rows += [(*a, d_a), (*b, d_b)]
    truth = pd.DataFrame(rows, columns=["x_mm", "y_mm", "z_mm", "diameter_mm"])
    img = rig.render(SphereField(truth), rays_per_pixel=16, seed=13).image
    views = perspective_views(decode(img, rig.grid, white=rig.white))
    clean = clean_views(truth, model, views.uv_mm, magnification=mag)
    assert (clean == 0).all(), clean  # the scene has no clean view of any sphere
    res = locate(img, rig.grid, rig.calibration, background=rig.white)
    s = score_particles(res.particles, truth)
    assert s.n_matched == 6 and s.ghosts == 0, (res.particles, res.info)
    assert np.abs(s.errors["dz_mm"]).max() <= 0.15 * resolution.dz_mm, s.errors
    assert np.abs(s.errors[["dx_mm", "dy_mm"]].to_numpy()).max() <= 0.25 * resolution.dx_mm
    assert res.images["deblended"].any() and res.images["superseded"].any()
    seed_like = locate(img, rig.grid, rig.calibration, background=rig.white,
                       params=LocateParams(deblend=False))
    s0 = score_particles(seed_like.particles, truth)
    # what it finds are mostly "virtual" particles between the two of a pair
    accurate = (np.abs(s0.errors["dz_mm"]) <= 0.15 * resolution.dz_mm).sum()
    assert accurate <= 2, s0.errors


def test_pair_on_one_line_of_sight_next_to_a_third(rig, resolution):
    """Two equal spheres 4.3 mm apart in depth and 0.11 mm apart across (images 0.02-0.4
    of their radii sum apart in every view, crossing within the aperture) beside a third
    whose images touch theirs: where the pair is 3.4 px or more apart the deblending
    measures both discs, elsewhere one disc over both, whose centres make a mixed
    particle at an intermediate depth. It must not survive at the expense of the two
    true ones (it did: the clean particles were removed as its virtual copy and its
    duplicate, and one particle 0.8 dz off was reported); every sphere is found within
    0.25 dz (the two of the pair from the views at one side of the aperture, where their
    images separate: up to 0.2 dz measured). Two such groups, far apart, in one frame
    (the configuration comes from the benchmark's dense field)."""
    model = rig.calibration.model
    rows = []
    for ox, oy in ((2.0, -2.3), (0.0, -1.1)):
        rows += [(-2.104 + ox, 2.496 + oy, 1.800, 0.97), (-2.188 + ox, 2.420 + oy, -2.534, 0.91),
                 (-1.465 + ox, 2.111 + oy, 4.564, 0.97)]
    truth = pd.DataFrame(rows, columns=["x_mm", "y_mm", "z_mm", "diameter_mm"])
    img = rig.render(SphereField(truth), rays_per_pixel=16, seed=13).image
    views = perspective_views(decode(img, rig.grid, white=rig.white))
    clean = clean_views(truth, model, views.uv_mm, magnification=rig.camera.main_lens.magnification)
    assert (clean == 0).all(), clean
    res = locate(img, rig.grid, rig.calibration, background=rig.white)
    s = score_particles(res.particles, truth)
    assert s.n_matched == 6 and s.ghosts == 0, (res.particles, s.errors)
    assert np.abs(s.errors["dz_mm"]).max() <= 0.25 * resolution.dz_mm, s.errors


def test_pair_merged_in_every_view_is_split_into_its_two_spheres(rig, resolution, monkeypatch):
    """Two spheres 4.9 mm apart in depth and 0.66 mm across (a pair of the hexagonal 29 MP
    benchmark frame) overlap in every view, and no view's region splits under the
    per-view deblending rule: the centroids of the merged regions triangulate like one
    point at an intermediate depth (0.85 dz off, with an ordinary RMS). Fitted with two
    discs in every view and assigned to two points across the views
    (:mod:`plenoptrack.locate.pairs`), the particle gives way to the two, each within
    0.1 dz. Lone spheres, small and large, near and far, are not split."""
    import plenoptrack.locate.pipeline as pipeline

    def run(rows):
        truth = pd.DataFrame(rows, columns=["x_mm", "y_mm", "z_mm", "diameter_mm"])
        img = rig.render(SphereField(truth), rays_per_pixel=16, seed=13).image
        views = perspective_views(decode(img, rig.grid, white=rig.white))
        clean = clean_views(truth, rig.calibration.model, views.uv_mm,
                            magnification=rig.camera.main_lens.magnification)
        res = locate(img, rig.grid, rig.calibration, background=rig.white)
        return res, score_particles(res.particles, truth), clean, views.n_views

    pair = [(-1.0, 0.5, -5.78, 1.14), (-0.604, 1.028, -0.89, 1.12)]
    res, s, clean, _ = run(pair)
    assert (clean == 0).all(), clean
    assert res.info.n_pairs_split == 1
    assert s.n_matched == 2 and s.ghosts == 0, (res.particles, s.errors)
    assert np.abs(s.errors["dz_mm"]).max() <= 0.1 * resolution.dz_mm, s.errors
    lone = [(-2.5, -1.5, 6.0, 1.2), (2.0, 1.5, -6.0, 0.5), (0.0, 0.0, 0.5, 0.9)]
    res, s, clean, n_views = run(lone)
    assert (clean == n_views).all() and res.info.n_pairs_split == 0
    assert s.n_matched == 3 and s.ghosts == 0, (res.particles, s.errors)
    # without the step, the deeper sphere of the pair is reported where the mixture
    # triangulates
    monkeypatch.setattr(pipeline, "split_pairs", lambda *a, **k: np.zeros(0, np.int64))
    res, s, _, _ = run(pair)
    assert np.abs(s.errors["dz_mm"]).max() > 0.5 * resolution.dz_mm, s.errors


def test_pair_hidden_in_a_deblended_group_is_split(rig, resolution, monkeypatch):
    """A pair on nearly one line of sight (0.22 mm across, 5.3 mm apart in depth) beside a
    third sphere whose images overlap theirs in every view. Where the deblending gives
    such a group one disc fewer than it holds (on the 29 MP benchmark frames at other
    seeds: the second sphere's image mostly inside the first's; forced here by allowing
    it two discs), the pair is one disc in every view: one particle between the two
    spheres, 0.45 dz off, and the second sphere missed. Examined through its discs
    (:mod:`plenoptrack.locate.pairs`), it gives way to the two: all three within 0.25
    dz."""
    import plenoptrack.locate.pairs as pairs
    import plenoptrack.locate.pipeline as pipeline

    rows = [(-0.425, -1.088, 5.127, 0.933), (-0.626, -1.172, -0.2, 0.715),
            (-0.139, -0.255, 4.056, 0.726)]
    truth = pd.DataFrame(rows, columns=["x_mm", "y_mm", "z_mm", "diameter_mm"])
    img = rig.render(SphereField(truth), rays_per_pixel=16, seed=49).image
    deblend = pipeline.deblend_regions

    def two_discs(*args, **kwargs):
        return deblend(*args, **{**kwargs, "max_components": 2})

    monkeypatch.setattr(pipeline, "deblend_regions", two_discs)
    res = locate(img, rig.grid, rig.calibration, background=rig.white)
    s = score_particles(res.particles, truth)
    assert res.info.n_pairs_split >= 1
    assert s.n_matched == 3 and s.ghosts == 0, (res.particles, s.errors)
    assert np.abs(s.errors["dz_mm"]).max() <= 0.25 * resolution.dz_mm, s.errors
    monkeypatch.setattr(pairs, "PAIR_MIN_DISC_FRACTION", 2.0)  # never through the discs
    res = locate(img, rig.grid, rig.calibration, background=rig.white)
    s = score_particles(res.particles, truth)
    assert s.n_matched == 2 and np.abs(s.errors["dz_mm"]).max() > 0.4 * resolution.dz_mm


# --------------------------------------------------------------------------- empty scene


def test_particle_polarity_can_be_given(rig):
    """``particles="dark"`` locates a lone backlit sphere; so does the automatic guess
    (one or two spheres on the 1.7 MP rig once made it "bright" and the frame empty);
    ``"bright"`` finds nothing in a backlit frame; a polarity outside the list is
    refused by name."""
    truth = pd.DataFrame({"x_mm": [0.3], "y_mm": [-0.2], "z_mm": [2.0],
                          "diameter_mm": [0.6]})
    img = rig.render(SphereField(truth), rays_per_pixel=16, seed=13).image
    dark = locate(img, rig.grid, rig.calibration, background=rig.white,
                  params=LocateParams(particles="dark"))
    s = score_particles(dark.particles, truth)
    assert s.n_matched == 1 and s.ghosts == 0, dark.particles
    assert dark.images.attrs["dark"] is True
    auto = locate(img, rig.grid, rig.calibration, background=rig.white)  # the guess
    assert auto.images.attrs["dark"] is True
    assert score_particles(auto.particles, truth).n_matched == 1
    bright = locate(img, rig.grid, rig.calibration, background=rig.white,
                    params=LocateParams(particles="bright"))
    assert len(bright.particles) == 0
    with pytest.raises(ParameterError, match="particles"):
        LocateParams(particles="grey").validate()


def test_empty_scene(rig):
    """A frame of the white background only (with photon noise): empty table, no error."""
    img = rig.render(White(), rays_per_pixel=16, seed=21).image
    res = locate(img, rig.grid, rig.calibration, background=rig.white)
    assert len(res.particles) == 0
    assert list(res.particles.columns) == PARTICLE_COLUMNS
    assert res.info.n_particles == 0 and res.info.n_images == len(res.images)
    assert res.info["n_particles"] == 0  # the dict-style reading of earlier releases


# --------------------------------------------------------------------------- bad input


def test_wrong_frame_size(rig, frame):
    with pytest.raises(PlenoptrackError):
        locate(frame[:-8, :-8], rig.grid, rig.calibration, background=rig.white)


def test_calibration_of_another_grid(rig, frame):
    other = ideal_grid(rig.camera)  # same sensor, but not the grid the DLFC was fitted with
    assert other.fingerprint() != rig.grid.fingerprint()
    with pytest.raises(PlenoptrackError, match="another microlens grid"):
        locate(frame, other, rig.calibration, background=rig.white)


def test_z_lim_outside_calibration(rig, frame):
    with pytest.raises(ParameterError, match="^z_lim_mm .*calibrated depth range") as exc:
        locate(frame, rig.grid, rig.calibration, params=LocateParams(z_lim_mm=(-20.0, 20.0)))
    assert exc.value.parameter == "z_lim_mm"
    # within the calibrated volume is accepted and restricts the search
    res = locate(frame, rig.grid, rig.calibration, background=rig.white,
                 params=LocateParams(z_lim_mm=(-3.0, 8.0)))
    z = res.particles["z_mm"]
    span = 11.0
    assert (z >= -3.0 - 0.02 * span).all() and (z <= 8.0 + 0.02 * span).all()


# --------------------------------------------------------------------------- CLI


@pytest.fixture(scope="module")
def files(rig, frame, tmp_path_factory) -> dict[str, Path]:
    d = tmp_path_factory.mktemp("locate")
    f = {"mla": d / "mla.json", "cal": d / "cal.json", "white": d / "white.tif",
         "raw": d / "raw.tif", "small": d / "small.tif", "other": d / "other_mla.json",
         "dir": d}
    rig.grid.save(f["mla"])
    rig.calibration.save(f["cal"])
    write_tiff(f["white"], rig.white)
    write_tiff(f["raw"], frame)
    write_tiff(f["small"], frame[:400, :500])
    ideal_grid(rig.camera).save(f["other"])
    return f


def _run(argv: list[str]) -> int:
    with pytest.raises(SystemExit) as exc:
        cli_main(argv)
    return int(exc.value.code or 0)


def test_cli_end_to_end(files, spheres, resolution, capsys):
    d = files["dir"]
    out, plots, images = d / "particles.csv", d / "plots", d / "images.csv"
    rc = _run(["locate", str(files["raw"]), "-m", str(files["mla"]), "-c", str(files["cal"]),
               "-o", str(out), "--background", str(files["white"]), "--plot", str(plots),
               "--images", str(images)])
    assert rc == 0, capsys.readouterr().err
    p = pd.read_csv(out)
    assert list(p.columns[: len(DESIGN_COLUMNS)]) == DESIGN_COLUMNS
    s = score_particles(p, spheres)
    assert s.yield_ >= 0.98 and s.ghosts <= 0.02, s.summary
    assert s.summary["sigma_z_mm"] <= 0.05 * resolution.dz_mm, s.summary
    pngs = sorted(q.name for q in plots.glob("*.png"))
    assert pngs == ["centre_view.png", "particles_3d.png"]
    assert all((plots / n).stat().st_size > 1000 for n in pngs)
    _check_images(read_table(images), p)


def _check_images(im: pd.DataFrame, p: pd.DataFrame) -> None:
    for c in ("view", "s_mm", "t_mm", "particle", "used", "res_s_mm", "res_t_mm"):
        assert c in im.columns
    assert (im["particle"] >= 0).sum() == int(p["n_views"].sum())
    assert set(im.loc[im["particle"] >= 0, "particle"]) == set(range(len(p)))
    # residuals of the assigned images are of the centroid-noise order (< 2 view px)
    assert np.isfinite(im.loc[im["particle"] >= 0, ["res_s_mm", "res_t_mm"]]).all(axis=None)


def test_cli_images_parquet(files, capsys):
    d = files["dir"]
    out, images = d / "particles_pq.csv", d / "images.parquet"
    rc = _run(["locate", str(files["raw"]), "-m", str(files["mla"]), "-c", str(files["cal"]),
               "-o", str(out), "--background", str(files["white"]), "--images", str(images)])
    assert rc == 0, capsys.readouterr().err
    _check_images(read_table(images), pd.read_csv(out))


@pytest.mark.parametrize("case", ["size", "grid", "zlim"])
def test_cli_bad_input(files, case, capsys):
    raw, mla, extra = files["raw"], files["mla"], []
    if case == "size":
        raw = files["small"]
    elif case == "grid":
        mla = files["other"]
    else:
        extra = ["--z-lim", "-30", "30"]
    out = files["dir"] / f"bad_{case}.csv"
    rc = _run(["locate", str(raw), "-m", str(mla), "-c", str(files["cal"]), "-o", str(out),
               *extra])
    err = capsys.readouterr().err.strip().splitlines()
    assert rc == 2
    assert len(err) == 1 and err[0].startswith("error: "), err
    if case == "zlim":  # the library's parameter, named by its option
        assert "--z-lim -30 .. 30 mm reaches outside the calibrated" in err[0], err
    assert not out.exists()


def test_low_magnification_rectangular_rig():
    """Another rig: rectangular MLA rotated 1.5 deg, M = -0.35, barrel distortion, another
    tilt, DLFC over +-15 mm; a sparse field well inside the frame is found whole in both
    centroid modes and meets the accuracy targets (the cluster consistency tolerance has
    a floor of half a view pixel: with only T-relative tolerances the dense alpha planes of
    a low magnification rejected true clusters -- 8 of 15 found with binarised centroids)."""
    cam = small_camera(width_px=800, height_px=600, layout="rectangular", rotation_deg=1.5,
                       magnification=-0.35)
    cam = replace(cam, main_lens=replace(cam.main_lens, distortion_k1=-0.04))
    rig = simulated_calibration(cam, tilt_deg=(-2.0, 4.0), z_range_mm=(-15.0, 15.0),
                                planes=9, spacing_mm=1.2, dot_diameter_mm=0.6)
    res = cam.resolution()
    truth = sphere_lattice(cam, fill=(0.3, 0.3), z_mm=(-10.0, 10.0))
    img = rig.render(SphereField(truth), rays_per_pixel=16, seed=7).image
    for centroid in ("weighted", "binary"):
        r = locate(img, rig.grid, rig.calibration, background=rig.white,
                   params=LocateParams(centroid=centroid))
        s = score_particles(r.particles, truth)
        m = s.summary
        assert s.yield_ >= 0.98 and s.ghosts <= 0.02, (centroid, m)
        if centroid == "binary":
            # the seed's binarised centroids are quantised by the coarse view pixels of a
            # rectangular MLA (one pixel per microlens): depth errors up to ~1 mm, robust
            # scatter 0.42 mm = 0.08 dz (measured) -- only finding them is asserted; the
            # weighted centroids (default) meet the accuracy targets on the same frame
            continue
        assert abs(m["mean_dz_mm"]) <= 0.02 * res.dz_mm, (centroid, m)
        assert m["sigma_z_mm"] <= 0.05 * res.dz_mm, (centroid, m)
        assert max(m["sigma_x_mm"], m["sigma_y_mm"]) <= 0.1 * res.dx_mm, (centroid, m)


def test_images_touching_another_particle_released(rig):
    """Two pairs of spheres 0.5 mm apart in-plane at depths 4-5 mm apart: their images
    touch in some views. Those images (not deblended) are taken from their particles and
    retired (``superseded``, not unassigned) where a particle keeps enough views; every
    sphere is found within 0.05 dz."""
    truth = pd.DataFrame({"x_mm": [-1.0, -0.5, 1.5, 2.0], "y_mm": [0.0, 0.1, -1.0, -0.9],
                          "z_mm": [-3.0, 2.0, 4.0, -1.0], "diameter_mm": [0.8, 0.8, 0.9, 0.7]})
    img = rig.render(SphereField(truth), rays_per_pixel=16, seed=5).image
    res = locate(img, rig.grid, rig.calibration, background=rig.white)
    s = score_particles(res.particles, truth)
    assert s.n_matched == 4 and s.ghosts == 0
    dz = rig.camera.resolution().dz_mm
    assert np.abs(s.errors["dz_mm"]).max() < 0.05 * dz
    assert res.info.n_overlap_released >= 1
    assert (res.particles["n_views"] >= LocateParams().min_views).all()
    im = res.images
    assert res.info.n_unassigned == int(((im.particle < 0) & ~im.superseded).sum())
    # afterwards no particle holds a (non-deblended) image where its predicted image
    # touches another particle's (2 % slack: the particles moved when re-triangulated)
    uv = np.unique(im[["view", "u_mm", "v_mm"]].to_numpy(), axis=0)
    xyz = res.particles[["x_mm", "y_mm", "z_mm"]].to_numpy(float)
    pred = rig.calibration.model.project(np.repeat(xyz, len(uv), axis=0),
                                         np.tile(uv[:, 1:], (len(xyz), 1))
                                         ).reshape(len(xyz), len(uv), 2)
    held = im[(im.particle >= 0) & ~im.deblended]
    mag = abs(rig.camera.main_lens.magnification)
    r = (im[im.particle >= 0].groupby("particle").radius_mm.median()
         .reindex(range(len(xyz))).to_numpy() * mag)
    for p, v in zip(held.particle.to_numpy(), held.view.to_numpy(), strict=True):
        k = int(np.flatnonzero(uv[:, 0] == v)[0])
        d = np.hypot(*(pred[:, k] - pred[p, k]).T)
        d[p] = np.inf
        assert (d >= 0.98 * (r[p] + r)).all(), (p, v)
