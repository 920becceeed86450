import json

import pytest

from anatomap.cli.entrypoint import main
from anatomap.planner.errors import ConfigError
from anatomap.planner.evaluation import (
    StoredSource,
    baseline_document,
    compare_to_baseline,
    parse_methods,
    run_evaluation,
    trial_seed,
)
from anatomap.planner.evaluation.sweep import BASELINE_TRIAL_FIELDS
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
    oracle = doc["summary"]["oracle"]
    assert oracle["paired"]["oracle"]["ratio"] == pytest.approx(1.0)
    assert oracle["paired"]["oracle"]["n_pairs"] == oracle["reached"]
    assert set(doc["summary"]["ours"]["paired"]) == {"ours", "oracle"}
    assert doc["summary"]["ours"]["arc_length_mm"]["n"] == doc["summary"]["ours"]["reached"]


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


def _worse(doc, factor=1.2, auprc_drop=0.0, unreach=0):
    """``doc`` with every ours trial ``factor`` × longer, AUPRC lowered, some unreached."""
    out = json.loads(json.dumps(doc))
    k = 0
    for t in out["trials"]:
        if t["method"] == "ours":
            t["arc_length_mm"] *= factor
            t["auprc"] -= auprc_drop
            if k < unreach:
                t["reached"] = False
            k += 1
    return out


def test_regression_gate(store):
    doc = run_evaluation(
        _sources(store),
        ["ours", "astar-distance"],
        2,
        None,
        config=tiny_config(),
        progress=False,
        figures=False,
    )
    base = baseline_document(doc)
    assert set(base["trials"][0]) == set(BASELINE_TRIAL_FIELDS)
    same = compare_to_baseline(doc, base, 0.0)
    assert same.ok and same.config_differences == []
    assert len(same.lines) == 2 and all("[95% CI 1.000, 1.000]" in x for x in same.lines)
    # 20 % longer on every trial: over the tolerance and significantly longer.
    worse = compare_to_baseline(_worse(doc, 1.2), base, 0.1)
    assert not worse.ok
    assert worse.problems[0].startswith("ours:") and "1.200 > 1.1" in worse.problems[0]
    assert "CI above 1" in worse.problems[0]
    assert [x.endswith(": ok") for x in worse.lines] == [False, True]
    # 2 % longer on every trial: inside the tolerance, but the CI lies wholly above 1.
    slightly = compare_to_baseline(_worse(doc, 1.02), base, 0.1)
    assert slightly.problems == ["ours: significantly longer (CI above 1)"]
    # AUPRC lower beyond the tolerance; trials no longer reached.
    au = compare_to_baseline(_worse(doc, 1.0, auprc_drop=0.2), base, 0.05)
    assert len(au.problems) == 1 and "AUPRC fell" in au.problems[0]
    lost = compare_to_baseline(_worse(doc, 1.0, unreach=1), base, 0.1)
    assert "reached 3, baseline 4" in lost.problems[0]
    # A baseline without per-trial records is refused, naming the file.
    with pytest.raises(ConfigError, match=r"old\.json: no per-trial records"):
        compare_to_baseline(doc, {"summary": doc["summary"]}, 0.1, name="old.json")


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
    gate = tmp_path / "gate.json"
    assert main(args(tmp_path / "b", "--baseline", str(base), "--write-baseline", str(gate))) == 0
    out = capsys.readouterr().out
    assert "regression gate passed" in out and "ours: length now/baseline 1.000" in out
    written = json.loads(gate.read_text())
    assert set(written) == {"format", "config", "summary", "trials"}
    assert main(args(tmp_path / "b2", "--baseline", str(gate))) == 0
    for t in written["trials"]:
        t["arc_length_mm"] /= 3  # a baseline we can no longer meet
    gate.write_text(json.dumps(written))
    assert main(args(tmp_path / "c", "--baseline", str(gate))) == 1
    captured = capsys.readouterr()
    assert "regression gate FAILED" in captured.err
    assert "ours: length now/baseline 3.000 [95% CI" in captured.out
    old = tmp_path / "old.json"
    old.write_text(json.dumps({"summary": {}}))
    assert main(args(tmp_path / "d", "--baseline", str(old))) == 2
    assert f"--baseline {old}: not a baseline" in capsys.readouterr().err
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


