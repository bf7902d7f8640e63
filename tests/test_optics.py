"""Optics given once travel with the data (issue: a real camera's first hour).

A rig with a 50 mm f/2.8 main lens (the seed's second camera used a 50 mm lens; its
micro-images, 13.3 px across a 14 px hexagonal pitch, nearly fill their cells) is made and
calibrated through the command line as a user would: the camera file is given once, to
``calibrate fit``, and every later verb takes the optics from the calibration file or the
MLA file. Each joint is tested: camera only in the calibration file, only in the MLA file,
in both and disagreeing, in neither. The library test shows that ``locate``'s optics
defaults come from the camera: the old fixed defaults (105 mm, f/4) lose particles.
"""

from __future__ import annotations

import json
from dataclasses import replace

import numpy as np
import pandas as pd
import pytest
from _cli import fails, ok, run, sh
from _scenes import sphere_lattice

from plenoptrack.camera import Camera, choose_camera
from plenoptrack.errors import PlenoptrackError
from plenoptrack.evaluate import score_particles, simulated_calibration
from plenoptrack.locate import LocateParams, locate
from plenoptrack.simulate import SphereField, small_camera

SPACING = 0.8


def camera_50mm(**kw) -> Camera:
    cam = small_camera(**kw)
    return replace(cam, main_lens=replace(cam.main_lens, focal_length_mm=50.0, f_number=2.8,
                                          distortion_k1=0.05))


# --------------------------------------------------------------------------- library


def test_choose_camera_precedence_and_disagreement():
    a = camera_50mm()
    b = replace(a, main_lens=replace(a.main_lens, f_number=4.0))
    assert choose_camera(None, [(None, "cal.json"), (a, "mla.json")]) == (a, "mla.json")
    assert choose_camera(None, [(a, "cal.json"), (a, "mla.json")]) == (a, "cal.json")
    assert choose_camera(b, [(a, "cal.json"), (a, "mla.json")], explicit_source="c.toml") \
        == (b, "c.toml")
    assert choose_camera(None, [(None, "cal.json"), (None, "mla.json")]) == (None, None)
    with pytest.raises(PlenoptrackError, match=r"cal.json and mla.json disagree on the "
                       r"camera's \[main_lens\] f_number: 2.8 vs 4.0"):
        choose_camera(None, [(a, "cal.json"), (b, "mla.json")])
    # a field set in one camera only is no disagreement
    c = replace(a, main_lens=replace(a.main_lens, f_number=None))
    assert a.differences(c) == [] and choose_camera(None, [(c, "x"), (a, "y")])[0] is c


@pytest.fixture(scope="module")
def rig50():
    """800 x 600 rig, 50 mm f/2.8, k1 = 0.05, tilt (3, -2), DLFC over z = -8 .. 8 mm."""
    return simulated_calibration(camera_50mm(width_px=800, height_px=600),
                                 tilt_deg=(3.0, -2.0), z_range_mm=(-8.0, 8.0), planes=9)


def test_white_image_of_a_matched_rig_gives_the_true_pitch(rig50):
    """Micro-images 13.3 px across a 14 px pitch: the first spectral order is 3x weaker
    than the second (pitch / sqrt(3)), which was taken for the lattice (8.1 px)."""
    g = rig50.grid
    assert g.layout == "hexagonal"
    assert g.pitch_px == pytest.approx(14.0575, abs=0.002)
    assert abs(g.rotation_deg) < 0.01
    assert g.meta["residual_rms_px"] < 0.05


def test_locate_optics_defaults_come_from_the_camera(rig50):
    truth = sphere_lattice(rig50.camera, fill=(0.4, 0.35), z_mm=(-6.0, 6.0))
    frame = rig50.render(SphereField(truth), rays_per_pixel=16, seed=7).image

    def run_with(**kw):
        return locate(frame, rig50.grid, rig50.calibration, background=rig50.white,
                      params=LocateParams(**kw))

    default = run_with()
    assert default.info.optics == {"focal_length_mm": 50.0, "f_number": 2.8,
                                   "magnification": -0.5}
    explicit = run_with(focal_length_mm=50.0, f_number=2.8, magnification=-0.5)
    pd.testing.assert_frame_equal(default.particles, explicit.particles)
    good = score_particles(default.particles, truth)
    assert good.yield_ == 1.0 and good.ghosts == 0.0
    dz = rig50.camera.resolution().dz_mm
    assert good.summary["sigma_z_mm"] < 0.05 * dz
    # the seed's lens (the old fixed defaults): wrong clustering planes, particles lost
    old = score_particles(run_with(focal_length_mm=105.0, f_number=4.0).particles, truth)
    assert old.n_matched < good.n_matched


