"""Helpers used by several pipeline stages (image thresholds, background flattening,
region labelling and moments, lazy package faces).

The face imports nothing heavy: ``otsu`` and ``otsu_from_histogram`` load
:mod:`plenoptrack._shared.threshold` (and its compiled kernels) when first used.
"""

from plenoptrack._shared.lazy import lazy_exports

_HOME = {"otsu": "threshold", "otsu_from_histogram": "threshold"}

__all__ = ["otsu", "otsu_from_histogram"]

__getattr__, __dir__ = lazy_exports(__name__, _HOME, __all__)
