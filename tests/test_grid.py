"""The MicrolensGrid data structure: lattice model, persistence, validation."""

from __future__ import annotations

import json

import numpy as np
import pytest

from plenoptrack.errors import PlenoptrackError
from plenoptrack.mla import MicrolensGrid
from plenoptrack.simulate import small_camera


def _hex_grid(camera=None, rot_deg=0.3):
    p = 14.0
    r = np.radians(rot_deg)
    a1 = p * np.array([np.cos(r), np.sin(r)])
    a2 = p * np.array([np.cos(r + np.pi / 3), np.sin(r + np.pi / 3)])
    ij = np.array([(i, j) for j in range(-5, 6) for i in range(-5, 6)])
    origin = np.array([199.5, 149.5])
    centres = origin + ij @ np.array([a1, a2])
    return MicrolensGrid(
        layout="hexagonal", image_shape=(300, 400), origin_px=origin, basis_px=[a1, a2],
        indices=ij, measured_px=centres + 0.01, brightness=np.ones(len(ij)), camera=camera,
    )


def test_lattice_geometry():
    g = _hex_grid()
    assert g.pitch_px == pytest.approx(14.0)
    assert g.rotation_deg == pytest.approx(0.3)
    assert g.radius_px == pytest.approx(7.0)
    np.testing.assert_allclose(g.residuals_px, 0.01)
    np.testing.assert_allclose(g.fractional_indices(g.centres_px), g.indices, atol=1e-9)


def test_polynomial_correction_moves_centres_and_inverts():
    g = _hex_grid()
    g.distortion_px[0, 3] = 2.0  # x^3 term: 2 px at the corners
    lat = g.lattice_px(g.indices)
    q = (lat - g.sensor_centre_px) / g.half_diagonal_px
    np.testing.assert_allclose(g.centres_px[:, 0] - lat[:, 0], 2.0 * q[:, 0] ** 3, atol=1e-12)
    np.testing.assert_allclose(g.fractional_indices(g.centres_px), g.indices, atol=1e-3)


def test_json_round_trip_and_validation(tmp_path):
    g = _hex_grid(camera=small_camera())
    g.measured_px[3] = np.nan  # a dead lens
    p = tmp_path / "mla.json"
    g.save(p)
    h = MicrolensGrid.load(p)
    np.testing.assert_allclose(h.centres_px, g.centres_px)
    assert np.isnan(h.measured_px[3]).all()
    assert h.camera == g.camera and h.fingerprint() == g.fingerprint()
    d = json.loads(p.read_text())
    d["version"] = 0
    (tmp_path / "old.json").write_text(json.dumps(d))
    with pytest.raises(PlenoptrackError, match="version 0 is not supported"):
        MicrolensGrid.load(tmp_path / "old.json")
    (tmp_path / "other.json").write_text(json.dumps({"format": "something"}))
    with pytest.raises(PlenoptrackError, match="not a plenoptrack microlens-grid"):
        MicrolensGrid.load(tmp_path / "other.json")
    d["version"] = 1
    d["origin_px"] = [0.0, 0.0]
    (tmp_path / "edited.json").write_text(json.dumps(d))
    with pytest.raises(PlenoptrackError, match="fingerprint"):
        MicrolensGrid.load(tmp_path / "edited.json")
    del d["lenses"]
    (tmp_path / "broken.json").write_text(json.dumps(d))
    with pytest.raises(PlenoptrackError, match="malformed"):
        MicrolensGrid.load(tmp_path / "broken.json")


def test_mm_positions_need_a_camera():
    g = _hex_grid()
    with pytest.raises(PlenoptrackError, match="no camera description"):
        g.lens_positions_mm()
    g = _hex_grid(camera=small_camera(width_px=400, height_px=300))
    st = g.lens_positions_mm()
    cam = g.camera
    # the central lens (on the sensor centre) is on the optical axis
    k = np.flatnonzero((g.indices == 0).all(axis=1))[0]
    np.testing.assert_allclose(st[k], 0.0, atol=1e-12)
    # neighbours are one microlens pitch apart on the microlens plane (14 px * 5.5 um
    # on the sensor, divided by the micro-image scale)
    k1 = np.flatnonzero((g.indices == [1, 0]).all(axis=1))[0]
    assert np.linalg.norm(st[k1] - st[k]) == pytest.approx(14 * 0.0055 / cam.micro_image_scale)


def test_check_image_shape():
    g = _hex_grid()
    with pytest.raises(PlenoptrackError, match="400x300"):
        g.check_image(np.zeros((301, 400)), "raw.tif")


@pytest.mark.parametrize("layout, rot", [("hexagonal", 0.3), ("rectangular", -2.0)])
def test_ideal_grid_is_the_simulated_lattice(layout, rot):
    from plenoptrack.simulate import ideal_grid, micro_image_centres

    cam = small_camera(width_px=300, height_px=200, layout=layout, rotation_deg=rot)
    g = ideal_grid(cam)
    truth = micro_image_centres(cam)
    truth = truth[truth["inside"]]
    assert g.n_lenses == len(truth) and g.layout == layout
    np.testing.assert_allclose(g.centres_px, truth[["x_px", "y_px"]].to_numpy(), atol=1e-9)
    assert g.rotation_deg == pytest.approx(rot)
    assert g.pitch_px == pytest.approx(14.0 * cam.micro_image_scale)
