"""Rig description, thin-lens optics and the resolution theory of a plenoptic camera.

Conventions (see ``docs/conventions.md``):

* lengths in millimetres, angles in degrees in files and radians in code;
* magnification ``M`` is negative (the main lens inverts the image), as in Hall (2019);
* ``z`` is the object depth relative to the nominal focal plane, positive away from
  the camera;
* object-space lateral coordinates ``(x, y)`` are *image aligned*: ``x`` grows with
  sensor column and ``y`` with sensor row (the inversion by the main lens is folded
  into the frame), which is the frame of Hall (2019) Eq. 5;
* light-field coordinates ``(u, v)`` are positions on the main-lens aperture plane and
  ``(s, t)`` positions on the microlens plane, both in mm in the physical camera frame
  whose axes are parallel to the sensor columns (``u``, ``s``) and rows (``v``, ``t``),
  origin on the optical axis.
"""

from __future__ import annotations

import math
import tomllib
from dataclasses import asdict, dataclass, field, fields
from os import PathLike
from pathlib import Path
from typing import Any

import numpy as np

from plenoptrack.errors import PlenoptrackError

LAYOUTS = ("hexagonal", "rectangular")


@dataclass(frozen=True)
class Sensor:
    """Image sensor.

    Attributes
    ----------
    pixel_pitch_mm : float
        Pixel pitch (square pixels), mm.
    width_px, height_px : int
        Sensor size in pixels (columns, rows).
    bit_depth : int
        Bits per pixel of the raw frames (8, 10, 12, 14 or 16).
    full_well_e : float
        Full-well capacity in electrons (used by the simulator's photon noise).
    read_noise_e : float
        Read noise, electrons RMS (used by the simulator).
    """

    pixel_pitch_mm: float | None = None
    width_px: int | None = None
    height_px: int | None = None
    bit_depth: int = 16
    full_well_e: float = 20000.0
    read_noise_e: float = 10.0


@dataclass(frozen=True)
class MicrolensArray:
    """Microlens array.

    Attributes
    ----------
    pitch_mm : float
        Centre-to-centre spacing of neighbouring microlenses, mm.
    focal_length_mm : float
        Microlens focal length; the sensor sits this far behind the array, mm.
    layout : {"hexagonal", "rectangular"}
    rotation_deg : float
        Rotation of the array's first lattice axis from the sensor columns, degrees
        (positive turns +x towards +y, i.e. clockwise on screen).
    offset_x_mm, offset_y_mm : float
        Position of microlens (0, 0) relative to the optical axis, on the array plane, mm.
    """

    pitch_mm: float | None = None
    focal_length_mm: float | None = None
    layout: str | None = None
    rotation_deg: float = 0.0
    offset_x_mm: float = 0.0
    offset_y_mm: float = 0.0


@dataclass(frozen=True)
class MainLens:
    """Main (objective) lens, modelled as a thin lens.

    Attributes
    ----------
    focal_length_mm : float
    f_number : float
        Aperture diameter is ``focal_length_mm / f_number``.
    magnification : float
        Nominal magnification at the nominal focal plane; negative.
    distortion_k1, distortion_k2 : float
        Radial distortion (simulator): the object point conjugate to microlens-plane
        position ``s`` at the nominal focal plane is ``(s / M) (1 + k1 r^2 + k2 r^4)``,
        ``r = |s| / R`` with ``R`` the sensor half-diagonal.
    """

    focal_length_mm: float | None = None
    f_number: float | None = None
    magnification: float | None = None
    distortion_k1: float = 0.0
    distortion_k2: float = 0.0


_SECTIONS = {"sensor": Sensor, "microlens_array": MicrolensArray, "main_lens": MainLens}
_INT_FIELDS = {"width_px", "height_px", "bit_depth"}
_STR_FIELDS = {"layout"}
_SIGNED_FIELDS = {"rotation_deg", "offset_x_mm", "offset_y_mm", "distortion_k1", "distortion_k2",
                  "magnification"}


