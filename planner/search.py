"""Graph search over the sensor workspace: A*, Dijkstra and the straight-line projection.

In the style of networkx's ``astar``: endpoints checked first, heap entries carry a
counter so vertices are never compared, the path is rebuilt from parent links.
Edge weights are given per undirected edge, aligned with ``Workspace.edges``.
"""

from __future__ import annotations

import heapq
from collections.abc import Callable
from itertools import count, pairwise

import numpy as np
from numpy.typing import NDArray
from scipy import sparse
from scipy.sparse import csgraph
from scipy.spatial import cKDTree

from anatomap.planner.errors import ConfigError
from anatomap.planner.kernels import astar_csr

__all__ = ["Graph", "NoPath", "astar", "dijkstra", "path_cost", "straight_line"]


class NoPath(Exception):
    """The goal cannot be reached from the start."""


class Graph:
    """CSR adjacency of the workspace graph, built once per scenario.

    Parameters
    ----------
    n : int — number of vertices.
    edges : (E, 2) int — undirected edges.
    """

    def __init__(self, n: int, edges: NDArray[np.integer]) -> None:
        self.n = n
        e = np.asarray(edges, dtype=np.int64)
        src = np.concatenate([e[:, 0], e[:, 1]])
        dst = np.concatenate([e[:, 1], e[:, 0]])
        eid = np.concatenate([np.arange(len(e)), np.arange(len(e))])
        order = np.lexsort((dst, src))
        self.indptr = np.searchsorted(src[order], np.arange(n + 1)).astype(np.int64)
        self.indices = dst[order]
        self.edge_of = eid[order]  # CSR slot -> undirected edge id
        self.n_edges = len(e)
        # Python lists for the inner loop of A* (faster than numpy scalar indexing).
        self._nbrs = [
            list(zip(self.indices[a:b].tolist(), self.edge_of[a:b].tolist(), strict=True))
            for a, b in zip(self.indptr[:-1], self.indptr[1:], strict=True)
        ]
        self.component = csgraph.connected_components(self.matrix(np.ones(len(e))), directed=False)[
            1
        ]

    def neighbors(self, v: int) -> list[tuple[int, int]]:
        """(neighbour, edge id) pairs of vertex ``v``."""
        return self._nbrs[v]

    def matrix(self, weights: NDArray[np.floating]) -> sparse.csr_matrix:
        """Symmetric CSR matrix with ``weights`` (E,) on the edges."""
        w = np.asarray(weights, dtype=np.float64)[self.edge_of]
        return sparse.csr_matrix((w, self.indices, self.indptr), shape=(self.n, self.n))

    def check_vertex(self, name: str, v: int) -> None:
        if not 0 <= int(v) < self.n:
            raise ConfigError(f"{name} {v} is not a workspace vertex (0..{self.n - 1})")


def astar(
    graph: Graph,
    source: int,
    target: int,
    weights: NDArray[np.floating],
    heuristic: Callable[[int], float] | NDArray[np.floating] | None = None,
) -> list[int]:
    """Least-cost path from ``source`` to ``target`` (inclusive) by A*.

    Parameters
    ----------
    weights : (E,) float, non-negative, per undirected edge.
    heuristic : per-vertex estimate of the remaining cost to ``target``; an array (N,)
        or a callable. Must be admissible for the path to be optimal. None means 0
        (Dijkstra).
    """
    graph.check_vertex("source", source)
    graph.check_vertex("target", target)
    if graph.component[source] != graph.component[target]:
        raise NoPath(f"vertex {target} is not reachable from {source}")
    if heuristic is None or not callable(heuristic):
        # The compiled search (same algorithm and tie-breaking as the loop below).
        hv = np.zeros(graph.n) if heuristic is None else np.asarray(heuristic, np.float64)
        found = astar_csr(graph.indptr, graph.indices, graph.edge_of, weights, hv, source, target)
        if len(found) == 0:
            raise NoPath(f"vertex {target} is not reachable from {source}")
        return [int(v) for v in found]
    return _astar_python(graph, source, target, weights, heuristic)


