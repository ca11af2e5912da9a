"""Offline estimation: batch Levenberg-Marquardt over a whole sequence, with marginal covariances.

The loop reads like the algorithm:

1. a forward pass of the Kalman clock tracker gates the time matches and finds NTP steps (the same
   decisions the online synchroniser makes), and gives the linearisation point of the offsets;
2. pose guesses: map registration, odometry, GNSS + AHRS, constant velocity (:func:`pose_guess`);
3. every frame's factors from :class:`FactorBuilder` (the one code path shared with online mode);
4. Levenberg-Marquardt, then ``gtsam.Marginals`` for the offset sigma and the 6x6 pose covariance.
"""

from __future__ import annotations

import logging
import time
from collections.abc import Sequence
from dataclasses import dataclass, field

import gtsam
import numpy as np

from lidar_fg.config import Config
from lidar_fg.estimation.clock import ClockConfig, ClockTracker
from lidar_fg.estimation.coupling import single_frame_offset_sigma
from lidar_fg.estimation.estimate import FrameEstimate, frame_status, status_reason
from lidar_fg.estimation.factors import FactorBuilder, FactorConfig, L, O, X, pose_guess
from lidar_fg.estimation.measurements import FrameMeasurements, Navigation
from lidar_fg.geometry import invert
from lidar_fg.types import FrameStatus

log = logging.getLogger(__name__)


@dataclass
class SmootherConfig(Config):
    factors: FactorConfig = field(default_factory=FactorConfig)
    clock: ClockConfig = field(default_factory=ClockConfig)
    max_iterations: int = 100
    relative_error_tol: float = 1e-7
    covariances: bool = True  # marginal covariances (offset sigma, pose covariance) per frame


@dataclass
class SmootherResult:
    frames: list[FrameEstimate]
    rig_offset_sensor: np.ndarray | None  # estimated L(0) when FactorConfig.estimate_rig_offset
    iterations: int
    error_initial: float
    error_final: float
    seconds: dict[str, float]
    n_steps: int  # NTP steps detected by the clock pass

    @property
    def offsets(self) -> np.ndarray:
        return np.array([f.offset for f in self.frames])

    @property
    def offset_sigmas(self) -> np.ndarray:
        return np.array([f.offset_sigma for f in self.frames])

    @property
    def poses(self) -> np.ndarray:
        return np.array([f.T_map_sensor for f in self.frames])

    def __repr__(self) -> str:
        st = [f.status.value for f in self.frames]
        return (f"SmootherResult(frames={len(self.frames)}, ok={st.count('ok')}, iterations={self.iterations}, "
                f"error {self.error_initial:.4g} -> {self.error_final:.4g}, steps={self.n_steps}, "
                f"seconds={ {k: round(v, 3) for k, v in self.seconds.items()} })")


def _dim(key: int) -> int:
    return {"x": 6, "l": 3}.get(chr(gtsam.Symbol(key).chr()).lower(), 1)


def levenberg_marquardt(graph: gtsam.NonlinearFactorGraph, values: gtsam.Values, max_iterations: int = 100,
                        relative_error_tol: float = 1e-7, lam: float = 1e-5) -> tuple[gtsam.Values, int]:
    """Levenberg-Marquardt driven from Python (damping ``lam * I`` as prior Jacobian factors).

    Why not ``gtsam.LevenbergMarquardtOptimizer``: it hands its internal ``Values`` to every Python
    ``CustomFactor`` call, and pybind11 copies a C++-owned ``Values`` on each call (measured ~100 us per call
    at 1,200 variables, growing with the sequence); linearising from Python passes the Python-owned
    object, which is not copied (~20 us per call). Same algorithm, 5-20x faster here.
    """
    ordering = gtsam.Ordering.ColamdNonlinearFactorGraph(graph)
    keys = list(values.keys())
    eyes = {k: np.eye(_dim(k)) for k in keys}
    err = graph.error(values)
    it = 0
    while it < max_iterations:
        it += 1
        lin = graph.linearize(values)
        improved = False
        while lam < 1e10:
            damped = lin.clone()
            sl = np.sqrt(lam)
            for k in keys:
                d = eyes[k]
                damped.add(gtsam.JacobianFactor(k, sl * d, np.zeros(len(d)), gtsam.noiseModel.Unit.Create(len(d))))
            try:
                delta = damped.optimize(ordering)
            except RuntimeError as e:  # nearly indeterminate (badly conditioned) damped system: damp more
                if "Indeterminate" not in str(e):
                    raise
                lam *= 10.0
                continue
            new = values.retract(delta)
            new_err = graph.error(new)
            if new_err <= err:
                improved = True
                break
            lam *= 10.0
        if not improved:
            break
        rel = (err - new_err) / max(err, 1e-300)
        values, err = new, new_err
        lam = max(lam / 10.0, 1e-12)
        if rel < relative_error_tol or err < 1e-12:
            break
    return values, it


