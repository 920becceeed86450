"""Paired statistics on a hand-made results file: known ratios, CIs and win counts."""

from __future__ import annotations

import json
import math
from pathlib import Path
from typing import Any

import numpy as np
import pytest
from scipy import stats as scipy_stats

from anatomap.planner.errors import ConfigError
from anatomap.planner.evaluation import summarize, write_json_atomic
from anatomap.planner.evaluation.report import format_summary
from anatomap.planner.evaluation.stats import (
    compare_runs,
    config_differences,
    mean_ci,
    paired_stats,
    verdict,
)


def _trial(method: str, k: int, arc: float, reached: bool = True, auprc: float = 0.5) -> dict:
    return {
        "method": method,
        "scenario": f"s{k % 2}",
        "start_index": k // 2,
        "seed": 1000 + k,
        "start": 7,
        "arc_length_mm": arc,
        "total_length_mm": arc,
        "reached": reached,
        "stop_reason": "target" if reached else "max_length",
        "detection_fraction": 0.96 if reached else 0.41,
        "auprc": auprc,
        "positive_rate": 0.02,
        "per_iteration": [
            {"map_update_ms": 1.0, "ei_ms": 1.0, "vertex_values_ms": 1.0, "search_ms": 1.0}
        ],
    }


OURS = [100.0, 200.0, 300.0, 400.0, 500.0, 700.0]
OURS_REACHED = [True, True, True, True, True, False]
# mixed: 2 wins (50 < 100, 350 < 400), 1 loss (250 > 200), 1 tie (300); trial 4 mixed
# did not reach (excluded); trial 5 only mixed reached (excluded from the pairs).
MIXED = [50.0, 250.0, 300.0, 350.0, 900.0, 10.0]
MIXED_REACHED = [True, True, True, True, False, True]


def _results_file(tmp_path: Path) -> Path:
    trials = []
    for k in range(6):
        trials.append(_trial("ours", k, OURS[k], OURS_REACHED[k]))
        trials.append(_trial("half", k, OURS[k] / 2, True, auprc=0.6))
        trials.append(_trial("mixed", k, MIXED[k], MIXED_REACHED[k], auprc=0.4 + 0.02 * k))
        trials.append(_trial("never", k, 1000.0, False))
    doc = {
        "config": {"methods": ["ours", "half", "mixed", "never"], "starts": 3, "seed": 0},
        "trials": trials,
    }
    path = tmp_path / "results.json"
    write_json_atomic(path, doc)
    return path


@pytest.fixture
def summary(tmp_path: Path) -> dict[str, Any]:
    doc = json.loads(_results_file(tmp_path).read_text())
    return summarize(doc["trials"], doc["config"]["methods"])


def test_exact_half_ratio_has_a_point_ci(summary: dict[str, Any]) -> None:
    p = summary["half"]["paired"]["ours"]
    # Pairs both reached: trials 0-4 (ours did not reach trial 5).
    assert p["n_pairs"] == 5
    assert p["ratio"] == pytest.approx(0.5)
    assert p["ci_low"] == pytest.approx(0.5) and p["ci_high"] == pytest.approx(0.5)
    assert (p["wins"], p["losses"], p["ties"]) == (5, 0, 0)
    assert p["auprc_diff"] == pytest.approx(0.1)
    assert p["auprc_diff_ci_low"] == pytest.approx(0.1)
    assert p["auprc_diff_ci_high"] == pytest.approx(0.1)
    assert summary["half"]["separated_from_reference"] == "shorter"


