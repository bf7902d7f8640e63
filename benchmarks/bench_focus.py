"""Depth from focus against the perspective method on the same frames (issue 12 item 4).

Two distorted, tilted rigs, each calibrated as a user would (white image, dot cards,
DLFC):

- ``hex``: the 1.7 MP rig of ``bench_locate.py`` (1600 x 1064 px, hexagonal, M -0.5,
  k1 = 0.05, tilt (3, -2) deg, DLFC from 11 cards over +-10 mm; cached); the same cards
  (rendered again) also calibrated by VDW for Hall (2019)'s own variant: thin-lens
  (alpha) planes, the particles dewarped through the VDW (``--stack thinlens``);
- ``rect``: the rectangular rig of ``tests/test_focus.py`` (1600 x 1064 px, MLA turned
  1.5 deg, M -0.4, k1 = 0.03, tilt (2, 1) deg, 9 cards over +-8 mm).

Frames of backlit spheres 0.5-1 mm at |z| <= 6 mm (``rect``) or 8 mm (``hex``) rendered
with the rig's pose: a sparse field (20 spheres in 80 % of the field), the full field
(40 spheres, the location benchmark's frame) and a dense one (80), ``--seeds`` frames
each. Every method locates every frame from the same
views (white-normalised at decoding); scored against the truth
(:func:`plenoptrack.evaluate.score_particles`): yield, ghosts, mean and sigma of the
depth error, in-plane sigma, diameter error (in dz and dx of the rig), seconds per frame
(the views made once beforehand, not timed).

Usage::

    python benchmarks/bench_focus.py [--seeds 1 2 3] [--rigs hex rect]

Results: ``benchmarks/results/focus.json`` (a subset of the rigs: ``focus_RIG.json``).
"""

from __future__ import annotations

import argparse
import sys
import time
from dataclasses import replace
from pathlib import Path

import numpy as np

HERE = Path(__file__).resolve().parent
sys.path.insert(0, str(HERE))

RIGS = ("hex", "rect")