def _missing(name: str) -> PlenoptrackError:
    return PlenoptrackError(
        f"the camera description lacks {name}; give it in the camera file or set it"
    )


@dataclass(frozen=True)
class Camera:
    """A plenoptic rig: sensor, microlens array and main lens.

    Every field is optional where the data can tell (e.g. the microlens grid is
    measured from a white image); the derived optics raise a clear error when a
    needed value is missing.
    """

    sensor: Sensor = field(default_factory=Sensor)
    microlens_array: MicrolensArray = field(default_factory=MicrolensArray)
    main_lens: MainLens = field(default_factory=MainLens)

    # ------------------------------------------------------------------ loading
    @classmethod
    def from_dict(cls, data: dict[str, Any], source: str | PathLike | None = None) -> Camera:
        """Build and validate a camera from a nested mapping (the TOML structure)."""
        if not isinstance(data, dict):
            raise PlenoptrackError("camera description must be a table", source)
        unknown = set(data) - set(_SECTIONS)
        if unknown:
            raise PlenoptrackError(
                f"unknown section(s) {sorted(unknown)}; expected {sorted(_SECTIONS)}", source
            )
        parts = {}
        for name, klass in _SECTIONS.items():
            sec = data.get(name, {})
            if not isinstance(sec, dict):
                raise PlenoptrackError(f"[{name}] must be a table", source)
            allowed = {f.name for f in fields(klass)}
            bad = set(sec) - allowed
            if bad:
                raise PlenoptrackError(
                    f"unknown key(s) {sorted(bad)} in [{name}]; allowed: {sorted(allowed)}", source
                )
            values = {}
            for key, val in sec.items():
                where = f"[{name}] {key}"
                if key in _STR_FIELDS:
                    if not isinstance(val, str):
                        raise PlenoptrackError(f"{where} must be a string", source)
                    val = val.lower()
                    if val in ("hex", "rect"):
                        val = {"hex": "hexagonal", "rect": "rectangular"}[val]
                    if val not in LAYOUTS:
                        raise PlenoptrackError(f"{where} must be one of {LAYOUTS}", source)
                elif key in _INT_FIELDS:
                    if isinstance(val, bool) or not isinstance(val, int):
                        raise PlenoptrackError(f"{where} must be an integer, got {val!r}", source)
                    if val <= 0:
                        raise PlenoptrackError(f"{where} must be positive, got {val}", source)
                else:
                    if isinstance(val, bool) or not isinstance(val, (int, float)):
                        raise PlenoptrackError(f"{where} must be a number, got {val!r}", source)
                    val = float(val)
                    if not math.isfinite(val):
                        raise PlenoptrackError(f"{where} must be finite", source)
                    if key not in _SIGNED_FIELDS and val <= 0:
                        raise PlenoptrackError(f"{where} must be positive, got {val}", source)
                values[key] = val
            parts[name] = klass(**values)
        cam = cls(**parts)
        cam._check(source)
        return cam

    @classmethod
    def from_toml(cls, path: str | PathLike) -> Camera:
        """Read and validate a camera TOML file (the format: ``docs/conventions.md``, "Camera")."""
        path = Path(path)
        if not path.exists():
            raise PlenoptrackError("no such file", path)
        try:
            data = tomllib.loads(path.read_text())
        except (tomllib.TOMLDecodeError, UnicodeDecodeError) as exc:
            raise PlenoptrackError(f"not a valid TOML file: {exc}", path) from None
        return cls.from_dict(data, path)

    def to_dict(self) -> dict[str, dict[str, Any]]:
        """Nested mapping of the set (non-None) fields, as in the TOML file."""
        out = {}
        for name in _SECTIONS:
            sec = {k: v for k, v in asdict(getattr(self, name)).items() if v is not None}
            out[name] = sec
        return out

    def to_toml(self) -> str:
        """TOML text of this camera (round-trips through :meth:`from_toml`)."""
        lines = []
        for name, sec in self.to_dict().items():
            lines.append(f"[{name}]")
            for key, val in sec.items():
                lines.append(f"{key} = {val!r}" if not isinstance(val, str) else f'{key} = "{val}"')
            lines.append("")
        return "\n".join(lines)

    def _check(self, source: str | PathLike | None) -> None:
        m = self.main_lens.magnification
        if m is not None and not m < 0:
            raise PlenoptrackError(
                f"[main_lens] magnification must be negative (the image is inverted), got {m}",
                source,
            )
        if self.sensor.bit_depth not in (8, 10, 12, 14, 16, 32):
            raise PlenoptrackError(
                f"[sensor] bit_depth must be 8, 10, 12, 14, 16 or 32, got {self.sensor.bit_depth}",
                source,
            )
        ml, px = self.microlens_array.pitch_mm, self.sensor.pixel_pitch_mm
        if ml is not None and px is not None and ml < 2 * px:
            raise PlenoptrackError(
                f"[microlens_array] pitch_mm {ml} is less than two pixels ({px} mm each): "
                "no angular sampling is possible",
                source,
            )

    def differences(self, other: Camera, *, rtol: float = 1e-9) -> list[tuple[str, Any, Any]]:
        """Fields set in both cameras whose values differ.

        Returns
        -------
        list of (field, mine, theirs)
            ``field`` as ``"[section] key"``; numbers are compared with relative
            tolerance ``rtol``.
        """
        out = []
        for name in _SECTIONS:
            a, b = getattr(self, name), getattr(other, name)
            for f in fields(a):
                x, y = getattr(a, f.name), getattr(b, f.name)
                if x is None or y is None:
                    continue
                if isinstance(x, str) or isinstance(y, str):
                    same = x == y
                else:
                    same = math.isclose(float(x), float(y), rel_tol=rtol, abs_tol=1e-15)
                if not same:
                    out.append((f"[{name}] {f.name}", x, y))
        return out

    def difference(self, other: Camera) -> str | None:
        """The first of :meth:`differences` in words (``"[main_lens] f_number: 2.8 vs
        4.0"``, plus how many more), or None when the cameras agree."""
        diff = self.differences(other)
        if not diff:
            return None
        key, a, b = diff[0]
        more = f" (and {len(diff) - 1} more)" if len(diff) > 1 else ""
        return f"{key}: {a!r} vs {b!r}{more}"

    # ------------------------------------------------------------------ derived
    def need(self, section: str, key: str) -> float:
        """The value of ``[section] key``, or a clear error naming it when it is unset."""
        val = getattr(getattr(self, section), key)
        if val is None:
            raise _missing(f"[{section}] {key}")
        return val

    @property
    def has_optics(self) -> bool:
        """True when millimetre light-field coordinates can be computed: pixel pitch,
        microlens focal length, main-lens focal length and magnification are set."""
        return None not in (self.sensor.pixel_pitch_mm, self.microlens_array.focal_length_mm,
                            self.main_lens.focal_length_mm, self.main_lens.magnification)

    @property
    def optics(self) -> ThinLens:
        """The main lens as a :class:`ThinLens` (needs focal length and magnification)."""
        return ThinLens(
            self.need("main_lens", "focal_length_mm"), self.need("main_lens", "magnification")
        )

    @property
    def aperture_diameter_mm(self) -> float:
        """Main-lens aperture diameter ``F / N``, mm."""
        return self.need("main_lens", "focal_length_mm") / self.need("main_lens", "f_number")

    @property
    def pixels_per_microlens(self) -> float:
        """``N = p_mu / p_p``: sensor pixels across one microlens pitch."""
        return self.need("microlens_array", "pitch_mm") / self.need("sensor", "pixel_pitch_mm")

    @property
    def uv_per_pixel_mm(self) -> float:
        """Aperture-plane distance seen by one sensor pixel of micro-image offset, mm.

        A pixel offset ``d`` (mm on the sensor) from a micro-image centre sees the
        aperture point ``u = -d * l_i / f_mu``; this is ``p_p * l_i / f_mu``.
        """
        return (
            self.need("sensor", "pixel_pitch_mm")
            * self.optics.l_i
            / self.need("microlens_array", "focal_length_mm")
        )

    @property
    def micro_image_scale(self) -> float:
        """``(l_i + f_mu) / l_i``: micro-image centres are microlens centres times this."""
        li = self.optics.l_i
        return (li + self.need("microlens_array", "focal_length_mm")) / li

    def resolution(self) -> Resolution:
        """Resolution theory of Hall (2019) Eqs. 10-13 for this rig (:func:`resolution`).

        References
        ----------
        .. [1] E. M. Hall, Development and uncertainty characterization of 3D particle location
           from refocused and perspective shifted plenoptic images, PhD dissertation, Auburn
           University, 2019.
        """
        return resolution(
            focal_length_mm=self.need("main_lens", "focal_length_mm"),
            magnification=self.need("main_lens", "magnification"),
            microlens_pitch_mm=self.need("microlens_array", "pitch_mm"),
            microlens_focal_length_mm=self.need("microlens_array", "focal_length_mm"),
            pixel_pitch_mm=self.need("sensor", "pixel_pitch_mm"),
            f_number=self.main_lens.f_number,
        )


