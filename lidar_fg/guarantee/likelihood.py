"""What one target frame says about its clock offset: :class:`OffsetLikelihood` (a cost curve over
candidate offsets and its summary) and :func:`summarise` (peak, sub-grid refinement, sigma, flags). Every
mode (``frame``, ``continuous``, ``paper``) returns one; see ``docs/similarity.md``."""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from lidar_fg.guarantee.config import TimeConfig
from lidar_fg.guarantee.time_refine import TimeRefinement


@dataclass
class OffsetLikelihood:
    """What one target frame says about its clock offset (``t_true = stamp + offset``).

    ``offsets``/``cost`` is the curve (lower cost = better match); ``log_likelihood`` its normalised
    ``-(cost - min) / temperature``. ``offset`` is the refined peak, ``sigma`` its standard deviation
    (curvature at the peak, times the calibrated ``sigma_scale``). ``informative`` is False when the
    curve is flat (no dynamic points, or nothing changes) or its minimum lies on the edge of the search window
    (``on_edge``: the cost may go on falling outside, so the peak is a bound, not a measurement);
    ``multimodal`` when a second, separated minimum is nearly as deep: the frame's time information is then
    ambiguous and the factor should be robust.
    """

    frame: int
    stamp: float
    variant: str  # "frame" | "continuous"
    offsets: np.ndarray = field(repr=False)
    cost: np.ndarray = field(repr=False)
    offset: float = float("nan")  # refined peak
    offset_grid: float = float("nan")  # best grid candidate
    sigma: float = float("nan")
    informative: bool = False
    on_edge: bool = False  # the minimum is the first or last grid point of the window
    multimodal: bool = False
    contrast: float = 0.0  # median(cost) - min(cost)
    second_offset: float = float("nan")  # the best separated competitor
    n_target: int = 0  # dynamic target points used
    n_reference: int = 0  # reference moving points in view (at the peak)
    sigma_pose: float = 0.0  # part of ``sigma`` (in quadrature) due to the target position's uncertainty
    pose_gradient: np.ndarray | None = field(default=None, repr=False)  # (3,) s/m, map frame: how far the peak moves
    # per metre the frame's points move (``TimeSimilarity.pose_gradient``); with ``position`` (where the sensor was
    # when the curve was evaluated) the graph couples the match to the pose it estimates
    position: np.ndarray | None = field(default=None, repr=False)
    refinement: TimeRefinement | None = field(default=None, repr=False)  # when the refinement was attempted
    seconds: float = 0.0
    reference: str = ""  # the reference that gave the match, with several (guarantee.references); "" with one

    @property
    def t_est(self) -> float:
        return self.stamp + self.offset

    @property
    def variance(self) -> float:
        return self.sigma**2

    def log_likelihood(self, temperature: float | None = None) -> np.ndarray:
        """Curve as an (unnormalised) log-likelihood; the default temperature matches ``sigma``."""
        T = temperature if temperature is not None else self._temperature()
        return -(self.cost - np.nanmin(self.cost)) / T

    def _temperature(self) -> float:
        # cost ~ a (d - d0)^2 near the peak, a = 1 / (2 sigma^2) in log-likelihood units -> T = a_cost / a
        a = self._curvature()
        return max(a * 2 * self.sigma**2, 1e-9) if np.isfinite(a) and np.isfinite(self.sigma) else 1.0

    def _curvature(self) -> float:
        i = int(np.nanargmin(self.cost)) if np.isfinite(self.cost).any() else -1
        return _parabola(self.offsets, self.cost, i)[1] if i >= 0 else float("nan")

    def __repr__(self) -> str:
        flags = ("informative" if self.informative else "flat") + (", multimodal" if self.multimodal else "")
        return (
            f"OffsetLikelihood(frame={self.frame}, {self.variant}, offset={self.offset * 1e3:.1f} ms "
            f"+- {self.sigma * 1e3:.1f} ms, {flags}, contrast={self.contrast:.3f}, "
            f"candidates={len(self.offsets)} in [{self.offsets[0] * 1e3:.0f}, {self.offsets[-1] * 1e3:.0f}] ms, "
            f"dynamic points target={self.n_target} reference={self.n_reference}, {self.seconds * 1e3:.1f} ms)"
            if len(self.offsets)
            else f"OffsetLikelihood(frame={self.frame}, {self.variant}, no candidates)"
        )


