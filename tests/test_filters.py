"""The rejection rules of particle location (:mod:`plenoptrack.locate.filters`), the
particle pool and adding missing images, on small hand-made pools.

Each rule is given a pool with one particle it must reject among particles it must keep:
it drops exactly that one, and keeps it when its parameter is relaxed. The pools use a
toy light-field model (``(s, t) = 0.5 (x, y) + 0.01 z (u, v)``) over 3 x 3 views, with
every image at its particle's prediction unless a test moves it.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field, replace

import numpy as np
import pandas as pd
import pytest

from plenoptrack.calibration.models.base import LightFieldModel
from plenoptrack.errors import ParameterError
from plenoptrack.locate import filters, triangulate
from plenoptrack.locate.params import LocateParams
from plenoptrack.locate.pool import NO_IMAGE, Owner, ParticlePool, Triangulated
from plenoptrack.locate.triangulate import AddRule, FrameGeometry, find_missing_images

UV = np.array([(u, v) for v in (-1.0, 0.0, 1.0) for u in (-1.0, 0.0, 1.0)])
N_VIEWS = len(UV)
ALL = tuple(range(N_VIEWS))
MAG = -0.5
R_MM = 0.2  # object-space image radius: 0.1 mm on the microlens plane
D = LocateParams()  # the defaults the rules are run with


class ToyModel:
    """``(s, t) = 0.5 (x, y) + 0.01 z (u, v)``, mm."""

    def project(self, xyz, uv):
        xyz, uv = np.asarray(xyz, float), np.asarray(uv, float)
        return 0.5 * xyz[:, :2] + 0.01 * xyz[:, 2:3] * uv


FRAME = FrameGeometry(model=ToyModel(), uv_views=UV, step_mm=0.01, pitch_mm=0.02,
                      z_lo_mm=-5.0, z_hi_mm=5.0, dz_mm=0.1)


@dataclass
class P:
    """A hand-made particle: position (mm), the views it holds images in, its images'
    offset from its predictions (mm), reprojection RMS and mean residual (mm)."""

    xyz: tuple[float, float, float]
    views: tuple[int, ...] = ALL
    offset: tuple[float, float] = (0.0, 0.0)
    rms: float = 1e-3
    d_mm: float = 1e-3
    deblended: bool = False
    free: tuple[int, ...] = ()  # views with a free image at the prediction (+ offset)
    free_offset: tuple[float, float] = (0.0, 0.0)
    moved: tuple[int, ...] = ()  # views whose image lies 0.5 mm (in t) off the others
    radius_mm: float = R_MM
    rows: list[int] = field(default_factory=list)


def _pool(*particles: P) -> ParticlePool:
    """The pool of ``particles`` (particle ``k`` is row ``k``), triangulated where given."""
    recs, labels = [], []
    for k, p in enumerate(particles):
        pred = FRAME.model.project(np.repeat([p.xyz], N_VIEWS, axis=0), UV)
        for views, off, lab in ((p.views, p.offset, k), (p.free, p.free_offset, -1)):
            for v in views:
                dt = 0.5 if lab >= 0 and v in p.moved else 0.0
                recs.append({"view": v, "s_mm": pred[v, 0] + off[0],
                             "t_mm": pred[v, 1] + off[1] + dt, "radius_mm": p.radius_mm,
                             "deblended": p.deblended})
                labels.append(lab)
    pool = ParticlePool(pd.DataFrame(recs), N_VIEWS)
    pool.add_particles(np.arange(len(recs)), np.array(labels), len(particles))
    n = len(particles)
    pool.tri = Triangulated(
        xyz=np.array([p.xyz for p in particles], float), cov=np.zeros((n, 3, 3)),
        rms=np.array([p.rms for p in particles]), d_mm=np.array([p.d_mm for p in particles]),
        n_used=np.array([len(p.views) for p in particles], np.int64),
        added=np.zeros(n, np.int64))
    return pool


def _alive(pool: ParticlePool) -> list[int]:
    return [int(r) for r in np.flatnonzero((pool.members >= 0).any(axis=1))]


def _states(pool: ParticlePool, row: int, before: np.ndarray) -> set[int]:
    """Owner states of the images particle ``row`` held (``before``: its members)."""
    return {int(pool.owner[i]) for i in before[row] if i >= 0}


# --------------------------------------------------------------------------- the pool


def test_pool_owner_states_and_dissolving():
    assert (Owner.FREE, Owner.RETIRED, NO_IMAGE) == (-1, -2, -1)
    pool = _pool(P((0.0, 0.0, 1.0)), P((1.0, 0.0, 1.0), views=(0, 1, 2), free=(5,)))
    assert list(pool.free) == [N_VIEWS + 3]
    m = pool.members.copy()
    assert (pool.owner[m[0]] == 0).all() and (pool.owner[m[1, :3]] == 1).all()
    pool.dissolve(np.array([1]))
    assert (pool.members[1] == NO_IMAGE).all() and _states(pool, 1, m) == {Owner.FREE}
    touched = pool.retire(m[0, :2])
    assert list(touched) == [0] and _states(pool, 0, m[:, :2]) == {Owner.RETIRED}
    assert (pool.members[0, :2] == NO_IMAGE).all() and (pool.members[0, 2:] >= 0).all()
    pool.dissolve(np.array([0]), retire=True)
    assert _states(pool, 0, m) == {Owner.RETIRED}


# --------------------------------------------------------------------------- drop_weak


def _weak(pool, **kw):
    args = {"min_views": D.min_views, "depth_margin": D.depth_margin} | kw
    return list(filters.drop_weak(pool, FRAME, **args))


def test_drop_weak_too_few_views():
    def pool():
        return _pool(P((0.0, 0.0, 1.0)), P((1.0, 0.0, 1.0), views=ALL[:4]),
                     P((2.0, 0.0, 1.0), views=ALL[:5]))

    p = pool()
    m = p.members.copy()
    assert _weak(p, min_views=5) == [1] and _alive(p) == [0, 2]
    assert _states(p, 1, m) == {Owner.FREE}
    p = pool()
    assert _weak(p, min_views=4) == [] and _alive(p) == [0, 1, 2]


def test_drop_weak_outside_the_depth_limits():
    def pool():  # the depth range is 10 mm: 5.3 mm is 3 % of it beyond z_hi
        return _pool(P((0.0, 0.0, 1.0)), P((1.0, 0.0, 5.3)), P((2.0, 0.0, -5.1)),
                     P((3.0, 0.0, math.nan)))

    p = pool()
    assert _weak(p, min_views=2) == [1, 3] and _alive(p) == [0, 2]
    p = pool()
    assert _weak(p, min_views=2, depth_margin=0.05) == [3] and _alive(p) == [0, 1, 2]


# --------------------------------------------------------------------------- drop_fragments


def test_drop_fragments_after_deblending():
    def pool():
        return _pool(P((0.0, 0.0, 1.0)), P((1.0, 0.0, 1.0), deblended=True),
                     P((2.0, 0.0, 1.0)))

    rows = np.array([1, 2])  # the particles found after deblending
    p = pool()
    p.images.loc[p.members[2, :3], "deblended"] = True  # 3 of 9 discs
    out = filters.drop_fragments(p, rows, min_fraction=D.min_deblended_fraction)
    assert list(out) == [2] and _alive(p) == [0, 1]
    p = pool()
    p.images.loc[p.members[2, :3], "deblended"] = True
    assert list(filters.drop_fragments(p, rows, min_fraction=0.3)) == []
    assert _alive(p) == [0, 1, 2]


# --------------------------------------------------------------------------- inconsistent


def test_drop_inconsistent_reprojection():
    def pool():
        return _pool(*(P((float(k), 0.0, 1.0), rms=1e-3 * (1 + 0.1 * k)) for k in range(4)),
                     P((5.0, 0.0, 1.0), rms=0.01))

    def run(p, **kw):
        args = {"factor": D.inconsistent_factor, "floor_pitch": D.inconsistent_floor_pitch} | kw
        return filters.drop_inconsistent(p, FRAME, **args)

    p = pool()
    m = p.members.copy()
    assert run(p) == 1 and _alive(p) == [0, 1, 2, 3]
    assert _states(p, 4, m) == {Owner.FREE}
    p = pool()  # 8 times the median is accepted with factor 12
    assert run(p, factor=12.0) == 0 and _alive(p) == [0, 1, 2, 3, 4]
    # ... and below the floor, in microlens pitches: 0.75 pitch = 0.015 mm (0.75 view px
    # would be 0.0075 mm, below the particle's 0.01 mm)
    p = pool()
    assert run(p, floor_pitch=0.75) == 0 and _alive(p) == [0, 1, 2, 3, 4]
    p = pool()
    assert run(p, factor=math.inf) == 0


# --------------------------------------------------------------------------- merged ghosts


def _ghosts(pool, **kw):
    args = {"magnification": MAG, "fraction": D.ghost_fraction,
            "deblended_fraction": D.ghost_deblended_fraction} | kw
    return filters.drop_merged_ghosts(pool, FRAME, **args)


def test_drop_merged_ghosts():
    """A and B (0.3 mm apart on the microlens plane, image radii 0.1 mm) touch in every
    view; G, triangulated from their merged centroids halfway between them and less
    confident, is the ghost. C, far away, and A and B themselves stay."""
    def pool(**g):
        return _pool(P((0.0, 0.0, 2.0)), P((0.6, 0.0, 2.0)),
                     P((0.3, 0.0, 2.0), d_mm=5e-3, **g), P((4.0, 4.0, 2.0)))

    p = pool()
    assert _ghosts(p) == 1 and _alive(p) == [0, 1, 3]
    p = pool()
    assert _ghosts(p, fraction=1.0) == 0 and _alive(p) == [0, 1, 2, 3]
    p = pool(views=ALL[:5], free=ALL[5:], free_offset=(0.0, 1.0))  # 5 of 9 images only
    assert _ghosts(p) == 1
    # a real particle keeps clean views of its own: 2 of 9 images away from the others
    p = pool(moved=(0, 1))
    assert _ghosts(p) == 0 and _alive(p) == [0, 1, 2, 3]
    p = pool(moved=(0, 1))
    assert _ghosts(p, fraction=0.7) == 1  # 7/9 > 0.7


def test_drop_merged_ghosts_deblended_discs():
    """A deblended disc counts as overlapped only at the other particle's centre."""
    def pool(dx):
        return _pool(P((0.0, 0.0, 2.0)), P((1.0, 0.0, 2.0)),
                     P((dx, 0.0, 2.0), d_mm=5e-3, deblended=True))

    p = pool(0.15)  # 0.075 mm from A's centre: its own measurement
    assert _ghosts(p) == 0 and _alive(p) == [0, 1, 2]
    p = pool(0.04)  # 0.02 mm from A's centre, under 0.35 x its radius: A measured twice
    assert _ghosts(p) == 1 and _alive(p) == [0, 1]
    p = pool(0.04)
    assert _ghosts(p, deblended_fraction=0.1) == 0 and _alive(p) == [0, 1, 2]


