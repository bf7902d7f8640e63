"""Volumetric calibration pipeline (``plenoptrack.calibration``) against simulator ground truth.

Two simulated rigs, both with lens distortion and a tilted camera (issue 3, item 7):

* **A** -- seed optics, M = -0.5, hexagonal MLA on 800 x 600 px, k1 = +0.05, card tilt
  (3, -2) deg; cards 0.8 mm / 0.4 mm at Z = -9 .. 9 mm (7 planes, 3 mm apart); held-out
  card at Z = 4.5 mm. dz = 2.67 mm, dx = 0.154 mm; depth of field -16.4 .. 18.2 mm.
* **B** -- M = -0.35, rectangular MLA rotated by 1.5 deg on 720 x 540 px, k1 = -0.04, tilt
  (-2, 4) deg; cards 1.2 mm / 0.6 mm at Z = -18 .. 18 mm (7 planes, 6 mm apart); held-out
  card at Z = -9 mm. dz = 5.45 mm, dx = 0.22 mm; depth of field -32.4 .. 38.6 mm.

Ground truth is the simulator's dot table (target-frame ``x_mm, y_mm, z_mm`` of each
``(i, j)`` and the chief-ray image ``s_mm, t_mm`` of the centre view). The calibration's
target frame is the simulator's shifted by a whole number of dot spacings (its origin is
the dot imaged nearest the sensor centre): that offset is found by matching centre-view
detections to the truth images and must be one constant for every plane.

Measured (this machine, numbers quoted in the assertions' comments): see
``test_leave_one_plane_out_accuracy`` and ``test_held_out_card_accuracy``.
"""

from __future__ import annotations

import json
from dataclasses import dataclass, field, replace
from pathlib import Path

import numpy as np
import pandas as pd
import pytest
from scipy.spatial import cKDTree

from plenoptrack.calibration import (
    CalibratedSampler,
    CalibrationFile,
    TargetImage,
    calibrate,
    diagnose,
    dot_table,
    fit_model,
    measure_targets,
    read_manifest,
    reconcile_planes,
    write_report,
)
from plenoptrack.calibration.manifest import z_from_filename
from plenoptrack.calibration.measure import apply_dot_tables
from plenoptrack.calibration.targets import detect_target, find_dots
from plenoptrack.camera import Camera
from plenoptrack.defaults import CALIBRATION_METHODS as METHOD_NAMES
from plenoptrack.errors import PlenoptrackError
from plenoptrack.io import write_tiff
from plenoptrack.lightfield import decode, perspective_views, refocus
from plenoptrack.simulate import DotCard, White, ideal_grid, render, small_camera

RAYS = 16


# ----------------------------------------------------------------------------- rigs


@dataclass
class Rig:
    """A rendered calibration series with everything fitted on it."""

    name: str
    cam: Camera
    spacing: float
    diam: float
    tilt: tuple[float, float]
    zs: np.ndarray
    held_z: float
    grid: object = None
    white: np.ndarray | None = None
    targets: list[TargetImage] = field(default_factory=list)
    truth: dict[float, pd.DataFrame] = field(default_factory=dict)
    obs: pd.DataFrame | None = None
    models: dict = field(default_factory=dict)
    diags: dict = field(default_factory=dict)
    held_obs: pd.DataFrame | None = None
    held_truth: pd.DataFrame | None = None
    held_views: object = None

    @property
    def res(self):
        return self.cam.resolution()


def _distorted(cam: Camera, k1: float) -> Camera:
    return replace(cam, main_lens=replace(cam.main_lens, distortion_k1=k1))


def _render_card(rig: Rig, z: float, seed: int):
    return render(rig.cam, DotCard(float(z), rig.spacing, rig.diam), noise=True,
                  rays_per_pixel=RAYS, tilt_deg=rig.tilt, seed=seed)


def _views(rig: Rig, image: np.ndarray):
    return perspective_views(decode(image, rig.grid, white=rig.white, camera=rig.cam))


def _build(rig: Rig, folder: Path, seed0: int) -> Rig:
    """Render the series (cached as TIFFs in ``folder``), measure once, fit all methods."""
    rig.grid = ideal_grid(rig.cam)
    rig.white = render(rig.cam, White(), noise=False, rays_per_pixel=RAYS).image
    for k, z in enumerate(rig.zs):
        r = _render_card(rig, z, seed0 + k)
        p = folder / f"card_z{z:+06.2f}mm.tif"
        write_tiff(p, np.rint(r.image).astype(np.uint16))
        rig.targets.append(TargetImage(p, float(z)))
        rig.truth[float(z)] = r.truth["dots"]
    rig.obs = measure_targets(rig.targets, rig.grid, spacing_mm=rig.spacing, camera=rig.cam,
                              white=rig.white, vdw=True)
    for m in METHOD_NAMES:
        rig.models[m] = fit_model(rig.obs, m, camera=rig.cam)
        rig.diags[m] = diagnose(rig.models[m], rig.obs, method=m, camera=rig.cam)
    r = _render_card(rig, rig.held_z, seed0 + 1000)  # a new noise seed
    rig.held_views = _views(rig, r.image)
    rig.held_obs = detect_target(rig.held_views, spacing_mm=rig.spacing, z_mm=rig.held_z)
    rig.held_obs["plane"] = 0
    rig.held_truth = r.truth["dots"]
    return rig


