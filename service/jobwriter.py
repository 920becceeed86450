"""The one writer of new jobs: a thread that accepts submissions in batches.

A submission (``POST /jobs``, ``POST /scenarios``) is validated on the event loop and
then handed to :class:`JobWriter`; the route awaits its future and answers 202 once the
future resolves. The writer thread takes every submission waiting, and for the batch:

1. opens one SQLite write transaction (``BEGIN IMMEDIATE``) and counts the queued jobs
   there, so the queue limit (429) is exact whatever else changes the queue;
2. for each submission the limit admits, creates the job folder, writes its ``queued``
   event line and inserts its row (a refused one writes nothing);
3. commits, without an fsync inside the commit (``synchronous=NORMAL`` on this
   connection), and releases the write lock;
4. hands the batch to one of :data:`SYNC_THREADS` threads, which ``fdatasync`` the WAL
   file (:meth:`~anatomap.service.jobstore.JobStore.sync`: the fsync ``synchronous=FULL``
   would have made inside the commit) and only then resolve the batch's futures and
   wake the dispatcher. Meanwhile this thread already runs the next batch: a submission
   waits for the transaction ahead of it (a millisecond or so), not for its fsync, and
   the fsyncs of consecutive batches overlap on the disk.

The dispatcher's outcomes (a job's terminal state, :meth:`JobWriter.finish_nowait`) go
into the same batches: applied first in the transaction (a finished job no longer
counts against the queue limit), committed by the same fsync. So an outcome neither
costs a WAL fsync of its own nor holds the database's write lock through one while
submissions wait; its terminal event line is fsync'd by the dispatcher before it is
handed over, as before.

Durability. The committed row, which holds the whole job spec, is the acceptance record:
a 202 is only sent after the commit that holds it, and after an ``fdatasync`` of the
WAL file that began after that commit (so the row is on disk, as with
``synchronous=FULL``; a ``kill -9`` loses no committed WAL frame in any case). The
event line is written before the commit but not fsync'd on its own; a crash that kills
the process (``kill -9``) loses nothing the kernel already has, and after a power cut
:func:`anatomap.service.dispatcher.recover` writes the ``queued`` line again for any
queued job whose log lost it. A crash before the commit, or before its fsync returned,
leaves at most a folder without a row (recovery removes it) or a queued job whose 202
was never sent (it runs; the client's retry is a second job).

Why a thread, not the route's own thread: the old path ran each submission in FastAPI's
thread pool, where 20 concurrent submitters queued for a pool thread and then contended
for the store's lock and the GIL, and paid one event-line fsync each. Here the route
never leaves the event loop, and the fsyncs are one per batch, off the writer thread.
"""

from __future__ import annotations

import asyncio
import json
import logging
import os
import queue
import shutil
import sqlite3
import threading
import time
from collections.abc import Callable
from concurrent.futures import Future, ThreadPoolExecutor
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from anatomap.service.eventlog import event_line
from anatomap.service.jobfiles import JobFiles
from anatomap.service.jobstore import Job, JobStore, QueueFull, finish_in, queue_full

__all__ = ["JobWriter", "WriterStopped"]

log = logging.getLogger("anatomap.service")


class WriterStopped(QueueFull):
    """The server is shutting down and accepts no more jobs: answered like a full queue
    (429, retry later), since the retry reaches the restarted server."""


@dataclass
class _Submission:
    job_id: str
    kind: str
    params: dict[str, Any]
    max_queue: int
    cleanup: Path | None
    future: Future[Job] = field(default_factory=Future)


@dataclass
class _Finish:
    job_id: str
    state: str
    error: str | None
    summary: dict[str, Any] | None
    future: Future[bool] = field(default_factory=Future)


_STOP = object()
#: fsyncs of committed batches that may be in flight at once.
SYNC_THREADS = 4


