"""Job operations shared by the routers: validate, enqueue durably, cancel, describe."""

from __future__ import annotations

import json
import math
import os
from pathlib import Path
from typing import Any

from anatomap.planner.budget import ScenarioSize, WorkLimitExceeded, check_work
from anatomap.planner.errors import ConfigError, ScenarioError, ScenarioNotFound
from anatomap.planner.planning.registry import available_methods
from anatomap.planner.scenario import read_manifest, scenario_dir
from anatomap.planner.scenario.model import MANIFEST
from anatomap.service.errors import JobConflict, JobNotFound
from anatomap.service.eventlog import append_event
from anatomap.service.jobfiles import JobFiles
from anatomap.service.jobstore import Job, JobStore
from anatomap.service.jobwriter import JobWriter
from anatomap.service.models import JobCreate, JobPublic, Progress
from anatomap.service.settings import LIMIT_ENV, Settings

__all__ = ["cancel", "enqueue", "get_job", "manifest_of", "public_job", "sense_params"]

_INTERNAL_PARAMS = frozenset({"upload_dir", "volume_name", "segmentation_name", "plausibility"})


# scenario dir -> (the manifest file's identity, its content); see manifest_of.
_MANIFESTS: dict[Path, tuple[tuple[int, int, int], dict[str, Any]]] = {}
_MANIFESTS_MAX = 1024


def manifest_of(settings: Settings, scenario_id: str) -> dict[str, Any]:
    """The stored scenario's manifest (do not modify it); errors name the id, never a
    server path.

    Cached per scenario while its ``scenario.json`` keeps its inode, size and mtime: a
    job submission, which runs on the event loop, then costs one ``stat`` instead of an
    open, a read and a JSON parse. The store replaces a scenario by renaming a new
    directory into place, so a replaced or deleted scenario is never served stale.
    """
    store = settings.scenario_store
    try:
        directory = scenario_dir(store, scenario_id)
        try:
            st = os.stat(directory / MANIFEST)
        except OSError:
            _MANIFESTS.pop(directory, None)
        else:
            key = (st.st_ino, st.st_size, st.st_mtime_ns)
            cached = _MANIFESTS.get(directory)
            if cached is not None and cached[0] == key:
                return cached[1]
            manifest = read_manifest(directory)
            if len(_MANIFESTS) >= _MANIFESTS_MAX:
                _MANIFESTS.clear()
            _MANIFESTS[directory] = (key, manifest)
            return manifest
        return read_manifest(directory)
    except ScenarioNotFound:
        raise ScenarioNotFound(f"no scenario {scenario_id!r} in the store") from None
    except ScenarioError as exc:
        message = str(exc).replace(str(store / scenario_id), f"scenario {scenario_id!r}")
        raise ScenarioError(message.replace(str(store), "<store>")) from None


def sense_params(settings: Settings, body: JobCreate) -> dict[str, Any]:
    """Check a job request against the scenario and the service limits; the stored params.

    Raises ``ScenarioNotFound`` (404) or ``ConfigError`` (422) naming the bad field.
    """
    manifest = manifest_of(settings, body.scenario_id)
    methods = available_methods()  # built-ins and installed plugins
    if body.method not in methods:
        raise ConfigError(f"method must be one of {list(methods)}, got {body.method[:60]!r}")
    config = body.config()  # validated by the schema already (422 naming the field)
    if config.stop.max_iterations > settings.max_iterations:
        raise WorkLimitExceeded(
            f"stop.max_iterations must be at most {settings.max_iterations} on this server "
            f"(ANATOMAP_MAX_ITERATIONS), got {config.stop.max_iterations}",
            "stop.max_iterations",
        )
    hinges = math.prod(config.map.hinges)
    if hinges > settings.max_hinges:
        raise WorkLimitExceeded(
            f"map.hinges has {hinges} hinges; this server allows at most {settings.max_hinges} "
            "(ANATOMAP_MAX_HINGES)",
            "map.hinges",
        )
    try:
        size = ScenarioSize.from_manifest(manifest)
    except (KeyError, TypeError, ValueError):
        raise ScenarioError(
            f"scenario {body.scenario_id!r} has no usable anatomy_box_mm in its manifest; "
            "its work cannot be bounded"
        ) from None
    check_work(config, size, settings.work_limits(), body.method, names=LIMIT_ENV)
    n_vertices = size.n_vertices
    if body.start_vertex is not None and body.start_vertex >= n_vertices:
        raise ConfigError(
            f"start_vertex {body.start_vertex} is out of range: scenario "
            f"{body.scenario_id!r} has {n_vertices} workspace vertices"
        )
    return {
        "scenario_id": body.scenario_id,
        "method": body.method,
        "start_vertex": body.start_vertex,
        "seed": body.seed,
        "config": json.loads(json.dumps(config.to_dict())),
    }


