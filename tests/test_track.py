"""Linking and velocities (``plenoptrack.track``) and the tracking score
(``evaluate.score_tracks``) against synthetic sequences with known trajectories.

Positions carry the noise of the perspective method (sigma 0.005 mm in x, y and 0.05 mm in
depth); displacements are given in the small rig's in-plane and depth resolution
(``small_camera().resolution()``: dx = 0.154 mm, dz = 2.67 mm).
"""

from __future__ import annotations

import numpy as np
import pandas as pd
import pytest
import typer
from _cli import fails, ok
from scipy.optimize import linear_sum_assignment
from scipy.spatial import cKDTree

from plenoptrack.cli import app
from plenoptrack.cli.track import OPTION_OF
from plenoptrack.errors import ParameterError, PlenoptrackError
from plenoptrack.evaluate import score_tracks
from plenoptrack.simulate import small_camera
from plenoptrack.track import (
    LinkParams,
    link,
    match_points,
    read_sequence,
    track_derivatives,
    velocities,
)
from plenoptrack.track import _link_kernels as kern
from plenoptrack.track.params import HELP, METHODS

RES = small_camera().resolution()
DX, DZ = RES.dx_mm, RES.dz_mm
SIGMA = np.array([0.005, 0.005, 0.05])  # position noise, mm
BOX = np.array([[-8.0, 8.0], [-5.0, 5.0], [-15.0, 15.0]])
DT = 1e-3  # s
XYZ = ["x_mm", "y_mm", "z_mm"]
UVW = ["u_mm_s", "v_mm_s", "w_mm_s"]


# ---- synthetic sequences with truth


def _start(n, rng, min_sep=(2 * 0.154 * 8, 2 * 0.154 * 8, 2 * 2.0 * 2.671)):
    """``n`` points in BOX, no two within the ellipsoid of half-axes ``min_sep``."""
    pts = []
    while len(pts) < n:
        p = rng.uniform(BOX[:, 0], BOX[:, 1])
        if all(np.sum(((p - q) / min_sep) ** 2) > 1 for q in pts):
            pts.append(p)
    return np.array(pts)


def _table(pos, vel, dt=DT):
    """Truth table of positions (F, n, 3) and velocities (F, n, 3, per second)."""
    f, n, _ = pos.shape
    d = {"particle": np.tile(np.arange(n), f), "frame": np.repeat(np.arange(f), n),
         "t_s": np.repeat(np.arange(f) * dt, n), "diameter_mm": 0.5}
    for k, c in enumerate(XYZ):
        d[c] = pos[..., k].ravel()
    for k, c in enumerate(UVW):
        d[c] = vel[..., k].ravel()
    return pd.DataFrame(d)


def translation(n=40, frames=10, seed=0):
    """Uniform translation of 4 dx, 3 dx (5 dx in-plane) and 1 dz per frame."""
    rng = np.random.default_rng(seed)
    step = np.array([4 * DX, 3 * DX, DZ])
    x0 = _start(n, rng)
    pos = x0[None] + np.arange(frames)[:, None, None] * step
    return _table(pos, np.broadcast_to(step / DT, pos.shape))


def rotation(n=40, frames=10, seed=1):
    """Solid rotation about the optical axis (5 dx per frame at the outermost particle)
    with an axial drift of 1 dz per frame (a screw, a rigid motion)."""
    rng = np.random.default_rng(seed)
    x0 = _start(n, rng)
    omega = 5 * DX / np.hypot(x0[:, 0], x0[:, 1]).max()  # rad per frame
    k = np.arange(frames)[:, None]
    c, s = np.cos(omega * k), np.sin(omega * k)
    x = c * x0[:, 0] - s * x0[:, 1]
    y = s * x0[:, 0] + c * x0[:, 1]
    z = x0[:, 2] + DZ * k + 0 * x
    pos = np.stack([x, y, z], axis=-1)
    vel = np.stack([-omega * y, omega * x, DZ + 0 * x], axis=-1) / DT
    return _table(pos, vel)


