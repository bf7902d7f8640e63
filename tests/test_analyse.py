"""Drop-impact statistics and fragment views (``plenoptrack.analyse``, Hall (2019)
Chapter VIII) against simulated splashes and scenes with known answers."""

from __future__ import annotations

import json

import numpy as np
import pandas as pd
import pytest
from _cli import fails, ok

from plenoptrack.analyse import (
    FLUIDS,
    analyse_splash,
    component_fits,
    displacement_pairs,
    fragment_outlines,
    nondimensional_time,
    weber_number,
)
from plenoptrack.errors import ParameterError, PlenoptrackError
from plenoptrack.simulate import Splash, gravity_vector, sequence_truth

PNG_MAGIC = b"\x89PNG\r\n\x1a\n"
XYZ = ["x_mm", "y_mm", "z_mm"]
IMPACT = (0.5, 3.0, -1.0)
DT = 1e-3
RHO, SIGMA = FLUIDS["water"]


def test_weber_number_and_tau_are_eqs_26_27():
    # Table 8 (perspective column): d0 3.19 mm, V0 4.09 m/s -> We 706 needs sigma 0.0756
    assert weber_number(3.19, 4090.0, surface_tension_n_m=0.0756) == pytest.approx(706, abs=1)
    assert weber_number(2.0, 1000.0, density_kg_m3=800.0, surface_tension_n_m=0.02) == \
        pytest.approx(800.0 * 1.0**2 * 0.002 / 0.02)
    assert nondimensional_time(2e-3, 4090.0, 3.19) == pytest.approx(2e-3 * 4090 / 3.19)
    np.testing.assert_allclose(nondimensional_time(np.array([0.0, 1e-3]), 1000.0, 2.0),
                               [0.0, 0.5])


def _splash_tracks(offset_mm_s: float, noise=(0.01, 0.01, 0.1), seed=5, n=150):
    """Tracks of a simulated splash as a tracker would give them: the truth (2 frames of
    the falling drop, then 3 of droplets), renamed ids, Gaussian position noise (mm, per
    axis; depth 10x worse) and 3 % diameter noise."""
    sp = Splash.random(n, impact_mm=IMPACT, slope_per_s=450.0, offset_mm_s=offset_mm_s,
                       radius_mm=(1.0, 6.0), diameter_mm=(0.2, 0.6), t_ref_s=2e-3,
                       gravity_mm_s2=tuple(gravity_vector("+y")), drop_diameter_mm=3.2,
                       drop_speed_mm_s=4090.0, seed=seed)
    pre = sequence_truth(sp, 2, DT, t0_s=-2 * DT)
    post = sequence_truth(sp, 3, DT, t0_s=2e-3)
    t = pd.concat([pre, post.assign(frame=post["frame"] + 2)], ignore_index=True)
    rng = np.random.default_rng(seed)
    t[XYZ] += rng.standard_normal((len(t), 3)) * np.asarray(noise)
    t["diameter_mm"] *= 1 + 0.03 * rng.standard_normal(len(t))
    perm = rng.permutation(t["particle"].max() + 1) + 100  # the tracker's own ids
    t["particle"] = perm[t["particle"]]
    return sp, t.drop(columns=["u_mm_s", "v_mm_s", "w_mm_s", "kind"]).sample(
        frac=1.0, random_state=1)


def test_splash_recovers_weber_number_and_radial_law():
    """Issue 13 targets: the drop's We within 5 % and the radial law's slope within 5 %,
    from noisy tracks (gravity on, b != 0)."""
    sp, tracks = _splash_tracks(offset_mm_s=300.0)
    res = analyse_splash(tracks, IMPACT)
    s = res.summary
    we_true = weber_number(3.2, 4090.0, density_kg_m3=RHO, surface_tension_n_m=SIGMA)
    assert s["drop"]["source"] == "track" and s["drop"]["n_frames"] == 2
    assert s["weber_number"] == pytest.approx(we_true, rel=0.05)
    assert s["drop"]["diameter_mm"] == pytest.approx(3.2, rel=0.03)
    assert s["drop"]["speed_mm_s"] == pytest.approx(4090.0, rel=0.01)
    law = s["radial_law"]
    assert law["slope_per_s"] == pytest.approx(450.0, rel=0.05)
    assert law["offset_mm_s"] == pytest.approx(300.0, abs=30.0)
    # the drift is gravity's g dt / 2 (the exact displacement of a ballistic droplet)
    assert law["drift_mm_s"][1] == pytest.approx(0.5 * 9806.65 * DT, abs=3.0)
    assert s["reference_frame"] == 2 and s["tau"] == pytest.approx(2e-3 * 4090 / 3.2,
                                                                   rel=0.02)
    assert s["n_droplets"] == 150 and s["n_pairs"] == 300
    truth_d = sp.droplets["diameter_mm"]
    assert s["mean_secondary_diameter_mm"] == pytest.approx(truth_d.mean(), rel=0.02)
    assert int(res.histogram["count"].sum()) == 150
    # later frames: the field's slope falls as it expands
    assert res.laws["slope_per_s"].iloc[1] < law["slope_per_s"]


