"""Time-match errors of a simulated dataset at the true target poses: the similarity's own bias, without the pose.

    python scripts/time_match_bias.py DATASET [--set similarity.time.surface_offset_m=0 ...] [--json OUT]

Stage d only (no smoother): every target frame is registered from its true pose (truth/frames.csv), then the
time similarity's continuous curve is evaluated twice, at the registered pose and at the true pose. Prints one line
per frame and, for each, the median and mean error over the informative matches and how many are more than 3 sigma
off (an honest sigma: about 0.3 %). The persistence filter (which target voxels are structure, not movers) is
built from the registered poses for both. ``--set`` overrides SyncConfig values (as ``SyncConfig.with_overrides``), to
switch one effect at a time; docs/similarity.md, bias budget.
"""

from __future__ import annotations

import argparse
import json
from dataclasses import dataclass, replace
from pathlib import Path

import numpy as np

from lidar_fg.geometry import T_from_columns
from lidar_fg.guarantee.sequence import run_sequence
from lidar_fg.guarantee.time_similarity import TimeSimilarity
from lidar_fg.io import load_dataset
from lidar_fg.pipeline.run import build_reference_model, initialise_target, map_origin
from lidar_fg.sync import SyncConfig


def true_poses_map(ds) -> np.ndarray:
    """(K, 4, 4) true ``T_map_sensor`` of the target frames (the map frame of the reference's model)."""
    return map_origin(ds.reference.info.T_world_sensor) @ T_from_columns(ds.truth().frames)


@dataclass
class AtTruePoses:
    """Stage d of a simulated dataset registered from the true poses, and a time similarity that has seen them."""

    ds: object
    cfg: SyncConfig
    ref: object
    T_true: np.ndarray  # (K, 4, 4) true T_map_sensor
    true_offset: np.ndarray  # (K,) s
    seq: object  # the guarantee's SequenceResult
    sim: TimeSimilarity


def arguments(doc: str) -> argparse.Namespace:
    """``DATASET [--set KEY=VALUE ...] [--json OUT]``, the command line of the bias scripts."""
    ap = argparse.ArgumentParser(description=doc.splitlines()[0])
    ap.add_argument("dataset", type=Path)
    ap.add_argument("--set", action="append", default=[], metavar="KEY=VALUE")
    ap.add_argument("--json", type=Path)
    return ap.parse_args()


def at_true_poses(dataset: Path, overrides: list[str]) -> AtTruePoses:
    """Stages a-c, then every target frame registered from its true pose, the persistence filter fed with them."""
    ds = load_dataset(dataset)
    cfg = SyncConfig().with_overrides(overrides)
    ref = build_reference_model(ds.reference, cfg.pipeline, progress=False)
    init = initialise_target(ref, ds.target, cfg.pipeline)
    rig = init.rig.track_ids if init.rig else None
    T_true = true_poses_map(ds)
    seq = run_sequence(ref, ds.target, T_true, cfg.similarity, modes=(cfg.variant,), rig_track_ids=rig)
    sim = TimeSimilarity(ref, cfg.similarity.time, rig)
    for p in seq.poses:
        sim.observe(p)
    return AtTruePoses(ds, cfg, ref, T_true, np.asarray(ds.truth().frames["offset_true"], float), seq, sim)


def summary(err_ms: np.ndarray, sigma_ms: np.ndarray, informative: np.ndarray) -> dict:
    m = informative & np.isfinite(err_ms) & np.isfinite(sigma_ms)
    e, s = err_ms[m], sigma_ms[m]
    return {"informative": int(m.sum()), "median_ms": float(np.median(e)) if len(e) else None,
            "mean_ms": float(np.mean(e)) if len(e) else None,
            "mad_ms": float(np.median(np.abs(e - np.median(e)))) if len(e) else None,
            "beyond_3_sigma": int(np.sum(np.abs(e / s) > 3))}


def main() -> None:
    a = arguments(__doc__)
    run = at_true_poses(a.dataset, a.set)
    cfg, T_true, true_offset, seq, sim = run.cfg, run.T_true, run.true_offset, run.seq, run.sim
    cols = {k: [] for k in ("reg_err", "reg_sigma", "reg_inf", "true_err", "true_sigma", "true_inf", "pos_err_cm")}
    for k, p in enumerate(seq.poses):
        at_reg = seq.likelihoods[cfg.variant][k]
        at_true = sim.curve(replace(p, T_map_sensor=T_true[k]), cfg.variant)
        row = (1e3 * (at_reg.offset - true_offset[k]), 1e3 * at_reg.sigma, bool(at_reg.informative),
               1e3 * (at_true.offset - true_offset[k]), 1e3 * at_true.sigma, bool(at_true.informative),
               100 * float(np.linalg.norm(p.T_map_sensor[:3, 3] - T_true[k][:3, 3])))
        for c, v in zip(cols, row, strict=True):
            cols[c].append(v)
        print(f"{k:3d} registered: {row[0]:8.1f} ms (sigma {row[1]:6.1f}, informative {row[2]:d}) | true pose: "
              f"{row[3]:8.1f} ms (sigma {row[4]:6.1f}, informative {row[5]:d}) | registration {row[6]:.1f} cm off")
    c = {k: np.asarray(v) for k, v in cols.items()}
    out = {"dataset": str(a.dataset), "overrides": a.set,
           "registered_from_truth": summary(c["reg_err"], c["reg_sigma"], c["reg_inf"]),
           "true_pose": summary(c["true_err"], c["true_sigma"], c["true_inf"])}
    print(json.dumps(out))
    if a.json:
        a.json.write_text(json.dumps(out, indent=1))


if __name__ == "__main__":
    main()
