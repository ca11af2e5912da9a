"""The ``city`` scenario: a street grid with several fixed references and many mobile targets.

Streets run along local x and along local y and cross at intersections; blocks of 40-70 m between the
sidewalks hold rows of buildings facing the streets (a few blocks are plazas with trees and benches), and
the outer strips beyond the outermost streets are built up too. Each street has two lanes, on some a parking
strip, 14 cm curbs and sidewalks with street lights and trees. VLP-32C-like references stand on poles at the
corners of different intersections. The targets: Avia-like scanners on the roof racks of cars driving routes
through the grid (turning at intersections, slowing for the bends) from one reference's intersection towards
another's, and hand-held by people walking round the blocks on the sidewalks near the references. Traffic,
parked cars and pedestrians fill the streets.

Everything is built in the local metric frame (z up, z = 0 near the road surface, the grid centred on the
origin). Right-hand traffic: a car driving towards +u (+x or +y) keeps to the lane on its right.
"""

from __future__ import annotations

from collections import Counter
from collections.abc import Callable
from dataclasses import dataclass, fields
from typing import Any

import numpy as np

from lidar_fg.config import Config
from lidar_fg.errors import ConfigError
from lidar_fg.sim import meshes as mk
from lidar_fg.sim.actors import Actor, Car, PathMotion, Pedestrian, RouteMotion, StaticMotion, poses_from_ypr
from lidar_fg.sim.layout import (
    IdCounter,
    Layout,
    Scenario,
    TargetSpec,
    building_row,
    draw_count,
    person_rig,
    place_benches,
    place_poles,
    place_trees,
    roof_rig,
    sidewalk_furniture,
)
from lidar_fg.sim.meshes import Mesh
from lidar_fg.sim.scene import Ground, StaticScene, smooth_noise

CURB_M = 0.14
PARKING_M = 2.3
MARGIN_S = 1.5  # every route covers the recording plus this much before and after it


@dataclass
class CityConfig(Config):
    """The ``city`` grid and its scanners; ranges (lo, hi) are drawn uniformly per seed (counts inclusive).

    Grid: ``streets_x`` streets along local x and ``streets_y`` along local y (at least 2 each), blocks of
    ``block_m`` between the sidewalks, built strips of ``outer_m`` beyond the outermost streets; per street
    lanes of ``lane_m``, sidewalks of ``sidewalk_m`` (the curbs rounded at the corners with a radius drawn from
    ``corner_radius_m``) and, with probability ``parking_prob``, a 2.3 m parking strip; an inner block is a
    plaza (trees, benches, lamps; no buildings) with probability ``plaza_prob``; buildings are
    ``building_height_m`` high.

    Scanners: ``references`` VLP-32C-like references (``reference``, ``reference_2``, ...) on poles
    ``reference_height_m`` high at the corners of as many different intersections (neighbouring ones where
    the grid allows); ``car_targets`` targets
    on cars (``car_01``, ...; speed ``LayoutConfig.rig_speed``) and ``walker_targets`` hand-held by people
    walking at ``walker_speed`` (``walker_01``, ...). Other cars drive at ``traffic_speed``; the counts of
    traffic, parked cars, pedestrians, standing and sitting people and of the plaza furniture are the
    scenario's ``LayoutConfig``.
    """

    streets_x: tuple[int, int] = (3, 4)
    streets_y: tuple[int, int] = (3, 4)
    block_m: tuple[float, float] = (40.0, 70.0)
    outer_m: tuple[float, float] = (25.0, 40.0)
    lane_m: tuple[float, float] = (3.0, 3.5)
    corner_radius_m: tuple[float, float] = (3.5, 5.0)
    sidewalk_m: tuple[float, float] = (3.0, 4.5)
    parking_prob: float = 0.6
    plaza_prob: float = 0.15
    building_height_m: tuple[float, float] = (6.0, 30.0)
    references: int = 3
    reference_height_m: tuple[float, float] = (3.5, 5.0)
    car_targets: int = 6
    walker_targets: int = 4
    walker_speed: tuple[float, float] = (1.0, 1.4)
    traffic_speed: tuple[float, float] = (5.0, 12.0)

    def __post_init__(self) -> None:
        super().__post_init__()
        for f in fields(self):
            v = getattr(self, f.name)
            if f.type in ("tuple[float, float]", "tuple[int, int]") and v[0] > v[1]:
                raise ConfigError(f"CityConfig.{f.name}: range ({v[0]}, {v[1]}) has lo > hi")
        if min(self.streets_x[0], self.streets_y[0]) < 2:
            raise ConfigError("CityConfig.streets_x / streets_y: at least 2 streets each way")
        if self.block_m[0] < 20 or self.sidewalk_m[0] < 3.0 or self.building_height_m[0] < 3.0 \
                or not 1.0 <= self.corner_radius_m[0] <= self.corner_radius_m[1] <= 6.0:
            raise ConfigError("CityConfig: blocks of at least 20 m, sidewalks of at least 3 m, buildings of 3 m, "
                              "corner radii of 1-6 m")
        if self.references < 1 or self.references > self.streets_x[0] * self.streets_y[0]:
            raise ConfigError(f"CityConfig.references: 1 to {self.streets_x[0] * self.streets_y[0]} (one per "
                              f"intersection), got {self.references}")
        if self.car_targets < 0 or self.walker_targets < 0 or self.car_targets + self.walker_targets < 1:
            raise ConfigError("CityConfig.car_targets / walker_targets: at least one target")


