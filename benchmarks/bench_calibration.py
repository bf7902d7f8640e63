"""Benchmark of the volumetric calibration (issue 3, item 8) -- prints figures.

Targets: calibration from 11 dot-card images of 1.7 MP (1600 x 1064, ``small_camera()``)
in <= 30 s, and from 11 full 6600 x 4400 images (``seed_camera()``) in <= 3 min, on the
2-core machine. Timed: the calibration itself -- measuring the targets (decode,
perspective views, per-view dot detection, plane reconciliation, and for VDW the focal
stacks), the fit, and the leave-one-plane-out diagnostics -- not the rendering: the images
are rendered once (distortion k1 = 0.05, tilt (3, -2) deg, Z = -10 .. 10 mm) and cached as
TIFFs in a folder (default ``$TMPDIR/plenoptrack-bench-cal``).

Usage::

    python benchmarks/bench_calibration.py                 # 1.7 MP only
    python benchmarks/bench_calibration.py --size full     # 29 MP (renders ~2 min once)
    python benchmarks/bench_calibration.py --size both --methods dlfc

Printed per size: per-stage seconds (decode, views, detect, reconcile, focal stacks, fit,
held-out diagnostics), the total per method, and the leave-one-plane-out RMS error per axis
in mm and as fractions of the rig's dz and dx (seed Eqs. 10-11).
"""

from __future__ import annotations

import argparse
import functools
import tempfile
import time
from collections import defaultdict
from dataclasses import replace
from pathlib import Path

import numpy as np

from plenoptrack.calibration import fit as F
from plenoptrack.io import read_image, write_tiff
from plenoptrack.simulate import DotCard, White, ideal_grid, render, seed_camera, small_camera

TIMES: dict[str, float] = defaultdict(float)


def _timed(name: str, fn):
    """Wrap ``fn`` so that its wall time accumulates in ``TIMES[name]``."""

    @functools.wraps(fn)
    def inner(*a, **kw):
        t = time.perf_counter()
        try:
            return fn(*a, **kw)
        finally:
            TIMES[name] += time.perf_counter() - t

    return inner


# per-stage timers inside measure_targets (module attributes it looks up at call time)
F.decode = _timed("decode", F.decode)
F.perspective_views = _timed("views", F.perspective_views)
F.detect_target = _timed("detect dots", F.detect_target)
F.reconcile_planes = _timed("reconcile", F.reconcile_planes)
F._stack_dots = _timed("focal stacks (vdw)", F._stack_dots)
F.read_image = _timed("read image", F.read_image)

SIZES = {
    # name: (camera, spacing mm, dot diameter mm, rays per pixel)
    "small": (lambda: small_camera(), 0.8, 0.4, 16),
    "full": (lambda: seed_camera(), 2.0, 1.0, 4),
}


def _camera(size: str):
    cam = SIZES[size][0]()
    return replace(cam, main_lens=replace(cam.main_lens, distortion_k1=0.05))


def render_series(size: str, folder: Path, n_planes: int = 11):
    """Render (once) the white image and the card series; return targets, white, camera."""
    cam = _camera(size)
    _, spacing, diam, rays = SIZES[size]
    folder.mkdir(parents=True, exist_ok=True)
    wp = folder / "white.tif"
    if not wp.exists():
        t = time.perf_counter()
        img = render(cam, White(), noise=False, rays_per_pixel=rays).image
        write_tiff(wp, np.rint(img).astype(np.uint16))
        print(f"  rendered white in {time.perf_counter() - t:.1f} s", flush=True)
    targets = []
    for k, z in enumerate(np.linspace(-10, 10, n_planes)):
        p = folder / f"card_z{z:+06.2f}mm.tif"
        if not p.exists():
            t = time.perf_counter()
            r = render(cam, DotCard(float(z), spacing, diam), noise=True, rays_per_pixel=rays,
                       tilt_deg=(3.0, -2.0), seed=k)
            write_tiff(p, np.rint(r.image).astype(np.uint16))
            print(f"  rendered {p.name} in {time.perf_counter() - t:.1f} s", flush=True)
        targets.append(F.TargetImage(p, float(z)))
    return targets, read_image(wp), cam


def bench(size: str, folder: Path, methods: list[str]) -> dict[str, float]:
    targets, white, cam = render_series(size, folder)
    grid = ideal_grid(cam)
    res = cam.resolution()
    spacing = SIZES[size][1]
    h, w = cam.sensor.height_px, cam.sensor.width_px
    print(f"\n== {size}: {w} x {h} px ({w * h / 1e6:.1f} MP), {len(targets)} images, "
          f"dz {res.dz_mm:.3f} mm, dx {res.dx_mm:.3f} mm")
    totals = {}
    for method in methods:
        TIMES.clear()
        t0 = time.perf_counter()
        obs = F.measure_targets(targets, grid, spacing_mm=spacing, camera=cam, white=white,
                                vdw=(method == "vdw"))
        t1 = time.perf_counter()
        order, scores = (F.select_order(obs, method, camera=cam) if method == "dlfc"
                         else (3, {}))  # what calibrate(order="auto") does
        model = F.fit_model(obs, method, order=order, camera=cam)
        t2 = time.perf_counter()
        diag = F.diagnose(model, obs, method=method, order=order, camera=cam)
        t3 = time.perf_counter()
        total = t3 - t0
        totals[method] = total
        s = diag.summary
        stages = ", ".join(f"{k} {v:.1f}" for k, v in TIMES.items())
        sel = (" (auto: " + ", ".join(f"order {k} {v:.3f}" for k, v in scores.items()) + ")"
               if scores else "")
        print(f"-- {method} order {order}{sel}: total {total:.1f} s = measure {t1 - t0:.1f} "
              f"({stages}) + order selection and fit {t2 - t1:.2f} + held-out diagnostics "
              f"{t3 - t2:.1f}")
        print(f"   {s['n_dots']} dots, {s['n_observations']} observations, {s['n_views']} "
              f"views; fit residual {s['rms_residual_mm'] * 1e3:.2f} um")
        if "heldout_rms_z_mm" in s:
            x, y, z = (s[f"heldout_rms_{a}_mm"] for a in "xyz")
            print(f"   leave-one-plane-out RMS: x {x:.4f} y {y:.4f} z {z:.4f} mm = "
                  f"x {x / res.dx_mm:.3f} y {y / res.dx_mm:.3f} dx, z {z / res.dz_mm:.3f} dz")
    return totals


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--size", choices=["small", "full", "both"], default="small")
    ap.add_argument("--methods", nargs="+", default=list(F.METHOD_NAMES),
                    choices=list(F.METHOD_NAMES))
    ap.add_argument("--cache", type=Path,
                    default=Path(tempfile.gettempdir()) / "plenoptrack-bench-cal")
    args = ap.parse_args()
    limits = {"small": 30.0, "full": 180.0}
    sizes = ["small", "full"] if args.size == "both" else [args.size]
    summary = []
    for size in sizes:
        totals = bench(size, args.cache / size, args.methods)
        for m, t in totals.items():
            flag = "OK" if t <= limits[size] else "MISSED"
            summary.append(f"{size:5s} {m:8s} {t:7.1f} s  (target {limits[size]:.0f} s) {flag}")
    print("\n" + "\n".join(summary))


if __name__ == "__main__":
    main()
