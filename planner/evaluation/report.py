"""Reports of an evaluation: ``summary.md`` and the paper's figures as PNG.

- ``arc_length.png`` — median arc length to the detection target per method with IQR
  whiskers, over reached trials only (Fig. 4);
- ``planning_iteration.png`` — one planning iteration of each method over the vertex
  values (EI) heat map, from the same map state (Fig. 3);
- ``occupancy.png`` — the final map of one ``ours`` trial projected top-down and
  side-on with the true tumors, and its precision-recall curve (Fig. 5);
- ``detection.png`` — mean detection fraction against arc length per method.
"""

from __future__ import annotations

import math
import os
from collections.abc import Sequence
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np

from anatomap.planner.config import EpisodeConfig
from anatomap.planner.evaluation.stats import N_RESAMPLES
from anatomap.planner.storage import atomic_path, atomic_write_text

if TYPE_CHECKING:
    from anatomap.planner.evaluation import ScenarioSource

__all__ = ["format_summary", "write_figures", "write_summary"]

COLORS = {
    "ours": "tab:blue",
    "ours-noreplan": "tab:purple",
    "straight-line": "tab:cyan",
    "astar-distance": "tab:green",
    "dijkstra-ei": "tab:pink",
    "oracle": "black",
}


def _fmt(x: float, digits: int = 1) -> str:
    return "—" if x is None or not math.isfinite(x) else f"{x:.{digits}f}"


def _cm(x: float) -> str:
    return _fmt(x / 10 if x is not None and math.isfinite(x) else math.nan)


def _ratio(p: dict[str, Any] | None) -> str:
    """``0.82 [0.75, 0.90]`` (ratio of sums with its 95 % CI), ``—`` without pairs."""
    if not p or not math.isfinite(p["ratio"]):
        return "—"
    ci = (
        f" [{p['ci_low']:.2f}, {p['ci_high']:.2f}]"
        if math.isfinite(p["ci_low"]) and math.isfinite(p["ci_high"])
        else " [—]"
    )
    return f"{p['ratio']:.2f}{ci}"


def _interval(lo: Any, hi: Any, digits: int) -> str:
    """``[lo, hi]``, ``—`` when either end is missing or not finite."""
    if not all(isinstance(x, int | float) and math.isfinite(x) for x in (lo, hi)):
        return "—"
    return f"[{lo:.{digits}f}, {hi:.{digits}f}]"


def _scenario_ci(p: dict[str, Any] | None, key: str = "ci_scenario", digits: int = 2) -> str:
    """The CI over scenarios (``[0.58, 0.95]``; ``—`` without one, e.g. one scenario or
    a results.json written before it existed)."""
    if not p:
        return "—"
    return _interval(p.get(f"{key}_low"), p.get(f"{key}_high"), digits)


def _wlt(p: dict[str, Any] | None) -> str:
    return "—" if not p else f"{p['wins']}/{p['losses']}/{p['ties']}"


