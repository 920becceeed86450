"""Where do planners lose length? A diagnosis from an evaluation's own ``results.json``.

Usage::

    python benchmarks/diagnose.py /tmp/eval/results.json --out /tmp/diag

For every trial it replays the recorded path over the scenario's sensing world (the
vertex cones of the path, in order) and measures, up to the detection target's crossing:

- **goal jump** — surface-independent (Euclidean) distance between successive goals
  (mm); thrash shows as large jumps on most iterations;
- **abandoned goals** — share of iterations whose goal was replaced before the probe
  reached it (myopia / thrash);
- **re-sensing** — share of the path length whose arrival pose's cone added no lattice
  point unseen before (travel over already sensed swaths), and *low yield*: adding
  less than 5 % of a cone;
- **detour** — executed length of each iteration's segment over the shortest surface
  distance between its end points (1 = geodesic; the EI term of the edge cost pushes
  it up);
- **tail share** — ``(L95 − L80) / L95``: the share of the length spent between 80 %
  and 95 % detection (late discovery of the last tumor);
- **hideable at 95 %** — share of the query lattice that could still hold a whole
  untouched tumor of the stop rule's minimum radius just before the crossing (from the
  ``hideable_mm3`` records): what a planner without ground truth cannot yet rule out.

Writes ``diagnosis.md`` (per-method means), ``diagnosis.json`` (per trial),
``goal_jumps.png`` and ``losses.png``; with a ``--stop map`` run, also the stop-rule
table (share ≥ 95 % detected at the stop, length beyond the true 95 % crossing).
"""

from __future__ import annotations

import argparse
import itertools
import json
import math
from collections import defaultdict
from pathlib import Path
from typing import Any

import numpy as np
from scipy.sparse import csgraph

from anatomap.planner.config import EpisodeConfig
from anatomap.planner.metrics import length_at_detection
from anatomap.planner.scenario import Scenario, load_scenario
from anatomap.planner.scenario.synthetic import make_synthetic
from anatomap.planner.sensing.world import World, build_world


def _scenarios(doc: dict[str, Any]) -> dict[str, Scenario]:
    out: dict[str, Scenario] = {}
    for s in doc["config"]["scenarios"]:
        if s["kind"] == "synthetic":
            scn = make_synthetic(s["layout"], seed=s["seed"])
        else:
            scn = load_scenario(s["path"])
        out[scn.id] = scn
    return out


def _cum(world: World, path: list[int]) -> np.ndarray:
    pos = world.positions_mm[path]
    return np.concatenate([[0.0], np.cumsum(np.linalg.norm(np.diff(pos, axis=0), axis=1))])


def diagnose_trial(world: World, trial: dict[str, Any]) -> dict[str, float]:
    """Loss figures of one trial (see the module docstring)."""
    path = [int(v) for v in trial["path"]]
    cum = _cum(world, path)
    stop_at = float(trial["arc_length_mm"])
    n_used = int(np.searchsorted(cum, stop_at + 1e-6, side="right"))
    used = path[: max(1, n_used)]
    its = trial["per_iteration"]
    pos = world.positions_mm
    goals = [int(it["goal"]) for it in its]
    jumps = [float(np.linalg.norm(pos[a] - pos[b])) for a, b in itertools.pairwise(goals)]
    # Abandoned: the goal changed while the previous goal had not been reached.
    ends = [int(np.searchsorted(cum, it["arc_length_mm"] - 1e-6)) for it in its]
    abandoned = 0
    for k in range(len(goals) - 1):
        reached = goals[k] in path[: min(len(path), ends[k] + 1)]
        abandoned += int(goals[k + 1] != goals[k] and not reached)
    # Re-sensing: replay the vertex cones along the path.
    inc = world.incidence
    ip = inc.indptr
    seen = np.zeros(inc.shape[1], dtype=bool)
    seen[inc.indices[ip[used[0]] : ip[used[0] + 1]]] = True
    zero_len = low_len = 0.0
    for k in range(1, len(used)):
        v = used[k]
        cols = inc.indices[ip[v] : ip[v + 1]]
        new = int((~seen[cols]).sum())
        seen[cols] = True
        step = cum[k] - cum[k - 1]
        zero_len += step * (new == 0)
        low_len += step * (new < 0.05 * max(1, len(cols)))
    total = max(cum[len(used) - 1], 1e-9)
    # Detour of each iteration's executed segment.
    starts = [0, *ends[:-1]]
    seg = [(a, b) for a, b in zip(starts, ends, strict=False) if b > a and b < len(path)]
    detours = []
    if seg:
        src = sorted({path[a] for a, _ in seg})
        d = csgraph.dijkstra(world.graph.matrix(world.edge_lengths_mm), indices=src)
        row = {s: k for k, s in enumerate(src)}
        for a, b in seg:
            geo = d[row[path[a]], path[b]]
            if geo > 1e-6 and math.isfinite(geo):
                detours.append((cum[b] - cum[a]) / geo)
    curve = trial["detection_curve"]
    l80 = length_at_detection(curve, 0.80)
    l95 = length_at_detection(curve, 0.95)
    return {
        "goal_jump_mm": float(np.mean(jumps)) if jumps else math.nan,
        "abandoned": abandoned / max(1, len(goals) - 1),
        "resense": zero_len / total,
        "low_yield": low_len / total,
        "detour": float(np.mean(detours)) if detours else math.nan,
        "tail_share": (l95 - l80) / l95 if l95 > 0 else math.nan,
        "coverage": float(seen.mean()),
        "iterations": len(its),
    }


