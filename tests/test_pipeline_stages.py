"""Paper stages a-c on small synthetic scenes with known answers (the simulator-based measurements are
in ``lidar-fg bench pipeline.*``)."""

from __future__ import annotations

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from lidar_fg.geometry import T_from_rpy, invert, make_T, transform_points
from lidar_fg.pipeline.basemap import (
    BaseMapBuilder,
    BaseMapConfig,
    free_space_keys,
    free_window_counts,
    pack_keys,
    unpack_axes,
    voxel_keys,
)
from lidar_fg.pipeline.clean import CleanConfig, common_region, fill_ground, fit_planes
from lidar_fg.pipeline.locate import LocateConfig, global_registration, identify_rig, pose_from_gnss_ahrs
from lidar_fg.pipeline.motion import MotionConfig, ObjectTracker, detect_objects, euclidean_clusters
from lidar_fg.pipeline.preprocess import (
    PreprocessConfig,
    fit_ground_plane,
    level_rotation,
    preprocess_target,
    voxel_downsample,
)
from lidar_fg.types import AhrsSeries, Frame, GnssSeries


def _static_scene(rng, n_ground=6000, n_wall=3000):
    g = np.column_stack([rng.uniform(-20, 20, n_ground), rng.uniform(-20, 20, n_ground), rng.normal(0, 0.01, n_ground)])
    w1 = np.column_stack([rng.uniform(-20, 20, n_wall), np.full(n_wall, 15.0), rng.uniform(0, 4, n_wall)])
    w2 = np.column_stack([np.full(n_wall, -12.0), rng.uniform(-20, 20, n_wall), rng.uniform(0, 3, n_wall)])
    box = np.column_stack([rng.uniform(3, 4, 800), rng.uniform(-6, -4, 800), rng.uniform(0, 1.2, 800)])
    return np.vstack([g, w1, w2, box])


def _person(rng, center, n=150):
    return center + np.column_stack([rng.normal(0, 0.15, n), rng.normal(0, 0.15, n), rng.uniform(0, 1.7, n)])


def test_ground_levelling_recovers_tilt():
    rng = np.random.default_rng(0)
    scene = _static_scene(rng)
    T_world_sensor = T_from_rpy(np.radians(7.0), np.radians(-4.0), np.radians(30.0), t=[0, 0, 1.8])
    pts = transform_points(invert(T_world_sensor), scene)
    cfg = PreprocessConfig(voxel_size=0.0)
    ground = fit_ground_plane(pts, cfg)
    true_up = invert(T_world_sensor)[:3, :3] @ np.array([0, 0, 1.0])
    assert np.degrees(np.arccos(ground.normal @ true_up)) < 0.2
    assert ground.sensor_height == pytest.approx(1.8, abs=0.02)
    R = level_rotation(ground.normal)
    np.testing.assert_allclose(R @ ground.normal, [0, 0, 1], atol=1e-9)
    prepared = preprocess_target(Frame(pts, 0), cfg)
    level_ground = prepared.points[np.abs(prepared.points[:, 2] + 1.8) < 0.05]
    assert len(level_ground) > 5000  # the ground is now horizontal at -1.8 m


def test_voxel_downsample_one_point_per_voxel():
    pts = np.array([[0.01, 0.01, 0.01], [0.02, 0.03, 0.04], [0.5, 0.5, 0.5], [0.11, 0.0, 0.0]])
    assert voxel_downsample(pts, 0.1).tolist() == [0, 2, 3]


SENSOR = np.array([0.0, -3.0, 4.0])


