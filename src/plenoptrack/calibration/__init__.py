"""Volumetric calibration: thin lens, Volumetric Dewarping and DLFC behind one interface."""

from plenoptrack.calibration.dlfc import DLFC
from plenoptrack.calibration.fit import (
    CalibrationFile,
    TargetImage,
    calibrate,
    read_manifest,
)
from plenoptrack.calibration.model import BatchTriangulation, LightFieldModel, Triangulation
from plenoptrack.calibration.polynomial import Polynomial, exponents
from plenoptrack.calibration.thinlens import ThinLensModel
from plenoptrack.calibration.vdw import VDW

__all__ = ["DLFC", "VDW", "BatchTriangulation", "CalibrationFile", "LightFieldModel",
           "Polynomial", "TargetImage", "ThinLensModel", "Triangulation", "calibrate",
           "exponents", "read_manifest"]
