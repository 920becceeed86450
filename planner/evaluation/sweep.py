"""Evaluation sweeps: every method × scenario × start, over a ``concurrent.futures`` executor.

A sweep is a list of scenario *sources* (synthetic layouts or stored scenario
directories), a list of methods and a number of random starts per scenario. Trial
``(scenario, j)`` has seed ``trial_seed(seed, scenario key, j)``, which draws its start
vertex; every method starts there, so methods are compared on the same trials.

Work is split into chunks of starts per scenario so each worker builds a scenario's
sensing world once. Results are written to ``out_dir``:

- ``results.json`` — ``{"config": {...}, "trials": [...]}``;
- ``summary.md`` — the per-method table (see :mod:`anatomap.planner.evaluation.report`);
- ``report.html`` — the same as one self-contained interactive page
  (:mod:`anatomap.planner.evaluation.html_report`);
- figures (PNG), unless ``figures=False``.
"""

from __future__ import annotations

import hashlib
import math
import os
import platform
import time
from collections.abc import Callable, Sequence
from concurrent.futures import Executor, Future, ProcessPoolExecutor, as_completed
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from anatomap.planner import __version__
from anatomap.planner.caching import SCENARIO_CACHE_SIZE, BoundedCache
from anatomap.planner.config import METHODS, EpisodeConfig
from anatomap.planner.episode import EpisodeResult, run_episode, start_vertex_for
from anatomap.planner.errors import ConfigError
from anatomap.planner.planning.registry import available_methods
from anatomap.planner.scenario import Scenario, load_scenario, read_manifest
from anatomap.planner.scenario.synthetic import SyntheticSpec, make_synthetic
from anatomap.planner.sensing.world import build_world
from anatomap.planner.storage import atomic_write_json

__all__ = [
    "BASELINE_TRIAL_FIELDS",
    "GateReport",
    "ScenarioSource",
    "StoredSource",
    "SyntheticSource",
    "baseline_document",
    "compare_to_baseline",
    "make_executor",
    "parse_methods",
    "run_evaluation",
    "source_from_description",
    "summarize",
    "trial_seed",
    "trial_start",
    "write_json_atomic",
    "write_run",
]


@dataclass(frozen=True)
class SyntheticSource:
    """Synthetic layout ``layout`` drawn with ``seed``."""

    layout: int
    seed: int = 0
    spec: SyntheticSpec | None = None

    @property
    def key(self) -> str:
        return f"synthetic-{self.seed}-{self.layout}"

    def load(self) -> Scenario:
        return make_synthetic(self.layout, seed=self.seed, spec=self.spec)


@dataclass(frozen=True)
class StoredSource:
    """A scenario directory in a store."""

    path: str

    @property
    def key(self) -> str:
        return str(read_manifest(self.path)["id"])

    def load(self) -> Scenario:
        return load_scenario(self.path)


ScenarioSource = SyntheticSource | StoredSource


def trial_seed(seed: int, key: str, start_index: int) -> int:
    """Stable 31-bit seed of trial ``start_index`` on scenario ``key``."""
    digest = hashlib.sha256(f"{seed}:{key}:{start_index}".encode()).digest()
    return int.from_bytes(digest[:4], "little") & 0x7FFFFFFF


def trial_start(scenario: Scenario, seed: int, start_index: int) -> tuple[int, int]:
    """``(trial seed, start vertex)`` of trial ``start_index`` on ``scenario`` in a run
    seeded ``seed``: what every method of the trial runs with."""
    s = trial_seed(seed, scenario.id, start_index)
    return s, start_vertex_for(scenario, s)


def parse_methods(spec: str | Sequence[str]) -> list[str]:
    """``"all"`` (every built-in method) or a comma-separated list of registered
    methods (built-in or plugin, :func:`~anatomap.planner.planning.registry.available_methods`)
    → validated method names."""
    names = spec.split(",") if isinstance(spec, str) else list(spec)
    names = [n.strip() for n in names if n.strip()]
    if names == ["all"]:
        return list(METHODS)
    known = available_methods()
    bad = [n for n in names if n not in known]
    if bad or not names:
        raise ConfigError(f"unknown method(s) {bad or names}; choose from all, {', '.join(known)}")
    return names


