"""Occupancy grids, geodesic distance fields, shortest paths and view points.

Distances are Dijkstra on the 8-connected grid of cells the robot's disc fits in (scipy's csgraph). Two edge
weightings share one graph: true lengths for metrics (geodesic distance to goal, SPL's d0), and lengths that
penalise hugging walls for the expert's paths, so the expert drives through the middle of a doorway.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
from scipy import ndimage
from scipy.sparse import csr_matrix
from scipy.sparse.csgraph import dijkstra

from sim.geometry import wrap
from sim.layout import GRID_RESOLUTION, Layout, Rect, rasterize
from sim.records import Pose

VIEW_RADIUS = 1.0  # a view point lies within this distance of the object's footprint
TALL_OBJECT = 1.2  # furniture at least this tall blocks the line of sight
_NEIGHBOURS = [(-1, -1), (-1, 0), (-1, 1), (0, -1), (0, 1), (1, -1), (1, 0), (1, 1)]


@dataclass
class Field:
    """Geodesic distances from a set of sources, with the predecessor tree that walks back to them."""

    distance: np.ndarray  # (H, W) metres, inf where unreachable
    predecessors: np.ndarray  # per free node, -9999 at sources / unreachable

    def __post_init__(self) -> None:
        self._tree: list[int] | None = None

    def walk(self, node: int) -> list[int]:
        """`node` and its predecessors down to the source (the tree as a list: numpy scalar reads, one per node
        of every path, cost more than the list once)."""
        if self._tree is None:
            self._tree = self.predecessors.tolist()
        tree, nodes = self._tree, [node]
        while (node := tree[node]) >= 0:
            nodes.append(node)
        return nodes


class NavGrid:
    def __init__(self, layout: Layout, radius: float, resolution: float = GRID_RESOLUTION):
        self.layout = layout
        self.radius = radius
        self.res = resolution
        self.bounds: Rect = layout.bounds
        self.walls = rasterize(layout.walls, self.bounds, resolution)
        self.obstacles = self.walls | rasterize([i.footprint for i in layout.instances], self.bounds, resolution)
        self.clearance = ndimage.distance_transform_edt(~self.obstacles) * resolution
        border = np.zeros_like(self.obstacles)
        border[[0, -1], :] = border[:, [0, -1]] = True
        self.free = (self.clearance > radius) & ~border
        self.shape = self.free.shape
        self._node = np.full(self.shape, -1, dtype=np.int64)
        cells = np.flatnonzero(self.free.ravel())
        self._node.ravel()[cells] = np.arange(len(cells))
        self._cells = cells
        self._metric, self._expert = self._graphs()

    # --- coordinates ---------------------------------------------------------------------------------------
    def cell(self, x: float, y: float) -> tuple[int, int]:
        """The (row, col) of the cell holding (x, y), clamped to the grid (scalar arithmetic: np.clip of one value
        costs a microsecond, and facts and paths ask for cells every step)."""
        c = int(min(max((x - self.bounds.x0) / self.res, 0.0), self.shape[1] - 1))
        r = int(min(max((y - self.bounds.y0) / self.res, 0.0), self.shape[0] - 1))
        return r, c

    def point(self, r: int, c: int) -> tuple[float, float]:
        return (self.bounds.x0 + (c + 0.5) * self.res, self.bounds.y0 + (r + 0.5) * self.res)

    def points(self, cells: np.ndarray) -> np.ndarray:
        """`point` of many (N, 2) row/col cells at once, as (N, 2) world points (the same floats)."""
        return np.stack([self.bounds.x0 + (cells[:, 1] + 0.5) * self.res,
                         self.bounds.y0 + (cells[:, 0] + 0.5) * self.res], axis=1)

    def is_free(self, x: float, y: float) -> bool:
        return bool(self.free[self.cell(x, y)])

    def free_at(self, xy: np.ndarray) -> np.ndarray:
        """`is_free` for many world points ((N, 2)) at once."""
        c = np.clip((xy[:, 0] - self.bounds.x0) / self.res, 0, self.shape[1] - 1).astype(np.int64)
        r = np.clip((xy[:, 1] - self.bounds.y0) / self.res, 0, self.shape[0] - 1).astype(np.int64)
        return self.free[r, c]

    def collides(self, x: float, y: float, radius: float | None = None) -> bool:
        """True when a disc of `radius` (default: the robot's) at (x, y) touches an obstacle."""
        r, c = self.cell(x, y)
        return bool(self.clearance[r, c] < (self.radius if radius is None else radius))

    def free_cells(self) -> np.ndarray:
        """(N, 2) row/col indices of every cell the robot fits in."""
        return np.argwhere(self.free)

    # --- graphs and fields ---------------------------------------------------------------------------------
    def _graphs(self) -> tuple[csr_matrix, csr_matrix]:
        h, w = self.shape
        rows, cols = np.divmod(self._cells, w)
        src, dst, length = [], [], []
        for dr, dc in _NEIGHBOURS:
            r2, c2 = rows + dr, cols + dc
            ok = (r2 >= 0) & (r2 < h) & (c2 >= 0) & (c2 < w)
            ok[ok] &= self.free[r2[ok], c2[ok]]
            if dr and dc:  # no corner cutting past an obstacle
                ok[ok] &= self.free[rows[ok] + dr, cols[ok]] & self.free[rows[ok], cols[ok] + dc]
            src.append(np.flatnonzero(ok))
            dst.append(self._node[r2[ok], c2[ok]])
            length.append(np.full(int(ok.sum()), math.hypot(dr, dc) * self.res))
        s, d, L = np.concatenate(src), np.concatenate(dst), np.concatenate(length)
        n = len(self._cells)
        clear = self.clearance.ravel()[self._cells]
        comfort = self.radius + 0.35  # beyond this clearance there is no penalty
        penalty = 1.0 + 4.0 * np.clip((comfort - np.minimum(clear[s], clear[d])) / comfort, 0.0, 1.0) ** 2
        return csr_matrix((L, (s, d)), shape=(n, n)), csr_matrix((L * penalty, (s, d)), shape=(n, n))

    def field(self, sources: np.ndarray, expert: bool = False) -> Field:
        """Distances from the nearest of `sources` ((N, 2) cells); `expert` uses the wall-averse weights."""
        nodes = self._node[sources[:, 0], sources[:, 1]]
        nodes = np.unique(nodes[nodes >= 0])
        dist_full = np.full(self.shape, np.inf)
        if len(nodes) == 0:
            return Field(dist_full, np.full(len(self._cells), -9999))
        dist, pred, _ = dijkstra(self._expert if expert else self._metric, indices=nodes, min_only=True,
                              return_predecessors=True)
        dist_full.ravel()[self._cells] = dist
        return Field(dist_full, pred)

    def nearest_free_cell(self, x: float, y: float, within: int | None = None) -> tuple[int, int] | None:
        """The free cell closest to (x, y), searched within `within` cells (None: the whole grid)."""
        r, c = self.cell(x, y)
        r0, c0 = (0, 0) if within is None else (max(0, r - within), max(0, c - within))
        window = self.free if within is None else self.free[r0:r + within + 1, c0:c + within + 1]
        free = np.argwhere(window) + (r0, c0)
        if len(free) == 0:
            return None
        k = int(np.argmin(np.hypot(free[:, 0] - r, free[:, 1] - c)))
        return int(free[k, 0]), int(free[k, 1])

    def distance(self, fld: Field, x: float, y: float) -> float:
        """Geodesic distance from (x, y) to the field's sources; off-grid points take the nearest free cell."""
        r, c = self.cell(x, y)
        if self._node[r, c] >= 0:
            return float(fld.distance[r, c])
        near = self.nearest_free_cell(x, y, within=6)
        if near is None:
            return math.inf
        return float(fld.distance[near]) + float(np.hypot(near[0] - r, near[1] - c)) * self.res

    def path(self, fld: Field, x: float, y: float) -> np.ndarray:
        """World points from (x, y) down the predecessor tree to the nearest source; empty if unreachable."""
        r, c = self.cell(x, y)
        node = int(self._node[r, c])
        if node < 0 or not np.isfinite(fld.distance[r, c]):
            return np.zeros((0, 2))
        nodes = fld.walk(node)
        return self.points(np.stack(np.divmod(self._cells[nodes], self.shape[1]), axis=1))

    # --- line of sight and view points ----------------------------------------------------------------------
    def line_of_sight(self, blockers: np.ndarray, a: np.ndarray, b: tuple[float, float]) -> np.ndarray:
        """For each point in `a` ((N, 2) world), True when the straight line to `b` crosses no blocker cell."""
        b_arr = np.asarray(b, dtype=float)
        steps = int(np.ceil(np.max(np.linalg.norm(a - b_arr, axis=1), initial=0.0) / (self.res / 2))) + 1
        t = np.linspace(0.0, 1.0, steps)[None, :]
        # x and y of the samples apart ((N, steps) each), as flat cell indices: the same points, less memory traffic
        xs = a[:, :1] * (1 - t) + b_arr[0] * t
        ys = a[:, 1:] * (1 - t) + b_arr[1] * t
        cols = np.clip(((xs - self.bounds.x0) / self.res).astype(int), 0, self.shape[1] - 1)
        rows = np.clip(((ys - self.bounds.y0) / self.res).astype(int), 0, self.shape[0] - 1)
        return ~blockers.ravel().take(rows * self.shape[1] + cols).any(axis=1)

    def view_points(self, instance_id: str, reachable: np.ndarray | None = None) -> np.ndarray:
        """(N, 2) free cells within VIEW_RADIUS of the instance's footprint that see its centre."""
        inst = self.layout.instance(instance_id)
        fp = inst.footprint
        r0, c0 = self.cell(fp.x0 - VIEW_RADIUS, fp.y0 - VIEW_RADIUS)
        r1, c1 = self.cell(fp.x1 + VIEW_RADIUS, fp.y1 + VIEW_RADIUS)
        window = self.free[r0:r1 + 1, c0:c1 + 1]
        if reachable is not None:
            window = window & reachable[r0:r1 + 1, c0:c1 + 1]
        cells = np.argwhere(window) + (r0, c0)
        if len(cells) == 0:
            return cells
        xy = self.points(cells)
        dx = np.maximum(np.maximum(fp.x0 - xy[:, 0], 0), xy[:, 0] - fp.x1)
        dy = np.maximum(np.maximum(fp.y0 - xy[:, 1], 0), xy[:, 1] - fp.y1)
        near = np.hypot(dx, dy) <= VIEW_RADIUS
        cells, xy = cells[near], xy[near]
        tall = [i.footprint for i in self.layout.instances if i.height >= TALL_OBJECT and i.instance_id != instance_id]
        blockers = self.walls | rasterize(tall, self.bounds, self.res)
        fr0, fc0 = self.cell(fp.x0, fp.y0)
        fr1, fc1 = self.cell(fp.x1, fp.y1)
        blockers[fr0:fr1 + 1, fc0:fc1 + 1] = False
        return cells[self.line_of_sight(blockers, xy, (inst.x, inst.y))]

    def largest_component(self) -> np.ndarray:
        """The biggest connected region of free cells: where starts and goals may lie.

        4-connected, as the graph is: a diagonal edge needs both orthogonal neighbours free, so two cells that
        touch only at a corner are not linked and the geodesic distance between them is infinite."""
        labels, n = ndimage.label(self.free)
        if n == 0:
            return np.zeros_like(self.free)
        sizes = np.bincount(labels.ravel())[1:]
        return labels == (int(np.argmax(sizes)) + 1)


class Waypoints:
    """A fixed set of reachable cells whose expert fields are computed once each, on first use.

    Routes between waypoints then cost a walk down a cached predecessor tree instead of a Dijkstra over the
    whole grid per leg (about 3 ms each, the largest cost of a tracking episode's people after rendering).
    """

    def __init__(self, grid: NavGrid, reachable: np.ndarray, count: int, seed: int) -> None:
        cells = np.argwhere(reachable)
        rng = np.random.default_rng([seed, count])
        self.grid = grid
        self.cells = cells[np.sort(rng.choice(len(cells), size=min(count, len(cells)), replace=False))]
        self._fields: dict[int, Field] = {}
        self._legs: dict[tuple[int, float, float], np.ndarray] = {}

    def __len__(self) -> int:
        return len(self.cells)

    def point(self, k: int) -> tuple[float, float]:
        return self.grid.point(int(self.cells[k, 0]), int(self.cells[k, 1]))

    def field(self, k: int) -> Field:
        """Expert-weighted distances to waypoint `k`: its tree walks any free cell's shortest path to it."""
        if k not in self._fields:
            self._fields[k] = self.grid.field(self.cells[k:k + 1], expert=True)
        return self._fields[k]

    def leg(self, k: int, x: float, y: float) -> np.ndarray:
        """The smoothed shortest path from (x, y) to waypoint `k` (read-only; empty or one point if there is none).

        Kept per start and waypoint: people's routes run from waypoint to waypoint, and about a third of the legs
        an apartment's tracking episodes try are ones tried before."""
        key = (k, x, y)
        if key not in self._legs:
            leg = self.grid.path(self.field(k), x, y)
            if len(leg) >= 2:
                leg = smooth_path(self.grid, leg)
            leg.flags.writeable = False
            self._legs[key] = leg
        return self._legs[key]


def smooth_path(grid: NavGrid, points: np.ndarray, window: int = 9) -> np.ndarray:
    """Moving-average the 8-connected staircase into a drivable curve, keeping raw points where smoothing
    would leave free space; endpoints are kept exactly."""
    if len(points) <= 2:
        return points
    pad = window // 2
    padded = np.concatenate([np.repeat(points[:1], pad, 0), points, np.repeat(points[-1:], pad, 0)])
    kernel = np.ones(window) / window
    smooth = np.stack([np.convolve(padded[:, k], kernel, mode="valid") for k in range(2)], axis=1)
    ok = grid.free_at(smooth)
    smooth[~ok] = points[~ok]
    smooth[0], smooth[-1] = points[0], points[-1]
    return smooth


def arc_lengths(points: np.ndarray) -> np.ndarray:
    """Cumulative distance along a polyline from its first point, one value per point."""
    return np.concatenate([[0.0], np.cumsum(np.linalg.norm(np.diff(points, axis=0), axis=1))])


def resample(points: np.ndarray, spacing: float) -> np.ndarray:
    """Points every `spacing` metres of arc length along a polyline, the last point always included."""
    if len(points) < 2:
        return points.copy()
    s = arc_lengths(points)
    if s[-1] < 1e-9:
        return points[:1].copy()
    targets = np.arange(0.0, s[-1], spacing)
    if s[-1] - targets[-1] > 1e-6:
        targets = np.append(targets, s[-1])
    return np.stack([np.interp(targets, s, points[:, k]) for k in range(2)], axis=1)


def turn_towards(poses: list[Pose], heading: float, turn_step: float) -> None:
    """Append turn-in-place poses at the last pose until it is within one turn step of `heading`."""
    x, y, yaw = poses[-1].as_tuple()
    while abs(wrap(heading - yaw)) > turn_step + 1e-9:
        yaw = float(wrap(yaw + math.copysign(turn_step, wrap(heading - yaw))))
        poses.append(Pose(x, y, yaw))


def drive_poses(grid: NavGrid, start: Pose, raw: np.ndarray, spacing: float, turn_step: float) -> list[Pose]:
    """The poses of driving a grid path from `start`: smoothed, one pose per `spacing` metres, turning in place
    (at most `turn_step` per pose) wherever the next point lies further round than that."""
    poses = [start]
    if len(raw) == 0:
        return poses
    path = resample(smooth_path(grid, raw), spacing)
    x, y = start.x, start.y
    for px, py in path[1:]:
        heading = math.atan2(py - y, px - x)
        turn_towards(poses, heading, turn_step)
        x, y = float(px), float(py)
        poses.append(Pose(x, y, heading))
    return poses
