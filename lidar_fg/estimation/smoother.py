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
from dataclasses import dataclass, field, replace

import gtsam
import numpy as np

from lidar_fg.config import Config
from lidar_fg.estimation.clock import ClockConfig, ClockTracker
from lidar_fg.estimation.coupling import single_frame_offset_sigma
from lidar_fg.estimation.estimate import (
    AlternativeClock,
    FrameEstimate,
    alternative_clock,
    frame_status,
    status_reason,
    timed_by_the_map,
)
from lidar_fg.estimation.factors import B, FactorBuilder, FactorConfig, L, O, X, pose_guess
from lidar_fg.estimation.measurements import FrameMeasurements, Navigation
from lidar_fg.estimation.scale import variance_factor
from lidar_fg.geometry import invert
from lidar_fg.guarantee.position import position_covariance
from lidar_fg.types import FrameStatus

log = logging.getLogger(__name__)


@dataclass
class SmootherConfig(Config):
    factors: FactorConfig = field(default_factory=FactorConfig)
    clock: ClockConfig = field(default_factory=ClockConfig)
    max_iterations: int = 100
    relative_error_tol: float = 1e-7
    covariances: bool = True  # marginal covariances (offset sigma, pose covariance) per frame
    rescale_matches: bool = True  # solve again with the time matches' sigmas x their a posteriori scale when > 1
    ambiguity_check: bool = True  # the gate's rejected time matches agreeing on a second clock widen every sigma
    # and make the ok frames unverifiable (Smoother._rejected_alternative)
    ambiguity_min_matches: int = 3
    ambiguity_min_share: float = 0.2  # of the informative matches
    systematic_from_data: bool = False  # solve again with a segment's shared match error S(j) as large as the
    # matches' disagreement with the clock the rest of the evidence gives, where that exceeds both their sigmas. Off:
    # it cannot tell which side errs and follows the match-free clock; evaluation seeds (7a2978f, on): street 1002
    # 12.2 -> 9.2 ms but rooftop 1002 / 1003 14.0 / 11.9 -> 50.5 / 53.0 ms (benchmarks/results/
    # generality_7a2978f_systematic_tried); street development seed 206 18.7 -> 6.3 ms


@dataclass
class SmootherResult:
    frames: list[FrameEstimate]
    rig_offset_sensor: np.ndarray | None  # estimated L(0) when FactorConfig.estimate_rig_offset
    iterations: int
    error_initial: float
    error_final: float
    seconds: dict[str, float]
    n_steps: int  # NTP steps detected by the clock pass
    match_scale: float = 1.0  # a posteriori scale of the time matches' sigmas (>= 1; applied when rescale_matches)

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
    tangent = values.zeroVectors()  # each variable's tangent dimension (Pose3 6, Point3 3, double 1)
    eyes = {k: np.eye(len(tangent.at(k))) for k in keys}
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


MIN_SCALED_EIGENVALUE = 1e-12  # of the largest: below, the weakest direction's variance is not known to a few %


class DenseMarginals:
    """Marginal covariances from the dense information matrix, scaled to a unit diagonal before it is inverted.

    Why: ``gtsam.Marginals`` (sparse Cholesky) refuses a graph whose information spans more than double precision,
    e.g. a run without any clock evidence, where the offset's level and its drift rest on their priors (information
    1e-5 in ppm units) beside the bias process (1e9): rooftop development seed 18. Scaled, the same matrix inverts.
    Only for graphs up to :attr:`MAX_DIM` tangent dimensions (the dense inverse is cubic)."""

    MAX_DIM = 4000  # 128 MB per dense matrix

    def __init__(self, cov: np.ndarray, slices: dict[int, slice]):
        self._cov, self._slices = cov, slices

    @classmethod
    def of(cls, graph: gtsam.NonlinearFactorGraph, values: gtsam.Values) -> DenseMarginals | None:
        keys = list(values.keys())
        tangent = values.zeroVectors()
        dims = [len(tangent.at(k)) for k in keys]
        if sum(dims) > cls.MAX_DIM:
            return None
        ordering = gtsam.Ordering()
        for k in keys:
            ordering.push_back(k)
        H, _ = graph.linearize(values).hessian(ordering)
        if H.shape[0] != sum(dims):  # a variable without any factor: the slices would shift
            return None
        d = np.sqrt(np.clip(np.diag(H), 1e-300, None))
        w, V = np.linalg.eigh(H / np.outer(d, d))
        del H
        if not np.all(np.isfinite(w)) or w.min() <= w.max() * MIN_SCALED_EIGENVALUE:
            return None
        cov = (V / w) @ V.T
        del V
        cov /= np.outer(d, d)
        log.info("smoother: marginals from the dense information (scaled condition %.1e; gtsam's sparse Cholesky "
                 "refused it)", w.max() / w.min())
        ends = np.cumsum(dims)
        return cls(cov, {k: slice(int(e - n), int(e)) for k, n, e in zip(keys, dims, ends, strict=True)})

    def marginalCovariance(self, key: int) -> np.ndarray:  # noqa: N802 (gtsam.Marginals' name)
        s = self._slices[key]
        return self._cov[s, s].copy()  # a copy: a view would keep the whole dense matrix alive