def format_summary(doc: dict[str, Any]) -> str:
    """The per-method table as Markdown (arc length in cm, as the paper reports it).

    Lengths are over reached trials only; unreached trials are listed after the table
    with their stop reasons. Ratios are paired ratios of sums with bootstrap 95 % CIs
    (:mod:`anatomap.planner.evaluation.stats`).
    """
    summary = doc["summary"]
    cfg = doc["config"]
    suite = ""
    if cfg.get("suite"):
        changed = ", ".join(f"{k}={v}" for k, v in (cfg.get("suite_changed") or {}).items())
        suite = f"suite `{cfg['suite']}`" + (
            f" (reduced for this run: {changed}; not the benchmark)" if changed else ""
        )
        suite += ": "
    lines = [
        "# anatomap evaluation",
        "",
        f"{suite}{len(cfg['scenarios'])} scenario(s) × {cfg['starts']} start(s), seed "
        f"{cfg['seed']}; stop rule `{cfg['episode']['stop']['rule']}` at "
        f"{cfg['episode']['stop']['detection_target']:.0%} detection; "
        f"λ = {cfg['episode']['planner']['lam']:g}, replan every "
        f"{cfg['episode']['planner']['replan_mm']:g} mm. "
        f"Wall time {doc.get('wall_seconds', 0):.0f} s.",
        "",
        "| method | reached | arc length mean (cm) | median [IQR] (cm) | ratio to ours [95% CI] | "
        "CI over scenarios | W/L/T vs ours | ratio to oracle [95% CI] | AUPRC [95% CI] | "
        "ΔAUPRC vs ours [95% CI] | ΔAUPRC CI over scenarios | median iteration (ms) |",
        "|---|---|---|---|---|---|---|---|---|---|---|---|",
    ]
    for m, r in summary.items():
        arc, au = r["arc_length_mm"], r["auprc"]
        ours, oracle = r["paired"].get("ours"), r["paired"].get("oracle")
        d_au = (
            "—"
            if not ours or not math.isfinite(ours["auprc_diff"])
            else f"{ours['auprc_diff']:+.3f} [{_fmt(ours['auprc_diff_ci_low'], 3)}, "
            f"{_fmt(ours['auprc_diff_ci_high'], 3)}]"
        )
        lines.append(
            f"| {m} | {r['reached']}/{r['trials']} | {_cm(arc['mean'])} | "
            f"{_cm(arc['median'])} [{_cm(arc['q1'])}–{_cm(arc['q3'])}] | "
            f"{_ratio(ours)} | {_scenario_ci(ours)} | {_wlt(ours)} | {_ratio(oracle)} | "
            f"{_fmt(au['mean'], 3)} [{_fmt(au['ci_low'], 3)}, {_fmt(au['ci_high'], 3)}] | "
            f"{d_au} | {_scenario_ci(ours, 'auprc_diff_ci_scenario', 3)} | "
            f"{_fmt(r['median_iteration_ms'], 1)} |"
        )
    separated = [
        f"{m} is {r['separated_from_reference']}"
        for m, r in summary.items()
        if m != "ours" and r["separated_from_reference"] != "not separated"
    ]
    over_scenarios = [
        f"{m} is {v}"
        for m, r in summary.items()
        if m != "ours"
        and (v := (r["paired"].get("ours") or {}).get("verdict_scenarios", "not separated"))
        != "not separated"
    ]
    positive_rate = next(iter(summary.values()))["positive_rate_mean"] if summary else math.nan
    if "ours" in summary:
        lines += [
            "",
            "Separated from `ours` (95 % CI of the paired ratio wholly below or above 1): "
            + ("; ".join(separated) + "." if separated else "none.")
            + " Over scenarios (the CI over scenarios wholly below or above 1): "
            + ("; ".join(over_scenarios) + "." if over_scenarios else "none."),
        ]
    lines += [
        "",
        "Arc length: path length until the detection target was crossed, over the trials "
        "that reached it (n in `reached`); unreached trials are listed below, never "
        "averaged in. Ratio: Σ arc length(method) / Σ arc length(reference) over the trials "
        "both reached (< 1: the method is shorter), with a paired bootstrap 95 % CI (BCa, "
        f"{N_RESAMPLES:,} resamples). That CI resamples trials: it says whether the two "
        "differ on these scenarios. The CI over scenarios resamples scenarios, each with all "
        "its trials: what to expect on new scenarios of the same kind (rank on the first, "
        "read the second before generalising). W/L/T: trials where the method was shorter / "
        "longer / "
        "within 1e-6 mm. AUPRC: average precision of the final map over the evaluation "
        "points, over every trial (a random classifier scores the positive rate, "
        f"{_fmt(positive_rate, 4)} on average); ΔAUPRC: paired mean difference to `ours`.",
        "",
        *_lesion_table(summary),
        "## Unreached trials",
        "",
    ]
    unreached = [(m, u) for m, r in summary.items() for u in r["unreached"]]
    if not unreached:
        lines.append("None: every trial reached the detection target.")
    else:
        lines += [
            "| method | scenario | start | seed | stop reason | detection | travelled (cm) |",
            "|---|---|---|---|---|---|---|",
        ]
        for m, u in unreached:
            lines.append(
                f"| {m} | {u['scenario']} | {u['start_index']} | {u['seed']} | "
                f"{u['stop_reason']} | {_fmt(u['detection_fraction'] * 100, 1)} % | "
                f"{_cm(u['total_length_mm'])} |"
            )
    lines.append("")
    return "\n".join(lines)


def _pct(r: dict[str, Any]) -> str:
    if not r["n"]:
        return "—"
    return (
        f"{r['found']}/{r['n']} = {_fmt(r['rate'] * 100, 0)} % "
        f"[{_fmt(r['ci_low'] * 100, 0)}, {_fmt(r['ci_high'] * 100, 0)}]"
    )


