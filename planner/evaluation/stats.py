"""Paired statistics of evaluation trials: ratios of sums with bootstrap CIs.

Trials are *paired*: the trial key is ``(scenario, start_index, seed)`` and every method
runs every trial from the same start vertex. The rules (issue 10):

- an unreached trial (the detection target never crossed) has no arc length to the
  target; it is never averaged into a length. Lengths are summarised over reached
  trials only and unreached trials are listed apart with their stop reason;
- method A against reference R is the **ratio of sums** ``Σ arc(A) / Σ arc(R)`` over the
  trials *both* reached (< 1: A is shorter), with a bootstrap 95 % CI over the pairs
  and win / loss / tie counts (win: A strictly shorter on the pair; a tie is a
  difference within :data:`TIE_MM`);
- AUPRC exists for every trial: its mean has a bootstrap CI, and a method's paired
  AUPRC difference to a reference (``mean(A − R)`` over all paired trials) has one too.

Two CIs per paired figure, from the same trials:

- the **trial CI** (``ci_low`` / ``ci_high``, ``auprc_diff_ci_*``) resamples the paired
  trials. It says whether the two planners differ *on these scenarios*: a suite is N
  scenarios × a few starts, and starts on one scenario are strongly correlated, so this
  CI is conditional on the scenarios drawn. Planners are ranked on it (issue 10);
- the **scenario CI** (``ci_scenario_low`` / ``ci_scenario_high``,
  ``auprc_diff_ci_scenario_*``) resamples *scenarios* with replacement, each bringing
  all its paired trials (a cluster bootstrap). It says what to expect on new scenarios
  of the same kind, and is usually wider; read it before generalising a ranking beyond
  the suite. The cluster bootstrap of a ratio of sums is the paired bootstrap of the
  per-scenario sums (the AUPRC mean difference: per-scenario sum of differences over
  per-scenario count), so both use :func:`bootstrap_ci`; scenarios are taken in sorted
  id order. Fewer than two scenarios give NaN.

CIs come from :func:`scipy.stats.bootstrap` (``paired=True`` for two samples), BCa with
:data:`N_RESAMPLES` resamples and a fixed seed (:data:`BOOTSTRAP_SEED`), so the same
trials always give the same interval. BCa is undefined when the jackknife has no spread
(e.g. every pair has the same ratio); the interval then falls back to the percentile
method, and with fewer than two observations it is NaN.

The same functions serve ``summary.md`` (:func:`~anatomap.planner.evaluation.sweep.summarize`),
``anatomap compare`` (:func:`compare_runs`) and the regression gate
(:func:`~anatomap.planner.evaluation.sweep.compare_to_baseline`).
"""

from __future__ import annotations

import math
import warnings
from collections.abc import Callable, Iterable, Mapping, Sequence
from typing import Any

import numpy as np
from numpy.typing import NDArray

from anatomap.planner.errors import ConfigError

__all__ = [
    "BOOTSTRAP_SEED",
    "CONFIDENCE",
    "N_RESAMPLES",
    "TIE_MM",
    "TrialKey",
    "arc_length_stats",
    "bootstrap_ci",
    "compare_runs",
    "config_differences",
    "has_setting",
    "identity_stats",
    "index_trials",
    "mean_ci",
    "pair_up",
    "paired_stats",
    "trial_key",
    "verdict",
]

#: Bootstrap resamples per interval.
N_RESAMPLES = 10_000
#: Seed of every bootstrap (fixed: the same trials give the same CI).
BOOTSTRAP_SEED = 20230
#: Two-sided confidence level of every interval.
CONFIDENCE = 0.95
#: Paired arc lengths closer than this (mm) are a tie, neither a win nor a loss.
TIE_MM = 1e-6

TrialKey = tuple[str, int, int]


def trial_key(trial: Mapping[str, Any]) -> TrialKey:
    """``(scenario, start_index, seed)``: the trial every method runs."""
    return (str(trial["scenario"]), int(trial["start_index"]), int(trial["seed"]))


def index_trials(
    trials: Iterable[Mapping[str, Any]], method: str | None = None, *, where: str = "trials"
) -> dict[TrialKey, Mapping[str, Any]]:
    """Trials of ``method`` (all if None) by :func:`trial_key`; a duplicate key is an error."""
    out: dict[TrialKey, Mapping[str, Any]] = {}
    for t in trials:
        if method is not None and t["method"] != method:
            continue
        key = trial_key(t)
        if key in out:
            raise ConfigError(
                f"{where}: trial {key} of method {t['method']!r} appears twice "
                "(scenario, start_index, seed must be unique per method)"
            )
        out[key] = t
    return out


