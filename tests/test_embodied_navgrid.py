"""A* optimality against BFS / Dijkstra, path validity, geodesic metric properties, unreachable goals."""

import itertools
import math
from collections import deque

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from navimaster_jax.envs.embodied.navgrid import (
    NavGrid,
    UnreachableError,
    astar,
    dijkstra,
    path_length,
    resample_path,
)
from navimaster_jax.envs.embodied.scene import Category, SceneConfig, generate_scene, scene_from_boxes


def _bfs(free, start, goal):
    dist = {start: 0}
    q = deque([start])
    while q:
        r, c = q.popleft()
        for dr, dc in ((1, 0), (-1, 0), (0, 1), (0, -1)):
            n = (r + dr, c + dc)
            if 0 <= n[0] < free.shape[0] and 0 <= n[1] < free.shape[1] and free[n] and n not in dist:
                dist[n] = dist[(r, c)] + 1
                q.append(n)
    return dist.get(goal, math.inf)


grids = st.tuples(st.integers(3, 12), st.integers(3, 12), st.floats(0.0, 0.45), st.integers(0, 2**31 - 1))


def _grid(spec):
    h, w, p, seed = spec
    rng = np.random.default_rng(seed)
    free = rng.random((h, w)) >= p
    cells = np.argwhere(free)
    if len(cells) < 2:
        free[0, 0] = free[-1, -1] = True
        cells = np.argwhere(free)
    a, b = (tuple(int(v) for v in cells[i]) for i in rng.choice(len(cells), 2, replace=True))
    return free, a, b


def _check_path(free, cells, diag):
    for (r0, c0), (r1, c1) in itertools.pairwise(cells):
        assert free[r1, c1]
        dr, dc = abs(r1 - r0), abs(c1 - c0)
        assert (dr, dc) in ((0, 1), (1, 0)) or (diag and (dr, dc) == (1, 1))


@settings(max_examples=60, deadline=None)
@given(grids)
def test_astar_4conn_matches_bfs(spec):
    free, a, b = _grid(spec)
    want = _bfs(free, a, b)
    if math.isinf(want):
        with pytest.raises(UnreachableError):
            astar(free, a, b, connectivity=4)
        return
    cells, cost = astar(free, a, b, connectivity=4)
    assert cost == want and len(cells) == want + 1 and cells[0] == a and cells[-1] == b
    _check_path(free, cells, diag=False)


@settings(max_examples=60, deadline=None)
@given(grids)
def test_astar_8conn_matches_dijkstra(spec):
    free, a, b = _grid(spec)
    want = dijkstra(free, a)[b]
    if math.isinf(want):
        with pytest.raises(UnreachableError):
            astar(free, a, b)
        return
    cells, cost = astar(free, a, b)
    assert cost == pytest.approx(want)
    _check_path(free, cells, diag=True)
    # The returned cells really cost what A* claims.
    steps = [math.hypot(r1 - r0, c1 - c0) for (r0, c0), (r1, c1) in itertools.pairwise(cells)]
    assert sum(steps) == pytest.approx(cost)


def test_no_corner_cutting():
    free = np.array([[True, False], [True, True]])
    cells, cost = astar(free, (0, 0), (1, 1))
    assert cells == [(0, 0), (1, 0), (1, 1)] and cost == 2.0  # the diagonal would clip the blocked cell
    with pytest.raises(ValueError, match="connectivity"):
        astar(free, (0, 0), (1, 1), connectivity=6)


@pytest.fixture(scope="module")
def grid():
    return NavGrid(generate_scene(3, SceneConfig()), cell_size=0.1, agent_radius=0.18)


def test_grid_respects_obstacles(grid):
    scene = grid.scene
    assert 0.2 < grid.free.mean() < 0.95
    for i in scene.object_ids():
        c = scene.center[i]
        assert not grid.is_navigable((c[0], c[2]))  # furniture centres are blocked
    # Every free cell centre is farther than the agent radius from every obstacle footprint.
    assert np.all(grid.obstacle_distance[grid.free] > grid.agent_radius)


points = st.lists(st.tuples(st.floats(0, 1), st.floats(0, 1)), min_size=3, max_size=3)


@settings(max_examples=15, deadline=None)
@given(points)
def test_geodesic_symmetric_and_triangle(grid, pts):
    free = np.argwhere(grid.free)
    p = [grid.to_point(tuple(free[int(u * (len(free) - 1))])) + (v - 0.5) * 0.09 for u, v in pts]
    d = lambda a, b: grid.geodesic_distance(a, b)  # noqa: E731
    ab, ba, bc, ac = d(p[0], p[1]), d(p[1], p[0]), d(p[1], p[2]), d(p[0], p[2])
    assert ab == pytest.approx(ba)
    if math.isfinite(ab) and math.isfinite(bc):
        assert ac <= ab + bc + 1e-9
    if math.isfinite(ab):
        assert ab >= np.linalg.norm(p[0] - p[1]) - 1e-9  # never shorter than the straight line
        path = grid.shortest_path(p[0], p[1])
        assert path_length(path) == pytest.approx(ab)
        assert all(grid.is_navigable(q) for q in resample_path(path, 0.05))


def test_unreachable_and_blocked():
    wall = {"lo": (2.0, 0, 0), "hi": (2.2, 2.6, 4), "category": Category.WALL}  # splits the room in two
    g = NavGrid(scene_from_boxes([wall], bounds=(0, 0, 4, 4)))
    a, b = (1.0, 2.0), (3.0, 2.0)
    assert g.geodesic_distance(a, b) == math.inf
    with pytest.raises(UnreachableError, match="no path"):
        g.shortest_path(a, b)
    with pytest.raises(UnreachableError, match="start point"):
        g.shortest_path((2.1, 2.0), b)  # inside the wall
    far = g.nearest_reachable(b, a)
    assert g.is_navigable(far) and far[0] < 2.0  # the nearest point on a's side of the wall
    with pytest.raises(ValueError, match="cell_size"):
        NavGrid(scene_from_boxes([wall], bounds=(0, 0, 4, 4)), cell_size=0.0)


def test_resample_path():
    path = np.array([[0.0, 0.0], [3.0, 0.0], [3.0, 1.2]])
    w = resample_path(path, 1.0)
    np.testing.assert_allclose(w[0], path[0])
    np.testing.assert_allclose(w[-1], path[-1])
    gaps = np.diff(np.linspace(0, 4.2, len(w)))
    assert len(w) == 6 and np.all(gaps <= 1.0 + 1e-9)
    with pytest.raises(ValueError, match="step"):
        resample_path(path, 0.0)
