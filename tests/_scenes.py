"""Sphere fields shared by the location tests."""

from __future__ import annotations

import numpy as np
import pandas as pd


def sphere_lattice(camera, *, fill: tuple[float, float], z_mm: tuple[float, float],
                   seed: int = 3, shape: tuple[int, int] = (5, 3),
                   diameter_mm: tuple[float, float] = (0.5, 1.0)) -> pd.DataFrame:
    """Spheres on a jittered ``shape = (columns, rows)`` lattice over the fraction
    ``fill = (fx, fy)`` of the field (object mm from the sensor size and the nominal
    magnification), one per depth step over ``z_mm`` (shuffled), jittered by +-0.2 mm:
    no two merge in more than a few views. Columns ``x_mm, y_mm, z_mm, diameter_mm``."""
    rng = np.random.default_rng(seed)
    mag = abs(camera.main_lens.magnification)
    w = camera.sensor.width_px * camera.sensor.pixel_pitch_mm / mag
    h = camera.sensor.height_px * camera.sensor.pixel_pitch_mm / mag
    fx, fy = fill
    x, y = np.meshgrid(np.linspace(-fx * w, fx * w, shape[0]),
                       np.linspace(-fy * h, fy * h, shape[1]))
    n = x.size
    return pd.DataFrame({
        "x_mm": x.ravel() + rng.uniform(-0.2, 0.2, n),
        "y_mm": y.ravel() + rng.uniform(-0.2, 0.2, n),
        "z_mm": rng.permutation(np.linspace(z_mm[0], z_mm[1], n)),
        "diameter_mm": rng.uniform(*diameter_mm, n),
    })


def ideal_rig_files(camera, folder):
    """The simulator's own rig as the files a user would hand the verbs, in ``folder``:
    ``cam.toml``, ``mla.json`` (the ideal grid), ``white.tif`` (noise-free, 16 rays per
    pixel) and ``cal.json`` (an identity-pose thin lens over +-10 mm, the calibration the
    simulator's target frame implies). Returns their paths in that order."""
    from plenoptrack.calibration.file import CalibrationFile
    from plenoptrack.calibration.models.thinlens import ThinLensModel
    from plenoptrack.io import write_tiff
    from plenoptrack.simulate import White, ideal_grid, render

    camf, mla, white, cal = (folder / n for n in ("cam.toml", "mla.json", "white.tif",
                                                   "cal.json"))
    camf.write_text(camera.to_toml())
    grid = ideal_grid(camera)
    grid.save(mla)
    write_tiff(white, np.rint(render(camera, White(), noise=False, rays_per_pixel=16).image)
               .astype(np.uint16))
    vol = np.array([[-10.0, 10.0], [-10.0, 10.0], [-10.0, 10.0]])
    CalibrationFile(ThinLensModel(camera.optics, np.zeros(3), np.zeros(3), vol),
                    grid.fingerprint(), 1.0, 11, np.zeros((0, 2)), camera=camera).save(cal)
    return camf, mla, white, cal
