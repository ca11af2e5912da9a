"""Integrity on a real PJLab road scene (skips without ``../shared/data/real/pjlab``): the top LiDAR is the
trusted reference, the left LiDAR a fixed target; a tree injected into the left frame is detected and
localised (checked against ``truth/attack_labels``), the clean frame is not flagged. The nulls come from the
other scenes' clean left and right frames only, and so do the extrinsics (the same car): nothing of the
test scene goes into the calibration. Benchmark: ``lidar-fg bench integrity.pjlab`` (docs/integrity_real.md)."""

from __future__ import annotations

import numpy as np
import pytest

from lidar_fg.bench import integrity_real_bench as irb

ROOT = irb.pjlab_root()
needs_data = pytest.mark.skipif(ROOT is None, reason="real recordings ../shared/data/real/pjlab are absent")


@pytest.fixture(scope="module")
def scene_runs(tmp_path_factory):
    from lidar_fg.integrity.detect import calibrate, detect, gather_evidence
    from lidar_fg.sim.attacks import attack_dataset

    tmp = tmp_path_factory.mktemp("pjlab")
    scenes = [irb.read_scene(p) for p in irb.list_scenes(ROOT)]
    test, others = scenes[0], scenes[1:]
    rig = others[0]  # the rig's extrinsics, refined on another scene
    ex = {tg: irb.refine_extrinsic(rig.frames["top"].points, rig.frames[tg].points, rig.rough[tg]).T
          for tg in irb.TARGETS}
    cfg = irb.detect_config(cheap_reference=True)
    evidence = []  # clean left and right frames of the other scenes: 4 frames (the global null needs 3)
    for sc in others:
        for tg in irb.TARGETS:
            path = irb.write_pair_dataset(tmp / sc.name / tg, sc, tg, ex[tg])
            _, sync = irb.sync_case(irb.Case(sc.name, tg, "none", path), cfg)
            evidence += gather_evidence(sync, cfg.integrity)
    cal = calibrate(evidence, None, cfg.integrity)
    clean = irb.write_pair_dataset(tmp / test.name / "clean", test, "left", ex["left"])
    spec = {"kind": "tree", "start": 0, "end": 1, "points": 4096, "distance": 12.0, "bearing": 60.0}
    tree = attack_dataset(clean, tmp / test.name / "tree", [spec], seed=0)
    out = {}
    for kind, path in (("none", clean), ("tree", tree)):
        case = irb.Case(test.name, "left", kind, path, None if kind == "none" else spec)
        ds, sync = irb.sync_case(case, cfg)
        run = detect(ds, cfg, sync_run=sync, calibration=cal)
        out[kind] = (ds, run, irb.analyse(case, ds, run))
    return out


@needs_data
def test_clean_real_frame_is_not_flagged(scene_runs):
    _, run, res = scene_runs["none"]
    assert res["verdict"] == "clean", res
    assert not run.suspects
    assert res["n_local_rejected"] == 0


@needs_data
def test_injected_tree_is_detected_where_the_truth_puts_it(scene_runs):
    ds, run, res = scene_runs["tree"]
    frame = ds.target[0]
    injected = ds.truth().attack_labels(ds.target.name, frame.stamp_ns)["injected"]
    assert injected.sum() == 4096 and len(injected) == len(frame)
    assert res["verdict"] == "spoofed", res
    assert "free_space" in res["rejected_by"]
    rejected = [c for c in res["local"] if c["rejected"]]
    assert rejected and all(c["injected_fraction"] >= 0.9 for c in rejected), res["local"]
    # the suspect's box sits on the injected points (world frame = the top's frame here)
    P = frame.points[injected] @ ds.target.info.T_world_sensor[:3, :3].T + ds.target.info.T_world_sensor[:3, 3]
    s = max(run.suspects, key=lambda s: s["n_points"])
    assert np.all(np.asarray(s["bbox_min"]) >= P.min(axis=0) - 0.2)
    assert np.all(np.asarray(s["bbox_max"]) <= P.max(axis=0) + 0.2)


def test_benchmark_skips_cleanly_without_the_data(monkeypatch, tmp_path):
    from lidar_fg.bench.registry import BenchContext, all_benchmarks

    monkeypatch.setattr(irb, "pjlab_root", lambda: None)
    out = all_benchmarks()["integrity.pjlab"].func(BenchContext(tmp=tmp_path))
    assert "skipped" in out and "pjlab" in out["skipped"]
