"""``plenoptrack views``, ``refocus`` and ``focal-stack``: light-field images of a raw frame.

Coordinates (``docs/conventions.md``): ``(u, v)`` on the main-lens aperture plane and
``(s, t)`` on the microlens plane, mm, axes parallel to the sensor columns / rows. A view
at sensor-pixel offset ``(u_px, v_px)`` = ``(du, dv)`` from the micro-image centres has
``(u, v) = -(du, dv) * p_p * l_i / f_mu``.
"""

from __future__ import annotations

import contextlib
import json
import os
import shutil
import tempfile
import uuid
from collections.abc import Iterator
from pathlib import Path
from typing import Annotated

import numpy as np
import pandas as pd
import typer

from plenoptrack.cli.common import check_output, load_grid_camera, progress
from plenoptrack.errors import PlenoptrackError
from plenoptrack.io import atomic_path, read_image, write_tiff
from plenoptrack.lightfield import (
    LightField,
    Views,
    decode,
    focal_stack,
    perspective_views,
    refocus,
)
from plenoptrack.lightfield.decode import DEFAULT_SAMPLES1D

MlaOpt = Annotated[Path, typer.Option("--mla", "-m", help="Microlens grid (MLA JSON file).")]
Samples1dOpt = Annotated[int, typer.Option(
    help="Aperture diameter in pixels: views with du^2+dv^2 < (N/2)^2 (11 -> 97 views).")]
WhiteOpt = Annotated[Path | None, typer.Option(
    "--white", help="White image for normalisation (devignetting); dim samples -> NaN.")]
DarkOpt = Annotated[Path | None, typer.Option("--dark", help="Dark frame subtracted from RAW.")]
CameraOpt = Annotated[Path | None, typer.Option(
    "--camera", help="Camera TOML (optics for mm coordinates; overrides the MLA file's).")]


def _load(raw: Path, mla: Path, camera: Path | None, white: Path | None, dark: Path | None,
          samples1d: int) -> LightField:
    """Validate every input (cheap checks first), then decode."""
    grid, use = load_grid_camera(mla, camera)
    if samples1d < 1:
        raise PlenoptrackError(f"--samples1d must be a positive integer, got {samples1d}")
    raw_img = read_image(raw)
    grid.check_image(raw_img, raw)
    white_img = dark_img = None
    if white is not None:
        white_img = read_image(white)
        grid.check_image(white_img, white)
    if dark is not None:
        dark_img = read_image(dark)
        grid.check_image(dark_img, dark)
    return decode(raw_img, grid, samples1d=samples1d, white=white_img, dark=dark_img,
                  camera=use, raw_path=raw, white_path=white, dark_path=dark)


@contextlib.contextmanager
def atomic_dir(path: Path) -> Iterator[Path]:
    """Yield a temporary folder beside ``path``; move it onto ``path`` on success.

    An existing ``path`` is replaced only when it is empty or an earlier views output
    (holds ``index.csv``); on any exception the temporary folder is removed.
    """
    path = Path(path)
    parent = path.parent if str(path.parent) else Path(".")
    if not parent.is_dir():
        raise PlenoptrackError("output folder's parent does not exist", parent)
    if path.exists():
        if not path.is_dir():
            raise PlenoptrackError("output exists and is not a folder", path)
        if any(path.iterdir()) and not (path / "index.csv").exists():
            raise PlenoptrackError("output folder is not empty and is not an earlier views "
                                   "output (no index.csv); refusing to replace it", path)
    tmp = Path(tempfile.mkdtemp(prefix=f".{path.name}.", suffix=".part", dir=parent))
    try:
        yield tmp
        if path.exists():
            old = parent / f".{path.name}.old-{uuid.uuid4().hex[:8]}"
            os.rename(path, old)
            os.rename(tmp, path)
            shutil.rmtree(old, ignore_errors=True)
        else:
            os.rename(tmp, path)
    finally:
        if tmp.exists():
            shutil.rmtree(tmp, ignore_errors=True)


def _geometry(v: Views) -> dict:
    s0, t0 = v.st0_mm
    return {"n_rows": v.shape[0], "n_cols": v.shape[1], "s0_mm": float(s0),
            "t0_mm": float(t0), "step_mm": float(v.step_mm), "x0_px": v.x0_px,
            "y0_px": v.y0_px, "step_px": v.step_px,
            "mapping": "s = s0 + col * step, t = t0 + row * step (mm, microlens plane)"}