def test_locate_params_refuse_impossible_optics():
    with pytest.raises(PlenoptrackError, match="magnification must be negative"):
        LocateParams(magnification=0.5).validate()
    with pytest.raises(PlenoptrackError, match="f_number must be positive"):
        LocateParams(f_number=-1.0).validate()
    cam = camera_50mm()
    bare = replace(cam, main_lens=replace(cam.main_lens, f_number=None))
    with pytest.raises(PlenoptrackError, match=r"\[main_lens\] f_number"):
        LocateParams().with_optics(bare)
    assert LocateParams(f_number=2.0).with_optics(bare).f_number == 2.0


# --------------------------------------------------------------------------- CLI joints


@pytest.fixture(scope="module")
def chain(tmp_path_factory):
    """A 640 x 480 50 mm f/2.8 rig made through the CLI; the camera is given only to
    ``calibrate fit``. Also: an MLA file carrying the camera, one carrying a camera that
    disagrees (f/4), and a calibration file without a camera (as written before)."""
    d = tmp_path_factory.mktemp("optics")

    sh("simulate", "camera", "-o", d / "cam.toml", "--width-px", 640, "--height-px", 480,
       "--focal-length-mm", 50, "--f-number", 2.8, "--distortion-k1", 0.05)
    cam = Camera.from_toml(d / "cam.toml")
    bad = replace(cam, main_lens=replace(cam.main_lens, f_number=4.0))
    (d / "cam_f4.toml").write_text(bad.to_toml())
    sh("simulate", "white", "-c", d / "cam.toml", "-o", d / "white.tif",
       "--rays-per-pixel", 16, "--no-noise")
    sh("mla", "calibrate", d / "white.tif", "-o", d / "mla.json")
    sh("mla", "calibrate", d / "white.tif", "--camera", d / "cam.toml", "-o", d / "mla_cam.json")
    sh("mla", "calibrate", d / "white.tif", "--camera", d / "cam_f4.toml", "-o",
       d / "mla_f4.json")
    sh("simulate", "targets", "-c", d / "cam.toml", "-o", d / "cards", "--z-mm", -8, 8,
       "--planes", 7, "--spacing-mm", SPACING, "--dot-diameter-mm", 0.4, "--tilt-deg", 3, -2,
       "--rays-per-pixel", 16)
    sh("calibrate", "fit", d / "cards" / "targets.csv", "-m", d / "mla.json", "--camera",
       d / "cam.toml", "--spacing-mm", SPACING, "--white", d / "white.tif", "-o",
       d / "cal.json", "--no-heldout")
    raw = json.loads((d / "cal.json").read_text())
    raw.pop("camera")
    (d / "cal_nocam.json").write_text(json.dumps(raw))
    sh("simulate", "dots", "-c", d / "cam.toml", "-o", d / "held.tif", "--z-mm", 3,
       "--spacing-mm", SPACING, "--dot-diameter-mm", 0.4, "--tilt-deg", 3, -2,
       "--rays-per-pixel", 16, "--seed", 77)
    sh("simulate", "particles", "-c", d / "cam.toml", "-n", 14, "--diameter-mm", 0.5, 1.0,
       "--z-lim", -6, 6, "-o", d / "frame.tif", "--tilt-deg", 3, -2, "--rays-per-pixel", 16,
       "--seed", 5)
    return d


@pytest.fixture(scope="module")
def reference(chain):
    """``locate`` and ``calibrate check`` with the camera only in the calibration file
    (written to p_cal.csv and dots.csv) and their output lines."""
    d = chain

    sh("calibrate", "check", d / "cal.json", d / "held.tif", "--z-mm", 3, "-m", d / "mla.json",
       "--white", d / "white.tif", "-o", d / "dots.csv")
    sh("locate", d / "frame.tif", "-m", d / "mla.json", "-c", d / "cal.json", "--background",
       d / "white.tif", "-o", d / "p_cal.csv")
    return pd.read_csv(d / "p_cal.csv"), pd.read_csv(d / "dots.csv")


@pytest.fixture(scope="module")
def darkened(chain):
    """The frame, white image, held-out card and target cards recorded with a 300-count
    offset with fixed-pattern noise (``*_d.tif``, ``cards_d/``), and the dark frame."""
    import tifffile

    from plenoptrack.io import read_image

    d = chain
    rng = np.random.default_rng(1)
    shape = read_image(d / "frame.tif").shape
    dark = np.round(300.0 + rng.normal(0.0, 5.0, shape)).clip(0).astype(np.uint16)
    tifffile.imwrite(d / "dark.tif", dark)
    for name in ("frame", "white", "held"):
        img = read_image(d / f"{name}.tif")
        tifffile.imwrite(d / f"{name}_d.tif", (img + dark).astype(np.uint16))
    cards = pd.read_csv(d / "cards" / "targets.csv")
    (d / "cards_d").mkdir(exist_ok=True)
    for f in cards.file:
        img = read_image(d / "cards" / f)
        tifffile.imwrite(d / "cards_d" / f, (img + dark).astype(np.uint16))
    cards.to_csv(d / "cards_d" / "targets.csv", index=False)
    return d


