"""The simulation loop: draw a scenario and clocks from the seed, cast every sweep, write the dataset.

Time base: all true times are on the reference clock (GNSS time, s). A frame's stamp marks the START of
its sweep (the first ray); per-point ``t`` is the time since that first ray. For the target,
``t_true`` in truth/frames.csv is the true time of that same instant, ``offset_true = t_true - stamp``
(stamping jitter included), and the pose columns are ``T_world_sensor`` of the target at ``t_true``.
"""

from __future__ import annotations

from concurrent.futures import Future, ThreadPoolExecutor
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from lidar_fg.attacks import AttackSpec, apply_attacks, check_attacks
from lidar_fg.errors import ConfigError
from lidar_fg.geometry import make_T, rot_z, xyz_quat_from_T
from lidar_fg.io.dataset import DatasetWriter
from lidar_fg.io.truth import write_actors, write_labels, write_reference_frames, write_scene
from lidar_fg.sim.clocks import TargetClock, sweep_times, to_ns
from lidar_fg.sim.navigation import simulate_ahrs, simulate_gnss
from lidar_fg.sim.raycast import SweepResult, cast_sweep
from lidar_fg.sim.scanners import MODEL_NAMES, ScannerModel, make_scanner
from lidar_fg.sim.scenarios import SCENARIOS, Scenario, ScenarioConfig, build_scenario, default_config, draw_config
from lidar_fg.types import Frame, ScannerInfo

REFERENCE, TARGET = "reference", "target"


@dataclass
class Timeline:
    """True sweep start times of both scanners and the target's stamps (after dropping frames)."""

    t_begin: float
    t_ref: np.ndarray
    t_tgt: np.ndarray
    stamp_tgt_ns: np.ndarray
    clock: TargetClock
    n_dropped: int


def _timeline(cfg: ScenarioConfig, rng: np.random.Generator, frames: int) -> Timeline:
    Pr, Pt = 1.0 / cfg.reference.rate_hz, 1.0 / cfg.target.rate_hz
    t_begin = float(np.round(rng.uniform(*cfg.epoch_s) / Pr) * Pr)
    duration = frames * Pt
    clock = TargetClock.draw(cfg.clock, rng, t_begin, duration)
    t_first = t_begin + float(rng.uniform(0.0, Pt))  # target phase independent of the reference's sweeps
    t_tgt = sweep_times(t_first, frames, Pt, clock.drift)
    stamps = clock.reading(t_tgt) + rng.normal(0.0, clock.jitter, frames)
    keep = rng.random(frames) >= cfg.clock.drop_rate
    keep[0] = True
    j0 = int(np.floor(-cfg.reference_margin_s / Pr))
    j1 = int(np.ceil((t_tgt[-1] + Pt - t_begin + cfg.reference_margin_s) / Pr))
    t_ref = t_begin + np.arange(j0, j1 + 1) * Pr
    return Timeline(t_begin, t_ref, t_tgt[keep], to_ns(stamps[keep]), clock, int((~keep).sum()))


def _world_frame(cfg: ScenarioConfig, rng: np.random.Generator) -> np.ndarray:
    """T_world_local: seeded EPSG:6677-sized origin (easting, northing, height) and yaw."""
    t = [rng.uniform(*cfg.origin_x), rng.uniform(*cfg.origin_y), rng.uniform(*cfg.origin_z)]
    return make_T(rot_z(np.radians(rng.uniform(*cfg.world_yaw_deg))), np.array(t))


class _Writer:
    """Writes frames and labels on one background thread (keeps order; zlib releases the GIL)."""

    def __init__(self, writer: DatasetWriter, max_pending: int = 6):
        self.writer = writer
        self.pool = ThreadPoolExecutor(max_workers=1)
        self.pending: list[Future] = []
        self.max_pending = max_pending

    def submit(self, fn, *args) -> None:
        self.pending.append(self.pool.submit(fn, *args))
        while len(self.pending) > self.max_pending:
            self.pending.pop(0).result()

    def close(self) -> None:
        for f in self.pending:
            f.result()
        self.pool.shutdown()


def _write_frame(writer: DatasetWriter, name: str, frame: Frame, res: SweepResult) -> None:
    writer.write_frame(name, frame)
    write_labels(writer.root / "truth", name, frame.stamp_ns, res.label.astype(np.uint16))


@dataclass
class World:
    """Everything drawn from the seed before casting: config, timeline, world frame, scene, scanner models."""

    cfg: ScenarioConfig
    timeline: Timeline
    T_world_local: np.ndarray
    scenario: Scenario
    reference_model: ScannerModel
    target_model: ScannerModel
    rngs: dict[str, np.random.Generator]


