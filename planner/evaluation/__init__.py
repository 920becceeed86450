"""Evaluation: sweeps of methods × scenarios × starts (:mod:`.sweep`), the summary and
figures (:mod:`.report`) and the grid search (:mod:`.tuning`)."""

from anatomap.planner.evaluation.sweep import (
    GateReport,
    ScenarioSource,
    StoredSource,
    SyntheticSource,
    baseline_document,
    compare_to_baseline,
    make_executor,
    parse_methods,
    run_chunk,
    run_evaluation,
    summarize,
    trial_record,
    trial_seed,
    write_json_atomic,
)

__all__ = [
    "GateReport",
    "ScenarioSource",
    "StoredSource",
    "SyntheticSource",
    "baseline_document",
    "compare_to_baseline",
    "make_executor",
    "parse_methods",
    "run_chunk",
    "run_evaluation",
    "summarize",
    "trial_record",
    "trial_seed",
    "write_json_atomic",
]
