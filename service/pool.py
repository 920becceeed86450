"""The local worker pool: one process per slot, which the server can stop at any time.

A ``ProcessPoolExecutor`` cannot stop one job: killing a worker breaks the whole pool
(every other running job with it). :class:`LocalPool` keeps one long-lived thread per
slot, and each thread owns one worker process
(:mod:`anatomap.service.workerproc`), talking to it over two pipes (one JSON line per
job and per outcome). While a job runs, its thread watches

- the job's ``cancel`` flag: the worker stops cooperatively at its next iteration; if it
  has not within ``cancel_grace_s``, the thread kills the process (→ ``cancelled``);
- the wall clock: past ``job_timeout_s`` the process is killed (→ ``failed``, reason);
- the process: if it dies (a crash, the kernel's OOM killer), the future raises
  :class:`WorkerDied` and the dispatcher re-queues or fails the job.

A killed or dead worker is replaced at once by the same thread, so the process's
parent-death signal is tied to a thread that lives as long as the server. Worker pids
are recorded in ``<data>/workers.json``; :meth:`LocalPool.start` first kills any worker
a previous server left behind (matched by pid *and* start time, so a reused pid is
never hit).
"""

from __future__ import annotations

import contextlib
import json
import logging
import os
import queue
import select
import signal
import subprocess
import sys
import threading
import time
from concurrent.futures import Executor, Future
from concurrent.futures.process import BrokenProcessPool
from pathlib import Path
from typing import Any

from anatomap.planner.storage import atomic_write_json
from anatomap.service.jobfiles import JobFiles

__all__ = ["LocalPool", "WorkerDied", "reap_stale_workers"]

log = logging.getLogger("anatomap.service")

_POLL_S = 0.1
_READY_TIMEOUT_S = 120.0


class WorkerDied(BrokenProcessPool):
    """The worker process running a job exited without an outcome."""


def _start_time(pid: int) -> str | None:
    """The process's start time (clock ticks since boot) from /proc, or None."""
    try:
        stat = Path(f"/proc/{pid}/stat").read_text()
    except OSError:
        return None
    return stat.rsplit(")", 1)[1].split()[19]


def reap_stale_workers(pidfile: Path) -> int:
    """Kill the workers a previous server recorded in ``pidfile`` (if they still run and
    are the same processes); returns how many were killed."""
    try:
        entries = json.loads(pidfile.read_text())
    except (OSError, ValueError):
        return 0
    killed = 0
    for entry in entries if isinstance(entries, list) else []:
        try:
            pid, started = int(entry["pid"]), str(entry["start"])
        except (KeyError, TypeError, ValueError):
            continue
        if pid != os.getpid() and _start_time(pid) == started:
            with contextlib.suppress(ProcessLookupError, PermissionError):
                os.kill(pid, signal.SIGKILL)
                killed += 1
    return killed


class _Worker:
    """One worker process and its pipes."""

    def __init__(self, env: dict[str, str]) -> None:
        to_child_r, self._to_child = os.pipe()
        self._from_child, from_child_w = os.pipe()
        try:
            self.proc = subprocess.Popen(
                [
                    sys.executable,
                    "-m",
                    "anatomap.service.workerproc",
                    str(to_child_r),
                    str(from_child_w),
                ],
                pass_fds=(to_child_r, from_child_w),
                env=env,
                stdin=subprocess.DEVNULL,
            )
        finally:
            os.close(to_child_r)
            os.close(from_child_w)
        os.set_blocking(self._from_child, False)
        self._buffer = b""
        self.ready = False
        self.start = _start_time(self.proc.pid) or ""

    @property
    def pid(self) -> int:
        return self.proc.pid

    def alive(self) -> bool:
        return self.proc.poll() is None

    def send(self, message: dict[str, Any]) -> None:
        data = json.dumps(message, default=str).encode() + b"\n"
        view = memoryview(data)
        while view:
            n = os.write(self._to_child, view)
            view = view[n:]

    def receive(self, timeout_s: float) -> dict[str, Any] | None:
        """The next message, or None if none arrived within ``timeout_s``."""
        if b"\n" not in self._buffer:
            ready, _, _ = select.select([self._from_child], [], [], timeout_s)
            if ready:
                try:
                    chunk = os.read(self._from_child, 1 << 16)
                except BlockingIOError:
                    chunk = b""
                self._buffer += chunk
        if b"\n" not in self._buffer:
            return None
        line, self._buffer = self._buffer.split(b"\n", 1)
        message: dict[str, Any] = json.loads(line)
        return message

    def kill(self) -> None:
        with contextlib.suppress(ProcessLookupError):
            self.proc.kill()
        with contextlib.suppress(subprocess.TimeoutExpired):
            self.proc.wait(10)
        for fd in (self._to_child, self._from_child):
            with contextlib.suppress(OSError):
                os.close(fd)


