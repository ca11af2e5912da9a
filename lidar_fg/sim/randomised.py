"""The ``randomised`` scenario: everything drawn per seed from wide ranges, so many seeds measure generality.

The three hand-built scenarios fix the kind of place, the scanner pair, the mounting and the navigation; every
accuracy figure was tuned on them. Here each seed draws its own ground area and structure mix (buildings,
walls, fences, glass that returns nothing but occludes, vegetation, poles, benches, parked cars, clutter, an
optional road), its own actor mix (pedestrians, runners, standing and sitting people, jumpers, cars,
cyclists, moving boxes), an independent reference and target model (spinning or non-repetitive, 10 or 20 Hz
spinning), the mounts (the reference fixed; the target fixed or hand-held, on a ground robot or a car roof),
the navigation sensors and a rough initial pose, and a wide clock. All ranges are in :class:`RandomisedConfig`
(saved in dataset.json under ``simulation.randomised``); what a seed drew is in truth/scene.json
(``randomised``) and the drawn scanner, clock and navigation configs in dataset.json (``simulation``).

Everything is built in the local metric frame (z up, z = 0 near the ground, the area centred on the origin;
a road, when drawn, runs along local x, and the world yaw of ``T_world_local`` turns it anywhere).
"""

from __future__ import annotations

from collections import Counter
from collections.abc import Callable
from dataclasses import dataclass, fields

import numpy as np

from lidar_fg.config import Config
from lidar_fg.errors import ConfigError
from lidar_fg.geometry import rot_z
from lidar_fg.sim import meshes as mk
from lidar_fg.sim.actors import (
    Actor,
    Car,
    Cyclist,
    MovingBox,
    PathMotion,
    Pedestrian,
    StaticMotion,
    poses_from_ypr,
    smooth_loop,
    trampoline_mesh,
)
from lidar_fg.sim.clocks import ClockConfig
from lidar_fg.sim.layout import (
    IdCounter,
    Scenario,
    VectorisedLayout,
    draw_count,
    look_at_yaw,
    person_rig,
    place_benches,
    place_poles,
    place_trees,
    roof_rig,
    tripod_legs,
    walker_path,
)
from lidar_fg.sim.meshes import Mesh
from lidar_fg.sim.navigation import AhrsConfig, GnssConfig
from lidar_fg.sim.scanners import MODELS, SPINNING_MODELS, ScannerConfig, default_scanner
from lidar_fg.sim.scene import Ground, StaticScene

REFERENCE_MOUNTS = ("pole", "mast", "building", "tripod")
TARGET_MODES = ("fixed", "handheld", "robot", "car")
ACTOR_KINDS = ("pedestrian", "runner", "standing", "sitting", "jumper", "car", "cyclist", "box")
#: the height range (m) of each reference mount, intersected with ``RandomisedConfig.reference_height_m``
MOUNT_HEIGHT_M = {"tripod": (1.5, 2.5), "mast": (2.0, 5.0), "pole": (3.0, 8.0), "building": (3.0, 8.0)}
GLASS = 0.0  # reflectivity of glass: never detected (see ScannerModel.returns), still occludes
MARGIN_M = 25.0  # ground beyond the area, holding the buildings along its sides
MOUNT_CLEAR_M = 3.0  # furniture, trees and people keep this far (plus their own radius) from a fixed scanner


