"""Microlens grid: the data structure (:mod:`.grid`) and its calibration from a white
image (:mod:`.white`, the orchestrator; :mod:`.lattice` finds and fits the lattice,
:mod:`.centroids` measures the micro-images)."""

from plenoptrack.mla.grid import N_POLY, MicrolensGrid, poly_terms
from plenoptrack.mla.white import calibrate_white

__all__ = ["N_POLY", "MicrolensGrid", "calibrate_white", "poly_terms"]
