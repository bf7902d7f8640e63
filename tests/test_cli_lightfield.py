"""``plenoptrack views``, ``refocus`` and ``focal-stack`` with and without optics.

Rig: the seed optics on a 480 x 360 px sensor, rendered by the simulator (white image and
a point source at z = -10 mm). Its microlens grid is calibrated through the CLI without a
camera (``mla calibrate white.tif -o mla.json``), so nothing carries optics unless a
calibration file (with the camera it was fitted with) is given. Verbs that need no
optics must then work and write pixel-only tables; depths need optics; a camera that
lives only in the calibration file is used. Results are compared with the library and
with the physics (a point is sharpest where the thin lens puts it).
"""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import numpy as np
import pandas as pd
import pytest
import tifffile
from _cli import fails, ok

from plenoptrack.cli import main
from plenoptrack.lightfield import (
    decode,
    perspective_views,
    refocus,
    shift_from_alpha,
    view_offsets,
)
from plenoptrack.lightfield.decode import effective_offsets
from plenoptrack.mla import MicrolensGrid

Z_POINT = -10.0  # mm from the nominal focal plane


@pytest.fixture(scope="module")
def rig(tmp_path_factory):
    """Folder with white.tif, raw.tif (point at Z_POINT), mla.json (no camera), cam.toml
    and cal.json (a thin-lens calibration, identity pose, carrying the camera)."""
    from plenoptrack.calibration.file import CalibrationFile
    from plenoptrack.calibration.models.thinlens import ThinLensModel
    from plenoptrack.simulate import PointSource, White, render, small_camera

    d = tmp_path_factory.mktemp("lf_optics")
    cam = small_camera(width_px=480, height_px=360)
    (d / "cam.toml").write_text(cam.to_toml())
    white = render(cam, White(), noise=False, rays_per_pixel=16).image
    tifffile.imwrite(d / "white.tif", white.astype(np.float32))
    raw = render(cam, PointSource(0.12, -0.08, Z_POINT), noise=False,
                 rays_per_pixel=16).image
    tifffile.imwrite(d / "raw.tif", raw.astype(np.float32))
    with pytest.raises(SystemExit) as exc:
        main(["mla", "calibrate", str(d / "white.tif"), "-o", str(d / "mla.json")])
    assert exc.value.code == 0
    grid = MicrolensGrid.load(d / "mla.json")
    assert grid.camera is None
    model = ThinLensModel(cam.optics, np.zeros(3), np.zeros(3),
                          np.array([[-1.0, 1.0], [-1.0, 1.0], [-12.0, 12.0]]))
    CalibrationFile(model, grid.fingerprint(), 0.8, 11, view_offsets(11),
                    camera=cam).save(d / "cal.json")
    return d, cam, grid


def views_of(d, grid, cam=None, samples1d=11):
    """The library's views of raw.tif (white-normalised), with ``cam`` as the optics."""
    return perspective_views(decode(d / "raw.tif", grid, samples1d=samples1d,
                                    white=d / "white.tif", camera=cam))


def tiff_desc(path: Path) -> dict:
    with tifffile.TiffFile(path) as tf:
        return json.loads(tf.pages[0].description)


def test_views_without_optics_write_pixel_tables(rig, capsys):
    d, _, grid = rig
    out = d / "views"
    ok(capsys, "views", d / "raw.tif", "-m", d / "mla.json", "-o", out, "--samples1d", 5)
    idx = pd.read_csv(out / "index.csv")
    assert list(idx.columns) == ["file", "u_px", "v_px"]
    np.testing.assert_array_equal(idx[["u_px", "v_px"]], view_offsets(5))
    meta = json.loads((out / "views.json").read_text())
    assert not any(key.endswith("_mm") for key in meta) and meta["optics"] is None
    v = perspective_views(decode(d / "raw.tif", grid, samples1d=5))
    assert (meta["x0_px"], meta["y0_px"], meta["step_px"]) == (v.x0_px, v.y0_px, v.step_px)
    assert (meta["n_rows"], meta["n_cols"]) == v.shape
    for m, f in enumerate(idx["file"]):
        np.testing.assert_array_equal(tifffile.imread(out / f), v.images[m])
    desc = tiff_desc(out / idx["file"][3])
    assert desc == {"u_px": float(idx["u_px"][3]), "v_px": float(idx["v_px"][3])}
    # --hex: lens table in pixels only
    ok(capsys, "views", d / "raw.tif", "-m", d / "mla.json", "-o", out, "--samples1d", 3,
       "--hex")
    lenses = pd.read_csv(out / "lenses.csv")
    assert list(lenses.columns) == ["i", "j", "x_px", "y_px"]
    np.testing.assert_allclose(lenses[["x_px", "y_px"]], grid.centres_px)


