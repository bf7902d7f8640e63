"""Saving benchmark figures as JSON (``benchmarks/results/NAME.json``).

Every benchmark script that reports figures saves them with :func:`save`: a title, the
tables it printed (caption, columns, rows) and notes, plus where and when it ran.
``benchmarks/make_docs.py`` writes ``docs/benchmarks.md`` from these files, so the
published figures are always those of the last run of each script.
"""

from __future__ import annotations

import json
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


def table(caption: str, columns: list[str], rows: list[list[Any]]) -> dict[str, Any]:
    """One table of figures (rows of plain numbers and strings)."""
    return {"caption": caption, "columns": list(columns), "rows": [list(r) for r in rows]}


def save(name: str, *, title: str, script: str, tables: list[dict[str, Any]],
         notes: list[str] | None = None, data: dict[str, Any] | None = None) -> Path:
    """Write ``benchmarks/results/<name>.json`` (atomically) and return its path."""
    RESULTS.mkdir(exist_ok=True)
    doc = {"benchmark": name, "title": title, "script": script,
           "created": datetime.now(UTC).isoformat(timespec="seconds"),
           "machine": machine(), "tables": tables, "notes": notes or [], "data": data or {}}
    path = RESULTS / f"{name}.json"
    tmp = path.with_suffix(".json.part")
    tmp.write_text(json.dumps(doc, indent=2) + "\n")
    os.replace(tmp, path)
    return path
