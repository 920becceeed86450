"""Planning sessions: a robot drives the planner step by step (see
:mod:`anatomap.service.sessions`).

``POST /sessions`` → 201 with the id and the first segment; then
``POST /sessions/{id}/observations`` with what the probe sensed along it → the next
segment, the map summary and ``done``. The state lives in a session process
(:mod:`anatomap.service.sessions_host`); this router checks the request's limits, moves
bytes and serves the session's files (events, MCAP log).
"""

from __future__ import annotations

import asyncio
import json
import math
import os
import shutil
import uuid
from collections.abc import AsyncIterator, Awaitable, Callable
from pathlib import Path
from typing import Annotated, Any

from fastapi import APIRouter, Header, Request, Response
from fastapi import Path as PathParam
from fastapi.responses import FileResponse, StreamingResponse
from fastapi.sse import KEEPALIVE_COMMENT

from anatomap.planner.budget import WorkLimitExceeded
from anatomap.planner.errors import ConfigError
from anatomap.planner.planning.registry import available_methods
from anatomap.service.deps import SettingsDep
from anatomap.service.errors import JobConflict, JobNotFound
from anatomap.service.eventlog import EventTail, append_event
from anatomap.service.jobfiles import JOB_ID_PATTERN
from anatomap.service.jobs_service import sense_params
from anatomap.service.jobstore import QueueFull
from anatomap.service.mcaplog import size_path
from anatomap.service.models import INVALID_INPUT, JobCreate
from anatomap.service.sessions_host import Reply, SessionHost
from anatomap.service.sessions_models import (
    ObservationIn,
    SessionCreate,
    SessionPublic,
    SessionStep,
)
from anatomap.service.settings import Settings
from anatomap.service.streams import last_event_after, sse_frame

__all__ = ["extend_openapi", "router"]

router = APIRouter(prefix="/sessions", tags=["sessions"], responses=INVALID_INPUT)

SessionId = Annotated[str, PathParam(pattern=JOB_ID_PATTERN, description="32 hex digits")]
_404: dict[int | str, dict[str, Any]] = {404: {"description": "no such session"}}


class SessionNotFound(JobNotFound):
    """No session with this id."""


class SessionConflict(JobConflict):
    """The request does not fit the session's state."""


def _host(request: Request) -> SessionHost:
    host: SessionHost = request.app.state.session_host
    return host


def _dir(settings: Settings, session_id: str) -> Path:
    return settings.sessions_dir / session_id


def _exists(settings: Settings, session_id: str) -> Path:
    d = _dir(settings, session_id)
    if not (d / "session.json").is_file():
        raise SessionNotFound(f"no session {session_id!r}")
    return d


async def _call(
    request: Request, settings: Settings, op: str, session_id: str, payload: Any = None
) -> Response:
    """A request on a stored session: the check that it exists and the call to its
    process, in one hop off the event loop."""
    host = _host(request)

    def call() -> Reply:
        _exists(settings, session_id)
        return host.call_sync(op, session_id, payload)

    return _reply(await asyncio.to_thread(call))


def _reply(reply: Reply) -> Response:
    headers = {"X-Session-Process-Ms": f"{reply.process_ms:.2f}"}
    if reply.timing:
        headers["X-Session-Timing"] = reply.timing
    return Response(
        reply.body, status_code=reply.status, media_type=reply.media_type, headers=headers
    )


def _check_limits(settings: Settings, body: SessionCreate) -> None:
    """The job API's limits (method, iterations, hinges, estimated work, start vertex)."""
    config = body.config
    if body.scenario_id is not None:
        sections = {k: getattr(config, k) for k in ("sensor", "map", "planner", "stop", "methods")}
        sense_params(
            settings,
            JobCreate(
                scenario_id=body.scenario_id,
                method=body.method,
                start_vertex=body.start_vertex,
                seed=body.seed,
                **sections,
            ),
        )
        return
    if body.method not in available_methods():
        raise ConfigError(
            f"method must be one of {list(available_methods())}, got {body.method[:60]!r}"
        )
    if config.stop.max_iterations > settings.max_iterations:
        raise WorkLimitExceeded(
            f"config.stop.max_iterations must be at most {settings.max_iterations} on this "
            f"server (ANATOMAP_MAX_ITERATIONS), got {config.stop.max_iterations}",
            "config.stop.max_iterations",
        )
    if math.prod(config.map.hinges) > settings.max_hinges:
        raise WorkLimitExceeded(
            f"config.map.hinges: at most {settings.max_hinges} hinges (ANATOMAP_MAX_HINGES)",
            "config.map.hinges",
        )


