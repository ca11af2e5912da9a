"""``removal``: the points of an actor (truth/labels) or inside a sphere removed from the target frames
(see ``docs/attacks.md``)."""

from __future__ import annotations

from collections import Counter

import numpy as np

from lidar_fg.attacks.context import AttackContext, AttackPlan, FrameLoop
from lidar_fg.attacks.spec import AttackSpec
from lidar_fg.geometry import transform_points

#: actor kinds ``removal: actor=auto`` prefers: moving people first (the reference sees them as moving
#: objects), then people standing or sitting still
MOVING_PEDESTRIANS = ("pedestrian", "runner", "jumper")
PEDESTRIAN_LIKE = (*MOVING_PEDESTRIANS, "standing", "sitting")


def plan_removal(spec: AttackSpec, ctx: AttackContext, stamps_ns: list[int], start: int, end: int) -> dict:
    """The sphere mode, or the actor removed (given or chosen, checked against the labels)."""
    p = spec.params
    info: dict = {}
    if p["x"] is not None:
        ctx.require_pose(spec, "removal at world x,y,z")
        info["mode"], info["actor"] = "sphere", None
        info["pose_source"] = ctx.pose_source_of(spec)
    else:
        info.update(_choose_actor(spec, ctx, start, end))
    return info


def _choose_actor(spec: AttackSpec, ctx: AttackContext, start: int, end: int) -> dict:
    p = spec.params
    hint = "on data without truth/labels give the sphere x,y,z (world) and radius instead"
    if not ctx.labels_dir.is_dir():
        raise spec.error(f"removal of an actor needs per-point labels in {ctx.labels_dir}; {hint}", "actor")
    counts: Counter = Counter()
    per_frame = []
    for k in range(start, end):
        lab = ctx.labels(k)
        if lab is None:
            raise spec.error(f"no labels for target frame {k} ({ctx.labels_dir / f'{ctx.stamps_ns[k]}.npz'}); "
                             f"{hint}", "actor")
        ids, n = np.unique(lab[lab > 0], return_counts=True)
        per_frame.append(dict(zip(ids.tolist(), n.tolist(), strict=True)))
        counts.update(per_frame[-1])
    kinds: dict[int, str] = {}
    rig_id = -1
    ap = ctx.truth_dir / "actors.npz"
    if ap.is_file():
        with np.load(ap) as d:
            kinds = dict(zip(d["ids"].tolist(), [str(x) for x in d["kind"]], strict=True))
            rig_id = int(d["rig_id"])
    ref_counts: Counter = Counter()
    if ctx.ref_name and ctx.t_true is not None and ctx.ref_stamps_ns:
        t0, t1 = ctx.t_true[start], ctx.t_true[end - 1] + ctx.period
        for s in ctx.ref_stamps_ns:
            if t0 - 1e-6 <= s * 1e-9 <= t1:
                lab = ctx.label_file(ctx.ref_name, s)
                if lab is not None:
                    ids, n = np.unique(lab[lab > 0], return_counts=True)
                    ref_counts.update(dict(zip(ids.tolist(), n.tolist(), strict=True)))
    if p["actor"] == "auto":
        cands = [a for a in counts if a != rig_id]
        if not cands:
            raise spec.error(f"no actor has target points in frames {start}..{end - 1}; {hint}", "actor")
        actor = max(
            cands,
            key=lambda a: (
                kinds.get(a, "") in MOVING_PEDESTRIANS,
                kinds.get(a, "") in PEDESTRIAN_LIKE,
                ref_counts[a] > 0,
                counts[a],
                -a,
            ),
        )
    else:
        actor = int(p["actor"])
        if kinds and actor not in kinds:
            raise spec.error(f"no actor {actor} in truth/actors.npz (ids {sorted(kinds)})", "actor")
        if actor == rig_id:
            raise spec.error(f"actor {actor} is the rig carrying the target, which the target never sees", "actor")
        if counts[actor] == 0:
            raise spec.error(f"actor {actor} has no target points in frames {start}..{end - 1}", "actor")
    return {"mode": "actor", "actor": int(actor), "actor_kind": kinds.get(actor),
            "actor_target_points": int(counts[actor]), "actor_reference_points": int(ref_counts[actor]),
            "chosen": p["actor"] == "auto"}


def apply_removal(pl: AttackPlan, ctx: AttackContext, rng: np.random.Generator, each: FrameLoop) -> None:
    """Drop the actor's points (or those inside the sphere) from every attacked frame."""
    p, info = pl.spec.params, pl.info
    removed_counts = []
    for k in each(range(pl.start, pl.end)):
        f = ctx.read(k)
        ft = ctx.frame_truth(k, len(f))
        lab = ctx.labels(k)
        if info["mode"] == "actor":
            mask = lab == info["actor"]
        else:
            W = transform_points(ctx.pose(k, p["frame"]), f.points)
            mask = np.linalg.norm(W - [p["x"], p["y"], p["z"]], axis=1) <= p["radius"]
        keep = ~mask
        ctx.write(k, f.select(keep))
        if lab is not None:
            ctx.write_labels(k, lab.astype(np.int32)[keep])
        ft.removed = np.concatenate([ft.removed, f.points[mask & ~ft.injected]])
        ft.injected = ft.injected[keep]
        removed_counts.append(int(mask.sum()))
        ctx.mark(k, "removal")
    info["n_removed"] = removed_counts