@dataclass
class RandomisedConfig(Config):
    """Ranges of the ``randomised`` scenario: ``(lo, hi)`` drawn uniformly per seed (counts inclusive);
    ``*_prob`` are probabilities; tuples of names are the options drawn from (uniformly unless weighted).

    Scene: a ground area of ``area_m`` x ``area_m`` (both sides drawn) with a plane slope ``slope``
    (fraction, random direction), smooth ``undulation_m`` (~15 m wavelength) and ``roughness_m``; a road
    along local x with probability ``road_prob`` (always under a car-borne target): two lanes of
    ``lane_width_m`` and, with probability ``parking_strip_prob``, a 2.3 m parking strip. Each side of the area
    gets a row of buildings with probability ``building_side_prob`` (8-30 m wide, 8-20 m deep, heights
    ``building_height_m``), each with a glass curtain wall with probability ``glass_facade_prob``. Inside:
    ``walls`` (3-20 m long, 0.5-3 m high), ``fences`` (5-40 m, posts every 2-3 m + two rails, 1-2 m high),
    freestanding ``glass_panels`` (1-6 m x 1-3 m, framed), ``trees`` (4.5-10 m), ``bushes`` (ellipsoids of
    0.4-1.5 m radius), ``poles`` (3-5 m, most with lamps), ``benches``, ``parked_cars`` (in the parking strip,
    else anywhere) and ``clutter`` (boxes of 0.5-3 m; 1 in 5 a 6 x 2.4 x 2.6 m container). Glass has
    reflectivity 0: no return, but it hides what is behind it.

    Actors: ``actors`` people and movers (parked cars and the rig not counted), each of a kind drawn from
    ``actor_kinds`` with per-seed weights ~ Dirichlet(1) (``car`` only with a road; ``sitting`` falls back to
    standing without a free bench seat): walkers at ``walk_speed``, runners at ``run_speed`` on loops,
    jumpers (0.25-0.6 m bounces) on a trampoline with probability ``trampoline_prob`` (two per trampoline at
    most) else on the ground, cars on the road at ``car_speed``, cyclists (rigid bike + rider) on smooth
    loops at ``cyclist_speed``, moving boxes (carts, delivery robots) of ``box_size_m`` at ``box_speed``.
    Paths are drawn before the structure, which keeps clear of them.

    Scanners: reference and target models drawn independently from ``models``; spinning models at a rate
    drawn from ``spinning_rates_hz``, Livox models at 10 Hz.

    Mounting: the reference on a mount from ``reference_mounts`` (tripod 1.5-2.5 m, mast 2-5 m, pole 3-8 m,
    building: on the roof corner of a 4-10 m kiosk, 3-8 m; each within ``reference_height_m``), a
    forward-looking (Livox) reference aimed at a focus point 8-25 m away and pitched down
    ``reference_pitch_deg``, a spinning one tilted +-2 deg. The target mode is drawn from ``target_modes``
    with ``target_mode_weights``: ``fixed`` on a tripod (up to 2.5 m) or pole, ``target_height_m`` high,
    ``target_distance_m`` from the reference and aimed at the same focus (pitched down ``target_pitch_deg``
    when forward-looking); ``handheld`` by a person walking a loop round the focus at ``handheld_speed``;
    ``robot`` on a ground robot, ``robot_height_m`` high, on a loop round the focus at ``robot_speed``;
    ``car`` on the roof of a car on the road at ``car_rig_speed``, passing the reference (beside the road)
    mid-run.

    Navigation: a moving target has GNSS + AHRS with probability ``nav_prob_moving``; a fixed target has, with
    probability ``initial_pose_prob_fixed``, a rough initial pose in its scanner.json (the truth moved by
    ``initial_error_m`` in a random direction and turned by ``initial_error_deg`` about a random axis).
    GNSS sigmas: horizontal ``gnss_sigma_h_m``, vertical that times ``gnss_sigma_v_ratio``; AHRS sigmas
    ``ahrs_roll_pitch_deg``, ``ahrs_yaw_deg``.

    Clock (the ranges of :class:`~lidar_fg.sim.clocks.ClockConfig`, drawn per dataset there; NTP steps as
    configured in ``ScenarioConfig.clock``): ``clock_offset_s``, ``drift_ppm``, ``jitter_ms``; the drop rate
    is drawn from ``drop_rate``.
    """

    area_m: tuple[float, float] = (40.0, 120.0)
    slope: tuple[float, float] = (0.0, 0.03)
    undulation_m: tuple[float, float] = (0.0, 0.15)
    roughness_m: tuple[float, float] = (0.003, 0.02)
    road_prob: float = 0.5
    lane_width_m: tuple[float, float] = (3.0, 3.75)
    parking_strip_prob: float = 0.6
    building_side_prob: float = 0.5
    building_height_m: tuple[float, float] = (3.0, 30.0)
    glass_facade_prob: float = 0.3
    walls: tuple[int, int] = (0, 4)
    fences: tuple[int, int] = (0, 3)
    glass_panels: tuple[int, int] = (0, 4)
    trees: tuple[int, int] = (0, 12)
    bushes: tuple[int, int] = (0, 15)
    poles: tuple[int, int] = (0, 10)
    benches: tuple[int, int] = (0, 8)
    parked_cars: tuple[int, int] = (0, 8)
    clutter: tuple[int, int] = (0, 10)
    actors: tuple[int, int] = (3, 30)
    actor_kinds: tuple[str, ...] = ACTOR_KINDS
    walk_speed: tuple[float, float] = (0.8, 1.6)
    run_speed: tuple[float, float] = (2.5, 4.0)
    trampoline_prob: float = 0.5
    car_speed: tuple[float, float] = (5.0, 14.0)
    cyclist_speed: tuple[float, float] = (3.0, 8.0)
    box_speed: tuple[float, float] = (0.3, 2.0)
    box_size_m: tuple[float, float] = (0.3, 1.5)
    models: tuple[str, ...] = MODELS
    spinning_rates_hz: tuple[float, ...] = (10.0, 20.0)
    reference_mounts: tuple[str, ...] = REFERENCE_MOUNTS
    reference_height_m: tuple[float, float] = (1.5, 8.0)
    reference_pitch_deg: tuple[float, float] = (0.0, 15.0)
    target_modes: tuple[str, ...] = TARGET_MODES
    target_mode_weights: tuple[float, ...] = (0.4, 0.2, 0.2, 0.2)
    target_height_m: tuple[float, float] = (0.5, 6.0)
    target_distance_m: tuple[float, float] = (5.0, 30.0)
    target_pitch_deg: tuple[float, float] = (0.0, 15.0)
    handheld_speed: tuple[float, float] = (1.0, 1.4)
    robot_height_m: tuple[float, float] = (0.3, 0.8)
    robot_speed: tuple[float, float] = (0.5, 1.5)
    car_rig_speed: tuple[float, float] = (3.0, 12.0)
    nav_prob_moving: float = 0.8
    initial_pose_prob_fixed: float = 0.5
    initial_error_m: tuple[float, float] = (0.3, 2.0)
    initial_error_deg: tuple[float, float] = (2.0, 10.0)
    gnss_sigma_h_m: tuple[float, float] = (0.01, 0.05)
    gnss_sigma_v_ratio: tuple[float, float] = (1.5, 2.5)
    ahrs_roll_pitch_deg: tuple[float, float] = (0.1, 0.5)
    ahrs_yaw_deg: tuple[float, float] = (0.5, 3.0)
    clock_offset_s: tuple[float, float] = (-0.5, 0.5)
    drift_ppm: tuple[float, float] = (-100.0, 100.0)
    jitter_ms: tuple[float, float] = (0.2, 5.0)
    drop_rate: tuple[float, float] = (0.0, 0.03)

    choices = {"actor_kinds": ACTOR_KINDS, "models": MODELS, "reference_mounts": REFERENCE_MOUNTS,
               "target_modes": TARGET_MODES}

    def __post_init__(self) -> None:
        super().__post_init__()
        for f in fields(self):
            v = getattr(self, f.name)
            if f.type in ("tuple[float, float]", "tuple[int, int]") and v[0] > v[1]:
                raise ConfigError(f"RandomisedConfig.{f.name}: range ({v[0]}, {v[1]}) has lo > hi")
        for name in ("actor_kinds", "models", "reference_mounts", "target_modes", "spinning_rates_hz"):
            if not getattr(self, name):
                raise ConfigError(f"RandomisedConfig.{name} must not be empty")
        if len(self.target_mode_weights) != len(self.target_modes) or min(self.target_mode_weights) < 0 \
                or sum(self.target_mode_weights) <= 0:
            raise ConfigError("RandomisedConfig.target_mode_weights: one weight >= 0 per target mode, not all 0")


# ------------------------------------------------------------------------------------------------ sensors
def _pick(rng: np.random.Generator, options: tuple, weights: tuple[float, ...] | None = None):
    p = None if weights is None else np.asarray(weights, float) / float(np.sum(weights))
    return options[int(rng.choice(len(options), p=p))]


def _u(rng: np.random.Generator, lo_hi: tuple[float, float]) -> float:
    return float(rng.uniform(*lo_hi))


def draw_scanner(rc: RandomisedConfig, rng: np.random.Generator) -> ScannerConfig:
    """A scanner model from ``rc.models``; spinning ones at a rate from ``rc.spinning_rates_hz``, Livox 10 Hz."""
    model = str(_pick(rng, rc.models))
    rate = float(_pick(rng, rc.spinning_rates_hz)) if model in SPINNING_MODELS else 10.0
    return default_scanner(model).replace(rate_hz=rate)