def _raycast_frame(rng, person_xy, n_rays=20000):
    """Ray-cast a frame of ground + walls + a box, and a 0.5 x 0.5 x 1.7 m person, from SENSOR.

    Directions are random each frame (non-repetitive coverage). Returns points and the person mask.
    """
    import open3d as o3d

    def box(size, at):
        m = o3d.geometry.TriangleMesh.create_box(*size)
        m.translate(at)
        return o3d.t.geometry.TriangleMesh.from_legacy(m)

    scene = o3d.t.geometry.RaycastingScene()
    for size, at in [
        ((60, 60, 0.1), (-30, -30, -0.1)),
        ((40, 0.3, 4), (-20, 15, 0)),
        ((0.3, 40, 3), (-12.3, -20, 0)),
        ((1, 2, 1.2), (3, -6, 0)),
    ]:
        scene.add_triangles(box(size, at))
    pid = scene.add_triangles(box((0.5, 0.5, 1.7), (person_xy[0] - 0.25, person_xy[1] - 0.25, 0)))
    az = rng.uniform(-np.pi, np.pi, n_rays)
    el = rng.uniform(-np.radians(60), np.radians(10), n_rays)
    d = np.column_stack([np.cos(el) * np.cos(az), np.cos(el) * np.sin(az), np.sin(el)])
    rays = np.hstack([np.tile(SENSOR, (n_rays, 1)), d]).astype(np.float32)
    ans = scene.cast_rays(o3d.core.Tensor(rays))
    r = ans["t_hit"].numpy()
    ok = np.isfinite(r) & (r < 40)
    pts = SENSOR + d[ok] * (r[ok] + rng.normal(0, 0.02, ok.sum()))[:, None]
    return pts, ans["geometry_ids"].numpy()[ok] == pid


@pytest.mark.parametrize("method", ["voxel_temporal", "elevation_grid"])
def test_basemap_and_motion_detection(method):
    rng = np.random.default_rng(1)
    builder = BaseMapBuilder(BaseMapConfig(method=method, window_s=0.5))
    frames = []
    for k in range(60):  # 6 s; no frame is free of the walker
        t = 0.1 * k
        p, is_person = _raycast_frame(rng, (-8.0 + 1.2 * t, 0.0))
        frames.append((p, is_person, t))
        builder.add(p, t, origin=SENSOR)
    bm = builder.build()
    assert bm.n_windows == 12
    recall, false_rate = [], []
    for k, (p, is_person, t) in enumerate(frames[::7]):
        moving, clusters = detect_objects(p, bm, k, t, MotionConfig())
        assert len(clusters) == 1
        recall.append(moving[is_person].mean())
        false_rate.append(moving[~is_person].mean())
    assert np.mean(recall) > 0.9
    assert np.mean(false_rate) < 0.01


def test_free_space_voxels_and_window_counts():
    # one ray along +x from the origin to a return at 2.05 m, voxels of 0.2 m: floor((2.05 - 1.5 * 0.2) / 0.2) = 8
    # samples at 0.1, 0.3, ..., 1.5 m pass voxels x = 0..7 (not 8-10, the return's and the 1.5 voxels before it)
    keys = free_space_keys(np.array([[2.05, 0.01, 0.01]]), np.zeros(3), 0.2, 10, np.random.default_rng(0))
    np.testing.assert_array_equal(keys, pack_keys(np.column_stack([np.arange(8), np.zeros(8), np.zeros(8)])))
    # many random rays: the same voxel set as float64 samples up to a voxel boundary (~1e-5 voxel), sorted, unique
    rng = np.random.default_rng(1)
    pts = rng.uniform(-30, 30, (3000, 3))
    origin = np.array([1.03, -2.2, 0.7])
    d = pts - origin
    r = np.linalg.norm(d, axis=1)
    n = np.floor((r - 1.5 * 0.2) / 0.2).astype(int).clip(min=0)
    ray = np.repeat(np.arange(len(pts)), n)
    i = np.arange(n.sum()) - np.repeat(np.cumsum(n) - n, n)
    samples = origin + d[ray] * ((i + 0.5) * 0.2 / r[ray])[:, None]
    expected = np.unique(voxel_keys(samples, 0.2))
    got = free_space_keys(pts, origin, 0.2, 10**6, rng)
    # measured (this seed, deterministic): 9 of 349,875 voxels differ, all at float32 voxel boundaries
    assert np.all(np.diff(got) > 0) and len(np.setxor1d(got, expected)) <= 10 and len(got) > 50_000
    # window counts: voxel a free in windows 0 and 1, occupied in window 1; b free in window 0 twice (two frames)
    a, b, c = pack_keys(np.array([[0, 0, 0], [5, -3, 2], [40, 7, -1]]))
    occupied = [np.array([c]), np.array([a, c])]
    free = [[np.array([a, b]), np.array([b])], [np.array([a])]]
    keys = np.array(sorted([a, b, c]))
    want = {a: 1, b: 1, c: 0}
    box = (np.array([0, -3, -1]), np.array([40, 7, 2]))
    for bx in (None, box):  # by sorting and on the dense mask
        np.testing.assert_array_equal(free_window_counts(keys, occupied, free, bx), [want[k] for k in keys])
    # a box that misses a key: counted by sorting, not written into a neighbouring voxel
    small = (np.array([0, -3, -1]), np.array([39, 7, 2]))
    np.testing.assert_array_equal(free_window_counts(keys, occupied, free, small), [want[k] for k in keys])
    # an origin just below a voxel boundary (0.6 / 0.2 = 2.9999999999999996) and level rays: the origin's own voxel
    # layer, as in float64, and the builder's box holds every free voxel
    origin = np.array([0.3, -0.7, 0.6])
    ang = np.linspace(0, 2 * np.pi, 200, endpoint=False)
    level = origin + np.column_stack([10 * np.cos(ang), 10 * np.sin(ang), np.zeros(200)])
    z = unpack_axes(free_space_keys(level, origin, 0.2, 1000, np.random.default_rng(0)))[2]
    assert set(z) == {2}
    builder = BaseMapBuilder(BaseMapConfig(min_windows=1))
    for t in range(3):
        builder.add(level, 0.5 * t, origin=origin)
    assert len(builder.build()) > 0


