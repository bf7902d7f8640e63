"""``plenoptrack calibrate fit|check``: volumetric calibration from dot-card targets.

Target frame (``docs/calibration-and-location.md``): X grows with image columns, Y with
image rows, Z away from the camera (the manifest's z_mm); origin = the dot imaged nearest
the sensor centre in the centre view of the plane in the middle of the depth range
(``--origin-px`` to choose another), indices kept consistent across planes.
"""

from __future__ import annotations

from pathlib import Path
from typing import TYPE_CHECKING, Annotated

import typer

from plenoptrack.cli.common import check_output, load_inputs, progress
from plenoptrack.defaults import CALIBRATION_METHODS as METHOD_NAMES
from plenoptrack.defaults import DEFAULT_SAMPLES1D
from plenoptrack.errors import PlenoptrackError

if TYPE_CHECKING:  # heavy modules are imported where they are used (start-up time)
    import numpy as np
    import pandas as pd

    from plenoptrack.calibration.file import CalibrationFile


app = typer.Typer(help="Volumetric calibration (thin lens, VDW, DLFC) from dot-card images.",
                  no_args_is_help=True)

MlaOpt = Annotated[Path, typer.Option("--mla", "-m", help="Microlens grid (MLA JSON file).")]
CameraOpt = Annotated[Path | None, typer.Option(
    "--camera", help="Camera TOML (optics; overrides the MLA file's).")]
WhiteOpt = Annotated[Path | None, typer.Option(
    "--white", help="White image for normalisation of the target views.")]
DarkOpt = Annotated[Path | None, typer.Option(
    "--dark", help="Dark frame subtracted from the target and white images.")]
OriginOpt = Annotated[tuple[float, float] | None, typer.Option(
    "--origin-px", help="Sensor position X Y (px) near the image of the origin dot "
    "(default: the sensor centre).")]


def _image(path: Path | None, grid):
    """An optional image of the grid's size (white image, dark frame), or None."""
    if path is None:
        return None
    from plenoptrack.io import read_image

    img = read_image(path)
    grid.check_image(img, path)
    return img


