"""Refocusing real data without optics: the printed letters of ``cwi-letters-rect``.

A real rectangular-MLA camera (``../shared/data/cwi-letters-rect``): 1280 x 960 8-bit raw,
white and dark frames, micro-images ~48 px across. The grid is calibrated from the white
image (with the dark frame) as ``plenoptrack mla calibrate`` does, without a camera, and
the views (``samples1d = 41``: 1313 views, reaching 20.4 px of the 24.1 px cell radius)
are refocused by pixel-unit shift with 1x and 4x supersampling.

The letters lie close to the nominal focal plane: the sharpness (Tenengrad) of the
letter region peaks inside the swept range at the same plane for K = 1 and K = 4, it is
higher on the negative-shift side, and the photo-consistency of the views (their
variance after shifting, a depth cue independent of the refocused image's sharpness) is
best within one plane step of that peak.
"""

from __future__ import annotations

import functools
from pathlib import Path

import numpy as np
import pytest
from scipy import ndimage

from plenoptrack.io import read_image
from plenoptrack.lightfield import Views, decode, focal_stack, perspective_views, refocus
from plenoptrack.mla import calibrate_white

SAMPLES1D = 41
#: letter region on the sensor (micro-image-centre px): right of the bright band at the
#: left (x < 350), left of the unlit right edge (x > 1100), inside the NaN border rows
REGION_X_PX = (400.0, 1060.0)
REGION_Y_PX = (100.0, 870.0)
SHIFTS = np.linspace(-2.5, 2.5, 11)  # plane step 0.5


@functools.lru_cache(maxsize=1)
def letter_views(folder: str) -> Views:
    d = Path(folder)
    white = read_image(d / "letters_ULF_M1_white.png")
    dark = read_image(d / "letters_ULF_M1_dark.png")
    grid = calibrate_white(white, dark=dark)
    lf = decode(read_image(d / "letters_ULF_M1.png"), grid, samples1d=SAMPLES1D,
                white=white, dark=dark)
    return perspective_views(lf)


def region(v: Views, shape: tuple[int, int], k: int) -> tuple[np.ndarray, np.ndarray]:
    """Row and column masks of the letter region on an image refocused with K = k."""
    geo = v.geometry(k)
    assert (geo["n_rows"], geo["n_cols"]) == shape
    x = geo["x0_px"] + np.arange(shape[1]) * geo["step_px"]
    y = geo["y0_px"] + np.arange(shape[0]) * geo["step_px"]
    return ((y >= REGION_Y_PX[0]) & (y <= REGION_Y_PX[1]),
            (x >= REGION_X_PX[0]) & (x <= REGION_X_PX[1]))


def tenengrad(img: np.ndarray) -> float:
    """Mean squared Sobel gradient (interior pixels)."""
    f = img.astype(float)
    g2 = ndimage.sobel(f, 1) ** 2 + ndimage.sobel(f, 0) ** 2
    return float(g2[1:-1, 1:-1].mean())


def focus_curve(v: Views, k: int) -> np.ndarray:
    fs = focal_stack(v, shifts_px=SHIFTS, supersample=k)
    rows, cols = region(v, fs.images.shape[1:], k)
    out = []
    for img in fs.images:
        sub = img[np.ix_(rows, cols)]
        assert np.isfinite(sub).all()
        out.append(tenengrad(sub))
    return np.array(out)


def test_grid_and_views(cwi_dir):
    v = letter_views(str(cwi_dir))
    g = v.grid
    assert g.layout == "rectangular" and g.n_lenses == 450 and g.camera is None
    assert g.pitch_px == pytest.approx(48.2, abs=0.1)
    assert np.hypot(*v.offsets_px.T).max() <= g.radius_px
    assert v.n_views == 1313 and v.shape == (18, 25) and not v.has_optics


def test_letters_come_into_focus_inside_the_sweep_for_k1_and_k4(cwi_dir):
    v = letter_views(str(cwi_dir))
    step = SHIFTS[1] - SHIFTS[0]
    peaks = {}
    for k in (1, 4):
        f = focus_curve(v, k)
        i = int(np.argmax(f))
        assert 0 < i < len(SHIFTS) - 1, f  # strictly inside the range
        assert f[i] > 1.5 * max(f[0], f[-1])  # a real peak, not a plateau
        i0 = int(np.argmin(np.abs(SHIFTS)))
        assert f[i0 - 1] > f[i0 + 1]  # the letters lie on the negative-shift side
        peaks[k] = SHIFTS[i]
    assert abs(peaks[1] - peaks[4]) <= step
    # photo-consistency: outer views agree best (least variance across views in the
    # letter region) within one plane step of the sharpness peak
    far = np.flatnonzero(np.hypot(*v.offsets_px.T) > 12)[::12]
    rows, cols = region(v, v.shape, 1)
    trial = np.linspace(-1.5, 1.5, 13)
    cost = []
    for s in trial:
        one = np.array([refocus(v, shift_px=s, aperture=[m], min_weight=0.5) for m in far])
        cost.append(np.nanmean(np.nanvar(one[:, rows][:, :, cols], axis=0)))
    s_photo = trial[int(np.argmin(cost))]
    assert -1.0 <= s_photo < 0.0
    assert abs(s_photo - peaks[1]) <= step


def test_supersampled_refocus_contains_the_coarse_one(cwi_dir):
    """K = 4 at S = 0 sampled at pixels (4r, 4c) is the K = 1 refocus, exactly."""
    v = letter_views(str(cwi_dir))
    one = refocus(v, shift_px=0.0)
    four = refocus(v, shift_px=0.0, supersample=4)
    assert four.shape == (69, 97)
    np.testing.assert_array_equal(four[::4, ::4], one)
