"""Moving sphere fields with known velocities: the truth of simulated sequences.

Three motions, each a small object whose :meth:`state` gives every particle present at a
time ``t_s`` (s) with its true position, diameter and velocity:

* :class:`Translation` -- every sphere moves with one velocity ``(u, v, w)``;
* :class:`Rotation` -- solid rotation at ``rate_deg_s`` about an axis through a point;
* :class:`Splash` -- a drop impact (Hall (2019) Chapter VIII.A): before the impact
  (``t < 0``) one drop of diameter ``d0`` falls along gravity at speed ``V0`` (plus
  ``g t``) towards the impact point; after it (``t >= 0``) secondary droplets fly
  ballistically (under gravity) from the positions and velocities they have at the
  reference time ``t_ref``, where the velocity is radial from the impact point with the
  linear law ``u_r = a r + b`` (``r`` the distance from the impact point). With
  ``b = 0`` every displacement component is linear in the distance component from the
  impact centre (``dx = a dt (x - x_c)``), the behaviour of Hall (2019) Fig. 92.

:func:`sequence_truth` samples a motion at frame times and :func:`in_view` marks the
particles a camera sees. Lengths in mm, times in s, velocities in mm/s, positions in the
target frame (x with sensor columns, y with rows, z away from the camera from the
nominal focal plane; ``docs/conventions.md``).

Truth columns (:data:`TRUTH_COLUMNS`): ``particle`` (true id, stable over the sequence),
``frame``, ``t_s``, ``x_mm, y_mm, z_mm, diameter_mm``, ``u_mm_s, v_mm_s, w_mm_s`` (the
velocity at ``t_s``) and ``kind`` (``sphere``, ``droplet`` or ``drop``).

References
----------
.. [1] E. M. Hall, Development and uncertainty characterization of 3D particle location
   from refocused and perspective shifted plenoptic images, PhD dissertation, Auburn
   University, 2019.

Examples
--------
>>> import pandas as pd
>>> from plenoptrack.simulate import Translation, sequence_truth
>>> spheres = pd.DataFrame({"x_mm": [0.0], "y_mm": [0.0], "z_mm": [0.0],
...                         "diameter_mm": [0.5]})
>>> t = sequence_truth(Translation(spheres, (100.0, 0.0, 0.0)), frames=3, dt_s=0.001)
>>> t["x_mm"].round(3).tolist()
[0.0, 0.1, 0.2]
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np
import pandas as pd

from plenoptrack.errors import ParameterError, PlenoptrackError

__all__ = ["MOTIONS", "TRUTH_COLUMNS", "Rotation", "Splash", "Translation", "gravity_vector",
           "in_view", "sequence_truth"]

#: the motions of ``simulate sequence --motion``
MOTIONS = ("translate", "rotate", "splash")

#: columns of a sequence's truth table
TRUTH_COLUMNS = ["particle", "frame", "t_s", "x_mm", "y_mm", "z_mm", "diameter_mm",
                 "u_mm_s", "v_mm_s", "w_mm_s", "kind"]

#: standard gravity, mm/s^2
G_MM_S2 = 9806.65

_AXES = {"x": 0, "y": 1, "z": 2}


def _vec(name: str, v, n: int = 3) -> np.ndarray:
    a = np.asarray(v, dtype=float).ravel()
    if a.shape != (n,) or not np.isfinite(a).all():
        raise ParameterError(name, f"must be {n} finite numbers, got {v!r}")
    return a


def _unit(name: str, v) -> np.ndarray:
    a = _vec(name, v)
    norm = float(np.linalg.norm(a))
    if norm == 0:
        raise ParameterError(name, "must not be the zero vector")
    return a / norm


def gravity_vector(axis: str = "+y", magnitude_mm_s2: float = G_MM_S2) -> np.ndarray:
    """Gravity as a vector of the target frame, mm/s^2.

    Parameters
    ----------
    axis : str
        ``"+x"``, ``"-x"``, ``"+y"`` (default: down the image, the camera upright),
        ``"-y"``, ``"+z"`` or ``"-z"``.
    magnitude_mm_s2 : float
        ``g`` (default standard gravity 9806.65 mm/s^2); 0 switches gravity off.

    Returns
    -------
    ndarray (3,)

    Examples
    --------
    >>> gravity_vector("-z", 1000.0).tolist()
    [0.0, 0.0, -1000.0]
    """
    a = str(axis).strip().lower()
    if len(a) == 1:
        a = "+" + a
    if len(a) != 2 or a[0] not in "+-" or a[1] not in _AXES:
        raise ParameterError("gravity_axis", f"must be one of +x, -x, +y, -y, +z, -z, got "
                             f"{axis!r}")
    if not (math.isfinite(magnitude_mm_s2) and magnitude_mm_s2 >= 0):
        raise ParameterError("gravity_mm_s2", f"must be >= 0, got {magnitude_mm_s2}")
    g = np.zeros(3)
    g[_AXES[a[1]]] = (1.0 if a[0] == "+" else -1.0) * float(magnitude_mm_s2)
    return g


def _spheres(table: pd.DataFrame) -> pd.DataFrame:
    if not isinstance(table, pd.DataFrame):
        table = pd.DataFrame(table)
    need = ["x_mm", "y_mm", "z_mm", "diameter_mm"]
    missing = [c for c in need if c not in table.columns]
    if missing:
        raise PlenoptrackError(f"sphere table lacks column(s) {missing}; needs {need}")
    t = table[need].astype(float).reset_index(drop=True)
    if not np.isfinite(t.to_numpy()).all():
        raise PlenoptrackError("sphere table holds NaN or infinite values")
    if len(t) and (t["diameter_mm"] <= 0).any():
        raise PlenoptrackError("sphere diameters must be positive")
    return t


def _state(ids, xyz, d, uvw, kind: str) -> pd.DataFrame:
    xyz = np.asarray(xyz, dtype=float).reshape(-1, 3)
    uvw = np.asarray(uvw, dtype=float).reshape(-1, 3)
    return pd.DataFrame({
        "particle": np.asarray(ids, dtype=np.int64), "x_mm": xyz[:, 0], "y_mm": xyz[:, 1],
        "z_mm": xyz[:, 2], "diameter_mm": np.asarray(d, dtype=float), "u_mm_s": uvw[:, 0],
        "v_mm_s": uvw[:, 1], "w_mm_s": uvw[:, 2], "kind": kind})


@dataclass(frozen=True, eq=False)
class Translation:
    """Uniform translation: ``p(t) = p(0) + V t``.

    Parameters
    ----------
    spheres : DataFrame
        ``x_mm, y_mm, z_mm, diameter_mm`` at ``t = 0`` (target frame); row ``i`` is
        particle ``i``.
    velocity_mm_s : (float, float, float)
        ``V = (u, v, w)``, mm/s.
    """

    spheres: pd.DataFrame
    velocity_mm_s: tuple[float, float, float] = (0.0, 0.0, 0.0)

    def __post_init__(self) -> None:
        object.__setattr__(self, "spheres", _spheres(self.spheres))
        object.__setattr__(self, "velocity_mm_s",
                           tuple(_vec("velocity_mm_s", self.velocity_mm_s).tolist()))

    def state(self, t_s: float) -> pd.DataFrame:
        """Particles at time ``t_s`` (s): ``particle, x_mm, ..., w_mm_s, kind``."""
        s = self.spheres
        v = np.asarray(self.velocity_mm_s)
        xyz = s[["x_mm", "y_mm", "z_mm"]].to_numpy() + v * float(t_s)
        return _state(np.arange(len(s)), xyz, s["diameter_mm"], np.tile(v, (len(s), 1)),
                      "sphere")


def _rotation_matrix(axis: np.ndarray, angle: float) -> np.ndarray:
    """Rodrigues' rotation by ``angle`` (rad) about the unit vector ``axis``."""
    k = np.array([[0.0, -axis[2], axis[1]], [axis[2], 0.0, -axis[0]],
                  [-axis[1], axis[0], 0.0]])
    return np.eye(3) + math.sin(angle) * k + (1.0 - math.cos(angle)) * (k @ k)