@app.command("fit")
def fit_cmd(
    targets: Annotated[Path, typer.Argument(help="Manifest CSV: file,z_mm (paths relative "
                                            "to it; z may come from names like "
                                            "card_z+05.00mm.tif).")],
    mla: MlaOpt,
    spacing_mm: Annotated[float, typer.Option("--spacing-mm", help="Dot spacing, mm.")],
    out: Annotated[Path, typer.Option("--out", "-o", help="Calibration JSON to write.")],
    method: Annotated[str, typer.Option(help=" | ".join(METHOD_NAMES) + ".")] = METHOD_NAMES[0],
    order: Annotated[str, typer.Option(
        help="Polynomial order (DLFC/VDW), 1-4, or auto: the seed's 3, or 4 when it is "
        "better on held-out planes (DLFC, >= 7 planes).")] = "auto",
    camera: CameraOpt = None,
    white: WhiteOpt = None,
    dark: DarkOpt = None,
    samples1d: Annotated[int, typer.Option(help="Aperture diameter in view offsets (11 -> "
                                           "97 views).")] = DEFAULT_SAMPLES1D,
    origin_px: OriginOpt = None,
    centroid: Annotated[str, typer.Option(help="Dot centroids: weighted | binary.")] =
    "weighted",
    report: Annotated[Path | None, typer.Option(
        "--report", help="Folder for diagnostics (CSV tables + residuals.png).")] = None,
    heldout: Annotated[bool, typer.Option(
        "--heldout/--no-heldout", help="Leave-one-plane-out accuracy check.")] = True,
) -> None:
    """Fit a volumetric calibration to dot-card images at known depths.

    The calibration file keeps the camera description it was fitted with (--camera, else
    the MLA file's): later verbs take the optics from it.
    """
    import warnings

    from plenoptrack.calibration import calibrate, read_manifest, write_report
    from plenoptrack.io import write_table

    if method not in METHOD_NAMES:
        raise PlenoptrackError(f"--method must be one of {', '.join(METHOD_NAMES)}, "
                               f"got {method!r}")
    if order != "auto":
        if order not in ("1", "2", "3", "4"):
            raise PlenoptrackError(f"--order must be 1-4 or auto, got {order}")
        order = int(order)
    if centroid not in ("weighted", "binary"):
        raise PlenoptrackError(f"--centroid must be weighted or binary, got {centroid!r}")
    check_output(out)
    if report is not None and report.exists() and not report.is_dir():
        raise PlenoptrackError("report path exists and is not a folder", report)
    inp = load_inputs(mla, camera=camera)
    grid, cam = inp.grid, inp.camera
    if camera is not None and grid.camera is not None:
        diff = cam.difference(grid.camera)
        if diff:
            warnings.warn(f"{camera} and the camera of {mla} differ ({diff}); the "
                          f"calibration keeps {camera}'s, so later verbs given both {out} "
                          f"and {mla} need --camera", stacklevel=1)
    tg = read_manifest(targets)
    w, dk = _image(white, grid), _image(dark, grid)
    with progress("measuring targets", len(tg)) as advance:
        cal, diag, obs = calibrate(tg, grid, spacing_mm=spacing_mm, method=method, order=order,
                                   camera=cam, samples1d=samples1d, white=w, dark=dk,
                                   origin_px=origin_px, centroid=centroid, heldout=heldout,
                                   progress=advance)
    cal.save(out)
    s = diag.summary
    typer.echo(f"{method}: {s['n_planes']} planes, {s['n_dots']} dots, {s['n_views']} views, "
               f"{s['n_observations']} observations")
    if s.get("order_selection"):
        sel = ", ".join(f"order {k}: {v:.3f}" for k, v in s["order_selection"].items())
        typer.echo(f"order {s['order']} chosen by held-out error ({sel}; in units of "
                   f"dx, dz)")
    line = f"fit residual RMS {s['rms_residual_mm'] * 1e3:.2f} um (microlens plane)"
    if s.get("condition_number"):
        line += f", condition number {s['condition_number']:.3g}"
    typer.echo(line)
    if "heldout_rms_z_mm" in s:
        typer.echo("held-out planes RMS error: x {:.4f}  y {:.4f}  z {:.4f} mm".format(
            s["heldout_rms_x_mm"], s["heldout_rms_y_mm"], s["heldout_rms_z_mm"]))
    skipped = {k: v for k, v in obs.attrs.get("skipped_views", {}).items() if v}
    if skipped:
        counts = sorted({len(v) for v in skipped.values()})
        typer.echo(f"views without usable dots (vignetted edge views, skipped): "
                   f"{'-'.join(str(c) for c in counts[::max(len(counts) - 1, 1)])} of "
                   f"{s['n_views'] + max(counts)} in {len(skipped)} of {s['n_planes']} images")
    for msg in diag.warnings:
        typer.echo(f"warning: {msg}", err=True)
    if report is not None:
        report.mkdir(parents=True, exist_ok=True)
        write_report(diag, report)
        write_table(report / "observations.csv", obs)
        typer.echo(f"report -> {report}")
    typer.echo(f"calibration -> {out}")


