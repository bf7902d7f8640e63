"""Benchmark: microlens-grid calibration of a full-size (6600 x 4400 px) hexagonal white image.

Renders the seed rig's white image with the simulator (hexagonal 77 um array, 14.03 px
micro-image pitch, rotated 0.3 deg, offset, photon + read noise, 16 bit), then prints the
calibration time, memory and the RMS error of the model centres against the simulator's
ground truth (``micro_image_centres``).

Run: ``python benchmarks/bench_mla.py [--rays N]`` (under a minute; ``--rays 1``: ~15 s).

Results: printed, and saved to ``benchmarks/results/mla.json``; a run with other than the
default 4 rays per pixel saves ``mla_raysN.json`` instead.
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
    _save(args.rays, img, t_render, t_cal, peak, rss, grid, inside, found, err, meas)


def _save(rays, img, t_render, t_cal, peak, rss, grid, inside, found, err, meas) -> None:
    """Save the printed figures as ``benchmarks/results/mla[_raysN].json``."""
    import sys
    from pathlib import Path

    sys.path.insert(0, str(Path(__file__).resolve().parent))
    from _results import rnd, save, sig, table, variant

    h, w = img.shape
    model_rms = float(np.sqrt(np.mean(np.sum(err**2, 1))))
    model_max = float(np.max(np.hypot(err[:, 0], err[:, 1])))
    meas_rms = float(np.sqrt(np.nanmean(np.sum(meas**2, 1))))
    speed = [[rnd(t_cal, 2), round(peak / 2**20), round(img.nbytes / 2**20), round(rss)]]
    acc = [[grid.n_lenses, len(inside), len(inside - found), len(found - inside),
            sig(model_rms), sig(model_max), sig(meas_rms),
            sig(grid.meta["residual_rms_px"])]]
    out = save("mla", variant=variant(f"rays{rays}" if rays != 4 else None),
               title=f"Microlens-grid calibration of a {w} x {h} hexagonal white image",
               script="benchmarks/bench_mla.py",
               tables=[table("Calibration time (warm numba cache) and memory",
                             ["seconds", "peak_numpy_mib", "image_mib", "max_rss_mib"], speed),
                       table("Lenses and centres against the simulator's ground truth",
                             ["lenses", "truth_inside", "missing", "false", "model_rms_px",
                              "model_max_px", "measured_rms_px", "fit_residual_rms_px"], acc)],
               notes=[f"white image rendered by the simulator: seed rig, {w} x {h} px, "
                      f"{rays} rays per pixel, MLA rotated 0.3 deg and offset (0.0123, "
                      "-0.0071) mm, photon + read noise, seed 1",
                      f"fitted pitch {grid.pitch_px:.5f} px, rotation "
                      f"{grid.rotation_deg:.5f} deg"],
               data={"rays_per_pixel": rays, "render_s": t_render, "calibrate_s": t_cal,
                     "peak_numpy_bytes": peak, "max_rss_mib": rss,
                     "image_bytes": img.nbytes, "n_lenses": grid.n_lenses,
                     "n_truth_inside": len(inside), "n_missing": len(inside - found),
                     "n_false": len(found - inside), "pitch_px": grid.pitch_px,
                     "rotation_deg": grid.rotation_deg, "model_rms_px": model_rms,
                     "model_max_px": model_max, "measured_rms_px": meas_rms,
                     "fit_residual_rms_px": grid.meta["residual_rms_px"]})
    print(f"-> {out}")


if __name__ == "__main__":
    main()
