"""``plenoptrack views``, ``refocus`` and ``focal-stack``: light-field images of a raw frame.

Coordinates (``docs/conventions.md``): ``(u, v)`` on the main-lens aperture plane and
``(s, t)`` on the microlens plane, mm, axes parallel to the sensor columns / rows. A view
at sensor-pixel offset ``(u_px, v_px)`` = ``(du, dv)`` from the micro-image centres has
``(u, v) = -(du, dv) * p_p * l_i / f_mu``.

Optics are given once (``docs/calibration-and-location.md``): ``--camera``, else the
calibration file's (``-c``), else the MLA file's
(:func:`plenoptrack.cli.common.load_inputs`). Views, refocusing by ``--alpha`` or
``--shift-px`` and focal stacks over alpha or shift need none: their files then carry pixel
geometry only (``docs/conventions.md``, "Refocusing in pixel units"); ``--z-mm`` and
``--z-min/--z-max`` need the optics.

Start-up: only light modules are imported here (the CLI's ``--help`` loads every verb);
numpy, pandas, tifffile and :mod:`plenoptrack.lightfield` (numba) are imported inside the
commands.
"""

from __future__ import annotations

import contextlib
import json
import math
import os
import shutil
import tempfile
import uuid
from collections.abc import Iterator
from pathlib import Path
from typing import TYPE_CHECKING, Annotated, Any

import typer

from plenoptrack.cli.common import Inputs, check_output, load_inputs, progress
from plenoptrack.defaults import DEFAULT_SAMPLES1D
from plenoptrack.errors import PlenoptrackError

if TYPE_CHECKING:
    from plenoptrack.calibration.file import CalibrationFile
    from plenoptrack.lightfield import LightField, RefocusPlane


MlaOpt = Annotated[Path, typer.Option("--mla", "-m", help="Microlens grid (MLA JSON file).")]
Samples1dOpt = Annotated[int | None, typer.Option(
    help="Aperture diameter in pixels: views with du^2+dv^2 < (N/2)^2 (default 11 -> 97 "
    "views; with -c the calibration's).", show_default=False)]
WhiteOpt = Annotated[Path | None, typer.Option(
    "--white", help="White image for normalisation (devignetting); dim samples -> NaN.")]
DarkOpt = Annotated[Path | None, typer.Option(
    "--dark", help="Dark frame subtracted from RAW (and from the white image).")]
CameraOpt = Annotated[Path | None, typer.Option(
    "--camera", help="Camera TOML (optics for mm coordinates; overrides the calibration's "
    "and the MLA file's).")]
CalibrationOpt = Annotated[Path | None, typer.Option(
    "--calibration", "-c", help="Calibration JSON: a source of optics (after --camera, "
    "before the MLA file's); with --z-mm / --z-min, refocus through it (Z in the target "
    "frame).")]
SupersampleOpt = Annotated[int, typer.Option(
    "--supersample", min=1, help="Output grid K times finer than the views': pixel (r, c) "
    "at view pixel (r/K, c/K).")]


def _samples1d(inp: Inputs, samples1d: int | None) -> int:
    """``--samples1d``, else the calibration's, else the default."""
    if samples1d is not None:
        return int(samples1d)
    return inp.calibration.samples1d if inp.calibration is not None else DEFAULT_SAMPLES1D


def _load(raw: Path, inp: Inputs, white: Path | None, dark: Path | None,
          samples1d: int | None) -> LightField:
    """Validate every input (cheap checks first), then decode with the chosen optics.

    ``samples1d`` None: the calibration's when there is one, else the default (11).
    """
    from plenoptrack.io import read_image
    from plenoptrack.lightfield import decode

    samples1d = _samples1d(inp, samples1d)
    if samples1d < 1:
        raise PlenoptrackError(f"--samples1d must be a positive integer, got {samples1d}")
    grid = inp.grid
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
                  camera=inp.camera, raw_path=raw, white_path=white, dark_path=dark)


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


def _finite(x: float) -> float | None:
    """A number for JSON: None for NaN / inf (JSON has no NaN)."""
    return float(x) if math.isfinite(x) else None


