"""Simulated sequences (``plenoptrack.simulate.motion``, ``simulate sequence``) against
the kinematics they claim: positions, true velocities, ids and what the camera sees."""

from __future__ import annotations

import numpy as np
import pandas as pd
import pytest
from _cli import fails, ok
from _scenes import ideal_rig_files

from plenoptrack.errors import ParameterError
from plenoptrack.io import read_image
from plenoptrack.simulate import (
    TRUTH_COLUMNS,
    Rig,
    Rotation,
    Splash,
    Translation,
    gravity_vector,
    in_view,
    sequence_truth,
    small_camera,
)

XYZ = ["x_mm", "y_mm", "z_mm"]
UVW = ["u_mm_s", "v_mm_s", "w_mm_s"]


def _spheres(n=12, seed=0):
    rng = np.random.default_rng(seed)
    return pd.DataFrame({"x_mm": rng.uniform(-4, 4, n), "y_mm": rng.uniform(-3, 3, n),
                         "z_mm": rng.uniform(-5, 5, n), "diameter_mm": rng.uniform(0.5, 1, n)})


def _by_frame(truth, k):
    return truth[truth["frame"] == k].set_index("particle").sort_index()


def test_translation_moves_every_sphere_by_v_dt():
    v = np.array([120.0, -40.0, 300.0])
    truth = sequence_truth(Translation(_spheres(), tuple(v)), frames=5, dt_s=2e-3, t0_s=1e-3)
    assert list(truth.columns) == TRUTH_COLUMNS
    assert truth.groupby("frame").size().tolist() == [12] * 5
    a, b = _by_frame(truth, 1), _by_frame(truth, 4)
    np.testing.assert_allclose((b[XYZ] - a[XYZ]).to_numpy(), np.tile(v * 3 * 2e-3, (12, 1)),
                               atol=1e-12)
    np.testing.assert_allclose(truth[UVW].to_numpy(), np.tile(v, (len(truth), 1)))
    np.testing.assert_allclose(sorted(truth["t_s"].unique()), 1e-3 + 2e-3 * np.arange(5))


def test_rotation_is_rigid_and_its_velocity_is_the_derivative():
    c, axis, rate = np.array([1.0, -0.5, 2.0]), np.array([1.0, 2.0, 2.0]) / 3.0, 900.0
    rot = Rotation(_spheres(), rate, axis=tuple(axis * 3.0), centre_mm=tuple(c))
    dt = 1e-4
    truth = sequence_truth(rot, frames=3, dt_s=dt)
    p0, p1, p2 = (_by_frame(truth, k)[XYZ].to_numpy() for k in range(3))
    # distances to the axis and along it are kept
    for p in (p1, p2):
        rel0, rel = p0 - c, p - c
        np.testing.assert_allclose(rel @ axis, rel0 @ axis, atol=1e-12)
        np.testing.assert_allclose(np.linalg.norm(np.cross(rel, axis), axis=1),
                                   np.linalg.norm(np.cross(rel0, axis), axis=1), atol=1e-12)
    # the angle turned is rate * t, right-handed about the axis
    rel0, rel2 = p0 - c, p2 - c
    perp0 = rel0 - np.outer(rel0 @ axis, axis)
    perp2 = rel2 - np.outer(rel2 @ axis, axis)
    ang = np.degrees(np.arctan2(np.cross(perp0, perp2) @ axis, (perp0 * perp2).sum(1)))
    np.testing.assert_allclose(ang, rate * 2 * dt, rtol=1e-9)
    # true velocity at the middle frame = central difference (error O(dt^2))
    u1 = _by_frame(truth, 1)[UVW].to_numpy()
    np.testing.assert_allclose((p2 - p0) / (2 * dt), u1, rtol=1e-4, atol=1e-6)


