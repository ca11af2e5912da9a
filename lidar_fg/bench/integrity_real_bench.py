"""Integrity tests on the real PJLab road scenes (``../shared/data/real/pjlab/lidar2lidar_real_world``).

Each scene is one instant seen by three LiDARs on one car: ``top`` (64 rings) is the trusted reference
(``T_world_sensor`` = identity), ``left`` and ``right`` are fixed targets with a known pose (their extrinsic,
refined here). Per scene and target, a 1-frame dataset (reference + target, one frame each) is written, and
attacked copies of it (one attack each: a ``tree`` or a ``fake_object`` pedestrian, :mod:`lidar_fg.sim.attacks`).

Every dataset goes through the ordinary pipeline: ``synchronise`` (offline fg; with one frame the clock has
nothing to match, the pose comes from the stage-d registration of the target frame against the top frame's
base map) and ``detect``. One frame cannot calibrate the nulls, so ``detect`` gets them from outside:
leave-one-scene-out, :func:`lidar_fg.integrity.detect.calibrate` on the *other* scenes' clean frames
(4 frames: 2 scenes x 2 targets), ``detect(..., calibration=...)`` on every case of the held-out scene.
The tests that can run on one frame: ``global_chi2``, ``free_space``, ``missing_return`` (time tests and
duplicates need a sequence and are left out of the family, so they do not dilute the Bonferroni level).

    cases, extr = build_cases(pjlab_root(), Path("/tmp/cases"))
    results, cals = run_loso(cases)
    table = summarise(results)

Benchmark ``integrity.pjlab``; docs/integrity_real.md has the method and the measured table.
"""

from __future__ import annotations

import json
import os
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
from scipy.spatial import cKDTree

from lidar_fg.bench.registry import BenchContext, benchmark, code_state
from lidar_fg.geometry import T_from_rpy, invert, make_T, rotation_angle_deg, rpy_from_T
from lidar_fg.io.dataset import DatasetWriter, load_dataset, read_truth
from lidar_fg.io.frames import read_frame
from lidar_fg.pipeline.preprocess import level_rotation
from lidar_fg.registration import RegistrationConfig, prepare, register
from lidar_fg.types import Frame, ScannerInfo

SCENES_SUBDIR = "lidar2lidar_real_world"
TARGETS = ("left", "right")
SINGLE_FRAME_TESTS = ("global_chi2", "free_space", "missing_return")


def pjlab_root() -> Path | None:
    """``../shared/data/real/pjlab`` next to the project root (or ``$LIDAR_FG_PJLAB``); None when absent."""
    env = os.environ.get("LIDAR_FG_PJLAB")
    cands = [Path(env)] if env else []
    cands += [Path(__file__).resolve().parents[2].parent / "shared/data/real/pjlab", Path("../shared/data/real/pjlab")]
    for c in cands:
        if (c / SCENES_SUBDIR).is_dir():
            return c.resolve()
    return None


# ------------------------------------------------------------------------------------------------ scenes
@dataclass
class Scene:
    """One road scene: the three frames (sensor frames; per-point ``t`` from the shared clock, stamp = the
    frame's first point) and the rough extrinsics ``T_top_<target>`` of ``initial_extrinsic.txt``."""

    name: str
    frames: dict[str, Frame]
    rough: dict[str, np.ndarray]
    rough_rpy_t: dict[str, list[float]] = field(default_factory=dict)


def rough_extrinsic(roll: float, pitch: float, yaw: float, t) -> np.ndarray:
    """SensorsCalibration's reading of ``initial_extrinsic.txt`` (``TransformUtil::GetRotation`` =
    ``Rz(yaw) Ry(pitch) Rx(roll)``, degrees in the file): maps left/right points into the top frame."""
    return T_from_rpy(roll, pitch, yaw, t, degrees=True)


