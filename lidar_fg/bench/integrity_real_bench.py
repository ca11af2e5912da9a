"""Integrity tests on real multi-LiDAR recordings (``../shared/data/real/pjlab``), two scene families.

* ``real_world`` (``lidar2lidar_real_world/<scene>``): 3 road scenes, each one instant seen by three LiDARs
  on one car: ``top`` (64 rings) is the trusted reference, ``left`` and ``right`` are fixed targets.
* ``hesai`` (``lidar2lidar_hesai_scene1``): one scene seen by a Pandar64 (``p64``, the reference) and four
  PandarQT (``qt_201..204``, fixed targets) on one rig. Its files carry no time (the per-point ``timestamp``
  is all zeros): every frame gets the same nominal stamp ``NO_TIME_STAMP_NS`` and no per-point time.

The reference has ``T_world_sensor`` = identity, every target its extrinsic (refined here: ground planes,
a yaw scan, G-ICP). Per scene and target, a 1-frame dataset (reference + target, one frame each) is written,
and attacked copies of it (one attack each: a ``tree`` or a ``fake_object`` pedestrian,
:mod:`lidar_fg.sim.attacks`).

Every dataset goes through the ordinary pipeline: ``synchronise`` (offline fg; with one frame the clock has
nothing to match, the pose comes from the stage-d registration of the target frame against the reference
frame's base map) and ``detect``. One frame cannot calibrate the nulls, so ``detect`` gets them from outside
(:func:`lidar_fg.integrity.detect.calibrate` on clean frames of *other* folds, ``detect(...,
calibration=...)`` on every case of the fold), under two schemes (:func:`calibration_folds`):

* ``pooled``: leave-one-scene-out over all scenes of both families (the hesai scene is a 4th scene);
* ``per_family``: leave-one-scene-out within ``real_world``; leave-one-target-out within the single hesai
  scene (its nulls from the other three QT frames only).

The tests that can run on one frame: ``global_chi2``, ``free_space``, ``missing_return`` (time tests and
duplicates need a sequence and are left out of the family, so they do not dilute the Bonferroni level).

    cases, extr, rejected = build_cases(pjlab_root(), Path("/tmp/cases"))
    results, cals = run_folds(cases, schemes=("pooled", "per_family"))
    table = summarise_families(results[PRIMARY_SCHEME])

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
from lidar_fg.pipeline.preprocess import level_rotation, voxel_downsample
from lidar_fg.registration import RegistrationConfig, prepare, register
from lidar_fg.types import Frame, ScannerInfo

SCENES_SUBDIR = "lidar2lidar_real_world"
HESAI_SUBDIR = "lidar2lidar_hesai_scene1"
TARGETS = ("left", "right")  # real_world targets
SINGLE_FRAME_TESTS = ("global_chi2", "free_space", "missing_return")
NO_TIME_STAMP_NS = 0  # stamp of every frame of a recording without time (hesai): one shared instant
MODELS = {"top": "64-ring spinning (PJLab top)", "left": "short-range spinning (PJLab left)",
          "right": "short-range spinning (PJLab right)", "p64": "Hesai Pandar64", "qt": "Hesai PandarQT"}
# random streams of the attacks: fixed per (scene, target, kind, band), whatever else is built
FAMILY_STREAM = {"real_world": 0, "hesai": 3000}


def pjlab_root() -> Path | None:
    """``../shared/data/real/pjlab`` next to the project root (or ``$LIDAR_FG_PJLAB``); None when absent."""
    env = os.environ.get("LIDAR_FG_PJLAB")
    cands = [Path(env)] if env else []
    cands += [Path(__file__).resolve().parents[2].parent / "shared/data/real/pjlab", Path("../shared/data/real/pjlab")]
    for c in cands:
        if (c / SCENES_SUBDIR).is_dir():
            return c.resolve()
    return None


def hesai_dir(root: Path | None) -> Path | None:
    """The hesai scene folder under ``root`` (None when absent)."""
    if root is None or not (Path(root) / HESAI_SUBDIR / "initial_extrinsic.txt").is_file():
        return None
    return Path(root) / HESAI_SUBDIR


# ------------------------------------------------------------------------------------------------ scenes
@dataclass
class Scene:
    """One instant seen by a rig: the frames (sensor frames; per-point ``t`` relative to the frame's stamp
    where the file has time) and the rough extrinsics ``T_<reference>_<target>`` of ``initial_extrinsic.txt``.
    ``family``: ``real_world`` or ``hesai``; ``time``: how the stamps were made."""

    name: str
    frames: dict[str, Frame]
    rough: dict[str, np.ndarray]
    rough_rpy_t: dict[str, list[float]] = field(default_factory=dict)
    family: str = "real_world"
    reference: str = "top"
    targets: tuple[str, ...] = TARGETS
    time: str = "per-point Unix seconds, one shared clock; stamp = the frame's first point"

    def model(self, sensor: str) -> str:
        return MODELS.get(sensor, MODELS.get(sensor.split("_")[0], "unknown"))


def rough_extrinsic(roll: float, pitch: float, yaw: float, t) -> np.ndarray:
    """SensorsCalibration's reading of ``initial_extrinsic.txt`` (``TransformUtil::GetRotation`` =
    ``Rz(yaw) Ry(pitch) Rx(roll)``, degrees in the file): maps target points into the reference frame."""
    return T_from_rpy(roll, pitch, yaw, t, degrees=True)


def _read_pcd(path: Path) -> Frame:
    """A frame with its stamp: per-point ``timestamp`` (absolute Unix seconds, one shared clock) -> stamp =
    the first point, ``t`` relative to it; an all-zero ``timestamp`` is no time -> stamp
    ``NO_TIME_STAMP_NS``, no ``t``."""
    f = read_frame(path, 0)
    ts = np.asarray(f.extra.pop("timestamp"), np.float64)
    name = path.stem.split("-")[0]
    if not np.any(ts):
        return Frame(f.points, NO_TIME_STAMP_NS, name, intensity=f.intensity, extra=f.extra, source=path)
    stamp_ns = int(round(float(ts.min()) * 1e9))
    return Frame(f.points, stamp_ns, name, t=ts - stamp_ns * 1e-9, intensity=f.intensity,
                 extra=f.extra, source=path)


def _by_device(text: str, key: str) -> dict[int, str]:
    """``device_id: N`` blocks of SensorsCalibration's text files: device -> the value after ``key``."""
    out, dev = {}, None
    for ln in text.splitlines():
        if ln.startswith("device_id:"):
            dev = int(ln.split(":", 1)[1])
        elif ln.startswith(key) and dev is not None:
            out[dev] = ln.split(":", 1)[1].strip()
    return out


