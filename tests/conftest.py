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
