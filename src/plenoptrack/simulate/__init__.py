"""Physically based simulator of an unfocused plenoptic camera (being written)."""

from plenoptrack.simulate.presets import seed_camera, small_camera

__all__ = ["seed_camera", "small_camera"]
