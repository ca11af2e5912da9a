"""G-ICP registration: Jacobians, information matrix, both backends, the real small_gicp pair."""

from __future__ import annotations

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from lidar_fg.geometry import invert, make_T, rotation_angle_deg, transform_points
from lidar_fg.io.frames import read_frame
from lidar_fg.registration import RegistrationConfig, gicp_terms, prepare, register


def _expmap(xi: np.ndarray) -> np.ndarray:
    return make_T(Rotation.from_rotvec(xi[:3]).as_matrix(), xi[3:])  # first-order-equivalent retraction


def _scene(rng, n=30000):
    """Ground, two walls, a box and poles: enough structure to constrain all six degrees of freedom."""
    parts = [
        np.column_stack([rng.uniform(-15, 15, n), rng.uniform(-15, 15, n), rng.normal(0, 0.01, n)]),
        np.column_stack([rng.uniform(-15, 15, n // 2), np.full(n // 2, 12.0), rng.uniform(0, 4, n // 2)]),
        np.column_stack([np.full(n // 2, -9.0), rng.uniform(-15, 15, n // 2), rng.uniform(0, 3, n // 2)]),
        np.column_stack([rng.uniform(2, 3, n // 4), rng.uniform(-4, -2, n // 4), rng.uniform(0, 1.5, n // 4)]),
    ]
    for x, y in [(5, 5), (-4, 7), (8, -6)]:
        a = rng.uniform(0, 2 * np.pi, n // 10)
        parts.append(np.column_stack([x + 0.15 * np.cos(a), y + 0.15 * np.sin(a), rng.uniform(0, 5, n // 10)]))
    return np.vstack(parts)


def test_jacobian_matches_numerical_derivative():
    rng = np.random.default_rng(0)
    src = rng.normal(size=(50, 3)) * 3
    tgt = src + rng.normal(0, 0.05, src.shape)
    cov = np.tile(np.eye(3), (50, 1, 1))
    T = _expmap(np.array([0.01, -0.02, 0.03, 0.1, -0.05, 0.02]))
    nn, r, _, J = gicp_terms(T, src, cov, tgt, cov, max_dist=10.0)
    eps = 1e-6
    for k in range(6):
        d = np.zeros(6)
        d[k] = eps
        # residual r(T exp(d)) with the correspondences held fixed
        q = transform_points(T @ _expmap(d), src)
        num = ((tgt[nn] - q) - r) / eps
        np.testing.assert_allclose(J[:, :, k], num, atol=1e-5)


@pytest.mark.parametrize("backend", ["small_gicp", "open3d"])
def test_recovers_known_transform_with_plausible_sigmas(backend):
    rng = np.random.default_rng(1)
    scene = _scene(rng)
    T_true = make_T(Rotation.from_euler("xyz", [1.0, -0.5, 8.0], degrees=True).as_matrix(), [0.6, -0.3, 0.1])
    tgt = scene + rng.normal(0, 0.02, scene.shape)
    src = transform_points(invert(T_true), scene[rng.permutation(len(scene))]) + rng.normal(0, 0.02, scene.shape)
    res = register(tgt, src, np.eye(4), RegistrationConfig(backend=backend, voxel_size=0.2))
    E = invert(T_true) @ res.T_target_source
    assert np.linalg.norm(E[:3, 3]) < 0.01 and rotation_angle_deg(E[:3, :3]) < 0.05
    assert res.fitness > 0.9 and res.inlier_rmse < 0.2
    s = res.sigmas
    assert np.all(s > 0) and np.all(s[3:] < 0.01) and np.all(np.degrees(s[:3]) < 0.1)
    ok = np.isfinite(res.mahalanobis2)
    assert ok.mean() > 0.9 and len(res.residuals) == len(res.source_points)
    np.testing.assert_allclose(np.linalg.norm(res.residuals[ok], axis=1).mean(), res.inlier_rmse, rtol=0.5)


def test_information_agrees_with_small_gicp_hessian():
    import small_gicp

    rng = np.random.default_rng(2)
    scene = _scene(rng)
    cfg = RegistrationConfig(voxel_size=0.25)
    tgt, src = prepare(scene + rng.normal(0, 0.02, scene.shape), cfg), prepare(scene, cfg)
    res = register(tgt, src, np.eye(4), cfg)
    sg = small_gicp.align(
        tgt.backend_cloud,
        src.backend_cloud,
        tgt.backend_tree,
        res.T_target_source,
        max_correspondence_distance=cfg.max_correspondence_distance,
        max_iterations=1,
    )
    H_ours = res.information * res.residual_scale**2  # undo the residual scaling
    H_sg = np.asarray(sg.H)
    # same ordering ([rotation, translation]) and the same magnitude up to correspondence differences
    np.testing.assert_allclose(np.diag(H_ours), np.diag(H_sg), rtol=0.1)


def test_real_small_gicp_pair(real_data):
    d = real_data / "small_gicp"
    tgt, src = read_frame(d / "target.ply", 0).points, read_frame(d / "source.ply", 0).points
    T_gt = np.loadtxt(d / "T_target_source.txt")
    results = {}
    for backend in ("small_gicp", "open3d"):
        res = register(tgt, src, np.eye(4), RegistrationConfig(backend=backend, voxel_size=0.25))
        E = invert(T_gt) @ res.T_target_source
        # small_gicp's own tests accept 0.2 m / 2.5 deg against this transform; we measured ~9 mm / 0.68 deg
        assert np.linalg.norm(E[:3, 3]) < 0.03 and rotation_angle_deg(E[:3, :3]) < 1.0, backend
        results[backend] = res.T_target_source
    D = invert(results["small_gicp"]) @ results["open3d"]
    assert np.linalg.norm(D[:3, 3]) < 0.005 and rotation_angle_deg(D[:3, :3]) < 0.05


def test_degenerate_input_is_not_a_crash():
    res = register(np.zeros((2, 3)), np.ones((2, 3)), np.eye(4))
    assert not res.ok and res.num_inliers == 0
