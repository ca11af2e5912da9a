"""Integrity metrics of a ``detect`` output folder against the dataset's attack truth (``lidar-fg eval``).

Everything is recomputed from ``OUT/integrity.csv``, ``OUT/suspects.json``, ``OUT/sync.csv`` and
``DATASET/truth/`` (``attack_frames.csv``, ``attacks.json``, ``attack_labels/``):

* false alarm rate on clean frames (truth ``none``) with its Wilson 95 % interval, and at other levels;
* per injected attack (one entry per spec of ``attacks.json``, so sizes and distances are told apart):
  detection rate over its frames, unverifiable frames, AUC of the frame score (``-log10 p``) against the
  clean frames, detection latency (frames from the attack's first frame to the first ``spoofed`` one) and,
  for attacks that add or delete points, the localisation: the IoU of the points inside the flagged
  suspects' boxes with the injected points (``removal``: the removed points inside the boxes / all).

Rates, scores and AUCs are those of :mod:`lidar_fg.metrics.rates` (the report uses the same).
"""

from __future__ import annotations

import math
from collections.abc import Mapping
from pathlib import Path

import numpy as np

from lidar_fg.errors import InputError
from lidar_fg.geometry import T_from_xyz_quat, invert, rotation_angle_deg, transform_points
from lidar_fg.io.dataset import Dataset, load_dataset
from lidar_fg.io.outputs import VERDICTS, TestSeries, read_integrity_csv, read_suspects, read_sync_csv
from lidar_fg.io.truth import attack_kinds
from lidar_fg.metrics.rates import (
    detection_auc,
    detections,
    false_alarm_rate_at,
    false_alarms,
    frame_scores,
    rate_with_ci,
)

POINT_KINDS = ("tree", "fake_object", "removal")
PARAMS = ("points", "distance", "bearing", "height", "object", "delay", "lag", "rate", "mode", "yaw", "shift")


def _inside(P: np.ndarray, boxes: list[tuple[np.ndarray, np.ndarray]], margin: float = 0.1) -> np.ndarray:
    m = np.zeros(len(P), bool)
    for lo, hi in boxes:
        m |= np.all((lo - margin <= P) & (hi + margin >= P), axis=1)
    return m


def _label(a: dict) -> str:
    extra = ",".join(f"{k}={a[k]}" for k in PARAMS if k in a and not isinstance(a[k], list | dict))
    return f"{a['kind']}[{a['start']}:{a['end']}]" + (f"({extra})" if extra else "")


def evaluate_integrity(dataset: str | Path | Dataset, out: str | Path, alpha: float = 0.01) -> dict:
    """Integrity metrics of ``OUT`` (a detect run) against ``DATASET/truth`` (a :class:`Dataset` view of one
    target of several: against ``truth/<target>/``, :meth:`Dataset.select`)."""
    ds = dataset if isinstance(dataset, Dataset) else load_dataset(dataset)
    truth = ds.require_truth("integrity metrics need attack truth")
    out = Path(out)
    rows = read_integrity_csv(out / "integrity.csv")
    n = len(ds.target)
    if len(rows["frame"]) != n:
        raise InputError(f"{len(rows['frame'])} rows for {n} target frames", out / "integrity.csv")
    af = truth.attack_frames()
    attack = np.asarray(af["attack"])
    verdict = rows["verdict"]
    spoofed = verdict == "spoofed"
    score = frame_scores(rows["p_value"])
    clean = clean_frames(attack, verdict)
    far = false_alarms(verdict, clean)
    suspects = read_suspects(out / "suspects.json") if (out / "suspects.json").is_file() else []
    boxes: dict[int, list] = {}
    for s in suspects:
        boxes.setdefault(int(s["frame"]), []).append((np.asarray(s["bbox_min"]), np.asarray(s["bbox_max"])))
    sync = read_sync_csv(out / "sync.csv") if (out / "sync.csv").is_file() else None
    per_attack = []
    for a in truth.attacks:
        k0, k1 = int(a["start"]), int(a["end"])
        idx = np.arange(k0, k1)
        idx = idx[attacked_frames(attack, a["kind"])[idx]] if len(idx) else idx
        if not len(idx):
            continue
        det = spoofed[idx]
        first = np.flatnonzero(det)
        entry = {
            "attack": _label(a),
            "kind": a["kind"],
            "frames": int(len(idx)),
            "detected": int(det.sum()),
            "detection_rate": float(det.mean()),
            "unverifiable": int((rows["verdict"][idx] == "unverifiable").sum()),
            "latency_frames": int(first[0]) if len(first) else None,
            "auc": detection_auc(score, np.isin(np.arange(n), idx), clean),
        }
        if a["kind"] in POINT_KINDS and sync is not None:
            entry["iou"] = _localisation(ds, truth, sync, idx, boxes, a["kind"])
        if a["kind"] in POINT_KINDS:
            # points injected (removed) per attacked frame: 0 means the attack changed nothing there (e.g. the
            # place is outside the target's view), so nothing could be detected
            changed = np.asarray(af["n_removed" if a["kind"] == "removal" else "n_injected"])[idx]
            entry["points_median"] = float(np.median(changed))
            entry["frames_unchanged"] = int(np.sum(changed == 0))
        per_attack.append(entry)
    by_kind: dict[str, dict] = {}
    for e in per_attack:  # every frame of the kind once (attacks of one kind may overlap), as the report counts
        if e["kind"] not in by_kind:
            det = detections(verdict, attacked_frames(attack, e["kind"]))
            by_kind[e["kind"]] = {"frames": det.n, "detected": det.k, "latency_frames": []}
        by_kind[e["kind"]]["latency_frames"].append(e["latency_frames"])
    for d in by_kind.values():
        d["detection_rate"] = d["detected"] / max(d["frames"], 1)
    res = {
        "alpha": alpha,
        "clean_frames": int(clean.sum()),
        "false_alarms": far.k,
        "false_alarm_rate": far.rate,
        "false_alarm_ci95": [far.low, far.high],
        # calibration: the share of clean frames whose family-wise p-value is below other levels
        "false_alarm_rate_at": false_alarm_rate_at(rows["p_value"], verdict, clean),
        "per_attack": per_attack,
        "per_kind": by_kind,
    }
    return res


