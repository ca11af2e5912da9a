"""Spatial evidence of one registered target frame against what the trusted reference sees at its time.

Per target point (map frame, at the estimated pose and time ``t``), with the reference frames nearest to
``t`` (``window_frames`` either side; their union is the reference's view "now"):

* *static*: explained by the base map;
* *supported*: within ``support_m`` of a reference point now (a real moving object both see);
* *verifiable*: most reference rays passing within ``core_m`` of it got that far (not stopped before:
  a point behind an occlusion edge is not verifiable);
* *contradicted*: verifiable, and most of those rays returned ``through_margin_m`` or more beyond it:
  the reference saw through the point (free space), neither static nor supported: an injected object.

Evidence for the tests (:mod:`lidar_fg.integrity.detect` turns it into p-values):

* global: the registration's whitened per-point residuals (G-ICP Mahalanobis, unmatched points capped)
  over the points that are not supported by the reference now;
* free space: per cluster of unexplained target points, contradicted / verifiable counts;
* missing return: per moving object the reference sees now, the target rays that pass through it
  (``k``) against the target returns on it (``hit``); a deleted object leaves only rays passing through;
  and the scan gap: the target's rays (at any range) inside the object's angular footprint against those
  in a ring of cells around it. A real object is hit by rays as dense as around it; deleting its points
  leaves a hole in the target's scan, since those rays returned from the object and from nothing else.
"""

from __future__ import annotations

import itertools
from collections import OrderedDict
from collections.abc import Sequence
from dataclasses import dataclass, field

import numpy as np
from scipy.ndimage import binary_closing, binary_dilation
from scipy.spatial import cKDTree

from lidar_fg.geometry import transform_points
from lidar_fg.integrity.config import IntegrityConfig
from lidar_fg.pipeline.motion import euclidean_clusters
from lidar_fg.pipeline.run import ReferenceModel, TargetInit


@dataclass
class ReferenceView:
    """One reference frame as rays from the reference origin: directions (a KD-tree on the unit sphere)
    and ranges, so that "did a reference ray pass this point, and where did it return?" is a ball query."""

    frame: int
    t: float
    points: np.ndarray  # map frame
    ranges: np.ndarray
    tree: cKDTree = field(repr=False)  # on the points
    dir_tree: cKDTree = field(repr=False)  # on the unit directions


