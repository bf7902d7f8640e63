"""Reading and validating images, and writing outputs atomically.

Images are returned as 2-D ``float32`` arrays of raw counts, indexed ``[row, column]``
(``y_px``, ``x_px``); uncompressed files are memory-mapped copy-on-write, not copied
(:func:`read_image`). Every reader error is a :class:`~plenoptrack.errors.PlenoptrackError`
naming the file. Every writer writes to a temporary file in the destination folder and
renames it into place, so a failure never leaves a half-written output behind and never
destroys an existing file.
"""

from __future__ import annotations

import contextlib
import json
import os
import tempfile
import warnings
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import numpy as np
import pandas as pd

from plenoptrack.errors import PlenoptrackError

IMAGE_SUFFIXES = (".tif", ".tiff", ".png", ".bmp", ".jpg", ".jpeg", ".npy")


def _to_mono(arr: np.ndarray, path: Path) -> np.ndarray:
    """Convert an (H, W, C) colour array to grey, warning the user."""
    if arr.ndim == 3 and arr.shape[-1] in (3, 4):
        warnings.warn(
            f"{path}: colour image ({arr.shape[-1]} channels) converted to grey "
            "(Rec. 601 luma); plenoptic processing expects a monochrome sensor",
            stacklevel=3,
        )
        rgb = arr[..., :3].astype(np.float32)
        return rgb @ np.array([0.299, 0.587, 0.114], dtype=np.float32)
    if arr.ndim == 3 and arr.shape[-1] == 2:  # grey + alpha
        return arr[..., 0]
    if arr.ndim == 3 and arr.shape[0] == 1:
        return arr[0]
    raise PlenoptrackError(
        f"expected a single 2-D monochrome image, found an array of shape {arr.shape}", path
    )


def read_image(path: str | os.PathLike, *, keep_counts: bool = False) -> np.ndarray:
    """Read a monochrome image as raw counts.

    Parameters
    ----------
    path : str or PathLike
        TIFF (8/12/16/32-bit integer or float), PNG, BMP, JPEG or ``.npy`` file.
    keep_counts : bool
        Return 8- and 16-bit unsigned integer images as they are stored (uint8 /
        uint16) instead of converting them to float32: the light-field decoding samples
        them directly (:func:`plenoptrack.lightfield.decode.sample_image`), with no
        float copy of the frame (a 29 MP 16-bit frame: 58 MB instead of 116 MB more).
        Other pixel types are float32 either way.

    Returns
    -------
    image : ndarray of float32 (or uint8 / uint16 with ``keep_counts``), shape (H, W)
        Counts, indexed ``[y_px, x_px]`` (row, column). Colour images are converted
        to grey with a warning.

    Notes
    -----
    Uncompressed TIFF and ``.npy`` files whose pixels are already of the returned type
    are memory-mapped copy-on-write rather than read into fresh memory: the pixels come
    straight from the operating system's file cache (a 29 MP float32 frame: 0.04 s
    instead of 0.19 s), and writing to the array never changes the file. Other files
    are decoded into memory. A mapped file must not be truncated while its image is in
    use.

    Raises
    ------
    PlenoptrackError
        If the file is missing, unreadable, truncated or corrupt, not 2-D, empty,
        or holds NaN/Inf values.
    """
    path = Path(path)
    if not path.exists():
        raise PlenoptrackError("no such file", path)
    if path.is_dir():
        raise PlenoptrackError("is a directory, expected an image file", path)
    suffix = path.suffix.lower()
    try:
        if suffix in (".tif", ".tiff"):
            import logging

            import tifffile

            log = logging.getLogger("tifffile")
            level = log.level
            log.setLevel(logging.CRITICAL)  # corrupt files: our one-line error says it
            try:
                try:
                    arr = tifffile.memmap(path, mode="c")
                except (ValueError, OSError):  # compressed, tiled, packed bits, or a
                    arr = tifffile.imread(path)  # file system that cannot map: decode it
            finally:
                log.setLevel(level)
        elif suffix == ".npy":
            try:
                arr = np.load(path, mmap_mode="c", allow_pickle=False)
            except OSError:  # a file system that cannot map
                arr = np.load(path, allow_pickle=False)
        else:
            from PIL import Image

            with Image.open(path) as im:
                im.load()
                if im.mode in ("I;16", "I;16B", "I;16L", "I", "F", "L", "LA", "RGB", "RGBA"):
                    arr = np.asarray(im)
                else:
                    arr = np.asarray(im.convert("RGB"))
    except PlenoptrackError:
        raise
    except Exception as exc:  # tifffile/Pillow raise many types for corrupt data
        msg = str(exc).splitlines()[0] if str(exc) else type(exc).__name__
        raise PlenoptrackError(f"cannot read image (truncated or corrupt?): {msg}", path) from None
    arr = np.asarray(arr)
    if not arr.dtype.isnative:  # a big-endian file mapped as stored
        arr = arr.astype(arr.dtype.newbyteorder("="))
    if arr.size == 0:
        raise PlenoptrackError("cannot read image (truncated or corrupt?): no pixel data", path)
    if arr.dtype == bool:
        arr = arr.astype(np.uint8)
    if arr.dtype.kind not in "uif":
        raise PlenoptrackError(f"unsupported pixel type {arr.dtype}", path)
    if arr.ndim != 2:
        arr = _to_mono(arr, path)
    if arr.size == 0 or min(arr.shape) < 2:
        raise PlenoptrackError(f"image is empty (shape {arr.shape})", path)
    if keep_counts and arr.dtype in (np.uint8, np.uint16):
        return np.ascontiguousarray(arr)
    out = arr.astype(np.float32, copy=False)
    if arr.dtype.kind == "f" and not np.isfinite(out).all():
        n_bad = int((~np.isfinite(out)).sum())
        raise PlenoptrackError(f"image holds {n_bad} NaN/Inf pixel values", path)
    return np.ascontiguousarray(out)