def build_world(scenario: str, frames: int, seed: int, config: ScenarioConfig | None = None) -> World:
    """Draw the scene, clocks and scanners exactly as :func:`simulate` does (tests rebuild truth with it)."""
    cfg = (config if config is not None else default_config(scenario)).replace(scenario=scenario)
    names = ("layout", "clock", "world", "nav", "reference", "target", "phase", "sensors")
    rngs = dict(zip(names, (np.random.default_rng(s) for s in np.random.SeedSequence(seed).spawn(8)), strict=True))
    # randomised (or vary_sensors): this seed's scanners, clock, nav; the first seven streams are as they were
    cfg = draw_config(cfg, rngs["layout"], rngs["sensors"])
    tl = _timeline(cfg, rngs["clock"], frames)
    T_world_local = _world_frame(cfg, rngs["world"])
    scn = build_scenario(cfg, rngs["layout"], float(tl.t_ref[-1] - tl.t_begin))
    ref_model, tgt_model = make_scanner(cfg.reference, rngs["phase"]), make_scanner(cfg.target, rngs["phase"])
    return World(cfg, tl, T_world_local, scn, ref_model, tgt_model, rngs)


def _check_attacks(attacks, frames: int) -> list[AttackSpec]:
    """Kinds, keys, values and frame ranges, checked before anything is simulated (the rest is checked
    against the written dataset by :func:`apply_attacks` before it changes a file)."""
    return check_attacks(attacks, frames)


