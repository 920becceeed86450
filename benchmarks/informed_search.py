"""How short a search for a CT-dropped lesion can be (issue 11, stop 26): an informed
searcher on the trials where the CT drops a lesion.

The searcher knows more than any map-based planner can:
- every lesion the CT shows, exactly (the oracle's truth);
- that a dropped lesion exists, its size and (``--depth known``, the default) its
  depth; with ``--depth range`` only the depths at which ``pipeline.phantoms`` draws a
  lesion of that size (r + 2 to 45 − r mm, the deep 15 % aside).

It does not know where the dropped lesion lies across the organ. It uses the oracle's
greedy rule, ``gain / (distance + c)`` (``methods.oracle.offset_mm``). Its gain counts
two things:
- the undetected points of the lesions it knows;
- for each dropped lesion not yet found, the lesion's points times the chance that the
  cone finds it: the share of the candidate centres left whose ball (the lesion's
  largest radius) the cone touches. The candidates are the lattice points within half
  a spacing of the lesion's depth, or of that range (depth: distance to the workspace
  surface). A candidate that a cone on the executed path has touched is ruled out,
  since a touch finds the lesion.

A dropped lesion is found, and joins the known lesions, once a lattice point inside it
has been observed or any of its points has been sensed. The candidate ball is generous
(the largest radius), so a touch may rule out the true centre without sensing a point;
when every candidate is ruled out, the lesion joins the known ones all the same. Where
the CT shows every lesion the searcher is the oracle, so only the trials with a dropped
lesion are run::

    python benchmarks/informed_search.py --store STORE [--seed 11] [--starts 10]
        [--depth range]

It is not a lower bound: it is greedy, not optimal, and its candidate model is an
approximation. It is an estimate, from above, of what knowing everything but the
lesion's position buys. Prints a line per trial, then a JSON summary as the last line.
"""

from __future__ import annotations

import argparse
import json
import sys
import time

import numpy as np
from _trials import add_trial_args, stored_trials
from numpy.typing import NDArray

from anatomap.planner.config import EpisodeConfig
from anatomap.planner.episode.loop import Episode, open_episode
from anatomap.planner.planning.base import PlanContext
from anatomap.planner.planning.oracle import Oracle
from anatomap.planner.sensing.prior import ct_prior, prior_rng
from anatomap.planner.sensing.world import World, build_world


def touch_matrix(
    world: World, centres_mm: NDArray[np.float64], radius_mm: float
) -> NDArray[np.bool_]:
    """(N, C) bool: vertex ``n``'s cone touches the ball of ``radius_mm`` about centre
    ``c`` (its distance to the cone is at most the radius; the cone's far cap is taken
    as ``depth_mm + radius``)."""
    cone = world.cone
    tan = cone.tan_half_angle
    cos, sin = 1 / np.sqrt(1 + tan**2), tan / np.sqrt(1 + tan**2)
    out = np.zeros((len(world.positions_mm), len(centres_mm)), dtype=bool)
    for a in range(0, len(centres_mm), 512):
        c = centres_mm[a : a + 512]
        w = c[None, :, :] - world.positions_mm[:, None, :]
        h = np.einsum("vkj,vj->vk", w, world.normals)
        rad = np.linalg.norm(w - h[..., None] * world.normals[:, None, :], axis=2)
        near = (rad <= h * tan) | (rad * cos - h * sin <= radius_mm)
        out[:, a : a + 512] = near & (h > -radius_mm) & (h <= cone.depth_mm + radius_mm)
    return out


