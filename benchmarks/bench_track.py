"""Benchmark: linking long sequences (``plenoptrack.track.link``), speed, memory and quality.

A synthesised sequence (tables only, no rendering): 500 particles moving at random in the
field of the seed rig (66 x 42 x 30 mm, ``seed_camera``), each with its own velocity (up to
4 dx per frame along x and y and 1 dz along z, dx = 0.154 mm, dz = 2.67 mm) that wanders
frame to frame (random accelerations, 2 % of the largest velocity per frame), turned
back by soft walls (an acceleration of 0.05 per frame times the distance outside the
box); positions carry the noise of
the perspective method (0.005 mm in x, y, 0.05 mm in z). The search half-axes are the rig
defaults (8 dx, 8 dx, 2 dz): about 0.2 other particles per search ellipsoid, so many frame
pairs have groups of competing links for the assignment.

Per linker (``optimal``, ``nearest``, ``best-estimate``): the wall time of one ``link``
call on the whole sequence (one table with a ``frame`` column; velocities by central
differences included) in a fresh process, the CPU time of that call, and the memory it
adds to the process (peak resident set during the call minus the resident set before it;
the input table is held by the caller). For ``optimal`` also the phases: reading the
table, the compiled frame loop, building the tracks table with velocities. Quality
(``evaluate.score_tracks`` against the true trajectories) on the first 2000 frames.
Target: 30,000 frames of 500 particles in <= 60 s.

Run: ``python benchmarks/bench_track.py`` (30,000 frames, about 2-3 min) or
``--frames 3000`` (quick, saved as ``track_quick.json``).

Results: printed, and saved to ``benchmarks/results/track.json``.
"""

from __future__ import annotations

import argparse
import gc
import json
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pandas as pd

from plenoptrack.evaluate import score_tracks
from plenoptrack.simulate import seed_camera
from plenoptrack.track import METHODS, LinkParams, link, read_sequence
from plenoptrack.track import _link_kernels as kern
from plenoptrack.track.linker import tracks_table

BOX = np.array([[-33.0, 33.0], [-21.0, 21.0], [-15.0, 15.0]])
SIGMA = np.array([0.005, 0.005, 0.05])
N_QUALITY = 2000


def synthesise(n_frames: int, n: int, seed: int = 0) -> tuple[pd.DataFrame, pd.DataFrame]:
    """(found, truth): truth with ``particle`` and true velocities, found with noise."""
    res = seed_camera().resolution()
    vmax = np.array([4 * res.dx_mm, 4 * res.dx_mm, res.dz_mm])  # mm per frame
    rng = np.random.default_rng(seed)
    lo, hi = BOX[:, 0], BOX[:, 1]
    x = rng.uniform(lo, hi, (n, 3))
    v = rng.uniform(-1, 1, (n, 3)) * vmax
    pos = np.empty((n_frames, n, 3))
    vel = np.empty((n_frames, n, 3))
    for k in range(n_frames):
        pos[k], vel[k] = x, v
        x = x + v
        outside = x - np.clip(x, lo, hi)  # soft walls: pushed back once outside the box
        v = np.clip(v + rng.normal(0, 0.02, (n, 3)) * vmax - 0.05 * outside, -vmax, vmax)
    frame = np.repeat(np.arange(n_frames), n)
    pid = np.tile(np.arange(n), n_frames)
    p = pos.reshape(-1, 3)
    truth = pd.DataFrame({"particle": pid, "frame": frame, "x_mm": p[:, 0],
                          "y_mm": p[:, 1], "z_mm": p[:, 2]})
    for k, c in enumerate(("u_mm_s", "v_mm_s", "w_mm_s")):
        truth[c] = vel.reshape(-1, 3)[:, k]  # dt = 1 s: mm per frame = mm/s
    noisy = p + rng.normal(0, 1, p.shape) * SIGMA
    found = pd.DataFrame({"frame": frame, "x_mm": noisy[:, 0], "y_mm": noisy[:, 1],
                          "z_mm": noisy[:, 2], "diameter_mm": 0.5})
    return found, truth


def _rss_mb(field: str = "VmRSS") -> float:
    for line in Path("/proc/self/status").read_text().splitlines():
        if line.startswith(field + ":"):
            return float(line.split()[1]) / 1024.0
    return float("nan")


def measured(f):
    """(wall s, CPU s, added peak memory MB, result) of ``f()``."""
    gc.collect()
    try:  # reset the peak resident set (VmHWM) to the current one
        Path("/proc/self/clear_refs").write_text("5")
    except OSError:
        pass
    base = _rss_mb()
    t, c = time.perf_counter(), time.process_time()
    out = f()
    wall, cpu = time.perf_counter() - t, time.process_time() - c
    return wall, cpu, _rss_mb("VmHWM") - base, out