def _read_pcd(path: Path) -> Frame:
    f = read_frame(path, 0)
    ts = np.asarray(f.extra.pop("timestamp"), np.float64)  # absolute Unix seconds per point, one shared clock
    stamp_ns = int(round(float(ts.min()) * 1e9))
    return Frame(f.points, stamp_ns, path.stem.split("-")[0], t=ts - stamp_ns * 1e-9, intensity=f.intensity,
                 extra=f.extra, source=path)


def read_scene(folder: Path) -> Scene:
    folder = Path(folder)
    frames = {}
    for name in ("top", *TARGETS):
        (p,) = sorted(folder.glob(f"{name}-*.pcd"))
        frames[name] = _read_pcd(p)
    lines = (folder / "initial_extrinsic.txt").read_text().splitlines()
    vals = [[float(v) for v in ln.split(":", 1)[1].split()] for ln in lines if ln.startswith("(Roll")]
    rough = {n: rough_extrinsic(*vals[i][:3], vals[i][3:]) for i, n in ((1, "left"), (2, "right"))}
    return Scene(folder.name, frames, rough, {"left": vals[1], "right": vals[2]})


def list_scenes(root: Path) -> list[Path]:
    return sorted(p for p in (Path(root) / SCENES_SUBDIR).iterdir() if p.is_dir())


# ------------------------------------------------------------------------------------------------ extrinsic
def _plane(P: np.ndarray, rng: np.random.Generator, thr: float = 0.15, hypotheses: int = 400):
    """Largest plane (RANSAC, SVD refit): unit normal on the origin's side, offset d >= 0 (origin height)."""
    tri = P[rng.integers(0, len(P), (hypotheses, 3))]
    n = np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0])
    norm = np.linalg.norm(n, axis=1)
    ok = norm > 1e-9
    n, tri = n[ok] / norm[ok, None], tri[ok]
    d = -np.einsum("ij,ij->i", n, tri[:, 0])
    S = P[rng.choice(len(P), min(4000, len(P)), replace=False)]
    b = int(np.argmax((np.abs(S @ n.T + d) < thr).sum(axis=0)))
    inl = np.abs(P @ n[b] + d[b]) < thr
    c = P[inl].mean(axis=0)
    nv = np.linalg.svd(P[inl] - c, full_matrices=False)[2][2]
    dv = -float(nv @ c)
    if dv < 0:
        nv, dv = -nv, -dv
    return nv, dv


@dataclass
class Extrinsic:
    """``T_top_sensor``: rough (the file), ground-aligned (roll, pitch, z from the ground planes; yaw, x, y
    rough, as SensorsCalibration starts), refined (G-ICP against the top cloud)."""

    T_rough: np.ndarray
    T_ground: np.ndarray
    T: np.ndarray
    fitness: float
    inlier_rmse: float

    def summary(self) -> dict:
        def diff(A, B):
            E = invert(A) @ B
            return round(float(rotation_angle_deg(E[:3, :3])), 2), round(float(np.linalg.norm(E[:3, 3])), 3)

        r0, t0 = diff(self.T_rough, self.T)
        r1, t1 = diff(self.T_ground, self.T)
        return {
            "rough_rpy_deg": np.degrees(rpy_from_T(self.T_rough)).round(1).tolist(),
            "refined_rpy_deg": np.degrees(rpy_from_T(self.T)).round(2).tolist(),
            "refined_t_m": self.T[:3, 3].round(3).tolist(),
            "refinement_from_rough": f"{r0} deg, {t0} m",
            "refinement_from_ground_aligned": f"{r1} deg, {t1} m",
            "gicp_fitness_0.25m": round(self.fitness, 3),
            "gicp_inlier_rmse_m": round(self.inlier_rmse, 3),
        }


GICP_STAGES = ((2.0, 0.4), (1.0, 0.2), (0.5, 0.1), (0.25, 0.1))  # (max correspondence distance, voxel), m


