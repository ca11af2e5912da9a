"""Calibration as a product: every null fitted on a clean recording of a rig, saved, and loaded to judge others.

    lidar-fg calibrate CLEAN_DATASET --out CALIB                       # CALIB/calibration.json
    lidar-fg detect DATASET --calibration CALIB --out OUT               # nulls from CALIB, not from DATASET

Every ``detect`` output folder holds the ``calibration.json`` of the nulls it used too, so a detect run on a
clean recording serves as a calibration just as well (``calibrate`` is that run without the other outputs).
Without a calibration ``detect`` fits its nulls on the very sequence it judges (self-calibration, the fallback):
an attack that covers much of the sequence then calibrates itself away, and a short sequence fixes a scale only
to tens of percent (a median of 28 chi-square values). A calibration recorded on clean data of the same rig and
layout has neither problem. Components a calibration lacks (a clean recording without time evidence, say) are
fitted on the sequence and named in :attr:`Calibration.self_fitted`, which the
summary and the report show.

``calibration.json`` is strict JSON: the format tag, where and how it was fitted (``fitted_on``), and per null
its parameters; the CUSUM's clean distribution is kept as an evenly thinned sorted sample (``CUSUM_KEPT``
values), which keeps its p-values to 1 / ``CUSUM_KEPT``.
"""

from __future__ import annotations

import json
import logging
import math
import time
from dataclasses import MISSING, asdict, dataclass, field, fields, replace
from pathlib import Path
from typing import TYPE_CHECKING

import numpy as np

from lidar_fg import __version__
from lidar_fg.errors import InputError
from lidar_fg.integrity.stats import BetaBinomialNull, ChiSquareNull, GapNull, NegBinomialNull, ScaledChi2Null
from lidar_fg.integrity.temporal import TimeCalibration
from lidar_fg.io.outputs import clean_json, flatten, write_summary
from lidar_fg.io.paths import check_same_run

if TYPE_CHECKING:
    from lidar_fg.io.dataset import Dataset

log = logging.getLogger(__name__)

FORMAT = "lidar_fg.calibration/1"
FILE = "calibration.json"
CUSUM_KEPT = 20_000


@dataclass
class Calibration:
    """The nulls fitted on the data (clean frames / clusters, robustly). ``source``: ``"self"`` when fitted on
    the sequence being judged, else the calibration file (:mod:`lidar_fg.integrity.calibration`); ``self_fitted``:
    the components a loaded calibration lacked and that were fitted on the sequence instead."""

    residual_scale: float  # unscaled whitened residual -> chi2(3) units
    global_null: ChiSquareNull | None
    free_null: NegBinomialNull
    missing_null: BetaBinomialNull
    time: TimeCalibration | None
    gap_null: GapNull = field(default_factory=GapNull)
    source: str = "self"
    self_fitted: tuple[str, ...] = ()
    fitted_on: dict = field(default_factory=dict, repr=False)  # a loaded calibration's record of where it was fitted

    def completed(self, fitted: Calibration) -> Calibration:
        """This calibration with the components it lacks (``global_chi2``, ``time``) taken from ``fitted`` (the
        sequence's own fit) and named in ``self_fitted``."""
        missing = []
        g, scale, t = self.global_null, self.residual_scale, self.time
        if g is None and fitted.global_null is not None:  # the null is in units of its own residual scale
            g, scale, missing = fitted.global_null, fitted.residual_scale, [*missing, "global_chi2"]
        if self._lacks_time and fitted.time is not None:
            t, missing = fitted.time, [*missing, "time"]
        return replace(self, global_null=g, residual_scale=scale, time=t, self_fitted=tuple(missing))

    @property
    def _lacks_time(self) -> bool:  # a time null without a CUSUM sample cannot run time_cusum
        return self.time is None or len(self.time.cusum_sim) == 0

    @property
    def incomplete(self) -> bool:
        """A component is missing (no global null, or no time null with a CUSUM sample)."""
        return self.global_null is None or self._lacks_time

    def to_dict(self) -> dict:
        d: dict = {"source": self.source}
        if self.self_fitted:
            d["self_fitted"] = list(self.self_fitted)
        d["residual_scale"] = self.residual_scale
        if self.global_null is not None:
            d["global_chi2"] = {
                "a": self.global_null.a,
                "ell": self.global_null.ell,
                "n_frames": self.global_null.n_fit,
            }
        d["free_space"] = {"mean": self.free_null.mean, "var": self.free_null.var, "n_frames": self.free_null.n_fit}
        m = self.missing_null
        d["missing_return"] = {"p0": m.p0, "rho": m.rho, "n_objects": m.n_fit}
        g = self.gap_null
        d["missing_return"] |= {"gap_odds": g.c, "gap_rho": g.rho, "gap_objects": g.n_fit}
        if self.time is not None:
            d["time_nis"] = {"glr_scale": self.time.glr.scale, "n_frames": self.time.glr.n_fit}
            if self.time.pose_time is not None:
                pt = self.time.pose_time
                d["time_nis"] |= {"pose_time_scale_m2": pt.scale, "pose_time_frames": pt.n_fit}
            d["time_cusum"] = {"n_simulated": len(self.time.cusum_sim), "block_frames": self.time.block_frames}
        return d


