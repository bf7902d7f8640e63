"""``plenoptrack mla``: microlens-grid calibration from a white image, and export.

Pixel coordinates: ``x_px`` = column, ``y_px`` = row, centre of the top-left pixel at (0, 0).
"""

from __future__ import annotations

from enum import StrEnum
from pathlib import Path
from typing import Annotated

import typer

from plenoptrack.cli.common import check_output, load_camera

mla_app = typer.Typer(
    name="mla",
    help="Microlens grid: calibrate it from a white image, export its centres.",
    no_args_is_help=True,
    add_completion=False,
)


class LayoutChoice(StrEnum):
    auto = "auto"
    hexagonal = "hexagonal"
    rectangular = "rectangular"


@mla_app.command("calibrate")
def calibrate(
    white: Annotated[list[Path], typer.Argument(
        help="White (flat-field) image; several exposures are averaged.")],
    output: Annotated[Path, typer.Option("--output", "-o", help="Output MLA JSON file.")],
    dark: Annotated[
        Path | None, typer.Option("--dark", help="Dark frame subtracted from the white image.")
    ] = None,
    camera: Annotated[
        Path | None, typer.Option("--camera", help="Camera TOML file (stored in the grid).")
    ] = None,
    layout: Annotated[
        LayoutChoice, typer.Option("--layout", help="Microlens layout; auto detects it.")
    ] = LayoutChoice.auto,
) -> None:
    """Find the micro-image lattice of a white image and write it as MLA JSON.

    Layout, pitch, rotation and offset are detected automatically; every micro-image
    fully on the sensor inside the lit array area is kept. Several white images (WHITE
    WHITE2 ...) are averaged first. The camera description (--camera) is stored in the
    MLA file, so later verbs need not be given it again.
    """
    from plenoptrack.errors import PlenoptrackError
    from plenoptrack.io import read_image, read_mean_image
    from plenoptrack.mla import calibrate_white

    check_output(output)
    cam = load_camera(camera)
    img = read_mean_image(white)
    dk = None
    if dark is not None:
        dk = read_image(dark)
        if dk.shape != img.shape:
            raise PlenoptrackError(
                f"dark frame is {dk.shape[1]}x{dk.shape[0]} px but the white image "
                f"{white[0]} is {img.shape[1]}x{img.shape[0]} px", dark)
    source = white[0] if len(white) == 1 else f"{white[0]} (+{len(white) - 1} averaged)"
    grid = calibrate_white(img, dark=dk, camera=cam, layout=layout.value, source=source)
    if len(white) > 1:
        grid.meta["averaged_whites"] = [str(w) for w in white]
    if dark is not None:
        grid.meta["dark"] = str(dark)
    grid.save(output)
    m = grid.meta
    typer.echo(
        f"{grid.layout} microlens grid: pitch {grid.pitch_px:.4f} px, rotation "
        f"{grid.rotation_deg:.4f} deg, {grid.n_lenses} lenses "
        f"({m['n_rejected']} rejected as outliers, {m['n_dim']} dim), residual RMS "
        f"{m['residual_rms_px']:.4f} px"
        + (", polynomial correction" if m["polynomial_correction"] else "")
    )
    if "predicted_pitch_px" in m:
        typer.echo(f"camera predicts a micro-image pitch of {m['predicted_pitch_px']:.4f} px "
                   f"({100 * m['pitch_deviation']:+.2f} %)")
    typer.echo(f"wrote {output}")


@mla_app.command("export")
def export(
    mla: Annotated[Path, typer.Argument(help="MLA JSON file.")],
    output: Annotated[Path, typer.Option("--output", "-o", help="Output CSV (or .parquet).")],
) -> None:
    """Write the micro-image centres: columns ``x_px,y_px`` (model centres) first, then
    ``i,j,measured_x_px,measured_y_px,brightness``."""
    from plenoptrack.mla.grid import MicrolensGrid

    check_output(output)
    grid = MicrolensGrid.load(mla)
    grid.export_csv(output)
    typer.echo(f"wrote {grid.n_lenses} centres to {output}")


def register(app: typer.Typer) -> None:
    app.add_typer(mla_app, name="mla")
