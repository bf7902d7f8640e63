"""Microlens grid: data structure (:mod:`.grid`) and calibration from a white image
(:mod:`.calibrate`)."""

from plenoptrack.mla.calibrate import calibrate_white
from plenoptrack.mla.grid import MicrolensGrid

__all__ = ["MicrolensGrid", "calibrate_white"]
