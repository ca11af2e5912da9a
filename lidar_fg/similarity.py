"""Paper stage d: position guarantee (G-ICP against the reference base map, frame-to-frame relative poses)
and time guarantee (spatiotemporal similarity of the dynamic part of the scene -> a likelihood over the
target's clock offset).

    map_cloud = prepare_map(ref, cfg)                                  # once
    pose = register_target_frame(map_cloud, frame, T_map_sensor_init, cfg, twist)
    rel = register_relative(prev_pose, pose, cfg)                       # T_prev_curr + information
    sim = TimeSimilarity(ref, cfg, rig_track_ids=init.rig.track_ids)
    lik = sim.offset_likelihood(pose)                                   # OffsetLikelihood

Times. A stamp marks the start of a sweep (docs/simulator.md); target point ``i`` was measured at
``stamp + offset + t_i`` on the reference clock, a reference point ``j`` of frame ``k`` at ``times[k] + t_j``.
The pose of a registered target frame is ``T_map_sensor`` at the stamp instant (the sweep is deskewed
to its start with a constant-velocity twist).

Score. For a candidate offset ``d`` the reference's moving points are brought to the target's instants
(``frame`` variant: the reference frame as it is, candidate ``d = times[k] - stamp``; ``continuous``
variant: every moving cluster shifted along its track velocity to each target point's own time, on a fine
grid of ``d``). The cost is the symmetric truncated squared nearest-neighbour distance, each direction
normalised by its point count and restricted to the common region (target dynamic points where the
reference observes; reference moving points inside the target's view):
``cost(d) = 1/2 [mean_i rho(d_i(Q->P)) + mean_j rho(d_j(P->Q))]``, ``rho(r) = min(r, c)^2 / c^2``.
"""

from __future__ import annotations

import time
from dataclasses import dataclass, field

import numpy as np
from scipy.spatial import cKDTree
from scipy.spatial.transform import Rotation

from lidar_fg.config import Config
from lidar_fg.geometry import invert, transform_points
from lidar_fg.pipeline.clean import Region
from lidar_fg.pipeline.motion import euclidean_clusters
from lidar_fg.pipeline.preprocess import PreprocessConfig, preprocess_target
from lidar_fg.pipeline.run import ReferenceModel
from lidar_fg.registration import PreparedCloud, RegistrationConfig, RegistrationResult, prepare, register
from lidar_fg.types import Frame

# ----------------------------------------------------------------------------------------------------------
# configuration


@dataclass
class PoseConfig(Config):
    """Position guarantee: target preprocessing, deskewing and G-ICP against the base map."""

    registration: RegistrationConfig = field(
        default_factory=lambda: RegistrationConfig(max_correspondence_distance=0.5)
    )
    preprocess: PreprocessConfig = field(default_factory=lambda: PreprocessConfig(voxel_size=0.1, max_range=80.0))
    deskew: bool = True  # move every point to the sweep start with a constant-velocity twist
    second_pass: bool = True  # re-register once when the first pass moved the pose by more than half a voxel
    degenerate_ratio: float = 1e-3  # > 0: keep the initial pose along information directions weaker than
    # this fraction of the strongest (solution remapping; flat decks leave x, y, yaw unobservable)
    lever_m: float = 10.0  # rotation -> displacement scale used to compare rotation and translation information


@dataclass
class TimeConfig(Config):
    """Time similarity on the dynamic part of the scene."""

    window_s: float = 0.6  # search window: stamp +- window_s (unless a predicted window is given)
    fine_step_s: float = 0.005  # continuous-time grid step (around the best minima of the coarse grid)
    coarse_step_s: float = 0.02  # continuous-time coarse grid over the whole window
    refine_minima: int = 2  # local minima of the coarse grid refined on the fine grid
    refine_halfwidth_s: float = 0.04
    truncation_m: float = 0.5  # c of rho(r) = min(r, c)^2 / c^2
    region_cell_m: float = 1.0  # common-region grid
    min_clearance_m: float = 0.15  # target dynamic points must stand this high above the reference ground
    min_cluster_points: int = 5  # target dynamic points in smaller clusters are noise
    max_range_m: float = 30.0  # target dynamic points farther from the target are too sparse to trust
    persistence_voxel_m: float = 0.4  # target "dynamic" voxels flagged in most nearby frames are unmapped
    persistence_frames: int = 10  # structure, not movers (a still object carries no time information):
    persistence_fraction: float = 0.6  # flagged in >= this fraction of the +-persistence_frames frames
    cluster_eps_m: float = 0.5
    rig_radius_m: float = 1.2  # reference moving points this close (2D) to the target sensor are its own rig
    min_dynamic_points: int = 15  # fewer target or reference dynamic points -> not informative
    velocity_window_s: float = 0.3  # track velocity: linear fit over clusters within this half-window
    time_slices: int = 5  # target sweep split into this many slices of per-point time (continuous variant)
    reference_frames_per_candidate: int = 2  # continuous: nearest reference frames merged per instant
    flat_contrast: float = 0.05  # (median - min) cost below this -> flat -> not informative
    multimodal_ratio: float = 0.5  # a second minimum within this fraction of the main dip -> multimodal
    multimodal_separation_s: float = 0.05
    surface_offset_m: float = 0.10  # push every dynamic point this far away from its scanner (horizontal):
    # a scanner sees the near side of an object; two scanners on opposite sides see surfaces ~0.3 m apart,
    # which at walking speed is a 0.25 s bias. Pushed back, both approximate the object's middle.
    sigma_scale: float = 2.6  # multiplies the curvature sigma. Calibrated: robust (MAD) std of z = error / sigma
    # of the informative continuous matches, rooftop seed 1, 40 frames: 2.63 at scale 1 (plain std 9.0: 30 % of
    # |z| > 3 are outliers, which the graph's Huber kernel takes). `python scripts/calibrate_sync.py DATASET`;
    # see docs/sync.md for the end-to-end offset NEES before/after.
    sigma_floor_s: float = 0.002