# ------------------------------------------------------------------------------------------------ streets
@dataclass
class Street:
    """A street along local ``axis`` at ``c`` (y = c along x, x = c along y). Across it ``n`` runs from the
    lane of the +u traffic (centred at n = -lane / 2) to the other lane and the parking strip beyond it:
    n = y - c along x, n = c - x along y (so that +u traffic keeps right)."""

    axis: str
    c: float
    lane: float
    park: float
    walk: float

    @property
    def n_lo(self) -> float:
        return -self.lane

    @property
    def n_hi(self) -> float:
        return self.lane + self.park

    def across(self, x, y):
        return (np.asarray(y) - self.c) if self.axis == "x" else (self.c - np.asarray(x))

    def xy(self, u: float, n: float) -> np.ndarray:
        return np.array([u, self.c + n]) if self.axis == "x" else np.array([self.c - n, u])

    def band(self) -> tuple[float, float]:
        """(lo, hi) world coordinate across the street (y along x, x along y) of the sidewalks' outer edges."""
        a, b = self.c + self.n_lo - self.walk, self.c + self.n_hi + self.walk
        return (a, b) if self.axis == "x" else (2 * self.c - b, 2 * self.c - a)

    def road(self) -> tuple[float, float]:
        """(lo, hi) world coordinate across the street of the carriageway's edges (the curbs)."""
        a, b = self.c + self.n_lo, self.c + self.n_hi
        return (a, b) if self.axis == "x" else (2 * self.c - b, 2 * self.c - a)

    def side(self, sgn: int, left: bool) -> float:
        """Distance from the centre of the lane of ``sgn`` (+1: +u) traffic to the curb on its left or right."""
        if left:
            return 1.5 * self.lane + (self.park if sgn > 0 else 0.0)
        return 0.5 * self.lane + (0.0 if sgn > 0 else self.park)

    def crown(self, n: np.ndarray) -> np.ndarray:
        """Road surface above the curb foot: 2 % camber from the crown between the edges."""
        hw = 0.5 * (self.n_hi - self.n_lo)
        return 0.02 * (hw - np.abs(n - 0.5 * (self.n_lo + self.n_hi)))


def _streets(cc: CityConfig, rng: np.random.Generator, axis: str, n: int, block: np.ndarray) -> list[Street]:
    out: list[Street] = []
    for k in range(n):
        st = Street(axis, 0.0, float(rng.uniform(*cc.lane_m)),
                    PARKING_M if rng.random() < cc.parking_prob else 0.0, float(rng.uniform(*cc.sidewalk_m)))
        if out:  # its lower sidewalk edge one block beyond the previous street's upper one
            lo0, _ = st.band()
            st.c = out[-1].band()[1] + float(block[k - 1]) - lo0
        out.append(st)
    return out


@dataclass
class Grid:
    """The drawn street grid: streets along x (``sx``, by y) and along y (``sy``, by x), the area
    [x0, x1] x [y0, y1] and the radius of the rounded curbs at the corners of the intersections."""

    sx: list[Street]
    sy: list[Street]
    x0: float
    x1: float
    y0: float
    y1: float
    corner_r: float

    def corners(self) -> list[tuple[np.ndarray, np.ndarray]]:
        """(K, q) of every corner of every intersection: the meeting point K of the straight curbs and the
        direction q (+-1, +-1) into the sidewalk there."""
        out = []
        for sy in self.sy:
            for sx in self.sx:
                (xa, xb), (ya, yb) = sy.road(), sx.road()
                out += [(np.array([x, y]), np.array([qx, qy])) for x, qx in ((xa, -1), (xb, 1))
                        for y, qy in ((ya, -1), (yb, 1))]
        return out

    def intervals(self, axis: str) -> list[tuple[float, float]]:
        """The block intervals along ``axis``: the area's edge to the first street's sidewalk, between streets,
        the last street's sidewalk to the area's edge."""
        streets, lo, hi = (self.sy, self.x0, self.x1) if axis == "x" else (self.sx, self.y0, self.y1)
        edges = [lo] + [v for s in streets for v in s.band()] + [hi]
        return [(edges[2 * k], edges[2 * k + 1]) for k in range(len(streets) + 1)]

    def node(self, i: int, j: int) -> np.ndarray:
        """Intersection of street ``sy[i]`` (along y) and ``sx[j]`` (along x)."""
        return np.array([self.sy[i].c, self.sx[j].c])

    def street_between(self, a: tuple[int, int], b: tuple[int, int]) -> Street:
        return self.sx[a[1]] if a[1] == b[1] else self.sy[a[0]]