class JobWriter:
    """Accepts new jobs durably, in batches, on one thread.

    Parameters
    ----------
    store : JobStore
        The job database.
    jobs_dir : Path
        Where job folders go (``<jobs_dir>/<job id>/``).
    on_accepted : callable
        Called (from a sync thread) once a batch with accepted jobs is committed and
        fsync'd: the dispatcher's ``wake``.
    """

    def __init__(self, store: JobStore, jobs_dir: Path, on_accepted: Callable[[], None]) -> None:
        self.store = store
        self.jobs_dir = jobs_dir
        self.on_accepted = on_accepted
        self._queue: queue.SimpleQueue[_Submission | _Finish | object] = queue.SimpleQueue()
        self._thread: threading.Thread | None = None
        self._closed = False
        self._lock = threading.Lock()
        #: The fsyncs of committed batches run here, a few at a time (see the docstring).
        self._syncs = ThreadPoolExecutor(SYNC_THREADS, thread_name_prefix="anatomap-job-sync")
        #: Sizes of the batches written so far (for benchmarks and tests).
        self.batches = 0
        self.batched_jobs = 0

    def start(self) -> None:
        self._thread = threading.Thread(target=self._run, name="anatomap-job-writer", daemon=True)
        self._thread.start()

    def stop(self) -> None:
        """Finish every submission already handed over, then end the thread."""
        with self._lock:
            if self._closed:
                return
            self._closed = True
            self._queue.put(_STOP)
        if self._thread is not None:
            self._thread.join()
        self._syncs.shutdown(wait=True)  # every committed batch synced and answered

    def submit_nowait(
        self,
        job_id: str,
        kind: str,
        params: dict[str, Any],
        *,
        max_queue: int,
        cleanup: Path | None = None,
    ) -> Future[Job]:
        """Hand a validated job over; the future gives the queued :class:`Job` once it is
        committed, or raises :class:`QueueFull` (nothing written) or the write's error."""
        sub = _Submission(job_id, kind, params, max_queue, cleanup)
        self._enqueue(sub, "the server is shutting down; retry later")
        return sub.future

    def finish_nowait(
        self,
        job_id: str,
        state: str,
        *,
        error: str | None = None,
        summary: dict[str, Any] | None = None,
    ) -> Future[bool]:
        """Record a job's terminal state in the next batch commit
        (:meth:`JobStore.finish`'s update); the future gives whether the row changed (False:
        already final) once committed and fsync'd. Raises :class:`WriterStopped` once stopped: the
        caller then records it itself."""
        item = _Finish(job_id, state, error, summary)
        self._enqueue(item, "the job writer has stopped")
        return item.future

    def _enqueue(self, item: _Submission | _Finish, stopped: str) -> None:
        """Queue ``item`` for the writer thread; :class:`WriterStopped` (``stopped``) once
        :meth:`stop` has begun, so nothing is queued behind the stop marker."""
        with self._lock:
            if self._closed:
                raise WriterStopped(stopped)
            self._queue.put(item)

    async def submit(
        self,
        job_id: str,
        kind: str,
        params: dict[str, Any],
        *,
        max_queue: int,
        cleanup: Path | None = None,
    ) -> Job:
        future = self.submit_nowait(job_id, kind, params, max_queue=max_queue, cleanup=cleanup)
        # A request cancelled before its batch starts is dropped unwritten; once the batch
        # has it, it is written whatever happens to the request (a lost 202).
        return await asyncio.wrap_future(future)

    # ------------------------------------------------------------------ the thread

    def _run(self) -> None:
        stopping = False
        while not stopping:
            batch: list[_Submission] = []
            finishes: list[_Finish] = []
            item = self._queue.get()
            while True:
                if item is _STOP:
                    stopping = True
                elif isinstance(item, _Finish):
                    if item.future.set_running_or_notify_cancel():
                        finishes.append(item)
                else:
                    assert isinstance(item, _Submission)
                    if item.future.set_running_or_notify_cancel():
                        batch.append(item)
                    else:  # its request was cancelled while it waited
                        self._cleanup(item)
                try:
                    item = self._queue.get_nowait()
                except queue.Empty:
                    break
            if batch or finishes:
                try:
                    self._write(batch, finishes)
                except BaseException as exc:  # never leave a caller waiting
                    log.exception("job writer: batch of %d failed", len(batch) + len(finishes))
                    futures: list[Future[Any]] = [s.future for s in batch]
                    futures += [f.future for f in finishes]
                    for future in futures:
                        if not future.done():
                            future.set_exception(exc)

    def _write(self, batch: list[_Submission], finishes: list[_Finish] | None = None) -> None:
        finishes = finishes or []
        accepted: list[tuple[_Submission, Job]] = []
        refused: list[tuple[_Submission, BaseException]] = []
        made: list[Path] = []
        changed: list[bool] = []
        try:
            with self.store.write_transaction(synced=False) as db:
                for fin in finishes:
                    changed.append(
                        finish_in(db, fin.job_id, fin.state, error=fin.error, summary=fin.summary)
                    )
                (queued,) = db.execute(
                    "SELECT COUNT(*) FROM jobs WHERE state = 'queued'"
                ).fetchone()
                now = time.time()
                for sub in batch:
                    if queued >= sub.max_queue:
                        refused.append((sub, queue_full(queued, sub.max_queue)))
                        continue
                    files = JobFiles.of(self.jobs_dir, sub.job_id)
                    try:
                        files.dir.mkdir(parents=True, exist_ok=False)
                    except OSError as exc:
                        refused.append((sub, exc))
                        continue
                    made.append(files.dir)
                    try:
                        _write_first_event(files.events, sub.kind, now)
                        params = json.dumps(sub.params)
                        job = _queued_job(sub, json.loads(params), now)
                        db.execute(
                            "INSERT INTO jobs (id, kind, state, params, created_at) "
                            "VALUES (?, ?, ?, ?, ?)",
                            (sub.job_id, sub.kind, "queued", params, now),
                        )
                    except (OSError, sqlite3.Error, TypeError, ValueError) as exc:
                        shutil.rmtree(files.dir, ignore_errors=True)
                        made.remove(files.dir)
                        refused.append((sub, exc))
                        continue
                    queued += 1
                    accepted.append((sub, job))
        except BaseException as exc:
            # The commit (or the count) failed: nothing of the batch is accepted.
            for path in made:
                shutil.rmtree(path, ignore_errors=True)
            for sub in batch:
                self._cleanup(sub)
                sub.future.set_exception(exc)
            for fin in finishes:
                fin.future.set_exception(exc)
            return
        self.batches += 1
        self.batched_jobs += len(accepted)
        for sub, error in refused:  # nothing of theirs was written: answer at once
            self._cleanup(sub)
            sub.future.set_exception(error)
        if accepted or finishes:
            # The fsync, off this thread: the next batch's transaction need not wait.
            finished = list(zip(finishes, changed, strict=True))
            self._syncs.submit(self._sync_then_answer, accepted, finished)

    def _sync_then_answer(
        self, accepted: list[tuple[_Submission, Job]], finished: list[tuple[_Finish, bool]]
    ) -> None:
        """Make the batch durable (:meth:`JobStore.sync`), then resolve its futures and
        wake the dispatcher: no 202 before the fsync that holds its row returned."""
        try:
            self.store.sync()
        except BaseException as exc:
            log.exception("job writer: fsync of a committed batch failed")
            for sub, _ in accepted:
                sub.future.set_exception(exc)
            for fin, _ in finished:
                fin.future.set_exception(exc)
            return
        for sub, job in accepted:
            sub.future.set_result(job)
        for fin, done in finished:
            fin.future.set_result(done)
        if accepted:
            try:
                self.on_accepted()
            except Exception:
                log.exception("job writer: could not wake the dispatcher")

    @staticmethod
    def _cleanup(sub: _Submission) -> None:
        if sub.cleanup is not None:
            shutil.rmtree(sub.cleanup, ignore_errors=True)


def _write_first_event(path: Path, kind: str, t: float) -> None:
    """The ``queued`` line of a new job's log (the row's commit makes it durable; see the
    module docstring), written with ``O_EXCL``: the folder is new, so is the log."""
    line = event_line({"type": "state", "state": "queued", "kind": kind}, t=t)
    fd = os.open(path, os.O_WRONLY | os.O_APPEND | os.O_CREAT | os.O_EXCL, 0o644)
    try:
        os.write(fd, line)
    finally:
        os.close(fd)


def _queued_job(sub: _Submission, params: dict[str, Any], now: float) -> Job:
    """The row just inserted, as :meth:`JobStore.get` would read it back."""
    return Job(
        id=sub.job_id,
        kind=sub.kind,
        state="queued",
        params=params,
        created_at=now,
        started_at=None,
        finished_at=None,
        attempts=0,
        cancel_requested=False,
        error=None,
        summary=None,
    )
