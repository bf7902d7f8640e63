"""Depth from focus (``locate.focus``, Hall (2019) Chapter IV.A) against simulated truth.

Two calibrated rigs (issue 12 item 5): the 1600 x 1064 hexagonal rig of the location
benchmarks (M -0.5, lens distortion k1 0.05, camera tilted (3, -2) deg), and a
1600 x 1064 rectangular one (M -0.4, microlens array rotated 1.5 deg, k1 0.03, tilt
(2, 1) deg). Backlit spheres 0.6-0.9 mm on a lattice (none overlaps another's image),
within the depth of field. Targets: yield >= 90 %, ghosts <= 5 %, sigma z <= 0.2 dz,
in-plane sigma <= 0.25 dx, with the DLFC stack, and on the hexagonal rig also with the
thin-lens (alpha) stack dewarped by a VDW calibration of the same cards, as Hall (2019)
did.
"""

from __future__ import annotations

from dataclasses import replace

import numpy as np
import pytest
from _cli import fails, ok
from _scenes import sphere_lattice

from plenoptrack.errors import ParameterError
from plenoptrack.evaluate import score_particles, simulated_calibration
from plenoptrack.lightfield import decode, perspective_views
from plenoptrack.locate.focus import (
    FOCUS_COLUMNS,
    FocusParams,
    locate_focus,
    tenengrad,
    tile_thresholds,
)
from plenoptrack.simulate import SphereField, small_camera

RIGS = {
    "hex": dict(width_px=1600, height_px=1064, k1=0.05, tilt=(3.0, -2.0), layout="hexagonal",
                rotation=0.0, mag=-0.5, fill=(0.35, 0.3), z=(-6.0, 6.0), cards=(-8.0, 8.0),
                spacing=0.8, dot=0.4),
    "rect": dict(width_px=1600, height_px=1064, k1=0.03, tilt=(2.0, 1.0),
                 layout="rectangular", rotation=1.5, mag=-0.4, fill=(0.35, 0.3),
                 z=(-6.0, 6.0), cards=(-8.0, 8.0), spacing=0.8, dot=0.4),
}
_CACHE: dict = {}


def _rig(name):
    """The calibrated rig ``name`` (DLFC; made once per test session, its cards kept)."""
    if name not in _CACHE:
        spec = RIGS[name]
        cam = small_camera(width_px=spec["width_px"], height_px=spec["height_px"],
                           layout=spec["layout"], rotation_deg=spec["rotation"],
                           magnification=spec["mag"])
        cam = replace(cam, main_lens=replace(cam.main_lens, distortion_k1=spec["k1"]))
        _CACHE[name] = simulated_calibration(
            cam, tilt_deg=spec["tilt"], z_range_mm=spec["cards"], planes=9,
            spacing_mm=spec["spacing"], dot_diameter_mm=spec["dot"], keep_targets=True)
    return _CACHE[name]


def _frame(name):
    """The lattice of spheres of rig ``name``, its truth and its views."""
    spec = RIGS[name]
    rig = _rig(name)
    truth = sphere_lattice(rig.camera, fill=spec["fill"], z_mm=spec["z"],
                           diameter_mm=(0.6, 0.9), shape=(4, 3))
    img = rig.render(SphereField(truth), rays_per_pixel=16, seed=11).image
    return truth, perspective_views(decode(img, rig.grid, white=rig.white))


def _z_lim(name):
    z0, z1 = RIGS[name]["z"]
    return (z0 - 1.5, z1 + 1.5)


@pytest.fixture(scope="module", params=sorted(RIGS))
def located(request):
    truth, views = _frame(request.param)
    rig = _rig(request.param)
    res = locate_focus(views, rig.calibration, params=FocusParams(z_lim_mm=_z_lim(
        request.param)))
    return request.param, rig, truth, res


def _assert_targets(name, rig, truth, particles):
    r = rig.camera.resolution()
    assert r.z_near_mm < truth["z_mm"].min() and truth["z_mm"].max() < r.z_far_mm
    s = score_particles(particles, truth)
    m = s.summary
    assert s.yield_ >= 0.9, name
    assert s.ghosts <= 0.05, name
    assert m["sigma_z_mm"] <= 0.2 * r.dz_mm, (name, m["sigma_z_mm"] / r.dz_mm)
    assert max(m["sigma_x_mm"], m["sigma_y_mm"]) <= 0.25 * r.dx_mm, \
        (name, m["sigma_x_mm"] / r.dx_mm, m["sigma_y_mm"] / r.dx_mm)
    assert m["mae_diameter_mm"] <= 0.5 * r.dx_mm


def test_accuracy_against_truth(located):
    name, rig, truth, res = located
    _assert_targets(name, rig, truth, res.particles)


def test_thin_lens_stack_dewarped_by_vdw():
    """Hall (2019)'s way: thin-lens (alpha) planes, the particles dewarped by a VDW
    calibration of the same cards; the same targets."""
    rig = _rig("hex").refit("vdw")
    truth, views = _frame("hex")
    res = locate_focus(views, rig.calibration,
                       params=FocusParams(z_lim_mm=_z_lim("hex"), stack="thinlens"))
    assert res.info["stack"] == "thinlens"
    _assert_targets("hex thinlens + vdw", rig, truth, res.particles)


