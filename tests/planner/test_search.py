import numpy as np
import pytest
from scipy.sparse import csgraph

from anatomap.planner.errors import ConfigError
from anatomap.planner.scenario import grid_edges
from anatomap.planner.search import Graph, NoPath, astar, dijkstra, path_cost, straight_line


def _grid(n=12, seed=0):
    rng = np.random.default_rng(seed)
    ii, jj = np.meshgrid(np.arange(n), np.arange(n), indexing="ij")
    ij = np.stack([ii.ravel(), jj.ravel()], 1)
    pos = np.column_stack([ij[:, 0] * 2.5, rng.normal(0, 0.5, len(ij)), ij[:, 1] * 2.5])
    edges, lengths = grid_edges(ij, pos)
    return pos, edges, lengths, Graph(len(pos), edges)


@pytest.mark.parametrize("seed", range(5))
def test_astar_cost_equals_dijkstra_cost(seed):
    pos, _edges, lengths, g = _grid(seed=seed)
    rng = np.random.default_rng(seed)
    w = lengths + rng.exponential(20.0, len(lengths))  # U = dist + λ U_EI >= dist
    src, dst = rng.choice(g.n, 2, replace=False)
    h = np.linalg.norm(pos - pos[dst], axis=1)
    pa = astar(g, int(src), int(dst), w, h)
    pd = dijkstra(g, int(src), int(dst), w)
    assert pa[0] == src and pa[-1] == dst
    assert path_cost(g, pa, w) == pytest.approx(path_cost(g, pd, w), rel=1e-12)


def test_euclidean_heuristic_is_admissible():
    pos, _edges, lengths, g = _grid(seed=3)
    w = lengths * 1.7 + 0.5
    goal = 17
    true_cost = csgraph.dijkstra(g.matrix(w), directed=False, indices=goal)
    h = np.linalg.norm(pos - pos[goal], axis=1)
    assert np.all(h <= true_cost + 1e-9)


def test_astar_without_heuristic_is_dijkstra():
    _pos, _edges, lengths, g = _grid(seed=1)
    assert path_cost(g, astar(g, 0, 143, lengths), lengths) == pytest.approx(
        path_cost(g, dijkstra(g, 0, 143, lengths), lengths)
    )


def test_unreachable_goal_raises_nopath():
    pos = np.array([[0.0, 0, 0], [1, 0, 0], [5, 0, 0], [6, 0, 0]])
    g = Graph(4, np.array([[0, 1], [2, 3]]))
    with pytest.raises(NoPath):
        astar(g, 0, 3, np.ones(2))
    with pytest.raises(NoPath):
        dijkstra(g, 0, 3, np.ones(2))
    assert len(pos) == 4


def test_invalid_vertex_raises_config_error():
    _, _, lengths, g = _grid()
    with pytest.raises(ConfigError, match="not a workspace vertex"):
        astar(g, 0, 10_000, lengths)


def test_straight_line_projects_between_endpoints():
    pos, _, _, _ = _grid()
    path = straight_line(pos, 0, 143)
    assert path[0] == 0 and path[-1] == 143
    assert len(set(path)) == len(path)
    # A diagonal line on a grid passes through the diagonal vertices.
    assert set(path) >= {13 * k for k in range(12)}
