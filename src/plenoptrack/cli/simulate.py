"""``plenoptrack simulate``: synthetic plenoptic frames with ground truth.

Verbs: ``camera`` (write a rig TOML), ``white`` (flat field + micro-image centres),
``dots`` (dot-card target + dot positions), ``particles`` (random spheres + their
positions), ``sequence`` (frames of a moving sphere field + per-frame truth with the true
particle ids and velocities, :mod:`plenoptrack.simulate.motion`), ``translation`` (a
static sphere field moved by known traverse steps along z,
:mod:`plenoptrack.simulate.traverse`). Images are written as
unsigned-integer TIFF (16-bit, or 32-bit for a 32-bit camera) in counts, indexed
``[row, column]``; truth tables as CSV (or Parquet when the name ends in ``.parquet``).
Lengths in mm, object positions in the target frame (x with columns, y with rows, z away
from the camera, from the nominal focal plane).
"""

from __future__ import annotations

import math
from pathlib import Path
from typing import TYPE_CHECKING, Annotated

import typer

from plenoptrack.cli.common import check_output, progress
from plenoptrack.errors import PlenoptrackError

if TYPE_CHECKING:  # imported where used (start-up time)
    from plenoptrack.camera import Camera

sim_app = typer.Typer(
    name="simulate",
    help="Synthetic plenoptic frames (white, dot targets, particle fields) with ground truth.",
    no_args_is_help=True,
)

CameraOpt = Annotated[Path, typer.Option("--camera", "-c", help="Camera TOML file.")]
OutOpt = Annotated[Path, typer.Option("--output", "-o", help="Output image (TIFF).")]
TruthOpt = Annotated[Path | None, typer.Option(
    "--truth", help="Ground-truth table (CSV/Parquet); default beside the image.")]
SeedOpt = Annotated[int, typer.Option(help="Random seed (jitter and noise).")]
NoNoiseOpt = Annotated[bool, typer.Option("--no-noise", help="Noise-free expectation.")]
RaysOpt = Annotated[int, typer.Option(help="Rays per pixel (a square number).")]
ExposureOpt = Annotated[float, typer.Option(help="White level as a fraction of full well.")]
TiltOpt = Annotated[tuple[float, float], typer.Option(
    help="Target tilt about x then y, degrees.")]
ShiftOpt = Annotated[tuple[float, float, float], typer.Option(
    help="Target translation in the camera frame, mm.")]


def _truth_path(out: Path, truth: Path | None, suffix: str) -> Path:
    if truth is not None:
        return check_output(truth)
    return out.with_name(out.stem + suffix + ".csv")


def _render_and_write(cam: Camera, scene, out: Path, truth_path: Path | None, key: str, *,
                      seed: int,
                      noise: bool, rays: int, exposure: float, tilt=(0.0, 0.0),
                      shift=(0.0, 0.0, 0.0)) -> None:
    import numpy as np

    from plenoptrack.io import atomic_path, write_tiff
    from plenoptrack.simulate import render

    check_output(out)
    if truth_path is not None:
        check_output(truth_path)
    if out.suffix.lower() not in (".tif", ".tiff"):
        raise PlenoptrackError("output image must be a .tif/.tiff file", out)
    with progress(f"rendering {out.name}", total=cam.sensor.height_px) as advance:
        res = render(cam, scene, rays_per_pixel=rays, seed=seed, noise=noise,
                     exposure=exposure, tilt_deg=tilt, translation_mm=shift, progress=advance)
    dtype = np.uint16 if cam.sensor.bit_depth <= 16 else np.uint32
    img = np.rint(res.image).astype(dtype)
    table = res.truth[key]
    if truth_path is None:  # the caller writes the truth (simulate sequence)
        write_tiff(out, img)
        typer.echo(f"wrote {out} ({img.shape[1]}x{img.shape[0]} px, "
                   f"{res.meta['seconds']:.1f} s)")
        return
    # write both or neither: the table first into a temp file, renamed after the image
    with atomic_path(truth_path) as tmp_truth:
        if truth_path.suffix.lower() == ".parquet":
            table.to_parquet(tmp_truth, index=False)
        else:
            table.to_csv(tmp_truth, index=False)
        write_tiff(out, img)
    typer.echo(f"wrote {out} ({img.shape[1]}x{img.shape[0]} px, {res.meta['seconds']:.1f} s) "
               f"and {truth_path} ({len(table)} rows)")


