"""``replay``, ``delay``, ``freeze``: older content of the target itself under the current stamps (see
``docs/attacks.md``). One module: the three differ only in which earlier frame each attacked frame shows
(``lag`` / ``delay`` seconds earlier, or always frame ``start``) and share the whole replacement."""

from __future__ import annotations

import numpy as np

from lidar_fg.attacks.context import AttackContext, AttackPlan, FrameLoop
from lidar_fg.attacks.points import renoise
from lidar_fg.attacks.spec import AttackSpec
from lidar_fg.types import Frame


def plan_replay(spec: AttackSpec, ctx: AttackContext, stamps_ns: list[int], start: int, end: int) -> dict:
    """replay / delay: per attacked frame the earlier target frame nearest ``lag`` / ``delay`` s before it."""
    p = spec.params
    info: dict = {}
    lag = p["lag" if spec.kind == "replay" else "delay"]
    key = "lag" if spec.kind == "replay" else "delay"
    s = np.asarray(stamps_ns, np.int64) * 1e-9
    src = []
    for k in range(start, end):
        want = s[k] - lag
        if want < s[0] - 0.5 * ctx.period or k == 0:
            raise spec.error(f"frame {k} (stamp {s[k]:.3f} s) has no target frame {lag} s earlier "
                             f"(the recording starts at {s[0]:.3f} s); use a later start or a smaller {key}",
                             key)
        j = int(np.argmin(np.abs(s[:k] - want)))
        src.append(j)
    info["source_frames"] = src
    info["effective_shift_s"] = [float(s[k] - s[j]) for k, j in zip(range(start, end), src, strict=True)]
    info["effective_shift_frames"] = [k - j for k, j in zip(range(start, end), src, strict=True)]
    return info


def apply_replay(pl: AttackPlan, ctx: AttackContext, rng: np.random.Generator, each: FrameLoop) -> None:
    """replay / delay / freeze: older content of the target itself under the current stamps."""
    kind = pl.spec.kind
    ks = list(range(pl.start, pl.end))
    if kind == "freeze":
        src = [pl.start] * len(ks)
        pl.info["source_frames"] = src[1:]
        pl.info["effective_shift_s"] = [(ctx.stamps_ns[k] - ctx.stamps_ns[pl.start]) * 1e-9 for k in ks[1:]]
    else:
        src = pl.info["source_frames"]
    sigma = pl.spec.params.get("renoise", 0.0)
    cache = {j: (ctx.read(j), float(ctx.time_shift[j])) for j in sorted(set(src))}  # before any write
    source = dict(zip(ks, src, strict=True))
    for k in each(ks[1:] if kind == "freeze" else ks):
        j = source[k]
        f0, shift0 = cache[j]
        f = ctx.read(k)
        ctx.frame_truth(k, len(f))
        g = Frame(renoise(f0.points, sigma, rng), f.stamp_ns, f.scanner, t=f0.t, intensity=f0.intensity,
                  extra=f0.extra, index=k)
        # content time shift: the stamp claims 'now', the content is as old as frame j's (plus j's own shift)
        ctx.replace_content(k, g, kind, (ctx.stamps_ns[k] - ctx.stamps_ns[j]) * 1e-9 + shift0 - ctx.time_shift[k])
