"""Position guarantee (stage d): G-ICP of each target frame against the reference base map, solution
remapping along degenerate directions, and frame-to-frame relative poses; see ``docs/similarity.md``.

The pose of a registered target frame is ``T_map_sensor`` at the stamp instant (the start of the sweep,
docs/simulator.md): the sweep is deskewed to its start with a constant-velocity twist.
"""

from __future__ import annotations

import time
from collections.abc import Callable
from dataclasses import dataclass, field, replace

import numpy as np
from scipy.spatial.transform import Rotation

from lidar_fg.geometry import invert, transform_points
from lidar_fg.guarantee.config import PoseConfig
from lidar_fg.guarantee.deskew import deskew
from lidar_fg.pipeline.preprocess import preprocess_target
from lidar_fg.pipeline.run import ReferenceModel
from lidar_fg.registration import PreparedCloud, RegistrationResult, prepare, register
from lidar_fg.types import Frame


@dataclass
class TargetPose:
    """A target frame registered against the reference base map (map frame, pose at the stamp instant)."""

    frame: int
    stamp: float
    T_map_sensor: np.ndarray
    result: RegistrationResult
    points_sensor: np.ndarray = field(repr=False)  # preprocessed and deskewed, sensor frame at the stamp
    t: np.ndarray | None = field(repr=False)  # per-point time since the stamp, s
    index: np.ndarray = field(repr=False)  # into the raw frame's points
    seconds: float = 0.0
    problem: str = ""  # why the frame could not be registered ("" when it was)
    retained: np.ndarray = field(default_factory=lambda: np.zeros(0), repr=False)  # per probe: the fraction of
    # an initial displacement the registration kept (probe_basin)
    probe: np.ndarray | None = field(default=None, repr=False)  # (n, 3) the probes (map frame, m), or None
    T_init: np.ndarray | None = field(default=None, repr=False)  # the pose the registration started from
    # points_sensor downsampled with G-ICP covariances, as the map registration prepared them: the frame-to-frame
    # registration reuses it (register_relative); sequence loops drop it once the next frame has used it
    prepared: PreparedCloud | None = field(default=None, repr=False)

    @property
    def points_map(self) -> np.ndarray:
        return transform_points(self.T_map_sensor, self.points_sensor)

    def __repr__(self) -> str:
        r = self.result
        return (
            f"TargetPose(frame={self.frame}, t={np.round(self.T_map_sensor[:3, 3], 3).tolist()}, "
            f"fitness={r.fitness:.3f}, rmse={r.inlier_rmse:.3f} m, {len(self.points_sensor)} points, "
            f"{self.seconds * 1e3:.1f} ms)"
        )


@dataclass
class Placement:
    """Where a registered frame's points lie for a candidate clock offset ``d`` (s), and how well.

    A target with navigation is placed where its GNSS says it was at ``stamp + d``, fused with the registration
    (which constrains some directions strongly and others, on a flat deck or in a corridor, hardly at all):
    ``shift(d)`` is the map-frame translation to add to the registered pose for candidate ``d`` (None: the
    registered pose for every ``d``). ``covariance`` is the 3x3 map-frame covariance of the sensor position at a
    fixed offset; the time match turns it into offset uncertainty (``docs/similarity.md``, pose coupling)."""

    covariance: np.ndarray
    shift: Callable[[float], np.ndarray] | None = None

    def at(self, d: float) -> np.ndarray:
        return np.zeros(3) if self.shift is None else np.asarray(self.shift(d), float)


def position_covariance(information: np.ndarray, R_map_sensor: np.ndarray) -> np.ndarray:
    """3x3 map-frame covariance of a sensor position from a 6x6 body-frame [rot, trans] information, rotation
    marginalised out. Regularised: a null direction (no structure along it) gets a huge variance, not the zero a
    pseudo-inverse would give."""
    cov = np.linalg.inv(information + np.eye(6) * 1e-9 * max(np.trace(information), 1.0))[3:, 3:]
    return R_map_sensor @ cov @ R_map_sensor.T


def translation_covariance(pose: TargetPose, inflation: float = 1.0) -> np.ndarray:
    """3x3 map-frame covariance of a registered sensor position; huge when the registration failed.
    ``inflation`` divides the G-ICP information (``SyncConfig.map_inflation``)."""
    r = pose.result
    if not r.ok or r.information is None or not np.all(np.isfinite(r.information)):
        return np.eye(3) * 1e6
    return position_covariance(r.information / inflation, pose.T_map_sensor[:3, :3])


def prepare_map(ref: ReferenceModel, cfg: PoseConfig | None = None) -> PreparedCloud:
    """The reference static map (base map + filled ground) prepared once for G-ICP."""
    cfg = cfg or PoseConfig()
    return prepare(ref.map_points, cfg.registration)


