"""Integrity on real PJLab multi-LiDAR data (skips without ``../shared/data/real/pjlab``).

* Road scene (``lidar2lidar_real_world``): the top LiDAR is the trusted reference, the left LiDAR a fixed
  target; a tree injected into the left frame is detected and localised (checked against
  ``truth/attack_labels``), the clean frame is not flagged. The nulls come from the other scenes' clean left
  and right frames only, and so do the extrinsics (the same car): nothing of the test scene goes into the
  calibration.
* Hesai scene (``lidar2lidar_hesai_scene1``): the Pandar64 is the reference, ``qt_201`` the target; the
  nulls come from the other three PandarQT frames only (leave-one-target-out, the benchmark's calibration for
  this scene); a fake pedestrian is detected on the injected points, the clean frame, where local tests do
  run, is not flagged.

Benchmark: ``lidar-fg bench integrity.pjlab`` (docs/integrity_real.md)."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from lidar_fg.calib import refine_extrinsic
from lidar_fg.integrity.folds import Case, calibration_folds, single_frame_config, sync_case
from lidar_fg.io.pjlab import (
    NO_TIME_STAMP_NS,
    TARGETS,
    hesai_dir,
    list_scenes,
    pjlab_root,
    read_hesai_scene,
    read_scene,
    write_pair_dataset,
)
from lidar_fg.metrics.integrity import single_frame_result

ROOT = pjlab_root()
HESAI = hesai_dir(ROOT)
needs_data = pytest.mark.skipif(ROOT is None, reason="real recordings ../shared/data/real/pjlab are absent")
needs_hesai = pytest.mark.skipif(HESAI is None, reason="real recordings ../shared/data/real/pjlab are absent")


@pytest.fixture(scope="module")
def scene_runs(tmp_path_factory):
    from lidar_fg.attacks import attack_dataset
    from lidar_fg.integrity.detect import calibrate, detect, gather_evidence

    tmp = tmp_path_factory.mktemp("pjlab")
    scenes = [read_scene(p) for p in list_scenes(ROOT)]
    test, others = scenes[0], scenes[1:]
    rig = others[0]  # the rig's extrinsics, refined on another scene
    ex = {tg: refine_extrinsic(rig.frames["top"].points, rig.frames[tg].points, rig.rough[tg]).T
          for tg in TARGETS}
    cfg = single_frame_config(cheap_reference=True)
    evidence = []  # clean left and right frames of the other scenes: 4 frames (the global null needs 3)
    for sc in others:
        for tg in TARGETS:
            path = write_pair_dataset(tmp / sc.name / tg, sc, tg, ex[tg])
            _, sync = sync_case(Case(sc.name, tg, "none", path), cfg)
            evidence += gather_evidence(sync, cfg.integrity)
    cal = calibrate(evidence, None, cfg.integrity)
    clean = write_pair_dataset(tmp / test.name / "clean", test, "left", ex["left"])
    spec = {"kind": "tree", "start": 0, "end": 1, "points": 4096, "distance": 12.0, "bearing": 60.0}
    tree = attack_dataset(clean, tmp / test.name / "tree", [spec], seed=0)
    out = {}
    for kind, path in (("none", clean), ("tree", tree)):
        case = Case(test.name, "left", kind, path, None if kind == "none" else spec)
        ds, sync = sync_case(case, cfg)
        run = detect(ds, cfg, sync_run=sync, calibration=cal)
        out[kind] = (ds, run, single_frame_result(ds, run))
    return out


@needs_data
def test_clean_real_frame_is_not_flagged(scene_runs):
    _, run, res = scene_runs["none"]
    assert res["verdict"] == "clean", res
    assert not run.suspects
    assert res["n_local_rejected"] == 0


def _assert_detected_on_the_injected_points(ds, run, res, n_injected: int):
    frame = ds.target[0]
    injected = ds.truth().attack_labels(ds.target.name, frame.stamp_ns)["injected"]
    assert injected.sum() == n_injected and len(injected) == len(frame)
    assert res["verdict"] == "spoofed", res
    assert "free_space" in res["rejected_by"]
    rejected = [c for c in res["local"] if c["rejected"]]
    assert rejected and all(c["injected_fraction"] >= 0.9 for c in rejected), res["local"]
    # the suspect's box sits on the injected points (world frame = the reference's frame here)
    P = frame.points[injected] @ ds.target.info.T_world_sensor[:3, :3].T + ds.target.info.T_world_sensor[:3, 3]
    s = max(run.suspects, key=lambda s: s["n_points"])
    assert np.all(np.asarray(s["bbox_min"]) >= P.min(axis=0) - 0.2)
    assert np.all(np.asarray(s["bbox_max"]) <= P.max(axis=0) + 0.2)


@needs_data
def test_injected_tree_is_detected_where_the_truth_puts_it(scene_runs):
    _assert_detected_on_the_injected_points(*scene_runs["tree"], n_injected=4096)


# ------------------------------------------------------------------------------------------------ hesai
HESAI_TARGET = "qt_201"
HESAI_PEDESTRIAN = {"kind": "fake_object", "start": 0, "end": 1, "points": 60, "distance": 6.0, "bearing": 210.0,
                    "object": "pedestrian"}  # the benchmark's 6 m position for qt_201


@pytest.fixture(scope="module")
def hesai_runs(tmp_path_factory):
    from lidar_fg.attacks import attack_dataset
    from lidar_fg.integrity.detect import calibrate, detect, gather_evidence

    tmp = tmp_path_factory.mktemp("hesai")
    sc = read_hesai_scene(HESAI)
    top = sc.frames[sc.reference].points
    # the full reference model: its ground planes explain the ground the QTs see near the rig, below the
    # Pandar64's field of view (without them qt_201's clean frame has a k = 6 of 12 free-space cluster)
    cfg = single_frame_config()
    cases = []
    for tg in sc.targets:
        ex = refine_extrinsic(top, sc.frames[tg].points, sc.rough[tg])
        cases.append(Case(sc.name, tg, "none", write_pair_dataset(tmp / tg, sc, tg, ex.T), family="hesai"))
    clean = next(c for c in cases if c.target == HESAI_TARGET)
    ped = Case(sc.name, HESAI_TARGET, "fake_object",
               attack_dataset(clean.path, tmp / "pedestrian", [HESAI_PEDESTRIAN], seed=3010), HESAI_PEDESTRIAN,
               family="hesai")
    folds = calibration_folds([*cases, ped], "per_family")
    judged, pool = folds[f"{sc.name}/{HESAI_TARGET}"]
    evidence = []
    for c in cases:
        if c.name in pool:
            evidence += gather_evidence(sync_case(c, cfg)[1], cfg.integrity)
    cal = calibrate(evidence, None, cfg.integrity)
    out = {"pool": pool, "judged": judged, "cases": cases}
    for case in (clean, ped):
        ds, sync = sync_case(case, cfg)
        run = detect(ds, cfg, sync_run=sync, calibration=cal)
        out[case.kind] = (ds, run, single_frame_result(ds, run))
    return out


@needs_hesai
def test_hesai_scene_reads_without_time_and_calibrates_leave_one_target_out(hesai_runs):
    sc = read_hesai_scene(HESAI)
    assert sc.reference == "p64" and sc.targets == ("qt_201", "qt_202", "qt_203", "qt_204")
    assert all(f.stamp_ns == NO_TIME_STAMP_NS and f.t is None for f in sc.frames.values())
    others = {f"{sc.name}/{tg}/clean" for tg in sc.targets if tg != HESAI_TARGET}
    assert set(hesai_runs["pool"]) == others  # the held-out target's frames never enter its nulls
    assert f"{sc.name}/{HESAI_TARGET}/clean" in hesai_runs["judged"]


@needs_hesai
def test_hesai_clean_frame_is_not_flagged_and_its_local_tests_ran(hesai_runs):
    _, run, res = hesai_runs["none"]
    assert res["verdict"] == "clean", res
    assert not run.suspects
    assert res["n_local"] >= 1 and res["n_local_rejected"] == 0  # unlike the road scenes, local tests run


@needs_hesai
def test_hesai_fake_pedestrian_is_detected_where_the_truth_puts_it(hesai_runs):
    ds, run, res = hesai_runs["fake_object"]
    n = int(ds.truth().attack_frames()["n_injected"][0])
    assert n >= 20
    _assert_detected_on_the_injected_points(ds, run, res, n_injected=n)
    # the genuine clusters of the same frame (the clean frame's) stay unrejected
    assert res["n_genuine_local"] >= 1 and res["n_genuine_local_rejected"] == 0


# ------------------------------------------------------------------------------------------------ no data
def test_calibration_folds_never_judge_a_case_with_its_own_frames():
    C = Case
    cases = [C(s, tg, "none", Path("."), family="real_world") for s in ("a", "b", "c") for tg in ("left", "right")]
    cases += [C("h", tg, "none", Path("."), family="hesai") for tg in ("q1", "q2", "q3", "q4")]
    spec = {"distance": 6.0, "bearing": 0.0}
    cases += [C("a", "left", "tree", Path("."), spec, family="real_world"),
              C("h", "q2", "tree", Path("."), spec, family="hesai")]
    pooled = calibration_folds(cases, "pooled")
    assert set(pooled) == {"a", "b", "c", "h"}
    assert len(pooled["h"][1]) == 6 and len(pooled["a"][1]) == 8  # 4 real_world + 4 hesai frames
    per = calibration_folds(cases, "per_family")
    assert set(per) == {"a", "b", "c", "h/q1", "h/q2", "h/q3", "h/q4"}
    assert per["a"][1] == ["b/left/clean", "b/right/clean", "c/left/clean", "c/right/clean"]
    assert per["h/q2"][0] == ["h/q2/clean", "h/q2/tree@6m,0deg"]
    assert per["h/q2"][1] == ["h/q1/clean", "h/q3/clean", "h/q4/clean"]
    for folds in (pooled, per):
        judged = [n for j, _ in folds.values() for n in j]
        assert sorted(judged) == sorted(c.name for c in cases)  # every case in exactly one fold
        for j, pool in folds.values():
            assert not {n.rsplit("/", 1)[0] for n in j} & {n.rsplit("/", 1)[0] for n in pool}


def test_benchmark_skips_cleanly_without_the_data(monkeypatch, tmp_path):
    from lidar_fg.bench import integrity_real_bench as irb
    from lidar_fg.bench.registry import BenchContext
    from lidar_fg.bench.runner import all_benchmarks

    monkeypatch.setattr(irb, "pjlab_root", lambda: None)
    out = all_benchmarks()["integrity.pjlab"].func(BenchContext(tmp=tmp_path))
    assert "skipped" in out and "pjlab" in out["skipped"]
