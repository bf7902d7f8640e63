"""``plenoptrack batch``: locate particles in many frames on Dask, resumably.

The locate options are those of ``plenoptrack locate`` -- the same declarations (names,
defaults, help), taken from :func:`plenoptrack.cli.locate.locate_cmd`'s signature, whose
options take theirs from :class:`~plenoptrack.locate.params.LocateParams` -- except the
per-frame outputs (``--images``, ``--plot``). The batch options (``--workers``,
``--scheduler``, ``--chunk``, ``--threads``, ``--retry-failed``) are this module's.
Progress: a rich bar on a terminal (frames done, frames/s, ETA), one log line per part
otherwise. See ``docs/batch.md``.
"""

from __future__ import annotations

import inspect
import math
import sys
import time
import typing
from pathlib import Path
from typing import Annotated, Any

import typer

from plenoptrack.cli.common import flag_of
from plenoptrack.cli.locate import FOCUS_OPTION_OF, OPTION_OF, locate_cmd
from plenoptrack.errors import ParameterError, PlenoptrackError

#: locate options batch does not take (per-frame inputs and outputs)
NOT_SHARED = ("raw", "out", "images_out", "plot")
#: The locate options batch takes, by parameter name (in locate's order).
SHARED = tuple(n for n in inspect.signature(locate_cmd).parameters if n not in NOT_SHARED)
#: Batch options set by the library's keyword of the same name.
BATCH_OPTIONS = ("workers", "scheduler", "chunk", "threads", "retry_failed")


def _own(
    frames: Annotated[list[str], typer.Argument(
        help="Frames: a CSV with a 'file' column (paths relative to it), a folder of "
        "images, or a glob (quote it, or let the shell expand it).")],
    out: Annotated[Path, typer.Option("--out", "-o", help="Output folder (created; "
                                      "re-run the same command to resume).")],
    workers: Annotated[int | None, typer.Option(
        help="Worker processes of the local cluster, one thread each (default: the "
        "CPUs).")] = None,
    scheduler: Annotated[str | None, typer.Option(
        help="Address (tcp://host:8786) or scheduler file (.json) of a running Dask "
        "cluster, instead of a local one: its workers must see the frames, the input "
        "files and the output folder at the same paths.")] = None,
    chunk: Annotated[int | None, typer.Option(
        help="Frames per task and part (default: about 4 tasks per worker, at most 16 "
        "frames; a folder keeps the chunk size of its first run).")] = None,
    threads: Annotated[int, typer.Option(
        help="numba / BLAS threads per worker.")] = 1,
    retry_failed: Annotated[bool, typer.Option(
        "--retry-failed", help="Redo the chunks whose frames failed in an earlier run.")]
    = False,
) -> None:
    """The batch's own options (their declarations; :func:`batch_cmd` runs)."""


def _signature() -> tuple[inspect.Signature, dict[str, Any]]:
    """The command's parameters: its own, then locate's shared ones (keyword-only)."""
    hints = typing.get_type_hints(_own, include_extras=True)
    loc_hints = typing.get_type_hints(locate_cmd, include_extras=True)
    loc = inspect.signature(locate_cmd).parameters
    own = inspect.signature(_own).parameters
    params, ann = [], {}
    for name, p in own.items():
        params.append(p.replace(kind=inspect.Parameter.KEYWORD_ONLY, annotation=hints[name]))
        ann[name] = hints[name]
    for name in SHARED:
        params.append(loc[name].replace(kind=inspect.Parameter.KEYWORD_ONLY,
                                        annotation=loc_hints[name]))
        ann[name] = loc_hints[name]
    return inspect.Signature(params), ann


def batch_cmd(**kw: Any) -> None:
    """Locate particles in many frames on Dask; resumable (re-run the same command).

    Each chunk of frames is one task and one part (OUTDIR/particles/part-*.parquet,
    written atomically); every row carries its frame and file. The background is decoded
    once per worker. A frame that cannot be read or located goes to OUTDIR/failures.csv
    and the batch goes on; a run with other inputs or parameters into the same OUTDIR
    is refused. Read the results with pandas.read_parquet(OUTDIR/particles) or
    plenoptrack.batch.read_particles(OUTDIR); plenoptrack report OUTDIR makes a report.
    """
    from plenoptrack.locate.params import FocusParams, LocateParams

    method = kw["method"]
    option_of = FOCUS_OPTION_OF if method == "focus" else OPTION_OF
    option_of = {**option_of, **{n: n for n in BATCH_OPTIONS}}
    if method == "focus":
        params: Any = FocusParams(**{f: kw[o] for f, o in FOCUS_OPTION_OF.items()})
    else:
        params = LocateParams(**{f: kw[o] for f, o in OPTION_OF.items()})
    try:
        params.validate()
        _check_batch_options(kw)
    except ParameterError as exc:
        raise _cli_error(exc, option_of) from None
    from plenoptrack.batch import ManifestMismatch, batch

    report = _Report(sys.stderr.isatty())
    t0 = time.perf_counter()
    try:
        with report:
            out = batch(kw["frames"], kw["mla"], kw["calibration"], kw["out"], method=method,
                        params=params, camera=kw["camera"], background=kw["background"],
                        dark=kw["dark"], workers=kw["workers"], scheduler=kw["scheduler"],
                        chunk=kw["chunk"], threads=kw["threads"],
                        retry_failed=kw["retry_failed"], progress=report)
    except ManifestMismatch as exc:
        raise _mismatch_error(exc, option_of) from None
    except ParameterError as exc:
        raise _cli_error(exc, option_of) from None
    s = report.last
    total_s = time.perf_counter() - t0
    located = s.done - s.failed if s else 0
    rate = f", {s.rate:.3g} frames/s" if s and s.done and math.isfinite(s.rate) else ""
    typer.echo(f"{s.total if s else 0} frames: {located} located this run, "
               f"{s.already if s else 0} already done, {s.failed if s else 0} failed "
               f"(failures.csv), {s.particles if s else 0} particles in {total_s:.1f} s"
               f"{rate} -> {out}")


