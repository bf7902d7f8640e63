"""Plots of located particles: valid PNG files, outlines where the particles are."""

from __future__ import annotations

import numpy as np
import pandas as pd
import pytest

from plenoptrack.errors import PlenoptrackError
from plenoptrack.lightfield import decode, perspective_views
from plenoptrack.plots import plot_particles
from plenoptrack.simulate import SphereField, White, ideal_grid, render, small_camera

PNG_MAGIC = b"\x89PNG\r\n\x1a\n"


@pytest.fixture(scope="module")
def scene():
    cam = small_camera(width_px=400, height_px=300)
    grid = ideal_grid(cam)
    white = render(cam, White(), noise=False, rays_per_pixel=4).image
    table = pd.DataFrame({"x_mm": [-1.0, 1.0, 0.3], "y_mm": [0.5, -0.4, 0.0],
                          "z_mm": [-8.0, 5.0, 0.0], "diameter_mm": [0.8, 0.6, 0.5]})
    raw = render(cam, SphereField(table), rays_per_pixel=4, noise=False).image
    return perspective_views(decode(raw, grid, white=white)), table


def _image(path):
    import matplotlib.image as mpimg

    assert path.read_bytes()[:8] == PNG_MAGIC
    img = mpimg.imread(path)
    assert img.ndim == 3 and img.shape[0] > 100 and img.shape[1] > 100
    return img


def test_plots_are_valid_pngs_with_coloured_outlines(scene, tmp_path):
    views, table = scene
    table = table.assign(major_mm=[0.8, 0.9, 0.5], minor_mm=[0.8, 0.4, 0.5],
                         orientation_deg=[0.0, 30.0, 0.0])
    out = tmp_path / "plots"
    paths = plot_particles(out, views, table)
    assert [p.name for p in paths] == ["centre_view.png", "particles_3d.png"]
    imgs = [_image(p) for p in paths]
    # the centre view is grey except for the coloured outlines and the colour bar
    rgb = imgs[0][..., :3]
    coloured = (rgb.max(axis=-1) - rgb.min(axis=-1)) > 0.2
    assert coloured.sum() > 100
    # nothing but the two plots is left in the folder (atomic writes)
    assert sorted(p.name for p in out.iterdir()) == ["centre_view.png", "particles_3d.png"]


def test_empty_table_and_nan_sizes_still_plot(scene, tmp_path):
    views, table = scene
    empty = table.iloc[:0]
    for p in plot_particles(tmp_path, views, empty):
        _image(p)
    partial = table.assign(diameter_mm=[np.nan, 0.6, np.nan])
    partial.loc[2, "x_mm"] = np.nan  # unlocated rows are left out
    for p in plot_particles(tmp_path / "b", views, partial):
        _image(p)


def test_bad_tables_and_folders(scene, tmp_path):
    views, table = scene
    with pytest.raises(PlenoptrackError, match="z_mm"):
        plot_particles(tmp_path, views, table.drop(columns="z_mm"))
    f = tmp_path / "file"
    f.write_text("x")
    with pytest.raises(PlenoptrackError, match="file"):
        plot_particles(f, views, table)
