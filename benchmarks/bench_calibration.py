"""Benchmark of the volumetric calibration (issue 3, item 8; issue 16, item 4) -- prints figures.

Targets: calibration from 11 dot-card images of 1.7 MP (1600 x 1064, ``small_camera()``)
in <= 30 s, and from 11 full 6600 x 4400 images (``seed_camera()``) in <= 3 min, on the
2-core machine; from 11 full-size cards that fill the sensor as users make them
(``full-dense``: 0.8 mm spacing, 0.4 mm dots, the default of
``plenoptrack.evaluate.simulated_calibration``; ~62 000 dots, 4.5 million observations)
in <= 120 s and <= 3 GB peak memory (issue 16), on the seed's optics and on a second rig
(``full-dense-rect``: rectangular MLA turned 0.8 deg, M -0.4, k1 -0.03, tilt (2, 1.5) deg,
cards over -13 .. 13 mm). Timed: the calibration itself --
measuring the targets (read, decode, perspective views, per-view dot detection, plane
reconciliation, and for VDW the focal stacks), the DLFC's per-plane normal equations,
the order selection, the fit, and the leave-one-plane-out diagnostics -- not the
rendering: the images are rendered once (except where a rig says otherwise distortion
k1 = 0.05, tilt (3, -2) deg, Z = -10 .. 10 mm) and cached as TIFFs in a folder (default
``$TMPDIR/plenoptrack-bench-cal``). The process keeps freed memory for reuse, as the
command line does (``plenoptrack.runtime.retain_freed_memory``).

Usage::

    python benchmarks/bench_calibration.py                 # 1.7 MP only
    python benchmarks/bench_calibration.py --size full     # 29 MP (renders ~2 min once)
    python benchmarks/bench_calibration.py --size full-dense --methods dlfc
    python benchmarks/bench_calibration.py --size full-dense-rect --methods dlfc
    python benchmarks/bench_calibration.py --size both --methods dlfc

Printed per size: per-stage seconds (read, decode, views, detect, reconcile, focal
stacks, normal equations, order selection, fit, held-out diagnostics), the total per
method, the peak resident memory (``VmHWM``) of measuring, of the order selection and
fit, and of the diagnostics, the load average, and the leave-one-plane-out RMS error per
axis in mm and as fractions of the rig's dz and dx (seed Eqs. 10-11). Run time (2
cores): 1.7 MP about 1 min for the three methods (plus ~30 s rendering once); 29 MP
about 8 min (plus ~2 min rendering once); full-dense DLFC about 1.5 min (plus ~2 min
rendering once).

Results: printed, and saved to ``benchmarks/results/calibration.json`` by the complete
run (``--size both``, every method); a run of one size saves
``calibration_SIZE.json`` (the default run: ``calibration_small.json``), and a subset of
the methods adds them to the name (e.g. ``calibration_full-dense_dlfc.json``).
"""

from __future__ import annotations

import argparse
import functools
import gc
import sys
import tempfile
import time
from collections import defaultdict
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from plenoptrack.calibration import fit as F
from plenoptrack.calibration.models.fitting import plane_fits
from plenoptrack.io import read_image, write_tiff
from plenoptrack.runtime import retain_freed_memory
from plenoptrack.simulate import DotCard, White, ideal_grid, render

sys.path.insert(0, str(Path(__file__).resolve().parent))
from _rigs import RigSpec  # noqa: E402

TIMES: dict[str, float] = defaultdict(float)


def _rss_gb(field: str = "VmRSS") -> float:
    """Resident memory of this process, GB (1e9 bytes; ``/proc/self/status``: ``VmRSS``
    now, ``VmHWM`` the peak since the last :func:`_reset_peak`; NaN where there is no such
    file)."""
    try:
        for line in Path("/proc/self/status").read_text().splitlines():
            if line.startswith(field + ":"):
                return float(line.split()[1]) * 1024 / 1e9  # KiB -> GB
    except OSError:
        pass
    return float("nan")


def _reset_peak() -> None:
    """Start a new peak-memory window: ``VmHWM`` := ``VmRSS`` (Linux ``clear_refs`` 5)."""
    gc.collect()
    try:
        Path("/proc/self/clear_refs").write_text("5")
    except OSError:
        pass


def _loadavg() -> float | None:
    """The 1-minute load average of the machine (None where unknown): timings are only
    comparable at similar load."""
    try:
        return float(Path("/proc/loadavg").read_text().split()[0])
    except (OSError, ValueError, IndexError):
        return None


