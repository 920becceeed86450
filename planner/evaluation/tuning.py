"""The paper's grid search over λ and the replanning threshold on one scenario."""

from __future__ import annotations

import itertools
import math
from collections.abc import Sequence
from concurrent.futures import Executor
from typing import Any

import numpy as np

from anatomap.planner.config import EpisodeConfig
from anatomap.planner.evaluation import ScenarioSource, run_chunk

__all__ = ["format_table", "grid_search"]


def grid_search(
    source: ScenarioSource,
    lambdas: Sequence[float],
    thresholds_mm: Sequence[float],
    *,
    starts: int = 5,
    method: str = "ours",
    config: EpisodeConfig | None = None,
    seed: int = 0,
    executor: Executor | None = None,
    progress: bool = True,
) -> list[dict[str, Any]]:
    """Mean arc length and AUPRC of ``method`` for every (λ, threshold) pair.

    Every pair runs the same ``starts`` trials (same start vertices). Rows are sorted
    best first (fewest unreached trials, then shortest mean arc length).
    """
    from tqdm import tqdm

    config = config or EpisodeConfig()
    combos = list(itertools.product(lambdas, thresholds_mm))
    cfgs = [
        config.replace(planner={"lam": float(lam), "replan_mm": float(th)}).to_dict()
        for lam, th in combos
    ]
    bar = tqdm(total=len(combos), desc="grid", unit="setting", disable=not progress)
    results: list[list[dict[str, Any]]] = []
    if executor is None:
        for cfg in cfgs:
            results.append(run_chunk(source, range(starts), [method], cfg, seed))
            bar.update()
    else:
        futures = [
            executor.submit(run_chunk, source, range(starts), [method], cfg, seed) for cfg in cfgs
        ]
        for fut in futures:
            results.append(fut.result())
            bar.update()
    bar.close()
    rows = []
    for (lam, th), trials in zip(combos, results, strict=True):
        arcs = np.array([t["arc_length_mm"] for t in trials])
        au = np.array([t["auprc"] for t in trials], dtype=float)
        rows.append(
            {
                "lam": float(lam),
                "replan_mm": float(th),
                "arc_length_mm_mean": float(arcs.mean()),
                "arc_length_mm_std": float(arcs.std(ddof=1)) if len(arcs) > 1 else 0.0,
                "auprc_mean": float(np.nanmean(au)) if np.isfinite(au).any() else math.nan,
                "unreached": int(sum(not t["reached"] for t in trials)),
            }
        )
    rows.sort(key=lambda r: (r["unreached"], r["arc_length_mm_mean"]))
    return rows


def format_table(rows: Sequence[dict[str, Any]]) -> str:
    lines = ["| λ | replan (cm) | arc length (cm) | AUPRC | unreached |", "|---|---|---|---|---|"]
    for r in rows:
        lines.append(
            f"| {r['lam']:g} | {r['replan_mm'] / 10:g} | {r['arc_length_mm_mean'] / 10:.1f} ± "
            f"{r['arc_length_mm_std'] / 10:.1f} | {r['auprc_mean']:.3f} | {r['unreached']} |"
        )
    return "\n".join(lines)
