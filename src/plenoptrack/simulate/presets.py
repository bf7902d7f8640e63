"""Ready-made rigs for examples, tests and benchmarks.

``seed_camera`` is the rig of the dissertation Hall (2019) (Imperx B6620 29 MP sensor,
5.5 um pixels, hexagonal 77 um / 308 um microlens array, 105 mm f/4 main lens; the project
calls that dissertation "the seed", hence the name); ``small_camera`` has the same optics
on a smaller sensor so that simulations are quick.
"""

from __future__ import annotations

from dataclasses import replace

from plenoptrack.camera import Camera, MainLens, MicrolensArray, Sensor


def seed_camera(*, magnification: float = -0.5, layout: str = "hexagonal") -> Camera:
    """The 6600 x 4400 px rig of Hall (2019) (Chapter II.A), nominal magnification
    ``magnification``."""
    return Camera(
        sensor=Sensor(pixel_pitch_mm=0.0055, width_px=6600, height_px=4400, bit_depth=16),
        microlens_array=MicrolensArray(pitch_mm=0.077, focal_length_mm=0.308, layout=layout),
        main_lens=MainLens(focal_length_mm=105.0, f_number=4.0, magnification=magnification),
    )


def small_camera(
    *,
    width_px: int = 1600,
    height_px: int = 1064,
    layout: str = "hexagonal",
    rotation_deg: float = 0.0,
    magnification: float = -0.5,
    bit_depth: int = 16,
) -> Camera:
    """The optics of Hall (2019) on a small sensor (default 1600 x 1064 px, 1.7 MP)."""
    cam = seed_camera(magnification=magnification, layout=layout)
    return replace(
        cam,
        sensor=replace(cam.sensor, width_px=width_px, height_px=height_px, bit_depth=bit_depth),
        microlens_array=replace(cam.microlens_array, rotation_deg=rotation_deg),
    )
