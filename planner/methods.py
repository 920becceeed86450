"""Sensing-path planners: the paper's method, its baselines and the oracle.

Every planner answers one question: from the current vertex, given the vertex values
``g`` of the current map, which vertices does the probe visit next? The episode loop
(:mod:`planner.episode`) owns the sensor, the map, replanning and the stop; the planners
differ only in the path, as in the paper's comparison.

Shared decisions (where the paper is silent):

- **Goal**: ``argmax g`` over the vertices reachable from the current one, excluding the
  current vertex. Exact ties (common early on, when every unsensed cone has the same
  max EI) go to the vertex nearest the probe, so the choice never depends on vertex
  numbering.
- **EI line integral** along an edge: the trapezoid rule over its end vertices' values,
  ``∫_E EI ≈ |E| (g_i + g_j) / 2``; ``U_EI = 1 / max(∫, ei_floor)``.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np
from numpy.typing import NDArray
from scipy.sparse import csgraph

from planner.config import METHODS, EpisodeConfig
from planner.errors import ConfigError
from planner.search import astar, dijkstra, straight_line
from planner.world import World

__all__ = [
    "PlanContext",
    "Planner",
    "choose_goal",
    "edge_ei_integral",
    "gain_per_distance",
    "make_planner",
    "unwind",
]


@dataclass
class PlanContext:
    """What a planner sees at one iteration (no ground truth, except for the oracle)."""

    world: World
    config: EpisodeConfig
    g: NDArray[np.float64]
    detected: NDArray[np.bool_]
    visited: NDArray[np.bool_] = field(default_factory=lambda: np.zeros(0, dtype=bool))
    #: (Q,) map occupancy mean at the query lattice (None when the caller has no map).
    occupancy: NDArray[np.float64] | None = None
    #: (Q,) bool: lattice points already inside a sensed cone.
    observed: NDArray[np.bool_] | None = None
    #: (Q,) expected improvement at the query lattice.
    ei: NDArray[np.float64] | None = None
    #: (Q,) bool: unobserved points that could hide an untouched tumor of radius
    #: ``config.stop.min_tumor_radius_mm`` (:func:`planner.informed.hideable_points`),
    #: as the episode measured it this iteration (None: the planner computes it).
    hideable: NDArray[np.bool_] | None = None


def choose_goal(world: World, g: NDArray[np.float64], current: int) -> int:
    """The vertex with the largest value, ties to the nearest (see module docstring)."""
    comp = world.graph.component
    cand = np.flatnonzero(comp == comp[current])
    cand = cand[cand != current]
    if len(cand) == 0:
        return current
    vals = g[cand]
    best = vals.max()
    tied = cand[vals >= best - 1e-12 * max(1.0, abs(best))]
    if len(tied) == 1:
        return int(tied[0])
    d = np.linalg.norm(world.positions_mm[tied] - world.positions_mm[current], axis=1)
    return int(tied[np.argmin(d)])


def edge_ei_integral(world: World, g: NDArray[np.float64]) -> NDArray[np.float64]:
    """``∫_E EI`` per edge by the trapezoid rule over the end vertices' values (EI·mm)."""
    e = world.edges
    return world.edge_lengths_mm * 0.5 * (g[e[:, 0]] + g[e[:, 1]])


class Planner:
    """Base planner: goal by :func:`choose_goal`, path by :meth:`search`."""

    name = "base"
    replan = True
    #: Replanning threshold (mm) of this planner; None = ``config.planner.replan_mm``.
    replan_mm: float | None = None

    def next_path(self, ctx: PlanContext, current: int) -> tuple[list[int], int]:
        goal = choose_goal(ctx.world, ctx.g, current)
        if goal == current:
            return [current], goal
        return self.search(ctx, current, goal), goal

    def search(self, ctx: PlanContext, start: int, goal: int) -> list[int]:
        raise NotImplementedError


def _ei_cost(ctx: PlanContext) -> NDArray[np.float64]:
    p = ctx.config.planner
    return p.lam / np.maximum(edge_ei_integral(ctx.world, ctx.g), p.ei_floor)


def _euclidean_heuristic(world: World, goal: int) -> NDArray[np.float64]:
    return np.linalg.norm(world.positions_mm - world.positions_mm[goal], axis=1)


