"""Uncertainty toolkit: theory over a range, Monte-Carlo error propagation, aperture and
view-count studies, calibration residual analysis and the translation experiment
(Hall (2019) Chapters IV.B-D, VI and VII).

Modules (one step each): :mod:`~plenoptrack.uncertainty.theory` (Eqs. 10-13 over a range
of magnifications), :mod:`~plenoptrack.uncertainty.rig` (the model and views a study runs
on: a calibration file's or a camera's thin lens), :mod:`~plenoptrack.uncertainty.propagation`
(Monte-Carlo propagation of centroid noise, Chapter VII.G),
:mod:`~plenoptrack.uncertainty.apertures` (error against aperture radius and number of
views, Chapter VII.D), :mod:`~plenoptrack.uncertainty.residuals` (calibration residuals
by depth, view radius and field position, Figs. 67-72),
:mod:`~plenoptrack.uncertainty.translation` (the static-field translation experiment,
Chapters IV.D and VI.A),
:mod:`~plenoptrack.uncertainty.plots` (the figures), and
:mod:`~plenoptrack.uncertainty.params` (every default; light, read by the command line).
The names below are imported on first use.

References
----------
.. [1] E. M. Hall, Development and uncertainty characterization of 3D particle location
   from refocused and perspective shifted plenoptic images, PhD dissertation, Auburn
   University, 2019.
"""

from __future__ import annotations

from typing import TYPE_CHECKING

from plenoptrack._shared.lazy import lazy_exports

#: public name -> the module of this package that defines it
_HOME = {
    "APERTURE_SCALINGS": "params",
    "LEVELS_RANGE_PX": "params",
    "NOISE_MODELS": "params",
    "N_LEVELS": "params",
    "OBSERVATION_COLUMNS": "apertures",
    "PIXEL_UNITS": "params",
    "ApertureParams": "params",
    "Propagation": "propagation",
    "PropagationParams": "params",
    "ResidualAnalysis": "residuals",
    "StudyRig": "rig",
    "Translation": "translation",
    "TranslationParams": "params",
    "add_noise": "propagation",
    "aperture_study": "apertures",
    "binned_statistics": "translation",
    "fit_power_law": "propagation",
    "follow_particles": "translation",
    "log_levels": "params",
    "magnification_range": "theory",
    "normalise": "translation",
    "observation_residuals": "residuals",
    "plot_apertures": "plots",
    "plot_propagation": "plots",
    "plot_residuals": "plots",
    "plot_theory": "plots",
    "plot_translation": "plots",
    "propagate": "propagation",
    "residual_analysis": "residuals",
    "resolution_table": "theory",
    "rig_from_calibration": "rig",
    "save_figure": "plots",
    "simulated_observations": "apertures",
    "thin_lens_rig": "rig",
    "translation_analysis": "translation",
    "translation_errors": "translation",
    "triangulation_errors": "propagation",
    "views_study": "apertures",
}

__all__ = [
    "APERTURE_SCALINGS",
    "LEVELS_RANGE_PX",
    "NOISE_MODELS",
    "N_LEVELS",
    "OBSERVATION_COLUMNS",
    "PIXEL_UNITS",
    "ApertureParams",
    "Propagation",
    "PropagationParams",
    "ResidualAnalysis",
    "StudyRig",
    "Translation",
    "TranslationParams",
    "add_noise",
    "aperture_study",
    "binned_statistics",
    "fit_power_law",
    "follow_particles",
    "log_levels",
    "magnification_range",
    "normalise",
    "observation_residuals",
    "plot_apertures",
    "plot_propagation",
    "plot_residuals",
    "plot_theory",
    "plot_translation",
    "propagate",
    "residual_analysis",
    "resolution_table",
    "rig_from_calibration",
    "save_figure",
    "simulated_observations",
    "thin_lens_rig",
    "translation_analysis",
    "translation_errors",
    "triangulation_errors",
    "views_study",
]

if TYPE_CHECKING:
    from plenoptrack.uncertainty.apertures import (
        OBSERVATION_COLUMNS,
        aperture_study,
        simulated_observations,
        views_study,
    )
    from plenoptrack.uncertainty.params import (
        APERTURE_SCALINGS,
        LEVELS_RANGE_PX,
        N_LEVELS,
        NOISE_MODELS,
        PIXEL_UNITS,
        ApertureParams,
        PropagationParams,
        TranslationParams,
        log_levels,
    )
    from plenoptrack.uncertainty.plots import (
        plot_apertures,
        plot_propagation,
        plot_residuals,
        plot_theory,
        plot_translation,
        save_figure,
    )
    from plenoptrack.uncertainty.propagation import (
        Propagation,
        add_noise,
        fit_power_law,
        propagate,
        triangulation_errors,
    )
    from plenoptrack.uncertainty.residuals import (
        ResidualAnalysis,
        observation_residuals,
        residual_analysis,
    )
    from plenoptrack.uncertainty.rig import (
        StudyRig,
        rig_from_calibration,
        thin_lens_rig,
    )
    from plenoptrack.uncertainty.theory import (
        magnification_range,
        resolution_table,
    )
    from plenoptrack.uncertainty.translation import (
        Translation,
        binned_statistics,
        follow_particles,
        normalise,
        translation_analysis,
        translation_errors,
    )


__getattr__, __dir__ = lazy_exports(__name__, _HOME, __all__)
