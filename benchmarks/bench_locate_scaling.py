"""How the cost of ``locate`` grows with depth range, density and sphere size (issue 16 item 1).

The rigs (``--list`` prints them; made once, calibrated and cached under
``/tmp/plenoptrack_bench_locate/<rig>``): ``hex1600`` / ``hex6600``, the M = -0.5 hexagonal
optics of ``bench_locate.py`` (1600 x 1064 / 6600 x 4400 px, radial distortion k1 = 0.05,
tilt (3, -2) deg) with a DLFC fitted on 11 dot cards over the whole depth of the cases,
z = -13 .. 13 mm; ``rect1600`` / ``rect6600``, a second rig (rectangular microlens array
turned 0.8 deg, M = -0.4, k1 = -0.03, tilt (2, 1.5) deg, cards over -13 .. 13 mm); and
``rig1600`` / ``rig6600``, the rigs of ``bench_locate.py`` (cards over -10 .. 10 mm) on
which this benchmark first ran (its cases by name, e.g. ``1600_n40_z13``). Each case
is one frame of backlit spheres (``random_spheres``, centres uniform in a box over the
field and ``|z| <= zmax``, diameters uniform in a range), rendered once with the rig's
pose (16 rays per pixel at 1.7 MP, 4 at 29 MP) and cached as a TIFF under
``/tmp/plenoptrack_bench_locate/scaling/``; the truth is re-drawn from its seed.

Per frame, as a sequence that shares one background (``bench_locate_speed.py``'s
"background decoded once"): the background is decoded once per rig
(:func:`~plenoptrack.lightfield.decode.decode_white`, not timed), then ``decode`` +
``perspective_views`` + ``locate_views`` are timed. One warm-up call per rig loads the
numba caches. Printed and saved: seconds per stage (``LocateInfo.t_*_s``), decode +
views, total; peak resident memory during the case (``VmHWM`` after resetting it through
``/proc/self/clear_refs``; freed memory is retained as the command-line tool retains it,
so the figure is the process's peak, heap kept from earlier cases included) and the
process's ``ru_maxrss``; the number of particle images and the counts that explain the
cost (clustering rounds and the free images they cluster, images added, deblending
candidates and the discs they gave, and from the truth the fraction of particle images
that overlap another in their view); yield, ghosts, mean and sigma z (mm and / dz)
against the truth (:func:`plenoptrack.evaluate.score_particles`).

Cases (``--list`` prints them): on ``hex1600`` the depth sweep (40 spheres, |z| <= 4, 8,
13 mm), the density sweep (20, 40, 80 spheres, |z| <= 13 mm) and the size sweep (40
spheres, |z| <= 13 mm, 0.5-0.7 and 1.0-1.2 mm); on ``hex6600`` the density sweep (40, 100,
250, 500 spheres, |z| <= 13 mm) and the depth sweep at 500 spheres (|z| <= 4, 8 mm); on the
second rig the issue's two target cases (40 spheres on 1.7 MP, 500 on 29 MP, |z| <= 13 mm).
Diameters 0.5-1.2 mm unless the case says otherwise.

Usage::

    python benchmarks/bench_locate_scaling.py [--small] [--cases NAME ...] [--reps 2]
    python benchmarks/bench_locate_scaling.py --count [--small] [--cases NAME ...]
    python benchmarks/bench_locate_scaling.py --cases hex6600_n500_z13 --set max_rounds=2
    python benchmarks/bench_locate_scaling.py --cases hex6600_n500_z13 --seeds 1 2 3 --reps 1
    python benchmarks/bench_locate_scaling.py --profile hex1600_n80_z13 [--top 30]
    python benchmarks/bench_locate_scaling.py --rigs-only   # make the rigs (~25 min once)

``--count`` makes one untimed call per case with the steps that repeat per round counted
(calls of ``find_missing_images`` and ``triangulate``, the predictions and rows they
handle, the particles ``drop_weak`` dissolves and of them those beyond the depth limits);
``--set`` changes ``LocateParams`` fields (a what-if); ``--seeds`` runs every case at
other draws of its spheres and noise (case names gain ``_s<seed>`` past seed 1: the
accuracy targets must hold on more than the one frame the figures were tuned on);
``--profile`` runs one case under
cProfile and prints the functions of largest cumulative and own time (not saved).

Run time (2 cores, quiet machine, frames cached, ``--reps 2``): ``--small`` about 40 s,
the complete run about 4 min (29 MP: 10-25 s per case and the warm-up); ``--count`` about
1.5 min. Rendering the frames the first time: about 2 s per 1.7 MP frame and 7 s per
29 MP frame; a 29 MP rig, when not cached, takes about 11 minutes to render and calibrate,
a 1.7 MP one under a minute.

Results: printed, and saved to ``benchmarks/results/locate_scaling.json`` by the complete
run; ``--small`` adds ``_small``, ``--cases`` ``_cases``, ``--seeds`` ``_seeds`` and ``--set``
``_set`` to the name;
``--count`` saves to ``locate_scaling_counts[...].json``. The discussion is in
``docs/scaling.md``.
"""

