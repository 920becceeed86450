"""The app factory: settings in, a wired FastAPI app out.

``create_app(settings)`` builds the job store and dispatcher, installs the error mapping
and one router per resource. With API tokens configured every route but ``/health`` —
the OpenAPI document and the docs page included — requires a bearer token, checked by
:class:`~anatomap.service.guard.RequestGuard` before any body is read.
"""

from __future__ import annotations

import asyncio
import gc
import sys
from collections.abc import AsyncIterator
from contextlib import asynccontextmanager
from typing import Any

from fastapi import Depends, FastAPI
from fastapi.openapi.docs import get_swagger_ui_html
from fastapi.responses import HTMLResponse

from anatomap.service import ui
from anatomap.service.deps import require_token
from anatomap.service.dispatcher import Dispatcher
from anatomap.service.errors import install_error_handlers
from anatomap.service.guard import RequestGuard
from anatomap.service.jobstore import JobStore, WalCheckpointer
from anatomap.service.jobwriter import JobWriter
from anatomap.service.routers import health, jobs, scenarios, sessions
from anatomap.service.sessions_host import SessionHost
from anatomap.service.settings import Settings
from anatomap.service.timing import ServerTiming

__all__ = ["create_app"]

DESCRIPTION = """Plan ultrasound-probe sensing paths over an organ surface to map tumors.

Submit a sensing job (`POST /jobs`), follow it (`GET /jobs/{id}/events`, Server-Sent
Events), fetch its result and its MCAP log (opens in Foxglove's 3D panel). Or drive the
planner from a robot, step by step: `POST /sessions`, then
`POST /sessions/{id}/observations` with what the probe sensed → the next path segment."""


#: The interpreter's thread switch interval in the server (Python's default: 5 ms).
SWITCH_INTERVAL_S = 0.0005
_TUNED = False


def _tune_process() -> None:
    """Once per process, after start-up (these are process-wide settings):

    * **GIL hand-over.** The job writer's thread and its fsync threads do a few system
      calls per batch, each of which releases the GIL; with the default 5 ms switch
      interval, each re-acquisition can wait up to 5 ms behind the busy event loop, and
      a batch waits for several. At 0.5 ms the hand-overs are ten times shorter
      (measured: job-writer queue wait p99 22-42 ms -> 12-14 ms; submit p99 median of
      four interleaved runs 49 -> 40 ms, see docs/results/load_benchmark.txt).
    * **Start-up objects frozen** out of the cyclic garbage collector (modules, the
      app, numpy, pydantic schemas): a full collection then walks only what requests
      create, instead of pausing every thread: without it one run of the load benchmark
      had a 52 ms full collection in the middle of its submissions, with it none.
    """
    global _TUNED
    if _TUNED:
        return
    _TUNED = True
    sys.setswitchinterval(SWITCH_INTERVAL_S)
    gc.collect()
    gc.freeze()


def create_app(settings: Settings | None = None) -> FastAPI:
    settings = settings or Settings()
    settings.ensure_dirs()
    store = JobStore(settings.database)
    checkpointer = WalCheckpointer(store)
    dispatcher = Dispatcher(settings, store)
    writer = JobWriter(store, settings.jobs_dir, dispatcher.wake)
    dispatcher.writer = writer  # job outcomes are committed in the writer's batches
    session_host = SessionHost(settings)

    @asynccontextmanager
    async def lifespan(app: FastAPI) -> AsyncIterator[None]:
        checkpointer.start()  # WAL checkpoints off the commits (see jobstore)
        await dispatcher.start()  # recovery first: no submission is accepted before it
        writer.start()
        session_host.start()
        _tune_process()
        try:
            yield
        finally:
            await asyncio.to_thread(writer.stop)  # what was handed over is written
            await dispatcher.stop()  # then: running jobs are re-queued as before
            await asyncio.to_thread(session_host.stop)
            await asyncio.to_thread(checkpointer.stop)
            store.close()  # the WAL descriptors kept for syncs

    app = FastAPI(
        title="anatomap",
        description=DESCRIPTION,
        version="0.1.0",
        lifespan=lifespan,
        openapi_url=None,
        docs_url=None,
        redoc_url=None,
        generate_unique_id_function=lambda route: route.name,
    )
    app.state.settings = settings
    app.state.job_store = store
    app.state.dispatcher = dispatcher
    app.state.job_writer = writer
    app.state.wal_checkpointer = checkpointer
    app.state.session_host = session_host
    install_error_handlers(app)
    app.add_middleware(ServerTiming)
    app.add_middleware(
        RequestGuard,
        tokens=settings.tokens,
        max_body_bytes=settings.max_body_bytes,
        routes=lambda: app.routes,
    )
    base_openapi = app.openapi

    def openapi_with_sessions() -> dict[str, Any]:
        # The observation body is validated in the session process: add its schema.
        return sessions.extend_openapi(base_openapi())

    app.openapi = openapi_with_sessions  # type: ignore[method-assign]
    protected = [Depends(require_token)]
    unauthorized: dict[int | str, dict[str, Any]] = {
        401: {"description": "missing or wrong bearer token (when tokens are configured)"}
    }
    app.include_router(health.router)
    app.include_router(scenarios.router, dependencies=protected, responses=unauthorized)
    app.include_router(jobs.router, dependencies=protected, responses=unauthorized)
    app.include_router(sessions.router, dependencies=protected, responses=unauthorized)
    # The web page (/ui/): its code is public (it shows only a token prompt without a
    # token); the data it fetches is behind the same token as the API.
    app.include_router(ui.pages)
    app.include_router(ui.api, dependencies=protected)

    @app.get("/openapi.json", include_in_schema=False, dependencies=protected)
    def openapi() -> dict[str, Any]:
        return app.openapi()

    @app.get("/docs", include_in_schema=False, dependencies=protected)
    def docs() -> HTMLResponse:
        return get_swagger_ui_html(openapi_url="/openapi.json", title="anatomap API")

    return app
