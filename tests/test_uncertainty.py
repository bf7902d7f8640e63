"""The uncertainty toolkit (issue 15): known answers of error propagation, the aperture
and views studies, calibration residuals and the translation experiment."""

from __future__ import annotations

import json
import math

import numpy as np
import pandas as pd
import pytest
from _cli import ok
from _scenes import ideal_rig_files

from plenoptrack.simulate import small_camera
from plenoptrack.uncertainty import (
    PropagationParams,
    add_noise,
    propagate,
    thin_lens_rig,
)


@pytest.fixture(scope="module")
def cam():
    return small_camera(width_px=320, height_px=240)


@pytest.fixture(scope="module")
def rig(cam):
    return thin_lens_rig(cam)


# ------------------------------------------------------------------ propagation
def test_noise_free_input_is_at_the_numerical_floor(rig):
    res = propagate(rig, PropagationParams(levels_px=(0.0, 1e-3), n_points=200))
    assert np.all(res.floor_mm < 1e-9)  # mm: the LM triangulation's own error
    assert res.levels["err_z_mm"].iloc[0] < 1e-9
    assert res.levels["err_z_mm"].iloc[1] > 1e3 * res.floor_mm[2]


def test_uniform_noise_is_linear_with_the_expected_coefficient(rig, cam):
    lv = tuple(np.logspace(-4, math.log10(2.0), 6))
    res = propagate(rig, PropagationParams(levels_px=lv, n_points=400, seed=3))
    for ax in "xyz":
        assert res.fit[ax]["b"] == pytest.approx(1.0, abs=0.05), res.fit
    # x ~ s / -M averaged over V views: RMS of U[-n p_mu, n p_mu] / |M| / sqrt(V)
    m = cam.main_lens.magnification
    expect = cam.microlens_array.pitch_mm / -m / math.sqrt(3 * len(rig.uv_mm))
    assert res.fit["x"]["a"] == pytest.approx(expect, rel=0.1)
    assert res.fit["y"]["a"] == pytest.approx(expect, rel=0.1)
    assert res.fit["z"]["a"] > 10 * res.fit["x"]["a"]  # depth is the weak axis


def test_t_noise_raises_the_y_error_more_than_the_x_error(rig):
    base = propagate(rig, PropagationParams(levels_px=(0.1, 1.0), n_points=400, seed=1))
    dirn = propagate(rig, PropagationParams(noise="direction", t_factor=5.0,
                                            levels_px=(0.1, 1.0), n_points=400, seed=1))
    rx = dirn.fit["x"]["a"] / base.fit["x"]["a"]
    ry = dirn.fit["y"]["a"] / base.fit["y"]["a"]
    rz = dirn.fit["z"]["a"] / base.fit["z"]["a"]
    # the seed: y 4.9x, x 2.8x, z 4.5x; here x couples to t only through depth (x / l_o)
    assert ry > 3.5 and ry > 2 * rx and rx > 1.0 and rz > 2.0, (rx, ry, rz)


def test_radial_noise_models(rig):
    rng = np.random.default_rng(0)
    st = np.zeros((2, 2, 2))
    uv = np.array([[-1.0, 0.0], [2.0, 4.0]])
    xyz = np.array([[1.0, -2.0, 0.0], [-0.5, 1.0, 3.0]])
    sp = add_noise(st, uv, xyz, 0.1, "spatial", rng)  # Eq. 24: scaled by x / x_max
    assert sp[0, 0].tolist() == pytest.approx([0.1, -0.1]) and sp[1, 1].tolist() == \
        pytest.approx([-0.05, 0.05])
    # Eq. 24 shifts every view of a point alike: a lateral shift, no depth error
    spatial = propagate(rig, PropagationParams(noise="spatial", levels_px=(1.0,),
                                               n_points=100))
    assert spatial.levels["err_z_mm"].iloc[0] < 1e-6
    assert spatial.levels["err_x_mm"].iloc[0] > 0.01
    # Eq. 25 grows with the view's aperture radius: depth error, larger far from the camera
    ang = propagate(rig, PropagationParams(noise="angular", levels_px=(1.0,), n_points=300,
                                           depth_bins=4))
    d = ang.by_depth["err_z_mm"].to_numpy()
    assert d[-1] > d[0] and ang.levels["err_z_mm"].iloc[0] > 0.5