from __future__ import annotations

import argparse
import cProfile
import os
import pstats
import resource
import sys
import time
import warnings
from dataclasses import dataclass, replace
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).parent))

from _rigs import RigSpec  # noqa: E402
from bench_locate_speed import CACHE, STAGES, _rig  # noqa: E402

from plenoptrack.evaluate import clean_views, score_particles, visible_views  # noqa: E402
from plenoptrack.io import read_image, write_tiff  # noqa: E402
from plenoptrack.lightfield import perspective_views  # noqa: E402
from plenoptrack.lightfield.decode import decode, decode_white  # noqa: E402
from plenoptrack.locate import LocateParams, locate_views  # noqa: E402
from plenoptrack.runtime import retain_freed_memory  # noqa: E402

SCALING = CACHE / "scaling"


#: The rigs. ``rig1600`` / ``rig6600`` are bench_locate.py's (cards over -10 .. 10 mm: the
#: first runs of this benchmark, kept to re-run them); ``hex*`` are the same optics with
#: cards over the whole depth of the cases (-13 .. 13 mm); ``rect*`` a second rig:
#: rectangular MLA turned 0.8 deg, M -0.4, k1 -0.03, tilt (2, 1.5) deg.
RIGS = {
    "rig1600": RigSpec("1600", cards_mm=(-10.0, 10.0)),
    "rig6600": RigSpec("6600", cards_mm=(-10.0, 10.0)),
    "hex1600": RigSpec("1600"),
    "hex6600": RigSpec("6600"),
    "rect1600": RigSpec("1600", layout="rectangular", magnification=-0.4, rotation_deg=0.8,
                        k1=-0.03, tilt_deg=(2.0, 1.5)),
    "rect6600": RigSpec("6600", layout="rectangular", magnification=-0.4, rotation_deg=0.8,
                        k1=-0.03, tilt_deg=(2.0, 1.5)),
}


def load_rig(name: str):
    """Grid, calibration and white image of rig ``name`` (calibrated once and cached by
    ``bench_locate._cached_rig``)."""
    if name in ("rig1600", "rig6600"):
        return _rig(name)
    import bench_locate

    spec = RIGS[name]
    return bench_locate._cached_rig(name, spec.camera(), spec.rays, z_range_mm=spec.cards_mm,
                                    tilt_deg=spec.tilt_deg, planes=spec.planes)


@dataclass(frozen=True)
class Case:
    """One benchmark frame: rig, number of spheres, depth range and diameter range."""

    rig: str  # a key of RIGS
    n: int
    zmax_mm: float
    d_mm: tuple[float, float] = (0.5, 1.2)
    seed: int = 1

    @property
    def base_name(self) -> str:
        """The name without the seed."""
        d = "" if self.d_mm == (0.5, 1.2) else f"_d{self.d_mm[0]:g}-{self.d_mm[1]:g}"
        rig = self.rig[3:] if self.rig.startswith("rig") else self.rig
        return f"{rig}_n{self.n}_z{self.zmax_mm:g}{d}"

    @property
    def name(self) -> str:
        """``base_name``, with ``_s<seed>`` for seeds other than 1."""
        return self.base_name + ("" if self.seed == 1 else f"_s{self.seed}")

    @property
    def spec(self) -> RigSpec:
        return RIGS[self.rig]

    @property
    def large(self) -> bool:
        return self.spec.large

    @property
    def sweeps(self) -> list[str]:
        out = []
        if not self.large:
            if self.n == 40 and self.d_mm == (0.5, 1.2):
                out.append("depth")
            if self.zmax_mm == 13 and self.d_mm == (0.5, 1.2):
                out.append("density")
            if self.n == 40 and self.zmax_mm == 13:
                out.append("size")
        else:
            if self.zmax_mm == 13:
                out.append("density")
            if self.n == 500:
                out.append("depth")
        return out