def register_target_frame(
    map_cloud: PreparedCloud,
    frame: Frame,
    T_map_sensor_init: np.ndarray,
    cfg: PoseConfig | None = None,
    twist: np.ndarray | None = None,
    probe: np.ndarray | None = None,
) -> TargetPose:
    """G-ICP of one target frame against the prepared base map from its initial pose.

    ``probe`` ((n, 3) or (3,), map frame, m): register again from the initial pose moved by each and correct the
    information for what the registration kept of its start along it (:func:`probe_basin`; the callers probe a
    navigated target along and across its velocity, where a clock error moves its start).

    ``twist`` (body [omega, v] per second) deskews the sweep to its start; the returned pose is
    ``T_map_sensor`` at the stamp instant.
    """
    cfg = cfg or PoseConfig()
    t0 = time.perf_counter()
    prep = preprocess_target(frame, cfg.preprocess, level=False)
    pts, t = prep.points, prep.t
    if cfg.deskew and twist is not None and t is not None and np.any(twist):
        pts = deskew(pts, t, twist)
    src = prepare(pts, cfg.registration)  # once for every registration of this frame
    res = register(map_cloud, src, T_map_sensor_init, cfg.registration)
    if cfg.second_pass and res.ok:
        moved = np.linalg.norm(res.T_target_source[:3, 3] - T_map_sensor_init[:3, 3])
        if moved > cfg.registration.voxel_size / 2:
            res2 = register(map_cloud, src, res.T_target_source, cfg.registration)
            if res2.ok and res2.fitness >= res.fitness - 1e-3:
                res = res2
    T = res.T_target_source
    if cfg.degenerate_ratio > 0 and res.ok:
        T = remap_degenerate(T_map_sensor_init, T, res.information, cfg.degenerate_ratio, cfg.lever_m)
    retained = np.full(0, np.nan)
    if probe is not None and res.ok:
        probe = np.atleast_2d(np.asarray(probe, float))
        probe = probe[np.linalg.norm(probe, axis=1) > 0]
        retained = np.full(len(probe), np.nan)
        for i, p in enumerate(probe):
            res, retained[i] = probe_basin(map_cloud, src, T_map_sensor_init, T, res, p, cfg)
    ok = np.isfinite(retained)
    return TargetPose(frame.index, frame.stamp, T, res, pts, t, prep.index, time.perf_counter() - t0,
                      "" if res.ok else frame_problem(frame, len(res.source_points), res, cfg), retained[ok],
                      probe[ok] if ok.any() else None, T_init=np.asarray(T_map_sensor_init, float), prepared=src)


def probe_basin(
    map_cloud: PreparedCloud, pts: np.ndarray | PreparedCloud, T_init: np.ndarray, T: np.ndarray,
    res: RegistrationResult, probe: np.ndarray, cfg: PoseConfig,
) -> tuple[RegistrationResult, float]:
    """How much of its start a registration keeps along ``probe`` (map frame, m), and its information corrected.

    G-ICP's information is the cost's curvature at the optimum; on a flat deck or along a corridor the cost is flat
    over decimetres and the result stays near wherever it started, though the curvature claims centimetres. For a
    navigated target the start is GNSS at a guessed time, so that bias moves the offset (docs/similarity.md, pose
    coupling). Registered again from ``T_init + probe``, the result moves by ``r |probe|`` along it
    (``x = (1 - r) x_true + r x_init`` to first order). With ``cfg.probe_scales_information`` the information along
    the probe is scaled by ``(1 - r)^2`` and removed beyond ``cfg.max_retained`` (off by default: the placement of
    the time match uses ``r``). Returns (result, r); r is NaN when the probe did not register."""
    T_b = T_init.copy()
    T_b[:3, 3] += probe
    res_b = register(map_cloud, pts, T_b, cfg.registration)
    if not res_b.ok:
        return res, float("nan")
    Tb = res_b.T_target_source
    if cfg.degenerate_ratio > 0:
        Tb = remap_degenerate(T_b, Tb, res_b.information, cfg.degenerate_ratio, cfg.lever_m)
    n = float(np.linalg.norm(probe))
    u = probe / n
    r = float(np.clip((Tb[:3, 3] - T[:3, 3]) @ u / n, 0.0, 1.0))
    if not cfg.probe_scales_information:
        return res, r
    scale = 1.0 - r if r <= cfg.max_retained else 0.0
    e = np.concatenate([np.zeros(3), T[:3, :3].T @ u])  # the probe direction in the body tangent [rot, trans]
    A = np.eye(6) + (scale - 1.0) * np.outer(e, e)
    return replace(res, information=A @ res.information @ A), r