# ----------------------------------------------------------------------------------------------------------
# small SE(3) helpers


def twist_between(T_a: np.ndarray, T_b: np.ndarray, dt: float) -> np.ndarray:
    """Body twist [omega (rad/s), v (m/s)] in frame a, first order: ``T_b ~ T_a exp(dt * twist)``."""
    D = invert(T_a) @ T_b
    w = Rotation.from_matrix(D[:3, :3]).as_rotvec()
    return np.concatenate([w, D[:3, 3]]) / max(dt, 1e-6)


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


# ----------------------------------------------------------------------------------------------------------
# position guarantee


@dataclass
class TargetPose:
    """A target frame registered against the reference base map (map frame, pose at the stamp instant)."""

    frame: int
    stamp: float
    T_map_sensor: np.ndarray
    result: RegistrationResult
    points_sensor: np.ndarray = field(repr=False)  # preprocessed and deskewed, sensor frame at the stamp
    t: np.ndarray | None = field(repr=False)  # per-point time since the stamp, s
    index: np.ndarray = field(repr=False)  # into the raw frame's points
    seconds: float = 0.0

    @property
    def points_map(self) -> np.ndarray:
        return transform_points(self.T_map_sensor, self.points_sensor)

    def __repr__(self) -> str:
        r = self.result
        return (
            f"TargetPose(frame={self.frame}, t={np.round(self.T_map_sensor[:3, 3], 3).tolist()}, "
            f"fitness={r.fitness:.3f}, rmse={r.inlier_rmse:.3f} m, {len(self.points_sensor)} points, "
            f"{self.seconds * 1e3:.1f} ms)"
        )


def prepare_map(ref: ReferenceModel, cfg: PoseConfig | None = None) -> PreparedCloud:
    """The reference static map (base map + filled ground) prepared once for G-ICP."""
    cfg = cfg or PoseConfig()
    return prepare(ref.map_points, cfg.registration)


def register_target_frame(
    map_cloud: PreparedCloud,
    frame: Frame,
    T_map_sensor_init: np.ndarray,
    cfg: PoseConfig | None = None,
    twist: np.ndarray | None = None,
) -> TargetPose:
    """G-ICP of one target frame against the prepared base map from its initial pose.

    ``twist`` (body [omega, v] per second) deskews the sweep to its start; the returned pose is
    ``T_map_sensor`` at the stamp instant.
    """
    cfg = cfg or PoseConfig()
    t0 = time.perf_counter()
    prep = preprocess_target(frame, cfg.preprocess, level=False)
    pts, t = prep.points, prep.t
    if cfg.deskew and twist is not None and t is not None and np.any(twist):
        pts = deskew(pts, t, twist)
    res = register(map_cloud, pts, T_map_sensor_init, cfg.registration)
    if cfg.second_pass and res.ok:
        moved = np.linalg.norm(res.T_target_source[:3, 3] - T_map_sensor_init[:3, 3])
        if moved > cfg.registration.voxel_size / 2:
            res2 = register(map_cloud, pts, res.T_target_source, cfg.registration)
            if res2.ok and res2.fitness >= res.fitness - 1e-3:
                res = res2
    T = res.T_target_source
    if cfg.degenerate_ratio > 0 and res.ok:
        T = remap_degenerate(T_map_sensor_init, T, res.information, cfg.degenerate_ratio, cfg.lever_m)
    return TargetPose(frame.index, frame.stamp, T, res, pts, t, prep.index, time.perf_counter() - t0)


