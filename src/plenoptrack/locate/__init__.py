"""3D particle location from perspective views (Hall (2019) Chapter V).

* :mod:`plenoptrack.locate.perspective` -- the ``processImage`` of Hall (2019): :func:`locate`
  (raw frame -> particles table) and :func:`locate_views`.
* :mod:`plenoptrack.locate.cluster` -- shifted-plane k-means clustering of particle
  images into particles (Hall (2019) Table 13).
* :mod:`plenoptrack.locate.shape` -- in-plane size and shape from calibrated refocused
  patches (Hall (2019) Table 15).
"""

from plenoptrack.locate.cluster import (
    ClusterResult,
    cluster_particle_images,
    project_to_plane,
    size_thresholds,
)
from plenoptrack.locate.perspective import (
    PARTICLE_COLUMNS,
    LocateParams,
    LocateResult,
    locate,
    locate_views,
)
from plenoptrack.locate.shape import measure_shapes

__all__ = ["PARTICLE_COLUMNS", "ClusterResult", "LocateParams", "LocateResult",
           "cluster_particle_images", "locate", "locate_views", "measure_shapes",
           "project_to_plane", "size_thresholds"]
