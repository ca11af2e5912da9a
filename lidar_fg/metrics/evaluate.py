"""``lidar-fg eval DATASET OUT``: sync (and detect) outputs against the dataset's truth (``docs/sync.md``).

Everything is recomputed from ``OUT/sync.csv`` (plus ``OUT/estimates.npz`` for pose NEES) and
``DATASET/truth/``: offset RMSE / p95 after convergence, frames to converge, correct frame assignment,
translation and rotation RMSE, NEES of offset and pose.
"""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np

from lidar_fg.errors import InputError
from lidar_fg.geometry import T_from_columns, T_from_xyz_quat, invert, rotation_angle_deg
from lidar_fg.guarantee.sequence import nearest_frame
from lidar_fg.io.dataset import Dataset, load_dataset
from lidar_fg.io.outputs import read_sync_csv, write_summary
from lidar_fg.io.paths import check_same_run
from lidar_fg.metrics.integrity import evaluate_integrity, format_integrity

CONVERGED_MS = 10.0  # a frame is converged when its offset error stays below this from then on


def _stats(a: np.ndarray) -> dict[str, float]:
    a = a[np.isfinite(a)]
    if not len(a):
        return {"rmse": float("nan"), "median_abs": float("nan"), "p95_abs": float("nan"), "n": 0}
    return {
        "rmse": float(np.sqrt(np.mean(a**2))),
        "median_abs": float(np.median(np.abs(a))),
        "p95_abs": float(np.percentile(np.abs(a), 95)),
        "n": int(len(a)),
    }


