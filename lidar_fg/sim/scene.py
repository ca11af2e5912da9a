"""Static scene: a rough, gently sloped ground height field plus structures, cast with Open3D.

Everything is built in a LOCAL metric frame near the origin (Open3D casts in float32, which would lose
centimetres at EPSG:6677 magnitudes); :attr:`Scenario.T_world_local` maps local to world in float64.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from lidar_fg.sim.meshes import Mesh, heightfield


def smooth_noise(rng: np.random.Generator, shape: tuple[int, int], scale_cells: float) -> np.ndarray:
    """Zero-mean, unit-std band-limited noise (Gaussian filtered white noise)."""
    from scipy.ndimage import gaussian_filter

    n = gaussian_filter(rng.normal(size=shape), scale_cells, mode="wrap")
    return n / (n.std() + 1e-12)


@dataclass
class Ground:
    """A height field z(x, y) on a rectilinear grid ``x`` (nx,), ``y`` (ny,), heights ``Z`` (ny, nx)."""

    x: np.ndarray
    y: np.ndarray
    Z: np.ndarray

    @classmethod
    def generate(cls, rng: np.random.Generator, xmin: float, xmax: float, ymin: float, ymax: float,
                 spacing: float = 1.0, slope: tuple[float, float] = (0.0, 0.0), undulation: float = 0.05,
                 roughness: float = 0.01, z0: float = 0.0) -> Ground:
        """Gentle plane slope + smooth undulation (~15 m wavelength) + per-node roughness (all m)."""
        nx = int(np.ceil((xmax - xmin) / spacing)) + 1
        ny = int(np.ceil((ymax - ymin) / spacing)) + 1
        x = xmin + spacing * np.arange(nx)
        y = ymin + spacing * np.arange(ny)
        X, Y = np.meshgrid(x, y)
        Z = z0 + slope[0] * X + slope[1] * Y
        Z = Z + undulation * smooth_noise(rng, (ny, nx), 15.0 / spacing) + roughness * rng.normal(size=(ny, nx))
        return cls(x, y, Z)

    def z_at(self, x: np.ndarray | float, y: np.ndarray | float) -> np.ndarray:
        """Ground height at (x, y), following the mesh triangles (split along the cell diagonal)."""
        x = np.asarray(x, dtype=np.float64)
        y = np.asarray(y, dtype=np.float64)
        nx, ny = len(self.x), len(self.y)
        i = np.clip(np.searchsorted(self.x, x, side="right") - 1, 0, nx - 2)
        j = np.clip(np.searchsorted(self.y, y, side="right") - 1, 0, ny - 2)
        u = np.clip((x - self.x[i]) / (self.x[i + 1] - self.x[i]), 0.0, 1.0)
        v = np.clip((y - self.y[j]) / (self.y[j + 1] - self.y[j]), 0.0, 1.0)
        za, zb = self.Z[j, i], self.Z[j, i + 1]
        zc, zd = self.Z[j + 1, i], self.Z[j + 1, i + 1]
        # triangles (a, b, d) where u >= v and (a, d, c) where u < v
        upper = za + u * (zb - za) + v * (zd - zb)
        lower = za + u * (zd - zc) + v * (zc - za)
        return np.where(u >= v, upper, lower)

    def gradient_at(self, x: np.ndarray, y: np.ndarray, h: float = 1.0) -> tuple[np.ndarray, np.ndarray]:
        """Smoothed slope (dz/dx, dz/dy) over a baseline of ``2 h`` metres."""
        gx = (self.z_at(x + h, y) - self.z_at(x - h, y)) / (2 * h)
        gy = (self.z_at(x, y + h) - self.z_at(x, y - h)) / (2 * h)
        return gx, gy

    def mesh(self, refl: float = 0.25, rng: np.random.Generator | None = None) -> Mesh:
        r = refl
        if rng is not None:  # patchy reflectivity (wet spots, markings, gravel)
            ny, nx = self.Z.shape
            r = np.clip(refl * (1 + 0.25 * smooth_noise(rng, (ny - 1, nx - 1), 3.0)), 0.05, 0.9)
        return heightfield(self.x, self.y, self.Z, r)


class StaticScene:
    """The static triangle scene, built once; :meth:`cast` returns hit distance, cos(incidence), reflectivity."""

    def __init__(self, mesh: Mesh, ground: Ground):
        import open3d as o3d

        self.mesh = mesh
        self.ground = ground
        self._scene = o3d.t.geometry.RaycastingScene()
        self._scene.add_triangles(
            o3d.core.Tensor(mesh.vertices.astype(np.float32)), o3d.core.Tensor(mesh.triangles.astype(np.uint32))
        )
        self._refl = np.append(mesh.reflectivity, np.float32(0.0))

    @property
    def n_triangles(self) -> int:
        return self.mesh.n_triangles

    def cast(self, origins: np.ndarray, dirs: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Cast rays (local frame, unit directions); misses give ``inf`` distance."""
        return cast_scene(self._scene, self._refl, origins, dirs)


def cast_scene(scene, refl: np.ndarray, origins: np.ndarray, dirs: np.ndarray):
    """Cast ``(origins, dirs)`` against an Open3D scene: (t_hit, |cos incidence|, reflectivity)."""
    import open3d as o3d

    rays = np.empty((len(origins), 6), np.float32)
    rays[:, :3] = origins
    rays[:, 3:] = dirs
    res = scene.cast_rays(o3d.core.Tensor(rays))
    t_hit = res["t_hit"].numpy().astype(np.float64)
    n = res["primitive_normals"].numpy()
    prim = res["primitive_ids"].numpy().astype(np.int64)
    prim[prim < 0] = len(refl) - 1  # INVALID_ID -> sentinel reflectivity 0
    prim = np.minimum(prim, len(refl) - 1)
    cos_inc = np.abs(np.einsum("ij,ij->i", n, rays[:, 3:])).astype(np.float64)
    return t_hit, cos_inc, refl[prim].astype(np.float64)