def views_cmd(
    raw: Annotated[Path, typer.Argument(help="Raw plenoptic frame.")],
    mla: MlaOpt,
    out: Annotated[Path, typer.Option("--out", "-o", help="Output folder (replaced).")],
    samples1d: Samples1dOpt = DEFAULT_SAMPLES1D,
    white: WhiteOpt = None,
    dark: DarkOpt = None,
    camera: CameraOpt = None,
    hex_native: Annotated[bool, typer.Option(
        "--hex", help="Write the native lattice samples (no interpolation; image axes = "
        "lattice indices i, j) plus lenses.csv instead of square resampled views.")] = False,
) -> None:
    """Perspective views as float32 TIFFs plus DIR/index.csv (file,u,v,u_px,v_px).

    u, v: aperture-plane position of the view, mm; u_px, v_px: its sensor-pixel offset
    (du, dv) from the micro-image centres (u = -u_px * p_p l_i / f_mu). DIR/views.json
    gives the (s, t) mm of the view pixels. NaN marks pixels outside the microlens array
    or (with --white) vignetted samples.
    """
    lf = _load(raw, mla, camera, white, dark, samples1d)
    uv = lf.uv_mm
    import tifffile

    if hex_native:
        images, ij_min = lf.lattice_images()
        st = lf.st_mm
        c = lf.grid.centres_px
        meta = {"kind": "lattice", "layout": lf.grid.layout, "i_min": int(ij_min[0]),
                "j_min": int(ij_min[1]),
                "mapping": "pixel [row, col] = lens (i, j) = (col + i_min, row + j_min); "
                           "(s, t) of each lens in lenses.csv"}
    else:
        v = perspective_views(lf)
        images = v.images
        meta = {"kind": "square", "layout": lf.grid.layout, **_geometry(v)}
    meta.update(raw=str(raw), mla=str(mla), normalised=lf.normalised, samples1d=samples1d)
    with atomic_dir(out) as tmp, progress("writing views", lf.n_views) as advance:
        rows = []
        for m in range(lf.n_views):
            du, dv = lf.offsets_px[m]
            name = f"view_{m:03d}_du{int(round(du)):+03d}_dv{int(round(dv)):+03d}.tif"
            tifffile.imwrite(tmp / name, images[m], description=json.dumps(
                {"u_mm": float(uv[m, 0]), "v_mm": float(uv[m, 1]), "u_px": float(du),
                 "v_px": float(dv)}), metadata=None)
            rows.append((name, uv[m, 0], uv[m, 1], du, dv))
            advance()
        pd.DataFrame(rows, columns=["file", "u", "v", "u_px", "v_px"]).to_csv(
            tmp / "index.csv", index=False)
        if hex_native:
            pd.DataFrame({"i": lf.grid.indices[:, 0], "j": lf.grid.indices[:, 1],
                          "s_mm": st[:, 0], "t_mm": st[:, 1], "x_px": c[:, 0],
                          "y_px": c[:, 1]}).to_csv(tmp / "lenses.csv", index=False)
        (tmp / "views.json").write_text(json.dumps(meta, indent=2) + "\n")
    typer.echo(f"{lf.n_views} views ({images.shape[2]}x{images.shape[1]} px) -> {out}")


def refocus_cmd(
    raw: Annotated[Path, typer.Argument(help="Raw plenoptic frame.")],
    mla: MlaOpt,
    out: Annotated[Path, typer.Option("--out", "-o", help="Output TIFF (float32).")],
    alpha: Annotated[float | None, typer.Option(
        help="Refocus parameter alpha = l_i'/l_i (1 = nominal focal plane).")] = None,
    z_mm: Annotated[float | None, typer.Option(
        "--z-mm", help="Depth, mm (+ away): from the nominal focal plane (thin lens), or "
        "in the target frame with -c.")] = None,
    calibration: Annotated[Path | None, typer.Option(
        "--calibration", "-c", help="Calibration JSON: refocus at --z-mm through it.")] = None,
    samples1d: Samples1dOpt = DEFAULT_SAMPLES1D,
    white: WhiteOpt = None,
    dark: DarkOpt = None,
    camera: CameraOpt = None,
) -> None:
    """One refocused image (seed Eq. 3, shift-and-add over the views) as float32 TIFF.

    Pixel (row, col) is at (s', t') = (s0 + col*step, t0 + row*step) mm on the refocus
    plane (given in the TIFF description). With -c the plane is Z = --z-mm in the target
    frame and pixel (s', t') shows the object point the centre view sees there; the
    calibration's ray mapping corrects distortion and misalignment.
    """
    if calibration is not None:
        if z_mm is None or alpha is not None:
            raise PlenoptrackError("with --calibration give --z-mm (target frame), not "
                                   "--alpha")
        return _refocus_calibrated(raw, mla, out, z_mm, calibration, white, dark, camera)
    if (alpha is None) == (z_mm is None):
        raise PlenoptrackError("give exactly one of --alpha or --z-mm")
    if alpha is not None and not (np.isfinite(alpha) and alpha > 0):
        raise PlenoptrackError(f"--alpha must be positive, got {alpha}")
    check_output(out)
    lf = _load(raw, mla, camera, white, dark, samples1d)
    v = perspective_views(lf)
    if z_mm is not None:
        a = float(lf.camera.optics.alpha_from_z(z_mm))
        if not (np.isfinite(a) and a > 0):
            raise PlenoptrackError(f"--z-mm {z_mm} has no real image through the main lens")
    else:
        a = float(alpha)
    img = refocus(v, a)
    z = float(lf.camera.optics.z_from_alpha(a))
    desc = {"alpha": a, "z_mm": z, **_geometry(v)}
    write_tiff(out, img, description=json.dumps(desc), metadata=None)
    typer.echo(f"refocused at alpha = {a:.6f} (z = {z:.3f} mm) -> {out}")