def read_rig(folder: Path, family: str = "real_world") -> Scene:
    """A scene folder of SensorsCalibration's lidar2lidar format: ``lidar_cloud_path.txt`` (device ->
    file; device 0 is the reference) and ``initial_extrinsic.txt`` (device -> roll pitch yaw in degrees, x y z
    in metres, of the device in device 0's frame)."""
    folder = Path(folder)
    files = _by_device((folder / "lidar_cloud_path.txt").read_text(), "path")
    vals = {d: [float(v) for v in s.split()]
            for d, s in _by_device((folder / "initial_extrinsic.txt").read_text(), "(Roll").items()}
    frames = {d: _read_pcd(folder / Path(files[d]).name) for d in sorted(files)}
    names = {d: f.scanner for d, f in frames.items()}
    targets = tuple(names[d] for d in sorted(names) if d != 0)
    rough = {names[d]: rough_extrinsic(*vals[d][:3], vals[d][3:]) for d in sorted(names) if d != 0}
    time = ("none in the files (timestamp field all zeros): every frame stamped NO_TIME_STAMP_NS, no per-point t"
            if all(f.t is None for f in frames.values()) else Scene.time)
    name = folder.name.removeprefix("lidar2lidar_") if family != "real_world" else folder.name
    return Scene(name, {names[d]: frames[d] for d in sorted(frames)}, rough,
                 {names[d]: vals[d] for d in sorted(names) if d != 0}, family, names[0], targets, time)


def read_scene(folder: Path) -> Scene:
    """A ``real_world`` road scene (top, left, right)."""
    return read_rig(folder, "real_world")


def read_hesai_scene(folder: Path) -> Scene:
    """The hesai scene (p64, qt_201..qt_204)."""
    return read_rig(folder, "hesai")


def list_scenes(root: Path) -> list[Path]:
    """The ``real_world`` scene folders."""
    return sorted(p for p in (Path(root) / SCENES_SUBDIR).iterdir() if p.is_dir())


def scene_specs(root: Path, families: tuple[str, ...] = ("real_world", "hesai")) -> list[tuple[str, Path]]:
    """(family, folder) of every scene present: the real_world scenes, then the hesai scene."""
    out = [("real_world", p) for p in list_scenes(root)] if "real_world" in families else []
    h = hesai_dir(root)
    if "hesai" in families and h is not None:
        out.append(("hesai", h))
    return out


def load_scene(folder: Path, family: str | None = None) -> Scene:
    family = family or ("hesai" if Path(folder).name == HESAI_SUBDIR else "real_world")
    return read_rig(folder, family)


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
    """``T_reference_sensor``: rough (the file), ground-aligned (roll, pitch, z from the ground planes; yaw,
    x, y rough, as SensorsCalibration starts), yaw-scanned (:func:`yaw_scan`), refined (G-ICP against the
    reference cloud; ``sigma_*``: its formal 1-sigma, the largest rotation / translation axis)."""

    T_rough: np.ndarray
    T_ground: np.ndarray
    T: np.ndarray
    fitness: float
    inlier_rmse: float
    T_scan: np.ndarray | None = None
    scan: dict = field(default_factory=dict)
    sigma_deg: float = float("nan")
    sigma_m: float = float("nan")

    def summary(self) -> dict:
        def diff(A, B):
            E = invert(A) @ B
            return round(float(rotation_angle_deg(E[:3, :3])), 2), round(float(np.linalg.norm(E[:3, 3])), 3)

        r0, t0 = diff(self.T_rough, self.T)
        r1, t1 = diff(self.T_ground, self.T)
        out = {
            "rough_rpy_deg": np.degrees(rpy_from_T(self.T_rough)).round(1).tolist(),
            "rough_t_m": self.T_rough[:3, 3].round(3).tolist(),
            "refined_rpy_deg": np.degrees(rpy_from_T(self.T)).round(2).tolist(),
            "refined_t_m": self.T[:3, 3].round(3).tolist(),
            "refinement_from_rough": f"{r0} deg, {t0} m",
            "refinement_from_ground_aligned": f"{r1} deg, {t1} m",
        }
        if self.T_scan is not None:
            r2, t2 = diff(self.T_scan, self.T)
            out["yaw_scan"] = (f"{self.scan['offset_deg']:+.0f} deg from the rough yaw: inlier share "
                               f"{self.scan['score']:.3f} (at the rough yaw {self.scan['score_rough']:.3f}, best "
                               f">10 deg away {self.scan['runner_up']:.3f}; {self.scan['n_points']} points)")
            out["refinement_from_yaw_scan"] = f"{r2} deg, {t2} m"
        out |= {"gicp_fitness_0.25m": round(self.fitness, 3), "gicp_inlier_rmse_m": round(self.inlier_rmse, 3),
                "gicp_sigma": f"{self.sigma_deg:.3f} deg, {self.sigma_m:.4f} m"}
        return out


