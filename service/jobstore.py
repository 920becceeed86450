"""The job database: one SQLite table, WAL mode, every change that a client is answered
about durable before the answer (``synchronous=FULL``, or a commit followed by
:meth:`JobStore.sync`), so a job answered with 202 survives a crash and a power cut.

States: ``queued`` → ``running`` → ``succeeded`` | ``failed`` | ``cancelled``; a queued job
can be cancelled directly; a running job interrupted by a crash goes back to ``queued``
(up to ``max_attempts`` runs) or to ``failed`` with the reason.

Three costs are kept off the commits that accept jobs:

* **Checkpoints.** SQLite's auto-checkpoint runs inside whichever commit crosses its
  threshold (copying the WAL into the database file and fsyncing both). Here a
  :class:`WalCheckpointer` thread checkpoints (``PASSIVE``: it never blocks a writer) from
  its own connection shortly after commits, which keeps the WAL short, so the next
  commits overwrite WAL blocks that already exist instead of growing the file (an
  ``fdatasync`` that changes a file's size also has to commit its metadata). The
  connections keep an auto-checkpoint at :data:`BACKSTOP_PAGES` only as a bound, should
  the thread fall behind (readers holding old snapshots) or not run.
* **The ``running`` transition** (:meth:`JobStore.claim_next`) commits on a second
  connection with ``synchronous=NORMAL``: no fsync of its own. A ``kill -9`` loses no
  committed WAL frame whatever the setting (the kernel has it); only a power cut before
  the next durable commit (which fsyncs the WAL file, these frames with it) can undo it,
  and then the job is simply queued again and runs as that attempt again. Cancels and
  re-queues stay ``synchronous=FULL``.
* **The fsync inside the commit.** The job writer (acceptances, terminal states)
  commits with ``write_transaction(synced=False)`` and then calls :meth:`JobStore.sync`
  outside the write lock, before it answers: the same ``fdatasync`` of the WAL file, but
  the next transaction need not wait for it.
"""

from __future__ import annotations

import json
import logging
import os
import sqlite3
import threading
import time
import uuid
from collections.abc import Callable, Iterator
from contextlib import contextmanager
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from anatomap.planner.errors import AnatomapError

__all__ = [
    "BACKSTOP_PAGES",
    "Job",
    "JobStore",
    "QueueFull",
    "WalCheckpointer",
    "finish_in",
    "queue_full",
]

log = logging.getLogger("anatomap.service")

#: Every connection's own auto-checkpoint (WAL pages, 4 KiB each): only reached if the
#: background :class:`WalCheckpointer` falls behind or is not running (tools, tests).
BACKSTOP_PAGES = 4000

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
        self._sync_lock = threading.Lock()
        self._wal_fds: dict[int, int] = {}  # WAL inode -> an open descriptor (see sync)
        #: Told after every commit (a :class:`WalCheckpointer`, when one runs).
        self.committed: Callable[[], None] | None = None
        with self._connect() as db:
            db.execute("PRAGMA journal_mode=WAL")
            db.executescript(_SCHEMA)

    def connection(self, *, durable: bool = True) -> sqlite3.Connection:
        """A new connection to the database, as the store opens its own: ``durable``
        commits fsync the WAL (``synchronous=FULL``), others do not (``NORMAL``)."""
        db = sqlite3.connect(self.path, timeout=30.0, isolation_level=None)
        db.row_factory = sqlite3.Row
        db.execute(f"PRAGMA synchronous={'FULL' if durable else 'NORMAL'}")
        db.execute(f"PRAGMA wal_autocheckpoint={BACKSTOP_PAGES}")
        return db

    @contextmanager
    def _connect(self, *, durable: bool = True) -> Iterator[sqlite3.Connection]:
        """This thread's connection (opened once per thread and kept); ``durable=False``:
        its second connection, whose commits are not fsync'd (see the module docstring)."""
        name = "db" if durable else "relaxed"
        db: sqlite3.Connection | None = getattr(self._local, name, None)
        if db is None:
            db = self.connection(durable=durable)
            setattr(self._local, name, db)
        yield db

    @contextmanager
    def write_transaction(self, *, synced: bool = True) -> Iterator[sqlite3.Connection]:
        """One ``BEGIN IMMEDIATE`` transaction on this thread's connection, committed
        (durably: ``synchronous=FULL``) when the block ends, rolled back if it raises.

        ``synced=False`` commits without the fsync (``synchronous=NORMAL``): the caller
        must call :meth:`sync` before it tells anyone about the change. That is the same
        fsync of the same WAL file, made after the write lock is released, so the next
        transaction need not wait for it (the job writer's group commit)."""
        with self._transaction(durable=synced) as db:
            yield db

    def sync(self) -> None:
        """Make every commit made so far durable: ``fdatasync`` the WAL file, which is
        what ``synchronous=FULL`` does inside each commit; an ``fdatasync`` started after
        a commit's ``write`` covers it, whichever connection wrote it. The first time a
        WAL file is seen (a new inode) its folder is fsync'd as well, as SQLite itself
        does on its first sync of a new WAL. No WAL file: nothing is pending (a closing
        connection checkpointed it into the database file and fsync'd that)."""
        wal = self.path.with_name(self.path.name + "-wal")
        try:
            fd = self._wal_fd(wal)
        except FileNotFoundError:
            return
        os.fdatasync(fd)

    def close(self) -> None:
        """Close the WAL descriptors that :meth:`sync` keeps open (the service calls it
        at shutdown, after its last sync; idempotent). Connections are per call and
        need no closing."""
        with self._sync_lock:
            fds, self._wal_fds = list(self._wal_fds.values()), {}
        for fd in fds:
            os.close(fd)

    def _wal_fd(self, wal: Path) -> int:
        """An open descriptor of the current WAL file (kept open: a sync may be using it).
        One ``stat`` when the file is known; a new file is opened, and the descriptor is
        keyed by the inode it actually opened, so a WAL replaced between the ``stat`` and
        the ``open`` is still the one synced."""
        inode = os.stat(wal).st_ino
        with self._sync_lock:
            fd = self._wal_fds.get(inode)
            if fd is not None:
                return fd
            fd = os.open(wal, os.O_RDONLY)
            inode = os.fstat(fd).st_ino
            known = self._wal_fds.get(inode)
            if known is not None:
                os.close(fd)
                return known
            dir_fd = os.open(self.path.parent, os.O_RDONLY)
            try:
                os.fsync(dir_fd)  # the new WAL file's name is durable too
            finally:
                os.close(dir_fd)
            self._wal_fds[inode] = fd
            return fd

    @contextmanager
    def _transaction(self, *, durable: bool = True) -> Iterator[sqlite3.Connection]:
        with self._write_lock, self._connect(durable=durable) as db:
            db.execute("BEGIN IMMEDIATE")
            try:
                yield db
            except BaseException:
                db.execute("ROLLBACK")
                raise
            db.execute("COMMIT")
        if self.committed is not None:
            self.committed()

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
        """Move the oldest queued job to ``running`` (one more attempt) and return it.

        Not fsync'd on its own (see the module docstring): after a power cut that undoes
        it, the job is queued again with the same attempt count and simply runs again."""
        with self._transaction(durable=False) as db:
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
        """Record a terminal state for a running or queued job in its own commit; False
        if already final. The server's dispatcher records outcomes through
        :meth:`~anatomap.service.jobwriter.JobWriter.finish_nowait` instead, in the job
        writer's batch commit (the same SQL: :func:`finish_in`)."""
        with self._transaction() as db:
            return finish_in(db, job_id, state, error=error, summary=summary)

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


