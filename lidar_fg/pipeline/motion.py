"""Stage b (second half): motion detection against the base map, Euclidean clustering of moving points,
and per-object centroid tracks across reference frames.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np
from scipy.optimize import linear_sum_assignment
from scipy.sparse import coo_matrix
from scipy.sparse.csgraph import connected_components
from scipy.spatial import cKDTree

from lidar_fg.config import Config
from lidar_fg.pipeline.basemap import BaseMap


@dataclass
class MotionConfig(Config):
    cluster_eps: float = 0.5  # m, Euclidean clustering distance near the sensor ...
    cluster_eps_per_m: float = 0.03  # ... growing with range (a spinning scanner's rings spread with distance)
    cluster_eps_max: float = 1.0  # m, upper bound of the range-grown distance
    min_cluster_points: int = 6  # smaller clusters are noise
    max_cluster_extent: float = 8.0  # m; larger "objects" are unmapped structure, not actors
    track_gate: float = 1.5  # m, association gate beyond the constant-velocity prediction
    max_speed: float = 15.0  # m/s, bounds the gate for new tracks
    track_max_gap_s: float = 0.5  # a track not seen for longer ends
    grow_radius: float = 0.3  # m; static-labelled points this close to a moving cluster join it ...
    ground_clearance: float = 0.05  # ... when higher than this above the local ground (feet, wheels)


@dataclass
class Cluster:
    """A moving object in one reference frame (map frame)."""

    frame: int
    t: float
    centroid: np.ndarray
    bbox_min: np.ndarray
    bbox_max: np.ndarray
    index: np.ndarray  # indices into the frame's prepared points
    track: int = -1

    @property
    def n_points(self) -> int:
        return len(self.index)

    @property
    def extent(self) -> float:
        return float(np.max(self.bbox_max - self.bbox_min))


class ClusterSeries:
    """Mixin for objects holding ``clusters`` in time order: their times and centroids."""

    clusters: list[Cluster]

    @property
    def times(self) -> np.ndarray:
        return np.array([c.t for c in self.clusters])

    @property
    def centroids(self) -> np.ndarray:
        return np.array([c.centroid for c in self.clusters]).reshape(-1, 3)


@dataclass
class Track(ClusterSeries):
    id: int
    clusters: list[Cluster] = field(default_factory=list)

    def velocity(self) -> np.ndarray:
        if len(self.clusters) < 2:
            return np.zeros(3)
        a, b = self.clusters[-2], self.clusters[-1]
        return (b.centroid - a.centroid) / max(b.t - a.t, 1e-3)

    def predict(self, t: float) -> np.ndarray:
        last = self.clusters[-1]
        return last.centroid + self.velocity() * (t - last.t)

    def position_at(self, t: float | np.ndarray) -> np.ndarray:
        """Centroid linearly interpolated in time (NaN outside the track's span)."""
        tt, c = self.times, self.centroids
        t = np.asarray(t, float)
        return np.stack([np.interp(t, tt, c[:, a], left=np.nan, right=np.nan) for a in range(3)], -1)


def moving_mask(points_map: np.ndarray, basemap: BaseMap) -> np.ndarray:
    """True for points the base map does not explain (the paper's difference detection)."""
    return ~basemap.static_mask(points_map)


def euclidean_clusters(
    points: np.ndarray,
    eps: float,
    min_points: int,
    ranges: np.ndarray | None = None,
    eps_per_m: float = 0.0,
    eps_max: float = np.inf,
) -> np.ndarray:
    """Cluster label per point (-1 for points in clusters smaller than ``min_points``).

    Two points link when closer than ``min(eps + eps_per_m * range, eps_max)`` (the nearer point's range).
    """
    n = len(points)
    if n == 0:
        return np.zeros(0, np.int64)
    if ranges is None or eps_per_m <= 0:
        pairs = cKDTree(points).query_pairs(eps, output_type="ndarray")
    else:
        reach = np.minimum(eps + eps_per_m * ranges, max(eps, eps_max))
        pairs = cKDTree(points).query_pairs(float(reach.max()), output_type="ndarray")
        d = np.linalg.norm(points[pairs[:, 0]] - points[pairs[:, 1]], axis=1)
        pairs = pairs[d <= np.minimum(reach[pairs[:, 0]], reach[pairs[:, 1]])]
    g = coo_matrix((np.ones(len(pairs)), (pairs[:, 0], pairs[:, 1])), shape=(n, n))
    _, labels = connected_components(g, directed=False)
    sizes = np.bincount(labels)
    big = np.flatnonzero(sizes >= min_points)
    big = big[np.argsort(-sizes[big], kind="stable")]  # label 0 is the largest cluster
    remap = np.full(len(sizes), -1, np.int64)
    remap[big] = np.arange(len(big))
    return remap[labels]


def detect_objects(
    points_map: np.ndarray,
    basemap: BaseMap,
    frame: int,
    t: float,
    cfg: MotionConfig,
    point_times: np.ndarray | None = None,
    origin: np.ndarray | None = None,
) -> tuple[np.ndarray, list[Cluster]]:
    """Moving mask and the clusters of moving points of one reference frame.

    A cluster's time is the mean of its points' times when ``point_times`` (absolute, reference clock)
    are given (a sweep lasts 100 ms; the object was seen at its own instant), else the frame time ``t``.
    ``origin`` (the sensor position) makes the clustering distance grow with range.
    """
    moving = moving_mask(points_map, basemap)
    idx = np.flatnonzero(moving)
    ranges = None if origin is None else np.linalg.norm(points_map[idx] - origin, axis=1)
    labels = euclidean_clusters(
        points_map[idx], cfg.cluster_eps, cfg.min_cluster_points, ranges, cfg.cluster_eps_per_m, cfg.cluster_eps_max
    )
    keep = labels >= 0
    if cfg.grow_radius > 0 and keep.any():
        idx, labels = _grow(points_map, idx[keep], labels[keep], moving, basemap, cfg)
    moving = np.zeros(len(points_map), bool)
    clusters = []
    for k in range(labels.max() + 1 if len(labels) else 0):
        sel = idx[labels == k]
        p = points_map[sel]
        tc = float(point_times[sel].mean()) if point_times is not None else t
        c = Cluster(frame, tc, p.mean(axis=0), p.min(axis=0), p.max(axis=0), sel)
        if c.extent <= cfg.max_cluster_extent:
            clusters.append(c)
            moving[sel] = True
    return moving, clusters


def _grow(points, idx, labels, moving, basemap: BaseMap, cfg: MotionConfig) -> tuple[np.ndarray, np.ndarray]:
    """Add to each cluster the static-labelled points next to it that stand clear of the ground.

    The neighbour test cannot tell a foot from the ground it stands on; this recovers those points.
    """
    cand = np.flatnonzero(~moving)
    lo, hi = points[idx].min(axis=0) - cfg.grow_radius, points[idx].max(axis=0) + cfg.grow_radius
    cand = cand[np.all((points[cand] >= lo) & (points[cand] <= hi), axis=1)]
    if len(cand) == 0 or basemap.ground is None:
        return idx, labels
    g = basemap.ground.height_at(points[cand])
    cand = cand[np.isfinite(g) & (points[cand, 2] - g > cfg.ground_clearance)]
    if len(cand) == 0:
        return idx, labels
    d, nn = cKDTree(points[idx]).query(points[cand], distance_upper_bound=cfg.grow_radius)
    ok = np.isfinite(d)
    return np.concatenate([idx, cand[ok]]), np.concatenate([labels, labels[nn[ok]]])


class ObjectTracker:
    """Associates clusters across reference frames (constant-velocity prediction + Hungarian matching)."""

    def __init__(self, cfg: MotionConfig | None = None):
        self.cfg = cfg or MotionConfig()
        self.tracks: list[Track] = []
        self._active: list[Track] = []

    def update(self, clusters: list[Cluster], t: float) -> None:
        cfg = self.cfg
        self._active = [tr for tr in self._active if t - tr.clusters[-1].t <= cfg.track_max_gap_s]
        assigned = set()
        if self._active and clusters:
            pred = np.array([tr.predict(t) for tr in self._active])
            obs = np.array([c.centroid for c in clusters])
            cost = np.linalg.norm(pred[:, None, :2] - obs[None, :, :2], axis=2)
            gate = np.array(
                [
                    cfg.track_gate + (0 if len(tr.clusters) > 1 else cfg.max_speed * (t - tr.clusters[-1].t))
                    for tr in self._active
                ]
            )
            rows, cols = linear_sum_assignment(np.where(cost <= gate[:, None], cost, 1e6))
            for r, c in zip(rows, cols, strict=True):
                if cost[r, c] <= gate[r]:
                    clusters[c].track = self._active[r].id
                    self._active[r].clusters.append(clusters[c])
                    assigned.add(c)
        for i, c in enumerate(clusters):
            if i not in assigned:
                tr = Track(len(self.tracks), [c])
                c.track = tr.id
                self.tracks.append(tr)
                self._active.append(tr)
