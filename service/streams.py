"""Tails for live jobs: the event log as Server-Sent Events, a growing MCAP log as bytes."""

from __future__ import annotations

import asyncio
import json
import re
from collections.abc import AsyncIterator, Awaitable, Callable
from pathlib import Path
from typing import Any

from fastapi.sse import KEEPALIVE_COMMENT, format_sse_event

from anatomap.service.eventlog import TERMINAL_STATES, EventTail
from anatomap.service.jobfiles import JobFiles
from anatomap.service.jobstore import JobStore
from anatomap.service.mcaplog import size_path

__all__ = ["last_event_after", "mcap_tail", "sse_events", "sse_frame"]

_DB_CHECK_EVERY_S = 2.0
_KEEPALIVE_S = 15.0
_DISCONNECT_CHECK_S = 1.0
_DB_CONFIRM_S = 5.0


_EVENT_ID = re.compile(r"[0-9]{1,18}")


def last_event_after(last_event_id: str | None) -> int:
    """The event id to resume after; anything but ASCII digits (Unicode digits, signs,
    huge numbers, garbage) means "from the start", as the SSE spec treats bad ids."""
    text = (last_event_id or "").strip()
    return int(text) if _EVENT_ID.fullmatch(text) else -1


def sse_frame(event_id: int | None, event: dict[str, Any]) -> bytes:
    """One event as ``text/event-stream`` bytes (its ``type`` as the SSE event name)."""
    return _frame(event_id, event)


def _frame(event_id: int | None, event: dict[str, Any]) -> bytes:
    return format_sse_event(
        data_str=json.dumps(event, separators=(",", ":")),
        event=str(event.get("type", "message")),
        id=None if event_id is None else str(event_id),
    )


_CHUNK = 1 << 20


async def sse_events(
    files: JobFiles,
    store: JobStore,
    job_id: str,
    after: int,
    poll_s: float,
    *,
    disconnected: Callable[[], Awaitable[bool]] | None = None,
) -> AsyncIterator[bytes]:
    """Every event after id ``after``, then new ones as they are appended, until the job's
    terminal state event, as ``text/event-stream`` bytes. Event ids are line numbers of
    the log, so a client resumes with ``Last-Event-ID``; a finished job replays its log
    and the stream ends. A comment line keeps idle connections alive."""
    tail = EventTail(files.events, after)
    idle_s = quiet_s = disconnect_at = 0.0
    while True:
        events = tail.poll()  # a stat, plus a small read when the log grew
        for event_id, event in events:
            yield _frame(event_id, event)
        if tail.finished:
            await _database_final(store, job_id, poll_s)
            return
        if events:
            idle_s = quiet_s = disconnect_at = 0.0
            continue
        idle_s += poll_s
        quiet_s += poll_s
        if quiet_s >= _KEEPALIVE_S:
            quiet_s = 0.0
            yield KEEPALIVE_COMMENT
        if disconnected is not None and idle_s >= disconnect_at:
            # Starlette's streaming response also cancels the stream when the client
            # leaves; this check (about once a second, not every poll: it costs a task
            # switch and a cancel scope per stream) covers a quiet stream it missed.
            disconnect_at = idle_s + _DISCONNECT_CHECK_S
            if await disconnected():
                return
        if idle_s >= _DB_CHECK_EVERY_S:
            idle_s = 0.0
            disconnect_at = 0.0
            row = await asyncio.to_thread(store.state_of, job_id)
            if row is not None and row[0] in TERMINAL_STATES:
                # The database is final but the log lacks the terminal line (a crash
                # between the two writes): read once more, then say so ourselves.
                for event_id, event in tail.poll():
                    yield _frame(event_id, event)
                if not tail.finished:
                    state, error = row
                    data: dict[str, Any] = {"type": "state", "state": state}
                    if error:
                        data["error"] = error
                    yield _frame(None, data)
                return
        await asyncio.sleep(poll_s)


async def _database_final(store: JobStore, job_id: str, poll_s: float) -> None:
    """Wait (a few seconds at most) until the database records the final state the log
    already has: the dispatcher appends the terminal event before it commits the state,
    and a client that reads the job when its stream ends must see it final."""
    deadline = asyncio.get_running_loop().time() + _DB_CONFIRM_S
    while True:
        row = await asyncio.to_thread(store.state_of, job_id)
        if row is None or row[0] in TERMINAL_STATES:
            return
        if asyncio.get_running_loop().time() >= deadline:
            return  # e.g. the server is stopping: recovery will record it
        await asyncio.sleep(min(poll_s, 0.02))


def _readable(path: Path) -> int | None:
    """Bytes of a log being written that end on a record boundary; None once closed."""
    try:
        return int(size_path(path).read_text())
    except FileNotFoundError:
        return None
    except ValueError:
        return 0


async def mcap_tail(
    stream: Any, path: Path, store: JobStore, job_id: str, *, follow: bool, poll_s: float
) -> AsyncIterator[bytes]:
    """Bytes of the open MCAP ``stream`` (the attempt's file at ``path``): what is written
    so far, and with ``follow`` everything up to the end of the run."""
    sent = 0
    try:
        while True:
            limit = await asyncio.to_thread(_readable, path)
            while limit is None or sent < limit:
                want = _CHUNK if limit is None else min(_CHUNK, limit - sent)
                data = await asyncio.to_thread(stream.read, want)
                if not data:
                    break
                sent += len(data)
                yield data
            if limit is None or not follow:
                return
            job = await asyncio.to_thread(store.get, job_id)
            if job is None or job.state in TERMINAL_STATES:
                if await asyncio.to_thread(_readable, path) is None:
                    continue  # closed meanwhile: send the summary section too
                return
            await asyncio.sleep(poll_s)
    finally:
        stream.close()
