"""G-ICP registration behind one interface, with small_gicp (default) and Open3D backends.

``register(target_points, source_points, T_target_source_init, cfg)`` returns a
:class:`RegistrationResult` holding ``T_target_source``, an information matrix fit to be the covariance
of a GTSAM ``Pose3`` factor, fitness, inlier RMSE, and per-point residuals with their Mahalanobis
distances under the G-ICP covariances (the integrity tests use them).

Information matrix. Both backends are evaluated the same way at the solution: G-ICP's Gauss-Newton
Hessian ``H = sum J_i^T W_i J_i`` with ``W_i = (C_t + R C_s R^T)^-1`` over the inlier correspondences
(``J_i`` for the right perturbation ``T exp(xi)``, ``xi = [omega, v]``, GTSAM's Pose3 tangent order).
G-ICP covariances are shapes, not noise (small_gicp regularises their eigenvalues to 1, 1, 1e-3), so
``H`` is scaled by the residual variance ``s^2 = sum r^T W r / (3 n - 6)`` measured at the solution:
``information = H / s^2 / inflation``. ``inflation`` (default 1) accounts for correlated residuals of
neighbouring points; it is calibrated against ground truth by the estimator's NEES.
"""

from __future__ import annotations

import time
from dataclasses import dataclass, field

import numpy as np
from scipy.spatial import cKDTree

from lidar_fg.config import Config


@dataclass
class RegistrationConfig(Config):
    backend: str = "small_gicp"  # or "open3d"
    voxel_size: float = 0.2  # downsampling of both clouds
    # neighbours for the covariances; 10 is too few for dense spinning scans (in a probe the covariances became
    # lines along a ring; 20-40 fixed it)
    num_neighbors: int = 20
    max_correspondence_distance: float = 1.0
    max_iterations: int = 30
    # small_gicp's OpenMP threads. 1: with 2, idle threads spin-wait after each parallel region and take the CPU from
    # everything else; measured on a 2-core machine, a 22-frame rooftop sync: alone 8.5 s (2) vs 9.4 s (1), two syncs
    # at once 20.1 s each (2) vs 9.5-10.2 s (1): run one stream per core rather than threads per registration
    num_threads: int = 1
    inflation: float = 1.0  # information divided by this (residual correlation), see module docstring
    min_inliers: int = 50

    choices = {"backend": ("small_gicp", "open3d")}


@dataclass
class RegistrationResult:
    T_target_source: np.ndarray
    information: np.ndarray  # 6x6, [rotation, translation] (GTSAM Pose3 tangent order)
    fitness: float  # fraction of (downsampled) source points with a correspondence
    inlier_rmse: float  # m, Euclidean
    converged: bool
    iterations: int
    num_inliers: int
    residual_scale: float  # s, the measured residual scale (unitless under G-ICP shapes)
    source_points: np.ndarray = field(repr=False)  # downsampled source points, source frame
    residuals: np.ndarray = field(repr=False)  # (n, 3) target - T source for each source point (NaN: no match)
    mahalanobis2: np.ndarray = field(repr=False)  # (n,) r^T W r / s^2 (NaN: no match)
    seconds: float = 0.0

    @property
    def covariance(self) -> np.ndarray:
        return np.linalg.inv(self.information)

    @property
    def sigmas(self) -> np.ndarray:
        """Standard deviations [rx, ry, rz (rad), tx, ty, tz (m)]."""
        return np.sqrt(np.diag(self.covariance))

    @property
    def ok(self) -> bool:
        return self.num_inliers > 0 and np.all(np.isfinite(self.information))

    def __repr__(self) -> str:
        s = self.sigmas if self.ok else np.full(6, np.nan)
        return (
            f"RegistrationResult(t={np.round(self.T_target_source[:3, 3], 3).tolist()}, fitness={self.fitness:.3f}, "
            f"rmse={self.inlier_rmse:.4f} m, inliers={self.num_inliers}, iters={self.iterations}, "
            f"sigma_t={np.round(s[3:], 4).tolist()} m, sigma_r={np.round(np.degrees(s[:3]), 3).tolist()} deg, "
            f"{self.seconds * 1e3:.1f} ms)"
        )


def _skew(p: np.ndarray) -> np.ndarray:
    z = np.zeros(len(p))
    return np.stack(
        [
            np.stack([z, -p[:, 2], p[:, 1]], -1),
            np.stack([p[:, 2], z, -p[:, 0]], -1),
            np.stack([-p[:, 1], p[:, 0], z], -1),
        ],
        axis=1,
    )


def gicp_terms(
    T: np.ndarray,
    src: np.ndarray,
    src_cov: np.ndarray,
    tgt: np.ndarray,
    tgt_cov: np.ndarray,
    max_dist: float,
    tgt_tree: cKDTree | None = None,
) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """Correspondences and G-ICP terms at pose ``T`` (target <- source).

    Returns (nearest target index or -1, residuals (n, 3), weights W (n, 3, 3), Jacobians J (n, 3, 6)).
    """
    R, t = T[:3, :3], T[:3, 3]
    q = src @ R.T + t
    d, nn = (tgt_tree or cKDTree(tgt)).query(q, distance_upper_bound=max_dist)
    ok = np.isfinite(d)
    nn = np.where(ok, nn, -1)
    r = np.full((len(src), 3), np.nan)
    W = np.full((len(src), 3, 3), np.nan)
    J = np.full((len(src), 3, 6), np.nan)
    if ok.any():
        r[ok] = tgt[nn[ok]] - q[ok]
        C = tgt_cov[nn[ok]] + R @ src_cov[ok] @ R.T
        W[ok] = np.linalg.inv(C)
        J[ok, :, :3] = R @ _skew(src[ok])
        J[ok, :, 3:] = -R
    return nn, r, W, J