def _plane_desc(plane: RefocusPlane) -> dict[str, Any]:
    """``shift_px`` always; ``alpha`` and ``z_mm`` where known."""
    out: dict[str, Any] = {"shift_px": float(plane.shift_px)}
    for key in ("alpha", "z_mm"):
        val = float(getattr(plane, key))
        if math.isfinite(val):
            out[key] = val
    return out


def _check_calibrated_depths(cal: CalibrationFile, zs, calibration: Path, what: str) -> None:
    """Refuse depths well outside the calibrated range (10 % margin): the polynomial
    extrapolates badly there."""
    lo, hi = (float(q) for q in cal.model.volume[2])
    margin = 0.1 * (hi - lo)
    bad = [float(z) for z in zs if not lo - margin <= z <= hi + margin]
    if bad:
        raise PlenoptrackError(f"{what} {bad[0]:g} is outside the calibrated depth range "
                               f"{lo:g} .. {hi:g} mm", calibration)


def views_cmd(
    raw: Annotated[Path, typer.Argument(help="Raw plenoptic frame.")],
    mla: MlaOpt,
    out: Annotated[Path, typer.Option("--out", "-o", help="Output folder (replaced).")],
    samples1d: Samples1dOpt = None,
    white: WhiteOpt = None,
    dark: DarkOpt = None,
    camera: CameraOpt = None,
    calibration: CalibrationOpt = None,
    hex_native: Annotated[bool, typer.Option(
        "--hex", help="Write the native lattice samples (no interpolation; image axes = "
        "lattice indices i, j) plus lenses.csv instead of square resampled views.")] = False,
) -> None:
    """Perspective views as float32 TIFFs plus DIR/index.csv (file,[u,v,]u_px,v_px).

    u_px, v_px: the view's sensor-pixel offset (du, dv) from the micro-image centres;
    u, v (only when the optics are known): its aperture-plane position, mm (u = -u_px *
    p_p l_i / f_mu). DIR/views.json gives the pixel geometry of the view pixels
    (x0_px, y0_px, step_px) and, with optics, their (s, t) mm. NaN marks pixels outside
    the microlens array or (with --white) vignetted samples. Needs no optics.
    """
    inp = load_inputs(mla, camera=camera, calibration=calibration, need_optics=False)
    lf = _load(raw, inp, white, dark, samples1d)
    import pandas as pd
    import tifffile

    from plenoptrack.lightfield import perspective_views

    known = lf.has_optics
    uv = lf.uv_mm if known else None
    if hex_native:
        images, ij_min = lf.lattice_images()
        c = lf.grid.centres_px
        meta: dict[str, Any] = {
            "kind": "lattice", "layout": lf.grid.layout, "i_min": int(ij_min[0]),
            "j_min": int(ij_min[1]),
            "mapping": "pixel [row, col] = lens (i, j) = (col + i_min, row + j_min); "
                       "centre (x_px, y_px) and, with optics, (s, t) mm of each lens in "
                       "lenses.csv"}
    else:
        v = perspective_views(lf)
        images = v.images
        meta = {"kind": "square", "layout": lf.grid.layout, **v.geometry()}
    meta.update(raw=str(raw), mla=str(mla), normalised=lf.normalised,
                samples1d=_samples1d(inp, samples1d),
                optics=inp.camera_source if known else None)
    with atomic_dir(out) as tmp, progress("writing views", lf.n_views) as advance:
        rows = []
        for m in range(lf.n_views):
            du, dv = (float(q) for q in lf.offsets_px[m])
            name = f"view_{m:03d}_du{int(round(du)):+03d}_dv{int(round(dv)):+03d}.tif"
            desc: dict[str, float] = {"u_px": du, "v_px": dv}
            row: list[Any] = [name, du, dv]
            if uv is not None:  # mm columns after the name, where they always were
                desc.update(u_mm=float(uv[m, 0]), v_mm=float(uv[m, 1]))
                row[1:1] = [float(uv[m, 0]), float(uv[m, 1])]
            tifffile.imwrite(tmp / name, images[m], description=json.dumps(desc),
                             metadata=None)
            rows.append(row)
            advance()
        cols = ["file", "u", "v", "u_px", "v_px"] if known else ["file", "u_px", "v_px"]
        pd.DataFrame(rows, columns=cols).to_csv(tmp / "index.csv", index=False)
        if hex_native:
            lenses = {"i": lf.grid.indices[:, 0], "j": lf.grid.indices[:, 1]}
            if known:
                st = lf.st_mm
                lenses.update(s_mm=st[:, 0], t_mm=st[:, 1])
            lenses.update(x_px=c[:, 0], y_px=c[:, 1])
            pd.DataFrame(lenses).to_csv(tmp / "lenses.csv", index=False)
        (tmp / "views.json").write_text(json.dumps(meta, indent=2) + "\n")
    typer.echo(f"{lf.n_views} views ({images.shape[2]}x{images.shape[1]} px) -> {out}")


