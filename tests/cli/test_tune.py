"""``anatomap tune`` sets the replanning field the tuned method really reads."""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

import pytest

from anatomap.cli import entrypoint
from anatomap.planner.config import METHODS, EpisodeConfig
from anatomap.planner.errors import ConfigError
from anatomap.planner.evaluation import SyntheticSource, tuning
from anatomap.planner.evaluation.tuning import (
    format_table,
    grid_field,
    grid_search,
    replan_field,
)
from anatomap.planner.scenario import save_scenario
from anatomap.planner.testing import tiny_scenario

SOURCE = SyntheticSource(layout=0)


@pytest.fixture
def runs(monkeypatch) -> list[dict[str, Any]]:
    """Replace the episodes by a stub; collect the config dict of every grid point."""
    seen: list[dict[str, Any]] = []

    def fake_run_chunk(source, starts, methods, config, seed):
        seen.append(config)
        cfg = EpisodeConfig.from_dict(config)
        return [
            {
                "scenario": source.key,
                "start_index": j,
                "seed": seed,
                "method": methods[0],
                "arc_length_mm": cfg.planner.lam + j + 1.0,
                "auprc": 0.5,
                "reached": True,
            }
            for j in starts
        ]

    monkeypatch.setattr(tuning, "run_chunk", fake_run_chunk)
    return seen


def test_every_built_in_method_has_a_replan_field() -> None:
    assert set(tuning.REPLAN_FIELDS) == set(METHODS)
    defaults = EpisodeConfig()
    for method in METHODS:
        field = replan_field(method)
        if field is None:
            continue
        value: Any = defaults
        for key in field:  # a real field of the schema
            value = getattr(value, key)
        assert value is None or isinstance(value, float), (method, field)
    assert replan_field("ours") == ("planner", "replan_mm")
    assert replan_field("gain-rate") == ("methods", "gain_rate", "replan_mm")
    assert replan_field("boustrophedon") == ("methods", "boustrophedon", "replan_mm")
    assert replan_field("ours-noreplan") is None
    with pytest.raises(ConfigError, match="not a built-in method"):
        replan_field("my-plugin")


@pytest.mark.parametrize(
    ("method", "path"),
    [
        ("ours", ("planner", "replan_mm")),
        ("oracle", ("planner", "replan_mm")),
        ("gain-rate", ("methods", "gain_rate", "replan_mm")),
        ("gain-lookahead", ("methods", "gain_lookahead", "replan_mm")),
        ("gain-hideable", ("methods", "gain_hideable", "replan_mm")),
        ("boustrophedon", ("methods", "boustrophedon", "replan_mm")),
    ],
)
def test_threshold_goes_to_the_methods_field(runs, method, path) -> None:
    base = EpisodeConfig().replace(map={"hinges": [9, 9, 6]})
    rows = grid_search(
        SOURCE, [0, 7000], [15, 25], starts=2, method=method, config=base, progress=False
    )
    assert len(runs) == 4
    untouched = base.to_dict()
    for cfg in runs:
        value: Any = cfg
        for key in path:
            value = value[key]
        assert value in (15.0, 25.0)
        if path != ("planner", "replan_mm"):  # the shared field is left alone
            assert cfg["planner"]["replan_mm"] == untouched["planner"]["replan_mm"]
        assert cfg["map"]["hinges"] == [9, 9, 6]
    assert sorted((r["lam"], r["replan_mm"]) for r in rows) == [
        (0.0, 15.0),
        (0.0, 25.0),
        (7000.0, 15.0),
        (7000.0, 25.0),
    ]
    assert {r["replan_field"] for r in rows} == {".".join(path)}
    assert rows[0]["lam"] == 0.0  # best first: the stub's arc length is λ
    table = format_table(rows)
    assert f"replan (cm): {'.'.join(path)}" in table and "| 1.5 |" in table


def test_noreplan_refuses_thresholds_and_tunes_lambda_alone(runs) -> None:
    with pytest.raises(ConfigError, match="ours-noreplan never replans"):
        grid_search(SOURCE, [0, 7000], [20, 40], method="ours-noreplan", progress=False)
    with pytest.raises(ConfigError, match="never replans"):
        grid_field("ours-noreplan", [60])
    assert not runs
    rows = grid_search(SOURCE, [0, 7000], [], starts=1, method="ours-noreplan", progress=False)
    assert [(r["lam"], r["replan_mm"], r["replan_field"]) for r in rows] == [
        (0.0, None, None),
        (7000.0, None, None),
    ]
    assert all(cfg["planner"]["replan_mm"] == 60.0 for cfg in runs)
    assert "| 0 | — |" in format_table(rows)
    assert tuning.default_thresholds("ours-noreplan") == ()
    assert tuning.default_thresholds("gain-rate") == tuning.DEFAULT_THRESHOLDS_MM


def test_bad_thresholds_and_lambdas_name_the_field(runs) -> None:
    with pytest.raises(ConfigError, match=r"methods\.gain_rate\.replan_mm: Input should be"):
        grid_search(SOURCE, [7000], [0], method="gain-rate", progress=False)
    with pytest.raises(ConfigError, match=r"planner\.lam: Input should be greater"):
        grid_search(SOURCE, [-1], [20], method="ours", progress=False)
    assert not runs


def test_tune_cli_runs_the_method_with_its_threshold(tmp_path: Path, capsys) -> None:
    """A real (tiny) grid: gain-rate's rows differ by methods.gain_rate.replan_mm."""
    scn = tiny_scenario(seed=0)
    save_scenario(scn, tmp_path / "store")
    out = tmp_path / "rows.json"
    argv = [
        "tune",
        "--scenario",
        str(tmp_path / "store" / scn.id),
        "--method",
        "gain-rate",
        "--lambdas",
        "7000",
        "--thresholds-mm",
        "8",
        "40",
        "--starts",
        "1",
        "--workers",
        "1",
        "--set",
        "map.hinges=9,9,6",
        "--set",
        "stop.max_iterations=3",
        "--out",
        str(out),
    ]
    assert entrypoint.main(argv) == 0
    printed = capsys.readouterr().out
    assert "threshold → methods.gain_rate.replan_mm" in printed
    doc = json.loads(out.read_text())
    assert doc["replan_field"] == "methods.gain_rate.replan_mm"
    rows = {r["replan_mm"]: r for r in doc["rows"]}
    assert set(rows) == {8.0, 40.0}
    assert {r["replan_field"] for r in doc["rows"]} == {"methods.gain_rate.replan_mm"}
    # three iterations of about the threshold each: the short one travels less (the
    # trials are unreached, so they have no arc length to the target: rows say so)
    assert all(r["reached"] == 0 and r["unreached"] == 1 for r in doc["rows"])
    travelled = {t["replan_mm"]: t["total_length_mm"] for t in doc["trials"]}
    assert travelled[8.0] < travelled[40.0]

    noreplan = [*argv[:4], "ours-noreplan", "--thresholds-mm", "60", "--starts", "1"]
    assert entrypoint.main(noreplan) == 2
    assert "ours-noreplan never replans" in capsys.readouterr().err
