"""Light-field decoding, perspective views, refocusing and focal stacks.

* :func:`decode`: raw frame + :class:`~plenoptrack.mla.MicrolensGrid` (+ white, dark)
  -> :class:`LightField`, native samples ``(n_views, n_lenses)`` at the micro-image
  centres plus each view's pixel offset ``(du_px, dv_px)``.
* :func:`perspective_views`: native samples -> :class:`Views`, images
  ``(n_views, n_rows, n_cols)`` on a square sensor-aligned ``(s, t)`` grid.
* :func:`refocus`, :func:`focal_stack`: shift-and-add refocusing (seed Eq. 3) with a
  pluggable :class:`RaySampler` (thin lens now: :class:`ThinLensSampler`).

Coordinates follow ``docs/conventions.md``: ``(u, v)`` on the main-lens aperture plane,
``(s, t)`` on the microlens plane, mm, axes parallel to the sensor columns / rows.
"""

from plenoptrack.lightfield.decode import (
    DEFAULT_SAMPLES1D,
    LightField,
    decode,
    sample_image,
    view_offsets,
)
from plenoptrack.lightfield.refocus import (
    FocalStack,
    RaySampler,
    ThinLensSampler,
    aperture_weights,
    focal_stack,
    refocus,
)
from plenoptrack.lightfield.views import Resampler, Views, default_step_px, perspective_views

__all__ = [
    "DEFAULT_SAMPLES1D",
    "FocalStack",
    "LightField",
    "RaySampler",
    "Resampler",
    "ThinLensSampler",
    "Views",
    "aperture_weights",
    "decode",
    "decode_views",
    "default_step_px",
    "focal_stack",
    "perspective_views",
    "refocus",
    "sample_image",
    "view_offsets",
]


def decode_views(raw, grid, *, step_px=None, resampler=None, **decode_kw) -> Views:
    """:func:`decode` then :func:`perspective_views` (keyword arguments of both)."""
    return perspective_views(decode(raw, grid, **decode_kw), step_px=step_px,
                             resampler=resampler)