def calibration_state(cal: Calibration) -> dict:
    """Everything :func:`calibration_from_state` needs to rebuild ``cal`` (JSON-ready apart from NaN / inf)."""
    d: dict = {
        "residual_scale": cal.residual_scale,
        "global_chi2": None if cal.global_null is None else asdict(cal.global_null),
        "free_space": asdict(cal.free_null),
        "missing_return": asdict(cal.missing_null),
        "gap": asdict(cal.gap_null),
        "time": None,
    }
    t = cal.time
    if t is not None:
        sim = np.asarray(t.cusum_sim, float)
        if len(sim) > CUSUM_KEPT:  # evenly thinned: the empirical distribution to within 1 / CUSUM_KEPT
            sim = sim[np.round(np.linspace(0, len(sim) - 1, CUSUM_KEPT)).astype(int)]
        d["time"] = {
            "glr": asdict(t.glr),
            "pose_time": None if t.pose_time is None else asdict(t.pose_time),
            "cusum_cap": t.cusum_cap,
            "block_frames": t.block_frames,
            "cusum_sim": sim.tolist(),  # unrounded: the sample has atoms at the observed values
        }
    return d


#: per null, the open ranges its parameters must lie in (lower, upper); every value must be finite
_RANGES: dict[type, dict[str, tuple[float, float]]] = {
    ChiSquareNull: {"a": (0, math.inf), "ell": (0, math.inf)},
    NegBinomialNull: {"mean": (0, math.inf), "var": (0, math.inf)},
    BetaBinomialNull: {"p0": (0, 1), "rho": (0, 1)},
    GapNull: {"c": (0, math.inf), "rho": (0, 1)},
    ScaledChi2Null: {"scale": (0, math.inf), "dof": (0, math.inf)},
}


def _number(v: object) -> bool:
    return isinstance(v, int | float) and not isinstance(v, bool) and math.isfinite(v)


def _null(cls, d: object, where: str, path: Path):
    names = {f.name for f in fields(cls)}
    required = {f.name for f in fields(cls) if f.default is MISSING and f.default_factory is MISSING}
    if not isinstance(d, dict) or not required.issubset(d):
        raise InputError(f"calibration entry '{where}' must be an object with {sorted(names)}", path)
    unknown = set(d) - names
    if unknown:
        raise InputError(f"calibration entry '{where}': unknown fields {sorted(unknown)}", path)
    bad = [k for k, v in d.items() if not _number(v)]
    if bad:
        raise InputError(f"calibration entry '{where}': fields {bad} must be finite numbers", path)
    out = [f"{k}={d[k]!r} (must lie in ({lo:g}, {hi:g}))" for k, (lo, hi) in _RANGES[cls].items()
           if k in d and not lo < d[k] < hi]
    if cls is NegBinomialNull and d.get("var", 2) <= d.get("mean", 1):
        out.append(f"var={d['var']!r} <= mean={d['mean']!r} (overdispersed counts: var > mean)")
    if out:
        raise InputError(f"calibration entry '{where}': {'; '.join(out)}", path)
    return cls(**d)


