"""Beyond the paper: planners that value *new* information per unit distance.

Diagnosis behind them (issue 5): the paper's vertex value ``g(V) = max EI in V's cone``
is nearly flat over all unsensed tissue, so its global argmax jumps across the surface
(goal thrash), ignores how far the goal is (myopia about cost) and does not discount
tissue the probe has already sensed (re-sensing). The measure and goal rule here fix
the three, using only the map, the observed mask and the geometry (no ground truth):

- **Information measure** — expected newly observed tumor volume of a cone,
  ``G(V) = v_q · Σ_{q ∈ cone(V), q unobserved} μ(q)`` with ``μ`` the map's occupancy
  mean and ``v_q = lattice_mm³`` the volume a lattice point stands for (mm³). Sensed
  points contribute nothing (the sensor is noiseless); unsensed points count with the
  map's belief, so tissue next to a found tumor (μ → 1) is worth more than unexplored
  tissue and tissue next to sensed healthy tissue less. The map's prior (μ = ½ where
  nothing is known) says half of all unexplored tissue is tumor, which makes unexplored
  volume outweigh a found tumor's unsensed rim; the planner therefore swaps the map's
  prior odds for a base rate ``ρ`` (:func:`calibrate`, ``ρ`` = 1 %). The stop rule
  uses the uncalibrated measure (conservative).
- **Goal by information per unit distance** over a short lookahead: the ``candidates``
  vertices with the best ``G(V) / (d(V) + c)`` (``d`` = surface distance, ``c`` =
  ``offset_mm``) are re-scored by the exact expected new volume of the *whole* shortest
  path to them (the union of the cones along it, so gains on the way count and
  overlaps count once), divided by its length plus ``c``; the best one is the goal.
- **Path**: the shortest surface path (distance only: the EI term of the paper's cost
  is what forces the detours the diagnosis measured).
"""

from __future__ import annotations

import numpy as np
from numpy.typing import NDArray
from scipy.sparse import csgraph

from anatomap.planner.config import (
    EpisodeConfig,
    GainHideableConfig,
    GainLookaheadConfig,
    GainRateConfig,
)
from anatomap.planner.kernels import csc_columns_matvec
from anatomap.planner.mapping.information import cone_union, path_new_volume, unobserved_weights
from anatomap.planner.planning.base import (
    GoalPlanner,
    PlanContext,
    _ei_cost,
    gain_per_distance,
    top_k,
    unwind,
)
from anatomap.planner.stopping import hideable_points

__all__ = ["GainHideable", "GainLookahead", "GainRate", "context_hideable", "hideable_weights"]


