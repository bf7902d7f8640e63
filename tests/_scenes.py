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
