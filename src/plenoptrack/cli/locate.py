"""``plenoptrack locate``: 3D particles from one raw frame (perspective shift, Hall (2019)).

Every parameter of Hall (2019) Table 10 is an option with the default of Hall (2019), except
``--z-lim`` (default: the calibrated depth range) and the optics (main-lens focal length,
f-number, magnification: default the camera the calibration was fitted with). Output: the
particles table (DESIGN.md columns plus reprojection RMS and covariance sigmas),
optionally the per-view particle images (``--images``) and plots (``--plot DIR``).
"""

from __future__ import annotations

import math
from pathlib import Path
from typing import Annotated

import typer

from plenoptrack.cli.common import check_output, load_inputs
from plenoptrack.errors import PlenoptrackError


def locate_cmd(
    raw: Annotated[Path, typer.Argument(help="Raw plenoptic frame.")],
    mla: Annotated[Path, typer.Option("--mla", "-m", help="Microlens grid (MLA JSON).")],
    calibration: Annotated[Path, typer.Option("--calibration", "-c",
                                              help="Calibration JSON.")],
    out: Annotated[Path, typer.Option("--out", "-o", help="Particles table (.csv or "
                                      ".parquet).")],
    method: Annotated[str, typer.Option(help="perspective (the seed's perspective-shift "
                                        "method).")] = "perspective",
    z_lim: Annotated[tuple[float, float] | None, typer.Option(
        "--z-lim", help="Depth bounds MIN MAX, mm (default: the calibrated range).")] = None,
    samples1d: Annotated[int, typer.Option(help="Aperture diameter of the views used.")] = 11,
    radii: Annotated[tuple[float, float], typer.Option(
        help="Particle-image radius MIN MAX, object mm.")] = (0.01, 2.0),
    focal_length_mm: Annotated[float | None, typer.Option(
        help="Main-lens focal length for the clustering planes and size threshold, mm "
        "(default: the camera's).")] = None,
    f_number: Annotated[float | None, typer.Option(
        help="Main-lens f-number for the cluster size threshold (default: the camera's).")]
    = None,
    magnification: Annotated[float | None, typer.Option(
        help="Nominal magnification, negative (default: the camera's).")] = None,
    eccentricity: Annotated[tuple[float, float], typer.Option(
        help="Particle-image eccentricity MIN MAX.")] = (0.0, 0.8),
    threshold_window: Annotated[int, typer.Option(
        help="Averaging window subtracted before thresholding, view px.")] = 100,
    cluster_planes: Annotated[int, typer.Option(help="Number of clustering planes.")] = 10,
    min_views: Annotated[int, typer.Option(help="Least views a particle is found in.")] = 10,
    restrict_shape: Annotated[tuple[float, float], typer.Option(
        help="Allowed relative deviation of image area and eccentricity (inf = none).")]
    = (math.inf, math.inf),
    background: Annotated[Path | None, typer.Option(
        help="Background image: views are divided by its views.")] = None,
    dark: Annotated[Path | None, typer.Option(
        "--dark", help="Dark frame subtracted from RAW and from the background.")] = None,
    centroid: Annotated[str, typer.Option(
        help="Particle-image centroid: weighted (default) or binary (the seed's).")]
    = "weighted",
    size_method: Annotated[str, typer.Option(
        help="In-plane area: contrast (default) or otsu (the seed's).")] = "contrast",
    split_merged: Annotated[bool, typer.Option(
        "--split-merged/--no-split-merged",
        help="Split touching particle images along their necks (off: the seed's "
        "segmentation).")] = True,
    deblend: Annotated[bool, typer.Option(
        "--deblend/--no-deblend",
        help="Re-measure merged particle images as unions of discs and locate the "
        "particles hidden in them (off: the seed's method).")] = True,
    camera: Annotated[Path | None, typer.Option(
        "--camera", help="Camera TOML (default: the calibration's or the MLA file's).")]
    = None,
    images_out: Annotated[Path | None, typer.Option(
        "--images", help="Also write every particle image of every view (.csv/.parquet).")]
    = None,
    plot: Annotated[Path | None, typer.Option(
        "--plot", help="Folder for centre_view.png and particles_3d.png.")] = None,
    seed: Annotated[int, typer.Option(help="Random state of k-means.")] = 0,
) -> None:
    """Locate particles in 3D: position, in-plane size and shape, confidence (seed Ch. V)."""
    from plenoptrack.io import read_image, write_table
    from plenoptrack.locate.perspective import LocateParams, frame_views, locate_views

    if method != "perspective":
        raise PlenoptrackError(f"--method {method!r} is not available (perspective)")
    check_output(out)
    if images_out is not None:
        check_output(images_out)
    if plot is not None and plot.exists() and not plot.is_dir():
        raise PlenoptrackError("plot path exists and is not a folder", plot)
    if size_method not in ("contrast", "otsu"):
        raise PlenoptrackError(f"--size-method must be contrast or otsu, got {size_method!r}")
    params = LocateParams(
        z_lim_mm=z_lim, samples1d=samples1d, radii_mm=radii, focal_length_mm=focal_length_mm,
        f_number=f_number, magnification=magnification, eccentricity=eccentricity,
        threshold_window_px=threshold_window,
        cluster_planes=cluster_planes, min_views=min_views, restrict_shape=restrict_shape,
        centroid=centroid, size_method=size_method, split_merged=split_merged,
        deblend=deblend, seed=seed)
    params.validate()
    inp = load_inputs(mla, camera=camera, calibration=calibration)
    grid, cam, cal = inp.grid, inp.camera, inp.calibration
    try:
        params = params.with_optics(cam)
    except PlenoptrackError as exc:
        raise PlenoptrackError(exc.reason, inp.camera_source) from None
    img = read_image(raw)
    grid.check_image(img, raw)
    bg = dk = None
    if background is not None:
        bg = read_image(background)
        grid.check_image(bg, background)
    if dark is not None:
        dk = read_image(dark)
        grid.check_image(dk, dark)
    try:
        views = frame_views(img, grid, samples1d=samples1d, camera=cam, background=bg,
                            dark=dk, raw_path=raw)
        res = locate_views(views, cal.model, params=params)
    except PlenoptrackError as exc:
        raise PlenoptrackError(exc.reason, exc.path or raw) from None
    write_table(out, res.particles)
    if images_out is not None:
        write_table(images_out, res.images)
    if plot is not None:
        from plenoptrack.plots import plot_particles

        plot_particles(plot, views, res.particles, model=cal.model)
    i = res.info
    o = i["optics"]
    typer.echo(f"{i['n_particles']} particles from {i['n_images']} particle images "
               f"({i['n_unassigned']} unassigned) in {i['t_total_s']:.2f} s -> {out} "
               f"(optics: F {o['focal_length_mm']:g} mm f/{o['f_number']:g}, "
               f"M {o['magnification']:g})")


def register(app: typer.Typer) -> None:
    app.command("locate")(locate_cmd)
