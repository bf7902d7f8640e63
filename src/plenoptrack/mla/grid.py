"""The microlens grid: where every micro-image sits on the sensor.

A :class:`MicrolensGrid` is a global lattice model plus per-lens measurements:

* the affine lattice ``c(i, j) = origin + i * a1 + j * a2`` (sensor pixels, ``x_px`` =
  column, ``y_px`` = row, centre of the top-left pixel at (0, 0)); for a hexagonal array
  ``a2`` is ``a1`` turned by 60 degrees, for a rectangular one by 90 degrees (the fit
  leaves both vectors free, so a slightly anisotropic or sheared grid is modelled);
* a smooth polynomial correction (2nd and 3rd order in normalised sensor position) for
  what an affine lattice cannot follow (a tilted or bent array);
* for each lens kept in the grid: its lattice indices, its measured sub-pixel centre
  and its relative brightness in the white image.

The *model centre* (lattice + correction) is what decoding uses; the measured centres
and their residuals are kept for diagnostics and quality control.
"""

from __future__ import annotations

import hashlib
import os
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import pandas as pd

from plenoptrack.camera import Camera
from plenoptrack.errors import PlenoptrackError
from plenoptrack.io import read_json, write_json, write_table

FORMAT = "plenoptrack.mla"
FORMAT_VERSION = 1
N_POLY = 7  # x^2, xy, y^2, x^3, x^2 y, x y^2, y^3


def poly_terms(q: np.ndarray) -> np.ndarray:
    """Polynomial correction terms of normalised positions ``q`` (N, 2) -> (N, 7)."""
    x, y = q[:, 0], q[:, 1]
    return np.stack([x * x, x * y, y * y, x**3, x * x * y, x * y * y, y**3], axis=1)


