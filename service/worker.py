"""What runs inside a worker process (local pool or Dask worker): one job, start to end.

:func:`run_job` never raises: it returns an outcome ``{"state", "error", "summary"}``
for the server to record. Progress goes to the job's event log and its MCAP log (written
through to the kernel after every iteration, so the server and its SSE readers see it;
not fsync'd per iteration: after a crash the job runs again as a new attempt, whose
lines supersede these). The worker stops at the next iteration when the job's
``cancel`` flag appears (→ ``cancelled``; :class:`~anatomap.service.pool.LocalPool`
kills a worker that does not within the grace) or when its attempt is superseded after
a restart (→ ``abandoned``).
Unexpected exceptions are logged with their traceback in ``errors.log`` and reported to
the client as ``internal error <id>`` only; a ``MemoryError`` (the worker's
``RLIMIT_AS``) fails the job with the reason.
"""

from __future__ import annotations

import contextlib
import dataclasses
import os
import shutil
import sys
import time
import traceback
import uuid
from pathlib import Path
from typing import Any

from anatomap.planner.caching import SCENARIO_CACHE_SIZE, BoundedCache
from anatomap.service.eventlog import append_event
from anatomap.service.jobfiles import JobFiles, write_json_atomic

__all__ = ["log_internal_error", "run_job", "warm"]

Outcome = dict[str, Any]


def warm() -> int:
    """Import what a job needs, so the first job does not pay for it (returns the pid)."""
    import importlib

    for module in (
        "anatomap.planner.episode",
        "anatomap.planner.scenario",
        "anatomap.service.mcaplog",
    ):
        importlib.import_module(module)
    return os.getpid()


class _Stop(Exception):
    def __init__(self, state: str) -> None:
        super().__init__(state)
        self.state = state


def run_job(spec: dict[str, Any]) -> Outcome:
    """Run the job described by ``spec`` (plain data, so Dask can ship it).

    ``spec`` keys: ``id``, ``kind`` (``sense`` | ``ingest``), ``params``, ``job_dir``,
    ``store_dir``, ``attempt``.
    """
    files = JobFiles(Path(spec["job_dir"]))
    try:
        if spec["kind"] == "sense":
            return _run_sense(spec, files)
        if spec["kind"] == "ingest":
            return _run_ingest(spec, files)
        return _failed(f"unknown job kind {spec['kind']!r}")
    except _Stop as stop:
        return {"state": stop.state, "error": _stop_reason(stop.state), "summary": None}
    except MemoryError:
        limit = os.environ.get("ANATOMAP_WORKER_MEMORY_MB")
        where = f" of {limit} MB (ANATOMAP_WORKER_MEMORY_MB)" if limit else ""
        outcome = _failed(
            f"out of memory: the job needed more than the worker memory limit{where}; "
            "use a coarser map.lattice_mm, fewer map.hinges or a smaller sensor cone"
        )
        outcome["exit_after"] = True  # the process may be in a bad state: replace it
        return outcome
    except Exception as exc:
        from anatomap.planner.errors import AnatomapError

        if isinstance(exc, AnatomapError):
            return _failed(_hide_paths(str(exc), spec))
        error_id = log_internal_error(spec, exc)
        return _failed(
            f"internal error {error_id} ({type(exc).__name__}); the server log holds the "
            "details under this id"
        )


def log_internal_error(spec: dict[str, Any], exc: BaseException) -> str:
    """Record an unexpected exception with its traceback in ``<data>/errors.log`` (never
    sent to the client) and one line in the server log; returns the error id."""
    error_id = uuid.uuid4().hex[:12]
    detail = "".join(traceback.format_exception(type(exc), exc, exc.__traceback__))
    errors_log = spec.get("errors_log")
    if errors_log:
        with contextlib.suppress(OSError), open(errors_log, "a", encoding="utf-8") as f:
            f.write(f"--- error {error_id} job {spec.get('id')} at {time.time():.3f}\n")
            f.write(detail)
    print(
        f"anatomap worker: job {spec.get('id')} failed with internal error {error_id}: "
        f"{type(exc).__name__} (details in errors.log)",
        file=sys.stderr,
        flush=True,
    )
    return error_id


def _hide_paths(message: str, spec: dict[str, Any]) -> str:
    """Error messages name files; show the client's upload names, not server paths."""
    params = spec.get("params", {})
    upload_dir = params.get("upload_dir")
    if upload_dir:
        for field, filename in (params.get("filenames") or {}).items():
            name = params.get(f"{field}_name")
            if name:
                message = message.replace(str(Path(upload_dir) / name), filename)
        message = message.replace(str(upload_dir), "<upload>")
    for key, shown in (("store_dir", "<store>"), ("job_dir", "<job>")):
        if spec.get(key):
            message = message.replace(str(spec[key]), shown)
    return message


def _failed(reason: str) -> Outcome:
    return {"state": "failed", "error": reason, "summary": None}


def _stop_reason(state: str) -> str:
    if state == "cancelled":
        return "cancelled on request"
    return "superseded by a newer attempt"


def _checker(files: JobFiles, attempt: int) -> Any:
    def should_stop() -> str | None:
        if files.cancel_flag.exists():
            return "cancelled"
        if files.current_attempt() != attempt:
            return "abandoned"
        return None

    return should_stop