class InformedSearcher(Oracle):
    """The oracle on the lesions it knows, a Bayes-greedy search for the hidden ones."""

    name = "informed-search"

    def __init__(
        self, config: EpisodeConfig, world: World, hidden: list[int], *, depth_known: bool
    ) -> None:
        super().__init__(config)
        depth, _ = world.vertex_tree.query(world.query_points_mm)
        half = world.lattice.spacing_mm / 2
        self._hidden: list[tuple[slice, NDArray[np.int64], NDArray[np.bool_]]] = []
        self._excluded: list[NDArray[np.bool_]] = []
        for k in hidden:
            sl = world.lesion_slices[k]
            pts = world.tumor_points_mm[sl]
            inside = world.lattice.cell_ids(pts)
            inside = inside[world.query_labels[inside]]
            centre = world.lesion_centroids_mm[k]
            r = float(np.linalg.norm(pts - centre, axis=1).max())
            if depth_known:
                z, _ = world.vertex_tree.query(centre)
                band = np.abs(depth - z) <= half
            else:  # the depths pipeline.phantoms draws a lesion of this size at
                rd = world.lesion_diameters_mm[k] / 2
                band = (depth >= rd + 2 - half) & (depth <= 45 - rd + half)
            self._hidden.append((sl, inside, touch_matrix(world, world.query_points_mm[band], r)))
            self._excluded.append(np.zeros(int(band.sum()), dtype=bool))
        self._path: list[int] = []

    def _visited(self, current: int) -> list[int]:
        """The vertices of the last planned path up to ``current`` (the executed part)."""
        path, self._path = self._path, []
        return path[: path.index(current) + 1] if current in path else [current]

    def gain(self, ctx: PlanContext) -> NDArray[np.float64] | None:
        truth = self._truth
        if truth is None:
            raise RuntimeError("the searcher needs the ground truth: call bind_truth first")
        known = np.ones(len(truth.detected), dtype=bool)
        search = np.zeros(ctx.geometry.incidence.shape[0])
        for (sl, inside, touch), excluded in zip(self._hidden, self._excluded, strict=True):
            if bool(ctx.observed[inside].any()) or bool(truth.detected[sl].any()):
                continue  # found: the oracle's rule takes it over
            free = ~excluded
            n = int(free.sum())
            if not n:
                continue  # every candidate ruled out by a touch that missed the lesion's
                # points (the ball is its largest radius): go for it as the oracle would
            known[sl] = False
            points = float(truth.tumor_reachable[sl].sum())
            search += points * touch[:, free].sum(axis=1) / n
        undetected = truth.tumor_reachable & ~truth.detected & known
        if not undetected.any() and not search.any():
            return None
        return np.asarray(truth.tumor_incidence[:, undetected].sum(axis=1)).ravel() + search

    def next_path(self, ctx: PlanContext, current: int) -> tuple[list[int], int]:
        visited = self._visited(current)
        for (_, _, touch), excluded in zip(self._hidden, self._excluded, strict=True):
            excluded |= touch[visited].any(axis=0)  # touched and not found: not there
        path, goal = super().next_path(ctx, current)
        self._path = list(path)
        return path, goal


def _run(ep: Episode) -> tuple[bool, float]:
    while not ep.done:
        ep.step()
    return ep.target_met(), float(ep.length_mm)


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    add_trial_args(ap, starts=10)
    ap.add_argument(
        "--depth",
        choices=["known", "range"],
        default="known",
        help="known: the candidates lie at the lesion's depth; range: anywhere in the "
        "depths the phantom generator draws a lesion of its size at (r + 2 to 45 - r mm)",
    )
    args = ap.parse_args()
    cfg = EpisodeConfig().replace(prior={"source": "ct"})
    plain = EpisodeConfig()
    t0 = time.perf_counter()
    rows = []
    for scn, j, seed, start in stored_trials(args.store, args.seed, args.starts):
        world = build_world(scn, plain)
        shown = ct_prior(world, cfg.prior, prior_rng(seed)).shown
        if shown.all():
            continue
        hidden = [int(k) for k in np.flatnonzero(~shown)]
        searcher = InformedSearcher(plain, world, hidden, depth_known=args.depth == "known")
        s_reached, s_arc = _run(open_episode(world, searcher, plain, start, seed))
        o_reached, o_arc = _run(open_episode(world, "oracle", plain, start, seed))
        rows.append((s_reached, s_arc, o_reached, o_arc))
        print(
            f"{scn.id} start {j}: informed search {s_arc / 10:.1f} cm"
            f" ({'reached' if s_reached else 'NOT reached'}), oracle {o_arc / 10:.1f} cm",
            flush=True,
        )
    both = [r for r in rows if r[0] and r[2]]
    s_sum, o_sum = sum(r[1] for r in both), sum(r[3] for r in both)
    summary = {
        "trials_with_a_dropped_lesion": len(rows),
        "pairs_both_reached": len(both),
        "searcher_cm": round(s_sum / 10, 1),
        "oracle_cm": round(o_sum / 10, 1),
        "ratio": round(s_sum / o_sum, 3) if o_sum else None,
        "searcher_unreached": sum(1 for r in rows if not r[0]),
        "wall_s": round(time.perf_counter() - t0, 1),
    }
    print(json.dumps(summary))
    return 0


if __name__ == "__main__":
    sys.exit(main())
