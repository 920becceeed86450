"""AUPRC at equal arc length: is a shorter planner's map worse per centimetre sensed?

The evaluation scores each map when the oracle stop ends its episode, at the arc length
where 95 % of the tumor points have been sensed. A planner that gets there sooner has
sensed less tissue when it is scored, so its AUPRC is lower even if every centimetre it
drove taught the map as much as the reference's did. This benchmark separates the two.

For every trial (the same scenarios, starts and seeds as ``anatomap evaluate``), it runs
method A and method B past their own stop, each to the longer of the two stopping
lengths, recording the map's AUPRC at every iteration (after the iteration's map update,
over the scenario's evaluation points, as the episode scores it). It then compares

- ``at_a``: both maps at A's stopping length (A's own score vs B's map at that length);
- ``at_b``: both maps at B's stopping length;

as paired mean differences (B − A) with BCa bootstrap 95 % CIs and win / loss counts,
over the trials both methods reached. Before its stop every episode is the evaluation's
own (the stop only ends the loop), so each method's AUPRC at its stop is the one
``anatomap evaluate`` reports, up to the last partial segment (the evaluation also
absorbs the readings sensed after the final map update).

    python benchmarks/auprc_at_length.py --run RUN/results.json   # that run's trials
    python benchmarks/auprc_at_length.py --store STORE --seed 11 --starts 10
    python benchmarks/auprc_at_length.py --synthetic --layouts 30 --seed 1 --starts 10

With ``--run``, the scenarios, starts, seed and episode config are the run's, and each
method's stopping length is checked against the one the run recorded (the largest
difference is printed: 0 when the episodes are the run's own).

The last line of output is JSON.
"""

from __future__ import annotations

import argparse
import json
import math
import os
import sys
import time
from collections.abc import Callable
from concurrent.futures import ProcessPoolExecutor
from typing import Any

import numpy as np

from anatomap.planner.config import EpisodeConfig
from anatomap.planner.episode.loop import open_episode
from anatomap.planner.evaluation.stats import mean_ci
from anatomap.planner.evaluation.sweep import (
    ScenarioSource,
    StoredSource,
    SyntheticSource,
    source_from_description,
    trial_start,
)
from anatomap.planner.metrics import auprc
from anatomap.planner.scenario.store import list_scenarios, scenario_dir
from anatomap.planner.sensing.world import World, build_world


def _curve(
    world: World, method: str, cfg: EpisodeConfig, start: int, seed: int, until_mm: float
) -> tuple[float | None, list[tuple[float, float]]]:
    """(arc length at the 95 % crossing or None, [(arc length, AUPRC) per iteration]).

    The episode runs past its target stop until its length reaches ``until_mm``
    (or its own length / iteration budget, or it is stuck)."""
    ep = open_episode(world, method, cfg, start, seed)
    labels = world.scenario.anatomy.eval_labels
    curve: list[tuple[float, float]] = []
    if ep.stop_reason == "target":  # the start pose alone crossed the target
        ep.stop_reason = ""
    while True:
        if ep.plan() is None:
            break
        occ, _ = ep.map.predict(world.eval_phi)
        curve.append((float(ep.length_mm), auprc(labels, occ)))
        ep.advance()
        if ep.stop_reason == "target":
            ep.stop_reason = ""  # keep going: the comparison needs the longer length
        if ep.stop_reason or (ep.crossed_at is not None and ep.length_mm >= until_mm):
            break
        # Past the target the episode checks no budget of its own (it would have stopped).
        if ep.length_mm >= cfg.stop.max_length_mm or ep.iteration >= cfg.stop.max_iterations:
            break
    ep.update_map()
    occ, _ = ep.map.predict(world.eval_phi)
    curve.append((float(ep.length_mm), auprc(labels, occ)))
    return ep.crossed_at, curve


def _at(curve: list[tuple[float, float]], length_mm: float) -> float:
    """The map's AUPRC as it stood at ``length_mm``: the last record at or before it."""
    value = math.nan
    for arc, au in curve:
        if arc <= length_mm + 1e-9:
            value = au
        else:
            break
    return value


def measure_pair(
    world: World, cfg: EpisodeConfig, methods: tuple[str, str], start: int, seed: int
) -> dict[str, Any]:
    """One trial: both methods' stopping lengths and their AUPRC at each of them."""
    a, b = methods
    la, ca = _curve(world, a, cfg, start, seed, 0.0)
    lb, cb = _curve(world, b, cfg, start, seed, la if la is not None else 0.0)
    if la is not None and lb is not None and lb > la:
        la, ca = _curve(world, a, cfg, start, seed, lb)
    rec: dict[str, Any] = {"len_a": la, "len_b": lb}
    if la is not None and lb is not None:
        rec.update(a_at_a=_at(ca, la), b_at_a=_at(cb, la), a_at_b=_at(ca, lb), b_at_b=_at(cb, lb))
    return rec