def evaluate_run(dataset: str | Path, out: str | Path, target: str | None = None) -> dict:
    """Metrics of one sync run against ground truth; of every target's (``OUT/<target>/``, against
    ``truth/<target>/``) when the run synchronised several (:func:`evaluate_targets`)."""
    ds = load_dataset(dataset)
    out = Path(out)
    if target is None and len(ds.targets) > 1:
        if not (out / "sync.csv").is_file():
            return evaluate_targets(ds, out)
        target = _run_target(out)  # `sync --target NAME` of a dataset with several: the flat layout
    if target is not None or len(ds.targets) > 1:
        ds = ds.select(target)
    truth = ds.require_truth("only simulated or attacked datasets can be evaluated")
    rows = read_sync_csv(out / "sync.csv")
    tf = truth.frames
    if "offset_true" not in tf:  # e.g. an attacked real recording: attack truth only
        if not (out / "integrity.csv").is_file():
            raise InputError("the truth holds no clock offsets or poses (truth/frames.csv with offset_true), only "
                             "attack truth, and the output has no integrity.csv: nothing to score", ds.root / "truth")
        res = {"dataset": str(ds.root), "out": str(out), "frames": len(rows["frame"]), "sync_truth": False,
               "integrity": evaluate_integrity(ds, out)}
        write_summary(out / "eval.json", res)
        return res
    n = len(tf["frame"])
    if len(rows["frame"]) != n:
        raise InputError(f"{len(rows['frame'])} rows for {n} target frames in the truth", out / "sync.csv")
    err = rows["offset"] - tf["offset_true"]
    sig = rows["offset_sigma"]
    bad = ~np.isfinite(err) | (np.abs(err) * 1e3 >= CONVERGED_MS)
    converge = int(np.flatnonzero(bad).max() + 1) if bad.any() else 0
    conv = np.arange(n) >= converge
    ref_t = truth.reference_frames()["t_true"]
    assigned = nearest_frame(ref_t, rows["t_est"]) == nearest_frame(ref_t, tf["t_true"])
    ok = np.array([s == "ok" for s in rows["status"]])
    T_true = T_from_columns(tf)
    xyz = np.column_stack([rows["x"], rows["y"], rows["z"]])
    q = np.column_stack([rows["qx"], rows["qy"], rows["qz"], rows["qw"]])
    has_pose = np.isfinite(xyz).all(1) & np.isfinite(q).all(1)
    et = np.full(n, np.nan)
    er = np.full(n, np.nan)
    nees_pose = np.full(n, np.nan)
    if has_pose.any():
        T_est = T_from_xyz_quat(xyz[has_pose], q[has_pose]).reshape(-1, 4, 4)
        et[has_pose] = np.linalg.norm(T_est[:, :3, 3] - T_true[has_pose, :3, 3], axis=1)
        E = invert(T_true[has_pose]) @ T_est
        er[has_pose] = rotation_angle_deg(E[:, :3, :3])
        cov_path = out / "estimates.npz"
        if cov_path.is_file():
            from scipy.spatial.transform import Rotation

            with np.load(cov_path) as d:
                cov = d["pose_covariance"][has_pose]
            # error in the body tangent [rot, trans] of the estimate (right perturbation): T_true = T_est exp(xi)
            D = invert(T_est) @ T_true[has_pose]
            xi = np.column_stack([Rotation.from_matrix(D[:, :3, :3]).as_rotvec(), D[:, :3, 3]])
            good = np.isfinite(cov).all(axis=(1, 2))
            vals = np.full(len(xi), np.nan)
            for i in np.flatnonzero(good):
                vals[i] = xi[i] @ np.linalg.solve(cov[i], xi[i]) / 6.0
            nees_pose[has_pose] = vals
    nees_off = (err / sig) ** 2
    res = {
        "dataset": str(ds.root),
        "out": str(out),
        "target": ds.target.name,
        "frames": n,
        "frames_to_converge": converge,
        "offset_ms_after_convergence": {k: v * (1e3 if k != "n" else 1) for k, v in _stats(err[conv]).items()},
        "offset_ms_all_frames": {k: v * (1e3 if k != "n" else 1) for k, v in _stats(err).items()},
        "frame_assignment_rate": float(assigned.mean()),
        "frame_assignment_rate_ok_frames": float(assigned[ok].mean()) if ok.any() else float("nan"),
        "status_ok_fraction": float(ok.mean()),
        "translation_m": _stats(et),
        "rotation_deg": _stats(er),
        "nees_offset_mean": float(np.nanmean(nees_off[conv])) if np.isfinite(nees_off[conv]).any() else float("nan"),
        "nees_offset_all_frames": float(np.nanmean(nees_off)) if np.isfinite(nees_off).any() else float("nan"),
        "nees_pose_per_dof_mean": float(np.nanmean(nees_pose)) if np.isfinite(nees_pose).any() else float("nan"),
    }
    if (out / "integrity.csv").is_file():  # a detect run: the integrity metrics too
        res["integrity"] = evaluate_integrity(ds, out)
    write_summary(out / "eval.json", res)
    return res


def _run_target(out: Path) -> str | None:
    """The target a sync / detect output folder was written for (its summary.json), or None."""
    try:
        target = json.loads((out / "summary.json").read_text()).get("target")
    except (OSError, ValueError, AttributeError):
        return None
    return target if isinstance(target, str) else None


