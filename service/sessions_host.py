"""The server's side of the session processes: start them, talk to them, restart them.

``ANATOMAP_SESSION_PROCESSES`` processes (:mod:`anatomap.service.sessionproc`), each
owning the sessions whose id hashes to it. A request is one pickled frame to the
session's process and one back, sent from a thread (``asyncio.to_thread``), so the event
loop only moves bytes: observation bodies are parsed and validated in the session
process, never on the loop. One lock per process keeps one request in flight on it, granted
first come, first served.

A process that dies (or exceeds ``ANATOMAP_SESSION_TIMEOUT_S`` on one request) is
replaced; its sessions are rebuilt from their files when next asked for, and a request
cut off by the death is sent once more (observations are idempotent per ``seq``).
"""

from __future__ import annotations

import asyncio
import collections
import contextlib
import json
import logging
import os
import pickle
import subprocess
import sys
import threading
from dataclasses import dataclass
from multiprocessing.connection import Connection
from typing import Any

from anatomap.service.settings import Settings

__all__ = ["Reply", "SessionHost"]

log = logging.getLogger("anatomap.service")

_READY_TIMEOUT_S = 120.0


@dataclass(frozen=True)
class Reply:
    status: int
    media_type: str
    body: bytes
    #: Time the session process spent on the request (ms).
    process_ms: float
    #: Its parts (``parse;dur=…, check;…, step;…, plan;…, answer;…, log;…``), for
    #: observations (:attr:`anatomap.service.sessions.Answer.timing`).
    timing: str = ""


class _FifoLock:
    """A lock granted in the order it was asked for. ``threading.Lock`` is not fair:
    with ten sessions posting to one process, a request could lose the race for it
    again and again (a p99 of several times the p50); here each waits its turn."""

    def __init__(self) -> None:
        self._guard = threading.Lock()
        self._waiters: collections.deque[threading.Event] = collections.deque()
        self._held = False

    def __enter__(self) -> None:
        with self._guard:
            if not self._held:
                self._held = True
                return
            turn = threading.Event()
            self._waiters.append(turn)
        turn.wait()  # the holder hands the lock over (it stays held)

    def __exit__(self, *exc: object) -> None:
        with self._guard:
            if self._waiters:
                self._waiters.popleft().set()
            else:
                self._held = False


class _Proc:
    def __init__(self, index: int, settings: Settings) -> None:
        self.index = index
        self.settings = settings
        self.lock = _FifoLock()
        self.proc: subprocess.Popen[bytes] | None = None
        self.send: Connection | None = None
        self.recv: Connection | None = None
        self.ready = False

    def conf(self) -> dict[str, Any]:
        s = self.settings
        return {
            "root": str(s.sessions_dir),
            "store": str(s.scenario_store),
            "errors_log": str(s.errors_log),
            "max_live": s.session_max_live,
            "limits": {
                "max_points": s.session_max_points,
                "max_poses": s.session_max_poses,
                "snap_tolerance_mm": s.session_snap_tolerance_mm,
                "deviation_tolerance_mm": s.session_deviation_tolerance_mm,
            },
        }

    def spawn(self) -> None:
        to_child_r, to_child_w = os.pipe()
        from_child_r, from_child_w = os.pipe()
        env = {
            **os.environ,
            "ANATOMAP_SERVER_PID": str(os.getpid()),
            "ANATOMAP_SESSION_CONF": json.dumps(self.conf()),
        }
        try:
            self.proc = subprocess.Popen(
                [
                    sys.executable,
                    "-m",
                    "anatomap.service.sessionproc",
                    str(to_child_r),
                    str(from_child_w),
                ],
                pass_fds=(to_child_r, from_child_w),
                env=env,
                close_fds=True,
            )
        finally:
            os.close(to_child_r)
            os.close(from_child_w)
        self.send = Connection(to_child_w, readable=False)
        self.recv = Connection(from_child_r, writable=False)
        self.ready = False

    def _wait_ready(self) -> None:
        assert self.recv is not None
        if self.ready:
            return
        if not self.recv.poll(_READY_TIMEOUT_S):
            raise TimeoutError("the session process did not start")
        if self.recv.recv_bytes() != b"ready":
            raise RuntimeError("the session process answered out of turn")
        self.ready = True

    def kill(self) -> None:
        for conn in (self.send, self.recv):
            if conn is not None:
                with contextlib.suppress(OSError):
                    conn.close()
        self.send = self.recv = None
        if self.proc is not None:
            with contextlib.suppress(ProcessLookupError):
                self.proc.kill()
            with contextlib.suppress(subprocess.TimeoutExpired):
                self.proc.wait(5)
            self.proc = None

    def stop(self) -> None:
        """Close the pipe (the process exits at EOF), then make sure it has."""
        if self.send is not None:
            with contextlib.suppress(OSError):
                self.send.close()
            self.send = None
        if self.proc is not None:
            try:
                self.proc.wait(5)
            except subprocess.TimeoutExpired:
                self.proc.kill()
                self.proc.wait(5)
            self.proc = None
        if self.recv is not None:
            with contextlib.suppress(OSError):
                self.recv.close()
            self.recv = None

    def call(self, frame: bytes, timeout_s: float) -> Reply:
        with self.lock:
            for attempt in (0, 1):
                if self.proc is None or self.proc.poll() is not None:
                    self.kill()
                    self.spawn()
                try:
                    self._wait_ready()
                    assert self.send is not None and self.recv is not None
                    self.send.send_bytes(frame)
                    if not self.recv.poll(timeout_s):
                        log.error("session process %d: request timed out; restarting", self.index)
                        self.kill()
                        return _unavailable(
                            f"the session request took longer than {timeout_s:g} s "
                            "(ANATOMAP_SESSION_TIMEOUT_S)"
                        )
                    status, media_type, body, ms, timing = pickle.loads(self.recv.recv_bytes())
                    return Reply(int(status), str(media_type), bytes(body), float(ms), str(timing))
                except (EOFError, OSError, TimeoutError, RuntimeError) as exc:
                    log.error("session process %d died (%s); restarting", self.index, exc)
                    self.kill()
                    if attempt:
                        return _unavailable("the session process failed twice on this request")
            raise AssertionError("unreachable")


def _unavailable(detail: str) -> Reply:
    body = json.dumps({"detail": detail, "error": "SessionUnavailable"}).encode()
    return Reply(503, "application/json", body, 0.0)


class SessionHost:
    """The session processes of one server."""

    def __init__(self, settings: Settings) -> None:
        self.settings = settings
        self.procs = [_Proc(i, settings) for i in range(settings.session_processes)]

    def start(self) -> None:
        """Nothing to do yet: a session process starts with the first request on its
        shard (a server that never sees a session never pays for one), warms up (imports,
        numba's cached code, a tiny episode) and then answers."""

    def stop(self) -> None:
        for p in self.procs:
            p.stop()

    def shard(self, session_id: str) -> _Proc:
        return self.procs[int(session_id[:8], 16) % len(self.procs)]

    def call_sync(self, op: str, session_id: str, payload: Any = None) -> Reply:
        frame = pickle.dumps((op, session_id, payload), protocol=pickle.HIGHEST_PROTOCOL)
        return self.shard(session_id).call(frame, self.settings.session_timeout_s)

    async def call(self, op: str, session_id: str, payload: Any = None) -> Reply:
        return await asyncio.to_thread(self.call_sync, op, session_id, payload)