def _check_batch_options(kw: dict[str, Any]) -> None:
    for name in ("workers", "chunk", "threads"):
        v = kw[name]
        if v is not None and v < 1:
            raise ParameterError(name, f"must be >= 1, got {v}")


def _cli_error(exc: PlenoptrackError, option_of: dict[str, str]) -> PlenoptrackError:
    from plenoptrack.cli.common import cli_error

    return cli_error(exc, None, option_of)


def _mismatch_error(exc, option_of: dict[str, str]) -> PlenoptrackError:
    """A manifest mismatch with the differences named as options."""
    roles = {"mla": "--mla", "calibration": "--calibration", "camera": "--camera",
             "background": "--background", "dark": "--dark"}
    parts = []
    for name, there, here in exc.differences[:4]:
        if name.startswith("params."):
            label = flag_of(name[7:], option_of)
        elif name.startswith("inputs."):
            label = f"{roles.get(name[7:], name[7:])} file"
            there, here = (_digest(there), _digest(here))
        elif name == "method":
            label = "--method"
        elif name == "chunk":
            label = "--chunk"
        else:
            label = "frame list"
        parts.append(f"{label} {_show(there)} there, {_show(here)} here")
    more = f"; and {len(exc.differences) - 4} more" if len(exc.differences) > 4 else ""
    return PlenoptrackError(f"the folder holds a batch made with other inputs or parameters "
                            f"({'; '.join(parts)}{more}); give another -o folder, or the "
                            f"same inputs and options to resume", exc.path)


def _digest(v: Any) -> str:
    return "none" if v is None else f"sha256 {str(v)[:12]}"


def _show(v: Any) -> str:
    if isinstance(v, list):
        return " ".join(_show(x) for x in v)
    return "none" if v is None else str(v)


class _Report:
    """The progress callback: a rich bar on a terminal, log lines otherwise."""

    def __init__(self, tty: bool):
        self.tty = tty
        self.last = None
        self._prog = None
        self._task = None

    def __enter__(self) -> _Report:
        return self

    def __exit__(self, *exc) -> None:
        if self._prog is not None:
            self._prog.stop()

    def __call__(self, s) -> None:
        self.last = s
        if s.event == "start":
            self._start(s)
        elif s.event == "part":
            self._part(s)

    def _start(self, s) -> None:
        n_chunks = math.ceil(s.todo / s.chunk) if s.chunk else 0
        redone = f", {len(s.redone)} damaged parts redone" if s.redone else ""
        typer.echo(f"batch: {s.total} frames ({s.already} already done in verified parts"
                   f"{redone}); {s.todo} to do in {n_chunks} tasks of up to {s.chunk} "
                   f"frames on {s.workers} workers", err=True)
        for path, why in s.redone:
            typer.echo(f"  redoing {path}: {why}", err=True)
        if self.tty and s.todo:
            from rich.progress import BarColumn, MofNCompleteColumn, Progress, TextColumn

            self._prog = Progress(TextColumn("batch"), BarColumn(), MofNCompleteColumn(),
                                  TextColumn("frames, {task.fields[rate]} frames/s, ETA "
                                             "{task.fields[eta]}, {task.fields[failed]} "
                                             "failed"), transient=True)
            self._task = self._prog.add_task("batch", total=s.todo, rate="-", eta="-",
                                             failed=0)
            self._prog.start()

    def _part(self, s) -> None:
        rate = f"{s.rate:.3g}" if math.isfinite(s.rate) else "-"
        eta = _duration(s.eta_s)
        if self._prog is not None:
            self._prog.update(self._task, completed=s.done, rate=rate, eta=eta,
                              failed=s.failed)
            return
        m = s.part
        fr = m.frames
        typer.echo(f"part {m.index}: frames {min(fr)}-{max(fr)}, {len(m.stats)} located, "
                   f"{len(m.failures)} failed, {m.rows} particles, {m.seconds:.1f} s | "
                   f"{s.done}/{s.todo} frames, {rate} frames/s, ETA {eta}", err=True)


def _duration(s: float) -> str:
    if not math.isfinite(s):
        return "-"
    s = int(round(s))
    h, rem = divmod(s, 3600)
    m, sec = divmod(rem, 60)
    return f"{h}:{m:02d}:{sec:02d}" if h else f"{m}:{sec:02d}"


batch_cmd.__signature__, batch_cmd.__annotations__ = _signature()


def register(app: typer.Typer) -> None:
    app.command("batch")(batch_cmd)
