"""Where a map's AUPRC is lost at the evaluation's stop: the map or what was sensed?

``benchmarks/auprc_at_length.py`` showed that a shorter planner's map is as good per
centimetre as the reference's but scores lower at its own, earlier stop. This benchmark
asks what the lower score is made of. For every trial (the evaluation's own episodes:
the same scenarios, starts, seeds and config) it runs methods A and B to their stop and
scores, over the scenario's evaluation points (the first four are a 2 × 2 design: the
map or the truth on sensed points, the map or ½ on the rest):

- ``map``: the final map's AUPRC, exactly as ``anatomap evaluate`` reports it (checked
  against the run with ``--run``);
- ``exact_where_sensed``: the same map with every *sensed* evaluation point given its
  true label; unsensed points keep the map's value. The gap to ``map`` is what the
  smooth map loses on tissue the probe has already seen;
- ``map_unsensed_half``: the map where sensed, ½ elsewhere: the map without its
  extrapolation into unsensed tissue;
- ``coverage``: true labels where sensed, ½ everywhere else: the score of a perfect
  record of the sensed tissue that infers nothing beyond it, a function of what was
  sensed alone;
- ``fp_unsensed`` / ``fp_sensed``: healthy evaluation points the map rates above ½,
  unsensed and sensed, and ``fp_far``: those of either kind more than 10 mm from every
  tumor point;
- ``tumor_below_half``: the share of tumor points the map rates at ½ or less.

It prints paired differences B − A with BCa bootstrap 95 % CIs (and higher / lower
counts) over the trials both methods reached, and the per-method means. A sensed point
is an evaluation point whose nearest lattice point was inside a sensed cone (within
half a lattice diagonal).

    python benchmarks/auprc_decomposition.py --run RUN/results.json
    python benchmarks/auprc_decomposition.py --store STORE --seed 11 --starts 10

The last line of output is JSON.
"""

from __future__ import annotations

import math
import os
from typing import Any

import numpy as np
from auprc_at_length import _paired, replay_pair, report_reproduction, write_summary
from scipy.spatial import cKDTree

from anatomap.planner.config import EpisodeConfig
from anatomap.planner.episode.loop import open_episode
from anatomap.planner.metrics import auprc
from anatomap.planner.sensing.world import World

#: Healthy points farther than this from every tumor point count as ``fp_far`` (mm).
FAR_MM = 10.0

MEASURES = (
    "map",
    "exact_where_sensed",
    "map_unsensed_half",
    "coverage",
    "fp_unsensed",
    "fp_sensed",
    "fp_far",
    "tumor_below_half",
)


def sensed_mask(world: World, observed: np.ndarray, lattice_mm: float) -> np.ndarray:
    """(P,) bool over the evaluation points: the nearest lattice point (within half a
    lattice diagonal) was inside a sensed cone."""
    d, nearest = world.query_tree.query(world.scenario.anatomy.eval_points_mm)
    return np.asarray(observed[nearest] & (d <= 0.5 * math.sqrt(3.0) * lattice_mm + 1e-9))


def decompose(world: World, method: str, cfg: EpisodeConfig, start: int, seed: int) -> dict:
    """One trial of ``method``: its stopping length, reach and the measures (see the
    module docstring) of its final map."""
    ep = open_episode(world, method, cfg, start, seed)
    while not ep.done:
        ep.step()
    res = ep.result(method=method, seed=seed)
    anatomy = world.scenario.anatomy
    labels = anatomy.eval_labels
    occ = np.asarray(res.eval_occupancy, dtype=np.float64)
    sensed = sensed_mask(world, ep.observed, cfg.map.lattice_mm)
    truth = labels.astype(np.float64)
    healthy_high = ~labels & (occ > 0.5)
    far = np.zeros(len(labels), dtype=bool)
    if labels.any() and healthy_high.any():
        dt, _ = cKDTree(anatomy.eval_points_mm[labels]).query(anatomy.eval_points_mm[healthy_high])
        far[np.flatnonzero(healthy_high)[dt > FAR_MM]] = True
    return {
        "reached": bool(res.reached),
        "length": float(res.arc_length_mm),
        "map": float(res.auprc),
        "exact_where_sensed": auprc(labels, np.where(sensed, truth, occ)),
        "map_unsensed_half": auprc(labels, np.where(sensed, occ, 0.5)),
        "coverage": auprc(labels, np.where(sensed, truth, 0.5)),
        "fp_unsensed": int((healthy_high & ~sensed).sum()),
        "fp_sensed": int((healthy_high & sensed).sum()),
        "fp_far": int(far.sum()),
        "tumor_below_half": float((occ[labels] <= 0.5).mean()) if labels.any() else math.nan,
    }


def measure_pair(
    world: World, cfg: EpisodeConfig, methods: tuple[str, str], start: int, seed: int
) -> dict[str, Any]:
    """One trial: :func:`decompose` of each method, its columns prefixed a_ and b_."""
    rec: dict[str, Any] = {}
    for key, m in zip(("a", "b"), methods, strict=True):
        for name, value in decompose(world, m, cfg, start, seed).items():
            rec[f"{key}_{name}"] = value
    return rec


def main(argv: list[str] | None = None) -> int:
    args, rows, recorded, wall = replay_pair(argv, __doc__, measure_pair)
    a, b = args.pair
    fields = {"{x}_length": "arc_length_mm", "{x}_map": "auprc"}
    report_reproduction(rows, recorded, args, fields, "stopping lengths and AUPRC")
    both = [r for r in rows if r["a_reached"] and r["b_reached"]]
    summary: dict[str, Any] = {
        "methods": [a, b],
        "trials": len(rows),
        "both_reached": len(both),
        "length_ratio": sum(r["b_length"] for r in both) / sum(r["a_length"] for r in both),
        "means": {
            m: {k: float(np.mean([r[f"{x}_{k}"] for r in both])) for k in MEASURES}
            for x, m in (("a", a), ("b", b))
        },
        "paired": {k: _paired(both, f"a_{k}", f"b_{k}") for k in MEASURES},
        "wall_seconds": wall,
        "load_average": os.getloadavg(),
    }
    print(f"{len(both)} trials both reached; length ratio {b}/{a} {summary['length_ratio']:.3f}")
    for k in MEASURES:
        p = summary["paired"][k]
        ma, mb = summary["means"][a][k], summary["means"][b][k]
        print(
            f"{k:>16}: {a} {ma:.3f}, {b} {mb:.3f}; {b} − {a} {p['diff']:+.3f} "
            f"[{p['ci_low']:+.3f}, {p['ci_high']:+.3f}], "
            f"higher/lower {p['b_higher']}/{p['b_lower']}"
        )
    return write_summary(args, summary, rows)


if __name__ == "__main__":
    raise SystemExit(main())
