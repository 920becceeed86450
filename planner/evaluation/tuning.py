"""The paper's grid search over λ and the replanning threshold on one scenario.

λ is ``planner.lam``. The replanning threshold goes to the field the tuned method
really reads (:func:`replan_field`): ``planner.replan_mm`` for the paper's method, its
replanning baselines and the oracle, the method's own ``methods.<name>.replan_mm`` for
``boustrophedon`` and the information-rate planners (setting ``planner.replan_mm`` would
silently change nothing for them). ``ours-noreplan`` never replans: it has no threshold
to tune, and :func:`grid_search` refuses thresholds for it (:class:`ConfigError`) rather
than print a column of identical runs labelled with values that had no effect; so it
does for plugin methods, whose threshold field it cannot know.
"""

from __future__ import annotations

import itertools
import math
from collections.abc import Sequence
from concurrent.futures import Executor
from typing import Any

import numpy as np

from anatomap.planner.config import EpisodeConfig
from anatomap.planner.errors import ConfigError
from anatomap.planner.evaluation import ScenarioSource, run_chunk

__all__ = [
    "DEFAULT_LAMBDAS",
    "DEFAULT_THRESHOLDS_MM",
    "REPLAN_FIELDS",
    "default_thresholds",
    "format_table",
    "grid_field",
    "grid_search",
    "replan_field",
]

#: The paper's grids (λ in mm units: the paper's 70 is 7000 here).
DEFAULT_LAMBDAS: tuple[float, ...] = (0, 10, 100, 1000, 7000, 70000)
DEFAULT_THRESHOLDS_MM: tuple[float, ...] = (20, 40, 60, 100, 150)

_SHARED = ("planner", "replan_mm")

#: Built-in method → the config field holding its replanning threshold (a path through
#: the sections); None: the method never replans.
REPLAN_FIELDS: dict[str, tuple[str, ...] | None] = {
    "ours": _SHARED,
    "ours-noreplan": None,
    "straight-line": _SHARED,
    "astar-distance": _SHARED,
    "dijkstra-ei": _SHARED,
    "oracle": _SHARED,
    # null falls back to planner.replan_mm; setting it always takes effect
    "boustrophedon": ("methods", "boustrophedon", "replan_mm"),
    "gain-rate": ("methods", "gain_rate", "replan_mm"),
    "gain-lookahead": ("methods", "gain_lookahead", "replan_mm"),
    "gain-hideable": ("methods", "gain_hideable", "replan_mm"),
}


def replan_field(method: str) -> tuple[str, ...] | None:
    """The config path of ``method``'s replanning threshold, e.g.
    ``("methods", "gain_rate", "replan_mm")``; None when the method never replans.

    Raises :class:`ConfigError` for a plugin method: where it reads its threshold is
    unknown here (tune its λ alone and set its threshold with ``--set``)."""
    try:
        return REPLAN_FIELDS[method]
    except KeyError:
        raise ConfigError(
            f"{method!r} is not a built-in method, so the field holding its replanning "
            "threshold is unknown: tune λ alone (thresholds_mm=[]; on the CLI omit "
            f"--thresholds-mm) and set its threshold with --set; built-in: "
            f"{', '.join(REPLAN_FIELDS)}"
        ) from None


def default_thresholds(method: str) -> tuple[float, ...]:
    """The threshold grid ``anatomap tune`` uses without ``--thresholds-mm``: the
    paper's for a built-in method that replans, none otherwise."""
    return DEFAULT_THRESHOLDS_MM if REPLAN_FIELDS.get(method) is not None else ()


def grid_field(method: str, thresholds_mm: Sequence[float]) -> tuple[str, ...] | None:
    """The field :func:`grid_search` sets to ``thresholds_mm`` for ``method`` (None
    without thresholds: none is set).

    Raises :class:`ConfigError` for thresholds on a method that never replans or on a
    plugin method."""
    if not len(thresholds_mm):
        return None
    field = replan_field(method)
    if field is None:
        raise ConfigError(
            f"{method} never replans (it executes each planned path to its goal), so a "
            "replanning threshold has no effect: tune λ alone (thresholds_mm=[]; on the "
            f"CLI omit --thresholds-mm), got thresholds {[float(t) for t in thresholds_mm]}"
        )
    return field


def _nested(path: tuple[str, ...], value: Any) -> dict[str, Any]:
    out: Any = value
    for key in reversed(path[1:]):
        out = {key: out}
    return {path[0]: out}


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

    λ sets ``planner.lam``; a threshold sets the field :func:`replan_field` names for
    ``method`` (each row says which: ``replan_field``, dotted, and ``replan_mm``). Empty
    ``thresholds_mm`` tunes λ alone: no threshold is set and rows have ``replan_field =
    replan_mm = None``. For a method that never replans (``ours-noreplan``) and for
    plugin methods, whose field is unknown, ``thresholds_mm`` must be empty (else
    :class:`ConfigError`).

    Every pair runs the same ``starts`` trials (same start vertices). Rows are sorted
    best first (fewest unreached trials, then shortest mean arc length).
    """
    from tqdm import tqdm

    config = config or EpisodeConfig()
    field = grid_field(method, thresholds_mm)
    dotted = ".".join(field) if field is not None else None
    grid: list[float | None] = [float(t) for t in thresholds_mm] if field else [None]
    combos = list(itertools.product([float(lam) for lam in lambdas], grid))
    cfgs = []
    for lam, th in combos:
        cfg = config.replace(planner={"lam": lam})
        if field is not None and th is not None:
            try:
                cfg = cfg.replace(**_nested(field, th))
            except ConfigError as exc:
                raise ConfigError(f"threshold {th:g} mm for {method}: {exc}") from None
        cfgs.append(cfg.to_dict())
    bar = tqdm(total=len(combos), desc="grid", unit="setting", disable=not progress)
    results: list[list[dict[str, Any]]] = []
    if executor is None:
        for cfg_dict in cfgs:
            results.append(run_chunk(source, range(starts), [method], cfg_dict, seed))
            bar.update()
    else:
        futures = [
            executor.submit(run_chunk, source, range(starts), [method], cfg_dict, seed)
            for cfg_dict in cfgs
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
                "lam": lam,
                "replan_mm": th,
                "replan_field": dotted,
                "arc_length_mm_mean": float(arcs.mean()),
                "arc_length_mm_std": float(arcs.std(ddof=1)) if len(arcs) > 1 else 0.0,
                "auprc_mean": float(np.nanmean(au)) if np.isfinite(au).any() else math.nan,
                "unreached": int(sum(not t["reached"] for t in trials)),
            }
        )
    rows.sort(key=lambda r: (r["unreached"], r["arc_length_mm_mean"]))
    return rows


def format_table(rows: Sequence[dict[str, Any]]) -> str:
    """Markdown table of :func:`grid_search` rows; the threshold column names the field
    it set (``—`` for a method that never replans)."""
    fields = {r.get("replan_field", "planner.replan_mm") for r in rows} - {None}
    column = f"replan (cm): {fields.pop()}" if len(fields) == 1 else "replan (cm)"
    lines = [f"| λ | {column} | arc length (cm) | AUPRC | unreached |", "|---|---|---|---|---|"]
    for r in rows:
        th = "—" if r["replan_mm"] is None else f"{r['replan_mm'] / 10:g}"
        lines.append(
            f"| {r['lam']:g} | {th} | {r['arc_length_mm_mean'] / 10:.1f} ± "
            f"{r['arc_length_mm_std'] / 10:.1f} | {r['auprc_mean']:.3f} | {r['unreached']} |"
        )
    return "\n".join(lines)
