"""Stage b (first half): a static base map from reference frames that contain moving objects.

No frame needs to be free of moving objects. Frames are grouped into observation windows (``window_s``
long, so that a non-repetitive scanner covers its field of view); a cell counts as occupied in a window
when any point fell in it. Two models, selected by ``BaseMapConfig.method``:

* ``voxel_temporal`` (per-voxel temporal statistics): a 3D voxel is static when it was occupied in at
  least ``static_fraction`` of the windows in which it was observed, i.e. occupied or passed through by
  a ray (free-space evidence from ray marching, see :class:`BaseMapBuilder`). Overhangs (tree canopies,
  balconies) are handled because the test is 3D.
* ``elevation_grid`` (the paper's elevation-based occupancy grid with time thresholds): per 2D cell the
  ground height (low quantile of per-window minima) and the static elevation (the ``static_fraction``
  quantile of per-window maximum heights above ground); a point is static when its height above ground is
  at most the static elevation plus ``elevation_margin``.

Either way the map's *points* (for registration) are the centroids of the static 3D voxels.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from lidar_fg.arrays import unique_keys
from lidar_fg.config import Config

_B = 21  # bits per axis in packed voxel keys
_OFF = 1 << (_B - 1)


@dataclass
class BaseMapConfig(Config):
    method: str = "voxel_temporal"  # or "elevation_grid"
    voxel_size: float = 0.2
    window_s: float = 0.5  # observation window; a Livox frame alone covers its FoV only partly
    static_fraction: float = 0.5  # occupied in at least this fraction of windows -> static
    min_windows: int = 3  # fewer windows than this: every occupied voxel counts as static
    free_space_rays: int = 6000  # rays per frame traced for free-space evidence (0: occupancy counts only)
    # m; NOT APPLIED: rays are traced to their returns whatever this says. Passing it to free_space_keys leaves
    # voxels beyond it without free-space evidence, so they count as static whenever occupied: rooftop seed 0, 314
    # sweeps, 30861 -> 37680 static voxels (playground 39789 -> 40085); it needs a "never observed free" rule first
    free_space_max_range: float = 40.0
    neighbour_voxels: int = 1  # motion test: a point is static when a static voxel is within this many voxels
    cell_size: float = 0.25  # elevation grid
    elevation_margin: float = 0.15
    ground_quantile: float = 0.1

    choices = {"method": ("voxel_temporal", "elevation_grid")}


def pack_keys(ijk: np.ndarray) -> np.ndarray:
    """(N, 3) integer voxel coordinates -> (N,) int64 keys (each axis within +-2^20)."""
    ijk = ijk.astype(np.int64) + _OFF
    return (ijk[:, 0] << (2 * _B)) | (ijk[:, 1] << _B) | ijk[:, 2]


def voxel_keys(points: np.ndarray, voxel: float) -> np.ndarray:
    return pack_keys(np.floor(points / voxel))


def neighbour_offsets(r: int) -> np.ndarray:
    g = np.arange(-r, r + 1)
    off = np.stack(np.meshgrid(g, g, g, indexing="ij"), -1).reshape(-1, 3)
    return (off[:, 0] << (2 * _B)) + (off[:, 1] << _B) + off[:, 2]


@dataclass
class BaseMap:
    """Static structure seen by the reference, in the map frame."""

    cfg: BaseMapConfig
    points: np.ndarray  # (M, 3) centroids of static voxels
    keys: np.ndarray  # (M,) sorted packed keys of static voxels
    dilated_keys: np.ndarray  # sorted keys of static voxels grown by neighbour_voxels
    n_windows: int
    occupancy: np.ndarray  # (M,) fraction of observed windows in which each static voxel was occupied
    grid: ElevationGrid | None = None
    ground: GroundGrid | None = None

    def static_mask(self, points: np.ndarray) -> np.ndarray:
        """True where a point is explained by the static map (the neighbour search of the paper)."""
        if len(points) == 0:
            return np.zeros(0, bool)
        if self.grid is not None:
            return self.grid.static_mask(points)
        return in_keys(voxel_keys(points, self.cfg.voxel_size), self.dilated_keys)

    def __len__(self) -> int:
        return len(self.points)

    def __repr__(self) -> str:
        c = self.cfg
        return f"BaseMap({c.method}, {len(self)} static voxels of {c.voxel_size} m, {self.n_windows} windows)"


@dataclass
class GroundGrid:
    """Lowest static height per 2D cell: the local ground (NaN where the reference saw nothing)."""

    cell: float
    origin: np.ndarray
    z: np.ndarray  # (H, W)

    @classmethod
    def from_points(cls, points: np.ndarray, cell: float) -> GroundGrid:
        origin = points[:, :2].min(axis=0) - cell
        ij = np.floor((points[:, :2] - origin) / cell).astype(np.int64)
        shape = tuple(ij.max(axis=0) + 2)
        z = np.full(shape, np.inf)
        np.minimum.at(z, (ij[:, 0], ij[:, 1]), points[:, 2])
        z[~np.isfinite(z)] = np.nan
        return cls(cell, origin, z)

    def height_at(self, xy: np.ndarray) -> np.ndarray:
        ij = np.floor((xy[:, :2] - self.origin) / self.cell).astype(np.int64)
        inside = (ij >= 0).all(axis=1) & (ij[:, 0] < self.z.shape[0]) & (ij[:, 1] < self.z.shape[1])
        out = np.full(len(xy), np.nan)
        out[inside] = self.z[ij[inside, 0], ij[inside, 1]]
        return out


@dataclass
class ElevationGrid:
    cell: float
    origin: np.ndarray  # (2,) min corner
    ground: np.ndarray  # (H, W) ground height, NaN where never seen
    elevation: np.ndarray  # (H, W) static elevation above ground
    margin: float

    def _ij(self, points: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        ij = np.floor((points[:, :2] - self.origin) / self.cell).astype(np.int64)
        inside = (
            (ij[:, 0] >= 0) & (ij[:, 1] >= 0) & (ij[:, 0] < self.ground.shape[0]) & (ij[:, 1] < self.ground.shape[1])
        )
        return ij[:, 0].clip(0, self.ground.shape[0] - 1), ij[:, 1].clip(0, self.ground.shape[1] - 1), inside

    def static_mask(self, points: np.ndarray) -> np.ndarray:
        i, j, inside = self._ij(points)
        g, e = self.ground[i, j], self.elevation[i, j]
        h = points[:, 2] - g
        return inside & np.isfinite(g) & (h <= e + self.margin)


def ray_sample_voxels(
    points: np.ndarray, origin: np.ndarray, voxel: float, max_range: float = np.inf, stop_short: float = 1.5
) -> tuple[np.ndarray, np.ndarray]:
    """Voxels of samples taken every ``voxel`` along the rays from ``origin`` to ``points`` (sample ``i`` of a
    ray at ``(i + 0.5) * voxel``), stopping ``stop_short`` voxels before each return and at ``max_range``.

    Returns (the origin's voxel (3,) int64, (3, S) int64 sample voxels relative to it, one row per axis).
    Computed in float32 relative to the origin's voxel (rays are at most a few hundred voxels long, so a sample
    lands in another voxel than in float64 only within ~1e-5 voxel of a boundary): ~4x faster than float64.
    """
    d = points - origin
    r = np.linalg.norm(d, axis=1)
    n = np.floor((np.minimum(r - stop_short * voxel, max_range)) / voxel).astype(np.int64).clip(min=0)
    ov = np.asarray(origin, float) / voxel
    base = np.floor(ov).astype(np.int64)
    total = int(n.sum())
    if total == 0:
        return base, np.zeros((3, 0), np.int64)
    ray = np.repeat(np.arange(len(points), dtype=np.int64), n)
    step = (np.arange(total) - np.repeat(np.cumsum(n) - n, n)).astype(np.float32)  # exact in int64, then float32
    step += np.float32(0.5)
    step *= (np.float32(1.0) / np.maximum(r, 1e-9).astype(np.float32))[ray]  # voxels along the ray / r
    # in [0, 1): float32 would round an origin just below a voxel boundary up to 1.0 and put samples next to it in
    # the next voxel
    frac = np.minimum((ov - base).astype(np.float32), np.nextafter(np.float32(1), np.float32(0)))
    d32 = d.astype(np.float32)
    rel = np.empty((3, total), np.int64)
    for a in range(3):
        rel[a] = np.floor(frac[a] + d32[ray, a] * step)
    return base, rel


def free_space_keys(
    points: np.ndarray, origin: np.ndarray, voxel: float, max_rays: int, rng, max_range: float = np.inf
) -> np.ndarray:
    """Sorted keys of the voxels that rays from ``origin`` to ``points`` pass through.

    A ray stops 1.5 voxels short of its return. A ray grazing the ground marks some ground voxels in front
    of its return free; measured on the simulator this costs nothing, because the motion test also
    accepts a static neighbour voxel (``neighbour_voxels``). Excluding the lowest voxels of each column
    from free marks was tried and hurt: where the ground is never hit, the lowest voxel is a person's feet.
    Duplicates are removed on a dense mask over the rays' bounding box (a few MB; sorting the samples costs ~5x
    more), or by sorting when the box is large.
    """
    if len(points) > max_rays:
        points = points[rng.choice(len(points), max_rays, replace=False)]
    base, rel = ray_sample_voxels(points, origin, voxel, max_range)
    if not rel.shape[1]:
        return np.zeros(0, np.int64)
    lo = rel.min(axis=1)
    extent = rel.max(axis=1) - lo + 1
    if int(np.prod(extent)) > _DENSE_MASK_MAX:
        return unique_keys(pack_keys((base[:, None] + rel).T))
    rel -= lo[:, None]
    flat = rel[0] * extent[1]
    flat += rel[1]
    flat *= extent[2]
    flat += rel[2]
    mask = np.zeros(int(np.prod(extent)), bool)
    mask[flat] = True
    ijk = np.stack(np.unravel_index(np.flatnonzero(mask), tuple(extent)), 1)
    return pack_keys(base + lo + ijk)  # flat index order is x, then y, then z: the packed keys' order


_DENSE_MASK_MAX = 1 << 27  # voxels (bytes) of the free-space mask; a larger box falls back to sorting


def reference_free_space(sweeps: list[np.ndarray], origin: np.ndarray, static_points: np.ndarray, voxel: float,
                         max_rays: int, rng) -> np.ndarray:
    """Sorted keys of the ``voxel`` cells the reference saw through: passed by the rays from ``origin`` to the
    returns of ``sweeps`` (map frame), minus the cells within one voxel of ``static_points`` (the static map).
    Where a trusted reference saw empty space, no static structure of a correctly placed target can be."""
    if not sweeps:
        return np.zeros(0, np.int64)
    free = unique_keys(np.concatenate([free_space_keys(p, origin, voxel, max_rays, rng) for p in sweeps]))
    if len(static_points):
        occupied = unique_keys((voxel_keys(static_points, voxel)[:, None] + neighbour_offsets(1)[None, :]).ravel())
        free = free[~np.isin(free, occupied, assume_unique=True)]
    return free


def in_keys(keys: np.ndarray, sorted_keys: np.ndarray) -> np.ndarray:
    """Whether each of ``keys`` is one of ``sorted_keys`` (sorted, unique)."""
    if not len(sorted_keys):
        return np.zeros(len(keys), bool)
    pos = np.minimum(np.searchsorted(sorted_keys, keys), len(sorted_keys) - 1)
    return sorted_keys[pos] == keys


def unpack_axes(keys: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(N,) packed keys -> their x, y, z voxel coordinates, one 1-D int64 array per axis (the inverse of
    :func:`pack_keys`; per-axis min / max are cheap on these, not on an (N, 3) array)."""
    mask = (1 << _B) - 1
    return (keys >> (2 * _B)) - _OFF, ((keys >> _B) & mask) - _OFF, (keys & mask) - _OFF