def make_executor(workers: int | None = None, scheduler: str | None = None) -> Executor | None:
    """A Dask executor when ``scheduler`` is given, else a local process pool.

    ``workers=1`` without a scheduler returns None: run in this process.
    """
    if scheduler:
        from distributed import Client

        return Client(scheduler).get_executor()
    n = workers or os.cpu_count() or 1
    if n <= 1:
        return None
    return ProcessPoolExecutor(max_workers=n, initializer=_single_threaded_blas)


def _single_threaded_blas() -> None:
    """One BLAS thread per worker process: the workers already fill the cores."""
    from threadpoolctl import threadpool_limits

    threadpool_limits(1)


_SCENARIOS: BoundedCache[ScenarioSource, Scenario] = BoundedCache(SCENARIO_CACHE_SIZE)


def _scenario(source: ScenarioSource) -> Scenario:
    """``source.load()``, reused across the chunks a worker process runs."""
    return _SCENARIOS.get_or_create(source, source.load)


def trial_record(result: EpisodeResult, start_index: int) -> dict[str, Any]:
    """The JSON record of one trial (the full path, curve and per-iteration figures)."""
    return {
        "method": result.method,
        "scenario": result.scenario_id,
        "start": result.start_vertex,
        "start_index": start_index,
        "seed": result.seed,
        "arc_length_mm": result.arc_length_mm,
        "total_length_mm": result.total_length_mm,
        "reached": result.reached,
        "stop_reason": result.stop_reason,
        "detection_fraction": result.detection_fraction,
        "reachable_fraction": result.reachable_fraction,
        "auprc": result.auprc,
        "positive_rate": result.positive_rate,
        "iterations": result.iterations,
        "path": result.path,
        "detection_curve": result.detection_curve,
        "timings": result.timings,
        "per_iteration": [
            {
                "arc_length_mm": r.arc_length_mm,
                "detection_fraction": r.detection_fraction,
                "max_ei": r.max_ei,
                "goal": r.goal_vertex,
                "map_update_ms": r.map_update_ms,
                "ei_ms": r.ei_ms,
                "vertex_values_ms": r.vertex_values_ms,
                "search_ms": r.search_ms,
                "stop_ms": r.stop_ms,
                "sensing_ms": r.sensing_ms,
                "residual_mm3": r.residual_mm3,
                "best_cone_mm3": r.best_cone_mm3,
                "hideable_mm3": r.hideable_mm3,
            }
            for r in result.records
        ],
        # Stop-rule figures: under "map" arc_length_mm is the length at the detection
        # target's crossing and total_length_mm the length at the map's stop.
        "stop_rule": result.stop_rule,
        "crossed_target": result.crossed_target,
        "length_beyond_target_mm": (
            result.total_length_mm - result.arc_length_mm if result.crossed_target else math.nan
        ),
        # Per lesion at the stop (see EpisodeResult.lesions).
        "lesions": result.lesions,
    }


#: Key of the one trial record that carries its final map (the occupancy figure's), as
#: a list; :func:`run_evaluation` takes it out before results.json is written.
FIGURE_OCCUPANCY = "_figure_eval_occupancy"


def run_chunk(
    source: ScenarioSource,
    start_indices: Sequence[int],
    methods: Sequence[str],
    config: dict[str, Any],
    seed: int,
    *,
    keep_occupancy: str | None = None,
) -> list[dict[str, Any]]:
    """Run every method on trials ``start_indices`` of ``source`` (the unit of work).

    BLAS runs single-threaded here, in-process or in a worker, so a trial's result does
    not depend on ``--workers`` (threaded reductions round differently). With
    ``keep_occupancy = METHOD``, that method's record of trial 0 also carries its final
    map at the evaluation points (under :data:`FIGURE_OCCUPANCY`), for the figure.
    """
    from threadpoolctl import threadpool_limits

    with threadpool_limits(1):
        scenario = _scenario(source)
        cfg = EpisodeConfig.from_dict(config)
        world = build_world(scenario, cfg)
        out = []
        for j in start_indices:
            s, start = trial_start(scenario, seed, j)
            for m in methods:
                res = run_episode(scenario, m, config=cfg, start_vertex=start, seed=s, world=world)
                rec = trial_record(res, j)
                if m == keep_occupancy and j == 0 and res.eval_occupancy is not None:
                    rec[FIGURE_OCCUPANCY] = res.eval_occupancy.tolist()
                out.append(rec)
        return out


