"""A job's durable event log: append-only JSON Lines, one fsync'd line per event.

Workers (progress) and the server (state changes) append to ``<job>/events.jsonl``; the
SSE endpoint tails it. An event's id is its line number (0-based), so writers never
coordinate: ``O_APPEND`` writes of one line are atomic on a local filesystem. A line is
only an event once its ``\\n`` is on disk; a torn last line (a crash mid-write) is
ignored by readers and cut off by :func:`repair`.

Lines not fsync'd on their own (``durable=False``): a new job's first ``queued`` line,
written by :mod:`anatomap.service.jobwriter` just before the database commit that
accepts the job (that row is the acceptance record; recovery writes the line again if
a power cut lost it); the ``running`` line the dispatcher appends after a claim (after
a power cut the job simply runs again, see :meth:`~anatomap.service.jobstore.JobStore.claim_next`);
and a running job's progress lines. Terminal states are always fsync'd, before the
database records them.
"""

from __future__ import annotations

import json
import os
import time
from collections.abc import Iterator
from pathlib import Path
from typing import Any

__all__ = [
    "EVENTS",
    "TERMINAL_STATES",
    "EventTail",
    "append_event",
    "event_line",
    "read_events",
    "repair",
]

EVENTS = "events.jsonl"
TERMINAL_STATES = frozenset({"succeeded", "failed", "cancelled"})


def event_line(event: dict[str, Any], *, t: float | None = None) -> bytes:
    """``event`` plus its wall-clock time ``t`` (now, by default) as one JSON line."""
    record = {"t": time.time() if t is None else t, **event}
    return (json.dumps(record, separators=(",", ":"), default=str) + "\n").encode()


def append_event(path: Path, event: dict[str, Any], *, durable: bool = True) -> None:
    """Append ``event`` (plus a wall-clock ``t``) as one line and fsync it.

    ``durable=False`` skips the fsync: for progress lines (a running job's iterations),
    which a crash makes moot — the job is re-queued and runs again as a new attempt, and
    a torn last line is cut by :func:`repair` — so they need not compete for the disk
    with the commits that accept jobs."""
    line = event_line(event)
    fd = os.open(path, os.O_WRONLY | os.O_APPEND | os.O_CREAT, 0o644)
    try:
        os.write(fd, line)
        if durable:
            os.fsync(fd)
    finally:
        os.close(fd)


def repair(path: Path) -> None:
    """Cut a torn (newline-less) last line left by a crash, so the next append is clean."""
    try:
        with open(path, "rb+") as f:
            data = f.read()
            end = data.rfind(b"\n") + 1
            if end != len(data):
                f.truncate(end)
                f.flush()
                os.fsync(f.fileno())
    except FileNotFoundError:
        return


def is_terminal(event: dict[str, Any]) -> bool:
    return event.get("type") == "state" and event.get("state") in TERMINAL_STATES


class EventTail:
    """Incremental reader of an event log: each :meth:`poll` returns the new events.

    Parameters
    ----------
    path : Path
        The ``events.jsonl`` file (it may not exist yet).
    after : int
        Return only events with an id greater than this (``-1``: all).
    """

    def __init__(self, path: Path, after: int = -1) -> None:
        self.path = path
        self.after = after
        self._offset = 0
        self._next_id = 0
        self.finished = False

    def poll(self) -> list[tuple[int, dict[str, Any]]]:
        """New complete events (cheap when there are none: one ``stat``)."""
        try:
            if os.stat(self.path).st_size <= self._offset:
                return []
            with open(self.path, "rb") as f:
                f.seek(self._offset)
                data = f.read()
        except FileNotFoundError:
            return []
        end = data.rfind(b"\n") + 1
        out: list[tuple[int, dict[str, Any]]] = []
        for raw in data[:end].splitlines():
            event_id = self._next_id
            self._next_id += 1
            try:
                event = json.loads(raw)
            except ValueError:
                continue
            if is_terminal(event):
                self.finished = True
            if event_id > self.after:
                out.append((event_id, event))
        self._offset += end
        return out


def read_events(path: Path, after: int = -1) -> Iterator[tuple[int, dict[str, Any]]]:
    """All complete events with id greater than ``after``."""
    yield from EventTail(path, after).poll()
