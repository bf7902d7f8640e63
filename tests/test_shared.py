"""Helpers shared by several stages, against the library implementations they replace."""

from __future__ import annotations

import numpy as np
import pytest
from skimage.filters import threshold_otsu

from plenoptrack._shared import otsu_from_histogram


def test_otsu_from_histogram_equals_scikit_image():
    rng = np.random.default_rng(0)
    n_checked = 0
    for _ in range(2000):
        n = int(rng.integers(2, 300))
        counts = rng.integers(0, 50, n) * (rng.random(n) < 0.7)
        if np.count_nonzero(counts) < 2:
            continue
        centres = np.sort(rng.normal(0.0, 3.0, n))
        assert otsu_from_histogram(counts, centres) == float(
            threshold_otsu(hist=(counts, centres)))
        n_checked += 1
    assert n_checked > 1500


def test_otsu_splits_a_bimodal_histogram_between_its_modes():
    x = np.linspace(0.0, 1.0, 256)
    counts = np.round(1000 * (np.exp(-((x - 0.2) / 0.05) ** 2)
                              + 0.5 * np.exp(-((x - 0.8) / 0.05) ** 2))).astype(int)
    t = otsu_from_histogram(counts, x)
    assert 0.3 < t < 0.7  # in the empty gap between the modes (0.2, 0.8; width 0.05)
    assert otsu_from_histogram(counts, x) == pytest.approx(float(
        threshold_otsu(hist=(counts, x))))


def test_otsu_of_values_equals_scikit_image():
    """The dot detector's threshold: bit-identical to ``threshold_otsu`` of the values."""
    from plenoptrack._shared import otsu

    rng = np.random.default_rng(3)
    for i in range(400):
        n = int(rng.integers(2, 4000))
        v = np.concatenate([rng.normal(0.0, 1.0, n),
                            rng.normal(rng.uniform(1, 8), rng.uniform(0.1, 2), n // 3 + 1)])
        if i % 5 == 0:
            v = v.astype(np.float32)
        if i % 7 == 0:
            v = np.round(v)
        assert otsu(v) == float(threshold_otsu(v))
    assert otsu(np.full(10, 2.5)) == 2.5


def _nan_field(rng, shape, frac=0.1):
    img = rng.normal(0.0, 1.0, shape) + np.linspace(0.0, 3.0, shape[-1])
    img[rng.random(shape) < frac] = np.nan
    return img


def test_flatten_is_the_normalised_convolution_of_scipy():
    """The one box mean (dot detection and segmentation): scipy's uniform_filter of the
    filled image over that of the valid mask, with zero padding."""
    from scipy import ndimage

    from plenoptrack._shared.background import flatten

    rng = np.random.default_rng(5)
    for shape, win in [((40, 57), 15), ((3, 31, 20), 7), ((25, 25), 1), ((12, 9), 31)]:
        img = _nan_field(rng, shape)
        got = flatten(img, win)
        assert got.dtype == np.float64 and got.shape == img.shape
        for v in range(1 if img.ndim == 2 else img.shape[0]):
            one = img if img.ndim == 2 else img[v]
            valid = np.isfinite(one)
            num = ndimage.uniform_filter(np.where(valid, one, 0.0), win, mode="constant")
            den = ndimage.uniform_filter(valid.astype(float), win, mode="constant")
            want = np.where(valid, one - num / np.where(den > 0, den, 1.0), np.nan)
            np.testing.assert_allclose(got if img.ndim == 2 else got[v], want, rtol=0,
                                       atol=1e-12)
    f32 = flatten(_nan_field(rng, (2, 10, 10)).astype(np.float32), 5)
    assert f32.dtype == np.float32


def test_label_numbers_regions_as_scikit_image():
    """8-connected labels in the raster order of each region's first pixel, per view."""
    from skimage.measure import label as sk_label

    from plenoptrack._shared.regions import label

    rng = np.random.default_rng(6)
    for dtype in (np.float64, np.float32):
        sig = _nan_field(rng, (4, 37, 53)).astype(dtype)
        thr = np.array([0.5, 1.0, 1.5, np.inf])
        lab, n = label(sig, thr)
        total = 0
        for v in range(4):
            want = sk_label(sig[v] > thr[v].astype(dtype), connectivity=2)
            got = np.where(lab[v] > 0, lab[v] - total, 0)
            np.testing.assert_array_equal(got, want)
            total += int(want.max())
        assert n == total and lab[3].max() == 0


def test_compiled_otsu_of_values_equals_scikit_image():
    """The threshold of the in-plane shape kernel (compiled histogram and split)."""
    from plenoptrack._shared._threshold_kernels import otsu_values

    rng = np.random.default_rng(4)
    for i in range(400):
        n = int(rng.integers(9, 3000))
        v = np.concatenate([rng.normal(0.0, 1.0, n),
                            rng.normal(rng.uniform(1, 8), rng.uniform(0.1, 2), n // 4 + 1)])
        if i % 6 == 0:
            v = np.round(v * 4) / 4  # values on bin edges
        assert float(otsu_values(v)) == float(threshold_otsu(v))
