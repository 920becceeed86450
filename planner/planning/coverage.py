"""The raster baseline: a boustrophedon (lawn-mower) sweep of the workspace, no map.

What a practitioner tries first, so every adaptive planner is judged against it too.

Sweep lines are rows of the workspace's resampling grid (``Workspace.grid_ij``), along
whichever grid axis is longer (fewer turns). Their spacing comes from the cone's
footprint: at depth ``d`` below the apex a cone covers a disc of radius
``r(d) = d · tan(half_angle)``, so lines ``2 · r(d) · overlap`` apart see every point
deeper than ``d`` (``overlap`` < 1 adds margin for surface curvature). Defaults:
``d = 0.6 · depth_mm`` (30 mm for the 50 mm probe: tumors lie 3–47 mm deep) and
``overlap = 0.9`` → 31 mm. A second pass sweeps the lines midway between the first
pass's (spacing halved: everything deeper than ``d / 2`` seen); further passes sweep
the midlines of the gaps left (edge rows included) until every grid row has been swept,
and only then does the planner stop (``stuck``).

The sweep starts at the line end nearest the start vertex (by surface distance) and
connects consecutive waypoints by shortest surface paths over the graph, so it works
on irregular workspaces (missing grid cells, holes, several components — waypoints
the probe cannot reach are skipped). Lines are executed in chunks of at most the
replanning length so the episode still updates the map (for AUPRC and the map stop
rule) as often as for the other methods; the map never steers the sweep.
"""

from __future__ import annotations

import itertools
import math

import numpy as np
from numpy.typing import NDArray
from scipy.sparse import csgraph

from anatomap.planner.config import EpisodeConfig
from anatomap.planner.planning.base import GoalPlanner, PlanContext
from anatomap.planner.search import Graph, astar
from anatomap.planner.sensing.world import SensingGeometry

__all__ = ["Boustrophedon", "sweep_lines", "sweep_route", "sweep_spacing_mm"]


def sweep_spacing_mm(
    depth_mm: float, half_angle_deg: float, *, depth_fraction: float, overlap: float
) -> float:
    """Line spacing ``2 · overlap · (depth_fraction · depth_mm) · tan(half_angle)`` (mm)."""
    return 2.0 * overlap * depth_fraction * depth_mm * math.tan(math.radians(half_angle_deg))


def _grid_pitch_mm(
    grid_ij: NDArray[np.int64], edges: NDArray[np.int64], lengths: NDArray[np.float64], axis: int
) -> float:
    """Median length of the edges that step one cell along ``axis`` only (mm)."""
    d = np.abs(grid_ij[edges[:, 0]] - grid_ij[edges[:, 1]])
    sel = (d[:, axis] == 1) & (d[:, 1 - axis] == 0)
    return float(np.median(lengths[sel])) if sel.any() else float(np.median(lengths))


