"""3D particle location from perspective views (Hall (2019) Chapter V).

* :mod:`plenoptrack.locate.params` -- :class:`LocateParams`, every parameter of the stage
  with its default and its checks;
* :mod:`plenoptrack.locate.pipeline` -- the ``processImage`` of Hall (2019):
  :func:`locate` (raw frame -> particles table), :func:`locate_views`, :class:`LocateResult`,
  :class:`LocateInfo`;
* :mod:`plenoptrack.locate.cluster` -- shifted-plane k-means clustering of particle
  images into particles (Hall (2019) Table 13);
* :mod:`plenoptrack.locate.pool` -- which image belongs to which particle while a frame
  is located;
* :mod:`plenoptrack.locate.triangulate` -- triangulation, confidence and adding missing
  images (Hall (2019) Tables 14-15);
* :mod:`plenoptrack.locate.filters` -- the rejection rules;
* :mod:`plenoptrack.locate.deblend` -- merged particle images as unions of discs;
* :mod:`plenoptrack.locate.shape` -- in-plane size and shape from calibrated refocused
  patches (Hall (2019) Table 15).

The names below are imported on first use, so that reading the parameters
(``from plenoptrack.locate.params import LocateParams``, as the command line does at
start-up) loads no numerical library.
"""

from __future__ import annotations

from typing import TYPE_CHECKING

from plenoptrack._shared.lazy import lazy_exports

#: public name -> the module of this package that defines it
_HOME = {
    "PARTICLE_COLUMNS": "pipeline",
    "ClusterResult": "cluster",
    "LocateInfo": "pipeline",
    "LocateParams": "params",
    "LocateResult": "pipeline",
    "cluster_particle_images": "cluster",
    "confidence": "triangulate",
    "frame_views": "pipeline",
    "locate": "pipeline",
    "locate_views": "pipeline",
    "measure_shapes": "shape",
    "project_to_plane": "cluster",
    "size_thresholds": "cluster",
}

__all__ = ["PARTICLE_COLUMNS", "ClusterResult", "LocateInfo", "LocateParams", "LocateResult",
           "cluster_particle_images", "confidence", "frame_views", "locate", "locate_views",
           "measure_shapes", "project_to_plane", "size_thresholds"]

if TYPE_CHECKING:
    from plenoptrack.locate.cluster import (
        ClusterResult,
        cluster_particle_images,
        project_to_plane,
        size_thresholds,
    )
    from plenoptrack.locate.params import LocateParams
    from plenoptrack.locate.pipeline import (
        PARTICLE_COLUMNS,
        LocateInfo,
        LocateResult,
        frame_views,
        locate,
        locate_views,
    )
    from plenoptrack.locate.shape import measure_shapes
    from plenoptrack.locate.triangulate import confidence


__getattr__, __dir__ = lazy_exports(__name__, _HOME, __all__)
