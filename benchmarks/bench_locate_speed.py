"""Speed of ``locate`` on the seed's 29 MP sensor with 500 particles (issue 4 item 10).

The rig of ``bench_locate.py`` part 2 (6600 x 4400 px, k1 = 0.05, tilt (3, -2) deg, DLFC;
calibrated once by that script and cached under ``/tmp/plenoptrack_bench_locate/rig6600``)
and one frame of 500 backlit spheres rendered once at 4 rays per pixel and cached as a
TIFF next to it. For both centroid modes ``locate`` is called once to load the numba
caches, then ``--reps`` times; printed: seconds per frame (each call and the fastest),
per stage (``decode + views`` is the time outside ``locate_views``: decoding the frame and
the background, and the resampling to views) and the particle count.

A second figure, ``background decoded once``, times the per-frame work of a sequence
that shares one background: the background is decoded once beforehand with
:func:`plenoptrack.lightfield.decode.decode_white` (not timed), then every frame is
decoded against it and located (``decode`` + ``perspective_views`` + ``locate_views``,
timed). Both paths give the same particles.

The machine is shared: run it on a quiet machine and read the fastest call.

The allocator is configured as the command-line tool configures it
(:func:`plenoptrack.runtime.retain_freed_memory`: freed memory is kept for the next
frame); ``--default-malloc`` times glibc's defaults instead, under which every frame
touches its ~2 GB of fresh pages again (on this VM, whose free pages are handed back to
the host, that alone made the same segmentation take 0.8 or 1.8 s).

Usage::

    python benchmarks/bench_locate_speed.py [--reps 3] [--small] [--default-malloc]

Run time (2 cores): about 1.5 min with 3 reps once the rig and frame are cached
(``--small``: about 15 s).

Results: printed, and saved to ``benchmarks/results/locate_speed.json``; ``--small`` adds
``_small`` and ``--default-malloc`` ``_default-malloc`` to the name (e.g.
``locate_speed_small.json``).
"""

from __future__ import annotations

import argparse
import os
import sys
import time
from pathlib import Path

import numpy as np
from bench_locate import STAGES  # the stage list, shared

from plenoptrack.calibration.file import CalibrationFile
from plenoptrack.io import read_image, write_tiff
from plenoptrack.lightfield import perspective_views
from plenoptrack.lightfield.decode import decode, decode_white
from plenoptrack.locate import LocateParams, locate, locate_views
from plenoptrack.mla.grid import MicrolensGrid
from plenoptrack.runtime import retain_freed_memory

CACHE = Path(os.environ.get("PLENOPTRACK_BENCH_CACHE", "/tmp/plenoptrack_bench_locate"))


def _rig(name: str):
    d = CACHE / name
    if not (d / "cal.json").exists():
        sys.path.insert(0, str(Path(__file__).parent))
        import bench_locate  # calibrates and caches the rig (many minutes for 29 MP)

        if name == "rig6600":
            from plenoptrack.simulate import seed_camera

            bench_locate._cached_rig(name, bench_locate._distorted(seed_camera()), 4)
        else:
            bench_locate.rig_1600()
    grid = MicrolensGrid.load(d / "mla.json")
    return grid, CalibrationFile.load(d / "cal.json", grid), read_image(d / "white.tif")


