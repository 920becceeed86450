"""``anatomap evaluate``: every method over synthetic layouts, stored scenarios or a suite.

Suites (``--suite NAME``) fix the scenarios, starts and seed of a benchmark, so one
command reproduces it; ``--methods``, ``--workers``, ``--out`` and ``--set`` still apply:

===============  ==========================================================================
suite            scenarios
===============  ==========================================================================
synthetic-large  30 synthetic layouts (layout seed 0: layouts 0-29) × 10 starts, seed 0
synthetic-dev    the same drawn with seed 1 (for developing and tuning)
phantoms         12 varied LiTS-format phantoms (``anatomap phantoms --varied --seed 10``),
                 ingested through the pipeline, × 10 starts, seed 10
phantoms-dev     the same with seed 11
phantoms-large   30 varied phantoms drawn with seed 10 × 10 starts, seed 10: ``phantoms``'
                 12 (phantom N comes from ``(seed, N)``, so their 120 trials are the
                 same) and 18 more, for a ranking that rests on more than 12 organs
===============  ==========================================================================

The benchmark suites' seeds (0 and 10) are for reporting only: develop and tune on the
``-dev`` twins. A phantom suite writes its phantoms to ``OUT/suite-NAME/phantoms`` and
ingests them into ``OUT/suite-NAME/store`` (or ``--store DIR``; finished cases are
skipped, so a store is reused). ``--starts`` and ``--layouts`` (the number of layouts or
phantoms) may shrink a suite for a smoke run; the summary then says so.
"""

from __future__ import annotations

import argparse
import json
import sys
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Any

from anatomap.cli.commands._common import add_config_args, config_from_args

__all__ = ["SUITES", "Suite", "register", "run"]


@dataclass(frozen=True)
class Suite:
    """A benchmark: ``count`` synthetic layouts or varied phantoms × ``starts``, ``seed``
    (layouts and phantoms are drawn with it, and it seeds the trials)."""

    name: str
    kind: str  # "synthetic" | "phantoms"
    count: int
    starts: int
    seed: int
    dev_twin_of: str | None = None


SUITES = {
    s.name: s
    for s in (
        Suite("synthetic-large", "synthetic", 30, 10, 0),
        Suite("synthetic-dev", "synthetic", 30, 10, 1, dev_twin_of="synthetic-large"),
        Suite("phantoms", "phantoms", 12, 10, 10),
        Suite("phantoms-dev", "phantoms", 12, 10, 11, dev_twin_of="phantoms"),
        Suite("phantoms-large", "phantoms", 30, 10, 10),
    )
}