GICP_STAGES = ((2.0, 0.4), (1.0, 0.2), (0.5, 0.1), (0.25, 0.1))  # (max correspondence distance, voxel), m
MIN_RANGE_M = 1.0  # target points closer than this (the rig's own body, near-field noise) are not used
# yaw scan: 1-deg steps over the full circle; score = share of the target's points above the ground (>= 0.3 m,
# 3-30 m from it, 0.2 m voxels, at most 5000) with a reference point above the ground within 0.3 m
YAW_SCAN = {"step_deg": 1.0, "inlier_m": 0.3, "min_height_m": 0.3, "range_m": (3.0, 30.0), "voxel_m": 0.2,
            "max_points": 5000, "distinct_deg": 10.0}


def _ground_planes(top: np.ndarray, pts: np.ndarray, rng: np.random.Generator):
    n_top, d_top = _plane(top[np.linalg.norm(top[:, :2], axis=1) < 25.0], rng)
    n_s, d_s = _plane(pts, rng)
    return n_top, d_top, n_s, d_s


def yaw_scan(top: np.ndarray, n_top: np.ndarray, d_top: float, pts: np.ndarray, T_ground: np.ndarray,
             rng: np.random.Generator, p: dict = YAW_SCAN) -> tuple[np.ndarray, dict]:
    """Yaw about the vertical through the sensor, roll / pitch / translation of ``T_ground`` kept: the yaw
    (1-deg grid, full circle) that puts most of the target's non-ground points next to the reference's
    (SensorsCalibration searches yaw too, +-48 deg). Returns the transform and the scan's scores."""
    r = np.linalg.norm(pts, axis=1)
    Q = pts[(r >= p["range_m"][0]) & (r <= p["range_m"][1])]
    Q = Q[voxel_downsample(Q, p["voxel_m"])]
    W = Q @ T_ground[:3, :3].T + T_ground[:3, 3]
    Q = W[W @ n_top + d_top >= p["min_height_m"]] - T_ground[:3, 3]  # world offsets from the sensor
    if len(Q) > p["max_points"]:
        Q = Q[rng.choice(len(Q), p["max_points"], replace=False)]
    ref = top[(top @ n_top + d_top >= p["min_height_m"]) & (np.linalg.norm(top, axis=1) >= MIN_RANGE_M)]
    tree = cKDTree(ref)
    yaws = np.radians(np.arange(-180.0, 180.0, p["step_deg"]))
    score = np.zeros(len(yaws))
    for i, a in enumerate(yaws):
        c, s_ = np.cos(a), np.sin(a)
        Rz = np.array([[c, -s_, 0.0], [s_, c, 0.0], [0.0, 0.0, 1.0]])
        d, _ = tree.query(Q @ Rz.T + T_ground[:3, 3], distance_upper_bound=p["inlier_m"])
        score[i] = float(np.mean(np.isfinite(d))) if len(Q) else 0.0
    b = int(np.argmax(score))
    deg = np.degrees(yaws)
    far = np.abs((deg - deg[b] + 180) % 360 - 180) > p["distinct_deg"]
    info = {"offset_deg": float(deg[b]), "score": round(float(score[b]), 4),
            "score_rough": round(float(score[np.argmin(np.abs(deg))]), 4),
            "runner_up": round(float(score[far].max()), 4) if far.any() else float("nan"), "n_points": len(Q)}
    c, s_ = np.cos(yaws[b]), np.sin(yaws[b])
    Rz = np.array([[c, -s_, 0.0], [s_, c, 0.0], [0.0, 0.0, 1.0]])
    return make_T(Rz @ T_ground[:3, :3], T_ground[:3, 3]), info


def gicp_refine(top: np.ndarray, pts: np.ndarray, T: np.ndarray, prepared: dict | None = None):
    """Coarse-to-fine G-ICP of ``pts`` onto ``top`` from ``T`` (``GICP_STAGES``); (T, last result).
    ``prepared``: a cache of the prepared clouds per voxel size (both clouds prepared once per size)."""
    prepared = {} if prepared is None else prepared
    res = None
    for mcd, vox in GICP_STAGES:
        cfg = RegistrationConfig(voxel_size=vox, max_correspondence_distance=mcd, max_iterations=50)
        if vox not in prepared:
            prepared[vox] = (prepare(top, cfg), prepare(pts, cfg))
        res = register(*prepared[vox], T, cfg)
        T = res.T_target_source
    return T, res


def refine_extrinsic(top: np.ndarray, pts: np.ndarray, T_rough: np.ndarray, seed: int = 0,
                     scan: bool = True) -> Extrinsic:
    """Ground-plane alignment (roll, pitch, z), a yaw scan (``scan``), then coarse-to-fine G-ICP against the
    reference cloud ``top``. G-ICP from the rough extrinsic itself does not converge on the real_world scenes:
    its roll/pitch leave the target's ground tilted by 50-75 deg (SensorsCalibration also replaces them by the
    ground fit); on the hesai scene the file's roll/pitch are 0 for QTs tilted 35-69 deg and one rough yaw is
    44 deg off (G-ICP from the ground-aligned pose then slides 10.7 m away), hence the yaw scan."""
    rng = np.random.default_rng(seed)
    pts = pts[np.linalg.norm(pts, axis=1) >= MIN_RANGE_M]
    n_top, d_top, n_s, d_s = _ground_planes(top, pts, rng)
    R_ms = level_rotation(n_top).T @ level_rotation(n_s)  # sensor ground normal -> reference ground normal
    roll, pitch, _ = rpy_from_T(make_T(R_ms))
    yaw = float(rpy_from_T(T_rough)[2])
    x, y = T_rough[0, 3], T_rough[1, 3]
    z = (d_s - d_top - n_top[0] * x - n_top[1] * y) / n_top[2]  # both ground planes coincide
    T_ground = T_from_rpy(roll, pitch, yaw, [x, y, z])
    T_scan, info = yaw_scan(top, n_top, d_top, pts, T_ground, rng) if scan else (None, {})
    T, res = gicp_refine(top, pts, T_scan if scan else T_ground)
    sig = res.sigmas if res.ok else np.full(6, np.nan)
    return Extrinsic(T_rough, T_ground, T, float(res.fitness), float(res.inlier_rmse), T_scan, info,
                     float(np.degrees(np.max(sig[:3]))), float(np.max(sig[3:])))


