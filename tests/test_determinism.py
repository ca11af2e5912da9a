"""Results repeat from one process to the next: the plane fit. Open3D's parallel ``segment_plane`` did not: on the
base map of rooftop seed 202 one process in four found another set of planes, and the ground fill and every sync
result after it changed. That needs the real map to show; on the synthetic scenes here the old code repeated too, so
these tests guard the property (and the planes against their truth), not that particular failure."""

from __future__ import annotations

import subprocess
import sys

import numpy as np

from lidar_fg.pipeline.clean import CleanConfig, fit_planes

SCRIPT = """
import hashlib, numpy as np
from lidar_fg.pipeline.clean import CleanConfig, fit_planes
rng = np.random.default_rng(3)
g = np.column_stack([rng.uniform(-20, 20, (8000, 2)), rng.normal(0, 0.02, 8000)])
u, n = rng.uniform, rng.normal
w1 = np.column_stack([u(-20, 20, 3000), np.full(3000, 12.0) + n(0, 0.02, 3000), u(0, 5, 3000)])
w2 = np.column_stack([np.full(2000, -9.0) + n(0, 0.02, 2000), u(-20, 20, 2000), u(0, 4, 2000)])
clutter = rng.uniform(-20, 20, (4000, 3))
planes = fit_planes(np.vstack([g, w1, w2, clutter]), CleanConfig())
blob = b"".join(np.r_[p.normal, p.d, p.n_inliers].tobytes() + p.index.tobytes() for p in planes)
print(hashlib.md5(blob).hexdigest(), [(p.kind, p.n_inliers) for p in planes])
"""


def test_plane_fit_repeats_across_processes():
    runs = [subprocess.run([sys.executable, "-c", SCRIPT], capture_output=True, text=True, check=True).stdout
            for _ in range(3)]
    assert runs[0] == runs[1] == runs[2], runs
    assert "'ground', " in runs[0] and runs[0].count("'wall'") == 2  # the scene's ground and both walls


def test_plane_fit_finds_the_planes():
    rng = np.random.default_rng(0)
    g = np.column_stack([rng.uniform(-20, 20, (6000, 2)), 0.5 + rng.normal(0, 0.02, 6000)])
    w = np.column_stack([rng.uniform(-20, 20, 2000), np.full(2000, 7.0), rng.uniform(0, 5, 2000)])
    planes = fit_planes(np.vstack([g, w]), CleanConfig())
    ground = next(p for p in planes if p.kind == "ground")
    wall = next(p for p in planes if p.kind == "wall")
    np.testing.assert_allclose(ground.normal, [0, 0, 1], atol=0.01)
    # measured: d -0.49984, 6067 inliers (wall points near the ground's height count too)
    assert abs(ground.d + 0.5) < 0.01 and ground.n_inliers >= 0.99 * 6000
    np.testing.assert_allclose(np.abs(wall.normal), [0, 1, 0], atol=0.01)
    assert abs(abs(wall.d) - 7.0) < 0.01
