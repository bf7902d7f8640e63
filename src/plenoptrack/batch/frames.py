"""The frames of a batch: a CSV list, a folder or a glob -> one ordered frame list.

A batch processes a list of raw frames given in one of these forms (``FRAMES`` of
``plenoptrack batch``):

* a **CSV file** with a ``file`` column: paths relative to the CSV's folder (or
  absolute), one frame per row, in the row order; an optional ``frame`` column gives
  each row's frame index (unique integers >= 0, default the row number);
* a **folder**: every image file directly in it (``.tif``, ``.tiff``, ``.png``,
  ``.bmp``, ``.jpg``, ``.jpeg``, ``.npy``; hidden files aside), in natural name order
  (``frame_9.tif`` before ``frame_10.tif``); ``file`` is the name inside the folder;
* a **glob** (``frames/*.tif``, ``**`` recursive): the matching files in natural order;
  ``file`` is the path as matched;
* several paths (a glob the shell expanded): these files (or globs) in the order given.

The list is a DataFrame with columns ``frame`` (int64, the index every output row
carries), ``file`` (str, as above: what the outputs name the frame by) and ``path`` (str,
the absolute path the workers read). Files are not opened here: a missing or unreadable
frame is a failure of that frame (``failures.csv``), not of the batch.
"""

from __future__ import annotations

import glob
import hashlib
import os
import re
from collections.abc import Sequence
from pathlib import Path

import pandas as pd

from plenoptrack.errors import PlenoptrackError

__all__ = ["IMAGE_SUFFIXES", "frame_list", "frames_digest"]

#: File name endings a folder of frames is read for (the formats of ``io.read_image``).
IMAGE_SUFFIXES = (".tif", ".tiff", ".png", ".bmp", ".jpg", ".jpeg", ".npy")

_GLOB_CHARS = re.compile(r"[*?\[]")


def _natural_key(name: str) -> list:
    """Sort key putting ``frame_9`` before ``frame_10`` (digit runs compared as numbers)."""
    return [int(t) if t.isdigit() else t.lower() for t in re.split(r"(\d+)", name)]


def _from_csv(path: Path) -> pd.DataFrame:
    try:
        table = pd.read_csv(path, dtype={"file": str})
    except Exception as exc:
        raise PlenoptrackError(f"cannot read the frame list: {exc}", path) from None
    if "file" not in table.columns:
        raise PlenoptrackError("a frame list needs a 'file' column (paths relative to it)",
                               path)
    if len(table) == 0:
        raise PlenoptrackError("the frame list names no frame", path)
    files = table["file"]
    if files.isna().any() or (files.str.strip() == "").any():
        row = int(files.isna().to_numpy().argmax()) if files.isna().any() else int(
            (files.str.strip() == "").to_numpy().argmax())
        raise PlenoptrackError(f"row {row + 1} has an empty 'file'", path)
    if "frame" in table.columns:
        fr = pd.to_numeric(table["frame"], errors="coerce")
        if fr.isna().any() or (fr % 1 != 0).any() or (fr < 0).any():
            raise PlenoptrackError("the 'frame' column must hold integers >= 0", path)
        if fr.duplicated().any():
            dup = int(fr[fr.duplicated()].iloc[0])
            raise PlenoptrackError(f"frame {dup} is listed twice", path)
        frames = fr.astype("int64").to_numpy()
    else:
        frames = range(len(table))
    base = path.resolve().parent
    abs_paths = [str(Path(f) if Path(f).is_absolute() else (base / f)) for f in files]
    return pd.DataFrame({"frame": frames, "file": files.astype(str).to_numpy(),
                         "path": abs_paths})


def _from_files(files: list[str], names: list[str]) -> pd.DataFrame:
    return pd.DataFrame({"frame": range(len(files)), "file": names,
                         "path": [str(Path(f).resolve()) for f in files]})


def _glob(pattern: str) -> list[str]:
    hits = [p for p in glob.glob(pattern, recursive=True) if os.path.isfile(p)]
    return sorted(hits, key=_natural_key)


def frame_list(frames: str | os.PathLike | Sequence[str | os.PathLike]) -> pd.DataFrame:
    """The ordered frame list of a batch.

    Parameters
    ----------
    frames : path, glob or sequence of them
        A CSV file with a ``file`` column, a folder of images, a glob pattern, or several
        files / patterns (module docstring).

    Returns
    -------
    DataFrame
        ``frame`` (int64), ``file`` (str), ``path`` (str, absolute), ordered by position.

    Raises
    ------
    PlenoptrackError
        When the source does not exist, names no frame, or a CSV is malformed.

    Examples
    --------
    >>> import tempfile, pathlib
    >>> d = pathlib.Path(tempfile.mkdtemp())
    >>> for name in ("f_10.tif", "f_9.tif"):
    ...     _ = (d / name).write_bytes(b"")
    >>> frame_list(d)[["frame", "file"]].to_dict("list")
    {'frame': [0, 1], 'file': ['f_9.tif', 'f_10.tif']}
    """
    if isinstance(frames, str | os.PathLike):
        frames = [frames]
    items = [str(f) for f in frames]
    if not items:
        raise PlenoptrackError("no frames given")
    if len(items) == 1:
        src = items[0]
        p = Path(src)
        if p.is_file() and p.suffix.lower() == ".csv":
            out = _from_csv(p)
        elif p.is_dir():
            names = sorted((q.name for q in p.iterdir() if q.is_file()
                            and not q.name.startswith(".")
                            and q.suffix.lower() in IMAGE_SUFFIXES), key=_natural_key)
            if not names:
                raise PlenoptrackError(f"the folder holds no image file "
                                       f"({', '.join(IMAGE_SUFFIXES)})", p)
            out = _from_files([str(p / n) for n in names], names)
        elif _GLOB_CHARS.search(src):
            hits = _glob(src)
            if not hits:
                raise PlenoptrackError("no file matches the pattern", src)
            out = _from_files(hits, hits)
        elif p.is_file():
            out = _from_files([src], [src])
        else:
            raise PlenoptrackError("no such file or folder", src)
    else:
        files: list[str] = []
        for src in items:
            if _GLOB_CHARS.search(src) and not Path(src).exists():
                hits = _glob(src)
                if not hits:
                    raise PlenoptrackError("no file matches the pattern", src)
                files.extend(hits)
            else:
                files.append(src)
        out = _from_files(files, files)
    out["frame"] = out["frame"].astype("int64")
    return out.reset_index(drop=True)


def frames_digest(frames: pd.DataFrame) -> str:
    """SHA-256 of a frame list's ``frame`` and ``file`` columns (its identity in the
    manifest: the same names in the same order, wherever the data folder now lies)."""
    h = hashlib.sha256()
    for fr, fi in zip(frames["frame"].to_numpy(), frames["file"], strict=True):
        h.update(f"{int(fr)}\t{fi}\n".encode())
    return h.hexdigest()