def test_refocus_by_alpha_and_shift_without_optics(rig, capsys):
    """alpha without optics is the pixel path with k := P: the description records
    shift_px = (1/alpha - 1)(P + 1), alpha, and no depth; the image is the library's."""
    d, _, grid = rig
    v = views_of(d, grid)
    assert not v.has_optics
    p = grid.pitch_px
    msg = ok(capsys, "refocus", d / "raw.tif", "-m", d / "mla.json", "--white",
             d / "white.tif", "--alpha", 0.99, "-o", d / "a.tif")
    assert "no optics" in msg
    desc = tiff_desc(d / "a.tif")
    assert desc["shift_px"] == pytest.approx((1 / 0.99 - 1) * (p + 1))
    assert desc["alpha"] == 0.99 and "z_mm" not in desc and "step_mm" not in desc
    np.testing.assert_array_equal(tifffile.imread(d / "a.tif"), refocus(v, 0.99))
    ok(capsys, "refocus", d / "raw.tif", "-m", d / "mla.json", "--white", d / "white.tif",
       "--shift-px", -7.5, "--supersample", 4, "-o", d / "s.tif")
    img = tifffile.imread(d / "s.tif")
    desc = tiff_desc(d / "s.tif")
    assert img.shape == ((v.shape[0] - 1) * 4 + 1, (v.shape[1] - 1) * 4 + 1)
    assert (desc["n_rows"], desc["n_cols"]) == img.shape
    assert desc["step_px"] == pytest.approx(v.step_px / 4) and desc["supersample"] == 4
    assert desc["shift_px"] == -7.5
    np.testing.assert_array_equal(img, refocus(v, shift_px=-7.5, supersample=4))


def test_focal_stack_by_shift_without_optics_finds_the_point(rig, capsys):
    """Over shift, the point at z = -10 mm is sharpest at the thin-lens shift with the
    rig's k = l_i / f_mu, scaled by the effective/nominal view-offset ratio (outer views
    see only the lit part of their footprint), within one plane step."""
    d, cam, grid = rig
    ok(capsys, "focal-stack", d / "raw.tif", "-m", d / "mla.json", "--white",
       d / "white.tif", "--shift-min", -12, "--shift-max", -4, "--n", 9, "-o",
       d / "stack.tif")
    tab = pd.read_csv(d / "stack.csv")
    assert list(tab.columns) == ["index", "shift_px", "alpha"]
    np.testing.assert_allclose(tab["shift_px"], np.linspace(-12, -4, 9))
    stack = tifffile.imread(d / "stack.tif")
    best = tab["shift_px"][int(np.argmax(np.nanmax(stack, axis=(1, 2))))]
    k = cam.optics.l_i / cam.microlens_array.focal_length_mm
    rad = 0.5 * cam.aperture_diameter_mm * cam.microlens_array.focal_length_mm / \
        cam.optics.l_i / cam.sensor.pixel_pitch_mm
    o = view_offsets(11)
    ratio = (effective_offsets(o, rad) * o).sum() / (o * o).sum()
    s_pred = ratio * shift_from_alpha(cam.optics.alpha_from_z(Z_POINT), k)
    assert abs(best - s_pred) <= 1.0
    desc = tiff_desc(d / "stack.tif")
    assert desc["planes"]["shift_px"] == pytest.approx(list(tab["shift_px"]))
    ok(capsys, "focal-stack", d / "raw.tif", "-m", d / "mla.json", "--alpha-min", 0.98,
       "--alpha-max", 1.02, "--n", 3, "-o", d / "stack_a.tif")
    tab = pd.read_csv(d / "stack_a.csv")
    assert list(tab.columns) == ["index", "shift_px", "alpha"]
    np.testing.assert_allclose(tab["shift_px"], (1 / tab["alpha"] - 1) * (grid.pitch_px + 1))


@pytest.mark.parametrize("args", [
    ["refocus", "--z-mm", "5", "-o", "{d}/x.tif"],
    ["focal-stack", "--z-min", "-5", "--z-max", "5", "-o", "{d}/x.tif"],
])
def test_depths_need_optics(rig, capsys, args):
    d, _, _ = rig
    before = set(d.iterdir())
    line = fails(capsys, args[0], d / "raw.tif", "-m", d / "mla.json",
                 *[a.format(d=d) for a in args[1:]], match="no camera description")
    assert "--camera" in line
    assert set(d.iterdir()) == before


