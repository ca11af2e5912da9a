"""Self-contained HTML report of a ``lidar-fg detect`` output folder: ``OUT/report.html`` + ``OUT/figures/*.png``.

>>> write_report("out", dataset="ds")          # doctest: +SKIP
PosixPath('out/report.html')

Inputs (DESIGN.md section 6): ``integrity.csv`` (required), ``sync.csv``, ``tests.csv``, ``suspects.json``,
``summary.json``, ``reference_map.npz`` and, from the dataset folder, ``truth/attack_frames.csv`` (all
optional: what is missing becomes a note in the page instead of a figure or a table).

The metric helpers (:func:`roc_curve`, :func:`auc`, :func:`roc_auc`, :func:`rate_with_ci`) are pure and
reusable. Figures are drawn on ``matplotlib.figure.Figure`` objects (Agg, no pyplot state, no display) and
embedded base64 into the page, so ``report.html`` opens anywhere without the ``figures/`` folder.
"""

from __future__ import annotations

import base64
import contextlib
import html
import json
import math
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from lidar_fg.errors import InputError
from lidar_fg.io.outputs import VERDICTS, read_integrity_csv, read_sync_csv
from lidar_fg.io.tables import read_table

TEST_ORDER = ("global_chi2", "free_space", "missing_return", "time_nis", "time_cusum", "duplicate")
TESTS_COLUMNS = ("frame", "test", "statistic", "dof", "p_value", "alpha", "threshold", "rejected", "n_points")
ATTACK_FRAMES_COLUMNS = ("frame", "stamp", "attack", "n_injected", "n_removed", "time_shift")
FIGURES = ("statistics", "calibration", "offset", "birdseye", "roc")
DEFAULT_ALPHA = 0.01
TOP_SUSPECTS = 25
MAX_MAP_POINTS = 150_000
MAX_BOXES = 400
_COLOURS = (
    "tab:blue",
    "tab:orange",
    "tab:green",
    "tab:red",
    "tab:purple",
    "tab:brown",
    "tab:pink",
    "tab:olive",
    "tab:cyan",
    "tab:gray",
)
_SHADES = ("#f4a582", "#92c5de", "#b8e186", "#fdb863", "#c2a5cf", "#f1b6da", "#bababa", "#80cdc1")


# ================================================================================================ metrics
@dataclass(frozen=True)
class Rate:
    """``k`` successes out of ``n`` with the Wilson score interval ``[low, high]`` at ``confidence``."""

    k: int
    n: int
    rate: float
    low: float
    high: float
    confidence: float = 0.95

    def __str__(self) -> str:
        if self.n == 0:
            return "0/0 (no frames)"
        return f"{self.k}/{self.n} = {100 * self.rate:.1f}% [{100 * self.low:.1f}, {100 * self.high:.1f}]%"


def rate_with_ci(k: int, n: int, confidence: float = 0.95) -> Rate:
    """Binomial proportion ``k / n`` with its Wilson score interval (good at k = 0 and small n).

    ``n == 0`` gives rate NaN and the uninformative interval [0, 1].
    """
    k, n = int(k), int(n)
    if n < 0 or k < 0 or k > n:
        raise ValueError(f"need 0 <= k <= n, got k={k}, n={n}")
    if not 0.0 < confidence < 1.0:
        raise ValueError(f"confidence must be in (0, 1), got {confidence}")
    if n == 0:
        return Rate(0, 0, math.nan, 0.0, 1.0, confidence)
    from statistics import NormalDist

    z = NormalDist().inv_cdf(0.5 + confidence / 2.0)
    p = k / n
    denom = 1.0 + z * z / n
    centre = (p + z * z / (2 * n)) / denom
    half = z / denom * math.sqrt(p * (1 - p) / n + z * z / (4 * n * n))
    low = 0.0 if k == 0 else max(0.0, centre - half)
    high = 1.0 if k == n else min(1.0, centre + half)
    return Rate(k, n, p, low, high, confidence)


def roc_curve(scores: Sequence[float], labels: Sequence[bool]) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """ROC of "flag when score >= threshold": ``(fpr, tpr, thresholds)``, from (0, 0) to (1, 1).

    Tied scores form one step (a diagonal segment when the tie mixes classes). ``thresholds[0]`` is +inf.
    NaN scores are not allowed (map them to a low score first). Raises ValueError without both classes.
    """
    s = np.asarray(scores, dtype=float).ravel()
    y = np.asarray(labels, dtype=bool).ravel()
    if s.shape != y.shape:
        raise ValueError(f"scores and labels differ in length ({s.size} vs {y.size})")
    if np.isnan(s).any():
        raise ValueError("scores contain NaN")
    n_pos, n_neg = int(y.sum()), int((~y).sum())
    if n_pos == 0 or n_neg == 0:
        raise ValueError(f"ROC needs positives and negatives (got {n_pos} positive, {n_neg} negative)")
    order = np.argsort(-s, kind="stable")
    s, y = s[order], y[order]
    last_of_tie = np.r_[np.flatnonzero(np.diff(s) != 0), s.size - 1]
    tp = np.cumsum(y)[last_of_tie]
    fp = (last_of_tie + 1) - tp
    fpr = np.r_[0.0, fp / n_neg]
    tpr = np.r_[0.0, tp / n_pos]
    return fpr, tpr, np.r_[np.inf, s[last_of_tie]]


def auc(fpr: Sequence[float], tpr: Sequence[float]) -> float:
    """Area under a curve given by points sorted by ``fpr`` (trapezoid rule)."""
    x = np.asarray(fpr, dtype=float)
    y = np.asarray(tpr, dtype=float)
    if x.shape != y.shape or x.size < 2:
        raise ValueError("auc needs two equal-length arrays of at least 2 points")
    if np.any(np.diff(x) < 0):
        raise ValueError("fpr must be non-decreasing")
    return float(np.sum(np.diff(x) * (y[1:] + y[:-1]) / 2.0))


def roc_auc(scores: Sequence[float], labels: Sequence[bool]) -> float:
    """AUC of :func:`roc_curve` (= P(score_pos > score_neg) + P(tie) / 2)."""
    return auc(*roc_curve(scores, labels)[:2])