def sweep_lines(grid_ij: NDArray[np.int64], step_cells: int) -> tuple[int, list[list[int]]]:
    """Grid rows of the passes.

    Parameters
    ----------
    grid_ij : (N, 2) int — grid cell of each vertex.
    step_cells : int ≥ 1 — first-pass line spacing in cells.

    Returns
    -------
    axis : int — the grid axis held constant along a line (0: rows i, 1: columns j).
    passes : lists of line coordinates: the first pass, its midlines, then
        refinement passes until every row of the grid is a line.
    """
    ext = grid_ij.max(axis=0) - grid_ij.min(axis=0)
    axis = 0 if ext[1] >= ext[0] else 1
    lo, hi = int(grid_ij[:, axis].min()), int(grid_ij[:, axis].max())
    n = max(1, math.ceil((hi - lo + 1) / max(1, step_cells)))
    width = (hi - lo + 1) / n
    first = sorted({round(lo + (k + 0.5) * width - 0.5) for k in range(n)})
    mids = [round((a + b) / 2) for a, b in itertools.pairwise(first)]
    second = [m for m in mids if m not in first]
    passes = [first, second]
    # Refinement passes (only reached when the first two did not find enough): the
    # midlines of every gap left, the workspace's edge rows included, until every
    # row has been swept.
    done = set(first) | set(second)
    while True:
        edges = sorted(done | {lo, hi})
        new = sorted({(a + b) // 2 for a, b in itertools.pairwise(edges) if b - a >= 2} - done)
        new += [e for e in (lo, hi) if e not in done and e not in new]
        if not new:
            break
        passes.append(sorted(new))
        done |= set(new)
    return axis, passes


def sweep_route(world: SensingGeometry, start: int, *, spacing_mm: float) -> list[int]:
    """The full boustrophedon route from ``start`` (vertex ids, consecutive ones adjacent).

    Parameters
    ----------
    world : SensingGeometry — the workspace graph, positions and grid.
    start : int — the probe's vertex.
    spacing_mm : float — first-pass line spacing (see :func:`sweep_spacing_mm`).
    """
    ws = world.workspace
    gij = np.asarray(ws.grid_ij, dtype=np.int64)
    graph: Graph = world.graph
    dist0 = csgraph.dijkstra(graph.matrix(world.edge_lengths_mm), directed=True, indices=start)
    ok = np.isfinite(dist0)
    probe_axis = 0 if (gij.max(0) - gij.min(0))[1] >= (gij.max(0) - gij.min(0))[0] else 1
    pitch = _grid_pitch_mm(gij, world.edges, world.edge_lengths_mm, probe_axis)
    axis, passes = sweep_lines(gij, max(1, round(spacing_mm / pitch)))
    along = 1 - axis

    def line_vertices(c: int) -> NDArray[np.int64]:
        v = np.flatnonzero((gij[:, axis] == c) & ok)
        return v[np.argsort(gij[v, along], kind="stable")]

    # Orientation of the first pass: start at the line end nearest the probe.
    waypoints: list[int] = []
    reverse_lines = False
    flip = False
    first = [line_vertices(c) for c in passes[0]]
    first = [f for f in first if len(f)]
    if first:
        ends = [
            (dist0[first[0][0]], False, False),
            (dist0[first[0][-1]], False, True),
            (dist0[first[-1][0]], True, False),
            (dist0[first[-1][-1]], True, True),
        ]
        _, reverse_lines, flip = min(ends, key=lambda e: e[0])
    for k, lines in enumerate(passes):
        vs = [line_vertices(c) for c in lines]
        vs = [v for v in vs if len(v)]
        # Pass 2 runs back over the surface in the opposite line order.
        if reverse_lines != (k % 2 == 1):
            vs = vs[::-1]
        for v in vs:
            if flip:
                v = v[::-1]
            waypoints += v.tolist()
            flip = not flip
    route = [int(start)]
    lengths = world.edge_lengths_mm
    for w in waypoints:
        if w == route[-1]:
            continue
        if any(nb == w for nb, _ in graph.neighbors(route[-1])):
            route.append(w)
            continue
        h = np.linalg.norm(world.positions_mm - world.positions_mm[w], axis=1)
        route += astar(graph, route[-1], w, lengths, h)[1:]
    return route


class Boustrophedon(GoalPlanner):
    """Lawn-mower sweep (see the module docstring); the map never steers it.

    ``methods.boustrophedon``: ``depth_fraction`` = 0.6 and ``overlap`` = 0.9 set the
    first pass's line spacing (:func:`sweep_spacing_mm`); ``replan_mm`` (null:
    ``planner.replan_mm``) is the chunk length. State: the route, built at the first
    call; each call returns the next chunk of at most the replanning length.
    """

    name = "boustrophedon"

    def __init__(self, config: EpisodeConfig) -> None:
        super().__init__(config)
        self.settings = config.methods.boustrophedon
        self._chunk_mm: float = self.settings.replan_mm or config.planner.replan_mm
        self.replan_mm = self._chunk_mm
        self._route: list[int] | None = None
        self._pos = 0
        self._cum: NDArray[np.float64] = np.zeros(0)

    def next_path(self, ctx: PlanContext, current: int) -> tuple[list[int], int]:
        world = ctx.geometry
        if self._route is None:
            cone = ctx.config.sensor
            spacing = sweep_spacing_mm(
                cone.depth_mm,
                cone.half_angle_deg,
                depth_fraction=self.settings.depth_fraction,
                overlap=self.settings.overlap,
            )
            self._route = sweep_route(world, current, spacing_mm=spacing)
            pos = world.positions_mm[self._route]
            steps = np.linalg.norm(np.diff(pos, axis=0), axis=1)
            self._cum = np.concatenate([[0.0], np.cumsum(steps)])
            self._pos = 0
        route = self._route
        if route[self._pos] != current:  # not where the last chunk ended: find it
            later = [k for k in range(self._pos, len(route)) if route[k] == current]
            self._pos = later[0] if later else self._pos
        if self._pos >= len(route) - 1 or route[self._pos] != current:
            return [current], current
        budget = self._chunk_mm
        reach = self._cum[self._pos] + budget - 1e-9
        end = int(np.searchsorted(self._cum, reach, side="left"))
        end = min(max(end, self._pos + 1), len(route) - 1)
        chunk = route[self._pos : end + 1]
        self._pos = end
        return chunk, chunk[-1]
