"""Time guarantee (stage d): spatiotemporal similarity of the dynamic part of the scene -> an
:class:`~lidar_fg.guarantee.likelihood.OffsetLikelihood` over the target's clock offset; see ``docs/similarity.md``.

Times. A stamp marks the start of a sweep (docs/simulator.md); target point ``i`` was measured at
``stamp + offset + t_i`` on the reference clock, a reference point ``j`` of frame ``k`` at ``times[k] + t_j``.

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
from dataclasses import dataclass

import numpy as np
from scipy.spatial import cKDTree

from lidar_fg.guarantee.config import TimeConfig
from lidar_fg.guarantee.deskew import push_back
from lidar_fg.guarantee.likelihood import OffsetLikelihood, summarise
from lidar_fg.guarantee.position import Placement, TargetPose
from lidar_fg.guarantee.time_refine import TimeRefinement, normals, refine_offset
from lidar_fg.pipeline.basemap import BaseMap, voxel_keys
from lidar_fg.pipeline.clean import Region
from lidar_fg.pipeline.motion import euclidean_clusters
from lidar_fg.pipeline.run import ReferenceModel


class PersistenceFilter:
    """Voxels (map frame) that a target flags as not-in-the-base-map in most frames around frame ``k`` are
    structure the reference never mapped (or objects standing still), not time information.

    Feed candidate dynamic points of every frame with :meth:`add` (offline: all frames first; online: the
    past frames), then :meth:`persistent` masks the points of frame ``k``."""

    def __init__(self, voxel: float, frames: int, fraction: float):
        self.voxel, self.frames, self.fraction = voxel, frames, fraction
        self._keys: dict[int, np.ndarray] = {}

    def _k(self, points: np.ndarray) -> np.ndarray:
        return voxel_keys(points, self.voxel)

    def add(self, frame: int, points: np.ndarray) -> None:
        self._keys[frame] = np.unique(self._k(points))

    def forget_before(self, frame: int) -> None:
        """Drop the frames before ``frame`` (online: the window of later frames no longer reaches them)."""
        for f in [f for f in self._keys if f < frame]:
            del self._keys[f]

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
    points: np.ndarray  # moving points (map), rig removed, pushed back by surface_offset_m
    t_abs: np.ndarray  # their reference-clock times
    velocity: np.ndarray  # (n, 3) track velocity of each point's cluster (0 when untracked)
    raw: np.ndarray  # the same points where they were measured
    normals: np.ndarray  # (n, 3) their surface normals, oriented toward the reference scanner


def pose_sigma(gradient: np.ndarray | None, cov: np.ndarray) -> float:
    """Offset sigma (s) that a target position covariance ``cov`` (3x3, map) causes in a match with pose ``gradient``
    (:meth:`TimeSimilarity.pose_gradient`): ``sqrt(J' cov J)``; infinite without a gradient (nothing matched moves)."""
    if gradient is None:
        return float("inf")
    return float(np.sqrt(max(gradient @ cov @ gradient, 0.0)))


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
        # _allowed and their sweep mid-times sorted by mid-time (built by frames_near)
        self._allowed_by_mid: tuple[np.ndarray, np.ndarray] | None = None
        self.ref_region = Region.from_points(ref.basemap.points, self.cfg.region_cell_m)
        self.other_maps: list[BaseMap] = []  # other references' base maps in this map frame (guarantee.references)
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
            raw = fr.points[idx]
            self.dyn.append(
                _RefFrameDyn(
                    push_back(raw, self.origin, self.cfg.surface_offset_m),
                    ref.times[k] + tp,
                    np.vstack(v) if v else np.zeros((0, 3)),
                    raw,
                    normals(raw, self.origin, self.cfg.refine.normal_neighbors),
                )
            )
        # only reference sweeps around an instant are moved to it: across a gap in the reference the nearest sweeps
        # are far, and moving them along their velocity that far is a guess, not a measurement (a reference outage
        # gave informative matches inside the gap)
        self._reach = 1.5 * (float(np.median(np.diff(ref.times))) if len(ref.times) > 1 else 0.1)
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
        for other in self.other_maps:  # with several references: static in any reference's map is not dynamic
            mm = np.flatnonzero(m)
            m[mm[other.static_mask(P[mm])]] = False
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

    def forget_before(self, frame: int) -> None:
        """Let the persistence filter drop frames before ``frame`` (a long stream)."""
        if self.persistence is not None:
            self.persistence.forget_before(frame)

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
    def frames_near(self, tau: float) -> list[int]:
        """The (allowed) reference sweeps nearest to reference time ``tau``, at most ``reference_frames_per_candidate``
        and none farther than 1.5 sweep periods."""
        n = self.cfg.reference_frames_per_candidate
        if self._allowed_by_mid is None:
            order = np.argsort(self.mid[self._allowed], kind="stable")
            self._allowed_by_mid = (self._allowed[order], self.mid[self._allowed][order])
        frames, mids = self._allowed_by_mid
        lo = np.searchsorted(mids, tau - self._reach, side="left")
        hi = np.searchsorted(mids, tau + self._reach, side="right")
        near = frames[lo:hi][np.argsort(np.abs(mids[lo:hi] - tau), kind="stable")][:n]
        return [int(f) for f in near]

    def _reference_at(self, tau: float, exclude_xy: np.ndarray, view: Region, shift: bool, k: int | None = None):
        """Reference moving points predicted at reference time ``tau`` (or frame ``k`` as it is)."""
        return self._visible(self._predicted(tau, shift, k), exclude_xy, view)

    def _predicted(self, tau: float, shift: bool, k: int | None = None, velocity: bool = False) -> np.ndarray:
        """Reference moving points of the sweeps near ``tau`` (or of frame ``k``), moved to ``tau`` if ``shift``;
        with ``velocity`` each row also holds the point's track velocity (columns 3-5)."""
        frames = [k] if k is not None else self.frames_near(tau)
        parts = []
        for f in frames:
            d = self.dyn[f]
            if not len(d.points):
                continue
            p = d.points + d.velocity * (tau - d.t_abs)[:, None] if shift else d.points
            parts.append(np.column_stack([p, d.velocity]) if velocity else p)
        return np.vstack(parts) if parts else np.zeros((0, 6 if velocity else 3))

    def _visible(self, P: np.ndarray, exclude_xy: np.ndarray, view: Region) -> np.ndarray:
        """The rows of ``P`` (xyz first) inside the target's view and outside the rig radius around ``exclude_xy``."""
        if not len(P):
            return P
        keep = view.contains(P[:, :3]) & (np.linalg.norm(P[:, :2] - exclude_xy, axis=1) > self.cfg.rig_radius_m)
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
        # one tree over every slice's reference, the slice index as a 4th coordinate spaced far beyond the
        # truncation: a query finds its own slice's points only (the same distances as one tree per slice);
        # label -1: the reference at the mean target instant, for P->Q
        sep = 4.0 * c
        instants = [(j, tau0 + float(tq[sl == j].mean())) for j in np.unique(sl)] + [(-1, tau0 + float(tq.mean()))]
        parts = [self._predicted(tau, True) for _, tau in instants]
        label = np.concatenate([np.full(len(p), j * sep) for (j, _), p in zip(instants, parts, strict=True)])
        P4 = self._visible(np.column_stack([np.vstack(parts), label]), excl, view)
        P, P4 = P4[P4[:, 3] < 0, :3], P4[P4[:, 3] >= 0]
        if len(P4):
            d, _ = cKDTree(P4).query(np.column_stack([Q, sl * sep]), distance_upper_bound=c)
            rq = np.minimum(d, c) ** 2 / c**2
        else:
            rq = np.ones(len(Q))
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
        placement: Placement | None = None,
    ) -> OffsetLikelihood:
        """The cost curve over candidate offsets in ``window`` (default stamp +- window_s) and its summary.

        ``frames`` restricts the reference frames used (Figure 15: every k-th frame). ``placement``: where the
        frame's points lie for each candidate offset (a navigated target, :mod:`lidar_fg.estimation.coupling`)
        and the covariance of its position, which widens the sigma (:func:`pose_sigma`). Without a placement the
        likelihood carries the match's :meth:`pose_gradient` and the sensor position it was made at."""
        cfg = self.cfg
        t0 = time.perf_counter()
        lo, hi = window if window is not None else (-cfg.window_s, cfg.window_s)
        s = pose.stamp
        Q, tq, idx = self.target_dynamic(pose)
        view = self.target_view(pose)
        self._allowed = np.arange(len(self.ref.frames)) if frames is None else np.asarray(frames)
        self._allowed_by_mid = None
        informative_input = len(Q) >= cfg.min_dynamic_points

        fixed = (Q, cKDTree(Q), pose.T_map_sensor[:2, 3]) if informative_input and placement is None else None

        def placed(d: float) -> tuple[np.ndarray, cKDTree, np.ndarray]:
            """Target points, their tree and the sensor's xy for candidate offset ``d``."""
            if fixed is not None:
                return fixed
            sh = placement.at(d)
            return Q + sh, cKDTree(Q + sh), pose.T_map_sensor[:2, 3] + sh[:2]

        if variant == "frame":
            ks = self._allowed[(self.ref.times[self._allowed] - s >= lo) & (self.ref.times[self._allowed] - s <= hi)]
            offsets = self.ref.times[ks] - s
            cost = np.full(len(offsets), np.nan)
            n_ref = np.zeros(len(offsets), np.int64)
            if informative_input:
                for i, k in enumerate(ks):
                    Qd, Qd_tree, excl = placed(float(offsets[i]))
                    P = self._reference_at(0.0, excl, view, False, k=int(k))
                    cost[i], n_ref[i] = self._cost(Qd, Qd_tree, P), len(P)
        elif variant == "continuous":
            evaluated: dict[float, tuple[float, int]] = {}

            def ev(grid: np.ndarray) -> None:
                for d in grid:
                    d = round(float(d), 6)
                    if d not in evaluated:
                        Qd, Qd_tree, excl = placed(d)
                        evaluated[d] = self._cost_sliced(Qd, tq, Qd_tree, s + d, excl, view)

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
        self._allowed, self._allowed_by_mid = np.arange(len(self.ref.frames)), None
        out = summarise(pose.frame, s, variant, offsets, cost, n_ref, len(Q), cfg, time.perf_counter() - t0)
        if variant == "continuous" and cfg.refine.enabled and out.informative:
            self._refine(pose, out, idx, tq, view, placement)
        if informative_input and np.isfinite(out.offset):
            Qd, _, excl = placed(out.offset)
            J = self.pose_gradient(Qd, s + out.offset, excl, view)
            if placement is not None:
                out.sigma_pose = pose_sigma(J, placement.covariance)
                out.sigma = float(np.hypot(out.sigma, out.sigma_pose))
            elif J is not None:  # the graph may move the match with the pose (FactorConfig.time_match_on_pose)
                out.pose_gradient, out.position = J, pose.T_map_sensor[:3, 3].copy()
        out.seconds = time.perf_counter() - t0
        return out

    def _refine(self, pose: TargetPose, out: OffsetLikelihood, idx: np.ndarray, tq: np.ndarray, view: Region,
                placement: Placement | None) -> None:
        """Gauss-Newton refinement of the curve's peak on co-visible moving surfaces (:mod:`time_refine`);
        ``out`` takes the refined offset and sigma when it succeeds (``out.refinement`` either way)."""
        cfg = self.cfg
        q = pose.points_map[idx]  # the dynamic points where they were measured (not pushed back)
        sensor = pose.T_map_sensor[:3, 3]
        tau = pose.stamp + out.offset + float(np.mean(tq)) if len(tq) else pose.stamp + out.offset
        parts = [self.dyn[f] for f in self.frames_near(tau) if len(self.dyn[f].raw)]
        if not parts:
            out.refinement = TimeRefinement(False, why="no reference moving points near the peak")
            return
        P = np.vstack([d.raw for d in parts])
        T = np.concatenate([d.t_abs for d in parts])
        V = np.vstack([d.velocity for d in parts])
        N = np.vstack([d.normals for d in parts])
        sh0 = np.zeros(3) if placement is None else placement.at(out.offset)
        keep = view.contains(P) & (np.linalg.norm(P[:, :2] - (sensor[:2] + sh0[:2]), axis=1) > cfg.rig_radius_m)
        ref = (P[keep], T[keep], V[keep], N[keep])
        res = refine_offset(q, tq, normals(q, sensor, cfg.refine.normal_neighbors), pose.stamp, out.offset, ref,
                            cfg.refine, None if placement is None else placement.at)
        out.refinement = res
        if res.ok:
            out.offset, out.sigma = res.offset, max(res.sigma, cfg.sigma_floor_s)

    def pose_gradient(self, Q: np.ndarray, tau: float, exclude_xy: np.ndarray, view: Region) -> np.ndarray | None:
        """How the best match moves with the target's position at reference time ``tau`` (s/m, map frame):
        displacing the target points by ``dx`` moves it by ``dt = J.dx`` with ``J = sum_i v_i / sum_i |v_i|^2`` over
        the reference's moving points matched to them (least squares of ``Q + dx = P + v t``). None when nothing
        matched moves."""
        PV = self._visible(self._predicted(tau, True, velocity=True), exclude_xy, view)
        if not len(PV):
            return None
        d, _ = cKDTree(Q).query(PV[:, :3], distance_upper_bound=self.cfg.truncation_m)
        V = PV[np.isfinite(d), 3:]
        speed2 = float(np.sum(V**2))
        return V.sum(axis=0) / speed2 if speed2 > 0 else None

    def offset_likelihood(self, pose: TargetPose, window: tuple[float, float] | None = None,
                          placement: Placement | None = None) -> OffsetLikelihood:
        return self.curve(pose, "continuous", window, placement=placement)
