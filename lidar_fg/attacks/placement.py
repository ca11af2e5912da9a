"""Attack positions in a real scene: where the reference LiDAR sees through an object placed at a
distance / bearing from a fixed target, and whether an injector put it on the reference's ground
(``docs/integrity_real.md``). Frames: ``top`` = the reference's sensor frame (the world of a 1-frame dataset
whose reference has the identity pose); ``T_top_target`` is the target's extrinsic."""

from __future__ import annotations

from pathlib import Path

import numpy as np
from scipy.spatial import cKDTree

from lidar_fg.attacks.points import percentile_ground
from lidar_fg.geometry import heading
from lidar_fg.io.truth import read_truth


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
    """The top's ground at (x, y): the injectors' ground percentile (10th) of its points' z within ``radius``
    (NaN: fewer than 3)."""
    near = np.hypot(points_top[:, 0] - x, points_top[:, 1] - y) <= radius
    return percentile_ground(points_top[near, 2]) if near.sum() >= 3 else float("nan")


def column_visibility(top: np.ndarray, x: float, y: float, z_ground: float, height: float, radius: float) -> float:
    """How much of an object's cylinder (``radius``; 0.5 m .. ``height`` above the ground) the top sees
    through: the mean of :func:`top_visibility` over its sample points, 0 for samples no top ray reaches."""
    zs = np.arange(0.5, height + 1e-9, 0.5)
    a = np.radians(np.arange(0, 360, 45))
    ring = np.column_stack([np.cos(a), np.sin(a)]) * radius
    Q = np.array([[x + dx, y + dy, z_ground + z] for z in zs for dx, dy in [(0.0, 0.0), *ring]])
    v = top_visibility(top, Q)
    return float(np.nansum(v) / len(v))


def position_xy(T_top_target: np.ndarray, distance: float, bearing_deg: float) -> tuple[float, float]:
    """World (top-frame) xy at ``distance``/``bearing`` from the target, as the attack injectors place it."""
    h = heading(T_top_target) + np.radians(bearing_deg)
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
