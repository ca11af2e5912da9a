"""Calibrate the sync covariances on simulated datasets (docs/sync.md, "Calibration").

    .venv/bin/lidar-fg simulate rooftop --frames 40 --seed 1 --out /tmp/cal/rooftop_s1
    .venv/bin/python scripts/calibrate_sync.py /tmp/cal/rooftop_s1 [/tmp/cal/street_s1 ...]

Only calibration seeds (``lidar_fg.bench.seeds.CALIBRATION_SEEDS``) may be fitted on: a dataset simulated
with any other seed, or not simulated at all, is refused, so no evaluation seed ever informs a constant.
When a constant is refitted, name the seeds beside it in the code and in ``FITTED`` of that module.

Per dataset: stages a-d once (cached in DATASET/../<name>.calib.pkl), then the z-scores of every
measurement against truth, per measurement type: map registration and odometry (NEES per dof of the
6-dof error under the registration information, and per-axis z std), time matches (z = error / sigma of
the informative matches; robust std from the MAD, because the graph's Huber kernel absorbs outliers),
GNSS fixes (per-axis z) and AHRS (per-axis z). The inflation a sigma needs is the (robust) z std; an
information matrix needs its square, the NEES per dof.
"""

from __future__ import annotations

import pickle
import sys
from pathlib import Path

import numpy as np
from scipy.spatial.transform import Rotation, Slerp

from lidar_fg.bench.seeds import CALIBRATION_SEEDS
from lidar_fg.geometry import T_from_xyz_quat, invert
from lidar_fg.guarantee import run_sequence
from lidar_fg.io.dataset import load_dataset
from lidar_fg.pipeline.run import build_reference_model, gnss_in_map, initialise_target
from lidar_fg.sync import SyncConfig, navigation, smooth_sequence


def stage_d(path: Path, cfg: SyncConfig) -> dict:
    cache = path.parent / f"{path.name}.calib.pkl"
    if cache.is_file():
        with open(cache, "rb") as f:
            return pickle.load(f)
    ds = load_dataset(path)
    ref = build_reference_model(ds.reference, cfg.pipeline)
    init = initialise_target(ref, ds.target, cfg.pipeline)
    seq = run_sequence(ref, ds.target, init.T_map_sensor, cfg.similarity, modes=(cfg.variant,),
                       rig_track_ids=init.rig.track_ids if init.rig else None)
    for p in seq.poses:  # the clouds are not needed for calibration
        p.points_sensor, p.t, p.index = None, None, None
    out = {"T_map_world": ref.T_map_world, "stamps": ds.target.stamps, "seq": seq, "init": init,
           "nav": navigation(ds, ref.T_map_world), "sigma_scale": cfg.similarity.time.sigma_scale}
    with open(cache, "wb") as f:
        pickle.dump(out, f)
    return out


def smoothed(path: Path, cfg: SyncConfig) -> dict:
    """Offline fg from the cached stage d with ``cfg``: offset error / NEES and pose error / NEES per dof."""
    d = stage_d(path, cfg)
    tf = load_dataset(path).truth().frames
    T_true = d["T_map_world"] @ T_from_xyz_quat(np.column_stack([tf["x"], tf["y"], tf["z"]]), np.column_stack(
        [tf["qx"], tf["qy"], tf["qz"], tf["qw"]])).reshape(-1, 4, 4)
    res = smooth_sequence(d["seq"], d["stamps"], d["init"], d["nav"], cfg)
    err = res.offsets - tf["offset_true"]
    sig = res.offset_sigmas
    xi = np.array([log_err(f.T_map_sensor, T_true[k]) for k, f in enumerate(res.frames)])
    nees = np.array([x @ np.linalg.solve(f.pose_covariance, x) / 6 for x, f in zip(xi, res.frames, strict=True)])
    z = xi / np.sqrt(np.array([np.diag(f.pose_covariance) for f in res.frames]))
    return {
        "offset_rmse_ms": float(np.sqrt(np.nanmean(err**2)) * 1e3),
        "offset_median_ms": float(np.nanmedian(np.abs(err)) * 1e3),
        "nees_offset": float(np.nanmean((err / sig) ** 2)),
        "pos_rmse_cm": float(np.sqrt(np.mean(np.sum(xi[:, 3:] ** 2, 1))) * 100),
        "rot_rmse_deg": float(np.degrees(np.sqrt(np.mean(np.sum(xi[:, :3] ** 2, 1))))),
        "nees_pose_per_dof": float(np.mean(nees)),
        "pose_z_std[rx,ry,rz,tx,ty,tz]": np.round(z.std(0), 2).tolist(),
        "ok": sum(f.status.value == "ok" for f in res.frames),
    }


def log_err(T_est: np.ndarray, T_true: np.ndarray) -> np.ndarray:
    """[rot, trans] right-perturbation error: T_true = T_est exp(xi)."""
    D = invert(T_est) @ T_true
    return np.r_[Rotation.from_matrix(D[:3, :3]).as_rotvec(), D[:3, 3]]


def pose_stats(errs: list[np.ndarray], infos: list[np.ndarray]) -> dict:
    if not errs:
        return {}
    E = np.array(errs)
    nees = np.array([e @ i @ e / 6 for e, i in zip(errs, infos, strict=True)])
    z = np.array([e / np.sqrt(np.diag(np.linalg.inv(i))) for e, i in zip(errs, infos, strict=True)])
    return {
        "n": len(errs),
        "nees_per_dof_mean": float(nees.mean()),
        "nees_per_dof_median": float(np.median(nees)),
        "z_std_per_axis[rx,ry,rz,tx,ty,tz]": np.round(z.std(0), 2).tolist(),
        "err_rms_deg_m": np.round(np.r_[np.degrees(np.sqrt((E[:, :3] ** 2).mean(0))),
                                        np.sqrt((E[:, 3:] ** 2).mean(0))], 4).tolist(),
        "sigma_rms_deg_m": np.round(np.sqrt(np.mean([np.diag(np.linalg.inv(i)) for i in infos], 0))
                                    * np.r_[np.full(3, 180 / np.pi), np.ones(3)], 4).tolist(),
    }


