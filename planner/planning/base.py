"""What every planner shares: the context it sees, the goal rule and the edge integral.

Every planner answers one question: from the current vertex, given the vertex values
``g`` of the current map, which vertices does the probe visit next? The episode loop
(:mod:`anatomap.planner.episode`) owns the sensor, the map, replanning and the stop; the
planners differ only in the path, as in the paper's comparison.

Shared decisions (where the paper is silent):

- **Goal**: ``argmax g`` over the vertices reachable from the current one, excluding the
  current vertex. Exact ties (common early on, when every unsensed cone has the same
  max EI) go to the vertex nearest the probe, so the choice never depends on vertex
  numbering.
- **EI line integral** along an edge: the trapezoid rule over its end vertices' values,
  ``∫_E EI ≈ |E| (g_i + g_j) / 2``; ``U_EI = 1 / max(∫, ei_floor)``.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass
from typing import Protocol, runtime_checkable

import numpy as np
from numpy.typing import NDArray
from scipy import sparse
from scipy.sparse import csgraph

from anatomap.planner.config import EpisodeConfig, MapConfig
from anatomap.planner.sensing.world import SensingGeometry

__all__ = [
    "GoalPlanner",
    "GroundTruth",
    "MapPriorPlanner",
    "PlanContext",
    "Planner",
    "PlannerFactory",
    "TruthPlanner",
    "choose_goal",
    "edge_ei_integral",
    "gain_per_distance",
    "map_config_for",
    "unwind",
]


@dataclass(frozen=True)
class PlanContext:
    """What a planner sees at one iteration: the map and the probe's record, no truth.

    ``geometry`` holds the workspace, the sensor and the query lattice but no label,
    tumor point or truth volume (see :class:`~anatomap.planner.sensing.world.SensingGeometry`);
    the arrays are the episode's current state (read them, do not write them).
    """

    geometry: SensingGeometry
    config: EpisodeConfig
    #: (N,) vertex values ``g(V) = max EI in V's cone``.
    g: NDArray[np.float64]
    #: (Q,) map occupancy mean at the query lattice.
    occupancy: NDArray[np.float64]
    #: (Q,) bool: lattice points already inside a sensed cone.
    observed: NDArray[np.bool_]
    #: (Q,) expected improvement at the query lattice.
    ei: NDArray[np.float64]
    #: (Q,) bool: unobserved points that could hide an untouched tumor of radius
    #: ``config.stop.min_tumor_radius_mm`` (:func:`anatomap.planner.stopping.hideable_points`),
    #: as the episode measured it this iteration (None: the planner computes it).
    hideable: NDArray[np.bool_] | None = None
    #: (Q,) bool: lattice points whose readings so far say tumor (mean soft label of
    #: their looks > ½): the sensor's own record, at the lattice's resolution, of tissue
    #: the map's smooth occupancy may not resolve (a lesion of a few lattice points).
    #: None: not tracked by the caller.
    positive: NDArray[np.bool_] | None = None
    #: (Q,) value of each lattice point to the CT lesions not yet found: the probability
    #: that one covers it, each lesion weighted as one of
    #: ``prior.lesion_reference_diameter_mm`` (:class:`~anatomap.planner.mapping.
    #: ct_lesions.LesionRegister`, with ``prior.lesion_register``); None without one.
    ct_lesion_value: NDArray[np.float64] | None = None
    #: (Q,) the map's occupancy before any data (its prior at the lattice); None: ½
    #: everywhere (a zero-mean weight prior, the paper's). A planner that recalibrates
    #: the map to a base rate swaps these prior odds out (:func:`~anatomap.planner.
    #: mapping.information.calibrate`).
    map_prior: NDArray[np.float64] | None = None


@dataclass(frozen=True)
class GroundTruth:
    """The oracle's own channel to the truth (no other planner gets one).

    A planner that sets ``uses_truth = True`` is handed this once per episode through
    ``bind_truth``; ``detected`` is a live read-only view of the episode's mask.
    """

    #: (N, T) csr bool: tumor points inside each vertex's cone.
    tumor_incidence: sparse.csr_matrix
    #: (T,) bool: tumor points some workspace cone can reach.
    tumor_reachable: NDArray[np.bool_]
    #: (T,) bool: tumor points detected so far (updated as the episode senses).
    detected: NDArray[np.bool_]


@runtime_checkable
class Planner(Protocol):
    """A sensing-path planner, built per episode by a :data:`PlannerFactory`.

    The episode loop asks :meth:`next_path` for a path from the probe's vertex, executes
    it for ``replan_mm`` of path length (``None``: the whole path), updates the map and
    asks again. A planner may keep state between calls (one instance per episode).

    Attributes
    ----------
    name : str — the method name it is registered under.
    replan_mm : float | None — path length executed before replanning (mm).
    """

    name: str
    replan_mm: float | None

    def next_path(self, ctx: PlanContext, current: int) -> tuple[list[int], int]:
        """The vertices to visit from ``current`` (starting with it) and the goal.

        A path of one vertex means the planner has nowhere to go (the episode ends
        ``stuck``).
        """
        ...


@runtime_checkable
class TruthPlanner(Planner, Protocol):
    """A planner that reads the ground truth (the oracle): the episode offers it a
    :class:`GroundTruth` through :meth:`bind_truth` when ``uses_truth`` is True."""

    uses_truth: bool

    def bind_truth(self, truth: GroundTruth) -> None: ...


@runtime_checkable
class MapPriorPlanner(Planner, Protocol):
    """A planner that brings its own map prior: the episode builds its map from
    :meth:`map_config` of the run's ``map`` settings (the lattice and kernel stay the
    run's, so the world's cached features serve it)."""

    def map_config(self, base: MapConfig) -> MapConfig: ...


def map_config_for(planner: Planner, base: MapConfig) -> MapConfig:
    """The map settings an episode of ``planner`` uses: its own (a
    :class:`MapPriorPlanner`), else the run's."""
    if isinstance(planner, MapPriorPlanner):
        return planner.map_config(base)
    return base