def run_evaluation(
    sources: Sequence[ScenarioSource],
    methods: Sequence[str],
    starts: int,
    out_dir: str | os.PathLike[str] | None,
    *,
    config: EpisodeConfig | None = None,
    seed: int = 0,
    executor: Executor | None = None,
    progress: bool = True,
    figures: bool = True,
    extra_config: dict[str, Any] | None = None,
    log: Callable[[str], None] | None = None,
) -> dict[str, Any]:
    """Run the sweep and write ``results.json``, ``summary.md`` and figures to ``out_dir``.

    Returns the results document (``{"config", "trials", "summary"}``).
    """
    if starts < 1:
        raise ConfigError(f"starts must be >= 1, got {starts}")
    if not sources:
        raise ConfigError("no scenarios to evaluate")
    methods = parse_methods(methods)
    config = config or EpisodeConfig()
    cfg_dict = config.to_dict()
    n_workers = getattr(executor, "_max_workers", None) or 2
    # A chunk builds its scenario's sensing world once (about a second), so chunks are
    # whole scenarios when there are many; with few, a scenario's starts are split so
    # that there are at least 8 chunks per worker: scenarios differ several-fold in
    # cost, and the last chunk to finish runs alone (10 whole-scenario chunks on 2
    # workers left one idle for up to a chunk's time). The trials do not depend on it.
    splits = max(1, math.ceil(8 * max(1, n_workers) / max(1, len(sources))))
    chunk = max(1, math.ceil(starts / splits))
    chunks = [
        (src, list(range(s, min(starts, s + chunk))))
        for src in sources
        for s in range(0, starts, chunk)
    ]
    total = len(sources) * starts * len(methods)
    t0 = time.perf_counter()
    trials: list[dict[str, Any]] = []
    bar = _progress(total, progress)
    # The occupancy figure shows the final map of trial 0 of the first scenario, of
    # "ours" if it runs (else the first method): kept from the sweep, not re-run.
    fig_method = "ours" if "ours" in methods else methods[0]
    keep = [fig_method if figures and src is sources[0] else None for src, _ in chunks]
    try:
        if executor is None:
            for (src, idx), k in zip(chunks, keep, strict=True):
                trials += run_chunk(src, idx, methods, cfg_dict, seed, keep_occupancy=k)
                bar.update(len(idx) * len(methods))
        else:
            futures: list[Future[list[dict[str, Any]]]] = [
                executor.submit(run_chunk, src, idx, methods, cfg_dict, seed, keep_occupancy=k)
                for (src, idx), k in zip(chunks, keep, strict=True)
            ]
            for fut in as_completed(futures):
                got = fut.result()
                trials += got
                bar.update(len(got))
    finally:
        bar.close()
    wall = time.perf_counter() - t0
    figure_trial, figure_occupancy = None, None
    for t in trials:  # one record carries it (see run_chunk); none keeps it in results.json
        occ = t.pop(FIGURE_OCCUPANCY, None)
        if occ is not None:
            figure_trial, figure_occupancy = t, np.asarray(occ, dtype=np.float64)
    order = {m: k for k, m in enumerate(methods)}
    trials.sort(key=lambda t: (t["scenario"], t["start_index"], order[t["method"]]))
    doc: dict[str, Any] = {
        "config": {
            "anatomap_version": __version__,
            "episode": cfg_dict,
            "methods": list(methods),
            "scenarios": [_describe(s) for s in sources],
            "starts": starts,
            "seed": seed,
            "python": platform.python_version(),
            **(extra_config or {}),
        },
        "wall_seconds": wall,
        "trials": trials,
    }
    doc["summary"] = summarize(trials, methods)
    if out_dir is not None:
        from anatomap.planner.evaluation import report

        out = Path(out_dir)
        written = write_run(out, doc)
        if figures:
            report.write_figures(out, doc, sources, config, figure_trial, figure_occupancy)
        if log:
            log("wrote " + ", ".join(str(p) for p in written))
    return doc