def refine_extrinsic(top: np.ndarray, pts: np.ndarray, T_rough: np.ndarray, seed: int = 0) -> Extrinsic:
    """Ground-plane alignment (roll, pitch, z), then coarse-to-fine G-ICP against the top cloud from the rough
    yaw, x, y. G-ICP from the rough extrinsic itself does not converge on these scenes: its roll/pitch leave
    the target's ground tilted by 50-75 deg (SensorsCalibration also replaces them by the ground fit)."""
    rng = np.random.default_rng(seed)
    n_top, d_top = _plane(top[np.linalg.norm(top[:, :2], axis=1) < 25.0], rng)
    n_s, d_s = _plane(pts, rng)
    R_ms = level_rotation(n_top).T @ level_rotation(n_s)  # sensor ground normal -> top ground normal
    roll, pitch, _ = rpy_from_T(make_T(R_ms))
    yaw = float(rpy_from_T(T_rough)[2])
    x, y = T_rough[0, 3], T_rough[1, 3]
    z = (d_s - d_top - n_top[0] * x - n_top[1] * y) / n_top[2]  # both ground planes coincide
    T_ground = T = T_from_rpy(roll, pitch, yaw, [x, y, z])
    res, prepared = None, {}
    for mcd, vox in GICP_STAGES:
        cfg = RegistrationConfig(voxel_size=vox, max_correspondence_distance=mcd, max_iterations=50)
        if vox not in prepared:  # both clouds prepared once per voxel size
            prepared[vox] = (prepare(top, cfg), prepare(pts, cfg))
        res = register(*prepared[vox], T, cfg)
        T = res.T_target_source
    return Extrinsic(T_rough, T_ground, T, float(res.fitness), float(res.inlier_rmse))


def extrinsic_spread(extr: dict[str, Extrinsic]) -> dict:
    """Largest deviation of each target's refined extrinsic from its first scene's: the rig is the same car."""
    out = {}
    for tg in TARGETS:
        Ts = [e.T for k, e in sorted(extr.items()) if k.endswith("/" + tg)]
        if len(Ts) < 2:
            continue
        dev = [invert(Ts[0]) @ T for T in Ts[1:]]
        out[tg] = (f"{max(rotation_angle_deg(E[:3, :3]) for E in dev):.2f} deg, "
                   f"{max(np.linalg.norm(E[:3, 3]) for E in dev):.3f} m over {len(Ts)} scenes")
    return out


# ------------------------------------------------------------------------------------------------ datasets
def write_pair_dataset(root: Path, scene: Scene, target: str, T_world_target: np.ndarray) -> Path:
    """Dataset folder: the top frame as the trusted reference (identity pose) and one target frame (a fixed
    target with the known pose ``T_world_target``), one frame each, NPZ."""
    with DatasetWriter(root, name=f"{scene.name}_{target}", overwrite=True) as w:
        w.add_scanner(ScannerInfo("top", "reference", model="64-ring spinning (PJLab top)", rate_hz=10.0,
                                  T_world_sensor=np.eye(4), clock="gnss"))
        w.add_scanner(ScannerInfo(target, "target", model=f"short-range spinning (PJLab {target})", rate_hz=10.0,
                                  T_world_sensor=T_world_target, clock="ntp"))
        w.write_frame("top", scene.frames["top"])
        w.write_frame(target, scene.frames[target])
    return Path(root)


# ------------------------------------------------------------------------------------------------ positions
def top_visibility(top: np.ndarray, Q: np.ndarray, cone_deg: float = 0.6, margin_m: float = 0.5) -> np.ndarray:
    """Per point of ``Q`` (top frame): the fraction of the top's rays within ``cone_deg`` of its direction
    that returned at least ``margin_m`` beyond it; NaN where no ray passes (outside the top's view)."""
    r_top = np.linalg.norm(top, axis=1)
    tree = cKDTree(top / np.maximum(r_top, 1e-9)[:, None])
    rq = np.linalg.norm(Q, axis=1)
    out = np.full(len(Q), np.nan)
    chord = 2 * np.sin(np.radians(cone_deg) / 2)
    for i, nb in enumerate(tree.query_ball_point(Q / np.maximum(rq, 1e-9)[:, None], chord)):
        if nb:
            out[i] = float(np.mean(r_top[nb] > rq[i] + margin_m))
    return out