def test_splash_radial_law_gravity_and_drop():
    g = gravity_vector("+y")
    sp = Splash.random(60, impact_mm=(0.5, 2.0, -1.0), slope_per_s=450.0, offset_mm_s=250.0,
                       t_ref_s=2e-3, gravity_mm_s2=tuple(g), drop_diameter_mm=3.0,
                       drop_speed_mm_s=4000.0, seed=4, min_separation_mm=0.05)
    c = np.asarray(sp.impact_mm)
    at = sp.state(2e-3)
    rel = at[XYZ].to_numpy() - c
    r = np.linalg.norm(rel, axis=1)
    u = at[UVW].to_numpy()
    np.testing.assert_allclose(u, (450.0 * r + 250.0)[:, None] * rel / r[:, None], atol=1e-9)
    assert (rel @ -g > 0).all()  # droplets above the liquid surface (against gravity)
    # no two droplets overlap
    d = at["diameter_mm"].to_numpy()
    gap = np.linalg.norm(rel[:, None] - rel[None], axis=2) - 0.5 * (d[:, None] + d[None])
    assert gap[~np.eye(len(d), dtype=bool)].min() >= 0.05
    # ballistic: the central difference of positions is the true velocity and the second
    # difference is gravity, exactly
    dt = 1e-4
    truth = sequence_truth(sp, frames=3, dt_s=dt, t0_s=2.3e-3)
    p0, p1, p2 = (_by_frame(truth, k)[XYZ].to_numpy() for k in range(3))
    np.testing.assert_allclose((p2 - p0) / (2 * dt), _by_frame(truth, 1)[UVW].to_numpy(),
                               atol=1e-6)
    np.testing.assert_allclose((p2 - 2 * p1 + p0) / dt**2, np.tile(g, (60, 1)), atol=1e-3)
    # before the impact: only the drop, falling along gravity, touching the surface at t=0
    pre = sequence_truth(sp, frames=2, dt_s=dt, t0_s=-dt)
    drop = pre[pre["kind"] == "drop"]
    assert drop["particle"].tolist() == [60] and drop["t_s"].tolist() == [-dt]
    assert (pre.loc[pre["t_s"] == 0.0, "kind"] == "droplet").all()
    assert len(pre) == 1 + 60
    bottom = drop[XYZ].to_numpy()[0] + np.array([0.0, 1.5, 0.0])  # lowest point of the drop
    v_mean = 4000.0 - 0.5 * 9806.65 * dt  # mean speed over the last dt before impact
    np.testing.assert_allclose(bottom, c - np.array([0.0, v_mean * dt, 0.0]), atol=1e-9)
    np.testing.assert_allclose(drop[UVW].to_numpy()[0], [0.0, 4000.0 - 9806.65 * dt, 0.0])


def test_in_view_is_the_sensor_and_the_depth_range():
    cam = small_camera(width_px=400, height_px=300)
    rig = Rig.from_camera(cam)
    hw, hh = rig.field_of_view_mm(0.0)
    t = pd.DataFrame({"x_mm": [0.0, 0.98 * hw, 1.02 * hw, 0.0, 0.0],
                      "y_mm": [0.0, 0.0, 0.0, -1.05 * hh, 0.0],
                      "z_mm": [0.0, 0.0, 0.0, 0.0, 12.0]})
    assert in_view(t, cam).tolist() == [True, True, False, False, False]
    assert in_view(t, cam, z_lim_mm=(-15.0, 15.0)).tolist() == [True, True, False, False,
                                                                  True]
    # a shifted rig sees the field moved
    moved = in_view(t, cam, translation_mm=(-0.1 * hw, 0.0, 0.0))
    assert moved.tolist() == [True, True, True, False, False]


def test_bad_parameters_name_themselves():
    with pytest.raises(ParameterError, match="^gravity_axis"):
        gravity_vector("up")
    with pytest.raises(ParameterError, match="^dt_s"):
        sequence_truth(Translation(_spheres()), frames=2, dt_s=0.0)
    with pytest.raises(ParameterError, match="^axis"):
        Rotation(_spheres(), 10.0, axis=(0.0, 0.0, 0.0))
    with pytest.raises(ParameterError, match="^radius_mm"):
        Splash.random(5, radius_mm=(3.0, 1.0))


# --------------------------------------------------------------------------- CLI