def test_clusters_and_tracks():
    rng = np.random.default_rng(2)
    builder = BaseMapBuilder(BaseMapConfig())
    for k in range(20):
        builder.add(_static_scene(rng, 3000, 1500), 0.1 * k)
    bm = builder.build()
    # the static scene is re-sampled at random each frame (not ray cast), which leaves a few unexplained points:
    # a 10-point minimum keeps those out; the two 150-point people are what is tested
    mcfg = MotionConfig(min_cluster_points=10)
    tracker = ObjectTracker(mcfg)
    for k in range(15):
        t = 0.1 * k
        p = np.vstack(
            [_static_scene(rng, 3000, 1500), _person(rng, [-8 + 1.5 * t, 2, 0]), _person(rng, [5, 8 - 1.0 * t, 0])]
        )
        _, clusters = detect_objects(p, bm, k, t, mcfg)
        assert len(clusters) == 2
        tracker.update(clusters, t)
    assert len(tracker.tracks) == 2
    v = sorted(tuple(np.round(tr.velocity()[:2], 0)) for tr in tracker.tracks)
    assert v == [(0.0, -1.0), (2.0, 0.0)] or np.allclose(
        sorted(np.linalg.norm(tr.centroids[-1, :2] - tr.centroids[0, :2]) / 1.4 for tr in tracker.tracks),
        [1.0, 1.5],
        atol=0.15,
    )
    labels = euclidean_clusters(np.vstack([_person(rng, [0, 0, 0]), _person(rng, [3, 0, 0]), [[10, 10, 10]]]), 0.5, 5)
    assert labels.max() == 1 and labels[-1] == -1


def test_identify_rig_and_initial_pose():
    rng = np.random.default_rng(3)
    builder = BaseMapBuilder(BaseMapConfig())
    for k in range(20):
        builder.add(_static_scene(rng, 3000, 1500), 0.1 * k)
    bm = builder.build()
    rig = lambda t: np.array([-6 + 1.2 * t, -2.0, 0.0])  # noqa: E731
    tracker = ObjectTracker()
    for k in range(20):
        t = 100.0 + 0.1 * k
        p = np.vstack([_static_scene(rng, 3000, 1500), _person(rng, rig(t - 100)), _person(rng, [6, 6 - t + 100, 0])])
        _, cl = detect_objects(p, bm, k, t, MotionConfig())
        tracker.update(cl, t)
    gt = 100.0 + np.arange(0, 2.0, 0.1)
    ant = np.array([rig(t - 100) + [0, 0, 2.0] for t in gt])
    gnss = GnssSeries(gt, ant, np.full(len(gt), 0.02))
    obs = identify_rig(tracker.tracks, gnss, LocateConfig())
    assert obs is not None and len(obs.clusters) >= 15
    assert np.all(np.linalg.norm(obs.centroids[:, :2] - gnss.position_at(obs.times)[:, :2], axis=1) < 0.2)
    # initial pose: antenna minus the lever arm rotated by the attitude
    ahrs = AhrsSeries([0.0, 10.0], [[0, 0, 90.0], [0, 0, 90.0]], [1.0, 1.0])
    T = pose_from_gnss_ahrs(1.0, 100.0, gnss, ahrs, np.array([0.29, 0, 0]))
    np.testing.assert_allclose(T[:3, 3], rig(1.0) + [0, -0.29, 2.0], atol=1e-9)


