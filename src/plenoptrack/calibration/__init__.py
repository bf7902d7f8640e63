"""Volumetric calibration from dot-card images: thin lens, VDW and DLFC behind one interface.

The stage, in pipeline order (Hall (2019) Chapter III, Appendix B):

``manifest``      :func:`read_manifest`, :class:`TargetImage` -- the images and their depths
``targets``       :func:`detect_target` -- dots found and indexed in every view
``measure``       :func:`measure_targets` -- observations of all images, consistent indices
``measure_vdw``   :func:`measure_stack_dots` -- dot positions from focal stacks (VDW input)
``models``        :class:`LightFieldModel` and the methods (:class:`ThinLensModel`,
                  :class:`VDW`, :class:`DLFC`), :func:`fit_model`, triangulation
``diagnostics``   :func:`diagnose` -- residuals and leave-one-plane-out errors
``fit``           :func:`calibrate` -- the whole calibration; :func:`select_order`
``file``          :class:`CalibrationFile` -- the saved calibration
``sampler``       :class:`CalibratedSampler` -- refocusing through a calibration
``stack``         :func:`object_focal_stack` -- focal stacks on one target-frame mm grid

References
----------
.. [1] E. M. Hall, Development and uncertainty characterization of 3D particle location
   from refocused and perspective shifted plenoptic images, PhD dissertation, Auburn
   University, 2019.
"""

from plenoptrack.calibration.diagnostics import (
    Diagnostics,
    diagnose,
    heldout_errors,
    write_report,
)
from plenoptrack.calibration.file import CalibrationFile
from plenoptrack.calibration.fit import calibrate, select_order
from plenoptrack.calibration.manifest import TargetImage, read_manifest
from plenoptrack.calibration.measure import dot_table, measure_targets, reconcile_planes
from plenoptrack.calibration.measure_vdw import measure_stack_dots
from plenoptrack.calibration.models import (
    DLFC,
    METHODS,
    VDW,
    BatchTriangulation,
    LightFieldModel,
    Polynomial,
    ThinLensModel,
    Triangulation,
    exponents,
)
from plenoptrack.calibration.models.fitting import fit_model
from plenoptrack.calibration.sampler import CalibratedSampler
from plenoptrack.calibration.stack import (
    ObjectGrid,
    ObjectStack,
    iter_object_planes,
    object_focal_stack,
    object_grid,
)
from plenoptrack.calibration.targets import associate_grid, detect_target, find_dots

__all__ = ["DLFC", "METHODS", "VDW", "BatchTriangulation", "CalibratedSampler",
           "CalibrationFile", "Diagnostics", "LightFieldModel", "Polynomial", "TargetImage",
           "ThinLensModel", "Triangulation", "associate_grid", "calibrate", "detect_target",
           "diagnose", "dot_table", "exponents", "find_dots", "fit_model", "heldout_errors",
           "measure_stack_dots", "measure_targets", "read_manifest", "reconcile_planes",
           "select_order", "write_report", "ObjectGrid", "ObjectStack", "iter_object_planes",
           "object_focal_stack", "object_grid"]