def draw_sensors(rc: RandomisedConfig, rng: np.random.Generator, clock: ClockConfig, gnss: GnssConfig,
                 ahrs: AhrsConfig) -> dict[str, Config]:
    """The per-seed ``reference``, ``target``, ``clock``, ``gnss`` and ``ahrs`` configs (ScenarioConfig fields)."""
    reference, target = draw_scanner(rc, rng), draw_scanner(rc, rng)
    clock = clock.replace(offset_s=rc.clock_offset_s, drift_ppm=rc.drift_ppm, jitter_ms=rc.jitter_ms,
                          drop_rate=_u(rng, rc.drop_rate))
    sigma_h = _u(rng, rc.gnss_sigma_h_m)
    gnss = gnss.replace(sigma_h=sigma_h, sigma_v=sigma_h * _u(rng, rc.gnss_sigma_v_ratio))
    ahrs = ahrs.replace(sigma_roll_pitch_deg=_u(rng, rc.ahrs_roll_pitch_deg), sigma_yaw_deg=_u(rng, rc.ahrs_yaw_deg))
    return {"reference": reference, "target": target, "clock": clock, "gnss": gnss, "ahrs": ahrs}


# ------------------------------------------------------------------------------------------------- ground
@dataclass
class Road:
    """A road along local x at ``y``: lanes of ``lane`` m centred at ``y -+ lane / 2`` (+x traffic on the
    -y lane), and a parking strip of ``park`` m (0: none) beyond the +y lane."""

    y: float
    lane: float
    park: float

    @property
    def y_lo(self) -> float:
        return self.y - self.lane

    @property
    def y_hi(self) -> float:
        return self.y + self.lane + self.park

    def lane_y(self, direction: int) -> float:
        return self.y - direction * self.lane / 2


def _draw_road(rc: RandomisedConfig, rng: np.random.Generator, D: float, forced: bool) -> Road | None:
    if not (forced or rng.random() < rc.road_prob):
        return None
    lane = _u(rng, rc.lane_width_m)
    park = 2.3 if rng.random() < rc.parking_strip_prob else 0.0
    return Road(float(rng.uniform(-D / 2 + lane + 3, D / 2 - lane - park - 3)), lane, park)


def _ground(rc: RandomisedConfig, rng: np.random.Generator, half_x: float, D: float) -> Ground:
    a = rng.uniform(0, 2 * np.pi)
    s = _u(rng, rc.slope)
    return Ground.generate(rng, -half_x, half_x, -D / 2 - MARGIN_M, D / 2 + MARGIN_M, 1.0,
                           (s * np.cos(a), s * np.sin(a)), _u(rng, rc.undulation_m), _u(rng, rc.roughness_m))


def _ground_mesh(rng: np.random.Generator, ground: Ground, road: Road | None, half_x: float) -> list[Mesh]:
    """The ground (patchy reflectivity), darker on the road, with lane dashes."""
    m = ground.mesh(float(rng.uniform(0.18, 0.35)), rng)
    if road is None:
        return [m]
    cy = m.vertices[m.triangles, 1].mean(axis=1)
    on = (cy >= road.y_lo) & (cy <= road.y_hi)
    m.reflectivity[on] = np.clip(0.14 * (1 + 0.15 * rng.normal(size=int(on.sum()))), 0.05, 0.3)
    dashes = [mk.box((3.0, 0.15, 0.02), (x, road.y, float(ground.z_at(x, road.y)) + 0.005), 0, 0.8)
              for x in np.arange(-half_x + 5, half_x - 5, 9.0)]
    return [m, *dashes]


# --------------------------------------------------------------------------------------------- structure
def _buildings(rc: RandomisedConfig, rng: np.random.Generator, ground: Ground, W: float, D: float,
               road: Road | None, parts: list[Mesh]) -> tuple[int, int]:
    """Rows of buildings outside the area along some of its sides; returns (buildings, glass facades)."""
    n = n_glass = 0
    for side in range(4):  # +y, -y, +x, -x
        if rng.random() >= rc.building_side_prob:
            continue
        along_half = W / 2 if side < 2 else D / 2
        u = -along_half
        while u < along_half:
            bw, bd, bh = rng.uniform(8, 30), rng.uniform(8, 20), _u(rng, rc.building_height_m)
            setback = rng.uniform(0.5, 5.0)
            gap = rng.uniform(2, 10) if rng.random() < 0.4 else 0.0
            c_along, edge = u + bw / 2, (D / 2 if side < 2 else W / 2) + setback
            u += bw + gap
            sign = 1 if side % 2 == 0 else -1
            if side < 2:
                cx, cy, yaw, face = c_along, sign * (edge + bd / 2), 0.0, np.array([c_along, sign * edge])
            else:
                cx, cy, yaw, face = sign * (edge + bd / 2), c_along, np.pi / 2, np.array([sign * edge, c_along])
            if road is not None and side >= 2 and road.y_lo - 3 - bw / 2 < cy < road.y_hi + 3 + bw / 2:
                continue  # keep the road open at the ends of the area
            z0 = float(ground.z_at(*face))
            parts.append(mk.box((bw, bd, bh + 1), (cx, cy, z0 + bh / 2 - 0.5), yaw, float(rng.uniform(0.2, 0.5))))
            n += 1
            if rng.random() < rc.glass_facade_prob:  # a glass curtain wall just in front of the facade
                normal = np.array([0.0, -sign]) if side < 2 else np.array([-sign, 0.0])
                gh = bh * rng.uniform(0.6, 0.95)
                g = face + 0.25 * normal
                parts.append(mk.box((bw * 0.95, 0.03, gh), (*g, z0 + 0.3 + gh / 2), yaw, GLASS))
                n_glass += 1
    return n, n_glass


def _place_segment(lay: VectorisedLayout, rng: np.random.Generator, lo, hi, length: float, half_width: float,
                   tries: int = 60) -> tuple[np.ndarray, float] | None:
    """(centre, yaw) of a free straight segment of ``length`` inside [lo, hi], reserved in ``lay``."""
    r = half_width + 0.5  # circles every metre, overlapping
    s = np.linspace(-length / 2, length / 2, max(2, int(np.ceil(length)) + 1))
    for _ in range(tries):
        c, yaw = rng.uniform(lo, hi), float(rng.uniform(0, np.pi))
        pts = c + np.outer(s, [np.cos(yaw), np.sin(yaw)])
        if np.all((pts >= lo) & (pts <= hi)) and lay.free_all(pts, r):
            lay.circles += [(p, r) for p in pts]
            return c, yaw
    return None


def _walls(rng: np.random.Generator, lay: VectorisedLayout, ground: Ground, n: int, lo, hi, parts: list[Mesh]) -> int:
    placed = 0
    for _ in range(n):
        length, th, h = rng.uniform(3, 20), rng.uniform(0.2, 0.4), rng.uniform(0.5, 3.0)
        got = _place_segment(lay, rng, lo, hi, length, th / 2)
        if got is not None:
            c, yaw = got
            parts.append(mk.box((length, th, h + 0.3), (*c, float(ground.z_at(*c)) + h / 2 - 0.15), yaw,
                                float(rng.uniform(0.2, 0.6))))
            placed += 1
    return placed


