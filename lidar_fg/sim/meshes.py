"""Triangle-mesh primitives in a local metric frame (float64 here; Open3D gets float32 near the origin).

Every mesh carries a per-triangle reflectivity (0..1), used by the return model of the scanners.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from lidar_fg.geometry import rot_z, unit_sphere


@dataclass
class Mesh:
    """Vertices (V, 3), triangles (F, 3) and per-triangle reflectivity (F,)."""

    vertices: np.ndarray
    triangles: np.ndarray
    reflectivity: np.ndarray

    def __post_init__(self) -> None:
        self.vertices = np.asarray(self.vertices, dtype=np.float64).reshape(-1, 3)
        self.triangles = np.asarray(self.triangles, dtype=np.int64).reshape(-1, 3)
        refl = np.asarray(self.reflectivity, dtype=np.float32).reshape(-1)
        self.reflectivity = np.full(len(self.triangles), refl[0], np.float32) if refl.size == 1 else refl

    @property
    def n_triangles(self) -> int:
        return len(self.triangles)

    def transformed(self, T: np.ndarray) -> Mesh:
        """The mesh with vertices mapped by the 4x4 transform ``T``."""
        return Mesh(self.vertices @ T[:3, :3].T + T[:3, 3], self.triangles, self.reflectivity)

    def translated(self, t: np.ndarray) -> Mesh:
        return Mesh(self.vertices + np.asarray(t, dtype=np.float64), self.triangles, self.reflectivity)

    @staticmethod
    def concat(meshes: list[Mesh]) -> Mesh:
        meshes = [m for m in meshes if m.n_triangles]
        if not meshes:
            return Mesh(np.zeros((0, 3)), np.zeros((0, 3), np.int64), np.zeros(0, np.float32))
        offsets = np.cumsum([0] + [len(m.vertices) for m in meshes[:-1]])
        return Mesh(
            np.concatenate([m.vertices for m in meshes]),
            np.concatenate([m.triangles + o for m, o in zip(meshes, offsets, strict=True)]),
            np.concatenate([m.reflectivity for m in meshes]),
        )


def rot_y(a: float) -> np.ndarray:
    c, s = np.cos(a), np.sin(a)
    return np.array([[c, 0.0, s], [0.0, 1.0, 0.0], [-s, 0.0, c]])


def _place(v: np.ndarray, center: np.ndarray, yaw: float) -> np.ndarray:
    return v @ rot_z(yaw).T + np.asarray(center, dtype=np.float64)


_BOX_TRIS = np.array(
    [[0, 2, 1], [0, 3, 2], [4, 5, 6], [4, 6, 7], [0, 1, 5], [0, 5, 4],
     [1, 2, 6], [1, 6, 5], [2, 3, 7], [2, 7, 6], [3, 0, 4], [3, 4, 7]]
)


def box(size: tuple[float, float, float], center=(0.0, 0.0, 0.0), yaw: float = 0.0, refl: float = 0.4) -> Mesh:
    """Axis box of ``size`` (x, y, z) centred at ``center``, rotated by ``yaw`` about z."""
    sx, sy, sz = (s / 2 for s in size)
    v = np.array([[-sx, -sy, -sz], [sx, -sy, -sz], [sx, sy, -sz], [-sx, sy, -sz],
                  [-sx, -sy, sz], [sx, -sy, sz], [sx, sy, sz], [-sx, sy, sz]])
    return Mesh(_place(v, center, yaw), _BOX_TRIS, refl)


def cylinder(radius: float, height: float, base=(0.0, 0.0, 0.0), n: int = 12, refl: float = 0.4,
             radius_top: float | None = None) -> Mesh:
    """Vertical (truncated-cone) cylinder standing on ``base``, with caps."""
    rt = radius if radius_top is None else radius_top
    a = np.linspace(0, 2 * np.pi, n, endpoint=False)
    ring = np.stack([np.cos(a), np.sin(a), np.zeros(n)], 1)
    bottom = ring * [radius, radius, 0]
    top = ring * [rt, rt, 0] + [0, 0, height]
    v = np.concatenate([bottom, top, [[0, 0, 0], [0, 0, height]]]) + np.asarray(base, dtype=np.float64)
    i = np.arange(n)
    j = (i + 1) % n
    side = np.concatenate([np.stack([i, j, j + n], 1), np.stack([i, j + n, i + n], 1)])
    caps = np.concatenate([np.stack([np.full(n, 2 * n), j, i], 1), np.stack([np.full(n, 2 * n + 1), i + n, j + n], 1)])
    return Mesh(v, np.concatenate([side, caps]), refl)


def ellipsoid(radii, center=(0.0, 0.0, 0.0), resolution: int = 6, refl: float = 0.4,
              jitter: float = 0.0, rng: np.random.Generator | None = None) -> Mesh:
    """Ellipsoid; ``jitter`` > 0 perturbs vertices radially (lumpy foliage clumps, rocks)."""
    v, t = unit_sphere(resolution)
    v = v * np.asarray(radii, dtype=np.float64)
    if jitter > 0 and rng is not None:
        v = v * (1.0 + rng.uniform(-jitter, jitter, (len(v), 1)))
    return Mesh(v + np.asarray(center, dtype=np.float64), t, refl)


def segment(p0, p1, radius: float, refl: float = 0.4, resolution: int = 4) -> Mesh:
    """An elongated ellipsoid from ``p0`` to ``p1`` (limbs, tubes) of cross-section ``radius``."""
    p0, p1 = np.asarray(p0, dtype=np.float64), np.asarray(p1, dtype=np.float64)
    d = p1 - p0
    length = float(np.linalg.norm(d))
    z = d / max(length, 1e-9)
    x = np.cross(z, [0.0, 1.0, 0.0] if abs(z[1]) < 0.9 else [1.0, 0.0, 0.0])
    x /= np.linalg.norm(x)
    R = np.column_stack([x, np.cross(z, x), z])
    m = ellipsoid((radius, radius, max(length / 2, radius)), (0.0, 0.0, 0.0), resolution, refl)
    return Mesh(m.vertices @ R.T + (p0 + p1) / 2, m.triangles, m.reflectivity)


def capsule(radius: float, length: float, resolution: int = 6, refl: float = 0.4) -> Mesh:
    """Capsule along z from z=0 down to z=-length (a hanging limb: origin at the joint)."""
    v, t = unit_sphere(resolution)
    v = v * radius
    half = length / 2 - radius
    v = v + np.where(v[:, 2:3] >= 0, [0, 0, half], [0, 0, -half])
    return Mesh(v - [0, 0, length / 2], t, refl)


def stairs(n_steps: int, width: float, run: float, rise: float, base=(0.0, 0.0, 0.0), yaw: float = 0.0,
           refl: float = 0.35) -> Mesh:
    """A flight of solid steps climbing along the local +x axis from ``base``."""
    parts = []
    for k in range(n_steps):
        h = rise * (k + 1)
        c = np.array([run * (k + 0.5), 0.0, h / 2])
        parts.append(box((run, width, h), c, 0.0, refl))
    return Mesh.concat(parts).transformed(_T(yaw, base))


def _T(yaw: float, t) -> np.ndarray:
    T = np.eye(4)
    T[:3, :3] = rot_z(yaw)
    T[:3, 3] = np.asarray(t, dtype=np.float64)
    return T


def bench(center, yaw: float, length: float = 1.8, refl: float = 0.35) -> Mesh:
    """Seat, backrest and two leg frames; ``center`` on the ground under the seat."""
    c = np.asarray(center, dtype=np.float64)
    parts = [
        box((length, 0.45, 0.06), (0, 0, 0.45)),
        box((length, 0.05, 0.4), (0, 0.22, 0.75)),
        box((0.06, 0.45, 0.45), (-length / 2 + 0.15, 0, 0.225)),
        box((0.06, 0.45, 0.45), (length / 2 - 0.15, 0, 0.225)),
    ]
    m = Mesh.concat(parts)
    m.reflectivity[:] = refl
    return m.transformed(_T(yaw, c))


def pole(base, height: float, radius: float = 0.08, lamp: bool = True, refl: float = 0.5) -> Mesh:
    """A street-light or sign pole (tapered), optionally with a lamp arm."""
    b = np.asarray(base, dtype=np.float64)
    parts = [cylinder(radius, height, b, n=10, refl=refl, radius_top=radius * 0.6)]
    if lamp:
        parts.append(box((1.2, 0.12, 0.1), b + [0.55, 0, height - 0.05], 0.0, refl))
        parts.append(box((0.5, 0.25, 0.12), b + [1.1, 0, height - 0.15], 0.0, 0.6))
    return Mesh.concat(parts)


def tree(base, rng: np.random.Generator, height: float | None = None, conifer: bool = False) -> Mesh:
    """Trunk plus a porous canopy of lumpy foliage clumps (rays pass through the gaps)."""
    b = np.asarray(base, dtype=np.float64)
    h = height if height is not None else rng.uniform(4.0, 9.0)
    trunk_h = h * rng.uniform(0.35, 0.5)
    r_trunk = rng.uniform(0.1, 0.2) * h / 6
    parts = [cylinder(r_trunk, trunk_h + 0.5, b, n=10, refl=0.3, radius_top=r_trunk * 0.7)]
    crown_r = h * rng.uniform(0.25, 0.4)
    crown_c = b + [0, 0, trunk_h + (h - trunk_h) / 2]
    n = int(rng.integers(25, 45))
    for _ in range(n):
        u = rng.normal(size=3)
        u /= np.linalg.norm(u)
        rr = rng.uniform(0.3, 1.0) ** 0.5
        if conifer:
            zf = rng.uniform(-1, 1)
            w = crown_r * (1 - zf) / 2 * rr
            p = crown_c + [u[0] * w, u[1] * w, zf * (h - trunk_h) / 2]
        else:
            p = crown_c + u * [crown_r * rr, crown_r * rr, (h - trunk_h) / 2 * rr]
        s = crown_r * rng.uniform(0.18, 0.32)
        parts.append(ellipsoid((s, s, s * 0.8), p, resolution=3, refl=0.45, jitter=0.25, rng=rng))
    # a few branches from trunk top into the crown
    for _ in range(3):
        a = rng.uniform(0, 2 * np.pi)
        br = box((crown_r * 0.8, 0.06, 0.06), b + [np.cos(a) * crown_r * 0.4, np.sin(a) * crown_r * 0.4,
                                                    trunk_h + 0.3], a, 0.3)
        parts.append(br)
    return Mesh.concat(parts)


def heightfield(x: np.ndarray, y: np.ndarray, Z: np.ndarray, refl: float | np.ndarray = 0.25) -> Mesh:
    """Grid mesh over ``x`` (nx,), ``y`` (ny,) with heights ``Z`` (ny, nx)."""
    X, Y = np.meshgrid(x, y)
    v = np.stack([X.ravel(), Y.ravel(), Z.ravel()], 1)
    ny, nx = Z.shape
    idx = np.arange(nx * ny).reshape(ny, nx)
    a, b, c, d = idx[:-1, :-1].ravel(), idx[:-1, 1:].ravel(), idx[1:, :-1].ravel(), idx[1:, 1:].ravel()
    tris = np.concatenate([np.stack([a, b, d], 1), np.stack([a, d, c], 1)])
    if np.ndim(refl) == 2:  # per-cell reflectivity (ny-1, nx-1)
        r = np.asarray(refl, np.float32).ravel()
        refl = np.concatenate([r, r])
    return Mesh(v, tris, refl)