class LocalPool(Executor):
    """``workers`` slots of :mod:`anatomap.service.workerproc` processes.

    ``submit(fn, spec)`` accepts only :func:`anatomap.service.worker.run_job` (the worker
    process always runs that); the future's result is the job's outcome dict.
    """

    def __init__(
        self,
        workers: int,
        *,
        pidfile: Path,
        memory_mb: int,
        nice: int = 10,
        job_timeout_s: float,
        cancel_grace_s: float,
    ) -> None:
        self.size = workers
        self.pidfile = pidfile
        self.memory_mb = memory_mb
        self.nice = nice
        self.job_timeout_s = job_timeout_s
        self.cancel_grace_s = cancel_grace_s
        self._queue: queue.Queue[tuple[dict[str, Any], Future[Any]] | None] = queue.Queue()
        self._workers: dict[int, _Worker] = {}
        self._lock = threading.Lock()
        self._threads: list[threading.Thread] = []
        self._shutdown = False
        self.replaced = 0

    # ----------------------------------------------------------------- lifecycle
    def start(self) -> None:
        killed = reap_stale_workers(self.pidfile)
        if killed:
            log.warning("killed %d worker(s) left by a previous server", killed)
        for slot in range(self.size):
            thread = threading.Thread(
                target=self._slot, args=(slot,), name=f"anatomap-slot-{slot}", daemon=True
            )
            thread.start()
            self._threads.append(thread)

    def submit(self, fn: Any, /, *args: Any, **kwargs: Any) -> Future[Any]:
        from anatomap.service.worker import run_job

        if fn is not run_job or len(args) != 1 or kwargs:
            raise TypeError("LocalPool runs run_job(spec) only")
        if self._shutdown:
            raise RuntimeError("the pool is shut down")
        future: Future[Any] = Future()
        self._queue.put((args[0], future))
        return future

    def shutdown(self, wait: bool = True, *, cancel_futures: bool = False) -> None:
        self._shutdown = True
        while True:  # queued jobs: the dispatcher re-queues them in the database
            try:
                item = self._queue.get_nowait()
            except queue.Empty:
                break
            if item is not None:
                item[1].cancel()
        for _ in self._threads:
            self._queue.put(None)
        with self._lock:
            workers = list(self._workers.values())
        for worker in workers:
            worker.kill()
        if wait:
            for thread in self._threads:
                thread.join(15)
        with contextlib.suppress(OSError):
            self.pidfile.unlink()

    def pids(self) -> list[int]:
        with self._lock:
            return [w.pid for w in self._workers.values() if w.alive()]

    # ----------------------------------------------------------------- slots
    def _env(self) -> dict[str, str]:
        env = dict(os.environ)
        env["ANATOMAP_SERVER_PID"] = str(os.getpid())
        env["ANATOMAP_WORKER_MEMORY_MB"] = str(self.memory_mb)
        env["ANATOMAP_WORKER_NICE"] = str(self.nice)
        return env

    def _record_pids(self) -> None:
        with self._lock:
            entries = [{"pid": w.pid, "start": w.start} for w in self._workers.values()]
        with contextlib.suppress(OSError):
            atomic_write_json(self.pidfile, entries)

    def _spawn(self, slot: int) -> _Worker | None:
        old = self._workers.get(slot)
        if old is not None:
            old.kill()
        if self._shutdown:
            return None
        worker = _Worker(self._env())
        with self._lock:
            self._workers[slot] = worker
        self._record_pids()
        return worker

    def _wait_ready(self, worker: _Worker) -> bool:
        deadline = time.monotonic() + _READY_TIMEOUT_S
        while time.monotonic() < deadline and worker.alive():
            message = worker.receive(0.5)
            if message is not None and message.get("ready"):
                worker.ready = True
                return True
        return False

    def _slot(self, slot: int) -> None:
        worker = self._spawn(slot)
        while not self._shutdown:
            item = self._queue.get()
            if item is None:
                break
            spec, future = item
            if not future.set_running_or_notify_cancel():
                continue
            try:
                if worker is None or not worker.alive():
                    worker = self._spawn(slot)
                if worker is None:
                    future.set_exception(RuntimeError("the pool is shut down"))
                    continue
                if not worker.ready and not self._wait_ready(worker):
                    code = worker.proc.poll()
                    worker = self._spawn(slot)
                    future.set_exception(WorkerDied(f"worker did not start (exit {code})"))
                    continue
                outcome, replace = self._run(worker, spec)
            except Exception as exc:  # pipes closed under us (shutdown), or a bug
                if not future.done():
                    future.set_exception(WorkerDied(f"worker failed: {exc!r}"))
                worker = None if self._shutdown else self._spawn(slot)
                continue
            if replace:
                self.replaced += 1
                worker = self._spawn(slot)
            if isinstance(outcome, BaseException):
                future.set_exception(outcome)
            else:
                future.set_result(outcome)

    def _run(self, worker: _Worker, spec: dict[str, Any]) -> tuple[Any, bool]:
        """Send ``spec``, wait for its outcome; (outcome or exception, replace worker?)."""
        files = JobFiles(Path(spec["job_dir"]))
        worker.send(spec)
        started = time.monotonic()
        cancel_at: float | None = None
        while True:
            message = worker.receive(_POLL_S)
            if message is not None:
                return message, bool(message.pop("exit_after", False))
            if self._shutdown:
                return WorkerDied("the server is shutting down"), True
            if not worker.alive():
                code = worker.proc.returncode
                how = f"killed by signal {-code}" if code < 0 else f"exit code {code}"
                hint = " (the kernel's OOM killer?)" if code == -signal.SIGKILL else ""
                return WorkerDied(f"worker process died ({how}{hint})"), True
            now = time.monotonic()
            if cancel_at is None and files.cancel_flag.exists():
                cancel_at = now + self.cancel_grace_s
            if cancel_at is not None and now >= cancel_at:
                worker.kill()
                return {
                    "state": "cancelled",
                    "error": "cancelled on request (the worker was stopped mid-iteration)",
                    "summary": None,
                }, True
            if now - started > self.job_timeout_s:
                worker.kill()
                return {
                    "state": "failed",
                    "error": f"exceeded the wall-clock limit of {self.job_timeout_s:g} s "
                    "(ANATOMAP_JOB_TIMEOUT_S); the worker was stopped",
                    "summary": None,
                }, True
