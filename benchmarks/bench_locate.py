"""Benchmark of depth from perspective (``plenoptrack locate``, issue 4 items 9-10).

Part 1 (accuracy and speed, 1.7 MP): ``small_camera()`` (1600 x 1064 px, seed optics) with
radial distortion k1 = 0.05 and tilt (3, -2) deg, calibrated as a user would (white image
-> grid, 11 dot cards over z = -10 .. 10 mm -> DLFC; cached under
``/tmp/plenoptrack_bench_locate``). Backlit spheres 0.5-1 mm, |z| <= 8 mm, rendered at 16
rays per pixel with the rig's pose, several seeds, two densities (~40 in the full field, as
the issue, and a sparser one). For both centroid modes it prints yield, ghosts, mean z error,
sigma z, in-plane sigma (mm and as fractions of dz, dx from seed Eqs. 10-13), diameter MAE
(mm and / dx) and seconds per frame of ``locate`` only (not rendering), per stage.

Part 2 (29 MP): ``seed_camera()`` (6600 x 4400 px) with the same distortion and tilt and its
own DLFC; 40 spheres (accuracy, 2 frames at 16 rays per pixel) and 500 spheres (speed, one
frame at 4 rays per pixel). The background is decoded once for the sequence
(:func:`decode_white`, not timed); the time is per frame: decoding + location. The rig is
calibrated once (many minutes) and cached under ``/tmp/plenoptrack_bench_locate/rig6600``.

Freed memory is kept for the next frame, as the command-line tool does
(:func:`plenoptrack.runtime.retain_freed_memory`).

Usage::

    python benchmarks/bench_locate.py [--seeds 1 2 3] [--skip-large]

Run time (2 cores): part 1 about 3 min, part 2 about 3 min, once the rigs are cached; the
first run calibrates them (a few minutes for 1.7 MP, many for 29 MP).

Results: printed, and saved to ``benchmarks/results/locate.json`` by the complete run (both
parts, seeds 1 2 3); ``--skip-large`` adds ``_skip-large`` and other seeds ``_seedsA-B``
to the name (e.g. ``locate_skip-large_seeds1.json``).
"""

from __future__ import annotations

import argparse
import os
import time
from dataclasses import replace
from pathlib import Path

import numpy as np
import pandas as pd

from plenoptrack.calibration.file import CalibrationFile
from plenoptrack.camera import Camera
from plenoptrack.evaluate import (
    clean_views,
    score_particles,
    simulated_calibration,
    visible_views,
)
from plenoptrack.io import read_image, write_tiff
from plenoptrack.lightfield import decode, perspective_views
from plenoptrack.lightfield.decode import decode_white
from plenoptrack.locate import LocateParams, locate
from plenoptrack.mla.grid import MicrolensGrid
from plenoptrack.runtime import retain_freed_memory
from plenoptrack.simulate import (
    SphereField,
    random_spheres,
    render,
    seed_camera,
    small_camera,
)

CACHE = Path(os.environ.get("PLENOPTRACK_BENCH_CACHE", "/tmp/plenoptrack_bench_locate"))
TILT = (3.0, -2.0)
MAG = -0.5  # nominal magnification of the benchmark rigs
#: The stage times of :class:`~plenoptrack.locate.LocateInfo` the locate benchmarks print.
STAGES = ("t_segment_s", "t_cluster_s", "t_triangulate_s", "t_add_s", "t_deblend_s",
          "t_pairs_s", "t_shape_s")


def field_mm(cam: Camera) -> tuple[float, float]:
    """Object-space width and height of the sensor's field, mm."""
    mag = abs(cam.main_lens.magnification)
    return (cam.sensor.width_px * cam.sensor.pixel_pitch_mm / mag,
            cam.sensor.height_px * cam.sensor.pixel_pitch_mm / mag)


def _cached_rig(name: str, cam: Camera, rays: int, *,
                z_range_mm: tuple[float, float] = (-10.0, 10.0),
                tilt_deg: tuple[float, float] = TILT, planes: int = 11
                ) -> tuple[MicrolensGrid, CalibrationFile, np.ndarray]:
    """A distorted, tilted rig's grid, DLFC (``planes`` cards over ``z_range_mm``) and
    white image (calibrated once, cached under ``CACHE / name``)."""
    d = CACHE / name
    if not (d / "cal.json").exists():
        t = time.perf_counter()
        rig = simulated_calibration(cam, tilt_deg=tilt_deg, z_range_mm=z_range_mm,
                                    planes=planes, rays_per_pixel=rays)
        d.mkdir(parents=True, exist_ok=True)
        rig.grid.save(d / "mla.json")
        write_tiff(d / "white.tif", rig.white)
        rig.calibration.save(d / "cal.json")  # written last: marks the cache complete
        print(f"calibrated the {name} rig in {time.perf_counter() - t:.1f} s -> {d}")
    grid = MicrolensGrid.load(d / "mla.json")
    return grid, CalibrationFile.load(d / "cal.json", grid), read_image(d / "white.tif")