@pytest.fixture(scope="module")
def cam_file(tmp_path_factory):
    d = tmp_path_factory.mktemp("seqcam")
    path = d / "cam.toml"
    path.write_text(small_camera(width_px=240, height_px=180).to_toml())
    return path


def test_cli_sequence_renders_what_the_truth_says(cam_file, tmp_path, capsys):
    """A sphere moving out of the field: its truth rows stop when it leaves, and the
    frames show its shadow exactly where the truth puts it (and nowhere once it is
    gone)."""
    out = tmp_path / "seq"
    # field of view of a 240 px sensor: +-2.64 mm at z = 0; spheres 0.5-1 mm over 40 %
    ok(capsys, "simulate", "sequence", "--camera", cam_file, "--motion", "translate",
       "-n", "3", "--xy-fill", "0.4", "--z-lim", "-1", "1", "--velocity-mm-s", "1000", "0",
       "0", "--frames", "4", "--dt-s", "1e-3", "--rays-per-pixel", "4", "--no-noise",
       "--seed", "2", "-o", out)
    files = pd.read_csv(out / "frames.csv")
    assert files.columns.tolist() == ["file", "frame", "t_s"]
    assert files["file"].tolist() == [f"frame_{k:04d}.tif" for k in range(4)]
    np.testing.assert_allclose(files["t_s"], 1e-3 * np.arange(4))
    truth = pd.read_csv(out / "truth.csv")
    assert truth.columns.tolist() == TRUTH_COLUMNS
    assert truth["frame"].tolist() == sorted(truth["frame"])
    cam = small_camera(width_px=240, height_px=180)
    rig = Rig.from_camera(cam)
    hw, _ = rig.field_of_view_mm(0.0)
    # 1 mm per frame to +x: each sphere is in the truth exactly while in view
    first = truth[truth["frame"] == 0].set_index("particle")
    for pid, row in first.iterrows():
        xs = row["x_mm"] + np.arange(4) * 1.0
        frames_in = truth.loc[truth["particle"] == pid, "frame"].tolist()
        expect = [k for k in range(4) if in_view(pd.DataFrame(
            {"x_mm": [xs[k]], "y_mm": [row["y_mm"]], "z_mm": [row["z_mm"]]}), cam)[0]]
        assert frames_in == expect
    assert len(truth) < 12  # someone left
    white = None
    for k in range(4):
        img = read_image(out / f"frame_{k:04d}.tif").astype(float)
        white = np.percentile(img, 99) if white is None else white
        here = truth[truth["frame"] == k]
        px = rig.central_view_px(here[XYZ].to_numpy())
        for (x, y), d in zip(px, here["diameter_mm"], strict=True):
            r = max(2, int(0.3 * d * 0.5 / 0.0055))
            win = img[int(y) - r:int(y) + r, int(x) - r:int(x) + r]
            assert win.mean() < 0.6 * white  # the sphere's shadow is there