def _small(rig: str) -> list[Case]:
    return [Case(rig, 40, 4.0), Case(rig, 40, 8.0), Case(rig, 40, 13.0), Case(rig, 20, 13.0),
            Case(rig, 80, 13.0), Case(rig, 40, 13.0, (0.5, 0.7)),
            Case(rig, 40, 13.0, (1.0, 1.2))]


def _large(rig: str) -> list[Case]:
    return [Case(rig, 40, 13.0), Case(rig, 100, 13.0), Case(rig, 250, 13.0),
            Case(rig, 500, 13.0), Case(rig, 500, 4.0), Case(rig, 500, 8.0)]


#: The default run: the sweeps on the hexagonal rigs calibrated over the cases' depth,
#: and the target cases (|z| <= 13 mm: 40 spheres on 1.7 MP, 500 on 29 MP) on the second rig.
SMALL = _small("hex1600") + [Case("rect1600", 40, 13.0)]
LARGE = _large("hex6600") + [Case("rect6600", 500, 13.0)]
#: The first runs (rigs calibrated over -10 .. 10 mm), by name.
LEGACY = _small("rig1600") + _large("rig6600")
ALL = {c.name: c for c in SMALL + LARGE + LEGACY}


def field_mm(cam) -> tuple[float, float]:
    """Object-space width and height of the sensor's field, mm."""
    mag = abs(cam.main_lens.magnification)
    return (cam.sensor.width_px * cam.sensor.pixel_pitch_mm / mag,
            cam.sensor.height_px * cam.sensor.pixel_pitch_mm / mag)


def truth_of(case: Case, cam):
    """The case's spheres (re-drawn from its seed)."""
    from plenoptrack.simulate import random_spheres

    w, h = field_mm(cam)
    f = 0.45 if case.large else 0.5
    return random_spheres(case.n, ((-f * w, f * w), (-f * h, f * h),
                                   (-case.zmax_mm, case.zmax_mm)), case.d_mm, seed=case.seed)


def frame_of(case: Case, cam) -> np.ndarray:
    """The case's frame, rendered once and cached as a TIFF."""
    from plenoptrack.simulate import SphereField, render

    p = SCALING / f"{case.base_name}_seed{case.seed}.tif"
    if not p.exists():
        t = time.perf_counter()
        img = render(cam, SphereField(truth_of(case, cam)),
                     rays_per_pixel=case.spec.rays, seed=1000 + case.seed,
                     tilt_deg=case.spec.tilt_deg).image
        SCALING.mkdir(parents=True, exist_ok=True)
        write_tiff(p, img)
        print(f"  rendered {p.name} in {time.perf_counter() - t:.0f} s")
    return read_image(p)


def _reset_peak() -> bool:
    """Reset the process's peak resident set (``VmHWM``); False where Linux refuses."""
    try:
        with open("/proc/self/clear_refs", "w") as fh:
            fh.write("5")
        return True
    except OSError:
        return False


def _status_mib(key: str) -> float:
    try:
        with open("/proc/self/status") as fh:
            for line in fh:
                if line.startswith(key + ":"):
                    return int(line.split()[1]) / 1024
    except OSError:
        pass
    return float("nan")


