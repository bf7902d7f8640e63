"""``plenoptrack theory``: resolution theory of a rig (Hall (2019) Eqs. 10-13), at one
magnification or over a range (Table 1, Fig. 24)."""

from __future__ import annotations

import json
import math
from pathlib import Path
from typing import Annotated

import typer

from plenoptrack.errors import PlenoptrackError


def _extra_magnifications(ctx: typer.Context) -> list[float]:
    """Values after the first one of ``--magnification -0.25 -0.75`` (click takes one
    value per option; the rest arrive as extra arguments)."""
    import sys

    errors = sys.modules[typer.BadParameter.__module__]
    out = []
    for arg in ctx.args:
        try:
            out.append(float(arg))
        except ValueError:
            if arg.startswith("-"):
                raise errors.NoSuchOption(arg.split("=")[0], ctx=ctx) from None
            raise errors.UsageError(f"Got unexpected extra argument ({arg})", ctx=ctx) \
                from None
    return out


def theory(
    ctx: typer.Context,
    camera: Annotated[Path | None, typer.Option("--camera", help="Camera TOML file.")] = None,
    mla: Annotated[Path | None, typer.Option(
        "--mla", "-m", help="Take the optics from this MLA file.")] = None,
    calibration: Annotated[Path | None, typer.Option(
        "--calibration", "-c", help="Take the optics from this calibration file.")] = None,
    focal_length_mm: Annotated[
        float | None, typer.Option(help="Main-lens focal length, mm.")
    ] = None,
    magnification: Annotated[
        list[float] | None, typer.Option(
            help="Nominal magnification (negative). Several values (--magnification -0.25 "
            "-0.75, or the option repeated) give a table over that list; with --n, the first "
            "and last of N evenly spaced magnifications.")
    ] = None,
    n: Annotated[int | None, typer.Option(
        "--n", help="Number of magnifications from the first to the last --magnification.")]
    = None,
    plot: Annotated[Path | None, typer.Option(
        help="Draw dz, dx and DOF against |M| over the range into this PNG (seed Fig. 24).")]
    = None,
    microlens_pitch_mm: Annotated[float | None, typer.Option(help="Microlens pitch, mm.")] = None,
    microlens_focal_length_mm: Annotated[
        float | None, typer.Option(help="Microlens focal length, mm.")
    ] = None,
    pixel_pitch_mm: Annotated[float | None, typer.Option(help="Sensor pixel pitch, mm.")] = None,
    f_number: Annotated[float | None, typer.Option(help="Main-lens f-number.")] = None,
    as_json: Annotated[bool, typer.Option(
        "--json", help="Print a JSON object (over a range: a JSON list of such objects, "
        "each with its magnification).")] = False,
) -> None:
    """Depth of field, depth and in-plane resolution, near/far limits (seed Eqs. 10-13).

    Options given on the command line override the camera, which is --camera, else the
    one a calibration (-c) was fitted with, else the MLA file's (-m). Lengths in mm; z is
    relative to the nominal focal plane, positive away from the camera. Over a range of
    magnifications (seed Table 1) a table with one row per M is printed; --plot draws
    dz, dx and DOF against |M| (seed Fig. 24).
    """
    from plenoptrack.camera import Camera, choose_camera, resolution

    stored = []
    if calibration is not None:
        from plenoptrack.calibration.file import CalibrationFile

        stored.append((CalibrationFile.load(calibration).camera, calibration))
    if mla is not None:
        from plenoptrack.mla.grid import MicrolensGrid

        stored.append((MicrolensGrid.load(mla).camera, mla))
    explicit = Camera.from_toml(camera) if camera is not None else None
    base, _ = choose_camera(explicit, stored)
    base = base if base is not None else Camera()
    mags = list(magnification or []) + _extra_magnifications(ctx)
    if n is not None or len(mags) > 1:
        return _theory_range(base, mags, n, plot, as_json, focal_length_mm=focal_length_mm,
                             microlens_pitch_mm=microlens_pitch_mm,
                             microlens_focal_length_mm=microlens_focal_length_mm,
                             pixel_pitch_mm=pixel_pitch_mm, f_number=f_number)
    vals = {
        "focal_length_mm": (focal_length_mm, base.main_lens.focal_length_mm),
        "magnification": (mags[0] if mags else None, base.main_lens.magnification),
        "microlens_pitch_mm": (microlens_pitch_mm, base.microlens_array.pitch_mm),
        "microlens_focal_length_mm": (
            microlens_focal_length_mm, base.microlens_array.focal_length_mm),
        "pixel_pitch_mm": (pixel_pitch_mm, base.sensor.pixel_pitch_mm),
        "f_number": (f_number, base.main_lens.f_number),
    }
    kw = {k: (a if a is not None else b) for k, (a, b) in vals.items()}
    missing = [k for k, v in kw.items() if v is None and k != "f_number"]
    if missing:
        opts = ", ".join("--" + k.replace("_", "-") for k in missing)
        raise PlenoptrackError(f"theory needs {opts} (or a --camera, -c or -m file that "
                               "gives them)")
    if kw["magnification"] > 0:
        raise PlenoptrackError(
            f"magnification must be negative (the seed's sign convention), got "
            f"{kw['magnification']}; did you mean {-kw['magnification']}?"
        )
    res = resolution(**kw)
    d = res.to_dict()
    if plot is not None:
        _theory_plot(plot, [kw.pop("magnification")], kw)
    if as_json:
        clean = {k: (None if isinstance(v, float) and not math.isfinite(v) else v)
                 for k, v in d.items()}
        typer.echo(json.dumps(clean, indent=2))
        return
    from rich.console import Console
    from rich.table import Table

    table = Table(title="plenoptic resolution theory (seed Eqs. 10-13)")
    table.add_column("quantity")
    table.add_column("value", justify="right")
    rows = [
        ("depth of field DOF (Eq. 12)", f"{res.dof_mm:.3f} mm"),
        ("near limit z_N (Eq. 13)", f"{res.z_near_mm:.3f} mm"),
        ("far limit z_F (Eq. 13)", f"{res.z_far_mm:.3f} mm"),
        ("depth resolution dz (Eq. 10)", f"{res.dz_mm:.4f} mm"),
        ("in-plane resolution dx (Eq. 11)", f"{res.dx_mm * 1000:.2f} um"),
        ("object distance l_o", f"{res.l_o_mm:.3f} mm"),
        ("image distance l_i", f"{res.l_i_mm:.3f} mm"),
        ("pixels per microlens N", f"{res.pixels_per_microlens:.3f}"),
    ]
    if res.micro_image_diameter_px is not None:
        rows += [
            ("micro-image diameter", f"{res.micro_image_diameter_px:.2f} px"),
            ("image-side f-number l_i/D", f"{res.image_f_number:.2f}"),
            ("microlens f-number f_mu/p_mu", f"{res.microlens_f_number:.2f}"),
        ]
    for r in rows:
        table.add_row(*r)
    Console().print(table)


