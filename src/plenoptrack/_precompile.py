"""Compiling the package's numba kernels ahead of their first use (``plenoptrack compile``).

Every kernel is compiled with ``@njit(cache=True)``: the first call with a new signature
compiles it (0.2-11 s per kernel; 40-140 s for the kernels of one ``locate``) and stores
the machine code in numba's cache (``__pycache__`` next to the source, or
``NUMBA_CACHE_DIR``); later processes load it in milliseconds. :func:`precompile`
compiles every kernel the command-line verbs call, with the argument types they call it
with (:data:`KERNELS`, recorded from runs of every verb: ``simulate``, ``mla calibrate``,
``calibrate fit`` with the three models, ``locate`` in its modes, ``views``, ``refocus``,
``focal-stack``), so that the first real call of a verb after an installation loads
instead of compiling. It compiles without running anything (``Dispatcher.compile`` with
the signature), so it needs no data. Kernels whose cache is already valid are only
loaded (~10 ms each).

It also byte-compiles the package's Python sources (:func:`byte_compile`). Python writes
the ``.pyc`` files itself on first import, except where it may not: with
``PYTHONDONTWRITEBYTECODE`` set (seen on managed machines and in containers) or a
read-only install, an editable install recompiles ~85 modules from source in every
process, 0.2-0.3 s of each ``locate`` call on a 2-core machine. Python reads ``.pyc``
files written ahead whatever that setting says.

The compilation is spread over ``jobs`` worker processes, one module at a time (numba
compiles one function at a time per process); the workers write the same cache the
package reads later. A kernel only called from other kernels (:data:`CALLEES`) is
compiled into its callers.

Keeping the table current
-------------------------
A kernel added to the package must be entered in :data:`KERNELS` (``_table``),
:data:`CALLEES` or :data:`UNLISTED` (``tests/test_runtime.py`` checks that every kernel
is in one of them). When the argument types of a kernel change,
:func:`recorded_signatures` run at the end of a process that used it gives the new
entries; ``benchmarks/bench_startup.py`` reports any kernel a ``locate`` still compiles
after :func:`precompile`.
"""

from __future__ import annotations

import compileall
import importlib
import os
import time
from collections.abc import Callable, Iterable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

__all__ = ["CALLEES", "KERNELS", "UNLISTED", "PrecompileReport", "byte_compile",
           "precompile", "recorded_signatures"]

#: Kernels called only from other kernels, ``"module:function"``.
CALLEES: frozenset[str] = frozenset({
    "plenoptrack._shared._regions_kernels:eccentricity",
    "plenoptrack._shared._regions_kernels:principal_moments",
    "plenoptrack.calibration.models._polynomial_kernels:chain_rows",
    "plenoptrack.calibration.models._polynomial_kernels:max_degree",
    "plenoptrack.calibration.models._polynomial_kernels:row_powers",
    "plenoptrack.lightfield.refocus:bilinear_acc",
    "plenoptrack.locate._cluster_kernels:block_sum",
    "plenoptrack.locate._cluster_kernels:e_step",
    "plenoptrack.locate._cluster_kernels:pairwise_sum",
    "plenoptrack.locate._cluster_kernels:sq_dist",
    "plenoptrack.locate._deblend_kernels:clamp1",
    "plenoptrack.locate._focus_kernels:tenengrad_at",
    "plenoptrack.locate._deblend_kernels:normal",
    "plenoptrack.locate._deblend_kernels:pixel",
    "plenoptrack._shared._background_kernels:flatten_view",
    "plenoptrack.locate._segment_kernels:nearest_in_row",
    "plenoptrack.locate._shape_kernels:dilate_l1",
    "plenoptrack._shared._threshold_kernels:histogram_256",
    "plenoptrack._shared._threshold_kernels:otsu_values",
    "plenoptrack.locate._shape_kernels:skimage_orientation",
    "plenoptrack.simulate.render:_mix",
    "plenoptrack.simulate.render:_nearest",
    "plenoptrack.simulate.render:_point_weight",
    "plenoptrack.simulate.render:_surface_hit",
    "plenoptrack.simulate.render:_uniform",
    "plenoptrack.track._link_kernels:best_estimate_costs",
    "plenoptrack.track._link_kernels:fill_pairs",
    "plenoptrack.track._link_kernels:lsap",
    "plenoptrack.track._link_kernels:nearest_distance",
})