def _fences(rng: np.random.Generator, lay: VectorisedLayout, ground: Ground, n: int, lo, hi, parts: list[Mesh]) -> int:
    placed = 0
    for _ in range(n):
        length, h, step = rng.uniform(5, 40), rng.uniform(1.0, 2.0), rng.uniform(2.0, 3.0)
        got = _place_segment(lay, rng, lo, hi, length, 0.1)
        if got is None:
            continue
        c, yaw = got
        u = np.array([np.cos(yaw), np.sin(yaw)])
        refl = float(rng.uniform(0.3, 0.6))
        for s in np.arange(-length / 2, length / 2 + 0.01, step):
            p = c + s * u
            parts.append(mk.cylinder(0.04, h + 0.1, (*p, float(ground.z_at(*p)) - 0.1), 6, refl))
        zc = float(ground.z_at(*c))
        for hz in (0.45 * h, 0.95 * h):
            parts.append(mk.box((length, 0.05, 0.06), (*c, zc + hz), yaw, refl))
        placed += 1
    return placed


def _glass_panels(rng: np.random.Generator, lay: VectorisedLayout, ground: Ground, n: int, lo, hi,
                  parts: list[Mesh]) -> int:
    """Freestanding glass (bus shelters, balustrades, screens) in thin frames."""
    placed = 0
    for _ in range(n):
        length, h = rng.uniform(1, 6), rng.uniform(1, 3)
        got = _place_segment(lay, rng, lo, hi, length, 0.1)
        if got is None:
            continue
        c, yaw = got
        z = float(ground.z_at(*c))
        parts.append(mk.box((length, 0.02, h), (*c, z + 0.1 + h / 2), yaw, GLASS))
        u = np.array([np.cos(yaw), np.sin(yaw)])
        for s in (-1, 1):
            parts.append(mk.box((0.05, 0.05, h + 0.2), (*(c + s * (length / 2 + 0.03) * u), z + h / 2 + 0.05), yaw,
                                0.5))
        placed += 1
    return placed


def _bushes(rng: np.random.Generator, lay: VectorisedLayout, ground: Ground, n: int, lo, hi, parts: list[Mesh]) -> int:
    placed = 0
    for _ in range(n):
        r = float(rng.uniform(0.4, 1.5))
        xy = lay.place(lo, hi, r)
        if xy is not None:
            rz = r * rng.uniform(0.6, 0.9)
            parts.append(mk.ellipsoid((r, r * rng.uniform(0.7, 1.0), rz), (*xy, float(ground.z_at(*xy)) + 0.7 * rz), 4,
                                      float(rng.uniform(0.3, 0.5)), 0.2, rng))
            placed += 1
    return placed


def _clutter(rng: np.random.Generator, lay: VectorisedLayout, ground: Ground, n: int, lo, hi, parts: list[Mesh]) -> int:
    """Boxes, crates and (one in five) shipping containers."""
    placed = 0
    for _ in range(n):
        size = (6.06, 2.44, 2.59) if rng.random() < 0.2 else tuple(rng.uniform(0.5, 3.0, 3))
        xy = lay.place(lo, hi, 0.5 * float(np.hypot(size[0], size[1])))
        if xy is not None:
            parts.append(mk.box(size, (*xy, float(ground.z_at(*xy)) + size[2] / 2 - 0.05),
                                float(rng.uniform(0, np.pi)), float(rng.uniform(0.15, 0.7))))
            placed += 1
    return placed


# ------------------------------------------------------------------------------------------------ mounts
@dataclass
class Mount:
    """A fixed scanner mount: its pose, the kind and the height of the sensor above the ground (m)."""

    T_local_sensor: np.ndarray
    kind: str
    height: float
    pitch_deg: float


def _mount_height(rc: RandomisedConfig, rng: np.random.Generator, kind: str) -> float:
    lo, hi = max(rc.reference_height_m[0], MOUNT_HEIGHT_M[kind][0]), min(rc.reference_height_m[1],
                                                                         MOUNT_HEIGHT_M[kind][1])
    if lo > hi:  # the configured range misses this mount's: the nearest end of it
        lo = hi = float(np.clip(MOUNT_HEIGHT_M[kind][0], *rc.reference_height_m))
    return float(rng.uniform(lo, hi))


def _attitude(rng: np.random.Generator, model: str, yaw_to_focus: float, pitch_range: tuple[float, float],
              spread_deg: float) -> tuple[float, float, float]:
    """(yaw, pitch, roll) in rad: a forward-looking model aimed at the focus and pitched down in
    ``pitch_range`` (deg); a spinning one at any yaw, tilted by +-2 deg."""
    if model in SPINNING_MODELS:
        return float(rng.uniform(-np.pi, np.pi)), *np.radians(rng.uniform(-2, 2, 2))
    yaw = yaw_to_focus + np.radians(rng.uniform(-spread_deg, spread_deg))
    return float(yaw), float(np.radians(rng.uniform(*pitch_range))), float(np.radians(rng.uniform(-1, 1)))


def _reference_mount(rc: RandomisedConfig, rng: np.random.Generator, model: str, ground: Ground, xy: np.ndarray,
                     focus: np.ndarray, parts: list[Mesh], lay: VectorisedLayout) -> Mount:
    """The reference on a tripod, mast, pole or kiosk-roof corner at ``xy``, aimed at ``focus``."""
    kind = str(_pick(rng, rc.reference_mounts))
    h = _mount_height(rc, rng, kind)
    z = float(ground.z_at(*xy))
    yaw_f = look_at_yaw(xy, focus)
    if kind == "tripod":
        parts += tripod_legs(xy, z, h)
    elif kind == "mast":
        parts += [mk.box((0.6, 0.6, 0.3), (*xy, z + 0.1), float(rng.uniform(0, np.pi)), 0.4),
                  mk.cylinder(0.05, h - 0.1, (*xy, z), 8, 0.5)]
    elif kind == "pole":
        parts.append(mk.cylinder(float(rng.uniform(0.06, 0.1)), h - 0.12, (*xy, z), 10, 0.5))
    else:  # a kiosk behind the sensor: its front corner under the sensor, facing the focus
        bw, bd = rng.uniform(4, 10, 2)
        c = xy + (rot_z(yaw_f)[:2, :2] @ [-bw / 2 + 0.3, rng.choice([-1, 1]) * (bd / 2 - 0.3)])
        hb = h - 0.4
        parts.append(mk.box((bw, bd, hb + 0.5), (*c, z + hb / 2 - 0.25), yaw_f, float(rng.uniform(0.25, 0.5))))
        parts.append(mk.cylinder(0.04, 0.28, (*xy, z + h - 0.4), 8, 0.5))  # a short mast, 0.12 m below it
        lay.circles.append((c, 0.5 * float(np.hypot(bw, bd))))
    lay.circles.append((np.asarray(xy, float), MOUNT_CLEAR_M))
    yaw, pitch, roll = _attitude(rng, model, yaw_f, rc.reference_pitch_deg, 10.0)
    T = poses_from_ypr(np.array([[*xy, z + h]]), yaw, pitch, roll)[0]
    return Mount(T, kind, h, float(np.degrees(pitch)))


