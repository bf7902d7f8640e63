"""The allocator setting of :mod:`plenoptrack.runtime` (memory kept for the next frame)."""

from __future__ import annotations

import sys
from pathlib import Path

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


# ---- precompile: every kernel listed, the listed signatures are those used


def _package_kernels() -> set[str]:
    """``"module:function"`` of every numba kernel defined in the package."""
    import importlib
    import pkgutil

    from numba.extending import is_jitted

    import plenoptrack

    out = set()
    for info in pkgutil.walk_packages(plenoptrack.__path__, "plenoptrack."):
        mod = importlib.import_module(info.name)
        for value in vars(mod).values():
            if is_jitted(value) and value.py_func.__module__ == info.name:
                out.add(f"{info.name}:{value.py_func.__qualname__}")
    return out


def test_every_kernel_is_listed_for_precompile():
    """Each kernel of the package is compiled by ``precompile`` (with its signatures),
    compiled into its callers, or named as compiled on first use; no listed name is
    stale."""
    from plenoptrack._precompile import CALLEES, KERNELS, UNLISTED

    listed = set(KERNELS) | CALLEES | UNLISTED
    assert not (set(KERNELS) & CALLEES) and not (set(KERNELS) & UNLISTED)
    assert _package_kernels() == listed
    assert all(len(sigs) >= 1 for sigs in KERNELS.values())


def _python(code: str, env: dict[str, str]) -> str:
    import subprocess

    r = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True,
                       env=env, timeout=900)
    assert r.returncode == 0, r.stderr[-3000:]
    return r.stdout.strip().splitlines()[-1]


def test_precompile_fills_an_empty_cache_that_clustering_then_loads(tmp_path):
    """From an empty cache (``NUMBA_CACHE_DIR``): ``precompile`` of the clustering modules
    compiles their listed signatures; a fresh process clustering a particle-image table
    then loads every kernel it calls from that cache and compiles none; a second
    ``precompile`` only loads."""
    import json
    import os

    env = dict(os.environ, NUMBA_CACHE_DIR=str(tmp_path / "cache"))
    pre = ("import json\n"
           "from plenoptrack.runtime import precompile\n"
           "r = precompile(jobs=1, modules=['plenoptrack.locate.cluster',\n"
           "                                'plenoptrack.locate._cluster_kernels'])\n"
           "print(json.dumps([len(r.compiled), len(r.loaded), r.failed]))\n")
    assert json.loads(_python(pre, env)) == [3, 0, []]
    use = ("import json, sys, numpy as np, pandas as pd\n"
           "from numba.extending import is_jitted\n"
           "from plenoptrack.locate import cluster, _cluster_kernels\n"
           "rng = np.random.default_rng(0)\n"
           "gx, gy = np.meshgrid(np.arange(6) * 1.5, np.arange(5) * 1.5)\n"
           "pos = np.column_stack([gx.ravel(), gy.ravel()])  # 30 points 1.5 mm apart\n"
           "view = np.tile(np.arange(20), 30)\n"
           "uv = rng.uniform(-3, 3, (20, 2))[view]\n"
           "st = np.repeat(pos, 20, axis=0) + 0.01 * uv\n"
           "df = pd.DataFrame({'view': view, 'u_mm': uv[:, 0], 'v_mm': uv[:, 1],\n"
           "                   's_mm': st[:, 0], 't_mm': st[:, 1]})\n"
           "res = cluster.cluster_particle_images(df, alphas=[0.99, 1.0, 1.01],\n"
           "                                      aperture_mm=26.25)\n"
           "hits = misses = 0\n"
           "for mod in (cluster, _cluster_kernels):\n"
           "    for v in vars(mod).values():\n"
           "        if is_jitted(v):\n"
           "            hits += sum(v.stats.cache_hits.values())\n"
           "            misses += sum(v.stats.cache_misses.values())\n"
           "print(json.dumps([res.n_particles, hits, misses]))\n")
    n_particles, hits, misses = json.loads(_python(use, env))
    assert n_particles == 30  # each point seen in 20 views
    assert misses == 0 and hits == 3
    assert json.loads(_python(pre, env)) == [0, 3, []]


def test_precompile_reports_bad_entries_and_goes_on(monkeypatch):
    """A listed kernel that no longer exists or no longer takes the listed arguments is
    reported (it compiles on first use, as without precompile), not raised."""
    from numba import types

    from plenoptrack import _precompile

    stale = "plenoptrack.locate._segment_kernels:relabel_pieces"  # wrong signature
    gone = "plenoptrack.locate._segment_kernels:no_such_kernel"
    monkeypatch.setitem(_precompile.KERNELS, stale, [(types.int64,)])
    monkeypatch.setitem(_precompile.KERNELS, gone, [(types.int64,)])
    rep = _precompile._compile_module([stale, gone])
    assert [name for name, _ in rep.failed] == [stale, gone]
    assert "Signature mismatch" in rep.failed[0][1] and "AttributeError" in rep.failed[1][1]
    assert not rep.compiled and not rep.loaded


def test_exit_now_flushes_and_skips_teardown(tmp_path):
    """``exit_now``: the exit status given, buffered output written, ``atexit`` handlers
    (and the interpreter's teardown) skipped."""
    import subprocess

    code = ("import atexit, sys\n"
            "from plenoptrack.runtime import exit_now\n"
            "atexit.register(lambda: print('atexit ran'))\n"
            "sys.stdout.write('partial line')\n"
            "sys.stderr.write('to stderr')\n"
            "exit_now(3)\n")
    r = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True,
                       timeout=300)
    assert r.returncode == 3
    assert r.stdout == "partial line" and r.stderr == "to stderr"


def test_byte_compile_writes_pyc_files_that_imports_read_under_dont_write(tmp_path):
    """``precompile`` writes the ``.pyc`` files Python may not write itself
    (``PYTHONDONTWRITEBYTECODE``); a later process with that setting imports from them
    instead of compiling the source (the source's timestamp is in the ``.pyc``)."""
    import importlib.util
    import os
    import subprocess

    from plenoptrack._precompile import byte_compile

    pkg = tmp_path / "pkg_bc"
    (pkg / "sub").mkdir(parents=True)
    (pkg / "__init__.py").write_text("")
    (pkg / "sub" / "__init__.py").write_text("")
    (pkg / "sub" / "mod.py").write_text("VALUE = 41 + 1\n")
    pyc = Path(importlib.util.cache_from_source(str(pkg / "sub" / "mod.py")))
    env = {**os.environ, "PYTHONDONTWRITEBYTECODE": "1", "PYTHONPATH": str(tmp_path)}
    code = ("import importlib.util, sys; import pkg_bc.sub.mod as m; "
            "print(m.VALUE, type(m.__spec__.loader).__name__, m.__cached__)")
    subprocess.run([sys.executable, "-c", code], env=env, check=True, capture_output=True)
    assert not pyc.exists()  # the setting holds: Python wrote nothing
    assert byte_compile(pkg) is True
    assert pyc.exists()
    stamp = pyc.stat().st_mtime_ns
    out = subprocess.run([sys.executable, "-v", "-c", code], env=env, check=True,
                         capture_output=True, text=True)
    assert out.stdout.split()[0] == "42"
    assert f"matches {pkg / 'sub' / 'mod.py'}" in out.stderr  # read from the .pyc
    assert byte_compile(pkg) is True and pyc.stat().st_mtime_ns == stamp  # current: kept