def splash(n=60, frames=8, seed=3, dt=1e-3):
    """Droplets ejected radially from an impact point at the origin, with gravity (+y):
    crowded near the impact in the first frames, their paths crossing there."""
    rng = np.random.default_rng(seed)
    az = rng.uniform(0, 2 * np.pi, n)
    el = rng.uniform(0.2, 1.2, n)  # elevation above the film (-y is up)
    speed = rng.uniform(300.0, 900.0, n)  # mm/s
    v0 = np.stack([speed * np.cos(el) * np.cos(az), -speed * np.sin(el),
                   speed * np.cos(el) * np.sin(az)], axis=1)
    p0 = rng.normal(0, 0.3, (n, 3)) * [1, 0.2, 1]
    g = np.array([0.0, 9810.0, 0.0])
    t = (np.arange(frames) + 1) * dt
    pos = p0[None] + v0[None] * t[:, None, None] + 0.5 * g * t[:, None, None] ** 2
    vel = v0[None] + g * t[:, None, None]
    return _table(pos, vel, dt)


def noisy(truth, seed=0):
    """Found detections: the truth with position noise, its ids in ``true_id``."""
    rng = np.random.default_rng(seed)
    found = truth.drop(columns=["particle", *UVW]).rename(columns={})
    found["true_id"] = truth["particle"].to_numpy()
    found[XYZ] = truth[XYZ].to_numpy() + rng.normal(0, 1, (len(truth), 3)) * SIGMA
    return found


def frames_of(found):
    return [g.drop(columns=["frame"]).reset_index(drop=True)
            for _, g in found.groupby("frame", sort=True)]


# ---- the kernels against NumPy / SciPy references


def test_candidate_pairs_are_those_of_a_kd_tree():
    rng = np.random.default_rng(0)
    a, b = rng.uniform(0, 8, (300, 3)), rng.uniform(0, 8, (280, 3))
    ii, jj, d2 = kern.candidate_pairs(a, b, np.argsort(b[:, 0]))
    ref = cKDTree(a).sparse_distance_matrix(cKDTree(b), 1.0, output_type="ndarray")
    got = sorted(zip(ii.tolist(), jj.tolist(), strict=True))
    assert got == sorted(zip(ref["i"].tolist(), ref["j"].tolist(), strict=True))
    assert len(got) > 300  # dense enough to need the second pass of fill_pairs
    np.testing.assert_allclose(d2, np.sum((a[ii] - b[jj]) ** 2, axis=1))
    assert len(kern.candidate_pairs(a[:0], b, np.argsort(b[:, 0]))[0]) == 0


@pytest.mark.parametrize("shape", [(1, 1), (5, 5), (7, 12), (12, 7), (40, 40)])
def test_lsap_matches_scipy(shape):
    rng = np.random.default_rng(shape[0] * 100 + shape[1])
    for _ in range(5):
        c = rng.normal(size=shape)
        col = kern.lsap(c)
        r, cc = linear_sum_assignment(c)
        assert (col >= 0).sum() == min(shape) and len(set(col[col >= 0])) == min(shape)
        rows = np.flatnonzero(col >= 0)
        assert c[rows, col[rows]].sum() == pytest.approx(c[r, cc].sum(), abs=1e-12)
        assert np.array_equal(col[r], cc)  # continuous costs: the optimum is unique


def _ref_assignment(ii, jj, cost, n, m, offset):
    """The whole frame pair as one dense assignment (0 = no link)."""
    mat = np.zeros((n, m))
    mat[ii, jj] = cost - offset
    r, c = linear_sum_assignment(mat)
    link = np.full(n, -1)
    keep = mat[r, c] < 0
    link[r[keep]] = c[keep]
    return link


