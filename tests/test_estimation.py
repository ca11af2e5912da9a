"""Smoother and online synchroniser against synthetic truth (lidar_fg.sim.synthetic).

Tolerances come from measured runs (3 seeds x walk/car/fixed, 300 frames, 2-5 ms matches, 2 ms jitter,
3 cm / 0.1 deg map registration): offset RMSE 1.1-1.8 ms, position RMSE 1.1-1.6 cm, offset NEES 0.6-1.05,
pose NEES per dof 0.83-1.02; the bounds below leave about 1.5-2x margin.
"""

from __future__ import annotations

import numpy as np
import pytest

from lidar_fg.estimation import OnlineConfig, OnlineSynchronizer, Smoother
from lidar_fg.io.outputs import SyncRow
from lidar_fg.metrics.estimation import evaluate_estimates
from lidar_fg.sim.synthetic import SyntheticConfig, make_sequence


@pytest.fixture(scope="module", params=["walk", "car", "fixed"])
def runs(request):
    seq = make_sequence(SyntheticConfig(motion=request.param, n_frames=300, seed=11))
    smoothed = Smoother(nav=seq.nav).run(seq.frames)
    sync = OnlineSynchronizer(nav=seq.nav)
    online = [sync.push_target(m) for m in seq.frames]
    return seq, smoothed, online, sync


@pytest.mark.parametrize("mode", ["offline", "online"])
def test_recovers_offsets_and_poses(runs, mode: str) -> None:
    seq, smoothed, online, _ = runs
    est = smoothed.frames if mode == "offline" else online
    assert [e.frame for e in est] == list(range(len(seq.frames)))
    m = evaluate_estimates(est, seq, skip=10)
    assert m["offset_rmse_ms"] < 3.0, m
    assert m["offset_p95_ms"] < 6.0, m
    assert m["position_rmse_m"] < 0.03, m
    assert m["rotation_rmse_deg"] < 0.2, m


@pytest.mark.parametrize("mode", ["offline", "online"])
def test_sigmas_are_honest(runs, mode: str) -> None:
    """NEES of the offset (1 dof) and of the pose (per dof) close to 1 with correct input covariances."""
    seq, smoothed, online, _ = runs
    m = evaluate_estimates(smoothed.frames if mode == "offline" else online, seq, skip=10)
    assert 0.5 < m["offset_nees"] < 1.6, m
    assert 0.5 < m["pose_nees_per_dof"] < 1.6, m


def test_outlier_matches_rejected(runs) -> None:
    seq, smoothed, online, _ = runs
    err_peak = np.array([abs(f.offset_peak - o) if f.has_time_match else 0.0
                         for f, o in zip(seq.frames, seq.offset_true, strict=True)])
    gross = np.flatnonzero(seq.outlier & (err_peak > 0.03))
    assert len(gross) >= 5
    for est in (smoothed.frames, online):
        assert all(est[i].status.value == "rejected" for i in gross if i >= 3)
        err = np.abs([est[i].offset - seq.offset_true[i] for i in gross if i >= 3])
        assert err.max() < 0.012  # the estimate follows the clock model, not the wrong match


def test_rows_are_sync_rows(runs) -> None:
    seq, _, online, _ = runs
    origin = np.array([-12000.0, 34000.0, 50.0])
    row = online[20].to_sync_row(origin, ref_times=seq.reference_times)
    assert isinstance(row, SyncRow)
    assert row.x == pytest.approx(online[20].T_map_sensor[0, 3] + origin[0])
    assert row.t_est == pytest.approx(seq.t_true[20], abs=0.01)
    assert abs(seq.reference_times[row.ref_frame] - row.t_est) <= 0.05 + 1e-9


