"""``plenoptrack analyse``: the applications of Hall (2019) Chapter VIII.

Verbs: ``splash`` (drop-impact statistics of a tracks table: Weber number, non-dimensional
time, initial drop, secondary diameters, displacement fits and model errors, the radial
velocity law; :mod:`plenoptrack.analyse.splash`) and ``fragments`` (Fig. 95 of a located
frame: centre view with outlines coloured by depth, top, side and isometric views;
:mod:`plenoptrack.analyse.fragments`).
"""

from __future__ import annotations

from pathlib import Path
from typing import Annotated

import typer

from plenoptrack.analyse import FLUIDS
from plenoptrack.cli.common import cli_error, load_inputs
from plenoptrack.defaults import DEFAULT_SAMPLES1D
from plenoptrack.errors import PlenoptrackError

analyse_app = typer.Typer(
    name="analyse",
    help="Applications: drop-impact statistics (splash), fragment-field views (fragments).",
    no_args_is_help=True,
)

#: library parameter -> option of ``analyse splash``
SPLASH_OPTION_OF = {"fluid": "fluid", "density_kg_m3": "density_kg_m3",
                    "surface_tension_n_m": "surface_tension_n_m",
                    "drop_particle": "drop_particle", "drop_diameter_mm": "drop_diameter_mm",
                    "drop_speed_mm_s": "drop_speed_mm_s", "frame": "frame", "bins": "bins",
                    "impact_mm": "impact_x_mm", "t_impact_s": "t_impact_s"}

OutDirOpt = Annotated[Path, typer.Option("--out-dir", "-o", help="Output folder.")]


def _out_dir(path: Path) -> Path:
    if path.exists() and not path.is_dir():
        raise PlenoptrackError("output path exists and is not a folder", path)
    parent = path.parent if str(path.parent) else Path(".")
    if not parent.is_dir():
        raise PlenoptrackError("output folder's parent does not exist", parent)
    return path


@analyse_app.command("splash")
def splash_cmd(
    tracks: Annotated[Path, typer.Argument(help="Tracks table (CSV/Parquet): particle, "
                                           "frame, t_s, x_mm, y_mm, z_mm, diameter_mm.")],
    impact_x_mm: Annotated[float, typer.Option(help="Impact point X, mm.")],
    impact_y_mm: Annotated[float, typer.Option(help="Impact point Y, mm.")],
    out_dir: OutDirOpt,
    impact_z_mm: Annotated[float, typer.Option(help="Impact point Z, mm.")] = 0.0,
    t_impact_s: Annotated[float, typer.Option(
        help="Time of the impact on the tracks' clock (t_s), s; rows before it are the "
        "drop.")] = 0.0,
    fluid: Annotated[str, typer.Option(
        help=f"Fluid preset: {', '.join(FLUIDS)} (density, surface tension).")]
    = next(iter(FLUIDS)),
    density_kg_m3: Annotated[float | None, typer.Option(
        help="Drop density, kg/m^3 (default: the fluid's).")] = None,
    surface_tension_n_m: Annotated[float | None, typer.Option(
        help="Surface tension, N/m (default: the fluid's).")] = None,
    drop_particle: Annotated[int | None, typer.Option(
        help="Track id of the impacting drop (default: the largest track before the "
        "impact).")] = None,
    drop_diameter_mm: Annotated[float | None, typer.Option(
        help="Initial drop diameter d0, mm (default: from the drop's track).")] = None,
    drop_speed_mm_s: Annotated[float | None, typer.Option(
        help="Impact speed V0, mm/s (default: from the drop's track).")] = None,
    frame: Annotated[int | None, typer.Option(
        help="Reference frame of the fits (default: the first after the impact with "
        "enough displacement pairs).")] = None,
    bins: Annotated[str, typer.Option(help="Diameter histogram bins: a number or a numpy "
                                      "rule (auto, fd, sturges, ...).")] = "auto",
    no_plots: Annotated[bool, typer.Option("--no-plots", help="Tables only.")] = False,
) -> None:
    """Drop-impact statistics (Hall (2019) VIII.A, Eqs. 26-27, Table 8, Figs. 91-92).

    Writes OUT_DIR/summary.json, table.csv (Table 8's rows), droplets.csv, diameters.csv,
    pairs.csv, fits.csv, radial_law.csv and diameters.png, displacements.png,
    radial_law.png.
    """
    from plenoptrack.analyse.splash import analyse_splash, write_splash
    from plenoptrack.io import read_table

    _out_dir(out_dir)
    table = read_table(tracks)
    nbins: int | str = int(bins) if bins.strip().isdigit() else bins.strip()
    try:
        res = analyse_splash(table, (impact_x_mm, impact_y_mm, impact_z_mm),
                             t_impact_s=t_impact_s, fluid=fluid, density_kg_m3=density_kg_m3,
                             surface_tension_n_m=surface_tension_n_m,
                             drop_particle=drop_particle, drop_diameter_mm=drop_diameter_mm,
                             drop_speed_mm_s=drop_speed_mm_s, frame=frame, bins=nbins)
    except PlenoptrackError as exc:
        raise cli_error(exc, tracks, SPLASH_OPTION_OF) from None
    except ValueError as exc:  # numpy's histogram rules
        raise PlenoptrackError(f"--bins: {exc}") from None
    write_splash(out_dir, res, plots=not no_plots)
    s = res.summary
    law = s["radial_law"]
    slope = f", u_r = {law['slope_per_s']:.4g} r + {law['offset_mm_s']:.4g} mm/s" if law \
        else ""
    typer.echo(f"We = {s['weber_number']:.0f} (d0 {s['drop']['diameter_mm']:.3f} mm, V0 "
               f"{s['drop']['speed_mm_s'] * 1e-3:.3f} m/s), {s['n_droplets']} droplets, "
               f"mean {s['mean_secondary_diameter_mm']:.3f} mm{slope} -> {out_dir}")