def test_model_errors_are_the_measurement_noise():
    """Table 8's sigma_x, sigma_z: with b = 0 every displacement component is linear in
    its distance component (slope m = a dt), so the model error is what the position
    noise e1, e2 of the pair's two frames leaves: e2 - (1 + m) e1, sqrt(1 + (1 + m)^2)
    times the position noise."""
    noise = (0.01, 0.01, 0.1)
    _, tracks = _splash_tracks(offset_mm_s=0.0, noise=noise, n=400)
    s = analyse_splash(tracks, IMPACT).summary
    m = 450.0 * DT
    for ax, sd in zip("xyz", noise, strict=True):
        assert s["fits"][ax]["slope_per_s"] == pytest.approx(450.0, rel=0.05 if ax != "z"
                                                             else 0.25)
        assert s[f"sigma_{ax}_mm"] == pytest.approx(np.sqrt(1 + (1 + m) ** 2) * sd,
                                                      rel=0.1)
    # and without noise the fit is exact
    _, clean = _splash_tracks(offset_mm_s=0.0, noise=(0.0, 0.0, 0.0))
    pairs = displacement_pairs(clean, IMPACT)
    assert set(pairs["frame"]) == {2, 3}  # the drop's frames (before the impact) are not
    fits = component_fits(pairs[pairs["frame"] == 2])
    np.testing.assert_allclose(fits["slope_per_s"], 450.0, rtol=1e-9)
    np.testing.assert_allclose(fits["sigma_mm"], 0.0, atol=1e-9)


def test_drop_from_options_and_bad_input():
    _, tracks = _splash_tracks(offset_mm_s=0.0)
    after = tracks[tracks["t_s"] >= 0]
    with pytest.raises(ParameterError, match="^drop_diameter_mm"):
        analyse_splash(after, IMPACT)
    s = analyse_splash(after, IMPACT, drop_diameter_mm=2.0, drop_speed_mm_s=3000.0,
                       fluid="water", surface_tension_n_m=0.05).summary
    assert s["drop"]["source"] == "options"
    assert s["weber_number"] == pytest.approx(1000.0 * 9.0 * 0.002 / 0.05)
    with pytest.raises(ParameterError, match="^fluid"):
        analyse_splash(tracks, IMPACT, fluid="mercury")
    with pytest.raises(ParameterError, match="^frame"):
        analyse_splash(tracks, IMPACT, frame=0)
    with pytest.raises(PlenoptrackError, match="lacks column"):
        analyse_splash(tracks.drop(columns="z_mm"), IMPACT)


def test_cli_splash_writes_tables_and_figures(tmp_path, capsys):
    _, tracks = _splash_tracks(offset_mm_s=200.0)
    path = tmp_path / "tracks.csv"
    tracks.to_csv(path, index=False)
    out = tmp_path / "splash"
    msg = ok(capsys, "analyse", "splash", path, "--impact-x-mm", IMPACT[0], "--impact-y-mm",
             IMPACT[1], "--impact-z-mm", IMPACT[2], "-o", out)
    assert "We = " in msg
    s = json.loads((out / "summary.json").read_text())
    assert s["format"] == "plenoptrack.splash" and s["version"] == 1
    assert s["radial_law"]["slope_per_s"] == pytest.approx(450.0, rel=0.05)
    table = pd.read_csv(out / "table.csv").set_index("quantity")
    assert table.loc["Weber number", "value"] == pytest.approx(s["weber_number"])
    for name in ("droplets.csv", "diameters.csv", "pairs.csv", "fits.csv", "radial_law.csv"):
        assert len(pd.read_csv(out / name)) > 0
    for name in ("diameters.png", "displacements.png", "radial_law.png"):
        assert (out / name).read_bytes()[:8] == PNG_MAGIC
    # the drop from options (no track before the impact): unknown values are null
    tracks[tracks["t_s"] >= 0].to_csv(path, index=False)
    ok(capsys, "analyse", "splash", path, "--impact-x-mm", IMPACT[0], "--impact-y-mm",
       IMPACT[1], "--impact-z-mm", IMPACT[2], "--drop-diameter-mm", 3.0,
       "--drop-speed-mm-s", 4000, "--no-plots", "-o", tmp_path / "opts")
    s = json.loads((tmp_path / "opts" / "summary.json").read_text())
    assert s["drop"]["source"] == "options" and s["drop"]["velocity_mm_s"] == [None] * 3
    assert s["weber_number"] == pytest.approx(weber_number(3.0, 4000.0))
    assert not (tmp_path / "opts" / "radial_law.png").exists()
    fails(capsys, "analyse", "splash", path, "--impact-x-mm", 0, "--impact-y-mm", 0,
          "--fluid", "oil", "-o", tmp_path / "x", match="--fluid must be one of")
    fails(capsys, "analyse", "splash", tmp_path / "none.csv", "--impact-x-mm", 0,
          "--impact-y-mm", 0, "-o", tmp_path / "x", match="no such file")


# --------------------------------------------------------------------------- fragments