def _fixed_target(rc: RandomisedConfig, rng: np.random.Generator, model: str, ground: Ground, xy: np.ndarray,
                  focus: np.ndarray, parts: list[Mesh]) -> Mount:
    """The target on a tripod (up to 2.5 m) or a pole at ``xy``, aimed at the focus."""
    h = _u(rng, rc.target_height_m)
    z = float(ground.z_at(*xy))
    kind = "tripod" if h <= 2.5 else "pole"
    if kind == "tripod":
        parts += tripod_legs(xy, z, h)
    else:
        parts.append(mk.cylinder(0.05, h - 0.15, (*xy, z), 8, 0.5))
    yaw, pitch, roll = _attitude(rng, model, look_at_yaw(xy, focus), rc.target_pitch_deg, 15.0)
    return Mount(poses_from_ypr(np.array([[*xy, z + h]]), yaw, pitch, roll)[0], kind, h, float(np.degrees(pitch)))


def _perturbed(rng: np.random.Generator, T: np.ndarray, dist_m: float, angle_deg: float) -> np.ndarray:
    """``T`` moved by ``dist_m`` in a random direction and turned by ``angle_deg`` about a random axis."""
    d, axis = rng.normal(size=3), rng.normal(size=3)
    d, axis = d / np.linalg.norm(d), axis / np.linalg.norm(axis)
    K = np.array([[0, -axis[2], axis[1]], [axis[2], 0, -axis[0]], [-axis[1], axis[0], 0]])
    a = np.radians(angle_deg)
    R = np.eye(3) + np.sin(a) * K + (1 - np.cos(a)) * K @ K
    out = T.copy()
    out[:3, :3] = R @ T[:3, :3]
    out[:3, 3] = T[:3, 3] + dist_m * d
    return out


# ---------------------------------------------------------------------------------------------- the rigs
@dataclass
class Rig:
    """A moving target: the actor carrying it, its sensor pose over time, its speed (m/s), the sensor's
    mounting height above the ground (m) and pitch (deg, down > 0)."""

    actor: Actor
    pose: Callable[[np.ndarray], np.ndarray]  # tau (N,) -> T_local_sensor (N, 4, 4)
    speed: float
    height: float
    pitch_deg: float


def _loop_round(rng: np.random.Generator, focus: np.ndarray, ref_xy: np.ndarray, lo, hi) -> np.ndarray:
    """A smooth loop of 4-12 m radii (at most half the focus distance) round a centre within half a radius of
    the focus, so it keeps a quarter of the focus distance from the reference."""
    d = float(np.linalg.norm(focus - ref_xy))
    r_max = min(12.0, 0.5 * d, *(0.5 * (np.asarray(hi) - np.asarray(lo)) - 1.0))
    r = rng.uniform(min(4.0, r_max), r_max, 2)
    c = np.clip(focus + rng.uniform(-0.5, 0.5, 2) * r, np.asarray(lo) + r + 0.5, np.asarray(hi) - r - 0.5)
    return smooth_loop(rng, c, r, wobble=0.08)


def _pitch_range(model: str, lo_hi: tuple[float, float]) -> tuple[float, float]:
    """The pitch range (deg) of a target on a moving rig: ``lo_hi`` when forward-looking, +-2 deg when spinning."""
    return lo_hi if model not in SPINNING_MODELS else (-2.0, 2.0)


def _forward_pitch(rng: np.random.Generator, model: str, lo_hi: tuple[float, float]) -> float:
    return float(rng.uniform(*_pitch_range(model, lo_hi)))


def _handheld_rig(rc: RandomisedConfig, rng: np.random.Generator, model: str, loop: np.ndarray, ground: Ground,
                  ids: IdCounter) -> Rig:
    """A person walking the loop with the target held in front of the chest (as in ``rooftop``)."""
    speed = _u(rng, rc.handheld_speed)
    motion = PathMotion(loop, speed, float(rng.uniform(0, 100)), "loop", 0.06, 0.15, float(rng.uniform(0, 6)))
    rig, pose, T_body_mount, pitch = person_rig(rng, motion, ground, ids, _pitch_range(model, (5.0, 15.0)))
    return Rig(rig, pose, speed, float(T_body_mount[2, 3]), pitch)


def _robot_rig(rc: RandomisedConfig, rng: np.random.Generator, model: str, loop: np.ndarray, ground: Ground,
               ids: IdCounter) -> Rig:
    """A wheeled ground robot on the loop with the target on a short mast, ``robot_height_m`` above ground."""
    speed = _u(rng, rc.robot_speed)
    h = _u(rng, rc.robot_height_m)
    size = (float(rng.uniform(0.6, 0.9)), float(rng.uniform(0.45, 0.6)), min(0.3, h - 0.08))
    pitch = _forward_pitch(rng, model, (-3.0, 8.0))
    T_mount = poses_from_ypr(np.array([[0.3 * size[0], 0.0, h]]), 0.0, np.radians(pitch))[0]
    mast = Mesh.concat([mk.cylinder(0.02, h - 0.05 - size[2] + 0.02, (0.3 * size[0], 0, size[2] - 0.02), 6, 0.4),
                        mk.box((0.09, 0.1, 0.08), (0, 0, 0), 0, 0.3).transformed(T_mount)])
    motion = PathMotion(loop, speed, float(rng.uniform(0, 100)), "loop", 0.05, 0.1, float(rng.uniform(0, 6)))
    rig = MovingBox(ids(), motion, ground, rng, size, extra_body=mast, kind="rig_robot")

    def pose(tau: np.ndarray) -> np.ndarray:
        return rig.base_pose(tau)[0] @ T_mount

    return Rig(rig, pose, speed, h, pitch)


def _road_path(road: Road, direction: int, half_x: float, rng: np.random.Generator) -> np.ndarray:
    """A lane of the road as a gently wobbling polyline in the driving ``direction`` (+1: +x)."""
    x = np.linspace(-half_x, half_x, 400)[::direction]
    y = road.lane_y(direction) + 0.12 * np.sin(2 * np.pi * x / rng.uniform(60, 120) + rng.uniform(0, 6))
    return np.column_stack([x, y])


