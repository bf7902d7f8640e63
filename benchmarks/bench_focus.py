"""Depth from focus against the perspective method on the same frames (issue 12 item 4).

The 1.7 MP rig of ``bench_locate.py`` (1600 x 1064 px, k1 = 0.05, tilt (3, -2) deg, DLFC
from 11 cards; calibrated once and cached) and frames of backlit spheres 0.5-1 mm at
|z| <= 8 mm rendered with the rig's pose: a sparse field (20 spheres in 80 % of the
field) and the benchmark's full field (40 spheres), ``--seeds`` frames each. Both methods
locate every frame from the same views (white-normalised at decoding); scored against
the truth (:func:`plenoptrack.evaluate.score_particles`): yield, ghosts, mean and sigma
of the depth error, in-plane sigma, diameter error (in dz and dx of the rig), seconds
per frame (the views made once beforehand, not timed).

Usage::

    python benchmarks/bench_focus.py [--seeds 1 2 3]

Results: ``benchmarks/results/focus.json``.
"""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

import numpy as np

HERE = Path(__file__).resolve().parent
sys.path.insert(0, str(HERE))


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--seeds", type=int, nargs="+", default=[1, 2, 3])
    a = ap.parse_args()
    import bench_locate as bl

    from plenoptrack.evaluate import score_particles
    from plenoptrack.lightfield import decode, perspective_views
    from plenoptrack.locate import LocateParams, locate_views
    from plenoptrack.locate.focus import FocusParams, locate_focus
    from plenoptrack.runtime import retain_freed_memory
    from plenoptrack.simulate import SphereField, random_spheres, render

    retain_freed_memory()
    cam, grid, cal, white = bl.rig_1600()
    res = cam.resolution()
    w, h = bl.field_mm(cam)
    cases = [("sparse: 20 in 80 % of the field", 20, 0.4),
             ("full field: 40", 40, 0.5)]
    rows, data = [], []
    for label, n, frac in cases:
        per = {"perspective": [], "focus": []}
        for seed in a.seeds:
            truth = random_spheres(n, ((-frac * w, frac * w), (-frac * h, frac * h),
                                       (-8.0, 8.0)), (0.5, 1.0), seed=seed)
            img = render(cam, SphereField(truth), rays_per_pixel=16, seed=100 + seed,
                         tilt_deg=bl.TILT).image
            views = perspective_views(decode(img, grid, white=white))
            for method in per:
                t = time.perf_counter()
                if method == "perspective":
                    found = locate_views(views, cal.model, params=LocateParams()).particles
                else:
                    found = locate_focus(views, cal,
                                         params=FocusParams(z_lim_mm=(-9.0, 9.0))).particles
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
            avg = {k: float(np.nanmean([r[k] for r in runs])) for k in runs[0] if k != "seed"}
            rows.append([label, method, round(avg["yield"], 3), round(avg["ghosts"], 3),
                         round(avg["mean_dz"], 4), round(avg["sigma_z"], 4),
                         round(avg["sigma_x"], 3), round(avg["sigma_y"], 3),
                         round(avg["mae_d"], 3), round(avg["s"], 2)])
            print(f"[{label}] {method:11s} yield {avg['yield']:.3f}, ghosts {avg['ghosts']:.3f}, "
                  f"mean z {avg['mean_dz']:+.4f} dz, sigma z {avg['sigma_z']:.4f} dz, in-plane "
                  f"{avg['sigma_x']:.3f} / {avg['sigma_y']:.3f} dx, diameter MAE "
                  f"{avg['mae_d']:.3f} dx, {avg['s']:.2f} s/frame", flush=True)
            data.append({"case": label, "method": method, "runs": runs})
    from _results import save, table

    cols = ["frame", "method", "yield", "ghosts", "mean_z_dz", "sigma_z_dz", "sigma_x_dx",
            "sigma_y_dx", "diameter_mae_dx", "seconds_per_frame"]
    notes = [f"1600 x 1064 rig, k1 0.05, tilt (3, -2) deg, DLFC; dz {res.dz_mm:.3f} mm, dx "
             f"{res.dx_mm:.3f} mm; spheres 0.5-1 mm, |z| <= 8 mm; seeds {a.seeds}; means over "
             "the frames; yield over all spheres placed (some are cut by the sensor edge in "
             "most views)",
             "focus: planes every dz/20 over -9 .. 9 mm on the field-of-view grid; "
             "perspective: LocateParams defaults; the views made once per frame, not timed"]
    out = save("focus", title="Depth from focus against the perspective method",
               script="benchmarks/bench_focus.py", tables=[table("Both methods, same frames",
                                                                 cols, rows)],
               notes=notes, data={"cases": data})
    print(f"-> {out}")


if __name__ == "__main__":
    main()