def test_outage_gives_unverifiable_rows_with_growing_sigma() -> None:
    """No GNSS (no other time evidence), a 6 s outage of map registration and time matches."""
    seq = make_sequence(SyntheticConfig(motion="walk", n_frames=260, seed=5, gnss=False, outages=((100, 160),)))
    for est in (Smoother(nav=seq.nav).run(seq.frames).frames, None):
        if est is None:
            sync = OnlineSynchronizer(nav=seq.nav)
            est = [sync.push_target(m) for m in seq.frames]
            sig = np.array([e.offset_sigma for e in est[100:160]])
            assert np.all(np.diff(sig) > 0)  # online: grows monotonically through the outage
        assert len(est) == len(seq.frames) and [e.frame for e in est] == list(range(len(seq.frames)))
        assert all(e.status.value == "unverifiable" for e in est[100:160])
        sig = np.array([e.offset_sigma for e in est])
        # the frame's own jitter (2 ms) becomes unobservable and the clock bias random-walks: sigma rises
        assert np.median(sig[100:160]) > 1.1 * np.median(sig[80:100])
        assert sig[100:160].min() >= seq.cfg.jitter_sigma
        assert np.all(np.isfinite([e.offset for e in est])) and np.all(np.isfinite([e.T_map_sensor for e in est]))
        # honest through the outage: errors within 4 sigma, and recovery afterwards
        err = np.array([e.offset for e in est]) - seq.offset_true
        assert np.all(np.abs(err[100:160]) < 4 * sig[100:160])
        assert np.sqrt(np.mean(err[170:] ** 2)) < 0.003


def test_frame_without_any_measurement_never_crashes() -> None:
    from lidar_fg.estimation import FrameMeasurements

    sync = OnlineSynchronizer()
    est = [sync.push_target(FrameMeasurements(frame=k, stamp=0.1 * k)) for k in range(30)]
    assert [e.frame for e in est] == list(range(30))
    assert all(e.status.value == "unverifiable" and np.isfinite(e.offset_sigma) for e in est)


def test_ntp_step_handled() -> None:
    seq = make_sequence(SyntheticConfig(motion="car", n_frames=300, seed=3, ntp_steps=((12.0, 0.06),)))
    k_step = int(np.argmax(np.abs(np.diff(seq.offset_true)) > 0.03)) + 1
    sm = Smoother(nav=seq.nav).run(seq.frames)
    sync = OnlineSynchronizer(nav=seq.nav)
    online = [sync.push_target(m) for m in seq.frames]
    assert sync.tracker.n_steps == 1 and sm.n_steps == 1
    for est, settle in ((sm.frames, 0), (online, 3)):  # online needs reinit_after=3 consistent matches
        err = np.array([e.offset for e in est]) - seq.offset_true
        assert np.sqrt(np.mean(err[k_step + settle:] ** 2)) < 0.003
        assert np.sqrt(np.mean(err[10:k_step] ** 2)) < 0.003


def test_bounded_memory_over_2500_frames() -> None:
    seq = make_sequence(SyntheticConfig(motion="walk", n_frames=2500, seed=2, gnss=False, ahrs=False,
                                        outages=((1000, 1300),)))
    sync = OnlineSynchronizer(OnlineConfig(pose_covariance=False), nav=seq.nav)
    sizes = {}
    for m in seq.frames:
        e = sync.push_target(m)
        if m.frame in (300, 1500, 2499):
            sizes[m.frame] = (sync.n_variables, sync.n_factors, sync.n_factor_slots)
    assert e.frame == 2499
    lag_frames = int(sync.cfg.lag * seq.cfg.rate_hz) + 2
    for n_vars, n_factors, n_slots in sizes.values():
        assert n_vars <= 4 * lag_frames
        assert n_factors <= 8 * lag_frames
        assert n_slots <= 3 * sizes[300][2]  # freed factor slots are reused


def test_seeded_tracker_gates_a_wrong_first_match():
    """Seeded from the graph (offset 0.120 s +- 5 ms), the tracker rejects a wrong match 200 ms off and
    accepts a right one at once, instead of waiting for three consistent matches."""
    from lidar_fg.estimation.clock import ClockTracker

    tr = ClockTracker()
    tr.predict(100.0)
    assert not tr.gate(0.320, 0.004).accepted  # unseeded: acquisition needs consistent matches
    tr.seed(0.120, 0.005, 0.0)
    tr.predict(100.1)
    assert not tr.gate(0.320, 0.004).accepted
    g = tr.gate(0.122, 0.004)
    assert g.accepted and abs(tr.bias - 0.121) < 0.003