def _finite(values: Iterable[Any]) -> NDArray[np.float64]:
    arr = np.asarray([v for v in values if v is not None], dtype=np.float64)
    return arr[np.isfinite(arr)]


def bootstrap_ci(
    data: Sequence[NDArray[np.float64]],
    statistic: Callable[..., Any],
    *,
    paired: bool = False,
) -> tuple[float, float]:
    """95 % bootstrap CI of ``statistic(*data, axis=-1)`` (vectorised).

    BCa, falling back to the percentile method when BCa degenerates (NaN bounds, e.g.
    all-equal data); ``(nan, nan)`` with fewer than two observations.
    """
    from scipy import stats

    n = len(data[0])
    if n < 2:
        return math.nan, math.nan
    low = high = math.nan
    for method in ("BCa", "percentile"):
        with warnings.catch_warnings():
            # scipy warns (DegenerateDataWarning) when BCa is undefined; we fall back.
            warnings.simplefilter("ignore")
            with np.errstate(all="ignore"):
                res = stats.bootstrap(
                    tuple(data),
                    statistic,
                    paired=paired,
                    vectorized=True,
                    n_resamples=N_RESAMPLES,
                    confidence_level=CONFIDENCE,
                    method=method,
                    random_state=np.random.default_rng(BOOTSTRAP_SEED),
                )
        low, high = float(res.confidence_interval.low), float(res.confidence_interval.high)
        if math.isfinite(low) and math.isfinite(high):
            break
    # All-equal data: the percentile interval is that value, up to float rounding.
    point = float(statistic(*data, axis=-1))
    if math.isfinite(point) and math.isclose(low, high, rel_tol=1e-12, abs_tol=1e-12):
        low = high = point
    return low, high


def _mean(x: NDArray[np.float64], axis: int = -1) -> Any:
    return np.mean(x, axis=axis)


def _ratio_of_sums(a: NDArray[np.float64], b: NDArray[np.float64], axis: int = -1) -> Any:
    with np.errstate(divide="ignore", invalid="ignore"):
        return np.sum(a, axis=axis) / np.sum(b, axis=axis)


def mean_ci(values: Iterable[Any]) -> dict[str, Any]:
    """``{"n", "mean", "ci_low", "ci_high"}`` of the finite ``values`` (NaN when empty)."""
    arr = _finite(values)
    if arr.size == 0:
        return {"n": 0, "mean": math.nan, "ci_low": math.nan, "ci_high": math.nan}
    low, high = bootstrap_ci([arr], _mean)
    return {"n": int(arr.size), "mean": float(arr.mean()), "ci_low": low, "ci_high": high}


def arc_length_stats(values: Iterable[Any]) -> dict[str, Any]:
    """``{"n", "mean", "median", "q1", "q3", "std"}`` of the given (reached) arc lengths."""
    arr = _finite(values)
    if arr.size == 0:
        nan = math.nan
        return {"n": 0, "mean": nan, "median": nan, "q1": nan, "q3": nan, "std": nan}
    q1, med, q3 = (float(v) for v in np.percentile(arr, [25.0, 50.0, 75.0]))
    return {
        "n": int(arr.size),
        "mean": float(arr.mean()),
        "median": med,
        "q1": q1,
        "q3": q3,
        "std": float(arr.std(ddof=1)) if arr.size > 1 else 0.0,
    }


def verdict(ci_low: float, ci_high: float) -> str:
    """``"shorter"`` when the ratio's CI lies wholly below 1, ``"longer"`` wholly above,
    else ``"not separated"`` (also when the CI is undefined)."""
    if math.isfinite(ci_high) and ci_high < 1.0:
        return "shorter"
    if math.isfinite(ci_low) and ci_low > 1.0:
        return "longer"
    return "not separated"


def _per_scenario(
    scenarios: Sequence[str], *columns: NDArray[np.float64]
) -> list[NDArray[np.float64]]:
    """Each column summed per scenario, scenarios in sorted id order (the clusters of
    the scenario bootstrap)."""
    if not len(scenarios):
        return [np.zeros(0) for _ in columns]
    _, inverse = np.unique(np.asarray(scenarios, dtype=str), return_inverse=True)
    n = int(inverse.max()) + 1
    return [np.bincount(inverse, weights=c, minlength=n).astype(np.float64) for c in columns]


