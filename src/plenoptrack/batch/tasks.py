"""The worker side of a batch: the inputs loaded once per worker, and one chunk's task.

:class:`RigPlugin` is a Dask worker plugin: registered by the client for a run, it sits
on every worker of the cluster (and on workers that join later) and loads the run's
:class:`~plenoptrack.batch.rig.Rig` -- grid, calibration, optics, background decoded once
-- the first time a task of the run asks for it; it is removed at the end of the run,
freeing that memory. :func:`run_chunk` is the task: it locates every frame of its chunk
with one thread (numba and BLAS limited per task), writes the chunk's part
(:func:`plenoptrack.batch.parts.write_part`) and returns only the part's small record.

A frame that cannot be read or located is recorded with its error line and the chunk
goes on. A parameter error (the same for every frame) stops the chunk: it returns the
error (``fatal``) without writing a part, and the client ends the batch.
"""

from __future__ import annotations

import os
import resource
import threading
import time
from dataclasses import dataclass
from typing import Any

from distributed import WorkerPlugin, get_worker

from plenoptrack.batch.parts import PartMeta, write_part
from plenoptrack.batch.rig import BatchInputs, Rig, load_rig
from plenoptrack.errors import ParameterError

__all__ = ["ChunkSpec", "RigPlugin", "run_chunk"]


class RigPlugin(WorkerPlugin):
    """A batch's inputs on a worker, loaded on first use (once per worker and run).

    Parameters
    ----------
    name : str
        The plugin's name on the workers (one per run).
    inputs : BatchInputs
    """

    def __init__(self, name: str, inputs: BatchInputs):
        self.name = name
        self.inputs = inputs
        self._rig: Rig | None = None
        self._lock = threading.Lock()

    def __getstate__(self) -> dict[str, Any]:
        return {"name": self.name, "inputs": self.inputs}

    def __setstate__(self, state: dict[str, Any]) -> None:
        self.__init__(state["name"], state["inputs"])

    def setup(self, worker) -> None:  # noqa: ARG002 - the interface's
        from plenoptrack.runtime import retain_freed_memory

        retain_freed_memory()  # frames reuse the memory of the previous one

    def teardown(self, worker) -> None:  # noqa: ARG002
        self._rig = None

    def rig(self) -> tuple[Rig, float]:
        """The loaded inputs (loaded by the first caller), and the seconds this call
        spent loading them."""
        with self._lock:
            if self._rig is not None:
                return self._rig, 0.0
            t0 = time.perf_counter()
            self._rig = load_rig(self.inputs)
            return self._rig, time.perf_counter() - t0


@dataclass(frozen=True)
class ChunkSpec:
    """One task: a chunk of frames and where its part goes.

    Attributes
    ----------
    plugin : str
        Name of the run's :class:`RigPlugin`.
    index : int
        Chunk index (its part's name).
    frames : tuple of (int, str, str)
        ``(frame, file, absolute path)`` of each frame.
    outdir : str
    identity : str
        The manifest identity the part carries.
    threads : int
        numba and BLAS threads of the task.
    """

    plugin: str
    index: int
    frames: tuple[tuple[int, str, str], ...]
    outdir: str
    identity: str
    threads: int = 1


def _error_line(exc: BaseException, path: str | None = None) -> str:
    """One line saying what went wrong (without ``path``, which the table names)."""
    from plenoptrack.errors import PlenoptrackError

    if isinstance(exc, PlenoptrackError) and exc.path is not None and path is not None \
            and os.path.abspath(exc.path) == os.path.abspath(path):
        text = exc.reason.strip().splitlines()
    else:
        text = str(exc).strip().splitlines()
    msg = text[0] if text else ""
    if isinstance(exc, PlenoptrackError):
        return msg
    return f"{type(exc).__name__}: {msg}" if msg else type(exc).__name__


def _peak_rss_mb() -> float:
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0  # Linux: KiB


def _limit_threads(n: int):
    """numba threads of this thread and BLAS / OpenMP pools limited to ``n``."""
    import numba
    from threadpoolctl import threadpool_limits

    numba.set_num_threads(max(1, min(n, numba.config.NUMBA_NUM_THREADS)))
    return threadpool_limits(limits=n)


def locate_chunk(rig: Rig, spec: ChunkSpec, worker: str = ""
                 ) -> tuple[Any, PartMeta, dict[str, Any] | None]:
    """Locate the frames of a chunk: its table, its record, and a fatal error or None."""
    import pandas as pd

    from plenoptrack.io import read_image

    tables, stats, failures = [], [], []
    for frame, file, path in spec.frames:
        t0, c0 = time.perf_counter(), time.process_time()
        try:
            img = read_image(path, keep_counts=True)
            t1 = time.perf_counter()
            particles, info = rig.locate(img, path)
        except ParameterError as exc:
            return None, PartMeta(spec.index, [], 0), {
                "parameter": exc.parameter, "detail": exc.detail, "path": exc.path,
                "frame": frame}
        except Exception as exc:  # a corrupt frame never stops the batch
            failures.append({"frame": int(frame), "file": file, "error": _error_line(exc, path)})
            continue
        t2 = time.perf_counter()
        table = particles.copy()
        table.attrs = {}
        table.insert(0, "file", file)
        table.insert(0, "frame", int(frame))
        tables.append(table)
        stats.append({"frame": int(frame), "file": file, "n_particles": info["n_particles"],
                      "n_images": info["n_images"], "t_read_s": round(t1 - t0, 4),
                      "t_views_s": round(info["t_views_s"], 4),
                      "t_locate_s": round(info["t_locate_s"], 4),
                      "t_s": round(t2 - t0, 4),
                      "cpu_s": round(time.process_time() - c0, 4), "worker": worker,
                      "warning": info["warning"]})
    if tables:
        table = pd.concat(tables, ignore_index=True)
    else:
        table = rig.empty_table()
        table.insert(0, "file", pd.Series([], dtype=str))
        table.insert(0, "frame", pd.Series([], dtype="int64"))
    meta = PartMeta(index=spec.index, frames=[int(f[0]) for f in spec.frames], rows=0,
                    stats=stats, failures=failures, identity=spec.identity, worker=worker)
    return table, meta, None


def run_chunk(spec: ChunkSpec) -> dict[str, Any]:
    """The task of one chunk: locate its frames, write its part, return its record.

    Returns
    -------
    dict
        :class:`~plenoptrack.batch.parts.PartMeta` fields, and ``fatal`` (None, or the
        parameter error that stopped the chunk: ``parameter``, ``detail``, ``path``).
    """
    t0 = time.perf_counter()
    w = get_worker()
    plugin = w.plugins[spec.plugin]
    with _limit_threads(spec.threads):
        try:
            rig, t_load = plugin.rig()
        except ParameterError as exc:
            return {"index": spec.index, "fatal": {"parameter": exc.parameter,
                                                   "detail": exc.detail, "path": exc.path}}
        except Exception as exc:  # the worker cannot load the inputs (paths, memory)
            return {"index": spec.index, "fatal": {
                "parameter": None, "path": None,
                "detail": f"worker {w.address} on {os.uname().nodename} cannot load the "
                          f"inputs: {_error_line(exc)}"}}
        table, meta, fatal = locate_chunk(rig, spec, w.address)
    if fatal is not None:
        return {"index": spec.index, "fatal": fatal}
    meta.seconds = round(time.perf_counter() - t0, 4)
    meta.t_load_s = round(t_load, 4)
    meta.peak_rss_mb = round(_peak_rss_mb(), 1)
    write_part(spec.outdir, table, meta)
    return {**meta.__dict__, "fatal": None}