def test_propagate_cli_json_from_a_calibration_file(tmp_path, capsys, cam):
    from plenoptrack.calibration.file import CalibrationFile
    from plenoptrack.calibration.models.thinlens import ThinLensModel
    from plenoptrack.simulate import ideal_grid

    vol = np.array([[-3.0, 3.0], [-2.0, 2.0], [-5.0, 5.0]])
    off = thin_lens_rig(cam).offsets_px
    cal = tmp_path / "cal.json"
    CalibrationFile(ThinLensModel(cam.optics, np.zeros(3), np.zeros(3), vol),
                    ideal_grid(cam).fingerprint(), 1.0, 11, off, camera=cam).save(cal)
    out = ok(capsys, "uncertainty", "propagate", "-c", cal, "--noise-px", "1e-3", "1",
             "--levels", "4", "--points", "200", "--json", "--plot", tmp_path / "fig")
    d = json.loads(out)
    assert len(d["levels_px"]) == 4 and d["levels_px"][-1] == pytest.approx(1.0)
    for ax in "xyz":
        assert len(d[f"err_{ax}_mm"]) == 4
        assert d["fit"][ax]["b"] == pytest.approx(1.0, abs=0.05)
    assert (tmp_path / "fig" / "propagation_levels.png").stat().st_size > 5000
    assert d["n_views"] == len(off)


# ------------------------------------------------------------ apertures and views
def test_aperture_size_helps_linear_noise_and_hurts_cubic_noise(rig):
    """Seed Table 6: noise growing linearly across the aperture (Eq. 17) is beaten by a
    larger aperture, noise growing with the cube of the radius is not."""
    from plenoptrack.uncertainty import aperture_study, simulated_observations

    rz = {}
    for scaling in ("linear", "cubic"):
        obs = simulated_observations(rig, n_points=250, noise_px=1.0, scaling=scaling,
                                     seed=2)
        by_r, by_d = aperture_study(rig.model, obs, [2.0, 3.0, 4.5], depth_bins=3)
        assert by_r["n_views"].tolist() == [13, 29, 69]
        assert len(by_d) == 9 and by_d["n"].sum() == 3 * 250
        rz[scaling] = by_r["rms_z_mm"].to_numpy()
    assert rz["linear"][2] < rz["linear"][1] < rz["linear"][0]
    assert rz["cubic"][2] > rz["cubic"][0]


def test_views_study_error_falls_as_one_over_root_views(rig, cam):
    from plenoptrack.uncertainty import simulated_observations, views_study

    obs = simulated_observations(rig, n_points=300, noise_px=0.5, scaling="uniform", seed=4)
    t = views_study(rig.model, obs, [5, 20, 69], seed=1)
    expect = 0.5 * cam.microlens_array.pitch_mm / -cam.main_lens.magnification / np.sqrt(
        3 * t["n_views"].to_numpy(float))
    np.testing.assert_allclose(t["rms_x_mm"], expect, rtol=0.2)
    assert t["rms_z_mm"].is_monotonic_decreasing


