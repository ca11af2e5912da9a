"""Fault handling (issue 14 item 6): clock steps the stamps account for, time matches on the window's edge, the
simulator's forced NTP steps, and the fault benchmark's scoring. The faults themselves run in
``lidar-fg bench 'faults.*'`` (too long for the suite)."""

from __future__ import annotations

import math

import numpy as np
import pytest
from scipy.stats import betabinom

from lidar_fg.bench.fault_bench import false_alarms, score_segments
from lidar_fg.estimation.clock import ClockConfig, ClockTracker
from lidar_fg.guarantee.config import TimeConfig
from lidar_fg.guarantee.likelihood import summarise
from lidar_fg.integrity.stats import _betabinom_tails
from lidar_fg.integrity.temporal import TimeCalibration
from lidar_fg.sim.clocks import ClockConfig as SimClockConfig
from lidar_fg.sim.clocks import TargetClock

P = 0.1  # sweep period (s)


def _track(stamps: np.ndarray, offsets: np.ndarray, max_step_s: float, rng: np.random.Generator):
    """Feed matches (offset + 3 ms noise, sigma 3 ms) to a tracker that refuses unexplained steps beyond
    ``max_step_s``; returns the per-frame gate results and the tracker."""
    tr = ClockTracker(ClockConfig(max_step_s=max_step_s))
    tr.seed(float(offsets[0]), 0.003, 0.0)
    out = []
    for s, o in zip(stamps, offsets, strict=True):
        tr.predict(float(s))
        out.append(tr.gate(float(o + rng.normal(0, 0.003)), 0.003))
    return out, tr


def test_a_clock_step_the_stamps_account_for_is_followed_and_a_delay_is_not():
    rng = np.random.default_rng(3)
    t_true = 100.0 + P * np.arange(60) + rng.normal(0, 0.0005, 60)  # sweeps, true time
    # NTP step at frame 30: the clock reading jumps 200 ms ahead, so the stamps skip 0.3 s there
    offset = np.where(np.arange(60) >= 30, 0.11, 0.31)
    stamps = t_true - offset
    gates, tr = _track(stamps, offset, max_step_s=0.05, rng=rng)
    steps = [k for k, g in enumerate(gates) if g.step]
    assert steps and 30 <= steps[0] <= 33 and gates[steps[0]].explained
    assert tr.bias == pytest.approx(0.11, abs=0.01)  # on the new clock
    # a 100 ms delay from frame 30 under regular stamps: two frames would share one true time
    stamps = 100.0 + P * np.arange(60)
    offset = np.where(np.arange(60) >= 30, 0.21, 0.31)
    gates, tr = _track(stamps, offset, max_step_s=0.05, rng=rng)
    assert not any(g.step for g in gates) and tr.bias == pytest.approx(0.31, abs=0.01)
    assert not any(g.accepted for g in gates[30:])  # every delayed frame stays rejected


def test_matches_too_uncertain_to_tell_a_step_from_a_delay_explain_nothing():
    tr = ClockTracker(ClockConfig(max_step_s=0.05))
    stamps = 100.0 + P * np.arange(12)
    tr.seed(0.3, 0.003, 0.0)
    for s in stamps[:10]:
        tr.predict(float(s))
        tr.gate(0.3, 0.003)
    s = float(stamps[10])
    tr.predict(s)
    k = tr.n_frames
    # a jump of exactly one period under regular stamps: the true times then lie a whole number of periods apart
    assert tr.explains(s, k, 0.3 + P, 0.003)
    assert not tr.explains(s, k, 0.3 + P / 2, 0.003)  # half a period: a delay, not a step
    # with a sigma of 25 ms the tolerance (explained_step_sigmas x sigma) exceeds a quarter period: a random gap
    # would be "explained" more often than not, so nothing is
    sig = 0.025
    assert tr.cfg.explained_step_sigmas * sig >= P / 4
    assert not tr.explains(s, k, 0.3 + P, sig)


def test_without_a_limit_every_consistent_step_is_followed():
    rng = np.random.default_rng(4)
    stamps = 100.0 + P * np.arange(40)
    offset = np.where(np.arange(40) >= 20, 0.21, 0.31)  # not explained, but the sync's tracker has no limit
    gates, tr = _track(stamps, offset, max_step_s=float("inf"), rng=rng)
    assert any(g.step and not g.explained for g in gates) and tr.bias == pytest.approx(0.21, abs=0.01)


