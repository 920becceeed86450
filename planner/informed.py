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

import math

import numpy as np
from numpy.typing import NDArray
from scipy import ndimage, sparse
from scipy.sparse import csgraph

from planner.methods import PlanContext, Planner, _ei_cost, gain_per_distance, unwind
from planner.world import World

__all__ = [
    "GainHideable",
    "GainLookahead",
    "GainRate",
    "expected_new_volume",
    "hideable_points",
    "map_stop_measures",
    "path_new_volume",
    "prior_stop_measures",
    "unobserved_weights",
]


def unobserved_weights(
    occupancy: NDArray[np.floating],
    observed: NDArray[np.bool_],
    point_volume_mm3: float,
    *,
    base_rate: float = 0.5,
) -> NDArray[np.float64]:
    """Expected tumor volume each lattice point would add if sensed now (mm³).

    Parameters
    ----------
    occupancy : (Q,) float — map occupancy mean μ at the query lattice, in [0, 1].
    observed : (Q,) bool — lattice points already inside a sensed cone.
    point_volume_mm3 : float — volume one lattice point stands for (``lattice_mm³``).

    Returns
    -------
    (Q,) float64 — ``v_q μ(q)`` where unobserved, 0 where observed.
    """
    mu = np.asarray(occupancy, dtype=np.float64)
    if base_rate != 0.5:
        mu = calibrate(mu, base_rate)
    w = mu * np.asarray(point_volume_mm3, dtype=np.float64)
    return np.where(np.asarray(observed, dtype=bool), 0.0, w)


def calibrate(occupancy: NDArray[np.floating], base_rate: float) -> NDArray[np.float64]:
    """Replace the map's prior odds (1 : 1, μ = ½ where nothing is known) by a base rate.

    ``logit μ' = logit μ + logit ρ``: the map's posterior odds are its likelihood ratio
    times its prior odds of 1, so this swaps in prior odds ``ρ : (1 − ρ)``. ``ρ = ½``
    is the identity. Unexplored tissue then counts ``ρ``, tissue next to a found tumor
    close to 1.
    """
    mu = np.clip(np.asarray(occupancy, dtype=np.float64), 1e-12, 1 - 1e-12)
    z = np.log(mu / (1 - mu)) + math.log(base_rate / (1 - base_rate))
    return np.asarray(1.0 / (1.0 + np.exp(-z)), dtype=np.float64)


def expected_new_volume(
    incidence: sparse.csr_matrix,
    occupancy: NDArray[np.floating],
    observed: NDArray[np.bool_],
    point_volume_mm3: float,
) -> NDArray[np.float64]:
    """``G(V)``: expected newly observed tumor volume of each vertex's cone (mm³).

    Parameters
    ----------
    incidence : (N, Q) csr bool — lattice points inside each vertex's cone.
    occupancy, observed, point_volume_mm3 : see :func:`unobserved_weights`.

    Returns
    -------
    (N,) float64, ≥ 0.
    """
    w = unobserved_weights(occupancy, observed, point_volume_mm3)
    return np.asarray(incidence @ w, dtype=np.float64).ravel()


def path_new_volume(
    incidence: sparse.csr_matrix, path: list[int] | NDArray[np.int64], weights: NDArray[np.float64]
) -> float:
    """Expected new tumor volume of the union of the cones at ``path``'s vertices (mm³).

    ``weights`` are :func:`unobserved_weights`; a lattice point seen by several cones
    of the path counts once.
    """
    return float(weights[_cone_union(incidence, path)].sum())


def _cone_union(
    incidence: sparse.csr_matrix, rows: list[int] | NDArray[np.int64]
) -> NDArray[np.int64]:
    """Lattice points inside any of the cones of vertices ``rows`` (sorted, unique)."""
    ip = incidence.indptr
    if len(rows) == 0:
        return np.zeros(0, dtype=np.int64)
    return np.unique(np.concatenate([incidence.indices[ip[r] : ip[r + 1]] for r in rows]))


def map_stop_measures(
    incidence: sparse.csr_matrix,
    occupancy: NDArray[np.floating],
    observed: NDArray[np.bool_],
    point_volume_mm3: float,
) -> tuple[float, float]:
    """What the map says is left to find (inputs as :func:`expected_new_volume`).

    Returns
    -------
    residual_mm3 : float — expected tumor volume still unobserved on the whole lattice,
        ``Σ_{q unobserved} v_q μ(q)``.
    best_cone_mm3 : float — the largest expected newly observed volume of one cone,
        ``max_V G(V)`` (0 for an empty workspace).
    """
    w = unobserved_weights(occupancy, observed, point_volume_mm3)
    gain = np.asarray(incidence @ w).ravel()
    return float(w.sum()), float(gain.max()) if len(gain) else 0.0


