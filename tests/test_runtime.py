"""The allocator setting of :mod:`plenoptrack.runtime` (memory kept for the next frame)."""

from __future__ import annotations

import sys

import numpy as np
import pytest

from plenoptrack.runtime import retain_freed_memory


def _rss_bytes() -> int:
    with open("/proc/self/statm") as f:
        return int(f.read().split()[1]) * 4096


@pytest.mark.skipif(not sys.platform.startswith("linux"), reason="glibc allocator only")
def test_freed_frame_memory_stays_with_the_process():
    if not retain_freed_memory():
        pytest.skip("no glibc mallopt on this Linux")
    assert retain_freed_memory()  # idempotent
    n = 200 * 2**20 // 8  # one 200 MiB array, as a 29 MP frame's views and labels
    a = np.ones(n)
    held = _rss_bytes()
    del a
    kept = _rss_bytes()
    # without the setting glibc unmaps the block at once and the RSS drops by 200 MiB
    assert kept > held - 20 * 2**20
    b = np.ones(n)  # the next frame reuses the same pages: the RSS does not grow
    assert _rss_bytes() < kept + 20 * 2**20
    assert float(b.sum()) == n


def test_other_platforms_are_left_alone(monkeypatch):
    monkeypatch.setattr(sys, "platform", "darwin")
    assert retain_freed_memory() is False