def extrinsic_spread(extr: dict[str, Extrinsic], targets: tuple[str, ...] = TARGETS) -> dict:
    """Largest deviation of each target's refined extrinsic from its first scene's: the rig is the same car."""
    out = {}
    for tg in targets:
        Ts = [e.T for k, e in sorted(extr.items()) if k.endswith("/" + tg)]
        if len(Ts) < 2:
            continue
        dev = [invert(Ts[0]) @ T for T in Ts[1:]]
        out[tg] = (f"{max(rotation_angle_deg(E[:3, :3]) for E in dev):.2f} deg, "
                   f"{max(np.linalg.norm(E[:3, 3]) for E in dev):.3f} m over {len(Ts)} scenes")
    return out


def _dev(A: np.ndarray, B: np.ndarray) -> tuple[float, float]:
    E = invert(A) @ B
    return round(float(rotation_angle_deg(E[:3, :3])), 2), round(float(np.linalg.norm(E[:3, 3])), 3)


def extrinsic_checks(scene: Scene, extr: dict[str, Extrinsic], n_starts: int = 4, yaw_deg: float = 5.0,
                     xy_m: float = 0.3, seed: int = 0) -> dict:
    """Consistency of one scene's refined extrinsics where no second scene of the rig exists (hesai):

    * ``basin``: G-ICP (the same stages) from ``n_starts`` perturbed starts (yaw +-``yaw_deg``, x/y
      +-``xy_m`` around the yaw-scanned pose): largest deviation of the result from the refined extrinsic;
    * ``pairwise``: each pair of targets registered directly onto each other (G-ICP 1.0 / 0.5 / 0.25 m from
      the composed extrinsics ``T_ref_a^-1 T_ref_b``): the correction G-ICP makes (0 = a closed loop), with the
      pair's overlap (fitness at 0.25 m);
    * ``ground``: the target's ground plane (its own points) against the reference's, after refinement."""
    rng = np.random.default_rng(seed)
    top = scene.frames[scene.reference].points
    pts = {tg: scene.frames[tg].points[np.linalg.norm(scene.frames[tg].points, axis=1) >= MIN_RANGE_M]
           for tg in scene.targets}
    n_top, d_top = _plane(top[np.linalg.norm(top[:, :2], axis=1) < 25.0], np.random.default_rng(seed))
    out: dict = {"basin": {}, "pairwise": {}, "ground": {}}
    for tg in scene.targets:
        ex = extr[f"{scene.name}/{tg}"]
        T0 = ex.T_scan if ex.T_scan is not None else ex.T_ground
        prepared: dict = {}
        devs = []
        for _ in range(n_starts):
            dy = np.radians(rng.uniform(-yaw_deg, yaw_deg))
            Rz = np.array([[np.cos(dy), -np.sin(dy), 0], [np.sin(dy), np.cos(dy), 0], [0, 0, 1.0]])
            Ts = make_T(Rz @ T0[:3, :3], T0[:3, 3] + np.r_[rng.uniform(-xy_m, xy_m, 2), 0.0])
            devs.append(_dev(ex.T, gicp_refine(top, pts[tg], Ts, prepared)[0]))
        out["basin"][tg] = (f"{max(d[0] for d in devs):.2f} deg, {max(d[1] for d in devs):.3f} m "
                            f"(largest of {n_starts} starts)")
        n_s, d_s = _plane(pts[tg], np.random.default_rng(seed))
        n_w = ex.T[:3, :3] @ n_s
        h = d_s - n_w @ ex.T[:3, 3]  # the target's ground plane in the reference frame: n_w . p + h = 0
        out["ground"][tg] = (f"{np.degrees(np.arccos(min(1.0, abs(float(n_w @ n_top))))):.2f} deg, "
                             f"{abs(h - d_top):.3f} m from the reference's ground")
    names = list(scene.targets)
    for i, a in enumerate(names):
        for b in names[i + 1:]:
            T0 = invert(extr[f"{scene.name}/{a}"].T) @ extr[f"{scene.name}/{b}"].T
            T, res = T0, None
            for mcd, vox in GICP_STAGES[1:]:
                cfg = RegistrationConfig(voxel_size=vox, max_correspondence_distance=mcd, max_iterations=50)
                res = register(prepare(pts[a], cfg), prepare(pts[b], cfg), T, cfg)
                T = res.T_target_source
            r, t = _dev(T0, T)
            out["pairwise"][f"{a}-{b}"] = f"{r} deg, {t} m (overlap: fitness {res.fitness:.3f})"
    return out


