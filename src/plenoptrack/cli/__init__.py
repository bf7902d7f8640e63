"""The ``plenoptrack`` command-line interface (typer).

Each verb group lives in its own module with a ``register(app)`` function. Bad input
raises :class:`~plenoptrack.errors.PlenoptrackError`, which :func:`main` prints as one
line ``error: ...`` on standard error with exit code 2 (usage errors also exit 2).
Warnings are printed as ``warning: ...`` lines.
"""

from __future__ import annotations

import sys
import warnings

import typer

from plenoptrack.errors import PlenoptrackError

__all__ = ["app", "main"]

app = typer.Typer(
    name="plenoptrack",
    help="Calibrated 3D particle measurements from a single unfocused plenoptic camera.",
    no_args_is_help=True,
    add_completion=False,
    pretty_exceptions_enable=False,
)


def _print_version(value: bool) -> None:
    if value:
        from plenoptrack import __version__

        typer.echo(f"plenoptrack {__version__}")
        raise typer.Exit()


@app.callback()
def _root(
    version: bool = typer.Option(False, "--version", callback=_print_version, is_eager=True,
                                 help="Print the version and exit."),
) -> None:
    """Calibrated 3D particle measurements from a single unfocused plenoptic camera."""


@app.command("compile")
def compile_cmd(
    jobs: int = typer.Option(None, help="Worker processes (default: CPUs, at most 4)."),
) -> None:
    """Compile every numba kernel the verbs use into numba's cache (once per install).

    Without it the first call of each verb after an installation compiles its kernels
    (about 45 s for `locate`); after it every verb loads them in well under a second.
    It also writes the .pyc files of the package's sources, which Python does not write
    itself where PYTHONDONTWRITEBYTECODE is set. The README's install line runs it.
    """
    from plenoptrack.runtime import precompile

    report = precompile(jobs=jobs, progress=lambda line: typer.echo(line, err=True))
    typer.echo(report.summary())
    if report.failed:
        raise typer.Exit(1)


def _register() -> None:
    from plenoptrack.cli import (
        analyse,
        batch,
        calibrate,
        lightfield,
        locate,
        mla,
        report,
        simulate,
        theory,
        track,
        uncertainty,
    )

    for module in (theory, simulate, mla, lightfield, calibrate, locate, track, analyse,
                   batch, report, uncertainty):
        module.register(app)


_register()


# typer (>= 0.16) vendors click; its exception base is the parent of BadParameter.
_CLICK_ERRORS = typer.BadParameter.__mro__[2]


def _show_warning(message, category, filename, lineno, file=None, line=None):  # noqa: ARG001
    print(f"warning: {message}", file=sys.stderr)


def main(argv: list[str] | None = None) -> None:
    """Entry point of the console script; exits 2 with one line on bad input.

    Called with ``argv=None`` (the console script, ``python -m plenoptrack``) the process
    ends without the interpreter's teardown (:func:`plenoptrack.runtime.exit_now`: 0.3-0.45 s
    of freeing numpy / pandas / numba objects after a ``locate``); every verb has closed
    its output files by then. Called with a list (tests, other programs) it raises
    ``SystemExit`` as usual.
    """
    code = _run(argv)
    if argv is None:
        from plenoptrack.runtime import exit_now

        exit_now(code)
    sys.exit(code)


def _run(argv: list[str] | None) -> int:
    """Run a command; its exit status (0, 1, 2 bad input, 130 interrupted)."""
    from plenoptrack.runtime import retain_freed_memory

    warnings.showwarning = _show_warning
    retain_freed_memory()  # frames of a batch reuse the memory of the previous one
    try:
        rv = app(args=argv, standalone_mode=False)
        return rv if isinstance(rv, int) else 0
    except typer.Exit as exc:
        return exc.exit_code
    except typer.Abort:
        print("error: aborted", file=sys.stderr)
        return 130
    except _CLICK_ERRORS as exc:  # usage errors: bad option, missing argument
        hint = ""
        ctx = getattr(exc, "ctx", None)
        if ctx is not None:
            hint = f" (see '{ctx.command_path} --help')"
        msg = exc.format_message()
        if msg:  # "no arguments" prints the help and has no message
            print(f"error: {msg}{hint}", file=sys.stderr)
        return 2
    except PlenoptrackError as exc:
        from plenoptrack.cli.common import cli_error

        print(f"error: {cli_error(exc)}", file=sys.stderr)  # parameters named as options
        return 2
    except MemoryError:
        print("error: out of memory", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print("error: interrupted", file=sys.stderr)
        return 130