def _distorted(cam: Camera) -> Camera:
    return replace(cam, main_lens=replace(cam.main_lens, distortion_k1=0.05))


def rig_1600() -> tuple[Camera, MicrolensGrid, CalibrationFile, np.ndarray]:
    """The 1.7 MP distorted, tilted rig with its DLFC (calibrated once, then cached)."""
    cam = _distorted(small_camera())
    return (cam, *_cached_rig("rig1600", cam, 16))


def _fmt(v: float, d: int = 4) -> str:
    return "nan" if not np.isfinite(v) else f"{v:.{d}f}"


def part1(seeds: list[int]) -> dict:
    cam, grid, cal, white = rig_1600()
    res = cam.resolution()
    dz, dx = res.dz_mm, res.dx_mm
    w, h = field_mm(cam)
    print(f"\n== 1.7 MP rig {cam.sensor.width_px}x{cam.sensor.height_px}, k1 0.05, tilt "
          f"{TILT}, DLFC z -10..10 mm (11 cards); dz {dz:.3f} mm, dx {dx:.4f} mm ==")
    # warm-up (numba cache load / compilation is not counted in the per-frame times)
    warm = random_spheres(5, ((-2.0, 2.0), (-2.0, 2.0), (-4.0, 4.0)), (0.5, 1.0), seed=0)
    wimg = render(cam, SphereField(warm), rays_per_pixel=4, seed=0, tilt_deg=TILT).image
    for cen in ("weighted", "binary"):
        locate(wimg, grid, cal, background=white, params=LocateParams(centroid=cen))
    densities = [("issue: 40 in the full field", 40, 0.5), ("sparse: 20 in 80 % of it", 20, 0.4)]
    fig = {"width_px": cam.sensor.width_px, "height_px": cam.sensor.height_px, "dz_mm": dz,
           "dx_mm": dx, "seeds": seeds, "cases": []}
    for label, n, frac in densities:
        vol = ((-frac * w, frac * w), (-frac * h, frac * h), (-8.0, 8.0))
        rows = {"weighted": [], "binary": []}
        for seed in seeds:
            truth = random_spheres(n, vol, (0.5, 1.0), seed=seed)
            img = render(cam, SphereField(truth), rays_per_pixel=16, seed=100 + seed,
                         tilt_deg=TILT).image
            views = perspective_views(decode(img, grid, white=white))
            uv = views.uv_mm
            # in the field: >= min_views views that hold the whole image (spheres at the
            # field's edge are cut by it in most views)
            in_field = visible_views(truth, cal.model, views, magnification=MAG) >= 10
            # ... and of those, the ones with >= min_views views where their image
            # touches no other sphere's image
            resolvable = in_field & (clean_views(truth, cal.model, uv, magnification=MAG,
                                                 margin_mm=0.02) >= 10)
            for cen in rows:
                t = time.perf_counter()
                r = locate(img, grid, cal, background=white, params=LocateParams(centroid=cen))
                el = time.perf_counter() - t
                s = score_particles(r.particles, truth)
                s_res = score_particles(r.particles, truth[resolvable].reset_index(drop=True))
                s_in = score_particles(r.particles, truth[in_field].reset_index(drop=True))
                e = s.errors["dz_mm"].to_numpy()
                mad = 1.4826 * np.median(np.abs(e - np.median(e))) if len(e) else np.nan
                e_res = s_res.errors
                mad_res = (1.4826 * np.median(np.abs(e_res.dz_mm - e_res.dz_mm.median()))
                           if len(e_res) else np.nan)
                res_stats = {f"res_{k}": v for k, v in s_res.summary.items()}
                rows[cen].append({**s.summary, **res_stats, "res_robust_sigma_z_mm": mad_res,
                                  "n_true": s.n_true, "n_found": s.n_found,
                                  "yield_resolvable": s_res.yield_,
                                  "yield_in_field": s_in.yield_,
                                  "n_in_field": int(in_field.sum()),
                                  "n_resolvable": int(resolvable.sum()),
                                  "n_matched": s.n_matched, "robust_sigma_z_mm": mad,
                                  "n_dz_outliers": int((np.abs(e) > 0.3).sum()),
                                  "t_s": el, **{k: getattr(r.info, k) for k in STAGES},
                                  "sigma_xy_mm": float(np.hypot(s.summary["sigma_x_mm"],
                                                                s.summary["sigma_y_mm"])
                                                       / np.sqrt(2))})
        print(f"\n-- density {label}, seeds {seeds} --")
        for cen, rr in rows.items():
            df = pd.DataFrame(rr)
            m = df.mean(numeric_only=True)
            per = ", ".join(f"{v:.2f}" for v in df["yield"])
            print(f"[{cen}{' (default)' if cen == 'weighted' else ' (seed)'}] "
                  f"yield {m['yield']:.3f} (per frame {per}), ghosts {m['ghosts']:.3f}")
            print(f"    yield over the {m['n_in_field']:.1f} of {m['n_true']:.0f} spheres in the "
                  f"field (>= 10 views hold the whole image): {m['yield_in_field']:.3f} (per "
                  f"frame {', '.join(f'{v:.2f}' for v in df['yield_in_field'])}); over the "
                  f"{m['n_resolvable']:.1f} of those with >= 10 clean views (touching no "
                  f"other image): {m['yield_resolvable']:.3f}")
            print(f"    robust sigma z (1.4826 MAD) {m['robust_sigma_z_mm']:.4f} mm = "
                  f"{m['robust_sigma_z_mm'] / dz:.4f} dz; |dz| > 0.3 mm: "
                  f"{int(df['n_dz_outliers'].sum())} of {int(df['n_matched'].sum())} matched")
            print(f"    mean z error {_fmt(m['mean_dz_mm'])} mm = {m['mean_dz_mm'] / dz:+.4f} dz"
                  f" (target |.| <= 0.02);  sigma z {_fmt(m['sigma_z_mm'])} mm = "
                  f"{m['sigma_z_mm'] / dz:.4f} dz (target <= 0.05)")
            print(f"    in-plane sigma x {_fmt(m['sigma_x_mm'])} y {_fmt(m['sigma_y_mm'])} mm ="
                  f" {m['sigma_x_mm'] / dx:.3f} / {m['sigma_y_mm'] / dx:.3f} dx (target <= 0.1);"
                  f"  diameter MAE {_fmt(m['mae_diameter_mm'])} mm = "
                  f"{m['mae_diameter_mm'] / dx:.3f} dx (target <= 0.5)")
            print(f"    over the resolvable spheres: mean z error {m['res_mean_dz_mm']:+.4f} mm "
                  f"= {m['res_mean_dz_mm'] / dz:+.4f} dz; sigma z {m['res_sigma_z_mm']:.4f} mm = "
                  f"{m['res_sigma_z_mm'] / dz:.4f} dz (robust {m['res_robust_sigma_z_mm'] / dz:.4f}"
                  f" dz); in-plane sigma {m['res_sigma_x_mm'] / dx:.3f} / "
                  f"{m['res_sigma_y_mm'] / dx:.3f} dx; diameter MAE "
                  f"{m['res_mae_diameter_mm'] / dx:.3f} dx")
            stages = ", ".join(f"{k[2:-2]} {m[k]:.3f}" for k in STAGES)
            print(f"    locate {m['t_s']:.2f} s/frame (max {df['t_s'].max():.2f}; target <= 1 s)"
                  f"  [{stages}]")
            fig["cases"].append({"density": label, "n": n, "centroid": cen,
                                 "mean": m.to_dict(), "max_t_s": df["t_s"].max(),
                                 "frames": rr})
    return fig