# --------------------------------------------------------------------------- duplicates


def _dups(pool, **kw):
    args = {"magnification": MAG, "fraction": D.duplicate_fraction,
            "floor_px": D.duplicate_floor_px, "rms_factor": D.duplicate_rms_factor} | kw
    return filters.drop_duplicates(pool, FRAME, **args)


def test_drop_duplicates_one_particle_measured_twice():
    """Q lies 0.01 mm from P in every view (under 0.35 x the image radius): the one seen
    in fewer views goes, its images freed."""
    def pool():
        return _pool(P((0.0, 0.0, 2.0)), P((0.02, 0.0, 2.0), views=ALL[:7], rms=1.2e-3),
                     P((2.0, 0.0, 2.0)))

    p = pool()
    m = p.members.copy()
    assert _dups(p) == 1 and _alive(p) == [0, 2]
    assert _states(p, 1, m) == {Owner.FREE}
    p = pool()
    assert _dups(p, fraction=0.0, floor_px=0.0) == 0 and _alive(p) == [0, 1, 2]
    p = pool()  # the floor alone: 0.01 mm is under 2 view px
    assert _dups(p, fraction=0.0, floor_px=2.0) == 1 and _alive(p) == [0, 2]


def test_drop_duplicates_mixture():
    """Q, seen in more views but reprojecting twice as badly as P, is a mixture: it goes,
    its images retired; with a ratio of 3 allowed the one seen in fewer views goes."""
    def pool():
        return _pool(P((0.0, 0.0, 2.0), views=ALL[:7]), P((0.02, 0.0, 2.0), rms=2e-3))

    p = pool()
    m = p.members.copy()
    assert _dups(p) == 1 and _alive(p) == [0]
    assert _states(p, 1, m) == {Owner.RETIRED}
    p = pool()
    assert _dups(p, rms_factor=3.0) == 1 and _alive(p) == [1]
    assert _states(p, 0, m) == {Owner.FREE}