#: Kernels called from Python that no verb calls with a fixed signature; compiled on
#: first use: the fallback of the polynomial evaluation for exponent tables without all
#: divisors (the package's own tables always have them), and the refocusing through a
#: non-affine sampler (its position arrays depend on the sampler).
UNLISTED: frozenset[str] = frozenset({
    "plenoptrack.calibration.models._polynomial_kernels:eval_jac_generic",
    "plenoptrack.lightfield.refocus:_accumulate_map",
})


def _table() -> dict[str, list[tuple[Any, ...]]]:
    """``"module:function"`` -> the signatures (tuples of numba types) the verbs use."""
    from numba import types as t

    f4, f8, i4, i8, b1 = t.float32, t.float64, t.int32, t.int64, t.boolean
    u1, u2 = t.uint8, t.uint16

    def A(dtype, ndim, layout="C", ro=False):  # noqa: N802 - reads like the numba type
        return t.Array(dtype, ndim, layout, readonly=ro)

    return {
        # locate: decoding, views, segmentation, clustering, deblending, shape
        "plenoptrack.lightfield.decode:_sample_bilinear": [
            (A(f4, 2), A(f8, 1), A(f8, 1), A(f8, 1), A(f8, 1), A(f4, 2)),
            (A(u2, 2), A(f8, 1), A(f8, 1), A(f8, 1), A(f8, 1), A(f4, 2)),
            (A(u1, 2), A(f8, 1), A(f8, 1), A(f8, 1), A(f8, 1), A(f4, 2)),
        ],
        "plenoptrack.lightfield._views_kernels:apply_weights": [
            (A(f4, 2), A(i8, 2), A(f8, 2), A(f4, 2)),
        ],
        "plenoptrack.lightfield._views_kernels:lattice_weights": [
            (A(f8, 2), i8, A(i8, 2), i8, i8, A(i8, 2), A(f8, 2)),
        ],
        "plenoptrack.calibration._stack_kernels:object_plane_kernel": [
            (A(f4, 3), A(f8, 1), A(f8, 3), A(f8, 3), f8, f8, A(f4, 2)),
        ],
        # locate --method focus: the Tenengrad and projection of each plane
        "plenoptrack.locate._focus_kernels:stack_plane_update": [
            (A(f4, 2), i8, b1, A(f8, 2), A(i4, 2), A(f4, 2)),
        ],
        "plenoptrack.locate._focus_kernels:tenengrad_kernel": [
            (A(f4, 2), A(f8, 2)), (A(f8, 2), A(f8, 2)),
        ],
        "plenoptrack._shared._threshold_kernels:otsu_counts": [(A(i8, 1), A(f8, 1)),
                                                                (A(i8, 1), A(f4, 1))],
        "plenoptrack._shared._background_kernels:flatten_kernel": [(A(f4, 3), i8, A(f4, 3)),
                                                                   (A(f8, 3), i8, A(f8, 3))],
        "plenoptrack.locate._segment_kernels:histograms": [
            (A(f4, 3), i8, A(f8, 1), A(f8, 1), A(i8, 2)),
        ],
        "plenoptrack._shared._regions_kernels:label_kernel": [
            (A(f4, 3), A(f4, 1), A(i4, 3), A(i8, 1)),
            (A(f8, 3), A(f8, 1), A(i4, 3), A(i8, 1)),
        ],
        "plenoptrack.locate._segment_kernels:level_kernel": [(A(f4, 3), i8, A(f8, 1), A(f8, 1))],
        "plenoptrack.locate._segment_kernels:moments_kernel": [
            (A(i4, 3), A(f4, 3), i8, A(i8, 1), A(i8, 1), A(f8, 1), A(f8, 1), A(f8, 1),
             A(f8, 1), A(f8, 1), A(i8, 2), A(f8, 1)),
        ],
        "plenoptrack._shared._regions_kernels:offset_labels": [(A(i4, 3), A(i4, 1))],
        "plenoptrack.locate._segment_kernels:region_pass": [
            (A(i4, 3), A(f4, 3), A(i8, 1), A(i8, 1), A(i8, 2), i8, i8, A(f8, 1), A(b1, 1),
             A(f8, 1), A(f8, 1), A(f8, 1), A(f8, 1), A(f8, 1)),
        ],
        "plenoptrack.locate._segment_kernels:relabel_pieces": [
            (A(i4, 3), A(i8, 1), A(i4, 1), A(i8, 1), A(i8, 1), A(i8, 2), A(i8, 1)),
        ],
        "plenoptrack.locate._segment_kernels:split_kernel": [
            (A(i4, 3), A(i8, 1), A(i8, 1), A(i8, 2), f8, i8, A(i8, 1), A(i4, 1), A(i8, 1)),
        ],
        "plenoptrack._shared._regions_kernels:find_root": [(A(i8, 1), i8)],
        "plenoptrack.locate._cluster_kernels:kmeanspp_kernel": [
            (A(f8, 2), A(f8, 1), i8, A(f8, 2), i8),
        ],
        "plenoptrack.locate._cluster_kernels:trim_clusters": [
            (A(f8, 1), A(f8, 1), A(i8, 1), A(i8, 1), f8, f8),
        ],
        "plenoptrack.locate._cluster_kernels:lloyd_kernel": [
            (A(f8, 2), A(f8, 2), A(f8, 2), A(f8, 1), A(i8, 1), A(i8, 1), A(f8, 1), i8, i8,
             f8, b1),
        ],
        "plenoptrack.locate._deblend_kernels:gather_kernel": [
            (A(i4, 3), A(f4, 3), A(f8, 1), A(i8, 1), A(i8, 1), A(i8, 2), A(i8, 1), i8,
             A(f8, 3), A(f8, 2), A(f8, 2), A(i8, 1)),
        ],
        "plenoptrack.locate._deblend_kernels:lm_kernel": [
            (A(f8, 3), A(f8, 2), A(f8, 2), A(i8, 1), A(i8, 1), A(f8, 2), i8, i8, A(f8, 1),
             A(f8, 1)),
        ],
        "plenoptrack.locate._deblend_kernels:residual_peak": [
            (A(f8, 3), A(f8, 2), A(f8, 2), A(i8, 1), A(i8, 1), A(f8, 2), i8, A(f8, 2)),
        ],
        "plenoptrack.locate._shape_kernels:measure_kernel": [
            (A(f8, 2), A(b1, 2), f8, b1, b1, i8, f8, f8, A(f8, 1)),
        ],
        "plenoptrack.locate._shape_kernels:patch_kernel": [
            (A(f4, 3), A(i8, 2), A(i8, 1), A(f8, 3), A(f8, 3), A(i8, 1), A(i8, 1), f8,
             A(f4, 1)),
        ],
        # calibration models (locate triangulates with them, calibrate fit fits them)
        "plenoptrack.calibration.models._polynomial_kernels:chain_coef": [
            (A(f8, 3), A(i8, 2), A(f8, 2), A(f8, 1), i8),
        ],
        "plenoptrack.calibration.models._polynomial_kernels:design_matrix": [
            (A(f8, 2), A(i8, 2)),
        ],
        "plenoptrack.calibration.models._polynomial_kernels:eval_chain_parallel": [
            (A(f8, 2), A(i8, 1), A(f8, 3), A(i8, 1), A(i8, 1)),
        ],
        "plenoptrack.calibration.models._polynomial_kernels:eval_chain_serial": [
            (A(f8, 2), A(i8, 1), A(f8, 3), A(i8, 1), A(i8, 1)),
        ],
        "plenoptrack.calibration._targets_kernels:weighted_centroids": [
            (A(f8, 2), A(i8, 2), A(i8, 2), A(i8, 1), i8, b1, f8),
        ],
        # refocus / focal-stack (and the VDW calibration's focal stacks)
        "plenoptrack.lightfield.refocus:_refocus_affine": [
            (A(f4, 3), A(f8, 1), f8, A(f8, 1), A(f8, 1), f8, A(f4, 2)),
        ],
        # mla calibrate
        "plenoptrack.mla._centroid_kernels:disc_means": [(A(f4, 2), A(f8, 1), A(f8, 1), f8)],
        "plenoptrack.mla._centroid_kernels:refine_centroids": [
            (A(f4, 2), A(f8, 1), A(f8, 1), A(f4, 1), f8, i8, f8, f8),
        ],
        # simulate
        "plenoptrack.simulate.render:_render_rows": [
            (A(f8, 1), A(i8, 1), i8, A(f4, 2), A(f8, 2), A(i8, 1), A(i8, 1), A(f8, 2),
             A(i8, 1), A(i8, 1), A(f8, 1)),
        ],
        # track (and evaluate.score_tracks through track.match_points)
        "plenoptrack.track._link_kernels:link_all": [
            (A(f8, 2), A(f8, 1), A(i8, 1), A(i8, 1), A(f8, 1), i8, b1, i8, f8),
        ],
        "plenoptrack.track._link_kernels:candidate_pairs": [(A(f8, 2), A(f8, 2), A(i8, 1))],
        "plenoptrack.track._link_kernels:solve_assignment": [
            (A(i8, 1), A(i8, 1), A(f8, 1), i8, i8, f8),
        ],
        "plenoptrack.track._link_kernels:greedy": [(A(i8, 1), A(i8, 1), A(f8, 1), i8, i8)],
    }


