"""The generality benchmark: seed discipline, scoring against truth, the median / worst-seed summary and table."""

from __future__ import annotations

import math

import numpy as np
import pytest

from lidar_fg.bench.generality_bench import (
    ALPHAS,
    covered_fraction,
    failures_markdown,
    honest_without_evidence,
    is_lost,
    run_generality,
    run_seed,
    shortfalls,
    summarise,
    table_markdown,
)
from lidar_fg.bench.registry import BenchContext
from lidar_fg.bench.seeds import FIRST_EVALUATION_SEED, check_evaluation_seed, fitted_on, parse_seeds
from lidar_fg.errors import ConfigError
from lidar_fg.io.dataset import load_dataset
from lidar_fg.io.outputs import read_sync_csv


def test_parse_seeds():
    assert parse_seeds("3") == (1001, 1002, 1003)
    assert parse_seeds("1005") == (1005,)
    assert parse_seeds("1001-1003,1007,1002") == (1001, 1002, 1003, 1007)
    with pytest.raises(ConfigError, match="--seeds"):
        parse_seeds("ten")
    with pytest.raises(ConfigError, match="names no seed"):
        parse_seeds("1010-1001")


def test_fitted_and_development_seeds_are_refused():
    assert fitted_on("rooftop", 1)
    with pytest.raises(ConfigError, match="used to fit"):
        check_evaluation_seed("rooftop", 1)
    with pytest.raises(ConfigError, match="development seed"):
        check_evaluation_seed("street", 500)
    check_evaluation_seed("street", FIRST_EVALUATION_SEED)


def test_benchmark_refuses_before_any_work(tmp_path):
    ctx = BenchContext(tmp=tmp_path, seeds=(FIRST_EVALUATION_SEED, 1), frames=5)
    with pytest.raises(ConfigError, match="seed 1 was used to fit"):
        run_generality(ctx, "rooftop")
    assert not any(tmp_path.iterdir())  # nothing simulated


def _mode(rmse, assign, nees=1.0, far=0.0, n=50, lost=False, fails=()):
    return {"offset_rmse_ms": rmse, "offset_p95_ms": rmse, "assignment": assign, "nees_offset": nees,
            "nees_pose": 1.0, "position_rmse_m": 0.02, "rotation_rmse_deg": 0.1, "confidently_wrong_frames": 0,
            "frames_to_converge": 0, "clean_frames": n, "verdict_frames": n, "far_at": dict.fromkeys(ALPHAS, far),
            "lost": lost, "fails": list(fails)}


def _record(seed, offline, online):
    scene = {"reference": "vlp32c (spinning, 10 Hz)", "target": "avia (non_repetitive, 10 Hz)",
             "same_pattern": False, "target_mobile": True, "gnss": True}
    return {"seed": seed, "frames": 50, "scene": scene, "offline": offline, "online": online}


def test_summary_median_worst_lost_and_pooled_far():
    recs = [
        _record(1001, _mode(2.0, 1.0, far=0.02, n=50), _mode(3.0, 1.0)),
        _record(1002, _mode(4.0, 0.9, nees=None, far=0.0, n=30, fails=["offset RMSE 4.0 ms > 2"]), _mode(5.0, 0.95)),
        _record(1003, _mode(None, 0.0, nees=80.0, far=0.1, n=20, lost=True, fails=["assignment 0 % < 100"]),
                {"error": "IndexError: boom", "lost": True, "fails": ["crashed: IndexError: boom"]}),
    ]
    s = summarise(recs)
    off, on = s["offline"], s["online"]
    assert off["offset_rmse_ms"]["worst_seed"] == 1003 and math.isinf(off["offset_rmse_ms"]["worst"])
    assert off["offset_rmse_ms"]["median"] == 4.0
    assert off["assignment"] == {"median": 0.9, "worst": 0.0, "worst_seed": 1003}
    assert off["nees_offset"]["worst_seed"] == 1003 and off["nees_offset"]["median"] == pytest.approx(40.5)
    assert off["lost"] == [1003] and off["meets_all_targets"] == [1001]
    # pooled over the frames with a verdict: (0.02*50 + 0 + 0.1*20) / 100
    assert off["far_pooled"]["0.01"] == pytest.approx(0.03)
    assert on["crashed"] == [1003] and on["offset_rmse_ms"]["worst"] == 5.0
    results = {"benchmarks": {"generality.street": {"metrics": {**s, "scenario": "street", "per_seed": {
        str(r["seed"]): {"scene": r["scene"]} for r in recs}}}}}
    table = table_markdown(results)
    assert "| street | offline | 3 × 50 | 1 | 0 | 1 | 4.0 / inf (s1003) | 90 / 0 (s1003) |" in table
    fails = failures_markdown(results)
    assert "street online seed 1003 LOST" in fails and "crashed: IndexError: boom" in fails


