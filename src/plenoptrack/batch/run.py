"""Batch location on Dask distributed: resumable, nothing lost, nothing duplicated.

:func:`batch` locates every frame of a frame list (:mod:`plenoptrack.batch.frames`) on a
Dask cluster -- a ``LocalCluster`` of ``workers`` single-threaded processes by default,
or an existing cluster (``scheduler``) -- and writes the particles of each chunk of
frames as one Parquet part (:mod:`plenoptrack.batch.parts`), the run manifest
(:mod:`plenoptrack.batch.manifest`), ``failures.csv`` and ``frame_stats.csv``.

How a run goes:

1. the frame list, the parameters and the inputs are checked in the client (a bad file
   or value fails at once, before any cluster starts); the output folder's manifest, if
   it has one, must have the same identity (inputs, frames, method, parameters):
   otherwise the run is refused;
2. the parts already in the folder are verified (:func:`~plenoptrack.batch.parts.
   scan_parts`); damaged ones and temporaries of a killed run are removed;
3. the run's inputs are registered on the workers as a plugin
   (:class:`~plenoptrack.batch.tasks.RigPlugin`: loaded and decoded once per worker);
4. one task per chunk not yet done is submitted; each returns only its part's small
   record, which drives the progress report;
5. the per-frame and failure tables are written from the records, and the run is entered
   in the manifest.

Chunks are a fixed grid over the frame list (:func:`chunk_grid`) whose size is chosen
once per folder (:func:`default_chunk`, or ``chunk``) and kept in the manifest: a
resumed run -- after a kill of the client or of a worker at any moment -- redoes exactly
the chunks without a verified part, under the same names, so its tables equal those of
an uninterrupted run.
"""

from __future__ import annotations

import logging
import math
import os
import time
import uuid
from collections.abc import Callable, Sequence
from contextlib import ExitStack, contextmanager
from dataclasses import dataclass, field
from datetime import UTC, datetime
from pathlib import Path
from typing import Any

from plenoptrack.batch.frames import frame_list, frames_digest
from plenoptrack.batch.manifest import (
    MANIFEST,
    ManifestMismatch,
    build_manifest,
    open_manifest,
    package_versions,
    record_run,
)
from plenoptrack.batch.parts import (
    FAILURES,
    FRAME_STATS,
    PARTS,
    PartMeta,
    failures_table,
    remove_temporaries,
    scan_parts,
    stats_table,
)
from plenoptrack.batch.rig import BatchInputs, absolute, load_rig
from plenoptrack.errors import ParameterError, PlenoptrackError

__all__ = ["MAX_DEFAULT_CHUNK", "TASKS_PER_WORKER", "BatchProgress", "batch", "chunk_grid",
           "default_chunk", "default_workers"]

#: The default chunk gives each worker about this many tasks ...
TASKS_PER_WORKER = 4
#: ... of at most this many frames (a killed task loses at most this much work).
MAX_DEFAULT_CHUNK = 16
_LOCK = ".lock"


@dataclass
class BatchProgress:
    """What a run reports to its ``progress`` callback (after start, every part, end).

    Attributes
    ----------
    event : str
        ``"start"``, ``"part"`` or ``"end"``.
    total : int
        Frames of the list.
    todo : int
        Frames this run submits.
    done : int
        Frames this run has processed so far (located or failed).
    already : int
        Frames of verified parts found at the start (not redone).
    failed : int
        Frames that failed, this run.
    particles : int
        Particles found, this run.
    elapsed_s : float
        Seconds since the tasks were submitted.
    part : PartMeta or None
        The part just written (``"part"``).
    redone : list of (str, str)
        Parts found damaged and redone: (file, reason) (``"start"``).
    workers : int
    chunk : int
    """

    event: str
    total: int
    todo: int
    done: int = 0
    already: int = 0
    failed: int = 0
    particles: int = 0
    elapsed_s: float = 0.0
    part: PartMeta | None = None
    redone: list[tuple[str, str]] = field(default_factory=list)
    workers: int = 0
    chunk: int = 0

    @property
    def rate(self) -> float:
        """Frames per second of this run so far (NaN before the first part)."""
        return self.done / self.elapsed_s if self.done and self.elapsed_s > 0 else math.nan

    @property
    def eta_s(self) -> float:
        """Seconds left at the current rate (NaN before the first part)."""
        r = self.rate
        return (self.todo - self.done) / r if r == r and r > 0 else math.nan


def default_workers() -> int:
    """Worker processes of the local cluster: the CPUs this process may use."""
    try:
        return max(1, len(os.sched_getaffinity(0)))
    except AttributeError:  # pragma: no cover - not Linux
        return max(1, os.cpu_count() or 1)


