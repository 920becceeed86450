import json

import pytest

from anatomap.cli.entrypoint import main
from anatomap.planner.errors import ConfigError
from anatomap.planner.evaluation import (
    StoredSource,
    compare_to_baseline,
    parse_methods,
    run_evaluation,
    trial_seed,
)
from anatomap.planner.scenario import save_scenario
from anatomap.planner.testing import tiny_config, tiny_scenario


@pytest.fixture(scope="module")
def store(tmp_path_factory):
    root = tmp_path_factory.mktemp("store")
    save_scenario(tiny_scenario(seed=0), root)
    save_scenario(tiny_scenario(seed=1), root)
    return root


def _sources(store):
    return [StoredSource(str(p)) for p in sorted(store.iterdir())]


def test_results_document_and_files(store, tmp_path):
    doc = run_evaluation(
        _sources(store), ["ours", "oracle"], 2, tmp_path, config=tiny_config(), progress=False
    )
    assert len(doc["trials"]) == 2 * 2 * 2
    t = doc["trials"][0]
    for key in (
        "method",
        "scenario",
        "start",
        "seed",
        "arc_length_mm",
        "reached",
        "auprc",
        "positive_rate",
        "iterations",
        "path",
        "detection_curve",
        "timings",
    ):
        assert key in t
    on_disk = json.loads((tmp_path / "results.json").read_text())
    assert on_disk["config"]["episode"]["map"]["hinges"] == [9, 9, 6]
    for name in (
        "summary.md",
        "arc_length.png",
        "planning_iteration.png",
        "occupancy.png",
        "detection.png",
    ):
        assert (tmp_path / name).stat().st_size > 0
    # Every method starts each trial from the same vertex.
    by_trial = {}
    for t in doc["trials"]:
        by_trial.setdefault((t["scenario"], t["start_index"]), set()).add(t["start"])
    assert all(len(s) == 1 for s in by_trial.values())
    assert doc["summary"]["oracle"]["ratio_to_oracle"] == pytest.approx(1.0)


def test_same_seed_same_trials(store):
    kw = {"config": tiny_config(), "progress": False, "figures": False}
    a = run_evaluation(_sources(store), ["astar-distance"], 2, None, seed=5, **kw)
    b = run_evaluation(_sources(store), ["astar-distance"], 2, None, seed=5, **kw)
    strip = [
        {k: v for k, v in t.items() if k not in ("timings", "per_iteration")} for t in a["trials"]
    ]
    assert strip == [
        {k: v for k, v in t.items() if k not in ("timings", "per_iteration")} for t in b["trials"]
    ]
    assert trial_seed(5, "x", 0) != trial_seed(5, "x", 1)


def test_regression_gate(store):
    doc = run_evaluation(
        _sources(store)[:1], ["ours"], 1, None, config=tiny_config(), progress=False, figures=False
    )
    assert compare_to_baseline(doc, doc, 0.0) == []
    better = json.loads(json.dumps(doc))
    better["summary"]["ours"]["arc_length_mm_mean"] /= 2
    problems = compare_to_baseline(doc, better, 0.1)
    assert problems and "arc length" in problems[0]


def test_parse_methods():
    assert parse_methods("all")[0] == "ours"
    with pytest.raises(ConfigError, match="unknown method"):
        parse_methods("ours,nope")


def test_evaluate_command_with_gate(store, tmp_path, capsys):
    cfg = tmp_path / "cfg.json"
    cfg.write_text(json.dumps(tiny_config().to_dict()))

    def args(out, *extra):
        return [
            "evaluate",
            "--store",
            str(store),
            "--starts",
            "1",
            "--methods",
            "ours",
            "--out",
            str(out),
            "--workers",
            "1",
            "--no-figures",
            "--config",
            str(cfg),
            *extra,
        ]

    assert main(args(tmp_path / "a")) == 0
    assert "| ours |" in capsys.readouterr().out
    base = tmp_path / "a" / "results.json"
    doc = json.loads(base.read_text())
    assert main(args(tmp_path / "b", "--baseline", str(base))) == 0
    doc["summary"]["ours"]["arc_length_mm_mean"] /= 3  # a baseline we can no longer meet
    base.write_text(json.dumps(doc))
    assert main(args(tmp_path / "c", "--baseline", str(base))) == 1
    assert "regression gate FAILED" in capsys.readouterr().err
    assert main(["evaluate", "--store", str(tmp_path / "missing"), "--out", str(tmp_path)]) == 2


def test_results_do_not_depend_on_worker_count(store):
    from anatomap.planner.evaluation import make_executor

    kw = {"config": tiny_config(), "progress": False, "figures": False}
    src = _sources(store)[:1]
    a = run_evaluation(src, ["ours"], 2, None, **kw)
    ex = make_executor(2)
    try:
        b = run_evaluation(src, ["ours"], 2, None, executor=ex, **kw)
    finally:
        ex.shutdown()

    def strip(doc):
        return [
            {k: v for k, v in t.items() if k not in ("timings", "per_iteration")}
            for t in doc["trials"]
        ]

    assert strip(a) == strip(b)
