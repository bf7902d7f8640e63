"""Perspective views: native light-field samples resampled onto a square grid.

The native samples of a view sit at the microlens centres (a hexagonal or rectangular
lattice). For image processing they are resampled, as LFIT does, onto a square grid
aligned with the sensor: view pixel ``(row, col)`` is the point of the microlens plane
whose micro-image centre would be at sensor position ``(x0_px + col * step_px,
y0_px + row * step_px)``, i.e. ``s = s0 + col * step``, ``t = t0 + row * step`` (mm).

Interpolation is linear in lattice-index space (``grid.fractional_indices``):
barycentric in the lattice triangle for a hexagonal array, bilinear in the lattice
cell for a rectangular one. The lens positions are the same for every view, so the
weights are computed once (:class:`Resampler`, a fixed-width sparse matrix
``n_pixels x n_lenses``) and applied to all views together.

Default step: half the micro-image pitch for hexagonal arrays (LFIT's choice: for an
unrotated array the view columns fall on every lens column, since alternate hexagonal rows
are staggered by half a pitch, and the lens rows, spaced 0.866 pitch, are oversampled, so
the resampling loses nothing of the native sampling in either direction) and one pitch for
rectangular arrays (the native sampling).
"""

from __future__ import annotations

import hashlib
from dataclasses import dataclass
from typing import Any

import numpy as np

from plenoptrack.camera import Camera
from plenoptrack.errors import PlenoptrackError
from plenoptrack.lightfield._views_kernels import (
    HEX_60,
    HEX_120,
    RECTANGULAR,
    apply_weights,
    lattice_weights,
)
from plenoptrack.lightfield.decode import LightField, ViewGeometry, grid_with_camera
from plenoptrack.mla.grid import MicrolensGrid


def default_step_px(grid: MicrolensGrid) -> float:
    """Default view-pixel step: pitch / 2 for hexagonal grids, the pitch for rectangular."""
    return grid.pitch_px / 2.0 if grid.layout == "hexagonal" else grid.pitch_px