def frame_scores(p_values: Sequence[float]) -> np.ndarray:
    """ROC score of a frame: ``-log10(p)`` (p clipped to 1e-300); frames without a p-value score -1."""
    p = np.asarray(p_values, dtype=float)
    out = np.full(p.shape, -1.0)
    ok = np.isfinite(p)
    out[ok] = -np.log10(np.clip(p[ok], 1e-300, 1.0))
    return out


def attack_kinds(attack: str | None) -> set[str]:
    """``"inject+time_shift"`` -> {"inject", "time_shift"}; ``"none"``/empty -> empty set."""
    if attack is None:
        return set()
    return {k.strip() for k in str(attack).split("+") if k.strip() and k.strip().lower() != "none"}


# ================================================================================================ inputs
@dataclass
class TestSeries:
    """One test of ``tests.csv`` as per-frame arrays (NaN / False where the test has no row or did not run)."""

    name: str
    statistic: np.ndarray
    dof: np.ndarray
    p_value: np.ndarray
    alpha: np.ndarray
    threshold: np.ndarray
    rejected: np.ndarray
    n_points: np.ndarray

    @property
    def ran(self) -> np.ndarray:
        return np.isfinite(self.p_value) | np.isfinite(self.statistic)

    @property
    def nominal_alpha(self) -> float:
        """The test's alpha (the median over frames when it varies, e.g. alpha / number of tests run)."""
        a = self.alpha[np.isfinite(self.alpha)]
        return float(np.median(a)) if a.size else math.nan

    def alpha_text(self) -> str:
        a = self.alpha[np.isfinite(self.alpha)]
        if not a.size:
            return "–"
        if np.ptp(a) <= 1e-12 * a.max():
            return f"{a[0]:g}"
        return f"{np.median(a):.3g} (median; {a.min():.3g}–{a.max():.3g})"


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
        if self.truth_attack is not None:
            return np.array([a is not None and not attack_kinds(a) for a in self.truth_attack], dtype=bool)
        return self.integrity["verdict"] == "clean"

    def kinds(self) -> list[str]:
        if self.truth_attack is None:
            return []
        return sorted(set().union(*(attack_kinds(a) for a in self.truth_attack if a is not None)))

    def positives(self, kind: str) -> np.ndarray:
        assert self.truth_attack is not None
        return np.array([kind in attack_kinds(a) for a in self.truth_attack], dtype=bool)


def _parse_flag(v: str, path: Path, lineno: int) -> float:
    s = v.strip().lower()
    if s in ("1", "1.0", "true"):
        return 1.0
    if s in ("0", "0.0", "false"):
        return 0.0
    if s in ("", "nan"):
        return math.nan
    raise InputError(f"column 'rejected': cannot parse {v!r} as 0/1 (data row {lineno})", path)


def read_tests_csv(path: str | Path, n_frames: int) -> dict[str, TestSeries]:
    """``tests.csv`` -> {test: TestSeries} over frames 0..n_frames-1, in :data:`TEST_ORDER` then file order."""
    path = Path(path)
    cols = read_table(path, TESTS_COLUMNS, text_columns=["test", "rejected"])
    frames = np.asarray(cols["frame"])
    if frames.size and (frames.dtype.kind != "i" or frames.min() < 0 or frames.max() >= n_frames):
        raise InputError(
            f"frame numbers must be integers in 0..{n_frames - 1} (integrity.csv has {n_frames} rows)", path
        )
    names = list(dict.fromkeys(str(t) for t in cols["test"]))
    names = [t for t in TEST_ORDER if t in names] + [t for t in names if t not in TEST_ORDER]
    rejected = np.array([_parse_flag(v, path, i + 1) for i, v in enumerate(cols["rejected"])])
    out: dict[str, TestSeries] = {}
    for name in names:
        rows = np.flatnonzero(cols["test"] == name)
        f = frames[rows]
        if np.unique(f).size != f.size:
            dup = int(f[np.flatnonzero(np.bincount(f) > 1)[0]]) if f.size else -1
            raise InputError(f"test {name!r} has more than one row for frame {dup}", path)

        def col(c: str, rows: np.ndarray = rows, f: np.ndarray = f) -> np.ndarray:
            a = np.full(n_frames, np.nan)
            a[f] = np.asarray(cols[c], dtype=float)[rows]
            return a

        rej = np.zeros(n_frames, dtype=bool)
        rej[f] = rejected[rows] == 1.0
        out[name] = TestSeries(
            name, col("statistic"), col("dof"), col("p_value"), col("alpha"), col("threshold"), rej, col("n_points")
        )
    return out


def _read_json(path: Path) -> object:
    try:
        return json.loads(path.read_text())
    except (OSError, ValueError) as e:
        raise InputError(f"cannot read JSON ({e})", path) from None


def _read_suspects(path: Path) -> list[dict]:
    d = _read_json(path)
    sus = d.get("suspects") if isinstance(d, Mapping) else None
    if not isinstance(sus, list) or not all(isinstance(s, Mapping) for s in sus):
        raise InputError('expected {"suspects": [{...}, ...]}', path)
    return [dict(s) for s in sus]


def _read_reference_map(path: Path) -> np.ndarray:
    try:
        with np.load(path) as d:
            if "points" not in d.files:
                raise InputError(f"no 'points' array (keys: {d.files})", path)
            pts = np.asarray(d["points"], dtype=float)
    except (OSError, ValueError) as e:
        raise InputError(f"cannot read NPZ ({e})", path) from None
    if pts.ndim != 2 or pts.shape[1] != 3:
        raise InputError(f"'points' must be (M, 3), got {pts.shape}", path)
    return pts[np.isfinite(pts).all(1)]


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