def test_solve_assignment_per_component_is_the_global_assignment():
    rng = np.random.default_rng(2)
    for n, m, box in [(200, 190, 6.0), (60, 80, 3.0), (5, 5, 30.0)]:
        a, b = rng.uniform(0, box, (n, 3)), rng.uniform(0, box, (m, 3))
        ii, jj, d2 = kern.candidate_pairs(a, b, np.argsort(b[:, 0]))
        for gain in (1.0, 2.0):
            got = kern.solve_assignment(ii, jj, d2, n, m, gain)
            assert np.array_equal(got, _ref_assignment(ii, jj, d2, n, m, gain))


def test_greedy_takes_the_closest_pairs_first():
    rng = np.random.default_rng(3)
    a, b = rng.uniform(0, 4, (80, 3)), rng.uniform(0, 4, (90, 3))
    ii, jj, d2 = kern.candidate_pairs(a, b, np.argsort(b[:, 0]))
    ref = np.full(80, -1)
    used = set()
    for e in np.argsort(d2, kind="stable"):
        if ref[ii[e]] < 0 and jj[e] not in used:
            ref[ii[e]] = jj[e]
            used.add(jj[e])
    assert np.array_equal(kern.greedy(ii, jj, d2, 80, 90), ref)


def _ref_link(found, radii, memory, velocity, method):
    """A plain Python linker: the same rules, with cKDTree and linear_sum_assignment."""
    inv = 1.0 / np.asarray(radii)
    frames = sorted(found["frame"].unique())
    tracks = []  # [frame, t, pos] lists
    pid = np.full(len(found), -1)
    by = {f: np.flatnonzero(found["frame"].to_numpy() == f) for f in frames}
    pos_all, t_all = found[XYZ].to_numpy(), found["t_s"].to_numpy()
    open_ = []
    for k, f in enumerate(frames):
        rows = by[f]
        t = t_all[rows[0]]
        open_ = [i for i in open_ if f - tracks[i][-1][0] <= memory + 1]
        pred = []
        for i in open_:
            tr = tracks[i]
            p = tr[-1][2].copy()
            if velocity and len(tr) >= 2:
                p = p + (tr[-1][2] - tr[-2][2]) / (tr[-1][1] - tr[-2][1]) * (t - tr[-1][1])
            pred.append(p)
        pred = np.array(pred).reshape(-1, 3) * inv
        det = pos_all[rows] * inv
        d2 = ((pred[:, None] - det[None]) ** 2).sum(-1)
        cand = d2 <= 1
        if method == "nearest":
            link = np.full(len(open_), -1)
            used = set()
            ia, ja = np.nonzero(cand)
            for e in np.argsort(d2[ia, ja], kind="stable"):
                if link[ia[e]] < 0 and ja[e] not in used:
                    link[ia[e]] = ja[e]
                    used.add(ja[e])
        else:
            cost, offset = d2, kern.LINK_GAIN
            if method == "best-estimate" and k + 1 < len(frames):
                nrows = by[frames[k + 1]]
                nxt, tn = pos_all[nrows] * inv, t_all[nrows[0]]
                cost, offset = np.full(d2.shape, 9.0), 2 * kern.LINK_GAIN
                for a, i in enumerate(open_):
                    tr = tracks[i]
                    for j in np.flatnonzero(cand[a]):
                        v = (pos_all[rows[j]] - tr[-1][2]) / (t - tr[-1][1])
                        acc = 0.0
                        if len(tr) >= 2:
                            v0 = (tr[-1][2] - tr[-2][2]) / (tr[-1][1] - tr[-2][1])
                            acc = 2 * (v - v0) / (t - tr[-2][1])
                        tau = tn - t
                        e = (pos_all[rows[j]] + v * tau + 0.5 * acc * tau ** 2) * inv
                        s = ((nxt - e) ** 2).sum(1).min() if len(nxt) else np.inf
                        cost[a, j] = s if s <= 1 else 1 + d2[a, j]
            mat = np.where(cand, cost - offset, 0.0)
            r, c = linear_sum_assignment(mat)
            link = np.full(len(open_), -1)
            keep = mat[r, c] < 0
            link[r[keep]] = c[keep]
        taken = set()
        for a, i in enumerate(open_):
            if link[a] >= 0:
                tracks[i].append((f, t, pos_all[rows[link[a]]]))
                pid[rows[link[a]]] = i
                taken.add(link[a])
        for j in range(len(rows)):
            if j not in taken:
                tracks.append([(f, t, pos_all[rows[j]])])
                pid[rows[j]] = len(tracks) - 1
                open_.append(len(tracks) - 1)
    return pid