class ReferenceViews:
    """Per reference frame :class:`ReferenceView`, built on demand and cached (targets advance in time)."""

    def __init__(self, ref: ReferenceModel, cfg: IntegrityConfig, cache: int = 16):
        self.ref, self.cfg = ref, cfg
        self.origin = ref.T_map_sensor[:3, 3]
        #: the reference's sweep period: the median spacing of its frames (inf for a single frame)
        self.period = float(np.median(np.diff(ref.times))) if len(ref.times) > 1 else float("inf")
        self._cache: OrderedDict[int, ReferenceView] = OrderedDict()
        self._reach: float | None = None  # m, :meth:`within_reach`
        self._size = cache

    def __len__(self) -> int:
        return len(self.ref.frames)

    def __getitem__(self, j: int) -> ReferenceView:
        if j in self._cache:
            self._cache.move_to_end(j)
            return self._cache[j]
        pts = self.ref.frames[j].points
        if not len(pts):
            pts = np.full((1, 3), 1e9)
        d = pts - self.origin
        r = np.linalg.norm(d, axis=1)
        view = ReferenceView(
            j, float(self.ref.times[j]), pts, r, cKDTree(pts), cKDTree(d / np.maximum(r, 1e-9)[:, None])
        )
        self._cache[j] = view
        if len(self._cache) > self._size:
            self._cache.popitem(last=False)
        return view

    def rays_at(self, Q: np.ndarray, window: list[ReferenceView]) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Per point of ``Q``, the reference rays of ``window`` passing within ``core_m`` of it: how many,
        how many reached it (returned no nearer than ``support_m`` before it) and how many passed through
        it (returned at least ``through_margin_m`` beyond it)."""
        cfg = self.cfg
        d = Q - self.origin
        rq = np.linalg.norm(d, axis=1)
        u = d / np.maximum(rq, 1e-9)[:, None]
        rad = np.minimum(cfg.core_m / np.maximum(rq, 1e-3), 0.1)
        near = np.zeros(len(Q), np.int64)
        reach = np.zeros(len(Q), np.int64)
        through = np.zeros(len(Q), np.int64)
        for v in window:
            lists = v.dir_tree.query_ball_point(u, rad)
            lengths = np.fromiter((len(x) for x in lists), np.int64, len(lists))
            if not lengths.sum():
                continue
            flat = np.fromiter(itertools.chain.from_iterable(lists), np.int64, int(lengths.sum()))
            owner = np.repeat(np.arange(len(Q)), lengths)
            rr = v.ranges[flat]
            near += lengths
            reach += np.bincount(owner, rr >= rq[owner] - cfg.support_m, len(Q)).astype(np.int64)
            through += np.bincount(owner, rr > rq[owner] + cfg.through_margin_m, len(Q)).astype(np.int64)
        return near, reach, through

    def window(self, t: float) -> list[ReferenceView]:
        """The reference frames nearest to time ``t``, ``window_frames`` either side."""
        times = self.ref.times
        j = int(np.clip(np.searchsorted(times, t), 0, len(times) - 1))
        if j > 0 and abs(times[j - 1] - t) < abs(times[j] - t):
            j -= 1
        w = self.cfg.window_frames
        return [self[i] for i in range(max(0, j - w), min(len(times), j + w + 1))]

    def nearest(self, t: float) -> int:
        return int(np.argmin(np.abs(self.ref.times - t)))

    def within_reach(self, P: np.ndarray) -> bool:
        """Whether any point of ``P`` lies within this reference's reach: the farthest point of its base map from
        its origin, plus 10 % (no base map: always)."""
        if self._reach is None:
            self._reach = 1.1 * self.ref.reach if len(self.ref.basemap.points) else np.inf
        return bool(len(P)) and float(np.min(np.linalg.norm(P - self.origin, axis=1))) <= self._reach

    def gap(self, t: float) -> float:
        """Seconds from ``t`` to this reference's nearest sweep."""
        return abs(float(self.ref.times[self.nearest(t)]) - t)

    def supported(self, P: np.ndarray, window: list[ReferenceView]) -> np.ndarray:
        """Points of ``P`` within ``support_m`` of a return of ``window``."""
        s = np.zeros(len(P), bool)
        for v in window:
            s |= np.isfinite(v.tree.query(P, distance_upper_bound=self.cfg.support_m)[0])
        return s

    def observe(self, P: np.ndarray, t: float, static: np.ndarray) -> Observation:
        """What this reference observes at time ``t`` of the points ``P`` (map frame) that ``static`` does not
        explain: the supported ones, and among the others the verifiable and the contradicted (module
        docstring)."""
        cfg = self.cfg
        window = self.window(t)
        free = ~static
        sup = np.zeros(len(P), bool)
        sup[free] = self.supported(P[free], window)
        # the reference's rays at the points it does not explain: verifiable where most of the rays passing
        # the point reached it (it is not behind an occlusion edge), contradicted where most of those that
        # reached it passed through
        seen = np.zeros(len(P), bool)
        contra = np.zeros(len(P), bool)
        cand = np.flatnonzero(free & ~sup)
        if len(cand):
            near, reach, through = self.rays_at(P[cand], window)
            seen[cand] = (reach > 0) & (2 * reach >= near)
            contra[cand] = seen[cand] & (2 * through > reach) & (through >= cfg.min_through)
        return Observation(window, static, sup, seen, contra)


@dataclass
class Observation:
    """A reference's view of a target frame's points at one time (:meth:`ReferenceViews.observe`)."""

    window: list[ReferenceView] = field(repr=False)
    static: np.ndarray  # explained by a base map (or the ground)
    supported: np.ndarray  # not static, within support_m of a reference return now
    seen: np.ndarray  # not static nor supported, verifiable
    contradicted: np.ndarray  # seen, and the reference saw through it
    # other references whose returns now also explain points (a moving object only they see is not unexplained)
    others: list[tuple[ReferenceViews, list[ReferenceView]]] = field(default_factory=list, repr=False)

    def supported_any(self, views: ReferenceViews, Q: np.ndarray) -> np.ndarray:
        """Points of ``Q`` within ``support_m`` of a return now of ``views`` (this observation's reference) or of
        :attr:`others`."""
        s = views.supported(Q, self.window)
        for v, w in self.others:
            s |= v.supported(Q, w)
        return s

    def explained_by(self, other: Observation, views: ReferenceViews) -> Observation:
        """This observation with the points ``other`` (of ``views``, another reference) supports counted as
        supported: neither verifiable nor contradicted here."""
        sup = self.supported | other.supported
        return Observation(self.window, self.static, sup, self.seen & ~sup, self.contradicted & ~sup,
                           [*self.others, (views, other.window)])

    @property
    def coverage(self) -> int:
        """Points the reference observes (supported or verifiable): its coverage of the frame by ray visibility."""
        return int(self.supported.sum() + self.seen.sum())


