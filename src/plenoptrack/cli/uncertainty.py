"""``plenoptrack uncertainty``: error propagation, aperture and views studies, calibration
residuals and the translation experiment (Hall (2019) Chapters IV.B-D, VI and VII).

Each verb prints a short table (or ``--json``), writes CSV tables and, with ``--plot``,
the seed's figures as PNG files. Lengths in mm; centroid noise in view pixels (one
microlens pitch on the microlens plane) unless ``--unit sensor``.
"""

from __future__ import annotations

import json
from pathlib import Path
from typing import TYPE_CHECKING, Annotated

import typer

from plenoptrack.cli.common import check_output
from plenoptrack.errors import PlenoptrackError
from plenoptrack.uncertainty.params import (
    LEVELS_RANGE_PX,
    N_LEVELS,
    ApertureParams,
    PropagationParams,
    TranslationParams,
)

if TYPE_CHECKING:
    from plenoptrack.uncertainty import StudyRig

_P, _A, _T = PropagationParams(), ApertureParams(), TranslationParams()

unc_app = typer.Typer(
    name="uncertainty",
    help="Uncertainty studies: Monte-Carlo error propagation, aperture/views studies, "
    "calibration residuals, the translation experiment (seed Chapters IV, VI, VII).",
    no_args_is_help=True,
)

CalOpt = Annotated[Path | None, typer.Option(
    "--calibration", "-c", help="Calibration file (CAL.json): its model, views and volume.")]
CamOpt = Annotated[Path | None, typer.Option(
    "--camera", help="Camera TOML: synthesise a thin-lens model of it (without -c), or the "
    "optics of a calibration that stores none.")]
Samples1dOpt = Annotated[int, typer.Option(
    help="Synthesised rig: aperture diameter in sensor px (views inside the aperture image "
    "are kept).")]
ZHalfOpt = Annotated[float | None, typer.Option(
    help="Synthesised rig: half depth of the volume, mm (default: DOF/2, at most 10).")]
UnitOpt = Annotated[str, typer.Option(
    help="Noise unit: view (one microlens pitch, the pixel of a perspective view) or "
    "sensor (one sensor pixel).")]
SeedOpt = Annotated[int, typer.Option(help="Random seed.")]
JsonOpt = Annotated[bool, typer.Option("--json", help="Print one JSON object.")]
PlotOpt = Annotated[Path | None, typer.Option(
    "--plot", help="Folder for the PNG figures (created).")]

#: library parameter -> option name
OPTION_OF = {"noise": "noise", "levels_px": "noise-px", "n_points": "points",
             "t_factor": "t_factor", "unit": "unit", "depth_factor": "depth_factor",
             "depth_bins": "depth_bins", "z_half_mm": "z_half_mm", "samples1d": "samples1d",
             "volume_mm": "volume_mm", "radii_px": "radius", "counts": "views",
             "scaling": "scaling", "noise_px": "noise-px", "field_bins": "field_bins",
             "levels": "levels"}


def _study_rig(calibration: Path | None, camera: Path | None, samples1d: int,
               z_half_mm: float | None) -> StudyRig:
    from plenoptrack.cli.common import load_camera
    from plenoptrack.uncertainty import rig_from_calibration, thin_lens_rig

    cam = load_camera(camera)
    if calibration is not None:
        from plenoptrack.calibration.file import CalibrationFile

        cal = CalibrationFile.load(calibration)
        try:
            return rig_from_calibration(cal, cam)
        except PlenoptrackError as exc:
            raise PlenoptrackError(exc.reason, calibration) from None
    if cam is None:
        raise PlenoptrackError("give a calibration (-c CAL.json) or a camera (--camera "
                               "CAM.toml) to synthesise a thin-lens rig from")
    return thin_lens_rig(cam, samples1d=samples1d, z_half_mm=z_half_mm)


def _folder(path: Path) -> Path:
    if not path.is_dir():
        if path.exists():
            raise PlenoptrackError("output path exists and is not a folder", path)
        check_output(path)
        path.mkdir()
    return path


def _mapped(exc: PlenoptrackError) -> PlenoptrackError:
    from plenoptrack.cli.common import cli_error

    return cli_error(exc, None, OPTION_OF)