def hideable_points(
    world: World, observed: NDArray[np.bool_], radius_mm: float
) -> NDArray[np.bool_]:
    """Unobserved query points that could belong to a tumor no cone has touched yet.

    An untouched tumor lies wholly in unobserved tissue, and one whose semi-axes are all
    at least ``radius_mm`` contains the ball of that radius about its centre. So its
    centre is a point whose ``radius_mm`` ball is all unobserved (the morphological
    erosion of the unobserved set by the ball), and its points lie in the union of those
    balls (the opening). Tissue outside the opening — thin gaps between sensed swaths —
    cannot hide such a tumor, however much of it is unobserved. Lattice cells outside
    the organ or out of every cone's reach count as observed (no reachable tumor there).

    Parameters
    ----------
    world : World — its query lattice (``world.lattice.ids``).
    observed : (Q,) bool — query points already inside a sensed cone.
    radius_mm : float — smallest tumor radius the survey must find (mm, > 0).

    Returns
    -------
    (Q,) bool — the opening, restricted to the query points.
    """
    ids = world.lattice.ids
    valid = ids >= 0
    unobserved = np.zeros(ids.shape, dtype=bool)
    unobserved[valid] = ~np.asarray(observed, dtype=bool)[ids[valid]]
    r = radius_mm / world.lattice.spacing_mm
    k = int(np.floor(r + 1e-9))
    g = np.arange(-k, k + 1)
    x, y, z = np.meshgrid(g, g, g, indexing="ij")
    ball = x**2 + y**2 + z**2 <= r**2 + 1e-9
    centres = ndimage.binary_erosion(unobserved, structure=ball, border_value=0)
    opening = ndimage.binary_dilation(centres, structure=ball) & unobserved
    out = np.zeros(len(observed), dtype=bool)
    out[ids[opening]] = True
    return out


def prior_stop_measures(
    incidence: sparse.csr_matrix, point_volume_mm3: float
) -> tuple[float, float]:
    """:func:`map_stop_measures` before any sensing (μ = ½ everywhere): the whole
    lattice's and a mean cone's prior expected tumor volume (mm³), both > 0."""
    n, q = incidence.shape
    cone = incidence.nnz / max(1, n)
    return max(0.5 * q * point_volume_mm3, 1e-12), max(0.5 * cone * point_volume_mm3, 1e-12)


class GainRate(Planner):
    """Goal by expected new tumor volume per unit distance, one-step path lookahead.

    See the module docstring. Parameters are class attributes (documented defaults):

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
    replan = True
    offset_mm = 10.0
    candidates = 24
    replan_mm: float | None = 30.0
    base_rate = 0.01
    path_cost = "shortest"
    weight = "mass"

    def weights(self, ctx: PlanContext) -> NDArray[np.float64]:
        """Per-lattice-point value of sensing it now (mm³): :func:`unobserved_weights`."""
        if ctx.occupancy is None or ctx.observed is None:
            raise ValueError(f"{self.name} needs the map occupancy and the observed mask")
        vq = ctx.config.map.lattice_mm**3
        if self.weight == "ei":  # the paper's EI, summed over the unsensed part of a cone
            return np.where(ctx.observed, 0.0, ctx.ei if ctx.ei is not None else 0.0) * vq
        return unobserved_weights(ctx.occupancy, ctx.observed, vq, base_rate=self.base_rate)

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
        world = ctx.world
        score, pred = gain_per_distance(world, gain, current, self.offset_mm)
        order = np.argsort(-score, kind="stable")[: self.candidates]
        order = order[score[order] > 0]
        if self.path_cost == "ei":  # the paper's edge cost U = dist + λ U_EI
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
            out.append((g / (length + self.offset_mm), v, path, length, g))
        out.sort(key=lambda t: -t[0])  # stable: ties keep the cone-score order
        return out

    def next_path(self, ctx: PlanContext, current: int) -> tuple[list[int], int]:
        weights = self.weights(ctx)
        gain = np.asarray(ctx.world.incidence @ weights).ravel()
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
    replan_mm: float | None = 10.0
    first_k = 8
    second_k = 8

    def next_path(self, ctx: PlanContext, current: int) -> tuple[list[int], int]:
        world = ctx.world
        weights = self.weights(ctx)
        inc, csc = world.incidence, world.incidence_csc
        gain = np.asarray(inc @ weights).ravel()
        cands = self.candidates_for(ctx, current, weights, gain)
        if not cands:
            return [current], current
        best, best_rate, best_path = -1, -1.0, [current]
        for rate1, v, path, l1, g1 in cands[: self.first_k]:
            seen = _cone_union(inc, path[1:])
            w2 = weights.copy()
            w2[seen] = 0.0
            # Gain of every cone once path₁ is sensed: subtract what path₁ took.
            gain2 = gain - np.asarray(csc[:, seen] @ weights[seen]).ravel()
            s2, pred2 = gain_per_distance(world, gain2, v, self.offset_mm)
            order2 = np.argsort(-s2, kind="stable")[: self.second_k]
            rate = rate1
            for u in order2[s2[order2] > 0].tolist():
                p2 = unwind(pred2, v, u)
                l2 = _path_length(world.positions_mm, p2)
                g2 = path_new_volume(inc, p2[1:], w2)
                rate = max(rate, (g1 + g2) / (l1 + l2 + self.offset_mm))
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
    replan_mm: float | None = 20.0
    #: ``μ' > evidence · ρ`` counts as evidence of tumor (likelihood ratio ≳ 2).
    evidence = 2.0

    def weights(self, ctx: PlanContext) -> NDArray[np.float64]:
        w = super().weights(ctx)  # μ' · v_q where unobserved, 0 where observed
        hide = ctx.hideable
        if hide is None:
            radius = ctx.config.stop.min_tumor_radius_mm
            hide = hideable_points(ctx.world, ctx.observed, radius)  # type: ignore[arg-type]
        evidence = self.evidence * self.base_rate * ctx.config.map.lattice_mm**3
        keep = (hide | (w > evidence)) & (w > 0)
        if not keep.any():
            # Nothing left that could hide a tumor of the minimum radius and no evidence:
            # a smaller tumor may still sit in a thin gap, so value every unobserved
            # point as gain-rate does rather than stopping short ("stuck").
            return w
        return np.where(keep, w, 0.0)
