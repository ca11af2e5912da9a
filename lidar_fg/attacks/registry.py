"""The attack kinds: per kind its parameters, its planner (checks against the dataset before anything is
written) and its applier (see ``docs/attacks.md``)."""

from __future__ import annotations

from collections.abc import Callable, Mapping
from dataclasses import dataclass

import numpy as np

from lidar_fg.attacks import drift, fake_object, relocate, removal, replay, tree
from lidar_fg.attacks.context import AttackContext, AttackPlan, FrameLoop
from lidar_fg.attacks.spec import ATTACK_KINDS, PARAMETERS, AttackSpec, Param

#: ``(spec, ctx, stamps_ns, start, end) -> info``: resolved values known before the points are read; may
#: raise the spec's error; a kind that moves stamps writes them into ``stamps_ns`` (the later attacks see them)
Planner = Callable[[AttackSpec, AttackContext, list[int], int, int], dict]
#: ``(plan, ctx, rng, each)``: edits the frames through ``ctx`` and adds what it resolved to ``plan.info``
Applier = Callable[[AttackPlan, AttackContext, np.random.Generator, FrameLoop], None]


@dataclass(frozen=True)
class AttackKind:
    """One attack kind: its parameters (besides start/end), planner (None: nothing to resolve) and applier."""

    parameters: Mapping[str, Param]
    plan: Planner | None
    apply: Applier


KINDS: dict[str, AttackKind] = {
    "tree": AttackKind(PARAMETERS["tree"], tree.plan_tree, tree.apply_tree),
    "fake_object": AttackKind(PARAMETERS["fake_object"], None, fake_object.apply_fake_object),
    "removal": AttackKind(PARAMETERS["removal"], removal.plan_removal, removal.apply_removal),
    "replay": AttackKind(PARAMETERS["replay"], replay.plan_replay, replay.apply_replay),
    "delay": AttackKind(PARAMETERS["delay"], replay.plan_replay, replay.apply_replay),
    "freeze": AttackKind(PARAMETERS["freeze"], None, replay.apply_replay),
    "drift": AttackKind(PARAMETERS["drift"], drift.plan_drift, drift.apply_drift),
    "relocate": AttackKind(PARAMETERS["relocate"], relocate.plan_relocate, relocate.apply_relocate),
}
assert tuple(KINDS) == ATTACK_KINDS