# ------------------------------------------------------------------------------------------------ datasets
def write_pair_dataset(root: Path, scene: Scene, target: str, T_world_target: np.ndarray) -> Path:
    """Dataset folder: the reference frame as the trusted reference (identity pose) and one target frame (a
    fixed target with the known pose ``T_world_target``), one frame each, NPZ."""
    ref = scene.reference
    with DatasetWriter(root, name=f"{scene.name}_{target}", overwrite=True) as w:
        w.add_scanner(ScannerInfo(ref, "reference", model=scene.model(ref), rate_hz=10.0,
                                  T_world_sensor=np.eye(4), clock="gnss"))
        w.add_scanner(ScannerInfo(target, "target", model=scene.model(target), rate_hz=10.0,
                                  T_world_sensor=T_world_target, clock="ntp"))
        w.write_frame(ref, scene.frames[ref])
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
    family: str = "real_world"

    @property
    def name(self) -> str:
        if self.spec is None:
            return f"{self.scene}/{self.target}/clean"
        return f"{self.scene}/{self.target}/{self.kind}@{self.spec['distance']:g}m,{self.spec['bearing']:g}deg"


def injected_ground_error(path: Path, top: np.ndarray, T_top_target: np.ndarray) -> tuple[int, float]:
    """(points injected, injector's ground height minus the reference's ground there) of a 1-attack dataset
    (``top``: the reference's points)."""
    truth = read_truth(Path(path) / "truth")
    a = truth.attacks[-1]
    if a["kind"] == "tree":
        x, y, z = a["x"], a["y"], a["z"]
    else:  # level frame: gravity-aligned at the sensor, so world z = sensor z + level z
        x, y = position_xy(T_top_target, a["distance"], a["bearing"])
        z = T_top_target[2, 3] + a["ground_z_level"][0]
    return int(truth.attack_frames()["n_injected"][0]), float(z - ground_below(top, x, y))


def _stream_base(root: Path | None, sc: Scene) -> int:
    """First random stream of a scene's attacks: by family and the scene's place in its family's folder."""
    if sc.family != "real_world":
        return FAMILY_STREAM[sc.family]
    names = [p.name for p in list_scenes(root)] if root is not None else []
    return FAMILY_STREAM["real_world"] + 1000 * (names.index(sc.name) if sc.name in names else 0)


def build_cases(root: Path, work: Path, n_bands: int = 2, seed: int = 0, scenes: list | None = None,
                targets: tuple[str, ...] | None = None, kinds: tuple[str, ...] = ("tree", "fake_object"),
                ) -> tuple[list[Case], dict[str, Extrinsic], list[dict]]:
    """Per scene and target: the clean 1-frame dataset and attacked copies (one attack each, frame 0).
    ``scenes``: :class:`Scene` objects or folders (default: every scene of both families present);
    ``targets``: a subset of each scene's targets (default: all). Returns the cases, the extrinsics and the
    positions tried and rejected (with the reason)."""
    from lidar_fg.sim.attacks import attack_dataset

    cases, extr, rejected = [], {}, []
    specs = scene_specs(root) if scenes is None else scenes
    for item in specs:
        if isinstance(item, Scene):
            sc = item
        elif isinstance(item, tuple):
            sc = load_scene(item[1], item[0])
        else:
            sc = load_scene(item)
        top = sc.frames[sc.reference].points
        base = _stream_base(root, sc)
        for i_tg, tg in enumerate(sc.targets):
            if targets is not None and tg not in targets:
                continue
            ex = extr[f"{sc.name}/{tg}"] = refine_extrinsic(top, sc.frames[tg].points, sc.rough[tg], seed)
            clean = write_pair_dataset(Path(work) / sc.name / tg / "clean", sc, tg, ex.T)
            cases.append(Case(sc.name, tg, "none", clean, family=sc.family))
            for kind in kinds:
                P = TREE if kind == "tree" else PEDESTRIAN
                chosen: list[dict] = []
                for i_band, band in enumerate(P["bands"][:n_bands]):
                    # the attack's random stream: fixed per (scene, target, kind, band), whatever else is built
                    stream = seed + base + 100 * i_tg + 10 * (kind == "fake_object") + i_band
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
                            why = f"injector's ground {gerr:+.2f} m off the reference's ground"
                        if why:
                            rejected.append({"scene": sc.name, "family": sc.family, "target": tg, **spec,
                                             "visibility": c["visibility"], "reason": why})
                            continue
                        chosen.append(c)
                        cases.append(Case(sc.name, tg, kind, dst, spec, c["visibility"], n_inj, round(gerr, 3),
                                          sc.family))
                        break
                if len(chosen) < min(n_bands, len(P["bands"])):  # a band without any usable position
                    rejected.append({"scene": sc.name, "family": sc.family, "target": tg, "kind": kind,
                                     "reason": f"only {len(chosen)} of {min(n_bands, len(P['bands']))} bands got a "
                                               "position"})
    return cases, extr, rejected


# ------------------------------------------------------------------------------------------------ running
_CHI2_3_MEDIAN = 2.3659738843753377  # scipy.stats.chi2.median(3)


def detect_config(cheap_reference: bool = False):
    """``DetectConfig`` with the single-frame test family. ``cheap_reference``: no ground planes / gap filling
    in the reference model (3 s of the 4 s it takes; tests of the road scenes only: their evidence does not
    change without them, the hesai scene's does, its QTs see ground near the rig that only the planes explain)."""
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
    r2 = ev.residual_m2[np.isfinite(ev.residual_m2)]
    return {
        "case": case.name,
        "family": case.family,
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
                     "verifiable": ev.n_verifiable, "contradicted": ev.n_contradicted,
                     # calibration-free: the frame's own residual scale (median r^2 / chi2_3 median, m^2)
                     "residual_scale": round(float(np.median(r2) / _CHI2_3_MEDIAN), 5) if len(r2) else None,
                     "matched_fraction": round(len(r2) / max(len(ev.residual_m2), 1), 4)},
        "local": local,
    }


SCHEMES = ("pooled", "per_family")
PRIMARY_SCHEME = "per_family"  # decided from the measured nulls and clean verdicts, docs/integrity_real.md


