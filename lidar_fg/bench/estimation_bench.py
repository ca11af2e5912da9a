"""Estimation core on synthetic sequences (lidar_fg.sim.synthetic): online per-frame update time
(iSAM2 fixed-lag, median / p95), offline batch smoothing time, offset RMSE and NEES of offset and pose.

The synthetic measurements carry their true covariances, so NEES ~ 1 says the estimator's sigmas are honest
given honest inputs; it says nothing yet about the real registration's covariances."""

from __future__ import annotations

from lidar_fg.bench.registry import BenchContext, benchmark
from lidar_fg.estimation import OnlineSynchronizer, Smoother
from lidar_fg.metrics.estimation import evaluate_estimates
from lidar_fg.sim.synthetic import SyntheticConfig, make_sequence


def run_sequence(ctx: BenchContext, cfg: SyntheticConfig, skip: int = 10) -> dict:
    seq = make_sequence(cfg)
    tag = f"{cfg.motion}_{cfg.n_frames}"
    with ctx.timer(f"offline.smooth.{tag}"):
        smoothed = Smoother(nav=seq.nav).run(seq.frames)
    sync = OnlineSynchronizer(nav=seq.nav)
    online = [sync.push_target(m) for m in seq.frames]
    for name, samples in sync.timings.samples.items():
        for s in samples:
            ctx.add(f"{name}.{tag}", s)
    return {
        "frames": len(seq.frames),
        "outliers": int(seq.outlier.sum()),
        "offline": evaluate_estimates(smoothed.frames, seq, skip)
        | {"seconds": smoothed.seconds, "steps": smoothed.n_steps},
        "online": evaluate_estimates(online, seq, skip)
        | {"steps": sync.tracker.n_steps, "restarts": sync.n_restarts, "variables_at_end": sync.n_variables},
    }


@benchmark("estimation.synthetic_300", "smoother + online synchroniser, 300 frames: walk 1.2 m/s, car 8 m/s, fixed")
def _synthetic_300(ctx: BenchContext) -> dict:
    n = 100 if ctx.quick else 300
    return {m: run_sequence(ctx, SyntheticConfig(motion=m, n_frames=n, seed=0)) for m in ("walk", "car", "fixed")}


@benchmark("estimation.synthetic_3000", "smoother + online synchroniser, 3,000-frame car, an NTP step and an outage")
def _synthetic_3000(ctx: BenchContext) -> dict:
    n = 300 if ctx.quick else 3000
    cfg = SyntheticConfig(
        motion="car",
        n_frames=n,
        seed=1,
        ntp_steps=((0.4 * n / 10.0, 0.05),),
        outages=((int(0.6 * n), int(0.6 * n) + 50),),
    )
    return {"car": run_sequence(ctx, cfg)}
