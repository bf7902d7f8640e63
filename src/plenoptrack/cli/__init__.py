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


def _register() -> None:
    from plenoptrack.cli import calibrate, lightfield, locate, mla, simulate, theory

    for module in (theory, simulate, mla, lightfield, calibrate, locate):
        module.register(app)


_register()


# typer (>= 0.16) vendors click; its exception base is the parent of BadParameter.
_CLICK_ERRORS = typer.BadParameter.__mro__[2]


def _show_warning(message, category, filename, lineno, file=None, line=None):  # noqa: ARG001
    print(f"warning: {message}", file=sys.stderr)


def main(argv: list[str] | None = None) -> None:
    """Entry point of the console script; exits 2 with one line on bad input."""
    from plenoptrack.runtime import retain_freed_memory

    warnings.showwarning = _show_warning
    retain_freed_memory()  # frames of a batch reuse the memory of the previous one
    try:
        rv = app(args=argv, standalone_mode=False)
        sys.exit(rv if isinstance(rv, int) else 0)
    except typer.Exit as exc:
        sys.exit(exc.exit_code)
    except typer.Abort:
        print("error: aborted", file=sys.stderr)
        sys.exit(130)
    except _CLICK_ERRORS as exc:  # usage errors: bad option, missing argument
        hint = ""
        ctx = getattr(exc, "ctx", None)
        if ctx is not None:
            hint = f" (see '{ctx.command_path} --help')"
        msg = exc.format_message()
        if msg:  # "no arguments" prints the help and has no message
            print(f"error: {msg}{hint}", file=sys.stderr)
        sys.exit(2)
    except PlenoptrackError as exc:
        print(f"error: {exc}", file=sys.stderr)
        sys.exit(2)
    except MemoryError:
        print("error: out of memory", file=sys.stderr)
        sys.exit(2)
    except KeyboardInterrupt:
        print("error: interrupted", file=sys.stderr)
        sys.exit(130)