def calibration_folds(cases: list[Case], scheme: str) -> dict[str, tuple[list[str], list[str]]]:
    """Fold -> (the cases it judges, the clean cases its nulls are fitted on); no case judges itself.

    * ``pooled``: one fold per scene (leave-one-scene-out over all scenes of all families);
    * ``per_family``: leave-one-scene-out within a family of several scenes; a family of one scene (hesai)
      is split by target (leave-one-target-out, the other targets of that scene only)."""
    if scheme not in SCHEMES:
        raise ValueError(f"unknown calibration scheme {scheme!r} (one of {SCHEMES})")
    clean = [c for c in cases if c.kind == "none"]
    scenes_of = {f: {c.scene for c in cases if c.family == f} for f in {c.family for c in cases}}

    def fold(c: Case) -> str:
        if scheme == "per_family" and len(scenes_of[c.family]) == 1:
            return f"{c.scene}/{c.target}"
        return c.scene

    def same_pool(c: Case, ref: Case) -> bool:
        return scheme == "pooled" or c.family == ref.family

    out: dict[str, tuple[list[str], list[str]]] = {}
    for c in cases:
        k = fold(c)
        if k not in out:
            out[k] = ([], [o.name for o in clean if fold(o) != k and same_pool(o, c)])
        out[k][0].append(c.name)
    return out


def _error_row(case: Case, err: Exception) -> dict:
    """The row of a case the pipeline failed on (every input case yields one row)."""
    return {"case": case.name, "family": case.family, "scene": case.scene, "target": case.target,
            "kind": case.kind, "verdict": "error", "error": f"{type(err).__name__}: {err}", "rejected_by": [],
            "level": float("nan"), "p": {}, "n_injected": case.n_injected, "n_injected_evidence": 0,
            "visibility": case.visibility, "ground_error_m": case.ground_error_m, "n_local": 0,
            "n_local_rejected": 0, "n_attack_local": 0, "attack_local_rejected": False, "n_genuine_local": 0,
            "n_genuine_local_rejected": 0, "pose_shift_m": float("nan"), "pose_shift_deg": float("nan"),
            "evidence": {}, "local": []}


def _global_score(ev, cal, icfg) -> dict:
    """The frame's ``global_chi2`` score under its fold's calibration (mean per-point whitened residual,
    unmatched points at the cap), the fold's null mean ``a``, and the unmatched share that drives the score."""
    r = np.asarray(ev.residual_m2, float)
    u = np.minimum(np.nan_to_num(r / cal.residual_scale, nan=icfg.residual_cap), icfg.residual_cap)
    return {"global_mean_score": round(float(u.mean()), 3) if len(u) else None,
            "global_null_a": round(float(cal.global_null.a), 3) if cal.global_null is not None else None,
            "unmatched_fraction": round(float(np.mean(~np.isfinite(r))), 4) if len(r) else None}


def run_folds(cases: list[Case], cfg=None, ctx: BenchContext | None = None, echo=None,
              schemes: tuple[str, ...] = SCHEMES) -> tuple[dict[str, list[dict]], dict[str, dict]]:
    """Every case decided under every calibration scheme (:func:`calibration_folds`): the nulls of a fold
    are fitted (``calibrate``) on its pool of clean frames only, every case of the fold, clean and attacked,
    is decided by ``detect(..., calibration=...)``. Each case is synchronised once. Returns, per scheme, one
    :func:`analyse` dict per case (in the order of ``cases``; a failed case gives an ``error`` row) and the
    calibration of each fold."""
    from lidar_fg.integrity.detect import calibrate, detect, gather_evidence
    from lidar_fg.timing import Timings

    cfg = cfg or detect_config()
    icfg = cfg.integrity
    tm = ctx if ctx is not None else Timings()
    clean: dict[str, tuple] = {}
    failed: dict[str, Exception] = {}
    for c in cases:
        if c.kind == "none":
            try:
                with tm.timer("sync"):
                    ds, sync = sync_case(c, cfg)
                clean[c.name] = (c, ds, sync, gather_evidence(sync, icfg)[0])
            except Exception as e:  # noqa: BLE001  (recorded as the case's row)
                failed[c.name] = e
    folds = {sc: calibration_folds(cases, sc) for sc in schemes}
    cal_of: dict[str, dict[str, object]] = {sc: {} for sc in schemes}  # scheme -> case -> calibration
    cals: dict[str, dict] = {sc: {} for sc in schemes}
    for sc in schemes:
        for k, (judged, pool) in folds[sc].items():
            pool = [n for n in pool if n in clean]
            cal = calibrate([clean[n][3] for n in pool], None, icfg)
            cals[sc][k] = {**cal.to_dict(), "fitted_on": pool,
                           "free_space_threshold_k_at_alpha": cal.free_null.threshold(icfg.alpha)}
            for n in judged:
                cal_of[sc][n] = (k, cal)
    results: dict[str, list[dict]] = {sc: [] for sc in schemes}
    for c in cases:
        try:
            if c.name in failed:
                raise failed[c.name]
            if c.kind == "none":
                ds, sync = clean[c.name][1], clean[c.name][2]
            else:
                with tm.timer("sync"):
                    ds, sync = sync_case(c, cfg)
            rows = {}
            for sc in schemes:
                k, cal = cal_of[sc][c.name]
                with tm.timer("detect"):
                    run = detect(ds, cfg, sync_run=sync, calibration=cal)
                rows[sc] = {**analyse(c, ds, run), "calibration": sc, "fold": k,
                            **_global_score(run.evidence[0], cal, icfg)}
        except Exception as e:  # noqa: BLE001  (recorded as the case's row)
            rows = {sc: {**_error_row(c, e), "calibration": sc, "fold": cal_of[sc][c.name][0]} for sc in schemes}
        for sc in schemes:
            results[sc].append(rows[sc])
        if echo:
            echo(f"  {c.name}: " + "; ".join(f"{sc} {r['verdict']} {r['rejected_by']} local "
                                           f"{r['n_local_rejected']}/{r['n_local']}" for sc, r in rows.items()))
    return results, cals


