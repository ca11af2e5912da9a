"""The simulation loop: draw a scenario and clocks from the seed, cast every sweep, write the dataset.

Time base: all true times are on the reference clock (GNSS time, s). A frame's stamp marks the START of
its sweep (the first ray); per-point ``t`` is the time since that first ray. For the target,
``t_true`` in truth/frames.csv is the true time of that same instant, ``offset_true = t_true - stamp``
(stamping jitter included), and the pose columns are ``T_world_sensor`` of the target at ``t_true``.

A scenario with several references and targets (``city``) casts every one of them; each target has a clock,
a sweep phase and dropped frames of its own (drawn from random streams of its own, spawned only then, so the
single-target scenarios draw exactly what they drew before), and the references cover the union of the
targets' spans plus the margin. truth/frames.csv is the first target's; truth/<target>/ holds the truth
tables of each target.
"""

from __future__ import annotations

from collections.abc import Callable
from concurrent.futures import Future, ThreadPoolExecutor
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from lidar_fg.attacks import AttackSpec, apply_attacks, check_attacks
from lidar_fg.errors import ConfigError
from lidar_fg.geometry import make_T, rot_z, xyz_quat_from_T
from lidar_fg.io.dataset import DatasetWriter
from lidar_fg.io.truth import (
    write_actors,
    write_attack_frames,
    write_labels,
    write_reference_frames,
    write_scene,
    write_truth,
)
from lidar_fg.sim.actors import Actor
from lidar_fg.sim.clocks import TargetClock, sweep_times, to_ns
from lidar_fg.sim.navigation import simulate_ahrs, simulate_gnss
from lidar_fg.sim.raycast import SweepResult, cast_sweep
from lidar_fg.sim.scanners import MODEL_NAMES, ScannerModel, make_scanner
from lidar_fg.sim.scenarios import SCENARIOS, Scenario, ScenarioConfig, build_scenario, default_config, draw_config
from lidar_fg.types import Frame, ScannerInfo

REFERENCE, TARGET = "reference", "target"


@dataclass
class Timeline:
    """True sweep start times of the references and one target's, and its stamps (after dropping frames);
    ``t_last``: the true start of the target's last sweep, dropped or not."""

    t_begin: float
    t_ref: np.ndarray
    t_tgt: np.ndarray
    stamp_tgt_ns: np.ndarray
    clock: TargetClock
    n_dropped: int
    t_last: float = 0.0


def _timeline(cfg: ScenarioConfig, rng: np.random.Generator, frames: int) -> Timeline:
    Pr = 1.0 / cfg.reference.rate_hz
    t_begin = float(np.round(rng.uniform(*cfg.epoch_s) / Pr) * Pr)
    return _target_timeline(cfg, rng, frames, t_begin)


def _target_timeline(cfg: ScenarioConfig, rng: np.random.Generator, frames: int, t_begin: float) -> Timeline:
    """One target's clock, sweeps and stamps from ``rng``, with the reference sweeps covering them."""
    Pt = 1.0 / cfg.target.rate_hz
    duration = frames * Pt
    clock = TargetClock.draw(cfg.clock, rng, t_begin, duration)
    t_first = t_begin + float(rng.uniform(0.0, Pt))  # target phase independent of the reference's sweeps
    t_tgt = sweep_times(t_first, frames, Pt, clock.drift)
    stamps = clock.reading(t_tgt) + rng.normal(0.0, clock.jitter, frames)
    keep = rng.random(frames) >= cfg.clock.drop_rate
    keep[0] = True
    return Timeline(t_begin, _reference_times(cfg, t_begin, float(t_tgt[-1])), t_tgt[keep], to_ns(stamps[keep]),
                    clock, int((~keep).sum()), float(t_tgt[-1]))


def _reference_times(cfg: ScenarioConfig, t_begin: float, t_last: float) -> np.ndarray:
    """Reference sweeps from ``reference_margin_s`` before ``t_begin`` to that margin after the target sweep
    that starts at ``t_last`` ends."""
    Pr, Pt = 1.0 / cfg.reference.rate_hz, 1.0 / cfg.target.rate_hz
    j0 = int(np.floor(-cfg.reference_margin_s / Pr))
    j1 = int(np.ceil((t_last + Pt - t_begin + cfg.reference_margin_s) / Pr))
    return t_begin + np.arange(j0, j1 + 1) * Pr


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
class TargetRun:
    """One target as :func:`simulate` casts it: its scanner, pose (a fixed (4, 4) or ``tau -> (N, 4, 4)``,
    local frame), timeline, the rig it rides (not seen by it), its random streams (returns, navigation)."""

    name: str
    model: ScannerModel
    pose: np.ndarray | Callable[[np.ndarray], np.ndarray]
    timeline: Timeline
    rig: Actor | None
    speed: float
    kind: str | None
    mobile: bool
    has_nav: bool
    rng: np.random.Generator
    rng_nav: np.random.Generator