def read_mean_image(paths: list[str | os.PathLike] | tuple) -> np.ndarray:
    """Read several exposures of one scene (e.g. white images) and average them.

    Averaging ``n`` white images lowers their photon noise by ``sqrt(n)`` (the
    ``avgcal.tif`` of Hall (2019) was such an average).

    Parameters
    ----------
    paths : list of path
        At least one image file, all of the same size (any format :func:`read_image`
        reads; 8-bit, 12-bit-in-16-bit and 16-bit data are averaged as counts).

    Returns
    -------
    image : ndarray of float32, shape (H, W)
        The pixel-wise mean, counts.

    Raises
    ------
    PlenoptrackError
        If there is no file, a file cannot be read, or the sizes differ (naming the file).
    """
    paths = list(paths)
    if not paths:
        raise PlenoptrackError("no image given")
    first = read_image(paths[0])
    if len(paths) == 1:
        return first
    acc = first.astype(np.float64)
    for p in paths[1:]:
        img = read_image(p)
        if img.shape != first.shape:
            raise PlenoptrackError(
                f"image is {img.shape[1]}x{img.shape[0]} px but {paths[0]} is "
                f"{first.shape[1]}x{first.shape[0]} px; averaged images must have one size", p)
        acc += img
    return (acc / len(paths)).astype(np.float32)


def output_folder(path: str | os.PathLike, what: str = "output folder") -> Path:
    """The folder ``path``, created (with its parents) if missing.

    Raises
    ------
    PlenoptrackError
        ``path`` is a file, or cannot be created (the message names it as ``what``).
    """
    out = Path(path)
    if out.exists() and not out.is_dir():
        raise PlenoptrackError(f"{what} is a file", out)
    try:
        out.mkdir(parents=True, exist_ok=True)
    except OSError as exc:
        raise PlenoptrackError(f"cannot create the {what}: {exc.strerror}", out) from exc
    return out


@contextlib.contextmanager
def atomic_path(path: str | os.PathLike) -> Iterator[Path]:
    """Yield a temporary path beside ``path``; rename it onto ``path`` on success.

    On any exception the temporary file is removed and ``path`` is untouched.
    """
    path = Path(path)
    parent = path.parent if str(path.parent) else Path(".")
    if not parent.exists():
        raise PlenoptrackError("output folder does not exist", parent)
    fd, tmp = tempfile.mkstemp(prefix=f".{path.name}.", suffix=".part" + path.suffix, dir=parent)
    os.close(fd)
    umask = os.umask(0)
    os.umask(umask)
    os.chmod(tmp, 0o666 & ~umask)  # mkstemp makes 0600; outputs get the usual permissions
    tmp_path = Path(tmp)
    try:
        yield tmp_path
        os.replace(tmp_path, path)
    finally:
        if tmp_path.exists():
            tmp_path.unlink()


def write_tiff(path: str | os.PathLike, data: np.ndarray, **kwargs: Any) -> None:
    """Write an image (H, W) or a stack (N, H, W) as (multi-page) TIFF, atomically."""
    import tifffile

    data = np.asarray(data)
    kwargs.setdefault("photometric", "minisblack")
    with atomic_path(path) as tmp:
        tifffile.imwrite(tmp, data, **kwargs)


def write_json(path: str | os.PathLike, obj: Any) -> None:
    """Write ``obj`` as indented JSON, atomically. NaN is refused (not valid JSON)."""
    text = json.dumps(obj, indent=2, allow_nan=False)
    with atomic_path(path) as tmp:
        tmp.write_text(text + "\n")


def read_json(path: str | os.PathLike) -> Any:
    """Read a JSON file; a missing or malformed file is a PlenoptrackError."""
    path = Path(path)
    if not path.exists():
        raise PlenoptrackError("no such file", path)
    try:
        return json.loads(path.read_text())
    except (UnicodeDecodeError, json.JSONDecodeError) as exc:
        raise PlenoptrackError(f"not a valid JSON file: {exc}", path) from None


def write_table(path: str | os.PathLike, table: pd.DataFrame) -> None:
    """Write a table as CSV, or Parquet when the path ends in ``.parquet``, atomically.

    ``DataFrame.attrs`` (in-memory metadata, which Parquet would try to store as JSON) are
    not written."""
    path = Path(path)
    if table.attrs:
        table = table.copy(deep=False)
        table.attrs = {}
    with atomic_path(path) as tmp:
        if path.suffix.lower() == ".parquet":
            table.to_parquet(tmp, index=False)
        else:
            table.to_csv(tmp, index=False)


def read_table(path: str | os.PathLike) -> pd.DataFrame:
    """Read a CSV or Parquet table; errors name the file."""
    path = Path(path)
    if not path.exists():
        raise PlenoptrackError("no such file", path)
    try:
        if path.suffix.lower() == ".parquet":
            return pd.read_parquet(path)
        return pd.read_csv(path)
    except Exception as exc:
        raise PlenoptrackError(f"cannot read table: {exc}", path) from None