class _OutsideBoxError(Exception):
    """A free-space key outside the box meant to hold them all (free_window_counts then sorts)."""


def free_window_counts(keys: np.ndarray, occupied: list[np.ndarray], free: list[list[np.ndarray]],
                       box: tuple[np.ndarray, np.ndarray] | None = None) -> np.ndarray:
    """Per voxel of the sorted ``keys``: in how many windows a ray passed through it while it was not occupied.

    ``occupied[w]``: sorted keys occupied in window ``w`` (a subset of ``keys``); ``free[w]``: per frame of the window,
    the sorted keys its rays passed through. ``box`` (lowest, highest voxel): a box holding every key; with it and at
    most ``_DENSE_MASK_MAX`` voxels in it the windows are marked on a dense mask (no sorting: ~10x faster on 300
    sweeps), else counted by sorting."""
    n_free = np.zeros(len(keys), np.int64)
    extent = None if box is None else box[1] - box[0] + 1
    if extent is None or int(np.prod(extent)) > _DENSE_MASK_MAX:
        for occ, fr in zip(occupied, free, strict=True):
            f = unique_keys(np.concatenate(fr)) if fr else np.zeros(0, np.int64)
            f = f[~np.isin(f, occ, assume_unique=True)]
            if len(f):
                n_free += in_keys(keys, f)
        return n_free

    def dense(k: np.ndarray) -> np.ndarray:
        axes = [a - lo for a, lo in zip(unpack_axes(k), box[0], strict=True)]
        if len(k) and any(a.min() < 0 or a.max() >= e for a, e in zip(axes, extent, strict=True)):
            raise _OutsideBoxError
        return (axes[0] * extent[1] + axes[1]) * extent[2] + axes[2]

    try:
        return _dense_window_counts(keys, occupied, free, dense, int(np.prod(extent)))
    except _OutsideBoxError:  # a key outside the box (it should hold them all): count by sorting instead
        return free_window_counts(keys, occupied, free, None)


