"""Throughput of ``plenoptrack batch`` on Dask: scaling, overhead, memory (issue 14).

Part 1, 1.7 MP frames (the 1600 x 1064 rig of ``bench_locate.py`` part 1, DLFC, cached
under ``/tmp/plenoptrack_bench_locate/rig1600``; 4 frames of 40 spheres rendered once at
16 rays per pixel and cached beside it, listed ``--frames`` times in a CSV):

* **loop**: the Python loop of ``docs/calibration-and-location.md`` (background decoded
  once, ``read_image`` + ``locate`` per frame) in this process, numba and BLAS limited
  to one thread as a batch worker is; seconds per frame after one warm-up frame;
* **batch, 1 and 2 workers**: :func:`plenoptrack.batch.batch` on a ``LocalCluster`` of
  that many single-threaded processes started and warmed beforehand (one small batch
  loads the numba caches); the timed call includes everything a run does (checking the
  inputs, the manifest with its checksums, loading the rig on every worker, the tasks,
  the parts and the final tables). Frames per second = frames / wall time of the call;
  speed-up 2 vs 1 workers (target >= 1.8x). The 1-worker run's time is split, from its
  parts' records: *locating* (the sum over frames of read + decode + locate, the loop's
  work), *loading the inputs* on the worker, and the *machinery* (the rest of the
  processing time: scheduling, collecting the frames' tables, writing the parts); the
  per-frame overhead of the batch machinery is machinery / locating (target <= 5 %),
  measured within one run so that the load of a shared machine cancels; what does not
  grow with the frames (checks in the client, checksums, loading the inputs, the final
  tables) is the fixed cost per run. A frame's wall and CPU time in a task are also
  compared with the loop's (different moments: noisy on a shared machine);
* **cold start**: the same 2-worker batch with its own cluster (what the command line
  does): the fixed cost of starting the cluster and its workers.

Part 2 (skipped with ``--small``), 29 MP frames (the 6600 x 4400 rig and the 500-sphere
frame of ``bench_locate_speed.py``, cached in ``/tmp/plenoptrack_bench_locate``):
``--large-frames`` frames on 2 workers; the peak resident memory of each worker process
(from its parts' records), seconds per frame per worker, and from them the seed's
30,000-frame study extrapolated from the measured throughput per core.

The machine is shared with other work: figures are of the moment; rerun on a quiet
machine for the published ones.

Usage::

    python benchmarks/bench_batch.py [--frames 24] [--large-frames 4] [--small]

Run time (2 cores): about 3 min (``--small``: about 1.5 min) once the rigs are cached.

Results: printed, and saved to ``benchmarks/results/batch.json`` (``batch_small.json``
with ``--small``).
"""

from __future__ import annotations

import argparse
import logging
import shutil
import sys
import tempfile
import time
from pathlib import Path

import pandas as pd

sys.path.insert(0, str(Path(__file__).parent))

from bench_locate_speed import CACHE, _frame, _rig  # noqa: E402

from plenoptrack.batch import batch, read_frame_stats, read_manifest  # noqa: E402
from plenoptrack.batch.parts import PARTS  # noqa: E402
from plenoptrack.runtime import retain_freed_memory  # noqa: E402

SEED_FRAMES, SEED_DAYS, SEED_CORES = 30000, 24.0, 12  # Hall (2019): MATLAB, 12-core desktop