def refocus_cmd(
    raw: Annotated[Path, typer.Argument(help="Raw plenoptic frame.")],
    mla: MlaOpt,
    out: Annotated[Path, typer.Option("--out", "-o", help="Output TIFF (float32).")],
    alpha: Annotated[float | None, typer.Option(
        help="Refocus parameter alpha = l_i'/l_i (1 = nominal focal plane); without optics "
        "in pixel units (docs/conventions.md).")] = None,
    z_mm: Annotated[float | None, typer.Option(
        "--z-mm", help="Depth, mm (+ away): from the nominal focal plane (thin lens), or "
        "in the target frame with -c. Needs the optics.")] = None,
    shift_px: Annotated[float | None, typer.Option(
        "--shift-px", help="Pixel-unit refocus: view (du, dv) read S*(du, dv) sensor px "
        "away (0 = nominal focal plane, > 0 is alpha < 1). Needs no optics.")] = None,
    calibration: CalibrationOpt = None,
    supersample: SupersampleOpt = 1,
    samples1d: Samples1dOpt = None,
    white: WhiteOpt = None,
    dark: DarkOpt = None,
    camera: CameraOpt = None,
) -> None:
    """One refocused image (Hall (2019) Eq. 3, shift-and-add over the views) as float32 TIFF.

    Pixel (row, col) is at micro-image-centre sensor position (x0_px + col*step_px,
    y0_px + row*step_px) and, with optics, at (s', t') = (s0 + col*step, t0 + row*step)
    mm on the refocus plane (given in the TIFF description with the shift_px used and,
    where known, alpha and z_mm). With -c and --z-mm the plane is Z in the target frame on
    a grid of target-frame millimetres, pixel (row, col) at X = x0_mm + col*step_mm,
    Y = y0_mm + row*step_mm (the calibrated field at one view pixel, --supersample times
    finer; the grid is in the description): the calibration's ray mapping corrects
    distortion and misalignment, and every depth shares the grid.
    """
    given = [v for v in (alpha, z_mm, shift_px) if v is not None]
    if len(given) != 1:
        raise PlenoptrackError("give exactly one of --alpha, --z-mm or --shift-px")
    if alpha is not None and not (math.isfinite(alpha) and alpha > 0):
        raise PlenoptrackError(f"--alpha must be positive, got {alpha}")
    for name, val in (("--z-mm", z_mm), ("--shift-px", shift_px)):
        if val is not None and not math.isfinite(val):
            raise PlenoptrackError(f"{name} must be finite, got {val}")
    check_output(out)
    inp = load_inputs(mla, camera=camera, calibration=calibration,
                      need_optics=z_mm is not None)
    cal = inp.calibration
    if cal is not None and z_mm is not None:
        _check_calibrated_depths(cal, [z_mm], calibration, "--z-mm")
        lf = _load(raw, inp, white, dark, samples1d)
        from plenoptrack.lightfield import perspective_views

        _write_object_stack(out, None, perspective_views(lf), cal, [float(z_mm)],
                            calibration, supersample)
        typer.echo(f"refocused at Z = {z_mm:g} mm ({cal.method} calibration, target-frame "
                   f"grid) -> {out}")
        return
    if z_mm is not None:
        _check_real_images(inp, [z_mm])
    lf = _load(raw, inp, white, dark, samples1d)
    from plenoptrack.io import write_tiff
    from plenoptrack.lightfield import perspective_views, refocus, refocus_plane

    v = perspective_views(lf)
    plane = refocus_plane(v, alpha, z_mm=z_mm, shift_px=shift_px)
    img = refocus(v, sampler=plane.sampler, supersample=supersample)
    desc = {**_plane_desc(plane), **v.geometry(supersample)}
    if "z_mm" in desc:
        desc["z_frame"] = "from the nominal focal plane (thin lens)"
    write_tiff(out, img, description=json.dumps(desc), metadata=None)
    what = f"shift_px = {plane.shift_px:.5g}"
    if math.isfinite(plane.alpha):
        what += f", alpha = {plane.alpha:.6f}"
    if math.isfinite(plane.z_mm):
        what += f", z = {plane.z_mm:.3f} mm"
    elif not v.has_optics:
        what += " (no optics: pixel units)"
    typer.echo(f"refocused at {what} -> {out}")


