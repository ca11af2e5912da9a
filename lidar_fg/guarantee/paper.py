"""The paper's time guarantee (seed paper, section d) as the ``paper`` baseline: G-ICP of the
position-guaranteed target frame against every reference frame in the search window (the whole
reference frame in the map frame), pick the reference frame with the smallest G-ICP RMSE and assign its
time. The output is an :class:`~lidar_fg.guarantee.likelihood.OffsetLikelihood` of variant ``paper`` (curve = RMSE
per candidate frame, offset = the chosen frame's time minus the stamp), so that both modes are evaluated
by the same function (``lidar_fg.metrics.guarantee``); see ``docs/similarity.md``.
"""

from __future__ import annotations

import time
from dataclasses import dataclass, field

import numpy as np

from lidar_fg.config import Config
from lidar_fg.guarantee.likelihood import OffsetLikelihood
from lidar_fg.guarantee.position import TargetPose
from lidar_fg.pipeline.run import ReferenceModel
from lidar_fg.registration import PreparedCloud, RegistrationConfig, prepare, register


@dataclass
class PaperConfig(Config):
    """The paper baseline: G-ICP against every reference frame in the search window."""

    registration: RegistrationConfig = field(
        default_factory=lambda: RegistrationConfig(voxel_size=0.2, max_correspondence_distance=1.0, max_iterations=20)
    )
    window_s: float = 0.6  # candidates: reference frames with times in stamp +- window_s


class PaperTimeGuarantee:
    """Discrete assignment by the smallest G-ICP residual; reference frames are prepared once (cached)."""

    def __init__(self, ref: ReferenceModel, cfg: PaperConfig | None = None):
        self.ref = ref
        self.cfg = cfg or PaperConfig()
        self._cache: dict[int, PreparedCloud] = {}

    def _prepared(self, k: int) -> PreparedCloud:
        if k not in self._cache:
            self._cache[k] = prepare(self.ref.frames[k].points, self.cfg.registration)
        return self._cache[k]

    def assign(
        self, pose: TargetPose, window: tuple[float, float] | None = None, frames: np.ndarray | None = None
    ) -> OffsetLikelihood:
        """Choose among the reference frames in ``window`` (offsets relative to the stamp), or among the
        given reference frame indices ``frames`` (Figure 15: every k-th frame)."""
        t0 = time.perf_counter()
        cfg = self.cfg
        lo, hi = window if window is not None else (-cfg.window_s, cfg.window_s)
        times = self.ref.times
        ks = np.flatnonzero((times - pose.stamp >= lo) & (times - pose.stamp <= hi))
        if frames is not None:
            ks = np.intersect1d(ks, frames)
        src = prepare(pose.points_sensor, cfg.registration)
        rmse = np.full(len(ks), np.nan)
        for i, k in enumerate(ks):
            res = register(self._prepared(int(k)), src, pose.T_map_sensor, cfg.registration)
            rmse[i] = res.inlier_rmse if res.num_inliers >= cfg.registration.min_inliers else np.nan
        offsets = times[ks] - pose.stamp
        out = OffsetLikelihood(pose.frame, pose.stamp, "paper", offsets, rmse, n_target=len(pose.points_sensor))
        if np.isfinite(rmse).any():
            i = int(np.nanargmin(rmse))
            out.offset = out.offset_grid = float(offsets[i])
            out.sigma = 0.1 / np.sqrt(12)  # frame quantisation, the paper's resolution
            out.contrast = float(np.nanmedian(rmse) - rmse[i])
            out.informative = True
        out.seconds = time.perf_counter() - t0
        return out
