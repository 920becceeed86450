"""Curves of a CT prior's registration error σ (issue 11): arc length and lesion found rate.

Reads the results.json of one ``anatomap evaluate --prior ct --set
prior.registration_sigma_mm=σ`` run per σ (and optionally a run without a prior), keeps
the trials with ``start_index < --starts`` so every σ covers the same trials, and writes
``sigma_arc_length.png``, ``sigma_found_rate.png`` and ``sigma_curves.json`` to --out::

    python benchmarks/sensing_curves.py --out docs/results/sensing \\
        --none runs/step2 0=runs/sigma0 2=runs/sigma2 5=runs/prior5 10=runs/sigma10 ...
"""

from __future__ import annotations

import argparse
import json
import math
from pathlib import Path
from typing import Any

import numpy as np

from anatomap.planner.evaluation.lesions import lesion_summary
from anatomap.planner.storage import atomic_write_json


def _trials(run: Path, starts: int) -> list[dict[str, Any]]:
    doc = json.loads((run / "results.json").read_text())
    return [t for t in doc["trials"] if int(t["start_index"]) < starts]


def _figures(trials: list[dict[str, Any]], method: str) -> dict[str, Any]:
    ts = [t for t in trials if t["method"] == method]
    arcs = [t["arc_length_mm"] for t in ts if t["reached"]]
    les = lesion_summary(ts)
    return {
        "trials": len(ts),
        "reached": len(arcs),
        "arc_mean_cm": float(np.mean(arcs)) / 10 if arcs else math.nan,
        "found_all": les["all"],
        "found_ge_8mm": les["ge_8mm"],
        "found_prior_missed": les["prior_missed"],
    }


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("runs", nargs="+", metavar="SIGMA=DIR")
    ap.add_argument("--none", metavar="DIR", help="the same trials without a prior")
    ap.add_argument("--methods", default="gain-lookahead,oracle")
    ap.add_argument("--starts", type=int, default=1)
    ap.add_argument("--out", required=True)
    args = ap.parse_args()
    methods = args.methods.split(",")
    sigmas, table = [], {}
    for item in args.runs:
        s, d = item.split("=", 1)
        trials = _trials(Path(d), args.starts)
        sigmas.append(float(s))
        table[s] = {m: _figures(trials, m) for m in methods}
    none = None
    if args.none:
        trials = _trials(Path(args.none), args.starts)
        none = {m: _figures(trials, m) for m in methods if any(t["method"] == m for t in trials)}
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    atomic_write_json(out / "sigma_curves.json", {"by_sigma": table, "no_prior": none})

    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    order = np.argsort(sigmas)
    xs = np.asarray(sigmas)[order]
    keys = [list(table)[k] for k in order]
    fig, ax = plt.subplots(figsize=(6, 4))
    for m in methods:
        ax.plot(xs, [table[k][m]["arc_mean_cm"] for k in keys], "o-", label=f"{m}, CT prior")
        if none and m in none:
            ax.axhline(none[m]["arc_mean_cm"], ls="--", lw=1, label=f"{m}, no prior")
    ax.set_xlabel("registration error σ (mm, RMS)")
    ax.set_ylabel("arc length to 95 % detection, mean (cm)")
    ax.legend(fontsize=8)
    ax.grid(alpha=0.3)
    fig.tight_layout()
    fig.savefig(out / "sigma_arc_length.png", dpi=120)
    fig, ax = plt.subplots(figsize=(6, 4))
    for m in methods:
        for cls, style in (("found_all", "o-"), ("found_ge_8mm", "s--")):
            r = [table[k][m][cls] for k in keys]
            rate = np.array([x["rate"] for x in r]) * 100
            lo = rate - np.array([x["ci_low"] for x in r]) * 100
            hi = np.array([x["ci_high"] for x in r]) * 100 - rate
            label = f"{m}: {'all lesions' if cls == 'found_all' else 'lesions ≥ 8 mm'}"
            ax.errorbar(xs, rate, yerr=[lo, hi], fmt=style, capsize=3, label=label)
    ax.set_xlabel("registration error σ (mm, RMS)")
    ax.set_ylabel("lesions found at the stop (%, Wilson 95 % CI)")
    ax.legend(fontsize=8)
    ax.grid(alpha=0.3)
    fig.tight_layout()
    fig.savefig(out / "sigma_found_rate.png", dpi=120)
    print(json.dumps(table, indent=1, default=float)[:4000])
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