def paired_stats(pairs: Sequence[tuple[Mapping[str, Any], Mapping[str, Any]]]) -> dict[str, Any]:
    """Statistics of ``(method_trial, reference_trial)`` pairs (the same trial key).

    Returns ``{"n_pairs", "ratio", "ci_low", "ci_high", "wins", "losses", "ties",
    "auprc_diff", "auprc_diff_ci_low", "auprc_diff_ci_high", "n_auprc_pairs",
    "reached_method", "reached_reference", "verdict", "n_scenarios", "ci_scenario_low",
    "ci_scenario_high", "auprc_diff_ci_scenario_low", "auprc_diff_ci_scenario_high",
    "n_auprc_scenarios", "verdict_scenarios"}``. The length figures use the pairs *both*
    reached (``n_pairs`` of them, over ``n_scenarios`` scenarios); ``ratio`` is
    Σ method / Σ reference over those. The AUPRC difference is mean(method − reference)
    over every pair with both finite (``n_auprc_pairs``, over ``n_auprc_scenarios``).
    The ``*_scenario_*`` CIs resample scenarios (``trial["scenario"]``) instead of
    trials (see the module docstring); ``verdict_scenarios`` is :func:`verdict` of the
    scenario CI.
    """
    both = [(a, b) for a, b in pairs if a["reached"] and b["reached"]]
    arc_a = np.asarray([a["arc_length_mm"] for a, _ in both], dtype=np.float64)
    arc_b = np.asarray([b["arc_length_mm"] for _, b in both], dtype=np.float64)
    scen = [str(a["scenario"]) for a, _ in both]
    sum_a, sum_b = _per_scenario(scen, arc_a, arc_b)
    ratio = math.nan
    low = high = math.nan
    s_low = s_high = math.nan
    if both and float(arc_b.sum()) > 0:
        ratio = float(arc_a.sum() / arc_b.sum())
        low, high = bootstrap_ci([arc_a, arc_b], _ratio_of_sums, paired=True)
        s_low, s_high = bootstrap_ci([sum_a, sum_b], _ratio_of_sums, paired=True)
    diff = arc_a - arc_b
    au = np.asarray([(a.get("auprc"), b.get("auprc")) for a, b in pairs], dtype=np.float64).reshape(
        -1, 2
    )
    ok = np.asarray(np.isfinite(au).all(axis=1), dtype=bool)
    au = au[ok]
    d = mean_ci(au[:, 0] - au[:, 1])
    au_scen = [str(a["scenario"]) for (a, _), keep in zip(pairs, ok.tolist(), strict=True) if keep]
    d_sum, d_n = _per_scenario(au_scen, au[:, 0] - au[:, 1], np.ones(len(au)))
    d_low = d_high = math.nan
    if len(au):
        d_low, d_high = bootstrap_ci([d_sum, d_n], _ratio_of_sums, paired=True)
    return {
        "n_pairs": len(both),
        "ratio": ratio,
        "ci_low": low,
        "ci_high": high,
        "wins": int(np.sum(diff < -TIE_MM)),
        "losses": int(np.sum(diff > TIE_MM)),
        "ties": int(np.sum(np.abs(diff) <= TIE_MM)),
        "auprc_diff": d["mean"],
        "auprc_diff_ci_low": d["ci_low"],
        "auprc_diff_ci_high": d["ci_high"],
        "n_auprc_pairs": d["n"],
        "reached_method": sum(bool(a["reached"]) for a, _ in pairs),
        "reached_reference": sum(bool(b["reached"]) for _, b in pairs),
        "verdict": verdict(low, high),
        "n_scenarios": len(sum_a),
        "ci_scenario_low": s_low,
        "ci_scenario_high": s_high,
        "auprc_diff_ci_scenario_low": d_low,
        "auprc_diff_ci_scenario_high": d_high,
        "n_auprc_scenarios": len(d_n),
        "verdict_scenarios": verdict(s_low, s_high),
    }


def identity_stats(trials: Sequence[Mapping[str, Any]]) -> dict[str, Any]:
    """:func:`paired_stats` of a method against itself, without a bootstrap: ratio 1
    (trial and scenario CIs [1, 1]) over its reached trials, AUPRC difference 0."""
    reached = sum(bool(t["reached"]) for t in trials)
    n_au = len(_finite(t.get("auprc") for t in trials))
    one = 1.0 if reached else math.nan
    zero = 0.0 if n_au else math.nan
    scenarios = {str(t["scenario"]) for t in trials if t["reached"]}
    au_scenarios = {
        str(t["scenario"])
        for t in trials
        if t.get("auprc") is not None and math.isfinite(float(t["auprc"]))
    }
    return {
        "n_pairs": reached,
        "ratio": one,
        "ci_low": one,
        "ci_high": one,
        "wins": 0,
        "losses": 0,
        "ties": reached,
        "auprc_diff": zero,
        "auprc_diff_ci_low": zero,
        "auprc_diff_ci_high": zero,
        "n_auprc_pairs": n_au,
        "reached_method": reached,
        "reached_reference": reached,
        "verdict": "not separated",
        "n_scenarios": len(scenarios),
        "ci_scenario_low": one,
        "ci_scenario_high": one,
        "auprc_diff_ci_scenario_low": zero,
        "auprc_diff_ci_scenario_high": zero,
        "n_auprc_scenarios": len(au_scenarios),
        "verdict_scenarios": "not separated",
    }


