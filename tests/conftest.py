"""Shared fixtures: paths to the real data in ../shared/data (skipped when absent)."""

from __future__ import annotations

from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[1]
SHARED_DATA = REPO.parent / "shared" / "data"


@pytest.fixture
def cwi_dir() -> Path:
    """The real rectangular-MLA camera data (cicwi/plenoptomos examples)."""
    d = SHARED_DATA / "cwi-letters-rect"
    if not (d / "letters_ULF_M1_white.png").exists():
        pytest.skip(f"real data not available at {d} (it is in the project's shared/ folder)")
    return d


@pytest.fixture(scope="session")
def ideal_rig_800x600():
    """``(camera, ground-truth grid, noise-free white image)`` of the seed optics on an
    800 x 600 px sensor (shared by the segmentation and clustering tests)."""
    from plenoptrack.simulate import White, ideal_grid, render, small_camera

    cam = small_camera(width_px=800, height_px=600)
    return cam, ideal_grid(cam), render(cam, White(), noise=False, rays_per_pixel=16).image
