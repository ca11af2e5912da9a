"""Calibration as a product: every null fitted on a clean recording of a rig, saved, and loaded to judge others.

    lidar-fg calibrate CLEAN_DATASET --out CALIB                       # CALIB/calibration.json
    lidar-fg detect DATASET --calibration CALIB --out OUT               # nulls from CALIB, not from DATASET

Without a calibration ``detect`` fits its nulls on the very sequence it judges (self-calibration, the fallback):
an attack that covers much of the sequence then calibrates itself away, and a short sequence fixes a scale only
to tens of percent (a median of 28 chi-square values). A calibration recorded on clean data of the same rig and
layout has neither problem. Components a calibration lacks (a clean recording without time evidence, say) are
fitted on the sequence and named in :attr:`~lidar_fg.integrity.detect.Calibration.self_fitted`, which the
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
from dataclasses import MISSING, asdict, fields
from pathlib import Path

import numpy as np

from lidar_fg.errors import InputError
from lidar_fg.files import write_text_atomic
from lidar_fg.integrity.detect import Calibration
from lidar_fg.integrity.stats import BetaBinomialNull, ChiSquareNull, GapNull, NegBinomialNull, ScaledChi2Null
from lidar_fg.integrity.temporal import TimeCalibration
from lidar_fg.io.outputs import _clean_json
from lidar_fg.io.truth import read_json

log = logging.getLogger(__name__)

FORMAT = "lidar_fg.calibration/1"
FILE = "calibration.json"
CUSUM_KEPT = 20_000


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


def _null(cls, d: object, where: str, path: Path):
    names = {f.name for f in fields(cls)}
    required = {f.name for f in fields(cls) if f.default is MISSING and f.default_factory is MISSING}
    if not isinstance(d, dict) or not required.issubset(d):
        raise InputError(f"calibration entry '{where}' must be an object with {sorted(names)}", path)
    unknown = set(d) - names
    if unknown:
        raise InputError(f"calibration entry '{where}': unknown fields {sorted(unknown)}", path)
    bad = [k for k, v in d.items() if not isinstance(v, int | float) or isinstance(v, bool)]
    if bad:
        raise InputError(f"calibration entry '{where}': fields {bad} must be numbers", path)
    return cls(**d)


def calibration_from_state(d: dict, path: Path | str = "calibration") -> Calibration:
    """The :class:`Calibration` of :func:`calibration_state`'s output; :class:`InputError` naming ``path`` on a
    missing or malformed entry."""
    path = Path(path)
    for key in ("residual_scale", "free_space", "missing_return", "gap"):
        if key not in d:
            raise InputError(f"calibration has no '{key}' entry", path)
    scale = d["residual_scale"]
    if not isinstance(scale, int | float) or not math.isfinite(scale) or scale <= 0:
        raise InputError(f"calibration 'residual_scale' must be a positive number, got {scale!r}", path)
    time_cal = None
    t = d.get("time")
    if t is not None:
        if not isinstance(t, dict) or "glr" not in t or not isinstance(t.get("cusum_sim"), list):
            raise InputError("calibration entry 'time' must hold 'glr' and a 'cusum_sim' list", path)
        sim = np.asarray(t["cusum_sim"], float)
        if sim.ndim != 1 or not np.isfinite(sim).all() or np.any(np.diff(sim) < 0):
            raise InputError("calibration 'time.cusum_sim' must be a sorted list of finite numbers", path)
        cap = t.get("cusum_cap")
        time_cal = TimeCalibration(
            _null(ScaledChi2Null, t["glr"], "time.glr", path),
            None if t.get("pose_time") is None else _null(ScaledChi2Null, t["pose_time"], "time.pose_time", path),
            sim,
            float("inf") if cap is None else float(cap),
            float(t.get("block_frames", 1.0)),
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
    doc = {"format": FORMAT, "created": time.strftime("%Y-%m-%dT%H:%M:%S%z"), "fitted_on": fitted_on,
           "nulls": calibration_state(cal)}
    write_text_atomic(path, json.dumps(_clean_json(doc), allow_nan=False) + "\n")
    return path


def load_calibration(path: str | Path) -> tuple[Calibration, dict]:
    """The calibration in ``path`` (a ``calibrate`` output folder or its ``calibration.json``) and its
    ``fitted_on`` record; the calibration's ``source`` is the file."""
    path = Path(path)
    if path.is_dir():
        path = path / FILE
    doc = read_json(path)
    if doc.get("format") != FORMAT:
        raise InputError(f"not a lidar_fg calibration (format {doc.get('format')!r}, expected {FORMAT!r})", path)
    nulls = doc.get("nulls")
    if not isinstance(nulls, dict):
        raise InputError("calibration has no 'nulls' object", path)
    cal = calibration_from_state(nulls, path)
    cal.source = str(path)
    fitted_on = doc.get("fitted_on") if isinstance(doc.get("fitted_on"), dict) else {}
    return cal, fitted_on


def rig_mismatch(fitted_on: dict, rig: dict) -> list[str]:
    """What differs between the rig a calibration was fitted on and ``rig`` (both as :func:`rig_of` gives them)."""
    theirs = fitted_on.get("rig", {})
    return [f"{k}: calibrated on {theirs.get(k)!r}, this dataset has {v!r}"
            for k, v in rig.items() if k in theirs and theirs[k] != v]


def rig_of(ds) -> dict:
    """The parts of a dataset's rig that a calibration depends on: scanner models, patterns and rates."""
    return {f"{role}.{attr}": getattr(rec.info, attr) for role, rec in (("reference", ds.reference),
                                                                        ("target", ds.target))
            for attr in ("model", "pattern", "rate_hz")}


def fit_calibration(ds, cfg=None, progress: bool = False):
    """Run ``detect`` on the clean recording ``ds`` and return ``(calibration, fitted_on, run)``: the nulls it
    fitted on itself and the record of where and how (dataset, rig, frames, config, and the share of its own frames
    its own nulls flagged, which should be near alpha on clean data)."""
    from lidar_fg import __version__
    from lidar_fg.integrity.detect import detect

    run = detect(ds, cfg, progress=progress)
    verdicts = [r.verdict for r in run.rows]
    judged = [v for v in verdicts if v != "unverifiable"]
    fitted_on = {
        "dataset": str(ds.root), "name": ds.name, "rig": rig_of(ds), "frames": len(verdicts),
        "frames_with_verdict": len(judged), "flagged_by_own_nulls": judged.count("spoofed"),
        "alpha": run.cfg.integrity.alpha, "mode": run.cfg.mode, "lidar_fg": __version__,
        "detect_config": run.cfg.to_dict(),
    }
    if judged and judged.count("spoofed") > 3 * run.cfg.integrity.alpha * len(judged) + 2:
        log.warning("calibration recording %s: its own nulls flag %d of %d frames at alpha %g; is it clean?",
                    ds.root, judged.count("spoofed"), len(judged), run.cfg.integrity.alpha)
    return run.calibration, fitted_on, run