def _localisation(ds, truth, sync, idx: np.ndarray, boxes: dict, kind: str) -> float:
    """Mean over the attack's frames of the point IoU (removal: the covered share of removed points)."""
    tgt = ds.target
    vals = []
    for k in idx:
        lab = truth.attack_labels(tgt.name, int(tgt.stamps_ns[k]))
        if lab is None:
            continue
        row = [sync[c][k] for c in ("x", "y", "z", "qx", "qy", "qz", "qw")]
        if not np.all(np.isfinite(row)):
            vals.append(0.0)
            continue
        T = T_from_xyz_quat(np.array(row[:3]), np.array(row[3:]))
        b = boxes.get(int(k), [])
        if kind == "removal":
            R = transform_points(T, np.asarray(lab["removed"]).reshape(-1, 3))
            if len(R):
                vals.append(float(_inside(R, b).mean()) if b else 0.0)
            continue
        inj = np.asarray(lab["injected"], bool)
        P = transform_points(T, tgt[int(k)].points)
        if not inj.any():
            continue
        S = _inside(P, b) if b else np.zeros(len(P), bool)
        vals.append(float((S & inj).sum() / max((S | inj).sum(), 1)))
    return float(np.mean(vals)) if vals else float("nan")


def format_integrity(res: dict) -> str:
    lines = [
        f"integrity at alpha = {res['alpha']}: false alarms on clean frames {res['false_alarms']}/{res['clean_frames']}"
        f" = {100 * res['false_alarm_rate']:.2f} % (95 % CI {100 * res['false_alarm_ci95'][0]:.2f}"
        f"-{100 * res['false_alarm_ci95'][1]:.2f} %)",
        "  false-alarm rate at other levels (calibration): "
        + ", ".join(f"{a}: {100 * v:.1f} %" for a, v in res.get("false_alarm_rate_at", {}).items()),
        f"  {'attack':58s} {'frames':>6s} {'detected':>9s} {'AUC':>6s} {'latency':>7s} {'IoU':>5s} {'points':>6s}",
    ]
    for e in res["per_attack"]:
        lat = "-" if e["latency_frames"] is None else str(e["latency_frames"])
        iou = f"{e['iou']:.2f}" if np.isfinite(e.get("iou", np.nan)) else "-"
        pts = f"{e['points_median']:.0f}" if np.isfinite(e.get("points_median", np.nan)) else "-"
        lines.append(
            f"  {e['attack'][:58]:58s} {e['frames']:6d} {100 * e['detection_rate']:8.1f}% "
            f"{e['auc']:6.3f} {lat:>7s} {iou:>5s} {pts:>6s}"
        )
    if any(e.get("frames_unchanged") for e in res["per_attack"]):
        lines.append("  (points: median injected / removed points per attacked frame; 0: the attack changed nothing)")
    return "\n".join(lines)


