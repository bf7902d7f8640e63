"""Saving benchmark figures as JSON (``benchmarks/results/NAME.json``).

Every benchmark script that reports figures saves them with :func:`save`, once at its end:
a title, the tables it printed (:func:`table`: caption, columns with units in their names,
rows of plain numbers and strings), notes (the conditions: rig, frames, seeds, flags), the
raw per-run figures (``data``), the command line, and where and when it ran.
``benchmarks/make_docs.py`` writes ``docs/benchmarks.md`` from these files, so the
published figures are always those of the last run of each script.

A run that measures less than the script's complete run (``--quick``, ``--small``,
``--skip-large``, a subset of sizes, methods or rigs) or under other conditions
(``--rays``) passes a ``variant`` and is saved to ``NAME_VARIANT.json`` instead, so that
it never overwrites the complete run's figures; both are rendered, the variant labelled.
"""

from __future__ import annotations

import json
import math
import os
import platform
import subprocess
import sys
from datetime import UTC, datetime
from pathlib import Path
from typing import Any

RESULTS = Path(__file__).resolve().parent / "results"


def machine() -> dict[str, Any]:
    """The machine and software a figure was measured on."""
    import numba
    import numpy

    import plenoptrack

    try:
        commit = subprocess.run(["git", "rev-parse", "--short", "HEAD"], capture_output=True,
                                text=True, cwd=Path(__file__).parent, check=False).stdout.strip()
    except OSError:
        commit = ""
    mem = None
    try:
        with open("/proc/meminfo") as fh:
            mem = round(int(fh.readline().split()[1]) / 2**20, 1)
    except OSError:
        pass
    return {"cpus": os.cpu_count(), "memory_gib": mem, "machine": platform.machine(),
            "python": sys.version.split()[0], "numpy": numpy.__version__,
            "numba": numba.__version__, "plenoptrack": plenoptrack.__version__,
            "commit": commit}


def speed_probe(repeats: int = 3) -> float:
    """Seconds of a fixed single-threaded workload (a Python loop and a small matrix
    product; the fastest of ``repeats``): how fast the machine is at this moment. On a
    shared 2-core machine the same code runs up to 2.5x slower at one moment than at
    another, so benchmarks record this beside their times to make runs comparable."""
    import time

    import numpy as np

    a = np.random.default_rng(0).random((300, 300))
    best = math.inf
    for _ in range(repeats):
        t = time.perf_counter()
        s = 0
        for i in range(300_000):
            s += i
        for _ in range(20):
            a = np.tanh(a @ a / 300.0)
        best = min(best, time.perf_counter() - t)
    return best


def table(caption: str, columns: list[str], rows: list[list[Any]]) -> dict[str, Any]:
    """One table of figures (rows of plain numbers and strings)."""
    return {"caption": caption, "columns": list(columns), "rows": [list(r) for r in rows]}


def sig(x: Any, digits: int = 3) -> float | None:
    """``x`` rounded to ``digits`` significant digits (None for NaN, inf or None)."""
    if x is None:
        return None
    x = float(x)
    if not math.isfinite(x):
        return None
    return float(f"{x:.{digits}g}")


def rnd(x: Any, decimals: int = 3) -> float | None:
    """``x`` rounded to ``decimals`` decimals (None for NaN, inf or None)."""
    if x is None:
        return None
    x = float(x)
    return round(x, decimals) if math.isfinite(x) else None


def variant(*parts: str | None) -> str | None:
    """The variant name of a partial run: its non-empty ``parts`` joined by ``_``."""
    name = "_".join(p for p in parts if p)
    return name or None


def plain(obj: Any) -> Any:
    """A JSON-ready copy of ``obj``: numpy scalars and arrays as Python numbers and lists,
    tuples as lists, mappings with string keys, NaN and infinities as None."""
    if isinstance(obj, dict):
        return {str(k): plain(v) for k, v in obj.items()}
    if isinstance(obj, list | tuple):
        return [plain(v) for v in obj]
    if hasattr(obj, "tolist"):  # numpy scalar or array
        return plain(obj.tolist())
    if isinstance(obj, float) and not math.isfinite(obj):
        return None
    if obj is None or isinstance(obj, bool | int | float | str):
        return obj
    return str(obj)


def save(name: str, *, title: str, script: str, tables: list[dict[str, Any]],
         notes: list[str] | None = None, data: dict[str, Any] | None = None,
         variant: str | None = None) -> Path:
    """Write ``benchmarks/results/<name>.json`` (``<name>_<variant>.json`` for a partial
    run, see the module docstring) atomically and return its path."""
    RESULTS.mkdir(exist_ok=True)
    doc = {"benchmark": name, "variant": variant, "title": title, "script": script,
           "argv": sys.argv[1:], "created": datetime.now(UTC).isoformat(timespec="seconds"),
           "machine": machine(), "tables": plain(tables), "notes": notes or [],
           "data": plain(data or {})}
    path = RESULTS / (f"{name}_{variant}.json" if variant else f"{name}.json")
    tmp = path.with_suffix(".json.part")
    tmp.write_text(json.dumps(doc, indent=2) + "\n")
    os.replace(tmp, path)
    return path