def test_a_run_that_said_it_had_no_evidence_is_not_lost():
    """Mostly non-ok frames whose sigmas cover the errors: honest (issue 13's target without shared evidence)."""
    honest = {**_mode(150.0, 0.0), "ok_fraction": 0.1, "scored_from_frame": 0,
              "per_frame": {"offset_error_ms": [150.0, -140.0, 20.0], "offset_sigma_ms": [500.0, 500.0, 10.0]}}
    assert covered_fraction(honest) == 1.0 and honest_without_evidence(honest) and not is_lost(honest)
    # the same errors with sigmas that do not cover them: lost
    wrong = {**honest, "per_frame": {**honest["per_frame"], "offset_sigma_ms": [5.0, 5.0, 10.0]}}
    assert covered_fraction(wrong) == pytest.approx(1 / 3) and is_lost(wrong)
    # mostly ok frames far off are lost whatever their sigmas
    assert is_lost({**honest, "ok_fraction": 0.9})
    s = summarise([_record(1001, honest, _mode(3.0, 1.0)), _record(1002, wrong, _mode(3.0, 1.0))])
    assert s["offline"]["honest_no_evidence"] == [1001] and s["offline"]["lost"] == [1002]


def test_shortfalls_follow_the_design_targets():
    scene = {"same_pattern": False, "target_mobile": True}
    good = {**_mode(1.0, 1.0), "offset_coverage": 1.0}
    assert shortfalls(good, scene, "offline") == []
    # online: within 1.5x of the same seed's offline RMSE (1.0 ms -> 1.5 ms), not of the 5 ms target
    assert shortfalls({**good, "offset_rmse_ms": 2.9}, scene, "online", good) == ["offset RMSE 2.9 ms > 1.5"]
    assert shortfalls({**good, "offset_rmse_ms": 1.4}, scene, "online", good) == []
    # an offline seed far off: online is still held to 1.5x the offline target
    assert shortfalls({**good, "offset_rmse_ms": 9.0}, scene, "online", {**good, "offset_rmse_ms": 400.0})[0] == (
        "offset RMSE 9.0 ms > 7.5")
    paper = {**good, "offset_coverage": 0.4, "assignment": 0.4}
    assert "offsets for 40 % of the frames" in shortfalls(paper, scene, "paper")
    assert shortfalls({"error": "boom"}, scene, "offline") == ["crashed: boom"]


def test_one_seed_scored_against_truth(tmp_path):
    rec = run_seed("playground", FIRST_EVALUATION_SEED, 6, tmp_path, modes=("offline", "online"))  # paper: test_sync
    ds = load_dataset(tmp_path / "dataset")
    for mode in ("offline", "online"):
        m = rec[mode]
        assert "error" not in m, m.get("traceback")
        rows = read_sync_csv(tmp_path / mode / "sync.csv")
        err = (rows["offset"] - ds.truth().frames["offset_true"]) * 1e3
        skip = min(30, len(err) // 2) if mode == "online" else 0  # online: scored from frame 30 or half way
        assert m["scored_from_frame"] == skip
        err, sig = err[skip:], rows["offset_sigma"][skip:]
        assert m["offset_rmse_ms"] == pytest.approx(float(np.sqrt(np.mean(err**2))))
        z2 = (err / (sig * 1e3)) ** 2
        assert m["nees_offset"] == pytest.approx(float(np.mean(z2[np.isfinite(z2)])))
        assert 0.0 <= m["assignment"] <= 1.0 and isinstance(m["fails"], list)
    assert rec["offline"]["verdict_frames"] <= 6 and set(rec["offline"]["far_at"]) == set(ALPHAS)
    assert rec["scene"]["target_mobile"] is False  # playground: a fixed target


def test_readme_table_is_generated_from_the_kept_results():
    """README.md's generality section is what scripts/generality_table.py makes of benchmarks/results/."""
    import importlib.util
    from pathlib import Path

    root = Path(__file__).resolve().parents[1]
    spec = importlib.util.spec_from_file_location("generality_table", root / "scripts" / "generality_table.py")
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    readme = (root / "README.md").read_text()
    assert mod.updated_readme(readme) == readme, "run scripts/generality_table.py"
