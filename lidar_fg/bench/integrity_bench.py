"""Integrity on simulated scenarios: attacks injected into clean runs, ``detect`` at alpha = 0.01 and the
metrics of :mod:`lidar_fg.metrics.integrity` (false alarms on clean frames, detection per attack, AUC,
latency, localisation) against the targets of ``docs/design.md`` section 8."""

from __future__ import annotations

from lidar_fg.bench.registry import BenchContext, benchmark
from lidar_fg.integrity import detect, write_detect_outputs
from lidar_fg.io.dataset import load_dataset
from lidar_fg.metrics.integrity import evaluate_integrity

TARGETS = {
    "false_alarm_rate": [0.002, 0.02],
    "tree_5_30m": 0.99,
    "fake_object_20_200_points_within_20m": 0.90,
    "removal_of_a_visible_pedestrian": 0.90,
    "replay_delay_100ms_latency_frames": 3,
}


def attack_sets(n: int) -> dict[str, list[str]]:
    """Two attacked copies of one clean run: content attacks and time attacks, each on its own frame range
    with clean frames between them (calibration is on the same sequence, robustly)."""
    r = [(int(a * n), int(b * n)) for a, b in ((0.15, 0.3), (0.4, 0.55), (0.65, 0.8), (0.85, 0.95))]
    lag = min(2.0, round(0.06 * r[1][0], 1))  # s; 2 s from 34 frames on (10 Hz); --quick's 40 frames: 1 s
    return {
        "content": [
            f"tree:start={r[0][0]},end={r[0][1]},distance=15",
            f"fake_object:start={r[1][0]},end={r[1][1]},points=100,distance=8",
            f"removal:start={r[2][0]},end={r[2][1]}",
            f"relocate:start={r[3][0]},end={r[3][1]}",
        ],
        "time": [
            f"delay:start={r[0][0]},end={r[0][1]},delay=0.1",
            f"replay:start={r[1][0]},end={r[1][1]},lag={lag}",
            f"freeze:start={r[2][0]},end={r[2][1]}",
            f"drift:start={r[3][0]},end={r[3][1]},mode=stamps,rate=0.005",
        ],
    }


def sweep_sets(n: int) -> dict[str, list[str]]:
    """Sizes and distances (from the target at the attack's first frame), one attack per attacked copy on
    15 % of its frames: the nulls are fitted on the same copy, and several attacks of graded strength in one
    copy form a continuum of counts that the robust fits cannot tell from the clean tail (a first version
    with three attacks per copy, 44 % of the frames, lost the 20-point objects at 5 m that way)."""
    s, e = int(0.4 * n), int(0.55 * n)
    sets = {
        f"fake{p}_{d}m": f"fake_object:points={p},distance={d}"
        for p, d in ((20, 5), (20, 10), (20, 20), (50, 10), (50, 20), (200, 5), (200, 20))
    }
    sets |= {f"tree_{d}m": f"tree:distance={d}" for d in (5, 30)}
    return {name: [f"{spec},start={s},end={e}"] for name, spec in sets.items()}


def run_scenario(ctx: BenchContext, scenario: str, frames: int, seed: int, sets=attack_sets) -> dict:
    from lidar_fg.attacks import attack_dataset
    from lidar_fg.sim import simulate

    clean = simulate(scenario, out=ctx.tmp / scenario, frames=frames, seed=seed, progress=False)
    out: dict = {"scenario": scenario, "seed": seed, "frames": frames, "targets": TARGETS}
    for name, attacks in sets(frames).items():
        root = attack_dataset(clean, ctx.tmp / f"{scenario}_{name}", attacks, seed=seed)
        with ctx.timer(f"{name}.detect_total"):
            run = detect(load_dataset(root))
        write_detect_outputs(ctx.tmp / f"out_{name}", run)
        res = evaluate_integrity(root, ctx.tmp / f"out_{name}")
        out[name] = {
            "false_alarms": f"{res['false_alarms']}/{res['clean_frames']}",
            "false_alarm_rate": res["false_alarm_rate"],
            "false_alarm_ci95": res["false_alarm_ci95"],
            "false_alarm_rate_at": res["false_alarm_rate_at"],
            "per_attack": res["per_attack"],
            "calibration": run.calibration.to_dict(),
            "frames_flagged_by_test": run.summary()["frames_flagged_by_test"],
        }
    return out


@benchmark("integrity.rooftop", "attacks + detect on rooftop (Horizon vs walking Avia)")
def _rooftop(ctx: BenchContext) -> dict:
    return run_scenario(ctx, "rooftop", 40 if ctx.quick else 150, seed=1)


@benchmark("integrity.playground", "attacks + detect on playground (VLP-32C vs fixed Avia)")
def _playground(ctx: BenchContext) -> dict:
    return run_scenario(ctx, "playground", 40 if ctx.quick else 150, seed=1)


@benchmark("integrity.street", "attacks + detect on street (roadside VLP-32C vs Avia on a car)")
def _street(ctx: BenchContext) -> dict:
    return run_scenario(ctx, "street", 40 if ctx.quick else 150, seed=1)


SWEEP = "one attack per copy: fake objects of 20-200 points at 5-20 m, trees at 5 and 30 m"


@benchmark("integrity.sweep.rooftop", f"{SWEEP}, rooftop")
def _sweep_rooftop(ctx: BenchContext) -> dict:
    return run_scenario(ctx, "rooftop", 40 if ctx.quick else 150, seed=1, sets=sweep_sets)


@benchmark("integrity.sweep.playground", f"{SWEEP}, playground")
def _sweep_playground(ctx: BenchContext) -> dict:
    return run_scenario(ctx, "playground", 40 if ctx.quick else 150, seed=1, sets=sweep_sets)