@dataclass
class MicrolensGrid:
    """Micro-image centres of a plenoptic sensor.

    Attributes
    ----------
    layout : {"hexagonal", "rectangular"}
    image_shape : tuple of int
        ``(height_px, width_px)`` of the sensor images the grid belongs to.
    origin_px : ndarray, shape (2,)
        ``(x_px, y_px)`` of lattice node (0, 0).
    basis_px : ndarray, shape (2, 2)
        Rows are the lattice vectors ``a1``, ``a2`` in pixels.
    indices : ndarray of int, shape (N, 2)
        Lattice indices ``(i, j)`` of the N lenses in the grid (micro-images fully on
        the sensor and lit in the white image).
    measured_px : ndarray, shape (N, 2)
        Measured sub-pixel centres ``(x_px, y_px)``; NaN where a lens could not be
        measured (dead or dim lenses kept in the lattice).
    brightness : ndarray, shape (N,)
        Micro-image brightness in the white image relative to the median lens.
    distortion_px : ndarray, shape (2, 7)
        Coefficients (px) of the polynomial correction in x and y, as functions of the
        normalised lattice position ``q = (c - centre) / half_diagonal``.
    camera : Camera or None
        The rig description, when known (needed for millimetre light-field coordinates).
    meta : dict
        Free-form provenance (source file, fit statistics).
    """

    layout: str
    image_shape: tuple[int, int]
    origin_px: np.ndarray
    basis_px: np.ndarray
    indices: np.ndarray
    measured_px: np.ndarray
    brightness: np.ndarray
    distortion_px: np.ndarray = field(default_factory=lambda: np.zeros((2, N_POLY)))
    camera: Camera | None = None
    meta: dict[str, Any] = field(default_factory=dict)

    def __post_init__(self) -> None:
        self.origin_px = np.asarray(self.origin_px, dtype=float).reshape(2)
        self.basis_px = np.asarray(self.basis_px, dtype=float).reshape(2, 2)
        self.indices = np.asarray(self.indices, dtype=np.int64).reshape(-1, 2)
        n = len(self.indices)
        self.measured_px = np.asarray(self.measured_px, dtype=float).reshape(n, 2)
        self.brightness = np.asarray(self.brightness, dtype=float).reshape(n)
        self.distortion_px = np.asarray(self.distortion_px, dtype=float).reshape(2, N_POLY)
        self.image_shape = (int(self.image_shape[0]), int(self.image_shape[1]))
        if self.layout not in ("hexagonal", "rectangular"):
            raise PlenoptrackError(f"unknown microlens layout {self.layout!r}")

    # ---------------------------------------------------------------- geometry
    @property
    def n_lenses(self) -> int:
        return len(self.indices)

    @property
    def sensor_centre_px(self) -> np.ndarray:
        """``((W - 1) / 2, (H - 1) / 2)``: the sensor centre in pixel coordinates."""
        h, w = self.image_shape
        return np.array([(w - 1) / 2.0, (h - 1) / 2.0])

    @property
    def half_diagonal_px(self) -> float:
        h, w = self.image_shape
        return 0.5 * float(np.hypot(w, h))

    @property
    def pitch_px(self) -> float:
        """Mean micro-image spacing (length of the two lattice vectors), px."""
        return float(np.mean(np.linalg.norm(self.basis_px, axis=1)))

    @property
    def rotation_deg(self) -> float:
        """Angle of the first lattice vector from the +x (column) axis, degrees."""
        a1 = self.basis_px[0]
        return float(np.degrees(np.arctan2(a1[1], a1[0])))

    @property
    def radius_px(self) -> float:
        """Radius of the largest circle about a centre that stays inside its own cell, px.

        Half the nearest-neighbour spacing for both layouts.
        """
        return 0.5 * float(np.min(np.linalg.norm(self.basis_px, axis=1)))

    def lattice_px(self, indices: np.ndarray) -> np.ndarray:
        """Affine lattice positions ``(x_px, y_px)`` of lattice indices (N, 2)."""
        ij = np.asarray(indices, dtype=float).reshape(-1, 2)
        return self.origin_px + ij @ self.basis_px

    def model_px(self, indices: np.ndarray) -> np.ndarray:
        """Model centres (affine lattice + polynomial correction) of lattice indices."""
        lat = self.lattice_px(indices)
        q = (lat - self.sensor_centre_px) / self.half_diagonal_px
        return lat + poly_terms(q) @ self.distortion_px.T

    @property
    def centres_px(self) -> np.ndarray:
        """Model centres ``(x_px, y_px)`` of the lenses in the grid, shape (N, 2)."""
        return self.model_px(self.indices)

    @property
    def residuals_px(self) -> np.ndarray:
        """Measured minus model centres, px (NaN where not measured)."""
        return self.measured_px - self.centres_px

    def fractional_indices(self, points_px: np.ndarray) -> np.ndarray:
        """Approximate lattice coordinates ``(i, j)`` (float) of sensor points (N, 2).

        Inverts the affine lattice, then the polynomial correction by fixed-point
        iteration (it is a small, smooth displacement).
        """
        pts = np.asarray(points_px, dtype=float).reshape(-1, 2)
        inv = np.linalg.inv(self.basis_px)
        ij = (pts - self.origin_px) @ inv
        if np.any(self.distortion_px):
            for _ in range(4):
                corr = self.model_px(ij) - self.lattice_px(ij)
                ij = (pts - corr - self.origin_px) @ inv
        return ij

    # ------------------------------------------------------------ millimetres
    def require_camera(self, *needed: str) -> Camera:
        """The camera, or a clear error naming what the MLA file lacks."""
        if self.camera is None:
            raise PlenoptrackError(
                "the microlens grid carries no camera description; millimetre light-field "
                "coordinates need the pixel pitch, microlens focal length and main-lens "
                "focal length and magnification (give a camera description)"
            )
        return self.camera

    def sensor_px_to_mm(self, points_px: np.ndarray) -> np.ndarray:
        """Sensor pixel coordinates -> sensor-plane mm relative to the sensor centre."""
        cam = self.require_camera()
        p = cam.need("sensor", "pixel_pitch_mm")
        return (np.asarray(points_px, dtype=float) - self.sensor_centre_px) * p

    def lens_positions_mm(self) -> np.ndarray:
        """Microlens centres ``(s, t)`` on the microlens plane, mm, shape (N, 2).

        The micro-image centre is the projection of the aperture centre through the
        microlens centre, so the lens sits at ``sensor_mm / ((l_i + f_mu) / l_i)``.
        """
        cam = self.require_camera()
        return self.sensor_px_to_mm(self.centres_px) / cam.micro_image_scale

    # ------------------------------------------------------------ persistence
    def fingerprint(self) -> str:
        """Short hash of the lattice (layout, shape, origin, basis, lens set).

        Calibration files store it to refuse being used with another grid.
        """
        h = hashlib.sha256()
        h.update(self.layout.encode())
        h.update(np.asarray(self.image_shape, dtype=np.int64).tobytes())
        h.update(np.round(self.origin_px, 3).tobytes())
        h.update(np.round(self.basis_px, 4).tobytes())
        h.update(np.ascontiguousarray(self.indices).tobytes())
        return h.hexdigest()[:16]

    def to_dict(self) -> dict[str, Any]:
        meas = np.where(np.isfinite(self.measured_px), np.round(self.measured_px, 4), None)
        return {
            "format": FORMAT,
            "version": FORMAT_VERSION,
            "layout": self.layout,
            "image_shape": list(self.image_shape),
            "origin_px": self.origin_px.tolist(),
            "basis_px": self.basis_px.tolist(),
            "pitch_px": self.pitch_px,
            "rotation_deg": self.rotation_deg,
            "distortion_px": self.distortion_px.tolist(),
            "n_lenses": self.n_lenses,
            "fingerprint": self.fingerprint(),
            "camera": None if self.camera is None else self.camera.to_dict(),
            "meta": self.meta,
            "lenses": {
                "i": self.indices[:, 0].tolist(),
                "j": self.indices[:, 1].tolist(),
                "x_px": meas[:, 0].tolist(),
                "y_px": meas[:, 1].tolist(),
                "brightness": np.round(self.brightness, 4).tolist(),
            },
        }

    def save(self, path: str | os.PathLike) -> None:
        """Write the grid as versioned JSON (atomically)."""
        write_json(path, self.to_dict())

    @classmethod
    def from_dict(cls, d: Any, source: str | os.PathLike | None = None) -> MicrolensGrid:
        if not isinstance(d, dict) or d.get("format") != FORMAT:
            raise PlenoptrackError("not a plenoptrack microlens-grid (MLA) file", source)
        ver = d.get("version")
        if ver != FORMAT_VERSION:
            raise PlenoptrackError(
                f"MLA file format version {ver!r} is not supported (this plenoptrack reads "
                f"version {FORMAT_VERSION}); recalibrate with 'plenoptrack mla calibrate'",
                source,
            )
        try:
            lenses = d["lenses"]
            # lenses not measured are null: NaN (numpy converts None to NaN for floats)
            mx = np.array(lenses["x_px"], dtype=float)
            my = np.array(lenses["y_px"], dtype=float)
            if mx.shape != my.shape or mx.ndim != 1:
                raise ValueError("x_px and y_px must be lists of the same length")
            meas = np.column_stack([mx, my])
            cam = None if d.get("camera") is None else Camera.from_dict(d["camera"], source)
            grid = cls(
                layout=d["layout"],
                image_shape=tuple(d["image_shape"]),
                origin_px=d["origin_px"],
                basis_px=d["basis_px"],
                indices=np.stack([lenses["i"], lenses["j"]], axis=1),
                measured_px=meas,
                brightness=lenses["brightness"],
                distortion_px=d.get("distortion_px", np.zeros((2, N_POLY))),
                camera=cam,
                meta=d.get("meta", {}),
            )
        except PlenoptrackError:
            raise
        except (KeyError, TypeError, ValueError) as exc:
            raise PlenoptrackError(f"malformed MLA file ({type(exc).__name__}: {exc})",
                                   source) from None
        if grid.n_lenses == 0:
            raise PlenoptrackError("MLA file holds no lenses", source)
        if d.get("fingerprint") not in (None, grid.fingerprint()):
            raise PlenoptrackError("MLA file is inconsistent (fingerprint mismatch); "
                                   "was it edited by hand?", source)
        return grid

    @classmethod
    def load(cls, path: str | os.PathLike) -> MicrolensGrid:
        """Read and validate an MLA JSON file."""
        return cls.from_dict(read_json(path), Path(path))

    def to_table(self) -> pd.DataFrame:
        """Table of model centres: columns ``x_px, y_px, i, j, measured_x_px,
        measured_y_px, brightness``."""
        c = self.centres_px
        return pd.DataFrame({
            "x_px": c[:, 0], "y_px": c[:, 1],
            "i": self.indices[:, 0], "j": self.indices[:, 1],
            "measured_x_px": self.measured_px[:, 0], "measured_y_px": self.measured_px[:, 1],
            "brightness": self.brightness,
        })

    def export_csv(self, path: str | os.PathLike) -> None:
        """Write the centre table (``x_px,y_px`` first) atomically."""
        write_table(path, self.to_table())

    def check_image(self, image: np.ndarray, path: str | os.PathLike | None = None) -> None:
        """Raise if ``image`` does not have the sensor shape this grid was made for."""
        if tuple(image.shape) != self.image_shape:
            raise PlenoptrackError(
                f"image is {image.shape[1]}x{image.shape[0]} px but the microlens grid was "
                f"calibrated on {self.image_shape[1]}x{self.image_shape[0]} px images", path
            )
