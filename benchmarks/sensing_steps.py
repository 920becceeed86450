"""Step independence (issue 11): runs at several ``planner.step_mm`` against the reference.

For each method and run: mean arc length over reached trials and mean AUPRC, each with
its bootstrap 95 % CI, whether that mean lies inside the reference run's CI, and the
paired ratio of sums run / reference with its CI (``anatomap compare``'s statistic).
Prints a Markdown table::

    python benchmarks/sensing_steps.py --ref 2=runs/step2 1=runs/step1 4=runs/step4
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path
from typing import Any

from anatomap.planner.evaluation import stats


def _load(d: str) -> list[dict[str, Any]]:
    trials: list[dict[str, Any]] = json.loads((Path(d) / "results.json").read_text())["trials"]
    return trials


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("runs", nargs="+", metavar="STEP=DIR")
    ap.add_argument("--ref", required=True, metavar="STEP=DIR")
    args = ap.parse_args()
    ref_step, ref_dir = args.ref.split("=", 1)
    ref = _load(ref_dir)
    methods = list(dict.fromkeys(t["method"] for t in ref))
    print(
        "| method | step (mm) | reached | arc length mean (cm) [95% CI] | in ref CI | "
        "AUPRC [95% CI] | in ref CI | paired ratio to ref [95% CI] |"
    )
    print("|---|---|---|---|---|---|---|---|")
    for m in methods:
        r_arc = stats.mean_ci(t["arc_length_mm"] for t in ref if t["method"] == m and t["reached"])
        r_au = stats.mean_ci(t["auprc"] for t in ref if t["method"] == m)
        for item in [args.ref, *args.runs]:
            step, d = item.split("=", 1)
            ts = _load(d)
            mine = [t for t in ts if t["method"] == m]
            arc = stats.mean_ci(t["arc_length_mm"] for t in mine if t["reached"])
            au = stats.mean_ci(t["auprc"] for t in mine)
            p = stats.paired_stats(
                stats.pair_up(stats.index_trials(ts, m), stats.index_trials(ref, m))
            )
            in_arc = r_arc["ci_low"] <= arc["mean"] <= r_arc["ci_high"]
            in_au = r_au["ci_low"] <= au["mean"] <= r_au["ci_high"]
            print(
                f"| {m} | {step}{' (ref)' if step == ref_step else ''} | "
                f"{sum(t['reached'] for t in mine)}/{len(mine)} | "
                f"{arc['mean'] / 10:.1f} [{arc['ci_low'] / 10:.1f}, {arc['ci_high'] / 10:.1f}] | "
                f"{'yes' if in_arc else 'NO'} | {au['mean']:.3f} [{au['ci_low']:.3f}, "
                f"{au['ci_high']:.3f}] | {'yes' if in_au else 'NO'} | "
                f"{p['ratio']:.3f} [{p['ci_low']:.3f}, {p['ci_high']:.3f}] |"
            )
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