def write_run(out_dir: str | os.PathLike[str], doc: dict[str, Any]) -> list[Path]:
    """Write a run's ``results.json``, ``summary.md`` and ``report.html`` to ``out_dir``
    (created if needed), each atomically; returns their paths."""
    from anatomap.planner.evaluation import report
    from anatomap.planner.evaluation.html_report import write_html_report

    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    paths = [out / "results.json", out / "summary.md", out / "report.html"]
    write_json_atomic(paths[0], doc)
    report.write_summary(paths[1], doc)
    write_html_report(paths[2], doc)
    return paths


def _describe(src: ScenarioSource) -> dict[str, Any]:
    if isinstance(src, SyntheticSource):
        return {"kind": "synthetic", "layout": src.layout, "seed": src.seed, "id": src.key}
    return {"kind": "stored", "path": str(src.path), "id": src.key}


def source_from_description(d: dict[str, Any]) -> ScenarioSource:
    """The source a results.json's ``config.scenarios`` entry describes (the inverse of
    what :func:`run_evaluation` records), to run a stored run's trials again."""
    if d.get("kind") == "synthetic":
        return SyntheticSource(layout=int(d["layout"]), seed=int(d["seed"]))
    return StoredSource(str(d["path"]))


def _progress(total: int, enabled: bool) -> Any:
    from tqdm import tqdm

    return tqdm(total=total, desc="trials", unit="trial", disable=not enabled, smoothing=0.1)


def _mean(values: Sequence[float]) -> float:
    arr = np.asarray([v for v in values if v is not None and math.isfinite(v)], dtype=float)
    return float(arr.mean()) if arr.size else math.nan


#: Reference methods the summary pairs every method with (when they were evaluated).
REFERENCES = ("ours", "oracle")


def summarize(
    trials: Sequence[dict[str, Any]], methods: Sequence[str], reference: str = "ours"
) -> dict[str, Any]:
    """Per method: reached count, unreached trials, arc length over reached trials,
    AUPRC with its CI and the paired ratios to ``ours`` and ``oracle`` (see
    :mod:`anatomap.planner.evaluation.stats`).

    Schema per method::

        {"trials", "reached", "unreached": [{"scenario", "start_index", "seed",
         "stop_reason", "detection_fraction", "total_length_mm"}],
         "arc_length_mm": {"n", "mean", "median", "q1", "q3", "std"},   # reached only
         "auprc": {"n", "mean", "ci_low", "ci_high"},                   # all trials
         "paired": {REF: {"n_pairs", "ratio", "ci_low", "ci_high", "wins", "losses",
                          "ties", "auprc_diff", "auprc_diff_ci_low",
                          "auprc_diff_ci_high", "verdict",
                          "n_scenarios", "ci_scenario_low", "ci_scenario_high",
                          "auprc_diff_ci_scenario_low", "auprc_diff_ci_scenario_high",
                          "verdict_scenarios", ...}},   # REF in ("ours", "oracle") run
         "positive_rate_mean", "detection_mean", "median_iteration_ms",
         "separated_from_reference": "shorter" | "longer" | "not separated",
         "lesions": lesion_summary(...)}   # per-lesion found rates (evaluation.lesions)

    ``separated_from_reference`` reads the (trial-level) CI of the paired ratio to
    ``reference``; the ``*_scenario_*`` CIs resample scenarios instead of trials (what
    to expect on new scenarios; see :mod:`anatomap.planner.evaluation.stats`).
    """
    from anatomap.planner.evaluation import stats
    from anatomap.planner.evaluation.lesions import lesion_summary

    by_method = {m: [t for t in trials if t["method"] == m] for m in methods}
    index = {m: stats.index_trials(ts, m) for m, ts in by_method.items()}
    refs = [r for r in dict.fromkeys((reference, *REFERENCES)) if r in by_method]
    rows: dict[str, Any] = {}
    for m in methods:
        ts = by_method[m]
        iters = [it for t in ts for it in t.get("per_iteration", [])]
        it_ms = [
            i["map_update_ms"]
            + i["ei_ms"]
            + i["vertex_values_ms"]
            + i.get("stop_ms", 0.0)
            + i["search_ms"]
            for i in iters
        ]
        paired = {
            ref: (
                stats.identity_stats(ts)
                if ref == m
                else stats.paired_stats(stats.pair_up(index[m], index[ref]))
            )
            for ref in refs
        }
        rows[m] = {
            "trials": len(ts),
            "reached": sum(bool(t["reached"]) for t in ts),
            "unreached": [
                {
                    "scenario": t["scenario"],
                    "start_index": int(t["start_index"]),
                    "seed": int(t["seed"]),
                    "stop_reason": str(t.get("stop_reason", "")),
                    "detection_fraction": float(t.get("detection_fraction", math.nan)),
                    "total_length_mm": float(t.get("total_length_mm", math.nan)),
                }
                for t in ts
                if not t["reached"]
            ],
            "arc_length_mm": stats.arc_length_stats(t["arc_length_mm"] for t in ts if t["reached"]),
            "auprc": stats.mean_ci(t["auprc"] for t in ts),
            "paired": paired,
            "positive_rate_mean": _mean([t.get("positive_rate", math.nan) for t in ts]),
            "detection_mean": _mean([t.get("detection_fraction", math.nan) for t in ts]),
            "median_iteration_ms": float(np.median(it_ms)) if it_ms else math.nan,
            "separated_from_reference": (
                paired[reference]["verdict"] if reference in paired else "not separated"
            ),
            "lesions": lesion_summary(ts),
        }
    return rows


