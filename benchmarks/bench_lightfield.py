"""Benchmark: decode + perspective views + refocusing of a full-size seed frame.

Targets (2-core machine): decode + all 97 views of a 6600 x 4400 16-bit frame <= 3 s,
one refocused full-size plane <= 0.5 s, peak memory <= 1.5 GB.

The microlens grid is built directly from the known lattice of ``seed_camera()``
(hexagonal, 77 um pitch; micro-image pitch = pitch_mm / pixel_pitch_mm * (l_i + f_mu) /
l_i = 14.03 px); the frame is random 16-bit data (decoding speed does not depend on the
content). Run: ``python benchmarks/bench_lightfield.py [--tiff]``.
"""

from __future__ import annotations

import argparse
import resource
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

from plenoptrack.lightfield import Resampler, decode, focal_stack, perspective_views, refocus
from plenoptrack.simulate import ideal_grid, seed_camera


def peak_rss_mb() -> float:
    """Peak resident memory of this process, MB (VmHWM; ru_maxrss survives fork+exec)."""
    try:
        for line in Path("/proc/self/status").read_text().splitlines():
            if line.startswith("VmHWM:"):
                return float(line.split()[1]) / 1024.0
    except OSError:
        pass
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0  # Linux: KiB


CPU: dict[str, float] = {}


def best(f, n=3, key=None):
    """Best wall time of ``n`` calls (and, under ``key``, the CPU seconds of that call:
    on a busy machine CPU / n_cores estimates the wall time an idle machine would give)."""
    ts, out = [], None
    for _ in range(n):
        t, c = time.perf_counter(), time.process_time()
        out = f()
        ts.append((time.perf_counter() - t, time.process_time() - c))
    wall, cpu = min(ts)
    if key:
        CPU[key] = cpu
    return wall, out


