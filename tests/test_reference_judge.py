"""Which reference judges a target frame (lidar_fg.integrity.spatial.covering_evidence), on a built scene whose answer
is known from its geometry: a wall 10 m ahead of the target, a fake object between them, one reference behind the
target that sees the wall through the object's place, one so far away that it sees none of it."""

from __future__ import annotations

from types import SimpleNamespace

import numpy as np
import pytest

from lidar_fg.integrity.config import IntegrityConfig
from lidar_fg.integrity.spatial import ReferenceViews, covering_evidence, frame_evidence

CFG = IntegrityConfig()
T = 0.05  # the target frame's time, between the references' two sweeps (0.0 and 0.1 s)


def _grid(x: float, y: tuple[float, float], z: tuple[float, float], step: float) -> np.ndarray:
    yy, zz = np.meshgrid(np.arange(y[0], y[1] + 1e-9, step), np.arange(z[0], z[1] + 1e-9, step))
    return np.c_[np.full(yy.size, x), yy.ravel(), zz.ravel()]


def _reference(name: str, origin, points: np.ndarray):
    """A reference model as far as the spatial evidence reads it: two sweeps of ``points`` (map frame), nothing
    moving, a base map of those points that explains none of the target's (its reach is theirs)."""
    T_map_sensor = np.eye(4)
    T_map_sensor[:3, 3] = origin
    frame = SimpleNamespace(points=points)
    nothing = np.zeros(len(points), bool)
    basemap = SimpleNamespace(points=points, static_mask=lambda P: np.zeros(len(P), bool))
    reach = float(np.max(np.linalg.norm(points - origin, axis=1))) if len(points) else 0.0  # as ReferenceModel.reach
    return SimpleNamespace(name=name, T_map_sensor=T_map_sensor, times=np.array([0.0, 0.1]), frames=[frame, frame],
                           basemap=basemap, moving=[nothing, nothing], clusters=[[], []], tracks=[], reach=reach)


WALL = _grid(10.0, (-3.0, 3.0), (0.5, 3.0), 0.02)  # what the near reference returns from
TARGET_WALL = _grid(10.0, (-2.0, 2.0), (0.6, 2.6), 0.1)
FAKE = _grid(5.0, (-0.3, 0.3), (1.5, 2.1), 0.05)  # injected: the near reference's rays pass through it
GROUND = np.c_[_grid(0.0, (0.0, 11.0), (-3.0, 3.0), 0.5)[:, [1, 2]], np.zeros(23 * 13)]  # z = 0: ground (static)
TARGET_POINTS = np.vstack([TARGET_WALL, FAKE, GROUND])
ORIGIN = np.array([0.0, 0.0, 1.0])


@pytest.fixture(scope="module")
def refs():
    near = _reference("near", [-5.0, 0.0, 2.0], WALL)
    far = _reference("far", [300.0, 300.0, 2.0], _grid(320.0, (290.0, 310.0), (0.5, 3.0), 0.1))
    return near, far


def _judge(models) -> list:
    return [(ReferenceViews(m, CFG), set()) for m in models]


@pytest.mark.parametrize("order", ["near_first", "far_first"])
def test_the_reference_that_sees_the_frame_judges_it_whatever_the_order(refs, order):
    near, far = refs
    models = [near, far] if order == "near_first" else [far, near]
    ev = covering_evidence(0, TARGET_POINTS, ORIGIN, T, _judge(models), CFG)
    assert ev.ok and ev.reference == "near"
    assert ev.n_static == len(GROUND) and ev.n_supported >= 0.9 * len(TARGET_WALL)  # the wall: both scanners see it
    # the fake object: one free-space cluster, most of its points contradicted by the near reference's rays
    fake = [c for c in ev.clusters if np.allclose(c.centroid[0], 5.0, atol=0.1)]
    assert len(fake) == 1 and fake[0].k >= 0.8 * len(FAKE) and fake[0].n >= fake[0].k


def test_the_far_reference_alone_sees_nothing_of_the_frame(refs):
    _, far = refs
    views = ReferenceViews(far, CFG)
    assert not views.within_reach(TARGET_POINTS)
    ev = frame_evidence(0, TARGET_POINTS, ORIGIN, T, far, views, CFG)
    assert ev.ok and ev.n_supported == 0 and ev.n_verifiable == 0 and not ev.clusters


def test_what_another_reference_sees_moving_is_explained(refs):
    near, _ = refs
    # a second nearby reference that returns from the fake object's place (it sees something real there now): the
    # near one still judges (it sees more of the frame), but the object is no longer unexplained
    side = _reference("side", [5.0, -8.0, 2.0], FAKE + np.array([0.0, 0.0, 0.0]))
    ev = covering_evidence(0, TARGET_POINTS, ORIGIN, T, _judge([near, side]), CFG)
    assert ev.reference == "near"
    assert not [c for c in ev.clusters if np.allclose(c.centroid[0], 5.0, atol=0.1)]
    assert ev.n_supported >= 0.9 * (len(TARGET_WALL) + len(FAKE)) and ev.n_contradicted == 0


def test_no_reference_sweep_near_the_time_leaves_the_frame_without_evidence(refs):
    near, far = refs
    ev = covering_evidence(0, TARGET_POINTS, ORIGIN, 5.0, _judge([near, far]), CFG)
    assert not ev.ok and "no reference sweep" in ev.problem