def _optics(base, **given) -> dict:
    """The optics of a range study: given options over the camera's values."""
    vals = {
        "focal_length_mm": base.main_lens.focal_length_mm,
        "microlens_pitch_mm": base.microlens_array.pitch_mm,
        "microlens_focal_length_mm": base.microlens_array.focal_length_mm,
        "pixel_pitch_mm": base.sensor.pixel_pitch_mm,
        "f_number": base.main_lens.f_number,
    }
    kw = {k: (given[k] if given.get(k) is not None else v) for k, v in vals.items()}
    missing = [k for k, v in kw.items() if v is None and k != "f_number"]
    if missing:
        opts = ", ".join("--" + k.replace("_", "-") for k in missing)
        raise PlenoptrackError(f"theory needs {opts} (or a --camera, -c or -m file that "
                               "gives them)")
    return kw


def _theory_plot(path: Path, mags, kw: dict):
    from plenoptrack.cli.common import check_output
    from plenoptrack.uncertainty import plot_theory, resolution_table

    check_output(path)
    table = resolution_table(mags, **kw)
    plot_theory(table, path)
    typer.echo(f"wrote {path}", err=True)
    return table


def _theory_range(base, mags, n, plot, as_json, **given) -> None:
    from plenoptrack.cli.common import cli_error
    from plenoptrack.uncertainty import magnification_range

    if not mags:
        raise PlenoptrackError("--n needs two --magnification values (first and last)")
    try:
        m = magnification_range(mags, n)
    except PlenoptrackError as exc:
        raise cli_error(exc) from None
    kw = _optics(base, **given)
    if plot is not None:
        table = _theory_plot(plot, m, kw)
    else:
        from plenoptrack.uncertainty import resolution_table

        table = resolution_table(m, **kw)
    if as_json:
        rows = [{k: (None if isinstance(v, float) and not math.isfinite(v) else v)
                 for k, v in r.items()} for r in table.to_dict(orient="records")]
        typer.echo(json.dumps(rows, indent=2))
        return
    from rich.console import Console
    from rich.table import Table

    out = Table(title="plenoptic resolution theory over M (seed Table 1, Eqs. 10-13)")
    for col in ("M", "DOF mm", "z_N mm", "z_F mm", "dz mm", "dx um", "l_o mm"):
        out.add_column(col, justify="right")
    for r in table.itertuples():
        out.add_row(f"{r.magnification:.4g}", f"{r.dof_mm:.3f}", f"{r.z_near_mm:.3f}",
                    f"{r.z_far_mm:.3f}", f"{r.dz_mm:.4f}", f"{r.dx_mm * 1000:.2f}",
                    f"{r.l_o_mm:.2f}")
    Console().print(out)


def register(app: typer.Typer) -> None:
    app.command("theory", context_settings={"allow_extra_args": True,
                                            "ignore_unknown_options": True})(theory)
