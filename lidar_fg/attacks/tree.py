"""``tree``: a world-fixed tree-shaped cloud added to the target frames (see ``docs/attacks.md``)."""

from __future__ import annotations

import numpy as np

from lidar_fg.attacks.context import ATTACK_LABEL, AttackContext, AttackPlan, FrameLoop
from lidar_fg.attacks.points import GROUND_PERCENTILE, append_points, percentile_ground
from lidar_fg.attacks.spec import AttackSpec
from lidar_fg.geometry import heading, invert, rot_z, transform_points, unit_sphere

TREE_GROUND_RADIUS = 2.0  # m: points within this horizontal distance give the tree's ground height


def tree_cloud(n: int, height: float, rng: np.random.Generator) -> tuple[np.ndarray, dict]:
    """A Point-E-like tree: ``n`` points uniform over the surface of a tapered trunk and a lumpy ellipsoid
    canopy, base centre at the origin, top exactly at ``height``. Returns the points and the shape drawn."""
    H = float(height)
    v, tri = unit_sphere(16)
    crown_r = H * rng.uniform(0.24, 0.32)
    crown_v = H * rng.uniform(0.26, 0.34)
    # lumps: a few Gaussian bumps on the sphere of directions, plus fine jitter
    c = rng.normal(size=(8, 3))
    c /= np.linalg.norm(c, axis=1, keepdims=True)
    amp, width = rng.uniform(-0.12, 0.22, 8), rng.uniform(0.08, 0.3, 8)
    bump = (amp * np.exp(-(1.0 - v @ c.T) / width)).sum(1)
    rad = (1.0 + bump) * (1.0 + rng.uniform(-0.03, 0.03, len(v)))
    centre_z = H - crown_v
    cv = v * rad[:, None] * [crown_r, crown_r, crown_v] + [0.0, 0.0, centre_z]
    r_trunk = H * rng.uniform(0.025, 0.04)
    trunk_top = max(centre_z - 0.6 * crown_v, 0.3 * H)
    m = 16
    a = np.linspace(0, 2 * np.pi, m, endpoint=False)
    ring = np.stack([np.cos(a), np.sin(a), np.zeros(m)], 1)
    tv = np.concatenate([ring * [r_trunk, r_trunk, 0], ring * [0.7 * r_trunk, 0.7 * r_trunk, 0] + [0, 0, trunk_top]])
    i, j = np.arange(m), (np.arange(m) + 1) % m
    ttri = np.concatenate([np.stack([i, j, j + m], 1), np.stack([i, j + m, i + m], 1)])
    V = np.concatenate([cv, tv])
    F = np.concatenate([tri, ttri + len(cv)])
    A, B, C = V[F[:, 0]], V[F[:, 1]], V[F[:, 2]]
    area = 0.5 * np.linalg.norm(np.cross(B - A, C - A), axis=1)
    f = rng.choice(len(F), n, p=area / area.sum())
    u, w = rng.random(n), rng.random(n)
    su = np.sqrt(u)
    pts = (1 - su)[:, None] * A[f] + (su * (1 - w))[:, None] * B[f] + (su * w)[:, None] * C[f]
    top = pts[:, 2].max()
    if top > 0:
        pts[:, 2] *= H / top
    shape = {"crown_radius": crown_r, "crown_half_height": crown_v, "trunk_radius": r_trunk,
             "trunk_height": trunk_top * (H / top if top > 0 else 1.0)}
    return pts, shape


def plan_tree(spec: AttackSpec, ctx: AttackContext, stamps_ns: list[int], start: int, end: int) -> dict:
    """The tree's world x, y (given, or distance/bearing from the target at frame ``start``)."""
    p = spec.params
    info: dict = {}
    ctx.require_pose(spec, "tree (a world-fixed object)")
    if p["x"] is None:
        T = ctx.pose(start, p["frame"])
        h = heading(T) + np.radians(p["bearing"])
        info["x"], info["y"] = (float(T[0, 3] + p["distance"] * np.cos(h)),
                                float(T[1, 3] + p["distance"] * np.sin(h)))
        info["position_from"] = f"distance/bearing from the target at frame {start}"
    else:
        info["x"], info["y"], info["position_from"] = p["x"], p["y"], "given"
    info["pose_source"] = ctx.pose_source_of(spec)
    return info


def apply_tree(pl: AttackPlan, ctx: AttackContext, rng: np.random.Generator, each: FrameLoop) -> None:
    """Draw the tree and its yaw, find the ground under it, add it to every attacked frame."""
    p, info = pl.spec.params, pl.info
    local, shape = tree_cloud(p["points"], p["height"], rng)
    yaw = float(rng.uniform(0, 2 * np.pi))
    x, y = info["x"], info["y"]
    zs, k_used = [], []
    for k in range(pl.start, pl.end):  # ground: the first attacked frames' own points near (x, y)
        f = ctx.read(k)
        T = ctx.pose(k, p["frame"])
        W = transform_points(T, f.points)
        # ground candidates: near (x, y) and clearly below the sensor (not a wall, a car or the rig itself)
        near = np.hypot(W[:, 0] - x, W[:, 1] - y) <= TREE_GROUND_RADIUS
        near &= W[:, 2] < T[2, 3] - 0.5 * p["sensor_height"]
        zs.append(W[near, 2])
        k_used.append(k)
        if sum(len(z) for z in zs) >= 10:
            break
    z_all = np.concatenate(zs) if zs else np.zeros(0)
    if len(z_all) >= 3:
        zg = percentile_ground(z_all)
        info["ground_from"] = (f"{GROUND_PERCENTILE:g}th percentile of {len(z_all)} points within "
                               f"{TREE_GROUND_RADIUS} m (frames {k_used[0]}..{k_used[-1]})")
    else:
        zg = float(ctx.pose(pl.start, p["frame"])[2, 3] - p["sensor_height"])
        info["ground_from"] = f"no points near: sensor height at frame {pl.start} - sensor_height"
    W = local @ rot_z(yaw).T + [x, y, zg]
    info.update({"z": zg, "yaw_deg": float(np.degrees(yaw)), "shape": shape,
                 "world_bbox": [W.min(0).tolist(), W.max(0).tolist()]})
    for k in each(range(pl.start, pl.end)):
        f = ctx.read(k)
        ft = ctx.frame_truth(k, len(f))
        P = transform_points(invert(ctx.pose(k, p["frame"])), W)
        g = append_points(f, P, rng, ctx.period)
        ctx.write(k, g)
        n_new = len(P)
        ctx.rewrite_labels(k, lambda lab, n=n_new: np.concatenate([lab, np.full(n, ATTACK_LABEL, np.int32)]))
        ft.injected = np.concatenate([ft.injected, np.ones(len(P), bool)])
        ctx.mark(k, "tree")