def remap_degenerate(T_init: np.ndarray, T_reg: np.ndarray, information: np.ndarray, ratio: float, lever: float):
    """Keep ``T_init`` along the weak directions of ``information`` (body frame, [rot, trans]); take the
    registration's correction only along the well-constrained ones (Zhang et al. 2016, solution remapping)."""
    S = np.diag([lever] * 3 + [1.0] * 3)  # rotation (rad) * lever ~ displacement (m)
    Si = np.linalg.inv(S)
    w, V = np.linalg.eigh(Si @ information @ Si)
    good = V[:, w >= ratio * w.max()]
    D = invert(T_init) @ T_reg
    delta = np.concatenate([Rotation.from_matrix(D[:3, :3]).as_rotvec(), D[:3, 3]])
    d = Si @ (good @ (good.T @ (S @ delta)))
    out = np.eye(4)
    out[:3, :3] = Rotation.from_rotvec(d[:3]).as_matrix()
    out[:3, 3] = d[3:]
    return T_init @ out


def register_relative(prev: TargetPose, curr: TargetPose, cfg: PoseConfig | None = None) -> RegistrationResult:
    """Frame-to-frame G-ICP: ``T_target_source`` of the result is ``T_prev_curr`` (sensor at the stamps),
    initialised from the two map registrations; the information is the factor's."""
    cfg = cfg or PoseConfig()
    T_prev_curr_init = invert(prev.T_map_sensor) @ curr.T_map_sensor
    return register(prev.points_sensor, curr.points_sensor, T_prev_curr_init, cfg.registration)


# ----------------------------------------------------------------------------------------------------------
# time similarity


@dataclass
class OffsetLikelihood:
    """What one target frame says about its clock offset (``t_true = stamp + offset``).

    ``offsets``/``cost`` is the curve (lower cost = better match); ``log_likelihood`` its normalised
    ``-(cost - min) / temperature``. ``offset`` is the refined peak, ``sigma`` its standard deviation
    (curvature at the peak, times the calibrated ``sigma_scale``). ``informative`` is False when the
    curve is flat (no dynamic points, or nothing changes); ``multimodal`` when a second, separated minimum
    is nearly as deep: the frame's time information is then ambiguous and the factor should be robust.
    """

    frame: int
    stamp: float
    variant: str  # "frame" | "continuous"
    offsets: np.ndarray = field(repr=False)
    cost: np.ndarray = field(repr=False)
    offset: float = float("nan")  # refined peak
    offset_grid: float = float("nan")  # best grid candidate
    sigma: float = float("nan")
    informative: bool = False
    multimodal: bool = False
    contrast: float = 0.0  # median(cost) - min(cost)
    second_offset: float = float("nan")  # the best separated competitor
    n_target: int = 0  # dynamic target points used
    n_reference: int = 0  # reference moving points in view (at the peak)
    seconds: float = 0.0

    @property
    def t_est(self) -> float:
        return self.stamp + self.offset

    @property
    def variance(self) -> float:
        return self.sigma**2

    def log_likelihood(self, temperature: float | None = None) -> np.ndarray:
        """Curve as an (unnormalised) log-likelihood; the default temperature matches ``sigma``."""
        T = temperature if temperature is not None else self._temperature()
        return -(self.cost - np.nanmin(self.cost)) / T

    def _temperature(self) -> float:
        # cost ~ a (d - d0)^2 near the peak, a = 1 / (2 sigma^2) in log-likelihood units -> T = a_cost / a
        a = self._curvature()
        return max(a * 2 * self.sigma**2, 1e-9) if np.isfinite(a) and np.isfinite(self.sigma) else 1.0

    def _curvature(self) -> float:
        i = int(np.nanargmin(self.cost)) if np.isfinite(self.cost).any() else -1
        return _parabola(self.offsets, self.cost, i)[1] if i >= 0 else float("nan")

    def __repr__(self) -> str:
        flags = ("informative" if self.informative else "flat") + (", multimodal" if self.multimodal else "")
        return (
            f"OffsetLikelihood(frame={self.frame}, {self.variant}, offset={self.offset * 1e3:.1f} ms "
            f"+- {self.sigma * 1e3:.1f} ms, {flags}, contrast={self.contrast:.3f}, "
            f"candidates={len(self.offsets)} in [{self.offsets[0] * 1e3:.0f}, {self.offsets[-1] * 1e3:.0f}] ms, "
            f"dynamic points target={self.n_target} reference={self.n_reference}, {self.seconds * 1e3:.1f} ms)"
            if len(self.offsets)
            else f"OffsetLikelihood(frame={self.frame}, {self.variant}, no candidates)"
        )


def _parabola(x: np.ndarray, y: np.ndarray, i: int) -> tuple[float, float]:
    """Vertex and second-derivative/2 of the parabola through the minimum ``i`` and its neighbours."""
    if i <= 0 or i >= len(x) - 1 or not np.all(np.isfinite(y[i - 1 : i + 2])):
        return float(x[i]), float("nan")
    x0, x1, x2 = x[i - 1 : i + 2]
    y0, y1, y2 = y[i - 1 : i + 2]
    A = np.array([[x0**2, x0, 1], [x1**2, x1, 1], [x2**2, x2, 1]])
    a, b, _ = np.linalg.solve(A, [y0, y1, y2])
    if a <= 0:
        return float(x1), float("nan")
    return float(np.clip(-b / (2 * a), x0, x2)), float(a)


