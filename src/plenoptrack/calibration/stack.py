"""Calibrated focal stacks on a constant object-space grid (Hall (2019) Eq. 8, Chapter IV).

A plane of the stack is the object-space plane ``Z = z_mm`` of the target frame, sampled
on one in-plane grid of ``(X, Y)`` millimetres for every plane (:class:`ObjectGrid`), so a
particle does not drift sideways through the stack and its in-plane position is read in
the target frame directly. Output pixel ``(row, col)`` of plane ``Z`` is the mean, over
the views, of the light every view receives from the object point ``(X, Y, Z)``: the
calibration says where view ``(u, v)`` images it, ``(s, t) = model.project((X, Y, Z),
(u, v))``, and the view is read there (bilinear). ``project`` is evaluated on a lattice of
nodes every ``node_px`` output pixels and interpolated between them (the mapping is
smooth: with the default 16 px the interpolated read positions are within 0.02 view px
of the exact ones over the whole field of the distorted (k1 = 0.05) 6600 x 4400 px
benchmark rig, 0.005 px with 8).

The planes are made one at a time (:func:`iter_object_planes`), so a stack of hundreds of
planes is never held unless asked (:func:`object_focal_stack`). For a stack of many planes
the read positions of the nodes are not projected through the calibration plane by plane
but interpolated in ``Z`` (:data:`Z_TOL_PX`): a DLFC is a polynomial of its order in
``Z``, so its order + 1 depths give every plane's positions to rounding (the planes are
those of the plane-by-plane projection within 1e-7 of the image range on the 29 MP
benchmark rig); a thin-lens or VDW calibration takes the lowest degree that meets the
tolerance, or is projected plane by plane where none does.

References
----------
.. [1] E. M. Hall, Development and uncertainty characterization of 3D particle location
   from refocused and perspective shifted plenoptic images, PhD dissertation, Auburn
   University, 2019. Eq. 8 and Chapter IV.
"""

from __future__ import annotations

from collections.abc import Iterator
from dataclasses import dataclass

import numpy as np

from plenoptrack.calibration import _stack_kernels as kernels
from plenoptrack.calibration.file import model_of
from plenoptrack.errors import ParameterError, PlenoptrackError

__all__ = ["DEFAULT_NODE_PX", "Z_TOL_PX", "ObjectGrid", "ObjectStack", "iter_object_planes",
           "object_focal_stack", "object_grid"]

#: Output pixels between the nodes at which the calibration is evaluated.
DEFAULT_NODE_PX = 16


@dataclass(frozen=True)
class ObjectGrid:
    """An in-plane grid of the target frame: pixel ``(row, col)`` is at
    ``X = x0_mm + col * step_mm``, ``Y = y0_mm + row * step_mm``."""

    x0_mm: float  #: X of the first column, mm
    y0_mm: float  #: Y of the first row, mm
    step_mm: float  #: pixel size, mm
    n_rows: int  #: number of rows (along Y)
    n_cols: int  #: number of columns (along X)

    def __post_init__(self) -> None:
        if not (self.step_mm > 0 and self.n_rows >= 2 and self.n_cols >= 2):
            raise PlenoptrackError(f"an object grid needs step_mm > 0 and at least 2 x 2 "
                                   f"pixels, got {self}")

    @property
    def shape(self) -> tuple[int, int]:
        return self.n_rows, self.n_cols

    def xy_mm(self, rows, cols) -> tuple[np.ndarray, np.ndarray]:
        """``(X, Y)`` mm of (fractional) pixels."""
        return (self.x0_mm + np.asarray(cols, dtype=float) * self.step_mm,
                self.y0_mm + np.asarray(rows, dtype=float) * self.step_mm)

    def to_dict(self) -> dict:
        return {"x0_mm": self.x0_mm, "y0_mm": self.y0_mm, "step_mm": self.step_mm,
                "n_rows": self.n_rows, "n_cols": self.n_cols}


@dataclass
class ObjectStack:
    """Planes ``images[k]`` at depths ``z_mm[k]`` on ``grid`` (float32, NaN where no
    light arrives)."""

    images: np.ndarray
    z_mm: np.ndarray
    grid: ObjectGrid