def test_stack_frame_maps_and_refusals():
    """The thin-lens frame of a thin-lens calibration is its camera frame, and back;
    a DLFC has no dewarping to offer."""
    from plenoptrack.calibration.models import ThinLensModel
    from plenoptrack.camera import ThinLens
    from plenoptrack.locate.focus import stack_frame

    cal = ThinLensModel(ThinLens(105.0, -0.5), np.array([0.02, -0.03, 0.01]),
                        np.array([0.5, -0.2, 1.0]), np.array([[-5, 5], [-4, 4], [-3, 3.0]]))
    model, to_target = stack_frame(cal, "thinlens", (-3.0, 3.0))
    xyz = np.array([[1.0, 2.0, -1.0], [-3.0, 0.5, 2.5]])
    np.testing.assert_allclose(to_target(cal.to_camera(xyz)), xyz, atol=1e-12)
    np.testing.assert_allclose(model.project(cal.to_camera(xyz), np.zeros((2, 2))),
                               cal.project(xyz, np.zeros((2, 2))), atol=1e-12)
    corners = cal.to_camera(np.array([[-5, -4, -3], [5, 4, 3.0]]))
    assert model.volume[2, 0] <= corners[:, 2].min() and model.volume[2, 1] >= \
        corners[:, 2].max()
    with pytest.raises(ParameterError, match="stack"):
        stack_frame(_rig("hex").calibration.model, "thinlens", (-3.0, 3.0))
    with pytest.raises(ParameterError, match="stack"):
        FocusParams(stack="alpha").validate()


def test_table_and_maps(located):
    _, _, _, res = located
    assert list(res.particles.columns) == FOCUS_COLUMNS
    p = res.particles
    assert p["n_views"].isna().all() and p["rms_mm"].isna().all()
    assert ((p["focus_quality"] > 0) & (p["focus_quality"] < 1)).all()
    assert res.projection.shape == res.sharpness.shape == res.grid.shape
    assert res.info["n_planes"] == len(res.z_mm) >= 3


def test_command_line(located, tmp_path, capsys):
    """``locate --method focus`` from files: the same table, the two maps of --plot, and
    the focus options' errors named as options."""
    import pandas as pd

    from plenoptrack.io import write_tiff

    _, rig, truth, res = located
    rig.grid.save(tmp_path / "mla.json")
    rig.calibration.save(tmp_path / "cal.json")
    img = rig.render(SphereField(truth), rays_per_pixel=16, seed=11).image
    write_tiff(tmp_path / "frame.tif", img)
    write_tiff(tmp_path / "white.tif", rig.white)
    z0, z1 = res.z_mm[0], res.z_mm[-1]
    base = ["locate", tmp_path / "frame.tif", "-m", tmp_path / "mla.json", "-c",
            tmp_path / "cal.json", "--background", tmp_path / "white.tif", "--method",
            "focus", "--z-lim", z0, z1]
    msg = ok(capsys, *base, "-o", tmp_path / "p.csv", "--plot", tmp_path / "plots")
    assert "depth from focus" in msg
    table = pd.read_csv(tmp_path / "p.csv")
    assert list(table.columns) == FOCUS_COLUMNS
    assert score_particles(table, truth).yield_ >= 0.9
    assert {p.name for p in (tmp_path / "plots").iterdir()} == {"projection.png",
                                                                 "sharpness.png"}
    fails(capsys, *base, "--dz", -1, "-o", tmp_path / "q.csv", match="--dz must be positive")
    fails(capsys, *base, "--stack", "thinlens", "-o", tmp_path / "q.csv",
          match="--stack thinlens needs a vdw or thinlens calibration")
    assert not (tmp_path / "q.csv").exists()


def test_tile_thresholds_follow_uneven_illumination():
    """A background falling from 1 to 0.4 across the image, with dark discs: every disc
    is below its threshold and no background pixel is."""
    rng = np.random.default_rng(0)
    n = 200
    bg = np.linspace(1.0, 0.4, n)[None, :] * np.ones((n, 1))
    img = bg + rng.normal(0.0, 0.01, (n, n))
    rr, cc = np.indices(img.shape)
    discs = np.zeros(img.shape, dtype=bool)
    for r0, c0 in [(40, 30), (100, 100), (160, 170)]:
        discs |= (rr - r0) ** 2 + (cc - c0) ** 2 <= 36
    img[discs] = 0.02
    thr = tile_thresholds(img, 48, 6.0, 0.5)
    assert (img[discs] < thr[discs]).all()
    assert not (img[~discs] < thr[~discs]).any()


def test_tenengrad_of_a_step_and_invalid_pixels():
    plane = np.ones((20, 20))
    plane[:, 10:] = 0.0
    plane[0, 0] = np.nan
    t = tenengrad(plane)
    assert t[5, 9] > 0 and t[5, 10] > 0 and t[5, 3] == 0 and t[5, 16] == 0
    assert t[0, 0] == 0 and t[1, 1] == 0  # NaN and its neighbourhood


def test_bad_parameters():
    with pytest.raises(ParameterError, match="dz_mm"):
        FocusParams(dz_mm=0).validate()
    with pytest.raises(ParameterError, match="z_lim_mm"):
        FocusParams(z_lim_mm=(3.0, 1.0)).validate()
