"""Speed of calibrated focal stacks on the target-frame grid (``calibration.stack``).

The rigs of ``bench_locate_speed.py`` (6600 x 4400 px, k1 = 0.05, tilt (3, -2) deg, DLFC;
and the 1600 x 1064 px one; calibrated once and cached) and their benchmark frames (500
and 40 spheres). For each: the views are made once (not timed), then
:func:`plenoptrack.calibration.iter_object_planes` refocuses ``--planes`` planes over
Z = -8 .. 8 mm one at a time onto the default grid (the calibrated field at one view
pixel); printed and saved: seconds per plane (the first call, which loads the compiled
kernel, apart; the first plane of the timed stack, which also interpolates the read
positions of the calibration in Z for the whole stack, apart), the projection of the
200-plane stack of issue 12 (first plane + 199 median planes), the grid, and the
process's peak memory (the stack is streamed: one plane is held at a time).

Usage::

    python benchmarks/bench_stack.py [--planes 20] [--small]

Results: ``benchmarks/results/stack.json`` (``stack_small.json`` with ``--small``: the
1.7 MP rig only).
"""

from __future__ import annotations

import argparse
import resource
import sys
import time
from pathlib import Path

import numpy as np

HERE = Path(__file__).resolve().parent
sys.path.insert(0, str(HERE))


def _measure(name: str, small: bool, n_planes: int) -> dict:
    import bench_locate_speed as bls

    from plenoptrack.calibration import iter_object_planes, object_grid
    from plenoptrack.lightfield import decode, perspective_views

    grid, cal, white = bls._rig(name)
    frame = bls._frame(grid, small)
    views = perspective_views(decode(frame, grid, white=white))
    g = object_grid(views, cal)
    zs = np.linspace(-8.0, 8.0, n_planes)
    t = time.perf_counter()
    next(iter_object_planes(views, cal, zs[:1], grid=g))
    first = time.perf_counter() - t
    times = []
    t = time.perf_counter()
    for _ in iter_object_planes(views, cal, zs, grid=g):
        now = time.perf_counter()
        times.append(now - t)
        t = now
    rest = times[1:] or times
    return {"rig": name, "views": list(views.images.shape), "grid": [g.n_rows, g.n_cols],
            "step_mm": g.step_mm, "planes": n_planes, "first_call_s": first,
            "first_plane_s": times[0], "per_plane_s": times,
            "median_s": float(np.median(rest)), "fastest_s": float(np.min(rest)),
            "planes_200_s": times[0] + 199 * float(np.median(rest)),
            "peak_rss_mb": resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--planes", type=int, default=20)
    ap.add_argument("--small", action="store_true", help="the 1.7 MP rig only")
    a = ap.parse_args()
    from plenoptrack.runtime import retain_freed_memory

    retain_freed_memory()
    runs = [("rig1600", True)] + ([] if a.small else [("rig6600", False)])
    rows, data = [], []
    for name, small in runs:
        m = _measure(name, small, a.planes)
        data.append(m)
        label = "1600 x 1064, 40 spheres" if small else "6600 x 4400, 500 spheres"
        rows.append([label, f"{m['views'][1]} x {m['views'][2]}",
                     f"{m['grid'][0]} x {m['grid'][1]}", round(m["step_mm"], 4),
                     round(m["first_plane_s"], 3), round(m["median_s"], 3),
                     round(m["fastest_s"], 3), round(m["planes_200_s"], 1),
                     round(m["peak_rss_mb"])])
        print(f"{label}: views {m['views']}, grid {m['grid']} at {m['step_mm']:.4f} mm; "
              f"first plane {m['first_plane_s']:.3f} s, then {m['median_s']:.3f} s/plane "
              f"(fastest {m['fastest_s']:.3f}; first call {m['first_call_s']:.2f} s); 200 "
              f"planes ~ {m['planes_200_s']:.0f} s; peak RSS {m['peak_rss_mb']:.0f} MB",
              flush=True)
    from _results import save, table

    cols = ["frame", "views_px", "grid_px", "step_mm", "first_plane_s",
            "median_s_per_plane", "fastest_s_per_plane", "200_planes_s", "peak_rss_mb"]
    notes = [f"{a.planes} planes over Z = -8 .. 8 mm (target frame), streamed; the views "
             "made once beforehand (not timed); 97 views; default grid and nodes (16 px)",
             "first plane: with the interpolation of the calibration's read positions in Z "
             "for the whole stack (the calibration projected at a few depths); the median "
             "and fastest over the other planes; 200 planes = first + 199 x median",
             "issue 12 target: a 200-plane stack of a 6600 x 4400 frame plus detection in "
             "<= 60 s and <= 2 GB"]
    out = save("stack", title="Calibrated focal stacks on the target-frame grid",
               script="benchmarks/bench_stack.py", tables=[table("Seconds per plane", cols,
                                                                 rows)],
               notes=notes, data={"runs": data}, variant="small" if a.small else None)
    print(f"-> {out}")


if __name__ == "__main__":
    main()
