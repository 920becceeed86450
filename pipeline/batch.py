"""Batch ingestion over a :class:`concurrent.futures.Executor`.

Each case runs :func:`anatomap.pipeline.ingest.ingest_pair` in a worker (a local process pool by
default; any executor works, e.g. ``distributed.Client(addr).get_executor()``). A failed
case does not stop the batch: its error is written to
``<store>/_ingest/failures/<case>.json``. The batch is resumable: scenario ids derive
from the inputs and parameters, so after a kill the finished cases are found in the
store and skipped. The last batch's report is ``<store>/_ingest/last-report.json``.
"""

from __future__ import annotations

import os
import time
import traceback
from collections.abc import Iterable, Sequence
from concurrent.futures import Executor, Future, ProcessPoolExecutor, as_completed
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any

from anatomap.pipeline.discovery import Case, explicit_case
from anatomap.pipeline.ingest import IngestParams, ingest_pair
from anatomap.planner.errors import AnatomapError
from anatomap.planner.storage import atomic_write_json

__all__ = ["BatchReport", "CaseOutcome", "ingest_many", "run_case", "sweep_stale_temp"]

REPORT_DIR = "_ingest"


@dataclass(frozen=True)
class CaseOutcome:
    """What happened to one case: ``status`` is ``ingested``, ``skipped`` or ``failed``."""

    case_id: str
    volume: str
    segmentation: str
    status: str
    scenario_id: str | None = None
    seconds: float = 0.0
    counts: dict[str, int] = field(default_factory=dict)
    error: str | None = None
    error_type: str | None = None


@dataclass
class BatchReport:
    """Outcomes of a batch, in input order, and its wall time (s)."""

    outcomes: list[CaseOutcome]
    seconds: float

    @property
    def failed(self) -> list[CaseOutcome]:
        return [o for o in self.outcomes if o.status == "failed"]

    @property
    def ok(self) -> bool:
        return not self.failed

    def count(self, status: str) -> int:
        return sum(o.status == status for o in self.outcomes)

    def to_dict(self) -> dict[str, Any]:
        return {
            "seconds": round(self.seconds, 3),
            "ingested": self.count("ingested"),
            "skipped": self.count("skipped"),
            "failed": self.count("failed"),
            "cases": [asdict(o) for o in self.outcomes],
        }

    def table(self) -> str:
        """A plain-text summary table, one row per case."""
        head = ("case", "status", "scenario", "vertices", "tumors", "seconds", "error")
        rows = [
            (
                o.case_id,
                o.status,
                o.scenario_id or "-",
                str(o.counts.get("vertices", "-")),
                str(o.counts.get("tumors", "-")),
                f"{o.seconds:.1f}",
                (o.error or "")[:90],
            )
            for o in self.outcomes
        ]
        widths = [max(len(r[i]) for r in [head, *rows]) for i in range(len(head))]
        lines = [
            "  ".join(c.ljust(w) for c, w in zip(r, widths, strict=True)).rstrip()
            for r in [head, *rows]
        ]
        lines.insert(1, "  ".join("-" * w for w in widths))
        lines.append(
            f"{self.count('ingested')} ingested, {self.count('skipped')} skipped, "
            f"{self.count('failed')} failed in {self.seconds:.1f} s"
        )
        return "\n".join(lines)


def _write_json_atomic(path: Path, data: Any) -> None:
    """Write ``data`` as indented, key-sorted JSON to ``path`` (creating its directory),
    atomically (:func:`anatomap.planner.storage.atomic_write_json`)."""
    path.parent.mkdir(parents=True, exist_ok=True)
    atomic_write_json(path, data, indent=2, sort_keys=True, default=str)