@pytest.fixture(scope="module")
def rig_a(tmp_path_factory) -> Rig:
    cam = _distorted(small_camera(width_px=800, height_px=600), 0.05)
    rig = Rig("A", cam, 0.8, 0.4, (3.0, -2.0), np.linspace(-9, 9, 7), 4.5)
    return _build(rig, tmp_path_factory.mktemp("rig_a"), 100)


@pytest.fixture(scope="module")
def rig_b(tmp_path_factory) -> Rig:
    cam = _distorted(small_camera(width_px=720, height_px=540, layout="rectangular",
                                  rotation_deg=1.5, magnification=-0.35), -0.04)
    rig = Rig("B", cam, 1.2, 0.6, (-2.0, 4.0), np.linspace(-18, 18, 7), -9.0)
    return _build(rig, tmp_path_factory.mktemp("rig_b"), 200)


@pytest.fixture(params=["A", "B"])
def rig(request) -> Rig:
    return request.getfixturevalue("rig_a" if request.param == "A" else "rig_b")


# ----------------------------------------------------------------------------- truth


def _truth_ij(det: pd.DataFrame, truth: pd.DataFrame, spacing_st: float) -> np.ndarray:
    """Simulator (i, j) of centre-view detections, by nearest chief-ray image (s, t)."""
    c = det[(det.du_px == 0) & (det.dv_px == 0)]
    d, k = cKDTree(truth[["s_mm", "t_mm"]].to_numpy()).query(c[["s_mm", "t_mm"]].to_numpy())
    assert d.max() < 0.25 * spacing_st  # an unambiguous match
    return np.column_stack([c.i.to_numpy(), c.j.to_numpy(),
                            truth.i.to_numpy()[k], truth.j.to_numpy()[k]])


def _offsets(obs: pd.DataFrame, rig: Rig) -> dict[int, set[tuple[int, int]]]:
    """Per plane: the set of (truth - ours) index offsets over its centre-view dots."""
    sp_st = rig.spacing * -rig.cam.optics.M
    out = {}
    for k, z in enumerate(rig.zs):
        m = _truth_ij(obs[obs.plane == k], rig.truth[float(z)], sp_st)
        out[k] = set(map(tuple, (m[:, 2:] - m[:, :2]).tolist()))
    return out


def _origin_offset(rig: Rig) -> np.ndarray:
    """(oi, oj): simulator indices of the calibration's origin dot (same for all planes)."""
    offs = _offsets(rig.obs, rig)
    allv = set().union(*offs.values())
    assert len(allv) == 1, f"inconsistent dot indices across planes: {offs}"
    return np.array(next(iter(allv)), dtype=float)


def _held_errors(rig: Rig, model) -> np.ndarray:
    """(P, 3) triangulated - true positions (calibration frame, mm) of the held-out card."""
    keys, _, uv, st = dot_table(rig.held_obs)
    b = model.triangulate_many(uv, st)
    m = _truth_ij(rig.held_obs, rig.held_truth, rig.spacing * -rig.cam.optics.M)
    t = rig.held_truth.set_index(["i", "j"])
    ours_to_truth = {(a, b_): (c, d) for a, b_, c, d in m.tolist()}
    o = _origin_offset(rig)
    true = []
    for _, i, j in keys:
        ti, tj = ours_to_truth[(i, j)]
        row = t.loc[(ti, tj)]
        true.append((row.x_mm - o[0] * rig.spacing, row.y_mm - o[1] * rig.spacing, row.z_mm))
    return b.xyz - np.array(true)


def _rms(e: np.ndarray) -> np.ndarray:
    return np.sqrt(np.mean(e**2, axis=0))


def _rms3(e: np.ndarray) -> float:
    return float(np.sqrt(np.mean(np.sum(e**2, axis=1))))


# ----------------------------------------------------------------------------- accuracy


def test_rigs_calibrate_inside_their_depth_of_field(rig):
    r = rig.res
    assert r.z_near_mm < rig.zs.min() and rig.zs.max() < r.z_far_mm
    assert rig.zs.min() < rig.held_z < rig.zs.max() and rig.held_z not in rig.zs
    assert rig.obs.plane.nunique() == len(rig.zs)
    assert rig.diags["dlfc"].summary["n_dots"] >= 7 * 30