class PersistenceFilter:
    """Voxels (map frame) that a target flags as not-in-the-base-map in most frames around frame ``k`` are
    structure the reference never mapped (or objects standing still), not time information.

    Feed candidate dynamic points of every frame with :meth:`add` (offline: all frames first; online: the
    past frames), then :meth:`persistent` masks the points of frame ``k``."""

    def __init__(self, voxel: float, frames: int, fraction: float):
        self.voxel, self.frames, self.fraction = voxel, frames, fraction
        self._keys: dict[int, np.ndarray] = {}

    def _k(self, points: np.ndarray) -> np.ndarray:
        from lidar_fg.pipeline.basemap import voxel_keys

        return voxel_keys(points, self.voxel)

    def add(self, frame: int, points: np.ndarray) -> None:
        self._keys[frame] = np.unique(self._k(points))

    def persistent(self, frame: int, points: np.ndarray) -> np.ndarray:
        near = [f for f in self._keys if f != frame and abs(f - frame) <= self.frames]
        if len(near) < 3 or len(points) == 0:
            return np.zeros(len(points), bool)
        keys = np.concatenate([self._keys[f] for f in near])
        u, c = np.unique(keys, return_counts=True)
        hot = u[c >= self.fraction * len(near)]
        return np.isin(self._k(points), hot)


@dataclass
class _RefFrameDyn:
    points: np.ndarray  # moving points (map), rig removed
    t_abs: np.ndarray  # their reference-clock times
    velocity: np.ndarray  # (n, 3) track velocity of each point's cluster (0 when untracked)