def _finish(T, src: PreparedCloud, tgt: PreparedCloud, cfg, converged, iterations, t0) -> RegistrationResult:
    nn, r, W, J = gicp_terms(T, src.points, src.covs, tgt.points, tgt.covs, cfg.max_correspondence_distance, tgt.tree)
    src = src.points
    ok = nn >= 0
    n = int(ok.sum())
    m2 = np.full(len(src), np.nan)
    info = np.full((6, 6), np.nan)
    s2 = np.nan
    if n >= max(cfg.min_inliers, 3):
        m2_raw = np.einsum("ni,nij,nj->n", r[ok], W[ok], r[ok])
        s2 = float(m2_raw.sum() / max(3 * n - 6, 1))
        H = np.einsum("nki,nkl,nlj->ij", J[ok], W[ok], J[ok])
        info = H / s2 / cfg.inflation
        m2[ok] = m2_raw / s2
    rmse = float(np.sqrt(np.mean(np.sum(r[ok] ** 2, axis=1)))) if n else np.nan
    return RegistrationResult(
        T_target_source=T,
        information=info,
        fitness=n / max(len(src), 1),
        inlier_rmse=rmse,
        converged=converged,
        iterations=iterations,
        num_inliers=n,
        residual_scale=float(np.sqrt(s2)),
        source_points=src,
        residuals=r,
        mahalanobis2=m2,
        seconds=time.perf_counter() - t0,
    )


@dataclass
class PreparedCloud:
    """A downsampled cloud with G-ICP covariances (and the backend's search structure), reusable as a target."""

    points: np.ndarray
    covs: np.ndarray
    backend_cloud: object = field(repr=False, default=None)
    backend_tree: object = field(repr=False, default=None)
    _tree: cKDTree | None = field(repr=False, default=None)

    def __len__(self) -> int:
        return len(self.points)

    @property
    def tree(self) -> cKDTree:
        if self._tree is None:
            self._tree = cKDTree(self.points)
        return self._tree


def prepare(points: np.ndarray, cfg: RegistrationConfig) -> PreparedCloud:
    """Downsample and estimate covariances once (a base map is prepared once and registered against often).

    Non-finite points are left out; a cloud with too few points for covariances (fewer than
    ``cfg.num_neighbors`` after downsampling) is prepared empty, and :func:`register` fails on it cleanly."""
    points = np.ascontiguousarray(points, dtype=np.float64).reshape(-1, 3)
    points = points[np.isfinite(points).all(axis=1)]
    if len(points) < cfg.num_neighbors:
        return PreparedCloud(np.zeros((0, 3)), np.zeros((0, 3, 3)))
    if cfg.backend == "small_gicp":
        import small_gicp

        pc, tree = small_gicp.preprocess_points(
            points, downsampling_resolution=cfg.voxel_size, num_neighbors=cfg.num_neighbors, num_threads=cfg.num_threads
        )
        if pc.size() < cfg.num_neighbors:  # everything in a few voxels
            return PreparedCloud(np.zeros((0, 3)), np.zeros((0, 3, 3)))
        pts = pc.points()[:, :3].copy()
        covs = np.asarray(pc.covs())[:, :3, :3].copy()
        return PreparedCloud(pts, covs, pc, tree)
    import open3d as o3d

    pc = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(points)).voxel_down_sample(cfg.voxel_size)
    pc.estimate_covariances(o3d.geometry.KDTreeSearchParamKNN(cfg.num_neighbors))
    covs = np.asarray(pc.covariances).copy()
    # the same plane regularisation as small_gicp: eigenvalues (1, 1, 1e-3)
    _, V = np.linalg.eigh(covs)
    covs = V @ np.diag([1e-3, 1.0, 1.0]) @ np.swapaxes(V, 1, 2)
    pc.covariances = o3d.utility.Matrix3dVector(covs)
    return PreparedCloud(np.asarray(pc.points).copy(), covs, pc, None)


def register(
    target: np.ndarray | PreparedCloud,
    source: np.ndarray | PreparedCloud,
    T_target_source_init: np.ndarray | None = None,
    cfg: RegistrationConfig | None = None,
) -> RegistrationResult:
    """G-ICP of ``source`` onto ``target``; ``T_target_source`` maps source points into the target frame."""
    cfg = cfg or RegistrationConfig()
    t0 = time.perf_counter()
    T0 = np.eye(4) if T_target_source_init is None else np.asarray(T_target_source_init, dtype=np.float64)
    tgt = target if isinstance(target, PreparedCloud) else prepare(target, cfg)
    src = source if isinstance(source, PreparedCloud) else prepare(source, cfg)
    if len(tgt) < 3 or len(src) < 3:
        return _finish(T0, src, tgt, cfg, False, 0, t0)
    if cfg.backend == "small_gicp":
        import small_gicp

        res = small_gicp.align(
            tgt.backend_cloud,
            src.backend_cloud,
            tgt.backend_tree,
            T0,
            registration_type="GICP",
            max_correspondence_distance=cfg.max_correspondence_distance,
            num_threads=cfg.num_threads,
            max_iterations=cfg.max_iterations,
        )
        T, conv, it = np.asarray(res.T_target_source), bool(res.converged), int(res.iterations)
    else:
        import open3d as o3d

        reg = o3d.pipelines.registration
        res = reg.registration_generalized_icp(
            src.backend_cloud,
            tgt.backend_cloud,
            cfg.max_correspondence_distance,
            T0,
            reg.TransformationEstimationForGeneralizedICP(),
            reg.ICPConvergenceCriteria(max_iteration=cfg.max_iterations),
        )
        T, conv, it = np.asarray(res.transformation), True, cfg.max_iterations
    return _finish(T, src, tgt, cfg, conv, it, t0)
