"""Honest offset sigmas: the time matches' a posteriori scale (lidar_fg.estimation.scale: the robust variance
factor, the clock tracker's running scale, both estimators on synthetic matches that claim 3x too small a sigma),
and the rig's body offset estimated online."""

from __future__ import annotations

import numpy as np
import pytest
from scipy import integrate, stats

from lidar_fg.estimation import OnlineConfig, OnlineSynchronizer, Smoother, SmootherConfig
from lidar_fg.estimation.clock import ClockTracker
from lidar_fg.estimation.factors import FactorConfig, L
from lidar_fg.estimation.scale import expected_huber, huber_rho, variance_factor
from lidar_fg.metrics.estimation import evaluate_estimates
from lidar_fg.sim.synthetic import SyntheticConfig, make_sequence


@pytest.mark.parametrize("k", [1.0, 1.345, 3.0])
def test_expected_huber_is_the_gaussian_mean_of_rho(k: float) -> None:
    num = integrate.quad(lambda z: float(huber_rho(np.array(z), k)) * stats.norm.pdf(z), -12, 12, points=[-k, k])[0]
    assert expected_huber(k) == pytest.approx(num, rel=1e-6)


@pytest.mark.parametrize("scale", [1.0, 2.0, 5.0])
def test_variance_factor_recovers_the_scale_of_gaussian_residuals(scale: float) -> None:
    z = scale * np.random.default_rng(3).standard_normal(20_000)
    assert np.sqrt(variance_factor(z, 0, 1.345)) == pytest.approx(scale, rel=0.03)


def test_variance_factor_never_shrinks_and_needs_degrees_of_freedom() -> None:
    assert variance_factor(0.2 * np.random.default_rng(4).standard_normal(500), 0, 1.345) == 1.0
    assert variance_factor(np.array([5.0, -5.0]), 2, 1.345) == 1.0  # no degree of freedom left
    # one gross outlier among well-scaled residuals inflates half as much as a plain chi-square would (the gate
    # keeps such matches out of the graph and of the scale)
    z = np.r_[np.random.default_rng(5).standard_normal(40), 30.0]
    assert np.sqrt(variance_factor(z, 0, 1.345)) < 0.55 * np.sqrt(np.mean(z**2))


def test_tracker_scale_follows_the_innovations() -> None:
    rng = np.random.default_rng(6)
    tr = ClockTracker()
    tr.predict(0.0)
    tr.seed(0.1, 0.003, 0.0)
    for k in range(1, 60):
        tr.predict(0.1 * k)
        before = tr.match_scale
        g = tr.gate(0.1 + rng.normal(0.0, 0.009), 0.003)  # claims 3 ms, scatters 9 ms
        assert g.sigma == pytest.approx(0.003 * before)  # gated (and handed to the graph) with the scale so far
    assert 2.0 < tr.match_scale < 4.5
    assert ClockTracker(tr.cfg.replace(rescale_matches=False)).match_scale == 1.0


@pytest.fixture(scope="module")
def overconfident():
    """Time matches whose reported sigma is a third of their true scatter (fixed scanner: the matches are the
    only time evidence)."""
    return make_sequence(SyntheticConfig(motion="fixed", n_frames=200, seed=22, match_sigma=(0.006, 0.012),
                                         match_sigma_reported=1 / 3, outlier_rate=0.0))