def _frames_1600(grid, n_distinct: int = 4) -> list[Path]:
    """Distinct 1.7 MP frames of 40 spheres (rendered once, cached)."""
    from plenoptrack.io import write_tiff
    from plenoptrack.simulate import SphereField, random_spheres, render

    _frame(grid, True)  # bench_locate_speed's frame40_small.tif
    out = [CACHE / "frame40_small.tif"]
    cam = grid.require_camera()
    mag = abs(cam.main_lens.magnification)
    w = cam.sensor.width_px * cam.sensor.pixel_pitch_mm / mag
    h = cam.sensor.height_px * cam.sensor.pixel_pitch_mm / mag
    for k in range(1, n_distinct):
        p = CACHE / f"batch_frame40_{k}.tif"
        if not p.exists():
            truth = random_spheres(40, ((-w / 2, w / 2), (-h / 2, h / 2), (-8.0, 8.0)),
                                   (0.5, 1.0), seed=10 + k)
            write_tiff(p, render(cam, SphereField(truth), rays_per_pixel=16, seed=300 + k,
                                 tilt_deg=(3.0, -2.0)).image)
        out.append(p)
    return out


def _list(files: list[Path], n: int, where: Path) -> Path:
    csv = where / f"frames_{n}.csv"
    pd.DataFrame({"file": [str(files[k % len(files)]) for k in range(n)]}).to_csv(
        csv, index=False)
    return csv


def _loop(files: list[Path], n: int, rig_dir: Path) -> tuple[list[float], list[float]]:
    """Wall and CPU seconds per frame of the documented Python loop, one thread."""
    import numba
    from threadpoolctl import threadpool_limits

    from plenoptrack.calibration import CalibrationFile
    from plenoptrack.io import read_image
    from plenoptrack.lightfield.decode import decode_white
    from plenoptrack.locate import locate
    from plenoptrack.mla.grid import MicrolensGrid

    numba.set_num_threads(1)
    grid = MicrolensGrid.load(rig_dir / "mla.json")
    cal = CalibrationFile.load(rig_dir / "cal.json", grid)
    times, cpu = [], []
    with threadpool_limits(limits=1):
        bg = decode_white(read_image(rig_dir / "white.tif"), grid)
        locate(read_image(files[0]), grid, cal, background=bg)  # warm-up
        for k in range(n):
            t, c = time.perf_counter(), time.process_time()
            locate(read_image(files[k % len(files)]), grid, cal, background=bg)
            times.append(time.perf_counter() - t)
            cpu.append(time.process_time() - c)
    return times, cpu


def _cluster(n: int):
    from distributed import LocalCluster

    env = {k: "1" for k in ("NUMBA_NUM_THREADS", "OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS",
                            "MKL_NUM_THREADS")}
    return LocalCluster(n_workers=n, threads_per_worker=1, processes=True,
                        dashboard_address=None, scheduler_kwargs={"dashboard_address": ":0"},
                        silence_logs=logging.ERROR, env=env)


def _part_metas(out: Path) -> list:
    import pyarrow.parquet as pq

    from plenoptrack.batch.parts import META_KEY, PartMeta

    return [PartMeta.from_json(pq.read_schema(p).metadata[META_KEY])
            for p in sorted((out / PARTS).glob("part-*.parquet"))]


def _split(out: Path, wall: float, run: dict) -> dict:
    """A run's time split: locating (the loop's work), loading the inputs on the
    workers, the rest of the tasks' and the scheduler's time, the fixed cost."""
    metas = _part_metas(out)
    work = sum(s["t_s"] for m in metas for s in m.stats)
    load = sum(m.t_load_s for m in metas)
    busy = run["t_process_s"] * run["workers"]
    cpu = sum(s["cpu_s"] for m in metas for s in m.stats)
    return {"locate_s": work, "load_s": load, "machinery_s": busy - work - load,
            "fixed_s": wall - run["t_process_s"] + load / max(1, run["workers"]),
            "cores_used": cpu / run["t_process_s"]}


def _batch(csv: Path, rig_dir: Path, out: Path, **kw) -> tuple[float, dict]:
    t = time.perf_counter()
    batch(csv, rig_dir / "mla.json", rig_dir / "cal.json", out,
          background=rig_dir / "white.tif", **kw)
    wall = time.perf_counter() - t
    return wall, read_manifest(out)["runs"][-1]