def test_planes_fill_and_region():
    rng = np.random.default_rng(4)
    scene = _static_scene(rng)
    planes = fit_planes(scene, CleanConfig())
    kinds = sorted(p.kind for p in planes[:3])
    assert kinds == ["ground", "wall", "wall"]
    ground = next(p for p in planes if p.kind == "ground")
    assert abs(ground.d) < 0.02
    # a 3 m hole in a sloped ground is filled on the plane
    g = np.column_stack([rng.uniform(-10, 10, 20000), rng.uniform(-10, 10, 20000)])
    g = g[np.linalg.norm(g, axis=1) > 1.5]
    z = 0.05 * g[:, 0] + 0.02 * g[:, 1]
    filled = fill_ground(np.column_stack([g, z]), CleanConfig(ground_cell=0.4))
    inside = np.linalg.norm(filled[:, :2], axis=1) < 1.0
    assert inside.sum() >= 15
    np.testing.assert_allclose(filled[inside, 2], 0.05 * filled[inside, 0] + 0.02 * filled[inside, 1], atol=0.02)
    a = np.column_stack([rng.uniform(0, 10, 5000), rng.uniform(0, 10, 5000), np.zeros(5000)])
    b = a + [5, 0, 0]
    region = common_region(a, b, CleanConfig(region_cell=1.0, region_dilate=0))
    assert region.area == pytest.approx(50.0, abs=1.0)
    assert region.contains(np.array([[7.5, 5, 0], [2.5, 5, 0]])).tolist() == [True, False]


def test_global_registration_of_a_levelled_fixed_target():
    rng = np.random.default_rng(5)
    scene = _static_scene(rng, 20000, 8000)
    extra = np.vstack([_person(rng, [x, y, 0], 400) for x, y in [(-5, 5), (8, -9), (12, 4), (-3, -10)]])
    scene = np.vstack([scene, extra])
    T_map_level = make_T(Rotation.from_euler("z", 63, degrees=True).as_matrix(), [4.0, -3.0, 1.5])
    src = transform_points(invert(T_map_level), scene[rng.permutation(len(scene))[:20000]])
    T, fitness = global_registration(src, scene, LocateConfig(seed=0))
    err_t = np.linalg.norm(T[:3, 3] - T_map_level[:3, 3])
    err_r = np.degrees(Rotation.from_matrix(T[:3, :3].T @ T_map_level[:3, :3]).magnitude())
    assert err_t < 0.2 and err_r < 1.0 and fitness > 0.5


def _pole(rng, x, y, n=300, r=0.15, h=3.0):
    a = rng.uniform(0, 2 * np.pi, n)
    return np.column_stack([x + r * np.cos(a), y + r * np.sin(a), rng.uniform(0, h, n)])


def _symmetric_yard(rng, asymmetric: bool):
    """A walled yard, poles and boxes symmetric under a 180 deg turn about the origin (the playground's trap),
    optionally with a few objects that break the symmetry."""
    n = 20000
    parts = [np.column_stack([rng.uniform(-25, 25, n), rng.uniform(-20, 20, n), rng.normal(0, 0.01, n)])]
    for s in (1, -1):
        parts += [
            np.column_stack([rng.uniform(-22, 22, 3000), np.full(3000, 18.0 * s), rng.uniform(0, 3, 3000)]),
            np.column_stack([np.full(3000, 22.0 * s), rng.uniform(-18, 18, 3000), rng.uniform(0, 3, 3000)]),
            rng.uniform([s * 5 - 1, -s * 10 - 0.5, 0], [s * 5 + 1, -s * 10 + 0.5, 1.2], (600, 3)),
        ]
        parts += [_pole(rng, s * x, s * y) for x, y in [(8, 6), (-8, 6), (14, 0), (3, 12), (-12, -9)]]
    if asymmetric:
        parts += [rng.uniform([9, 9, 0], [11, 10.5, 1.0], (600, 3)), rng.uniform([4.5, 13, 0], [6, 14, 2], (600, 3))]
        parts += [_pole(rng, x, y) for x, y in [(6, 6), (7, 3), (10, 4)]]
    return np.vstack(parts)


