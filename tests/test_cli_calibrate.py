"""``plenoptrack calibrate fit|check`` and ``refocus -c`` end to end, through the CLI.

Rig: seed optics on 480 x 360 px, k1 = 0.05, cards 0.8 / 0.4 mm tilted (3, -2) deg at
Z = -10 .. 10 mm (6 planes); a held-out card at Z = 3 mm with a new noise seed. The whole
chain runs as a user would: ``simulate camera|white|targets|dots``, ``mla calibrate``,
``calibrate fit --report``, ``calibrate check``, ``refocus -c``; results are compared with
the simulator's truth tables. Bad inputs exit 2 with one ``error: ...`` line.
"""

from __future__ import annotations

import json

import numpy as np
import pandas as pd
import pytest
from _cli import fails, ok, sh

from plenoptrack.camera import Camera

SPACING = 0.8


@pytest.fixture(scope="module")
def chain(tmp_path_factory):
    """Simulate a rig, calibrate it through the CLI; returns the folder."""
    d = tmp_path_factory.mktemp("cli_cal")
    sh("simulate", "camera", "-o", d / "cam.toml", "--width-px", 480, "--height-px", 360,
       "--distortion-k1", 0.05)
    sh("simulate", "white", "-c", d / "cam.toml", "-o", d / "white.tif",
       "--rays-per-pixel", 16, "--no-noise")
    sh("mla", "calibrate", d / "white.tif", "--camera", d / "cam.toml", "-o", d / "mla.json")
    sh("simulate", "targets", "-c", d / "cam.toml", "-o", d / "cards", "--z-mm", -10, 10,
       "--planes", 6, "--spacing-mm", SPACING, "--dot-diameter-mm", 0.4, "--tilt-deg", 3, -2,
       "--rays-per-pixel", 16)
    sh("simulate", "dots", "-c", d / "cam.toml", "-o", d / "held.tif", "--z-mm", 3,
       "--spacing-mm", SPACING, "--dot-diameter-mm", 0.4, "--tilt-deg", 3, -2,
       "--rays-per-pixel", 16, "--seed", 77)
    sh("calibrate", "fit", d / "cards" / "targets.csv", "-m", d / "mla.json", "--spacing-mm",
       SPACING, "-o", d / "cal.json", "--white", d / "white.tif", "--report", d / "rep")
    return d


def test_fit_writes_calibration_and_report(chain):
    cal = json.loads((chain / "cal.json").read_text())
    assert cal["format"] == "plenoptrack.calibration" and cal["method"] == "dlfc"
    assert cal["order"] == 3 and cal["spacing_mm"] == SPACING
    assert cal["mla_fingerprint"] == json.loads((chain / "mla.json").read_text())["fingerprint"]
    assert len(cal["model"]["params"]["polynomial"]["coef"]) == 56
    rep = chain / "rep"
    for name in ("residuals_by_depth.csv", "residuals_by_view.csv", "heldout_errors.csv",
                 "summary.json", "observations.csv", "residuals.png"):
        assert (rep / name).stat().st_size > 0, name
    by_depth = pd.read_csv(rep / "residuals_by_depth.csv")
    np.testing.assert_allclose(by_depth.Z_mm, np.linspace(-10, 10, 6))
    held = pd.read_csv(rep / "heldout_errors.csv")
    assert len(held) == 4  # interior planes
    s = json.loads((rep / "summary.json").read_text())
    res = Camera.from_toml(chain / "cam.toml").resolution()
    assert s["heldout_rms_z_mm"] <= 0.04 * res.dz_mm
    assert max(s["heldout_rms_x_mm"], s["heldout_rms_y_mm"]) <= 0.15 * res.dx_mm


def test_check_triangulates_held_out_card_against_truth(chain, capsys):
    out = ok(capsys, "calibrate", "check", chain / "cal.json", chain / "held.tif", "--z-mm", 3,
             "-m", chain / "mla.json", "-o", chain / "dots.csv", "--white", chain / "white.tif")
    assert "RMS error" in out
    t = pd.read_csv(chain / "dots.csv")
    assert {"x_mm", "y_mm", "z_mm", "n_views"} <= set(t.columns)
    assert len(t) >= 16 and t.n_views.min() >= 5
    res = Camera.from_toml(chain / "cam.toml").resolution()
    # against the simulator's truth (target frame), by nearest truth dot in x, y after the
    # whole-spacing shift between the calibration's origin and the simulator's
    truth = pd.read_csv(chain / "held_dots.csv")
    xy_t = truth[["x_mm", "y_mm"]].to_numpy()
    xy = t[["x_mm", "y_mm"]].to_numpy()
    shifts = []
    for p in xy:
        q = xy_t[np.argmin(np.hypot(*(xy_t - p).T))]
        shifts.append(np.rint((q - p) / SPACING))
    shift = np.median(np.array(shifts), axis=0)
    assert (np.array(shifts) == shift).all()
    xy_true = xy + shift * SPACING
    d = np.array([xy_t[np.argmin(np.hypot(*(xy_t - p).T))] for p in xy_true]) - xy
    ez = t.z_mm.to_numpy() - 3.0
    assert np.sqrt(np.mean(ez**2)) <= 0.04 * res.dz_mm
    assert np.sqrt(np.mean(d**2, axis=0)).max() <= 0.15 * res.dx_mm
    # the table's own error columns agree
    np.testing.assert_allclose(t.dz_mm, ez, atol=1e-9)