def ground_below(points_top: np.ndarray, x: float, y: float, radius: float = 2.0) -> float:
    """The top's ground at (x, y): 10th percentile of its points' z within ``radius`` (NaN: fewer than 3)."""
    near = np.hypot(points_top[:, 0] - x, points_top[:, 1] - y) <= radius
    return float(np.percentile(points_top[near, 2], 10)) if near.sum() >= 3 else float("nan")


def column_visibility(top: np.ndarray, x: float, y: float, z_ground: float, height: float, radius: float) -> float:
    """How much of an object's cylinder (``radius``; 0.5 m .. ``height`` above the ground) the top sees
    through: the mean of :func:`top_visibility` over its sample points, 0 for samples no top ray reaches."""
    zs = np.arange(0.5, height + 1e-9, 0.5)
    a = np.radians(np.arange(0, 360, 45))
    ring = np.column_stack([np.cos(a), np.sin(a)]) * radius
    Q = np.array([[x + dx, y + dy, z_ground + z] for z in zs for dx, dy in [(0.0, 0.0), *ring]])
    v = top_visibility(top, Q)
    return float(np.nansum(v) / len(v))


def _heading(T: np.ndarray) -> float:
    return float(np.arctan2(T[1, 0], T[0, 0]))


def position_xy(T_top_target: np.ndarray, distance: float, bearing_deg: float) -> tuple[float, float]:
    """World (top-frame) xy at ``distance``/``bearing`` from the target, as the attack injectors place it."""
    h = _heading(T_top_target) + np.radians(bearing_deg)
    return float(T_top_target[0, 3] + distance * np.cos(h)), float(T_top_target[1, 3] + distance * np.sin(h))


def candidate_positions(top: np.ndarray, T_top_target: np.ndarray, distances, bearings, height: float,
                        radius: float) -> list[dict]:
    """Positions at ``distance``/``bearing`` (deg from the target's projected +x) where the top sees the
    ground, scored by :func:`column_visibility`; best first."""
    out = []
    for d in distances:
        for b in bearings:
            x, y = position_xy(T_top_target, d, b)
            zg = ground_below(top, x, y)
            if np.isfinite(zg):
                v = column_visibility(top, x, y, zg, height, radius)
                out.append({"distance": float(d), "bearing": float(b), "visibility": round(v, 3), "ground_z": zg})
    return sorted(out, key=lambda c: (-c["visibility"], c["distance"], c["bearing"]))


# ------------------------------------------------------------------------------------------------ cases
# per target: one attack position per distance band: the farthest distance with a position the top sees through
# (visibility >= min_visibility; the best one at that distance), >= 60 deg in bearing from the other band's
TREE = {"points": 4096, "height": 5.0, "bands": ((8.0, 10.0, 12.0), (16.0, 20.0, 25.0)), "radius": 1.3,
        "min_visibility": 0.5, "min_injected": 1}
PEDESTRIAN = {"points": 60, "height": 1.7, "bands": ((4.0, 5.0, 6.0), (7.0, 8.0, 10.0, 12.0, 15.0, 20.0)),
              "radius": 0.3, "min_visibility": 0.4, "min_injected": 20}
BEARINGS = tuple(range(0, 360, 30))
MAX_GROUND_ERROR_M = 0.5  # the injector's ground (from the target's own points) vs the top's ground


@dataclass
class Case:
    scene: str
    target: str
    kind: str  # "none" | "tree" | "fake_object"
    path: Path
    spec: dict | None = None
    visibility: float = float("nan")
    n_injected: int = 0
    ground_error_m: float = float("nan")

    @property
    def name(self) -> str:
        if self.spec is None:
            return f"{self.scene}/{self.target}/clean"
        return f"{self.scene}/{self.target}/{self.kind}@{self.spec['distance']:g}m,{self.spec['bearing']:g}deg"


