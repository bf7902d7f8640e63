"""``plenoptrack locate``: 3D particles from one raw frame (perspective shift, Hall (2019)).

Every option that sets a :class:`~plenoptrack.locate.params.LocateParams` field takes
its default and its help from there (:data:`OPTION_OF` names them): the parameters of
Hall (2019) Table 10 with its defaults, except ``--z-lim`` (default: the calibrated depth
range) and the optics (main-lens focal length, f-number, magnification: default the
camera the calibration was fitted with). Errors that name a parameter are printed with
its option. Output: the particles table (the columns of ``docs/conventions.md`` plus
reprojection RMS and covariance sigmas), optionally the per-view particle images
(``--images``) and plots (``--plot DIR``).
"""

from __future__ import annotations

from pathlib import Path
from typing import Annotated

import typer

from plenoptrack.cli.common import check_output, load_inputs
from plenoptrack.cli.common import cli_error as common_cli_error
from plenoptrack.defaults import LOCATE_METHODS
from plenoptrack.errors import PlenoptrackError
from plenoptrack.locate.params import HELP, FocusParams, LocateParams

#: LocateParams field -> the option that sets it (the parameter of :func:`locate_cmd`;
#: its flag is the name with dashes). Fields not listed have no option.
OPTION_OF = {
    "z_lim_mm": "z_lim", "samples1d": "samples1d", "radii_mm": "radii",
    "focal_length_mm": "focal_length_mm", "f_number": "f_number",
    "magnification": "magnification", "eccentricity": "eccentricity",
    "threshold_window_px": "threshold_window", "cluster_planes": "cluster_planes",
    "min_views": "min_views", "restrict_shape": "restrict_shape", "centroid": "centroid",
    "size_method": "size_method", "split_merged": "split_merged", "deblend": "deblend",
    "seed": "seed", "particles": "particles",
}

#: FocusParams field -> the option that sets it (``--method focus``); z_lim_mm,
#: samples1d and radii_mm share the options of LocateParams.
FOCUS_OPTION_OF = {"dz_mm": "dz", "tile_px": "tile", "threshold_sigma": "threshold_sigma",
                   "min_contrast": "min_contrast", "supersample": "supersample",
                   "stack": "stack", "z_lim_mm": "z_lim", "samples1d": "samples1d",
                   "radii_mm": "radii"}

_D = LocateParams()  # the defaults
_F = FocusParams()


def cli_error(exc: PlenoptrackError, path=None) -> PlenoptrackError:
    """``exc`` with the options of ``locate`` (:func:`plenoptrack.cli.common.cli_error`)."""
    return common_cli_error(exc, path, OPTION_OF)