def evaluate_targets(ds: Dataset, out: Path) -> dict:
    """:func:`evaluate_run` of each target's folder ``OUT/<target>/`` that the last run in ``OUT`` wrote (its
    summary.json); the median and worst target next to each other (offset RMSE, ms) in ``OUT/eval.json``."""
    marker = check_same_run(out, ["summary.json"])
    try:
        names = json.loads((out / "summary.json").read_text())["targets"]
    except (OSError, ValueError, KeyError, TypeError):
        raise InputError("no sync.csv, and no summary.json listing the targets of a run with several: not a sync "
                         "or detect output", out) from None
    if marker is not None:  # the run's manifest lists the target folders it wrote
        names = [n for n in names if n in marker["files"]]
    missing = [n for n in names if not (out / n / "sync.csv").is_file()]
    per = {n: evaluate_run(ds.root, out / n, n) for n in names if n not in missing}
    if not per:
        raise InputError(f"none of the run's targets ({', '.join(names)}) has a sync.csv", out)

    def spread(key: str) -> dict:
        v = {n: r[key]["rmse"] for n, r in per.items() if key in r}
        finite = {n: x for n, x in v.items() if np.isfinite(x)}
        worst = max(finite, key=finite.get) if finite else None
        return {"median": float(np.median(list(finite.values()))) if finite else float("nan"),
                "worst": finite.get(worst, float("nan")), "worst_target": worst,
                "targets_without_frames": sorted(set(v) - set(finite))}

    res = {"dataset": str(ds.root), "out": str(out), "targets": per, "missing_targets": missing,
           "offset_rmse_ms": spread("offset_ms_after_convergence"), "offset_rmse_ms_all_frames":
           spread("offset_ms_all_frames"), "frames": int(sum(r["frames"] for r in per.values()))}
    write_summary(out / "eval.json", res)
    return res


def format_eval(res: dict) -> str:
    """The text ``lidar-fg eval`` prints for the result of :func:`evaluate_run`."""
    if "targets" in res:
        o, a = res["offset_rmse_ms"], res["offset_rmse_ms_all_frames"]
        lines = [f"{len(res['targets'])} targets, {res['frames']} frames; offset RMSE after convergence: median "
                 f"{o['median']:.2f} ms, worst {o['worst']:.2f} ms ({o['worst_target']}); all frames: median "
                 f"{a['median']:.2f} ms, worst {a['worst']:.2f} ms ({a['worst_target']})"]
        if o["targets_without_frames"]:
            lines.append(f"  never converged (offset error >= {CONVERGED_MS:g} ms at the last frame): "
                         + ", ".join(o["targets_without_frames"]))
        if res["missing_targets"]:
            lines.append(f"  no output for: {', '.join(res['missing_targets'])}")
        for name, r in res["targets"].items():
            lines.append(f"[{name}]\n  " + format_eval(r).replace("\n", "\n  "))
        return "\n".join(lines)
    text = (_format_sync(res) if res.get("sync_truth", True) else
            f"frames {res['frames']}: no clock-offset or pose truth (attack truth only), sync metrics skipped")
    if "integrity" in res:
        text += "\n" + format_integrity(res["integrity"])
    return text


def _format_sync(res: dict) -> str:
    o, a = res["offset_ms_after_convergence"], res["offset_ms_all_frames"]
    never = res["frames_to_converge"] >= res["frames"]
    converged = [] if never else [
        f"offset after convergence: RMSE {o['rmse']:.2f} ms, median |e| {o['median_abs']:.2f} ms, "
        f"p95 {o['p95_abs']:.2f} ms (n={o['n']}), NEES {res['nees_offset_mean']:.2f}"]
    return "\n".join(
        [
            f"frames {res['frames']}, " + (f"never converged (offset error >= {CONVERGED_MS:g} ms at the last frame)"
                                           if never else f"converged after {res['frames_to_converge']} frames"),
            f"offset over all frames: RMSE {a['rmse']:.2f} ms, median |e| {a['median_abs']:.2f} ms, "
            f"p95 {a['p95_abs']:.2f} ms, NEES {res.get('nees_offset_all_frames', float('nan')):.2f} (1 = honest)",
            *converged,
            f"frame assignment: {res['frame_assignment_rate']:.1%} of all frames "
            f"({res['frame_assignment_rate_ok_frames']:.1%} of status-ok frames, {res['status_ok_fraction']:.0%} ok)",
            f"position RMSE {res['translation_m']['rmse'] * 100:.2f} cm, "
            f"rotation RMSE {res['rotation_deg']['rmse']:.3f} deg",
            f"pose NEES {res['nees_pose_per_dof_mean']:.2f} per dof (1 = honest)",
        ]
    )