def test_leave_one_plane_out_accuracy(rig):
    """Each interior plane triangulated by a model fitted without it (``diagnose``).

    Measured: A  dlfc x/y/z 0.004/0.005/0.08 mm (0.03 dz), vdw 0.017/0.014/0.08,
    thin lens 0.05/0.04/0.44;  B  dlfc ..., see the report.
    """
    dz, dx = rig.res.dz_mm, rig.res.dx_mm
    s = {m: rig.diags[m].summary for m in METHOD_NAMES}
    for m in METHOD_NAMES:
        assert len(rig.diags[m].heldout) == len(rig.zs) - 2
    d = s["dlfc"]
    assert d["heldout_rms_z_mm"] <= 0.04 * dz
    assert d["heldout_rms_x_mm"] <= 0.15 * dx and d["heldout_rms_y_mm"] <= 0.15 * dx

    def rms3(m):
        return float(np.sqrt(sum(s[m][f"heldout_rms_{a}_mm"] ** 2 for a in "xyz")))

    print(rig.name, {m: [round(s[m][f"heldout_rms_{a}_mm"], 4) for a in "xyz"] for m in s})
    assert rms3("dlfc") * 2 <= rms3("thinlens")
    # in-plane the DLFC is far better than the VDW, whose (x, y) come from focal stacks
    for a in "xy":
        assert s["dlfc"][f"heldout_rms_{a}_mm"] < s["vdw"][f"heldout_rms_{a}_mm"]
    if rig.name == "A":
        assert rms3("vdw") < rms3("thinlens")
    else:
        # Rig B (M = -0.35, dz = 5.45 mm): the VDW is WORSE than the thin lens. Its input,
        # the focal-stack depth of each card, carries a per-plane offset of 0.1-1.3 mm
        # (0.02-0.25 dz) that jumps irregularly from plane to plane (focus-metric peak on
        # a stack 0.67 dz apart; a denser stack does not remove it), so the fitted cubic
        # Z mapping is off by about that much between planes: the held-out error is a
        # per-plane constant (mean ~ rms), not scatter.
        assert rms3("vdw") > rms3("thinlens")
        h = rig.diags["vdw"].heldout
        worst = h.rms_z_mm.idxmax()
        assert abs(h.mean_z_mm[worst]) >= 0.9 * h.rms_z_mm[worst]
        assert h.rms_z_mm.max() > 0.1 * dz


def test_held_out_card_accuracy(rig):
    """A card rendered separately (new noise seed) at a depth between calibration planes,
    triangulated through each calibration, against the simulator's truth."""
    dz, dx = rig.res.dz_mm, rig.res.dx_mm
    e = {m: _held_errors(rig, rig.models[m]) for m in METHOD_NAMES}
    print(rig.name, {m: _rms(v).round(4).tolist() for m, v in e.items()})
    assert len(e["dlfc"]) >= 40
    rx, ry, rz = _rms(e["dlfc"])
    assert rz <= 0.04 * dz
    assert rx <= 0.15 * dx and ry <= 0.15 * dx
    assert 2 * _rms3(e["dlfc"]) <= _rms3(e["thinlens"])
    if rig.name == "A":
        assert _rms3(e["vdw"]) < _rms3(e["thinlens"])
    else:  # see test_leave_one_plane_out_accuracy: VDW's focal-stack depth offsets
        assert _rms3(e["vdw"]) > _rms3(e["thinlens"])
        assert abs(e["vdw"][:, 2].mean()) >= 0.9 * _rms(e["vdw"])[2]


def test_order_4_dlfc_removes_the_distortion_depth_bowl(rig_a):
    """Why the cubic DLFC is not better than the VDW in depth on rig A (k1 = 0.05): with
    radial distortion the disparity ds/du scales with 1 - 3 k1 r^2 / R^2, i.e. the light
    field has terms X^2 Z u of degree 4 that a cubic in (X, Y, Z, u, v) cannot hold; its
    depth error is a bowl ~ Z r^2 (growing with |Z|). An order-4 DLFC holds them: it
    halves the depth error (leave-one-out on 11 planes -10 .. 10 mm: 0.093 -> 0.045 mm)."""
    e3 = _held_errors(rig_a, rig_a.models["dlfc"])
    m4 = fit_model(rig_a.obs, "dlfc", order=4)
    e4 = _held_errors(rig_a, m4)
    ev = _held_errors(rig_a, rig_a.models["vdw"])
    print("order 3", _rms(e3), "order 4", _rms(e4), "vdw", _rms(ev))
    assert _rms(e4)[2] < _rms(e3)[2]
    assert _rms3(e4) < _rms3(ev)
    # the bowl: depth error of the order-3 fit on the most defocused calibration plane
    # is mostly a + b r^2 (r the dot's distance from the image centre)
    k = int(np.argmax(np.abs(rig_a.zs)))
    train = rig_a.obs[rig_a.obs.plane != k]
    _, truth, uv, st = dot_table(rig_a.obs[rig_a.obs.plane == k])
    dzs = []
    for order in (3, 4):
        b = fit_model(train, "dlfc", order=order).triangulate_many(uv, st)
        dzs.append(b.xyz[:, 2] - truth[:, 2])
    c = truth[:, :2] - truth[:, :2].mean(axis=0)
    a = np.column_stack([np.ones(len(c)), (c**2).sum(axis=1)])
    resid = dzs[0] - a @ np.linalg.lstsq(a, dzs[0], rcond=None)[0]
    assert _rms(resid) < 0.6 * _rms(dzs[0])
    assert _rms(dzs[1]) < 0.7 * _rms(dzs[0])