def _grid(cc: CityConfig, rng: np.random.Generator) -> Grid:
    nx, ny = draw_count(rng, cc.streets_x), draw_count(rng, cc.streets_y)
    sx = _streets(cc, rng, "x", nx, rng.uniform(*cc.block_m, nx))
    sy = _streets(cc, rng, "y", ny, rng.uniform(*cc.block_m, ny))
    ox, oy = rng.uniform(*cc.outer_m, 2), rng.uniform(*cc.outer_m, 2)
    corner_r = float(rng.uniform(*cc.corner_radius_m))
    x0, x1 = sy[0].band()[0] - ox[0], sy[-1].band()[1] + ox[1]
    y0, y1 = sx[0].band()[0] - oy[0], sx[-1].band()[1] + oy[1]
    dx, dy = 0.5 * (x0 + x1), 0.5 * (y0 + y1)  # centre the area on the origin
    for s in sx:
        s.c -= dy
    for s in sy:
        s.c -= dx
    return Grid(sx, sy, x0 - dx, x1 - dx, y0 - dy, y1 - dy, corner_r)


def _axis_nodes(lo: float, hi: float, streets: list[Street]) -> np.ndarray:
    """Ground grid lines every metre plus a pair at each curb (the road edge and 2 cm outside it)."""
    curbs = []
    for s in streets:
        a, b = s.road()
        curbs += [a - 0.02, a, b, b + 0.02]
    curbs = np.array(curbs)
    reg = np.arange(lo, hi + 0.01, 1.0)
    reg = reg[np.min(np.abs(reg[:, None] - curbs[None]), axis=1) > 0.3]
    return np.unique(np.concatenate([reg, curbs]))


