"""Paper stage d: position guarantee (G-ICP against the reference base map, frame-to-frame relative poses)
and time guarantee (spatiotemporal similarity of the dynamic part of the scene -> a likelihood over the
target's clock offset). See ``docs/similarity.md``.

    map_cloud = prepare_map(ref, cfg)                                  # once
    pose = register_target_frame(map_cloud, frame, T_map_sensor_init, cfg, twist)
    rel = register_relative(prev_pose, pose, cfg)                       # T_prev_curr + information
    sim = TimeSimilarity(ref, cfg, rig_track_ids=init.rig.track_ids)
    lik = sim.offset_likelihood(pose)                                   # OffsetLikelihood

Modules:

* ``config``: :class:`PoseConfig`, :class:`TimeConfig`, :class:`SimilarityConfig` (``SyncConfig.similarity``).
* ``deskew``: constant-velocity twists from poses, deskewing a sweep, pushing dynamic points back from
  their scanner.
* ``position``: :class:`TargetPose`, registration against the base map (with solution remapping) and
  frame-to-frame relative poses.
* ``likelihood``: :class:`OffsetLikelihood` and :func:`summarise` (the output of every mode).
* ``time_similarity``: :class:`TimeSimilarity` (``frame`` and ``continuous`` variants) and the
  :class:`PersistenceFilter`.
* ``paper``: the paper's baseline, :class:`PaperTimeGuarantee` (smallest G-ICP RMSE over reference frames).
* ``sequence``: :func:`run_sequence` over a target recording -> :class:`SequenceResult`; :func:`nearest_frame`.

Evaluation against the simulator's truth is in :mod:`lidar_fg.metrics.guarantee`.
"""

from lidar_fg.guarantee.config import PoseConfig, SimilarityConfig, TimeConfig
from lidar_fg.guarantee.deskew import deskew, push_back, twist_between, twists_from_poses
from lidar_fg.guarantee.likelihood import OffsetLikelihood, summarise
from lidar_fg.guarantee.paper import PaperConfig, PaperTimeGuarantee
from lidar_fg.guarantee.position import (
    TargetPose,
    prepare_map,
    register_relative,
    register_target_frame,
    remap_degenerate,
)
from lidar_fg.guarantee.sequence import SequenceResult, nearest_frame, run_sequence
from lidar_fg.guarantee.time_similarity import PersistenceFilter, TimeSimilarity

__all__ = [
    "OffsetLikelihood",
    "PaperConfig",
    "PaperTimeGuarantee",
    "PersistenceFilter",
    "PoseConfig",
    "SequenceResult",
    "SimilarityConfig",
    "TargetPose",
    "TimeConfig",
    "TimeSimilarity",
    "deskew",
    "nearest_frame",
    "prepare_map",
    "push_back",
    "register_relative",
    "register_target_frame",
    "remap_degenerate",
    "run_sequence",
    "summarise",
    "twist_between",
    "twists_from_poses",
]