def _frame(grid: MicrolensGrid, small: bool) -> np.ndarray:
    """The benchmark frame, rendered once and cached as a TIFF."""
    from plenoptrack.simulate import SphereField, random_spheres, render

    n, rays, name = (40, 16, "frame40_small.tif") if small else (500, 4, "frame500_seed1.tif")
    p = CACHE / name
    if not p.exists():
        cam = grid.require_camera()
        mag = abs(cam.main_lens.magnification)
        w = cam.sensor.width_px * cam.sensor.pixel_pitch_mm / mag
        h = cam.sensor.height_px * cam.sensor.pixel_pitch_mm / mag
        f = 0.5 if small else 0.45
        truth = random_spheres(n, ((-f * w, f * w), (-f * h, f * h), (-8.0, 8.0)), (0.5, 1.0),
                               seed=1)
        img = render(cam, SphereField(truth), rays_per_pixel=rays,
                     seed=(101 if small else 201), tilt_deg=(3.0, -2.0)).image
        write_tiff(p, img)
    return read_image(p)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--reps", type=int, default=3)
    ap.add_argument("--small", action="store_true", help="the 1.7 MP rig, 40 spheres")
    ap.add_argument("--default-malloc", action="store_true",
                    help="time with glibc's default allocator settings")
    a = ap.parse_args()
    retained = False if a.default_malloc else retain_freed_memory()
    grid, cal, white = _rig("rig1600" if a.small else "rig6600")
    img = _frame(grid, a.small)
    print(f"frame {img.shape[1]}x{img.shape[0]} px, calibration {cal.method}, "
          f"{a.reps} timed calls per mode after one warm-up call; freed memory "
          f"{'retained (as the CLI)' if retained else 'returned (glibc defaults)'}")
    wf = decode_white(white, grid)  # precomputed once for the sequence figure
    fig = {"width_px": img.shape[1], "height_px": img.shape[0], "method": cal.method,
           "reps": a.reps, "retained": bool(retained), "modes": []}
    for cen in ("weighted", "binary"):
        params = LocateParams(centroid=cen)
        r = locate(img, grid, cal, background=white, params=params)  # warm-up
        times, n_p = [], len(r.particles)
        calls = []
        for _ in range(a.reps):
            t = time.perf_counter()
            r = locate(img, grid, cal, background=white, params=params)
            el = time.perf_counter() - t
            times.append(el)
            st = ", ".join(f"{k[2:-2]} {getattr(r.info, k):.2f}" for k in STAGES)
            print(f"[{cen}] locate {el:.2f} s  [decode + views {el - r.info.t_total_s:.2f}, "
                  f"{st}]  {len(r.particles)} particles")
            calls.append({"t_s": el, "decode_views_s": el - r.info.t_total_s,
                          **{k: getattr(r.info, k) for k in STAGES}, "particles": len(r.particles)})
        seq = []
        for _ in range(a.reps):
            t = time.perf_counter()
            views = perspective_views(decode(img, grid, white=wf))
            r2 = locate_views(views, cal.model, params=params)
            seq.append(time.perf_counter() - t)
        same = len(r2.particles) == n_p and np.allclose(
            r2.particles.to_numpy(float), r.particles.to_numpy(float), equal_nan=True)
        print(f"[{cen}] fastest locate {min(times):.2f} s/frame (target <= "
              f"{'1' if a.small else '5'} s); background decoded once: fastest "
              f"{min(seq):.2f} s/frame (same particles: {same})")
        fig["modes"].append({"centroid": cen, "calls": calls, "background_once_s": seq,
                             "same_particles": bool(same), "particles": n_p})
    _save(fig, a.small, a.default_malloc)


def _save(fig: dict, small: bool, default_malloc: bool) -> None:
    """Save the printed figures as ``benchmarks/results/locate_speed[_small]...json``."""
    sys.path.insert(0, str(Path(__file__).parent))
    from _results import rnd, save, table, variant

    stage_cols = [k[2:] for k in STAGES]
    speed, stages = [], []
    for mode in fig["modes"]:
        ts = [c["t_s"] for c in mode["calls"]]
        fast = mode["calls"][int(np.argmin(ts))] if ts else None
        speed.append([mode["centroid"], rnd(min(ts) if ts else None, 2),
                      rnd(np.median(ts) if ts else None, 2), len(ts),
                      rnd(min(mode["background_once_s"]) if ts else None, 2),
                      mode["particles"], "yes" if mode["same_particles"] else "no"])
        if fast is not None:
            stages.append([mode["centroid"], rnd(fast["decode_views_s"], 2)]
                          + [rnd(fast[k], 2) for k in STAGES])
    w, h = fig["width_px"], fig["height_px"]
    out = save("locate_speed",
               variant=variant("small" if small else None,
                               "default-malloc" if default_malloc else None),
               title=f"Speed of locate on a {w} x {h} frame "
                     f"({'40' if small else '500'} spheres)",
               script="benchmarks/bench_locate_speed.py",
               tables=[table(f"Seconds per frame over {fig['reps']} timed calls per mode after "
                             "one warm-up call; background decoded once: decode + views + "
                             "locate_views against a precomputed background",
                             ["centroid", "fastest_s", "median_s", "calls",
                              "background_once_fastest_s", "particles", "same_particles"],
                             speed),
                       table("Stages of the fastest call, seconds (decode_views: the time "
                             "outside locate_views)", ["centroid", "decode_views_s",
                                                       *stage_cols], stages)],
               notes=[f"rig of bench_locate.py ({'1.7 MP' if small else '29 MP, part 2'}), "
                      f"calibration {fig['method']}; frame cached under {CACHE}",
                      "freed memory " + ("retained (retain_freed_memory, as the CLI)"
                                         if fig["retained"] else "returned (glibc defaults)")],
               data=fig)
    print(f"-> {out}")


if __name__ == "__main__":
    main()
