"""The paper's grid search over λ and the replanning threshold, on one scenario or several.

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

import math
from collections.abc import Sequence
from concurrent.futures import Executor
from typing import Any

import numpy as np

from anatomap.planner.config import REPLAN_FIELDS, EpisodeConfig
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
    "write_lambda_figure",
]

#: The paper's grids (λ in mm units: the paper's 70 is 7000 here).
DEFAULT_LAMBDAS: tuple[float, ...] = (0, 10, 100, 1000, 7000, 70000)
DEFAULT_THRESHOLDS_MM: tuple[float, ...] = (20, 40, 60, 100, 150)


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
    source: ScenarioSource | Sequence[ScenarioSource],
    lambdas: Sequence[float],
    thresholds_mm: Sequence[float],
    *,
    starts: int = 5,
    method: str = "ours",
    config: EpisodeConfig | None = None,
    seed: int = 0,
    executor: Executor | None = None,
    progress: bool = True,
    baselines: Sequence[str] = (),
    trials_out: list[dict[str, Any]] | None = None,
) -> list[dict[str, Any]]:
    """Arc length and AUPRC of ``method`` for every (λ, threshold) pair, on the same trials.

    λ sets ``planner.lam``; a threshold sets the field :func:`replan_field` names for
    ``method`` (each row says which: ``replan_field``, dotted, and ``replan_mm``). Empty
    ``thresholds_mm`` tunes λ alone: no threshold is set and rows have ``replan_field =
    replan_mm = None``. For a method that never replans (``ours-noreplan``) and for
    plugin methods, whose field is unknown, ``thresholds_mm`` must be empty (else
    :class:`ConfigError`).

    ``source`` is one scenario or several; every cell runs the same ``starts`` trials on
    each (same start vertices), so cells are compared *paired*. ``baselines`` (e.g.
    ``astar-distance``, ``dijkstra-ei``) also run once per threshold at the configured
    λ; their rows have ``method`` set and ``lam = None``.

    Each row reports ``trials``, ``reached`` (``unreached`` = the rest), the arc length
    over reached trials only (``arc_length_mm``: n, mean, median, IQR; and
    ``arc_length_mm_mean``), ``auprc_mean``, and paired ratios (ratio of sums over the
    trials both reached, bootstrap 95 % CI, wins/losses; see
    :mod:`anatomap.planner.evaluation.stats`) to the best cell (``vs_best``) and to
    each baseline at the same threshold (``vs_<baseline>``). Rows of ``method`` come
    first, best first: fewest unreached, then the smallest ratio to the most-reaching
    cell; baseline rows follow. ``trials_out`` receives every trial record (with
    ``lam`` and ``replan_mm`` added) when given.
    """
    from tqdm import tqdm

    from anatomap.planner.evaluation import stats

    sources = [source] if not isinstance(source, Sequence) else list(source)
    if not sources:
        raise ConfigError("grid_search needs at least one scenario")
    config = config or EpisodeConfig()
    field = grid_field(method, thresholds_mm)
    dotted = ".".join(field) if field is not None else None
    grid: list[float | None] = [float(t) for t in thresholds_mm] if field else [None]
    cells: list[tuple[str, float | None, float | None]] = [
        (method, float(lam), th) for lam in lambdas for th in grid
    ]
    for b in baselines:
        b_field = grid_field(b, [t for t in grid if t is not None])
        for th in grid:
            cells.append((b, None, th if b_field is not None else None))
    cfgs = []
    for m, lam, th in cells:
        cfg = config if lam is None else config.replace(planner={"lam": lam})
        f = grid_field(m, [th] if th is not None else [])
        if f is not None and th is not None:
            try:
                cfg = cfg.replace(**_nested(f, th))
            except ConfigError as exc:
                raise ConfigError(f"threshold {th:g} mm for {m}: {exc}") from None
        cfgs.append(cfg.to_dict())
    # Scenario-major: consecutive jobs share a scenario, so a worker builds each
    # scenario's sensing world once (the world cache holds only a few).
    jobs = [(c, src) for src in sources for c in range(len(cells))]
    bar = tqdm(total=len(jobs) * starts, desc="grid", unit="trial", disable=not progress)
    per_cell: list[list[dict[str, Any]]] = [[] for _ in cells]
    if executor is None:
        for c, src in jobs:
            got = run_chunk(src, range(starts), [cells[c][0]], cfgs[c], seed)
            per_cell[c] += got
            bar.update(len(got))
    else:
        futures = [
            (c, executor.submit(run_chunk, src, range(starts), [cells[c][0]], cfgs[c], seed))
            for c, src in jobs
        ]
        for c, fut in futures:
            got = fut.result()
            per_cell[c] += got
            bar.update(len(got))
    bar.close()
    slim = [[_slim(t) for t in trials] for trials in per_cell]
    if trials_out is not None:
        for (_m, lam, th), trials in zip(cells, slim, strict=True):
            trials_out += [{**t, "lam": lam, "replan_mm": th} for t in trials]
    index = [stats.index_trials(trials) for trials in slim]
    rows: list[dict[str, Any]] = []
    for k, ((m, lam, th), trials) in enumerate(zip(cells, slim, strict=True)):
        reached = [t["arc_length_mm"] for t in trials if t["reached"]]
        au = np.array([t["auprc"] for t in trials], dtype=float)
        arc = stats.arc_length_stats(reached)
        rows.append(
            {
                "method": m,
                "lam": lam,
                "replan_mm": th,
                "replan_field": dotted if m == method else None,
                "trials": len(trials),
                "reached": len(reached),
                "unreached": len(trials) - len(reached),
                "arc_length_mm": arc,
                "arc_length_mm_mean": arc["mean"],
                "auprc_mean": float(np.nanmean(au)) if np.isfinite(au).any() else math.nan,
                "_cell": k,
            }
        )
    own = [r for r in rows if r["method"] == method]
    # The reference cell: most trials reached, then the shortest mean over reached.
    best = min(own, key=lambda r: (r["unreached"], r["arc_length_mm_mean"]))
    for r in rows:
        k = r["_cell"]
        r["vs_best"] = stats.paired_stats(stats.pair_up(index[k], index[best["_cell"]]))
        for b in baselines:
            match = [x for x in rows if x["method"] == b and x["replan_mm"] == r["replan_mm"]]
            if match and r["method"] != b:
                pairs = stats.pair_up(index[k], index[match[0]["_cell"]])
                r[f"vs_{b}"] = stats.paired_stats(pairs)
    own.sort(key=lambda r: (r["unreached"], r["vs_best"]["ratio"], r["arc_length_mm_mean"]))
    out = own + [r for r in rows if r["method"] != method]
    for r in out:
        r.pop("_cell")
    return out


def _slim(t: dict[str, Any]) -> dict[str, Any]:
    keys = (
        "method", "scenario", "start", "start_index", "seed", "arc_length_mm",
        "total_length_mm", "reached", "stop_reason", "auprc", "iterations",
    )  # fmt: skip
    return {k: t[k] for k in keys if k in t}


def format_table(rows: Sequence[dict[str, Any]]) -> str:
    """Markdown table of :func:`grid_search` rows; the threshold column names the field
    it set (``—`` for a method that never replans). Lengths over reached trials only;
    ratios paired with their 95 % CI and wins/losses."""
    fields = {r.get("replan_field") for r in rows} - {None}
    column = f"replan (cm): {fields.pop()}" if len(fields) == 1 else "replan (cm)"
    vs = sorted({k for r in rows for k in r if k.startswith("vs_") and k != "vs_best"})
    head = f"| method | λ | {column} | reached | arc length (cm), mean [median] | vs best cell |"
    head += "".join(f" vs {k[3:]} |" for k in vs) + " AUPRC |"
    lines = [head, "|" + "---|" * (6 + len(vs) + 1)]
    for r in rows:
        th = "—" if r["replan_mm"] is None else f"{r['replan_mm'] / 10:g}"
        lam = "—" if r["lam"] is None else f"{r['lam']:g}"
        arc = r["arc_length_mm"]
        cells = [
            r.get("method", "?"),
            lam,
            th,
            f"{r['reached']}/{r['trials']}",
            f"{_cm(arc['mean'])} [{_cm(arc['median'])}]",
            _ratio(r.get("vs_best")),
            *[_ratio(r.get(k)) for k in vs],
            "—" if not math.isfinite(r["auprc_mean"]) else f"{r['auprc_mean']:.3f}",
        ]
        lines.append("| " + " | ".join(cells) + " |")
    return "\n".join(lines)


def _cm(mm: float) -> str:
    return "—" if mm is None or not math.isfinite(mm) else f"{mm / 10:.1f}"


def _ratio(p: dict[str, Any] | None) -> str:
    if not p or not math.isfinite(p.get("ratio", math.nan)):
        return "—"
    if not math.isfinite(p["ci_low"]):
        return f"{p['ratio']:.3f}"
    return f"{p['ratio']:.3f} [{p['ci_low']:.3f}, {p['ci_high']:.3f}] {p['wins']}/{p['losses']}"


def write_lambda_figure(rows: Sequence[dict[str, Any]], path: str, method: str = "ours") -> str:
    """``method``'s arc length against λ, one line per replanning threshold, with the
    baselines at the same threshold as horizontal lines. Lengths are paired ratios to
    ``astar-distance`` at the same threshold when it ran (Σ method / Σ AD over the
    trials both reached, with the 95 % CI as error bars), else means over reached trials.
    λ = 0 is drawn at the left edge of the log axis."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from anatomap.planner.storage import atomic_path

    own = [r for r in rows if r["method"] == method and r["lam"] is not None]
    lams = sorted({r["lam"] for r in own})
    positive = [x for x in lams if x > 0]
    zero_at = (min(positive) / 10) if positive else 1e-5
    ths = sorted({r["replan_mm"] for r in own}, key=lambda t: -1 if t is None else t)
    paired = any("vs_astar-distance" in r for r in own)
    fig, ax = plt.subplots(figsize=(7.5, 4.5))
    colors = ["tab:blue", "tab:orange", "tab:green", "tab:red", "tab:purple"]
    for i, th in enumerate(ths):
        color = colors[i % len(colors)]
        pts = sorted((r for r in own if r["replan_mm"] == th), key=lambda r: r["lam"])
        xs = [r["lam"] if r["lam"] > 0 else zero_at for r in pts]
        label = "—" if th is None else f"{th / 10:g} cm"
        if paired:
            ys = [r["vs_astar-distance"]["ratio"] for r in pts]
            lo = [y - r["vs_astar-distance"]["ci_low"] for y, r in zip(ys, pts, strict=True)]
            hi = [r["vs_astar-distance"]["ci_high"] - y for y, r in zip(ys, pts, strict=True)]
            ax.errorbar(xs, ys, yerr=[lo, hi], marker="o", capsize=3, color=color,
                        label=f"{method}, replan {label}")  # fmt: skip
            de = [
                r for r in rows
                if r["method"] == "dijkstra-ei" and r["replan_mm"] == th
                and "vs_astar-distance" in r
            ]  # fmt: skip
            if de:
                ax.axhline(de[0]["vs_astar-distance"]["ratio"], color=color, ls="--", lw=1,
                           label=f"dijkstra-ei, replan {label}")  # fmt: skip
        else:
            ys = [r["arc_length_mm_mean"] / 10 for r in pts]
            ax.plot(xs, ys, marker="o", color=color, label=f"{method}, replan {label}")
    if paired:
        ax.axhline(1.0, color="black", lw=1, label="astar-distance (= 1)")
        ax.set_ylabel("arc length / astar-distance's (paired, 95 % CI)")
    else:
        ax.set_ylabel("arc length to target, reached trials (cm)")
    ax.set_xscale("log")
    ax.set_xlabel(f"λ (planner.lam; λ = 0 drawn at {zero_at:g})")
    ax.set_title(f"{method}: the EI weight λ against the distance-only and EI-only ablations")
    ax.legend(fontsize=7)
    fig.tight_layout()
    with atomic_path(path) as tmp:
        fig.savefig(tmp, dpi=120)
    plt.close(fig)
    return path