def _check_real_images(inp: Inputs, zs) -> None:
    """Thin-lens depths must have a real image (checked before decoding)."""
    import numpy as np

    a = np.asarray(inp.camera.optics.alpha_from_z(np.asarray(zs, dtype=float)), dtype=float)
    if not (np.isfinite(a).all() and (a > 0).all()):
        raise PlenoptrackError("the depth range includes planes with no real image through "
                               "the main lens" if len(a) > 1 else f"--z-mm {zs[0]:g} has no "
                               "real image through the main lens")


def focal_stack_cmd(
    raw: Annotated[Path, typer.Argument(help="Raw plenoptic frame.")],
    mla: MlaOpt,
    out: Annotated[Path, typer.Option("--out", "-o", help="Output multi-page TIFF; the "
                                      "plane table goes beside it as .csv.")],
    n: Annotated[int | None, typer.Option("--n", help="Number of planes (default 11).")] = None,
    dz: Annotated[float | None, typer.Option(
        "--dz", help="Plane spacing, mm, instead of --n (with --z-min/--z-max): planes "
        "z-min, z-min + dz, ... up to z-max.")] = None,
    alpha_min: Annotated[float | None, typer.Option(help="First alpha.")] = None,
    alpha_max: Annotated[float | None, typer.Option(help="Last alpha.")] = None,
    z_min: Annotated[float | None, typer.Option(
        "--z-min", help="First depth, mm (target frame with -c). Needs the optics.")] = None,
    z_max: Annotated[float | None, typer.Option("--z-max", help="Last depth, mm.")] = None,
    shift_min: Annotated[float | None, typer.Option(
        "--shift-min", help="First pixel-unit shift (see refocus --shift-px).")] = None,
    shift_max: Annotated[float | None, typer.Option(
        "--shift-max", help="Last pixel-unit shift.")] = None,
    calibration: CalibrationOpt = None,
    supersample: SupersampleOpt = 1,
    samples1d: Samples1dOpt = None,
    white: WhiteOpt = None,
    dark: DarkOpt = None,
    camera: CameraOpt = None,
) -> None:
    """Refocused planes evenly spaced in alpha, z or shift, as a multi-page float32 TIFF
    plus STACK.csv (index,shift_px,alpha[,z_mm]; z_mm when the optics are known).

    With -c and --z-min/--z-max each plane is the object-space plane Z of the target
    frame, refocused through the calibration onto one grid of target-frame millimetres
    for every plane (as refocus -c --z-mm; the grid is in the description, STACK.csv is
    index,z_mm), so a particle does not drift sideways through the stack; the planes are
    written one at a time. Otherwise z planes are thin lens. Alpha and shift planes need
    no optics (alpha is then in pixel units, not the physical alpha).
    """
    ranges = {"alpha": (alpha_min, alpha_max), "z": (z_min, z_max),
              "shift": (shift_min, shift_max)}
    used = [key for key, pair in ranges.items() if pair != (None, None)]
    if len(used) != 1 or None in ranges[used[0]]:
        raise PlenoptrackError("give one range: --alpha-min and --alpha-max, --z-min and "
                               "--z-max, or --shift-min and --shift-max")
    by = used[0]
    lo, hi = ranges[by]
    if not (math.isfinite(lo) and math.isfinite(hi)):
        raise PlenoptrackError(f"the --{by}-min / --{by}-max values must be finite")
    if dz is not None:
        if n is not None or by != "z":
            raise PlenoptrackError("--dz goes with --z-min/--z-max, instead of --n")
        if not (math.isfinite(dz) and dz > 0 and hi >= lo):
            raise PlenoptrackError(f"--dz must be positive and --z-max >= --z-min, got "
                                   f"--dz {dz}, {lo} .. {hi}")
        n = int(math.floor((hi - lo) / dz + 1e-9)) + 1
        hi = lo + (n - 1) * dz
    n = 11 if n is None else n
    if n < 1:
        raise PlenoptrackError(f"--n must be at least 1, got {n}")
    if by == "alpha" and not (lo > 0 and hi > 0):
        raise PlenoptrackError("alpha values must be positive")
    check_output(out)
    table_path = out.with_suffix(".csv")
    inp = load_inputs(mla, camera=camera, calibration=calibration, need_optics=by == "z")
    import numpy as np

    values = np.linspace(lo, hi, n)
    cal = inp.calibration if by == "z" else None
    kw: dict[str, Any]
    if cal is not None:
        _check_calibrated_depths(cal, (lo, hi), calibration, "depth")
        from plenoptrack.lightfield import perspective_views

        v = perspective_views(_load(raw, inp, white, dark, samples1d))
        _write_object_stack(out, table_path, v, cal, values, calibration, supersample)
        typer.echo(f"{n} planes (Z {values[0]:.5g} .. {values[-1]:.5g} mm, target-frame "
                   f"grid) -> {out}, {table_path}")
        return
    if by == "z":
        _check_real_images(inp, values)
        kw = {"z_mm": values}
    else:
        kw = {"alphas" if by == "alpha" else "shifts_px": values}
    lf = _load(raw, inp, white, dark, samples1d)
    import tifffile

    from plenoptrack.io import atomic_path
    from plenoptrack.lightfield import focal_stack, perspective_views

    v = perspective_views(lf)
    with progress("refocusing", n) as advance:
        fs = focal_stack(v, supersample=supersample, callback=advance, **kw)
    table = fs.table
    planes = {c: [_finite(float(x)) if c != "index" else int(x) for x in table[c]]
              for c in table.columns}
    desc: dict[str, Any] = {"planes": planes, **v.geometry(supersample)}
    if "z_mm" in table:
        desc["z_frame"] = "from the nominal focal plane (thin lens)"
    with atomic_path(out) as tmp_tif, atomic_path(table_path) as tmp_csv:
        tifffile.imwrite(tmp_tif, fs.images, description=json.dumps(desc), metadata=None)
        table.to_csv(tmp_csv, index=False)
    s = table["shift_px"]
    typer.echo(f"{n} planes (shift_px {s.iloc[0]:.5g} .. {s.iloc[-1]:.5g}) -> {out}, "
               f"{table_path}")