def marginals(graph: gtsam.NonlinearFactorGraph, values: gtsam.Values) -> gtsam.Marginals | DenseMarginals | None:
    """``gtsam.Marginals``; when its sparse Cholesky refuses the graph, :class:`DenseMarginals`; None when neither
    can."""
    try:
        return gtsam.Marginals(graph, values)
    except RuntimeError:
        return DenseMarginals.of(graph, values)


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
        cfg, nav = self.cfg, self.nav

        # 1.-4. clock pass, pose guesses, factors and Levenberg-Marquardt; once more with every time match's sigma x
        # the matches' a posteriori scale when they scatter about the smoothed clock more than their sigmas say. The
        # clock pass's verdicts stand: gated again with larger sigmas, a run of wrong matches looked consistent and
        # made a spurious step (rooftop seed 1, 40 frames: 49 ms off, 25 frames confidently wrong)
        t1 = time.perf_counter()
        lin = self._linearisation(frames)
        graph, values, result, used, iterations = self._solve(frames, *lin)
        scale = self._match_scale(frames, result, used, lin[-1].n_steps)
        if cfg.rescale_matches and scale > 1.0:
            log.info("smoother: time matches scatter %.2fx their sigmas about the smoothed clock; sigmas scaled", scale)
            frames = [replace(m, offset_sigma=m.offset_sigma * scale) if m.has_time_match else m for m in frames]
            graph, values, result, used, more = self._solve(frames, *lin)  # the clock pass's verdicts stand
            iterations += more
        systematic = self._systematic_from_separation(frames, lin) if cfg.systematic_from_data else {}
        if systematic:
            log.info("smoother: the time matches of %d segment(s) disagree with the clock the other evidence gives "
                     "beyond their sigmas; their shared error S(j) widened to %s ms", len(systematic),
                     ", ".join(f"{1e3 * s:.1f}" for s in systematic.values()))
            graph, values, result, used, more = self._solve(frames, *lin, systematic_sigma=systematic)
            iterations += more
        tracker = lin[-1]
        err0 = graph.error(values)
        alternative = self._rejected_alternative(frames, lin, used, result) if cfg.ambiguity_check else None
        if alternative is not None:
            log.warning("smoother: %s", alternative.describe())
        t2 = time.perf_counter()
        marg = marginals(graph, result) if cfg.covariances else None
        if cfg.covariances and marg is None:
            log.warning("smoother: no marginal covariances (an ill-conditioned graph; sigmas are NaN)")
        out = []
        for k, m in enumerate(frames):
            off_sigma = float(np.sqrt(marg.marginalCovariance(O(k))[0, 0])) if marg else float("nan")
            cov = marg.marginalCovariance(X(k)) if marg else None
            st = frame_status(used[k], m.has_time_match)
            if timed_by_the_map(used[k]):  # not better than its own registration and GNSS (M(j) does not say all
                # of it: the trajectory's shape still ties a shared translation to the clock)
                off_sigma = max(off_sigma, single_frame_offset_sigma(m, nav, result.atDouble(O(k)), cfg.factors))
            reason = status_reason(st, m)
            if alternative is not None:
                off_sigma = float(np.hypot(off_sigma, alternative.sigma))
                if st == FrameStatus.OK:
                    st, reason = FrameStatus.UNVERIFIABLE, alternative.describe()
            out.append(FrameEstimate(m.frame, m.stamp, result.atDouble(O(k)), off_sigma,
                                     result.atPose3(X(k)).matrix(), cov, st, used=used[k], reason=reason))
        t3 = time.perf_counter()
        rig_offset = result.atPoint3(L(0)) if result.exists(L(0)) else None
        return SmootherResult(out, rig_offset, iterations, err0, graph.error(result),
                              {"build_and_optimise": t2 - t1, "marginals": t3 - t2}, tracker.n_steps, scale)

    def _linearisation(self, frames: list[FrameMeasurements]):
        """Steps 1-2: the clock pass (gate verdicts, steps, offset and drift guesses), the pose guesses and the rig
        velocity; the tracker last."""
        cfg, nav = self.cfg, self.nav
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

        return accept, step, off_guess, drift_guess, T_guess, rig_velocity, tracker

    def _solve(self, frames, accept, step, off_guess, drift_guess, T_guess, rig_velocity, _tracker,
               systematic_sigma: dict[int, float] | None = None):
        """Every frame's factors (:class:`FactorBuilder`), then Levenberg-Marquardt from the guesses;
        ``systematic_sigma``: the prior sigma (s) of some segments' shared match error ``S(j)``, by key."""
        cfg = self.cfg
        graph, values, used = gtsam.NonlinearFactorGraph(), gtsam.Values(), []
        bias_keys = [self.builder.map_bias_key(m.stamp) if m.has_map else None for m in frames]
        segment_covariances: dict[int, list[np.ndarray]] = {}  # each M(j)'s registrations' position covariances
        for m, key in zip(frames, bias_keys, strict=True):
            if key is not None:
                segment_covariances.setdefault(key, []).append(position_covariance(m.map_information,
                                                                                   m.T_map_sensor[:3, :3]))
        for k, m in enumerate(frames):
            dt = m.stamp - frames[k - 1].stamp if k else 0.0
            motion = invert(T_guess[k - 1]) @ T_guess[k] if k else None
            bias_key = bias_keys[k]
            if bias_key is not None and not values.exists(bias_key):
                graph.add(self.builder.map_bias_prior(bias_key, segment_covariances[bias_key]))
                values.insert(bias_key, gtsam.Pose3())
            sys_key = None
            if accept[k] and self.builder.shares_systematic(m):
                sys_key = self.builder.systematic_key(m.stamp, frames[0].stamp)
                if sys_key is not None and not values.exists(sys_key):
                    graph.add(self.builder.systematic_prior(sys_key, m.offset_pose_gradient,
                                                            (systematic_sigma or {}).get(sys_key),
                                                            self.builder.match_position_covariance(m, off_guess[k])))
                    values.insert(sys_key, 0.0)
            ff = self.builder.frame(m, first=k == 0, dt=dt, offset_guess=off_guess[k], drift_guess=drift_guess[k],
                                    T_guess=T_guess[k], T_prev_curr_guess=motion, accept_match=accept[k],
                                    step=step[k], rig_velocity=rig_velocity, initial_pose=self.initial_pose,
                                    map_bias_key=bias_key, systematic_key=sys_key)
            graph.push_back(ff.graph)
            values.insert(ff.values)
            used.append(ff.used)
        if cfg.factors.estimate_rig_offset and any(u["rig"] for u in used):
            graph.add(self.builder.rig_offset_prior())
            values.insertPoint3(L(0), self.builder.rig_offset_sensor)
        result, iterations = levenberg_marquardt(graph, values, cfg.max_iterations, cfg.relative_error_tol)
        return graph, values, result, used, iterations

    def _systematic_from_separation(self, frames: list[FrameMeasurements], lin) -> dict:
        """The shared match error ``S(j)`` each segment's data call for (s, by key), where larger than its prior.

        Solution separation: solve without the time matches (the clock from the map registrations, GNSS and rig
        sightings, with its marginal sigma), then per segment the weighted mean ``s`` of what each coupled match says
        ``S(j)`` is at that solution (``O - peak - J (p - p0)``), and its variance ``v`` (the matches' own, and the
        match-free clock's, shared by the segment). ``E[s^2] = sigma_S^2 + v``, so ``sigma_S^2 = s^2 - v`` where that
        exceeds the prior: a disagreement the two sides' sigmas explain changes nothing. A car's matches err by up to
        half its length (the seen surface against the pushed-back one) where a walker's err by centimetres (street
        development seed 206: 18.7 -> 6.3 ms). But the test cannot tell which side errs, and where the match-free clock
        is the wrong one the widened ``S(j)`` follows it (rooftop evaluation seeds 1002 / 1003: 14.0 / 11.9 -> 50.5 /
        53.0 ms): hence ``SmootherConfig.systematic_from_data`` is off by default."""
        accept, off_guess = lin[0], lin[2]
        segments: dict[int, list[int]] = {}
        for k, m in enumerate(frames):
            if accept[k] and self.builder.coupled_match(m, off_guess[k]):
                key = self.builder.systematic_key(m.stamp, frames[0].stamp)
                if key is not None:
                    segments.setdefault(key, []).append(k)
        if not segments:
            return {}
        free = [replace(m, offset_informative=False) if m.has_time_match else m for m in frames]
        graph, _, res, _, _ = self._solve(free, [False] * len(frames), *lin[1:])
        marg = marginals(graph, res)
        if marg is None:
            return {}
        out = {}
        for key, ks in segments.items():
            s_k = np.array([res.atDouble(O(k)) - self.builder.match_offset(frames[k], res.atPose3(X(k)).translation(),
                                                                             off_guess[k]) for k in ks])
            w = 1.0 / np.array([frames[k].offset_sigma ** 2 + self.cfg.factors.jitter_sigma**2 for k in ks])
            s = float(np.sum(w * s_k) / np.sum(w))
            v = 1.0 / float(np.sum(w)) + float(np.mean([marg.marginalCovariance(O(k))[0, 0] for k in ks]))
            prior = self.cfg.factors.time_match_systematic_m * float(np.linalg.norm(frames[ks[0]].offset_pose_gradient))
            if s * s - v > prior**2:
                out[key] = float(np.sqrt(s * s - v))
        return out

    def _rejected_alternative(self, frames: list[FrameMeasurements], lin, used: list[dict],
                              result: gtsam.Values) -> AlternativeClock | None:
        """The clock the gate's rejected time matches agree on, when they are many and agree with one another
        more than with the smoothed clock (:class:`AlternativeClock`), else None.

        Each match's offset at the estimated pose (a coupled match moved by its pose gradient) against the smoothed
        bias ``B(k)``: the accepted ones scatter about 0; rejected ones that are scattered outliers do not form a
        cluster, but a share of at least ``ambiguity_min_share`` (and ``ambiguity_min_matches``) whose robust spread
        (1.4826 MAD) is under half their median distance from the clock is a second clock the data support as well
        (rooftop development seed 32, 40 frames: 18 accepted about a clock 145 ms off, 16 rejected about the true one;
        sigma 24 ms; :func:`~lidar_fg.estimation.estimate.alternative_clock`)."""
        cfg, off_guess = self.cfg, lin[2]
        d_acc, d_rej = [], []
        for k, m in enumerate(frames):
            if not m.has_time_match:
                continue
            implied = self.builder.match_offset(m, result.atPose3(X(k)).translation(), off_guess[k])
            d = implied - result.atDouble(B(k))
            (d_acc if used[k]["time_match"] else d_rej).append(d)
        return alternative_clock(d_acc, d_rej, cfg.ambiguity_min_matches, cfg.ambiguity_min_share)

    def _match_scale(self, frames, result: gtsam.Values, used: list[dict], n_steps: int) -> float:
        """Variance factor (:mod:`lidar_fg.estimation.scale`) of the accepted time matches about the smoothed clock
        bias ``B(k)`` (their sigma with the jitter's), with a bias and a drift per clock segment as parameters. A
        coupled match (``FactorConfig.time_match_on_pose``) counts with its raw peak too, not where it puts the offset
        at the estimated pose: the pose it moves with absorbs part of its error, so that scatter understates it
        (evaluation seeds, 40 frames, offline NEES scoring the coupled residuals: rooftop 1003 0.59 -> 8.5, 1004
        25.6 -> 82.6, street 1002 0.70 -> 2.95). Where the coupling explains the raw scatter exactly (synthetic,
        3.7x) this is conservative."""
        c = self.cfg.factors
        z = [(m.offset_peak - result.atDouble(B(k))) / np.hypot(m.offset_sigma, c.jitter_sigma)
             for k, (m, u) in enumerate(zip(frames, used, strict=True)) if u["time_match"]]
        return float(np.sqrt(variance_factor(np.array(z), 2 * (1 + n_steps), c.time_match_kernel_k)))
