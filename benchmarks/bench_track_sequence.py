"""Tracking end to end on rendered sequences (issue 13's targets, measured as a user runs it).

The 1.7 MP distorted, tilted rig of ``bench_locate.py`` (1600 x 1064 px, k1 0.05, tilt
(3, -2) deg, DLFC; cached). Sequences of ``--frames`` frames, 1 ms apart, of 40 backlit
spheres 0.5-1 mm (``simulate.random_spheres`` over the full field, |z| <= 7 mm at t = 0)
rendered with the rig's pose:

- ``translate``: uniform velocity of 5 dx per frame in X, 3 dx in Y and 1 dz in depth
  (the issue's largest displacements);
- ``rotate``: solid rotation about the optical axis through the field centre at the rate
  that moves the field's corner 5 dx per frame, plus a drift of 1 dz per frame in depth
  (the velocity of a rotation plus a translation, summed per particle).

Every frame is located with the perspective method (``LocateParams`` defaults, white
image decoded once) and the sequence linked (``plenoptrack.track.link``, every method,
default radii from the rig); scored against the truth with
:func:`plenoptrack.evaluate.score_tracks` (link precision and recall, complete-track
fraction, RMS velocity error per axis in dx / dt and dz / dt). Spheres that leave the
field or the depth range have no truth row there (as ``simulate sequence``).

Usage::

    python benchmarks/bench_track_sequence.py [--frames 10] [--seed 1]

Results: ``benchmarks/results/track_sequence.json``.
"""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

import numpy as np
import pandas as pd

HERE = Path(__file__).resolve().parent
sys.path.insert(0, str(HERE))


def _truth(kind: str, spheres: pd.DataFrame, frames: int, dt: float, dx: float, dz: float,
           corner_mm: float) -> pd.DataFrame:
    from plenoptrack.simulate.motion import Rotation, Translation, sequence_truth

    drift = (0.0, 0.0, dz / dt)
    if kind == "translate":
        return sequence_truth(Translation(spheres, (5 * dx / dt, 3 * dx / dt, dz / dt)),
                              frames, dt)
    rate = np.degrees(5 * dx / corner_mm) / dt  # the corner moves 5 dx per frame
    rot = sequence_truth(Rotation(spheres, rate, (0.0, 0.0, 1.0), (0.0, 0.0, 0.0)), frames,
                         dt)
    rot["z_mm"] += drift[2] * rot["t_s"]  # the rotation is about Z: add the depth drift
    rot["w_mm_s"] += drift[2]
    return rot


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--frames", type=int, default=10)
    ap.add_argument("--seed", type=int, default=1)
    a = ap.parse_args()
    import bench_locate as bl

    from plenoptrack.evaluate import score_tracks
    from plenoptrack.lightfield import decode, perspective_views
    from plenoptrack.locate import LocateParams, locate_views
    from plenoptrack.runtime import retain_freed_memory
    from plenoptrack.simulate import SphereField, random_spheres, render
    from plenoptrack.simulate.motion import in_view
    from plenoptrack.track import METHODS, link

    retain_freed_memory()
    cam, grid, cal, white = bl.rig_1600()
    res = cam.resolution()
    dx, dz, dt = res.dx_mm, res.dz_mm, 1e-3
    w, h = bl.field_mm(cam)
    spheres = random_spheres(40, ((-0.45 * w, 0.45 * w), (-0.45 * h, 0.45 * h), (-7.0, 7.0)),
                             (0.5, 1.0), seed=a.seed, min_separation=0.2)
    rows, data = [], []
    for kind in ("translate", "rotate"):
        truth = _truth(kind, spheres, a.frames, dt, dx, dz, float(np.hypot(w, h) / 2))
        truth = truth[in_view(truth, cam, z_lim_mm=(-9.0, 9.0), tilt_deg=bl.TILT)]
        tables, t_loc = [], 0.0
        for k in range(a.frames):
            f = truth[truth["frame"] == k]
            img = render(cam, SphereField(f[["x_mm", "y_mm", "z_mm", "diameter_mm"]]),
                         rays_per_pixel=16, seed=200 + k, tilt_deg=bl.TILT).image
            t = time.perf_counter()
            views = perspective_views(decode(img, grid, white=white))
            p = locate_views(views, cal.model, params=LocateParams()).particles
            t_loc += time.perf_counter() - t
            tables.append(p)
        for method in METHODS:
            t = time.perf_counter()
            tracks = link(tables, dt_s=dt, rig=cam, method=method)
            t_link = time.perf_counter() - t
            s = score_tracks(tracks, truth)
            ru, rv, rw = s.rms_velocity_mm_s
            row = [kind, method, a.frames, len(truth), round(s.detection_yield, 3),
                   round(s.link_precision, 4), round(s.link_recall, 4),
                   round(s.complete_fraction, 3), round(ru / (dx / dt), 3),
                   round(rv / (dx / dt), 3), round(rw / (dz / dt), 3),
                   round(t_loc / a.frames, 2), round(t_link, 3)]
            rows.append(row)
            print(f"{kind:9s} {method:13s} detections {row[4]}, precision {row[5]}, recall "
                  f"{row[6]}, complete {row[7]}, velocity RMS {row[8]} / {row[9]} dx/dt, "
                  f"{row[10]} dz/dt; locate {row[11]} s/frame, link {row[12]} s", flush=True)
            data.append(dict(zip(["motion", "method"], row[:2], strict=True)))
    from _results import save, table

    cols = ["motion", "method", "frames", "true_detections", "detection_yield",
            "link_precision", "link_recall", "complete_tracks", "rms_u_dx_per_dt",
            "rms_v_dx_per_dt", "rms_w_dz_per_dt", "locate_s_per_frame", "link_s"]
    notes = [f"1600 x 1064 rig, k1 0.05, tilt (3, -2) deg, DLFC; dz {dz:.3f} mm, dx "
             f"{dx:.4f} mm; 40 spheres 0.5-1 mm, dt 1 ms, {a.frames} frames, seed {a.seed}",
             "issue 13 targets: link precision >= 0.99, recall >= 0.97, velocity RMS <= 0.5 "
             "dx/dt in-plane and <= 0.5 dz/dt in depth; link recall counts the links a "
             "perfect linker could make from the detections found (docs/tracking.md)"]
    out = save("track_sequence", title="Tracking end to end on rendered sequences",
               script="benchmarks/bench_track_sequence.py",
               tables=[table("Located frames linked, against the truth", cols, rows)],
               notes=notes, data={"cases": data})
    print(f"-> {out}")


if __name__ == "__main__":
    main()