def check_target(cal: CalibrationFile, image: np.ndarray, grid, cam, *, z_mm: float,
                 white=None, dark=None, origin_px=None, source=None) -> pd.DataFrame:
    """Triangulate every dot of a held-out target image with a calibration.

    Returns one row per dot seen in at least 5 views: ``x_mm, y_mm, z_mm, n_views``
    (triangulated, target frame), ``i, j`` (grid node, re-indexed onto the calibration's
    origin by the triangulated positions), nominal ``X_mm, Y_mm, Z_mm`` and the errors
    ``dx_mm, dy_mm, dz_mm``, plus ``sigma_x_mm, sigma_y_mm, sigma_z_mm`` and ``rms_mm``.
    """
    import numpy as np
    import pandas as pd

    from plenoptrack.calibration.measure import dot_table
    from plenoptrack.calibration.targets import detect_target
    from plenoptrack.lightfield import decode, perspective_views

    lf = decode(image, grid, samples1d=cal.samples1d, white=white, dark=dark, camera=cam,
                raw_path=source)
    views = perspective_views(lf)
    try:
        obs = detect_target(views, spacing_mm=cal.spacing_mm, z_mm=z_mm, origin_px=origin_px)
    except PlenoptrackError as exc:
        raise PlenoptrackError(exc.reason, source) from None
    obs["plane"] = 0
    keys, _, uv, st = dot_table(obs, min_views=5)
    if not keys:
        raise PlenoptrackError("no dot was found in 5 or more views", source)
    b = cal.model.triangulate_many(uv, st)
    ij = np.array([(k[1], k[2]) for k in keys], dtype=np.int64)
    sp = cal.spacing_mm
    shift = np.rint(np.median(b.xyz[:, :2] / sp - ij, axis=0)).astype(np.int64)
    ij = ij + shift
    nominal = np.column_stack([ij * sp, np.full(len(ij), float(z_mm))])
    err = b.xyz - nominal
    sig = b.sigma
    return pd.DataFrame({
        "x_mm": b.xyz[:, 0], "y_mm": b.xyz[:, 1], "z_mm": b.xyz[:, 2],
        "n_views": b.n_views, "i": ij[:, 0], "j": ij[:, 1],
        "X_mm": nominal[:, 0], "Y_mm": nominal[:, 1], "Z_mm": nominal[:, 2],
        "dx_mm": err[:, 0], "dy_mm": err[:, 1], "dz_mm": err[:, 2],
        "sigma_x_mm": sig[:, 0], "sigma_y_mm": sig[:, 1], "sigma_z_mm": sig[:, 2],
        "rms_mm": b.rms,
    })


@app.command("check")
def check_cmd(
    cal_path: Annotated[Path, typer.Argument(metavar="CAL", help="Calibration JSON.")],
    image: Annotated[Path, typer.Argument(help="Held-out target image.")],
    z_mm: Annotated[float, typer.Option("--z-mm", help="Its depth (target frame), mm.")],
    mla: MlaOpt,
    out: Annotated[Path, typer.Option("--out", "-o", help="Dots table (CSV or .parquet).")],
    camera: CameraOpt = None,
    white: WhiteOpt = None,
    dark: DarkOpt = None,
    origin_px: OriginOpt = None,
) -> None:
    """Triangulate the dots of a held-out target image (seed Chapter III.C check).

    The optics come from --camera, else the calibration file, else the MLA file.
    """
    import math

    import numpy as np

    from plenoptrack.io import write_table

    if not math.isfinite(z_mm):
        raise PlenoptrackError("--z-mm must be finite")
    check_output(out)
    inp = load_inputs(mla, camera=camera, calibration=cal_path)
    grid, cam, cal = inp.grid, inp.camera, inp.calibration
    img = _image(image, grid)
    table = check_target(cal, img, grid, cam, z_mm=z_mm, white=_image(white, grid),
                         dark=_image(dark, grid), origin_px=origin_px, source=image)
    write_table(out, table)

    def rms(c):
        return float(np.sqrt(np.mean(table[c] ** 2)))

    typer.echo(f"{len(table)} dots (median {int(table.n_views.median())} views): RMS error "
               f"x {rms('dx_mm'):.4f}  y {rms('dy_mm'):.4f}  z {rms('dz_mm'):.4f} mm, "
               f"mean z error {table.dz_mm.mean():+.4f} mm")
    typer.echo(f"dots -> {out}")


def register(root: typer.Typer) -> None:
    root.add_typer(app, name="calibrate")
