"""Self-contained HTML report of a ``lidar-fg detect`` output folder: ``OUT/report.html`` + ``OUT/figures/*.png``.

    from lidar_fg.report import write_report
    write_report("out", dataset="ds")          # -> Path("out/report.html")

Inputs (``docs/formats.md``): ``integrity.csv`` (required), ``sync.csv``, ``tests.csv``, ``suspects.json``,
``summary.json``, ``reference_map.npz`` and, from the dataset folder, ``truth/`` (all optional: what is
missing becomes a note in the page instead of a figure or a table). The report computes no number of its
own: rates, scores and AUCs are :mod:`lidar_fg.metrics`' (the definitions ``lidar-fg eval`` uses too).
Modules: :mod:`.inputs` (reading), :mod:`.figures` (one function per figure), :mod:`.html` (the page).
The PNGs are embedded base64, so ``report.html`` opens anywhere without the ``figures/`` folder.
"""

from lidar_fg.report.html import run_report, write_report
from lidar_fg.report.inputs import ReportInputs, compute_metrics, load_report_inputs

__all__ = ["ReportInputs", "compute_metrics", "load_report_inputs", "run_report", "write_report"]
