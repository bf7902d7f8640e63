"""Volumetric calibration: thin lens, Volumetric Dewarping and DLFC behind one interface."""

from plenoptrack.calibration.dlfc import DLFC
from plenoptrack.calibration.model import BatchTriangulation, LightFieldModel, Triangulation
from plenoptrack.calibration.polynomial import Polynomial, exponents
from plenoptrack.calibration.thinlens import ThinLensModel

__all__ = ["DLFC", "BatchTriangulation", "LightFieldModel", "Polynomial", "ThinLensModel",
           "Triangulation", "exponents"]