def static_union(models: Sequence[ReferenceModel], P: np.ndarray, cfg: IntegrityConfig,
                 ground: bool = True) -> np.ndarray:
    """Points of ``P`` explained by any of the ``models``' base maps (``ground``: or near the ground)."""
    s = near_ground(P, cfg.min_height_m) if ground else np.zeros(len(P), bool)
    for m in models:
        s |= m.basemap.static_mask(P)
    return s


@dataclass
class Cluster:
    """A group of target points (or a reference object) tested locally."""

    index: np.ndarray  # into the frame's points (target clusters) or the reference frame's points
    k: int  # contradicting points (free space) / target rays passing through (missing return)
    n: int  # verifiable points / rays through + returns on it
    centroid: np.ndarray
    bbox_min: np.ndarray
    bbox_max: np.ndarray
    n_points: int
    # missing return, scan gap: target rays (any range) in the object's angular footprint / in it and a ring
    # around it, and the footprint's share of that area (a deleted object leaves a gap in the target's scan)
    gap_k: int = 0
    gap_n: int = 0
    gap_p0: float = float("nan")


@dataclass
class FrameEvidence:
    """What one target frame's points say against the reference now (see the module docstring)."""

    frame: int
    n_points: int = 0
    residual_m2: np.ndarray = field(default_factory=lambda: np.zeros(0), repr=False)  # unscaled; NaN unmatched
    n_static: int = 0
    n_supported: int = 0
    n_verifiable: int = 0
    n_contradicted: int = 0
    clusters: list[Cluster] = field(default_factory=list)  # free-space clusters
    objects: list[Cluster] = field(default_factory=list)  # missing-return objects
    ref_frame: int = -1
    ok: bool = False
    problem: str = ""
    reference: str = ""  # the reference whose rays and moving objects judged the frame


