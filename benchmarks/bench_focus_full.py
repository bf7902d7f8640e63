"""Depth from focus on the seed's 29 MP sensor: a 200-plane stack plus detection (issue 12
item 6).

The rig of ``bench_locate_speed.py`` (6600 x 4400 px, k1 = 0.05, tilt (3, -2) deg, DLFC;
calibrated once and cached under ``/tmp/plenoptrack_bench_locate/rig6600``) and its
frame of 500 backlit spheres (|z| <= 8 mm). The background is decoded once beforehand
(:func:`plenoptrack.lightfield.decode.decode_white`, not timed); each timed call decodes
the frame against it, makes the views and runs
:func:`plenoptrack.locate.focus.locate_focus` in-process with 200 planes over
Z = -8 .. 8 mm (``dz_mm`` = 16 / 199 mm) on the default grid. Printed and saved: seconds
per stage (decode + views; the focal stack with its minimum-intensity projection and
Tenengrad volume; the detection after it), the particles found and their score against
the truth, and the process's peak memory (``ru_maxrss``, the whole run). The first call
(which loads the compiled kernels) is timed apart; the figure is the fastest of
``--reps`` calls (the machine is shared).

Usage::

    python benchmarks/bench_focus_full.py [--reps 3] [--planes 200]

Run time (2 cores): about 1 min per call once the rig and frame are cached (building
them first: about 13 min).

Results: ``benchmarks/results/focus_full.json`` (``focus_full_planesN.json`` with another
``--planes``).
"""

from __future__ import annotations

import argparse
import resource
import sys
import time
from pathlib import Path

HERE = Path(__file__).resolve().parent
sys.path.insert(0, str(HERE))

#: Depth range of the stack and of the frame's spheres, target frame, mm.
Z_RANGE = (-8.0, 8.0)


def _truth(grid):
    """The spheres of the cached frame (as ``bench_locate_speed._frame`` placed them)."""
    from plenoptrack.simulate import random_spheres

    cam = grid.require_camera()
    mag = abs(cam.main_lens.magnification)
    w = cam.sensor.width_px * cam.sensor.pixel_pitch_mm / mag
    h = cam.sensor.height_px * cam.sensor.pixel_pitch_mm / mag
    return random_spheres(500, ((-0.45 * w, 0.45 * w), (-0.45 * h, 0.45 * h), Z_RANGE),
                          (0.5, 1.0), seed=1)


def _peak_mb() -> float:
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024