@router.post(
    "",
    status_code=201,
    response_model=SessionStep,
    responses={
        201: {"description": "created: the session is on disk; the first segment"},
        404: {"description": "unknown scenario"},
        429: {"description": "too many sessions (ANATOMAP_SESSION_MAX_COUNT)"},
    },
)
async def create_session(body: SessionCreate, request: Request, settings: SettingsDep) -> Response:
    """Open a planning session: the episode is set up exactly as a batch trial is, the
    start pose sensed, and the first segment planned."""
    await asyncio.to_thread(_check_limits, settings, body)
    root = settings.sessions_dir
    count = await asyncio.to_thread(lambda: sum(1 for _ in root.iterdir()))
    if count >= settings.session_max_count:
        raise QueueFull(
            f"{count} sessions are stored; at most {settings.session_max_count} "
            "(ANATOMAP_SESSION_MAX_COUNT): delete finished ones"
        )
    spec = json.loads(body.model_dump_json(exclude={"config"}))
    spec["config"] = json.loads(json.dumps(body.config.to_dict()))
    session_id = uuid.uuid4().hex
    reply = await _host(request).call("create", session_id, spec)
    return _reply(reply)


@router.post(
    "/{session_id}/observations",
    response_model=SessionStep,
    responses={
        **_404,
        409: {"description": "the session is over, or seq/segment do not fit"},
        503: {"description": "the session process failed; retry with the same seq"},
    },
    openapi_extra={
        "requestBody": {
            "required": True,
            "content": {
                "application/json": {"schema": {"$ref": "#/components/schemas/ObservationIn"}}
            },
        }
    },
)
async def post_observation(
    session_id: SessionId, request: Request, settings: SettingsDep
) -> Response:
    """Report what the probe sensed along the current segment (or ask to simulate it);
    the answer is the next segment. Idempotent per ``seq``. The body is validated in the
    session process (422 naming the field; the session is unchanged)."""
    raw = await request.body()
    if not raw:
        raise ConfigError("body: an observation (JSON) is required")
    return await _call(request, settings, "observe", session_id, raw)


@router.get("/{session_id}", response_model=SessionPublic, responses=_404)
async def read_session(session_id: SessionId, request: Request, settings: SettingsDep) -> Response:
    return await _call(request, settings, "get", session_id)


@router.get(
    "/{session_id}/map",
    responses={
        **_404,
        200: {
            "description": "occupancy, std and EI on the query lattice",
            "content": {"application/json": {}, "application/x-npz": {}},
        },
    },
)
async def session_map(
    session_id: SessionId,
    request: Request,
    settings: SettingsDep,
    accept: Annotated[str | None, Header(max_length=256)] = None,
) -> Response:
    """The map now: ``query_points_mm``, ``occupancy``, ``std``, ``ei``, ``observed`` as
    JSON, or as a NumPy ``.npz`` with ``Accept: application/x-npz``."""
    npz = "application/x-npz" in (accept or "")
    return await _call(request, settings, "map", session_id, npz)


@router.get(
    "/{session_id}/result",
    responses={**_404, 409: {"description": "not done, or no truth"}},
)
async def session_result(
    session_id: SessionId, request: Request, settings: SettingsDep
) -> Response:
    """The trial record (``results.json`` trial format) of a finished scenario session."""
    return await _call(request, settings, "result", session_id)


@router.delete("/{session_id}", responses=_404)
async def delete_session(
    session_id: SessionId, request: Request, settings: SettingsDep
) -> dict[str, str]:
    """Close the session and delete its files (its event stream ends)."""
    d = await asyncio.to_thread(_exists, settings, session_id)
    await _host(request).call("delete", session_id)

    def remove() -> None:
        append_event(d / "events.jsonl", {"type": "state", "state": "deleted"})
        grave = d.with_name(f".deleted-{session_id}")
        os.replace(d, grave)
        shutil.rmtree(grave, ignore_errors=True)

    await asyncio.to_thread(remove)
    return {"id": session_id, "state": "deleted"}


