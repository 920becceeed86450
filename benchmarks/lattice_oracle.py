"""What the sensor's lattice can tell a planner (issue 11, stop 25): a lattice oracle.

The sensor reads the 4 mm query lattice (``map.lattice_mm``): a planner learns a tumor's
extent only at lattice points. The detection measure counts the scenario's tumor
points, 500 per lesion and between the lattice points. This script runs, per trial,
the oracle (a greedy cover of the undetected tumor *points*) beside a *lattice oracle*:
the same greedy rule (``newly covered / (distance + c)``, ``methods.oracle.offset_mm``)
over the lattice points whose truth label is tumor and that no cone has seen yet. It
knows every lattice label, which is more than any map-based planner can learn from the
sensor, so where it stops short of the detection target (every tumor lattice point
sensed, 95 % of the tumor points not) the lattice alone cannot lead a planner to the
target; only tissue it has no reason to visit can. ``--cell-labels any`` runs it with
the partial-volume sensor (``sensor.cell_labels``, stop 26), which labels a point tumor
when tumor lies anywhere in its cell::

    python benchmarks/lattice_oracle.py --store STORE [--seed 11] [--starts 3]
        [--cell-labels any]

``STORE`` is a scenario store (``anatomap evaluate --suite phantoms-dev`` writes one);
``--seed`` is the suite's seed, which sets the trials' starts as ``anatomap evaluate``
draws them. Prints a line per trial, then a JSON summary as the last line.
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
from anatomap.planner.sensing.world import build_world


class LatticeOracle(Oracle):
    """The oracle's greedy rule (its ``next_path``) over the unseen tumor lattice points
    (truth labels) instead of the undetected tumor points."""

    name = "lattice-oracle"

    def __init__(self, config: EpisodeConfig, labels: NDArray[np.bool_]) -> None:
        super().__init__(config)
        self._labels = labels

    def gain(self, ctx: PlanContext) -> NDArray[np.float64] | None:
        left = self._labels & ~ctx.observed
        if not left.any():
            return None  # every tumor lattice point seen: nothing to go for
        return np.asarray(ctx.geometry.incidence[:, left].sum(axis=1)).ravel()


def _run(ep: Episode) -> tuple[bool, float, float]:
    while not ep.done:
        ep.step()
    res = ep.result(method=ep.planner.name, seed=0)
    return bool(res.reached), float(res.arc_length_mm), float(res.detection_fraction)


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    add_trial_args(ap, starts=3)
    ap.add_argument(
        "--cell-labels",
        choices=["centre", "any"],
        default="centre",
        help="sensor.cell_labels: what a lattice point reads (any: tumor in its cell)",
    )
    args = ap.parse_args()
    cfg = EpisodeConfig().replace(sensor={"cell_labels": args.cell_labels})
    t0 = time.perf_counter()
    rows = []
    for scn, j, seed, start in stored_trials(args.store, args.seed, args.starts):
        world = build_world(scn, cfg)
        o_reached, o_arc, _ = _run(open_episode(world, "oracle", cfg, start, seed))
        lattice = LatticeOracle(cfg, world.query_labels)
        l_reached, l_arc, l_det = _run(open_episode(world, lattice, cfg, start, seed))
        rows.append((scn.id, j, o_reached, o_arc, l_reached, l_arc, l_det))
        print(
            f"{scn.id} start {j}: oracle {o_arc / 10:.1f} cm"
            f" ({'reached' if o_reached else 'not reached'}), lattice oracle"
            f" {l_arc / 10:.1f} cm ({'reached' if l_reached else 'NOT reached'},"
            f" {100 * l_det:.1f} % of the tumor points)",
            flush=True,
        )
    both = [r for r in rows if r[2] and r[4]]
    summary = {
        "trials": len(rows),
        "lattice_oracle_unreached": sum(1 for r in rows if not r[4]),
        "oracle_unreached": sum(1 for r in rows if not r[2]),
        "lattice_oracle_detection_where_unreached": sorted(
            round(r[6], 3) for r in rows if not r[4]
        ),
        "ratio_where_both_reached": (
            sum(r[5] for r in both) / sum(r[3] for r in both) if both else None
        ),
        "pairs_both_reached": len(both),
        "wall_s": round(time.perf_counter() - t0, 1),
    }
    print(json.dumps(summary))
    return 0


if __name__ == "__main__":
    sys.exit(main())
