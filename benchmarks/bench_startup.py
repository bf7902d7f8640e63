"""Start-up cost of the command-line tool: fresh processes against a warm one.

Every figure is the wall-clock time of a fresh ``plenoptrack`` process, as a shell runs it
(``subprocess``; interpreter start, imports, numba cache loading, the work, teardown):

* ``--version``, ``--help``, ``locate --help``, ``calibrate fit --help``;
* ``locate`` of a 1.7 MP frame (40 spheres) of a small rig made by this script with the
  command-line tool (``simulate camera --preset small``, 7 target planes, DLFC
  calibration; cached in ``--data``), with numba's cache warm, against the same call
  (``plenoptrack.cli.main`` with the same arguments) repeated in one warm Python process;
* the dependency floor: a fresh process that only imports the libraries a ``locate``
  process loads (typer, numpy, tifffile, numba with one kernel loaded from its cache,
  scipy.spatial, pandas) and does nothing else, and the same without pandas; next to the
  interpreter alone (``python -c pass``). The per-process overhead of ``locate`` cannot be
  smaller than the floor: what the project adds is the overhead less the floor;
* the first call after an installation, i.e. with an empty numba cache
  (``NUMBA_CACHE_DIR`` pointing at a fresh folder): ``locate`` compiling its kernels,
  and :func:`plenoptrack.runtime.precompile` followed by the first ``locate``.

For the fresh-process items the fastest and the median of ``--reps`` calls are given (the
machine may be shared: read the fastest), for the warm process the fastest and median of
``--reps`` calls after a first one. The number of kernel signatures the first ``locate``
after ``precompile`` compiled is counted (``Dispatcher.stats``); it should be 0.

Usage::

    python benchmarks/bench_startup.py [--reps 5] [--data DIR] [--no-cold]

Results: printed, and saved to ``benchmarks/results/startup.json``.
"""

from __future__ import annotations

import argparse
import json
import os
import shutil
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

HERE = Path(__file__).resolve().parent
DEFAULT_DATA = Path(os.environ.get("PLENOPTRACK_BENCH_CACHE",
                                   "/tmp/plenoptrack_bench_startup"))

#: The rig, made once with the command-line tool (as README's example and
#: ``tests/test_pipeline.py``; 7 target planes instead of 11 to keep it short).
RIG_STEPS = [
    ["simulate", "camera", "--preset", "small", "--rotation-deg", "0.3", "-o", "cam.toml"],
    ["simulate", "white", "--camera", "cam.toml", "-o", "white.tif"],
    ["mla", "calibrate", "white.tif", "--camera", "cam.toml", "-o", "mla.json"],
    ["simulate", "targets", "--camera", "cam.toml", "-o", "targets", "--z-mm", "-10", "10",
     "--planes", "7", "--spacing-mm", "0.8", "--dot-diameter-mm", "0.4"],
    ["calibrate", "fit", "targets/targets.csv", "-m", "mla.json", "--spacing-mm", "0.8",
     "--white", "white.tif", "-o", "cal.json", "--no-heldout"],
    ["simulate", "particles", "--camera", "cam.toml", "-n", "40", "--diameter-mm", "0.5",
     "1.0", "--z-lim", "-8", "8", "-o", "frame.tif"],
]
LOCATE = ["locate", "frame.tif", "-m", "mla.json", "-c", "cal.json", "--background",
          "white.tif", "-o", "particles.csv"]

#: Run in a fresh interpreter: ``main(argv)`` ``n`` times, the seconds of each call.
WARM_CODE = """
import json, sys, time
from plenoptrack.cli import main
argv, n = json.loads(sys.argv[1]), int(sys.argv[2])
times = []
for _ in range(n):
    t = time.perf_counter()
    try:
        main(argv)
    except SystemExit as exc:
        if exc.code not in (0, None):
            raise
    times.append(time.perf_counter() - t)
print(json.dumps(times))
"""

