"""A sequence of particle tables, read into one table ordered by frame.

A sequence is given as

* one DataFrame with a ``frame`` column (a DataFrame without one is a single frame 0);
* a list of DataFrames, one per frame (frame = position in the list);
* a file (CSV / Parquet, one table with a ``frame`` column), a folder of such files, or a
  list of files. Files whose tables all have a ``frame`` column are parts of one table
  and are concatenated (a batch's output); files without one are one frame each, in the
  order given (a folder's files in natural order of their names: ``f2`` before ``f10``).
  A mixture is refused. The output folder of ``plenoptrack batch`` (its
  ``manifest.json`` and ``particles/`` parts) is read as one table
  (:func:`plenoptrack.batch.read_particles`).

Every table needs ``x_mm, y_mm, z_mm`` (the locate outputs, ``docs/calibration-and-
location.md``); other columns are carried along. Frame times are ``frame * dt_s``
unless the tables carry ``t_s``, which must then be the same for every row of a frame
and increase with the frame number.
"""

from __future__ import annotations

import os
import re
from collections.abc import Sequence as SequenceABC
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import pandas as pd

from plenoptrack.errors import PlenoptrackError

__all__ = ["POSITION", "Sequence", "read_sequence"]

#: The position columns every particle table has, mm.
POSITION = ("x_mm", "y_mm", "z_mm")

_TABLE_SUFFIXES = (".csv", ".parquet")


@dataclass
class Sequence:
    """Detections of a whole sequence, ordered by frame.

    Attributes
    ----------
    table : DataFrame
        Every detection, rows ordered by frame (the order within a frame kept), with
        integer ``frame`` and ``t_s`` (s) columns.
    frame_no : ndarray of int (F,)
        The frame numbers, increasing (frames without detections are absent).
    starts : ndarray of int (F + 1,)
        Rows ``starts[k]:starts[k + 1]`` of ``table`` are frame ``frame_no[k]``.
    t_frame : ndarray (F,)
        Time of each frame, s.
    """

    table: pd.DataFrame
    frame_no: np.ndarray
    starts: np.ndarray
    t_frame: np.ndarray

    @property
    def positions(self) -> np.ndarray:
        """Detections as a C-contiguous float64 array (N, 3), mm."""
        return np.ascontiguousarray(self.table[list(POSITION)].to_numpy(np.float64))


def _natural_key(path: Path) -> list[Any]:
    return [int(s) if s.isdigit() else s.lower() for s in re.split(r"(\d+)", path.name)]


def _is_path(obj: Any) -> bool:
    return isinstance(obj, str | os.PathLike)


def _read(path: Path) -> pd.DataFrame:
    from plenoptrack.io import read_table

    return read_table(path)


def _expand(frames: Any) -> list[tuple[pd.DataFrame, str | None]]:
    """The tables of ``frames`` with the file each comes from (None: in memory)."""
    if isinstance(frames, pd.DataFrame):
        return [(frames, None)]
    if _is_path(frames):
        path = Path(frames)
        if path.is_dir():
            if (path / "manifest.json").is_file() and (path / "particles").is_dir():
                from plenoptrack.batch import read_particles  # a batch's output folder

                return [(read_particles(path), str(path))]
            files = sorted((p for p in path.iterdir()
                            if p.suffix.lower() in _TABLE_SUFFIXES and p.is_file()
                            and not p.name.startswith(".")), key=_natural_key)
            if not files:
                raise PlenoptrackError("folder holds no .csv or .parquet tables", path)
            return [(_read(p), str(p)) for p in files]
        return [(_read(path), str(path))]
    if isinstance(frames, SequenceABC) and not isinstance(frames, str | bytes):
        out = []
        for item in frames:
            if isinstance(item, pd.DataFrame):
                out.append((item, None))
            elif _is_path(item):
                if Path(item).is_dir():
                    raise PlenoptrackError("a folder in a list of frames: give the folder "
                                           "alone, or its files", item)
                out.append((_read(Path(item)), str(item)))
            else:
                raise PlenoptrackError(f"frames must be DataFrames or table files, got "
                                       f"{type(item).__name__}")
        return out
    raise PlenoptrackError(f"frames must be a DataFrame, a list of DataFrames, a table file "
                           f"or a folder of them, got {type(frames).__name__}")