def _lesion_table(summary: dict[str, Any]) -> list[str]:
    """The per-lesion table (found rates with Wilson 95 % intervals)."""
    rows = {m: r["lesions"] for m, r in summary.items() if r.get("lesions")}
    if not rows or not any(x["all"]["n"] for x in rows.values()):
        return []
    lines = [
        "## Lesions",
        "",
        "| method | found, all | found, ≥ 8 mm | found, < 8 mm | CT showed: found | "
        "CT missed: found | CT missed ≥ 8 mm: found | arc when found, median (cm) | "
        "localisation error, median / p90 (mm) |",
        "|---|---|---|---|---|---|---|---|---|",
    ]
    for m, x in rows.items():
        lines.append(
            f"| {m} | {_pct(x['all'])} | {_pct(x['ge_8mm'])} | {_pct(x['lt_8mm'])} | "
            f"{_pct(x['prior_shown'])} | {_pct(x['prior_missed'])} | "
            f"{_pct(x['prior_missed_ge_8mm'])} | {_cm(x['found_arc_mm_median'])} | "
            f"{_fmt(x['localisation_error_mm_median'], 1)} / "
            f"{_fmt(x['localisation_error_mm_p90'], 1)} |"
        )
    lines += [
        "",
        "A lesion (scenario tumor) is found when the final map's occupancy exceeds 0.5 on at "
        "least half of its points; its arc is the length at the map update that first found "
        "it; its localisation error is the distance from its true centroid to the centroid "
        "of the lattice points within 20 mm, weighted by occupancy above 0.5 (found lesions "
        "only). Rates with Wilson 95 % intervals, pooled over trials; CT columns only with "
        "`prior.source = ct`. Detection (the stop rule's 95 %) stays truth-side: a tumor "
        "point inside a sensed cone.",
        "",
    ]
    return lines


def write_summary(path: str | os.PathLike[str], doc: dict[str, Any]) -> None:
    """Write :func:`format_summary` of ``doc`` to ``path`` (UTF-8 Markdown), atomically."""
    atomic_write_text(path, format_summary(doc))


def _plt() -> Any:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    return plt


def write_figures(
    out: Path,
    doc: dict[str, Any],
    sources: Sequence[ScenarioSource],
    config: EpisodeConfig,
    figure_trial: dict[str, Any] | None = None,
    figure_occupancy: np.ndarray | None = None,
) -> list[Path]:
    """Write the figures into ``out``; returns their paths.

    ``figure_trial`` and ``figure_occupancy`` are a trial record of the sweep and its
    final map at the evaluation points (:func:`~anatomap.planner.evaluation.sweep.run_chunk`
    keeps them): the occupancy figure draws them, without re-running the episode. Without
    them that figure is skipped.
    """
    paths = [_arc_length_bars(out, doc), _detection_curves(out, doc)]
    scenario = sources[0].load()
    trials = [t for t in doc["trials"] if t["scenario"] == scenario.id]
    start = trials[0]["start"] if trials else 0
    paths.append(_planning_iteration(out, scenario, doc["config"]["methods"], config, start))
    if figure_trial is not None and figure_occupancy is not None:
        paths.append(_occupancy(out, scenario, figure_trial, figure_occupancy))
    return paths


def _save(plt: Any, fig: Any, path: Path) -> Path:
    fig.tight_layout()
    with atomic_path(path) as tmp:
        fig.savefig(tmp, dpi=120)  # the temporary name keeps the suffix (.png)
    plt.close(fig)
    return path


def _arc_length_bars(out: Path, doc: dict[str, Any]) -> Path:
    plt = _plt()
    summary = doc["summary"]
    names = list(summary)
    arcs = [summary[m]["arc_length_mm"] for m in names]
    med = np.array([a["median"] for a in arcs], dtype=float) / 10
    q1 = np.array([a["q1"] for a in arcs], dtype=float) / 10
    q3 = np.array([a["q3"] for a in arcs], dtype=float) / 10
    fig, ax = plt.subplots(figsize=(7, 4))
    ax.bar(
        names,
        np.nan_to_num(med),
        yerr=np.nan_to_num(np.vstack([med - q1, q3 - med])),
        capsize=4,
        color=[COLORS.get(m, "gray") for m in names],
    )
    for k, m in enumerate(names):
        ax.annotate(
            f"{summary[m]['reached']}/{summary[m]['trials']}",
            (k, float(np.nan_to_num(q3[k]))),
            textcoords="offset points",
            xytext=(0, 4),
            ha="center",
            fontsize=7,
        )
    ax.set_ylabel("arc length to target detection (cm)")
    ax.set_title("Arc length over reached trials only (median, IQR whiskers; n reached/N)")
    ax.tick_params(axis="x", rotation=20)
    return _save(plt, fig, out / "arc_length.png")


def _detection_curves(out: Path, doc: dict[str, Any]) -> Path:
    plt = _plt()
    trials = doc["trials"]
    longest = max((t["total_length_mm"] for t in trials), default=1.0)
    grid = np.linspace(0.0, max(longest, 1.0), 300)
    fig, ax = plt.subplots(figsize=(7, 4))
    for m in doc["config"]["methods"]:
        curves = []
        for t in trials:
            if t["method"] != m:
                continue
            c = np.asarray(t["detection_curve"] or [[0.0, 0.0]], dtype=float)
            idx = np.searchsorted(c[:, 0], grid, side="right") - 1
            curves.append(np.where(idx >= 0, c[np.clip(idx, 0, None), 1], 0.0))
        if curves:
            ax.plot(grid / 10, np.mean(curves, axis=0), label=m, color=COLORS.get(m, "gray"))
    target = doc["config"]["episode"]["stop"]["detection_target"]
    ax.axhline(target, color="gray", lw=0.8, ls="--")
    ax.set_xlabel("arc length (cm)")
    ax.set_ylabel("detected tumor points (fraction)")
    ax.set_title("Detection against path length (mean over trials)")
    ax.legend(fontsize=8)
    return _save(plt, fig, out / "detection.png")


