"""``anatomap tune``: the paper's grid search over λ and the replanning threshold."""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

from anatomap.cli.commands._common import add_config_args, config_from_args


def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser(
        "tune",
        help="grid search over λ and the replanning threshold on one scenario",
        description="Run a method for every (λ, replanning threshold) pair on one scenario "
        "and print the table, best first (the paper tuned both this way).",
    )
    src = p.add_mutually_exclusive_group()
    src.add_argument("--layout", type=int, default=0, help="synthetic layout (default 0)")
    src.add_argument("--scenario", metavar="DIR", help="a stored scenario directory")
    p.add_argument("--lambdas", type=float, nargs="+", default=[0, 10, 100, 1000, 7000, 70000])
    p.add_argument("--thresholds-mm", type=float, nargs="+", default=[20, 40, 60, 100, 150])
    p.add_argument("--starts", type=int, default=5)
    p.add_argument("--method", default="ours")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--workers", type=int, default=None)
    p.add_argument("--scheduler", metavar="ADDR")
    p.add_argument("--out", metavar="FILE", help="also write the rows as JSON here")
    add_config_args(p)
    p.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    from anatomap.planner.evaluation import (
        StoredSource,
        SyntheticSource,
        make_executor,
        parse_methods,
        write_json_atomic,
    )
    from anatomap.planner.evaluation.tuning import format_table, grid_search

    config = config_from_args(args)
    (method,) = parse_methods(args.method)
    source: SyntheticSource | StoredSource = (
        StoredSource(args.scenario) if args.scenario else SyntheticSource(args.layout, args.seed)
    )
    executor = make_executor(args.workers, args.scheduler)
    try:
        rows = grid_search(
            source,
            args.lambdas,
            args.thresholds_mm,
            starts=args.starts,
            method=method,
            config=config,
            seed=args.seed,
            executor=executor,
            progress=sys.stderr.isatty(),
        )
    finally:
        if executor is not None:
            executor.shutdown()
    print(f"grid search of {method} on {source.key}, {args.starts} starts each\n")
    print(format_table(rows))
    if args.out:
        write_json_atomic(Path(args.out), {"scenario": source.key, "method": method, "rows": rows})
    return 0