@dataclass(frozen=True, eq=False)
class Rotation:
    """Solid rotation about an axis through a point: ``p(t) = c + R(omega t) (p(0) - c)``,
    velocity ``omega n x (p - c)``.

    Parameters
    ----------
    spheres : DataFrame
        ``x_mm, y_mm, z_mm, diameter_mm`` at ``t = 0`` (target frame).
    rate_deg_s : float
        Angular rate ``omega``, degrees per second (right-handed about ``axis``).
    axis : (float, float, float)
        Direction of the axis ``n`` (normalised here).
    centre_mm : (float, float, float)
        A point ``c`` of the axis, mm.
    """

    spheres: pd.DataFrame
    rate_deg_s: float = 0.0
    axis: tuple[float, float, float] = (0.0, 0.0, 1.0)
    centre_mm: tuple[float, float, float] = (0.0, 0.0, 0.0)

    def __post_init__(self) -> None:
        object.__setattr__(self, "spheres", _spheres(self.spheres))
        if not math.isfinite(self.rate_deg_s):
            raise ParameterError("rate_deg_s", f"must be finite, got {self.rate_deg_s}")
        object.__setattr__(self, "axis", tuple(_unit("axis", self.axis).tolist()))
        object.__setattr__(self, "centre_mm", tuple(_vec("centre_mm", self.centre_mm).tolist()))

    def state(self, t_s: float) -> pd.DataFrame:
        """Particles at time ``t_s`` (s): ``particle, x_mm, ..., w_mm_s, kind``."""
        s = self.spheres
        n, c = np.asarray(self.axis), np.asarray(self.centre_mm)
        omega = math.radians(self.rate_deg_s)
        rel = (s[["x_mm", "y_mm", "z_mm"]].to_numpy() - c) @ _rotation_matrix(
            n, omega * float(t_s)).T
        return _state(np.arange(len(s)), c + rel, s["diameter_mm"],
                      omega * np.cross(n, rel), "sphere")