# --------------------------------------------------------------------------- adding images


def _add_free(pool: ParticlePool, view: int, st: tuple[float, float]) -> None:
    pool.extend(pd.DataFrame({"view": [view], "s_mm": [st[0]], "t_mm": [st[1]],
                              "radius_mm": [R_MM], "deblended": [False]}))


def _pairs(add) -> list[tuple[int, int]]:
    return sorted(zip(add.particle.tolist(), add.view.tolist(), strict=True))


def test_find_missing_images_returns_what_to_add():
    rule = AddRule(radius_mm=D.add_radius_px * FRAME.step_mm, rms_factor=D.add_rms_factor)
    # A lacks views 7, 8: a free image lies 0.005 mm from its prediction in view 7, one
    # 0.05 mm in view 8 (beyond 0.75 view px = 0.0075 mm); B lacks view 8 and has a free
    # image there 0.003 mm off
    pool = _pool(P((0.0, 0.0, 2.0), views=ALL[:7], free=(7,), free_offset=(0.005, 0.0)),
                 P((2.0, 0.0, 2.0), views=ALL[:8], free=(8,), free_offset=(0.0, 0.003)))
    s8, t8 = FRAME.model.project([(0.0, 0.0, 2.0)], UV[8:])[0]
    _add_free(pool, 8, (s8 + 0.05, t8))
    before = (pool.members.copy(), pool.owner.copy())
    add = find_missing_images(pool, FRAME, rule)
    assert (pool.members == before[0]).all() and (pool.owner == before[1]).all()
    assert _pairs(add) == [(0, 7), (1, 8)] and list(add.rows) == [0, 1]
    # a larger RMS widens the reach (6 x 0.01 mm): A also takes the far image of view 8
    pool.tri.rms[0] = 0.01
    add = find_missing_images(pool, FRAME, rule)
    assert _pairs(add) == [(0, 7), (0, 8), (1, 8)]
    add.apply(pool)
    assert (pool.members[0] >= 0).all() and list(pool.tri.added) == [2, 1]
    assert (pool.owner[add.image] == add.particle).all()


