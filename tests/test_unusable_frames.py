"""Issue 14, item 3: a frame that cannot be used (empty, all points invalid, too few points) yields its row with
status ``unverifiable`` and a ``reason``, in both sync modes, the paper's method and ``detect``; the stream goes
on and the frames around it are estimated as before."""

from __future__ import annotations

import numpy as np
import pytest

from lidar_fg.integrity import DetectConfig, detect
from lidar_fg.integrity.temporal import duplicate_tests, frame_digest
from lidar_fg.io.dataset import load_dataset
from lidar_fg.io.outputs import read_sync_csv
from lidar_fg.registration import RegistrationConfig, prepare, register
from lidar_fg.sync import SyncConfig, synchronise, write_outputs

EMPTY, ALL_NAN, THREE_POINTS, ALL_AT_ORIGIN = 3, 5, 7, 8


@pytest.fixture(scope="module")
def bad_dataset(tmp_path_factory):
    from lidar_fg.sim import simulate

    root = simulate("rooftop", tmp_path_factory.mktemp("bad") / "ds", frames=10, seed=1001, progress=False)
    files = sorted((root / "target" / "frames").iterdir())

    def rewrite(k: int, change) -> None:
        with np.load(files[k]) as f:
            d = dict(f)
        change(d)
        np.savez(files[k], **d)

    def keep(n):
        return lambda d: d.update({k: v[:n] for k, v in d.items()})

    rewrite(EMPTY, keep(0))
    rewrite(ALL_NAN, lambda d: d["points"].fill(np.nan))
    rewrite(THREE_POINTS, keep(3))
    rewrite(ALL_AT_ORIGIN, lambda d: d["points"].fill(0.0))
    return load_dataset(root)


def test_prepare_and_register_fail_cleanly_on_too_few_points():
    cfg = RegistrationConfig()
    for pts in (np.zeros((0, 3)), np.full((50, 3), np.nan), np.random.default_rng(0).normal(size=(5, 3))):
        prep = prepare(pts, cfg)
        assert len(prep) == 0 and prep.covs.shape == (0, 3, 3)
    target = np.random.default_rng(1).uniform(-5, 5, (2000, 3))
    res = register(target, np.zeros((0, 3)), np.eye(4), cfg)
    assert not res.ok and res.num_inliers == 0


def test_empty_frames_are_not_duplicates_of_each_other():
    empty = np.zeros((0, 3))
    digests = [frame_digest(empty, 100), frame_digest(empty, 100), frame_digest(np.ones((200, 3)))]
    tests = duplicate_tests(digests, 0.01)
    assert [t.ran for t in tests] == [False, False, True]
    assert not any(t.rejected for t in tests)
    # two frames of 500 NaN (or 500 zero) points are no replay either: only valid points count
    for bad in (np.full((500, 3), np.nan), np.zeros((500, 3))):
        assert frame_digest(bad, 100) is None


@pytest.mark.parametrize(("mode", "method"), [("offline", "fg"), ("online", "fg"), ("offline", "paper")])
def test_unusable_frames_get_unverifiable_rows_with_a_reason(bad_dataset, tmp_path, mode, method):
    run = synchronise(bad_dataset, mode=mode, method=method, cfg=SyncConfig())
    write_outputs(tmp_path, run)
    rows = read_sync_csv(tmp_path / "sync.csv")
    assert len(rows["frame"]) == len(bad_dataset.target) == 10
    for k in (EMPTY, ALL_NAN, THREE_POINTS, ALL_AT_ORIGIN):
        assert rows["status"][k] == "unverifiable", (k, rows["reason"][k])
        assert "G-ICP needs" in rows["reason"][k]
    assert "an empty frame" in rows["reason"][EMPTY] and "an empty frame" in rows["reason"][ALL_NAN]
    assert "of 3 points usable" in rows["reason"][THREE_POINTS]
    assert rows["reason"][ALL_AT_ORIGIN].startswith("0 of ")
    for k, (st, why) in enumerate(zip(rows["status"], rows["reason"], strict=True)):
        assert (st == "ok") == (why == ""), (k, st, why)  # every row that is not ok says why
    if method == "fg":  # the clock model still gives an offset, with a finite sigma
        bad = [EMPTY, ALL_NAN, THREE_POINTS, ALL_AT_ORIGIN]
        assert np.isfinite(rows["offset"][bad]).all() and np.isfinite(rows["offset_sigma"][bad]).all()


def test_detect_gives_unusable_frames_no_verdict(bad_dataset):
    run = detect(bad_dataset, DetectConfig())
    verdicts = [r.verdict for r in run.rows]
    assert len(verdicts) == 10
    for k in (EMPTY, ALL_NAN, THREE_POINTS, ALL_AT_ORIGIN):
        assert verdicts[k] == "unverifiable", (k, verdicts[k])
    assert "spoofed" not in verdicts  # clean data: two empty frames are no replay
