"""Volumetric calibration: thin lens, Volumetric Dewarping and DLFC behind one interface."""

from plenoptrack.calibration.dlfc import DLFC
from plenoptrack.calibration.model import BatchTriangulation, LightFieldModel, Triangulation
from plenoptrack.calibration.polynomial import Polynomial, exponents
from plenoptrack.calibration.thinlens import ThinLensModel
from plenoptrack.calibration.vdw import VDW

__all__ = ["DLFC", "VDW", "BatchTriangulation", "LightFieldModel", "Polynomial", "ThinLensModel",
           "Triangulation", "exponents"]