def _write_object_stack(out: Path, table_path: Path | None, views, cal, z_mm, cal_path,
                        supersample: int) -> None:
    """Object-space planes through the calibration, on the default target-frame grid,
    written to the TIFF ``out`` one page at a time (and their table to ``table_path``)."""
    import numpy as np
    import pandas as pd
    import tifffile

    from plenoptrack.calibration.stack import iter_object_planes, object_grid
    from plenoptrack.io import atomic_path

    grid = object_grid(views, cal, supersample=supersample)
    zs = np.asarray(z_mm, dtype=float)
    desc = {"planes": {"index": list(range(len(zs))), "z_mm": zs.tolist()},
            "grid": grid.to_dict(), "z_frame": "target (calibration)",
            "calibration": str(cal_path), "method": cal.method,
            "pixel": "X = x0_mm + col * step_mm, Y = y0_mm + row * step_mm"}
    if len(zs) == 1:
        desc["z_mm"] = float(zs[0])
    with progress("refocusing", len(zs)) as advance, atomic_path(out) as tmp_tif, \
            tifffile.TiffWriter(tmp_tif) as tw:
        for i, (_, img) in enumerate(iter_object_planes(views, cal, zs, grid=grid)):
            tw.write(img, description=json.dumps(desc) if i == 0 else None,
                     metadata=None, contiguous=True)
            advance()
    if table_path is not None:
        with atomic_path(table_path) as tmp_csv:
            pd.DataFrame({"index": np.arange(len(zs)), "z_mm": zs}).to_csv(tmp_csv,
                                                                           index=False)


def register(app: typer.Typer) -> None:
    app.command("views")(views_cmd)
    app.command("refocus")(refocus_cmd)
    app.command("focal-stack")(focal_stack_cmd)
