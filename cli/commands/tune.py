"""``anatomap tune``: the paper's grid search over λ and the replanning threshold, with
paired statistics over the same trials in every cell."""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

from anatomap.cli.commands._common import add_config_args, config_from_args


def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser(
        "tune",
        help="grid search over λ and the replanning threshold (paired over the same trials)",
        description="Run a method for every (λ, replanning threshold) pair on the same "
        "trials (one scenario, or --layouts N synthetic ones) and print the table, best "
        "first, with paired ratios and 95 % CIs over the trials reached (the paper tuned "
        "both this way). λ is planner.lam; "
        "the threshold goes to the field the method reads: planner.replan_mm (ours, "
        "straight-line, astar-distance, dijkstra-ei, oracle) or methods.<method>.replan_mm "
        "(boustrophedon, gain-rate, gain-lookahead, gain-hideable, gain-lesion). ours-noreplan "
        "never "
        "replans: only λ is tuned, and --thresholds-mm is refused.",
    )
    src = p.add_mutually_exclusive_group()
    src.add_argument("--layout", type=int, default=0, help="synthetic layout (default 0)")
    src.add_argument(
        "--layouts",
        type=int,
        metavar="N",
        help="synthetic layouts 0..N-1 drawn with --seed (tune on development seeds, "
        "not the benchmark's seed 0)",
    )
    src.add_argument("--scenario", metavar="DIR", help="a stored scenario directory")
    p.add_argument(
        "--lambdas",
        type=float,
        nargs="+",
        default=None,
        help="λ values (planner.lam; default 0 10 100 1000 7000 70000)",
    )
    p.add_argument(
        "--thresholds-mm",
        type=float,
        nargs="+",
        default=None,
        help="replanning thresholds in mm, set on the method's own replanning field "
        "(default 20 40 60 100 150; none for ours-noreplan, which refuses them)",
    )
    p.add_argument("--starts", type=int, default=5)
    p.add_argument("--method", default="ours")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--workers", type=int, default=None)
    p.add_argument("--scheduler", metavar="ADDR")
    p.add_argument(
        "--baselines",
        default="",
        help="comma-separated methods also run at each threshold (e.g. "
        "astar-distance,dijkstra-ei): the ablations the rows are paired against",
    )
    p.add_argument("--out", metavar="FILE", help="also write the rows and trials as JSON here")
    p.add_argument("--figure", metavar="PNG", help="draw arc length against λ here")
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
    from anatomap.planner.evaluation.tuning import (
        DEFAULT_LAMBDAS,
        default_thresholds,
        format_table,
        grid_field,
        grid_search,
    )

    config = config_from_args(args)
    (method,) = parse_methods(args.method)
    lambdas = args.lambdas if args.lambdas is not None else list(DEFAULT_LAMBDAS)
    if args.thresholds_mm is not None:
        thresholds = args.thresholds_mm
    else:
        thresholds = list(default_thresholds(method))
    field = grid_field(method, thresholds)
    sources: list[SyntheticSource | StoredSource]
    if args.scenario:
        sources = [StoredSource(args.scenario)]
    elif args.layouts:
        sources = [SyntheticSource(k, args.seed) for k in range(args.layouts)]
    else:
        sources = [SyntheticSource(args.layout, args.seed)]
    baselines = parse_methods(args.baselines) if args.baselines else []
    trials: list[dict] = []
    executor = make_executor(args.workers, args.scheduler)
    try:
        rows = grid_search(
            sources,
            lambdas,
            thresholds,
            starts=args.starts,
            method=method,
            config=config,
            seed=args.seed,
            executor=executor,
            progress=sys.stderr.isatty(),
            baselines=baselines,
            trials_out=trials,
        )
    finally:
        if executor is not None:
            executor.shutdown()
    where = sources[0].key if len(sources) == 1 else f"{len(sources)} scenarios"
    print(f"grid search of {method} on {where}, {args.starts} starts each")
    if field is None:
        print(f"λ → planner.lam; {method}'s replanning threshold is not tuned\n")
    else:
        print(f"λ → planner.lam, threshold → {'.'.join(field)}\n")
    print(format_table(rows))
    if args.out:
        doc = {
            "scenarios": [s.key for s in sources],
            "method": method,
            "starts": args.starts,
            "seed": args.seed,
            "replan_field": ".".join(field) if field is not None else None,
            "config": config.to_dict(),
            "rows": rows,
            "trials": trials,
        }
        write_json_atomic(Path(args.out), doc)
    if args.figure:
        from anatomap.planner.evaluation.tuning import write_lambda_figure

        print(f"wrote {write_lambda_figure(rows, args.figure, method)}")
    return 0
