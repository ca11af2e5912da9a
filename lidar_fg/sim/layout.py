"""Shared parts of the scenario builders: the drawn :class:`Scenario`, the :class:`Layout` that keeps placed
things clear of paths, and placement of common furniture, mounts and walking paths (local metric frame)."""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass

import numpy as np

from lidar_fg.sim import meshes as mk
from lidar_fg.sim.actors import Actor, Pedestrian, poses_from_ypr, smooth_loop, smooth_polyline
from lidar_fg.sim.meshes import Mesh
from lidar_fg.sim.scene import Ground, StaticScene


@dataclass
class Scenario:
    """A drawn scene. ``T_local_reference`` is fixed; the target is fixed (``T_local_target_fixed``) or rides
    the rig (``target_pose(tau) -> (N, 4, 4)``).

    ``has_nav``: the target carries GNSS + AHRS (None: when it is mobile); ``T_local_target_initial``: a rough
    initial pose written as the target's ``T_world_sensor`` (None: none written); ``draws``: what a randomised
    builder drew, recorded in truth/scene.json.
    """

    name: str
    static: StaticScene
    actors: list[Actor]
    T_local_reference: np.ndarray
    rig: Actor | None = None
    target_pose: Callable[[np.ndarray], np.ndarray] | None = None
    T_local_target_fixed: np.ndarray | None = None
    rig_speed: float = 0.0
    has_nav: bool | None = None
    T_local_target_initial: np.ndarray | None = None
    draws: dict | None = None

    @property
    def target_is_mobile(self) -> bool:
        return self.target_pose is not None

    def T_local_target(self, tau: np.ndarray) -> np.ndarray:
        tau = np.atleast_1d(np.asarray(tau, dtype=np.float64))
        if self.target_pose is not None:
            return self.target_pose(tau)
        return np.broadcast_to(self.T_local_target_fixed, (len(tau), 4, 4)).copy()


class Layout:
    """Keeps clear of paths and placed objects while the builders place things by rejection sampling."""

    def __init__(self, rng: np.random.Generator):
        self.rng = rng
        self.circles: list[tuple[np.ndarray, float]] = []
        self.path_pts = np.zeros((0, 2))
        self.path_clear = np.zeros(0)

    def add_path(self, xy: np.ndarray, clearance: float) -> None:
        s = np.concatenate([[0], np.cumsum(np.linalg.norm(np.diff(xy, axis=0), axis=1))])
        keep = np.searchsorted(s, np.arange(0, s[-1], 0.5)) if s[-1] > 0 else [0]
        self.path_pts = np.concatenate([self.path_pts, xy[keep]])
        self.path_clear = np.concatenate([self.path_clear, np.full(len(keep), clearance)])

    def free(self, xy, r: float, paths: bool = True) -> bool:
        xy = np.asarray(xy, dtype=np.float64)
        for c, rc in self.circles:
            if np.linalg.norm(xy - c) < r + rc:
                return False
        if paths and len(self.path_pts):
            d = np.linalg.norm(self.path_pts - xy, axis=1)
            if np.any(d < r + self.path_clear):
                return False
        return True

    def place(self, box_lo, box_hi, r: float, tries: int = 200, paths: bool = True) -> np.ndarray | None:
        for _ in range(tries):
            xy = self.rng.uniform(box_lo, box_hi)
            if self.free(xy, r, paths):
                self.circles.append((xy, r))
                return xy
        return None


class VectorisedLayout(Layout):
    """A :class:`Layout` whose checks are vectorised over the placed circles and path points (for crowded
    scenes; the hand-built scenarios keep :class:`Layout`, whose float results these need not match bit for bit)."""

    def __init__(self, rng: np.random.Generator):
        super().__init__(rng)
        self._c = np.zeros((0, 2))
        self._rc = np.zeros(0)

    def free(self, xy, r: float, paths: bool = True) -> bool:
        return self.free_all(xy, r, paths)

    def free_all(self, xys, r: float, paths: bool = True, path_points: slice = slice(None)) -> bool:
        """Whether a circle of radius ``r`` is free at every point of ``xys`` (N, 2): clear of every placed
        circle and, with ``paths``, of the path points ``path_points`` (all by default, in the order added)."""
        xys = np.asarray(xys, dtype=np.float64).reshape(-1, 1, 2)
        if len(self._c) != len(self.circles):  # circles are only ever appended
            new = self.circles[len(self._c):]
            self._c = np.concatenate([self._c, np.array([c for c, _ in new], float).reshape(-1, 2)])
            self._rc = np.concatenate([self._rc, np.array([rc for _, rc in new], float)])
        if len(self._c) and np.any(np.linalg.norm(xys - self._c, axis=2) < r + self._rc):
            return False
        pts, clear = self.path_pts[path_points], self.path_clear[path_points]
        return not (paths and len(pts) and np.any(np.linalg.norm(xys - pts, axis=2) < r + clear))


def draw_count(rng: np.random.Generator, rng_pair: tuple[int, int]) -> int:
    """A count drawn uniformly from the inclusive range ``rng_pair`` (no draw when it holds one value)."""
    lo, hi = int(rng_pair[0]), int(rng_pair[1])
    return int(rng.integers(lo, hi + 1)) if hi > lo else lo


def walker_path(rng: np.random.Generator, lo, hi, loop_prob: float = 0.6) -> tuple[np.ndarray, str]:
    """A smooth loop (probability ``loop_prob``) or a smoothed polyline walked back and forth, inside [lo, hi]."""
    lo, hi = np.asarray(lo, float), np.asarray(hi, float)
    if rng.random() < loop_prob:
        ext = hi - lo
        r = rng.uniform(0.15, 0.4, 2) * ext
        c = rng.uniform(lo + r, hi - r)
        return smooth_loop(rng, c, r), "loop"
    pts = rng.uniform(lo, hi, (int(rng.integers(2, 5)), 2))
    return smooth_polyline(pts), "pingpong"