def pair_up(
    a: Mapping[TrialKey, Mapping[str, Any]], b: Mapping[TrialKey, Mapping[str, Any]]
) -> list[tuple[Mapping[str, Any], Mapping[str, Any]]]:
    """``(a[k], b[k])`` for the keys in both, in sorted key order."""
    return [(a[k], b[k]) for k in sorted(set(a) & set(b))]


_IGNORED_CONFIG = {"command", "python", "anatomap_version", "scenarios"}


def _flatten(d: Any, prefix: str = "") -> dict[str, Any]:
    if not isinstance(d, Mapping):
        return {prefix: d}
    out: dict[str, Any] = {}
    for k, v in d.items():
        out.update(_flatten(v, f"{prefix}.{k}" if prefix else str(k)))
    return out


def config_differences(a: Mapping[str, Any], b: Mapping[str, Any]) -> list[tuple[str, Any, Any]]:
    """``(dotted key, value in a, value in b)`` for each setting that differs between two
    results.json ``config`` sections (episode settings, methods, starts, seed, suite;
    scenarios compared by id, not path; version, Python and command line ignored)."""
    fa = _flatten({k: v for k, v in a.items() if k not in _IGNORED_CONFIG})
    fb = _flatten({k: v for k, v in b.items() if k not in _IGNORED_CONFIG})
    ids_a = [s.get("id") for s in a.get("scenarios", []) if isinstance(s, Mapping)]
    ids_b = [s.get("id") for s in b.get("scenarios", []) if isinstance(s, Mapping)]
    if ids_a != ids_b:
        fa["scenarios(ids)"], fb["scenarios(ids)"] = ids_a, ids_b
    out = []
    for k in sorted(set(fa) | set(fb)):
        # A setting one side lacks reads as None (unset): a setting added since, at its
        # unset default, is no difference.
        va, vb = fa.get(k), fb.get(k)
        if va != vb:
            out.append((k, va, vb))
    return out


def has_setting(config: Mapping[str, Any], key: str) -> bool:
    """Whether a results.json ``config`` section holds the dotted ``key`` of
    :func:`config_differences` (False for a setting added since it was written)."""
    if key == "scenarios(ids)":
        return True
    node: Any = config
    for part in key.split("."):
        if not isinstance(node, Mapping) or part not in node:
            return False
        node = node[part]
    return True


def compare_runs(
    a_trials: Sequence[Mapping[str, Any]],
    b_trials: Sequence[Mapping[str, Any]],
    methods: Sequence[str] | None = None,
    *,
    a_name: str = "A",
    b_name: str = "B",
) -> dict[str, dict[str, Any]]:
    """Run B against run A, per method in both: :func:`paired_stats` of B's trials paired
    with A's by ``(scenario, start_index, seed)`` (ratio B / A; < 1: B is shorter), plus
    ``trials_a``, ``trials_b`` (the method's trial counts in each run), ``common`` (trials
    in both) and ``reached_a`` / ``reached_b`` (over the common trials).

    ``methods`` defaults to the methods in both runs, in A's order. Raises
    :class:`ConfigError` when no trial of those methods is in both runs.
    """
    order_a = list(dict.fromkeys(t["method"] for t in a_trials))
    in_b = {t["method"] for t in b_trials}
    if methods is None:
        methods = [m for m in order_a if m in in_b]
    out: dict[str, dict[str, Any]] = {}
    for m in methods:
        ia = index_trials(a_trials, m, where=a_name)
        ib = index_trials(b_trials, m, where=b_name)
        pairs = pair_up(ib, ia)  # (B, A): the ratio is B / A
        row = paired_stats(pairs)
        row.update(
            trials_a=len(ia),
            trials_b=len(ib),
            common=len(pairs),
            reached_b=row.pop("reached_method"),
            reached_a=row.pop("reached_reference"),
        )
        out[m] = row
    if not any(r["common"] for r in out.values()):
        raise ConfigError(
            f"{a_name} and {b_name} have no trial in common (paired by method, scenario, "
            f"start_index and seed; methods compared: {', '.join(methods) or 'none'})"
        )
    return out
