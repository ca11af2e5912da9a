"""Several targets and several references (lidar_fg.fleet, guarantee.references): a small simulated city,
synchronised serially and on a two-worker Dask LocalCluster with identical results; per-target outputs and eval."""

from __future__ import annotations

import dataclasses
import json

import numpy as np
import pytest

from lidar_fg.errors import InputError
from lidar_fg.io.dataset import load_dataset
from lidar_fg.sim import simulate
from lidar_fg.sim.scenarios import default_config

pytestmark = pytest.mark.xdist_group("fleet")

FRAMES = 8


@pytest.fixture(scope="module")
def city(tmp_path_factory):
    cfg = default_config("city")
    cfg = cfg.replace(city=cfg.city.replace(references=2, car_targets=2, walker_targets=1))
    return simulate("city", tmp_path_factory.mktemp("city") / "ds", frames=FRAMES, seed=1003, config=cfg,
                    progress=False)


@pytest.fixture(scope="module")
def cluster():
    """One two-worker LocalCluster for the module's Dask runs (``scheduler=``; ``workers=N`` makes its own)."""
    from distributed import LocalCluster

    with LocalCluster(n_workers=2, threads_per_worker=1, processes=True, dashboard_address=None) as c:
        yield c.scheduler_address


@pytest.fixture(scope="module")
def serial(city):
    from lidar_fg.fleet import synchronise_targets

    return synchronise_targets(load_dataset(city), mode="offline", keep_details=True)


def _rows(run) -> list[tuple]:
    return [dataclasses.astuple(r) for r in run.rows]


def _same(a: list[tuple], b: list[tuple]) -> bool:
    return len(a) == len(b) and all(
        all((x == y) or (isinstance(x, float) and np.isnan(x) and np.isnan(y)) for x, y in zip(ra, rb, strict=True))
        for ra, rb in zip(a, b, strict=True))


def test_every_target_gets_one_row_per_frame_against_its_own_truth(city, serial):
    ds = load_dataset(city)
    assert len(ds.references) == 2 and list(serial) == [r.name for r in ds.targets] and len(serial) == 3
    for name, run in serial.items():
        truth = ds.select(name).truth().frames
        assert [r.frame for r in run.rows] == list(range(len(ds.select(name).target)))
        assert np.allclose([r.stamp for r in run.rows], truth["stamp"])
        # the shared reference model: both references' static maps, the rig looked for in each
        assert run.info["reference_model_s"] > 0 and run.summary()["target"] == name


def test_the_frames_are_timed_by_the_references_and_the_clock_is_close_to_truth(city, serial):
    ds = load_dataset(city)
    used = set()
    for name, run in serial.items():
        assert len(run.time_reference) == len(run.rows)
        used |= {r for r in run.time_reference if r}
        accepted = run.info["matches_by_reference"]  # accepted matches <= informative ones, per reference
        assert all(0 < v <= run.time_reference.count(r) for r, v in accepted.items())
        err = np.array([r.offset for r in run.rows]) - ds.select(name).truth().frames["offset_true"]
        ok = np.array([r.status == "ok" for r in run.rows])
        if ok.any():  # what is reported ok must be near the truth (its sigma says how near)
            sig = np.array([r.offset_sigma for r in run.rows])[ok]
            assert np.all(np.abs(err[ok]) <= 5 * sig + 0.01), name
    assert used <= {r.name for r in ds.references} and used, used


def test_dask_two_workers_give_the_serial_results(city, serial, cluster):
    from lidar_fg.fleet import synchronise_targets

    names = list(serial)[1:]  # two targets: one round on the two workers
    model = serial[names[0]].reference  # the serial run's stages a-c, scattered as they are
    runs = synchronise_targets(load_dataset(city), mode="offline", scheduler=cluster, targets=names,
                               reference_model=model)
    assert list(runs) == names
    for name in names:
        assert _same(_rows(runs[name]), _rows(serial[name])), name
        assert runs[name].reference is None and runs[name].sequence is None  # stayed on the worker