def _trial_job(
    measure: Callable[..., dict[str, Any]],
    source: ScenarioSource,
    j: int,
    methods: tuple[str, str],
    config: dict[str, Any],
    seed: int,
) -> dict[str, Any]:
    """One trial in a worker: the scenario's world, the evaluation's seed and start for
    start index ``j`` (:func:`trial_start`), then ``measure(world, cfg, methods, start,
    seed)``'s columns after the trial's key."""
    from threadpoolctl import threadpool_limits

    with threadpool_limits(1):
        scenario = source.load()
        cfg = EpisodeConfig.from_dict(config)
        world = build_world(scenario, cfg)
        s, start = trial_start(scenario, seed, j)
        rec: dict[str, Any] = {"scenario": scenario.id, "start_index": j, "seed": s}
        rec.update(measure(world, cfg, methods, start, s))
        return rec


def _paired(rows: list[dict[str, Any]], ka: str, kb: str) -> dict[str, Any]:
    x = np.asarray([r[kb] - r[ka] for r in rows if math.isfinite(r[kb] - r[ka])])
    m = mean_ci(x)
    return {
        "n": m["n"],
        "diff": m["mean"],
        "ci_low": m["ci_low"],
        "ci_high": m["ci_high"],
        "b_higher": int(np.sum(x > 0)),
        "b_lower": int(np.sum(x < 0)),
    }


def add_source_arguments(ap: argparse.ArgumentParser) -> None:
    """The trial-source options (``--run`` | ``--store`` | ``--synthetic``, with the
    suite's ``--layouts``, ``--seed`` and ``--starts``)."""
    src = ap.add_mutually_exclusive_group(required=True)
    src.add_argument("--run", help="an evaluation's results.json: its trials and config")
    src.add_argument("--store", help="scenario store (every scenario in it)")
    src.add_argument("--synthetic", action="store_true", help="synthetic layouts")
    ap.add_argument("--layouts", type=int, default=30)
    ap.add_argument("--seed", type=int, default=0, help="the suite's seed (not with --run)")
    ap.add_argument("--starts", type=int, default=10)


def trial_sources(
    args: argparse.Namespace, methods: tuple[str, ...]
) -> tuple[list[ScenarioSource], dict[str, Any], dict[tuple[str, int, str], dict[str, Any]]]:
    """``(sources, episode config, recorded trials)`` from the source options.

    With ``--run`` the scenarios, starts, seed and config are the run's (``args.starts``
    and ``args.seed`` are set from it) and the recorded trials are its reached trials of
    ``methods`` by ``(scenario, start index, method)``; otherwise the config is the
    default and nothing is recorded."""
    recorded: dict[tuple[str, int, str], dict[str, Any]] = {}
    config = EpisodeConfig().to_dict()
    sources: list[ScenarioSource]
    if args.run:
        with open(args.run, encoding="utf-8") as fh:
            run = json.load(fh)
        cfg = run["config"]
        sources = [source_from_description(d) for d in cfg["scenarios"]]
        args.starts, args.seed, config = int(cfg["starts"]), int(cfg["seed"]), cfg["episode"]
        for t in run["trials"]:
            if t["method"] in methods and t["reached"]:
                recorded[(t["scenario"], int(t["start_index"]), t["method"])] = t
    elif args.synthetic:
        sources = [SyntheticSource(layout=k, seed=args.seed) for k in range(args.layouts)]
    else:
        ids = [m["id"] for m in list_scenarios(args.store)]
        sources = [StoredSource(str(scenario_dir(args.store, i))) for i in ids]
    return sources, config, recorded


def run_trials(
    measure: Callable[..., dict[str, Any]],
    sources: list[ScenarioSource],
    args: argparse.Namespace,
    methods: tuple[str, str],
    config: dict[str, Any],
) -> list[dict[str, Any]]:
    """``measure(world, cfg, methods, start, seed)`` (see :func:`_trial_job`) for every
    start of every source, on ``args.workers`` processes, with a count on stderr; rows
    in job order."""
    jobs = [(s, j) for s in sources for j in range(args.starts)]
    rows: list[dict[str, Any]] = []
    with ProcessPoolExecutor(args.workers) as pool:
        futures = [
            pool.submit(_trial_job, measure, s, j, methods, config, args.seed) for s, j in jobs
        ]
        for k, f in enumerate(futures, 1):
            rows.append(f.result())
            print(f"\r{k}/{len(jobs)} trials", end="", file=sys.stderr, flush=True)
    print(file=sys.stderr)
    return rows


