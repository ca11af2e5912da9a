"""Stage a (preprocessing): reference frames to the map frame, voxelisation, range restriction,
target ground detection and horizontal rectification.

Frames
------
* ``world``: the dataset CRS (EPSG:6677-sized coordinates, 1e4-1e5 m).
* ``map``: ``world`` shifted by a fixed origin near the reference (translation only), so that float32
  libraries (Open3D) and small_gicp's 21-bit voxel keys keep millimetre precision. ``T_map_world``.
* ``level``: a target sensor frame rotated so that its ground plane is horizontal (roll/pitch removed,
  yaw kept). ``T_level_sensor``.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from lidar_fg.arrays import unique_keys
from lidar_fg.config import Config
from lidar_fg.geometry import make_T, transform_points
from lidar_fg.pipeline.basemap import voxel_keys
from lidar_fg.types import Frame


@dataclass
class PreprocessConfig(Config):
    """Preprocessing parameters (metres, degrees)."""

    voxel_size: float = 0.1  # representative-point voxel grid; 0 disables
    min_range: float = 1.0  # drops the rig's own body and near-field noise
    max_range: float = 80.0  # range restriction (sparse far points are noise for matching)
    ground_distance: float = 0.08  # RANSAC inlier distance for the ground plane
    ground_max_tilt_deg: float = 30.0  # the ground normal is at most this far from the sensor's z axis
    ground_iterations: int = 200
    ground_sample: int = 4000  # points used by the RANSAC search (refit uses all inliers)
    seed: int = 0


@dataclass
class PreparedFrame:
    """A frame after preprocessing.

    ``points`` are in the output frame (``map`` for a reference, ``level`` for a target); ``index``
    maps them back to the original frame's points (so per-point time and labels follow). A reference's
    prepared frame keeps its kept points' times (``point_t``) and the frame's metadata, not its raw points:
    the reference model holds every sweep, and the raw clouds were two thirds of its memory.
    """

    frame: Frame
    points: np.ndarray
    index: np.ndarray
    T_out_sensor: np.ndarray
    ground: GroundPlane | None = None
    point_t: np.ndarray | None = None  # per kept point: time since the stamp (s); None: from ``frame``

    @property
    def t(self) -> np.ndarray | None:
        if self.point_t is not None:
            return self.point_t
        return None if self.frame.t is None else self.frame.t[self.index]

    def __len__(self) -> int:
        return len(self.points)


@dataclass
class GroundPlane:
    """Plane ``normal . p + d = 0`` in the sensor frame, normal pointing up (towards the sensor)."""

    normal: np.ndarray
    d: float
    n_inliers: int
    rms: float

    @property
    def tilt_deg(self) -> float:
        return float(np.degrees(np.arccos(np.clip(self.normal[2], -1.0, 1.0))))

    @property
    def sensor_height(self) -> float:
        """Height of the sensor origin above the plane."""
        return float(self.d)


def voxel_downsample(points: np.ndarray, voxel: float) -> np.ndarray:
    """Indices of one representative point per voxel (the first in input order), sorted."""
    if voxel <= 0 or len(points) == 0:
        return np.arange(len(points))
    _, idx = unique_keys(voxel_keys(points, voxel), return_index=True)
    return np.sort(idx)


def range_mask(points_sensor: np.ndarray, min_range: float, max_range: float) -> np.ndarray:
    r2 = np.einsum("ij,ij->i", points_sensor, points_sensor)
    return (r2 >= min_range**2) & (r2 <= max_range**2)


def ransac_plane(points: np.ndarray, rng: np.random.Generator, distance: float = 0.08, iterations: int = 200,
                 sample_size: int = 4000, max_tilt_deg: float | None = 30.0, orient: str = "up",
                 hypotheses_from: str = "sample", min_inliers: int = 30) -> tuple[np.ndarray, float] | None:
    """Largest plane ``normal . p + d = 0`` of ``points``: RANSAC on ``iterations`` random triangles scored
    by their inliers (within ``distance``) among ``sample_size`` random points, refit by SVD on all inliers.
    None when no hypothesis is valid or the best has fewer than ``min_inliers`` inliers.

    * ``hypotheses_from``: ``"sample"``: the sample is drawn, then the triangles from it; ``"all"``: the
      triangles are drawn from all points, then the sample;
    * ``orient``: ``"up"``: normals towards +z; ``"origin"``: the origin on the normal's side (``d >= 0``);
    * ``max_tilt_deg``: only hypotheses within this of +z with the origin above them (``orient="up"``; None:
      every hypothesis)."""
    if orient not in ("up", "origin") or (max_tilt_deg is not None and orient != "up"):
        raise ValueError(f"orient {orient!r} with max_tilt_deg {max_tilt_deg!r}: one of 'up', 'origin' (no tilt)")
    if hypotheses_from == "sample":
        sample = points[rng.choice(len(points), min(len(points), sample_size), replace=False)]
        tri = sample[rng.integers(0, len(sample), size=(iterations, 3))]
    elif hypotheses_from == "all":
        tri = points[rng.integers(0, len(points), size=(iterations, 3))]
        sample = points[rng.choice(len(points), min(len(points), sample_size), replace=False)]
    else:
        raise ValueError(f"hypotheses_from {hypotheses_from!r}: one of 'sample', 'all'")
    n = np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0])
    norm = np.linalg.norm(n, axis=1)
    ok = norm > 1e-9
    n = n[ok] / norm[ok, None]
    if orient == "up":
        n *= np.sign(n[:, 2:3] + 1e-12)
    d = -np.einsum("ij,ij->i", n, tri[ok, 0])
    if max_tilt_deg is not None:
        valid = (n[:, 2] >= np.cos(np.radians(max_tilt_deg))) & (d > 0)  # sensor above the plane
        if not valid.any():
            return None
        n, d = n[valid], d[valid]
    dist = np.abs(sample @ n.T + d)  # (S, H)
    best = int(np.argmax((dist < distance).sum(axis=0)))
    inl = np.abs(points @ n[best] + d[best]) < distance
    if inl.sum() < min_inliers:
        return None
    P = points[inl]
    c = P.mean(axis=0)
    normal = np.linalg.svd(P - c, full_matrices=False)[2][2]
    if orient == "up":
        normal *= np.sign(normal[2])
        return normal, -float(normal @ c)
    dd = -float(normal @ c)
    return (-normal, -dd) if dd < 0 else (normal, dd)


def fit_ground_plane(points: np.ndarray, cfg: PreprocessConfig) -> GroundPlane | None:
    """RANSAC for the largest plane below the sensor whose normal is within the tilt limit, refit by SVD
    (:func:`ransac_plane`)."""
    below = points[points[:, 2] < -0.3]
    if len(below) < 50:
        return None
    plane = ransac_plane(below, np.random.default_rng(cfg.seed), cfg.ground_distance, cfg.ground_iterations,
                         cfg.ground_sample, cfg.ground_max_tilt_deg)
    if plane is None:
        return None
    normal, dd = plane
    inl = np.abs(below @ normal + dd) < cfg.ground_distance
    rms = float(np.sqrt(np.mean((below[inl] @ normal + dd) ** 2)))
    return GroundPlane(normal, dd, int(inl.sum()), rms)


def level_rotation(normal: np.ndarray) -> np.ndarray:
    """Smallest rotation R with R @ normal = +z (removes roll and pitch, keeps heading)."""
    z = np.array([0.0, 0.0, 1.0])
    v = np.cross(normal, z)
    s, c = np.linalg.norm(v), float(normal @ z)
    if s < 1e-12:
        return np.eye(3)
    K = np.array([[0, -v[2], v[1]], [v[2], 0, -v[0]], [-v[1], v[0], 0]]) / s
    ang = np.arctan2(s, c)
    return np.eye(3) + np.sin(ang) * K + (1 - np.cos(ang)) * K @ K


def _select(frame: Frame, cfg: PreprocessConfig) -> np.ndarray:
    idx = np.flatnonzero(range_mask(frame.points, cfg.min_range, cfg.max_range))
    return idx[voxel_downsample(frame.points[idx], cfg.voxel_size)]


def preprocess_reference(frame: Frame, T_map_sensor: np.ndarray, cfg: PreprocessConfig) -> PreparedFrame:
    """Reference frame -> map frame with its surveyed pose; range restriction and voxelisation."""
    idx = _select(frame, cfg)
    point_t = None if frame.t is None else frame.t[idx]
    meta = Frame(np.zeros((0, 3)), frame.stamp_ns, frame.scanner, index=frame.index, source=frame.source,
                 n_invalid=frame.n_invalid)  # the raw points are not kept (see PreparedFrame)
    return PreparedFrame(meta, transform_points(T_map_sensor, frame.points[idx]), idx, T_map_sensor, point_t=point_t)


def preprocess_target(frame: Frame, cfg: PreprocessConfig, level: bool = True) -> PreparedFrame:
    """Target frame in its own (levelled) frame: range restriction, voxelisation, ground levelling.

    The target's global pose is unknown here (the paper does not trust it); levelling removes roll and
    pitch from the ground plane so that later search is over yaw and translation only.
    """
    idx = _select(frame, cfg)
    pts = frame.points[idx]
    ground = fit_ground_plane(pts, cfg) if level else None
    T_level_sensor = make_T(level_rotation(ground.normal)) if ground is not None else np.eye(4)
    return PreparedFrame(frame, transform_points(T_level_sensor, pts), idx, T_level_sensor, ground)


def map_origin(T_world_sensor: np.ndarray) -> np.ndarray:
    """``T_map_world``: translation by minus the reference position rounded to 1 m."""
    return make_T(t=-np.round(np.asarray(T_world_sensor)[:3, 3]))