def _load(camera: Path) -> Camera:
    from plenoptrack.camera import Camera

    return Camera.from_toml(camera)


@sim_app.command("camera")
def camera_cmd(
    output: Annotated[Path, typer.Option("--output", "-o", help="Camera TOML to write.")],
    preset: Annotated[str, typer.Option(help="small (1600x1064 px) or seed (6600x4400 px).")]
    = "small",
    layout: Annotated[str, typer.Option(help="Microlens layout: hex or rect.")] = "hex",
    rotation_deg: Annotated[float, typer.Option(help="Microlens array rotation, degrees.")] = 0.0,
    width_px: Annotated[int | None, typer.Option(help="Sensor width, px.")] = None,
    height_px: Annotated[int | None, typer.Option(help="Sensor height, px.")] = None,
    magnification: Annotated[float, typer.Option(help="Nominal magnification (negative).")]
    = -0.5,
    focal_length_mm: Annotated[float, typer.Option(help="Main-lens focal length, mm.")]
    = 105.0,
    f_number: Annotated[float, typer.Option(help="Main-lens f-number.")] = 4.0,
    distortion_k1: Annotated[float, typer.Option(help="Radial distortion k1.")] = 0.0,
    distortion_k2: Annotated[float, typer.Option(help="Radial distortion k2.")] = 0.0,
    offset_mm: Annotated[tuple[float, float], typer.Option(
        help="Microlens (0, 0) position from the optical axis, mm.")] = (0.0, 0.0),
) -> None:
    """Write a camera TOML for simulations (the seed optics on a chosen sensor; the main
    lens may be changed)."""
    from dataclasses import replace

    from plenoptrack.camera import Camera
    from plenoptrack.io import atomic_path
    from plenoptrack.simulate import seed_camera

    lay = {"hex": "hexagonal", "hexagonal": "hexagonal", "rect": "rectangular",
           "rectangular": "rectangular"}.get(layout.lower())
    if lay is None:
        raise PlenoptrackError(f"--layout must be hex or rect, got {layout!r}")
    if preset not in ("small", "seed"):
        raise PlenoptrackError(f"--preset must be small or seed, got {preset!r}")
    if not magnification < 0:
        raise PlenoptrackError(f"--magnification must be negative, got {magnification}")
    for name, v in (("--focal-length-mm", focal_length_mm), ("--f-number", f_number)):
        if not (math.isfinite(v) and v > 0):
            raise PlenoptrackError(f"{name} must be a positive number, got {v}")
    for name, v in (("--rotation-deg", rotation_deg), ("--distortion-k1", distortion_k1),
                    ("--distortion-k2", distortion_k2), ("--offset-mm", offset_mm[0]),
                    ("--offset-mm", offset_mm[1])):
        if not math.isfinite(v):
            raise PlenoptrackError(f"{name} must be finite")
    cam = seed_camera(magnification=magnification, layout=lay)
    w, h = (1600, 1064) if preset == "small" else (6600, 4400)
    w = width_px if width_px is not None else w
    h = height_px if height_px is not None else h
    if w < 16 or h < 16:
        raise PlenoptrackError(f"sensor must be at least 16x16 px, got {w}x{h}")
    cam = replace(
        cam,
        sensor=replace(cam.sensor, width_px=w, height_px=h),
        microlens_array=replace(cam.microlens_array, rotation_deg=rotation_deg,
                                offset_x_mm=offset_mm[0], offset_y_mm=offset_mm[1]),
        main_lens=replace(cam.main_lens, focal_length_mm=focal_length_mm, f_number=f_number,
                          distortion_k1=distortion_k1, distortion_k2=distortion_k2),
    )
    cam = Camera.from_dict(cam.to_dict())  # validate
    check_output(output)
    with atomic_path(output) as tmp:
        tmp.write_text(cam.to_toml())
    typer.echo(f"wrote {output}")