class Smoother:
    """Batch smoother over a sequence of :class:`FrameMeasurements` (frames in stamp order)."""

    def __init__(self, cfg: SmootherConfig | None = None, nav: Navigation | None = None,
                 initial_pose: np.ndarray | None = None):
        self.cfg = cfg or SmootherConfig()
        self.nav = nav or Navigation()
        self.builder = FactorBuilder(self.cfg.factors, self.nav)
        self.initial_pose = initial_pose

    def run(self, frames: Sequence[FrameMeasurements]) -> SmootherResult:
        frames = list(frames)
        if not frames:
            raise ValueError("Smoother.run: no frames")
        if any(f.frame != i for i, f in enumerate(frames)):
            raise ValueError("Smoother.run: frames must be numbered 0..N-1 in order")
        cfg, nav, t0 = self.cfg, self.nav, time.perf_counter()

        # 1. clock pass: gate matches, detect steps, offset linearisation point
        tracker = ClockTracker(cfg.clock)
        accept, step, off_guess, drift_guess = [], [], [], []
        for k, m in enumerate(frames):
            tracker.predict(m.stamp)
            if m.has_time_match:
                g = tracker.gate(m.offset_peak, m.offset_sigma)
                accept.append(g.accepted)
                step.append(g.step)
                if g.run_start is not None:
                    # offline the whole consistent run counts: accept its matches, step before its first frame
                    j = k
                    while j > 0 and frames[j - 1].stamp >= g.run_start:
                        j -= 1
                        if frames[j].has_time_match and not accept[j]:
                            accept[j] = True
                            off_guess[j] = tracker.bias - tracker.drift * (m.stamp - frames[j].stamp)
                    if g.step and j < k:
                        step[k], step[j] = False, True
            else:
                tracker.miss(widen=m.offset_on_edge)
                accept.append(False)
                step.append(False)
            off_guess.append(tracker.bias)
            drift_guess.append(tracker.drift)

        # 2. pose guesses
        T_guess: list[np.ndarray] = []
        for k, m in enumerate(frames):
            T_prev = T_guess[-1] if T_guess else None
            motion = invert(T_guess[-2]) @ T_guess[-1] if len(T_guess) >= 2 else None
            T_guess.append(pose_guess(m, nav, off_guess[k], T_prev, motion))
        t_guess = np.array([m.stamp for m in frames]) + np.array(off_guess)
        p_guess = np.array([T[:3, 3] for T in T_guess])
        v_guess = np.gradient(p_guess, t_guess, axis=0) if len(frames) > 1 else np.zeros((1, 3))

        def rig_velocity(t_c: float) -> np.ndarray:
            if nav.track is not None and nav.track.covers(t_c):
                return nav.track.velocity(t_c)
            return np.array([np.interp(t_c, t_guess, v_guess[:, i]) for i in range(3)])

        # 3. factors
        graph, values, used = gtsam.NonlinearFactorGraph(), gtsam.Values(), []
        for k, m in enumerate(frames):
            dt = m.stamp - frames[k - 1].stamp if k else 0.0
            motion = invert(T_guess[k - 1]) @ T_guess[k] if k else None
            ff = self.builder.frame(m, first=k == 0, dt=dt, offset_guess=off_guess[k], drift_guess=drift_guess[k],
                                    T_guess=T_guess[k], T_prev_curr_guess=motion, accept_match=accept[k],
                                    step=step[k], rig_velocity=rig_velocity, initial_pose=self.initial_pose)
            graph.push_back(ff.graph)
            values.insert(ff.values)
            used.append(ff.used)
        if cfg.factors.estimate_rig_offset and any(u["rig"] for u in used):
            graph.add(self.builder.rig_offset_prior())
            values.insertPoint3(L(0), self.builder.rig_offset_sensor)
        t1 = time.perf_counter()

        # 4. optimise
        err0 = graph.error(values)
        result, iterations = levenberg_marquardt(graph, values, cfg.max_iterations, cfg.relative_error_tol)
        t2 = time.perf_counter()
        marg = None
        if cfg.covariances:
            try:
                marg = gtsam.Marginals(graph, result)
            except RuntimeError as e:  # an ill-conditioned graph: estimates stand, sigmas become NaN
                log.warning("smoother: no marginal covariances (%s)", str(e).strip().splitlines()[0])
        out = []
        for k, m in enumerate(frames):
            off_sigma = float(np.sqrt(marg.marginalCovariance(O(k))[0, 0])) if marg else float("nan")
            cov = marg.marginalCovariance(X(k)) if marg else None
            st = frame_status(used[k], m.has_time_match)
            if st != FrameStatus.OK:  # no time evidence of its own: not better than its own registration and GNSS
                off_sigma = float(np.hypot(off_sigma, single_frame_offset_sigma(m, nav, result.atDouble(O(k)),
                                                                                 cfg.factors)))
            out.append(FrameEstimate(m.frame, m.stamp, result.atDouble(O(k)), off_sigma,
                                     result.atPose3(X(k)).matrix(), cov, st, used=used[k],
                                     reason=status_reason(st, m)))
        t3 = time.perf_counter()
        rig_offset = result.atPoint3(L(0)) if result.exists(L(0)) else None
        return SmootherResult(out, rig_offset, iterations, err0, graph.error(result),
                              {"build": t1 - t0, "optimise": t2 - t1, "marginals": t3 - t2}, tracker.n_steps)
