"""Helpers shared by the command-line verbs: loading inputs, progress bars."""

from __future__ import annotations

import sys
from contextlib import contextmanager
from pathlib import Path

from plenoptrack.camera import Camera
from plenoptrack.errors import PlenoptrackError


def load_camera(path: Path | None) -> Camera | None:
    """Camera from a TOML file, or None when no file is given."""
    return None if path is None else Camera.from_toml(path)


def check_output(path: Path, *, overwrite: bool = True) -> Path:
    """Validate an output path: its folder must exist."""
    parent = path.parent if str(path.parent) else Path(".")
    if not parent.is_dir():
        raise PlenoptrackError("output folder does not exist", parent)
    if path.is_dir():
        raise PlenoptrackError("output path is a folder, expected a file name", path)
    return path


@contextmanager
def progress(description: str, total: int | None = None):
    """A rich progress bar on a terminal; silent when stderr is not a terminal (logs).

    Yields a function ``advance(n=1)``.
    """
    if not sys.stderr.isatty():
        yield lambda n=1: None
        return
    from rich.progress import BarColumn, Progress, TextColumn, TimeElapsedColumn

    with Progress(TextColumn("{task.description}"), BarColumn(), TimeElapsedColumn(),
                  transient=True) as prog:
        task = prog.add_task(description, total=total)
        yield lambda n=1: prog.advance(task, n)