def _overlap_fraction(truth, model, uv, magnification: float) -> tuple[float, float]:
    """Of the true particle images (sphere x view), the fraction that touch another
    sphere's image in their view; and the mean number of clean views per sphere."""
    clean = clean_views(truth, model, uv, magnification=magnification)
    n_img = len(truth) * len(uv)
    return (1.0 - clean.sum() / n_img if n_img else float("nan"),
            float(np.mean(clean)) if len(clean) else float("nan"))


def run_case(case: Case, grid, cal, wf, reps: int, params: LocateParams) -> dict:
    cam = grid.require_camera()
    img = frame_of(case, cam)
    truth = truth_of(case, cam)
    dz = cam.resolution().dz_mm
    best = None
    views = r = None
    for _ in range(reps):
        # the previous call's views and result are let go first: held while the next call
        # runs, they added up to 0.4 GB to its peak (the views are the same every call)
        views = r = None
        _reset_peak()
        rss0 = _status_mib("VmRSS")
        t = time.perf_counter()
        views = perspective_views(decode(img, grid, white=wf))
        t_views = time.perf_counter() - t
        r = locate_views(views, cal.model, params=params)
        el = time.perf_counter() - t
        peak = _status_mib("VmHWM")
        if best is None or el < best["t_s"]:
            best = {"t_s": el, "decode_views_s": t_views, "rss_before_mib": rss0,
                    "peak_rss_mib": peak, "r": r}
    r = best.pop("r")
    info = r.info
    s = score_particles(r.particles, truth)
    in_field = visible_views(truth, cal.model, views,
                             magnification=cam.main_lens.magnification) >= 10
    s_in = score_particles(r.particles, truth[in_field].reset_index(drop=True))
    # ... and within the depth limits locate accepts (the calibrated range, grown by
    # depth_margin): spheres beyond them cannot be found
    z_lo, z_hi = (float(q) for q in cal.model.volume[2])
    tol = params.depth_margin * (z_hi - z_lo)
    zt = truth["z_mm"].to_numpy(float)
    in_range = in_field & (zt >= z_lo - tol) & (zt <= z_hi + tol)
    s_rng = score_particles(r.particles, truth[in_range].reset_index(drop=True))
    mag = cam.main_lens.magnification
    ovl, clean_mean = _overlap_fraction(truth, cal.model, views.uv_mm, mag)
    # ... and of those the spheres whose image is clear of every other sphere's in at
    # least min_views views (resolvable by any per-view segmentation)
    resolvable = in_range & (clean_views(truth, cal.model, views.uv_mm, magnification=mag)
                             >= params.min_views)
    s_res = score_particles(r.particles, truth[resolvable].reset_index(drop=True))
    rounds = info.rounds
    im = r.images
    deb = im["deblended"].to_numpy(bool) if "deblended" in im else np.zeros(len(im), bool)
    n_split = int(im.loc[deb, "region"].nunique()) if deb.any() else 0
    return {
        "case": case.name, "rig": case.rig, "sweeps": case.sweeps, "n_spheres": case.n,
        "zmax_mm": case.zmax_mm, "d_min_mm": case.d_mm[0], "d_max_mm": case.d_mm[1],
        "width_px": img.shape[1], "height_px": img.shape[0], "dz_mm": dz, **best,
        **{k: getattr(info, k) for k in STAGES}, "t_deblend_fit_s": info.t_deblend_fit_s,
        "t_locate_s": info.t_total_s, "n_images": info.n_images,
        "n_views": views.n_views, "n_particles": info.n_particles,
        "n_unassigned": info.n_unassigned, "n_images_added": info.n_images_added,
        "n_deblend_candidates": info.n_deblend_candidates,
        "n_deblended_images": info.n_deblended_images, "n_regions_split": n_split,
        "n_rounds": len(rounds), "n_free_clustered": int(sum(q.n_free for q in rounds)),
        "k_initial": [q.k_initial for q in rounds], "k_final": [q.k_final for q in rounds],
        "round_free": [q.n_free for q in rounds],
        "round_s": [q.t_cluster_s for q in rounds],
        "overlap_fraction": ovl, "mean_clean_views": clean_mean,
        "n_in_field": int(in_field.sum()), "yield": s.yield_, "yield_in_field": s_in.yield_,
        "n_in_range": int(in_range.sum()), "yield_in_range": s_rng.yield_,
        "n_resolvable": int(resolvable.sum()), "yield_resolvable": s_res.yield_,
        "z_limits_mm": [z_lo - tol, z_hi + tol],
        "ghosts": s.ghosts, "mean_dz_mm": s.summary["mean_dz_mm"],
        "sigma_z_mm": s.summary["sigma_z_mm"],
        "sigma_z_dz": s.summary["sigma_z_mm"] / dz,
        "n_dz_outliers": int((np.abs(s.errors["dz_mm"].to_numpy()) > 0.3 * dz).sum()),
        # in-plane size: mean absolute diameter error of the matched particles (those
        # measured), dx; particles whose size could not be measured
        "diameter_mae_dx": s.summary["mae_diameter_mm"] / cam.resolution().dx_mm,
        "n_diameter_nan": int(r.particles["diameter_mm"].isna().sum()),
        "warnings": list(info.warnings),
    }