def _mean(xs: list[float]) -> float:
    a = np.asarray([x for x in xs if x is not None and math.isfinite(x)], dtype=float)
    return float(a.mean()) if a.size else math.nan


def hideable_at_crossing(trial: dict[str, Any], lattice_mm3: float) -> float:
    """Share of the query lattice that could still hide a whole untouched tumor just
    before the 95 % crossing (the ``hideable_mm3`` of the iteration that crossed it,
    measured at that iteration's start; NaN for runs that did not record it)."""
    recs = trial.get("per_iteration") or []
    if not trial["reached"] or not recs or "hideable_mm3" not in recs[0]:
        return math.nan
    rec = next((r for r in recs if r["arc_length_mm"] >= trial["arc_length_mm"] - 1e-6), recs[-1])
    return float(rec["hideable_mm3"]) / lattice_mm3


def stop_table(
    trials: list[dict[str, Any]], methods: list[str], lattice_mm3: dict[str, float] | None = None
) -> list[str]:
    """Markdown table of the map stop rule (only for a ``--stop map`` run).

    ``lattice_mm3``: each scenario's query-lattice volume, for the hideable column.
    """
    lattice_mm3 = lattice_mm3 or {}
    lines = [
        "| method | ≥95% at stop | detection at stop | AUPRC at stop | length to 95% (cm) "
        "| length at stop (cm) | beyond 95% (mean, %) | trials ≤ 20% beyond "
        "| hideable at 95% |",
        "|---|---|---|---|---|---|---|---|---|",
    ]
    for m in methods:
        ts = [t for t in trials if t["method"] == m]
        ok = [t for t in ts if t["detection_fraction"] >= 0.95 - 1e-9]
        crossed = [t for t in ts if t["reached"]]
        rel = [(t["total_length_mm"] - t["arc_length_mm"]) / t["arc_length_mm"] for t in crossed]
        beyond_cm = _mean([(t["total_length_mm"] - t["arc_length_mm"]) / 10 for t in crossed])
        vol = lattice_mm3.get
        hide = _mean([hideable_at_crossing(t, vol(t["scenario"], math.nan)) for t in ts])
        lines.append(
            f"| {m} | {len(ok)}/{len(ts)} | {_mean([t['detection_fraction'] for t in ts]):.3f} | "
            f"{_mean([t['auprc'] for t in ts]):.3f} | "
            f"{_mean([t['arc_length_mm'] / 10 for t in crossed]):.1f} | "
            f"{_mean([t['total_length_mm'] / 10 for t in ts]):.1f} | "
            f"{beyond_cm:.1f} cm, {100 * _mean(rel):.0f}% | "
            f"{sum(r <= 0.2 for r in rel)}/{len(ts)} | "
            f"{hide:.0%} |"
        )
    return lines


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("results", help="results.json of `anatomap evaluate`")
    ap.add_argument("--out", required=True, help="output folder")
    args = ap.parse_args()
    doc = json.loads(Path(args.results).read_text())
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    # Only the sensing geometry matters here (older results may carry other stop keys).
    ep = doc["config"]["episode"]
    cfg = EpisodeConfig.from_dict({"sensor": ep["sensor"], "map": ep["map"]})
    methods: list[str] = doc["config"]["methods"]
    scenarios = _scenarios(doc)
    per: dict[str, list[dict[str, float]]] = defaultdict(list)
    rows = []
    by_scn: dict[str, list[dict[str, Any]]] = defaultdict(list)
    for t in doc["trials"]:
        by_scn[t["scenario"]].append(t)
    lattice_mm3: dict[str, float] = {}
    for sid, ts in by_scn.items():
        world = build_world(scenarios[sid], cfg)
        lattice_mm3[sid] = len(world.query_points_mm) * cfg.map.lattice_mm**3
        for t in ts:
            d = diagnose_trial(world, t)
            per[t["method"]].append(d)
            rows.append({"method": t["method"], "scenario": sid, "start": t["start_index"], **d})
    keys = ["goal_jump_mm", "abandoned", "resense", "low_yield", "detour", "tail_share", "coverage"]
    table = {m: {k: _mean([d[k] for d in per[m]]) for k in keys} for m in methods}
    arc = {
        m: _mean([t["arc_length_mm"] for t in doc["trials"] if t["method"] == m]) for m in methods
    }
    md = [
        "# Where the length goes",
        "",
        f"From `{args.results}` ({len(doc['trials'])} trials). Means over trials, up to the "
        "95% crossing (or the end of the trial).",
        "",
        "| method | arc (cm) | goal jump (mm) | abandoned goals | re-sensing (no new point) "
        "| low-yield (<5% new) | detour | tail 80→95% | lattice seen | hideable at 95% |",
        "|---|---|---|---|---|---|---|---|---|---|",
    ]
    hideable = {
        m: _mean(
            [
                hideable_at_crossing(t, lattice_mm3[t["scenario"]])
                for t in doc["trials"]
                if t["method"] == m
            ]
        )
        for m in methods
    }
    for m in methods:
        r = table[m]
        md.append(
            f"| {m} | {arc[m] / 10:.1f} | {r['goal_jump_mm']:.0f} | {r['abandoned']:.0%} | "
            f"{r['resense']:.0%} | {r['low_yield']:.0%} | {r['detour']:.2f} | "
            f"{r['tail_share']:.0%} | {r['coverage']:.0%} | {hideable[m]:.0%} |"
        )
    if doc["config"]["episode"]["stop"]["rule"] == "map":
        md += ["", "## Map stop rule", "", *stop_table(doc["trials"], methods, lattice_mm3)]
    (out / "diagnosis.md").write_text("\n".join(md) + "\n")
    (out / "diagnosis.json").write_text(json.dumps({"summary": table, "trials": rows}, indent=1))
    _figures(out, methods, per)
    print("\n".join(md))


