"""Which side of each moving object the target and the reference see, against the simulator's truth.

    python scripts/viewpoint_bias.py DATASET [--set KEY=VALUE ...] [--json OUT]

A scanner sees the near side of an object. The time similarity compares the two near sides after pushing every
dynamic point ``surface_offset_m`` away from its scanner (``TimeConfig.surface_offset_m``), which assumes that
the visible points lie that far in front of the object's middle. This script measures, at the true target poses
and the true clock offset (``scripts/time_match_bias.py`` for how the frames are registered):

* per (frame, actor): the mean coordinate along the actor's heading of the target's and of the reference's
  points of it, in the actor's body frame (truth: ``truth/actors.npz``), and the time bias that matching the two
  near sides implies: ``(x_target - x_reference) / speed``;
* per scanner and actor kind: the push-back the data needs (the actor's centre minus the mean of its visible
  points, along the horizontal viewing ray) against the configured constant.

docs/similarity.md, bias budget ("Viewpoint and actor shape").
"""

from __future__ import annotations

import json
from dataclasses import replace

import numpy as np
from time_match_bias import arguments, at_true_poses

from lidar_fg.pipeline.run import map_origin


class Actors:
    """Truth actor tracks in the reference model's map frame."""

    def __init__(self, ds) -> None:
        a = ds.truth().actors()
        T_map_world = map_origin(ds.reference.info.T_world_sensor)
        self.times, self.ids, self.kind, self.sizes = a["times"], a["ids"], a["kind"], a["sizes"]
        self.rig_id = a["rig_id"]
        self.pos = np.einsum("ij,anj->ani", T_map_world[:3, :3], a["positions"]) + T_map_world[:3, 3]
        self.yaw = a["yaw"] + np.arctan2(T_map_world[1, 0], T_map_world[0, 0])
        self.vel = np.gradient(self.pos, self.times, axis=1)

    def assign(self, P: np.ndarray, t: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Actor index of each point (-1: none; the nearest actor centre in 2-D within its half diagonal + 0.3 m)
        and the index of each point's time in the track."""
        ti = np.clip(np.searchsorted(self.times, t), 0, len(self.times) - 1)
        best, best_d = np.full(len(P), -1), np.full(len(P), np.inf)
        for a in range(len(self.ids)):
            d = np.linalg.norm(P[:, :2] - self.pos[a, ti, :2], axis=1)
            m = (d < 0.5 * np.hypot(*self.sizes[a, :2]) + 0.3) & (d < best_d)
            best[m], best_d[m] = a, d[m]
        return best, ti

    def along_heading(self, a: int, P: np.ndarray, ti: np.ndarray) -> np.ndarray:
        d = P[:, :2] - self.pos[a, ti, :2]
        return np.cos(self.yaw[a, ti]) * d[:, 0] + np.sin(self.yaw[a, ti]) * d[:, 1]

    def needed_push_back(self, a: int, P: np.ndarray, ti: np.ndarray, origin: np.ndarray) -> float:
        """Distance along the horizontal ray from the mean of the visible points to the actor's centre."""
        u = P[:, :2].mean(axis=0) - origin[:2]
        u /= np.linalg.norm(u)
        centre = self.pos[a, int(np.median(ti)), :2]
        return float((centre - origin[:2]) @ u - np.mean((P[:, :2] - origin[:2]) @ u))


def main() -> None:
    a = arguments(__doc__)
    run = at_true_poses(a.dataset, a.set)
    ds, cfg, T_true, true_offset, seq, sim = run.ds, run.cfg, run.T_true, run.true_offset, run.seq, run.sim
    act = Actors(ds)
    pairs, need = [], {"target": [], "reference": []}
    for k, p in enumerate(seq.poses):
        p = replace(p, T_map_sensor=T_true[k])
        _, tq, idx = sim.target_dynamic(p)
        if len(idx) < cfg.similarity.time.min_dynamic_points:
            continue
        Q = p.points_map[idx]
        qa, qi = act.assign(Q, p.stamp + true_offset[k] + tq)
        tau = p.stamp + true_offset[k] + float(np.mean(tq))
        refs = [sim.dyn[f] for f in sim.frames_near(tau) if len(sim.dyn[f].raw)]
        R = np.vstack([d.raw for d in refs]) if refs else np.zeros((0, 3))
        ra, ri = act.assign(R, np.concatenate([d.t_abs for d in refs])) if refs else (np.zeros(0, int), None)
        for i in np.unique(qa[qa >= 0]):
            mq, mr = qa == i, ra == i
            speed = float(np.linalg.norm(act.vel[i, int(np.median(qi[mq])), :2]))
            if act.ids[i] == act.rig_id or mq.sum() < 8 or speed < 0.3:
                continue
            need["target"].append((str(act.kind[i]), act.needed_push_back(i, Q[mq], qi[mq], p.T_map_sensor[:3, 3])))
            if mr.sum() < 8:
                continue
            xq = float(np.mean(act.along_heading(i, Q[mq], qi[mq])))
            xr = float(np.mean(act.along_heading(i, R[mr], ri[mr])))
            pairs.append({"frame": k, "actor": int(act.ids[i]), "kind": str(act.kind[i]),
                          "target_points": int(mq.sum()), "reference_points": int(mr.sum()),
                          "x_target_m": xq, "x_reference_m": xr, "speed_m_s": speed,
                          "implied_bias_ms": 1e3 * (xq - xr) / speed})
            print(f"frame {k:3d} actor {act.ids[i]:3d} {act.kind[i]:10s} target {mq.sum():4d} points at x {xq:+.3f} m"
                  " | "
                  f"reference {mr.sum():4d} at x {xr:+.3f} m | {speed:.2f} m/s | near sides matched: "
                  f"{pairs[-1]['implied_bias_ms']:+.0f} ms")
    for k in range(len(sim.dyn)):
        d = sim.dyn[k]
        if len(d.raw) < cfg.similarity.time.min_dynamic_points:
            continue
        ra, ri = act.assign(d.raw, d.t_abs)
        for i in np.unique(ra[ra >= 0]):
            m = ra == i
            moving = np.linalg.norm(act.vel[i, int(np.median(ri[m])), :2]) >= 0.3
            if act.ids[i] != act.rig_id and m.sum() >= 8 and moving:
                need["reference"].append((str(act.kind[i]), act.needed_push_back(i, d.raw[m], ri[m], sim.origin)))
    c = cfg.similarity.time.surface_offset_m
    table = []
    for who, rows in need.items():
        for kind in sorted({r[0] for r in rows}):
            v = np.array([r[1] for r in rows if r[0] == kind])
            table.append({"scanner": who, "kind": kind, "n": len(v), "needed_median_m": float(np.median(v)),
                          "needed_p10_m": float(np.percentile(v, 10)), "needed_p90_m": float(np.percentile(v, 90)),
                          "configured_m": c, "configured_error_median_m": float(np.median(c - v))})
            print(f"{who:9s} {kind:10s} n={len(v):4d} needed push-back median {np.median(v):+.3f} m "
                  f"(p10 {np.percentile(v, 10):+.3f}, p90 {np.percentile(v, 90):+.3f}); configured {c:.3f} m")
    b = np.array([p["implied_bias_ms"] for p in pairs])
    out = {"dataset": str(a.dataset), "overrides": a.set, "push_back": table, "pairs": len(pairs),
           "implied_bias_ms_median": float(np.median(b)) if len(b) else None}
    print(json.dumps({k: v for k, v in out.items() if k != "push_back"}))
    if a.json:
        a.json.write_text(json.dumps({**out, "per_pair": pairs}, indent=1))


if __name__ == "__main__":
    main()