def write_json_atomic(path: str | os.PathLike[str], doc: Any, *, indent: int | None = None) -> None:
    """Write ``doc`` as JSON to ``path``, atomically and durably.

    A thin wrapper of :func:`anatomap.planner.storage.atomic_write_json`. Non-finite
    floats are written as ``NaN`` / ``Infinity`` (Python's JSON dialect, which
    :func:`json.load` reads back); numpy scalars and arrays become plain numbers and lists.
    """
    atomic_write_json(path, doc, allow_nan=True, default=_json_default, indent=indent)


def _json_default(obj: Any) -> Any:
    if isinstance(obj, np.integer):
        return int(obj)
    if isinstance(obj, np.floating):
        return float(obj)
    if isinstance(obj, np.ndarray):
        return obj.tolist()
    raise TypeError(f"not JSON serialisable: {type(obj).__name__}")


#: The per-trial fields a baseline file keeps (see :func:`baseline_document`).
BASELINE_TRIAL_FIELDS = (
    "method",
    "scenario",
    "start_index",
    "seed",
    "reached",
    "arc_length_mm",
    "auprc",
)
BASELINE_FORMAT = "anatomap-baseline/1"


def baseline_document(doc: dict[str, Any]) -> dict[str, Any]:
    """The regression-gate baseline of results document ``doc``: its config and summary
    and, per trial, only :data:`BASELINE_TRIAL_FIELDS` (what the paired gate reads)."""
    return {
        "format": BASELINE_FORMAT,
        "config": doc["config"],
        "summary": doc["summary"],
        "trials": [{k: t[k] for k in BASELINE_TRIAL_FIELDS} for t in doc["trials"]],
    }


@dataclass(frozen=True)
class GateReport:
    """Outcome of :func:`compare_to_baseline`: one line per baseline method (each with
    its paired ratio and CI), the failing ones in ``problems``, and the config settings
    that differ from the baseline's (``(key, baseline value, current value)``)."""

    lines: list[str]
    problems: list[str]
    config_differences: list[tuple[str, Any, Any]]

    @property
    def ok(self) -> bool:
        return not self.problems


