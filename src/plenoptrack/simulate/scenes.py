"""Scenes for the plenoptic simulator and their ground truth.

Every scene is given in the *target frame* (mm; x with sensor columns, y with rows, z away
from the camera, origin on the optical axis at the nominal focal plane when the pose is
the identity; see :mod:`plenoptrack.simulate.geometry`). Radiances are relative to the
white level: a pixel that sees radiance 1 over its whole aperture patch reads the
exposure level. Scenes can be combined by passing a list to
:func:`~plenoptrack.simulate.render`; opaque objects occlude each other (the nearest
hit along a ray wins), point sources are added on top and are never occluded.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np
import pandas as pd

from plenoptrack.errors import PlenoptrackError
from plenoptrack.simulate.geometry import Pose, Rig

# surface parameter vector layout (shared with the kernel in render.py)
SURF_LEN = 30
KIND_NONE, KIND_PLANE, KIND_SPHERE, KIND_CYLINDER = 0, 1, 2, 3
_BIG = 1e9


@dataclass
class Parts:
    """Scene content in the image-aligned camera frame, as the kernel wants it."""

    background: float = 0.0
    spheres: list[np.ndarray] = field(default_factory=list)  # (n, 5): x, y, z, r, radiance
    points: list[np.ndarray] = field(default_factory=list)  # (n, 4): x, y, z, power
    surface: np.ndarray | None = None


def _finite(name: str, *vals: float) -> None:
    for v in vals:
        if not (isinstance(v, (int, float, np.floating, np.integer)) and math.isfinite(v)):
            raise PlenoptrackError(f"{name} must be a finite number, got {v!r}")


def _positive(name: str, v: float) -> None:
    _finite(name, v)
    if not v > 0:
        raise PlenoptrackError(f"{name} must be positive, got {v}")


def _check_depth(rig: Rig, z_cam: np.ndarray, what: str) -> None:
    if len(z_cam) and np.min(z_cam) <= -0.95 * rig.l_o:
        raise PlenoptrackError(
            f"{what} reaches z = {np.min(z_cam):.1f} mm, at or in front of the main lens "
            f"(the nominal focal plane is {rig.l_o:.1f} mm from it)"
        )


def _camera_columns(rig: Rig, pose: Pose, xyz_t: np.ndarray) -> dict[str, np.ndarray]:
    cam = pose.to_camera(xyz_t)
    st = rig.chief_ray_st(cam) if len(cam) else np.zeros((0, 2))
    px = rig.mm_to_px(st * rig.scale) if len(cam) else np.zeros((0, 2))
    return {
        "x_cam_mm": cam[:, 0], "y_cam_mm": cam[:, 1], "z_cam_mm": cam[:, 2],
        "s_mm": st[:, 0], "t_mm": st[:, 1], "x_px": px[:, 0], "y_px": px[:, 1],
    }


# ---------------------------------------------------------------------------- scenes
@dataclass(frozen=True)
class White:
    """Uniform radiance in every direction (flat field / white image).

    Parameters
    ----------
    radiance : float
        Relative radiance (1 = white level).
    """

    radiance: float = 1.0

    def _parts(self, rig: Rig, pose: Pose, parts: Parts) -> None:
        _finite("White radiance", self.radiance)
        parts.background = max(parts.background, float(self.radiance))

    def _truth(self, rig: Rig, pose: Pose) -> dict[str, pd.DataFrame]:
        return {}


@dataclass(frozen=True)
class PointSource:
    """An ideal point emitter, rendered analytically (exact irradiance, no sampling noise).

    Parameters
    ----------
    x_mm, y_mm, z_mm : float
        Position in the target frame, mm.
    power : float
        Total signal, in white-pixel units: the noise-free image of an unvignetted point
        sums to ``power`` times the exposure level (when no pixel saturates).
    """

    x_mm: float
    y_mm: float
    z_mm: float
    power: float = 50.0

    def _xyz(self) -> np.ndarray:
        _finite("PointSource position", self.x_mm, self.y_mm, self.z_mm)
        _positive("PointSource power", self.power)
        return np.array([[self.x_mm, self.y_mm, self.z_mm]], dtype=float)

    def _parts(self, rig: Rig, pose: Pose, parts: Parts) -> None:
        cam = pose.to_camera(self._xyz())
        _check_depth(rig, cam[:, 2], "a point source")
        parts.points.append(np.column_stack([cam, [self.power]]))

    def _truth(self, rig: Rig, pose: Pose) -> dict[str, pd.DataFrame]:
        xyz = self._xyz()
        d = {"x_mm": xyz[:, 0], "y_mm": xyz[:, 1], "z_mm": xyz[:, 2], "power": [self.power]}
        d.update(_camera_columns(rig, pose, xyz))
        return {"points": pd.DataFrame(d)}


@dataclass(frozen=True)
class SphereField:
    """Opaque spheres: dark on a bright background (``backlit``) or bright particles.

    Parameters
    ----------
    table : DataFrame
        Columns ``x_mm, y_mm, z_mm, diameter_mm`` (target frame, mm).
    backlit : bool
        True: the spheres (radiance 0) shadow a uniform background of radiance
        ``background`` (the backlit experiments of Hall (2019)). False: spheres of radiance
        ``radiance`` on a black background.
    background, radiance : float
        Relative radiances.
    """

    table: pd.DataFrame
    backlit: bool = True
    background: float = 1.0
    radiance: float = 1.0

    def _table(self) -> pd.DataFrame:
        t = self.table
        if not isinstance(t, pd.DataFrame):
            t = pd.DataFrame(t)
        need = ["x_mm", "y_mm", "z_mm", "diameter_mm"]
        missing = [c for c in need if c not in t.columns]
        if missing:
            raise PlenoptrackError(f"sphere table lacks column(s) {missing}; needs {need}")
        vals = t[need].to_numpy(dtype=float)
        if not np.isfinite(vals).all():
            raise PlenoptrackError("sphere table holds NaN or infinite values")
        if len(vals) and np.min(vals[:, 3]) <= 0:
            raise PlenoptrackError("sphere diameters must be positive")
        return t

    def _parts(self, rig: Rig, pose: Pose, parts: Parts) -> None:
        t = self._table()
        xyz = t[["x_mm", "y_mm", "z_mm"]].to_numpy(dtype=float)
        cam = pose.to_camera(xyz)
        r = 0.5 * t["diameter_mm"].to_numpy(dtype=float)
        _check_depth(rig, cam[:, 2] - r, "a sphere")
        rad = 0.0 if self.backlit else float(self.radiance)
        if self.backlit:
            parts.background = max(parts.background, float(self.background))
        parts.spheres.append(np.column_stack([cam, r, np.full(len(r), rad)]))

    def _truth(self, rig: Rig, pose: Pose) -> dict[str, pd.DataFrame]:
        t = self._table()
        xyz = t[["x_mm", "y_mm", "z_mm"]].to_numpy(dtype=float)
        d = {"x_mm": xyz[:, 0], "y_mm": xyz[:, 1], "z_mm": xyz[:, 2],
             "diameter_mm": t["diameter_mm"].to_numpy(dtype=float)}
        d.update(_camera_columns(rig, pose, xyz))
        return {"spheres": pd.DataFrame(d)}


def random_spheres(
    n: int,
    volume: tuple[tuple[float, float], tuple[float, float], tuple[float, float]],
    diameter_mm: tuple[float, float] = (0.5, 1.0),
    seed: int = 0,
    min_separation: float = 0.0,
) -> pd.DataFrame:
    """Random non-overlapping spheres in a box (target frame).

    Parameters
    ----------
    n : int
        Number of spheres.
    volume : ((x0, x1), (y0, y1), (z0, z1))
        Box the centres are drawn in (uniformly), mm.
    diameter_mm : (float, float)
        Diameters drawn uniformly in this range, mm.
    seed : int
        Random seed.
    min_separation : float
        Smallest gap between two sphere surfaces, mm.

    Returns
    -------
    DataFrame
        Columns ``x_mm, y_mm, z_mm, diameter_mm``.
    """
    if n < 0:
        raise PlenoptrackError(f"number of spheres must be >= 0, got {n}")
    box = np.asarray(volume, dtype=float)
    if box.shape != (3, 2) or not np.isfinite(box).all() or np.any(box[:, 1] < box[:, 0]):
        raise PlenoptrackError("volume must be ((x0, x1), (y0, y1), (z0, z1)) with x0 <= x1 ...")
    d0, d1 = (float(v) for v in diameter_mm)
    if not (0 < d0 <= d1 and math.isfinite(d1)):
        raise PlenoptrackError(f"diameter range must satisfy 0 < min <= max, got {diameter_mm}")
    if min_separation < 0:
        raise PlenoptrackError(f"min_separation must be >= 0, got {min_separation}")
    rng = np.random.default_rng(seed)
    out = np.zeros((n, 4))
    k = 0
    tries = 0
    while k < n:
        tries += 1
        if tries > 10000 + 500 * n:
            raise PlenoptrackError(
                f"could not place {n} spheres of {d0}-{d1} mm with {min_separation} mm gaps in "
                f"the volume {box.tolist()} (placed {k}); enlarge it or ask for fewer"
            )
        c = box[:, 0] + rng.random(3) * (box[:, 1] - box[:, 0])
        d = d0 + rng.random() * (d1 - d0)
        if k:
            dist = np.linalg.norm(out[:k, :3] - c, axis=1)
            if np.any(dist < 0.5 * (out[:k, 3] + d) + min_separation):
                continue
        out[k] = (*c, d)
        k += 1
    return pd.DataFrame(out, columns=["x_mm", "y_mm", "z_mm", "diameter_mm"])


@dataclass(frozen=True)
class DotSurface:
    """A dot grid printed on a plane, a sphere (globe) or a cylinder.

    Dot ``(i, j)`` sits above the node ``(x0 + i s, y0 + j s)`` of a square grid of pitch
    ``s = spacing_mm`` (target frame), on the surface; a dot is the part of the surface
    within ``dot_diameter_mm / 2`` (3-D distance) of its centre.

    Parameters
    ----------
    z_mm : float
        Depth of the surface's nearest point (apex) to the camera, target frame, mm.
    spacing_mm, dot_diameter_mm : float
        Grid pitch and dot diameter, mm.
    shape : {"plane", "sphere", "cylinder"}
        Surface: the plane ``z = z_mm``; a sphere of radius ``radius_mm`` centred on
        ``(0, 0, z_mm + radius_mm)``; a cylinder of that radius with its axis parallel to
        y through ``(0, *, z_mm + radius_mm)``. Both curved surfaces bulge towards the
        camera.
    radius_mm : float
        Radius of the sphere or cylinder, mm.
    dark_dots : bool
        Dark dots (radiance ``dot_radiance``, default 0) on white paper (1), else bright
        dots (1) on black paper (0).
    extent_mm : (float, float) or None
        Full width and height of the printed area about dot (0, 0); None: unbounded.
        Outside the printed area rays see ``background``.
    offset_mm : (float, float)
        Target-frame ``(x, y)`` of dot (0, 0), mm.
    background : float
        Radiance of what lies outside the card (or beside the curved surface).
    """

    z_mm: float
    spacing_mm: float
    dot_diameter_mm: float
    shape: str = "plane"
    radius_mm: float = 0.0
    dark_dots: bool = True
    extent_mm: tuple[float, float] | None = None
    offset_mm: tuple[float, float] = (0.0, 0.0)
    background: float = 0.0
    paper_radiance: float | None = None
    dot_radiance: float | None = None

    def _check(self) -> None:
        _finite("z_mm", self.z_mm)
        _positive("spacing_mm", self.spacing_mm)
        _positive("dot_diameter_mm", self.dot_diameter_mm)
        if self.dot_diameter_mm >= self.spacing_mm:
            raise PlenoptrackError(
                f"dot diameter {self.dot_diameter_mm} mm must be below the spacing "
                f"{self.spacing_mm} mm"
            )
        if self.shape not in ("plane", "sphere", "cylinder"):
            raise PlenoptrackError(f"shape must be plane, sphere or cylinder, got {self.shape!r}")
        if self.shape != "plane":
            _positive("radius_mm", self.radius_mm)
        if self.extent_mm is not None:
            w, h = self.extent_mm
            _positive("extent width", w)
            _positive("extent height", h)
        _finite("offset_mm", *self.offset_mm)

    def _index_range(self, rig: Rig, pose: Pose) -> tuple[int, int, int, int]:
        """Dot index range: the printed area, or (unbounded) what the camera can see."""
        s = self.spacing_mm
        if self.extent_mm is not None:
            w, h = self.extent_mm
            ni, nj = int(math.floor(0.5 * w / s + 1e-9)), int(math.floor(0.5 * h / s + 1e-9))
            rng = [-ni, ni, -nj, nj]
        else:
            # chief rays of the sensor corners (with margin) meet the apex plane
            hw, hh = rig.field_of_view_mm(0.0)
            corners = np.array([[-hw, -hh], [hw, -hh], [-hw, hh], [hw, hh]]) * 1.3
            pts = []
            for c in corners:
                d_cam = np.array([c[0] / rig.l_o, c[1] / rig.l_o, 1.0])
                o_cam = np.array([c[0], c[1], 0.0])
                o_t = pose.to_target(o_cam)[0]
                d_t = d_cam @ pose.rotation
                if abs(d_t[2]) < 1e-9:
                    raise PlenoptrackError("the target plane is seen edge-on")
                t = (self.z_mm - o_t[2]) / d_t[2]
                pts.append(o_t + t * d_t)
            pts = np.array(pts)
            x0, y0 = self.offset_mm
            rng = [int(math.floor((pts[:, 0].min() - x0) / s)) - 1,
                   int(math.ceil((pts[:, 0].max() - x0) / s)) + 1,
                   int(math.floor((pts[:, 1].min() - y0) / s)) - 1,
                   int(math.ceil((pts[:, 1].max() - y0) / s)) + 1]
            if (rng[1] - rng[0]) * (rng[3] - rng[2]) > 4_000_000:
                raise PlenoptrackError(
                    f"the dot spacing {s} mm gives more than 4 million dots in view; "
                    "use a larger spacing or an extent"
                )
        if self.shape != "plane":
            lim = 0.98 * self.radius_mm
            x0, y0 = self.offset_mm
            rng[0] = max(rng[0], int(math.ceil((-lim - x0) / s)))
            rng[1] = min(rng[1], int(math.floor((lim - x0) / s)))
            if self.shape == "sphere":
                rng[2] = max(rng[2], int(math.ceil((-lim - y0) / s)))
                rng[3] = min(rng[3], int(math.floor((lim - y0) / s)))
        return tuple(int(v) for v in rng)

    def surface_z(self, x: np.ndarray, y: np.ndarray) -> np.ndarray:
        """Target-frame depth of the surface above ``(x, y)`` (NaN off a curved surface)."""
        x, y = np.asarray(x, dtype=float), np.asarray(y, dtype=float)
        if self.shape == "plane":
            return np.full(np.broadcast(x, y).shape, float(self.z_mm))
        r = self.radius_mm
        q = r * r - x * x - (y * y if self.shape == "sphere" else 0.0)
        with np.errstate(invalid="ignore"):
            return np.where(q >= 0, self.z_mm + r - np.sqrt(np.maximum(q, 0.0)), np.nan)

    def _parts(self, rig: Rig, pose: Pose, parts: Parts) -> None:
        self._check()
        if parts.surface is not None:
            raise PlenoptrackError("a scene can hold only one dot card or dot surface")
        i0, i1, j0, j1 = self._index_range(rig, pose)
        kind = {"plane": KIND_PLANE, "sphere": KIND_SPHERE, "cylinder": KIND_CYLINDER}[self.shape]
        paper = self.paper_radiance if self.paper_radiance is not None else (
            1.0 if self.dark_dots else 0.0)
        dot = self.dot_radiance if self.dot_radiance is not None else (
            0.0 if self.dark_dots else 1.0)
        x0, y0 = self.offset_mm
        s = self.spacing_mm
        if self.extent_mm is not None:
            w, h = self.extent_mm
            ext = [x0 - 0.5 * w, x0 + 0.5 * w, y0 - 0.5 * h, y0 + 0.5 * h]
        else:
            ext = [-_BIG, _BIG, -_BIG, _BIG]
        v = np.zeros(SURF_LEN)
        v[0] = kind
        v[1:10] = pose.rotation.T.ravel()  # camera -> target
        v[10:13] = pose.translation
        v[13] = self.z_mm
        v[14] = self.radius_mm
        v[15] = s
        v[16] = 0.5 * self.dot_diameter_mm
        v[17], v[18] = x0, y0
        v[19:23] = (i0, i1, j0, j1)
        v[23:27] = ext
        v[27], v[28], v[29] = dot, paper, 0.0
        parts.surface = v
        parts.background = max(parts.background, float(self.background))
        apex = pose.to_camera(np.array([[x0, y0, self.z_mm]]))
        _check_depth(rig, apex[:, 2], "the dot card")

    def dots(self, rig: Rig, pose: Pose) -> pd.DataFrame:
        """Ground truth: one row per dot (``i, j, x_mm, y_mm, z_mm`` target frame, plus the
        camera-frame position and chief-ray image, see :func:`render`)."""
        self._check()
        i0, i1, j0, j1 = self._index_range(rig, pose)
        ii, jj = np.meshgrid(np.arange(i0, i1 + 1), np.arange(j0, j1 + 1), indexing="ij")
        ii, jj = ii.ravel(), jj.ravel()
        x = self.offset_mm[0] + ii * self.spacing_mm
        y = self.offset_mm[1] + jj * self.spacing_mm
        z = self.surface_z(x, y)
        ok = np.isfinite(z)
        ii, jj, x, y, z = ii[ok], jj[ok], x[ok], y[ok], z[ok]
        xyz = np.column_stack([x, y, z])
        d = {"i": ii.astype(np.int64), "j": jj.astype(np.int64), "x_mm": x, "y_mm": y, "z_mm": z}
        d.update(_camera_columns(rig, pose, xyz))
        df = pd.DataFrame(d)
        w, h = rig.width_px, rig.height_px
        df["in_view"] = ((df.x_px >= 0) & (df.x_px <= w - 1)
                         & (df.y_px >= 0) & (df.y_px <= h - 1))
        if self.extent_mm is None:
            df = df[df.in_view].reset_index(drop=True)
        return df

    def _truth(self, rig: Rig, pose: Pose) -> dict[str, pd.DataFrame]:
        return {"dots": self.dots(rig, pose)}


def DotCard(
    z_mm: float,
    spacing_mm: float,
    dot_diameter_mm: float,
    dark_dots: bool = True,
    extent_mm: tuple[float, float] | None = None,
    offset_mm: tuple[float, float] = (0.0, 0.0),
    background: float = 0.0,
) -> DotSurface:
    """A planar dot-grid calibration card at depth ``z_mm`` (target frame).

    Dark dots on white paper (``dark_dots=True``) or bright dots on black. Dot ``(i, j)``
    sits at ``offset_mm + (i, j) * spacing_mm``. See :class:`DotSurface` for the
    parameters; ground truth is the ``"dots"`` table.
    """
    return DotSurface(z_mm=z_mm, spacing_mm=spacing_mm, dot_diameter_mm=dot_diameter_mm,
                      shape="plane", dark_dots=dark_dots, extent_mm=extent_mm,
                      offset_mm=tuple(offset_mm), background=background)