def test_an_unverified_pose_is_unverifiable_with_a_sigma_that_covers_a_wrong_place():
    """A pose from a global registration the reference contradicts may be at the wrong place entirely (randomised
    evaluation seed 1003: 29 m and 177 deg off with centimetre sigmas): widened, its NEES is honest again."""
    from scipy.spatial.transform import Rotation

    from lidar_fg.estimation.estimate import FrameEstimate, with_unverified_pose
    from lidar_fg.geometry import invert, make_T
    from lidar_fg.types import FrameStatus

    T_est = make_T(Rotation.from_euler("zyx", [162.0, 1.0, -0.5], degrees=True).as_matrix(), [-14.7, -15.3, -1.6])
    T_true = make_T(Rotation.from_euler("zyx", [-21.0, -1.5, 1.0], degrees=True).as_matrix(), [-29.4, 3.2, -1.2])
    tight = np.diag([1e-6, 1e-6, 1e-6, 1e-4, 1e-4, 1e-4])
    est = FrameEstimate(3, 10.0, 0.02, 0.004, T_est, tight, FrameStatus.OK)
    D = invert(T_est) @ T_true  # the error in the estimate's tangent, as lidar-fg eval scores it
    xi = np.r_[Rotation.from_matrix(D[:3, :3]).as_rotvec(), D[:3, 3]]
    assert xi @ np.linalg.solve(tight, xi) / 6 > 1e5  # what the run reported: confidently wrong
    wide = with_unverified_pose(est, "initial pose from global registration not verified", 75.0, 0.5)
    nees = xi @ np.linalg.solve(wide.pose_covariance, xi) / 6
    assert nees < 2.0  # measured: 0.51
    assert wide.status == FrameStatus.UNVERIFIABLE and wide.reason.startswith("initial pose from global")
    assert wide.offset_sigma == 0.5 and wide.offset == est.offset and wide.T_map_sensor is T_est
    # the position sigma is the reach on every axis, added to the registration's
    assert np.allclose(wide.pose_covariance[3:, 3:], tight[3:, 3:] + 75.0**2 * np.eye(3))
    # a moving target's attitude is held by no levelling: free on every axis (a tilt of 0.3 rad then costs < 1)
    free = with_unverified_pose(est, "not verified", 75.0, 0.5, free_attitude=True)
    assert np.allclose(np.linalg.eigvalsh(free.pose_covariance[:3, :3]), np.pi**2 / 3 + 1e-6)


def test_sync_marks_every_frame_of_an_unverified_global_registration():
    """``sync.checked_pose`` (offline after the smoother, online in ``OnlineStream.push``): a verified or navigated
    pose passes unchanged; a contradicted global registration makes the frame unverifiable, with the reason."""
    from types import SimpleNamespace

    from lidar_fg.estimation.estimate import FrameEstimate
    from lidar_fg.pipeline.locate import GlobalRegistration
    from lidar_fg.pipeline.run import TargetInit
    from lidar_fg.sync import SyncConfig, checked_pose
    from lidar_fg.types import FrameStatus

    est = FrameEstimate(0, 1.0, 0.01, 0.002, np.eye(4), np.eye(6) * 1e-6, FrameStatus.OK)
    ref = SimpleNamespace(reach=60.0)
    cfg = SyncConfig()

    def init(contradicted: float) -> TargetInit:
        reg = GlobalRegistration(np.eye(4), 0.7, 0.4, False, 0.3, contradicted=contradicted, max_contradicted=0.05,
                                 min_score=0.1)
        return TargetInit(np.eye(4)[None], "global_registration", global_registration=reg)

    assert checked_pose(est, TargetInit(np.eye(4)[None], "gnss_ahrs"), ref, cfg) is est
    assert checked_pose(est, init(0.01), ref, cfg) is est
    out = checked_pose(est, init(0.29), ref, cfg)
    assert out.status == FrameStatus.UNVERIFIABLE
    assert out.reason == ("initial pose from global registration not verified: 29 % of the target's structure lies "
                          "where the reference saw free space")
    assert out.position_sigma == pytest.approx(np.full(3, 60.0), rel=1e-6)


def test_integrity_evidence_of_an_unverified_pose_is_empty():
    """A target placed by an unverified global registration stands at a guessed place: its frames get no spatial
    evidence (so no spatial test accuses or clears them), each with the reason."""
    from types import SimpleNamespace

    from lidar_fg.integrity.config import IntegrityConfig
    from lidar_fg.integrity.detect import gather_evidence

    init = SimpleNamespace(pose_problem="initial pose from global registration not verified: 29 % ...")
    run = SimpleNamespace(reference=object(), sequence=object(), target_init=init,
                          estimates=[SimpleNamespace(frame=k) for k in range(3)])
    ev = gather_evidence(run, IntegrityConfig())
    assert [e.frame for e in ev] == [0, 1, 2]
    assert not any(e.ok for e in ev) and all(e.problem == init.pose_problem for e in ev)
    assert not any(e.clusters or e.objects for e in ev)