class _Counter:
    """Counts the calls of the locate steps that repeat per round (``--count``): wraps
    module attributes of :mod:`plenoptrack.locate` for one call, then restores them."""

    def __init__(self) -> None:
        import plenoptrack.locate.filters as filters
        import plenoptrack.locate.pipeline as pipeline
        import plenoptrack.locate.triangulate as tri

        self.c: dict[str, float] = {}
        self._orig = [(tri, "find_missing_images"), (tri, "triangulate"),
                      (pipeline, "triangulate"), (filters, "drop_weak")]
        self._saved = [getattr(m, n) for m, n in self._orig]
        fmi, trg, weak = tri.find_missing_images, tri.triangulate, filters.drop_weak

        def add(key: str, v: float) -> None:
            self.c[key] = self.c.get(key, 0) + v

        def find_missing_images(pool, frame, rule):
            t = time.perf_counter()
            live = np.isfinite(pool.tri.xyz[:, 0]) & ((pool.members >= 0).sum(axis=1) > 0)
            out = fmi(pool, frame, rule)
            add("find_missing_calls", 1)
            add("missing_predictions", int((pool.members[live] < 0).sum()))
            add("find_missing_s", time.perf_counter() - t)
            return out

        def triangulate(pool, frame, rows, *, min_views):
            t = time.perf_counter()
            trg(pool, frame, rows, min_views=min_views)
            add("triangulate_calls", 1)
            add("triangulated_rows", len(rows))
            add("triangulate_s", time.perf_counter() - t)

        def drop_weak(pool, frame, *, min_views, depth_margin):
            z = pool.tri.xyz[:, 2] if pool.tri is not None else None
            out = weak(pool, frame, min_views=min_views, depth_margin=depth_margin)
            add("dissolved_weak", len(out))
            if z is not None and len(out):
                span = frame.z_hi_mm - frame.z_lo_mm
                zo = z[out]
                add("dissolved_out_of_depth",
                    int(((zo < frame.z_lo_mm - depth_margin * span)
                         | (zo > frame.z_hi_mm + depth_margin * span)).sum()))
            return out

        self._new = [find_missing_images, triangulate, triangulate, drop_weak]

    def __enter__(self) -> _Counter:
        for (m, n), f in zip(self._orig, self._new, strict=True):
            setattr(m, n, f)
        return self

    def __exit__(self, *exc) -> None:
        for (m, n), f in zip(self._orig, self._saved, strict=True):
            setattr(m, n, f)


def count_case(case: Case, grid, cal, wf, params: LocateParams) -> dict:
    """One untimed call of ``case`` with the per-round steps counted (``--count``)."""
    img = frame_of(case, grid.require_camera())
    views = perspective_views(decode(img, grid, white=wf))
    with _Counter() as cnt:
        r = locate_views(views, cal.model, params=params)
    out = {"case": case.name, "n_images": r.info.n_images, "rounds": len(r.info.rounds),
           "free_clustered": int(sum(q.n_free for q in r.info.rounds)),
           "particles_per_round": [q.n_particles for q in r.info.rounds], **cnt.c}
    print(f"{case.name:>22}: " + ", ".join(
        f"{k} {v:.2f}" if isinstance(v, float) else f"{k} {v}" for k, v in out.items()
        if k != "case"), flush=True)
    return out


