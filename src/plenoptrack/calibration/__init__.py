"""Volumetric calibration: polynomial mappings (VDW, DLFC) and triangulation."""

from plenoptrack.calibration.dlfc import DLFC, Triangulation
from plenoptrack.calibration.polynomial import Polynomial, exponents

__all__ = ["DLFC", "Polynomial", "Triangulation", "exponents"]