#: ``"module:function"`` -> the signatures (tuples of numba types) the verbs call the
#: kernel with.
KERNELS: dict[str, list[tuple[Any, ...]]] = _table()


@dataclass
class PrecompileReport:
    """What :func:`precompile` did.

    Attributes
    ----------
    seconds : float
        Wall-clock time of the whole call, s.
    compiled, loaded : list of str
        ``"module:function"`` of each signature compiled / loaded from a valid cache.
    failed : list of (str, str)
        Kernels that could not be compiled with a listed signature (renamed kernel,
        changed arguments) and the error; they compile on first use as before.
    kernel_seconds : dict of str to float
        Time spent per kernel (compiling or loading), s.
    cache_dir : str or None
        ``NUMBA_CACHE_DIR`` when set (else the caches are next to the sources).
    jobs : int
        Worker processes used.
    bytecode : bool or None
        Whether every source of the package has a current ``.pyc`` file
        (:func:`byte_compile`); None when not asked for.
    """

    seconds: float = 0.0
    compiled: list[str] = field(default_factory=list)
    loaded: list[str] = field(default_factory=list)
    failed: list[tuple[str, str]] = field(default_factory=list)
    kernel_seconds: dict[str, float] = field(default_factory=dict)
    cache_dir: str | None = None
    jobs: int = 1
    bytecode: bool | None = None

    def summary(self) -> str:
        """One line: counts and time."""
        s = (f"kernel signatures: {len(self.compiled)} compiled, {len(self.loaded)} loaded "
             f"from the cache, in {self.seconds:.1f} s ({self.jobs} process"
             f"{'es' if self.jobs > 1 else ''})")
        if self.bytecode is False:
            s += "; the package's .pyc files could not all be written (read-only install?)"
        if self.failed:
            s += f"; {len(self.failed)} failed: " + ", ".join(n for n, _ in self.failed)
        return s