def locate_cmd(
    raw: Annotated[Path, typer.Argument(help="Raw plenoptic frame.")],
    mla: Annotated[Path, typer.Option("--mla", "-m", help="Microlens grid (MLA JSON).")],
    calibration: Annotated[Path, typer.Option("--calibration", "-c",
                                              help="Calibration JSON.")],
    out: Annotated[Path, typer.Option("--out", "-o", help="Particles table (.csv or "
                                      ".parquet).")],
    method: Annotated[str, typer.Option(help="perspective (perspective shifts, Hall (2019) "
                                        "Ch. V) or focus (depth from focus, Ch. IV).")
                      ] = LOCATE_METHODS[0],
    z_lim: Annotated[tuple[float, float] | None, typer.Option(
        "--z-lim", help=HELP["z_lim_mm"])] = _D.z_lim_mm,
    samples1d: Annotated[int, typer.Option(help=HELP["samples1d"])] = _D.samples1d,
    radii: Annotated[tuple[float, float], typer.Option(help=HELP["radii_mm"])] = _D.radii_mm,
    focal_length_mm: Annotated[float | None, typer.Option(help=HELP["focal_length_mm"])
                               ] = _D.focal_length_mm,
    f_number: Annotated[float | None, typer.Option(help=HELP["f_number"])] = _D.f_number,
    magnification: Annotated[float | None, typer.Option(help=HELP["magnification"])
                             ] = _D.magnification,
    eccentricity: Annotated[tuple[float, float], typer.Option(help=HELP["eccentricity"])
                            ] = _D.eccentricity,
    threshold_window: Annotated[int, typer.Option(help=HELP["threshold_window_px"])
                                ] = _D.threshold_window_px,
    cluster_planes: Annotated[int, typer.Option(help=HELP["cluster_planes"])
                              ] = _D.cluster_planes,
    min_views: Annotated[int, typer.Option(help=HELP["min_views"])] = _D.min_views,
    restrict_shape: Annotated[tuple[float, float], typer.Option(help=HELP["restrict_shape"])
                              ] = _D.restrict_shape,
    background: Annotated[Path | None, typer.Option(
        help="Background image: views are divided by its views.")] = None,
    dark: Annotated[Path | None, typer.Option(
        "--dark", help="Dark frame subtracted from RAW and from the background.")] = None,
    particles: Annotated[str, typer.Option(help=HELP["particles"])] = _D.particles,
    centroid: Annotated[str, typer.Option(help=HELP["centroid"])] = _D.centroid,
    size_method: Annotated[str, typer.Option(help=HELP["size_method"])] = _D.size_method,
    split_merged: Annotated[bool, typer.Option(
        "--split-merged/--no-split-merged", help=HELP["split_merged"])] = _D.split_merged,
    deblend: Annotated[bool, typer.Option(
        "--deblend/--no-deblend", help=HELP["deblend"])] = _D.deblend,
    camera: Annotated[Path | None, typer.Option(
        "--camera", help="Camera TOML (default: the calibration's or the MLA file's).")]
    = None,
    images_out: Annotated[Path | None, typer.Option(
        "--images", help="Also write every particle image of every view (.csv/.parquet).")]
    = None,
    plot: Annotated[Path | None, typer.Option(
        "--plot", help="Folder for centre_view.png and particles_3d.png.")] = None,
    seed: Annotated[int, typer.Option(help=HELP["seed"])] = _D.seed,
    dz: Annotated[float | None, typer.Option(
        "--dz", help="--method focus: plane spacing of the focal stack, mm (default: dz/20 "
        "of the rig's depth resolution).")] = _F.dz_mm,
    tile: Annotated[int, typer.Option(
        help="--method focus: side of the threshold tiles, grid px.")] = _F.tile_px,
    threshold_sigma: Annotated[float, typer.Option(
        help="--method focus: particle pixels lie this many noise sigmas below their "
        "tile's background ...")] = _F.threshold_sigma,
    min_contrast: Annotated[float, typer.Option(
        help="... and at least this fraction of it below.")] = _F.min_contrast,
    supersample: Annotated[int, typer.Option(
        help="--method focus: stack pixels per view pixel.")] = _F.supersample,
    stack: Annotated[str, typer.Option(
        help="--method focus: calibrated (target-frame planes through the calibration) or "
        "thinlens (alpha planes, then dewarped: a vdw or thinlens calibration).")] = _F.stack,
) -> None:
    """Locate particles in 3D: position, in-plane size and shape, confidence.

    --method perspective (default): particle images in the perspective views, clustered
    and triangulated (Hall (2019) Ch. V). --method focus: depth from focus on a calibrated
    focal stack (Ch. IV; --dz, --tile, --threshold-sigma, --min-contrast, --supersample,
    --stack;
    --z-lim, --samples1d and --radii as for perspective, the other options do not apply):
    the table has the same columns, n_views and rms_mm empty, plus focus_quality; --plot
    writes the minimum-intensity and maximum-sharpness maps.
    """
    if method not in LOCATE_METHODS:
        raise PlenoptrackError(f"--method must be one of {', '.join(LOCATE_METHODS)}, got "
                               f"{method!r}")
    check_output(out)
    if images_out is not None:
        check_output(images_out)
    if plot is not None and plot.exists() and not plot.is_dir():
        raise PlenoptrackError("plot path exists and is not a folder", plot)
    params = LocateParams(
        z_lim_mm=z_lim, samples1d=samples1d, radii_mm=radii, focal_length_mm=focal_length_mm,
        f_number=f_number, magnification=magnification, eccentricity=eccentricity,
        threshold_window_px=threshold_window,
        cluster_planes=cluster_planes, min_views=min_views, restrict_shape=restrict_shape,
        centroid=centroid, size_method=size_method, split_merged=split_merged,
        deblend=deblend, seed=seed, particles=particles)
    try:
        params.validate()
    except PlenoptrackError as exc:
        raise cli_error(exc) from None
    if method == "focus":
        fparams = FocusParams(z_lim_mm=z_lim, dz_mm=dz, samples1d=samples1d,
                              supersample=supersample, tile_px=tile,
                              threshold_sigma=threshold_sigma, min_contrast=min_contrast,
                              radii_mm=radii, stack=stack, dark=particles != "bright")
        try:
            fparams.validate()
        except PlenoptrackError as exc:
            raise common_cli_error(exc, None, FOCUS_OPTION_OF) from None
        _run_focus(raw, mla, calibration, out, fparams, background=background, dark=dark,
                   camera=camera, plot=plot)
        return
    _run(raw, mla, calibration, out, params, background=background, dark=dark,
         camera=camera, images_out=images_out, plot=plot)