def test_smoother_sigmas_honest_with_overconfident_matches() -> None:
    """Pooled over 24 short sequences (one clock-bias error each, so one sequence says little): the offset NEES of
    the middle frame, without and with the scale."""
    nees: dict[str, list[float]] = {"plain": [], "scaled": []}
    scales = []
    plain_cfg = SmootherConfig(rescale_matches=False)
    plain_cfg = plain_cfg.replace(clock=plain_cfg.clock.replace(rescale_matches=False))
    for seed in range(24):
        seq = make_sequence(SyntheticConfig(motion="fixed", n_frames=30, seed=100 + seed, match_sigma=(0.02, 0.04),
                                            match_sigma_reported=1 / 3, outlier_rate=0.0))
        for name, cfg in (("plain", plain_cfg), ("scaled", SmootherConfig())):
            res = Smoother(cfg, nav=seq.nav).run(seq.frames)
            f = res.frames[15]
            nees[name].append(((f.offset - seq.offset_true[15]) / f.offset_sigma) ** 2)
            if name == "scaled":
                scales.append(res.match_scale)
    # measured over 48 such sequences: 17 without the scale, 2.9 with it (not 1: the clock pass gates the first
    # matches, before the tracker has a scale, with their own sigmas and rejects part of their real scatter)
    assert np.mean(nees["plain"]) > 6.0  # the defect this guards against
    assert 0.5 < np.mean(nees["scaled"]) < 4.0 and np.mean(nees["scaled"]) < np.mean(nees["plain"]) / 3
    assert 2.0 < np.median(scales) < 4.0


def test_online_sigmas_honest_with_overconfident_matches(overconfident) -> None:
    """Online the first matches enter the graph before the scale is known (it needs ``scale_min_matches``), and
    their over-confident information stays in the marginalised prior: the NEES comes close to 1 over a longer run."""
    seq = overconfident
    plain_cfg = OnlineConfig()
    plain_cfg = plain_cfg.replace(clock=plain_cfg.clock.replace(rescale_matches=False))
    plain = OnlineSynchronizer(plain_cfg, nav=seq.nav)
    nees_plain = evaluate_estimates([plain.push_target(m) for m in seq.frames], seq, skip=30)["offset_nees"]
    sync = OnlineSynchronizer(nav=seq.nav)
    m = evaluate_estimates([sync.push_target(m) for m in seq.frames], seq, skip=30)
    assert nees_plain > 2.5  # the defect this guards against
    assert 0.4 < m["offset_nees"] < 2.0, m
    assert 2.0 < sync.tracker.match_scale < 4.5


def test_online_estimates_the_rig_body_offset_and_keeps_it_in_the_window() -> None:
    """Rig sightings the only time evidence, the rig's centroid 0.4 m behind the sensor (a hand-held scanner):
    taken as the configured constant (0 +- 0.1 m) the clock is biased and over-confident; estimated (L(0), kept in
    the fixed-lag window by re-stamping) it is not, and the window stays bounded."""
    seq = make_sequence(SyntheticConfig(motion="walk", n_frames=120, seed=1, rig_rate=0.5, match_rate=0.0,
                                        rig_offset_sensor=(-0.4, 0.0, -0.8)))
    # the generator's registrations err independently frame by frame: modelled so (no shared M(j)), the map's clock
    # evidence averages over frames and the figures below are the rig offset's (with M(j): 15 ms, NEES 1.3)
    independent = FactorConfig(map_bias_from_registration=False)
    const_cfg = OnlineConfig(factors=independent.replace(estimate_rig_offset=False, rig_offset_sigma=0.1))
    const = OnlineSynchronizer(const_cfg, nav=seq.nav)
    m_const = evaluate_estimates([const.push_target(m) for m in seq.frames], seq, skip=30)
    sync = OnlineSynchronizer(OnlineConfig(factors=independent), nav=seq.nav)
    m = evaluate_estimates([sync.push_target(f) for f in seq.frames], seq, skip=30)
    assert m_const["offset_rmse_ms"] > 8.0  # the defect this guards against: a biased clock ...
    assert m["offset_rmse_ms"] < 5.0 and m["offset_nees"] < 2.0, m
    # ... which the sigmas of both cover: with GNSS a sighting fixes the rig's body offset, it does not time the frame,
    # so these frames' sigmas are at least their own registration's (timed_by_the_map)
    assert m_const["offset_nees"] < 2.0, m_const
    assert sync.n_restarts == 0 and sync.n_variables < 100
    est = sync._smoother.calculateEstimatePoint3(L(0))
    assert est[0] == pytest.approx(-0.4, abs=0.1) and abs(est[1]) < 0.1