def part1(n: int, reps: int, tmp: Path) -> dict:
    """Loop, 1 and 2 warm workers, ``reps`` times each (interleaved), and a cold run."""
    import os

    rig_dir = CACHE / "rig1600"
    grid, _, _ = _rig("rig1600")
    files = _frames_1600(grid)
    csv, warm = _list(files, n, tmp), _list(files, 2, tmp)
    res = {"frames": n, "reps": reps, "loop": [], "runs": {1: [], 2: []}, "load": []}
    with _cluster(1) as c1, _cluster(2) as c2:
        clusters = {1: c1.scheduler_address, 2: c2.scheduler_address}
        for w, addr in clusters.items():
            _batch(warm, rig_dir, tmp / f"warm{w}", scheduler=addr)
        for rep in range(reps):
            res["load"].append(os.getloadavg()[0])
            wall, cpu = _loop(files, n, rig_dir)
            res["loop"].append({"s_per_frame": sum(wall) / n, "cpu_per_frame": sum(cpu) / n})
            print(f"[{rep}] loop: {sum(wall) / n:.3f} s/frame, CPU {sum(cpu) / n:.3f} s/frame "
                  f"(load average {res['load'][-1]:.2f})")
            for w, addr in clusters.items():
                out = tmp / f"w{w}_{rep}"
                wall_s, run = _batch(csv, rig_dir, out, scheduler=addr)
                st = read_frame_stats(out)
                r = {"workers": w, "wall_s": wall_s, "fps": n / wall_s,
                     "t_setup_s": run["t_setup_s"], "t_process_s": run["t_process_s"],
                     "chunk": read_manifest(out)["chunk"],
                     "task_s_per_frame": float(st["t_s"].mean()),
                     "task_cpu_per_frame": float(st["cpu_s"].mean()),
                     "peak_rss_mb": run["peak_rss_mb"], **_split(out, wall_s, run)}
                r["overhead_per_frame"] = r["machinery_s"] / r["locate_s"]
                res["runs"][w].append(r)
                print(f"[{rep}] batch, {w} worker(s): {wall_s:.2f} s wall, {r['fps']:.3f} "
                      f"frames/s (chunk {r['chunk']}); per frame in the tasks "
                      f"{r['task_s_per_frame']:.3f} s, CPU {r['task_cpu_per_frame']:.3f} s; "
                      f"machinery {r['machinery_s']:.2f} s "
                      f"({100 * r['overhead_per_frame']:.1f} % of locating), loading the "
                      f"inputs {r['load_s']:.2f} s, fixed {r['fixed_s']:.2f} s; cores the "
                      f"workers got {r['cores_used']:.2f}")
    loop_s = min(r["s_per_frame"] for r in res["loop"])
    loop_cpu = min(r["cpu_per_frame"] for r in res["loop"])
    one = min(res["runs"][1], key=lambda r: r["wall_s"])
    two = min(res["runs"][2], key=lambda r: r["wall_s"])
    res.update({"loop_s_per_frame": loop_s, "loop_cpu_per_frame": loop_cpu, "best": [one, two],
                "speedup_2_vs_1": two["fps"] / one["fps"],
                "overhead_per_frame": one["overhead_per_frame"],
                "task_vs_loop": one["task_s_per_frame"] / loop_s - 1.0,
                "overhead_cpu_per_frame": min(r["task_cpu_per_frame"]
                                              for r in res["runs"][1]) / loop_cpu - 1.0})
    wall, _ = _batch(csv, rig_dir, tmp / "cold", workers=2)
    res["cold_wall_s"] = wall
    res["cold_start_s"] = wall - two["wall_s"]
    print(f"best of {reps}: loop {loop_s:.3f} s/frame; 1 worker {one['fps']:.3f} frames/s, "
          f"2 workers {two['fps']:.3f} frames/s: speed-up {res['speedup_2_vs_1']:.2f}x "
          f"(target >= 1.8); per-frame overhead of the machinery "
          f"{100 * res['overhead_per_frame']:.1f} % (target <= 5 %; fixed cost per run "
          f"{one['fixed_s']:.2f} s); a frame in a task vs in the loop "
          f"{100 * res['task_vs_loop']:+.1f} % wall, "
          f"{100 * res['overhead_cpu_per_frame']:+.1f} % CPU; "
          f"cold 2-worker run {wall:.2f} s (+{res['cold_start_s']:.2f} s start-up)")
    return res


