"""``plenoptrack report``: one self-contained HTML report of a batch output folder.

The page (:func:`plenoptrack.report.write_report`) needs no network: run parameters,
per-frame counts and seconds, an interactive 3D scatter of the particles, depth /
diameter / confidence histograms, failures, and tracks with velocities when a tracks
table (``tracks.parquet`` / ``tracks.csv`` in the folder, or ``--tracks``) is there.
"""

from __future__ import annotations

from pathlib import Path
from typing import Annotated

import typer

from plenoptrack.cli.common import check_output
from plenoptrack.errors import PlenoptrackError


def report_cmd(
    outdir: Annotated[Path, typer.Argument(help="A batch output folder (plenoptrack "
                                           "batch).")],
    out: Annotated[Path, typer.Option("--out", "-o", help="The HTML file.")],
    tracks: Annotated[Path | None, typer.Option(
        help="Tracks table (.csv/.parquet; default: tracks.parquet or tracks.csv in "
        "OUTDIR when there is one).")] = None,
    max_points: Annotated[int, typer.Option(
        help="Most particles drawn in the 3D scatter (a random subset beyond).")] = 20000,
) -> None:
    """One self-contained HTML report of a batch (no network needed to open it).

    Run parameters, per-frame counts and timing, an interactive 3D scatter (colour by
    depth, size by diameter), depth / diameter / confidence histograms, failures; tracks
    and velocities when a tracks table is there.
    """
    if max_points < 1:
        raise PlenoptrackError(f"--max-points must be >= 1, got {max_points}")
    check_output(out)
    from plenoptrack.report import write_report

    write_report(outdir, out, tracks=tracks, max_points=max_points)
    size = out.stat().st_size
    typer.echo(f"report of {outdir} -> {out} ({size / 1024:.0f} KiB)")


def register(app: typer.Typer) -> None:
    app.command("report")(report_cmd)
