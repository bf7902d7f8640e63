"""Reading a batch's results back: one particles table, the per-frame table, the failures.

:func:`read_particles` returns the particles of every verified part of an output folder
as one DataFrame ordered by frame, with its ``frame`` and ``file`` columns first (the
parts can also be read directly: ``pandas.read_parquet(OUTDIR / "particles")`` or
``dask.dataframe.read_parquet``; temporary files are hidden and never read).
:func:`read_frame_stats` and :func:`read_failures` return ``frame_stats.csv`` and
``failures.csv`` (rebuilt from the parts when a killed run did not write them);
:func:`read_manifest` the manifest.
"""

from __future__ import annotations

import os
from pathlib import Path
from typing import Any

import pandas as pd

from plenoptrack.batch.manifest import FORMAT, MANIFEST
from plenoptrack.batch.parts import (
    FAILURE_COLUMNS,
    FAILURES,
    FRAME_STATS,
    PARTS,
    STAT_COLUMNS,
    failures_table,
    stats_table,
    verify_part,
)
from plenoptrack.errors import PlenoptrackError

__all__ = ["read_failures", "read_frame_stats", "read_manifest", "read_particles"]


def read_manifest(outdir: str | os.PathLike) -> dict[str, Any]:
    """The manifest of a batch output folder.

    Raises
    ------
    PlenoptrackError
        The folder holds no batch manifest.
    """
    from plenoptrack.io import read_json

    path = Path(outdir) / MANIFEST
    if not path.exists():
        raise PlenoptrackError("not a batch output folder (no manifest.json)", outdir)
    doc = read_json(path)
    if not isinstance(doc, dict) or doc.get("format") != FORMAT:
        raise PlenoptrackError(f"not a {FORMAT} manifest", path)
    return doc


def _parts(outdir: Path) -> list[Path]:
    folder = outdir / PARTS
    return sorted(folder.glob("part-*.parquet")) if folder.is_dir() else []


def read_particles(outdir: str | os.PathLike, *, verify: bool = True) -> pd.DataFrame:
    """Every particle of a batch as one table, ordered by frame.

    Parameters
    ----------
    outdir : path
        A batch output folder.
    verify : bool
        Check every part against its record and the manifest (checksums, rows, frames);
        a damaged part is an error (a resumed run redoes it).

    Returns
    -------
    DataFrame
        ``frame``, ``file`` and the particle columns (target frame, mm), ordered by
        frame (rows of one frame in the order ``locate`` gives them), index 0 .. n-1.

    Raises
    ------
    PlenoptrackError
        Not a batch folder, or a damaged part.

    Examples
    --------
    >>> from plenoptrack.batch import read_particles  # doctest: +SKIP
    >>> read_particles("run1").groupby("frame").size()
    """
    import pyarrow.parquet as pq

    outdir = Path(outdir)
    man = read_manifest(outdir)
    tables = []
    for p in _parts(outdir):
        if verify:
            verify_part(p, man["identity"])
        tables.append(pq.read_table(p).to_pandas())
    if not tables:
        return pd.DataFrame({"frame": pd.Series([], dtype="int64"),
                             "file": pd.Series([], dtype=str)})
    nonempty = [t for t in tables if len(t)] or tables[:1]
    out = pd.concat(nonempty, ignore_index=True)
    return out.sort_values("frame", kind="stable").reset_index(drop=True)


def _metas(outdir: Path):
    import pyarrow.parquet as pq

    from plenoptrack.batch.parts import META_KEY, PartMeta

    out = []
    for p in _parts(outdir):
        try:
            raw = (pq.read_schema(p).metadata or {}).get(META_KEY)
            out.append(PartMeta.from_json(raw))
        except Exception:  # noqa: BLE001 - a damaged part records nothing
            continue
    return out


def read_frame_stats(outdir: str | os.PathLike) -> pd.DataFrame:
    """Per-frame counts and seconds of the located frames (:data:`~plenoptrack.batch.
    parts.STAT_COLUMNS`), ordered by frame."""
    outdir = Path(outdir)
    path = outdir / FRAME_STATS
    if path.exists():
        t = pd.read_csv(path, keep_default_na=False, na_values=[""],
                        dtype={"file": str, "worker": str, "warning": str})
        t["warning"] = t["warning"].fillna("")
        return t[STAT_COLUMNS]
    return stats_table(_metas(outdir))


def read_failures(outdir: str | os.PathLike) -> pd.DataFrame:
    """The frames that could not be processed: ``frame, file, error``."""
    outdir = Path(outdir)
    path = outdir / FAILURES
    if path.exists():
        return pd.read_csv(path, dtype={"file": str, "error": str})[FAILURE_COLUMNS]
    return failures_table(_metas(outdir))
