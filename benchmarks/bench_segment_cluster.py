"""Benchmark: particle images per view (segment) and clustering (locate.cluster).

Prints seconds for
* ``find_particle_images`` on 97 synthetic views (dark discs + noise) of 470 x 310 px and
  of 939 x 624 px (the views of the 6600 x 4400 seed rig) with 500 particles, and on the
  views of a rendered 1.7 MP frame (small_camera, 40 backlit spheres);
* ``cluster_particle_images`` on exact thin-lens centroid tables (+2 um noise) of 40
  particles (1.7 MP field) and 500 particles (seed field, ~48,000 centroids), with the
  recovery (particles found once, purity); ``--compare`` also runs the 500-particle case
  as one global k-means (the seed's) and reports the agreement with the tiled result.

Run: ``python benchmarks/bench_segment_cluster.py [--compare]`` (about 1 min; the
comparison adds a global k-means of ~48,000 centroids).
Timings on a shared 2-core machine vary by 2-3x with the load of other processes.

Results: printed, and saved to ``benchmarks/results/segment_cluster.json`` by a
``--compare`` run (the complete one); a run without it saves
``segment_cluster_no-compare.json`` instead.
"""

from __future__ import annotations

import sys
import time

import numpy as np
import pandas as pd

from plenoptrack.camera import ThinLens
from plenoptrack.lightfield import Views, decode, perspective_views, view_offsets
from plenoptrack.locate.cluster import cluster_particle_images
from plenoptrack.locate.segment import find_particle_images
from plenoptrack.simulate import (
    SphereField,
    White,
    ideal_grid,
    random_spheres,
    render,
    seed_camera,
    small_camera,
)

TL = ThinLens(105.0, -0.5)
D = 105.0 / 4.0
ALPHAS = TL.alpha_from_z(np.linspace(-25, 25, 10))


def best_of(fn, n=3):
    out, best = None, np.inf
    for _ in range(n):
        t0 = time.perf_counter()
        out = fn()
        best = min(best, time.perf_counter() - t0)
    return out, best


def disc_views(shape, n_particles, seed=0):
    cam = seed_camera()
    g = ideal_grid(cam)
    offs = view_offsets(11).astype(float)
    rng = np.random.default_rng(seed)
    R, C = shape
    img = np.empty((len(offs), R, C), np.float32)
    rr, cc = np.mgrid[:R, :C]
    P = np.c_[rng.uniform(12, R - 12, n_particles), rng.uniform(12, C - 12, n_particles),
              rng.uniform(3, 5, n_particles), rng.uniform(-0.8, 0.8, n_particles)]
    for m in range(len(offs)):
        im = np.ones((R, C), np.float32)
        for r, c, rad, par in P:
            r, c = r + par * offs[m, 1], c + par * offs[m, 0]
            r0, r1, c0, c1 = int(r - rad - 2), int(r + rad + 3), int(c - rad - 2), int(c + rad + 3)
            d = np.hypot(rr[r0:r1, c0:c1] - r, cc[r0:r1, c0:c1] - c)
            im[r0:r1, c0:c1] *= np.clip(d - rad + 0.5, 0, 1)
        img[m] = im + rng.normal(0, 0.02, (R, C))
    return Views(images=img, offsets_px=offs, x0_px=0.0, y0_px=0.0, step_px=7.0, grid=g,
                 camera=cam)


def synthetic(n, half_width, seed=0, noise_mm=0.002):
    rng = np.random.default_rng(seed)
    x = rng.uniform(-half_width[0], half_width[0], n)
    y = rng.uniform(-half_width[1], half_width[1], n)
    z = rng.uniform(-25, 25, n)
    uv = -view_offsets(11) * small_camera().uv_per_pixel_mm
    nv = len(uv)
    pid = np.repeat(np.arange(n), nv)
    view = np.tile(np.arange(nv), n)
    s, t = TL.object_to_lightfield(x[pid], y[pid], z[pid], uv[view, 0], uv[view, 1])
    df = pd.DataFrame({"view": view, "u_mm": uv[view, 0], "v_mm": uv[view, 1],
                       "s_mm": s + rng.normal(0, noise_mm, len(s)),
                       "t_mm": t + rng.normal(0, noise_mm, len(t))})
    return df, pid


def recovery(labels, pid):
    ct = pd.crosstab(pid, labels[labels >= 0] if False else labels)
    ct = ct.drop(columns=-1, errors="ignore")
    major = ct.values.max(axis=1)
    once = np.mean((ct.values > 0.5 * ct.values.sum(axis=1, keepdims=True)).sum(axis=1) == 1)
    purity = ct.values.max(axis=0).sum() / max(ct.values.sum(), 1)
    return once, purity, major


