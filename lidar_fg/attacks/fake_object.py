"""``fake_object``: a spoofed object box (pedestrian, car): the rays that cross it return from its surface
(see ``docs/attacks.md``)."""

from __future__ import annotations

import numpy as np

from lidar_fg.attacks.context import ATTACK_LABEL, AttackContext, AttackPlan, FrameLoop
from lidar_fg.attacks.points import box_hits, percentile_ground
from lidar_fg.attacks.spec import OBJECT_SIZES
from lidar_fg.geometry import heading, make_T, rot_z
from lidar_fg.types import Frame

OBJECT_GROUND_RADIUS = 1.5  # m: points within this horizontal distance give the ground (level sensor frame)


def _level_rotation(ctx: AttackContext, k: int) -> np.ndarray:
    """R_sensor_level: the gravity-aligned frame at the sensor, x along the sensor's projected +x (the
    sensor frame itself when the pose is unknown: a level sensor is assumed)."""
    if ctx.poses is None:
        return np.eye(3)
    R_ws = ctx.poses[k][:3, :3]
    return R_ws.T @ rot_z(heading(ctx.poses[k]))


def apply_fake_object(pl: AttackPlan, ctx: AttackContext, rng: np.random.Generator, each: FrameLoop) -> None:
    """Per frame: the box on the ground at distance/bearing, its rays shortened to the box."""
    p, info = pl.spec.params, pl.info
    size = OBJECT_SIZES[p["object"]]
    b = np.radians(p["bearing"])
    cxy = p["distance"] * np.array([np.cos(b), np.sin(b)])
    counts, hits_avail, boxes, grounds = [], [], [], []
    for k in each(range(pl.start, pl.end)):
        f = ctx.read(k)
        ft = ctx.frame_truth(k, len(f))
        R_sl = _level_rotation(ctx, k)
        L = f.points @ R_sl  # points in the level frame
        near = np.hypot(L[:, 0] - cxy[0], L[:, 1] - cxy[1]) <= OBJECT_GROUND_RADIUS
        near &= L[:, 2] < -0.5 * p["sensor_height"]  # below the sensor: not a wall, a car or the rig
        zg = percentile_ground(L[near, 2]) if near.sum() >= 5 else -p["sensor_height"]
        T_sb = make_T(R_sl @ rot_z(b + np.radians(p["yaw"])), R_sl @ [cxy[0], cxy[1], zg + size[2] / 2])
        idx, rng_in = box_hits(f.points, T_sb, size)
        hits_avail.append(len(idx))
        if len(idx) > p["points"]:
            sel = np.sort(rng.choice(len(idx), p["points"], replace=False))
            idx, rng_in = idx[sel], rng_in[sel]
        g = Frame(f.points.copy(), f.stamp_ns, f.scanner, t=f.t,
                  intensity=None if f.intensity is None else f.intensity.copy(), extra=f.extra, index=k)
        if len(idx):
            u = f.points[idx] / np.linalg.norm(f.points[idx], axis=1, keepdims=True)
            g.points[idx] = u * (rng_in + rng.normal(0.0, p["range_noise"], len(idx)))[:, None]
            if g.intensity is not None:
                g.intensity[idx] = rng.choice(f.intensity, len(idx))
        ctx.write(k, g)
        if len(idx):
            def relabel(lab: np.ndarray, idx=idx) -> np.ndarray:
                lab[idx] = ATTACK_LABEL
                return lab

            ctx.rewrite_labels(k, relabel)
        real = idx[~ft.injected[idx]]
        ft.removed = np.concatenate([ft.removed, f.points[real]])
        ft.injected[idx] = True
        counts.append(int(len(idx)))
        boxes.append(T_sb.tolist())
        grounds.append(float(zg))
        ctx.mark(k, "fake_object")
    info.update({"size": list(size), "n_injected": counts, "rays_hitting_box": hits_avail,
                 "ground_z_level": grounds, "T_sensor_box": boxes,
                 "level_frame": "gravity-aligned (pose)" if ctx.poses is not None else "sensor frame (assumed level)"})
