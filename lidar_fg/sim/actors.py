"""Moving actors: pedestrians (walking, running, standing, sitting, jumping), cars, cyclists, moving boxes
(carts, delivery robots), and the mobile rig.

Actors are articulated from rigid parts (torso with head and arms, two swinging legs; a car body). Each
part's mesh lives in its own part frame near the origin with its own Open3D scene, built once; a ray is
cast in the part frame of the part's pose at the ray's own time (exact continuous-time motion, no slicing).
Times ``tau`` are seconds since the start of the simulation, on the reference (GNSS) clock.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from lidar_fg.sim.meshes import Mesh, box, capsule, cylinder, ellipsoid, segment
from lidar_fg.sim.scene import Ground, cast_scene

KINDS = ("pedestrian", "runner", "standing", "sitting", "jumper", "car", "parked_car", "rig_person", "rig_vehicle",
         "cyclist", "box", "rig_robot")


def poses_from_ypr(xyz: np.ndarray, yaw: np.ndarray, pitch: np.ndarray | float = 0.0,
                   roll: np.ndarray | float = 0.0) -> np.ndarray:
    """(N, 4, 4) transforms from positions and intrinsic Z-Y-X angles (rad), the AHRS convention."""
    xyz = np.asarray(xyz, dtype=np.float64).reshape(-1, 3)
    n = len(xyz)
    y, p, r = (np.broadcast_to(np.asarray(a, dtype=np.float64), (n,)) for a in (yaw, pitch, roll))
    cy, sy, cp, sp, cr, sr = np.cos(y), np.sin(y), np.cos(p), np.sin(p), np.cos(r), np.sin(r)
    T = np.zeros((n, 4, 4))
    T[:, 0, 0] = cy * cp
    T[:, 0, 1] = cy * sp * sr - sy * cr
    T[:, 0, 2] = cy * sp * cr + sy * sr
    T[:, 1, 0] = sy * cp
    T[:, 1, 1] = sy * sp * sr + cy * cr
    T[:, 1, 2] = sy * sp * cr - cy * sr
    T[:, 2, 0] = -sp
    T[:, 2, 1] = cp * sr
    T[:, 2, 2] = cp * cr
    T[:, :3, 3] = xyz
    T[:, 3, 3] = 1.0
    return T


# ----------------------------------------------------------------------------------------------- motion
@dataclass
class PathMotion:
    """Motion along a 2-D polyline at a (gently varying) speed; ``mode`` loop | pingpong | once."""

    xy: np.ndarray
    speed: float
    s0: float = 0.0
    mode: str = "loop"
    speed_var: float = 0.05
    speed_freq: float = 0.1
    phase: float = 0.0
    _s: np.ndarray = field(init=False, repr=False)
    _heading: np.ndarray = field(init=False, repr=False)

    def __post_init__(self) -> None:
        self.xy = np.asarray(self.xy, dtype=np.float64)
        seg = np.linalg.norm(np.diff(self.xy, axis=0), axis=1)
        self._s = np.concatenate([[0.0], np.cumsum(seg)])
        d = np.gradient(self.xy, self._s, axis=0)
        self._heading = np.unwrap(np.arctan2(d[:, 1], d[:, 0]))

    @property
    def length(self) -> float:
        return float(self._s[-1])

    @property
    def max_speed(self) -> float:
        return self.speed * (1 + self.speed_var)

    def state(self, tau: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """(xy (N, 2), heading (N,), visible (N,)) at times ``tau``."""
        tau = np.asarray(tau, dtype=np.float64)
        w = 2 * np.pi * self.speed_freq
        s = self.s0 + self.speed * tau + self.speed * self.speed_var / w * np.sin(w * tau + self.phase)
        L = self.length
        back = np.zeros(s.shape, bool)
        visible = np.ones(s.shape, bool)
        if self.mode == "loop":
            s = np.mod(s, L)
        elif self.mode == "pingpong":
            m = np.mod(s, 2 * L)
            back = m > L
            s = np.where(back, 2 * L - m, m)
        else:
            visible = (s >= 0) & (s <= L)
            s = np.clip(s, 0, L)
        xy = np.stack([np.interp(s, self._s, self.xy[:, 0]), np.interp(s, self._s, self.xy[:, 1])], -1)
        heading = np.interp(s, self._s, self._heading) + np.where(back, np.pi, 0.0)
        return xy, heading, visible


@dataclass
class RouteMotion(PathMotion):
    """Driving a route once (``mode`` "once"): at most ``speed`` (with a slow +-``speed_var`` wander along the
    route), slowing for bends to keep the lateral acceleration within ``lateral_acc`` (m/s^2), speeding up at
    ``accel`` and braking at ``decel`` (m/s^2). ``s0`` is the distance along the route at tau = 0; the actor
    is visible while it is on the route."""

    lateral_acc: float = 2.5
    accel: float = 1.5
    decel: float = 2.5
    _t: np.ndarray = field(init=False, repr=False)

    def __post_init__(self) -> None:
        super().__post_init__()
        s, h = self._s, self._heading
        ds = np.maximum(np.diff(s), 1e-9)
        curv = np.abs(np.diff(h)) / ds
        curv = np.maximum(np.concatenate([curv[:1], curv]), np.concatenate([curv, curv[-1:]]))
        wander = 1.0 + self.speed_var * np.sin(2 * np.pi * self.speed_freq * s / max(self.speed, 0.1) + self.phase)
        v = np.minimum(self.speed * wander, np.sqrt(self.lateral_acc / np.maximum(curv, 1e-9)))
        v = np.maximum(v, 0.5)
        for i in range(1, len(v)):  # speeding up
            v[i] = min(v[i], np.sqrt(v[i - 1] ** 2 + 2 * self.accel * ds[i - 1]))
        for i in range(len(v) - 2, -1, -1):  # braking ahead of a bend
            v[i] = min(v[i], np.sqrt(v[i + 1] ** 2 + 2 * self.decel * ds[i]))
        self._t = np.concatenate([[0.0], np.cumsum(2 * ds / (v[1:] + v[:-1]))])

    def time_at(self, s: np.ndarray | float) -> np.ndarray:
        """Seconds from the route's start to distance ``s`` along it."""
        return np.interp(s, self._s, self._t)

    def distance_at(self, t: np.ndarray | float) -> np.ndarray:
        """Distance along the route ``t`` seconds after its start."""
        return np.interp(t, self._t, self._s)

    def state(self, tau: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        t = self.time_at(self.s0) + np.asarray(tau, dtype=np.float64)
        s = self.distance_at(t)
        visible = (t >= 0) & (t <= self._t[-1])
        xy = np.stack([np.interp(s, self._s, self.xy[:, 0]), np.interp(s, self._s, self.xy[:, 1])], -1)
        return xy, np.interp(s, self._s, self._heading), visible


@dataclass
class StaticMotion:
    """A fixed place and heading."""

    xy0: np.ndarray
    heading0: float
    speed: float = 0.0
    max_speed: float = 0.0

    def state(self, tau: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        tau = np.asarray(tau, dtype=np.float64)
        xy = np.broadcast_to(np.asarray(self.xy0, dtype=np.float64), (*tau.shape, 2)).copy()
        return xy, np.full(tau.shape, float(self.heading0)), np.ones(tau.shape, bool)


def smooth_loop(rng: np.random.Generator, center, radii, n: int = 400, wobble: float = 0.15) -> np.ndarray:
    """A closed, smooth, slightly irregular loop (ellipse with low-frequency radial noise)."""
    a = np.linspace(0, 2 * np.pi, n)
    k = np.arange(2, 5)
    amp = rng.normal(0, wobble / k)
    ph = rng.uniform(0, 2 * np.pi, len(k))
    r = 1 + (amp[None] * np.sin(k[None] * a[:, None] + ph[None])).sum(1)
    r[-1] = r[0]
    return np.stack([center[0] + radii[0] * r * np.cos(a), center[1] + radii[1] * r * np.sin(a)], 1)


def smooth_polyline(points: np.ndarray, n: int = 400) -> np.ndarray:
    """A densely resampled smooth curve through ``points`` (Chaikin corner cutting)."""
    p = np.asarray(points, dtype=np.float64)
    for _ in range(4):
        q = 0.75 * p[:-1] + 0.25 * p[1:]
        r = 0.25 * p[:-1] + 0.75 * p[1:]
        p = np.concatenate([p[:1], np.stack([q, r], 1).reshape(-1, 2), p[-1:]])
    s = np.concatenate([[0], np.cumsum(np.linalg.norm(np.diff(p, axis=0), axis=1))])
    si = np.linspace(0, s[-1], n)
    return np.stack([np.interp(si, s, p[:, 0]), np.interp(si, s, p[:, 1])], 1)


# ------------------------------------------------------------------------------------------------ parts
class Part:
    """A rigid part: its mesh in the part frame and the Open3D scene built from it."""

    def __init__(self, mesh: Mesh):
        import open3d as o3d

        self.mesh = mesh
        self.scene = o3d.t.geometry.RaycastingScene()
        self.scene.add_triangles(o3d.core.Tensor(mesh.vertices.astype(np.float32)),
                                 o3d.core.Tensor(mesh.triangles.astype(np.uint32)))
        self.refl = np.append(mesh.reflectivity, np.float32(0.0))

    def cast(self, T_local_part: np.ndarray, origins: np.ndarray, dirs: np.ndarray):
        """Cast local-frame rays against the part posed per ray at ``T_local_part`` (N, 4, 4)."""
        R = T_local_part[:, :3, :3]
        o = np.einsum("nji,nj->ni", R, origins - T_local_part[:, :3, 3])
        d = np.einsum("nji,nj->ni", R, dirs)
        return cast_scene(self.scene, self.refl, o, d)


class Actor:
    """Base actor: a motion on the ground plus parts; :meth:`part_poses` gives T_local_part at times tau."""

    kind = "actor"

    def __init__(self, actor_id: int, motion, ground: Ground, size: tuple[float, float, float],
                 parts: list[Part], z_base: float = 0.0):
        self.id = actor_id
        self.motion = motion
        self.ground = ground
        self.size = np.asarray(size, dtype=np.float64)
        self.parts = parts
        self.z_base = z_base
        self.radius = 0.5 * float(np.linalg.norm(self.size)) + 0.3

    def base_pose(self, tau: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """(T_local_actor (N, 4, 4) with the actor origin on the ground, visible (N,))."""
        xy, heading, vis = self.motion.state(tau)
        z = self.ground.z_at(xy[:, 0], xy[:, 1]) + self.z_base
        return poses_from_ypr(np.column_stack([xy, z]), heading), vis

    def part_poses(self, tau: np.ndarray) -> tuple[list[np.ndarray], np.ndarray]:
        """(T_local_part (N, 4, 4) per part, visible (N,)) at times ``tau``."""
        T, vis = self.base_pose(tau)
        return [T] * len(self.parts), vis

    def center_offset(self, tau: np.ndarray) -> np.ndarray:
        """Box centre in the actor frame (N, 3)."""
        return np.tile([0.0, 0.0, self.size[2] / 2], (len(np.atleast_1d(tau)), 1))

    def track(self, tau: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Truth track: box centre (N, 3) local, yaw (N,), visible (N,)."""
        tau = np.atleast_1d(np.asarray(tau, dtype=np.float64))
        T, vis = self.base_pose(tau)
        c = np.einsum("nij,nj->ni", T[:, :3, :3], self.center_offset(tau)) + T[:, :3, 3]
        yaw = np.arctan2(T[:, 1, 0], T[:, 0, 0])
        return c, yaw, vis

    def bound(self, tau0: float, tau1: float) -> tuple[np.ndarray, float, bool]:
        """A sphere (centre, radius) holding the actor over [tau0, tau1], and whether it is visible then."""
        xy, _, vis = self.motion.state(np.array([tau0, 0.5 * (tau0 + tau1), tau1]))
        z = float(self.ground.z_at(xy[1, 0], xy[1, 1])) + self.z_base + 0.5 * self.size[2]
        r = self.radius + self.motion.max_speed * 0.5 * (tau1 - tau0) + 0.05
        return np.array([xy[1, 0], xy[1, 1], z]), r, bool(vis.any())

    def cast(self, origins: np.ndarray, dirs: np.ndarray, tau: np.ndarray):
        """Nearest hit over all parts, each posed at the ray's own time."""
        poses, vis = self.part_poses(tau)
        best_t = np.full(len(origins), np.inf)
        best_c = np.zeros(len(origins))
        best_r = np.zeros(len(origins))
        for part, T in zip(self.parts, poses, strict=True):
            t, c, r = part.cast(T, origins, dirs)
            m = t < best_t
            best_t[m], best_c[m], best_r[m] = t[m], c[m], r[m]
        best_t[~vis] = np.inf
        return best_t, best_c, best_r


class Pedestrian(Actor):
    """A person: torso + head + arms, two legs swinging about the hips; posture walk/run/stand/sit/jump."""

    def __init__(self, actor_id: int, motion, ground: Ground, rng: np.random.Generator, posture: str = "walk",
                 height: float | None = None, z_base: float = 0.0, extra_body: Mesh | None = None,
                 kind: str = "pedestrian"):
        self.kind = kind
        self.posture = posture
        H = height if height is not None else float(rng.uniform(1.55, 1.92))
        s = H / 1.75
        self.leg_len = 0.47 * H
        self.hip_w = 0.09 * s
        shirt, skin, trousers = rng.uniform(0.1, 0.7), 0.35, rng.uniform(0.08, 0.4)
        torso_len = 0.36 * H
        torso = capsule(0.17 * s, torso_len, refl=shirt).translated([0, 0, self.leg_len + torso_len + 0.02])
        torso.vertices[:, 1] *= 1.35  # shoulders wider than deep
        head = ellipsoid((0.095 * s, 0.08 * s, 0.115 * s), (0, 0, H - 0.115 * s), 4, refl=skin)
        arms = [capsule(0.045 * s, 0.36 * H, refl=shirt).translated([0, sy * 0.25 * s, self.leg_len + torso_len])
                for sy in (-1, 1)]
        body = Mesh.concat([torso, head, *arms] + ([extra_body] if extra_body is not None else []))
        legs = [capsule(0.075 * s, self.leg_len, refl=trousers) for _ in range(2)]
        parts = [Part(body), Part(legs[0]), Part(legs[1])]
        depth = 0.45 * s if posture != "sit" else 0.9 * s
        super().__init__(actor_id, motion, ground, (depth, 0.55 * s, H), parts, z_base)
        speed = getattr(motion, "speed", 0.0)
        stride = 0.78 * H if posture != "run" else 1.3 * H
        self.f_stride = speed / stride if speed > 0 else 0.0
        self.swing = {"walk": np.radians(24), "run": np.radians(40)}.get(posture, 0.0)
        self.gait_phase = float(rng.uniform(0, 2 * np.pi))
        self.jump_height = float(rng.uniform(0.25, 0.6)) if posture == "jump" else 0.0
        self.jump_period = float(rng.uniform(0.75, 1.05))
        if posture != "sit":  # box depth covers swinging legs and anything carried in front
            reach = self.leg_len * np.sin(self.swing) + 0.08 * s
            self.size[0] = 2 * max(float(np.abs(body.vertices[:, 0]).max()), reach, 0.225 * s)
        self.radius = 0.5 * float(np.linalg.norm(self.size)) + 0.3 + self.jump_height
        self.sway_freq = float(rng.uniform(0.1, 0.3))
        if posture == "sit":  # thighs forward at seat height: a shorter, deeper box
            self.size = np.array([0.9 * self.leg_len + 0.3, 0.55 * s, H - self.leg_len + 0.15])

    def _body_z(self, tau: np.ndarray) -> np.ndarray:
        if self.posture == "jump":
            ph = np.mod(tau / self.jump_period + self.gait_phase / (2 * np.pi), 1.0)
            return self.jump_height * 4 * ph * (1 - ph)
        if self.posture == "sit":
            return np.full(tau.shape, 0.47 - self.leg_len)
        if self.f_stride > 0:
            return 0.025 * np.cos(4 * np.pi * self.f_stride * tau + 2 * self.gait_phase)
        return np.zeros(tau.shape)

    def base_pose(self, tau: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        tau = np.atleast_1d(np.asarray(tau, dtype=np.float64))
        T, vis = super().base_pose(tau)
        if self.posture in ("stand", "sit"):  # idle sway
            a = np.radians(1.5) * np.sin(2 * np.pi * self.sway_freq * tau + self.gait_phase)
            T = T @ poses_from_ypr(np.zeros((len(tau), 3)), a)
        T[:, 2, 3] += self._body_z(tau)
        return T, vis

    def center_offset(self, tau: np.ndarray) -> np.ndarray:
        n = len(np.atleast_1d(tau))
        if self.posture == "sit":
            return np.tile([0.45 * self.leg_len - 0.15, 0.0, self.leg_len - 0.15 + self.size[2] / 2], (n, 1))
        return np.tile([0.0, 0.0, self.size[2] / 2], (n, 1))

    def leg_angles(self, tau: np.ndarray) -> np.ndarray:
        tau = np.atleast_1d(tau)
        if self.posture == "sit":
            return np.full(tau.shape, np.radians(-80.0))
        if self.posture == "jump":
            return np.radians(8.0) * np.sin(2 * np.pi * tau / self.jump_period)
        return self.swing * np.sin(2 * np.pi * self.f_stride * tau + self.gait_phase)

    def part_poses(self, tau: np.ndarray) -> tuple[list[np.ndarray], np.ndarray]:
        T, vis = self.base_pose(tau)
        a = self.leg_angles(tau)
        out = [T]
        signs = (1.0, 1.0) if self.posture in ("sit", "jump") else (1.0, -1.0)
        ca, sa = np.cos(a), np.sin(a)
        for side, sign in zip((1.0, -1.0), signs, strict=True):
            # T @ [Ry(sign * a) | hip]: rotate the x and z columns, offset by the hip in the body frame
            L = T.copy()
            L[:, :3, 0] = ca[:, None] * T[:, :3, 0] - sign * sa[:, None] * T[:, :3, 2]
            L[:, :3, 2] = sign * sa[:, None] * T[:, :3, 0] + ca[:, None] * T[:, :3, 2]
            L[:, :3, 3] = T[:, :3, 3] + side * self.hip_w * T[:, :3, 1] + self.leg_len * T[:, :3, 2]
            out.append(L)
        return out, vis


def car_mesh(rng: np.random.Generator, length: float, width: float, height: float, paint: float) -> Mesh:
    """Car body in its own frame: origin on the ground under the centre, x forward."""
    L, W, H = length, width, height
    lower = box((L, W, 0.5 * H), (0, 0, 0.28 + 0.25 * H), refl=paint)
    cabin = box((0.55 * L, 0.92 * W, 0.5 * H - 0.28), (-0.05 * L, 0, 0.28 + 0.5 * H + (0.5 * H - 0.28) / 2),
                refl=0.12)
    cabin.vertices[cabin.vertices[:, 2] > 0.28 + 0.6 * H, 0] *= 0.8  # sloped windscreens
    roof = box((0.45 * L, 0.88 * W, 0.04), (-0.05 * L, 0, H - 0.02), refl=paint)
    wheels = []
    for sx in (-1, 1):
        for sy in (-1, 1):
            w = cylinder(0.32, 0.22, (0, 0, -0.11), n=12, refl=0.06)
            w.vertices = w.vertices[:, [0, 2, 1]] * [1, 1, 1]  # axis along y
            wheels.append(w.translated([sx * 0.33 * L, sy * (W / 2 - 0.1), 0.32]))
    return Mesh.concat([lower, cabin, roof, *wheels])


class Car(Actor):
    """A car (single rigid body) pitching and rolling with the ground slope."""

    def __init__(self, actor_id: int, motion, ground: Ground, rng: np.random.Generator,
                 extra_body: Mesh | None = None, kind: str = "car", size: tuple | None = None):
        self.kind = kind
        L, W, H = size if size is not None else (rng.uniform(3.9, 4.9), rng.uniform(1.7, 1.9), rng.uniform(1.4, 1.65))
        mesh = car_mesh(rng, L, W, H, float(rng.uniform(0.3, 0.85)))
        if extra_body is not None:
            mesh = Mesh.concat([mesh, extra_body])
        super().__init__(actor_id, motion, ground, (L, W, H), [Part(mesh)])
        self.bounce_phase = float(rng.uniform(0, 2 * np.pi))

    def base_pose(self, tau: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        tau = np.atleast_1d(np.asarray(tau, dtype=np.float64))
        xy, heading, vis = self.motion.state(tau)
        gx, gy = self.ground.gradient_at(xy[:, 0], xy[:, 1], h=self.size[0] / 2)
        ch, sh = np.cos(heading), np.sin(heading)
        pitch = -np.arctan(gx * ch + gy * sh)
        roll = np.arctan(-gx * sh + gy * ch)
        moving = self.motion.speed > 0
        if moving:  # suspension: small body pitch oscillation
            pitch = pitch + np.radians(0.25) * np.sin(2 * np.pi * 1.3 * tau + self.bounce_phase)
        z = self.ground.z_at(xy[:, 0], xy[:, 1])
        return poses_from_ypr(np.column_stack([xy, z]), heading, pitch, roll), vis


def slope_pose(ground: Ground, xy: np.ndarray, heading: np.ndarray, half_length: float,
               roll: bool = True) -> np.ndarray:
    """T_local_actor (N, 4, 4) on the ground at ``xy`` facing ``heading``, pitched (and rolled) with the slope."""
    gx, gy = ground.gradient_at(xy[:, 0], xy[:, 1], h=half_length)
    ch, sh = np.cos(heading), np.sin(heading)
    pitch = -np.arctan(gx * ch + gy * sh)
    r = np.arctan(-gx * sh + gy * ch) if roll else 0.0
    return poses_from_ypr(np.column_stack([xy, ground.z_at(xy[:, 0], xy[:, 1])]), heading, pitch, r)


def _extent(mesh: Mesh) -> tuple[float, float, float]:
    """(length, width, height) of the box centred on the actor origin in x, y that holds ``mesh`` (z from 0)."""
    v = mesh.vertices
    return 2 * float(np.abs(v[:, 0]).max()), 2 * float(np.abs(v[:, 1]).max()), float(v[:, 2].max())


def bicycle_mesh(rng: np.random.Generator, rider_height: float) -> Mesh:
    """A bicycle with its rider in one frame: origin on the ground midway between the wheel contacts, x forward."""
    r_wheel, base = 0.34, 0.52
    tube, dark = 0.022, 0.06
    paint, shirt, trousers = float(rng.uniform(0.2, 0.8)), float(rng.uniform(0.1, 0.7)), float(rng.uniform(0.08, 0.4))
    a = np.linspace(0, 2 * np.pi, 13)
    parts = []
    for x in (-base, base):  # tyres: rings of short segments
        ring = np.column_stack([x + r_wheel * np.cos(a), np.zeros(13), r_wheel + r_wheel * np.sin(a)])
        parts += [segment(p, q, 0.025, dark, 3) for p, q in zip(ring[:-1], ring[1:], strict=True)]
    rear, front, crank = np.array([-base, 0, r_wheel]), np.array([base, 0, r_wheel]), np.array([0.0, 0, 0.3])
    seat, head_tube = np.array([-0.2, 0, 0.86]), np.array([0.42, 0, 0.86])
    for p, q in ((rear, crank), (crank, seat), (seat, head_tube), (crank, head_tube), (rear, seat),
                 (head_tube + [0, 0, 0.14], front)):
        parts.append(segment(p, q, tube, paint, 3))
    parts.append(segment(head_tube + [0, -0.3, 0.14], head_tube + [0, 0.3, 0.14], tube, dark, 3))  # handlebar
    parts.append(box((0.26, 0.14, 0.05), seat + [0, 0, 0.05], refl=dark))
    s = rider_height / 1.75
    lean = np.radians(rng.uniform(25, 45))
    hip = seat + [0, 0, 0.1]
    torso_dir = np.array([np.sin(lean), 0, np.cos(lean)])
    shoulder = hip + 0.55 * s * torso_dir
    parts.append(segment(hip, shoulder, 0.16 * s, shirt, 4))
    parts.append(ellipsoid((0.095 * s, 0.08 * s, 0.115 * s), shoulder + 0.2 * s * torso_dir, 4, refl=0.35))
    for sy in (-1, 1):
        parts.append(segment(shoulder + [0, sy * 0.2 * s, 0], head_tube + [0, sy * 0.22, 0.14], 0.045 * s, shirt, 3))
        knee = hip + [0.3, sy * 0.1, -0.2 + 0.12 * sy]
        pedal = crank + [0.17 * sy, sy * 0.12, 0.0]
        parts.append(segment(hip + [0, sy * 0.1, 0], knee, 0.075 * s, trousers, 3))
        parts.append(segment(knee, pedal, 0.06 * s, trousers, 3))
    return Mesh.concat(parts)


class Cyclist(Actor):
    """A rider on a bicycle as one rigid body (wheels and legs do not turn), pitched with the ground slope."""

    def __init__(self, actor_id: int, motion, ground: Ground, rng: np.random.Generator, kind: str = "cyclist"):
        self.kind = kind
        mesh = bicycle_mesh(rng, float(rng.uniform(1.55, 1.92)))
        super().__init__(actor_id, motion, ground, _extent(mesh), [Part(mesh)])

    def base_pose(self, tau: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        xy, heading, vis = self.motion.state(np.atleast_1d(np.asarray(tau, dtype=np.float64)))
        return slope_pose(self.ground, xy, heading, 0.5, roll=False), vis


def cart_mesh(size: tuple[float, float, float], refl: float) -> Mesh:
    """A box body on four small wheels: origin on the ground under the centre, x forward."""
    L, W, H = size
    c = min(0.08, 0.15 * H)  # ground clearance = wheel radius
    parts = [box((L, W, H - c), (0, 0, c + (H - c) / 2), refl=refl)]
    for sx in (-1, 1):
        for sy in (-1, 1):
            w = cylinder(c, 0.04, (0, 0, -0.02), n=8, refl=0.06)
            w.vertices = w.vertices[:, [0, 2, 1]]  # axis along y
            parts.append(w.translated([sx * (L / 2 - c), sy * (W / 2 - 0.02), c]))
    return Mesh.concat(parts)


class MovingBox(Actor):
    """A rigid box on wheels (cart, delivery robot; the ground robot of a rig), following the ground slope."""

    def __init__(self, actor_id: int, motion, ground: Ground, rng: np.random.Generator,
                 size: tuple[float, float, float], extra_body: Mesh | None = None, kind: str = "box"):
        self.kind = kind
        mesh = cart_mesh(size, float(rng.uniform(0.15, 0.7)))
        if extra_body is not None:
            mesh = Mesh.concat([mesh, extra_body])
        super().__init__(actor_id, motion, ground, size if extra_body is None else _extent(mesh), [Part(mesh)])

    def base_pose(self, tau: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        xy, heading, vis = self.motion.state(np.atleast_1d(np.asarray(tau, dtype=np.float64)))
        return slope_pose(self.ground, xy, heading, max(0.5 * self.size[0], 0.2)), vis


def trampoline_mesh(center, radius: float, height: float = 0.75) -> Mesh:
    """A round framed trampoline: mat, padded ring, legs and a safety-net frame of poles."""
    c = np.asarray(center, dtype=np.float64)
    parts = [cylinder(radius, 0.04, c + [0, 0, height - 0.04], n=24, refl=0.08)]
    a = np.linspace(0, 2 * np.pi, 8, endpoint=False)
    for ai in a:
        p = c + [radius * np.cos(ai), radius * np.sin(ai), 0]
        parts.append(cylinder(0.03, height, p, n=6, refl=0.5))
        parts.append(cylinder(0.025, height + 1.6, p, n=6, refl=0.5))
        q = c + [radius * np.cos(ai + np.pi / 8), radius * np.sin(ai + np.pi / 8), height - 0.08]
        parts.append(box((2 * np.pi * radius / 8 + 0.1, 0.3, 0.1), q, ai + np.pi / 8 + np.pi / 2, refl=0.3))
    return Mesh.concat(parts)
