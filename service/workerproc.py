"""A local worker process: ``python -m anatomap.service.workerproc IN_FD OUT_FD``.

Started by :class:`anatomap.service.pool.LocalPool`, one per slot. It reads one job spec
per line (JSON) from ``IN_FD``, runs it with :func:`anatomap.service.worker.run_job` and
writes the outcome as one JSON line to ``OUT_FD``. Before anything else it

- asks the kernel to SIGKILL it when the thread that started it dies
  (``PR_SET_PDEATHSIG``), then checks that its parent is still the server whose pid it
  was given (``ANATOMAP_SERVER_PID``): a server killed before the request took effect
  is caught by that check, so no timing leaves an orphan;
- watches its parent pid from a thread and exits the moment it changes (platforms
  without ``PR_SET_PDEATHSIG``, and belt and braces);
- lowers its own CPU priority (``nice``, ``ANATOMAP_WORKER_NICE``, default 10): the
  episodes are batch work, the API's answers are what a client waits for, so on a
  machine with as many busy workers as cores the server is still scheduled first;
- caps its address space (``RLIMIT_AS``, ``ANATOMAP_WORKER_MEMORY_MB``), so a job that
  outgrows it fails with ``MemoryError`` (→ ``failed`` with the reason) instead of
  exhausting the machine.
"""

from __future__ import annotations

import contextlib
import ctypes
import json
import os
import signal
import sys
import threading
import time
from typing import Any

__all__ = ["main", "watch_parent"]

_PARENT_CHECK_S = 0.5


def watch_parent(server_pid: int) -> None:
    """Exit now if the parent is no longer the server ``server_pid`` (it died before
    this process got going), and from a daemon thread the moment it changes. The
    session processes (:mod:`anatomap.service.sessionproc`) use it too."""
    if os.getppid() != server_pid:
        os._exit(0)

    def watch() -> None:
        while True:
            time.sleep(_PARENT_CHECK_S)
            if os.getppid() != server_pid:
                os._exit(0)

    threading.Thread(target=watch, name="parent-watch", daemon=True).start()


def _die_with_parent(server_pid: int) -> None:
    if sys.platform.startswith("linux"):
        with contextlib.suppress(OSError, AttributeError):
            libc = ctypes.CDLL("libc.so.6", use_errno=True)
            libc.prctl(1, signal.SIGKILL)  # PR_SET_PDEATHSIG
    watch_parent(server_pid)  # also catches a server killed before the request took effect


def _limit_memory(megabytes: int) -> None:
    if megabytes <= 0:
        return
    import resource

    limit = megabytes * 1024 * 1024
    with contextlib.suppress(ValueError, OSError):
        resource.setrlimit(resource.RLIMIT_AS, (limit, limit))


def _lower_priority(increment: int) -> None:
    if increment > 0:
        with contextlib.suppress(OSError, AttributeError):
            os.nice(increment)


def main(argv: list[str] | None = None) -> int:
    args = sys.argv[1:] if argv is None else argv
    fd_in, fd_out = int(args[0]), int(args[1])
    _die_with_parent(int(os.environ.get("ANATOMAP_SERVER_PID", os.getppid())))
    signal.signal(signal.SIGINT, signal.SIG_IGN)
    signal.signal(signal.SIGTERM, signal.SIG_DFL)
    for var in ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS"):
        os.environ.setdefault(var, "1")
    _limit_memory(int(os.environ.get("ANATOMAP_WORKER_MEMORY_MB", "0") or 0))
    _lower_priority(int(os.environ.get("ANATOMAP_WORKER_NICE", "10") or 0))
    from anatomap.service.worker import run_job, warm

    warm()
    reader = os.fdopen(fd_in, "rb", buffering=0)
    writer = os.fdopen(fd_out, "wb", buffering=0)
    writer.write(b'{"ready": true}\n')
    buffer = b""
    while True:
        chunk = reader.read(1 << 16)
        if not chunk:
            return 0  # the server closed the pipe: done
        buffer += chunk
        while b"\n" in buffer:
            line, buffer = buffer.split(b"\n", 1)
            spec: dict[str, Any] = json.loads(line)
            outcome = run_job(spec)
            writer.write(json.dumps(outcome, default=str).encode() + b"\n")
            if outcome.get("exit_after"):
                return 0  # e.g. after a MemoryError: start afresh


if __name__ == "__main__":
    sys.exit(main())
