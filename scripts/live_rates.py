"""Live verdicts against the truth: a recording cut in two as ``lidar-fg bench calibration.*`` does.

    python scripts/live_rates.py SCENARIO SEED [--frames 160] [--calib-frames N] [--work DIR]
                                 [--attack tree:start=110,end=140,distance=12]

The scenario is simulated for ``frames`` target sweeps with the attack; the first ``calib-frames`` (default half;
clean: the attack must lie after them) fit the nulls (``fit_calibration``), and a :class:`~lidar_fg.live.LiveSession`
judges the rest frame by frame. Prints one JSON line: frames flagged among the attacked and the clean ones (alpha
0.01), the tests that flagged clean frames, the sync statuses, the offset RMSE, the push latency (overall and per
tenth of the run) and the process's peak resident memory. docs/live.md, measured.
"""

from __future__ import annotations

import argparse
import collections
import json
import resource
import tempfile
import time
from pathlib import Path

import numpy as np

from lidar_fg.bench.calibration_bench import cut_target
from lidar_fg.integrity import DetectConfig, fit_calibration
from lidar_fg.io import load_dataset
from lidar_fg.live import LiveSession
from lidar_fg.progress import progress
from lidar_fg.sim import simulate


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("scenario")
    ap.add_argument("seed", type=int)
    ap.add_argument("--frames", type=int, default=160)
    ap.add_argument("--calib-frames", type=int, help="clean frames that fit the nulls (default: half)")
    ap.add_argument("--attack", default="tree:start=110,end=140,distance=12")
    ap.add_argument("--work", type=Path, help="keep the datasets here (default: a temporary folder)")
    a = ap.parse_args()
    root = a.work or Path(tempfile.mkdtemp(prefix="live_rates_"))
    full, half = root / "full", a.calib_frames or a.frames // 2
    if not (full / "dataset.json").exists():
        simulate(a.scenario, full, frames=a.frames, seed=a.seed, attacks=[a.attack], progress=False)
    for name, lo, hi in (("calib", 0, half), ("judge", half, a.frames)):
        if not (root / name / "dataset.json").exists():
            cut_target(full, root / name, lo, hi)
    cfg = DetectConfig(mode="online")
    t = time.perf_counter()
    cal = fit_calibration(load_dataset(root / "calib"), cfg)[0]
    t_cal = time.perf_counter() - t
    ds = load_dataset(root / "judge")
    t = time.perf_counter()
    session = LiveSession(ds, cfg, calibration=cal)
    t_build = time.perf_counter() - t
    res = []
    for f in progress(ds.target, len(ds.target), "live"):
        r = session.push(f)
        r.points_sensor = None  # only the rows are scored: keeping every cloud would grow the process
        res.append(r)
    truth = load_dataset(full).truth()
    # the judged half's frames in the whole recording: by stamp (the simulator may drop a frame)
    k = np.searchsorted(truth.frames["stamp"], [r.row.stamp for r in res])
    attacked = np.array([x != "none" for x in truth.attack_frames()["attack"]])[k]
    err = np.array([r.row.offset for r in res]) - np.asarray(truth.frames["offset_true"])[k]
    sigma = np.array([r.row.offset_sigma for r in res])
    v = np.array([r.verdict.verdict for r in res])
    lat = 1e3 * np.array([r.seconds for r in res])
    print(json.dumps({
        "scenario": a.scenario, "seed": a.seed, "frames": len(res), "calibrate_s": round(t_cal, 1),
        "session_build_s": round(t_build, 1), "attacked": int(attacked.sum()),
        "attacked_spoofed": int((v[attacked] == "spoofed").sum()), "clean": int((~attacked).sum()),
        "clean_spoofed": int((v[~attacked] == "spoofed").sum()),
        "clean_unverifiable": int((v[~attacked] == "unverifiable").sum()),
        "clean_spoofed_by_test": dict(collections.Counter(
            r.verdict.test for r, x in zip(res, attacked, strict=True) if not x and r.verdict.verdict == "spoofed")),
        "sync_status": dict(collections.Counter(r.row.status for r in res)),
        "offset_rmse_ms": float(1e3 * np.sqrt(np.nanmean(err**2))),
        "offset_confidently_wrong": int(np.sum(np.abs(err / sigma) > 3)),
        "latency_ms_median": float(np.median(lat)), "latency_ms_p95": float(np.percentile(lat, 95)),
        "latency_ms_median_per_tenth": [round(float(np.median(c)), 1) for c in np.array_split(lat, 10)],
        "peak_rss_mb": resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024,
    }))


if __name__ == "__main__":
    main()
