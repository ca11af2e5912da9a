"""Stages a-c measured against the simulator's ground truth (``truth/``): moving-point precision and
recall, false moving detections on static structure, rig position error, initial-pose error."""

from __future__ import annotations

import numpy as np

from lidar_fg.geometry import T_from_columns, invert, rotation_angle_deg
from lidar_fg.io.dataset import Dataset
from lidar_fg.pipeline.run import ReferenceModel, TargetInit


def _pct(a: np.ndarray, q: float) -> float:
    return float(np.percentile(a, q)) if len(a) else float("nan")


def _moving_actor_ids(actors: dict, t: float, min_speed: float) -> set[int]:
    """Actors whose speed (3D, so jumpers count) at time ``t`` exceeds ``min_speed``."""
    times, pos = actors["times"], actors["positions"]
    if len(times) < 2:
        return set()
    i = int(np.clip(np.searchsorted(times, t), 1, len(times) - 1))
    v = np.linalg.norm(pos[:, i] - pos[:, i - 1], axis=1) / max(times[i] - times[i - 1], 1e-6)
    return {int(a) for a, s in zip(actors["ids"], v, strict=True) if s > min_speed}


def evaluate_motion(ds: Dataset, ref: ReferenceModel, max_range: float = 30.0, min_speed: float = 0.2) -> dict:
    """Moving-point detection against the truth, for points within ``max_range`` of the reference.

    ``recall``: of the points of actors moving faster than ``min_speed`` (standing/sitting actors are part of
    the static scene while they stay); ``precision``: of the points flagged moving, the share on actors;
    false moving points / false clusters on static structure per frame (all ranges).
    """
    truth = ds.require_truth("motion metrics need the actor tracks")
    rec = ds.reference
    actors = truth.actors()
    kinds = dict(zip(actors["ids"].tolist(), actors["kind"].tolist(), strict=True))
    origin = ref.T_map_sensor[:3, 3]
    tp = fp = fn = 0
    false_pts, false_clusters, per_kind = [], [], {}
    for k, prep in enumerate(ref.frames):
        labels = truth.labels(rec.name, int(rec.stamps_ns[k]))[prep.index]
        near = np.linalg.norm(prep.points - origin, axis=1) <= max_range
        moving_ids = _moving_actor_ids(actors, ref.times[k] + 0.05, min_speed)
        is_moving_actor = np.isin(labels, list(moving_ids)) & (labels > 0)
        pred = ref.moving[k]
        tp += int((is_moving_actor & pred & near).sum())
        fn += int((is_moving_actor & ~pred & near).sum())
        fp += int(((labels == 0) & pred & near).sum())
        false_pts.append(int(((labels == 0) & pred).sum()))
        false_clusters.append(sum(1 for c in ref.clusters[k] if np.mean(labels[c.index] == 0) > 0.5))
        for a in np.unique(labels[is_moving_actor & near]):
            m = (labels == a) & near
            d = per_kind.setdefault(kinds.get(int(a), "unknown"), [0, 0])
            d[0] += int((m & pred).sum())
            d[1] += int(m.sum())
    return {
        "precision": tp / max(tp + fp, 1),
        "recall": tp / max(tp + fn, 1),
        "moving_actor_points_within_range": tp + fn,
        "recall_by_kind": {k: v[0] / max(v[1], 1) for k, v in sorted(per_kind.items())},
        "false_moving_points_per_frame": float(np.mean(false_pts)),
        "false_clusters_per_frame": float(np.mean(false_clusters)),
        "frames": len(ref.frames),
    }


def evaluate_rig(ds: Dataset, ref: ReferenceModel, init: TargetInit) -> dict:
    """Rig found among the reference's clusters: detection rate and 2D centroid error against the truth."""
    truth = ds.require_truth("rig metrics need the actor tracks")
    actors = truth.actors()
    out: dict = {"method": init.method}
    rig_id = int(actors["rig_id"])
    if rig_id < 0 or rig_id not in actors["ids"]:
        return out | {"rig": "none in this scenario"}
    a = int(np.flatnonzero(actors["ids"] == rig_id)[0])
    T_map_world = ref.T_map_world
    pos_world = actors["positions"][a]
    pos_map = pos_world @ T_map_world[:3, :3].T + T_map_world[:3, 3]
    # frames in which the reference really has rig points
    rec = ds.reference
    seen = [
        k
        for k, p in enumerate(ref.frames)
        if (truth.labels(rec.name, int(rec.stamps_ns[k]))[p.index] == rig_id).sum() >= 5
    ]
    found = set()
    errs = []
    if init.rig is not None:
        for c in init.rig.clusters:
            found.add(c.frame)
            true_xy = np.array([np.interp(c.t, actors["times"], pos_map[:, i]) for i in range(2)])
            errs.append(float(np.linalg.norm(c.centroid[:2] - true_xy)))
    errs = np.asarray(errs)
    out.update(
        {
            "frames_rig_visible": len(seen),
            "rig_detection_rate": len(found & set(seen)) / max(len(seen), 1),
            "rig_false_frames": len(found - set(seen)),
            "rig_xy_error_median_m": _pct(errs, 50),
            "rig_xy_error_p95_m": _pct(errs, 95),
        }
    )
    return out


def evaluate_initial_pose(ds: Dataset, ref: ReferenceModel, init: TargetInit) -> dict:
    """Initial target pose against the truth pose at each frame (translation 3D, rotation angle)."""
    tf = ds.require_truth("pose metrics need the true poses").frames
    T_true = T_from_columns(tf)
    T_true_map = ref.T_map_world @ T_true
    E = invert(T_true_map) @ init.T_map_sensor[: len(T_true_map)]
    et = np.linalg.norm(T_true_map[:, :3, 3] - init.T_map_sensor[: len(T_true_map), :3, 3], axis=1)
    er = rotation_angle_deg(E[:, :3, :3])
    return {
        "method": init.method,
        "init_t_error_median_m": _pct(et, 50),
        "init_t_error_p95_m": _pct(et, 95),
        "init_r_error_median_deg": _pct(er, 50),
        "init_r_error_p95_deg": _pct(er, 95),
    }