def _figures(out: Path, methods: list[str], per: dict[str, list[dict[str, float]]]) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(8, 4))
    data = [
        [d["goal_jump_mm"] for d in per[m] if math.isfinite(d["goal_jump_mm"])] for m in methods
    ]
    ax.boxplot(data, tick_labels=methods, showfliers=False)
    ax.set_ylabel("mean distance between successive goals (mm)")
    ax.set_title("Goal thrash: how far the goal jumps per replanning")
    ax.tick_params(axis="x", rotation=30)
    fig.tight_layout()
    fig.savefig(out / "goal_jumps.png", dpi=130)
    plt.close(fig)

    fig, ax = plt.subplots(figsize=(9, 4))
    keys = [
        ("resense", "re-sensing"),
        ("low_yield", "low yield"),
        ("abandoned", "abandoned goals"),
        ("tail_share", "tail 80→95%"),
    ]
    x = np.arange(len(methods))
    w = 0.8 / len(keys)
    for k, (key, label) in enumerate(keys):
        ax.bar(x + k * w, [_mean([d[key] for d in per[m]]) for m in methods], w, label=label)
    ax.set_xticks(x + 0.4 - w / 2, methods, rotation=30)
    ax.set_ylabel("share (of length / of iterations)")
    ax.set_title("Where the length goes")
    ax.legend()
    fig.tight_layout()
    fig.savefig(out / "losses.png", dpi=130)
    plt.close(fig)


if __name__ == "__main__":
    main()