def test_calibration_file_keeps_the_camera_it_was_fitted_with(chain):
    cal = json.loads((chain / "cal.json").read_text())
    assert Camera.from_dict(cal["camera"]) == Camera.from_toml(chain / "cam.toml")
    assert json.loads((chain / "mla.json").read_text())["camera"] is None
    # the three MLA files hold one lattice: the camera does not change the grid
    fps = {json.loads((chain / f).read_text())["fingerprint"]
           for f in ("mla.json", "mla_cam.json", "mla_f4.json")}
    assert len(fps) == 1


def test_camera_only_in_the_calibration_file(chain, reference, capsys):
    d = chain
    p, t = reference
    dz = Camera.from_toml(d / "cam.toml").resolution().dz_mm
    assert len(t) >= 16 and np.sqrt(np.mean(t.dz_mm ** 2)) <= 0.04 * dz
    out = ok(capsys, "locate", d / "frame.tif", "-m", d / "mla.json", "-c", d / "cal.json",
             "-o", d / "p_nobg.csv")
    assert "F 50 mm f/2.8, M -0.5" in out
    s = score_particles(p, pd.read_csv(d / "frame_truth.csv"))
    assert s.n_matched >= 8 and s.ghosts == 0.0
    assert s.summary["sigma_z_mm"] <= 0.05 * dz
    ok(capsys, "refocus", d / "frame.tif", "-m", d / "mla.json", "-c", d / "cal.json",
       "--z-mm", 2, "-o", d / "ref_cal.tif")
    ok(capsys, "views", d / "frame.tif", "-m", d / "mla.json", "-c", d / "cal.json",
       "-o", d / "views_cal")
    index = pd.read_csv(d / "views_cal" / "index.csv")
    assert {"u", "v", "u_px", "v_px"} <= set(index.columns)


def test_camera_only_in_the_mla_file_gives_the_same_particles(chain, reference, capsys):
    d = chain
    ok(capsys, "locate", d / "frame.tif", "-m", d / "mla_cam.json", "-c",
       d / "cal_nocam.json", "--background", d / "white.tif", "-o", d / "p_mla.csv")
    pd.testing.assert_frame_equal(pd.read_csv(d / "p_mla.csv"), reference[0])
    ok(capsys, "calibrate", "check", d / "cal_nocam.json", d / "held.tif", "--z-mm", 3,
       "-m", d / "mla_cam.json", "-o", d / "dots_mla.csv")


def test_lens_options_override_and_default_to_the_camera(chain, reference, capsys):
    d = chain
    ok(capsys, "locate", d / "frame.tif", "-m", d / "mla.json", "-c", d / "cal.json",
       "--background", d / "white.tif", "--focal-length-mm", 50, "--f-number", 2.8,
       "--magnification", -0.5, "-o", d / "p_true.csv")
    pd.testing.assert_frame_equal(pd.read_csv(d / "p_true.csv"), reference[0])
    out = ok(capsys, "locate", d / "frame.tif", "-m", d / "mla.json", "-c", d / "cal.json",
             "--background", d / "white.tif", "--f-number", 4, "-o", d / "p_f4.csv")
    assert "F 50 mm f/4, M -0.5" in out


def test_cameras_that_disagree(chain, reference, capsys):
    d = chain
    line = fails(capsys, "locate", d / "frame.tif", "-m", d / "mla_f4.json", "-c",
                 d / "cal.json", "-o", d / "x.csv", match="disagree")
    assert str(d / "cal.json") in line and str(d / "mla_f4.json") in line
    assert "[main_lens] f_number" in line
    assert not (d / "x.csv").exists()
    fails(capsys, "calibrate", "check", d / "cal.json", d / "held.tif", "--z-mm", 3, "-m",
          d / "mla_f4.json", "-o", d / "x.csv", match="[main_lens] f_number")
    fails(capsys, "views", d / "frame.tif", "-m", d / "mla_f4.json", "-c", d / "cal.json",
          "-o", d / "x_views", match="disagree")
    # --camera settles it (and overrides both files)
    ok(capsys, "locate", d / "frame.tif", "-m", d / "mla_f4.json", "-c", d / "cal.json",
       "--camera", d / "cam.toml", "--background", d / "white.tif", "-o", d / "p_cam.csv")
    pd.testing.assert_frame_equal(pd.read_csv(d / "p_cam.csv"), reference[0])
    # a --camera that differs from the calibration's is used, with a warning
    code, out, err = run(capsys, "locate", d / "frame.tif", "-m", d / "mla.json", "-c",
                         d / "cal.json", "--camera", d / "cam_f4.toml", "-o", d / "p_w.csv")
    assert code == 0 and "warning:" in err and "[main_lens] f_number" in err


