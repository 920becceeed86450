"""The dispatcher: moves queued jobs onto a bounded executor and records how they end.

It runs as one asyncio task in the server. Every blocking step (SQLite, event-log
appends) goes through :func:`asyncio.to_thread`; the jobs themselves run in worker
processes (:func:`anatomap.service.worker.run_job`) on a ``concurrent.futures.Executor``: a local
:class:`~anatomap.service.pool.LocalPool` (``settings.workers`` processes, each of which
can be stopped on cancel or timeout and replaced) or, when ``settings.scheduler`` is
set, a Dask cluster's executor. At most ``settings.workers`` jobs are in flight either
way.

Durability. A terminal state is appended to the job's event log (fsync'd) *before* the
database records it, in the job writer's next batch commit
(:meth:`~anatomap.service.jobwriter.JobWriter.finish_nowait`); :func:`recover` (at
start-up) reconciles the two, so a crash between them loses nothing: a running job whose
log already ends in a terminal event takes that state; otherwise it is re-queued (up to
``max_attempts`` runs) or failed with the reason. The claim (``queued`` → ``running``)
and its ``running`` line are not fsync'd on their own: a power cut that undoes them
leaves the job queued, to run again (:meth:`~anatomap.service.jobstore.JobStore.claim_next`).
"""

from __future__ import annotations

import asyncio
import contextlib
import logging
import re
import shutil
from concurrent.futures import Executor, Future
from concurrent.futures.process import BrokenProcessPool
from typing import Any

from anatomap.service.eventlog import append_event, is_terminal, read_events, repair
from anatomap.service.jobfiles import JOB_ID_PATTERN, JobFiles
from anatomap.service.jobstore import Job, JobStore
from anatomap.service.jobwriter import JobWriter, WriterStopped
from anatomap.service.pool import LocalPool
from anatomap.service.settings import Settings
from anatomap.service.worker import log_internal_error, run_job

__all__ = ["Dispatcher", "recover"]

log = logging.getLogger("anatomap.service")


def recover(settings: Settings, store: JobStore) -> dict[str, int]:
    """Reconcile jobs left ``running`` by a crash; returns counts per decision."""
    counts = {"requeued": 0, "failed": 0, "finished": 0, "orphans_removed": 0}
    counts["orphans_removed"] = _remove_orphans(settings, store)
    for job in store.list(state="queued", limit=1_000_000):
        _restore_queued_log(JobFiles.of(settings.jobs_dir, job.id), job)
    for job in store.list(state="running", limit=1_000_000):
        files = JobFiles.of(settings.jobs_dir, job.id)
        files.dir.mkdir(parents=True, exist_ok=True)
        repair(files.events)
        last = None
        for _, event in read_events(files.events):
            if is_terminal(event):
                last = event
        if last is not None:
            store.finish(
                job.id, last["state"], error=last.get("error"), summary=last.get("summary")
            )
            counts["finished"] += 1
        elif job.cancel_requested:
            _record(settings, store, job, "cancelled", "cancelled on request (server restarted)")
            counts["finished"] += 1
        elif job.attempts < settings.max_attempts:
            reason = (
                f"the server stopped while attempt {job.attempts} was running; re-queued "
                f"(at most {settings.max_attempts} attempts)"
            )
            append_event(files.events, {"type": "state", "state": "queued", "reason": reason})
            store.requeue(job.id)
            counts["requeued"] += 1
        else:
            reason = (
                f"interrupted by a server restart during attempt {job.attempts} of "
                f"{settings.max_attempts}; not retried"
            )
            _record(settings, store, job, "failed", reason)
            counts["failed"] += 1
    return counts


def _restore_queued_log(files: JobFiles, job: Job) -> None:
    """A queued job's row is its acceptance record (:mod:`anatomap.service.jobwriter`):
    its first event line is not fsync'd on its own, so after a power cut the folder or
    the line may be gone. Cut a torn line; write the ``queued`` line again if none is left."""
    files.dir.mkdir(parents=True, exist_ok=True)
    repair(files.events)
    if next(read_events(files.events), None) is None:
        append_event(
            files.events,
            {"type": "state", "state": "queued", "kind": job.kind, "reason": "log restored"},
        )