class TimeSimilarity:
    """Scores a registered target frame against the reference's moving objects at candidate times."""

    def __init__(
        self,
        ref: ReferenceModel,
        cfg: TimeConfig | None = None,
        rig_track_ids: list[int] | None = None,
    ):
        self.ref = ref
        self.cfg = cfg or TimeConfig()
        self.rig = set(rig_track_ids or [])
        self.persistence: PersistenceFilter | None = None
        self._allowed = np.arange(len(ref.frames))
        self.ref_region = Region.from_points(ref.basemap.points, self.cfg.region_cell_m)
        self.origin = ref.T_map_sensor[:3, 3]
        vel = self._track_velocities()
        self.dyn: list[_RefFrameDyn] = []
        for k, (fr, clusters) in enumerate(zip(ref.frames, ref.clusters, strict=True)):
            idx, v = [], []
            for c in clusters:
                if c.track in self.rig:
                    continue
                idx.append(c.index)
                v.append(np.tile(vel.get((c.track, k), np.zeros(3)), (len(c.index), 1)))
            idx = np.concatenate(idx) if idx else np.zeros(0, np.int64)
            tp = fr.t[idx] if fr.t is not None else np.full(len(idx), 0.05)
            self.dyn.append(
                _RefFrameDyn(
                    push_back(fr.points[idx], self.origin, self.cfg.surface_offset_m),
                    ref.times[k] + tp,
                    np.vstack(v) if v else np.zeros((0, 3)),
                )
            )
        self.mid = np.array(
            [np.mean(d.t_abs) if len(d.t_abs) else t + 0.05 for d, t in zip(self.dyn, ref.times, strict=True)]
        )

    def _track_velocities(self) -> dict[tuple[int, int], np.ndarray]:
        """Velocity of each (track, frame) cluster: linear fit of the track's centroids in a time window."""
        out = {}
        h = self.cfg.velocity_window_s
        for tr in self.ref.tracks:
            if len(tr.clusters) < 2:
                continue
            tt, cc = tr.times, tr.centroids
            for c in tr.clusters:
                m = np.abs(tt - c.t) <= h
                if m.sum() < 2:
                    continue
                A = np.column_stack([tt[m] - c.t, np.ones(m.sum())])
                coef, *_ = np.linalg.lstsq(A, cc[m], rcond=None)
                out[(tr.id, c.frame)] = coef[0]
        return out

    # -- the target's dynamic part ------------------------------------------------------------------------
    def _candidates(self, pose: TargetPose) -> np.ndarray:
        """Indices of target points the base map does not explain, where the reference observes, clear of
        the ground and within range."""
        cfg = self.cfg
        P = pose.points_map
        m = ~self.ref.basemap.static_mask(P) & self.ref_region.contains(P)
        g = self.ref.basemap.ground
        if g is not None and cfg.min_clearance_m > 0:
            h = g.height_at(P[m])
            mm = np.flatnonzero(m)
            m[mm[~(np.isfinite(h) & (P[mm, 2] - h > cfg.min_clearance_m))]] = False
        m &= np.linalg.norm(P - pose.T_map_sensor[:3, 3], axis=1) <= cfg.max_range_m
        return np.flatnonzero(m)

    def observe(self, pose: TargetPose) -> None:
        """Feed a frame's candidate dynamic points to the persistence filter (call for every frame first)."""
        cfg = self.cfg
        if self.persistence is None:
            self.persistence = PersistenceFilter(
                cfg.persistence_voxel_m, cfg.persistence_frames, cfg.persistence_fraction
            )
        self.persistence.add(pose.frame, pose.points_map[self._candidates(pose)])

    def target_dynamic(self, pose: TargetPose) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """The target's dynamic part: candidates (see ``_candidates``) minus persistent voxels, in clusters.

        Returns (map points pushed back by ``surface_offset_m``, per-point times since the stamp, indices
        into ``pose.points_sensor``)."""
        cfg = self.cfg
        P = pose.points_map
        t = pose.t if pose.t is not None else np.full(len(P), 0.05)
        idx = self._candidates(pose)
        if self.persistence is not None and len(idx):
            idx = idx[~self.persistence.persistent(pose.frame, P[idx])]
        if len(idx) and cfg.min_cluster_points > 1:
            lab = euclidean_clusters(P[idx], cfg.cluster_eps_m, cfg.min_cluster_points)
            idx = idx[lab >= 0]
        return push_back(P[idx], pose.T_map_sensor[:3, 3], cfg.surface_offset_m), t[idx], idx

    def target_view(self, pose: TargetPose) -> Region:
        return Region.from_points(pose.points_map, self.cfg.region_cell_m, 1)

    # -- reference at candidate times ---------------------------------------------------------------------
    def _reference_at(self, tau: float, exclude_xy: np.ndarray, view: Region, shift: bool, k: int | None = None):
        """Reference moving points predicted at reference time ``tau`` (or frame ``k`` as it is)."""
        cfg = self.cfg
        if k is not None:
            frames = [k]
        else:
            allowed = self._allowed
            order = allowed[np.argsort(np.abs(self.mid[allowed] - tau))]
            frames = order[: cfg.reference_frames_per_candidate]
        parts = []
        for f in frames:
            d = self.dyn[f]
            if not len(d.points):
                continue
            p = d.points + d.velocity * (tau - d.t_abs)[:, None] if shift else d.points
            parts.append(p)
        if not parts:
            return np.zeros((0, 3))
        P = np.vstack(parts)
        keep = view.contains(P) & (np.linalg.norm(P[:, :2] - exclude_xy, axis=1) > cfg.rig_radius_m)
        return P[keep]

    def _cost(self, Q: np.ndarray, Q_tree: cKDTree, P: np.ndarray) -> float:
        c = self.cfg.truncation_m
        if len(P) == 0:
            return 1.0
        dq, _ = cKDTree(P).query(Q, distance_upper_bound=c)
        dp, _ = Q_tree.query(P, distance_upper_bound=c)
        rq = np.minimum(dq, c) ** 2 / c**2
        rp = np.minimum(dp, c) ** 2 / c**2
        return 0.5 * (float(rq.mean()) + float(rp.mean()))

    def _cost_sliced(
        self, Q: np.ndarray, tq: np.ndarray, Q_tree: cKDTree, tau0: float, excl: np.ndarray, view: Region
    ) -> tuple[float, int]:
        """Continuous variant: Q->P per time slice (reference shifted to each slice's instant), P->Q with the
        reference at the mean target instant."""
        cfg = self.cfg
        c = cfg.truncation_m
        edges = np.linspace(0.0, 0.1, cfg.time_slices + 1)
        sl = np.clip(np.searchsorted(edges, tq, side="right") - 1, 0, cfg.time_slices - 1)
        rq = np.empty(len(Q))
        for j in range(cfg.time_slices):
            m = sl == j
            if not m.any():
                continue
            P = self._reference_at(tau0 + float(tq[m].mean()), excl, view, True)
            if len(P) == 0:
                rq[m] = 1.0
                continue
            d, _ = cKDTree(P).query(Q[m], distance_upper_bound=c)
            rq[m] = np.minimum(d, c) ** 2 / c**2
        P = self._reference_at(tau0 + float(tq.mean()), excl, view, True)
        if len(P) == 0:
            return 0.5 * (float(rq.mean()) + 1.0), 0
        dp, _ = Q_tree.query(P, distance_upper_bound=c)
        rp = np.minimum(dp, c) ** 2 / c**2
        return 0.5 * (float(rq.mean()) + float(rp.mean())), len(P)

    def curve(
        self,
        pose: TargetPose,
        variant: str = "continuous",
        window: tuple[float, float] | None = None,
        frames: np.ndarray | None = None,
    ) -> OffsetLikelihood:
        """The cost curve over candidate offsets in ``window`` (default stamp +- window_s) and its summary.

        ``frames`` restricts the reference frames used (Figure 15: every k-th frame)."""
        cfg = self.cfg
        t0 = time.perf_counter()
        lo, hi = window if window is not None else (-cfg.window_s, cfg.window_s)
        s = pose.stamp
        Q, tq, _ = self.target_dynamic(pose)
        view = self.target_view(pose)
        excl = pose.T_map_sensor[:2, 3]
        self._allowed = np.arange(len(self.ref.frames)) if frames is None else np.asarray(frames)
        informative_input = len(Q) >= cfg.min_dynamic_points
        Q_tree = cKDTree(Q) if informative_input else None
        if variant == "frame":
            ks = self._allowed[(self.ref.times[self._allowed] - s >= lo) & (self.ref.times[self._allowed] - s <= hi)]
            offsets = self.ref.times[ks] - s
            cost = np.full(len(offsets), np.nan)
            n_ref = np.zeros(len(offsets), np.int64)
            if informative_input:
                for i, k in enumerate(ks):
                    P = self._reference_at(0.0, excl, view, False, k=int(k))
                    cost[i], n_ref[i] = self._cost(Q, Q_tree, P), len(P)
        elif variant == "continuous":
            evaluated: dict[float, tuple[float, int]] = {}

            def ev(grid: np.ndarray) -> None:
                for d in grid:
                    d = round(float(d), 6)
                    if d not in evaluated:
                        evaluated[d] = self._cost_sliced(Q, tq, Q_tree, s + d, excl, view)

            def grid(a: float, b: float, step: float) -> np.ndarray:
                return np.arange(np.ceil(a / step - 1e-9), np.floor(b / step + 1e-9) + 1) * step

            if informative_input:
                ev(grid(lo, hi, cfg.coarse_step_s))
                xs = np.array(sorted(evaluated))
                ys = np.array([evaluated[x][0] for x in xs])
                loc = np.flatnonzero(np.r_[True, ys[1:] <= ys[:-1]] & np.r_[ys[:-1] <= ys[1:], True])
                for i in loc[np.argsort(ys[loc])][: cfg.refine_minima]:
                    h = cfg.refine_halfwidth_s
                    ev(grid(max(lo, xs[i] - h), min(hi, xs[i] + h), cfg.fine_step_s))
                offsets = np.array(sorted(evaluated))
                cost = np.array([evaluated[x][0] for x in offsets])
                n_ref = np.array([evaluated[x][1] for x in offsets])
            else:
                offsets = grid(lo, hi, cfg.coarse_step_s)
                cost, n_ref = np.full(len(offsets), np.nan), np.zeros(len(offsets), np.int64)
        else:
            raise ValueError(f"variant must be frame or continuous, got {variant!r}")
        self._allowed = np.arange(len(self.ref.frames))
        return summarise(pose.frame, s, variant, offsets, cost, n_ref, len(Q), cfg, time.perf_counter() - t0)

    def offset_likelihood(self, pose: TargetPose, window: tuple[float, float] | None = None) -> OffsetLikelihood:
        return self.curve(pose, "continuous", window)


