"""The calibration methods by name (``calibrate fit --method``, saved calibration files).

The names are :data:`plenoptrack.defaults.CALIBRATION_METHODS` (kept there, free of
imports, for the command line's option declarations); :data:`METHODS` maps each to its
model class, whose ``method`` attribute is that name. How the pipeline treats a method
(optics needed, focal stacks, polynomial order, robust re-fit) is said by the class flags
of :class:`~plenoptrack.calibration.models.base.LightFieldModel`, not by comparing names.
"""

from __future__ import annotations

from plenoptrack.calibration.models.base import LightFieldModel
from plenoptrack.calibration.models.dlfc import DLFC
from plenoptrack.calibration.models.thinlens import ThinLensModel
from plenoptrack.calibration.models.vdw import VDW
from plenoptrack.defaults import CALIBRATION_METHODS
from plenoptrack.errors import PlenoptrackError

__all__ = ["METHODS", "model_class"]

_BY_NAME: dict[str, type[LightFieldModel]] = {c.method: c for c in (DLFC, ThinLensModel, VDW)}
if set(_BY_NAME) != set(CALIBRATION_METHODS):  # pragma: no cover - a programming error
    raise ImportError(f"calibration model classes {sorted(_BY_NAME)} do not match "
                      f"plenoptrack.defaults.CALIBRATION_METHODS {CALIBRATION_METHODS}")

#: Method name -> model class, in the order of ``CALIBRATION_METHODS`` (the default first).
METHODS: dict[str, type[LightFieldModel]] = {name: _BY_NAME[name]
                                             for name in CALIBRATION_METHODS}


def model_class(method: str) -> type[LightFieldModel]:
    """The model class of a calibration method name.

    Raises
    ------
    PlenoptrackError
        For a name that is not one of :data:`METHODS`.
    """
    try:
        return METHODS[method]
    except (KeyError, TypeError):
        raise PlenoptrackError(f"unknown calibration method {method!r}; choose one of "
                               f"{', '.join(CALIBRATION_METHODS)}") from None