def injected_ground_error(path: Path, top: np.ndarray, T_top_target: np.ndarray) -> tuple[int, float]:
    """(points injected, injector's ground height minus the top's ground there) of a 1-attack dataset."""
    truth = read_truth(Path(path) / "truth")
    a = truth.attacks[-1]
    if a["kind"] == "tree":
        x, y, z = a["x"], a["y"], a["z"]
    else:  # level frame: gravity-aligned at the sensor, so world z = sensor z + level z
        x, y = position_xy(T_top_target, a["distance"], a["bearing"])
        z = T_top_target[2, 3] + a["ground_z_level"][0]
    return int(truth.attack_frames()["n_injected"][0]), float(z - ground_below(top, x, y))


def build_cases(root: Path, work: Path, n_bands: int = 2, seed: int = 0, scenes: list[Path] | None = None,
                targets: tuple[str, ...] = TARGETS, kinds: tuple[str, ...] = ("tree", "fake_object"),
                ) -> tuple[list[Case], dict[str, Extrinsic], list[dict]]:
    """Per scene and target: the clean 1-frame dataset and attacked copies (one attack each, frame 0).
    Returns the cases, the extrinsics and the positions tried and rejected (with the reason)."""
    from lidar_fg.sim.attacks import attack_dataset

    cases, extr, rejected = [], {}, []
    for i_scene, sd in enumerate(scenes or list_scenes(root)):
        sc = read_scene(sd)
        top = sc.frames["top"].points
        for i_tg, tg in enumerate(targets):
            ex = extr[f"{sc.name}/{tg}"] = refine_extrinsic(top, sc.frames[tg].points, sc.rough[tg], seed)
            clean = write_pair_dataset(Path(work) / sc.name / tg / "clean", sc, tg, ex.T)
            cases.append(Case(sc.name, tg, "none", clean))
            for kind in kinds:
                P = TREE if kind == "tree" else PEDESTRIAN
                chosen: list[dict] = []
                for i_band, band in enumerate(P["bands"][:n_bands]):
                    # the attack's random stream: fixed per (scene, target, kind, band), whatever else is built
                    stream = seed + 1000 * i_scene + 100 * i_tg + 10 * (kind == "fake_object") + i_band
                    cands = candidate_positions(top, ex.T, band, BEARINGS, P["height"], P["radius"])
                    for c in sorted(cands, key=lambda c: -c["distance"]):  # stable: best visibility first per distance
                        if c["visibility"] < P["min_visibility"]:
                            continue
                        if any(abs((c["bearing"] - o["bearing"] + 180) % 360 - 180) < 60 for o in chosen):
                            continue
                        spec = {"kind": kind, "start": 0, "end": 1, "points": P["points"],
                                "distance": c["distance"], "bearing": c["bearing"]}
                        spec.update({"height": P["height"]} if kind == "tree" else {"object": "pedestrian"})
                        dst = Path(work) / sc.name / tg / f"{kind}_{len(chosen)}"
                        attack_dataset(clean, dst, [spec], seed=stream, overwrite=True)
                        n_inj, gerr = injected_ground_error(dst, top, ex.T)
                        why = None
                        if n_inj < P["min_injected"]:
                            why = f"fewer than {P['min_injected']} points injected ({n_inj}): too few target rays hit"
                        elif abs(gerr) > MAX_GROUND_ERROR_M:
                            why = f"injector's ground {gerr:+.2f} m off the top's ground"
                        if why:
                            rejected.append({"scene": sc.name, "target": tg, **spec, "visibility": c["visibility"],
                                             "reason": why})
                            continue
                        chosen.append(c)
                        cases.append(Case(sc.name, tg, kind, dst, spec, c["visibility"], n_inj, round(gerr, 3)))
                        break
    return cases, extr, rejected