def run_case(case: Case, store: str, params: IngestParams | None = None) -> CaseOutcome:
    """Ingest one case, catching its failure into the outcome (runs in a worker)."""
    t0 = time.perf_counter()
    vol, seg = str(case.volume_path), str(case.segmentation_path)
    failure = Path(store) / REPORT_DIR / "failures" / f"{case.case_id}.json"
    try:
        res = ingest_pair(
            case.volume_path, case.segmentation_path, store, case_id=case.case_id, params=params
        )
    except Exception as exc:  # one bad case must not stop the batch
        known = isinstance(exc, AnatomapError)
        outcome = CaseOutcome(
            case.case_id,
            vol,
            seg,
            status="failed",
            seconds=time.perf_counter() - t0,
            error=str(exc) if known else f"internal error: {exc!r}",
            error_type=type(exc).__name__,
        )
        record = asdict(outcome)
        if not known:
            record["traceback"] = traceback.format_exc()
        _write_json_atomic(failure, record)
        return outcome
    failure.unlink(missing_ok=True)
    return CaseOutcome(
        case.case_id,
        vol,
        seg,
        status="skipped" if res.skipped else "ingested",
        scenario_id=res.scenario_id,
        seconds=res.seconds,
        counts=dict(res.counts),
    )


def sweep_stale_temp(store: Path, *, older_than_s: float = 600.0) -> list[str]:
    """Remove temporary scenario folders a killed writer left behind; return their names.

    :func:`anatomap.planner.scenario.save_scenario` writes into ``.tmp-*`` and renames; a kill in
    between leaves the folder (never visible as a scenario). Only folders untouched for
    ``older_than_s`` are removed, so a concurrent writer is never disturbed.
    """
    import shutil

    removed = []
    now = time.time()
    for d in store.iterdir() if store.is_dir() else ():
        stale = now - d.stat().st_mtime > older_than_s
        if d.is_dir() and d.name.startswith((".tmp-", ".trash-")) and stale:
            shutil.rmtree(d, ignore_errors=True)
            removed.append(d.name)
    return removed


def _as_case(item: Case | tuple[Any, Any]) -> Case:
    if isinstance(item, Case):
        return item
    vol, seg = item
    return explicit_case(vol, seg)


def ingest_many(
    cases: Iterable[Case | tuple[Any, Any]],
    store: str | os.PathLike[str],
    *,
    executor: Executor | None = None,
    workers: int | None = None,
    params: IngestParams | None = None,
    progress: bool = True,
) -> BatchReport:
    """Ingest every case into ``store``; failures are reported, never raised.

    Parameters
    ----------
    cases : iterable of Case or (volume_path, segmentation_path)
    store : path — the scenario store.
    executor : Executor, optional
        Where cases run. Default: a local :class:`ProcessPoolExecutor` of ``workers``
        processes (created and shut down here; a given executor is left open).
    workers : int, optional — size of the default pool (default: CPUs, at most #cases).
    params : IngestParams, optional
    progress : bool — show a tqdm progress bar on stderr.

    Returns
    -------
    BatchReport
        Also written to ``<store>/_ingest/last-report.json``.
    """
    from tqdm import tqdm

    todo: Sequence[Case] = [_as_case(c) for c in cases]
    store = Path(store)
    store.mkdir(parents=True, exist_ok=True)
    sweep_stale_temp(store)
    t0 = time.perf_counter()
    own = executor is None
    if executor is None:
        n = workers or min(len(todo), os.cpu_count() or 1)
        executor = ProcessPoolExecutor(max_workers=max(1, n))
    results: dict[int, CaseOutcome] = {}
    try:
        futures: dict[Future[CaseOutcome], int] = {
            executor.submit(run_case, case, str(store), params): k for k, case in enumerate(todo)
        }
        with tqdm(total=len(todo), unit="case", desc="ingest", disable=not progress) as bar:
            for fut in as_completed(futures):
                k = futures[fut]
                try:
                    results[k] = fut.result()
                except Exception as exc:  # the worker itself died
                    case = todo[k]
                    results[k] = CaseOutcome(
                        case.case_id,
                        str(case.volume_path),
                        str(case.segmentation_path),
                        "failed",
                        error=f"worker failed: {exc!r}",
                        error_type=type(exc).__name__,
                    )
                    _write_json_atomic(
                        store / REPORT_DIR / "failures" / f"{case.case_id}.json",
                        asdict(results[k]),
                    )
                bar.set_postfix_str(f"{todo[k].case_id}: {results[k].status}")
                bar.update(1)
    finally:
        if own:
            executor.shutdown(wait=True, cancel_futures=True)
    report = BatchReport([results[k] for k in range(len(todo))], time.perf_counter() - t0)
    _write_json_atomic(store / REPORT_DIR / "last-report.json", report.to_dict())
    return report
