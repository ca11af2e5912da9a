"""Scenario configs and procedural layouts: ``rooftop``, ``playground``, ``street``, ``randomised`` and ``city``.

Each builder draws a layout from the seed in the LOCAL metric frame (origin near the scene centre,
z up, z = 0 near the ground) and returns a :class:`Scenario`: the static scene, the actors, the rig that
carries the target (if mobile), and the scanner mounts. Walking paths are drawn first and the static
furniture keeps clear of them, so people walk around benches and trees, not through them. The three
hand-built builders are here; ``randomised`` (everything drawn from wide ranges) is in
:mod:`lidar_fg.sim.randomised`, ``city`` (a street grid with several references and many targets) in
:mod:`lidar_fg.sim.city`, and the parts they share in :mod:`lidar_fg.sim.layout`.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from lidar_fg.config import Config
from lidar_fg.errors import ConfigError
from lidar_fg.io.frames import FRAME_EXTENSIONS
from lidar_fg.sim import meshes as mk
from lidar_fg.sim.actors import (
    Actor,
    Car,
    PathMotion,
    Pedestrian,
    StaticMotion,
    poses_from_ypr,
    smooth_loop,
    trampoline_mesh,
)
from lidar_fg.sim.city import CityConfig, build_city
from lidar_fg.sim.clocks import ClockConfig
from lidar_fg.sim.layout import (
    IdCounter,
    Layout,
    Scenario,
    building_row,
    draw_count,
    look_at_yaw,
    person_rig,
    place_benches,
    place_poles,
    place_trees,
    roof_rig,
    sidewalk_furniture,
    tripod_legs,
    walker_path,
)
from lidar_fg.sim.meshes import Mesh
from lidar_fg.sim.navigation import AhrsConfig, GnssConfig
from lidar_fg.sim.randomised import RandomisedConfig, build_randomised, draw_sensors
from lidar_fg.sim.scanners import ScannerConfig, default_scanner
from lidar_fg.sim.scene import Ground, StaticScene, smooth_noise

SCENARIOS = ("rooftop", "playground", "street", "randomised", "city")


@dataclass
class LayoutConfig(Config):
    """Counts (lo, hi: drawn uniformly, inclusive) of scene elements and the rig speed range (m/s)."""

    walkers: tuple[int, int] = (5, 9)
    runners: tuple[int, int] = (0, 0)
    standing: tuple[int, int] = (2, 4)
    sitting: tuple[int, int] = (1, 3)
    jumpers: tuple[int, int] = (0, 0)
    cars: tuple[int, int] = (0, 0)
    parked_cars: tuple[int, int] = (0, 0)
    trees: tuple[int, int] = (3, 6)
    benches: tuple[int, int] = (4, 7)
    poles: tuple[int, int] = (4, 7)
    rig_speed: tuple[float, float] = (1.1, 1.3)


@dataclass
class ScenarioConfig(Config):
    """Everything a simulation draws from; saved in dataset.json under "simulation".

    World frame: ``crs`` sized coordinates; the local frame is placed at an origin drawn from
    ``origin_x/y/z`` (m, easting/northing/height) and rotated by a yaw drawn from ``world_yaw_deg``.
    Times are on the reference (GNSS) clock, starting at an epoch drawn from ``epoch_s`` (Unix-like s,
    rounded to the reference period). The reference records ``reference_margin_s`` before and after the
    target. ``track_dt_s`` is the sampling of the actor tracks in truth/actors.npz.

    ``randomised`` holds the ranges of the ``randomised`` scenario (None for the others, and then left out of
    :meth:`to_dict`); for it, :func:`draw_config` replaces ``reference``, ``target``, ``clock``, ``gnss``
    and ``ahrs`` by what the seed draws, which is what dataset.json records. ``city`` holds the grid and the
    scanner counts of the ``city`` scenario (None for the others, and then left out of :meth:`to_dict`); its
    references all use ``reference``, its targets ``target``, each target with a clock of its own drawn
    from ``clock``.
    """

    scenario: str = "rooftop"
    reference: ScannerConfig = field(default_factory=lambda: default_scanner("horizon"))
    target: ScannerConfig = field(default_factory=lambda: default_scanner("avia"))
    clock: ClockConfig = field(default_factory=ClockConfig)
    gnss: GnssConfig = field(default_factory=GnssConfig)
    ahrs: AhrsConfig = field(default_factory=AhrsConfig)
    layout: LayoutConfig = field(default_factory=LayoutConfig)
    crs: str = "EPSG:6677"
    origin_x: tuple[float, float] = (-14000.0, -10500.0)
    origin_y: tuple[float, float] = (-40000.0, -30000.0)
    origin_z: tuple[float, float] = (5.0, 40.0)
    world_yaw_deg: tuple[float, float] = (-180.0, 180.0)
    epoch_s: tuple[float, float] = (1.70e9, 1.73e9)
    reference_margin_s: float = 0.6
    track_dt_s: float = 0.01
    frame_format: str = "npz"
    write_intensity: bool = True
    randomised: RandomisedConfig | None = None
    city: CityConfig | None = None
    vary_sensors: bool = False  # hand-built layouts with this seed's scanners, clock and nav sigmas drawn as
    # ``randomised`` draws them (from ``randomised`` or its defaults); the layout stays the seed's own

    choices = {"scenario": SCENARIOS, "frame_format": tuple(e.lstrip(".") for e in FRAME_EXTENSIONS)}

    def to_dict(self) -> dict:
        d = super().to_dict()
        if self.randomised is None:  # the hand-built scenarios write what they always wrote
            del d["randomised"]
        if self.city is None:
            del d["city"]
        if not self.vary_sensors:
            del d["vary_sensors"]
        return d


def default_config(scenario: str) -> ScenarioConfig:
    """The documented defaults of one scenario."""
    if scenario == "rooftop":
        return ScenarioConfig(scenario="rooftop")
    if scenario == "playground":
        return ScenarioConfig(
            scenario="playground", reference=default_scanner("vlp32c"), target=default_scanner("avia"),
            layout=LayoutConfig(walkers=(2, 5), runners=(2, 5), standing=(2, 4), sitting=(1, 3), jumpers=(2, 5),
                                trees=(6, 12), benches=(3, 6), poles=(3, 6), rig_speed=(0.0, 0.0)))
    if scenario == "street":
        return ScenarioConfig(
            scenario="street", reference=default_scanner("vlp32c"), target=default_scanner("avia"),
            layout=LayoutConfig(walkers=(4, 9), standing=(1, 4), sitting=(0, 0), cars=(4, 9), parked_cars=(3, 8),
                                trees=(8, 16), benches=(0, 2), poles=(6, 12), rig_speed=(5.0, 10.0)))
    if scenario == "randomised":
        return ScenarioConfig(scenario="randomised", randomised=RandomisedConfig())
    if scenario == "city":
        return ScenarioConfig(
            scenario="city", reference=default_scanner("vlp32c"), target=default_scanner("avia"), city=CityConfig(),
            layout=LayoutConfig(walkers=(8, 14), standing=(2, 5), sitting=(0, 3), cars=(5, 10), parked_cars=(8, 16),
                                trees=(3, 6), benches=(2, 4), poles=(2, 4), rig_speed=(5.0, 10.0)))
    raise ConfigError(f"unknown scenario {scenario!r} (known: {', '.join(SCENARIOS)})")


def draw_config(cfg: ScenarioConfig, rng: np.random.Generator,
                sensor_rng: np.random.Generator | None = None) -> ScenarioConfig:
    """The concrete config of one seed: for ``randomised`` the scanners, clock ranges and drop rate and the
    GNSS/AHRS sigmas drawn from ``cfg.randomised`` (its defaults when None) with the layout ``rng``; for a
    hand-built scenario with ``vary_sensors`` the same draws from ``sensor_rng`` (its layout draws unchanged);
    the others unchanged, no draw."""
    if cfg.scenario == "randomised":
        pass
    elif cfg.vary_sensors and sensor_rng is not None:
        rng = sensor_rng
    else:
        return cfg
    rc = cfg.randomised if cfg.randomised is not None else RandomisedConfig()
    return cfg.replace(randomised=rc, **draw_sensors(rc, rng, cfg.clock, cfg.gnss, cfg.ahrs))


def _add_people(rng, lay: Layout, ground: Ground, ids: IdCounter, cfg: LayoutConfig, lo, hi, actors: list[Actor],
                bench_seats: list[tuple[np.ndarray, float]]) -> None:
    """Standing people in free places and sitting people on benches."""
    for _ in range(draw_count(rng, cfg.standing)):
        xy = lay.place(lo, hi, 0.4)
        if xy is not None:
            actors.append(Pedestrian(ids(), StaticMotion(xy, float(rng.uniform(-np.pi, np.pi))), ground, rng,
                                     "stand", kind="standing"))
    for seat, yaw in bench_seats[: draw_count(rng, cfg.sitting)]:
        actors.append(Pedestrian(ids(), StaticMotion(seat, yaw), ground, rng, "sit", kind="sitting"))


# ------------------------------------------------------------------------------------------------ rooftop
def build_rooftop(cfg: ScenarioConfig, rng: np.random.Generator, duration: float) -> Scenario:
    """A building roof: parapets, a raised terrace with stairs, a stair house, HVAC units, planters with
    trees, benches, lamps; neighbouring buildings and the street far below. Horizon-like reference on a
    mast in a corner; Avia-like target carried by a person walking a loop."""
    L = cfg.layout
    W, D = rng.uniform(44, 60), rng.uniform(32, 44)
    hb = rng.uniform(12, 25)
    a = rng.uniform(0, 2 * np.pi)
    deck = Ground.generate(rng, -W / 2, W / 2, -D / 2, D / 2, 1.0, (0.01 * np.cos(a), 0.01 * np.sin(a)), 0.01, 0.003)
    street = Ground.generate(rng, -W / 2 - 70, W / 2 + 70, -D / 2 - 70, D / 2 + 70, 2.0, (0.0, 0.0), 0.05, 0.01,
                             z0=-hb)
    parts: list[Mesh] = [deck.mesh(0.3, rng), street.mesh(0.2, rng), mk.box((W, D, hb), (0, 0, -hb / 2 - 0.08), 0, 0.3)]
    ph = rng.uniform(1.0, 1.2)
    edges = ((0, D / 2, W + 0.6, 0.3), (0, -D / 2, W + 0.6, 0.3), (W / 2, 0, 0.3, D), (-W / 2, 0, 0.3, D))
    for cx, cy, sx, sy in edges:  # parapets
        z = float(deck.z_at(cx * 0.99, cy * 0.99))
        parts.append(mk.box((sx, sy, ph + 0.2), (cx, cy, z + ph / 2 - 0.1), 0, 0.4))
    for _ in range(int(rng.integers(5, 9))):  # neighbours
        side = rng.integers(4)
        along = rng.uniform(-0.6, 0.6) * (W if side < 2 else D)
        gap = rng.uniform(12, 35)
        bw, bd, bh = rng.uniform(12, 30), rng.uniform(10, 25), hb + rng.uniform(-8, 15)
        cx, cy = [(along, D / 2 + gap + bd / 2), (along, -D / 2 - gap - bd / 2),
                  (W / 2 + gap + bd / 2, along), (-W / 2 - gap - bd / 2, along)][side]
        parts.append(mk.box((bw, bd, bh), (cx, cy, -hb + bh / 2), 0, float(rng.uniform(0.25, 0.5))))

    lay = Layout(rng)
    inner_lo, inner_hi = np.array([-W / 2 + 2, -D / 2 + 2]), np.array([W / 2 - 2, D / 2 - 2])
    # reference in a corner on a mast, looking across the roof
    corner = np.array([rng.choice([-1, 1]) * (W / 2 - 1.2), rng.choice([-1, 1]) * (D / 2 - 1.2)])
    mast_h = rng.uniform(2.6, 3.6)
    zc = float(deck.z_at(*corner))
    parts.append(mk.cylinder(0.05, mast_h - 0.1, (*corner, zc), 8, 0.5))
    lay.circles.append((corner, 1.5))
    yaw_ref = look_at_yaw(corner, (0, 0)) + np.radians(rng.uniform(-10, 10))
    T_ref = poses_from_ypr(np.array([[*corner, zc + mast_h]]), yaw_ref, np.radians(rng.uniform(6, 11)),
                           np.radians(rng.uniform(-1, 1)))[0]
    # the rig walks a loop around the roof
    rig_loop = smooth_loop(rng, rng.uniform(-2, 2, 2), np.array([W / 2 - 7, D / 2 - 7]) * rng.uniform(0.75, 0.95, 2),
                           wobble=0.08)
    lay.add_path(rig_loop, 1.2)
    walk_paths = []
    for _ in range(draw_count(rng, L.walkers) + draw_count(rng, L.runners)):
        xy, mode = walker_path(rng, inner_lo + 1, inner_hi - 1)
        walk_paths.append((xy, mode))
        lay.add_path(xy, 0.9)
    # structures away from the paths
    tl = lay.place(inner_lo + 5, inner_hi - 5, 5.0)
    if tl is not None:  # raised terrace with a flight of stairs
        th, tw, td = rng.uniform(0.8, 1.2), rng.uniform(6, 9), rng.uniform(5, 7)
        z = float(deck.z_at(*tl))
        ty = float(rng.uniform(0, np.pi))
        parts.append(mk.box((tw, td, th), (*tl, z + th / 2 - 0.05), ty, 0.35))
        n = int(np.ceil(th / 0.17))
        base = np.array([*tl, z]) + mk.rot_z(ty) @ [tw / 2 + n * 0.3, 0, 0]
        parts.append(mk.stairs(n, 2.0, 0.3, th / n, base, ty + np.pi))
    sh = lay.place(inner_lo + 3, inner_hi - 3, 3.5)
    if sh is not None:  # stair house
        parts.append(mk.box((rng.uniform(4, 6), rng.uniform(3, 5), rng.uniform(2.7, 3.3)),
                           (*sh, float(deck.z_at(*sh)) + 1.45), float(rng.uniform(0, np.pi)), 0.4))
    for _ in range(int(rng.integers(2, 6))):  # HVAC units
        p = lay.place(inner_lo, inner_hi, 1.6)
        if p is not None:
            h = rng.uniform(0.9, 1.8)
            parts.append(mk.box((rng.uniform(1, 3), rng.uniform(1, 2), h), (*p, float(deck.z_at(*p)) + h / 2),
                               float(rng.uniform(0, np.pi)), 0.55))
    place_trees(rng, lay, deck, draw_count(rng, L.trees), inner_lo, inner_hi, parts, planter=True)
    seats = place_benches(rng, lay, deck, draw_count(rng, L.benches), inner_lo, inner_hi, parts)
    place_poles(rng, lay, deck, draw_count(rng, L.poles), inner_lo, inner_hi, parts)

    ids = IdCounter()
    actors: list[Actor] = []
    speed = float(rng.uniform(*L.rig_speed))
    rig_motion = PathMotion(rig_loop, speed, float(rng.uniform(0, 100)), "loop", 0.06, 0.15, float(rng.uniform(0, 6)))
    rig, target_pose, _, _ = person_rig(rng, rig_motion, deck, ids)
    actors.append(rig)

    _add_walkers_on(rng, walk_paths, deck, ids, actors)
    _add_people(rng, lay, deck, ids, L, inner_lo, inner_hi, actors, seats)
    return Scenario("rooftop", StaticScene(Mesh.concat(parts), deck), actors, T_ref, rig, target_pose,
                    rig_speed=speed)


def _add_walkers_on(rng, paths, ground: Ground, ids: IdCounter, actors: list[Actor]) -> None:
    for xy, mode in paths:
        run = rng.random() < 0.15
        v = float(rng.uniform(2.5, 3.5) if run else rng.uniform(0.8, 1.6))
        mot = PathMotion(xy, v, float(rng.uniform(0, 1e3)), mode, 0.08, float(rng.uniform(0.05, 0.2)),
                         float(rng.uniform(0, 6.3)))
        actors.append(Pedestrian(ids(), mot, ground, rng, "run" if run else "walk",
                                 kind="runner" if run else "pedestrian"))


# --------------------------------------------------------------------------------------------- playground
def build_playground(cfg: ScenarioConfig, rng: np.random.Generator, duration: float) -> Scenario:
    """A park playground: fence, trampolines with jumpers, a climbing frame with slide, trees, benches, lamps,
    a low wall, school buildings; runners and walkers. Fixed VLP-32C-like reference on a tripod, fixed
    Avia-like target elsewhere (its pose is unknown to the pipeline)."""
    L = cfg.layout
    half = rng.uniform(32, 40)
    a = rng.uniform(0, 2 * np.pi)
    s = rng.uniform(0.005, 0.02)
    ground = Ground.generate(rng, -half - 25, half + 25, -half - 25, half + 25, 1.0, (s * np.cos(a), s * np.sin(a)),
                             0.08, 0.015)
    parts: list[Mesh] = [ground.mesh(0.22, rng)]
    # fence: posts and two rails per side
    for k in range(4):
        c = np.array([[half, 0], [-half, 0], [0, half], [0, -half]][k], float)
        along = np.array([0, 1.0]) if k < 2 else np.array([1.0, 0])
        for u in np.arange(-half, half + 0.01, 2.5):
            p = c + along * u
            parts.append(mk.cylinder(0.04, 1.2, (*p, float(ground.z_at(*p)) - 0.1), 6, 0.5))
        zmid = float(ground.z_at(*c))
        for hz in (0.5, 1.05):
            yaw = 0.0 if k >= 2 else np.pi / 2
            parts.append(mk.box((2 * half, 0.05, 0.06), (*c, zmid + hz), yaw, 0.5))
    for _ in range(int(rng.integers(1, 4))):  # buildings outside the fence
        side = rng.integers(4)
        bw, bd, bh = rng.uniform(20, 40), rng.uniform(10, 16), rng.uniform(6, 14)
        along = rng.uniform(-half / 2, half / 2)
        gap = half + rng.uniform(3, 10) + bd / 2
        cx, cy = [(along, gap), (along, -gap), (gap, along), (-gap, along)][side]
        yaw = 0.0 if side < 2 else np.pi / 2
        parts.append(mk.box((bw, bd, bh), (cx, cy, float(ground.z_at(cx, cy)) + bh / 2 - 0.5), yaw, 0.35))
    lo, hi = np.array([-half + 2, -half + 2]), np.array([half - 2, half - 2])
    lay = Layout(rng)
    ref_xy = rng.uniform(lo + 4, hi - 4) * 0.6
    lay.circles.append((ref_xy, 1.0))
    ang = rng.uniform(0, 2 * np.pi)
    tgt_xy = ref_xy + rng.uniform(10, 22) * np.array([np.cos(ang), np.sin(ang)])
    tgt_xy = np.clip(tgt_xy, lo + 2, hi - 2)
    lay.circles.append((tgt_xy, 1.0))
    # trampolines with jumpers
    tramps = []
    for _ in range(int(rng.integers(2, 5))):
        r = float(rng.uniform(1.5, 2.2))
        p = lay.place(lo + 3, hi - 3, r + 0.8)
        if p is not None:
            h = float(rng.uniform(0.55, 0.8))
            parts.append(trampoline_mesh((*p, float(ground.z_at(*p))), r, h))
            tramps.append((p, r, h))
    # paths for walkers / runners
    paths = []
    for kind, n in (("walk", draw_count(rng, L.walkers)), ("run", draw_count(rng, L.runners))):
        for _ in range(n):
            xy, mode = walker_path(rng, lo + 1, hi - 1, loop_prob=0.8 if kind == "run" else 0.5)
            if kind == "run":
                xy = smooth_loop(rng, rng.uniform(lo + 12, hi - 12), rng.uniform(6, 14, 2))
                mode = "loop"
            paths.append((xy, mode, kind))
            lay.add_path(xy, 0.9)
    # climbing frame with a slide
    for _ in range(int(rng.integers(1, 3))):
        p = lay.place(lo + 3, hi - 3, 3.0)
        if p is None:
            continue
        z = float(ground.z_at(*p))
        yaw = float(rng.uniform(0, np.pi))
        frame = [mk.cylinder(0.05, 2.6, (sx * 1.0, sy * 1.0, 0), 8, 0.6) for sx in (-1, 1) for sy in (-1, 1)]
        frame += [mk.box((2.2, 2.2, 0.08), (0, 0, 1.4), 0, 0.45), mk.box((2.3, 2.3, 0.6), (0, 0, 2.9), 0, 0.6)]
        slide = mk.box((3.0, 0.6, 0.05), (2.3, 0, 0.7), 0, 0.7)
        slide.vertices[:, 2] += -(slide.vertices[:, 0] - 2.3) * 0.45
        T = np.eye(4)
        T[:3, :3] = mk.rot_z(yaw)
        T[:3, 3] = [*p, z]
        parts.append(Mesh.concat(frame + [slide]).transformed(T))
    # low wall
    wl = lay.place(lo + 6, hi - 6, 4.0)
    if wl is not None:
        wlen, wh = rng.uniform(8, 18), rng.uniform(0.6, 1.2)
        parts.append(mk.box((wlen, 0.3, wh + 0.3), (*wl, float(ground.z_at(*wl)) + wh / 2 - 0.15),
                           float(rng.uniform(0, np.pi)), 0.4))
    place_trees(rng, lay, ground, draw_count(rng, L.trees), lo, hi, parts)
    seats = place_benches(rng, lay, ground, draw_count(rng, L.benches), lo, hi, parts)
    place_poles(rng, lay, ground, draw_count(rng, L.poles), lo, hi, parts)
    # scanners on tripods
    zr = float(ground.z_at(*ref_xy))
    ref_h = rng.uniform(1.8, 2.2)
    T_ref = poses_from_ypr(np.array([[*ref_xy, zr + ref_h]]), rng.uniform(-np.pi, np.pi),
                           np.radians(rng.uniform(-2, 2)), np.radians(rng.uniform(-2, 2)))[0]
    zt = float(ground.z_at(*tgt_xy))
    look = tramps[0][0] if tramps else np.zeros(2)
    T_tgt = poses_from_ypr(np.array([[*tgt_xy, zt + rng.uniform(1.5, 2.5)]]),
                           look_at_yaw(tgt_xy, look) + np.radians(rng.uniform(-20, 20)),
                           np.radians(rng.uniform(3, 12)), np.radians(rng.uniform(-2, 2)))[0]
    for xy, z, h in ((ref_xy, zr, ref_h), (tgt_xy, zt, T_tgt[2, 3] - zt)):
        parts += tripod_legs(xy, z, h)
    ids = IdCounter()
    actors: list[Actor] = []
    for k in range(min(draw_count(rng, L.jumpers), 2 * len(tramps))):  # at most two per trampoline
        p, r, h = tramps[k % len(tramps)]
        off = rng.uniform(-0.4, 0.4, 2) * r if k >= len(tramps) else np.zeros(2)
        actors.append(Pedestrian(ids(), StaticMotion(p + off, float(rng.uniform(-np.pi, np.pi))), ground, rng,
                                 "jump", z_base=h, kind="jumper"))
    for xy, mode, kind in paths:
        v = float(rng.uniform(2.5, 4.0) if kind == "run" else rng.uniform(0.8, 1.6))
        mot = PathMotion(xy, v, float(rng.uniform(0, 1e3)), mode, 0.08, float(rng.uniform(0.05, 0.2)),
                         float(rng.uniform(0, 6.3)))
        actors.append(Pedestrian(ids(), mot, ground, rng, kind, kind="runner" if kind == "run" else "pedestrian"))
    _add_people(rng, lay, ground, ids, L, lo, hi, actors, seats)
    return Scenario("playground", StaticScene(Mesh.concat(parts), ground), actors, T_ref, None, None, T_tgt)


# ------------------------------------------------------------------------------------------------- street
def build_street(cfg: ScenarioConfig, rng: np.random.Generator, duration: float) -> Scenario:
    """An urban street along local x: two lanes, a parking strip, curbs, sidewalks, buildings with facade
    detail, street lights, trees; moving and parked cars, pedestrians. VLP-32C-like reference on a roadside
    pole; Avia-like target on the roof of a car driving at 5-10 m/s."""
    L = cfg.layout
    speed = float(rng.uniform(*L.rig_speed))
    run = speed * duration
    half_len = max(140.0, run / 2 + 110.0)
    lane = 3.5
    park = 2.3
    y_r0, y_r1 = -lane, lane + park  # road from y_r0 to y_r1
    walk_w = rng.uniform(3.0, 4.5)
    ys = np.concatenate([np.arange(-45, y_r0 - walk_w, 1.5), np.linspace(y_r0 - walk_w, y_r0 - 0.02, 4),
                         np.linspace(y_r0, y_r1, 8), np.linspace(y_r1 + 0.02, y_r1 + walk_w, 4),
                         np.arange(y_r1 + walk_w + 1.0, 45, 1.5)])
    xs = np.arange(-half_len - 20, half_len + 20.01, 1.0)
    gx, gy = np.meshgrid(xs, ys)
    slope = rng.uniform(-0.025, 0.025)
    road = (gy >= y_r0) & (gy <= y_r1)
    camber = np.where(road, -0.02 * np.abs(gy - (y_r0 + y_r1) / 2), -0.02 * (y_r1 - y_r0) / 2)
    curb = np.where(road, 0.0, 0.14)
    und = 0.06 * smooth_noise(rng, gx.shape, 12.0)
    Z = slope * gx + camber + curb + und + 0.004 * rng.normal(size=gx.shape)
    ground = Ground(xs, ys, Z)
    refl = np.where(road[:-1, :-1], 0.15, 0.3) * (1 + 0.15 * rng.normal(size=(len(ys) - 1, len(xs) - 1)))
    parts: list[Mesh] = [mk.heightfield(xs, ys, Z, np.clip(refl, 0.05, 0.6))]
    for yl in (0.0,):  # lane marking: brighter dashes
        for x0 in np.arange(-half_len, half_len, 9.0):
            parts.append(mk.box((3.0, 0.15, 0.02), (x0, yl, float(ground.z_at(x0, yl)) + 0.005), 0, 0.8))
    # buildings along both sides
    for side in (-1, 1):
        edge = (y_r0 - walk_w) if side < 0 else (y_r1 + walk_w)
        building_row(rng, ground, parts, -half_len - 20, half_len + 20, edge, side)
    lay = Layout(rng)
    # sidewalk furniture: poles, trees at regular-ish spacing, with gaps
    for side in (-1, 1):
        ycurb = (y_r0 - 0.6) if side < 0 else (y_r1 + 0.6)
        ytree = (y_r0 - 1.6) if side < 0 else (y_r1 + 1.6)
        sidewalk_furniture(rng, ground, lay, parts, -half_len, half_len, ycurb, ytree)
    # reference on a roadside pole
    side = rng.choice([-1, 1])
    ref_xy = np.array([rng.uniform(-20, 20), (y_r0 - 0.8) if side < 0 else (y_r1 + 0.8)])
    ref_h = rng.uniform(3.5, 5.0)
    zr = float(ground.z_at(*ref_xy))
    parts.append(mk.cylinder(0.09, ref_h - 0.12, (*ref_xy, zr), 10, 0.5))
    T_ref = poses_from_ypr(np.array([[*ref_xy, zr + ref_h]]), rng.uniform(-np.pi, np.pi),
                           np.radians(rng.uniform(-1.5, 1.5)), np.radians(rng.uniform(-1.5, 1.5)))[0]
    ids = IdCounter()
    actors: list[Actor] = []
    # the rig car in lane A (+x), passing the reference mid-run
    x_start = -run / 2 + rng.uniform(-15, 15) - 5
    xl = np.linspace(x_start - 20, x_start + run * 1.2 + 30, 300)
    wob = 0.15 * np.sin(2 * np.pi * xl / rng.uniform(60, 120) + rng.uniform(0, 6))
    rig_path = np.column_stack([xl, -lane / 2 + wob])
    rig_motion = PathMotion(rig_path, speed, 20.0, "once", 0.04, 0.07, float(rng.uniform(0, 6)))
    rig, target_pose, _, _ = roof_rig(rng, rig_motion, ground, ids)
    actors.append(rig)

    # other cars: same lane as a platoon (same speed), the other lane towards -x
    n_cars = draw_count(rng, L.cars)
    for k in range(n_cars):
        if k % 3 == 0:
            gap = rng.uniform(15, 40) * (1 if rng.random() < 0.5 else -1) * (1 + k // 3)
            mot = PathMotion(rig_path, speed, 20.0 + gap, "once", 0.04, 0.07, rig_motion.phase)
        else:
            v = rng.uniform(6, 14)
            xb = np.linspace(half_len + 20, -half_len - 20, 200)
            path = np.column_stack([xb, lane / 2 + 0.1 * np.sin(xb / 40 + k)])
            mot = PathMotion(path, v, float(rng.uniform(-v * duration, path[0, 0] - path[-1, 0])), "once", 0.03, 0.1)
        actors.append(Car(ids(), mot, ground, rng))
    for _ in range(draw_count(rng, L.parked_cars)):
        x = rng.uniform(-half_len + 10, half_len - 10)
        p = np.array([x, lane + park / 2])
        if lay.free(p, 2.6, paths=False):
            lay.circles.append((p, 2.6))
            actors.append(Car(ids(), StaticMotion(p, float(rng.choice([0, np.pi]) + rng.normal(0, 0.03))), ground,
                              rng, kind="parked_car"))
    # pedestrians on the sidewalks
    for _ in range(draw_count(rng, L.walkers)):
        sd = rng.choice([-1, 1])
        y = (y_r0 - rng.uniform(0.8, walk_w - 0.6)) if sd < 0 else (y_r1 + rng.uniform(0.8, walk_w - 0.6))
        x0 = rng.uniform(-half_len / 2, half_len / 2)
        seg = rng.uniform(20, 60)
        path = np.column_stack([np.linspace(x0, x0 + seg, 100), np.full(100, y)])
        mot = PathMotion(path, float(rng.uniform(0.8, 1.6)), float(rng.uniform(0, 200)), "pingpong", 0.08, 0.1,
                         float(rng.uniform(0, 6)))
        actors.append(Pedestrian(ids(), mot, ground, rng, "walk"))
    for _ in range(draw_count(rng, L.standing)):
        sd = rng.choice([-1, 1])
        y = (y_r0 - rng.uniform(1.0, walk_w - 0.5)) if sd < 0 else (y_r1 + rng.uniform(1.0, walk_w - 0.5))
        p = np.array([rng.uniform(-half_len / 2, half_len / 2), y])
        if lay.free(p, 0.5, paths=False):
            actors.append(Pedestrian(ids(), StaticMotion(p, float(rng.uniform(-np.pi, np.pi))), ground, rng, "stand",
                                     kind="standing"))
    return Scenario("street", StaticScene(Mesh.concat(parts), ground), actors, T_ref, rig, target_pose,
                    rig_speed=speed)


def _build_randomised(cfg: ScenarioConfig, rng: np.random.Generator, duration: float) -> Scenario:
    rc = cfg.randomised if cfg.randomised is not None else RandomisedConfig()
    return build_randomised(rc, cfg.reference, cfg.target, rng, duration)


def _build_city(cfg: ScenarioConfig, rng: np.random.Generator, duration: float) -> Scenario:
    return build_city(cfg.city if cfg.city is not None else CityConfig(), cfg.layout, rng, duration)


BUILDERS = {"rooftop": build_rooftop, "playground": build_playground, "street": build_street,
            "randomised": _build_randomised, "city": _build_city}


def build_scenario(cfg: ScenarioConfig, rng: np.random.Generator, duration: float) -> Scenario:
    if cfg.scenario not in BUILDERS:
        raise ConfigError(f"unknown scenario {cfg.scenario!r} (known: {', '.join(SCENARIOS)})")
    return BUILDERS[cfg.scenario](cfg, rng, duration)