# ------------------------------------------------------------------------------------------------ running
def detect_config(cheap_reference: bool = False):
    """``DetectConfig`` with the single-frame test family. ``cheap_reference``: no ground planes / gap filling
    in the reference model (3 s of the 4 s it takes; the evidence does not use them; tests only)."""
    from lidar_fg.integrity.config import DetectConfig

    cfg = DetectConfig()
    cfg.integrity.tests = SINGLE_FRAME_TESTS
    if cheap_reference:
        cfg.sync.pipeline.clean.max_planes = 0
    return cfg


def sync_case(case: Case, cfg):
    from lidar_fg.sync import synchronise

    ds = load_dataset(case.path)
    return ds, synchronise(ds, mode=cfg.mode, method="fg", cfg=cfg.sync)


def analyse(case: Case, ds, run) -> dict:
    """One case: verdict, tests, and each local test against the injected points (``truth/attack_labels``)."""
    ev = run.evidence[0]
    ran = [t for t in run.tests[0] if t.ran]
    pose = run.sync.sequence.poses[0]
    frame = ds.target[0]
    truth = ds.truth()
    inj_raw = (truth.attack_labels(ds.target.name, frame.stamp_ns, n_points=len(frame))["injected"]
               if truth is not None else np.zeros(len(frame), bool))
    inj = inj_raw[pose.index]  # per evidence point: the target frame after preprocessing
    origin = run.sync.origin_world
    local = []
    for name, clusters in (("free_space", ev.clusters), ("missing_return", ev.objects)):
        for c in clusters:
            hit = [s for s in run.suspects if s["test"] == name and s["k"] == c.k and s["n"] == c.n
                   and s["n_points"] == c.n_points and np.allclose(s["centroid"], c.centroid + origin)]
            local.append({"test": name, "k": int(c.k), "n": int(c.n), "n_points": int(c.n_points),
                          "injected_fraction": round(float(inj[c.index].mean()), 3) if name == "free_space" else 0.0,
                          "rejected": bool(hit), "p_adj": hit[0]["p_value"] if hit else None})
    E = invert(ds.target.info.T_world_sensor) @ run.sync.estimates[0].T_map_sensor
    attack_local = [c for c in local if c["injected_fraction"] >= 0.5]
    genuine_local = [c for c in local if c["injected_fraction"] == 0.0]
    return {
        "case": case.name,
        "scene": case.scene,
        "target": case.target,
        "kind": case.kind,
        "verdict": run.rows[0].verdict,
        "rejected_by": [t.test for t in ran if t.rejected],
        "level": min((t.alpha for t in ran), default=float("nan")),
        "p": {t.test: float(t.p_value) for t in ran},
        "n_injected": case.n_injected,
        "n_injected_evidence": int(inj.sum()),
        "visibility": case.visibility,
        "ground_error_m": case.ground_error_m,
        "n_local": len(local),
        "n_local_rejected": sum(c["rejected"] for c in local),
        "n_attack_local": len(attack_local),
        "attack_local_rejected": any(c["rejected"] for c in attack_local),
        "n_genuine_local": len(genuine_local),
        "n_genuine_local_rejected": sum(c["rejected"] for c in genuine_local),
        "pose_shift_m": round(float(np.linalg.norm(E[:3, 3])), 4),
        "pose_shift_deg": round(float(rotation_angle_deg(E[:3, :3])), 3),
        "evidence": {"points": ev.n_points, "static": ev.n_static, "supported": ev.n_supported,
                     "verifiable": ev.n_verifiable, "contradicted": ev.n_contradicted},
        "local": local,
    }


