"""Navigability grid of a scene and A* shortest paths / geodesic distances on it.

Cells are `cell_size` squares over the house's floor rectangle, indexed (iz, ix) (row = z, column = x).
A cell is free when its centre is farther than `agent_radius` from every obstacle footprint (boxes whose
bottom is below `agent_height`: walls, furniture; door lintels are not obstacles). Moves are 8-connected
with unit cost `cell_size` (√2 diagonally); a diagonal move may not cut a blocked corner. The grid metric is
symmetric and satisfies the triangle inequality; `geodesic_distance` between two floor points adds the
straight offsets from each point to its cell centre.
"""

from __future__ import annotations

import heapq
import math

import numpy as np

from navimaster_jax.envs.embodied.scene import Scene

Cell = tuple[int, int]
_SQRT2 = math.sqrt(2.0)


class UnreachableError(ValueError):
    """No navigable path joins the two points."""


def _neighbours(connectivity: int):
    orth = [(-1, 0), (1, 0), (0, -1), (0, 1)]
    if connectivity == 4:
        return [(d, 1.0) for d in orth]
    if connectivity == 8:
        return [(d, 1.0) for d in orth] + [((a, b), _SQRT2) for a in (-1, 1) for b in (-1, 1)]
    raise ValueError(f"connectivity must be 4 or 8, got {connectivity}")


def _moves(free: np.ndarray, cell: Cell, nbrs):
    r, c = cell
    h, w = free.shape
    for (dr, dc), cost in nbrs:
        rr, cc = r + dr, c + dc
        if not (0 <= rr < h and 0 <= cc < w) or not free[rr, cc]:
            continue
        if dr and dc and not (free[r + dr, c] and free[r, c + dc]):
            continue  # no corner cutting
        yield (rr, cc), cost


def astar(free: np.ndarray, start: Cell, goal: Cell, connectivity: int = 8) -> tuple[list[Cell], float]:
    """A* on a boolean grid with the octile (8-conn.) or Manhattan (4-conn.) heuristic.

    Args:
      free: (rows, cols) bool, True where navigable.
      start, goal: (row, col) cells.
      connectivity: 4 or 8.

    Returns:
      (cells from start to goal inclusive, path cost in cell units).

    Raises:
      UnreachableError: if start or goal is blocked or no path exists.
    """
    nbrs = _neighbours(connectivity)
    for name, cell in (("start", start), ("goal", goal)):
        if not (0 <= cell[0] < free.shape[0] and 0 <= cell[1] < free.shape[1]) or not free[cell]:
            raise UnreachableError(f"astar: {name} cell {cell} is outside the grid or not navigable")

    def h(cell: Cell) -> float:
        dr, dc = abs(cell[0] - goal[0]), abs(cell[1] - goal[1])
        if connectivity == 4:
            return float(dr + dc)
        return max(dr, dc) + (_SQRT2 - 1.0) * min(dr, dc)

    g = {start: 0.0}
    parent: dict[Cell, Cell] = {}
    heap = [(h(start), 0.0, start)]
    closed: set[Cell] = set()
    while heap:
        _, gc, cell = heapq.heappop(heap)
        if cell in closed:
            continue
        if cell == goal:
            path = [cell]
            while path[-1] != start:
                path.append(parent[path[-1]])
            return path[::-1], gc
        closed.add(cell)
        for nxt, cost in _moves(free, cell, nbrs):
            ng = gc + cost
            if ng < g.get(nxt, math.inf) - 1e-12:
                g[nxt] = ng
                parent[nxt] = cell
                heapq.heappush(heap, (ng + h(nxt), ng, nxt))
    raise UnreachableError(f"astar: no path from {start} to {goal}")