def _astar_python(
    graph: Graph,
    source: int,
    target: int,
    weights: NDArray[np.floating],
    heuristic: Callable[[int], float] | NDArray[np.floating] | None = None,
) -> list[int]:
    """:func:`astar` in pure Python (callable heuristics; the reference of the compiled
    search)."""
    w = np.asarray(weights, dtype=np.float64).tolist()
    if heuristic is None:
        h: Callable[[int], float] = lambda _v: 0.0  # noqa: E731
    elif callable(heuristic):
        h = heuristic
    else:
        hv = np.asarray(heuristic, dtype=np.float64).tolist()
        h = hv.__getitem__
    push, pop = heapq.heappush, heapq.heappop
    c = count()
    queue: list[tuple[float, int, int, float, int]] = [(h(source), next(c), source, 0.0, -1)]
    enqueued: dict[int, float] = {source: 0.0}
    explored: dict[int, int] = {}
    nbrs = graph._nbrs
    while queue:
        _, _, u, dist, parent = pop(queue)
        if u == target:
            path = [u]
            node = parent
            while node != -1:
                path.append(node)
                node = explored[node]
            path.reverse()
            return path
        if u in explored:
            if explored[u] == -1:  # the source is never re-expanded
                continue
            if enqueued[u] < dist:
                continue
        explored[u] = parent
        for v, e in nbrs[u]:
            ncost = dist + w[e]
            old = enqueued.get(v)
            if old is not None and old <= ncost:
                continue
            enqueued[v] = ncost
            push(queue, (ncost + h(v), next(c), v, ncost, u))
    raise NoPath(f"vertex {target} is not reachable from {source}")


def dijkstra(graph: Graph, source: int, target: int, weights: NDArray[np.floating]) -> list[int]:
    """Least-cost path by Dijkstra (scipy.sparse.csgraph), ``source`` to ``target``."""
    graph.check_vertex("source", source)
    graph.check_vertex("target", target)
    _, pred = csgraph.dijkstra(
        graph.matrix(weights), directed=True, indices=source, return_predecessors=True
    )
    if source != target and pred[target] < 0:
        raise NoPath(f"vertex {target} is not reachable from {source}")
    path = [int(target)]
    while path[-1] != source:
        path.append(int(pred[path[-1]]))
    path.reverse()
    return path


def path_cost(graph: Graph, path: list[int], weights: NDArray[np.floating]) -> float:
    """Sum of edge weights along ``path`` (consecutive vertices must be adjacent)."""
    total = 0.0
    for u, v in pairwise(path):
        for nb, e in graph.neighbors(u):
            if nb == v:
                total += float(weights[e])
                break
        else:
            raise ValueError(f"{u} and {v} are not adjacent")
    return total


def straight_line(
    positions_mm: NDArray[np.floating],
    source: int,
    target: int,
    *,
    tree: cKDTree | None = None,
    step_mm: float = 1.0,
    graph: Graph | None = None,
    lengths_mm: NDArray[np.floating] | None = None,
) -> list[int]:
    """The straight 3-D segment source→target projected onto the workspace.

    The segment is sampled every ``step_mm`` and each sample replaced by its nearest
    workspace vertex (consecutive repeats dropped). With ``graph`` (and its edge
    ``lengths_mm``) the projection is a path *on the surface*, as in the paper: two
    consecutive projected vertices that are not neighbours are joined by the shortest
    surface path between them, and a sample projected onto another component of the
    workspace (across a hole or a dropped cliff) is skipped, so the probe never cuts
    across what the other methods must walk around. Without ``graph`` consecutive
    vertices need not be neighbours (the chord itself).
    """
    pos = np.asarray(positions_mm, dtype=np.float64)
    if tree is None:
        tree = cKDTree(pos)
    a, b = pos[source], pos[target]
    n = max(2, int(np.ceil(np.linalg.norm(b - a) / step_mm)) + 1)
    samples = a + np.linspace(0.0, 1.0, n)[:, None] * (b - a)
    _, idx = tree.query(samples)
    projected = [int(source)]
    for v in [*idx.tolist(), int(target)]:
        if v != projected[-1]:
            projected.append(int(v))
    if graph is None:
        return projected
    if lengths_mm is None:
        raise ValueError("straight_line on the surface needs the edge lengths (lengths_mm)")
    comp = graph.component
    path = [int(source)]
    for v in projected[1:]:
        u = path[-1]
        if v == u or comp[v] != comp[u]:
            continue
        if any(nb == v for nb, _ in graph.neighbors(u)):
            path.append(v)
            continue
        h = np.linalg.norm(pos - pos[v], axis=1)
        path += astar(graph, u, v, lengths_mm, h)[1:]
    return path
