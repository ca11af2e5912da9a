"""Constant-velocity motion of a sweep: twists from poses, deskewing, and the viewpoint push-back of
dynamic points (stage d, see ``docs/similarity.md``)."""

from __future__ import annotations

import numpy as np
from scipy.spatial.transform import Rotation

from lidar_fg.geometry import invert, orthonormalised


def twist_between(T_a: np.ndarray, T_b: np.ndarray, dt: float) -> np.ndarray:
    """Body twist [omega (rad/s), v (m/s)] in frame a, first order: ``T_b ~ T_a exp(dt * twist)``."""
    D = invert(T_a) @ T_b
    w = Rotation.from_matrix(D[:3, :3]).as_rotvec()
    return np.concatenate([w, D[:3, 3]]) / max(dt, 1e-6)


def predict_next(T_a: np.ndarray, T_b: np.ndarray, dt: float) -> tuple[np.ndarray, np.ndarray]:
    """The pose after ``T_b`` by the motion from ``T_a`` to ``T_b`` (equal spacing), and that motion's body twist
    (``dt``: the seconds between a and b). Re-orthonormalised: the registration composes its result onto this
    guess, and the scale error of b a^-1 b grows x2.4 per frame (on the fixed playground target det(R) reached 0.94
    by frame 38 and the online run diverged, poses ~1e29)."""
    return orthonormalised(T_b @ (invert(T_a) @ T_b)), twist_between(T_a, T_b, dt)


def deskew(points_sensor: np.ndarray, t: np.ndarray, twist: np.ndarray) -> np.ndarray:
    """Points measured at their own times ``t`` -> the sensor frame at ``t = 0`` (constant twist)."""
    R = Rotation.from_rotvec(np.outer(t, twist[:3])).as_matrix()
    return np.einsum("nij,nj->ni", R, points_sensor) + np.outer(t, twist[3:])


def twists_from_poses(T_map_sensor: np.ndarray, stamps: np.ndarray) -> np.ndarray:
    """(K, 6) constant-velocity twists of a pose sequence (central differences; zeros for one pose)."""
    K = len(T_map_sensor)
    out = np.zeros((K, 6))
    for k in range(K):
        a, b = max(k - 1, 0), min(k + 1, K - 1)
        if b > a:
            # twist of the interval [a, b], expressed in frame k (first order)
            xi = twist_between(T_map_sensor[a], T_map_sensor[b], stamps[b] - stamps[a])
            Rk = T_map_sensor[k][:3, :3].T @ T_map_sensor[a][:3, :3]
            out[k] = np.concatenate([Rk @ xi[:3], Rk @ xi[3:]])
    return out


def push_back(points: np.ndarray, origin: np.ndarray, offset: float) -> np.ndarray:
    """Move points ``offset`` further from ``origin`` along their horizontal viewing direction."""
    if offset == 0 or len(points) == 0:
        return points
    d = points[:, :2] - origin[:2]
    n = np.linalg.norm(d, axis=1, keepdims=True)
    out = points.copy()
    out[:, :2] += offset * d / np.maximum(n, 1e-6)
    return out
