"""The estimator against the truth of a synthetic sequence (:mod:`lidar_fg.sim.synthetic`): offset and pose
errors and NEES, as the estimation tests and benchmark report them."""

from __future__ import annotations

import gtsam
import numpy as np

from lidar_fg.estimation.estimate import FrameEstimate
from lidar_fg.geometry import invert, rotation_angle_deg
from lidar_fg.sim.synthetic import SyntheticSequence


def evaluate_estimates(estimates: list[FrameEstimate], seq: SyntheticSequence, skip: int = 0,
             mask: np.ndarray | None = None) -> dict:
    """Offset RMSE / p95 (ms), offset NEES, position RMSE (m), rotation RMSE (deg), pose NEES per dof.

    ``skip`` leaves out the first frames (convergence); ``mask`` selects frames further.
    """
    n = len(seq.frames)
    sel = np.zeros(n, dtype=bool)
    sel[skip:] = True
    if mask is not None:
        sel &= mask
    idx = np.flatnonzero(sel)
    off = np.array([estimates[i].offset for i in idx])
    sig = np.array([estimates[i].offset_sigma for i in idx])
    err = off - seq.offset_true[idx]
    pos_err, rot_err, pose_nees = [], [], []
    for i in idx:
        e = estimates[i]
        T_err = invert(e.T_map_sensor) @ seq.T_true[i]
        pos_err.append(np.linalg.norm(T_err[:3, 3]))
        rot_err.append(rotation_angle_deg(T_err[:3, :3]))
        if e.pose_covariance is not None:
            xi = gtsam.Pose3.Logmap(gtsam.Pose3(T_err))
            pose_nees.append(float(xi @ np.linalg.solve(e.pose_covariance, xi)) / 6.0)
    status = [estimates[i].status.value for i in idx]
    return {
        "frames": int(len(idx)),
        "offset_rmse_ms": float(np.sqrt(np.mean(err**2)) * 1e3),
        "offset_p95_ms": float(np.percentile(np.abs(err), 95) * 1e3),
        "offset_nees": float(np.mean((err / sig) ** 2)),
        "offset_sigma_median_ms": float(np.median(sig) * 1e3),
        "position_rmse_m": float(np.sqrt(np.mean(np.square(pos_err)))),
        "rotation_rmse_deg": float(np.sqrt(np.mean(np.square(rot_err)))),
        "pose_nees_per_dof": float(np.mean(pose_nees)) if pose_nees else float("nan"),
        "ok_fraction": status.count("ok") / max(len(status), 1),
    }