def _read_truth(ds: Path, n_frames: int, notes: list[str]) -> tuple[np.ndarray | None, np.ndarray | None]:
    """Per-frame attack text (None where truth has no row) and per-frame true offset (NaN), when present."""
    tdir = ds / "truth"
    af, fr = tdir / "attack_frames.csv", tdir / "frames.csv"
    attack: np.ndarray | None = None
    offset: np.ndarray | None = None
    if fr.is_file():
        cols = read_table(fr, ["frame", "offset_true"], text_columns=["attack"])
        ok = (cols["frame"] >= 0) & (cols["frame"] < n_frames)
        offset = np.full(n_frames, np.nan)
        offset[cols["frame"][ok].astype(int)] = cols["offset_true"][ok]
        if "attack" in cols and not af.is_file():
            attack = np.full(n_frames, None, dtype=object)
            attack[cols["frame"][ok].astype(int)] = cols["attack"][ok]
            notes.append(f"Truth attacks read from {fr} (no truth/attack_frames.csv).")
    if af.is_file():
        cols = read_table(af, ["frame", "attack"], text_columns=["attack"], optional=ATTACK_FRAMES_COLUMNS)
        f = np.asarray(cols["frame"])
        if f.size and f.dtype.kind != "i":
            raise InputError("column 'frame' must hold integers", af)
        ok = (f >= 0) & (f < n_frames)
        if (~ok).any():
            notes.append(f"{int((~ok).sum())} truth rows of {af.name} are outside frames 0..{n_frames - 1}; ignored.")
        attack = np.full(n_frames, None, dtype=object)
        attack[f[ok]] = cols["attack"][ok]
    if attack is None:
        notes.append(f"No ground truth in {tdir} (truth/attack_frames.csv): detection rates and ROC need truth.")
    else:
        missing = int(sum(a is None for a in attack))
        if missing:
            notes.append(f"Truth has no row for {missing} of {n_frames} frames; they are left out of truth metrics.")
    return attack, offset


def load_report_inputs(out: str | Path, dataset: str | Path | None = None) -> ReportInputs:
    """Read an output folder (and the dataset's truth); raise :class:`InputError` naming the bad file."""
    out = Path(out)
    if not out.is_dir():
        raise InputError("output folder not found", out)
    ipath = out / "integrity.csv"
    if not ipath.is_file():
        raise InputError("integrity.csv not found (write it with `lidar-fg detect DATASET --out OUT`)", ipath)
    integrity = read_integrity_csv(ipath)
    inp = ReportInputs(out=out, integrity=integrity)
    n = inp.n_frames
    notes = inp.notes
    if n == 0:
        raise InputError("no frames (integrity.csv has a header but no rows)", ipath)

    spath = out / "summary.json"
    if spath.is_file():
        summary = _read_json(spath)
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
        inp.tests = read_tests_csv(p, n)
    else:
        notes.append("No tests.csv: no per-test statistics; calibration uses the frame p-values only.")

    p = out / "suspects.json"
    if p.is_file():
        inp.suspects = _read_suspects(p)
    else:
        notes.append("No suspects.json: no suspect clusters.")

    p = out / "reference_map.npz"
    if p.is_file():
        inp.reference_map = _read_reference_map(p)
    else:
        notes.append("No reference_map.npz: bird's-eye view without the map.")

    inp.dataset = _resolve_dataset(out, dataset, inp.summary, notes)
    if inp.dataset is not None:
        inp.truth_attack, inp.offset_true = _read_truth(inp.dataset, n, notes)
    return inp


# ================================================================================================ numbers
def compute_metrics(inp: ReportInputs) -> dict:
    """The numbers the page shows (pure function of the inputs; rates are :class:`Rate`)."""
    v = inp.integrity["verdict"]
    verified = v != "unverifiable"
    spoofed = v == "spoofed"
    clean = inp.clean_mask()
    fam = inp.integrity_summary.get("family_alpha")
    fam = fam if isinstance(fam, Mapping) else {}
    m: dict = {
        "n_frames": inp.n_frames,
        "alpha": inp.alpha,
        "counts": {k: int((v == k).sum()) for k in VERDICTS},
        "clean_source": "truth" if inp.has_truth else "verdict",
        "n_clean": int(clean.sum()),
        "kinds": inp.kinds(),
        "tests": {},
    }
    for name, t in inp.tests.items():
        alpha = t.nominal_alpha
        if not math.isfinite(alpha) and isinstance(fam.get(name), int | float):
            alpha = float(fam[name])
        ran = t.ran
        row = {
            "alpha": alpha,
            "alpha_text": t.alpha_text() if np.isfinite(t.alpha).any() else _num(alpha, "g"),
            "n_run": int(ran.sum()),
            "n_flagged": int((t.rejected & ran).sum()),
            "false_alarm": rate_with_ci(int((t.rejected & ran & clean).sum()), int((ran & clean).sum())),
            "detection": {},
        }
        for kind in m["kinds"]:
            pos = inp.positives(kind) & ran
            row["detection"][kind] = rate_with_ci(int((t.rejected & pos).sum()), int(pos.sum()))
        m["tests"][name] = row
    if inp.has_truth:
        m["false_alarm"] = rate_with_ci(int((spoofed & clean & verified).sum()), int((clean & verified).sum()))
        m["detection"], m["unverifiable_attacked"], m["auc"] = {}, {}, {}
        scores = frame_scores(inp.integrity["p_value"])
        for kind in m["kinds"]:
            pos = inp.positives(kind)
            m["detection"][kind] = rate_with_ci(int((spoofed & pos).sum()), int(pos.sum()))
            m["unverifiable_attacked"][kind] = int((pos & ~verified).sum())
            sel = pos | clean
            if pos.any() and clean.any():
                m["auc"][kind] = roc_auc(scores[sel], pos[sel])
    return m


# ================================================================================================ figures
class _NoFigureError(Exception):
    """A figure that cannot be drawn from the inputs at hand; its message is shown instead."""


def _new_figure(w: float, h: float):
    from matplotlib.figure import Figure

    return Figure(figsize=(w, h), dpi=100, layout="constrained")


def _test_colour(name: str, names: Sequence[str]) -> str:
    order = list(TEST_ORDER) + [n for n in names if n not in TEST_ORDER]
    return _COLOURS[order.index(name) % len(_COLOURS)] if name in order else "k"


def _attack_runs(attack: np.ndarray | None) -> list[tuple[int, int, str]]:
    """Contiguous runs (first, last, attack text) of frames whose truth is an attack."""
    if attack is None:
        return []
    runs: list[tuple[int, int, str]] = []
    for i, a in enumerate(attack):
        label = "+".join(sorted(attack_kinds(a))) if a is not None else ""
        if not label:
            continue
        if runs and runs[-1][1] == i - 1 and runs[-1][2] == label:
            runs[-1] = (runs[-1][0], i, label)
        else:
            runs.append((i, i, label))
    return runs