@dataclass
class Resampler:
    """Precomputed interpolation from native lens samples to a square view grid.

    Attributes
    ----------
    idx : ndarray of int64, shape (n_pixels, K)
        Lens numbers (rows of the grid) of the ``K`` interpolation vertices of each view
        pixel (``K = 3`` hexagonal, ``4`` rectangular); ``idx[p, 0] = -1`` marks a pixel
        outside the microlens array.
    weights : ndarray of float64, shape (n_pixels, K)
        Interpolation weights (sum to 1 on valid pixels).
    shape : tuple of int
        ``(n_rows, n_cols)`` of the view images.
    x0_px, y0_px, step_px : float
        Sensor position (micro-image-centre space, px) of view pixel (0, 0) and the pixel
        step: pixel ``(row, col)`` corresponds to ``(x0_px + col*step_px, y0_px +
        row*step_px)``.
    n_lenses : int
    """

    idx: np.ndarray
    weights: np.ndarray
    shape: tuple[int, int]
    x0_px: float
    y0_px: float
    step_px: float
    n_lenses: int

    @classmethod
    def for_grid(cls, grid: MicrolensGrid, step_px: float | None = None) -> Resampler:
        """Build the weights for ``grid`` on a square grid of step ``step_px`` (px).

        The grid covers the bounding box of the micro-image centres, starting at the
        smallest ``x_px`` and ``y_px``.
        """
        step = default_step_px(grid) if step_px is None else float(step_px)
        if not (np.isfinite(step) and step > 0):
            raise PlenoptrackError(f"view pixel step must be positive, got {step_px}")
        c = grid.centres_px
        lo, hi = c.min(axis=0), c.max(axis=0)
        n_cols = int(np.floor((hi[0] - lo[0]) / step + 1e-9)) + 1
        n_rows = int(np.floor((hi[1] - lo[1]) / step + 1e-9)) + 1
        if n_rows * n_cols > 200_000_000:
            raise PlenoptrackError(f"view pixel step {step} px gives {n_cols}x{n_rows} px "
                                   "views; choose a larger step")
        xs = lo[0] + step * np.arange(n_cols)
        ys = lo[1] + step * np.arange(n_rows)
        pts = np.empty((n_rows, n_cols, 2))
        pts[..., 0] = xs[None, :]
        pts[..., 1] = ys[:, None]
        fij = grid.fractional_indices(pts.reshape(-1, 2))
        if grid.layout == "hexagonal":
            a1, a2 = grid.basis_px
            cell = HEX_60 if np.linalg.norm(a1 - a2) <= np.linalg.norm(a1 + a2) else HEX_120
        else:
            cell = RECTANGULAR
        ij = grid.indices
        ilo, jlo = ij.min(axis=0)
        ni, nj = ij.max(axis=0) - ij.min(axis=0) + 1
        table = np.full((nj + 2, ni + 2), -1, dtype=np.int64)  # 1-cell border of -1
        table[ij[:, 1] - jlo + 1, ij[:, 0] - ilo + 1] = np.arange(len(ij))
        k = 4 if cell == RECTANGULAR else 3
        idx = np.empty((len(fij), k), dtype=np.int64)
        w = np.empty((len(fij), k))
        lattice_weights(np.ascontiguousarray(fij), cell, table, int(ilo), int(jlo), idx, w)
        return cls(idx=np.ascontiguousarray(idx), weights=np.ascontiguousarray(w),
                   shape=(n_rows, n_cols), x0_px=float(lo[0]), y0_px=float(lo[1]),
                   step_px=step, n_lenses=grid.n_lenses)

    @property
    def inside(self) -> np.ndarray:
        """Boolean image ``(n_rows, n_cols)``: pixels covered by the microlens array."""
        return (self.idx[:, 0] >= 0).reshape(self.shape)

    @property
    def matrix(self):
        """The weights as a ``scipy.sparse.csr_matrix`` of shape (n_pixels, n_lenses)."""
        from scipy import sparse

        n_out, k = self.idx.shape
        ok = self.idx[:, 0] >= 0
        rows = np.repeat(np.arange(n_out), k).reshape(n_out, k)[ok]
        return sparse.csr_matrix((self.weights[ok].ravel(), (rows.ravel(),
                                  self.idx[ok].ravel())), shape=(n_out, self.n_lenses))

    def apply(self, samples: np.ndarray) -> np.ndarray:
        """Resample native samples ``(n_views, n_lenses)`` -> ``(n_views, n_rows, n_cols)``.

        NaN samples propagate to the pixels that use them; pixels outside the
        microlens array are NaN.
        """
        s = np.ascontiguousarray(samples, dtype=np.float32)
        if s.ndim == 1:
            s = s[None]
        if s.shape[1] != self.n_lenses:
            raise PlenoptrackError(f"samples have {s.shape[1]} lenses, the resampler was "
                                   f"built for {self.n_lenses}")
        out = np.empty((s.shape[0], self.shape[0] * self.shape[1]), dtype=np.float32)
        apply_weights(s, self.idx, self.weights, out)
        return out.reshape(s.shape[0], *self.shape)