def _print(row: dict) -> None:
    st = ", ".join(f"{k[2:-2]} {row[k]:.2f}" for k in STAGES)
    print(f"{row['case']:>22}: {row['t_s']:.2f} s [decode+views {row['decode_views_s']:.2f}, "
          f"{st}] peak {row['peak_rss_mib']:.0f} MiB; {row['n_images']} images "
          f"({row['n_images'] / row['n_spheres']:.0f}/sphere, {100 * row['overlap_fraction']:.0f}"
          f" % overlapping), {row['n_rounds']} rounds ({row['n_free_clustered']} free), "
          f"deblend {row['n_deblend_candidates']} -> {row['n_regions_split']} split -> "
          f"{row['n_deblended_images']} discs; yield "
          f"{row['yield']:.3f} (in field {row['yield_in_field']:.3f}, in field and depth "
          f"limits {row['yield_in_range']:.3f}, resolvable {row['yield_resolvable']:.3f} of "
          f"{row['n_resolvable']}), ghosts "
          f"{row['ghosts']:.3f}, sigma z {row['sigma_z_dz']:.3f} dz; diameter MAE "
          f"{row['diameter_mae_dx']:.2f} dx ({row['n_diameter_nan']} not measured)",
          flush=True)


def _warm(case: Case, grid, cal, wf, params: LocateParams) -> None:
    """One untimed call on ``case``'s frame: numba caches loaded, allocator warmed."""
    img = frame_of(case, grid.require_camera())
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        locate_views(perspective_views(decode(img, grid, white=wf)), cal.model,
                     params=params)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--small", action="store_true", help="the 1.7 MP cases only")
    ap.add_argument("--cases", nargs="+", choices=sorted(ALL), help="these cases only")
    ap.add_argument("--reps", type=int, default=2, help="timed calls per case (fastest kept)")
    ap.add_argument("--seeds", nargs="+", type=int, metavar="SEED",
                    help="run every case at these seeds (spheres and noise re-drawn; saved "
                         "as the variant _seeds)")
    ap.add_argument("--list", action="store_true", help="print the cases and exit")
    ap.add_argument("--rigs-only", action="store_true",
                    help="make (calibrate and cache) the rigs of the cases and exit")
    ap.add_argument("--render-only", action="store_true",
                    help="render (cache) the frames of the cases and exit")
    ap.add_argument("--profile", choices=sorted(ALL), help="cProfile one case (not saved)")
    ap.add_argument("--top", type=int, default=30, help="functions --profile prints")
    ap.add_argument("--count", action="store_true",
                    help="count the per-round steps of the cases (untimed; saved as "
                         "locate_scaling_counts)")
    ap.add_argument("--set", nargs="+", default=[], metavar="NAME=VALUE",
                    help="LocateParams fields to change (e.g. max_rounds=2; a what-if, "
                         "saved with the variant _set)")
    a = ap.parse_args()
    if a.list:
        for k, v in RIGS.items():
            print(f"rig {k}: {v.describe()}")
        for c in ALL.values():
            print(f"{c.name}: {c.rig}, {c.n} spheres, |z| <= {c.zmax_mm:g} mm, "
                  f"{c.d_mm[0]:g}-{c.d_mm[1]:g} mm ({', '.join(c.sweeps)})")
        return
    cases = ([ALL[n] for n in a.cases] if a.cases else
             [ALL[a.profile]] if a.profile else SMALL if a.small else SMALL + LARGE)
    if a.seeds:
        cases = [replace(c, seed=s) for c in cases for s in a.seeds]
    retain_freed_memory()
    params = LocateParams(**{k: type(getattr(LocateParams(), k))(v) for k, v in
                             (kv.split("=", 1) for kv in a.set)})
    rows, rigs = [], {}
    from _results import speed_probe

    probe = [speed_probe()]
    for rig in dict.fromkeys(c.rig for c in cases):
        grid, cal, white = load_rig(rig)
        rigs[rig] = RIGS[rig].describe()
        if a.rigs_only:
            continue
        mine = [c for c in cases if c.rig == rig]
        if a.render_only:
            for c in mine:
                frame_of(c, grid.require_camera())
            continue
        wf = decode_white(white, grid)
        if a.count:
            counts = [count_case(c, grid, cal, wf, params) for c in mine]
            rows.extend(counts)
            continue
        _warm(max(mine, key=lambda c: (c.n, c.zmax_mm)), grid, cal, wf, params)
        print(f"== {rig}: {white.shape[1]} x {white.shape[0]} px, {cal.method}; "
              f"{a.reps} timed call(s) per case, fastest kept ==", flush=True)
        if a.profile:
            case = mine[0]
            img = frame_of(case, grid.require_camera())
            prof = cProfile.Profile()
            prof.enable()
            r = locate_views(perspective_views(decode(img, grid, white=wf)), cal.model,
                             params=params)
            prof.disable()
            st = ", ".join(f"{k[2:-2]} {getattr(r.info, k):.2f}" for k in STAGES)
            print(f"{case.name} under cProfile: [{st}]")
            pstats.Stats(prof).sort_stats("cumulative").print_stats(a.top)
            pstats.Stats(prof).sort_stats("tottime").print_stats(a.top)
            return
        for c in mine:
            row = run_case(c, grid, cal, wf, a.reps, params)
            _print(row)
            rows.append(row)
    if a.render_only or a.rigs_only:
        return
    if a.count:
        _save_counts(rows, a)
        return
    maxrss = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024
    probe.append(speed_probe())
    print(f"process peak (ru_maxrss) {maxrss:.0f} MiB; load average {os.getloadavg()[0]:.2f}; "
          f"speed probe {probe[0]:.3f} s at the start, {probe[1]:.3f} s at the end")
    _save(rows, rigs, a, maxrss, probe)