#: Builds a planner for one episode from its configuration. Entry points of the
#: ``anatomap.planners`` group name one (a class whose ``__init__`` takes the config
#: qualifies).
PlannerFactory = Callable[[EpisodeConfig], Planner]


def choose_goal(world: SensingGeometry, g: NDArray[np.float64], current: int) -> int:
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


def edge_ei_integral(world: SensingGeometry, g: NDArray[np.float64]) -> NDArray[np.float64]:
    """``∫_E EI`` per edge by the trapezoid rule over the end vertices' values (EI·mm)."""
    e = world.edges
    return world.edge_lengths_mm * 0.5 * (g[e[:, 0]] + g[e[:, 1]])


class GoalPlanner:
    """Base of the paper's planners: goal by :func:`choose_goal`, path by :meth:`search`,
    replanning every ``planner.replan_mm`` (or never, with ``replan = False``)."""

    name = "base"
    replan = True

    def __init__(self, config: EpisodeConfig) -> None:
        self.replan_mm: float | None = config.planner.replan_mm if self.replan else None

    def next_path(self, ctx: PlanContext, current: int) -> tuple[list[int], int]:
        goal = choose_goal(ctx.geometry, ctx.g, current)
        if goal == current:
            return [current], goal
        return self.search(ctx, current, goal), goal

    def search(self, ctx: PlanContext, start: int, goal: int) -> list[int]:
        raise NotImplementedError