def _ground(rng: np.random.Generator, g: Grid) -> tuple[Ground, np.ndarray]:
    """The ground height field (gentle slope, undulation, roughness; cambered roads 14 cm below the curbs) and
    its mesh's per-cell reflectivity (asphalt darker than the paving)."""
    xs, ys = _axis_nodes(g.x0 - 2, g.x1 + 2, g.sy), _axis_nodes(g.y0 - 2, g.y1 + 2, g.sx)
    X, Y = np.meshgrid(xs, ys)
    a, s = rng.uniform(0, 2 * np.pi), rng.uniform(0.0, 0.02)
    base = s * (np.cos(a) * X + np.sin(a) * Y) + 0.06 * smooth_noise(rng, X.shape, 12.0)
    base += 0.004 * rng.normal(size=X.shape)

    def road_surface(x: np.ndarray, y: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        on, crown = np.zeros(x.shape, bool), np.full(x.shape, -np.inf)
        for st in g.sx + g.sy:
            n = st.across(x, y)
            m = (n >= st.n_lo - 1e-9) & (n <= st.n_hi + 1e-9)
            on |= m
            crown = np.where(m, np.maximum(crown, st.crown(n)), crown)
        r = g.corner_r
        for K, q in g.corners():  # the rounded curb: road between the square corner and the arc
            dx, dy = (x - K[0]) * q[0], (y - K[1]) * q[1]
            m = (dx >= 0) & (dx <= r) & (dy >= 0) & (dy <= r) & (np.hypot(dx - r, dy - r) > r)
            on |= m
            crown = np.where(m, np.maximum(crown, 0.0), crown)
        return on, crown

    on, crown = road_surface(X, Y)
    Z = base + np.where(on, crown, CURB_M)
    cx, cy = np.meshgrid(0.5 * (xs[1:] + xs[:-1]), 0.5 * (ys[1:] + ys[:-1]))
    refl = np.where(road_surface(cx, cy)[0], 0.15, 0.3) * (1 + 0.15 * rng.normal(size=cx.shape))
    return Ground(xs, ys, Z), np.clip(refl, 0.05, 0.6)


def _markings(rng: np.random.Generator, g: Grid, ground: Ground, parts: list[Mesh]) -> None:
    """Lane dashes between the intersections and, at some approaches, zebra crossings."""
    for st in g.sx + g.sy:
        cross = g.sy if st.axis == "x" else g.sx
        for u0, u1 in g.intervals(st.axis):
            for u in np.arange(u0 + rng.uniform(0, 9), u1 - 3, 9.0):  # dashes between the two lanes
                xy = st.xy(u + 1.5, 0.0)
                parts.append(mk.box((3.0, 0.15, 0.02) if st.axis == "x" else (0.15, 3.0, 0.02),
                                    (*xy, float(ground.z_at(*xy)) + 0.005), 0, 0.8))
        for cs in cross:  # a zebra crossing on either side of each intersection, now and then
            lo, hi = cs.road()
            for u in (lo - cs.walk / 2, hi + cs.walk / 2):  # the sidewalk's middle, extended across the road
                if rng.random() >= 0.4:
                    continue
                for n in np.arange(st.n_lo + 0.5, st.n_hi - 0.3, 1.0):
                    xy = st.xy(u, n)
                    size = (3.0, 0.5, 0.02) if st.axis == "x" else (0.5, 3.0, 0.02)
                    parts.append(mk.box(size, (*xy, float(ground.z_at(*xy)) + 0.005), 0, 0.75))


# --------------------------------------------------------------------------------------------- structure
@dataclass
class Block:
    """The land between the sidewalks: [x0, x1] x [y0, y1]; which sides face a street (south = low y, ...)."""

    x0: float
    x1: float
    y0: float
    y1: float
    i: int  # index among the blocks along x (0: west of the first street along y)
    j: int
    south: bool
    north: bool
    west: bool
    east: bool
    plaza: bool = False

    @property
    def inner(self) -> bool:
        return self.south and self.north and self.west and self.east


def _blocks(g: Grid) -> list[Block]:
    ix, iy = g.intervals("x"), g.intervals("y")
    return [Block(x0, x1, y0, y1, i, j, j > 0, j < len(iy) - 1, i > 0, i < len(ix) - 1)
            for j, (y0, y1) in enumerate(iy) for i, (x0, x1) in enumerate(ix)]


def _built_block(cc: CityConfig, rng: np.random.Generator, ground: Ground, b: Block, parts: list[Mesh]) -> int:
    """Rows of buildings along every side of the block that faces a street (the rows along the sides facing
    streets along x span the block; those facing streets along y fill in between); returns the count."""
    W, D = b.x1 - b.x0, b.y1 - b.y0
    dy = min(20.0, (D / 2 if b.south and b.north else D) - 1.0)
    dx = min(20.0, (W / 2 if b.west and b.east else W) - 1.0)
    n = 0
    for face, edge, side in ((b.south, b.y0, 1), (b.north, b.y1, -1)):
        if face:
            n += building_row(rng, ground, parts, b.x0, b.x1, edge, side, "x", (min(10.0, 0.6 * dy), dy),
                              cc.building_height_m, clip=True)
    v0 = b.y0 + (dy + 3.0 if b.south else 0.0)
    v1 = b.y1 - (dy + 3.0 if b.north else 0.0)
    for face, edge, side in ((b.west, b.x0, 1), (b.east, b.x1, -1)):
        if face and v1 - v0 > 8.0:
            n += building_row(rng, ground, parts, v0, v1, edge, side, "y", (min(10.0, 0.6 * dx), dx),
                              cc.building_height_m, clip=True)
    return n


def _plaza(rng: np.random.Generator, L, lay: Layout, ground: Ground, b: Block,
           parts: list[Mesh]) -> list[tuple[np.ndarray, float]]:
    """Trees, benches and lamps on a plaza block; returns the bench seats."""
    lo, hi = np.array([b.x0 + 1.5, b.y0 + 1.5]), np.array([b.x1 - 1.5, b.y1 - 1.5])
    place_trees(rng, lay, ground, draw_count(rng, L.trees), lo, hi, parts)
    seats = place_benches(rng, lay, ground, draw_count(rng, L.benches), lo, hi, parts)
    place_poles(rng, lay, ground, draw_count(rng, L.poles), lo, hi, parts)
    return seats


def _furniture(rng: np.random.Generator, g: Grid, ground: Ground, lay: Layout, parts: list[Mesh]) -> None:
    """Street lights (arms over the road) and trees along both curbs of every street, block by block."""
    for st in g.sx + g.sy:
        for side in (-1, 1):
            n_pole = st.n_lo - 0.6 if side < 0 else st.n_hi + 0.6
            n_tree = st.n_lo - 1.6 if side < 0 else st.n_hi + 1.6
            towards = st.xy(0.0, 0.0) - st.xy(0.0, n_pole)  # from the curb line to the street's centre
            yaw = float(np.arctan2(towards[1], towards[0]))
            k = 1 if st.axis == "x" else 0  # the world coordinate across the street
            for u0, u1 in g.intervals(st.axis):  # clear of the rounded curbs and the corners' references
                sidewalk_furniture(rng, ground, lay, parts, u0 + 2.5, u1 - 2.5, float(st.xy(0.0, n_pole)[k]),
                                   float(st.xy(0.0, n_tree)[k]), st.axis, yaw)


# ------------------------------------------------------------------------------------------------ routes
def _neighbours(g: Grid, node: tuple[int, int]) -> list[tuple[int, int]]:
    i, j = node
    out = [(i + di, j + dj) for di, dj in ((1, 0), (-1, 0), (0, 1), (0, -1))]
    return [(a, b) for a, b in out if 0 <= a < len(g.sy) and 0 <= b < len(g.sx)]


def _walk(rng: np.random.Generator, g: Grid, start: tuple[int, int], prev: tuple[int, int] | None, length: float,
          goal: tuple[int, int] | None = None) -> list[tuple[int, int]]:
    """Intersections visited from ``start`` (arrived at from ``prev``): no U-turns, straight on half the time,
    heading for ``goal`` (when given) until it is reached, then on until ``length`` m more are driven."""
    nodes, dist = [start], 0.0
    reached = goal is None or goal == start
    while not reached or dist < length:
        cur = nodes[-1]
        back = prev if len(nodes) == 1 else nodes[-2]
        opts = [n for n in _neighbours(g, cur) if n != back] or _neighbours(g, cur)
        if not reached:
            d = abs(goal[0] - cur[0]) + abs(goal[1] - cur[1])
            opts = [n for n in opts if abs(goal[0] - n[0]) + abs(goal[1] - n[1]) < d] or opts
        straight = None if back is None else (2 * cur[0] - back[0], 2 * cur[1] - back[1])
        nxt = straight if straight in opts and rng.random() < 0.5 else opts[int(rng.integers(len(opts)))]
        if reached:
            dist += float(np.linalg.norm(g.node(*nxt) - g.node(*cur)))
        reached = reached or nxt == goal
        nodes.append(nxt)
    return nodes


def _route_xy(rng: np.random.Generator, g: Grid, nodes: list[tuple[int, int]]) -> tuple[np.ndarray, np.ndarray]:
    """The lane-keeping polyline of a route through ``nodes`` (every 0.5 m) with circular arcs at the turns,
    and the distance along it at each node. An arc keeps at least the nearer lane's distance to the curb from
    the rounded curb on the inside of the turn (its radius: the curb's plus the larger of the two lanes'
    distances to that curb, plus up to 0.8 m turning right, 1.5 m turning left)."""
    pts, at = [], []
    dirs = [g.node(*b) - g.node(*a) for a, b in zip(nodes[:-1], nodes[1:], strict=True)]
    dirs = [d / np.linalg.norm(d) for d in dirs]
    streets = [g.street_between(a, b) for a, b in zip(nodes[:-1], nodes[1:], strict=True)]
    sgns = [int(np.sign(d[0] if st.axis == "x" else d[1])) for d, st in zip(dirs, streets, strict=True)]
    offs = [np.array([d[1], -d[0]]) * st.lane / 2 for d, st in zip(dirs, streets, strict=True)]
    pts.append(g.node(*nodes[0]) + offs[0])
    at.append(0)
    for k in range(1, len(nodes) - 1):
        d1, d2 = dirs[k - 1], dirs[k]
        P = g.node(*nodes[k]) + offs[k - 1] + (offs[k] if abs(float(d1 @ d2)) < 0.5 else 0.0)
        if abs(float(d1 @ d2)) > 0.5:  # straight on
            at.append(len(pts))
            pts.append(P)
            continue
        left = d1[0] * d2[1] - d1[1] * d2[0] > 0
        inside = max(streets[k - 1].side(sgns[k - 1], left), streets[k].side(sgns[k], left))
        r = g.corner_r + inside + float(rng.uniform(0.0, 1.5 if left else 0.8))
        C = P - d1 * r + d2 * r
        th = np.linspace(0, np.pi / 2, max(8, int(r * np.pi / 2 / 0.25)))
        arc = C + r * (np.cos(th)[:, None] * -d2 + np.sin(th)[:, None] * d1)
        at.append(len(pts) + len(arc) // 2)
        pts += list(arc)
    at.append(len(pts))
    pts.append(g.node(*nodes[-1]) + offs[-1])
    pts = np.array(pts)
    s = np.concatenate([[0.0], np.cumsum(np.linalg.norm(np.diff(pts, axis=0), axis=1))])
    si = np.arange(0.0, s[-1], 0.5)
    xy = np.stack([np.interp(si, s, pts[:, 0]), np.interp(si, s, pts[:, 1])], 1)
    return xy, s[at]


def _car_route(rng: np.random.Generator, g: Grid, a: tuple[int, int], b: tuple[int, int] | None, speed: float,
               duration: float) -> tuple[np.ndarray, float]:
    """A route through intersection ``a`` (and on to ``b`` first, when given), long enough either side of the
    returned distance along it (at ``a``, or a drawn point of the way from ``a`` to ``b``) to drive the
    recording's first / second half and the margin at ``speed``."""
    half = speed * (duration / 2 + MARGIN_S) + 30.0
    lead = _walk(rng, g, a, b, half)  # arriving at a from anywhere but b, so that b can be next
    ahead = _walk(rng, g, a, lead[1], half, goal=b)
    nodes = lead[::-1] + ahead[1:]
    xy, s_nodes = _route_xy(rng, g, nodes)
    k_a = len(lead) - 1
    s_mid = float(s_nodes[k_a])
    if b is not None:
        k_b = k_a + ahead.index(b)
        s_mid += float(rng.uniform(0.2, 0.8)) * (float(s_nodes[k_b]) - s_mid)
    return xy, s_mid


def _route_motion(rng: np.random.Generator, g: Grid, a: tuple[int, int], b: tuple[int, int] | None, speed: float,
                  lateral_acc: tuple[float, float], shift: float, duration: float) -> RouteMotion:
    """A car's motion along a route through ``a`` (on to ``b``: :func:`_car_route`), at the route's drawn point
    (moved by up to ``shift`` m either way) halfway through the recording."""
    xy, s_mid = _car_route(rng, g, a, b, speed, duration)
    motion = RouteMotion(xy, speed, 0.0, "once", 0.04, 0.07, float(rng.uniform(0, 6)),
                         lateral_acc=float(rng.uniform(*lateral_acc)))
    s_mid += float(rng.uniform(-shift, shift)) if shift > 0 else 0.0
    motion.s0 = float(motion.distance_at(float(motion.time_at(s_mid)) - duration / 2))
    return motion


# ----------------------------------------------------------------------------------------------- walkers
def _ring(b: Block, g: Grid, rng: np.random.Generator) -> np.ndarray:
    """A loop on the sidewalks round the inner block ``b`` (2.2 m or more from the curbs, 0.6 m or more from
    the facades), corners rounded (3 m), a point every 0.25 m, in a drawn direction."""
    frac = float(rng.uniform(0, 1))

    def line(street: Street, upper: bool) -> float:
        off = 2.2 + frac * (street.walk - 2.8)
        lo, hi = street.road()
        return hi + off if upper else lo - off

    x0, x1 = line(g.sy[b.i - 1], True), line(g.sy[b.i], False)
    y0, y1 = line(g.sx[b.j - 1], True), line(g.sx[b.j], False)
    r = 3.0
    corners = [(x1 - r, y0 + r, -np.pi / 2), (x1 - r, y1 - r, 0.0), (x0 + r, y1 - r, np.pi / 2),
               (x0 + r, y0 + r, np.pi)]
    pts = []
    for cx, cy, a0 in corners:  # counter-clockwise: each straight side, then the corner's arc
        th = a0 + np.linspace(0, np.pi / 2, 8)
        pts += list(np.column_stack([cx + r * np.cos(th), cy + r * np.sin(th)]))
    pts.append(pts[0])
    pts = np.array(pts)
    if rng.random() < 0.5:
        pts = pts[::-1]
    s = np.concatenate([[0.0], np.cumsum(np.linalg.norm(np.diff(pts, axis=0), axis=1))])
    si = np.append(np.arange(0.0, s[-1], 0.25), s[-1])
    xy = np.stack([np.interp(si, s, pts[:, 0]), np.interp(si, s, pts[:, 1])], 1)
    return xy


def _distance_to(xy: np.ndarray, p: np.ndarray) -> float:
    """Distance along the polyline ``xy`` of its point nearest ``p``."""
    s = np.concatenate([[0.0], np.cumsum(np.linalg.norm(np.diff(xy, axis=0), axis=1))])
    return float(s[int(np.argmin(np.linalg.norm(xy - p, axis=1)))])


def _sidewalk_spot(rng: np.random.Generator, g: Grid, lo_off: float, hi_off: float) -> tuple[Street, float, float,
                                                                                                float]:
    """A street, the stretch (u0, u1) of one of its sidewalks along a block, and a line along it ``lo_off`` to
    ``walk - hi_off`` from the curb (n across the street)."""
    st = (g.sx + g.sy)[int(rng.integers(len(g.sx) + len(g.sy)))]
    u0, u1 = g.intervals(st.axis)[int(rng.integers(len(g.intervals(st.axis))))]
    off = float(rng.uniform(lo_off, st.walk - hi_off))
    n = st.n_hi + off if rng.random() < 0.5 else st.n_lo - off
    return st, u0 + 1.0, u1 - 1.0, n


# ------------------------------------------------------------------------------------------------ actors
class Movers:
    """The tracks of the cars and people placed so far, sampled at ``tau`` (the recording and its margins), so
    that a new one is drawn again where it would run into one of them: cars as 4.9 x 1.9 m boxes (0.5 m
    apart end to end, 0.2 m side by side), people as points 0.8 m apart."""

    L, W = 4.9, 1.9

    def __init__(self, tau: np.ndarray):
        self.tau = tau
        self.cars: list[tuple[np.ndarray, np.ndarray, np.ndarray]] = []
        self.people: list[tuple[np.ndarray, np.ndarray]] = []

    def _state(self, motion) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        return motion.state(self.tau)

    def car_free(self, motion) -> bool:
        xy, h, vis = self._state(motion)
        c, s = np.cos(h), np.sin(h)
        for xy2, h2, vis2 in self.cars:
            d = xy2 - xy
            dx, dy = np.abs(c * d[:, 0] + s * d[:, 1]), np.abs(-s * d[:, 0] + c * d[:, 1])
            cp, sp = np.abs(np.cos(h2 - h)), np.abs(np.sin(h2 - h))
            hx, hy = 0.5 * (self.L * cp + self.W * sp), 0.5 * (self.L * sp + self.W * cp)
            if np.any(vis & vis2 & (dx < 0.5 * self.L + hx + 0.5) & (dy < 0.5 * self.W + hy + 0.2)):
                return False
        return True

    def add_car(self, motion) -> None:
        self.cars.append(self._state(motion))

    def person_free(self, motion) -> bool:
        xy, _, vis = self._state(motion)
        return not any(np.any(vis & vis2 & (np.linalg.norm(xy2 - xy, axis=1) < 0.8)) for xy2, vis2 in self.people)

    def add_person(self, motion) -> None:
        xy, _, vis = self._state(motion)
        self.people.append((xy, vis))

    def place(self, draw: Callable[[], Any], car: bool, tries: int, keep: bool = False):
        """Call ``draw()`` (it returns a motion) until the mover is clear of those placed, ``tries`` times at most,
        and place it; with ``keep`` the last one drawn is placed anyway, else None is returned for it."""
        free, add = (self.car_free, self.add_car) if car else (self.person_free, self.add_person)
        for _ in range(tries):
            motion = draw()
            if free(motion):
                break
        else:
            if not keep:
                return None
        add(motion)
        return motion


def _reference_nodes(rng: np.random.Generator, g: Grid, nodes: list, n: int) -> list[tuple[int, int]]:
    """``n`` different intersections, each after the first next to one already chosen where there is one (the
    instrumented intersections of a district: neighbours see the street between them)."""
    out = [nodes[int(rng.integers(len(nodes)))]]
    while len(out) < n:
        free = [m for m in nodes if m not in out]
        near = [m for m in free if any(m in _neighbours(g, o) for o in out)]
        pool = near or free
        out.append(pool[int(rng.integers(len(pool)))])
    return out


def _car_targets(cc: CityConfig, L, rng: np.random.Generator, g: Grid, ref_nodes: list, duration: float,
                 ground: Ground, ids: IdCounter, movers: Movers) -> list[TargetSpec]:
    """Cars carrying targets through one reference's intersection on towards another's, a neighbouring one where
    there is one (20-80 % of the way there halfway through the recording); a route that runs into a car already
    placed is drawn again (20 times at most, then kept)."""
    out = []
    for k in range(cc.car_targets):
        a = ref_nodes[k % len(ref_nodes)]
        others = [m for m in ref_nodes if m != a]
        others = [m for m in others if m in _neighbours(g, a)] or others
        b = others[int(rng.integers(len(others)))] if others else None
        speed = float(rng.uniform(*L.rig_speed))
        motion = movers.place(lambda a=a, b=b, v=speed: _route_motion(rng, g, a, b, v, (2.0, 3.0), 0.0, duration),
                              car=True, tries=20, keep=True)
        rig, pose, _, _ = roof_rig(rng, motion, ground, ids)
        out.append(TargetSpec(f"car_{k + 1:02d}", rig, pose, speed, "car"))
    return out


def _walker_targets(cc: CityConfig, rng: np.random.Generator, g: Grid, inner: list[Block], ref_nodes: list,
                    duration: float, ground: Ground, ids: IdCounter, movers: Movers) -> list[TargetSpec]:
    """People carrying targets round a block at a reference's intersection, at its corner halfway through the
    recording (give or take 12 m); drawn again (20 times at most) where they would walk into someone."""
    out = []
    for k in range(cc.walker_targets):
        i, j = ref_nodes[k % len(ref_nodes)]
        near = [b for b in inner if b.i in (i, i + 1) and b.j in (j, j + 1)]
        speed, corner = float(rng.uniform(*cc.walker_speed)), g.node(i, j)

        def draw(near=near, node=corner, v=speed) -> PathMotion:
            loop = _ring(near[int(rng.integers(len(near)))], g, rng)
            s_mid = _distance_to(loop, node) + float(rng.uniform(-12, 12))
            return PathMotion(loop, v, s_mid - v * duration / 2, "loop", 0.06, 0.15, float(rng.uniform(0, 6)))

        motion = movers.place(draw, car=False, tries=20, keep=True)
        rig, pose, _, _ = person_rig(rng, motion, ground, ids)
        out.append(TargetSpec(f"walker_{k + 1:02d}", rig, pose, speed, "walker"))
    return out


def _traffic(cc: CityConfig, L, rng: np.random.Generator, g: Grid, nodes: list, duration: float, ground: Ground,
             ids: IdCounter, movers: Movers) -> list[Actor]:
    """Cars driving random routes through the grid, and cars parked in the parking strips; one that would run
    into a car already placed is drawn again (10 times at most, then left out)."""
    out: list[Actor] = []
    for _ in range(draw_count(rng, L.cars)):
        v = float(rng.uniform(*cc.traffic_speed))
        mot = movers.place(lambda v=v: _route_motion(rng, g, nodes[int(rng.integers(len(nodes)))], None, v,
                                                     (2.0, 3.5), 25.0, duration), car=True, tries=10)
        if mot is not None:
            out.append(Car(ids(), mot, ground, rng))
    parking = [s for s in g.sx + g.sy if s.park > 0]
    for _ in range(draw_count(rng, L.parked_cars) if parking else 0):
        st = parking[int(rng.integers(len(parking)))]
        u0, u1 = g.intervals(st.axis)[int(rng.integers(len(g.intervals(st.axis))))]
        p = st.xy(float(rng.uniform(u0 + 9, u1 - 9)), st.lane + st.park / 2)
        yaw = (0.0 if st.axis == "x" else np.pi / 2) + float(rng.choice([0, np.pi]) + rng.normal(0, 0.03))
        mot = StaticMotion(p, yaw)
        if movers.car_free(mot):
            movers.add_car(mot)
            out.append(Car(ids(), mot, ground, rng, kind="parked_car"))
    return out


def _people(L, rng: np.random.Generator, g: Grid, inner: list[Block], seats: list, ground: Ground, ids: IdCounter,
            movers: Movers, lay: Layout) -> list[Actor]:
    """Pedestrians round the blocks or back and forth along a block's sidewalk, standing people on the
    sidewalks (each drawn again, 10 times at most, where they would meet someone) and people on the plazas'
    benches."""
    out: list[Actor] = []

    def walk(v: float) -> PathMotion:
        if inner and rng.random() < 0.5:
            path = _ring(inner[int(rng.integers(len(inner)))], g, rng)
            mode = "loop"
        else:
            st, u0, u1, n = _sidewalk_spot(rng, g, 2.2, 0.6)
            a = float(rng.uniform(u0, u1))
            b = float(np.clip(a + np.sign(u0 + u1 - 2 * a) * rng.uniform(15, 50), u0, u1))  # the longer way
            path = np.array([st.xy(u, n) for u in np.linspace(a, b, 100)])
            mode = "pingpong"
        return PathMotion(path, v, float(rng.uniform(0, 500)), mode, 0.08, 0.1, float(rng.uniform(0, 6)))

    for _ in range(draw_count(rng, L.walkers)):
        v = float(rng.uniform(0.8, 1.6))
        mot = movers.place(lambda v=v: walk(v), car=False, tries=10)
        if mot is not None:
            out.append(Pedestrian(ids(), mot, ground, rng, "walk"))
    for _ in range(draw_count(rng, L.standing)):
        st, u0, u1, n = _sidewalk_spot(rng, g, 1.0, 0.5)
        mot = StaticMotion(st.xy(float(rng.uniform(u0, u1)), n), float(rng.uniform(-np.pi, np.pi)))
        if lay.free(mot.xy0, 0.5, paths=False) and movers.person_free(mot):
            lay.circles.append((mot.xy0, 0.5))
            movers.add_person(mot)
            out.append(Pedestrian(ids(), mot, ground, rng, "stand", kind="standing"))
    for seat, yaw in seats[: draw_count(rng, L.sitting)]:
        out.append(Pedestrian(ids(), StaticMotion(seat, yaw), ground, rng, "sit", kind="sitting"))
    return out


# ----------------------------------------------------------------------------------------------- builder
def build_city(cc: CityConfig, L, rng: np.random.Generator, duration: float) -> Scenario:
    """Draw one city (see the module docstring and :class:`CityConfig`; ``L`` is the scenario's
    :class:`~lidar_fg.sim.scenarios.LayoutConfig`)."""
    g = _grid(cc, rng)
    ground, refl = _ground(rng, g)
    parts: list[Mesh] = [mk.heightfield(ground.x, ground.y, ground.Z, refl)]
    _markings(rng, g, ground, parts)
    lay = Layout(rng)
    blocks = _blocks(g)
    n_buildings, seats = 0, []
    for b in blocks:
        b.plaza = b.inner and rng.random() < cc.plaza_prob
        if b.plaza:
            seats += _plaza(rng, L, lay, ground, b, parts)
        else:
            n_buildings += _built_block(cc, rng, ground, b, parts)
    _furniture(rng, g, ground, lay, parts)

    # references on poles at the corners of different intersections, 0.8 m behind the rounded curb
    nodes = [(i, j) for j in range(len(g.sx)) for i in range(len(g.sy))]
    ref_nodes = _reference_nodes(rng, g, nodes, cc.references)
    refs, ref_draws = [], {}
    for k, (i, j) in enumerate(ref_nodes):
        qx, qy = (1 if rng.random() < 0.5 else -1), (1 if rng.random() < 0.5 else -1)
        (xa, xb), (ya, yb) = g.sy[i].road(), g.sx[j].road()
        K = np.array([xb if qx > 0 else xa, yb if qy > 0 else ya])
        xy = K + np.array([qx, qy]) * (g.corner_r * (np.sqrt(2) - 1) + 0.8) / np.sqrt(2)
        h = float(rng.uniform(*cc.reference_height_m))
        z = float(ground.z_at(*xy))
        parts.append(mk.cylinder(0.09, h - 0.12, (*xy, z), 10, 0.5))
        lay.circles.append((xy, 1.0))
        T = poses_from_ypr(np.array([[*xy, z + h]]), rng.uniform(-np.pi, np.pi), np.radians(rng.uniform(-1.5, 1.5)),
                           np.radians(rng.uniform(-1.5, 1.5)))[0]
        name = "reference" if k == 0 else f"reference_{k + 1}"
        refs.append((name, T))
        ref_draws[name] = {"intersection": [i, j], "corner": [qx, qy], "height_m": h}

    ids = IdCounter()
    movers = Movers(np.arange(-MARGIN_S, duration + MARGIN_S, 0.05))
    targets = _car_targets(cc, L, rng, g, ref_nodes, duration, ground, ids, movers)
    inner = [b for b in blocks if b.inner]
    targets += _walker_targets(cc, rng, g, inner, ref_nodes, duration, ground, ids, movers)
    actors: list[Actor] = [t.rig for t in targets]
    actors += _traffic(cc, L, rng, g, nodes, duration, ground, ids, movers)
    actors += _people(L, rng, g, inner, seats, ground, ids, movers, lay)

    draws = {
        "area_m": [g.x1 - g.x0, g.y1 - g.y0],
        "streets_x": [{"y": s.c, "lane_m": s.lane, "parking_m": s.park, "sidewalk_m": s.walk} for s in g.sx],
        "streets_y": [{"x": s.c, "lane_m": s.lane, "parking_m": s.park, "sidewalk_m": s.walk} for s in g.sy],
        "blocks": len(blocks), "plazas": sum(b.plaza for b in blocks), "buildings": n_buildings,
        "references": ref_draws,
        "targets": {t.name: {"kind": t.kind, "speed": t.speed, "rig_id": t.rig.id} for t in targets},
        "actor_counts": dict(Counter(a.kind for a in actors)),
    }
    first = targets[0]
    return Scenario("city", StaticScene(Mesh.concat(parts), ground), actors, refs[0][1], first.rig, first.target_pose,
                    rig_speed=first.speed, draws=draws, target_name=first.name, target_kind=first.kind,
                    extra_references=refs[1:], extra_targets=targets[1:])