def _shade_attacks(ax, runs, x_of=None, legend: bool = True) -> None:
    labels = list(dict.fromkeys(r[2] for r in runs))
    seen: set[str] = set()
    for a, b, lab in runs:
        lo, hi = (a - 0.5, b + 0.5) if x_of is None else x_of(a, b)
        ax.axvspan(
            lo,
            hi,
            color=_SHADES[labels.index(lab) % len(_SHADES)],
            alpha=0.45,
            lw=0,
            zorder=0,
            label=f"truth: {lab}" if legend and lab not in seen else None,
        )
        seen.add(lab)


def _set_yscale(ax, values: np.ndarray, decades: float = 1.5, keep: float = 5.0) -> None:
    """Log y when the positive values span more than ``decades``; the axis keeps at most ``keep`` decades
    below the largest value (tiny statistics of clean frames would otherwise take most of the panel)."""
    v = values[np.isfinite(values)]
    pos = v[v > 0]
    if pos.size < 2 or np.log10(pos.max() / pos.min()) < decades:
        return
    lo = max(pos.min(), pos.max() * 10.0**-keep)
    if (v <= 0).any():
        ax.set_yscale("symlog", linthresh=float(max(np.percentile(pos, 5), lo)))
    else:
        ax.set_yscale("log")
        ax.set_ylim(lo / 1.5, pos.max() * 1.5)


def fig_statistics(inp: ReportInputs, m: dict, path: Path) -> str:
    if not inp.tests:
        raise _NoFigureError("No tests.csv: no per-test statistics to plot.")
    from matplotlib.lines import Line2D

    names = list(inp.tests)
    fig = _new_figure(10, 1.65 * len(names) + 1.1)
    axes = np.atleast_1d(fig.subplots(len(names), 1, sharex=True, squeeze=False)[:, 0])
    x = np.arange(inp.n_frames)
    runs = _attack_runs(inp.truth_attack)
    for i, (ax, name) in enumerate(zip(axes, names, strict=True)):
        t = inp.tests[name]
        c = _test_colour(name, names)
        _shade_attacks(ax, runs, legend=i == 0)
        ok = np.isfinite(t.statistic)
        row = m["tests"].get(name, {})
        title = f"{name}: flagged {row.get('n_flagged', 0)} of {row.get('n_run', 0)} frames run"
        if math.isfinite(t.nominal_alpha):
            title += f" (α = {t.alpha_text()})"
        if not ok.any():
            ax.text(
                0.5,
                0.5,
                f"{name}: no statistic on any frame (test did not run)",
                ha="center",
                va="center",
                transform=ax.transAxes,
                color="0.35",
            )
            ax.set_yticks([])
            title = f"{name}: did not run"
        else:
            ax.plot(x, np.where(ok, t.statistic, np.nan), ".-", color=c, lw=0.7, ms=2.5)  # gaps where it did not run
            th = t.threshold
            fin = np.isfinite(th)
            if fin.any():
                if np.ptp(th[fin]) <= 1e-12 * max(1.0, abs(th[fin][0])):
                    ax.axhline(th[fin][0], color="k", ls="--", lw=0.9)
                else:
                    ax.step(x, th, where="mid", color="k", ls="--", lw=0.9)
            flag = t.rejected & ok
            if flag.any():
                ax.plot(x[flag], t.statistic[flag], "x", color="crimson", ms=5, mew=1.2)
            _set_yscale(ax, np.r_[t.statistic[ok], th[fin]])
        ax.set_title(title, loc="left", fontsize=8, pad=2)
        ax.set_ylabel("statistic", fontsize=8)
        ax.tick_params(labelsize=8)
        ax.grid(alpha=0.3, lw=0.5)
    axes[-1].set_xlabel("target frame")
    axes[-1].set_xlim(-0.5, inp.n_frames - 0.5)
    handles = [
        Line2D([], [], color="0.3", marker=".", lw=0.7, label="statistic (colour per test)"),
        Line2D([], [], color="k", ls="--", lw=0.9, label="rejection threshold"),
        Line2D([], [], color="crimson", marker="x", ls="", mew=1.2, label="flagged frame"),
    ]
    handles += axes[0].get_legend_handles_labels()[0]
    fig.legend(handles=handles, loc="outside upper center", ncol=min(len(handles), 6), fontsize=7, frameon=False)
    fig.savefig(path)
    note = "" if inp.has_truth else " No truth: no attack shading."
    return (
        "Each test's statistic per target frame with its rejection threshold; crosses are frames the test "
        f"rejected, shaded spans are frames attacked in the ground truth.{note}"
    )


def _uniform_band(n: int, level: float = 0.95) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    from scipy.stats import beta

    i = np.arange(1, n + 1)
    e = i / (n + 1)
    return e, beta.ppf((1 - level) / 2, i, n + 1 - i), beta.ppf((1 + level) / 2, i, n + 1 - i)


