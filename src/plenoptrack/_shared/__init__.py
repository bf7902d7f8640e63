"""Helpers used by several pipeline stages (image thresholds, ...)."""

from plenoptrack._shared.threshold import otsu, otsu_from_histogram

__all__ = ["otsu", "otsu_from_histogram"]