def part2(m: int, tmp: Path) -> dict:
    import pyarrow.parquet as pq

    from plenoptrack.batch.parts import META_KEY, PartMeta

    rig_dir = CACHE / "rig6600"
    grid, _, _ = _rig("rig6600")
    _frame(grid, False)
    csv = _list([CACHE / "frame500_seed1.tif"], m, tmp)
    with _cluster(2) as cl:
        wall, run = _batch(csv, rig_dir, tmp / "large", scheduler=cl.scheduler_address,
                           chunk=1)
    peak: dict[str, float] = {}
    for p in sorted((tmp / "large" / PARTS).glob("part-*.parquet")):
        meta = PartMeta.from_json(pq.read_schema(p).metadata[META_KEY])
        peak[meta.worker] = max(peak.get(meta.worker, 0.0), meta.peak_rss_mb)
    st = read_frame_stats(tmp / "large")
    per_frame = float(st["t_s"].median())
    res = {"frames": m, "wall_s": wall, "fps": m / wall, "peak_rss_mb": peak,
           "s_per_frame_per_worker": per_frame,
           "particles_per_frame": float(st["n_particles"].mean())}
    print(f"29 MP, {m} frames on 2 workers: {wall:.1f} s wall, {per_frame:.2f} s per frame "
          f"and worker, peak memory per worker {', '.join(f'{v:.0f}' for v in peak.values())}"
          f" MiB, {res['particles_per_frame']:.0f} particles per frame")
    return res


def extrapolate(p1: dict, p2: dict | None) -> dict:
    """The seed's 30,000 frames from the measured throughput per core: with ideal
    scaling over the cores, and at the 2-worker efficiency measured here."""
    eff = p1["speedup_2_vs_1"] / 2.0
    out = {"parallel_efficiency_2_workers": eff}
    if p2 is None:
        return out
    s_frame = p2["s_per_frame_per_worker"]
    for cores in (2, SEED_CORES):
        out[f"hours_{cores}_cores"] = SEED_FRAMES * s_frame / cores / 3600.0
        out[f"hours_{cores}_cores_measured_eff"] = out[f"hours_{cores}_cores"] / min(1.0, eff)
    out["seed_days"] = SEED_DAYS
    print(f"the seed's {SEED_FRAMES} frames of 29 MP at {s_frame:.2f} s per frame and core: "
          f"{out['hours_2_cores']:.1f} h on 2 cores, {out[f'hours_{SEED_CORES}_cores']:.1f} h "
          f"on {SEED_CORES} cores ({out[f'hours_{SEED_CORES}_cores_measured_eff']:.1f} h at "
          f"the 2-worker efficiency measured here, {eff:.2f}); the seed: {SEED_DAYS:g} days "
          f"in MATLAB on {SEED_CORES} cores")
    return out


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--frames", type=int, default=24, help="1.7 MP frames per run")
    ap.add_argument("--large-frames", type=int, default=4, help="29 MP frames")
    ap.add_argument("--reps", type=int, default=2, help="interleaved repetitions (best)")
    ap.add_argument("--small", action="store_true", help="skip the 29 MP part")
    a = ap.parse_args()
    retain_freed_memory()
    tmp = Path(tempfile.mkdtemp(prefix="bench_batch_"))
    try:
        p1 = part1(a.frames, a.reps, tmp)
        p2 = None if a.small else part2(a.large_frames, tmp)
        ex = extrapolate(p1, p2)
    finally:
        shutil.rmtree(tmp, ignore_errors=True)
    _save(p1, p2, ex, a)