def calibration_from_state(d: dict, path: Path | str = "calibration") -> Calibration:
    """The :class:`Calibration` of :func:`calibration_state`'s output; :class:`InputError` naming ``path`` on a
    missing or malformed entry."""
    path = Path(path)
    for key in ("residual_scale", "free_space", "missing_return", "gap"):
        if key not in d:
            raise InputError(f"calibration has no '{key}' entry", path)
    scale = d["residual_scale"]
    if not _number(scale) or scale <= 0:
        raise InputError(f"calibration 'residual_scale' must be a positive number, got {scale!r}", path)
    time_cal = None
    t = d.get("time")
    if t is not None:
        if not isinstance(t, dict) or "glr" not in t or not isinstance(t.get("cusum_sim"), list):
            raise InputError("calibration entry 'time' must hold 'glr' and a 'cusum_sim' list", path)
        if not all(_number(v) for v in t["cusum_sim"]):
            raise InputError("calibration 'time.cusum_sim' must be a list of finite numbers", path)
        sim = np.asarray(t["cusum_sim"], float)
        if np.any(np.diff(sim) < 0):
            raise InputError("calibration 'time.cusum_sim' must be sorted", path)
        cap, block = t.get("cusum_cap"), t.get("block_frames", 1.0)
        if cap is not None and not (_number(cap) and cap > 0):
            raise InputError(f"calibration 'time.cusum_cap' must be a positive number or null, got {cap!r}", path)
        if not (_number(block) and block >= 1):
            raise InputError(f"calibration 'time.block_frames' must be a number >= 1, got {block!r}", path)
        time_cal = TimeCalibration(
            _null(ScaledChi2Null, t["glr"], "time.glr", path),
            None if t.get("pose_time") is None else _null(ScaledChi2Null, t["pose_time"], "time.pose_time", path),
            sim,
            float("inf") if cap is None else float(cap),
            float(block),
        )
    g = d.get("global_chi2")
    return Calibration(
        float(scale),
        None if g is None else _null(ChiSquareNull, g, "global_chi2", path),
        _null(NegBinomialNull, d["free_space"], "free_space", path),
        _null(BetaBinomialNull, d["missing_return"], "missing_return", path),
        time_cal,
        _null(GapNull, d["gap"], "gap", path),
    )


def save_calibration(out: str | Path, cal: Calibration, fitted_on: dict) -> Path:
    """Write ``OUT/calibration.json`` (atomically); ``fitted_on`` says where and how (dataset, rig, frames,
    config) and is kept as given."""
    path = Path(out) / FILE
    doc = clean_json({"format": FORMAT, "created": time.strftime("%Y-%m-%dT%H:%M:%S%z"), "fitted_on": fitted_on,
                      "nulls": calibration_state(cal)})
    calibration_from_state(doc["nulls"], path)  # never write a calibration that cannot be read back
    return write_summary(path, doc, indent=None)


def _no_constant(name: str) -> float:
    raise ValueError(f"{name} is not JSON")


def load_calibration(path: str | Path) -> tuple[Calibration, dict]:
    """The calibration in ``path`` (a ``calibrate`` output folder or its ``calibration.json``) and its
    ``fitted_on`` record; the calibration's ``source`` is the file."""
    path = Path(path)
    if path.is_dir():
        path = path / FILE
    if not path.is_file():
        raise InputError("calibration file not found", path)
    # a calibrate / detect output folder: its calibration.json must be the last finished run's (the run manifest)
    check_same_run(path.parent, [FILE])
    try:
        doc = json.loads(path.read_text(encoding="utf-8"), parse_constant=_no_constant)
    except (OSError, ValueError) as e:
        raise InputError(f"cannot read the calibration ({e})", path) from None
    if not isinstance(doc, dict):
        raise InputError("a calibration must be a JSON object", path)
    if doc.get("format") != FORMAT:
        raise InputError(f"not a lidar_fg calibration (format {doc.get('format')!r}, expected {FORMAT!r})", path)
    nulls = doc.get("nulls")
    if not isinstance(nulls, dict):
        raise InputError("calibration has no 'nulls' object", path)
    cal = calibration_from_state(nulls, path)
    cal.source = str(path)
    cal.fitted_on = doc.get("fitted_on") if isinstance(doc.get("fitted_on"), dict) else {}
    return cal, cal.fitted_on


