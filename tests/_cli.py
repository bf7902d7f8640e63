"""Running the console entry point in-process, for the command-line tests."""

from __future__ import annotations

import pytest

from plenoptrack.cli import main


def run(capsys, *args) -> tuple[int, str, str]:
    """The console entry point in-process: (exit code, stdout, stderr)."""
    with pytest.raises(SystemExit) as exc:
        main([str(a) for a in args])
    out = capsys.readouterr()
    return exc.value.code, out.out, out.err


def ok(capsys, *args) -> str:
    """Run; assert exit code 0; standard output."""
    code, out, err = run(capsys, *args)
    assert code == 0, err
    return out


def fails(capsys, *args, match: str) -> str:
    """Run; assert exit code 2 with one ``error: ...`` line containing ``match``."""
    code, out, err = run(capsys, *args)
    assert code == 2, (out, err)
    lines = err.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith("error: "), err
    assert match in lines[0], lines[0]
    return lines[0]


def sh(*args) -> None:
    """Run a verb (as a shell script would, output not captured); assert exit code 0.

    For module-scoped fixtures that build a rig through the CLI (``capsys`` is
    function-scoped)."""
    with pytest.raises(SystemExit) as exc:
        main([str(a) for a in args])
    assert exc.value.code == 0, args