def _car_rig(rc: RandomisedConfig, rng: np.random.Generator, model: str, path: np.ndarray, ref_x: float,
             duration: float, ground: Ground, ids: IdCounter) -> Rig:
    """A car on the +x lane with the target on a roof rack, passing the reference mid-run (as in ``street``)."""
    speed = _u(rng, rc.car_rig_speed)
    s0 = (ref_x - speed * duration / 2 + rng.uniform(-10, 10)) - path[0, 0]
    motion = PathMotion(path, speed, float(s0), "once", 0.04, 0.07, float(rng.uniform(0, 6)))
    rig, pose, T_car_mount, pitch = roof_rig(rng, motion, ground, ids, _pitch_range(model, (2.0, 6.0)))
    return Rig(rig, pose, speed, float(T_car_mount[2, 3]), pitch)


# ------------------------------------------------------------------------------------------------ actors
def _actor_kinds(rc: RandomisedConfig, rng: np.random.Generator, road: Road | None) -> list[str]:
    kinds = tuple(k for k in rc.actor_kinds if k != "car" or road is not None) or ("pedestrian",)
    w = rng.dirichlet(np.ones(len(kinds)))
    return [kinds[i] for i in rng.choice(len(kinds), draw_count(rng, rc.actors), p=w)]


def _mover_path(rc: RandomisedConfig, rng: np.random.Generator, kind: str, lo: np.ndarray, hi: np.ndarray):
    """(path, mode, speed, clearance, size) of one walker, runner, cyclist or moving box inside [lo, hi]."""
    half = 0.5 * (hi - lo) - 1.0
    if kind == "runner":
        r = np.minimum(rng.uniform(6, 14, 2), half)
        return smooth_loop(rng, rng.uniform(lo + r, hi - r), r), "loop", _u(rng, rc.run_speed), 0.9, None
    if kind == "cyclist":  # smooth loops, at least 6 m radius where the area allows
        r = np.maximum(np.minimum(rng.uniform(0.25, 0.45, 2) * (hi - lo), half), np.minimum(6.0, half))
        xy = smooth_loop(rng, rng.uniform(lo + r, hi - r), r, wobble=0.06)
        return xy, "loop", _u(rng, rc.cyclist_speed), 1.2, None
    xy, mode = walker_path(rng, lo + 1, hi - 1)
    if kind == "pedestrian":
        return xy, mode, _u(rng, rc.walk_speed), 0.9, None
    L = _u(rng, rc.box_size_m)
    size = (L, L * float(rng.uniform(0.6, 1.0)), _u(rng, rc.box_size_m))
    return xy, mode, _u(rng, rc.box_speed), 0.5 * float(np.hypot(size[0], size[1])) + 0.4, size


def _mover_paths(rc: RandomisedConfig, rng: np.random.Generator, kinds: list[str], lay: VectorisedLayout,
                 lo, hi, n_road: int) -> list:
    """(kind, path, mode, speed, size) of every walker, runner, cyclist and moving box, reserved in ``lay``;
    a path through a mount or along the road (its first ``n_road`` path points) is drawn again, up to 10 times
    (in a small area some cross the road)."""
    lo, hi = np.asarray(lo, float), np.asarray(hi, float)
    out = []
    for kind in kinds:
        if kind not in ("pedestrian", "runner", "cyclist", "box"):
            continue
        for _ in range(10):
            xy, mode, v, clear, size = _mover_path(rc, rng, kind, lo, hi)
            if lay.free_all(xy[::5], clear, path_points=slice(0, n_road)):
                break
        lay.add_path(xy, clear)
        out.append((kind, xy, mode, v, size))
    return out


def _movers(rng: np.random.Generator, paths: list, ground: Ground, ids: IdCounter) -> list[Actor]:
    actors: list[Actor] = []
    for kind, xy, mode, v, size in paths:
        mot = PathMotion(xy, v, float(rng.uniform(0, 1e3)), mode, 0.08, float(rng.uniform(0.05, 0.2)),
                         float(rng.uniform(0, 6.3)))
        if kind == "cyclist":
            actors.append(Cyclist(ids(), mot, ground, rng))
        elif kind == "box":
            actors.append(MovingBox(ids(), mot, ground, rng, size))
        else:
            run = kind == "runner"
            actors.append(Pedestrian(ids(), mot, ground, rng, "run" if run else "walk", kind=kind))
    return actors


def _still_people(rng: np.random.Generator, kinds: list[str], lay: VectorisedLayout, ground: Ground,
                  ids: IdCounter, lo, hi, seats: list, tramps: list) -> list[Actor]:
    """Standing and sitting people (on bench seats, else standing) and jumpers (trampolines first)."""
    actors: list[Actor] = []
    seats, on_tramp = list(seats), [0] * len(tramps)
    for kind in kinds:
        if kind == "sitting" and seats:
            seat, yaw = seats.pop(0)
            actors.append(Pedestrian(ids(), StaticMotion(seat, yaw), ground, rng, "sit", kind="sitting"))
        elif kind in ("standing", "sitting"):
            xy = lay.place(lo, hi, 0.4)
            if xy is None:
                xy = lay.place(lo, hi, 0.4, paths=False)
            if xy is not None:
                actors.append(Pedestrian(ids(), StaticMotion(xy, float(rng.uniform(-np.pi, np.pi))), ground, rng,
                                         "stand", kind="standing"))
        elif kind == "jumper":
            k = next((i for i, n in enumerate(on_tramp) if n < 2), None)
            if k is not None:
                p, r, h = tramps[k]
                off = rng.uniform(-0.4, 0.4, 2) * r if on_tramp[k] else np.zeros(2)
                on_tramp[k] += 1
                xy, z_base = p + off, h
            else:
                xy, z_base = lay.place(lo, hi, 0.5), 0.0
            if xy is not None:
                actors.append(Pedestrian(ids(), StaticMotion(xy, float(rng.uniform(-np.pi, np.pi))), ground, rng,
                                         "jump", z_base=z_base, kind="jumper"))
    return actors


