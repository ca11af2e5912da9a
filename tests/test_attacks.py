"""Attack injectors (lidar_fg.attacks) checked against the truth they write and the clean dataset."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

from lidar_fg.attacks import ATTACK_KINDS, AttackSpec, apply_attacks, attack_dataset, parse_attack_spec
from lidar_fg.cli import main
from lidar_fg.errors import ConfigError, InputError
from lidar_fg.geometry import T_from_xyz_quat, invert, make_T, rot_z, transform_points
from lidar_fg.io.dataset import DatasetWriter, load_dataset
from lidar_fg.io.frames import read_frame
from lidar_fg.io.tables import read_table
from lidar_fg.io.truth import ATTACK_FRAME_COLUMNS, read_truth
from lidar_fg.sim import simulate
from lidar_fg.types import Frame, ScannerInfo

N = 12


@pytest.fixture(scope="module")
def clean(tmp_path_factory) -> Path:
    return simulate("rooftop", tmp_path_factory.mktemp("clean") / "ds", frames=N, seed=1, progress=False)


@pytest.fixture(scope="module")
def clean_frames(clean):
    ds = load_dataset(clean)
    truth = ds.truth()
    frames = list(ds.target)
    labels = [truth.labels("target", f.stamp_ns) for f in frames]
    poses = T_from_xyz_quat(np.stack([truth.frames[c] for c in "xyz"], 1),
                            np.stack([truth.frames[c] for c in ("qx", "qy", "qz", "qw")], 1))
    files = {p.name: p.read_bytes() for p in sorted((clean / "target" / "frames").iterdir())}
    return frames, labels, poses, files


def _attack(clean, tmp_path, *specs, seed=0):
    out = attack_dataset(clean, tmp_path / "att", list(specs), seed=seed)
    ds = load_dataset(out)
    return out, ds, ds.truth()


def _last(truth) -> dict:
    return truth.attacks[-1]


def _check_untouched(out, clean_files, attacked):
    names = sorted(p.name for p in (out / "target" / "frames").iterdir())
    assert len(names) == N
    for k, name in enumerate(names):
        if k not in attacked:
            assert (out / "target" / "frames" / name).read_bytes() == clean_files[name]


def _check_tables(out, truth, attacked, kind):
    af = truth.attack_frames()
    assert list(af) == list(ATTACK_FRAME_COLUMNS) and len(af["frame"]) == N
    assert list(af["frame"]) == list(range(N))
    expect = [kind if k in attacked else "none" for k in range(N)]
    assert list(af["attack"]) == expect
    assert list(truth.frames["attack"]) == expect
    ds = load_dataset(out)
    assert np.allclose(af["stamp"], ds.target.stamps, atol=1e-9, rtol=0)
    for k in range(N):
        lab = truth.attack_labels("target", int(ds.target.stamps_ns[k]))
        assert (lab is not None) == (k in attacked)
        if lab is not None:
            assert len(lab["injected"]) == len(ds.target[k])
            assert lab["injected"].sum() == af["n_injected"][k] and len(lab["removed"]) == af["n_removed"][k]


def test_kinds_and_parse():
    assert ATTACK_KINDS == ("tree", "fake_object", "removal", "replay", "delay", "freeze", "drift", "relocate")
    assert parse_attack_spec("tree:start=10,end=50,x=1.5,name=pine") == {
        "kind": "tree", "start": 10, "end": 50, "x": 1.5, "name": "pine"}
    s = AttackSpec.parse("drift:mode=stamps")
    assert s.params["rate"] == 0.002 and s.frame_range(30) == (10, 20)
    assert AttackSpec.parse("delay:start=45").frame_range(60) == (45, 60)
    assert AttackSpec.parse("delay:end=5").frame_range(60) == (0, 5)
    assert AttackSpec.parse({"kind": "tree", "points": 100}).params["points"] == 100
    assert AttackSpec.parse({"kind": "removal", "actor": "7"}).params["actor"] == 7


@pytest.mark.parametrize("spec, key", [
    ("teleport", "unknown kind"),
    ("tree:colour=red", "'colour'"),
    ("tree:points=many", "'points'"),
    ("tree:points=2.5", "'points'"),
    ("fake_object:points=500", "'points'"),
    ("fake_object:object=bus", "'object'"),
    ("tree:x=3", "'y'"),
    ("removal:x=1,y=2", "'z'"),
    ("removal:radius=2", "'radius'"),
    ("drift:mode=stamps,bearing=3", "'bearing'"),
    ("delay:delay=-1", "'delay'"),
    ("tree:start=20", "'start'"),
    ("tree:end=13", "'end'"),
    ("tree:start=5,end=5", "'end'"),
])
def test_bad_specs_name_the_key(spec, key):
    with pytest.raises(ConfigError, match=key):
        AttackSpec.parse(spec).frame_range(N)


def test_tree(clean, clean_frames, tmp_path):
    frames, labels, poses, files = clean_frames
    out, ds, truth = _attack(clean, tmp_path, "tree:start=2,end=6")
    a = _last(truth)
    assert a["points"] == 4096 and a["start"] == 2 and a["end"] == 6 and a["pose_source"] == "truth/frames.csv"
    world = []
    for k in range(2, 6):
        f, c = ds.target[k], frames[k]
        assert len(f) == len(c) + 4096
        assert np.array_equal(f.points[: len(c)], c.points) and np.array_equal(f.t[: len(c)], c.t)
        lab = truth.attack_labels("target", f.stamp_ns)
        assert lab["injected"].sum() == 4096 and lab["injected"][len(c):].all() and len(lab["removed"]) == 0
        W = transform_points(poses[k], f.points[lab["injected"]])
        world.append(W)
        assert c.t.min() <= f.t[len(c):].min() and f.t[len(c):].max() <= c.t.max()
        assert np.isin(f.intensity[len(c):], c.intensity).all()
        lk = truth.labels("target", f.stamp_ns)
        assert np.array_equal(lk[: len(c)], labels[k]) and (lk[len(c):] == -1).all()
    for W in world[1:]:
        assert np.abs(W - world[0]).max() < 1e-6
    W = world[0]
    assert np.hypot(W[:, 0].mean() - a["x"], W[:, 1].mean() - a["y"]) < 1.0
    assert W[:, 2].max() - a["z"] == pytest.approx(5.0, abs=1e-6) and W[:, 2].min() >= a["z"] - 1e-9
    # 15 m ahead of the sensor at frame 2, on the deck below it
    d = np.hypot(a["x"] - poses[2][0, 3], a["y"] - poses[2][1, 3])
    assert d == pytest.approx(15.0) and -3.0 < a["z"] - poses[2][2, 3] < 0.0
    _check_untouched(out, files, set(range(2, 6)))
    _check_tables(out, truth, set(range(2, 6)), "tree")
    # the source is intact (frames were hard-linked, attacked ones replaced, not written into)
    assert {p.name: p.read_bytes() for p in (clean / "target" / "frames").iterdir()} == files


def _box_sdf(q: np.ndarray, size) -> np.ndarray:
    d = np.abs(q) - 0.5 * np.asarray(size)
    outside = np.linalg.norm(np.maximum(d, 0), axis=1)
    return outside + np.minimum(d.max(1), 0)


def test_fake_object(clean, clean_frames, tmp_path):
    frames, labels, poses, files = clean_frames
    out, ds, truth = _attack(clean, tmp_path, "fake_object:object=pedestrian,points=60,distance=10")
    a = _last(truth)
    assert (a["start"], a["end"]) == (N // 3, 2 * N // 3)
    for i, k in enumerate(range(a["start"], a["end"])):
        f, c = ds.target[k], frames[k]
        lab = truth.attack_labels("target", f.stamp_ns)
        inj = lab["injected"]
        assert len(f) == len(c) and 20 <= inj.sum() <= 60 and inj.sum() == a["n_injected"][i]
        assert np.array_equal(f.points[~inj], c.points[~inj]) and np.array_equal(f.t, c.t)
        q = transform_points(invert(np.asarray(a["T_sensor_box"][i])), f.points[inj])
        assert np.abs(_box_sdf(q, a["size"])).max() < 0.1
        # same rays, shorter ranges; the real returns they replaced are recorded as removed
        u0 = c.points[inj] / np.linalg.norm(c.points[inj], axis=1, keepdims=True)
        u1 = f.points[inj] / np.linalg.norm(f.points[inj], axis=1, keepdims=True)
        assert np.abs(u0 - u1).max() < 1e-9
        assert (np.linalg.norm(f.points[inj], axis=1) < np.linalg.norm(c.points[inj], axis=1) + 0.1).all()
        assert np.array_equal(lab["removed"], c.points[inj])
        assert (truth.labels("target", f.stamp_ns)[inj] == -1).all()
        # standing on the ground 10 m ahead: box centre horizontal range 10 m in the level frame
        Tsb = np.asarray(a["T_sensor_box"][i])
        cw = poses[k][:3, :3] @ Tsb[:3, 3]
        assert np.hypot(cw[0], cw[1]) == pytest.approx(10.0)
    _check_untouched(out, files, set(range(a["start"], a["end"])))
    _check_tables(out, truth, set(range(a["start"], a["end"])), "fake_object")


def test_removal_of_an_actor(clean, clean_frames, tmp_path):
    frames, labels, poses, files = clean_frames
    out, ds, truth = _attack(clean, tmp_path, "removal:start=3,end=7")
    a = _last(truth)
    actor = a["actor"]
    assert a["actor_kind"] in ("pedestrian", "runner", "jumper", "standing", "sitting") and a["chosen"]
    for k in range(3, 7):
        f, c, lk = ds.target[k], frames[k], labels[k]
        hit = lk == actor
        assert hit.sum() > 0
        assert np.array_equal(f.points, c.points[~hit]) and np.array_equal(f.intensity, c.intensity[~hit])
        lab = truth.attack_labels("target", f.stamp_ns)
        assert not lab["injected"].any() and np.array_equal(lab["removed"], c.points[hit])
        assert np.array_equal(truth.labels("target", f.stamp_ns), lk[~hit])
    _check_untouched(out, files, set(range(3, 7)))
    _check_tables(out, truth, set(range(3, 7)), "removal")


@pytest.mark.parametrize("spec, kind", [("delay:delay=0.2", "delay"), ("replay:lag=0.5,start=6,end=9", "replay")])
def test_replay_and_delay(clean, clean_frames, tmp_path, spec, kind):
    frames, labels, poses, files = clean_frames
    out, ds, truth = _attack(clean, tmp_path, spec)
    a = _last(truth)
    lag = 0.2 if kind == "delay" else 0.5
    af = truth.attack_frames()
    ks = range(a["start"], a["end"])
    assert list(ds.target.stamps_ns) == [f.stamp_ns for f in frames]  # stamps unchanged
    for i, k in enumerate(ks):
        j = a["source_frames"][i]
        assert j < k and abs((frames[k].stamp - frames[j].stamp) - lag) < 0.06
        f, src = ds.target[k], frames[j]
        assert len(f) == len(src) and np.array_equal(f.t, src.t) and np.array_equal(f.intensity, src.intensity)
        r0, r1 = np.linalg.norm(src.points, axis=1), np.linalg.norm(f.points, axis=1)
        assert np.abs(f.points / r1[:, None] - src.points / r0[:, None]).max() < 1e-9
        assert 0.015 < np.std(r1 - r0) < 0.025 and np.abs(r1 - r0).max() < 0.15
        assert af["time_shift"][k] == pytest.approx((frames[k].stamp_ns - src.stamp_ns) * 1e-9, abs=1e-9)
        assert truth.attack_labels("target", f.stamp_ns)["injected"].all()
        assert (truth.labels("target", f.stamp_ns) == -1).all()
    _check_untouched(out, files, set(ks))
    _check_tables(out, truth, set(ks), kind)


def test_replay_needs_an_earlier_frame(clean, tmp_path):
    with pytest.raises(ConfigError, match="'lag'.*5.0 s earlier"):
        attack_dataset(clean, tmp_path / "x", ["replay"])
    assert not (tmp_path / "x").exists()


def test_freeze(clean, clean_frames, tmp_path):
    frames, labels, poses, files = clean_frames
    out, ds, truth = _attack(clean, tmp_path, "freeze:start=3,end=8")
    f0 = frames[3]
    for k in range(4, 8):
        f = ds.target[k]
        assert f.stamp_ns == frames[k].stamp_ns
        assert np.array_equal(f.points, f0.points) and np.array_equal(f.t, f0.t)
        assert np.array_equal(f.intensity, f0.intensity)
    af = truth.attack_frames()
    assert af["time_shift"][7] == pytest.approx((frames[7].stamp_ns - frames[3].stamp_ns) * 1e-9, abs=1e-9)
    _check_untouched(out, files, set(range(4, 8)))  # frame 3 is the genuine frame being repeated
    _check_tables(out, truth, set(range(4, 8)), "freeze")


def test_drift_stamps(clean, clean_frames, tmp_path):
    frames, labels, poses, files = clean_frames
    out, ds, truth = _attack(clean, tmp_path, "drift:mode=stamps,rate=0.004,start=4,end=10")
    old = [f.stamp_ns for f in frames]
    new = list(ds.target.stamps_ns)
    assert all(b > a for a, b in zip(new, new[1:], strict=False))
    clean_truth = read_truth(clean / "truth").frames
    for k in range(N):
        shift = 0.004 * (k - 4 + 1) if 4 <= k < 10 else 0.0
        assert (new[k] - old[k]) * 1e-9 == pytest.approx(shift, abs=1e-9)
        assert np.array_equal(ds.target[k].points, frames[k].points)
        assert truth.frames["t_true"][k] == clean_truth["t_true"][k]
        assert truth.frames["stamp"][k] == pytest.approx(new[k] * 1e-9, abs=1e-9)
        assert truth.frames["offset_true"][k] == pytest.approx(truth.frames["t_true"][k] - new[k] * 1e-9, abs=1e-8)
        assert np.array_equal(truth.labels("target", new[k]), labels[k])  # label files renamed with the frame
        assert truth.attack_frames()["time_shift"][k] == pytest.approx(shift, abs=1e-9)
    assert not (out / "target" / "frames" / f"{old[5]}.npz").exists()
    _check_tables(out, truth, set(range(4, 10)), "drift")
    with pytest.raises(ConfigError, match="'rate'.*increasing"):
        attack_dataset(clean, tmp_path / "y", ["drift:mode=stamps,rate=0.05,start=2,end=6"])


def test_drift_points(clean, clean_frames, tmp_path):
    frames, *_ = clean_frames
    out, ds, truth = _attack(clean, tmp_path, "drift:rate=0.05,start=2,end=5")
    for k in range(2, 5):
        d = ds.target[k].points - frames[k].points
        assert np.allclose(d, [0.0, 0.05 * (k - 1), 0.0], atol=1e-9)
    _check_tables(out, truth, {2, 3, 4}, "drift")


def test_relocate_default(clean, clean_frames, tmp_path):
    frames, labels, poses, files = clean_frames
    out, ds, truth = _attack(clean, tmp_path, "relocate:yaw=90,shift=20")
    A = make_T(rot_z(np.pi / 2), [20.0, 0.0, 0.0])
    assert np.allclose(_last(truth)["T_fake_true"], A)
    for k in range(4, 8):
        assert np.abs(ds.target[k].points - transform_points(A, frames[k].points)).max() < 1e-9
        assert np.array_equal(truth.labels("target", frames[k].stamp_ns), labels[k])  # same points, moved
    _check_untouched(out, files, set(range(4, 8)))
    _check_tables(out, truth, set(range(4, 8)), "relocate")


def _real_like(root: Path, T_target=None, fmt="pcd", n=9) -> Path:
    """A recording laid out as a dataset (no truth/): a ground plane and a post, fixed sensors."""
    rng = np.random.default_rng(0)
    with DatasetWriter(root, name="real-like", frame_format=fmt) as w:
        w.add_scanner(ScannerInfo("ref", "reference", "vlp16", "spinning", 10.0, np.eye(4), "gnss"))
        w.add_scanner(ScannerInfo("lidar", "target", "livox", "non_repetitive", 10.0, T_target, "ntp"))
        for k in range(n):
            g = np.column_stack([rng.uniform(2, 30, 3000), rng.uniform(-10, 10, 3000), rng.normal(-1.5, 0.01, 3000)])
            post = np.column_stack([rng.normal(8, 0.1, 200), rng.normal(2, 0.1, 200), rng.uniform(-1.5, 0.5, 200)])
            pts = np.concatenate([g, post])
            for name in ("ref", "lidar"):
                w.write_frame(name, Frame(pts, 1_000_000_000 + k * 100_000_000 + (7 if name == "lidar" else 0),
                                          t=np.sort(rng.uniform(0, 0.1, len(pts))),
                                          intensity=rng.uniform(0, 100, len(pts)).astype(np.float32)))
    return root


def test_real_recording_without_truth(tmp_path):
    T = make_T(rot_z(0.3), [1000.0, 2000.0, 30.0])
    src = _real_like(tmp_path / "rec", T_target=T)
    x, y, z = transform_points(T, np.array([[8.0, 2.0, -0.5]]))[0].tolist()  # the post, in the world
    out = attack_dataset(src, tmp_path / "att", ["tree:start=1,end=4,points=500,distance=12",
                                                 f"removal:x={x!r},y={y!r},z={z!r},radius=0.8,start=5,end=8"])
    ds = load_dataset(out)
    truth = ds.truth()
    assert len(truth) == 9 and not (out / "truth" / "frames.csv").exists()
    tree, rem = truth.attacks
    assert tree["pose_source"].endswith("T_world_sensor (fixed)")
    assert tree["z"] == pytest.approx(30.0 - 1.5, abs=0.05)  # ground from the frame's own points
    clean = load_dataset(src).target
    for k in range(1, 4):
        f = ds.target[k]
        assert len(f) == len(clean[k]) + 500 and f.source.suffix == ".pcd"
        assert truth.attack_labels("lidar", f.stamp_ns)["injected"].sum() == 500
    for k in range(5, 8):
        c = clean[k]
        gone = np.linalg.norm(c.points - [8.0, 2.0, -0.5], axis=1) <= 0.8
        assert 0 < gone.sum() < 200 and np.array_equal(ds.target[k].points, c.points[~gone])
        assert np.allclose(truth.attack_labels("lidar", c.stamp_ns)["removed"], c.points[gone])
    assert list(truth.attack_frames()["attack"]) == ["none"] + ["tree"] * 3 + ["none"] + ["removal"] * 3 + ["none"]
    assert truth.attack_labels("lidar", clean[0].stamp_ns) is None
    assert not truth.attack_labels("lidar", clean[0].stamp_ns, n_points=5)["injected"].any()
    for k in range(9):  # the reference is never touched
        assert np.array_equal(ds.reference[k].points, load_dataset(src).reference[k].points)


def test_without_pose_or_labels_the_error_says_what_to_give(tmp_path):
    src = _real_like(tmp_path / "rec", T_target=None, fmt="npz", n=6)
    with pytest.raises(ConfigError, match="'frame'.*target pose.*frame=sensor"):
        attack_dataset(src, tmp_path / "a", ["tree"])
    with pytest.raises(ConfigError, match="'actor'.*labels.*x,y,z"):
        attack_dataset(src, tmp_path / "a", ["removal"])
    assert not (tmp_path / "a").exists()
    out = attack_dataset(src, tmp_path / "b", ["tree:frame=sensor,points=300,distance=10", "fake_object"])
    tree = read_truth(out / "truth").attacks[0]
    assert tree["x"] == pytest.approx(10.0) and tree["y"] == pytest.approx(0.0)
    assert tree["z"] == pytest.approx(-1.5, abs=0.05)
    fo = read_truth(out / "truth").attacks[1]
    assert fo["level_frame"].startswith("sensor frame") and min(fo["n_injected"]) >= 20
    with pytest.raises(InputError, match="exists"):
        attack_dataset(src, tmp_path / "b", ["freeze"])


def test_relocate_from_another_dataset(clean, clean_frames, tmp_path):
    frames, *_ = clean_frames
    other = _real_like(tmp_path / "other", fmt="ply", n=3)
    out, ds, truth = _attack(clean, tmp_path, f"relocate:source={other},start=2,end=6")
    src = load_dataset(other).target
    for k in range(2, 6):
        f, s = ds.target[k], src[(k - 2) % 3]
        assert np.allclose(f.points, s.points) and f.t is not None and f.intensity is not None
        assert (truth.labels("target", f.stamp_ns) == -1).all()
    _check_tables(out, truth, set(range(2, 6)), "relocate")


def test_overlapping_attacks_compose_and_append(clean, clean_frames, tmp_path):
    frames, labels, *_ = clean_frames
    out = attack_dataset(clean, tmp_path / "o", ["tree:start=2,end=8,points=1000", "removal:start=4,end=6",
                                                 "delay:start=6,end=8"], seed=4)
    apply_attacks(out, ["drift:mode=stamps,start=9,end=11"], seed=4)
    truth = read_truth(out / "truth")
    af = truth.attack_frames()
    assert list(af["attack"][:9]) == ["none"] * 2 + ["tree"] * 2 + ["tree+removal"] * 2 + ["tree+delay"] * 2 + [
        "none"]
    assert [a["kind"] for a in truth.attacks] == ["tree", "removal", "delay", "drift"]
    assert [a["stream"] for a in truth.attacks] == [0, 1, 2, 3]
    ds = load_dataset(out)
    for k in range(N):
        lab = truth.attack_labels("target", int(ds.target.stamps_ns[k]), n_points=len(ds.target[k]))
        assert lab["injected"].sum() == af["n_injected"][k] and len(lab["removed"]) == af["n_removed"][k]
        assert len(truth.labels("target", int(ds.target.stamps_ns[k]))) == len(ds.target[k])
    # removal of the actor kept the tree points; delayed frames 6, 7 carry frames 4, 5 as attacked (tree, no actor)
    k4 = ds.target[4]
    assert af["n_injected"][4] == 1000 and af["n_removed"][4] == (labels[4] == truth.attacks[1]["actor"]).sum()
    assert np.allclose(ds.target[6].points, k4.points, atol=0.2) and len(ds.target[6]) == len(k4)
    # the same seed gives the same attacked dataset
    again = attack_dataset(clean, tmp_path / "o2", ["tree:start=2,end=8,points=1000", "removal:start=4,end=6",
                                                    "delay:start=6,end=8"], seed=4)
    for k in range(2, 8):
        assert np.array_equal(load_dataset(again).target[k].points, ds.target[k].points)


def test_cli_attack_and_simulate_attack(clean, tmp_path, capsys):
    assert main(["attack", str(clean), "--out", str(tmp_path / "c"), "--attack", "tree:start=2,end=5",
                 "--attack", "delay:start=6,end=9", "--seed", "2", "--quiet"]) == 0
    truth = read_truth(tmp_path / "c" / "truth")
    assert list(truth.attack_frames()["attack"]).count("tree") == 3
    assert main(["attack", str(clean), "--out", str(tmp_path / "d"), "--attack", "tree:height=-2", "--quiet"]) == 3
    assert "'height'" in capsys.readouterr().err
    out = tmp_path / "s"
    assert main(["simulate", "rooftop", "--frames", "8", "--seed", "2", "--out", str(out), "--quiet",
                 "--attack", "tree:start=2,end=4", "--attack", "delay:delay=0.2,start=5"]) == 0
    truth = read_truth(out / "truth")
    af = read_table(out / "truth" / "attack_frames.csv", ["frame"], text_columns=["attack"])
    assert len(af["frame"]) == len(truth) == len(load_dataset(out).target)
    assert list(af["attack"][:6]) == ["none", "none", "tree", "tree", "none", "delay"]
    meta = json.loads((out / "dataset.json").read_text())
    assert [a["kind"] for a in meta["simulation_run"]["attacks"]] == ["tree", "delay"]
    stamps = load_dataset(out).target.stamps_ns
    assert truth.attack_labels("target", int(stamps[2]))["injected"].sum() == 4096
    assert (truth.labels("target", int(stamps[2])) == -1).sum() == 4096
    # the same as attacking the clean run afterwards with the same seed
    plain = simulate("rooftop", tmp_path / "p", frames=8, seed=2, progress=False)
    again = attack_dataset(plain, tmp_path / "pa", ["tree:start=2,end=4", "delay:delay=0.2,start=5"], seed=2)
    for a, b in zip(load_dataset(out).target, load_dataset(again).target, strict=True):
        assert a.stamp_ns == b.stamp_ns and np.array_equal(a.points, b.points)
    assert (out / "truth" / "attack_frames.csv").read_text() == (again / "truth" / "attack_frames.csv").read_text()


def test_clean_simulation_has_attack_frames(clean):
    af = read_truth(clean / "truth").attack_frames()
    assert (clean / "truth" / "attack_frames.csv").is_file() and set(af["attack"]) == {"none"}
    assert len(af["frame"]) == N and not af["n_injected"].any()
    assert read_frame(next((clean / "target" / "frames").iterdir())).points.shape[1] == 3
