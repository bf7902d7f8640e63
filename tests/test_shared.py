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
