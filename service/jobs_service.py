"""Job operations shared by the routers: validate, enqueue durably, cancel, describe."""

from __future__ import annotations

import json
import math
import shutil
from pathlib import Path
from typing import Any

from anatomap.planner.config import EpisodeConfig
from anatomap.planner.errors import ConfigError, ScenarioError, ScenarioNotFound
from anatomap.planner.planning.registry import available_methods
from anatomap.planner.scenario import read_manifest, scenario_dir
from anatomap.service.dispatcher import Dispatcher
from anatomap.service.errors import JobConflict, JobNotFound
from anatomap.service.eventlog import append_event
from anatomap.service.jobfiles import JobFiles
from anatomap.service.jobstore import Job, JobStore
from anatomap.service.models import JobCreate, JobPublic, Progress
from anatomap.service.settings import Settings

__all__ = ["cancel", "enqueue", "get_job", "manifest_of", "public_job", "sense_params"]

_MIN_LATTICE_MM = 0.5
_INTERNAL_PARAMS = frozenset({"upload_dir", "volume_name", "segmentation_name"})


def manifest_of(settings: Settings, scenario_id: str) -> dict[str, Any]:
    """The stored scenario's manifest; errors name the id, never a server path."""
    store = settings.scenario_store
    try:
        return read_manifest(scenario_dir(store, scenario_id))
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
        raise ConfigError(
            f"stop.max_iterations must be at most {settings.max_iterations} on this server, "
            f"got {config.stop.max_iterations}"
        )
    hinges = math.prod(config.map.hinges)
    if hinges > settings.max_hinges:
        raise ConfigError(
            f"map.hinges has {hinges} hinges; this server allows at most {settings.max_hinges}"
        )
    n_vertices = int(manifest.get("counts", {}).get("vertices", 0))
    _check_work(settings, config, manifest, n_vertices)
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


def _check_work(
    settings: Settings, config: EpisodeConfig, manifest: dict[str, Any], n_vertices: int
) -> None:
    """Refuse parameters whose sensing geometry would not fit a worker: the query lattice
    over the scenario's anatomy box, and vertex × cone × lattice pairs (an estimate from
    the cone volume) — these set the memory and time of a job."""
    lattice = config.map.lattice_mm
    if lattice < _MIN_LATTICE_MM:
        raise ConfigError(f"map.lattice_mm must be at least {_MIN_LATTICE_MM} mm on this server")
    try:
        lo, hi = (list(map(float, corner)) for corner in manifest["anatomy_box_mm"])
        size = [max(h - low, 0.0) for low, h in zip(lo, hi, strict=True)]
    except (KeyError, TypeError, ValueError):
        return  # no box in the manifest: the planner will say what is wrong
    points = math.prod(math.ceil(d / lattice) for d in size)
    if points > settings.max_lattice_points:
        raise ConfigError(
            f"map.lattice_mm = {lattice} gives {points} lattice points over this scenario's "
            f"anatomy box; this server allows {settings.max_lattice_points} (use a coarser "
            "lattice)"
        )
    depth = config.sensor.depth_mm
    cone_mm3 = math.pi * (depth * config.sensor.tan_half_angle) ** 2 * depth / 3.0
    pairs = n_vertices * min(cone_mm3, math.prod(size)) / lattice**3
    if pairs > settings.max_sensing_pairs:
        raise ConfigError(
            f"sensor depth {depth} mm / half-angle {config.sensor.half_angle_deg}° with "
            f"map.lattice_mm = {lattice} means about {pairs:.3g} pose-point pairs on this "
            f"scenario; this server allows {settings.max_sensing_pairs:.3g} (use a smaller "
            "cone or a coarser lattice)"
        )


def enqueue(
    settings: Settings,
    store: JobStore,
    dispatcher: Dispatcher,
    job_id: str,
    kind: str,
    params: dict[str, Any],
    *,
    cleanup: Path | None = None,
) -> Job:
    """Make the job durable (event log, then database row), then wake the dispatcher.

    When this returns, the job survives a crash: that is what the 202 promises.
    """
    files = JobFiles.of(settings.jobs_dir, job_id)
    files.dir.mkdir(parents=True, exist_ok=False)
    try:
        append_event(files.events, {"type": "state", "state": "queued", "kind": kind})
        job = store.create(job_id, kind, params, max_queue=settings.max_queue)
    except BaseException:
        shutil.rmtree(files.dir, ignore_errors=True)
        if cleanup is not None:
            shutil.rmtree(cleanup, ignore_errors=True)
        raise
    dispatcher.wake()
    return job


def get_job(store: JobStore, job_id: str) -> Job:
    job = store.get(job_id)
    if job is None:
        raise JobNotFound(f"no job {job_id!r}")
    return job


def cancel(settings: Settings, store: JobStore, job: Job) -> Job:
    """Cancel a queued job at once, or ask a running one to stop at its next iteration."""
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


def _progress(files: JobFiles) -> Progress:
    """The latest iteration event, read from the end of the event log."""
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
        if isinstance(event, dict) and event.get("type") == "iteration":
            return Progress(
                iteration=event.get("iteration"),
                arc_length_mm=event.get("arc_length_mm"),
                detection_fraction=event.get("detection_fraction"),
                max_ei=event.get("max_ei"),
            )
    return Progress()


def public_job(settings: Settings, job: Job) -> JobPublic:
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
        progress=_progress(files),
        timings=timings,
        summary=job.summary,
        links=links,
    )