def test_refocus_through_calibration(chain, capsys):
    out = ok(capsys, "refocus", chain / "held.tif", "-m", chain / "mla.json", "-o",
             chain / "ref.tif", "-c", chain / "cal.json", "--z-mm", 3, "--white",
             chain / "white.tif")
    assert "dlfc calibration" in out
    import tifffile

    img = tifffile.imread(chain / "ref.tif")  # NaN where no light arrives (field border)
    assert img.ndim == 2 and np.isfinite(img).mean() > 0.8
    # a sharp dark-dot card: a bimodal image with dark dots well below the card level
    v = img[np.isfinite(img)]
    assert np.quantile(v, 0.02) < 0.3 * np.median(v)


def test_bad_inputs_exit_2_with_one_line(chain, capsys, tmp_path):
    d = chain
    base = ["calibrate", "fit", d / "cards" / "targets.csv", "-m", d / "mla.json",
            "--spacing-mm", SPACING, "-o", tmp_path / "x.json"]
    fails(capsys, *base, "--method", "poly", match="--method must be one of")
    fails(capsys, *base, "--order", 7, match="--order must be 1-4")
    fails(capsys, *base, "--centroid", "peak", match="--centroid")
    assert not (tmp_path / "x.json").exists()
    # a calibration used with another MLA file
    m = json.loads((d / "mla.json").read_text())
    m["origin_px"] = [m["origin_px"][0] + 0.5, m["origin_px"][1]]
    m.pop("fingerprint", None)
    (tmp_path / "other_mla.json").write_text(json.dumps(m))
    line = fails(capsys, "calibrate", "check", d / "cal.json", d / "held.tif", "--z-mm", 3,
                 "-m", tmp_path / "other_mla.json", "-o", tmp_path / "dots.csv",
                 match="another microlens grid")
    assert str(d / "cal.json") in line
    fails(capsys, "refocus", d / "held.tif", "-m", tmp_path / "other_mla.json", "-o",
          tmp_path / "r.tif", "-c", d / "cal.json", "--z-mm", 3, match="another microlens grid")
    # refocus outside the calibrated depth range
    fails(capsys, "refocus", d / "held.tif", "-m", d / "mla.json", "-o", tmp_path / "r.tif",
          "-c", d / "cal.json", "--z-mm", 25, match="outside the calibrated depth range")
    assert not (tmp_path / "r.tif").exists()
    # too few planes for the order
    man = tmp_path / "few.csv"
    rows = pd.read_csv(d / "cards" / "targets.csv").iloc[:3]
    rows["file"] = [str(d / "cards" / f) for f in rows.file]
    rows.to_csv(man, index=False)
    fails(capsys, "calibrate", "fit", man, "-m", d / "mla.json", "--spacing-mm", SPACING,
          "-o", tmp_path / "x.json", match="needs more than 4 target depths")
    # a manifest naming a missing image
    (tmp_path / "bad.csv").write_text("file,z_mm\nnope.tif,1\n")
    line = fails(capsys, "calibrate", "fit", tmp_path / "bad.csv", "-m", d / "mla.json",
                 "--spacing-mm", SPACING, "-o", tmp_path / "x.json", match="does not exist")
    assert str(tmp_path / "bad.csv") in line
    # not a calibration file
    fails(capsys, "calibrate", "check", d / "mla.json", d / "held.tif", "--z-mm", 3, "-m",
          d / "mla.json", "-o", tmp_path / "dots.csv", match="not a plenoptrack calibration")
    fails(capsys, *base, "--spacing-mm", -1, match="--spacing-mm must be positive")


def test_fit_vdw_and_thinlens_methods_from_the_cli(chain, capsys, tmp_path):
    for method in ("thinlens", "vdw"):
        out = ok(capsys, "calibrate", "fit", chain / "cards" / "targets.csv", "-m",
                 chain / "mla.json", "--spacing-mm", SPACING, "-o", tmp_path / f"{method}.json",
                 "--white", chain / "white.tif", "--method", method, "--no-heldout")
        assert out.startswith(f"{method}:")
        cal = json.loads((tmp_path / f"{method}.json").read_text())
        assert cal["method"] == method
        assert cal["order"] == (None if method == "thinlens" else 3)
