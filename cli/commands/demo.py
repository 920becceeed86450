"""``anatomap demo``: phantoms → ingest → evaluate every method → report, in one folder.

Writes three LiTS-format phantom CT/segmentation pairs, ingests them into a scenario
store (meshes, workspaces, tumors), runs every planning method from a few random starts
on each, and writes the evaluation report (``results.json``, ``summary.md``, figures)::

    <out>/phantoms/     volume-N.nii, segmentation-N.nii
    <out>/scenarios/    the scenario store
    <out>/report/       results.json, summary.md, figures

Running it again reuses the stored scenarios (ingestion is idempotent).
"""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path
from typing import Any

from anatomap.cli.commands._common import add_config_args, config_from_args

__all__ = ["main", "register", "run"]


def register(subparsers: Any) -> None:
    parser = subparsers.add_parser(
        "demo",
        help="phantoms → ingest → evaluate all methods → report",
        description=__doc__,
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    parser.add_argument(
        "--out", default="anatomap-demo", help="output folder (default ./anatomap-demo)"
    )
    parser.add_argument("--count", type=int, default=3, help="phantoms (default 3)")
    parser.add_argument(
        "--starts", type=int, default=3, help="random starts per scenario (default 3)"
    )
    parser.add_argument("--methods", default="all", help="'all' or a comma-separated list")
    parser.add_argument(
        "--seed", type=int, default=0, help="seed of phantoms and starts (default 0)"
    )
    parser.add_argument(
        "--workers", type=int, default=None, help="worker processes (default: cores)"
    )
    parser.add_argument("--no-figures", action="store_true", help="skip the PNG figures")
    parser.add_argument("--no-progress", action="store_true", help="no progress bars")
    parser.add_argument(
        "--max-iterations",
        type=int,
        default=100,
        help="per-episode iteration cap (default 100; episodes that reach the target on "
        "these phantoms need far fewer, and a stuck one would otherwise run to 400)",
    )
    add_config_args(parser)
    parser.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    import os
    from concurrent.futures import ProcessPoolExecutor

    from anatomap.pipeline.batch import ingest_many
    from anatomap.pipeline.phantoms import write_phantoms
    from anatomap.planner.config import EpisodeConfig
    from anatomap.planner.errors import ConfigError
    from anatomap.planner.evaluation import StoredSource, parse_methods, run_evaluation
    from anatomap.planner.evaluation.report import format_summary

    if args.count < 1 or args.starts < 1:
        raise ConfigError("--count and --starts must be at least 1")
    methods = parse_methods(args.methods)
    config = config_from_args(args)
    if not any(item.startswith("stop.max_iterations=") for item in args.set or []):
        config = EpisodeConfig.from_dict(
            {
                **config.to_dict(),
                "stop": {**config.to_dict()["stop"], "max_iterations": args.max_iterations},
            }
        )
    out = Path(args.out).resolve()
    progress = not args.no_progress and sys.stderr.isatty()
    t0 = time.perf_counter()

    def step(msg: str) -> None:
        print(f"[{time.perf_counter() - t0:6.1f} s] {msg}", flush=True)

    step(f"writing {args.count} LiTS-format phantoms to {out / 'phantoms'}")
    pairs = write_phantoms(out / "phantoms", args.count, args.seed, n_tumors=(2, 5))
    workers = args.workers or os.cpu_count() or 1
    with ProcessPoolExecutor(max_workers=workers) as executor:
        step(f"ingesting into {out / 'scenarios'}")
        report = ingest_many(pairs, out / "scenarios", executor=executor, progress=progress)
        print(report.table())
        if not report.ok:
            for o in report.failed:
                print(f"{o.case_id}: {o.error}", file=sys.stderr)
            return 1
        sources = [
            StoredSource(str(out / "scenarios" / str(o.scenario_id))) for o in report.outcomes
        ]
        step(f"evaluating {len(methods)} methods × {len(sources)} scenarios × {args.starts} starts")
        doc = run_evaluation(
            sources,
            methods,
            args.starts,
            out / "report",
            config=config,
            seed=args.seed,
            executor=executor,
            progress=progress,
            figures=not args.no_figures,
            extra_config={"command": "anatomap demo", "phantom_seed": args.seed},
        )
    print(format_summary(doc))
    step("done")
    print(f"report: {out / 'report'}")
    return 0


def main(argv: list[str] | None = None) -> int:
    """``python -m anatomap.cli.commands.demo``: this command alone."""
    from anatomap.planner.errors import AnatomapError

    parser = argparse.ArgumentParser(prog="anatomap-demo")
    register(parser.add_subparsers(dest="command", required=True))
    args = parser.parse_args(["demo", *(argv if argv is not None else sys.argv[1:])])
    try:
        return int(args.func(args) or 0)
    except AnatomapError as exc:
        print(f"anatomap demo: error: {exc}", file=sys.stderr)
        return 2


if __name__ == "__main__":
    raise SystemExit(main())