def run_loso(cases: list[Case], cfg=None, ctx: BenchContext | None = None, echo=None) -> tuple[list[dict], dict]:
    """Leave-one-scene-out: the nulls for scene ``s`` are fitted (``calibrate``) on the clean frames of the
    other scenes only; every case of ``s``, clean and attacked, is then decided by ``detect(...,
    calibration=...)``. Returns one :func:`analyse` dict per case and the calibration of each fold."""
    from lidar_fg.integrity.detect import calibrate, detect, gather_evidence
    from lidar_fg.timing import Timings

    cfg = cfg or detect_config()
    icfg = cfg.integrity
    tm = ctx if ctx is not None else Timings()
    clean = {}
    for c in cases:
        if c.kind == "none":
            with tm.timer("sync"):
                ds, sync = sync_case(c, cfg)
            clean[c.name] = (c, ds, sync, gather_evidence(sync, icfg)[0])
    results, cals = [], {}
    for scene in sorted({c.scene for c in cases}):
        ev = [e for (c, _, _, e) in clean.values() if c.scene != scene]
        cal = calibrate(ev, None, icfg)
        cals[scene] = {**cal.to_dict(), "fitted_on": [n for n, v in clean.items() if v[0].scene != scene],
                       "free_space_threshold_k_at_alpha": cal.free_null.threshold(icfg.alpha)}
        for c in cases:
            if c.scene != scene:
                continue
            if c.kind == "none":
                ds, sync = clean[c.name][1], clean[c.name][2]
            else:
                with tm.timer("sync"):
                    ds, sync = sync_case(c, cfg)
            with tm.timer("detect"):
                run = detect(ds, cfg, sync_run=sync, calibration=cal)
            results.append(analyse(c, ds, run))
            if echo:
                r = results[-1]
                echo(f"  {c.name}: {r['verdict']} {r['rejected_by']} local {r['n_local_rejected']}/{r['n_local']}")
    return results, cals


# ------------------------------------------------------------------------------------------------ table
def _rate(k: int, n: int) -> str:
    from lidar_fg.integrity.report import rate_with_ci

    return str(rate_with_ci(k, n))


def _median_frac(rs: list[dict], keys: tuple[str, ...]) -> float:
    if not rs:
        return float("nan")
    return round(float(np.median([sum(r["evidence"][k] for k in keys) / r["evidence"]["points"] for r in rs])), 4)


def summarise(results: list[dict]) -> dict:
    """False alarms on the clean frames (frame and cluster level) and detections per attack kind, as k/n with
    Wilson 95 % intervals."""
    clean = [r for r in results if r["kind"] == "none"]
    out = {
        "false_alarms": {
            "frames_spoofed": _rate(sum(r["verdict"] == "spoofed" for r in clean), len(clean)),
            "frames_unverifiable": f"{sum(r['verdict'] == 'unverifiable' for r in clean)}/{len(clean)}",
            "local_tests_on_clean_frames": f"{sum(r['n_local_rejected'] for r in clean)} rejected of "
                                           f"{sum(r['n_local'] for r in clean)} run",
            "genuine_local_tests_on_attacked_frames":
                f"{sum(r['n_genuine_local_rejected'] for r in results if r['kind'] != 'none')} rejected of "
                f"{sum(r['n_genuine_local'] for r in results if r['kind'] != 'none')} run",
            "global_chi2_on_clean_frames": f"{sum('global_chi2' in r['rejected_by'] for r in clean)}/{len(clean)}",
        },
        "clean_frames_evidence": {  # what the top can say about the clean target points
            "points_median": float(np.median([r["evidence"]["points"] for r in clean])) if clean else float("nan"),
            "explained_static_or_supported_median": _median_frac(clean, ("static", "supported")),
            "verifiable_unexplained_median": _median_frac(clean, ("verifiable",)),
            "unexplained_unverifiable_median": round(float(np.median(
                [1 - sum(r["evidence"][k] for k in ("static", "supported", "verifiable")) / r["evidence"]["points"]
                 for r in clean])), 4) if clean else float("nan"),
        },
        "detection": {},
    }
    for kind in sorted({r["kind"] for r in results} - {"none"}):
        rs = [r for r in results if r["kind"] == kind]
        n = len(rs)
        out["detection"][kind] = {
            "frames_spoofed": _rate(sum(r["verdict"] == "spoofed" for r in rs), n),
            "injected_cluster_rejected": _rate(sum(r["attack_local_rejected"] for r in rs), n),
            "by_global_chi2": f"{sum('global_chi2' in r['rejected_by'] for r in rs)}/{n}",
            "by_free_space": f"{sum('free_space' in r['rejected_by'] for r in rs)}/{n}",
            "injected_points_median": float(np.median([r["n_injected"] for r in rs])),
        }
    return out