def part2(seeds: list[int]) -> dict:
    """The seed's sensor: 6600 x 4400, distortion + tilt, DLFC (cards at 4 rays/pixel)."""
    cam = _distorted(seed_camera())
    grid, cal, white = _cached_rig("rig6600", cam, 4)
    res = cam.resolution()
    dz, dx = res.dz_mm, res.dx_mm
    w, h = field_mm(cam)
    print(f"\n== 29 MP rig {cam.sensor.width_px}x{cam.sensor.height_px}, k1 0.05, tilt {TILT}, "
          f"DLFC ({cal.method} order {cal.order}) ==")
    # one background for the sequence, decoded once (not timed; the same result as
    # passing the raw white image, which costs 0.1-0.4 s more per frame)
    bg = decode_white(white, grid, samples1d=LocateParams().samples1d)
    fig = {"width_px": cam.sensor.width_px, "height_px": cam.sensor.height_px, "dz_mm": dz,
           "dx_mm": dx, "method": cal.method, "order": cal.order, "frames": []}
    for n, rays in ((40, 16), (500, 4)):
        for seed in (seeds[:2] if n == 40 else seeds[:1]):
            truth = random_spheres(n, ((-0.45 * w, 0.45 * w), (-0.45 * h, 0.45 * h),
                                       (-8.0, 8.0)), (0.5, 1.0), seed=seed)
            img = render(cam, SphereField(truth), rays_per_pixel=rays, seed=200 + seed,
                         tilt_deg=TILT).image
            for cen in ("weighted", "binary"):
                t = time.perf_counter()
                r = locate(img, grid, cal, background=bg, params=LocateParams(centroid=cen))
                el = time.perf_counter() - t
                s = score_particles(r.particles, truth)
                m = s.summary
                e = s.errors["dz_mm"].to_numpy()
                mad = 1.4826 * np.median(np.abs(e - np.median(e))) if len(e) else np.nan
                stages = ", ".join(f"{k[2:-2]} {getattr(r.info, k):.2f}" for k in STAGES)
                print(f"[{n} spheres, {rays} rays/px, seed {seed}, {cen}] yield {s.yield_:.3f}, "
                      f"ghosts {s.ghosts:.3f}, mean z {m['mean_dz_mm'] / dz:+.4f} dz, sigma z "
                      f"{m['sigma_z_mm'] / dz:.4f} dz (robust {mad / dz:.4f}), in-plane "
                      f"{m['sigma_x_mm'] / dx:.3f} / {m['sigma_y_mm'] / dx:.3f} dx, diameter "
                      f"MAE {m['mae_diameter_mm'] / dx:.3f} dx")
                print(f"    locate {el:.2f} s/frame (target <= {'5' if n == 500 else '-'} s)"
                      f"  [{stages}]")
                fig["frames"].append({"n": n, "rays_per_pixel": rays, "seed": seed,
                                      "centroid": cen, "yield": s.yield_, "ghosts": s.ghosts,
                                      **m, "robust_sigma_z_mm": mad, "t_s": el,
                                      **{k: getattr(r.info, k) for k in STAGES}})
    return fig


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--seeds", type=int, nargs="+", default=[1, 2, 3])
    ap.add_argument("--skip-large", action="store_true", help="skip the 29 MP timing")
    a = ap.parse_args()
    retain_freed_memory()
    fig1 = part1(a.seeds)
    fig2 = None if a.skip_large else part2(a.seeds)
    _save(fig1, fig2, a.seeds)


