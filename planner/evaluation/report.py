"""Reports of an evaluation: ``summary.md`` and the paper's figures as PNG.

- ``arc_length.png`` — mean ± std arc length to the detection target per method (Fig. 4);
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


def format_summary(doc: dict[str, Any]) -> str:
    """The per-method table as Markdown (arc length in cm, as the paper reports it)."""
    summary = doc["summary"]
    cfg = doc["config"]
    lines = [
        "# anatomap evaluation",
        "",
        f"{len(cfg['scenarios'])} scenario(s) × {cfg['starts']} start(s), seed {cfg['seed']}; "
        f"stop rule `{cfg['episode']['stop']['rule']}` at "
        f"{cfg['episode']['stop']['detection_target']:.0%} detection; "
        f"λ = {cfg['episode']['planner']['lam']:g}, replan every "
        f"{cfg['episode']['planner']['replan_mm']:g} mm. "
        f"Wall time {doc.get('wall_seconds', 0):.0f} s.",
        "",
        "| method | reached | arc length (cm) | ratio to ours | ratio to oracle | AUPRC | "
        "positive rate | median iteration (ms) |",
        "|---|---|---|---|---|---|---|---|",
    ]
    for m, r in summary.items():
        lines.append(
            f"| {m} | {r['reached']}/{r['trials']} | "
            f"{_fmt(r['arc_length_mm_mean'] / 10)} ± {_fmt(r['arc_length_mm_std'] / 10)} | "
            f"{_fmt(r['ratio_to_ours'], 2)} | {_fmt(r['ratio_to_oracle'], 2)} | "
            f"{_fmt(r['auprc_mean'], 3)} ± {_fmt(r['auprc_std'], 3)} | "
            f"{_fmt(r['positive_rate_mean'], 4)} | {_fmt(r['median_iteration_ms'], 1)} |"
        )
    lines += [
        "",
        "Arc length: path length until the detection target was crossed (trials that did "
        "not reach it count with the length they travelled, a lower bound; see `reached`). "
        "AUPRC: average precision of the final map over the evaluation points; the "
        "positive rate is the AUPRC of a random classifier.",
        "",
    ]
    return "\n".join(lines)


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
    means = [summary[m]["arc_length_mm_mean"] / 10 for m in names]
    stds = [summary[m]["arc_length_mm_std"] / 10 for m in names]
    fig, ax = plt.subplots(figsize=(7, 4))
    ax.bar(names, means, yerr=stds, capsize=4, color=[COLORS.get(m, "gray") for m in names])
    ax.set_ylabel("arc length to target detection (cm)")
    ax.set_title("Efficiency: total arc length (mean ± std)")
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