def _check_columns(table: pd.DataFrame, src: str | None, k: int) -> None:
    where = src if src is not None else None
    label = "" if src is not None else f"frame table {k}: "
    missing = [c for c in POSITION if c not in table.columns]
    if missing:
        raise PlenoptrackError(f"{label}missing column(s) {', '.join(missing)} (a particle "
                               "table needs x_mm, y_mm, z_mm)", where)
    for c in POSITION:
        if not pd.api.types.is_numeric_dtype(table[c]):
            raise PlenoptrackError(f"{label}column {c} is not numeric", where)
    pos = table[list(POSITION)].to_numpy(np.float64)
    bad = ~np.isfinite(pos).all(axis=1)
    if bad.any():
        raise PlenoptrackError(f"{label}{int(bad.sum())} row(s) without a finite position "
                               f"(first: row {int(np.argmax(bad))})", where)


def _frame_column(table: pd.DataFrame, src: str | None) -> np.ndarray:
    f = table["frame"]
    if not pd.api.types.is_numeric_dtype(f):
        raise PlenoptrackError("column frame is not numeric", src)
    v = f.to_numpy()
    if v.dtype.kind == "f":
        if not np.isfinite(v).all() or (v != np.round(v)).any():
            raise PlenoptrackError("column frame must hold whole frame numbers", src)
    return v.astype(np.int64)


def read_sequence(frames: Any, *, dt_s: float = 1.0) -> Sequence:
    """Read a sequence of particle tables (module docstring) into one table.

    Parameters
    ----------
    frames : DataFrame, list of DataFrames, path, or list of paths
        The sequence.
    dt_s : float
        Time between frames, s (when the tables have no ``t_s`` column).

    Returns
    -------
    Sequence

    Raises
    ------
    PlenoptrackError
        A missing or unreadable table, missing position columns, non-finite positions,
        non-integer frame numbers, a ``t_s`` that varies within a frame or does not
        increase; the message names the file.

    Examples
    --------
    >>> import pandas as pd
    >>> seq = read_sequence([pd.DataFrame({"x_mm": [0.0], "y_mm": [0.0], "z_mm": [0.0]}),
    ...                      pd.DataFrame({"x_mm": [0.1], "y_mm": [0.0], "z_mm": [0.0]})],
    ...                     dt_s=0.5)
    >>> seq.frame_no.tolist(), seq.t_frame.tolist()
    ([0, 1], [0.0, 0.5])
    """
    items = _expand(frames)
    for k, (tab, src) in enumerate(items):
        _check_columns(tab, src, k)
    has_frame = [("frame" in tab.columns) for tab, _ in items]
    if len(items) > 1 and any(has_frame) and not all(has_frame):
        src = next((s for (_, s), h in zip(items, has_frame, strict=True) if h), None)
        raise PlenoptrackError("some tables have a frame column and some do not: give "
                               "one table per frame (no frame column) or parts of one "
                               "table (all with a frame column)", src)
    src_of_all = items[0][1] if len(items) == 1 else None
    if all(has_frame):
        fr = [_frame_column(tab, src) for tab, src in items]
        table = items[0][0] if len(items) == 1 else pd.concat(
            [t for t, _ in items], ignore_index=True)
        frame = fr[0] if len(fr) == 1 else np.concatenate(fr)
    else:
        table = items[0][0] if len(items) == 1 else pd.concat(
            [t for t, _ in items], ignore_index=True)
        frame = np.repeat(np.arange(len(items), dtype=np.int64),
                          [len(t) for t, _ in items])
    if len(frame) and (np.diff(frame) < 0).any():
        order = np.argsort(frame, kind="stable")
        table = table.take(order)
        frame = frame[order]
    table = table.reset_index(drop=True)
    if len(frame):
        cut = np.flatnonzero(np.diff(frame)) + 1
        starts = np.concatenate([[0], cut, [len(frame)]]).astype(np.int64)
        frame_no = frame[starts[:-1]]
    else:
        starts, frame_no = np.zeros(1, np.int64), np.zeros(0, np.int64)
    if "t_s" in table.columns:
        t = table["t_s"].to_numpy(np.float64)
        t_frame = t[starts[:-1]]
        if not np.isfinite(t).all() or (t != np.repeat(t_frame, np.diff(starts))).any():
            raise PlenoptrackError("column t_s must be finite and the same for every row of "
                                   "a frame", src_of_all)
        if (np.diff(t_frame) <= 0).any():
            raise PlenoptrackError("column t_s must increase with the frame number",
                                   src_of_all)
    else:
        t_frame = frame_no * float(dt_s)
    table = table.assign(frame=frame, t_s=np.repeat(t_frame, np.diff(starts)))
    return Sequence(table, frame_no, starts, t_frame)
