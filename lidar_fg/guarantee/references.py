"""Time matches against several references at once (a dataset with more than one reference scanner).

Every reference model lives in one map frame (:func:`~lidar_fg.pipeline.run.build_reference_models`). Each
scores a registered target frame with its own moving objects, only where it observes (its region) and only
with the points no reference's static map explains; a reference that does not see the target's surroundings
gives an uninformative curve. The frame's match is the informative one of the reference that sees the most of
the frame's dynamic points, unless two references contradict each other; so a target that drives from one
reference's coverage into another's keeps one clock: its variables are the same, only the reference that times
it changes. Frames no reference covers stay uninformative (``unverifiable``).
"""

from __future__ import annotations

import dataclasses

import numpy as np

from lidar_fg.guarantee.config import TimeConfig
from lidar_fg.guarantee.likelihood import OffsetLikelihood
from lidar_fg.guarantee.position import Placement, TargetPose
from lidar_fg.guarantee.time_similarity import TimeSimilarity
from lidar_fg.pipeline.run import ReferenceModel

#: two references' informative matches of one frame farther apart than this many combined sigmas contradict each
#: other: the frame gets no time match (one reference is wrong, and nothing says which)
CONFLICT_SIGMAS = 3.0


class MultiSimilarity:
    """:class:`TimeSimilarity` over a model and its neighbours, with the interface the sync loops use."""

    def __init__(self, ref: ReferenceModel, cfg: TimeConfig | None = None,
                 rig_track_ids: list[list[int] | None] | None = None):
        refs = ref.all_references
        ids = list(rig_track_ids or []) + [None] * (len(refs) - len(rig_track_ids or []))
        self.sims = [TimeSimilarity(r, cfg, i) for r, i in zip(refs, ids, strict=False)]
        for s in self.sims:  # a target point any reference maps as static is static for all of them
            s.other_maps = [r.basemap for r in refs if r is not s.ref]
        self.names = [r.name for r in refs]

    def observe(self, pose: TargetPose) -> None:
        for s in self.sims:
            s.observe(pose)

    def forget_before(self, frame: int) -> None:
        for s in self.sims:
            s.forget_before(frame)

    def curve(self, pose: TargetPose, variant: str = "continuous", window: tuple[float, float] | None = None,
              frames: np.ndarray | None = None, placement: Placement | None = None) -> OffsetLikelihood:
        """Each reference's curve (``frames``: indices of the first reference's sweeps, the others use all). The
        frame's match is that of the reference seeing the most of its dynamic points (not the sharpest, which
        would favour matches whose sigma came out too small); none when informative matches contradict each other
        (:data:`CONFLICT_SIGMAS`)."""
        liks = [s.curve(pose, variant, window, frames if i == 0 else None, placement) for i, s in enumerate(self.sims)]
        good = [i for i, lk in enumerate(liks) if lk.informative]
        pool = good or range(len(liks))
        best = max(pool, key=lambda i: (liks[i].n_target, -liks[i].sigma if np.isfinite(liks[i].sigma) else -np.inf))
        out = dataclasses.replace(liks[best], reference=self.names[best])
        out.seconds = sum(lk.seconds for lk in liks)
        for i in good:
            if i != best and abs(liks[i].offset - out.offset) > CONFLICT_SIGMAS * np.hypot(liks[i].sigma, out.sigma):
                out.informative, out.multimodal = False, True  # the references disagree: no time match
                out.second_offset = liks[i].offset
                break
        return out


def time_similarity(ref: ReferenceModel, cfg: TimeConfig | None = None, rig_track_ids: list[int] | None = None,
                    neighbour_rig_ids: list[list[int] | None] | None = None) -> TimeSimilarity | MultiSimilarity:
    """A :class:`TimeSimilarity` for one reference, a :class:`MultiSimilarity` when ``ref`` has neighbours
    (``neighbour_rig_ids``: per neighbour, its track ids of the target's rig)."""
    if not ref.neighbours:
        return TimeSimilarity(ref, cfg, rig_track_ids)
    return MultiSimilarity(ref, cfg, [rig_track_ids, *(neighbour_rig_ids or [])])