def _dense_window_counts(keys, occupied, free, dense, size: int) -> np.ndarray:
    n_free = np.zeros(len(keys), np.int64)
    at = dense(keys)
    mask = np.zeros(size, bool)
    for occ, fr in zip(occupied, free, strict=True):
        if not fr:
            continue
        mask[:] = False
        for f in fr:
            mask[dense(f)] = True
        passed = mask[at]
        passed[np.searchsorted(keys, occ)] = False  # occupied in this window: not free there
        n_free += passed
    return n_free


class BaseMapBuilder:
    """Accumulates reference frames (map frame) and builds a :class:`BaseMap`.

    With the sensor origin given to :meth:`add`, voxels also collect free-space evidence (rays that pass
    through them); a voxel is then static when it is occupied in at least ``static_fraction`` of the
    windows in which it was observed (occupied or passed through). This is what makes the map work for a
    non-repetitive scanner whose far, sparse returns hit a static voxel only now and then: a voxel that
    rays never pass through is never "free". Without origins, the fraction is over all windows.
    """

    def __init__(self, cfg: BaseMapConfig | None = None):
        self.cfg = cfg or BaseMapConfig()
        self._windows: list[list[np.ndarray]] = []
        self._free: list[list[np.ndarray]] = []
        self._window_start: float | None = None
        self._rng = np.random.default_rng(0)
        self._origins: list[np.ndarray] = []  # sensor origins of the frames with free-space evidence (voxels)

    def add(self, points_map: np.ndarray, t: float, origin: np.ndarray | None = None) -> None:
        """Add one reference frame taken at reference time ``t`` (s), seen from ``origin`` (map frame)."""
        if self._window_start is None or t - self._window_start >= self.cfg.window_s - 1e-9:
            self._windows.append([])
            self._free.append([])
            self._window_start = t
        pts = np.asarray(points_map, dtype=np.float64)
        self._windows[-1].append(pts)
        if origin is not None and self.cfg.free_space_rays > 0:
            self._origins.append(np.floor(np.asarray(origin, float) / self.cfg.voxel_size).astype(np.int64))
            self._free[-1].append(
                free_space_keys(
                    pts, np.asarray(origin, float), self.cfg.voxel_size, self.cfg.free_space_rays, self._rng
                )
            )

    def _ray_box(self, occupied: np.ndarray) -> tuple[np.ndarray, np.ndarray] | None:
        """Lowest and highest voxel of the sensor origins and the ``occupied`` voxels (every return): a ray runs from
        an origin towards a return, so every voxel it passes lies in that box."""
        if not self._origins or not len(occupied):
            return None
        o, axes = np.stack(self._origins), unpack_axes(occupied)
        return (np.minimum(o.min(axis=0), [a.min() for a in axes]),
                np.maximum(o.max(axis=0), [a.max() for a in axes]))

    @property
    def n_windows(self) -> int:
        return len(self._windows)

    def build(self) -> BaseMap:
        cfg = self.cfg
        if not self._windows:
            raise ValueError("BaseMapBuilder.build: no reference frames were added")
        occ_keys, sums, counts = [], [], []
        for w in self._windows:
            pts = np.concatenate(w) if w else np.zeros((0, 3))
            k = voxel_keys(pts, cfg.voxel_size)
            uk, inv = unique_keys(k, return_inverse=True)
            occ_keys.append(uk)
            sums.append(np.stack([np.bincount(inv, pts[:, a], len(uk)) for a in range(3)], 1))
            counts.append(np.bincount(inv, minlength=len(uk)))
        uk, inv, n_occ = unique_keys(np.concatenate(occ_keys), return_inverse=True, return_counts=True)
        s = np.stack([np.bincount(inv, np.concatenate(sums)[:, a], len(uk)) for a in range(3)], 1)
        c = np.bincount(inv, np.concatenate(counts), len(uk))
        n_w = len(self._windows)
        if any(self._free):
            n_free = free_window_counts(uk, occ_keys, self._free, self._ray_box(uk))
            ratio = n_occ / (n_occ + n_free)
            static = ratio >= cfg.static_fraction
        else:
            need = 1 if n_w < cfg.min_windows else max(1, int(np.ceil(cfg.static_fraction * n_w)))
            ratio = n_occ / n_w
            static = n_occ >= need
        keys = uk[static]
        centroids = s[static] / c[static, None]
        dil = unique_keys((keys[:, None] + neighbour_offsets(cfg.neighbour_voxels)[None, :]).ravel())
        grid = self._elevation_grid() if cfg.method == "elevation_grid" else None
        ground = GroundGrid.from_points(centroids, cfg.cell_size * 2) if len(centroids) else None
        return BaseMap(cfg, centroids, keys, dil, n_w, ratio[static], grid, ground)

    def _elevation_grid(self) -> ElevationGrid:
        cfg = self.cfg
        allp = np.concatenate([np.concatenate(w) for w in self._windows if w])
        origin = allp[:, :2].min(axis=0) - cfg.cell_size
        shape = tuple((np.floor((allp[:, :2].max(axis=0) - origin) / cfg.cell_size) + 2).astype(int))
        n_cells = shape[0] * shape[1]
        mins, maxs = [], []
        for w in self._windows:
            p = np.concatenate(w)
            ij = np.floor((p[:, :2] - origin) / cfg.cell_size).astype(np.int64)
            flat = ij[:, 0] * shape[1] + ij[:, 1]
            lo = np.full(n_cells, np.inf)
            hi = np.full(n_cells, -np.inf)
            np.minimum.at(lo, flat, p[:, 2])
            np.maximum.at(hi, flat, p[:, 2])
            mins.append(lo)
            maxs.append(hi)
        lo = np.stack(mins)  # (W, cells)
        hi = np.stack(maxs)
        seen = np.isfinite(lo)
        ground = np.full(n_cells, np.nan)
        elev = np.full(n_cells, np.nan)
        cols = seen.any(axis=0)  # cells seen at least once
        lo_n = np.where(seen[:, cols], lo[:, cols], np.nan)
        ground[cols] = np.nanquantile(lo_n, cfg.ground_quantile, axis=0)
        height = np.where(seen[:, cols], hi[:, cols] - ground[None, cols], np.nan)
        # static elevation: exceeded in fewer than static_fraction of the windows where the cell was seen
        elev[cols] = np.nanquantile(height, cfg.static_fraction, axis=0)
        return ElevationGrid(cfg.cell_size, origin, ground.reshape(shape), elev.reshape(shape), cfg.elevation_margin)