@sim_app.command("white")
def white_cmd(
    camera: CameraOpt,
    output: OutOpt,
    truth: TruthOpt = None,
    seed: SeedOpt = 0,
    no_noise: NoNoiseOpt = False,
    rays_per_pixel: RaysOpt = 64,
    exposure: ExposureOpt = 0.7,
) -> None:
    """White (flat-field) image; truth: micro-image centres (i, j, x_px, y_px, inside)."""
    from plenoptrack.simulate import White

    cam = _load(camera)
    _render_and_write(cam, White(), output, _truth_path(output, truth, "_centres"),
                      "micro_images", seed=seed, noise=not no_noise, rays=rays_per_pixel,
                      exposure=exposure)


@sim_app.command("dots")
def dots_cmd(
    camera: CameraOpt,
    output: OutOpt,
    z_mm: Annotated[float, typer.Option(help="Card depth from the nominal focal plane, mm.")],
    spacing_mm: Annotated[float, typer.Option(help="Dot spacing, mm.")],
    dot_diameter_mm: Annotated[float, typer.Option(help="Dot diameter, mm.")],
    truth: TruthOpt = None,
    bright: Annotated[bool, typer.Option("--bright", help="Bright dots on black.")] = False,
    extent_mm: Annotated[tuple[float, float] | None, typer.Option(
        help="Printed area width height, mm (default: unbounded).")] = None,
    tilt_deg: TiltOpt = (0.0, 0.0),
    shift_mm: ShiftOpt = (0.0, 0.0, 0.0),
    seed: SeedOpt = 0,
    no_noise: NoNoiseOpt = False,
    rays_per_pixel: RaysOpt = 64,
    exposure: ExposureOpt = 0.7,
) -> None:
    """Dot-card target; truth: dots (i, j, x_mm, y_mm, z_mm target frame, camera frame, ...)."""
    from plenoptrack.simulate import DotCard

    cam = _load(camera)
    scene = DotCard(z_mm=z_mm, spacing_mm=spacing_mm, dot_diameter_mm=dot_diameter_mm,
                    dark_dots=not bright, extent_mm=extent_mm)
    _render_and_write(cam, scene, output, _truth_path(output, truth, "_dots"), "dots",
                      seed=seed, noise=not no_noise, rays=rays_per_pixel, exposure=exposure,
                      tilt=tilt_deg, shift=shift_mm)