@pytest.mark.parametrize("method", METHODS)
@pytest.mark.parametrize("memory,velocity", [(0, True), (2, False)])
def test_link_kernel_matches_a_python_linker(method, memory, velocity):
    """A dense random-walk field (many competing groups), frames dropped at random."""
    rng = np.random.default_rng(4)
    n, f = 80, 12
    pos = np.cumsum(rng.normal(0, 0.25, (f, n, 3)), axis=0) + rng.uniform(0, 6, (1, n, 3))
    truth = _table(pos, np.zeros_like(pos), dt=0.1)
    found = truth.sample(frac=0.9, random_state=1).sort_values("frame", kind="stable")
    found = found.reset_index(drop=True)
    radii = (0.6, 0.6, 0.9)
    seq = read_sequence(found)
    pid = kern.link_all(seq.positions, seq.t_frame, seq.frame_no, seq.starts,
                        1 / np.array(radii), memory, velocity, METHODS.index(method),
                        kern.LINK_GAIN)
    ref = _ref_link(seq.table, radii, memory, velocity, method)
    assert np.array_equal(pid, ref)


# ---- linking against truth


@pytest.mark.parametrize("motion", [translation, rotation])
@pytest.mark.parametrize("method", ["optimal", "best-estimate"])
def test_translation_and_rotation_are_linked_and_velocities_measured(motion, method):
    """40 spheres, 10 frames, 5 dx in-plane and 1 dz in depth per frame; search radii
    from the rig (8 dx in-plane, 2 dz in depth): link precision >= 0.99, recall >= 0.97,
    velocity RMS error <= 0.5 dx/dt in-plane and 0.5 dz/dt in depth."""
    truth = motion()
    tr = link(frames_of(noisy(truth)), dt_s=DT, rig=small_camera(), method=method)
    s = score_tracks(tr, truth)
    assert s.link_precision >= 0.99 and s.link_recall >= 0.97
    assert s.n_tracks == 40 and s.complete_fraction == 1.0 and s.purity == 1.0
    u, v, w = s.rms_velocity_mm_s
    assert u <= 0.5 * DX / DT and v <= 0.5 * DX / DT and w <= 0.5 * DZ / DT
    # the errors are those of the position noise, far below the targets
    assert w < 0.05 * DZ / DT and max(u, v) < 0.2 * DX / DT


def test_optimal_linker_beats_nearest_neighbour_on_crossing_paths():
    """A case nearest-neighbour gets wrong: B's detection at 1.7 mm is A's only
    candidate, but the pair closest of all (B -> 0.6) is taken first; the assignment
    links A -> 0.6 and B -> 1.7 (total 0.85 mm^2 against one link and two breaks)."""
    f0 = pd.DataFrame({"x_mm": [0.0, 1.0], "y_mm": 0.0, "z_mm": 0.0, "true_id": [0, 1]})
    f1 = pd.DataFrame({"x_mm": [0.6, 1.7], "y_mm": 0.0, "z_mm": 0.0, "true_id": [0, 1]})
    for method, n_tracks in [("optimal", 2), ("nearest", 3)]:
        tr = link([f0, f1], search_range_mm=(1.0, 1.0, 1.0), method=method)
        assert tr["particle"].nunique() == n_tracks
        by_track = tr.groupby("particle")["true_id"].nunique()
        assert (by_track == 1).all() == (method == "optimal")