def dijkstra(free: np.ndarray, start: Cell, connectivity: int = 8) -> np.ndarray:
    """Distances (cell units) from `start` to every cell; inf where unreachable. (rows, cols) float64."""
    nbrs = _neighbours(connectivity)
    dist = np.full(free.shape, np.inf)
    if not free[start]:
        return dist
    dist[start] = 0.0
    heap = [(0.0, start)]
    while heap:
        d, cell = heapq.heappop(heap)
        if d > dist[cell]:
            continue
        for nxt, cost in _moves(free, cell, nbrs):
            if d + cost < dist[nxt] - 1e-12:
                dist[nxt] = d + cost
                heapq.heappush(heap, (d + cost, nxt))
    return dist


def footprint_distance(px: np.ndarray, pz: np.ndarray, scene: Scene, i: int) -> np.ndarray:
    """Distance (metres) from floor points (px, pz) (same shape) to the footprint rectangle of box i."""
    c, s = math.cos(float(scene.yaw[i])), math.sin(float(scene.yaw[i]))
    dx, dz = px - scene.center[i, 0], pz - scene.center[i, 2]
    lx, lz = dx * c - dz * s, dx * s + dz * c  # box frame
    ex = np.maximum(np.abs(lx) - scene.half[i, 0], 0.0)
    ez = np.maximum(np.abs(lz) - scene.half[i, 2], 0.0)
    return np.hypot(ex, ez)


