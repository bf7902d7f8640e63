"""The target manifest: which dot-card images were taken at which depths.

A manifest is a CSV ``file,z_mm[,dots]`` (paths relative to it). ``z_mm`` may be left
out when the file names carry the depth (``card_z+05.00mm.tif``); an optional ``dots``
column names a per-dot table ``i, j, X_mm, Y_mm, Z_mm`` for non-planar targets (the globe
of Hall (2019)).

References
----------
.. [1] E. M. Hall, Development and uncertainty characterization of 3D particle location
   from refocused and perspective shifted plenoptic images, PhD dissertation, Auburn
   University, 2019.
"""

from __future__ import annotations

import re
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import pandas as pd

from plenoptrack.errors import PlenoptrackError
from plenoptrack.io import read_table

__all__ = ["TargetImage", "read_manifest", "z_from_filename"]

_Z_RE = re.compile(r"_z([+-]?\d+(?:\.\d+)?)mm", re.IGNORECASE)


@dataclass(frozen=True)
class TargetImage:
    """One calibration image: its file, the card depth and optional per-dot positions."""

    path: Path
    z_mm: float | None
    dots: pd.DataFrame | None = None  #: i, j, X_mm, Y_mm, Z_mm (non-planar targets)
    image: np.ndarray | None = None  #: the image itself, when it is not read from ``path``


def read_manifest(path: str | Path) -> list[TargetImage]:
    """Read a target manifest (CSV ``file,z_mm[,dots]``; paths relative to the manifest).

    ``z_mm`` may be empty or absent when every file name carries the depth
    (``..._z+05.00mm.tif``); a ``dots`` entry names a CSV/Parquet table with columns
    ``i, j, X_mm, Y_mm, Z_mm`` giving the known position of every dot of a non-planar
    target (the globe of Hall (2019)); its ``Z_mm`` then replaces the card depth.
    """
    path = Path(path)
    table = read_table(path)
    if "file" not in table.columns:
        raise PlenoptrackError("manifest needs a 'file' column (and z_mm, or depths in the "
                               "file names such as card_z+05.00mm.tif)", path)
    base = path.parent
    out = []
    for k, row in table.iterrows():
        f = base / str(row["file"])
        z = row.get("z_mm", np.nan)
        z = float(z) if z is not None and str(z).strip() not in ("", "nan") else np.nan
        if not np.isfinite(z):
            z = z_from_filename(str(row["file"]))
        dots = None
        if "dots" in table.columns and isinstance(row["dots"], str) and row["dots"].strip():
            dpath = base / row["dots"].strip()
            dots = read_table(dpath)
            need = {"i", "j", "X_mm", "Y_mm", "Z_mm"}
            if not need <= set(dots.columns):
                raise PlenoptrackError(f"per-dot table needs columns {sorted(need)}", dpath)
        if z is None and dots is None:
            raise PlenoptrackError(f"row {k + 2}: no z_mm for {row['file']} (give z_mm or a "
                                   f"file name with _z<depth>mm)", path)
        if not f.exists():
            raise PlenoptrackError(f"row {k + 2}: target image {row['file']} does not exist",
                                   path)
        out.append(TargetImage(f, z, dots))
    if not out:
        raise PlenoptrackError("manifest lists no target images", path)
    return out


def z_from_filename(name: str) -> float | None:
    """Card depth from a file name such as ``dots_z-05.00mm.tif`` (mm), or None."""
    m = _Z_RE.findall(Path(name).name)
    return float(m[-1]) if m else None
