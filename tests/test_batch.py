"""Batch location on Dask (``plenoptrack batch``, issue 14) against locate and the truth.

One small simulated rig (800 x 600 px, seed optics, DLFC over z = -8 .. 8 mm from 5 dot
cards) and 8 frames of 12 spheres each (16 rays per pixel), one of them a truncated TIFF,
are made once per module. The batch must give, frame by frame, exactly the particles
``locate`` gives, near the simulator's spheres; the corrupt frame must land in
``failures.csv`` and nowhere else; a batch whose client is killed (SIGKILL) after its
first part, then re-run, must equal an uninterrupted run table for table; damaged parts
must be redone; a run with other parameters into the folder must be refused.
"""

from __future__ import annotations

import inspect
import os
import shutil
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pandas as pd
import pytest
from _cli import fails, ok
from _scenes import sphere_lattice

from plenoptrack.batch import (
    batch,
    default_chunk,
    frame_list,
    read_failures,
    read_frame_stats,
    read_manifest,
    read_particles,
)
from plenoptrack.batch.frames import frames_digest
from plenoptrack.batch.parts import PARTS, part_path, verify_part
from plenoptrack.batch.run import MAX_DEFAULT_CHUNK, TASKS_PER_WORKER
from plenoptrack.errors import PlenoptrackError

N_FRAMES = 8
CORRUPT = 3  # the truncated frame


