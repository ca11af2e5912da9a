"""``drift``: the points (or the stamps) of the target frames shifted by an amount growing per frame
(see ``docs/attacks.md``)."""

from __future__ import annotations

import numpy as np

from lidar_fg.attacks.context import AttackContext, AttackPlan, FrameLoop
from lidar_fg.attacks.spec import AttackSpec
from lidar_fg.types import Frame


def plan_drift(spec: AttackSpec, ctx: AttackContext, stamps_ns: list[int], start: int, end: int) -> dict:
    """mode=stamps: the shifted stamps (checked to stay increasing; written into ``stamps_ns`` for the
    attacks after this one)."""
    p = spec.params
    info: dict = {}
    if p["mode"] != "stamps":
        return info
    new = list(stamps_ns)
    shifts = []
    for k in range(start, end):
        dns = int(round(p["rate"] * (k - start + 1) * 1e9))
        new[k] = stamps_ns[k] + dns
        shifts.append(dns * 1e-9)
    for k in range(max(start, 1), min(end + 1, ctx.N)):
        if new[k] <= new[k - 1]:
            raise spec.error(f"shifted stamps stop increasing between frames {k - 1} and {k} "
                             f"({new[k - 1]} ns, {new[k]} ns); use a smaller rate or a shorter range", "rate")
    stamps_ns[:] = new
    info["stamp_shift_s"] = shifts
    return info


def apply_drift(pl: AttackPlan, ctx: AttackContext, rng: np.random.Generator, each: FrameLoop) -> None:
    """Shift the points (sensor xy, growing per frame) or rename the frames to shifted stamps."""
    p, info = pl.spec.params, pl.info
    if p["mode"] == "stamps":
        ks = list(range(pl.start, pl.end))
        new = {k: ctx.stamps_ns[k] + int(round(p["rate"] * (k - pl.start + 1) * 1e9)) for k in ks}
        # rename in an order that never lands on a name still in use (stamps stay increasing)
        for k in each(sorted(ks, reverse=p["rate"] > 0)):
            if k not in ctx.ftruth:
                ctx.frame_truth(k, len(ctx.read(k)))
            dns = new[k] - ctx.stamps_ns[k]
            ctx.restamp(k, new[k])
            ctx.mark(k, "drift", dns * 1e-9)
        return
    b = np.radians(p["bearing"])
    shifts = []
    for k in each(range(pl.start, pl.end)):
        f = ctx.read(k)
        ft = ctx.frame_truth(k, len(f))
        s = p["rate"] * (k - pl.start + 1) * np.array([np.cos(b), np.sin(b), 0.0])
        g = Frame(f.points + s, f.stamp_ns, f.scanner, t=f.t, intensity=f.intensity, extra=f.extra, index=k)
        ctx.write(k, g)
        ft.injected = np.ones(len(g), bool)
        shifts.append(s.tolist())
        ctx.mark(k, "drift")
    info["shift_sensor"] = shifts