def choose_camera(
    explicit: Camera | None = None,
    stored: list[tuple[Camera | None, str | PathLike | None]] | tuple = (),
    *,
    explicit_source: str | PathLike | None = None,
) -> tuple[Camera | None, str | None]:
    """The camera a verb works with: optics given once travel with the data.

    Parameters
    ----------
    explicit : Camera, optional
        A camera given for this call (``--camera``); it overrides every stored one.
    stored : list of (Camera or None, source)
        The cameras carried by the files of the call, in order of precedence (the
        calibration file first, then the MLA file); ``source`` names the file.
    explicit_source : path, optional
        Name of the explicit camera's file, for the result.

    Returns
    -------
    camera : Camera or None
        ``explicit``, else the first stored camera, else None.
    source : str or None
        The file it comes from.

    Raises
    ------
    PlenoptrackError
        Without an explicit camera, when two stored cameras disagree on a value (the
        message names both files and the field): silently preferring one would give
        millimetre coordinates that the other file's users did not mean.
    """
    if explicit is not None:
        return explicit, None if explicit_source is None else str(explicit_source)
    have = [(c, s) for c, s in stored if c is not None]
    if not have:
        return None, None
    first, src = have[0]
    for other, osrc in have[1:]:
        diff = first.difference(other)
        if diff:
            raise PlenoptrackError(f"{src} and {osrc} disagree on the camera's {diff}; give "
                                   "--camera to say which optics to use")
    return first, None if src is None else str(src)


