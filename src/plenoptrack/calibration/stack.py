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
planes is never held unless asked (:func:`object_focal_stack`).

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

__all__ = ["DEFAULT_NODE_PX", "ObjectGrid", "ObjectStack", "iter_object_planes",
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
    for z in zs:
        p_all[:, 2] = z
        st = model.project(p_all, uv_all).reshape(n_v, *xn.shape, 2)
        node_col = np.ascontiguousarray((st[..., 0] - s0) / step)
        node_row = np.ascontiguousarray((st[..., 1] - t0) / step)
        out = np.empty(g.shape, dtype=np.float32)
        kernels.object_plane_kernel(imgs, w, node_col, node_row, float(npx), frac * total,
                                    out)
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