class NavGrid:
    """The navigability grid of one scene.

    Attributes:
      free: (rows, cols) bool, navigable cells (obstacles inflated by the agent radius).
      occupied: (rows, cols) bool, cells whose centre lies inside an obstacle footprint (no inflation).
      origin: (x0, z0) of cell (0, 0)'s corner; cell_size: metres.
    """

    def __init__(
        self, scene: Scene, cell_size: float = 0.1, agent_radius: float = 0.18, agent_height: float = 1.5
    ):
        if cell_size <= 0 or agent_radius < 0:
            raise ValueError(
                f"NavGrid: need cell_size > 0 and agent_radius >= 0, got {cell_size}, {agent_radius}"
            )
        self.scene, self.cell_size, self.agent_radius = scene, float(cell_size), float(agent_radius)
        x0, z0, x1, z1 = scene.bounds
        self.origin = (x0, z0)
        cols, rows = math.ceil((x1 - x0) / cell_size), math.ceil((z1 - z0) / cell_size)
        xs = x0 + (np.arange(cols) + 0.5) * cell_size
        zs = z0 + (np.arange(rows) + 0.5) * cell_size
        px, pz = np.meshgrid(xs, zs)  # (rows, cols)
        # Start from the distance to the outer walls, then take the minimum over obstacle footprints.
        clearance = np.minimum.reduce([px - x0, x1 - px, pz - z0, z1 - pz])
        self.obstacle_distance = np.full(px.shape, np.inf)
        self.obstacle_ids = []
        for i in range(scene.num_boxes):
            bottom = scene.center[i, 1] - scene.half[i, 1]
            if bottom >= agent_height:
                continue
            self.obstacle_ids.append(i)
            self.obstacle_distance = np.minimum(self.obstacle_distance, footprint_distance(px, pz, scene, i))
        self.occupied = self.obstacle_distance <= 0.0
        self.free = np.minimum(self.obstacle_distance, clearance) > agent_radius
        self._dist_cache: dict[Cell, np.ndarray] = {}

    @property
    def shape(self) -> tuple[int, int]:
        return self.free.shape

    def to_cell(self, point) -> Cell:
        """Floor point (x, z) → (row, col), clamped to the grid."""
        col = math.floor((float(point[0]) - self.origin[0]) / self.cell_size)
        row = math.floor((float(point[1]) - self.origin[1]) / self.cell_size)
        return min(max(row, 0), self.shape[0] - 1), min(max(col, 0), self.shape[1] - 1)

    def to_point(self, cell: Cell) -> np.ndarray:
        """(row, col) → cell-centre floor point (x, z)."""
        return np.array(
            [
                self.origin[0] + (cell[1] + 0.5) * self.cell_size,
                self.origin[1] + (cell[0] + 0.5) * self.cell_size,
            ]
        )

    def is_navigable(self, point) -> bool:
        """Whether the floor point lies inside the grid on a free cell."""
        x0, z0, x1, z1 = self.scene.bounds
        if not (x0 <= point[0] <= x1 and z0 <= point[1] <= z1):
            return False
        return bool(self.free[self.to_cell(point)])

    def distances_from(self, point) -> np.ndarray:
        """Grid distances in metres from the point's cell to all cells (cached per cell)."""
        cell = self.to_cell(point)
        if cell not in self._dist_cache:
            if len(self._dist_cache) > 64:
                self._dist_cache.clear()
            self._dist_cache[cell] = dijkstra(self.free, cell) * self.cell_size
        return self._dist_cache[cell]

    def shortest_path(self, a, b) -> np.ndarray:
        """Shortest navigable path between floor points a and b as (K, 2) points [a, cell centres…, b].

        Raises:
          UnreachableError: if either point is not navigable or no path joins them.
        """
        a, b = np.asarray(a, float)[:2], np.asarray(b, float)[:2]
        for name, p in (("start", a), ("goal", b)):
            if not self.is_navigable(p):
                raise UnreachableError(
                    f"shortest_path: {name} point {tuple(np.round(p, 3))} is not navigable"
                )
        ca, cb = self.to_cell(a), self.to_cell(b)
        if ca == cb:
            return np.stack([a, b])
        cells, _ = astar(self.free, ca, cb)
        return np.stack([a, *(self.to_point(c) for c in cells), b])

    def geodesic_distance(self, a, b) -> float:
        """Length of `shortest_path(a, b)`; inf when unreachable or off the navigable area."""
        try:
            path = self.shortest_path(a, b)
        except UnreachableError:
            return math.inf
        return path_length(path)

    def nearest_reachable(self, target, source) -> np.ndarray:
        """The free cell centre reachable from `source` that is nearest (Euclidean) to `target` (x, z).

        Returns `target` itself when it is navigable and reachable.
        """
        dist = self.distances_from(source)
        if self.is_navigable(target) and np.isfinite(dist[self.to_cell(target)]):
            return np.asarray(target, float)[:2]
        rows, cols = np.nonzero(np.isfinite(dist))
        xs = self.origin[0] + (cols + 0.5) * self.cell_size
        zs = self.origin[1] + (rows + 0.5) * self.cell_size
        k = int(np.argmin((xs - target[0]) ** 2 + (zs - target[1]) ** 2))
        return np.array([xs[k], zs[k]])

    def line_of_sight(self, a, b, ignore: tuple[int, ...] = ()) -> bool:
        """Whether the floor segment a→b crosses no obstacle footprint (except boxes in `ignore`)."""
        a, b = np.asarray(a, float), np.asarray(b, float)
        n = max(2, int(np.linalg.norm(b - a) / (self.cell_size / 2)) + 1)
        t = np.linspace(0.0, 1.0, n)
        px, pz = a[0] + t * (b[0] - a[0]), a[1] + t * (b[1] - a[1])
        return not any(
            np.any(footprint_distance(px, pz, self.scene, i) <= 0.0)
            for i in self.obstacle_ids
            if i not in ignore
        )


def path_length(path: np.ndarray) -> float:
    """Polyline length of (K, 2) points."""
    return float(np.sum(np.linalg.norm(np.diff(np.asarray(path, float), axis=0), axis=1)))


def resample_path(path: np.ndarray, step: float) -> np.ndarray:
    """Points every `step` metres of arclength along the polyline, always keeping both ends. (M, 2)."""
    if step <= 0:
        raise ValueError(f"resample_path: step must be > 0, got {step}")
    path = np.asarray(path, float)
    seg = np.linalg.norm(np.diff(path, axis=0), axis=1)
    cum = np.concatenate([[0.0], np.cumsum(seg)])
    total = cum[-1]
    if total <= 1e-9:
        return path[[0, -1]]
    n = max(1, math.ceil(total / step - 1e-9))
    s = np.linspace(0.0, total, n + 1)  # evenly spaced, each gap <= step
    x = np.interp(s, cum, path[:, 0])
    z = np.interp(s, cum, path[:, 1])
    return np.stack([x, z], -1)