def _bbox(p: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    return p.mean(axis=0), p.min(axis=0), p.max(axis=0)


def frame_evidence(
    k: int,
    points_map: np.ndarray,
    origin_map: np.ndarray,
    t: float,
    ref: ReferenceModel,
    views: ReferenceViews,
    cfg: IntegrityConfig,
    residual_points_map: np.ndarray | None = None,
    residual_m2: np.ndarray | None = None,
    rig_tracks: set[int] | None = None,
    static_models: Sequence[ReferenceModel] = (),
    observation: Observation | None = None,
) -> FrameEvidence:
    """Evidence of target frame ``k`` whose points are ``points_map`` seen from ``origin_map`` at time ``t``.

    ``residual_points_map``/``residual_m2``: the registration's (downsampled) points and their unscaled
    whitened squared residuals (NaN: no correspondence). ``rig_tracks``: reference tracks of the target's
    own rig (not tested for missing returns: the target does not see itself). ``static_models``: other
    references whose base maps also explain static points (a wall only they see is no injected object).
    ``observation``: :meth:`ReferenceViews.observe` of these points at ``t``, when the caller has it.
    """
    ev = FrameEvidence(k, n_points=len(points_map), reference=ref.name)
    if not np.isfinite(t) or len(points_map) == 0 or not np.all(np.isfinite(origin_map)):
        ev.problem = "no pose, time or points"
        return ev
    ev.ref_frame = views.nearest(t)
    gap = views.gap(t)
    if gap > cfg.max_reference_gap_periods * views.period:
        ev.problem = f"no reference sweep within {gap:.2f} s of the frame's time (a gap in the reference)"
        return ev
    if observation is None:
        static = static_union([ref, *static_models], points_map, cfg)
        observation = views.observe(points_map, t, static)
    static, sup, seen, contra = observation.static, observation.supported, observation.seen, observation.contradicted
    ev.n_static, ev.n_supported = int(static.sum()), int(sup.sum())
    ev.n_verifiable, ev.n_contradicted = int(seen.sum()), int(contra.sum())

    # global: whitened registration residuals of points the reference does not explain as moving now
    if residual_points_map is not None and residual_m2 is not None and len(residual_m2):
        Q = residual_points_map
        keep = ~observation.supported_any(views, Q) | static_union([ref, *static_models], Q, cfg, ground=False)
        ev.residual_m2 = residual_m2[keep]

    # free space: clusters of unexplained target points
    unexplained = np.flatnonzero(~static & ~sup)
    if len(unexplained) >= cfg.cluster_min_points:
        P = points_map[unexplained]  # link distance grows with range: a scanner's ray spacing does
        rng_m = np.linalg.norm(P - origin_map, axis=1)
        lab = euclidean_clusters(P, cfg.cluster_eps_m, cfg.cluster_min_points, rng_m, cfg.cluster_eps_per_m, 1.0)
        for c in range(lab.max() + 1 if len(lab) else 0):
            idx = unexplained[lab == c]
            n = int(seen[idx].sum())
            if n < cfg.min_verifiable:
                continue
            cen, lo, hi = _bbox(points_map[idx])
            ev.clusters.append(Cluster(idx, int(contra[idx].sum()), n, cen, lo, hi, len(idx)))

    # missing return: moving objects the reference sees now, against the target's rays
    ev.objects = _missing_returns(points_map, origin_map, ref, ev.ref_frame, cfg, rig_tracks or set())
    ev.ok = True
    return ev


def reference_judges(views: Sequence[ReferenceViews], init: TargetInit | None) -> list[tuple[ReferenceViews, set[int]]]:
    """Per reference (``views``: the model and its neighbours, in order): its views and the tracks in which it
    saw the target's own rig (``init``: the target's initialisation, with the rig as each reference saw it)."""
    rigs = [init.rig, *init.neighbour_rigs] if init is not None else []
    return [(v, set(rigs[i].track_ids) if i < len(rigs) and rigs[i] is not None else set())
            for i, v in enumerate(views)]


def covering_evidence(
    k: int,
    points_map: np.ndarray,
    origin_map: np.ndarray,
    t: float,
    judges: Sequence[tuple[ReferenceViews, set[int]]],
    cfg: IntegrityConfig,
    residual_points_map: np.ndarray | None = None,
    residual_m2: np.ndarray | None = None,
) -> FrameEvidence:
    """:func:`frame_evidence` of frame ``k`` judged by the reference of ``judges`` (:func:`reference_judges`)
    that sees the most of it, every reference's base map explaining static points. Coverage by ray visibility:
    how many of the frame's points that no base map explains the reference supports or verifies at time ``t``
    (:attr:`Observation.coverage`); the first listed wins a tie. A reference with no sweep near ``t``, or whose
    reach (:meth:`ReferenceViews.within_reach`) no point of the frame is within, does not observe it. What any
    observing reference sees moving now explains points (they are neither free-space candidates nor left in the
    global test's residuals); free-space contradictions and missing returns are the judge's alone. One reference:
    its evidence."""
    models = [v.ref for v, _ in judges]
    if len(judges) == 1 or not np.isfinite(t) or len(points_map) == 0 or not np.all(np.isfinite(origin_map)):
        views, rig = judges[0]
        return frame_evidence(k, points_map, origin_map, t, views.ref, views, cfg, residual_points_map, residual_m2,
                              rig)
    static = static_union(models, points_map, cfg)
    observing = {}  # reference index -> its observation, for the references that can see the frame now
    for i, (views, _) in enumerate(judges):
        if views.gap(t) > cfg.max_reference_gap_periods * views.period or not views.within_reach(points_map):
            continue
        observing[i] = views.observe(points_map, t, static)
    if not observing:  # no reference sees the frame now: the first one's evidence says why
        views, rig = judges[0]
        return frame_evidence(k, points_map, origin_map, t, views.ref, views, cfg, residual_points_map, residual_m2,
                              rig, static_models=models[1:])
    best = max(observing, key=lambda i: (observing[i].coverage, -i))
    obs = observing[best]
    for i, other in observing.items():  # what another reference sees moving now is explained
        if i != best:
            obs = obs.explained_by(other, judges[i][0])
    views, rig = judges[best]
    return frame_evidence(k, points_map, origin_map, t, views.ref, views, cfg, residual_points_map, residual_m2, rig,
                          static_models=models[:best] + models[best + 1:], observation=obs)


def near_ground(points: np.ndarray, height: float, cell: float = 1.0) -> np.ndarray:
    """Points less than ``height`` above the lowest point of their ``cell`` x ``cell`` column and its eight
    neighbours (map frame, z up): the ground, which grazing reference rays make look free and which the base
    map therefore misses where the reference sees it only at grazing incidence."""
    if height <= 0 or len(points) == 0:
        return np.zeros(len(points), bool)
    ij = np.floor(points[:, :2] / cell).astype(np.int64)
    ij -= ij.min(axis=0) - 1
    shape = tuple(ij.max(axis=0) + 2)
    low = np.full(shape, np.inf)
    np.minimum.at(low, (ij[:, 0], ij[:, 1]), points[:, 2])
    pad = np.full((shape[0] + 2, shape[1] + 2), np.inf)
    pad[1:-1, 1:-1] = low
    nb = np.min(
        [pad[1 + a : 1 + a + shape[0], 1 + b : 1 + b + shape[1]] for a in (-1, 0, 1) for b in (-1, 0, 1)], axis=0
    )
    return points[:, 2] - nb[ij[:, 0], ij[:, 1]] < height


def reference_objects(ref: ReferenceModel, j: int, cfg: IntegrityConfig, rig_tracks: set[int]) -> list[np.ndarray]:
    """Moving objects of reference frame ``j``: its moving points (base-map test) clustered with
    ``cluster_eps_m``, at least ``min_object_points`` each, the target's own rig left out. Index arrays
    into the frame's points. Small and sparse objects count: a far pedestrian may give ten points. Points near
    the ground are left out (target rays to the ground behind a real object graze its feet)."""
    mv = np.asarray(ref.moving[j], bool) & ~near_ground(ref.frames[j].points, cfg.min_height_m)
    for c in ref.clusters[j]:
        if c.track in rig_tracks:
            mv[c.index] = False
    idx = np.flatnonzero(mv)
    if len(idx) < cfg.min_object_points:
        return []
    lab = euclidean_clusters(ref.frames[j].points[idx], 2 * cfg.cluster_eps_m, cfg.min_object_points)
    return [idx[lab == c] for c in range(lab.max() + 1 if len(lab) else 0)]


def _missing_returns(points_map, origin, ref: ReferenceModel, j: int, cfg: IntegrityConfig, rig_tracks):
    """Per reference object now: target returns on it (hits) and target rays that pass through it."""
    frame_pts = ref.frames[j].points
    objs = []
    for index in reference_objects(ref, j, cfg, rig_tracks):
        r = np.linalg.norm(frame_pts[index, :2].mean(axis=0) - origin[:2])
        if cfg.rig_clearance_m <= r <= cfg.max_range_m:
            objs.append(index)
    if not objs or len(points_map) == 0:
        return []
    d = points_map - origin
    rng_end = np.linalg.norm(d, axis=1)
    u = d / np.maximum(rng_end, 1e-9)[:, None]
    out = []
    for index in objs:
        P = frame_pts[index]
        c = _object_rays(P, origin, u, rng_end, points_map, cfg)
        g = _scan_gap(P, origin, u, cfg)
        if c is not None or g is not None:
            cen, lo, hi = _bbox(P)
            k, n = c if c is not None else (0, 0)
            gk, gn, gp = g if g is not None else (0, 0, float("nan"))
            out.append(Cluster(index, k, n, cen, lo, hi, len(index), gk, gn, gp))
    return out


def _scan_gap(P, origin, u, cfg: IntegrityConfig, ring_cells: int = 6):
    """(rays in the footprint, rays in the footprint and the ring, the footprint's area share) of a reference
    object's points ``P`` seen from the target ``origin`` along unit rays ``u``: directions projected on the
    plane through the object's centre normal to the line of sight, in cells of ``object_hit_m / 2``;
    footprint: the cells of the object's points (closed); ring: ``ring_cells`` cells around them past a
    one-cell guard, except above it (sky). None unless the target's rays surround the object left, right
    and below (at least ``min_verifiable`` each): at the edge of the scan an empty footprint is no
    evidence. A deletion empties the cells wholly on the object; its edge cells keep rays that miss it."""
    cen = P.mean(axis=0)
    e = cen - origin
    dc = float(np.linalg.norm(e))
    if dc <= cfg.object_hit_m:
        return None
    e /= dc
    a = np.cross(e, [0.0, 0.0, 1.0] if abs(e[2]) < 0.9 else [1.0, 0.0, 0.0])
    a /= np.linalg.norm(a)
    b = np.cross(e, a)
    cell = cfg.object_hit_m / 2

    def plane(V: np.ndarray) -> np.ndarray:  # gnomonic projection at the object's distance, in cells
        return np.floor(dc * np.c_[V @ a, V @ b] / (V @ e)[:, None] / cell).astype(np.int64)

    V = P - origin
    V /= np.linalg.norm(V, axis=1, keepdims=True)
    if np.min(V @ e) < 0.5:  # spans more than 60 deg from its centre's direction: no plane to project on
        return None
    obj = plane(V)
    lo, hi = obj.min(axis=0) - 2 - ring_cells, obj.max(axis=0) + 3 + ring_cells
    shape = tuple(hi - lo)
    occ = np.zeros(shape, bool)
    occ[obj[:, 0] - lo[0], obj[:, 1] - lo[1]] = True
    sq = np.ones((3, 3), bool)
    foot = binary_closing(occ, sq) | occ  # the object's cells, gaps between sparse reference points filled
    guard = binary_dilation(foot, sq)  # one cell around it (pose error, its edge) counts nowhere
    ring = binary_dilation(guard, np.ones((2 * ring_cells + 1,) * 2, bool)) & ~guard
    ia, ib = np.nonzero(foot)  # grid axes: a (horizontal), b (down)
    ga, gb = np.indices(shape)
    ring &= gb >= ib.min()  # not above the object: rays into the sky return nothing, object or not
    rows = (gb >= ib.min()) & (gb <= ib.max())  # beside the object
    cols = (ga >= ia.min()) & (ga <= ia.max())  # under it
    sides = (ring & rows & (ga < ia.min()), ring & rows & (ga > ia.max()), ring & cols & (gb > ib.max()))
    half = float(np.hypot(*(shape))) * cell / 2  # the grid's angular radius, on the plane at dc
    front = np.flatnonzero(u @ e > np.cos(np.arctan2(half, dc)))
    if not len(front):
        return None
    q = plane(u[front]) - lo
    inside = np.all((q >= 0) & (q < shape), axis=1)
    q = q[inside]
    in_f, in_r = foot[q[:, 0], q[:, 1]], ring[q[:, 0], q[:, 1]]
    n = int(in_f.sum() + in_r.sum())
    # a gap is only a gap inside the scan: the target's rays must surround the object (not at a scan edge)
    if n == 0 or min(int(side[q[:, 0], q[:, 1]].sum()) for side in sides) < cfg.min_verifiable:
        return None
    return int(in_f.sum()), n, float(foot.sum() / (foot.sum() + ring.sum()))


def _object_rays(P, origin, u, rng_end, points_map, cfg: IntegrityConfig):
    """(rays through, rays through + returns on) a reference object: target returns within
    ``object_hit_m`` of its points are on it; target rays passing within ``object_core_m`` of one of its
    points and returning ``through_margin_m`` or more beyond that point passed through it."""
    cen = P.mean(axis=0)
    R = float(np.linalg.norm(P - cen, axis=1).max()) + cfg.object_hit_m
    dc = float(np.linalg.norm(cen - origin))
    if dc <= R:
        return None
    cand = np.flatnonzero((u @ ((cen - origin) / dc) >= np.cos(np.arcsin(R / dc))) & (rng_end > dc - R))
    if not len(cand):
        return None
    tree = cKDTree(P)
    hit = np.isfinite(tree.query(points_map[cand], distance_upper_bound=cfg.object_hit_m)[0])
    rays = cand[~hit]
    through = 0
    if len(rays):
        s = np.arange(dc - R, dc + R, cfg.object_core_m / 2)
        before = s[None, :] <= (rng_end[rays, None] - cfg.through_margin_m)  # (rays, samples)
        ray, step = np.nonzero(before)  # only samples short of the return can pass through
        S = origin + u[rays[ray]] * s[step, None]
        near = np.isfinite(tree.query(S, distance_upper_bound=cfg.object_core_m)[0])
        through = len(np.unique(ray[near]))
    n = through + int(hit.sum())
    return (through, n) if n else None


def registration_residuals(pose) -> tuple[np.ndarray, np.ndarray]:
    """(points in the map frame, unscaled whitened squared residuals) of a registered frame (``TargetPose``)."""
    r = pose.result
    if not r.ok:
        return np.zeros((0, 3)), np.zeros(0)
    return transform_points(r.T_target_source, r.source_points), r.mahalanobis2 * r.residual_scale**2