def test_suite_arguments(tmp_path, capsys):
    out = str(tmp_path / "o")
    assert main(["evaluate", "--out", out]) == 2
    assert "one of --synthetic, --store or --suite is required" in capsys.readouterr().err
    assert main(["evaluate", "--suite", "synthetic-large", "--seed", "3", "--out", out]) == 2
    assert "fixes its seed (0); develop on a -dev twin" in capsys.readouterr().err
    assert main(["evaluate", "--suite", "synthetic-dev", "--store", out, "--out", out]) == 2
    assert "not with --synthetic, --scenarios or --store" in capsys.readouterr().err
    from anatomap.cli.commands.evaluate import SUITES

    assert {n: (s.kind, s.count, s.starts, s.seed) for n, s in SUITES.items()} == {
        "synthetic-large": ("synthetic", 30, 10, 0),
        "synthetic-dev": ("synthetic", 30, 10, 1),
        "phantoms": ("phantoms", 12, 10, 10),
        "phantoms-dev": ("phantoms", 12, 10, 11),
        "phantoms-large": ("phantoms", 30, 10, 10),
    }


def test_phantom_suite_generates_ingests_and_evaluates(tmp_path, capsys):
    """A reduced ``phantoms-dev`` suite through the real pipeline: varied phantoms written
    as NIfTI, ingested into a store, evaluated; run again, the store is reused."""
    cfg = tmp_path / "cfg.json"
    cfg.write_text(json.dumps(tiny_config().to_dict()))
    out = tmp_path / "run"
    args = [
        "evaluate", "--suite", "phantoms-dev", "--layouts", "1", "--starts", "1",
        "--methods", "ours", "--out", str(out), "--workers", "1", "--no-figures",
        "--no-progress", "--config", str(cfg), "--set", "stop.max_iterations=5",
    ]  # fmt: skip
    assert main(args) == 0
    printed = capsys.readouterr().out
    assert "1 ingested, 0 already in" in printed
    assert "reduced for this run: count=1, starts=1; not the benchmark" in printed
    work = out / "suite-phantoms-dev"
    assert (work / "phantoms" / "volume-0.nii").is_file()
    assert len(list((work / "store").glob("lits-0-*/scenario.json"))) == 1
    doc = json.loads((out / "results.json").read_text())
    assert doc["config"]["suite"] == "phantoms-dev" and doc["config"]["seed"] == 11
    assert doc["config"]["suite_changed"] == {"count": 1, "starts": 1}
    assert [t["scenario"] for t in doc["trials"]] == [doc["config"]["scenarios"][0]["id"]]
    assert main(args) == 0
    assert "0 ingested, 1 already in" in capsys.readouterr().out


def test_summarize_command_rerenders_an_older_run(store, tmp_path, capsys):
    """``anatomap summarize`` recomputes a run's summary from its trials (here: a run
    written before the CIs over scenarios existed) and rewrites its three files."""
    cfg = tmp_path / "cfg.json"
    cfg.write_text(json.dumps(tiny_config().to_dict()))
    run_dir = tmp_path / "run"
    argv = ["evaluate", "--store", str(store), "--starts", "2", "--methods", "ours,straight-line"]
    argv += ["--out", str(run_dir), "--workers", "1", "--no-figures", "--config", str(cfg)]
    assert main(argv) == 0
    capsys.readouterr()
    results = run_dir / "results.json"
    fresh = json.loads(results.read_text())
    old = json.loads(results.read_text())
    for p in old["summary"]["straight-line"]["paired"].values():
        for k in [k for k in p if "scenario" in k]:
            del p[k]  # as a run of an earlier version wrote it
    results.write_text(json.dumps(old))
    (run_dir / "summary.md").write_text("stale")
    elsewhere = tmp_path / "elsewhere"
    assert main(["summarize", str(results), "--out", str(elsewhere)]) == 0
    assert (run_dir / "summary.md").read_text() == "stale"  # --out leaves the run alone
    assert "CI over scenarios" in (elsewhere / "summary.md").read_text()
    assert main(["summarize", str(run_dir)]) == 0
    assert "wrote" in capsys.readouterr().out
    again = json.loads(results.read_text())
    assert again["trials"] == fresh["trials"] and again["config"] == fresh["config"]
    assert json.dumps(again["summary"], sort_keys=True) == json.dumps(
        fresh["summary"], sort_keys=True
    )
    assert "CI over scenarios" in (run_dir / "summary.md").read_text()
    assert (run_dir / "report.html").read_text().startswith("<!doctype html>")
    bad = tmp_path / "bad.json"
    bad.write_text(json.dumps({"summary": {}}))
    assert main(["summarize", str(bad)]) == 2
    assert f"{bad}: not a results.json" in capsys.readouterr().err