@unc_app.command("propagate")
def propagate_cmd(
    calibration: CalOpt = None,
    camera: CamOpt = None,
    noise: Annotated[str, typer.Option(
        help="Noise model: uniform (U[-n, n] on s and t), direction (t noise --t-factor "
        "times s), spatial (Eq. 24: s += n x/x_max), angular (Eq. 25: s += n u/u_max), "
        "depth (uniform over a volume --depth-factor times deeper).")] = _P.noise,
    noise_px: Annotated[tuple[float, float], typer.Option(
        help="Smallest and largest noise level n (log-spaced), px.")] = LEVELS_RANGE_PX,
    levels: Annotated[int, typer.Option(help="Number of noise levels.")] = N_LEVELS,
    points: Annotated[int, typer.Option(help="Random points per level.")] = _P.n_points,
    t_factor: Annotated[float, typer.Option(
        help="direction: t noise over s noise (seed: 5).")] = _P.t_factor,
    depth_factor: Annotated[float, typer.Option(
        help="depth: the volume's depth range is multiplied by this.")] = _P.depth_factor,
    unit: UnitOpt = "view",
    samples1d: Samples1dOpt = 11,
    z_half_mm: ZHalfOpt = None,
    seed: SeedOpt = 0,
    output: Annotated[Path | None, typer.Option(
        "--output", "-o", help="Table of the levels (CSV/Parquet): level_px, err_*_mm, "
        "mean_*_mm, sigma_*_mm.")] = None,
    as_json: JsonOpt = False,
    plot: PlotOpt = None,
) -> None:
    """Monte-Carlo propagation of (s, t) centroid noise to (x, y, z) error (seed VII.G).

    Random points in the calibrated volume are projected through the model to every
    view's (s, t), noise is added, and they are triangulated again with the same
    triangulation `locate` uses. Reported per noise level n: the RMS error of x, y and z
    (mm) over the points; and per axis the fit e = a n^b (seed Eqs. 18-20) over the levels
    whose error stands 100x above the noise-free floor (the triangulation's numerical
    error, also reported). --json: {levels_px, err_x_mm, err_y_mm, err_z_mm, fit: {x: {a,
    b}, y, z}, floor_mm, ...}. --plot DIR: error against noise (seed Figs. 83-84) and the
    depth-error map at the largest level (Figs. 85-90).
    """
    from plenoptrack.io import write_table
    from plenoptrack.uncertainty import plot_propagation, propagate
    from plenoptrack.uncertainty.params import log_levels

    if output is not None:
        check_output(output)
    try:
        lv = log_levels(noise_px[0], noise_px[1], levels)
        rig = _study_rig(calibration, camera, samples1d, z_half_mm)
        prm = PropagationParams(noise=noise, levels_px=lv, n_points=points,
                                t_factor=t_factor, unit=unit, depth_factor=depth_factor,
                                seed=seed)
        res = propagate(rig, prm)
    except PlenoptrackError as exc:
        raise _mapped(exc) from None
    if output is not None:
        write_table(output, res.levels)
    if plot is not None:
        for p in plot_propagation(res, _folder(plot)):
            typer.echo(f"wrote {p}", err=True)
    if as_json:
        typer.echo(json.dumps(res.to_dict(), indent=2))
        return
    typer.echo(f"{noise} noise, {res.n_views} views, {points} points per level; RMS error, "
               f"mm (floor {', '.join(f'{v:.2g}' for v in res.floor_mm)})")
    typer.echo(f"{'n (' + unit + ' px)':>14} {'x':>11} {'y':>11} {'z':>11}")
    for r in res.levels.itertuples():
        typer.echo(f"{r.level_px:14.4g} {r.err_x_mm:11.4g} {r.err_y_mm:11.4g} "
                   f"{r.err_z_mm:11.4g}")
    for ax in ("x", "y", "z"):
        f = res.fit[ax]
        typer.echo(f"e_{ax} = {f['a']:.4g} n^{f['b']:.4f}")


def _records(table) -> list[dict]:
    import math

    return [{k: (None if isinstance(v, float) and not math.isfinite(v) else v)
             for k, v in r.items()} for r in table.to_dict(orient="records")]


def _echo_table(title: str, table, cols: list[str]) -> None:
    typer.echo(title)
    typer.echo(" ".join(f"{c:>12}" for c in cols))
    for r in table[cols].itertuples(index=False):
        typer.echo(" ".join(f"{v:12.4g}" for v in r))