def parse_pair_arguments(argv: list[str] | None, description: str | None) -> argparse.Namespace:
    """The options of a two-method replay: the trial source, ``--methods A,B`` (parsed
    into ``args.pair``), ``--workers`` and ``--out``."""
    ap = argparse.ArgumentParser(
        description=description, formatter_class=argparse.RawTextHelpFormatter
    )
    add_source_arguments(ap)
    ap.add_argument("--methods", default="ours,gain-lesion", help="A,B (B is compared to A)")
    ap.add_argument("--workers", type=int, default=2)
    ap.add_argument("--out", help="also write the per-trial rows and summary here (JSON)")
    args = ap.parse_args(argv)
    a, b = args.methods.split(",")
    args.pair = (a, b)
    return args


def report_reproduction(
    rows: list[dict[str, Any]],
    recorded: dict[tuple[str, int, str], dict[str, Any]],
    args: argparse.Namespace,
    fields: dict[str, str],
    what: str,
) -> None:
    """Print how far the replayed ``rows`` are from the run's ``recorded`` trials: for
    A and B (columns ``fields`` keys with ``{x}`` = ``a`` / ``b``) against the recorded
    trial's ``fields`` values, over the trials the run recorded (None columns skipped)."""
    if not recorded:
        return
    gaps = []
    for r in rows:
        for x, m in zip(("a", "b"), args.pair, strict=True):
            rec = recorded.get((r["scenario"], r["start_index"], m))
            if rec is None:
                continue
            for column, key in fields.items():
                value = r[column.format(x=x)]
                if value is not None:
                    gaps.append(abs(value - rec[key]))
    print(
        f"{what} against {args.run}: {len(gaps)} compared, "
        f"largest difference {max(gaps, default=float('nan')):.3g}"
    )


def replay_pair(
    argv: list[str] | None, description: str | None, measure: Callable[..., dict[str, Any]]
) -> tuple[
    argparse.Namespace, list[dict[str, Any]], dict[tuple[str, int, str], dict[str, Any]], float
]:
    """A two-method replay's common part: its options (:func:`parse_pair_arguments`),
    its trials (:func:`trial_sources`), ``measure`` run on each (:func:`run_trials`).
    Returns the options, the rows, the run's recorded trials and the wall seconds."""
    args = parse_pair_arguments(argv, description)
    sources, config, recorded = trial_sources(args, args.pair)
    t0 = time.perf_counter()
    rows = run_trials(measure, sources, args, args.pair, config)
    return args, rows, recorded, time.perf_counter() - t0


def write_summary(
    args: argparse.Namespace, summary: dict[str, Any], rows: list[dict[str, Any]]
) -> int:
    """Write ``--out`` (the summary and the per-trial rows, JSON) and print the summary
    as the last stdout line; returns the exit code."""
    if args.out:
        with open(args.out, "w", encoding="utf-8") as fh:
            json.dump({"summary": summary, "rows": rows}, fh, indent=1)
    print(json.dumps(summary))
    return 0


def main(argv: list[str] | None = None) -> int:
    args, rows, recorded, wall = replay_pair(argv, __doc__, measure_pair)
    a, b = args.pair
    report_reproduction(rows, recorded, args, {"len_{x}": "arc_length_mm"}, "stopping lengths (mm)")
    both = [r for r in rows if r["len_a"] is not None and r["len_b"] is not None]
    ratio = sum(r["len_b"] for r in both) / sum(r["len_a"] for r in both)
    summary = {
        "methods": [a, b],
        "trials": len(rows),
        "both_reached": len(both),
        "length_ratio": ratio,
        "at_a_stop": _paired(both, "a_at_a", "b_at_a"),
        "at_b_stop": _paired(both, "a_at_b", "b_at_b"),
        "at_own_stops": _paired(both, "a_at_a", "b_at_b"),
        "wall_seconds": wall,
        "load_average": os.getloadavg(),
    }
    for key, label in (
        ("at_own_stops", f"{b} at its stop − {a} at its stop"),
        ("at_a_stop", f"both at {a}'s stopping length"),
        ("at_b_stop", f"both at {b}'s stopping length"),
    ):
        s = summary[key]
        print(
            f"ΔAUPRC ({label}): {s['diff']:+.3f} [{s['ci_low']:+.3f}, {s['ci_high']:+.3f}], "
            f"{b} higher/lower {s['b_higher']}/{s['b_lower']} of {s['n']}"
        )
    return write_summary(args, summary, rows)


if __name__ == "__main__":
    raise SystemExit(main())