def one_run(method: str, n_frames: int, n: int) -> dict:
    """Time one ``link`` call in this (fresh) process: the figures as a dict."""
    cam = seed_camera()
    small, _ = synthesise(5, 20, seed=9)
    link(small, rig=cam, method=method)  # compile / load the kernels outside the timing
    found, _ = synthesise(n_frames, n)
    wall, cpu, mem, tr = measured(lambda: link(found, rig=cam, method=method))
    return {"method": method, "seconds": wall, "cpu_s": cpu, "peak_added_mb": mem,
            "peak_rss_mb": _rss_mb("VmHWM"),
            "input_mb": found.memory_usage(deep=True).sum() / 2**20,
            "output_mb": tr.memory_usage(deep=True).sum() / 2**20,
            "n_tracks": int(tr["particle"].nunique())}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--frames", type=int, default=30000, help="frames (default 30000)")
    ap.add_argument("--particles", type=int, default=500)
    ap.add_argument("--one", choices=METHODS, help=argparse.SUPPRESS)  # a worker's run
    args = ap.parse_args()
    if args.one:
        print(json.dumps(one_run(args.one, args.frames, args.particles)))
        return
    cam = seed_camera()
    radii = LinkParams().radii_mm(cam)
    n_rows = args.frames * args.particles
    print(f"{args.frames} frames x {args.particles} particles = {n_rows} detections; "
          f"search half-axes {radii[0]:.3f}, {radii[1]:.3f}, {radii[2]:.3f} mm")
    found, truth = synthesise(min(args.frames, N_QUALITY), args.particles)
    runs = []
    for m in METHODS:  # each timed in a fresh process (its own peak memory)
        r = subprocess.run([sys.executable, __file__, "--one", m, "--frames",
                            str(args.frames), "--particles", str(args.particles)],
                           capture_output=True, text=True, check=True)
        fig = json.loads(r.stdout.strip().splitlines()[-1])
        s = score_tracks(link(found, rig=cam, method=m), truth)
        print(f"  {m:13s}: {fig['seconds']:6.2f} s (CPU {fig['cpu_s']:6.2f} s, "
              f"{fig['seconds'] / args.frames * 1e3:.3f} ms per frame), +"
              f"{fig['peak_added_mb']:.0f} MB peak (input {fig['input_mb']:.0f} MB, output "
              f"{fig['output_mb']:.0f} MB), {fig['n_tracks']} tracks; first "
              f"{min(args.frames, N_QUALITY)} frames: precision {s.link_precision:.6f}, "
              f"recall {s.link_recall:.6f}, complete {s.complete_fraction:.3f}"
              "   [target <= 60 s]")
        runs.append({**fig, **s.summary()})
    # the phases of the optimal linker on the whole sequence
    del found, truth
    found, _ = synthesise(args.frames, args.particles)
    seq_t, _, _, seq = measured(lambda: read_sequence(found))
    k_t, _, _, pid = measured(lambda: kern.link_all(
        seq.positions, seq.t_frame, seq.frame_no, seq.starts, 1 / np.array(radii), 0, True,
        kern.OPTIMAL, kern.LINK_GAIN))
    tab_t, _, _, _ = measured(lambda: tracks_table(seq.table, pid))
    print(f"  optimal phases ({len(seq.frame_no)} frames): read {seq_t:.3f} s, "
          f"frame loop {k_t:.3f} s, tracks table and velocities {tab_t:.3f} s")
    phases = {"frames": len(seq.frame_no), "read_s": seq_t, "frame_loop_s": k_t,
              "table_s": tab_t}
    _save(args, n_rows, radii, runs, phases)


def _save(args, n_rows, radii, runs, phases) -> None:
    sys.path.insert(0, str(Path(__file__).resolve().parent))
    from _results import rnd, save, sig, table

    rows = [[r["method"], args.frames, args.particles, rnd(r["seconds"], 2),
             rnd(r["cpu_s"], 2), sig(r["seconds"] / args.frames * 1e3),
             rnd(r["peak_added_mb"], 0), rnd(r["input_mb"], 0), rnd(r["output_mb"], 0),
             r["n_tracks"]] for r in runs]
    qual = [[r["method"], sig(r["link_precision"], 6), sig(r["link_recall"], 6),
             sig(r["purity"], 6), sig(r["completeness"], 6), sig(r["complete_fraction"], 4),
             sig(r["rms_u_mm_s"]), sig(r["rms_w_mm_s"])] for r in runs]
    out = save("track", variant=None if args.frames == 30000 else "quick",
               title="Linking long sequences: speed, memory and quality",
               script="benchmarks/bench_track.py",
               tables=[table("Whole sequence, one link() call (velocities included); "
                             "target <= 60 s for 30,000 frames",
                             ["method", "frames", "particles", "seconds", "cpu_s",
                              "ms_per_frame", "peak_added_mb", "input_mb", "output_mb",
                              "tracks"], rows),
                       table(f"Quality on the first {N_QUALITY} frames (score_tracks; "
                             "velocities in mm per frame)",
                             ["method", "link_precision", "link_recall", "purity",
                              "completeness", "complete_fraction", "rms_u", "rms_w"], qual),
                       table(f"Phases of the optimal linker ({phases['frames']} frames), s",
                             ["read", "frame_loop", "table_and_velocities"],
                             [[rnd(phases["read_s"]), rnd(phases["frame_loop_s"]),
                               rnd(phases["table_s"])]])],
               notes=[f"{n_rows} detections; 500 particles at random in 66 x 42 x 30 mm "
                      "(velocities up to 4 dx, 4 dx, 1 dz per frame, random accelerations, "
                      "soft walls), noise 0.005 / 0.005 / 0.05 mm, seed 0",
                      f"search half-axes {radii[0]:.3f}, {radii[1]:.3f}, {radii[2]:.3f} mm "
                      "(rig defaults 8 dx, 8 dx, 2 dz of seed_camera); predictor velocity; "
                      "memory 0",
                      "each method timed in a fresh process; peak_added_mb: peak resident "
                      "set during the call minus the resident set before it (the input "
                      "table, made before, is not counted)"],
               data={"runs": runs, "phases": phases})
    print(f"-> {out}")


if __name__ == "__main__":
    main()