def test_time_chunks_stitch_every_frame_once(city, serial):
    import pickle

    from lidar_fg.fleet import chunk_spans, synchronise_targets

    assert chunk_spans(8, 5, 2) == [(0, 5), (3, 8)] and chunk_spans(8, 0, 2) == [(0, 8)]
    assert chunk_spans(20, 8, 3) == [(0, 8), (5, 13), (10, 18), (12, 20)]
    ds = load_dataset(city)
    name = ds.targets[0].name
    run = synchronise_targets(ds, targets=[name], chunk_frames=5, chunk_overlap=2,
                              reference_model=serial[name].reference)[name]
    assert [r.frame for r in run.rows] == list(range(len(ds.select(name).target)))
    assert run.info["chunks"] == [[0, 5], [3, 8]] and len(run.time_reference) == len(run.rows)
    truth = ds.select(name).truth().frames
    assert np.allclose([r.stamp for r in run.rows], truth["stamp"])  # each row at its own frame
    # a chunk's recording travels to a Dask worker: it pickles and reads its own frames
    part = pickle.loads(pickle.dumps(ds.select(name).target.subset(3, 8)))
    assert len(part) == 5 and part[0].stamp_ns == ds.select(name).target.stamps_ns[3]
    assert np.array_equal(part[1].points, ds.select(name).target[4].points)
    with pytest.raises(InputError, match="offline"):
        synchronise_targets(ds, mode="online", chunk_frames=5, chunk_overlap=2)


def test_outputs_per_target_and_eval_over_all(city, serial, tmp_path):
    from lidar_fg.fleet import write_fleet_outputs
    from lidar_fg.metrics.evaluate import evaluate_run, format_eval

    out = tmp_path / "out"
    paths = write_fleet_outputs(out, serial)
    for name in serial:
        assert (out / name / "sync.csv").is_file() and paths[name] == out / name
    s = json.loads((out / "summary.json").read_text())
    assert s["targets"] == list(serial) and s["target_frames"] == sum(len(r.rows) for r in serial.values())
    res = evaluate_run(city, out)
    assert set(res["targets"]) == set(serial) and not res["missing_targets"]
    spread = res["offset_rmse_ms_all_frames"]
    assert spread["worst"] >= spread["median"] and spread["worst_target"] in serial
    assert "worst" in format_eval(res) and (out / "eval.json").is_file()


def test_detect_judges_each_target_into_its_folder_and_eval_scores_each(city, serial, tmp_path):
    from lidar_fg.fleet import detect_targets
    from lidar_fg.integrity import DetectConfig
    from lidar_fg.metrics.evaluate import evaluate_run

    ds = load_dataset(city)
    names = [r.name for r in ds.targets][:2]
    out = tmp_path / "det"
    # the fixture's runs (default SyncConfig, offline: as DetectConfig's) judged; a name given twice runs once
    summaries = detect_targets(ds, out, DetectConfig(), names + names[:1], sync_runs=serial)
    assert list(summaries) == names
    for n in names:
        assert summaries[n]["target_frames"] == len(ds.select(n).target)
        assert (out / n / "integrity.csv").is_file() and (out / n / "sync.csv").is_file()
    res = evaluate_run(city, out)
    assert set(res["targets"]) == set(names)
    for n in names:  # each target's verdicts scored against its own truth (no attacks: every frame clean)
        integ = res["targets"][n]["integrity"]
        assert integ["clean_frames"] + summaries[n]["counts"]["unverifiable"] == len(ds.select(n).target), integ