def pipeline(raw_path: str, white_path: str) -> None:
    """One realistic run in a fresh process: read raw + white TIFFs, decode with white
    normalisation, all views, one refocused plane; prints the timings and peak RSS."""
    from plenoptrack.io import read_image

    base = peak_rss_mb()
    grid = ideal_grid(seed_camera())
    t0 = time.perf_counter()
    raw, white = read_image(raw_path), read_image(white_path)
    t1 = time.perf_counter()
    lf = decode(raw, grid, white=white)
    t2 = time.perf_counter()
    views = perspective_views(lf)
    t3 = time.perf_counter()
    refocus(views, 1.01)
    t4 = time.perf_counter()
    print(f"[fresh process] read raw+white {t1 - t0:.3f} s, decode with white {t2 - t1:.3f} s,"
          f" views {t3 - t2:.3f} s, refocus {t4 - t3:.3f} s (first calls: JIT cache load "
          "included)")
    print(f"[fresh process] peak RSS {peak_rss_mb():.0f} MB (after imports: {base:.0f} MB)"
          "   [target <= 1500 MB]")


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--tiff", action="store_true", help="also time reading a 16-bit TIFF")
    ap.add_argument("--repeat", type=int, default=3)
    ap.add_argument("--pipeline", nargs=2, metavar=("RAW", "WHITE"), help=argparse.SUPPRESS)
    args = ap.parse_args()
    if args.pipeline:
        pipeline(*args.pipeline)
        return

    cam = seed_camera()
    t = time.perf_counter()
    grid = ideal_grid(cam)
    t_grid = time.perf_counter() - t
    rng = np.random.default_rng(0)
    raw16 = rng.integers(0, 65535, size=grid.image_shape, dtype=np.uint16)
    print(f"frame {grid.image_shape[1]}x{grid.image_shape[0]} uint16, {grid.n_lenses} lenses, "
          f"micro-image pitch {grid.pitch_px:.3f} px (grid built in {t_grid:.2f} s)")

    if args.tiff:
        import tifffile

        from plenoptrack.io import read_image

        with tempfile.TemporaryDirectory() as d:
            p = Path(d) / "raw.tif"
            tifffile.imwrite(p, raw16)
            t_read, raw = best(lambda: read_image(p), args.repeat)
        print(f"read 16-bit TIFF -> float32       {t_read:6.3f} s")
    raw = raw16.astype(np.float32)

    # warm-up (numba compile or cache load), then best of `repeat`
    t = time.perf_counter()
    lf = decode(raw, grid)
    views = perspective_views(lf)
    refocus(views, 1.01)
    print(f"first call (JIT compile/cache load) {time.perf_counter() - t:6.3f} s")

    t_dec, lf = best(lambda: decode(raw, grid), args.repeat)
    t_rs, rs = best(lambda: Resampler.for_grid(grid), args.repeat, "weights")
    t_app, views = best(lambda: perspective_views(lf, resampler=rs), args.repeat, "apply")
    t_dec16, _ = best(lambda: decode(raw16, grid), args.repeat, "decode")
    print(f"decode {lf.n_views} views (float32 frame)  {t_dec:6.3f} s")
    print(f"decode {lf.n_views} views (uint16 frame)   {t_dec16:6.3f} s")
    print(f"resampling weights (once per grid) {t_rs:6.3f} s")
    print(f"apply weights -> {views.n_views} x {views.shape[0]}x{views.shape[1]} views "
          f"{t_app:6.3f} s")
    total = t_dec16 + t_rs + t_app
    print(f"decode + all views (uint16, weights included) {total:6.3f} s   [target <= 3 s]")
    t_ref, _ = best(lambda: refocus(views, 1.01), args.repeat, "refocus")
    print(f"refocus one plane ({views.shape[1]}x{views.shape[0]}, 97 views) {t_ref:6.3f} s "
          f"  [target <= 0.5 s]")
    cpu_views = CPU["decode"] + CPU["weights"] + CPU["apply"]
    print(f"  CPU seconds: decode + views {cpu_views:.3f}, refocus {CPU['refocus']:.3f} "
          f"(load average now {Path('/proc/loadavg').read_text().split()[0]})")
    t_fs, _ = best(lambda: focal_stack(views, z_mm=np.linspace(-10, 10, 10)), 1)
    print(f"focal stack of 10 planes           {t_fs:6.3f} s")
    refocus(views, shift_px=0.5, supersample=2)  # warm-up of the supersampled shape
    t_px, _ = best(lambda: refocus(views, shift_px=0.5), args.repeat)
    t_k2, img2 = best(lambda: refocus(views, shift_px=0.5, supersample=2), args.repeat)
    print(f"refocus by shift (pixel units)     {t_px:6.3f} s")
    print(f"refocus by shift, supersample 2 ({img2.shape[1]}x{img2.shape[0]}) {t_k2:6.3f} s")
    white = np.full(grid.image_shape, 40000, dtype=np.uint16)
    t_w, _ = best(lambda: decode(raw16, grid, white=white), args.repeat)
    print(f"decode with white normalisation    {t_w:6.3f} s")
    print(f"peak RSS of this timing process     {peak_rss_mb():6.0f} MB (holds several "
          "copies for best-of-n timing)")
    sys.path.insert(0, str(Path(__file__).parent))
    from _results import save, table

    rows = [["decode, 97 views (uint16 frame)", t_dec16],
            ["hex -> square resampling weights (once per grid)", t_rs],
            ["apply weights -> all views", t_app],
            ["decode + all views (weights included)", total],
            ["refocus one plane, thin lens alpha", t_ref],
            ["refocus one plane, pixel shift", t_px],
            ["refocus one plane, pixel shift, supersample 2", t_k2],
            ["focal stack, 10 planes", t_fs],
            ["decode with white normalisation", t_w]]
    save("lightfield", title="Decoding, views and refocusing of a 6600 x 4400 frame",
         script="benchmarks/bench_lightfield.py",
         tables=[table(f"Seed rig, {grid.n_lenses} hexagonal lenses, 97 views of "
                       f"{views.shape[1]} x {views.shape[0]} px; best of {args.repeat}",
                       ["step", "seconds"], [[r[0], round(r[1], 3)] for r in rows])],
         notes=[f"peak RSS of the timing process {peak_rss_mb():.0f} MB (several copies "
                "held for best-of-n timing); a fresh-process pipeline is printed below"])
    import tifffile

    with tempfile.TemporaryDirectory() as d:
        rp, wp = Path(d) / "raw.tif", Path(d) / "white.tif"
        tifffile.imwrite(rp, raw16)
        tifffile.imwrite(wp, white)
        subprocess.run([sys.executable, __file__, "--pipeline", str(rp), str(wp)], check=True)


if __name__ == "__main__":
    main()