def _call(img, grid, cal, wf, params) -> dict:
    from plenoptrack.lightfield import perspective_views
    from plenoptrack.lightfield.decode import decode
    from plenoptrack.locate.focus import locate_focus

    t, cpu = time.perf_counter(), time.process_time()
    views = perspective_views(decode(img, grid, white=wf))
    t_views = time.perf_counter() - t
    res = locate_focus(views, cal, params=params)
    total = time.perf_counter() - t
    info = res.info
    return {"t_s": total, "cpu_s": time.process_time() - cpu, "decode_views_s": t_views,
            "stack_s": info["t_stack_s"],
            "detection_s": info["t_total_s"] - info["t_stack_s"],
            "planes": info["n_planes"], "candidates": info["n_candidates"],
            "particles": info["n_particles"], "peak_rss_mb": _peak_mb(),
            "grid": list(res.grid.shape), "result": res}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--reps", type=int, default=3)
    ap.add_argument("--planes", type=int, default=200)
    a = ap.parse_args()
    import bench_locate_speed as bls

    from plenoptrack.evaluate import score_particles
    from plenoptrack.lightfield.decode import decode_white
    from plenoptrack.locate.focus import FocusParams
    from plenoptrack.runtime import retain_freed_memory

    retained = retain_freed_memory()
    grid, cal, white = bls._rig("rig6600")
    img = bls._frame(grid, False)
    wf = decode_white(white, grid)
    del white
    lo, hi = Z_RANGE
    params = FocusParams(z_lim_mm=Z_RANGE, dz_mm=(hi - lo) / (a.planes - 1))
    camera_res = grid.require_camera().resolution()
    print(f"frame {img.shape[1]} x {img.shape[0]} px, {a.planes} planes over Z = {lo:g} .. "
          f"{hi:g} mm (dz {params.dz_mm:.4f} mm = {params.dz_mm / camera_res.dz_mm:.3f} "
          f"of the depth resolution {camera_res.dz_mm:.3f} mm); one warm-up call, then "
          f"{a.reps} timed", flush=True)
    calls = []
    for i in range(a.reps + 1):
        c = _call(img, grid, cal, wf, params)
        res = c.pop("result")
        print(f"{'warm-up' if i == 0 else 'call'} {i}: {c['t_s']:.1f} s [decode + views "
              f"{c['decode_views_s']:.1f}, stack {c['stack_s']:.1f} "
              f"({c['stack_s'] / c['planes']:.3f} s/plane), detection "
              f"{c['detection_s']:.1f}]; CPU {c['cpu_s']:.1f} s (both cores); "
              f"{c['planes']} planes, {c['candidates']} candidates, "
              f"{c['particles']} particles; peak RSS {c['peak_rss_mb']:.0f} MB", flush=True)
        calls.append(c)
    timed = calls[1:] or calls
    best = min(timed, key=lambda c: c["t_s"])
    score = score_particles(res.particles, _truth(grid))
    s = score.summary
    r = camera_res
    print(f"fastest {best['t_s']:.1f} s/frame (target <= 60 s), peak RSS "
          f"{_peak_mb():.0f} MB (target <= 2048); yield {score.yield_:.3f}, ghosts "
          f"{score.ghosts:.3f}, sigma z {s['sigma_z_mm'] / r.dz_mm:.3f} dz, sigma x "
          f"{s['sigma_x_mm'] / r.dx_mm:.3f} dx", flush=True)
    from _results import rnd, save, table

    rows = [[f"{img.shape[1]} x {img.shape[0]}, 500 spheres", best["planes"],
             f"{best['grid'][0]} x {best['grid'][1]}", rnd(best["t_s"], 1),
             rnd(best["decode_views_s"], 2), rnd(best["stack_s"], 1),
             rnd(best["stack_s"] / best["planes"], 3), rnd(best["detection_s"], 1),
             rnd(best["cpu_s"], 1), round(_peak_mb()), best["particles"]]]
    acc = [[rnd(score.yield_, 3), rnd(score.ghosts, 3), rnd(s["mean_dz_mm"] / r.dz_mm, 4),
            rnd(s["sigma_z_mm"] / r.dz_mm, 4), rnd(s["sigma_x_mm"] / r.dx_mm, 3),
            rnd(s["sigma_y_mm"] / r.dx_mm, 3)]]
    out = save("focus_full",
               variant=None if a.planes == 200 else f"planes{a.planes}",
               title="Depth from focus at 29 MP: a 200-plane stack plus detection",
               script="benchmarks/bench_focus_full.py",
               tables=[table(f"Seconds per frame, fastest of {len(timed)} calls after one "
                             "warm-up (background decoded once, not timed)",
                             ["frame", "planes", "grid_px", "total_s", "decode_views_s",
                              "stack_s", "stack_s_per_plane", "detection_s", "cpu_s",
                              "peak_rss_mb", "particles"], rows),
                       table("Particles against the truth (the last call)",
                             ["yield", "ghosts", "mean_z_dz", "sigma_z_dz", "sigma_x_dx",
                              "sigma_y_dx"], acc)],
               notes=[f"rig of bench_locate_speed.py (6600 x 4400 px, k1 0.05, tilt (3, -2) "
                      f"deg, DLFC), its 500-sphere frame; dz {r.dz_mm:.3f} mm, dx "
                      f"{r.dx_mm:.4f} mm; planes every {params.dz_mm:.4f} mm over "
                      f"{lo:g} .. {hi:g} mm, FocusParams defaults otherwise",
                      "issue 12 target: a 200-plane stack of a 6600 x 4400 frame plus "
                      "detection in <= 60 s and <= 2 GB on the 2-core machine",
                      "cpu_s: the process's CPU seconds of the call (both cores; on a "
                      "shared machine half of it is the wall time two free cores would "
                      "take)",
                      "peak RSS: ru_maxrss of the whole run (frame, background, views, the "
                      "Tenengrad volume of the stack); freed memory "
                      + ("retained (as the CLI)" if retained else "returned")],
               data={"calls": calls, "score": s})
    print(f"-> {out}")


if __name__ == "__main__":
    main()
