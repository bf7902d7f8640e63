"""The calibration methods by name (``--method``), for loading saved files."""

from __future__ import annotations

from plenoptrack.calibration.dlfc import DLFC
from plenoptrack.calibration.model import LightFieldModel
from plenoptrack.calibration.thinlens import ThinLensModel
from plenoptrack.calibration.vdw import VDW

METHODS: dict[str, type[LightFieldModel]] = {
    "dlfc": DLFC,
    "thinlens": ThinLensModel,
    "vdw": VDW,
}
