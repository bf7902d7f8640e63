"""Light-field decoding, perspective views, refocusing and focal stacks.

* :func:`decode`: raw frame + :class:`~plenoptrack.mla.MicrolensGrid` (+ white, dark)
  -> :class:`LightField`, native samples ``(n_views, n_lenses)`` at the micro-image
  centres plus each view's pixel offset ``(du_px, dv_px)``.
* :func:`perspective_views`: native samples -> :class:`Views`, images
  ``(n_views, n_rows, n_cols)`` on a square sensor-aligned ``(s, t)`` grid.
* :func:`refocus`, :func:`focal_stack`: shift-and-add refocusing (Hall (2019) Eq. 3)
  by ``alpha``, ``z_mm``, a pixel-unit ``shift_px`` (no optics needed,
  :class:`PixelShiftSampler`) or a pluggable :class:`RaySampler` (thin lens:
  :class:`ThinLensSampler`; a calibration's), optionally ``supersample`` times finer than
  the views; :func:`refocus_plane` says what a plane is in every unit.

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
    PixelShiftSampler,
    RaySampler,
    RefocusPlane,
    ThinLensSampler,
    alpha_from_shift,
    aperture_weights,
    focal_stack,
    refocus,
    refocus_plane,
    shift_from_alpha,
    shift_k,
)
from plenoptrack.lightfield.views import (
    Resampler,
    Views,
    default_step_px,
    perspective_views,
    supersampled_shape,
)

__all__ = [
    "DEFAULT_SAMPLES1D",
    "FocalStack",
    "LightField",
    "PixelShiftSampler",
    "RaySampler",
    "RefocusPlane",
    "Resampler",
    "ThinLensSampler",
    "Views",
    "alpha_from_shift",
    "aperture_weights",
    "decode",
    "decode_views",
    "default_step_px",
    "focal_stack",
    "perspective_views",
    "refocus",
    "refocus_plane",
    "sample_image",
    "shift_from_alpha",
    "shift_k",
    "supersampled_shape",
    "view_offsets",
]


def decode_views(raw, grid, *, step_px=None, resampler=None, **decode_kw) -> Views:
    """:func:`decode` then :func:`perspective_views` (keyword arguments of both)."""
    return perspective_views(decode(raw, grid, **decode_kw), step_px=step_px,
                             resampler=resampler)
