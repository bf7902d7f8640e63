"""Benchmark: in-plane size and shape (``plenoptrack.locate.shape``) on simulated spheres.

Two cases, both rendered by the simulator with ground truth and measured with the
identity-pose thin-lens model, the TRUE positions and, for each particle, the views in which
no other sphere overlaps it (what the locator's ``used`` gives):

* 40 backlit spheres 0.5-1 mm on the 1600 x 1064 ``small_camera`` (1.7 MP);
* 500 spheres on the 6600 x 4400 ``seed_camera`` (target: well under 1 s on 2 cores).

Prints seconds (patch refocusing and segmentation separately, best of 3, warm numba
cache) and the diameter error (mean, mean absolute) of both area estimators, overall and
in depth bins. Run: ``python benchmarks/bench_shape.py [--quick]`` (quick: 40 only, about
20 s; both cases about 2 min).

Results: printed, and saved to ``benchmarks/results/shape.json``; a ``--quick`` run saves
``shape_quick.json`` instead.
"""

from __future__ import annotations

import argparse
import time

import numpy as np
import pandas as pd

from plenoptrack.calibration.models.thinlens import ThinLensModel
from plenoptrack.camera import ThinLens
from plenoptrack.lightfield import decode, perspective_views
from plenoptrack.locate import shape
from plenoptrack.simulate import (
    SphereField,
    White,
    ideal_grid,
    random_spheres,
    render,
    seed_camera,
    small_camera,
)

VOLUME = np.array([[-10.0, 10.0], [-10.0, 10.0], [-20.0, 20.0]])


def unoccluded(model, views, xyz, dia, margin_mm):
    """(P, V) views in which no other particle's disc comes within ``margin_mm`` (mm on the
    microlens plane) of the particle's disc."""
    p, v = len(xyz), views.n_views
    st = model.project(np.repeat(xyz, v, 0), np.tile(views.uv_mm, (p, 1))).reshape(p, v, 2)
    mag = shape.local_magnification(model, xyz)
    r = 0.5 * dia * mag
    used = np.ones((p, v), bool)
    for i in range(p):
        d = np.linalg.norm(st - st[i], axis=-1)  # (P, V)
        d[i] = np.inf
        used[i] = ~(d < (r[i] + r[:, None] + margin_mm)).any(axis=0)
    return used


def best(f, n=3):
    ts, out = [], None
    for _ in range(n):
        t = time.perf_counter()
        out = f()
        ts.append(time.perf_counter() - t)
    return min(ts), out


