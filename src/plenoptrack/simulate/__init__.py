"""Physically based simulator of an unfocused plenoptic camera (backward ray tracing).

Usage::

    from plenoptrack.simulate import small_camera, render, White, PointSource, DotCard
    cam = small_camera(width_px=400, height_px=300)          # Hall (2019) optics, small sensor
    centres = micro_image_centres(cam)                      # i, j, x_px, y_px, inside, s_mm, t_mm
    white = render(cam, White(), noise=False)                # flat field, counts [row, col]
    white.image, white.truth["micro_images"], white.meta["white_level_counts"]
    pt = render(cam, PointSource(0.1, -0.05, 2.0), noise=False)   # x, y, z mm (target frame)
    card = render(cam, DotCard(z_mm=0, spacing_mm=0.6, dot_diameter_mm=0.3), tilt_deg=(0, 10))
    card.truth["dots"]                         # i, j, x_mm, y_mm, z_mm (+ camera frame)
    spheres = random_spheres(40, ((-3, 3), (-2, 2), (-10, 10)), (0.5, 1.0), seed=1)
    frame = render(cam, SphereField(spheres))                # backlit: dark spheres on white

Image counts: a white (radiance 1) unvignetted pixel reads ``exposure`` (default 0.7) of the
full scale ``2**bit_depth - 1``; ``noise=True`` adds Poisson photon noise on electrons
(``camera.sensor.full_well_e``), read noise and quantisation. Frames and light-field
conventions: ``docs/conventions.md`` and :mod:`plenoptrack.simulate.geometry`. Running the
pipeline on simulated images and scoring it against the truth is
:mod:`plenoptrack.evaluate`'s work; the simulator itself runs no pipeline stage.
"""

from plenoptrack.simulate.geometry import Pose, Rig, ideal_grid, micro_image_centres
from plenoptrack.simulate.motion import (
    MOTIONS,
    TRUTH_COLUMNS,
    Rotation,
    Splash,
    Translation,
    gravity_vector,
    in_view,
    sequence_truth,
)
from plenoptrack.simulate.presets import seed_camera, small_camera
from plenoptrack.simulate.render import SimResult, render, render_radiance
from plenoptrack.simulate.scenes import (
    DotCard,
    DotSurface,
    PointSource,
    SphereField,
    White,
    random_spheres,
)
from plenoptrack.simulate.traverse import TRAVERSE_COLUMNS, traverse_truth

__all__ = [
    "MOTIONS",
    "TRAVERSE_COLUMNS",
    "TRUTH_COLUMNS",
    "DotCard",
    "DotSurface",
    "PointSource",
    "Pose",
    "Rig",
    "Rotation",
    "SimResult",
    "SphereField",
    "Splash",
    "Translation",
    "White",
    "gravity_vector",
    "ideal_grid",
    "in_view",
    "micro_image_centres",
    "random_spheres",
    "render",
    "render_radiance",
    "seed_camera",
    "sequence_truth",
    "small_camera",
    "traverse_truth",
]
