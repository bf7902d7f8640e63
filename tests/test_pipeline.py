"""End to end through the command line, as the README example runs it.

simulate a rig -> white image -> microlens grid -> particle frame -> views -> refocus,
checking each product against the simulator's ground truth.
"""

from __future__ import annotations

import subprocess
import sys

import numpy as np
import pandas as pd
import pytest
import tifffile

from plenoptrack.camera import Camera
from plenoptrack.mla import MicrolensGrid


def run(*args, cwd):
    r = subprocess.run([sys.executable, "-m", "plenoptrack", *map(str, args)], cwd=cwd,
                       capture_output=True, text=True, timeout=600)
    return r


@pytest.fixture(scope="module")
def workdir(tmp_path_factory):
    d = tmp_path_factory.mktemp("pipeline")
    steps = [
        ("simulate", "camera", "--preset", "small", "--width-px", "560", "--height-px", "420",
         "--rotation-deg", "0.3", "-o", "cam.toml"),
        ("simulate", "white", "--camera", "cam.toml", "-o", "white.tif"),
        ("mla", "calibrate", "white.tif", "--camera", "cam.toml", "-o", "mla.json"),
        ("mla", "export", "mla.json", "-o", "centres.csv"),
        ("simulate", "particles", "--camera", "cam.toml", "-n", "6", "--diameter-mm", "0.5",
         "1.0", "--z-lim", "-8", "8", "-o", "frame.tif"),
        ("views", "frame.tif", "-m", "mla.json", "--white", "white.tif", "-o", "views"),
        ("refocus", "frame.tif", "-m", "mla.json", "--alpha", "1.0", "-o", "refocused.tif"),
        ("focal-stack", "frame.tif", "-m", "mla.json", "--z-min", "-8", "--z-max", "8", "--n",
         "5", "-o", "stack.tif"),
    ]
    for step in steps:
        r = run(*step, cwd=d)
        assert r.returncode == 0, f"{' '.join(step)} failed:\n{r.stderr}"
    return d


def test_grid_matches_simulated_truth(workdir):
    grid = MicrolensGrid.load(workdir / "mla.json")
    truth = pd.read_csv(next(workdir.glob("white*centres*.csv")))
    truth = truth[truth["inside"].astype(bool)]
    exported = pd.read_csv(workdir / "centres.csv")
    assert list(exported.columns[:2]) == ["x_px", "y_px"]
    assert len(exported) == len(truth) == grid.n_lenses
    # nearest truth centre of each exported centre
    t = truth[["x_px", "y_px"]].to_numpy()
    e = exported[["x_px", "y_px"]].to_numpy()
    d = np.min(np.linalg.norm(e[:, None, :] - t[None, :, :], axis=2), axis=1)
    assert np.sqrt(np.mean(d**2)) <= 0.05
    assert grid.camera == Camera.from_toml(workdir / "cam.toml")


def test_views_index_and_flat_field(workdir):
    index = pd.read_csv(workdir / "views" / "index.csv")
    assert list(index.columns[:3]) == ["file", "u", "v"]
    assert len(index) == 97  # samples1d = 11: integer offsets with |d| < 5.5
    cam = Camera.from_toml(workdir / "cam.toml")
    # u = -u_px * p_p l_i / f_mu for views inside the aperture image; edge views sit at
    # the light-weighted centroid of their footprint, pulled inwards
    nominal = -index[["u_px", "v_px"]].to_numpy() * cam.uv_per_pixel_mm
    got = index[["u", "v"]].to_numpy()
    radius = cam.resolution().micro_image_diameter_px / 2
    inner = np.hypot(index.u_px, index.v_px) + 1.5 * np.sqrt(2) <= radius
    assert inner.sum() >= 9
    np.testing.assert_allclose(got[inner], nominal[inner], atol=1e-9)
    outer = np.hypot(index.u_px, index.v_px) > radius - 0.5
    assert (np.hypot(*got[outer].T) < np.hypot(*nominal[outer].T) - 1e-3).all()
    centre = index[(index["u_px"] == 0) & (index["v_px"] == 0)]["file"].iloc[0]
    img = tifffile.imread(workdir / "views" / centre)
    assert img.ndim == 2 and img.dtype == np.float32
    # white-normalised view of a backlit scene: background ~ 1, particles darker
    bg = np.nanmedian(img)
    assert bg == pytest.approx(1.0, abs=0.05)
    assert np.nanmin(img) < 0.5


def test_refocus_and_stack_outputs(workdir):
    ref = tifffile.imread(workdir / "refocused.tif")
    stack = tifffile.imread(workdir / "stack.tif")
    table = pd.read_csv(workdir / "stack.csv")
    assert stack.shape[0] == len(table) == 5 and stack.shape[1:] == ref.shape
    np.testing.assert_allclose(table["z_mm"], np.linspace(-8, 8, 5), atol=1e-9)
