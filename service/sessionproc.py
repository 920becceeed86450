"""The session process: ``python -m anatomap.service.sessionproc IN_FD OUT_FD``.

Started by :class:`anatomap.service.sessions_host.SessionHost` (one per
``ANATOMAP_SESSION_PROCESSES``; sessions are sharded over them by id). It holds up to
``ANATOMAP_SESSION_MAX_LIVE`` sessions in memory, least recently used evicted first (an
evicted session is rebuilt from its files by replay when it is next asked for), and
answers one request at a time: session steps are CPU work (tens of ms at paper scale),
kept off the server's event loop and out of its GIL. Requests and answers are pickled
frames over two pipes (both ends are this server's own code).

BLAS runs on one thread here, as in batch evaluation, so a session's answers equal the
batch episode's and a replay gives the same answers. The process exits when the server's
end of the pipe closes (a server killed with -9 included) or its parent changes.
"""

from __future__ import annotations

import contextlib
import gc
import os
import pickle
import queue
import signal
import sys
import threading
import time
import traceback
import uuid
from collections import OrderedDict
from collections.abc import Callable
from multiprocessing.connection import Connection
from pathlib import Path
from typing import Any

from anatomap.service.workerproc import watch_parent

__all__ = ["main"]


class Host:
    """The sessions of this process and the requests on them."""

    def __init__(self, conf: dict[str, Any]) -> None:
        from anatomap.service.sessions import Limits

        self.root = Path(conf["root"])
        self.store = Path(conf["store"])
        self.errors_log = Path(conf["errors_log"])
        self.max_live = int(conf["max_live"])
        self.limits = Limits(**conf["limits"])
        self.live: OrderedDict[str, Any] = OrderedDict()
        self.after = _After(self)

    def _get(self, session_id: str) -> Any:
        from anatomap.service.sessions import load_session

        session = self.live.get(session_id)
        if session is None:
            session = load_session(self.root, session_id, self.store, self.limits)
            self._keep(session)
        else:
            self.live.move_to_end(session_id)
        return session

    def _keep(self, session: Any) -> None:
        self.live[session.id] = session
        self.live.move_to_end(session.id)
        while len(self.live) > self.max_live:
            _, old = self.live.popitem(last=False)
            old.close()

    def _drop(self, session_id: str) -> None:
        self.after.drain()
        session = self.live.pop(session_id, None)
        if session is not None:
            with contextlib.suppress(Exception):
                session.close()

    def handle(self, op: str, session_id: str, payload: Any) -> tuple[Any, Any]:
        """(answer, follow-up work to run after the answer is sent)."""
        from anatomap.service.sessions import Answer, after_observe, create_session, observe

        if op != "observe" or session_id not in self.live:
            # Anything but a step on a live session may open, close or rewrite a log.
            self.after.drain()
        if op == "ping":
            return Answer(200, b"{}"), None
        if op == "create":
            if (self.root / session_id / "session.json").is_file():  # a resent create
                return Answer.json(201, self._get(session_id).step_doc(None)), None
            session = create_session(self.root, session_id, payload, self.store, self.limits)
            self._keep(session)
            return Answer.json(201, session.step_doc(None)), None
        if op == "delete":
            self._drop(session_id)
            return Answer(200, b"{}"), None
        session = self._get(session_id)
        if op == "observe":
            try:
                answer = observe(session, payload)
            except BaseException:
                self._drop(session_id)  # its state may be half-changed: rebuild by replay
                raise
            if answer.status == 200:
                return answer, after_observe(session)
            spent, session.spent = session.spent, []
            return answer, spent.clear
        if op == "get":
            return Answer.json(200, session.public()), None
        if op == "map":
            return session.map_answer(bool(payload)), None
        if op == "result":
            return session.result(), None
        return Answer.json(400, {"detail": f"unknown op {op!r}", "error": "BadRequest"}), None

    def error(self, op: str, session_id: str, exc: BaseException) -> Any:
        from anatomap.planner.errors import AnatomapError, ScenarioNotFound
        from anatomap.service.errors import safe_text
        from anatomap.service.sessions import Answer, SessionMissing

        if isinstance(exc, ScenarioNotFound | SessionMissing):
            status = 404
        elif isinstance(exc, AnatomapError):
            status = 422
        else:
            error_id = uuid.uuid4().hex[:12]
            detail = "".join(traceback.format_exception(type(exc), exc, exc.__traceback__))
            with contextlib.suppress(OSError), open(self.errors_log, "a", encoding="utf-8") as f:
                f.write(f"--- error {error_id} session {session_id} op {op} at {time.time():.3f}\n")
                f.write(detail)
            print(
                f"anatomap sessions: {op} on {session_id} failed with internal error "
                f"{error_id}: {type(exc).__name__} (details in errors.log)",
                file=sys.stderr,
                flush=True,
            )
            return Answer.json(
                500,
                {
                    "detail": f"internal error {error_id} ({type(exc).__name__}); the server "
                    "log holds the details under this id",
                    "error": "InternalError",
                },
            )
        message = safe_text(str(exc)).replace(str(self.store), "<store>")
        return Answer.json(status, {"detail": message, "error": type(exc).__name__})