class GainRate(GoalPlanner):
    """Goal by expected new tumor volume per unit distance, one-step path lookahead.

    See the module docstring. Tunables come from ``methods.gain_rate``
    (:class:`~anatomap.planner.config.GainRateConfig`; documented defaults):

    - ``offset_mm`` = 10: ``c`` in ``gain / (distance + c)``, so a neighbouring vertex
      with a little gain does not beat a rich one a few millimetres further;
    - ``candidates`` = 24: vertices re-scored by their whole path's gain;
    - ``replan_mm`` = 30: the map is updated and the goal re-chosen every 30 mm (the
      cheap goal rule allows replanning twice as often as the paper's 6 cm);
    - ``base_rate`` = 0.01: prior tumor fraction of unexplored tissue (:func:`calibrate`);
      with ½ (the map's own prior) unexplored volume outweighs the neighbourhood of a
      found tumor and the planner degenerates into slow coverage;
    - ``path_cost`` = "shortest" | "ei" (the paper's ``dist + λ U_EI``) and ``weight``
      = "mass" | "ei" (summed EI of the unsensed points instead of the calibrated
      occupancy): variants measured during development, both worse.
    """

    name = "gain-rate"

    def __init__(self, config: EpisodeConfig) -> None:
        super().__init__(config)
        self.settings: GainRateConfig = self._settings(config)
        self.replan_mm = self.settings.replan_mm

    def _settings(self, config: EpisodeConfig) -> GainRateConfig:
        return config.methods.gain_rate

    def weights(self, ctx: PlanContext) -> NDArray[np.float64]:
        """Per-lattice-point value of sensing it now (mm³): :func:`unobserved_weights`."""
        vq = ctx.config.map.lattice_mm**3
        if self.settings.weight == "ei":  # the paper's EI, summed over a cone's unsensed part
            return np.where(ctx.observed, 0.0, ctx.ei) * vq
        return unobserved_weights(
            ctx.occupancy, ctx.observed, vq, base_rate=self.settings.base_rate, prior=ctx.map_prior
        )

    def candidates_for(
        self,
        ctx: PlanContext,
        current: int,
        weights: NDArray[np.float64],
        gain: NDArray[np.float64],
    ) -> list[tuple[float, int, list[int], float, float]]:
        """The ``candidates`` best goals by cone gain (``gain = incidence @ weights``)
        per distance, re-scored by their whole path: ``(rate, goal, path, length_mm,
        path_gain_mm3)``, best first."""
        world = ctx.geometry
        score, pred = gain_per_distance(
            world, gain, current, self.settings.offset_mm, top=self.settings.candidates
        )
        order = top_k(score, self.settings.candidates)
        order = order[score[order] > 0]
        if self.settings.path_cost == "ei":  # the paper's edge cost U = dist + λ U_EI
            _, pred = csgraph.dijkstra(
                world.graph.matrix(world.edge_lengths_mm + _ei_cost(ctx)),
                directed=True,
                indices=current,
                return_predecessors=True,
            )
        out = []
        for v in order.tolist():
            path = unwind(pred, current, v)
            length = _path_length(world.positions_mm, path)
            g = path_new_volume(world.incidence, path[1:], weights)
            out.append((g / (length + self.settings.offset_mm), v, path, length, g))
        out.sort(key=lambda t: -t[0])  # stable: ties keep the cone-score order
        return out

    def next_path(self, ctx: PlanContext, current: int) -> tuple[list[int], int]:
        weights = self.weights(ctx)
        gain = np.asarray(ctx.geometry.incidence @ weights).ravel()
        cands = self.candidates_for(ctx, current, weights, gain)
        if not cands:
            return [current], current
        _, best, best_path, _, _ = cands[0]
        return best_path, best


def _path_length(positions: NDArray[np.float64], path: list[int]) -> float:
    return float(np.linalg.norm(np.diff(positions[path], axis=0), axis=1).sum())


class GainLookahead(GainRate):
    """:class:`GainRate` with a two-goal lookahead (orienteering over gain peaks).

    Each of the ``first_k`` best first goals (by whole-path rate, as in
    :class:`GainRate`) is scored by the best *pair* it can start: its path, then the
    best of the ``second_k`` next goals from there, with the first path's cones
    already sensed. The pair's rate is ``(G₁ + G₂ | path₁) / (L₁ + L₂ + c)``; a goal
    whose path leaves a rich second goal next door beats one that leads the probe
    away from everything else (the myopic goals the diagnosis measured). A goal may
    also stand alone (its single rate), so the lookahead never scores a goal lower
    than :class:`GainRate` does. The probe replans every 10 mm: the measure reacts to
    a tumor found a few millimetres ago (measured on synthetic layouts outside the
    benchmark: 10 mm beat 20 and 30 mm).
    """

    name = "gain-lookahead"
    settings: GainLookaheadConfig

    def _settings(self, config: EpisodeConfig) -> GainLookaheadConfig:
        return config.methods.gain_lookahead

    def weights(self, ctx: PlanContext) -> NDArray[np.float64]:
        w = super().weights(ctx)
        if self.settings.hideable:
            return hideable_weights(ctx, w, self.settings.evidence, self.settings.base_rate)
        return w

    def next_path(self, ctx: PlanContext, current: int) -> tuple[list[int], int]:
        world = ctx.geometry
        weights = self.weights(ctx)
        inc, csc = world.incidence, world.incidence_csc
        gain = np.asarray(inc @ weights).ravel()
        cands = self.candidates_for(ctx, current, weights, gain)
        if not cands:
            return [current], current
        best, best_rate, best_path = -1, -1.0, [current]
        for rate1, v, path, l1, g1 in cands[: self.settings.first_k]:
            seen = cone_union(inc, path[1:])
            w2 = weights.copy()
            w2[seen] = 0.0
            # Gain of every cone once path₁ is sensed: subtract what path₁ took (only
            # its points that still carry weight: the rest would subtract zeros).
            live = seen[weights[seen] != 0.0]
            gain2 = gain - csc_columns_matvec(
                csc.indptr, csc.indices, csc.data, live, weights[live], world.graph.n
            )
            s2, pred2 = gain_per_distance(
                world, gain2, v, self.settings.offset_mm, top=self.settings.second_k
            )
            order2 = top_k(s2, self.settings.second_k)
            rate = rate1
            for u in order2[s2[order2] > 0].tolist():
                p2 = unwind(pred2, v, u)
                l2 = _path_length(world.positions_mm, p2)
                g2 = path_new_volume(inc, p2[1:], w2)
                rate = max(rate, (g1 + g2) / (l1 + l2 + self.settings.offset_mm))
            if rate > best_rate + 1e-12:
                best, best_rate, best_path = v, rate, path
        return best_path, best