def default_chunk(n_frames: int, n_workers: int) -> int:
    """Frames per task: about :data:`TASKS_PER_WORKER` tasks per worker, at most
    :data:`MAX_DEFAULT_CHUNK` frames each, at least 1.

    Examples
    --------
    >>> default_chunk(30000, 12), default_chunk(100, 4), default_chunk(5, 2)
    (16, 7, 1)
    """
    per = math.ceil(n_frames / (TASKS_PER_WORKER * max(1, n_workers)))
    return int(min(MAX_DEFAULT_CHUNK, max(1, per)))


def chunk_grid(frames, chunk: int) -> dict[int, list[tuple[int, str, str]]]:
    """Chunk index -> its ``(frame, file, path)`` rows: positions ``k * chunk ..
    (k + 1) * chunk - 1`` of the frame list."""
    rows = list(zip(frames["frame"].tolist(), frames["file"].tolist(),
                    frames["path"].tolist(), strict=True))
    return {k: rows[i:i + chunk] for k, i in enumerate(range(0, len(rows), chunk))}


def _source_of(frames: str | os.PathLike | Sequence) -> dict[str, str]:
    if isinstance(frames, str | os.PathLike):
        frames = [frames]
    items = [str(f) for f in frames]
    if len(items) > 1:
        return {"kind": "files", "source": f"{items[0]} ... ({len(items)} paths)"}
    p = Path(items[0])
    kind = ("csv" if p.is_file() and p.suffix.lower() == ".csv" else "folder" if p.is_dir()
            else "file" if p.is_file() else "glob")
    return {"kind": kind, "source": str(p.resolve()) if kind != "glob" else items[0]}


def _prepare_outdir(outdir: Path) -> None:
    parent = outdir.parent if str(outdir.parent) else Path(".")
    if not parent.is_dir():
        raise PlenoptrackError("output folder's parent does not exist", parent)
    if outdir.exists() and not outdir.is_dir():
        raise PlenoptrackError("output path exists and is not a folder", outdir)
    if outdir.is_dir() and not (outdir / MANIFEST).exists():
        stray = [p.name for p in outdir.iterdir() if p.name != _LOCK
                 and not (p.name == PARTS and p.is_dir() and not any(p.iterdir()))]
        if stray:
            raise PlenoptrackError(f"the folder is not empty and holds no batch manifest "
                                   f"({stray[0]}, ...): give a new or empty folder", outdir)
    outdir.mkdir(exist_ok=True)