def _dispatcher(name: str):
    module, func = name.split(":")
    return getattr(importlib.import_module(module), func)


def _compile_module(names: list[str]) -> PrecompileReport:
    """Compile (or load) the listed kernels in this process."""
    rep = PrecompileReport()
    for name in names:
        t0 = time.perf_counter()
        try:
            disp = _dispatcher(name)
            for sig in KERNELS[name]:
                misses = sum(disp.stats.cache_misses.values())
                disp.compile(sig)
                compiled = sum(disp.stats.cache_misses.values()) > misses
                (rep.compiled if compiled else rep.loaded).append(name)
        except Exception as exc:  # noqa: BLE001 - reported, the kernel compiles on use
            rep.failed.append((name, f"{type(exc).__name__}: {str(exc)[:300]}"))
        rep.kernel_seconds[name] = time.perf_counter() - t0
    return rep


def byte_compile(package: str | os.PathLike[str] | None = None) -> bool:
    """Write the ``.pyc`` file of every Python source of the package (where missing or
    stale), as ``python -m compileall`` does.

    Parameters
    ----------
    package : path, optional
        The folder to byte-compile (default: the installed ``plenoptrack`` package).

    Returns
    -------
    bool
        True when every source has a current ``.pyc`` afterwards; False when some could
        not be written (a read-only install: imports then compile from source, as before).
    """
    folder = Path(__file__).resolve().parent if package is None else Path(package)
    return bool(compileall.compile_dir(folder, quiet=2, workers=1))