def summarise(
    frame: int,
    stamp: float,
    variant: str,
    offsets: np.ndarray,
    cost: np.ndarray,
    n_ref: np.ndarray,
    n_target: int,
    cfg: TimeConfig,
    seconds: float = 0.0,
) -> OffsetLikelihood:
    """Peak, sub-grid refinement, sigma and flags of a cost curve."""
    out = OffsetLikelihood(frame, stamp, variant, offsets, cost, n_target=n_target, seconds=seconds)
    ok = np.isfinite(cost)
    if ok.sum() < 3:
        return out
    i = int(np.nanargmin(cost))
    cmin, cmed = float(cost[i]), float(np.nanmedian(cost))
    out.contrast = cmed - cmin
    out.offset_grid = float(offsets[i])
    out.n_reference = int(n_ref[i])
    x, a = _parabola(offsets, cost, i)
    out.offset = x
    # sigma from the curvature: the cost is a mean over n points; treat n_eff * cost / (2 s_c) as -log L
    n_eff = max(min(n_target, int(n_ref[i])), 1)
    step = float(np.median(np.diff(offsets))) if len(offsets) > 1 else 0.1
    if np.isfinite(a):
        out.sigma = float(np.sqrt(1.0 / (2 * a * n_eff))) * cfg.sigma_scale
    else:
        out.sigma = step / np.sqrt(12) * cfg.sigma_scale
    out.sigma = max(out.sigma, cfg.sigma_floor_s)
    # competitor: best cost farther than the separation from the peak, and a local minimum
    far = ok & (np.abs(offsets - offsets[i]) > max(cfg.multimodal_separation_s, 1.5 * step))
    loc = np.zeros(len(cost), bool)
    loc[1:-1] = (cost[1:-1] <= cost[:-2]) & (cost[1:-1] <= cost[2:])
    cand = np.flatnonzero(far & loc)
    if len(cand):
        j = cand[np.argmin(cost[cand])]
        out.second_offset = float(offsets[j])
        out.multimodal = bool(cost[j] - cmin < (1 - cfg.multimodal_ratio) * max(out.contrast, 1e-9))
    out.informative = bool(out.contrast >= cfg.flat_contrast and n_target >= cfg.min_dynamic_points)
    return out