@unc_app.command("apertures")
def apertures_cmd(
    calibration: CalOpt = None,
    camera: CamOpt = None,
    observations: Annotated[Path | None, typer.Option(
        "--observations", help="Use these dot observations (observations.csv of "
        "`calibrate fit --report`, with -c) instead of simulated points.")] = None,
    radius: Annotated[list[float] | None, typer.Option(
        "--radius", help="Aperture radius, sensor px of view offset (repeat; default every "
        "view radius).")] = None,
    views: Annotated[list[int] | None, typer.Option(
        "--views", help="Number of views for the views study (repeat; default 3 5 10 20 40 "
        "and all).")] = None,
    scaling: Annotated[str, typer.Option(
        help="Simulated points: how the noise grows across the aperture, uniform, linear "
        "(seed Eq. 17: s += |u/u_max| r) or cubic (|u/u_max|^3 r).")] = _A.scaling,
    noise_px: Annotated[float, typer.Option(
        help="Simulated points: r of Eq. 17, uniform on [-n, n], px.")] = _A.noise_px,
    points: Annotated[int, typer.Option(help="Simulated points.")] = _A.n_points,
    depth_bins: Annotated[int, typer.Option(help="Depth bins of the radius-depth table.")]
    = _A.depth_bins,
    unit: UnitOpt = "view",
    samples1d: Samples1dOpt = 11,
    z_half_mm: ZHalfOpt = None,
    seed: SeedOpt = 0,
    out_dir: Annotated[Path | None, typer.Option(
        "--out-dir", "-o", help="Folder for apertures_by_radius.csv, apertures_by_depth.csv "
        "and apertures_by_views.csv.")] = None,
    as_json: JsonOpt = False,
    plot: PlotOpt = None,
) -> None:
    """Error against aperture radius and number of views (seed VII.D, Figs. 73-75).

    Points of known position (simulated through the rig with aperture noise, seed Eq. 17
    / Table 6, or a calibration's own target dots with --observations) are triangulated
    with only the views within an aperture radius R, and with k views drawn at random per
    point. Reported: the RMS, mean and standard deviation of the x, y, z error (triangulated
    minus true, mm) per radius (Fig. 74), per number of views (Fig. 73), and the depth error
    per radius and depth bin (Fig. 75). --json: {by_radius: [...], by_views: [...],
    by_depth: [...]}; --plot DIR: apertures.png.
    """
    from plenoptrack.io import read_table, write_table
    from plenoptrack.uncertainty import (
        aperture_study,
        plot_apertures,
        simulated_observations,
        views_study,
    )

    try:
        if observations is not None:
            if calibration is None:
                raise PlenoptrackError("--observations needs the calibration (-c) they were "
                                       "fitted into")
            from plenoptrack.calibration.file import CalibrationFile

            model = CalibrationFile.load(calibration).model
            obs = read_table(observations)
        else:
            rig = _study_rig(calibration, camera, samples1d, z_half_mm)
            model = rig.model
            obs = simulated_observations(rig, n_points=points, noise_px=noise_px,
                                         scaling=scaling, unit=unit, seed=seed)
        by_radius, by_depth = aperture_study(model, obs, radius or None,
                                             depth_bins=depth_bins)
        by_views = views_study(model, obs, views or None, seed=seed)
    except PlenoptrackError as exc:
        raise _mapped(exc) from None
    if out_dir is not None:
        _folder(out_dir)
        for name, t in (("apertures_by_radius.csv", by_radius),
                        ("apertures_by_depth.csv", by_depth),
                        ("apertures_by_views.csv", by_views)):
            write_table(out_dir / name, t)
    if plot is not None:
        p = plot_apertures(by_radius, by_depth, by_views, _folder(plot) / "apertures.png")
        typer.echo(f"wrote {p}", err=True)
    if as_json:
        typer.echo(json.dumps({"by_radius": _records(by_radius),
                               "by_views": _records(by_views),
                               "by_depth": _records(by_depth)}, indent=2))
        return
    cols = ["rms_x_mm", "rms_y_mm", "rms_z_mm", "sigma_z_mm"]
    _echo_table("error against aperture radius (mm)", by_radius,
                ["radius_px", "n_views", *cols])
    _echo_table("error against number of views (mm)", by_views, ["n_views", "n", *cols])


