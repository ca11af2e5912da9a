"""Shared parts of the scenario builders: the drawn :class:`Scenario`, the :class:`Layout` that keeps placed
things clear of paths, and placement of common furniture, mounts and walking paths (local metric frame)."""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass, field

import numpy as np

from lidar_fg.sim import meshes as mk
from lidar_fg.sim.actors import Actor, Car, Pedestrian, poses_from_ypr, smooth_loop, smooth_polyline
from lidar_fg.sim.meshes import Mesh
from lidar_fg.sim.scene import Ground, StaticScene


@dataclass
class TargetSpec:
    """One more mobile target of a scenario with several: its scanner ``name``, the ``rig`` actor carrying it
    (the target never sees it), its pose ``target_pose(tau) -> (N, 4, 4)`` (local frame), the rig's ``speed``
    (m/s) and ``kind`` ("car" | "walker"). It carries GNSS + AHRS when ``has_nav``."""

    name: str
    rig: Actor
    target_pose: Callable[[np.ndarray], np.ndarray]
    speed: float
    kind: str
    has_nav: bool = True


@dataclass
class Scenario:
    """A drawn scene. ``T_local_reference`` is fixed; the target is fixed (``T_local_target_fixed``) or rides
    the rig (``target_pose(tau) -> (N, 4, 4)``).

    ``has_nav``: the target carries GNSS + AHRS (None: when it is mobile); ``T_local_target_initial``: a rough
    initial pose written as the target's ``T_world_sensor`` (None: none written); ``draws``: what a randomised
    builder drew, recorded in truth/scene.json.

    Several scanners (``city``): the first reference (scanner ``reference``) and the first target (scanner
    ``target_name``, of ``target_kind``) stay in the fields above; ``extra_references`` holds the others as
    (name, T_local_reference) and ``extra_targets`` the other targets (all mobile).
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
    target_name: str = "target"
    target_kind: str | None = None
    extra_references: list[tuple[str, np.ndarray]] = field(default_factory=list)
    extra_targets: list[TargetSpec] = field(default_factory=list)

    @property
    def target_is_mobile(self) -> bool:
        return self.target_pose is not None

    @property
    def several(self) -> bool:
        """More than one reference or target."""
        return bool(self.extra_references or self.extra_targets)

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


def person_rig(rng: np.random.Generator, motion, ground: Ground, ids: IdCounter,
               pitch_deg: tuple[float, float] = (5.0, 15.0)) -> tuple[Pedestrian, Callable, np.ndarray, float]:
    """A person walking ``motion`` with a target held in front of the chest, pitched down by a draw from
    ``pitch_deg``, with gait sway: (the rig actor, T_local_sensor(tau), T_body_mount, pitch in deg)."""
    probe = Pedestrian(0, motion, ground, np.random.default_rng(rng.integers(1 << 31)), "walk")
    pitch = float(rng.uniform(*pitch_deg))
    T_body_mount, extra = handheld_mount(rng, probe, pitch)
    rig = Pedestrian(ids(), motion, ground, np.random.default_rng(rng.integers(1 << 31)), "walk",
                     height=float(probe.size[2]), extra_body=extra, kind="rig_person")
    sway = hand_sway(rng, rig.f_stride)

    def pose(tau: np.ndarray) -> np.ndarray:
        return rig.part_poses(tau)[0][0] @ T_body_mount @ sway(tau)

    return rig, pose, T_body_mount, pitch


def roof_rig(rng: np.random.Generator, motion, ground: Ground, ids: IdCounter,
             pitch_deg: tuple[float, float] = (2.0, 6.0)) -> tuple[Car, Callable, np.ndarray, float]:
    """A car driving ``motion`` with a target on a roof rack, pitched down by a draw from ``pitch_deg``:
    (the rig actor, T_local_sensor(tau), T_car_mount, pitch in deg)."""
    rig_rng = np.random.default_rng(rng.integers(1 << 31))
    size = (float(rig_rng.uniform(4.3, 4.8)), 1.8, float(rig_rng.uniform(1.45, 1.6)))
    pitch = float(rng.uniform(*pitch_deg))
    T_car_mount = poses_from_ypr(np.array([[0.25 * size[0], 0.0, size[2] + 0.22]]), 0.0, np.radians(pitch))[0]
    rack = Mesh.concat([mk.box((1.2, 1.3, 0.06), (0.1 * size[0], 0, size[2] + 0.05), 0, 0.3),
                        mk.box((0.09, 0.1, 0.08), (0, 0, 0), 0, 0.3).transformed(T_car_mount),
                        mk.cylinder(0.075, 0.03, (0, 0, 0.29), 10, 0.6).transformed(T_car_mount)])
    rig = Car(ids(), motion, ground, rig_rng, extra_body=rack, kind="rig_vehicle", size=size)

    def pose(tau: np.ndarray) -> np.ndarray:
        return rig.base_pose(tau)[0] @ T_car_mount

    return rig, pose, T_car_mount, pitch


def _on_axis(axis: str, u, n) -> tuple:
    """(x, y) of the point ``u`` along and ``n`` across a line along local ``axis`` ("x" or "y")."""
    return (u, n) if axis == "x" else (n, u)


def building_row(rng: np.random.Generator, ground: Ground, parts: list[Mesh], u0: float, u1: float, edge: float,
                 side: int, axis: str = "x", depth: tuple[float, float] = (10.0, 20.0),
                 height: tuple[float, float] = (6.0, 30.0), clip: bool = False) -> int:
    """A row of buildings along local ``axis`` from ``u0`` (the last one may reach past ``u1`` unless ``clip``),
    their facades 0-3 m behind the line ``edge`` on its ``side`` (+1 / -1 across the axis), 10-35 m wide with
    gaps now and then, with balconies, pillars and signs on the facade; returns how many were placed."""
    u, n = u0, 0
    while u < u1:
        bw = rng.uniform(10, 35)
        gap = rng.uniform(0, 10) if rng.random() < 0.4 else 0.0
        setback = rng.uniform(0, 3)
        bd, bh = rng.uniform(*depth), rng.uniform(*height)
        if clip:
            bw = min(bw, u1 - u)
            if bw < 4.0:
                break
        cu = u + bw / 2
        cn = edge + side * (setback + bd / 2)
        z0 = float(ground.z_at(*_on_axis(axis, cu, edge)))
        parts.append(mk.box(_on_axis(axis, bw, bd) + (bh + 1,), (*_on_axis(axis, cu, cn), z0 + bh / 2 - 0.5), 0,
                            float(rng.uniform(0.2, 0.5))))
        n += 1
        for _ in range(int(rng.integers(0, 6))):  # balconies, pillars, signs
            fu = cu + rng.uniform(-bw / 2 + 1, bw / 2 - 1)
            fz = z0 + rng.uniform(0.5, bh - 1)
            sw, sd, sh = rng.uniform(1, 4), rng.uniform(0.3, 1.2), rng.uniform(0.1, 1.0)
            parts.append(mk.box(_on_axis(axis, sw, sd) + (sh,), (*_on_axis(axis, fu, edge + side * setback), fz), 0,
                                float(rng.uniform(0.2, 0.7))))
        u += bw + gap
    return n


def sidewalk_furniture(rng: np.random.Generator, ground: Ground, lay: Layout, parts: list[Mesh], u0: float,
                       u1: float, n_pole: float, n_tree: float, axis: str = "x",
                       lamp_yaw: float | None = None) -> None:
    """Street lights every 25-35 m on the line ``n_pole`` and trees every 8-15 m (six in ten places) on the line
    ``n_tree`` (across a line along local ``axis``), from ``u0`` to ``u1``, reserved in ``lay``. ``lamp_yaw``
    turns the lamp arms (None: along +x)."""
    u = u0 + rng.uniform(0, 10)
    while u < u1:
        xy = _on_axis(axis, u, n_pole)
        pole = mk.pole((*xy, float(ground.z_at(*xy))), float(rng.uniform(6, 8)), 0.1, True)
        if lamp_yaw is not None:
            T = np.eye(4)
            T[:3, :3] = mk.rot_z(lamp_yaw)
            T[:3, 3] = np.array([*xy, 0.0]) - mk.rot_z(lamp_yaw) @ np.array([*xy, 0.0])
            pole = pole.transformed(T)
        parts.append(pole)
        lay.circles.append((np.array(xy), 0.4))
        u += rng.uniform(25, 35)
    u = u0 + rng.uniform(0, 8)
    while u < u1:
        if rng.random() < 0.6:
            xy = _on_axis(axis, u, n_tree)
            parts.append(mk.tree((*xy, float(ground.z_at(*xy))), rng, float(rng.uniform(5, 9))))
            lay.circles.append((np.array(xy), 0.8))
        u += rng.uniform(8, 15)
