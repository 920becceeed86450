"""Where a planner's arc goes on the trials whose CT drops a lesion (issue 11, stop 26).

Runs ``--method`` with the CT prior (``prior.source = ct``; its other settings and any
``--set`` as given) on every scenario of ``--store`` × ``--starts`` starts, drawn as
``anatomap evaluate --seed SEED`` draws them, and keeps the trials in which the CT
dropped at least one lesion. Each trial's arc is split at the first iteration after
which every lesion is *known*: the probe has a tumor reading in one of its lattice
cells (:attr:`PlanContext.positive`), or more than half its points have been inside a
sensed cone. Before that the planner is still *searching*; after it, it is
*finishing*. The oracle's arc on the same trials is the reference::

    python benchmarks/lesion_timeline.py --store STORE [--seed 11] [--starts 10]
        [--method gain-lesion] [--set sensor.cell_labels=any ...]

Prints a line per trial, then a JSON summary as the last line (sums over the trials,
cm). Iterations end every ``replan_mm`` or so, so the split is to the iteration.
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

import numpy as np

from anatomap.cli.commands._common import add_config_args, config_from_args
from anatomap.planner.episode.loop import Episode, open_episode
from anatomap.planner.evaluation.sweep import StoredSource, trial_start
from anatomap.planner.scenario.store import MANIFEST
from anatomap.planner.sensing.world import World, build_world


def _run(ep: Episode, world: World, cells: list[np.ndarray]) -> tuple[float, float, bool]:
    """(arc when every lesion is known, arc at the end, reached)."""
    known = float("nan")

    def check() -> None:
        nonlocal known
        if known == known:  # already set
            return
        pos = ep.context().positive
        for c, sl in zip(cells, world.lesion_slices, strict=True):
            read = pos is not None and bool(pos[c].any())
            if not read and ep.detected[sl].mean() <= 0.5:
                return
        known = float(ep.length_mm)

    check()
    while not ep.done and not ep.target_met():
        if ep.plan() is None:
            break
        ep.advance()
        check()
    end = float(ep.length_mm)
    return (end if known != known else known), end, ep.target_met()


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--store", required=True, help="scenario store (one directory per scenario)")
    ap.add_argument("--seed", type=int, default=11, help="the suite's seed (trial starts)")
    ap.add_argument("--starts", type=int, default=10)
    ap.add_argument("--method", default="gain-lesion")
    add_config_args(ap)
    args = ap.parse_args()
    dirs = sorted(p for p in Path(args.store).iterdir() if (p / MANIFEST).is_file())
    if not dirs:
        print(f"--store {args.store}: no scenario directories", file=sys.stderr)
        return 2
    cfg = config_from_args(args).replace(prior={"source": "ct"})
    t0 = time.perf_counter()
    rows = []
    for d in dirs:
        scn = StoredSource(str(d)).load()
        world = build_world(scn, cfg)
        cells = [world.lattice.cell_ids(world.tumor_points_mm[sl]) for sl in world.lesion_slices]
        for j in range(args.starts):
            seed, start = trial_start(scn, args.seed, j)
            ep = open_episode(world, args.method, cfg, start, seed)
            if ep.prior is None or ep.prior.shown.all():
                continue  # the CT showed every lesion
            known, end, reached = _run(ep, world, cells)
            oracle = open_episode(world, "oracle", cfg, start, seed)
            _, o_end, o_reached = _run(oracle, world, cells)
            rows.append((known, end, reached, o_end, o_reached))
            print(
                f"{scn.id} start {j}: every lesion known at {known / 10:.1f} cm, end"
                f" {end / 10:.1f} cm ({'reached' if reached else 'NOT reached'}); oracle"
                f" {o_end / 10:.1f} cm",
                flush=True,
            )
    both = [r for r in rows if r[2] and r[4]]
    summary = {
        "method": args.method,
        "trials_with_a_dropped_lesion": len(rows),
        "pairs_both_reached": len(both),
        "searching_cm": round(sum(r[0] for r in both) / 10, 1),
        "finishing_cm": round(sum(r[1] - r[0] for r in both) / 10, 1),
        "method_cm": round(sum(r[1] for r in both) / 10, 1),
        "oracle_cm": round(sum(r[3] for r in both) / 10, 1),
        "unreached": sum(1 for r in rows if not r[2]),
        "wall_s": round(time.perf_counter() - t0, 1),
    }
    print(json.dumps(summary))
    return 0


if __name__ == "__main__":
    sys.exit(main())