def test_a_failed_restart_does_not_leave_the_rig_offset_marked_in_the_graph() -> None:
    """The update of frame 20 and the restarted smoother's first update both throw: the next frames must still get
    their rows (L(0) was not left marked as present in a smoother that never received it)."""
    seq = make_sequence(SyntheticConfig(motion="walk", n_frames=40, seed=1, rig_rate=1.0, match_rate=0.5))
    sync = OnlineSynchronizer(nav=seq.nav)
    fails = {"n": 0}
    make = sync._new_smoother

    class Flaky:
        def __init__(self, inner):
            self.inner = inner

        def update(self, *args):
            if fails["n"] > 0:
                fails["n"] -= 1
                raise RuntimeError("forced failure")
            return self.inner.update(*args)

        def __getattr__(self, name):
            return getattr(self.inner, name)

    sync._new_smoother = lambda: Flaky(make())
    sync._smoother = sync._new_smoother()
    out = []
    for m in seq.frames:
        if m.frame == 20:
            fails["n"] = 2
        out.append(sync.push_target(m))
    assert [e.frame for e in out] == list(range(40)) and sync.n_restarts == 1
    assert abs(out[-1].offset - seq.offset_true[-1]) < 3 * out[-1].offset_sigma


def test_shared_registration_bias_is_not_averaged_away() -> None:
    """A walk whose map registrations all err by the same 6 cm along the track (one deck, one facade: the error is
    the structure's, not the frame's), with weak rig sightings as the only reference evidence. Independent, the map
    factors averaged into a sigma sqrt(N) too small and the offset was confidently wrong (the defect: rooftop
    development seeds 11 / 13); with the shared bias M(j) (default) the graph's sigma is one registration's and covers
    it, offline and online. With GNSS the sightings do not time the frames (timed_by_the_map): every sigma is at
    least the frame's own registration's, which covers the bias under either model."""
    seq = make_sequence(SyntheticConfig(motion="walk", n_frames=40, seed=31, match_rate=0.0, rig_rate=0.5,
                                        outlier_rate=0.0, gnss_corr_time=2.0))
    bias = 0.06  # m along the track: 50 ms at 1.2 m/s
    frames = []
    for k, m in enumerate(seq.frames):
        if m.has_map:
            v = seq.T_true[min(k + 1, len(seq.frames) - 1), :3, 3] - seq.T_true[max(k - 1, 0), :3, 3]
            T = m.T_map_sensor.copy()
            T[:3, 3] += bias * v / np.linalg.norm(v)
            m = m.__class__(**{**m.__dict__, "T_map_sensor": T})
        frames.append(m)
    independent = FactorConfig(map_bias_from_registration=False)
    for mode in ("offline", "online"):
        z = {}
        for name, factors in (("independent", independent), ("shared", FactorConfig())):
            if mode == "offline":
                est = Smoother(SmootherConfig(factors=factors), nav=seq.nav).run(frames).frames
            else:
                sync = OnlineSynchronizer(OnlineConfig(factors=factors), nav=seq.nav)
                est = [sync.push_target(m) for m in frames]
            assert all(f.status.value == "ok" for f, m in zip(est, frames, strict=True) if m.rig_observations), mode
            settled = np.arange(len(est)) >= (10 if mode == "online" else 0)
            err = np.array([f.offset for f in est]) - seq.offset_true
            z[name] = np.abs(err / np.array([f.offset_sigma for f in est]))[settled]
            if name == "shared":
                assert np.all(np.abs(err[settled]) > 0.02), mode  # the bias is not removed (nothing can see it) ...
        assert np.max(z["shared"]) < 3.0, (mode, z)  # ... but its sigma covers it
        assert np.max(z["independent"]) < 3.0, (mode, z)  # (and the single-frame floor covers the independent model)