def _save_counts(rows: list[dict], a) -> None:
    from _results import rnd, save, table, variant

    cols = ["case", "n_images", "rounds", "free_clustered", "find_missing_calls",
            "missing_predictions", "find_missing_s", "triangulate_calls", "triangulated_rows",
            "triangulate_s", "dissolved_weak", "dissolved_out_of_depth"]
    body = [[rnd(r.get(c), 2) if isinstance(r.get(c), float) else r.get(c, 0) for c in cols]
            for r in rows]
    out = save("locate_scaling_counts",
               variant=variant("small" if a.small and not a.cases else None,
                               "cases" if a.cases else None),
               title="What the rounds of locate repeat (counted calls, one untimed call "
                     "per case)",
               script="benchmarks/bench_locate_scaling.py",
               tables=[table("Per case: particle images, clustering rounds and the free "
                             "images they clustered; calls of find_missing_images (adding "
                             "images, Table 15) and the (particle, view) predictions they "
                             "made; calls of triangulate and the particle rows they "
                             "(re-)triangulated; particles dissolved by drop_weak, and of "
                             "them for lying beyond the depth limits; seconds inside", cols,
                             body)],
               notes=["wrappers around plenoptrack.locate.triangulate.find_missing_images, "
                      "triangulate and plenoptrack.locate.filters.drop_weak; the seconds "
                      "include the wrappers' counting"],
               data={"rows": rows})
    print(f"-> {out}")