@dataclass
class Views(ViewGeometry):
    """Perspective views on a square, sensor-aligned grid.

    Attributes
    ----------
    images : ndarray of float32, shape (n_views, n_rows, n_cols)
        ``images[m, row, col]``: view ``m`` at microlens-plane point
        ``(s, t) = (s0 + col * step, t0 + row * step)``. NaN outside the microlens array
        and where native samples are invalid.
    offsets_px : ndarray, shape (n_views, 2)
        ``(du_px, dv_px)`` sensor-pixel offset of each view from the micro-image centres.
    x0_px, y0_px, step_px : float
        Micro-image-centre sensor position (px) of view pixel (0, 0) and the step (px).
    grid : MicrolensGrid
    camera : Camera or None
        Needed for the millimetre properties (``has_optics``); pixel-unit work
        (``offsets_px``, ``x0_px``, ``step_px``, refocusing by shift) needs none.

    The native samples the views were resampled from are not kept: as large as the
    views themselves, nothing downstream reads them (keep the :class:`LightField` where
    it is needed).
    """

    images: np.ndarray
    offsets_px: np.ndarray
    x0_px: float
    y0_px: float
    step_px: float
    grid: MicrolensGrid
    camera: Camera | None = None

    @property
    def n_views(self) -> int:
        return int(self.images.shape[0])

    @property
    def shape(self) -> tuple[int, int]:
        """``(n_rows, n_cols)`` of each view."""
        return int(self.images.shape[1]), int(self.images.shape[2])

    def geometry(self, supersample: int = 1) -> dict[str, Any]:
        """Pixel geometry of an image on this grid, refined ``supersample`` times, for
        file metadata.

        Image pixel ``(row, col)`` sits at view-pixel coordinates ``(row / K, col / K)``
        (``K = supersample``), i.e. at micro-image-centre sensor position ``(x0_px + col *
        step_px, y0_px + row * step_px)`` with the fine ``step_px = self.step_px / K``.
        The millimetre keys (``s0_mm, t0_mm, step_mm``: microlens-plane position of pixel
        (0, 0) and the fine step) are present only when the optics are known.

        Returns
        -------
        dict
            ``n_rows, n_cols, x0_px, y0_px, step_px, supersample, mapping_px`` and, with
            optics, ``s0_mm, t0_mm, step_mm, mapping``.
        """
        k = check_supersample(supersample)
        n_rows, n_cols = supersampled_shape(self.shape, k)
        out: dict[str, Any] = {
            "n_rows": n_rows, "n_cols": n_cols,
            "x0_px": float(self.x0_px), "y0_px": float(self.y0_px),
            "step_px": float(self.step_px) / k, "supersample": k,
            "mapping_px": "x_px = x0_px + col * step_px, y_px = y0_px + row * step_px "
                          "(micro-image-centre sensor px)"}
        if self.has_optics:
            s0, t0 = self.st0_mm
            out.update(s0_mm=float(s0), t0_mm=float(t0), step_mm=float(self.step_mm) / k,
                       mapping="s = s0 + col * step, t = t0 + row * step (mm, microlens "
                               "plane)")
        return out

    def _mm_per_px(self) -> float:
        cam = self.require_camera()
        return cam.need("sensor", "pixel_pitch_mm") / cam.micro_image_scale

    @property
    def step_mm(self) -> float:
        """View pixel step on the microlens plane, mm."""
        return self.step_px * self._mm_per_px()

    @property
    def pitch_mm(self) -> float:
        """Microlens pitch on the microlens plane, mm (the grid's measured pitch)."""
        return self.grid.pitch_px * self._mm_per_px()

    @property
    def st0_mm(self) -> np.ndarray:
        """``(s0, t0)``: microlens-plane position of view pixel (0, 0), mm."""
        g = grid_with_camera(self.grid, self.camera)
        return g.sensor_px_to_mm(np.array([self.x0_px, self.y0_px])) / \
            self.require_camera().micro_image_scale

    def st_of_pixel(self, row: np.ndarray | float, col: np.ndarray | float):
        """``(s, t)`` mm of (fractional) view pixel coordinates ``(row, col)``."""
        s0, t0 = self.st0_mm
        step = self.step_mm
        return s0 + np.asarray(col, dtype=float) * step, t0 + np.asarray(row, dtype=float) * step

    def pixel_of_st(self, s: np.ndarray | float, t: np.ndarray | float):
        """``(row, col)`` (fractional view pixels) of microlens-plane points ``(s, t)`` mm."""
        s0, t0 = self.st0_mm
        step = self.step_mm
        return (np.asarray(t, dtype=float) - t0) / step, (np.asarray(s, dtype=float) - s0) / step

    def st_axes_mm(self) -> tuple[np.ndarray, np.ndarray]:
        """``(s, t)`` of the view columns (n_cols,) and rows (n_rows,), mm."""
        s, _ = self.st_of_pixel(0.0, np.arange(self.shape[1]))
        _, t = self.st_of_pixel(np.arange(self.shape[0]), 0.0)
        return s, t