#: Run in a fresh interpreter: ``main(argv)`` once (the command-line call), then the
#: kernel signatures of the package it compiled (not loaded from the cache).
COUNT_CODE = """
import json, sys
from numba.extending import is_jitted
from plenoptrack.cli import main
try:
    main(json.loads(sys.argv[1]))
except SystemExit as exc:
    if exc.code not in (0, None):
        raise
compiled = {}
for name, mod in list(sys.modules.items()):
    if mod is None or not name.startswith("plenoptrack"):
        continue
    for value in list(vars(mod).values()):
        if is_jitted(value) and value.py_func.__module__ == name:
            n = sum(value.stats.cache_misses.values())
            if n:
                compiled[name + ":" + value.py_func.__name__] = n
print(json.dumps(compiled))
"""

#: The dependency floor (written beside the rig so that numba can cache the kernel).
FLOOR_CODE = """
import numpy, tifffile, typer
import numba
{pandas}import scipy.spatial


@numba.njit(cache=True)
def one(x):
    return x + 1.0


one(1.0)
"""

PRECOMPILE_CODE = """
import json
from plenoptrack.runtime import precompile
r = precompile()
print(json.dumps({"compiled": len(r.compiled), "loaded": len(r.loaded),
                  "failed": r.failed, "jobs": r.jobs, "seconds": r.seconds}))
"""


def _cli() -> list[str]:
    exe = shutil.which("plenoptrack")
    return [exe] if exe else [sys.executable, "-m", "plenoptrack"]


def _run(cmd: list[str], cwd: Path, env: dict[str, str] | None = None) -> tuple[float, str]:
    """Wall-clock seconds of one process and its standard output."""
    t = time.perf_counter()
    r = subprocess.run(cmd, cwd=cwd, env=env, capture_output=True, text=True, timeout=3600)
    el = time.perf_counter() - t
    if r.returncode != 0:
        raise RuntimeError(f"{' '.join(cmd)} failed ({r.returncode}):\n{r.stderr[-2000:]}")
    return el, r.stdout


def _fresh(args: list[str], cwd: Path, reps: int) -> list[float]:
    return [_run(_cli() + args, cwd)[0] for _ in range(reps)]


def make_rig(data: Path) -> Path:
    """The benchmark rig under ``data`` (made with the command-line tool, once)."""
    if (data / "frame.tif").exists() and (data / "cal.json").exists():
        return data
    data.mkdir(parents=True, exist_ok=True)
    for step in RIG_STEPS:
        el, _ = _run(_cli() + step, data)
        print(f"  rig: {' '.join(step[:2])} {el:.1f} s", flush=True)
    return data