def test_apertures_cli_on_a_calibrations_own_targets(tmp_path, capsys, cam, rig):
    """Noise-free target observations triangulate to the truth at every radius."""
    from plenoptrack.calibration.file import CalibrationFile
    from plenoptrack.simulate import ideal_grid
    from plenoptrack.uncertainty import simulated_observations

    cal = tmp_path / "cal.json"
    CalibrationFile(rig.model, ideal_grid(cam).fingerprint(), 1.0, 11, rig.offsets_px,
                    camera=cam).save(cal)
    obs = simulated_observations(rig, n_points=40, noise_px=0.0, seed=5)
    obs.to_csv(tmp_path / "observations.csv", index=False)
    out = ok(capsys, "uncertainty", "apertures", "-c", cal, "--observations",
             tmp_path / "observations.csv", "--radius", 1, "--radius", 3, "--views", 4,
             "--json", "-o", tmp_path / "ap", "--plot", tmp_path / "ap")
    d = json.loads(out)
    assert [r["n_views"] for r in d["by_radius"]] == [5, 29]
    assert max(r["rms_z_mm"] for r in d["by_radius"] + d["by_views"]) < 1e-7
    assert (tmp_path / "ap" / "apertures_by_views.csv").exists()
    assert (tmp_path / "ap" / "apertures.png").stat().st_size > 5000


# ------------------------------------------------------------- calibration residuals
def _dot_observations(rig, rng, sigma_px):
    """Dot cards at 5 depths seen in every view, with normal (s, t) noise of standard
    deviation ``sigma_px(radius)`` view px: the observations.csv of calibrate fit."""
    rows = []
    for k, z in enumerate(np.linspace(-4, 4, 5)):
        for i in range(-3, 4):
            for j in range(-2, 3):
                for v, (off, uv) in enumerate(zip(rig.offsets_px, rig.uv_mm, strict=True)):
                    rows.append((k, i, j, v, off[0], off[1], i * 0.8, j * 0.8, z, uv[0],
                                 uv[1]))
    obs = pd.DataFrame(rows, columns=["plane", "i", "j", "view", "du_px", "dv_px", "X_mm",
                                      "Y_mm", "Z_mm", "u_mm", "v_mm"])
    st = rig.model.project(obs[["X_mm", "Y_mm", "Z_mm"]].to_numpy(),
                           obs[["u_mm", "v_mm"]].to_numpy())
    rad = np.hypot(obs.du_px, obs.dv_px).to_numpy()
    st += rng.normal(size=st.shape) * (sigma_px(rad) * rig.view_pixel_mm)[:, None]
    return obs.assign(s_mm=st[:, 0], t_mm=st[:, 1])


def test_residuals_recover_injected_noise_by_view_radius(tmp_path, capsys, cam, rig):
    from plenoptrack.calibration.file import CalibrationFile
    from plenoptrack.simulate import ideal_grid

    def sigma(r):
        return 0.1 * (1 + r / 4)

    obs = _dot_observations(rig, np.random.default_rng(0), sigma)
    rep = tmp_path / "rep"
    rep.mkdir()
    obs.to_csv(rep / "observations.csv", index=False)
    held = pd.DataFrame({"Z_mm": [-2.0, 0.0, 2.0], "n_dots": 35, "rms_x_mm": 0.001,
                         "rms_y_mm": 0.001, "rms_z_mm": [0.1, 0.2, 0.3], "mean_z_mm": 0.0})
    held.to_csv(rep / "heldout_errors.csv", index=False)  # reused, not recomputed
    cal = tmp_path / "cal.json"
    CalibrationFile(rig.model, ideal_grid(cam).fingerprint(), 0.8, 11, rig.offsets_px,
                    camera=cam).save(cal)
    out = ok(capsys, "uncertainty", "residuals", rep, "-c", cal, "--json", "-o",
             tmp_path / "res", "--plot", tmp_path / "res")
    d = json.loads(out)
    by_r = pd.DataFrame(d["by_radius"])
    np.testing.assert_allclose(by_r["sigma_s_px"], sigma(by_r["radius_px"]), rtol=0.12)
    np.testing.assert_allclose(by_r["sigma_t_px"], sigma(by_r["radius_px"]), rtol=0.12)
    by_z = pd.DataFrame(d["by_depth"])
    assert by_z["Z_mm"].tolist() == [-4.0, -2.0, 0.0, 2.0, 4.0]
    overall = np.sqrt(np.mean(sigma(np.hypot(rig.offsets_px[:, 0], rig.offsets_px[:, 1]))**2))
    np.testing.assert_allclose(by_z["mean_abs_s_px"], overall * np.sqrt(2 / np.pi), rtol=0.1)
    assert d["rms_residual_px"] == pytest.approx(overall, rel=0.05)
    assert d["heldout_rms_z_mm"] == pytest.approx(np.sqrt(0.14 / 3), rel=1e-9)
    assert pd.read_csv(tmp_path / "res" / "heldout_errors.csv")["rms_z_mm"].tolist() == [
        0.1, 0.2, 0.3]
    assert (tmp_path / "res" / "residuals.png").stat().st_size > 5000