class IdCounter:
    """Consecutive actor ids from 1."""

    def __init__(self):
        self.n = 0

    def __call__(self) -> int:
        self.n += 1
        return self.n


def place_benches(rng, lay: Layout, ground: Ground, n: int, lo, hi,
                  parts: list[Mesh]) -> list[tuple[np.ndarray, float]]:
    """Up to ``n`` benches in free places; returns their seats (xy, heading of a sitting person)."""
    seats = []
    for _ in range(n):
        xy = lay.place(lo, hi, 1.1)
        if xy is None:
            continue
        yaw = float(rng.uniform(-np.pi, np.pi))
        parts.append(mk.bench((*xy, float(ground.z_at(*xy))), yaw))
        back = mk.rot_z(yaw) @ [0.0, 0.08, 0.0]
        seats.append((xy + back[:2], yaw - np.pi / 2))
    return seats


def place_trees(rng, lay: Layout, ground: Ground, n: int, lo, hi, parts: list[Mesh], planter: bool = False) -> None:
    """Up to ``n`` trees (some conifers) in free places, optionally in planters."""
    for _ in range(n):
        xy = lay.place(lo, hi, 2.0 if planter else 1.5, paths=True)
        if xy is None:
            continue
        z = float(ground.z_at(*xy))
        if planter:
            parts.append(mk.box((1.8, 1.8, 0.6), (*xy, z + 0.3), float(rng.uniform(0, np.pi)), 0.35))
            z += 0.6
        parts.append(mk.tree((*xy, z), rng, float(rng.uniform(3.0, 6.0) if planter else rng.uniform(4.5, 10.0)),
                            conifer=bool(rng.random() < 0.2)))


def place_poles(rng, lay: Layout, ground: Ground, n: int, lo, hi, parts: list[Mesh]) -> None:
    """Up to ``n`` poles (most with a lamp arm) in free places."""
    for _ in range(n):
        xy = lay.place(lo, hi, 0.5)
        if xy is not None:
            h = float(rng.uniform(3.0, 5.0))
            m = mk.pole((*xy, float(ground.z_at(*xy))), h, lamp=bool(rng.random() < 0.7))
            c = np.array([*xy, 0.0])
            yaw = float(rng.uniform(-np.pi, np.pi))
            T = np.eye(4)
            T[:3, :3] = mk.rot_z(yaw)
            T[:3, 3] = c - mk.rot_z(yaw) @ c
            parts.append(m.transformed(T))


def handheld_mount(rng: np.random.Generator, person: Pedestrian, pitch_deg: float) -> tuple[np.ndarray, Mesh]:
    """T_body_sensor in front of the chest, and the scanner + pole + GNSS antenna mesh in the body frame."""
    z = 0.92 * person.size[2]
    T = poses_from_ypr(np.array([[0.38, 0.0, z]]), 0.0, np.radians(pitch_deg))[0]
    parts = [mk.box((0.09, 0.1, 0.08), (0, 0, 0), 0, 0.3), mk.cylinder(0.012, 0.29, (0, 0, 0.04), 6, 0.4),
             mk.cylinder(0.075, 0.03, (0, 0, 0.29), 10, 0.6), mk.cylinder(0.015, 0.5, (-0.05, 0, -0.5), 6, 0.3)]
    return T, Mesh.concat(parts).transformed(T)


def hand_sway(rng: np.random.Generator, f_step: float, amp_deg=(1.2, 1.2, 2.0)):
    """Hand-held attitude sway: gait-rate oscillation plus slow wander, as T_mount_sensor(tau)."""
    amp = np.radians(amp_deg)
    ph = rng.uniform(0, 2 * np.pi, 6)
    slow = rng.uniform(0.07, 0.25, 3)

    def T(tau: np.ndarray) -> np.ndarray:
        r = amp[0] * (0.5 * np.sin(2 * np.pi * f_step * tau + ph[0]) + 0.5 * np.sin(2 * np.pi * slow[0] * tau + ph[3]))
        p = amp[1] * (0.5 * np.sin(4 * np.pi * f_step * tau + ph[1]) + 0.5 * np.sin(2 * np.pi * slow[1] * tau + ph[4]))
        y = amp[2] * (0.4 * np.sin(2 * np.pi * f_step * tau + ph[2]) + 0.6 * np.sin(2 * np.pi * slow[2] * tau + ph[5]))
        return poses_from_ypr(np.zeros((len(tau), 3)), y, p, r)

    return T


def look_at_yaw(frm, to) -> float:
    """Yaw (rad) of the horizontal direction from ``frm`` to ``to``."""
    d = np.asarray(to, float)[:2] - np.asarray(frm, float)[:2]
    return float(np.arctan2(d[1], d[0]))


def tripod_legs(xy, z: float, h: float) -> list[Mesh]:
    """Three legs from the ground at height ``z`` under ``xy`` up to a head ``h`` above it."""
    legs = []
    for k in range(3):
        aa = 2 * np.pi * k / 3
        leg = mk.cylinder(0.015, h - 0.1, (0, 0, 0), 5, 0.4)
        leg.vertices[:, :2] += np.outer(1 - leg.vertices[:, 2] / (h - 0.1), [0.45 * np.cos(aa), 0.45 * np.sin(aa)])
        legs.append(leg.translated([*xy, z]))
    return legs