def test_an_image_nearer_to_another_particle_is_not_added():
    rule = AddRule(radius_mm=0.05, rms_factor=0.0)
    # A lacks view 0; the free image there lies 0.03 mm from A's prediction but 0.01 mm
    # from B's image in that view: it is B's, or the merged image of both
    pool = _pool(P((0.0, 0.0, 2.0), views=ALL[1:], free=(0,), free_offset=(0.03, 0.0)),
                 P((0.08, 0.0, 2.0)))
    assert len(find_missing_images(pool, FRAME, rule)) == 0
    pool.dissolve(np.array([1]))
    assert len(find_missing_images(pool, FRAME, rule)) == 1


class ToyLightField(LightFieldModel):
    """:class:`ToyModel` as a light-field model: it triangulates (Table 14)."""

    method = "toy"
    volume = np.array([[-10.0, 10.0], [-10.0, 10.0], [-5.0, 5.0]])

    def project(self, xyz, uv):
        return ToyModel().project(xyz, uv)

    def _params(self):
        return {}

    @classmethod
    def _from_params(cls, d, volume):
        return cls()


def test_an_image_the_triangulation_rejected_is_not_added_again():
    # A lacks the central view; the free image there lies 0.1 mm from its prediction:
    # within its reach (0.12 mm), but far outside the scatter of its other images, so
    # Table 14's rejection drops it again. Adding it back every pass went round in that
    # loop.
    frame = replace(FRAME, model=ToyLightField())
    others = ALL[:4] + ALL[5:]
    pool = _pool(P((0.0, 0.0, 2.0), views=others, free=(4,), free_offset=(0.1, 0.0),
                   rms=0.02))
    rng = np.random.default_rng(1)
    pool.images.loc[:7, ["s_mm", "t_mm"]] += rng.normal(0.0, 1e-3, (8, 2))  # its scatter
    pool.extend(pool.images[:0])  # (re-indexes the positions)
    rule = AddRule(radius_mm=0.12, rms_factor=0.0)
    image = int(pool.free[0])
    calls = []
    seen = triangulate.find_missing_images

    def counted(*a, **kw):
        calls.append(1)
        return seen(*a, **kw)

    triangulate.find_missing_images = counted
    try:
        added = triangulate.attach_free(pool, frame, rule, min_views=3)
    finally:
        triangulate.find_missing_images = seen
    assert added == 1 and pool.owner[image] == Owner.FREE  # added once, rejected once
    assert (0, image) in pool.rejected and len(calls) == 2  # the second pass found nothing
    assert pool.members[0, 4] == NO_IMAGE and (pool.members[0, list(others)] >= 0).all()
    # another particle may still take it
    other = _pool(P((0.0, 0.0, 2.0), views=others, free=(4,), free_offset=(0.1, 0.0),
                    rms=0.02))
    other.rejected = {(1, image)}
    assert _pairs(find_missing_images(other, FRAME, rule)) == [(0, 4)]