def test_splash_crossings_optimal_precision_beats_nearest():
    """60 droplets ejected from one impact point within 0.3 mm (paths crossing there):
    the assignment's link precision is well above nearest-neighbour's, and the
    four-frame best estimate, which looks one frame ahead, does better still."""
    truth = splash()
    found = frames_of(noisy(truth, seed=5))
    prec = {}
    for method in METHODS:
        tr = link(found, dt_s=1e-3, search_range_mm=(1.0, 1.0, 1.0), method=method)
        prec[method] = score_tracks(tr, truth).link_precision
    assert prec["optimal"] > prec["nearest"] + 0.05
    assert prec["best-estimate"] > prec["optimal"] > 0.9


@pytest.mark.parametrize("memory,n_tracks", [(1, 40), (0, 41)])
def test_a_particle_missed_in_one_frame(memory, n_tracks):
    """memory=1: a particle missing from frame 5 keeps its id; memory=0: two tracks."""
    found = noisy(translation())
    gone = (found["true_id"] == 7) & (found["frame"] == 5)
    tr = link(found[~gone], dt_s=DT, rig=small_camera(), memory=memory)
    assert tr["particle"].nunique() == n_tracks
    ids = tr.loc[tr["true_id"] == 7, "particle"].unique()
    assert len(ids) == (1 if memory else 2)
    assert (tr.groupby("particle")["true_id"].nunique() == 1).all()
    # the track across the gap predicts over two frame intervals
    seven = tr[tr["true_id"] == 7].sort_values("frame")
    np.testing.assert_allclose(seven["u_mm_s"], 4 * DX / DT, rtol=0.1)


def test_a_pair_of_frames_and_a_track_of_one():
    """Two frames (a double-pulsed pair): every particle linked, velocities the
    displacement over dt; a particle seen once (it leaves the field) is a track of
    length one with NaN velocities."""
    truth = translation(frames=2)
    found = noisy(truth)
    found = found[~((found["true_id"] == 3) & (found["frame"] == 1))]
    tr = link(found, dt_s=DT, rig=small_camera())
    assert tr["particle"].nunique() == 40
    one = tr[tr["true_id"] == 3]
    assert len(one) == 1 and one[UVW].isna().all(axis=None)
    two = tr[tr["true_id"] != 3]
    assert (two.groupby("particle")["true_id"].nunique() == 1).all()
    np.testing.assert_allclose(two["u_mm_s"], 4 * DX / DT, atol=5 * 0.0071 / DT)
    np.testing.assert_allclose(two["w_mm_s"], DZ / DT, atol=5 * 0.071 / DT)
    assert list(tr.columns[:6]) == ["particle", "frame", "t_s", *XYZ]
    assert list(tr.columns[-3:]) == UVW and "diameter_mm" in tr.columns


def test_smoothed_velocity_is_exact_for_constant_acceleration():
    """x = x0 + v0 t + a t^2 / 2 (uneven frame times): the order-2 polynomial gives the
    true velocity and acceleration at every point, track ends included; central
    differences are exact inside the track with even spacing."""
    t = np.array([0.0, 0.1, 0.2, 0.35, 0.5, 0.6, 0.8, 0.9])
    v0, a = np.array([1.0, -2.0, 3.0]), np.array([0.5, 4.0, -9.81])
    xyz = v0 * t[:, None] + 0.5 * a * t[:, None] ** 2
    vel, acc = track_derivatives(np.zeros(len(t), int), t, xyz, smooth=5)
    np.testing.assert_allclose(vel, v0 + a * t[:, None], atol=1e-9)
    np.testing.assert_allclose(acc, np.broadcast_to(a, acc.shape), atol=1e-8)
    te = np.arange(6) * 0.1
    xe = v0 * te[:, None] + 0.5 * a * te[:, None] ** 2
    vc, none = track_derivatives(np.zeros(6, int), te, xe)
    assert none is None
    np.testing.assert_allclose(vc[1:-1], (v0 + a * te[:, None])[1:-1], atol=1e-9)
    np.testing.assert_allclose(vc[0], (xe[1] - xe[0]) / 0.1)


