"""Defaults and method lists used by more than one module, defined once.

This module imports nothing, so that the command-line verbs can use these values in their
option declarations without loading numpy or numba (``plenoptrack --help`` stays fast).
"""

#: Aperture diameter of the views in sensor pixels (Hall (2019) Table 10 ``samples1D``):
#: views with ``du^2 + dv^2 < (samples1d / 2)^2``; 11 gives the 97 views of Hall (2019).
DEFAULT_SAMPLES1D = 11

#: Volumetric calibration methods (``calibrate fit --method``), the default first.
CALIBRATION_METHODS = ("dlfc", "vdw", "thinlens")

#: Particle-image centroids (``locate --centroid``), the default first: the weighted
#: centroid, and the binarised region centroid of Hall (2019).
CENTROID_METHODS = ("weighted", "binary")

#: In-plane area estimators (``locate --size-method``), the default first: the integrated
#: contrast, and the Otsu area of Hall (2019).
SIZE_METHODS = ("contrast", "otsu")

#: Particle-location methods (``locate --method``), the default first: perspective shifts
#: (Hall (2019) Chapter V) and depth from focus (Chapter IV).
LOCATE_METHODS = ("perspective", "focus")

#: Focal stacks of depth from focus (``locate --method focus --stack``), the default
#: first: planes of the target frame refocused through the calibration, and thin-lens
#: (alpha) planes dewarped afterwards through a VDW or thin-lens calibration, as Hall
#: (2019) Chapter IV did.
FOCUS_STACKS = ("calibrated", "thinlens")

#: Particle polarity (``locate --particles``), the default first: detected from the
#: skewness of the flattened views, dark particles on a bright background (backlit
#: shadows), bright particles on a dark background.
PARTICLE_POLARITIES = ("auto", "dark", "bright")

#: Normal-consistent scale of the median absolute deviation: ``sigma = MAD_TO_SIGMA *
#: median |x - median x|`` for normally distributed ``x`` (1 / Phi^-1(3/4)).
MAD_TO_SIGMA = 1.4826