@dataclass(frozen=True, eq=False)
class Splash:
    """A drop impact and its secondary droplets (Hall (2019) Chapter VIII.A).

    Time ``t = 0`` is the impact (the drop touches the surface at ``impact_mm``).

    Parameters
    ----------
    droplets : DataFrame
        Secondary droplets at ``t_ref_s``: ``x_mm, y_mm, z_mm, diameter_mm, u_mm_s,
        v_mm_s, w_mm_s`` (target frame); row ``i`` is particle ``i``. They exist for
        ``t >= 0`` and fly ballistically: ``p(t) = p_ref + u_ref (t - t_ref) +
        g (t - t_ref)^2 / 2``. :meth:`random` draws them with the radial law.
    impact_mm : (float, float, float)
        Impact point ``c`` (on the liquid surface), mm.
    t_ref_s : float
        Time of the droplets' state, s after impact.
    gravity_mm_s2 : (float, float, float)
        Gravity vector, mm/s^2 (:func:`gravity_vector`).
    drop_diameter_mm, drop_speed_mm_s : float
        The impacting drop: diameter ``d0`` and speed ``V0`` at impact (along gravity;
        0 leaves the drop out). For ``t < 0`` its centre is at ``c - n d0 / 2 +
        n (V0 t + |g| t^2 / 2)`` (``n`` the unit gravity vector; the direction of fall is
        ``+z`` when gravity is off), its velocity ``(V0 + |g| t) n``; its id is
        ``len(droplets)``.
    slope_per_s, offset_mm_s : float
        The radial law ``u_r = a r + b`` the droplets were drawn with (recorded, NaN when
        unknown).
    """

    droplets: pd.DataFrame
    impact_mm: tuple[float, float, float] = (0.0, 0.0, 0.0)
    t_ref_s: float = 0.0
    gravity_mm_s2: tuple[float, float, float] = (0.0, G_MM_S2, 0.0)
    drop_diameter_mm: float = 3.2
    drop_speed_mm_s: float = 4090.0
    slope_per_s: float = float("nan")
    offset_mm_s: float = float("nan")

    def __post_init__(self) -> None:
        d = self.droplets if isinstance(self.droplets, pd.DataFrame) else pd.DataFrame(
            self.droplets)
        vel = ["u_mm_s", "v_mm_s", "w_mm_s"]
        if [c for c in vel if c not in d.columns]:
            raise PlenoptrackError(f"droplet table needs velocity columns {vel}")
        t = _spheres(d).join(d[vel].astype(float).reset_index(drop=True))
        if not np.isfinite(t[vel].to_numpy()).all():
            raise PlenoptrackError("droplet velocities hold NaN or infinite values")
        object.__setattr__(self, "droplets", t)
        object.__setattr__(self, "impact_mm", tuple(_vec("impact_mm", self.impact_mm).tolist()))
        object.__setattr__(self, "gravity_mm_s2",
                           tuple(_vec("gravity_mm_s2", self.gravity_mm_s2).tolist()))
        for name in ("t_ref_s", "drop_diameter_mm", "drop_speed_mm_s"):
            v = float(getattr(self, name))
            if not math.isfinite(v) or (name != "t_ref_s" and v < 0):
                raise ParameterError(name, f"must be a finite number >= 0, got {v}")
            object.__setattr__(self, name, v)
        if self.t_ref_s < 0:
            raise ParameterError("t_ref_s", f"must be >= 0 (after impact), got {self.t_ref_s}")

    @property
    def fall_direction(self) -> np.ndarray:
        """Unit vector of the drop's fall (gravity's direction; ``+z`` without gravity)."""
        g = np.asarray(self.gravity_mm_s2)
        n = float(np.linalg.norm(g))
        return g / n if n > 0 else np.array([0.0, 0.0, 1.0])

    @property
    def drop_id(self) -> int:
        """The impacting drop's particle id (after the droplets')."""
        return len(self.droplets)

    @classmethod
    def random(cls, n: int, *, impact_mm: Sequence[float] = (0.0, 0.0, 0.0),
               slope_per_s: float = 500.0, offset_mm_s: float = 0.0,
               radius_mm: tuple[float, float] = (1.0, 5.0),
               elevation_deg: tuple[float, float] = (10.0, 60.0),
               diameter_mm: tuple[float, float] = (0.3, 0.6), t_ref_s: float = 0.002,
               gravity_mm_s2: Sequence[float] = (0.0, G_MM_S2, 0.0),
               drop_diameter_mm: float = 3.2, drop_speed_mm_s: float = 4090.0,
               min_separation_mm: float = 0.0, seed: int = 0) -> Splash:
        """``n`` secondary droplets drawn above the liquid surface with the radial law.

        At ``t_ref_s`` each droplet lies at distance ``r`` (uniform in ``radius_mm``) from
        the impact point, at an elevation (uniform in ``elevation_deg``) above the
        surface (the plane through ``impact_mm`` normal to gravity) and a uniform
        azimuth; its velocity is ``(a r + b) r_hat`` (``a = slope_per_s``,
        ``b = offset_mm_s``). Diameters uniform in ``diameter_mm``; no two droplets closer
        than ``min_separation_mm`` (surface to surface). Defaults: a 3.2 mm drop at
        4.09 m/s (Hall (2019) Table 8: We about 700 for water), 2 ms after impact.

        Examples
        --------
        >>> s = Splash.random(20, slope_per_s=400.0, seed=1)
        >>> st = s.state(s.t_ref_s)
        >>> r = st[["x_mm", "y_mm", "z_mm"]].to_numpy()
        >>> u = st[["u_mm_s", "v_mm_s", "w_mm_s"]].to_numpy()
        >>> bool(abs((u * r).sum(1) / (r * r).sum(1) - 400.0).max() < 1e-9)
        True
        """
        if n < 0:
            raise ParameterError("n", f"must be >= 0, got {n}")
        c = _vec("impact_mm", impact_mm)
        g = _vec("gravity_mm_s2", gravity_mm_s2)
        r0, r1 = (float(v) for v in radius_mm)
        e0, e1 = (float(v) for v in elevation_deg)
        d0, d1 = (float(v) for v in diameter_mm)
        if not (0 <= r0 <= r1 and math.isfinite(r1)):
            raise ParameterError("radius_mm", f"must satisfy 0 <= min <= max, got {radius_mm}")
        if not (-90 <= e0 <= e1 <= 90):
            raise ParameterError("elevation_deg", f"must satisfy -90 <= min <= max <= 90, "
                                 f"got {elevation_deg}")
        if not (0 < d0 <= d1 and math.isfinite(d1)):
            raise ParameterError("diameter_mm", f"must satisfy 0 < min <= max, got "
                                 f"{diameter_mm}")
        for name, v in (("slope_per_s", slope_per_s), ("offset_mm_s", offset_mm_s)):
            if not math.isfinite(v):
                raise ParameterError(name, f"must be finite, got {v}")
        gn = float(np.linalg.norm(g))
        up = -g / gn if gn > 0 else np.array([0.0, 0.0, -1.0])
        e1v = np.cross(up, [0.0, 0.0, 1.0] if abs(up[2]) < 0.9 else [1.0, 0.0, 0.0])
        e1v /= np.linalg.norm(e1v)
        e2v = np.cross(up, e1v)
        rng = np.random.default_rng(seed)
        pts = np.zeros((n, 4))
        k = tries = 0
        while k < n:
            tries += 1
            if tries > 10000 + 500 * n:
                raise PlenoptrackError(
                    f"could not place {n} droplets of {d0}-{d1} mm with "
                    f"{min_separation_mm} mm gaps at {r0}-{r1} mm from the impact (placed "
                    f"{k}); widen radius_mm or ask for fewer")
            r = r0 + rng.random() * (r1 - r0)
            el = math.radians(e0 + rng.random() * (e1 - e0))
            az = 2.0 * math.pi * rng.random()
            rhat = (math.cos(el) * (math.cos(az) * e1v + math.sin(az) * e2v)
                    + math.sin(el) * up)
            p = c + r * rhat
            d = d0 + rng.random() * (d1 - d0)
            if k and np.any(np.linalg.norm(pts[:k, :3] - p, axis=1)
                            < 0.5 * (pts[:k, 3] + d) + min_separation_mm):
                continue
            pts[k] = (*p, d)
            k += 1
        rel = pts[:, :3] - c
        r = np.linalg.norm(rel, axis=1)
        with np.errstate(invalid="ignore", divide="ignore"):
            rhat = np.where(r[:, None] > 0, rel / np.where(r > 0, r, 1.0)[:, None], 0.0)
        u = (slope_per_s * r + offset_mm_s)[:, None] * rhat
        table = pd.DataFrame({"x_mm": pts[:, 0], "y_mm": pts[:, 1], "z_mm": pts[:, 2],
                              "diameter_mm": pts[:, 3], "u_mm_s": u[:, 0], "v_mm_s": u[:, 1],
                              "w_mm_s": u[:, 2]})
        return cls(table, impact_mm=tuple(c), t_ref_s=t_ref_s, gravity_mm_s2=tuple(g),
                   drop_diameter_mm=drop_diameter_mm, drop_speed_mm_s=drop_speed_mm_s,
                   slope_per_s=float(slope_per_s), offset_mm_s=float(offset_mm_s))

    def state(self, t_s: float) -> pd.DataFrame:
        """Particles at ``t_s`` (s after impact): the drop before the impact, the
        droplets from it on."""
        t = float(t_s)
        g = np.asarray(self.gravity_mm_s2)
        if t < 0:
            if self.drop_diameter_mm <= 0 or self.drop_speed_mm_s <= 0:
                return _state([], np.zeros((0, 3)), [], np.zeros((0, 3)), "drop")
            nrm = self.fall_direction
            gn = float(np.linalg.norm(g))
            c = np.asarray(self.impact_mm) - nrm * self.drop_diameter_mm / 2.0
            p = c + nrm * (self.drop_speed_mm_s * t + 0.5 * gn * t * t)
            return _state([self.drop_id], p, [self.drop_diameter_mm],
                          nrm * (self.drop_speed_mm_s + gn * t), "drop")
        d = self.droplets
        dt = t - self.t_ref_s
        u = d[["u_mm_s", "v_mm_s", "w_mm_s"]].to_numpy()
        p = d[["x_mm", "y_mm", "z_mm"]].to_numpy() + u * dt + 0.5 * g * dt * dt
        return _state(np.arange(len(d)), p, d["diameter_mm"], u + g * dt, "droplet")


