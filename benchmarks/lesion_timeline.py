"""Where a planner's arc goes on the trials whose CT drops a lesion (issue 11, stop 26).

Runs ``--method`` with the CT prior (``prior.source = ct``; its other settings and any
``--set`` as given) on every scenario of ``--store`` × ``--starts`` starts, drawn as
``anatomap evaluate --seed SEED`` draws them, and keeps the trials in which the CT
dropped at least one lesion. Each trial's arc is split at the first iteration after
which every lesion is *known*: the probe has a tumor reading in one of its lattice
cells (:attr:`Episode.positive`), or more than half its points have been inside a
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
from collections.abc import Callable

from _trials import add_trial_args, stored_trials

from anatomap.cli.commands._common import add_config_args, config_from_args
from anatomap.planner.episode.loop import Episode, open_episode
from anatomap.planner.sensing.world import World, build_world


def _to_target(ep: Episode, after: Callable[[], None] | None = None) -> tuple[float, bool]:
    """Step ``ep`` until it crosses the detection target or ends (``after`` each
    iteration); (its arc then, whether it crossed)."""
    while not ep.done and ep.crossed_at is None:
        ep.step()
        if after is not None:
            after()
    return float(ep.length_mm), ep.crossed_at is not None


def _timeline(ep: Episode, world: World) -> tuple[float, float, bool]:
    """(arc when every lesion is known, arc at the end, reached)."""
    cells = [world.lattice.cell_ids(world.tumor_points_mm[sl]) for sl in world.lesion_slices]
    known = float("nan")

    def check() -> None:
        nonlocal known
        if known == known:  # already set
            return
        for c, sl in zip(cells, world.lesion_slices, strict=True):
            if not ep.positive[c].any() and ep.detected[sl].mean() <= 0.5:
                return
        known = float(ep.length_mm)

    check()
    end, reached = _to_target(ep, check)
    return (end if known != known else known), end, reached


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    add_trial_args(ap, starts=10)
    ap.add_argument("--method", default="gain-lesion")
    add_config_args(ap)
    args = ap.parse_args()
    cfg = config_from_args(args).replace(prior={"source": "ct"})
    t0 = time.perf_counter()
    rows = []
    for scn, j, seed, start in stored_trials(args.store, args.seed, args.starts):
        world = build_world(scn, cfg)
        ep = open_episode(world, args.method, cfg, start, seed)
        if ep.prior is None or ep.prior.shown.all():
            continue  # the CT showed every lesion
        known, end, reached = _timeline(ep, world)
        o_end, o_reached = _to_target(open_episode(world, "oracle", cfg, start, seed))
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