@sim_app.command("targets")
def targets_cmd(
    camera: CameraOpt,
    out_dir: Annotated[Path, typer.Option("--out-dir", "-o", help="Folder for the images, "
                                          "their truth tables and targets.csv.")],
    z_mm: Annotated[tuple[float, float], typer.Option(help="First and last card depth, mm.")],
    planes: Annotated[int, typer.Option(help="Number of card depths (evenly spaced).")],
    spacing_mm: Annotated[float, typer.Option(help="Dot spacing, mm.")],
    dot_diameter_mm: Annotated[float, typer.Option(help="Dot diameter, mm.")],
    bright: Annotated[bool, typer.Option("--bright", help="Bright dots on black.")] = False,
    tilt_deg: TiltOpt = (0.0, 0.0),
    shift_mm: ShiftOpt = (0.0, 0.0, 0.0),
    seed: SeedOpt = 0,
    no_noise: NoNoiseOpt = False,
    rays_per_pixel: RaysOpt = 64,
    exposure: ExposureOpt = 0.7,
) -> None:
    """A calibration series: one card per depth (a traverse along the camera axis; the rig
    pose --tilt-deg/--shift-mm is the same for all) plus OUT_DIR/targets.csv (file,z_mm)
    for `plenoptrack calibrate fit`."""
    import numpy as np
    import pandas as pd

    from plenoptrack.io import atomic_path
    from plenoptrack.simulate import DotCard

    if planes < 1:
        raise PlenoptrackError(f"--planes must be at least 1, got {planes}")
    if not out_dir.is_dir():
        if out_dir.exists():
            raise PlenoptrackError("output path exists and is not a folder", out_dir)
        out_dir.mkdir(parents=True)
    cam = _load(camera)
    rows = []
    for k, z in enumerate(np.linspace(z_mm[0], z_mm[1], planes)):
        name = f"card_z{z:+06.2f}mm.tif"
        scene = DotCard(z_mm=float(z), spacing_mm=spacing_mm, dot_diameter_mm=dot_diameter_mm,
                        dark_dots=not bright)
        _render_and_write(cam, scene, out_dir / name, out_dir / f"card_z{z:+06.2f}mm_dots.csv",
                          "dots", seed=seed + k, noise=not no_noise, rays=rays_per_pixel,
                          exposure=exposure, tilt=tilt_deg, shift=shift_mm)
        rows.append((name, float(z)))
    manifest = out_dir / "targets.csv"
    with atomic_path(manifest) as tmp:
        pd.DataFrame(rows, columns=["file", "z_mm"]).to_csv(tmp, index=False)
    typer.echo(f"manifest -> {manifest}")


@sim_app.command("particles")
def particles_cmd(
    camera: CameraOpt,
    output: OutOpt,
    n: Annotated[int, typer.Option("-n", "--n", help="Number of spheres.")] = 40,
    diameter_mm: Annotated[tuple[float, float], typer.Option(
        help="Diameter range min max, mm.")] = (0.5, 1.0),
    z_lim: Annotated[tuple[float, float], typer.Option(help="Depth range, mm.")] = (-10.0, 10.0),
    xy_fill: Annotated[float, typer.Option(
        help="Fraction of the field of view (at z=0) the centres are drawn in.")] = 0.9,
    min_separation_mm: Annotated[float, typer.Option(help="Smallest surface gap, mm.")] = 0.0,
    table: Annotated[Path | None, typer.Option(
        help="Use these spheres (x_mm,y_mm,z_mm,diameter_mm) instead of random ones.")] = None,
    truth: TruthOpt = None,
    bright: Annotated[bool, typer.Option(
        "--bright", help="Bright particles on black (default: backlit shadows).")] = False,
    tilt_deg: TiltOpt = (0.0, 0.0),
    shift_mm: ShiftOpt = (0.0, 0.0, 0.0),
    seed: SeedOpt = 0,
    no_noise: NoNoiseOpt = False,
    rays_per_pixel: RaysOpt = 64,
    exposure: ExposureOpt = 0.7,
) -> None:
    """Field of opaque spheres; truth: x_mm, y_mm, z_mm, diameter_mm (+ camera frame)."""
    import pandas as pd

    from plenoptrack.io import read_table
    from plenoptrack.simulate import Rig, SphereField, random_spheres

    cam = _load(camera)
    if table is not None:
        spheres = read_table(table)
    else:
        if not 0 < xy_fill <= 2:
            raise PlenoptrackError(f"--xy-fill must be in (0, 2], got {xy_fill}")
        if z_lim[1] < z_lim[0]:
            raise PlenoptrackError(f"--z-lim must be min max, got {z_lim}")
        hw, hh = Rig.from_camera(cam).field_of_view_mm(0.0)
        vol = ((-hw * xy_fill, hw * xy_fill), (-hh * xy_fill, hh * xy_fill), tuple(z_lim))
        spheres = random_spheres(n, vol, tuple(diameter_mm), seed=seed,
                                 min_separation=min_separation_mm)
    scene = SphereField(pd.DataFrame(spheres), backlit=not bright)
    _render_and_write(cam, scene, output, _truth_path(output, truth, "_truth"), "spheres",
                      seed=seed, noise=not no_noise, rays=rays_per_pixel, exposure=exposure,
                      tilt=tilt_deg, shift=shift_mm)


