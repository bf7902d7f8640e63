"""Helpers shared by the command-line verbs: loading inputs, progress bars."""

from __future__ import annotations

import sys
from contextlib import contextmanager
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING, Any

from plenoptrack.errors import ParameterError, PlenoptrackError

if TYPE_CHECKING:  # the CLI imports these where they are used (start-up time)
    from plenoptrack.calibration.file import CalibrationFile
    from plenoptrack.camera import Camera
    from plenoptrack.mla.grid import MicrolensGrid


def load_camera(path: Path | None) -> Camera | None:
    """Camera from a TOML file, or None when no file is given."""
    if path is None:
        return None
    from plenoptrack.camera import Camera

    return Camera.from_toml(path)


@dataclass
class Inputs:
    """What a verb works with: the grid, the optics and (optionally) the calibration.

    Attributes
    ----------
    grid : MicrolensGrid
    camera : Camera or None
        ``--camera``, else the calibration file's, else the MLA file's (None: no optics
        anywhere; only pixel-unit work is possible).
    camera_source : str or None
        The file the camera comes from (for messages).
    calibration : CalibrationFile or None
    """

    grid: MicrolensGrid
    camera: Camera | None
    camera_source: str | None
    calibration: CalibrationFile | None = None


def load_inputs(mla: Path, *, camera: Path | None = None, calibration: Path | None = None,
                need_optics: bool = True) -> Inputs:
    """Load the MLA file, the calibration and the camera, and decide the optics.

    Optics are given once (``docs/calibration-and-location.md``): the camera is ``--camera``
    when given, else the one the calibration was fitted with, else the MLA file's. Two files
    that disagree on a value are refused (without ``--camera``); a ``--camera`` that differs
    from the calibration's is used, with a warning, since the calibration's ray coordinates
    were computed with the other. ``need_optics``: the verb needs millimetre coordinates, so
    a missing or incomplete camera is an error.
    """
    import warnings

    from plenoptrack.camera import choose_camera
    from plenoptrack.lightfield.decode import check_camera_matches
    from plenoptrack.mla.grid import MicrolensGrid

    grid = MicrolensGrid.load(mla)
    cal = None
    if calibration is not None:
        from plenoptrack.calibration.file import CalibrationFile

        cal = CalibrationFile.load(calibration, grid)
    explicit = load_camera(camera)
    if explicit is not None and cal is not None and cal.camera is not None:
        diff = explicit.difference(cal.camera)
        if diff:
            warnings.warn(f"{camera} differs from the camera {calibration} was fitted with "
                          f"({diff}): the calibration's ray coordinates assume the latter",
                          stacklevel=2)
    stored: list[tuple[Any, Any]] = [(grid.camera, mla)]
    if cal is not None:
        stored.insert(0, (cal.camera, calibration))
    cam, src = choose_camera(explicit, stored, explicit_source=camera)
    check_camera_matches(grid, cam, src)
    if need_optics:
        if cam is None:
            raise PlenoptrackError(
                "no camera description: give --camera CAMERA.toml, or use a calibration or "
                "MLA file made with one (calibrate fit / mla calibrate --camera); (u, v) and "
                "(s, t) in mm need the pixel pitch, the microlens focal length and the "
                "main-lens focal length and magnification", mla)
        try:
            cam.uv_per_pixel_mm  # noqa: B018 - needs pixel pitch, f_mu, F, M
            cam.micro_image_scale  # noqa: B018
        except PlenoptrackError as exc:
            raise PlenoptrackError(exc.reason, src) from None
    return Inputs(grid=grid, camera=cam, camera_source=src, calibration=cal)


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


def flag_of(parameter: str, option_of: dict[str, str] | None = None) -> str:
    """The command-line option of a library parameter, as a flag.

    With ``option_of`` (parameter -> the verb's option name, e.g. ``"radii_mm"`` ->
    ``"radii"``) a parameter it lacks has no option and keeps its name; without it the
    option is named as the parameter (``"spacing_mm"`` -> ``"--spacing-mm"``).
    """
    if option_of is not None:
        if parameter not in option_of:
            return parameter
        parameter = option_of[parameter]
    return "--" + parameter.replace("_", "-")


def cli_error(exc: PlenoptrackError, path=None,
              option_of: dict[str, str] | None = None) -> PlenoptrackError:
    """``exc`` as the command line says it: a :class:`ParameterError` names the option
    (:func:`flag_of`) instead of the library parameter; ``path`` is named when ``exc``
    names no file."""
    reason = exc.reason
    if isinstance(exc, ParameterError):
        reason = f"{flag_of(exc.parameter, option_of)} {exc.detail}"
    return PlenoptrackError(reason, exc.path or path)