def test_registration_bias_segments_along_a_drive() -> None:
    """At car speed the registration bias M(j) changes every 10 m: offline one M per segment and Levenberg-Marquardt
    steps through them (1ede0c2: with several Pose3 M(j) damped as 1-D it never moved from its start); online each
    segment's M leaves the fixed-lag window with its segment. The generator's registrations err independently, so the
    shared bias is the conservative model here: the offsets stay inside 3 sigma."""
    seq = make_sequence(SyntheticConfig(motion="car", n_frames=150, seed=32, match_rate=0.3, outlier_rate=0.0))
    builder = Smoother(nav=seq.nav).builder
    segments = {builder.map_bias_key(m.stamp) for m in seq.frames if m.has_map}
    arc = seq.nav.track.arc_length(seq.frames[-1].stamp) - seq.nav.track.arc_length(seq.frames[0].stamp)
    assert len(segments) >= int(arc // 10.0) >= 8
    res = Smoother(nav=seq.nav).run(seq.frames)
    assert res.iterations > 1 and res.error_final < 1e-3 * res.error_initial
    sync = OnlineSynchronizer(nav=seq.nav)
    online = [sync.push_target(m) for m in seq.frames]
    assert sync.n_restarts == 0 and sync.n_variables < 120
    for est in (res.frames, online[30:]):
        err = np.array([f.offset for f in est]) - seq.offset_true[-len(est):]
        assert np.all(np.abs(err) < 3 * np.array([f.offset_sigma for f in est]))


def test_shared_match_error_widened_where_the_matches_disagree_with_the_rest() -> None:
    """Time matches that all err by the same 100 ms (a car's seen surface against the pushed-back one), each claiming
    4 ms, on a walk whose registrations and GNSS tie the clock: with the 2 cm prior of S(j) they pull the clock and
    are over-confident (the default); with S(j) from the data (solution separation, ``systematic_from_data``, off by
    default: it follows the match-free clock, right or wrong) the matches' shared error is widened to what their
    disagreement with the rest says, and the sigmas cover the error."""
    seq = make_sequence(SyntheticConfig(motion="walk", n_frames=60, seed=33, match_rate=0.5, outlier_rate=0.0,
                                        match_sigma=(0.004, 0.004)))
    frames = []
    for k, m in enumerate(seq.frames):
        if m.has_time_match:
            v = seq.T_true[min(k + 1, len(seq.frames) - 1), :3, 3] - seq.T_true[max(k - 1, 0), :3, 3]
            across = np.cross(v / np.linalg.norm(v), [0.0, 0.0, 1.0])  # movers crossing the walk: J across it
            m = m.__class__(**{**m.__dict__, "offset_peak": m.offset_peak + 0.1,
                               "offset_pose_gradient": across / 1.2, "offset_position": m.T_map_sensor[:3, 3].copy()})
        frames.append(m)
    z, err = {}, {}
    for name, cfg in (("prior", SmootherConfig()), ("data", SmootherConfig(systematic_from_data=True))):
        res = Smoother(cfg, nav=seq.nav).run(frames)
        e = res.offsets - seq.offset_true
        z[name], err[name] = np.abs(e / res.offset_sigmas), np.sqrt(np.mean(e**2))
    assert np.median(z["prior"]) > 3.0  # the defect: pulled by the matches, confident
    assert np.max(z["data"]) < 3.0 and err["data"] < 0.2 * err["prior"]  # measured: 4.8 / 0.26; 72.7 / 3.6 ms


@pytest.mark.parametrize("mode", ["offline", "online"])
@pytest.mark.parametrize("second", ["a consistent second clock", "scattered outliers"])
def test_rejected_matches_agreeing_on_a_second_clock_widen_the_sigma(second: str, mode: str) -> None:
    """A fixed target whose time matches are 60 % right and 40 % (two frames in five) either all 120 ms off (two
    clocks the data support alike: rooftop development seed 32) or scattered over +-0.3 s (outliers). The gate keeps
    the majority either way; only the consistent minority makes the clock ambiguous: every sigma at least the
    two-clock mixture's (sqrt(0.4 x 0.6) x 120 ms ~ 59 ms), the ok frames unverifiable with the reason (online once
    the last 10 s hold three such rejections: from frame 12 here)."""
    seq = make_sequence(SyntheticConfig(motion="fixed", n_frames=60, seed=5, match_rate=1.0, outlier_rate=0.0))
    rng = np.random.default_rng(7)
    minority = (np.arange(len(seq.frames)) % 5 < 2) & (np.arange(len(seq.frames)) >= 5)  # the gate locks on frames 0-4
    frames = []
    for k, m in enumerate(seq.frames):
        if minority[k]:
            shift = 0.12 if second == "a consistent second clock" else rng.uniform(-0.3, 0.3)
            m = m.__class__(**{**m.__dict__, "offset_peak": m.offset_peak + shift})
        frames.append(m)
    if mode == "offline":
        est = Smoother(nav=seq.nav).run(frames).frames
    else:
        sync = OnlineSynchronizer(nav=seq.nav)
        est = [sync.push_target(m) for m in frames]
    settled = np.arange(len(est)) >= (0 if mode == "offline" else 12)
    err = np.array([f.offset for f in est]) - seq.offset_true
    sigma = np.array([f.offset_sigma for f in est])
    assert np.median(np.abs(err)) < 0.01  # the majority's clock, right
    ok = np.array([f.status.value == "ok" for f in est])
    if second == "scattered outliers":
        assert ok.sum() >= 0.5 * len(est) and np.median(sigma) < 0.01
    else:
        assert not ok[settled].any()
        judged = [f for f, s in zip(est, settled, strict=True) if f.used["time_match"] and s]
        assert all("ambiguous clock" in f.reason for f in judged)
        assert np.all(sigma[settled] > 0.05), sigma


def test_registrations_off_across_the_track_widen_the_floor_along_it(monkeypatch) -> None:
    """A walk whose registrations all err by 30 cm along and 30 cm across the track (rooftop development seed 21: up
    to 1.2 m, sigmas 0.3-0.5 m), no time match, no rig sighting. Along the track the error is a 250 ms clock error;
    across it the registrations disagree with GNSS by 30 cm, which GNSS noise (4 cm) does not explain, so each
    frame's floor gets that scale along the track too and the sigma covers the clock, offline and online. Without the
    across-track residual (the defect) both are confidently wrong."""
    from lidar_fg.estimation import coupling

    seq = make_sequence(SyntheticConfig(motion="walk", n_frames=40, seed=33, match_rate=0.0, rig_rate=0.0,
                                        outlier_rate=0.0))
    frames = []
    for k, m in enumerate(seq.frames):
        if m.has_map:
            v = seq.T_true[min(k + 1, len(seq.frames) - 1), :3, 3] - seq.T_true[max(k - 1, 0), :3, 3]
            u = v / np.linalg.norm(v)
            T = m.T_map_sensor.copy()
            T[:3, 3] += 0.3 * u + 0.3 * np.array([-u[1], u[0], 0.0]) / np.hypot(u[0], u[1])
            m = m.__class__(**{**m.__dict__, "T_map_sensor": T})
        frames.append(m)

    def z_scores(mode: str) -> tuple[np.ndarray, np.ndarray]:
        if mode == "offline":
            est = Smoother(nav=seq.nav).run(frames).frames
        else:
            sync = OnlineSynchronizer(nav=seq.nav)
            est = [sync.push_target(m) for m in frames]
        err = (np.array([f.offset for f in est]) - seq.offset_true)[10:]
        return np.abs(err), np.abs(err / np.array([f.offset_sigma for f in est])[10:])

    for mode in ("offline", "online"):
        err, z = z_scores(mode)
        assert np.median(err) > 0.1 and np.max(z) < 3.0, (mode, z)
    monkeypatch.setattr(coupling, "across_track_residual", lambda m, nav, cfg, offset: None)
    for mode in ("offline", "online"):
        err, z = z_scores(mode)
        assert np.median(err) > 0.1 and np.median(z) > 4.0, (mode, z)  # the defect