def object_grid(views, calibration, *, supersample: int = 1,
                z_mm: float | None = None) -> ObjectGrid:
    """The default grid: the field the views see at the middle of the calibrated depth
    range (or at depth ``z_mm``), at the object-space size of one view pixel,
    ``supersample`` times finer.

    The field is the bounding box of the object points the centre view sees along the
    border of its image (through the calibration, extrapolated beyond the calibrated
    dots as the perspective method's triangulation is); the pixel size is a view pixel
    ``views.step_mm`` on the microlens plane divided by ``|d s / d X|`` of the centre
    view at the middle of that field.
    """
    from plenoptrack.calibration.sampler import CalibratedSampler
    from plenoptrack.lightfield.views import check_supersample

    k = check_supersample(supersample)
    model = model_of(calibration)
    vol = np.asarray(model.volume, dtype=float)
    z = float(np.mean(vol[2]) if z_mm is None else z_mm)
    n_r, n_c = views.shape
    rows = np.concatenate([np.linspace(0, n_r - 1, 9), np.full(9, n_r - 1.0),
                           np.linspace(0, n_r - 1, 9), np.zeros(9)])
    cols = np.concatenate([np.zeros(9), np.linspace(0, n_c - 1, 9), np.full(9, n_c - 1.0),
                           np.linspace(0, n_c - 1, 9)])
    s, t = views.st_of_pixel(rows, cols)
    xy = CalibratedSampler(model, z).object_points(s, t)
    if not np.isfinite(xy).all():
        raise PlenoptrackError("the calibration maps the views' border to no object point")
    lo, hi = xy.min(axis=0), xy.max(axis=0)
    centre = np.array([[(lo[0] + hi[0]) / 2, (lo[1] + hi[1]) / 2, z]])
    jac = model.jacobian(centre, np.zeros((1, 2)))[0]
    scale = float(np.sqrt(abs(np.linalg.det(jac[:, :2]))))  # microlens mm per object mm
    if not (np.isfinite(scale) and scale > 0):
        raise PlenoptrackError("the calibration gives no in-plane scale at the field centre")
    step = float(views.step_mm) / scale / k
    n_cols = int(np.floor((hi[0] - lo[0]) / step)) + 1
    n_rows = int(np.floor((hi[1] - lo[1]) / step)) + 1
    return ObjectGrid(float(lo[0]), float(lo[1]), step, n_rows, n_cols)