async def enqueue(
    settings: Settings,
    writer: JobWriter,
    job_id: str,
    kind: str,
    params: dict[str, Any],
    *,
    cleanup: Path | None = None,
) -> Job:
    """Make the job durable and wake the dispatcher (:class:`~anatomap.service.jobwriter.JobWriter`:
    one SQLite commit for every submission waiting, its row the acceptance record).

    When this returns, the job survives a crash: that is what the 202 promises. A full
    queue raises :class:`QueueFull` (429) with nothing written; ``cleanup`` (an upload
    folder) is removed whenever the job is not accepted.
    """
    return await writer.submit(job_id, kind, params, max_queue=settings.max_queue, cleanup=cleanup)


def get_job(store: JobStore, job_id: str) -> Job:
    job = store.get(job_id)
    if job is None:
        raise JobNotFound(f"no job {job_id!r}")
    return job


def cancel(settings: Settings, store: JobStore, job: Job) -> Job:
    """Cancel a queued job at once, or ask a running one to stop at its next iteration
    (the pool stops its worker if it has not within the cancel grace)."""
    files = JobFiles.of(settings.jobs_dir, job.id)
    if job.state == "queued" and store.cancel_queued(job.id):
        append_event(
            files.events,
            {"type": "state", "state": "cancelled", "error": "cancelled before it started"},
        )
        return get_job(store, job.id)
    job = get_job(store, job.id)
    if job.state == "running":
        store.request_cancel(job.id)
        files.cancel_flag.touch()
        return get_job(store, job.id)
    raise JobConflict(f"job {job.id} is already {job.state}; nothing to cancel")


def _progress(files: JobFiles, attempt: int) -> Progress:
    """The latest iteration event of the current attempt, read from the end of the event
    log (a restarted job shows no progress until its new attempt reports some)."""
    try:
        with open(files.events, "rb") as f:
            f.seek(0, 2)
            size = f.tell()
            f.seek(max(0, size - 65536))
            tail = f.read()
    except FileNotFoundError:
        return Progress()
    for raw in reversed(tail.split(b"\n")):
        try:
            event = json.loads(raw)
        except ValueError:
            continue
        if not isinstance(event, dict):
            continue
        kind, current = event.get("type"), event.get("attempt") == attempt
        if kind == "state" and event.get("state") == "running" and current:
            break  # the current attempt started here: nothing older counts
        if kind == "iteration" and current:
            return Progress(
                iteration=event.get("iteration"),
                arc_length_mm=event.get("arc_length_mm"),
                detection_fraction=event.get("detection_fraction"),
                max_ei=event.get("max_ei"),
            )
    return Progress()


def public_job(settings: Settings, job: Job, *, progress: Progress | None = None) -> JobPublic:
    """The job as the API shows it; ``progress`` when the caller knows it (a job just
    accepted has none), else read from the end of its event log."""
    files = JobFiles.of(settings.jobs_dir, job.id)
    base = f"/jobs/{job.id}"
    started, finished = job.started_at, job.finished_at
    timings: dict[str, float | None] = {
        "queued_s": (started - job.created_at) if started else None,
        "run_s": (finished - started) if finished and started else None,
    }
    links = {"self": base, "events": f"{base}/events"}
    if job.state == "succeeded":
        links["result"] = f"{base}/result"
    if job.kind == "sense":
        links["log"] = f"{base}/log.mcap"
    return JobPublic(
        id=job.id,
        kind=job.kind,
        state=job.state,
        params={k: v for k, v in job.params.items() if k not in _INTERNAL_PARAMS},
        created_at=job.created_at,
        started_at=started,
        finished_at=finished,
        attempts=job.attempts,
        cancel_requested=job.cancel_requested,
        error=job.error,
        progress=_progress(files, job.attempts) if progress is None else progress,
        timings=timings,
        summary=job.summary,
        links=links,
    )