_KEEPALIVE_S = 15.0
_DISCONNECT_CHECK_S = 1.0


async def _sse(
    path: Path, after: int, poll_s: float, disconnected: Callable[[], Awaitable[bool]]
) -> AsyncIterator[bytes]:
    """A session's event log as SSE until its ``done``/``deleted`` state or until the
    session's folder is gone; the disconnect check runs about once a second, as for
    jobs (:func:`anatomap.service.streams.sse_events`)."""
    tail = EventTail(path, after)
    quiet = since_check = 0.0
    while True:
        events = await asyncio.to_thread(tail.poll)
        for event_id, event in events:
            yield sse_frame(event_id, event)
            if event.get("type") == "state" and event.get("state") in ("done", "deleted"):
                return
        if events:
            quiet = since_check = 0.0
            continue
        if not path.parent.exists():
            return
        since_check += poll_s
        if since_check >= _DISCONNECT_CHECK_S:
            since_check = 0.0
            if await disconnected():
                return
        quiet += poll_s
        if quiet >= _KEEPALIVE_S:
            quiet = 0.0
            yield KEEPALIVE_COMMENT
        await asyncio.sleep(poll_s)


@router.get(
    "/{session_id}/events",
    response_class=StreamingResponse,
    responses={
        **_404,
        200: {
            "description": "``text/event-stream``: ``state`` and ``iteration`` events",
            "content": {"text/event-stream": {"schema": {"type": "string"}}},
        },
    },
)
async def session_events(
    session_id: SessionId,
    request: Request,
    settings: SettingsDep,
    last_event_id: Annotated[str | None, Header(max_length=32)] = None,
) -> StreamingResponse:
    """Server-Sent Events as for jobs: ``state`` (active, done, deleted) and one
    ``iteration`` event per observation; ids are line numbers (``Last-Event-ID``)."""
    d = await asyncio.to_thread(_exists, settings, session_id)
    body = _sse(
        d / "events.jsonl",
        last_event_after(last_event_id),
        settings.poll_interval_s,
        request.is_disconnected,
    )
    return StreamingResponse(
        body,
        media_type="text/event-stream",
        headers={"Cache-Control": "no-cache", "X-Accel-Buffering": "no"},
    )


@router.get(
    "/{session_id}/log.mcap",
    response_class=StreamingResponse,
    responses={
        **_404,
        409: {"description": "no log written yet"},
        200: {"content": {"application/octet-stream": {}}},
    },
)
async def session_log(session_id: SessionId, settings: SettingsDep) -> Response:
    """The MCAP log (the jobs' Foxglove channels). While the session is open in its
    process: the records written so far (no summary section; read it with a streaming
    reader); once closed (evicted, or the server stopped): the whole indexed file."""
    d = await asyncio.to_thread(_exists, settings, session_id)
    path = d / "log.mcap"
    headers = {"Content-Disposition": f'attachment; filename="{session_id}.mcap"'}

    def read() -> bytes | None:
        try:
            limit = int(size_path(path).read_text())
        except (FileNotFoundError, ValueError):
            return None
        with open(path, "rb") as f:
            return f.read(limit)

    data = await asyncio.to_thread(read)
    if data is not None:
        return Response(data, media_type="application/octet-stream", headers=headers)
    if not path.is_file():
        raise SessionConflict(f"session {session_id} has not written a log yet")
    return FileResponse(path, media_type="application/octet-stream", headers=headers)


def extend_openapi(schema: dict[str, Any]) -> dict[str, Any]:
    """Add the observation body's schema (validated in the session process, so FastAPI
    does not know it) to the OpenAPI components."""
    doc = ObservationIn.model_json_schema(ref_template="#/components/schemas/{model}")
    components = schema.setdefault("components", {}).setdefault("schemas", {})
    for name, sub in doc.pop("$defs", {}).items():
        components.setdefault(name, sub)
    components["ObservationIn"] = doc
    return schema