def fig_calibration(inp: ReportInputs, m: dict, path: Path) -> str:
    from scipy.stats import chi2, norm

    clean = inp.clean_mask()
    if not clean.any():
        raise _NoFigureError("No clean frames (truth 'none' or verdict clean): nothing to calibrate on.")
    src = "truth 'none'" if inp.has_truth else "verdict clean"
    fig = _new_figure(11, 4.6)
    ax0, ax1 = fig.subplots(1, 2)

    # left: the raw global chi-square statistic against its nominal chi-square distribution
    g = inp.tests.get("global_chi2")
    sel = clean & np.isfinite(g.statistic) & np.isfinite(g.dof) & (g.dof > 0) if g is not None else None
    if g is None or not sel.any():
        ax0.text(
            0.5,
            0.5,
            "no global_chi2 statistic on clean frames",
            ha="center",
            va="center",
            transform=ax0.transAxes,
            color="0.35",
        )
        ax0.set_xticks([])
        ax0.set_yticks([])
    else:
        s, d = g.statistic[sel], g.dof[sel]
        n = s.size
        raw = float(np.mean(chi2.sf(s, d) <= g.nominal_alpha)) if math.isfinite(g.nominal_alpha) else math.nan
        if np.ptp(d) == 0:
            exp = chi2.ppf((np.arange(1, n + 1) - 0.5) / n, d[0])
            obs = np.sort(s)
            ax0.set_xlabel(f"χ²({d[0]:g}) quantile")
            ax0.set_ylabel("global_chi2 statistic (sorted)")
            ref = np.array([exp.min(), exp.max()])
            ax0.plot(ref, ref, "k-", lw=0.8, label="y = x")
            if math.isfinite(g.nominal_alpha):
                ax0.axhline(
                    chi2.isf(g.nominal_alpha, d[0]),
                    color="0.4",
                    ls=":",
                    lw=0.9,
                    label=f"χ² {100 * (1 - g.nominal_alpha):g}% quantile",
                )
        else:
            exp = norm.ppf((np.arange(1, n + 1) - 0.5) / n)
            obs = np.sort(norm.isf(np.clip(chi2.sf(s, d), 1e-300, 1.0)))
            ax0.set_xlabel("standard normal quantile")
            ax0.set_ylabel("normal score of χ²(dof) upper tail")
            ref = np.array([exp.min(), exp.max()])
            ax0.plot(ref, ref, "k-", lw=0.8, label="y = x")
        ax0.plot(
            exp,
            obs,
            ".",
            color=_test_colour("global_chi2", list(inp.tests)),
            ms=3,
            label=f"clean frames (n={n}); nominal χ² rate at α: {100 * raw:.1f}%",
        )
        if obs.max() > 0 and exp.min() > 0 and obs.max() / max(obs.min(), 1e-12) > 100:
            ax0.set_xscale("log")
            ax0.set_yscale("log")
        ax0.legend(fontsize=7, loc="upper left")
    ax0.set_title("global_chi2 statistic vs nominal χ² (heavy tail = above the line)", fontsize=9)
    ax0.grid(alpha=0.3, lw=0.5)

    # right: reported p-values against uniform
    series = [(name, t.p_value, t.rejected, t.nominal_alpha) for name, t in inp.tests.items()]
    pv = inp.integrity["p_value"]
    series.append(("frame (family-wise)", pv, inp.integrity["verdict"] == "spoofed", inp.alpha))
    n_max = 0
    for name, p, rej, alpha in series:
        ok = clean & np.isfinite(p)
        if not ok.any():
            continue
        q = np.sort(np.clip(p[ok], 1e-300, 1.0))
        n = q.size
        n_max = max(n_max, n)
        r = rate_with_ci(int(rej[ok].sum()), n)
        colour = "k" if name.startswith("frame") else _test_colour(name, list(inp.tests))
        e = np.arange(1, n + 1) / (n + 1)
        ax1.plot(
            -np.log10(e),
            -np.log10(q),
            ".-" if name.startswith("frame") else ".",
            ms=3,
            lw=0.6,
            color=colour,
            label=f"{name}: {r.k}/{r.n} = {100 * r.rate:.1f}% flagged at α={alpha:g}",
        )
    if n_max == 0:
        raise _NoFigureError("No p-values on clean frames: nothing to calibrate.")
    e, lo, hi = _uniform_band(n_max)
    ax1.fill_between(-np.log10(e), -np.log10(lo), -np.log10(hi), color="0.85", lw=0, label="95% band (uniform)")
    top = -np.log10(1.0 / (n_max + 1))
    ax1.plot([0, top], [0, top], "k-", lw=0.8)
    ax1.axhline(2.0, color="crimson", ls="--", lw=0.9, label="p = 0.01")
    ax1.set_xlabel("expected −log10 p (uniform)")
    ax1.set_ylabel("observed −log10 p")
    ax1.set_title(f"p-value QQ on clean frames ({src})", fontsize=9)
    ax1.legend(fontsize=7, loc="upper left")
    ax1.grid(alpha=0.3, lw=0.5)
    fig.savefig(path)
    caveat = (
        ""
        if inp.has_truth
        else (" Without truth, clean frames are those the detector called clean, so the measured rates are biased low.")
    )
    return (
        f"Calibration on {int(clean.sum())} clean frames ({src}): left, the raw global χ² statistic against its "
        "nominal χ² quantiles; right, every test's p-values against the uniform (points above the band are "
        f"over-confident), with the flagged fraction at each test's α in the legend.{caveat}"
    )


def fig_offset(inp: ReportInputs, m: dict, path: Path) -> str:
    if inp.sync is None:
        raise _NoFigureError("No sync.csv: no offset track.")
    st, off, sig = (np.asarray(inp.sync[c], dtype=float) for c in ("stamp", "offset", "offset_sigma"))
    ok = np.isfinite(st) & np.isfinite(off)
    if not ok.any():
        raise _NoFigureError("sync.csv has no estimated offset (all NaN).")
    t0 = float(st[np.isfinite(st)][0])
    ref = float(np.median(off[ok]))
    ref = round(ref, 3) if abs(ref) > 1e-3 else 0.0
    x = st - t0
    y = (off - ref) * 1e3
    fig = _new_figure(10, 3.8)
    ax = fig.subplots()
    stamps = st

    def span(a: int, b: int) -> tuple[float, float]:
        dt = np.nanmedian(np.diff(stamps)) if stamps.size > 1 else 0.1
        return float(stamps[a] - t0 - dt / 2), float(stamps[b] - t0 + dt / 2)

    _shade_attacks(ax, _attack_runs(inp.truth_attack), x_of=span)
    s_ok = ok & np.isfinite(sig)
    if s_ok.any():
        ax.fill_between(
            x[s_ok], (y - 3e3 * sig)[s_ok], (y + 3e3 * sig)[s_ok], color="tab:blue", alpha=0.2, lw=0, label="±3σ"
        )
    ax.plot(x[ok], y[ok], ".-", color="tab:blue", lw=0.8, ms=2.5, label="estimated offset")
    if inp.offset_true is not None and np.isfinite(inp.offset_true).any():
        ax.plot(x, (inp.offset_true - ref) * 1e3, "--", color="k", lw=0.8, label="true offset")
    flag = ok & (inp.integrity["verdict"] == "spoofed")
    if flag.any():
        ax.plot(x[flag], y[flag], "x", color="crimson", ms=5, mew=1.2, label=f"spoofed ({int(flag.sum())})")
    ax.set_xlabel(f"target stamp − {t0:.3f} (s)")
    ax.set_ylabel(f"offset − {ref:g} s (ms)" if ref else "offset (ms)")
    ax.set_title("Clock offset t − stamp with its 3σ band", fontsize=10)
    ax.grid(alpha=0.3, lw=0.5)
    ax.legend(fontsize=7, loc="best", ncol=3)
    fig.savefig(path)
    return (
        "Estimated clock offset (t_est − stamp) per frame with its ±3σ band; crosses are frames with verdict "
        "spoofed" + (", dashed the true offset" if inp.offset_true is not None else "") + "."
    )