def _run(raw: Path, mla: Path, calibration: Path, out: Path, params: LocateParams, *,
         background: Path | None, dark: Path | None, camera: Path | None,
         images_out: Path | None, plot: Path | None) -> None:
    """Load the inputs, locate, write the outputs and print the summary line."""
    from plenoptrack.io import write_table
    from plenoptrack.locate.pipeline import frame_views, locate_views

    inp, img, bg, dk = _frame_inputs(raw, mla, calibration, camera, background, dark)
    grid, cam, cal = inp.grid, inp.camera, inp.calibration
    try:
        params = params.with_optics(cam)
    except PlenoptrackError as exc:
        raise cli_error(exc, inp.camera_source) from None
    try:
        views = frame_views(img, grid, samples1d=params.samples1d, camera=cam,
                            background=bg, dark=dk, raw_path=raw)
        res = locate_views(views, cal.model, params=params)
    except PlenoptrackError as exc:
        raise cli_error(exc, raw) from None
    write_table(out, res.particles)
    if images_out is not None:
        write_table(images_out, res.images)
    if plot is not None:
        from plenoptrack.plots import plot_particles

        plot_particles(plot, views, res.particles, model=cal.model)
    i = res.info
    typer.echo(f"{i.n_particles} particles from {i.n_images} particle images "
               f"({i.n_unassigned} unassigned) in {i.t_total_s:.2f} s -> {out} "
               f"(optics: F {i.focal_length_mm:g} mm f/{i.f_number:g}, "
               f"M {i.magnification:g})")


def _frame_inputs(raw: Path, mla: Path, calibration: Path, camera: Path | None,
                  background: Path | None, dark: Path | None):
    """The inputs, the frame, its background and dark frame, checked against the grid."""
    from plenoptrack.io import read_image

    inp = load_inputs(mla, camera=camera, calibration=calibration)
    img = read_image(raw, keep_counts=True)
    inp.grid.check_image(img, raw)
    bg = dk = None
    if background is not None:
        bg = read_image(background, keep_counts=True)
        inp.grid.check_image(bg, background)
    if dark is not None:
        dk = read_image(dark)
        inp.grid.check_image(dk, dark)
    return inp, img, bg, dk


def _run_focus(raw: Path, mla: Path, calibration: Path, out: Path, params: FocusParams, *,
               background: Path | None, dark: Path | None, camera: Path | None,
               plot: Path | None) -> None:
    """``--method focus``: views, depth from focus, the table and the maps."""
    from plenoptrack.io import write_table
    from plenoptrack.locate.focus import locate_focus
    from plenoptrack.locate.pipeline import frame_views

    inp, img, bg, dk = _frame_inputs(raw, mla, calibration, camera, background, dark)
    try:
        views = frame_views(img, inp.grid, samples1d=params.samples1d, camera=inp.camera,
                            background=bg, dark=dk, raw_path=raw)
        res = locate_focus(views, inp.calibration, params=params)
    except PlenoptrackError as exc:
        raise common_cli_error(exc, raw, FOCUS_OPTION_OF) from None
    write_table(out, res.particles)
    if plot is not None:
        from plenoptrack.plots import plot_focus_maps

        plot_focus_maps(plot, res)
    i = res.info
    typer.echo(f"{i['n_particles']} particles by depth from focus ({i['n_planes']} planes, "
               f"Z {res.z_mm[0]:g} .. {res.z_mm[-1]:g} mm every {i['dz_mm']:.3g} mm) in "
               f"{i['t_total_s']:.2f} s -> {out}")


def register(app: typer.Typer) -> None:
    app.command("locate")(locate_cmd)