@dataclass(frozen=True)
class ThinLens:
    """Thin-lens relations of the main lens (Hall (2019) Eq. 5 and Appendix A).

    Parameters
    ----------
    f : float
        Focal length, mm.
    M : float
        Nominal magnification (negative).

    References
    ----------
    .. [1] E. M. Hall, Development and uncertainty characterization of 3D particle location
       from refocused and perspective shifted plenoptic images, PhD dissertation, Auburn
       University, 2019.
    """

    f: float
    M: float

    def __post_init__(self) -> None:
        if not self.f > 0:
            raise PlenoptrackError(f"focal length must be positive, got {self.f}")
        if not self.M < 0:
            raise PlenoptrackError(f"magnification must be negative, got {self.M}")

    @property
    def l_i(self) -> float:
        """Nominal image distance ``f (1 - M)``, mm (lens to microlens plane)."""
        return self.f * (1.0 - self.M)

    @property
    def l_o(self) -> float:
        """Nominal object distance ``f (1 - 1/M)``, mm (lens to nominal focal plane)."""
        return self.f * (1.0 - 1.0 / self.M)

    def image_distance(self, object_distance: np.ndarray | float) -> np.ndarray | float:
        """Image distance of an object at ``object_distance`` from the lens, mm."""
        lo = np.asarray(object_distance, dtype=float)
        return lo * self.f / (lo - self.f)

    def object_distance(self, image_distance: np.ndarray | float) -> np.ndarray | float:
        """Object distance conjugate to ``image_distance``, mm."""
        li = np.asarray(image_distance, dtype=float)
        return li * self.f / (li - self.f)

    def alpha_from_z(self, z: np.ndarray | float) -> np.ndarray | float:
        """Refocus parameter ``alpha = l_i' / l_i`` of the plane at depth ``z`` (mm)."""
        return self.image_distance(self.l_o + np.asarray(z, dtype=float)) / self.l_i

    def z_from_alpha(self, alpha: np.ndarray | float) -> np.ndarray | float:
        """Depth ``z = f [1/M + 1/(alpha (1 - M) - 1)]`` (Hall (2019) Eq. 31), mm.

        References
        ----------
        .. [1] E. M. Hall, Development and uncertainty characterization of 3D particle location
           from refocused and perspective shifted plenoptic images, PhD dissertation, Auburn
           University, 2019.
        """
        a = np.asarray(alpha, dtype=float)
        return self.f * (1.0 / self.M + 1.0 / (a * (1.0 - self.M) - 1.0))

    def effective_magnification(self, alpha: np.ndarray | float) -> np.ndarray | float:
        """``M_e = -(alpha (1 - M) - 1)`` (Hall (2019) Eq. 35).

        References
        ----------
        .. [1] E. M. Hall, Development and uncertainty characterization of 3D particle location
           from refocused and perspective shifted plenoptic images, PhD dissertation, Auburn
           University, 2019.
        """
        return -(np.asarray(alpha, dtype=float) * (1.0 - self.M) - 1.0)

    def lightfield_to_object(self, u, v, s, t, alpha):
        """Hall (2019) Eq. 5: ray ``(u, v, s, t)`` refocused at ``alpha`` -> ``(x, y, z)``, mm.

        ``x, y`` are image-aligned object coordinates (see module docstring).

        References
        ----------
        .. [1] E. M. Hall, Development and uncertainty characterization of 3D particle location
           from refocused and perspective shifted plenoptic images, PhD dissertation, Auburn
           University, 2019.
        """
        u, v, s, t, a = (np.asarray(q, dtype=float) for q in (u, v, s, t, alpha))
        den = a * (1.0 - self.M) - 1.0
        return ((s - u) * a + u) / den, ((t - v) * a + v) / den, self.z_from_alpha(a)

    def object_to_lightfield(self, x, y, z, u, v):
        """Inverse of Eq. 5: microlens-plane point ``(s, t)`` of the ray from ``(x, y, z)``
        through aperture point ``(u, v)``, mm. Returns ``(s, t)``.

        References
        ----------
        .. [1] E. M. Hall, Development and uncertainty characterization of 3D particle location
           from refocused and perspective shifted plenoptic images, PhD dissertation, Auburn
           University, 2019.
        """
        x, y, z, u, v = (np.asarray(q, dtype=float) for q in (x, y, z, u, v))
        a = self.alpha_from_z(z)
        den = a * (1.0 - self.M) - 1.0
        # s' = x * den is the image point at alpha; s = u + (s' - u) / alpha
        return u + (x * den - u) / a, v + (y * den - v) / a