def _analytic_obs(zs, seed: int) -> pd.DataFrame:
    """Dot observations of an analytic distorted light field (thin lens, radial distortion
    of the object point) with 0.5 um noise and 0.2 % gross mis-detections (+50 um)."""
    from plenoptrack.camera import ThinLens

    lens = ThinLens(105.0, -0.5)
    rng = np.random.default_rng(seed)
    g = np.arange(-8.0, 8.0 + 1e-9, 0.8)
    du = np.array([(a, b) for a in range(-5, 6) for b in range(-5, 6) if a * a + b * b < 30.25])
    uv_v = -du * 2.34
    rows = [(k, x, y, z, u, v) for k, z in enumerate(zs) for x in g for y in g
            for u, v in uv_v]
    p, x, y, z, u, v = np.array(rows).T
    scale = 1 + 2e-4 * (x**2 + y**2)
    s, t = lens.object_to_lightfield(x * scale, y * scale, z, u, v)
    st = np.column_stack([s, t]) + rng.normal(scale=5e-4, size=(len(s), 2))
    st[rng.choice(len(s), len(s) // 500, replace=False), 0] += 0.05
    return pd.DataFrame({"plane": p.astype(int), "X_mm": x, "Y_mm": y, "Z_mm": z, "u_mm": u,
                         "v_mm": v, "s_mm": st[:, 0], "t_mm": st[:, 1]})


def test_leave_one_plane_out_refits_from_summed_equations_match_fit_model(rig_a):
    """The DLFC refits of the held-out checks and of the order selection solve per-plane
    normal equations summed once (``PlaneFits``): the same model as ``fit_model`` of the
    table without the plane -- the same function to rounding, the same robust re-fit
    (that drops the spoiled observations), volume and noise table; and the held-out
    table of a rendered rig is that of refits of the rows."""
    from plenoptrack.calibration.diagnostics import _without_plane, heldout_errors
    from plenoptrack.calibration.models.fitting import PlaneFits

    obs = _analytic_obs(np.linspace(-10.0, 10.0, 7), seed=0)
    fits = PlaneFits(obs, 4)
    xyz, uv = obs[["X_mm", "Y_mm", "Z_mm"]].to_numpy(), obs[["u_mm", "v_mm"]].to_numpy()
    for k, order in ((3, 3), (2, 4), (0, 3)):
        ref = fit_model(_without_plane(obs, k), "dlfc", order=order)
        got = fits.fit_without([k], order)
        assert ref.n_dropped > 0 and got.n_dropped == ref.n_dropped
        np.testing.assert_allclose(got.project(xyz, uv), ref.project(xyz, uv), rtol=0,
                                   atol=1e-9)
        np.testing.assert_array_equal(got.volume, ref.volume)
        np.testing.assert_allclose(got.noise, ref.noise, rtol=1e-9)
        np.testing.assert_allclose(got.poly.rms, ref.poly.rms, rtol=1e-9)
    with pytest.raises(PlenoptrackError, match="more than 5 target depths"):
        fits.fit_without([0, 1, 2], 4)
    # the calibration itself from the summed equations: fit_model's model, normalised
    # as it normalises (the same coefficients and condition number to rounding)
    for order in (3, 4):
        ref = fit_model(obs, "dlfc", order=order)
        got = fit_model(obs, "dlfc", order=order, fits=fits)
        assert got.n_dropped == ref.n_dropped > 0
        np.testing.assert_array_equal(got.poly.in_centre, ref.poly.in_centre)
        np.testing.assert_array_equal(got.poly.in_scale, ref.poly.in_scale)
        np.testing.assert_allclose(got.poly.coef, ref.poly.coef, rtol=0, atol=1e-9)
        assert got.condition_number == pytest.approx(ref.condition_number, rel=1e-9)
        np.testing.assert_array_equal(got.volume, ref.volume)
        np.testing.assert_allclose(got.noise, ref.noise, rtol=1e-9)
        np.testing.assert_allclose(got.poly.rms, ref.poly.rms, rtol=1e-9)
    # observations that no longer span the table's ranges normalise otherwise: refused
    assert not fits._same_ranges(ref.volume * 0.5, np.zeros(0, dtype=np.int64))
    # the held-out table of a rendered rig against refits of the rows themselves
    obs = rig_a.obs
    fast, _ = heldout_errors(obs, "dlfc", order=3, max_dots=None)
    slow = []
    for k in range(1, len(rig_a.zs) - 1):
        m = fit_model(_without_plane(obs, k), "dlfc", order=3)
        _, truth, uv_k, st_k = dot_table(obs[obs.plane == k])
        e = m.triangulate_many(uv_k, st_k).xyz - truth
        slow.append(np.sqrt(np.mean(e**2, axis=0)))
    np.testing.assert_allclose(fast[["rms_x_mm", "rms_y_mm", "rms_z_mm"]].to_numpy(),
                               np.array(slow), rtol=1e-6)


def _dot_table_by_pandas(obs: pd.DataFrame, min_views: int = 5):
    """The grouping of ``dot_table`` by pandas (its earlier implementation)."""
    views = np.sort(obs.view.unique())
    col = np.full(views.max() + 1, -1, dtype=np.int64)
    col[views] = np.arange(len(views))
    g = obs.groupby(["plane", "i", "j"], sort=True)
    sizes = g.size()
    sizes = sizes[sizes >= min_views]
    keys = list(sizes.index)
    pid = pd.Series(np.arange(len(keys)), index=sizes.index)
    sel = obs.set_index(["plane", "i", "j"]).loc[sizes.index].reset_index()
    p = pid.loc[pd.MultiIndex.from_frame(sel[["plane", "i", "j"]])].to_numpy()
    v = col[sel.view.to_numpy()]
    uv = np.full((len(keys), len(views), 2), np.nan)
    st = np.full_like(uv, np.nan)
    uv[p, v] = sel[["u_mm", "v_mm"]].to_numpy()
    st[p, v] = sel[["s_mm", "t_mm"]].to_numpy()
    truth = sel.groupby(["plane", "i", "j"], sort=True)[["X_mm", "Y_mm", "Z_mm"]].first()
    return keys, truth.to_numpy(float), uv, st


def test_dot_table_groups_the_observations_as_pandas_does(rig_a):
    """``dot_table`` (one sort of integer keys) against a pandas group-by: the same dots,
    in the same order, with the same views and known positions."""
    obs = rig_a.obs
    rng = np.random.default_rng(2)
    for sub in (obs, obs[obs.plane == 3], obs.iloc[rng.permutation(len(obs))[:20000]]):
        for min_views in (5, 40):
            got, want = dot_table(sub, min_views), _dot_table_by_pandas(sub, min_views)
            assert [tuple(map(int, k)) for k in got[0]] == [tuple(map(int, k))
                                                             for k in want[0]]
            for a, b in zip(got[1:], want[1:], strict=True):
                np.testing.assert_array_equal(a, b)


def test_noise_table_is_the_median_by_aperture_ring():
    """The noise table's per-ring medians against a pandas group-by."""
    from plenoptrack.calibration.models.fitting import _Rings

    rng = np.random.default_rng(1)
    du = np.array([(a, b) for a in range(-3, 4) for b in range(-3, 4) if a * a + b * b < 10])
    uv = (du * 2.34)[rng.integers(0, len(du), 5001)]
    res = rng.normal(scale=1e-3, size=(5001, 2))
    res[uv[:, 0] == 0] = 0.0  # a ring of exact fits is left out ...
    rho = np.round(np.hypot(uv[:, 0], uv[:, 1]), 6)
    g = pd.DataFrame({"rho": np.repeat(rho, 2), "r": np.abs(res).ravel()}).groupby(
        "rho").r.median() * 1.4826
    g = g[g > 0]
    got = _Rings(uv).noise(res)
    np.testing.assert_array_equal(got, np.column_stack([g.index.to_numpy(float),
                                                        g.to_numpy(float)]))


# ----------------------------------------------------------------------------- indices


def test_reconcile_planes_one_offset_for_a_drifting_traverse():
    """A traverse 9 deg off the viewing axis (plus a shift): the card's image drifts by
    0.4 dot spacings per plane, so the dot nearest the sensor centre -- each plane's own
    origin -- changes between depths. After ``reconcile_planes`` our (i, j) minus the
    simulator's (i, j) of the same physical dot is one constant for every plane."""
    cam = small_camera(width_px=480, height_px=360)
    rig = Rig("drift", cam, 0.8, 0.4, (0.0, 9.0), np.linspace(-6, 6, 7), 0.0)
    rig.grid = ideal_grid(cam)
    rig.white = render(cam, White(), noise=False, rays_per_pixel=RAYS).image
    parts = []
    for k, z in enumerate(rig.zs):
        r = render(cam, DotCard(float(z), 0.8, 0.4), noise=True, rays_per_pixel=RAYS,
                   tilt_deg=rig.tilt, translation_mm=(0.3, -0.2, 0.0), seed=300 + k)
        rig.truth[float(z)] = r.truth["dots"]
        o = detect_target(_views(rig, r.image), spacing_mm=0.8, z_mm=float(z))
        o["plane"] = k
        parts.append(o)
    raw = pd.concat(parts, ignore_index=True)
    before = _offsets(raw, rig)
    assert all(len(v) == 1 for v in before.values())  # each plane is self-consistent
    assert len(set().union(*before.values())) >= 3  # but the origin dot moves
    rec = reconcile_planes(raw, 0.8)
    after = _offsets(rec, rig)
    assert len(set().union(*after.values())) == 1
    np.testing.assert_allclose(rec.X_mm, rec.i * 0.8)
    np.testing.assert_allclose(rec.Y_mm, rec.j * 0.8)
    # the middle plane keeps its own origin (the calibration frame's origin dot)
    mid = len(rig.zs) // 2
    assert after[mid] == before[mid]


# ----------------------------------------------------------------------------- manifest


def _touch(path: Path) -> Path:
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_bytes(b"")
    return path


def test_manifest_relative_paths_and_depths_from_names(tmp_path):
    _touch(tmp_path / "imgs" / "card_z-05.00mm.tif")
    _touch(tmp_path / "imgs" / "card_z+02.50mm.tif")
    _touch(tmp_path / "imgs" / "other.tif")
    man = tmp_path / "sub" / "targets.csv"
    man.parent.mkdir()
    man.write_text("file,z_mm\n../imgs/card_z-05.00mm.tif,\n../imgs/card_z+02.50mm.tif,\n"
                   "../imgs/other.tif,7.25\n")
    t = read_manifest(man)
    assert [x.z_mm for x in t] == [-5.0, 2.5, 7.25]
    assert t[0].path == man.parent / "../imgs/card_z-05.00mm.tif" and t[0].path.exists()
    man2 = tmp_path / "imgs" / "nodepth.csv"  # no z_mm column at all
    man2.write_text("file\ncard_z-05.00mm.tif\ncard_z+02.50mm.tif\n")
    assert [x.z_mm for x in read_manifest(man2)] == [-5.0, 2.5]
    assert z_from_filename("a_z+05.00mm_z-1.5mm.tif") == -1.5
    assert z_from_filename("card.tif") is None


@pytest.mark.parametrize("text, what", [
    ("file,z_mm\nmissing.tif,1.0\n", "does not exist"),
    ("file,z_mm\nother.tif,\n", "no z_mm"),
    ("name,z_mm\nother.tif,1\n", "'file' column"),
    ("file,z_mm\n", "no target images"),
])
def test_manifest_errors_are_one_line_and_name_the_manifest(tmp_path, text, what):
    _touch(tmp_path / "other.tif")
    man = tmp_path / "targets.csv"
    man.write_text(text)
    with pytest.raises(PlenoptrackError, match=what) as exc:
        read_manifest(man)
    assert exc.value.path == str(man)
    assert "\n" not in str(exc.value)


def test_manifest_per_dot_table_replaces_xyz(tmp_path, rig_a):
    """Non-planar target: a ``dots`` table (i, j, X_mm, Y_mm, Z_mm) replaces the grid
    positions of that plane; dots missing from the table are dropped."""
    _touch(tmp_path / "globe_z+01.00mm.tif")
    known = pd.DataFrame({"i": [0, 1, -1, 2], "j": [0, 0, 1, -2]})
    known["X_mm"] = known.i * 0.81 + 0.01
    known["Y_mm"] = known.j * 0.79
    known["Z_mm"] = 1.0 + 0.05 * (known.i**2 + known.j**2)
    known.to_csv(tmp_path / "globe_dots.csv", index=False)
    man = tmp_path / "t.csv"
    man.write_text("file,z_mm,dots\nglobe_z+01.00mm.tif,,globe_dots.csv\n")
    (tg,) = read_manifest(man)
    assert tg.z_mm == 1.0 and len(tg.dots) == 4
    # the same table applied to plane 3 of rig A's observations
    k = 3
    tgs = [TargetImage(t.path, t.z_mm) for t in rig_a.targets]
    tgs[k] = TargetImage(tgs[k].path, tgs[k].z_mm, tg.dots)
    before = rig_a.obs.copy()
    out = apply_dot_tables(rig_a.obs, tgs, 0.8)
    pd.testing.assert_frame_equal(rig_a.obs, before)  # the input is not modified
    p = out[out.plane == k]
    assert set(zip(p.i, p.j, strict=True)) <= set(zip(known.i, known.j, strict=True))
    assert len(p) >= 3 * 20  # four dots, most views each
    m = p.merge(known, on=["i", "j"], suffixes=("", "_k"))
    np.testing.assert_allclose(m[["X_mm", "Y_mm", "Z_mm"]].to_numpy(),
                               m[["X_mm_k", "Y_mm_k", "Z_mm_k"]].to_numpy())
    other = out[out.plane != k]
    assert len(other) == (rig_a.obs.plane != k).sum()
    bad = tmp_path / "bad_dots.csv"
    bad.write_text("i,j,X_mm\n0,0,0\n")
    man.write_text("file,z_mm,dots\nglobe_z+01.00mm.tif,,bad_dots.csv\n")
    with pytest.raises(PlenoptrackError, match="per-dot table needs columns") as exc:
        read_manifest(man)
    assert exc.value.path == str(bad)


# ----------------------------------------------------------------------------- file


def _cal_file(rig: Rig, method: str) -> CalibrationFile:
    offs = rig.obs[["view", "du_px", "dv_px"]].drop_duplicates().sort_values("view")
    return CalibrationFile(rig.models[method], rig.grid.fingerprint(), rig.spacing, 11,
                           offs[["du_px", "dv_px"]].to_numpy(float),
                           None if method == "thinlens" else 3, rig.diags[method].summary)


@pytest.mark.parametrize("method", METHOD_NAMES)
def test_calibration_file_round_trip(tmp_path, rig_a, method):
    cal = _cal_file(rig_a, method)
    p = tmp_path / f"{method}.json"
    cal.save(p)
    back = CalibrationFile.load(p, rig_a.grid)
    assert back.method == method and back.spacing_mm == 0.8
    assert back.mla_fingerprint == rig_a.grid.fingerprint()
    rng = np.random.default_rng(1)
    vol = rig_a.models[method].volume
    xyz = rng.uniform(vol[:, 0], vol[:, 1], (200, 3))
    uv = rng.uniform(-10, 10, (200, 2))
    np.testing.assert_allclose(back.model.project(xyz, uv), cal.model.project(xyz, uv),
                               rtol=0, atol=1e-12)
    np.testing.assert_allclose(back.model.noise, cal.model.noise, rtol=0, atol=0)
    keys, _, uv_h, st_h = dot_table(rig_a.held_obs)
    a = cal.model.triangulate_many(uv_h[:5], st_h[:5]).xyz
    b = back.model.triangulate_many(uv_h[:5], st_h[:5]).xyz
    np.testing.assert_allclose(a, b, rtol=0, atol=1e-9)
    d = json.loads(p.read_text())
    assert d["format"] == "plenoptrack.calibration" and d["version"] == 1
    assert len(d["views_offsets_px"]) == rig_a.obs.view.nunique()


def test_calibration_file_refuses_another_grid_and_bad_files(tmp_path, rig_a, rig_b):
    p = tmp_path / "cal.json"
    _cal_file(rig_a, "dlfc").save(p)
    with pytest.raises(PlenoptrackError, match="another microlens grid") as exc:
        CalibrationFile.load(p, rig_b.grid)
    assert exc.value.path == str(p)
    d = json.loads(p.read_text())
    cases = {
        "format": ({**d, "format": "plenoptrack.mla"}, "not a plenoptrack calibration"),
        "version": ({**d, "version": 99}, "version 99 is not supported"),
        "missing": ({k: v for k, v in d.items() if k != "model"}, "incomplete or malformed"),
        "method": ({**d, "model": {**d["model"], "method": "nope"}}, "unknown calibration"),
        "mismatch": ({**d, "method": "vdw"}, "does not match"),
    }
    for name, (content, what) in cases.items():
        q = tmp_path / f"{name}.json"
        q.write_text(json.dumps(content))
        with pytest.raises(PlenoptrackError, match=what) as exc:
            CalibrationFile.load(q)
        assert exc.value.path == str(q) and "\n" not in str(exc.value), name
    q = tmp_path / "corrupt.json"
    q.write_text(p.read_text()[:200])
    with pytest.raises(PlenoptrackError, match="not a valid JSON") as exc:
        CalibrationFile.load(q)
    assert exc.value.path == str(q)


@pytest.mark.parametrize("method", ["dlfc", "vdw"])
def test_too_few_planes_for_the_order_is_a_clear_error(rig_a, method):
    cam = rig_a.cam
    with pytest.raises(PlenoptrackError, match=r"more than 4 target depths"):
        calibrate(rig_a.targets[:4], rig_a.grid, spacing_mm=0.8, method=method, order=3,
                  camera=cam)
    # the same check in the fit itself (4 planes of real observations)
    sub = rig_a.obs[rig_a.obs.plane < 4].copy()
    sd = rig_a.obs.attrs["stack_dots"]
    sub.attrs = {"stack_dots": sd[sd.plane < 4]}
    with pytest.raises(PlenoptrackError, match=r"more than 4 target depths|at least 5|too few"):
        fit_model(sub, method, order=3, camera=cam)
    m = fit_model(sub, method, order=2, camera=cam)  # 4 > 2 + 1 planes: fine
    assert m.method == method
    with pytest.raises(PlenoptrackError, match="unknown calibration method"):
        fit_model(sub, "poly", camera=cam)


def test_report_writes_tables_and_figure(tmp_path, rig_a):
    paths = write_report(rig_a.diags["dlfc"], tmp_path / "rep")
    names = {p.name for p in paths}
    assert {"residuals_by_depth.csv", "residuals_by_view.csv", "heldout_errors.csv",
            "summary.json", "residuals.png"} <= names
    by_depth = pd.read_csv(tmp_path / "rep" / "residuals_by_depth.csv")
    np.testing.assert_allclose(by_depth.Z_mm, rig_a.zs)
    assert (by_depth.rms_mm < 0.02).all()  # microlens plane, mm (a few um)
    assert (tmp_path / "rep" / "residuals.png").read_bytes()[:4] == b"\x89PNG"


# ----------------------------------------------------------------------------- refocus


def test_calibrated_refocus_puts_dots_where_the_centre_view_sees_them(rig_a):
    """Refocusing through the DLFC at the held-out card's depth: every output pixel
    (s', t') shows the object point (X, Y, Z) the centre view sees there, so the dots of
    the card appear at model.project((X, Y, Z), (0, 0)) of their true positions, and are
    sharper in the outer field than in thin-lens refocusing at the same depth (the
    distortion changes the disparity towards the corners, k1 = 0.05)."""
    views = rig_a.held_views
    model = rig_a.models["dlfc"]
    img_c = refocus(views, sampler=CalibratedSampler(model, rig_a.held_z))
    img_t = refocus(views, z_mm=rig_a.held_z)
    o = _origin_offset(rig_a)
    t = rig_a.held_truth
    xyz = np.column_stack([t.x_mm - o[0] * 0.8, t.y_mm - o[1] * 0.8, t.z_mm])
    st_pred = model.project(xyz, np.zeros((1, 2)))
    rr, cc = views.pixel_of_st(st_pred[:, 0], st_pred[:, 1])
    pred = np.column_stack([cc, rr])

    def dots(img):
        d = find_dots(img, dark=True)
        return d[["col", "row"]].to_numpy(), d

    xy_c, d_c = dots(img_c)
    dist, k = cKDTree(pred).query(xy_c)
    ok = dist < 2.0
    assert ok.sum() >= 0.9 * len(xy_c) >= 40
    err_px = xy_c[ok] - pred[k[ok]]
    # view pixels: 1 px = one microlens-plane step (~0.07 mm); the dots land within
    # a tenth of a pixel RMS of where the calibration says the centre view sees them
    assert np.sqrt(np.mean(err_px**2)) < 0.15
    # contrast: the dark dot centres are darker (sharper) through the calibration
    h, w = img_c.shape
    r = np.hypot(pred[:, 0] - w / 2, pred[:, 1] - h / 2)
    inside = (pred[:, 0] > 3) & (pred[:, 0] < w - 4) & (pred[:, 1] > 3) & (pred[:, 1] < h - 4)
    outer = inside & (r > np.quantile(r[inside], 0.5))

    def centre_level(img):
        v = img[np.rint(pred[outer, 1]).astype(int), np.rint(pred[outer, 0]).astype(int)]
        return np.nanmedian(v) / np.nanmedian(img)

    print("dot centre / card level: calibrated", centre_level(img_c), "thin lens",
          centre_level(img_t))
    assert centre_level(img_c) < centre_level(img_t)


# ----------------------------------------------------------------------------- registry


def test_one_method_registry_over_the_method_names():
    """The registry maps exactly the names of ``defaults.CALIBRATION_METHODS``, in their
    order, to classes that carry that name; an unknown name is one clear error wherever
    it enters (fitting, the whole calibration, a saved file)."""
    from plenoptrack.calibration.models.registry import METHODS, model_class

    assert tuple(METHODS) == METHOD_NAMES
    assert all(cls.method == name for name, cls in METHODS.items())
    assert all(model_class(name) is cls for name, cls in METHODS.items())
    with pytest.raises(PlenoptrackError, match="unknown calibration method 'poly'; choose "
                       "one of dlfc, vdw, thinlens"):
        model_class("poly")
    obs = pd.DataFrame({c: [0.0] for c in ("X_mm", "Y_mm", "Z_mm", "u_mm", "v_mm", "s_mm",
                                           "t_mm")})
    with pytest.raises(PlenoptrackError, match="unknown calibration method"):
        fit_model(obs, "poly")
    # the flags that replace comparisons of names
    flags = {n: (c.needs_optics, c.needs_focal_stacks, c.has_order, c.auto_order,
                 c.robust_refit) for n, c in METHODS.items()}
    assert flags == {"dlfc": (False, False, True, True, True),
                     "vdw": (True, True, True, False, False),
                     "thinlens": (True, False, False, False, False)}


def test_old_import_paths_of_the_calibration_stage_still_work():
    """``plenoptrack.calibration.fit`` re-exports the names that moved out of it; the old
    module paths answer with the new modules (``plenoptrack._moved``)."""
    import importlib
    import warnings

    from plenoptrack.calibration import fit, measure, models

    for name in fit.__all__:
        assert hasattr(fit, name), name
    assert fit.CalibrationFile is CalibrationFile and fit.measure_targets is measure_targets
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", DeprecationWarning)
        old_vdw = importlib.import_module("plenoptrack.calibration.vdw")
        old_targets = importlib.import_module("plenoptrack.targets")
    assert old_vdw.VDW is models.VDW and old_vdw.measure_stack_dots is not None
    assert old_targets.detect_target is detect_target is measure.detect_target