def _timed(name: str, fn):
    """Wrap ``fn`` so that its wall time accumulates in ``TIMES[name]``."""

    @functools.wraps(fn)
    def inner(*a, **kw):
        t = time.perf_counter()
        try:
            return fn(*a, **kw)
        finally:
            TIMES[name] += time.perf_counter() - t

    return inner


#: Per-stage timers inside measure_targets: (timer, name in the globals of the module that
#: defines measure_targets, looked up at call time -- names it does not have are not timed --,
#: column of the saved table).
STAGES = (("read image", "read_image", "read_image_s"), ("decode", "decode", "decode_s"),
          ("views", "perspective_views", "views_s"),
          ("detect dots", "detect_target", "detect_dots_s"),
          ("reconcile", "_reconcile", "reconcile_s"),
          ("focal stacks (vdw)", "_stack_dots", "focal_stacks_vdw_s"))
_MEASURE = F.measure_targets.__globals__
for _stage, _attr, _ in STAGES:
    if _attr in _MEASURE:
        _MEASURE[_attr] = _timed(_stage, _MEASURE[_attr])

@dataclass(frozen=True)
class Setup:
    """One benchmark rig (:class:`_rigs.RigSpec`: camera, pose, card depths, rays per
    pixel) and its card pattern (rendered once, cached)."""

    rig: RigSpec
    spacing_mm: float  # dot spacing
    dot_mm: float  # dot diameter

    def describe(self) -> str:
        r = self.rig
        return (f"{r.optics()}, {r.planes} cards z "
                f"{r.cards_mm[0]:g} .. {r.cards_mm[1]:g} mm (spacing {self.spacing_mm} mm, "
                f"dots {self.dot_mm} mm, {r.rays} rays per pixel)")


_OLD = (-10.0, 10.0)  # the cards' depths of the first three sizes
SIZES = {
    "small": Setup(RigSpec("1600", cards_mm=_OLD), 0.8, 0.4),
    "full": Setup(RigSpec("6600", cards_mm=_OLD), 2.0, 1.0),
    # the card that fills the sensor as users make them (the default of
    # plenoptrack.evaluate.simulated_calibration): ~6x the dots of "full"
    "full-dense": Setup(RigSpec("6600", cards_mm=_OLD), 0.8, 0.4),
    # the same cards on a second rig (bench_locate_scaling.py's rect6600): rectangular MLA
    # turned 0.8 deg, M -0.4, other distortion and tilt, cards over the whole -13 .. 13 mm
    "full-dense-rect": Setup(RigSpec("6600", layout="rectangular", magnification=-0.4,
                                     rotation_deg=0.8, k1=-0.03, tilt_deg=(2.0, 1.5)),
                             0.8, 0.4),
}
#: Targets per size: total seconds per method, and peak resident memory, GB (1e9 bytes;
#: only where the issue sets one: issue 16 item 4, 11 full-size cards filling the sensor).
LIMITS_S = {"small": 30.0, "full": 180.0, "full-dense": 120.0, "full-dense-rect": 120.0}
LIMITS_GB = {"full-dense": 3.0, "full-dense-rect": 3.0}


def render_series(size: str, folder: Path):
    """Render (once) the white image and the card series; return targets, white, camera."""
    st = SIZES[size]
    rig = st.rig
    cam = rig.camera()
    folder.mkdir(parents=True, exist_ok=True)
    wp = folder / "white.tif"
    if not wp.exists():
        t = time.perf_counter()
        img = render(cam, White(), noise=False, rays_per_pixel=rig.rays).image
        write_tiff(wp, np.rint(img).astype(np.uint16))
        print(f"  rendered white in {time.perf_counter() - t:.1f} s", flush=True)
    targets = []
    for k, z in enumerate(np.linspace(*rig.cards_mm, rig.planes)):
        p = folder / f"card_z{z:+06.2f}mm.tif"
        if not p.exists():
            t = time.perf_counter()
            r = render(cam, DotCard(float(z), st.spacing_mm, st.dot_mm), noise=True,
                       rays_per_pixel=rig.rays, tilt_deg=rig.tilt_deg, seed=k)
            write_tiff(p, np.rint(r.image).astype(np.uint16))
            print(f"  rendered {p.name} in {time.perf_counter() - t:.1f} s", flush=True)
        targets.append(F.TargetImage(p, float(z)))
    return targets, read_image(wp), cam