def rejected_summary(rejected: list[dict]) -> dict:
    """Positions tried and not used, per kind: counts by reason, and every ground mismatch (injector bug)."""
    out: dict = {}
    for kind in sorted({r["kind"] for r in rejected}):
        rs = [r for r in rejected if r["kind"] == kind]
        few = [r for r in rs if r["reason"].startswith("fewer")]
        out[kind] = {"too_few_points_injected": f"{len(few)} (at {sorted({r['distance'] for r in few})} m)"}
        for r in rs:
            if not r["reason"].startswith("fewer"):
                out[kind][f"{r['scene']}/{r['target']}@{r['distance']:g}m,{r['bearing']:g}deg"] = r["reason"]
    return out


def case_line(r: dict) -> str:
    loc = "; ".join(f"{c['test']} k={c['k']}/{c['n']} ({c['n_points']} pts, {100 * c['injected_fraction']:.0f}% "
                    f"injected){' REJECTED' if c['rejected'] else ''}" for c in r["local"]) or "no local test"
    p = ", ".join(f"{k} p={v:.2g}" for k, v in r["p"].items())
    extra = "" if r["kind"] == "none" else (f"; {r['n_injected']} injected, visibility {r['visibility']:.2f}, "
                                            f"ground error {r['ground_error_m']:+.2f} m")
    return (f"{r['verdict']} (level {r['level']:.3g}; {p}); {loc}; pose shift {100 * r['pose_shift_m']:.1f} cm"
            f"{extra}")


@benchmark("integrity.pjlab", "integrity on the real PJLab road scenes: top = reference, left/right = fixed "
                              "targets, tree / fake pedestrian injected, leave-one-scene-out nulls, alpha 0.01")
def _pjlab(ctx: BenchContext) -> dict:
    root = pjlab_root()
    if root is None:
        msg = "skipped: ../shared/data/real/pjlab is absent (real recordings are not part of the package)"
        print(f"[bench] integrity.pjlab {msg}")
        return {"skipped": msg}
    import lidar_fg.integrity.detect  # noqa: F401  (imported now, so the code state recorded is the one that runs)

    code = code_state()
    with ctx.timer("build_cases"):
        cases, extr, rejected = build_cases(root, ctx.tmp / "cases", n_bands=1 if ctx.quick else 2)
    cfg = detect_config()
    results, cals = run_loso(cases, cfg, ctx, echo=print)
    return {
        "data": str(root / SCENES_SUBDIR),
        "code": code,
        "setup": {
            "reference": "top (64 rings), T_world_sensor = identity",
            "targets": "left, right: fixed, T_world_sensor = refined extrinsic",
            "datasets": "1 frame each (reference + target); one attack per attacked copy",
            "tests": list(SINGLE_FRAME_TESTS),
            "alpha": cfg.integrity.alpha,
            "calibration": "leave-one-scene-out: calibrate() on the other 2 scenes' clean frames (4 frames)",
            "tree": {k: v for k, v in TREE.items()},
            "fake_object": {**PEDESTRIAN, "object": "pedestrian"},
            "positions": "per target and distance band: the farthest distance with a top see-through score >= "
                         "min_visibility (best score there), >= 60 deg apart in bearing; the injection must give "
                         "min_injected points and a ground within 0.5 m of the top's",
        },
        **summarise(results),
        "n_cases": {k: sum(r["kind"] == k for r in results) for k in ("none", "tree", "fake_object")},
        "positions_rejected": rejected_summary(rejected),
        "extrinsics": {k: e.summary() for k, e in extr.items()},
        "extrinsic_spread_across_scenes": extrinsic_spread(extr),
        "calibration": {s: json.loads(json.dumps(c, default=float)) for s, c in cals.items()},
        "cases": {r["case"]: case_line(r) for r in results},
        "config": {"results": results, "positions_rejected": rejected},
    }
