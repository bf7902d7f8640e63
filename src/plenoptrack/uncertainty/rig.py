"""The calibrated rig an uncertainty study runs on: a model and its views.

A :class:`StudyRig` is what Monte-Carlo propagation (:mod:`.propagation`) and the aperture
and views studies (:mod:`.apertures`) need: a light-field model
(:class:`~plenoptrack.calibration.models.base.LightFieldModel`,
``(s, t) = project((X, Y, Z), (u, v))``), the views' pixel offsets and aperture
coordinates ``(u, v)``, and the size of a pixel on the microlens plane (the unit of
centroid noise). It comes from a calibration file (:func:`rig_from_calibration`) or is
synthesised from a camera file as a thin-lens model of the camera with the target frame
equal to the camera frame (:func:`thin_lens_rig`).

References
----------
.. [1] E. M. Hall, Development and uncertainty characterization of 3D particle location
   from refocused and perspective shifted plenoptic images, PhD dissertation, Auburn
   University, 2019.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import TYPE_CHECKING

import numpy as np

from plenoptrack.defaults import DEFAULT_SAMPLES1D
from plenoptrack.errors import ParameterError, PlenoptrackError
from plenoptrack.uncertainty.params import PIXEL_UNITS

if TYPE_CHECKING:
    from plenoptrack.calibration.file import CalibrationFile
    from plenoptrack.calibration.models.base import LightFieldModel
    from plenoptrack.camera import Camera

__all__ = ["StudyRig", "rig_from_calibration", "thin_lens_rig"]


@dataclass(frozen=True)
class StudyRig:
    """A model with its views.

    Attributes
    ----------
    model : LightFieldModel
    offsets_px : (V, 2) ndarray
        View offsets ``(du, dv)`` from the micro-image centres, sensor px.
    uv_mm : (V, 2) ndarray
        Aperture coordinates of the views, mm.
    view_pixel_mm : float
        One view pixel on the microlens plane (the microlens pitch), mm.
    sensor_pixel_mm : float
        One sensor pixel, mm.
    volume_mm : (3, 2) ndarray
        The volume points are drawn in: X, Y, Z min/max, mm (target frame).
    """

    model: LightFieldModel
    offsets_px: np.ndarray
    uv_mm: np.ndarray
    view_pixel_mm: float
    sensor_pixel_mm: float
    volume_mm: np.ndarray

    def pixel_mm(self, unit: str = "view") -> float:
        """The noise unit, mm on the microlens plane (``unit`` in :data:`PIXEL_UNITS`)."""
        if unit not in PIXEL_UNITS:
            raise ParameterError("unit", f"must be one of {', '.join(PIXEL_UNITS)}, got "
                                 f"{unit!r}")
        return self.view_pixel_mm if unit == "view" else self.sensor_pixel_mm

    @property
    def radius_px(self) -> np.ndarray:
        """(V,) aperture radius of each view, sensor px of micro-image offset."""
        return np.hypot(self.offsets_px[:, 0], self.offsets_px[:, 1])

    def subset(self, keep: np.ndarray) -> StudyRig:
        """The same rig with only the views ``keep`` (bool mask or indices)."""
        return StudyRig(self.model, self.offsets_px[keep], self.uv_mm[keep],
                        self.view_pixel_mm, self.sensor_pixel_mm, self.volume_mm)

    def with_volume(self, volume_mm) -> StudyRig:
        vol = np.asarray(volume_mm, dtype=float)
        if vol.shape != (3, 2) or not np.isfinite(vol).all() or np.any(vol[:, 1] < vol[:, 0]):
            raise ParameterError("volume_mm", "must be a finite 3x2 [[min, max], ...] table")
        return StudyRig(self.model, self.offsets_px, self.uv_mm, self.view_pixel_mm,
                        self.sensor_pixel_mm, vol)


def _pixels(camera: Camera) -> tuple[float, float]:
    return (camera.need("microlens_array", "pitch_mm"), camera.need("sensor", "pixel_pitch_mm"))


def thin_lens_rig(camera: Camera, *, samples1d: int = DEFAULT_SAMPLES1D,
                  z_half_mm: float | None = None, xy_fill: float = 0.8) -> StudyRig:
    """A thin-lens model of ``camera`` (Hall (2019) Eq. 5, identity pose) and its views.

    Parameters
    ----------
    camera : Camera
        Needs the main lens (focal length, magnification), the microlens pitch and focal
        length and the pixel pitch.
    samples1d : int
        Aperture diameter in sensor px (the views of
        :func:`plenoptrack.lightfield.decode.view_offsets`; 11: the seed's 97 views);
        with an f-number in the camera, only views whose offset lies inside the aperture
        image behind a microlens (radius ``D f_mu / (2 l_i)``) are kept.
    z_half_mm : float, optional
        Half depth of the volume; default half the depth of field (Eq. 12), at most 10 mm.
    xy_fill : float
        Fraction of the field of view at z = 0 the volume spans in x and y.

    Returns
    -------
    StudyRig

    Examples
    --------
    >>> from plenoptrack.simulate import small_camera
    >>> rig = thin_lens_rig(small_camera())
    >>> len(rig.uv_mm)   # views inside the 9.33 px aperture image
    69
    """
    from plenoptrack.calibration.models.thinlens import ThinLensModel
    from plenoptrack.lightfield.decode import view_offsets
    from plenoptrack.simulate import Rig

    if not 0 < xy_fill <= 1:
        raise ParameterError("xy_fill", f"must be in (0, 1], got {xy_fill}")
    off = view_offsets(samples1d)
    d_px = camera.resolution().micro_image_diameter_px
    if d_px is not None:
        off = off[np.hypot(off[:, 0], off[:, 1]) <= 0.5 * d_px]
    if len(off) < 2:
        raise ParameterError("samples1d", f"gives {len(off)} view(s); at least 2 needed")
    if z_half_mm is None:
        z_half_mm = min(0.5 * camera.resolution().dof_mm, 10.0)
    if not z_half_mm > 0:
        raise ParameterError("z_half_mm", f"must be positive, got {z_half_mm}")
    hw, hh = Rig.from_camera(camera).field_of_view_mm(0.0)
    vol = np.array([[-hw * xy_fill, hw * xy_fill], [-hh * xy_fill, hh * xy_fill],
                    [-z_half_mm, z_half_mm]])
    model = ThinLensModel(camera.optics, np.zeros(3), np.zeros(3), vol)
    view_mm, sensor_mm = _pixels(camera)
    return StudyRig(model, off, -off * camera.uv_per_pixel_mm, view_mm, sensor_mm, vol)


def rig_from_calibration(cal: CalibrationFile, camera: Camera | None = None) -> StudyRig:
    """The model of a calibration file with the views it was fitted with.

    Parameters
    ----------
    cal : CalibrationFile
    camera : Camera, optional
        Overrides the calibration's camera (needed when the file stores none).

    Returns
    -------
    StudyRig
        Points are drawn in the calibrated volume.
    """
    cam = camera if camera is not None else cal.camera
    if cam is None:
        raise PlenoptrackError("the calibration stores no camera: give --camera")
    off = np.asarray(cal.offsets_px, dtype=float).reshape(-1, 2)
    if len(off) < 2:
        raise PlenoptrackError(f"the calibration has {len(off)} view(s); at least 2 needed")
    view_mm, sensor_mm = _pixels(cam)
    return StudyRig(cal.model, off, -off * cam.uv_per_pixel_mm, view_mm, sensor_mm,
                    np.asarray(cal.model.volume, dtype=float))
