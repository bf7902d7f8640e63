"""Applications of tracked particle fields (Hall (2019) Chapter VIII).

* :mod:`plenoptrack.analyse.splash` -- drop impact (Chapter VIII.A): Weber number
  (Eq. 26), non-dimensional time (Eq. 27), the impacting drop's diameter and velocity,
  the secondary-droplet diameter histogram (Fig. 91), displacement components against
  the distance from the impact centre with linear fits and the model errors
  ``sigma_x, sigma_z`` (Table 8, Fig. 92), and the radial velocity law ``u_r = a r + b``:
  :func:`analyse_splash`, :func:`write_splash`;
* :mod:`plenoptrack.analyse.fragments` -- fragment-field views (Chapter VIII.B, Fig. 95):
  the centre perspective view overlaid with the fragments' outlines coloured by depth,
  and top, side and isometric scatter plots sized by area: :func:`fragment_outlines`,
  :func:`plot_fragments`.

The names below are imported on first use: reading :data:`FLUIDS` (as the command line
does at start-up) loads no numerical library.

References
----------
.. [1] E. M. Hall, Development and uncertainty characterization of 3D particle location
   from refocused and perspective shifted plenoptic images, PhD dissertation, Auburn
   University, 2019.
"""

from __future__ import annotations

from typing import TYPE_CHECKING

from plenoptrack._shared.lazy import lazy_exports

#: Fluid presets: name -> (density kg/m^3, surface tension N/m). Water: the density
#: Hall (2019) assumes (1000 kg/m^3) and the surface tension of water at 20 degC. The
#: first entry is the default.
FLUIDS: dict[str, tuple[float, float]] = {"water": (1000.0, 0.0728)}

#: public name -> the module of this package that defines it
_HOME = {
    "Drop": "splash",
    "SplashResult": "splash",
    "analyse_splash": "splash",
    "component_fits": "splash",
    "diameter_histogram": "splash",
    "displacement_pairs": "splash",
    "drop_from_track": "splash",
    "nondimensional_time": "splash",
    "plot_splash": "splash",
    "radial_law": "splash",
    "weber_number": "splash",
    "write_splash": "splash",
    "OUTLINE_COLUMNS": "fragments",
    "fragment_outlines": "fragments",
    "plot_fragments": "fragments",
}

__all__ = ["FLUIDS", "OUTLINE_COLUMNS", "Drop", "SplashResult", "analyse_splash", "component_fits",
           "diameter_histogram", "displacement_pairs", "drop_from_track",
           "fragment_outlines", "nondimensional_time", "plot_fragments", "plot_splash",
           "radial_law", "weber_number", "write_splash"]

if TYPE_CHECKING:
    from plenoptrack.analyse.fragments import OUTLINE_COLUMNS, fragment_outlines, plot_fragments
    from plenoptrack.analyse.splash import (
        Drop,
        SplashResult,
        analyse_splash,
        component_fits,
        diameter_histogram,
        displacement_pairs,
        drop_from_track,
        nondimensional_time,
        plot_splash,
        radial_law,
        weber_number,
        write_splash,
    )


__getattr__, __dir__ = lazy_exports(__name__, _HOME, __all__)