def clean_frames(attack: np.ndarray | None, verdict: np.ndarray) -> np.ndarray:
    """Frames taken as clean: truth ``none`` when there is truth (``attack`` per frame, None where truth has no
    row), else the verdict ``clean``."""
    if attack is not None:
        return np.array([a is not None and not attack_kinds(a) for a in attack], dtype=bool)
    return np.asarray(verdict) == "clean"


def kinds_present(attack: np.ndarray | None) -> list[str]:
    """The attack kinds in a per-frame truth column, sorted."""
    if attack is None:
        return []
    return sorted(set().union(*(set(attack_kinds(a)) for a in attack if a is not None)))


def attacked_frames(attack: np.ndarray, kind: str) -> np.ndarray:
    """Frames whose truth includes ``kind``."""
    return np.array([kind in attack_kinds(a) for a in attack], dtype=bool)


def frame_metrics(verdict: np.ndarray, p_value: np.ndarray, attack: np.ndarray | None, tests: Mapping[str, TestSeries],
                  alpha: float, family_alpha: Mapping | None = None) -> dict:
    """Verdict counts, per-test and per-frame false alarms and detections (:class:`Rate`), and AUCs per attack
    kind, of one detect run; ``attack`` is the per-frame truth (None without truth)."""
    v = np.asarray(verdict, dtype=object)
    verified = v != "unverifiable"
    clean = clean_frames(attack, v)
    fam = family_alpha if isinstance(family_alpha, Mapping) else {}
    kinds = kinds_present(attack)
    m: dict = {
        "n_frames": len(v),
        "alpha": alpha,
        "counts": {k: int((v == k).sum()) for k in VERDICTS},
        "clean_source": "truth" if attack is not None else "verdict",
        "n_clean": int(clean.sum()),
        "kinds": kinds,
        "tests": {},
    }
    for name, t in tests.items():
        test_alpha = t.nominal_alpha
        if not math.isfinite(test_alpha) and isinstance(fam.get(name), int | float):
            test_alpha = float(fam[name])
        ran = t.ran
        row = {
            "alpha": test_alpha,
            "alpha_text": t.alpha_text() if np.isfinite(t.alpha).any()
            else format(test_alpha, "g") if math.isfinite(test_alpha) else "–",
            "n_run": int(ran.sum()),
            "n_flagged": int((t.rejected & ran).sum()),
            "false_alarm": rate_with_ci(int((t.rejected & ran & clean).sum()), int((ran & clean).sum())),
            "detection": {},
        }
        for kind in kinds:
            pos = attacked_frames(attack, kind) & ran
            row["detection"][kind] = rate_with_ci(int((t.rejected & pos).sum()), int(pos.sum()))
        m["tests"][name] = row
    if attack is not None:
        m["false_alarm"] = false_alarms(v, clean)
        m["detection"], m["unverifiable_attacked"], m["auc"] = {}, {}, {}
        scores = frame_scores(p_value)
        for kind in kinds:
            pos = attacked_frames(attack, kind)
            m["detection"][kind] = detections(v, pos)
            m["unverifiable_attacked"][kind] = int((pos & ~verified).sum())
            if pos.any() and clean.any():
                m["auc"][kind] = detection_auc(scores, pos, clean)
    return m


_CHI2_3_MEDIAN = 2.3659738843753377  # scipy.stats.chi2.median(3)


def single_frame_result(ds, run, k: int = 0) -> dict:
    """Frame ``k`` of a detect run on a fixed target (``T_world_sensor`` known) against ``truth/attack_labels``:
    verdict, the tests that ran and their p-values, each local test (free-space cluster, missing-return object)
    with the share of injected points it holds, the pose shift from ``T_world_sensor`` and the evidence counts."""
    ev = run.evidence[k]
    ran = [t for t in run.tests[k] if t.ran]
    pose = run.sync.sequence.poses[k]
    frame = ds.target[k]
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
    E = invert(ds.target.info.T_world_sensor) @ run.sync.estimates[k].T_map_sensor
    attack_local = [c for c in local if c["injected_fraction"] >= 0.5]
    genuine_local = [c for c in local if c["injected_fraction"] == 0.0]
    r2 = ev.residual_m2[np.isfinite(ev.residual_m2)]
    return {
        "verdict": run.rows[k].verdict,
        "rejected_by": [t.test for t in ran if t.rejected],
        "level": min((t.alpha for t in ran), default=float("nan")),
        "p": {t.test: float(t.p_value) for t in ran},
        "n_injected_evidence": int(inj.sum()),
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