def _save(rows: list[dict], rigs: dict, a, maxrss: float, probe: list[float]) -> None:
    from _results import rnd, save, table, variant

    stage_cols = [k[2:] for k in STAGES]
    t_rows, c_rows, a_rows = [], [], []
    for r in rows:
        lab = [r["case"], f"{r['width_px']}x{r['height_px']}", r["n_spheres"],
               r["zmax_mm"], f"{r['d_min_mm']:g}-{r['d_max_mm']:g}"]
        t_rows.append(lab + [rnd(r["t_s"], 2), rnd(r["decode_views_s"], 2)]
                      + [rnd(r[k], 2) for k in STAGES] + [rnd(r["peak_rss_mib"], 0)])
        c_rows.append(lab[:1] + [r["n_images"], rnd(r["n_images"] / r["n_spheres"], 1),
                                 rnd(r["overlap_fraction"], 3), r["n_rounds"],
                                 r["n_free_clustered"], r["n_images_added"],
                                 r["n_deblend_candidates"], r["n_regions_split"],
                                 r["n_deblended_images"],
                                 rnd(1e3 * r["t_s"] / max(r["n_images"], 1), 3)])
        a_rows.append(lab[:1] + [r["n_in_field"], r["n_in_range"], r["n_particles"],
                                 rnd(r["yield"], 3), rnd(r["yield_in_field"], 3),
                                 rnd(r["yield_in_range"], 3), r["n_resolvable"],
                                 rnd(r["yield_resolvable"], 3), rnd(r["ghosts"], 3),
                                 rnd(r["mean_dz_mm"], 4), rnd(r["sigma_z_mm"], 4),
                                 rnd(r["sigma_z_dz"], 4), r["n_dz_outliers"],
                                 rnd(r["diameter_mae_dx"], 3), r["n_diameter_nan"]])
    lab_cols = ["case", "frame_px", "spheres", "zmax_mm", "diameter_mm"]
    out = save(
        "locate_scaling",
        variant=variant("small" if a.small and not a.cases else None,
                        "cases" if a.cases else None, "seeds" if a.seeds else None,
                        "set" if a.set else None),
        title="How the cost of locate grows with depth range, density and sphere size",
        script="benchmarks/bench_locate_scaling.py",
        tables=[table("Seconds per frame (background decoded once; decode + views + "
                      "locate_views, fastest of the timed calls) and per stage; peak resident "
                      "memory of the process during the case, MiB",
                      lab_cols + ["total_s", "decode_views_s", *stage_cols, "peak_rss_mib"],
                      t_rows),
                table("What the cost scales with: particle images (all views), per sphere, "
                      "fraction of the true images that touch another in their view, "
                      "clustering rounds and the free images they clustered, images added, "
                      "deblending candidates, those that split and the discs they gave; "
                      "milliseconds per image",
                      ["case", "images", "images_per_sphere", "overlap_fraction", "rounds",
                       "free_clustered", "added", "deblend_candidates", "deblend_split",
                       "deblend_discs",
                       "ms_per_image"], c_rows),
                table("Against the truth: yield over all spheres, over those in the field "
                      "(>= 10 views hold the whole image) and over those in the field and "
                      "within the depth limits locate accepts (the DLFC's calibrated range "
                      "grown by depth_margin: |z| <= 13.5 mm on the hex and rect rigs, "
                      "10.4 mm on rig1600 / rig6600), and over those of them clear of "
                      "every other sphere's image in >= min_views views (resolvable), "
                      "ghosts, mean and sigma z (|dz| > 0.3 dz: outliers), diameter MAE "
                      "of the matched particles (dx) and particles whose size was not "
                      "measured",
                      ["case", "in_field", "in_range", "found", "yield", "yield_in_field",
                       "yield_in_range", "resolvable", "yield_resolvable", "ghosts",
                       "mean_dz_mm", "sigma_z_mm", "sigma_z_dz", "dz_outliers",
                       "diameter_mae_dx", "diameter_not_measured"], a_rows)],
        notes=[f"rigs: {'; '.join(f'{k}: {v}' for k, v in rigs.items())}; frames cached "
               f"under {SCALING}",
               f"LocateParams changed: {', '.join(a.set) or 'none (defaults)'}",
               f"{a.reps} timed call(s) per case after one warm-up call per rig; freed memory "
               f"retained (as the CLI); process ru_maxrss {maxrss:.0f} MiB",
               "peak_rss_mib: VmHWM reset before each case, so it includes the heap kept "
               "from earlier cases",
               f"speed probe (_results.speed_probe, a fixed single-threaded workload): "
               f"{probe[0]:.3f} s at the start, {probe[1]:.3f} s at the end of the run; "
               f"times of runs are comparable where these are"],
        data={"rows": rows, "ru_maxrss_mib": maxrss,
              "loadavg": round(os.getloadavg()[0], 2), "speed_probe_s": probe})
    print(f"-> {out}")


if __name__ == "__main__":
    main()