def test_cli_sequence_splash_and_bad_options(cam_file, tmp_path, capsys):
    out = tmp_path / "splash"
    ok(capsys, "simulate", "sequence", "--camera", cam_file, "--motion", "splash", "-n", "6",
       "--impact-mm", "0", "1", "0", "--radius-mm", "0.5", "1.5", "--diameter-mm", "0.2",
       "0.3", "--drop-diameter-mm", "1.0", "--frames", "3", "--dt-s", "1e-4", "--t0-s",
       "-1e-4", "--rays-per-pixel", "1", "--no-noise", "-o", out)
    truth = pd.read_csv(out / "truth.csv")
    assert truth.loc[truth["frame"] == 0, "kind"].tolist() == ["drop"]
    assert (truth.loc[truth["frame"] > 0, "kind"] == "droplet").all()
    assert truth.loc[truth["frame"] == 0, "particle"].tolist() == [6]
    # t_ref defaults to the first frame at or after the impact (t = 0): the radial law
    # holds there (the default offset b is 0, so u = a (p - c))
    at = truth[truth["frame"] == 1]
    rel = at[XYZ].to_numpy() - [0.0, 1.0, 0.0]
    ratio = (at[UVW].to_numpy() * rel).sum(1) / (rel * rel).sum(1)
    assert np.ptp(ratio) < 1e-6 * abs(ratio.mean())
    # starting after the impact, the law holds at frame 0
    later = tmp_path / "later"
    ok(capsys, "simulate", "sequence", "--camera", cam_file, "--motion", "splash", "-n", "4",
       "--impact-mm", "0", "1", "0", "--radius-mm", "0.5", "1.5", "--diameter-mm", "0.2",
       "0.3", "--slope-per-s", "300", "--frames", "2", "--dt-s", "1e-4", "--t0-s", "2e-3",
       "--rays-per-pixel", "1", "--no-noise", "-o", later)
    at = pd.read_csv(later / "truth.csv").query("frame == 0")
    rel = at[XYZ].to_numpy() - [0.0, 1.0, 0.0]
    np.testing.assert_allclose((at[UVW].to_numpy() * rel).sum(1) / (rel * rel).sum(1), 300.0)
    fails(capsys, "simulate", "sequence", "--camera", cam_file, "--motion", "spin",
          "--dt-s", "1e-3", "-o", tmp_path / "x", match="--motion must be one of")
    fails(capsys, "simulate", "sequence", "--camera", cam_file, "--motion", "splash",
          "--gravity-axis", "up", "--dt-s", "1e-3", "-o", tmp_path / "x",
          match="--gravity-axis must be one of")
    fails(capsys, "simulate", "sequence", "--camera", cam_file, "--dt-s", "0", "-o",
          tmp_path / "x", match="--dt-s must be positive")
    fails(capsys, "simulate", "sequence", "--camera", cam_file, "--dt-s", "1e-3", "-o",
          tmp_path / "no" / "such" / "dir", match="does not exist")


# --------------------------------------------------------------------------- end to end


def test_end_to_end_sequence_locate_track_score(tmp_path, capsys):
    """simulate sequence (translate) -> locate per frame -> track -> score against the
    truth: the rig is the simulator's own (ideal grid, identity-pose thin lens), 10
    spheres (1 mm apart) well inside a 640 x 480 px field moving 2 dx in-plane and 0.2 dz in depth
    per frame (issue 13's targets on a lighter case: link precision >= 0.99, recall
    >= 0.97, velocity RMS <= 0.5 dx / dt in-plane and 0.5 dz / dt in depth)."""
    from plenoptrack.evaluate import score_tracks

    cam = small_camera(width_px=640, height_px=480)
    res = cam.resolution()
    dx, dz, dt = res.dx_mm, res.dz_mm, 1e-3
    camf, mla, white, cal = ideal_rig_files(cam, tmp_path)
    v = (2 * dx / dt, -1.5 * dx / dt, 0.2 * dz / dt)
    seq = tmp_path / "seq"
    ok(capsys, "simulate", "sequence", "--camera", camf, "--motion", "translate", "-n", "10",
       "--xy-fill", "0.6", "--z-lim", "-5", "5", "--min-separation-mm", "1.0",
       "--velocity-mm-s", *v, "--frames", "4", "--dt-s", dt, "--rays-per-pixel", "16",
       "--seed", "1", "-o", seq)
    truth = pd.read_csv(seq / "truth.csv")
    n = truth.groupby("frame").size().tolist()
    assert n[0] == 10 and min(n) >= 9  # spheres beyond z = 5 mm leave (not rendered)
    tables = []
    for k in range(4):
        out = seq / f"p{k}.csv"
        ok(capsys, "locate", seq / f"frame_{k:04d}.tif", "-m", mla, "-c", cal,
           "--background", white, "-o", out)
        tables.append(out)
    tracks_path = seq / "tracks.csv"
    ok(capsys, "track", *tables, "--dt-s", dt, "--camera", camf, "-o", tracks_path)
    tracks = pd.read_csv(tracks_path)
    s = score_tracks(tracks, truth)
    assert s.link_precision >= 0.99 and s.link_recall >= 0.97, s
    ru, rv, rw = s.rms_velocity_mm_s
    assert max(ru, rv) <= 0.5 * dx / dt and rw <= 0.5 * dz / dt, s