def compare_to_baseline(
    doc: dict[str, Any], baseline: dict[str, Any], tolerance: float, *, name: str = "baseline"
) -> GateReport:
    """Gate ``doc`` against ``baseline`` with the paired statistics of :mod:`.stats`.

    Trials are paired by ``(method, scenario, start_index, seed)``. For each method of the
    baseline, over the trials both runs reached: the ratio of sums now / baseline and its
    bootstrap 95 % CI. A method regresses when

    - the ratio exceeds ``1 + tolerance``, or its CI lies wholly above 1 (significantly
      longer, however small the change);
    - its mean AUPRC over the paired trials falls by more than ``tolerance`` (relative);
    - fewer of the paired trials reached the target now, or baseline trials were not
      evaluated now, or the method is missing.

    ``baseline`` is a :func:`baseline_document` (or a whole results.json); it must carry
    per-trial records (``name`` is used in the errors).
    """
    from anatomap.planner.evaluation import stats

    if not 0 <= tolerance < 10:
        raise ConfigError(f"tolerance must be in [0, 10), got {tolerance}")
    base_trials = baseline.get("trials") if isinstance(baseline, dict) else None
    if not isinstance(base_trials, list) or not base_trials:
        raise ConfigError(
            f"{name}: no per-trial records ('trials'); regenerate it with "
            "`anatomap evaluate ... --write-baseline FILE`"
        )
    missing_fields = [
        f
        for f in BASELINE_TRIAL_FIELDS
        if any(f not in t for t in base_trials if isinstance(t, dict))
    ]
    if missing_fields or not all(isinstance(t, dict) for t in base_trials):
        raise ConfigError(f"{name}: trial records lack field(s) {missing_fields or 'all'}")
    base_methods = list(dict.fromkeys(t["method"] for t in base_trials))
    now_trials = doc["trials"]
    lines, problems = [], []
    for m in base_methods:
        ib = stats.index_trials(base_trials, m, where=name)
        inow = stats.index_trials(now_trials, m, where="this run")
        if not inow:
            msg = f"{m}: in the baseline but not evaluated"
            lines.append(msg + ": REGRESSED")
            problems.append(msg)
            continue
        pairs = stats.pair_up(inow, ib)  # (now, baseline): ratio now / baseline
        p = stats.paired_stats(pairs)
        why = []
        lost = len(ib) - len(pairs)
        if lost:
            why.append(f"{lost} baseline trial(s) not evaluated now")
        if p["reached_method"] < p["reached_reference"]:
            why.append(f"reached {p['reached_method']}, baseline {p['reached_reference']}")
        ratio, lo, hi = p["ratio"], p["ci_low"], p["ci_high"]
        if p["reached_reference"] and not math.isfinite(ratio):
            why.append("no trial reached in both runs")
        if math.isfinite(ratio) and ratio > 1 + tolerance:
            why.append(f"length ratio {ratio:.3f} > {1 + tolerance:g}")
        if math.isfinite(lo) and lo > 1:
            why.append("significantly longer (CI above 1)")
        au_base = float(np.mean([b["auprc"] for _, b in pairs])) if pairs else math.nan
        d = p["auprc_diff"]
        if math.isfinite(au_base) and math.isfinite(d) and d < -tolerance * abs(au_base):
            why.append(f"AUPRC fell {-d:.3f} (> {tolerance:g} × baseline {au_base:.3f})")
        line = (
            f"{m}: length now/baseline {_f(ratio, 3)} [95% CI {_f(lo, 3)}, {_f(hi, 3)}] over "
            f"{p['n_pairs']} pair(s), W/L/T {p['wins']}/{p['losses']}/{p['ties']}; "
            f"AUPRC Δ {_f(d, 3, '+')} [{_f(p['auprc_diff_ci_low'], 3)}, "
            f"{_f(p['auprc_diff_ci_high'], 3)}]; reached {p['reached_method']}/{len(pairs)} "
            f"(baseline {p['reached_reference']}/{len(ib)})"
        )
        if why:
            lines.append(f"{line}: REGRESSED ({'; '.join(why)})")
            problems.append(f"{m}: {'; '.join(why)}")
        else:
            lines.append(f"{line}: ok")
    diffs = stats.config_differences(baseline.get("config", {}), doc.get("config", {}))
    return GateReport(lines, problems, diffs)


def _f(x: float, digits: int, sign: str = "") -> str:
    return "nan" if x is None or not math.isfinite(x) else f"{x:{sign}.{digits}f}"