@dataclass
class ReferenceRun:
    """One reference as :func:`simulate` casts it: its scanner, fixed pose (local frame), random stream."""

    name: str
    model: ScannerModel
    T_local: np.ndarray
    rng: np.random.Generator


@dataclass
class World:
    """Everything drawn from the seed before casting: config, timeline, world frame, scene, scanner models;
    with several references or targets, all of them in ``references`` / ``targets`` (the first ones are the
    fields above: ``timeline`` is the first target's, whose ``t_ref`` covers every target)."""

    cfg: ScenarioConfig
    timeline: Timeline
    T_world_local: np.ndarray
    scenario: Scenario
    reference_model: ScannerModel
    target_model: ScannerModel
    rngs: dict[str, np.random.Generator]
    references: list[ReferenceRun] = field(default_factory=list)
    targets: list[TargetRun] = field(default_factory=list)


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
    w = World(cfg, tl, T_world_local, scn, ref_model, tgt_model, rngs)
    mobile = scn.target_is_mobile
    w.references = [ReferenceRun(REFERENCE, ref_model, scn.T_local_reference, rngs["reference"])]
    w.targets = [TargetRun(scn.target_name, tgt_model, scn.T_local_target if mobile else scn.T_local_target_fixed, tl,
                           scn.rig, scn.rig_speed, scn.target_kind, mobile,
                           mobile if scn.has_nav is None else scn.has_nav, rngs["target"], rngs["nav"])]
    # the other references and targets: random streams of their own, which the single-target scenarios never draw
    for k, (name, T) in enumerate(scn.extra_references, 1):
        r_cast, r_phase = (np.random.default_rng(s) for s in np.random.SeedSequence(seed, spawn_key=(8, k)).spawn(2))
        w.references.append(ReferenceRun(name, make_scanner(cfg.reference, r_phase), T, r_cast))
    for k, spec in enumerate(scn.extra_targets, 1):
        r_clock, r_cast, r_nav, r_phase = (np.random.default_rng(s) for s in
                                           np.random.SeedSequence(seed, spawn_key=(9, k)).spawn(4))
        w.targets.append(TargetRun(spec.name, make_scanner(cfg.target, r_phase), spec.target_pose,
                                   _target_timeline(cfg, r_clock, frames, tl.t_begin), spec.rig, spec.speed, spec.kind,
                                   True, spec.has_nav, r_cast, r_nav))
    if len(w.targets) > 1:  # the references cover every target
        tl.t_ref = _reference_times(cfg, tl.t_begin, max(t.timeline.t_last for t in w.targets))
        for t in w.targets:
            t.timeline.t_ref = tl.t_ref
    return w


def _check_attacks(attacks, frames: int) -> list[AttackSpec]:
    """Kinds, keys, values and frame ranges, checked before anything is simulated (the rest is checked
    against the written dataset by :func:`apply_attacks` before it changes a file)."""
    return check_attacks(attacks, frames)


