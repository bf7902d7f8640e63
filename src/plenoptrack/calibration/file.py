"""The calibration file: a fitted volumetric calibration saved as versioned JSON.

:class:`CalibrationFile` holds the model (any registered method), the fingerprint of the
microlens grid the targets were decoded with, the target's dot spacing, the views used and
the camera description; :meth:`CalibrationFile.load` validates a file and refuses one made
for another microlens grid. No pickle: the model is saved as its parameters
(:meth:`~plenoptrack.calibration.models.base.LightFieldModel.to_dict`).
"""

from __future__ import annotations

from dataclasses import dataclass, field
from datetime import UTC, datetime
from pathlib import Path
from typing import Any

import numpy as np

from plenoptrack import __version__
from plenoptrack.calibration.models.base import LightFieldModel
from plenoptrack.camera import Camera
from plenoptrack.errors import PlenoptrackError
from plenoptrack.io import read_json, write_json
from plenoptrack.mla.grid import MicrolensGrid

__all__ = ["FORMAT", "VERSION", "CalibrationFile", "model_of"]

#: Format name written into every calibration file.
FORMAT = "plenoptrack.calibration"
#: Version of the file layout this package writes and reads.
VERSION = 1


@dataclass
class CalibrationFile:
    """A saved volumetric calibration and where it is valid.

    Attributes
    ----------
    model : LightFieldModel
    mla_fingerprint : str
        :meth:`MicrolensGrid.fingerprint` of the grid the targets were decoded with.
    spacing_mm : float
        Dot spacing of the target.
    samples1d : int
    offsets_px : (n_views, 2) view offsets used in the fit.
    order : int or None
    summary : dict
        Diagnostics summary at fit time.
    camera : Camera or None
        The camera description the calibration was fitted with: its millimetre
        light-field coordinates ``(u, v, s, t)`` are those of this camera, so every later
        use of the calibration takes its optics from here (``--camera`` overrides).
        None in files written before it was stored.
    """

    model: LightFieldModel
    mla_fingerprint: str
    spacing_mm: float
    samples1d: int
    offsets_px: np.ndarray
    order: int | None = None
    summary: dict[str, Any] = field(default_factory=dict)
    camera: Camera | None = None

    @property
    def method(self) -> str:
        return self.model.method

    def to_dict(self) -> dict[str, Any]:
        return {
            "format": FORMAT, "version": VERSION, "plenoptrack": __version__,
            "created": datetime.now(UTC).isoformat(timespec="seconds"),
            "method": self.method, "order": self.order,
            "mla_fingerprint": self.mla_fingerprint, "spacing_mm": self.spacing_mm,
            "samples1d": self.samples1d, "views_offsets_px": np.asarray(self.offsets_px)
            .tolist(), "model": self.model.to_dict(), "summary": self.summary,
            "camera": None if self.camera is None else self.camera.to_dict(),
        }

    def save(self, path: str | Path) -> None:
        write_json(path, self.to_dict())

    @classmethod
    def load(cls, path: str | Path, grid: MicrolensGrid | None = None) -> CalibrationFile:
        """Load and validate; with ``grid``, refuse a calibration made for another grid."""
        d = read_json(path)
        if not isinstance(d, dict) or d.get("format") != FORMAT:
            raise PlenoptrackError("not a plenoptrack calibration file", path)
        if d.get("version") != VERSION:
            raise PlenoptrackError(f"calibration file version {d.get('version')} is not "
                                   f"supported (this plenoptrack reads version {VERSION})",
                                   path)
        try:
            model = LightFieldModel.from_dict(d["model"])
            cam = d.get("camera")
            cal = cls(model, str(d["mla_fingerprint"]), float(d["spacing_mm"]),
                      int(d["samples1d"]), np.asarray(d["views_offsets_px"], float),
                      d.get("order"), dict(d.get("summary", {})),
                      None if cam is None else Camera.from_dict(cam, path))
        except PlenoptrackError as exc:
            raise PlenoptrackError(exc.reason, path) from None
        except (KeyError, TypeError, ValueError) as exc:
            raise PlenoptrackError(f"calibration file is incomplete or malformed ({exc})",
                                   path) from None
        if cal.method != d.get("method"):
            raise PlenoptrackError("calibration method does not match its model", path)
        if grid is not None:
            cal.check_grid(grid, path)
        return cal

    def check_grid(self, grid: MicrolensGrid, source=None) -> None:
        if grid.fingerprint() != self.mla_fingerprint:
            raise PlenoptrackError(
                f"calibration was made with another microlens grid (fingerprint "
                f"{self.mla_fingerprint}, this grid {grid.fingerprint()}); recalibrate with "
                f"this MLA file or use the MLA file of the calibration", source)


def model_of(calibration: CalibrationFile | LightFieldModel) -> LightFieldModel:
    """The light-field model of a calibration file, or the model itself: the functions that
    need only the model accept either."""
    return calibration.model if isinstance(calibration, CalibrationFile) else calibration
