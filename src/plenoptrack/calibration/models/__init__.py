"""The volumetric calibration models behind one interface (Hall (2019) Chapter III.B).

Every method is a :class:`LightFieldModel` (``(s, t) = project((X, Y, Z), (u, v))``, with
triangulation, covariance and saving on top): the thin lens with a fitted target pose
(:class:`ThinLensModel`), Volumetric Dewarping (:class:`VDW`) and the Direct Light Field
Calibration (:class:`DLFC`), the last two built on :class:`Polynomial`. :data:`METHODS`
maps the method names to the classes.

References
----------
.. [1] E. M. Hall, Development and uncertainty characterization of 3D particle location
   from refocused and perspective shifted plenoptic images, PhD dissertation, Auburn
   University, 2019.
"""

from plenoptrack.calibration.models.base import (
    BatchTriangulation,
    LightFieldModel,
    Triangulation,
)
from plenoptrack.calibration.models.dlfc import DLFC
from plenoptrack.calibration.models.polynomial import (
    Polynomial,
    PolynomialModel,
    check_planes,
    exponents,
)
from plenoptrack.calibration.models.registry import METHODS, model_class
from plenoptrack.calibration.models.thinlens import ThinLensModel
from plenoptrack.calibration.models.vdw import VDW

__all__ = ["DLFC", "METHODS", "VDW", "BatchTriangulation", "LightFieldModel", "Polynomial",
           "PolynomialModel", "ThinLensModel", "Triangulation", "check_planes", "exponents",
           "model_class"]