# ------------------------------------------------------------ translation experiment
def _translated_tables(rng, *, n=150, sigma=0.3, beta=0.2, sigma_xy=0.01, conf=False):
    """A static field moved -10..10 mm, measured with depth bias +-beta (sign of z) and
    normal noise: the per-particle fit cannot absorb a bias that flips across the range."""
    traverse = np.arange(-10.0, 10.5, 1.0)
    gx, gy = np.meshgrid(np.arange(15) - 7.0, np.arange(10) - 4.5)  # 1 mm apart: no
    x0 = gx.ravel()[:n] + rng.uniform(-0.1, 0.1, n)  # linking ambiguity
    y0 = gy.ravel()[:n] + rng.uniform(-0.1, 0.1, n)
    z0 = rng.uniform(-0.3, 0.3, n)
    frames = []
    for t in traverse:
        z = z0 + t
        f = pd.DataFrame({"x_mm": x0 + rng.normal(0, sigma_xy, n),
                          "y_mm": y0 + rng.normal(0, sigma_xy, n),
                          "z_mm": z + beta * np.sign(z) + rng.normal(0, sigma, n)})
        if conf:
            f["confidence"] = rng.uniform(0, 1, n)
        frames.append(f)
    return frames, traverse


def test_translation_recovers_injected_bias_and_sigma(cam):
    from plenoptrack.uncertainty import TranslationParams, translation_analysis

    frames, traverse = _translated_tables(np.random.default_rng(0), conf=True)
    frames[4].loc[0, "z_mm"] += 12.0  # an outlier (> 5 mm off the particle's line)
    res = cam.resolution()
    tr = translation_analysis(frames, traverse, resolution=res,
                              params=TranslationParams(z_bins=4))
    s = tr.summary
    assert s["n_particles"] == 150 and s["n_outliers"] == 1
    assert s["sigma_z_mm"] == pytest.approx(np.hypot(0.3, 0.2), rel=0.1)
    d = tr.by_depth
    near, far = d[d.z_fit_mm < -1.5], d[d.z_fit_mm > 1.5]
    np.testing.assert_allclose(near["mean_z_mm"], -0.2, rtol=0.1)
    np.testing.assert_allclose(far["mean_z_mm"], 0.2, rtol=0.1)
    np.testing.assert_allclose(d["sigma_z_mm"], 0.3, rtol=0.1)
    np.testing.assert_allclose(d["sigma_x_mm"], 0.01, rtol=0.1)
    assert (d["mean_z_lo_mm"] < d["mean_z_mm"]).all() and (d["sigma_z_hi_mm"] > 0.3).all()
    nd = tr.by_depth_normalised
    np.testing.assert_allclose(nd["sigma_z_dz"], d["sigma_z_mm"] / res.dz_mm)
    assert nd["z_norm"].iloc[0] == pytest.approx(d.z_fit_mm.iloc[0] / -res.z_near_mm)
    assert len(tr.by_confidence) == 6 and tr.by_confidence["n"].sum() == s["n_measurements"]