def main() -> None:
    fig: dict = {"segment": [], "cluster": [], "compare": None}
    print("== find_particle_images")
    for shape in ((310, 470), (624, 939)):
        v = disc_views(shape, 500)
        find_particle_images(v)  # compile / warm
        df, dt = best_of(lambda v=v: find_particle_images(v))
        print(f"97 views {shape[1]}x{shape[0]} px, 500 particles: {dt:.3f} s, "
              f"{len(df)} images ({len(df) / 97:.0f} per view)")
        fig["segment"].append({"input": "synthetic discs, 500 particles", "width_px": shape[1],
                               "height_px": shape[0], "decode_views_s": None,
                               "segment_s": dt, "images": len(df)})
    cam = small_camera()
    g = ideal_grid(cam)
    white = render(cam, White(), noise=False, rays_per_pixel=4).image
    tab = random_spheres(40, ((-8, 8), (-5, 5), (-20, 20)), seed=1)
    raw = render(cam, SphereField(tab), rays_per_pixel=4, seed=1).image
    views, dt_v = best_of(lambda: perspective_views(decode(raw, g, white=white)), 2)
    df, dt = best_of(lambda: find_particle_images(views))
    print(f"1.7 MP frame (1600x1064), 40 spheres: decode+views {dt_v:.3f} s, segment "
          f"{dt:.3f} s ({views.images.shape[2]}x{views.images.shape[1]} px views), "
          f"{len(df)} images")
    fig["segment"].append({"input": "1.7 MP frame (1600 x 1064), 40 spheres",
                           "width_px": views.images.shape[2], "height_px": views.images.shape[1],
                           "decode_views_s": dt_v, "segment_s": dt, "images": len(df)})
    print("== cluster_particle_images (exact projections + 2 um noise, 97 views)")
    for n, hw in ((40, (8.8, 5.8)), (500, (36.0, 24.0))):
        tab, pid = synthetic(n, hw)
        res, dt = best_of(lambda tab=tab: cluster_particle_images(tab, alphas=ALPHAS,
                                                                  aperture_mm=D), 2)
        once, purity, _ = recovery(res.labels, pid)
        print(f"{n} particles, {len(tab)} centroids: {dt:.3f} s, {res.n_particles} particles, "
              f"found once {once:.3f}, purity {purity:.4f}, unassigned {res.n_unassigned}, "
              f"k-means runs {res.n_kmeans}")
        fig["cluster"].append({"particles": n, "centroids": len(tab), "seconds": dt,
                               "particles_found": res.n_particles, "found_once": once,
                               "purity": purity, "unassigned": res.n_unassigned,
                               "kmeans_runs": res.n_kmeans})
        if n == 500 and "--compare" in sys.argv:
            t0 = time.perf_counter()
            glob = cluster_particle_images(tab, alphas=ALPHAS, aperture_mm=D,
                                           tile_particles=10 ** 9)
            dt_g = time.perf_counter() - t0
            once_g, purity_g, _ = recovery(glob.labels, pid)
            same = pd.crosstab(res.labels, glob.labels).drop(index=-1, columns=-1,
                                                            errors="ignore")
            agree = same.values.max(axis=1).sum() / max(same.values.sum(), 1)
            print(f"  global k-means (seed): {dt_g:.2f} s, {glob.n_particles} particles, "
                  f"found once {once_g:.3f}, purity {purity_g:.4f}; image-label agreement "
                  f"with the tiled run {agree:.4f}")
            fig["compare"] = {"seconds": dt_g, "particles_found": glob.n_particles,
                              "found_once": once_g, "purity": purity_g, "agreement": agree}
    _save(fig)


def _save(fig: dict) -> None:
    """Save the printed figures as ``benchmarks/results/segment_cluster[_no-compare].json``."""
    from pathlib import Path

    sys.path.insert(0, str(Path(__file__).resolve().parent))
    from _results import rnd, save, sig, table

    seg = [[r["input"], r["width_px"], r["height_px"], rnd(r["decode_views_s"]),
            rnd(r["segment_s"]), r["images"]] for r in fig["segment"]]
    clu = [[r["particles"], r["centroids"], rnd(r["seconds"]), r["particles_found"],
            sig(r["found_once"], 4), sig(r["purity"], 4), r["unassigned"], r["kmeans_runs"]]
           for r in fig["cluster"]]
    tables = [table("find_particle_images on 97 views (best of 3; decode + views best of 2)",
                    ["input", "view_width_px", "view_height_px", "decode_views_s",
                     "segment_s", "images"], seg),
              table("cluster_particle_images on exact thin-lens centroids + 2 um noise, 97 "
                    "views (best of 2)", ["particles", "centroids", "seconds",
                                          "particles_found", "found_once", "purity",
                                          "unassigned", "kmeans_runs"], clu)]
    c = fig["compare"]
    if c is not None:
        tiled = fig["cluster"][-1]
        tables.append(table("500 particles: tiled k-means against one global k-means (the "
                            "seed's; one call)",
                            ["method", "seconds", "particles_found", "found_once", "purity",
                             "label_agreement"],
                            [["tiled", rnd(tiled["seconds"]), tiled["particles_found"],
                              sig(tiled["found_once"], 4), sig(tiled["purity"], 4), ""],
                             ["global", rnd(c["seconds"], 2), c["particles_found"],
                              sig(c["found_once"], 4), sig(c["purity"], 4),
                              sig(c["agreement"], 4)]]))
    out = save("segment_cluster", variant=None if c is not None else "no-compare",
               title="Particle images per view and their clustering",
               script="benchmarks/bench_segment_cluster.py", tables=tables,
               notes=["synthetic views: dark discs of radius 3-5 px with parallax -0.8 .. 0.8 "
                      "px per view offset and noise sigma 0.02, seed 0; frame: small_camera, "
                      "40 backlit spheres (seed 1), 4 rays per pixel, decoded with its white",
                      "clustering: alphas of z -25 .. 25 mm (10 planes), aperture 26.25 mm; "
                      "found once = share of particles of which one cluster holds more than "
                      "half the images; purity = share of the assigned images that belong to "
                      "their cluster's majority particle"],
               data=fig)
    print(f"-> {out}")


if __name__ == "__main__":
    main()