def test_mixed_ratio_of_sums_and_wins(summary: dict[str, Any]) -> None:
    p = summary["mixed"]["paired"]["ours"]
    assert p["n_pairs"] == 4  # trial 4: mixed unreached; trial 5: ours unreached
    assert p["ratio"] == pytest.approx((50 + 250 + 300 + 350) / (100 + 200 + 300 + 400))
    assert (p["wins"], p["losses"], p["ties"]) == (2, 1, 1)
    assert p["ci_low"] < p["ratio"] < p["ci_high"]
    assert summary["mixed"]["separated_from_reference"] == "not separated"
    # The same trials give the same interval (fixed bootstrap seed).
    again = summarize(
        [{**t} for t in _mixed_and_ours()],
        ["ours", "mixed"],
    )["mixed"]["paired"]["ours"]
    assert (again["ci_low"], again["ci_high"]) == (p["ci_low"], p["ci_high"])


def _mixed_and_ours() -> list[dict]:
    out = []
    for k in range(6):
        out.append(_trial("ours", k, OURS[k], OURS_REACHED[k]))
        out.append(_trial("mixed", k, MIXED[k], MIXED_REACHED[k], auprc=0.4 + 0.02 * k))
    return out


def test_unreached_trials_are_listed_not_averaged(summary: dict[str, Any]) -> None:
    mixed = summary["mixed"]
    assert (mixed["trials"], mixed["reached"]) == (6, 5)
    arc = mixed["arc_length_mm"]
    reached = [50.0, 250.0, 300.0, 350.0, 10.0]
    assert arc["n"] == 5
    assert arc["mean"] == pytest.approx(sum(reached) / 5)  # the 900 mm trial is not in it
    assert arc["median"] == pytest.approx(250.0)
    assert (arc["q1"], arc["q3"]) == (pytest.approx(50.0), pytest.approx(300.0))
    assert mixed["unreached"] == [
        {
            "scenario": "s0",
            "start_index": 2,
            "seed": 1004,
            "stop_reason": "max_length",
            "detection_fraction": 0.41,
            "total_length_mm": 900.0,
        }
    ]
    # AUPRC exists for every trial: all 6 count.
    assert mixed["auprc"]["n"] == 6
    assert mixed["auprc"]["mean"] == pytest.approx(sum(0.4 + 0.02 * k for k in range(6)) / 6)
    assert mixed["auprc"]["ci_low"] < mixed["auprc"]["mean"] < mixed["auprc"]["ci_high"]
    ours = summary["ours"]
    assert ours["arc_length_mm"]["mean"] == pytest.approx(300.0)  # 700 mm unreached: out
    assert ours["paired"]["ours"]["ratio"] == 1.0
    assert ours["paired"]["ours"]["n_pairs"] == 5
    never = summary["never"]
    assert never["reached"] == 0 and len(never["unreached"]) == 6
    assert math.isnan(never["arc_length_mm"]["mean"])
    assert never["paired"]["ours"]["n_pairs"] == 0
    assert math.isnan(never["paired"]["ours"]["ratio"])
    assert never["separated_from_reference"] == "not separated"
    assert summary["ours"]["median_iteration_ms"] == pytest.approx(4.0)


def test_summary_markdown_lists_unreached(summary: dict[str, Any]) -> None:
    doc = {
        "config": {
            "scenarios": [{"id": "s0"}, {"id": "s1"}],
            "starts": 3,
            "seed": 0,
            "episode": {
                "stop": {"rule": "oracle", "detection_target": 0.95},
                "planner": {"lam": 7000.0, "replan_mm": 60.0},
            },
        },
        "summary": summary,
    }
    text = format_summary(doc)
    assert "| half | 6/6 |" in text
    assert "0.50 [0.50, 0.50]" in text and "5/0/0" in text
    assert "| ratio to ours [95% CI] | CI over scenarios | W/L/T vs ours |" in text
    assert "| ΔAUPRC vs ours [95% CI] | ΔAUPRC CI over scenarios |" in text
    assert "0.50 [0.50, 0.50] | [0.50, 0.50] | 5/0/0 |" in text  # half: both CIs exact
    assert "+0.100 [0.100, 0.100] | [0.100, 0.100] |" in text
    assert "Over scenarios (the CI over scenarios wholly below or above 1): half is " in text
    assert "| mixed | 5/6 |" in text and "2/1/1" in text
    assert "## Unreached trials" in text
    assert "| mixed | s0 | 2 | 1004 | max_length | 41.0 % | 90.0 |" in text
    assert "half is shorter" in text