class GainHideable(GainRate):
    """:class:`GainRate` that ignores tissue which can hide nothing: only unobserved
    points that could belong to a whole untouched tumor (:func:`hideable_points`, radius
    ``stop.min_tumor_radius_mm``) or where the map sees evidence of tumor carry value.

    The diagnosis found low-yield travel over thin unsensed gaps between swaths; a
    tumor of at least that radius cannot fit in them, and a found tumor's unsensed part
    shows as evidence. Weights are the calibrated occupancy ``μ'`` (as
    :class:`GainRate`) where ``hideable or μ' > evidence · ρ`` and 0 elsewhere. Replans
    every 20 mm. Both choices (the mask, 20 mm) were measured on 100 trials of synthetic
    layouts outside the benchmark (seed 1): 0.87× the length of :class:`GainRate`.
    When the mask is empty (a tumor smaller than the radius may remain in a thin gap)
    the weights fall back to :class:`GainRate`'s, so the probe keeps searching; without
    the fallback 9 of 10 trials on a five-tumor phantom stopped "stuck" at ~90 %.
    """

    name = "gain-hideable"
    settings: GainHideableConfig

    def _settings(self, config: EpisodeConfig) -> GainHideableConfig:
        return config.methods.gain_hideable

    def weights(self, ctx: PlanContext) -> NDArray[np.float64]:
        w = super().weights(ctx)  # μ' · v_q where unobserved, 0 where observed
        return hideable_weights(ctx, w, self.settings.evidence, self.settings.base_rate)


def hideable_weights(
    ctx: PlanContext, w: NDArray[np.float64], evidence: float, base_rate: float
) -> NDArray[np.float64]:
    """:class:`GainHideable`'s weights from :class:`GainRate`'s ``w``: kept where the
    point could hide a whole untouched tumor or the map sees evidence (``μ' > evidence ·
    ρ``), 0 elsewhere; all of ``w`` when nothing is kept."""
    hide = context_hideable(ctx)
    threshold = evidence * base_rate * ctx.config.map.lattice_mm**3
    keep = (hide | (w > threshold)) & (w > 0)
    if not keep.any():
        # Nothing left that could hide a tumor of the minimum radius and no evidence:
        # a smaller tumor may still sit in a thin gap, so value every unobserved
        # point as gain-rate does rather than stopping short ("stuck").
        return w
    return np.where(keep, w, 0.0)


def context_hideable(ctx: PlanContext) -> NDArray[np.bool_]:
    """The context's hideable points (the episode measures them every iteration), or
    :func:`hideable_points` of its observed mask when the caller did not."""
    if ctx.hideable is not None:
        return ctx.hideable
    return hideable_points(ctx.geometry, ctx.observed, ctx.config.stop.min_tumor_radius_mm)
