"""``relocate``: the target's content moved by a rigid transform, or another dataset's target frames
(see ``docs/attacks.md``)."""

from __future__ import annotations

from pathlib import Path

import numpy as np

from lidar_fg.attacks.context import AttackContext, AttackPlan, FrameLoop
from lidar_fg.attacks.points import conform
from lidar_fg.attacks.spec import AttackSpec
from lidar_fg.errors import InputError
from lidar_fg.geometry import make_T, rot_z, transform_points
from lidar_fg.io.dataset import load_dataset
from lidar_fg.types import Frame


def plan_relocate(spec: AttackSpec, ctx: AttackContext, stamps_ns: list[int], start: int, end: int) -> dict:
    """The source frames of another dataset (cycled), or the rigid transform ``T_fake_true``."""
    p = spec.params
    info: dict = {}
    if p["source"] is not None:
        src = Path(p["source"])
        try:
            sds = load_dataset(src)
            n = len(sds.target)
        except InputError as e:
            raise spec.error(f"cannot read the source dataset: {e}", "source") from None
        if n == 0:
            raise spec.error(f"the source dataset {src} has no target frames", "source")
        info["source_target"] = sds.target.name
        info["source_frames"] = [(k - start) % n for k in range(start, end)]
    else:
        A = make_T(rot_z(np.radians(p["yaw"])), [p["shift"], 0.0, 0.0])
        info["T_fake_true"] = A.tolist()
    return info


def apply_relocate(pl: AttackPlan, ctx: AttackContext, rng: np.random.Generator, each: FrameLoop) -> None:
    """Move the target's content by a rigid transform, or replace it by another dataset's frames."""
    p, info = pl.spec.params, pl.info
    if p["source"] is None:
        A = np.asarray(info["T_fake_true"])
        for k in each(range(pl.start, pl.end)):
            f = ctx.read(k)
            ft = ctx.frame_truth(k, len(f))
            g = Frame(transform_points(A, f.points), f.stamp_ns, f.scanner, t=f.t, intensity=f.intensity,
                      extra=f.extra, index=k)
            ctx.write(k, g)
            ft.injected = np.ones(len(g), bool)
            ctx.mark(k, "relocate")
        return
    src = load_dataset(p["source"]).target
    source = dict(zip(range(pl.start, pl.end), info["source_frames"], strict=True))
    for k in each(range(pl.start, pl.end)):
        j = source[k]
        f = ctx.read(k)
        ctx.frame_truth(k, len(f))
        ctx.replace_content(k, conform(src[j], f, rng, ctx.period), "relocate", 0.0)
