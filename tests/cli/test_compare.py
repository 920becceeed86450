"""``anatomap compare`` on two hand-made results files: paired table, JSON, errors."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import pytest

from anatomap.cli.entrypoint import main


def _trial(method: str, k: int, arc: float, reached: bool = True, auprc: float = 0.5) -> dict:
    return {
        "method": method,
        "scenario": f"s{k % 3}",
        "start_index": k // 3,
        "seed": 500 + k,
        "arc_length_mm": arc,
        "reached": reached,
        "auprc": auprc,
    }


def _write(path: Path, trials: list[dict], lam: float = 7000.0) -> Path:
    path.write_text(
        json.dumps({"config": {"episode": {"planner": {"lam": lam}}}, "trials": trials})
    )
    return path


@pytest.fixture
def runs(tmp_path: Path) -> tuple[Path, Path]:
    a_trials, b_trials = [], []
    for k in range(6):
        a_trials.append(_trial("ours", k, 100.0 + 10 * k))
        b_trials.append(_trial("ours", k, 0.8 * (100.0 + 10 * k), auprc=0.55))
        a_trials.append(_trial("astar-distance", k, 200.0 + k))
        # B: the same lengths, except trial 5 unreached (left out of the pairs).
        b_trials.append(_trial("astar-distance", k, 200.0 + k, reached=k != 5))
    a_trials.append(_trial("oracle", 0, 50.0))  # only in A: not compared
    return _write(tmp_path / "a.json", a_trials), _write(tmp_path / "b.json", b_trials, lam=1.0)


def test_compare_table(runs, capsys) -> None:
    a, b = runs
    assert main(["compare", str(a), str(b)]) == 0
    out = capsys.readouterr().out
    assert "episode.planner.lam: A 7000.0, B 1.0" in out
    assert (
        "| ours | 6 | 6 | 6 | 6 | 3 | 0.800 [0.800, 0.800] | [0.800, 0.800] | 6/0/0 | +0.050 "
        "[0.050, 0.050] | [0.050, 0.050] | B shorter | B shorter |"
    ) in out
    assert (
        "| astar-distance | 6 | 6 | 5 | 5 | 3 | 1.000 [1.000, 1.000] | [1.000, 1.000] | 0/0/5 |"
    ) in out
    assert "not separated | not separated |" in out
    assert "in one run only (not compared): oracle" in out


def test_compare_json_subprocess(runs) -> None:
    a, b = runs
    res = subprocess.run(
        [sys.executable, "-m", "anatomap.cli.entrypoint", "compare", str(b), str(a), "--json"],
        capture_output=True,
        text=True,
        check=True,
    )
    doc = json.loads(res.stdout)
    ours = doc["methods"]["ours"]
    assert ours["ratio"] == pytest.approx(1.25)  # A / B the other way round
    assert ours["verdict"] == "B longer" and ours["losses"] == 6
    assert doc["config_differences"] == [{"key": "episode.planner.lam", "a": 1.0, "b": 7000.0}]


def test_compare_errors(runs, tmp_path, capsys) -> None:
    a, _ = runs
    missing = tmp_path / "nope" / "results.json"
    assert main(["compare", str(a), str(missing)]) == 2
    assert f"{missing}: no such file" in capsys.readouterr().err
    bad = tmp_path / "bad.json"
    bad.write_text("{not json")
    assert main(["compare", str(bad), str(a)]) == 2
    assert f"{bad}: not valid JSON" in capsys.readouterr().err
    other = tmp_path / "other.json"
    other.write_text(json.dumps({"jobs": []}))
    assert main(["compare", str(a), str(other)]) == 2
    assert f"{other}: not a results.json (no 'trials' list)" in capsys.readouterr().err
    lacking = _write(tmp_path / "lacking.json", [{"method": "ours", "scenario": "s0"}])
    assert main(["compare", str(a), str(lacking)]) == 2
    assert "lacking.json: trial 0 lacks start_index, seed, reached, arc_length_mm" in (
        capsys.readouterr().err
    )
    disjoint = _write(tmp_path / "disjoint.json", [_trial("ours", 40, 1.0)])
    assert main(["compare", str(a), str(disjoint)]) == 2
    err = capsys.readouterr().err
    assert "have no trial in common" in err and "disjoint.json" in err
    assert main(["compare", str(a), str(a), "--methods", "ours,nope"]) == 2
    assert "--methods: not in both" in capsys.readouterr().err
    assert main(["compare", str(tmp_path), str(a)]) == 2
    assert "is a directory" in capsys.readouterr().err


def test_compare_shows_the_ci_over_scenarios(tmp_path, capsys) -> None:
    # 3 scenarios × 4 starts: B is shorter on every start of two scenarios and longer on
    # the third, nearly the same ratio on each start of a scenario. Over these trials B is
    # shorter; over scenarios it is not separated.
    factor = {"s0": 0.5, "s1": 0.6, "s2": 1.1}
    a_trials, b_trials = [], []
    for s, f in factor.items():
        for j in range(4):
            ref = 100.0 + 20 * j
            a_trials.append({**_trial("ours", 0, ref), "scenario": s, "start_index": j})
            b = {**_trial("ours", 0, f * ref * (1 + 0.01 * j)), "scenario": s, "start_index": j}
            b_trials.append(b)
    a = _write(tmp_path / "a.json", a_trials)
    b = _write(tmp_path / "b.json", b_trials)
    from anatomap.planner.evaluation.stats import compare_runs

    r = compare_runs(a_trials, b_trials)["ours"]
    assert r["n_scenarios"] == 3 and r["verdict"] == "shorter"
    assert r["ci_scenario_high"] - r["ci_scenario_low"] > r["ci_high"] - r["ci_low"]
    assert main(["compare", str(a), str(b)]) == 0
    out = capsys.readouterr().out
    assert "| pairs | scenarios | ratio B/A [95% CI] | CI over scenarios | W/L/T (B) |" in out
    assert "| ΔAUPRC CI over scenarios | verdict | verdict over scenarios |" in out
    lo, hi = r["ci_scenario_low"], r["ci_scenario_high"]
    assert (
        f"| ours | 12 | 12 | 12 | 12 | 3 | {r['ratio']:.3f} [{r['ci_low']:.3f}, "
        f"{r['ci_high']:.3f}] | [{lo:.3f}, {hi:.3f}] | 8/4/0 |"
    ) in out
    assert "| B shorter | not separated |" in out
    assert main(["compare", str(a), str(b), "--json"]) == 0
    doc = json.loads(capsys.readouterr().out)["methods"]["ours"]
    assert doc["n_scenarios"] == 3
    assert (doc["ci_scenario_low"], doc["ci_scenario_high"]) == pytest.approx((lo, hi))
    assert (doc["verdict"], doc["verdict_scenarios"]) == ("B shorter", "not separated")
