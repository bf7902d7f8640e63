"""Speed and memory of the plenoptic simulator.

Usage::

    python benchmarks/bench_simulate.py            # small_camera (1600 x 1064 px) cases
    python benchmarks/bench_simulate.py --full     # + seed_camera 6600 x 4400 px, 500 spheres

Prints wall-clock seconds per render (after a warm-up that compiles/loads the numba
kernels) and the process's peak resident memory.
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
    print(f"warm-up (compile or load cached kernels): {time.perf_counter() - t0:.2f} s")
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


if __name__ == "__main__":
    main()
