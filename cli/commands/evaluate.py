"""``anatomap evaluate``: every method over synthetic layouts or stored scenarios."""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

from anatomap.cli.commands._common import add_config_args, config_from_args


def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser(
        "evaluate",
        help="evaluate planners over synthetic or stored scenarios",
        description="Run every method over scenarios × random starts; write results.json, "
        "summary.md and figures to --out.",
    )
    src = p.add_mutually_exclusive_group(required=True)
    src.add_argument("--synthetic", action="store_true", help="use synthetic layouts")
    src.add_argument("--store", metavar="DIR", help="use the scenarios in this store")
    p.add_argument("--layouts", type=int, default=10, help="synthetic layouts (default 10)")
    p.add_argument("--scenarios", nargs="+", metavar="ID", help="only these stored scenario ids")
    p.add_argument("--starts", type=int, default=10, help="random starts per scenario (default 10)")
    p.add_argument("--methods", default="all", help="'all' or a comma-separated list")
    p.add_argument("--out", required=True, metavar="DIR", help="output folder")
    p.add_argument(
        "--workers", type=int, default=None, help="local worker processes (default: cores)"
    )
    p.add_argument(
        "--scheduler", metavar="ADDR", help="Dask scheduler address (e.g. tcp://host:8786)"
    )
    p.add_argument("--seed", type=int, default=0, help="base seed (default 0)")
    p.add_argument("--no-figures", action="store_true", help="skip the PNG figures")
    p.add_argument("--no-progress", action="store_true", help="no progress bar")
    p.add_argument(
        "--baseline",
        metavar="FILE",
        help="gate against this baseline (written by --write-baseline) or results.json: "
        "paired length ratio now/baseline and its 95%% CI per method; exit 1 on a regression",
    )
    p.add_argument(
        "--tolerance",
        type=float,
        default=0.1,
        help="allowed relative regression of the paired length ratio and of AUPRC (default 0.1)",
    )
    p.add_argument(
        "--write-baseline",
        metavar="FILE",
        help="also write the regression-gate baseline of this run to FILE (config, summary "
        "and per trial: method, scenario, start_index, seed, reached, arc_length_mm, auprc)",
    )
    add_config_args(p)
    p.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    from anatomap.planner.errors import ConfigError
    from anatomap.planner.evaluation import (
        StoredSource,
        SyntheticSource,
        baseline_document,
        compare_to_baseline,
        make_executor,
        parse_methods,
        run_evaluation,
        write_json_atomic,
    )
    from anatomap.planner.evaluation.report import format_summary
    from anatomap.planner.scenario import list_scenarios, scenario_dir

    config = config_from_args(args)
    methods = parse_methods(args.methods)
    sources: list[SyntheticSource | StoredSource]
    if args.synthetic:
        if args.layouts < 1:
            raise ConfigError(f"--layouts must be >= 1, got {args.layouts}")
        sources = [SyntheticSource(layout=k, seed=args.seed) for k in range(args.layouts)]
    else:
        store = Path(args.store)
        if not store.is_dir():
            raise ConfigError(f"--store {store}: no such directory")
        ids = [m["id"] for m in list_scenarios(store)]
        if args.scenarios:
            missing = sorted(set(args.scenarios) - set(ids))
            if missing:
                raise ConfigError(f"--scenarios: not in {store}: {', '.join(missing)}")
            ids = [i for i in ids if i in set(args.scenarios)]
        if not ids:
            raise ConfigError(f"--store {store}: no scenarios (ingest some with `anatomap ingest`)")
        sources = [StoredSource(str(scenario_dir(store, i))) for i in ids]
    baseline = None
    if args.baseline:
        try:
            baseline = json.loads(Path(args.baseline).read_text())
        except OSError as exc:
            raise ConfigError(f"--baseline {args.baseline}: cannot read ({exc.strerror})") from exc
        except ValueError as exc:
            raise ConfigError(f"--baseline {args.baseline}: not valid JSON ({exc})") from exc
        if not isinstance(baseline, dict) or not isinstance(baseline.get("trials"), list):
            raise ConfigError(
                f"--baseline {args.baseline}: not a baseline or results.json (no 'trials' "
                "list); write one with --write-baseline"
            )
    executor = make_executor(args.workers, args.scheduler)
    try:
        doc = run_evaluation(
            sources,
            methods,
            args.starts,
            args.out,
            config=config,
            seed=args.seed,
            executor=executor,
            progress=not args.no_progress and sys.stderr.isatty(),
            figures=not args.no_figures,
            extra_config={"command": "anatomap " + " ".join(sys.argv[1:])},
        )
    finally:
        if executor is not None:
            executor.shutdown()
    print(format_summary(doc))
    print(f"results in {Path(args.out).resolve()}")
    if args.write_baseline:
        write_json_atomic(args.write_baseline, baseline_document(doc))
        print(f"baseline written to {Path(args.write_baseline).resolve()}")
    if baseline is not None:
        gate = compare_to_baseline(
            doc, baseline, args.tolerance, name=f"--baseline {args.baseline}"
        )
        print(f"regression gate against {args.baseline} (tolerance {args.tolerance:g}):")
        for key, old, new in gate.config_differences:
            print(f"  config differs: {key}: baseline {old!r}, now {new!r}")
        for line in gate.lines:
            print("  " + line)
        if not gate.ok:
            print("regression gate FAILED:", file=sys.stderr)
            for line in gate.problems:
                print("  " + line, file=sys.stderr)
            return 1
        print(f"regression gate passed (tolerance {args.tolerance:g})")
    return 0
