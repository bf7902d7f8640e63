"""The batch report: one self-contained HTML page of a batch output folder.

* :mod:`plenoptrack.report.data` -- what the page shows, read from the folder
  (manifest, particles, per-frame table, failures, a tracks table when present);
* :mod:`plenoptrack.report.figures` -- histograms and per-frame plots (matplotlib Agg,
  base64 PNG);
* :mod:`plenoptrack.report.scatter` -- the interactive 3D scatter (canvas and inline
  JavaScript, no library);
* :mod:`plenoptrack.report.html` -- the page: :func:`write_report`.

See ``docs/batch.md``.
"""

from plenoptrack.report.data import ReportData, load_report_data
from plenoptrack.report.html import render_report, write_report

__all__ = ["ReportData", "load_report_data", "render_report", "write_report"]
