"""``anatomap summarize RUN``: re-render a finished run's summary from its trials.

Reads ``RUN/results.json`` (or the file itself), recomputes its ``summary`` with the
statistics of this version (for example the CIs over scenarios, which older runs lack)
and rewrites ``results.json``, ``summary.md`` and ``report.html`` beside it, each
atomically. The trials, the config and the wall time are kept as they are; nothing is
re-run, so the trials' numbers cannot change. ``--out DIR`` writes the three files to
another folder instead, leaving the run untouched.
"""

from __future__ import annotations

import argparse
from pathlib import Path
from typing import Any

__all__ = ["register", "run"]


def register(sub: Any) -> None:
    p = sub.add_parser(
        "summarize",
        help="re-render a run's summary.md, report.html and summary from its trials",
        description=__doc__,
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    p.add_argument("run", metavar="RUN", help="an evaluation's folder or its results.json")
    p.add_argument("--out", default=None, help="write the files here instead of beside the results")
    p.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    from anatomap.cli.commands.compare import load_results
    from anatomap.planner.errors import ConfigError
    from anatomap.planner.evaluation import summarize
    from anatomap.planner.evaluation.sweep import write_run

    src = Path(args.run)
    path = src / "results.json" if src.is_dir() else src
    doc = load_results(str(path))
    config = doc.get("config")
    methods = config.get("methods") if isinstance(config, dict) else None
    if not isinstance(methods, list) or not all(isinstance(m, str) for m in methods):
        methods = list(dict.fromkeys(str(t["method"]) for t in doc["trials"]))
    missing = sorted({str(t["method"]) for t in doc["trials"]} - set(methods))
    if missing:
        raise ConfigError(f"{path}: trials of methods its config does not list: {missing}")
    doc["summary"] = summarize(doc["trials"], methods)
    written = write_run(Path(args.out) if args.out else path.parent, doc)
    print("wrote " + ", ".join(str(p) for p in written))
    return 0
