"""report.html: one self-contained file from a real evaluation, opened from file:// in
headless Chromium with the network cut off."""

from __future__ import annotations

import copy
import json
import math
from pathlib import Path

import pytest

from anatomap.planner.evaluation import StoredSource, run_evaluation
from anatomap.planner.evaluation.html_report import (
    ReportError,
    render_html_report,
    write_html_report,
)
from anatomap.planner.scenario import save_scenario
from anatomap.planner.testing import tiny_config, tiny_scenario
from anatomap.service.ui.testing import requested_urls, screenshot, wait_for

METHODS = ["ours", "astar-distance", "oracle"]


@pytest.fixture(scope="module")
def evaluation(tmp_path_factory) -> dict:
    """A real (small) run_evaluation: 2 tiny scenarios × 3 methods × 2 starts."""
    root = tmp_path_factory.mktemp("report")
    for seed in (0, 1):
        save_scenario(tiny_scenario(seed=seed), root / "store")
    sources = [StoredSource(str(p)) for p in sorted((root / "store").iterdir())]
    config = tiny_config(stop={"max_iterations": 80})
    doc = run_evaluation(
        sources, METHODS, 2, root / "eval", config=config, progress=False, figures=False
    )
    return json.loads((root / "eval" / "results.json").read_text()) | {"_live": doc is not None}


def _schema_summary(doc: dict) -> dict:
    """The per-method summary schema (``summary[method] = {...}``) with every field set."""
    doc = copy.deepcopy(doc)
    summary = {}
    for m in METHODS:
        ts = [t for t in doc["trials"] if t["method"] == m]
        arcs = sorted(t["arc_length_mm"] for t in ts if t["reached"])
        au = [t["auprc"] for t in ts]
        summary[m] = {
            "trials": len(ts),
            "reached": len(arcs),
            "unreached": [
                {k: t[k] for k in ("scenario", "start_index", "seed", "stop_reason")}
                | {"detection_fraction": t["detection_fraction"], "total_length_mm": 1234.5}
                for t in ts
                if not t["reached"]
            ],
            "arc_length_mm": {
                "n": len(arcs),
                "mean": sum(arcs) / len(arcs),
                "median": arcs[len(arcs) // 2],
                "q1": arcs[0],
                "q3": arcs[-1],
                "std": 12.25,
            },
            "auprc": {"n": len(au), "mean": sum(au) / len(au), "ci_low": 0.111, "ci_high": 0.999},
            "paired": {
                ref: {
                    "n_pairs": 4,
                    "ratio": 1.234,
                    "ci_low": 1.1,
                    "ci_high": 1.4,
                    "wins": 3,
                    "losses": 1,
                    "ties": 0,
                    "auprc_diff": -0.05,
                    "auprc_diff_ci_low": -0.08,
                    "auprc_diff_ci_high": math.nan,
                }
                for ref in ("ours", "oracle")
                if ref != m
            },
            "positive_rate_mean": 0.02,
            "detection_mean": 0.97,
            "median_iteration_ms": 41.5,
            "separated_from_reference": m == "astar-distance",
        }
    doc["summary"] = summary
    return doc


def test_report_tables_from_the_summary_schema(evaluation, tmp_path: Path) -> None:
    doc = _schema_summary(evaluation)
    doc["summary"]["astar-distance"]["unreached"].append(
        {
            "scenario": "tiny-1-0",
            "start_index": 1,
            "seed": 9,
            "stop_reason": "length_budget",
            "detection_fraction": 0.5,
            "total_length_mm": 6000.0,
        }
    )
    path = write_html_report(tmp_path / "report.html", doc)
    text = path.read_text()
    for m in METHODS:
        assert f'<tr data-method="{m}">' in text
    assert "1.234 [1.100, 1.400] (3/1/0; n=4)" in text  # paired ratio with CI and W/L/T
    assert "0.111, 0.999]" in text  # AUPRC CI
    assert "-0.050 [-0.080, –]" not in text and "-0.050" in text  # NaN bound shown as mean only
    assert "length_budget" in text and "6000.0" in text  # the unreached trial
    assert 'data-scenario="tiny-0-0"' in text and 'data-scenario="tiny-1-0"' in text
    # Self-contained: plotly inlined, no external script, style or URL to fetch.
    assert "<script src" not in text and "<link" not in text
    # (plotly's bundle names its CDN for geo maps, which the report does not draw; the
    # offline browser test below checks that nothing is fetched.)
    assert len(text) > 3_000_000  # plotly.min.js is inside


def test_bad_documents_are_refused_naming_the_field(tmp_path: Path) -> None:
    with pytest.raises(ReportError, match="trials: missing"):
        render_html_report({"summary": {}})
    with pytest.raises(ReportError, match=r"trials\.1: expected an object"):
        render_html_report({"summary": {}, "trials": [{"method": "ours"}, 3]})
    with pytest.raises(ReportError, match=r"summary\.ours: expected an object"):
        render_html_report({"summary": {"ours": [1]}, "trials": []})
    target = tmp_path / "report.html"
    with pytest.raises(ReportError):
        write_html_report(target, {"summary": "x", "trials": []})
    assert not target.exists()  # nothing half-written


def test_report_opens_offline_from_file_and_plots_every_method(
    evaluation, browser, tmp_path: Path
) -> None:
    # The document as run_evaluation wrote it (whatever its summary), and the schema one.
    for name, doc in (("real", evaluation), ("schema", _schema_summary(evaluation))):
        path = write_html_report(tmp_path / name / "report.html", doc)
        browser.execute_cdp_cmd("Network.enable", {})
        browser.execute_cdp_cmd(
            "Network.emulateNetworkConditions",
            {"offline": True, "latency": 0, "downloadThroughput": 0, "uploadThroughput": 0},
        )
        browser.get(path.as_uri())
        report = wait_for(browser, "window.anatomapReport", 60, "the report's plots")
        assert report["methods"] == METHODS
        rows = browser.execute_script(
            "return [...document.querySelectorAll('#summary-table tr[data-method]')]"
            ".map(r => r.dataset.method)"
        )
        assert rows == METHODS
        for plot in report["plots"]:
            names = browser.execute_script(
                "return [...new Set(document.getElementById(arguments[0]).data.map(t => t.name))]",
                plot,
            )
            assert names == METHODS, (plot, names)
        points = browser.execute_script(
            "return document.getElementById('plot-arc').data.map(t => t.y.length)"
        )
        reached = [
            sum(1 for t in doc["trials"] if t["method"] == m and t["reached"]) for m in METHODS
        ]
        assert points == reached
        urls = requested_urls(browser)
        outside = [u for u in urls if not u.startswith(("file://", "data:", "blob:", "chrome"))]
        assert outside == [], outside
        screenshot(browser, f"report-{name}")
