"""``plenoptrack track``: link the particle tables of a sequence into tracks, with
velocities.

Every option that sets a :class:`~plenoptrack.track.params.LinkParams` field takes its
default and its help from there (:data:`OPTION_OF` names them). Without
``--search-range-mm`` the search half-axes come from the rig (``-c CAL.json`` or
``--camera CAMERA.toml``): ``--rig-radii`` times its in-plane and depth resolution.
"""

from __future__ import annotations

import time
from pathlib import Path
from typing import Annotated

import typer

from plenoptrack.cli.common import check_output, load_camera
from plenoptrack.cli.common import cli_error as common_cli_error
from plenoptrack.errors import ParameterError, PlenoptrackError
from plenoptrack.track.params import HELP, LinkParams

#: LinkParams field -> the option that sets it (the parameter of :func:`track_cmd`; its
#: flag is the name with dashes).
OPTION_OF = {"dt_s": "dt_s", "search_range_mm": "search_range_mm", "rig_radii": "rig_radii",
             "memory": "memory", "predictor": "predictor", "method": "method",
             "smooth": "smooth"}

_D = LinkParams()  # the defaults


def cli_error(exc: PlenoptrackError, path=None) -> PlenoptrackError:
    """``exc`` with the options of ``track`` (:func:`plenoptrack.cli.common.cli_error`)."""
    return common_cli_error(exc, path, OPTION_OF)


def track_cmd(
    frames: Annotated[list[Path], typer.Argument(
        help="Particle tables (.csv/.parquet): one per frame, in order; or one table with "
        "a frame column; or a folder of them.")],
    out: Annotated[Path, typer.Option("--out", "-o", help="Tracks table (.csv or "
                                      ".parquet).")],
    dt_s: Annotated[float, typer.Option("--dt-s", help=HELP["dt_s"])] = _D.dt_s,
    search_range_mm: Annotated[tuple[float, float, float] | None, typer.Option(
        "--search-range-mm", help=HELP["search_range_mm"])] = _D.search_range_mm,
    rig_radii: Annotated[tuple[float, float], typer.Option(help=HELP["rig_radii"])
                         ] = _D.rig_radii,
    memory: Annotated[int, typer.Option(help=HELP["memory"])] = _D.memory,
    predictor: Annotated[str, typer.Option(help=HELP["predictor"])] = _D.predictor,
    method: Annotated[str, typer.Option(help=HELP["method"])] = _D.method,
    smooth: Annotated[int | None, typer.Option(help=HELP["smooth"])] = _D.smooth,
    calibration: Annotated[Path | None, typer.Option(
        "--calibration", "-c", help="Calibration JSON: its camera sets the default search "
        "range.")] = None,
    camera: Annotated[Path | None, typer.Option(
        "--camera", help="Camera TOML: sets the default search range (overrides the "
        "calibration's).")] = None,
) -> None:
    """Link particles of successive frames into tracks; velocities by central differences
    (or --smooth W: an order-2 polynomial over W frames, with accelerations).

    Output columns: particle, frame, t_s, x_mm, y_mm, z_mm, the input's other columns,
    u_mm_s, v_mm_s, w_mm_s (and ax_mm_s2, ay_mm_s2, az_mm_s2 with --smooth).
    """
    check_output(out)
    params = LinkParams(dt_s=dt_s, search_range_mm=search_range_mm,
                        rig_radii=tuple(rig_radii), memory=memory, predictor=predictor,
                        method=method, smooth=smooth)
    try:
        params.validate()
    except PlenoptrackError as exc:
        raise cli_error(exc) from None
    rig, rig_source = _rig(calibration, camera, params)
    try:
        radii = params.radii_mm(rig)
    except ParameterError as exc:
        if exc.parameter != "search_range_mm":
            raise cli_error(exc) from None
        raise PlenoptrackError(
            "--search-range-mm RX RY RZ (mm) is needed: give it, or -c CAL.json / --camera "
            "CAMERA.toml to take the defaults from the rig's resolution") from None
    except PlenoptrackError as exc:
        raise PlenoptrackError(exc.reason, rig_source) from None

    from plenoptrack.io import write_table
    from plenoptrack.track.linker import link_sequence
    from plenoptrack.track.sequence import read_sequence

    t0 = time.perf_counter()
    source = frames[0] if len(frames) == 1 else None
    seq = read_sequence(frames[0] if len(frames) == 1 else [str(f) for f in frames],
                        dt_s=params.dt_s)
    try:
        tracks = link_sequence(seq, params, rig=rig)
    except PlenoptrackError as exc:
        raise cli_error(exc, source) from None
    write_table(out, tracks)
    n = len(tracks)
    n_tracks = int(tracks["particle"].nunique()) if n else 0
    singles = int((tracks["particle"].value_counts() == 1).sum()) if n else 0
    typer.echo(f"{n} detections in {len(seq.frame_no)} frames -> {n_tracks} tracks "
               f"({n - n_tracks} links, {singles} of one detection; search half-axes "
               f"{radii[0]:.3g}, {radii[1]:.3g}, {radii[2]:.3g} mm; {params.method}) in "
               f"{time.perf_counter() - t0:.2f} s -> {out}")


def _rig(calibration: Path | None, camera: Path | None, params: LinkParams):
    """The camera that sets the default search range (None when the range is given or
    no rig is), and its file."""
    if params.search_range_mm is not None or (calibration is None and camera is None):
        return None, None
    from plenoptrack.camera import choose_camera

    stored = []
    if calibration is not None:
        from plenoptrack.calibration.file import CalibrationFile

        cal = CalibrationFile.load(calibration)
        if cal.camera is None and camera is None:
            raise PlenoptrackError("the calibration carries no camera description: give "
                                   "--camera CAMERA.toml or --search-range-mm RX RY RZ",
                                   calibration)
        stored.append((cal.camera, calibration))
    return choose_camera(load_camera(camera), stored, explicit_source=camera)


def register(app: typer.Typer) -> None:
    app.command("track")(track_cmd)