def test_pairing_and_verdicts() -> None:
    a = [_trial("x", k, 100.0 + k) for k in range(4)]
    b = [_trial("x", k, 2 * (100.0 + k)) for k in range(4)]
    p = paired_stats(list(zip(b, a, strict=True)))
    assert p["ratio"] == pytest.approx(2.0) and p["verdict"] == "longer"
    assert verdict(0.8, 0.95) == "shorter"
    assert verdict(0.9, 1.1) == "not separated"
    assert verdict(math.nan, math.nan) == "not separated"
    one = mean_ci([0.3])
    assert one["n"] == 1 and one["mean"] == 0.3 and math.isnan(one["ci_low"])
    rows = compare_runs(a, b)
    assert rows["x"]["ratio"] == pytest.approx(2.0)
    assert (rows["x"]["reached_a"], rows["x"]["reached_b"], rows["x"]["common"]) == (4, 4, 4)
    other = [{**t, "seed": t["seed"] + 1} for t in b]
    with pytest.raises(ConfigError, match="no trial in common"):
        compare_runs(a, other, a_name="a.json", b_name="b.json")
    with pytest.raises(ConfigError, match="appears twice"):
        compare_runs(a + a[:1], b, a_name="a.json")


def test_config_differences() -> None:
    a = {"episode": {"planner": {"lam": 7000.0}}, "seed": 0, "command": "x", "scenarios": []}
    b = {"episode": {"planner": {"lam": 1.0}}, "seed": 0, "command": "y", "scenarios": []}
    assert config_differences(a, b) == [("episode.planner.lam", 7000.0, 1.0)]
    assert config_differences(a, a) == []


def test_config_differences_read_a_missing_setting_as_unset() -> None:
    a = {"episode": {"prior": {"source": "none"}}}
    b = {"episode": {"prior": {"source": "none", "negative_rate": None}}}
    assert config_differences(a, b) == []
    c = {"episode": {"prior": {"source": "none", "negative_rate": 0.1}}}
    assert config_differences(a, c) == [("episode.prior.negative_rate", None, 0.1)]


def test_has_setting_tells_a_setting_the_config_predates() -> None:
    from anatomap.planner.evaluation.stats import has_setting

    cfg = {"episode": {"map": {"hinges": [17, 17, 12], "prior": None}}}
    assert has_setting(cfg, "episode.map.hinges")
    assert has_setting(cfg, "episode.map.prior")  # present, explicitly unset
    assert not has_setting(cfg, "episode.map.hinge_layout")
    assert not has_setting(cfg, "episode.methods.gain_lesion.floor")
    assert has_setting(cfg, "scenarios(ids)")


# ------------------------------------------------------------ CIs over scenarios
def _pair_trial(method: str, scenario: str, j: int, arc: float, **kw: Any) -> dict:
    return {
        "method": method,
        "scenario": scenario,
        "start_index": j,
        "seed": 100 + j,
        "arc_length_mm": arc,
        "reached": kw.get("reached", True),
        "auprc": kw.get("auprc", 0.5),
    }


def _scipy_ci(x: np.ndarray, y: np.ndarray) -> tuple[float, float]:
    """Σx / Σy's paired BCa CI straight from scipy (the settings the module documents)."""
    res = scipy_stats.bootstrap(
        (x, y),
        lambda a, b, axis: np.sum(a, axis=axis) / np.sum(b, axis=axis),
        paired=True,
        vectorized=True,
        n_resamples=10_000,
        confidence_level=0.95,
        method="BCa",
        random_state=np.random.default_rng(20230),
    )
    return float(res.confidence_interval.low), float(res.confidence_interval.high)


