"""Camera description, thin-lens optics and resolution theory against the seed."""

from __future__ import annotations

import math

import numpy as np
import pytest

from plenoptrack.camera import Camera, ThinLens, resolution
from plenoptrack.errors import PlenoptrackError
from plenoptrack.simulate import seed_camera, small_camera

SEED_OPTICS = dict(
    focal_length_mm=105.0, microlens_pitch_mm=0.077, microlens_focal_length_mm=0.308,
    pixel_pitch_mm=0.0055,
)


@pytest.mark.parametrize(
    "m, l_o, dof, dz, dx_um",
    [  # seed Table 1
        (0.25, 525, 140.4, 10.7, 308),
        (0.35, 405, 70.9, 5.4, 220),
        (0.5, 315, 34.6, 2.6, 154),
        (0.75, 245, 15.3, 1.2, 103),
    ],
)
def test_resolution_reproduces_seed_table_1(m, l_o, dof, dz, dx_um):
    r = resolution(magnification=-m, **SEED_OPTICS)
    assert r.l_o_mm == pytest.approx(l_o, abs=0.5)
    assert r.dof_mm == pytest.approx(dof, abs=0.06)
    # the seed rounds dz to 0.1 mm (2.67 is printed as 2.6, 5.45 as 5.4)
    assert r.dz_mm == pytest.approx(dz, abs=0.08)
    assert r.dx_mm * 1000 == pytest.approx(dx_um, abs=0.7)


def test_depth_of_field_limits_match_seed_text():
    # Chapter VII.E: at M = -0.75 "the DOF is approximately z = -7.4 to 7.9 mm"
    r = resolution(magnification=-0.75, **SEED_OPTICS)
    assert r.z_near_mm == pytest.approx(-7.4, abs=0.05)
    assert r.z_far_mm == pytest.approx(7.9, abs=0.05)
    assert r.dof_mm == pytest.approx(r.z_far_mm - r.z_near_mm)


def test_depth_resolution_tends_to_zero_with_many_pixels():
    # Eq. 10: as N -> inf the two terms of dz differ only by f_mu N/(f(N-2)) - f_mu/f -> 0
    coarse = resolution(magnification=-0.5, **{**SEED_OPTICS, "pixel_pitch_mm": 0.0110})
    fine = resolution(magnification=-0.5, **{**SEED_OPTICS, "pixel_pitch_mm": 0.0011})
    assert fine.dz_mm < coarse.dz_mm
    assert fine.dx_mm == coarse.dx_mm  # in-plane resolution is set by the microlens pitch


def test_micro_image_diameter_is_aperture_image():
    r = resolution(magnification=-0.5, f_number=4.0, **SEED_OPTICS)
    # D f_mu / l_i / p_p with D = 105/4, l_i = 157.5
    assert r.micro_image_diameter_px == pytest.approx(26.25 * 0.308 / 157.5 / 0.0055)
    assert r.image_f_number == pytest.approx(157.5 / 26.25)


@pytest.mark.parametrize("M", [-0.25, -0.5, -1.0, -2.0])
def test_thin_lens_distances_obey_lens_equation(M):
    lens = ThinLens(105.0, M)
    assert 1 / lens.l_i + 1 / lens.l_o == pytest.approx(1 / 105.0)
    assert -lens.l_i / lens.l_o == pytest.approx(M)
    assert lens.alpha_from_z(0.0) == pytest.approx(1.0)
    z = np.linspace(-30, 30, 13)
    np.testing.assert_allclose(lens.z_from_alpha(lens.alpha_from_z(z)), z, atol=1e-9)
    # farther objects focus closer to the lens: alpha decreases with z
    assert np.all(np.diff(lens.alpha_from_z(z)) < 0)


def test_eq5_round_trip_and_ray_geometry():
    lens = ThinLens(105.0, -0.5)
    rng = np.random.default_rng(1)
    x, y, z = rng.uniform(-5, 5, 50), rng.uniform(-5, 5, 50), rng.uniform(-20, 20, 50)
    u, v = rng.uniform(-10, 10, 50), rng.uniform(-10, 10, 50)
    s, t = lens.object_to_lightfield(x, y, z, u, v)
    xb, yb, zb = lens.lightfield_to_object(u, v, s, t, lens.alpha_from_z(z))
    np.testing.assert_allclose(np.c_[xb, yb, zb], np.c_[x, y, z], atol=1e-9)
    # independent ray trace: object point (physical frame = -x, -y) at distance l_o + z,
    # through aperture point u, refracted by a thin lens, must cross the microlens plane at s
    lo, li, f = lens.l_o, lens.l_i, lens.f
    xp = -x  # image-aligned -> physical lateral coordinate
    slope_obj = (u - xp) / (lo + z)  # lateral change per mm travelled towards the lens
    slope_img = slope_obj - u / f  # thin lens: deflection -h/f
    s_trace = u + slope_img * li
    np.testing.assert_allclose(s_trace, s, atol=1e-9)


def test_in_focus_point_maps_to_one_microlens_position():
    lens = ThinLens(105.0, -0.5)
    u = np.linspace(-13, 13, 7)
    s, _ = lens.object_to_lightfield(2.0, 0.0, 0.0, u, 0 * u)
    np.testing.assert_allclose(s, 2.0 * 0.5)  # s = -M x for every aperture point


def test_camera_toml_round_trip(tmp_path):
    cam = seed_camera()
    p = tmp_path / "cam.toml"
    p.write_text(cam.to_toml())
    assert Camera.from_toml(p) == cam


@pytest.mark.parametrize(
    "text, fragment",
    [
        ("[sensor]\npixel_pitch = 0.005\n", "unknown key"),
        ("[lens]\nf = 1\n", "unknown section"),
        ("[sensor]\nwidth_px = 12.5\n", "must be an integer"),
        ("[sensor]\npixel_pitch_mm = -0.005\n", "must be positive"),
        ("[sensor]\npixel_pitch_mm = 'a'\n", "must be a number"),
        ("[main_lens]\nmagnification = 0.5\n", "must be negative"),
        ("[microlens_array]\nlayout = 'triangular'\n", "must be one of"),
        ("[sensor]\nbit_depth = 9\n", "bit_depth"),
        ("[sensor\n", "not a valid TOML"),
        ("[sensor]\npixel_pitch_mm = 0.01\n[microlens_array]\npitch_mm = 0.015\n", "two pixels"),
    ],
)
def test_camera_file_errors_are_clear(tmp_path, text, fragment):
    p = tmp_path / "bad.toml"
    p.write_text(text)
    with pytest.raises(PlenoptrackError, match=fragment) as exc:
        Camera.from_toml(p)
    assert str(p) in str(exc.value) and "\n" not in str(exc.value)


def test_missing_optics_is_a_clear_error():
    with pytest.raises(PlenoptrackError, match=r"\[main_lens\] focal_length_mm"):
        Camera().optics  # noqa: B018


def test_camera_derived_quantities():
    cam = small_camera()
    li = 105.0 * 1.5
    assert cam.uv_per_pixel_mm == pytest.approx(0.0055 * li / 0.308)
    assert cam.micro_image_scale == pytest.approx((li + 0.308) / li)
    assert cam.aperture_diameter_mm == pytest.approx(26.25)
    assert math.isclose(cam.resolution().dx_mm, 0.154)