#: library parameter -> ``simulate sequence`` option (errors are printed with the option)
SEQUENCE_OPTION_OF = {
    name: name for name in (
        "frames", "dt_s", "t0_s", "velocity_mm_s", "rate_deg_s", "axis", "centre_mm",
        "impact_mm", "slope_per_s", "offset_mm_s", "radius_mm", "elevation_deg",
        "diameter_mm", "gravity_axis", "gravity_mm_s2", "drop_diameter_mm",
        "drop_speed_mm_s", "t_ref_s", "n")} | {"z_lim_mm": "z_lim",
                                                "min_separation_mm": "min_separation_mm"}

_SPLASH_DEFAULT = "default: as plenoptrack.simulate.Splash.random"
Vec3 = tuple[float, float, float]


def _sequence_motion(cam: Camera, motion: str, *, n: int, diameter_mm, z_lim, xy_fill,
                     min_separation_mm, seed, velocity_mm_s, rate_deg_s, axis, centre_mm,
                     splash: dict, t_ref_s: float):
    """The motion object of ``simulate sequence`` (spheres drawn at t = 0)."""
    from plenoptrack.simulate import Rig, Rotation, Splash, Translation, random_spheres

    if motion == "splash":
        kw = {k: v for k, v in splash.items() if v is not None}
        return Splash.random(n, diameter_mm=tuple(diameter_mm), t_ref_s=t_ref_s,
                             min_separation_mm=min_separation_mm, seed=seed, **kw)
    if not 0 < xy_fill <= 2:
        raise PlenoptrackError(f"--xy-fill must be in (0, 2], got {xy_fill}")
    if z_lim[1] < z_lim[0]:
        raise PlenoptrackError(f"--z-lim must be min max, got {z_lim}")
    hw, hh = Rig.from_camera(cam).field_of_view_mm(0.0)
    vol = ((-hw * xy_fill, hw * xy_fill), (-hh * xy_fill, hh * xy_fill), tuple(z_lim))
    spheres = random_spheres(n, vol, tuple(diameter_mm), seed=seed,
                             min_separation=min_separation_mm)
    if motion == "translate":
        return Translation(spheres, velocity_mm_s)
    return Rotation(spheres, rate_deg_s, axis=axis, centre_mm=centre_mm)