def test_each_frame_is_judged_by_the_reference_that_sees_most_of_it(serial):
    from lidar_fg.geometry import transform_points
    from lidar_fg.integrity.config import IntegrityConfig
    from lidar_fg.integrity.spatial import (
        ReferenceViews,
        covering_evidence,
        frame_evidence,
        reference_judges,
        registration_residuals,
    )

    cfg = IntegrityConfig()
    judged_by = set()
    views: dict[int, ReferenceViews] = {}  # one per reference: the serial runs share one reference model
    for run in serial.values():
        models = run.reference.all_references
        for m in models:
            views.setdefault(id(m), ReferenceViews(m, cfg))
        judges = reference_judges([views[id(m)] for m in models], run.target_init)
        for est, pose in zip(run.estimates, run.sequence.poses, strict=True):
            if not np.isfinite(est.t_est):
                continue
            T = est.T_map_sensor
            pts, (rp, rm2) = transform_points(T, pose.points_sensor), registration_residuals(pose)
            best = covering_evidence(est.frame, pts, T[:3, 3], est.t_est, judges, cfg, rp, rm2)
            alone = [frame_evidence(est.frame, pts, T[:3, 3], est.t_est, v.ref, v, cfg, rp, rm2, rig,
                                    static_models=[m for m in models if m is not v.ref]) for v, rig in judges]
            if not best.ok:
                assert not any(e.ok for e in alone)
                continue
            judged_by.add(best.reference)
            # coverage by ray visibility: no reference alone supports or verifies more of the frame than the judge
            cover = {e.reference: e.n_verifiable + e.n_supported for e in alone if e.ok}
            assert cover[best.reference] == max(cover.values()), (best.reference, cover)
            # what the other reference supports is explained: the judge verifies no more than alone, supports no less
            judge_alone = next(e for e in alone if e.reference == best.reference)
            assert best.n_verifiable <= judge_alone.n_verifiable and best.n_supported >= judge_alone.n_supported
            # every reference's static map explains static points, whichever reference judges
            v, rig = next(j for j in judges if j[0].ref.name == best.reference)
            own = frame_evidence(est.frame, pts, T[:3, 3], est.t_est, v.ref, v, cfg, rp, rm2, rig)
            assert best.n_static >= own.n_static
    assert judged_by == {m.name for m in models}, judged_by  # both references of the city judge some frames


def test_eval_of_one_target_run_scores_that_target(city, serial, tmp_path):
    """`sync --target walker_01` writes the flat layout; eval takes the target from its summary.json."""
    from lidar_fg.metrics.evaluate import evaluate_run
    from lidar_fg.sync import write_outputs

    name = list(serial)[-1]
    write_outputs(tmp_path / "one", serial[name])
    res = evaluate_run(city, tmp_path / "one")
    per = evaluate_run(city, tmp_path / "one", name)
    assert res["target"] == name and res["offset_ms_all_frames"] == per["offset_ms_all_frames"]


def test_bad_fleets_fail_before_any_work(city, tmp_path):
    import shutil

    from lidar_fg.fleet import synchronise_targets

    bad = tmp_path / "bad"
    shutil.copytree(city, bad, ignore=shutil.ignore_patterns("*.npz", "truth"))
    with pytest.raises(InputError, match="reference scanner 'reference' has no frames"):
        synchronise_targets(load_dataset(bad))


def _one_frame_dataset(root, targets: tuple[str, ...], truth_rows=(), target_stamp_ns: int = 10**9) -> None:
    """A reference and ``targets`` with one small frame each (and ``truth_rows`` in truth/frames.csv)."""
    from conftest import make_frame

    from lidar_fg.io.dataset import DatasetWriter
    from lidar_fg.types import ScannerInfo

    with DatasetWriter(root, name="tiny") as w:
        w.add_scanner(ScannerInfo("ref", "reference", T_world_sensor=np.eye(4), clock="gnss"))
        for name in targets:
            w.add_scanner(ScannerInfo(name, "target"))
            w.write_frame(name, make_frame(50, stamp_ns=target_stamp_ns, seed=1))
        w.write_frame("ref", make_frame(50, stamp_ns=10**9, seed=2))
        if truth_rows:
            w.write_truth(truth_rows)