def _save(p1: dict, p2: dict | None, ex: dict, a) -> None:
    from _results import rnd, save, table, variant

    rows = [["loop (docs), 1 thread", "-", rnd(p1["loop_s_per_frame"], 3),
             rnd(1 / p1["loop_s_per_frame"], 3), None, rnd(p1["loop_cpu_per_frame"], 3),
             None, None]]
    for r in p1["best"]:
        rows.append([f"batch, {r['workers']} worker(s)", r["chunk"],
                     rnd(r["wall_s"] / p1["frames"], 3), rnd(r["fps"], 3), rnd(r["wall_s"], 2),
                     rnd(r["task_cpu_per_frame"], 3), rnd(r["cores_used"], 2),
                     rnd(r["peak_rss_mb"], 0)])
    tables = [table(f"1.7 MP frames (1600 x 1064, 40 spheres), {p1['frames']} frames per "
                    f"run, best of {p1['reps']} interleaved runs; warm clusters; "
                    "cpu_per_frame: CPU seconds per frame in the loop / in the tasks; "
                    "cores_used: the workers' CPU seconds per second of the run",
                    ["run", "chunk", "s_per_frame", "frames_per_s", "wall_s", "cpu_per_frame",
                     "cores_used", "peak_rss_mb"], rows),
              table("Targets", ["figure", "value", "target"],
                    [["speed-up 2 vs 1 worker", rnd(p1["speedup_2_vs_1"], 2), ">= 1.8"],
                     ["per-frame overhead of the batch machinery (1 worker), % of locating",
                      rnd(100 * p1["overhead_per_frame"], 1), "<= 5"],
                     ["fixed cost per run (checks, checksums, loading the inputs, tables), s",
                      rnd(p1["best"][0]["fixed_s"], 2), ""],
                     ["wall per frame in a task vs in the loop, %",
                      rnd(100 * p1["task_vs_loop"], 1), ""],
                     ["CPU per frame in a task vs in the loop, %",
                      rnd(100 * p1["overhead_cpu_per_frame"], 1), ""],
                     ["cold start of a 2-worker local cluster, s", rnd(p1["cold_start_s"], 2),
                      ""]])]
    if p2 is not None:
        tables.append(table(f"29 MP frames (6600 x 4400, 500 spheres), {p2['frames']} frames "
                            "on 2 workers", ["worker", "peak_rss_mb"],
                            [[w, rnd(v, 0)] for w, v in p2["peak_rss_mb"].items()]))
        tables.append(table("The seed's 30,000-frame study extrapolated",
                            ["case", "hours"],
                            [["2 cores (this machine), ideal scaling",
                              rnd(ex["hours_2_cores"], 1)],
                             [f"{SEED_CORES} cores, ideal scaling",
                              rnd(ex[f"hours_{SEED_CORES}_cores"], 1)],
                             [f"{SEED_CORES} cores at the 2-worker efficiency measured here",
                              rnd(ex[f"hours_{SEED_CORES}_cores_measured_eff"], 1)],
                             ["the seed (MATLAB, 12 cores)", rnd(SEED_DAYS * 24, 0)]]))
    out = save("batch", variant=variant("small" if a.small else None),
               title="Batch throughput on Dask (frames per second, overhead, memory)",
               script="benchmarks/bench_batch.py", tables=tables,
               notes=["workers are single-threaded processes (numba / BLAS 1 thread); the "
                      "loop runs with 1 thread too",
                      "the machine was shared with other work while measuring (load average "
                      f"{', '.join(f'{x:.1f}' for x in p1['load'])} at the repetitions)",
                      f"29 MP: {p2['s_per_frame_per_worker']:.2f} s per frame and worker"
                      if p2 else "29 MP part skipped (--small)"],
               data={"part1": p1, "part2": p2, "extrapolation": ex})
    print(f"-> {out}")


if __name__ == "__main__":
    main()