@sim_app.command("sequence")
def sequence_cmd(
    camera: CameraOpt,
    out_dir: Annotated[Path, typer.Option(
        "--out-dir", "-o", help="Folder for frame_NNNN.tif, truth.csv and frames.csv.")],
    dt_s: Annotated[float, typer.Option(help="Time between frames, s.")],
    motion: Annotated[str, typer.Option(help="translate, rotate or splash.")] = "translate",
    frames: Annotated[int, typer.Option(help="Number of frames.")] = 10,
    t0_s: Annotated[float, typer.Option(
        help="Time of frame 0, s (splash: after the impact; negative shows the falling "
        "drop).")] = 0.0,
    n: Annotated[int, typer.Option("-n", "--n", help="Number of spheres (splash: secondary "
                                   "droplets).")] = 40,
    diameter_mm: Annotated[tuple[float, float], typer.Option(
        help="Diameter range min max, mm.")] = (0.5, 1.0),
    z_lim: Annotated[tuple[float, float], typer.Option(
        help="Depth range, mm: spheres are drawn in it (translate, rotate) and only spheres "
        "in it are rendered.")] = (-10.0, 10.0),
    xy_fill: Annotated[float, typer.Option(
        help="translate, rotate: fraction of the field of view (at z=0) the centres are "
        "drawn in.")] = 0.9,
    min_separation_mm: Annotated[float, typer.Option(
        help="Smallest surface gap at t = 0 (splash: at --t-ref-s), mm.")] = 0.0,
    velocity_mm_s: Annotated[tuple[float, float, float], typer.Option(
        help="translate: velocity u v w, mm/s.")] = (0.0, 0.0, 0.0),
    rate_deg_s: Annotated[float, typer.Option(
        help="rotate: angular rate, deg/s (right-handed about --axis).")] = 0.0,
    axis: Annotated[tuple[float, float, float], typer.Option(
        help="rotate: axis direction.")] = (0.0, 0.0, 1.0),
    centre_mm: Annotated[tuple[float, float, float], typer.Option(
        help="rotate: a point of the axis, mm.")] = (0.0, 0.0, 0.0),
    impact_mm: Annotated[Vec3 | None, typer.Option(
        help=f"splash: impact point x y z, mm ({_SPLASH_DEFAULT}: 0 0 0).")] = None,
    slope_per_s: Annotated[float | None, typer.Option(
        help=f"splash: slope a of the radial law u_r = a r + b, 1/s ({_SPLASH_DEFAULT}).")]
    = None,
    offset_mm_s: Annotated[float | None, typer.Option(
        help=f"splash: offset b of the radial law, mm/s ({_SPLASH_DEFAULT}).")] = None,
    radius_mm: Annotated[tuple[float, float] | None, typer.Option(
        help=f"splash: droplet distance range from the impact at --t-ref-s, mm "
        f"({_SPLASH_DEFAULT}).")] = None,
    elevation_deg: Annotated[tuple[float, float] | None, typer.Option(
        help=f"splash: droplet elevation range above the surface, deg ({_SPLASH_DEFAULT})."
    )] = None,
    gravity_axis: Annotated[str, typer.Option(
        help="splash: direction of gravity, +x -x +y -y +z -z (+y: down the image).")]
    = "+y",
    gravity_mm_s2: Annotated[float, typer.Option(
        help="splash: gravity, mm/s^2 (0: none).")] = 9806.65,
    drop_diameter_mm: Annotated[float | None, typer.Option(
        help=f"splash: impacting drop diameter d0, mm ({_SPLASH_DEFAULT}).")] = None,
    drop_speed_mm_s: Annotated[float | None, typer.Option(
        help=f"splash: impacting drop speed V0 at impact, mm/s ({_SPLASH_DEFAULT}).")]
    = None,
    t_ref_s: Annotated[float | None, typer.Option(
        help="splash: time after impact at which the droplets follow the radial law, s "
        "(default: the first frame at or after the impact).")] = None,
    bright: Annotated[bool, typer.Option(
        "--bright", help="Bright particles on black (default: backlit shadows).")] = False,
    tilt_deg: TiltOpt = (0.0, 0.0),
    shift_mm: ShiftOpt = (0.0, 0.0, 0.0),
    seed: SeedOpt = 0,
    no_noise: NoNoiseOpt = False,
    rays_per_pixel: RaysOpt = 64,
    exposure: ExposureOpt = 0.7,
) -> None:
    """Frames of a moving sphere field (translate, rotate, splash) with truth.

    Writes OUT_DIR/frame_0000.tif ..., OUT_DIR/frames.csv (file,frame,t_s) and
    OUT_DIR/truth.csv (particle,frame,t_s,x_mm,y_mm,z_mm,diameter_mm,u_mm_s,v_mm_s,w_mm_s,
    kind; particle is the true id). A sphere whose centre is out of the field of view
    (its centre-view image off the sensor) or out of --z-lim in a frame is not rendered
    in that frame and has no truth row there; it keeps its id if it comes back.
    Frame k is rendered with noise seed --seed + k.
    """
    import pandas as pd

    from plenoptrack.io import write_table
    from plenoptrack.simulate import (
        MOTIONS,
        SphereField,
        gravity_vector,
        in_view,
        sequence_truth,
    )

    if motion not in MOTIONS:
        raise PlenoptrackError(f"--motion must be one of {', '.join(MOTIONS)}, got {motion!r}")
    if not out_dir.is_dir():
        if out_dir.exists():
            raise PlenoptrackError("output path exists and is not a folder", out_dir)
        check_output(out_dir)  # its parent must exist
        out_dir.mkdir()
    cam = _load(camera)
    if t_ref_s is None:
        t_ref_s = t0_s + max(0, math.ceil(round(-t0_s / dt_s, 9))) * dt_s if dt_s > 0 \
            else 0.0
    try:
        splash = {"impact_mm": impact_mm, "slope_per_s": slope_per_s,
                  "offset_mm_s": offset_mm_s, "radius_mm": radius_mm,
                  "elevation_deg": elevation_deg, "drop_diameter_mm": drop_diameter_mm,
                  "drop_speed_mm_s": drop_speed_mm_s,
                  "gravity_mm_s2": tuple(gravity_vector(gravity_axis, gravity_mm_s2))}
        mot = _sequence_motion(cam, motion, n=n, diameter_mm=diameter_mm, z_lim=z_lim,
                               xy_fill=xy_fill, min_separation_mm=min_separation_mm,
                               seed=seed, velocity_mm_s=velocity_mm_s, rate_deg_s=rate_deg_s,
                               axis=axis, centre_mm=centre_mm, splash=splash,
                               t_ref_s=t_ref_s)
        truth = sequence_truth(mot, frames, dt_s, t0_s=t0_s)
        truth = truth[in_view(truth, cam, z_lim_mm=z_lim, tilt_deg=tilt_deg,
                              translation_mm=shift_mm)].reset_index(drop=True)
    except PlenoptrackError as exc:
        from plenoptrack.cli.common import cli_error

        raise cli_error(exc, None, SEQUENCE_OPTION_OF) from None
    rows = []
    for k in range(frames):
        name = f"frame_{k:04d}.tif"
        here = truth[truth["frame"] == k]
        scene = SphereField(here[["x_mm", "y_mm", "z_mm", "diameter_mm"]].reset_index(
            drop=True), backlit=not bright)
        _render_and_write(cam, scene, out_dir / name, None, "spheres", seed=seed + k,
                          noise=not no_noise, rays=rays_per_pixel, exposure=exposure,
                          tilt=tilt_deg, shift=shift_mm)
        rows.append((name, k, round(t0_s + k * dt_s, 12)))
    write_table(out_dir / "truth.csv", truth)
    write_table(out_dir / "frames.csv", pd.DataFrame(rows, columns=["file", "frame", "t_s"]))
    typer.echo(f"{frames} frames, {truth['particle'].nunique()} particles, {len(truth)} truth "
               f"rows -> {out_dir}")