def test_sliding_polynomial_matches_polyfit():
    """Each point's velocity is the derivative of numpy.polyfit(order 2) over its window
    (shifted at the ends); two-point tracks get the slope, one-point tracks NaN."""
    rng = np.random.default_rng(6)
    lens = [9, 4, 2, 1, 6]
    pid = np.repeat(np.arange(len(lens)), lens)
    t = np.concatenate([np.cumsum(rng.uniform(0.5, 1.5, k)) for k in lens])
    x = rng.normal(size=len(t))
    vel, acc = track_derivatives(pid, t, [x, x, x], smooth=5)
    start = 0
    for k in lens:
        for i in range(k):
            if k == 1:
                assert np.isnan(vel[start, 0])
                continue
            w = min(5, k)
            lo = min(max(i - 2, 0), k - w) + start
            tt, xx = t[lo:lo + w], x[lo:lo + w]
            c = np.polyfit(tt - t[start + i], xx, min(2, w - 1))
            assert vel[start + i, 0] == pytest.approx(c[-2], abs=1e-9)
            if w >= 3:
                assert acc[start + i, 0] == pytest.approx(2 * c[0], abs=1e-8)
            else:
                assert np.isnan(acc[start + i, 0])
        start += k


def test_velocities_of_a_table_keep_its_row_order():
    truth = rotation(frames=6)
    shuffled = truth.sample(frac=1.0, random_state=0).drop(columns=UVW)
    out = velocities(shuffled, smooth=3)
    assert out.index.equals(shuffled.index)
    assert {"ax_mm_s2", "ay_mm_s2", "az_mm_s2"} <= set(out.columns)
    inner = out["frame"].between(1, 4)
    np.testing.assert_allclose(out.loc[inner, UVW], truth.loc[out.index[inner], UVW],
                               rtol=0.01, atol=1e-6)


def test_parameters_are_checked():
    for kw, name in [({"memory": -1}, "memory"), ({"method": "fast"}, "method"),
                     ({"predictor": "kalman"}, "predictor"), ({"smooth": 4}, "smooth"),
                     ({"dt_s": 0.0}, "dt_s"), ({"search_range_mm": (1, 1)},
                                               "search_range_mm")]:
        with pytest.raises(ParameterError) as exc:
            link([pd.DataFrame({"x_mm": [0.0], "y_mm": 0.0, "z_mm": 0.0})],
                 **{"search_range_mm": (1, 1, 1), **kw})
        assert exc.value.parameter == name
    with pytest.raises(ParameterError, match="search_range_mm is needed"):
        LinkParams().radii_mm()
    r = LinkParams().radii_mm(small_camera())
    assert r == pytest.approx((8 * DX, 8 * DX, 2 * DZ))
    with pytest.raises(PlenoptrackError, match="frame table 1: missing column"):
        link([pd.DataFrame({"x_mm": [0.0], "y_mm": 0.0, "z_mm": 0.0}),
              pd.DataFrame({"x_mm": [0.0]})], search_range_mm=(1, 1, 1))


def test_match_points_is_one_to_one_within_the_ellipsoid():
    a = np.array([[0.0, 0, 0], [1.0, 0, 0], [9.0, 0, 0]])
    b = np.array([[0.6, 0, 0], [1.7, 0, 0], [9.0, 0, 3.0]])
    ia, ib = match_points(a, b, (1.0, 1.0, 4.0))
    assert ia.tolist() == [0, 1, 2] and ib.tolist() == [0, 1, 2]
    ia, ib = match_points(a, b, (1.0, 1.0, 1.0), method="nearest")
    assert ia.tolist() == [1] and ib.tolist() == [0]