@analyse_app.command("fragments")
def fragments_cmd(
    raw: Annotated[Path, typer.Argument(help="Raw plenoptic frame.")],
    particles: Annotated[Path, typer.Argument(help="Its particles table (locate).")],
    mla: Annotated[Path, typer.Option("--mla", "-m", help="Microlens grid (MLA JSON).")],
    calibration: Annotated[Path, typer.Option("--calibration", "-c",
                                              help="Calibration JSON.")],
    out_dir: OutDirOpt,
    background: Annotated[Path | None, typer.Option(
        help="Background image: views are divided by its views.")] = None,
    dark: Annotated[Path | None, typer.Option(
        "--dark", help="Dark frame subtracted from RAW and from the background.")] = None,
    camera: Annotated[Path | None, typer.Option(
        "--camera", help="Camera TOML (default: the calibration's or the MLA file's).")]
    = None,
    samples1d: Annotated[int, typer.Option(help="Views' aperture diameter, sensor px.")]
    = DEFAULT_SAMPLES1D,
) -> None:
    """Fragment-field views (Hall (2019) VIII.B, Fig. 95).

    Writes OUT_DIR/fragments.png (the centre view with outlines coloured by depth; top,
    side and isometric views sized by area) and OUT_DIR/outlines.csv.
    """
    from plenoptrack.analyse.fragments import plot_fragments
    from plenoptrack.io import read_image, read_table
    from plenoptrack.locate.pipeline import frame_views

    _out_dir(out_dir)
    inp = load_inputs(mla, camera=camera, calibration=calibration)
    table = read_table(particles)
    img = read_image(raw)
    bg = read_image(background) if background is not None else None
    dk = read_image(dark) if dark is not None else None
    try:
        views = frame_views(img, inp.grid, samples1d=samples1d, camera=inp.camera,
                            background=bg, dark=dk, raw_path=raw)
    except PlenoptrackError as exc:
        raise cli_error(exc, raw) from None
    try:
        paths = plot_fragments(out_dir, views, table, inp.calibration.model,
                               title=f"{raw.name}: {len(table)} fragments")
    except PlenoptrackError as exc:
        raise cli_error(exc, particles) from None
    typer.echo(f"{len(table)} fragments -> {', '.join(str(p) for p in paths)}")


def register(app: typer.Typer) -> None:
    app.add_typer(analyse_app, name="analyse")
