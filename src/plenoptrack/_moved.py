"""Old module paths of this release, kept importable after the modules moved.

The package was rearranged so that its folders follow the pipeline (``docs/design.md``);
code written against the old layout (``from plenoptrack.segment import segment_views``)
keeps working for this release. One mechanism serves every moved module: :data:`MOVED`
maps each old dotted path to the module that now holds its public names, and a finder on
:data:`sys.meta_path` (installed by ``plenoptrack/__init__.py``) answers an import of an
old path with the new module itself, after a :class:`DeprecationWarning` that names the
new path. Nothing is imported until an old path is used.

To move a module: put it where it belongs, fix the package's own imports, and add
``"old.path": "new.path"`` here. A name that moved to a different module than the rest
of its old module's names is re-exported by the new module (its ``__all__`` says so).
"""

from __future__ import annotations

import importlib
import importlib.abc
import importlib.machinery
import sys
import warnings
from types import ModuleType

#: Old dotted module path -> the module that replaced it.
MOVED: dict[str, str] = {
    # -- mla (grid calibration from white images)
    "plenoptrack.mla.calibrate": "plenoptrack.mla.white",
    # -- calibration (dot cards, volumetric models)
    "plenoptrack.targets": "plenoptrack.calibration.targets",
    "plenoptrack.calibration.model": "plenoptrack.calibration.models.base",
    "plenoptrack.calibration.thinlens": "plenoptrack.calibration.models.thinlens",
    "plenoptrack.calibration.vdw": "plenoptrack.calibration.models.vdw",
    "plenoptrack.calibration.dlfc": "plenoptrack.calibration.models.dlfc",
    "plenoptrack.calibration.polynomial": "plenoptrack.calibration.models.polynomial",
    "plenoptrack.calibration.registry": "plenoptrack.calibration.models.registry",
    # -- locate: segmentation and kernels
    "plenoptrack.segment": "plenoptrack.locate.segment",
    # -- locate: pipeline and parameters
    "plenoptrack.locate.perspective": "plenoptrack.locate.pipeline",
    # -- simulate / evaluate
    "plenoptrack.simulate.experiment": "plenoptrack.evaluate",
}


class _MovedFinder(importlib.abc.MetaPathFinder, importlib.abc.Loader):
    """Answers ``import OLD`` with the module of ``MOVED[OLD]``."""

    def find_spec(self, fullname: str, path=None, target=None):
        if fullname not in MOVED:
            return None
        return importlib.machinery.ModuleSpec(fullname, self)

    def create_module(self, spec) -> ModuleType:
        new = MOVED[spec.name]
        warnings.warn(f"{spec.name} moved to {new}; import it from there (the old path "
                      "goes in the next release)", DeprecationWarning, stacklevel=2)
        return importlib.import_module(new)

    def exec_module(self, module: ModuleType) -> None:
        """The module is the new one, already executed."""


def install() -> None:
    """Put the finder on :data:`sys.meta_path` (once)."""
    if not any(isinstance(f, _MovedFinder) for f in sys.meta_path):
        sys.meta_path.insert(0, _MovedFinder())