# ---- the tracking score on hand-made cases


def _truth_two(frames=4):
    pos = np.zeros((frames, 2, 3))
    pos[:, 0, 0] = np.arange(frames) * 1.0
    pos[:, 1, 0] = 50 + np.arange(frames) * 1.0
    return _table(pos, np.zeros_like(pos) + [1.0, 0, 0], dt=1.0)


def test_score_of_swapped_tracks():
    """Two particles whose found tracks swap after frame 1: 4 of 6 links right in both
    directions, each track half pure, each particle half covered."""
    truth = _truth_two()
    found = truth.copy()
    found["particle"] = np.where((found["frame"] < 2), found["particle"],
                                 1 - found["particle"]) + 10
    s = score_tracks(found, truth)
    assert (s.n_found_links, s.n_true_links, s.n_correct_links) == (6, 6, 4)
    assert s.link_precision == pytest.approx(4 / 6) and s.link_recall == pytest.approx(4 / 6)
    assert s.purity == 0.5 and s.completeness == 0.5 and s.complete_fraction == 0.0
    assert s.rms_velocity_mm_s == (0.0, 0.0, 0.0)


def test_score_with_a_ghost_a_gap_and_velocity_errors():
    """Particle 0 missed in frame 2 and bridged (a correct link); a ghost detection far
    from everything appended to particle 1's track (a wrong link); velocities off by
    known amounts."""
    truth = _truth_two(5)
    found = truth[~((truth["particle"] == 0) & (truth["frame"] == 2))].copy()
    ghost = found.iloc[[-1]].assign(frame=5, x_mm=500.0)
    found = pd.concat([found, ghost], ignore_index=True)
    found["u_mm_s"] += np.where(found["particle"] == 0, 0.3, -0.4)
    s = score_tracks(found, truth)
    # links: particle 0: 0-1, 1-3 (bridged), 3-4; particle 1: 4 true + 1 to the ghost
    assert (s.n_found_links, s.n_correct_links, s.n_true_links) == (8, 7, 7)
    assert s.link_precision == pytest.approx(7 / 8) and s.link_recall == 1.0
    assert s.purity == pytest.approx(9 / 10)  # the ghost is nobody's
    assert s.completeness == pytest.approx(9 / 10)  # particle 0: 4 of 5 truth rows
    assert s.complete_fraction == 0.5 and s.detection_yield == pytest.approx(9 / 10)
    # RMS over the 9 matched rows: 4 rows off by 0.3, 5 by 0.4
    assert s.rms_velocity_mm_s[0] == pytest.approx(np.sqrt((4 * 0.09 + 5 * 0.16) / 9))
    assert s.matched["true_particle"].tolist()[-1] == -1


# ---- the command line


def test_track_options_have_the_library_names_defaults_and_help():
    cmd = typer.main.get_command(app).commands["track"]
    opts = {p.name: p for p in cmd.params}
    defaults = LinkParams()
    assert set(OPTION_OF) == set(HELP)
    for field_name, option in OPTION_OF.items():
        p = opts[option]
        default = tuple(p.default) if isinstance(p.default, list) else p.default
        assert default == getattr(defaults, field_name), field_name
        assert p.help == HELP[field_name]
        assert "--" + option.replace("_", "-") in p.opts