@unc_app.command("residuals")
def residuals_cmd(
    report: Annotated[Path, typer.Argument(
        help="The --report folder of `calibrate fit` (its observations.csv, and "
        "heldout_errors.csv when present), or an observations table.")],
    calibration: Annotated[Path, typer.Option(
        "--calibration", "-c", help="The calibration file fitted to these observations.")],
    camera: CamOpt = None,
    heldout: Annotated[bool, typer.Option(
        "--heldout/--no-heldout", help="Leave-one-plane-out errors: read from the report "
        "folder's heldout_errors.csv, else computed (re-fits; slow for DLFC).")] = True,
    field_bins: Annotated[int, typer.Option(help="Field-position cells per side.")] = 6,
    unit: UnitOpt = "view",
    out_dir: Annotated[Path | None, typer.Option(
        "--out-dir", "-o", help="Folder for residual_stats_by_depth.csv, "
        "residual_stats_by_radius.csv, residual_stats_by_field.csv, heldout_errors.csv, "
        "residual_summary.json.")] = None,
    as_json: JsonOpt = False,
    plot: PlotOpt = None,
) -> None:
    """Calibration residuals by depth, view radius and field position (seed Figs. 67-72).

    The residual of a dot observation is the calibration's (s, t) of the dot's known
    (X, Y, Z) in that view minus the measured (s, t). Reported, in pixels (--unit): the
    mean of |residual| and the standard deviation of the residual of s and t per target
    depth (Figs. 67-68) and per view radius (Figs. 69-72), the RMS residual per field
    cell, and the RMS x, y, z error of each interior plane triangulated by a calibration
    fitted without it (held-out, mm). The RMS tables are those `calibrate fit --report`
    computes (calibration.diagnose). --json: the summary with the per-depth and
    per-radius tables; --plot DIR: residuals.png.
    """
    from plenoptrack.calibration.file import CalibrationFile
    from plenoptrack.cli.common import load_camera
    from plenoptrack.io import read_table, write_json, write_table
    from plenoptrack.uncertainty import plot_residuals, residual_analysis

    cal = CalibrationFile.load(calibration)
    cam = load_camera(camera) or cal.camera
    if cam is None:
        raise PlenoptrackError("the calibration stores no camera: give --camera", calibration)
    obs_path, ho = report, heldout
    if report.is_dir():
        obs_path = report / "observations.csv"
        if heldout and (report / "heldout_errors.csv").exists():
            ho = read_table(report / "heldout_errors.csv")
    obs = read_table(obs_path)
    if unit not in ("view", "sensor"):
        raise PlenoptrackError(f"--unit must be view or sensor, got {unit!r}")
    pix = (cam.need("microlens_array", "pitch_mm") if unit == "view"
           else cam.need("sensor", "pixel_pitch_mm"))
    try:
        ra = residual_analysis(cal.model, obs, method=cal.method, pixel_mm=pix,
                               order=cal.order, camera=cam, heldout=ho,
                               field_bins=field_bins)
    except PlenoptrackError as exc:
        raise PlenoptrackError(_mapped(exc).reason, obs_path) from None
    summary = {**ra.summary(), "unit": unit, "warnings": ra.diagnostics.warnings}
    if out_dir is not None:
        _folder(out_dir)
        for name, t in (("residual_stats_by_depth.csv", ra.by_depth),
                        ("residual_stats_by_radius.csv", ra.by_radius),
                        ("residual_stats_by_field.csv", ra.by_field),
                        ("heldout_errors.csv", ra.heldout)):
            write_table(out_dir / name, t)
        write_json(out_dir / "residual_summary.json", summary)
    if plot is not None:
        p = plot_residuals(ra, _folder(plot) / "residuals.png")
        typer.echo(f"wrote {p}", err=True)
    if as_json:
        typer.echo(json.dumps({**summary, "by_depth": _records(ra.by_depth),
                               "by_radius": _records(ra.by_radius)}, indent=2))
        return
    typer.echo(f"{cal.method}: {summary['n_observations']} observations, RMS residual "
               f"{summary['rms_residual_px']:.4f} {unit} px")
    cols = ["mean_abs_s_px", "mean_abs_t_px", "sigma_s_px", "sigma_t_px"]
    _echo_table(f"residual against depth ({unit} px)", ra.by_depth, ["Z_mm", "n", *cols])
    _echo_table(f"residual against view radius ({unit} px)", ra.by_radius,
                ["radius_px", "n_views", *cols])


