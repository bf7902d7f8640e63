"""Particle location on other rigs than the main benchmark's (issue 4: "build for the
general case").

Small 800 x 600 px rigs, each calibrated as a user would (white image -> grid, 9 dot
cards -> DLFC, ``simulate.experiment.simulated_calibration``), with their own lens
distortion, camera tilt and microlens array:

- ``hex-rot2``: hexagonal MLA turned by 2 deg, k1 = -0.03, tilt (-2, 1.5) deg, M = -0.5;
- ``hex-rot0.8``: the same with the MLA turned by 0.8 deg;
- ``rect-M0.35``: rectangular MLA turned by 1.5 deg, M = -0.35 (one view pixel per
  microlens, particle images 1-2.5 px in radius), k1 = -0.04, tilt (-2, 4) deg, cards
  over +-15 mm.

Backlit spheres 0.5-1 mm over 90 % of the field and +-6 mm (+-12 mm on the low
magnification) in depth, 4 frames per case, at two densities (12 and 25 spheres: on this
sensor a quarter of the 1.7 MP one, 25 is as dense as 100 there). Printed per case and
centroid mode: the yield over the spheres in the field (>= 10 views hold the whole image,
:func:`plenoptrack.evaluate.visible_views`) and over those of them that are resolvable
(clear of every other sphere's image in at least ``min_views`` views,
:func:`plenoptrack.evaluate.clean_views`), ghosts, mean and sigma z / dz.

Usage::

    python benchmarks/bench_locate_rigs.py [--n 12 25] [--rigs hex-rot2 rect-M0.35]

Run time (2 cores): about 2 min per rig (calibration included; nothing is cached).

Results: printed, and saved to ``benchmarks/results/locate_rigs.json`` by the complete run
(every rig, ``--n 12 25``); a subset of the rigs or other counts adds them to the name
(e.g. ``locate_rigs_hex-rot2_n12.json``).
"""

from __future__ import annotations

import argparse
import time
import warnings
from dataclasses import replace

import numpy as np

from plenoptrack.evaluate import (
    clean_views,
    score_particles,
    simulated_calibration,
    visible_views,
)
from plenoptrack.lightfield import decode, perspective_views
from plenoptrack.locate import LocateParams, locate
from plenoptrack.runtime import retain_freed_memory
from plenoptrack.simulate import SphereField, random_spheres, small_camera

RIGS = ("hex-rot2", "hex-rot0.8", "rect-M0.35")
#: What is kept of each frame, in order.
FRAME_FIGURES = ("matched_in_field", "in_field", "matched_resolvable", "resolvable",
                 "ghosts", "mean_z_dz", "sigma_z_dz")


def make_rig(name: str):
    """The calibrated rig ``name`` and its depth range of particles, mm."""
    if name.startswith("hex"):
        cam = small_camera(width_px=800, height_px=600, rotation_deg=float(name[7:]))
        cam = replace(cam, main_lens=replace(cam.main_lens, distortion_k1=-0.03))
        return simulated_calibration(cam, tilt_deg=(-2.0, 1.5), z_range_mm=(-8.0, 8.0),
                                     planes=9), 6.0
    cam = small_camera(width_px=800, height_px=600, layout="rectangular", rotation_deg=1.5,
                       magnification=-0.35)
    cam = replace(cam, main_lens=replace(cam.main_lens, distortion_k1=-0.04))
    return simulated_calibration(cam, tilt_deg=(-2.0, 4.0), z_range_mm=(-15.0, 15.0),
                                 planes=9, spacing_mm=1.2, dot_diameter_mm=0.6), 12.0


