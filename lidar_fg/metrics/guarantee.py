"""Stage d against the simulator's truth: offset and frame assignment errors of offset likelihoods, map and
relative pose errors of a sequence, and the paper's Figure 15; see ``docs/similarity.md``."""

from __future__ import annotations

import numpy as np

from lidar_fg.geometry import T_from_columns, invert, rotation_angle_deg
from lidar_fg.guarantee.likelihood import OffsetLikelihood
from lidar_fg.guarantee.sequence import SequenceResult, nearest_frame


def evaluate_offsets(
    likelihoods: list[OffsetLikelihood], truth_frames: dict[str, np.ndarray], ref_times: np.ndarray
) -> dict:
    """Frame assignment and offset error against the truth.

    ``assignment``: the reference frame nearest to ``t_est`` is the one nearest to ``t_true`` (over all
    frames: a frame without an estimate counts as wrong; and over the informative frames). Offset errors
    (ms) and ``z = (estimate - truth) / sigma`` over the informative frames.
    """
    k = np.array([lk.frame for lk in likelihoods])
    est = np.array([lk.offset for lk in likelihoods])
    sig = np.array([lk.sigma for lk in likelihoods])
    inf = np.array([lk.informative for lk in likelihoods]) & np.isfinite(est)
    mm = np.array([lk.multimodal for lk in likelihoods])
    stamp, off = truth_frames["stamp"][k], truth_frames["offset_true"][k]
    ok = nearest_frame(ref_times, stamp + est) == nearest_frame(ref_times, stamp + off)
    err = (est - off)[inf] * 1e3
    z = ((est - off) / sig)[inf]

    def pct(a: np.ndarray, q: float) -> float:
        return float(np.percentile(a, q)) if len(a) else float("nan")

    return {
        "frames": int(len(k)),
        "informative": int(inf.sum()),
        "multimodal": int((mm & inf).sum()),
        "assignment_rate_all": float(np.mean(ok & np.isfinite(est))) if len(k) else float("nan"),
        "assignment_rate_informative": float(np.mean(ok[inf])) if inf.any() else float("nan"),
        "offset_err_median_ms": pct(np.abs(err), 50),
        "offset_err_p95_ms": pct(np.abs(err), 95),
        "offset_rmse_ms": float(np.sqrt(np.mean(err**2))) if len(err) else float("nan"),
        "offset_bias_ms": float(np.median(err)) if len(err) else float("nan"),
        "z_std": float(np.std(z)) if len(z) else float("nan"),
        "z_mad_std": float(1.4826 * np.median(np.abs(z - np.median(z)))) if len(z) else float("nan"),
        "z_within_2": float(np.mean(np.abs(z) < 2)) if len(z) else float("nan"),
        "sigma_median_ms": pct(sig[inf] * 1e3, 50),
    }


def evaluate_poses(result: SequenceResult, truth_frames: dict[str, np.ndarray], T_map_world: np.ndarray) -> dict:
    """Registration (map) and relative-pose errors against the truth poses (translation m, rotation deg)."""
    T_true = T_map_world @ T_from_columns(truth_frames)
    k = result.frames
    T_est = np.stack([p.T_map_sensor for p in result.poses])
    E = invert(T_true[k]) @ T_est
    et, er = np.linalg.norm(T_est[:, :3, 3] - T_true[k][:, :3, 3], axis=1), rotation_angle_deg(E[:, :3, :3])
    rt, rr = [], []
    for i, r in enumerate(result.relative):
        if r is None or not r.ok:
            continue
        T_rel = invert(T_true[k[i - 1]]) @ T_true[k[i]]
        D = invert(T_rel) @ r.T_target_source
        rt.append(np.linalg.norm(D[:3, 3]))
        rr.append(rotation_angle_deg(D[:3, :3]))

    def stats(a, name):
        a = np.asarray(a)
        if not len(a):
            return {}
        return {f"{name}_median": float(np.median(a)), f"{name}_p95": float(np.percentile(a, 95)),
                f"{name}_rmse": float(np.sqrt(np.mean(a**2)))}

    return stats(et, "t_err_m") | stats(er, "r_err_deg") | stats(rt, "rel_t_err_m") | stats(rr, "rel_r_err_deg")


def figure15(
    likelihoods: list[OffsetLikelihood],
    truth_frames: dict[str, np.ndarray],
    ref_times: np.ndarray,
    strides: tuple[int, ...] = (1, 2, 3, 4, 5),
) -> dict[int, float]:
    """The paper's Figure 15 (accuracy vs skipped frames), read as: only every ``k``-th reference frame is a
    candidate (``k - 1`` frames skipped), so neighbouring candidates differ more. A frame-level curve
    (``frame`` or ``paper``) is re-decided among the remaining candidates; correct when the chosen
    candidate is the one nearest to the true time among them. Returns {k: correct rate over all frames}."""
    out = {}
    for k in strides:
        cand_idx = np.arange(0, len(ref_times), k)
        cand_times = ref_times[cand_idx]
        ok = []
        for lk in likelihoods:
            stamp = truth_frames["stamp"][lk.frame]
            t_true = stamp + truth_frames["offset_true"][lk.frame]
            fr = nearest_frame(ref_times, stamp + lk.offsets)
            keep = np.isin(fr, cand_idx) & np.isfinite(lk.cost)
            if not keep.any() or not lk.informative:
                ok.append(False)
                continue
            chosen = stamp + lk.offsets[keep][np.argmin(lk.cost[keep])]
            pick, right = nearest_frame(cand_times, np.array([chosen, t_true]))
            ok.append(bool(pick == right))
        out[k] = float(np.mean(ok)) if ok else float("nan")
    return out
