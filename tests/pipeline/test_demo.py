"""``anatomap demo``: phantoms → ingest → evaluation → report folder."""

from __future__ import annotations

import json
from pathlib import Path

import pytest

from anatomap.cli.commands.demo import main


def test_demo_small_completes(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    out = tmp_path / "demo"
    args = [
        "--out",
        str(out),
        "--count",
        "1",
        "--starts",
        "1",
        "--methods",
        "ours,oracle",
        "--no-figures",
        "--no-progress",
        "--max-iterations",
        "40",
    ]
    assert main(args) == 0
    printed = capsys.readouterr().out
    assert f"report: {out / 'report'}" in printed
    doc = json.loads((out / "report" / "results.json").read_text())
    assert {t["method"] for t in doc["trials"]} == {"ours", "oracle"}
    assert doc["config"]["episode"]["stop"]["max_iterations"] == 40
    assert (out / "report" / "summary.md").is_file()
    assert len(list((out / "scenarios").glob("lits-0-*/scenario.json"))) == 1


@pytest.mark.slow
def test_demo_default(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    out = tmp_path / "demo"
    assert main(["--out", str(out), "--no-progress"]) == 0
    assert (out / "report" / "arc_length.png").is_file()
    doc = json.loads((out / "report" / "results.json").read_text())
    assert len(doc["config"]["scenarios"]) == 3 and doc["config"]["starts"] == 3
    # Again: the stored scenarios are reused, not re-ingested.
    capsys.readouterr()
    assert main(["--out", str(out), "--no-progress", "--methods", "oracle", "--starts", "1"]) == 0
    assert "0 ingested, 3 skipped" in capsys.readouterr().out