def _translation_frames(frames_csv: Path, mla: Path | None, calibration: Path | None,
                        camera: Path | None, background: Path | None, dark: Path | None,
                        out_dir: Path):
    """The particle tables and traverse positions of a translation series, and the
    camera; image frames are located (written as out_dir/particles_NNNN.csv)."""
    import numpy as np

    from plenoptrack.io import read_image, read_table, write_table

    man = read_table(frames_csv)
    for col in ("file", "traverse_mm"):
        if col not in man.columns:
            raise PlenoptrackError(f"needs columns file,traverse_mm (no {col!r})", frames_csv)
    traverse = man["traverse_mm"].to_numpy(float)
    if not np.isfinite(traverse).all():
        raise PlenoptrackError("traverse_mm must be finite numbers", frames_csv)
    paths = [(frames_csv.parent / str(f)) for f in man["file"]]
    for p in paths:
        if not p.exists():
            raise PlenoptrackError("no such file (listed in the frames table)", p)
    images = [p.suffix.lower() in (".tif", ".tiff") for p in paths]
    cam = None
    if any(images):
        if mla is None or calibration is None:
            raise PlenoptrackError("image frames need the MLA file (-m) and the calibration "
                                   "(-c) to locate them", frames_csv)
        from plenoptrack.cli.common import load_inputs
        from plenoptrack.locate.params import LocateParams
        from plenoptrack.locate.pipeline import frame_views, locate_views

        inp = load_inputs(mla, camera=camera, calibration=calibration)
        cam = inp.camera
        params = LocateParams().with_optics(cam)
        bg = read_image(background) if background is not None else None
        dk = read_image(dark) if dark is not None else None
    elif camera is not None or calibration is not None or mla is not None:
        from plenoptrack.camera import choose_camera
        from plenoptrack.cli.common import load_camera

        stored = []
        if calibration is not None:
            from plenoptrack.calibration.file import CalibrationFile

            stored.append((CalibrationFile.load(calibration).camera, calibration))
        if mla is not None:
            from plenoptrack.mla.grid import MicrolensGrid

            stored.append((MicrolensGrid.load(mla).camera, mla))
        explicit = load_camera(camera)
        cam, _ = choose_camera(explicit, stored)
    tables = []
    for k, (p, is_image) in enumerate(zip(paths, images, strict=True)):
        if not is_image:
            tables.append(read_table(p))
            continue
        img = read_image(p)
        inp.grid.check_image(img, p)
        try:
            views = frame_views(img, inp.grid, samples1d=params.samples1d, camera=cam,
                                background=bg, dark=dk, raw_path=p)
            res = locate_views(views, inp.calibration.model, params=params)
        except PlenoptrackError as exc:
            raise PlenoptrackError(exc.reason, p) from None
        write_table(out_dir / f"particles_{k:04d}.csv", res.particles)
        typer.echo(f"{p.name}: {len(res.particles)} particles", err=True)
        tables.append(res.particles)
    return tables, traverse, cam