def test_additions_that_make_a_particle_inconsistent_are_taken_back():
    # A holds 5 views; the free images of its other 4 views lie within its reach (0.05 mm)
    # but 0.03 mm off its predictions in alternating directions: the images of no single
    # point. Added, they leave it at 10 times the frame's median RMS; the pass takes them
    # back (A as before, the images free and not offered to it again). With no limit
    # (the default rule) they stay.
    frame = replace(FRAME, model=ToyLightField())
    offsets = [(0.03, 0.0), (-0.03, 0.0), (0.0, 0.03), (0.0, -0.03)]

    def pool_():
        pool = _pool(P((0.0, 0.0, 2.0), views=ALL[:5]), P((3.0, 0.0, 1.0)),
                     P((6.0, 0.0, -1.0)), P((9.0, 0.0, 0.0)))
        s8 = FRAME.model.project(np.repeat([(0.0, 0.0, 2.0)], N_VIEWS, axis=0), UV)
        for v, (ds, dt) in zip(ALL[5:], offsets, strict=True):
            _add_free(pool, v, (s8[v, 0] + ds, s8[v, 1] + dt))
        return pool

    for guarded in (True, False):
        pool = pool_()
        before = pool.members[0].copy()
        free = pool.free.copy()
        rule = AddRule(radius_mm=0.05, rms_factor=0.0,
                       **({"inconsistent_factor": D.inconsistent_factor,
                           "inconsistent_floor_mm": D.inconsistent_floor_pitch
                                                    * FRAME.pitch_mm}
                          if guarded else {}))
        added = triangulate.attach_free(pool, frame, rule, min_views=3)
        if guarded:
            assert added == 0 and (pool.members[0] == before).all()
            assert (pool.owner[free] == Owner.FREE).all()
            assert {(0, int(i)) for i in free} <= pool.rejected
            assert pool.tri.rms[0] == pytest.approx(1e-3)
        else:
            assert added == 4 and (pool.owner[free] == 0).all()
            assert pool.tri.rms[0] > 10 * np.median(pool.tri.rms[1:])


def test_particles_triangulated_again_by_the_release_are_tested_again(monkeypatch):
    # release_overlapped (the last rule) triangulates particles again without the images
    # it takes; where what is left is not one point's images (RMS 50 x the frame's median),
    # the consistency rule dissolves the particle, as it would have before
    from plenoptrack.locate import pipeline

    params = replace(LocateParams(), magnification=MAG)
    setup = pipeline._Setup(params=params, frame=FRAME, alphas=np.ones(1), aperture_mm=26.25,
                            add=AddRule(radius_mm=0.0, rms_factor=0.0))
    for worse in (False, True):
        pool = _pool(*(P((3.0 * k, 0.0, 1.0)) for k in range(5)))

        def release(pool, frame, *, magnification, min_views, worse=worse):
            if worse:
                pool.tri.rms[2] = 50e-3
            return int(worse)

        monkeypatch.setattr(filters, "release_overlapped", release)
        info = pipeline.LocateInfo(focal_length_mm=105.0, f_number=4.0, magnification=MAG)
        pipeline._reject(pool, setup, info)
        assert _alive(pool) == ([0, 1, 3, 4] if worse else [0, 1, 2, 3, 4])
        assert info.n_inconsistent_removed == int(worse)


# --------------------------------------------------------------------------- parameters


@pytest.mark.parametrize(("name", "value"), [
    ("ghost_fraction", 1.5), ("ghost_fraction", math.nan), ("ghost_deblended_fraction", -0.1),
    ("duplicate_fraction", -1.0), ("duplicate_floor_px", math.inf),
    ("duplicate_rms_factor", 0.5), ("inconsistent_factor", 0.0),
    ("inconsistent_floor_pitch", -0.25), ("depth_margin", -0.01),
    ("min_deblended_fraction", 2.0), ("add_rms_factor", -6.0), ("add_radius_px", math.nan),
    ("max_rounds", 0), ("restrict_shape", (-1.0, math.inf)),
])
def test_the_rules_parameters_are_checked(name, value):
    with pytest.raises(ParameterError, match=f"^{name} must") as exc:
        replace(LocateParams(), **{name: value}).validate()
    assert exc.value.parameter == name


def test_relaxed_rules_are_valid():
    replace(LocateParams(), ghost_fraction=1.0, duplicate_fraction=0.0, duplicate_floor_px=0.0,
            duplicate_rms_factor=math.inf, inconsistent_factor=math.inf,
            min_deblended_fraction=0.0).validate()