def _groups(names: Iterable[str]) -> list[list[str]]:
    """The kernels grouped by module, the modules with the most kernels first."""
    by_mod: dict[str, list[str]] = {}
    for n in names:
        by_mod.setdefault(n.split(":")[0], []).append(n)
    return sorted(by_mod.values(), key=len, reverse=True)


def precompile(*, jobs: int | None = None, modules: Iterable[str] | None = None,
               progress: Callable[[str], None] | None = None) -> PrecompileReport:
    """Compile every kernel of the package that the command-line verbs call, with the
    argument types they use, into numba's cache (see the module docstring).

    Parameters
    ----------
    jobs : int, optional
        Worker processes compiling modules side by side (default: the number of CPUs,
        at most 4; 1 compiles in this process).
    modules : iterable of str, optional
        Only the kernels of these modules (e.g. ``["plenoptrack.locate._segment_kernels"]``);
        without it the package's sources are byte-compiled too (:func:`byte_compile`).
    progress : callable, optional
        Called with a line per finished module.

    Returns
    -------
    PrecompileReport
    """
    t0 = time.perf_counter()
    names = list(KERNELS)
    if modules is not None:
        wanted = set(modules)
        names = [n for n in names if n.split(":")[0] in wanted]
    groups = _groups(names)
    if jobs is None:
        jobs = min(os.cpu_count() or 1, 4)
    jobs = max(1, min(int(jobs), len(groups) or 1))
    rep = PrecompileReport(cache_dir=os.environ.get("NUMBA_CACHE_DIR") or None, jobs=jobs)
    if modules is None:
        rep.bytecode = byte_compile()

    def merge(part: PrecompileReport, group: list[str]) -> None:
        rep.compiled += part.compiled
        rep.loaded += part.loaded
        rep.failed += part.failed
        rep.kernel_seconds.update(part.kernel_seconds)
        if progress is not None:
            mod = group[0].split(":")[0]
            progress(f"{mod}: {len(part.compiled)} compiled, {len(part.loaded)} loaded, "
                     f"{sum(part.kernel_seconds.values()):.1f} s")

    if jobs == 1:
        for g in groups:
            merge(_compile_module(g), g)
    else:
        import multiprocessing
        from concurrent.futures import ProcessPoolExecutor

        ctx = multiprocessing.get_context("spawn")  # no numba threads inherited
        with ProcessPoolExecutor(max_workers=jobs, mp_context=ctx) as pool:
            futures = [(pool.submit(_compile_module, g), g) for g in groups]
            for fut, g in futures:
                merge(fut.result(), g)
    rep.seconds = time.perf_counter() - t0
    return rep


def recorded_signatures() -> dict[str, list[tuple[Any, ...]]]:
    """The signatures every kernel of the package imported in this process was compiled
    or loaded for (``"module:function"`` -> list of tuples of numba types): run at the
    end of a process that exercised a verb, it gives the entries of ``_table``."""
    import sys

    from numba.core.registry import CPUDispatcher

    out: dict[str, list[tuple[Any, ...]]] = {}
    for mod_name, mod in list(sys.modules.items()):
        if mod is None or not mod_name.startswith("plenoptrack"):
            continue
        for value in list(vars(mod).values()):
            if isinstance(value, CPUDispatcher) and value.py_func.__module__ == mod_name:
                out[f"{mod_name}:{value.py_func.__qualname__}"] = list(value.signatures)
    return out