def fig_birdseye(inp: ReportInputs, m: dict, path: Path) -> str:
    sus = [s for s in (inp.suspects or []) if _xyz(s.get("centroid")) is not None]
    pts = inp.reference_map
    if (pts is None or not len(pts)) and not sus:
        raise _NoFigureError("No reference_map.npz and no suspect clusters: no bird's-eye view.")
    xy_all = [pts[:, :2]] if pts is not None and len(pts) else []
    xy_all += [np.array([_xyz(s["centroid"])[:2] for s in sus])] if sus else []
    med = np.median(np.vstack(xy_all), axis=0)
    origin = np.where(np.abs(med) > 1000, np.round(med, -2), 0.0)
    fig = _new_figure(8, 7.2)
    ax = fig.subplots()
    if pts is not None and len(pts):
        step = max(1, len(pts) // MAX_MAP_POINTS)
        p = pts[::step]
        ax.scatter(
            p[:, 0] - origin[0],
            p[:, 1] - origin[1],
            s=0.5,
            c="0.7",
            lw=0,
            rasterized=True,
            label=f"reference map ({len(pts)} pts)",
        )
    from matplotlib.patches import Rectangle

    sus_sorted = sorted(sus, key=_suspect_key)[:MAX_BOXES]
    names = list(inp.tests) or list(TEST_ORDER)
    seen: set[str] = set()
    for s in sus_sorted:
        test = str(s.get("test", "?"))
        c = _test_colour(test, names + [test])
        cen = _xyz(s["centroid"]) - np.r_[origin, 0]
        lo, hi = _xyz(s.get("bbox_min")), _xyz(s.get("bbox_max"))
        if lo is not None and hi is not None:
            ax.add_patch(
                Rectangle(
                    (lo[0] - origin[0], lo[1] - origin[1]), hi[0] - lo[0], hi[1] - lo[1], fill=False, ec=c, lw=1.0
                )
            )
        ax.plot(cen[0], cen[1], "o", color=c, ms=3, label=test if test not in seen else None)
        seen.add(test)
    ax.set_aspect("equal", adjustable="datalim")
    ax.set_xlabel(_shifted("x", origin[0]))
    ax.set_ylabel(_shifted("y", origin[1]))
    ax.set_title("Bird's-eye view: flagged clusters by test", fontsize=10)
    ax.grid(alpha=0.3, lw=0.5)
    leg = ax.legend(fontsize=7, loc="upper right", markerscale=2)
    for h in leg.legend_handles:
        if hasattr(h, "set_sizes"):
            h.set_sizes([15])
    fig.savefig(path)
    extra = f" (the {MAX_BOXES} most significant of {len(sus)})" if len(sus) > MAX_BOXES else ""
    nomap = " No reference_map.npz: map not drawn." if pts is None else ""
    nosus = " No suspect clusters." if not sus else ""
    return (
        f"Reference static map (grey, world x-y) with the flagged clusters of suspects.json as bounding boxes "
        f"and centroids coloured by test{extra}.{nomap}{nosus}"
    )


def fig_roc(inp: ReportInputs, m: dict, path: Path) -> str:
    if not inp.has_truth:
        raise _NoFigureError("No ground truth: no ROC curves.")
    kinds = [k for k in m["kinds"] if k in m.get("auc", {})]
    if not kinds:
        raise _NoFigureError("Truth has no attacked frames or no clean frames: no ROC curves.")
    scores = frame_scores(inp.integrity["p_value"])
    clean = inp.clean_mask()
    thr = -math.log10(inp.alpha)
    fig = _new_figure(6.2, 5.6)
    ax = fig.subplots()
    for i, kind in enumerate(kinds):
        pos = inp.positives(kind)
        sel = pos | clean
        fpr, tpr, th = roc_curve(scores[sel], pos[sel])
        c = _COLOURS[i % len(_COLOURS)]
        ax.plot(fpr, tpr, "-", color=c, lw=1.4, label=f"{kind} (n+={int(pos.sum())}, AUC={m['auc'][kind]:.3f})")
        j = np.searchsorted(-th, -thr, side="right") - 1  # last threshold >= -log10(alpha)
        ax.plot(fpr[j], tpr[j], "o", color=c, ms=5, mfc="white")
    ax.plot([0, 1], [0, 1], ":", color="0.5", lw=0.8, label="chance")
    ax.plot([], [], "o", color="0.3", mfc="white", label=f"operating point p ≤ {inp.alpha:g}")
    ax.set_xlim(-0.01, 1.01)
    ax.set_ylim(-0.01, 1.01)
    ax.set_aspect("equal")
    ax.set_xlabel(f"false-alarm rate (truth 'none', n={int(clean.sum())})")
    ax.set_ylabel("detection rate")
    ax.set_title("ROC per attack kind (score −log10 frame p-value)", fontsize=10)
    ax.grid(alpha=0.3, lw=0.5)
    ax.legend(fontsize=7, loc="lower right")
    fig.savefig(path)
    return (
        "ROC per attack kind, scoring each frame by −log10 of its family-wise p-value (frames without one score "
        "lowest); circles mark the detector's operating point at α."
    )


_FIGURE_FUNCS = {
    "statistics": fig_statistics,
    "calibration": fig_calibration,
    "offset": fig_offset,
    "birdseye": fig_birdseye,
    "roc": fig_roc,
}
_FIGURE_TITLES = {
    "statistics": "Test statistics over time",
    "calibration": "Calibration on clean frames",
    "offset": "Offset track",
    "birdseye": "Bird's-eye view of suspects",
    "roc": "ROC per attack kind",
}


def _shifted(axis: str, origin: float) -> str:
    if not origin:
        return f"{axis} (m)"
    return f"{axis} {'−' if origin > 0 else '+'} {abs(origin):g} (m)"


def _xyz(v: object) -> np.ndarray | None:
    try:
        a = np.asarray(v, dtype=float).ravel()
    except (TypeError, ValueError):
        return None
    return a[:3] if a.size >= 3 and np.isfinite(a[:3]).all() else None


def _suspect_key(s: Mapping) -> tuple[float, float]:
    p = s.get("p_value")
    p = float(p) if isinstance(p, int | float) and math.isfinite(p) else math.inf
    n = s.get("n_points")
    return p, -(float(n) if isinstance(n, int | float) else 0.0)


# ================================================================================================ HTML
_CSS = """
body{font-family:system-ui,-apple-system,Segoe UI,Helvetica,Arial,sans-serif;margin:1.5em auto;max-width:1100px;
color:#222;line-height:1.4;padding:0 1em}
h1{font-size:1.5em;margin-bottom:.2em}
h2{font-size:1.2em;border-bottom:1px solid #ccc;padding-bottom:.2em;margin-top:1.6em}
table{border-collapse:collapse;margin:.6em 0;font-size:.9em}
th,td{border:1px solid #ccc;padding:.25em .6em;text-align:right}
th{background:#f2f2f2}td.l,th.l{text-align:left}.meta{color:#555;font-size:.9em}
.note{background:#fff8e1;border-left:4px solid #f0b400;padding:.4em .8em;margin:.4em 0;font-size:.9em}
figure{margin:1em 0}figure img{max-width:100%;border:1px solid #ddd}figcaption{font-size:.9em;color:#444}
details{margin:.6em 0}summary{cursor:pointer;color:#333}
.clean{color:#1a7f37}.spoofed{color:#c62828}.unverifiable{color:#777}
"""


def _e(v: object) -> str:
    return html.escape(str(v))


def _num(v: object, fmt: str = ".3g") -> str:
    if v is None:
        return "–"
    if isinstance(v, list | tuple):
        return ", ".join(_num(x, fmt) for x in v)
    if isinstance(v, int | np.integer) and not isinstance(v, bool):
        return str(int(v))
    if isinstance(v, float | np.floating):
        return "–" if not math.isfinite(v) else format(float(v), fmt)
    return _e(v)


def _td(v: object, metric: str | None = None, cls: str = "", fmt: str = ".3g") -> str:
    attrs = f' class="{cls}"' if cls else ""
    if metric:
        attrs += f' data-metric="{_e(metric)}"'
    if isinstance(v, Rate):
        if metric:
            attrs += f' data-k="{v.k}" data-n="{v.n}"'
        return f"<td{attrs}>{_e(str(v))}</td>"
    return f"<td{attrs}>{_num(v, fmt)}</td>"


def _table(header: Sequence[str], rows: Sequence[str], left: int = 1) -> str:
    th = "".join(f'<th class="l">{_e(h)}</th>' if i < left else f"<th>{_e(h)}</th>" for i, h in enumerate(header))
    return f"<table><tr>{th}</tr>\n" + "\n".join(f"<tr>{r}</tr>" for r in rows) + "</table>"


def _flatten(d: Mapping, prefix: str = "") -> list[tuple[str, object]]:
    items: list[tuple[str, object]] = []
    for k, v in d.items():
        key = f"{prefix}{k}"
        if isinstance(v, Mapping):
            items += _flatten(v, key + ".")
        else:
            items.append((key, v))
    return items


def _summary_html(inp: ReportInputs, m: dict) -> str:
    parts = ["<h2>Summary</h2>"]
    counts = m["counts"]
    rows = [
        f'<td class="l {k}">{k}</td>' + _td(counts[k], f"count.{k}") + _td(counts[k] / m["n_frames"], fmt=".1%")
        for k in VERDICTS
    ]
    rows.append('<td class="l"><b>frames</b></td>' + _td(m["n_frames"], "count.frames") + "<td></td>")
    parts.append(_table(["verdict", "frames", "share"], rows))
    sc = inp.integrity_summary.get("counts")
    if isinstance(sc, Mapping):
        diff = [k for k in VERDICTS if k in sc and sc[k] != counts[k]]
        if diff:
            parts.append(
                f'<p class="note">summary.json counts differ from integrity.csv for {_e(", ".join(diff))} '
                "(the table shows integrity.csv).</p>"
            )
    parts.append(
        f'<p class="meta">Frame verdicts use family-wise α = <span data-metric="alpha">{inp.alpha:g}</span>.</p>'
    )

    if m["tests"]:
        kinds = m["kinds"]
        head = ["test", "α", "frames run", "frames flagged"]
        if inp.has_truth:
            head += ["false alarms on clean frames [95% CI]"] + [f"detected: {k}" for k in kinds]
        rows = []
        for name, t in m["tests"].items():
            r = (
                f'<td class="l">{_e(name)}</td>'
                + _td(t["alpha_text"], f"test.{name}.alpha")
                + _td(t["n_run"], f"test.{name}.run")
                + _td(t["n_flagged"], f"test.{name}.flagged")
            )
            if inp.has_truth:
                r += _td(t["false_alarm"], f"test.{name}.false_alarm")
                r += "".join(_td(t["detection"][k], f"test.{name}.detect.{k}") for k in kinds)
            rows.append(r)
        parts.append("<h3>Per test</h3>")
        parts.append(_table(head, rows))
        parts.append(
            '<p class="meta">Rates count a test only on frames where it ran (finite statistic or p-value); '
            "intervals are Wilson score intervals.</p>"
        )
    if inp.has_truth:
        parts.append("<h3>Frame verdict against truth</h3>")
        rows = [
            f'<td class="l">false alarms (truth none, verified: {m["false_alarm"].n})</td>'
            + _td(m["false_alarm"], "frame.false_alarm")
            + "<td>–</td><td>–</td>"
        ]
        for k in m["kinds"]:
            rows.append(
                f'<td class="l">detected: {_e(k)}</td>'
                + _td(m["detection"][k], f"frame.detect.{k}")
                + _td(m["unverifiable_attacked"][k], f"frame.unverifiable.{k}")
                + _td(m["auc"].get(k, math.nan), f"auc.{k}", fmt=".3f")
            )
        parts.append(_table(["", "frames flagged spoofed [95% CI]", "unverifiable", "ROC AUC"], rows))
        parts.append(
            '<p class="meta">Detection counts every frame with that attack kind in its truth (unverifiable '
            "frames count as missed); false alarms count clean-truth frames that received a verdict.</p>"
        )
    cal = inp.integrity_summary.get("calibration")
    fam = inp.integrity_summary.get("family_alpha")
    extra = {
        k: v
        for k, v in inp.integrity_summary.items()
        if k not in ("calibration", "family_alpha", "counts", "dataset", "alpha")
    }
    if isinstance(fam, Mapping) and fam:
        parts.append("<h3>Family α (summary.json)</h3>")
        parts.append(_table(["test", "α"], [f'<td class="l">{_e(k)}</td>{_td(v, fmt="g")}' for k, v in fam.items()]))
    if isinstance(cal, Mapping) and cal:
        parts.append("<h3>Calibration (summary.json)</h3>")
        parts.append(
            _table(["key", "value"], [f'<td class="l">{_e(k)}</td>{_td(v, fmt=".4g")}' for k, v in _flatten(cal)])
        )
    if extra:
        parts.append("<details><summary>Other integrity entries of summary.json</summary>")
        parts.append(
            _table(["key", "value"], [f'<td class="l">{_e(k)}</td>{_td(v, fmt=".4g")}' for k, v in _flatten(extra)])
        )
        parts.append("</details>")
    return "\n".join(parts)


def _suspects_html(inp: ReportInputs) -> str:
    out = ["<h2>Top suspects</h2>"]
    if inp.suspects is None:
        return out[0] + '<p class="note">No suspects.json.</p>'
    if not inp.suspects:
        return out[0] + "<p>No suspect clusters were flagged.</p>"
    rows = []
    for s in sorted(inp.suspects, key=_suspect_key)[:TOP_SUSPECTS]:
        c, lo, hi = _xyz(s.get("centroid")), _xyz(s.get("bbox_min")), _xyz(s.get("bbox_max"))
        size = "–" if lo is None or hi is None else " × ".join(f"{v:.2f}" for v in hi - lo)
        cen = "–" if c is None else ", ".join(f"{v:.2f}" for v in c)
        rows.append(
            _td(s.get("frame", "–"))
            + f'<td class="l">{_e(s.get("test", "–"))}</td>'
            + _td(s.get("p_value", math.nan))
            + f"<td>{_e(cen)}</td><td>{_e(size)}</td>"
            + _td(s.get("n_points", "–"))
        )
    out.append(_table(["frame", "test", "p-value", "centroid x, y, z (m)", "bbox size (m)", "points"], rows, left=0))
    out.append(
        f'<p class="meta">{min(TOP_SUSPECTS, len(inp.suspects))} of {len(inp.suspects)} clusters, smallest '
        "p-value first.</p>"
    )
    return "\n".join(out)


def _dataset_label(ds: Path | None) -> str:
    if ds is None:
        return "unknown"
    name = ds.name
    meta = ds / "dataset.json"
    if meta.is_file():
        with contextlib.suppress(OSError, ValueError, AttributeError):
            name = json.loads(meta.read_text()).get("name") or name
    return f"{name} ({ds})"


def write_report(out: str | Path, dataset: str | Path | None = None) -> Path:
    """Write ``OUT/report.html`` and ``OUT/figures/*.png`` from a ``lidar-fg detect`` output folder.

    ``dataset`` (optional) is the dataset folder whose ``truth/`` gives detection rates and ROC curves;
    without it the one named in ``summary.json["integrity"]["dataset"]`` is tried. Raises
    :class:`InputError` naming the file when ``integrity.csv`` is missing or any input is malformed.
    """
    from lidar_fg import __version__

    inp = load_report_inputs(out, dataset)
    m = compute_metrics(inp)
    fig_dir = inp.out / "figures"
    fig_dir.mkdir(parents=True, exist_ok=True)
    blocks = []
    for name in FIGURES:
        png = fig_dir / f"{name}.png"
        try:
            caption = _FIGURE_FUNCS[name](inp, m, png)
        except _NoFigureError as e:
            png.unlink(missing_ok=True)
            blocks.append(f'<h3>{_e(_FIGURE_TITLES[name])}</h3><p class="note">{_e(e)}</p>')
            continue
        b64 = base64.b64encode(png.read_bytes()).decode("ascii")
        blocks.append(
            f'<h3>{_e(_FIGURE_TITLES[name])}</h3><figure><img alt="{_e(name)}" '
            f'src="data:image/png;base64,{b64}"><figcaption>{_e(caption)}</figcaption></figure>'
        )
    ds_label = _dataset_label(inp.dataset) if inp.dataset else str(inp.integrity_summary.get("dataset", "unknown"))
    notes = "".join(f'<p class="note">{_e(n)}</p>' for n in inp.notes)
    page = f"""<!DOCTYPE html>
<html lang="en"><head><meta charset="utf-8"><title>lidar-fg integrity report: {_e(inp.out.name)}</title>
<style>{_CSS}</style></head><body>
<h1>lidar-fg integrity report</h1>
<p class="meta">Dataset: <b>{_e(ds_label)}</b><br>Output folder: {_e(inp.out)}<br>{m["n_frames"]} target frames;
clean reference for rates: {"ground truth" if inp.has_truth else "detector verdicts (no truth)"};
lidar_fg {_e(__version__)}</p>
{notes}
{_summary_html(inp, m)}
<h2>Figures</h2>
{"".join(blocks)}
{_suspects_html(inp)}
</body></html>
"""
    path = inp.out / "report.html"
    path.write_text(page, encoding="utf-8")
    return path


def run_report(out: str | Path, dataset: str | Path | None = None) -> int:
    """``lidar-fg report OUT [--dataset DS]`` without argparse: write the report, print its path, return 0."""
    path = write_report(out, dataset)
    print(f"wrote {path}")
    return 0