def _remove_orphans(settings: Settings, store: JobStore) -> int:
    """At start-up (no request in flight): drop job folders a crash left without a
    database row (the 202 was never sent) and uploads no live ingestion job needs."""
    removed = 0
    for folder, needs_live in ((settings.jobs_dir, False), (settings.uploads_dir, True)):
        if not folder.is_dir():
            continue
        for entry in folder.iterdir():
            job = store.get(entry.name) if re.fullmatch(JOB_ID_PATTERN, entry.name) else None
            live = job is not None and job.state in ("queued", "running")
            if job is None or (needs_live and not live):
                shutil.rmtree(entry, ignore_errors=True)
                removed += 1
    return removed


def _record(
    settings: Settings,
    store: JobStore,
    job: Job,
    state: str,
    error: str | None,
    summary: dict[str, Any] | None = None,
    writer: JobWriter | None = None,
) -> None:
    """Append the terminal event (fsync'd), then record it in the database (in that
    order): in the job writer's next batch commit when ``writer`` is given (the server),
    else in a commit of its own (recovery at start-up, before the writer runs)."""
    files = JobFiles.of(settings.jobs_dir, job.id)
    event: dict[str, Any] = {"type": "state", "state": state, "attempt": job.attempts}
    if error:
        event["error"] = error
    if summary:
        event["summary"] = summary
    append_event(files.events, event)
    if writer is not None:
        try:
            writer.finish_nowait(job.id, state, error=error, summary=summary).result()
            return
        except WriterStopped:
            pass  # shutting down: record it directly
    store.finish(job.id, state, error=error, summary=summary)