def test_an_input_warning_is_given_once_per_target(tmp_path, caplog):
    from lidar_fg.fleet import synchronise_targets

    _one_frame_dataset(tmp_path / "ds", ("a", "b"), target_stamp_ns=10**9 + 3600 * 10**9)  # an hour after the ref
    with caplog.at_level("WARNING", logger="lidar_fg"):
        runs = synchronise_targets(load_dataset(tmp_path / "ds"))
    said = [r.getMessage() for r in caplog.records if "time span" in r.getMessage()]
    assert len(said) == 2, said  # the pre-check's, one per target; the runs do not repeat it
    assert all(len(run.rows) == 1 for run in runs.values())


def test_a_target_named_like_an_output_file_is_refused(tmp_path):
    from lidar_fg.fleet import synchronise_targets

    _one_frame_dataset(tmp_path / "ds", ("a", "summary.json"))
    with pytest.raises(InputError, match="'summary.json' is the name of a file"):
        synchronise_targets(load_dataset(tmp_path / "ds"))


def test_a_target_selection_names_unknown_targets(city):
    from lidar_fg.fleet import synchronise_targets

    ds = load_dataset(city)
    with pytest.raises(InputError, match="no target scanner named 'nope'"):
        synchronise_targets(ds, targets=["nope"])
    with pytest.raises(InputError, match="not both"):
        synchronise_targets(ds, workers=1, scheduler="tcp://127.0.0.1:1")


def test_truth_of_another_target_is_never_the_first_targets(tmp_path):
    """A dataset with two targets and only truth/frames.csv: the second target has no truth (not the first's)."""
    root = tmp_path / "ds"
    _one_frame_dataset(root, ("a", "b"), [{"frame": 0, "stamp": 1.0, "t_true": 1.0, "offset_true": 0.0, "x": 0,
                                           "y": 0, "z": 0, "qx": 0, "qy": 0, "qz": 0, "qw": 1, "attack": "none"}])
    ds = load_dataset(root)
    assert ds.select("a").truth() is not None and ds.select("b").truth() is None
    with pytest.raises(InputError, match="no truth"):
        ds.select("b").require_truth("test")


def test_the_frame_is_timed_by_the_reference_seeing_most_and_not_when_references_contradict():
    """MultiSimilarity's rule on given curves: most dynamic points wins (not the sharpest); a contradiction beyond
    three combined sigmas leaves the frame without a time match."""
    from types import SimpleNamespace

    from lidar_fg.guarantee.likelihood import OffsetLikelihood
    from lidar_fg.guarantee.references import MultiSimilarity

    def lik(offset, sigma, n_target, informative=True):
        return OffsetLikelihood(0, 1.0, "continuous", np.zeros(1), np.zeros(1), offset=offset, sigma=sigma,
                                informative=informative, n_target=n_target)

    def multi(*liks):
        m = MultiSimilarity.__new__(MultiSimilarity)
        m.sims = [SimpleNamespace(curve=lambda *a, lk=lk: lk) for lk in liks]
        m.names = [f"ref{i}" for i in range(len(liks))]
        return m

    pose = SimpleNamespace()
    out = multi(lik(0.100, 0.001, 40), lik(0.102, 0.005, 90)).curve(pose)
    assert out.reference == "ref1" and out.informative and out.offset == 0.102  # more points, wider sigma: it wins
    out = multi(lik(0.100, 0.002, 40), lik(0.150, 0.005, 90)).curve(pose)  # 50 ms apart, sigmas 2 and 5 ms
    assert not out.informative and out.multimodal and out.second_offset == 0.100
    out = multi(lik(0.100, 0.002, 40, informative=False), lik(float("nan"), float("nan"), 0, False)).curve(pose)
    assert not out.informative and out.reference == "ref0"  # none informative: the one seeing most, for its reason