def robust_std(z: np.ndarray) -> float:
    return float(1.4826 * np.median(np.abs(z - np.median(z)))) if len(z) else float("nan")


def calibrate(path: Path, cfg: SyncConfig) -> dict:
    d = stage_d(path, cfg)
    ds = load_dataset(path)
    tf = ds.truth().frames
    Tw = T_from_xyz_quat(np.column_stack([tf["x"], tf["y"], tf["z"]]),
                         np.column_stack([tf["qx"], tf["qy"], tf["qz"], tf["qw"]])).reshape(-1, 4, 4)
    T_true = d["T_map_world"] @ Tw
    res: dict = {"dataset": str(path), "frames": len(T_true), "init": d["init"].method}
    # map registration
    e, i = [], []
    for k, p in enumerate(d["seq"].poses):
        if p.result.ok:
            e.append(log_err(p.T_map_sensor, T_true[k]))
            i.append(p.result.information)
    res["map"] = pose_stats(e, i)
    # odometry
    e, i = [], []
    for k, r in enumerate(d["seq"].relative):
        if r is not None and r.ok and k:
            e.append(log_err(r.T_target_source, invert(T_true[k - 1]) @ T_true[k]))
            i.append(r.information)
    res["odometry"] = pose_stats(e, i)
    # time matches
    liks = d["seq"].likelihoods[cfg.variant]
    off = np.array([lk.offset for lk in liks])
    sig = np.array([lk.sigma for lk in liks])
    inf = np.array([bool(lk.informative) for lk in liks]) & np.isfinite(off)
    z = (off[inf] - tf["offset_true"][inf]) / sig[inf]
    res["time_match"] = {
        "n_informative": int(inf.sum()),
        "err_ms_median_abs": float(np.median(np.abs(off[inf] - tf["offset_true"][inf])) * 1e3) if inf.any() else None,
        "sigma_ms_median": float(np.median(sig[inf]) * 1e3) if inf.any() else None,
        "z_std": float(z.std()) if len(z) else None,
        "z_robust_std": robust_std(z),
        "frac_|z|>3": float(np.mean(np.abs(z) > 3)) if len(z) else None,
    }
    # GNSS fixes against the truth antenna position (truth poses interpolated on true time)
    tgt = ds.target
    if tgt.gnss is not None and len(tgt.gnss) >= 2:
        g = gnss_in_map(tgt.gnss, d["T_map_world"])
        lever = tgt.info.gnss_lever_arm
        t_true = tf["t_true"]
        ant = T_true[:, :3, :3] @ lever + T_true[:, :3, 3]
        tg = np.asarray(g.t)
        sel = (tg > t_true[0]) & (tg < t_true[-1])
        a = np.column_stack([np.interp(tg[sel], t_true, ant[:, j]) for j in range(3)])
        r = np.asarray(g.xyz)[sel] - a
        s = np.asarray(g.sigma)[sel]
        res["gnss"] = {"n": int(sel.sum()), "z_std_xyz (sigma = series sigma)": np.round((r / s[:, None]).std(0), 2)
                       .tolist(), "bias_m": np.round(r.mean(0), 4).tolist()}
    if tgt.ahrs is not None and len(tgt.ahrs) >= 2:
        # AHRS on the target clock: truth attitude at the frame stamps vs AHRS interpolated at the stamps
        from lidar_fg.estimation import Navigation

        nav = Navigation(ahrs=tgt.ahrs)
        zs = []
        slerp = Slerp(d["stamps"], Rotation.from_matrix(Tw[:, :3, :3]))
        for st in d["stamps"][1:-1]:
            got = nav.ahrs_at(st, 0.2)
            if got is None:
                continue
            rpy = got[0]
            R_true = slerp([st]).as_matrix()[0]
            rpy_true = Rotation.from_matrix(R_true).as_euler("ZYX")[::-1]
            dr = (np.asarray(rpy) - rpy_true + np.pi) % (2 * np.pi) - np.pi
            zs.append(np.degrees(dr))
        zs = np.array(zs)
        res["ahrs"] = {"n": len(zs), "err_std_deg[roll,pitch,yaw]": np.round(zs.std(0), 3).tolist(),
                       "err_mean_deg": np.round(zs.mean(0), 3).tolist()}
    return res


def check_calibration_dataset(path: Path) -> None:
    """Exit when ``path`` was not simulated with a calibration seed of its scenario."""
    run = load_dataset(path).meta.get("simulation_run", {})
    scenario, seed = run.get("scenario"), run.get("seed")
    allowed = CALIBRATION_SEEDS.get(scenario, ())
    if seed not in allowed:
        sys.exit(f"{path}: simulated {scenario} seed {seed} is not a calibration seed of that scenario "
                 f"({allowed or 'none'}; lidar_fg/bench/seeds.py): refusing to fit on it")


def main(argv: list[str]) -> None:
    import json

    cfg = SyncConfig()
    for p in argv:
        check_calibration_dataset(Path(p))
    for p in argv:
        print(json.dumps(calibrate(Path(p), cfg)))
        print(json.dumps({"offline_fg_defaults": smoothed(Path(p), cfg)}))


if __name__ == "__main__":
    main(sys.argv[1:])