class Dispatcher:
    """Feeds queued jobs to the executor; call :meth:`start` and :meth:`stop` from the
    server's lifespan and :meth:`wake` after enqueuing."""

    def __init__(self, settings: Settings, store: JobStore) -> None:
        self.settings = settings
        self.store = store
        self.capacity = settings.workers
        self._executor: Executor | None = None
        self._client: Any = None
        self._running: dict[str, asyncio.Future[Any]] = {}
        self._completions: set[asyncio.Task[None]] = set()  # strong refs until done
        self._wakeup = asyncio.Event()
        self._task: asyncio.Task[None] | None = None
        self._loop_ref: asyncio.AbstractEventLoop | None = None
        self._stopping = False
        #: The job writer, once the app has made it: outcomes are committed in its batches.
        self.writer: JobWriter | None = None

    # ---------------------------------------------------------------- lifecycle

    def _make_executor(self) -> Executor:
        if self.settings.scheduler:
            from distributed import Client

            if self._client is None:
                self._client = Client(self.settings.scheduler)
            executor: Executor = self._client.get_executor()
            return executor
        pool = LocalPool(
            self.settings.workers,
            pidfile=self.settings.worker_pidfile,
            memory_mb=self.settings.worker_memory_mb,
            nice=self.settings.worker_nice,
            job_timeout_s=self.settings.job_timeout_s,
            cancel_grace_s=self.settings.cancel_grace_s,
        )
        pool.start()
        return pool

    async def start(self) -> None:
        self._loop_ref = asyncio.get_running_loop()
        counts = await asyncio.to_thread(recover, self.settings, self.store)
        if any(counts.values()):
            log.warning("recovered jobs after restart: %s", counts)
        self._executor = await asyncio.to_thread(self._make_executor)
        self._task = asyncio.create_task(self._loop(), name="anatomap-dispatcher")

    async def stop(self) -> None:
        """Graceful shutdown: stop dispatching, put running jobs back in the queue (this
        does not count as an attempt), and stop the local workers instead of waiting."""
        self._stopping = True
        if self._task is not None:
            self._task.cancel()
            with contextlib.suppress(asyncio.CancelledError):
                await self._task
        running = list(self._running)
        self._running.clear()
        for job_id in running:
            await asyncio.to_thread(self._requeue_on_shutdown, job_id)
        if isinstance(self._executor, LocalPool):
            # Do not wait for running jobs (they are re-queued): stop the workers.
            await asyncio.to_thread(self._executor.shutdown, True)
        elif self._executor is not None:  # Dask's ClientExecutor: no cancel_futures
            self._executor.shutdown(wait=False)
        if self._client is not None:
            await asyncio.to_thread(self._client.close)

    def wake(self) -> None:
        """Look at the queue now (callable from any thread)."""
        if self._loop_ref is not None and not self._loop_ref.is_closed():
            self._loop_ref.call_soon_threadsafe(self._wakeup.set)

    @property
    def running(self) -> int:
        return len(self._running)

    # ---------------------------------------------------------------- the loop

    async def _loop(self) -> None:
        while True:
            try:
                while len(self._running) < self.capacity:
                    job = await asyncio.to_thread(self.store.claim_next)
                    if job is None:
                        break
                    await self._dispatch(job)
            except Exception:  # keep dispatching whatever one job did
                log.exception("dispatcher error")
            self._wakeup.clear()
            with contextlib.suppress(TimeoutError):
                await asyncio.wait_for(self._wakeup.wait(), timeout=1.0)

    async def _dispatch(self, job: Job) -> None:
        files = JobFiles.of(self.settings.jobs_dir, job.id)

        def prepare() -> None:
            files.dir.mkdir(parents=True, exist_ok=True)
            files.attempt_file.write_text(str(job.attempts))
            # Not fsync'd: like the claim it follows (JobStore.claim_next), losing it
            # to a power cut only means the job runs again; the terminal line is.
            append_event(
                files.events,
                {"type": "state", "state": "running", "attempt": job.attempts},
                durable=False,
            )

        try:
            await asyncio.to_thread(prepare)
        except OSError as exc:
            await asyncio.to_thread(
                _record, self.settings, self.store, job, "failed", f"could not start: {exc}"
            )
            return
        spec = {
            "id": job.id,
            "kind": job.kind,
            "params": job.params,
            "job_dir": str(files.dir),
            "store_dir": str(self.settings.scenario_store),
            "attempt": job.attempts,
            "errors_log": str(self.settings.errors_log),
        }
        assert self._executor is not None
        try:
            future: Future[Any] = self._executor.submit(run_job, spec)
        except (BrokenProcessPool, RuntimeError) as exc:
            await self._replace_pool()
            await asyncio.to_thread(self._after_crash, job, f"could not start: {exc}")
            return
        wrapped = asyncio.wrap_future(future)
        self._running[job.id] = wrapped
        wrapped.add_done_callback(lambda f: self._on_done(job, f))

    def _on_done(self, job: Job, future: asyncio.Future[Any]) -> None:
        task = asyncio.ensure_future(self._complete(job, future))
        self._completions.add(task)
        task.add_done_callback(self._completions.discard)

    async def _complete(self, job: Job, future: asyncio.Future[Any]) -> None:
        if self._stopping:  # shutting down: stop() has already re-queued the job
            return
        try:
            try:
                outcome = future.result()
            except BrokenProcessPool as exc:
                await self._replace_pool()
                await asyncio.to_thread(self._after_crash, job, f"worker process died: {exc}")
                return
            except Exception as exc:
                error_id = log_internal_error(
                    {"id": job.id, "errors_log": str(self.settings.errors_log)}, exc
                )
                outcome = {
                    "state": "failed",
                    "error": f"internal error {error_id} ({type(exc).__name__}); the server "
                    "log holds the details under this id",
                    "summary": None,
                }
            if outcome["state"] == "abandoned":
                return
            await asyncio.to_thread(
                _record,
                self.settings,
                self.store,
                job,
                outcome["state"],
                outcome.get("error"),
                outcome.get("summary"),
                self.writer,
            )
        except Exception:
            log.exception("could not record the outcome of job %s", job.id)
        finally:
            self._running.pop(job.id, None)
            self._wakeup.set()

    def _requeue_on_shutdown(self, job_id: str) -> None:
        files = JobFiles.of(self.settings.jobs_dir, job_id)
        files.attempt_file.write_text("0")  # a worker still running abandons the attempt
        reason = "the server shut down while the job was running; re-queued"
        append_event(files.events, {"type": "state", "state": "queued", "reason": reason})
        self.store.requeue(job_id, refund_attempt=True)

    def _after_crash(self, job: Job, reason: str) -> None:
        current = self.store.get(job.id)
        if current is None or current.state != "running":
            return
        if current.attempts < self.settings.max_attempts and not current.cancel_requested:
            files = JobFiles.of(self.settings.jobs_dir, job.id)
            append_event(files.events, {"type": "state", "state": "queued", "reason": reason})
            self.store.requeue(job.id)
        else:
            _record(self.settings, self.store, current, "failed", reason)

    async def _replace_pool(self) -> None:
        """A local pool replaces its own dead workers; a Dask executor needs nothing."""
