"""The paper's method and its baselines: same goal, map and stop; only the path differs.

- ``ours``: A* with ``U = dist + λ U_EI`` and the Euclidean heuristic, replanning;
- ``ours-noreplan``: the same, executing each planned path to its goal;
- ``straight-line`` (SL), ``astar-distance`` (AD), ``dijkstra-ei`` (DE).
"""

from __future__ import annotations

from anatomap.planner.planning.base import GoalPlanner, PlanContext, _ei_cost, _euclidean_heuristic
from anatomap.planner.search import astar, dijkstra, straight_line

__all__ = ["AStarDistance", "DijkstraEI", "Ours", "OursNoReplan", "StraightLine"]


class Ours(GoalPlanner):
    """The paper's method: A*, ``U = dist + λ U_EI``, Euclidean heuristic, replanning."""

    name = "ours"

    def search(self, ctx: PlanContext, start: int, goal: int) -> list[int]:
        w = ctx.geometry.edge_lengths_mm + _ei_cost(ctx)
        return astar(ctx.geometry.graph, start, goal, w, _euclidean_heuristic(ctx.geometry, goal))


class OursNoReplan(Ours):
    """The method executing each planned path all the way to its goal."""

    name = "ours-noreplan"
    replan = False


class AStarDistance(GoalPlanner):
    """AD: A* with ``U = dist`` only (the shortest surface path to the goal)."""

    name = "astar-distance"

    def search(self, ctx: PlanContext, start: int, goal: int) -> list[int]:
        w = ctx.geometry.edge_lengths_mm
        return astar(ctx.geometry.graph, start, goal, w, _euclidean_heuristic(ctx.geometry, goal))


class DijkstraEI(GoalPlanner):
    """DE: Dijkstra with ``U = λ U_EI`` only (no distance term)."""

    name = "dijkstra-ei"

    def search(self, ctx: PlanContext, start: int, goal: int) -> list[int]:
        return dijkstra(ctx.geometry.graph, start, goal, _ei_cost(ctx))


class StraightLine(GoalPlanner):
    """SL: the straight 3-D segment to the goal projected onto the surface (the
    nearest vertex of every sample, consecutive ones joined along the workspace graph,
    as the paper projects it): a path every step of which is a workspace edge."""

    name = "straight-line"

    def search(self, ctx: PlanContext, start: int, goal: int) -> list[int]:
        geo = ctx.geometry
        return straight_line(
            geo.positions_mm,
            start,
            goal,
            tree=geo.vertex_tree,
            step_mm=1.0,
            graph=geo.graph,
            lengths_mm=geo.edge_lengths_mm,
        )
