"""Paper stages a-c on small synthetic scenes with known answers (the simulator-based measurements are
in ``lidar-fg bench pipeline.*``)."""

from __future__ import annotations

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from lidar_fg.geometry import T_from_rpy, invert, make_T, transform_points
from lidar_fg.pipeline.basemap import BaseMapBuilder, BaseMapConfig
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
