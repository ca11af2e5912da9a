"""What the report reads: a ``detect`` output folder and, when it can be found, the dataset's truth.

:func:`load_report_inputs` gathers them aligned on the target frame index; :func:`compute_metrics` gives the
numbers of the page from :func:`lidar_fg.metrics.integrity.frame_metrics` (the report computes none itself).
"""

from __future__ import annotations

import math
from collections.abc import Mapping
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from lidar_fg.errors import InputError
from lidar_fg.integrity.config import TESTS
from lidar_fg.io.dataset import load_dataset
from lidar_fg.io.outputs import (
    TestSeries,
    read_integrity_csv,
    read_json_file,
    read_reference_map,
    read_suspects,
    read_sync_csv,
    read_tests_csv,
)
from lidar_fg.io.paths import check_same_run
from lidar_fg.io.truth import frame_truth
from lidar_fg.metrics.integrity import attacked_frames, clean_frames, frame_metrics, kinds_present

DEFAULT_ALPHA = 0.01
#: the files of a detect run the report reads; all must come from the folder's last, finished run
REPORT_FILES = ("integrity.csv", "summary.json", "sync.csv", "tests.csv", "suspects.json", "reference_map.npz")


@dataclass
class ReportInputs:
    """Everything the report reads, aligned on the target frame index."""

    out: Path
    integrity: dict[str, np.ndarray]
    sync: dict[str, np.ndarray] | None = None
    tests: dict[str, TestSeries] = field(default_factory=dict)
    suspects: list[dict] | None = None
    summary: dict = field(default_factory=dict)
    reference_map: np.ndarray | None = None
    dataset: Path | None = None
    truth_attack: np.ndarray | None = None  # per frame: attack text, or None where truth has no row
    offset_true: np.ndarray | None = None
    notes: list[str] = field(default_factory=list)

    @property
    def n_frames(self) -> int:
        return len(self.integrity["frame"])

    @property
    def integrity_summary(self) -> dict:
        s = self.summary.get("integrity") if isinstance(self.summary, Mapping) else None
        return dict(s) if isinstance(s, Mapping) else {}

    @property
    def alpha(self) -> float:
        a = self.integrity_summary.get("alpha")
        return float(a) if isinstance(a, int | float) and math.isfinite(a) else DEFAULT_ALPHA

    @property
    def has_truth(self) -> bool:
        return self.truth_attack is not None

    def clean_mask(self) -> np.ndarray:
        """Frames taken as clean: truth ``none`` when truth exists, else verdict ``clean``."""
        return clean_frames(self.truth_attack, self.integrity["verdict"])

    def kinds(self) -> list[str]:
        return kinds_present(self.truth_attack)

    def positives(self, kind: str) -> np.ndarray:
        assert self.truth_attack is not None
        return attacked_frames(self.truth_attack, kind)


def _resolve_dataset(out: Path, dataset: str | Path | None, summary: Mapping, notes: list[str]) -> Path | None:
    if dataset is not None:
        ds = Path(dataset)
        if not ds.is_dir():
            raise InputError("dataset folder not found", ds)
        return ds
    s = summary.get("integrity") if isinstance(summary, Mapping) else None
    name = s.get("dataset") if isinstance(s, Mapping) else None
    if not name:
        notes.append("No dataset given (--dataset) and none named in summary.json: no ground truth.")
        return None
    for cand in (Path(name), out / name):
        if cand.is_dir():
            return cand
    notes.append(f"Dataset {name!r} named in summary.json not found: no ground truth (pass --dataset).")
    return None


def load_report_inputs(out: str | Path, dataset: str | Path | None = None) -> ReportInputs:
    """Read an output folder (and the dataset's truth); raise :class:`InputError` naming the bad file."""
    out = Path(out)
    if not out.is_dir():
        raise InputError("output folder not found", out)
    ipath = out / "integrity.csv"
    if not ipath.is_file():
        raise InputError("integrity.csv not found (write it with `lidar-fg detect DATASET --out OUT`)", ipath)
    if check_same_run(out, REPORT_FILES) is None:
        inp_notes = ["This folder has no manifest of its run (written by an older version): its files were not "
                     "checked to come from one run."]
    else:
        inp_notes = []
    integrity = read_integrity_csv(ipath)
    inp = ReportInputs(out=out, integrity=integrity)
    n = inp.n_frames
    notes = inp.notes
    notes.extend(inp_notes)
    if n == 0:
        raise InputError("no frames (integrity.csv has a header but no rows)", ipath)

    spath = out / "summary.json"
    if spath.is_file():
        summary = read_json_file(spath)
        if not isinstance(summary, Mapping):
            raise InputError("expected a JSON object", spath)
        inp.summary = dict(summary)
    else:
        notes.append("No summary.json: alpha taken as 0.01, no calibration details.")

    p = out / "sync.csv"
    if p.is_file():
        inp.sync = read_sync_csv(p)
        if len(inp.sync["frame"]) != n:
            raise InputError(f"{len(inp.sync['frame'])} rows but integrity.csv has {n} (one row per frame)", p)
    else:
        notes.append("No sync.csv: no offset track.")

    p = out / "tests.csv"
    if p.is_file():
        inp.tests = read_tests_csv(p, n, order=TESTS)
    else:
        notes.append("No tests.csv: no per-test statistics; calibration uses the frame p-values only.")

    p = out / "suspects.json"
    if p.is_file():
        inp.suspects = read_suspects(p)
    else:
        notes.append("No suspects.json: no suspect clusters.")

    p = out / "reference_map.npz"
    if p.is_file():
        inp.reference_map = read_reference_map(p)
    else:
        notes.append("No reference_map.npz: bird's-eye view without the map.")

    inp.dataset = _resolve_dataset(out, dataset, inp.summary, notes)
    if inp.dataset is not None:
        inp.truth_attack, inp.offset_true = frame_truth(_truth_dir(inp.dataset, inp.summary.get("target")), n, notes)
    return inp


def _truth_dir(dataset: Path, target: object) -> Path:
    """The truth of the run's target (``truth/<target>/`` of a dataset with several, :meth:`Dataset.select`)."""
    if isinstance(target, str) and target:
        try:
            return load_dataset(dataset).select(target).truth_dir
        except InputError:  # the dataset moved or changed: its own truth/ folder, as before
            pass
    return dataset / "truth"


def compute_metrics(inp: ReportInputs) -> dict:
    """The numbers the page shows (rates are :class:`~lidar_fg.metrics.rates.Rate`)."""
    return frame_metrics(inp.integrity["verdict"], inp.integrity["p_value"], inp.truth_attack, inp.tests, inp.alpha,
                         inp.integrity_summary.get("family_alpha"))