def run_loso(cases: list[Case], cfg=None, ctx: BenchContext | None = None, echo=None) -> tuple[list[dict], dict]:
    """Leave-one-scene-out (the ``pooled`` scheme): the nulls for scene ``s`` are fitted on the clean frames
    of the other scenes only. Returns one :func:`analyse` dict per case and the calibration of each fold."""
    results, cals = run_folds(cases, cfg, ctx, echo, schemes=("pooled",))
    return results["pooled"], cals["pooled"]


# ------------------------------------------------------------------------------------------------ table
def _rate(k: int, n: int) -> str:
    from lidar_fg.integrity.report import rate_with_ci

    return str(rate_with_ci(k, n))


def _median_frac(rs: list[dict], keys: tuple[str, ...]) -> float:
    rs = [r for r in rs if r["evidence"].get("points")]
    if not rs:
        return float("nan")
    return round(float(np.median([sum(r["evidence"][k] for k in keys) / r["evidence"]["points"] for r in rs])), 4)


def summarise(results: list[dict]) -> dict:
    """False alarms on the clean frames (frame and cluster level) and detections per attack kind, as k/n with
    Wilson 95 % intervals (``error`` rows count as not flagged / not detected, and are counted)."""
    clean = [r for r in results if r["kind"] == "none"]
    ok = [r for r in clean if r["evidence"].get("points")]
    out = {
        "false_alarms": {
            "frames_spoofed": _rate(sum(r["verdict"] == "spoofed" for r in clean), len(clean)),
            "frames_unverifiable": f"{sum(r['verdict'] == 'unverifiable' for r in clean)}/{len(clean)}",
            "local_tests_on_clean_frames": f"{sum(r['n_local_rejected'] for r in clean)} rejected of "
                                           f"{sum(r['n_local'] for r in clean)} run",
            "local_tests_on_clean_frames_by_test": {
                t: f"{sum(c['rejected'] for r in clean for c in r['local'] if c['test'] == t)} rejected of "
                   f"{sum(c['test'] == t for r in clean for c in r['local'])} run"
                for t in ("free_space", "missing_return")},
            "genuine_local_tests_on_attacked_frames":
                f"{sum(r['n_genuine_local_rejected'] for r in results if r['kind'] != 'none')} rejected of "
                f"{sum(r['n_genuine_local'] for r in results if r['kind'] != 'none')} run",
            "global_chi2_on_clean_frames": f"{sum('global_chi2' in r['rejected_by'] for r in clean)}/{len(clean)}",
            "global_chi2_p_on_clean_frames": sorted(round(r["p"]["global_chi2"], 4) for r in clean
                                                    if "global_chi2" in r["p"]),
        },
        "errors": sum(r["verdict"] == "error" for r in results),
        "clean_frames_evidence": {  # what the reference can say about the clean target points
            "points_median": float(np.median([r["evidence"]["points"] for r in ok])) if ok else float("nan"),
            "explained_static_or_supported_median": _median_frac(ok, ("static", "supported")),
            "verifiable_unexplained_median": _median_frac(ok, ("verifiable",)),
            "unexplained_unverifiable_median": round(float(np.median(
                [1 - sum(r["evidence"][k] for k in ("static", "supported", "verifiable")) / r["evidence"]["points"]
                 for r in ok])), 4) if ok else float("nan"),
            "residual_scale_m2_per_frame": [r["evidence"]["residual_scale"] for r in ok],
            "unmatched_fraction_per_frame": [r.get("unmatched_fraction") for r in ok],
            # global_chi2 score (unmatched points at the cap) against its fold's null mean a
            "global_score_vs_null_a_per_frame": [f"{r.get('global_mean_score')}/{r.get('global_null_a')}"
                                                 for r in ok],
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


def summarise_families(results: list[dict]) -> dict:
    """:func:`summarise` per scene family (``real_world``, ``hesai``)."""
    fams = [f for f in ("real_world", "hesai") if any(r["family"] == f for r in results)]
    fams += sorted({r["family"] for r in results} - set(fams))
    return {f: summarise([r for r in results if r["family"] == f]) for f in fams}


def compare_schemes(results: dict[str, list[dict]]) -> dict:
    """Per scheme and family: clean frames flagged, local tests on clean frames, detections per kind."""
    out: dict = {}
    for sc, rs in results.items():
        for fam, summ in summarise_families(rs).items():
            out.setdefault(sc, {})[fam] = {
                "clean_frames_spoofed": summ["false_alarms"]["frames_spoofed"],
                "local_tests_on_clean_frames": summ["false_alarms"]["local_tests_on_clean_frames"],
                "global_chi2_p_on_clean_frames": summ["false_alarms"]["global_chi2_p_on_clean_frames"],
                **{f"{k}_spoofed": v["frames_spoofed"] for k, v in summ["detection"].items()},
            }
    return out


def rejected_summary(rejected: list[dict]) -> dict:
    """Positions tried and not used, per family and kind: counts by reason, every ground mismatch (injector
    bug) and every band left without a position."""
    out: dict = {}
    for fam in sorted({r.get("family", "real_world") for r in rejected}):
        for kind in sorted({r["kind"] for r in rejected if r.get("family", "real_world") == fam}):
            rs = [r for r in rejected if r["kind"] == kind and r.get("family", "real_world") == fam]
            few = [r for r in rs if r["reason"].startswith("fewer")]
            o = out.setdefault(fam, {})[kind] = {
                "too_few_points_injected": f"{len(few)} (at {sorted({r['distance'] for r in few})} m)"}
            for r in rs:
                if r["reason"].startswith("fewer"):
                    continue
                where = f"@{r['distance']:g}m,{r['bearing']:g}deg" if "distance" in r else ""
                o[f"{r['scene']}/{r['target']}{where}"] = r["reason"]
    return out


def case_line(r: dict) -> str:
    if r["verdict"] == "error":
        return f"error: {r['error']}"
    loc = "; ".join(f"{c['test']} k={c['k']}/{c['n']} ({c['n_points']} pts, {100 * c['injected_fraction']:.0f}% "
                    f"injected){' REJECTED' if c['rejected'] else ''}" for c in r["local"]) or "no local test"
    p = ", ".join(f"{k} p={v:.2g}" for k, v in r["p"].items())
    extra = "" if r["kind"] == "none" else (f"; {r['n_injected']} injected, visibility {r['visibility']:.2f}, "
                                            f"ground error {r['ground_error_m']:+.2f} m")
    return (f"{r['verdict']} (level {r['level']:.3g}; {p}); {loc}; pose shift {100 * r['pose_shift_m']:.1f} cm"
            f"{extra}")


def short_line(r: dict) -> str:
    if r["verdict"] == "error":
        return f"error: {r['error']}"
    p = ", ".join(f"{k} p={v:.2g}" for k, v in r["p"].items())
    return f"{r['verdict']} ({p}); local {r['n_local_rejected']}/{r['n_local']} rejected"


@benchmark("integrity.pjlab", "integrity on real PJLab multi-LiDAR data: road scenes (top = reference, "
                              "left/right = fixed targets) and the hesai scene (Pandar64 = reference, 4 PandarQT "
                              "= fixed targets); tree / fake pedestrian injected; nulls from other scenes / "
                              "targets (two schemes), alpha 0.01")
def _pjlab(ctx: BenchContext) -> dict:
    root = pjlab_root()
    if root is None:
        msg = "skipped: ../shared/data/real/pjlab is absent (real recordings are not part of the package)"
        print(f"[bench] integrity.pjlab {msg}")
        return {"skipped": msg}
    import lidar_fg.integrity.detect  # noqa: F401  (imported now, so the code state recorded is the one that runs)

    code = code_state()
    specs = scene_specs(root)
    with ctx.timer("build_cases"):
        cases, extr, rejected = build_cases(root, ctx.tmp / "cases", n_bands=1 if ctx.quick else 2, scenes=specs)
    checks = {}
    with ctx.timer("extrinsic_checks"):
        for fam, folder in specs:
            if fam == "hesai":
                sc = load_scene(folder, fam)
                checks[sc.name] = extrinsic_checks(sc, extr, n_starts=2 if ctx.quick else 4)
    cfg = detect_config()
    results, cals = run_folds(cases, cfg, ctx, echo=print, schemes=SCHEMES)
    primary = results[PRIMARY_SCHEME]
    fams = summarise_families(primary)
    others = [sc for sc in SCHEMES if sc != PRIMARY_SCHEME]
    return {
        "data": [str(f) for _, f in specs],
        "code": code,
        "setup": {
            "real_world": {
                "reference": "top (64 rings), T_world_sensor = identity",
                "targets": "left, right: fixed, T_world_sensor = refined extrinsic",
                "time": Scene.time,
            },
            "hesai": {
                "reference": "p64 (Hesai Pandar64), T_world_sensor = identity",
                "targets": "qt_201..qt_204 (Hesai PandarQT): fixed, T_world_sensor = refined extrinsic",
                "time": f"none in the files (per-point timestamp all zeros): every frame stamp = "
                        f"{NO_TIME_STAMP_NS} ns, no per-point t",
            },
            "datasets": "1 frame each (reference + target); one attack per attacked copy",
            "extrinsics": "ground planes (roll, pitch, z) -> yaw scan (1 deg, full circle) -> G-ICP "
                          f"{[m for m, _ in GICP_STAGES]} m; target points >= {MIN_RANGE_M} m",
            "tests": list(SINGLE_FRAME_TESTS),
            "alpha": cfg.integrity.alpha,
            "calibration": {
                "pooled": "leave-one-scene-out over all 4 scenes: each scene's nulls from the clean frames of "
                          "the other 3 (real_world scene: 4 real_world + 4 hesai frames; hesai: 6 real_world)",
                "per_family": "real_world: leave-one-scene-out within real_world (4 frames); hesai: "
                              "leave-one-target-out within the hesai scene (the other 3 QT frames)",
                "primary": PRIMARY_SCHEME,
            },
            "tree": {k: v for k, v in TREE.items()},
            "fake_object": {**PEDESTRIAN, "object": "pedestrian"},
            "positions": "per target and distance band: the farthest distance with a reference see-through score"
                         " >= min_visibility (best score there), >= 60 deg apart in bearing; the injection must "
                         "give min_injected points and a ground within 0.5 m of the reference's",
        },
        **{fam: summ for fam, summ in fams.items()},
        "calibration_schemes": compare_schemes(results),
        "n_cases": {fam: {k: sum(r["kind"] == k and r["family"] == fam for r in primary)
                          for k in ("none", "tree", "fake_object")} for fam in fams},
        "positions_rejected": rejected_summary(rejected),
        "extrinsics": {k: e.summary() for k, e in extr.items()},
        "extrinsic_spread_across_scenes": extrinsic_spread(extr),
        "extrinsic_checks": checks,
        "calibration": {sc: {k: json.loads(json.dumps(c, default=float)) for k, c in cals[sc].items()}
                        for sc in SCHEMES},
        "cases": {r["case"]: case_line(r) for r in primary},
        **{f"cases_{sc}": {r["case"]: short_line(r) for r in results[sc]} for sc in others},
        "config": {"results": results, "positions_rejected": rejected},
    }