def test_no_camera_anywhere(chain, capsys):
    d = chain
    fails(capsys, "locate", d / "frame.tif", "-m", d / "mla.json", "-c", d / "cal_nocam.json",
          "-o", d / "x.csv", match="no camera description")
    fails(capsys, "calibrate", "check", d / "cal_nocam.json", d / "held.tif", "--z-mm", 3,
          "-m", d / "mla.json", "-o", d / "x.csv", match="no camera description")
    fails(capsys, "calibrate", "fit", d / "cards" / "targets.csv", "-m", d / "mla.json",
          "--spacing-mm", SPACING, "-o", d / "x.json", match="no camera description")
    # views and refocusing by alpha or shift need no optics
    ok(capsys, "views", d / "frame.tif", "-m", d / "mla.json", "-o", d / "views_px")
    index = pd.read_csv(d / "views_px" / "index.csv")
    assert {"file", "u_px", "v_px"} <= set(index.columns)
    assert "u" not in index.columns or index["u"].isna().all()
    ok(capsys, "refocus", d / "frame.tif", "-m", d / "mla.json", "--alpha", 1.0, "-o",
       d / "ref_px.tif")
    fails(capsys, "refocus", d / "frame.tif", "-m", d / "mla.json", "--z-mm", 1.0, "-o",
          d / "x.tif", match="camera")


def test_dark_frame_wherever_a_white_image_goes(darkened, reference, capsys):
    """Given the dark frame, locate and calibrate check on the offset images give what
    the offset-free images give."""
    d = darkened
    ok(capsys, "locate", d / "frame_d.tif", "-m", d / "mla.json", "-c", d / "cal.json",
       "--background", d / "white_d.tif", "--dark", d / "dark.tif", "-o", d / "p_dark.csv")
    pd.testing.assert_frame_equal(pd.read_csv(d / "p_dark.csv"), reference[0], rtol=1e-4,
                                  atol=1e-6)
    ok(capsys, "calibrate", "check", d / "cal.json", d / "held_d.tif", "--z-mm", 3, "-m",
       d / "mla.json", "--white", d / "white_d.tif", "--dark", d / "dark.tif", "-o",
       d / "dots_dark.csv")
    a, b = pd.read_csv(d / "dots_dark.csv"), reference[1]
    assert len(a) == len(b)
    np.testing.assert_allclose(a.z_mm, b.z_mm, atol=1e-4)


def test_calibrate_fit_subtracts_the_dark_frame(darkened, capsys):
    d = darkened
    ok(capsys, "calibrate", "fit", d / "cards_d" / "targets.csv", "-m", d / "mla.json",
       "--camera", d / "cam.toml", "--spacing-mm", SPACING, "--white", d / "white_d.tif",
       "--dark", d / "dark.tif", "-o", d / "cal_dark.json", "--no-heldout")
    a = json.loads((d / "cal_dark.json").read_text())["model"]["params"]["polynomial"]
    b = json.loads((d / "cal.json").read_text())["model"]["params"]["polynomial"]
    np.testing.assert_allclose(np.asarray(a["coef"]), np.asarray(b["coef"]), rtol=1e-3,
                               atol=1e-7)


def test_theory_takes_the_optics_from_the_files(chain, capsys):
    d = chain
    want = Camera.from_toml(d / "cam.toml").resolution()
    got = json.loads(ok(capsys, "theory", "-c", d / "cal.json", "--json"))
    assert got["dz_mm"] == pytest.approx(want.dz_mm) and got["image_f_number"] == 4.2
    got = json.loads(ok(capsys, "theory", "-m", d / "mla_f4.json", "--json"))
    assert got["image_f_number"] == pytest.approx(75.0 / 12.5)  # l_i / D at f/4
    fails(capsys, "theory", "-c", d / "cal.json", "-m", d / "mla_f4.json", match="disagree")
    fails(capsys, "theory", "-m", d / "mla.json", match="theory needs")


def test_fit_warns_when_camera_and_mla_file_differ(chain, capsys):
    """The calibration keeps --camera's optics; later verbs given both files would be
    refused, so fit says so at once."""
    d = chain
    code, out, err = run(capsys, "calibrate", "fit", d / "cards" / "targets.csv", "-m",
                         d / "mla_f4.json", "--camera", d / "cam.toml", "--spacing-mm",
                         SPACING, "-o", d / "cal_w.json", "--no-heldout", "--method",
                         "thinlens")
    assert code == 0, err
    assert "warning:" in err and "[main_lens] f_number" in err and "need --camera" in err
    cal = json.loads((d / "cal_w.json").read_text())
    assert cal["camera"]["main_lens"]["f_number"] == 2.8
