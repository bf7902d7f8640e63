"""Microlens grid: data structure (:mod:`.grid`) and calibration from a white image."""

from plenoptrack.mla.grid import MicrolensGrid

__all__ = ["MicrolensGrid"]
