"""Detect on a clean simulated city with every reference judging against the first reference alone judging.

    python scripts/fleet_detect_references.py CITY_DATASET [--cache RUNS.pkl] [--out RESULT.json]

CITY_DATASET: a folder made by ``lidar-fg simulate city`` (for example ``--seed 1001 --frames 40``). Every target
is synchronised offline once (``--cache`` keeps those runs between invocations); then ``detect`` runs on each
target twice on the same sync run: with all references (each frame judged by the reference that observes the
most of it) and with the first reference alone (its neighbours removed from the model). Prints per target the
verdicts, the frames each reference judged, the median number of observed points per frame, the reference
objects and free-space clusters tested, the tests that flagged and the spatial-evidence time; then the totals.
The city is clean, so every ``spoofed`` verdict is a false alarm.
"""

from __future__ import annotations

import argparse
import json
import pickle
import time
from pathlib import Path

import numpy as np

from lidar_fg.fleet import synchronise_targets
from lidar_fg.integrity import DetectConfig
from lidar_fg.integrity.detect import detect
from lidar_fg.io.dataset import load_dataset


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("dataset", type=Path)
    ap.add_argument("--cache", type=Path, help="pickle of the sync runs (written if absent, read if present)")
    ap.add_argument("--out", type=Path, help="write the results as JSON here")
    args = ap.parse_args()
    ds = load_dataset(args.dataset)
    if args.cache is not None and args.cache.is_file():
        runs = pickle.loads(args.cache.read_bytes())
    else:
        runs = synchronise_targets(ds, mode="offline", keep_details=True)
        if args.cache is not None:
            args.cache.write_bytes(pickle.dumps(runs, protocol=pickle.HIGHEST_PROTOCOL))
    cfg = DetectConfig()
    results: dict = {"per_target": {}, "total": {}}
    for name, run in runs.items():
        for variant in ("all", "first"):
            neighbours = run.reference.neighbours
            if variant == "first":
                run.reference.neighbours = []
            try:
                det = detect(ds.select(name), cfg, sync_run=run)
            finally:
                run.reference.neighbours = neighbours
            ok = [e for e in det.evidence if e.ok]
            observed = [e.n_verifiable + e.n_supported for e in ok]
            verdicts = [r.verdict for r in det.rows]
            s = det.summary()
            r = {"counts": s["counts"], "judged_by_reference": s["frames_judged_by_reference"],
                 "observed_points_median": float(np.median(observed)) if observed else 0.0,
                 "objects_tested": sum(len(e.objects) for e in ok), "clusters_tested": sum(len(e.clusters) for e in ok),
                 "flagged_by_test": {k: v for k, v in s["frames_flagged_by_test"].items() if v},
                 "evidence_s": s["timings_ms"]["evidence.spatial"]["total_ms"] / 1e3}
            results["per_target"].setdefault(name, {})[variant] = r
            t = results["total"].setdefault(variant, {"frames": 0, "spoofed": 0, "unverifiable": 0, "objects": 0,
                                                      "clusters": 0, "evidence_s": 0.0})
            t["frames"] += len(verdicts)
            t["spoofed"] += verdicts.count("spoofed")
            t["unverifiable"] += verdicts.count("unverifiable")
            t["objects"] += r["objects_tested"]
            t["clusters"] += r["clusters_tested"]
            t["evidence_s"] += r["evidence_s"]
            print(f"{name:10s} {variant:5s} {json.dumps(r)}", flush=True)
    print("total", json.dumps(results["total"]))
    if args.out is not None:
        args.out.write_text(json.dumps(results, indent=1))


if __name__ == "__main__":
    t0 = time.perf_counter()
    main()
    print(f"{time.perf_counter() - t0:.0f} s")
