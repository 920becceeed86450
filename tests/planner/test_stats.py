"""Paired statistics on a hand-made results file: known ratios, CIs and win counts."""

from __future__ import annotations

import json
import math
from pathlib import Path
from typing import Any

import pytest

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