def sequence_truth(motion, frames: int, dt_s: float, *, t0_s: float = 0.0) -> pd.DataFrame:
    """Truth of every frame: ``motion.state`` at ``t_s = t0_s + k dt_s``, ``k < frames``.

    Parameters
    ----------
    motion : Translation, Rotation or Splash
        Anything with a ``state(t_s) -> DataFrame`` method.
    frames : int
        Number of frames (>= 1).
    dt_s : float
        Time between frames, s (> 0).
    t0_s : float
        Time of frame 0, s.

    Returns
    -------
    DataFrame
        :data:`TRUTH_COLUMNS`, sorted by frame then particle.
    """
    if int(frames) != frames or frames < 1:
        raise ParameterError("frames", f"must be a whole number >= 1, got {frames}")
    if not (math.isfinite(dt_s) and dt_s > 0):
        raise ParameterError("dt_s", f"must be positive, got {dt_s}")
    if not math.isfinite(t0_s):
        raise ParameterError("t0_s", f"must be finite, got {t0_s}")
    parts = []
    for k in range(int(frames)):
        t = round(float(t0_s) + k * float(dt_s), 12)  # no -1e-20 s 'before the impact'
        s = motion.state(t)
        s.insert(1, "frame", k)
        s.insert(2, "t_s", t)
        parts.append(s)
    out = pd.concat(parts, ignore_index=True)
    return out[TRUTH_COLUMNS].sort_values(["frame", "particle"], kind="stable").reset_index(
        drop=True)