def test_simulated_translation_series_end_to_end(tmp_path, capsys):
    """simulate translation -> locate per frame -> uncertainty translation: the depth sigma
    it reports is that of the errors against the truth, within 20 %. A particle's
    constant offset (an unknown intercept of the seed's fit) is invisible to the method,
    so the truth's errors are compared with each particle's mean removed."""
    from scipy.spatial import cKDTree


    cam = small_camera(width_px=480, height_px=360)
    camf, mla, white, cal = ideal_rig_files(cam, tmp_path)
    series = tmp_path / "series"
    ok(capsys, "simulate", "translation", "--camera", camf, "-n", 8, "--steps", 7,
       "--traverse-mm", -3, 3, "--min-separation-mm", 1.0, "--xy-fill", 0.7,
       "--rays-per-pixel", 16, "--seed", 3, "-o", series)
    frames = pd.read_csv(series / "frames.csv")
    assert frames["traverse_mm"].tolist() == [-3.0, -2.0, -1.0, 0.0, 1.0, 2.0, 3.0]
    out = tmp_path / "out"
    s = json.loads(ok(capsys, "uncertainty", "translation", series / "frames.csv", "-m", mla,
                      "-c", cal, "--background", white, "-o", out, "--json"))
    truth = pd.read_csv(series / "truth.csv")
    err = pd.read_csv(out / "errors.csv")
    err = err[~err["outlier"]]
    rows = []
    for k, f in err.groupby("frame"):
        t = truth[truth.frame == k].reset_index(drop=True)
        d, i = cKDTree(t[["x_mm", "y_mm"]].to_numpy()).query(f[["x_mm", "y_mm"]].to_numpy())
        assert d.max() < 0.3
        rows.append(pd.DataFrame({"pid": t.particle.to_numpy()[i],
                                  "ez": f.z_mm.to_numpy() - t.z_mm.to_numpy()[i]}))
    e = pd.concat(rows)
    direct = (e.ez - e.groupby("pid").ez.transform("mean")).std(ddof=1)
    assert s["n_particles"] >= 5 and s["n_measurements"] >= 30
    assert s["sigma_z_mm"] == pytest.approx(direct, rel=0.2)
    assert s["sigma_z_mm"] < 0.1 * cam.resolution().dz_mm
    for key in ("mean_x_mm", "mean_y_mm", "mean_z_mm", "sigma_x_mm", "sigma_y_mm"):
        assert math.isfinite(s[key])
    assert (out / "translation_depth.png").stat().st_size > 5000


@pytest.mark.parametrize("verb, words", [
    ("propagate", ("RMS error", "e = a n^b", "floor")),
    ("apertures", ("RMS, mean and standard deviation", "aperture radius", "views")),
    ("residuals", ("mean of |residual|", "standard deviation", "view radius")),
    ("translation", ("slope forced to 1", "standard deviation", "99 % confidence")),
])
def test_every_verb_help_explains_its_statistic(capsys, verb, words):
    text = " ".join(ok(capsys, "uncertainty", verb, "--help").split())
    for w in words:
        assert w in text, (verb, w)


def test_translation_cli_on_particle_tables(tmp_path, capsys, cam):
    frames, traverse = _translated_tables(np.random.default_rng(1), n=40)
    rows = []
    for k, f in enumerate(frames):
        f.to_csv(tmp_path / f"p{k:02d}.csv", index=False)
        rows.append((f"p{k:02d}.csv", traverse[k]))
    pd.DataFrame(rows, columns=["file", "traverse_mm"]).to_csv(tmp_path / "frames.csv",
                                                                index=False)
    camf = tmp_path / "cam.toml"
    camf.write_text(cam.to_toml())
    ok(capsys, "uncertainty", "translation", tmp_path / "frames.csv", "--camera", camf,
       "--outlier-mm", 2.0, "-o", tmp_path / "out")
    s = json.loads((tmp_path / "out" / "summary.json").read_text())
    assert s["n_particles"] == 40 and s["outlier_mm"] == 2.0
    assert s["sigma_z_mm"] == pytest.approx(np.hypot(0.3, 0.2), rel=0.1)
    assert s["sigma_z_dz"] == pytest.approx(s["sigma_z_mm"] / cam.resolution().dz_mm)
    assert len(pd.read_csv(tmp_path / "out" / "by_depth_normalised.csv")) == 8