def make_rig(name: str):
    """``(camera, {method label: calibration}, grid, white, tilt, |z| limit mm)``."""
    import bench_locate as bl

    from plenoptrack.evaluate import simulated_calibration
    from plenoptrack.simulate import small_camera

    if name == "hex":
        cam, grid, cal, white = bl.rig_1600()
        vdw = simulated_calibration(cam, tilt_deg=bl.TILT, z_range_mm=(-10.0, 10.0),
                                    planes=11, method="vdw")
        return cam, {"dlfc": cal, "vdw": vdw.calibration}, grid, white, bl.TILT, 8.0
    cam = small_camera(layout="rectangular", rotation_deg=1.5, magnification=-0.4)
    cam = replace(cam, main_lens=replace(cam.main_lens, distortion_k1=0.03))
    rig = simulated_calibration(cam, tilt_deg=(2.0, 1.0), z_range_mm=(-8.0, 8.0), planes=9)
    return cam, {"dlfc": rig.calibration}, rig.grid, rig.white, (2.0, 1.0), 6.0


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--seeds", type=int, nargs="+", default=[1, 2, 3])
    ap.add_argument("--rigs", nargs="+", default=list(RIGS), choices=RIGS)
    a = ap.parse_args()
    import bench_locate as bl

    from plenoptrack.evaluate import score_particles
    from plenoptrack.lightfield import decode, perspective_views
    from plenoptrack.locate import LocateParams, locate_views
    from plenoptrack.locate.focus import FocusParams, locate_focus
    from plenoptrack.runtime import retain_freed_memory
    from plenoptrack.simulate import SphereField, random_spheres, render

    retain_freed_memory()
    rows, data, notes = [], [], []
    for rig_name in a.rigs:
        cam, cals, grid, white, tilt, z_max = make_rig(rig_name)
        res = cam.resolution()
        w, h = bl.field_mm(cam)
        methods = {"perspective": ("dlfc", None), "focus": ("dlfc", "calibrated")}
        if "vdw" in cals:
            methods["focus, thin lens + VDW"] = ("vdw", "thinlens")
        notes.append(f"{rig_name}: {cam.sensor.width_px} x {cam.sensor.height_px} px "
                     f"{cam.microlens_array.layout}, M {cam.main_lens.magnification}, k1 "
                     f"{cam.main_lens.distortion_k1}, tilt {tilt} deg; dz {res.dz_mm:.3f} "
                     f"mm, dx {res.dx_mm:.3f} mm; |z| <= {z_max:g} mm")
        cases = [("sparse: 20 in 80 % of the field", 20, 0.4), ("full field: 40", 40, 0.5),
                 ("dense: 80 in the full field", 80, 0.5)]
        for label, n, frac in cases:
            per = {m: [] for m in methods}
            for seed in a.seeds:
                truth = random_spheres(n, ((-frac * w, frac * w), (-frac * h, frac * h),
                                           (-z_max, z_max)), (0.5, 1.0), seed=seed)
                img = render(cam, SphereField(truth), rays_per_pixel=16, seed=100 + seed,
                             tilt_deg=tilt).image
                views = perspective_views(decode(img, grid, white=white))
                for method, (cal_name, stack) in methods.items():
                    cal = cals[cal_name]
                    t = time.perf_counter()
                    if stack is None:
                        found = locate_views(views, cal.model,
                                             params=LocateParams()).particles
                    else:
                        fp = FocusParams(z_lim_mm=(-z_max - 1.0, z_max + 1.0), stack=stack)
                        found = locate_focus(views, cal, params=fp).particles
                    el = time.perf_counter() - t
                    s = score_particles(found, truth)
                    m = s.summary
                    per[method].append({"seed": seed, "yield": s.yield_, "ghosts": s.ghosts,
                                        "mean_dz": m["mean_dz_mm"] / res.dz_mm,
                                        "sigma_z": m["sigma_z_mm"] / res.dz_mm,
                                        "sigma_x": m["sigma_x_mm"] / res.dx_mm,
                                        "sigma_y": m["sigma_y_mm"] / res.dx_mm,
                                        "mae_d": m["mae_diameter_mm"] / res.dx_mm, "s": el})
            for method, runs in per.items():
                avg = {k: float(np.nanmean([r[k] for r in runs])) for k in runs[0]
                       if k != "seed"}
                rows.append([rig_name, label, method, round(avg["yield"], 3),
                             round(avg["ghosts"], 3), round(avg["mean_dz"], 4),
                             round(avg["sigma_z"], 4), round(avg["sigma_x"], 3),
                             round(avg["sigma_y"], 3), round(avg["mae_d"], 3),
                             round(avg["s"], 2)])
                print(f"[{rig_name} {label}] {method:24s} yield {avg['yield']:.3f}, ghosts "
                      f"{avg['ghosts']:.3f}, mean z {avg['mean_dz']:+.4f} dz, sigma z "
                      f"{avg['sigma_z']:.4f} dz, in-plane {avg['sigma_x']:.3f} / "
                      f"{avg['sigma_y']:.3f} dx, diameter MAE {avg['mae_d']:.3f} dx, "
                      f"{avg['s']:.2f} s/frame", flush=True)
                data.append({"rig": rig_name, "case": label, "method": method,
                             "runs": runs})
    from _results import save, table

    cols = ["rig", "frame", "method", "yield", "ghosts", "mean_z_dz", "sigma_z_dz",
            "sigma_x_dx", "sigma_y_dx", "diameter_mae_dx", "seconds_per_frame"]
    notes += [f"spheres 0.5-1 mm; seeds {a.seeds}; means over the frames; yield over all "
              "spheres placed (some are cut by the sensor edge in most views)",
              "focus: planes every dz/20 over the particles' depth range +- 1 mm on the "
              "field-of-view grid; perspective: LocateParams defaults; the views made once "
              "per frame, not timed"]
    variant = None if list(a.rigs) == list(RIGS) else "_".join(a.rigs)
    out = save("focus", variant=variant,
               title="Depth from focus against the perspective method",
               script="benchmarks/bench_focus.py", tables=[table("Both methods, same frames",
                                                                 cols, rows)],
               notes=notes, data={"cases": data})
    print(f"-> {out}")


if __name__ == "__main__":
    main()