def run(name: str, counts: list[int]) -> dict:
    t0 = time.perf_counter()
    rig, z_max = make_rig(name)
    cam = rig.camera
    mag = cam.main_lens.magnification
    dz = cam.resolution().dz_mm
    w = cam.sensor.width_px * cam.sensor.pixel_pitch_mm / abs(mag)
    h = cam.sensor.height_px * cam.sensor.pixel_pitch_mm / abs(mag)
    print(f"\n== {name}: {cam.sensor.width_px} x {cam.sensor.height_px}, M {mag}, dz "
          f"{dz:.2f} mm (calibrated in {time.perf_counter() - t0:.0f} s) ==")
    fig = {"rig": name, "width_px": cam.sensor.width_px, "height_px": cam.sensor.height_px,
           "magnification": mag, "dz_mm": dz, "z_max_mm": z_max,
           "calibration_s": time.perf_counter() - t0, "cases": []}
    for n in counts:
        rows = {c: [] for c in ("weighted", "binary")}
        for seed in (1, 2, 3, 4):
            truth = random_spheres(n, ((-0.45 * w, 0.45 * w), (-0.45 * h, 0.45 * h),
                                       (-z_max, z_max)), (0.5, 1.0), seed=seed)
            img = rig.render(SphereField(truth), rays_per_pixel=16, seed=50 + seed).image
            views = perspective_views(decode(img, rig.grid, white=rig.white))
            in_field = visible_views(truth, rig.calibration.model, views,
                                     magnification=mag) >= 10
            for cen, rr in rows.items():
                params = LocateParams(centroid=cen)
                r = locate(img, rig.grid, rig.calibration, background=rig.white,
                           params=params)
                # ... and of those, the spheres whose image is clear of every other
                # sphere's in at least min_views views (resolvable by any per-view
                # segmentation; bench_locate_scaling.py reports the same)
                resolvable = in_field & (clean_views(
                    truth, rig.calibration.model, views.uv_mm, magnification=mag)
                    >= params.with_optics(cam).min_views)
                s_in = score_particles(r.particles, truth[in_field].reset_index(drop=True))
                s_res = score_particles(r.particles,
                                        truth[resolvable].reset_index(drop=True))
                s = score_particles(r.particles, truth)
                rr.append((s_in.n_matched, int(in_field.sum()), s_res.n_matched,
                           int(resolvable.sum()), s.ghosts,
                           s.summary["mean_dz_mm"] / dz, s.summary["sigma_z_mm"] / dz))
        for cen, rr in rows.items():
            a = np.array(rr, dtype=float)
            print(f"[{n} spheres, {cen}] in-field yield {a[:, 0].sum():.0f}/{a[:, 1].sum():.0f}"
                  f" = {a[:, 0].sum() / a[:, 1].sum():.3f} (resolvable "
                  f"{a[:, 2].sum():.0f}/{a[:, 3].sum():.0f}), ghosts {a[:, 4].mean():.3f}, "
                  f"mean z {np.nanmean(a[:, 5]):+.4f} dz, sigma z {np.nanmean(a[:, 6]):.4f} dz")
            fig["cases"].append({"n": n, "centroid": cen, "frames": [
                dict(zip(FRAME_FIGURES, f, strict=True)) for f in rr]})
    return fig


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--n", type=int, nargs="+", default=[12, 25])
    ap.add_argument("--rigs", nargs="+", default=list(RIGS), choices=RIGS)
    a = ap.parse_args()
    retain_freed_memory()
    warnings.filterwarnings("ignore", message=".*assigned to no particle")
    figs = [run(name, a.n) for name in a.rigs]
    _save(figs, a.rigs, a.n)


def _save(figs: list[dict], rigs: list[str], counts: list[int]) -> None:
    """Save the printed figures as ``benchmarks/results/locate_rigs[_RIGS][_nN].json``."""
    import sys
    from pathlib import Path

    sys.path.insert(0, str(Path(__file__).resolve().parent))
    from _results import save, sig, table, variant

    rows = []
    for f in figs:
        for c in f["cases"]:
            a = np.array([[r[k] for k in FRAME_FIGURES] for r in c["frames"]], dtype=float)
            rows.append([f["rig"], c["n"], c["centroid"], len(a), int(a[:, 0].sum()),
                         int(a[:, 1].sum()), sig(a[:, 0].sum() / a[:, 1].sum()),
                         int(a[:, 3].sum()), sig(a[:, 2].sum() / max(a[:, 3].sum(), 1)),
                         sig(a[:, 4].mean()), sig(np.nanmean(a[:, 5]), 2),
                         sig(np.nanmean(a[:, 6]))])
    out = save("locate_rigs",
               variant=variant(None if set(rigs) == set(RIGS) else "-".join(rigs),
                               None if list(counts) == [12, 25]
                               else "n" + "-".join(map(str, counts))),
               title="Particle location on other rigs (800 x 600 px)",
               script="benchmarks/bench_locate_rigs.py",
               tables=[table("Yield over the spheres in the field (>= 10 views hold the whole "
                             "image) and over those of them that are resolvable (clear of "
                             "every other sphere's image in >= min_views views), ghosts, "
                             "mean and sigma z over the frames",
                             ["rig", "spheres", "centroid", "frames", "found_in_field",
                              "in_field", "yield_in_field", "resolvable",
                              "yield_resolvable", "ghosts", "mean_z_dz", "sigma_z_dz"],
                             rows)],
               notes=["rigs: " + "; ".join(
                   f"{f['rig']} M {f['magnification']}, dz {f['dz_mm']:.2f} mm, spheres "
                   f"|z| <= {f['z_max_mm']:.0f} mm (calibrated in {f['calibration_s']:.0f} s)"
                   for f in figs),
                      "each rig calibrated from its own white image and 9 cards "
                      "(simulated_calibration); backlit spheres 0.5-1 mm over 90 % of the "
                      "field, frames seeded 1-4 (renders 51-54), 16 rays per pixel"],
               data={"rigs": figs})
    print(f"-> {out}")


if __name__ == "__main__":
    main()