@contextmanager
def _locked(outdir: Path):
    """Hold an exclusive lock on the folder (one client writes into it at a time)."""
    try:
        import fcntl
    except ImportError:  # pragma: no cover - not POSIX
        yield
        return
    fh = open(outdir / _LOCK, "a+")
    try:
        try:
            fcntl.flock(fh, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except OSError:
            raise PlenoptrackError("another batch is writing into this folder", outdir
                                   ) from None
        yield
    finally:
        fh.close()


@contextmanager
def _client(scheduler: str | None, workers: int, threads: int):
    """A distributed client: of an existing cluster, or of a new LocalCluster."""
    from distributed import Client, LocalCluster

    if scheduler is not None:
        try:
            if scheduler.endswith(".json") and Path(scheduler).is_file():
                client = Client(scheduler_file=scheduler, timeout="30s")
            else:
                client = Client(scheduler, timeout="30s")
        except OSError as exc:
            raise PlenoptrackError(f"cannot connect to the scheduler: {exc}", scheduler
                                   ) from None
        try:
            yield client
        finally:
            client.close()
        return
    t = str(threads)
    env = {"NUMBA_NUM_THREADS": t, "OMP_NUM_THREADS": t, "OPENBLAS_NUM_THREADS": t,
           "MKL_NUM_THREADS": t}
    # no dashboard; its HTTP server (health, metrics) on a free port
    cluster = LocalCluster(n_workers=workers, threads_per_worker=1, processes=True,
                           dashboard_address=None, scheduler_kwargs={"dashboard_address": ":0"},
                           silence_logs=logging.ERROR, env=env)
    client = Client(cluster)
    try:
        yield client
    finally:
        client.close()
        cluster.close()


def _n_workers(client, timeout_s: float = 30.0) -> int:
    t0 = time.monotonic()
    while True:
        n = len(client.scheduler_info().get("workers", {}))
        if n or time.monotonic() - t0 > timeout_s:
            if not n:
                raise PlenoptrackError("the cluster has no workers")
            return n
        time.sleep(0.2)


def batch(frames: str | os.PathLike | Sequence[str | os.PathLike],
          mla: str | os.PathLike, calibration: str | os.PathLike,
          outdir: str | os.PathLike, *, method: str = "perspective", params=None,
          camera: str | os.PathLike | None = None,
          background: str | os.PathLike | None = None,
          dark: str | os.PathLike | None = None, workers: int | None = None,
          scheduler: str | None = None, chunk: int | None = None, threads: int = 1,
          retry_failed: bool = False,
          progress: Callable[[BatchProgress], None] | None = None) -> Path:
    """Locate particles in every frame of a list on Dask; resumable.

    Parameters
    ----------
    frames : path, glob or sequence of them
        CSV list, folder, glob or files (:func:`plenoptrack.batch.frames.frame_list`).
    mla, calibration : path
        Microlens grid and calibration files.
    outdir : path
        Output folder (created; its parent must exist). A folder with a manifest is
        resumed when the inputs and parameters match, refused otherwise.
    method : {"perspective", "focus"}
    params : LocateParams or FocusParams, optional
        The method's parameters (default: its defaults).
    camera, background, dark : path, optional
        As ``plenoptrack locate`` (``--camera``, ``--background``, ``--dark``).
    workers : int, optional
        Worker processes of the local cluster (default :func:`default_workers`); ignored
        with ``scheduler``.
    scheduler : str, optional
        Address (``tcp://host:8786``) or scheduler file (``.json``) of a running cluster;
        its workers must see every input, frame and the output folder at the same paths.
    chunk : int, optional
        Frames per task and part (default :func:`default_chunk`; a folder keeps the
        chunk size of its first run).
    threads : int
        numba and BLAS threads per task (default 1: one frame per core).
    retry_failed : bool
        Redo the chunks whose frames failed in an earlier run.
    progress : callable, optional
        Called with a :class:`BatchProgress` at the start, after every part, at the end.

    Returns
    -------
    Path
        ``outdir``: ``particles/part-*.parquet``, ``manifest.json``, ``frame_stats.csv``,
        ``failures.csv``; read it with :func:`plenoptrack.batch.read_particles`.

    Raises
    ------
    PlenoptrackError
        Bad input, a folder holding another batch (:class:`~plenoptrack.batch.manifest.
        ManifestMismatch`), a parameter the data cannot satisfy
        (:class:`~plenoptrack.errors.ParameterError`), no cluster.

    Examples
    --------
    >>> from plenoptrack.batch import batch, read_particles  # doctest: +SKIP
    >>> out = batch("frames/*.tif", "mla.json", "cal.json", "run1", workers=4)
    >>> read_particles(out).groupby("frame").size()
    """
    outdir = Path(outdir)
    table = frame_list(frames)
    inputs = BatchInputs(mla=absolute(mla), calibration=absolute(calibration),
                         method=method, params=params, camera=absolute(camera),
                         background=absolute(background), dark=absolute(dark))
    for name, v in (("chunk", chunk), ("workers", workers), ("threads", threads)):
        if v is not None and not (isinstance(v, int) and v >= 1):
            raise ParameterError(name, f"must be an integer >= 1, got {v!r}")
    given = inputs.method_params()
    rig = load_rig(inputs, decode_background=False)  # every input checked here, once
    optics = ({k: getattr(rig.params, k) for k in ("focal_length_mm", "f_number",
                                                   "magnification")}
              if method != "focus" else None)
    del rig
    _prepare_outdir(outdir)
    with _locked(outdir):
        new = build_manifest(frames_source=_source_of(frames), n_frames=len(table),
                             frames_sha256=frames_digest(table), files=inputs.files(),
                             method=method, params=given, optics=optics, chunk=chunk or 1)
        try:
            manifest = open_manifest(outdir, new, chunk_given=chunk is not None)
        except ManifestMismatch:
            if any((outdir / PARTS).glob("part-*.parquet")):
                raise
            manifest = new  # a folder without any result starts afresh
        resumed = manifest is not new
        with ExitStack() as stack:
            held: list = []

            def connect() -> tuple[Any, int]:
                if not held:
                    client = stack.enter_context(
                        _client(scheduler, workers or default_workers(), threads))
                    held.extend([client, _n_workers(client)])
                return held[0], held[1]

            if not resumed and chunk is None:
                manifest["chunk"] = default_chunk(len(table), connect()[1])
            return _run(connect, outdir, table, inputs, manifest, scheduler=scheduler,
                        threads=threads, retry_failed=retry_failed, progress=progress)


def _run(connect: Callable[[], tuple[Any, int]], outdir: Path, table, inputs: BatchInputs,
         manifest: dict, *, scheduler: str | None, threads: int, retry_failed: bool,
         progress: Callable[[BatchProgress], None] | None) -> Path:
    """Steps 2-5 of the module docstring; ``connect()`` gives the client and its number of
    workers (the cluster is started only when there is work to do)."""
    from distributed import as_completed

    from plenoptrack.batch.tasks import ChunkSpec, RigPlugin, run_chunk

    t_start = time.perf_counter()
    run_id = uuid.uuid4().hex[:12]
    ident, chunk = manifest["identity"], int(manifest["chunk"])
    grid = chunk_grid(table, chunk)
    chunks = {k: {fr: fi for fr, fi, _ in rows} for k, rows in grid.items()}
    remove_temporaries(outdir)
    done, bad = scan_parts(outdir, ident, chunks)
    for p, _ in bad:
        p.unlink(missing_ok=True)
    redo = sorted(k for k, m in done.items() if retry_failed and m.failures)
    for k in redo:
        del done[k]
    todo = sorted(set(grid) - set(done))
    client, n_workers = connect() if todo else (None, 0)
    run = {"id": run_id, "started": datetime.now(UTC).isoformat(timespec="seconds"),
           "status": "running", "scheduler": scheduler or "local", "workers": n_workers,
           "threads_per_task": threads, "versions": package_versions(),
           "frames_already_done": sum(len(grid[k]) for k in done),
           "parts_redone": [[str(p.name), why] for p, why in bad]}
    record_run(outdir, manifest, run)
    (outdir / PARTS).mkdir(exist_ok=True)
    state = BatchProgress("start", total=len(table), todo=sum(len(grid[k]) for k in todo),
                          already=run["frames_already_done"],
                          redone=[(str(p), why) for p, why in bad], workers=n_workers,
                          chunk=chunk)
    if progress:
        progress(state)
    name = f"plenoptrack-batch-{ident[:12]}-{run_id}"
    if todo:
        client.register_plugin(RigPlugin(name, inputs), name=name)
    t_setup = time.perf_counter() - t_start
    extra_failures: list[dict[str, Any]] = []
    fatal = None
    new: dict[int, PartMeta] = {}
    t0 = time.perf_counter()
    try:
        futures = {}
        for k in todo:
            spec = ChunkSpec(plugin=name, index=k, frames=tuple(grid[k]), outdir=str(outdir),
                             identity=ident, threads=threads)
            futures[client.submit(run_chunk, spec, key=f"{name}-chunk-{k}", pure=False)] = k
        for fut in as_completed(list(futures)):
            k = futures[fut]
            try:
                res = fut.result()
            except Exception as exc:  # a worker died on it too often, or the task raised
                msg = str(exc).splitlines()[0] if str(exc) else ""
                extra_failures += [{"frame": fr, "file": fi,
                                    "error": f"task of chunk {k} failed: "
                                             f"{type(exc).__name__}: {msg}"}
                                   for fr, fi, _ in grid[k]]
                state.done += len(grid[k])
                state.failed += len(grid[k])
                continue
            if res.get("fatal"):
                fatal = res["fatal"]
                for f in futures:
                    f.cancel()
                break
            meta = PartMeta(**{k2: v for k2, v in res.items() if k2 != "fatal"})
            new[k] = meta
            state.event, state.part = "part", meta
            state.done += len(meta.frames)
            state.failed += len(meta.failures)
            state.particles += meta.rows
            state.elapsed_s = time.perf_counter() - t0
            if progress:
                progress(state)
    finally:
        t_process = time.perf_counter() - t0
        try:
            if todo:
                client.unregister_worker_plugin(name)
        except Exception:  # noqa: BLE001 - workers already gone (interrupted run)
            pass
        metas = [m for _, m in sorted({**done, **new}.items())]
        from plenoptrack.io import write_table

        write_table(outdir / FRAME_STATS, stats_table(metas))
        write_table(outdir / FAILURES, failures_table(metas, extra_failures))
        complete = fatal is None and len(done) + len(new) == len(grid)
        rss = [m.peak_rss_mb for m in new.values()]
        run.update({"finished": datetime.now(UTC).isoformat(timespec="seconds"),
                    "status": "complete" if complete else "incomplete",
                    "frames_this_run": sum(len(m.frames) for m in new.values()),
                    "frames_failed_this_run": state.failed,
                    "particles_this_run": state.particles,
                    "t_setup_s": round(t_setup, 3), "t_process_s": round(t_process, 3),
                    "peak_rss_mb": max(rss) if rss else None})
        record_run(outdir, manifest, run)
    if fatal is not None:
        if fatal.get("parameter"):
            raise ParameterError(fatal["parameter"], fatal["detail"], fatal.get("path"))
        raise PlenoptrackError(fatal["detail"], fatal.get("path"))
    state.event, state.part, state.elapsed_s = "end", None, t_process
    if progress:
        progress(state)
    return outdir
