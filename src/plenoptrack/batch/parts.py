"""The parts of a batch: one Parquet file per chunk of frames, written atomically and
verified before a resumed run trusts it.

Chunk ``k`` holds the frames at positions ``k * chunk .. (k + 1) * chunk - 1`` of the
frame list (a fixed grid: a part has the same name and the same frames in every run) and
is written to ``OUTDIR/particles/part-<k>.parquet`` under a temporary name (a hidden
file in the same folder), flushed to disk, then renamed: a part is there whole or not
at all, and ``pandas.read_parquet(OUTDIR / "particles")`` never sees a half-written one.

Every row carries its ``frame`` and ``file``. The file's key-value metadata
(:data:`META_KEY`) holds, as JSON: the format and version, the manifest identity, the
chunk index, its frames, the row count, per-frame counts and seconds (``stats``) and the
frames that failed with their error line (``failures``): the part is the durable record
of every frame of its chunk, located or failed. Data pages carry CRC checksums.

:func:`verify_part` reads a part back completely (checksums verified) and checks it
against its metadata and the manifest; :func:`scan_parts` sorts a folder's parts into
verified ones and the rest (truncated, corrupt, of another run), which a resumed run
redoes.
"""

from __future__ import annotations

import json
import os
import re
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import pandas as pd

from plenoptrack.errors import PlenoptrackError

__all__ = ["FAILURES", "FAILURE_COLUMNS", "FRAME_STATS", "META_KEY", "PARTS", "PartMeta",
           "STAT_COLUMNS", "failures_table", "part_path", "remove_temporaries",
           "scan_parts", "stats_table", "verify_part", "write_part"]

#: Sub-folder of the output folder holding the parts.
PARTS = "particles"
#: Frames that could not be processed: ``frame, file, error``.
FAILURES = "failures.csv"
#: Per-frame counts and seconds of the frames located.
FRAME_STATS = "frame_stats.csv"
#: Parquet metadata key of a part's JSON record.
META_KEY = b"plenoptrack.batch.part"
PART_FORMAT = "plenoptrack.batch.part"
PART_VERSION = 1
FAILURE_COLUMNS = ["frame", "file", "error"]
#: Columns of the per-frame table (``frame_stats.csv``).
STAT_COLUMNS = ["frame", "file", "n_particles", "n_images", "t_read_s", "t_views_s",
                "t_locate_s", "t_s", "cpu_s", "worker", "part", "warning"]
_PART_RE = re.compile(r"^part-(\d+)\.parquet$")


def part_path(outdir: str | os.PathLike, index: int) -> Path:
    """``OUTDIR/particles/part-<index>.parquet`` (six digits at least)."""
    return Path(outdir) / PARTS / f"part-{int(index):06d}.parquet"


@dataclass
class PartMeta:
    """The record a part carries (and the summary its chunk's task returns).

    Attributes
    ----------
    index : int
        Chunk index.
    frames : list of int
        Every frame of the chunk (located or failed).
    rows : int
        Particle rows in the part.
    stats : list of dict
        One per located frame: :data:`STAT_COLUMNS` but ``part``.
    failures : list of dict
        One per failed frame: ``frame``, ``file``, ``error``.
    identity : str
        The manifest identity of the run that wrote it.
    worker : str
        The worker that wrote it.
    peak_rss_mb : float
        Peak resident memory of that worker process when it was written, MiB.
    seconds : float
        Time of the chunk's task, s.
    t_load_s : float
        Of it, loading the inputs on the worker (the worker's first task of the run;
        0 for the others), s.
    """

    index: int
    frames: list[int]
    rows: int
    stats: list[dict[str, Any]] = field(default_factory=list)
    failures: list[dict[str, Any]] = field(default_factory=list)
    identity: str = ""
    worker: str = ""
    peak_rss_mb: float = 0.0
    seconds: float = 0.0
    t_load_s: float = 0.0

    def to_json(self) -> str:
        d = {"format": PART_FORMAT, "version": PART_VERSION, **self.__dict__}
        return json.dumps(d, allow_nan=False, default=str)

    @classmethod
    def from_json(cls, text: bytes | str) -> PartMeta:
        d = json.loads(text)
        if d.get("format") != PART_FORMAT or d.get("version") != PART_VERSION:
            raise ValueError(f"not a {PART_FORMAT} version {PART_VERSION} record")
        return cls(**{k: v for k, v in d.items() if k not in ("format", "version")})


def write_part(outdir: str | os.PathLike, table: pd.DataFrame, meta: PartMeta) -> Path:
    """Write a chunk's particles and record as its part, atomically.

    Parameters
    ----------
    outdir : path
        The output folder (its ``particles`` sub-folder must exist).
    table : DataFrame
        ``frame``, ``file`` and the particle columns, rows of the chunk's frames.
    meta : PartMeta

    Returns
    -------
    Path
        The part written.
    """
    import pyarrow as pa
    import pyarrow.parquet as pq

    from plenoptrack.io import atomic_path

    meta.rows = len(table)
    at = pa.Table.from_pandas(table, preserve_index=False)
    at = at.replace_schema_metadata({**(at.schema.metadata or {}),
                                     META_KEY: meta.to_json().encode()})
    path = part_path(outdir, meta.index)
    with atomic_path(path) as tmp:
        pq.write_table(at, tmp, write_page_checksum=True)
        fd = os.open(tmp, os.O_RDONLY)
        try:
            os.fsync(fd)  # on disk before the rename makes it visible
        finally:
            os.close(fd)
    return path