def _cone_view(scene, T_map_level, half_fov_deg=35.0, max_range=30.0):
    """What a forward-looking (Avia-like) target at ``T_map_level`` sees of ``scene``, in its level frame."""
    p = transform_points(invert(T_map_level), scene)
    az = np.degrees(np.arctan2(p[:, 1], p[:, 0]))
    r = np.linalg.norm(p[:, :2], axis=1)
    return p[(np.abs(az) < half_fov_deg) & (r < max_range) & (r > 1.0)]


@pytest.mark.parametrize("asymmetric", [True, False])
def test_global_registration_rejects_the_flip_of_a_near_symmetric_scene(asymmetric):
    rng = np.random.default_rng(6)
    scene = _symmetric_yard(rng, asymmetric)
    T_map_level = make_T(Rotation.from_euler("z", 63, degrees=True).as_matrix(), [4.0, -3.0, 1.5])
    T_flip = make_T(Rotation.from_euler("z", 63 + 180, degrees=True).as_matrix(), [-4.0, 3.0, 1.5])
    res = global_registration(_cone_view(scene, T_map_level), scene, LocateConfig())
    # the flipped pose is a refined hypothesis in both cases (what the search has to reject)
    assert any(np.linalg.norm(T[:2, 3] - T_flip[:2, 3]) < 0.2 for _, T in res.hypotheses)
    if asymmetric:  # measured: 0.001 m, 0.0 deg; the flip scores 0.78 of the truth
        err_t = np.linalg.norm(res.T_map_level[:3, 3] - T_map_level[:3, 3])
        err_r = np.degrees(Rotation.from_matrix(res.T_map_level[:3, :3].T @ T_map_level[:3, :3]).magnitude())
        assert err_t < 0.1 and err_r < 0.5 and res.score > 0.9
        assert not res.ambiguous and res.score_ratio < 0.85
    else:  # the truth and the flip explain the view equally (ratio 1.0): flagged as unreliable
        assert res.ambiguous and res.score_ratio > 0.95


def _unmapped_yard(rng):
    """A yard a reference at (0, 0, 5) maps only north of itself (ground, a low wall at y = 25 it sees over, two
    poles); south of it, out of its view, a wall of the same shape at y = -25 and three bollards."""
    def ground(y0, y1, n=40000):
        return np.column_stack([rng.uniform(-30, 30, n), rng.uniform(y0, y1, n), rng.normal(0, 0.01, n)])

    def wall(y, n=3000):
        return np.column_stack([rng.uniform(-12, 12, n), np.full(n, float(y)), rng.uniform(0, 1.2, n)])

    north = np.vstack([ground(0, 50), wall(25), _pole(rng, -6, 12), _pole(rng, 5, 15)])
    bollards = [_pole(rng, x, y, n=1500, h=1.0) for x, y in [(-4, -10), (3, -14), (8, -8)]]
    south = np.vstack([ground(-50, 0), wall(-25), *bollards])
    return north, south


def test_global_registration_is_not_verified_where_the_reference_saw_through_the_target():
    """A target that sees only what the reference never mapped: its wall fits the mapped wall turned by 180 deg,
    but its poles then stand where the reference's rays reached the ground. Not verified; a target looking at
    the mapped side is (and is right)."""
    from lidar_fg.pipeline.basemap import reference_free_space

    rng = np.random.default_rng(7)
    north, south = _unmapped_yard(rng)
    origin = np.array([0.0, 0.0, 5.0])
    free = reference_free_space([north], origin, north, 0.4, 30000, np.random.default_rng(0))
    cfg = LocateConfig()
    T_south = make_T(Rotation.from_euler("z", -90, degrees=True).as_matrix(), [0.0, -6.0, 1.5])
    res = global_registration(_cone_view(south, T_south, half_fov_deg=60), north, cfg, free)
    # measured: the best hypothesis faces the mapped wall from behind (its bollards beyond it, where the reference
    # saw the ground over the wall) or the same wall from the front; 13-17 % of their structure contradicted
    assert not res.verified and res.contradicted > cfg.max_contradicted
    assert "free space" in res.describe() or "explains only" in res.describe()
    T_north = make_T(Rotation.from_euler("z", 90, degrees=True).as_matrix(), [0.0, 6.0, 1.5])
    res = global_registration(_cone_view(north, T_north, half_fov_deg=60), north, cfg, free)
    err_t = np.linalg.norm(res.T_map_level[:3, 3] - T_north[:3, 3])
    assert res.verified and res.describe() == "" and err_t < 0.1
    assert res.contradicted < 0.01
    # the contradicted hypotheses were refined and ranked too (each with its share)
    assert len(res.hypothesis_contradicted) == len(res.hypotheses)