def _refocus_calibrated(raw, mla, out, z_mm, calibration, white, dark, camera) -> None:
    from plenoptrack.calibration.fit import CalibrationFile
    from plenoptrack.calibration.sampler import CalibratedSampler

    if not np.isfinite(z_mm):
        raise PlenoptrackError("--z-mm must be finite")
    check_output(out)
    grid, _ = load_grid_camera(mla, camera)
    cal = CalibrationFile.load(calibration, grid)
    lo, hi = cal.model.volume[2]
    if not lo - 0.1 * (hi - lo) <= z_mm <= hi + 0.1 * (hi - lo):
        raise PlenoptrackError(f"--z-mm {z_mm} is outside the calibrated depth range "
                               f"{lo:g} .. {hi:g} mm", calibration)
    lf = _load(raw, mla, camera, white, dark, cal.samples1d)
    v = perspective_views(lf)
    img = refocus(v, sampler=CalibratedSampler(cal.model, float(z_mm)))
    desc = {"z_mm": float(z_mm), "calibration": str(calibration), "method": cal.method,
            **_geometry(v)}
    write_tiff(out, img, description=json.dumps(desc), metadata=None)
    typer.echo(f"refocused at Z = {z_mm:g} mm ({cal.method} calibration) -> {out}")


def focal_stack_cmd(
    raw: Annotated[Path, typer.Argument(help="Raw plenoptic frame.")],
    mla: MlaOpt,
    out: Annotated[Path, typer.Option("--out", "-o", help="Output multi-page TIFF; the "
                                      "plane table goes beside it as .csv.")],
    n: Annotated[int, typer.Option("--n", help="Number of planes.")] = 11,
    alpha_min: Annotated[float | None, typer.Option(help="First alpha.")] = None,
    alpha_max: Annotated[float | None, typer.Option(help="Last alpha.")] = None,
    z_min: Annotated[float | None, typer.Option("--z-min", help="First depth, mm.")] = None,
    z_max: Annotated[float | None, typer.Option("--z-max", help="Last depth, mm.")] = None,
    samples1d: Samples1dOpt = DEFAULT_SAMPLES1D,
    white: WhiteOpt = None,
    dark: DarkOpt = None,
    camera: CameraOpt = None,
) -> None:
    """Refocused planes evenly spaced in alpha or in z, as a multi-page float32 TIFF plus
    STACK.csv (index,alpha,z_mm)."""
    by_alpha = alpha_min is not None or alpha_max is not None
    by_z = z_min is not None or z_max is not None
    if by_alpha == by_z or (by_alpha and None in (alpha_min, alpha_max)) or \
            (by_z and None in (z_min, z_max)):
        raise PlenoptrackError("give either --alpha-min and --alpha-max, or --z-min and "
                               "--z-max")
    if n < 1:
        raise PlenoptrackError(f"--n must be at least 1, got {n}")
    if by_alpha and not (alpha_min > 0 and alpha_max > 0):
        raise PlenoptrackError("alpha values must be positive")
    check_output(out)
    table_path = out.with_suffix(".csv")
    lf = _load(raw, mla, camera, white, dark, samples1d)
    v = perspective_views(lf)
    optics = lf.camera.optics
    if by_alpha:
        alphas = np.linspace(alpha_min, alpha_max, n)
    else:
        alphas = np.asarray(optics.alpha_from_z(np.linspace(z_min, z_max, n)), dtype=float)
        if not (np.isfinite(alphas).all() and (alphas > 0).all()):
            raise PlenoptrackError("the depth range includes planes with no real image")
    images = np.empty((n, *v.shape), dtype=np.float32)
    with progress("refocusing", n) as advance:
        for k, a in enumerate(alphas):
            images[k] = focal_stack(v, [a]).images[0]
            advance()
    table = pd.DataFrame({"index": np.arange(n), "alpha": alphas,
                          "z_mm": np.asarray(optics.z_from_alpha(alphas), dtype=float)})
    desc = json.dumps({"planes": table.to_dict(orient="list"), **_geometry(v)})
    import tifffile

    with atomic_path(out) as tmp_tif, atomic_path(table_path) as tmp_csv:
        tifffile.imwrite(tmp_tif, images, description=desc, metadata=None)
        table.to_csv(tmp_csv, index=False)
    typer.echo(f"{n} planes (alpha {alphas[0]:.5f} .. {alphas[-1]:.5f}) -> {out}, "
               f"{table_path}")


def register(app: typer.Typer) -> None:
    app.command("views")(views_cmd)
    app.command("refocus")(refocus_cmd)
    app.command("focal-stack")(focal_stack_cmd)