def in_view(truth: pd.DataFrame, camera, *, z_lim_mm: tuple[float, float] = (-10.0, 10.0),
            tilt_deg: tuple[float, float] = (0.0, 0.0),
            translation_mm: tuple[float, float, float] = (0.0, 0.0, 0.0)) -> np.ndarray:
    """Which particles a camera sees: the centre-view image of the sphere's centre lies
    on the sensor and its depth in ``z_lim_mm``.

    Parameters
    ----------
    truth : DataFrame
        ``x_mm, y_mm, z_mm`` (target frame).
    camera : Camera
    z_lim_mm : (float, float)
        Depth range (target frame), mm.
    tilt_deg, translation_mm :
        The rig pose (as :func:`~plenoptrack.simulate.render`).

    Returns
    -------
    ndarray of bool
    """
    from plenoptrack.simulate.geometry import Pose, Rig

    lo, hi = (float(v) for v in z_lim_mm)
    if not (math.isfinite(lo) and math.isfinite(hi) and lo <= hi):
        raise ParameterError("z_lim_mm", f"must be min max, got {z_lim_mm}")
    xyz = truth[["x_mm", "y_mm", "z_mm"]].to_numpy(dtype=float)
    if len(xyz) == 0:
        return np.zeros(0, dtype=bool)
    rig = Rig.from_camera(camera)
    cam = Pose(tuple(tilt_deg), tuple(translation_mm)).to_camera(xyz)
    ok = (xyz[:, 2] >= lo) & (xyz[:, 2] <= hi) & (cam[:, 2] > -0.9 * rig.l_o)
    px = np.full((len(xyz), 2), np.nan)
    if ok.any():
        px[ok] = rig.central_view_px(cam[ok])
    with np.errstate(invalid="ignore"):
        ok &= ((px[:, 0] >= 0) & (px[:, 0] <= rig.width_px - 1) & (px[:, 1] >= 0)
               & (px[:, 1] <= rig.height_px - 1))
    return ok
