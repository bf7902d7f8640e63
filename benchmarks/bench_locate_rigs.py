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
:func:`plenoptrack.simulate.experiment.visible_views`), ghosts, mean and sigma z / dz.

Usage::

    python benchmarks/bench_locate_rigs.py [--n 12 25] [--rigs hex-rot2 rect-M0.35]
"""

from __future__ import annotations

import argparse
import time
import warnings
from dataclasses import replace

import numpy as np

from plenoptrack.lightfield import decode, perspective_views
from plenoptrack.locate.perspective import LocateParams, locate
from plenoptrack.runtime import retain_freed_memory
from plenoptrack.simulate import SphereField, random_spheres, small_camera
from plenoptrack.simulate.experiment import score_particles, simulated_calibration, visible_views

RIGS = ("hex-rot2", "hex-rot0.8", "rect-M0.35")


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


def run(name: str, counts: list[int]) -> None:
    t0 = time.perf_counter()
    rig, z_max = make_rig(name)
    cam = rig.camera
    mag = cam.main_lens.magnification
    dz = cam.resolution().dz_mm
    w = cam.sensor.width_px * cam.sensor.pixel_pitch_mm / abs(mag)
    h = cam.sensor.height_px * cam.sensor.pixel_pitch_mm / abs(mag)
    print(f"\n== {name}: {cam.sensor.width_px} x {cam.sensor.height_px}, M {mag}, dz "
          f"{dz:.2f} mm (calibrated in {time.perf_counter() - t0:.0f} s) ==")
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
                r = locate(img, rig.grid, rig.calibration, background=rig.white,
                           params=LocateParams(centroid=cen))
                s_in = score_particles(r.particles, truth[in_field].reset_index(drop=True))
                s = score_particles(r.particles, truth)
                rr.append((s_in.n_matched, int(in_field.sum()), s.ghosts,
                           s.summary["mean_dz_mm"] / dz, s.summary["sigma_z_mm"] / dz))
        for cen, rr in rows.items():
            a = np.array(rr, dtype=float)
            print(f"[{n} spheres, {cen}] in-field yield {a[:, 0].sum():.0f}/{a[:, 1].sum():.0f}"
                  f" = {a[:, 0].sum() / a[:, 1].sum():.3f}, ghosts {a[:, 2].mean():.3f}, "
                  f"mean z {np.nanmean(a[:, 3]):+.4f} dz, sigma z {np.nanmean(a[:, 4]):.4f} dz")


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--n", type=int, nargs="+", default=[12, 25])
    ap.add_argument("--rigs", nargs="+", default=list(RIGS), choices=RIGS)
    a = ap.parse_args()
    retain_freed_memory()
    warnings.filterwarnings("ignore", message=".*assigned to no particle")
    for name in a.rigs:
        run(name, a.n)


if __name__ == "__main__":
    main()