def build_rig(d: Path) -> dict:
    """Calibrate the rig, render the frames and write the inputs into ``d``."""
    from plenoptrack.evaluate import simulated_calibration
    from plenoptrack.io import write_tiff
    from plenoptrack.simulate import SphereField, small_camera

    rig = simulated_calibration(small_camera(width_px=800, height_px=600),
                                z_range_mm=(-8.0, 8.0), planes=5)
    rig.grid.save(d / "mla.json")
    rig.calibration.save(d / "cal.json")
    write_tiff(d / "white.tif", rig.white)
    (d / "frames").mkdir()
    truth, names = [], []
    for k in range(N_FRAMES):
        name = f"frames/frame_{k:02d}.tif"
        names.append(name)
        if k == CORRUPT:
            continue
        sp = sphere_lattice(rig.camera, fill=(0.4, 0.35), z_mm=(-6.0, 6.0), seed=10 + k,
                            shape=(4, 3))
        write_tiff(d / name, rig.render(SphereField(sp), rays_per_pixel=16,
                                        seed=100 + k).image)
        truth.append(sp.assign(frame=k))
    good = (d / names[0]).read_bytes()
    (d / names[CORRUPT]).write_bytes(good[: len(good) // 3])  # truncated
    pd.DataFrame({"file": names}).to_csv(d / "frames.csv", index=False)
    return {"dir": d, "rig": rig, "truth": pd.concat(truth, ignore_index=True),
            "args": ["-m", d / "mla.json", "-c", d / "cal.json", "--background",
                     d / "white.tif"]}


@pytest.fixture(scope="module")
def data(tmp_path_factory):
    return build_rig(tmp_path_factory.mktemp("batch_rig"))


@pytest.fixture(scope="module")
def cluster():
    """Two single-threaded worker processes shared by the library-level runs."""
    from distributed import LocalCluster

    with LocalCluster(n_workers=2, threads_per_worker=1, processes=True,
                      dashboard_address=None, scheduler_kwargs={"dashboard_address": ":0"},
                      silence_logs=40) as c:
        yield c.scheduler_address


def _run(data, out, scheduler, **kw) -> Path:
    d = data["dir"]
    return batch(d / "frames.csv", d / "mla.json", d / "cal.json", out,
                 background=d / "white.tif", scheduler=scheduler, **kw)


@pytest.fixture(scope="module")
def clean(data, cluster):
    """An uninterrupted run: the reference tables."""
    events = []
    out = _run(data, data["dir"] / "clean", cluster, progress=lambda s: events.append(
        (s.event, s.done, s.failed)))
    return {"out": out, "events": events, "particles": read_particles(out),
            "failures": read_failures(out), "stats": read_frame_stats(out)}


# --------------------------------------------------------------------------- the frame list


def test_frame_list_forms_give_one_ordered_list(tmp_path):
    d = tmp_path / "raw"
    d.mkdir()
    for name in ("f_10.tif", "f_2.tif", "f_1.tif", ".hidden.tif", "notes.txt"):
        (d / name).write_bytes(b"")
    names = ["f_1.tif", "f_2.tif", "f_10.tif"]  # natural order, images only
    folder = frame_list(d)
    assert folder["file"].tolist() == names and folder["frame"].tolist() == [0, 1, 2]
    assert folder["path"].tolist() == [str((d / n).resolve()) for n in names]
    globbed = frame_list(str(d / "*.tif"))
    assert globbed["path"].tolist() == folder["path"].tolist()
    # a CSV names files relative to itself, in its row order, with optional frame ids
    pd.DataFrame({"file": ["raw/f_10.tif", "raw/f_1.tif"], "frame": [7, 3]}).to_csv(
        tmp_path / "list.csv", index=False)
    csv = frame_list(tmp_path / "list.csv")
    assert csv[["frame", "file"]].values.tolist() == [[7, "raw/f_10.tif"], [3, "raw/f_1.tif"]]
    assert csv["path"].tolist() == [str(d / "f_10.tif"), str(d / "f_1.tif")]
    # several paths: in the order given (a shell-expanded glob)
    many = frame_list([d / "f_2.tif", d / "f_1.tif"])
    assert many["path"].tolist() == [str(d / "f_2.tif"), str(d / "f_1.tif")]
    # the list's identity is its frame ids and names, not where the folder lies
    moved = folder.assign(path="/elsewhere/" + folder["file"])
    assert frames_digest(moved) == frames_digest(folder) != frames_digest(globbed)
    pd.DataFrame({"file": ["a.tif", "b.tif"], "frame": [1, 1]}).to_csv(tmp_path / "dup.csv")
    pd.DataFrame({"name": ["a.tif"]}).to_csv(tmp_path / "nofile.csv")
    for bad, msg in ((tmp_path / "dup.csv", "frame 1 is listed twice"),
                     (tmp_path / "nofile.csv", "'file' column"),
                     (tmp_path / "missing", "no such file or folder"),
                     (str(tmp_path / "*.png"), "no file matches")):
        with pytest.raises(PlenoptrackError, match=msg):
            frame_list(bad)


def test_default_chunk_gives_each_worker_several_tasks():
    for n, w in ((30000, 12), (1000, 2), (100, 4), (40, 2), (8, 2), (5, 2)):
        c = default_chunk(n, w)
        tasks = -(-n // c)
        assert 1 <= c <= MAX_DEFAULT_CHUNK
        assert tasks >= min(n, (TASKS_PER_WORKER - 1) * w), (n, w, c)
    assert default_chunk(30000, 12) == MAX_DEFAULT_CHUNK  # a killed task loses little


# --------------------------------------------------------------------------- results


def test_batch_gives_the_particles_of_locate_near_the_truth(data, clean):
    from plenoptrack.evaluate import score_particles
    from plenoptrack.io import read_image
    from plenoptrack.locate import locate

    rig, d = data["rig"], data["dir"]
    p = clean["particles"]
    assert list(p.columns[:2]) == ["frame", "file"]
    assert sorted(p["frame"].unique()) == [k for k in range(N_FRAMES) if k != CORRUPT]
    files = dict(zip(frame_list(d / "frames.csv")["frame"],
                     frame_list(d / "frames.csv")["file"], strict=True))
    assert (p["file"] == p["frame"].map(files)).all()
    for k in (0, 5):  # the same rows as locate on the frame with the raw background
        ref = locate(read_image(d / files[k]), rig.grid, rig.calibration,
                     background=rig.white).particles
        got = p[p["frame"] == k].drop(columns=["frame", "file"]).reset_index(drop=True)
        pd.testing.assert_frame_equal(got, ref)
    for k, truth in data["truth"].groupby("frame"):
        s = score_particles(p[p["frame"] == k], truth)
        assert s.yield_ >= 0.9 and s.ghosts <= 0.1, (k, s.summary)
        assert abs(s.summary["mean_dz_mm"]) < 0.1 * rig.camera.resolution().dz_mm
    # the corrupt frame is in failures.csv, and nowhere else
    f = clean["failures"]
    assert f["frame"].tolist() == [CORRUPT] and f["file"].tolist() == [files[CORRUPT]]
    assert "truncated or corrupt" in f["error"].iloc[0] and "\n" not in f["error"].iloc[0]
    st = clean["stats"]
    assert CORRUPT not in st["frame"].tolist() and len(st) == N_FRAMES - 1
    np.testing.assert_array_equal(st["n_particles"], p.groupby("frame").size().to_numpy())
    assert clean["events"][0][0] == "start" and clean["events"][-1] == ("end", N_FRAMES, 1)
    # the parts read back with pandas alone give the same rows
    raw = pd.read_parquet(clean["out"] / PARTS).sort_values("frame", kind="stable")
    pd.testing.assert_frame_equal(raw.reset_index(drop=True), p)
    m = read_manifest(clean["out"])
    assert m["frames"]["count"] == N_FRAMES and m["runs"][-1]["status"] == "complete"
    assert m["inputs"]["calibration"]["size"] == (d / "cal.json").stat().st_size
    assert m["params"]["min_views"] == 10 and m["optics"]["magnification"] < 0


def _cmd(data, out) -> list[str]:
    d = data["dir"]
    return [sys.executable, "-m", "plenoptrack", "batch", str(d / "frames.csv"),
            *map(str, data["args"]), "-o", str(out), "--workers", "2", "--chunk", "1"]


def _same_tables(out, clean) -> None:
    pd.testing.assert_frame_equal(read_particles(out), clean["particles"])
    pd.testing.assert_frame_equal(read_failures(out), clean["failures"])
    cols = ["frame", "file", "n_particles", "n_images"]
    pd.testing.assert_frame_equal(read_frame_stats(out)[cols], clean["stats"][cols])


def test_a_killed_batch_resumes_to_the_uninterrupted_tables(data, clean):
    out = data["dir"] / "killed"
    log = open(data["dir"] / "killed.log", "w")
    proc = subprocess.Popen(_cmd(data, out), stdout=log, stderr=subprocess.STDOUT,
                            start_new_session=True)
    try:
        t0 = time.monotonic()
        while not list((out / PARTS).glob("part-*.parquet")):
            assert proc.poll() is None, (data["dir"] / "killed.log").read_text()
            assert time.monotonic() - t0 < 120
            time.sleep(0.01)
        os.kill(proc.pid, signal.SIGKILL)  # the client, as a job manager would
        proc.wait()
    finally:
        time.sleep(0.5)
        try:  # its orphaned workers, if any
            os.killpg(proc.pid, signal.SIGKILL)
        except ProcessLookupError:
            pass
        log.close()
    n_before = len(list((out / PARTS).glob("part-*.parquet")))
    assert 1 <= n_before < N_FRAMES, n_before  # interrupted
    assert read_manifest(out)["runs"][-1]["status"] == "running"
    r = subprocess.run(_cmd(data, out), capture_output=True, text=True, timeout=300)
    assert r.returncode == 0, r.stderr
    assert f"({n_before} already done in verified parts)" in r.stderr, r.stderr
    _same_tables(out, clean)
    parts = sorted((out / PARTS).iterdir())
    assert [p.name for p in parts] == [part_path(out, k).name for k in range(N_FRAMES)]
    runs = read_manifest(out)["runs"]
    assert [r["status"] for r in runs] == ["running", "complete"]
    assert runs[1]["frames_already_done"] == n_before  # only the rest was submitted
    assert runs[1]["frames_this_run"] == N_FRAMES - n_before


def _worker_processes(pid: int) -> list:
    """The Dask worker processes a ``plenoptrack batch`` client started (its children
    that run a spawned multiprocessing main)."""
    import psutil

    out = []
    for child in psutil.Process(pid).children(recursive=True):
        try:
            if "spawn_main" in " ".join(child.cmdline()):
                out.append(child)
        except psutil.Error:
            continue
    return out


def test_a_killed_worker_is_replaced_and_no_frame_is_lost(data, clean):
    """SIGKILL of one worker process while the batch runs: the nanny starts another, the
    lost task runs again, and the run ends with the uninterrupted run's tables (no frame
    lost or written twice)."""
    out = data["dir"] / "worker_killed"
    log_path = data["dir"] / "worker_killed.log"
    with open(log_path, "w") as log:
        proc = subprocess.Popen(_cmd(data, out), stdout=log, stderr=subprocess.STDOUT,
                                start_new_session=True)
        try:
            t0 = time.monotonic()
            while not list((out / PARTS).glob("part-*.parquet")):
                assert proc.poll() is None, log_path.read_text()
                assert time.monotonic() - t0 < 120
                time.sleep(0.01)
            workers = _worker_processes(proc.pid)
            assert len(workers) == 2, workers
            workers[0].send_signal(signal.SIGKILL)  # mid-run: it holds a task
            workers[0].wait(timeout=10)
            assert proc.wait(timeout=300) == 0, log_path.read_text()
        finally:
            try:
                os.killpg(proc.pid, signal.SIGKILL)
            except ProcessLookupError:
                pass
    _same_tables(out, clean)
    parts = sorted((out / PARTS).iterdir())
    assert [p.name for p in parts] == [part_path(out, k).name for k in range(N_FRAMES)]
    assert read_manifest(out)["runs"][-1]["status"] == "complete"


def _flip_byte_in_data(path: Path) -> None:
    import pyarrow.parquet as pq

    col = pq.ParquetFile(path).metadata.row_group(0).column(3)
    pos = col.data_page_offset + col.total_compressed_size - 6
    b = bytearray(path.read_bytes())
    b[pos] ^= 0xFF
    path.write_bytes(bytes(b))


def test_damaged_parts_are_redone_not_trusted(data, clean, cluster):
    out = data["dir"] / "damaged"
    shutil.copytree(clean["out"], out)
    m = read_manifest(out)
    trunc, flipped = part_path(out, 0), part_path(out, 2)
    trunc.write_bytes(trunc.read_bytes()[:-100])
    _flip_byte_in_data(flipped)
    stray = out / PARTS / ".part-000004.parquet.x1y2.part.parquet"
    stray.write_bytes(b"half")
    for p, why in ((trunc, "unreadable part"), (flipped, "unreadable part")):
        with pytest.raises(PlenoptrackError, match=why):
            verify_part(p, m["identity"])
    verify_part(part_path(out, 1), m["identity"])
    with pytest.raises(PlenoptrackError, match="another batch"):
        verify_part(part_path(out, 1), "0" * 64)
    starts = []
    _run(data, out, cluster, progress=lambda s: starts.append(s) if s.event == "start" else 0)
    assert sorted(Path(p).name for p, _ in starts[0].redone) == [trunc.name, flipped.name]
    assert starts[0].todo == 2 and starts[0].already == N_FRAMES - 2
    assert not stray.exists()
    _same_tables(out, clean)


# --------------------------------------------------------------------------- refusals


def test_other_parameters_into_the_same_folder_are_refused(data, clean, capsys, tmp_path):
    d = data["dir"]
    args = ["batch", d / "frames.csv", *data["args"], "-o", clean["out"]]
    t0 = time.perf_counter()
    fails(capsys, *args, "--min-views", "8", match="--min-views 10 there, 8 here")
    assert time.perf_counter() - t0 < 20  # refused before any cluster starts
    fails(capsys, *args, "--chunk", "3", match="--chunk 1 there, 3 here")
    other_cal = tmp_path / "cal.json"
    other_cal.write_text((d / "cal.json").read_text().replace("\n", "\n\n", 1))
    fails(capsys, "batch", d / "frames.csv", "-m", d / "mla.json", "-c", other_cal,
          "--background", d / "white.tif", "-o", clean["out"], match="--calibration file")
    fewer = tmp_path / "fewer.csv"
    names = pd.read_csv(d / "frames.csv")["file"][:4]
    pd.DataFrame({"file": [str(d / n) for n in names]}).to_csv(fewer, index=False)
    fails(capsys, "batch", fewer, *data["args"], "-o", clean["out"],
          match="frame list 8 frames there, 4 frames here")
    fails(capsys, *args, "--radii", "2", "1", match="--radii must satisfy")
    fails(capsys, *args, "--workers", "0", match="--workers must be >= 1")
    (tmp_path / "busy").mkdir()
    (tmp_path / "busy" / "x.csv").write_text("a\n")
    fails(capsys, "batch", d / "frames.csv", *data["args"], "-o", tmp_path / "busy",
          match="holds no batch manifest")
    assert read_manifest(clean["out"])["runs"][-1]["status"] == "complete"  # untouched


def test_batch_takes_the_locate_options_with_their_defaults_and_help():
    import typer

    from plenoptrack.cli import app
    from plenoptrack.cli.batch import BATCH_OPTIONS, NOT_SHARED
    from plenoptrack.cli.locate import locate_cmd

    cmd = typer.main.get_command(app)
    loc = {p.name: p for p in cmd.commands["locate"].params}
    bat = {p.name: p for p in cmd.commands["batch"].params}
    shared = set(loc) - set(NOT_SHARED)
    assert shared == set(inspect.signature(locate_cmd).parameters) - set(NOT_SHARED)
    assert set(bat) == shared | set(BATCH_OPTIONS) | {"frames", "out"}
    for name in shared:
        a, b = loc[name], bat[name]
        assert (a.opts, a.secondary_opts, a.default, a.help, a.required) == \
               (b.opts, b.secondary_opts, b.default, b.help, b.required), name


def test_the_report_of_a_batch_shows_its_counts(data, clean, tmp_path, capsys):
    page = tmp_path / "report.html"
    ok(capsys, "report", clean["out"], "-o", page)
    text = page.read_text()
    n = len(clean["particles"])
    assert f"<b>{n}</b><span>particles</span>" in text
    assert f"{n} particles in {N_FRAMES - 1} of {N_FRAMES} frames; 1 frames failed" in text
    assert "frames/frame_03.tif" in text and "truncated or corrupt" in text


def test_track_reads_a_batch_folder_as_one_sequence(clean):
    """``plenoptrack track OUTDIR`` links the batch's particles as one table (its frames),
    the same tracks as from the table read back."""
    from plenoptrack.track import link

    radii = (1.0, 1.0, 5.0)
    a = link(clean["out"], dt_s=0.01, search_range_mm=radii)
    b = link(clean["particles"], dt_s=0.01, search_range_mm=radii)
    assert len(a) == len(clean["particles"])
    assert a.equals(b)