def test_scenario_ci_is_the_cluster_bootstrap_of_per_scenario_sums() -> None:
    # 4 scenarios with 2-4 starts each (unequal clusters), lengths and AUPRCs that vary
    # within and between scenarios; one pair the reference did not reach (left out of the
    # lengths, kept in the AUPRC) and one pair without an AUPRC (left out of it).
    rng = np.random.default_rng(7)
    starts = {"liver-b": 3, "liver-a": 2, "liver-d": 4, "liver-c": 3}
    factor = {"liver-a": 0.6, "liver-b": 0.9, "liver-c": 1.2, "liver-d": 0.75}
    pairs = []
    for s, n in starts.items():
        for j in range(n):
            ref = float(rng.uniform(80, 400))
            arc = factor[s] * ref * float(rng.uniform(0.85, 1.15))
            au_ref = float(rng.uniform(0.3, 0.8))
            au = au_ref + float(rng.normal(0.02 * (factor[s] - 0.8), 0.03))
            pairs.append(
                (
                    _pair_trial("m", s, j, arc, auprc=au),
                    _pair_trial(
                        "ours",
                        s,
                        j,
                        ref,
                        reached=(s, j) != ("liver-d", 1),
                        auprc=math.nan if (s, j) == ("liver-b", 2) else au_ref,
                    ),
                )
            )
    p = paired_stats(pairs)
    # The test's own per-scenario sums, scenarios in sorted id order.
    ids = sorted(starts)
    arc_m = {s: 0.0 for s in ids}
    arc_r = {s: 0.0 for s in ids}
    d_sum = {s: 0.0 for s in ids}
    d_n = {s: 0.0 for s in ids}
    for a, b in pairs:
        if a["reached"] and b["reached"]:
            arc_m[a["scenario"]] += a["arc_length_mm"]
            arc_r[a["scenario"]] += b["arc_length_mm"]
        if math.isfinite(a["auprc"]) and math.isfinite(b["auprc"]):
            d_sum[a["scenario"]] += a["auprc"] - b["auprc"]
            d_n[a["scenario"]] += 1
    lo, hi = _scipy_ci(*(np.array([v[s] for s in ids]) for v in (arc_m, arc_r)))
    d_lo, d_hi = _scipy_ci(*(np.array([v[s] for s in ids]) for v in (d_sum, d_n)))
    assert math.isfinite(lo) and math.isfinite(d_lo)  # BCa defined: no fallback involved
    assert p["n_scenarios"] == 4 and p["n_pairs"] == 11 and p["n_auprc_pairs"] == 11
    assert p["ci_scenario_low"] == pytest.approx(lo, rel=1e-12)
    assert p["ci_scenario_high"] == pytest.approx(hi, rel=1e-12)
    assert p["auprc_diff_ci_scenario_low"] == pytest.approx(d_lo, rel=1e-12)
    assert p["auprc_diff_ci_scenario_high"] == pytest.approx(d_hi, rel=1e-12)
    # The point estimates are the trial-level ones; the intervals are not.
    assert p["ratio"] == pytest.approx(sum(arc_m.values()) / sum(arc_r.values()))
    assert p["auprc_diff"] == pytest.approx(sum(d_sum.values()) / sum(d_n.values()))
    assert (p["ci_low"], p["ci_high"]) != (p["ci_scenario_low"], p["ci_scenario_high"])
    assert p["verdict_scenarios"] == verdict(lo, hi)


def test_one_scenario_has_no_scenario_ci() -> None:
    pairs = [
        (
            _pair_trial("m", "s0", j, 90.0 + 7 * j, auprc=0.5 + 0.01 * j),
            _pair_trial("r", "s0", j, 100.0 + 3 * j),
        )
        for j in range(6)
    ]
    p = paired_stats(pairs)
    assert math.isfinite(p["ci_low"]) and math.isfinite(p["auprc_diff_ci_low"])
    assert p["n_scenarios"] == 1 and p["n_auprc_scenarios"] == 1
    for k in (
        "ci_scenario_low",
        "ci_scenario_high",
        "auprc_diff_ci_scenario_low",
        "auprc_diff_ci_scenario_high",
    ):
        assert math.isnan(p[k]), k
    assert p["verdict_scenarios"] == "not separated"
    none = paired_stats([])
    assert none["n_scenarios"] == 0 and math.isnan(none["ci_scenario_low"])