def simulate(scenario: str, out: str | Path, frames: int = 300, seed: int = 0, attacks=(), preview: bool = False,
             overwrite: bool = False, config: ScenarioConfig | None = None, progress: bool = True) -> Path:
    """Simulate ``frames`` target sweeps of ``scenario`` into the dataset folder ``out``; returns its path.

    ``config`` defaults to :func:`default_config` of the scenario (the scenario name argument wins over
    ``config.scenario``). The reference covers the target's span plus ``reference_margin_s`` each side
    (with several targets, the union of their spans). ``frames`` sweeps of every target are drawn.
    """
    from tqdm import tqdm

    if scenario not in SCENARIOS:
        raise ConfigError(f"unknown scenario {scenario!r} (known: {', '.join(SCENARIOS)})")
    if int(frames) < 1:
        raise ConfigError(f"frames must be >= 1, got {frames}")
    specs = _check_attacks(attacks, int(frames))
    w = build_world(scenario, int(frames), int(seed), config)
    cfg, tl, T_world_local, scn = w.cfg, w.timeline, w.T_world_local, w.scenario
    several = len(w.targets) > 1
    if specs and several:
        raise ConfigError(f"attacks need a single-target scenario: {scenario} has {len(w.targets)} targets "
                          f"({', '.join(t.name for t in w.targets)}), and an attack edits the first one's truth only")

    def world_pose(run: TargetRun) -> Callable[[np.ndarray], np.ndarray]:
        """T_world_sensor(t) of a target (t on the reference clock)."""
        if run is w.targets[0]:
            return lambda t: T_world_local @ scn.T_local_target(np.asarray(t) - tl.t_begin)
        return lambda t: T_world_local @ run.pose(np.atleast_1d(np.asarray(t, dtype=np.float64) - tl.t_begin))

    T_world_target = world_pose(w.targets[0])
    T_world_ref = T_world_local @ scn.T_local_reference
    out = Path(out)
    meta = {"simulation": cfg.to_dict(),
            "simulation_run": {"scenario": scenario, "seed": int(seed), "frames": int(frames),
                               "attacks": [s.to_dict() for s in specs], "stamp_meaning": "start of sweep (first ray)"}}
    writer = DatasetWriter(out, name=f"sim-{scenario}-s{seed}", crs=cfg.crs, meta=meta, command="simulate",
                           frame_format=cfg.frame_format, overwrite=overwrite)
    for ref in w.references:
        writer.add_scanner(ScannerInfo(ref.name, "reference", MODEL_NAMES[cfg.reference.model], ref.model.pattern,
                                       cfg.reference.rate_hz, T_world_local @ ref.T_local, "gnss"))
    T_world_tgt_initial = None if scn.T_local_target_initial is None else T_world_local @ scn.T_local_target_initial
    for k, run in enumerate(w.targets):
        sig = [cfg.ahrs.sigma_roll_pitch_deg] * 2 + [cfg.ahrs.sigma_yaw_deg]
        extra = {"ahrs_sigma_deg": sig} if run.has_nav else {}
        writer.add_scanner(ScannerInfo(run.name, "target", MODEL_NAMES[cfg.target.model], run.model.pattern,
                                       cfg.target.rate_hz, T_world_tgt_initial if k == 0 else None, "ntp",
                                       np.asarray(cfg.gnss.lever_arm) if run.has_nav else None, extra))

    refs = {r.name: r for r in w.references}
    tgts = {t.name: t for t in w.targets}
    events = [(t, r.name, j) for r in w.references for j, t in enumerate(tl.t_ref)]
    events += [(t, run.name, k) for run in w.targets for k, t in enumerate(run.timeline.t_tgt)]
    events.sort()
    first = w.targets[0]
    mid_t = float(tl.t_tgt[len(tl.t_tgt) // 2])
    j_prev = int(np.argmin(np.abs(tl.t_ref - mid_t)))
    keep_preview: dict[str, tuple[float, SweepResult]] = {}
    stats: dict[str, list[int]] = {n: [] for n in [*refs, *tgts]}
    bg = _Writer(writer)
    try:
        for t, name, i in tqdm(events, desc=f"simulate {scenario}", unit="sweep", disable=not progress):
            tau = float(t - tl.t_begin)
            if name in refs:
                ref = refs[name]
                res = cast_sweep(scn.static, scn.actors, ref.model, ref.rng, ref.T_local, tau, tau)
                stamp_ns = int(to_ns(t))
            else:
                run = tgts[name]
                res = cast_sweep(scn.static, scn.actors, run.model, run.rng, run.pose, tau, tau,
                                 run.rig.id if run.rig is not None else None)
                stamp_ns = int(run.timeline.stamp_tgt_ns[i])
            stats[name].append(len(res.points))
            frame = Frame(res.points, stamp_ns, name, t=res.t,
                          intensity=res.intensity if cfg.write_intensity else None, index=i)
            bg.submit(_write_frame, writer, name, frame, res)
            if preview and ((name == first.name and i == len(tl.t_tgt) // 2) or (name == REFERENCE and i == j_prev)):
                keep_preview[REFERENCE if name == REFERENCE else TARGET] = (float(t), res)
    finally:
        bg.close()

    for run in w.targets:  # navigation sensors of a mobile target
        if run.has_nav:
            t0, t1 = float(run.timeline.t_tgt[0]) - 0.5, float(run.timeline.t_tgt[-1]) + 0.5
            gnss, _ = simulate_gnss(cfg.gnss, run.rng_nav, world_pose(run), t0, t1)
            writer.write_gnss(run.name, gnss, latlon=cfg.gnss.latlon)
            writer.write_ahrs(run.name, simulate_ahrs(cfg.ahrs, run.rng_nav, world_pose(run),
                                                      run.timeline.clock.reading, t0, t1))

    # truth: the first target's in truth/, every target's in truth/<target>/ when there are several
    ref_rows = [(j, float(to_ns(t)) * 1e-9, float(t)) for j, t in enumerate(tl.t_ref)]
    tdir = writer.write_truth(_truth_rows(first.timeline, T_world_target), [])
    write_reference_frames(tdir, ref_rows)
    if several:
        for run in w.targets:
            rows = _truth_rows(run.timeline, world_pose(run))
            write_truth(tdir / run.name, rows, [])
            write_reference_frames(tdir / run.name, ref_rows)
            write_attack_frames(tdir / run.name, [[r["frame"], r["stamp"], "none", 0, 0, 0.0] for r in rows])
    _write_actors(tdir, scn, T_world_local, tl.t_begin, float(tl.t_ref[0]), float(tl.t_ref[-1]) + 0.1,
                  cfg.track_dt_s, w.targets if several else [])
    mobile = first.mobile
    scene_info = {
        "scenario": scenario, "seed": int(seed), "T_world_local": T_world_local.tolist(),
        "T_world_reference": T_world_ref.tolist(),
        "T_world_target": None if mobile else (T_world_local @ scn.T_local_target_fixed).tolist(),
        "t_begin": tl.t_begin, "clock": tl.clock.to_dict(), "n_dropped_target_frames": tl.n_dropped,
        "rig_id": -1 if scn.rig is None else scn.rig.id, "rig_kind": None if scn.rig is None else scn.rig.kind,
        "rig_speed": scn.rig_speed, "n_actors": len(scn.actors), "n_static_triangles": scn.static.n_triangles,
        "models": {**{r.name: cfg.reference.model for r in w.references}, **{t.name: cfg.target.model
                                                                             for t in w.targets}},
        "points_per_frame": {k: {"min": int(np.min(v)), "median": float(np.median(v)), "max": int(np.max(v))}
                             for k, v in stats.items() if v},
        "label_meaning": "truth/labels/<scanner>/<stamp_ns>.npz 'label': 0 static, >0 actor id (see actors.npz)",
    }
    if scn.several:
        scene_info["references"] = {r.name: (T_world_local @ r.T_local).tolist() for r in w.references}
        scene_info["targets"] = {
            t.name: {"kind": t.kind, "rig_id": -1 if t.rig is None else t.rig.id,
                     "rig_kind": None if t.rig is None else t.rig.kind, "speed": t.speed, "model": cfg.target.model,
                     "mobile": t.mobile, "nav": t.has_nav, "frames": len(t.timeline.t_tgt),
                     "n_dropped_target_frames": t.timeline.n_dropped, "clock": t.timeline.clock.to_dict()}
            for t in w.targets}
        scene_info["truth_layout"] = ("truth/frames.csv, reference_frames.csv: the first target's (and first "
                                      "reference's); truth/<target>/frames.csv, reference_frames.csv, attacks.json, "
                                      "attack_frames.csv: each target's; labels, actors.npz, scene.json shared")
    if scn.draws is not None:  # what a randomised (or city) builder drew
        scene_info[scn.name] = scn.draws
    write_scene(tdir, scene_info)
    writer.close()
    # attacks on the written clean dataset (also writes truth/attack_frames.csv when there are none)
    apply_attacks(out, specs, seed=int(seed), progress=progress)
    if preview:
        from lidar_fg.sim.preview import save_preview

        save_preview(out / "preview.png", scn, T_world_local, T_world_ref, T_world_target, keep_preview, tl.t_begin,
                     title=f"{scenario} seed {seed}")
    return out


def _truth_rows(tl: Timeline, T_world_target: Callable[[np.ndarray], np.ndarray]) -> list[dict]:
    """truth/frames.csv rows of one target: stamp, true time, offset, true pose at that time."""
    xyz, q = xyz_quat_from_T(T_world_target(tl.t_tgt))
    stamps = tl.stamp_tgt_ns * 1e-9
    return [{"frame": k, "stamp": float(stamps[k]), "t_true": float(tl.t_tgt[k]),
             "offset_true": float(tl.t_tgt[k] - stamps[k]), "x": xyz[k, 0], "y": xyz[k, 1], "z": xyz[k, 2],
             "qx": q[k, 0], "qy": q[k, 1], "qz": q[k, 2], "qw": q[k, 3], "attack": "none"}
            for k in range(len(tl.t_tgt))]


def _write_actors(truth_dir: Path, scn: Scenario, T_world_local: np.ndarray, t_begin: float, t0: float, t1: float,
                  dt: float, targets: list[TargetRun] | None = None) -> None:
    """Actor tracks on the reference clock: box centres (world), yaw (world, rad), sizes, kinds, visibility;
    with several ``targets``, their names and the ids of their rigs too (``target_names``, ``target_rig_ids``)."""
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
        **({"target_names": np.array([t.name for t in targets]),
            "target_rig_ids": np.array([-1 if t.rig is None else t.rig.id for t in targets], np.int32)}
           if targets else {}),
    )