def bench(size: str, folder: Path, methods: list[str]) -> dict[str, float]:
    targets, white, cam = render_series(size, folder)
    grid = ideal_grid(cam)
    res = cam.resolution()
    spacing = SIZES[size].spacing_mm
    h, w = cam.sensor.height_px, cam.sensor.width_px
    print(f"\n== {size}: {w} x {h} px ({w * h / 1e6:.1f} MP), {len(targets)} images, "
          f"dz {res.dz_mm:.3f} mm, dx {res.dx_mm:.3f} mm")
    records = []
    for method in methods:
        TIMES.clear()
        peak = {}
        _reset_peak()
        rss0 = _rss_gb()
        t0 = time.perf_counter()
        obs = F.measure_targets(targets, grid, spacing_mm=spacing, camera=cam, white=white,
                                vdw=(method == "vdw"))
        tm = time.perf_counter() - t0
        peak["measure"] = _rss_gb("VmHWM")
        _reset_peak()  # (the windows' resets are not timed)
        # what calibrate(order="auto") does: a DLFC's order selection, fit and held-out
        # checks share one set of per-plane normal equations
        t1 = time.perf_counter()
        fits = plane_fits(obs, method, max(F.ORDER_CANDIDATES) if method == "dlfc" else 3)
        ts = time.perf_counter()
        order, scores = (F.select_order(obs, method, camera=cam, fits=fits)
                         if method == "dlfc" else (3, {}))
        tf = time.perf_counter()
        model = F.fit_model(obs, method, order=order, camera=cam, fits=fits)
        t2 = time.perf_counter()
        tne, tsel, tfit = ts - t1, tf - ts, t2 - tf
        peak["fit"] = _rss_gb("VmHWM")
        _reset_peak()
        t2 = time.perf_counter()
        diag = F.diagnose(model, obs, method=method, order=order, camera=cam, fits=fits)
        del fits
        tdiag = time.perf_counter() - t2
        peak["diagnostics"] = _rss_gb("VmHWM")
        load = _loadavg()
        total = tm + tne + tsel + tfit + tdiag
        s = diag.summary
        stages = ", ".join(f"{k} {v:.1f}" for k, v in TIMES.items())
        sel = (" (auto: " + ", ".join(f"order {k} {v:.3f}" for k, v in scores.items()) + ")"
               if scores else "")
        print(f"-- {method} order {order}{sel}: total {total:.1f} s = measure {tm:.1f} "
              f"({stages}) + normal equations {tne:.1f} + order selection {tsel:.1f} + fit "
              f"{tfit:.2f} + held-out diagnostics {tdiag:.1f}")
        print(f"   peak memory (VmHWM) GB: measure {peak['measure']:.2f}, order selection "
              f"and fit {peak['fit']:.2f}, diagnostics {peak['diagnostics']:.2f} (resident "
              f"before {rss0:.2f}); load average {load}", flush=True)
        print(f"   {s['n_dots']} dots, {s['n_observations']} observations, {s['n_views']} "
              f"views; fit residual {s['rms_residual_mm'] * 1e3:.2f} um")
        if "heldout_rms_z_mm" in s:
            x, y, z = (s[f"heldout_rms_{a}_mm"] for a in "xyz")
            print(f"   leave-one-plane-out RMS: x {x:.4f} y {y:.4f} z {z:.4f} mm = "
                  f"x {x / res.dx_mm:.3f} y {y / res.dx_mm:.3f} dx, z {z / res.dz_mm:.3f} dz")
        records.append({"size": size, "rig": SIZES[size].describe(), "width_px": w,
                        "height_px": h, "images": len(targets),
                        "dz_mm": res.dz_mm, "dx_mm": res.dx_mm, "method": method,
                        "order": order, "order_scores": scores, "total_s": total,
                        "measure_s": tm, "normal_equations_s": tne,
                        "order_selection_s": tsel, "fit_s": tfit, "diagnostics_s": tdiag,
                        "stages_s": dict(TIMES), "rss_before_gb": rss0,
                        "peak_rss_gb": dict(peak), "peak_gb": max(peak.values()),
                        "loadavg": load, "summary": dict(s)})
    return records


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--size", choices=[*SIZES, "both"], default="small")
    ap.add_argument("--methods", nargs="+", default=list(F.METHOD_NAMES),
                    choices=list(F.METHOD_NAMES))
    ap.add_argument("--cache", type=Path,
                    default=Path(tempfile.gettempdir()) / "plenoptrack-bench-cal")
    args = ap.parse_args()
    # as the command line (plenoptrack calibrate fit) does at start-up: freed memory is
    # reused rather than returned and faulted in again
    retain_freed_memory()
    sizes = ["small", "full"] if args.size == "both" else [args.size]
    summary = []
    records = []
    for size in sizes:
        recs = bench(size, args.cache / size, args.methods)
        records += recs
        for rec in recs:
            m, t, gb = rec["method"], rec["total_s"], rec["peak_gb"]
            lim_gb = LIMITS_GB.get(size)
            mem = f", peak {gb:.2f} GB" + (f" (target {lim_gb:.0f} GB)" if lim_gb else "")
            flag = "OK" if _met(rec) else "MISSED"
            summary.append(f"{size:10s} {m:8s} {t:7.1f} s  (target {LIMITS_S[size]:.0f} s)"
                           f"{mem} {flag}")
    print("\n" + "\n".join(summary))
    _save(records, args.size, args.methods, LIMITS_S)