class Ours(Planner):
    """The paper's method: A*, ``U = dist + λ U_EI``, Euclidean heuristic, replanning."""

    name = "ours"

    def search(self, ctx: PlanContext, start: int, goal: int) -> list[int]:
        w = ctx.world.edge_lengths_mm + _ei_cost(ctx)
        return astar(ctx.world.graph, start, goal, w, _euclidean_heuristic(ctx.world, goal))


class OursNoReplan(Ours):
    """The method executing each planned path all the way to its goal."""

    name = "ours-noreplan"
    replan = False


class AStarDistance(Planner):
    """AD: A* with ``U = dist`` only (the shortest surface path to the goal)."""

    name = "astar-distance"

    def search(self, ctx: PlanContext, start: int, goal: int) -> list[int]:
        w = ctx.world.edge_lengths_mm
        return astar(ctx.world.graph, start, goal, w, _euclidean_heuristic(ctx.world, goal))


class DijkstraEI(Planner):
    """DE: Dijkstra with ``U = λ U_EI`` only (no distance term)."""

    name = "dijkstra-ei"

    def search(self, ctx: PlanContext, start: int, goal: int) -> list[int]:
        return dijkstra(ctx.world.graph, start, goal, _ei_cost(ctx))


class StraightLine(Planner):
    """SL: the straight 3-D segment to the goal, projected onto the workspace vertices."""

    name = "straight-line"

    def search(self, ctx: PlanContext, start: int, goal: int) -> list[int]:
        return straight_line(
            ctx.world.positions_mm, start, goal, tree=ctx.world.vertex_tree, step_mm=1.0
        )


class Oracle(Planner):
    """Knows the tumors: greedy cover of the undetected tumor points by vertex cones.

    Each step picks the vertex maximising ``newly covered points / (path length + c)``
    (``c`` = 10 mm, so near-zero distances do not dominate), walks the shortest surface
    path to it (sensing on the way) and repeats. Not a proven lower bound: a strong,
    ground-truth-informed reference the map-based planners are judged against.
    """

    name = "oracle"
    offset_mm = 10.0

    def next_path(self, ctx: PlanContext, current: int) -> tuple[list[int], int]:
        world = ctx.world
        undetected = world.tumor_reachable & ~ctx.detected
        if not undetected.any():
            return [current], current
        gain = np.asarray(world.tumor_incidence[:, undetected].sum(axis=1)).ravel()
        score, pred = gain_per_distance(world, gain, current, self.offset_mm)
        goal = int(np.argmax(score))
        if score[goal] <= 0:
            return [current], current
        return unwind(pred, current, goal), goal


def gain_per_distance(
    world: World, gain: NDArray[np.floating], current: int, offset_mm: float
) -> tuple[NDArray[np.float64], NDArray[np.int32]]:
    """``gain / (shortest surface distance + offset_mm)`` per vertex, and predecessors.

    Vertices that are unreachable, have no gain, or are the current one score -1.
    """
    dist, pred = csgraph.dijkstra(
        world.graph.matrix(world.edge_lengths_mm),
        directed=True,
        indices=current,
        return_predecessors=True,
    )
    score = np.asarray(gain, dtype=np.float64) / (dist + offset_mm)
    score[~np.isfinite(dist) | (np.asarray(gain) <= 0)] = -1.0
    score[current] = -1.0
    return score, pred


def unwind(pred: NDArray[np.int32], source: int, target: int) -> list[int]:
    """The path ``source → target`` from a shortest-path predecessor array."""
    path = [int(target)]
    while path[-1] != source:
        path.append(int(pred[path[-1]]))
    path.reverse()
    return path


_PLANNERS: dict[str, type[Planner]] = {
    p.name: p for p in (Ours, OursNoReplan, StraightLine, AStarDistance, DijkstraEI, Oracle)
}


def _planners() -> dict[str, type[Planner]]:
    """The registry, with the planners beyond the paper (imported late: they import
    this module) after the paper's methods."""
    if len(_PLANNERS) < len(METHODS):
        from planner.coverage import Boustrophedon
        from planner.informed import GainHideable, GainLookahead, GainRate

        for p in (Boustrophedon, GainRate, GainLookahead, GainHideable):
            _PLANNERS.setdefault(p.name, p)
        assert tuple(_PLANNERS) == METHODS
    return _PLANNERS


def make_planner(name: str) -> Planner:
    """Planner by name (see :data:`planner.config.METHODS`)."""
    try:
        return _planners()[name]()
    except KeyError:
        raise ConfigError(f"unknown method {name!r}; choose from {', '.join(METHODS)}") from None