def case(cam, n, box, seed):
    t0 = time.perf_counter()
    g = ideal_grid(cam)
    white = render(cam, White(), noise=False, rays_per_pixel=16).image
    sph = random_spheres(n, box, (0.5, 1.0), seed=seed, min_separation=0.2)
    raw = render(cam, SphereField(sph, backlit=True), rays_per_pixel=16, noise=True,
                 seed=seed).image
    views = perspective_views(decode(raw, g, white=white))
    t_sim = time.perf_counter() - t0
    model = ThinLensModel(ThinLens(105.0, -0.5), np.zeros(3), np.zeros(3), VOLUME)
    dx = cam.resolution().dx_mm
    xyz = sph[["x_mm", "y_mm", "z_mm"]].to_numpy()
    dia = sph["diameter_mm"].to_numpy()
    used = unoccluded(model, views, xyz, dia, 0.5 * views.step_mm)
    size = 0.6 * dia + 2 * dx
    shape.measure_shapes(views, model, xyz[:2], used[:2], size_mm=size[:2])  # compile / load
    t_patch, _ = best(lambda: shape.refocus_patches(views, model, xyz, used, size_mm=size))
    print(f"\n{n} spheres, {cam.sensor.width_px}x{cam.sensor.height_px} px, "
          f"{views.n_views} views (simulation {t_sim:.1f} s), dx = {dx:.4f} mm, "
          f"median views used {np.median(used.sum(1)):.0f}")
    print(f"  refocused patches: {t_patch:.3f} s")
    label = f"{n} spheres, {cam.sensor.width_px} x {cam.sensor.height_px}"
    fig = {"case": label, "n": n, "width_px": cam.sensor.width_px,
           "height_px": cam.sensor.height_px, "n_views": views.n_views, "seed": seed,
           "simulation_s": t_sim, "dx_mm": dx, "median_views_used": np.median(used.sum(1)),
           "refocus_patches_s": t_patch, "methods": {}}
    rows = []
    for meth in shape.METHODS:
        t, r = best(lambda m=meth: shape.measure_shapes(views, model, xyz, used, size_mm=size,
                                                         method=m))
        e = r["diameter_mm"].to_numpy() - dia
        ok = np.isfinite(e)
        print(f"  {meth:9s}: total {t:.3f} s; diameter error mean {np.mean(e[ok]):+.4f} mm, "
              f"MAE {np.mean(np.abs(e[ok])):.4f} mm (= {np.mean(np.abs(e[ok])) / dx:.3f} dx), "
              f"measured {ok.sum()}/{n}")
        fig["methods"][meth] = {"seconds": t, "mean_error_mm": np.mean(e[ok]),
                                "mae_mm": np.mean(np.abs(e[ok])),
                                "mae_dx": np.mean(np.abs(e[ok])) / dx,
                                "n_measured": int(ok.sum())}
        rows.append(pd.DataFrame({"method": meth, "z": xyz[:, 2], "err": e}))
    tab = pd.concat(rows)
    tab["z_bin"] = pd.cut(tab["z"], np.arange(-20, 21, 5))
    g = tab.groupby(["method", "z_bin"], observed=True)["err"]
    summary = pd.DataFrame({"mean_mm": g.mean(), "mae_mm": g.apply(lambda s: s.abs().mean()),
                            "n": g.count()})
    print(summary.round(4).to_string())
    fig["depth_bins"] = [{"method": m, "z_bin_mm": str(b), "mean_mm": r["mean_mm"],
                          "mae_mm": r["mae_mm"], "n": int(r["n"])}
                         for (m, b), r in summary.iterrows()]
    return fig


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--quick", action="store_true", help="only the 40-particle case")
    args = ap.parse_args()
    figs = [case(small_camera(), 40, ((-8, 8), (-5, 5), (-15, 15)), 1)]
    if not args.quick:
        figs.append(case(seed_camera(), 500, ((-33, 33), (-21, 21), (-15, 15)), 2))
    _save(figs, args.quick)


def _save(figs: list[dict], quick: bool) -> None:
    """Save the printed figures as ``benchmarks/results/shape[_quick].json``."""
    import sys
    from pathlib import Path

    sys.path.insert(0, str(Path(__file__).resolve().parent))
    from _results import rnd, save, sig, table

    cases = [[f["case"], f["n_views"], f["median_views_used"], sig(f["dx_mm"], 4),
              rnd(f["simulation_s"], 1), rnd(f["refocus_patches_s"])] for f in figs]
    meths = [[f["case"], m, rnd(r["seconds"]), sig(r["mean_error_mm"]), sig(r["mae_mm"]),
              sig(r["mae_dx"]), r["n_measured"], f["n"]]
             for f in figs for m, r in f["methods"].items()]
    bins = [[f["case"], b["method"], b["z_bin_mm"], sig(b["mean_mm"]), sig(b["mae_mm"]), b["n"]]
            for f in figs for b in f["depth_bins"]]
    out = save("shape", variant="quick" if quick else None,
               title="In-plane size and shape of simulated spheres",
               script="benchmarks/bench_shape.py",
               tables=[table("Cases; patch refocusing time (best of 3, warm numba cache)",
                             ["case", "views", "median_views_used", "dx_mm", "simulation_s",
                              "refocus_patches_s"], cases),
                       table("Diameter error per area estimator; total time of measure_shapes "
                             "(best of 3)", ["case", "method", "seconds", "mean_error_mm",
                                             "mae_mm", "mae_dx", "measured", "particles"],
                             meths),
                       table("Diameter error in depth bins", ["case", "method", "z_bin_mm",
                                                              "mean_error_mm", "mae_mm", "n"],
                             bins)],
               notes=["backlit spheres 0.5-1 mm (min separation 0.2 mm), 16 rays per pixel, "
                      "with noise; identity-pose thin lens (F 105 mm, M -0.5), true "
                      "positions, per particle the views where no other sphere's disc comes "
                      "within half a view step",
                      "cases: " + "; ".join(f"{f['case']} (seed {f['seed']})" for f in figs)],
               data={"cases": figs})
    print(f"-> {out}")


if __name__ == "__main__":
    main()