def test_camera_only_in_the_calibration_file(rig, capsys):
    """-c supplies the optics: views get u, v in mm; refocus -c --alpha is the mm thin
    lens and records z; focal-stack -c over z refocuses through the calibration, each
    plane equal to refocus -c --z-mm, sharpest at the point's depth, with the
    equivalent shift of the thin lens."""
    d, cam, grid = rig
    cal = d / "cal.json"
    out = d / "views_c"
    ok(capsys, "views", d / "raw.tif", "-m", d / "mla.json", "-c", cal, "-o", out,
       "--samples1d", 5)
    idx = pd.read_csv(out / "index.csv")
    assert list(idx.columns) == ["file", "u", "v", "u_px", "v_px"]
    np.testing.assert_allclose(idx["u"], -idx["u_px"] * cam.uv_per_pixel_mm, atol=1e-12)
    meta = json.loads((out / "views.json").read_text())
    assert meta["optics"] == str(cal) and meta["step_mm"] > 0

    ok(capsys, "refocus", d / "raw.tif", "-m", d / "mla.json", "-c", cal, "--alpha", 0.99,
       "--white", d / "white.tif", "-o", d / "ca.tif")
    desc = tiff_desc(d / "ca.tif")
    assert desc["z_mm"] == pytest.approx(cam.optics.z_from_alpha(0.99))
    v = views_of(d, grid, cam)
    np.testing.assert_array_equal(tifffile.imread(d / "ca.tif"), refocus(v, 0.99))

    zs = np.linspace(-12.0, -8.0, 5)
    ok(capsys, "focal-stack", d / "raw.tif", "-m", d / "mla.json", "-c", cal, "--white",
       d / "white.tif", "--z-min", -12, "--z-max", -8, "--dz", 1, "-o", d / "cstack.tif")
    tab = pd.read_csv(d / "cstack.csv")
    assert list(tab.columns) == ["index", "z_mm"]
    np.testing.assert_allclose(tab["z_mm"], zs)
    desc = tiff_desc(d / "cstack.tif")
    grid = desc["grid"]
    assert desc["z_frame"] == "target (calibration)" and grid["step_mm"] > 0
    stack = tifffile.imread(d / "cstack.tif")
    assert stack.shape == (5, grid["n_rows"], grid["n_cols"])
    assert int(np.argmax(np.nanmax(stack, axis=(1, 2)))) == 2  # z = -10 mm
    msg = ok(capsys, "refocus", d / "raw.tif", "-m", d / "mla.json", "-c", cal, "--white",
             d / "white.tif", "--z-mm", -10, "-o", d / "cz.tif")
    assert "thinlens calibration" in msg
    np.testing.assert_array_equal(tifffile.imread(d / "cz.tif"), stack[2])
    assert tiff_desc(d / "cz.tif")["grid"] == grid
    fails(capsys, "focal-stack", d / "raw.tif", "-m", d / "mla.json", "-c", cal, "--z-min",
          -30, "--z-max", 0, "-o", d / "bad.tif", match="outside the calibrated depth range")
    assert not (d / "bad.tif").exists()


def test_usage_errors(rig, capsys):
    d, _, _ = rig
    base = ["refocus", d / "raw.tif", "-m", d / "mla.json", "-o", d / "u.tif"]
    fails(capsys, *base, "--alpha", 1, "--shift-px", 0, match="exactly one of")
    fails(capsys, *base, "--shift-px", 0, "--supersample", 0, match="--supersample")
    fails(capsys, "focal-stack", d / "raw.tif", "-m", d / "mla.json", "--shift-min", 0,
          "--z-max", 1, "-o", d / "u.tif", match="--shift-min and --shift-max")
    assert not (d / "u.tif").exists()


def test_cli_module_imports_only_light_modules():
    """``plenoptrack --help`` loads every verb module: this one must not pull in numpy,
    pandas, tifffile or the numba-compiled light-field package at import."""
    code = (
        "import sys, types, pathlib, plenoptrack\n"
        "pkg = types.ModuleType('plenoptrack.cli')\n"  # skip cli/__init__ (other verbs)
        "pkg.__path__ = [str(pathlib.Path(plenoptrack.__file__).parent / 'cli')]\n"
        "sys.modules['plenoptrack.cli'] = pkg\n"
        "import plenoptrack.cli.lightfield\n"
        "heavy = [m for m in ('numpy', 'pandas', 'tifffile', 'numba', "
        "'plenoptrack.lightfield') if m in sys.modules]\n"
        "print(','.join(heavy))\n")
    r = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True,
                       timeout=60)
    assert r.returncode == 0, r.stderr
    assert r.stdout.strip() == ""
    from plenoptrack.cli import lightfield as cli_lf
    from plenoptrack.lightfield.decode import DEFAULT_SAMPLES1D

    assert cli_lf.DEFAULT_SAMPLES1D == DEFAULT_SAMPLES1D
