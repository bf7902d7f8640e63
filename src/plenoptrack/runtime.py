"""Process-wide settings for batch processing of large frames.

Locating particles in a 29 MP frame allocates and frees about 2 GB of short-lived arrays
(views, segmentation signal and labels, deblending patches). By default glibc returns
every freed block larger than 32 MB (and the free top of its heap above 128 kB) to the
operating system at once, so every frame touches ~2 GB of fresh pages again, which the
kernel has to zero; on virtual machines whose guest hands free pages back to the host
(free-page reporting, common on cloud and sandbox VMs) each re-touched page also costs a
host fault, and the same segmentation took 0.8 s or 1.8 s depending on whether the host
had taken the pages back meanwhile. :func:`retain_freed_memory` makes the allocator keep
what it frees for the next frame instead.

The command-line tool calls it at start-up; a Python program that processes many frames
can call it once (it changes the allocator for the whole process: memory freed after a
frame stays with the process, so its resident size stays near the peak of one frame).

:func:`precompile` compiles every numba kernel the command-line verbs use into numba's
cache (``plenoptrack compile``, part of the installation): without it the first call of
each verb after an installation compiles its kernels (~1 min for ``locate``).
:func:`exit_now` ends a command-line process without the interpreter's teardown.
"""

from __future__ import annotations

import ctypes
import ctypes.util
import os
import sys
from typing import TYPE_CHECKING

if TYPE_CHECKING:
    from collections.abc import Callable, Iterable

    from plenoptrack._precompile import PrecompileReport

__all__ = ["exit_now", "precompile", "retain_freed_memory"]

# glibc mallopt parameters (malloc.h)
_M_TRIM_THRESHOLD = -1
_M_MMAP_THRESHOLD = -3


def retain_freed_memory(max_block_bytes: int = 1 << 30) -> bool:
    """Make glibc's allocator keep freed memory for reuse instead of returning it.

    Blocks up to ``max_block_bytes`` are served from the heap rather than mapped and
    unmapped one by one, and the heap is not trimmed below 2 GiB of free space at its
    top. Results are unchanged; only where memory comes from changes.

    Parameters
    ----------
    max_block_bytes : int
        Largest single allocation, bytes, served from the (retained) heap (default
        1 GiB; glibc's default is a dynamic threshold of at most 32 MiB).

    Returns
    -------
    bool
        True when the setting was applied (Linux with glibc), False where there is no
        glibc allocator to configure (macOS, Windows, musl); nothing changes then.
    """
    if not sys.platform.startswith("linux"):
        return False
    name = ctypes.util.find_library("c") or "libc.so.6"
    try:
        libc = ctypes.CDLL(name)
        mallopt = libc.mallopt
    except (OSError, AttributeError):  # pragma: no cover - non-glibc Linux
        return False
    mallopt.argtypes = [ctypes.c_int, ctypes.c_int]
    mallopt.restype = ctypes.c_int
    block = int(min(max(int(max_block_bytes), 0), 2**31 - 1))
    ok = mallopt(_M_MMAP_THRESHOLD, block) == 1
    ok &= mallopt(_M_TRIM_THRESHOLD, 2**31 - 1) == 1
    return bool(ok)


def precompile(*, jobs: int | None = None, modules: Iterable[str] | None = None,
               progress: Callable[[str], None] | None = None) -> PrecompileReport:
    """Compile every numba kernel the command-line verbs call into numba's cache.

    Afterwards the first ``locate``, ``calibrate fit``, ``mla calibrate``, ``views``,
    ``refocus``, ``focal-stack`` and ``simulate`` of a process load their kernels
    (~0.3 s in all) instead of compiling them (40-140 s for ``locate`` alone). Kernels
    already in a valid cache are only loaded; the cache is the one the package uses
    (``__pycache__`` next to the sources, or ``NUMBA_CACHE_DIR``). Run it after installing
    or upgrading plenoptrack or numba (the cache is per numba version and CPU). Called
    without ``modules`` it also writes the ``.pyc`` files of the package's sources, which
    Python does not write itself where ``PYTHONDONTWRITEBYTECODE`` is set.

    Parameters
    ----------
    jobs : int, optional
        Worker processes compiling side by side (default: the CPU count, at most 4).
    modules : iterable of str, optional
        Only the kernels of these modules, e.g. ``["plenoptrack.locate.segment"]``.
    progress : callable, optional
        Called with one line per module done.

    Returns
    -------
    PrecompileReport
        Counts of compiled / loaded signatures, failures, time (s); see
        :mod:`plenoptrack._precompile`.
    """
    from plenoptrack._precompile import precompile as _precompile

    return _precompile(jobs=jobs, modules=modules, progress=progress)


def exit_now(code: int = 0) -> None:
    """End the process at once with exit status ``code``, after flushing standard output
    and error.

    Python's teardown after a ``locate`` (collecting and freeing ~10^5 objects of numpy,
    pandas, scipy and numba, the compiled kernels' code) took 0.3-0.45 s of each
    command-line call on a 2-core machine. ``atexit`` handlers do not run: call it only
    when every output file is closed (the command-line verbs write atomically and close
    their files before returning).
    """
    for stream in (sys.stdout, sys.stderr):
        try:
            stream.flush()
        except (OSError, ValueError, AttributeError):  # closed or replaced streams
            pass
    os._exit(int(code))
