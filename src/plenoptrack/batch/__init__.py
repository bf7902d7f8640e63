"""Batch processing: many frames located on Dask, resumable, nothing lost or duplicated.

* :mod:`plenoptrack.batch.frames` -- the frame list (a CSV with a ``file`` column, a
  folder, a glob) with the ``frame`` index every output row carries;
* :mod:`plenoptrack.batch.manifest` -- ``manifest.json``: inputs with sizes and
  SHA-256, the parameters, package versions; a run with other inputs or parameters into
  the same folder is refused;
* :mod:`plenoptrack.batch.rig` -- the inputs loaded once (grid, calibration, optics,
  background decoded once) and one frame located as ``plenoptrack locate`` does;
* :mod:`plenoptrack.batch.parts` -- one Parquet part per chunk of frames, written
  atomically, verified on resume; ``failures.csv`` and ``frame_stats.csv``;
* :mod:`plenoptrack.batch.tasks` -- the worker side: the inputs as a worker plugin, the
  task of one chunk;
* :mod:`plenoptrack.batch.run` -- :func:`batch`, the orchestration on a Dask cluster;
* :mod:`plenoptrack.batch.read` -- the results read back as one table.

See ``docs/batch.md``.
"""

from plenoptrack.batch.frames import frame_list
from plenoptrack.batch.manifest import ManifestMismatch
from plenoptrack.batch.read import read_failures, read_frame_stats, read_manifest, read_particles
from plenoptrack.batch.rig import BatchInputs, Rig, load_rig
from plenoptrack.batch.run import BatchProgress, batch, default_chunk, default_workers

__all__ = ["BatchInputs", "BatchProgress", "ManifestMismatch", "Rig", "batch",
           "default_chunk", "default_workers", "frame_list", "load_rig", "read_failures",
           "read_frame_stats", "read_manifest", "read_particles"]
