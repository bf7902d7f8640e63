"""Geometry of the simulated rig: microlens lattice, micro-image centres, poses, projection.

Frames (see ``docs/conventions.md``):

* *physical camera frame*: origin on the optical axis, x parallel to the sensor columns,
  y to the rows; the main lens at the aperture plane, the microlens array ``l_i`` behind
  it, the sensor ``f_mu`` behind the array. Light-field coordinates ``(u, v)`` (aperture)
  and ``(s, t)`` (microlens plane) are in this frame, mm.
* *image-aligned camera frame* (object space): the physical frame turned by 180 degrees
  about the optical axis, origin on the axis at the nominal focal plane, ``z`` away from
  the camera. This is the frame of Hall (2019) Eq. 5 (``x = s / -M`` at ``z = 0``).
* *target frame*: where scene objects are given. A point ``q`` of the target frame sits at
  ``R q + T`` in the image-aligned camera frame, ``R = R_y(about_y) R_x(about_x)``
  (right-handed rotations: a positive ``about_y`` brings the target's +x side towards the
  camera, a positive ``about_x`` moves its +y side away from it).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
import pandas as pd

from plenoptrack.camera import Camera
from plenoptrack.errors import PlenoptrackError
from plenoptrack.mla.grid import MicrolensGrid


@dataclass(frozen=True)
class Rig:
    """Numbers the renderer needs, derived from a :class:`~plenoptrack.camera.Camera` (mm)."""

    pixel_pitch: float
    width_px: int
    height_px: int
    f_mu: float
    l_i: float
    l_o: float
    M: float
    F: float
    aperture_radius: float
    scale: float  #: (l_i + f_mu) / l_i: micro-image centre = scale * microlens centre
    half_diagonal: float  #: sensor half-diagonal R of the distortion model, mm
    k1: float
    k2: float
    offset: np.ndarray  #: microlens (0, 0) on the array plane, mm (physical frame)
    basis: np.ndarray  #: rows a1, a2: microlens lattice vectors on the array plane, mm
    layout: str
    pitch: float

    @classmethod
    def from_camera(cls, camera: Camera) -> Rig:
        if not isinstance(camera, Camera):
            raise PlenoptrackError(f"expected a Camera, got {type(camera).__name__}")
        pp = camera.need("sensor", "pixel_pitch_mm")
        w = camera.need("sensor", "width_px")
        h = camera.need("sensor", "height_px")
        pitch = camera.need("microlens_array", "pitch_mm")
        f_mu = camera.need("microlens_array", "focal_length_mm")
        layout = camera.need("microlens_array", "layout")
        camera.need("main_lens", "f_number")
        optics = camera.optics
        theta = math.radians(camera.microlens_array.rotation_deg)
        a1 = pitch * np.array([math.cos(theta), math.sin(theta)])
        turn = math.radians(60.0 if layout == "hexagonal" else 90.0)
        a2 = pitch * np.array([math.cos(theta + turn), math.sin(theta + turn)])
        return cls(
            pixel_pitch=float(pp),
            width_px=int(w),
            height_px=int(h),
            f_mu=float(f_mu),
            l_i=float(optics.l_i),
            l_o=float(optics.l_o),
            M=float(optics.M),
            F=float(optics.f),
            aperture_radius=0.5 * camera.aperture_diameter_mm,
            scale=float(camera.micro_image_scale),
            half_diagonal=0.5 * math.hypot(w, h) * pp,
            k1=float(camera.main_lens.distortion_k1),
            k2=float(camera.main_lens.distortion_k2),
            offset=np.array([camera.microlens_array.offset_x_mm,
                             camera.microlens_array.offset_y_mm], dtype=float),
            basis=np.stack([a1, a2]),
            layout=layout,
            pitch=float(pitch),
        )

    # ------------------------------------------------------------ lattice
    @property
    def centre_px(self) -> np.ndarray:
        """Sensor centre ``((W - 1) / 2, (H - 1) / 2)``, px."""
        return np.array([(self.width_px - 1) / 2.0, (self.height_px - 1) / 2.0])

    def mm_to_px(self, xy_mm: np.ndarray) -> np.ndarray:
        """Sensor-plane mm (physical frame, from the axis) -> pixel coordinates."""
        return np.asarray(xy_mm, dtype=float) / self.pixel_pitch + self.centre_px

    def px_to_mm(self, xy_px: np.ndarray) -> np.ndarray:
        """Pixel coordinates -> sensor-plane mm (physical frame, from the axis)."""
        return (np.asarray(xy_px, dtype=float) - self.centre_px) * self.pixel_pitch

    def lens_centres(self, ij: np.ndarray) -> np.ndarray:
        """Microlens centres ``(s, t)`` on the array plane, mm, of lattice indices (N, 2)."""
        ij = np.asarray(ij, dtype=float).reshape(-1, 2)
        return self.offset + ij @ self.basis

    def lens_index_range(self, margin: int = 2) -> tuple[int, int, int, int]:
        """``(i_min, i_max, j_min, j_max)`` of every lens whose micro-image can touch the
        sensor (with ``margin`` extra lenses on each side)."""
        w, h = self.width_px, self.height_px
        corners_px = np.array([[-0.5, -0.5], [w - 0.5, -0.5], [-0.5, h - 0.5], [w - 0.5, h - 0.5]])
        corners = self.px_to_mm(corners_px) / self.scale
        frac = (corners - self.offset) @ np.linalg.inv(self.basis)
        lo = np.floor(frac.min(axis=0)).astype(int) - margin
        hi = np.ceil(frac.max(axis=0)).astype(int) + margin
        return int(lo[0]), int(hi[0]), int(lo[1]), int(hi[1])

    @property
    def cell_circumradius(self) -> float:
        """Largest distance from a microlens centre to a point of its (Voronoi) cell, mm."""
        if self.layout == "hexagonal":
            return self.pitch / math.sqrt(3.0)
        return self.pitch / math.sqrt(2.0)

    @property
    def micro_image_radius_px(self) -> float:
        """Radius of the aperture image behind a microlens, px (``D f_mu / (2 l_i p_p)``)."""
        return self.aperture_radius * self.f_mu / self.l_i / self.pixel_pitch

    # ------------------------------------------------------------ distortion
    def distortion_factor(self, r2_mm2: np.ndarray) -> np.ndarray:
        """``g = 1 + k1 r^2 + k2 r^4`` with ``r = |s| / R`` (argument ``|s|^2``, mm^2)."""
        q = np.asarray(r2_mm2, dtype=float) / self.half_diagonal**2
        return 1.0 + self.k1 * q + self.k2 * q * q

    def conjugate(self, st_mm: np.ndarray) -> np.ndarray:
        """Image-aligned point on the nominal focal plane conjugate to microlens-plane
        points ``(s, t)`` (N, 2), with lens distortion: ``-(s, t) / M * g``, mm."""
        st = np.asarray(st_mm, dtype=float).reshape(-1, 2)
        g = self.distortion_factor((st**2).sum(axis=1))
        return -st / self.M * g[:, None]

    def solve_radial(self, q: np.ndarray, b: float | np.ndarray = 0.0) -> np.ndarray:
        """Solve ``s (g(|s|) / -M + b) = q`` for microlens-plane points ``s`` (N, 2), mm.

        With ``b = 0`` this inverts :meth:`conjugate` (``q`` an image-aligned point on the
        nominal focal plane).
        """
        q = np.asarray(q, dtype=float).reshape(-1, 2)
        b = np.broadcast_to(np.asarray(b, dtype=float), (len(q),))
        a = -1.0 / self.M
        qn = np.hypot(q[:, 0], q[:, 1])
        rho = qn / (a + b)
        if self.k1 != 0.0 or self.k2 != 0.0:
            r2 = self.half_diagonal**2
            for _ in range(30):
                g = 1.0 + self.k1 * rho**2 / r2 + self.k2 * rho**4 / r2**2
                gr = 2.0 * self.k1 * rho / r2 + 4.0 * self.k2 * rho**3 / r2**2
                f = rho * (a * g + b) - qn
                fp = a * g + b + a * rho * gr
                step = f / np.where(fp == 0, 1.0, fp)
                rho = rho - step
                if np.all(np.abs(step) < 1e-13):
                    break
        with np.errstate(invalid="ignore", divide="ignore"):
            unit = np.where(qn[:, None] > 0, q / np.where(qn > 0, qn, 1.0)[:, None], 0.0)
        return unit * rho[:, None]

    def chief_ray_st(self, xyz_cam: np.ndarray) -> np.ndarray:
        """Microlens-plane crossing ``(s, t)`` (mm) of the chief ray (``u = v = 0``) of
        image-aligned camera-frame points ``(x, y, z)`` (N, 3), with distortion."""
        p = np.asarray(xyz_cam, dtype=float).reshape(-1, 3)
        beta = self.l_o / (self.l_o + p[:, 2])
        return self.solve_radial(p[:, :2] * beta[:, None], 0.0)

    def central_view_px(self, xyz_cam: np.ndarray) -> np.ndarray:
        """Sensor position (px) of the central-view image of points (N, 3): the chief-ray
        microlens-plane crossing scaled like the micro-image centres."""
        return self.mm_to_px(self.chief_ray_st(xyz_cam) * self.scale)

    def field_of_view_mm(self, z_mm: float = 0.0) -> tuple[float, float]:
        """Half-width and half-height (mm, object space, no distortion) of the field seen
        at depth ``z_mm``."""
        grow = (self.l_o + z_mm) / self.l_o
        hw = 0.5 * self.width_px * self.pixel_pitch / self.scale / -self.M * grow
        hh = 0.5 * self.height_px * self.pixel_pitch / self.scale / -self.M * grow
        return hw, hh


@dataclass(frozen=True)
class Pose:
    """Pose of the target frame in the image-aligned camera frame.

    ``p_cam = R @ q_target + T`` with ``R = R_y(about_y) @ R_x(about_x)``.

    Parameters
    ----------
    tilt_deg : (float, float)
        Rotation about the x axis then about the y axis, degrees.
    translation_mm : (float, float, float)
        ``T``, mm.
    """

    tilt_deg: tuple[float, float] = (0.0, 0.0)
    translation_mm: tuple[float, float, float] = (0.0, 0.0, 0.0)

    def __post_init__(self) -> None:
        t = tuple(float(v) for v in np.asarray(self.tilt_deg, dtype=float).ravel())
        tr = tuple(float(v) for v in np.asarray(self.translation_mm, dtype=float).ravel())
        if len(t) != 2 or len(tr) != 3 or not all(math.isfinite(v) for v in t + tr):
            raise PlenoptrackError(
                "tilt_deg must be two finite angles (about x, about y) and translation_mm "
                "three finite lengths"
            )
        if max(abs(v) for v in t) >= 89.0:
            raise PlenoptrackError(f"tilt {t} deg is too steep (must be below 89 deg)")
        object.__setattr__(self, "tilt_deg", t)
        object.__setattr__(self, "translation_mm", tr)

    @property
    def rotation(self) -> np.ndarray:
        """``R`` (3, 3): target-frame vectors -> image-aligned camera frame."""
        ax, ay = (math.radians(v) for v in self.tilt_deg)
        cx, sx, cy, sy = math.cos(ax), math.sin(ax), math.cos(ay), math.sin(ay)
        rx = np.array([[1.0, 0.0, 0.0], [0.0, cx, -sx], [0.0, sx, cx]])
        ry = np.array([[cy, 0.0, sy], [0.0, 1.0, 0.0], [-sy, 0.0, cy]])
        return ry @ rx

    @property
    def translation(self) -> np.ndarray:
        return np.asarray(self.translation_mm, dtype=float)

    def to_camera(self, xyz_target: np.ndarray) -> np.ndarray:
        """Target-frame points (N, 3) -> image-aligned camera frame, mm."""
        q = np.asarray(xyz_target, dtype=float).reshape(-1, 3)
        return q @ self.rotation.T + self.translation

    def to_target(self, xyz_cam: np.ndarray) -> np.ndarray:
        """Image-aligned camera-frame points (N, 3) -> target frame, mm."""
        p = np.asarray(xyz_cam, dtype=float).reshape(-1, 3)
        return (p - self.translation) @ self.rotation


def micro_image_centres(camera: Camera) -> pd.DataFrame:
    """Ground-truth micro-image centres of a camera.

    Every microlens whose micro-image centre (the microlens centre scaled by
    ``(l_i + f_mu) / l_i`` about the optical axis) lies on the sensor
    ``[0, W-1] x [0, H-1]`` (px).

    Parameters
    ----------
    camera : Camera
        Needs the pixel pitch and sensor size, the microlens pitch, focal length and
        layout, and the main-lens focal length, f-number and magnification.

    Returns
    -------
    DataFrame
        Columns ``i, j`` (lattice indices: lens centre = offset + i a1 + j a2, a1 along
        ``rotation_deg``, a2 = a1 turned by 60 deg (hexagonal) or 90 deg (rectangular)),
        ``x_px, y_px`` (micro-image centre, column/row), ``inside`` (bool: the whole circle
        of radius ``pitch_px / 2`` about the centre lies within ``[0, W-1] x [0, H-1]``,
        ``pitch_px`` the micro-image pitch), ``s_mm, t_mm`` (microlens centre on the array
        plane, physical frame).
    """
    rig = Rig.from_camera(camera)
    i0, i1, j0, j1 = rig.lens_index_range(margin=1)
    ii, jj = np.meshgrid(np.arange(i0, i1 + 1), np.arange(j0, j1 + 1), indexing="ij")
    ij = np.stack([ii.ravel(), jj.ravel()], axis=1)
    st = rig.lens_centres(ij)
    xy = rig.mm_to_px(st * rig.scale)
    w, h = rig.width_px, rig.height_px
    on = (xy[:, 0] >= 0) & (xy[:, 0] <= w - 1) & (xy[:, 1] >= 0) & (xy[:, 1] <= h - 1)
    ij, st, xy = ij[on], st[on], xy[on]
    r = 0.5 * rig.pitch * rig.scale / rig.pixel_pitch
    inside = ((xy[:, 0] - r >= 0) & (xy[:, 0] + r <= w - 1)
              & (xy[:, 1] - r >= 0) & (xy[:, 1] + r <= h - 1))
    order = np.lexsort((xy[:, 0], xy[:, 1]))
    return pd.DataFrame({
        "i": ij[order, 0].astype(np.int64),
        "j": ij[order, 1].astype(np.int64),
        "x_px": xy[order, 0],
        "y_px": xy[order, 1],
        "inside": inside[order],
        "s_mm": st[order, 0],
        "t_mm": st[order, 1],
    })


def ideal_grid(camera: Camera) -> MicrolensGrid:
    """The camera's exact micro-image lattice as a :class:`MicrolensGrid` (no calibration).

    The lenses are those of :func:`micro_image_centres` whose micro-image lies fully on
    the sensor (``inside``); the lattice vectors are the microlens lattice scaled onto the
    sensor. For tests and benchmarks that must not depend on the white-image calibration.
    """
    rig = Rig.from_camera(camera)
    table = micro_image_centres(camera)
    table = table[table["inside"]]
    k = rig.scale / rig.pixel_pitch  # microlens plane mm -> sensor px
    origin = rig.mm_to_px(rig.lens_centres(np.zeros((1, 2))) * rig.scale)[0]
    xy = table[["x_px", "y_px"]].to_numpy()
    return MicrolensGrid(
        layout=camera.microlens_array.layout, image_shape=(rig.height_px, rig.width_px),
        origin_px=origin, basis_px=rig.basis * k, indices=table[["i", "j"]].to_numpy(),
        measured_px=xy, brightness=np.ones(len(xy)), camera=camera,
        meta={"source": "simulator ground truth"},
    )