def iter_object_planes(views, calibration, z_mm, *, grid: ObjectGrid | None = None,
                       supersample: int = 1, aperture=None, min_weight: float | None = None,
                       node_px: int = DEFAULT_NODE_PX) -> Iterator[tuple[float, np.ndarray]]:
    """Refocus ``views`` onto the object-space planes ``z_mm``, one plane at a time.

    Parameters
    ----------
    views : plenoptrack.lightfield.Views
        Perspective views with optics (their ``uv_mm`` and ``st`` in mm).
    calibration : CalibrationFile or LightFieldModel
        Its ``project`` maps object points to the microlens plane.
    z_mm : array of float
        Depths of the planes, target frame, mm.
    grid : ObjectGrid, optional
        In-plane grid (default :func:`object_grid` with ``supersample``).
    supersample : int
        For the default grid: pixels per view pixel along each axis.
    aperture, min_weight
        As :func:`plenoptrack.lightfield.refocus` (views and weights; least fraction of the
        aperture weight a valid pixel needs).
    node_px : int
        Output pixels between the nodes at which the calibration is evaluated.

    Yields
    ------
    (float, ndarray of float32, shape grid.shape)
        The depth and the refocused plane ``[row (Y), col (X)]``.
    """
    from plenoptrack.lightfield.refocus import DEFAULT_MIN_WEIGHT, aperture_weights

    model = model_of(calibration)
    if not views.has_optics:
        raise PlenoptrackError("an object-space focal stack needs views with optics "
                               "(their aperture and microlens coordinates in mm)")
    zs = np.atleast_1d(np.asarray(z_mm, dtype=float))
    if not (zs.size and np.all(np.isfinite(zs))):
        raise ParameterError("z_mm", "must be one or more finite depths")
    if int(node_px) < 1:
        raise ParameterError("node_px", f"must be >= 1, got {node_px}")
    g = grid if grid is not None else object_grid(views, model, supersample=supersample)
    w = aperture_weights(views, aperture)
    total = float(w.sum())
    if total <= 0:
        raise PlenoptrackError("the aperture selects no views")
    frac = DEFAULT_MIN_WEIGHT if min_weight is None else float(min_weight)
    imgs = np.ascontiguousarray(views.images, dtype=np.float32)
    npx = int(node_px)
    # node (i, j) at output pixel (i node_px, j node_px); the last ones reach (or pass)
    # the last row / column, so every pixel lies between nodes
    rows_n = np.arange((g.n_rows - 2) // npx + 2) * npx
    cols_n = np.arange((g.n_cols - 2) // npx + 2) * npx
    xn, yn = g.xy_mm(*np.meshgrid(rows_n, cols_n, indexing="ij"))
    uv = np.asarray(views.uv_mm, dtype=float)
    n_v = len(uv)
    s0, t0 = views.st0_mm
    step = float(views.step_mm)
    # every node through every view: the (X, Y) and (u, v) columns are the same for every
    # plane, only Z changes
    p_all = np.empty((n_v * xn.size, 3))
    p_all[:, 0] = np.tile(xn.ravel(), n_v)
    p_all[:, 1] = np.tile(yn.ravel(), n_v)
    uv_all = np.repeat(uv, xn.size, axis=0)

    def read_positions(z: float) -> np.ndarray:
        """(2, V, NR, NC): view column and row at which every view sees every node."""
        p_all[:, 2] = z
        st = model.project(p_all, uv_all)
        pos = np.empty((2, n_v * xn.size))
        pos[0] = (st[:, 0] - s0) / step
        pos[1] = (st[:, 1] - t0) / step
        return pos.reshape(2, n_v, *xn.shape)

    # a DLFC is a polynomial of its order in Z: that degree interpolates it exactly
    in_z = _z_interpolation(read_positions, zs,
                            model.order if model.method == "dlfc" else None)
    for z in zs:
        pos = read_positions(z) if in_z is None else in_z(z)
        out = np.empty(g.shape, dtype=np.float32)
        kernels.object_plane_kernel(imgs, w, pos[0], pos[1], float(npx), frac * total, out)
        yield float(z), out


def object_focal_stack(views, calibration, z_mm, *, grid: ObjectGrid | None = None,
                       supersample: int = 1, aperture=None, min_weight: float | None = None,
                       node_px: int = DEFAULT_NODE_PX) -> ObjectStack:
    """All planes of :func:`iter_object_planes` held in one array.

    Returns
    -------
    ObjectStack
        ``images`` (n_planes, n_rows, n_cols) float32, ``z_mm``, ``grid``.

    Examples
    --------
    >>> import numpy as np
    >>> from plenoptrack.calibration.stack import ObjectGrid
    >>> ObjectGrid(-1.0, -1.0, 0.5, 5, 5).xy_mm(4, 4)
    (array(1.), array(1.))
    """
    g = grid if grid is not None else object_grid(views, calibration, supersample=supersample)
    zs = np.atleast_1d(np.asarray(z_mm, dtype=float))
    images = np.empty((len(zs), *g.shape), dtype=np.float32)
    for i, (_, img) in enumerate(iter_object_planes(views, calibration, zs, grid=g,
                                                    aperture=aperture,
                                                    min_weight=min_weight,
                                                    node_px=node_px)):
        images[i] = img
    return ObjectStack(images=images, z_mm=zs, grid=g)


#: Largest error, view px, of the read positions interpolated in Z (:func:`_z_interpolation`).
Z_TOL_PX = 1e-4
#: Degrees of the interpolating polynomial in Z that are tried, lowest first.
_Z_DEGREES = (3, 4, 6, 8, 12)
#: Depths between the interpolation nodes at which each degree is checked.
_Z_CHECKS = 3


def _z_interpolation(read_positions, zs: np.ndarray, order: int | None):
    """The read positions of the nodes as a polynomial in Z, or None where that does
    not pay or is not exact enough.

    The calibration maps a node and a view to the microlens plane smoothly in ``Z`` (a
    DLFC of order ``n`` is a polynomial of degree ``<= n`` in ``Z``): the positions at
    ``d + 1`` Chebyshev depths over the stack's range determine the interpolating
    polynomial of degree ``d``, evaluated per plane by the barycentric formula. A degree
    is taken when, at :data:`_Z_CHECKS` depths between the interpolation depths (where
    its error is largest), it is within a quarter of :data:`Z_TOL_PX` view pixels of the
    calibration for every node and view; otherwise the next of :data:`_Z_DEGREES`,
    starting from the model's polynomial ``order`` when it has one. None (every plane
    projected) when the stack has too few planes for it to pay, or a position is not
    finite.
    """
    n = len(zs)
    lo, hi = float(zs.min()), float(zs.max())
    if not hi > lo:
        return None
    degrees = [d for d in _Z_DEGREES if order is None or d >= min(int(order), _Z_DEGREES[-1])]
    for d in degrees:
        if d + 1 + _Z_CHECKS >= n:
            return None
        j = np.arange(d + 1)
        xj = np.cos(np.pi * j / d)  # Chebyshev points of the second kind, 1 .. -1
        wj = np.where(j % 2 == 0, 1.0, -1.0)
        wj[[0, -1]] *= 0.5
        samples = np.stack([read_positions(lo + (hi - lo) * (x + 1.0) / 2.0) for x in xj])
        if not np.isfinite(samples).all():
            return None

        def interp(z: float, xj=xj, wj=wj, samples=samples) -> np.ndarray:
            x = (2.0 * z - lo - hi) / (hi - lo)
            diff = x - xj
            hit = np.flatnonzero(diff == 0.0)
            if hit.size:
                return samples[hit[0]]
            lj = wj / diff
            return np.tensordot(lj / lj.sum(), samples, axes=1)

        mids = (xj[:-1] + xj[1:]) / 2.0
        picks = sorted({0, d // 2, d - 1})[:_Z_CHECKS]
        zc = [lo + (hi - lo) * (mids[i] + 1.0) / 2.0 for i in picks]
        # a quarter of the tolerance there: the error elsewhere stays below it
        if all(np.max(np.abs(interp(z) - read_positions(z))) <= Z_TOL_PX / 4 for z in zc):
            return interp
    return None
