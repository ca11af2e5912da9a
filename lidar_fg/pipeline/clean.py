"""Stage c (data cleaning): ground and wall planes, ground gap filling on the voxel grid, and the
common processing region of target and reference.

Differences in density and coverage between the two scanners bias matching; cleaning gives both the
same ground (filled where the reference never saw it, e.g. under parked objects or in shadows) and
restricts both to the region both can see.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np
from scipy.interpolate import LinearNDInterpolator
from scipy.spatial import cKDTree

from lidar_fg.config import Config
from lidar_fg.pipeline.preprocess import ransac_plane


@dataclass
class CleanConfig(Config):
    plane_distance: float = 0.08  # RANSAC inlier distance
    plane_iterations: int = 500  # RANSAC hypotheses per plane
    max_planes: int = 8
    min_plane_points: int = 300
    horizontal_tilt_deg: float = 12.0  # a plane this close to horizontal is ground (when lowest) or a roof
    vertical_tilt_deg: float = 12.0  # a plane this close to vertical is a wall
    ground_cell: float = 0.4  # gap-filling grid
    ground_fill_max_gap: float = 4.0  # m; holes wider than this are not filled (not ground)
    region_cell: float = 1.0  # common-region grid
    region_dilate: int = 1  # cells
    seed: int = 0


@dataclass
class Plane:
    kind: str  # "ground" | "wall" | "other"
    normal: np.ndarray
    d: float
    n_inliers: int
    index: np.ndarray = field(repr=False)  # inlier indices into the input points


def fit_planes(points: np.ndarray, cfg: CleanConfig) -> list[Plane]:
    """Sequential RANSAC (:func:`~lidar_fg.pipeline.preprocess.ransac_plane`, seeded): the largest planes, labelled
    ground / wall / other. Not Open3D's ``segment_plane``: its parallel RANSAC gave another ground fill from one
    process to the next on the same data, seed set or not (rooftop seed 202: 2925 or 3799 fill points)."""
    remaining = np.arange(len(points))
    planes: list[Plane] = []
    cos_h = np.cos(np.radians(cfg.horizontal_tilt_deg))
    sin_v = np.sin(np.radians(cfg.vertical_tilt_deg))
    rng = np.random.default_rng(cfg.seed)
    for _ in range(cfg.max_planes):
        if len(remaining) < cfg.min_plane_points:
            break
        P = points[remaining]
        fit = ransac_plane(P, rng, cfg.plane_distance, cfg.plane_iterations, max_tilt_deg=None, orient="origin",
                           min_inliers=cfg.min_plane_points)
        if fit is None:
            break
        n, d = fit
        inl = np.flatnonzero(np.abs(P @ n + d) < cfg.plane_distance)
        if len(inl) < cfg.min_plane_points:
            break
        if n[2] < 0:
            n, d = -n, -d
        kind = "ground" if n[2] >= cos_h else "wall" if abs(n[2]) <= sin_v else "other"
        idx = remaining[inl]
        planes.append(Plane(kind, n, d, len(idx), idx))
        remaining = np.setdiff1d(remaining, idx, assume_unique=True)
    # among horizontal planes only the lowest at each place is ground; higher ones are roofs/tables
    horiz = [p for p in planes if p.kind == "ground"]
    if len(horiz) > 1:
        heights = [np.median(points[p.index, 2]) for p in horiz]
        lowest = min(heights)
        for p, h in zip(horiz, heights, strict=True):
            if h > lowest + 1.0:
                p.kind = "other"
    return planes


def fill_ground(ground_points: np.ndarray, cfg: CleanConfig) -> np.ndarray:
    """Points on empty cells of the ground grid, interpolated (linear) from the observed ground heights.

    Only holes narrower than ``ground_fill_max_gap`` (distance to the nearest observed cell) are filled.
    """
    if len(ground_points) < 10:
        return np.zeros((0, 3))
    c = cfg.ground_cell
    ij = np.floor(ground_points[:, :2] / c).astype(np.int64)
    uij, inv = np.unique(ij, axis=0, return_inverse=True)
    z = np.bincount(inv, ground_points[:, 2]) / np.bincount(inv)
    lo, hi = uij.min(axis=0), uij.max(axis=0)
    gi, gj = np.meshgrid(np.arange(lo[0], hi[0] + 1), np.arange(lo[1], hi[1] + 1), indexing="ij")
    cells = np.column_stack([gi.ravel(), gj.ravel()])
    occupied = np.zeros(gi.shape, bool)
    occupied[uij[:, 0] - lo[0], uij[:, 1] - lo[1]] = True
    empty = cells[~occupied.ravel()]
    if len(empty) == 0:
        return np.zeros((0, 3))
    centers = (empty + 0.5) * c
    dist, _ = cKDTree((uij + 0.5) * c).query(centers)
    empty, centers = empty[dist <= cfg.ground_fill_max_gap], centers[dist <= cfg.ground_fill_max_gap]
    if len(centers) == 0:
        return np.zeros((0, 3))
    zi = LinearNDInterpolator((uij + 0.5) * c, z)(centers)
    ok = np.isfinite(zi)
    return np.column_stack([centers[ok], zi[ok]])


@dataclass
class Region:
    """A 2D occupancy grid of cells in the map frame (the common processing region)."""

    cell: float
    keys: np.ndarray  # sorted packed cell keys

    @staticmethod
    def _keys(xy: np.ndarray, cell: float) -> np.ndarray:
        ij = np.floor(xy / cell).astype(np.int64) + (1 << 30)
        return (ij[:, 0] << 31) | ij[:, 1]

    @classmethod
    def from_points(cls, points: np.ndarray, cell: float, dilate: int = 0) -> Region:
        ij = np.unique(np.floor(points[:, :2] / cell).astype(np.int64), axis=0)
        if dilate and len(ij):
            g = np.arange(-dilate, dilate + 1)
            off = np.stack(np.meshgrid(g, g, indexing="ij"), -1).reshape(-1, 2)
            ij = np.unique((ij[:, None, :] + off[None]).reshape(-1, 2), axis=0)
        return cls(cell, np.sort(cls._keys((ij + 0.5) * cell, cell)))

    def intersect(self, other: Region) -> Region:
        if other.cell != self.cell:
            raise ValueError("regions of different cell sizes")
        return Region(self.cell, np.intersect1d(self.keys, other.keys))

    def contains(self, points: np.ndarray) -> np.ndarray:
        if len(self.keys) == 0:
            return np.zeros(len(points), bool)
        k = self._keys(points[:, :2], self.cell)
        pos = np.minimum(np.searchsorted(self.keys, k), len(self.keys) - 1)
        return self.keys[pos] == k

    @property
    def area(self) -> float:
        return len(self.keys) * self.cell**2


def common_region(ref_points: np.ndarray, tgt_points: np.ndarray, cfg: CleanConfig) -> Region:
    """Cells (map frame) seen by both scanners, dilated by ``region_dilate`` cells on each side first."""
    a = Region.from_points(ref_points, cfg.region_cell, cfg.region_dilate)
    b = Region.from_points(tgt_points, cfg.region_cell, cfg.region_dilate)
    return a.intersect(b)