# ----------------------------------------------------------------------------------------------------------
# a whole target sequence, and evaluation against the simulator's truth


@dataclass
class SimilarityConfig(Config):
    pose: PoseConfig = field(default_factory=PoseConfig)
    time: TimeConfig = field(default_factory=TimeConfig)
    relative: bool = True  # frame-to-frame G-ICP between consecutive frames


@dataclass
class SequenceResult:
    """Per target frame: the registered pose, the relative pose to the previous frame, and the offset
    likelihoods of each mode (``frame``, ``continuous``, ``paper``)."""

    frames: np.ndarray  # target frame indices processed
    poses: list[TargetPose]
    relative: list[RegistrationResult | None]
    likelihoods: dict[str, list[OffsetLikelihood]]
    timings: dict[str, list[float]] = field(default_factory=dict)

    def offsets(self, mode: str) -> np.ndarray:
        return np.array([lk.offset for lk in self.likelihoods[mode]])

    def __repr__(self) -> str:
        ms = {k: f"{1e3 * np.median(v):.1f} ms" for k, v in self.timings.items() if v}
        return f"SequenceResult({len(self.frames)} frames, modes={list(self.likelihoods)}, median {ms})"


def run_sequence(
    ref: ReferenceModel,
    target,
    T_map_sensor_init: np.ndarray,
    cfg: SimilarityConfig | None = None,
    frames: np.ndarray | None = None,
    modes: tuple[str, ...] = ("frame", "continuous", "paper"),
    rig_track_ids: list[int] | None = None,
    paper_cfg=None,
) -> SequenceResult:
    """Stage d over a target recording: register every frame against the base map (deskewed with the
    twist of the initial poses), relative poses, the persistence filter, then each mode's likelihood."""
    from lidar_fg.paper import PaperTimeGuarantee

    cfg = cfg or SimilarityConfig()
    frames = np.arange(len(target)) if frames is None else np.asarray(frames)
    map_cloud = prepare_map(ref, cfg.pose)
    twists = twists_from_poses(T_map_sensor_init, target.stamps)
    timings: dict[str, list[float]] = {"registration": [], "relative": []}
    poses, rel = [], []
    for k in frames:
        p = register_target_frame(map_cloud, target[int(k)], T_map_sensor_init[int(k)], cfg.pose, twists[int(k)])
        timings["registration"].append(p.seconds)
        r = None
        if cfg.relative and poses and poses[-1].frame == p.frame - 1:
            t0 = time.perf_counter()
            r = register_relative(poses[-1], p, cfg.pose)
            timings["relative"].append(time.perf_counter() - t0)
        poses.append(p)
        rel.append(r)
    sim = TimeSimilarity(ref, cfg.time, rig_track_ids)
    for p in poses:
        sim.observe(p)
    paper = PaperTimeGuarantee(ref, paper_cfg) if "paper" in modes else None
    liks: dict[str, list[OffsetLikelihood]] = {m: [] for m in modes}
    for p in poses:
        for m in modes:
            t0 = time.perf_counter()
            lk = paper.assign(p, (-cfg.time.window_s, cfg.time.window_s)) if m == "paper" else sim.curve(p, m)
            timings.setdefault(f"similarity.{m}", []).append(time.perf_counter() - t0)
            liks[m].append(lk)
    return SequenceResult(frames, poses, rel, liks, timings)


def nearest_frame(ref_times: np.ndarray, t: np.ndarray) -> np.ndarray:
    """Index of the reference frame whose stamp is nearest to each time (-1 for NaN)."""
    t = np.asarray(t, float)
    i = np.clip(np.searchsorted(ref_times, t), 1, len(ref_times) - 1)
    left = np.abs(t - ref_times[i - 1]) <= np.abs(ref_times[i] - t)
    out = np.where(left, i - 1, i)
    return np.where(np.isfinite(t), out, -1)


