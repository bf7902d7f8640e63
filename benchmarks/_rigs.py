"""Benchmark rigs: camera, pose, dot cards and rendering, described once for the
benchmarks that make them (``bench_locate_scaling.py``, ``bench_calibration.py``)."""

from __future__ import annotations

from dataclasses import dataclass

TILT = (3.0, -2.0)
MAG = -0.5


@dataclass(frozen=True)
class RigSpec:
    """A benchmark rig: camera, pose, dot cards and rendering (made once, cached)."""

    size: str  # "1600" (1600 x 1064 px) or "6600" (6600 x 4400 px)
    layout: str = "hexagonal"
    magnification: float = MAG
    rotation_deg: float = 0.0
    k1: float = 0.05
    tilt_deg: tuple[float, float] = TILT
    cards_mm: tuple[float, float] = (-13.0, 13.0)
    planes: int = 11

    @property
    def large(self) -> bool:
        return self.size == "6600"

    @property
    def rays(self) -> int:
        return 4 if self.large else 16

    def camera(self):
        from dataclasses import replace

        from plenoptrack.simulate import seed_camera, small_camera

        cam = (seed_camera(magnification=self.magnification, layout=self.layout)
               if self.large else small_camera(layout=self.layout,
                                               magnification=self.magnification))
        return replace(cam, main_lens=replace(cam.main_lens, distortion_k1=self.k1),
                       microlens_array=replace(cam.microlens_array,
                                               rotation_deg=self.rotation_deg))

    def optics(self) -> str:
        """Sensor, MLA, magnification, distortion and tilt, in words."""
        return (f"{'6600 x 4400' if self.large else '1600 x 1064'} px, {self.layout} MLA "
                f"turned {self.rotation_deg:g} deg, M {self.magnification:g}, k1 {self.k1:g}, "
                f"tilt ({self.tilt_deg[0]:g}, {self.tilt_deg[1]:g}) deg")

    def describe(self) -> str:
        return (f"{self.optics()}, DLFC on {self.planes} cards over z = "
                f"{self.cards_mm[0]:g} .. {self.cards_mm[1]:g} mm")
