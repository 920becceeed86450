"""The job database: one SQLite table, WAL mode, every change committed before it is
acknowledged (``synchronous=FULL``), so a job answered with 202 survives a crash.

States: ``queued`` → ``running`` → ``succeeded`` | ``failed`` | ``cancelled``; a queued job
can be cancelled directly; a running job interrupted by a crash goes back to ``queued``
(up to ``max_attempts`` runs) or to ``failed`` with the reason.
"""

from __future__ import annotations

import json
import sqlite3
import threading
import time
import uuid
from collections.abc import Iterator
from contextlib import contextmanager
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from anatomap.planner.errors import AnatomapError

__all__ = ["Job", "JobStore", "QueueFull", "queue_full"]

_SCHEMA = """
CREATE TABLE IF NOT EXISTS jobs (
    id TEXT PRIMARY KEY,
    kind TEXT NOT NULL,
    state TEXT NOT NULL,
    params TEXT NOT NULL,
    created_at REAL NOT NULL,
    started_at REAL,
    finished_at REAL,
    attempts INTEGER NOT NULL DEFAULT 0,
    cancel_requested INTEGER NOT NULL DEFAULT 0,
    error TEXT,
    summary TEXT
);
CREATE INDEX IF NOT EXISTS jobs_state ON jobs (state, created_at);
"""


class QueueFull(AnatomapError):
    """The queue already holds the configured maximum of jobs (HTTP 429)."""


def queue_full(queued: int, limit: int) -> QueueFull:
    return QueueFull(f"the job queue is full ({queued} queued, limit {limit}); retry later")


@dataclass(frozen=True)
class Job:
    id: str
    kind: str
    state: str
    params: dict[str, Any]
    created_at: float
    started_at: float | None
    finished_at: float | None
    attempts: int
    cancel_requested: bool
    error: str | None
    summary: dict[str, Any] | None

    @classmethod
    def from_row(cls, row: sqlite3.Row) -> Job:
        return cls(
            id=row["id"],
            kind=row["kind"],
            state=row["state"],
            params=json.loads(row["params"]),
            created_at=row["created_at"],
            started_at=row["started_at"],
            finished_at=row["finished_at"],
            attempts=row["attempts"],
            cancel_requested=bool(row["cancel_requested"]),
            error=row["error"],
            summary=json.loads(row["summary"]) if row["summary"] else None,
        )