@sim_app.command("translation")
def translation_cmd(
    camera: CameraOpt,
    out_dir: Annotated[Path, typer.Option(
        "--out-dir", "-o", help="Folder for frame_NNNN.tif, truth.csv and frames.csv.")],
    n: Annotated[int, typer.Option("-n", "--n", help="Number of spheres.")] = 20,
    traverse_mm: Annotated[tuple[float, float], typer.Option(
        help="First and last traverse position (the field's displacement along +z), mm.")]
    = (-5.0, 5.0),
    steps: Annotated[int, typer.Option(
        help="Number of frames (traverse positions, evenly spaced).")] = 11,
    diameter_mm: Annotated[tuple[float, float], typer.Option(
        help="Diameter range min max, mm.")] = (0.5, 1.0),
    z_lim: Annotated[tuple[float, float], typer.Option(
        help="Depth range the spheres are drawn in at traverse 0, mm.")] = (-2.0, 2.0),
    xy_fill: Annotated[float, typer.Option(
        help="Fraction of the field of view (at z=0) the centres are drawn in.")] = 0.8,
    min_separation_mm: Annotated[float, typer.Option(help="Smallest surface gap, mm.")]
    = 0.5,
    bright: Annotated[bool, typer.Option(
        "--bright", help="Bright particles on black (default: backlit shadows).")] = False,
    tilt_deg: TiltOpt = (0.0, 0.0),
    shift_mm: ShiftOpt = (0.0, 0.0, 0.0),
    seed: SeedOpt = 0,
    no_noise: NoNoiseOpt = False,
    rays_per_pixel: RaysOpt = 64,
    exposure: ExposureOpt = 0.7,
) -> None:
    """A static sphere field moved by known traverse steps along z (the seed's
    translation experiment, Chapter IV.C) with truth.

    Writes OUT_DIR/frame_0000.tif ..., OUT_DIR/frames.csv (file,traverse_mm,frame) for
    `plenoptrack uncertainty translation`, and OUT_DIR/truth.csv (particle,frame,
    traverse_mm,x_mm,y_mm,z_mm,diameter_mm; particle is the true id). Frame k holds every
    sphere at z + traverse[k]; a sphere whose centre-view image is off the sensor is not
    rendered there. Frame k is rendered with noise seed --seed + k.
    """
    import numpy as np
    import pandas as pd

    from plenoptrack.io import write_table
    from plenoptrack.simulate import Rig, SphereField, in_view, random_spheres, traverse_truth

    if steps < 2:
        raise PlenoptrackError(f"--steps must be at least 2, got {steps}")
    if not 0 < xy_fill <= 2:
        raise PlenoptrackError(f"--xy-fill must be in (0, 2], got {xy_fill}")
    if z_lim[1] < z_lim[0]:
        raise PlenoptrackError(f"--z-lim must be min max, got {z_lim}")
    if not out_dir.is_dir():
        if out_dir.exists():
            raise PlenoptrackError("output path exists and is not a folder", out_dir)
        check_output(out_dir)
        out_dir.mkdir()
    cam = _load(camera)
    hw, hh = Rig.from_camera(cam).field_of_view_mm(0.0)
    vol = ((-hw * xy_fill, hw * xy_fill), (-hh * xy_fill, hh * xy_fill), tuple(z_lim))
    spheres = random_spheres(n, vol, tuple(diameter_mm), seed=seed,
                             min_separation=min_separation_mm)
    traverse = np.linspace(traverse_mm[0], traverse_mm[1], steps)
    truth = traverse_truth(pd.DataFrame(spheres), traverse)
    far = float(np.abs(truth["z_mm"]).max()) + 1.0
    truth = truth[in_view(truth, cam, z_lim_mm=(-far, far), tilt_deg=tilt_deg,
                          translation_mm=shift_mm)].reset_index(drop=True)
    rows = []
    for k, t in enumerate(traverse):
        name = f"frame_{k:04d}.tif"
        here = truth[truth["frame"] == k]
        scene = SphereField(here[["x_mm", "y_mm", "z_mm", "diameter_mm"]].reset_index(
            drop=True), backlit=not bright)
        _render_and_write(cam, scene, out_dir / name, None, "spheres", seed=seed + k,
                          noise=not no_noise, rays=rays_per_pixel, exposure=exposure,
                          tilt=tilt_deg, shift=shift_mm)
        rows.append((name, round(float(t), 12), k))
    write_table(out_dir / "truth.csv", truth)
    write_table(out_dir / "frames.csv", pd.DataFrame(rows, columns=["file", "traverse_mm",
                                                                    "frame"]))
    typer.echo(f"{steps} frames, {truth['particle'].nunique()} particles, {len(truth)} "
               f"truth rows -> {out_dir}")


def register(app: typer.Typer) -> None:
    app.add_typer(sim_app, name="simulate")