def check_supersample(supersample) -> int:
    """``supersample`` as an int, or a clear error when it is not an integer >= 1."""
    if isinstance(supersample, bool) or int(supersample) != supersample or supersample < 1:
        raise PlenoptrackError(f"supersample must be an integer >= 1, got {supersample!r}")
    return int(supersample)


def supersampled_shape(shape: tuple[int, int], supersample: int) -> tuple[int, int]:
    """Shape ``((n_rows - 1) K + 1, (n_cols - 1) K + 1)`` of an image on the grid of views
    of ``shape`` refined ``supersample = K`` times (pixel (0, 0) coincides)."""
    k = check_supersample(supersample)
    return (shape[0] - 1) * k + 1, (shape[1] - 1) * k + 1


#: Resampling weights of the grids used last, by (exact lattice model, step): a sequence
#: of frames decoded with one grid builds them once (0.5 s for a 6600 x 4400 hexagonal
#: grid). Held here, by the module that builds them; at most ``_RESAMPLERS_KEPT``.
_RESAMPLERS: dict[tuple[str, float], Resampler] = {}
_RESAMPLERS_KEPT = 2


def _lattice_key(grid: MicrolensGrid) -> str:
    """Hash of everything :meth:`Resampler.for_grid` reads from the grid (exact values,
    unlike the rounded :meth:`MicrolensGrid.fingerprint`)."""
    h = hashlib.sha256(grid.layout.encode())
    for a in (np.asarray(grid.image_shape, dtype=np.int64), grid.origin_px, grid.basis_px,
              grid.distortion_px, grid.indices):
        h.update(np.ascontiguousarray(a).tobytes())
    return h.hexdigest()


def cached_resampler(grid: MicrolensGrid, step_px: float | None = None) -> Resampler:
    """:meth:`Resampler.for_grid` of ``grid`` at ``step_px`` (default
    :func:`default_step_px`), built once per lattice model and step and reused by later
    calls (the last :data:`_RESAMPLERS_KEPT` are kept)."""
    step = default_step_px(grid) if step_px is None else float(step_px)
    key = (_lattice_key(grid), round(step, 9))
    if key not in _RESAMPLERS:
        while len(_RESAMPLERS) >= _RESAMPLERS_KEPT:
            del _RESAMPLERS[next(iter(_RESAMPLERS))]
        _RESAMPLERS[key] = Resampler.for_grid(grid, step)
    return _RESAMPLERS[key]


def perspective_views(lf: LightField, *, step_px: float | None = None,
                      resampler: Resampler | None = None) -> Views:
    """Resample a decoded light field onto square, sensor-aligned view images.

    Parameters
    ----------
    lf : LightField
        Native samples ``(n_views, n_lenses)``.
    step_px : float, optional
        View pixel step in micro-image-centre sensor pixels (default
        :func:`default_step_px`: pitch/2 hexagonal, pitch rectangular). On the microlens
        plane this is ``step_px * p_p / ((l_i + f_mu) / l_i)`` mm.
    resampler : Resampler, optional
        Reuse precomputed weights (frames of one sequence share the grid).

    Returns
    -------
    Views
        ``images`` of shape ``(n_views, n_rows, n_cols)`` float32, indexed
        ``[view, row (t), col (s)]``.
    """
    rs = resampler if resampler is not None else cached_resampler(lf.grid, step_px)
    imgs = rs.apply(lf.samples)
    return Views(images=imgs, offsets_px=lf.offsets_px.copy(), x0_px=rs.x0_px, y0_px=rs.y0_px,
                 step_px=rs.step_px, grid=lf.grid, camera=lf.camera)