@dataclass(frozen=True)
class Resolution:
    """Theoretical performance of a plenoptic rig (Hall (2019) Eqs. 10-13), all in mm.

    References
    ----------
    .. [1] E. M. Hall, Development and uncertainty characterization of 3D particle location
       from refocused and perspective shifted plenoptic images, PhD dissertation, Auburn
       University, 2019.
    """

    dz_mm: float  #: depth resolution, Eq. 10
    dx_mm: float  #: in-plane resolution (microlens pitch in object space), Eq. 11
    dof_mm: float  #: depth of field of a perspective view, Eq. 12
    z_near_mm: float  #: near limit of the depth of field (negative: towards camera), Eq. 13
    z_far_mm: float  #: far limit, Eq. 13
    l_o_mm: float  #: nominal object distance
    l_i_mm: float  #: nominal image distance
    pixels_per_microlens: float  #: N = p_mu / p_p
    micro_image_diameter_px: float | None = None  #: aperture image behind a microlens, px
    image_f_number: float | None = None  #: l_i / D, compare with microlens f/# f_mu / p_mu
    microlens_f_number: float | None = None

    def to_dict(self) -> dict[str, float | None]:
        return asdict(self)


def resolution(
    *,
    focal_length_mm: float,
    magnification: float,
    microlens_pitch_mm: float,
    microlens_focal_length_mm: float,
    pixel_pitch_mm: float,
    f_number: float | None = None,
) -> Resolution:
    """Depth resolution, in-plane resolution and depth of field of Hall (2019) Eqs. 10-13.

    Parameters
    ----------
    focal_length_mm : float
        Main-lens focal length ``f``.
    magnification : float
        Nominal magnification ``M`` (negative).
    microlens_pitch_mm, microlens_focal_length_mm : float
        ``p_mu`` and ``f_mu``.
    pixel_pitch_mm : float
        ``p_p``.
    f_number : float, optional
        Main-lens f-number; adds the micro-image diameter and f-number matching.

    Returns
    -------
    Resolution

    Notes
    -----
    Eq. 10, with ``N = p_mu / p_p``::

        dz = f (M-1)^2 / (M (M-1) - f_mu N / (f (N-2))) - f (M-1)^2 / (M (M-1) + f_mu / f)

    Eq. 11: ``dx = p_mu / -M``. Eqs. 12-13 with ``D = p_p l_i / f_mu``::

        z_N = D l_o / (D + dx) - l_o,  z_F = D l_o / (D - dx) - l_o,  DOF = z_F - z_N

    ``z_F`` is infinite when ``D <= dx``.

    References
    ----------
    .. [1] E. M. Hall, Development and uncertainty characterization of 3D particle location
       from refocused and perspective shifted plenoptic images, PhD dissertation, Auburn
       University, 2019.
    """
    f, M = float(focal_length_mm), float(magnification)
    p_mu, f_mu, p_p = float(microlens_pitch_mm), float(microlens_focal_length_mm), float(
        pixel_pitch_mm
    )
    for name, val in (("focal length", f), ("microlens pitch", p_mu),
                      ("microlens focal length", f_mu), ("pixel pitch", p_p)):
        if not (math.isfinite(val) and val > 0):
            raise PlenoptrackError(f"{name} must be a positive number, got {val}")
    lens = ThinLens(f, M)
    n = p_mu / p_p
    if n <= 2:
        raise PlenoptrackError(
            f"the microlens pitch is only {n:.2f} pixels; Eq. 10 needs more than 2"
        )
    mm1 = M * (M - 1.0)
    dz = f * (M - 1.0) ** 2 / (mm1 - f_mu * n / (f * (n - 2.0))) - f * (M - 1.0) ** 2 / (
        mm1 + f_mu / f
    )
    dx = p_mu / -M
    D = p_p * lens.l_i / f_mu
    lo = lens.l_o
    z_near = D * lo / (D + dx) - lo
    z_far = D * lo / (D - dx) - lo if D > dx else math.inf
    extra: dict[str, float | None] = {}
    if f_number is not None:
        if not f_number > 0:
            raise PlenoptrackError(f"f-number must be positive, got {f_number}")
        aperture = f / f_number
        extra = {
            "micro_image_diameter_px": aperture * f_mu / lens.l_i / p_p,
            "image_f_number": lens.l_i / aperture,
            "microlens_f_number": f_mu / p_mu,
        }
    return Resolution(
        dz_mm=dz, dx_mm=dx, dof_mm=z_far - z_near, z_near_mm=z_near, z_far_mm=z_far,
        l_o_mm=lo, l_i_mm=lens.l_i, pixels_per_microlens=n, **extra,
    )