def _planning_iteration(
    out: Path, scenario: Any, methods: list[str], config: EpisodeConfig, start: int
) -> Path:
    from anatomap.planner.episode.snapshot import planning_snapshot

    plt = _plt()
    snap = planning_snapshot(scenario, methods, config=config, start_vertex=start)
    ij = scenario.workspace.grid_ij
    fig, ax = plt.subplots(figsize=(6.5, 6))
    sc = ax.scatter(ij[:, 1], ij[:, 0], c=snap["g"], s=9, marker="s", cmap="magma")
    fig.colorbar(sc, ax=ax, label="vertex value g(V) = max EI in cone")
    trav = ij[snap["travelled"]]
    ax.plot(trav[:, 1], trav[:, 0], color="dimgray", lw=1.5, ls=":", label="travelled")
    for m, path in snap["paths"].items():
        p = ij[path]
        ax.plot(p[:, 1], p[:, 0], lw=2, color=COLORS.get(m, "gray"), label=m)
    cur = ij[snap["current"]]
    ax.plot(cur[1], cur[0], marker="*", color="red", ms=14, ls="", label="start")
    goal = snap["goals"].get("ours")
    if goal is not None:
        g = ij[goal]
        ax.plot(g[1], g[0], marker="*", color="deepskyblue", ms=14, ls="", label="goal")
    ax.set_xlabel("grid column")
    ax.set_ylabel("grid row")
    ax.set_title(f"One planning iteration on {scenario.id}")
    ax.legend(fontsize=7, loc="upper right")
    ax.set_aspect("equal")
    return _save(plt, fig, out / "planning_iteration.png")


def _max_projection(
    pts: np.ndarray, val: np.ndarray, a: int, b: int, bins: int = 120
) -> tuple[np.ndarray, list[float]]:
    lo = pts[:, [a, b]].min(axis=0)
    hi = pts[:, [a, b]].max(axis=0)
    span = np.maximum(hi - lo, 1e-9)
    ia = np.clip(((pts[:, a] - lo[0]) / span[0] * (bins - 1)).astype(int), 0, bins - 1)
    ib = np.clip(((pts[:, b] - lo[1]) / span[1] * (bins - 1)).astype(int), 0, bins - 1)
    img = np.full((bins, bins), np.nan)
    flat = np.full(bins * bins, -np.inf)
    np.maximum.at(flat, ib * bins + ia, val)
    img = flat.reshape(bins, bins)
    img[~np.isfinite(img)] = np.nan
    return img, [lo[0], hi[0], lo[1], hi[1]]


def _occupancy(out: Path, scenario: Any, trial: dict[str, Any], occ: np.ndarray) -> Path:
    from anatomap.planner.metrics import pr_curve

    plt = _plt()
    pts = scenario.anatomy.eval_points_mm
    labels = scenario.anatomy.eval_labels
    tumor = scenario.tumor_points_mm
    fig, axes = plt.subplots(1, 3, figsize=(14, 4.5))
    for ax, (a, b, name) in zip(
        axes[:2], [(0, 2, "top view (x–z)"), (0, 1, "side view (x–y)")], strict=True
    ):
        img, ext = _max_projection(pts, occ, a, b)
        im = ax.imshow(
            img, origin="lower", extent=ext, cmap="viridis", vmin=0, vmax=1, aspect="auto"
        )
        if len(tumor):
            ax.scatter(tumor[:, a], tumor[:, b], s=1, color="lime", alpha=0.3, label="true tumors")
        ax.set_title(f"occupancy, {name}")
        ax.set_xlabel("xyz"[a] + " (mm)")
        ax.set_ylabel("xyz"[b] + " (mm)")
        fig.colorbar(im, ax=ax, label="P(tumor)")
    if labels.any():
        rec, prec = pr_curve(labels, occ)
        axes[2].plot(rec, prec, color="tab:blue")
    axes[2].axhline(
        float(labels.mean()) if len(labels) else 0, color="gray", ls="--", label="random classifier"
    )
    axes[2].set_xlabel("recall")
    axes[2].set_ylabel("precision")
    axes[2].set_title(f"PR curve, AUPRC {trial['auprc']:.3f}")
    axes[2].legend(fontsize=8)
    fig.suptitle(
        f"Final map of one '{trial['method']}' trial on {scenario.id} (start {trial['start']})"
    )
    return _save(plt, fig, out / "occupancy.png")