def _run_sense(spec: dict[str, Any], files: JobFiles) -> Outcome:
    from anatomap.planner.config import EpisodeConfig
    from anatomap.planner.episode import EpisodeCancelled, run_episode
    from anatomap.planner.scenario import scenario_dir
    from anatomap.service.mcaplog import McapLog

    params = spec["params"]
    attempt = int(spec["attempt"])
    should_stop = _checker(files, attempt)
    if (state := should_stop()) is not None:
        raise _Stop(state)
    _drop_other_attempts(files, attempt)
    scenario = _load(scenario_dir(spec["store_dir"], params["scenario_id"]))
    config = EpisodeConfig.from_dict(params.get("config") or {})
    mcap_path = files.mcap_attempt(attempt)
    log = McapLog(mcap_path)
    stopped: list[str] = []

    def on_iteration(view: Any) -> None:
        log.iteration(view)
        record = dataclasses.asdict(view.record)
        event = {"type": "iteration", "attempt": attempt, **_plain(record)}
        append_event(files.events, event, durable=False)  # progress: moot after a crash

    def should_cancel() -> bool:
        state = should_stop()
        if state is not None:
            stopped.append(state)
            return True
        return False

    try:
        log.start(
            scenario,
            {
                "job_id": spec["id"],
                "scenario_id": scenario.id,
                "method": params["method"],
                "seed": str(params.get("seed", 0)),
                "attempt": str(attempt),
            },
        )
        if config.prior.source == "ct":
            log.prior(*_prior_cloud(scenario, config, int(params.get("seed", 0))))
        try:
            result = run_episode(
                scenario,
                params["method"],
                config=config,
                start_vertex=params.get("start_vertex"),
                seed=int(params.get("seed", 0)),
                on_iteration=on_iteration,
                should_cancel=should_cancel,
            )
        except EpisodeCancelled as exc:
            raise _Stop(stopped[-1] if stopped else "cancelled") from exc
    finally:
        log.close()
        if not stopped or stopped[-1] != "abandoned":
            os.replace(mcap_path, files.mcap)
    data = _plain(result.to_dict())
    write_json_atomic(files.result, data)
    return {"state": "succeeded", "error": None, "summary": summarize(data)}


def _prior_cloud(scenario: Any, config: Any, seed: int) -> tuple[Any, Any]:
    """The CT prior the episode of ``seed`` fits into its map (the same draw: it depends
    only on the scenario, the config and the seed), as (lattice points, P(tumor))."""
    from anatomap.planner.sensing.prior import ct_prior, prior_rng
    from anatomap.planner.sensing.world import build_world

    world = build_world(scenario, config)
    prior = ct_prior(world, config.prior, prior_rng(seed))
    return world.query_points_mm, prior.probability


def _drop_other_attempts(files: JobFiles, attempt: int) -> None:
    """A retried job starts clean: earlier attempts' MCAP logs and size sidecars go."""
    from anatomap.service.mcaplog import size_path

    files.mcap.unlink(missing_ok=True)
    for path in files.dir.glob("log-*.mcap"):
        if path != files.mcap_attempt(attempt):
            path.unlink(missing_ok=True)
            size_path(path).unlink(missing_ok=True)


# (scenario directory, content hash) -> Scenario, least recently used evicted first.
_SCENARIOS: BoundedCache[tuple[str, str], Any] = BoundedCache(SCENARIO_CACHE_SIZE)


def _load(directory: Path) -> Any:
    """Load a scenario, reusing this process's copy while its content hash is unchanged
    (the planner caches sensing geometry per scenario object, so repeats are fast)."""
    from anatomap.planner.scenario import load_scenario, read_manifest

    key = (str(directory), str(read_manifest(directory).get("content_sha256")))
    return _SCENARIOS.get_or_create(key, lambda: load_scenario(directory))


def summarize(result: dict[str, Any]) -> dict[str, Any]:
    """The headline numbers of a sensing result, for ``GET /jobs/{id}``."""
    keys = (
        "scenario_id",
        "method",
        "start_vertex",
        "seed",
        "reached",
        "arc_length_mm",
        "auprc",
        "positive_rate",
        "stop_reason",
        "timings",
    )
    lesions = result.get("lesions")
    out = {k: result.get(k) for k in keys}
    iterations = result.get("iterations")
    out["iterations"] = len(iterations) if isinstance(iterations, list) else iterations
    if isinstance(lesions, list):
        out["lesions_found"] = sum(bool(x.get("found")) for x in lesions)
        out["lesions"] = len(lesions)
    return out


def _run_ingest(spec: dict[str, Any], files: JobFiles) -> Outcome:
    from anatomap.pipeline.ingest import ingest_pair
    from anatomap.pipeline.validation import Plausibility

    params = spec["params"]
    upload_dir = Path(params["upload_dir"])
    try:
        result = ingest_pair(
            upload_dir / params["volume_name"],
            upload_dir / params["segmentation_name"],
            spec["store_dir"],
            case_id=params.get("case_id"),
            plausibility=Plausibility(**(params.get("plausibility") or {})),
        )
    finally:
        shutil.rmtree(upload_dir, ignore_errors=True)
    data = _plain(dataclasses.asdict(result) if _is_instance(result) else vars(result))
    data.pop("path", None)  # a server path; the scenario is /scenarios/<scenario_id>
    write_json_atomic(files.result, data)
    append_event(files.events, {"type": "ingested", "scenario_id": data.get("scenario_id")})
    summary = {k: data.get(k) for k in ("scenario_id", "skipped", "seconds", "counts")}
    return {"state": "succeeded", "error": None, "summary": summary}


def _plain(data: Any) -> Any:
    """numpy scalars/arrays and paths → JSON types, recursively."""
    import numpy as np

    if isinstance(data, dict):
        return {str(k): _plain(v) for k, v in data.items()}
    if isinstance(data, list | tuple):
        return [_plain(v) for v in data]
    if isinstance(data, np.ndarray):
        return data.tolist()
    if isinstance(data, np.generic):
        return data.item()
    if isinstance(data, Path):
        return str(data)
    return data


def _is_instance(obj: Any) -> bool:
    return dataclasses.is_dataclass(obj) and not isinstance(obj, type)
