"""What a batch report shows, read from an output folder.

:func:`load_report_data` reads a batch output folder (:mod:`plenoptrack.batch`): the
manifest, the particles of every part, the per-frame table, the failures, and -- when
there is one -- a tracks table (``tracks.parquet`` or ``tracks.csv`` in the folder, or
given: the columns of ``plenoptrack track``, at least ``particle, frame, x_mm, y_mm,
z_mm``; velocities ``u_mm_s, v_mm_s, w_mm_s`` and ``t_s`` when present).
"""

from __future__ import annotations

import os
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import pandas as pd

from plenoptrack.errors import PlenoptrackError

__all__ = ["TRACK_FILES", "ReportData", "load_report_data"]

#: Tracks tables looked for in the output folder, in this order.
TRACK_FILES = ("tracks.parquet", "tracks.csv")
_TRACK_NEEDS = ("particle", "frame", "x_mm", "y_mm", "z_mm")


@dataclass
class ReportData:
    """The contents of a report.

    Attributes
    ----------
    outdir : Path
    manifest : dict
    particles : DataFrame
        ``frame``, ``file`` and the particle columns (mm).
    stats : DataFrame
        Per located frame: counts and seconds (``frame_stats.csv``).
    failures : DataFrame
        ``frame, file, error``.
    tracks : DataFrame or None
    tracks_path : Path or None
    """

    outdir: Path
    manifest: dict[str, Any]
    particles: pd.DataFrame
    stats: pd.DataFrame
    failures: pd.DataFrame
    tracks: pd.DataFrame | None = None
    tracks_path: Path | None = None

    @property
    def n_frames(self) -> int:
        """Frames of the batch's frame list."""
        return int(self.manifest.get("frames", {}).get("count", 0))


def _read_tracks(path: Path) -> pd.DataFrame:
    from plenoptrack.io import read_table

    t = read_table(path)
    missing = [c for c in _TRACK_NEEDS if c not in t.columns]
    if missing:
        raise PlenoptrackError(f"a tracks table needs the columns {', '.join(_TRACK_NEEDS)};"
                               f" missing {', '.join(missing)}", path)
    return t


def load_report_data(outdir: str | os.PathLike,
                     tracks: str | os.PathLike | None = None) -> ReportData:
    """Read a batch output folder for :func:`plenoptrack.report.write_report`.

    Parameters
    ----------
    outdir : path
        A batch output folder.
    tracks : path, optional
        A tracks table (default: ``tracks.parquet`` / ``tracks.csv`` in ``outdir`` when
        there is one).

    Returns
    -------
    ReportData

    Raises
    ------
    PlenoptrackError
        Not a batch folder, a damaged part, or a tracks table without the columns.
    """
    from plenoptrack.batch import read_failures, read_frame_stats, read_manifest, read_particles

    outdir = Path(outdir)
    if not outdir.is_dir():
        raise PlenoptrackError("no such folder", outdir)
    man = read_manifest(outdir)
    tpath = None
    if tracks is not None:
        tpath = Path(tracks)
    else:
        tpath = next((outdir / n for n in TRACK_FILES if (outdir / n).is_file()), None)
    return ReportData(outdir=outdir, manifest=man, particles=read_particles(outdir),
                      stats=read_frame_stats(outdir), failures=read_failures(outdir),
                      tracks=None if tpath is None else _read_tracks(tpath),
                      tracks_path=tpath)