class JobStore:
    """Jobs in the SQLite file ``path``; safe to use from many threads and processes."""

    def __init__(self, path: Path) -> None:
        self.path = path
        path.parent.mkdir(parents=True, exist_ok=True)
        # One writer at a time within the process: SQLite's own busy handler backs off
        # by sleeping (up to 100 ms a try), which under load costs far more than a lock.
        self._write_lock = threading.Lock()
        self._local = threading.local()
        with self._connect() as db:
            db.execute("PRAGMA journal_mode=WAL")
            db.executescript(_SCHEMA)

    @contextmanager
    def _connect(self) -> Iterator[sqlite3.Connection]:
        """This thread's connection (opened once per thread and kept)."""
        db: sqlite3.Connection | None = getattr(self._local, "db", None)
        if db is None:
            db = sqlite3.connect(self.path, timeout=30.0, isolation_level=None)
            db.row_factory = sqlite3.Row
            db.execute("PRAGMA synchronous=FULL")
            self._local.db = db
        yield db

    @contextmanager
    def write_transaction(self) -> Iterator[sqlite3.Connection]:
        """One ``BEGIN IMMEDIATE`` transaction on this thread's connection, committed
        (durably: ``synchronous=FULL``) when the block ends, rolled back if it raises."""
        with self._transaction() as db:
            yield db

    @contextmanager
    def _transaction(self) -> Iterator[sqlite3.Connection]:
        with self._write_lock, self._connect() as db:
            db.execute("BEGIN IMMEDIATE")
            try:
                yield db
            except BaseException:
                db.execute("ROLLBACK")
                raise
            db.execute("COMMIT")

    @staticmethod
    def new_id() -> str:
        return uuid.uuid4().hex

    def create(self, job_id: str, kind: str, params: dict[str, Any], *, max_queue: int) -> Job:
        """Insert one queued job in its own commit, refusing with :class:`QueueFull` past
        ``max_queue``. The server accepts jobs through
        :class:`~anatomap.service.jobwriter.JobWriter`, which batches them; this is the
        one-off form (tools, tests)."""
        with self._transaction() as db:
            (queued,) = db.execute("SELECT COUNT(*) FROM jobs WHERE state = 'queued'").fetchone()
            if queued >= max_queue:
                raise queue_full(queued, max_queue)
            db.execute(
                "INSERT INTO jobs (id, kind, state, params, created_at) VALUES (?, ?, ?, ?, ?)",
                (job_id, kind, "queued", json.dumps(params), time.time()),
            )
        job = self.get(job_id)
        assert job is not None
        return job

    def get(self, job_id: str) -> Job | None:
        with self._connect() as db:
            row = db.execute("SELECT * FROM jobs WHERE id = ?", (job_id,)).fetchone()
        return Job.from_row(row) if row else None

    def state_of(self, job_id: str) -> tuple[str, str | None] | None:
        """The job's ``(state, error)`` alone (no params to decode): what a live tail
        checks every few seconds; None if there is no such job."""
        with self._connect() as db:
            row = db.execute("SELECT state, error FROM jobs WHERE id = ?", (job_id,)).fetchone()
        return (row["state"], row["error"]) if row else None

    def list(self, *, state: str | None = None, limit: int = 100, offset: int = 0) -> list[Job]:
        query = "SELECT * FROM jobs"
        args: list[Any] = []
        if state:
            query += " WHERE state = ?"
            args.append(state)
        query += " ORDER BY created_at DESC, id LIMIT ? OFFSET ?"
        args += [limit, offset]
        with self._connect() as db:
            return [Job.from_row(r) for r in db.execute(query, args).fetchall()]

    def claim_next(self) -> Job | None:
        """Move the oldest queued job to ``running`` (one more attempt) and return it."""
        with self._transaction() as db:
            row = db.execute(
                "SELECT id FROM jobs WHERE state = 'queued' ORDER BY created_at, id LIMIT 1"
            ).fetchone()
            if row is None:
                return None
            db.execute(
                "UPDATE jobs SET state = 'running', started_at = ?, attempts = attempts + 1 "
                "WHERE id = ?",
                (time.time(), row["id"]),
            )
        return self.get(row["id"])

    def finish(
        self,
        job_id: str,
        state: str,
        *,
        error: str | None = None,
        summary: dict[str, Any] | None = None,
    ) -> bool:
        """Record a terminal state for a running or queued job; False if already final."""
        with self._transaction() as db:
            cur = db.execute(
                "UPDATE jobs SET state = ?, finished_at = ?, error = ?, summary = ? "
                "WHERE id = ? AND state IN ('queued', 'running')",
                (state, time.time(), error, json.dumps(summary) if summary else None, job_id),
            )
            return cur.rowcount == 1

    def cancel_queued(self, job_id: str) -> bool:
        with self._transaction() as db:
            cur = db.execute(
                "UPDATE jobs SET state = 'cancelled', finished_at = ?, cancel_requested = 1, "
                "error = 'cancelled before it started' WHERE id = ? AND state = 'queued'",
                (time.time(), job_id),
            )
            return cur.rowcount == 1

    def request_cancel(self, job_id: str) -> None:
        with self._transaction() as db:
            db.execute("UPDATE jobs SET cancel_requested = 1 WHERE id = ?", (job_id,))

    def requeue(self, job_id: str, *, refund_attempt: bool = False) -> None:
        """Put a running job back in the queue (``refund_attempt``: the interrupted run
        does not count towards ``max_attempts``, as on a graceful shutdown)."""
        refund = 1 if refund_attempt else 0
        with self._transaction() as db:
            db.execute(
                "UPDATE jobs SET state = 'queued', started_at = NULL, "
                "attempts = MAX(attempts - ?, 0) WHERE id = ? AND state = 'running'",
                (refund, job_id),
            )

    def count(self, state: str) -> int:
        with self._connect() as db:
            (n,) = db.execute("SELECT COUNT(*) FROM jobs WHERE state = ?", (state,)).fetchone()
        return int(n)
