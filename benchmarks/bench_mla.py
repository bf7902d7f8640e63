"""Benchmark: microlens-grid calibration of a full-size (6600 x 4400 px) hexagonal white image.

Renders the seed rig's white image with the simulator (hexagonal 77 um array, 14.03 px
micro-image pitch, rotated 0.3 deg, offset, photon + read noise, 16 bit), then prints the
calibration time, memory and the RMS error of the model centres against the simulator's
ground truth (``micro_image_centres``).

Run: ``python benchmarks/bench_mla.py [--rays N]``.
"""

from __future__ import annotations

import argparse
import resource
import time
import tracemalloc
from dataclasses import replace

import numpy as np
from scipy.spatial import cKDTree

from plenoptrack.mla import calibrate_white
from plenoptrack.simulate.presets import seed_camera
from plenoptrack.simulate.render import render
from plenoptrack.simulate.scenes import White


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--rays", type=int, default=4, help="rays per pixel of the render")
    args = ap.parse_args()
    cam = seed_camera()
    cam = replace(cam, microlens_array=replace(cam.microlens_array, rotation_deg=0.3,
                                               offset_x_mm=0.0123, offset_y_mm=-0.0071))
    t0 = time.perf_counter()
    sim = render(cam, White(), rays_per_pixel=args.rays, seed=1)
    t_render = time.perf_counter() - t0
    img = sim.image
    truth = sim.truth["micro_images"]
    h, w = img.shape
    print(f"white image: simulator render, {w}x{h} px, {args.rays} rays/px, "
          f"{cam.microlens_array.layout}, rotation 0.3 deg ({t_render:.1f} s to render)")

    calibrate_white(img[:600, :600])  # load / compile the numba kernels first
    t0 = time.perf_counter()
    grid = calibrate_white(img)
    t_cal = time.perf_counter() - t0

    tracemalloc.start()
    calibrate_white(img)
    _, peak = tracemalloc.get_traced_memory()
    tracemalloc.stop()
    rss = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024

    t = truth[["x_px", "y_px"]].to_numpy()
    d, k = cKDTree(t).query(grid.centres_px)
    err = grid.centres_px - t[k]
    inside = set(np.flatnonzero(truth["inside"].to_numpy()))
    found = set(k.tolist())
    meas = grid.measured_px - t[k]
    print(f"calibration time        {t_cal:.2f} s (warm numba cache)")
    print(f"peak memory (numpy/py)  {peak / 2**20:.0f} MiB during calibration "
          f"(image itself {img.nbytes / 2**20:.0f} MiB); process max RSS {rss:.0f} MiB")
    print(f"lenses                  {grid.n_lenses} (ground truth inside: {len(inside)}; "
          f"missing {len(inside - found)}, false {len(found - inside)})")
    print(f"pitch / rotation        {grid.pitch_px:.5f} px / {grid.rotation_deg:.5f} deg")
    print(f"model centre RMS error  {np.sqrt(np.mean(np.sum(err**2, 1))):.5f} px "
          f"(max {np.max(np.hypot(err[:, 0], err[:, 1])):.5f} px)")
    print(f"measured centre RMS     {np.sqrt(np.nanmean(np.sum(meas**2, 1))):.4f} px "
          f"(fit residual RMS {grid.meta['residual_rms_px']:.4f} px)")


if __name__ == "__main__":
    main()