def basin_corrected(pose: TargetPose, information: np.ndarray, max_retained: float,
                    min_scale: float = 0.02) -> tuple[np.ndarray, np.ndarray]:
    """The registration as a measurement of the true pose, corrected for the start it kept (``T_map_sensor``,
    6x6 information in gtsam's body tangent [rotation, translation]).

    Along each probe ``u`` with retained fraction ``r`` (:func:`probe_basin`) the registered position is, to first
    order, ``x = (1 - r) x_true + r x_init``: it measures ``x_true = x + r / (1 - r) (x - x_init)`` with its
    information along ``u`` scaled by ``(1 - r)^2``. Beyond ``max_retained`` the basin is too flat for the linear
    model: no shift, information along ``u`` scaled by ``min_scale^2`` (a sigma 50x wider, not infinite). For a
    navigated target the start is GNSS at a guessed clock, so an uncorrected registration pulls the clock toward that
    guess with the curvature's confidence (rooftop development seed 21, 40 frames: 595 ms off, sigma 79 ms).
    Without probes or a start: the registration and ``information`` unchanged."""
    T, info = np.asarray(pose.T_map_sensor, float).copy(), np.asarray(information, float)
    if pose.probe is None or pose.T_init is None or not len(pose.retained):
        return T, info
    R, kept = T[:3, :3], T[:3, 3] - pose.T_init[:3, 3]
    for p, r in zip(pose.probe, pose.retained, strict=True):
        if not np.isfinite(r):
            continue
        u = p / np.linalg.norm(p)
        if r <= max_retained:
            scale = 1.0 - r
            T[:3, 3] += r / scale * float(kept @ u) * u
        else:
            scale = min_scale
        e = np.concatenate([np.zeros(3), R.T @ u])  # u in the body tangent [rot, trans]
        A = np.eye(6) + (max(scale, min_scale) - 1.0) * np.outer(e, e)
        info = A @ info @ A
    return T, info


def frame_problem(frame: Frame, n_usable: int, res: RegistrationResult, cfg: PoseConfig) -> str:
    """Why a frame's registration failed, for its row's ``reason``: too few usable points for G-ICP
    (``n_usable``: the points it kept after its own downsampling), or no fit."""
    p = cfg.preprocess
    if n_usable < cfg.registration.num_neighbors:
        n = len(frame.points)
        what = "an empty frame" if n == 0 else f"{n_usable} of {n} points usable"
        voxel = max(p.voxel_size, cfg.registration.voxel_size)
        return (f"{what}: G-ICP needs {cfg.registration.num_neighbors} finite points {p.min_range:g}-"
                f"{p.max_range:g} m from the sensor in distinct {voxel:g} m voxels")
    return (f"no registration against the base map ({res.num_inliers} of {n_usable} points matched "
            f"within {cfg.registration.max_correspondence_distance:g} m)")


def remap_degenerate(T_init: np.ndarray, T_reg: np.ndarray, information: np.ndarray, ratio: float, lever: float):
    """Keep ``T_init`` along the weak directions of ``information`` (body frame, [rot, trans]); take the
    registration's correction only along the well-constrained ones (Zhang et al. 2016, solution remapping)."""
    S = np.diag([lever] * 3 + [1.0] * 3)  # rotation (rad) * lever ~ displacement (m)
    Si = np.linalg.inv(S)
    w, V = np.linalg.eigh(Si @ information @ Si)
    good = V[:, w >= ratio * w.max()]
    D = invert(T_init) @ T_reg
    delta = np.concatenate([Rotation.from_matrix(D[:3, :3]).as_rotvec(), D[:3, 3]])
    d = Si @ (good @ (good.T @ (S @ delta)))
    out = np.eye(4)
    out[:3, :3] = Rotation.from_rotvec(d[:3]).as_matrix()
    out[:3, 3] = d[3:]
    return T_init @ out


def register_relative(prev: TargetPose, curr: TargetPose, cfg: PoseConfig | None = None) -> RegistrationResult:
    """Frame-to-frame G-ICP: ``T_target_source`` of the result is ``T_prev_curr`` (sensor at the stamps),
    initialised from the two map registrations; the information is the factor's. The frames' clouds as their map
    registration prepared them are reused when they are still there (``TargetPose.prepared``)."""
    cfg = cfg or PoseConfig()
    T_prev_curr_init = invert(prev.T_map_sensor) @ curr.T_map_sensor
    target = prev.prepared if prev.prepared is not None else prev.points_sensor
    source = curr.prepared if curr.prepared is not None else curr.points_sensor
    return register(target, source, T_prev_curr_init, cfg.registration)
