"""Small SE(3) helpers on 4x4 numpy matrices (quaternions in x, y, z, w order as TUM uses)."""

from __future__ import annotations

from collections.abc import Mapping
from functools import lru_cache

import numpy as np
from scipy.spatial.transform import Rotation


def make_T(R: np.ndarray | None = None, t: np.ndarray | None = None) -> np.ndarray:
    """A 4x4 transform from a 3x3 rotation and a translation (identity where omitted)."""
    T = np.eye(4)
    if R is not None:
        T[:3, :3] = R
    if t is not None:
        T[:3, 3] = np.asarray(t, dtype=np.float64).reshape(3)
    return T


def T_from_xyz_quat(xyz: np.ndarray, quat_xyzw: np.ndarray) -> np.ndarray:
    """(N, 3) positions + (N, 4) quaternions -> (N, 4, 4) transforms (also accepts single poses)."""
    xyz = np.asarray(xyz, dtype=np.float64)
    q = np.asarray(quat_xyzw, dtype=np.float64)
    single = xyz.ndim == 1
    xyz, q = xyz.reshape(-1, 3), q.reshape(-1, 4)
    T = np.tile(np.eye(4), (len(xyz), 1, 1))
    T[:, :3, :3] = Rotation.from_quat(q).as_matrix()
    T[:, :3, 3] = xyz
    return T[0] if single else T


POSE_COLUMNS = ("x", "y", "z", "qx", "qy", "qz", "qw")


def T_from_columns(cols: Mapping[str, np.ndarray]) -> np.ndarray:
    """(N, 4, 4) transforms from the pose columns ``x, y, z, qx, qy, qz, qw`` of a table (sync.csv, truth)."""
    xyz = np.column_stack([cols["x"], cols["y"], cols["z"]])
    return T_from_xyz_quat(xyz, np.column_stack([cols["qx"], cols["qy"], cols["qz"], cols["qw"]])).reshape(-1, 4, 4)


def xyz_quat_from_T(T: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(N, 4, 4) or (4, 4) transforms -> positions and x, y, z, w quaternions (w >= 0)."""
    T = np.asarray(T, dtype=np.float64)
    single = T.ndim == 2
    T = T.reshape(-1, 4, 4)
    q = Rotation.from_matrix(T[:, :3, :3]).as_quat()
    q[q[:, 3] < 0] *= -1
    xyz = T[:, :3, 3].copy()
    return (xyz[0], q[0]) if single else (xyz, q)


def T_from_rpy(roll: float, pitch: float, yaw: float, t: np.ndarray | None = None, degrees: bool = False) -> np.ndarray:
    """Transform from intrinsic Z-Y-X (yaw, pitch, roll) angles, the AHRS convention."""
    R = Rotation.from_euler("ZYX", [yaw, pitch, roll], degrees=degrees).as_matrix()
    return make_T(R, t)


def rpy_from_T(T: np.ndarray, degrees: bool = False) -> np.ndarray:
    """(roll, pitch, yaw) of a transform's rotation, the inverse of :func:`T_from_rpy`."""
    yaw, pitch, roll = Rotation.from_matrix(np.asarray(T)[..., :3, :3]).as_euler("ZYX", degrees=degrees).T
    return np.stack([roll, pitch, yaw], axis=-1)


def invert(T: np.ndarray) -> np.ndarray:
    """Inverse of a rigid transform (or a stack of them)."""
    T = np.asarray(T, dtype=np.float64)
    out = np.zeros_like(T)
    R = T[..., :3, :3]
    Rt = np.swapaxes(R, -1, -2)
    out[..., :3, :3] = Rt
    out[..., :3, 3] = -np.einsum("...ij,...j->...i", Rt, T[..., :3, 3])
    out[..., 3, 3] = 1.0
    return out


def transform_points(T_a_b: np.ndarray, points_b: np.ndarray) -> np.ndarray:
    """Map (N, 3) points from frame b to frame a."""
    T_a_b = np.asarray(T_a_b, dtype=np.float64)
    return points_b @ T_a_b[:3, :3].T + T_a_b[:3, 3]


def rotation_angle_deg(R: np.ndarray) -> float | np.ndarray:
    """Rotation angle(s) of (..., 3, 3) rotation matrices, degrees."""
    R = np.asarray(R)
    tr = np.trace(R, axis1=-2, axis2=-1)
    return np.degrees(np.arccos(np.clip((tr - 1.0) / 2.0, -1.0, 1.0)))


def orthonormalised(T: np.ndarray) -> np.ndarray:
    """``T`` with its rotation projected onto SO(3) (SVD); composed estimates drift off it."""
    U, _, Vt = np.linalg.svd(np.asarray(T)[:3, :3])
    out = np.array(T, dtype=np.float64, copy=True)
    out[:3, :3] = U @ np.diag([1.0, 1.0, np.sign(np.linalg.det(U @ Vt))]) @ Vt
    return out


def rot_z(yaw: float) -> np.ndarray:
    """3x3 rotation by ``yaw`` (rad) about z."""
    c, s = np.cos(yaw), np.sin(yaw)
    return np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])


def heading(T: np.ndarray) -> float:
    """Yaw (rad) of the +x axis of ``T``'s rotation projected on the horizontal plane."""
    return float(np.arctan2(T[1, 0], T[0, 0]))


@lru_cache(maxsize=8)
def unit_sphere(resolution: int) -> tuple[np.ndarray, np.ndarray]:
    """Vertices (V, 3) and triangles (F, 3) of Open3D's unit UV sphere at ``resolution``."""
    import open3d as o3d

    m = o3d.geometry.TriangleMesh.create_sphere(radius=1.0, resolution=resolution)
    return np.asarray(m.vertices, dtype=np.float64), np.asarray(m.triangles, dtype=np.int64)
