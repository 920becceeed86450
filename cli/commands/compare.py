"""``anatomap compare A/results.json B/results.json``: run B against run A, paired.

Trials are paired across the two runs by ``(method, scenario, start_index, seed)``. Per
method in both runs: the ratio of sums B / A over the trials reached in both (< 1: B is
shorter), its bootstrap 95 % CI, wins / losses / ties of B, the reached counts in each
run, the AUPRC difference B − A with its CI and a verdict (B shorter / longer / not
separated, from the CI against 1). Each CI is shown twice: over trials (do the runs
differ on these scenarios?) and over scenarios (scenarios resampled, each with all its
trials: what to expect on new scenarios of the same kind), with the verdict of each.
Settings that differ between the two runs' configs are listed first. Either file may also
be a regression-gate baseline (``--write-baseline``).
"""

from __future__ import annotations

import argparse
import json
import math
from pathlib import Path
from typing import Any

__all__ = ["load_results", "register", "run"]

_TRIAL_FIELDS = ("method", "scenario", "start_index", "seed", "reached", "arc_length_mm")


def register(sub: Any) -> None:
    p = sub.add_parser(
        "compare",
        help="compare two evaluation runs trial by trial (paired ratios with CIs)",
        description=__doc__,
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    p.add_argument("a", metavar="A", help="results.json of the first run (the reference)")
    p.add_argument("b", metavar="B", help="results.json of the second run")
    p.add_argument(
        "--methods", default=None, help="comma-separated methods (default: those in both runs)"
    )
    p.add_argument("--json", action="store_true", help="print the comparison as JSON")
    p.set_defaults(func=run)


def load_results(path: str) -> dict[str, Any]:
    """Read a results.json (or baseline) and check it has trial records; errors name it."""
    from anatomap.planner.errors import ConfigError

    p = Path(path)
    try:
        text = p.read_text()
    except FileNotFoundError:
        raise ConfigError(f"{p}: no such file") from None
    except IsADirectoryError:
        raise ConfigError(f"{p}: is a directory (give its results.json)") from None
    except OSError as exc:
        raise ConfigError(f"{p}: cannot read ({exc.strerror})") from None
    try:
        doc = json.loads(text)
    except ValueError as exc:
        raise ConfigError(f"{p}: not valid JSON ({exc})") from None
    if not isinstance(doc, dict) or not isinstance(doc.get("trials"), list):
        raise ConfigError(f"{p}: not a results.json (no 'trials' list)")
    for k, t in enumerate(doc["trials"]):
        missing = [f for f in _TRIAL_FIELDS if not isinstance(t, dict) or f not in t]
        if missing:
            raise ConfigError(f"{p}: trial {k} lacks {', '.join(missing)}")
    if not doc["trials"]:
        raise ConfigError(f"{p}: no trials")
    return doc


def _f(x: float, digits: int = 3, sign: str = "") -> str:
    return "—" if x is None or not math.isfinite(x) else f"{x:{sign}.{digits}f}"


def _verdict(v: str) -> str:
    return {"shorter": "B shorter", "longer": "B longer"}.get(v, "not separated")


def run(args: argparse.Namespace) -> int:
    from anatomap.planner.errors import ConfigError
    from anatomap.planner.evaluation.stats import compare_runs, config_differences

    a, b = load_results(args.a), load_results(args.b)
    methods = None
    if args.methods:
        methods = [m.strip() for m in args.methods.split(",") if m.strip()]
        have = {t["method"] for t in a["trials"]} & {t["method"] for t in b["trials"]}
        bad = [m for m in methods if m not in have]
        if bad:
            raise ConfigError(f"--methods: not in both {args.a} and {args.b}: {', '.join(bad)}")
    rows = compare_runs(a["trials"], b["trials"], methods, a_name=args.a, b_name=args.b)
    diffs = config_differences(a.get("config", {}), b.get("config", {}))
    if args.json:
        out = {
            "a": str(args.a),
            "b": str(args.b),
            "config_differences": [{"key": k, "a": va, "b": vb} for k, va, vb in diffs],
            "methods": {
                m: {
                    **r,
                    "verdict": _verdict(r["verdict"]),
                    "verdict_scenarios": _verdict(r["verdict_scenarios"]),
                }
                for m, r in rows.items()
            },
        }
        print(json.dumps(out, indent=1, allow_nan=True))
        return 0
    print(f"A: {args.a}\nB: {args.b}")
    if diffs:
        print("configs differ:")
        for k, va, vb in diffs:
            print(f"  {k}: A {va!r}, B {vb!r}")
    else:
        print("configs: same settings")
    print()
    print(
        "| method | common trials | reached A | reached B | pairs | scenarios | "
        "ratio B/A [95% CI] | CI over scenarios | W/L/T (B) | ΔAUPRC B−A [95% CI] | "
        "ΔAUPRC CI over scenarios | verdict | verdict over scenarios |"
    )
    print("|---|---|---|---|---|---|---|---|---|---|---|---|---|")
    for m, r in rows.items():
        print(
            f"| {m} | {r['common']} | {r['reached_a']} | {r['reached_b']} | {r['n_pairs']} | "
            f"{r['n_scenarios']} | "
            f"{_f(r['ratio'])} [{_f(r['ci_low'])}, {_f(r['ci_high'])}] | "
            f"[{_f(r['ci_scenario_low'])}, {_f(r['ci_scenario_high'])}] | "
            f"{r['wins']}/{r['losses']}/{r['ties']} | {_f(r['auprc_diff'], 3, '+')} "
            f"[{_f(r['auprc_diff_ci_low'])}, {_f(r['auprc_diff_ci_high'])}] | "
            f"[{_f(r['auprc_diff_ci_scenario_low'])}, {_f(r['auprc_diff_ci_scenario_high'])}] | "
            f"{_verdict(r['verdict'])} | {_verdict(r['verdict_scenarios'])} |"
        )
    only = sorted(
        ({t["method"] for t in a["trials"]} ^ {t["method"] for t in b["trials"]}) - set(rows)
    )
    print()
    print(
        "Ratio: Σ arc length in B / Σ in A over the trials reached in both (< 1: B shorter), "
        "paired bootstrap 95% CI over trials (do the runs differ on these scenarios?); "
        "CI over scenarios: scenarios resampled, each with all its pairs (what to expect "
        "on new scenarios of the same kind); scenarios: those with a pair reached in both; "
        "W/L/T: trials where B was shorter / longer / equal; reached counts over the "
        "common trials."
    )
    if only:
        print(f"in one run only (not compared): {', '.join(only)}")
    return 0