def _stat(xs: list[float]) -> dict[str, float]:
    return {"min_s": round(min(xs), 3), "median_s": round(statistics.median(xs), 3),
            "n": len(xs)}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--reps", type=int, default=5)
    ap.add_argument("--data", type=Path, default=DEFAULT_DATA,
                    help="folder of the benchmark rig (made on first use)")
    ap.add_argument("--no-cold", action="store_true",
                    help="skip the empty-cache figures (~2 min)")
    a = ap.parse_args()
    data = make_rig(a.data)
    rows: list[list] = []
    figures: dict[str, dict] = {}

    # warm numba cache (loads or compiles once), then the fresh-process figures
    _run(_cli() + LOCATE, data)
    for label, args in [("plenoptrack --version", ["--version"]),
                        ("plenoptrack --help", ["--help"]),
                        ("plenoptrack locate --help", ["locate", "--help"]),
                        ("plenoptrack calibrate fit --help", ["calibrate", "fit", "--help"]),
                        ("plenoptrack locate (1.7 MP, 40 spheres)", LOCATE)]:
        st = _stat(_fresh(args, data, a.reps))
        figures[label] = st
        rows.append([label, "fresh process", st["min_s"], st["median_s"]])
    _, out = _run([sys.executable, "-c", WARM_CODE, json.dumps(LOCATE), str(a.reps + 1)],
                  data)
    warm = json.loads(out.strip().splitlines()[-1])
    figures["locate in a warm process"] = dict(_stat(warm[1:]), first_call_s=round(warm[0], 3))
    rows.append(["locate (1.7 MP, 40 spheres)", "warm process, calls 2..",
                 figures["locate in a warm process"]["min_s"],
                 figures["locate in a warm process"]["median_s"]])
    gap = figures["plenoptrack locate (1.7 MP, 40 spheres)"]["min_s"] - min(warm[1:])
    figures["per-process overhead of locate"] = {"min_s": round(gap, 3)}
    floor = _floor(data, a.reps, rows, figures)
    figures["per-process overhead of locate"]["over_dependency_floor_s"] = round(
        gap - floor, 3)

    if not a.no_cold:
        with tempfile.TemporaryDirectory(prefix="numba_cache_") as d1:
            env = dict(os.environ, NUMBA_CACHE_DIR=d1)
            el, _ = _run(_cli() + LOCATE, data, env)
            figures["locate, empty numba cache"] = {"s": round(el, 1)}
            rows.append(["locate, empty numba cache (compiles)", "fresh process",
                         round(el, 1), ""])
        with tempfile.TemporaryDirectory(prefix="numba_cache_") as d2:
            env = dict(os.environ, NUMBA_CACHE_DIR=d2)
            el, out = _run([sys.executable, "-c", PRECOMPILE_CODE], data, env)
            rep = json.loads(out.strip().splitlines()[-1])
            figures["precompile, empty numba cache"] = dict(s=round(el, 1), **rep)
            rows.append([f"precompile(), empty cache ({rep['jobs']} processes, "
                         f"{rep['compiled']} signatures)", "fresh process", round(el, 1), ""])
            # the first locate after it, counting what it still compiles
            el, out = _run([sys.executable, "-c", COUNT_CODE, json.dumps(LOCATE)], data, env)
            compiled = json.loads(out.strip().splitlines()[-1])
            figures["first locate after precompile"] = {"s": round(el, 3),
                                                        "kernels_compiled": compiled}
            rows.append(["first locate after precompile()", "fresh process", round(el, 3),
                         ""])

    w = max(len(r[0]) for r in rows) + 2
    print(f"\n{'item':{w}s} {'how':24s} {'fastest s':>10s} {'median s':>9s}")
    for r in rows:
        med = f"{r[3]:9.3f}" if r[3] != "" else ""
        print(f"{r[0]:{w}s} {r[1]:24s} {r[2]:10.3f} {med}")
    print(f"per-process overhead of locate (fresh fastest - warm fastest): {gap:.3f} s")
    print(f"  of which the dependency floor {floor:.3f} s, the project's own part "
          f"{gap - floor:.3f} s")
    if "first locate after precompile" in figures:
        n = sum(figures["first locate after precompile"]["kernels_compiled"].values())
        print(f"kernel signatures compiled by the first locate after precompile: {n}")
    _save(rows, figures, a.reps, a.no_cold)


def _floor(data: Path, reps: int, rows: list[list], figures: dict) -> float:
    """Fresh processes that only load the dependencies; the fastest full floor (s)."""
    items = [("python -c pass", "interpreter alone", [sys.executable, "-c", "pass"])]
    for label, pandas in [("dependency floor (imports + one cached kernel)", "import pandas\n"),
                          ("dependency floor without pandas", "")]:
        name = "floor_pandas.py" if pandas else "floor_no_pandas.py"
        (data / name).write_text(FLOOR_CODE.format(pandas=pandas))
        _run([sys.executable, name], data)  # fills numba's cache
        items.append((label, "fresh process", [sys.executable, name]))
    for label, how, cmd in items:
        st = _stat([_run(cmd, data)[0] for _ in range(reps)])
        figures[label] = st
        rows.append([label, how, st["min_s"], st["median_s"]])
    return figures["dependency floor (imports + one cached kernel)"]["min_s"]


def _save(rows: list[list], figures: dict, reps: int, no_cold: bool) -> None:
    """Save the figures; a run without the empty-cache items (``--no-cold``) is a variant,
    so that it never replaces the complete run's figures."""
    title = "Start-up: fresh command-line processes against a warm process"
    notes = [f"fresh-process figures: fastest and median of {reps} calls; warm process: "
             f"calls 2..{reps + 1} of plenoptrack.cli.main in one interpreter",
             "empty cache: NUMBA_CACHE_DIR pointing at a fresh folder"]
    sys.path.insert(0, str(HERE))
    from _results import save, table

    out = save("startup", title=title, script="benchmarks/bench_startup.py",
               tables=[table(title, ["item", "how", "fastest_s", "median_s"], rows)],
               notes=notes, data=figures, variant="no_cold" if no_cold else None)
    print(f"-> {out}")


if __name__ == "__main__":
    main()
