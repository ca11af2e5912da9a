"""Bird's-eye and side-view preview PNG of one reference sweep and one target sweep (matplotlib Agg)."""

from __future__ import annotations

from collections.abc import Callable
from pathlib import Path

import numpy as np

from lidar_fg.sim.raycast import SweepResult
from lidar_fg.sim.scenarios import Scenario


def _world_points(res: SweepResult, T_at: Callable[[np.ndarray], np.ndarray] | np.ndarray, t0: float) -> np.ndarray:
    if callable(T_at):
        T = T_at(t0 + res.t)
        return np.einsum("nij,nj->ni", T[:, :3, :3], res.points) + T[:, :3, 3]
    return res.points @ T_at[:3, :3].T + T_at[:3, 3]


def save_preview(path: Path, scn: Scenario, T_world_local: np.ndarray, T_world_ref: np.ndarray,
                 T_world_target: Callable[[np.ndarray], np.ndarray], sweeps: dict[str, tuple[float, SweepResult]],
                 t_begin: float, title: str = "") -> Path:
    """Points in world coordinates relative to the local origin (E - E0, N - N0); actors coloured by id."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    E0 = T_world_local[:3, 3]
    fig, axes = plt.subplots(1, 2, figsize=(16, 8), gridspec_kw={"width_ratios": [1.4, 1]})
    cmap = plt.get_cmap("tab20")
    rig_id = scn.rig.id if scn.rig is not None else -1
    for role, (t0, res) in sweeps.items():
        pts = _world_points(res, T_world_ref if role == "reference" else T_world_target, t0) - E0
        static = res.label == 0
        base = "0.55" if role == "reference" else "tab:cyan"
        for ax, (i, j) in zip(axes, ((0, 1), (0, 2)), strict=True):
            ax.scatter(pts[static, i], pts[static, j], s=0.15, c=base, alpha=0.5, linewidths=0,
                       label=f"{role} static ({static.sum()} pts)" if ax is axes[0] else None)
            dyn = ~static
            colors = np.where((res.label[dyn] == rig_id)[:, None], np.array([[1.0, 0, 0, 1]]),
                              cmap((res.label[dyn] % 20) / 20.0))
            ax.scatter(pts[dyn, i], pts[dyn, j], s=2.0 if role == "reference" else 1.0, c=colors, linewidths=0,
                       marker="o" if role == "reference" else "s")
    tau = np.linspace(0, (max(t for t, _ in sweeps.values()) - t_begin) * 2 + 1, 200) if sweeps else np.zeros(1)
    Tt = T_world_target(t_begin + tau)
    axes[0].plot(Tt[:, 0, 3] - E0[0], Tt[:, 1, 3] - E0[1], "r-", lw=0.8, label="target trajectory")
    for T, name, c in ((T_world_ref, "reference", "k"), (Tt[len(Tt) // 2], "target", "r")):
        p = T[:3, 3] - E0
        f = T[:3, 0] * 3
        axes[0].annotate("", p[:2] + f[:2], p[:2], arrowprops={"arrowstyle": "->", "color": c})
        axes[0].plot(*p[:2], "^", color=c, ms=8, label=f"{name} scanner")
    axes[0].set_aspect("equal")
    axes[0].set_xlabel("E - E0 (m)")
    axes[0].set_ylabel("N - N0 (m)")
    leg = axes[0].legend(loc="upper right", fontsize=8)
    for h in leg.legend_handles:
        if hasattr(h, "set_sizes"):
            h.set_sizes([20])
    axes[0].set_title(f"{title}: bird's-eye view (actors coloured, rig red)")
    axes[1].set_xlabel("E - E0 (m)")
    axes[1].set_ylabel("height - H0 (m)")
    axes[1].set_title("side view")
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path