def finish_in(
    db: sqlite3.Connection,
    job_id: str,
    state: str,
    *,
    error: str | None = None,
    summary: dict[str, Any] | None = None,
) -> bool:
    """:meth:`JobStore.finish`'s update, inside the caller's transaction."""
    cur = db.execute(
        "UPDATE jobs SET state = ?, finished_at = ?, error = ?, summary = ? "
        "WHERE id = ? AND state IN ('queued', 'running')",
        (state, time.time(), error, json.dumps(summary) if summary else None, job_id),
    )
    return cur.rowcount == 1


class WalCheckpointer:
    """Checkpoints the store's WAL from its own thread and connection, off the commits.

    Every commit wakes it (:attr:`JobStore.committed`); it then waits ``delay_s`` (so a
    burst of commits costs one checkpoint) and runs ``PRAGMA wal_checkpoint(PASSIVE)``,
    which copies the committed WAL frames into the database file and fsyncs it without
    blocking writers. Once a checkpoint has copied everything, the next commit starts
    the WAL over from its beginning, so the WAL file stays at the size of a few bursts.
    ``checkpoints`` and ``incomplete`` count what it did (benchmarks, tests).
    """

    def __init__(self, store: JobStore, *, delay_s: float = 0.2) -> None:
        self.store = store
        self.delay_s = delay_s
        self.checkpoints = 0
        #: Checkpoints that could not copy every frame (a reader held an old snapshot or
        #: a writer added frames meanwhile): the next one catches up.
        self.incomplete = 0
        self._wake = threading.Event()
        self._stopping = False
        self._thread: threading.Thread | None = None

    def start(self) -> None:
        self.store.committed = self._wake.set
        self._thread = threading.Thread(
            target=self._run, name="anatomap-wal-checkpoint", daemon=True
        )
        self._thread.start()

    def stop(self) -> None:
        """Stop the thread (after one last checkpoint of what is committed)."""
        if self.store.committed == self._wake.set:
            self.store.committed = None
        self._stopping = True
        self._wake.set()
        if self._thread is not None:
            self._thread.join()
            self._thread = None

    def _run(self) -> None:
        db = self.store.connection()
        try:
            while not self._stopping:
                self._wake.wait()
                if not self._stopping:
                    time.sleep(self.delay_s)  # let the burst finish first
                self._wake.clear()
                try:
                    self.checkpoint(db)
                except sqlite3.Error:
                    log.exception("WAL checkpoint failed (the next commit retries it)")
        finally:
            db.close()

    def checkpoint(self, db: sqlite3.Connection) -> None:
        busy, frames, copied = db.execute("PRAGMA wal_checkpoint(PASSIVE)").fetchone()
        self.checkpoints += 1
        if busy or copied < frames:
            self.incomplete += 1