def _parabola(x: np.ndarray, y: np.ndarray, i: int) -> tuple[float, float]:
    """Vertex and second-derivative/2 of the parabola through the minimum ``i`` and its neighbours."""
    if i <= 0 or i >= len(x) - 1 or not np.all(np.isfinite(y[i - 1 : i + 2])):
        return float(x[i]), float("nan")
    x0, x1, x2 = x[i - 1 : i + 2]
    y0, y1, y2 = y[i - 1 : i + 2]
    A = np.array([[x0**2, x0, 1], [x1**2, x1, 1], [x2**2, x2, 1]])
    a, b, _ = np.linalg.solve(A, [y0, y1, y2])
    if a <= 0:
        return float(x1), float("nan")
    return float(np.clip(-b / (2 * a), x0, x2)), float(a)


def summarise(
    frame: int,
    stamp: float,
    variant: str,
    offsets: np.ndarray,
    cost: np.ndarray,
    n_ref: np.ndarray,
    n_target: int,
    cfg: TimeConfig,
    seconds: float = 0.0,
) -> OffsetLikelihood:
    """Peak, sub-grid refinement, sigma and flags of a cost curve."""
    out = OffsetLikelihood(frame, stamp, variant, offsets, cost, n_target=n_target, seconds=seconds)
    ok = np.isfinite(cost)
    if ok.sum() < 3:
        return out
    i = int(np.nanargmin(cost))
    cmin, cmed = float(cost[i]), float(np.nanmedian(cost))
    out.contrast = cmed - cmin
    out.offset_grid = float(offsets[i])
    out.n_reference = int(n_ref[i])
    x, a = _parabola(offsets, cost, i)
    out.offset = x
    # sigma from the curvature: the cost is a mean over n points; treat n_eff * cost / (2 s_c) as -log L
    n_eff = max(min(n_target, int(n_ref[i])), 1)
    step = float(np.median(np.diff(offsets))) if len(offsets) > 1 else 0.1
    if np.isfinite(a):
        out.sigma = float(np.sqrt(1.0 / (2 * a * n_eff))) * cfg.sigma_scale
    else:
        out.sigma = step / np.sqrt(12) * cfg.sigma_scale
    out.sigma = max(out.sigma, cfg.sigma_floor_s)
    # competitor: best cost farther than the separation from the peak, and a local minimum
    far = ok & (np.abs(offsets - offsets[i]) > max(cfg.multimodal_separation_s, 1.5 * step))
    loc = np.zeros(len(cost), bool)
    loc[1:-1] = (cost[1:-1] <= cost[:-2]) & (cost[1:-1] <= cost[2:])
    cand = np.flatnonzero(far & loc)
    if len(cand):
        j = cand[np.argmin(cost[cand])]
        out.second_offset = float(offsets[j])
        out.multimodal = bool(cost[j] - cmin < (1 - cfg.multimodal_ratio) * max(out.contrast, 1e-9))
    fin = np.flatnonzero(ok)
    out.on_edge = bool(i in (fin[0], fin[-1]))
    # evidence on both sides: a handful of reference moving points matches some clutter of the target's at some
    # offset (rooftop dev seed 203: 6 reference points gave peaks 110 ms off with 19 ms sigmas)
    out.informative = bool(out.contrast >= cfg.flat_contrast and n_target >= cfg.min_dynamic_points
                           and out.n_reference >= cfg.min_dynamic_points and not out.on_edge)
    return out