def _met(rec: dict) -> bool:
    """Whether a run met its size's time and (where set) memory targets."""
    lim_gb = LIMITS_GB.get(rec["size"])
    return rec["total_s"] <= LIMITS_S[rec["size"]] and (lim_gb is None
                                                        or rec["peak_gb"] <= lim_gb)


def _save(records: list[dict], size: str, methods: list[str], limits: dict) -> None:
    """Save the printed figures as ``benchmarks/results/calibration[_SIZE][_METHODS].json``."""
    from _results import rnd, save, sig, table, variant

    speed, stages, acc = [], [], []
    for r in records:
        s, lim = r["summary"], limits[r["size"]]
        mp = f"{r['size']} ({r['width_px'] * r['height_px'] / 1e6:.1f} MP)"
        speed.append([mp, r["method"], r["order"], rnd(r["total_s"], 1), rnd(r["measure_s"], 1),
                      rnd(r["normal_equations_s"], 1), rnd(r["order_selection_s"], 1),
                      rnd(r["fit_s"], 2),
                      rnd(r["diagnostics_s"], 1), rnd(r["peak_gb"], 2), lim,
                      LIMITS_GB.get(r["size"]), "yes" if _met(r) else "no",
                      r.get("loadavg")])
        stages.append([mp, r["method"]] + [rnd(r["stages_s"].get(k), 1) for k, _, _ in STAGES])
        ho = [s.get(f"heldout_rms_{a}_mm") for a in "xyz"]
        acc.append([mp, r["method"], r["order"], s.get("n_dots"), s.get("n_observations"),
                    s.get("n_views"), sig(s["rms_residual_mm"] * 1e3),
                    *(sig(v) for v in ho),
                    sig(ho[0] / r["dx_mm"] if ho[0] is not None else None),
                    sig(ho[1] / r["dx_mm"] if ho[1] is not None else None),
                    sig(ho[2] / r["dz_mm"] if ho[2] is not None else None)])
    rigs = {r["size"]: r for r in records}
    out = save("calibration",
               variant=variant(None if size == "both" else size,
                               None if set(methods) == set(F.METHOD_NAMES)
                               else "-".join(methods)),
               title="Volumetric calibration from 11 dot cards: time and held-out error",
               script="benchmarks/bench_calibration.py",
               tables=[table("Seconds per method: measure (targets) + the DLFC's per-plane "
                             "normal equations + order selection + fit + held-out "
                             "diagnostics, and the peak resident memory (VmHWM), against the "
                             "targets",
                             ["size", "method", "order", "total_s", "measure_s",
                              "normal_equations_s", "order_selection_s", "fit_s",
                              "diagnostics_s", "peak_gb",
                              "target_s", "target_gb", "met", "loadavg_1min"], speed),
                       table("Seconds per stage of measuring the targets",
                             ["size", "method"] + [c for _, _, c in STAGES], stages),
                       table("Fit residual and leave-one-plane-out RMS error",
                             ["size", "method", "order", "dots", "observations", "views",
                              "fit_residual_um", "heldout_x_mm", "heldout_y_mm",
                              "heldout_z_mm", "heldout_x_dx", "heldout_y_dx", "heldout_z_dz"],
                             acc)],
               notes=["rigs: " + "; ".join(f"{k}: {r['rig']}, dz {r['dz_mm']:.3f} mm, dx "
                                           f"{r['dx_mm']:.3f} mm" for k, r in rigs.items()),
                      "every rig: 11 cards, noise seeded by plane index; DLFC order chosen "
                      "as calibrate(order='auto') does, order 3 for the other methods",
                      "peak_gb: the largest resident-memory peak (VmHWM, GB = 1e9 bytes) of "
                      "the three phases (measure; normal equations, order selection and "
                      "fit; diagnostics); the process keeps freed memory for reuse, as the "
                      "command line does",
                      "loadavg_1min: the machine's 1-minute load average after the run, the "
                      "benchmark's own threads (about 2) included; the machine is shared "
                      "with other work, so times at higher load are longer"],
               data={"runs": records})
    print(f"-> {out}")


if __name__ == "__main__":
    main()
