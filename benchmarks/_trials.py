"""A store's trials as ``anatomap evaluate --store STORE --seed SEED`` draws them, for
the diagnosis scripts beside this module (``lattice_oracle.py``, ``lesion_timeline.py``,
``informed_search.py``)."""

from __future__ import annotations

import argparse
import sys
from collections.abc import Iterator

from anatomap.planner.evaluation.sweep import trial_start
from anatomap.planner.scenario import Scenario, list_scenarios, load_scenario, scenario_dir


def add_trial_args(ap: argparse.ArgumentParser, *, starts: int) -> None:
    """``--store``, ``--seed`` (the suite's, default 11: ``phantoms-dev``) and ``--starts``."""
    ap.add_argument("--store", required=True, help="scenario store (one directory per scenario)")
    ap.add_argument("--seed", type=int, default=11, help="the suite's seed (trial starts)")
    ap.add_argument("--starts", type=int, default=starts, help="starts per scenario")


def stored_trials(store: str, seed: int, starts: int) -> Iterator[tuple[Scenario, int, int, int]]:
    """``(scenario, start index, trial seed, start vertex)`` for every scenario of
    ``store`` (in id order) × ``starts``; exits with status 2 when the store holds none."""
    ids = [m["id"] for m in list_scenarios(store)]
    if not ids:
        print(f"--store {store}: no scenarios", file=sys.stderr)
        raise SystemExit(2)
    for scenario_id in ids:
        scn = load_scenario(scenario_dir(store, scenario_id))
        for j in range(starts):
            seed_j, start = trial_start(scn, seed, j)
            yield scn, j, seed_j, start