def test_cli_links_csv_files_end_to_end(tmp_path, capsys):
    truth = translation(frames=5)
    found = noisy(truth)
    files = []
    for k, g in enumerate(frames_of(found)):
        files.append(tmp_path / f"frame_{k}.csv")
        g.drop(columns=["t_s"]).to_csv(files[-1], index=False)
    out = tmp_path / "tracks.csv"
    line = ok(capsys, "track", *files, "--dt-s", DT, "--search-range-mm", 1.3, 1.3, 5.5,
              "-o", out)
    assert "200 detections in 5 frames -> 40 tracks" in line
    tr = pd.read_csv(out)
    assert (tr.groupby("particle")["true_id"].nunique() == 1).all()
    np.testing.assert_allclose(tr["t_s"], tr["frame"] * DT)
    np.testing.assert_allclose(tr["w_mm_s"], DZ / DT, atol=5 * 0.071 / DT)
    # the folder (natural order of names), one table with a frame column, the camera's
    # default radii, and --smooth
    cam = tmp_path / "cam.toml"
    cam.write_text(small_camera().to_toml())
    both = tmp_path / "all.parquet"
    found.to_parquet(both)
    for args in ([tmp_path / "frames"], [both]):
        (tmp_path / "frames").mkdir(exist_ok=True)
        for k, f in enumerate(files):
            (tmp_path / "frames" / f"f{k * 5}.csv").write_text(f.read_text())
        out2 = tmp_path / "tracks2.parquet"
        ok(capsys, "track", *args, "--dt-s", DT, "--camera", cam, "--smooth", 3, "-o", out2)
        t2 = pd.read_parquet(out2)
        assert t2["particle"].nunique() == 40 and "az_mm_s2" in t2.columns
        assert (t2.groupby("particle")["true_id"].nunique() == 1).all()


def test_cli_default_radii_come_from_the_calibrations_camera(tmp_path, capsys):
    """``-c CAL.json``: the camera the calibration was fitted with sets the radii (8 dx,
    8 dx, 2 dz); a calibration without one is refused, naming the file."""
    from plenoptrack.calibration.file import CalibrationFile
    from plenoptrack.calibration.models.thinlens import ThinLensModel

    cam = small_camera()
    model = ThinLensModel(cam.optics, np.zeros(3), np.zeros(3),
                          np.array([[-10.0, 10], [-10, 10], [-20, 20]]))
    frames = tmp_path / "all.csv"
    noisy(translation(frames=3)).to_csv(frames, index=False)
    out = tmp_path / "t.csv"
    for with_camera in (True, False):
        cal = tmp_path / f"cal_{with_camera}.json"
        CalibrationFile(model, "0" * 16, 0.8, 11, np.zeros((1, 2)),
                        camera=cam if with_camera else None).save(cal)
        if with_camera:
            line = ok(capsys, "track", frames, "--dt-s", DT, "-c", cal, "-o", out)
            assert f"search half-axes {8 * DX:.3g}, {8 * DX:.3g}, {2 * DZ:.3g} mm" in line
            assert pd.read_csv(out)["particle"].nunique() == 40
        else:
            fails(capsys, "track", frames, "-c", cal, "-o", out,
                  match=f"{cal}: the calibration carries no camera description")


def test_cli_errors_are_one_line_naming_the_file(tmp_path, capsys):
    good = tmp_path / "a.csv"
    pd.DataFrame({"x_mm": [0.0], "y_mm": [0.0], "z_mm": [0.0]}).to_csv(good, index=False)
    bad = tmp_path / "b.csv"
    pd.DataFrame({"x_mm": [0.0], "y": [0.0]}).to_csv(bad, index=False)
    out = tmp_path / "t.csv"
    line = fails(capsys, "track", good, bad, "--search-range-mm", 1, 1, 1, "-o", out,
                 match="b.csv")
    assert "y_mm" in line and not out.exists()
    fails(capsys, "track", good, "-o", out, match="--search-range-mm RX RY RZ (mm) is needed")
    fails(capsys, "track", good, "--search-range-mm", 1, 1, 1, "--memory", -2, "-o", out,
          match="--memory must be")
    fails(capsys, "track", tmp_path / "none.csv", "--search-range-mm", 1, 1, 1, "-o", out,
          match="none.csv: no such file")
