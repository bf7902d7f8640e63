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


def load_grid_camera(mla: Path, camera: Path | None):
    """The microlens grid and the camera to use with it (``--camera`` overrides the MLA
    file's), validated: sizes agree and the optics give millimetre coordinates."""
    from plenoptrack.lightfield.decode import check_camera_matches
    from plenoptrack.mla.grid import MicrolensGrid

    grid = MicrolensGrid.load(mla)
    cam = load_camera(camera)
    check_camera_matches(grid, cam, camera)
    use = cam if cam is not None else grid.camera
    if use is None:
        raise PlenoptrackError(
            "the MLA file carries no camera description and no --camera was given; "
            "(u, v) and (s, t) in mm need the pixel pitch, microlens focal length and the "
            "main-lens focal length and magnification", mla)
    try:
        use.uv_per_pixel_mm  # noqa: B018 - needs pixel pitch, f_mu, F, M
        use.micro_image_scale  # noqa: B018
    except PlenoptrackError as exc:
        raise PlenoptrackError(exc.reason, camera if cam is not None else mla) from None
    return grid, use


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