def _save(fig1: dict, fig2: dict | None, seeds: list[int]) -> None:
    """Save the printed figures as ``benchmarks/results/locate[_skip-large][_seeds].json``."""
    import sys

    sys.path.insert(0, str(Path(__file__).resolve().parent))
    from _results import rnd, save, sig, table, variant

    stage_cols = [k[2:] for k in STAGES]  # "segment_s", ...
    dz, dx = fig1["dz_mm"], fig1["dx_mm"]
    acc, res, times = [], [], []
    for c in fig1["cases"]:
        m = c["mean"]
        key = [c["density"], c["centroid"]]
        acc.append(key + [len(c["frames"]), sig(m["yield"]), sig(m["yield_in_field"]),
                          sig(m["yield_resolvable"]), sig(m["ghosts"]),
                          sig(m["mean_dz_mm"] / dz, 2), sig(m["sigma_z_mm"] / dz),
                          sig(m["robust_sigma_z_mm"] / dz), sig(m["sigma_x_mm"] / dx),
                          sig(m["sigma_y_mm"] / dx), sig(m["mae_diameter_mm"] / dx),
                          int(sum(f["n_dz_outliers"] for f in c["frames"])),
                          int(sum(f["n_matched"] for f in c["frames"]))])
        res.append(key + [sig(m["n_resolvable"]), sig(m["res_mean_dz_mm"] / dz, 2),
                          sig(m["res_sigma_z_mm"] / dz), sig(m["res_robust_sigma_z_mm"] / dz),
                          sig(m["res_sigma_x_mm"] / dx), sig(m["res_sigma_y_mm"] / dx),
                          sig(m["res_mae_diameter_mm"] / dx)])
        times.append(key + [rnd(m["t_s"], 2), rnd(c["max_t_s"], 2)]
                     + [rnd(m[k]) for k in STAGES])
    w, h = fig1["width_px"], fig1["height_px"]
    tables = [
        table(f"{w} x {h} rig: accuracy, mean over the frames (seeds "
              f"{', '.join(map(str, seeds))})",
              ["density", "centroid", "frames", "yield", "yield_in_field", "yield_resolvable",
               "ghosts", "mean_z_dz", "sigma_z_dz", "robust_sigma_z_dz", "sigma_x_dx",
               "sigma_y_dx", "diameter_mae_dx", "dz_outliers", "matched"], acc),
        table(f"{w} x {h} rig: accuracy over the resolvable spheres",
              ["density", "centroid", "resolvable", "mean_z_dz", "sigma_z_dz",
               "robust_sigma_z_dz", "sigma_x_dx", "sigma_y_dx", "diameter_mae_dx"], res),
        table(f"{w} x {h} rig: locate seconds per frame (mean, max) and per stage (mean)",
              ["density", "centroid", "seconds", "max_seconds", *stage_cols], times)]
    notes = [f"{w} x {h} rig: small_camera, k1 0.05, tilt {TILT} deg, DLFC from 11 cards "
             f"z -10 .. 10 mm; dz {dz:.3f} mm, dx {dx:.4f} mm; backlit spheres 0.5-1 mm, "
             "|z| <= 8 mm, 16 rays per pixel, frames seeded 100 + seed; the background is "
             "the raw white image",
             "in the field: >= 10 views hold the whole image; resolvable: in the field and "
             ">= 10 views where the image touches no other sphere's; robust sigma = "
             "1.4826 MAD; dz_outliers: matched spheres with |dz| > 0.3 mm (all frames)"]
    if fig2 is not None:
        dz2, dx2 = fig2["dz_mm"], fig2["dx_mm"]
        w2, h2 = fig2["width_px"], fig2["height_px"]
        key2 = [[f["n"], f["rays_per_pixel"], f["seed"], f["centroid"]] for f in fig2["frames"]]
        tables += [
            table(f"{w2} x {h2} rig: accuracy per frame",
                  ["spheres", "rays_per_pixel", "seed", "centroid", "yield", "ghosts",
                   "mean_z_dz", "sigma_z_dz", "robust_sigma_z_dz", "sigma_x_dx", "sigma_y_dx",
                   "diameter_mae_dx"],
                  [k + [sig(f["yield"]), sig(f["ghosts"]), sig(f["mean_dz_mm"] / dz2, 2),
                        sig(f["sigma_z_mm"] / dz2), sig(f["robust_sigma_z_mm"] / dz2),
                        sig(f["sigma_x_mm"] / dx2), sig(f["sigma_y_mm"] / dx2),
                        sig(f["mae_diameter_mm"] / dx2)] for k, f in zip(key2, fig2["frames"],
                                                                          strict=True)]),
            table(f"{w2} x {h2} rig: seconds per frame (decoding + location) and per stage",
                  ["spheres", "rays_per_pixel", "seed", "centroid", "seconds", *stage_cols],
                  [k + [rnd(f["t_s"], 2)] + [rnd(f[s], 2) for s in STAGES]
                   for k, f in zip(key2, fig2["frames"], strict=True)])]
        notes.append(f"{w2} x {h2} rig: seed_camera, same distortion and tilt, "
                     f"{fig2['method']} order {fig2['order']}; dz {dz2:.3f} mm, dx "
                     f"{dx2:.4f} mm; spheres over 90 % of the field, frames seeded 200 + seed; "
                     "the background decoded once (decode_white, not timed)")
    notes.append("freed memory kept for the next frame (retain_freed_memory), as the CLI")
    out = save("locate",
               variant=variant(None if fig2 is not None else "skip-large",
                               None if list(seeds) == [1, 2, 3]
                               else "seeds" + "-".join(map(str, seeds))),
               title="Depth from perspective: particle location on simulated rigs",
               script="benchmarks/bench_locate.py", tables=tables, notes=notes,
               data={"part1": fig1, "part2": fig2})
    print(f"-> {out}")


if __name__ == "__main__":
    main()
