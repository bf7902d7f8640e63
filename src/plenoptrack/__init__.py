"""plenoptrack: calibrated 3D particle measurements from a single unfocused plenoptic camera.

The package is organised by pipeline stage:

``camera``      rig description (TOML), thin-lens optics, resolution theory
``io``          image reading/validation, atomic writes, tables
``mla``         microlens grid: data structure and calibration from a white image
``lightfield``  decoding raw frames, perspective views, refocusing, focal stacks
``simulate``    physically based renderer of an unfocused plenoptic camera
``cli``         the ``plenoptrack`` command-line interface

See ``docs/conventions.md`` for units and coordinate frames.
"""

from plenoptrack import _moved
from plenoptrack.errors import PlenoptrackError

_moved.install()  # old module paths of this release (``plenoptrack._moved.MOVED``)

__version__ = "0.1.0"

__all__ = ["PlenoptrackError", "__version__"]