def test_global_registration_on_a_simulated_playground(tmp_path):
    """The fixed target of a small simulated playground (8 frames, seed 1: FPFH + RANSAC gave 15.6 m / 21.9 deg
    on 40 frames) located against the reference's map, checked against the simulator's truth."""
    from lidar_fg.io import load_dataset
    from lidar_fg.metrics.pipeline import evaluate_initial_pose
    from lidar_fg.pipeline.run import build_reference_model, initialise_target
    from lidar_fg.sim import simulate

    ds = load_dataset(simulate("playground", tmp_path / "pg", frames=8, seed=1, progress=False))
    ref = build_reference_model(ds.reference)
    init = initialise_target(ref, ds.target)
    e = evaluate_initial_pose(ds, ref, init)
    # measured: 0.016 m, 0.019 deg, score 0.73, runner-up ratio 0.31 (seed 0: 0.071 m, 0.15 deg, ratio 0.40)
    assert init.method == "global_registration"
    assert e["init_t_error_median_m"] < 0.3 and e["init_r_error_median_deg"] < 1.0
    assert not init.global_registration.ambiguous and init.global_registration.score_ratio < 0.6
    assert init.global_registration.verified and not init.pose_problem  # the reference contradicts none of it


def test_ahrs_attitude_interpolates_across_the_roll_and_yaw_wrap():
    """An upside-down scanner's roll crosses +-180 deg between two samples: the pose between them stays upside down."""
    from lidar_fg.types import AhrsSeries, GnssSeries

    ahrs = AhrsSeries(np.array([0.0, 1.0]), np.array([[179.0, 2.0, 179.0], [-179.0, 2.0, -179.0]]), np.ones(2))
    gnss = GnssSeries(np.array([0.0, 1.0]), np.zeros((2, 3)), np.full(2, 0.02))
    T = pose_from_gnss_ahrs(0.5, 0.0, gnss, ahrs, None)
    expected = T_from_rpy(180.0, 2.0, 180.0, degrees=True)[:3, :3]
    angle = Rotation.from_matrix(T[:3, :3].T @ expected).magnitude()
    assert np.degrees(angle) < 1e-6


def test_odometry_accumulates_a_moving_target_and_leaves_a_fixed_one_in_place():
    """A target without pose data: its first frames are accumulated by frame-to-frame G-ICP (a moving target's
    frames smeared into one cloud before, and randomised development seed 309 was located 3 m off)."""
    from lidar_fg.pipeline.run import PipelineConfig, odometry
    from lidar_fg.types import Recording, ScannerInfo

    rng = np.random.default_rng(11)
    scene = _static_scene(rng, 20000, 8000)
    scene = np.vstack([scene, *(_pole(rng, x, y) for x, y in [(6, 6), (-7, 3), (10, -4), (2, -9)])])

    def recording(step_m: float) -> tuple[Recording, list[np.ndarray]]:
        T = [make_T(Rotation.from_euler("z", 20 + 2 * k, degrees=True).as_matrix(), [-3 + step_m * k, 1, 1.5])
             for k in range(5)]
        frames = [Frame(points=transform_points(invert(Tk), scene[rng.permutation(len(scene))[:15000]]),
                        stamp_ns=1_000_000_000 + k * 100_000_000) for k, Tk in enumerate(T)]
        return Recording.from_frames(ScannerInfo("t", "target"), frames), T

    moving, T_true = recording(0.4)
    T_first = odometry(moving, 5, PipelineConfig())
    for k in range(5):
        want = invert(T_true[0]) @ T_true[k]
        assert np.linalg.norm(T_first[k][:3, 3] - want[:3, 3]) < 0.05  # measured: <= 0.3 mm
    fixed, _ = recording(0.0)
    T_fixed = odometry(fixed, 5, PipelineConfig())
    assert np.max(np.linalg.norm(T_fixed[:, :3, 3], axis=1)) < PipelineConfig().moving_m / 4
