"""Jobs: submit, list, inspect, cancel, follow (SSE), fetch the result and the MCAP log."""

from __future__ import annotations

import asyncio
from typing import Annotated, Any, Literal

from fastapi import APIRouter, Depends, Header, Path, Query, Request, Response
from fastapi.responses import FileResponse, StreamingResponse

from anatomap.service.deps import JobStoreDep, JobWriterDep, SettingsDep
from anatomap.service.errors import JobConflict, JobNotFound
from anatomap.service.jobfiles import JOB_ID_PATTERN, JobFiles
from anatomap.service.jobs_service import cancel, enqueue, get_job, public_job, sense_params
from anatomap.service.jobstore import Job, JobStore
from anatomap.service.models import INVALID_INPUT, JobCreate, JobList, JobPublic, Progress
from anatomap.service.streams import last_event_after, mcap_tail, sse_events

router = APIRouter(prefix="/jobs", tags=["jobs"], responses=INVALID_INPUT)

JobId = Annotated[str, Path(pattern=JOB_ID_PATTERN, description="32 hex digits")]


def _job(job_id: JobId, store: JobStoreDep) -> Job:
    return get_job(store, job_id)


JobDep = Annotated[Job, Depends(_job)]
_404: dict[int | str, dict[str, Any]] = {404: {"description": "no such job"}}
_JOB_LINKS = {
    name: {"operationId": op, "parameters": {"job_id": "$response.body#/id"}}
    for name, op in (
        ("GetJob", "read_job"),
        ("CancelJob", "cancel_job"),
        ("JobEvents", "job_events"),
        ("JobResult", "job_result"),
        ("JobLog", "job_log"),
    )
}


@router.post(
    "",
    status_code=202,
    response_model=JobPublic,
    responses={
        202: {"description": "accepted: the job is on disk", "links": _JOB_LINKS},
        400: {"description": "the body is not JSON"},
        404: {"description": "unknown scenario"},
        429: {"description": "queue full"},
    },
)
async def create_job(body: JobCreate, settings: SettingsDep, writer: JobWriterDep) -> JobPublic:
    """Queue a sensing episode; 202 once the job is on disk."""
    # On the event loop, not in the thread pool: the checks are cheap (a cached manifest,
    # arithmetic) and the durable write happens on the job writer's thread.
    params = sense_params(settings, body)
    job = await enqueue(settings, writer, JobStore.new_id(), "sense", params)
    return public_job(settings, job, progress=Progress())


@router.get("", response_model=JobList)
def list_jobs(
    settings: SettingsDep,
    store: JobStoreDep,
    state: Literal["queued", "running", "succeeded", "failed", "cancelled"] | None = None,
    limit: Annotated[int, Query(ge=1, le=1000)] = 100,
    offset: Annotated[int, Query(ge=0, le=10_000_000)] = 0,
) -> JobList:
    jobs = store.list(state=state, limit=limit, offset=offset)
    return JobList(jobs=[public_job(settings, j) for j in jobs])


@router.get("/{job_id}", response_model=JobPublic, responses=_404)
def read_job(job: JobDep, settings: SettingsDep) -> JobPublic:
    return public_job(settings, job)


@router.delete(
    "/{job_id}",
    response_model=JobPublic,
    responses={
        **_404,
        202: {"description": "cancellation requested"},
        409: {"description": "finished"},
    },
)
def cancel_job(
    job: JobDep, settings: SettingsDep, store: JobStoreDep, response: Response
) -> JobPublic:
    """Cancel: a queued job ends at once (200); a running one stops at its next
    iteration, or its worker is stopped after ``ANATOMAP_CANCEL_GRACE_S`` (202, then a
    ``cancelled`` state event)."""
    job = cancel(settings, store, job)
    if job.state == "running":
        response.status_code = 202
    return public_job(settings, job)


_SSE_DOC = {
    200: {
        "description": "``text/event-stream``: ``state`` and ``iteration`` events, JSON data",
        "content": {"text/event-stream": {"schema": {"type": "string"}}},
    },
    **_404,
}


@router.get("/{job_id}/events", response_class=StreamingResponse, responses=_SSE_DOC)
async def job_events(
    request: Request,
    job: JobDep,
    settings: SettingsDep,
    store: JobStoreDep,
    last_event_id: Annotated[str | None, Header(max_length=32)] = None,
) -> StreamingResponse:
    """Server-Sent Events: ``state`` events and one ``iteration`` event per planning
    iteration; ids are event-log line numbers (resume with ``Last-Event-ID``)."""
    files = JobFiles.of(settings.jobs_dir, job.id)
    body = sse_events(
        files,
        store,
        job.id,
        last_event_after(last_event_id),
        settings.poll_interval_s,
        disconnected=request.is_disconnected,
    )
    return StreamingResponse(
        body,
        media_type="text/event-stream",
        headers={"Cache-Control": "no-cache", "X-Accel-Buffering": "no"},
    )


@router.get(
    "/{job_id}/result",
    response_class=FileResponse,
    responses={
        **_404,
        409: {"description": "not finished"},
        200: {"content": {"application/json": {}}},
    },
)
def job_result(job: JobDep, settings: SettingsDep) -> FileResponse:
    """The full result JSON (path, metrics, AUPRC) of a succeeded job."""
    files = JobFiles.of(settings.jobs_dir, job.id)
    if job.state != "succeeded":
        raise JobConflict(f"job {job.id} is {job.state}; a result exists once it has succeeded")
    return FileResponse(files.result, media_type="application/json")


@router.get(
    "/{job_id}/log.mcap",
    response_class=StreamingResponse,
    responses={
        **_404,
        409: {"description": "no log written yet"},
        200: {"content": {"application/octet-stream": {}}},
        206: {"description": "partial content (range request on a finished log)"},
    },
)
async def job_log(
    job: JobDep,
    settings: SettingsDep,
    store: JobStoreDep,
    follow: bool = False,
) -> Response:
    """The MCAP log. Finished: the whole indexed file (range requests work). Running:
    the records written so far (a file without its summary; read it with a streaming
    reader), and with ``follow=true`` the rest as it is written."""
    files = JobFiles.of(settings.jobs_dir, job.id)
    headers = {"Content-Disposition": f'attachment; filename="{job.id}.mcap"'}
    path = files.mcap_attempt(job.attempts)
    if job.state not in ("queued", "running"):
        if files.mcap.is_file():
            return FileResponse(files.mcap, media_type="application/octet-stream", headers=headers)
        if not path.is_file():
            raise JobNotFound(f"job {job.id} ({job.state}) has no MCAP log")
        # A run cut short by a crash: what it wrote, without a summary section.
    try:
        stream = await asyncio.to_thread(open, path, "rb")
    except FileNotFoundError:
        if files.mcap.is_file():
            return FileResponse(files.mcap, media_type="application/octet-stream", headers=headers)
        if job.state not in ("queued", "running"):
            raise JobNotFound(f"job {job.id} ({job.state}) has no MCAP log") from None
        raise JobConflict(f"job {job.id} is {job.state} and has not written a log yet") from None
    body = mcap_tail(stream, path, store, job.id, follow=follow, poll_s=settings.poll_interval_s)
    return StreamingResponse(body, media_type="application/octet-stream", headers=headers)