def _ei_cost(ctx: PlanContext) -> NDArray[np.float64]:
    """``λ U_EI`` per edge, in the form ``planner.ei_cost`` names (mm):

    - ``integral`` (the paper): ``λ / max(∫_E EI, floor)`` with ``∫_E EI`` in EI·mm, so
      λ is in EI·mm²; splitting an edge into k pieces multiplies its term by k², so λ
      depends on the graph's resolution (edges 2.5–3.8 mm at paper scale);
    - ``length``: ``λ · |E| / max(ḡ_E, floor)`` with ``ḡ_E`` the edge's mean EI, so
      the term is additive along a path (independent of the resolution) and λ is the
      EI level at which it equals the distance term. ``λ_length ≈ λ_integral / |E|²``.
    """
    p = ctx.config.planner
    if p.ei_cost == "length":
        geo = ctx.geometry
        e = geo.edges
        mean = 0.5 * (ctx.g[e[:, 0]] + ctx.g[e[:, 1]])
        return np.asarray(p.lam * geo.edge_lengths_mm / np.maximum(mean, p.ei_floor))
    return np.asarray(p.lam / np.maximum(edge_ei_integral(ctx.geometry, ctx.g), p.ei_floor))


def _euclidean_heuristic(world: SensingGeometry, goal: int) -> NDArray[np.float64]:
    return np.linalg.norm(world.positions_mm - world.positions_mm[goal], axis=1)


#: Search radii (mm) :func:`gain_per_distance` tries before the whole graph.
_SEARCH_LIMITS_MM = (60.0, 120.0, 240.0)


def gain_per_distance(
    world: SensingGeometry,
    gain: NDArray[np.floating],
    current: int,
    offset_mm: float,
    *,
    top: int | None = None,
) -> tuple[NDArray[np.float64], NDArray[np.int32]]:
    """``gain / (shortest surface distance + offset_mm)`` per vertex, and predecessors.

    Vertices that are unreachable, have no gain, or are the current one score -1.

    ``top``: the caller uses only the ``top`` best scores (:func:`top_k`) and their
    predecessors. The shortest-path search then stops at a radius ``L`` once the
    ``top``-th best score within it beats ``max(gain) / (L + offset_mm)``, the most a
    vertex beyond it can score (its distance exceeds ``L``); vertices beyond score -1.
    Distances and predecessors within the radius are the whole search's, so the ``top``
    best scores, their order and their paths are exactly the whole graph's.
    """
    g = np.asarray(gain, dtype=np.float64)
    gmax = float(g.max()) if len(g) else 0.0
    # No gain anywhere: every score is -1 at any radius, so one search does.
    limits = _SEARCH_LIMITS_MM if top is not None and top > 0 and gmax > 0 else ()
    for limit in (*limits, np.inf):
        dist, pred = csgraph.dijkstra(
            world.distance_matrix,
            directed=True,
            indices=current,
            return_predecessors=True,
            limit=limit,
        )
        score = g / (dist + offset_mm)
        score[~np.isfinite(dist) | (g <= 0)] = -1.0
        score[current] = -1.0
        if not np.isfinite(limit):
            break
        assert top is not None
        best = top_k(score, top)  # fewer than top with gain: the last one scores -1
        if len(best) == top and score[best[-1]] > gmax / (limit + offset_mm):
            break
    return score, pred


def top_k(score: NDArray[np.float64], k: int) -> NDArray[np.int64]:
    """The indices of the ``k`` largest scores, best first, ties by index: exactly
    ``np.argsort(-score, kind="stable")[:k]`` at the cost of a partition (a full sort of
    every vertex's score, twice per candidate of a lookahead, was a tenth of its time)."""
    n = len(score)
    if k <= 0 or n == 0:
        return np.zeros(0, dtype=np.int64)
    if k >= n:
        return np.argsort(-score, kind="stable")
    kth = np.partition(score, n - k)[n - k]  # the k-th largest value
    above = np.flatnonzero(score > kth)
    ties = np.flatnonzero(score == kth)[: k - len(above)]
    chosen = np.sort(np.concatenate([above, ties]))
    return chosen[np.argsort(-score[chosen], kind="stable")]


def unwind(pred: NDArray[np.int32], source: int, target: int) -> list[int]:
    """The path ``source → target`` from a shortest-path predecessor array."""
    path = [int(target)]
    while path[-1] != source:
        path.append(int(pred[path[-1]]))
    path.reverse()
    return path
