"""3D particle location from perspective views (seed Chapter V).

* :mod:`plenoptrack.locate.cluster` -- shifted-plane k-means clustering of particle
  images into particles (seed Table 13).
"""

from plenoptrack.locate.cluster import (
    ClusterResult,
    cluster_particle_images,
    project_to_plane,
    size_thresholds,
)

__all__ = ["ClusterResult", "cluster_particle_images", "project_to_plane", "size_thresholds"]
