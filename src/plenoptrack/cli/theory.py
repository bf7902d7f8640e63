"""``plenoptrack theory``: resolution theory of a rig (Hall (2019) Eqs. 10-13)."""

from __future__ import annotations

import json
import math
from pathlib import Path
from typing import Annotated

import typer

from plenoptrack.errors import PlenoptrackError


def theory(
    camera: Annotated[Path | None, typer.Option("--camera", help="Camera TOML file.")] = None,
    mla: Annotated[Path | None, typer.Option(
        "--mla", "-m", help="Take the optics from this MLA file.")] = None,
    calibration: Annotated[Path | None, typer.Option(
        "--calibration", "-c", help="Take the optics from this calibration file.")] = None,
    focal_length_mm: Annotated[
        float | None, typer.Option(help="Main-lens focal length, mm.")
    ] = None,
    magnification: Annotated[
        float | None, typer.Option(help="Nominal magnification (negative).")
    ] = None,
    microlens_pitch_mm: Annotated[float | None, typer.Option(help="Microlens pitch, mm.")] = None,
    microlens_focal_length_mm: Annotated[
        float | None, typer.Option(help="Microlens focal length, mm.")
    ] = None,
    pixel_pitch_mm: Annotated[float | None, typer.Option(help="Sensor pixel pitch, mm.")] = None,
    f_number: Annotated[float | None, typer.Option(help="Main-lens f-number.")] = None,
    as_json: Annotated[bool, typer.Option("--json", help="Print a JSON object.")] = False,
) -> None:
    """Depth of field, depth and in-plane resolution, near/far limits (seed Eqs. 10-13).

    Options given on the command line override the camera, which is --camera, else the
    one a calibration (-c) was fitted with, else the MLA file's (-m). Lengths in mm; z is
    relative to the nominal focal plane, positive away from the camera.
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
    vals = {
        "focal_length_mm": (focal_length_mm, base.main_lens.focal_length_mm),
        "magnification": (magnification, base.main_lens.magnification),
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


def register(app: typer.Typer) -> None:
    app.command("theory")(theory)