def _trampolines(rc: RandomisedConfig, rng: np.random.Generator, n_jumpers: int, lay: VectorisedLayout, ground: Ground,
                 lo, hi, parts: list[Mesh]) -> list[tuple[np.ndarray, float, float]]:
    n_on = int((rng.random(n_jumpers) < rc.trampoline_prob).sum())
    tramps = []
    for _ in range((n_on + 1) // 2):
        r = float(rng.uniform(1.5, 2.2))
        p = lay.place(lo, hi, r + 0.8)
        if p is not None:
            h = float(rng.uniform(0.55, 0.8))
            parts.append(trampoline_mesh((*p, float(ground.z_at(*p))), r, h))
            tramps.append((p, r, h))
    return tramps


def _road_cars(rc: RandomisedConfig, rng: np.random.Generator, n: int, road: Road, half_x: float, duration: float,
               rig: Rig | None, ground: Ground, ids: IdCounter) -> list[Actor]:
    """Cars in both lanes; with a car-borne target, the +x lane drives in its platoon (same path and speed)."""
    cars: list[Actor] = []
    for k in range(n):
        direction = 1 if rng.random() < 0.5 else -1
        if direction > 0 and rig is not None and isinstance(rig.actor, Car):
            m = rig.actor.motion
            gap = rng.uniform(15, 40) * (1 if rng.random() < 0.5 else -1) * (1 + k // 2)
            mot = PathMotion(m.xy, m.speed, m.s0 + gap, "once", 0.04, 0.07, m.phase)
        else:
            v = _u(rng, rc.car_speed)
            path = _road_path(road, direction, half_x, rng)
            length = 2 * half_x
            mot = PathMotion(path, v, float(rng.uniform(-0.5 * v * duration, length - 0.5 * v * duration)), "once",
                             0.03, 0.1)
        cars.append(Car(ids(), mot, ground, rng))
    return cars


def _parked_cars(rng: np.random.Generator, n: int, road: Road | None, lay: VectorisedLayout, ground: Ground,
                 ids: IdCounter, lo, hi, n_road: int) -> list[Actor]:
    """Parked cars in the parking strip (clear of every path but the road's first ``n_road`` points), else in
    free places anywhere."""
    cars: list[Actor] = []
    for _ in range(n):
        if road is not None and road.park > 0:
            p = np.array([rng.uniform(lo[0] + 3, hi[0] - 3), road.y + road.lane + road.park / 2])
            if not lay.free_all(p, 2.6, path_points=slice(n_road, None)):
                continue
            lay.circles.append((p, 2.6))
            yaw = float(rng.choice([0, np.pi]) + rng.normal(0, 0.03))
        else:
            p = lay.place(lo, hi, 2.6)
            if p is None:
                continue
            yaw = float(rng.uniform(-np.pi, np.pi))
        cars.append(Car(ids(), StaticMotion(p, yaw), ground, rng, kind="parked_car"))
    return cars


# ----------------------------------------------------------------------------------------------- builder
@dataclass
class Site:
    """The drawn area (W x D m, inner box [lo, hi]) with its ground, road and the static parts and layout
    being filled in (local frame); the ground reaches ``half_x`` along x, the road is the layout's first
    ``n_road`` path points."""

    W: float
    D: float
    ground: Ground
    road: Road | None
    half_x: float
    lo: np.ndarray
    hi: np.ndarray
    lay: VectorisedLayout
    parts: list[Mesh]
    n_road: int


def _site(rc: RandomisedConfig, rng: np.random.Generator, W: float, D: float, mode: str, duration: float) -> Site:
    """The W x D m area, its ground and its road (forced under a car-borne target)."""
    road = _draw_road(rc, rng, D, forced=mode == "car")
    half_x = W / 2 + MARGIN_M
    if mode == "car":  # room for the car-borne target to drive the whole run
        half_x = max(half_x, W / 4 + 0.5 * rc.car_rig_speed[1] * duration + 70.0)
    ground = _ground(rc, rng, half_x, D)
    parts = _ground_mesh(rng, ground, road, half_x)
    lay = VectorisedLayout(rng)
    if road is not None:
        lay.add_path(np.array([[-half_x, road.y + road.park / 2], [half_x, road.y + road.park / 2]]),
                     road.lane + road.park / 2 + 0.5)
    return Site(W, D, ground, road, half_x, np.array([-W / 2 + 1, -D / 2 + 1]), np.array([W / 2 - 1, D / 2 - 1]),
                lay, parts, len(lay.path_pts))


def _focus(rng: np.random.Generator, ref_xy: np.ndarray, lo, hi) -> np.ndarray:
    """A point 8-25 m from the reference inside the area (both scanners look there)."""
    for _ in range(200):
        a, d = rng.uniform(-np.pi, np.pi), rng.uniform(8, 25)
        f = ref_xy + d * np.array([np.cos(a), np.sin(a)])
        if np.all((f >= lo + 3) & (f <= hi - 3)):
            return f
    return np.zeros(2)


def _target_place(rc: RandomisedConfig, rng: np.random.Generator, ref_xy: np.ndarray, focus: np.ndarray, lo, hi,
                  lay: VectorisedLayout) -> np.ndarray:
    """A free place ``target_distance_m`` from the reference and at least 4 m from the focus."""
    for _ in range(300):
        a, d = rng.uniform(-np.pi, np.pi), _u(rng, rc.target_distance_m)
        p = ref_xy + d * np.array([np.cos(a), np.sin(a)])
        if np.all((p >= lo) & (p <= hi)) and np.linalg.norm(p - focus) >= 4.0 and lay.free(p, 1.0):
            return p
    return np.clip(ref_xy + rc.target_distance_m[0] * (focus - ref_xy) / max(np.linalg.norm(focus - ref_xy), 1e-9),
                   lo, hi)


def _reference_place(rng: np.random.Generator, site: Site, mode: str) -> tuple[np.ndarray, np.ndarray]:
    """(reference xy, focus xy): beside the road looking at it under a car-borne target, else anywhere."""
    lo, hi, road = site.lo, site.hi, site.road
    if mode == "car":
        side = 1 if rng.random() < 0.5 else -1
        off = rng.uniform(1.5, 8.0) + (road.lane + road.park if side > 0 else road.lane)
        ref_xy = np.array([rng.uniform(-site.W / 4, site.W / 4), road.y + side * off])
        ref_xy[1] = np.clip(ref_xy[1], lo[1] + 1, hi[1] - 1)
        return ref_xy, np.array([ref_xy[0] + rng.uniform(-8, 8), road.y])
    ref_xy = site.lay.place(lo + 0.15 * (hi - lo), hi - 0.15 * (hi - lo), 1.0)
    ref_xy = np.zeros(2) if ref_xy is None else ref_xy
    return ref_xy, _focus(rng, ref_xy, lo, hi)


def _target(rc: RandomisedConfig, rng: np.random.Generator, site: Site, mode: str, model: str, ref_xy: np.ndarray,
            focus: np.ndarray, duration: float, ids: IdCounter) -> tuple[Mount | None, Rig | None]:
    """The fixed target's mount, or the rig of a moving one (its loop reserved in the layout)."""
    if mode == "fixed":
        tgt_xy = _target_place(rc, rng, ref_xy, focus, site.lo, site.hi, site.lay)
        site.lay.circles.append((tgt_xy, MOUNT_CLEAR_M))
        return _fixed_target(rc, rng, model, site.ground, tgt_xy, focus, site.parts), None
    if mode == "car":
        path = _road_path(site.road, 1, site.half_x, rng)
        return None, _car_rig(rc, rng, model, path, float(ref_xy[0]), duration, site.ground, ids)
    for _ in range(20):  # off the road and clear of the mounts, if it can be
        loop = _loop_round(rng, focus, ref_xy, site.lo, site.hi)
        if site.lay.free_all(loop[::4], 1.0):
            break
    site.lay.add_path(loop, 1.2)
    build = _handheld_rig if mode == "handheld" else _robot_rig
    return None, build(rc, rng, model, loop, site.ground, ids)


def _structure(rc: RandomisedConfig, rng: np.random.Generator, site: Site) -> tuple[dict, list]:
    """Walls, fences, glass panels, trees, bushes, poles, benches and clutter clear of the paths; returns the
    counts and the bench seats."""
    g, lay, lo, hi, parts = site.ground, site.lay, site.lo, site.hi, site.parts
    out = {"walls": _walls(rng, lay, g, draw_count(rng, rc.walls), lo, hi, parts),
           "fences": _fences(rng, lay, g, draw_count(rng, rc.fences), lo, hi, parts),
           "glass_panels": _glass_panels(rng, lay, g, draw_count(rng, rc.glass_panels), lo, hi, parts)}
    out["trees_drawn"] = draw_count(rng, rc.trees)
    place_trees(rng, lay, g, out["trees_drawn"], lo, hi, parts)
    out["bushes"] = _bushes(rng, lay, g, draw_count(rng, rc.bushes), lo, hi, parts)
    out["poles_drawn"] = draw_count(rng, rc.poles)
    place_poles(rng, lay, g, out["poles_drawn"], lo, hi, parts)
    seats = place_benches(rng, lay, g, draw_count(rng, rc.benches), lo, hi, parts)
    out.update(benches=len(seats), clutter=_clutter(rng, lay, g, draw_count(rng, rc.clutter), lo, hi, parts))
    return out, seats


def _navigation(rc: RandomisedConfig, rng: np.random.Generator, rig: Rig | None,
                tgt_mount: Mount | None) -> tuple[bool, np.ndarray | None, tuple[float | None, float | None]]:
    """(has GNSS + AHRS, rough initial T_local_sensor of a fixed target or None, its (m, deg) error)."""
    if rig is not None:
        return bool(rng.random() < rc.nav_prob_moving), None, (None, None)
    if rng.random() >= rc.initial_pose_prob_fixed:
        return False, None, (None, None)
    err = (_u(rng, rc.initial_error_m), _u(rng, rc.initial_error_deg))
    return False, _perturbed(rng, tgt_mount.T_local_sensor, *err), err


def _target_draws(mode: str, model: ScannerConfig, tgt_mount: Mount | None, rig: Rig | None,
                  ref_xy: np.ndarray) -> dict:
    if tgt_mount is not None:
        return {"model": model.model, "rate_hz": model.rate_hz, "mode": mode, "mount": tgt_mount.kind,
                "height_m": tgt_mount.height, "pitch_deg": tgt_mount.pitch_deg, "speed": 0.0,
                "distance_to_reference_m": float(np.linalg.norm(tgt_mount.T_local_sensor[:2, 3] - ref_xy))}
    return {"model": model.model, "rate_hz": model.rate_hz, "mode": mode, "mount": rig.actor.kind,
            "height_m": rig.height, "pitch_deg": rig.pitch_deg, "speed": rig.speed, "distance_to_reference_m": None}


def build_randomised(rc: RandomisedConfig, reference: ScannerConfig, target: ScannerConfig,
                     rng: np.random.Generator, duration: float) -> Scenario:
    """Draw one randomised scene for the drawn ``reference`` and ``target`` models (see :class:`RandomisedConfig`)."""
    W, D = (float(v) for v in rng.uniform(*rc.area_m, 2))
    mode = str(_pick(rng, rc.target_modes, rc.target_mode_weights))
    site = _site(rc, rng, W, D, mode, duration)
    n_buildings, n_facades = _buildings(rc, rng, site.ground, site.W, site.D, site.road, site.parts)
    ref_xy, focus = _reference_place(rng, site, mode)
    ref_mount = _reference_mount(rc, rng, reference.model, site.ground, ref_xy, focus, site.parts, site.lay)
    ids = IdCounter()
    tgt_mount, rig = _target(rc, rng, site, mode, target.model, ref_xy, focus, duration, ids)
    # actor paths first, then the structure keeps clear of them
    kinds = _actor_kinds(rc, rng, site.road)
    paths = _mover_paths(rc, rng, kinds, site.lay, site.lo, site.hi, site.n_road)
    tramps = _trampolines(rc, rng, kinds.count("jumper"), site.lay, site.ground, site.lo, site.hi, site.parts)
    structure, seats = _structure(rc, rng, site)
    structure.update(buildings=n_buildings, glass_facades=n_facades, trampolines=len(tramps))

    actors: list[Actor] = [rig.actor] if rig is not None else []
    actors += _movers(rng, paths, site.ground, ids)
    actors += _still_people(rng, kinds, site.lay, site.ground, ids, site.lo, site.hi, seats, tramps)
    if site.road is not None:
        actors += _road_cars(rc, rng, kinds.count("car"), site.road, site.half_x, duration, rig, site.ground, ids)
    actors += _parked_cars(rng, draw_count(rng, rc.parked_cars), site.road, site.lay, site.ground, ids, site.lo,
                           site.hi, site.n_road)
    has_nav, T_initial, err = _navigation(rc, rng, rig, tgt_mount)
    road = site.road
    draws = {
        "area_m": [site.W, site.D],
        "road": None if road is None else {"y": road.y, "lane_m": road.lane, "parking_m": road.park},
        "reference": {"model": reference.model, "rate_hz": reference.rate_hz, "mount": ref_mount.kind,
                      "height_m": ref_mount.height, "pitch_deg": ref_mount.pitch_deg},
        "target": _target_draws(mode, target, tgt_mount, rig, ref_xy),
        "nav": has_nav, "initial_pose": T_initial is not None, "initial_error_m": err[0], "initial_error_deg": err[1],
        "structure": structure, "actor_kinds_drawn": dict(Counter(kinds)),
        "actor_counts": dict(Counter(a.kind for a in actors)),
    }
    return Scenario("randomised", StaticScene(Mesh.concat(site.parts), site.ground), actors,
                    ref_mount.T_local_sensor, rig.actor if rig else None, rig.pose if rig else None,
                    tgt_mount.T_local_sensor if tgt_mount else None, rig.speed if rig else 0.0,
                    has_nav=has_nav, T_local_target_initial=T_initial, draws=draws)