def simulate(scenario: str, out: str | Path, frames: int = 300, seed: int = 0, attacks=(), preview: bool = False,
             overwrite: bool = False, config: ScenarioConfig | None = None, progress: bool = True) -> Path:
    """Simulate ``frames`` target sweeps of ``scenario`` into the dataset folder ``out``; returns its path.

    ``config`` defaults to :func:`default_config` of the scenario (the scenario name argument wins over
    ``config.scenario``). The reference covers the target's span plus ``reference_margin_s`` each side.
    """
    from tqdm import tqdm

    if scenario not in SCENARIOS:
        raise ConfigError(f"unknown scenario {scenario!r} (known: {', '.join(SCENARIOS)})")
    if int(frames) < 1:
        raise ConfigError(f"frames must be >= 1, got {frames}")
    specs = _check_attacks(attacks, int(frames))
    w = build_world(scenario, int(frames), int(seed), config)
    cfg, tl, T_world_local, scn = w.cfg, w.timeline, w.T_world_local, w.scenario
    ref_model, tgt_model = w.reference_model, w.target_model
    rng_nav, rng_ref, rng_tgt = w.rngs["nav"], w.rngs["reference"], w.rngs["target"]
    mobile = scn.target_is_mobile
    # mobile rigs carry RTK-GNSS + AHRS and fixed targets neither, unless the scenario says otherwise
    has_nav = mobile if scn.has_nav is None else scn.has_nav

    def T_world_target(t: np.ndarray) -> np.ndarray:
        return T_world_local @ scn.T_local_target(np.asarray(t) - tl.t_begin)

    T_world_ref = T_world_local @ scn.T_local_reference
    out = Path(out)
    meta = {"simulation": cfg.to_dict(),
            "simulation_run": {"scenario": scenario, "seed": int(seed), "frames": int(frames),
                               "attacks": [s.to_dict() for s in specs], "stamp_meaning": "start of sweep (first ray)"}}
    writer = DatasetWriter(out, name=f"sim-{scenario}-s{seed}", crs=cfg.crs, meta=meta, command="simulate",
                           frame_format=cfg.frame_format, overwrite=overwrite)
    ref_info = ScannerInfo(REFERENCE, "reference", MODEL_NAMES[cfg.reference.model], ref_model.pattern,
                           cfg.reference.rate_hz, T_world_ref, "gnss")
    tgt_extra = {"ahrs_sigma_deg": [cfg.ahrs.sigma_roll_pitch_deg] * 2 + [cfg.ahrs.sigma_yaw_deg]} if has_nav else {}
    T_world_tgt_initial = None if scn.T_local_target_initial is None else T_world_local @ scn.T_local_target_initial
    tgt_info = ScannerInfo(TARGET, "target", MODEL_NAMES[cfg.target.model], tgt_model.pattern, cfg.target.rate_hz,
                           T_world_tgt_initial, "ntp", np.asarray(cfg.gnss.lever_arm) if has_nav else None, tgt_extra)
    writer.add_scanner(ref_info)
    writer.add_scanner(tgt_info)

    events = [(t, REFERENCE, j) for j, t in enumerate(tl.t_ref)] + [(t, TARGET, k) for k, t in enumerate(tl.t_tgt)]
    events.sort()
    mid_t = float(tl.t_tgt[len(tl.t_tgt) // 2])
    j_prev = int(np.argmin(np.abs(tl.t_ref - mid_t)))
    keep_preview: dict[str, tuple[float, SweepResult]] = {}
    stats: dict[str, list[int]] = {REFERENCE: [], TARGET: []}
    bg = _Writer(writer)
    exclude = scn.rig.id if scn.rig is not None else None
    T_local_target = scn.T_local_target if mobile else scn.T_local_target_fixed
    try:
        for t, role, i in tqdm(events, desc=f"simulate {scenario}", unit="sweep", disable=not progress):
            tau = float(t - tl.t_begin)
            if role == REFERENCE:
                res = cast_sweep(scn.static, scn.actors, ref_model, rng_ref, scn.T_local_reference, tau, tau)
                stamp_ns = int(to_ns(t))
            else:
                res = cast_sweep(scn.static, scn.actors, tgt_model, rng_tgt, T_local_target, tau, tau, exclude)
                stamp_ns = int(tl.stamp_tgt_ns[i])
            stats[role].append(len(res.points))
            frame = Frame(res.points, stamp_ns, role, t=res.t,
                          intensity=res.intensity if cfg.write_intensity else None, index=i)
            bg.submit(_write_frame, writer, role, frame, res)
            if preview and ((role == TARGET and i == len(tl.t_tgt) // 2) or (role == REFERENCE and i == j_prev)):
                keep_preview[role] = (float(t), res)
    finally:
        bg.close()

    # navigation sensors of a mobile target
    if has_nav:
        t0, t1 = float(tl.t_tgt[0]) - 0.5, float(tl.t_tgt[-1]) + 0.5
        gnss, _ = simulate_gnss(cfg.gnss, rng_nav, T_world_target, t0, t1)
        writer.write_gnss(TARGET, gnss, latlon=cfg.gnss.latlon)
        writer.write_ahrs(TARGET, simulate_ahrs(cfg.ahrs, rng_nav, T_world_target, tl.clock.reading, t0, t1))

    # truth
    T_true = T_world_target(tl.t_tgt)
    xyz, q = xyz_quat_from_T(T_true)
    stamps = tl.stamp_tgt_ns * 1e-9
    rows = [{"frame": k, "stamp": float(stamps[k]), "t_true": float(tl.t_tgt[k]),
             "offset_true": float(tl.t_tgt[k] - stamps[k]), "x": xyz[k, 0], "y": xyz[k, 1], "z": xyz[k, 2],
             "qx": q[k, 0], "qy": q[k, 1], "qz": q[k, 2], "qw": q[k, 3], "attack": "none"}
            for k in range(len(tl.t_tgt))]
    tdir = writer.write_truth(rows, [])
    write_reference_frames(tdir, [(j, float(to_ns(t)) * 1e-9, float(t)) for j, t in enumerate(tl.t_ref)])
    _write_actors(tdir, scn, T_world_local, tl.t_begin, float(tl.t_ref[0]), float(tl.t_ref[-1]) + 0.1,
                  cfg.track_dt_s)
    scene_info = {
        "scenario": scenario, "seed": int(seed), "T_world_local": T_world_local.tolist(),
        "T_world_reference": T_world_ref.tolist(),
        "T_world_target": None if mobile else (T_world_local @ scn.T_local_target_fixed).tolist(),
        "t_begin": tl.t_begin, "clock": tl.clock.to_dict(), "n_dropped_target_frames": tl.n_dropped,
        "rig_id": -1 if scn.rig is None else scn.rig.id, "rig_kind": None if scn.rig is None else scn.rig.kind,
        "rig_speed": scn.rig_speed, "n_actors": len(scn.actors), "n_static_triangles": scn.static.n_triangles,
        "models": {REFERENCE: cfg.reference.model, TARGET: cfg.target.model},
        "points_per_frame": {k: {"min": int(np.min(v)), "median": float(np.median(v)), "max": int(np.max(v))}
                             for k, v in stats.items() if v},
        "label_meaning": "truth/labels/<scanner>/<stamp_ns>.npz 'label': 0 static, >0 actor id (see actors.npz)",
    }
    if scn.draws is not None:  # what a randomised scenario drew
        scene_info["randomised"] = scn.draws
    write_scene(tdir, scene_info)
    writer.close()
    # attacks on the written clean dataset (also writes truth/attack_frames.csv when there are none)
    apply_attacks(out, specs, seed=int(seed), progress=progress)
    if preview:
        from lidar_fg.sim.preview import save_preview

        save_preview(out / "preview.png", scn, T_world_local, T_world_ref, T_world_target, keep_preview, tl.t_begin,
                     title=f"{scenario} seed {seed}")
    return out


def _write_actors(truth_dir: Path, scn: Scenario, T_world_local: np.ndarray, t_begin: float, t0: float, t1: float,
                  dt: float) -> None:
    """Actor tracks on the reference clock: box centres (world), yaw (world, rad), sizes, kinds, visibility."""
    times = np.arange(t0, t1 + dt / 2, dt)
    tau = times - t_begin
    pos = np.zeros((len(scn.actors), len(times), 3))
    yaw = np.zeros((len(scn.actors), len(times)))
    vis = np.zeros((len(scn.actors), len(times)), bool)
    R, t = T_world_local[:3, :3], T_world_local[:3, 3]
    dyaw = np.arctan2(R[1, 0], R[0, 0])
    for i, a in enumerate(scn.actors):
        c, y, v = a.track(tau)
        pos[i] = c @ R.T + t
        yaw[i] = np.angle(np.exp(1j * (y + dyaw)))
        vis[i] = v
    write_actors(
        truth_dir, times=times, ids=np.array([a.id for a in scn.actors], np.int32),
        kind=np.array([a.kind for a in scn.actors]), positions=pos, yaw=yaw, visible=vis,
        sizes=np.array([a.size for a in scn.actors]).reshape(-1, 3),
        rig_id=np.int32(-1 if scn.rig is None else scn.rig.id),
    )