def test_a_minimum_on_the_window_edge_is_not_informative_and_widens_the_window():
    offsets = np.linspace(-0.05, 0.05, 21)
    cfg = TimeConfig()
    slope = summarise(0, 0.0, "continuous", offsets, 1.0 - offsets, np.full(21, 500), 500, cfg)
    assert slope.on_edge and not slope.informative and slope.contrast > cfg.flat_contrast
    valley = summarise(0, 0.0, "continuous", offsets, 1.0 - np.exp(-(((offsets - 0.01) / 0.01) ** 2)), np.full(21, 500),
                       500, cfg)
    assert not valley.on_edge and valley.informative and valley.offset == pytest.approx(0.01, abs=1e-3)
    tr = ClockTracker()
    tr.seed(0.3, 0.003, 0.0)
    w0 = tr.predict(1.0).window
    tr.miss()  # a flat curve: no reason to widen
    assert tr.predict(1.1).window[1] - tr.predict(1.1).window[0] == pytest.approx(w0[1] - w0[0], rel=0.05)
    tr.miss(widen=True)  # the minimum on the edge: the clock may be outside
    w2 = tr.predict(1.2).window
    assert w2[1] - w2[0] > 1.8 * (w0[1] - w0[0])


def test_simulated_clock_adds_the_forced_steps():
    rng = np.random.default_rng(0)
    cfg = SimClockConfig(offset_s=(0.3, 0.3), drift_ppm=(0.0, 0.0), ntp_step_rate_hz=0.0, steps=((4.0, -0.2),))
    clock = TargetClock.draw(cfg, rng, 1000.0, 12.0)
    assert clock.steps == [(1004.0, -0.2)]
    assert clock.offset(1003.9) == pytest.approx(0.3) and clock.offset(1004.1) == pytest.approx(0.1)


def test_beta_binomial_tails_and_cusum_quantiles_match_scipy_and_numpy():
    for n, a, b in [(0, 1.0, 1.0), (7, 0.4, 3.0), (300, 0.05, 20.0)]:
        lo, hi = _betabinom_tails(n, a, b)
        k = np.arange(n + 1)
        np.testing.assert_allclose(lo, betabinom.cdf(k, n, a, b), atol=1e-12)
        np.testing.assert_allclose(hi, betabinom.sf(k - 1, n, a, b), atol=1e-12)
    sim = np.sort(np.random.default_rng(1).gamma(2.0, size=1001))
    cal = TimeCalibration(None, None, sim)
    for alpha in (1e-4, 0.001, 0.01, 0.05, 0.5):
        assert cal.cusum_threshold(alpha) == pytest.approx(np.quantile(sim, 1 - alpha))


def test_fault_scoring_segments_recovery_and_false_alarms():
    t = np.arange(0.0, 12.0, 0.1)
    err = np.where((t >= 4) & (t <= 9), 80.0, 2.0)  # the clock is lost in the window and found 0.3 s after it
    err[(t > 9) & (t < 9.3)] = 40.0
    sig = np.full(len(t), 3.0)
    ok = ~((t >= 4) & (t <= 9))
    r = score_segments(err, sig, ok, t, 4.0, 9.0, whole=False)
    assert r["before"]["offset_rmse_ms"] == pytest.approx(2.0) and r["during"]["ok_fraction"] == 0.0
    assert r["during"]["covered_3sigma"] == 0.0 and r["during"]["confidently_wrong"] == 0
    assert r["after"]["confidently_wrong"] == 2  # ok, 40 ms off with a 3 ms sigma
    assert r["recovery_s"] == pytest.approx(0.3, abs=0.051)
    verdict = np.array(["clean"] * 100 + ["spoofed"] * 3 + ["unverifiable"] * 17)
    fa = false_alarms(verdict, t, 4.0, 9.0)
    assert fa["judged_frames"] == 103 and fa["spoofed"] == 3 and fa["spoofed_in_window"] == 0
    p3 = 1 - sum(math.comb(103, k) * 0.01**k * 0.99 ** (103 - k) for k in range(3))  # P(X >= 3), 0.085
    assert fa["p_at_least_this_many"] == pytest.approx(p3) and not fa["beyond_alpha"]  # chance
    verdict[40:43] = "spoofed"  # 6 of 103 at alpha 1 %: p = 0.0004
    assert false_alarms(verdict, t, 4.0, 9.0)["beyond_alpha"]