class _After:
    """One thread for the work that follows answers (the MCAP log and SSE events of a
    step: ~10 ms of fsyncs and compression, mostly outside the GIL), in order, so the
    next request does not wait for it. :meth:`drain` waits until it is all done."""

    def __init__(self, host: Host) -> None:
        self.host = host
        self.queue: queue.Queue[tuple[str, Callable[[], None]]] = queue.Queue()
        threading.Thread(target=self._run, name="after-answer", daemon=True).start()

    def submit(self, session_id: str, work: Callable[[], None]) -> None:
        self.queue.put((session_id, work))

    def drain(self) -> None:
        self.queue.join()

    def _run(self) -> None:
        while True:
            session_id, work = self.queue.get()
            try:
                work()
            except Exception as exc:
                self.host.error("events", session_id, exc)
            finally:
                self.queue.task_done()


def _warm() -> None:
    """Import and compile (numba, cached on disk) what a step needs, on a tiny episode,
    before answering "ready": the first real session does not pay for it."""
    import anatomap.service.sessions  # noqa: F401
    from anatomap.planner.episode import open_episode
    from anatomap.planner.sensing.world import build_world
    from anatomap.planner.testing import tiny_config, tiny_scenario

    with contextlib.suppress(Exception):
        scn, cfg = tiny_scenario(0), tiny_config()
        ep = open_episode(build_world(scn, cfg), "ours", cfg, 0, 0)
        for _ in range(2):
            if ep.done or ep.plan() is None:
                break
            ep.advance()


def main(argv: list[str] | None = None) -> int:
    import json

    args = sys.argv[1:] if argv is None else argv
    fd_in, fd_out = int(args[0]), int(args[1])
    watch_parent(int(os.environ.get("ANATOMAP_SERVER_PID", os.getppid())))
    signal.signal(signal.SIGINT, signal.SIG_IGN)
    signal.signal(signal.SIGTERM, signal.SIG_DFL)
    for var in ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS"):
        os.environ.setdefault(var, "1")
    from threadpoolctl import threadpool_limits

    threadpool_limits(1)
    conf = json.loads(os.environ["ANATOMAP_SESSION_CONF"])
    _warm()
    # No automatic collections: they would run inside a request (see _collect_garbage).
    gc.disable()
    # A request arriving while the after-answer thread runs Python code waits for the
    # GIL up to one switch interval (5 ms by default): keep that wait short.
    sys.setswitchinterval(0.001)
    gc.freeze()
    host = Host(conf)
    reader = Connection(fd_in, writable=False)
    writer = Connection(fd_out, readable=False)
    writer.send_bytes(b"ready")
    while True:
        try:
            frame = reader.recv_bytes()
        except (EOFError, OSError):
            host.after.drain()
            return 0  # the server closed the pipe (or died): done
        op, session_id, payload = pickle.loads(frame)
        t0 = time.perf_counter()
        follow = None
        try:
            answer, follow = host.handle(op, session_id, payload)
        except Exception as exc:
            answer = host.error(op, session_id, exc)
        ms = (time.perf_counter() - t0) * 1e3
        reply = (answer.status, answer.media_type, answer.body, ms, answer.timing)
        writer.send_bytes(pickle.dumps(reply))
        if follow is not None:
            host.after.submit(session_id, follow)
        _collect_garbage()


#: Requests between full cyclic collections (run after an answer, never before one).
_FULL_GC_EVERY = 1000
_served = 0


def _collect_garbage() -> None:
    """Keep the cyclic collector off the answer path. A process holding sessions has
    millions of long-lived objects; a generation-2 collection triggered by a request's
    allocations (an observation body is tens of thousands of small lists) walks all of
    them and took ~200 ms at paper scale (the p99 of a step), and even the young
    collections it triggers cost a parse a millisecond or two. So automatic collection
    is off; after each request, once the answer is out, the objects it created are
    collected (generation 0: everything since the last freeze, not the frozen heap) and
    what is alive is moved to the permanent generation (``gc.freeze``, cheap); every
    ``_FULL_GC_EVERY`` requests a full collection runs once (cycles are rare here:
    arrays, dicts and lists are freed by reference count)."""
    global _served
    _served += 1
    if _served % _FULL_GC_EVERY == 0:
        gc.unfreeze()
        gc.collect()
    else:
        gc.collect(0)
    gc.freeze()


if __name__ == "__main__":
    sys.exit(main())
