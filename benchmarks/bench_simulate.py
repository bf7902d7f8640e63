"""Speed and memory of the plenoptic simulator.

Usage::

    python benchmarks/bench_simulate.py            # small_camera (1600 x 1064 px) cases
    python benchmarks/bench_simulate.py --full     # + seed_camera 6600 x 4400 px, 500 spheres

Prints wall-clock seconds per render (after a warm-up that compiles/loads the numba
kernels) and the process's peak resident memory. About 15 s; ``--full`` about 1 min.

Results: printed, and saved to ``benchmarks/results/simulate.json`` by a ``--full`` run;
a run without ``--full`` saves ``simulate_small.json`` instead, and one with other than 64
rays per pixel adds ``_raysN`` to the name (e.g. ``simulate_small_rays16.json``).
"""

from __future__ import annotations

import argparse
import resource
import time

import numba

from plenoptrack.simulate import (
    Rig,
    SphereField,
    White,
    random_spheres,
    render,
    seed_camera,
    small_camera,
)

#: One row per render: scene, width px, height px, rays/px, seconds, Mray/s, peak RSS MB.
ROWS: list[list] = []


def peak_mb() -> float:
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0


def spheres_for(cam, n, seed=1):
    hw, hh = Rig.from_camera(cam).field_of_view_mm(0.0)
    vol = ((-0.9 * hw, 0.9 * hw), (-0.9 * hh, 0.9 * hh), (-10.0, 10.0))
    return random_spheres(n, vol, (0.5, 1.0), seed=seed)


def bench(name, cam, scene, **kw):
    t0 = time.perf_counter()
    res = render(cam, scene, **kw)
    dt = time.perf_counter() - t0
    h, w = res.image.shape
    print(f"{name:<42s} {w}x{h} px  {kw.get('rays_per_pixel', 64):>3d} rays/px  "
          f"{dt:7.2f} s  ({w * h * kw.get('rays_per_pixel', 64) / dt / 1e6:6.1f} Mray/s)  "
          f"peak RSS {peak_mb():7.0f} MB", flush=True)
    rays = kw.get("rays_per_pixel", 64)
    ROWS.append([name, w, h, rays, round(dt, 2), round(w * h * rays / dt / 1e6, 1),
                 round(peak_mb())])
    return dt


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--full", action="store_true", help="also the 6600 x 4400 px frame")
    ap.add_argument("--rays", type=int, default=64, help="rays per pixel (square number)")
    args = ap.parse_args()
    print(f"numba threads: {numba.get_num_threads()}")
    t0 = time.perf_counter()
    render(small_camera(width_px=64, height_px=48), [White(), SphereField(
        spheres_for(small_camera(width_px=64, height_px=48), 2))], noise=False)
    t_warm = time.perf_counter() - t0
    print(f"warm-up (compile or load cached kernels): {t_warm:.2f} s")
    cam = small_camera()
    bench("white, small_camera", cam, White(), rays_per_pixel=args.rays)
    bench("40 backlit spheres, small_camera", cam, SphereField(spheres_for(cam, 40)),
          rays_per_pixel=args.rays)
    bench("40 bright spheres, small_camera", cam,
          SphereField(spheres_for(cam, 40), backlit=False), rays_per_pixel=args.rays)
    if args.full:
        big = seed_camera()
        bench("500 backlit spheres, seed_camera", big, SphereField(spheres_for(big, 500)),
              rays_per_pixel=args.rays)
    _save(args.full, args.rays, t_warm)


def _save(full: bool, rays: int, t_warm: float) -> None:
    """Save the printed figures as ``benchmarks/results/simulate[_small][_raysN].json``."""
    import sys
    from pathlib import Path

    sys.path.insert(0, str(Path(__file__).resolve().parent))
    from _results import save, table, variant

    out = save("simulate", variant=variant(None if full else "small",
                                           f"rays{rays}" if rays != 64 else None),
               title="Simulator: render time and memory", script="benchmarks/bench_simulate.py",
               tables=[table(f"Wall-clock seconds per render, {rays} rays per pixel, warm "
                             "numba cache; peak RSS of the process so far",
                             ["scene", "width_px", "height_px", "rays_per_pixel", "seconds",
                              "mray_per_s", "peak_rss_mb"], ROWS)],
               notes=[f"numba threads: {numba.get_num_threads()}; spheres 0.5-1 mm over 90 % "
                      "of the field and z -10 .. 10 mm (seed 1), photon + read noise",
                      f"warm-up (compile or load cached kernels): {t_warm:.2f} s"],
               data={"warm_up_s": t_warm, "numba_threads": numba.get_num_threads(),
                     "renders": [dict(zip(["scene", "width_px", "height_px",
                                           "rays_per_pixel", "seconds", "mray_per_s",
                                           "peak_rss_mb"], r, strict=True)) for r in ROWS]})
    print(f"-> {out}")


if __name__ == "__main__":
    main()