def test_scenario_ci_is_wider_when_starts_agree_but_scenarios_disagree() -> None:
    # Within a scenario every start gives (nearly) the same ratio; between scenarios it
    # ranges from 0.5 to 1.3. Over these 40 trials the method is shorter; over new
    # scenarios of this kind that does not follow.
    factors = {"s0": 0.5, "s1": 0.7, "s2": 0.9, "s3": 1.3}
    pairs = []
    for s, f in factors.items():
        for j in range(10):
            ref = 100.0 + 10 * j
            pairs.append(
                (
                    _pair_trial(
                        "m", s, j, f * ref * (1 + 0.01 * (j % 3)), auprc=0.5 + 0.1 * (f - 0.9)
                    ),
                    _pair_trial("ours", s, j, ref),
                )
            )
    p = paired_stats(pairs)
    assert p["n_scenarios"] == 4 and p["n_pairs"] == 40
    assert p["ci_scenario_low"] < p["ci_low"] < p["ratio"] < p["ci_high"] < p["ci_scenario_high"]
    assert p["ci_scenario_high"] - p["ci_scenario_low"] > 2 * (p["ci_high"] - p["ci_low"])
    assert (p["verdict"], p["verdict_scenarios"]) == ("shorter", "not separated")
    au_trial = p["auprc_diff_ci_high"] - p["auprc_diff_ci_low"]
    au_scen = p["auprc_diff_ci_scenario_high"] - p["auprc_diff_ci_scenario_low"]
    assert au_scen > 2 * au_trial


def test_summary_carries_the_scenario_cis(summary: dict[str, Any]) -> None:
    # The fixture's trials alternate between scenarios s0 and s1.
    half = summary["half"]["paired"]["ours"]
    assert half["n_scenarios"] == 2
    assert half["ci_scenario_low"] == pytest.approx(0.5)
    assert half["ci_scenario_high"] == pytest.approx(0.5)
    assert half["auprc_diff_ci_scenario_low"] == pytest.approx(0.1)
    assert half["verdict_scenarios"] == "shorter"
    same = summary["ours"]["paired"]["ours"]  # identity_stats: the same keys, exact
    assert set(same) == set(half)
    assert (same["n_scenarios"], same["ci_scenario_low"], same["ci_scenario_high"]) == (2, 1, 1)
    assert same["auprc_diff_ci_scenario_low"] == 0 and same["verdict_scenarios"] == "not separated"
    never = summary["never"]["paired"]["ours"]
    assert never["n_scenarios"] == 0 and math.isnan(never["ci_scenario_low"])
    assert never["n_auprc_scenarios"] == 2 and math.isfinite(never["auprc_diff_ci_scenario_low"])


def test_html_report_shows_the_scenario_cis(summary: dict[str, Any]) -> None:
    from anatomap.planner.evaluation.html_report import render_html_report

    text = render_html_report({"summary": summary, "trials": []})
    assert "<th scope=col>CI over scenarios</th>" in text
    assert "<th scope=col>ΔAUPRC CI over scenarios</th>" in text
    assert "<td>[0.500, 0.500] (2 scenarios; shorter)</td>" in text  # half vs ours
    # separated_from_reference is a verdict string ("not separated" is no "yes").
    assert '<tr data-method="ours">' in text
    ours_row = text.split('<tr data-method="ours">')[1].split("</tr>")[0]
    assert ours_row.endswith("<td>not separated</td>")
    assert "<td>[0.100, 0.100]</td>" in text  # half's ΔAUPRC over scenarios