def rig_mismatch(fitted_on: dict, rig: dict) -> list[str]:
    """What differs between the rig a calibration was fitted on and ``rig`` (both as :func:`rig_of` gives them)."""
    theirs = fitted_on.get("rig")
    if not isinstance(theirs, dict):
        return ["the calibration does not record its rig"]

    def same(a: object, b: object) -> bool:  # rates of imported recordings are 1 / median(dt): equal to 1 %
        return math.isclose(a, b, rel_tol=1e-2) if _number(a) and _number(b) else a == b

    return [f"{k}: calibrated on {theirs.get(k)!r}, this dataset has {v!r}"
            for k, v in rig.items() if k in theirs and not same(theirs[k], v)]


#: IntegrityConfig fields that choose what runs or how the nulls are fitted, not what a statistic is: a calibration
#: fitted with other values of these still describes the same statistics
NOT_STATISTIC = ("alpha", "tests", "seed", "cusum_sim_frames", "trim_p")
#: settings anywhere in the configuration (by name) that change how fast, not what is computed
SPEED_ONLY = ("num_threads", "workers")


def config_mismatch(fitted_on: dict, detect_config: dict) -> list[str]:
    """The settings that define the tested statistics (the sync, its mode, and the integrity tests' parameters but
    ``NOT_STATISTIC``) in which ``detect_config`` (a ``DetectConfig.to_dict()``) differs from the configuration the
    calibration was fitted with (its ``fitted_on["detect_config"]``): a null fitted on one statistic does not hold
    for another (a different ``cusum_k``, ``residual_cap`` or time-match ``sigma_scale``, say)."""
    origin = fitted_on.get("calibration_fitted_on")  # a calibration passed on by a run judged with it
    theirs = (origin if isinstance(origin, dict) else fitted_on).get("detect_config")
    if not isinstance(theirs, dict):
        return ["the calibration does not record its detect configuration"]
    skip = {f"integrity.{k}" for k in NOT_STATISTIC}
    a, b = flatten(theirs), flatten(json.loads(json.dumps(clean_json(detect_config))))  # as the file holds it
    return [f"{k}: calibrated with {a.get(k)!r}, judged with {b.get(k)!r}" for k in sorted(set(a) | set(b))
            if k not in skip and k.rsplit(".", 1)[-1] not in SPEED_ONLY and a.get(k) != b.get(k)]


def rig_of(ds: Dataset) -> dict:
    """The parts of a dataset's rig that a calibration depends on: scanner models, patterns and rates."""
    return {f"{role}.{attr}": getattr(rec.info, attr) for role, rec in (("reference", ds.reference),
                                                                        ("target", ds.target))
            for attr in ("model", "pattern", "rate_hz")}


def fitted_on(run) -> dict:  # run: an IntegrityRun (detect.py imports this module)
    """Where and how a detect run's nulls were fitted (or where they came from): dataset, rig, frames, config,
    and how many of the run's frames they flagged (near alpha on a clean recording judged by its own nulls)."""
    ds = run.sync.dataset
    verdicts = [r.verdict for r in run.rows]
    judged = [v for v in verdicts if v != "unverifiable"]
    record = {
        "dataset": str(ds.root), "name": ds.name, "rig": rig_of(ds), "frames": len(verdicts),
        "frames_with_verdict": len(judged), "flagged": judged.count("spoofed"), "alpha": run.cfg.integrity.alpha,
        "mode": run.cfg.mode, "nulls_from": run.calibration.source,
        "self_fitted": list(run.calibration.self_fitted), "lidar_fg": __version__, "detect_config": run.cfg.to_dict(),
    }
    if run.calibration.source != "self" and run.calibration.fitted_on:
        # nulls loaded from a calibration: where they were fitted travels on with them (the components fitted on
        # this run's sequence are named in self_fitted)
        record["calibration_fitted_on"] = run.calibration.fitted_on
    return record