@unc_app.command("translation")
def translation_cmd(
    frames: Annotated[Path, typer.Argument(
        help="Table file,traverse_mm: raw frames (TIFF, located here) or particle tables "
        "(CSV/Parquet from `locate`), paths relative to this file; traverse_mm is the "
        "field's displacement along +z.")],
    out_dir: Annotated[Path, typer.Option(
        "--out-dir", "-o", help="Folder for the tables, figures and summary.json.")],
    mla: Annotated[Path | None, typer.Option("--mla", "-m", help="MLA file (image frames).")]
    = None,
    calibration: Annotated[Path | None, typer.Option(
        "--calibration", "-c", help="Calibration file (image frames; its camera gives dz, "
        "dx, z_N, z_F).")] = None,
    camera: CamOpt = None,
    background: Annotated[Path | None, typer.Option(
        help="Background (white) image for locate.")] = None,
    dark: Annotated[Path | None, typer.Option(help="Dark frame for locate.")] = None,
    outlier_mm: Annotated[float, typer.Option(
        help="Measurements farther than this from a particle's preliminary linear fit are "
        "outliers, mm (seed: 5).")] = _T.outlier_mm,
    min_frames: Annotated[int, typer.Option(
        help="Particles followed through fewer inlier frames are left out.")] = _T.min_frames,
    z_bins: Annotated[int, typer.Option(help="Depth bins.")] = _T.z_bins,
    confidence_bins: Annotated[int, typer.Option(help="Confidence bins (Fig. 49).")]
    = _T.confidence_bins,
    search_mm: Annotated[tuple[float, float, float] | None, typer.Option(
        help="Linking search half-axes x y z, mm (default: 3 dx, 3 dx, 1.5 dz of the "
        "rig).")] = None,
    memory: Annotated[int, typer.Option(
        help="Frames a particle may be missed and keep its identity.")] = _T.memory,
    as_json: JsonOpt = False,
) -> None:
    """The static-field translation experiment: accuracy and precision (seed IV.D, VI.A).

    Particles are followed through the frames (the known traverse removed, the field is
    static and is linked). Per particle: a linear fit of measured z against the traverse,
    measurements beyond --outlier-mm removed, then a fit with slope forced to 1: the
    depth error is the deviation from that fit, the in-plane errors the deviations of x
    and y from their mean. Reported: over all inlier measurements the mean (accuracy) and
    standard deviation sigma (precision) of the x, y, z errors (summary.json: n_particles,
    mean_x_mm ... sigma_z_mm, and with optics sigma_z_dz, sigma_x_dx), and the mean and
    sigma with 99 % confidence intervals in bins of fitted depth (by_depth.csv, seed Figs.
    33-35), the same normalised by dz, dx and z_N / z_F (by_depth_normalised.csv), and in
    bins of locate confidence (by_confidence.csv, Fig. 49); errors.csv per measurement;
    translation_depth.png and translation_confidence.png.
    """
    from plenoptrack.io import write_json, write_table
    from plenoptrack.uncertainty import plot_translation, translation_analysis

    _folder(out_dir)
    tables, traverse, cam = _translation_frames(frames, mla, calibration, camera,
                                                background, dark, out_dir)
    res = cam.resolution() if cam is not None else None
    try:
        prm = TranslationParams(outlier_mm=outlier_mm, min_frames=min_frames, z_bins=z_bins,
                                confidence_bins=confidence_bins,
                                search_range_mm=tuple(search_mm) if search_mm else None,
                                memory=memory)
        tr = translation_analysis(tables, traverse, resolution=res, params=prm)
    except PlenoptrackError as exc:
        from plenoptrack.cli.common import cli_error

        raise cli_error(exc, frames, {"search_range_mm": "search_mm",
                                      "outlier_mm": "outlier_mm", "min_frames": "min_frames",
                                      "z_bins": "z_bins", "memory": "memory",
                                      "confidence_bins": "confidence_bins"}) from None
    write_table(out_dir / "errors.csv", tr.errors)
    write_table(out_dir / "by_depth.csv", tr.by_depth)
    if tr.by_depth_normalised is not None:
        write_table(out_dir / "by_depth_normalised.csv", tr.by_depth_normalised)
    if len(tr.by_confidence):
        write_table(out_dir / "by_confidence.csv", tr.by_confidence)
    summary = {k: (None if isinstance(v, float) and v != v else v)
               for k, v in tr.summary.items()}
    write_json(out_dir / "summary.json", summary)
    plot_translation(tr, out_dir, prm.confidence_level)
    if as_json:
        typer.echo(json.dumps(summary, indent=2))
        return
    s = summary
    typer.echo(f"{s['n_particles']} particles, {s['n_measurements']} measurements, "
               f"{s['n_outliers']} outliers -> {out_dir}")
    for a in ("x", "y", "z"):
        typer.echo(f"{a}: mean {s[f'mean_{a}_mm']:+.4f} mm, sigma {s[f'sigma_{a}_mm']:.4f} mm")
    if "sigma_z_dz" in s:
        typer.echo(f"sigma_z = {s['sigma_z_dz']:.3f} dz, sigma_x = {s['sigma_x_dx']:.3f} dx")


def register(app: typer.Typer) -> None:
    app.add_typer(unc_app, name="uncertainty")