def evaluate_offsets(
    likelihoods: list[OffsetLikelihood], truth_frames: dict[str, np.ndarray], ref_times: np.ndarray
) -> dict:
    """Frame assignment and offset error against the truth.

    ``assignment``: the reference frame nearest to ``t_est`` is the one nearest to ``t_true`` (over all
    frames: a frame without an estimate counts as wrong; and over the informative frames). Offset errors
    (ms) and ``z = (estimate - truth) / sigma`` over the informative frames.
    """
    k = np.array([lk.frame for lk in likelihoods])
    est = np.array([lk.offset for lk in likelihoods])
    sig = np.array([lk.sigma for lk in likelihoods])
    inf = np.array([lk.informative for lk in likelihoods]) & np.isfinite(est)
    mm = np.array([lk.multimodal for lk in likelihoods])
    stamp, off = truth_frames["stamp"][k], truth_frames["offset_true"][k]
    ok = nearest_frame(ref_times, stamp + est) == nearest_frame(ref_times, stamp + off)
    err = (est - off)[inf] * 1e3
    z = ((est - off) / sig)[inf]

    def pct(a: np.ndarray, q: float) -> float:
        return float(np.percentile(a, q)) if len(a) else float("nan")

    return {
        "frames": int(len(k)),
        "informative": int(inf.sum()),
        "multimodal": int((mm & inf).sum()),
        "assignment_rate_all": float(np.mean(ok & np.isfinite(est))) if len(k) else float("nan"),
        "assignment_rate_informative": float(np.mean(ok[inf])) if inf.any() else float("nan"),
        "offset_err_median_ms": pct(np.abs(err), 50),
        "offset_err_p95_ms": pct(np.abs(err), 95),
        "offset_rmse_ms": float(np.sqrt(np.mean(err**2))) if len(err) else float("nan"),
        "offset_bias_ms": float(np.median(err)) if len(err) else float("nan"),
        "z_std": float(np.std(z)) if len(z) else float("nan"),
        "z_mad_std": float(1.4826 * np.median(np.abs(z - np.median(z)))) if len(z) else float("nan"),
        "z_within_2": float(np.mean(np.abs(z) < 2)) if len(z) else float("nan"),
        "sigma_median_ms": pct(sig[inf] * 1e3, 50),
    }


def evaluate_poses(result: SequenceResult, truth_frames: dict[str, np.ndarray], T_map_world: np.ndarray) -> dict:
    """Registration (map) and relative-pose errors against the truth poses (translation m, rotation deg)."""
    from lidar_fg.geometry import T_from_xyz_quat, rotation_angle_deg

    tf = truth_frames
    T_true = T_map_world @ T_from_xyz_quat(
        np.column_stack([tf["x"], tf["y"], tf["z"]]), np.column_stack([tf["qx"], tf["qy"], tf["qz"], tf["qw"]])
    ).reshape(-1, 4, 4)
    k = result.frames
    T_est = np.stack([p.T_map_sensor for p in result.poses])
    E = invert(T_true[k]) @ T_est
    et, er = np.linalg.norm(T_est[:, :3, 3] - T_true[k][:, :3, 3], axis=1), rotation_angle_deg(E[:, :3, :3])
    rt, rr = [], []
    for i, r in enumerate(result.relative):
        if r is None or not r.ok:
            continue
        T_rel = invert(T_true[k[i - 1]]) @ T_true[k[i]]
        D = invert(T_rel) @ r.T_target_source
        rt.append(np.linalg.norm(D[:3, 3]))
        rr.append(rotation_angle_deg(D[:3, :3]))

    def stats(a, name):
        a = np.asarray(a)
        if not len(a):
            return {}
        return {f"{name}_median": float(np.median(a)), f"{name}_p95": float(np.percentile(a, 95)),
                f"{name}_rmse": float(np.sqrt(np.mean(a**2)))}

    return stats(et, "t_err_m") | stats(er, "r_err_deg") | stats(rt, "rel_t_err_m") | stats(rr, "rel_r_err_deg")


def figure15(
    likelihoods: list[OffsetLikelihood],
    truth_frames: dict[str, np.ndarray],
    ref_times: np.ndarray,
    strides: tuple[int, ...] = (1, 2, 3, 4, 5),
) -> dict[int, float]:
    """The paper's Figure 15 (accuracy vs skipped frames), read as: only every ``k``-th reference frame is a
    candidate (``k - 1`` frames skipped), so neighbouring candidates differ more. A frame-level curve
    (``frame`` or ``paper``) is re-decided among the remaining candidates; correct when the chosen
    candidate is the one nearest to the true time among them. Returns {k: correct rate over all frames}."""
    out = {}
    for k in strides:
        cand_idx = np.arange(0, len(ref_times), k)
        cand_times = ref_times[cand_idx]
        ok = []
        for lk in likelihoods:
            stamp = truth_frames["stamp"][lk.frame]
            t_true = stamp + truth_frames["offset_true"][lk.frame]
            fr = nearest_frame(ref_times, stamp + lk.offsets)
            keep = np.isin(fr, cand_idx) & np.isfinite(lk.cost)
            if not keep.any() or not lk.informative:
                ok.append(False)
                continue
            chosen = stamp + lk.offsets[keep][np.argmin(lk.cost[keep])]
            pick, right = nearest_frame(cand_times, np.array([chosen, t_true]))
            ok.append(bool(pick == right))
        out[k] = float(np.mean(ok)) if ok else float("nan")
    return out
