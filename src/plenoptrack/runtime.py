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
"""

from __future__ import annotations

import ctypes
import ctypes.util
import sys

__all__ = ["retain_freed_memory"]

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