@pytest.fixture(scope="module")
def fragment_scene():
    """Four spheres on a 400 x 300 px rig (one outside the field), their views and the
    identity-pose thin lens (the simulator's own optics)."""
    from plenoptrack.calibration.models.thinlens import ThinLensModel
    from plenoptrack.lightfield import decode, perspective_views
    from plenoptrack.simulate import SphereField, White, ideal_grid, render, small_camera

    cam = small_camera(width_px=400, height_px=300)
    grid = ideal_grid(cam)
    white = render(cam, White(), noise=False, rays_per_pixel=4).image
    table = pd.DataFrame({"x_mm": [-1.5, 1.5, 0.3, 2.5], "y_mm": [0.8, -0.6, 0.0, 1.5],
                          "z_mm": [-6.0, 4.0, 0.0, 0.5], "diameter_mm": [0.8, 0.6, 1.0, 0.7]})
    raw = render(cam, SphereField(table), rays_per_pixel=4, noise=False).image
    views = perspective_views(decode(raw, grid, white=white))
    vol = np.array([[-10.0, 10.0], [-10.0, 10.0], [-20.0, 20.0]])
    model = ThinLensModel(cam.optics, np.zeros(3), np.zeros(3), vol)
    return dict(cam=cam, grid=grid, white=white, raw=raw, table=table, views=views,
                model=model)


def test_outlines_sit_on_the_shadows_in_the_centre_view(fragment_scene):
    """Each outline's centre is the centroid of its sphere's shadow in the centre view
    (within half a view px) and its diameter the shadow's equivalent diameter (5 %)."""
    views, table = fragment_scene["views"], fragment_scene["table"]
    o = fragment_outlines(table, views, fragment_scene["model"])
    assert o["in_view"].tolist() == [True, True, True, False]
    k = int(np.argmin(np.hypot(views.offsets_px[:, 0], views.offsets_px[:, 1])))
    img = views.images[k]
    bg = np.nanmedian(img)
    img = np.where(np.isfinite(img), img, bg)  # unlit border pixels of the view
    for rec in o[o["in_view"]].itertuples():
        r0, c0 = int(round(rec.row_px)), int(round(rec.col_px))
        h = int(rec.width_px)
        rows, cols = np.mgrid[r0 - h:r0 + h + 1, c0 - h:c0 + h + 1]
        inside = (rows >= 0) & (rows < img.shape[0]) & (cols >= 0) & (cols < img.shape[1])
        win = np.full(rows.shape, bg)
        win[inside] = img[rows[inside], cols[inside]]
        dark = np.clip(1 - win / bg, 0, 1)  # shadow depth, partial pixels count partly
        assert (dark * rows).sum() / dark.sum() == pytest.approx(rec.row_px, abs=0.5)
        assert (dark * cols).sum() / dark.sum() == pytest.approx(rec.col_px, abs=0.5)
        assert 2 * np.sqrt(dark.sum() / np.pi) == pytest.approx(rec.width_px, rel=0.05)
        assert rec.height_px == pytest.approx(rec.width_px)
    # ellipses: axes in the ratio of major/minor, the angle from +X towards +Y
    shaped = table.assign(major_mm=0.9, minor_mm=0.3, orientation_deg=30.0)
    e = fragment_outlines(shaped, views, fragment_scene["model"])
    np.testing.assert_allclose(e["width_px"] / e["height_px"], 3.0, rtol=1e-6)
    np.testing.assert_allclose(e["angle_deg"] % 180, 30.0, atol=0.1)
    np.testing.assert_allclose(e["area_mm2"], np.pi / 4 * table["diameter_mm"] ** 2)


def test_cli_fragments(fragment_scene, tmp_path, capsys):
    from plenoptrack.calibration.file import CalibrationFile
    from plenoptrack.io import write_tiff

    f = fragment_scene
    mla, cal = tmp_path / "mla.json", tmp_path / "cal.json"
    f["grid"].save(mla)
    CalibrationFile(f["model"], f["grid"].fingerprint(), 1.0, 11,
                    f["views"].offsets_px, camera=f["cam"]).save(cal)
    raw, white, parts = tmp_path / "raw.tif", tmp_path / "white.tif", tmp_path / "p.csv"
    write_tiff(raw, np.rint(f["raw"]).astype(np.uint16))
    write_tiff(white, np.rint(f["white"]).astype(np.uint16))
    f["table"].assign(area_mm2=[0.5, 0.3, 0.8, 0.4]).to_csv(parts, index=False)
    out = tmp_path / "frag"
    ok(capsys, "analyse", "fragments", raw, parts, "-m", mla, "-c", cal, "--background",
       white, "-o", out)
    assert (out / "fragments.png").read_bytes()[:8] == PNG_MAGIC
    o = pd.read_csv(out / "outlines.csv")
    ref = fragment_outlines(f["table"], f["views"], f["model"])
    np.testing.assert_allclose(o[["col_px", "row_px"]], ref[["col_px", "row_px"]], atol=1e-6)
    np.testing.assert_allclose(o["area_mm2"], [0.5, 0.3, 0.8, 0.4])
    fails(capsys, "analyse", "fragments", raw, tmp_path / "none.csv", "-m", mla, "-c", cal,
          "-o", out, match="no such file")