def verify_part(path: str | os.PathLike, identity: str,
                frames: dict[int, str] | None = None) -> PartMeta:
    """Read a part completely and check it.

    Parameters
    ----------
    path : path
    identity : str
        The manifest identity it must carry.
    frames : dict, optional
        ``frame -> file`` of the chunk it must hold (the frame-list grid).

    Returns
    -------
    PartMeta

    Raises
    ------
    PlenoptrackError
        Naming the part and what is wrong (unreadable, checksum, row count, frames, run).
    """
    import pyarrow.parquet as pq

    path = Path(path)
    try:
        pf = pq.ParquetFile(path, page_checksum_verification=True)
        raw = (pf.schema_arrow.metadata or {}).get(META_KEY)
        if raw is None:
            raise ValueError("no batch record in its metadata")
        meta = PartMeta.from_json(raw)
        table = pf.read()
    except Exception as exc:  # pyarrow raises many types for damaged files
        msg = str(exc).splitlines()[0] if str(exc) else type(exc).__name__
        raise PlenoptrackError(f"unreadable part: {msg}", path) from None
    if meta.identity != identity:
        raise PlenoptrackError("part of another batch (manifest identity differs)", path)
    if table.num_rows != meta.rows:
        raise PlenoptrackError(f"holds {table.num_rows} rows, its record says {meta.rows}",
                               path)
    have = set(meta.frames)
    listed = {int(s["frame"]) for s in meta.stats} | {int(f["frame"]) for f in meta.failures}
    if listed != have:
        raise PlenoptrackError("its record does not account for every frame of its chunk",
                               path)
    if frames is not None and have != set(frames):
        raise PlenoptrackError(f"holds frames {sorted(have)[:3]}..., its chunk is "
                               f"{sorted(frames)[:3]}...", path)
    if table.num_rows:
        fr = table.column("frame").to_pylist()
        bad = set(fr) - {int(s["frame"]) for s in meta.stats}
        if bad:
            raise PlenoptrackError(f"rows of frame {min(bad)} which its record does not list "
                                   f"as located", path)
        if frames is not None:
            fi = table.column("file").to_pylist()
            if any(frames[a] != b for a, b in zip(fr, fi, strict=True)):
                raise PlenoptrackError("a row names another file than its frame's", path)
    return meta


def scan_parts(outdir: str | os.PathLike, identity: str,
               chunks: dict[int, dict[int, str]]) -> tuple[dict[int, PartMeta],
                                                           list[tuple[Path, str]]]:
    """The verified parts of a folder, and the others with the reason.

    Parameters
    ----------
    outdir : path
    identity : str
        The manifest identity.
    chunks : dict
        ``chunk index -> {frame: file}`` of the frame-list grid.

    Returns
    -------
    done : dict
        Chunk index -> record of its verified part.
    bad : list of (Path, str)
        Parts not trusted (damaged, of another run, of no chunk of the grid) and why.
    """
    done: dict[int, PartMeta] = {}
    bad: list[tuple[Path, str]] = []
    folder = Path(outdir) / PARTS
    if not folder.is_dir():
        return done, bad
    for p in sorted(folder.iterdir()):
        m = _PART_RE.match(p.name)
        if m is None:
            continue
        k = int(m.group(1))
        if k not in chunks:
            bad.append((p, "no chunk of this frame list has that index"))
            continue
        try:
            meta = verify_part(p, identity, chunks[k])
        except PlenoptrackError as exc:
            bad.append((p, exc.reason))
            continue
        if meta.index != k:
            bad.append((p, f"its record is of chunk {meta.index}"))
            continue
        done[k] = meta
    return done, bad


def remove_temporaries(outdir: str | os.PathLike) -> int:
    """Remove the temporary files of parts a killed run was writing; their count."""
    folder = Path(outdir) / PARTS
    n = 0
    if folder.is_dir():
        for p in folder.glob(".part-*"):
            try:
                p.unlink()
                n += 1
            except FileNotFoundError:  # renamed meanwhile by a late writer
                pass
    return n


def stats_table(metas: list[PartMeta]) -> pd.DataFrame:
    """Per-frame counts and seconds of the located frames, ordered by frame."""
    rows = [{**s, "part": m.index} for m in metas for s in m.stats]
    t = pd.DataFrame(rows, columns=STAT_COLUMNS)
    return t.sort_values("frame", kind="stable").reset_index(drop=True)


def failures_table(metas: list[PartMeta],
                   extra: list[dict[str, Any]] | None = None) -> pd.DataFrame:
    """The failed frames of the parts (and ``extra`` ones), ordered by frame."""
    rows = [f for m in metas for f in m.failures] + list(extra or [])
    t = pd.DataFrame(rows, columns=FAILURE_COLUMNS)
    return t.sort_values("frame", kind="stable").reset_index(drop=True)