def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser(
        "evaluate",
        help="evaluate planners over synthetic or stored scenarios",
        description="Run every method over scenarios × random starts; write results.json, "
        "summary.md and figures to --out.",
    )
    src = p.add_mutually_exclusive_group()
    src.add_argument("--synthetic", action="store_true", help="use synthetic layouts")
    src.add_argument(
        "--store",
        metavar="DIR",
        help="use the scenarios in this store (with a phantom --suite: ingest into it)",
    )
    p.add_argument(
        "--suite",
        choices=sorted(SUITES),
        help="a benchmark suite: synthetic-large, phantoms, phantoms-large, or the -dev "
        "twins (see --help)",
    )
    p.add_argument(
        "--layouts",
        type=int,
        default=None,
        help="synthetic layouts (default 10), or a suite's layouts/phantoms (smoke runs)",
    )
    p.add_argument("--scenarios", nargs="+", metavar="ID", help="only these stored scenario ids")
    p.add_argument(
        "--starts", type=int, default=None, help="random starts per scenario (default 10)"
    )
    p.add_argument("--methods", default="all", help="'all' or a comma-separated list")
    p.add_argument("--out", required=True, metavar="DIR", help="output folder")
    p.add_argument(
        "--workers", type=int, default=None, help="local worker processes (default: cores)"
    )
    p.add_argument(
        "--scheduler", metavar="ADDR", help="Dask scheduler address (e.g. tcp://host:8786)"
    )
    p.add_argument("--seed", type=int, default=None, help="base seed (default 0)")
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
    p.add_argument(
        "--prior",
        choices=["none", "ct"],
        help="a pre-operative CT prior in the map (sets prior.source; its settings are the "
        "prior section, e.g. --set prior.registration_sigma_mm=5)",
    )
    p.epilog = "suites: " + "; ".join(
        f"{s.name}: {s.count} {s.kind} × {s.starts} starts, seed {s.seed}" for s in SUITES.values()
    )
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
    from anatomap.planner.evaluation.stats import has_setting
    from anatomap.planner.scenario import list_scenarios, scenario_dir

    config = config_from_args(args)
    if args.prior:
        config = config.replace(prior={"source": args.prior})
    methods = parse_methods(args.methods)
    sources: list[SyntheticSource | StoredSource]
    extra: dict[str, Any] = {"command": "anatomap " + " ".join(sys.argv[1:])}
    if args.suite:
        suite = SUITES[args.suite]
        if args.seed is not None:
            raise ConfigError(
                f"--seed: suite {suite.name} fixes its seed ({suite.seed}); develop on a -dev "
                "twin instead of changing it"
            )
        if args.synthetic or args.scenarios or (args.store and suite.kind == "synthetic"):
            raise ConfigError(
                f"--suite {suite.name} sets the scenarios: not with --synthetic, --scenarios"
                + (" or --store" if suite.kind == "synthetic" else "")
            )
        count = suite.count if args.layouts is None else args.layouts
        starts = suite.starts if args.starts is None else args.starts
        seed = suite.seed
        if count < 1:
            raise ConfigError(f"--layouts must be >= 1, got {count}")
        changed = {
            k: v
            for k, v, d in (("count", count, suite.count), ("starts", starts, suite.starts))
            if v != d
        }
        extra.update(suite=suite.name, suite_definition=asdict(suite), suite_changed=changed)
        if suite.kind == "synthetic":
            sources = [SyntheticSource(layout=k, seed=seed) for k in range(count)]
        else:
            sources = _phantom_suite(suite, count, args, extra)
    elif args.synthetic:
        layouts = 10 if args.layouts is None else args.layouts
        starts, seed = (10 if args.starts is None else args.starts), args.seed or 0
        if layouts < 1:
            raise ConfigError(f"--layouts must be >= 1, got {layouts}")
        sources = [SyntheticSource(layout=k, seed=seed) for k in range(layouts)]
    elif args.store:
        starts, seed = (10 if args.starts is None else args.starts), args.seed or 0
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
    else:
        raise ConfigError("one of --synthetic, --store or --suite is required")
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
            starts,
            args.out,
            config=config,
            seed=seed,
            executor=executor,
            progress=not args.no_progress and sys.stderr.isatty(),
            figures=not args.no_figures,
            extra_config=extra,
        )
    finally:
        if executor is not None:
            executor.shutdown()
    print(format_summary(doc))
    print(f"results in {Path(args.out).resolve()}")
    if args.write_baseline:
        write_json_atomic(args.write_baseline, baseline_document(doc), indent=1)
        print(f"baseline written to {Path(args.write_baseline).resolve()}")
    if baseline is not None:
        gate = compare_to_baseline(
            doc, baseline, args.tolerance, name=f"--baseline {args.baseline}"
        )
        print(f"regression gate against {args.baseline} (tolerance {args.tolerance:g}):")
        base_config = baseline.get("config", {})
        added = []
        for key, old, new in gate.config_differences:
            if old is None and not has_setting(base_config, key):
                added.append(key)  # a setting the baseline predates, at its value here
            else:
                print(f"  config differs: {key}: baseline {old!r}, now {new!r}")
        if added:
            print(f"  settings added since the baseline ({len(added)}): {', '.join(added)}")
        for line in gate.lines:
            print("  " + line)
        if not gate.ok:
            print("regression gate FAILED:", file=sys.stderr)
            for line in gate.problems:
                print("  " + line, file=sys.stderr)
            return 1
        print(f"regression gate passed (tolerance {args.tolerance:g})")
    return 0


def _phantom_suite(
    suite: Suite, count: int, args: argparse.Namespace, extra: dict[str, Any]
) -> list[Any]:
    """Write the suite's varied phantoms, ingest them through the pipeline (as
    ``anatomap ingest`` does) and return the stored scenarios, in phantom order."""
    from anatomap.pipeline.batch import ingest_many
    from anatomap.pipeline.discovery import explicit_case
    from anatomap.pipeline.ingest import IngestParams
    from anatomap.pipeline.phantoms import VARIED, write_phantoms
    from anatomap.planner.errors import ConfigError
    from anatomap.planner.evaluation import StoredSource
    from anatomap.planner.scenario import scenario_dir

    work = Path(args.out) / f"suite-{suite.name}"
    ph_dir = work / "phantoms"
    store = Path(args.store) if args.store else work / "store"
    print(f"suite {suite.name}: writing {count} varied phantoms (seed {suite.seed}) to {ph_dir}")
    pairs = write_phantoms(ph_dir, count, suite.seed, variation=VARIED)
    cases = [explicit_case(vol, seg) for vol, seg in pairs]  # lits-N, as a LiTS folder gives
    report = ingest_many(
        cases,
        store,
        workers=args.workers,
        params=IngestParams(),
        progress=not args.no_progress and sys.stderr.isatty(),
    )
    if report.failed:
        lines = "; ".join(f"{o.case_id}: {o.error}" for o in report.failed)
        raise ConfigError(f"suite {suite.name}: ingest into {store} failed for {lines}")
    print(
        f"suite {suite.name}: {report.count('ingested')} ingested, "
        f"{report.count('skipped')} already in {store} ({report.seconds:.0f} s)"
    )
    extra.update(suite_phantoms=str(ph_dir), suite_store=str(store))
    ids = [o.scenario_id for o in report.outcomes]
    return [StoredSource(str(scenario_dir(store, i))) for i in ids if i is not None]
